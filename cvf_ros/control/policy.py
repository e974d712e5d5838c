"""
One tick of the velocity policy: from the latest pose to the limited velocity command.

:class:`PolicyController` is everything the policy node's command thread computes, with no
ROS: whether to command at all (a model, enabled, a fresh pose, not yet at the goal), the
closed loop's velocity (:mod:`~cvf_ros.control.closed_loop`, served slower when the
acceleration limit is below the demonstrated one, :mod:`~cvf_ros.control.speed_limits`), and
the limiter (:mod:`~cvf_ros.control.limiter`). With orientation axes in the dims the pose's
quaternion is turned into the field's state (:mod:`~cvf_ros.learning.pose_space`), the
command's orientation part is the world-frame angular velocity (rad/s), and the linear and
angular parts are limited each by their own speed and acceleration limits. Whatever happens
(a model swap, a goal change, stopping, a stale pose, a field that fails) the command goes
through the same ramp, to zero when there is nothing to command.
"""

from dataclasses import dataclass
import math
from typing import Callable, Mapping, Optional

from cvf_ros.control.admission import ModelSlot
from cvf_ros.control.limiter import VelocityLimiter
from cvf_ros.control.speed_limits import fit_limits
from cvf_ros.learning import rotations
from cvf_ros.learning.pose_space import split_dims
import numpy as np


# The policy node's defaults of the parameters of its limits (its declarations read them here),
# so that a benchmark runs the controller as the node does without ROS.
NODE_DEFAULTS = {'rate_hz': 500.0, 'max_linear_speed': 1.0, 'speed_margin': 1.25,
                 'max_linear_accel': 1.0, 'max_angular_speed': 2.0, 'max_angular_accel': 4.0,
                 'pose_timeout': 0.2, 'goal_tolerance': 0.001, 'goal_angle_tolerance': 0.005}


@dataclass(frozen=True)
class Limits:
    """
    The run-time tunable settings of a tick, swapped as one reference.

    :param rate_hz: ticks per second.
    :param max_speed: speed limit of the command, unit per s (direction kept).
    :param max_accel: limit on the change of the command, unit per s^2 (applied per tick).
    :param pose_timeout: a pose older than this (s) is stale: the command ramps to zero.
    :param goal_tolerance: within this distance of the attractor (and, with orientation,
        within ``goal_angle_tolerance`` of its orientation) the command ramps to zero.
    :param max_angular_speed: limit on the angular velocity's norm, rad/s (axis kept).
    :param max_angular_accel: limit on its change, rad/s^2 (applied per tick).
    :param goal_angle_tolerance: rad, see ``goal_tolerance``.
    :param time_scale: the closed loop is served at this fraction of its speed, its clock as
        slowly (``cvf_ros.control.closed_loop``), in (0, 1].
    """

    rate_hz: float
    max_speed: float
    max_accel: float
    pose_timeout: float = math.inf
    goal_tolerance: float = 0.0
    max_angular_speed: float = math.inf
    max_angular_accel: float = math.inf
    goal_angle_tolerance: float = 0.0
    time_scale: float = 1.0

    def __post_init__(self):
        if not 0.0 < self.time_scale <= 1.0:
            raise ValueError(f'time_scale must be in (0, 1], got {self.time_scale}')

    @property
    def max_change(self) -> float:
        """Return the largest change of the command in one tick, unit per s."""
        return self.max_accel / self.rate_hz

    @property
    def max_angular_change(self) -> float:
        """Return the largest change of the angular command in one tick, rad/s."""
        return self.max_angular_accel / self.rate_hz


def served_limits(annotations: Optional[Mapping], params: Mapping = NODE_DEFAULTS,
                  orientation: bool = False) -> tuple:
    """
    Return the limits the policy node serves a model with, from its parameters.

    :param annotations: the model's annotations (its demonstrated peaks), or None.
    :param params: the node's parameters, at least the keys of ``NODE_DEFAULTS``.
    :param orientation: whether the commands include orientation (its limits are fitted too,
        and the field is served at the smaller time scale of the two parts).
    :returns: ``(Limits, linear FittedLimits, angular FittedLimits or None)``.

    The two parts of a pose command are clamped each to its own speed limit, which would
    bend the coupled field's path where one is clamped and the other not; so with
    orientation the field is also served slow enough that neither speed limit in use acts on
    the demonstrated motion (a position-only command keeps its path when clamped).
    """
    p = params
    linear = fit_limits(annotations, p['max_linear_speed'], p['max_linear_accel'],
                        p['speed_margin'])
    angular = (fit_limits(annotations, p['max_angular_speed'], p['max_angular_accel'],
                          p['speed_margin'], part='angular') if orientation else None)
    scale = linear.time_scale
    if angular is not None:
        for part in (linear, angular):
            speed_room = part.max_speed / part.peak_speed if part.peak_speed else 1.0
            scale = min(scale, part.time_scale, speed_room)
    limits = Limits(rate_hz=p['rate_hz'], max_speed=linear.max_speed,
                    max_accel=linear.max_accel, pose_timeout=p['pose_timeout'],
                    goal_tolerance=p['goal_tolerance'],
                    max_angular_speed=angular.max_speed if angular else p['max_angular_speed'],
                    max_angular_accel=angular.max_accel if angular else p['max_angular_accel'],
                    goal_angle_tolerance=p['goal_angle_tolerance'], time_scale=scale)
    return limits, linear, angular


