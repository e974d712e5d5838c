"""The pull away from the demonstrations: zero near them, a C^1 step, kept in the model file."""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.metrics import FieldSystem, grid_starts, HORIZON_FACTOR
from cvf_ros.learning import model_file
from cvf_ros.learning.away_pull import (AwayPull, check_starts, FAR, NEAR, RATES,
                                        unreached)
from cvf_ros.learning.fitting import GOAL_BALL_RADIUS
import numpy as np
import pytest


@pytest.fixture(scope='module')
def fitted():
    return ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                  regularization=1e-4, n_features=80,
                                  n_contraction_points=60, seed=0).fit(curved_demos())


def line_pull(**kw) -> AwayPull:
    path = np.column_stack([np.linspace(-1.0, 0.0, 200), np.zeros(200)])
    return AwayPull.from_paths([path], **kw)


def test_zero_near_the_paths_one_far_and_monotone_between():
    pull = line_pull()
    near = np.column_stack([np.linspace(-1, 0, 50), np.full(50, 0.99 * NEAR)])
    assert np.all(pull.coefficient(near) == 0.0)
    far = np.column_stack([np.linspace(-1, 0, 50), np.full(50, FAR + 0.01)])
    assert np.allclose(pull.coefficient(far), 1.0)
    across = np.column_stack([np.full(200, -0.5), np.linspace(0.0, 1.0, 200)])
    a = pull.coefficient(across)
    assert np.all(np.diff(a) >= -1e-15) and a[0] == 0.0 and a[-1] == 1.0
    # The term points to the goal (the origin) and scales with a.
    x = np.array([-0.5, 0.4])
    assert np.allclose(pull.term(x), -pull.rate * pull.coefficient(x) * x)


def test_goal_ball_counts_as_near():
    pull, plain = line_pull(goal_radius=GOAL_BALL_RADIUS), line_pull()
    inside = np.array([0.95 * GOAL_BALL_RADIUS, 0.0])      # past the goal, in its ball
    assert pull.coefficient(inside) == 0.0 and plain.coefficient(inside) > 0.0
    # Beyond the ball a grows from its edge as from ``near`` of an anchor.
    behind = np.array([GOAL_BALL_RADIUS + 0.3, 0.0])
    assert 0.0 < pull.coefficient(behind) < plain.coefficient(behind)
    assert pull.room(inside[None])[0] == pytest.approx(0.05 * GOAL_BALL_RADIUS)


def test_jacobian_matches_finite_differences():
    pull = line_pull(goal_radius=0.1)
    rng = np.random.default_rng(0)
    x = rng.uniform(-1.5, 1.0, (200, 2))
    x = x[pull.coefficient(x) < 1.0]          # the step, where the gradient lives
    h = 1e-6
    numeric = np.stack([(pull.term(x + h * e) - pull.term(x - h * e)) / (2 * h)
                        for e in np.eye(2)], axis=-1)
    assert np.abs(pull.jacobian(x) - numeric).max() < 1e-5


def test_one_state_and_batch_agree():
    pull = line_pull(goal_radius=0.2)
    x = np.random.default_rng(1).uniform(-2, 2, (100, 2))
    one = np.array([pull.coefficient(p) for p in x])
    assert np.allclose(one, pull.coefficient(x), atol=1e-12)


def test_batch_anchor_cache_never_changes_a_value():
    # The cache of each state's nearest anchor only settles a = 0 when every cached anchor is
    # within `near`; batches of the same length that move away (or jump) still get a > 0.
    rng = np.random.default_rng(2)
    pull, fresh = line_pull(goal_radius=GOAL_BALL_RADIUS), line_pull(goal_radius=GOAL_BALL_RADIUS)
    x = np.column_stack([rng.uniform(-1.0, 0.0, 24), np.zeros(24)])
    for offset in (0.0, 0.5 * NEAR, 0.99 * NEAR, 1.5 * NEAR, 0.5 * (NEAR + FAR), FAR, 0.0):
        moved = x + np.array([0.0, offset])
        assert np.array_equal(pull.coefficient(moved), fresh._step(moved)[0])
        fresh._last_rows = np.zeros(0, int)
    # The shortcut fires: a batch moved by half of `near` needs no search.
    searches = []
    search = pull._nearest
    pull._nearest = lambda states: searches.append(len(states)) or search(states)
    pull.coefficient(x)
    assert np.all(pull.coefficient(x + np.array([0.0, 0.5 * NEAR])) == 0.0)
    assert len(searches) <= 1
    del pull._nearest
    jumped = np.column_stack([rng.uniform(-1.0, 0.0, 24), rng.uniform(-1.0, 1.0, 24)])
    assert np.array_equal(pull.coefficient(jumped), fresh._step(jumped)[0])
    assert np.any(pull.coefficient(jumped) > 0.0)


