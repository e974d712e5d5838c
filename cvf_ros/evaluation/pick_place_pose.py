"""
A 6-D pick-to-place benchmark: the 3-D pick-to-place with the wrist turning on the way.

The positions are :mod:`cvf_ros.evaluation.pick_place`'s, unchanged (same variants, seed,
starts, timing and noise). On top of them the tool, pointing down, turns 90 deg about the
vertical from pick to place, on the same minimum-jerk timing as the position (it starts and
ends at rest with the motion; in ``late`` over its last 40 %), or in ``held`` stays pointing
down (:data:`TURNED`); every demonstration ends at the same orientation. The training starts'
orientations are off by up to :data:`START_ANGLE_SPREAD` per axis, the held-out start's by
:data:`HELD_OUT_ANGLE` (as much further out as the held-out position start is for the
positions), and every sample carries :data:`ANGLE_NOISE` of orientation noise per axis.

Fields are learned on the pose state of :class:`~cvf_ros.learning.pose_space.PoseSpace`
(position, m, and the scaled rotation vector from the goal orientation) and rolled out in that
state with solve_ivp; the rollout's orientations are the space's decoding of its states.

Scored from the held-out start: the position scores of :func:`pick_place.score` and, for the
orientation, the angle to the goal orientation at the end of the rollout and the angle to the
held-out demonstration's orientation at the point of its path nearest to the rollout's position
(up to the goal, as the position deviation), largest and mean.
"""

from dataclasses import dataclass, replace
import math
import time
from typing import Callable, Dict, List, Sequence

from cvf_ros.evaluation import pick_place
from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstration
from cvf_ros.learning.pose_space import fit_pose_field, ORIENTATION_WEIGHT, PoseSpace
import numpy as np
from scipy.spatial import cKDTree

DIMS = ('x', 'y', 'z', 'rx', 'ry', 'rz')
# The tool pointing down (pi about x), turned TURN about the world vertical at the pick.
DOWN = np.array([1.0, 0.0, 0.0, 0.0])
TURN = np.array([0.0, 0.0, 0.5 * math.pi])               # rad, rotation vector
START_ANGLE_SPREAD = math.radians(3.0)                   # rad, per axis, training starts
# As far out, relative to the training spread, as the held-out position start.
HELD_OUT_ANGLE = START_ANGLE_SPREAD * pick_place.HELD_OUT_OFFSET / pick_place.START_SPREAD
HELD_OUT_AXIS = np.array([0.6, -0.4, 0.8])               # tilts the tool and turns it
ANGLE_NOISE = math.radians(0.1)                          # rad, per axis, every sample
FINAL_ANGLE = math.radians(1.0)                          # rad: target at the end
ANGLE_DEVIATION = math.radians(5.0)                      # rad: target all along the path
WEIGHTS = (0.25, 0.5, 1.0, 2.0)                          # orientation weights of the ablation
HORIZON = 15.0                                           # s
# Each 6-D variant's positions (a 3-D variant), turn, and the phase of the motion at which the
# turn starts (it ends with the motion). 'held' is the lift with the tool held pointing down: no
# turn, its orientations the starts' offsets and the noise alone. 'late' is the lift with the
# wrist turning on its own timing, in the last 40 % of the motion (the descent to the place).
TURNED = dict({name: (name, TURN, 0.0) for name in pick_place.VARIANTS},
              held=('lift', np.zeros(3), 0.0), late=('lift', TURN, 0.6))
# The 6-D benchmark's variants: the 3-D ones but the stop on the way (measured in 3-D).
VARIANTS = ('lift', 'swerve', 'pause', 'held', 'late')


def turned(tau: np.ndarray, offset: np.ndarray, rng, turn: np.ndarray = TURN) -> np.ndarray:
    """(T, 4) orientations at time phases ``tau`` (T,): from ``turn`` + ``offset`` to DOWN."""
    remaining = (1.0 - pick_place.minimum_jerk(tau))[:, None] * (turn + offset)
    noise = rotations.exp(rng.normal(0.0, ANGLE_NOISE, remaining.shape))
    return rotations.multiply(noise, rotations.multiply(rotations.exp(remaining), DOWN))


