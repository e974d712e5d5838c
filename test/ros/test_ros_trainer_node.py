"""cvf_trainer over DDS: bags, topic demos, rejections, retrain, recording, clear, hand-over."""

import math
import os
import time

from cvf_ros.data.bags import write_path_bag, write_pose_bag
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.nodes.conversions import demonstration_to_path
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import recorded_poses, synthetic_demonstrations
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

# Fixed, quick settings: these tests are about the node, not about model selection.
QUICK = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 100, 'seed': 0}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def test_bags_topic_retrain_and_late_policy(bed, tmp_path):
    demos = synthetic_demonstrations(n_demos=5)
    path_bag = write_path_bag(tmp_path / 'paths', '/demonstrations', demos[:3], dims=('x', 'y'),
                              storage='mcap')
    pose_bag = write_pose_bag(tmp_path / 'poses', '/demonstrations', demos[3:], dims=('x', 'y'),
                              storage='sqlite3')
    model_path = str(tmp_path / 'out' / 'model.npz')
    models = bed.collect(UInt8MultiArray, 'model', LATCHED)
    bed.start('trainer_node', bag_paths=[str(path_bag), str(pose_bag), str(tmp_path / 'none')],
              bag_topic='/demonstrations', dims=['x', 'y'], model_path=model_path, **QUICK)
    retrain = bed.client(Trigger, '/cvf_trainer/retrain')

    # One good and three bad demonstrations over the topic.
    pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(pub)
    extra = synthetic_demonstrations(scale=0.12, n_demos=1)[0]
    pub.publish(demonstration_to_path(extra.positions, extra.times + 100.0, ['x', 'y'], 'world'))
    nan_path = demonstration_to_path(extra.positions, extra.times + 100.0, ['x', 'y'], 'world')
    nan_path.poses[7].pose.position.y = math.nan
    pub.publish(nan_path)
    pub.publish(demonstration_to_path(extra.positions[:2], extra.times[:2], ['x', 'y'], 'world'))
    pub.publish(demonstration_to_path(extra.positions, extra.times + 1.0, ['x', 'y'], 'map'))
    bed.wait_for(lambda: 'demonstrations[3]' in bed.processes[0].output(), 10.0,
                 'the trainer to see the four paths')

    answer = bed.call(Trigger, '/cvf_trainer/retrain', client=retrain)
    assert answer.success, answer.message
    message = answer.message
    print('retrain answer:', message)
    assert '\n' not in message
    assert message.startswith('6 demos')          # 3 + 2 from the bags, 1 from the topic
    for part in ('curl_free', 'fit error', 'status', 'solve', 'saved to ' + model_path,
                 'rejected 4', 'bag not found', 'pose 7 has a non-finite position',
                 'at least 3', "frame 'map', expected 'world'"):
        assert part in message, f'{part!r} missing from {message!r}'
    assert "frame 'map', expected 'world'" in bed.processes[0].output()

    # The model file is complete, atomic (no temp file left) and annotated.
    field = ContractingVectorField.load(model_path)
    assert field.annotations['dims'] == ['x', 'y'] and field.annotations['frame_id'] == 'world'
    assert os.listdir(os.path.dirname(model_path)) == ['model.npz']
    bed.wait_for(lambda: models, 10.0, 'the model on the model topic')
    assert bytes(models[-1][1].data) == open(model_path, 'rb').read()

    # A policy started after the model was published gets it through transient local.
    commands = bed.collect(TwistStamped, 'cmd_vel')
    bed.start('policy_node', dims=['x', 'y'], rate_hz=200.0, max_linear_speed=10.0,
              max_linear_accel=1000.0)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    start = np.array([-0.08, 0.04])

    def feed():
        msg = PoseStamped()
        msg.header.frame_id = 'world'
        msg.pose.position.x, msg.pose.position.y = start
        msg.pose.orientation.w = 1.0
        pose_pub.publish(msg)

    bed.node.create_timer(0.01, feed)
    expected = field(start)
    bed.wait_for(lambda: commands and np.allclose(
        [commands[-1][1].twist.linear.x, commands[-1][1].twist.linear.y], expected,
        rtol=1e-6, atol=1e-9), 30.0, 'cmd_vel of the trained field from the late policy')

    # A second retrain while one runs is answered "busy" at once. Settings change at run time;
    # these make the fit take a few seconds.
    request = SetParameters.Request(parameters=[
        Parameter(name='n_features', value=ParameterValue(
            type=ParameterType.PARAMETER_INTEGER, integer_value=500)),
        Parameter(name='n_contraction_points', value=ParameterValue(
            type=ParameterType.PARAMETER_INTEGER, integer_value=800)),
        Parameter(name='average', value=ParameterValue(
            type=ParameterType.PARAMETER_STRING, string_value='false')),
        Parameter(name='tube_radius', value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=0.0))])
    results = bed.call(SetParameters, '/cvf_trainer/set_parameters', request).results
    assert all(r.successful for r in results), results
    # The path is the signing counter's too: read at start-up, a change is refused, not ignored.
    moved = Parameter(name='model_path', value=ParameterValue(
        type=ParameterType.PARAMETER_STRING, string_value=model_path + '.elsewhere'))
    refused = bed.call(SetParameters, '/cvf_trainer/set_parameters',
                       SetParameters.Request(parameters=[moved])).results
    assert not refused[0].successful and 'read-only' in refused[0].reason, refused
    other_client = bed.client(Trigger, '/cvf_trainer/retrain')
    fits = bed.processes[0].output().count('fitting on ')
    first = retrain.call_async(Trigger.Request())
    # Sent once the first one fits: sent a fixed time after it, it can reach the trainer first.
    bed.wait_for(lambda: bed.processes[0].output().count('fitting on ') > fits, 30.0,
                 'the first retrain to fit')
    second = other_client.call_async(Trigger.Request())
    bed.wait_for(second.done, 10.0, 'the second retrain answer')
    assert not second.result().success and 'busy' in second.result().message
    assert not first.done(), 'the busy answer should come before the running fit ends'
    bed.wait_for(first.done, 60.0, 'the first retrain answer')
    assert first.result().success, first.result().message
    assert 'rejected' not in first.result().message   # reasons are reported once
    assert 'D=500' in first.result().message
    # average and tube_radius reach the estimator (saved with the model).
    refit = ContractingVectorField.load(model_path)
    assert refit.average is False and refit.tube_radius == 0.0
    assert not refit.fit_report_['averaged'] and 'their average' not in first.result().message


