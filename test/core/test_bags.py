"""Reading and writing demonstrations in real rosbag2 bags (mcap and sqlite3), with rosbags."""

from cvf_ros.data.bags import (BagError, read_bag_demonstrations, write_demonstrations_bag,
                               write_path_bag, write_pose_bag)
from cvf_ros.data.lasa import load_lasa
from cvf_ros.learning.demonstrations import Demonstration
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

STORAGES = ['mcap', 'sqlite3']
TS = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000


@pytest.fixture(scope='module')
def angle():
    return load_lasa('Angle')


def _pose(x, y, z, sec, nanosec=0):
    t = TS.types
    return t['geometry_msgs/msg/PoseStamped'](
        header=t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id='map'),
        pose=t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=x, y=y, z=z),
            orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)))


def _path(poses):
    t = TS.types
    header = t['std_msgs/msg/Header'](
        stamp=t['builtin_interfaces/msg/Time'](sec=T0, nanosec=0), frame_id='map')
    return t['nav_msgs/msg/Path'](header=header, poses=poses)


def _raw_bag(path, topics, storage='mcap'):
    """Write a bag by hand: topics maps name -> (msgtype, [messages])."""
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        for topic, (msgtype, messages) in topics.items():
            connection = writer.add_connection(topic, msgtype, typestore=TS)
            for k, message in enumerate(messages):
                raw = bytes(TS.serialize_cdr(message, msgtype))
                writer.write(connection, T0 * 10**9 + k, raw)
    return path


def _line(n, sec0, step_ns=10_000_000, z=0.0, start=0.0):
    """Return n poses moving along x, step_ns apart, starting at second sec0."""
    poses = []
    for i in range(n):
        sec, nanosec = divmod(sec0 * 10**9 + i * step_ns, 10**9)
        poses.append(_pose(start + 0.01 * i, 0.5, z, sec, nanosec))
    return poses


@pytest.mark.parametrize('storage', STORAGES)
def test_path_round_trip(tmp_path, angle, storage):
    bag = write_path_bag(tmp_path / 'bag', '/demonstrations', angle, storage=storage)
    suffix = '.mcap' if storage == 'mcap' else '.db3'
    assert list(bag.glob('*' + suffix))
    demos, rejected = read_bag_demonstrations(bag, '/demonstrations', dims=('x', 'y'))
    assert rejected == []
    assert len(demos) == 7
    for i, (read, original) in enumerate(zip(demos, angle)):
        assert read.name == f'/demonstrations[{i}]'
        np.testing.assert_array_equal(read.positions, original.positions)
        # Stamps are integer nanoseconds: times come back to within 1 ns.
        np.testing.assert_allclose(read.times, original.times, atol=1e-9, rtol=0)
        assert read.velocities is None


@pytest.mark.parametrize('storage', STORAGES)
def test_pose_stream_round_trip_splits_at_the_gaps(tmp_path, angle, storage):
    bag = write_pose_bag(tmp_path / 'bag', '/pose', angle[:3], storage=storage, gap_s=2.0)
    demos, rejected = read_bag_demonstrations(bag, '/pose', dims=['x', 'y'])
    assert rejected == []
    assert len(demos) == 3
    for read, original in zip(demos, angle[:3]):
        np.testing.assert_array_equal(read.positions, original.positions)
        np.testing.assert_allclose(read.times, original.times, atol=1e-9, rtol=0)


def test_dims_select_axes_and_unwritten_axes_are_zero(tmp_path, angle):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:2], dims=('x', 'z'))
    demos, _ = read_bag_demonstrations(bag, '/d')          # default dims x, y, z
    assert demos[0].positions.shape == (1000, 3)
    np.testing.assert_array_equal(demos[0].positions[:, 0], angle[0].positions[:, 0])
    np.testing.assert_array_equal(demos[0].positions[:, 1], 0.0)
    np.testing.assert_array_equal(demos[0].positions[:, 2], angle[0].positions[:, 1])
    zx, _ = read_bag_demonstrations(bag, '/d', dims='z,x')
    np.testing.assert_array_equal(zx[1].positions, angle[1].positions[:, ::-1])


