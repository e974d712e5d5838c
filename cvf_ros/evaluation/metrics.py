"""
The paper's comparison metrics (Sindhwani, Tu, Khansari 2018, "Comparison Metrics").

Every metric integrates the learned system from a start for a horizon, with the same integrator
settings for every system compared. Units are those of the demonstrations (mm for LASA) and
seconds. The definitions, exactly as computed here:

Reproduction (one rollout per demonstration ``i``, from its first sample, for its duration
``T_i``, reported at its own timestamps ``t``, so ``xhat_t`` is compared with ``x_t`` sample by
sample):

- ``TrajectoryError = mean_i mean_t |x^i_t - xhat^i_t|``: the paper's
  ``1/m sum_i 1/T_i sum_t``, reading ``T_i`` as the number of samples (the mean over samples; for
  the uniformly sampled LASA data this is the time average).
- ``VelocityError``: the same with the demonstrated velocities (the recorded ones when the
  demonstration has them, else estimated from its positions) against the system's velocity
  along its rollout, ``f(xhat_t)`` for a vector field.
- ``Training*`` over the training demonstrations, ``Test*`` over the test ones.
- ``DistanceToGoal``: mean over all (training and test) demonstrations of ``|xhat(T_i) - goal|``,
  the distance at the end of the reproduction rollout (no early stop).

Goal reaching (from the same starts, for ``30 T_i``, stopping when ``|x - goal| < goal_radius``,
1 mm in the paper):

- ``DurationToGoal``: mean time (s) to enter the ball, over the demonstrations whose rollout
  entered it; nan when none did (the paper's "-").
- ``NumberReachedGoal``: how many of the demonstrations' rollouts entered it (of 7 for LASA).

Stability (from a grid of starts, for ``30 T`` with ``T`` the mean demonstration duration, with
the same goal ball as a terminal event):

- The grid: ``grid_size`` points per axis (4 -> the paper's 16 in 2-D; ``grid_size ** n`` in
  n-D), ``numpy.linspace(lo, hi, grid_size)`` between the per-axis minimum and maximum over all
  samples of all demonstrations (training and test): the box's corners are grid points, so the
  grid encloses the demonstrations exactly.
- ``GridFractionReachedGoal``: the fraction of grid rollouts that entered the ball.
- ``GridDuration``: mean time (s) to enter it, over those that did; nan when none did.
- ``GridDistanceToGoal``: mean over all grid rollouts of the distance of the final state to the
  goal, in the demonstrations' unit. A rollout that entered the ball stops on its surface, so it
  contributes exactly ``goal_radius``: a value of 1.00 (mm) means every grid rollout reached the
  1 mm ball, as in the paper's tables; larger values come from rollouts that did not.
- ``GridDTWD``: for each grid rollout, sampled every ``dt`` (the demonstrations' median sampling
  period) from t = 0 until it stops, the smallest dynamic time warping distance to any
  demonstration (training or test); the mean over the grid. DTW is dtaidistance's
  multi-dimensional (dependent) DTW with the Euclidean inner distance, i.e. the sum of Euclidean
  point distances along the optimal warping path, in mm (MATLAB's ``dtw`` default, matching the
  magnitude of the paper's values; dtaidistance's default would be the square root of the sum
  of squared distances).

Speed:

- ``IntegrationSpeed``: mean wall-clock seconds to produce one reproduction rollout (one
  demonstration's start, for its duration ``T_i``, at its timestamps), over all demonstrations.
  ``TrainingTime`` is not computed here: the caller times the fit.
"""

import copy
from dataclasses import dataclass
import time
from typing import Callable, List, Optional, Sequence

from cvf_ros.control import policy
from cvf_ros.control.admission import ModelSlot
from cvf_ros.control.closed_loop import HybridLoop, Mode
from cvf_ros.control.speed_limits import demonstrated_peaks
from cvf_ros.evaluation.rollout import check_goal, Rollout, rollout
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstrations
from dtaidistance import dtw_ndim
import numpy as np

