"""
A 3-D pick-to-place benchmark: demonstrations as a user records them, one held out.

The motions are generated (fixed seed), so the benchmark needs no data files:

- ``lift``: from rest at a pick point, up by 0.25 m, over ~0.45 m and down onto the place point,
  along a minimum-jerk timing (starts and ends at rest), about 0.74 m of path;
- ``swerve``: a flatter path that swings sideways around an obstacle (a different curve);
- ``pause``: ``lift`` where every demonstration rests for 0.5-1 s at its start before moving;
- ``stop``: ``lift`` where every demonstration stops for 0.5-1.5 s half-way, at the top of the
  lift (the hand held still, the sensor's noise recorded).

Each variant has four training demonstrations from starts within +-1.5 cm of the pick point and
a fifth, held out, from a start 3.8 cm away; durations 2.6-3.9 s; 100 Hz with 1 ms stamp jitter
and 0.5 mm position noise (metres, seconds throughout).

Scored from the held-out start, as the policy would move the robot: the mean distance of the
rollout to the nearest point of the held-out demonstration, the lowest height near the place
against the lowest demonstrated height there (a rollout that dips below it would hit the table),
whether it reaches the goal, and how long it takes against the demonstrated durations.
"""

from dataclasses import dataclass
from typing import Callable, Dict, List

from cvf_ros.learning.demonstrations import Demonstration
import numpy as np
from scipy.spatial import cKDTree

