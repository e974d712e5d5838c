"""
Over DDS against node processes: the recording, model and policy paths a new user walks.

Recording with a second pose publisher is refused with the reason in the answer; the held
demonstrations are listed and dropped by name or the last; a much worse retrain is not
published (the late subscriber still gets the previous model); ``/diagnostics`` and the
latched ``~/markers`` come from both nodes; the policy starts stopped with ``start_enabled``
false, refuses poses outside the model's frame saying so once, fits its speed limit to the
model's demonstrated peak, and a SIGINT during a fit ends the trainer cleanly.
"""

import os
import signal
import time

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
from ros_harness import fit_test_field, synthetic_demonstrations
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

pytestmark = pytest.mark.ros

QUICK = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 100, 'seed': 0}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def pose_msg(xy, frame='world', stamp=None):
    msg = PoseStamped()
    msg.header.frame_id = frame
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.position.x, msg.pose.position.y = float(xy[0]), float(xy[1])
    msg.pose.orientation.w = 1.0
    return msg


def set_string(bed, node, name, value):
    parameter = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                          string_value=value))
    return bed.call(SetParameters, f'/{node}/set_parameters',
                    SetParameters.Request(parameters=[parameter])).results[0]


def set_double(bed, node, name, value):
    parameter = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                          double_value=value))
    return bed.call(SetParameters, f'/{node}/set_parameters',
                    SetParameters.Request(parameters=[parameter])).results[0]


def status_of(diagnostics, name):
    """Return the last DiagnosticStatus called ``name`` as (message, {key: value}), or None."""
    for _, msg in reversed(list(diagnostics)):
        for status in msg.status:
            if status.name == name:
                return status.message, {kv.key: kv.value for kv in status.values}
    return None


