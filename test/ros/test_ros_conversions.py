"""Message <-> numpy conversions: round trips and every rejection reason."""

import math

from cvf_ros.nodes.conversions import (check_dims, demonstration_to_path, path_to_arrays,
                                       path_to_demonstration, pose_to_position, pose_to_vector,
                                       rollout_to_path, seconds_to_stamp, stamp_to_seconds,
                                       twist_to_velocity, vector_to_displacement,
                                       velocity_to_twist)
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
import numpy as np
import pytest


def make_pose(x=0.1, y=-0.2, z=0.3, frame='world', w=1.0):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    msg.pose.orientation.w = w
    return msg


def test_check_dims_indices_and_errors():
    assert check_dims(['x', 'z']) == (0, 2)
    assert check_dims(('z', 'y', 'x')) == (2, 1, 0)
    with pytest.raises(ValueError, match='empty'):
        check_dims([])
    with pytest.raises(ValueError, match="unknown axis 'q'"):
        check_dims(['x', 'q'])
    with pytest.raises(ValueError, match='twice'):
        check_dims(['x', 'x'])


def test_stamp_round_trip():
    for t in (0.0, 1.5, 1_700_000_000.123456789, 12.999999999):
        assert abs(stamp_to_seconds(seconds_to_stamp(t)) - t) < 2e-9 * max(1.0, t / 1e9)
    stamp = seconds_to_stamp(3.9999999999)
    assert 0 <= stamp.nanosec <= 999_999_999
    with pytest.raises(ValueError):
        seconds_to_stamp(-1.0)
    with pytest.raises(ValueError):
        seconds_to_stamp(math.nan)


def test_pose_to_vector_selects_dims():
    pose = make_pose(1.0, 2.0, 3.0)
    assert pose_to_position(pose).tolist() == [1.0, 2.0, 3.0]
    assert pose_to_vector(pose, ['z', 'x']).tolist() == [3.0, 1.0]


@pytest.mark.parametrize('pose, reason', [
    (make_pose(x=math.nan), 'non-finite position'),
    (make_pose(y=math.inf), 'non-finite position'),
    (make_pose(z=-1e300), r'beyond 1e\+100 in magnitude'),
    (make_pose(w=0.0), 'zero-norm orientation'),
    (make_pose(w=math.nan), 'non-finite orientation'),
    (make_pose(frame='map'), "frame 'map', expected 'world'"),
])
def test_pose_rejections(pose, reason):
    with pytest.raises(ValueError, match=reason):
        pose_to_vector(pose, ['x', 'y'], expected_frame='world')


def test_empty_expected_frame_accepts_any():
    assert pose_to_vector(make_pose(frame='anything'), ['x'], expected_frame='').tolist() == [0.1]


def test_path_round_trip_keeps_positions_and_times():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(50, 2))
    times = 1_700_000_000.0 + np.cumsum(rng.uniform(0.005, 0.02, 50))
    msg = demonstration_to_path(positions, times, ['x', 'z'], 'world', base=[0.0, 7.0, 0.0])
    assert msg.poses[3].pose.position.y == 7.0
    got_positions, got_times = path_to_arrays(msg, ['x', 'z'], 'world')
    np.testing.assert_allclose(got_positions, positions)
    np.testing.assert_allclose(got_times, times, atol=2e-6)  # float64 seconds near 1.7e9
    demo = path_to_demonstration(msg, ['x', 'z'], name='d')
    assert demo.n_samples == 50 and demo.n_dims == 2 and demo.name == 'd'


def test_a_pose_sent_twice_in_a_path_counts_once():
    times = np.arange(6) * 0.1 + 1.0
    positions = np.c_[np.arange(6) * 0.01, np.zeros(6)]
    msg = demonstration_to_path(positions, times, ['x', 'y'], 'world')
    msg.poses.insert(3, msg.poses[2])
    got_positions, got_times = path_to_arrays(msg, ['x', 'y'])
    np.testing.assert_array_equal(got_positions, positions)
    np.testing.assert_allclose(got_times, times)
    msg.poses[3] = demonstration_to_path(positions[:1] + 1.0, times[2:3], ['x', 'y'],
                                         'world').poses[0]      # another pose, the same stamp
    with pytest.raises(ValueError, match='strictly increasing'):
        path_to_demonstration(msg, ['x', 'y'])