HORIZON_FACTOR = 30.0          # goal and grid rollouts run for 30 T
DTW_INNER_DISTANCE = 'euclidean'

METRIC_KEYS = ('TrainingTrajectoryError', 'TrainingVelocityError', 'TestTrajectoryError',
               'TestVelocityError', 'DistanceToGoal', 'DurationToGoal', 'NumberReachedGoal',
               'GridDuration', 'GridFractionReachedGoal', 'GridDistanceToGoal', 'GridDTWD',
               'IntegrationSpeed')


class FieldSystem:
    """
    A vector field ``x' = f(x)`` as a system the metrics can roll out (with solve_ivp).

    Parameters
    ----------
    field
        callable (n,) -> (n,) velocity, length unit per s.
    method, rtol, atol, max_step
        solve_ivp settings (see :func:`rollout`).

    """

    def __init__(self, field: Callable[[np.ndarray], np.ndarray], method: str = 'RK45',
                 rtol: float = 1e-6, atol: float = 1e-9, max_step: Optional[float] = None):
        if not callable(field):
            raise ValueError(f'field must be callable (n,) -> (n,), got {type(field).__name__}')
        self.field = field
        self.options = {'method': method, 'rtol': rtol, 'atol': atol, 'max_step': max_step}

    def simulate(self, start, duration, t_eval=None, goal=None, goal_radius=None) -> Rollout:
        """Integrate from ``start`` (n,) for ``duration`` s; see :func:`rollout`."""
        return rollout(self.field, start, duration, t_eval=t_eval, goal=goal,
                       goal_radius=goal_radius, **self.options)

    def velocities(self, result: Rollout) -> np.ndarray:
        """(K, n) the field's velocity at each state of a rollout."""
        if result.velocities is not None:
            return result.velocities
        return np.array([np.asarray(self.field(x), dtype=float) for x in result.positions])


class ServedSystem:
    """
    A model as the policy node serves it, with the node's default limits, on a kinematic robot.

    :func:`cvf_ros.control.policy.simulate` runs the node's controller at its ``rate_hz``, with
    the limits the node fits to the model's demonstrated peaks
    (:func:`cvf_ros.control.policy.served_limits`).

    :param field: the fitted 3-D field.
    :param train: the demonstrations it was fitted on (their peaks fit the limits).
    """

    def __init__(self, field, train: list):
        self.limits = policy.served_limits(demonstrated_peaks(validate_demonstrations(train)))[0]
        self.field = copy.copy(field)
        self.field.annotations = dict(field.annotations, dims=['x', 'y', 'z'])

    @property
    def time_scale(self) -> float:
        """Return the fraction of the field's speed it is served at, (0, 1]."""
        return self.limits.time_scale

    def simulate(self, start, duration, t_eval=None, goal=None, goal_radius=None, push=None):
        """Run from ``start`` (3,) for ``duration`` s; ``push`` as ``DMPSystem.simulate``'s."""
        models = ModelSlot(self.field.annotations['dims'])
        models.install(self.field, 'the benchmark')
        controller = policy.PolicyController(models, self.limits)
        states = policy.simulate(controller, start, duration, stop_within=goal_radius,
                                 push=push)
        times = np.arange(len(states)) / self.limits.rate_hz
        reached = goal_radius is not None and bool(
            np.linalg.norm(states[-1] - goal) <= goal_radius)
        if t_eval is not None:
            keep = np.asarray(t_eval, dtype=float)
            keep = keep[keep <= times[-1] + 1e-12]
            states = np.stack([np.interp(keep, times, column) for column in states.T], axis=1)
            times = keep
        return Rollout(times, states, reached, times[-1] if reached else float('nan'), True,
                       'goal reached' if reached else 'horizon reached', None)


