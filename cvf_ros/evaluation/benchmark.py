"""
The paper's LASA benchmark: its metrics for DMP, plain regression, CVF-CF and CVF-GS.

Protocol (paper, "Comparison with DMP, SEDS and CLFDM"): demonstrations 0-3 train, 4-6 test,
the goal is the LASA origin, 1 mm goal ball, 16 grid starts. The CVF columns use ``cvf train``'s
defaults for everything but the kernel (bandwidth and lambda chosen from the data); the plain
regression column is the Gaussian-separable fit with the same chosen settings and no
contraction constraints (the paper's Figure 1, middle); the closed-loop column is the CVF-GS
field run as the globally convergent closed loop of ``cvf_ros.learning.convergence``.
``PAPER`` holds the paper's numbers (its DMP column and its CVF-CF / CVF-GS columns) for the
README's side-by-side table.

Three rows are not the paper's. ``GridDTWDNearGoal`` and ``GridDTWDNearStart`` split
GridDTWD between the grid starts nearer the goal than the demonstrations' mean start and the
others: DTW matches every sample of a demonstration to some sample of the rollout, so a short
rollout home from beside the goal is charged the whole demonstrated motion's distance from it.
``TestTrajectoryErrorAfterRest`` is the test trajectory error with
each held-out demonstration's initial rest cut off (``speed_profile.without_rest``: the samples
before it leaves the first by 0.5 % of its path's length) and the rollout started where it
moves, every method fitted as for the other rows except the DMP, which is fitted to the
average of the training demonstrations cut the same way. The paper's metric compares positions
at equal times from the first sample; LASA's demonstrations creep before they move, which a
DMP of their average replays and a field does not (docs/learning.md).
"""

import json
import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.baselines import DMPSystem, evaluate_dmp, fit_dmp
from cvf_ros.evaluation.metrics import (dtw_distances, evaluate_field, evaluate_system,
                                        FieldSystem, GlobalFieldSystem, grid_rollouts,
                                        grid_starts, METRIC_KEYS, reproduce)
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.speed_profile import without_rest
import numpy as np

SHAPES = ('Angle', 'CShape', 'GShape', 'JShape_2')
AFTER_REST = 'TestTrajectoryErrorAfterRest'
GRID_SPLIT = ('GridDTWDNearGoal', 'GridDTWDNearStart')
PAPER_ROWS = METRIC_KEYS[:11] + ('TrainingTime', 'IntegrationSpeed')   # the paper's tables
ROWS = PAPER_ROWS[:11] + GRID_SPLIT + PAPER_ROWS[11:] + (AFTER_REST,)
METHODS = ('DMP', 'Regression', 'CVF-CF', 'CVF-GS', 'CVF-GS closed loop')

# The paper's Tables (DMP column; CVF-CF and CVF-GS from the columns it shows).
_PAPER_ROWS = {
    'Angle': {
        'DMP': [4.10, 7.40, 5.53, 8.74, 3.59, None, 0, 5.91, 0.06, 3.33, 24493.27, 0.05, 0.21],
        'CVF-CF': [5.44, 11.92, 4.17, 11.27, 3.69, 3.29, 7, 1.73, 1.0, 1.0, 12837.89, 23.64,
                   0.04],
        'CVF-GS': [5.21, 10.45, 3.19, 9.05, 2.04, 3.01, 7, 2.30, 1.0, 1.0, 9451.88, 23.90,
                   0.04]},
    'CShape': {
        'DMP': [4.40, 7.32, 6.99, 9.43, 3.76, None, 0, None, 0.0, 3.96, 25679.59, 0.02, 0.21],
        'CVF-CF': [12.00, 19.93, 8.13, 11.83, 0.27, 3.00, 6, 1.38, 1.0, 1.0, 15251.28, 24.59,
                   0.05],
        'CVF-GS': [8.87, 15.55, 11.17, 16.40, 3.00, 3.46, 7, 3.33, 1.0, 1.0, 10944.76, 24.01,
                   0.03]},
    'GShape': {
        'DMP': [3.81, 5.85, 5.56, 7.04, 1.63, None, 0, None, 0.0, 1.71, 19085.48, 0.02, 0.18],
        'CVF-CF': [10.07, 16.38, 5.82, 8.90, 0.18, 4.24, 7, 1.74, 0.94, 2.93, 17767.83, 23.23,
                   0.10],
        'CVF-GS': [6.83, 11.71, 6.29, 10.04, 0.11, 4.91, 7, 3.07, 1.0, 1.0, 10637.81, 22.85,
                   0.03]},
    'JShape_2': {
        'DMP': [3.09, 6.05, 5.47, 8.49, 2.24, None, 0, 100.73, 0.44, 1.42, 29568.10, 0.01,
                0.19],
        'CVF-CF': [8.62, 14.78, 4.89, 11.28, 4.07, 3.49, 7, 1.56, 0.94, 3.21, 19610.23, 22.59,
                   0.04],
        'CVF-GS': [4.10, 9.31, 5.42, 11.51, 2.28, 3.79, 7, 3.62, 1.0, 1.0, 10009.24, 25.20,
                   0.02]},
}
PAPER = {shape: {method: dict(zip(PAPER_ROWS, values)) for method, values in table.items()}
         for shape, table in _PAPER_ROWS.items()}


