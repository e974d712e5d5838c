"""Global convergence: the certified region, the corrected closed loop, its persistence."""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem
from cvf_ros.evaluation.rollout import rollout
from cvf_ros.learning.convergence import _batch_rollouts, ConvergenceRegion
from cvf_ros.learning.model_file import ModelFileError
from hypothesis import example, given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

QUICK = {'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 60}


SPIRAL = np.array([[-1.0, 2.0], [-2.0, -1.0]])     # x(t) = |x0| e^-t at angle theta0 - 2t


def test_batch_rollouts_follow_each_flow_and_end_each_on_its_own():
    # Three spiral starts and one at a stable spurious equilibrium (1.5, 0) of a field that
    # is the spiral elsewhere: the spirals arrive inside |x| < 0.1 on the exact solution,
    # sampled about `spacing` apart; the stalled one ends not arrived and leaves the
    # others' integration alone.
    spurious = np.array([1.5, 0.0])

    def velocity(x):
        v = x @ SPIRAL.T
        near = np.linalg.norm(x - spurious, axis=1) < 0.3
        v[near] = -(x[near] - spurious)
        return v

    starts = np.array([[1.0, 0.0], [0.0, -0.8], [-0.5, 0.5], spurious + 0.01])
    spacing = 0.01

    def stop(x):
        return np.linalg.norm(x, axis=1) < 0.1

    result = _batch_rollouts(
        velocity, starts, stop,
        lambda x, v: 30.0 * np.linalg.norm(v, axis=1) < np.linalg.norm(x, axis=1), 30.0,
        spacing)
    assert [bool(stop(samples[-1:])[0]) for samples in result] == [True, True, True, False]
    for start, samples in zip(starts[:3], result):
        assert np.allclose(samples[0], start)
        radius = np.linalg.norm(samples, axis=1)
        assert radius[-1] < 0.1 and np.all(radius[:-1] >= 0.1)
        assert np.max(np.linalg.norm(np.diff(samples, axis=0), axis=1)) <= 1.1 * spacing
        t = -np.log(radius / np.linalg.norm(start))
        angle = np.arctan2(start[1], start[0]) - 2.0 * t
        exact = radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        assert np.max(np.linalg.norm(samples - exact, axis=1)) < 1e-5
    assert np.linalg.norm(result[3][-1] - spurious) < 0.02


def test_batch_rollouts_restart_near_the_horizon_and_end_there():
    # x' = -x, |x| < 0.39 to arrive, horizon 1: the first start arrives at t = 0.94, where
    # the solver restarts on the others with less than its last step left; the second arrives
    # at 0.999, the third runs to the horizon without arriving.
    radius, horizon = 0.39, 1.0
    starts = np.array([[1.0, 0.0], [radius * np.exp(0.999 * horizon), 0.0], [0.0, 5.0]])

    def stop(x):
        return np.linalg.norm(x, axis=1) < radius

    result = _batch_rollouts(lambda x: -x, starts, stop, lambda x, v: np.zeros(len(x), bool),
                             horizon, 0.01)
    assert [bool(stop(samples[-1:])[0]) for samples in result] == [True, True, False]
    assert np.allclose(result[2][-1], starts[2] * np.exp(-horizon), rtol=1e-5)
    everywhere = _batch_rollouts(lambda x: -x, starts, lambda x: np.ones(len(x), bool),
                                 lambda x, v: np.zeros(len(x), bool), horizon, 0.01)
    assert [len(samples) for samples in everywhere] == [1] * 3


def test_relative_depths_are_the_deepest_ball_point_by_point():
    rng = np.random.default_rng(3)
    region = ConvergenceRegion(rng.uniform(-1, 1, (40, 2)), rng.uniform(0.05, 0.3, 40), 0.01,
                               np.zeros(40, int), 0.01)
    points = rng.uniform(-1.3, 1.3, (1000, 2))
    ball, relative = region.relative_depths(points)
    for p, i, r in zip(points, ball, relative):
        # Every ball whose centre is within the largest radius, by definition.
        gaps = np.linalg.norm(region.centres - p, axis=1)
        near = np.flatnonzero(gaps <= region.radii.max())
        if not len(near):
            assert (i, r) == (-1, -np.inf)
            continue
        depths = 1.0 - gaps[near] / region.radii[near]
        assert (i, r) == pytest.approx((near[np.argmax(depths)], depths.max()))
    assert np.array_equal(region.distance(points), [region.distance(p) for p in points])


@pytest.fixture(scope='module', params=['curl_free', 'gaussian_separable'])
def fitted(request):
    demos = curved_demos()
    return ContractingVectorField(kernel=request.param, **QUICK).fit(demos), demos


def test_region_is_reported_and_contains_the_goal(fitted):
    field, _ = fitted
    report = field.fit_report_['region']
    assert report['balls'] == len(field.region_) > 1
    assert report['rollouts'] >= 3 and report['seconds'] >= 0
    assert field.global_field().inside(field.goal_)


def test_learned_field_converges_from_every_ball_of_the_region(fitted):
    # The claim of the tube lemma, checked by integration: a state anywhere in a ball of the
    # region (here near its edge) reaches the goal under the learned field alone.
    field, _ = fitted
    region = field.region_
    rng = np.random.default_rng(3)
    pick = rng.choice(len(region), size=min(40, len(region)), replace=False)
    u = rng.standard_normal((len(pick), field.n_dims_))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    starts = region.centres[pick] + 0.95 * region.radii[pick, None] * u
    # The proof bounds the rate only by the certified margin (0.01 / T), and near the goal the
    # slowest direction contracts at about tau = 0.1 / T: allow the time that takes.
    for x in starts * field.length_scale_ + field.goal_:
        result = rollout(field, x, 400 * field.time_scale_, goal=field.goal_,
                         goal_radius=1e-3 * field.length_scale_)
        assert result.reached, f'from {x} inside the region the field stalled'


def test_corrected_field_decreases_the_distance_to_the_goal(fitted):
    field, _ = fitted
    g = field.global_field()
    rng = np.random.default_rng(4)
    xs = field.goal_ + rng.normal(size=(500, 2)) * 5 * field.length_scale_
    rate = g.rate / field.time_scale_
    for x in xs:
        e = x - field.goal_
        assert e @ g.corrected(x) <= -rate * (e @ e) * (1 - 1e-9)
    # Where the learned field already decreases |x - goal|^2 fast enough, nothing changes.
    error = xs - field.goal_
    inward = xs[np.sum(error * field(xs), axis=1) <= -rate * np.sum(error ** 2, axis=1)]
    for x in inward[:20]:
        np.testing.assert_array_equal(g.corrected(x), field(x))


def test_closed_loop_keeps_the_demonstrated_motion(fitted):
    # From a demonstration start the trusted phase is the learned field itself.
    field, demos = fitted
    demo = demos[0]
    t_eval = demo.times - demo.times[0]
    plain = FieldSystem(field).simulate(demo.positions[0], demo.duration, t_eval=t_eval)
    closed = GlobalFieldSystem(field.global_field()).simulate(demo.positions[0], demo.duration,
                                                              t_eval=t_eval)
    assert closed.positions.shape == demo.positions.shape
    np.testing.assert_allclose(closed.positions, plain.positions, atol=1e-9)


def test_closed_loop_outputs_the_requested_times_across_switches(fitted):
    field, _ = fitted
    system = GlobalFieldSystem(field.global_field(trust_time=0.1))
    start = field.goal_ + np.array([4.0, -3.0]) * field.length_scale_
    t_eval = np.linspace(0.0, 10 * field.time_scale_, 400)
    result = system.simulate(start, t_eval[-1], t_eval=t_eval)
    np.testing.assert_allclose(result.times, t_eval, atol=1e-9)
    assert result.velocities.shape == result.positions.shape
    assert np.linalg.norm(result.positions[-1] - field.goal_) < 0.05 * field.length_scale_


def test_model_file_keeps_the_region_and_refuses_a_broken_one(fitted, tmp_path):
    field, _ = fitted
    path = tmp_path / 'm.npz'
    field.save(str(path))
    loaded = ContractingVectorField.load(str(path))
    np.testing.assert_array_equal(loaded.region_.radii, field.region_.radii)
    np.testing.assert_array_equal(loaded.region_.centres, field.region_.centres)
    x = field.goal_ + 0.3 * field.length_scale_
    np.testing.assert_array_equal(loaded.global_field()(x), field.global_field()(x))
    arrays = dict(field.region_.to_arrays())
    arrays['region_radii'] = -arrays['region_radii']
    with pytest.raises(ValueError, match='inconsistent'):
        ConvergenceRegion.from_arrays(arrays, 2)
    blob = bytearray(field.to_bytes())
    with pytest.raises(ModelFileError):
        ContractingVectorField.from_bytes(bytes(blob[: len(blob) // 2]))


def test_moved_goal_moves_the_closed_loop(fitted):
    field, _ = fitted
    shift = np.array([2.0, -1.0])
    moved = field.with_goal(field.goal_ + shift)
    x = field.goal_ + np.array([3.0, 1.0]) * field.length_scale_
    np.testing.assert_allclose(moved.global_field().corrected(x + shift),
                               field.global_field().corrected(x), atol=1e-12)
    assert moved.global_field().inside(moved.goal_)


# Cases hypothesis found whose closed loop took longer than 30 T to the 1e-3 ball with the
# previous defaults (all samples, no contraction tube): f runs unchanged inside the certified
# region, where only its contraction margin bounds the rate.
SLOW_CASES = [(2, 163, 1e-3, 4.0, 'gaussian_separable'),     # 30.4 T
              (3, 876, 1e-3, 2.0, 'curl_free')]              # 27.9 / 17.5 / 47.9 T


def far_start_results(n_dims, seed, scale, far, kernel, horizon):
    """Closed-loop rollouts from 3 starts ``far`` length scales out, ``horizon`` in T."""
    demos = curved_demos(n_dims=n_dims, seed=seed, scale=scale, n_samples=120)
    field = ContractingVectorField(kernel=kernel, seed=seed, **QUICK).fit(demos)
    system = GlobalFieldSystem(field.global_field())
    rng = np.random.default_rng(seed)
    for _ in range(3):
        direction = rng.standard_normal(n_dims)
        start = field.goal_ + far * field.length_scale_ * direction / np.linalg.norm(direction)
        yield system.simulate(start, horizon * field.time_scale_, goal=field.goal_,
                              goal_radius=1e-3 * field.length_scale_)


@settings(max_examples=12, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(n_dims=st.sampled_from([2, 3]), seed=st.integers(0, 10_000),
       scale=st.sampled_from([1e-3, 1.0, 500.0]), far=st.floats(2.0, 20.0),
       kernel=st.sampled_from(['curl_free', 'gaussian_separable']))
@example(*SLOW_CASES[0])
@example(*SLOW_CASES[1])
def test_random_demonstrations_far_starts_reach_the_goal(n_dims, seed, scale, far, kernel):
    # Convergence is what the closed loop guarantees, not a time: 100 T, not the paper's 30 T
    # (which test_lasa_convergence asserts on the 30 LASA shapes; the slow cases are below).
    for result in far_start_results(n_dims, seed, scale, far, kernel, horizon=100):
        assert result.reached, (f'{n_dims}-D start {far:.1f} length scales out did not reach '
                                f'the goal: ended {result.final_position} ({result.message})')


def test_two_equilibria_each_demonstration_reaches_its_own():
    # Demonstrations ending at two attractors: the goal (0, 0) and a second equilibrium.
    other = np.array([4.0, 0.0])
    first = curved_demos(n_demos=2, seed=1)
    second = [type(d)(other + (d.positions - d.positions[-1]) * np.array([-1.0, 1.0]), d.times)
              for d in curved_demos(n_demos=2, seed=2)]
    field = ContractingVectorField(kernel='gaussian_separable', **QUICK).fit(
        first + second, goal=np.zeros(2), equilibria=[other])
    assert np.linalg.norm(field(other)) < 1e-9
    system = GlobalFieldSystem(field.global_field())
    for demos, target in ((first, np.zeros(2)), (second, other)):
        for d in demos:
            result = system.simulate(d.positions[0], 30 * field.time_scale_, goal=target,
                                     goal_radius=1e-2)
            assert result.reached, f'a demonstration to {target} ended at {result.final_position}'
    # Far starts end at one of the two (which one is not part of the guarantee).
    rng = np.random.default_rng(0)
    for x in rng.normal(size=(6, 2)) * 5:
        end = system.simulate(x, 60 * field.time_scale_).final_position
        assert min(np.linalg.norm(end), np.linalg.norm(end - other)) < 1e-2, end


@pytest.mark.parametrize('case', SLOW_CASES)
def test_slow_final_approach_found_by_the_property_test(case):
    # With the average and the contraction tube both now arrive within the paper's 30 T; the
    # design does not promise a time in general (README), so the property above allows 100 T.
    assert all(result.reached for result in far_start_results(*case, horizon=30))
