"""
Demonstrations: validated positions and timestamps, and the velocities estimated from them.

A demonstration is what a robot is shown once: positions ``(T, n)`` in any length unit, at
strictly increasing times ``(T,)`` in seconds. Recorded poses carry no velocities, so they are
estimated here by local quadratic fits over the real timestamps (robust to sampling jitter and to
measurement noise, unlike finite differences).
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

from cvf_ros.learning import rotations
import numpy as np

MIN_SAMPLES = 3
# Larger magnitudes are no physical position, time or velocity in any unit, and squaring their
# differences (the normalisation, the least squares) overflows to inf.
MAX_MAGNITUDE = 1e100
REST_RADIUS = 0.01     # of a path's extent: samples this close to a first one stand still
LONG_REST = 1.0        # s: a rest on the way this long is reported (``rest_note``)
REST_SMOOTHING = 0.1   # s: positions averaged over this long before rests are looked for
REST_GOES_ON = 5.0     # a rest is on the way when the path moves this many radii beyond it
# A demonstration whose reach (``reach``) is at most this fraction of the others' median is the
# arm held still, not a motion: fitted with them it would pull the goal towards where it stood.
# Small enough that a short motion among long ones (a start near the goal) is still a motion;
# the benchmarks' and LASA's demonstrations stay far above it (test_demonstration_checks).
STILL_FRACTION = 0.05
# An end point farther than this fraction of the motion's size (the median reach) from the
# demonstrations' mean end shows another goal, which one field cannot learn: it goes to the
# mean. Far above the sensor's noise, so demonstrations of one goal (the benchmarks', LASA's)
# stay far below it (test_demonstration_checks).
END_SPREAD_FRACTION = 0.05
# An end orientation turned more than this (rad) from the demonstrations' mean end orientation
# shows another goal orientation: the field turns to the mean. An angle, not a fraction of the
# motion: a place turned visibly (a part set down askew) is that many degrees however long the
# motion, and a hand guiding a tool to one place keeps its end within a few degrees.
END_TURN_SPREAD = math.radians(10.0)
MAX_NAMED = 5          # demonstrations named in one message
# Recorded poses (ROS stamps) that span less than this in all (s) are stamped with sample
# counts or garbage: no arm moves through a motion that fast.
MIN_RECORDED_SPAN = 1e-3


@dataclass(frozen=True)
class Demonstration:
    """
    One demonstrated motion.

    Attributes
    ----------
        positions: (T, n) positions, any length unit (the field is learned scale-free).
        times: (T,) strictly increasing timestamps, seconds.
        velocities: optional (T, n) measured velocities, length unit per second; estimated
            from positions and times when None.
        name: a label used in error messages and summaries.
        orientations: optional (T, 4) unit quaternions ``[x, y, z, w]`` of the poses, for a
            field that commands orientation too (``cvf_ros.learning.pose_space``).

    """

    positions: np.ndarray
    times: np.ndarray
    velocities: Optional[np.ndarray] = None
    name: str = ''
    orientations: Optional[np.ndarray] = None

    @property
    def n_samples(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.positions.shape[1])

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def velocity_estimate(self) -> np.ndarray:
        """(T, n) velocities: the measured ones if given, else estimated from positions."""
        if self.velocities is not None:
            return self.velocities
        return estimate_velocities(self.positions, self.times)


def _label(index: Optional[int], name: str) -> str:
    if index is None:       # one demonstration on its own: an index would say nothing
        return name or 'the demonstration'
    return f'demonstration {index}' + (f' ({name})' if name else '')


def validate_demonstration(demo, index: Optional[int] = None) -> Demonstration:
    """
    Return ``demo`` as a checked :class:`Demonstration` with float arrays.

    Accepts a Demonstration or a ``(positions, times)`` / ``(positions, times, velocities)``
    tuple. Raises ValueError naming the demonstration and the sample that is wrong: by its
    ``index`` in a list (and its name) when given, else by its name alone.
    """
    if isinstance(demo, Demonstration):
        positions, times, velocities, name = demo.positions, demo.times, demo.velocities, demo.name
        orientations = demo.orientations
    elif isinstance(demo, (tuple, list)) and len(demo) in (2, 3):
        positions, times = demo[0], demo[1]
        velocities = demo[2] if len(demo) == 3 else None
        name, orientations = '', None
    else:
        raise ValueError(f'{_label(index, "")}: expected a Demonstration or a (positions, times) '
                         f'pair, got {type(demo).__name__}')
    label = _label(index, name)
    try:
        positions = np.array(positions, dtype=float)
        times = np.array(times, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise ValueError(f'{label}: positions and times must be numeric arrays '
                         f'({error})') from None
    if positions.ndim == 1:
        positions = positions[:, None]
    if positions.ndim != 2:
        raise ValueError(f'{label}: positions must have shape (T, n), got {positions.shape}')
    n_samples = positions.shape[0]
    if positions.shape[1] < 1:
        raise ValueError(f'{label}: positions have no dimensions')
    if n_samples < MIN_SAMPLES:
        raise ValueError(f'{label}: has {n_samples} samples, at least {MIN_SAMPLES} are needed')
    if times.shape[0] != n_samples:
        raise ValueError(f'{label}: {n_samples} positions but {times.shape[0]} timestamps')
    _check_finite(positions, label, 'position')
    _check_finite(times, label, 'timestamp')
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f'{label}, sample {i}: timestamps must be strictly increasing '
                         f'(t[{i}] = {times[i]:.9g} <= t[{i - 1}] = {times[i - 1]:.9g})')
    if velocities is None:
        # Velocities are estimated later; make sure that cannot overflow (huge positions over
        # a tiny duration).
        with np.errstate(over='ignore', invalid='ignore'):
            speed = np.max(np.abs(np.diff(positions, axis=0)), axis=1) / steps
        fast = np.flatnonzero(~(speed <= MAX_MAGNITUDE))
        if fast.size:
            i = int(fast[0]) + 1
            raise ValueError(f'{label}, sample {i}: moves at {speed[i - 1]:.3g} units/s, more '
                             f'than {MAX_MAGNITUDE:g} (a wrong unit or garbage timestamps)')
    else:
        velocities = np.array(velocities, dtype=float)
        if velocities.ndim == 1:
            velocities = velocities[:, None]
        if velocities.shape != positions.shape:
            raise ValueError(f'{label}: velocities have shape {velocities.shape}, positions '
                             f'{positions.shape}')
        _check_finite(velocities, label, 'velocity')
    if orientations is not None:
        from cvf_ros.learning.rotations import check_quaternions
        orientations = np.array(orientations, dtype=float)
        if orientations.shape != (n_samples, 4):
            raise ValueError(f'{label}: orientations have shape {orientations.shape}, expected '
                             f'({n_samples}, 4)')
        orientations = check_quaternions(orientations, f'{label}, orientation of sample')
    return Demonstration(positions, times, velocities, name, orientations)


def _check_finite(values: np.ndarray, label: str, what: str) -> None:
    finite = np.isfinite(values)
    if not finite.all():
        flat = np.flatnonzero(~finite.reshape(values.shape[0], -1).all(axis=1))
        i = int(flat[0])
        raise ValueError(f'{label}, sample {i}: {what} is not finite ({values[i]})')
    huge = np.abs(values) > MAX_MAGNITUDE
    if huge.any():
        i = int(np.flatnonzero(huge.reshape(values.shape[0], -1).any(axis=1))[0])
        raise ValueError(f'{label}, sample {i}: {what} {values[i]} exceeds {MAX_MAGNITUDE:g} '
                         'in magnitude (a wrong unit or a garbage value)')


def stamp_span_problem(stamps_ns) -> Optional[str]:
    """
    Say why recorded poses with these (T,) integer stamps (ns) cannot time a motion, or None.

    One stamp for all, or all within ``MIN_RECORDED_SPAN``; the order is left to
    ``validate_demonstration``.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps_ns) == 0:
        return None
    span = int(stamps_ns.max() - stamps_ns.min())
    if span == 0:
        return 'poses all carry the same timestamp'
    if span < MIN_RECORDED_SPAN * 1e9:
        return (f'poses span only {span} ns in all, too short to time a demonstration (stamps '
                'that count samples, not time?)')
    return None