def test_recording_listing_dropping_gate_diagnostics_and_markers_of_the_trainer(bed, tmp_path):
    model_path = str(tmp_path / 'model.npz')
    diagnostics = bed.collect(DiagnosticArray, '/diagnostics')
    trainer = bed.start('trainer_node', dims=['x', 'y'], model_path=model_path,
                        **dict(QUICK, regularization=1e-5))
    path_pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(path_pub)
    demos = synthetic_demonstrations()
    for demo in demos:
        path_pub.publish(demonstration_to_path(demo.positions, demo.times + 10.0, ['x', 'y'],
                                               'world'))
    bed.wait_for(lambda: trainer.output().count('kept demonstrations[') == 3, 20.0,
                 'three demonstrations kept')

    # Two publishers on pose: the start is refused and names them.
    first = bed.publisher(PoseStamped, 'pose')
    second_node = bed.node.__class__('cvf_second_pose_source', context=bed.context)
    bed.executor.add_node(second_node)
    second = second_node.create_publisher(PoseStamped, 'pose', 10)
    bed.wait_for(lambda: 'pose publishers' in str(status_of(diagnostics, 'cvf_trainer: '
                 'demonstrations and training')) and status_of(
                     diagnostics, 'cvf_trainer: demonstrations and training')[1][
                     'pose publishers'] == '2', 30.0, 'the trainer to see two publishers')
    answer = bed.call(Trigger, '/cvf_trainer/start_recording')
    assert not answer.success and '2 publishers are on pose' in answer.message
    assert '/cvf_second_pose_source' in answer.message

    # One publisher at the start, a second one sending while it records: rejected at stop.
    second_node.destroy_publisher(second)
    bed.wait_for(lambda: status_of(diagnostics, 'cvf_trainer: demonstrations and training')[1][
        'pose publishers'] == '1', 30.0, 'the second publisher to go')
    assert bed.call(Trigger, '/cvf_trainer/start_recording').success
    second = second_node.create_publisher(PoseStamped, 'pose', 10)
    bed.wait_for(lambda: second.get_subscription_count() >= 1, 30.0, 'the trainer to match')
    for k, point in enumerate(demos[0].positions[::4]):
        now = bed.node.get_clock().now().to_msg()
        first.publish(pose_msg(point, stamp=now))
        second.publish(pose_msg(point + 0.05, stamp=now))
        time.sleep(0.01)

    # The niced trainer matches the second writer and takes the poses in its own time, after
    # the writer matched it: stop once its status shows both publishers and poses held.
    def recording_with_two():
        values = (status_of(diagnostics, 'cvf_trainer: demonstrations and training')
                  or (None, {}))[1]
        return (values.get('pose publishers') == '2'
                and values.get('recording', 'no') not in ('no', 'yes, 0 poses'))

    bed.wait_for(recording_with_two, 30.0, 'the trainer to record with two publishers')
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    assert not answer.success, answer.message
    assert answer.message.startswith('recording[0] rejected: 2 publishers were on pose'), (
        answer.message)

    # Listing and dropping.
    answer = bed.call(Trigger, '/cvf_trainer/list_demonstrations')
    assert answer.success and answer.message.startswith(
        "3 demonstrations held on ['x', 'y'] in frame 'world': [0] demonstrations[0]: topic, "
        '200 samples, 3 s, spread '), answer.message
    answer = bed.call(Trigger, '/cvf_trainer/drop_demonstration')
    assert not answer.success and answer.message.startswith('drop_name is empty')
    assert set_string(bed, 'cvf_trainer', 'drop_name', 'demonstrations[1]').successful
    answer = bed.call(Trigger, '/cvf_trainer/drop_demonstration')
    assert answer.success and answer.message.startswith('dropped demonstrations[1] (topic'), (
        answer.message)
    answer = bed.call(Trigger, '/cvf_trainer/drop_demonstration')
    assert not answer.success and "no demonstration named 'demonstrations[1]'" in answer.message
    assert bed.call(Trigger, '/cvf_trainer/drop_last_demonstration').message.startswith(
        'dropped demonstrations[2]')
    for demo in demos[1:]:
        path_pub.publish(demonstration_to_path(demo.positions, demo.times + 10.0, ['x', 'y'],
                                               'world'))
    bed.wait_for(lambda: trainer.output().count('kept demonstrations[') == 5, 20.0,
                 'the two sent again')

    # The latched markers show what is held, to a subscriber that comes late.
    markers = bed.collect(MarkerArray, '/cvf_trainer/markers', qos=LATCHED)
    bed.wait_for(lambda: markers and len([m for m in markers[-1][1].markers
                                          if m.ns == 'demonstrations']) == 3, 20.0,
                 'markers of the three demonstrations')
    strip = [m for m in markers[-1][1].markers if m.ns == 'demonstrations'][0]
    assert strip.header.frame_id == 'world' and len(strip.points) == 201

    # The gate: a good fit is published, a much worse one (100 times the ridge weight: velocity
    # error 0.49 against 0.05) is not.
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success and 'gate: passed' in answer.message, answer.message
    good = open(model_path, 'rb').read()
    assert set_double(bed, 'cvf_trainer', 'regularization', 1e-3).successful
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert not answer.success, answer.message
    assert answer.message.startswith('not published: gate: refused, velocity error ')
    assert 'the current model' in answer.message and 'gate_max_ratio 1.5' in answer.message
    assert open(model_path, 'rb').read() == good
    late = bed.collect(UInt8MultiArray, 'model', qos=LATCHED)
    bed.wait_for(lambda: late, 20.0, 'the latched model')
    assert bytes(late[-1][1].data) == good
    saved = ContractingVectorField.load(model_path)
    assert saved.annotations['frame_id'] == 'world' and saved.annotations['peak_speed'] > 0.0

    # /diagnostics has the last retrain's result and the pose rate.
    bed.wait_for(lambda: 'last retrain failed' in status_of(
        diagnostics, 'cvf_trainer: demonstrations and training')[0], 20.0,
        'the failed retrain on /diagnostics')
    _, values = status_of(diagnostics, 'cvf_trainer: demonstrations and training')
    assert values['demonstrations held'] == '3' and values['frame'] == "'world'"
    assert values['last retrain'].startswith('failed: not published: gate: refused')
    assert {'pose rate', 'pose age', 'model', 'recording'} <= set(values)
    bed.executor.remove_node(second_node)
    second_node.destroy_node()


