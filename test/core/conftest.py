"""Shared fixtures: small synthetic demonstrations that converge to a goal."""

# pytest puts this folder on sys.path before it imports this file (its 'prepend' mode).
from core_helpers import curved_demos
import pytest


@pytest.fixture
def demos2d():
    return curved_demos()
