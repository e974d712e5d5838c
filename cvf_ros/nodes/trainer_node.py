"""
cvf_trainer: collects demonstrations and learns a contracting vector field from them.

Demonstrations come from the bags in ``bag_paths`` (read at start-up), from ``demonstrations``
(nav_msgs/Path, one message = one demonstration, timed by ``poses[i].header.stamp``) and from
``pose`` (geometry_msgs/PoseStamped) recorded between ``~/start_recording`` and
``~/stop_recording``. Each one is validated on arrival; a bad one is rejected with its reason
(logged, and listed in the next ``~/retrain`` answer) and the good ones are kept: non-finite
values, fewer than 3 poses, stamps that do not strictly increase, zero duration, another frame,
motion along an axis that is not in ``dims`` (a demonstration of another dimension), and bags
that are missing, unreadable or whose ``bag_topic`` has another type. With ``data_dir`` set,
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
"""

import array
import inspect
import os
import threading
import time
from typing import List, Optional

from cvf_ros.blas_threads import limit_blas_threads
from cvf_ros.data.axes import dims_rejection
from cvf_ros.data.bags import DemonstrationStore, off_axis_rejection, read_bag_demonstrations
from cvf_ros.learning import model_file
from cvf_ros.learning.cone_program import SolverError
from cvf_ros.learning.demonstrations import Demonstration, validate_demonstration
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.model_file import write_atomically
from cvf_ros.nodes.conversions import path_to_arrays, pose_to_position, stamp_to_seconds
from cvf_ros.nodes.params import declare_or_exit, Spec
from cvf_ros.nodes.runtime import guarded, lower_priority, model_qos, pose_qos, run
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

KERNELS = ('auto', 'curl_free', 'gaussian_separable')
AVERAGE_CHOICES = {'auto': 'auto', 'true': True, 'false': False}

# The estimator's own defaults, so the node's defaults follow it (config/trainer_node.yaml is
# checked against these by a test).
_DEFAULTS = {name: p.default for name, p in
             inspect.signature(ContractingVectorField.__init__).parameters.items()}

# Rejection reasons listed in full in a ~/retrain answer; the rest are only counted.
MAX_REASONS_IN_ANSWER = 20
# Reasons held between two answers (a flood of bad paths must not grow memory without bound).
MAX_REASONS_HELD = 100

XYZ = ('x', 'y', 'z')

# Test hook: seconds to sleep inside the model write, after the new bytes are in the temporary
# file and before it replaces model_path, so a test can kill -9 the trainer mid-write.
WRITE_DELAY_ENV = 'CVF_TRAINER_TEST_WRITE_DELAY_S'

POSE_QUEUE_DEPTH = 1000     # recorded poses queued while the node is busy


