"""
cvf_policy: serves a learned contracting vector field as a velocity controller.

Every ``1 / rate_hz`` seconds (a fixed-rate loop in its own thread) it reads the latest
``pose``, evaluates the field there and publishes the velocity as ``cmd_vel``
(geometry_msgs/TwistStamped, in the frame of the pose, metres per second on the axes ``dims``,
zero elsewhere). The command is clamped to
``max_linear_speed`` (direction kept) and changes by at most ``max_linear_accel / rate_hz`` per
tick, whatever happens: a model swap, a goal change, enable/disable and stale poses all go
through the same ramp. It ramps to zero, within the same limit, when there is no model, the
pose is older than ``pose_timeout``, the pose is within ``goal_tolerance`` of the attractor, or
``~/enable`` was called with false. Poses and goals with non-finite values, a zero-norm
quaternion or (with ``frame_id`` set) another frame are ignored with a throttled warning; a
model that is corrupt, truncated, of another format version, dims or frame is refused with the
reason logged, and the previous model keeps running.

A model comes from ``model_path`` at start-up and on ``~/reload``, or as bytes on the
transient-local ``model`` topic; each is built and checked completely, then swapped in with one
reference assignment, so the timer never sees a half-built model. ``goal`` moves the attractor
(it also applies to models received later). ``~/predicted_path`` shows the rollout of the field
from the current pose, computed in a background thread at most 10 times a second so that it
never delays the command timer.

With ``global_convergence`` (default true) it commands the closed loop of
``cvf_ros.learning.convergence``, which reaches the goal from any pose: the learned field for
the model's trust time (2 mean demonstration durations) from each start (a new model, goal,
enable, or the first fresh pose after a stale one), then, unless the pose is in the certified
region, the field with the minimal Lyapunov correction, until it is; there the learned field.
"""

from dataclasses import dataclass
import math
import os
import re
import sys
import threading
import time
from typing import Optional

from cvf_ros.data.axes import dims_rejection
from cvf_ros.learning.fast_eval import FieldEvaluator
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.nodes.conversions import (check_dims, message_to_field, pose_to_position,
                                       pose_to_vector, rollout_to_path, velocity_to_twist)
from cvf_ros.nodes.params import declare_or_exit, Spec
from cvf_ros.nodes.runtime import (event_executor_or_default, guarded, model_qos, pose_qos,
                                   run)
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.node import Node
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool, Trigger


PARAMETERS = (
    Spec('model_path', '', 'Model file loaded at start-up and by ~/reload; empty: wait for a '
         'model on the model topic.'),
    Spec('rate_hz', 500.0, 'cmd_vel publishing rate, Hz.', positive=True, maximum=2000.0),
    Spec('dims', ['x', 'y', 'z'], 'Axes of the pose the field lives on (names out of x, y, z); '
         'must match the model.', item_type=str, read_only=True, check=dims_rejection),
    Spec('max_linear_speed', 0.25, 'Speed limit of cmd_vel, m/s (direction kept).',
         positive=True),
    Spec('max_linear_accel', 1.0, 'Limit on the change of cmd_vel, m/s^2 (applied per tick).',
         positive=True),
    Spec('pose_timeout', 0.2, 'A pose older than this (s) is stale: cmd_vel ramps to zero.',
         positive=True),
    Spec('goal_tolerance', 0.001, 'Within this distance (m) of the attractor cmd_vel ramps to '
         'zero.', minimum=0.0),
    Spec('global_convergence', True, 'Command the closed loop that reaches the goal from any '
         'pose (the learned field for the trust time after each start, then the Lyapunov-'
         'corrected field until the pose is in the certified region, then the learned field); '
         'false: the learned field only.', read_only=True),
    Spec('frame_id', '', 'Frame that pose and goal must be in, and that a model must have been '
         'trained in if it names one; empty: accept any. Also the cmd_vel frame before a pose '
         'arrived.', read_only=True),
    Spec('thread_priority', 50, 'SCHED_FIFO priority of the cmd_vel thread (as the ros2_control '
         'controller_manager); 0: normal scheduling. Falls back to normal with a warning when '
         'the system does not allow it.', minimum=0, maximum=99, read_only=True),
    Spec('prediction_rate_hz', 10.0, 'Rate of ~/predicted_path, Hz; 0 disables it.',
         minimum=0.0, maximum=10.0),
    Spec('prediction_horizon', 10.0, 'Duration of the ~/predicted_path rollout, s.',
         positive=True),
    Spec('prediction_steps', 100, 'Integration steps of the ~/predicted_path rollout.',
         minimum=2, maximum=2000),
)

