"""The DMP baseline (movement_primitives) on the real LASA data."""

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.baselines import (average_demonstration, DMPSystem, evaluate_dmp,
                                          fit_dmp)
from cvf_ros.evaluation.metrics import METRIC_KEYS
from cvf_ros.learning.demonstrations import Demonstration
import numpy as np
import pytest

GOAL = np.zeros(2)


@pytest.fixture(scope='module')
def angle():
    return load_lasa('Angle')


@pytest.fixture(scope='module')
def angle_fit(angle):
    return fit_dmp(angle[:4], GOAL)


def test_average_of_identical_demos_is_the_demo():
    times = np.linspace(0.0, 2.0, 50)
    positions = np.stack([np.sin(times), times ** 2], axis=1)
    demo = Demonstration(positions, times)
    base, average = average_demonstration([demo, demo])
    np.testing.assert_allclose(base, times)
    np.testing.assert_allclose(average, positions, atol=1e-12)


def test_average_uses_a_common_phase(angle):
    base, average = average_demonstration(angle[:4])
    assert average.shape == (1000, 2)
    assert base[-1] == pytest.approx(np.mean([d.duration for d in angle[:4]]))
    np.testing.assert_allclose(average[0], np.mean([d.positions[0] for d in angle[:4]], 0))
    np.testing.assert_allclose(average[-1], 0.0, atol=1e-9)


def test_dmp_reproduces_its_training_average(angle_fit):
    system = DMPSystem(angle_fit.dmp)
    result = system.simulate(angle_fit.average[0], angle_fit.times[-1], t_eval=angle_fit.times)
    assert result.positions.shape == angle_fit.average.shape
    error = np.linalg.norm(result.positions - angle_fit.average, axis=1)
    path_length = np.sum(np.linalg.norm(np.diff(angle_fit.average, axis=0), axis=1))
    # A 10-weight forcing term follows the ~80 mm average to a fraction of a millimetre.
    assert error.mean() < 0.3
    assert error.max() < 1.0
    assert error.mean() < 0.005 * path_length
    assert np.linalg.norm(result.final_position) < 0.5
    assert angle_fit.training_time < 1.0


def test_velocities_are_the_derivative_of_positions(angle_fit):
    result = DMPSystem(angle_fit.dmp).simulate(angle_fit.average[0], angle_fit.times[-1])
    numeric = np.gradient(result.positions, result.times, axis=0)
    speed = np.linalg.norm(result.velocities, axis=1)
    assert np.median(np.linalg.norm(numeric - result.velocities, axis=1)) < 0.02 * speed.max()


def test_new_start_and_goal_are_followed(angle_fit):
    system = DMPSystem(angle_fit.dmp)
    start = np.array([-30.0, 20.0])
    result = system.simulate(start, 30 * angle_fit.times[-1])
    np.testing.assert_array_equal(result.positions[0], start)
    assert np.linalg.norm(result.final_position - GOAL) < 1e-3
    fit = fit_dmp(load_lasa('Angle')[:4], goal=[10.0, 5.0])
    moved = DMPSystem(fit.dmp).simulate(start, 30 * fit.times[-1])
    np.testing.assert_allclose(moved.final_position, [10.0, 5.0], atol=1e-3)


def test_goal_event_is_interpolated_onto_the_ball(angle_fit):
    system = DMPSystem(angle_fit.dmp)
    t_eval = np.arange(0.0, 30.0, 0.01)
    result = system.simulate(angle_fit.average[0], 30.0, t_eval=t_eval, goal=GOAL,
                             goal_radius=1.0)
    assert result.reached
    assert 0.5 * angle_fit.times[-1] < result.time_to_goal < 2 * angle_fit.times[-1]
    assert np.linalg.norm(result.final_position) == pytest.approx(1.0, abs=1e-3)
    assert result.times[-1] == result.time_to_goal
    np.testing.assert_array_equal(result.times[:-1], t_eval[t_eval < result.time_to_goal])
    assert np.all(np.linalg.norm(result.positions[:-1], axis=1) >= 1.0)


def test_evaluate_dmp_on_angle(angle):
    metrics = evaluate_dmp(angle[:4], angle[4:], GOAL)
    assert set(metrics) == set(METRIC_KEYS) | {'TrainingTime'}
    # The paper's DMP on Angle: 4.10 / 7.40 / 5.53 / 8.74 (train/test position/velocity errors).
    assert 2.0 < metrics['TrainingTrajectoryError'] < 8.0
    assert 4.0 < metrics['TrainingVelocityError'] < 15.0
    assert 1.0 < metrics['TestTrajectoryError'] < 10.0
    assert metrics['DistanceToGoal'] < 5.0
    # Run for 30 T, the time-indexed DMP ends at its goal from every start.
    assert metrics['NumberReachedGoal'] == 7
    assert metrics['GridFractionReachedGoal'] == 1.0
    assert metrics['GridDistanceToGoal'] == pytest.approx(1.0, abs=1e-3)
    assert 0 < metrics['TrainingTime'] < 1.0
    assert 0 < metrics['IntegrationSpeed'] < 1.0


@pytest.mark.parametrize('kwargs, match', [
    ({'train_demos': []}, 'no demonstrations'),
    ({'n_weights_per_dim': 1}, 'n_weights_per_dim'),
    ({'goal': [0.0, 0.0, 0.0]}, 'goal has shape'),
])
def test_fit_dmp_rejects_bad_input(angle, kwargs, match):
    args = {'train_demos': angle[:4], 'goal': GOAL}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fit_dmp(**args)


def test_simulate_rejects_bad_input(angle_fit):
    system = DMPSystem(angle_fit.dmp)
    with pytest.raises(ValueError, match='start'):
        system.simulate([1.0, 2.0, 3.0], 1.0)
    with pytest.raises(ValueError, match='duration'):
        system.simulate([1.0, 2.0], -1.0)
    with pytest.raises(ValueError, match='goal is not'):
        system.simulate([1.0, 2.0], 1.0, goal_radius=1.0)
    with pytest.raises(ValueError, match='dt'):
        DMPSystem(angle_fit.dmp, dt=0.0)
