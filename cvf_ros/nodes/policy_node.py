"""
cvf_policy: serves a learned contracting vector field as a velocity controller.

Every ``1 / rate_hz`` seconds (a fixed-rate loop in its own thread) it reads the latest
``pose``, evaluates the field there and publishes the velocity as ``cmd_vel``
(geometry_msgs/TwistStamped, in the frame of the pose, metres per second on the axes ``dims``,
zero elsewhere). With the orientation axes ``rx, ry, rz`` in ``dims`` the field also turns the
end effector: ``twist.angular`` is the world-frame angular velocity (rad/s) towards the goal
orientation, limited by ``max_angular_speed`` and ``max_angular_accel`` as the linear part is
by its own limits. The command is clamped to
``max_linear_speed`` (direction kept) and changes by at most ``max_linear_accel / rate_hz`` per
tick, whatever happens: a model swap, a goal change, enable/disable and stale poses all go
through the same ramp. It ramps to zero, within the same limit, when there is no model, the
pose is older than ``pose_timeout``, the pose is within ``goal_tolerance`` of the attractor
(and, with orientation, within ``goal_angle_tolerance`` of its orientation), or ``~/enable``
was called with false. Poses and goals with non-finite values, a zero-norm
quaternion (with orientation: any quaternion that is not unit) or (with ``frame_id`` set)
another frame are ignored with a throttled warning; a
model that is corrupt, truncated, of another format version, dims or frame is refused with the
reason logged, and the previous model keeps running. With ``model_key_file`` set, a model is
also refused, with one warning naming its publisher, unless it is signed with that key and its
model counter is newer than that of the model in use (``cvf_ros.learning.signing``); model
messages larger than ``max_model_bytes`` are refused before they are deserialized.

A model comes from ``model_path`` at start-up and on ``~/reload``, or as bytes on the
transient-local ``model`` topic; each is built and checked completely, then swapped in with one
reference assignment, so the timer never sees a half-built model. ``goal`` moves the attractor
(and, with orientation, turns the goal orientation to the goal pose's);
on a model swap (topic or ``~/reload``) ``goal_on_new_model`` decides: ``keep`` (default) moves
the new model to that goal too, ``reset`` drops it for the new model's own goal; either way the
log says which goal is in use. ``~/predicted_path`` shows the rollout of the closed
loop (its mode and clock stepped along) from the current pose, computed in a background thread
at most 10 times a second so that it never delays the command timer; the same thread publishes
``~/markers`` (latched): the field around the robot and the goal, redrawn when the model or
goal changed or the robot moved half a grid spacing.

Frames (no tf2 here): poses and goals must be in ``frame_id``, or when it is empty in the frame
the model was trained in; others are ignored, said once per frame and counted on
``/diagnostics``. Limits: the speed limit is ``min(max_linear_speed, speed_margin x`` the
model's demonstrated peak speed ``)``; below the demonstrated peak acceleration the field is
served slower, at ``sqrt(max_linear_accel / peak)`` of its speed, so that the robot keeps the
demonstrated path instead of lagging the field off it (``cvf_ros.control.speed_limits``; with
orientation also below a demonstrated peak speed or angular acceleration); at
each model load the node warns when ``max_linear_speed`` or ``max_linear_accel`` is below what
the demonstrations needed.
``start_enabled`` false starts with zero twists until ``~/enable``. ``/diagnostics`` reports
the command rate, pose age, model, state and mode once a second.

The logic of a tick, the closed loop and model admission are ``cvf_ros.control``; this node
converts messages to numpy arrays for it and its results back to messages.

With ``global_convergence`` (default true) it commands the closed loop of
``cvf_ros.learning.convergence``, which reaches the goal from any pose: the learned field for
the model's trust time (2 mean demonstration durations) from each start (a new model, goal,
enable, or the first fresh pose after a stale one), then, unless the pose is in the certified
region, the field with the minimal Lyapunov correction, until it is; there the learned field.
"""

