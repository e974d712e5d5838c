"""
Generated 3-D motions other than the pick-to-place, each from a held-out start.

The pick-to-place (:mod:`cvf_ros.evaluation.pick_place`) is one motion in four variants; a
learning change judged on it alone can be tuned to it. These are other curves and other
recording conditions, generated here with their own fixed seeds and scored the same way
(:func:`pick_place.score` and :func:`pick_place.passes`, the same methods side by side):

- fourteen curve families from a start to a goal 0.6 m away (metres, seconds), each drawn with
  three seeds (``arc-0`` ...): ``arc`` (a half circle sideways, with a rise), ``scurve`` (an S
  in a tilted plane), ``approach`` (over, then straight down onto the goal), ``wave`` (three
  sideways half-waves, with a rise), ``helix`` (a turn and a quarter around the line),
  ``corner`` (sideways, then to the goal, the two legs blended), ``bob`` (up and down twice
  on the way), ``overshoot`` (past the goal and back into it, beside the line), ``loop`` (a
  loop over the top half-way, running backwards at its top), ``zigzag`` (three legs),
  ``spiral`` (turns growing, then shrinking onto the goal), ``dip`` (below the line on the
  way), ``sidestep`` (out sideways, along, back in) and ``backswing`` (away from the goal
  first); which were added when, and not tuned on, is in docs/motions.md;
- the arc of seed 0 recorded otherwise, from the same random draws: 6 cm and 1.5 m long
  (scaled), slow (8-10 s) and fast (0.8-1.2 s), from 1, 2 or 8 demonstrations, and with a 1 s
  rest at the start of every demonstration; and demonstrations of unequal durations (1.5-4.5
  s, ``arc-unequal``, seed 3);
- the arc, helix and corner of seed 0 streamed otherwise: a 1 s rest at the goal after every
  demonstration (``-end-rest``: a live recording stopped late), at 30 Hz (``-30hz``), and
  with a fifth of the messages lost at random (``-dropped``).

Every motion is four training demonstrations (unless said) from rest to rest in minimum-jerk
timing, 2-3 s, from starts within 2.5 % of the motion's size of one point (per axis), 100 Hz
with 1 ms stamp jitter and noise of 0.08 % of the size (0.5 mm at 0.6 m); the held-out
demonstration starts 6.3 % of the size away (3.8 cm at 0.6 m) in a random direction and
joins the same curve, its offset fading along the path. The pick-to-place's lengths (goal and
place radii, noise level, targets) are taken times the size over 0.6 m.
"""

from typing import Dict, List

from cvf_ros.evaluation.pick_place import (default_methods, format_table, minimum_jerk,
                                           RATE_HZ, recorded_stamps, score_methods)
from cvf_ros.learning.demonstrations import Demonstration
import numpy as np
from scipy.spatial import cKDTree

# Appended families keep the earlier ones' index, so their random draws stay the same.
FAMILIES = ('arc', 'scurve', 'approach', 'wave', 'helix', 'corner', 'bob', 'overshoot',
            'loop', 'zigzag', 'spiral', 'dip', 'sidestep', 'backswing')
START = np.array([0.30, -0.20, 0.15])               # m
DIRECTION = np.array([0.4, 0.8, -0.1]) / np.linalg.norm([0.4, 0.8, -0.1])
SIZE = 0.6                                          # m, start to goal
START_SPREAD_FRACTION = 0.025                       # of the size, per axis
HELD_OUT_OFFSET_FRACTION = 0.063                    # of the size
WIDE_SPREAD_FRACTION = 0.1                          # of the size: the '-wide' cases' starts
NOISE_FRACTION = 0.0005 / SIZE                      # of the size, per axis
DURATIONS = (2.0, 3.0)                              # s
# name: (family, generator seed, settings of make_motion)
CASES = dict(
    [(f'{family}-{seed}', (family, seed, {})) for family in FAMILIES for seed in (0, 1, 2)]
    + [('arc-6cm', ('arc', 0, {'size': 0.06})),
       ('arc-1.5m', ('arc', 0, {'size': 1.5})),
       ('arc-slow', ('arc', 0, {'durations': (8.0, 10.0)})),
       ('arc-fast', ('arc', 0, {'durations': (0.8, 1.2)})),
       ('arc-1-demo', ('arc', 0, {'n_train': 1})),
       ('arc-2-demos', ('arc', 0, {'n_train': 2})),
       ('arc-8-demos', ('arc', 0, {'n_train': 8})),
       ('arc-rest', ('arc', 0, {'rest': 1.0})),
       ('arc-unequal', ('arc', 3, {'durations': (1.5, 4.5)}))]
    # Starts shown from further apart, the held-out one among them rather than beyond them.
    + [(f'{family}-wide', (family, 0, {'start_spread': WIDE_SPREAD_FRACTION,
                                       'held_out_offset': WIDE_SPREAD_FRACTION}))
       for family in ('arc', 'helix', 'corner')]
    # Recording conditions of a real stream, on three families each.
    + [(f'{family}-{condition}', (family, 0, settings))
       for condition, settings in (('end-rest', {'end_rest': 1.0}), ('30hz', {'rate_hz': 30.0}),
                                   ('dropped', {'dropped': 0.2}))
       for family in ('arc', 'helix', 'corner')])


