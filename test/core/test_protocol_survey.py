"""The held-out check of the defaults: fitting protocols on LASA shapes outside the benchmark."""

import subprocess
import sys

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.benchmark import SHAPES
from cvf_ros.evaluation.protocol_survey import (format_protocol_survey, other_shapes,
                                                PROTOCOL_SETS, PROTOCOLS, ratio_interval,
                                                ROLLOUTS_ALONE, run_protocol_survey)
from cvf_ros.learning.field import ContractingVectorField
import numpy as np
import pytest


def test_other_shapes_are_the_26_outside_the_benchmark():
    shapes = other_shapes()
    assert len(shapes) == 26 and not set(shapes) & set(SHAPES)
    assert 'Multi_Models_1' in shapes and list(PROTOCOLS)[0] == 'default'
    assert all(list(p)[0] == 'default' and p['default'] == {}
               for p in PROTOCOL_SETS.values())


def test_survey_rows_and_summary():
    protocols = {'default': {}, 'all samples, no tube': {'average': False, 'tube_radius': 0.0}}
    rows = run_protocol_survey(['Line'], seeds=[0], protocols=protocols)
    assert [(r['shape'], r['seed']) for r in rows] == [('Line', 0)]
    for name in protocols:
        # Line's test demonstrations are reproduced to a few millimetres (2.0-2.6 measured).
        assert 0.0 < rows[0][name]['test_error'] < 10.0
        assert rows[0][name]['kernel'] in ('curl_free', 'gaussian_separable')
    table = format_protocol_survey(rows)
    assert '| Line | 0 |' in table and '| all samples, no tube |' in table
    errors = [rows[0][n]['test_error'] for n in protocols]
    assert f'| default | {np.median(errors[:1]):.2f} |' in table
    assert '1.000 (1.000-1.000)' in table              # the reference against itself
    e = errors[0]
    assert f'| Line | {e:.2f}-{e:.2f} ({e:.2f}) |' in table     # per shape over its seeds


def test_rollouts_alone_is_the_fixed_kernel_with_the_lower_rollout_score():
    protocols = {name: PROTOCOLS[name] for name in ('Gaussian separable', 'curl-free')}
    serial = run_protocol_survey(['Line'], seeds=[0, 1], protocols=protocols)
    for row in serial:
        fixed = [row['Gaussian separable'], row['curl-free']]
        assert [f['kernel'] for f in fixed] == ['gaussian_separable', 'curl_free']
        assert row[ROLLOUTS_ALONE] == min(fixed, key=lambda f: f['rollout_score'])
        # A fixed kernel's fit is the default's candidate of that kernel (same seed, points):
        # its best rollout score is the default's stage-2 best for that kernel.
        demos = load_lasa('Line')
        default = ContractingVectorField(seed=row['seed']).fit(demos[:4])
        scores = default.fit_report_['selection']['rollout_scores']
        for f in fixed:
            assert f['rollout_score'] == min(r['trajectory_error'] for r in scores
                                             if r['kernel'] == f['kernel'])
    # Two processes give the same rows in the same order.
    assert run_protocol_survey(['Line'], seeds=[0, 1], protocols=protocols, jobs=2) == serial


def test_the_ratio_interval_resamples_whole_shapes():
    groups = np.array(['a', 'a', 'b', 'b'])
    # Every shape has the same mean log ratio: any resample gives it exactly.
    low, high = ratio_interval(np.log([0.5, 2.0, 0.5, 2.0]), groups)
    assert np.isclose(low, 1.0) and np.isclose(high, 1.0)
    low, high = ratio_interval(np.log([0.5, 0.5, 1.0, 1.0]), groups)
    assert np.isclose(low, 0.5) and np.isclose(high, 1.0)


@pytest.mark.parametrize('args,message', [
    (['--seeds', '0,x'], '--seeds must be'), (['--seeds', ','], '--seeds must be'),
    (['--shapes', ','], '--shapes must name'), (['--jobs', '0'], '--jobs must be >= 1'),
    (['--set', 'nosuch'], '--set must be one of defaults, tube')])
def test_bad_seeds_shapes_or_jobs_are_one_clear_line(args, message, tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--protocols',
                           *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr and 'Traceback' not in done.stderr


def test_protocol_flags_without_protocols_are_refused(tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--set', 'tube'],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert 'apply to --protocols only' in done.stderr and 'Traceback' not in done.stderr
