"""
The demonstrations a trainer holds: each validated on arrival, kept or rejected with a reason.

A demonstration arrives as (T, 3) positions on x, y, z and (T,) times in seconds, from a bag,
a message or a recording. It is rejected, with the reason, for non-finite values, fewer than 3
samples, times that do not strictly increase, zero duration, another frame, motion along an
axis outside ``dims`` (a demonstration of another dimension), or no motion at all on ``dims``
(every position, and with orientation every pose, the same); otherwise its projection on
``dims`` is kept. When ``dims`` name the orientation axes ``rx, ry, rz`` every demonstration
must also carry its poses' orientations, (T, 4) unit quaternions ``[x, y, z, w]``, and one
without them or with a quaternion that is not a rotation (not finite, zero, not unit) is
rejected with the reason; position-only dims ignore orientations, as before they existed.
One that barely moves against the others held (the arm held still) is kept, with a warning,
but left out of every fit while it does (:meth:`DemonstrationBuffer.snapshot`).
With a :class:`~cvf_ros.data.bags.DemonstrationStore` every new one is
written to disk (synced) before it counts as kept, and :meth:`DemonstrationBuffer.load_store`
brings them back after a restart. Safe to use from several threads.

A recording (poses between a start and a stop) is one demonstration only if it is one sampled
motion from one publisher: it is rejected, with the reason, when more than one publisher was on
the pose topic while it ran, or when :func:`~cvf_ros.control.stream_checks.stream_rejection`
finds a gap, a burst, a jump or two interleaved streams; the answer also counts the poses
ignored and why (another frame, a bad orientation, ...). :meth:`DemonstrationBuffer.listing`
describes the demonstrations held (source, samples, duration, spread from the others) and
:meth:`DemonstrationBuffer.drop` forgets one, by name or the last.
"""

from dataclasses import dataclass
import re
import threading
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from cvf_ros.control.stream_checks import stream_rejection
from cvf_ros.data.axes import AXES
from cvf_ros.data.bags import bag_frames, BagError, off_axis_rejection, read_bag_demonstrations
from cvf_ros.learning.averaging import phase_aligned
from cvf_ros.learning.demonstrations import (Demonstration, end_spread_note,
                                             recorded_timing_rejection, rest_note,
                                             still_reasons, validate_demonstration,
                                             without_still)
from cvf_ros.learning.pose_space import learned_states, ORIENTATION_AXES, split_dims
import numpy as np

# Reasons held between two snapshots (a flood of bad paths must not grow memory without bound).
MAX_REASONS_HELD = 100

Log = Callable[[str], None]

# Kinds of ignored poses counted per recording (a flood of random frame names must not grow it).
MAX_IGNORED_KINDS = 20
MAX_NAMES_IN_ANSWER = 10
_VALUES = re.compile(r"\[.*?\]|'.*?'|[-+]?\b\d[\d.e+-]*")


def one_line(text) -> str:
    """Return ``text`` with every run of white space (newlines too) as one space."""
    return ' '.join(str(text).split())