def test_path_rejections_name_the_pose():
    times = np.arange(5) * 0.1 + 1.0
    msg = demonstration_to_path(np.zeros((5, 2)), times, ['x', 'y'], 'world')
    msg.poses[2].pose.position.x = math.nan
    with pytest.raises(ValueError, match='pose 2 has a non-finite position'):
        path_to_arrays(msg, ['x', 'y'])
    msg = demonstration_to_path(np.zeros((5, 2)), times, ['x', 'y'], 'world')
    msg.poses[4].header.frame_id = 'map'
    with pytest.raises(ValueError, match="pose 4 is in frame 'map'"):
        path_to_arrays(msg, ['x', 'y'])
    msg = demonstration_to_path(np.zeros((5, 2)), np.zeros(5), ['x', 'y'], 'world')
    with pytest.raises(ValueError, match='path poses all carry the same timestamp'):
        path_to_arrays(msg, ['x', 'y'])
    msg = demonstration_to_path(np.zeros((1, 2)), times[:1], ['x', 'y'], 'world')
    with pytest.raises(ValueError, match='^path has 1 pose, at least 3 are needed$'):
        path_to_arrays(msg, ['x', 'y'])
    # Stamps 1 ns apart at the epoch: distinct, but one time in seconds.
    msg = demonstration_to_path(np.zeros((100, 2)), np.full(100, 1.7e9), ['x', 'y'], 'world')
    for k, pose in enumerate(msg.poses):
        pose.header.stamp.nanosec = k
    with pytest.raises(ValueError, match='^path poses span only 99 ns in all, too short'):
        path_to_arrays(msg, ['x', 'y'])
    msg = demonstration_to_path(np.zeros((5, 2)), times[::-1], ['x', 'y'], 'world')
    with pytest.raises(ValueError, match='strictly increasing'):
        path_to_demonstration(msg, ['x', 'y'])
    msg = demonstration_to_path(np.zeros((2, 2)), times[:2], ['x', 'y'], 'world')
    with pytest.raises(ValueError, match='at least 3'):
        path_to_demonstration(msg, ['x', 'y'])
    msg.poses = []
    with pytest.raises(ValueError, match='no poses'):
        path_to_arrays(msg, ['x', 'y'])


def test_twist_round_trip_and_rejections():
    stamp = seconds_to_stamp(5.0)
    msg = velocity_to_twist(np.array([0.5, -0.25]), ['x', 'z'], stamp, 'world')
    assert (msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z) == (0.5, 0.0, -0.25)
    assert msg.header.frame_id == 'world' and msg.header.stamp.sec == 5
    assert twist_to_velocity(msg, 'world').tolist() == [0.5, 0.0, -0.25]
    with pytest.raises(ValueError, match='not finite'):
        velocity_to_twist(np.array([math.nan, 0.0]), ['x', 'y'], stamp, 'world')
    with pytest.raises(ValueError, match='2 components'):
        velocity_to_twist(np.zeros(2), ['x', 'y', 'z'], stamp, 'world')
    bad = TwistStamped()
    bad.twist.angular.z = math.inf
    with pytest.raises(ValueError, match='not finite'):
        twist_to_velocity(bad)
    with pytest.raises(ValueError, match="frame 'world', expected 'map'"):
        twist_to_velocity(msg, 'map')


def test_displacement_is_a_finite_vector_in_the_expected_frame():
    msg = Vector3Stamped()
    msg.vector.x, msg.vector.z = 0.02, -0.01
    assert vector_to_displacement(msg, 'world').tolist() == [0.02, 0.0, -0.01]   # no frame
    msg.header.frame_id = 'world'
    assert vector_to_displacement(msg, 'world').tolist() == [0.02, 0.0, -0.01]
    with pytest.raises(ValueError, match="frame 'world', expected 'map'"):
        vector_to_displacement(msg, 'map')
    msg.vector.y = math.nan
    with pytest.raises(ValueError, match='displacement is not finite'):
        vector_to_displacement(msg)


def test_rollout_to_path_fills_other_axes_and_stamps():
    points = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 3.0]])
    msg = rollout_to_path(points, ['x', 'y'], seconds_to_stamp(10.0), 'world',
                          base=np.array([9.0, 9.0, 4.0]), dt=0.5)
    assert len(msg.poses) == 3
    assert [p.pose.position.z for p in msg.poses] == [4.0, 4.0, 4.0]
    assert msg.poses[1].pose.position.y == 2.0
    assert [stamp_to_seconds(p.header.stamp) for p in msg.poses] == [10.0, 10.5, 11.0]
    with pytest.raises(ValueError, match='not finite'):
        rollout_to_path(np.array([[math.nan, 0.0]]), ['x', 'y'], seconds_to_stamp(0.0), 'w')
    with pytest.raises(ValueError, match='shape'):
        rollout_to_path(np.zeros((3, 3)), ['x', 'y'], seconds_to_stamp(0.0), 'w')
