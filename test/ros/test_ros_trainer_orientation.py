"""cvf_trainer over DDS with 6-D dims: paths and a recording with orientation, ~/retrain, model."""

import math
import time

from cvf_ros.learning import rotations
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import PoseSpace
from cvf_ros.nodes.conversions import demonstration_to_path
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import recorded_poses
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

POSE = ['x', 'y', 'z', 'rx', 'ry', 'rz']
QUICK = {'kernel': 'curl_free', 'n_features': 60, 'bandwidth': 1.0, 'regularization': 1e-4,
         'n_contraction_points': 80, 'seed': 0}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def turning_motion(k, n_samples=50, duration=2.0):
    """Return positions (T, 3) m, times (T,) s, quaternions (T, 4): 0.3 m and 60 deg about z."""
    t = np.linspace(0.0, duration, n_samples)
    tau = t / duration
    s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
    goal = np.array([0.4, 0.0, 0.2])
    start = goal + np.array([-0.3, 0.01 * (k - 1), 0.005 * k])
    r = np.zeros((n_samples, 3))
    r[:, 2] = (1.0 - s) * math.radians(60.0 + 2.0 * k)
    return start + s[:, None] * (goal - start), t, rotations.exp(r)


def with_orientations(path: Path, quaternions) -> Path:
    for pose, q in zip(path.poses, quaternions):
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
    return path


def test_a_six_dimensional_trainer_learns_the_pose_from_paths_and_a_recording(bed, tmp_path):
    models = bed.collect(UInt8MultiArray, 'model', LATCHED)
    diagnostics = bed.collect(DiagnosticArray, '/diagnostics')
    bed.start('trainer_node', dims=POSE, **QUICK)
    pub = bed.publisher(Path, 'demonstrations')
    pose_pub = bed.publisher(PoseStamped, 'pose')
    retrain = bed.client(Trigger, '/cvf_trainer/retrain')
    bed.wait_for_subscribers(pub)
    bed.wait_for_subscribers(pose_pub)

    for k in range(2):
        positions, times, q = turning_motion(k)
        pub.publish(with_orientations(
            demonstration_to_path(positions, times + 100.0, ['x', 'y', 'z'], 'world'), q))
    # A quaternion that is not a rotation: the path is refused with the reason.
    positions, times, q = turning_motion(2)
    q[5] *= 1.5
    pub.publish(with_orientations(
        demonstration_to_path(positions, times + 100.0, ['x', 'y', 'z'], 'world'), q))
    bed.wait_for(lambda: 'demonstrations[2]' in bed.processes[0].output(), 10.0,
                 'the trainer to see the three paths')

    # A recording: every pose's quaternion is kept; unset ones are ignored and counted (five,
    # since the pose topic is best effort and one may be lost).
    assert bed.call(Trigger, '/cvf_trainer/start_recording').success
    positions, times, q = turning_motion(3)
    t0 = time.monotonic()
    for k, (point, t, quaternion) in enumerate(zip(positions, times, q)):
        while time.monotonic() - t0 < t:
            time.sleep(0.001)
        msg = PoseStamped()
        msg.header.stamp = bed.node.get_clock().now().to_msg()
        msg.header.frame_id = 'world'
        p, o = msg.pose.position, msg.pose.orientation
        p.x, p.y, p.z = (float(v) for v in point)
        unset = k % 10 == 5
        o.x, o.y, o.z, o.w = (0.0, 0.0, 0.0, 0.0) if unset else (float(v) for v in quaternion)
        pose_pub.publish(msg)
    # The niced trainer's pose thread can lag the stream on a loaded machine: stop once its
    # status says it holds the 45 set poses (a few may be lost in DDS).
    streamed = time.time()
    bed.wait_for(lambda: recorded_poses(diagnostics, streamed) >= 45 - 3, 30.0,
                 'the trainer to hold the recorded poses')
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    assert answer.success, answer.message
    assert '3 demonstrations held' in answer.message and 'zero-norm' in answer.message

    answer = bed.call(Trigger, '/cvf_trainer/retrain', client=retrain)
    assert answer.success, answer.message
    assert answer.message.startswith('3 demos'), answer.message
    assert 'rejected 1' in answer.message
    assert 'pose 5: the orientation quaternion' in answer.message
    assert 'not a rotation' in answer.message
    assert bed.processes[0].alive()

    bed.wait_for(lambda: models, 10.0, 'the model on the model topic')
    field = ContractingVectorField.from_bytes(bytes(models[-1][1].data))
    notes = field.annotations
    assert field.n_dims_ == 6 and notes['dims'] == POSE and notes['frame_id'] == 'world'
    goal = notes['orientation_goal']
    assert abs(abs(goal[3]) - 1.0) < 1e-6, goal    # every demonstration ends at identity
    assert notes['orientation_scale'] > 0.0
    assert notes['peak_angular_speed'] > 0.5 and notes['peak_angular_accel'] > 0.0
    space = PoseSpace.from_annotations(notes, field.n_dims_)
    assert space.has_orientation
