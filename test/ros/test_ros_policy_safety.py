"""
cvf_policy under bad input, over DDS: each rejection, and the limits through every transition.

Every bad pose, goal and model kind is sent to a live node process; each must be refused with
its reason in the log while the previous model keeps commanding. The limits are checked on the
published twists themselves, across a model swap, a goal change, enable/disable, a stale pose
and a lowered speed limit.
"""

import array
import io
import json
import math
import time

from cvf_ros.learning import model_file
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField
from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import fit_test_field, synthetic_demonstrations
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool

pytestmark = pytest.mark.ros

START = np.array([-0.1, 0.05])
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def pose_msg(xy, frame='world', w=1.0):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y = float(xy[0]), float(xy[1])
    msg.pose.orientation.w = w
    return msg


def linear(msg):
    return np.array([msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z])


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def history(commands):
    """(K, 3) linear velocities in the order the node published them (by header stamp)."""
    ordered = sorted((stamp(m), k, linear(m)) for k, (_, m) in enumerate(list(commands)))
    return np.array([v for _, _, v in ordered])


def other_version(blob: bytes) -> bytes:
    arrays, metadata = model_file.decode(blob)
    buffer = io.BytesIO()
    np.savez(buffer, format_version=np.int64(model_file.FORMAT_VERSION + 1),
             metadata=np.array(json.dumps(metadata)), **arrays)
    return buffer.getvalue()


