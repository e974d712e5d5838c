"""
The demonstrations a trainer holds: each validated on arrival, kept or rejected with a reason.

A demonstration arrives as (T, 3) positions on x, y, z and (T,) times in seconds, from a bag,
a message or a recording. It is rejected, with the reason, for non-finite values, fewer than 3
samples, times that do not strictly increase, zero duration, another frame, or motion along an
axis outside ``dims`` (a demonstration of another dimension); otherwise its projection on
``dims`` is kept. With a :class:`~cvf_ros.data.bags.DemonstrationStore` every new one is
written to disk (synced) before it counts as kept, and :meth:`DemonstrationBuffer.load_store`
brings them back after a restart. Safe to use from several threads.
"""

from dataclasses import dataclass
import threading
from typing import Callable, List, Optional, Sequence, Tuple

from cvf_ros.data.axes import AXES
from cvf_ros.data.bags import off_axis_rejection, read_bag_demonstrations
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstration
import numpy as np

# Reasons held between two snapshots (a flood of bad paths must not grow memory without bound).
MAX_REASONS_HELD = 100

Log = Callable[[str], None]


def one_line(text) -> str:
    """Return ``text`` with every run of white space (newlines too) as one space."""
    return ' '.join(str(text).split())


@dataclass(frozen=True)
class Snapshot:
    """
    What a retrain fits on, taken at one moment.

    :param demos: the demonstrations held, projected on ``dims``.
    :param frame_id: their frame ('' if none was given).
    :param rejected: reasons of the rejections since the previous snapshot (at most
        ``MAX_REASONS_HELD``).
    :param n_rejected: how many rejections there were in all (``>= len(rejected)``).
    """

    demos: List[Demonstration]
    frame_id: str
    rejected: List[str]
    n_rejected: int


class Recording:
    """Poses collected between a start and a stop: (t s, (3,) position), times increasing."""

    def __init__(self):
        self.samples: List[Tuple[float, np.ndarray]] = []
        self.frame_id = ''

    def add(self, stamp: float, position: np.ndarray, frame_id: str) -> Optional[str]:
        """Append a pose at ``stamp`` s; return why it was ignored, or None."""
        samples = self.samples
        if samples and stamp <= samples[-1][0]:
            return 'a pose whose stamp does not increase'
        if not samples:
            self.frame_id = frame_id
        samples.append((stamp, position))
        return None


