"""
The DMP baseline of the paper's comparison, with ``movement_primitives``.

As in the paper: one dynamical movement primitive is trained on the average of the training
demonstrations. Each demonstration is resampled to a common phase (``S`` samples evenly spaced
over its own duration, ``S`` = the median sample count), the resampled positions are averaged,
and the average is given the mean training duration. For every start, the DMP's start is set to
that start and its goal to the goal; it then runs open loop, time-indexed, with the library's
own stepper (``DMP.step``, RK4) every ``dt`` = the average's sampling period. It is not a vector
field, so it is rolled out here rather than with solve_ivp, and the same metric functions
(:mod:`cvf_ros.evaluation.metrics`) score it.
"""

from dataclasses import dataclass
import time
from typing import Callable, Optional

from cvf_ros.evaluation.metrics import evaluate_system
from cvf_ros.evaluation.rollout import check_goal, check_horizon, Rollout
from cvf_ros.learning.averaging import average_demonstration  # noqa: F401 (re-exported)
from cvf_ros.learning.demonstrations import validate_demonstrations
from movement_primitives.dmp import DMP
import numpy as np

DEFAULT_N_WEIGHTS = 10


@dataclass(frozen=True)
class DMPFit:
    """
    A DMP trained on an average demonstration.

    Attributes
    ----------
        dmp: the trained ``movement_primitives.dmp.DMP``.
        times: (S,) s, the average's time base, from 0 to the mean training duration.
        average: (S, n) the averaged training positions, demo unit.
        training_time: wall-clock s for resampling, averaging and imitation.

    """

    dmp: DMP
    times: np.ndarray
    average: np.ndarray
    training_time: float


def fit_dmp(train_demos, goal=None, n_weights_per_dim: int = DEFAULT_N_WEIGHTS,
            n_samples: Optional[int] = None) -> DMPFit:
    """
    Train one DMP on the average of the training demonstrations.

    Parameters
    ----------
    train_demos
        Demonstration objects or (positions, times) pairs, one dimension n.
    goal
        (n,) goal the DMP is configured to; default the average's last point.
    n_weights_per_dim
        radial basis functions per dimension of the forcing term (the
        library's default 10: more weights make ``movement_primitives``' DMP swing away
        after its execution time, where the normalised basis hands the forcing term to the
        last, largest weight).
    n_samples
        samples of the average; default the median sample count.

    Returns
    -------
        A :class:`DMPFit`.

    """
    demos = validate_demonstrations(train_demos)
    if int(n_weights_per_dim) < 2:
        raise ValueError(f'n_weights_per_dim must be >= 2, got {n_weights_per_dim}')
    n = demos[0].n_dims
    goal, _ = check_goal(goal, None, n)
    tic = time.perf_counter()
    times, average = average_demonstration(demos, n_samples)
    dmp = DMP(n, execution_time=float(times[-1]), dt=float(times[1] - times[0]),
              n_weights_per_dim=int(n_weights_per_dim))
    dmp.imitate(times, average)
    dmp.configure(goal_y=average[-1].copy() if goal is None else goal.copy())
    return DMPFit(dmp, times, average, time.perf_counter() - tic)


