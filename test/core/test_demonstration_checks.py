"""
Demonstrations that do not move, and demonstrations that end apart, in real rosbag2 bags.

``cvf train --bag`` and the trainer's buffer leave out a demonstration that does not move (the
arm held still while recording), say which and why, and refuse the fit when none moves; they
warn when the demonstrations end at clearly different points (the goal is their mean).
"""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.cli import main as cvf_main
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer
from cvf_ros.control.training import ModelTrainer
from cvf_ros.data.lasa import lasa_shape_names, load_lasa
from cvf_ros.evaluation.motion_families import FAMILIES, make_motion
from cvf_ros.evaluation.motion_families_pose import CASES as POSE_CASES, make_pose_motion
from cvf_ros.evaluation.pick_place import make_variant, VARIANTS
from cvf_ros.evaluation.pick_place_pose import make_pose_variant, VARIANTS as POSE_VARIANTS
from cvf_ros.learning import rotations
from cvf_ros.learning.demonstrations import (Demonstration, END_SPREAD_FRACTION,
                                             end_spread_note, END_TURN_SPREAD, reach,
                                             STILL_FRACTION, still_reasons, without_still)
import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.typesys import get_typestore, Stores

TS = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_700_000_000 * 10**9
QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 60}
GOAL = np.array([0.5, 0.2, 0.3])


def motions(n=3, goal=GOAL):
    """Return n 3-D motions of about 0.3 m, 200 samples over 2 s, all ending at ``goal``."""
    return curved_demos(n_dims=3, n_demos=n, scale=0.3, goal=goal)


def held_still(at, seconds=2.0, noise=0.0, name='still'):
    """Return a recording of the arm held at ``at`` (3,), with the sensor's ``noise`` (m)."""
    times = np.linspace(0.0, seconds, 200)
    noisy = np.random.default_rng(1).normal(0.0, noise, (200, 3)) if noise else 0.0
    return Demonstration(np.tile(at, (200, 1)) + noisy, times, name=name)


def pose_bag(path, demos, topic='/ee_pose'):
    """Write demonstrations as one PoseStamped stream, 3 s apart, with rosbags itself."""
    types = TS.types
    with Writer(path, version=9) as writer:
        connection = writer.add_connection(topic, 'geometry_msgs/msg/PoseStamped',
                                           typestore=TS)
        offset = logged = T0
        for demo in demos:
            for (x, y, z), t in zip(demo.positions, demo.times):
                ns = offset + int(round(t * 1e9))
                sec, nanosec = divmod(ns, 10**9)
                pose = types['geometry_msgs/msg/PoseStamped'](
                    header=types['std_msgs/msg/Header'](
                        stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
                        frame_id='world'),
                    pose=types['geometry_msgs/msg/Pose'](
                        position=types['geometry_msgs/msg/Point'](x=x, y=y, z=z),
                        orientation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0,
                                                                          w=1.0)))
                # Logged as received: in order, whatever the stamps say.
                logged = max(ns, logged + 1)
                writer.write(connection, logged, bytes(TS.serialize_cdr(
                    pose, 'geometry_msgs/msg/PoseStamped')))
            offset = ns + 3 * 10**9
    return path


def train(bag, out):
    options = [f'--{k.replace("_", "-")}={v}' for k, v in QUICK.items()]
    return cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--out', str(out)]
                    + options)


# -- the checks -----------------------------------------------------------------------------------

