"""The package's layers: learning <- control <- nodes, and the evaluation beside, never below."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGE = ROOT / 'cvf_ros'

# The benchmarks' peers (requirements-benchmarks.txt): a ROS machine's runtime install has none.
BENCHMARK_PEERS = ('movement_primitives', 'dtaidistance', 'pytransform3d')

# A meta-path finder that makes the peers unimportable, as on a runtime install.
BLOCKER = f"""
import importlib.abc, sys
class Blocked(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {BENCHMARK_PEERS!r}:
            raise ModuleNotFoundError(f'No module named {{name!r}} (blocked by the test)')
        return None
sys.meta_path.insert(0, Blocked())
"""


def modules_under(folder: str) -> list:
    """Return the dotted names of the modules in ``cvf_ros/<folder>``."""
    return sorted(f'cvf_ros.{folder}.{p.stem}' for p in (PACKAGE / folder).glob('*.py')
                  if p.stem != '__init__')


def run_python(code: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    return subprocess.run([sys.executable, '-c', BLOCKER + code], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=str(ROOT))


@pytest.mark.parametrize('folder,forbidden', [
    ('learning', ('cvf_ros.control', 'cvf_ros.nodes', 'cvf_ros.evaluation', 'rclpy')),
    ('data', ('cvf_ros.control', 'cvf_ros.nodes', 'cvf_ros.evaluation', 'rclpy')),
    ('control', ('cvf_ros.nodes', 'cvf_ros.evaluation', 'rclpy')),
])
def test_core_layers_import_nothing_above_them(folder, forbidden):
    # Every module of the layer is imported in one process, without the benchmarks' peers.
    code = (f'import sys\nfor m in {modules_under(folder)!r}:\n    __import__(m)\n'
            f'bad = sorted(m for m in sys.modules if m.split(".")[0] == "rclpy" or '
            f'any(m == f or m.startswith(f + ".") for f in {forbidden!r}))\n'
            'print(bad)\nassert not bad, bad\n')
    done = run_python(code)
    assert done.returncode == 0, done.stdout + done.stderr


def test_nodes_never_import_the_evaluation():
    pytest.importorskip('rclpy')
    code = (f'import sys\nfor m in {modules_under("nodes")!r}:\n    __import__(m)\n'
            'bad = sorted(m for m in sys.modules if m.startswith("cvf_ros.evaluation"))\n'
            'assert not bad, bad\n')
    done = run_python(code)
    assert done.returncode == 0, done.stdout + done.stderr


def test_train_and_plot_run_without_the_benchmark_peers(tmp_path):
    # `cvf train` and `cvf plot`, a runtime install's commands, with the peers unimportable.
    model, figure = tmp_path / 'angle.npz', tmp_path / 'angle.png'
    code = ('import sys\nfrom cvf_ros.cli import main\n'
            f'assert main(["train", "--lasa", "Angle", "--out", {str(model)!r}]) == 0\n'
            f'assert main(["plot", {str(model)!r}, "--lasa", "Angle", "--out", '
            f'{str(figure)!r}]) == 0\n'
            f'bad = [m for m in sys.modules if m.split(".")[0] in {BENCHMARK_PEERS!r}]\n'
            'assert not bad, bad\n')
    done = run_python(code, timeout=300.0)
    assert done.returncode == 0, done.stdout + done.stderr
    assert model.stat().st_size > 0 and figure.stat().st_size > 0


def test_the_blocker_blocks():
    # The test above would pass vacuously if the finder let the peers through.
    done = run_python('import dtaidistance\n')
    assert done.returncode != 0 and 'blocked by the test' in done.stderr


def test_package_xml_declares_every_ros_package_the_code_imports():
    import ast
    import xml.etree.ElementTree as ElementTree

    imported = set()
    for path in PACKAGE.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [])
            imported.update(n.split('.')[0] for n in names)
    ros = {m for m in imported if m == 'rclpy' or m.endswith(('_msgs', '_srvs', '_interfaces'))}
    declared = {e.text for e in ElementTree.parse(ROOT / 'package.xml').getroot()
                if e.tag in ('depend', 'exec_depend')}
    assert ros and not ros - declared, f'package.xml lacks {sorted(ros - declared)}'
