"""
Generated 6-D motions: the motion families of :mod:`motion_families` with the wrist turning.

The 6-D pick-to-place (:mod:`pick_place_pose`) is one motion with one turn. Here every curve
family of :mod:`motion_families` (generator seed 0, positions unchanged) carries each of three
turns, on the same minimum-jerk timing as the position, the tool pointing down at the goal:

- ``pour``: 100 deg about the world y axis (a tilt, as in pouring);
- ``twist``: 85 deg about an axis between x and z (a tilt and a turn together);
- ``yaw``: 150 deg about the vertical (a large turn, near the 162 deg the pose space takes).

Starts' orientations, noise and targets are :mod:`pick_place_pose`'s: the training starts off
by up to :data:`pick_place_pose.START_ANGLE_SPREAD` per axis, the held-out start by
:data:`pick_place_pose.HELD_OUT_ANGLE` (its position 3.8 cm off as in :mod:`motion_families`),
and the same methods side by side (the coupled 6-D field alone and closed loop, separate 3-D
fields, regression, the Cartesian DMP).
"""

import math
from typing import Dict, List

from cvf_ros.evaluation import motion_families, pick_place_pose
import numpy as np

# name: rotation vector (rad) from the goal orientation to the start's, before the offsets.
TURNS = {'pour': np.array([0.0, math.radians(100.0), 0.0]),
         'twist': np.array([math.radians(60.0), 0.0, math.radians(60.0)]),
         'yaw': np.array([0.0, 0.0, math.radians(150.0)])}
SEED = 0
CASES = [f'{family}-{turn}' for family in motion_families.FAMILIES for turn in TURNS]


def make_pose_motion(name: str) -> tuple:
    """Return ``(train (4 Demonstrations), held_out Demonstration)`` with orientations (T, 4)."""
    family, _, turn_name = name.rpartition('-')
    if family not in motion_families.FAMILIES or turn_name not in TURNS:
        raise ValueError(f'unknown 6-D motion {name!r}: a family of '
                         f'{", ".join(motion_families.FAMILIES)}, then -{"/-".join(TURNS)}')
    train, held_out, phases = motion_families.make_motion_phases(family, SEED)
    # A generator of its own, so the positions stay those of the 3-D motion.
    rng = np.random.default_rng([SEED, motion_families.FAMILIES.index(family), 6,
                                 list(TURNS).index(turn_name)])
    return pick_place_pose.with_turn(train, held_out, phases, rng, TURNS[turn_name])


def run_pose_motions(cases=None, progress=print, **settings) -> dict:
    """Run every case (default all of CASES): {case: :func:`score_pose_methods`' result}."""
    names = motion_families.case_names(cases, CASES, '6-D motions')
    results = {}
    for name in names:
        progress(f'[{name}] fitting and rolling out')
        train, held_out = make_pose_motion(name)
        results[name] = pick_place_pose.score_pose_methods(train, held_out, **settings)
    return results


def summary(results: Dict[str, dict]) -> List[dict]:
    """Return per method the motions meeting every target, the position and the angle."""
    methods = list(next(iter(results.values()))['methods']) if results else []
    rows = []
    for method in methods:
        runs = [r['methods'][method] for r in results.values()]
        rows.append({'method': method, 'motions': len(runs),
                     'all_targets': sum(all(r['passes'].values()) for r in runs),
                     'position_targets': sum(all(v for k, v in r['passes'].items()
                                                 if k not in ('final_angle', 'orientation'))
                                             for r in runs),
                     'orientation_targets': sum(r['passes']['final_angle']
                                                and r['passes']['orientation'] for r in runs),
                     'median_deviation': float(np.median([r['mean_deviation'] for r in runs])),
                     'median_angle_deviation': float(np.median(
                         [r['max_angle_deviation'] for r in runs]))})
    return rows


def format_results(results: Dict[str, dict]) -> str:
    """Return the per-method summary, then :func:`pick_place_pose.format_table` by motion."""
    lines = ['| method | all six targets met | the four position targets | both orientation '
             'targets | median mean deviation | median max angle deviation |',
             '|---|---|---|---|---|---|']
    for row in summary(results):
        n = row['motions']
        lines.append(f'| {row["method"]} | {row["all_targets"]}/{n} '
                     f'| {row["position_targets"]}/{n} | {row["orientation_targets"]}/{n} '
                     f'| {1e3 * row["median_deviation"]:.1f} mm '
                     f'| {math.degrees(row["median_angle_deviation"]):.1f} deg |')
    return '\n'.join(lines) + '\n\n' + pick_place_pose.format_table(results, label='motion')