def test_a_demonstration_is_still_when_it_reaches_a_small_fraction_of_what_the_others_do():
    demos = motions()
    start = demos[0].positions[0] + 0.1
    assert still_reasons(demos + [held_still(start)]) == [None] * 3 + [
        'it never moves: its 200 positions are all the same']
    # The sensor's noise (0.5 mm) on a held arm: far below 0.05 of the others' 0.3 m.
    noisy = held_still(start, noise=5e-4)
    reason = still_reasons(demos + [noisy])[-1]
    assert reason.startswith(f'it moves at most {reach(noisy):.3g} from its first position, '
                             'against a median of') and f'at most {STILL_FRACTION:g}' in reason
    # Scale-free: the same in millimetres.
    milli = [Demonstration(1e3 * d.positions, d.times) for d in demos + [noisy]]
    assert [r is None for r in still_reasons(milli)] == [True, True, True, False]
    # A short motion is a motion: a fifth of the others'.
    short = Demonstration(GOAL + 0.2 * (demos[0].positions - GOAL), demos[0].times)
    assert still_reasons(demos + [short])[-1] is None
    # Alone there is no scale: only one that never moves is still.
    assert still_reasons([noisy]) == [None]
    kept, notes = without_still(demos + [noisy])
    assert [d.name for d in kept] == [d.name for d in demos]
    assert notes == [f'still is left out: {reason}']
    with pytest.raises(ValueError, match='no demonstration moves, there is nothing to learn: '
                                         'a: it never moves: its 200 positions are all the '
                                         'same; b: it never moves'):
        without_still([held_still(start)] * 2, names=['a', 'b'])


def test_a_wrist_turning_on_the_spot_is_a_motion():
    demos = motions()
    turning = np.column_stack([np.zeros((200, 2)), np.sin(np.linspace(0, 0.7, 200)),
                               np.cos(np.linspace(0, 0.7, 200))])
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (200, 1))
    posed = [Demonstration(d.positions, d.times, orientations=turning) for d in demos]
    spot = held_still(GOAL)
    turn = Demonstration(spot.positions, spot.times, orientations=turning)
    assert still_reasons(posed + [turn])[-1] is None
    assert still_reasons([turn]) == [None]
    frozen = Demonstration(spot.positions, spot.times, orientations=identity)
    assert still_reasons(posed + [frozen])[-1] == 'it never moves: its 200 poses are all the same'


def test_the_benchmark_and_lasa_demonstrations_pass_both_checks():
    sets = [train + [held_out] for train, held_out in (make_variant(v) for v in VARIANTS)]
    sets += [train + [held_out] for train, held_out in (make_motion(f) for f in FAMILIES)]
    sets += [load_lasa(shape) for shape in lasa_shape_names(include_multi_models=True)]
    for demos in sets:
        assert still_reasons(demos) == [None] * len(demos), demos[0].name
        assert end_spread_note(demos) is None, demos[0].name


def test_demonstrations_ending_apart_are_warned_of_with_the_spread_and_the_mean():
    demos = motions()
    size = float(np.median([reach(d) for d in demos]))
    assert end_spread_note(demos) is None
    # One ending a little off (half the threshold) is no other goal.
    near = Demonstration(demos[0].positions + np.outer(np.linspace(0, 1, 200),
                                                       [0.5 * END_SPREAD_FRACTION * size, 0, 0]),
                         demos[0].times)
    assert end_spread_note(demos + [near]) is None
    goals = [GOAL, GOAL + [0.25, 0.0, -0.1], GOAL + [0.5, 0.0, -0.2]]
    apart = [motions(1, goal)[0] for goal in goals]
    note = end_spread_note(apart, names=['a', 'b', 'c'])
    mean = np.mean(goals, axis=0)
    farthest = float(np.linalg.norm(goals[0] - mean))
    assert note.startswith(f'the 3 demonstrations end up to {farthest:.3g} from their mean end '
                           'point, ')
    assert 'a ends farthest' in note and 'train one model per goal' in note
    assert f'[{", ".join(f"{v:.3g}" for v in mean)}]' in note


def test_the_benchmark_poses_end_in_one_orientation():
    sets = [train + [held_out] for train, held_out in (make_pose_variant(v)
                                                       for v in POSE_VARIANTS)]
    sets += [train + [held_out] for train, held_out in (make_pose_motion(c)
                                                        for c in POSE_CASES[::3])]
    for demos in sets:
        assert end_spread_note(demos) is None, demos[0].name


