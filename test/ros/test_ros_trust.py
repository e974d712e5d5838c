"""
Trusted models over DDS: signed models, replays, oversize messages, bad keys, long Paths.

Node processes as in the other DDS tests; the test driver plays the forger (a participant in
the same domain publishing on ``model``), so every refusal is of a message that really crossed
DDS. What the policy commands is checked against the fields themselves: the limits are set out
of the way, so each command is the field in use at the pose.
"""

import array
import os
import subprocess
import time

from cvf_ros.learning import model_file
from cvf_ros.learning.signing import ModelKey, sign_model, verify_model
from cvf_ros.nodes.conversions import demonstration_to_path
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import fit_test_field, synthetic_demonstrations
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUT_OF_THE_WAY = {'max_linear_speed': 100.0, 'max_linear_accel': 1e6, 'pose_timeout': 0.5}
QUICK = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 100, 'seed': 0}
POSE = np.array([-0.08, 0.06])     # m: the two goals below pull from here in other directions
GOAL_A, GOAL_B = np.array([0.0, 0.0]), np.array([-0.16, -0.02])


def make_key(directory, name, mode=0o600):
    """Make an Ed25519 key pair with openssl (docs/security.md); return (private, public)."""
    private, public = (os.path.join(str(directory), name + ext) for ext in ('.key', '.pub'))
    subprocess.run(['openssl', 'genpkey', '-algorithm', 'ed25519', '-out', private], check=True,
                   capture_output=True)
    subprocess.run(['openssl', 'pkey', '-in', private, '-pubout', '-out', public], check=True,
                   capture_output=True)
    os.chmod(private, mode)
    os.chmod(public, 0o644)
    return private, public


def publish_model(publisher, data: bytes) -> None:
    publisher.publish(UInt8MultiArray(data=array.array('B', data)))


def stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def command_at(bed, commands, pose_pub, position, after: float):
    """Publish ``position`` as the pose until a command computed after ``after`` arrives."""
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x, msg.pose.position.y = (float(v) for v in position)
    msg.pose.orientation.w = 1.0
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        msg.header.stamp = bed.node.get_clock().now().to_msg()
        pose_pub.publish(msg)
        time.sleep(0.02)
        # By the publisher's stamp (``after`` is time.time()): a command computed before a
        # model swap can still arrive 0.1 s after it on a loaded machine.
        fresh = [m for _, m in list(commands) if stamp(m) > after + 0.1]
        if len(fresh) > 5 and (fresh[-1].twist.linear.x or fresh[-1].twist.linear.y):
            return np.array([fresh[-1].twist.linear.x, fresh[-1].twist.linear.y])
    raise AssertionError('no command from the pose')


def follows(command, field, position) -> bool:
    """Whether ``command`` (2,) points where ``field`` does at ``position`` (cosine > 0.99)."""
    expected = field(np.asarray(position, dtype=float))
    cosine = command @ expected / (np.linalg.norm(command) * np.linalg.norm(expected))
    return cosine > 0.99


def test_policy_with_a_key_refuses_forged_replayed_and_oversize_models(bed, tmp_path):
    private, public = make_key(tmp_path, 'trainer')
    stranger, _ = make_key(tmp_path, 'stranger')
    key, other = ModelKey(private), ModelKey(stranger)
    base = fit_test_field(dims=['x', 'y'], frame_id='world')
    field_a, field_b = base.with_goal(GOAL_A), base.with_goal(GOAL_B)
    assert not follows(field_a(POSE), field_b, POSE), 'the two goals must pull apart'
    old, current = sign_model(field_a.to_bytes(), key, 1), sign_model(field_b.to_bytes(), key, 2)
    model_path = str(tmp_path / 'model.npz')
    model_file.write_atomically(model_path, current)
    commands = bed.collect(TwistStamped, 'cmd_vel')
    policy = bed.start('policy_node', model_path=model_path, model_key_file=public,
                       dims=['x', 'y'], rate_hz=200.0, max_model_bytes=200000,
                       **OUT_OF_THE_WAY)
    pose_pub = bed.publisher(PoseStamped, 'pose')
    model_pub = bed.publisher(UInt8MultiArray, 'model', LATCHED)
    bed.wait_for_subscribers(model_pub)
    bed.wait_for(lambda: 'model from ' + model_path + ' in use' in policy.output(), 20.0,
                 'the signed model from model_path')
    # Node names travel apart from the topic match: until the policy has the driver's, its
    # warnings could only say the publisher is not announced yet. Seeing the policy's name
    # here means the discovery exchange between the two has happened.
    bed.wait_for(lambda: any(i.node_name == 'cvf_policy' for i in
                             bed.node.get_subscriptions_info_by_topic(model_pub.topic_name)),
                 20.0, 'the policy node named in the graph')
    time.sleep(0.5)
    assert follows(command_at(bed, commands, pose_pub, POSE, time.time()), field_b, POSE)

    tampered = dict(model_file.read_members(current))
    tampered['goal.npy'] = model_file.npy_bytes(GOAL_A)
    forgeries = [
        ('the model is not signed', field_a.to_bytes()),
        ('signed with key ' + other.key_id, sign_model(field_a.to_bytes(), other, 10 ** 18)),
        ('does not match its content', model_file.with_members(tampered, {})),
        ('not newer than 2 of the model in use (a replayed old model)', old),
    ]
    for reason, data in forgeries:
        publish_model(model_pub, data)
        bed.wait_for(lambda: reason in policy.output(), 20.0, f'the refusal: {reason}')
    publish_model(model_pub, b'\0' * 300000)
    bed.wait_for(lambda: 'refused a model message of' in policy.output(), 20.0,
                 'the oversize refusal')
    log = policy.output()
    print(log)
    for reason, _ in forgeries:
        lines = [line for line in log.splitlines() if reason in line]
        assert len(lines) == 1, lines                          # one warning per refusal
        assert 'WARN' in lines[0] and 'publisher /cvf_test_driver' in lines[0], lines[0]
    assert 'larger than max_model_bytes 200000' in log
    # Still the trusted model, commanding from the same pose.
    assert follows(command_at(bed, commands, pose_pub, POSE, time.time()), field_b, POSE)

    # ~/reload checks the file's signature too.
    model_file.write_atomically(model_path, field_a.to_bytes())
    answer = bed.call(Trigger, '/cvf_policy/reload')
    assert not answer.success and 'not signed' in answer.message, answer.message
    assert follows(command_at(bed, commands, pose_pub, POSE, time.time()), field_b, POSE)

    # A newer signed model is taken (the counter check is no blanket refusal).
    publish_model(model_pub, sign_model(field_a.to_bytes(), key, 3))
    bed.wait_for(lambda: 'model from the model topic (' in policy.output(), 20.0,
                 'the newer signed model')
    assert follows(command_at(bed, commands, pose_pub, POSE, time.time()), field_a, POSE)
    assert policy.alive()