import math
import os
import re
import sys
import threading
import time

from cvf_ros.control.admission import far_goal_note, ModelSlot, summary, UntrustedModel
from cvf_ros.control.field_view import field_grid, ViewChange
from cvf_ros.control.frames import FrameGate
from cvf_ros.control.pacing import TickSlices
from cvf_ros.control.policy import NODE_DEFAULTS, PolicyController, served_limits
from cvf_ros.control.speed_limits import served_text
from cvf_ros.control.status import hertz, RateMeter, seconds, Status, WARN
from cvf_ros.data.axes import dims_rejection
from cvf_ros.learning.pose_space import split_dims
from cvf_ros.nodes.conversions import (pose_to_position, pose_to_position_and_orientation,
                                       rollout_to_path, velocity_to_twist)
from cvf_ros.nodes.params import declare_or_exit, Spec
from cvf_ros.nodes.ros_views import (clear_markers, diagnostic_array, field_markers,
                                     markers_qos)
from cvf_ros.nodes.runtime import (event_executor_or_default, guarded, model_qos, pose_qos,
                                   run)
from cvf_ros.nodes.trust import (DEFAULT_MAX_MODEL_BYTES, key_or_exit, MODEL_MESSAGE_FRAMING,
                                 publishers_of, RefusalLog)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

# The command loop reads rate_hz once a period, so the floor also bounds how long a new rate
# waits for the old period to end.
MIN_RATE_HZ = 10.0