def make_pose_variant(variant: str, seed: int = 0) -> tuple:
    """
    Return ``(train (4 Demonstrations), held_out Demonstration)`` with orientations (T, 4).

    The positions are :func:`pick_place.make_variant`'s for the same seed and the variant's
    3-D variant (:data:`TURNED`), and so are the orientations' offsets and noise: variants of
    one 3-D variant differ in their turn alone.
    """
    if variant not in TURNED:
        raise ValueError(f'variant must be one of {tuple(TURNED)}, got {variant!r}')
    positions, turn, start = TURNED[variant]
    train, held_out, phases = pick_place.make_variant_phases(positions, seed)
    phases = [np.clip((phase - start) / (1.0 - start), 0.0, 1.0) for phase in phases]
    # A generator of its own, so the positions stay those of the 3-D benchmark.
    rng = np.random.default_rng([seed, pick_place.VARIANTS.index(positions), 6])
    return with_turn(train, held_out, phases, rng, turn)


def with_turn(train: List[Demonstration], held_out: Demonstration, phases, rng,
              turn: np.ndarray = TURN) -> tuple:
    """
    Return ``(train, held_out)`` with orientations (T, 4) turning ``turn`` on their phases.

    ``phases``: each demonstration's (T,) time phase, the training ones' then the held-out
    one's. The training starts are off by up to START_ANGLE_SPREAD per axis (drawn from
    ``rng``), the held-out start by HELD_OUT_ANGLE about HELD_OUT_AXIS.
    """
    offsets = [rng.uniform(-START_ANGLE_SPREAD, START_ANGLE_SPREAD, 3) for _ in train]
    offsets.append(HELD_OUT_ANGLE * HELD_OUT_AXIS / np.linalg.norm(HELD_OUT_AXIS))
    demos = [validate_demonstration(Demonstration(d.positions, d.times, name=d.name,
                                                  orientations=turned(tau, offset, rng, turn)))
             for d, tau, offset in zip(train + [held_out], phases, offsets)]
    return demos[:-1], demos[-1]


def goal_orientation(train: Sequence[Demonstration]) -> np.ndarray:
    """Return the goal orientation (4,): the mean of the training demonstrations' final ones."""
    return rotations.mean_orientation(np.array([d.orientations[-1] for d in train]))


def score_pose(states: np.ndarray, times: np.ndarray, space: PoseSpace,
               train: List[Demonstration], held_out: Demonstration) -> Dict[str, float]:
    """
    Score one rollout of pose states (K, 6) at ``times`` (K,) s from the held-out start.

    :returns: :func:`pick_place.score`'s keys (m, s) and ``final_angle`` (rad, to the goal
        orientation at the last state), ``max_angle_deviation`` and ``mean_angle_deviation``
        (rad, to the held-out orientation at the nearest point of its path, up to the goal).
    """
    states = np.asarray(states, dtype=float)
    positions = states[:, :3]
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    result = pick_place.score(positions, times, train, held_out, goal)
    orientations = space.orientations(states)
    arrival = result['duration']
    upto = slice(None) if np.isnan(arrival) else times - times[0] <= arrival
    _, nearest = cKDTree(held_out.positions).query(positions[upto])
    angle = rotations.angle_between(orientations[upto], held_out.orientations[nearest])
    final = rotations.angle_between(orientations[-1], goal_orientation(train))
    result.update(final_angle=float(final), max_angle_deviation=float(angle.max()),
                  mean_angle_deviation=float(angle.mean()))
    return result


