"""Plain `cvf train` on the paper's four LASA shapes, and the command line end to end."""

import subprocess
import sys

from cvf_ros import ContractingVectorField
from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.metrics import FieldSystem, goal_reaching, grid_rollouts, reproduce
import numpy as np
import pytest


# The target: test trajectory error (demos 4-6) within 10% of the paper's better CVF.
PAPER_BETTER_CVF_MM = {'Angle': 3.19, 'CShape': 8.13, 'GShape': 5.82, 'JShape_2': 4.89}
# Shapes known to miss it (reported as expected failures; one that meets it fails the test):
# GShape, whose bandwidth the selection takes at 0.2 (docs/learning.md, what is still missed).
TARGET_MISSES = {'GShape'}


def mean_test_error(field, demos):
    return float(np.mean(reproduce(FieldSystem(field), demos).trajectory_errors))


@pytest.mark.slow
@pytest.mark.parametrize('shape', list(PAPER_BETTER_CVF_MM))
def test_default_field_reaches_the_goal_and_the_papers_test_error(shape):
    demos = load_lasa(shape)
    field = ContractingVectorField().fit(demos[:4])
    results = goal_reaching(FieldSystem(field), demos, np.zeros(2), goal_radius=1.0)
    assert [r.reached for r in results] == [True] * 7
    # The learned field alone (no closed loop) takes every start of the paper's 4x4 grid home.
    grid = grid_rollouts(FieldSystem(field), demos, np.zeros(2), goal_radius=1.0)
    assert [r.reached for r in grid] == [True] * 16
    # The learned goal is the mean end point: LASA's origin to within a millimetre.
    assert np.linalg.norm(field.goal_) < 1.0
    error = mean_test_error(field, demos[4:])
    print(f'{shape}: test trajectory error {error:.2f} mm')
    within = error <= 1.1 * PAPER_BETTER_CVF_MM[shape]
    if shape in TARGET_MISSES:
        # A known miss stays visible: reported as expected to fail, and once it is met the
        # test fails until the shape is taken off the list.
        assert not within, f'{shape} now meets the target: take it off TARGET_MISSES'
        pytest.xfail(f'{error:.2f} mm, over 1.1x the paper ({PAPER_BETTER_CVF_MM[shape]} mm)')
    assert within


@pytest.mark.slow
@pytest.mark.parametrize('shape', list(PAPER_BETTER_CVF_MM))
def test_test_error_does_not_hinge_on_the_random_draw(shape):
    # The seed draws the random features and the contraction points. Fitted to the
    # demonstrations' average without the contraction tube, the test error depended on it:
    # Angle 3.2-11.8 mm, CShape 7.5-34.9 over 8 seeds; with the tube (the default) 2.9-3.3
    # and 7.8-10.1. Every draw must stay within twice the paper's figure.
    demos = load_lasa(shape)
    errors = [mean_test_error(ContractingVectorField(seed=seed).fit(demos[:4]), demos[4:])
              for seed in range(4)]
    print(f'{shape}: test trajectory errors over seeds 0-3: {np.round(errors, 2)} mm')
    assert max(errors) <= 2.0 * PAPER_BETTER_CVF_MM[shape]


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
    # No suffix: matplotlib writes a .png, and the line says so.
    done = run_cvf('plot', str(model), '--lasa', 'Angle', '--out', str(tmp_path / 'bare'))
    assert done.returncode == 0 and f'wrote {tmp_path / "bare.png"}' in done.stderr, done.stderr
    assert (tmp_path / 'bare.png').exists()


@pytest.mark.parametrize('args,message', [
    (['train', '--lasa', 'NoSuchShape', '--out', 'x.npz'], 'NoSuchShape'),
    (['train', '--lasa', 'Angle', '--demos', '0,9', '--out', 'x.npz'], 'out of range'),
    (['train', '--lasa', 'Angle', '--bandwidth', '-1', '--out', 'x.npz'], 'bandwidth must be'),
    (['train', '--out', 'x.npz'], 'give --lasa'),
    (['plot', 'missing.npz', '--lasa', 'Angle', '--out', 'x.png'], 'no model file'),
    (['train', '--lasa', 'Angle', '--bag', 'b', '--topic', '/t', '--out', 'x.npz'], 'not both'),
    (['train', '--lasa', 'Angle', '--dims', 'x,y,z', '--out', 'x.npz'], '--dims picks'),
    (['train', '--lasa', 'Angle', '--demos', '', '--out', 'x.npz'], 'comma-separated'),
    (['train', '--lasa', 'Angle', '--demos', '0,,1', '--out', 'x.npz'], 'comma-separated'),
    (['train', '--lasa', 'Angle', '--demos', '0,1,0', '--out', 'x.npz'], 'twice'),
    (['train', '--lasa', 'Angle', '--out', '.'], 'is a directory'),
])
def test_cli_bad_input_is_one_clear_line(args, message, tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', *args], capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr and 'Traceback' not in done.stderr
