"""Quaternion maths and the pose state: properties checked on random rotations, no ROS."""

import math

from core_helpers import curved_demos
from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import (Demonstration, end_spread_note,
                                             validate_demonstration)
from cvf_ros.learning.pose_space import (learned_states, MIN_ORIENTATION_SCALE,
                                         ORIENTATION_WEIGHT, PoseSpace, split_dims)
import numpy as np
import pytest


def random_quaternions(rng, n):
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_product_composes_rotations_in_the_ros_convention():
    rng = np.random.default_rng(0)
    a, b = random_quaternions(rng, 2)
    assert np.allclose(rotation_matrix(rotations.multiply(a, b)),
                       rotation_matrix(a) @ rotation_matrix(b))
    # 90 deg about z turns x onto y.
    quarter = rotations.exp([0.0, 0.0, math.pi / 2])
    assert np.allclose(rotation_matrix(quarter) @ [1, 0, 0], [0, 1, 0])


def test_log_inverts_exp_and_ignores_the_hemisphere():
    rng = np.random.default_rng(1)
    q = random_quaternions(rng, 500)
    r = rotations.log(q)
    assert np.all(np.linalg.norm(r, axis=1) <= math.pi + 1e-12)
    back = rotations.exp(r)
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0)
    assert np.allclose(rotations.log(-q), r)
    tiny = rotations.exp([1e-9, -2e-9, 0.0])
    assert np.allclose(rotations.log(tiny), [1e-9, -2e-9, 0.0], atol=1e-18)


def test_left_jacobian_maps_rotation_vector_rates_to_world_angular_velocity():
    rng = np.random.default_rng(2)
    for _ in range(20):
        r = rng.uniform(-1.5, 1.5, 3)
        rate = rng.standard_normal(3)
        h = 1e-6
        ahead = rotation_matrix(rotations.exp(r + h * rate))
        behind = rotation_matrix(rotations.exp(r - h * rate))
        derivative = (ahead - behind) / (2 * h)
        skew = derivative @ rotation_matrix(rotations.exp(r)).T
        omega = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        assert np.allclose(rotations.left_jacobian(r) @ rate, omega, atol=1e-6)


def test_integration_stays_unit_and_turns_at_the_commanded_rate():
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for _ in range(10000):
        q = rotations.integrate(q, [0.0, 0.0, 0.5], 0.002)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    assert np.allclose(rotations.log(q), [0.0, 0.0, 10.0 - 4 * math.pi], atol=1e-9)


def test_mean_orientation_has_zero_mean_log_across_hemispheres():
    rng = np.random.default_rng(3)
    centre = rotations.exp([0.3, -0.2, 1.0])
    q = rotations.multiply(rotations.exp(rng.normal(0, 0.1, (50, 3))), centre)
    q[::2] *= -1.0
    mean = rotations.mean_orientation(q)
    assert np.allclose(np.mean(rotations.log(rotations.multiply(q, rotations.conjugate(mean))),
                               axis=0), 0.0, atol=1e-10)
    assert rotations.angle_between(mean, centre) < 0.05


@pytest.mark.parametrize('q, reason', [
    ([0, 0, 0, 0], 'zero norm'), ([0, 0, 0, 1.2], 'norm 1.2'), ([math.nan, 0, 0, 1], 'finite'),
    ([0, 0, math.inf, 1], 'finite')])
def test_bad_quaternions_are_refused_with_the_reason(q, reason):
    assert reason in rotations.quaternion_rejection(q)
    with pytest.raises(ValueError, match=reason):
        rotations.check_quaternions(np.array([[0, 0, 0, 1.0], q]), 'orientation')
    demo = Demonstration(np.zeros((3, 1)) + [[0], [1], [2]], np.arange(3.0),
                         orientations=np.array([[0, 0, 0, 1.0], q, [0, 0, 0, 1.0]]))
    with pytest.raises(ValueError, match='sample 1'):
        validate_demonstration(demo)


def test_nearly_unit_quaternions_are_renormalised():
    q = rotations.check_quaternions([0, 0, 0, 1.004])
    assert np.allclose(q, [0, 0, 0, 1.0])


@pytest.mark.parametrize('dims, expected', [
    ('x,y', ((0, 1), False)), (['z'], ((2,), False)),
    (['x', 'y', 'z', 'rx', 'ry', 'rz'], ((0, 1, 2), True)), ('x,rx,ry,rz', ((0,), True))])
