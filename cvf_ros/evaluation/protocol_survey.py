"""
Do the defaults hold beyond the benchmark? Test errors of fitting protocols on other LASA shapes.

The defaults of ``cvf train`` (the demonstrations' average with a contraction tube, the
bandwidth chosen by rollouts, the kernel by the one-standard-error rule) were measured on the
paper's four benchmark shapes, whose test demonstrations therefore informed them. This survey
is their check on data that did not: the other 26 LASA shapes, demonstrations 0-3 train, 4-6
test (the paper's TestTrajectoryError, mm), for several seeds, each protocol a set of
estimator settings. ``PROTOCOL_SETS['tube']`` holds the tube variants run on the benchmark's
own shapes (README's seeds table; not a held-out check).
``cvf benchmark --protocols`` prints the table.
"""

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.benchmark import SHAPES as BENCHMARK_SHAPES
from cvf_ros.evaluation.convergence_survey import all_shapes
from cvf_ros.evaluation.metrics import FieldSystem, reproduce
from cvf_ros.learning.field import ContractingVectorField
import numpy as np

# The DMP baseline (baselines.py) as a protocol: trained on the average, independent of seed.
DMP = {'baseline': 'dmp'}
# name -> estimator settings; the first is the reference the others are compared with.
PROTOCOLS = {
    'default': {},
    'all samples, no tube': {'average': False, 'tube_radius': 0.0},
    'Gaussian separable': {'kernel': 'gaussian_separable'},
    'curl-free': {'kernel': 'curl_free'},
    'DMP baseline': DMP,
}
# What the speed profile (chosen, always, never), the goal pull and the displaced copies each
# bring (docs/learning.md).
LEARNING_PROTOCOLS = {
    'default': {},
    'no displaced copies': {'displaced_copies': 0.0},
    'speed profile always': {'speed_profile': True},
    'timing as demonstrated': {'speed_profile': False},
    'no goal pull': {'goal_pull': 0.0},
    'neither (the previous default)': {'speed_profile': False, 'goal_pull': 0.0},
    'DMP baseline': DMP,
}
# The contraction tube and what is fitted, on the benchmark's four shapes (README's seeds table).
TUBE_PROTOCOLS = {
    'default': {},
    'the average, tube 0.1': {'tube_radius': 0.1},
    'the average, no tube': {'tube_radius': 0.0},
    'all samples, no tube': {'average': False, 'tube_radius': 0.0},
    'all samples, tube 0.05': {'average': False},
}
# The default beside the DMP alone: the cheapest survey over many seeds.
DMP_PROTOCOLS = {'default': {}, 'DMP baseline': DMP}
PROTOCOL_SETS = {'defaults': PROTOCOLS, 'tube': TUBE_PROTOCOLS, 'learning': LEARNING_PROTOCOLS,
                 'dmp': DMP_PROTOCOLS}
# Derived from the two fixed-kernel protocols (same seed, so the same fits as the default's
# candidates): the kernel with the lower rollout score, as selection chose before the
# one-standard-error rule (selection.py, stage 3).
ROLLOUTS_ALONE = 'kernel by rollouts alone'


def other_shapes() -> list:
    """Return the 26 LASA shapes (Multi_Models included) outside the paper's benchmark four."""
    return [s for s in all_shapes() if s not in BENCHMARK_SHAPES]


def held_out_error(shape: str, seed: int, settings: dict) -> dict:
    """
    Fit ``settings`` on demonstrations 0-3 of ``shape``; test error (mm) on 4-6.

    Returns ``{'test_error', 'kernel', 'rollout_score'}``: the last is stage 2's best mean
    rollout error on the training demonstrations (normalised; None if nothing was selected).
    """
    demos = load_lasa(shape)
    if settings == DMP:
        from cvf_ros.evaluation.baselines import DMPSystem, fit_dmp
        errors = reproduce(DMPSystem(fit_dmp(demos[:4], np.zeros(2)).dmp),
                           demos[4:]).trajectory_errors
        return {'test_error': float(np.mean(errors)), 'kernel': 'dmp', 'rollout_score': None}
    field = ContractingVectorField(seed=seed, **settings).fit(demos[:4])
    errors = reproduce(FieldSystem(field), demos[4:]).trajectory_errors
    selection = field.fit_report_.get('selection') or {}
    scores = [r['trajectory_error'] for r in selection.get('rollout_scores', [])
              if r['kernel'] == field.kernel_]
    return {'test_error': float(np.mean(errors)), 'kernel': field.kernel_,
            'rollout_score': float(min(scores)) if scores else None}