def curve(family: str, start: np.ndarray, goal: np.ndarray, s: np.ndarray,
          bulge: float) -> np.ndarray:
    """Return the (T, 3) positions at path phases ``s`` (T,) in [0, 1], ``start`` to ``goal``."""
    if family not in FAMILIES:
        raise ValueError(f'family must be one of {FAMILIES}, got {family!r}')
    across = goal - start
    length = float(np.linalg.norm(across))
    along = across / length
    side = np.cross([0.0, 0.0, 1.0], along)
    side /= np.linalg.norm(side)
    normal = np.cross(along, side)
    line = start + s[:, None] * across
    hump = np.sin(np.pi * s)[:, None]
    if family == 'arc':
        return line + 0.5 * length * (1.0 + bulge) * hump * side + 0.1 * length * hump * normal
    if family == 'scurve':
        tilted = (side + 0.5 * normal) / np.linalg.norm(side + 0.5 * normal)
        return line + 0.3 * length * (1.0 + bulge) * np.sin(2.0 * np.pi * s)[:, None] * tilted
    if family == 'wave':
        return (line + 0.15 * length * (1.0 + bulge) * np.sin(3.0 * np.pi * s)[:, None] * side
                + 0.2 * length * hump * normal)
    if family == 'helix':
        turn = 2.5 * np.pi * s
        radius = 0.2 * length * (1.0 + bulge) * hump
        return line + radius * (np.sin(turn)[:, None] * side
                                + 0.5 * (1.0 - np.cos(turn))[:, None] * normal)
    if family == 'corner':
        corner = start + 0.6 * length * (1.0 + bulge) * side
        first = minimum_jerk(np.clip(s / 0.6, 0.0, 1.0))[:, None]
        second = minimum_jerk(np.clip((s - 0.4) / 0.6, 0.0, 1.0))[:, None]
        return start + first * (corner - start) + second * (goal - corner)
    if family == 'bob':
        bobs = np.sin(2.0 * np.pi * s)[:, None] ** 2
        return line + 0.15 * length * (1.0 + bulge) * bobs * normal
    if family == 'overshoot':
        # Progress s + 0.6 sin(pi s) along the line passes 1 at s = 0.42, peaks at 1.19 and
        # comes back to 1: the goal is passed beside the line and approached from beyond.
        ahead = 0.6 * (1.0 + bulge) * np.sin(np.pi * s)[:, None] * across
        return line + ahead + 0.15 * length * hump * side
    if family == 'loop':
        # A loop over the top half-way: the forward swing exceeds the line's progress at the
        # top, so the path runs backwards there; the drift sideways keeps it from crossing.
        turn = 2.0 * np.pi * minimum_jerk(np.clip((s - 0.3) / 0.4, 0.0, 1.0))[:, None]
        radius = 0.15 * length * (1.0 + bulge)
        return line + radius * (np.sin(turn) * along + (1.0 - np.cos(turn)) * normal
                                + 0.5 * np.sin(0.5 * turn) * side)
    if family == 'zigzag':
        # Three legs over phases 0-0.4, 0.3-0.7 and 0.6-1: the corners blended where they
        # overlap.
        corners = [start, start + across / 3.0 + 0.25 * length * (1.0 + bulge) * side,
                   start + 2.0 * across / 3.0 - 0.25 * length * (1.0 + bulge) * side, goal]
        out = np.repeat(start[None, :], len(s), axis=0)
        for k in range(3):
            leg = minimum_jerk(np.clip((s - 0.3 * k) / 0.4, 0.0, 1.0))
            out = out + leg[:, None] * (corners[k + 1] - corners[k])
        return out
    if family == 'spiral':
        # Turns whose radius grows, then shrinks onto the goal, over a rise.
        turn = 3.0 * np.pi * s[:, None]
        radius = (0.25 * length * (1.0 + bulge) * (1.0 - s)
                  * np.sin(np.pi * np.minimum(s, 0.5)))[:, None]
        return (line + radius * (np.sin(turn) * side + (1.0 - np.cos(turn)) * normal)
                + 0.2 * length * hump * np.array([0.0, 0.0, 1.0]))
    if family == 'dip':
        # Below the line and sideways in an S: the lowest point is on the way, not at the goal.
        return (line - 0.2 * length * (1.0 + bulge) * hump * normal
                + 0.1 * length * np.sin(2.0 * np.pi * s)[:, None] * side)
    if family == 'sidestep':
        # Out sideways, along, and back in: three legs at right angles, blended.
        out = minimum_jerk(np.clip(s / 0.3, 0.0, 1.0))
        ahead = minimum_jerk(np.clip((s - 0.2) / 0.6, 0.0, 1.0))
        back = minimum_jerk(np.clip((s - 0.7) / 0.3, 0.0, 1.0))
        return (start + 0.3 * length * (1.0 + bulge) * (out - back)[:, None] * side
                + ahead[:, None] * across)
    if family == 'backswing':
        # Progress s - 0.6 sin(pi s) along the line first falls to -0.19 (at s = 0.32): the
        # motion leaves the goal before it heads for it, beside its own way back.
        progress = s - 0.6 * (1.0 + bulge) * np.sin(np.pi * s)
        return start + progress[:, None] * across + 0.15 * length * hump * side
    # approach: across and up for the first 70 % of the phase, then straight down.
    height = 0.3 * length * (1.0 + bulge)
    out = start + minimum_jerk(np.clip(s / 0.7, 0.0, 1.0))[:, None] * across
    rise = np.where(s < 0.7, np.sin(0.5 * np.pi * np.minimum(s / 0.7, 1.0)),
                    1.0 - minimum_jerk(np.clip((s - 0.7) / 0.3, 0.0, 1.0)))
    out[:, 2] = start[2] + s * across[2] + height * rise
    return out


