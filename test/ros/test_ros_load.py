"""
Load test: policy_node at 1 kHz with a 10 kHz pose flood and retrains in another process.

Runs the control-loop benchmark (``python -m cvf_ros.evaluation.loop_benchmark --flood-hz 10000``,
ten times a 1 kHz robot's pose rate) for a few seconds and prints its figures. This machine has
2 shared cores, so the asserts are only a generous floor (the figures themselves are the
benchmark's output, not a timed assert).
"""

import json
import sys

import pytest

pytestmark = pytest.mark.ros

DURATION_S = 6.0


def test_policy_at_1_khz_under_pose_flood_and_retrain(bed, tmp_path):
    out = tmp_path / 'figures.json'
    bench = bed.start('loop_benchmark', argv=[
        sys.executable, '-m', 'cvf_ros.evaluation.loop_benchmark', '--duration', str(DURATION_S),
        '--flood-hz', '10000', '--probe', '0', '--json', str(out)])
    bed.wait_for(lambda: bench.proc.poll() is not None, 180.0, 'the benchmark to finish')
    print(bench.output())
    assert bench.proc.returncode == 0
    figures = json.loads(out.read_text())
    assert figures['finite']
    assert figures['retrain_busy_fraction'] >= 0.5, 'no retrain ran during the measurement'
    assert figures['retrains_failed'] == 0
    assert figures['flood_achieved_hz'] >= 5000.0, 'the pose flood was not a flood'
    assert figures['achieved_rate_hz'] >= 500.0       # floor: half the asked 1000 Hz
    assert figures['commands'] >= 0.5 * 1000.0 * (DURATION_S - 1.5)
    assert figures['matched_commands'] >= 100, 'commands could not be matched to their poses'