def test_recording_clear_and_failed_retrain(bed, tmp_path):
    model_path = str(tmp_path / 'model.npz')
    diagnostics = bed.collect(DiagnosticArray, '/diagnostics')
    bed.start('trainer_node', dims=['x', 'y'], model_path=model_path, **QUICK)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    start_recording = bed.client(Trigger, '/cvf_trainer/start_recording')
    bed.wait_for_subscribers(pose_pub)

    def stream(demo, bad_every=0):
        """Publish demo poses at their own timing (stamped with the driver's clock)."""
        t0 = time.monotonic()
        for k, (point, t) in enumerate(zip(demo.positions, demo.times)):
            while time.monotonic() - t0 < t:
                time.sleep(0.001)
            msg = PoseStamped()
            msg.header.stamp = bed.node.get_clock().now().to_msg()
            msg.header.frame_id = 'world'
            msg.pose.position.x, msg.pose.position.y = float(point[0]), float(point[1])
            msg.pose.orientation.w = 1.0
            if bad_every and k % bad_every == 0:
                msg.pose.orientation.w = 0.0   # invalid: must be skipped, not kill the node
            pose_pub.publish(msg)

    demos = synthetic_demonstrations(n_demos=2, samples=60)   # 60 poses over 3 s
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    assert not answer.success and answer.message == 'not recording'
    for k, demo in enumerate(demos):
        answer = bed.call(Trigger, '/cvf_trainer/start_recording', client=start_recording)
        assert answer.success, answer.message
        again = bed.call(Trigger, '/cvf_trainer/start_recording', client=start_recording)
        assert not again.success and 'already recording' in again.message
        stream(demo, bad_every=10 if k == 1 else 0)
        streamed = time.time()
        expected = 60 if k == 0 else 54
        # The niced trainer's pose thread can lag the stream on a loaded machine: stop once
        # its status says it holds them, else the last ones come after the stop.
        bed.wait_for(lambda: recorded_poses(diagnostics, streamed) >= expected - 3, 30.0,
                     f'the trainer to hold the poses of recording {k}')
        answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
        assert answer.success, answer.message
        kept = int(answer.message.split(': ')[1].split(' poses')[0])
        assert expected - 3 <= kept <= expected, answer.message   # a few may be lost in DDS
        assert f'{k + 1} demonstrations held' in answer.message

    # A recording with no poses is rejected with its reason.
    assert bed.call(Trigger, '/cvf_trainer/start_recording', client=start_recording).success
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    assert not answer.success and 'no valid pose' in answer.message

    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success, answer.message
    assert answer.message.startswith('2 demos') and 'rejected 1' in answer.message
    field = ContractingVectorField.load(model_path)
    # The recorded motion converges where the demonstrations end.
    np.testing.assert_allclose(field.goal_, np.mean([d.positions[-1] for d in demos], axis=0),
                               atol=1e-3)

    answer = bed.call(Trigger, '/cvf_trainer/clear_demonstrations')
    assert answer.success and answer.message == 'forgot 2 demonstrations'
    before = open(model_path, 'rb').read()
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert not answer.success
    assert 'no demonstrations held' in answer.message and 'previous model kept' in answer.message
    assert open(model_path, 'rb').read() == before


def _thread_nice_values(pid: int) -> dict:
    """Nice value of every thread of process ``pid`` (field 19 of /proc/<pid>/task/*/stat)."""
    values = {}
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            with open(f'/proc/{pid}/task/{tid}/stat') as handle:
                stat = handle.read()
        except OSError:          # the thread just ended
            continue
        values[int(tid)] = int(stat.rsplit(')', 1)[1].split()[16])
    return values


def test_fits_run_with_the_niceness_on_every_thread(bed, tmp_path):
    base = os.getpriority(os.PRIO_PROCESS, 0)
    if base + 7 > 19:
        pytest.skip('this test process is already too nice')
    bag = write_path_bag(tmp_path / 'paths', '/demonstrations', synthetic_demonstrations(),
                         dims=('x', 'y'))
    trainer = bed.start('trainer_node', bag_paths=[str(bag)], dims=['x', 'y'], niceness=7,
                        **QUICK)
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success, answer.message
    values = _thread_nice_values(trainer.proc.pid)
    # The BLAS pool, DDS threads, executor workers and the fitting thread all yield the CPU.
    assert len(values) > 3
    assert set(values.values()) == {base + 7}, values
