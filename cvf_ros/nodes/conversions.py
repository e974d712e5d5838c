"""
Pure conversions between ROS messages and numpy arrays, with validation.

Every function here either returns clean float arrays or raises ValueError with a reason a
user can act on (which pose, which axis, what was wrong). Nodes catch the ValueError and log a
throttled warning, so one bad message never stops a node.

``dims`` is a sequence of axis names out of ``('x', 'y', 'z')``, e.g. ``('x', 'y')``: it says
which Cartesian axes of a pose the learned field lives on. Positions are in metres (or whatever
length unit the publisher uses), times in seconds, velocities in that unit per second. Where
``dims`` may also name the orientation axes ``rx, ry, rz`` (:mod:`cvf_ros.learning.pose_space`),
orientations are ``[x, y, z, w]`` unit quaternions, and one that is not finite, has zero norm or
is not unit within :data:`~cvf_ros.learning.rotations.UNIT_TOLERANCE` is refused with the
reason. Without orientation axes only non-finite and zero-norm quaternions are refused: a
position-only consumer never reads the rest.
"""

import math
from typing import Optional, Sequence, Tuple

from builtin_interfaces.msg import Time
from cvf_ros.control.admission import field_from_bytes
from cvf_ros.data.axes import check_dims
from cvf_ros.learning.demonstrations import (Demonstration, MAX_MAGNITUDE, MIN_SAMPLES,
                                             repeats, stamp_span_problem,
                                             validate_demonstration)
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import split_dims
from cvf_ros.learning.rotations import quaternion_rejection
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
from nav_msgs.msg import Path
import numpy as np
from std_msgs.msg import UInt8MultiArray

# Quaternions much shorter than unit length are garbage (typically an unset orientation).
MIN_QUATERNION_NORM = 1e-3
MAX_STAMP_S = 2.0 ** 31


def stamp_to_seconds(stamp: Time) -> float:
    """Convert a builtin_interfaces/Time to seconds (float)."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def seconds_to_stamp(seconds: float) -> Time:
    """Convert seconds (float, >= 0 and < 2**31) to a builtin_interfaces/Time."""
    if not math.isfinite(seconds) or seconds < 0.0 or seconds >= MAX_STAMP_S:
        # Time.sec is an int32: a larger value would only fail later, when serialised.
        raise ValueError(f'time {seconds} s is not a valid stamp (finite, >= 0 and < 2**31 '
                         'needed)')
    sec = int(math.floor(seconds))
    nanosec = min(int(round((seconds - sec) * 1e9)), 999_999_999)
    return Time(sec=sec, nanosec=nanosec)


def point_to_array(point) -> np.ndarray:
    """Convert a geometry_msgs Point or Vector3 to a (3,) array (not validated)."""
    return np.array([point.x, point.y, point.z], dtype=float)


def _check_frame(frame: str, expected: str, what: str) -> None:
    # An empty expected frame means 'accept any'; an empty message frame cannot be checked.
    if expected and frame != expected:
        raise ValueError(f'{what} is in frame {frame!r}, expected {expected!r}')


def _check_pose(pose, what: str) -> np.ndarray:
    """Return the (3,) position of a geometry_msgs/Pose after checking it and its orientation."""
    # Plain floats and math, not numpy: this runs for every pose of a 10 kHz stream.
    p, q = pose.position, pose.orientation
    position = (p.x, p.y, p.z)
    if not all(map(math.isfinite, position)):
        raise ValueError(f'{what} has a non-finite position {list(position)}')
    if max(map(abs, position)) > MAX_MAGNITUDE:     # as demonstrations: overflows on the way
        raise ValueError(f'{what} has a position {list(position)} beyond {MAX_MAGNITUDE:g} in '
                         'magnitude (a wrong unit or a garbage value)')
    quaternion = (q.x, q.y, q.z, q.w)
    if not all(map(math.isfinite, quaternion)):
        raise ValueError(f'{what} has a non-finite orientation {list(quaternion)}')
    if math.hypot(*quaternion) < MIN_QUATERNION_NORM:   # hypot: no overflow for 1e200
        raise ValueError(f'{what} has a zero-norm orientation quaternion (unset orientation? '
                         'use w = 1 for identity)')
    return np.array(position)


def _check_orientation(pose, what: str) -> np.ndarray:
    """Return the (4,) unit quaternion [x, y, z, w] of a geometry_msgs/Pose, renormalised."""
    q = pose.orientation
    quaternion = (q.x, q.y, q.z, q.w)
    problem = quaternion_rejection(quaternion)
    if problem is not None:
        raise ValueError(f'{what}: {problem}')
    return np.array(quaternion) / math.sqrt(sum(v * v for v in quaternion))


def pose_to_position_and_orientation(msg: PoseStamped, expected_frame: str = ''
                                     ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Convert a PoseStamped to its (3,) position [x, y, z] and (4,) quaternion [x, y, z, w].

    The quaternion is validated (finite, not zero, unit within the tolerance) and
    renormalised; its sign is kept (``q`` and ``-q`` are the same rotation).

    :param msg: the pose.
    :param expected_frame: required ``header.frame_id``; '' accepts any frame.
    :raises ValueError: the reason the pose or its frame is refused.
    """
    _check_frame(msg.header.frame_id, expected_frame, 'pose')
    return _check_pose(msg.pose, 'pose'), _check_orientation(msg.pose, 'pose')


