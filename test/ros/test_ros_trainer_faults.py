"""
cvf_trainer under bad input and faults, over DDS, with real bag files and kill -9.

Each bad demonstration and bag kind is rejected one by one with its reason, in the log and in
the ~/retrain answer, while the good ones are kept; an infeasible solve keeps the previous model
saved and published; demonstrations persist in data_dir; kill -9 during a fit and during the
model write leaves the previous model intact, and a restart has everything back.
"""

import os
import time

from cvf_ros.data.bags import write_path_bag
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.nodes.conversions import demonstration_to_path
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_harness import recorded_poses, synthetic_demonstrations
from rosbags.rosbag2 import Writer
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

QUICK = {'kernel': 'curl_free', 'n_features': 100, 'bandwidth': 0.5, 'regularization': 1e-3,
         'n_contraction_points': 100, 'seed': 0}
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIMS = ['x', 'y']


def path_of(demo, frame='world', t0=100.0, z=None):
    msg = demonstration_to_path(demo.positions, demo.times + t0, DIMS, frame)
    if z is not None:
        for pose, value in zip(msg.poses, z):
            pose.pose.position.z = float(value)
    return msg


def string_bag(path, topic):
    """Write a bag whose topic carries std_msgs/String, a type the trainer does not read."""
    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9) as writer:
        connection = writer.add_connection(topic, 'std_msgs/msg/String', typestore=store)
        message = store.types['std_msgs/msg/String'](data='not a demonstration')
        writer.write(connection, 1, bytes(store.serialize_cdr(message, 'std_msgs/msg/String')))
    return path


def set_parameters(bed, **values):
    parameters = []
    for name, value in values.items():
        if isinstance(value, float):
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        parameters.append(Parameter(name=name, value=pv))
    results = bed.call(SetParameters, '/cvf_trainer/set_parameters',
                       SetParameters.Request(parameters=parameters)).results
    assert all(r.successful for r in results), results


