"""
cvf_trainer: collects demonstrations and learns a contracting vector field from them.

Demonstrations come from the bags in ``bag_paths`` (read at start-up), from ``demonstrations``
(nav_msgs/Path, one message = one demonstration, timed by ``poses[i].header.stamp``) and from
``pose`` (geometry_msgs/PoseStamped) recorded between ``~/start_recording`` and
``~/stop_recording``. Each one is validated on arrival; a bad one is rejected with its reason
(logged, and listed in the next ``~/retrain`` answer) and the good ones are kept: non-finite
values, fewer than 3 poses, stamps that do not strictly increase, zero duration, another frame,
motion along an axis that is not in ``dims`` (a demonstration of another dimension), and bags
that are missing, unreadable or whose ``bag_topic`` has another type. With the orientation axes
in ``dims`` (``['x', 'y', 'z', 'rx', 'ry', 'rz']``) the field learns the pose, and every pose's
quaternion is recorded too: a demonstration with one that is not a rotation (not finite, zero
norm, not unit) is rejected with the reason; a recorded pose with one is ignored and counted.
With ``data_dir`` set,
every demonstration received or recorded is written there as a rosbag2 before it counts as kept,
and reloaded at start-up, so a crash or restart loses nothing taught.

``~/retrain`` fits a field on every demonstration held. It runs in its own callback group on a
multi-threaded executor, so the node keeps taking demonstrations and answering the other services
meanwhile; a second ``~/retrain`` while one runs is answered at once with "busy". On success the
model is written atomically to ``model_path`` and its bytes are published on ``model``
(reliable, transient local, depth 1, so late subscribers get it); on failure the answer gives the
reason (the solver's status for a failed solve) and the previous model stays saved and
published. A kill -9 at any moment leaves ``model_path`` as the old or the new file, never a
part of one (temporary files of an interrupted write are removed at start-up).

A recording is refused at ``~/start_recording`` when more than one node publishes ``pose``, and
rejected at ``~/stop_recording`` (the reason in the answer) when a second publisher appeared
while it ran or the stream has a gap, a burst, a jump or two interleaved streams
(``cvf_ros.control.stream_checks``); the answer also counts the poses ignored and why.
``~/list_demonstrations`` describes the demonstrations held; ``~/drop_last_demonstration`` and
``~/drop_demonstration`` (the one named by the ``drop_name`` parameter: common_interfaces has no
service type that takes a string and answers success and a message) forget one, in data_dir
too. A new fit is published only through the gate (``gate_max_error``, ``gate_max_ratio``,
``cvf_ros.control.gate``); a refused one leaves the previous model saved and published (and
takes no model counter).
``/diagnostics`` carries the node's state once a second, ``~/markers`` (latched) the
demonstrations held, republished when they change.

With ``model_key_file`` (an Ed25519 private key) every model saved and published is signed,
with a model counter that only grows (``cvf_ros.learning.signing``). A Path with more than
``max_demonstration_poses`` poses is rejected from its first bytes, before it is deserialized.
"""

import array
import os
import threading
import time

from cvf_ros.blas_threads import limit_blas_threads
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer, one_line
from cvf_ros.control.fit_process import FitServer
from cvf_ros.control.status import hertz, RateMeter, seconds, Status, WARN
from cvf_ros.control.training import ModelTrainer
from cvf_ros.data.axes import AXES, dims_rejection
from cvf_ros.data.bags import DemonstrationStore, GAP_PERIODS, MIN_DEFAULT_GAP
from cvf_ros.learning.demonstrations import LONG_REST
from cvf_ros.learning.settings import estimator_settings, SETTINGS
from cvf_ros.nodes.conversions import (path_to_arrays, pose_to_position,
                                       pose_to_position_and_orientation, stamp_to_seconds)
from cvf_ros.nodes.params import declare_or_exit, Spec
from cvf_ros.nodes.ros_views import demonstration_markers, diagnostic_array, markers_qos
from cvf_ros.nodes.runtime import (event_executor_or_default, guarded, lower_priority,
                                   model_qos, pose_qos, run)
from cvf_ros.nodes.trust import DEFAULT_MAX_DEMONSTRATION_POSES, key_or_exit, path_pose_count
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import rclpy
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray


# Test hook: seconds to sleep inside the model write, after the new bytes are in the temporary
# file and before it replaces model_path, so a test can kill -9 the trainer mid-write.
WRITE_DELAY_ENV = 'CVF_TRAINER_TEST_WRITE_DELAY_S'

