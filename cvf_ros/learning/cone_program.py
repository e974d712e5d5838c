"""
The convex program of the paper: regularised least squares under contraction LMIs.

In projected parameters ``q`` (``theta = L q``, so the field vanishes on the equilibria) and one
slack ``s_i >= 0`` per contraction point::

    minimise   q^T Q q + c^T q + (penalty / m) sum_i s_i
    subject to (J(x_i) + J(x_i)^T) / 2  <=  (s_i - tau) I       i = 1..m

``Q`` and ``c`` come from the normal equations of the least squares (``features.py``), so the
program's size depends on the number of features and contraction points, never on the number of
demonstration samples. Each LMI is written in the smallest cone that holds it: a half-line for
n = 1, a 3-dimensional second-order cone for n = 2 (``[[a, b], [b, c]] >= 0`` iff
``a + c >= |(a - c, 2 b)|``), a PSD cone for n >= 3. The cone program is handed to SCS directly
(the paper's solver); ``solve_cvxpy`` states the same program in cvxpy, for Clarabel or as a
cross-check.
"""

from dataclasses import dataclass, field
import time
from typing import Optional

import numpy as np
import scipy.sparse as sp

SOLVED = ('solved', 'solved_inaccurate', 'optimal', 'optimal_inaccurate', 'closed_form')


def is_solved(status: str) -> bool:
    """Return True for an optimal or usable inaccurate solution ('solved (inaccurate ...)')."""
    status = str(status).lower()
    return status in SOLVED or status.startswith('solved')


class SolverError(RuntimeError):
    """The cone program could not be solved; the message carries the solver's status."""

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


@dataclass
class ContractionProblem:
    """
    Data of one program, in projected parameters.

    Attributes
    ----------
        quadratic: (r, r) symmetric PSD matrix Q.
        linear: (r,) vector c.
        sym_jacobians: (m, n, n, r) tensors T with Sym J(x_i) = T[i] @ q.
        tau: required contraction rate (normalised 1/time units).
        slack_penalty: weight of the mean slack; <= 0 makes the constraints hard.

    """

    quadratic: np.ndarray
    linear: np.ndarray
    sym_jacobians: np.ndarray
    tau: float
    slack_penalty: float = 10.0

    @property
    def n_params(self) -> int:
        return int(self.linear.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.sym_jacobians.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.sym_jacobians.shape[1]) if self.sym_jacobians.size else 0


@dataclass
class SolveResult:
    """What a solve returns: parameters, slacks and the solver's own report."""

    q: np.ndarray
    slack: np.ndarray
    status: str
    solver: str
    iterations: int = 0
    solve_time: float = 0.0
    setup_time: float = 0.0
    primal_residual: float = float('nan')
    dual_residual: float = float('nan')
    duality_gap: float = float('nan')
    warm: dict = field(default_factory=dict)


def lmi_vectorisation(n_dims: int) -> tuple:
    """
    Linear map ``E`` (v, n*n) from a row-major symmetric matrix to its cone vector.

    Returns ``(E, kind)`` with kind 'l' (n = 1), 'q' (n = 2, second-order cone) or 's' (PSD
    cone in SCS's lower-triangular, column-major, sqrt(2)-scaled layout).
    """
    n = n_dims
    if n == 1:
        return np.ones((1, 1)), 'l'
    if n == 2:
        E = np.zeros((3, 4))
        E[0, 0] = E[0, 3] = 1.0            # a + c
        E[1, 0], E[1, 3] = 1.0, -1.0       # a - c
        E[2, 1] = E[2, 2] = 1.0            # 2 b, from both off-diagonal entries
        return E, 'q'
    rows = []
    for j in range(n):
        for i in range(j, n):
            row = np.zeros(n * n)
            if i == j:
                row[i * n + j] = 1.0
            else:                           # sqrt(2) M_ij, split over the symmetric pair
                row[i * n + j] = row[j * n + i] = np.sqrt(2.0) / 2.0
            rows.append(row)
    return np.array(rows), 's'


def contraction_constraints(problem: ContractionProblem) -> tuple:
    """
    SCS constraint data ``(A, b, cone)`` for the LMIs and the slack signs.

    Variables are ``x = [q (r), s (m)]``; SCS's form is ``A x + z = b, z in K``.
    """
    r, m, n = problem.n_params, problem.n_points, problem.n_dims
    hard = problem.slack_penalty <= 0
    n_slack = 0 if hard else m
    if m == 0:
        return sp.csc_matrix((0, r)), np.zeros(0), {}
    E, kind = lmi_vectorisation(n)
    v = E.shape[0]
    eye_vec = E @ np.eye(n).reshape(-1)                                     # (v,)
    T = problem.sym_jacobians.reshape(m, n * n, r)
    blocks = np.einsum('vk,mkr->mvr', E, T).reshape(m * v, r)             # dense, vectorised
    A_q = sp.csc_matrix(blocks)
    b_lmi = np.tile(-problem.tau * eye_vec, m)
    if hard:
        A = A_q
        b = b_lmi
    else:
        # Slack column i enters its own block with -E vec(I).
        rows = (np.arange(m)[:, None] * v + np.arange(v)[None, :]).reshape(-1)
        cols = np.repeat(np.arange(m), v)
        vals = -np.tile(eye_vec, m)
        A_s = sp.csc_matrix((vals, (rows, cols)), shape=(m * v, m))
        A_lmi = sp.hstack([A_q, A_s], format='csc')
        # s_i >= 0 as -s_i + z = 0, z >= 0.
        A_sign = sp.hstack([sp.csc_matrix((m, r)), -sp.eye(m, format='csc')], format='csc')
        A = sp.vstack([A_sign, A_lmi], format='csc')
        b = np.concatenate([np.zeros(m), b_lmi])
    cone = {}
    if kind == 'l':
        cone['l'] = n_slack + m
    else:
        if n_slack:
            cone['l'] = n_slack
        cone[kind] = [n] * m if kind == 's' else [3] * m
    return A, b, cone