def test_no_states_give_empty_results():
    pull = line_pull(goal_radius=GOAL_BALL_RADIUS)
    none = np.zeros((0, 2))
    assert pull.coefficient(none).shape == (0,) and pull.term(none).shape == (0, 2)
    assert pull.jacobian(none).shape == (0, 2, 2) and pull.room(none).shape == (0,)


def test_fit_has_no_away_term_at_samples_or_contraction_points(fitted):
    away = fitted.away_pull_
    assert not away.is_identity and fitted.fit_report_['away_pull']['anchors'] == len(
        away.anchors)
    samples = np.vstack([(d.positions - fitted.goal_) / fitted.length_scale_
                         for d in curved_demos()])
    assert np.all(away.coefficient(samples) == 0.0)
    assert np.all(away.jacobian(samples) == 0.0)
    # Contraction points lie within the tube of the fitted samples or in the goal ball.
    rng = np.random.default_rng(3)
    tube = samples + fitted.tube_radius * rng.uniform(-1, 1, samples.shape) / np.sqrt(2)
    assert np.all(away.coefficient(tube) == 0.0)
    ball = rng.standard_normal((200, 2))
    ball *= GOAL_BALL_RADIUS * rng.uniform(0, 1, (200, 1)) / np.linalg.norm(ball, axis=1,
                                                                            keepdims=True)
    assert np.all(away.coefficient(ball) == 0.0)


