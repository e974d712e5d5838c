"""
Displaced copies of the fitted demonstrations: how a start off them joins them.

The demonstrations show the motion from a few starts; elsewhere the fitted field is whatever
the kernel extends, and the contraction LMIs (imposed only in a thin tube around the fitted
curve) pull a start off it straight onto it. A motion shown from another start usually keeps
its offset at first and lets it fade as the motion goes on, arriving at the same goal (a
DMP's transformation system does the same). So copies of each fitted demonstration, displaced
at its start across its initial direction by ``OFFSET`` (both ways, along every normal),
the displacement fading with the progress along the path as ``1 - m(u)`` (``m`` the
minimum-jerk polynomial, ``u`` the fraction of the path's length), join the least squares
at a small total weight (``displaced_copies`` of the estimator, 0.1 of the fitted samples'
weight by default). They are a prior on how starts off the demonstrations converge onto
them, not data: stage 1 of the selection validates on the demonstrations alone, and the
reported fit error is the fitted samples'. Still one convex program: they change only its
quadratic term.

Lengths are normalised (``field.py``): ``(x - goal) / length_scale``, velocities per
``time_scale``.
"""

from typing import Optional, Sequence

import numpy as np

OFFSET = 0.15          # displacement at the start, normalised length (also stage 2's starts)
STRIDE = 4             # every STRIDE-th sample is copied: the copies are smooth


def start_normals(positions: np.ndarray) -> Optional[np.ndarray]:
    """
    Return (n, n - 1) unit normals to a path's initial heading; None if none.

    Every direction across the heading, so in a pose state the height and the orientation are
    displaced too, not only the first two axes.

    The heading is from the first sample to the first one 2 % of the path's extent away from
    it (noise and an initial rest do not set it). None in 1-D or for a path that never moves.
    """
    n = positions.shape[1]
    steps = np.linalg.norm(positions - positions[0], axis=1)
    moved = np.flatnonzero(steps > 0.02 * max(float(steps.max()), 1e-300))
    if len(moved) == 0 or n < 2:
        return None
    heading = (positions[moved[0]] - positions[0]) / steps[moved[0]]
    return np.linalg.qr(np.column_stack([heading, np.eye(n)]))[0][:, 1:n]


def fading(u: np.ndarray) -> tuple:
    """Return ``(w, dw/du)`` with ``w = 1 - (10 u^3 - 15 u^4 + 6 u^5)``: 1 at u = 0, 0 at 1."""
    u = np.clip(u, 0.0, 1.0)
    return 1.0 - u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u), -30.0 * u * u * (1.0 - u) ** 2


def displaced_copies(positions: np.ndarray, velocities: np.ndarray, slices: Sequence[slice],
                     weight: float, offset: float = OFFSET, stride: int = STRIDE) -> tuple:
    """
    Return ``(positions (K, n), velocities (K, n), weights (K,))`` of the displaced copies.

    Parameters
    ----------
    positions, velocities
        (N, n) the fitted samples, normalised.
    slices
        one slice of those arrays per demonstration.
    weight
        the copies' total least-squares weight, as a fraction of the N samples' (each sample
        weighs 1).
    offset, stride
        the displacement at the start (normalised length) and the sampling stride.

    A copy of samples ``x(u)``, ``v(u)`` is ``x + w(u) d`` with velocity ``v + w'(u) |v| / L d``
    (``du/dt = |v| / L``, L the path's length). Empty arrays when no slice has a normal.

    """
    n = positions.shape[1]
    xs, vs = [], []
    for piece in slices:
        x, v = positions[piece], velocities[piece]
        normals = start_normals(x)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))])
        if normals is None or arc[-1] <= 0:
            continue
        w, dw = fading(arc / arc[-1])
        rate = dw * np.linalg.norm(v, axis=1) / arc[-1]                      # dw/dt
        keep = np.arange(0, len(x), max(int(stride), 1))
        for normal in normals.T:
            for sign in (1.0, -1.0):
                d = sign * offset * normal
                xs.append(x[keep] + w[keep, None] * d)
                vs.append(v[keep] + rate[keep, None] * d)
    if not xs:
        return np.zeros((0, n)), np.zeros((0, n)), np.zeros(0)
    xs, vs = np.vstack(xs), np.vstack(vs)
    return xs, vs, np.full(len(xs), float(weight) * len(positions) / len(xs))
