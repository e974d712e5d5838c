"""
The hybrid closed loop the policy commands: a clock, a mode, and the field of each mode.

From each start (:meth:`HybridLoop.reset`, then the next call) the learned field runs unchanged
for the model's trust time (mode ``TRUSTED``: the demonstrated motions are reproduced exactly);
then the mode is ``LEARNED`` while the state is in the certified region (entered inside it,
kept while inside the region grown by its spacing) and ``CORRECTED`` (the field with the
minimal Lyapunov correction) elsewhere. ``cvf_ros.learning.convergence`` proves that this loop
reaches the goal from any state. Without a ``GlobalField`` the loop is the learned field alone.

The same object serves three integrations, so what is measured is what runs on the robot:
the command loop calls :meth:`HybridLoop.velocity` once per tick; the ``~/predicted_path``
rollout (:meth:`HybridLoop.rollout`) steps a copy of the state machine with fixed steps; the
evaluation integrates each mode with ``solve_ivp`` up to :meth:`HybridLoop.boundary` events and
switches with :meth:`HybridLoop.across` or :meth:`HybridLoop.next_mode`.

States and velocities are (n,) arrays in the field's user units (m and m/s for a robot); times
are seconds on any monotonic clock the caller chooses.

**Served slower.** :meth:`~HybridLoop.velocity` and :meth:`~HybridLoop.rollout` take a
``scale`` in (0, 1]: the loop then runs every field times ``scale`` and its clock (the trust
time) as slowly. The paths are those of the loop at full speed, the accelerations are
``scale**2`` of theirs, and the proof of convergence holds as it is (a positive factor keeps
every decrease of its Lyapunov function a decrease). The policy uses it when the robot's
acceleration limit is below the demonstrated one.

**Threads.** The command thread calls :meth:`~HybridLoop.velocity` while another thread may
call :meth:`~HybridLoop.reset`. The state is an immutable :class:`LoopState` swapped by one
reference assignment, and a reset is the assignment of a new token object: the tick reads the
token and the state once each into locals, works only on those, and a state whose token is not
the current one counts as no state (a new start). There is no check-then-use of shared state
for another thread to break, no lock for the real-time thread to wait on, and a reset is never
lost (a tick that raced with it stores a state with the old token, which the next tick drops).
"""

from dataclasses import dataclass, replace
import enum
import math
from typing import Callable, Optional

import numpy as np

Field = Callable[[np.ndarray], np.ndarray]


class Mode(enum.Enum):
    """Which field the closed loop follows."""

    TRUSTED = 'trusted'       # the learned field, for the trust time after a start
    CORRECTED = 'corrected'   # the field with the minimal Lyapunov correction
    LEARNED = 'learned'       # the learned field, in the certified region


@dataclass(frozen=True)
class LoopState:
    """
    The clock and mode of one start; replaced, never changed.

    :param start: when the start began, s on the caller's clock.
    :param mode: the mode after the last update.
    :param token: the reset token this state belongs to.
    """

    start: float
    mode: Mode
    token: object = None


