"""Plain `cvf train` on the paper's four LASA shapes, and the command line end to end."""

import subprocess
import sys

from cvf_ros import ContractingVectorField
from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.metrics import FieldSystem, goal_reaching
import numpy as np
import pytest


@pytest.mark.slow
@pytest.mark.parametrize('shape', ['Angle', 'CShape', 'GShape', 'JShape_2'])
def test_default_field_brings_every_demonstration_start_to_the_goal(shape):
    demos = load_lasa(shape)
    field = ContractingVectorField().fit(demos[:4])
    results = goal_reaching(FieldSystem(field), demos, np.zeros(2), goal_radius=1.0)
    assert [r.reached for r in results] == [True] * 7
    # The learned goal is the mean end point: LASA's origin to within a millimetre.
    assert np.linalg.norm(field.goal_) < 1.0


def run_cvf(*args):
    return subprocess.run([sys.executable, '-m', 'cvf_ros.cli', *args], capture_output=True,
                          text=True, timeout=300)


def test_cli_train_then_plot(tmp_path):
    model = tmp_path / 'angle.npz'
    done = run_cvf('train', '--lasa', 'Angle', '--demos', '0,1,2,3', '--out', str(model))
    assert done.returncode == 0, done.stderr
    assert 'status solved' in done.stdout
    field = ContractingVectorField.load(str(model))
    assert field.fit_report_['n_demonstrations'] == 4
    figure = tmp_path / 'angle.png'
    done = run_cvf('plot', str(model), '--lasa', 'Angle', '--out', str(figure))
    assert done.returncode == 0, done.stderr
    assert figure.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('args,message', [
    (['train', '--lasa', 'NoSuchShape', '--out', 'x.npz'], 'NoSuchShape'),
    (['train', '--lasa', 'Angle', '--demos', '0,9', '--out', 'x.npz'], 'out of range'),
    (['train', '--lasa', 'Angle', '--bandwidth', '-1', '--out', 'x.npz'], 'bandwidth must be'),
    (['train', '--out', 'x.npz'], 'give --lasa'),
    (['plot', 'missing.npz', '--lasa', 'Angle', '--out', 'x.png'], 'no model file'),
])
def test_cli_bad_input_is_one_clear_line(args, message, tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', *args], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr and 'Traceback' not in done.stderr
