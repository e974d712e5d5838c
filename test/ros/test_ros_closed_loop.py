"""Closed loop over DDS: LASA demos -> cvf_trainer -> cvf_policy drives cvf_sim to the goal."""

import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.nodes.conversions import demonstration_to_path
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from std_srvs.srv import Trigger

pytestmark = [pytest.mark.ros, pytest.mark.slow]

MM = 1e-3                  # LASA is in millimetres, the nodes work in metres
SHAPE = 'Angle'
TRAIN = (0, 1, 2, 3)
HELD_OUT = 5               # its start is not a training start
REACH = 2e-3               # m, final distance to the goal
MEAN_DEVIATION = 5e-3      # m, mean distance of the executed path to the held-out demo


def deviation(path: np.ndarray, demo: np.ndarray) -> np.ndarray:
    """(N,) distance of each path point (N, 2) to the nearest point of a dense demo (T, 2)."""
    return np.linalg.norm(path[:, None, :] - demo[None, :, :], axis=2).min(axis=1)


def test_held_out_start_reaches_the_goal_along_the_demonstration(bed):
    demos = load_lasa(SHAPE)
    held_out = demos[HELD_OUT].positions * MM
    start, goal = held_out[0], held_out[-1]
    assert min(np.linalg.norm(demos[k].positions[0] * MM - start) for k in TRAIN) > 1e-3

    poses = bed.collect(PoseStamped, 'pose')
    bed.start('trainer_node', dims=['x', 'y'], frame_id='world')
    bed.start('policy_node', dims=['x', 'y'], rate_hz=500.0, goal_tolerance=0.5e-3)
    bed.start('sim_node', initial_position=[float(start[0]), float(start[1])], rate_hz=200.0,
              frame_id='world')
    retrain = bed.client(Trigger, '/cvf_trainer/retrain')
    pub = bed.publisher(Path, 'demonstrations')
    bed.wait_for_subscribers(pub)
    for k in TRAIN:
        pub.publish(demonstration_to_path(demos[k].positions * MM, demos[k].times,
                                          ['x', 'y'], 'world'))
    bed.wait_for(lambda: f'demonstrations[{len(TRAIN) - 1}]' in bed.processes[0].output(),
                 10.0, 'the trainer to keep the demonstrations')
    bed.wait_for(lambda: poses, 30.0, 'poses from the sim')
    assert np.linalg.norm(np.array([poses[-1][1].pose.position.x,
                                    poses[-1][1].pose.position.y]) - start) < 1e-9

    answer = bed.call(Trigger, '/cvf_trainer/retrain', client=retrain, timeout=180.0)
    assert answer.success, answer.message
    print('retrain:', answer.message)
    assert answer.message.startswith(f'{len(TRAIN)} demos')

    def position(entry):
        msg = entry[1]
        return np.array([msg.pose.position.x, msg.pose.position.y])

    def distance():
        return np.linalg.norm(position(poses[-1]) - goal)

    bed.wait_for(lambda: distance() < REACH, 60.0, f'the end effector within {REACH} m')
    time.sleep(1.0)   # it must stay there (the policy ramps to zero within goal_tolerance)
    final = distance()
    path = np.array([position(p) for p in poses])
    moving = np.flatnonzero(np.linalg.norm(path - start, axis=1) > 1e-6)
    path = path[moving[0] - 1:]
    offsets = deviation(path, held_out)
    duration = poses[-1][0] - poses[moving[0]][0]
    print(f'closed loop from {SHAPE}[{HELD_OUT}]: final distance {final * 1e3:.3f} mm, mean '
          f'deviation {offsets.mean() * 1e3:.2f} mm (max {offsets.max() * 1e3:.2f} mm) over '
          f'{len(path)} poses in {duration:.1f} s')
    assert final < REACH
    assert offsets.mean() < MEAN_DEVIATION


def test_start_where_the_learned_field_stalls_still_reaches_the_goal(bed, tmp_path):
    # Far from the demonstrations a field without the goal pull stalls; the policy's closed
    # loop (global_convergence, the default) must still bring the sim to the goal.
    from cvf_ros.evaluation.metrics import FieldSystem
    from ros_harness import fit_test_field

    field = fit_test_field(trust_time=0.5, goal_pull=0.0)   # 1.5 s of trusted learned field
    start = field.goal_ + np.array([0.2, 0.0])
    alone = FieldSystem(field).simulate(start, 30 * field.time_scale_, goal=field.goal_,
                                        goal_radius=REACH)
    assert not alone.reached, 'pick a start where the learned field alone stalls'
    path = str(tmp_path / 'model.npz')
    field.save(path)
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('policy_node', dims=['x', 'y'], model_path=path, goal_tolerance=0.5e-3)
    bed.start('sim_node', initial_position=[float(start[0]), float(start[1])], rate_hz=200.0,
              frame_id='world')

    def distance():
        msg = poses[-1][1] if poses else None
        return np.inf if msg is None else np.linalg.norm(
            np.array([msg.pose.position.x, msg.pose.position.y]) - field.goal_)

    tic = time.monotonic()
    bed.wait_for(lambda: distance() < REACH, 60.0, f'the end effector within {REACH} m')
    print(f'from {start} (where the field alone stalls at '
          f'{np.linalg.norm(alone.final_position - field.goal_) * 1e3:.0f} mm): within '
          f'{REACH * 1e3:g} mm of the goal after {time.monotonic() - tic:.1f} s')


