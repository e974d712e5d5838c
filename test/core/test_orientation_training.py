"""
The trainer learns orientation: bags, the store, the buffer, the retrain and ``cvf train``.

The motion is generated: a straight 0.3 m move along x with a 60 degree turn about z, both on
one minimum-jerk profile, ending at the identity orientation.
"""

import math

from cvf_ros.cli import main as cvf_main
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer
from cvf_ros.control.gate import judge
from cvf_ros.control.speed_limits import demonstrated_peaks
from cvf_ros.control.training import ModelTrainer
from cvf_ros.data.bags import (DemonstrationStore, read_bag_demonstrations,
                               write_demonstrations_bag, write_path_bag, write_pose_bag)
from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import fit_pose_field, PoseSpace
from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

POSE = ('x', 'y', 'z', 'rx', 'ry', 'rz')
TURN = math.radians(60.0)
QUICK = {'kernel': 'curl_free', 'bandwidth': 1.0, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 80}
QUICK_ARGS = ['--kernel', 'curl_free', '--n-features', '60', '--bandwidth', '1',
              '--regularization', '1e-4', '--n-contraction-points', '80']
FUZZ = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])


def turning_demos(n_demos=3, n_samples=50, duration=2.0, seed=0):
    """Return demonstrations (positions (T, 3) m, times s, orientations (T, 4)) of the turn."""
    rng = np.random.default_rng(seed)
    goal = np.array([0.4, 0.0, 0.2])
    demos = []
    for k in range(n_demos):
        t = np.linspace(0.0, duration, n_samples)
        tau = t / duration
        s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
        start = goal + np.array([-0.3, 0.0, 0.0]) + rng.normal(0.0, 0.01, 3)
        r = np.zeros((n_samples, 3))
        r[:, 2] = (1.0 - s) * (TURN + rng.normal(0.0, 0.02))
        demos.append(Demonstration(start + s[:, None] * (goal - start), t, name=f'turn[{k}]',
                                   orientations=rotations.exp(r)))
    return demos


def same_rotation(a, b):
    return np.allclose(np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1)), 1.0, atol=1e-9)


# -- bags -----------------------------------------------------------------------------------------

@pytest.mark.parametrize('writer', [write_path_bag, write_pose_bag])
def test_orientations_round_trip_through_an_mcap_bag(tmp_path, writer):
    demos = turning_demos()
    bag = writer(tmp_path / 'bag', '/demos', demos, dims=POSE, storage='mcap')
    assert (bag / 'metadata.yaml').exists() and list(bag.glob('*.mcap'))
    got, rejected = read_bag_demonstrations(bag, '/demos', dims=POSE)
    assert rejected == [] and len(got) == len(demos)
    for back, demo in zip(got, demos):
        np.testing.assert_allclose(back.positions, demo.positions, atol=1e-12)
        np.testing.assert_allclose(back.orientations, demo.orientations, atol=1e-12)
    # Position-only dims read the same orientations along, on the named axes only.
    planar, _ = read_bag_demonstrations(bag, '/demos', dims='x,z')
    assert planar[0].positions.shape == (50, 2)
    np.testing.assert_allclose(planar[0].orientations, demos[0].orientations, atol=1e-12)


