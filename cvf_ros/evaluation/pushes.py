"""
Pushes during a motion, and the return onto the demonstrated motion.

The other benchmarks start a rollout off the demonstrations and let it run. Here each method
is rolled out from the training demonstrations' mean start and, at ``PUSH_PHASE`` of their mean
duration (divided by the served model's time scale: as far along its slower motion), its state
is moved by ``PUSH_FRACTION`` of the motion's size (3.8 cm at 0.6 m, the held-out start's
offset elsewhere) in four directions across the motion: either way along two unit vectors
normal to the unpushed velocity, one horizontal and one in the vertical plane through the
velocity. The rollout goes on from there (the DMP's phase runs on, as a DMP
executor's does, and so does the served policy's clock). The rest of the motion is the training
demonstrations' phase-aligned average from its sample nearest the unpushed state on; each
pushed rollout is scored against it:

- ``reached``: the goal (``pick_place.GOAL_RADIUS``) within the horizon;
- ``rejoin``: s after the push until the rollout is within ``REJOIN_RADIUS`` of the rest;
- ``coverage``: the fraction of the rest's samples within ``REJOIN_RADIUS`` of the rollout after
  the push, 1 when the motion is finished as shown, less when it cuts to the goal or wanders;
- ``deviation``: the mean distance from the rest of the rollout's samples after it rejoined.

Lengths are taken times the motion's size over 0.6 m. Motions: the fourteen curve families of
:mod:`motion_families` at generator seed 0 and the pick-to-place's ``lift``. Methods: the
default field alone, the same model as the policy node serves it with its default limits
(:class:`~cvf_ros.evaluation.metrics.ServedSystem`: its controller on a kinematic end effector,
the speed and acceleration limits included), plain regression and the DMP.
"""

from typing import Dict, List

from cvf_ros.evaluation import motion_families, pick_place
from cvf_ros.learning.averaging import average_demonstration
import numpy as np
from scipy.spatial import cKDTree

PUSH_PHASE = 0.4            # of the mean demonstrated duration
PUSH_FRACTION = 0.063       # of the motion's size: 3.8 cm at 0.6 m
REJOIN_RADIUS = 0.010       # m at 0.6 m
HORIZON = 15.0              # s after the push
METHODS = ('CVF', 'CVF served', 'Regression', 'DMP')
CASES = tuple(f'{family}-0' for family in motion_families.FAMILIES) + ('pick-place-lift',)


def push_directions(velocity: np.ndarray) -> np.ndarray:
    """Return (4, 3) unit pushes across ``velocity`` (3,): +-horizontal, +-vertical-ish."""
    along = velocity / max(float(np.linalg.norm(velocity)), 1e-12)
    side = np.cross([0.0, 0.0, 1.0], along)
    if np.linalg.norm(side) < 1e-6:          # moving straight up or down
        side = np.cross([1.0, 0.0, 0.0], along)
    side /= np.linalg.norm(side)
    up = np.cross(along, side)
    return np.array([side, -side, up, -up])


def score_push(times: np.ndarray, positions: np.ndarray, rest: np.ndarray, reached: bool,
               scale: float = 1.0) -> Dict[str, float]:
    """
    Score the rollout after a push, ``positions`` (K, 3) at ``times`` (K,) s from the push.

    ``rest``: (S, 3) the demonstrated motion from the push on; ``reached``: whether the rollout
    reached the goal; see the module's docstring.
    """
    radius = scale * REJOIN_RADIUS
    distance, _ = cKDTree(rest).query(positions)
    near = np.flatnonzero(distance <= radius)
    rejoin = float(times[near[0]] - times[0]) if near.size else float('nan')
    covered, _ = cKDTree(positions).query(rest)
    return {'reached': bool(reached), 'rejoin': rejoin,
            'coverage': float(np.mean(covered <= radius)),
            'deviation': float(distance[near[0]:].mean()) if near.size else float('nan')}


def _pushed_rollout(system, start: np.ndarray, push_time: float, push: np.ndarray,
                    goal: np.ndarray, radius: float) -> tuple:
    """Return ``(times (K,) s from the push, positions (K, 3), reached)``, pushed once."""
    from cvf_ros.evaluation.baselines import DMPSystem
    from cvf_ros.evaluation.metrics import ServedSystem

    t_eval = np.arange(0.0, push_time + HORIZON, 1.0 / pick_place.RATE_HZ)
    if isinstance(system, (DMPSystem, ServedSystem)):       # systems with a clock of their own
        run = system.simulate(start, push_time + HORIZON, t_eval=t_eval, goal=goal,
                              goal_radius=radius, push=(push_time, push))
        after = run.times > push_time + 1e-9        # from the first sample after the push
        return run.times[after] - push_time, run.positions[after], run.reached
    before = system.simulate(start, push_time)
    run = system.simulate(before.positions[-1] + push, HORIZON,
                          t_eval=t_eval[t_eval <= HORIZON], goal=goal, goal_radius=radius)
    return run.times, run.positions, run.reached