# Periods missed in a stall of up to this many seconds are made up (published back to back, each
# from the latest pose); after a longer stall the schedule restarts from now. Virtual machines
# and loaded hosts deschedule processes for up to ~0.2 s now and then (measured on a 2-core VM).
MAX_CATCH_UP_S = 0.25

CMD_VEL_DEPTH = 100

# Each kind of bad pose or goal is warned about at most this often (rclpy's throttle is per call
# site, so a flood of NaN poses would hide the one pose in the wrong frame).
WARN_PERIOD_S = 2.0
_KIND = re.compile(r"\[.*?\]|'.*?'|[-+]?\b\d[\d.e+-]*")

# The prediction thread holds the GIL for many short numpy calls; a short switch interval lets
# the executor thread take it back within a fraction of a command period.
GIL_SWITCH_INTERVAL = 2e-4


@dataclass(frozen=True)
class ActiveModel:
    """
    Everything the timer needs about the current model, swapped as one reference.

    :param base: the field as loaded (its own attractor).
    :param field: the field in use (``base`` moved to the goal override, if any).
    :param goal: (n,) attractor of ``field``, in the pose's unit.
    :param frame_id: the frame the model was trained in ('' if unknown).
    :param source: where it came from, for logs.
    :param evaluate: (n,) -> (n,) the hot-path evaluation of ``field`` (a precompiled
        evaluator, used by the command thread only: it reuses one buffer).
    :param closed_loop: the field's GlobalField (convergence from anywhere), or None when
        ``global_convergence`` is off.
    """

    base: object
    field: object
    goal: np.ndarray
    frame_id: str
    source: str
    evaluate: object
    closed_loop: object = None


@dataclass(frozen=True)
class Limits:
    """The run-time tunable settings the timer reads, swapped as one reference."""

    rate_hz: float
    max_speed: float
    max_dv: float          # m/s per tick
    pose_timeout: float
    goal_tolerance: float


