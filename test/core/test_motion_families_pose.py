"""The generated 6-D motions: the motion families with a wrist turn."""

import json
import math
import subprocess
import sys

from core_helpers import turned_on_the_3d_motion
from cvf_ros.evaluation import motion_families, motion_families_pose as mfp, pick_place_pose
from cvf_ros.learning import rotations
import numpy as np
import pytest


@pytest.mark.parametrize('turn', list(mfp.TURNS))
def test_the_turn_rides_on_the_3d_motion_and_ends_pointing_down(turn):
    name = f'scurve-{turn}'
    train, held_out = mfp.make_pose_motion(name)
    flat_train, flat_held_out = motion_families.make_motion('scurve', mfp.SEED)
    turned = turned_on_the_3d_motion(train + [held_out], flat_train + [flat_held_out],
                                     pick_place_pose.DOWN)
    assert np.all(np.abs(turned - math.degrees(np.linalg.norm(mfp.TURNS[turn]))) < 12.0)
    for demo, start_angle in zip(train + [held_out], turned):
        # It turns as the position moves: half the turn done about half-way along the path.
        travelled = np.cumsum(np.linalg.norm(np.diff(demo.positions, axis=0), axis=1))
        half = int(np.searchsorted(travelled, 0.5 * travelled[-1]))
        left = math.degrees(rotations.angle_between(demo.orientations[half],
                                                    pick_place_pose.DOWN))
        assert 0.25 * start_angle < left < 0.75 * start_angle
    again, _ = mfp.make_pose_motion(name)
    assert np.array_equal(again[0].orientations, train[0].orientations)


def test_unknown_motions_are_refused_with_the_known_ones():
    for name in ('scurve-roll', 'circle-pour', 'pour'):
        with pytest.raises(ValueError, match='unknown 6-D motion'):
            mfp.make_pose_motion(name)
    with pytest.raises(ValueError, match='known: arc-pour'):
        mfp.run_pose_motions(['arc-0-pour'], progress=lambda m: None)


def test_summary_counts_position_and_orientation_targets_apart():
    position = {'deviation': True, 'table': True, 'reached': True, 'duration': True}
    good = {'mean_deviation': 0.004, 'max_angle_deviation': 0.05,
            'passes': dict(position, final_angle=True, orientation=True)}
    turned_off = {'mean_deviation': 0.006, 'max_angle_deviation': 0.15,
                  'passes': dict(position, final_angle=True, orientation=False)}
    rows = mfp.summary({'a': {'methods': {'CVF 6-D': good}},
                        'b': {'methods': {'CVF 6-D': turned_off}}})
    assert rows == [{'method': 'CVF 6-D', 'motions': 2, 'all_targets': 1,
                     'position_targets': 2, 'orientation_targets': 1,
                     'median_deviation': pytest.approx(0.005),
                     'median_angle_deviation': pytest.approx(0.1)}]


@pytest.mark.slow
def test_cli_runs_one_6d_motion_and_its_closed_loop_reaches_the_goal_pose(tmp_path):
    out = tmp_path / 'motions_orientation.json'
    run = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--motions',
                          '--orientation', '--shapes', 'wave-twist', '--json', str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert '| wave-twist | CVF 6-D |' in run.stdout and '| Cartesian DMP |' in run.stdout
    loop = json.loads(out.read_text())['wave-twist']['methods']['CVF 6-D closed loop']
    assert loop['reached'] and loop['final_angle'] <= pick_place_pose.FINAL_ANGLE
    for flags in (['--convergence', '--orientation'],
                  ['--motions', '--orientation', '--seeds', '0']):
        refused = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark'] + flags,
                                 capture_output=True, text=True, timeout=60)
        assert refused.returncode == 2
        assert 'applies to' in refused.stderr
