"""
Unit quaternions and rotation vectors, vectorised, in the ROS convention.

Quaternions are ``[x, y, z, w]`` (as in ``geometry_msgs/Quaternion``), Hamilton product, so that
``R(a * b) = R(a) R(b)``. A rotation vector ``r`` (rad) is the axis times the angle in
``[0, pi]``; :func:`log` picks the hemisphere ``w >= 0``, so ``q`` and ``-q`` (the same rotation)
give the same ``r``. Angular velocities are in the world (fixed) frame, rad/s: a body turning at
``omega`` has ``q(t + dt) = exp(omega dt) * q(t)``.

Every function takes arrays of shape ``(..., 4)`` or ``(..., 3)`` and broadcasts.
"""

import math
from typing import Optional

import numpy as np

# A quaternion whose norm is off 1 by more than this is not an orientation a sensor or a
# planner produced (a unit mix-up, garbage, an unset field); within it, rounding of a
# serialised message, which is renormalised.
UNIT_TOLERANCE = 1e-2
# Below this angle (rad) the series forms are used: the closed forms divide by the angle.
SMALL_ANGLE = 1e-6


def quaternion_rejection(q) -> Optional[str]:
    """Return why ``q`` (4,) ``[x, y, z, w]`` is not a unit quaternion, or None if it is one."""
    values = [float(v) for v in q]
    if len(values) != 4:
        return f'a quaternion has 4 components, got {len(values)}'
    if not all(map(math.isfinite, values)):
        return f'the orientation {values} is not finite'
    norm = math.sqrt(sum(v * v for v in values))
    if norm < 1e-3:
        return (f'the orientation quaternion {values} has zero norm (unset orientation? use '
                'w = 1 for identity)')
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        return (f'the orientation quaternion {values} has norm {norm:.6g}, not 1 (within '
                f'{UNIT_TOLERANCE:g}): not a rotation')
    return None


def check_quaternions(q, what: str = 'orientation') -> np.ndarray:
    """
    Validate quaternions and return them renormalised.

    :param q: (..., 4) ``[x, y, z, w]``.
    :param what: names the input in the error message.
    :raises ValueError: a quaternion that is not finite, has zero norm or is not unit within
        :data:`UNIT_TOLERANCE`, naming the first such one.
    """
    q = np.array(q, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f'{what}: quaternions have shape (..., 4), got {q.shape}')
    flat = q.reshape(-1, 4)
    norm = np.linalg.norm(flat, axis=1)
    bad = np.flatnonzero(~(np.isfinite(flat).all(axis=1) & (np.abs(norm - 1.0) <= UNIT_TOLERANCE)))
    if bad.size:
        i = int(bad[0])
        index = f' {i}' if flat.shape[0] > 1 else ''
        raise ValueError(f'{what}{index}: {quaternion_rejection(flat[i])}')
    return (flat / norm[:, None]).reshape(q.shape)


def multiply(a, b) -> np.ndarray:
    """Return the Hamilton product ``a * b`` of (..., 4) quaternions."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def conjugate(q) -> np.ndarray:
    """Return the conjugate quaternions (the inverse of a unit quaternion), (..., 4)."""
    q = np.array(q, dtype=float)
    q[..., :3] *= -1.0
    return q


def log(q) -> np.ndarray:
    """Return the rotation vector (..., 3), rad, of unit quaternions (..., 4); angle in [0, pi]."""
    q = np.asarray(q, dtype=float)
    v, w = q[..., :3], q[..., 3]
    sign = np.where(w < 0.0, -1.0, 1.0)   # the hemisphere w >= 0: q and -q alike
    v, w = v * sign[..., None], w * sign
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    with np.errstate(divide='ignore', invalid='ignore'):
        factor = np.where(s > SMALL_ANGLE, angle / np.where(s > 0, s, 1.0),
                          2.0 / np.where(w > 0, w, 1.0))
    return v * factor[..., None]


def exp(r) -> np.ndarray:
    """Return the unit quaternions (..., 4) of rotation vectors (..., 3), rad."""
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    with np.errstate(divide='ignore', invalid='ignore'):
        factor = np.where(angle > SMALL_ANGLE, np.sin(half) / np.where(angle > 0, angle, 1.0),
                          0.5 - angle ** 2 / 48.0)
    return np.concatenate([r * factor[..., None], np.cos(half)[..., None]], axis=-1)


def angle_between(a, b) -> np.ndarray:
    """Return the rotation angle (rad, in [0, pi]) between unit quaternions ``a`` and ``b``."""
    dot = np.abs(np.sum(np.asarray(a, dtype=float) * np.asarray(b, dtype=float), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def _hat(r: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(r, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


def left_jacobian(r) -> np.ndarray:
    """
    Return the left Jacobian of SO(3) at rotation vectors ``r`` (..., 3): (..., 3, 3).

    For ``R(t) = exp(r(t)) R0`` the world-frame angular velocity is ``left_jacobian(r) dr/dt``.
    """
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)[..., None, None]
    small = angle < 1e-4
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 0.5 - angle ** 2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    b = np.where(small, 1.0 / 6.0 - angle ** 2 / 120.0, (safe - np.sin(safe)) / safe ** 3)
    hat = _hat(r)
    return np.eye(3) + a * hat + b * (hat @ hat)


def integrate(q, omega, dt: float) -> np.ndarray:
    """Return ``q`` (4,) turned at world-frame ``omega`` (3,) rad/s for ``dt`` s, renormalised."""
    turned = multiply(exp(np.asarray(omega, dtype=float) * dt), q)
    return turned / np.linalg.norm(turned, axis=-1, keepdims=True)


def mean_orientation(q, iterations: int = 20) -> np.ndarray:
    """
    Return the mean rotation (4,) of unit quaternions (N, 4), hemisphere w >= 0.

    It is the Karcher mean: the mean of the logarithms relative to it is zero (the inputs'
    hemispheres need not agree).
    """
    q = check_quaternions(np.atleast_2d(q))
    mean = q[0]
    for _ in range(iterations):
        step = np.mean(log(multiply(q, conjugate(mean))), axis=0)
        mean = multiply(exp(step), mean)
        mean /= np.linalg.norm(mean)
        if np.linalg.norm(step) < 1e-13:
            break
    return mean if mean[3] >= 0.0 else -mean
