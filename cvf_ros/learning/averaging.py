"""
Phase-aligned averages of demonstrations that repeat one motion.

The paper trains CVF (and the DMP baseline) on "a single trajectory which is the average of the
4 training demonstrations". Averaging is only meaningful when the demonstrations are
repetitions of one motion: ``worst_spread`` measures how far the furthest one strays from the
average, in units of the motion's size, so the estimator can decide (``average='auto'``).
"""

from typing import Optional

import numpy as np


def phase_aligned(demos, n_samples: Optional[int] = None) -> tuple:
    """
    Resample demonstrations at common phases (fraction of each one's duration).

    Parameters
    ----------
    demos
        validated demonstrations of one dimension n.
    n_samples
        samples per demonstration; default the median sample count.

    Returns
    -------
        ``(phase (S,), positions (m, S, n))``.

    """
    if n_samples is None:
        n_samples = int(np.median([d.n_samples for d in demos]))
    if n_samples < 3:
        raise ValueError(f'n_samples must be >= 3, got {n_samples}')
    phase = np.linspace(0.0, 1.0, n_samples)
    resampled = []
    for demo in demos:
        t = demo.times - demo.times[0]
        resampled.append(np.stack([np.interp(phase * demo.duration, t, demo.positions[:, k])
                                   for k in range(demo.n_dims)], axis=1))
    return phase, np.array(resampled)


def average_demonstration(demos, n_samples: Optional[int] = None) -> tuple:
    """Return ``(times (S,), positions (S, n))``: the average, over the mean duration, s."""
    phase, resampled = phase_aligned(demos, n_samples)
    return phase * float(np.mean([d.duration for d in demos])), resampled.mean(axis=0)


def worst_spread(demos, length_scale: float) -> float:
    """Largest RMS distance of a demonstration from the phase-aligned average / length_scale."""
    _, resampled = phase_aligned(demos)
    deviation = np.sqrt(np.mean(np.sum((resampled - resampled.mean(axis=0)) ** 2, axis=2),
                                axis=1))
    return float(deviation.max() / length_scale)
