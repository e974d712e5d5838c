"""
Does every start reach the goal? The learned field and its closed loop on LASA shapes.

For each shape: ``cvf train``'s defaults on demonstrations 0-3 (goal = their mean end), then
from the 7 demonstration starts and from a 10 x 10 grid over the demonstrations' bounding box
enlarged by 20 %, a rollout of 30 T (T = mean demonstration duration) that stops in the 1 mm
goal ball; counted for the learned field alone and for the globally convergent closed loop
(``cvf_ros.learning.convergence``). ``cvf benchmark --convergence`` prints the table.
"""

import time

from cvf_ros.data.lasa import lasa_shape_names, load_lasa
from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem, grid_starts
from cvf_ros.learning.field import ContractingVectorField
import numpy as np

GRID_SIZE = 10
ENLARGE = 0.2
GOAL_RADIUS = 1.0          # mm
HORIZON = 30.0             # mean demonstration durations


def all_shapes() -> list:
    """Return LASA's 30 shapes: the 26 single-pattern ones and the 4 Multi_Models."""
    return lasa_shape_names(include_multi_models=True)


def survey_shape(shape: str, progress=None) -> dict:
    """Train one shape and count the starts that reach the goal; returns a dict of figures."""
    demos = load_lasa(shape)
    tic = time.perf_counter()
    field = ContractingVectorField().fit(demos[:4])
    seconds = time.perf_counter() - tic
    horizon = HORIZON * float(np.mean([d.duration for d in demos[:4]]))
    goal = field.goal_
    starts = {'demo': np.array([d.positions[0] for d in demos]),
              'grid': grid_starts(demos, GRID_SIZE, ENLARGE)}
    result = {'shape': shape, 'summary': field.summary(), 'training_time': seconds,
              'region': {k: v for k, v in field.fit_report_['region'].items()
                         if k != 'equilibrium_radii'}}
    for name, system in (('field', FieldSystem(field)),
                         ('closed_loop', GlobalFieldSystem(field.global_field()))):
        for kind, points in starts.items():
            reached = [system.simulate(s, horizon, goal=goal, goal_radius=GOAL_RADIUS).reached
                       for s in points]
            result[f'{name}_{kind}_reached'] = int(np.sum(reached))
            result[f'{kind}_starts'] = len(points)
    if progress is not None:
        progress(f'{shape}: closed loop {result["closed_loop_demo_reached"]}/7 demo starts, '
                 f'{result["closed_loop_grid_reached"]}/{result["grid_starts"]} grid starts '
                 f'(field alone {result["field_demo_reached"]}/7, '
                 f'{result["field_grid_reached"]}); trained in {seconds:.1f} s')
    return result


def run_survey(shapes=None, progress=None) -> list:
    """Survey every shape (default all 30)."""
    return [survey_shape(shape, progress) for shape in (shapes or all_shapes())]


def format_survey(rows: list) -> str:
    """Markdown table of the survey."""
    lines = ['| shape | demo starts: field | closed loop | grid starts: field | closed loop '
             '| region balls | train s |', '|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r["shape"]} | {r["field_demo_reached"]}/{r["demo_starts"]} | '
                     f'{r["closed_loop_demo_reached"]}/{r["demo_starts"]} | '
                     f'{r["field_grid_reached"]}/{r["grid_starts"]} | '
                     f'{r["closed_loop_grid_reached"]}/{r["grid_starts"]} | '
                     f'{r["region"]["balls"]} | {r["training_time"]:.1f} |')
    total = {k: sum(r[k] for r in rows) for k in ('field_demo_reached', 'closed_loop_demo_reached',
                                                  'field_grid_reached', 'closed_loop_grid_reached',
                                                  'demo_starts', 'grid_starts')}
    lines.append(f'| all {len(rows)} | {total["field_demo_reached"]}/{total["demo_starts"]} | '
                 f'{total["closed_loop_demo_reached"]}/{total["demo_starts"]} | '
                 f'{total["field_grid_reached"]}/{total["grid_starts"]} | '
                 f'{total["closed_loop_grid_reached"]}/{total["grid_starts"]} | | |')
    return '\n'.join(lines)
