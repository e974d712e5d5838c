"""
Integrate a learned dynamical system ``x' = f(x)`` from a start, with scipy's ``solve_ivp``.

A rollout runs for a fixed horizon, or stops early when the state enters a ball around the goal
(a terminal event located to the integrator's precision, so the last state lies on the ball's
surface). This is how the paper's metrics integrate (MATLAB's ode45, here Dormand-Prince RK45).
"""

from dataclasses import dataclass
from typing import Callable, List, Optional

import numpy as np
from scipy.integrate import solve_ivp


@dataclass(frozen=True)
class Rollout:
    """
    One integrated trajectory.

    Attributes
    ----------
        times: (K,) s since the start, increasing: the integrator's steps (from 0), or the
            requested ``t_eval`` times (up to the goal event, if any).
        positions: (K, n) states at ``times``, in the field's length unit.
        reached: whether the state entered the goal ball (False when no ball was asked for).
        time_to_goal: s from the start until it entered the ball; nan when not reached.
        success: False when the integrator failed (e.g. the field returned non-finite values
            or the solution blew up); the arrays then stop where it failed.
        message: the integrator's status message.
        velocities: (K, n) velocities at ``times``, when the system provides them (the DMP
            executor does; a vector field's are ``field(positions)``), else None.

    """

    times: np.ndarray
    positions: np.ndarray
    reached: bool
    time_to_goal: float
    success: bool = True
    message: str = ''
    velocities: Optional[np.ndarray] = None

    @property
    def final_position(self) -> np.ndarray:
        """(n,) the last state."""
        return self.positions[-1]


def _vector(value, name: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a numeric vector, got {value!r}') from None
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f'{name} must have shape (n,), got {array.shape}')
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{name} is not finite: {array}')
    return array


def check_goal(goal, goal_radius, n: int):
    """Validate a goal (n,) and a positive ball radius; either may be None. Return both."""
    if goal is not None:
        goal = _vector(goal, 'goal')
        if goal.shape != (n,):
            raise ValueError(f'goal has shape {goal.shape}, the start has ({n},)')
    if goal_radius is not None:
        goal_radius = float(goal_radius)
        if not np.isfinite(goal_radius) or goal_radius <= 0:
            raise ValueError(f'goal_radius must be a positive distance, got {goal_radius}')
        if goal is None:
            raise ValueError('goal_radius is given but goal is not')
    return goal, goal_radius


def check_horizon(duration, t_eval):
    """Validate a positive duration (s) and optional output times in [0, duration]."""
    duration = float(duration)
    if not np.isfinite(duration) or duration <= 0:
        raise ValueError(f'duration must be a positive number of seconds, got {duration}')
    if t_eval is not None:
        t_eval = np.array(t_eval, dtype=float).reshape(-1)
        if t_eval.size == 0:
            raise ValueError('t_eval is empty')
        if not np.all(np.isfinite(t_eval)):
            raise ValueError('t_eval is not finite')
        if np.any(np.diff(t_eval) <= 0):
            raise ValueError('t_eval must be strictly increasing')
        span = duration * (1 + 1e-12)
        if t_eval[0] < 0 or t_eval[-1] > span:
            raise ValueError(f't_eval must lie in [0, duration = {duration}] s, got '
                             f'[{t_eval[0]}, {t_eval[-1]}]')
        t_eval = np.clip(t_eval, 0.0, duration)
    return duration, t_eval