def test_written_without_orientations_is_identity_and_orientation_dims_need_them(tmp_path):
    plain = [Demonstration(d.positions, d.times) for d in turning_demos(n_demos=1)]
    bag = write_demonstrations_bag(tmp_path / 'plain', plain)
    got, _ = read_bag_demonstrations(bag, '/demonstrations', dims=POSE)
    assert np.allclose(got[0].orientations, [0.0, 0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match='carries no orientations'):
        write_path_bag(tmp_path / 'other', '/d', plain, dims=POSE)


@pytest.mark.parametrize('quaternion, reason', [
    ((0.0, 0.0, 0.0, 0.0), 'zero norm'), ((0.0, 0.0, 0.0, 1.2), 'norm 1.2'),
    ((math.nan, 0.0, 0.0, 1.0), 'not finite'), ((0.0, 0.0, math.inf, 1.0), 'not finite')])
def test_a_bag_pose_with_a_bad_quaternion_is_rejected_with_the_reason(tmp_path, quaternion,
                                                                      reason):
    demos = turning_demos(n_demos=2)
    bag = write_pose_bag(tmp_path / 'bag', '/pose', demos, dims=POSE)
    # Corrupt one pose of the second demonstration, straight in the bag's messages.
    from rosbags.rosbag2 import Reader, Writer
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        items = [(t, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    q = items[70][1].pose.orientation
    q.x, q.y, q.z, q.w = quaternion
    with Writer(tmp_path / 'bad', version=9) as writer:
        connection = writer.add_connection('/pose', 'geometry_msgs/msg/PoseStamped',
                                           typestore=store)
        for stamp, message in items:
            writer.write(connection, stamp, bytes(store.serialize_cdr(
                message, 'geometry_msgs/msg/PoseStamped')))
    got, rejected = read_bag_demonstrations(tmp_path / 'bad', '/pose', dims=POSE)
    assert [d.name for d in got] == ['/pose[0]'] and len(rejected) == 1
    assert rejected[0].startswith('/pose[1], pose 20: ') and reason in rejected[0]
    # Position-only dims keep it, without orientations: they never read the quaternion.
    got, rejected = read_bag_demonstrations(tmp_path / 'bad', '/pose', dims='x,y,z')
    assert rejected == [] and got[0].orientations is not None and got[1].orientations is None


# -- the buffer and the store ----------------------------------------------------------------

def test_the_store_keeps_orientations_across_a_restart(tmp_path):
    demos = turning_demos(n_demos=2)
    buffer = DemonstrationBuffer(list(POSE), store=DemonstrationStore(tmp_path / 'data'))
    for k, demo in enumerate(demos):
        assert buffer.accept(demo.positions, demo.times, 'world', f'demo[{k}]',
                             orientations=demo.orientations)[0] == k + 1
    restarted = DemonstrationBuffer(list(POSE), store=DemonstrationStore(tmp_path / 'data'))
    assert restarted.load_store() == f'reloaded 2 demonstrations from {tmp_path / "data"}'
    for got, demo in zip(restarted.snapshot().demos, demos):
        np.testing.assert_allclose(got.positions, demo.positions, atol=1e-12)
        np.testing.assert_allclose(got.orientations, demo.orientations, atol=1e-12)
    # A position-only trainer on the same data_dir reads the positions as before.
    planar = DemonstrationBuffer(['x', 'y', 'z'], store=DemonstrationStore(tmp_path / 'data'))
    planar.load_store()
    assert [d.orientations for d in planar.snapshot().demos] == [None, None]


def test_the_buffer_loads_bags_and_refuses_demonstrations_without_orientations(tmp_path):
    demos = turning_demos()
    bag = write_path_bag(tmp_path / 'bag', '/demos', demos, dims=POSE)
    buffer = DemonstrationBuffer(list(POSE))
    assert buffer.load_bag(str(bag), '/demos').startswith('loaded 3 demonstrations')
    assert all(d.orientations.shape == (50, 4) for d in buffer.snapshot().demos)
    count, reason = buffer.accept(demos[0].positions, demos[0].times, '', 'bare')
    assert count is None and 'carries no orientations' in reason


def test_a_recording_keeps_the_orientation_of_every_pose():
    demo = turning_demos(n_demos=1)[0]
    buffer = DemonstrationBuffer(list(POSE))
    buffer.start_recording()
    for t, p, q in zip(demo.times, demo.positions, demo.orientations):
        assert buffer.recording.add(100.0 + t, p, 'world', q) is None
    ok, message = buffer.stop_recording()
    assert ok, message
    np.testing.assert_allclose(buffer.snapshot().demos[0].orientations, demo.orientations)


quaternion_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                              st.floats(min_value=-2.0, max_value=2.0))


@FUZZ
@given(q=st.tuples(*[quaternion_values] * 4), sample=st.integers(0, 49),
       flip=st.booleans())
def test_fuzzed_quaternions_are_kept_as_rotations_or_refused_with_the_reason(q, sample, flip):
    """A demonstration keeps a quaternion iff it is a rotation; sign flips are kept as given."""
    demo = turning_demos(n_demos=1)[0]
    orientations = demo.orientations.copy()
    if flip:
        orientations[sample:] *= -1.0    # the same rotations, the other hemisphere
    with np.errstate(all='ignore'):
        orientations[sample] = q
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else math.nan
    good = math.isfinite(norm) and abs(norm - 1.0) <= rotations.UNIT_TOLERANCE
    buffer = DemonstrationBuffer(list(POSE))
    count, reason = buffer.accept(demo.positions, demo.times, '', 'fuzz',
                                  orientations=orientations)
    if good:
        assert count == 1, reason
        kept = buffer.snapshot().demos[0].orientations
        assert np.allclose(np.linalg.norm(kept, axis=1), 1.0)
        np.testing.assert_allclose(kept[sample], np.asarray(q) / norm)
    else:
        assert count is None and f'orientation of sample {sample}: ' in reason
        assert any(word in reason for word in ('not finite', 'zero norm', 'not 1'))
    # Position-only dims never look at the orientation.
    planar = DemonstrationBuffer(['x', 'y', 'z'])
    assert planar.accept(demo.positions, demo.times, '', 'fuzz',
                         orientations=orientations)[0] == 1


# -- the fit ----------------------------------------------------------------------------------

def test_peaks_split_position_and_orientation():
    demos = turning_demos()
    field, space, states = fit_pose_field(ContractingVectorField(**QUICK), demos, POSE)
    peaks = demonstrated_peaks(states, space)
    assert set(peaks) == {'peak_speed', 'peak_accel', 'peak_angular_speed',
                          'peak_angular_accel'}
    # Minimum jerk peaks at 1.875 x the mean rate: 0.3 m and 60 deg over 2 s.
    assert peaks['peak_speed'] == pytest.approx(1.875 * 0.3 / 2.0, rel=0.05)
    assert peaks['peak_angular_speed'] == pytest.approx(1.875 * TURN / 2.0, rel=0.05)
    assert peaks['peak_angular_accel'] > 0.0
    assert demonstrated_peaks(demos) == demonstrated_peaks(
        [Demonstration(d.positions, d.times) for d in demos], PoseSpace(('x', 'y', 'z')))
    assert judge(field, None, states, 0.95, 1.5).accepted


def test_a_held_orientation_s_sensor_noise_does_not_read_as_a_fast_turn():
    # The tool held pointing down, 0.5 deg of noise per axis at 100 Hz: that is no turn the
    # robot must keep up with, and it must not slow the position's motion down to it.
    rng = np.random.default_rng(3)
    down = rotations.exp([math.pi, 0.0, 0.0])
    held = [Demonstration(d.positions, d.times, name=d.name, orientations=rotations.multiply(
        rotations.exp(rng.normal(0.0, math.radians(0.5), (d.n_samples, 3))), down))
            for d in turning_demos(n_samples=300, duration=3.0)]
    space = PoseSpace.from_demonstrations(POSE, held)
    peaks = demonstrated_peaks(space.encode(held), space)
    # Differentiated over a few samples, the noise read as more than 1 rad/s.
    assert peaks['peak_angular_speed'] < 0.5 and peaks['peak_angular_accel'] < 4.0
    # The turn's own peaks stay what they are, noise or none.
    turning = turning_demos(n_samples=300, duration=3.0)
    noisy = [Demonstration(d.positions, d.times, name=d.name, orientations=rotations.multiply(
        rotations.exp(rng.normal(0.0, math.radians(0.1), (d.n_samples, 3))), d.orientations))
             for d in turning]
    clean, peaks = (demonstrated_peaks(PoseSpace.from_demonstrations(POSE, demos).encode(demos),
                                       PoseSpace.from_demonstrations(POSE, demos))
                    for demos in (turning, noisy))
    assert clean['peak_angular_speed'] == pytest.approx(1.875 * TURN / 3.0, rel=0.05)
    assert peaks['peak_angular_speed'] == pytest.approx(clean['peak_angular_speed'], rel=0.05)
    assert peaks['peak_angular_accel'] == pytest.approx(clean['peak_angular_accel'], rel=0.2)


def test_a_retrain_on_poses_publishes_a_model_that_rebuilds_its_space(tmp_path):
    buffer = DemonstrationBuffer(list(POSE))
    trainer = ModelTrainer(buffer, str(tmp_path / 'model.npz'))
    for k, demo in enumerate(turning_demos()):
        buffer.accept(demo.positions, demo.times, 'world', f'demo[{k}]',
                      orientations=demo.orientations)
    answer = trainer.retrain(QUICK)
    assert answer.success, answer.message
    model = ContractingVectorField.load(str(tmp_path / 'model.npz'))
    notes = model.annotations
    assert model.n_dims_ == 6 and notes['dims'] == list(POSE) and notes['frame_id'] == 'world'
    assert same_rotation(notes['orientation_goal'], [0.0, 0.0, 0.0, 1.0])
    assert notes['peak_angular_speed'] > 0.0 and notes['peak_angular_accel'] > 0.0
    space = PoseSpace.from_annotations(notes, model.n_dims_)
    assert space.has_orientation and space.orientation_scale == notes['orientation_scale']
    # A second retrain is compared with the first on the poses in the first one's space.
    again = trainer.retrain(QUICK)
    assert again.success and 'the current model' in again.message, again.message


def test_a_position_only_retrain_annotates_as_before():
    buffer = DemonstrationBuffer(['x', 'y', 'z'])
    trainer = ModelTrainer(buffer)
    for k, demo in enumerate(turning_demos()):
        buffer.accept(demo.positions, demo.times, 'world', f'demo[{k}]',
                      orientations=demo.orientations)
    answer = trainer.retrain(QUICK)
    assert answer.success, answer.message
    assert list(trainer.field.annotations) == ['dims', 'frame_id', 'peak_speed', 'peak_accel']


def test_cvf_train_learns_the_pose_from_a_bag(tmp_path, capsys):
    bag = write_pose_bag(tmp_path / 'poses', '/ee_pose', turning_demos(), dims=POSE,
                         frame_id='base')
    out = str(tmp_path / 'model.npz')
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--dims',
                     ','.join(POSE), '--out', out] + QUICK_ARGS) == 0
    assert '6-D' in capsys.readouterr().err
    model = ContractingVectorField.load(out)
    notes = model.annotations
    assert model.n_dims_ == 6 and notes['dims'] == list(POSE) and notes['frame_id'] == 'base'
    assert same_rotation(notes['orientation_goal'], [0.0, 0.0, 0.0, 1.0])
    space = PoseSpace.from_annotations(notes, 6)
    # The field turns a pose 60 deg off the goal back towards it.
    state = space.states([0.1, 0.0, 0.2], rotations.exp([0.0, 0.0, TURN]))
    omega = space.command(state, model(state[None])[0])[3:]
    assert omega[2] < 0.0
    # Orientation axes not last are refused with the reason.
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--dims',
                     'rx,ry,rz,x,y,z', '--out', out]) == 2
    assert 'rx, ry, rz come after the position axes' in capsys.readouterr().err