class GlobalFieldSystem:
    """
    The globally convergent closed loop as a system: the policy's own :class:`HybridLoop`.

    Each mode of the loop is integrated with solve_ivp up to the event that ends it: the trust
    time for ``TRUSTED`` (then :meth:`HybridLoop.next_mode` decides, as on the tick after it),
    entering the certified region for ``CORRECTED`` and leaving the grown region for
    ``LEARNED`` (:meth:`HybridLoop.boundary`, where the policy's tick switches). So the metrics
    measure the state machine the robot runs, without the tick's sampling.

    Parameters
    ----------
    global_field
        a ``GlobalField`` (``field.global_field()``).
    method, rtol, atol, max_step
        solve_ivp settings, as :class:`FieldSystem`.

    """

    # More switches than this in one rollout would be chattering on a region boundary, which
    # the loop's hysteresis (the grown region) rules out; a bound keeps a bug from hanging.
    MAX_PHASES = 1000

    def __init__(self, global_field, method: str = 'RK45', rtol: float = 1e-6,
                 atol: float = 1e-9, max_step: Optional[float] = None):
        self.global_field = global_field
        self.loop = HybridLoop(global_field.field, global_field)
        self.options = {'method': method, 'rtol': rtol, 'atol': atol, 'max_step': max_step}

    def simulate(self, start, duration, t_eval=None, goal=None, goal_radius=None) -> Rollout:
        """Integrate from ``start`` (n,) for ``duration`` s; see :func:`rollout`."""
        loop = self.loop
        t_eval = None if t_eval is None else np.asarray(t_eval, dtype=float)
        pieces, t0, state = [], 0.0, np.asarray(start, dtype=float)
        mode = loop.advance(None, state, 0.0).mode
        if mode is Mode.TRUSTED and loop.trust_seconds <= 0.0:
            mode = loop.next_mode(mode, state)
        for _ in range(self.MAX_PHASES):
            limit = loop.trust_seconds if mode is Mode.TRUSTED else duration
            span = min(limit, duration) - t0
            if span <= 1e-12:
                if mode is not Mode.TRUSTED:
                    break
                mode = loop.next_mode(mode, state)   # the trust time is over
                continue
            velocity, stop = loop.field_in(mode), loop.boundary(mode)
            local_eval = None
            if t_eval is not None:                    # requested times of this phase + its end
                wanted = t_eval[(t_eval > t0 - (1e-12 if not pieces else 0.0))
                                & (t_eval < t0 + span)] - t0
                local_eval = np.append(np.clip(wanted, 0.0, span), span)
            part = rollout(velocity, state, span, t_eval=local_eval, goal=goal,
                           goal_radius=goal_radius, stop=stop, **self.options)
            times, states = part.times, part.positions
            if t_eval is not None and not part.reached:
                # The phase's end (a switch or the horizon) is an output only if requested.
                end = t0 + float(times[-1])
                if not np.any(np.isclose(t_eval, end, rtol=0.0, atol=1e-9)):
                    times, states = times[:-1], states[:-1]
            elif t_eval is None and pieces:
                times, states = times[1:], states[1:]   # the start was the last output
            pieces.append((times + t0, states, velocity))
            state = part.positions[-1]
            if part.reached or not part.success:
                return self._merge(pieces, part.reached, part.time_to_goal + t0,
                                   part.success, part.message)
            t0 += float(part.times[-1])
            if part.message == 'stop event':
                mode = loop.across(mode)
            elif mode is Mode.TRUSTED:
                mode = loop.next_mode(mode, state)   # the trust time is over
            else:
                break                                 # the horizon
        return self._merge(pieces, False, float('nan'), True, 'horizon')

    @staticmethod
    def _merge(pieces, reached, time_to_goal, success, message) -> Rollout:
        times = np.concatenate([p[0] for p in pieces])
        states = np.vstack([p[1] for p in pieces])
        velocities = np.vstack([np.array([p[2](x) for x in p[1]]).reshape(p[1].shape)
                                for p in pieces])
        return Rollout(times, states, reached, time_to_goal if reached else float('nan'),
                       success, message, velocities)

    def velocities(self, result: Rollout) -> np.ndarray:
        """(K, n) the closed loop's velocity at each state of a rollout."""
        return result.velocities