def rollout(field: Callable[[np.ndarray], np.ndarray], start, duration: float, t_eval=None,
            goal=None, goal_radius: Optional[float] = None, method: str = 'RK45',
            rtol: float = 1e-6, atol: float = 1e-9, max_step: Optional[float] = None,
            stop: Optional[Callable[[np.ndarray], float]] = None) -> Rollout:
    """
    Integrate ``x' = field(x)`` from ``start`` for ``duration`` seconds.

    Parameters
    ----------
    field
        maps a state (n,) to a velocity (n,) (length unit per s).
    start
        (n,) initial state.
    duration
        s to integrate for (the horizon).
    t_eval
        optional (K,) increasing times in [0, duration] s at which to report the state;
        default: the integrator's own steps.
    goal
        (n,) goal state, needed with ``goal_radius``.
    goal_radius
        when given, the integration stops as soon as ``|x - goal| < goal_radius``
        (a terminal event). A start already inside the ball is reached at t = 0.
    method, rtol, atol, max_step
        passed to :func:`scipy.integrate.solve_ivp`; atol is in
        the field's length unit, max_step in s (default: no limit).
    stop
        optional continuous function of the state; the integration also stops where it
        falls through 0 (``message`` is then 'stop event', the last state is there).

    Returns
    -------
        A :class:`Rollout`. With a goal event, the states at the ``t_eval`` times before the
        event are followed by the state at the event itself (on the ball's surface).

    Raises
    ------
        ValueError: bad start, duration, t_eval, goal or radius, or a field that does not
            return an (n,) velocity. A non-finite velocity (at the start or later) is not an
            error: the Rollout then has ``success=False`` and stops where it happened (at
            its last requested time before it; at the start if there was none).

    """
    start = _vector(start, 'start')
    n = start.size
    duration, t_eval = check_horizon(duration, t_eval)
    goal, goal_radius = check_goal(goal, goal_radius, n)
    velocity = np.asarray(field(start), dtype=float)
    if velocity.shape != (n,):
        raise ValueError(f'field must map a ({n},) state to a ({n},) velocity, it returned '
                         f'shape {velocity.shape}')
    if goal_radius is not None and np.linalg.norm(start - goal) < goal_radius:
        return Rollout(np.zeros(1), start[None, :].copy(), True, 0.0, True,
                       'started inside the goal ball')
    if not np.all(np.isfinite(velocity)):
        return Rollout(np.zeros(1), start[None, :].copy(), False, float('nan'), False,
                       f'field returned a non-finite velocity {velocity} at the start')

    def rhs(_t, x):
        return np.asarray(field(x), dtype=float).reshape(n)

    events = None
    if goal_radius is not None:
        def goal_event(_t, x):
            return float(np.linalg.norm(x - goal)) - goal_radius
        goal_event.terminal = True
        goal_event.direction = -1
        events = [goal_event]
    if stop is not None:
        def stop_event(_t, x):
            return float(stop(x))
        stop_event.terminal = True
        stop_event.direction = -1
        events = (events or []) + [stop_event]
    options = {} if max_step is None else {'max_step': float(max_step)}
    with np.errstate(over='ignore', invalid='ignore'):
        sol = solve_ivp(rhs, (0.0, duration), start, method=method, t_eval=t_eval,
                        events=events, rtol=rtol, atol=atol, **options)
    # With t_eval, scipy leaves t and y as empty lists when the run ends before its first time.
    times = np.asarray(sol.t, dtype=float).reshape(-1)
    positions = np.asarray(sol.y, dtype=float).reshape(n, -1).T
    reached, time_to_goal = False, float('nan')
    message = sol.message
    if goal_radius is not None and sol.status == 1 and len(sol.t_events[0]):
        reached, time_to_goal = True, float(sol.t_events[0][0])
        if times.size == 0 or times[-1] < time_to_goal:
            times = np.append(times, time_to_goal)
            positions = np.vstack([positions, sol.y_events[0][:1]])
    elif stop is not None and sol.status == 1 and len(sol.t_events[-1]):
        message = 'stop event'
        if times.size == 0 or times[-1] < sol.t_events[-1][0]:
            times = np.append(times, sol.t_events[-1][0])
            positions = np.vstack([positions, sol.y_events[-1][:1]])
    if times.size == 0:         # failed before the first requested time: only the start is known
        times, positions = np.zeros(1), start[None, :].copy()
    return Rollout(times, positions, reached, time_to_goal, sol.status >= 0, message)


def rollout_batch(field: Callable[[np.ndarray], np.ndarray], starts, duration: float,
                  **kwargs) -> List[Rollout]:
    """Roll out from each row of ``starts`` (N, n); keyword arguments as :func:`rollout`."""
    starts = np.array(starts, dtype=float)
    if starts.ndim != 2 or starts.shape[0] == 0:
        raise ValueError(f'starts must have shape (N, n) with N >= 1, got {starts.shape}')
    return [rollout(field, s, duration, **kwargs) for s in starts]
