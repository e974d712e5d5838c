"""Tests of the cone program: factored Jacobians, Clarabel (full and lazy LMIs) against SCS."""

from cvf_ros.learning.cone_program import (ContractionProblem, is_solved, LowRankJacobians,
                                           solve_clarabel, solve_cvxpy, solve_scs)
from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
import numpy as np
import pytest


def make_problem(n, D=40, m=30, seed=0, slack_penalty=10.0, factored=False, tau=0.1):
    """Return a small fit of a random smooth field, in the form fit_normalised builds."""
    rng = np.random.default_rng(seed)
    omega, phase = sample_frequencies(n, D, 0.5, seed)
    fmap = RandomFeatureMap('curl_free', omega, phase)
    basis = fmap.equilibrium_basis(np.zeros((1, n)))
    x = rng.uniform(-1.0, 1.0, (200, n))
    y = np.sin(2.0 * x) + 0.5 * x[:, ::-1]               # not a gradient flow, not contracting
    G, h, yy = fmap.normal_equations(x, y)
    quadratic = basis.T @ G @ basis / yy + 1e-4 * np.eye(basis.shape[1])
    linear = -2.0 * basis.T @ h / yy
    points = rng.uniform(-1.0, 1.0, (m, n))
    tensor = np.einsum('mabp,pr->mabr', fmap.jacobian_design(points), basis)
    factors = LowRankJacobians(fmap.scale * np.cos(points @ omega.T + phase), omega, basis)
    return ContractionProblem(quadratic, linear, None if factored else tensor, tau,
                              slack_penalty, factors if factored else None), tensor


def objective(problem, result):
    q = result.q
    value = q @ problem.quadratic @ q + problem.linear @ q
    if problem.slack_penalty > 0:
        value += problem.slack_penalty / problem.n_points * result.slack.sum()
    return value


def max_excess(problem, result):
    """Largest eigenvalue of Sym J - (s - tau) I over the points (<= 0: all LMIs hold)."""
    eig = np.linalg.eigvalsh(problem.jacobians_at(result.q)).max(axis=1)
    slack = result.slack if result.slack.size else np.zeros(problem.n_points)
    return float(np.max(eig - slack + problem.tau))