def test_three_dimensional_demo_round_trip(tmp_path):
    times = np.linspace(0.0, 2.0, 50)
    positions = np.stack([np.cos(times), np.sin(times), 0.1 * times], axis=1)
    bag = write_demonstrations_bag(tmp_path / 'bag', [(positions, times)])
    demos, rejected = read_bag_demonstrations(bag, '/demonstrations')
    assert rejected == [] and len(demos) == 1
    np.testing.assert_array_equal(demos[0].positions, positions)


def test_reads_a_bare_mcap_file(tmp_path, angle):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:1])
    (mcap,) = bag.glob('*.mcap')
    demos, _ = read_bag_demonstrations(mcap, '/d', dims='x,y')
    np.testing.assert_array_equal(demos[0].positions, angle[0].positions)


def test_gap_splitting_default_and_explicit(tmp_path):
    # 100 Hz stream: 30 poses from 100.00 s, a 0.3 s pause, 30 poses from 100.59 s, a 2.12 s
    # pause, 30 poses from 103.00 s.
    poses = _line(30, 100)
    poses += [_pose(1.0 + 0.01 * i, 0.5, 0.0,
                    *divmod(100_590_000_000 + i * 10_000_000, 10**9)) for i in range(30)]
    poses += _line(30, 103)
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    demos, rejected = read_bag_demonstrations(bag, '/pose')
    # Default gap: max(0.5 s, 20 x 10 ms) = 0.5 s: the 0.3 s pause is not a split, 2.12 s is.
    assert rejected == []
    assert [d.n_samples for d in demos] == [60, 30]
    assert demos[0].times[-1] == pytest.approx(0.88, abs=1e-9)
    demos, _ = read_bag_demonstrations(bag, '/pose', gap=0.2)
    assert [d.n_samples for d in demos] == [30, 30, 30]
    demos, _ = read_bag_demonstrations(bag, '/pose', gap=5.0)
    assert [d.n_samples for d in demos] == [90]