class PolicyNode(Node):
    """Publishes cmd_vel from the learned field at rate_hz; see the module docstring."""

    def __init__(self):
        super().__init__('cvf_policy')
        self.params = declare_or_exit(self, PARAMETERS)
        self._dims = list(self.params['dims'])
        self._index = list(check_dims(self._dims))
        self._model: Optional[ActiveModel] = None
        self._goal_override: Optional[np.ndarray] = None
        # (position (3,), frame_id, monotonic receipt time); replaced, never mutated.
        self._pose = None
        self._enabled = True
        # The closed loop's state: when the current start began (monotonic s; None = at the
        # next fresh pose) and whether the pose is in the certified region (the learned mode).
        self._start_time = None
        self._in_region = False
        self._command = np.zeros(len(self._dims))
        self._limits = self._make_limits()
        self._swap_lock = threading.Lock()   # serialises model/goal swaps (not the timer)
        self._warned = {}                    # kind of bad input -> when last warned

        # Reliable (what velocity controllers subscribe with) but deep: a reliable writer
        # blocks in publish while its history is full of unacknowledged samples, and a
        # subscriber stalled for 0.2 s must not stall the command loop.
        self._cmd_pub = self.create_publisher(TwistStamped, 'cmd_vel', CMD_VEL_DEPTH)
        self._path_pub = self.create_publisher(Path, '~/predicted_path', 1)
        # Sensor-data QoS (best effort) with depth 1: under a flood the executor takes the
        # newest pose instead of working through a backlog of stale ones.
        self.create_subscription(PoseStamped, 'pose', guarded(self._on_pose), pose_qos(1))
        self.create_subscription(UInt8MultiArray, 'model', guarded(self._on_model), model_qos())
        self.create_subscription(PoseStamped, 'goal', guarded(self._on_goal), 10)
        self.create_service(SetBool, '~/enable', guarded(self._on_enable))
        self.create_service(Trigger, '~/reload', guarded(self._on_reload))
        self.params.on_change(self._on_parameters)

        if self.params['model_path']:
            ok, message = self._load_file(self.params['model_path'])
            if ok:
                self.get_logger().info(message)
            else:
                self.get_logger().warn(message)

        sys.setswitchinterval(GIL_SWITCH_INTERVAL)
        self._stop = threading.Event()
        # The command loop has its own thread with a fixed-rate schedule rather than an rclpy
        # timer: the executor adds up to milliseconds of latency under load and rcl timers drop
        # the periods they miss, which costs more than 5 % of the ticks at 500 Hz.
        self._commander = threading.Thread(target=self._command_loop, daemon=True,
                                           name='cmd_vel')
        self._predictor = threading.Thread(target=self._predict_loop, daemon=True,
                                           name='predicted_path')
        self._commander.start()
        self._predictor.start()
        self.get_logger().info(
            f'commanding {self._dims} at {self._limits.rate_hz:g} Hz, '
            f'max {self._limits.max_speed:g} m/s, {self.params["max_linear_accel"]:g} m/s^2; '
            + ('model ' + self._model.source if self._model else 'waiting for a model'))

    # -- settings ------------------------------------------------------------------------------

    def _make_limits(self) -> Limits:
        p = self.params
        return Limits(rate_hz=p['rate_hz'], max_speed=p['max_linear_speed'],
                      max_dv=p['max_linear_accel'] / p['rate_hz'],
                      pose_timeout=p['pose_timeout'], goal_tolerance=p['goal_tolerance'])

    def _on_parameters(self, names) -> None:
        old_rate = self._limits.rate_hz
        self._limits = self._make_limits()   # the command loop picks it up on its next tick
        if self._limits.rate_hz != old_rate:
            self.get_logger().info(f'rate_hz is now {self._limits.rate_hz:g}')

    def _expected_frame(self) -> str:
        return self.params['frame_id']

    # -- the hot path --------------------------------------------------------------------------

    def _command_loop(self) -> None:
        """Call _tick every 1 / rate_hz s on a fixed schedule, catching up after short delays."""
        self._set_realtime(self.params['thread_priority'], 'cmd_vel')
        deadline = time.monotonic()
        while not self._stop.is_set():
            period = 1.0 / self._limits.rate_hz
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            elif delay < -MAX_CATCH_UP_S:
                deadline = time.monotonic()   # a long stall: resume rather than burst
            try:
                self._tick()
            except Exception as error:   # e.g. the context is shut down while stopping
                if self._stop.is_set() or not self.context.ok():
                    return
                self.get_logger().error(f'command tick failed: {error}',
                                        throttle_duration_sec=2.0)

    def _set_realtime(self, priority: int, name: str) -> None:
        """Run the calling thread with SCHED_FIFO at ``priority`` if the system allows it."""
        if priority <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as error:   # no CAP_SYS_NICE / rtprio, or not Linux
            self.get_logger().warn(f'cannot run the {name} thread with SCHED_FIFO priority '
                                   f'{priority} ({error}); it runs with normal scheduling')
            return
        self.get_logger().info(f'{name} thread runs with SCHED_FIFO priority {priority}')

    def _tick(self) -> None:
        """Read the latest pose, evaluate the field, clamp, publish: nothing else."""
        limits = self._limits
        model = self._model
        pose = self._pose
        target = None
        now = time.monotonic()
        if (self._enabled and model is not None and pose is not None
                and now - pose[2] <= limits.pose_timeout):
            x = pose[0][self._index]
            if math.dist(x, model.goal) > limits.goal_tolerance:
                target = self._evaluate(self._closed_loop_velocity(model, x, now), x)
                if target is not None:
                    speed = math.hypot(*target)
                    if speed > limits.max_speed:
                        target = target * (limits.max_speed / speed)
        else:
            self._start_time = None   # no model, stale pose or disabled: the next is a new start
        # Ramp towards the target (zero when there is none) within the acceleration limit.
        change = -self._command if target is None else target - self._command
        size = math.hypot(*change)
        if size > limits.max_dv:
            change = change * (limits.max_dv / size)
        command = self._command + change
        # The ramp alone keeps the speed limit, except right after max_linear_speed was lowered
        # at run time: the speed limit wins then (as ros2_control's speed limiter does).
        speed = math.hypot(*command)
        if speed > limits.max_speed:
            command = command * (limits.max_speed / speed)
        self._command = command
        frame = pose[1] if pose is not None else self._expected_frame()
        self._cmd_pub.publish(velocity_to_twist(
            self._command, self._dims, self.get_clock().now().to_msg(), frame))

    def _closed_loop_velocity(self, model: ActiveModel, x: np.ndarray, now: float):
        """Return the callable that commands at ``x``: the learned field or the corrected one."""
        loop = model.closed_loop
        if loop is None:
            return model.evaluate
        if self._start_time is None:
            self._start_time, self._in_region = now, False
        if now - self._start_time <= loop.trust_seconds:
            return model.evaluate
        self._in_region = loop.update_mode(x, self._in_region)
        return model.evaluate if self._in_region else loop.corrected

    def _evaluate(self, field, x: np.ndarray) -> Optional[np.ndarray]:
        try:
            velocity = np.asarray(field(x), dtype=float).reshape(-1)
        except Exception as error:  # a broken model must not stop the timer
            self.get_logger().error(f'field evaluation failed: {error}',
                                    throttle_duration_sec=2.0)
            return None
        if velocity.shape[0] != x.shape[0] or not np.isfinite(velocity).all():
            self.get_logger().error(f'field gave {velocity.tolist()} at {x.tolist()}: ignored',
                                    throttle_duration_sec=2.0)
            return None
        return velocity

    # -- inputs --------------------------------------------------------------------------------

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            position = pose_to_position(msg, self._expected_frame())
        except ValueError as error:
            self._warn_throttled(f'ignoring pose: {error}')
            return
        self._pose = (position, msg.header.frame_id, time.monotonic())

    def _on_model(self, msg: UInt8MultiArray) -> None:
        try:
            field = message_to_field(msg)
            self._install(field, f'from the model topic ({len(msg.data)} bytes)')
        except Exception as error:  # ModelFileError, bad dims, or anything from a bad file
            self.get_logger().error(f'rejected model from the model topic: {error}; keeping '
                                    + ('the current one' if self._model else 'no model'))

    def _on_goal(self, msg: PoseStamped) -> None:
        try:
            goal = pose_to_vector(msg, self._dims, self._expected_frame())
        except ValueError as error:
            self._warn_throttled(f'ignoring goal: {error}')
            return
        with self._swap_lock:
            self._goal_override = goal
            model = self._model
            if model is None:
                self.get_logger().info(f'goal {goal.tolist()} stored until a model arrives')
                return
            try:
                self._model = self._build(model.base, model.source)
            except Exception as error:
                self.get_logger().error(f'cannot move the attractor to {goal.tolist()}: {error}')
                return
        self.get_logger().info(f'attractor moved to {goal.tolist()}')

    def _warn_throttled(self, message: str) -> None:
        """Warn at most every WARN_PERIOD_S per kind of problem (the message without values)."""
        kind = _KIND.sub('', message)
        now = time.monotonic()
        if now - self._warned.get(kind, -math.inf) < WARN_PERIOD_S:
            return
        if len(self._warned) > 100:   # random frame names must not grow this without bound
            self._warned.clear()
        self._warned[kind] = now
        self.get_logger().warn(message)

    def _on_enable(self, request, response):
        self._enabled = bool(request.data)
        self._start_time = None
        response.success = True
        response.message = 'commanding' if self._enabled else 'stopped: zero twists'
        self.get_logger().info(response.message)
        return response

    def _on_reload(self, _request, response):
        path = self.params['model_path']
        if not path:
            response.success, response.message = False, 'model_path is empty'
        else:
            response.success, response.message = self._load_file(path)
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().error(response.message)
        return response

    # -- model swaps ---------------------------------------------------------------------------

    def _load_file(self, path: str):
        """Load ``path`` and swap it in; return (ok, message). The current model stays on error."""
        try:
            field = ContractingVectorField.load(path)
            self._install(field, f'from {path}')
        except FileNotFoundError:
            return False, f'no model file at {path}; keeping ' + (
                'the current model' if self._model else 'no model')
        except Exception as error:
            return False, f'cannot use model {path}: {error}; keeping ' + (
                'the current model' if self._model else 'no model')
        return True, f'model loaded from {path}: {self._model_summary(field)}'

    def _install(self, field, source: str) -> None:
        """Check ``field`` against this node's dims, build it fully, swap it in (or raise)."""
        with self._swap_lock:
            active = self._build(field, source)
            self._model = active   # the one assignment the timer can observe
        self.get_logger().info(f'model {source} in use: {self._model_summary(field)}')

    def _build(self, field, source: str) -> ActiveModel:
        annotations = getattr(field, 'annotations', None) or {}
        model_dims = annotations.get('dims')
        if model_dims is not None and list(model_dims) != self._dims:
            raise ValueError(f'the model was trained on dims {list(model_dims)}, this node '
                             f'commands dims {self._dims}')
        n_dims = int(getattr(field, 'n_dims_', len(self._dims)))
        if n_dims != len(self._dims):
            raise ValueError(f'the model has {n_dims} dimensions, dims is {self._dims}')
        model_frame = str(annotations.get('frame_id', '') or '')
        frame = self.params['frame_id']
        if frame and model_frame and model_frame != frame:
            raise ValueError(f'the model was trained in frame {model_frame!r}, this node '
                             f'commands in frame {frame!r}')
        active_field = field
        if self._goal_override is not None:
            active_field = field.with_goal(self._goal_override)
        goal = np.asarray(active_field.goal_, dtype=float).reshape(-1)
        try:
            evaluate = FieldEvaluator(active_field, threads=1).one
        except Exception:   # a model the fast path does not know: the field itself serves
            evaluate = active_field
        # One evaluation both checks the model works and warms it up before the timer uses it.
        probe = np.asarray(evaluate(goal + 1e-3), dtype=float).reshape(-1)
        expected = np.asarray(active_field(goal + 1e-3), dtype=float).reshape(-1)
        if probe.shape != goal.shape or not np.isfinite(probe).all():
            raise ValueError(f'the model gives {probe.tolist()} near its goal')
        if not np.allclose(probe, expected, rtol=1e-9, atol=1e-12 * (1 + abs(expected).max())):
            evaluate = active_field   # the fast evaluator disagrees: use the field itself
        closed_loop = None
        if self.params['global_convergence']:
            closed_loop = active_field.global_field()
            probe = np.asarray(closed_loop.corrected(goal + 1e-3), dtype=float).reshape(-1)
            if probe.shape != goal.shape or not np.isfinite(probe).all():
                raise ValueError(f'the corrected field gives {probe.tolist()} near its goal')
        # A new model or attractor starts a new motion: the trust time runs from the next pose.
        self._start_time = None
        return ActiveModel(base=field, field=active_field, goal=goal, frame_id=model_frame,
                           source=source, evaluate=evaluate, closed_loop=closed_loop)

    @staticmethod
    def _model_summary(field) -> str:
        try:
            return field.summary()
        except Exception:
            return f'{getattr(field, "n_dims_", "?")}-D field'

    # -- predicted path (background thread) ----------------------------------------------------

    def _predict_loop(self) -> None:
        while not self._stop.is_set():
            rate = self.params['prediction_rate_hz']
            if rate <= 0.0:
                self._stop.wait(0.5)
                continue
            started = time.monotonic()
            try:
                self._publish_prediction()
            except Exception as error:  # a failed rollout only costs one prediction
                self.get_logger().warn(f'predicted path failed: {error}',
                                       throttle_duration_sec=5.0)
            self._stop.wait(max(1.0 / rate - (time.monotonic() - started), 0.0))

    def _publish_prediction(self) -> None:
        model, pose = self._model, self._pose
        if model is None or pose is None:
            return
        if time.monotonic() - pose[2] > self._limits.pose_timeout:
            return
        # The memoryless closed loop (learned field in the region, corrected outside) once the
        # trust time is over, else the learned field: what the robot will do from here.
        start = self._start_time
        trusting = model.closed_loop is None or start is None or (
            time.monotonic() - start <= model.closed_loop.trust_seconds)
        field = model.field if trusting else model.closed_loop
        points = rollout(field, pose[0][self._index], self.params['prediction_horizon'],
                         self.params['prediction_steps'], model.goal,
                         self._limits.goal_tolerance)
        steps = self.params['prediction_steps']
        msg = rollout_to_path(points, self._dims, self.get_clock().now().to_msg(), pose[1],
                              base=pose[0], dt=self.params['prediction_horizon'] / steps)
        self._path_pub.publish(msg)

    def close(self) -> None:
        """Stop the command and prediction threads (called before the node is destroyed)."""
        self._stop.set()
        self._commander.join(timeout=2.0)
        self._predictor.join(timeout=2.0)


