"""
Names of the axes a field is learned on, shared by the bag reader and the nodes.

:func:`check_dims` is for code that handles positions only; ``dims`` with the orientation axes
``rx, ry, rz`` (:mod:`cvf_ros.learning.pose_space`) pass :func:`dims_rejection`.
"""

from typing import Sequence, Tuple

AXES = ('x', 'y', 'z')


def check_dims(dims) -> Tuple[int, ...]:
    """
    Validate position-only axis names and return their indices into ``(x, y, z)``.

    :param dims: non-empty sequence of distinct names from ``('x', 'y', 'z')``, or a
        comma-separated string such as ``'x,y'``.
    :returns: tuple of ints, e.g. ``('x', 'z') -> (0, 2)``.
    :raises ValueError: invalid names (as ``pose_space.split_dims``) or orientation axes,
        which code handling positions only cannot take.
    """
    from cvf_ros.learning.pose_space import split_dims
    index, orientation = split_dims(dims)
    if orientation:
        raise ValueError(f'dims {dims}: only position axes (x, y, z) are taken here')
    return index


def dims_rejection(value: Sequence[str], _pending=None):
    """Return why ``value`` is not a valid ``dims`` parameter, or None (a parameter check)."""
    from cvf_ros.learning.pose_space import split_dims
    try:
        split_dims(value)
    except ValueError as error:
        return str(error)
    return None