PARAMETERS = (
    Spec('bag_paths', [], 'rosbag2 bags (directories or .mcap/.db3 files) whose demonstrations '
         'are loaded at start-up.', item_type=str, read_only=True),
    Spec('bag_topic', '/demonstrations', 'Topic read from the bags: nav_msgs/msg/Path (one '
         'demonstration per message) or geometry_msgs/msg/PoseStamped (split at time gaps).',
         read_only=True),
    Spec('dims', ['x', 'y', 'z'], 'Axes of the poses the field is learned on (names out of x, '
         'y, z); saved in the model so the policy can check it.', item_type=str,
         read_only=True, check=dims_rejection),
    Spec('frame_id', '', 'Frame demonstrations must be in; empty: the first demonstration '
         'received sets it. Saved in the model.', read_only=True),
    Spec('model_path', '', 'Where the model file is written (atomically) after each retrain; '
         'empty: only published on the model topic.'),
    Spec('data_dir', '', 'Directory where every demonstration received or recorded is kept as '
         'a rosbag2 (one per demonstration), reloaded at start-up; empty: not persisted.',
         read_only=True),
    Spec('kernel', 'auto', 'Matrix-valued kernel: curl_free (a gradient field), '
         'gaussian_separable, or auto (chosen by held-out validation).', choices=KERNELS),
    Spec('n_features', int(_DEFAULTS['n_features']), 'Number of random Fourier features.',
         minimum=1, maximum=100000),
    Spec('bandwidth', 0.0, 'Kernel bandwidth in units of the RMS distance of the demonstrations '
         'to the goal; 0 = chosen from the data.', minimum=0.0),
    Spec('regularization', -1.0, 'Ridge weight relative to the mean squared demonstrated '
         'velocity; negative = chosen from the data (0 is no regularisation).'),
    Spec('average', str(_DEFAULTS['average']), "Fit the demonstrations' phase-aligned average: "
         'auto (when they repeat one motion), true, or false (all their samples).',
         choices=tuple(AVERAGE_CHOICES)),
    Spec('tube_radius', float(_DEFAULTS['tube_radius']), 'Contraction points moved up to this '
         'far from the fitted samples, in units of the RMS distance to the goal; 0 = at the '
         'samples.', minimum=0.0),
    Spec('tau', float(_DEFAULTS['tau']), 'Contraction rate in units of 1 / (mean '
         'demonstration duration).', minimum=0.0),
    Spec('n_contraction_points', int(_DEFAULTS['n_contraction_points']), 'Points where the '
         'contraction constraint is imposed; 0 = plain regression.', minimum=0, maximum=100000),
    Spec('slack_penalty', float(_DEFAULTS['slack_penalty']), 'Weight of the constraint slack; '
         '<= 0 makes the contraction constraints hard (the solve can then be infeasible).'),
    Spec('seed', int(_DEFAULTS['seed']), 'Seed of the random features and contraction points; '
         '-1 = random.', minimum=-1),
    Spec('train_on_start', False, 'Retrain once at start-up (after loading the bags).',
         read_only=True),
    Spec('niceness', 10, 'Added to the nice value of every trainer thread at start-up, so fits '
         'yield the CPU to a control loop on the same machine; 0 = unchanged.', minimum=0,
         maximum=19, read_only=True),
)


def _one_line(text) -> str:
    return ' '.join(str(text).split())