@dataclass(frozen=True)
class Reproduction:
    """
    Reproduction rollouts of demonstrations and their per-demonstration errors.

    Attributes
    ----------
        rollouts: one Rollout per demonstration.
        trajectory_errors: (m,) mean position error, demo unit; nan where the rollout failed.
        velocity_errors: (m,) mean velocity error, demo unit per s; nan where it failed.
        final_distances: (m,) distance of the rollout's last state to the goal (nan if no goal).
        seconds: (m,) wall-clock seconds each rollout took.

    """

    rollouts: List[Rollout]
    trajectory_errors: np.ndarray
    velocity_errors: np.ndarray
    final_distances: np.ndarray
    seconds: np.ndarray


def _mean(values) -> float:
    values = np.asarray(values, dtype=float)
    return float(values.mean()) if values.size else float('nan')


def reproduce(system, demos: Sequence[Demonstration], goal=None) -> Reproduction:
    """
    Roll ``system`` out from each demonstration's start for its duration, at its timestamps.

    Parameters
    ----------
    system
        an object with ``simulate(start, duration, t_eval, goal, goal_radius)`` and
        ``velocities(rollout)`` (:class:`FieldSystem`, or the DMP baseline).
    demos
        validated demonstrations.
    goal
        optional (n,) goal for the final distances.

    Returns
    -------
        A :class:`Reproduction`.

    """
    rollouts, traj, vel, final, seconds = [], [], [], [], []
    for demo in demos:
        t_eval = demo.times - demo.times[0]
        tic = time.perf_counter()
        result = system.simulate(demo.positions[0], demo.duration, t_eval=t_eval)
        seconds.append(time.perf_counter() - tic)
        rollouts.append(result)
        if result.positions.shape != demo.positions.shape:     # the integrator failed
            traj.append(np.nan)
            vel.append(np.nan)
        else:
            traj.append(_mean(np.linalg.norm(result.positions - demo.positions, axis=1)))
            velocity = system.velocities(result)
            vel.append(_mean(np.linalg.norm(velocity - demo.velocity_estimate(), axis=1)))
        final.append(np.nan if goal is None or not result.success
                     else float(np.linalg.norm(result.final_position - goal)))
    return Reproduction(rollouts, np.array(traj), np.array(vel), np.array(final),
                        np.array(seconds))


def goal_reaching(system, demos: Sequence[Demonstration], goal, goal_radius: float = 1.0,
                  horizon_factor: float = HORIZON_FACTOR) -> List[Rollout]:
    """
    From each demonstration's start, roll out for ``horizon_factor * T_i`` or until the goal.

    Returns
    -------
        One Rollout per demonstration, ``reached`` and ``time_to_goal`` (s) set.

    """
    return [system.simulate(d.positions[0], horizon_factor * d.duration, goal=goal,
                            goal_radius=goal_radius) for d in demos]


def grid_starts(demos: Sequence[Demonstration], grid_size: int = 4,
                enlarge: float = 0.0) -> np.ndarray:
    """
    Return the grid of starts enclosing the demonstrations.

    Parameters
    ----------
    demos
        the demonstrations (all of them, training and test).
    grid_size
        points per axis.
    enlarge
        grow the box by this fraction of its size (0.2 = 20 %, centred).

    Returns
    -------
        (grid_size ** n, n) points: every combination of ``linspace(lo_k, hi_k, grid_size)``
        over the axes k, where lo and hi are the per-axis minimum and maximum of all samples;
        the first axis varies slowest. 4 in 2-D gives the paper's 16 starts.

    """
    grid_size = int(grid_size)
    if grid_size < 2:
        raise ValueError(f'grid_size must be >= 2, got {grid_size}')
    points = np.vstack([d.positions for d in demos])
    lower, upper = points.min(0), points.max(0)
    pad = 0.5 * float(enlarge) * (upper - lower)
    axes = [np.linspace(lo, hi, grid_size) for lo, hi in zip(lower - pad, upper + pad)]
    mesh = np.meshgrid(*axes, indexing='ij')
    return np.stack([m.ravel() for m in mesh], axis=1)


