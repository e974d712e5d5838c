"""cvf_sim over DDS: integrates cmd_vel, publishes pose, survives bad commands, resets."""

import math
import time

from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
import pytest
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros


def twist(vx=0.0, vy=0.0, frame='world'):
    msg = TwistStamped()
    msg.header.frame_id = frame
    msg.twist.linear.x, msg.twist.linear.y = vx, vy
    return msg


def position(msg):
    return (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z)


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def wait_for_pose_after(bed, poses, after, what):
    """Wait for a pose the sim stamped after ``after`` (time.time()); return the latest."""
    # By stamp, not by arrival: on a loaded machine the latest pose here can be an old one.
    bed.wait_for(lambda: poses and stamp(poses[-1][1]) > after, 10.0, what)
    return poses[-1][1]


def test_sim_integrates_commands_and_resets(bed):
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('sim_node', initial_position=[0.1, 0.2], rate_hz=100.0, frame_id='world',
              cmd_timeout=0.3)
    bed.wait_for(lambda: len(poses) > 20, 30.0, 'poses from cvf_sim')
    first = poses[-1][1]
    assert position(first) == pytest.approx((0.1, 0.2, 0.0))
    assert first.header.frame_id == 'world'
    assert first.pose.orientation.w == 1.0

    # Publishing rate over 200 periods of publisher stamps once running: over the first poses
    # (a process still settling) or over 20 periods, one stall of the shared machine (~0.1 s)
    # measured 64 and 69 Hz in full runs.
    bed.wait_for(lambda: len(poses) > 240, 30.0, '240 poses from cvf_sim')
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in poses[40:241]]
    rate = 200 / (stamps[-1] - stamps[0])
    assert 80.0 < rate < 120.0, f'pose rate {rate:.1f} Hz, expected about 100'

    cmd = bed.publisher(TwistStamped, 'cmd_vel')
    bed.wait_for_subscribers(cmd)
    # Bad commands first: a NaN and one in the wrong frame must both be ignored.
    cmd.publish(twist(vx=math.nan))
    cmd.publish(twist(vx=5.0, frame='map'))
    time.sleep(0.3)
    assert position(poses[-1][1]) == pytest.approx((0.1, 0.2, 0.0))

    start = time.monotonic()
    while time.monotonic() - start < 1.0:
        cmd.publish(twist(vx=0.1, vy=-0.05))
        time.sleep(0.02)
    # 0.6 s on, past cmd_timeout: the end effector must have stopped.
    stopped = wait_for_pose_after(bed, poses, time.time() + 0.6, 'a pose 0.6 s on')
    x, y, _ = position(stopped)
    # 1 s of commands plus at most cmd_timeout of coasting on the last one.
    assert 0.1 + 0.09 < x < 0.1 + 0.1 * 1.35, f'x = {x}'
    assert 0.2 - 0.05 * 1.35 < y < 0.2 - 0.045, f'y = {y}'
    later = wait_for_pose_after(bed, poses, stamp(stopped) + 0.3, 'a pose 0.3 s later')
    assert position(later) == pytest.approx((x, y, 0.0)), 'kept moving after timeout'

    answer = bed.call(Trigger, '/cvf_sim/reset')
    assert answer.success, answer.message
    reset = wait_for_pose_after(bed, poses, time.time(), 'a pose after the reset')
    assert position(reset) == pytest.approx((0.1, 0.2, 0.0))


def push(dx=0.0, dy=0.0, frame='world'):
    msg = Vector3Stamped()
    msg.header.frame_id = frame
    msg.vector.x, msg.vector.y = dx, dy
    return msg


def test_sim_is_pushed_by_a_displacement_and_ignores_bad_ones(bed):
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('sim_node', initial_position=[0.1, 0.2], rate_hz=100.0, frame_id='world')
    bed.wait_for(lambda: poses, 30.0, 'poses from cvf_sim')
    pusher = bed.publisher(Vector3Stamped, 'push')
    bed.wait_for_subscribers(pusher)
    pusher.publish(push(dx=math.nan))
    pusher.publish(push(dx=0.5, frame='map'))
    time.sleep(0.3)
    assert position(poses[-1][1]) == pytest.approx((0.1, 0.2, 0.0))
    pusher.publish(push(dx=0.02, dy=-0.01))
    bed.wait_for(lambda: position(poses[-1][1])[0] > 0.11, 10.0, 'the pushed pose')
    assert position(poses[-1][1]) == pytest.approx((0.12, 0.19, 0.0))
    time.sleep(0.3)       # no command: it stays where the push left it
    assert position(poses[-1][1]) == pytest.approx((0.12, 0.19, 0.0))


def test_sim_turns_on_the_unit_quaternion(bed):
    from cvf_ros.learning import rotations
    import numpy as np

    start_q = rotations.exp([0.0, math.pi / 2, 0.0])
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('sim_node', initial_orientation=[float(v) for v in start_q], rate_hz=200.0,
              frame_id='world', cmd_timeout=0.3)
    bed.wait_for(lambda: len(poses) > 5, 30.0, 'poses from cvf_sim')

    def orientation():
        o = poses[-1][1].pose.orientation
        return np.array([o.x, o.y, o.z, o.w])

    assert rotations.angle_between(orientation(), start_q) < 1e-9
    cmd = bed.publisher(TwistStamped, 'cmd_vel')
    bed.wait_for_subscribers(cmd)
    msg = twist()
    msg.twist.angular.z = 0.5
    start = time.monotonic()
    while time.monotonic() - start < 2.0:
        cmd.publish(msg)
        time.sleep(0.02)
    # 0.5 s on, past cmd_timeout: it has stopped turning.
    wait_for_pose_after(bed, poses, time.time() + 0.5, 'a pose 0.5 s on')
    q = orientation()
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    # A world-frame turn about z after the initial turn about y: q = exp(angle z) * q0.
    turned = rotations.log(rotations.multiply(q, rotations.conjugate(start_q)))
    assert abs(turned[0]) < 1e-9 and abs(turned[1]) < 1e-9
    assert 0.5 * 2.0 * 0.95 < turned[2] < 0.5 * (2.0 + 0.3) * 1.05, f'turned {turned}'

    answer = bed.call(Trigger, '/cvf_sim/reset')
    assert answer.success, answer.message
    wait_for_pose_after(bed, poses, time.time(), 'a pose after the reset')
    assert rotations.angle_between(orientation(), start_q) < 1e-9