def run_motion(train: list, scale: float = 1.0, **settings) -> Dict[str, List[dict]]:
    """Return {method: [score of each of the four pushes]} on one motion's ``train``."""
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    start = np.mean([d.positions[0] for d in train], axis=0)
    push_time = PUSH_PHASE * float(np.mean([d.duration for d in train]))
    _, average = average_demonstration(train)
    radius = scale * pick_place.GOAL_RADIUS
    methods = [m for m in pick_place.default_methods(**settings) if m.name in METHODS]
    results = {}
    for method in methods:
        system = method.make(train, goal)
        at = push_time / getattr(system, 'time_scale', 1.0)   # as far along a slower motion
        unpushed = system.simulate(start, at + 0.02, t_eval=np.array([at, at + 0.02]))
        state, ahead = unpushed.positions[0], unpushed.positions[-1]
        rest = average[int(np.argmin(np.linalg.norm(average - state, axis=1))):]
        results[method.name] = []
        for direction in push_directions(ahead - state):
            push = PUSH_FRACTION * scale * motion_families.SIZE * direction
            times, positions, reached = _pushed_rollout(system, start, at, push, goal, radius)
            results[method.name].append(score_push(times, positions, rest, reached, scale))
    return results


def make_case(name: str) -> list:
    """Return the training demonstrations of one of CASES."""
    if name == 'pick-place-lift':
        return pick_place.make_variant('lift')[0]
    return motion_families.make_motion(name.rpartition('-')[0], 0)[0]


def run_pushes(cases=None, progress=print, **settings) -> Dict[str, Dict[str, List[dict]]]:
    """Run every case (default all of CASES): {case: {method: [four pushes' scores]}}."""
    results = {}
    for name in motion_families.case_names(cases, CASES, 'push motions'):
        progress(f'[{name}] fitting, rolling out and pushing')
        results[name] = run_motion(make_case(name), **settings)
    return results


def summary(results: Dict[str, Dict[str, List[dict]]]) -> List[dict]:
    """Return per method the pushes, how many reached the goal, and the medians of the rest."""
    rows = []
    for method in METHODS:
        pushes = [p for motion in results.values() for p in motion.get(method, [])]
        if not pushes:
            continue

        def median(key, pushes=pushes):
            values = [p[key] for p in pushes if np.isfinite(p[key])]
            return float(np.median(values)) if values else float('nan')

        rows.append({'method': method, 'pushes': len(pushes),
                     'reached': sum(p['reached'] for p in pushes),
                     'rejoined': sum(bool(np.isfinite(p['rejoin'])) for p in pushes),
                     'median_rejoin': median('rejoin'), 'median_coverage': median('coverage'),
                     'min_coverage': float(min(p['coverage'] for p in pushes)),
                     'median_deviation': median('deviation')})
    return rows


def format_results(results: Dict[str, Dict[str, List[dict]]]) -> str:
    """Return the summary and a row per motion and method (the four pushes' figures)."""
    lines = ['| method | pushes | goal reached | rejoined | median rejoin time | median coverage '
             '| lowest coverage | median deviation after rejoining |',
             '|---|---|---|---|---|---|---|---|']
    for r in summary(results):
        lines.append(f'| {r["method"]} | {r["pushes"]} | {r["reached"]} | {r["rejoined"]} '
                     f'| {r["median_rejoin"]:.2f} s | {r["median_coverage"]:.2f} '
                     f'| {r["min_coverage"]:.2f} | {1e3 * r["median_deviation"]:.1f} mm |')
    lines += ['', '| motion | method | goal reached | rejoin time (s) | coverage '
              '| deviation after rejoining (mm) |', '|---|---|---|---|---|---|']
    for name, methods in results.items():
        for method, pushes in methods.items():
            def figures(key, factor=1.0, digits=2, pushes=pushes):
                return ' '.join(f'{factor * p[key]:.{digits}f}' for p in pushes)

            lines.append(f'| {name} | {method} | {sum(p["reached"] for p in pushes)}/'
                         f'{len(pushes)} | {figures("rejoin")} | {figures("coverage")} '
                         f'| {figures("deviation", 1e3, 1)} |')
    return '\n'.join(lines)