def pose_to_position(msg: PoseStamped, expected_frame: str = '') -> np.ndarray:
    """
    Convert a PoseStamped to its full (3,) position [x, y, z], validated.

    :param msg: the pose.
    :param expected_frame: required ``header.frame_id``; '' accepts any frame.
    """
    _check_frame(msg.header.frame_id, expected_frame, 'pose')
    return _check_pose(msg.pose, 'pose')


def pose_to_vector(msg: PoseStamped, dims: Sequence[str], expected_frame: str = '') -> np.ndarray:
    """Convert a PoseStamped to its (n,) position on ``dims``, validated like pose_to_position."""
    index = check_dims(dims)
    return pose_to_position(msg, expected_frame)[list(index)]


def path_to_arrays(msg: Path, dims: Sequence[str], expected_frame: str = '',
                   orientations: Optional[bool] = None) -> tuple:
    """
    Convert a nav_msgs/Path to (positions (T, k), times (T,) s[, orientations (T, 4)]).

    Times come from ``poses[i].header.stamp``. A pose with an empty frame inherits the path's
    frame; any other frame must equal it (and ``expected_frame`` if given). Time ordering and
    sample counts are checked later by ``validate_demonstration``, but for poses that span
    no time to speak of (``stamp_span_problem``), refused here with what is wrong: fewer than
    ``MIN_SAMPLES`` poses, one stamp for all, or stamps within a millisecond. A pose that
    repeats the one before (its stamp and values) is left out.

    :param dims: the axes; positions are on its position axes (k of them).
    :param orientations: also return each pose's unit quaternion ``[x, y, z, w]``
        (renormalised), refusing a pose whose quaternion is not unit; None: when ``dims``
        name the orientation axes.
    """
    index, has_orientation = split_dims(dims)
    index = list(index)
    if orientations is None:
        orientations = has_orientation
    frame = msg.header.frame_id
    _check_frame(frame, expected_frame, 'path')
    if not msg.poses:
        raise ValueError('path has no poses')
    positions = np.empty((len(msg.poses), len(index)))
    quaternions = np.empty((len(msg.poses), 4)) if orientations else None
    times = np.empty(len(msg.poses))
    stamps = np.empty(len(msg.poses), dtype=np.int64)      # ns, for exact comparisons
    for i, pose in enumerate(msg.poses):
        pose_frame = pose.header.frame_id
        if pose_frame and pose_frame != frame:
            raise ValueError(f'pose {i} is in frame {pose_frame!r}, the path in {frame!r}')
        positions[i] = _check_pose(pose.pose, f'pose {i}')[index]
        if orientations:
            quaternions[i] = _check_orientation(pose.pose, f'pose {i}')
        times[i] = stamp_to_seconds(pose.header.stamp)
        stamps[i] = int(pose.header.stamp.sec) * 1_000_000_000 + int(pose.header.stamp.nanosec)
    problem = stamp_span_problem(stamps)
    if problem is not None:
        raise ValueError(_timing_problem(len(msg.poses), problem))
    keep = ~repeats(stamps, positions, quaternions)     # a pose sent twice counts once
    positions, times = positions[keep], times[keep]
    return (positions, times, quaternions[keep]) if orientations else (positions, times)