PARAMETERS = (
    Spec('model_path', '', 'Model file loaded at start-up and by ~/reload; empty: wait for a '
         'model on the model topic.'),
    Spec('rate_hz', NODE_DEFAULTS['rate_hz'], 'cmd_vel publishing rate, Hz; at least '
         f'{MIN_RATE_HZ:g}, since robots time out velocity commands that come slower (and a '
         'new rate is taken up after the current period).', minimum=MIN_RATE_HZ,
         maximum=2000.0),
    Spec('dims', ['x', 'y', 'z'], 'Axes of the pose the field lives on: names out of x, y, z, '
         'then optionally rx, ry, rz (the orientation, as the rotation vector from the goal '
         'orientation); must match the model.', item_type=str, read_only=True,
         check=dims_rejection),
    Spec('max_linear_speed', NODE_DEFAULTS['max_linear_speed'], 'Cap on the speed of cmd_vel, '
         'm/s (direction kept); the limit in use is min(this, speed_margin x the demonstrated '
         'peak speed of the model). With orientation in dims, below that peak the whole pose '
         'command is served slower instead, its linear and angular parts in step.',
         positive=True),
    Spec('speed_margin', NODE_DEFAULTS['speed_margin'], 'The speed limit in units of the '
         "model's demonstrated peak speed (capped by max_linear_speed); 0 = max_linear_speed "
         'alone.', minimum=0.0),
    Spec('max_linear_accel', NODE_DEFAULTS['max_linear_accel'], 'Limit on the change of '
         "cmd_vel, m/s^2 (applied per tick); below the model's demonstrated peak "
         'acceleration the field is served slower, at sqrt(this / that peak) of its speed, so '
         'that the robot keeps the demonstrated path and takes longer.', positive=True),
    Spec('max_angular_speed', NODE_DEFAULTS['max_angular_speed'], 'Cap on the angular speed '
         'of cmd_vel, rad/s (axis kept), with orientation in dims; the limit in use is '
         "min(this, speed_margin x the model's demonstrated peak angular speed); below that "
         'peak the whole pose command is served slower, as for max_linear_speed.',
         positive=True),
    Spec('max_angular_accel', NODE_DEFAULTS['max_angular_accel'], 'Limit on the change of the '
         'angular command, rad/s^2 (applied per tick); served slower below the demonstrated '
         'peak as max_linear_accel is (the slower of the two applies).', positive=True),
    Spec('pose_timeout', NODE_DEFAULTS['pose_timeout'], 'A pose older than this (s) is stale: '
         'cmd_vel ramps to zero.', positive=True),
    Spec('goal_tolerance', NODE_DEFAULTS['goal_tolerance'], 'Within this distance (m) of the '
         'attractor cmd_vel ramps to zero.', minimum=0.0),
    Spec('goal_angle_tolerance', NODE_DEFAULTS['goal_angle_tolerance'], 'With orientation in '
         'dims: cmd_vel ramps to zero only once also within this angle (rad) of the goal '
         'orientation.', minimum=0.0),
    Spec('global_convergence', True, 'Command the closed loop that reaches the goal from any '
         'pose (the learned field for the trust time after each start, then the Lyapunov-'
         'corrected field until the pose is in the certified region, then the learned field); '
         'false: the learned field only.', read_only=True),
    Spec('frame_id', '', 'Frame that pose and goal must be in, and that a model must have been '
         'trained in if it names one; empty: the frame the model was trained in (any, for a '
         'model that names none). Also the cmd_vel frame before a pose arrived.',
         read_only=True),
    Spec('start_enabled', True, 'Command from the start; false: zero twists until ~/enable '
         'true.', read_only=True),
    Spec('goal_on_new_model', 'keep', 'What a goal from the goal topic does on a model swap '
         '(model topic or ~/reload): keep (the new model is moved to it) or reset (the new '
         "model's own goal).", choices=('keep', 'reset')),
    Spec('thread_priority', 50, 'SCHED_FIFO priority of the cmd_vel thread (as the ros2_control '
         'controller_manager); 0: normal scheduling. Falls back to normal with a warning when '
         'the system does not allow it.', minimum=0, maximum=99, read_only=True),
    Spec('prediction_rate_hz', 10.0, 'Rate of ~/predicted_path, Hz; 0 disables it.',
         minimum=0.0, maximum=10.0),
    Spec('prediction_horizon', 10.0, 'Duration of the ~/predicted_path rollout, s.',
         positive=True),
    Spec('prediction_steps', 100, 'Integration steps of the ~/predicted_path rollout.',
         minimum=2, maximum=2000),
    Spec('model_key_file', '', 'Ed25519 key (PEM; the public key, or the private one) that '
         'every model must be signed with, from the model topic, model_path and ~/reload, '
         'with a model counter newer than that of the model in use; empty: models are not '
         'checked (anyone who can publish on model commands the robot).', read_only=True),
    Spec('max_model_bytes', DEFAULT_MAX_MODEL_BYTES, 'Model messages larger than this '
         '(bytes, serialized) are refused before they are decoded; the default fits the '
         'largest model the trainer is sized for (32 dimensions, 300 features).',
         minimum=1024),
)

# Periods missed in a stall of up to this many seconds are made up (published back to back, each
# from the latest pose); after a longer stall the schedule restarts from now. Virtual machines
# and loaded hosts deschedule processes for some tenths of a second now and then.
MAX_CATCH_UP_S = 0.25

CMD_VEL_DEPTH = 100

# Each kind of bad pose or goal is warned about at most this often (rclpy's throttle is per call
# site, so a flood of NaN poses would hide the one pose in the wrong frame).
WARN_PERIOD_S = 2.0
_KIND = re.compile(r"\[.*?\]|'.*?'|[-+]?\b\d[\d.e+-]*")

# The prediction thread holds the GIL for many short numpy calls; a short switch interval lets
# the executor thread take it back within a fraction of a command period.
GIL_SWITCH_INTERVAL = 2e-4