def record(family: str, start: np.ndarray, goal: np.ndarray, duration: float, rng,
           noise: float, rest: float = 0.0, name: str = '', end_rest: float = 0.0,
           rate_hz: float = RATE_HZ, dropped: float = 0.0) -> tuple:
    """
    Return one recorded demonstration: ``rest`` s still at the start, ``duration`` s moving.

    ``end_rest`` s still at the goal after it (a recording stopped late), ``rate_hz`` the
    stream's rate, ``dropped`` the fraction of its messages lost (the first and last kept).

    :returns: ``(demonstration, tau (T,))``, tau its time phase in [0, 1] (0 until it moves).
    """
    times = recorded_stamps(duration + rest + end_rest, rng, rate_hz)
    tau = np.clip((times - rest) / duration, 0.0, 1.0)
    positions = curve(family, start, goal, minimum_jerk(tau), rng.uniform(-0.05, 0.05))
    noisy = positions + rng.normal(0.0, noise, positions.shape)
    if dropped > 0.0:
        kept = rng.random(len(times)) >= dropped
        kept[0] = kept[-1] = True
        times, tau, noisy = times[kept], tau[kept], noisy[kept]
    return Demonstration(noisy, times, name=name), tau


def make_motion(family: str, seed: int = 0, **settings) -> tuple:
    """Return ``(train (n_train Demonstrations), held_out Demonstration)`` of one motion."""
    train, held_out, _ = make_motion_phases(family, seed, **settings)
    return train, held_out


