"""
One tick of the velocity policy: from the latest pose to the limited velocity command.

:class:`PolicyController` is everything the policy node's command thread computes, with no
ROS: whether to command at all (a model, enabled, a fresh pose, not yet at the goal), the
closed loop's velocity (:mod:`~cvf_ros.control.closed_loop`), and the limiter
(:mod:`~cvf_ros.control.limiter`). Whatever happens (a model swap, a goal change, stopping, a
stale pose, a field that fails) the command goes through the same ramp, to zero when there is
nothing to command.
"""

from dataclasses import dataclass
import math
from typing import Callable, Optional

from cvf_ros.control.admission import ModelSlot
from cvf_ros.control.limiter import VelocityLimiter
import numpy as np


@dataclass(frozen=True)
class Limits:
    """
    The run-time tunable settings of a tick, swapped as one reference.

    :param rate_hz: ticks per second.
    :param max_speed: speed limit of the command, unit per s (direction kept).
    :param max_accel: limit on the change of the command, unit per s^2 (applied per tick).
    :param pose_timeout: a pose older than this (s) is stale: the command ramps to zero.
    :param goal_tolerance: within this distance of the attractor the command ramps to zero.
    """

    rate_hz: float
    max_speed: float
    max_accel: float
    pose_timeout: float = math.inf
    goal_tolerance: float = 0.0

    @property
    def max_change(self) -> float:
        """Return the largest change of the command in one tick, unit per s."""
        return self.max_accel / self.rate_hz


class PolicyController:
    """
    The command of each tick from the latest pose; see the module docstring.

    :meth:`command` is called by one thread (the command loop); :attr:`limits` and
    :attr:`enabled` are single references other threads may replace at any time, and the
    models are swapped through :attr:`models`.

    :param models: the slot holding the admitted model.
    :param limits: the initial :class:`Limits`.
    :param report: called with a message when the field fails at a pose (the caller
        throttles it); the tick then ramps to zero.
    :param enabled: whether it commands from the start (else zero until enabled).
    """

    def __init__(self, models: ModelSlot, limits: Limits,
                 report: Optional[Callable[[str], None]] = None, enabled: bool = True):
        self.models = models
        self.limits = limits
        self.enabled = bool(enabled)
        self.state = 'starting'    # what the last tick did, for diagnostics
        self._report = report or (lambda message: None)
        self._limiter = VelocityLimiter(len(models.dims))

    @property
    def last_command(self) -> np.ndarray:
        """Return the command of the last tick, (n,)."""
        return self._limiter.command

    def set_enabled(self, enabled: bool) -> None:
        """Start or stop commanding; either way the closed loop starts anew."""
        self.enabled = bool(enabled)
        self.restart()

    def restart(self) -> None:
        """Make the next commanded tick a new start of the closed loop (any thread)."""
        model = self.models.current
        if model is not None:
            model.loop.reset()

    def is_fresh(self, received: Optional[float], now: float) -> bool:
        """Whether a pose received at ``received`` (s, None: never) is fresh at ``now``."""
        return received is not None and now - received <= self.limits.pose_timeout

    def command(self, x: Optional[np.ndarray], received: Optional[float],
                now: float) -> np.ndarray:
        """
        Return the velocity to command this tick, (n,) unit per s.

        :param x: (n,) the latest position on the commanded axes, or None (no pose yet).
        :param received: when that pose was received, s on the clock of ``now``.
        :param now: the time of this tick, s (a monotonic clock).
        """
        limits, model = self.limits, self.models.current
        target = None
        if self.enabled and model is not None and x is not None and self.is_fresh(received, now):
            if math.dist(x, model.goal) > limits.goal_tolerance:
                target = self._velocity(model.loop, x, now)
                self.state = 'commanding' if target is not None else 'field failed'
            else:
                self.state = 'at the goal'
        elif model is not None:
            model.loop.reset()   # no pose, stale, or disabled: the next command is a new start
            self.state = ('disabled' if not self.enabled else
                          'no pose yet' if x is None else 'pose stale')
        else:
            self.state = 'no model'
        return self._limiter.step(target, limits.max_speed, limits.max_change)

    def _velocity(self, loop, x: np.ndarray, now: float) -> Optional[np.ndarray]:
        try:
            velocity = np.asarray(loop.velocity(x, now), dtype=float).reshape(-1)
        except Exception as error:  # a broken model must not stop the command loop
            self._report(f'field evaluation failed: {error}')
            return None
        if velocity.shape[0] != x.shape[0] or not np.isfinite(velocity).all():
            self._report(f'field gave {velocity.tolist()} at {x.tolist()}: ignored')
            return None
        return velocity

    def predict(self, x: np.ndarray, now: float, horizon: float, steps: int) -> Optional[
            np.ndarray]:
        """
        Roll the current model's closed loop out from ``x`` (n,) (any thread).

        :returns: (K, n) points from ``x``, or None when there is no model.
        """
        model = self.models.current
        if model is None:
            return None
        return model.loop.rollout(x, now, horizon, steps, model.goal,
                                  self.limits.goal_tolerance)


def simulate(controller: PolicyController, x0: np.ndarray, duration: float,
             stop_within: Optional[float] = None) -> np.ndarray:
    """
    Drive a kinematic point (``dx/dt = command``) with ``controller`` at its rate, no ROS.

    Each tick sees the exact position (a fresh pose) and its command is held for one period,
    as a velocity-controlled robot does.

    :param controller: the controller to run (its state advances).
    :param x0: (n,) start.
    :param duration: seconds to run.
    :param stop_within: stop once this close to the goal (None: run the whole duration).
    :returns: (K, n) positions, one per tick, starting with ``x0``.
    """
    x = np.asarray(x0, dtype=float).copy()
    points = [x]
    period = 1.0 / controller.limits.rate_hz
    for k in range(int(math.ceil(duration / period))):
        now = k * period
        x = x + period * controller.command(x, now, now)
        points.append(x)
        model = controller.models.current
        if stop_within is not None and model is not None and (
                math.dist(x, model.goal) <= stop_within):
            break
    return np.array(points)