def zip_bomb(blob: bytes) -> bytes:
    """Return the model with theta replaced by 64 MB of zeros, deflated to under 1 MB."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays['theta'] = np.zeros(model_file.MAX_EXPANDED_BYTES // 8 + 1)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def three_d_field(annotate: bool):
    demos = [Demonstration(np.c_[d.positions, 0.5 * d.positions[:, 0]], d.times)
             for d in synthetic_demonstrations()]
    field = ContractingVectorField(kernel='curl_free', n_features=50, bandwidth=0.5,
                                   regularization=1e-3, n_contraction_points=50).fit(demos)
    if annotate:
        field.annotations.update(dims=['x', 'y', 'z'], frame_id='world')
    return field


def set_parameter(bed, name, value):
    request = SetParameters.Request(parameters=[Parameter(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
    return bed.call(SetParameters, '/cvf_policy/set_parameters', request).results[0]


@pytest.fixture(scope='module')
def fields(tmp_path_factory):
    field = fit_test_field(dims=['x', 'y'], frame_id='world')
    path = tmp_path_factory.mktemp('model') / 'field.npz'
    field.save(str(path))
    other = field.with_goal([0.05, 0.15])   # a model that points elsewhere
    return str(path), field, other


def test_bad_models_poses_and_goals_are_refused_with_their_reason(bed, fields):
    path, field, _ = fields
    commands = bed.collect(TwistStamped, 'cmd_vel')
    policy = bed.start('policy_node', model_path=path, dims=['x', 'y'], frame_id='world',
                       rate_hz=200.0, max_linear_speed=10.0, max_linear_accel=1000.0,
                       pose_timeout=0.3)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    good = {'on': True}
    bed.node.create_timer(0.01, lambda: good['on'] and pose_pub.publish(pose_msg(START)))
    expected = field(START)

    def commanding_the_field():
        return commands and np.allclose(linear(commands[-1][1])[:2], expected, rtol=1e-6,
                                        atol=1e-12)

    bed.wait_for(commanding_the_field, 30.0, 'cmd_vel of the model file')

    blob = field.to_bytes()
    flipped = bytearray(blob)
    flipped[40:60] = bytes(20)          # the zip header of the first member
    bad_models = [
        ('truncated', blob[:len(blob) // 2], 'corrupt or truncated model data'),
        ('zeroed header', bytes(flipped), 'rejected model from the model topic'),
        ('not a model', b'hello, policy' * 10, 'corrupt or truncated model data'),
        ('empty', b'', 'model data is empty'),
        ('other version', other_version(blob), 'format version 2 is not supported'),
        ('other dims', fit_test_field(dims=['x', 'z']).to_bytes(),
         "trained on dims ['x', 'z'], this node commands dims ['x', 'y']"),
        ('3-D, annotated', three_d_field(True).to_bytes(), "trained on dims ['x', 'y', 'z']"),
        ('3-D, no annotations', three_d_field(False).to_bytes(),
         "the model has 3 dimensions, dims is ['x', 'y']"),
        ('other frame', fit_test_field(frame_id='map').to_bytes(),
         "the model was trained in frame 'map', this node commands in frame 'world'"),
        ('zip bomb', zip_bomb(blob), 'refused'),
    ]
    model_pub = bed.publisher(UInt8MultiArray, 'model', LATCHED)
    bed.wait_for_subscribers(model_pub)
    for name, data, reason in bad_models:
        before = policy.output().count('rejected model from the model topic')
        model_pub.publish(UInt8MultiArray(data=array.array('B', data)))
        bed.wait_for(lambda: policy.output().count('rejected model from the model topic')
                     > before, 10.0, f'the rejection of the {name} model')
        lines = [line for line in policy.output().splitlines() if reason in line]
        assert lines, f'{name}: {reason!r} not in the log'
        assert 'keeping the current one' in lines[-1], lines[-1]
        time.sleep(0.05)
        assert commanding_the_field(), f'the {name} model changed the command'
    assert policy.alive()

    # Bad goals: ignored with the reason, the attractor stays.
    goal_pub = bed.publisher(PoseStamped, 'goal')
    bed.wait_for_subscribers(goal_pub)
    bad_goals = [(pose_msg([math.nan, 0.0]), 'ignoring goal: pose has a non-finite position'),
                 (pose_msg([0.0, 0.0], frame='map'),
                  "ignoring every goal in frame 'map': 'world' is the frame_id parameter"),
                 (pose_msg([0.0, 0.0], w=0.0), 'ignoring goal: pose has a zero-norm')]
    for msg, reason in bad_goals:
        bed.wait_for(lambda: goal_pub.publish(msg) or time.sleep(0.05) or reason
                     in policy.output(), 10.0, reason)
    assert commanding_the_field(), 'a bad goal moved the attractor'

    # Bad poses only: each kind is warned about (throttled per kind), and after pose_timeout
    # the command is zero.
    good['on'] = False
    bad_poses = [(pose_msg([math.nan, 0.0]), 'ignoring pose: pose has a non-finite position'),
                 (pose_msg([math.inf, 0.0]), 'ignoring pose: pose has a non-finite position'),
                 (pose_msg([0.3, 0.3], w=0.0), 'ignoring pose: pose has a zero-norm'),
                 (pose_msg([0.3, 0.3], w=math.nan), 'ignoring pose: pose has a non-finite '
                  'orientation'),
                 (pose_msg([0.3, 0.3], frame='map'),
                  "ignoring every pose in frame 'map': 'world' is the frame_id parameter")]
    stopped, stopped_wall = time.monotonic(), time.time()
    flood = bed.node.create_timer(
        0.005, lambda: [pose_pub.publish(m) for m, _ in bad_poses])
    for _, reason in bad_poses:
        bed.wait_for(lambda: reason in policy.output(), 10.0, reason)
    # The last good pose reaches the node, and its last commands this process, late on a
    # loaded machine: wait for the zero, then check it holds through 100 ticks of the flood.
    bed.wait_for(lambda: commands[-1][0] > stopped and not linear(commands[-1][1]).any(), 10.0,
                 'the pose timeout')
    first_zero = next(k for k, (t, m) in enumerate(list(commands))
                      if t > stopped and not linear(m).any())
    bed.wait_for(lambda: len(commands) > first_zero + 100, 10.0, 'commands on bad poses only')
    after = [m for _, m in list(commands)[first_zero:]]
    assert after and not any(linear(m).any() for m in after), 'moved on bad poses only'
    # ... and the node stamped the first zero within 0.4 s of the last good pose.
    assert stamp(after[0]) - stopped_wall <= 0.4, 'zero came late after the good poses stopped'
    flood.cancel()
    assert policy.alive()

    # A good pose again: commanding resumes.
    good['on'] = True
    bed.wait_for(commanding_the_field, 10.0, 'commands after good poses return')


def test_limits_hold_through_swap_goal_enable_and_a_lowered_limit(bed, fields):
    path, field, other = fields
    rate, max_speed, max_accel = 500.0, 0.05, 0.5
    max_dv = max_accel / rate
    commands = bed.collect(TwistStamped, 'cmd_vel')
    bed.start('policy_node', model_path=path, dims=['x', 'y'], rate_hz=rate,
              max_linear_speed=max_speed, max_linear_accel=max_accel, pose_timeout=0.3)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    at = {'xy': START}
    feeding = bed.node.create_timer(0.005, lambda: pose_pub.publish(pose_msg(at['xy'])))

    def settled_on(velocity, tolerance=1e-9):
        def check():
            return commands and np.allclose(linear(commands[-1][1])[:2], velocity,
                                            atol=tolerance)
        return check

    def clamp(v, limit=max_speed):
        speed = np.linalg.norm(v)
        return v if speed <= limit else v * (limit / speed)

    bed.wait_for(settled_on(clamp(field(START))), 30.0, 'the clamped command of the field')
    events = {}   # name -> [commands received before it, commands received once it settled]

    def mark(name):
        events[name] = [len(commands), None]

    def settled(name):
        events[name][1] = len(commands)

    # Model swap: a different field, a different direction; the command ramps over.
    assert np.linalg.norm(clamp(other(START)) - clamp(field(START))) > 5 * max_dv
    model_pub = bed.publisher(UInt8MultiArray, 'model', LATCHED)
    bed.wait_for_subscribers(model_pub)
    mark('swap')
    model_pub.publish(UInt8MultiArray(data=array.array('B', other.to_bytes())))
    bed.wait_for(settled_on(clamp(other(START))), 10.0, 'the command of the swapped model')
    settled('swap')

    # Goal change: the attractor jumps, the command ramps.
    goal = np.array([0.1, -0.1])
    moved = other.with_goal(goal)
    goal_pub = bed.publisher(PoseStamped, 'goal')
    bed.wait_for_subscribers(goal_pub)
    mark('goal')
    goal_pub.publish(pose_msg(goal))
    bed.wait_for(settled_on(clamp(moved(START))), 10.0, 'the command of the moved goal')
    settled('goal')

    # Disable: ramps down to zero; enable: ramps up again.
    mark('disable')
    assert bed.call(SetBool, '/cvf_policy/enable', SetBool.Request(data=False)).success
    bed.wait_for(settled_on(np.zeros(2), 0.0), 10.0, 'zero after disable')
    settled('disable')
    mark('enable')
    assert bed.call(SetBool, '/cvf_policy/enable', SetBool.Request(data=True)).success
    bed.wait_for(settled_on(clamp(moved(START))), 10.0, 'the command after enable')
    settled('enable')

    # Stale pose: ramps to zero.
    mark('stale')
    feeding.cancel()
    bed.wait_for(settled_on(np.zeros(2), 0.0), 10.0, 'zero with a stale pose')
    settled('stale')
    feeding = bed.node.create_timer(0.005, lambda: pose_pub.publish(pose_msg(at['xy'])))
    bed.wait_for(settled_on(clamp(moved(START))), 10.0, 'the command after the pose returns')

    # Poses far outside the demonstrations: whatever the field does there, the commands stay
    # finite and within the limits (checked below with the rest).
    for far in ([3.0, -2.0], [1e6, 1e6], [-1e150, 1e150], [1e300, 0.0]):
        count = len(commands)
        at['xy'] = np.array(far)
        bed.wait_for(lambda: len(commands) > count + 100, 10.0, f'commands at {far}')
    at['xy'] = START
    bed.wait_for(settled_on(clamp(moved(START))), 10.0, 'the command back at the start')

    # Everything so far, on the published twists: finite, within the speed limit, and never a
    # step larger than max_linear_accel / rate_hz between two consecutive commands.
    velocities = history(commands)
    assert np.isfinite(velocities).all()
    speeds = np.linalg.norm(velocities, axis=1)
    steps = np.linalg.norm(np.diff(velocities, axis=0), axis=1)
    print(f'{len(velocities)} twists: max speed {speeds.max():.6g} m/s (limit {max_speed}), '
          f'max step {steps.max():.6g} m/s (limit {max_dv})')
    assert speeds.max() <= max_speed * (1 + 1e-9)
    assert steps.max() <= max_dv * (1 + 1e-6)
    assert not velocities[:, 2].any()
    # Each transition really was rate limited (else the test could not fail): it took several
    # ticks at the full step. Its window ends where it was seen settled, not a fixed count on:
    # the service call before it, the model swap and late commands can take longer than that.
    for name, (start, end) in events.items():
        window = steps[max(start - 20, 0):end]
        full_steps = np.count_nonzero(window > 0.99 * max_dv)
        assert full_steps >= 3, f'{name}: only {full_steps} full-size steps, no ramp seen'

    # Lowering max_linear_speed below the current speed: the new limit holds from the next tick.
    low = 0.01
    assert set_parameter(bed, 'max_linear_speed', low).successful
    accepted = time.time()   # the node accepted it before answering

    # Commands stamped after the answer came back were computed with the new limit (one tick
    # may have read the old one just before).
    def later():
        return sorted((stamp(m), np.linalg.norm(linear(m))) for _, m in list(commands)
                      if stamp(m) > accepted)

    bed.wait_for(lambda: len(later()) > 50, 10.0, 'commands after the change')
    later = later()
    assert all(speed <= low * (1 + 1e-9) for _, speed in later[1:]), 'above the new limit'
    feeding.cancel()
