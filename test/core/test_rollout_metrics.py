"""Rollouts (solve_ivp) and the paper's metrics, checked against closed-form solutions."""

import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.metrics import (dtw_distances, dtw_to_demonstrations, evaluate_field,
                                        FieldSystem, grid_starts, METRIC_KEYS, reproduce,
                                        sampling_period)
from cvf_ros.evaluation.rollout import rollout, rollout_batch
from cvf_ros.learning.demonstrations import Demonstration
from dtaidistance import dtw_ndim
import numpy as np
import pytest
from scipy.linalg import expm

RATE = 2.0                    # 1/s, of the linear test fields x' = -RATE (x - goal)
GOAL = np.zeros(2)


def contracting(x):
    return -RATE * np.asarray(x)


def exponential_demos(starts, duration=2.0, n_samples=101, rate=RATE):
    """Demonstrations that are exact solutions of x' = -rate x, with exact velocities."""
    times = np.linspace(0.0, duration, n_samples)
    demos = []
    for i, start in enumerate(np.asarray(starts, dtype=float)):
        positions = start[None, :] * np.exp(-rate * times)[:, None]
        demos.append(Demonstration(positions, times, -rate * positions, f'exp[{i}]'))
    return demos


STARTS = [[10.0, 0.0], [0.0, 20.0], [-15.0, 5.0], [8.0, -8.0], [12.0, 12.0], [-5.0, -20.0],
          [30.0, 1.0]]


# --- rollout ------------------------------------------------------------------------------------


def test_rollout_matches_the_matrix_exponential():
    a = np.array([[-1.0, 3.0], [-3.0, -1.0]])          # a contracting spiral
    start = np.array([4.0, -2.0])
    t_eval = np.linspace(0.0, 3.0, 31)
    result = rollout(lambda x: a @ x, start, 3.0, t_eval=t_eval)
    exact = np.array([expm(a * t) @ start for t in t_eval])
    assert result.success and not result.reached and np.isnan(result.time_to_goal)
    np.testing.assert_array_equal(result.times, t_eval)
    np.testing.assert_allclose(result.positions, exact, rtol=1e-5, atol=1e-5)


def test_goal_event_stops_on_the_ball():
    start = np.array([6.0, 8.0])                       # |start| = 10
    result = rollout(contracting, start, 10.0, goal=GOAL, goal_radius=1.0)
    assert result.reached
    assert result.time_to_goal == pytest.approx(np.log(10.0) / RATE, rel=1e-5)
    assert np.linalg.norm(result.final_position) == pytest.approx(1.0, abs=1e-6)
    assert result.times[-1] == result.time_to_goal
    # With t_eval: the requested times before the event, then the event itself.
    t_eval = np.linspace(0.0, 10.0, 101)
    sampled = rollout(contracting, start, 10.0, t_eval=t_eval, goal=GOAL, goal_radius=1.0)
    assert sampled.time_to_goal == pytest.approx(result.time_to_goal, rel=1e-6)
    np.testing.assert_array_equal(sampled.times[:-1], t_eval[t_eval < sampled.time_to_goal])
    np.testing.assert_allclose(np.linalg.norm(sampled.positions[:-1], axis=1),
                               10.0 * np.exp(-RATE * sampled.times[:-1]), rtol=1e-5)


def test_run_that_ends_before_the_first_requested_time():
    # The goal ball is entered at t = ln(10) / 2 = 1.15 s, before t_eval's first time: the
    # rollout holds the event alone (scipy leaves its t and y as empty lists then).
    start = np.array([6.0, 8.0])
    result = rollout(contracting, start, 10.0, t_eval=[5.0, 6.0], goal=GOAL, goal_radius=1.0)
    assert result.reached and result.times.tolist() == [result.time_to_goal]
    assert result.positions.shape == (1, 2)
    assert np.linalg.norm(result.final_position) == pytest.approx(1.0, abs=1e-6)
    # A stop event before the first requested time (|x| = 5 at t = ln(2) / 2): the event alone.
    stopped = rollout(contracting, start, 10.0, t_eval=[5.0, 6.0],
                      stop=lambda x: float(np.linalg.norm(x)) - 5.0)
    assert not stopped.reached and stopped.message == 'stop event'
    assert stopped.times == pytest.approx([np.log(2.0) / RATE], rel=1e-5)
    assert np.linalg.norm(stopped.final_position) == pytest.approx(5.0, rel=1e-5)
    # x' = x^2 from 1 blows up at t = 1, before t = 1.5: a failure that keeps the start.
    failed = rollout(lambda x: x ** 2, [1.0], 2.0, t_eval=[1.5])
    assert not failed.success and failed.positions.tolist() == [[1.0]]