def test_each_bad_demonstration_is_rejected_with_its_reason(bed, tmp_path):
    demos = synthetic_demonstrations(n_demos=4)
    good_bag = write_path_bag(tmp_path / 'good', '/demonstrations', demos[:1], dims=DIMS)
    corrupt_dir = tmp_path / 'corrupt'
    corrupt_dir.mkdir()
    (corrupt_dir / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n')
    corrupt_file = tmp_path / 'garbage.mcap'
    corrupt_file.write_bytes(os.urandom(4096))
    wrong_type = string_bag(tmp_path / 'strings', '/demonstrations')
    trainer = bed.start('trainer_node', dims=DIMS, model_path=str(tmp_path / 'model.npz'),
                        bag_paths=[str(good_bag), str(tmp_path / 'missing'), str(corrupt_dir),
                                   str(corrupt_file), str(wrong_type)],
                        **QUICK)
    pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(pub)

    base = demos[1]
    nan = path_of(base)
    nan.poses[5].pose.position.x = float('nan')
    inf = path_of(base)
    inf.poses[9].pose.position.y = float('inf')
    duplicate = path_of(base)
    duplicate.poses[4].header.stamp = duplicate.poses[3].header.stamp
    backward = path_of(base)
    backward.poses[6].header.stamp, backward.poses[7].header.stamp = (
        backward.poses[7].header.stamp, backward.poses[6].header.stamp)
    zero_duration = path_of(base)
    for pose in zero_duration.poses:
        pose.header.stamp = zero_duration.poses[0].header.stamp
    two = path_of(base)
    del two.poses[2:]
    empty = Path()
    empty.header.frame_id = 'world'
    no_orientation = path_of(base)
    no_orientation.poses[3].pose.orientation.w = 0.0
    three_d = path_of(base, z=np.linspace(0.0, 0.08, base.n_samples))   # moves along z
    small_z_noise = path_of(demos[2], z=1e-4 * np.sin(np.arange(demos[2].n_samples)))
    cases = [  # (message, the reason expected in the log and the answer); None = kept
        (path_of(base), None),
        (nan, 'pose 5 has a non-finite position'),
        (inf, 'pose 9 has a non-finite position'),
        (two, 'has 2 samples, at least 3 are needed'),
        (empty, 'path has no poses'),
        (duplicate, 'sample 4: timestamps must be strictly increasing'),
        (backward, 'sample 7: timestamps must be strictly increasing'),
        (zero_duration, 'all carry the same timestamp'),
        (no_orientation, 'pose 3 has a zero-norm orientation'),
        (three_d, "moves 0.08 along z, which is not in dims ['x', 'y']"),
        (path_of(base, frame='map'), "path is in frame 'map', expected 'world'"),
        (small_z_noise, None),
    ]
    for k, (msg, _) in enumerate(cases):
        pub.publish(msg)
        bed.wait_for(lambda: f'demonstrations[{k}]' in trainer.output(), 10.0,
                     f'the trainer to see path {k}')

    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    print('retrain answer:', answer.message)
    assert answer.success, answer.message
    log = trainer.output()
    bag_reasons = [f'bag {tmp_path / "missing"}: bag not found',
                   f'bag {corrupt_dir}: cannot read bag',
                   f'bag {corrupt_file}: cannot read bag',
                   'has type std_msgs/msg/String; expected nav_msgs/msg/Path or '
                   'geometry_msgs/msg/PoseStamped']
    for reason in bag_reasons:
        assert reason in log and reason in answer.message, reason
    for k, (_, reason) in enumerate(cases):
        name = f'demonstrations[{k}]'
        if reason is None:
            assert f'kept {name}' in log
            assert f'{name}:' not in answer.message
        else:
            assert f'rejected {name}: ' in log and reason in log, (name, reason)
            assert f'{name}: ' in answer.message and reason in answer.message, (name, reason)
    # 1 from the good bag and the 2 good paths; 4 bags and 10 paths rejected.
    assert answer.message.startswith('3 demos'), answer.message
    assert 'rejected 14:' in answer.message
    assert trainer.alive()


def test_infeasible_solve_keeps_the_previous_model_saved_and_published(bed, tmp_path):
    model_path = str(tmp_path / 'model.npz')
    bag = write_path_bag(tmp_path / 'demos', '/demonstrations', synthetic_demonstrations(),
                         dims=DIMS)
    bed.start('trainer_node', dims=DIMS, model_path=model_path, bag_paths=[str(bag)], **QUICK)
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success, answer.message
    before = open(model_path, 'rb').read()

    # Hard contraction constraints on 4 features, at a rate above the goal pull's (which alone
    # contracts at 2 per mean duration): no field of that span satisfies them.
    set_parameters(bed, slack_penalty=0.0, n_features=4, tau=10.0)
    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    print('infeasible retrain:', answer.message)
    assert not answer.success
    assert 'fit failed' in answer.message and 'status infeasible' in answer.message
    assert 'previous model kept' in answer.message
    assert open(model_path, 'rb').read() == before
    ContractingVectorField.load(model_path)
    # A policy joining now still gets the previous model (transient local).
    late = bed.collect(UInt8MultiArray, 'model', LATCHED)
    bed.wait_for(lambda: late, 10.0, 'the model for a late subscriber')
    assert bytes(late[-1][1].data) == before


def test_persisted_demonstrations_and_kill_9_during_fit_and_write(bed, tmp_path):
    model_path = str(tmp_path / 'models' / 'model.npz')
    data_dir = str(tmp_path / 'data')
    params = dict(dims=DIMS, model_path=model_path, data_dir=data_dir, **QUICK)
    diagnostics = bed.collect(DiagnosticArray, '/diagnostics')
    trainer = bed.start('trainer_node', **params)
    pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(pub)
    demos = synthetic_demonstrations(n_demos=3)
    for k, demo in enumerate(demos):
        pub.publish(path_of(demo))
        bed.wait_for(lambda: f'kept demonstrations[{k}]' in trainer.output(), 10.0,
                     f'path {k} kept')
    bad = path_of(demos[0])
    bad.poses[1].pose.position.x = float('nan')
    pub.publish(bad)
    bed.wait_for(lambda: 'rejected demonstrations[3]' in trainer.output(), 10.0, 'rejection')

    # One recorded demonstration too.
    pose_pub = bed.publisher(PoseStamped, 'pose')
    bed.wait_for_subscribers(pose_pub)
    assert bed.call(Trigger, '/cvf_trainer/start_recording').success
    recorded = synthetic_demonstrations(scale=0.12, n_demos=1, samples=40)[0]
    for point in recorded.positions:
        msg = PoseStamped()
        msg.header.stamp = bed.node.get_clock().now().to_msg()
        msg.header.frame_id = 'world'
        msg.pose.position.x, msg.pose.position.y = float(point[0]), float(point[1])
        msg.pose.orientation.w = 1.0
        pose_pub.publish(msg)
        time.sleep(0.01)
    # The niced trainer's pose thread can lag the poses on a loaded machine: stop once its
    # status says it holds them (a few may be lost in DDS), not a fixed time after them.
    sent = time.time()
    bed.wait_for(lambda: recorded_poses(diagnostics, sent) >= len(recorded.positions) - 3, 30.0,
                 'the trainer to hold the recorded poses')
    answer = bed.call(Trigger, '/cvf_trainer/stop_recording')
    assert answer.success and '4 demonstrations held' in answer.message, answer.message
    stored = sorted(os.listdir(data_dir))
    assert stored == [f'demo_{k:06d}' for k in range(4)], stored

    answer = bed.call(Trigger, '/cvf_trainer/retrain')
    assert answer.success and answer.message.startswith('4 demos'), answer.message
    first_model = open(model_path, 'rb').read()

    # kill -9 while a slow fit runs: the model file is the previous one.
    set_parameters(bed, n_features=1000, n_contraction_points=3000)
    pending = bed.call_async(Trigger, '/cvf_trainer/retrain')
    bed.wait_for(lambda: 'D=1000' in trainer.output(), 10.0, 'the slow fit to start')
    time.sleep(0.3)
    assert not pending.done(), 'the fit ended before the kill'
    trainer.kill9()
    assert open(model_path, 'rb').read() == first_model
    ContractingVectorField.load(model_path)

    # Restart: the demonstrations and the model are back; then kill -9 inside the model write
    # (the test hook sleeps after the new bytes are in the temporary file, before the rename).
    models = bed.collect(UInt8MultiArray, 'model', LATCHED)
    trainer = bed.start('trainer_node', env={'CVF_TRAINER_TEST_WRITE_DELAY_S': '30'}, **params)
    bed.wait_for(lambda: 'reloaded 4 demonstrations' in trainer.output(), 20.0, 'the reload')
    bed.wait_for(lambda: models, 10.0, 'the saved model on the model topic after the restart')
    assert bytes(models[-1][1].data) == first_model
    directory = os.path.dirname(model_path)

    def temporary():
        return [n for n in os.listdir(directory) if n.startswith('.model.npz.')]

    # The killed trainer stays in discovery for a while: resend until the new one fits.
    for _ in range(10):
        bed.call_async(Trigger, '/cvf_trainer/retrain')
        try:
            bed.wait_for(temporary, 6.0, 'the model write to begin')
            break
        except AssertionError:
            continue
    trainer.kill9()
    assert temporary(), 'the kill did not land during the write'
    assert open(model_path, 'rb').read() == first_model
    ContractingVectorField.load(model_path)

    # Restart once more: the leftover is removed, everything is there, retraining works.
    trainer = bed.start('trainer_node', **params)
    bed.wait_for(lambda: 'reloaded 4 demonstrations' in trainer.output(), 20.0, 'the reload')
    assert not temporary() and 'left by an interrupted model write' in trainer.output()
    answer = bed.call_restarted(Trigger, '/cvf_trainer/retrain',
                                accept=lambda answer: 'busy' not in answer.message)
    assert answer.success and answer.message.startswith('4 demos'), answer.message
    assert 'rejected' not in answer.message   # the NaN path was never persisted
    ContractingVectorField.load(model_path)

    # clear_demonstrations forgets them on disk too.
    answer = bed.call(Trigger, '/cvf_trainer/clear_demonstrations')
    assert answer.success and 'deleted 4 from data_dir' in answer.message, answer.message
    assert os.listdir(data_dir) == []
