"""
Messages for people and tools: ``/diagnostics`` statuses and RViz markers.

Positions on ``dims`` (n,) are placed in 3-D with the other axes at 0 (or at ``base``).
"""

from typing import Optional, Sequence

from builtin_interfaces.msg import Time
from cvf_ros.control.status import Status
from cvf_ros.data.axes import check_dims
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
import numpy as np
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

MAX_POINTS_PER_LINE = 500      # a demonstration's line is decimated to this many points
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))


def markers_qos() -> QoSProfile:
    """Return the QoS of a marker topic: latched (reliable, transient local, depth 1)."""
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def diagnostic_array(statuses: Sequence[Status], stamp: Time, hardware_id: str = ''
                     ) -> DiagnosticArray:
    """Convert statuses to a diagnostic_msgs/DiagnosticArray stamped ``stamp``."""
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    for status in statuses:
        msg.status.append(DiagnosticStatus(
            level=bytes([status.level]), name=status.name, message=status.message,
            hardware_id=hardware_id,
            values=[KeyValue(key=k, value=v) for k, v in status.values]))
    return msg


def _to_3d(points: np.ndarray, dims: Sequence[str], base: Optional[np.ndarray] = None
           ) -> np.ndarray:
    index = list(check_dims(dims))
    points = np.asarray(points, dtype=float).reshape(-1, len(index))
    full = np.zeros((points.shape[0], 3))
    if base is not None:
        full[:] = np.asarray(base, dtype=float).reshape(3)
    full[:, index] = points
    return full


def _points(full: np.ndarray) -> list:
    return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in full]


def _marker(ns: str, marker_id: int, kind: int, frame_id: str, stamp: Time) -> Marker:
    marker = Marker()
    marker.header.frame_id = frame_id
    marker.header.stamp = stamp
    marker.ns, marker.id, marker.type, marker.action = ns, marker_id, kind, Marker.ADD
    marker.pose.orientation.w = 1.0
    return marker


def demonstration_markers(demos_xyz: Sequence[np.ndarray], names: Sequence[str],
                          frame_id: str, stamp: Time) -> MarkerArray:
    """
    Draw demonstrations: one line strip each (ns ``demonstrations``) and its name at its start.

    :param demos_xyz: (T, 3) positions of each demonstration, m.
    :param names: their names.
    The array starts with a DELETEALL, so demonstrations dropped since are removed.
    """
    msg = clear_markers(frame_id, stamp)
    if not len(demos_xyz):
        return msg
    every = np.vstack(demos_xyz)
    width = max(float(np.linalg.norm(every.max(axis=0) - every.min(axis=0))) * 0.004, 1e-4)
    for k, (positions, name) in enumerate(zip(demos_xyz, names)):
        positions = np.asarray(positions, dtype=float)
        step = max(1, int(np.ceil(len(positions) / MAX_POINTS_PER_LINE)))
        shown = np.vstack([positions[::step], positions[-1:]])
        r, g, b = PALETTE[k % len(PALETTE)]
        line = _marker('demonstrations', k, Marker.LINE_STRIP, frame_id, stamp)
        line.scale.x = width
        line.color = ColorRGBA(r=r, g=g, b=b, a=1.0)
        line.points = _points(shown)
        msg.markers.append(line)
        label = _marker('demonstration_names', k, Marker.TEXT_VIEW_FACING, frame_id, stamp)
        label.pose.position = _points(positions[:1])[0]
        label.scale.z = 5 * width
        label.color = ColorRGBA(r=r, g=g, b=b, a=1.0)
        label.text = name
        msg.markers.append(label)
    return msg


def field_markers(points: np.ndarray, velocities: np.ndarray, spacing: float, goal: np.ndarray,
                  dims: Sequence[str], frame_id: str, stamp: Time,
                  base: Optional[np.ndarray] = None) -> MarkerArray:
    """
    Draw the field near the robot (ns ``field``) and the goal (ns ``goal``, a sphere).

    One line per grid point along its velocity, the longest 0.8 grid spacings, coloured from
    blue (slow) to red (fast).

    :param points: (K, n) grid states; ``velocities`` (K, n) there, unit/s.
    :param spacing: the grid spacing, m.
    :param goal: (n,) the attractor in use.
    :param base: (3,) position giving the axes not in ``dims``.
    """
    speeds = np.linalg.norm(velocities, axis=1)
    top = float(speeds.max()) if speeds.size and speeds.max() > 0.0 else 1.0
    starts = _to_3d(points, dims, base)
    ends = _to_3d(np.asarray(points) + velocities * (0.8 * spacing / top), dims, base)
    arrows = _marker('field', 0, Marker.LINE_LIST, frame_id, stamp)
    arrows.scale.x = 0.05 * spacing
    for start, end, speed in zip(starts, ends, speeds):
        heat = float(speed / top)
        colour = ColorRGBA(r=heat, g=0.2, b=1.0 - heat, a=1.0)
        arrows.points.extend(_points(np.array([start, end])))
        arrows.colors.extend([colour, colour])
    target = _marker('goal', 0, Marker.SPHERE, frame_id, stamp)
    target.pose.position = _points(_to_3d(goal, dims, base))[0]
    target.scale.x = target.scale.y = target.scale.z = 0.5 * spacing
    target.color = ColorRGBA(r=0.9, g=0.1, b=0.1, a=0.8)
    return MarkerArray(markers=[arrows, target])


def clear_markers(frame_id: str, stamp: Time) -> MarkerArray:
    """Return a MarkerArray that deletes every marker of its topic."""
    clear = Marker()
    clear.header.frame_id, clear.header.stamp, clear.action = frame_id, stamp, Marker.DELETEALL
    return MarkerArray(markers=[clear])
