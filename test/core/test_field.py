"""The estimator: vanishing at the goal, contraction, gradient flow, persistence, bad input."""

import dataclasses
import io
import json

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField, Demonstration
from cvf_ros.learning.cone_program import SolverError
from cvf_ros.learning.model_file import largest_model_bytes, MAX_EXPANDED_BYTES, ModelFileError
from cvf_ros.learning.selection import choose_kernel, clearly_lower
from cvf_ros.learning.speed_profile import MAX_CENTRES
import numpy as np
import pytest

FIXED = {'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 80,
         'n_contraction_points': 60}


@pytest.fixture(scope='module', params=['curl_free', 'gaussian_separable'])
def fitted(request):
    demos = curved_demos()
    return ContractingVectorField(kernel=request.param, tau=0.5, **FIXED).fit(demos), demos


def test_fit_returns_self_and_reports(fitted):
    field, demos = fitted
    assert isinstance(field, ContractingVectorField)
    report = field.fit_report_
    assert report['solver_status'] in ('solved', 'solved_inaccurate')
    assert report['n_demonstrations'] == 3 and report['n_samples'] == 600
    assert field.omega_.shape[1] == 2 and field.theta_.ndim == 1
    assert 'status solved' in field.summary()


def test_field_is_exactly_zero_at_the_goal(fitted):
    field, demos = fitted
    assert np.linalg.norm(field(field.goal_)) < 1e-9
    moved = field.with_goal(field.goal_ + np.array([3.0, -2.0]))
    assert np.linalg.norm(moved(moved.goal_)) < 1e-9
    # A moved goal translates the field.
    x = np.array([0.4, 0.2])
    np.testing.assert_allclose(moved(x + [3.0, -2.0]), field(x), atol=1e-12)


def test_contraction_holds_at_the_constraint_points(fitted):
    field, _ = fitted
    # The LMI is imposed on the normalised field; the reported eigenvalue is in those units.
    assert field.fit_report_['max_constraint_eigenvalue'] <= -field.tau_ + 1e-2
    assert field.fit_report_['max_slack'] < 1e-2


def test_batch_and_single_evaluation_agree_and_jacobian_is_exact(fitted):
    field, demos = fitted
    X = demos[0].positions[::20]
    V = field(X)
    assert V.shape == X.shape
    np.testing.assert_allclose(V[3], field(X[3]))
    J = field.jacobian(X)
    assert J.shape == (len(X), 2, 2)
    eps = 1e-6
    for b in range(2):
        step = np.zeros(2)
        step[b] = eps
        numeric = (field(X + step) - field(X - step)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, b], numeric, atol=1e-6)


def test_curl_free_field_is_minus_gradient_of_its_potential():
    demos = curved_demos(n_dims=3, seed=2)
    field = ContractingVectorField(kernel='curl_free', tau=0.5, **FIXED).fit(demos)
    rng = np.random.default_rng(0)
    # Off the demonstrations (the away pull acts) and on them (it does not).
    X = np.vstack([rng.normal(scale=0.5, size=(10, 3)), demos[0].positions[::25]])
    eps = 1e-6
    grad = np.stack([(field.potential(X + eps * e) - field.potential(X - eps * e)) / (2 * eps)
                     for e in np.eye(3)], axis=1)
    # The path field is the gradient flow where the away pull does not act; where it does, the
    # features' part of the flow (-grad V less the goal pull's) is faded by 1 - a and the pull
    # added. The served field f = s g moves along it.
    z = (X - field.goal_) / field.length_scale_
    a = field.away_pull_.coefficient(z)[:, None]
    away = field.away_pull_.term(z) * (field.length_scale_ / field.time_scale_)
    assert np.any(away != 0) and np.all(away[10:] == 0) and np.all(a[10:] == 0)
    features = -grad + (field.goal_pull_ / field.time_scale_) * (X - field.goal_)
    np.testing.assert_allclose(field.path_field(X), -grad - a * features + away, atol=1e-6)
    np.testing.assert_allclose(field(X), field.speed_ratio(X)[:, None] * field.path_field(X),
                               atol=1e-12)
    assert abs(field.potential(field.goal_)) < 1e-12
    J = field.path_jacobian(X[10:])             # a gradient's: symmetric where a = 0
    np.testing.assert_allclose(J, J.transpose(0, 2, 1), atol=1e-12)


