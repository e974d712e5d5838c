"""
Do the defaults hold beyond the benchmark? Test errors of fitting protocols on other LASA shapes.

The defaults of ``cvf train`` (the demonstrations' average with a contraction tube, the kernel
and bandwidth chosen by rollouts) were measured on the paper's four benchmark shapes, whose
test demonstrations therefore informed them. This survey is their check on data that did not:
the other 26 LASA shapes, demonstrations 0-3 train, 4-6 test (the paper's TestTrajectoryError,
mm), for several seeds, each protocol a set of estimator settings.
``cvf benchmark --protocols`` prints the table.
"""

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.benchmark import SHAPES as BENCHMARK_SHAPES
from cvf_ros.evaluation.convergence_survey import all_shapes
from cvf_ros.evaluation.metrics import FieldSystem, reproduce
from cvf_ros.learning.field import ContractingVectorField
import numpy as np

# name -> estimator settings; the first is the reference the others are compared with.
PROTOCOLS = {
    'default': {},
    'all samples, no tube': {'average': False, 'tube_radius': 0.0},
    'Gaussian separable': {'kernel': 'gaussian_separable'},
}


def other_shapes() -> list:
    """Return the 26 LASA shapes (Multi_Models included) outside the paper's benchmark four."""
    return [s for s in all_shapes() if s not in BENCHMARK_SHAPES]


def held_out_error(shape: str, seed: int, settings: dict) -> dict:
    """Fit ``settings`` on demonstrations 0-3 of ``shape``; test error (mm) on 4-6, kernel."""
    demos = load_lasa(shape)
    field = ContractingVectorField(seed=seed, **settings).fit(demos[:4])
    errors = reproduce(FieldSystem(field), demos[4:]).trajectory_errors
    return {'test_error': float(np.mean(errors)), 'kernel': field.kernel_}


def run_protocol_survey(shapes=None, seeds=(0, 1), protocols=None, progress=None) -> list:
    """Rows ``{'shape', 'seed', protocol name: {'test_error', 'kernel'}}`` for every pair."""
    protocols = PROTOCOLS if protocols is None else protocols
    rows = []
    for shape in (other_shapes() if shapes is None else shapes):
        for seed in seeds:
            row = {'shape': shape, 'seed': int(seed)}
            for name, settings in protocols.items():
                row[name] = held_out_error(shape, seed, settings)
            rows.append(row)
            if progress is not None:
                progress(f'{shape} seed {seed}: ' + ', '.join(
                    f'{name} {row[name]["test_error"]:.2f} mm' for name in protocols))
    return rows


def format_protocol_survey(rows: list) -> str:
    """Markdown: one line per shape and seed, then each protocol's summary against the first."""
    if not rows:
        raise ValueError('no survey rows: give at least one shape and one seed')
    names = [k for k in rows[0] if k not in ('shape', 'seed')]
    lines = ['| shape | seed | ' + ' | '.join(names) + ' |', '|---|---|' + '---|' * len(names)]
    for r in rows:
        lines.append(f'| {r["shape"]} | {r["seed"]} | ' + ' | '.join(
            f'{r[n]["test_error"]:.2f} ({r[n]["kernel"][:2]})' for n in names) + ' |')
    reference = np.array([r[names[0]]['test_error'] for r in rows])
    lines += ['', '| protocol | median mm | mean mm | max mm | better than '
              f'{names[0]} | geometric mean ratio |', '|---|---|---|---|---|---|']
    for n in names:
        e = np.array([r[n]['test_error'] for r in rows])
        lines.append(f'| {n} | {np.median(e):.2f} | {e.mean():.2f} | {e.max():.2f} | '
                     f'{int(np.sum(e < reference - 1e-9))} of {len(e)} | '
                     f'{np.exp(np.mean(np.log(e / reference))):.3f} |')
    return '\n'.join(lines)