def fit_cvf(train, kernel: str, **settings):
    """Fit a field with ``cvf train``'s defaults; returns (field, seconds)."""
    start = time.perf_counter()
    field = ContractingVectorField(kernel=kernel, **settings).fit(train, goal=np.zeros(2))
    return field, time.perf_counter() - start


def benchmark_shape(shape: str, progress=print) -> dict:
    """Metrics of every method on one shape: {method: {row: value}} plus chosen settings."""
    demos = load_lasa(shape)
    train, test = demos[:4], demos[4:]
    goal = np.zeros(2)
    results, settings = {}, {}
    progress(f'[{shape}] DMP')
    results['DMP'] = evaluate_dmp(train, test, goal)
    for method, kernel in (('CVF-CF', 'curl_free'), ('CVF-GS', 'gaussian_separable')):
        progress(f'[{shape}] {method}: training')
        field, seconds = fit_cvf(train, kernel)
        settings[method] = {'bandwidth': field.bandwidth_, 'regularization': field.regularization_,
                            'tau': field.tau_, 'solver_status': field.fit_report_['solver_status']}
        progress(f'[{shape}] {method}: {field.summary()}')
        results[method] = dict(evaluate_field(field, train, test, goal), TrainingTime=seconds)
        if method == 'CVF-GS':
            progress(f'[{shape}] CVF-GS closed loop (global convergence)')
            results['CVF-GS closed loop'] = dict(
                evaluate_system(GlobalFieldSystem(field.global_field()), train, test, goal),
                TrainingTime=seconds)
            progress(f'[{shape}] Regression (no contraction constraints)')
            plain, seconds = fit_cvf(train, kernel, bandwidth=field.bandwidth_,
                                     regularization=field.regularization_,
                                     n_contraction_points=0)
            results['Regression'] = dict(evaluate_field(plain, train, test, goal),
                                         TrainingTime=seconds)
            systems = {'CVF-GS': FieldSystem(field),
                       'CVF-GS closed loop': GlobalFieldSystem(field.global_field()),
                       'Regression': FieldSystem(plain)}
        else:
            systems = {'CVF-CF': FieldSystem(field)}
        for name, system in systems.items():
            results[name][AFTER_REST] = after_rest_error(system, test)
            results[name].update(grid_dtwd_split(system, demos, goal))
    results['DMP'].update(grid_dtwd_split(DMPSystem(fit_dmp(train, goal).dmp), demos, goal))
    cut_train = [without_rest(d) for d in train]
    results['DMP'][AFTER_REST] = after_rest_error(DMPSystem(fit_dmp(cut_train, goal).dmp), test)
    return {'metrics': results, 'settings': settings}


def grid_dtwd_split(system, demos, goal) -> dict:
    """
    Return GridDTWD (demo unit) over the grid starts nearer the goal, and over the others.

    Nearer the goal: closer to it than to the mean of the demonstrations' starts. The rollouts
    and distances are those of ``metrics.grid_metrics`` (4 x 4 grid, 1 mm goal ball).
    """
    starts = grid_starts(demos)
    mean_start = np.mean([d.positions[0] for d in demos], axis=0)
    near = (np.linalg.norm(starts - goal, axis=1)
            < np.linalg.norm(starts - mean_start, axis=1))
    distances = dtw_distances([r.positions for r in grid_rollouts(system, demos, goal)], demos)
    return {GRID_SPLIT[0]: float(np.mean(distances[near])) if near.any() else float('nan'),
            GRID_SPLIT[1]: float(np.mean(distances[~near])) if (~near).any() else float('nan')}


def after_rest_error(system, test) -> float:
    """Mean test trajectory error (demo unit) from where each demonstration leaves its rest."""
    return float(np.mean(reproduce(system, [without_rest(d) for d in test]).trajectory_errors))


def run_benchmark(shapes=SHAPES, progress=print) -> dict:
    """Benchmark every shape; returns {shape: {'metrics': ..., 'settings': ...}}."""
    return {shape: benchmark_shape(shape, progress) for shape in shapes}


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return '-'
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return f'{value:.2f}' if abs(value) < 1000 else f'{value:.0f}'


def format_table(results: dict) -> str:
    """Markdown tables, one per shape: our four methods beside the paper's CVF columns."""
    lines = []
    for shape, result in results.items():
        metrics = result['metrics']
        paper = PAPER.get(shape, {})
        lines.append(f'\n**{shape}** (ours | paper)\n')
        header = ['metric'] + list(METHODS) + ['paper DMP', 'paper CVF-CF', 'paper CVF-GS']
        lines.append('| ' + ' | '.join(header) + ' |')
        lines.append('|' + '---|' * len(header))
        for row in ROWS:
            cells = [row] + [_fmt(metrics.get(m, {}).get(row)) for m in METHODS]
            cells += [_fmt(paper.get(m, {}).get(row)) for m in ('DMP', 'CVF-CF', 'CVF-GS')]
            lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def write_json(results: dict, path: str) -> None:
    """Write the results (and the paper's numbers) as JSON; nan becomes null."""
    def clean(value):
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        if isinstance(value, (float, np.floating)):
            return float(value) if np.isfinite(value) else None
        if isinstance(value, np.integer):
            return int(value)
        return value
    with open(path, 'w') as handle:
        json.dump(clean({'results': results, 'paper': PAPER}), handle, indent=2)
