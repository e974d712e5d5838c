"""Stage 2 also scores rollouts from starts displaced off the demonstrations."""

from conftest import curved_demos
from cvf_ros.learning import selection
from cvf_ros.learning.fitting import fit_normalised, NormalisedData
import numpy as np
import pytest


def normalised(n_dims: int) -> NormalisedData:
    demos = curved_demos(n_dims=n_dims)
    goal = np.mean([d.positions[-1] for d in demos], axis=0)
    return NormalisedData.from_demonstrations(demos, goal)


@pytest.mark.parametrize('n_dims, per_demo', [(2, 2), (3, 4), (5, 4)])
def test_displaced_starts_lie_across_the_initial_direction(n_dims, per_demo):
    data = normalised(n_dims)
    starts, owner = selection.perturbed_starts(data)
    assert len(starts) == per_demo * data.n_demos * len(selection.PERTURBATIONS)
    for start, k in zip(starts, owner):
        positions = data.positions[data.demo_slices[k]]
        offset = start - positions[0]
        assert np.linalg.norm(offset) == pytest.approx(selection.PERTURBATIONS[0])
        heading = positions[10] - positions[0]
        assert abs(offset @ heading) < 0.05 * np.linalg.norm(offset) * np.linalg.norm(heading)
    # Deterministic: the same starts every time.
    np.testing.assert_array_equal(selection.perturbed_starts(data)[0], starts)


def test_a_field_that_leaves_the_path_scores_worse_than_one_that_rejoins_it():
    data = normalised(2)
    eq = np.zeros((1, 2))
    points = data.contraction_points(60, np.random.default_rng(0))
    fit = fit_normalised(data, eq, points, 'gaussian_separable', 80, 0.3, 1e-4, 0.5, 0,
                         pull=2.0)
    good = selection.perturbed_errors(fit, 'gaussian_separable', data)
    still = dict(fit, theta=np.zeros_like(fit['theta']), pull=0.0)        # g = 0: stays put
    away = dict(still, pull=-1.0)                                           # g = x: diverges
    idle = selection.perturbed_errors(still, 'gaussian_separable', data)
    gone = selection.perturbed_errors(away, 'gaussian_separable', data)
    assert np.all(np.isfinite(good)) and np.all(good < 0.3)
    # Staying at a displaced start: its offset from the path plus its distance to the goal.
    assert np.all(idle > 0.9) and np.all(good < idle)
    assert np.all(gone > idle)
