"""Displaced copies of the fitted demonstrations: a prior on how a start off them joins them."""

from core_helpers import curved_demos, normalised_curves
from cvf_ros.learning import displaced_copies as copies
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.selection import perturbed_starts
import numpy as np
import pytest
from scipy.spatial import cKDTree


@pytest.mark.parametrize('n_dims, per_demo', [(2, 2), (3, 4), (6, 10)])
def test_copies_start_displaced_across_the_heading_and_end_on_the_path(n_dims, per_demo):
    data = normalised_curves(n_dims)
    x, v, w = copies.displaced_copies(data.positions, data.velocities, data.demo_slices, 0.1,
                                      stride=1)
    assert x.shape == v.shape == (per_demo * data.n_samples, n_dims)
    # The copies' total weight is the fraction asked of the samples' (each weighs 1).
    assert w.sum() == pytest.approx(0.1 * data.n_samples)
    k = 0
    for piece in data.demo_slices:
        path = data.positions[piece]
        heading = path[10] - path[0]
        for _ in range(per_demo):
            copy = x[k:k + len(path)]
            offset = copy[0] - path[0]
            assert np.linalg.norm(offset) == pytest.approx(copies.OFFSET)
            assert abs(offset @ heading) < 0.05 * copies.OFFSET * np.linalg.norm(heading)
            np.testing.assert_allclose(copy[-1], path[-1], atol=1e-12)
            # The displacement only fades: never larger than at the start.
            gap = np.linalg.norm(copy - path, axis=1)
            assert np.all(np.diff(gap) <= 1e-12)
            k += len(path)


def test_copy_velocities_are_the_time_derivatives_of_the_copies():
    data = normalised_curves(2)
    piece = data.demo_slices[0]
    times = data.times[0]
    x, v, _ = copies.displaced_copies(data.positions[piece], data.velocities[piece],
                                      [slice(0, len(times))], 0.1, stride=1)
    for copy, velocity in ((x[:len(times)], v[:len(times)]), (x[len(times):], v[len(times):])):
        numeric = np.gradient(copy, times, axis=0)
        inner = slice(5, -5)
        scale = np.abs(velocity[inner]).max()
        np.testing.assert_allclose(numeric[inner], velocity[inner], atol=0.02 * scale)


def test_start_normals_are_those_of_the_displaced_starts():
    data = normalised_curves(3)
    starts, owner = perturbed_starts(data)
    for k, piece in enumerate(data.demo_slices):
        normals = copies.start_normals(data.positions[piece])
        assert normals.shape == (3, 2)
        np.testing.assert_allclose(normals.T @ normals, np.eye(2), atol=1e-12)
        offsets = starts[owner == k] - data.positions[piece][0]
        # Every displaced start lies in the span of the normals.
        np.testing.assert_allclose(normals @ (normals.T @ offsets.T), offsets.T, atol=1e-12)
    assert copies.start_normals(np.zeros((5, 2))) is None
    assert copies.start_normals(np.linspace(0, 1, 5)[:, None]) is None


def _rollout(field, start, duration, steps=400):
    from scipy.integrate import solve_ivp
    t = np.linspace(0.0, duration, steps)
    return solve_ivp(lambda _, y: field(y), (0.0, duration), start, t_eval=t,
                     rtol=1e-6, atol=1e-9).y.T


def test_a_start_off_the_demonstration_follows_its_displaced_copy_closer_with_copies():
    demos = curved_demos(n_demos=1)
    demo = demos[0]
    settings = {'kernel': 'gaussian_separable', 'bandwidth': 0.3, 'regularization': 1e-4,
                'speed_profile': True, 'seed': 0}
    fields = {weight: ContractingVectorField(displaced_copies=weight, **settings).fit(demos)
              for weight in (0.0, 0.3)}
    assert fields[0.0].fit_report_['displaced_copies'] == 0
    assert fields[0.3].fit_report_['displaced_copies'] > 0
    normal = copies.start_normals(demo.positions)[:, 0]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(demo.positions, axis=0),
                                                          axis=1))])
    fade = copies.fading(arc / arc[-1])[0]
    offset = copies.OFFSET * fields[0.3].length_scale_
    for sign in (1.0, -1.0):
        copy = demo.positions + sign * offset * fade[:, None] * normal
        tree = cKDTree(copy)
        gap = {weight: float(np.mean(tree.query(_rollout(field, copy[0], demo.duration))[0]))
               for weight, field in fields.items()}
        # The copy is the path a start that far off is asked to take.
        assert gap[0.3] < 0.75 * gap[0.0]


def test_the_weight_is_a_setting_saved_with_the_model(tmp_path):
    with pytest.raises(ValueError, match='displaced_copies'):
        ContractingVectorField(displaced_copies=-0.1).fit(curved_demos())
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-4, displaced_copies=0.2).fit(curved_demos())
    field.save(tmp_path / 'm.npz')
    again = ContractingVectorField.load(tmp_path / 'm.npz')
    assert again.get_params()['displaced_copies'] == 0.2
    np.testing.assert_array_equal(again.theta_, field.theta_)