def test_goal_not_reached_within_the_horizon():
    result = rollout(contracting, [100.0, 0.0], 1.0, goal=GOAL, goal_radius=1.0)
    assert not result.reached and np.isnan(result.time_to_goal)
    assert result.final_position[0] == pytest.approx(100.0 * np.exp(-RATE), rel=1e-5)
    moved_goal = rollout(lambda x: -RATE * (x - 50.0), [100.0, 50.0], 5.0,
                         goal=[50.0, 50.0], goal_radius=1.0)
    assert moved_goal.time_to_goal == pytest.approx(np.log(50.0) / RATE, rel=1e-5)


def test_start_inside_the_ball_is_reached_at_zero():
    result = rollout(contracting, [0.3, 0.0], 5.0, goal=GOAL, goal_radius=1.0)
    assert result.reached and result.time_to_goal == 0.0
    assert result.positions.shape == (1, 2)


def test_solver_failure_is_reported_not_raised():
    # x' = x^2 from 1 blows up at t = 1.
    result = rollout(lambda x: x ** 2, [1.0], 2.0)
    assert not result.success
    assert result.times[-1] < 1.0 + 1e-3
    assert result.message
    at_start = rollout(lambda x: np.full(2, np.nan), [1.0, 1.0], 1.0)
    assert not at_start.success and 'non-finite' in at_start.message
    assert at_start.positions.shape == (1, 2)


def test_rollout_batch():
    starts = np.array([[1.0, 2.0], [3.0, -4.0], [0.0, 5.0]])
    results = rollout_batch(contracting, starts, 1.0, t_eval=[0.0, 0.5, 1.0])
    assert len(results) == 3
    for start, result in zip(starts, results):
        np.testing.assert_allclose(result.positions[-1], start * np.exp(-RATE), rtol=1e-5)
    with pytest.raises(ValueError, match='starts'):
        rollout_batch(contracting, [1.0, 2.0], 1.0)


