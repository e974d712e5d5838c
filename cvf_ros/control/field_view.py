"""
The field near the robot, sampled for display: a small grid of states and their velocities.

The grid is centred on the robot's position, spans ``VIEW_HALF_WIDTH`` length scales of the
model on each axis with ``VIEW_POINTS`` points per axis (25 arrows in 2-D, 125 in 3-D), and is
redrawn only when the model or goal changed or the robot moved more than half a grid spacing
(:class:`ViewChange`), so a latched marker topic is republished on change, not every tick.
"""

from typing import Optional, Tuple

import numpy as np

VIEW_HALF_WIDTH = 0.25      # length scales of the model
VIEW_POINTS = 5             # per axis


def field_grid(field, centre: np.ndarray,
               axes: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray, float]:
    """
    Sample ``field`` on the grid around ``centre`` (n,).

    :param axes: grid over the first ``axes`` components only (the others stay at
        ``centre``'s: e.g. the position part of a pose field); None: all of them.

    :returns: ``(points (K, n), velocities (K, n) unit/s, spacing)``, the spacing in the
        position unit; non-finite velocities are returned as zeros.
    """
    centre = np.asarray(centre, dtype=float).reshape(-1)
    half = VIEW_HALF_WIDTH * float(getattr(field, 'length_scale_', 1.0))
    axis = np.linspace(-half, half, VIEW_POINTS)
    k = centre.shape[0] if axes is None else int(axes)
    offsets = np.stack(np.meshgrid(*[axis] * k, indexing='ij'), axis=-1).reshape(-1, k)
    points = np.tile(centre, (offsets.shape[0], 1))
    points[:, :k] += offsets
    velocities = np.asarray(field(points), dtype=float).reshape(points.shape)
    velocities[~np.isfinite(velocities).all(axis=1)] = 0.0
    return points, velocities, 2.0 * half / (VIEW_POINTS - 1)


class ViewChange:
    """Tells whether the view must be redrawn: a new model or goal, or the robot moved."""

    def __init__(self):
        self._last: Optional[tuple] = None

    def due(self, model, centre: np.ndarray) -> bool:
        """Return True (and remember it) when the view of ``model`` at ``centre`` is due."""
        centre = np.asarray(centre, dtype=float).reshape(-1)
        last = self._last
        if last is not None and last[0] is model:
            scale = float(getattr(model.field, 'length_scale_', 1.0))
            spacing = 2.0 * VIEW_HALF_WIDTH * scale / (VIEW_POINTS - 1)
            if float(np.linalg.norm(centre - last[1])) <= 0.5 * spacing:
                return False
        self._last = (model, centre)
        return True