def recorded_timing_rejection(stamps_ns) -> Optional[str]:
    """
    Say why a recorded stream's poses at these (T,) stamps (ns) time no motion, or None.

    :func:`stamp_span_problem`, for a stream of at least ``MIN_SAMPLES`` poses (fewer are
    refused by ``validate_demonstration``, with their count), as its one-line reason.
    """
    if len(stamps_ns) < MIN_SAMPLES:
        return None
    problem = stamp_span_problem(stamps_ns)
    if problem is None:
        return None
    return f'{problem}: header.stamp must give the timing of the poses'


def repeats(times: np.ndarray, *arrays: Optional[np.ndarray]) -> np.ndarray:
    """
    Return (T,) bool: which samples repeat the one before exactly, its time and every array.

    A message recorded or published twice tells nothing new and is left out by the readers
    of recorded poses; another pose at the same time is no repeat (no timing says which one is
    right): a Path with one is refused (``validate_demonstration``), a stream keeps the first
    (``bags._in_stamp_order``, the live recording). ``arrays``: (T, ...) each, None skipped.
    """
    times = np.asarray(times)
    same = np.zeros(len(times), dtype=bool)
    if len(times) < 2:
        return same
    same[1:] = times[1:] == times[:-1]
    for values in arrays:
        if values is not None:
            values = np.asarray(values).reshape(len(times), -1)
            same[1:] &= np.all(values[1:] == values[:-1], axis=1)
    return same