def passes_pose(result: Dict[str, float]) -> Dict[str, bool]:
    """Return :func:`pick_place.passes` and the orientation targets: final, along the path."""
    out = pick_place.passes(result)
    out.update(final_angle=bool(result['final_angle'] <= FINAL_ANGLE),
               orientation=bool(result['max_angle_deviation'] <= ANGLE_DEVIATION))
    return out


@dataclass(frozen=True)
class PoseTask:
    """
    One variant's training data, as every method gets it.

    Attributes
    ----------
        train: the four training Demonstrations with orientations.
        space: the PoseSpace of the coupled 6-D fit.
        states: the training demonstrations as pose states (T, 6).
        goal: (6,) the goal state.
        settings: ContractingVectorField settings.

    """

    train: list
    space: PoseSpace
    states: list
    goal: np.ndarray
    settings: dict


class SeparateFieldSystem:
    """A position field and an orientation field side by side, as one system on pose states."""

    def __init__(self, position_field: Callable, orientation_field: Callable):
        from cvf_ros.evaluation.metrics import FieldSystem

        self.position_field, self.orientation_field = position_field, orientation_field
        self.system = FieldSystem(self)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """Return the velocity (6,) at a pose state (6,): each field on its own part."""
        return np.concatenate([self.position_field(state[:3]), self.orientation_field(state[3:])])

    def simulate(self, start, duration, t_eval=None):
        """Integrate from ``start`` (6,) for ``duration`` s, see ``metrics.FieldSystem``."""
        return self.system.simulate(start, duration, t_eval=t_eval)


def default_methods(timings: dict) -> List[pick_place.Method]:
    """
    Return the coupled 6-D CVF (alone and closed loop), separate fields, regression, the DMP.

    :param timings: filled with the wall-clock fit time (s) of each method that fits.
    """
    from cvf_ros.evaluation.baselines import CartesianDMPSystem, fit_cartesian_dmp
    from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem
    from cvf_ros.learning.field import ContractingVectorField

    fitted = {}

    def cvf(task):
        if 'cvf' not in fitted:
            tic = time.perf_counter()
            # The product's whole fit, space included (the same space as the task's).
            fitted['cvf'], _, _ = fit_pose_field(ContractingVectorField(**task.settings),
                                                 task.train, DIMS)
            timings['CVF 6-D'] = time.perf_counter() - tic
        return fitted['cvf']

    def separate(task):
        tic = time.perf_counter()
        positions = [Demonstration(d.positions, d.times, name=d.name) for d in task.train]
        turns = [Demonstration(d.positions[:, 3:], d.times, name=d.name) for d in task.states]
        position = ContractingVectorField(**task.settings).fit(positions, goal=task.goal[:3])
        orientation = ContractingVectorField(**task.settings).fit(turns, goal=task.goal[3:])
        timings['Separate 3-D + 3-D'] = time.perf_counter() - tic
        return SeparateFieldSystem(position, orientation)

    def regression(task):
        field = cvf(task)
        return FieldSystem(ContractingVectorField(
            **dict(task.settings, kernel=field.kernel_, bandwidth=field.bandwidth_,
                   regularization=field.regularization_, n_contraction_points=0)
        ).fit(task.states, goal=task.goal))

    def dmp(task):
        fit = fit_cartesian_dmp(task.train, task.space, task.goal[:3])
        timings['Cartesian DMP'] = fit.training_time
        return CartesianDMPSystem(fit.dmp, task.space)

    return [pick_place.Method('CVF 6-D', lambda task: FieldSystem(cvf(task))),
            pick_place.Method('CVF 6-D closed loop',
                              lambda task: GlobalFieldSystem(cvf(task).global_field())),
            pick_place.Method('Separate 3-D + 3-D', separate),
            pick_place.Method('Regression', regression),
            pick_place.Method('Cartesian DMP', dmp)]


