"""ament_pep257 over the package (docstring conventions of ROS 2)."""

import os

from ament_pep257.main import main
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = [os.path.join(REPO, p) for p in ('cvf_ros', 'test', 'setup.py')]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=PATHS)
    assert rc == 0, 'Found code style errors / warnings'