def test_a_push_on_the_way_is_recovered_and_the_goal_reached(bed, tmp_path):
    # The pushes benchmark's setting over DDS: the default field of the pick-to-place, the sim
    # pushed 3.8 cm sideways once it is under way. The acceleration limit is one an arm
    # allows, above the demonstrated peak: the field is served at full speed.
    from cvf_ros.evaluation import motion_families, pick_place, pushes
    from cvf_ros.learning.averaging import average_demonstration
    from cvf_ros.learning.field import ContractingVectorField

    train = pushes.make_case('pick-place-lift')
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    start = np.mean([d.positions[0] for d in train], axis=0)
    field = ContractingVectorField(seed=0).fit(train, goal=goal)
    field.annotations.update(dims=['x', 'y', 'z'], frame_id='world')
    path = str(tmp_path / 'model.npz')
    field.save(path)
    _, average = average_demonstration(train)
    poses = bed.collect(PoseStamped, 'pose')
    bed.start('sim_node', initial_position=[float(v) for v in start], rate_hz=200.0,
              frame_id='world')
    pusher = bed.publisher(Vector3Stamped, 'push')
    bed.wait_for_subscribers(pusher)

    def position(entry):
        p = entry[1].pose.position
        return np.array([p.x, p.y, p.z])

    # The sim at rest is seen before the policy moves it: this test pushes when it sees the
    # motion under way, which it would not if its subscription matched late (mid-motion).
    bed.wait_for(lambda: poses, 30.0, 'the sim at its start')
    assert np.linalg.norm(position(poses[0]) - start) < 1e-6
    bed.start('policy_node', dims=['x', 'y', 'z'], model_path=path, max_linear_accel=10.0)
    bed.wait_for(lambda: np.linalg.norm(position(poses[-1]) - start)
                 > 0.3 * np.linalg.norm(goal - start), 30.0, 'the motion under way')
    before = len(poses)
    # Sideways to the pick-to-place: across the lift, the traverse and the descent alike.
    side = pushes.push_directions(goal - start)[0]
    msg = Vector3Stamped()
    msg.header.frame_id = 'world'
    msg.vector.x, msg.vector.y, msg.vector.z = (
        float(v) for v in pushes.PUSH_FRACTION * motion_families.SIZE * side)

    def pushed():
        track = np.array([position(p) for p in poses[before - 1:]])
        return len(track) > 1 and np.linalg.norm(np.diff(track, axis=0), axis=1).max() > 0.03

    pusher.publish(msg)
    bed.wait_for(pushed, 10.0, 'the pushed pose')
    bed.wait_for(lambda: np.linalg.norm(position(poses[-1]) - goal) < pick_place.GOAL_RADIUS,
                 60.0, 'the end effector at the goal after the push')
    track = np.array([position(p) for p in poses[before - 1:]])   # the pose before the push on
    jump = int(np.argmax(np.linalg.norm(np.diff(track, axis=0), axis=1))) + 1
    # The rest of the motion from where the push found the end effector.
    rest = average[int(np.argmin(np.linalg.norm(average - track[jump - 1], axis=1))):]
    to_rest = np.linalg.norm(track[:, None, :] - rest[None, :, :], axis=2).min(axis=1)
    rejoined = np.flatnonzero(to_rest[jump:] <= pushes.REJOIN_RADIUS)
    print(f'pushed {to_rest[jump] * 1e3:.1f} mm off the rest of the motion, back within '
          f'{pushes.REJOIN_RADIUS * 1e3:g} mm after {len(track[jump:][:rejoined[0]])} poses '
          f'(200 Hz), {np.linalg.norm(track[jump + rejoined[0]] - goal) * 1e3:.0f} mm from the '
          f'goal (pushed {np.linalg.norm(track[jump] - goal) * 1e3:.0f} mm from it), final '
          f'distance {np.linalg.norm(track[-1] - goal) * 1e3:.2f} mm'
          if rejoined.size else 'never back on the motion')
    assert to_rest[jump] > 0.03                # the push moved it off the motion
    assert rejoined.size and np.linalg.norm(track[jump + rejoined[0]] - goal) > 0.05