def make_task(train: List[Demonstration], weight: float = ORIENTATION_WEIGHT,
              **settings) -> PoseTask:
    """
    Return the task of ``train`` with the orientation weighing ``weight`` of the position.

    The space is :meth:`PoseSpace.from_demonstrations`' (the product's, at the default weight),
    its orientation scale multiplied by ``weight / ORIENTATION_WEIGHT``.
    """
    space = PoseSpace.from_demonstrations(DIMS, train)
    space = replace(space, orientation_scale=space.orientation_scale * weight
                    / ORIENTATION_WEIGHT)
    goal = space.goal_state(np.mean([d.positions[-1] for d in train], axis=0))
    return PoseTask(train, space, space.encode(train), goal, settings)


def _rollout(system, task: PoseTask, held_out: Demonstration, train) -> dict:
    start = task.space.states(held_out.positions[0], held_out.orientations[0])
    t_eval = np.arange(0.0, HORIZON, 1.0 / pick_place.RATE_HZ)
    rollout = system.simulate(start, HORIZON, t_eval=t_eval)
    result = score_pose(rollout.positions, rollout.times, task.space, train, held_out)
    result['passes'] = passes_pose(result)
    return result


def run_variant(variant: str, seed: int = 0, weights: Sequence[float] = WEIGHTS,
                **settings) -> dict:
    """
    Train every method on one variant and score it from the held-out start.

    :returns: ``{'methods': {method: result}, 'fit_seconds': {method: s},
        'weights': {weight: result of the coupled field alone}}``.
    """
    from cvf_ros.evaluation.metrics import FieldSystem
    from cvf_ros.learning.field import ContractingVectorField

    train, held_out = make_pose_variant(variant, seed)
    out = score_pose_methods(train, held_out, **settings)
    ablation = {}
    for weight in weights:
        if weight == ORIENTATION_WEIGHT:
            ablation[str(weight)] = out['methods']['CVF 6-D']
            continue
        other = make_task(train, weight, **settings)
        field = ContractingVectorField(**settings).fit(other.states, goal=other.goal)
        ablation[str(weight)] = _rollout(FieldSystem(field), other, held_out, train)
    return dict(out, weights=ablation)


def score_pose_methods(train: List[Demonstration], held_out: Demonstration,
                       **settings) -> dict:
    """
    Train :func:`default_methods` on ``train`` and score each from the held-out start.

    :returns: ``{'methods': {method: result}, 'fit_seconds': {method: s}}``.
    """
    task = make_task(train, **settings)
    timings, results = {}, {}
    for method in default_methods(timings):
        results[method.name] = _rollout(method.make(task), task, held_out, train)
    return {'methods': results, 'fit_seconds': timings}


def weight_survey(variants=VARIANTS, seeds: Sequence[int] = (0, 1, 2),
                  estimator_seeds: Sequence[int] = (0, 1), weights: Sequence[float] = WEIGHTS,
                  progress=print) -> List[dict]:
    """
    Score the coupled field alone at each orientation weight, over seeds of both kinds.

    One row per (variant, generator seed, estimator seed, weight): the field with every
    default but its seed, fitted to :func:`make_task` at that weight and scored from the
    held-out start. Row keys: ``variant, seed, estimator_seed, weight, passes`` (target ->
    met) and the scores of :func:`score_pose` (m, s, rad).
    """
    from cvf_ros.evaluation.metrics import FieldSystem
    from cvf_ros.learning.field import ContractingVectorField

    rows = []
    for variant in variants:
        for seed in seeds:
            train, held_out = make_pose_variant(variant, seed)
            tasks = {weight: make_task(train, weight) for weight in weights}
            for estimator_seed in estimator_seeds:
                progress(f'[{variant}] generator seed {seed}, estimator seed {estimator_seed}: '
                         f'weights {", ".join(f"{w:g}" for w in weights)}')
                for weight, task in tasks.items():
                    field = ContractingVectorField(seed=estimator_seed).fit(task.states,
                                                                            goal=task.goal)
                    result = _rollout(FieldSystem(field), task, held_out, train)
                    rows.append(dict(result, variant=variant, seed=int(seed),
                                     estimator_seed=int(estimator_seed), weight=float(weight)))
    return rows