class HybridLoop:
    """
    The closed loop of the module docstring around one fitted field.

    :param field: callable (n,) -> (n,), the learned field, safe to call from any thread.
    :param global_field: the field's ``GlobalField`` (certified region, correction, trust
        time), or None for the learned field alone.
    :param fast: optional faster (n,) -> (n,) evaluation of ``field`` for :meth:`velocity`,
        which only the command thread calls (it may reuse buffers); default ``field``.
    """

    def __init__(self, field: Field, global_field=None, fast: Optional[Field] = None):
        self.field = field
        self.global_field = global_field
        self._fast = field if fast is None else fast
        self.trust_seconds = 0.0 if global_field is None else float(global_field.trust_seconds)
        self._token = object()
        self._state: Optional[LoopState] = None

    # -- the state machine (pure) --------------------------------------------------------------

    def next_mode(self, mode: Mode, x: np.ndarray) -> Mode:
        """Return the mode after the trust time at state ``x`` (n,), coming from ``mode``."""
        if self.global_field is None:
            return Mode.LEARNED
        learned = self.global_field.update_mode(x, mode is Mode.LEARNED)
        return Mode.LEARNED if learned else Mode.CORRECTED

    def advance(self, state: Optional[LoopState], x: np.ndarray, t: float,
                scale: float = 1.0) -> LoopState:
        """
        Return the state after the state ``x`` (n,) at time ``t`` (s); ``state`` is not changed.

        None (no start yet) starts at ``t``. The mode stays ``TRUSTED`` while
        ``scale * (t - start) <= trust_seconds``; then :meth:`next_mode` decides. (A scale
        changed during the trust time rescales the time already spent: the trust time ends
        sooner or later, and the loop still reaches the goal.)
        """
        if state is None:
            first = Mode.TRUSTED if self.global_field is not None else Mode.LEARNED
            state = LoopState(t, first, self._token)
        if state.mode is Mode.TRUSTED and scale * (t - state.start) <= self.trust_seconds:
            return state
        mode = self.next_mode(state.mode, x)
        return state if mode is state.mode else replace(state, mode=mode)

    def field_in(self, mode: Mode) -> Field:
        """Return the (n,) -> (n,) field the loop follows in ``mode`` (safe for any thread)."""
        if mode is Mode.CORRECTED:
            return self.global_field.corrected
        return self.field

    def boundary(self, mode: Mode) -> Optional[Field]:
        """
        Return a function of the state (n,) -> float that falls through 0 where ``mode`` ends.

        ``CORRECTED`` ends on entering the certified region, ``LEARNED`` on leaving the region
        grown by its spacing (where :meth:`next_mode` switches); None for a mode that only
        time ends (``TRUSTED``) or that never ends (no ``GlobalField``).
        """
        g = self.global_field
        if g is None or mode is Mode.TRUSTED:
            return None
        if mode is Mode.CORRECTED:
            return lambda x: -g.depth(x)
        scale, goal, grow = g.field.length_scale_, g.field.goal_, g.region.spacing
        return lambda x: max(g.region.depth((np.asarray(x, dtype=float) - goal) / scale,
                                            grow), -1e6)

    @staticmethod
    def across(mode: Mode) -> Mode:
        """Return the mode after the :meth:`boundary` of ``mode`` was crossed."""
        return Mode.LEARNED if mode is Mode.CORRECTED else Mode.CORRECTED

    # -- the running loop ----------------------------------------------------------------------

    def reset(self) -> None:
        """Make the next :meth:`velocity` a new start (safe from any thread)."""
        self._token = object()

    @property
    def state(self) -> Optional[LoopState]:
        """Return the current start's state; None before the first call after a reset."""
        token, state = self._token, self._state
        return state if state is not None and state.token is token else None

    def mode(self, x: np.ndarray, t: float, scale: float = 1.0) -> Mode:
        """Update the state machine with the state ``x`` (n,) at ``t`` s; return the mode."""
        state = self.advance(self.state, x, t, scale)
        self._state = state
        return state.mode

    def velocity(self, x: np.ndarray, t: float, scale: float = 1.0) -> np.ndarray:
        """
        Update the mode at the state ``x`` (n,) at ``t`` s; return what to command (n,).

        :param scale: the loop served at this fraction of its speed (module docstring).
        """
        mode = self.mode(x, t, scale)
        field = self._fast if mode is not Mode.CORRECTED else self.global_field.corrected
        return scale * np.asarray(field(x), dtype=float)

    def rollout(self, x0: np.ndarray, t: float, horizon: float, steps: int,
                goal: np.ndarray, tolerance: float,
                between: Optional[Callable[[], None]] = None,
                scale: float = 1.0) -> np.ndarray:
        """
        Integrate the loop from ``x0`` with the midpoint rule, from its current state.

        A copy of the state machine is stepped along (the running loop is not changed), so the
        points are what the loop will do from here if nothing resets it.

        :param x0: (n,) start.
        :param t: the current time, s (the clock of :meth:`velocity`).
        :param horizon: seconds to integrate.
        :param steps: number of steps of ``horizon / steps`` seconds.
        :param goal: (n,) attractor; integration stops once within ``tolerance`` of it.
        :param tolerance: distance to the goal at which to stop.
        :param between: called after each step (a thread's chance to pause; the points do not
            depend on it).
        :param scale: the loop served at this fraction of its speed (module docstring).
        :returns: (K, n) points, K <= steps + 1, starting with ``x0``.
        """
        dt = horizon / steps
        step = scale * dt                 # of the loop at full speed
        state = self.state
        x = np.asarray(x0, dtype=float).copy()
        points = [x]
        for k in range(int(steps)):
            state = self.advance(state, x, t + k * dt, scale)
            field = self.field_in(state.mode)
            mid = x + 0.5 * step * np.asarray(field(x), dtype=float)
            x = x + step * np.asarray(field(mid), dtype=float)
            if not np.isfinite(x).all():
                break
            points.append(x)
            if math.dist(x, goal) <= tolerance:
                break
            if between is not None:
                between()
        return np.array(points)
