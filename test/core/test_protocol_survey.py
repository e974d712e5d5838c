"""The held-out check of the defaults: fitting protocols on LASA shapes outside the benchmark."""

import subprocess
import sys

from cvf_ros.evaluation.benchmark import SHAPES
from cvf_ros.evaluation.protocol_survey import (format_protocol_survey, other_shapes,
                                                PROTOCOLS, run_protocol_survey)
import numpy as np
import pytest


def test_other_shapes_are_the_26_outside_the_benchmark():
    shapes = other_shapes()
    assert len(shapes) == 26 and not set(shapes) & set(SHAPES)
    assert 'Multi_Models_1' in shapes and list(PROTOCOLS)[0] == 'default'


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


@pytest.mark.parametrize('args', [['--seeds', '0,x'], ['--seeds', ','], ['--shapes', ',']])
def test_bad_seeds_or_shapes_are_one_clear_line(args, tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--protocols',
                           *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert '--seeds must be' in done.stderr and 'Traceback' not in done.stderr