def format_weight_survey(rows: Sequence[dict]) -> str:
    """
    Markdown table of :func:`weight_survey`: one line per weight, over all its rows.

    Targets met (of all), runs meeting every target, per variant the targets met, and the
    means of the mean deviation (mm), the largest and the mean angle deviation (deg).
    """
    variants = list(dict.fromkeys(r['variant'] for r in rows))
    lines = ['| orientation weight | targets met | runs meeting all | '
             + ' | '.join(variants) + ' | mean deviation | max angle deviation '
             '| mean angle deviation |', '|---' * (6 + len(variants)) + '|']

    def met(group):
        return (f'{sum(sum(r["passes"].values()) for r in group)}/'
                f'{sum(len(r["passes"]) for r in group)}')

    for weight in sorted({r['weight'] for r in rows}):
        group = [r for r in rows if r['weight'] == weight]
        every = sum(all(r['passes'].values()) for r in group)
        per_variant = [met([r for r in group if r['variant'] == v]) for v in variants]
        lines.append(
            f'| {weight:g} | {met(group)} | {every}/{len(group)} | ' + ' | '.join(per_variant)
            + f' | {1e3 * np.mean([r["mean_deviation"] for r in group]):.2f} mm '
            f'| {math.degrees(np.mean([r["max_angle_deviation"] for r in group])):.2f} deg '
            f'| {math.degrees(np.mean([r["mean_angle_deviation"] for r in group])):.2f} deg |')
    return '\n'.join(lines)


def run_benchmark(variants=VARIANTS, seed: int = 0, progress=print,
                  weights: Sequence[float] = WEIGHTS, **settings) -> dict:
    """Every variant with :func:`default_methods` and the weight ablation: {variant: ...}."""
    results = {}
    for variant in variants:
        progress(f'[{variant}] fitting and rolling out the 6-D pick-to-place')
        results[variant] = run_variant(variant, seed, weights, **settings)
    return results


def _row(variant: str, name: str, r: dict, seconds) -> str:
    met = [key for key, ok in r['passes'].items() if ok]
    fit = '' if seconds is None else f'{seconds:.1f} s'
    return (f'| {variant} | {name} | {1e3 * r["mean_deviation"]:.1f} mm '
            f'| {1e3 * r["below_place"]:.1f} mm | {"yes" if r["reached"] else "no"} '
            f'| {r["duration"]:.2f} s ({r["demo_duration_min"]:.2f}-{r["demo_duration_max"]:.2f}) '
            f'| {math.degrees(r["final_angle"]):.2f} deg '
            f'| {math.degrees(r["max_angle_deviation"]):.1f} deg '
            f'| {math.degrees(r["mean_angle_deviation"]):.1f} deg | {fit} '
            f'| {len(met)}/{len(r["passes"])} {",".join(met)} |')


_HEADER = ('| {} | {} | mean deviation | below place | reached | duration (demonstrated) '
           '| final angle | max angle deviation | mean angle deviation | fit | targets met |')


def format_table(results: dict, label: str = 'variant') -> str:
    """Return a markdown table of :func:`run_benchmark`'s methods (mm, s, deg), by ``label``."""
    lines = [_HEADER.format(label, 'method'), '|---' * 11 + '|']
    for variant, out in results.items():
        for name, r in out['methods'].items():
            lines.append(_row(variant, name, r, out['fit_seconds'].get(name)))
    return '\n'.join(lines)


def format_weights(results: dict) -> str:
    """Return a markdown table of the orientation weight ablation (coupled field alone)."""
    lines = [_HEADER.format('variant', 'orientation weight'), '|---' * 11 + '|']
    for variant, out in results.items():
        for weight, r in out['weights'].items():
            lines.append(_row(variant, weight, r, None))
    return '\n'.join(lines)