def make_motion_phases(family: str, seed: int = 0, size: float = SIZE, durations=DURATIONS,
                       n_train: int = 4, rest: float = 0.0,
                       start_spread: float = START_SPREAD_FRACTION,
                       held_out_offset: float = HELD_OUT_OFFSET_FRACTION, **recording) -> tuple:
    """
    Return :func:`make_motion`'s demonstrations with their time phases.

    ``start_spread``: the training starts lie within this fraction of ``size`` of START per
    axis; ``held_out_offset``: the held-out start is this fraction of ``size`` from START.

    ``recording``: :func:`record`'s ``end_rest``, ``rate_hz`` and ``dropped``, the same for
    every demonstration.

    :returns: ``(train, held_out, phases)``; ``phases``: the (T,) time phase of each training
        demonstration, then the held-out one's, for motions that keep time with the position
        (a wrist turn: :mod:`cvf_ros.evaluation.motion_families_pose`).
    """
    if family not in FAMILIES:
        raise ValueError(f'family must be one of {FAMILIES}, got {family!r}')
    if n_train < 1:
        raise ValueError(f'n_train must be >= 1, got {n_train}')
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    goal = START + size * DIRECTION
    noise, spread = NOISE_FRACTION * size, start_spread * size
    recorded = [record(family, START + rng.uniform(-1.0, 1.0, 3) * spread, goal,
                       rng.uniform(*durations), rng, noise, rest, f'{family}[{k}]', **recording)
                for k in range(n_train)]
    offset = rng.normal(size=3)
    start = START + held_out_offset * size * offset / np.linalg.norm(offset)
    recorded.append(record(family, start, goal, float(np.mean(durations)), rng, noise, rest,
                           f'{family}[held out]', **recording))
    demos, phases = zip(*recorded)
    return list(demos[:-1]), demos[-1], list(phases)


def case_names(cases, known, what: str = 'motions') -> list:
    """Return the names ``cases`` asks for (None: all of ``known``), refusing unknown ones."""
    names = list(known) if cases is None else list(cases)
    unknown = [name for name in names if name not in known]
    if unknown:
        raise ValueError(f'unknown {what} {", ".join(unknown)}; known: {", ".join(known)}')
    return names


def run_motions(cases=None, progress=print, horizon: float = 30.0, **settings) -> dict:
    """Run every case (default all of CASES) with the pick-to-place's methods: {case: {m: r}}."""
    names = case_names(cases, CASES)
    results = {}
    for name in names:
        family, seed, kwargs = CASES[name]
        progress(f'[{name}] fitting and rolling out')
        train, held_out = make_motion(family, seed, **kwargs)
        results[name] = score_methods(default_methods(**settings), train, held_out, horizon,
                                      kwargs.get('size', SIZE) / SIZE)
        # How far the held-out motion itself runs from the training ones: a rollout that joins
        # them at once is that far from it.
        trained = cKDTree(np.vstack([d.positions for d in train]))
        held_out_to_train = float(np.mean(trained.query(held_out.positions)[0]))
        for result in results[name].values():
            result['held_out_to_train'] = held_out_to_train
    return results


def summary(results: Dict[str, Dict[str, dict]]) -> List[dict]:
    """Return per method the motions with all four targets met, and the deviations' spread."""
    methods = list(next(iter(results.values()))) if results else []
    rows = []
    for method in methods:
        deviations = [r[method]['mean_deviation'] for r in results.values()]
        rows.append({'method': method, 'motions': len(deviations),
                     'all_targets': sum(all(r[method]['passes'].values())
                                        for r in results.values()),
                     'reached': sum(r[method]['reached'] for r in results.values()),
                     'median_deviation': float(np.median(deviations)),
                     'max_deviation': float(np.max(deviations))})
    return rows


def format_results(results: Dict[str, Dict[str, dict]]) -> str:
    """
    Return the markdown tables of :func:`run_motions`' results.

    A per-method summary, then per motion the held-out demonstration's distance from the
    training ones beside each method's deviation, then the pick-to-place's table.
    """
    lines = ['| method | all four targets met | goal reached | median mean deviation '
             '| largest mean deviation |', '|---|---|---|---|---|']
    for row in summary(results):
        lines.append(f'| {row["method"]} | {row["all_targets"]}/{row["motions"]} '
                     f'| {row["reached"]}/{row["motions"]} '
                     f'| {1e3 * row["median_deviation"]:.1f} mm '
                     f'| {1e3 * row["max_deviation"]:.1f} mm |')
    methods = list(next(iter(results.values()))) if results else []
    lines += ['', '| motion | held-out demonstration to the training ones | '
              + ' | '.join(methods) + ' |', '|---|---|' + '---|' * len(methods)]
    for name, by_method in results.items():
        cells = [f'{1e3 * r["mean_deviation"]:.1f} mm, {sum(r["passes"].values())}/4'
                 for r in by_method.values()]
        lines.append(f'| {name} | {1e3 * next(iter(by_method.values()))["held_out_to_train"]:.1f}'
                     f' mm | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n\n' + format_table(results, label='motion')
