"""cvf_policy over DDS: command rate, limits, timeouts, model swaps, goal, enable, parameters."""

import array
import time

from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import fit_test_field
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool, Trigger

pytestmark = pytest.mark.ros

RATE_HZ = 500.0
MAX_SPEED = 0.02     # m/s, below the field's speed at START so the clamp is exercised
MAX_ACCEL = 0.5      # m/s^2
START = np.array([-0.1, 0.05])


@pytest.fixture(scope='module')
def model_file(tmp_path_factory):
    """Fit a small field on x, y and save it; return (path, field) for reference values."""
    field = fit_test_field(dims=['x', 'y'])
    path = tmp_path_factory.mktemp('model') / 'field.npz'
    field.save(str(path))
    return str(path), field


def pose_msg(xy, frame='world'):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y = float(xy[0]), float(xy[1])
    msg.pose.orientation.w = 1.0
    return msg


def linear(msg):
    return np.array([msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z])


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


class PoseFeeder:
    """Publishes a fixed pose at ~100 Hz from the test process while active."""

    def __init__(self, bed, xy):
        self.pub = bed.publisher(PoseStamped, 'pose')
        self.xy = xy
        self.timer = bed.node.create_timer(0.01, lambda: self.pub.publish(pose_msg(self.xy)))

    def stop(self):
        self.timer.cancel()


def set_parameter(bed, name, value, ros_type):
    field = {ParameterType.PARAMETER_DOUBLE: 'double_value',
             ParameterType.PARAMETER_STRING_ARRAY: 'string_array_value',
             ParameterType.PARAMETER_STRING: 'string_value'}[ros_type]
    parameter_value = ParameterValue(type=ros_type)
    setattr(parameter_value, field, value)
    request = SetParameters.Request(parameters=[Parameter(name=name, value=parameter_value)])
    return bed.call(SetParameters, '/cvf_policy/set_parameters', request).results[0]


def test_rate_limits_and_pose_timeout(bed, model_file):
    path, field = model_file
    commands = bed.collect(TwistStamped, 'cmd_vel')
    bed.start('policy_node', model_path=path, dims=['x', 'y'], rate_hz=RATE_HZ,
              max_linear_speed=MAX_SPEED, max_linear_accel=MAX_ACCEL, pose_timeout=0.3,
              goal_tolerance=0.001)
    feeder = PoseFeeder(bed, START)
    bed.wait_for(lambda: len(commands) > 200 and np.linalg.norm(linear(commands[-1][1])) > 0,
                 30.0, 'non-zero cmd_vel')

    # Rate: count commands whose publisher stamps fall in a 3 s window.
    time.sleep(3.5)
    stamps = np.array([stamp(m) for _, m in commands])
    end = stamps[-1] - 0.2
    in_window = np.count_nonzero((stamps > end - 3.0) & (stamps <= end))
    rate = in_window / 3.0
    print(f'cmd_vel rate over 3 s: {rate:.1f} Hz (rate_hz {RATE_HZ})')
    assert rate >= 0.95 * RATE_HZ, f'cmd_vel at {rate:.1f} Hz, wanted >= 95% of {RATE_HZ}'

    # Steady state: clamped to max speed, in the direction of the field, in the pose frame.
    last = commands[-1][1]
    velocity = linear(last)
    expected = field(START)
    assert np.linalg.norm(expected) > MAX_SPEED * 1.5, 'test needs the clamp to be active'
    assert np.linalg.norm(velocity) == pytest.approx(MAX_SPEED, rel=1e-6)
    cosine = velocity[:2] @ expected / (np.linalg.norm(velocity) * np.linalg.norm(expected))
    assert cosine > 0.9999
    assert velocity[2] == 0.0 and last.header.frame_id == 'world'
    assert not np.any(linear(last)[2:]) and last.twist.angular.z == 0.0

    # Stale pose: commands ramp to exactly zero within the acceleration limit.
    feeder.stop()
    stopped_at, stopped_wall = time.monotonic(), time.time()
    # The zero can reach this process late on a loaded machine: wait for it and 50 commands
    # more, then check by the node's stamps that it came in time and held.
    bed.wait_for(lambda: commands[-1][0] > stopped_at and not linear(commands[-1][1]).any(),
                 10.0, 'zero cmd_vel with a stale pose')
    seen = len(commands)
    bed.wait_for(lambda: len(commands) > seen + 50, 10.0, 'commands after the zero')
    after = [(t, m) for t, m in list(commands) if t > stopped_at]
    speeds = np.array([np.linalg.norm(linear(m)) for _, m in after])
    first_zero = int(np.flatnonzero(speeds == 0.0)[0])
    assert not speeds[first_zero:].any(), 'moved again with a stale pose'
    late = stamp(after[first_zero][1]) - stopped_wall
    assert late <= 0.3 + MAX_SPEED / MAX_ACCEL + 0.5, f'zero {late:.2f} s after the last pose'
    assert speeds[:10].min() > 0.0, 'dropped to zero before pose_timeout'
    steps = np.abs(np.diff(speeds))
    assert steps.max() <= MAX_ACCEL / RATE_HZ * (1 + 1e-6), 'ramp exceeded max_linear_accel'
    # The whole command history respects the acceleration limit per tick.
    history = np.array([linear(m) for _, m in commands])
    assert np.linalg.norm(np.diff(history, axis=0), axis=1).max() <= (
        MAX_ACCEL / RATE_HZ * (1 + 1e-6))


