"""Shared fixtures: small synthetic demonstrations that converge to a goal."""

from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.fitting import NormalisedData
import numpy as np
import pytest


def curved_demos(n_dims=2, n_demos=3, n_samples=200, goal=None, scale=1.0, seed=0,
                 duration=2.0):
    """Quadratic Bezier curves from scattered starts to ``goal``, with exact timestamps."""
    rng = np.random.default_rng(seed)
    goal = np.zeros(n_dims) if goal is None else np.asarray(goal, dtype=float)
    base_start = np.zeros(n_dims)
    base_start[0] = 1.0
    base_mid = np.zeros(n_dims)
    base_mid[0], base_mid[-1] = 0.8, 0.6 if n_dims > 1 else 0.5
    demos = []
    for i in range(n_demos):
        start = base_start + 0.08 * rng.normal(size=n_dims)
        mid = base_mid + 0.05 * rng.normal(size=n_dims)
        t = np.linspace(0.0, duration, n_samples)
        s = 0.5 - 0.5 * np.cos(np.pi * t / duration)     # rest to rest
        pos = ((1 - s) ** 2)[:, None] * start + (2 * s * (1 - s))[:, None] * mid
        demos.append(Demonstration(goal + scale * pos, t, name=f'synthetic[{i}]'))
    return demos


def normalised_curves(n_dims: int) -> NormalisedData:
    """``curved_demos`` normalised about their mean end, as a fit sees them."""
    demos = curved_demos(n_dims=n_dims)
    goal = np.mean([d.positions[-1] for d in demos], axis=0)
    return NormalisedData.from_demonstrations(demos, goal)


@pytest.fixture
def demos2d():
    return curved_demos()