def test_potential_refused_for_separable_kernel():
    field = ContractingVectorField(kernel='gaussian_separable', **FIXED).fit(curved_demos())
    with pytest.raises(ValueError, match='curl_free'):
        field.potential(np.zeros(2))


@pytest.mark.parametrize('points,rtol', [(0, 1e-9), (60, 1e-3)])
def test_units_do_not_matter(points, rtol):
    # Exact for the closed-form fit; up to the solver's tolerance with the cone program (at the
    # default 1e-4 the two solves of the averaged demonstrations differ by up to 2%).
    settings = dict(FIXED, n_contraction_points=points, solver_eps=1e-6)
    mm = ContractingVectorField(kernel='curl_free', **settings).fit(curved_demos(scale=1000.0))
    m = ContractingVectorField(kernel='curl_free', **settings).fit(curved_demos(scale=1.0))
    x = np.array([0.5, 0.3])
    np.testing.assert_allclose(mm(1000.0 * x) / 1000.0, m(x), rtol=rtol)


def test_save_load_and_bytes_round_trip_bit_for_bit(fitted, tmp_path):
    field, demos = fitted
    field.annotations['dims'] = ['x', 'y']
    path = tmp_path / 'model.npz'
    field.save(str(path))
    loaded = ContractingVectorField.load(str(path))
    blob = field.to_bytes()
    again = ContractingVectorField.from_bytes(blob)
    X = demos[1].positions
    for other in (loaded, again):
        assert np.array_equal(other(X), field(X))
        assert np.array_equal(other.jacobian(X), field.jacobian(X))
        assert np.array_equal(other.theta_, field.theta_)
        assert other.annotations == {'dims': ['x', 'y']}
        assert other.kernel_ == field.kernel_
    assert again.to_bytes() == blob
    # Readable with numpy alone and without pickle.
    with np.load(str(path), allow_pickle=False) as archive:
        assert int(archive['format_version']) == 1


