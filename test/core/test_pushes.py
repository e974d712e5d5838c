"""Pushes during a motion: the directions, the scores, the DMP's push and the default's return."""

import json
import subprocess
import sys

from cvf_ros.evaluation import pushes
from cvf_ros.evaluation.baselines import DMPSystem, fit_dmp
import numpy as np
import pytest


@pytest.mark.parametrize('velocity', [[1.0, 0.5, 0.2], [0.0, 0.0, -2.0], [0.0, 3.0, 0.0]])
def test_pushes_are_four_unit_directions_across_the_velocity(velocity):
    directions = pushes.push_directions(np.array(velocity))
    assert directions.shape == (4, 3)
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0)
    assert np.allclose(directions @ np.array(velocity), 0.0)
    assert np.allclose(directions[0], -directions[1])
    assert np.allclose(directions[2], -directions[3])
    assert abs(directions[0] @ directions[2]) < 1e-12
    if velocity[2] == 0.0:
        assert directions[0][2] == 0.0          # the first pair horizontal


def test_a_return_onto_the_rest_and_a_cut_to_the_goal_score_apart():
    s = np.linspace(0.0, 1.0, 201)
    rest = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)       # 1 m along x
    times = np.linspace(0.0, 2.0, 201)
    # Pushed 40 mm sideways, back on the line after 0.5 s, then along it to the end.
    back = np.clip(times / 0.5, 0.0, 1.0)
    rejoining = np.stack([times / 2.0, 0.04 * (1.0 - back), np.zeros_like(s)], axis=1)
    score = pushes.score_push(times, rejoining, rest, True)
    assert score['reached']
    # Within 10 mm once 3/4 of the way back: at 0.375 s.
    assert score['rejoin'] == pytest.approx(0.375, abs=0.011)
    assert score['coverage'] == pytest.approx(1.0 - 0.1875, abs=0.01)
    assert score['deviation'] < 0.004
    # From the same push straight to the end of the rest, on a line 40 mm beside it.
    beside = np.stack([0.75 + 0.25 * times / 2.0, np.full_like(s, 0.04), np.zeros_like(s)],
                      axis=1)
    cut = pushes.score_push(times, beside, rest, False)
    assert not cut['reached'] and np.isnan(cut['rejoin']) and np.isnan(cut['deviation'])
    assert cut['coverage'] == 0.0
    # Lengths scale with the motion: at ten times the size the 40 mm is within the radius.
    assert pushes.score_push(times, beside, 10.0 * rest, True, scale=10.0)['rejoin'] == 0.0


def test_the_dmp_is_pushed_at_the_given_time_and_runs_on_to_the_goal():
    train = pushes.make_case('arc-0')
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    system = DMPSystem(fit_dmp(train, goal).dmp)
    start = np.mean([d.positions[0] for d in train], axis=0)
    t_eval = np.arange(0.0, 8.0, 0.01)
    plain = system.simulate(start, 8.0, t_eval=t_eval)
    push = np.array([0.0, 0.0, 0.05])
    pushed = system.simulate(start, 8.0, t_eval=t_eval, push=(1.0, push))
    before = t_eval < 0.99
    assert np.array_equal(pushed.positions[before], plain.positions[before])
    after = np.flatnonzero(t_eval >= 1.0 + system.dt)[0]
    assert np.linalg.norm(pushed.positions[after] - plain.positions[after] - push) < 0.005
    assert np.linalg.norm(pushed.positions[-1] - goal) < 0.005


def test_the_served_model_follows_the_field_when_its_limits_allow_and_is_pushed_on_time():
    from dataclasses import replace
    from cvf_ros.evaluation.metrics import FieldSystem, ServedSystem
    from cvf_ros.learning.field import ContractingVectorField

    train = pushes.make_case('arc-0')
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-3, n_features=100, seed=0).fit(train)
    start = np.mean([d.positions[0] for d in train], axis=0)
    served = ServedSystem(field, train)
    served.limits = replace(served.limits, max_speed=1e3, max_accel=1e6,   # no limit acts
                            time_scale=1.0)
    t_eval = np.arange(0.0, 2.0, 0.01)
    free = FieldSystem(field).simulate(start, 2.0, t_eval=t_eval)
    run = served.simulate(start, 2.0, t_eval=t_eval)
    assert np.abs(run.positions - free.positions).max() < 2e-3    # Euler at 500 Hz
    push = np.array([0.0, 0.0, 0.04])
    pushed = served.simulate(start, 2.0, t_eval=t_eval, push=(1.0, push))
    before, after = t_eval < 0.99, np.flatnonzero(t_eval >= 1.01)[0]
    assert np.array_equal(pushed.positions[before], run.positions[before])
    assert np.linalg.norm(pushed.positions[after] - run.positions[after] - push) < 0.01


def test_below_the_demonstrated_acceleration_the_served_model_keeps_the_fields_path():
    from dataclasses import replace
    from cvf_ros.evaluation.metrics import FieldSystem, ServedSystem
    from cvf_ros.learning.field import ContractingVectorField
    from scipy.spatial import cKDTree

    train = pushes.make_case('corner-0')     # needs several times the default 1 m/s^2
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-3, n_features=100, seed=0).fit(train)
    start = np.mean([d.positions[0] for d in train], axis=0)
    path = cKDTree(FieldSystem(field).simulate(start, 10.0,
                                               t_eval=np.arange(0.0, 10.0, 0.002)).positions)
    served = ServedSystem(field, train)
    assert 0.0 < served.limits.time_scale < 0.5
    run = served.simulate(start, 20.0, goal=field.goal_, goal_radius=0.003)
    assert run.reached and path.query(run.positions)[0].max() < 0.002
    # At full speed the acceleration limit makes the command lag the field, off its path.
    lagging = ServedSystem(field, train)
    lagging.limits = replace(lagging.limits, time_scale=1.0)
    assert path.query(lagging.simulate(start, 20.0).positions)[0].max() > 0.03


@pytest.mark.slow
def test_the_default_field_rejoins_the_motion_after_every_push_and_reaches_the_goal(tmp_path):
    out = tmp_path / 'pushes.json'
    run = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--pushes',
                          '--shapes', 'pick-place-lift', '--json', str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert '| pick-place-lift | CVF | 4/4 |' in run.stdout
    results = json.loads(out.read_text())['pick-place-lift']
    assert sorted(results) == sorted(pushes.METHODS)
    for score in results['CVF']:
        assert score['reached'] and np.isfinite(score['rejoin'])
        assert score['deviation'] < pushes.REJOIN_RADIUS
    refused = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--pushes',
                              '--shapes', 'arc-9'], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and 'unknown push motions' in refused.stderr