def test_a_clock_that_starts_again_splits_the_stream(tmp_path):
    # A second recording whose clock restarted (simulated time): its stamps jump 100 s back.
    poses = _line(30, 200) + _line(30, 100, start=0.5)
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    demos, rejected = read_bag_demonstrations(bag, '/pose')
    assert rejected == []
    assert [d.n_samples for d in demos] == [30, 30]
    assert demos[1].positions[0, 0] == pytest.approx(0.5)
    # A step back shorter than the gap is no new recording: the stray pose alone is ignored.
    poses = _line(30, 200)
    poses[20] = _pose(0.2, 0.5, 0.0, 200, 150_000_000)     # 40 ms before the pose ahead of it
    bag = _raw_bag(tmp_path / 'small', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    notes = []
    demos, rejected = read_bag_demonstrations(bag, '/pose', ignored=notes)
    assert rejected == [] and [d.n_samples for d in demos] == [29]
    assert notes == ['/pose[0]: ignored 1 of 30 poses whose stamps break the order of the '
                     'others (the first is pose 20)']


def test_poses_out_of_stamp_order_in_a_stream_cost_only_themselves(tmp_path):
    # Two messages delivered swapped, one stamped 0.4 s ahead (within the gap), one pose at a
    # stamp already taken: the most poses in stamp order are kept, in their order.
    poses = _line(100, 300)
    poses[10], poses[11] = poses[11], poses[10]
    poses[40] = _pose(9.0, 9.0, 9.0, 300, 800_000_000)
    poses[70] = _pose(9.0, 9.0, 9.0, 300, 690_000_000)
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    notes = []
    demos, rejected = read_bag_demonstrations(bag, '/pose', ignored=notes)
    assert rejected == [] and len(demos) == 1
    assert notes == ['/pose[0]: ignored 3 of 100 poses whose stamps break the order of the '
                     'others (the first is pose 10)']
    expected = np.delete(0.01 * np.arange(100), [11, 40, 70])     # 11 came first: pose 10
    np.testing.assert_allclose(demos[0].positions[:, 0], expected)
    np.testing.assert_allclose(demos[0].times, expected)
    # Without an ignored list the same demonstration is kept.
    assert read_bag_demonstrations(bag, '/pose')[0][0].n_samples == 97


def test_a_stream_mostly_out_of_stamp_order_is_refused(tmp_path):
    # Stamps that do not time the stream (here every other pose a step back) are no stray
    # poses: more than MAX_OUT_OF_ORDER_SHARE of them refuse the demonstration, as before.
    poses = _line(40, 400)
    for i in range(1, 40, 2):
        poses[i] = _pose(0.01 * i, 0.5, 0.0,
                         *divmod(400 * 10**9 + i * 10_000_000 - 15_000_000, 10**9))
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    notes = []
    demos, rejected = read_bag_demonstrations(bag, '/pose', ignored=notes)
    assert demos == [] and notes == []
    assert len(rejected) == 1 and 'strictly increasing' in rejected[0]


@pytest.mark.parametrize('storage', STORAGES)
def test_an_unstamped_stream_is_timed_by_when_the_bag_received_it(tmp_path, storage):
    # A publisher that never sets header.stamp: two demonstrations of 50 poses received about
    # 10 ms apart (jitter of the transport), 2 s between them.
    jitter = np.random.default_rng(0).integers(-2_000_000, 2_000_000, 100)
    received = np.concatenate([np.arange(50), 250 + np.arange(50)]) * 10_000_000 + jitter
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(tmp_path / 'bag', version=9, storage_plugin=plugin) as writer:
        connection = writer.add_connection('/pose', 'geometry_msgs/msg/PoseStamped',
                                           typestore=TS)
        for i, ns in enumerate(received):
            pose = _pose(0.01 * (i % 50), 0.5, 0.0, 0)
            writer.write(connection, T0 * 10**9 + int(ns), bytes(TS.serialize_cdr(
                pose, 'geometry_msgs/msg/PoseStamped')))
    notes = []
    demos, rejected = read_bag_demonstrations(tmp_path / 'bag', '/pose', ignored=notes)
    assert rejected == [] and len(demos) == 2
    assert notes == ['/pose: its 100 poses carry no header stamp (all zero): timed by when the '
                     'bag received them']
    for k, demo in enumerate(demos):
        arrival = received[50 * k:50 * (k + 1)]
        np.testing.assert_allclose(demo.times, (arrival - arrival[0]) * 1e-9, atol=1e-12)
        np.testing.assert_allclose(demo.positions[:, 0], 0.01 * np.arange(50))
    # A Path carries no receive time per pose: unstamped, it still times nothing.
    path = _path([_pose(0.01 * i, 0.5, 0.0, 0) for i in range(20)])
    bag = _raw_bag(tmp_path / 'paths', {'/path': ('nav_msgs/msg/Path', [path])})
    demos, rejected = read_bag_demonstrations(bag, '/path', ignored=notes)
    assert demos == [] and len(rejected) == 1 and 'same timestamp' in rejected[0]


def test_a_pose_recorded_twice_counts_once(tmp_path):
    stream = _line(20, 10)
    stream.insert(8, stream[7])        # the same message again, in a stream and in a path
    bag = _raw_bag(tmp_path / 'poses', {'/pose': ('geometry_msgs/msg/PoseStamped', stream)})
    demos, rejected = read_bag_demonstrations(bag, '/pose')
    assert rejected == [] and [d.n_samples for d in demos] == [20]
    np.testing.assert_array_equal(demos[0].positions[:, 0], 0.01 * np.arange(20))
    bag = _raw_bag(tmp_path / 'paths', {'/demos': ('nav_msgs/msg/Path', [_path(stream)])})
    demos, rejected = read_bag_demonstrations(bag, '/demos')
    assert rejected == [] and [d.n_samples for d in demos] == [20]
    # Another pose at the same stamp is not a repeat: no timing says which one is right.
    stream[8] = _pose(0.5, 0.5, 0.0, 10, 70_000_000)
    bag = _raw_bag(tmp_path / 'other', {'/demos': ('nav_msgs/msg/Path', [_path(stream)])})
    demos, rejected = read_bag_demonstrations(bag, '/demos')
    assert demos == [] and 'strictly increasing' in rejected[0]


def test_default_gap_grows_with_the_sampling_period(tmp_path):
    # 10 Hz stream with a 1.5 s pause: 20 periods = 2 s > 1.5 s, so one demonstration.
    poses = _line(20, 200, step_ns=100_000_000) + _line(20, 203, step_ns=100_000_000)
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    demos, _ = read_bag_demonstrations(bag, '/pose')
    assert [d.n_samples for d in demos] == [40]


@pytest.mark.parametrize('storage', STORAGES)
def test_bad_paths_are_rejected_with_reasons_and_good_ones_kept(tmp_path, storage):
    good = _line(10, 10)
    nan = _line(10, 20)
    nan[4] = _pose(float('nan'), 0.0, 0.0, 20, 40_000_000)
    short = _line(2, 30)
    frozen = [_pose(0.1 * i, 0.0, 0.0, 0, 0) for i in range(5)]      # unstamped poses
    backwards = _line(5, 40)[::-1]
    counted = [_pose(0.1 * i, 0.0, 0.0, 50, i) for i in range(10)]   # stamps count samples
    messages = [_path(p) for p in (good, nan, short, [], frozen, backwards, counted, good)]
    bag = _raw_bag(tmp_path / 'bag', {'/demos': ('nav_msgs/msg/Path', messages)}, storage)
    demos, rejected = read_bag_demonstrations(bag, '/demos', dims='x,y')
    assert [d.name for d in demos] == ['/demos[0]', '/demos[7]']
    assert len(rejected) == 6
    assert '/demos[1]' in rejected[0] and 'not finite' in rejected[0]
    assert '/demos[2]' in rejected[1] and '2 samples' in rejected[1]
    assert '/demos[3]' in rejected[2] and '0 samples' in rejected[2]
    assert '/demos[4]' in rejected[3] and 'all carry the same timestamp' in rejected[3]
    assert '/demos[5]' in rejected[4] and 'strictly increasing' in rejected[4]
    assert rejected[5] == ('/demos[6]: poses span only 9 ns in all, too short to time a '
                           'demonstration (stamps that count samples, not time?): header.stamp '
                           'must give the timing of the poses')


def test_short_pose_segments_are_rejected(tmp_path):
    poses = _line(20, 10) + _line(2, 15) + _line(20, 20)
    bag = _raw_bag(tmp_path / 'bag', {'/pose': ('geometry_msgs/msg/PoseStamped', poses)})
    demos, rejected = read_bag_demonstrations(bag, '/pose')
    assert [d.n_samples for d in demos] == [20, 20]
    assert len(rejected) == 1 and '/pose[1]' in rejected[0]


def test_other_topics_are_ignored(tmp_path):
    bag = _raw_bag(tmp_path / 'bag', {
        '/pose': ('geometry_msgs/msg/PoseStamped', _line(10, 1)),
        '/other': ('geometry_msgs/msg/PoseStamped', _line(30, 1)),
        '/chatter': ('std_msgs/msg/String', [TS.types['std_msgs/msg/String'](data='hi')]),
    })
    demos, _ = read_bag_demonstrations(bag, '/pose')
    assert [d.n_samples for d in demos] == [10]


def test_missing_bag(tmp_path):
    with pytest.raises(BagError, match='bag not found'):
        read_bag_demonstrations(tmp_path / 'nothing', '/pose')


def test_topic_not_in_bag_lists_the_topics(tmp_path):
    bag = _raw_bag(tmp_path / 'bag', {
        '/pose': ('geometry_msgs/msg/PoseStamped', _line(5, 1)),
        '/chatter': ('std_msgs/msg/String', [TS.types['std_msgs/msg/String'](data='hi')])})
    with pytest.raises(BagError) as info:
        read_bag_demonstrations(bag, '/demonstrations')
    message = str(info.value)
    assert "'/demonstrations' is not in bag" in message
    assert '/pose (geometry_msgs/msg/PoseStamped)' in message
    assert '/chatter (std_msgs/msg/String)' in message


def test_topic_of_another_type(tmp_path):
    bag = _raw_bag(tmp_path / 'bag', {
        '/chatter': ('std_msgs/msg/String', [TS.types['std_msgs/msg/String'](data='hi')])})
    with pytest.raises(BagError, match='has type std_msgs/msg/String; expected nav_msgs'):
        read_bag_demonstrations(bag, '/chatter')


@pytest.mark.parametrize('storage', STORAGES)
def test_corrupt_storage_file(tmp_path, angle, storage):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:2], storage=storage)
    (data,) = [p for p in bag.iterdir() if p.name != 'metadata.yaml']
    data.write_bytes(b'\x00garbage, not a bag' * 50)
    with pytest.raises(BagError, match='cannot read bag'):
        read_bag_demonstrations(bag, '/d')


