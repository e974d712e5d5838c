"""
Demonstrations from and to ROS 2 bags, with ``rosbags`` (pure Python, no ROS install needed).

Two topic types carry demonstrations:

- ``nav_msgs/msg/Path``: one message is one demonstration; its timing comes from
  ``poses[i].header.stamp``.
- ``geometry_msgs/msg/PoseStamped``: a stream of poses, split into demonstrations wherever the
  header stamps jump by more than a gap (a pause between two recordings). A few poses whose
  stamps break the order of the others (a late message, a stray stamp) are ignored and said,
  as the trainer's live recording ignores them; a Path is authored whole, so there they
  refuse the demonstration. A stream whose poses all carry a zero stamp (a publisher that
  never sets it) is timed by when the bag received them, as the live recording times
  unstamped poses by their arrival.

Positions keep the bag's unit (metres for ROS data); times are seconds relative to the first pose
of each demonstration, computed from integer nanoseconds so that epoch stamps lose no precision.
Demonstrations carry the poses' orientations (unit quaternions ``[x, y, z, w]``): with the
orientation axes ``rx, ry, rz`` in ``dims`` a demonstration with a pose whose quaternion is not a
rotation is rejected with the reason; without them such a demonstration is kept, with no
orientations (a position-only reader never needed them, and zero quaternions are common in
planners' paths).
Both storage formats of rosbag2 are read and written: ``mcap`` and ``sqlite3``. A bag is a
directory with ``metadata.yaml``; a bare ``.mcap`` or ``.db3`` file can be read too.
"""

from bisect import bisect_left
import os
from pathlib import Path
import shutil
from typing import List, Optional, Sequence, Tuple

from cvf_ros.data.axes import check_dims
from cvf_ros.learning.demonstrations import (Demonstration, recorded_timing_rejection,
                                             repeats, validate_demonstration)
from cvf_ros.learning.pose_space import split_dims
from cvf_ros.learning.rotations import check_quaternions
import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

PATH_TYPE = 'nav_msgs/msg/Path'
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
SUPPORTED_TYPES = (PATH_TYPE, POSE_TYPE)
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
DEFAULT_START_TIME = 1_700_000_000.0     # s since the epoch, for written stamps
MIN_DEFAULT_GAP = 0.5                    # s
GAP_PERIODS = 20.0                       # default gap, in median sampling periods
# At most this share of a stream's demonstration may be poses out of stamp order, ignored; more
# is a stream whose stamps do not time it (unstamped, two clocks), which is refused.
MAX_OUT_OF_ORDER_SHARE = 0.05

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class BagError(ValueError):
    """A bag cannot be used: missing, unreadable, or without the requested topic."""


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _to_demo(points: np.ndarray, stamps_ns: np.ndarray, quaternions: np.ndarray, name: str,
             strict: bool, rejected: List[str], demos: List[Demonstration]) -> None:
    """Validate one candidate demonstration; keep it or record why it was skipped."""
    problem = recorded_timing_rejection(stamps_ns)
    if problem is not None:
        rejected.append(f'{name}: {problem}')
        return
    if len(stamps_ns):
        times = (stamps_ns - stamps_ns[0]).astype(float) * 1e-9
    else:
        times = np.zeros(0)
    try:
        orientations = check_quaternions(quaternions, f'{name}, pose')
    except ValueError as error:
        if strict:
            rejected.append(str(error))
            return
        orientations = None
    try:
        demos.append(validate_demonstration(Demonstration(points, times, None, name,
                                                          orientations)))
    except ValueError as error:
        rejected.append(str(error))


