"""
A DDS fuzz storm against live nodes: >= 10,000 random and malformed messages, then a valid loop.

The storm (fuzz_storm.py, its own process) sends poses, goals, paths and model blobs to a
policy and a trainer (each its own process), and calls the trainer's demonstration services
(list, drop the last, drop by a random name) in between. Afterwards both are alive, every
service call was answered, every twist the policy published is finite and within the speed
and acceleration limits, and a valid loop still works: the trainer learns from good
demonstrations, the policy takes the new model and drives a simulated end effector to the goal.

The policy and the trainer hold a model key, and half the storm's models are forgeries of the
policy's signed model (no signature, another key, changed after signing, a replayed older model
with another goal, oversize messages): the policy keeps its trusted model through all of them.
"""

import json
import os
import random
import sys

from cvf_ros.learning import model_file
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.signing import ModelKey, sign_model
from cvf_ros.nodes.conversions import demonstration_to_path
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from ros_harness import fit_test_field, synthetic_demonstrations
from std_srvs.srv import Trigger
from test_ros_trust import make_key

pytestmark = pytest.mark.ros

COUNTS = {'poses': 6000, 'goals': 1000, 'paths': 2000, 'models': 1000, 'calls': 300}
RATE, MAX_SPEED, MAX_ACCEL = 500.0, 0.05, 0.5
QUICK = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 100, 'seed': 0}
HERE = os.path.dirname(os.path.abspath(__file__))
OVERSIZE = 200000    # the policy's max_model_bytes in the storm (bytes); the model is ~40 KB


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_nodes_survive_a_fuzz_storm_and_the_loop_still_works(bed, tmp_path):
    field = fit_test_field(dims=['x', 'y'], frame_id='world')
    private, public = make_key(tmp_path, 'trainer')
    stranger, _ = make_key(tmp_path, 'stranger')
    key = ModelKey(private)
    model_path = str(tmp_path / 'policy_model.npz')
    model_file.write_atomically(model_path, sign_model(field.to_bytes(), key, 2))
    old_path = str(tmp_path / 'old_model.npz')     # signed, older, another goal
    model_file.write_atomically(old_path, sign_model(
        field.with_goal(field.goal_ + [0.05, -0.03]).to_bytes(), key, 1))
    trained_path = str(tmp_path / 'trained.npz')
    commands = bed.collect(TwistStamped, 'cmd_vel', keep=10 ** 7)
    policy = bed.start('policy_node', model_path=model_path, dims=['x', 'y'], rate_hz=RATE,
                       max_linear_speed=MAX_SPEED, max_linear_accel=MAX_ACCEL,
                       pose_timeout=0.2, goal_tolerance=0.001, model_key_file=public,
                       max_model_bytes=OVERSIZE)
    trainer = bed.start('trainer_node', dims=['x', 'y'], model_path=trained_path,
                        model_key_file=private, **QUICK)
    bed.client(Trigger, '/cvf_trainer/retrain')
    bed.wait_for(lambda: len(commands) > 50, 30.0, 'cmd_vel before the storm')
    # Poses also go into a recording while the storm lasts.
    assert bed.call(Trigger, '/cvf_trainer/start_recording').success

    seed = random.SystemRandom().randrange(2 ** 31)
    storm = bed.start('storm', argv=[sys.executable, os.path.join(HERE, 'fuzz_storm.py'),
                                     str(seed)] + [str(v) for v in COUNTS.values()]
                      + [model_path, old_path, stranger, str(OVERSIZE)])
    bed.wait_for(lambda: storm.proc.poll() is not None, 240.0, 'the storm to end')
    assert storm.proc.returncode == 0, storm.output()
    sent = json.loads(storm.output().strip().splitlines()[-1])
    print('storm:', sent)
    assert sent['total'] >= 10000 and sent['pose'] == COUNTS['poses']
    # Every call of the demonstration services was answered, each with its reason.
    assert sent['call'] == COUNTS['calls'] and sent['answered'] == sent['requests'], sent
    assert sent['silent'] == 0, sent
    assert policy.alive() and trainer.alive()

    # Every twist published so far: finite, within the speed limit, and within one
    # acceleration step of the one before.
    velocities = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z]
                           for _, m in sorted(((stamp(m), k), m)
                                              for k, (_, m) in enumerate(list(commands)))])
    angular = np.array([[m.twist.angular.x, m.twist.angular.y, m.twist.angular.z]
                        for _, m in list(commands)])
    assert np.isfinite(velocities).all() and not angular.any()
    speeds = np.linalg.norm(velocities, axis=1)
    steps = np.linalg.norm(np.diff(velocities, axis=0), axis=1)
    print(f'{len(velocities)} twists during the storm: max speed {speeds.max():.4g} m/s, '
          f'max step {steps.max():.4g} m/s, {np.count_nonzero(speeds)} non-zero')
    assert speeds.max() <= MAX_SPEED * (1 + 1e-9)
    assert steps.max() <= MAX_ACCEL / RATE * (1 + 1e-6)
    assert np.count_nonzero(speeds) > 0, 'the valid poses of the storm never moved the policy'

    # Not one of the storm's models was taken: the signed model from model_path still runs.
    log = policy.output()
    assert 'model from the model topic (' not in log
    for refusal in ('the model is not signed', 'signed with key', 'does not match its content',
                    'a replayed old model', 'refused a model message of'):
        assert refusal in log, refusal
    assert sent['forged']['replayed'] > 0 and sent['forged']['oversize'] > 0

    # The nodes answered and said why they refused things.
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    print('stop_recording after the storm:', answer.message)
    assert 'recording[0]' in answer.message   # kept, or rejected with its own reason
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    print('retrain after the storm:', answer.message[:300])
    assert 'rejected' in answer.message
    assert 'rejected model from the model topic' in policy.output()
    assert 'ignoring pose' in policy.output()

    # A valid loop: good demonstrations -> retrain -> the policy drives the sim to the goal.
    assert bed.call(Trigger, '/cvf_trainer/clear_demonstrations').success
    path_pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(path_pub)
    demos = synthetic_demonstrations()
    before = trainer.output().count('kept demonstrations[')
    for demo in demos:
        path_pub.publish(demonstration_to_path(demo.positions, demo.times + 50.0, ['x', 'y'],
                                               'world'))
    bed.wait_for(lambda: trainer.output().count('kept demonstrations[') >= before + 3, 10.0,
                 'the good demonstrations to be kept')
    installs = policy.output().count('from the model topic (')
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success and answer.message.startswith('3 demos'), answer.message
    trained = ContractingVectorField.load(trained_path)
    line = f'model from the model topic ({os.path.getsize(trained_path)} bytes) in use'
    bed.wait_for(lambda: policy.output().count(line) > 0 and policy.output().count(
        'from the model topic (') > installs, 10.0, 'the policy to take the trained model')
    goal_pub = bed.publisher(PoseStamped, 'goal')
    bed.wait_for_subscribers(goal_pub)
    goal = PoseStamped()
    goal.header.frame_id = 'world'
    goal.pose.position.x, goal.pose.position.y = (float(v) for v in trained.goal_)
    goal.pose.orientation.w = 1.0
    goal_pub.publish(goal)   # the storm's last valid goal moved the attractor
    bed.wait_for(lambda: 'attractor moved to ' + str(trained.goal_.tolist())
                 in policy.output(), 10.0, 'the attractor back at the trained goal')

    poses = bed.collect(PoseStamped, 'pose')
    start = demos[0].positions[0]
    bed.start('sim_node', initial_position=[float(start[0]), float(start[1]), 0.0],
              rate_hz=200.0)

    def distance():
        if not poses:
            return np.inf
        p = poses[-1][1].pose.position
        return float(np.hypot(p.x - trained.goal_[0], p.y - trained.goal_[1]))

    bed.wait_for(lambda: distance() < 0.002, 40.0, 'the sim to reach the goal')
    print(f'after the storm the loop reached the goal: {distance() * 1000:.2f} mm')
