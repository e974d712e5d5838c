"""
Property tests (hypothesis) of the orientation of poses and paths read from ROS messages.

Quaternions are drawn anywhere (NaN, inf, zero, huge, slightly and far off unit length, either
sign): a converter returns the renormalised quaternion, sign kept, exactly when an oracle
written here says it is a rotation, and otherwise raises ValueError with the reason. Without
orientation axes in ``dims`` a path is read as before orientation existed (only non-finite and
zero quaternions refused).
"""

import math

from builtin_interfaces.msg import Time
from cvf_ros.learning.rotations import UNIT_TOLERANCE
from cvf_ros.nodes.conversions import (MIN_QUATERNION_NORM, path_to_arrays,
                                       path_to_demonstration, pose_to_position,
                                       pose_to_position_and_orientation)
from geometry_msgs.msg import PoseStamped
from hypothesis import given, HealthCheck, settings, strategies as st
from nav_msgs.msg import Path
import numpy as np
import pytest

FUZZ = settings(max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])
POSE = ('x', 'y', 'z', 'rx', 'ry', 'rz')

components = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.just(0.0),
    st.floats(min_value=-1.0, max_value=1.0))
# Unit quaternions, one nudged within or beyond the tolerance, and either sign.
unit = st.tuples(*[st.floats(min_value=-1.0, max_value=1.0)] * 4).filter(
    lambda q: math.sqrt(sum(v * v for v in q)) > 0.1).map(
    lambda q: tuple(v / math.sqrt(sum(w * w for w in q)) for v in q))
nudged = st.tuples(unit, st.floats(min_value=0.9, max_value=1.1), st.booleans()).map(
    lambda a: tuple((-1.0 if a[2] else 1.0) * a[1] * v for v in a[0]))
quaternions = st.one_of(st.tuples(*[components] * 4), unit, nudged)


def rotation_problem(q):
    """Oracle: why q is not a rotation ('finite', 'zero norm', 'not 1'), or None."""
    if not all(math.isfinite(v) for v in q):
        return 'not finite'
    norm = math.sqrt(sum(v * v for v in q)) if max(map(abs, q)) < 1e100 else math.inf
    if norm < 1e-3:
        return 'zero norm'
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        return 'not 1'
    return None


def position_only_problem(q):
    """Oracle of the position-only check: non-finite or zero quaternions only."""
    if not all(math.isfinite(v) for v in q):
        return 'non-finite orientation'
    if math.hypot(*q) < MIN_QUATERNION_NORM:
        return 'zero-norm'
    return None


def make_pose(q, stamp=0.0, frame='world'):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.header.stamp = Time(sec=int(stamp), nanosec=int(round((stamp % 1.0) * 1e9)))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 0.1 * stamp, -0.2, 0.3
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


@FUZZ
@given(q=quaternions)
def test_a_pose_gives_its_quaternion_iff_it_is_a_rotation(q):
    problem = rotation_problem(q)
    msg = make_pose(q)
    if problem is None:
        position, quaternion = pose_to_position_and_orientation(msg, 'world')
        assert position.tolist() == [0.0, -0.2, 0.3] and quaternion.shape == (4,)
        assert abs(np.linalg.norm(quaternion) - 1.0) < 1e-12
        # Renormalised, sign kept: -q stays -q.
        np.testing.assert_allclose(quaternion, np.asarray(q) / np.linalg.norm(q), atol=1e-12)
    else:
        expected = {'not finite': 'non-finite orientation', 'zero norm': 'zero-norm',
                    'not 1': 'not 1'}[problem]
        with pytest.raises(ValueError, match=expected):
            pose_to_position_and_orientation(msg)
    # The position-only reading refuses exactly what it refused before.
    if position_only_problem(q) is None:
        assert pose_to_position(msg).tolist() == [0.0, -0.2, 0.3]
    else:
        with pytest.raises(ValueError, match=position_only_problem(q)):
            pose_to_position(msg)


def test_a_pose_in_another_frame_is_refused_before_its_orientation():
    with pytest.raises(ValueError, match="frame 'map', expected 'world'"):
        pose_to_position_and_orientation(make_pose((0.0, 0.0, 0.0, 0.0), frame='map'), 'world')


@FUZZ
@given(bad=quaternions, where=st.integers(0, 5), flips=st.lists(st.booleans(), min_size=6,
                                                                max_size=6))
def test_a_path_carries_orientations_iff_every_quaternion_is_a_rotation(bad, where, flips):
    path = Path()
    path.header.frame_id = 'world'
    half = math.sin(0.25)
    for i, flip in enumerate(flips):
        sign = -1.0 if flip else 1.0     # q and -q: the same rotation, both accepted
        q = bad if i == where else (0.0, 0.0, sign * half, sign * math.cos(0.25))
        path.poses.append(make_pose(q, stamp=10.0 + 0.1 * i, frame=''))
    problem = rotation_problem(bad)
    if problem is None:
        demo = path_to_demonstration(path, POSE, 'world', name='fuzz')
        assert demo.positions.shape == (6, 3) and demo.orientations.shape == (6, 4)
        assert np.allclose(np.linalg.norm(demo.orientations, axis=1), 1.0)
        assert (demo.orientations[:, 3] < 0).tolist() == [
            (bad[3] < 0) if i == where else flip for i, flip in enumerate(flips)]
        positions, times, orientations = path_to_arrays(path, ('x', 'y', 'z'),
                                                        orientations=True)
        np.testing.assert_allclose(orientations, demo.orientations)
    else:
        with pytest.raises(ValueError, match=f'pose {where}'):
            path_to_demonstration(path, POSE, 'world')
    # Position-only dims: as before, no orientations, only non-finite and zero refused.
    if position_only_problem(bad) is None:
        demo = path_to_demonstration(path, ('x', 'y'), 'world')
        assert demo.orientations is None and demo.positions.shape == (6, 2)
        assert len(path_to_arrays(path, ('x', 'y'))) == 2
    else:
        with pytest.raises(ValueError, match=position_only_problem(bad)):
            path_to_demonstration(path, ('x', 'y'), 'world')
