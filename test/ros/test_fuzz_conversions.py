"""
Property tests (hypothesis) of every message <-> array converter and of model-blob decoding.

Each converter gets arbitrary values (NaN, Inf, huge, tiny, out-of-range stamps, other frames,
wrong shapes) and must either return clean finite arrays that equal what a direct reading of
the message gives, or raise ValueError; it raises exactly when an oracle written here says the
input is bad.
"""

import array
import functools
import math

from builtin_interfaces.msg import Time
from cvf_ros.learning.demonstrations import MAX_MAGNITUDE
from cvf_ros.learning.model_file import ModelFileError
from cvf_ros.nodes.conversions import (demonstration_to_path, message_to_field,
                                       MIN_QUATERNION_NORM, path_to_arrays,
                                       path_to_demonstration, point_to_array, pose_to_position,
                                       pose_to_vector, rollout_to_path, seconds_to_stamp,
                                       stamp_to_seconds, twist_to_velocity, velocity_to_twist)
from geometry_msgs.msg import PoseStamped, TwistStamped
from hypothesis import given, HealthCheck, settings, strategies as st
from hypothesis.extra.numpy import arrays as np_arrays
from nav_msgs.msg import Path
import numpy as np
import pytest
from ros_harness import fit_test_field
from std_msgs.msg import UInt8MultiArray

FUZZ = settings(max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])

any_float = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
frames = st.sampled_from(['', 'world', 'map', 'wörld', 'x' * 300])
dims_choices = st.sampled_from([('x',), ('y',), ('z',), ('x', 'y'), ('y', 'x'), ('x', 'z'),
                                ('x', 'y', 'z'), ('z', 'y', 'x')])
INT32 = st.integers(min_value=-2 ** 31, max_value=2 ** 31 - 1)
UINT32 = st.integers(min_value=0, max_value=2 ** 32 - 1)


@st.composite
def poses(draw, values=any_float):
    msg = PoseStamped()
    msg.header.frame_id = draw(frames)
    msg.header.stamp = Time(sec=draw(INT32), nanosec=draw(UINT32))
    p = msg.pose.position
    p.x, p.y, p.z = draw(values), draw(values), draw(values)
    q = msg.pose.orientation
    q.x, q.y, q.z, q.w = (draw(st.one_of(values, st.just(0.0))) for _ in range(4))
    return msg


def pose_problem(msg):
    """Oracle: why a Pose is bad, or None."""
    values = [msg.pose.position.x, msg.pose.position.y, msg.pose.position.z]
    q = msg.pose.orientation
    quaternion = [q.x, q.y, q.z, q.w]
    if not all(math.isfinite(v) for v in values):
        return 'non-finite position'
    if max(abs(v) for v in values) > MAX_MAGNITUDE:
        return 'beyond'
    if not all(math.isfinite(v) for v in quaternion):
        return 'non-finite orientation'
    if math.hypot(*quaternion) < MIN_QUATERNION_NORM:
        return 'zero-norm'
    return None


@FUZZ
@given(msg=poses(), expected=frames, dims=dims_choices)
def test_pose_converters(msg, expected, dims):
    problem = pose_problem(msg)
    if expected and msg.header.frame_id != expected:
        problem = 'frame'
    if problem is None:
        position = pose_to_position(msg, expected)
        assert position.shape == (3,) and np.isfinite(position).all()
        assert position.tolist() == point_to_array(msg.pose.position).tolist()
        vector = pose_to_vector(msg, dims, expected)
        assert vector.tolist() == [position['xyz'.index(d)] for d in dims]
    else:
        with pytest.raises(ValueError, match=problem):
            pose_to_position(msg, expected)
        with pytest.raises(ValueError):
            pose_to_vector(msg, dims, expected)


@FUZZ
@given(sec=INT32, nanosec=UINT32)
def test_stamp_to_seconds_is_finite_and_exact(sec, nanosec):
    seconds = stamp_to_seconds(Time(sec=sec, nanosec=nanosec))
    assert math.isfinite(seconds)
    assert seconds == pytest.approx(sec + nanosec * 1e-9, rel=1e-15, abs=1e-9)


@FUZZ
@given(seconds=any_float)
def test_seconds_to_stamp_valid_or_value_error(seconds):
    if math.isfinite(seconds) and 0.0 <= seconds < 2 ** 31:
        stamp = seconds_to_stamp(seconds)
        assert 0 <= stamp.nanosec <= 999_999_999 and 0 <= stamp.sec < 2 ** 31
        assert abs(stamp_to_seconds(stamp) - seconds) <= 1e-9 + 1e-15 * seconds
        PoseStamped().header.stamp = stamp   # a valid field value for a message
    else:
        with pytest.raises(ValueError):
            seconds_to_stamp(seconds)