def test_far_from_the_demonstrations_the_field_heads_home(fitted):
    rng = np.random.default_rng(4)
    direction = rng.standard_normal((200, 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    far = fitted.goal_ + 4.0 * fitted.length_scale_ * direction
    inward = np.einsum('nk,nk->n', fitted.path_field(far), far - fitted.goal_)
    assert np.all(inward < 0)
    # ... and the path Jacobian there includes the pull's (finite differences of path_field).
    h = 1e-4 * fitted.length_scale_
    x = far[:10]
    numeric = np.stack([(fitted.path_field(x + h * e) - fitted.path_field(x - h * e)) / (2 * h)
                        for e in np.eye(2)], axis=-1)
    assert np.abs(fitted.path_jacobian(x) - numeric).max() < 1e-5 * np.abs(numeric).max()


def test_where_the_pull_is_full_the_features_are_faded_out(fitted):
    # a = 1: the path field is the two pulls alone, so it has no equilibrium there.
    away = fitted.away_pull_
    assert away.fade
    rng = np.random.default_rng(6)
    z = rng.uniform(-4.0, 4.0, (400, 2))
    z = z[away.coefficient(z) == 1.0]
    assert len(z) > 100
    x = fitted.goal_ + z * fitted.length_scale_
    pulls = -(fitted.goal_pull_ + away.rate) * (x - fitted.goal_) / fitted.time_scale_
    assert np.allclose(fitted.path_field(x), pulls, rtol=1e-12, atol=0.0)


def test_the_fade_and_its_jacobian_match_finite_differences():
    pull, plain = line_pull(goal_radius=0.1), line_pull(goal_radius=0.1, fade=False)
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.5, 1.0, (300, 2))
    x = x[(pull.coefficient(x) > 0.0) & (pull.coefficient(x) < 1.0)]
    W = rng.standard_normal((2, 2))

    def features(y):                        # any smooth field stands for the features
        return np.sin(y @ W) + y ** 2

    def jac(y):
        c = np.cos(y @ W)
        return np.einsum('nb,ab->nba', c, W) + 2.0 * y[:, :, None] * np.eye(2)[None]

    a = pull.coefficient(x)[:, None]
    assert np.allclose(pull.modulate(x, features(x)), (1 - a) * features(x) + pull.term(x))
    assert np.allclose(plain.modulate(x, features(x)), features(x) + plain.term(x))
    h = 1e-6
    for p in (pull, plain):
        numeric = np.stack([(p.modulate(x + h * e, features(x + h * e))
                             - p.modulate(x - h * e, features(x - h * e))) / (2 * h)
                            for e in np.eye(2)], axis=-1)
        assert np.abs(p.modulated_jacobian(x, features(x), jac(x)) - numeric).max() < 1e-5


def test_model_file_keeps_it_and_older_files_have_none(fitted):
    again = ContractingVectorField.from_bytes(fitted.to_bytes())
    x = fitted.goal_ + np.random.default_rng(5).uniform(-3, 3, (300, 2)) * fitted.length_scale_
    assert np.array_equal(again(x), fitted(x))
    arrays, meta = model_file.decode(fitted.to_bytes())
    older = {k: v for k, v in arrays.items() if not k.startswith('away_')}
    old = ContractingVectorField.from_bytes(model_file.encode(older, meta))
    assert old.away_pull_.is_identity
    assert np.array_equal(old(fitted.goal_ + 0.01), fitted(fitted.goal_ + 0.01))   # near: same
    broken = dict(arrays, away_scalars=np.array([4.0, 0.6, 0.1, 0.0, 1.0]))         # near > far
    with pytest.raises(model_file.ModelFileError, match='away pull'):
        ContractingVectorField.from_bytes(model_file.encode(broken, meta))
    with pytest.raises(model_file.ModelFileError, match='away pull'):
        ContractingVectorField.from_bytes(model_file.encode(
            dict(arrays, away_scalars=np.append(arrays['away_scalars'][:4], 0.5)), meta))
    # Files written before the fade have four scalars: the pull is kept, without the fade.
    unfaded = ContractingVectorField.from_bytes(model_file.encode(
        dict(arrays, away_scalars=arrays['away_scalars'][:4]), meta))
    assert again.away_pull_.fade and not unfaded.away_pull_.fade
    z = x[fitted.away_pull_.coefficient((x - fitted.goal_) / fitted.length_scale_) > 0]
    difference = fitted.path_field(z) - unfaded.path_field(z)
    assert len(z) and np.abs(difference).max() > 0        # the fade changes the field there


def test_no_goal_pull_no_away_pull():
    field = ContractingVectorField(kernel='curl_free', bandwidth=0.3, regularization=1e-4,
                                   n_features=60, n_contraction_points=40, goal_pull=0.0,
                                   seed=0).fit(curved_demos())
    assert field.away_pull_.is_identity and field.fit_report_['away_pull'] is None


def test_unreached_tells_a_stall_from_a_start_that_gets_home():
    p = np.array([2.0, 0.0])

    def field(z):       # heads home, except within 0.5 of p: an attracting point there
        inside = np.linalg.norm(z - p, axis=1) < 0.5
        return np.where(inside[:, None], -(z - p), -z)

    starts = np.array([[2.2, 0.1], [1.8, -0.2], [-1.0, 1.0], [0.5, -1.0], [0.0, 0.0]])
    assert unreached(field, starts).tolist() == [True, True, False, False, False]
    # A rollout that blows up has not reached the goal either.
    assert unreached(lambda z: z * z, np.array([[1.0, 1.0]]), horizon=5.0).tolist() == [True]


def test_check_starts_cover_the_anchors_box_grown_a_little():
    anchors = np.random.default_rng(0).uniform([-2.0, 0.0, 1.0], [1.0, 1.0, 3.0], (500, 3))
    starts = check_starts(anchors, np.random.default_rng(1))
    lower, upper = anchors.min(0), anchors.max(0)
    pad = 0.15 * (upper - lower)
    assert starts.shape == (64, 3)
    assert np.all(starts >= lower - pad) and np.all(starts <= upper + pad)
    assert np.any(starts < lower, axis=0).all() and np.any(starts > upper, axis=0).all()
    assert np.array_equal(starts, check_starts(anchors, np.random.default_rng(1)))
    # Spread over the box, not along a line: every octant of it holds some.
    octant = ((starts - (lower + upper) / 2) > 0) @ np.array([1, 2, 4])
    assert set(octant.tolist()) == set(range(8))
    # A flat axis (a planar motion in 3-D) is padded as the widest: starts leave the plane.
    planar = anchors * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.3])
    off = check_starts(planar, np.random.default_rng(1))[:, 2] - 0.3
    assert np.abs(off).max() > 0.1 * 3.0 and np.abs(off).max() <= 0.15 * 3.0 + 1e-12