def solve_closed_form(problem: ContractionProblem) -> SolveResult:
    """Unconstrained regularised least squares (the paper's 'plain regression')."""
    start = time.perf_counter()
    q = np.linalg.solve(problem.quadratic, -0.5 * problem.linear)
    return SolveResult(q=q, slack=np.zeros(0), status='closed_form', solver='numpy',
                       solve_time=time.perf_counter() - start)


def solve_scs(problem: ContractionProblem, eps: float = 1e-4, max_iters: int = 20000,
              warm: Optional[dict] = None, verbose: bool = False) -> SolveResult:
    """Solve with SCS (direct linear solver), optionally warm-started from a previous solve."""
    import scs

    if problem.n_points == 0:
        return solve_closed_form(problem)
    t0 = time.perf_counter()
    r, m = problem.n_params, problem.n_points
    hard = problem.slack_penalty <= 0
    A, b, cone = contraction_constraints(problem)
    n_var = r + (0 if hard else m)
    P = sp.block_diag([2.0 * problem.quadratic, sp.csc_matrix((n_var - r, n_var - r))],
                      format='csc')
    c = np.concatenate([problem.linear,
                        np.full(n_var - r, problem.slack_penalty / max(m, 1))])
    data = {'P': sp.triu(P, format='csc'), 'A': A, 'b': b, 'c': c}
    solver = scs.SCS(data, cone, eps_abs=eps, eps_rel=eps, max_iters=max_iters,
                     verbose=verbose, alpha=1.8)
    setup = time.perf_counter() - t0
    if warm and all(k in warm and len(warm[k]) == n for k, n in
                    (('x', n_var), ('y', len(b)), ('s', len(b)))):
        sol = solver.solve(warm_start=True, x=warm['x'], y=warm['y'], s=warm['s'])
    else:
        sol = solver.solve()
    info = sol['info']
    x = np.asarray(sol['x'])
    return SolveResult(
        q=x[:r].copy(), slack=np.maximum(x[r:], 0.0) if not hard else np.zeros(m),
        status=str(info['status']), solver='scs', iterations=int(info['iter']),
        solve_time=time.perf_counter() - t0, setup_time=setup,
        primal_residual=float(info['res_pri']), dual_residual=float(info['res_dual']),
        duality_gap=float(info['gap']),
        warm={'x': x, 'y': np.asarray(sol['y']), 's': np.asarray(sol['s'])})


def solve_cvxpy(problem: ContractionProblem, solver: str = 'CLARABEL',
                eps: float = 1e-6, verbose: bool = False) -> SolveResult:
    """Solve the same program stated in cvxpy (one PSD cone per point)."""
    import cvxpy as cp

    t0 = time.perf_counter()
    r, m, n = problem.n_params, problem.n_points, problem.n_dims
    q = cp.Variable(r)
    hard = problem.slack_penalty <= 0
    slack = cp.Variable(m, nonneg=True) if (m and not hard) else None
    # Q = R^T R: the quadratic term as a sum of squares keeps the problem DCP and well scaled.
    eigval, eigvec = np.linalg.eigh(0.5 * (problem.quadratic + problem.quadratic.T))
    R = (eigvec * np.sqrt(np.maximum(eigval, 0.0))).T
    objective = cp.sum_squares(R @ q) + problem.linear @ q
    constraints = []
    if m:
        objective = objective + (0 if hard else problem.slack_penalty / m * cp.sum(slack))
        T = problem.sym_jacobians.reshape(m * n * n, r)
        sym = cp.reshape(T @ q, (m, n * n), order='C')
        shift = (-problem.tau if hard else slack - problem.tau)
        for i in range(m):
            Mi = -cp.reshape(sym[i], (n, n), order='C')
            Mi = Mi + (shift if hard else shift[i]) * np.eye(n)
            constraints.append(0.5 * (Mi + Mi.T) >> 0)
    prob = cp.Problem(cp.Minimize(objective), constraints)
    kwargs = {'eps_abs': eps, 'eps_rel': eps} if solver == 'SCS' else {}
    prob.solve(solver=solver, verbose=verbose, **kwargs)
    status = str(prob.status)
    if q.value is None:
        raise SolverError(f'{solver} via cvxpy returned no solution (status {status})', status)
    stats = prob.solver_stats
    return SolveResult(
        q=np.asarray(q.value), slack=(np.asarray(slack.value) if slack is not None
                                      else np.zeros(m)),
        status=status, solver=f'cvxpy-{solver.lower()}',
        iterations=int(stats.num_iters or 0), solve_time=time.perf_counter() - t0)