def _survey_row(task) -> dict:
    shape, seed, protocols = task
    row = {'shape': shape, 'seed': int(seed)}
    for name, settings in protocols.items():
        row[name] = held_out_error(shape, seed, settings)
    # curl-free first: on an exact tie the old rule kept the first of KERNELS.
    fixed = [row[n] for n in ('curl-free', 'Gaussian separable') if n in row]
    if len(fixed) == 2 and all(f['rollout_score'] is not None for f in fixed):
        row[ROLLOUTS_ALONE] = dict(min(fixed, key=lambda f: f['rollout_score']))
    return row


def _fit_candidates_here() -> None:
    """
    Make a survey process fit its stage-2 candidates itself (the same fits and scores).

    The survey's processes already share the CPUs; a worker pool of each one's own would
    oversubscribe them, and a pool inside a pool process has been seen to keep that process
    from exiting at the end of the survey.
    """
    from cvf_ros.learning import selection
    selection.MAX_WORKERS = 1


def run_protocol_survey(shapes=None, seeds=(0, 1), protocols=None, progress=None,
                        jobs: int = 1) -> list:
    """
    Rows ``{'shape', 'seed', protocol name: {'test_error', 'kernel', ...}}`` for every pair.

    ``jobs`` > 1 spreads the (shape, seed) pairs over that many processes; the rows are the
    same and in the same order.
    """
    protocols = PROTOCOLS if protocols is None else protocols
    tasks = [(shape, seed, protocols) for shape in (other_shapes() if shapes is None else shapes)
             for seed in seeds]
    if int(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(max_workers=int(jobs), initializer=_fit_candidates_here)
        results = pool.map(_survey_row, tasks)
    else:
        pool, results = None, map(_survey_row, tasks)
    rows = []
    try:
        for row in results:
            rows.append(row)
            if progress is not None:
                names = [k for k in row if k not in ('shape', 'seed')]
                progress(f'{row["shape"]} seed {row["seed"]}: ' + ', '.join(
                    f'{name} {row[name]["test_error"]:.2f} mm' for name in names))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return rows


def format_protocol_survey(rows: list) -> str:
    """Markdown: one line per shape and seed, then each protocol's summary against the first."""
    if not rows:
        raise ValueError('no survey rows: give at least one shape and one seed')
    # The protocols every row has (the derived one needs both fixed kernels' rollout scores).
    names = [k for k in rows[0] if k not in ('shape', 'seed') and all(k in r for r in rows)]
    lines = ['| shape | seed | ' + ' | '.join(names) + ' |', '|---|---|' + '---|' * len(names)]
    for r in rows:
        lines.append(f'| {r["shape"]} | {r["seed"]} | ' + ' | '.join(
            f'{r[n]["test_error"]:.2f} ({r[n]["kernel"][:2]})' for n in names) + ' |')
    reference = np.array([r[names[0]]['test_error'] for r in rows])
    shapes = np.array([r['shape'] for r in rows])
    lines += ['', '| shape: min-max (median) over seeds | ' + ' | '.join(names) + ' |',
              '|---|' + '---|' * len(names)]
    for shape in dict.fromkeys(shapes):
        cells = []
        for n in names:
            e = np.array([r[n]['test_error'] for r in rows if r['shape'] == shape])
            cells.append(f'{e.min():.2f}-{e.max():.2f} ({np.median(e):.2f})')
        lines.append(f'| {shape} | ' + ' | '.join(cells) + ' |')
    lines += ['', f'| protocol | median mm | mean mm | max mm | better than {names[0]} | '
              f'worse | geometric mean ratio to {names[0]} (95% interval) |',
              '|---|---|---|---|---|---|---|']
    for n in names:
        e = np.array([r[n]['test_error'] for r in rows])
        low, high = ratio_interval(np.log(e / reference), shapes)
        lines.append(f'| {n} | {np.median(e):.2f} | {e.mean():.2f} | {e.max():.2f} | '
                     f'{int(np.sum(e < reference - 1e-9))} of {len(e)} | '
                     f'{int(np.sum(e > reference + 1e-9))} | '
                     f'{np.exp(np.mean(np.log(e / reference))):.3f} ({low:.3f}-{high:.3f}) |')
    return '\n'.join(lines)


def ratio_interval(log_ratios: np.ndarray, groups: np.ndarray, n_boot: int = 2000,
                   seed: int = 0) -> tuple:
    """
    95% bootstrap interval of ``exp(mean(log_ratios))``, resampling whole groups (shapes).

    A shape's seeds share its demonstrations, so they are not independent trials: the
    interval resamples shapes, each with all its rows.
    """
    names = np.unique(groups)
    members = [log_ratios[groups == g] for g in names]
    rng = np.random.default_rng(seed)
    means = [np.mean(np.concatenate([members[i] for i in rng.integers(len(names), size=len(
        names))])) for _ in range(n_boot)]
    low, high = np.percentile(means, [2.5, 97.5])
    return float(np.exp(low)), float(np.exp(high))