def test_model_topic_goal_enable_and_reload(bed, model_file, tmp_path):
    path, field = model_file
    commands = bed.collect(TwistStamped, 'cmd_vel')
    predicted = bed.collect(Path, '/cvf_policy/predicted_path')
    bed.start('policy_node', dims=['x', 'y'], rate_hz=100.0, max_linear_speed=1.0,
              max_linear_accel=100.0, pose_timeout=0.5)
    feeder = PoseFeeder(bed, START)
    bed.wait_for(lambda: len(commands) > 50, 30.0, 'cmd_vel with no model')
    assert all(not linear(m).any() for _, m in commands), 'moved without a model'

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    model_pub = bed.publisher(UInt8MultiArray, 'model', latched)
    bed.wait_for_subscribers(model_pub)
    # A corrupt model is rejected and the node keeps running, still without a model.
    model_pub.publish(UInt8MultiArray(data=array.array('B', b'not a model file at all')))
    bed.wait_for(lambda: 'rejected model from the model topic' in bed.processes[0].output(),
                 10.0, 'the rejection of the corrupt model')
    assert bed.processes[0].alive()
    assert not linear(commands[-1][1]).any()

    model_pub.publish(UInt8MultiArray(data=array.array('B', field.to_bytes())))
    bed.wait_for(lambda: linear(commands[-1][1]).any(), 10.0, 'motion after the model arrived')
    time.sleep(0.2)
    np.testing.assert_allclose(linear(commands[-1][1])[:2], field(START), rtol=1e-6, atol=1e-9)

    # predicted_path: a rollout from the current pose that gets closer to the goal.
    bed.wait_for(lambda: predicted, 5.0, 'a predicted path')
    rollout = predicted[-1][1]
    points = np.array([[p.pose.position.x, p.pose.position.y] for p in rollout.poses])
    assert len(points) > 10 and rollout.header.frame_id == 'world'
    np.testing.assert_allclose(points[0], START)
    assert np.linalg.norm(points[-1] - field.goal_) < 0.2 * np.linalg.norm(START - field.goal_)

    # ... published at most 10 times a second, from a thread that does not slow cmd_vel.
    # Counted by publisher stamps over 1.5 s wholly received: arrival times bunch under load.
    first = stamp(predicted[-1][1])
    bed.wait_for(lambda: stamp(predicted[-1][1]) > first + 1.6, 10.0, '1.6 s of predicted paths')
    stamps = np.array([stamp(m) for _, m in list(predicted)])
    recent = stamps[(stamps > first) & (stamps <= first + 1.5)]
    assert 5 <= len(recent) <= 16, f'{len(recent)} predicted paths in 1.5 s'

    # Bad poses are ignored (logged), the node keeps commanding from the good ones.
    bad_pub = bed.publisher(PoseStamped, 'pose')
    bed.wait_for_subscribers(bad_pub)
    nan_pose = pose_msg([float('nan'), 0.0])
    no_orientation = pose_msg([0.3, 0.3])
    no_orientation.pose.orientation.w = 0.0

    # The publisher can see the node's subscription before the node has matched this new
    # writer, so a first sample may not arrive: resend until the (throttled) warning shows.
    # One bad pose at a time: the node keeps only the newest pose (depth 1), so of a burst a
    # busy node may only ever see the last.
    def reported(msg, warning):
        def check():
            bad_pub.publish(msg)
            time.sleep(0.05)
            return warning in bed.processes[0].output()
        return check

    in_map = pose_msg([0.3, 0.3], frame='map')
    for msg, warning in ((nan_pose, 'ignoring pose: pose has a non-finite position'),
                         (no_orientation, 'ignoring pose: pose has a zero-norm orientation'),
                         (in_map, "ignoring every pose in frame 'map'")):
        bed.wait_for(reported(msg, warning), 10.0, f'the warning {warning!r}')
    assert bed.processes[0].alive()
    np.testing.assert_allclose(linear(commands[-1][1])[:2], field(START), rtol=1e-6, atol=1e-9)

    # goal moves the attractor: the field there equals the original field translated.
    goal = np.array([0.05, 0.1])
    goal_pub = bed.publisher(PoseStamped, 'goal')
    bed.wait_for_subscribers(goal_pub)
    goal_pub.publish(pose_msg(goal))
    moved = field.with_goal(goal)
    bed.wait_for(lambda: np.allclose(linear(commands[-1][1])[:2], moved(START), rtol=1e-6,
                                     atol=1e-9), 5.0, 'commands of the moved field')

    # Within goal_tolerance (default 1 mm) of the attractor: zero twists.
    feeder.xy = goal + np.array([0.0006, 0.0])
    bed.wait_for(lambda: not linear(commands[-1][1]).any(), 5.0, 'zero cmd_vel at the goal')
    feeder.xy = START
    # Moving again first, so that the zero waited for below is the disable's, not the goal's.
    bed.wait_for(lambda: linear(commands[-1][1]).any(), 5.0, 'motion away from the goal')

    # enable false: zero twists (waited for: they can arrive late); true: commanding again.
    answer = bed.call(SetBool, '/cvf_policy/enable', SetBool.Request(data=False))
    answered = time.time()
    assert answer.success
    bed.wait_for(lambda: not linear(commands[-1][1]).any(), 10.0, 'zero cmd_vel after disabling')
    # ... stamped by the node within 0.2 s of the answer (the ramp takes a tick here).
    last_moving = next(m for _, m in reversed(list(commands)) if linear(m).any())
    first_zero = [m for _, m in list(commands) if stamp(m) > stamp(last_moving)][0]
    assert stamp(first_zero) - answered <= 0.2, 'zero twists came late after disabling'
    assert bed.call(SetBool, '/cvf_policy/enable', SetBool.Request(data=True)).success
    bed.wait_for(lambda: linear(commands[-1][1]).any(), 5.0, 'motion after enable')

    # ~/reload without model_path fails; with a model of other dims it fails and keeps the
    # current model; with the right file it succeeds.
    answer = bed.call(Trigger, '/cvf_policy/reload')
    assert not answer.success and 'model_path is empty' in answer.message
    other = fit_test_field(dims=['x', 'z'])
    other_path = str(tmp_path / 'xz.npz')
    other.save(other_path)
    result = set_parameter(bed, 'model_path', other_path, ParameterType.PARAMETER_STRING)
    assert result.successful, result.reason
    answer = bed.call(Trigger, '/cvf_policy/reload')
    assert not answer.success and "trained on dims ['x', 'z']" in answer.message, answer.message
    assert linear(commands[-1][1]).any(), 'lost the model after a rejected reload'
    assert set_parameter(bed, 'model_path', path, ParameterType.PARAMETER_STRING).successful
    answer = bed.call(Trigger, '/cvf_policy/reload')
    assert answer.success, answer.message
    feeder.stop()