POSE_QUEUE_DEPTH = 1000     # recorded poses queued while the node is busy
DIAGNOSTICS_PERIOD_S = 1.0
MARKER_CHECK_PERIOD_S = 0.5
# A retrain's waiting for a running fit to end at shut-down, s (the process watchdog allows 5).
CLOSE_WAIT_S = 4.0


def estimator_spec(setting) -> Spec:
    """Return the parameter of an estimator setting (``cvf_ros.learning.settings``)."""
    bounds = {key: setting.kind(value) for key, value in
              (('minimum', setting.minimum), ('maximum', setting.maximum)) if value is not None}
    return Spec(setting.name, setting.parameter_default, setting.description,
                choices=setting.choices, **bounds)


PARAMETERS = (
    Spec('bag_paths', [], 'rosbag2 bags (directories or .mcap/.db3 files) whose demonstrations '
         'are loaded at start-up.', item_type=str, read_only=True),
    Spec('bag_topic', '/demonstrations', 'Topic read from the bags: nav_msgs/msg/Path (one '
         'demonstration per message) or geometry_msgs/msg/PoseStamped (split where the stamps '
         f'jump forward or back by more than {MIN_DEFAULT_GAP:g} s and {GAP_PERIODS:g} '
         'sampling periods; a few poses out of stamp order are ignored with a warning, a '
         'stream whose stamps are all zero is timed by when the bag received it; a '
         f'demonstration that stands still on its way for {LONG_REST:g} s or more is logged '
         'as a warning: a stream recorded in one go is one motion).', read_only=True),
    Spec('dims', ['x', 'y', 'z'], 'Axes of the poses the field is learned on (names out of x, '
         'y, z, and optionally rx, ry, rz last: the orientation); saved in the model so the '
         'policy can check it.', item_type=str,
         read_only=True, check=dims_rejection),
    Spec('frame_id', '', 'Frame demonstrations must be in; empty: the first demonstration '
         'received sets it. Saved in the model.', read_only=True),
    Spec('model_path', '', 'Where the model file is written (atomically) after each retrain; '
         'empty: only published on the model topic.', read_only=True),
    Spec('data_dir', '', 'Directory where every demonstration received or recorded is kept as '
         'a rosbag2 (one per demonstration), reloaded at start-up; empty: not persisted.',
         read_only=True),
    *(estimator_spec(setting) for setting in SETTINGS),
    Spec('train_on_start', False, 'Retrain once at start-up (after loading the bags).',
         read_only=True),
    Spec('gate_max_error', 0.95, 'A new fit is published only if its relative velocity error '
         'on its demonstrations is at most this (0: perfect, 1: no better than standing '
         'still).', positive=True),
    Spec('gate_max_ratio', 1.5, 'and only if that error is at most this many times the current '
         "model's on the same demonstrations (or within 0.05 of it); 0 = no comparison.",
         minimum=0.0),
    Spec('drop_name', '', 'Name (as ~/list_demonstrations shows it) of the demonstration '
         '~/drop_demonstration forgets.'),
    Spec('niceness', 10, 'Added to the nice value of every trainer thread at start-up, so fits '
         'yield the CPU to a control loop on the same machine; 0 = unchanged.', minimum=0,
         maximum=19, read_only=True),
    Spec('model_key_file', '', 'Ed25519 private key (PEM, readable by its owner only) that '
         'every model saved and published is signed with, with a model counter kept in '
         '<model_path>.counter; empty: models are not signed.', read_only=True),
    Spec('max_demonstration_poses', DEFAULT_MAX_DEMONSTRATION_POSES, 'A demonstrations Path '
         'with more poses is rejected (with the reason) before it is deserialized.',
         minimum=3),
)


