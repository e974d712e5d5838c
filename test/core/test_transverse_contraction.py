"""Contraction across the path only, and a goal's ball clear of the paths that leave the goal."""

from core_helpers import curved_demos, normalised_curves
from cvf_ros import ContractingVectorField
from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation import motion_families
from cvf_ros.evaluation.metrics import FieldSystem
from cvf_ros.learning import model_file
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.features import RandomFeatureMap
from cvf_ros.learning.fitting import (fit_normalised, GOAL_BALL_RADIUS, goal_ball_radius,
                                      transverse_projectors)
import numpy as np
import pytest
from scipy.spatial import cKDTree


def over_wall_demos(gap=0.2, count=3, samples=300):
    """
    Return a pick beside its place: up 1, across ``gap``, down; minimum-jerk, rest to rest.

    The start is ``gap`` from the goal, and the first leg climbs away from it.
    """
    rng = np.random.default_rng(0)
    demos = []
    for i in range(count):
        duration = 2.5 + 0.3 * i
        t = np.linspace(0.0, duration, samples)
        u = t / duration
        s = u ** 3 * (10 - 15 * u + 6 * u ** 2)
        path = np.stack([gap * s, np.sin(np.pi * s) ** 0.7], axis=1)
        path += (1 - s)[:, None] * rng.normal(0.0, 0.01, 2)
        demos.append(Demonstration(path, t, name=f'over_wall[{i}]'))
    return demos


def test_the_ball_keeps_its_radius_for_paths_that_head_home():
    rng = np.random.default_rng(0)
    straight = np.linspace([2.0, 0.5], [0.0, 0.0], 200)
    straight[-20:] += rng.normal(0.0, 0.005, (20, 2))       # jitter at the goal: no return
    assert goal_ball_radius([straight]) == GOAL_BALL_RADIUS
    assert goal_ball_radius([]) == GOAL_BALL_RADIUS


def test_the_ball_is_half_the_distance_of_the_nearest_sample_that_leaves_the_goal():
    up = np.linspace([0.3, 0.0], [0.3, 2.0], 100)          # leaves: 0.3 from the goal
    down = np.linspace([0.0, 2.0], [0.0, 0.0], 100)
    assert goal_ball_radius([np.vstack([up, down])]) == pytest.approx(0.15)
    # A second path that heads home does not widen it again.
    assert goal_ball_radius([down, np.vstack([up, down])]) == pytest.approx(0.15)


def test_projectors_remove_the_demonstrated_direction_outside_the_goal_ball():
    data = normalised_curves(3)
    points = np.vstack([data.positions[::25], np.zeros((1, 3))])
    P = transverse_projectors(data, points)
    _, nearest = cKDTree(data.positions).query(points)
    tangents = data.velocities[nearest]
    speed = np.linalg.norm(tangents, axis=1)
    across = ((np.linalg.norm(points, axis=1) > data.ball_radius)
              & (speed > 1e-3 * np.median(np.linalg.norm(data.velocities, axis=1))))
    # The first sample is at rest (no direction) and the last point is the goal.
    assert across.sum() >= 5 and not across[0] and not across[-1]
    np.testing.assert_allclose(np.einsum('mab,mb->ma', P[across], tangents[across]), 0.0,
                               atol=1e-12)
    np.testing.assert_allclose(np.einsum('mab,mbc->mac', P, P), P, atol=1e-12)
    np.testing.assert_allclose(np.linalg.matrix_rank(P[across]), 2)
    np.testing.assert_array_equal(P[~across], np.broadcast_to(np.eye(3), P[~across].shape))


@pytest.mark.parametrize('kernel', ['gaussian_separable', 'curl_free'])
def test_a_transverse_fit_bounds_the_jacobian_across_the_path_only(kernel):
    data = normalised_curves(3)
    points = data.contraction_points(60, np.random.default_rng(0), 0.05)
    pull, tau = 2.0, 0.1
    fit = fit_normalised(data, np.zeros((1, 3)), points, kernel, 60, 0.3, 1e-4, tau, 0,
                         slack_penalty=0.0, pull=pull, transverse=True)
    assert fit['report']['transverse'] and fit['result'].status == 'solved'
    jac = RandomFeatureMap(kernel, fit['omega'], fit['phase']).jacobian_design(points)
    sym = 0.5 * (jac + jac.transpose(0, 2, 1, 3)) @ fit['theta'] - pull * np.eye(3)
    P = transverse_projectors(data, points)
    across = np.einsum('mab,mbc,mcd->mad', P, sym, P) - tau * (np.eye(3) - P)
    # The path field's Sym J is <= -tau I across the path (the solver's tolerance aside).
    assert np.linalg.eigvalsh(across).max() <= -tau + 1e-3


def _rollouts(field, demos):
    """Per demonstration: (its mean distance to the rollout from its start, rollout top)."""
    out = []
    for demo in demos:
        horizon = 30 * demo.duration
        run = FieldSystem(field).simulate(demo.positions[0], horizon,
                                          t_eval=np.arange(0.0, horizon, 0.01),
                                          goal=field.goal_, goal_radius=0.005)
        assert run.reached
        out.append((cKDTree(run.positions).query(demo.positions)[0].mean(),
                    run.positions[:, 1].max()))
    return np.array(out)