def test_parameters_validated_at_start_and_run_time(bed):
    bad = bed.start('policy_node', rate_hz=-5.0)
    bad_dims = bed.start('policy_node', dims=['x', 'q'])
    no_dims = bed.start('policy_node', dims=[])    # untyped on the command line
    assert bad.proc.wait(30) == 2 and bad_dims.proc.wait(30) == 2 and no_dims.proc.wait(30) == 2
    assert 'rate_hz' in bad.output() and 'out of range' in bad.output()
    assert "unknown axis 'q'" in bad_dims.output()
    assert 'dims is empty' in no_dims.output() and 'Traceback' not in no_dims.output()
    bed.processes.clear()

    commands = bed.collect(TwistStamped, 'cmd_vel')
    bed.start('policy_node', dims=['x', 'y'], rate_hz=RATE_HZ)
    bed.wait_for(lambda: len(commands) > 100, 30.0, 'cmd_vel')
    result = set_parameter(bed, 'max_linear_speed', -1.0, ParameterType.PARAMETER_DOUBLE)
    assert not result.successful and 'out of range' in result.reason
    result = set_parameter(bed, 'max_linear_speed', 0.0, ParameterType.PARAMETER_DOUBLE)
    assert not result.successful and 'max_linear_speed must be > 0' in result.reason
    result = set_parameter(bed, 'pose_timeout', float('nan'), ParameterType.PARAMETER_DOUBLE)
    assert not result.successful
    result = set_parameter(bed, 'dims', ['x'], ParameterType.PARAMETER_STRING_ARRAY)
    assert not result.successful and 'read-only' in result.reason
    result = set_parameter(bed, 'goal_tolerance', -0.1, ParameterType.PARAMETER_DOUBLE)
    assert not result.successful

    # rate_hz changes at run time, within its range: a period of minutes would hold the
    # command loop asleep through every later change.
    result = set_parameter(bed, 'rate_hz', 0.01, ParameterType.PARAMETER_DOUBLE)
    assert not result.successful and 'out of range' in result.reason
    result = set_parameter(bed, 'rate_hz', 100.0, ParameterType.PARAMETER_DOUBLE)
    assert result.successful, result.reason
    changed = time.time()   # the node took the new rate before answering
    # By stamps, from 0.5 s after the change: the commands can arrive late on a loaded machine.
    bed.wait_for(lambda: stamp(commands[-1][1]) > changed + 1.5, 10.0,
                 'commands 1.5 s after the change')
    stamps = np.array([stamp(m) for _, m in list(commands)])
    end = stamps[-1]
    rate = np.count_nonzero(stamps > end - 1.0)
    assert 90 <= rate <= 110, f'{rate} commands in the last second after rate_hz := 100'