def with_end_turn(demo, angle, axis=(0.0, 1.0, 0.0)):
    """Return ``demo`` (3-D) with the tool pointing down, turning to ``angle`` (rad) at its end."""
    phase = np.linspace(0.0, 1.0, len(demo.times))[:, None]
    down = np.array([1.0, 0.0, 0.0, 0.0])
    turn = rotations.exp(phase * angle * np.asarray(axis))
    return Demonstration(demo.positions, demo.times, name=demo.name,
                         orientations=rotations.multiply(turn, down))


def test_poses_ending_turned_apart_are_warned_of_with_the_angle():
    demos = [with_end_turn(d, 0.0) for d in motions()]
    assert end_spread_note(demos) is None
    # Ending half the threshold off the others is one goal orientation.
    assert end_spread_note(demos + [with_end_turn(motions()[0], END_TURN_SPREAD)]) is None
    apart = demos + [with_end_turn(motions()[0], 4 * END_TURN_SPREAD, (0.0, 0.0, 1.0))]
    note = end_spread_note(apart, names=['a', 'b', 'c', 'd'])
    ends = np.array([d.orientations[-1] for d in apart])
    farthest = float(np.max(rotations.angle_between(ends, rotations.mean_orientation(ends))))
    assert note.startswith(f'the 4 demonstrations end turned up to {np.degrees(farthest):.1f} '
                           'deg from their mean end orientation (d ends farthest')
    # Positions are what the spread in position is judged on, and they meet.
    assert 'mean end point' not in note
    # Both spreads at once: both said.
    far = Demonstration(apart[-1].positions + [0.1, 0.0, 0.0], apart[-1].times,
                        orientations=apart[-1].orientations)
    both = end_spread_note(demos + [far])
    assert 'mean end point' in both and 'mean end orientation' in both


# -- cvf train --bag ------------------------------------------------------------------------------

def test_cvf_train_leaves_a_still_demonstration_out_and_refuses_if_none_moves(tmp_path, capsys):
    demos = motions()
    still = held_still(demos[0].positions[0] + 0.1)
    bag = pose_bag(tmp_path / 'still_demo', demos + [still])
    out = tmp_path / 'model.npz'
    assert train(bag, out) == 0
    said = capsys.readouterr().err
    assert (f'{bag}: /ee_pose[3] is left out: it never moves: its 200 positions are all the '
            'same') in said
    assert '[cvf] 3 demonstrations, 600 samples' in said and 'end up to' not in said
    # The goal is where the motions end, not pulled towards where the arm stood.
    np.testing.assert_allclose(ContractingVectorField.load(str(out)).goal_, GOAL, atol=1e-9)

    only = pose_bag(tmp_path / 'only_still', [still, held_still(GOAL)])
    assert train(only, tmp_path / 'none.npz') == 2
    said = capsys.readouterr().err
    assert (f'no demonstration moves, there is nothing to learn: {only}: /ee_pose[0]: it never '
            'moves') in said and f'{only}: /ee_pose[1]: it never moves' in said
    assert not (tmp_path / 'none.npz').exists()


def test_cvf_train_warns_when_the_demonstrations_end_apart(tmp_path, capsys):
    goals = [GOAL, GOAL + [0.25, 0.0, -0.1], GOAL + [0.5, 0.0, -0.2]]
    bag = pose_bag(tmp_path / 'different_goals', [motions(1, goal)[0] for goal in goals])
    assert train(bag, tmp_path / 'model.npz') == 0
    said = capsys.readouterr().err
    assert '[cvf] warning: the 3 demonstrations end up to' in said
    assert f'{bag}: /ee_pose[0] ends farthest' in said and 'is left out' not in said


# -- the trainer's buffer -------------------------------------------------------------------------