def sampling_period(demos: Sequence[Demonstration]) -> float:
    """Return the demonstrations' median sampling period, s."""
    return float(np.median(np.concatenate([np.diff(d.times) for d in demos])))


def grid_rollouts(system, demos: Sequence[Demonstration], goal, goal_radius: float = 1.0,
                  grid_size: int = 4, horizon_factor: float = HORIZON_FACTOR,
                  enlarge: float = 0.0) -> List[Rollout]:
    """
    Roll out from every grid start for ``horizon_factor`` times the mean demo duration.

    Each rollout is sampled every :func:`sampling_period` s and stops on entering the goal ball.
    """
    horizon = horizon_factor * _mean([d.duration for d in demos])
    step = sampling_period(demos)
    t_eval = np.arange(0.0, horizon, step)
    return [system.simulate(s, horizon, t_eval=t_eval, goal=goal, goal_radius=goal_radius)
            for s in grid_starts(demos, grid_size, enlarge)]


def dtw_to_demonstrations(trajectory: np.ndarray, demos: Sequence[Demonstration]) -> float:
    """
    Smallest DTW distance from a trajectory (K, n) to any demonstration's positions.

    dtaidistance's multi-dimensional DTW with the Euclidean inner distance: the sum of the
    Euclidean distances between matched points along the optimal warping path, demo unit.
    """
    trajectory = np.ascontiguousarray(trajectory, dtype=float)
    best = np.inf
    for demo in demos:
        distance = dtw_ndim.distance(trajectory, np.ascontiguousarray(demo.positions),
                                     use_c=True, inner_dist=DTW_INNER_DISTANCE)
        best = min(best, float(distance))
    return best


def dtw_distances(trajectories: Sequence[np.ndarray],
                  demos: Sequence[Demonstration]) -> np.ndarray:
    """
    (G,) smallest DTW distance from each trajectory (K_g, n) to any demonstration.

    The same distance as :func:`dtw_to_demonstrations`, computed for all pairs at once with
    dtaidistance's parallel (OpenMP) C distance matrix, restricted to the trajectory x
    demonstration block.
    """
    if not trajectories:
        return np.zeros(0)
    series = ([np.ascontiguousarray(t, dtype=float) for t in trajectories]
              + [np.ascontiguousarray(d.positions, dtype=float) for d in demos])
    g = len(trajectories)
    matrix = dtw_ndim.distance_matrix_fast(series, block=((0, g), (g, len(series))),
                                           parallel=True, inner_dist=DTW_INNER_DISTANCE)
    return np.asarray(matrix, dtype=float)[:g, g:].min(axis=1)


def grid_metrics(rollouts: Sequence[Rollout], demos: Sequence[Demonstration], goal) -> dict:
    """GridFractionReachedGoal, GridDuration, GridDistanceToGoal and GridDTWD of grid rollouts."""
    reached = [r for r in rollouts if r.reached]
    return {
        'GridDuration': _mean([r.time_to_goal for r in reached]),
        'GridFractionReachedGoal': len(reached) / len(rollouts),
        'GridDistanceToGoal': _mean([np.linalg.norm(r.final_position - goal)
                                     for r in rollouts]),
        'GridDTWD': _mean(dtw_distances([r.positions for r in rollouts], demos)),
    }


def _check_inputs(train_demos, test_demos, goal, goal_radius, grid_size):
    train = validate_demonstrations(train_demos)
    test = validate_demonstrations(test_demos) if len(test_demos) else []
    n = train[0].n_dims
    for i, demo in enumerate(test):
        if demo.n_dims != n:
            raise ValueError(f'test demonstration {i} has {demo.n_dims} dimensions, the '
                             f'training ones {n}')
    if goal is None:
        raise ValueError('goal is required: the metrics measure distances to it')
    goal, goal_radius = check_goal(goal, goal_radius, n)
    if int(grid_size) < 2:
        raise ValueError(f'grid_size must be >= 2, got {grid_size}')
    return train, test, goal, goal_radius


