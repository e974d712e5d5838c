"""Orientation over DDS: cvf_policy turns cvf_sim to the goal pose, position and orientation."""

import math
import os
import sys
import time

from cvf_ros.learning import rotations
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import fit_pose_field
from cvf_ros.nodes.conversions import demonstration_to_path
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from std_srvs.srv import Trigger

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'core'))
from test_control_orientation import DIMS, GOAL_Q, wrist_turns  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REACH = 2e-3                    # m
REACH_ANGLE = math.radians(1.0)
SETTINGS = {'kernel': 'gaussian_separable', 'n_features': 120, 'bandwidth': 0.3,
            'regularization': 1e-4, 'seed': 0}


def pose_of(msg):
    p, o = msg.pose.position, msg.pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w])


def wait_for_pose(bed, poses, position, orientation, what):
    def there():
        if not poses:
            return False
        p, q = pose_of(poses[-1][1])
        return (np.linalg.norm(p - position) < REACH
                and rotations.angle_between(q, orientation) < REACH_ANGLE)
    bed.wait_for(there, 60.0, what)
    p, q = pose_of(poses[-1][1])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-9   # the sim stays on the unit quaternion
    return np.linalg.norm(p - position), math.degrees(rotations.angle_between(q, orientation))


def start_sim(bed, position, orientation):
    bed.start('sim_node', initial_position=[float(v) for v in position],
              initial_orientation=[float(v) for v in orientation], rate_hz=200.0,
              frame_id='world')


def test_trainer_policy_and_sim_reach_the_goal_pose(bed):
    demos = wrist_turns()
    start = np.array([0.33, -0.03, 0.21])
    start_q = rotations.multiply(rotations.exp([0.05, -0.04, math.radians(70)]), GOAL_Q)
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('trainer_node', dims=DIMS, frame_id='world', **SETTINGS)
    bed.start('policy_node', dims=DIMS, rate_hz=500.0, goal_tolerance=0.5e-3)
    start_sim(bed, start, start_q)
    retrain = bed.client(Trigger, '/cvf_trainer/retrain')
    pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(pub)
    for demo in demos:
        pub.publish(demonstration_to_path(demo.positions, demo.times, DIMS, 'world',
                                          orientations=demo.orientations))
    bed.wait_for(lambda: f'demonstrations[{len(demos) - 1}]' in bed.processes[0].output(),
                 10.0, 'the trainer to keep the demonstrations')
    answer = bed.call(Trigger, '/cvf_trainer/retrain', client=retrain, timeout=180.0)
    assert answer.success, answer.message
    goal = np.mean([d.positions[-1] for d in demos], axis=0)
    tic = time.monotonic()
    distance, angle = wait_for_pose(bed, poses, goal, GOAL_Q, 'the goal pose')
    print(f'goal pose reached in {time.monotonic() - tic:.1f} s: {distance * 1e3:.2f} mm, '
          f'{angle:.3f} deg')

    # A goal pose turns the attractor: position and orientation follow it.
    new_goal = goal + [-0.05, 0.05, 0.0]
    new_q = rotations.multiply(rotations.exp([0.0, 0.0, -0.5]), GOAL_Q)
    goal_pub = bed.publisher(PoseStamped, 'goal')
    bed.wait_for_subscribers(goal_pub)
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in new_goal)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in new_q)
    goal_pub.publish(msg)
    distance, angle = wait_for_pose(bed, poses, new_goal, new_q, 'the moved goal pose')
    print(f'moved goal pose reached: {distance * 1e3:.2f} mm, {angle:.3f} deg')


def test_policy_refuses_poses_with_bad_quaternions_and_keeps_commanding(bed, tmp_path):
    field, _, _ = fit_pose_field(ContractingVectorField(**SETTINGS), wrist_turns(), DIMS)
    field.annotations['frame_id'] = 'world'
    path = str(tmp_path / 'model.npz')
    field.save(path)
    policy = bed.start('policy_node', dims=DIMS, model_path=path)
    pub = bed.publisher(PoseStamped, 'pose')
    bed.wait_for_subscribers(pub)
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.orientation.w = 1.3

    # The pose topic is best effort and the policy may match this new writer after it saw the
    # policy: resend until the refusal shows, as a burst could all be lost.
    def refused():
        pub.publish(msg)
        time.sleep(0.02)
        return 'norm 1.3' in policy.output()

    bed.wait_for(refused, 10.0, 'the refusal of a non-unit pose')
    assert policy.alive()


def test_policy_turns_the_sim_to_the_goal_orientation_from_a_model_file(bed, tmp_path):
    field, space, _ = fit_pose_field(ContractingVectorField(**SETTINGS), wrist_turns(), DIMS)
    path = str(tmp_path / 'model.npz')
    field.save(path)
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('policy_node', dims=DIMS, model_path=path, goal_tolerance=0.5e-3)
    start_q = rotations.multiply(rotations.exp([-0.03, 0.06, math.radians(50)]), GOAL_Q)
    start_sim(bed, [0.31, 0.02, 0.19], start_q)
    distance, angle = wait_for_pose(bed, poses, field.goal_[:3], space.goal_orientation,
                                    'the goal pose')
    print(f'goal pose from the model file: {distance * 1e3:.2f} mm, {angle:.3f} deg')


def test_pose_demo_reaches_the_goal_pose_and_draws_it(tmp_path):
    import subprocess
    out = tmp_path / 'out'
    run = subprocess.run([sys.executable, '-m', 'cvf_ros.demo.closed_loop', '--pose', '--out',
                          str(out)], capture_output=True, text=True, timeout=300)
    print(run.stdout[-3000:], run.stderr[-3000:])
    assert run.returncode == 0
    assert 'reached the goal' in run.stdout and ' deg after ' in run.stdout
    assert (out / 'closed_loop.png').stat().st_size > 10000
