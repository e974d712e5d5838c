"""ament_flake8 over the package (ROS 2 style: line length 99, single quotes, docstrings)."""

import os

from ament_flake8.main import main_with_errors
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = [os.path.join(REPO, p) for p in ('cvf_ros', 'test', 'setup.py')]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=PATHS)
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)