def _without_name(error, name: str) -> str:
    """Return a validation error's text without the demonstration's name it starts with."""
    text = str(error)
    if name and text.startswith(name) and text[len(name):len(name) + 1] in (',', ':'):
        text = text[len(name) + 1:].lstrip()
    return text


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
    """
    Poses collected between a start and a stop: (t s, (3,) position), times increasing.

    ``orientations`` holds each pose's (4,) quaternion when they were given (all or none).

    Also what the recording must answer for: the poses ignored (by kind of problem) and the
    most publishers seen on the pose topic while it ran.
    """

    def __init__(self):
        self._lock = threading.Lock()    # poses come in on another thread than the stop
        self.samples: List[Tuple[float, np.ndarray]] = []
        self.orientations: List[np.ndarray] = []
        self.frame_id = ''
        self.ignored: Dict[str, List] = {}     # kind -> [count, first message]
        self.max_publishers = 0
        self.publisher_names: List[str] = []

    def add(self, stamp: float, position: np.ndarray, frame_id: str,
            orientation: Optional[np.ndarray] = None) -> Optional[str]:
        """
        Append a pose at ``stamp`` s; return why it was ignored, or None.

        :param orientation: its (4,) unit quaternion, for a recording with orientations.
        """
        with self._lock:
            samples = self.samples
            if samples and stamp <= samples[-1][0]:
                return self.ignore('a pose whose stamp does not increase')
            if not samples:
                self.frame_id = frame_id
            samples.append((stamp, position))
            if orientation is not None:
                self.orientations.append(orientation)
        return None

    def contents(self) -> Tuple[list, list]:
        """Return copies of (samples, orientations), taken together."""
        with self._lock:
            return list(self.samples), list(self.orientations)

    def ignore(self, reason) -> str:
        """Count a pose ignored for ``reason``; return the reason as one line."""
        message = one_line(reason)
        kind = _VALUES.sub('', message)
        entry = self.ignored.get(kind)
        if entry is not None:
            entry[0] += 1
        elif len(self.ignored) < MAX_IGNORED_KINDS:
            self.ignored[kind] = [1, message]
        return message

    def note_publishers(self, count: int, names: Callable[[], List[str]]) -> None:
        """Note ``count`` publishers on the pose topic now; ``names()`` lists them (costly)."""
        if count > self.max_publishers:
            self.max_publishers = count
            if count > 1:
                self.publisher_names = list(names())

    def ignored_summary(self) -> str:
        """Return '; ignored N poses: k1 x reason1, ...' or '' when none was ignored."""
        if not self.ignored:
            return ''
        total = sum(count for count, _ in self.ignored.values())
        parts = ', '.join(f'{count} x {message}' for count, message in self.ignored.values())
        return f'; ignored {total} poses: {parts}'

    def rejection(self) -> Optional[str]:
        """Return why the samples are not one demonstration from one publisher, or None."""
        if self.max_publishers > 1:
            names = ', '.join(self.publisher_names) or 'names unknown'
            return (f'{self.max_publishers} publishers were on pose while recording ({names}): '
                    'their poses cannot be told apart; stop or remap the others and record '
                    'again')
        times = np.array([t for t, _ in self.samples])
        positions = np.array([p for _, p in self.samples]).reshape(len(times), -1)
        # As bags and Paths are: stamps that time nothing.
        problem = recorded_timing_rejection(np.round((times - times[0]) * 1e9))
        return problem if problem is not None else stream_rejection(times, positions)