def test_trainer_signs_with_a_counter_that_survives_its_restart(bed, tmp_path):
    private, public = make_key(tmp_path, 'trainer')
    loose, _ = make_key(tmp_path, 'loose', mode=0o644)
    bad_policy = bed.start('policy_node', model_key_file=loose)
    bad_trainer = bed.start('trainer_node', model_key_file=public)
    assert bad_policy.proc.wait(30) == 2 and bad_trainer.proc.wait(30) == 2
    assert 'accessible by group or others (mode 0644)' in bad_policy.output()
    assert 'chmod 600 ' + loose in bad_policy.output()
    assert 'is a public key' in bad_trainer.output()
    bed.processes.clear()

    model_path = str(tmp_path / 'trained.npz')
    trainer_params = dict(dims=['x', 'y'], model_path=model_path, model_key_file=private,
                          max_demonstration_poses=250, **QUICK)
    trainer = bed.start('trainer_node', **trainer_params)
    policy = bed.start('policy_node', model_key_file=public, dims=['x', 'y'], rate_hz=100.0)
    path_pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(path_pub)
    demos = synthetic_demonstrations()
    for demo in demos:
        path_pub.publish(demonstration_to_path(demo.positions, demo.times, ['x', 'y'], 'world'))
    long_demo = synthetic_demonstrations(samples=300)[0]
    path_pub.publish(demonstration_to_path(long_demo.positions, long_demo.times, ['x', 'y'],
                                           'world'))
    bed.wait_for(lambda: trainer.output().count('kept demonstrations[') >= 3
                 and '300 poses, more than max_demonstration_poses 250' in trainer.output(),
                 20.0, 'three demonstrations kept and the long one rejected')
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success and 'signed (model counter' in answer.message, answer.message
    assert 'rejected 1: demonstrations[3]: 300 poses' in answer.message
    bed.wait_for(lambda: 'model from the model topic (' in policy.output(), 20.0,
                 'the policy to take the signed model')
    with open(model_path, 'rb') as handle:
        first = verify_model(handle.read(), ModelKey(public)).counter

    trainer.stop()
    trainer = bed.start('trainer_node', **trainer_params)
    bed.wait_for(lambda: 'published the existing model' in trainer.output(), 30.0,
                 'the restarted trainer to re-publish its model')
    bed.wait_for(lambda: 'is the one in use' in policy.output(), 20.0,
                 'the policy to recognise the model it runs')
    # Resent until heard: the publisher may still be matched to the stopped trainer only.
    deadline = time.monotonic() + 30.0
    while trainer.output().count('kept demonstrations[') < 3:
        assert time.monotonic() < deadline, 'the restarted trainer never got demonstrations'
        if trainer.output().count('kept demonstrations[') == 0:
            for demo in demos:
                path_pub.publish(demonstration_to_path(demo.positions, demo.times, ['x', 'y'],
                                                       'world'))
        time.sleep(1.0)
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success, answer.message
    bed.wait_for(lambda: policy.output().count('model from the model topic (') >= 2, 20.0,
                 'the policy to take the model of the restarted trainer')
    with open(model_path, 'rb') as handle:
        assert verify_model(handle.read(), ModelKey(public)).counter > first
    assert 'refused untrusted' not in policy.output()
