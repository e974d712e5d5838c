"""Stage 2 also scores rollouts from starts displaced off the demonstrations."""

from core_helpers import normalised_curves
from cvf_ros.learning import selection
from cvf_ros.learning.fitting import fit_normalised
import numpy as np
import pytest


@pytest.mark.parametrize('n_dims, per_demo', [(2, 2), (3, 4), (5, 8)])
def test_displaced_starts_lie_across_the_initial_direction(n_dims, per_demo):
    data = normalised_curves(n_dims)
    starts, owner = selection.perturbed_starts(data)
    assert len(starts) == per_demo * data.n_demos * len(selection.PERTURBATIONS)
    for start, k in zip(starts, owner):
        positions = data.positions[data.demo_slices[k]]
        offset = start - positions[0]
        assert np.linalg.norm(offset) == pytest.approx(selection.PERTURBATIONS[0])
        heading = positions[10] - positions[0]
        assert abs(offset @ heading) < 0.05 * np.linalg.norm(offset) * np.linalg.norm(heading)
    # Deterministic: the same starts every time.
    np.testing.assert_array_equal(selection.perturbed_starts(data)[0], starts)


def _fitted_curves() -> tuple:
    """Return the 2-D curves' normalised data and a small contracting fit of them."""
    data = normalised_curves(2)
    points = data.contraction_points(60, np.random.default_rng(0))
    fit = fit_normalised(data, np.zeros((1, 2)), points, 'gaussian_separable', 80, 0.3, 1e-4,
                         0.5, 0, pull=2.0)
    return data, fit


def test_a_field_that_leaves_the_path_scores_worse_than_one_that_rejoins_it():
    data, fit = _fitted_curves()
    good = selection.perturbed_errors(fit, 'gaussian_separable', data)
    still = dict(fit, theta=np.zeros_like(fit['theta']), pull=0.0)        # g = 0: stays put
    away = dict(still, pull=-1.0)                                           # g = x: diverges
    idle = selection.perturbed_errors(still, 'gaussian_separable', data)
    gone = selection.perturbed_errors(away, 'gaussian_separable', data)
    assert np.all(np.isfinite(good)) and np.all(good < 0.3)
    # Staying at a displaced start: its offset from the path plus its distance to the goal.
    assert np.all(idle > 0.9) and np.all(good < idle)
    assert np.all(gone > idle)


def _one_rollout_error(field, start, positions, times) -> float:
    """One demonstration's rollout on its own, as stage 2 scored it before the batching."""
    from scipy.integrate import solve_ivp
    sol = solve_ivp(lambda _, x: field(x), (times[0], times[-1]), start, t_eval=times,
                    rtol=1e-6, atol=1e-9)
    return float(np.mean(np.linalg.norm(sol.y.T - positions, axis=1)))


@pytest.mark.parametrize('n_dims', [2, 3])
def test_the_starts_rolled_out_at_once_score_as_each_one_alone(n_dims):
    data = normalised_curves(n_dims)
    eq = np.zeros((1, n_dims))
    points = data.contraction_points(60, np.random.default_rng(0))
    fit = fit_normalised(data, eq, points, 'gaussian_separable', 80, 0.3, 1e-4, 0.5, 0,
                         pull=2.0)
    field = selection.normalised_field(fit, 'gaussian_separable')
    # Demonstrations of different durations: the shorter ones are read off the joint solution.
    data.times = [t * (1.0 + 0.2 * k) for k, t in enumerate(data.times)]
    alone = np.array([_one_rollout_error(field, data.positions[p.start], data.positions[p], t)
                      for p, t in zip(data.demo_slices, data.times)])
    together = selection.rollout_errors_from_starts(field, data)
    assert np.all(alone > 1e-3)
    np.testing.assert_allclose(together, alone, rtol=1e-3)


def test_a_rollout_that_fails_scores_inf_only_where_it_had_not_ended():
    data = normalised_curves(2)
    starts = np.array([data.positions[p.start] for p in data.demo_slices])
    # x' = |x| x leaves every start to infinity at t = 1 / |x0|: the joint solve fails at the
    # earliest of those, after the first demonstration's end and before the others'.
    blow_up = 1.0 / np.max(np.linalg.norm(starts, axis=1))
    data.times = [np.linspace(0.0, (0.5 if k == 0 else 3.0) * blow_up, len(t))
                  for k, t in enumerate(data.times)]
    with np.errstate(over='ignore', invalid='ignore'):
        errors = selection.rollout_errors_from_starts(
            lambda x: np.linalg.norm(x, axis=-1, keepdims=True) * x, data)
    assert np.isfinite(errors[0]) and errors[0] > 0
    assert np.all(np.isinf(errors[1:]))