class PolicyController:
    """
    The command of each tick from the latest pose; see the module docstring.

    :meth:`command` is called by one thread (the command loop); :attr:`limits` (with the
    model they were fitted for, :meth:`set_limits`) and :attr:`enabled` are single references
    other threads may replace at any time, and the models are swapped through :attr:`models`.

    :param models: the slot holding the admitted model.
    :param limits: the initial :class:`Limits`.
    :param report: called with a message when the field fails at a pose (the caller
        throttles it); the tick then ramps to zero.
    :param enabled: whether it commands from the start (else zero until enabled).
    :param limits_for: callable(AdmittedModel) -> Limits (e.g. :func:`served_limits` of the
        node's parameters): a model swapped in is commanded with its own limits (its time
        scale) from its first tick, not with the last model's until the caller fits them.
        None: the limits set are used with any model.
    """

    def __init__(self, models: ModelSlot, limits: Limits,
                 report: Optional[Callable[[str], None]] = None, enabled: bool = True,
                 limits_for: Optional[Callable[[object], Limits]] = None):
        self.models = models
        self.limits_for = limits_for
        self.set_limits(limits, models.current)
        self.enabled = bool(enabled)
        self.state = 'starting'    # what the last tick did, for diagnostics
        self._report = report or (lambda message: None)
        index, orientation = split_dims(models.dims)
        self._k = len(index)
        self._limiter = VelocityLimiter(self._k)
        self._turn = VelocityLimiter(3) if orientation else None

    @property
    def limits(self) -> Limits:
        """Return the limits set last (fitted for the model :meth:`set_limits` was given)."""
        return self._fitted[0]

    def set_limits(self, limits: Limits, model) -> None:
        """Use ``limits``, fitted for ``model`` (an AdmittedModel or None), from the next tick."""
        self._fitted = (limits, model)     # one reference: the pair is replaced whole

    def _limits_of(self, model) -> Limits:
        """Return the limits for ``model``: fitted here (``limits_for``) if set for another."""
        limits, fitted_for = self._fitted
        if model is None or model is fitted_for or self.limits_for is None:
            return limits
        try:
            limits = self.limits_for(model)
        except Exception:   # keep those in use; the caller fits them and says why
            return limits
        self._fitted = (limits, model)
        return limits

    @property
    def orientation(self) -> bool:
        """Return True when the dims name orientation: a command's last 3 are then rad/s."""
        return self._turn is not None

    @property
    def last_command(self) -> np.ndarray:
        """Return the command of the last tick, (n,)."""
        if self._turn is None:
            return self._limiter.command
        return np.concatenate([self._limiter.command, self._turn.command])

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
                now: float, orientation: Optional[np.ndarray] = None) -> np.ndarray:
        """
        Return the velocity to command this tick, (n,).

        The position part is in unit per s; with orientation the last three are the
        world-frame angular velocity, rad/s.

        :param x: (k,) the latest position on the commanded position axes, or None (no pose).
        :param received: when that pose was received, s on the clock of ``now``.
        :param now: the time of this tick, s (a monotonic clock).
        :param orientation: (4,) unit quaternion of that pose (needed with orientation).
        """
        model = self.models.current
        limits = self._limits_of(model)
        target = None
        if self.enabled and model is not None and x is not None and self.is_fresh(received, now):
            state = x if self._turn is None else self._state(model, x, orientation)
            if state is None:
                self.state = 'no orientation'
            elif not self._at_goal(x, state, model, limits):
                target = self._velocity(model, state, now, limits.time_scale)
                self.state = 'commanding' if target is not None else 'field failed'
            else:
                self.state = 'at the goal'
        elif model is not None:
            model.loop.reset()   # no pose, stale, or disabled: the next command is a new start
            self.state = ('disabled' if not self.enabled else
                          'no pose yet' if x is None else 'pose stale')
        else:
            self.state = 'no model'
        return self._limit(target, limits)

    def _state(self, model, x: np.ndarray, orientation) -> Optional[np.ndarray]:
        if orientation is None:
            return None
        return model.space.state(x, orientation)

    def _at_goal(self, x: np.ndarray, state: np.ndarray, model, limits: Limits) -> bool:
        if self._turn is None:
            return math.dist(x, model.goal) <= limits.goal_tolerance
        k = self._k
        angle = math.hypot(*state[k:]) / model.space.orientation_scale
        return (math.dist(x, model.goal[:k]) <= limits.goal_tolerance
                and angle <= limits.goal_angle_tolerance)

    def _limit(self, target: Optional[np.ndarray], limits: Limits) -> np.ndarray:
        if self._turn is None:
            return self._limiter.step(target, limits.max_speed, limits.max_change)
        k = self._k
        linear = self._limiter.step(None if target is None else target[:k], limits.max_speed,
                                    limits.max_change)
        angular = self._turn.step(None if target is None else target[k:],
                                  limits.max_angular_speed, limits.max_angular_change)
        return np.concatenate([linear, angular])

    def _velocity(self, model, x: np.ndarray, now: float,
                  scale: float) -> Optional[np.ndarray]:
        try:
            velocity = np.asarray(model.loop.velocity(x, now, scale), dtype=float).reshape(-1)
            if self._turn is not None and velocity.shape == x.shape:
                velocity = model.space.command(x, velocity)
        except Exception as error:  # a broken model must not stop the command loop
            self._report(f'field evaluation failed: {error}')
            return None
        if velocity.shape[0] != x.shape[0] or not np.isfinite(velocity).all():
            self._report(f'field gave {velocity.tolist()} at {x.tolist()}: ignored')
            return None
        return velocity

    def predict(self, x: np.ndarray, now: float, horizon: float, steps: int,
                orientation: Optional[np.ndarray] = None,
                between: Optional[Callable[[], None]] = None) -> Optional[tuple]:
        """
        Roll the current model's closed loop out from a pose (any thread).

        :param x: (k,) position on the commanded position axes.
        :param orientation: (4,) its unit quaternion (needed with orientation).
        :param between: called after each rollout step (``ClosedLoop.rollout``).
        :returns: ``(positions (K, k), orientations (K, 4) or None)`` from the pose, or None
            when there is no model.
        """
        model = self.models.current
        if model is None:
            return None
        space = model.space
        start = x if self._turn is None else space.states(x, orientation)
        limits = self._limits_of(model)
        points = model.loop.rollout(start, now, horizon, steps, model.goal,
                                    limits.goal_tolerance, between, limits.time_scale)
        if self._turn is None:
            return points, None
        return points[:, :self._k], space.orientations(points)