def test_truncated_mcap(tmp_path, angle):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:3])
    (data,) = bag.glob('*.mcap')
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(BagError, match='cannot read bag'):
        read_bag_demonstrations(bag, '/d')


def test_corrupt_metadata_and_not_a_bag(tmp_path, angle):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:1])
    (bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed\n')
    with pytest.raises(BagError, match='cannot read bag'):
        read_bag_demonstrations(bag, '/d')
    empty = tmp_path / 'empty'
    empty.mkdir()
    with pytest.raises(BagError, match='cannot read bag'):
        read_bag_demonstrations(empty, '/d')
    text = tmp_path / 'notes.txt'
    text.write_text('hello')
    with pytest.raises(BagError, match='cannot read bag'):
        read_bag_demonstrations(text, '/d')


@pytest.mark.parametrize('dims', [(), ('x', 'w'), ('x', 'x'), 'x,q'])
def test_invalid_dims(tmp_path, angle, dims):
    bag = write_path_bag(tmp_path / 'bag', '/d', angle[:1])
    with pytest.raises(ValueError, match='dims|axes|axis'):
        read_bag_demonstrations(bag, '/d', dims=dims)


@pytest.mark.parametrize('gap', [0.0, -1.0, float('nan')])
def test_invalid_gap(tmp_path, angle, gap):
    bag = write_pose_bag(tmp_path / 'bag', '/p', angle[:1])
    with pytest.raises(ValueError, match='gap'):
        read_bag_demonstrations(bag, '/p', gap=gap)


def test_writer_errors(tmp_path, angle):
    write_path_bag(tmp_path / 'bag', '/d', angle[:1])
    with pytest.raises(BagError, match='exists already'):
        write_path_bag(tmp_path / 'bag', '/d', angle[:1])
    with pytest.raises(ValueError, match='storage'):
        write_path_bag(tmp_path / 'b2', '/d', angle[:1], storage='rosbag1')
    with pytest.raises(ValueError, match='2 dimensions but dims'):
        write_path_bag(tmp_path / 'b3', '/d', angle[:1], dims=('x', 'y', 'z'))
    bad = Demonstration(np.zeros((5, 2)), np.zeros(5))
    with pytest.raises(ValueError, match='strictly increasing'):
        write_pose_bag(tmp_path / 'b4', '/p', [bad])
    with pytest.raises(ValueError, match='no demonstrations'):
        write_pose_bag(tmp_path / 'b5', '/p', [])
    with pytest.raises(ValueError, match='gap_s'):
        write_pose_bag(tmp_path / 'b6', '/p', angle[:1], gap_s=0.0)
    assert not any((tmp_path / name).exists() for name in ('b2', 'b3', 'b4', 'b5', 'b6'))


def test_a_rejection_names_the_demonstration_by_its_place_on_the_topic(tmp_path):
    stream = _line(20, 10) + _line(20, 20)
    stream[25] = _pose(float('inf'), 0.5, 0.0, 20, 50_000_000)
    bag = _raw_bag(tmp_path / 'poses', {'/pose': ('geometry_msgs/msg/PoseStamped', stream)})
    demos, rejected = read_bag_demonstrations(bag, '/pose')
    assert [d.name for d in demos] == ['/pose[0]']
    assert rejected == ['/pose[1], sample 5: position is not finite ([inf 0.5 0. ])']
    paths = [_path(_line(10, 10)), _path(_line(10, 20)), _path(_line(2, 30))]
    bag = _raw_bag(tmp_path / 'paths', {'/demos': ('nav_msgs/msg/Path', paths)})
    _, rejected = read_bag_demonstrations(bag, '/demos')
    assert rejected == ['/demos[2]: has 2 samples, at least 3 are needed']


def test_a_topic_with_two_types_is_refused_naming_them(tmp_path):
    with Writer(tmp_path / 'bag', version=9) as writer:
        for msgtype, message in (('geometry_msgs/msg/PoseStamped', _line(1, 1)[0]),
                                 ('nav_msgs/msg/Path', _path(_line(5, 2)))):
            connection = writer.add_connection('/ee_pose', msgtype, typestore=TS)
            writer.write(connection, T0 * 10**9, bytes(TS.serialize_cdr(message, msgtype)))
    with pytest.raises(BagError) as info:
        read_bag_demonstrations(tmp_path / 'bag', '/ee_pose')
    assert str(info.value) == (
        f"topic '/ee_pose' in bag {tmp_path / 'bag'} has 2 types (geometry_msgs/msg/PoseStamped, "
        'nav_msgs/msg/Path): a demonstration topic carries one, nav_msgs/msg/Path or '
        'geometry_msgs/msg/PoseStamped')
