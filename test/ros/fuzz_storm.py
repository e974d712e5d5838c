"""
A DDS fuzz storm: random and malformed poses, goals, paths and model blobs, from its own process.

Run by test_ros_fuzz_storm.py as a separate process (so the test's cmd_vel reader is not slowed
by it): ``python fuzz_storm.py SEED N_POSES N_GOALS N_PATHS N_MODELS N_CALLS MODEL_FILE
[OLD_MODEL_FILE STRANGER_KEY OVERSIZE_BYTES]``. It waits until the nodes have subscribed,
publishes everything in bursts, interleaved with calls of the trainer's demonstration services
(list, drop the last, drop by a random ``drop_name``) that it does not wait for, then collects
their answers and prints one JSON line with the counts sent and answered.

With the last three arguments, half the model messages are forgeries of a signed MODEL_FILE:
valid model files without a signature, signed with STRANGER_KEY, with a member changed after
signing, replays of OLD_MODEL_FILE (validly signed, older, another goal), and messages of
OVERSIZE_BYTES and more.
"""

import array
import json
import sys
import time

from builtin_interfaces.msg import Time
from cvf_ros.learning import model_file
from cvf_ros.learning.signing import ModelKey, sign_model
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.qos import (DurabilityPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

FRAMES = ['', 'world', 'world', 'map', 'wörld', 'a' * 1000, 'base link', '\t']
SPECIAL = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e300, -1e300, 5e-324, 1e15, 2.0 ** 31]
BURST = 200
MAX_CALLS_IN_FLIGHT = 4