class DMPSystem:
    """
    A trained DMP as a system the metrics can roll out (see ``metrics.FieldSystem``).

    Parameters
    ----------
    dmp
        a trained ``movement_primitives.dmp.DMP``; its goal is the attractor.
    dt
        s between executor steps; default the DMP's ``dt_``.

    """

    def __init__(self, dmp: DMP, dt: Optional[float] = None):
        self.dmp = dmp
        self.dt = float(dmp.dt_ if dt is None else dt)
        if not np.isfinite(self.dt) or self.dt <= 0:
            raise ValueError(f'dt must be a positive number of seconds, got {dt}')

    def simulate(self, start, duration, t_eval=None, goal=None, goal_radius=None,
                 push=None) -> Rollout:
        """
        Run the DMP open loop from ``start`` (n,) for ``duration`` s.

        Parameters
        ----------
        start
            (n,) start position; the DMP starts at rest there.
        duration
            s to run.
        t_eval
            optional (K,) times in [0, duration] s to report (linear interpolation
            between executor steps); default every step.
        goal, goal_radius
            when given, stop when ``|y - goal| < goal_radius``; the entry
            time and point are interpolated linearly between the two steps around it.
        push
            optional ``(time s, displacement (n,))``: the position is moved by it at the first
            step at or after that time, its velocity and the DMP's phase run on (a push).

        Returns
        -------
            A Rollout with positions and the DMP's own velocities.

        """
        start = np.array(start, dtype=float).reshape(-1)
        n = self.dmp.n_dims
        if start.shape != (n,) or not np.all(np.isfinite(start)):
            raise ValueError(f'start must be a finite ({n},) vector, got {start}')
        duration, t_eval = check_horizon(duration, t_eval)
        goal, goal_radius = check_goal(goal, goal_radius, n)
        dmp = self.dmp
        dmp.dt_ = self.dt
        dmp.configure(start_y=start.copy(), start_yd=np.zeros(n), start_ydd=np.zeros(n))
        dmp.reset()
        n_steps = int(np.ceil(duration / self.dt - 1e-9))
        times = [0.0]
        ys, yds = [start.copy()], [np.zeros(n)]
        reached, time_to_goal = False, float('nan')
        if goal_radius is not None and np.linalg.norm(start - goal) < goal_radius:
            reached, time_to_goal = True, 0.0
            n_steps = 0
        y, yd = start.copy(), np.zeros(n)
        push_time, push_by = (np.inf, None) if push is None else (float(push[0]), push[1])
        for k in range(1, n_steps + 1):
            y, yd = dmp.step(y, yd)
            t = min(k * self.dt, duration)
            if t >= push_time - 1e-12:      # the executor's own state is what moves on
                dmp.current_y = dmp.current_y + np.asarray(push_by, dtype=float)
                y, push_time = np.copy(dmp.current_y), np.inf
            if goal_radius is not None:
                dist = np.linalg.norm(y - goal)
                if dist < goal_radius:
                    before = np.linalg.norm(ys[-1] - goal)
                    frac = (before - goal_radius) / max(before - dist, 1e-300)
                    time_to_goal = times[-1] + frac * (t - times[-1])
                    times.append(time_to_goal)
                    ys.append(ys[-1] + frac * (y - ys[-1]))
                    yds.append(yds[-1] + frac * (yd - yds[-1]))
                    reached = True
                    break
            times.append(t)
            ys.append(y)
            yds.append(yd)
        times, ys, yds = np.array(times), np.array(ys), np.array(yds)
        if t_eval is not None:
            keep = t_eval[t_eval <= times[-1]]
            out_y = _interp(keep, times, ys)
            out_yd = _interp(keep, times, yds)
            if reached and (keep.size == 0 or keep[-1] < time_to_goal):
                keep = np.append(keep, time_to_goal)
                out_y = np.vstack([out_y, ys[-1:]])
                out_yd = np.vstack([out_yd, yds[-1:]])
            times, ys, yds = keep, out_y, out_yd
        finite = bool(np.all(np.isfinite(ys)))
        return Rollout(times, ys, reached, time_to_goal, finite,
                       'goal reached' if reached else 'horizon reached', yds)

    def velocities(self, result: Rollout) -> np.ndarray:
        """(K, n) the DMP's velocities along a rollout it produced."""
        return result.velocities


def _interp(at: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, times, values[:, k]) for k in range(values.shape[1])],
                    axis=1).reshape(len(at), values.shape[1])


def evaluate_dmp(train_demos, test_demos, goal, goal_radius: float = 1.0, grid_size: int = 4,
                 progress: Optional[Callable[[str], None]] = None,
                 n_weights_per_dim: int = DEFAULT_N_WEIGHTS) -> dict:
    """
    Train the DMP baseline and score it with the paper's metrics.

    Parameters
    ----------
    train_demos
        the training demonstrations (the DMP learns their average).
    test_demos
        the held-out demonstrations.
    goal
        (n,) goal, demo unit; the DMP's goal for every start.
    goal_radius, grid_size, progress
        as :func:`metrics.evaluate_system`.
    n_weights_per_dim
        forcing term basis functions per dimension.

    Returns
    -------
        The metrics dict (keys ``metrics.METRIC_KEYS``) plus ``TrainingTime`` (s): the wall-clock
        time of :func:`fit_dmp`.

    """
    fit = fit_dmp(train_demos, goal, n_weights_per_dim)
    result = evaluate_system(DMPSystem(fit.dmp), train_demos, test_demos, goal, goal_radius,
                             grid_size, progress)
    result['TrainingTime'] = fit.training_time
    return result