def test_fitted_rate_is_the_one_the_check_picks(fitted):
    report = fitted.fit_report_['away_pull']
    stalled = {float(r): k for r, k in report['stalled_by_rate'].items()}
    # The counts are the check's: its starts (seed 0's) rolled out again at each rate.
    pull = fitted.away_pull_
    starts = check_starts(pull.anchors, np.random.default_rng([0, 2]))
    for rate, count in stalled.items():
        field = ContractingVectorField.from_bytes(fitted.to_bytes())
        field.away_pull_ = pull.with_rate(rate)
        field._compile()
        scale = field.time_scale_ / field.length_scale_
        assert count == int(np.sum(unreached(lambda z: field.path_field(
            z * field.length_scale_ + field.goal_) * scale, starts)))
    assert list(stalled) == list(RATES[:len(stalled)])
    assert fitted.away_pull_.rate == report['rate']
    if report['stalled'] == 0:
        assert report['rate'] == max(stalled) and all(k > 0 for r, k in stalled.items()
                                                      if r < report['rate'])
    else:       # no rate clears the check: the one that leaves the fewest
        assert len(stalled) == len(RATES) and report['stalled'] == min(stalled.values())
        assert report['rate'] == min(r for r, k in stalled.items() if k == report['stalled'])


@pytest.mark.slow
def test_snake_gets_a_stronger_pull_and_every_grid_start_reaches_the_goal():
    # Snake's fit cancels the weakest pull somewhere in the check's box (a spurious equilibrium
    # off the samples, where the pull is partial); the check finds it and the next rate removes
    # it. (The full LMIs' fit: the default's, across the path only, needs no stronger pull.)
    demos = load_lasa('Snake')
    field = ContractingVectorField(contraction='full').fit(demos[:4])
    report = field.fit_report_['away_pull']
    assert report['stalled_by_rate'][f'{RATES[0]:g}'] > 0 and report['stalled'] == 0
    assert ContractingVectorField.from_bytes(field.to_bytes()).away_pull_.rate == RATES[1]
    horizon = HORIZON_FACTOR * float(np.mean([d.duration for d in demos]))
    system = FieldSystem(field)
    reached = [system.simulate(s, horizon, goal=field.goal_, goal_radius=1.0).reached
               for s in grid_starts(demos, 4)]
    assert reached == [True] * 16


@pytest.mark.slow
def test_no_spurious_equilibrium_where_the_pull_is_full_stops_an_unseen_start():
    # Multi_Models_3's test demonstrations start where no training demonstration goes. At this
    # seed the unfaded features balanced both pulls where the pull is nearly full, outside the
    # box the rate check covers, and stopped the test starts there (docs/learning.md).
    demos = load_lasa('Multi_Models_3')
    field = ContractingVectorField(seed=2).fit(demos[:4])
    horizon = HORIZON_FACTOR * float(np.mean([d.duration for d in demos[:4]]))
    system = FieldSystem(field)
    reached = [system.simulate(d.positions[0], horizon, goal=field.goal_,
                               goal_radius=1.0).reached for d in demos]
    assert reached == [True] * 7


def test_the_summary_says_when_the_field_alone_stops_check_starts(fitted):
    # BendedLine at seed 0: no rate clears its check (a spurious equilibrium off the
    # demonstrations), which cvf train and a retrain answer then say in their summary line.
    field = ContractingVectorField(seed=0).fit(load_lasa('BendedLine')[:4])
    report = field.fit_report_['away_pull']
    assert report['stalled'] > 0
    assert (f'the field alone stops {report["stalled"]} of {report["check_starts"]} starts'
            in field.summary())
    # Said again from the model file (the policy node and the trainer's status read it so).
    assert ContractingVectorField.from_bytes(field.to_bytes()).summary() == field.summary()
    assert fitted.fit_report_['away_pull']['stalled'] == 0
    assert 'the field alone stops' not in fitted.summary()