@pytest.mark.parametrize('kwargs, match', [
    ({'start': [np.nan, 1.0]}, 'start is not finite'),
    ({'start': [[1.0, 2.0]]}, 'start must have shape'),
    ({'start': 'ab'}, 'start'),
    ({'duration': 0.0}, 'duration'),
    ({'duration': -1.0}, 'duration'),
    ({'duration': float('inf')}, 'duration'),
    ({'t_eval': [0.0, 2.0]}, 't_eval must lie'),
    ({'t_eval': [0.5, 0.2]}, 'strictly increasing'),
    ({'t_eval': []}, 't_eval is empty'),
    ({'goal_radius': 1.0}, 'goal is not'),
    ({'goal': [0.0, 0.0], 'goal_radius': -1.0}, 'goal_radius'),
    ({'goal': [0.0, 0.0, 0.0], 'goal_radius': 1.0}, 'goal has shape'),
    ({'field': lambda x: np.zeros(3)}, r'returned shape \(3,\)'),
])
def test_rollout_rejects_bad_input(kwargs, match):
    args = {'field': contracting, 'start': [1.0, 1.0], 'duration': 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        rollout(**args)


# --- metrics on closed-form systems -------------------------------------------------------------


def test_exact_field_has_zero_reproduction_error_and_closed_form_goal_metrics():
    demos = exponential_demos(STARTS)
    metrics = evaluate_field(contracting, demos[:4], demos[4:], GOAL)
    assert tuple(metrics) == METRIC_KEYS
    for key in ('TrainingTrajectoryError', 'TestTrajectoryError'):
        assert metrics[key] < 1e-4
    for key in ('TrainingVelocityError', 'TestVelocityError'):
        assert metrics[key] < 1e-3
    norms = np.linalg.norm(STARTS, axis=1)
    assert metrics['DistanceToGoal'] == pytest.approx(np.mean(norms) * np.exp(-2 * RATE),
                                                      rel=1e-4)
    assert metrics['NumberReachedGoal'] == 7
    assert metrics['DurationToGoal'] == pytest.approx(np.mean(np.log(norms)) / RATE, rel=1e-5)
    # The grid: 4 x 4 over the bounding box of all samples (which includes the goal).
    grid = grid_starts(demos)
    outside = np.linalg.norm(grid, axis=1) >= 1.0
    assert metrics['GridFractionReachedGoal'] == 1.0
    assert metrics['GridDuration'] == pytest.approx(
        np.mean(np.where(outside, np.log(np.linalg.norm(grid, axis=1)) / RATE, 0.0)), rel=1e-5)
    # Every grid rollout stops on the 1 mm ball: the paper's 1.00.
    assert metrics['GridDistanceToGoal'] == pytest.approx(
        np.mean(np.where(outside, 1.0, np.linalg.norm(grid, axis=1))), abs=1e-6)
    assert metrics['GridDTWD'] > 0
    assert 0 < metrics['IntegrationSpeed'] < 0.5


def test_offset_field_errors_match_the_closed_form():
    # x' = -a x + c from x0: xhat = x0 e^{-at} + (c/a)(1 - e^{-at}); the demo is x0 e^{-at}, so
    # |x - xhat| = |c|/a (1 - e^{-at}) and |v - f(xhat)| = |c| e^{-at}.
    c = np.array([3.0, -4.0])                          # |c| = 5
    demos = exponential_demos(STARTS)
    metrics = evaluate_field(lambda x: -RATE * x + c, demos[:4], demos[4:], GOAL)
    t = demos[0].times
    traj = np.mean(5.0 / RATE * (1 - np.exp(-RATE * t)))
    vel = np.mean(5.0 * np.exp(-RATE * t))
    for split in ('Training', 'Test'):
        assert metrics[f'{split}TrajectoryError'] == pytest.approx(traj, rel=1e-4)
        assert metrics[f'{split}VelocityError'] == pytest.approx(vel, rel=1e-4)
    # The field's equilibrium p = c/a = (1.5, -2) is 2.5 mm from the goal: no demo start's
    # rollout reaches the 1 mm ball; a grid rollout, a straight segment from its start to p, does
    # only if that segment passes within 1 mm of the goal.
    assert metrics['NumberReachedGoal'] == 0
    assert np.isnan(metrics['DurationToGoal'])
    p = c / RATE
    grid = grid_starts(demos)
    along = np.clip(np.einsum('ij,ij->i', -grid, p - grid)
                    / np.einsum('ij,ij->i', p - grid, p - grid), 0.0, 1.0)
    closest = np.linalg.norm(grid + along[:, None] * (p - grid), axis=1)
    reached = closest < 1.0
    assert 0 < reached.sum() < 16                      # both cases occur on this grid
    assert metrics['GridFractionReachedGoal'] == pytest.approx(reached.mean())
    assert metrics['GridDistanceToGoal'] == pytest.approx(
        np.mean(np.where(reached, 1.0, 2.5)), rel=1e-4)


def test_train_and_test_errors_come_from_their_own_demos():
    demos = exponential_demos(STARTS)
    slower = exponential_demos(STARTS, rate=RATE / 2)
    metrics = evaluate_field(contracting, demos[:4], slower[4:], GOAL)
    assert metrics['TrainingTrajectoryError'] < 1e-4
    assert metrics['TestTrajectoryError'] > 1.0
    no_test = evaluate_field(contracting, demos, [], GOAL)
    assert np.isnan(no_test['TestTrajectoryError']) and np.isnan(no_test['TestVelocityError'])
    assert no_test['NumberReachedGoal'] == 7


def test_unstable_field_reaches_nothing():
    demos = exponential_demos(STARTS, duration=0.5, n_samples=26)
    metrics = evaluate_field(lambda x: 0.2 * x, demos[:4], demos[4:], GOAL)
    assert metrics['NumberReachedGoal'] == 0
    assert metrics['GridFractionReachedGoal'] == 0.0
    assert np.isnan(metrics['GridDuration'])
    assert metrics['GridDistanceToGoal'] > 100.0


def test_grid_starts():
    demos = exponential_demos(STARTS)
    grid = grid_starts(demos)
    assert grid.shape == (16, 2)
    lo = np.min(STARTS + [[0.0, 0.0]], axis=0)
    hi = np.max(STARTS + [[0.0, 0.0]], axis=0)
    np.testing.assert_allclose(grid.min(0), lo, atol=1e-6)
    np.testing.assert_allclose(grid.max(0), hi, atol=1e-6)
    np.testing.assert_allclose(np.unique(grid[:, 0]), np.linspace(lo[0], hi[0], 4), atol=1e-6)
    assert len({tuple(p) for p in grid}) == 16
    three = [Demonstration(np.random.default_rng(0).normal(size=(10, 3)), np.arange(10.0))]
    assert grid_starts(three, 3).shape == (27, 3)
    with pytest.raises(ValueError, match='grid_size'):
        grid_starts(demos, 1)


def test_dtw_is_the_sum_of_euclidean_distances():
    # A straight demo along x, and a copy shifted by 3 mm in y: every matched pair is >= 3 mm
    # apart and the diagonal path matches N pairs at exactly 3 mm, so DTW = 3 N.
    times = np.linspace(0.0, 1.0, 200)
    line = np.stack([np.linspace(0.0, 50.0, 200), np.zeros(200)], axis=1)
    demo = Demonstration(line, times)
    assert dtw_to_demonstrations(line, [demo]) == pytest.approx(0.0)
    assert dtw_to_demonstrations(line + [0.0, 3.0], [demo]) == pytest.approx(600.0)
    # The minimum over demonstrations.
    far = Demonstration(line + [0.0, 10.0], times)
    assert dtw_to_demonstrations(line + [0.0, 8.0], [demo, far]) == pytest.approx(400.0)


def test_parallel_dtw_matrix_equals_pairwise_dtw():
    rng = np.random.default_rng(1)
    demos = [Demonstration(np.cumsum(rng.normal(size=(300, 2)), 0), np.arange(300.0))
             for _ in range(3)]
    trajectories = [np.cumsum(rng.normal(size=(k, 2)), 0) for k in (50, 400, 1200)]
    expected = [min(dtw_ndim.distance(t, d.positions, use_c=True, inner_dist='euclidean')
                    for d in demos) for t in trajectories]
    np.testing.assert_allclose(dtw_distances(trajectories, demos), expected, rtol=1e-10)


def test_sampling_period():
    demos = exponential_demos(STARTS[:2], duration=2.0, n_samples=101)
    assert sampling_period(demos) == pytest.approx(0.02)


def test_progress_is_reported():
    demos = exponential_demos(STARTS[:3], duration=1.0, n_samples=21)
    messages = []
    evaluate_field(contracting, demos[:2], demos[2:], GOAL, progress=messages.append)
    assert len(messages) == 4 and 'reproducing 3' in messages[0]


@pytest.mark.parametrize('kwargs, match', [
    ({'goal': None}, 'goal is required'),
    ({'goal': [0.0, 0.0, 0.0]}, 'goal has shape'),
    ({'goal_radius': 0.0}, 'goal_radius'),
    ({'grid_size': 1}, 'grid_size'),
    ({'train_demos': []}, 'no demonstrations'),
    ({'test_demos': [(np.zeros((5, 3)), np.arange(5.0))]}, 'test demonstration 0 has 3'),
    ({'field': 'not a field'}, 'callable'),
])
def test_evaluate_field_rejects_bad_input(kwargs, match):
    demos = exponential_demos(STARTS[:3], duration=1.0, n_samples=21)
    args = {'field': contracting, 'train_demos': demos[:2], 'test_demos': demos[2:],
            'goal': GOAL}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        evaluate_field(**args)


def test_lasa_evaluation_is_fast_and_sensible():
    # A plain stable linear field on the real Angle data: it goes straight to the goal, so it
    # reaches from everywhere but does not follow the angled demonstrations.
    demos = load_lasa('Angle')
    tic = time.perf_counter()
    metrics = evaluate_field(lambda x: -2.0 * x, demos[:4], demos[4:], GOAL)
    elapsed = time.perf_counter() - tic
    assert elapsed < 10.0
    assert metrics['NumberReachedGoal'] == 7
    assert metrics['GridFractionReachedGoal'] == 1.0
    assert metrics['GridDistanceToGoal'] == pytest.approx(1.0, abs=1e-6)
    assert 5.0 < metrics['TrainingTrajectoryError'] < 50.0
    # DurationToGoal: |x0| e^{-2t} = 1 mm.
    norms = [np.linalg.norm(d.positions[0]) for d in demos]
    assert metrics['DurationToGoal'] == pytest.approx(np.mean(np.log(norms)) / 2.0, rel=1e-5)
    # Straight lines sampled every 2.5 ms: thousands of mm of accumulated DTW, like the paper.
    assert 1e3 < metrics['GridDTWD'] < 1e5


def test_a_field_that_fails_mid_flight_gives_nan_errors_not_a_crash():
    demos = exponential_demos(STARTS[:3], duration=2.0, n_samples=41)

    def broken(x):
        return -RATE * x if np.linalg.norm(x) > 5.0 else np.full(2, np.nan)

    metrics = evaluate_field(broken, demos[:2], demos[2:], GOAL)
    assert np.isnan(metrics['TrainingTrajectoryError'])
    assert np.isnan(metrics['DistanceToGoal'])
    assert metrics['NumberReachedGoal'] == 0
    assert metrics['GridFractionReachedGoal'] == 0.0


def test_error_after_the_rest_starts_where_the_demonstration_moves():
    from cvf_ros.evaluation.benchmark import after_rest_error

    # x' = -x from (1, 1), after 0.3 s at rest: the field reproduces the motion exactly once
    # started where it moves, and leads it by 0.3 s when started at the first sample.
    t = np.arange(0.0, 3.0, 0.01)
    motion = np.exp(-t)[:, None] * np.ones((1, 2))
    positions = np.vstack([np.ones((30, 2)), motion[1:]])
    demo = Demonstration(positions, np.arange(len(positions)) * 0.01)
    system = FieldSystem(lambda x: -x, rtol=1e-9, atol=1e-12)
    assert after_rest_error(system, [demo]) < 1e-3
    assert reproduce(system, [demo]).trajectory_errors[0] > 0.05