def rollout(field, x0: np.ndarray, horizon: float, steps: int, goal: np.ndarray,
            tolerance: float) -> np.ndarray:
    """
    Integrate ``dx/dt = field(x)`` from ``x0`` with the midpoint rule.

    :param field: callable (n,) -> (n,), unit per second.
    :param x0: (n,) start.
    :param horizon: seconds to integrate.
    :param steps: number of steps of ``horizon / steps`` seconds.
    :param goal: (n,) attractor; integration stops once within ``tolerance`` of it.
    :param tolerance: distance to the goal at which to stop.
    :returns: (K, n) points, K <= steps + 1, starting with ``x0``.
    """
    dt = horizon / steps
    x = np.asarray(x0, dtype=float).copy()
    points = [x]
    for _ in range(int(steps)):
        mid = x + 0.5 * dt * np.asarray(field(x), dtype=float)
        x = x + dt * np.asarray(field(mid), dtype=float)
        if not np.isfinite(x).all():
            break
        points.append(x)
        if math.dist(x, goal) <= tolerance:
            break
    return np.array(points)


def main(args=None) -> int:
    """Run the cvf_policy node until shut down."""
    return run(PolicyNode, make_executor=event_executor_or_default, args=args)


if __name__ == '__main__':
    raise SystemExit(main())