def evaluate_system(system, train_demos, test_demos, goal, goal_radius: float = 1.0,
                    grid_size: int = 4, progress: Optional[Callable[[str], None]] = None,
                    horizon_factor: float = HORIZON_FACTOR) -> dict:
    """
    All the paper's metrics of a system; see the module docstring for the definitions.

    Parameters
    ----------
    system
        an object with ``simulate(start, duration, t_eval, goal, goal_radius)`` and
        ``velocities(rollout)``, like :class:`FieldSystem`.
    train_demos
        the training demonstrations (Demonstration or (positions, times) pairs).
    test_demos
        the held-out demonstrations (may be empty: Test* are then nan).
    goal
        (n,) goal, demo unit.
    goal_radius
        radius of the goal ball, demo unit (1.0 = the paper's 1 mm for LASA).
    grid_size
        grid points per axis.
    progress
        optional callable(str) told when each stage starts.
    horizon_factor
        the long horizon in demonstration durations (the paper's 30).

    Returns
    -------
        A dict with exactly the keys in :data:`METRIC_KEYS`, float values (NumberReachedGoal an
        int); means over empty sets are nan.

    """
    train, test, goal, goal_radius = _check_inputs(train_demos, test_demos, goal, goal_radius,
                                                   grid_size)
    demos = train + test

    def say(message):
        if progress is not None:
            progress(message)

    say(f'reproducing {len(demos)} demonstrations')
    rep = reproduce(system, demos, goal)
    m = len(train)
    say(f'goal reaching from {len(demos)} starts for {horizon_factor:g} T')
    goals = goal_reaching(system, demos, goal, goal_radius, horizon_factor)
    reached = [r for r in goals if r.reached]
    say(f'grid of {int(grid_size) ** goal.size} starts for {horizon_factor:g} T')
    grid = grid_rollouts(system, demos, goal, goal_radius, grid_size, horizon_factor)
    say('dynamic time warping of the grid rollouts')
    metrics = {
        'TrainingTrajectoryError': _mean(rep.trajectory_errors[:m]),
        'TrainingVelocityError': _mean(rep.velocity_errors[:m]),
        'TestTrajectoryError': _mean(rep.trajectory_errors[m:]),
        'TestVelocityError': _mean(rep.velocity_errors[m:]),
        'DistanceToGoal': _mean(rep.final_distances),
        'DurationToGoal': _mean([r.time_to_goal for r in reached]),
        'NumberReachedGoal': len(reached),
    }
    metrics.update(grid_metrics(grid, demos, goal))
    metrics['IntegrationSpeed'] = _mean(rep.seconds)
    return {key: metrics[key] for key in METRIC_KEYS}


def evaluate_field(field: Callable[[np.ndarray], np.ndarray], train_demos, test_demos, goal,
                   goal_radius: float = 1.0, grid_size: int = 4,
                   progress: Optional[Callable[[str], None]] = None, method: str = 'RK45',
                   rtol: float = 1e-6, atol: float = 1e-9,
                   max_step: Optional[float] = None) -> dict:
    """
    Compute the paper's metrics of a vector field ``x' = field(x)``, integrated by solve_ivp.

    Parameters
    ----------
    field
        callable (n,) -> (n,) velocity (e.g. a fitted ContractingVectorField).
    train_demos, test_demos, goal, goal_radius, grid_size, progress
        as
        :func:`evaluate_system`.
    method, rtol, atol, max_step
        solve_ivp settings for every rollout.

    Returns
    -------
        The metrics dict (keys :data:`METRIC_KEYS`); the caller adds ``TrainingTime``.

    """
    system = FieldSystem(field, method=method, rtol=rtol, atol=atol, max_step=max_step)
    return evaluate_system(system, train_demos, test_demos, goal, goal_radius, grid_size,
                           progress)