def test_dims_name_position_axes_then_orientation(dims, expected):
    assert split_dims(dims) == expected


@pytest.mark.parametrize('dims, reason', [
    ('x,rx', 'all of rx, ry, rz'), ('rx,ry,rz', 'position axis'), ('rx,ry,rz,x', 'after'),
    ('x,q', 'unknown axis'), ('x,x', 'twice'), ('', 'empty')])
def test_bad_dims_are_refused(dims, reason):
    with pytest.raises(ValueError, match=reason):
        split_dims(dims)


def turning_demos(rng, n=3):
    goal_q = rotations.exp([0.1, 0.2, -0.3])
    demos = []
    for k in range(n):
        t = np.linspace(0.0, 2.0, 60)
        s = 1.0 - (t / 2.0) ** 2 * (3 - t)
        start_r = np.array([0.0, 0.0, math.pi / 2]) + rng.normal(0, 0.05, 3)
        r = start_r * s[:, None]
        q = rotations.multiply(rotations.exp(r), goal_q)
        q[::3] *= -1.0   # the sign of a quaternion carries no meaning
        p = np.array([0.3, 0.1, 0.2]) * s[:, None] + [0.5, 0.0, 0.1]
        demos.append(validate_demonstration(Demonstration(p, t, name=f'd{k}', orientations=q)))
    return demos, goal_q


def test_space_fits_goal_and_scale_and_round_trips_poses():
    demos, goal_q = turning_demos(np.random.default_rng(4))
    space = PoseSpace.from_demonstrations('x,y,z,rx,ry,rz', demos)
    assert rotations.angle_between(space.goal_orientation, goal_q) < 1e-9
    states = space.encode(demos)
    assert all(s.n_dims == 6 for s in states)
    assert np.allclose(np.mean([s.positions[-1, 3:] for s in states], axis=0), 0.0, atol=1e-9)
    # The scale makes the orientation part ORIENTATION_WEIGHT times the position part (RMS).
    pos = np.concatenate([s.positions[:, :3] - s.positions[-1, :3] for s in states])
    rot = np.concatenate([s.positions[:, 3:] for s in states])
    ratio = np.sqrt(np.mean(np.sum(rot ** 2, 1)) / np.mean(np.sum(pos ** 2, 1)))
    assert 0.8 * ORIENTATION_WEIGHT < ratio < 1.25 * ORIENTATION_WEIGHT
    back = space.orientations(states[0].positions)
    assert np.allclose(np.abs(np.sum(back * demos[0].orientations, axis=1)), 1.0)
    again = PoseSpace.from_annotations(space.annotations(), 6)
    assert np.allclose(again.states(demos[1].positions, demos[1].orientations),
                       states[1].positions)


def turns_in_place(rng, n=4, noise=2e-4):
    """Return n demonstrations of a wrist turning 90 deg on the spot (a valve), 0.2 mm noise."""
    demos = []
    for k in range(n):
        t = np.linspace(0.0, 3.0, 150)
        s = 1.0 - (10 * (t / 3) ** 3 - 15 * (t / 3) ** 4 + 6 * (t / 3) ** 5)
        start_r = np.array([0.0, 0.0, math.pi / 2]) + rng.normal(0, 0.1, 3)
        q = rotations.exp(start_r * s[:, None])
        p = np.array([0.4, 0.0, 0.3]) + rng.normal(0, noise, (t.size, 3))
        demos.append(validate_demonstration(Demonstration(p, t, name=f'd{k}', orientations=q)))
    return demos


def test_a_turn_in_place_is_learned_as_the_motion_not_against_the_position_noise():
    from cvf_ros.learning.field import ContractingVectorField

    demos = turns_in_place(np.random.default_rng(0))
    space = PoseSpace.from_demonstrations('x,y,z,rx,ry,rz', demos)
    # Scaled to the positions' noise, the turn would be the noise's size; floored, it is a turn
    # of a point 5 cm out.
    assert space.orientation_scale == MIN_ORIENTATION_SCALE
    states = space.encode(demos)
    field = ContractingVectorField(n_features=100, kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-3, seed=0).fit(states)
    # The noise is most of what is left to fit, not the turn (a field that learned only its
    # pull home has a relative error of 1).
    assert field.fit_report_['fit_error'] < 0.5
    # Their positions end 0.2 mm apart, noise against the turn: no spread to warn of.
    assert end_spread_note(demos) is not None
    assert end_spread_note(demos, states=learned_states('x,y,z,rx,ry,rz', demos)) is None
    assert learned_states('x,y,z', demos) is None


