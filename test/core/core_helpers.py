"""
Small synthetic demonstrations and checks shared by the core tests (``import core_helpers``).

A module of its own rather than the conftest: ``from conftest import ...`` resolves to
whichever conftest was imported last, the DDS tests' when both folders are collected.
"""

from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.fitting import NormalisedData
import numpy as np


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


def turned_on_the_3d_motion(demos, flat_demos, down) -> np.ndarray:
    """
    Assert pose demonstrations keep their 3-D ones' positions and stamps and end at ``down``.

    Returns each one's angle (deg) from ``down`` at its start; asserts that the last one (the
    held-out) starts further from the training starts' mean orientation than any of them.
    """
    from cvf_ros.learning import rotations

    turned = []
    for demo, flat in zip(demos, flat_demos):
        assert np.array_equal(demo.positions, flat.positions)
        assert np.array_equal(demo.times, flat.times)
        # Ends at the tool pointing down, within the noise.
        assert np.degrees(rotations.angle_between(demo.orientations[-1], down)) < 1.0
        turned.append(np.degrees(rotations.angle_between(demo.orientations[0], down)))
    train, held_out = demos[:-1], demos[-1]
    mean_start = rotations.mean_orientation(np.array([d.orientations[0] for d in train]))
    spread = [rotations.angle_between(d.orientations[0], mean_start) for d in train]
    assert rotations.angle_between(held_out.orientations[0], mean_start) > max(spread)
    return np.array(turned)