def test_the_trainer_rejects_a_still_path_and_leaves_one_held_still_out_of_its_fits(tmp_path):
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y', 'z'], warn=warnings.append)
    trainer = ModelTrainer(buffer)
    still = held_still(GOAL)
    assert buffer.accept(still.positions, still.times, 'world', 'path[0]') == (
        None, 'path[0]: it never moves: its 200 positions are all the same')
    result = trainer.retrain(QUICK)
    assert not result.success and result.message == (
        'no demonstrations held; no model yet; rejected 1: path[0]: it never moves: its 200 '
        'positions are all the same')

    noisy = held_still(GOAL + 0.1, noise=5e-4)
    bag = pose_bag(tmp_path / 'bag', motions() + [noisy])
    assert buffer.load_bag(str(bag), '/ee_pose').startswith('loaded 4 demonstrations')
    name = f'bag {bag}: /ee_pose[3]'
    assert any(w.startswith(f'{name} is kept but left out of the fits: it moves at most ')
               for w in warnings)
    result = trainer.retrain(QUICK)
    assert result.success, result.message
    assert f'rejected 1: {name} is left out: it moves at most ' in result.message
    np.testing.assert_allclose(trainer.field.goal_, GOAL, atol=1e-9)
    snapshot = buffer.snapshot()    # held, and left out of every fit
    assert len(buffer) == 4 and len(snapshot.demos) == 3 and snapshot.n_rejected == 1

    # None moves: the fit is refused and the previous model kept.
    model = trainer.field
    buffer.clear()
    buffer.accept(still.positions, still.times, 'world', 'path[1]')
    result = trainer.retrain(QUICK)
    assert not result.success and 'previous model kept' in result.message
    assert 'path[1]: it never moves' in result.message and trainer.field is model


def test_the_trainer_warns_at_a_retrain_when_the_demonstrations_end_apart():
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y', 'z'], warn=warnings.append)
    for k, goal in enumerate([GOAL, GOAL, GOAL + [0.3, 0.0, 0.0]]):
        demo = motions(1, goal)[0]
        assert buffer.accept(demo.positions, demo.times, 'world', f'path[{k}]')[0] == k + 1
    assert not warnings
    snapshot = buffer.snapshot()
    assert len(snapshot.demos) == 3 and not snapshot.rejected
    assert len(warnings) == 1 and warnings[0].startswith('the 3 demonstrations end up to 0.2 ')
    assert 'path[2] ends farthest' in warnings[0]


def test_poses_out_of_stamp_order_in_a_bag_are_ignored_and_said(tmp_path, capsys):
    demos = motions()
    order = np.arange(demos[1].n_samples)
    order[[50, 51]] = [51, 50]       # two messages delivered swapped
    demos[1] = Demonstration(demos[1].positions[order], demos[1].times[order])
    bag = pose_bag(tmp_path / 'swapped', demos)
    note = f'bag {bag}: /ee_pose[1]: ignored 1 of 200 poses whose stamps break the order of ' \
           'the others (the first is pose 50)'
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y', 'z'], warn=warnings.append)
    assert buffer.load_bag(str(bag), '/ee_pose') == (
        f"loaded 3 demonstrations from {bag} in frame 'world' (0 rejected)")
    assert note in warnings
    assert train(bag, tmp_path / 'model.npz') == 0
    assert f'[cvf] {note[4:]}' in capsys.readouterr().err


def test_the_trainer_warns_when_poses_end_turned_apart():
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y', 'z', 'rx', 'ry', 'rz'], warn=warnings.append)
    for k, angle in enumerate([0.0, 0.0, 3 * END_TURN_SPREAD]):
        demo = with_end_turn(motions(1)[0], angle)
        assert buffer.accept(demo.positions, demo.times, 'world', f'path[{k}]',
                             orientations=demo.orientations)[0] == k + 1
    snapshot = buffer.snapshot()
    assert len(snapshot.demos) == 3 and not snapshot.rejected
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith('the 3 demonstrations end turned up to ')
    assert 'path[2] ends farthest' in warnings[0]