def read_bag_demonstrations(path, topic: str, dims: Sequence[str] = ('x', 'y', 'z'),
                            gap: Optional[float] = None, ignored: Optional[List[str]] = None
                            ) -> Tuple[List[Demonstration], List[str]]:
    """
    Read the demonstrations recorded on one topic of a bag.

    Parameters
    ----------
    path
        the bag directory (or a bare ``.mcap`` / ``.db3`` file).
    topic
        a ``nav_msgs/msg/Path`` or ``geometry_msgs/msg/PoseStamped`` topic in the bag.
    dims
        the position axes to keep, by name, from ``'x'``, ``'y'``, ``'z'`` (a list, or a
        comma-separated string such as ``'x,y'``), optionally followed by ``'rx'``, ``'ry'``,
        ``'rz'``: then every pose's quaternion must be a rotation.
    gap
        PoseStamped streams only: a jump between consecutive header stamps larger than
        this many seconds, forward or back, starts a new demonstration. Default: the larger of
        0.5 s and 20 times the median sampling period. A pose recorded twice in a row (the
        same stamp and pose) counts once, in streams and paths alike.
    ignored
        a list that gets one line per stream demonstration kept without some of its poses:
        the fewest poses whose stamps break the order of the others (a late message, a stray
        stamp, another pose at a stamp already taken) are ignored, up to
        ``MAX_OUT_OF_ORDER_SHARE`` of the demonstration's poses (more refuse it); and one
        line when a stream's header stamps are all zero and its receive times are used.

    Returns
    -------
        ``(demos, rejected)``: the valid demonstrations in bag order, each with positions
        ``(T, len(dims))`` in the bag's unit and times ``(T,)`` in seconds from its first pose,
        named ``f'{topic}[{k}]'``, with orientations ``(T, 4)`` (None when, without orientation
        axes, a quaternion is not a rotation); and one message per skipped demonstration
        explaining why (non-finite values, fewer than 3 poses, stamps that do not strictly
        increase (in a stream: out of order on more than ``MAX_OUT_OF_ORDER_SHARE`` of the
        poses) or span less than a millisecond, with orientation axes a quaternion that is
        not finite, zero or not unit).

    Raises
    ------
        BagError: the path does not exist, the bag cannot be read, the topic is not in it (the
            message lists the topics there), has another message type or several.
        ValueError: ``dims`` or ``gap`` is invalid.

    """
    axes, strict = split_dims(dims)
    if gap is not None:
        gap = float(gap)
        if not np.isfinite(gap) or gap <= 0:
            raise ValueError(f'gap must be a positive number of seconds, got {gap}')
    path = Path(path)
    if not path.exists():
        raise BagError(f'bag not found: {path}')
    try:
        with Reader(path) as reader:
            topics = reader.topics
            if topic not in topics:
                listing = ', '.join(f'{name} ({info.msgtype})'
                                    for name, info in sorted(topics.items())) or 'none'
                raise BagError(f'topic {topic!r} is not in bag {path}; topics there: {listing}')
            msgtype = topics[topic].msgtype
            types = sorted({c.msgtype for c in reader.connections if c.topic == topic})
            if len(types) > 1:      # rosbags then gives the topic no type (None)
                raise BagError(f'topic {topic!r} in bag {path} has {len(types)} types '
                               f'({", ".join(types)}): a demonstration topic carries one, '
                               f'{" or ".join(SUPPORTED_TYPES)}')
            if msgtype not in SUPPORTED_TYPES:
                raise BagError(f'topic {topic!r} in bag {path} has type {msgtype}; expected '
                               f'{" or ".join(SUPPORTED_TYPES)}')
            connections = [c for c in reader.connections if c.topic == topic]
            messages, received_ns = [], []
            for c, received, raw in reader.messages(connections=connections):
                messages.append(_TYPESTORE.deserialize_cdr(raw, c.msgtype))
                received_ns.append(received)
    except BagError:
        raise
    except Exception as error:     # rosbags, sqlite3, mcap and yaml all raise their own types
        raise BagError(f'cannot read bag {path}: {type(error).__name__}: {error}') from None
    demos: List[Demonstration] = []
    rejected: List[str] = []
    if msgtype == PATH_TYPE:
        for k, message in enumerate(messages):
            points, stamps, quaternions = _without_repeats(
                *_poses_to_arrays(list(message.poses), axes))
            _to_demo(points, stamps, quaternions, f'{topic}[{k}]', strict, rejected, demos)
        return demos, rejected
    points, stamps, quaternions = _poses_to_arrays(messages, axes)
    if len(stamps) and not np.any(stamps):
        # Unstamped: the receive times are the only timing, with the transport's jitter.
        stamps = np.array(received_ns, dtype=np.int64)
        if ignored is not None:
            ignored.append(f'{topic}: its {len(stamps)} poses carry no header stamp (all '
                           'zero): timed by when the bag received them')
    points, stamps, quaternions = _without_repeats(points, stamps, quaternions)
    for k, (start, stop) in enumerate(_split_at_gaps(stamps, gap)):
        name = f'{topic}[{k}]'
        keep = _in_stamp_order(stamps[start:stop])
        stray = np.flatnonzero(~keep)
        if stray.size and stray.size <= MAX_OUT_OF_ORDER_SHARE * keep.size:
            if ignored is not None:
                ignored.append(f'{name}: ignored {stray.size} of {keep.size} poses whose '
                               f'stamps break the order of the others (the first is pose '
                               f'{stray[0]})')
        else:
            keep[:] = True      # in order, or too many out of it: judged as recorded
        span = slice(start, stop)
        _to_demo(points[span][keep], stamps[span][keep], quaternions[span][keep], name, strict,
                 rejected, demos)
    return demos, rejected