def test_a_tool_held_pointing_down_has_its_orientation_noise_kept_small():
    from cvf_ros.learning.field import ContractingVectorField

    rng = np.random.default_rng(2)
    down = rotations.exp([math.pi, 0.0, 0.0])
    demos = []
    for k, demo in enumerate(curved_demos(n_dims=3, n_demos=3, scale=0.3)):
        # 0.5 deg of orientation noise per axis and nothing else: the tool does not turn.
        noise = rotations.exp(rng.normal(0.0, math.radians(0.5), (demo.n_samples, 3)))
        demos.append(validate_demonstration(Demonstration(
            demo.positions, demo.times, name=f'd{k}',
            orientations=rotations.multiply(noise, down))))
    space = PoseSpace.from_demonstrations('x,y,z,rx,ry,rz', demos)
    # The RMS rule alone (the angle floored at 0.1 rad) made the scale 10 x the motion's RMS
    # distance per rad, the noise then a tenth of the motion, sample to sample.
    assert space.orientation_scale == MIN_ORIENTATION_SCALE
    field = ContractingVectorField(n_features=100, kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-3, seed=0).fit(space.encode(demos))
    # The positions' motion is what is fitted, not the orientation's noise blown up (above 0.8
    # at a scale of 1 m/rad or more; the positions alone 0.08).
    assert field.fit_report_['fit_error'] < 0.4


def test_command_is_world_angular_velocity_of_the_state_velocity():
    demos, _ = turning_demos(np.random.default_rng(5))
    space = PoseSpace.from_demonstrations('x,y,z,rx,ry,rz', demos)
    state = space.states([0.1, 0.2, 0.3], rotations.exp([0.2, 0.5, 1.0]))
    velocity = np.array([0.01, 0.02, 0.03, 0.3, -0.2, 0.1])
    command = space.command(state, velocity)
    assert np.allclose(command[:3], velocity[:3])
    dt = 1e-6
    q_now = space.orientations(state)
    q_next = space.orientations(state + dt * velocity)
    turn = rotations.log(rotations.multiply(q_next, rotations.conjugate(q_now))) / dt
    assert np.allclose(command[3:], turn, atol=1e-5)


def test_demonstrations_turning_near_pi_from_the_goal_are_refused():
    t = np.linspace(0, 1, 20)
    r = np.outer(1 - t, [0, 0, 0.95 * math.pi])
    demo = validate_demonstration(Demonstration(np.outer(1 - t, [1.0, 0, 0]), t,
                                                orientations=rotations.exp(r)))
    with pytest.raises(ValueError, match='discontinuous at 180'):
        PoseSpace.from_demonstrations(['x', 'rx', 'ry', 'rz'], [demo])


def test_models_without_orientation_keep_their_meaning():
    assert not PoseSpace.from_annotations({'dims': ['x', 'y']}, 2).has_orientation
    identity = PoseSpace.from_annotations({}, 8)
    x = np.arange(8.0)
    assert identity.states(x) is not None and np.array_equal(identity.states(x), x)
    assert np.array_equal(identity.command(x, x), x)
    with pytest.raises(ValueError, match='orientation goal'):
        PoseSpace.from_annotations({'dims': ['x', 'rx', 'ry', 'rz']}, 4)


def test_the_ticks_scalar_forms_equal_the_vectorised_ones():
    demos, _ = turning_demos(np.random.default_rng(6))
    space = PoseSpace.from_demonstrations('x,y,z,rx,ry,rz', demos)
    rng = np.random.default_rng(7)
    for q in list(random_quaternions(rng, 200)) + [space.goal_orientation,
                                                   -space.goal_orientation]:
        p = rng.standard_normal(3)
        np.testing.assert_allclose(space.state(p, q), space.states(p, q), atol=1e-12)
        state, velocity = space.states(p, q), rng.standard_normal(6)
        expected = np.concatenate([velocity[:3], rotations.left_jacobian(
            space.rotation_vectors(state)) @ (velocity[3:] / space.orientation_scale)])
        np.testing.assert_allclose(space.command(state, velocity), expected, atol=1e-12)