def test_corrupt_truncated_and_foreign_model_files_are_refused(fitted, tmp_path):
    field, _ = fitted
    blob = field.to_bytes()
    for bad, match in [(b'', 'empty'), (blob[: len(blob) // 2], 'corrupt|truncated'),
                       (b'not a zip at all' * 10, 'corrupt|truncated'),
                       (bytes(reversed(blob)), 'corrupt|truncated')]:
        with pytest.raises(ModelFileError, match=match):
            ContractingVectorField.from_bytes(bad)
    buffer = io.BytesIO()
    with np.load(io.BytesIO(blob), allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays['format_version'] = np.int64(99)
    np.savez(buffer, **arrays)
    with pytest.raises(ModelFileError, match='version 99'):
        ContractingVectorField.from_bytes(buffer.getvalue())
    # int() would read 1.5 as version 1.
    for version in (np.float64(1.5), np.array('1'), np.array([1])):
        buffer = io.BytesIO()
        np.savez(buffer, **{**arrays, 'format_version': version})
        with pytest.raises(ModelFileError, match='not an integer'):
            ContractingVectorField.from_bytes(buffer.getvalue())
    # Scales that are finite numbers only in JSON's sense: an infinite time scale is a field
    # that is zero everywhere.
    for key in ('time_scale', 'length_scale'):
        metadata = json.loads(str(arrays['metadata']))
        metadata[key] = float('inf')
        buffer = io.BytesIO()
        np.savez(buffer, **{**arrays, 'format_version': np.int64(1),
                            'metadata': np.array(json.dumps(metadata))})
        with pytest.raises(ModelFileError, match='inconsistent'):
            ContractingVectorField.from_bytes(buffer.getvalue())
    for dims in (5, 'xyz', [1, 2]):
        metadata = json.loads(str(arrays['metadata']))
        metadata['annotations'] = {'dims': dims}
        buffer = io.BytesIO()
        np.savez(buffer, **{**arrays, 'format_version': np.int64(1),
                            'metadata': np.array(json.dumps(metadata))})
        with pytest.raises(ModelFileError, match='not a list of axis names'):
            ContractingVectorField.from_bytes(buffer.getvalue())
    with pytest.raises(ModelFileError, match='no model file'):
        ContractingVectorField.load(str(tmp_path / 'missing.npz'))


def test_a_model_blob_that_would_expand_beyond_the_cap_is_refused(fitted):
    field, _ = fitted
    with np.load(io.BytesIO(field.to_bytes()), allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files}
    arrays['theta'] = np.zeros(MAX_EXPANDED_BYTES // 8 + 1)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    bomb = buffer.getvalue()
    assert len(bomb) < 1e6                 # 64 MB of zeros deflate to well under 1 MB
    with pytest.raises(ModelFileError, match='would expand to .* refused'):
        ContractingVectorField.from_bytes(bomb)
    # A compressed file of normal size is still read.
    arrays['theta'] = field.theta_
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    again = ContractingVectorField.from_bytes(buffer.getvalue())
    assert np.array_equal(again(field.goal_ + 0.1), field(field.goal_ + 0.1))


def test_the_size_bound_holds_for_a_model_with_a_full_speed_profile(fitted):
    # largest_model_bytes sizes the policy's max_model_bytes: a model with the most speed
    # profile samples (centres, tangents) and its certified region must fit under it.
    field, _ = fitted
    rng = np.random.default_rng(4)
    centres = rng.normal(size=(MAX_CENTRES, 2))
    tangents = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    full = dataclasses.replace(field.speed_profile_, centres=centres, tangents=tangents,
                               ratios=rng.uniform(0.1, 1.0, MAX_CENTRES))
    big = ContractingVectorField.from_bytes(field.to_bytes())
    big.speed_profile_ = full
    size = len(big.to_bytes())
    bound = largest_model_bytes(2, field.omega_.shape[0], len(field.region_.radii))
    assert size <= bound
    again = ContractingVectorField.from_bytes(big.to_bytes())
    assert np.array_equal(again.speed_profile_.tangents, tangents)


def test_plain_regression_has_no_constraints():
    field = ContractingVectorField(kernel='curl_free', **dict(FIXED, n_contraction_points=0))
    field.fit(curved_demos())
    assert field.fit_report_['solver_status'] == 'closed_form'
    assert np.linalg.norm(field(field.goal_)) < 1e-9


def test_hyperparameters_are_selected_when_not_given():
    field = ContractingVectorField(n_features=60, n_contraction_points=40).fit(curved_demos())
    selection = field.fit_report_['selection']
    scores = selection['velocity_cv']
    assert {s['kernel'] for s in scores} == {'curl_free', 'gaussian_separable'}
    screen = selection['rollout_scores']
    assert len(screen) == 2 * 4                       # both kernels x 4 bandwidths
    # The chosen bandwidth has the lowest rollout error of its kernel in stage 2, and each
    # lambda there was the best held-out velocity error of its kernel and bandwidth.
    best = min((s for s in screen if s['kernel'] == field.kernel_),
               key=lambda s: s['trajectory_error'])
    assert (field.bandwidth_, field.regularization_) == (best['bandwidth'],
                                                         best['regularization'])
    assert (field.kernel_, selection['kernel_chosen_by']) == choose_kernel(kernel_bests(screen))
    for row in screen:
        same = [s for s in scores
                if (s['kernel'], s['bandwidth']) == (row['kernel'], row['bandwidth'])]
        assert row['velocity_error'] == min(s['velocity_error'] for s in same)
        assert len(row['per_demo']) == 3 and np.isclose(np.mean(row['per_demo']),
                                                        row['trajectory_error'])


KERNEL_TIE = 'velocity error (rollouts tied within one standard error)'


def kernel_bests(screen):
    """Each kernel's best stage-2 row, with the kernel's best stage-1 velocity error."""
    best = {}
    for row in screen:
        k = row['kernel']
        if k not in best or row['trajectory_error'] < best[k]['trajectory_error']:
            best[k] = row
    return {k: dict(r, velocity_error=min(s['velocity_error'] for s in screen
                                          if s['kernel'] == k)) for k, r in best.items()}


def test_the_chosen_kernels_own_best_fit_is_kept_when_it_loses_on_rollouts(monkeypatch):
    import cvf_ros.learning.selection as selection_module

    # Force the tie branch's outcome: the kernel with the higher rollout error is chosen.
    def worse(best):
        return max(best, key=lambda k: best[k]['trajectory_error']), KERNEL_TIE

    monkeypatch.setattr(selection_module, 'choose_kernel', worse)
    field = ContractingVectorField(n_features=60, n_contraction_points=40).fit(curved_demos())
    screen = field.fit_report_['selection']['rollout_scores']
    chosen = worse(kernel_bests(screen))[0]
    own = min((s for s in screen if s['kernel'] == chosen), key=lambda s: s['trajectory_error'])
    assert (field.kernel_, field.bandwidth_) == (chosen, own['bandwidth'])
    assert field.fit_report_['kernel'] == chosen        # the kept fit is that kernel's
    # The kept fit is the one stage 2 scored: a fresh fit with its settings gives the same
    # field.
    again = ContractingVectorField(n_features=60, n_contraction_points=40, kernel=chosen,
                                   bandwidth=own['bandwidth'],
                                   regularization=own['regularization']).fit(curved_demos())
    x = field.goal_ + np.array([0.3, -0.2])
    assert np.allclose(field(x), again(x), rtol=1e-6, atol=1e-9)


def kernel_row(per_demo, velocity_error):
    return {'per_demo': per_demo, 'trajectory_error': float(np.mean(per_demo)),
            'velocity_error': velocity_error}


@pytest.mark.parametrize('cf,gs,chosen,reason', [
    # a difference larger than its standard error: the lower rollout error wins
    (kernel_row([1.0, 1.1, 0.9, 1.0], 0.2), kernel_row([2.0, 2.2, 1.9, 2.1], 0.1),
     'curl_free', 'rollouts'),
    # lower on average but within one standard error (LASA CShape's case): velocity decides
    (kernel_row([1.0, 1.6, 0.5, 1.1], 0.2), kernel_row([1.3, 1.0, 1.2, 1.0], 0.1),
     'gaussian_separable', KERNEL_TIE),
    (kernel_row([1.0, 1.6, 0.5, 1.1], 0.1), kernel_row([1.3, 1.0, 1.2, 1.0], 0.2),
     'curl_free', KERNEL_TIE),
    # one demonstration: no standard error, rollouts decide; a failed fit (inf) loses
    (kernel_row([1.0], 0.2), kernel_row([1.1], 0.1), 'curl_free', 'rollouts'),
    (kernel_row([np.inf] * 4, 0.1), kernel_row([3.0] * 4, 0.2), 'gaussian_separable',
     'rollouts'),
])
def test_the_kernel_is_chosen_by_rollouts_unless_they_tie(cf, gs, chosen, reason):
    assert choose_kernel({'curl_free': cf, 'gaussian_separable': gs}) == (chosen, reason)
    assert choose_kernel({'curl_free': cf}) == ('curl_free', 'the only kernel')
    # A third candidate clearly worse on rollouts cannot win the tie-break on velocity.
    third = kernel_row([50.0, 60.0, 55.0, 52.0][:len(cf['per_demo'])], 0.0)
    assert choose_kernel({'curl_free': cf, 'gaussian_separable': gs, 'other': third}) == (
        chosen, reason)


def test_nan_or_every_failure_never_wins_the_kernel_choice():
    nan = {'per_demo': [np.nan] * 4, 'trajectory_error': np.nan, 'velocity_error': 0.0}
    good = kernel_row([1.0, 1.1, 0.9, 1.0], 0.5)
    assert choose_kernel({'curl_free': nan, 'gaussian_separable': good}) == (
        'gaussian_separable', 'rollouts')
    failed = kernel_row([np.inf] * 4, 0.1)
    assert choose_kernel({'curl_free': failed, 'gaussian_separable': failed})[1] == (
        'no candidate succeeded')


def test_a_failed_candidate_loses_and_the_winners_fit_is_kept(monkeypatch):
    import cvf_ros.learning.field as field_module

    real, calls = field_module.fit_normalised, []

    def failed(fit):
        return dict(fit, result=dataclasses.replace(fit['result'], status='infeasible'))

    def flaky(data, eq, points, kernel, n_features, bandwidth, *args, **kwargs):
        calls.append((kernel, bandwidth))
        fit = real(data, eq, points, kernel, n_features, bandwidth, *args, **kwargs)
        return failed(fit) if (kernel, bandwidth) == ('gaussian_separable', 0.1) else fit

    monkeypatch.setattr(field_module, 'fit_normalised', flaky)
    # One variant (speed profile on): 'auto' would run the selection once per variant.
    field = ContractingVectorField(n_features=60, n_contraction_points=40,
                                   speed_profile=True).fit(curved_demos())
    scores = {(s['kernel'], s['bandwidth']): s['trajectory_error']
              for s in field.fit_report_['selection']['rollout_scores']}
    assert scores[('gaussian_separable', 0.1)] == float('inf')
    assert len(calls) == 8                  # each candidate fitted once: the winner's is kept
    assert (field.kernel_, field.bandwidth_) != ('gaussian_separable', 0.1)
    screen = field.fit_report_['selection']['rollout_scores']
    assert field.kernel_ == choose_kernel(kernel_bests(screen))[0]
    assert field.bandwidth_ == min((b for k, b in scores if k == field.kernel_),
                                   key=lambda b: scores[(field.kernel_, b)])
    # Every candidate failing is the solver's error, not a silent fit.
    monkeypatch.setattr(field_module, 'fit_normalised',
                        lambda *args, **kwargs: failed(real(*args, **kwargs)))
    with pytest.raises(SolverError, match='status infeasible'):
        ContractingVectorField(n_features=60, n_contraction_points=40,
                               speed_profile=True).fit(curved_demos())


def demo(pos, t):
    return Demonstration(np.asarray(pos, dtype=float), np.asarray(t, dtype=float))


GOOD = curved_demos(n_demos=1)[0]


@pytest.mark.parametrize('demos,match', [
    ([], 'no demonstrations'),
    ([demo([[0, 0], [1, 1]], [0, 1])], 'demonstration 0: has 2 samples'),
    ([GOOD, demo([[0, 0], [np.nan, 1], [2, 2]], [0, 1, 2])],
     'demonstration 1, sample 1: position is not finite'),
    ([demo([[0, 0], [1, np.inf], [2, 2]], [0, 1, 2])], 'sample 1: position is not finite'),
    ([demo([[0, 0], [1, 1], [2, 2]], [0, 1, 1])], 'sample 2: timestamps must be strictly'),
    ([demo([[0, 0], [1, 1], [2, 2]], [0, 2, 1])], 'sample 2: timestamps must be strictly'),
    ([GOOD, demo(np.ones((5, 3)), np.arange(5))], 'demonstration 1: has 3 dimensions'),
    ([demo(np.ones((5, 2)), np.arange(4))], '5 positions but 4 timestamps'),
    ([(np.ones((5, 2)), [0, 1, 2, 3, np.nan])], 'sample 4: timestamp is not finite'),
    (['text'], 'expected a Demonstration'),
])
def test_bad_demonstrations_raise_clear_errors(demos, match):
    with pytest.raises(ValueError, match=match):
        ContractingVectorField(**FIXED).fit(demos)


def test_bad_settings_and_goal_raise_clear_errors():
    with pytest.raises(ValueError, match='bandwidth must be > 0'):
        ContractingVectorField(bandwidth=0.0).fit([GOOD])
    with pytest.raises(ValueError, match='bandwidth must be > 0'):
        ContractingVectorField(bandwidth=-1.0).fit([GOOD])
    with pytest.raises(ValueError, match='goal has dimension 3'):
        ContractingVectorField(**FIXED).fit([GOOD], goal=[0, 0, 0])
    with pytest.raises(ValueError, match=r'equilibria have shape \(1, 3\)'):
        ContractingVectorField(**FIXED).fit([GOOD], equilibria=[[0, 0, 0]])
    with pytest.raises(ValueError, match='kernel must be one of'):
        ContractingVectorField(kernel='poly').fit([GOOD])
    with pytest.raises(ValueError, match='do not move'):
        ContractingVectorField(**FIXED).fit([demo(np.zeros((4, 2)), np.arange(4))])


def test_state_of_wrong_shape_is_refused(fitted):
    field, _ = fitted
    with pytest.raises(ValueError, match=r'states must have shape \(2,\)'):
        field(np.zeros(3))


def test_a_random_seed_is_drawn_once_per_fit_and_reproduces_the_model():
    demos = curved_demos(seed=4)
    first = ContractingVectorField(kernel='auto', seed=None, n_features=60,
                                   n_contraction_points=40).fit(demos)
    second = ContractingVectorField(kernel='auto', seed=None, n_features=60,
                                    n_contraction_points=40).fit(demos)
    assert first.seed_ != second.seed_
    again = ContractingVectorField(**dict(first.get_params(), seed=first.seed_)).fit(demos)
    assert (again.kernel_, again.bandwidth_, again.regularization_) == (
        first.kernel_, first.bandwidth_, first.regularization_)
    np.testing.assert_array_equal(again.omega_, first.omega_)
    np.testing.assert_array_equal(again.theta_, first.theta_)
    assert ContractingVectorField.from_bytes(first.to_bytes()).seed_ == first.seed_


@pytest.mark.parametrize('seed', [-1, 1.5, True, 'zero'])
def test_bad_seeds_are_refused(seed):
    with pytest.raises(ValueError, match='seed'):
        ContractingVectorField(seed=seed).fit(curved_demos())


def test_clearly_lower_needs_a_paired_difference_beyond_one_standard_error():
    base = np.array([0.20, 0.25, 0.30, 0.22])
    assert clearly_lower(base - 0.02, base)
    # Lower on average, but by less than the spread of the differences.
    assert not clearly_lower(base + np.array([-0.10, 0.08, -0.06, 0.05]), base)
    assert not clearly_lower(base, base)
    # Nothing to compare the noise with: the mean decides (the caller's).
    assert clearly_lower([0.1], [0.2])
    assert clearly_lower(base, np.append(base[:3], np.inf))


def test_auto_speed_profile_is_dropped_only_for_rollouts_clearly_closer_without_it():
    demos = curved_demos(seed=5)
    field = ContractingVectorField(n_features=60, n_contraction_points=40).fit(demos)
    choice = field.fit_report_['speed_profile']
    dropped = (choice['rollout_error_without'] < choice['rollout_error_with']
               and clearly_lower(choice['per_demo_without'], choice['per_demo_with']))
    assert choice['used'] == (not dropped)
    assert choice['rollout_error_with'] == pytest.approx(np.mean(choice['per_demo_with']))
    assert choice['used'] == (not field.speed_profile_.is_identity)
    # Each variant alone gives the same field as the one 'auto' kept.
    alone = ContractingVectorField(n_features=60, n_contraction_points=40,
                                   speed_profile=choice['used']).fit(demos)
    np.testing.assert_array_equal(alone.theta_, field.theta_)
    assert alone.fit_report_['speed_profile'] is None