def _wxyz(q: np.ndarray) -> np.ndarray:
    """ROS ``[x, y, z, w]`` quaternions (..., 4) in pytransform3d's ``[w, x, y, z]``."""
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _xyzw(q: np.ndarray) -> np.ndarray:
    """pytransform3d's ``[w, x, y, z]`` quaternions (..., 4) in ROS ``[x, y, z, w]``."""
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


@dataclass(frozen=True)
class CartesianDMPFit:
    """
    A Cartesian DMP (position and quaternion) trained on an average pose demonstration.

    Attributes
    ----------
        dmp: the trained ``movement_primitives.dmp.CartesianDMP``.
        times: (S,) s, the average's time base.
        average: (S, 6) the averaged training pose states (``space``'s).
        training_time: wall-clock s for encoding, averaging and imitation.

    """

    dmp: object
    times: np.ndarray
    average: np.ndarray
    training_time: float


def fit_cartesian_dmp(train_demos, space, goal=None,
                      n_weights_per_dim: int = DEFAULT_N_WEIGHTS) -> CartesianDMPFit:
    """
    Train one ``CartesianDMP`` on the average of pose demonstrations, as :func:`fit_dmp`.

    The demonstrations are averaged in ``space``'s pose states (position and scaled rotation
    vector from the goal orientation: an average of rotations that stays a rotation, with no
    hemisphere flips), then decoded to quaternions for the DMP's quaternion system.

    Parameters
    ----------
    train_demos
        validated Demonstrations with orientations (T, 4).
    space
        a ``PoseSpace`` with orientation axes and three position axes.
    goal
        (3,) goal position; default the average's last one. The goal orientation is the
        space's.
    n_weights_per_dim
        radial basis functions per dimension of each forcing term, as :func:`fit_dmp`.

    """
    from movement_primitives.dmp import CartesianDMP

    demos = validate_demonstrations(train_demos)
    tic = time.perf_counter()
    times, average = average_demonstration(space.encode(demos))
    poses = np.hstack([average[:, :3], _wxyz(space.orientations(average))])
    dmp = CartesianDMP(execution_time=float(times[-1]), dt=float(times[1] - times[0]),
                       n_weights_per_dim=int(n_weights_per_dim))
    dmp.imitate(times, poses)
    goal_position = average[-1, :3] if goal is None else np.asarray(goal, dtype=float)
    dmp.configure(goal_y=np.concatenate([goal_position, _wxyz(space.goal_orientation)]))
    return CartesianDMPFit(dmp, times, average, time.perf_counter() - tic)


class CartesianDMPSystem:
    """
    A trained ``CartesianDMP`` as a system on a ``PoseSpace``'s states, run open loop.

    Parameters
    ----------
    dmp
        a trained ``CartesianDMP``; its goal is the attractor.
    space
        the ``PoseSpace`` whose states the system takes and returns.

    """

    def __init__(self, dmp, space):
        self.dmp, self.space = dmp, space

    def simulate(self, start, duration, t_eval=None) -> Rollout:
        """
        Run the DMP from the pose state ``start`` (6,) for ``duration`` s, at rest there.

        Returns a Rollout of pose states (linear interpolation between executor steps at
        ``t_eval``, default every step) and their rates.
        """
        start = np.asarray(start, dtype=float).reshape(-1)
        duration, t_eval = check_horizon(duration, t_eval)
        dmp = self.dmp
        y = np.concatenate([start[:3], _wxyz(self.space.orientations(start))])
        yd = np.zeros(6)
        dmp.configure(start_y=y.copy(), start_yd=yd.copy(), start_ydd=np.zeros(6))
        dmp.reset()
        n_steps = int(np.ceil(duration / dmp.dt_ - 1e-9))
        times, poses = [0.0], [y.copy()]
        for k in range(1, n_steps + 1):
            y, yd = dmp.step(y, yd)
            times.append(min(k * dmp.dt_, duration))
            poses.append(y.copy())
        times, poses = np.array(times), np.array(poses)
        states = self.space.states(poses[:, :3], _xyzw(poses[:, 3:]))
        if t_eval is not None:
            states = _interp(t_eval, times, states)
            times = t_eval
        rates = np.gradient(states, times, axis=0)
        return Rollout(times, states, False, float('nan'), bool(np.all(np.isfinite(states))),
                       'horizon reached', rates)
