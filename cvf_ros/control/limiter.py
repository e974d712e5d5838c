"""
The velocity limiter: a speed clamp that keeps the direction, and a per-tick acceleration ramp.

Vectors are (n,) velocities in the pose's unit per second (m/s for a robot). The functions use
``math.hypot`` on the components rather than numpy reductions: they run every tick of the
command loop, where a few microseconds per call matter.
"""

import math
from typing import Optional

import numpy as np


def clamp(velocity: np.ndarray, max_speed: float) -> np.ndarray:
    """Return ``velocity`` (n,) scaled down to ``max_speed`` if it is faster, direction kept."""
    speed = math.hypot(*velocity)
    if speed > max_speed:
        return velocity * (max_speed / speed)
    return velocity


def ramp(command: np.ndarray, target: Optional[np.ndarray], max_change: float) -> np.ndarray:
    """
    Move ``command`` (n,) towards ``target`` (n,) by at most ``max_change``.

    :param command: (n,) the velocity commanded last tick.
    :param target: (n,) the wanted velocity, or None for zero.
    :param max_change: the largest change of one tick (max acceleration / rate), unit per s.
    :returns: (n,) the new command.
    """
    change = -command if target is None else target - command
    size = math.hypot(*change)
    if size > max_change:
        change = change * (max_change / size)
    return command + change


class VelocityLimiter:
    """
    The command of a velocity loop, changed only within a speed and an acceleration limit.

    Every tick goes through :meth:`step`, whatever the target's origin (a model swap, a goal
    change, stopping): the command never jumps. Used by one thread (the command loop).

    :param n: number of velocity components.
    """

    def __init__(self, n: int):
        self._command = np.zeros(int(n))

    @property
    def command(self) -> np.ndarray:
        """Return the current command, (n,)."""
        return self._command

    def step(self, target: Optional[np.ndarray], max_speed: float,
             max_change: float) -> np.ndarray:
        """
        Advance one tick towards ``target`` and return the new command (n,).

        :param target: (n,) wanted velocity (clamped to ``max_speed`` first), or None for zero.
        :param max_speed: speed limit, unit per s.
        :param max_change: largest change this tick (max acceleration / rate), unit per s.
        """
        if target is not None:
            target = clamp(target, max_speed)
        # The ramp alone keeps the speed limit, except right after the limit was lowered at run
        # time: the speed limit wins then (as ros2_control's speed limiter does).
        self._command = clamp(ramp(self._command, target, max_change), max_speed)
        return self._command