def bag_frames(path, topic: str) -> List[str]:
    """
    Return the distinct ``header.frame_id`` values on ``topic`` of a bag, in order of appearance.

    A model trained on the bag is in that frame (one value), so the caller can record it.

    Raises
    ------
        BagError: the bag or the topic cannot be read.

    """
    path = Path(path)
    frames: List[str] = []
    try:
        with Reader(path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                raise BagError(f'topic {topic!r} is not in bag {path}')
            for connection, _, raw in reader.messages(connections=connections):
                frame = str(_TYPESTORE.deserialize_cdr(raw, connection.msgtype).header.frame_id)
                if frame not in frames:
                    frames.append(frame)
    except BagError:
        raise
    except Exception as error:
        raise BagError(f'cannot read bag {path}: {type(error).__name__}: {error}') from None
    return frames


def _poses_to_arrays(poses, axes: Tuple[int, ...]
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, len(axes)) positions, (P,) ns stamps, (P, 4) quaternions of PoseStamped messages."""
    points = np.array([[(p.pose.position.x, p.pose.position.y, p.pose.position.z)[a]
                        for a in axes] for p in poses], dtype=float).reshape(-1, len(axes))
    stamps = np.array([_stamp_ns(p.header.stamp) for p in poses], dtype=np.int64)
    quaternions = np.array([(p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z,
                             p.pose.orientation.w) for p in poses], dtype=float).reshape(-1, 4)
    return points, stamps, quaternions


def _without_repeats(points: np.ndarray, stamps_ns: np.ndarray,
                     quaternions: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the poses of :func:`_poses_to_arrays` without exact repeats (``repeats``)."""
    keep = ~repeats(stamps_ns, points, quaternions)
    return points[keep], stamps_ns[keep], quaternions[keep]


def _in_stamp_order(stamps_ns: np.ndarray) -> np.ndarray:
    """
    Return (P,) bool: the most poses whose (P,) stamps strictly increase, in their order.

    The longest strictly increasing subsequence (patience sorting), so a stray stamp costs its
    own pose, not those after it; of poses at the same stamp the first is kept, as the live
    recording keeps it.
    """
    keep = np.ones(len(stamps_ns), dtype=bool)
    if np.all(np.diff(stamps_ns) > 0):
        return keep
    tails: List[int] = []         # tails[k]: least last stamp of an increasing run of k + 1
    ends: List[int] = []          # the pose ending that run
    before = [-1] * len(stamps_ns)
    for i, stamp in enumerate(stamps_ns.tolist()):
        k = bisect_left(tails, stamp)
        if k < len(tails) and tails[k] == stamp:
            continue              # a stamp already taken by an earlier pose
        before[i] = ends[k - 1] if k else -1
        if k == len(tails):
            tails.append(stamp)
            ends.append(i)
        else:
            tails[k], ends[k] = stamp, i
    keep[:] = False
    i = ends[-1]
    while i >= 0:
        keep[i] = True
        i = before[i]
    return keep


def _split_at_gaps(stamps_ns: np.ndarray, gap: Optional[float]) -> List[Tuple[int, int]]:
    """
    [start, stop) index ranges of a pose stream, cut where a stamp jumps by more than gap.

    Forward (a pause between recordings) or back (a clock started again: simulated time, a
    restarted driver). A smaller step back stays in its demonstration (:func:`_in_stamp_order`).
    """
    if len(stamps_ns) == 0:
        return []
    steps = np.diff(stamps_ns).astype(float) * 1e-9
    if gap is None:
        positive = steps[steps > 0]
        period = float(np.median(positive)) if positive.size else 0.0
        gap = max(MIN_DEFAULT_GAP, GAP_PERIODS * period)
    cuts = np.flatnonzero(np.abs(steps) > gap) + 1
    bounds = np.concatenate([[0], cuts, [len(stamps_ns)]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


# --- writing -----------------------------------------------------------------------------------


def _make_pose(point: np.ndarray, axes: Tuple[int, ...], stamp_ns: int, frame_id: str,
               quaternion=(0.0, 0.0, 0.0, 1.0)):
    types = _TYPESTORE.types
    xyz = [0.0, 0.0, 0.0]
    for value, axis in zip(point, axes):
        xyz[axis] = float(value)
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        frame_id=frame_id)
    pose = types['geometry_msgs/msg/Pose'](
        position=types['geometry_msgs/msg/Point'](x=xyz[0], y=xyz[1], z=xyz[2]),
        orientation=types['geometry_msgs/msg/Quaternion'](
            x=float(quaternion[0]), y=float(quaternion[1]), z=float(quaternion[2]),
            w=float(quaternion[3])))
    return types[POSE_TYPE](header=header, pose=pose)


def _prepare(path, demos, dims, storage: str):
    axes, orientation = split_dims(dims)
    if storage not in STORAGES:
        raise ValueError(f'unknown storage {storage!r}: choose from {sorted(STORAGES)}')
    if isinstance(demos, Demonstration):
        demos = [demos]
    demos = [validate_demonstration(d, i) for i, d in enumerate(demos)]
    if not demos:
        raise ValueError('no demonstrations to write')
    for i, demo in enumerate(demos):
        if demo.n_dims != len(axes):
            raise ValueError(f'demonstration {i} has {demo.n_dims} dimensions but dims '
                             f'{list(dims)} names {len(axes)} position axes')
        if orientation and demo.orientations is None:
            raise ValueError(f'demonstration {i} carries no orientations but dims {list(dims)} '
                             'name orientation')
    path = Path(path)
    if path.exists():
        raise BagError(f'{path} exists already; rosbag2 bags are written to a new directory')
    return path, axes, demos


def _relative_ns(demo: Demonstration) -> np.ndarray:
    return np.round((demo.times - demo.times[0]) * 1e9).astype(np.int64)


def _quaternions(demo: Demonstration):
    """Return each pose's quaternion: the demonstration's, else the identity."""
    if demo.orientations is not None:
        return demo.orientations
    return np.tile([0.0, 0.0, 0.0, 1.0], (demo.n_samples, 1))


def _write(path: Path, topic: str, msgtype: str, storage: str, stamped_messages) -> None:
    try:
        with Writer(path, version=9, storage_plugin=STORAGES[storage]) as writer:
            connection = writer.add_connection(topic, msgtype, typestore=_TYPESTORE)
            for stamp_ns, message in stamped_messages:
                writer.write(connection, int(stamp_ns),
                             bytes(_TYPESTORE.serialize_cdr(message, msgtype)))
    except Exception as error:
        raise BagError(f'cannot write bag {path}: {type(error).__name__}: {error}') from None


def write_path_bag(path, topic: str, demos, dims: Sequence[str] = ('x', 'y'),
                   frame_id: str = 'world', storage: str = 'mcap',
                   start_time: float = DEFAULT_START_TIME, gap_s: float = 1.0) -> Path:
    """
    Write demonstrations to a new bag, one ``nav_msgs/msg/Path`` message per demonstration.

    Parameters
    ----------
    path
        the bag directory to create (it must not exist).
    topic
        the topic name, e.g. ``'/demonstrations'``.
    demos
        Demonstration objects or ``(positions, times)`` pairs, positions ``(T, n)`` with
        ``n`` the number of position axes in ``dims``, times ``(T,)`` in s; a
        demonstration's orientations ``(T, 4)`` are written with its poses (identity
        without them).
    dims
        the axis each position column is written to; the other axes are 0. With ``rx, ry,
        rz`` every demonstration must carry orientations.
    frame_id
        the header frame of the path and of every pose.
    storage
        ``'mcap'`` or ``'sqlite3'``.
    start_time
        stamp of the first pose of the first demonstration, s since the epoch.
    gap_s
        s between the end of one demonstration and the start of the next.

    Returns
    -------
        The bag path. Pose stamps are ``start_time`` + offset + the demonstration's own times
        (relative to its first sample); each Path is stamped, and written, at its last pose.

    Raises
    ------
        ValueError: invalid demonstrations, dims or storage. BagError: the path exists.

    """
    path, axes, demos = _prepare(path, demos, dims, storage)
    types = _TYPESTORE.types

    def messages():
        offset = int(round(start_time * 1e9))
        for demo in demos:
            stamps = offset + _relative_ns(demo)
            poses = [_make_pose(p, axes, s, frame_id, q)
                     for p, s, q in zip(demo.positions, stamps, _quaternions(demo))]
            header = types['std_msgs/msg/Header'](stamp=poses[-1].header.stamp,
                                                  frame_id=frame_id)
            yield stamps[-1], types[PATH_TYPE](header=header, poses=poses)
            offset = int(stamps[-1]) + int(round(gap_s * 1e9))

    _write(path, topic, PATH_TYPE, storage, messages())
    return path


def write_pose_bag(path, topic: str, demos, dims: Sequence[str] = ('x', 'y'),
                   frame_id: str = 'world', storage: str = 'mcap', gap_s: float = 2.0,
                   start_time: float = DEFAULT_START_TIME) -> Path:
    """
    Write demonstrations to a new bag as one ``geometry_msgs/msg/PoseStamped`` stream.

    Parameters
    ----------
    path
        the bag directory to create (it must not exist).
    topic
        the topic name, e.g. ``'/pose'``.
    demos
        Demonstration objects or ``(positions, times)`` pairs, positions ``(T, n)`` with
        ``n`` the number of position axes in ``dims``, times ``(T,)`` in s; a
        demonstration's orientations ``(T, 4)`` are written with its poses (identity
        without them).
    dims
        the axis each position column is written to; the other axes are 0. With ``rx, ry,
        rz`` every demonstration must carry orientations.
    frame_id
        the header frame of every pose.
    storage
        ``'mcap'`` or ``'sqlite3'``.
    gap_s
        s of silence between consecutive demonstrations; keep it above the reader's
        gap (by default max(0.5 s, 20 sampling periods)) so they are split again.
    start_time
        stamp of the first pose, s since the epoch.

    Returns
    -------
        The bag path. Each pose is written at its header stamp.

    Raises
    ------
        ValueError: invalid demonstrations, dims, storage or gap_s. BagError: the path exists.

    """
    if not np.isfinite(gap_s) or gap_s <= 0:
        raise ValueError(f'gap_s must be a positive number of seconds, got {gap_s}')
    path, axes, demos = _prepare(path, demos, dims, storage)

    def messages():
        offset = int(round(start_time * 1e9))
        for demo in demos:
            stamps = offset + _relative_ns(demo)
            for point, stamp, q in zip(demo.positions, stamps, _quaternions(demo)):
                yield stamp, _make_pose(point, axes, stamp, frame_id, q)
            offset = int(stamps[-1]) + int(round(gap_s * 1e9))

    _write(path, topic, POSE_TYPE, storage, messages())
    return path


def write_demonstrations_bag(path, demos, topic: str = '/demonstrations',
                             dims: Sequence[str] = ('x', 'y', 'z'), frame_id: str = 'world',
                             storage: str = 'mcap') -> Path:
    """
    Persist demonstrations as a Path bag (see :func:`write_path_bag`), e.g. for the trainer.

    The default topic and dims match what ``read_bag_demonstrations(path, '/demonstrations')``
    reads back.
    """
    return write_path_bag(path, topic, demos, dims=dims, frame_id=frame_id, storage=storage)


# --- checks and the trainer's store ------------------------------------------------------------

# A demonstration whose motion along the axes left out of ``dims`` is more than this fraction of
# its motion along ``dims`` was made in more dimensions than the field is learned in: learning
# from its projection would command a motion that was never shown.
OFF_AXIS_FRACTION = 0.1


def off_axis_rejection(positions_xyz: np.ndarray, dims: Sequence[str]) -> Optional[str]:
    """
    Return why a (T, 3) x, y, z demonstration does not live on ``dims``, or None if it does.

    It does not when its extent (max - min) along an axis not in ``dims`` exceeds
    ``OFF_AXIS_FRACTION`` times its largest extent along ``dims``.
    """
    axes = check_dims(dims)
    positions_xyz = np.asarray(positions_xyz, dtype=float).reshape(-1, 3)
    extent = positions_xyz.max(axis=0) - positions_xyz.min(axis=0)
    inside = float(max(extent[list(axes)]))
    for axis in range(3):
        if axis not in axes and extent[axis] > OFF_AXIS_FRACTION * inside:
            return (f'it moves {extent[axis]:.3g} along {"xyz"[axis]}, which is not in dims '
                    f'{list(dims)} (it moves {inside:.3g} along them): a demonstration of '
                    'another dimension; add the axis to dims or record in the plane')
    return None


class DemonstrationStore:
    """
    Demonstrations kept on disk, one rosbag2 (mcap, ``nav_msgs/msg/Path``) per demonstration.

    Each demonstration is written as ``<directory>/demo_<k>/``: first to a hidden temporary
    directory, then renamed, so a process killed while writing leaves either the whole bag or
    a hidden leftover that the next :meth:`load` deletes. Positions are stored on all three
    axes, so a restart with other ``dims`` still reads the right values, and each pose's
    orientation with them (identity for a demonstration given without orientations).
    """

    TOPIC = '/demonstrations'
    PREFIX = 'demo_'

    def __init__(self, directory):
        self.directory = Path(directory)
        self._next = 0

    def _bags(self) -> List[Path]:
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir()
                      if p.is_dir() and p.name.startswith(self.PREFIX))

    def load(self, orientation: bool = False
             ) -> Tuple[List[Tuple[Demonstration, str]], List[str]]:
        """
        Read every stored demonstration (x, y, z) and delete leftovers of interrupted writes.

        Parameters
        ----------
        orientation
            the orientations are needed: a bag with a quaternion that is not a rotation is
            rejected (with the reason) instead of read without orientations.

        Returns
        -------
            ``([(demo, frame_id)], rejected)``: demonstrations named after their bag, with
            their orientations, and one reason per bag that could not be used (it stays on
            disk for inspection).

        """
        self.directory.mkdir(parents=True, exist_ok=True)
        for leftover in self.directory.iterdir():
            if leftover.name.startswith('.'):
                _remove_tree(leftover)
        loaded, rejected = [], []
        for bag in self._bags():
            try:
                self._next = max(self._next, int(bag.name[len(self.PREFIX):]) + 1)
            except ValueError:
                pass
            try:
                dims = ('x', 'y', 'z', 'rx', 'ry', 'rz') if orientation else ('x', 'y', 'z')
                demos, reasons = read_bag_demonstrations(bag, self.TOPIC, dims=dims)
                frame = _first_frame(bag)
            except ValueError as error:
                rejected.append(f'{bag.name}: {error}')
                continue
            rejected.extend(f'{bag.name}: {reason}' for reason in reasons)
            for demo in demos:
                loaded.append((Demonstration(demo.positions, demo.times, None, bag.name,
                                             demo.orientations), frame))
        return loaded, rejected

    def add(self, positions_xyz: np.ndarray, times: np.ndarray, frame_id: str,
            orientations: Optional[np.ndarray] = None) -> str:
        """
        Write one (T, 3) demonstration at (T,) times s; return its bag's name.

        :param orientations: (T, 4) unit quaternions ``[x, y, z, w]`` of its poses, or None
            (identity is written).
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        name = f'{self.PREFIX}{self._next:06d}'
        self._next += 1
        tmp = self.directory / f'.writing_{name}'
        _remove_tree(tmp)
        demo = Demonstration(positions_xyz, times, orientations=orientations)
        write_path_bag(tmp, self.TOPIC, [demo], dims=('x', 'y', 'z'), frame_id=frame_id)
        for written in tmp.iterdir():   # on disk before the rename makes the bag visible
            fd = os.open(written, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.rename(tmp, self.directory / name)
        _fsync_directory(self.directory)
        return name

    def remove(self, name: str) -> bool:
        """Delete the stored demonstration ``name`` (as :meth:`add` returned); False if absent."""
        bag = self.directory / name
        if not name.startswith(self.PREFIX) or '/' in name or not bag.is_dir():
            return False
        hidden = self.directory / f'.deleting_{name}'
        os.rename(bag, hidden)
        _remove_tree(hidden)
        _fsync_directory(self.directory)
        return True

    def clear(self) -> int:
        """Delete every stored demonstration; return how many there were."""
        bags = self._bags()
        for bag in bags:
            # Hidden first (atomic), so a kill during the deletion cannot bring half a bag back.
            hidden = self.directory / f'.deleting_{bag.name}'
            os.rename(bag, hidden)
            _remove_tree(hidden)
        if bags:
            _fsync_directory(self.directory)
        return len(bags)


def _first_frame(bag: Path) -> str:
    with Reader(bag) as reader:
        for connection, _, raw in reader.messages():
            return str(_TYPESTORE.deserialize_cdr(raw, connection.msgtype).header.frame_id)
    return ''


def _remove_tree(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