def test_policy_start_enabled_frame_refusal_fitted_limit_diagnostics_and_markers(bed, tmp_path):
    field = fit_test_field(dims=['x', 'y'], frame_id='world')
    start = synthetic_demonstrations()[0].positions[0]
    speed_at_start = float(np.linalg.norm(field(start)))
    # As if demonstrated at 0.4 x the field's speed at the start: the limit is 0.5 x it.
    field.annotations.update(peak_speed=0.4 * speed_at_start, peak_accel=50.0)
    path = str(tmp_path / 'model.npz')
    field.save(path)
    commands = bed.collect(TwistStamped, 'cmd_vel')
    diagnostics = bed.collect(DiagnosticArray, '/diagnostics')
    markers = bed.collect(MarkerArray, '/cvf_policy/markers', qos=LATCHED)
    policy = bed.start('policy_node', model_path=path, dims=['x', 'y'], rate_hz=200.0,
                       max_linear_speed=10.0, max_linear_accel=20.0, start_enabled=False,
                       pose_timeout=0.5)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    bed.wait_for_subscribers(pose_pub)

    # Poses in another frame: ignored, said once, counted on /diagnostics.
    def refused_after_another_pose():
        # Sensor-data QoS is best effort: keep sending until one is taken, however loaded.
        pose_pub.publish(pose_msg(start, frame='base_link'))
        return "ignoring every pose in frame 'base_link'" in policy.output()

    for _ in range(30):
        pose_pub.publish(pose_msg(start, frame='base_link'))
        time.sleep(0.01)
    bed.wait_for(refused_after_another_pose, 20.0, 'the frame refusal', poll=0.05)
    name = 'cvf_policy: command loop'
    bed.wait_for(lambda: status_of(diagnostics, name) and 'base_link' in status_of(
        diagnostics, name)[1]['refused frames'], 20.0, 'the refusals on /diagnostics')
    assert policy.output().count("ignoring every pose in frame 'base_link'") == 1
    assert policy.output().count("poses and goals must be in frame 'world'") == 1
    assert 'max_linear_accel 20 m/s^2 is below the 50 m/s^2 the demonstrations needed' in (
        policy.output())

    # start_enabled false: zero twists with fresh poses in the right frame, until ~/enable.
    timer = bed.node.create_timer(0.01, lambda: pose_pub.publish(pose_msg(start)))
    bed.wait_for(lambda: status_of(diagnostics, name) and status_of(
        diagnostics, name)[1]['state'] == 'disabled', 20.0, 'the disabled state')
    # The state can be reported before many commands are out: wait for them, then check them.
    bed.wait_for(lambda: len(commands) > 50, 20.0, 'commands while disabled')
    assert not any(m.twist.linear.x or m.twist.linear.y for _, m in list(commands))
    assert bed.call(SetBool, '/cvf_policy/enable', SetBool.Request(data=True)).success
    seen = len(commands)
    bed.wait_for(lambda: len(commands) > seen + 200, 30.0, 'commands after enabling')
    speeds = np.array([np.hypot(m.twist.linear.x, m.twist.linear.y)
                       for _, m in list(commands)[seen:]])
    limit = 1.25 * 0.4 * speed_at_start
    assert speeds.max() <= limit * (1 + 1e-9) and speeds.max() > 0.99 * limit, (
        speeds.max(), limit)

    bed.wait_for(lambda: status_of(diagnostics, name)[1]['state'] == 'commanding', 20.0,
                 'the commanding state')
    message, values = status_of(diagnostics, name)
    assert values['mode'] in ('trusted', 'learned', 'corrected')
    assert values['limits'].startswith(f'limits {limit:.3g} m/s (1.25 x the demonstrated')
    # 20 m/s^2 against the demonstrated 50: the field is served at sqrt(0.4) of its speed.
    assert values['served at'] == f"{(20.0 / 50.0) ** 0.5:.3g} of the field's speed"
    assert f'served at {(20.0 / 50.0) ** 0.5:.2g} of its speed: the same path' in (
        policy.output())
    assert float(values['cmd_vel rate'].split()[0]) > 100.0
    assert values['frame'] == "'world'" and values['model'].startswith('from ')
    # The field near the robot, latched.
    bed.wait_for(lambda: any(m.ns == 'field' for _, a in list(markers) for m in a.markers),
                 20.0, 'the field markers')
    arrows = [m for _, a in list(markers) for m in a.markers if m.ns == 'field'][-1]
    assert arrows.header.frame_id == 'world' and len(arrows.points) == 2 * 25
    timer.cancel()


def test_sigint_during_a_fit_ends_the_trainer_cleanly(bed, tmp_path):
    trainer = bed.start('trainer_node', dims=['x', 'y'], n_features=600,
                        n_contraction_points=2000)
    path_pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(path_pub)
    for demo in synthetic_demonstrations():
        path_pub.publish(demonstration_to_path(demo.positions, demo.times + 10.0, ['x', 'y'],
                                               'world'))
    bed.wait_for(lambda: trainer.output().count('kept demonstrations[') == 3, 20.0,
                 'three demonstrations kept')
    future = bed.call_async(Trigger, '/cvf_trainer/retrain')
    bed.wait_for(lambda: trainer.output().count('fitting curl_free field') >= 1, 60.0,
                 'a fit to run')
    time.sleep(1.0)         # inside a solve: the solver takes the SIGINT
    started = time.monotonic()
    trainer.proc.send_signal(signal.SIGINT)
    trainer.proc.wait(30.0)
    elapsed = time.monotonic() - started
    log = trainer.output()
    assert trainer.proc.returncode == 0, log[-3000:]
    assert elapsed < 10.0, f'the trainer took {elapsed:.1f} s to stop'
    assert 'never retrieved' not in log and 'Traceback' not in log, log[-3000:]
    assert 'shut-down did not finish' not in log
    if future.done():     # answered before the node went: the fit ended, it did not finish
        message = future.result().message
        assert not future.result().success and (
            message.startswith('cancelled: the node is shutting down')
            or 'interrupted (SIGINT)' in message), message
    assert not os.path.exists(tmp_path / 'model.npz')