@st.composite
def paths(draw):
    msg = Path()
    msg.header.frame_id = draw(frames)
    n = draw(st.integers(min_value=0, max_value=12))
    values = st.one_of(finite, any_float) if draw(st.booleans()) else finite
    stamps = draw(st.sampled_from(['increasing', 'random', 'equal', 'backward']))
    for i in range(n):
        pose = draw(poses(values))
        if draw(st.integers(0, 4)) > 0:
            pose.header.frame_id = draw(st.sampled_from(['', msg.header.frame_id]))
        if draw(st.integers(0, 5)) > 0:
            pose.pose.orientation.x = pose.pose.orientation.y = pose.pose.orientation.z = 0.0
            pose.pose.orientation.w = 1.0
        if stamps == 'increasing':
            pose.header.stamp = Time(sec=100 + i, nanosec=draw(st.integers(0, 999_999_999)))
        elif stamps == 'equal':
            pose.header.stamp = Time(sec=5, nanosec=7)
        elif stamps == 'backward':
            pose.header.stamp = Time(sec=1000 - i, nanosec=0)
        msg.poses.append(pose)
    return msg


@FUZZ
@given(msg=paths(), expected=frames, dims=dims_choices)
def test_path_converters(msg, expected, dims):
    problem = None
    if expected and msg.header.frame_id != expected:
        problem = 'frame'
    elif not msg.poses:
        problem = 'no poses'
    else:
        for pose in msg.poses:
            if pose.header.frame_id and pose.header.frame_id != msg.header.frame_id:
                problem = 'frame'
                break
            if pose_problem(pose) is not None:
                problem = pose_problem(pose)
                break
        else:
            stamps = {10 ** 9 * p.header.stamp.sec + p.header.stamp.nanosec for p in msg.poses}
            if max(stamps) - min(stamps) < 10 ** 6:         # within a millisecond
                problem = ('at least 3' if len(msg.poses) < 3 else
                           'same timestamp' if len(stamps) == 1 else 'span only')
    if problem is not None:
        with pytest.raises(ValueError, match=problem):
            path_to_arrays(msg, dims, expected)
        with pytest.raises(ValueError):
            path_to_demonstration(msg, dims, expected)
        return
    positions, times = path_to_arrays(msg, dims, expected)
    index = ['xyz'.index(d) for d in dims]
    # A pose with the stamp and the values (on dims) of the one before is a repeat, left out.
    kept, last = [], None
    for p in msg.poses:
        key = (p.header.stamp.sec, p.header.stamp.nanosec,
               point_to_array(p.pose.position)[index].tolist())
        if key != last:
            kept.append(p)
        last = key
    assert positions.shape == (len(kept), len(dims))
    assert np.isfinite(positions).all() and np.isfinite(times).all()
    expected_positions = [point_to_array(p.pose.position)[index] for p in kept]
    assert positions.tolist() == np.array(expected_positions).reshape(-1, len(dims)).tolist()
    try:
        demo = path_to_demonstration(msg, dims, expected, name='fuzz')
    except ValueError as error:
        with np.errstate(over='ignore', invalid='ignore'):
            speed = np.abs(np.diff(positions, axis=0)).max(axis=1) / np.diff(times)
        assert (len(kept) < 3 or np.any(np.diff(times) <= 0)
                or np.abs(positions).max() > MAX_MAGNITUDE
                or not np.all(speed <= MAX_MAGNITUDE)), error
        return
    assert demo.n_samples >= 3 and np.all(np.diff(demo.times) > 0)
    assert demo.positions.shape == (len(kept), len(dims))


vectors = np_arrays(np.float64, st.integers(0, 4), elements=any_float)


@FUZZ
@given(velocity=vectors, dims=dims_choices, frame=frames)
def test_velocity_to_twist(velocity, dims, frame):
    if velocity.shape[0] != len(dims) or not np.isfinite(velocity).all():
        with pytest.raises(ValueError):
            velocity_to_twist(velocity, dims, Time(), frame)
        return
    msg = velocity_to_twist(velocity, dims, Time(sec=1), frame)
    full = point_to_array(msg.twist.linear)
    for axis in range(3):
        name = 'xyz'[axis]
        assert full[axis] == (velocity[dims.index(name)] if name in dims else 0.0)
    assert not point_to_array(msg.twist.angular).any() and msg.header.frame_id == frame
    assert twist_to_velocity(msg, frame).tolist() == full.tolist()


@FUZZ
@given(linear=st.tuples(any_float, any_float, any_float),
       angular=st.tuples(any_float, any_float, any_float), frame=frames, expected=frames)