@pytest.mark.slow
def test_a_motion_over_a_wall_beside_the_goal_is_followed():
    demos = over_wall_demos()
    field = ContractingVectorField(seed=0).fit(demos)
    choice = field.fit_report_['contraction']
    assert choice['used'] == 'transverse' and 'LMIs across the path only' in field.summary()
    # Some check starts stall either way, more with the full LMIs (a tie would keep them).
    assert choice['stalled_full'] > choice['stalled_transverse']
    assert field.away_pull_.goal_radius < GOAL_BALL_RADIUS    # the start is 0.2 from the goal
    covered = _rollouts(field, demos)
    assert covered[:, 0].max() < 0.02 and covered[:, 1].min() > 0.9
    # With the paper's LMIs the field heads home under the wall's top instead.
    full = ContractingVectorField(seed=0, contraction='full').fit(demos)
    assert full.fit_report_['contraction'] is None and 'across' not in full.summary()
    assert _rollouts(full, demos)[:, 1].max() < 0.5
    assert full.fit_report_['fit_error'] > 2 * field.fit_report_['fit_error']


def test_contraction_setting_is_checked_kept_and_older_files_load_with_full():
    with pytest.raises(ValueError, match='contraction'):
        ContractingVectorField(contraction='sideways').fit(over_wall_demos(count=2))
    settings = {'kernel': 'gaussian_separable', 'bandwidth': 0.3, 'regularization': 1e-4,
                'n_features': 40, 'n_contraction_points': 40, 'speed_profile': False}
    field = ContractingVectorField(contraction='transverse', **settings).fit(
        over_wall_demos(count=2, samples=100))
    assert field.fit_report_['transverse'] and field.fit_report_['contraction'] is None
    loaded = ContractingVectorField.from_bytes(field.to_bytes())
    assert loaded.get_params()['contraction'] == 'transverse'
    states = np.random.default_rng(0).uniform(-0.2, 1.0, (5, 2))
    np.testing.assert_array_equal(loaded(states), field(states))
    arrays, meta = model_file.decode(field.to_bytes())
    del meta['settings']['contraction']                    # a file from before the setting
    older = ContractingVectorField.from_bytes(model_file.encode(arrays, meta))
    assert older.get_params()['contraction'] == 'full'


def test_auto_is_the_transverse_fit_where_that_does_not_stall():
    settings = {'n_features': 60, 'n_contraction_points': 60, 'seed': 0}
    demos = curved_demos()
    auto = ContractingVectorField(**settings).fit(demos)
    across = ContractingVectorField(contraction='transverse', **settings).fit(demos)
    assert auto.fit_report_['contraction'] == {'used': 'transverse', 'stalled_transverse': 0,
                                               'stalled_full': None}
    np.testing.assert_array_equal(auto.theta_, across.theta_)
    states = np.random.default_rng(0).uniform(-0.2, 1.0, (5, 2))
    np.testing.assert_array_equal(auto(states), across(states))
    again = ContractingVectorField.from_bytes(auto.to_bytes())
    np.testing.assert_array_equal(again(states), auto(states))
    assert again.get_params()['contraction'] == 'auto'


@pytest.mark.slow
def test_where_the_transverse_field_stalls_the_full_one_is_fitted_and_kept():
    # LASA GShape: across the path only, some of the away pull's check starts stop short of
    # the goal (a curl near the hook); the full LMIs leave none.
    demos = load_lasa('GShape')[:4]
    field = ContractingVectorField(seed=0).fit(demos, goal=np.zeros(2))
    choice = field.fit_report_['contraction']
    assert choice['stalled_transverse'] > 0 and choice['stalled_full'] == 0, choice
    assert choice['used'] == 'full' and field.fit_report_['away_pull']['stalled'] == 0
    full = ContractingVectorField(seed=0, contraction='full').fit(demos, goal=np.zeros(2))
    np.testing.assert_array_equal(field.theta_, full.theta_)
    assert field.seed_ == 0 and 'across' not in field.summary()
    # The fallback chooses among the separable kernel's bandwidths only (kernel='auto'), with
    # the first fit's stage 1: the same fit as the full LMIs' own selection here.
    selection = field.fit_report_['selection']
    assert {r['kernel'] for r in selection['rollout_scores']} == {'gaussian_separable'}
    assert {r['kernel'] for r in selection['velocity_cv']} == {'gaussian_separable'}
    assert full.kernel_ == 'gaussian_separable'
    # The region is certified for the field kept (the transverse one is not certified).
    assert field.region_.summary() == full.region_.summary()
    np.testing.assert_array_equal(field.region_.centres, full.region_.centres)
    assert field.fit_report_['region']['balls'] == full.fit_report_['region']['balls']


@pytest.mark.slow
def test_a_back_swing_keeps_the_fit_that_follows_its_path():
    # Away from the goal first, then to it beside the way out: the full LMIs cut the swing.
    # The transverse fit follows it, and it is told by the path, not by equal-time positions
    # (the demonstrations last 2-3 s along one path).
    demos, _ = motion_families.make_motion('backswing', 0)
    goal = np.mean([demo.positions[-1] for demo in demos], axis=0)
    field = ContractingVectorField(seed=0).fit(demos, goal=goal)
    assert field.fit_report_['contraction']['used'] == 'transverse'
    assert _rollouts(field, demos)[:, 0].max() < 0.015            # m; the full fit's 33-43 mm