class Fuzzer:
    """Makes malformed messages from one seeded generator."""

    def __init__(self, seed: int, model: bytes, old_model: bytes = b'', stranger=None,
                 oversize: int = 0):
        self.rng = np.random.default_rng(seed)
        self.model = model
        self.old_model = old_model
        self.stranger = stranger
        self.oversize = oversize
        self.forged = {'unsigned': 0, 'stranger': 0, 'tampered': 0, 'replayed': 0,
                       'oversize': 0}

    def value(self) -> float:
        r = self.rng.random()
        if r < 0.6:
            return float(self.rng.normal(0.0, 0.1))
        if r < 0.8:
            return float(self.rng.choice(SPECIAL))
        return float(self.rng.normal(0.0, 1.0) * 10.0 ** self.rng.integers(-300, 300))

    def stamp(self) -> Time:
        return Time(sec=int(self.rng.integers(-2 ** 31, 2 ** 31)),
                    nanosec=int(self.rng.integers(0, 2 ** 32)))

    def pose(self, valid_fraction: float = 0.3) -> PoseStamped:
        msg = PoseStamped()
        msg.header.frame_id = str(self.rng.choice(FRAMES))
        msg.header.stamp = self.stamp()
        p, q = msg.pose.position, msg.pose.orientation
        if self.rng.random() < valid_fraction:
            p.x, p.y, p.z = (float(v) for v in self.rng.normal(0.0, 0.2, 3))
            q.w = 1.0
            return msg
        p.x, p.y, p.z = self.value(), self.value(), self.value()
        if self.rng.random() < 0.3:
            q.x = q.y = q.z = q.w = 0.0
        else:
            q.x, q.y, q.z, q.w = self.value(), self.value(), self.value(), self.value()
        return msg

    def path(self) -> Path:
        msg = Path()
        msg.header.frame_id = str(self.rng.choice(FRAMES))
        n = int(self.rng.choice([0, 1, 2, 3, 5, 20, 60]))
        timing = self.rng.choice(['increasing', 'random', 'equal', 'backward'])
        for i in range(n):
            pose = self.pose(valid_fraction=0.9)
            pose.header.frame_id = '' if self.rng.random() < 0.8 else pose.header.frame_id
            if timing == 'increasing':
                pose.header.stamp = Time(sec=1000 + i // 10, nanosec=(i % 10) * 100_000_000)
            elif timing == 'equal':
                pose.header.stamp = Time(sec=7, nanosec=0)
            elif timing == 'backward':
                pose.header.stamp = Time(sec=5000 - i, nanosec=0)
            msg.poses.append(pose)
        return msg

    def forgery(self) -> bytes:
        """Return a well-formed model file that a keyed policy must refuse, or an oversize blob."""
        kind = list(self.forged)[int(self.rng.integers(0, len(self.forged)))]
        self.forged[kind] += 1
        members = model_file.read_members(self.model)
        if kind == 'unsigned':
            members.pop(model_file.SIGNATURE_MEMBER)
            members.pop(model_file.COUNTER_MEMBER)
            return model_file.with_members(members, {})
        if kind == 'stranger':
            counter = int(self.rng.integers(0, 2 ** 62))
            return sign_model(self.old_model if self.rng.random() < 0.5 else self.model,
                              self.stranger, counter)
        if kind == 'tampered':
            name = str(self.rng.choice(['goal.npy', 'theta.npy', model_file.COUNTER_MEMBER]))
            value = model_file.read_npy(members[name])
            if name == model_file.COUNTER_MEMBER:
                value = np.int64(int(value) + int(self.rng.integers(1, 2 ** 40)))
            else:
                value = value + self.rng.normal(0.0, 0.05, value.shape)
            members[name] = model_file.npy_bytes(value)
            return model_file.with_members(members, {})
        if kind == 'replayed':
            return self.old_model
        return self.model + self.rng.bytes(self.oversize + int(self.rng.integers(0, 10000)))

    def model_blob(self) -> bytes:
        if self.stranger is not None and self.rng.random() < 0.5:
            return self.forgery()
        blob = bytearray(self.model)
        kind = self.rng.integers(0, 6)
        if kind == 0:
            return bytes(blob[:int(self.rng.integers(0, len(blob)))])
        if kind == 1:
            for _ in range(int(self.rng.integers(1, 20))):
                blob[int(self.rng.integers(0, len(blob)))] ^= 1 << int(self.rng.integers(0, 8))
            return bytes(blob)
        if kind == 2:
            return self.rng.bytes(int(self.rng.integers(0, 20000)))
        if kind == 3:
            i = int(self.rng.integers(0, len(blob)))
            return bytes(blob[:i] + self.rng.bytes(int(self.rng.integers(1, 500))) + blob[i:])
        if kind == 4:
            return b''
        return bytes(b'PK\x03\x04' + self.rng.bytes(int(self.rng.integers(0, 2000))))


def wait_for_subscribers(publishers, deadline: float) -> None:
    while any(pub.get_subscription_count() < count for pub, count in publishers):
        if time.monotonic() > deadline:
            raise SystemExit('the nodes did not subscribe in time')
        time.sleep(0.05)


def main(argv) -> int:
    seed, n_poses, n_goals, n_paths, n_models, n_calls = (int(v) for v in argv[1:7])
    with open(argv[7], 'rb') as handle:
        model = handle.read()
    if len(argv) > 8:
        with open(argv[8], 'rb') as handle:
            old_model = handle.read()
        fuzzer = Fuzzer(seed, model, old_model, ModelKey(argv[9]), int(argv[10]))
    else:
        fuzzer = Fuzzer(seed, model)
    rclpy.init()
    node = rclpy.create_node('cvf_fuzzer')
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pose_pub = node.create_publisher(PoseStamped, 'pose', qos_profile_sensor_data)
    goal_pub = node.create_publisher(PoseStamped, 'goal', 100)
    path_pub = node.create_publisher(Path, 'demonstrations', 100)
    model_pub = node.create_publisher(UInt8MultiArray, 'model', latched)
    # pose: the policy and the trainer; goal and model: the policy; demonstrations: the trainer.
    clients = {name: node.create_client(Trigger, f'/cvf_trainer/{name}') for name in
               ('list_demonstrations', 'drop_last_demonstration', 'drop_demonstration')}
    set_parameters = node.create_client(SetParameters, '/cvf_trainer/set_parameters')
    deadline = time.monotonic() + 30.0
    wait_for_subscribers([(pose_pub, 2), (goal_pub, 1), (path_pub, 1), (model_pub, 1)],
                         deadline)
    while not all(c.service_is_ready() for c in [set_parameters, *clients.values()]):
        if time.monotonic() > deadline:
            raise SystemExit('the trainer services did not appear in time')
        time.sleep(0.05)
    time.sleep(0.5)   # let the matched readers be matched both ways
    plan = (['pose'] * n_poses + ['goal'] * n_goals + ['path'] * n_paths + ['model'] * n_models
            + ['call'] * n_calls)
    order = fuzzer.rng.permutation(len(plan))
    sent = {'pose': 0, 'goal': 0, 'path': 0, 'model': 0, 'call': 0}
    futures, deferred = [], []

    def call(name: str, drop_name: str) -> None:
        if name == 'drop_demonstration':
            value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=drop_name)
            futures.append(set_parameters.call_async(SetParameters.Request(
                parameters=[Parameter(name='drop_name', value=value)])))
        futures.append(clients[name].call_async(Trigger.Request()))

    def issue_deferred() -> None:
        # A service's request and response queues hold 10 (the ROS default): a client keeps
        # fewer in flight, as one that waits for its answers does.
        rclpy.spin_once(node, timeout_sec=0.0)
        while deferred and sum(not f.done() for f in futures) < MAX_CALLS_IN_FLIGHT:
            call(*deferred.pop(0))

    started = time.monotonic()
    for k, index in enumerate(order):
        kind = plan[index]
        if kind == 'pose':
            pose_pub.publish(fuzzer.pose())
        elif kind == 'goal':
            goal_pub.publish(fuzzer.pose())
        elif kind == 'path':
            path_pub.publish(fuzzer.path())
        elif kind == 'call':
            deferred.append((str(fuzzer.rng.choice(list(clients))), str(
                fuzzer.rng.choice(FRAMES + ['demonstrations[3]', 'demo_000000']))))
            issue_deferred()
        else:
            model_pub.publish(UInt8MultiArray(data=array.array('B', fuzzer.model_blob())))
        sent[kind] += 1
        if k % BURST == BURST - 1:
            time.sleep(0.01)   # bursts: give the readers time, as a real flood would not
            issue_deferred()
    elapsed = time.monotonic() - started
    time.sleep(1.0)   # reliable samples still in flight
    deadline = time.monotonic() + 120.0
    while (deferred or not all(f.done() for f in futures)) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        issue_deferred()
    answers = [f.result() for f in futures if f.done()]
    sent.update(total=sum(sent.values()), seconds=round(elapsed, 2), seed=seed,
                requests=len(futures), answered=len(answers),
                silent=sum(1 for a in answers if hasattr(a, 'message') and not a.message),
                forged=fuzzer.forged)
    print(json.dumps(sent), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main(sys.argv))
