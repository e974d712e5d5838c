"""Closed loop over DDS: LASA demos -> cvf_trainer -> cvf_policy drives cvf_sim to the goal."""

import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.nodes.conversions import demonstration_to_path
from geometry_msgs.msg import PoseStamped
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