VARIANTS = ('lift', 'swerve', 'pause', 'stop')
PICK = np.array([0.40, -0.28, 0.12])
PLACE = np.array([0.55, 0.20, 0.12])
RATE_HZ = 100.0
NOISE = 0.0005              # m, per axis
JITTER = 0.001              # s, stamp jitter
START_SPREAD = 0.015        # m, training starts within +-this of the pick point (per axis)
HELD_OUT_OFFSET = 0.038     # m, the held-out start's distance from the pick point
GOAL_RADIUS = 0.005         # m: reached, and the end of a motion's duration
PLACE_RADIUS = 0.05         # m, horizontal: 'near the place' for the height check
TABLE_MARGIN = 0.002        # m a rollout may go below the lowest demonstrated height there
DEVIATION_TARGET = 0.010    # m, the mean nearest-point deviation asked for
DURATIONS = (2.6, 3.9)      # s
MOVE_RUN = 10               # samples in a row away from the start: the motion has started


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Phase s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5: from rest to rest, tau in [0, 1]."""
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def _path(variant: str, start: np.ndarray, goal: np.ndarray, s: np.ndarray,
          bulge: float) -> np.ndarray:
    """(T, 3) positions at path phases ``s`` (T,) from ``start`` to ``goal``."""
    line = start + s[:, None] * (goal - start)
    if variant in ('lift', 'pause', 'stop'):
        # Up first, then across, then down: the lift leads the horizontal motion.
        lift = 0.25 * (1.0 + bulge) * np.sin(np.pi * s)
        horizontal = minimum_jerk(s)[:, None] * (goal - start)
        out = start + horizontal
        out[:, 2] = line[:, 2] + lift
        return out
    across = goal - start
    side = np.array([-across[1], across[0], 0.0])
    side /= np.linalg.norm(side)
    swing = 0.12 * (1.0 + bulge) * np.sin(np.pi * s) * (1.0 - 0.6 * s)
    out = line + swing[:, None] * side
    out[:, 2] += 0.06 * np.sin(np.pi * s)
    return out


def make_demonstration(variant: str, start: np.ndarray, duration: float, rng,
                       name: str = '') -> Demonstration:
    """One recorded demonstration: stamps with jitter, positions with noise."""
    return _record(variant, start, duration, rng, name)[0]


def recorded_stamps(seconds: float, rng, rate_hz: float = RATE_HZ) -> np.ndarray:
    """Return the (T,) stamps (s) of a recording ``seconds`` long at ``rate_hz``, with jitter."""
    count = int(round(seconds * rate_hz)) + 1
    times = np.arange(count) / rate_hz + rng.uniform(-JITTER, JITTER, count)
    times[0] = 0.0
    return np.maximum.accumulate(times + np.arange(count) * 1e-6)


def _record(variant: str, start: np.ndarray, duration: float, rng, name: str = '') -> tuple:
    """Return ``(demonstration, tau (T,))``: its time phase, 0 at rest at the start, 1 at rest."""
    if variant not in VARIANTS:
        raise ValueError(f'variant must be one of {VARIANTS}, got {variant!r}')
    pause = rng.uniform(0.5, 1.0) if variant == 'pause' else 0.0
    stop = rng.uniform(0.5, 1.5) if variant == 'stop' else 0.0
    times = recorded_stamps(duration + pause + stop, rng)
    moving = times - pause
    if stop:        # the phase held half-way for ``stop`` s
        half = 0.5 * duration
        moving = np.where(moving < half, moving, np.maximum(moving - stop, half))
    tau = np.clip(moving / duration, 0.0, 1.0)
    positions = _path(variant, start, PLACE, minimum_jerk(tau), rng.uniform(-0.05, 0.05))
    positions = positions + rng.normal(0.0, NOISE, positions.shape)
    return Demonstration(positions, times, name=name), tau


def make_variant(variant: str, seed: int = 0) -> tuple:
    """Return ``(train (4 Demonstrations), held_out Demonstration)`` of one variant."""
    train, held_out, _ = make_variant_phases(variant, seed)
    return train, held_out


def make_variant_phases(variant: str, seed: int = 0) -> tuple:
    """
    Return :func:`make_variant`'s demonstrations with their time phases.

    :returns: ``(train, held_out, phases)``; ``phases`` is a list of five (T,) arrays in [0, 1]
        (the four training demonstrations', then the held-out one's): the minimum-jerk timing's
        tau at each sample, for motions that keep time with the position (e.g. a wrist turn).
    """
    rng = np.random.default_rng([seed, VARIANTS.index(variant)])
    train, phases = [], []
    for k in range(4):
        start = PICK + rng.uniform(-START_SPREAD, START_SPREAD, 3)
        demo, tau = _record(variant, start, rng.uniform(*DURATIONS), rng, name=f'{variant}[{k}]')
        train.append(demo)
        phases.append(tau)
    direction = np.array([1.0, 1.0, 0.3])
    start = PICK + HELD_OUT_OFFSET * direction / np.linalg.norm(direction)
    held_out, tau = _record(variant, start, float(np.mean(DURATIONS)), rng,
                            name=f'{variant}[held out]')
    return train, held_out, phases + [tau]


def _arrival(positions: np.ndarray, times: np.ndarray, goal: np.ndarray,
             radius: float = GOAL_RADIUS) -> float:
    """Return the time after which the motion stays within ``radius`` of ``goal``; nan if never."""
    outside = np.linalg.norm(positions - goal, axis=1) > radius
    if outside[-1]:
        return float('nan')
    last_out = np.flatnonzero(outside)
    return float(times[last_out[-1] + 1] - times[0]) if last_out.size else 0.0


def _motion_start(demo: Demonstration, noise: float = NOISE) -> float:
    """
    Return the time the demonstration leaves its start, s from its first stamp.

    Left: further than 5 noise levels from its start (the median of its first 5 samples, not
    the first sample alone) for MOVE_RUN samples in a row. A single noisy sample, which in a
    rest of a second or more crosses that bound from time to time, does not count as leaving.
    """
    start = np.median(demo.positions[:5], axis=0)
    moved = np.linalg.norm(demo.positions - start, axis=1) > 5 * noise
    run = np.convolve(moved, np.ones(MOVE_RUN), mode='valid') >= MOVE_RUN
    first = int(np.argmax(run)) if run.any() else int(np.argmax(moved))
    return float(demo.times[first] - demo.times[0])


def score(positions: np.ndarray, times: np.ndarray, train: List[Demonstration],
          held_out: Demonstration, goal: np.ndarray, scale: float = 1.0) -> Dict[str, float]:
    """
    Score one rollout (K, 3) at ``times`` (K,) s from the held-out start.

    Returns mean and max nearest-point deviation from the held-out demonstration (m), the
    lowest height within PLACE_RADIUS of the place minus the lowest demonstrated height there
    (m, negative = below), whether and when it reached the goal (s), and the demonstrated
    duration range (s, from leaving the start to staying within GOAL_RADIUS of the goal).
    ``scale``: the motion's size against this benchmark's; the radii and the noise level
    (which tells when a motion starts) are taken times it, and so are :func:`passes`' bounds.
    """
    goal = np.asarray(goal, dtype=float)
    arrival = _arrival(positions, times, goal, scale * GOAL_RADIUS)
    upto = positions if np.isnan(arrival) else positions[times - times[0] <= arrival]
    distance, _ = cKDTree(held_out.positions).query(upto)
    near = np.linalg.norm(upto[:, :2] - goal[:2], axis=1) < scale * PLACE_RADIUS
    demo_points = np.vstack([d.positions for d in train + [held_out]])
    demo_near = np.linalg.norm(demo_points[:, :2] - goal[:2], axis=1) < scale * PLACE_RADIUS
    lowest = float(demo_points[demo_near, 2].min())
    durations = [_arrival(d.positions, d.times, goal, scale * GOAL_RADIUS)
                 - _motion_start(d, scale * NOISE) for d in train + [held_out]]
    return {'mean_deviation': float(distance.mean()), 'max_deviation': float(distance.max()),
            'below_place': float(upto[near, 2].min() - lowest) if np.any(near) else 0.0,
            'reached': bool(np.isfinite(arrival)), 'duration': arrival,
            'demo_duration_min': float(np.nanmin(durations)),
            'demo_duration_max': float(np.nanmax(durations)), 'scale': float(scale)}


def passes(result: Dict[str, float]) -> Dict[str, bool]:
    """
    Return whether each target is met: deviation, table, reached, duration.

    Mean deviation <= 10 mm, never more than 2 mm below, the goal reached, the duration within
    0.8-1.2x the demonstrated range; the lengths times the result's ``scale`` (:func:`score`).
    """
    scale = result.get('scale', 1.0)
    low, high = 0.8 * result['demo_duration_min'], 1.2 * result['demo_duration_max']
    return {'deviation': bool(result['mean_deviation'] <= scale * DEVIATION_TARGET),
            'table': bool(result['below_place'] >= -scale * TABLE_MARGIN),
            'reached': bool(result['reached']),
            'duration': bool(result['reached'] and low <= result['duration'] <= high)}


@dataclass(frozen=True)
class Method:
    """A way to turn training demonstrations into a system with ``simulate``."""

    name: str
    make: Callable


def run_variant(variant: str, methods: List[Method], seed: int = 0,
                horizon: float = 15.0) -> Dict[str, dict]:
    """Train every method on one variant and score it from the held-out start."""
    train, held_out = make_variant(variant, seed)
    return score_methods(methods, train, held_out, horizon)


def score_methods(methods: List[Method], train: List[Demonstration], held_out: Demonstration,
                  horizon: float, scale: float = 1.0) -> Dict[str, dict]:
    """
    Return {method name: :func:`score` with its ``passes``} of each method's rollout.

    Each method is trained on ``train`` (the goal: the mean of their ends) and rolled out for
    ``horizon`` s from the held-out start; ``scale`` as in :func:`score`.
    """
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    t_eval = np.arange(0.0, horizon, 1.0 / RATE_HZ)
    results = {}
    for method in methods:
        rollout = method.make(train, goal).simulate(held_out.positions[0], horizon,
                                                    t_eval=t_eval)
        result = score(rollout.positions, rollout.times, train, held_out, goal, scale)
        result['passes'] = passes(result)
        results[method.name] = result
    return results


def default_methods(**settings) -> List[Method]:
    """
    Return the default CVF (alone, closed loop, served), plain regression and the DMP.

    ``CVF served`` is the field as the policy node serves it with its default limits
    (:class:`~cvf_ros.evaluation.metrics.ServedSystem`).
    """
    from cvf_ros.evaluation.baselines import DMPSystem, fit_dmp
    from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem, ServedSystem
    from cvf_ros.learning.field import ContractingVectorField

    fitted = {}

    def cvf(train, goal):
        if 'cvf' not in fitted:
            fitted['cvf'] = ContractingVectorField(**settings).fit(train, goal=goal)
        return fitted['cvf']

    def regression(train, goal):
        field = cvf(train, goal)
        return FieldSystem(ContractingVectorField(
            **dict(settings, kernel=field.kernel_, bandwidth=field.bandwidth_,
                   regularization=field.regularization_, n_contraction_points=0)
        ).fit(train, goal=goal))

    return [Method('CVF', lambda train, goal: FieldSystem(cvf(train, goal))),
            Method('CVF closed loop',
                   lambda train, goal: GlobalFieldSystem(cvf(train, goal).global_field())),
            Method('CVF served', lambda train, goal: ServedSystem(cvf(train, goal), train)),
            Method('Regression', regression),
            Method('DMP', lambda train, goal: DMPSystem(fit_dmp(train, goal).dmp))]


def run_benchmark(variants=VARIANTS, seed: int = 0, progress=print, **settings) -> dict:
    """Every variant with :func:`default_methods`: {variant: {method: result}}."""
    results = {}
    for variant in variants:
        progress(f'[{variant}] fitting and rolling out')
        results[variant] = run_variant(variant, default_methods(**settings), seed)
    return results


def format_table(results: dict, label: str = 'variant') -> str:
    """Return a markdown table of :func:`run_benchmark`'s results (mm, s), rows by ``label``."""
    lines = [f'| {label} | method | mean deviation | max deviation | below place | reached '
             '| duration (demonstrated) | targets met |',
             '|---|---|---|---|---|---|---|---|']
    for variant, methods in results.items():
        for name, r in methods.items():
            met = [key for key, ok in r['passes'].items() if ok]
            lines.append(
                f'| {variant} | {name} | {1e3 * r["mean_deviation"]:.1f} mm '
                f'| {1e3 * r["max_deviation"]:.1f} mm | {1e3 * r["below_place"]:.1f} mm '
                f'| {"yes" if r["reached"] else "no"} | {r["duration"]:.2f} s '
                f'({r["demo_duration_min"]:.2f}-{r["demo_duration_max"]:.2f}) '
                f'| {len(met)}/4 {",".join(met)} |')
    return '\n'.join(lines)