class PolicyNode(Node):
    """Publishes cmd_vel from the learned field at rate_hz; see the module docstring."""

    def __init__(self):
        super().__init__('cvf_policy')
        self.params = declare_or_exit(self, PARAMETERS)
        self._dims = list(self.params['dims'])
        index, self._orientation = split_dims(self._dims)
        self._index = list(index)
        # (position (3,), frame_id, monotonic receipt time, quaternion (4,) or None); replaced,
        # never mutated.
        self._pose = None
        self._models = ModelSlot(self._dims, self.params['frame_id'],
                                 self.params['global_convergence'],
                                 key=key_or_exit(self, self.params['model_key_file']),
                                 keep_goal=self.params['goal_on_new_model'] == 'keep')
        self._refusals = RefusalLog(self.get_logger().warn)
        self._frames = FrameGate(self.params['frame_id'])
        limits, self._fitted, self._turning = served_limits(None, self.params,
                                                            self._orientation)
        self._controller = PolicyController(
            self._models, limits,
            report=lambda message: self.get_logger().error(message, throttle_duration_sec=2.0),
            enabled=self.params['start_enabled'], limits_for=self._limits_for)
        self._warned = {}                    # kind of bad input -> when last warned
        self._slices = TickSlices()
        self._ticks, self._poses = RateMeter(), RateMeter()
        self._view = ViewChange()

        # Reliable (what velocity controllers subscribe with) but deep: a reliable writer
        # blocks in publish while its history is full of unacknowledged samples, and a
        # subscriber stalled for 0.2 s must not stall the command loop.
        self._cmd_pub = self.create_publisher(TwistStamped, 'cmd_vel', CMD_VEL_DEPTH)
        self._path_pub = self.create_publisher(Path, '~/predicted_path', 1)
        # Sensor-data QoS (best effort) with depth 1: under a flood the executor takes the
        # newest pose instead of working through a backlog of stale ones.
        self.create_subscription(PoseStamped, 'pose', guarded(self._on_pose), pose_qos(1))
        # Serialized (raw): an oversize message is refused from its length, before it is
        # deserialized or decoded.
        self._model_sub = self.create_subscription(UInt8MultiArray, 'model',
                                                   guarded(self._on_model), model_qos(),
                                                   raw=True)
        self.create_subscription(PoseStamped, 'goal', guarded(self._on_goal), 10)
        self.create_service(SetBool, '~/enable', guarded(self._on_enable))
        self.create_service(Trigger, '~/reload', guarded(self._on_reload))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._markers_pub = self.create_publisher(MarkerArray, '~/markers', markers_qos())
        self.create_timer(1.0, guarded(self._publish_diagnostics))
        self.params.on_change(self._on_parameters)

        if self.params['model_path']:
            previous = self._models.current
            self._log_load(*self._models.load(self.params['model_path']), failure='warn',
                           previous=previous)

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
        limits, model = self._controller.limits, self._models.current
        self.get_logger().info(
            ('commanding ' if self._controller.enabled else 'stopped (start_enabled false), ')
            + f'{self._dims} at {limits.rate_hz:g} Hz, '
            f'max {limits.max_speed:g} m/s, {limits.max_accel:g} m/s^2; '
            + ('model ' + model.source if model else 'waiting for a model'))

    # -- settings ------------------------------------------------------------------------------

    def _limits_for(self, model):
        """Return the limits of the parameters for ``model`` (the command loop's, on a swap)."""
        return served_limits(getattr(model.base, 'annotations', None), self.params,
                             self._orientation)[0]

    def _fit_limits(self, warn: bool) -> None:
        """Derive the limits from the parameters and the model in use; log them (warnings)."""
        model = self._models.current
        annotations = getattr(model.base, 'annotations', None) if model else None
        limits, self._fitted, self._turning = served_limits(annotations, self.params,
                                                            self._orientation)
        # One reference: the command loop picks the new limits up on its next tick (a model
        # swapped in since is given its own there).
        self._controller.set_limits(limits, model)
        if warn:
            for fitted in (self._fitted, self._turning) if self._orientation else (
                    self._fitted,):
                self.get_logger().info(fitted.text)
                for warning in fitted.warnings:
                    self.get_logger().warn(warning)
            if limits.time_scale < 1.0:
                self.get_logger().info(served_text(limits.time_scale))

    def _on_parameters(self, names) -> None:
        old_rate = self._controller.limits.rate_hz
        self._models.keep_goal = self.params['goal_on_new_model'] == 'keep'
        self._fit_limits(warn=bool({'max_linear_speed', 'max_linear_accel', 'speed_margin',
                                    'max_angular_speed', 'max_angular_accel'} & set(names)))
        if self._controller.limits.rate_hz != old_rate:
            self.get_logger().info(f'rate_hz is now {self._controller.limits.rate_hz:g}')

    # -- the hot path --------------------------------------------------------------------------

    def _command_loop(self) -> None:
        """Call _tick every 1 / rate_hz s on a fixed schedule, catching up after short delays."""
        self._set_realtime(self.params['thread_priority'], 'cmd_vel')
        deadline = time.monotonic()
        while not self._stop.is_set():
            period = 1.0 / self._controller.limits.rate_hz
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
            self._slices.tick_done()     # an Event.set: the prediction may run its next slice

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
        """Read the latest pose, let the controller command, publish: nothing else."""
        pose = self._pose
        self._ticks.count += 1      # RateMeter.tick without the clock read: the hot path
        if pose is not None:
            expected = self._frames.expected(self._models.current)
            if expected and pose[1] != expected:
                pose = None     # received before a model of another frame came in
        if pose is None:
            command = self._controller.command(None, None, time.monotonic())
        else:
            command = self._controller.command(pose[0][self._index], pose[2], time.monotonic(),
                                               pose[3])
        frame = pose[1] if pose is not None else self.params['frame_id']
        self._cmd_pub.publish(velocity_to_twist(
            command, self._dims, self.get_clock().now().to_msg(), frame))

    # -- inputs --------------------------------------------------------------------------------

    def _in_frame(self, what: str, frame: str) -> bool:
        accepted, message = self._frames.check(what, frame, self._models.current)
        if message is not None:
            self.get_logger().warn(message)
        return accepted

    def _read_pose(self, msg: PoseStamped):
        """Return (position (3,), quaternion (4,) or None without orientation); ValueError."""
        if self._orientation:
            return pose_to_position_and_orientation(msg)
        return pose_to_position(msg), None

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            position, orientation = self._read_pose(msg)
        except ValueError as error:
            self._warn_throttled(f'ignoring pose: {error}')
            return
        if not self._in_frame('pose', msg.header.frame_id):
            return
        now = time.monotonic()
        self._poses.tick(now)
        self._pose = (position, msg.header.frame_id, now, orientation)

    def _on_model(self, raw: bytes) -> None:
        previous = self._models.current
        keeping = 'the current one' if previous else 'no model'
        limit = self.params['max_model_bytes']
        if len(raw) > limit + MODEL_MESSAGE_FRAMING:
            self._refusals.refuse('oversize', lambda: (
                f'refused a model message of {len(raw)} bytes from '
                f'{publishers_of(self, self._model_sub.topic_name)}: larger than '
                f'max_model_bytes {limit}; keeping {keeping}'))
            return
        try:
            data = bytes(deserialize_message(raw, UInt8MultiArray).data)
            model = self._models.install_bytes(data, f'from the model topic '
                                               f'({len(data)} bytes)')
        except UntrustedModel as error:
            reason = str(error)
            self._refusals.refuse('untrusted ' + _KIND.sub('', reason), lambda: (
                f'refused untrusted model from the model topic, from '
                f'{publishers_of(self, self._model_sub.topic_name)}: {reason}; keeping '
                f'{keeping}'))
            return
        except Exception as error:  # ModelFileError, AdmissionError, anything from a bad file
            self.get_logger().error(f'rejected model from the model topic: {error}; keeping '
                                    + keeping)
            return
        if model is None:
            self.get_logger().info('the model from the model topic is the one in use')
            return
        self.get_logger().info(f'model {model.source} in use: {summary(model.base)}')
        self._model_swapped(model, previous)

    def _model_swapped(self, model, previous) -> None:
        """Say which goal and frame a new model uses, and fit the limits to it."""
        own = [round(float(v), 6) for v in model.base.goal_]
        goal = [round(float(v), 6) for v in model.goal]
        if own != goal:
            self.get_logger().info(f'attractor kept at {goal} from the goal topic '
                                   f"(goal_on_new_model: keep); the model's own goal is {own}")
            self._warn_far_goal(model)
        elif previous is not None and not self._models.keep_goal:
            self.get_logger().info(f"attractor at the new model's own goal {own} "
                                   '(goal_on_new_model: reset)')
        frame = self._frames.expected(model)
        self.get_logger().info(f'poses and goals must be in frame {frame!r}' if frame else
                               'the model names no frame: poses in any frame are used')
        self._fit_limits(warn=True)

    def _on_goal(self, msg: PoseStamped) -> None:
        try:
            position, orientation = self._read_pose(msg)
        except ValueError as error:
            self._warn_throttled(f'ignoring goal: {error}')
            return
        if not self._in_frame('goal', msg.header.frame_id):
            return
        goal = position[self._index]
        named = goal.tolist() + ([] if orientation is None else
                                 [f'orientation {[round(float(v), 6) for v in orientation]}'])
        try:
            moved = self._models.move_goal(goal, orientation)
        except Exception as error:
            self.get_logger().error(f'cannot move the attractor to {named}: {error}')
            return
        if moved is None:
            self.get_logger().info(f'goal {named} stored until a model arrives')
            return
        self.get_logger().info(f'attractor moved to {named}')
        self._warn_far_goal(moved)

    def _warn_far_goal(self, model) -> None:
        note = far_goal_note(model)
        if note is not None:
            self.get_logger().warn(note)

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
        self._controller.set_enabled(request.data)
        response.success = True
        response.message = 'commanding' if self._controller.enabled else 'stopped: zero twists'
        self.get_logger().info(response.message)
        return response

    def _on_reload(self, _request, response):
        path, previous = self.params['model_path'], self._models.current
        if not path:
            response.success, response.message = False, 'model_path is empty'
        else:
            response.success, response.message = self._models.load(path)
        self._log_load(response.success, response.message, previous=previous)
        return response

    def _log_load(self, ok: bool, message: str, failure: str = 'error',
                  previous=None) -> None:
        if ok:
            model = self._models.current
            self.get_logger().info(f'model {model.source} in use: {summary(model.base)}')
            self.get_logger().info(message)
            if model is not previous:   # with a key, the model in use again is no swap
                self._model_swapped(model, previous)
        elif failure == 'warn':   # one call site per severity: rclpy refuses a change
            self.get_logger().warn(message)
        else:
            self.get_logger().error(message)

    # -- predicted path (background thread) ----------------------------------------------------

    def _predict_loop(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self._publish_markers()
            except Exception as error:  # a failed view only costs one view
                self.get_logger().warn(f'field markers failed: {error}',
                                       throttle_duration_sec=5.0)
            rate = self.params['prediction_rate_hz']
            if rate <= 0.0:
                self._stop.wait(0.5)
                continue
            try:
                self._publish_prediction()
            except Exception as error:  # a failed rollout only costs one prediction
                self.get_logger().warn(f'predicted path failed: {error}',
                                       throttle_duration_sec=5.0)
            self._stop.wait(max(1.0 / rate - (time.monotonic() - started), 0.0))

    def _publish_markers(self) -> None:
        """Publish the field around the robot on ~/markers when the view changed."""
        pose, model = self._pose, self._models.current
        if pose is None or model is None:
            return
        centre = pose[0][self._index]
        if self._orientation:   # the position part of the field, at the current orientation
            centre = model.space.states(centre, pose[3])
        if not self._view.due(model, centre):
            return
        k = len(self._index)
        points, velocities, spacing = field_grid(model.field, centre, axes=k)
        stamp = self.get_clock().now().to_msg()
        self._markers_pub.publish(clear_markers(pose[1], stamp))
        self._markers_pub.publish(field_markers(
            points[:, :k], velocities[:, :k], spacing, model.goal[:k],
            [self._dims[i] for i in range(k)], pose[1], stamp, base=pose[0]))

    # -- diagnostics ---------------------------------------------------------------------------

    def _status(self) -> Status:
        now = time.monotonic()
        controller, model = self._controller, self._models.current
        status = Status('cvf_policy: command loop')
        rate = self._ticks.rate(now)
        status.add('state', controller.state)
        loop_state = model.loop.state if model is not None else None
        status.add('mode', loop_state.mode.value if loop_state is not None else 'none')
        status.add('enabled', controller.enabled)
        status.add('cmd_vel rate', hertz(rate))
        status.add('rate_hz', f'{controller.limits.rate_hz:g} Hz')
        status.add('pose rate', hertz(self._poses.rate(now)))
        pose = self._pose
        age = now - pose[2] if pose is not None else float('inf')
        status.add('pose age', seconds(age))
        status.add('model', 'none' if model is None
                   else f'{model.source}: {summary(model.base)}')
        status.add('goal', 'none' if model is None else str(model.goal.tolist()))
        if self._orientation and model is not None:
            status.add('goal orientation', str(model.space.goal_orientation.tolist()))
            status.add('angular limits', self._turning.text)
        expected = self._frames.expected(model)
        status.add('frame', repr(expected) if expected else 'any')
        status.add('limits', self._fitted.text)
        status.add('served at', f"{controller.limits.time_scale:.3g} of the field's speed")
        refused = self._frames.summary()
        status.add('refused frames', refused or 'none')
        if model is None:
            status.problem(WARN, 'no model')
        elif controller.enabled and age > controller.limits.pose_timeout:
            status.problem(WARN, f'no fresh pose (age {seconds(age)})')
        if rate == rate and rate < 0.9 * controller.limits.rate_hz:
            status.problem(WARN, f'cmd_vel at {rate:.4g} Hz of {controller.limits.rate_hz:g}')
        if refused:
            status.problem(WARN, f'refused: {refused}')
        for warning in self._fitted.warnings + (self._turning.warnings if self._turning
                                                else []):
            status.problem(WARN, warning)
        return status.finish(controller.state)

    def _publish_diagnostics(self) -> None:
        self._diagnostics_pub.publish(diagnostic_array(
            [self._status()], self.get_clock().now().to_msg()))

    def _publish_prediction(self) -> None:
        pose, now = self._pose, time.monotonic()
        if pose is None or not self._controller.is_fresh(pose[2], now):
            return
        # The closed loop's own state machine stepped along: what the robot will do from here.
        horizon, steps = self.params['prediction_horizon'], self.params['prediction_steps']
        self._slices.start()
        predicted = self._controller.predict(pose[0][self._index], now, horizon, steps,
                                             pose[3], between=self._slices)
        if predicted is None:
            return
        points, orientations = predicted
        msg = rollout_to_path(points, self._dims, self.get_clock().now().to_msg(), pose[1],
                              base=pose[0], dt=horizon / steps, orientations=orientations,
                              between=self._slices)
        self._slices()
        self._path_pub.publish(msg)

    def close(self) -> None:
        """Stop the command and prediction threads (called before the node is destroyed)."""
        self._stop.set()
        self._commander.join(timeout=2.0)
        self._predictor.join(timeout=2.0)


def main(args=None) -> int:
    """Run the cvf_policy node until shut down."""
    return run(PolicyNode, make_executor=event_executor_or_default, args=args)


if __name__ == '__main__':
    raise SystemExit(main())