@dataclass(frozen=True)
class Held:
    """
    One demonstration held.

    :param demo: its projection on ``dims`` (positions (T, n) on the position axes, times
        (T,) s, orientations (T, 4) with orientation axes), named.
    :param positions_xyz: (T, 3) its positions on x, y, z (for display).
    :param source: where it came from: ``topic``, ``recording``, ``bag <path>`` or
        ``data_dir``.
    :param stored: its bag's name in ``data_dir`` ('' when not persisted).
    """

    demo: Demonstration
    positions_xyz: np.ndarray
    source: str
    stored: str = ''

    def names(self) -> Tuple[str, ...]:
        """Return the names it answers to (its own, and its bag's in data_dir)."""
        return (self.demo.name, self.stored) if self.stored else (self.demo.name,)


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
        index, self.has_orientation = split_dims(self.dims)
        self._index = list(index)
        self._position_dims = [AXES[i] for i in index]
        self._required_frame = frame_id
        self.store = store
        self._info = info or (lambda message: None)
        self._warn = warn or (lambda message: None)
        self._lock = threading.Lock()      # guards the fields below
        self._held: List[Held] = []
        self._rejected: List[str] = []
        self._n_rejected = 0               # rejections beyond those in _rejected
        self._frame = frame_id
        self._recording: Optional[Recording] = None
        self._recorded = 0                 # recordings kept, for names
        self.version = 0                   # + 1 at every change of the demonstrations held

    def __len__(self) -> int:
        with self._lock:
            return len(self._held)

    @property
    def frame_id(self) -> str:
        """Return the frame demonstrations must be in now ('' accepts any)."""
        return self._frame

    def held(self) -> List[Held]:
        """Return the demonstrations held, oldest first (a copy of the list)."""
        with self._lock:
            return list(self._held)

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

    def accept(self, positions_xyz, times, frame_id: str, name: str, persist: bool = True,
               source: str = 'topic', orientations=None):
        """
        Validate a (T, 3) demonstration at (T,) times s and keep its projection on dims.

        :param source: where it comes from, for :meth:`listing`; ``data_dir`` means ``name``
            is its bag in the store.
        :param orientations: (T, 4) unit quaternions ``[x, y, z, w]`` of its poses; needed
            when dims name orientation, ignored otherwise.
        :returns: ``(count held, None)``, or ``(None, reason)`` when it is rejected (the
            reason is also noted for the next snapshot). With ``persist`` and a store it is
            written there before it counts as kept.
        """
        try:
            if frame_id and self._frame and frame_id != self._frame:
                raise ValueError(f'it is in frame {frame_id!r}, expected {self._frame!r}')
            if not self.has_orientation:
                orientations = None
            elif orientations is None:
                raise ValueError(f'it carries no orientations, and dims {self.dims} name '
                                 'orientation')
            full = validate_demonstration(Demonstration(positions_xyz, times, name=name,
                                                        orientations=orientations))
            reason = off_axis_rejection(full.positions, self._position_dims)
            if reason is not None:
                raise ValueError(reason)
            demo = validate_demonstration(
                Demonstration(full.positions[:, self._index], full.times, name=name,
                              orientations=full.orientations))
            # Alone, only one that never moves is known to be no motion (still_reasons).
            reason = still_reasons([demo])[0]
            if reason is not None:
                raise ValueError(reason)
        except ValueError as error:
            return None, self.reject(name, _without_name(error, name))
        stored = name if source == 'data_dir' else ''
        if persist and self.store is not None:
            try:
                stored = self.store.add(full.positions, full.times - full.times[0], frame_id,
                                        full.orientations)
            except (OSError, ValueError) as error:
                return None, self.reject(name, f'cannot be saved in data_dir: {error}')
            name = f'{name} (saved as {stored})'
        with self._lock:
            if frame_id and not self._frame:
                self._frame = frame_id
            others = [h.demo for h in self._held]
            self._held.append(Held(demo, full.positions, source, stored))
            count = len(self._held)
            self.version += 1
        self._info(f'kept {name}: {demo.n_samples} samples over {demo.duration:.3g} s '
                   f'({count} held)')
        note = rest_note(demo, name)
        if note is not None:
            self._warn(note)
        if others:
            still = still_reasons(others + [demo])[-1]
            if still is not None:
                self._warn(f'{name} is kept but left out of the fits: {still}; drop it if it '
                           'was not meant as a motion')
        return count, None

    def load_bag(self, path: str, topic: str) -> Optional[str]:
        """
        Accept every demonstration on ``topic`` of the bag at ``path``, in the bag's frame.

        :returns: a summary, or None when the bag itself was rejected (missing, unreadable,
            another type on ``topic``, poses in more than one frame).
        """
        try:
            # All three axes, so a motion outside dims can be told apart from one in them.
            axes = AXES + ORIENTATION_AXES if self.has_orientation else AXES
            ignored = []
            demos, rejected = read_bag_demonstrations(path, topic, dims=axes, ignored=ignored)
            frames = bag_frames(path, topic)
        except ValueError as error:   # BagError, bad dims
            self.reject(f'bag {path}', error)
            return None
        if len(frames) > 1:
            self.reject(f'bag {path}', BagError(f'{topic} is in {len(frames)} frames '
                                                f'{frames[:5]}: one model has one frame'))
            return None
        frame = frames[0] if frames else ''
        for reason in rejected:
            self.reject(f'bag {path}', reason)
        for note in ignored:
            self._warn(f'bag {path}: {note}')
        kept = sum(self.accept(demo.positions, demo.times, frame, f'bag {path}: {demo.name}',
                               persist=False, source=f'bag {path}',
                               orientations=demo.orientations)[0] is not None
                   for demo in demos)
        return (f'loaded {kept} demonstrations from {path} in frame {frame!r} '
                f'({len(demos) - kept + len(rejected)} rejected)')

    def load_store(self) -> str:
        """
        Accept every demonstration the store holds (after a restart); return a summary.

        :raises OSError: the store's directory cannot be read.
        """
        stored, rejected = self.store.load(orientation=self.has_orientation)
        for reason in rejected:
            self.reject(f'data_dir {self.store.directory}', reason)
        kept = sum(self.accept(demo.positions, demo.times, frame, demo.name,
                               persist=False, source='data_dir',
                               orientations=demo.orientations)[0] is not None
                   for demo, frame in stored)
        return f'reloaded {kept} demonstrations from {self.store.directory}'

    def snapshot(self) -> Snapshot:
        """
        Return the demonstrations to fit and the rejections since the last snapshot.

        The demonstrations are those held but the ones that do not move against the others
        (:func:`~cvf_ros.learning.demonstrations.still_reasons`): those stay held, and each
        time they are left out a note saying so and why joins the rejections (and the
        warnings). Demonstrations ending at clearly different points are fitted, with a
        warning (:func:`~cvf_ros.learning.demonstrations.end_spread_note`).
        """
        with self._lock:
            rejected, self._rejected = self._rejected, []
            dropped, self._n_rejected = self._n_rejected, 0
            demos, frame = [h.demo for h in self._held], self._frame
        try:
            demos, notes = without_still(demos)
        except ValueError as error:     # none moves: the fit refuses them, with its reason
            notes = [one_line(error)]
        for note in notes:
            self._warn(note)
        try:
            states = learned_states(self.dims, demos) if len(demos) > 1 else None
            spread = end_spread_note(demos, states=states)
        except ValueError:    # a turn the pose space refuses: the fit says why
            spread = None
        if spread is not None:
            self._warn(spread)
        count = len(rejected) + dropped + len(notes)
        rejected = rejected + notes[:max(MAX_REASONS_HELD - len(rejected), 0)]
        return Snapshot(demos, frame, rejected, count)

    def clear(self) -> Tuple[bool, str]:
        """Forget every demonstration (on disk too); return (success, message)."""
        with self._lock:
            count = len(self._held)
            self._held = []
            self._rejected = []
            self._n_rejected = 0
            self._frame = self._required_frame
            self.version += 1
        message = f'forgot {count} demonstrations'
        if self.store is None:
            return True, message
        try:
            removed = self.store.clear()
        except OSError as error:
            return False, message + f', but cannot delete them from data_dir: {error}'
        return True, message + f' (deleted {removed} from data_dir)'

    # -- listing and dropping one --------------------------------------------------------------

    def listing(self) -> str:
        """
        Describe every demonstration held, one entry each, on one line.

        Each entry: index, name, source, samples, duration (s) and, with two or more held,
        its spread from the others: the RMS distance (position unit) between it and the
        phase-aligned average of the others, the outlier check before a retrain.
        """
        held = self.held()
        if not held:
            return f'no demonstrations held (dims {self.dims}, frame {self._frame!r})'
        spreads = _spreads([h.demo for h in held])
        entries = []
        for k, (h, spread) in enumerate(zip(held, spreads)):
            stored = f', data_dir {h.stored}' if h.stored and h.stored != h.demo.name else ''
            spread_text = '' if spread is None else f', spread {spread:.3g} from the others'
            entries.append(f'[{k}] {h.demo.name}: {h.source}{stored}, {h.demo.n_samples} '
                           f'samples, {h.demo.duration:.3g} s{spread_text}')
        return (f'{len(held)} demonstrations held on {self.dims} in frame {self._frame!r}: '
                + '; '.join(entries))

    def drop(self, name: str = '') -> Tuple[bool, str]:
        """
        Forget the demonstration called ``name`` ('' = the last one kept), on disk too.

        A name is the one :meth:`listing` shows or its bag in data_dir. Returns (success,
        message); the message names what was dropped, or why nothing was.
        """
        with self._lock:
            if not self._held:
                return False, 'no demonstrations held: nothing to drop'
            if not name:
                index = len(self._held) - 1
            else:
                matches = [k for k, h in enumerate(self._held) if name in h.names()]
                if not matches:
                    names = [h.demo.name for h in self._held]
                    more = len(names) - MAX_NAMES_IN_ANSWER
                    listed = ', '.join(names[-MAX_NAMES_IN_ANSWER:])
                    return False, (f'no demonstration named {name!r}; held: '
                                   + (f'... ({more} more), ' if more > 0 else '') + listed)
                index = matches[-1]
            held = self._held.pop(index)
            count = len(self._held)
            if not count:
                self._frame = self._required_frame
            self.version += 1
        what = (f'dropped {held.demo.name} ({held.source}, {held.demo.n_samples} samples over '
                f'{held.demo.duration:.3g} s)')
        if held.source.startswith('bag '):
            what += '; it is read again from bag_paths at the next start'
        if held.stored and self.store is not None:
            try:
                if self.store.remove(held.stored):
                    what += f', deleted {held.stored} from data_dir'
            except OSError as error:
                return False, one_line(f'{what}, but cannot delete {held.stored} from '
                                       f'data_dir: {error}; {count} demonstrations held')
        self._info(what)
        return True, one_line(f'{what}; {count} demonstrations held')

    # -- recording -----------------------------------------------------------------------------

    @property
    def recording(self) -> Optional[Recording]:
        """Return the recording in progress, or None."""
        return self._recording

    def recording_frame(self) -> str:
        """Return the frame the next recorded pose must be in ('' accepts any)."""
        recording = self._recording
        return (recording.frame_id if recording is not None else '') or self._frame

    def start_recording(self, publishers: int = 1,
                        names: Callable[[], List[str]] = list) -> Tuple[bool, str]:
        """
        Start collecting poses; return (success, message).

        :param publishers: publishers on the pose topic now; more than one refuses the start
            (their poses could not be told apart).
        :param names: ``() -> [name]`` of those publishers, for the answer.
        """
        recording = self._recording
        if recording is not None:
            return False, f'already recording ({len(recording.samples)} poses so far)'
        if publishers > 1:
            return False, (f'not recording: {publishers} publishers are on pose '
                           f'({", ".join(names()) or "names unknown"}); a recording must come '
                           'from one, stop or remap the others')
        self._recording = Recording()
        self._recording.max_publishers = publishers
        note = '' if publishers else ' (no publisher on pose yet)'
        return True, f'recording pose on {self.dims}{note}'

    def stop_recording(self) -> Tuple[bool, str]:
        """End the recording and accept it as one demonstration; return (success, message)."""
        recording, self._recording = self._recording, None
        if recording is None:
            return False, 'not recording'
        name = f'recording[{self._recorded}]'
        samples, turns = recording.contents()
        ignored = recording.ignored_summary()
        if not samples:
            reason = f'no valid pose arrived while recording{ignored}'
            self.reject(name, reason)
            return False, one_line(f'{name} rejected: {reason}')
        reason = recording.rejection()
        if reason is not None:
            self.reject(name, reason + ignored)
            return False, one_line(f'{name} rejected: {reason}{ignored}')
        times = np.array([t for t, _ in samples])
        positions = np.array([p for _, p in samples])
        orientations = np.array(turns) if turns else None
        count, reason = self.accept(positions, times - times[0], recording.frame_id, name,
                                    source='recording', orientations=orientations)
        if count is None:
            return False, one_line(f'rejected {reason}{ignored}')
        self._recorded += 1
        return True, one_line(f'kept {name}: {len(samples)} poses over '
                              f'{times[-1] - times[0]:.3g} s; {count} demonstrations held'
                              f'{ignored}')


def _spreads(demos: List[Demonstration]) -> List[Optional[float]]:
    """RMS distance of each demonstration from the phase-aligned average of the others."""
    if len(demos) < 2:
        return [None] * len(demos)
    try:
        _, resampled = phase_aligned(demos, max(3, min(200, min(d.n_samples for d in demos))))
    except ValueError:
        return [None] * len(demos)
    total = resampled.sum(axis=0)
    spreads = []
    for k in range(len(demos)):
        others = (total - resampled[k]) / (len(demos) - 1)
        spreads.append(float(np.sqrt(np.mean(np.sum((resampled[k] - others) ** 2, axis=1)))))
    return spreads