def _timing_problem(count: int, problem: str) -> str:
    """Say why ``count`` poses with ``stamp_span_problem``'s ``problem`` time no demonstration."""
    if count < MIN_SAMPLES:
        return (f'path has {count} pose{"s" if count > 1 else ""}, at least {MIN_SAMPLES} are '
                'needed')
    return f'path {problem}: poses[i].header.stamp must give the timing of the demonstration'


def path_to_demonstration(msg: Path, dims: Sequence[str], expected_frame: str = '',
                          name: str = ''):
    """
    Convert a nav_msgs/Path to a validated Demonstration (positions on ``dims``, times s).

    With orientation axes in ``dims`` it carries the poses' orientations (T, 4) too.
    """
    arrays = path_to_arrays(msg, dims, expected_frame)
    orientations = arrays[2] if len(arrays) > 2 else None
    return validate_demonstration(Demonstration(arrays[0], arrays[1], name=name,
                                                orientations=orientations))


def message_to_field(msg: UInt8MultiArray) -> ContractingVectorField:
    """
    Decode a ``model`` message (the bytes of a model file) into a field.

    Raises ModelFileError (a ValueError) with the reason for any blob that is not a usable
    model file, whatever part of the decoder notices it.
    """
    return field_from_bytes(msg.data)


def velocity_to_twist(velocity: np.ndarray, dims: Sequence[str], stamp: Time,
                      frame_id: str) -> TwistStamped:
    """
    Convert an (n,) command on ``dims`` to a TwistStamped.

    The position axes' components go to ``twist.linear`` (other axes zero); with the
    orientation axes ``rx, ry, rz`` the last three are the angular velocity (rad/s) and go to
    ``twist.angular`` (else it is zero).
    """
    index, orientation = split_dims(dims)
    velocity = np.asarray(velocity, dtype=float).reshape(-1)
    if velocity.shape[0] != len(index) + 3 * orientation:
        raise ValueError(f'velocity has {velocity.shape[0]} components, dims {list(dims)}')
    if not np.isfinite(velocity).all():
        raise ValueError(f'velocity {velocity.tolist()} is not finite')
    msg = TwistStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    full = [0.0, 0.0, 0.0]
    for i, value in zip(index, velocity):
        full[i] = float(value)
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = full
    if orientation:
        msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = (
            float(v) for v in velocity[-3:])
    return msg


def twist_to_velocities(msg: TwistStamped,
                        expected_frame: str = '') -> Tuple[np.ndarray, np.ndarray]:
    """
    Convert a TwistStamped to its (3,) linear and (3,) angular velocity, validated.

    Both must be finite (a NaN anywhere means the sender is broken) and the frame, when the
    message names one, ``expected_frame`` (if given).
    """
    if msg.header.frame_id:
        _check_frame(msg.header.frame_id, expected_frame, 'twist')
    linear = point_to_array(msg.twist.linear)
    angular = point_to_array(msg.twist.angular)
    if not (np.isfinite(linear).all() and np.isfinite(angular).all()):
        raise ValueError(f'twist is not finite (linear {linear.tolist()}, '
                         f'angular {angular.tolist()})')
    return linear, angular


def vector_to_displacement(msg: Vector3Stamped, expected_frame: str = '') -> np.ndarray:
    """
    Convert a Vector3Stamped to a (3,) displacement (m), validated as twist_to_velocities.

    It must be finite, and in ``expected_frame`` (if given) when the message names a frame.
    """
    if msg.header.frame_id:
        _check_frame(msg.header.frame_id, expected_frame, 'displacement')
    vector = point_to_array(msg.vector)
    if not np.isfinite(vector).all():
        raise ValueError(f'displacement is not finite ({vector.tolist()})')
    return vector


