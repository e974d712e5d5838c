"""The controller with orientation: pose in, linear and angular command out, no ROS."""

import math

from cvf_ros.control.admission import AdmissionError, ModelSlot
from cvf_ros.control.policy import Limits, PolicyController, simulate
from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstration
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import fit_pose_field
import numpy as np
import pytest

DIMS = ['x', 'y', 'z', 'rx', 'ry', 'rz']
GOAL_Q = rotations.exp([math.pi, 0.0, 0.0])      # tool pointing down


def wrist_turns(n=3, samples=50, seed=0):
    """Straight 0.3 m moves with a 60 deg turn about the vertical, min-jerk, from rest."""
    rng = np.random.default_rng(seed)
    demos = []
    for k in range(n):
        t = np.linspace(0.0, 2.0, samples)
        tau = t / 2.0
        s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
        start = np.array([0.3, 0.0, 0.2]) + rng.uniform(-0.01, 0.01, 3)
        positions = start + s[:, None] * (np.array([0.5, 0.2, 0.2]) - start)
        turn = (1 - s)[:, None] * (np.array([0.0, 0.0, math.radians(60)])
                                   + rng.uniform(-0.03, 0.03, 3))
        q = rotations.multiply(rotations.exp(turn), GOAL_Q)
        demos.append(validate_demonstration(Demonstration(positions, t, name=f'turn[{k}]',
                                                          orientations=q)))
    return demos


@pytest.fixture(scope='module')
def model():
    field = ContractingVectorField(kernel='gaussian_separable', n_features=120, bandwidth=0.3,
                                   regularization=1e-4, seed=0)
    field, space, states = fit_pose_field(field, wrist_turns(), DIMS)
    return field, space


def controller_for(field, limits=None):
    models = ModelSlot(DIMS)
    models.install(field, 'test')
    return PolicyController(models, limits or Limits(200.0, 1.0, 2.0, max_angular_speed=1.0,
                                                     max_angular_accel=4.0))


def test_closed_loop_reaches_position_and_orientation_from_off_the_demonstrations(model):
    field, space = model
    controller = controller_for(field)
    start_q = rotations.multiply(rotations.exp([0.05, -0.04, math.radians(70)]), GOAL_Q)
    positions, orientations = simulate(controller, [0.33, -0.03, 0.21], 12.0,
                                       orientation0=start_q)
    goal = controller.models.current.goal[:3]
    assert np.linalg.norm(positions[-1] - goal) < 0.002
    assert math.degrees(rotations.angle_between(orientations[-1], GOAL_Q)) < 1.0
    assert np.allclose(np.linalg.norm(orientations, axis=1), 1.0, atol=1e-12)


def test_angular_command_keeps_its_limits(model):
    field, _ = model
    limits = Limits(100.0, 1.0, 2.0, max_angular_speed=0.2, max_angular_accel=0.5)
    controller = controller_for(field, limits)
    q = rotations.multiply(rotations.exp([0.0, 0.0, 1.2]), GOAL_Q)
    x = np.array([0.3, 0.0, 0.2])
    previous = np.zeros(3)
    for tick in range(300):
        now = tick / limits.rate_hz
        command = controller.command(x, now, now, q)
        angular = command[3:]
        assert np.linalg.norm(angular) <= limits.max_angular_speed * (1 + 1e-9)
        assert np.linalg.norm(angular - previous) <= limits.max_angular_change * (1 + 1e-9)
        previous = angular
        q = rotations.integrate(q, angular, 1.0 / limits.rate_hz)
        x = x + command[:3] / limits.rate_hz
    assert np.linalg.norm(previous) == pytest.approx(limits.max_angular_speed, rel=1e-6)


def test_the_angular_command_turns_towards_the_goal_orientation(model):
    field, space = model
    controller = controller_for(field, Limits(100.0, 10.0, 1e6, max_angular_speed=10.0,
                                              max_angular_accel=1e6))
    q = rotations.multiply(rotations.exp([0.0, 0.0, 0.5]), GOAL_Q)
    goal = controller.models.current.goal[:3]
    command = controller.command(goal + 1e-4, 0.0, 0.0, q)
    # The remaining turn is -0.5 rad about z: the angular velocity points that way.
    assert command[5] < 0 and abs(command[3]) < 0.5 * abs(command[5])


def test_goal_orientation_from_a_goal_pose_moves_the_attractor(model):
    field, _ = model
    controller = controller_for(field)
    new_q = rotations.multiply(rotations.exp([0.0, 0.0, -0.4]), GOAL_Q)
    new_goal = np.array([0.45, 0.25, 0.2])
    controller.models.move_goal(new_goal, new_q)
    start_q = rotations.multiply(rotations.exp([0.0, 0.0, 0.9]), GOAL_Q)
    positions, orientations = simulate(controller, [0.3, 0.0, 0.2], 15.0, orientation0=start_q)
    assert np.linalg.norm(positions[-1] - new_goal) < 0.002
    assert math.degrees(rotations.angle_between(orientations[-1], new_q)) < 1.0


def test_no_orientation_means_no_command(model):
    field, _ = model
    controller = controller_for(field)
    for tick in range(50):
        command = controller.command(np.array([0.3, 0.0, 0.2]), 0.0, 0.0, None)
    assert controller.state == 'no orientation'
    assert not command.any()


def test_a_model_without_orientation_is_refused_on_orientation_dims():
    demos = [Demonstration(d.positions, d.times, name=d.name) for d in wrist_turns(2)]
    field = ContractingVectorField(kernel='gaussian_separable', n_features=60, bandwidth=0.3,
                                   regularization=1e-4, seed=0).fit(demos)
    field.annotations['dims'] = ['x', 'y', 'z']
    with pytest.raises(AdmissionError, match='dims'):
        ModelSlot(DIMS).install(field, 'test')


def test_predicted_path_carries_the_orientation(model):
    field, space = model
    controller = controller_for(field)
    q = rotations.multiply(rotations.exp([0.0, 0.0, 0.8]), GOAL_Q)
    positions, orientations = controller.predict(np.array([0.3, 0.0, 0.2]), 0.0, 10.0, 200, q)
    assert positions.shape == (positions.shape[0], 3) and orientations.shape[1] == 4
    assert rotations.angle_between(orientations[0], q) < 1e-9
    assert math.degrees(rotations.angle_between(orientations[-1], GOAL_Q)) < 2.0