def validate_demonstrations(demos: Sequence) -> list:
    """Validate a list of demonstrations of one common dimension; return Demonstration objects."""
    if isinstance(demos, (Demonstration, np.ndarray)):
        raise ValueError('expected a list of demonstrations, got a single '
                         f'{type(demos).__name__}')
    try:
        demos = list(demos)
    except TypeError:
        raise ValueError('expected a list of demonstrations, got '
                         f'{type(demos).__name__}') from None
    if not demos:
        raise ValueError('no demonstrations given: at least one is needed')
    checked = [validate_demonstration(d, i) for i, d in enumerate(demos)]
    n = checked[0].n_dims
    for i, demo in enumerate(checked):
        if demo.n_dims != n:
            raise ValueError(f'{_label(i, demo.name)}: has {demo.n_dims} dimensions, '
                             f'demonstration 0 has {n}')
    return checked


def estimate_velocities(positions: np.ndarray, times: np.ndarray,
                        half_window: Optional[int] = None) -> np.ndarray:
    """
    Velocities by a local quadratic least-squares fit around each sample.

    Parameters
    ----------
    positions
        (T, n) positions.
    times
        (T,) strictly increasing times, seconds.
    half_window
        samples on each side of the fit window; default scales with T
        (between 2 and 15), which smooths noise without flattening the motion.

    Returns
    -------
        (T, n) velocities, position unit per second. The fit uses the real timestamps, so
        irregular sampling (jitter, dropped messages) does not bias the estimate.

    """
    positions = np.asarray(positions, dtype=float)
    times = np.asarray(times, dtype=float)
    n_samples = positions.shape[0]
    if half_window is None:
        half_window = int(np.clip(n_samples // 100, 2, 15))
    width = min(2 * half_window + 1, n_samples)
    # Windows are shifted (not clipped) at the ends so each keeps `width` distinct samples.
    starts = np.clip(np.arange(n_samples) - width // 2, 0, n_samples - width)
    idx = starts[:, None] + np.arange(width)[None, :]
    scale = max(float(times[-1] - times[0]), 1e-12)
    dt = (times[idx] - times[:, None]) / scale                    # (T, w), dimensionless
    basis = np.stack([np.ones_like(dt), dt, dt * dt], axis=2)     # (T, w, 3)
    normal = np.einsum('twi,twj->tij', basis, basis)              # (T, 3, 3)
    rhs = np.einsum('twi,twn->tin', basis, positions[idx])        # (T, 3, n)
    coef = np.linalg.solve(normal + 1e-12 * np.eye(3), rhs)
    return coef[:, 1, :] / scale


def rests_on_the_way(demo: Demonstration, min_duration: float = LONG_REST
                     ) -> List[Tuple[float, float]]:
    """
    Return ``(start, end)`` (s from the first sample) of every long rest between start and end.

    A rest is a stretch in which every ``min_duration`` window of the positions, averaged over
    ``REST_SMOOTHING`` s against the sensor's noise, stays in a box of ``REST_RADIUS`` of the
    path's extent (the diagonal of its bounding box). It is on the way when the path moves
    on after it, and had moved before it, by more than ``REST_GOES_ON`` such radii: the rest
    a demonstration starts or ends with is not, however it drifts. Windows count samples at
    the mean sample period.
    """
    from scipy.ndimage import (maximum_filter1d, minimum_filter1d,   # here: every node
                               uniform_filter1d)                       # imports this module

    positions, count = demo.positions, demo.n_samples
    radius = REST_RADIUS * float(np.linalg.norm(np.ptp(positions, axis=0)))
    period = demo.duration / max(count - 1, 1)
    half = int(round(0.5 * min_duration / max(period, 1e-300)))
    size = 2 * half + 1                                             # samples per window
    if radius == 0.0 or size >= count:
        return []
    smooth = uniform_filter1d(positions, max(int(round(REST_SMOOTHING / period)), 1), axis=0,
                              mode='nearest')
    box = (maximum_filter1d(smooth, size, axis=0, mode='nearest')
           - minimum_filter1d(smooth, size, axis=0, mode='nearest'))
    still = np.linalg.norm(box, axis=1) <= radius
    still[:half] = still[count - half:] = False            # windows that leave the recording
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    times = demo.times - demo.times[0]
    rests, moves = [], REST_GOES_ON * radius
    for first, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        begin, end = first - half, stop - 1 + half           # the samples the windows cover
        if (np.linalg.norm(smooth[:begin + 1] - smooth[begin], axis=1).max() > moves
                and np.linalg.norm(smooth[end:] - smooth[end], axis=1).max() > moves):
            rests.append((float(times[begin]), float(times[end])))
    return rests


def rest_note(demo: Demonstration, name: str = '') -> Optional[str]:
    """
    Say that a demonstration stands still on its way for ``LONG_REST`` s or more; else None.

    A recording of several demonstrations in one go (the arm moved back between them) looks
    like that, and is learned as one motion: worth telling the user, who may split it.
    """
    rests = rests_on_the_way(demo)
    if not rests:
        return None
    at = ', '.join(f'{start:.1f}' for start, _ in rests[:5]) + (', ...' if len(rests) > 5 else '')
    return (f'{name or demo.name or "a demonstration"} stands still on its way '
            f'{len(rests)} time{"s" if len(rests) > 1 else ""} for {LONG_REST:g} s or more '
            f'(from {at} s): if it holds several demonstrations, with the arm moved back between '
            'them, it is learned as one motion; record them apart or cut it (a stop on the way '
            'is learned as a slowdown)')


# -- demonstrations that do not move, and ends that do not meet ---------------------------------

def reach(demo: Demonstration) -> float:
    """Return the largest distance (position unit) of its positions from its first one."""
    return float(np.max(np.linalg.norm(demo.positions - demo.positions[0], axis=1)))


def turn_reach(demo: Demonstration) -> float:
    """Return the largest angle (rad) of its orientations from its first one; 0 without them."""
    if demo.orientations is None:
        return 0.0
    from cvf_ros.learning.rotations import angle_between
    return float(np.max(angle_between(demo.orientations, demo.orientations[0])))


def _others_median(values: np.ndarray, k: int) -> float:
    others = np.delete(values, k)
    return float(np.median(others)) if others.size else 0.0


def still_reasons(demos: Sequence[Demonstration]) -> List[Optional[str]]:
    """
    Say, for each demonstration, why it is no motion to learn; None for each one that moves.

    One does not move when its ``reach`` is at most ``STILL_FRACTION`` of the median reach of
    the others and, when any of them turns, its ``turn_reach`` also at most that fraction of
    the others' median turn (a wrist turning on the spot is a motion). Alone, or when most of
    the others do not move either (their median is zero), only one that never moves at all is
    still: without a motion to compare with, a small one cannot be told from the sensor's
    noise.
    """
    demos = list(demos)
    reaches = np.array([reach(d) for d in demos])
    turns = np.array([turn_reach(d) for d in demos])
    posed = bool(turns.size) and float(turns.max()) > 0.0     # orientations that change
    reasons: List[Optional[str]] = []
    for k, demo in enumerate(demos):
        moved, others = reaches[k], _others_median(reaches, k)
        turned, others_turn = turns[k], _others_median(turns, k)
        if moved > STILL_FRACTION * others or (posed and turned > STILL_FRACTION * others_turn):
            reasons.append(None)
        elif moved == 0.0 and turned == 0.0:
            reasons.append(f'it never moves: its {demo.n_samples} '
                           f'{"poses" if posed else "positions"} are all the same')
        else:
            if posed:
                text = (f'it moves at most {moved:.3g} from its first position and turns at most '
                        f'{turned:.3g} rad, against medians of {others:.3g} and '
                        f'{others_turn:.3g} rad for the others, each at most '
                        f'{STILL_FRACTION:g} of theirs')
            else:
                text = (f'it moves at most {moved:.3g} from its first position, against a median '
                        f'of {others:.3g} for the others, at most {STILL_FRACTION:g} of it')
            reasons.append(f'{text}: the arm held still, not a motion')
    return reasons


def _names(demos: Sequence[Demonstration], names: Optional[Sequence[str]]) -> List[str]:
    if names is not None:
        return list(names)
    return [d.name or f'demonstration {k}' for k, d in enumerate(demos)]


def _listed(items: Sequence[str]) -> str:
    more = len(items) - MAX_NAMED
    return '; '.join(items[:MAX_NAMED]) + (f'; and {more} more' if more > 0 else '')


def without_still(demos: Sequence[Demonstration], names: Optional[Sequence[str]] = None
                  ) -> Tuple[List[Demonstration], List[str]]:
    """
    Leave out the demonstrations that do not move (:func:`still_reasons`).

    :param names: how each is called in the notes (default: its name).
    :returns: ``(the others, in order, one note per demonstration left out)``, each note
        ``'<name> is left out: <why>'``.
    :raises ValueError: none moves: nothing to learn (the message names each and why).
    """
    demos, names = list(demos), _names(demos, names)
    reasons = still_reasons(demos)
    kept = [d for d, reason in zip(demos, reasons) if reason is None]
    still = [(name, reason) for name, reason in zip(names, reasons) if reason is not None]
    if demos and not kept:
        raise ValueError('no demonstration moves, there is nothing to learn: '
                         + _listed([f'{name}: {reason}' for name, reason in still]))
    return kept, [f'{name} is left out: {reason}' for name, reason in still]


def end_spread_note(demos: Sequence[Demonstration], names: Optional[Sequence[str]] = None,
                    states: Optional[Sequence[Demonstration]] = None) -> Optional[str]:
    """
    Say that the demonstrations end at clearly different poses; None when their ends meet.

    They do when an end point is farther from their mean than ``END_SPREAD_FRACTION`` of the
    motion's size, the median ``reach``, or, where every demonstration carries orientations,
    an end orientation is turned more than ``END_TURN_SPREAD`` from their mean. The field
    learns one goal, that mean, which such demonstrations do not show: worth telling the user.

    :param states: the same demonstrations as the states the field is learned on (a pose
        with its orientation, ``PoseSpace.encode``), whose reach is then the motion's size: a
        wrist turning on the spot is a motion, its positions' spread the sensor's noise.
    """
    demos = list(demos)
    if len(demos) < 2:
        return None
    names = _names(demos, names)
    notes = [_end_position_note(demos, names, states), _end_turn_note(demos, names)]
    return '; '.join(note for note in notes if note is not None) or None


def _end_position_note(demos: List[Demonstration], names: List[str],
                       states: Optional[Sequence[Demonstration]]) -> Optional[str]:
    ends = np.array([d.positions[-1] for d in demos])
    goal = ends.mean(axis=0)
    off = np.linalg.norm(ends - goal, axis=1)
    far = int(np.argmax(off))
    size = float(np.median([reach(d) for d in (demos if states is None else states)]))
    if size == 0.0 or not off[far] > END_SPREAD_FRACTION * size:    # none moves: no scale
        return None
    at = ', '.join(f'{v:.3g}' for v in goal)
    return (f'the {len(demos)} demonstrations end up to {off[far]:.3g} from their mean end '
            f"point, {off[far] / size:.2g} of the motion's size {size:.3g} (the median largest "
            f'distance from a start; {names[far]} ends farthest): the field is '
            f"learned to go to that mean, [{at}], not to each one's end; if they are motions to "
            'different goals, train one model per goal')


def _end_turn_note(demos: List[Demonstration], names: List[str]) -> Optional[str]:
    if any(d.orientations is None for d in demos):
        return None
    ends = np.array([d.orientations[-1] for d in demos])
    off = rotations.angle_between(ends, rotations.mean_orientation(ends))
    far = int(np.argmax(off))
    if not off[far] > END_TURN_SPREAD:
        return None
    return (f'the {len(demos)} demonstrations end turned up to '
            f'{math.degrees(off[far]):.1f} deg from their mean end orientation ({names[far]} '
            f'ends farthest, more than {math.degrees(END_TURN_SPREAD):.0f} deg): the field '
            "turns to that mean, not to each one's end orientation; if the orientation at the "
            'goal matters, show it alike each time, or train one model per goal orientation')
