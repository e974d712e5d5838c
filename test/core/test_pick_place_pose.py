"""The generated 6-D pick-to-place: the coupled pose field from a held-out start."""

import math
import subprocess
import sys
import time

from core_helpers import turned_on_the_3d_motion
from cvf_ros import ContractingVectorField
from cvf_ros.evaluation import pick_place, pick_place_pose
from cvf_ros.evaluation.baselines import CartesianDMPSystem, fit_cartesian_dmp
from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem
from cvf_ros.learning import rotations
from cvf_ros.learning.pose_space import fit_pose_field
import numpy as np
import pytest


def test_generated_poses_keep_the_3d_positions_and_turn_a_quarter():
    train, held_out = pick_place_pose.make_pose_variant('pause', seed=0)
    flat_train, flat_held_out = pick_place.make_variant('pause', seed=0)
    turned = turned_on_the_3d_motion(train + [held_out], flat_train + [flat_held_out],
                                     pick_place_pose.DOWN)
    # Starts about a quarter turn away.
    assert np.all((80.0 < turned) & (turned < 100.0))
    for demo in train + [held_out]:
        # At rest with the position during the pause: no turn beyond the noise.
        moving = np.linalg.norm(demo.positions - demo.positions[0], axis=1) > 0.003
        still = demo.orientations[:max(int(np.argmax(moving)) - 20, 1)]
        assert math.degrees(rotations.angle_between(still, still[0]).max()) < 1.5


def test_the_held_variant_is_the_lift_with_the_tool_held_pointing_down():
    train, held_out = pick_place_pose.make_pose_variant('held', seed=0)
    lift, lift_held_out = pick_place_pose.make_pose_variant('lift', seed=0)
    for demo, other in zip(train + [held_out], lift + [lift_held_out]):
        np.testing.assert_array_equal(demo.positions, other.positions)
        # Its start's offset (up to 7.6 deg) and the noise: no turn.
        down = rotations.angle_between(demo.orientations, pick_place_pose.DOWN)
        assert math.degrees(down.max()) < 9.0 and math.degrees(down[-20:].max()) < 1.0
    with pytest.raises(ValueError, match="variant must be one of .*'held'"):
        pick_place_pose.make_pose_variant('carry')


def test_the_late_variant_is_the_lift_turning_only_in_its_last_part():
    train, held_out = pick_place_pose.make_pose_variant('late', seed=0)
    lift, lift_held_out = pick_place_pose.make_pose_variant('lift', seed=0)
    for demo, other in zip(train + [held_out], lift + [lift_held_out]):
        np.testing.assert_array_equal(demo.positions, other.positions)
        # Both start and end alike (the same offsets and noise) ...
        np.testing.assert_array_equal(demo.orientations[0], other.orientations[0])
        assert math.degrees(rotations.angle_between(demo.orientations[-1],
                                                    other.orientations[-1])) < 0.5
        # ... but the late one still holds its start orientation past half of the motion,
        # where the lift has turned most of the way.
        middle = len(demo.times) // 2
        assert math.degrees(rotations.angle_between(demo.orientations[middle],
                                                    demo.orientations[0])) < 1.0
        assert math.degrees(rotations.angle_between(other.orientations[middle],
                                                    other.orientations[0])) > 20.0


def test_the_held_out_demonstration_scores_itself_perfectly():
    train, held_out = pick_place_pose.make_pose_variant('lift', seed=0)
    task = pick_place_pose.make_task(train)
    states = task.space.states(held_out.positions, held_out.orientations)
    result = pick_place_pose.score_pose(states, held_out.times - held_out.times[0],
                                        task.space, train, held_out)
    assert result['mean_deviation'] == 0.0 and result['max_angle_deviation'] < 1e-6
    assert math.degrees(result['final_angle']) < 1.0


def test_cartesian_dmp_runs_from_the_held_out_start_to_the_goal_pose():
    train, held_out = pick_place_pose.make_pose_variant('lift', seed=0)
    task = pick_place_pose.make_task(train)
    fit = fit_cartesian_dmp(train, task.space, task.goal[:3])
    start = task.space.states(held_out.positions[0], held_out.orientations[0])
    rollout = CartesianDMPSystem(fit.dmp, task.space).simulate(start, 8.0,
                                                               t_eval=np.arange(0, 8.0, 0.01))
    assert np.allclose(rollout.positions[0], start)
    result = pick_place_pose.score_pose(rollout.positions, rollout.times, task.space, train,
                                        held_out)
    assert result['reached'] and math.degrees(result['final_angle']) < 1.0


# Targets this draw (lift, generator and estimator seed 0) misses with the defaults
# (docs/orientation.md): none. A miss found later is listed here and stays visible.
KNOWN_MISSES = set()