@pytest.mark.parametrize('n', [2, 3, 5])
def test_low_rank_jacobians_equal_the_tensor(n):
    dense, tensor = make_problem(n)
    factored, _ = make_problem(n, factored=True)
    rng = np.random.default_rng(1)
    q = rng.standard_normal(dense.n_params)
    assert factored.n_points == dense.n_points and factored.n_dims == n
    np.testing.assert_allclose(factored.jacobians_at(q), dense.jacobians_at(q), rtol=1e-10,
                               atol=1e-10)
    np.testing.assert_allclose(factored.jacobian_tensor(), tensor, rtol=1e-10, atol=1e-12)
    idx = np.array([0, 3, 7])
    bases = np.stack([np.linalg.qr(rng.standard_normal((n, 2)))[0] for _ in idx])
    fresh, _ = make_problem(n, factored=True)
    np.testing.assert_allclose(fresh.restricted_jacobians(idx, bases),
                               dense.restricted_jacobians(idx, bases), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize('n', [1, 2, 3, 4])
def test_clarabel_matches_scs(n):
    problem, _ = make_problem(n)
    scs_result = solve_scs(problem, eps=1e-7, max_iters=100000)
    result = solve_clarabel(problem, eps=1e-7, active_set=False)
    assert result.status == 'solved' and scs_result.status == 'solved'
    assert max_excess(problem, result) <= 1e-6
    assert objective(problem, result) == pytest.approx(objective(problem, scs_result),
                                                       rel=1e-4, abs=1e-6)
    # The constraints bind: the unconstrained optimum violates them.
    free = np.linalg.solve(problem.quadratic, -0.5 * problem.linear)
    assert np.linalg.eigvalsh(problem.jacobians_at(free)).max() > 0


@pytest.mark.parametrize('n', [2, 3, 6])
def test_lazy_lmis_reach_the_full_optimum(n):
    problem, _ = make_problem(n, factored=True)
    full = solve_clarabel(problem, eps=1e-6, active_set=False)
    lazy = solve_clarabel(problem, eps=1e-6, active_set=True)
    assert lazy.status == 'solved' and lazy.rounds >= 1
    assert max_excess(problem, lazy) <= 1e-6
    assert objective(problem, lazy) == pytest.approx(objective(problem, full), rel=1e-5,
                                                     abs=1e-7)
    assert lazy.cone_rows <= full.cone_rows


def test_hard_constraints():
    problem, _ = make_problem(3, slack_penalty=0.0, tau=0.05)
    result = solve_clarabel(problem, eps=1e-7, active_set=False)
    assert result.status == 'solved' and result.slack.max() == 0.0
    assert max_excess(problem, result) <= 1e-6
    lazy = solve_clarabel(problem, eps=1e-7, active_set=True)
    assert max_excess(problem, lazy) <= 1e-6
    assert objective(problem, lazy) == pytest.approx(objective(problem, result), rel=1e-5)


def test_an_infeasible_program_is_a_status_from_every_solver():
    # Hard constraints a 4-feature field cannot meet: each solver answers with its status
    # (the estimator raises SolverError from it; selection lets that candidate lose).
    problem, _ = make_problem(2, D=4, slack_penalty=0.0, tau=5.0)
    for solve in (solve_scs, solve_clarabel, solve_cvxpy):
        result = solve(problem)
        assert not is_solved(result.status), (solve.__name__, result.status)
        assert result.q.shape == (problem.n_params,)


def test_no_points_is_the_closed_form():
    problem, _ = make_problem(2, m=0)
    result = solve_clarabel(problem)
    np.testing.assert_allclose(result.q, np.linalg.solve(problem.quadratic,
                                                         -0.5 * problem.linear))


@pytest.mark.parametrize('n,tau', [(1, 0.1), (2, 0.1), (2, 3.0), (3, 3.0)])
def test_scs_fast_path_and_fallback_match_clarabel(n, tau):
    # tau = 0.1: the program without slacks is solved and certified (zero slacks); tau = 3:
    # the slacks are needed, so the program with slacks is solved as well.
    problem, _ = make_problem(n, tau=tau)
    result = solve_scs(problem, eps=1e-6, max_iters=100000)
    reference = solve_clarabel(problem, eps=1e-8, active_set=False)
    assert result.status == 'solved'
    assert max_excess(problem, result) <= 1e-5
    assert (result.slack.max() > 1e-3) == (reference.slack.max() > 1e-3)
    assert objective(problem, result) == pytest.approx(objective(problem, reference), rel=1e-5)
    again = solve_scs(problem, eps=1e-6, max_iters=100000, warm=result.warm)
    assert again.status == 'solved' and again.iterations <= result.iterations
    assert objective(problem, again) == pytest.approx(objective(problem, reference), rel=1e-5)


@pytest.mark.parametrize('kernel,n', [('curl_free', 3), ('gaussian_separable', 3),
                                      ('curl_free', 12)])
def test_the_interior_point_method_solves_the_program_clarabel_solves(kernel, n):
    """solve_ipm: Clarabel's optimum, and every LMI with its slack holds exactly."""
    from cvf_ros.learning import fitting
    from cvf_ros.learning.cone_program import solve_clarabel, solve_ipm
    from cvf_ros.learning.demonstrations import Demonstration

    rng = np.random.default_rng(1)
    basis, _ = np.linalg.qr(rng.standard_normal((n, 2)))
    t = np.linspace(0.0, 1.0, 60)
    curve = np.stack([np.cos(2 * t) * (1 - t), np.sin(2 * t) * (1 - t)], axis=1) @ basis.T
    demos = [Demonstration(curve + 0.01 * rng.standard_normal(curve.shape), t)
             for _ in range(2)]
    captured = {}

    def capture(problem, *args, **kwargs):
        captured['problem'] = problem
        return solve_clarabel(problem)

    data = fitting.NormalisedData.from_demonstrations(demos, curve[-1])
    points = data.contraction_points(40, np.random.default_rng(0), 0.05)
    original = fitting.solve
    fitting.solve = capture
    try:
        fitting.fit_normalised(data, np.zeros((1, n)), points, kernel, 60, 0.3, 1e-4, 0.1, 0)
    finally:
        fitting.solve = original
    problem = captured['problem']
    ours, theirs = solve_ipm(problem, eps=1e-7), solve_clarabel(problem, eps=1e-9)
    assert ours.status == 'solved'

    def objective(result):
        return (result.q @ problem.quadratic @ result.q + problem.linear @ result.q
                + problem.slack_penalty / problem.n_points * result.slack.sum())

    assert objective(ours) <= objective(theirs) + 1e-6 * (1 + abs(objective(theirs)))
    worst = np.linalg.eigvalsh(problem.jacobians_at(ours.q))[:, -1] - (ours.slack - 0.1)
    assert worst.max() <= 1e-9 and ours.slack.min() >= 0