class TrainerNode(Node):
    """Holds demonstrations, learns fields on ~/retrain, publishes them; see module docstring."""

    def __init__(self):
        super().__init__('cvf_trainer')
        self.params = declare_or_exit(self, PARAMETERS)
        self._dims = list(self.params['dims'])
        self._received = 0                       # Path messages seen, for names
        lower_priority(self.params['niceness'])
        log = self.get_logger()
        store = DemonstrationStore(self.params['data_dir']) if self.params['data_dir'] else None
        self._buffer = DemonstrationBuffer(self._dims, self.params['frame_id'], store,
                                           info=log.info, warn=log.warn)
        delay = os.environ.get(WRITE_DELAY_ENV, '')
        key = key_or_exit(self, self.params['model_key_file'])
        if key is not None and not key.can_sign:
            log.fatal(f'invalid model_key_file: {key.path} is a public key; the trainer needs '
                      'the private key to sign models')
            raise SystemExit(2)
        # Fits run in a process of their own: in this one they would share the interpreter
        # lock with the executor's threads (cvf_ros.control.fit_process).
        self._fit_server = FitServer()
        self._fit_server.start_soon(self._dims)
        self._trainer = ModelTrainer(self._buffer, self.params['model_path'],
                                     write_delay=float(delay or 0.0), progress=log.info,
                                     key=key, max_error=self.params['gate_max_error'],
                                     max_ratio=self.params['gate_max_ratio'],
                                     fit_server=self._fit_server)
        self.params.on_change(self._on_parameters)
        self._poses = RateMeter()
        if delay:
            log.warn(f'{WRITE_DELAY_ENV}={delay}: model writes are slowed (test)')

        self._model_pub = self.create_publisher(UInt8MultiArray, 'model', model_qos())
        # Serialized (raw): the pose count is read before a Path is deserialized.
        self.create_subscription(Path, 'demonstrations', guarded(self._on_raw_path), 50,
                                 raw=True)
        # Best effort (matches any pose publisher) but a deep queue: a recording keeps every
        # pose through a stall of this niced process (with depth 5 a loaded test run kept 49 of
        # 54 poses sent at 20 Hz); 1000 is 1 s at 1 kHz.
        self._listen_to_poses()
        self.create_service(Trigger, '~/start_recording', guarded(self._on_start_recording))
        self.create_service(Trigger, '~/stop_recording', guarded(self._on_stop_recording))
        self.create_service(Trigger, '~/clear_demonstrations', guarded(self._on_clear))
        self.create_service(Trigger, '~/list_demonstrations', guarded(self._on_list))
        self.create_service(Trigger, '~/drop_last_demonstration', guarded(self._on_drop_last))
        self.create_service(Trigger, '~/drop_demonstration', guarded(self._on_drop_named))
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._markers_pub = self.create_publisher(MarkerArray, '~/markers', markers_qos())
        self._markers_version = None
        self.create_timer(DIAGNOSTICS_PERIOD_S, guarded(self._publish_diagnostics))
        self.create_timer(MARKER_CHECK_PERIOD_S, guarded(self._publish_markers))
        # Reentrant, so a second call can be answered "busy" while the first one fits.
        self._retrain_group = ReentrantCallbackGroup()
        self.create_service(Trigger, '~/retrain', guarded(self._on_retrain),
                            callback_group=self._retrain_group)

        for name in self._trainer.remove_stale_temporaries():
            log.warn(f'removed {name}, left by an interrupted model write')
        self._publish_saved_model()
        for path in self.params['bag_paths']:
            loaded = self._buffer.load_bag(path, self.params['bag_topic'])
            if loaded is not None:
                log.info(loaded)
        if store is not None:
            try:
                log.info(self._buffer.load_store())
            except OSError as error:
                log.error(f'cannot read data_dir {store.directory}: {error}')
        self._start_timer = None
        if self.params['train_on_start']:
            self._start_timer = self.create_timer(0.1, self._train_on_start,
                                                  callback_group=self._retrain_group)
        log.info(f'holding {len(self._buffer)} demonstrations on {self._dims}; '
                 'call ~/retrain to learn a field')

    def _publish_saved_model(self) -> None:
        """Re-publish the model already at model_path, so policies get it after a restart."""
        path = self.params['model_path']
        try:
            data = self._trainer.load_saved()
        except Exception as error:
            self.get_logger().warn(f'not publishing the existing {path}: {error}')
            return
        if data is not None:
            self._publish(data)
            self.get_logger().info(f'published the existing model {path}')

    def _train_on_start(self) -> None:
        self._start_timer.cancel()
        ok, message = self._retrain()
        if ok:
            self.get_logger().info(f'retrain on start: {message}')
        else:
            self.get_logger().error(f'retrain on start: {message}')

    # -- demonstrations ------------------------------------------------------------------------

    def _on_raw_path(self, raw: bytes) -> None:
        limit = self.params['max_demonstration_poses']
        try:
            count = path_pose_count(raw)
        except ValueError as error:
            problem = str(error)
        else:
            problem = (f'{count} poses, more than max_demonstration_poses {limit}'
                       if count > limit else None)
        if problem is not None:
            self._buffer.reject(f'demonstrations[{self._received}]', problem)
            self._received += 1
            return
        self._on_path(deserialize_message(raw, Path))

    def _on_path(self, msg: Path) -> None:
        name = f'demonstrations[{self._received}]'
        self._received += 1
        orientations = None
        try:
            if self._buffer.has_orientation:
                positions, times, orientations = path_to_arrays(
                    msg, AXES, self._buffer.frame_id, orientations=True)
            else:
                positions, times = path_to_arrays(msg, AXES, self._buffer.frame_id)
        except ValueError as error:
            self._buffer.reject(name, error)
            return
        self._buffer.accept(positions, times, msg.header.frame_id, name,
                            orientations=orientations)

    def _listen_to_poses(self) -> None:
        """
        Subscribe to ``pose`` on a node and an events executor of their own, in a thread.

        The services need a MultiThreadedExecutor (a retrain blocks its callback), and
        rclpy's spends much of a CPU on a pose stream of a few hundred Hz (docs/speed.md);
        poses arrive whether a recording runs or not. The helper node subscribes to the name
        ``pose`` resolves to on this node, so this node's remappings apply.
        """
        self._pose_node = rclpy.create_node(f'{self.get_name()}_pose',
                                            namespace=self.get_namespace(),
                                            context=self.context,
                                            start_parameter_services=False)
        self._pose_sub = self._pose_node.create_subscription(
            PoseStamped, self.resolve_topic_name('pose'), guarded(self._on_pose),
            pose_qos(POSE_QUEUE_DEPTH))
        self._pose_executor = event_executor_or_default(self.context)
        self._pose_executor.add_node(self._pose_node)
        self._poses_stop = threading.Event()
        self._pose_thread = threading.Thread(target=self._spin_poses, daemon=True,
                                             name='pose')
        self._pose_thread.start()

    def _spin_poses(self) -> None:
        while not self._poses_stop.is_set() and self.context.ok():
            try:
                self._pose_executor.spin_once(timeout_sec=0.1)
            except Exception as error:   # the context went down under it: stop listening
                if self._poses_stop.is_set() or not self.context.ok():
                    return
                self.get_logger().error(f'pose listener: {error}', throttle_duration_sec=2.0)

    def _stop_listening(self) -> None:
        self._poses_stop.set()
        self._pose_thread.join(timeout=2.0)
        self._pose_executor.shutdown(timeout_sec=1.0)
        self._pose_node.destroy_node()

    def _on_pose(self, msg: PoseStamped) -> None:
        self._poses.tick(time.monotonic())
        recording = self._buffer.recording
        if recording is None:
            return
        recording.note_publishers(self._pose_sub.get_publisher_count(), self._pose_publishers)
        orientation = None
        try:
            if self._buffer.has_orientation:
                position, orientation = pose_to_position_and_orientation(
                    msg, self._buffer.recording_frame())
            else:
                position = pose_to_position(msg, self._buffer.recording_frame())
        except ValueError as error:
            recording.ignore(error)
            self.get_logger().warn(f'recording: ignoring pose: {error}',
                                   throttle_duration_sec=2.0)
            return
        stamp = stamp_to_seconds(msg.header.stamp)
        if stamp == 0.0:   # an unstamped pose: its arrival time is the best timing there is
            stamp = self.get_clock().now().nanoseconds * 1e-9
        problem = recording.add(stamp, position, msg.header.frame_id, orientation)
        if problem is not None:
            self.get_logger().warn(f'recording: ignoring {problem}', throttle_duration_sec=2.0)

    def _pose_publishers(self) -> list:
        """Return the publishers on the pose topic, as 'namespace/node' names."""
        infos = self.get_publishers_info_by_topic(self._pose_sub.topic_name)
        return [f'{info.node_namespace.rstrip("/")}/{info.node_name}' for info in infos]

    def _on_start_recording(self, _request, response):
        response.success, response.message = self._buffer.start_recording(
            self._pose_sub.get_publisher_count(), self._pose_publishers)
        if response.success:    # rclpy refuses two severities from one call site
            self.get_logger().info(response.message)
        else:
            self.get_logger().warn(response.message)
        return response

    def _on_stop_recording(self, _request, response):
        recording = self._buffer.recording
        if recording is not None:
            recording.note_publishers(self._pose_sub.get_publisher_count(),
                                      self._pose_publishers)
        response.success, response.message = self._buffer.stop_recording()
        return response

    def _on_clear(self, _request, response):
        response.success, response.message = self._buffer.clear()
        self.get_logger().info(response.message)
        return response

    def _on_list(self, _request, response):
        response.success, response.message = True, self._buffer.listing()
        return response

    def _on_drop_last(self, _request, response):
        response.success, response.message = self._buffer.drop()
        return response

    def _on_drop_named(self, _request, response):
        name = self.params['drop_name']
        if not name:
            response.success, response.message = False, (
                'drop_name is empty: set it to a name from ~/list_demonstrations, or call '
                '~/drop_last_demonstration')
        else:
            response.success, response.message = self._buffer.drop(name)
        return response

    def _on_parameters(self, names) -> None:
        self._trainer.max_error = self.params['gate_max_error']
        self._trainer.max_ratio = self.params['gate_max_ratio']

    # -- diagnostics and markers ---------------------------------------------------------------

    def _status(self) -> Status:
        now = time.monotonic()
        status = Status('cvf_trainer: demonstrations and training')
        status.add('demonstrations held', len(self._buffer))
        status.add('frame', repr(self._buffer.frame_id))
        status.add('dims', ','.join(self._dims))
        status.add('pose rate', hertz(self._poses.rate(now)))
        status.add('pose age', seconds(self._poses.age(now)))
        publishers = self._pose_sub.get_publisher_count()
        status.add('pose publishers', publishers)
        recording = self._buffer.recording
        status.add('recording', 'no' if recording is None
                   else f'yes, {len(recording.samples)} poses')
        if recording is not None and max(publishers, recording.max_publishers) > 1:
            status.problem(WARN, f'{max(publishers, recording.max_publishers)} publishers on '
                           'pose while recording: the recording will be rejected')
        field = self._trainer.field
        status.add('model', 'none' if field is None else one_line(field.summary()))
        result = self._trainer.last_result
        if result is None:
            status.add('last retrain', 'none yet')
        else:
            status.add('last retrain', ('succeeded: ' if result.success else 'failed: ')
                       + result.message)
            if not result.success:
                status.problem(WARN, 'last retrain failed: ' + result.message[:200])
        status.add('gate', f'max error {self._trainer.max_error:g}, max ratio '
                   f'{self._trainer.max_ratio:g}')
        if self._trainer.busy:
            state = 'fitting'
        elif recording is not None:
            state = 'recording'
        else:
            state = f'holding {len(self._buffer)} demonstrations'
        return status.finish(state)

    def _publish_diagnostics(self) -> None:
        self._diagnostics_pub.publish(diagnostic_array(
            [self._status()], self.get_clock().now().to_msg()))

    def _publish_markers(self) -> None:
        version = self._buffer.version
        if version == self._markers_version:
            return
        self._markers_version = version
        held = self._buffer.held()
        self._markers_pub.publish(demonstration_markers(
            [h.positions_xyz for h in held], [h.demo.name for h in held],
            self._buffer.frame_id, self.get_clock().now().to_msg()))

    def close(self) -> None:
        """Cancel a running fit and wait (bounded) for it to end, before the node goes away."""
        self._trainer.cancel()
        if not self._trainer.wait_idle(CLOSE_WAIT_S):
            self.get_logger().warn(f'a fit still runs {CLOSE_WAIT_S:g} s after the stop request')
        self._fit_server.close()
        self._stop_listening()

    # -- training ------------------------------------------------------------------------------

    def _on_retrain(self, _request, response):
        response.success, response.message = self._retrain()
        return response

    def _settings(self) -> dict:
        return estimator_settings({setting.name: self.params[setting.name]
                                   for setting in SETTINGS})

    def _retrain(self):
        """Fit on a snapshot of the demonstrations, publish on success; (success, message)."""
        result = self._trainer.retrain(self._settings())
        if result.data is not None:
            self._publish(result.data)
        return result.success, result.message

    def _publish(self, data: bytes) -> None:
        msg = UInt8MultiArray()
        msg.data = array.array('B', data)
        self._model_pub.publish(msg)


def main(args=None) -> int:
    """Run the cvf_trainer node until shut down."""
    limit_blas_threads()     # fits share the machine with the control loop
    return run(TrainerNode, make_executor=lambda: MultiThreadedExecutor(num_threads=4),
               args=args)


if __name__ == '__main__':
    raise SystemExit(main())
