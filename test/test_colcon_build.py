"""A real `colcon build --packages-select cvf_ros` into a temporary workspace, then run it."""

import os
import shutil
import subprocess
import sys

from geometry_msgs.msg import PoseStamped
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, 'test', 'ros'))

from ros_harness import TestBed  # noqa: E402

# Not part of the package: the venv, VCS data, build products of earlier builds.
IGNORE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'out',
                                '__pycache__', '*.egg-info', '.pytest_cache', '.hypothesis',
                                '.benchmarks')


def colcon() -> str:
    path = os.path.join(os.path.dirname(sys.executable), 'colcon')
    if not os.path.exists(path):
        pytest.fail(f'colcon is not installed next to {sys.executable} (requirements-dev.txt)')
    return path


@pytest.mark.ros
@pytest.mark.slow
def test_colcon_build_installs_and_runs(tmp_path):
    source = tmp_path / 'src' / 'cvf_ros'
    shutil.copytree(REPO, source, ignore=IGNORE)
    result = subprocess.run(
        [colcon(), 'build', '--packages-select', 'cvf_ros', '--base-paths', str(tmp_path / 'src'),
         '--build-base', str(tmp_path / 'build'), '--install-base', str(tmp_path / 'install')],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'Finished <<< cvf_ros' in result.stdout, result.stdout

    prefix = tmp_path / 'install' / 'cvf_ros'
    for executable in ('trainer_node', 'policy_node', 'sim_node'):
        path = prefix / 'lib' / 'cvf_ros' / executable
        assert path.is_file() and os.access(path, os.X_OK), f'{path} missing or not executable'
    assert (prefix / 'share' / 'cvf_ros' / 'package.xml').is_file()
    configs = sorted(p.name for p in (prefix / 'share' / 'cvf_ros' / 'config').glob('*.yaml'))
    assert configs == ['policy_node.yaml', 'sim_node.yaml', 'trainer_node.yaml']
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'cvf_ros'
            ).is_file()

    # The installed copy, not the source tree, is what runs (PYTHONPATH before the venv's
    # editable install; cwd outside the repository).
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / (
        'site-packages')
    env = {'PYTHONPATH': str(site)}
    probe = subprocess.run(
        [sys.executable, '-c', 'import cvf_ros.nodes.sim_node as m; print(m.__file__)'],
        env={**os.environ, **env}, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.strip().startswith(str(site)), probe.stdout

    bed = TestBed(str(tmp_path))
    try:
        poses = bed.collect(PoseStamped, 'pose')
        process = bed.start('sim_node', argv=[str(prefix / 'lib' / 'cvf_ros' / 'sim_node')],
                            env=env, ros_args=['--params-file', str(
                                prefix / 'share' / 'cvf_ros' / 'config' / 'sim_node.yaml')],
                            initial_position=[0.5, -0.25])
        bed.wait_for(lambda: len(poses) > 20, 30.0, 'poses from the installed sim_node')
        last = poses[-1][1].pose.position
        assert (last.x, last.y, last.z) == (0.5, -0.25, 0.0)
        assert process.alive()
    finally:
        codes = bed.close()
        print(bed.logs())
    assert codes == {'sim_node_0': 0}, 'the installed sim_node did not stop cleanly on SIGINT'
