"""Fixtures of the DDS tests: a test bed with its own ROS domain and node processes."""

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from ros_harness import TestBed  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line('markers', 'ros: talks to node processes over DDS (slow)')


@pytest.fixture
def bed(tmp_path):
    """Yield a TestBed; at teardown every node must exit cleanly (code 0) on SIGINT."""
    test_bed = TestBed(str(tmp_path))
    try:
        yield test_bed
    finally:
        # Captured output: pytest shows it only when the test fails.
        codes = test_bed.close()
        print(test_bed.logs())
    unclean = {name: code for name, code in codes.items() if code != 0}
    assert not unclean, f'nodes did not shut down cleanly on SIGINT (exit codes): {unclean}'