def twist_to_velocity(msg: TwistStamped, expected_frame: str = '') -> np.ndarray:
    """Convert a TwistStamped to its (3,) linear velocity, validated as twist_to_velocities."""
    return twist_to_velocities(msg, expected_frame)[0]


def rollout_to_path(points: np.ndarray, dims: Sequence[str], stamp: Time, frame_id: str,
                    base: Optional[np.ndarray] = None, dt: float = 0.0,
                    orientations: Optional[np.ndarray] = None, between=None) -> Path:
    """
    Convert an (N, k) rollout on the position axes of ``dims`` to a nav_msgs/Path.

    :param points: (N, k) positions along the rollout.
    :param dims: the axes of the rollout (its orientation axes, if any, are ``orientations``).
    :param stamp: header stamp of the path and of pose 0.
    :param frame_id: frame of the path.
    :param base: (3,) position giving the axes not in ``dims`` (default zeros).
    :param dt: seconds between consecutive points; pose i is stamped ``stamp + i dt``.
    :param orientations: (N, 4) unit quaternions of the poses (default identity).
    :param between: optional callable called after each pose is built (a thread's chance to
        pause).
    """
    index = list(split_dims(dims)[0])
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != len(index):
        raise ValueError(f'rollout has shape {points.shape}, expected (N, {len(index)})')
    if not np.isfinite(points).all():
        raise ValueError('rollout is not finite')
    full = np.zeros((points.shape[0], 3))
    if base is not None:
        full[:] = np.asarray(base, dtype=float).reshape(3)
    full[:, index] = points
    turns = np.tile([0.0, 0.0, 0.0, 1.0], (points.shape[0], 1))
    if orientations is not None:
        turns = np.asarray(orientations, dtype=float).reshape(points.shape[0], 4)
    start = stamp_to_seconds(stamp)
    msg = Path()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    for i, ((x, y, z), q) in enumerate(zip(full, turns)):
        pose = PoseStamped()
        pose.header.stamp = seconds_to_stamp(start + i * dt) if dt > 0.0 else stamp
        pose.header.frame_id = frame_id
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.poses.append(pose)
        if between is not None:
            between()
    return msg


def demonstration_to_path(positions: np.ndarray, times: np.ndarray, dims: Sequence[str],
                          frame_id: str, base: Optional[np.ndarray] = None,
                          orientations: Optional[np.ndarray] = None) -> Path:
    """
    Convert (T, k) positions at (T,) times (seconds) to a nav_msgs/Path, one stamp per pose.

    The inverse of :func:`path_to_arrays`; used to send demonstrations to the trainer.

    :param dims: the axes; ``positions`` are on its position axes.
    :param orientations: (T, 4) unit quaternions of the poses (default identity).
    """
    index = list(split_dims(dims)[0])
    positions = np.asarray(positions, dtype=float)
    times = np.asarray(times, dtype=float).reshape(-1)
    if positions.ndim != 2 or positions.shape[1] != len(index):
        raise ValueError(f'positions have shape {positions.shape}, expected (T, {len(index)})')
    if times.shape[0] != positions.shape[0]:
        raise ValueError(f'{positions.shape[0]} positions but {times.shape[0]} times')
    if not np.isfinite(positions).all():
        raise ValueError('demonstration positions are not finite')
    full = np.zeros((positions.shape[0], 3))
    if base is not None:
        full[:] = np.asarray(base, dtype=float).reshape(3)
    full[:, index] = positions
    turns = np.tile([0.0, 0.0, 0.0, 1.0], (positions.shape[0], 1))
    if orientations is not None:
        turns = np.asarray(orientations, dtype=float).reshape(positions.shape[0], 4)
    msg = Path()
    msg.header.frame_id = frame_id
    for (x, y, z), t, q in zip(full, times, turns):
        pose = PoseStamped()
        pose.header.stamp = seconds_to_stamp(float(t))
        pose.header.frame_id = frame_id
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.poses.append(pose)
    if msg.poses:
        msg.header.stamp = msg.poses[0].header.stamp
    return msg
