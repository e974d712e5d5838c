"""
Names of the axes a field is learned on, shared by the bag reader and the nodes.

:func:`check_dims` is for code that handles positions only; ``dims`` with the orientation axes
``rx, ry, rz`` (:mod:`cvf_ros.learning.pose_space`) pass :func:`dims_rejection`.
"""

from typing import Sequence, Tuple

AXES = ('x', 'y', 'z')


def check_dims(dims) -> Tuple[int, ...]:
    """
    Validate axis names and return their indices into ``(x, y, z)``.

    :param dims: non-empty sequence of distinct names from ``('x', 'y', 'z')``, or a
        comma-separated string such as ``'x,y'``.
    :returns: tuple of ints, e.g. ``('x', 'z') -> (0, 2)``.
    """
    if isinstance(dims, str):
        dims = [d.strip() for d in dims.split(',') if d.strip()]
    dims = [str(d) for d in dims]
    if not dims:
        raise ValueError('dims is empty: name at least one axis out of x, y, z')
    bad = [d for d in dims if d not in AXES]
    if bad:
        raise ValueError(f'dims {dims}: unknown axis {bad[0]!r}, expected names out of x, y, z')
    if len(set(dims)) != len(dims):
        raise ValueError(f'dims {dims}: an axis is named twice')
    return tuple(AXES.index(d) for d in dims)


def dims_rejection(value: Sequence[str], _pending=None):
    """Return why ``value`` is not a valid ``dims`` parameter, or None (a parameter check)."""
    from cvf_ros.learning.pose_space import split_dims
    try:
        split_dims(value)
    except ValueError as error:
        return str(error)
    return None
