"""The speed benchmark's table renders every figure, the control loop included, from its JSON."""

import json
from pathlib import Path

from cvf_ros.evaluation.speed import format_table

RESULTS = Path(__file__).resolve().parents[2] / 'docs' / 'speed.json'


def test_table_from_the_committed_run():
    results = json.loads(RESULTS.read_text())
    table = format_table(results)
    for row in ('| LASA fit, SCS (default: the average, tube) |', '| LASA fit of all samples',
                '| selection with the kept fit', '| one state |',
                '| batch', '| LASA rollout |', '| control loop, policy_node at 1000 Hz'):
        assert row in table, row
    assert table.count('\n| 4 | ') == 5        # the D sweep at n = 4, D = 100..500
    without_loop = dict(results, control_loop=None)     # rclpy missing: no row, no error
    assert '| control loop' not in format_table(without_loop)