class TrainerNode(Node):
    """Holds demonstrations, learns fields on ~/retrain, publishes them; see module docstring."""

    def __init__(self):
        super().__init__('cvf_trainer')
        self.params = declare_or_exit(self, PARAMETERS)
        self._dims = list(self.params['dims'])
        self._lock = threading.Lock()            # guards the fields below
        self._demos: List[Demonstration] = []
        self._rejected: List[str] = []           # reasons since the last retrain answer
        self._frame = self.params['frame_id']
        self._received = 0                       # Path messages seen, for names
        self._recorded = 0                       # recordings kept, for names
        self._recording: Optional[list] = None   # [(t s, (n,) position)] while recording
        self._recording_frame = ''
        self._n_rejected = 0                     # reasons dropped beyond MAX_REASONS_HELD
        self._retraining = threading.Lock()      # held while a fit runs
        self._field = None
        self._store = None
        lower_priority(self.params['niceness'])
        if self.params['data_dir']:
            self._store = DemonstrationStore(self.params['data_dir'])
        delay = os.environ.get(WRITE_DELAY_ENV, '')
        if delay:
            _slow_model_writes(float(delay))
            self.get_logger().warn(f'{WRITE_DELAY_ENV}={delay}: model writes are slowed (test)')

        self._model_pub = self.create_publisher(UInt8MultiArray, 'model', model_qos())
        self.create_subscription(Path, 'demonstrations', guarded(self._on_path), 50)
        # Best effort (matches any pose publisher) but a deep queue: a recording keeps every
        # pose through a stall of this niced process (with depth 5 a loaded test run kept 49 of
        # 54 poses sent at 20 Hz); 1000 is 1 s at 1 kHz.
        self.create_subscription(PoseStamped, 'pose', guarded(self._on_pose),
                                 pose_qos(POSE_QUEUE_DEPTH))
        self.create_service(Trigger, '~/start_recording', guarded(self._on_start_recording))
        self.create_service(Trigger, '~/stop_recording', guarded(self._on_stop_recording))
        self.create_service(Trigger, '~/clear_demonstrations', guarded(self._on_clear))
        # Reentrant, so a second call can be answered "busy" while the first one fits.
        self._retrain_group = ReentrantCallbackGroup()
        self.create_service(Trigger, '~/retrain', guarded(self._on_retrain),
                            callback_group=self._retrain_group)

        self._remove_stale_temporaries()
        self._publish_saved_model()
        self._load_bags()
        self._load_store()
        self._start_timer = None
        if self.params['train_on_start']:
            self._start_timer = self.create_timer(0.1, self._train_on_start,
                                                  callback_group=self._retrain_group)
        self.get_logger().info(f'holding {len(self._demos)} demonstrations on {self._dims}; '
                               'call ~/retrain to learn a field')

    # -- start-up ------------------------------------------------------------------------------

    def _publish_saved_model(self) -> None:
        """Re-publish the model already at model_path, so policies get it after a restart."""
        path = self.params['model_path']
        if not path or not os.path.exists(path):
            return
        try:
            field = ContractingVectorField.load(path)
        except Exception as error:
            self.get_logger().warn(f'not publishing the existing {path}: {error}')
            return
        self._field = field
        self._publish(field.to_bytes())
        self.get_logger().info(f'published the existing model {path}')

    def _remove_stale_temporaries(self) -> None:
        """Delete temporary model files left by a write that was killed (never model_path)."""
        path = self.params['model_path']
        if not path:
            return
        directory = os.path.dirname(os.path.abspath(path))
        prefix = '.' + os.path.basename(path) + '.'
        try:
            names = [n for n in os.listdir(directory) if n.startswith(prefix)]
        except OSError:
            return
        for name in names:
            try:
                os.unlink(os.path.join(directory, name))
                self.get_logger().warn(f'removed {name}, left by an interrupted model write')
            except OSError:
                pass

    def _load_bags(self) -> None:
        for path in self.params['bag_paths']:
            try:
                # All three axes, so a motion outside dims can be told apart from one in them.
                demos, rejected = read_bag_demonstrations(path, self.params['bag_topic'],
                                                          dims=XYZ)
            except ValueError as error:   # BagError, bad dims
                self._reject(f'bag {path}', error)
                continue
            for reason in rejected:
                self._reject(f'bag {path}', reason)
            kept = 0
            for demo in demos:
                kept += self._accept(demo.positions, demo.times, '', f'bag {path}: {demo.name}',
                                     persist=False)[0] is not None
            self.get_logger().info(f'loaded {kept} demonstrations from {path} '
                                   f'({len(demos) - kept + len(rejected)} rejected)')

    def _load_store(self) -> None:
        if self._store is None:
            return
        try:
            stored, rejected = self._store.load()
        except OSError as error:
            self.get_logger().error(f'cannot read data_dir {self._store.directory}: {error}')
            return
        for reason in rejected:
            self._reject(f'data_dir {self._store.directory}', reason)
        kept = 0
        for demo, frame in stored:
            kept += self._accept(demo.positions, demo.times, frame, demo.name,
                                 persist=False)[0] is not None
        self.get_logger().info(f'reloaded {kept} demonstrations from {self._store.directory}')

    def _train_on_start(self) -> None:
        self._start_timer.cancel()
        ok, message = self._guarded_retrain()
        if ok:
            self.get_logger().info(f'retrain on start: {message}')
        else:
            self.get_logger().error(f'retrain on start: {message}')

    # -- demonstrations ------------------------------------------------------------------------

    def _reject(self, what: str, reason) -> str:
        message = _one_line(f'{what}: {reason}')
        with self._lock:
            if len(self._rejected) < MAX_REASONS_HELD:
                self._rejected.append(message)
            else:
                self._n_rejected += 1
        self.get_logger().warn(f'rejected {message}')
        return message

    def _accept(self, positions_xyz, times, frame: str, name: str, persist: bool = True):
        """
        Validate a (T, 3) demonstration and keep its projection on dims.

        Returns ``(count held, None)``, or ``(None, reason)`` when it is rejected (the reason
        is also logged and kept for the next answer). With ``persist`` it is written to
        data_dir before it counts as kept.
        """
        try:
            if frame and self._frame and frame != self._frame:
                raise ValueError(f'it is in frame {frame!r}, expected {self._frame!r}')
            full = validate_demonstration(Demonstration(positions_xyz, times, name=name))
            reason = off_axis_rejection(full.positions, self._dims)
            if reason is not None:
                raise ValueError(reason)
            index = [XYZ.index(d) for d in self._dims]
            demo = validate_demonstration(
                Demonstration(full.positions[:, index], full.times, name=name))
        except ValueError as error:
            return None, self._reject(name, error)
        if persist and self._store is not None:
            try:
                stored = self._store.add(full.positions, full.times - full.times[0], frame)
            except (OSError, ValueError) as error:
                return None, self._reject(name, f'cannot be saved in data_dir: {error}')
            name = f'{name} (saved as {stored})'
        with self._lock:
            if frame and not self._frame:
                self._frame = frame
            self._demos.append(demo)
            count = len(self._demos)
        self.get_logger().info(f'kept {name}: {demo.n_samples} samples over '
                               f'{demo.duration:.3g} s ({count} held)')
        return count, None

    def _on_path(self, msg: Path) -> None:
        name = f'demonstrations[{self._received}]'
        self._received += 1
        try:
            positions, times = path_to_arrays(msg, XYZ, self._frame)
        except ValueError as error:
            self._reject(name, error)
            return
        self._accept(positions, times, msg.header.frame_id, name)

    def _on_pose(self, msg: PoseStamped) -> None:
        samples = self._recording
        if samples is None:
            return
        try:
            position = pose_to_position(msg, self._recording_frame or self._frame)
        except ValueError as error:
            self.get_logger().warn(f'recording: ignoring pose: {error}',
                                   throttle_duration_sec=2.0)
            return
        stamp = stamp_to_seconds(msg.header.stamp)
        if stamp == 0.0:   # an unstamped pose: its arrival time is the best timing there is
            stamp = self.get_clock().now().nanoseconds * 1e-9
        if samples and stamp <= samples[-1][0]:
            self.get_logger().warn('recording: ignoring a pose whose stamp does not increase',
                                   throttle_duration_sec=2.0)
            return
        if not samples:
            self._recording_frame = msg.header.frame_id
        samples.append((stamp, position))

    def _on_start_recording(self, _request, response):
        if self._recording is not None:
            response.success = False
            response.message = f'already recording ({len(self._recording)} poses so far)'
            return response
        self._recording_frame = ''
        self._recording = []
        response.success = True
        response.message = f'recording pose on {self._dims}'
        self.get_logger().info(response.message)
        return response

    def _on_stop_recording(self, _request, response):
        samples, self._recording = self._recording, None
        if samples is None:
            response.success, response.message = False, 'not recording'
            return response
        name = f'recording[{self._recorded}]'
        if not samples:
            self._reject(name, 'no valid pose arrived while recording')
            response.success = False
            response.message = f'{name} rejected: no valid pose arrived while recording'
            return response
        times = np.array([t for t, _ in samples])
        positions = np.array([p for _, p in samples])
        count, reason = self._accept(positions, times - times[0], self._recording_frame, name)
        if count is None:
            response.success, response.message = False, f'rejected {reason}'
            return response
        self._recorded += 1
        response.success = True
        response.message = (f'kept {name}: {len(samples)} poses over '
                            f'{times[-1] - times[0]:.3g} s; {count} demonstrations held')
        return response

    def _on_clear(self, _request, response):
        with self._lock:
            count = len(self._demos)
            self._demos = []
            self._rejected = []
            self._n_rejected = 0
            self._frame = self.params['frame_id']
        response.success = True
        response.message = f'forgot {count} demonstrations'
        if self._store is not None:
            try:
                removed = self._store.clear()
                response.message += f' (deleted {removed} from data_dir)'
            except OSError as error:
                response.success = False
                response.message += f', but cannot delete them from data_dir: {error}'
        self.get_logger().info(response.message)
        return response

    # -- training ------------------------------------------------------------------------------

    def _on_retrain(self, _request, response):
        response.success, response.message = self._guarded_retrain()
        return response

    def _guarded_retrain(self):
        if not self._retraining.acquire(blocking=False):
            return False, 'busy: a retrain is already running'
        try:
            return self._retrain()
        except Exception as error:  # never let a fit take the node down
            return False, _one_line(f'retrain failed unexpectedly: {type(error).__name__}: '
                                    f'{error}; previous model kept')
        finally:
            self._retraining.release()

    def _settings(self) -> dict:
        p = self.params
        return {
            'kernel': p['kernel'], 'n_features': p['n_features'],
            'bandwidth': p['bandwidth'] if p['bandwidth'] > 0.0 else None,
            'regularization': p['regularization'] if p['regularization'] >= 0.0 else None,
            'tau': p['tau'], 'n_contraction_points': p['n_contraction_points'],
            'seed': p['seed'] if p['seed'] >= 0 else None,
            'slack_penalty': p['slack_penalty'],
            'average': AVERAGE_CHOICES[p['average']], 'tube_radius': p['tube_radius'],
        }

    def _retrain(self):
        """Fit on a snapshot of the demonstrations; return (success, one-line message)."""
        with self._lock:
            demos = list(self._demos)
            rejected, self._rejected = self._rejected, []
            dropped, self._n_rejected = self._n_rejected, 0
            frame = self._frame
        notes = ''
        if rejected:
            notes = (f'; rejected {len(rejected) + dropped}: '
                     + ' | '.join(rejected[:MAX_REASONS_IN_ANSWER]))
            more = len(rejected) + dropped - MAX_REASONS_IN_ANSWER
            if more > 0:
                notes += f' | and {more} more'
        kept = 'previous model kept' if self._field is not None else 'no model yet'
        if not demos:
            return False, f'no demonstrations held; {kept}{notes}'
        settings = self._settings()
        self.get_logger().info(f'fitting on {len(demos)} demonstrations with {settings}')
        started = time.monotonic()
        try:
            field = ContractingVectorField(progress=self.get_logger().info, **settings)
            field.fit(demos)
        except (ValueError, SolverError) as error:
            return False, _one_line(f'fit failed: {error}; {kept}{notes}')
        field.annotations['dims'] = list(self._dims)
        field.annotations['frame_id'] = frame
        data = field.to_bytes()
        saved = ''
        path = self.params['model_path']
        if path:
            try:
                write_atomically(path, data)
            except OSError as error:
                return False, _one_line(f'fitted, but cannot write {path}: {error}; {kept}')
            saved = f', saved to {path}'
        self._field = field
        self._publish(data)
        elapsed = time.monotonic() - started
        return True, _one_line(f'{field.summary()}; fitted in {elapsed:.2f} s{saved}, '
                               f'published {len(data)} bytes on model{notes}')

    def _publish(self, data: bytes) -> None:
        msg = UInt8MultiArray()
        msg.data = array.array('B', data)
        self._model_pub.publish(msg)


def _slow_model_writes(delay: float) -> None:
    """Make model_file's fsync of the temporary model file sleep ``delay`` s first (test hook)."""
    real = model_file.os

    class SlowFsync:
        def __getattr__(self, name):
            return getattr(real, name)

        @staticmethod
        def fsync(fd):
            time.sleep(delay)
            real.fsync(fd)

    model_file.os = SlowFsync()


def main(args=None) -> int:
    """Run the cvf_trainer node until shut down."""
    limit_blas_threads()     # fits share the machine with the control loop
    return run(TrainerNode, make_executor=lambda: MultiThreadedExecutor(num_threads=4),
               args=args)


if __name__ == '__main__':
    raise SystemExit(main())