def simulate(controller: PolicyController, x0: np.ndarray, duration: float,
             stop_within: Optional[float] = None, orientation0: Optional[np.ndarray] = None,
             push: Optional[tuple] = None):
    """
    Drive a kinematic end effector with ``controller`` at its rate, no ROS.

    The position follows ``dx/dt = command`` and, with orientation, the orientation turns at
    the commanded world-frame angular velocity (integrated on the unit quaternion, as the sim
    node does). Each tick sees the exact pose (a fresh pose) and its command is held for one
    period, as a velocity-controlled robot does.

    :param controller: the controller to run (its state advances).
    :param x0: (k,) start position on the commanded position axes.
    :param duration: seconds to run.
    :param stop_within: stop once this close to the goal position (None: run the whole
        duration).
    :param orientation0: (4,) start orientation (needed with orientation).
    :param push: optional ``(time s, displacement (k,))``: the position is moved by it at the
        end of the first tick that reaches that time (a shove; the controller's clock runs on).
    :returns: (K, k) positions, one per tick, starting with ``x0``; with orientation
        ``(positions, orientations (K, 4))``.
    """
    x = np.asarray(x0, dtype=float).copy()
    q = None if orientation0 is None else np.asarray(orientation0, dtype=float)
    points, turns = [x], [q]
    period = 1.0 / controller.limits.rate_hz
    k = x.shape[0]
    push_time = math.inf if push is None else float(push[0])
    for tick in range(int(math.ceil(duration / period))):
        now = tick * period
        command = controller.command(x, now, now, q)
        x = x + period * command[:k]
        if (tick + 1) * period >= push_time - 1e-12:
            x, push_time = x + np.asarray(push[1], dtype=float), math.inf
        if controller.orientation:
            q = rotations.integrate(q, command[k:], period)
        points.append(x)
        turns.append(q)
        model = controller.models.current
        if stop_within is not None and model is not None and (
                math.dist(x, model.goal[:k]) <= stop_within):
            break
    if controller.orientation:
        return np.array(points), np.array(turns)
    return np.array(points)