class DemonstrationBuffer:
    """
    Demonstrations held for training; see the module docstring.

    :param dims: axis names the demonstrations are projected on, e.g. ``['x', 'y']``.
    :param frame_id: the frame they must be in; '' lets the first one kept set it.
    :param store: where to persist each new demonstration, or None.
    :param info: called with a message for each demonstration kept or loaded.
    :param warn: called with a message for each rejection.
    """

    def __init__(self, dims: Sequence[str], frame_id: str = '', store=None,
                 info: Optional[Log] = None, warn: Optional[Log] = None):
        self.dims = list(dims)
        self._index = [AXES.index(d) for d in self.dims]
        self._required_frame = frame_id
        self.store = store
        self._info = info or (lambda message: None)
        self._warn = warn or (lambda message: None)
        self._lock = threading.Lock()      # guards the four fields below
        self._demos: List[Demonstration] = []
        self._rejected: List[str] = []
        self._n_rejected = 0               # rejections beyond those in _rejected
        self._frame = frame_id
        self._recording: Optional[Recording] = None
        self._recorded = 0                 # recordings kept, for names

    def __len__(self) -> int:
        with self._lock:
            return len(self._demos)

    @property
    def frame_id(self) -> str:
        """Return the frame demonstrations must be in now ('' accepts any)."""
        return self._frame

    def reject(self, what: str, reason) -> str:
        """Note that ``what`` was rejected for ``reason``; return the one-line message."""
        message = one_line(f'{what}: {reason}')
        with self._lock:
            if len(self._rejected) < MAX_REASONS_HELD:
                self._rejected.append(message)
            else:
                self._n_rejected += 1
        self._warn(f'rejected {message}')
        return message

    def accept(self, positions_xyz, times, frame_id: str, name: str, persist: bool = True):
        """
        Validate a (T, 3) demonstration at (T,) times s and keep its projection on dims.

        :returns: ``(count held, None)``, or ``(None, reason)`` when it is rejected (the
            reason is also noted for the next snapshot). With ``persist`` and a store it is
            written there before it counts as kept.
        """
        try:
            if frame_id and self._frame and frame_id != self._frame:
                raise ValueError(f'it is in frame {frame_id!r}, expected {self._frame!r}')
            full = validate_demonstration(Demonstration(positions_xyz, times, name=name))
            reason = off_axis_rejection(full.positions, self.dims)
            if reason is not None:
                raise ValueError(reason)
            demo = validate_demonstration(
                Demonstration(full.positions[:, self._index], full.times, name=name))
        except ValueError as error:
            return None, self.reject(name, error)
        if persist and self.store is not None:
            try:
                stored = self.store.add(full.positions, full.times - full.times[0], frame_id)
            except (OSError, ValueError) as error:
                return None, self.reject(name, f'cannot be saved in data_dir: {error}')
            name = f'{name} (saved as {stored})'
        with self._lock:
            if frame_id and not self._frame:
                self._frame = frame_id
            self._demos.append(demo)
            count = len(self._demos)
        self._info(f'kept {name}: {demo.n_samples} samples over {demo.duration:.3g} s '
                   f'({count} held)')
        return count, None

    def load_bag(self, path: str, topic: str) -> Optional[str]:
        """
        Accept every demonstration on ``topic`` of the bag at ``path``.

        :returns: a summary, or None when the bag itself was rejected (missing, unreadable,
            another type on ``topic``).
        """
        try:
            # All three axes, so a motion outside dims can be told apart from one in them.
            demos, rejected = read_bag_demonstrations(path, topic, dims=AXES)
        except ValueError as error:   # BagError, bad dims
            self.reject(f'bag {path}', error)
            return None
        for reason in rejected:
            self.reject(f'bag {path}', reason)
        kept = sum(self.accept(demo.positions, demo.times, '', f'bag {path}: {demo.name}',
                               persist=False)[0] is not None for demo in demos)
        return (f'loaded {kept} demonstrations from {path} '
                f'({len(demos) - kept + len(rejected)} rejected)')

    def load_store(self) -> str:
        """
        Accept every demonstration the store holds (after a restart); return a summary.

        :raises OSError: the store's directory cannot be read.
        """
        stored, rejected = self.store.load()
        for reason in rejected:
            self.reject(f'data_dir {self.store.directory}', reason)
        kept = sum(self.accept(demo.positions, demo.times, frame, demo.name,
                               persist=False)[0] is not None for demo, frame in stored)
        return f'reloaded {kept} demonstrations from {self.store.directory}'

    def snapshot(self) -> Snapshot:
        """Return the demonstrations held and the rejections since the last snapshot."""
        with self._lock:
            rejected, self._rejected = self._rejected, []
            dropped, self._n_rejected = self._n_rejected, 0
            return Snapshot(list(self._demos), self._frame, rejected, len(rejected) + dropped)

    def clear(self) -> Tuple[bool, str]:
        """Forget every demonstration (on disk too); return (success, message)."""
        with self._lock:
            count = len(self._demos)
            self._demos = []
            self._rejected = []
            self._n_rejected = 0
            self._frame = self._required_frame
        message = f'forgot {count} demonstrations'
        if self.store is None:
            return True, message
        try:
            removed = self.store.clear()
        except OSError as error:
            return False, message + f', but cannot delete them from data_dir: {error}'
        return True, message + f' (deleted {removed} from data_dir)'

    # -- recording -----------------------------------------------------------------------------

    @property
    def recording(self) -> Optional[Recording]:
        """Return the recording in progress, or None."""
        return self._recording

    def recording_frame(self) -> str:
        """Return the frame the next recorded pose must be in ('' accepts any)."""
        recording = self._recording
        return (recording.frame_id if recording is not None else '') or self._frame

    def start_recording(self) -> Tuple[bool, str]:
        """Start collecting poses; return (success, message)."""
        recording = self._recording
        if recording is not None:
            return False, f'already recording ({len(recording.samples)} poses so far)'
        self._recording = Recording()
        return True, f'recording pose on {self.dims}'

    def stop_recording(self) -> Tuple[bool, str]:
        """End the recording and accept it as one demonstration; return (success, message)."""
        recording, self._recording = self._recording, None
        if recording is None:
            return False, 'not recording'
        name = f'recording[{self._recorded}]'
        samples = recording.samples
        if not samples:
            self.reject(name, 'no valid pose arrived while recording')
            return False, f'{name} rejected: no valid pose arrived while recording'
        times = np.array([t for t, _ in samples])
        positions = np.array([p for _, p in samples])
        count, reason = self.accept(positions, times - times[0], recording.frame_id, name)
        if count is None:
            return False, f'rejected {reason}'
        self._recorded += 1
        return True, (f'kept {name}: {len(samples)} poses over {times[-1] - times[0]:.3g} s; '
                      f'{count} demonstrations held')