@pytest.mark.slow
def test_coupled_pose_field_keeps_the_orientation_on_the_held_out_lift():
    train, held_out = pick_place_pose.make_pose_variant('lift', seed=0)
    tic = time.perf_counter()
    field, space, _ = fit_pose_field(ContractingVectorField(), train, pick_place_pose.DIMS)
    print(f'6-D fit {time.perf_counter() - tic:.1f} s: {field.summary()}')   # not asserted
    start = space.states(held_out.positions[0], held_out.orientations[0])
    t_eval = np.arange(0.0, pick_place_pose.HORIZON, 1.0 / pick_place.RATE_HZ)
    for system in (FieldSystem(field), GlobalFieldSystem(field.global_field())):
        rollout = system.simulate(start, pick_place_pose.HORIZON, t_eval=t_eval)
        result = pick_place_pose.score_pose(rollout.positions, rollout.times, space, train,
                                            held_out)
        print(type(system).__name__, {k: round(v, 4) if isinstance(v, float) else v
                                      for k, v in result.items()})
        # At the goal orientation within 1 deg; the position targets as in 3-D.
        passes = pick_place_pose.passes_pose(result)
        assert {k: v for k, v in passes.items() if k not in KNOWN_MISSES} == {
            k: True for k in passes if k not in KNOWN_MISSES}
        # Within 5 deg of the held-out orientation at the nearest point of its path all along:
        # this draw's known miss. It stays visible (an expected failure), and once it is met
        # the test fails until it is taken off KNOWN_MISSES.
        for target in KNOWN_MISSES:
            assert not passes[target], f'{target} is now met: take it off KNOWN_MISSES'
        # Any miss stays within a degree of the target: a worse orientation fails here.
        assert math.degrees(result['max_angle_deviation']) <= 6.0
    if KNOWN_MISSES:
        pytest.xfail(f'known misses {sorted(KNOWN_MISSES)}: max angle deviation '
                     f'{math.degrees(result["max_angle_deviation"]):.1f} deg')


def test_plot_of_a_pose_model_draws_frames(tmp_path):
    from cvf_ros.evaluation.plotting import _frames, plot_field

    q = rotations.exp(np.array([[0.3, -0.2, 1.1], [0.0, 0.0, 0.0]]))
    for v in np.eye(3):
        turned = rotations.multiply(rotations.multiply(q, np.append(v, 0.0)),
                                    rotations.conjugate(q))[..., :3]
        assert np.allclose(_frames(q) @ v, turned)
    train, _ = pick_place_pose.make_pose_variant('lift', seed=0)
    # Fixed settings, few features: a quick fit; the figure is what is tested.
    field, _, _ = fit_pose_field(ContractingVectorField(
        kernel='gaussian_separable', n_features=40, bandwidth=0.3, regularization=1e-4,
        n_contraction_points=20), train[:2], pick_place_pose.DIMS)
    out = plot_field(field, train[:2], str(tmp_path / 'pose.png'), title='pose')
    assert (tmp_path / 'pose.png').stat().st_size > 10000 and out.endswith('pose.png')
    # An end effector's path drawn on top, with its frames (as the closed-loop demo does).
    path = (train[0].positions[::20], train[0].orientations[::20])
    plot_field(field, train[:2], str(tmp_path / 'with_path.png'), extra_path=path)
    assert (tmp_path / 'with_path.png').stat().st_size > (tmp_path / 'pose.png').stat().st_size


def test_weight_survey_table_counts_the_targets_of_each_weight():
    def row(variant, weight, passes, deviation_mm, max_deg):
        return {'variant': variant, 'seed': 0, 'estimator_seed': 0, 'weight': weight,
                'passes': dict(zip('abc', passes)), 'mean_deviation': 1e-3 * deviation_mm,
                'max_angle_deviation': math.radians(max_deg),
                'mean_angle_deviation': math.radians(0.5 * max_deg)}

    rows = [row('lift', 0.5, (True, True, False), 4.0, 6.0),
            row('pause', 0.5, (True, True, True), 8.0, 2.0),
            row('lift', 1.0, (True, True, True), 3.0, 3.0),
            row('pause', 1.0, (True, True, True), 5.0, 1.0)]
    lines = pick_place_pose.format_weight_survey(rows).split('\n')
    assert lines[0].startswith('| orientation weight | targets met | runs meeting all | lift '
                               '| pause |')
    assert lines[2] == '| 0.5 | 5/6 | 1/2 | 2/3 | 3/3 | 6.00 mm | 4.00 deg | 2.00 deg |'
    assert lines[3] == '| 1 | 6/6 | 2/2 | 3/3 | 3/3 | 4.00 mm | 2.00 deg | 1.00 deg |'


@pytest.mark.parametrize('args,message', [
    (['--convergence', '--seeds', '0'], '--seeds applies to --protocols and --pick-place'),
    (['--pick-place', '--seeds', '0'], '--seeds applies to --protocols and --pick-place'),
    (['--speed', '--seeds', '0'], '--seeds applies to --protocols and --pick-place'),
    (['--pick-place', '--orientation', '--seeds', 'x'], '--seeds must be'),
    (['--protocols', '--pick-place', '--seeds', '0'], 'choose one of --speed, --pick-place')])
def test_seeds_or_modes_that_do_not_combine_are_refused(args, message, tmp_path):
    done = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', *args],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr and 'Traceback' not in done.stderr