def test_twist_to_velocity(linear, angular, frame, expected):
    msg = TwistStamped()
    msg.header.frame_id = frame
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = linear
    msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = angular
    bad = (not all(math.isfinite(v) for v in linear + angular)
           or (frame and expected and frame != expected))
    if bad:
        with pytest.raises(ValueError):
            twist_to_velocity(msg, expected)
    else:
        assert twist_to_velocity(msg, expected).tolist() == list(linear)


@FUZZ
@given(points=np_arrays(np.float64, st.tuples(st.integers(0, 6), st.integers(0, 4)),
                        elements=st.one_of(finite, any_float)),
       dims=dims_choices, dt=st.floats(0.0, 10.0), base=st.booleans())
def test_rollout_to_path(points, dims, dt, base):
    base_xyz = np.array([1.0, 2.0, 3.0]) if base else None
    if points.shape[1] != len(dims) or not np.isfinite(points).all():
        with pytest.raises(ValueError):
            rollout_to_path(points, dims, Time(sec=10), 'world', base=base_xyz, dt=dt)
        return
    msg = rollout_to_path(points, dims, Time(sec=10), 'world', base=base_xyz, dt=dt)
    assert len(msg.poses) == points.shape[0]
    index = ['xyz'.index(d) for d in dims]
    for point, pose in zip(points, msg.poses):
        full = point_to_array(pose.pose.position)
        assert full[index].tolist() == point.tolist() and pose.pose.orientation.w == 1.0
        if base:
            others = [a for a in range(3) if a not in index]
            assert full[others].tolist() == base_xyz[others].tolist()


@FUZZ
@given(data=st.data(), dims=dims_choices)
def test_demonstration_to_path_round_trip(data, dims):
    n = data.draw(st.integers(0, 10))
    positions = data.draw(np_arrays(np.float64, (n, len(dims)),
                                    elements=st.one_of(finite, any_float)))
    times = data.draw(np_arrays(np.float64, (n,), elements=st.one_of(
        st.floats(0.0, 1e6), any_float)))
    bad = n > 0 and (not np.isfinite(positions).all() or not np.isfinite(times).all()
                     or np.any(times < 0) or np.any(times >= 2 ** 31))
    if bad:
        with pytest.raises(ValueError):
            demonstration_to_path(positions, times, dims, 'world')
        return
    msg = demonstration_to_path(positions, times, dims, 'world')
    if n == 0:
        assert not msg.poses
        return
    if np.abs(positions).max() > MAX_MAGNITUDE:
        with pytest.raises(ValueError, match='in magnitude'):
            path_to_arrays(msg, dims, 'world')
        return
    ns = [seconds_to_stamp(t).nanosec + 10 ** 9 * seconds_to_stamp(t).sec for t in times]
    if max(ns) - min(ns) < 10 ** 6:         # within a millisecond
        with pytest.raises(ValueError, match='at least 3' if n < 3 else 'same timestamp'
                           if len(set(ns)) == 1 else 'span only'):
            path_to_arrays(msg, dims, 'world')
        return
    back, back_times = path_to_arrays(msg, dims, 'world')
    # A sample with the stamp and position of the one before is a repeat, left out.
    stamps = [(seconds_to_stamp(t).sec, seconds_to_stamp(t).nanosec) for t in times]
    kept = [i for i in range(n) if i == 0 or stamps[i] != stamps[i - 1]
            or positions[i].tolist() != positions[i - 1].tolist()]
    assert back.tolist() == positions[kept].tolist()
    np.testing.assert_allclose(back_times, times[kept], rtol=1e-15, atol=1e-9)


@functools.lru_cache(maxsize=1)
def model_blob():
    return fit_test_field().to_bytes()


@settings(max_examples=400, deadline=None, database=None)
@given(data=st.data())
def test_model_messages_decode_or_model_file_error(data):
    """A model message's bytes: random, truncated, bit-flipped or spliced -> a field or error."""
    blob = bytearray(model_blob())
    kind = data.draw(st.sampled_from(['random', 'truncated', 'flipped', 'spliced']))
    if kind == 'random':
        blob = bytearray(data.draw(st.binary(max_size=4096)))
    elif kind == 'truncated':
        blob = blob[:data.draw(st.integers(0, len(blob) - 1))]
    elif kind == 'flipped':
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(blob) - 1))
            blob[i] ^= 1 << data.draw(st.integers(0, 7))
    else:
        i = data.draw(st.integers(0, len(blob)))
        blob = blob[:i] + bytearray(data.draw(st.binary(max_size=256))) + blob[i:]
    msg = UInt8MultiArray(data=array.array('B', bytes(blob)))
    try:
        field = message_to_field(msg)
    except ModelFileError as error:
        assert str(error)
        return
    # Decoded: it must be a usable field (a flipped bit in the data may still decode).
    value = field(field.goal_ + 0.01)
    assert value.shape == field.goal_.shape
    assert kind != 'truncated', 'a truncated blob decoded'
