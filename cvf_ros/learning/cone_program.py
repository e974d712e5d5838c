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
(the paper's solver), or to Clarabel directly (``solve_clarabel``, an interior-point method: 15-20
iterations whatever the size); ``solve_cvxpy`` states the same program in cvxpy, as a
cross-check.

Two things keep large programs small:

- **Whitening.** With ``Q = R^T R`` (Cholesky) and ``u = R q`` the quadratic term is ``|u|^2``,
  so the KKT matrix has an identity block instead of a dense ill-conditioned ``Q``.
- **Low-rank Jacobians and lazy LMIs.** For the curl-free kernel ``J(x_i) = W^T diag(a_i) W``
  with ``a_i = C_i * theta`` (``LowRankJacobians``): the (m, n, n, r) tensor never has to exist.
  At the optimum most LMIs are inactive and the active ones bind in one or two directions, so
  ``solve_clarabel(active_set=True)`` imposes each LMI only on the subspace ``V_i`` of the
  eigenvectors that were violated or nearly so (``V_i^T J_i V_i <= (s_i - tau) I``, a k x k
  cone with k << n), re-checks every full n x n LMI at the new solution, widens the subspaces
  where one is violated and stops when none is: the result satisfies the same constraints as
  the full program, which has m n (n + 1) / 2 cone rows instead of sum_i k_i (k_i + 1) / 2.
"""

from dataclasses import dataclass, field, replace
import signal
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
        factors: optional ``LowRankJacobians`` giving the same Jacobians without the tensor;
            ``sym_jacobians`` may then be None and is built only if a solver needs it.

    """

    quadratic: np.ndarray
    linear: np.ndarray
    sym_jacobians: Optional[np.ndarray]
    tau: float
    slack_penalty: float = 10.0
    factors: Optional['LowRankJacobians'] = None

    @property
    def n_params(self) -> int:
        return int(self.linear.shape[0])

    @property
    def n_points(self) -> int:
        if self.sym_jacobians is None:
            return self.factors.n_points
        return int(self.sym_jacobians.shape[0])

    @property
    def n_dims(self) -> int:
        if self.sym_jacobians is None:
            return self.factors.n_dims
        return int(self.sym_jacobians.shape[1]) if self.sym_jacobians.size else 0

    def jacobian_tensor(self) -> np.ndarray:
        """(m, n, n, r) tensor of ``Sym J``, built from the factors if it was not given."""
        if self.sym_jacobians is None:
            self.sym_jacobians = self.factors.blocks(np.arange(self.n_points), None)
        return self.sym_jacobians

    def jacobians_at(self, q: np.ndarray) -> np.ndarray:
        """(m, n, n) matrices ``Sym J(x_i)`` of the parameters ``q``."""
        if self.sym_jacobians is None:
            return self.factors.matrices(q)
        return np.einsum('mabr,r->mab', self.sym_jacobians, q)

    def restricted_jacobians(self, idx: np.ndarray, bases: Optional[np.ndarray]) -> np.ndarray:
        """(g, k, k, r) tensors of ``V_i^T Sym J(x_i) V_i`` for points idx, bases (g, n, k)."""
        if self.sym_jacobians is None:
            return self.factors.blocks(idx, bases)
        if bases is None:
            return self.sym_jacobians[idx]
        return np.einsum('gak,gabr,gbl->gklr', bases, self.sym_jacobians[idx], bases,
                         optimize=True)


@dataclass
class LowRankJacobians:
    """
    Curl-free Jacobians in factored form: ``J(x_i) = sum_j C[i, j] theta_j w_j w_j^T``.

    With ``theta = basis @ q`` this is ``W^T diag(C_i * theta) W``: symmetric, and linear in q
    through (m, D) weights instead of an (m, n, n, r) tensor.

    Attributes
    ----------
        weights: (m, D) coefficients ``C`` (``c cos(w_j . x_i + b_j)`` for the curl-free map).
        omega: (D, n) frequencies ``W``.
        basis: (D, r) equilibrium basis ``L``.

    """

    weights: np.ndarray
    omega: np.ndarray
    basis: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.weights.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.omega.shape[1])

    def matrices(self, q: np.ndarray) -> np.ndarray:
        """(m, n, n) Jacobians at parameters q: one (m, D) x (D, n n) product."""
        n = self.n_dims
        outer = (self.omega[:, :, None] * self.omega[:, None, :]).reshape(-1, n * n)
        return ((self.weights * (self.basis @ q)) @ outer).reshape(-1, n, n)

    def blocks(self, idx: np.ndarray, bases: Optional[np.ndarray],
               chunk_bytes: float = 64e6) -> np.ndarray:
        """(g, k, k, r) tensors of ``V_i^T J_i V_i`` (bases None: V_i = I, k = n)."""
        idx = np.asarray(idx, dtype=int)
        D, r = self.basis.shape
        k = self.n_dims if bases is None else bases.shape[2]
        out = np.empty((len(idx), k, k, r))
        step = max(1, int(chunk_bytes // (8.0 * D * k * k)))
        for start in range(0, len(idx), step):
            sel = idx[start:start + step]
            if bases is None:
                Z = np.broadcast_to(self.omega, (len(sel),) + self.omega.shape)   # (g, D, n)
            else:
                Z = self.omega @ bases[start:start + step]                         # (g, D, k)
            coef = (self.weights[sel][:, :, None, None] * Z[:, :, :, None]
                    * Z[:, :, None, :])                                            # (g, D, k, k)
            out[start:start + len(sel)] = np.tensordot(coef, self.basis,
                                                       axes=([1], [0]))
        return out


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
    rounds: int = 1
    cone_rows: int = 0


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


def lmi_rows(problem: ContractionProblem) -> np.ndarray:
    """(m v, r) dense rows of the LMIs' parameter part, point by point in cone layout."""
    m, n, r = problem.n_points, problem.n_dims, problem.n_params
    E, _ = lmi_vectorisation(n)
    T = problem.jacobian_tensor().reshape(m, n * n, r)
    return np.einsum('vk,mkr->mvr', E, T).reshape(m * E.shape[0], r)


def _lmi_offsets_and_cones(problem: ContractionProblem, n_slack: int) -> tuple:
    """``(b_lmi (m v,), eye_vec (v,), cone)``: the LMI rows' offsets and SCS's cone sizes."""
    m, n = problem.n_points, problem.n_dims
    E, kind = lmi_vectorisation(n)
    eye_vec = E @ np.eye(n).reshape(-1)                                     # (v,)
    cone = {}
    if kind == 'l':
        cone['l'] = n_slack + m
    else:
        if n_slack:
            cone['l'] = n_slack
        cone[kind] = [n] * m if kind == 's' else [3] * m
    return np.tile(-problem.tau * eye_vec, m), eye_vec, cone


def contraction_constraints(problem: ContractionProblem) -> tuple:
    """
    SCS constraint data ``(A, b, cone)`` for the LMIs and the slack signs.

    Variables are ``x = [q (r), s (m)]``; SCS's form is ``A x + z = b, z in K``.
    """
    r, m = problem.n_params, problem.n_points
    hard = problem.slack_penalty <= 0
    n_slack = 0 if hard else m
    if m == 0:
        return sp.csc_matrix((0, r)), np.zeros(0), {}
    b_lmi, eye_vec, cone = _lmi_offsets_and_cones(problem, n_slack)
    A_q = sp.csc_matrix(lmi_rows(problem))
    if hard:
        return A_q, b_lmi, cone
    # Slack column i enters its own block with -E vec(I).
    v = len(eye_vec)
    rows = (np.arange(m)[:, None] * v + np.arange(v)[None, :]).reshape(-1)
    cols = np.repeat(np.arange(m), v)
    vals = -np.tile(eye_vec, m)
    A_s = sp.csc_matrix((vals, (rows, cols)), shape=(m * v, m))
    A_lmi = sp.hstack([A_q, A_s], format='csc')
    # s_i >= 0 as -s_i + z = 0, z >= 0.
    A_sign = sp.hstack([sp.csc_matrix((m, r)), -sp.eye(m, format='csc')], format='csc')
    A = sp.vstack([A_sign, A_lmi], format='csc')
    return A, np.concatenate([np.zeros(m), b_lmi]), cone


# solver='auto': SCS up to this dimension, the interior-point method ``solve_ipm`` above. n = 2
# LMIs are 3-dimensional second-order cones, where SCS's cheap iterations win; from n = 3 on
# they are PSD cones, where SCS needs thousands of iterations and still misses the LMIs by
# more than its tolerance (docs/speed.md).
AUTO_SCS_MAX_DIMS = 2
SOLVER_NAMES = ('auto', 'scs', 'ipm', 'clarabel', 'cvxpy-scs')


def resolve_solver(solver: str, problem: 'ContractionProblem') -> str:
    """Return the solver ``solver`` stands for on ``problem``: 'auto' picks by dimension."""
    if solver != 'auto':
        return solver
    return 'scs' if problem.n_dims <= AUTO_SCS_MAX_DIMS else 'ipm'


def solve(problem: 'ContractionProblem', solver: str = 'auto', eps: float = 1e-4,
          max_iters: int = 20000, warm: Optional[dict] = None) -> 'SolveResult':
    """
    Solve ``problem`` with ``solver`` (one of ``SOLVER_NAMES``); closed form without LMIs.

    ``max_iters`` and ``warm`` are SCS's. An interior-point solve that stops short of its
    tolerance is repeated by Clarabel.
    """
    solver = resolve_solver(solver, problem)
    if problem.n_points == 0:
        return solve_closed_form(problem)
    if solver == 'scs':
        return solve_scs(problem, eps=eps, max_iters=max_iters, warm=warm)
    if solver == 'ipm':
        result = solve_ipm(problem, eps=eps)
        return result if is_solved(result.status) else solve_clarabel(problem, eps=eps)
    if solver == 'clarabel':
        return solve_clarabel(problem, eps=eps)
    return solve_cvxpy(problem, solver='SCS', eps=eps)


def solve_closed_form(problem: ContractionProblem) -> SolveResult:
    """Unconstrained regularised least squares (the paper's 'plain regression')."""
    start = time.perf_counter()
    q = np.linalg.solve(problem.quadratic, -0.5 * problem.linear)
    return SolveResult(q=q, slack=np.zeros(0), status='closed_form', solver='numpy',
                       solve_time=time.perf_counter() - start)


SCS_PRECONDITION = 0.25       # solve_scs works in u with q = Q^(-1/4) u (see there)
SCS_SCALE = 1e-4              # its initial dual scale: SCS's adaptive scale ends near 1e-6


def _scs_linear_solver():
    """SCS settings selecting its dense direct solver (the LMI rows are dense), if built."""
    import scs

    try:
        import scs._scs_dense  # noqa: F401
        return {'linear_solver': scs.LinearSolver.CPU_DENSE}
    except (ImportError, AttributeError):
        return {}


def _project_onto_cones(z: np.ndarray, cone: dict) -> np.ndarray:
    """Euclidean projection of ``z`` onto the 'l' and 3-dimensional 'q' cones (n <= 2)."""
    s = z.copy()
    n_l = cone.get('l', 0)
    s[:n_l] = np.maximum(z[:n_l], 0.0)
    sizes = cone.get('q', [])
    if not sizes:
        return s
    blocks = s[n_l:n_l + 3 * len(sizes)].reshape(-1, 3)
    t, v = blocks[:, 0].copy(), blocks[:, 1:].copy()
    norm = np.linalg.norm(v, axis=1)
    half = 0.5 * (t + norm)
    ratio = np.divide(half, norm, out=np.zeros_like(norm), where=norm > 0)
    outside = norm > np.abs(t)
    blocks[outside, 0] = half[outside]
    blocks[outside, 1:] = v[outside] * ratio[outside, None]
    blocks[norm <= -t] = 0.0
    return s


def _scs_once(problem, hard, precondition, start, eps, max_iters, verbose, ridge=True):
    """
    One SCS solve in ``u`` (``q = M u``; ``M`` None: in ``q``), hard (s = 0) or with slacks.

    ``start``: None (the ridge solution, y = 0, if ``ridge``; else SCS's own start) or
    (q, slack, y_lmi, s_lmi) in the original variables. Returns (q, slack, y_lmi, s_lmi,
    info, n_rows).
    """
    import scs

    r, m = problem.n_params, problem.n_points
    M, to_u, Q_u = precondition
    if hard and M is not None and m:
        # Parameter columns only, every entry dense: q = M u folded into them, and the CSC
        # matrix built directly (scipy's conversion of a dense array scans it for zeros).
        columns = np.ascontiguousarray((lmi_rows(problem) @ M).T)          # (r, m v)
        A = _dense_columns_csc(columns, 0, columns.shape[1])
        b, _, cone = _lmi_offsets_and_cones(problem, 0)
    else:                       # solve_scs preconditions the hard program only (M is None)
        A, b, cone = contraction_constraints(replace(problem, slack_penalty=0.0) if hard
                                             else problem)
    n_sign = 0 if hard else m                           # sign rows come first, then the LMIs
    P = sp.block_diag([2.0 * Q_u, sp.csc_matrix((n_sign, n_sign))], format='csc')
    c = np.concatenate([problem.linear if M is None else M @ problem.linear,
                        np.full(n_sign, problem.slack_penalty / max(m, 1))])
    data = {'P': sp.triu(P, format='csc'), 'A': A, 'b': b, 'c': c}
    settings = {'eps_abs': eps, 'eps_rel': eps, 'max_iters': max_iters, 'verbose': verbose,
                'alpha': 1.8}
    if hard:
        settings.update(_scs_linear_solver(), scale=SCS_SCALE)
    solver = scs.SCS(data, cone, **settings)
    if start is None and ('s' in cone or not ridge):
        sol = solver.solve(warm_start=False)
    elif start is None:
        u = np.linalg.solve(Q_u, -0.5 * c[:r])          # the ridge solution
        x = np.concatenate([u, np.zeros(n_sign)])
        sol = solver.solve(warm_start=True, x=x, y=np.zeros(len(b)),
                           s=_project_onto_cones(b - A @ x, cone))
    else:
        q0, slack0, y_lmi, s_lmi = start
        x = np.concatenate([q0 if to_u is None else to_u(q0), slack0[:n_sign]])
        y = np.concatenate([_sign_duals(problem, y_lmi)[:n_sign], y_lmi])
        s = np.concatenate([np.maximum(slack0, 0.0)[:n_sign], s_lmi])
        sol = solver.solve(warm_start=True, x=x, y=y, s=s)
    if str(sol['info'].get('status', '')).lower().startswith('interrupted'):
        # SCS's own SIGINT handler took a Ctrl-C meant for the process: hand it back, and
        # stop here rather than start the next solve.
        signal.raise_signal(signal.SIGINT)
        raise SolverError('solver scs was interrupted (SIGINT)', 'interrupted')
    x, y, s = (np.asarray(sol[k]) for k in ('x', 'y', 's'))
    slack = np.maximum(x[r:], 0.0) if not hard else np.zeros(m)
    q = x[:r] if M is None else M @ x[:r]
    return q, slack, y[n_sign:], s[n_sign:], sol['info'], len(b)


def _dual_traces(problem, y_lmi):
    """(m,) ``tr Y_i`` of the LMI duals: the soft program's ``s_i`` is 0 where <= penalty / m."""
    E, _ = lmi_vectorisation(problem.n_dims)
    eye_vec = E @ np.eye(problem.n_dims).reshape(-1)
    return y_lmi.reshape(problem.n_points, -1) @ eye_vec


def _sign_duals(problem, y_lmi):
    """(m,) duals of the rows ``s_i >= 0`` that go with the LMI duals (KKT of ``s_i``)."""
    return np.maximum(problem.slack_penalty / max(problem.n_points, 1)
                      - _dual_traces(problem, y_lmi), 0.0)


def solve_scs(problem: ContractionProblem, eps: float = 1e-4, max_iters: int = 20000,
              warm: Optional[dict] = None, verbose: bool = False) -> SolveResult:
    """
    Solve with SCS (direct linear solver), optionally warm-started from a previous solve.

    Three things make SCS converge in fewer iterations than on the program as written (module
    docstring): the parameters are preconditioned, ``q = Q^(-1/4) u`` (halfway to whitening,
    which is worse than either), the start is the ridge solution (or ``warm``) with SCS's
    dual scale started at ``SCS_SCALE`` (it falls there from 0.1 anyway), and, with
    slacks, the program is first solved with every ``s_i = 0`` (no slack columns; SCS's
    dense solver): its solution solves the program with slacks exactly when every LMI's dual
    ``Y_i`` has ``tr Y_i <= penalty / m`` (the KKT conditions of ``s_i``), which is checked;
    otherwise, or if that solve is infeasible or inaccurate, the program with slacks is solved
    as written (no preconditioning, SCS's start), as before.
    """
    if problem.n_points == 0:
        return solve_closed_form(problem)
    t0 = time.perf_counter()
    r, m = problem.n_params, problem.n_points
    soft = problem.slack_penalty > 0
    Q = 0.5 * (problem.quadratic + problem.quadratic.T)
    lam, V = np.linalg.eigh(Q)
    lam = np.maximum(lam, 1e-12 * max(float(lam.max()), 1e-300))
    M = (V * lam ** -SCS_PRECONDITION) @ V.T
    root = lam ** SCS_PRECONDITION

    def to_u(q):                                  # u = Q^(1/4) q, for a warm start
        return V @ (root * (V.T @ q))

    Q_u = (V * lam ** (1.0 - 2.0 * SCS_PRECONDITION)) @ V.T
    precondition = (M, to_u, Q_u)
    n_rows = m * lmi_vectorisation(problem.n_dims)[0].shape[0]
    n_sign = m if soft else 0                 # warm vectors: slack / sign rows, then the LMIs
    start = None
    if warm and all(k in warm and len(warm[k]) == n for k, n in
                    (('x', r + n_sign), ('y', n_rows + n_sign), ('s', n_rows + n_sign))):
        start = (np.asarray(warm['x'][:r]), np.asarray(warm['x'][r:]) if soft else np.zeros(m),
                 np.asarray(warm['y'][n_sign:]), np.asarray(warm['s'][n_sign:]))
    setup = time.perf_counter() - t0
    q, slack, y_lmi, s_lmi, info, cone_rows = _scs_once(problem, True, precondition, start,
                                                        eps, max_iters, verbose)
    iterations = int(info['iter'])
    if soft and not (str(info['status']) == 'solved' and np.all(
            _dual_traces(problem, y_lmi) <= problem.slack_penalty / m)):
        # The program with slacks as written, SCS's defaults: as good as before this fast path.
        q, slack, y_lmi, s_lmi, info, cone_rows = _scs_once(problem, False, (None, None, Q),
                                                            start, eps, max_iters, verbose,
                                                            ridge=False)
        iterations += int(info['iter'])
    if soft:
        warm_out = {'x': np.concatenate([q, slack]),
                    'y': np.concatenate([_sign_duals(problem, y_lmi), y_lmi]),
                    's': np.concatenate([slack, s_lmi])}
    else:
        warm_out = {'x': q.copy(), 'y': y_lmi, 's': s_lmi}
    return SolveResult(
        q=q, slack=slack, status=str(info['status']), solver='scs', iterations=iterations,
        solve_time=time.perf_counter() - t0, setup_time=setup,
        primal_residual=float(info['res_pri']), dual_residual=float(info['res_dual']),
        duality_gap=float(info['gap']), cone_rows=cone_rows, warm=warm_out)


ACTIVE_SET_MIN_DIMS = 20     # solve_clarabel imposes LMIs lazily from this dimension on
ACTIVE_MARGIN = 0.05         # directions within this of binding join a point's subspace
GROW_THRESHOLD = 1.0         # a point's subspace grows when its LMI is violated by > eps
CLARABEL_STATUS = {'Solved': 'solved', 'AlmostSolved': 'solved_inaccurate'}


def whitening(quadratic: np.ndarray) -> np.ndarray:
    """Return upper-triangular ``R`` with ``Q = R^T R`` (a tiny ridge if Q is singular)."""
    import scipy.linalg as sla

    Q = 0.5 * (quadratic + quadratic.T)
    try:
        return sla.cholesky(Q, lower=False)
    except np.linalg.LinAlgError:
        ridge = 1e-12 * max(float(np.trace(Q)) / max(len(Q), 1), 1e-300)
        return sla.cholesky(Q + ridge * np.eye(len(Q)), lower=False)


def _triangle_rows(blocks: np.ndarray) -> tuple:
    """
    Cone rows of k x k LMIs ``(s_i - tau) I - B_i q >= 0`` in Clarabel's layout.

    ``blocks`` is (g, k, k, r). Returns ``(rows (g, v, r), eye (v,), kind)``: kind 'l' for
    k = 1, 'q' (a 3-dimensional second-order cone) for k = 2, 's' for k >= 3 (Clarabel's PSD
    triangle: upper triangle by columns, off-diagonal entries times sqrt(2)).
    """
    g, k = blocks.shape[:2]
    if k == 1:
        return blocks[:, 0, 0, None, :], np.ones(1), 'l'
    if k == 2:
        a, b, c = blocks[:, 0, 0], blocks[:, 0, 1], blocks[:, 1, 1]
        return np.stack([a + c, a - c, 2.0 * b], axis=1), np.array([2.0, 0.0, 0.0]), 'q'
    upper_r, upper_c = np.triu_indices(k)
    order = np.lexsort((upper_r, upper_c))                  # by column, then row
    ri, ci = upper_r[order], upper_c[order]
    scale = np.where(ri == ci, 1.0, np.sqrt(2.0))
    return blocks[:, ri, ci, :] * scale[None, :, None], (ri == ci).astype(float), 's'


def _dense_columns_csc(columns: np.ndarray, offset: int, n_rows: int) -> sp.csc_matrix:
    """CSC matrix (n_rows, r) whose column j is ``columns[j]`` placed from row ``offset``."""
    r, length = columns.shape
    indptr = np.arange(r + 1, dtype=np.int64) * length
    indices = np.tile(np.arange(offset, offset + length, dtype=np.int64), r)
    return sp.csc_matrix((columns.reshape(-1), indices, indptr), shape=(n_rows, r))


def _clarabel_once(problem, R, groups, eps, verbose):
    """Solve the program restricted to ``groups``: list of (point indices, bases or None)."""
    import clarabel
    import scipy.linalg as sla

    r, m, tau = problem.n_params, problem.n_points, problem.tau
    hard = problem.slack_penalty <= 0
    constrained = np.concatenate([g[0] for g in groups]) if groups else np.zeros(0, int)
    ns = 0 if hard else len(constrained)
    slack_col = np.empty(m, dtype=int)
    slack_col[constrained] = np.arange(len(constrained))
    row_blocks, b_parts, s_rows, s_cols, s_vals = [], [], [], [], []
    cones, n_l = [], ns                         # the slack signs lead the nonnegative block
    row = ns
    built = [(idx, bases.shape[2] if bases is not None else problem.n_dims,
              _triangle_rows(problem.restricted_jacobians(idx, bases))) for idx, bases in groups]
    built.sort(key=lambda item: 'lqs'.index(item[2][2]))     # Clarabel: cones in this order
    for idx, k, (rows, eye, kind) in built:
        g, v = rows.shape[:2]
        row_blocks.append(rows.reshape(g * v, r))
        b_parts.append(np.tile(-tau * eye, g))
        if not hard:
            nz = np.nonzero(eye)[0]
            s_rows.append((row + np.arange(g)[:, None] * v + nz[None, :]).reshape(-1))
            s_cols.append(np.repeat(slack_col[idx], len(nz)))
            s_vals.append(-np.tile(eye[nz], g))
        row += g * v
        if kind == 'l':
            n_l += g
        elif kind == 'q':
            cones.extend(clarabel.SecondOrderConeT(3) for _ in range(g))
        else:
            cones.extend(clarabel.PSDTriangleConeT(k) for _ in range(g))
    A_q = np.vstack(row_blocks)                                         # (rows, r), dense
    # Whitened, A R^-1, computed transposed: its rows are then the CSC columns of A.
    A_qt = sla.solve_triangular(R, A_q.T, trans='T', lower=False, overwrite_b=True)
    del A_q
    n_rows = ns + A_qt.shape[1]
    A = _dense_columns_csc(A_qt, ns, n_rows)
    if not hard:
        sign = (np.arange(ns), np.arange(ns), -np.ones(ns))
        rows_all = np.concatenate([sign[0]] + s_rows)
        cols_all = np.concatenate([sign[1]] + s_cols)
        vals_all = np.concatenate([sign[2]] + s_vals)
        A = sp.hstack([A, sp.csc_matrix((vals_all, (rows_all, cols_all)), shape=(n_rows, ns))],
                      format='csc')
    b = np.concatenate([np.zeros(ns)] + b_parts)
    c = np.concatenate([sla.solve_triangular(R, problem.linear, trans='T', lower=False),
                        np.full(ns, problem.slack_penalty / max(m, 1))])
    P = sp.diags(np.concatenate([np.full(r, 2.0), np.zeros(ns)]), format='csc')
    cone_list = ([clarabel.NonnegativeConeT(n_l)] if n_l else []) + cones
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    settings.direct_solve_method = 'faer'
    tol = float(eps)
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    # Iterative refinement of each KKT solve costs a third of the time on large programs
    # (n = 16: 27 s against 18 s, same iterations); the interior point method tolerates the
    # slightly inexact steps and checks its residuals itself. If it stops short of 'Solved'
    # anyway, the program is solved again with refinement.
    settings.iterative_refinement_enable = False
    sol = clarabel.DefaultSolver(P, c, A, b, cone_list, settings).solve()
    if str(sol.status) != 'Solved' and not settings.iterative_refinement_enable:
        settings.iterative_refinement_enable = True
        sol = clarabel.DefaultSolver(P, c, A, b, cone_list, settings).solve()
    x = np.asarray(sol.x)
    q = sla.solve_triangular(R, x[:r], lower=False)
    slack = np.zeros(m)
    if not hard:
        slack[constrained] = np.maximum(x[r:], 0.0)
    status = CLARABEL_STATUS.get(str(sol.status), str(sol.status))
    return q, slack, status, sol, n_rows


def solve_clarabel(problem: ContractionProblem, eps: float = 1e-4,
                   active_set: Optional[bool] = None, max_rounds: int = 30,
                   verbose: bool = False) -> SolveResult:
    """
    Solve with Clarabel's own API (interior point), whitened, optionally with lazy LMIs.

    ``active_set`` (default: n >= ACTIVE_SET_MIN_DIMS) imposes each LMI on a growing subspace
    (module docstring) until every full LMI holds to ``eps``; otherwise every LMI is imposed
    in full at once.
    """
    import scipy.linalg as sla

    if problem.n_points == 0:
        return solve_closed_form(problem)
    t0 = time.perf_counter()
    m, n, tau = problem.n_points, problem.n_dims, problem.tau
    R = whitening(problem.quadratic)
    if active_set is None:
        active_set = n >= ACTIVE_SET_MIN_DIMS
    setup = time.perf_counter() - t0
    if not active_set:
        q, slack, status, sol, n_rows = _clarabel_once(problem, R, [(np.arange(m), None)],
                                                       eps, verbose)
        return _clarabel_result(q, slack, status, sol, t0, setup, int(sol.iterations), 1,
                                n_rows)
    u = sla.solve_triangular(R, -0.5 * problem.linear, trans='T', lower=False)
    q = sla.solve_triangular(R, u, lower=False)             # the unconstrained optimum
    slack = np.zeros(m)
    bases = [None] * m
    iterations, rounds, sol, n_rows, status = 0, 0, None, 0, 'solved'
    for _ in range(max_rounds):
        lam, vec = np.linalg.eigh(problem.jacobians_at(q))
        excess = lam - (slack - tau)[:, None]                # > 0: violated
        if excess.max() <= eps:
            break
        grown = 0
        for i in np.nonzero(excess.max(axis=1) > GROW_THRESHOLD * eps)[0]:
            new = vec[i][:, excess[i] > -ACTIVE_MARGIN]
            if bases[i] is not None:
                new = new - bases[i] @ (bases[i].T @ new)
                new = new[:, np.linalg.norm(new, axis=0) > 1e-3]
                if new.shape[1] == 0:
                    continue
                new = np.hstack([bases[i], new])
            bases[i] = np.linalg.qr(new)[0]
            grown += 1
        if grown == 0:
            break
        by_k = {}
        for i, basis in enumerate(bases):
            if basis is not None:
                by_k.setdefault(basis.shape[1], []).append(i)
        groups = [(np.array(idx), (None if k == n else np.stack([bases[i] for i in idx])))
                  for k, idx in sorted(by_k.items())]
        q, slack, status, sol, n_rows = _clarabel_once(problem, R, groups, eps, verbose)
        iterations += int(sol.iterations)
        rounds += 1
        if not is_solved(status):
            break
    if sol is None:                                          # the unconstrained optimum holds
        return SolveResult(q=q, slack=slack, status='solved', solver='clarabel',
                           solve_time=time.perf_counter() - t0, setup_time=setup, rounds=0)
    return _clarabel_result(q, slack, status, sol, t0, setup, iterations, rounds, n_rows)


def _clarabel_result(q, slack, status, sol, t0, setup, iterations, rounds, n_rows):
    return SolveResult(q=q, slack=slack, status=status, solver='clarabel',
                       iterations=iterations, solve_time=time.perf_counter() - t0,
                       setup_time=setup, primal_residual=float(sol.r_prim),
                       dual_residual=float(sol.r_dual),
                       duality_gap=float(abs(sol.obj_val - sol.obj_val_dual)), rounds=rounds,
                       cone_rows=n_rows)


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
        T = problem.jacobian_tensor().reshape(m * n * n, r)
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
    if q.value is None:       # reported like the direct solvers' failures: by the status
        return SolveResult(q=np.zeros(r), slack=np.zeros(m), status=status,
                           solver=f'cvxpy-{solver.lower()}', solve_time=time.perf_counter() - t0)
    stats = prob.solver_stats
    return SolveResult(
        q=np.asarray(q.value), slack=(np.asarray(slack.value) if slack is not None
                                      else np.zeros(m)),
        status=status, solver=f'cvxpy-{solver.lower()}',
        iterations=int(stats.num_iters or 0), solve_time=time.perf_counter() - t0)


IPM_MAX_ITERS = 60
IPM_STEP = 0.98             # fraction of the step to the cones' boundary
IPM_CHUNK_BYTES = 32e6      # bound of the (g, D, D) temporaries of the factored Schur matrix
IPM_FACTORED_MIN_DIMS = 10  # factored Schur matrix from here (tensor GEMM faster to n = 8)


class _LmiOperators:
    """
    The LMI map ``q -> (Sym J(x_i))_i``, its adjoint and the Schur matrix of ``solve_ipm``.

    From the (m, n, n, r) tensor, or, for curl-free Jacobians given in factored form (``W^T
    diag(a) W``: constraint matrices that are sums of rank-one terms ``c_ij w_j w_j^T``) from
    ``IPM_FACTORED_MIN_DIMS`` on, from the factors: the tensor's Schur matrix is one GEMM of
    m n^2 r^2 operations, the factored one ``L^T (sum_i diag(c_i) (W Z_i^-1 W^T) o (W Y_i
    W^T) diag(c_i)) L``, m D^2 (2 n + 2) operations in memory-bound passes, and no (m, n, n,
    r) tensor (0.6 GB at n = 32).
    """

    def __init__(self, problem: ContractionProblem):
        self.problem = problem
        n, f = problem.n_dims, problem.factors
        self.factored = False
        if f is not None and problem.sym_jacobians is None:
            self.factored = n >= IPM_FACTORED_MIN_DIMS
        if self.factored:
            self.W, self.C, self.L = f.omega, f.weights, f.basis
        else:
            T = problem.jacobian_tensor()                                  # (m, n, n, r)
            m, r = T.shape[0], T.shape[3]
            # (m n^2, r): the map and its adjoint are one matrix-vector product each, and the
            # Schur matrix's factor is a batch of (n^2, n^2) products with its (m, n^2, r) view.
            self.T_flat = np.ascontiguousarray(T).reshape(m * n * n, r)

    def apply(self, q: np.ndarray) -> np.ndarray:
        """(m, n, n) ``B_i(q) = Sym J(x_i)``."""
        if self.factored:
            return self.problem.factors.matrices(q)
        n = self.problem.n_dims
        return (self.T_flat @ q).reshape(-1, n, n)

    def _quadratic_forms(self, Y: np.ndarray) -> np.ndarray:
        """(m, D) ``w_j^T Y_i w_j``."""
        return np.einsum('da,mab,db->md', self.W, Y, self.W, optimize=True)

    def adjoint(self, Y: np.ndarray) -> np.ndarray:
        """(r,) ``sum_i <A_ir, Y_i>`` of (m, n, n) matrices Y (any, symmetric part used)."""
        if self.factored:
            return self.L.T @ np.sum(self.C * self._quadratic_forms(Y), axis=0)
        return Y.reshape(-1) @ self.T_flat

    def schur(self, Z_inv: np.ndarray, Y: np.ndarray) -> tuple:
        """
        Return ``(H (r, r), g (m, r))`` of the HKM direction's reduced system.

        ``H_rt = sum_i tr(A_ir Z_i^-1 A_it Y_i)``, ``g_ir = tr(A_ir Z_i^-1 Y_i)``.
        """
        if self.factored:
            W, C = self.W, self.C
            m, D = C.shape
            K = np.zeros((D, D))
            step = max(1, int(IPM_CHUNK_BYTES // (8.0 * D * D)))
            for start in range(0, m, step):
                sl = slice(start, start + step)
                P = W @ Z_inv[sl] @ W.T                              # (g, D, D)
                P *= W @ Y[sl] @ W.T
                P *= C[sl, :, None]
                P *= C[sl, None, :]
                K += P.sum(axis=0)
            H = self.L.T @ K @ self.L
            g = (C * self._quadratic_forms(Z_inv @ Y)) @ self.L
            return H, g
        n = self.problem.n_dims
        m, r = Y.shape[0], self.T_flat.shape[1]
        LY = np.linalg.cholesky(Y)
        LZ = np.linalg.cholesky(Z_inv)
        # vec(LY^T A LZ) = K vec(A), K[(a b), (c d)] = LY_ca LZ_db: X^T (m n^2, r) stacks the
        # scaled constraint matrices, and H_rt = <LY^T A_r LZ, LY^T A_t LZ> = (X X^T)_rt.
        K = np.einsum('mca,mdb->mabcd', LY, LZ).reshape(m, n * n, n * n)
        Xt = K @ self.T_flat.reshape(m, n * n, r)                         # (m, n^2, r)
        H = Xt.reshape(m * n * n, r).T @ Xt.reshape(m * n * n, r)
        g = np.einsum('mkr,mk->mr', Xt, (LY.transpose(0, 2, 1) @ LZ).reshape(m, n * n))
        return H, g


def _max_step(L_inv: np.ndarray, dZ: np.ndarray) -> float:
    """Largest alpha <= 1 / IPM_STEP with Z + alpha dZ >= 0, Z = L L^T (L_inv = L^-1)."""
    lam = np.linalg.eigvalsh(L_inv @ dZ @ L_inv.transpose(0, 2, 1))[:, 0]
    low = float(lam.min()) if lam.size else 0.0
    return 1.0 / IPM_STEP if low >= -IPM_STEP else -1.0 / low


def solve_ipm(problem: ContractionProblem, eps: float = 1e-4,
              max_iters: int = IPM_MAX_ITERS) -> SolveResult:
    """
    Solve the program with slacks by a primal-dual interior-point method written for it.

    Mehrotra predictor-corrector with the HKM direction, in the parameters q, the slacks s
    and the duals (Y_i >= 0 of the LMIs, y_i >= 0 of ``s_i >= 0``). The primal iterate is
    feasible from the start (q = 0, s_i = max(tau, 0) + 1) and stays so:
    ``Z_i = (s_i - tau) I - Sym J_i`` is positive definite at every iterate, so every LMI with
    its slack holds exactly at
    the returned solution, whatever the accuracy reached. The Newton system is reduced to one
    r x r Cholesky factorisation per iteration (``_LmiOperators.schur``), no sparse KKT matrix.
    Stops when the duality gap is below ``eps`` relative to the objective and the dual
    residuals below ``eps`` relative to the data: status 'solved'; 'max_iters' otherwise.
    Hard constraints (``slack_penalty <= 0``) have no such feasible start: they go to Clarabel.
    """
    import scipy.linalg as sla

    if problem.n_points == 0:
        return solve_closed_form(problem)
    if problem.slack_penalty <= 0:
        return solve_clarabel(problem, eps=eps)
    t0 = time.perf_counter()
    ops = _LmiOperators(problem)
    m, n, r, tau = problem.n_points, problem.n_dims, problem.n_params, problem.tau
    Q2 = problem.quadratic + problem.quadratic.T                     # 2 Q, symmetric
    c = problem.linear
    p = problem.slack_penalty / m
    eye = np.eye(n)
    q = np.zeros(r)
    # s > 0 and s - tau > 0 at the start, also for tau < 0 (a pull on top of the features).
    s = np.full(m, max(tau, 0.0) + 1.0)
    Y = np.tile(eye * (p / (n + 1)), (m, 1, 1))
    y = np.full(m, p / (n + 1))
    scale_q = 1.0 + float(np.linalg.norm(c))
    setup = time.perf_counter() - t0
    status, it = 'max_iters', 0
    B = ops.apply(q)
    for it in range(1, max_iters + 1):
        Z = (s - tau)[:, None, None] * eye - B
        LZ = np.linalg.cholesky(Z)
        LZ_inv = np.linalg.inv(LZ)
        Z_inv = LZ_inv.transpose(0, 2, 1) @ LZ_inv
        gap = float(np.einsum('mab,mab->', Z, Y) + s @ y)
        mu = gap / (m * (n + 1))
        r_q = Q2 @ q + c + ops.adjoint(Y)
        r_s = p - np.trace(Y, axis1=1, axis2=2) - y
        objective = 0.5 * q @ Q2 @ q + c @ q + p * s.sum()
        if (gap <= eps * (1.0 + abs(objective)) and np.linalg.norm(r_q) <= eps * scale_q
                and np.abs(r_s).max() <= eps * p):
            status = 'solved'
            break
        H, g = ops.schur(Z_inv, Y)
        h = np.einsum('mab,mba->m', Z_inv, Y)                         # tr(Z^-1 Y)
        d = h + y / s
        S = Q2 + H - (g / d[:, None]).T @ g
        try:
            factor = sla.cho_factor(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            S[np.diag_indices(r)] += 1e-12 * np.trace(S) / r
            factor = sla.cho_factor(S, lower=True, check_finite=False)

        def direction(R, rho):
            # R (m, n, n), rho (m,): dY = R - Z^-1 dZ Y, dy = rho - (y / s) ds.
            e = np.trace(R, axis1=1, axis2=2) + rho - r_s
            dq = sla.cho_solve(factor, -r_q - ops.adjoint(R) + g.T @ (e / d),
                               check_finite=False)
            ds = (e + g @ dq) / d
            dB = ops.apply(dq)
            dZ = ds[:, None, None] * eye - dB
            dY = R - Z_inv @ dZ @ Y
            dY = 0.5 * (dY + dY.transpose(0, 2, 1))
            dy = rho - y / s * ds
            return dq, ds, dB, dZ, dY, dy

        def step_length(ds, dZ, dY, dy):
            LY_inv = np.linalg.inv(np.linalg.cholesky(Y))
            alpha = min(_max_step(LZ_inv, dZ), _max_step(LY_inv, dY))
            for v, dv in ((s, ds), (y, dy)):
                neg = dv < 0
                if np.any(neg):
                    alpha = min(alpha, float(np.min(-v[neg] / dv[neg])))
            return min(1.0, IPM_STEP * alpha)

        # Predictor (affine scaling), then Mehrotra's centring and second-order corrector.
        dq, ds, dB, dZ, dY, dy = direction(-Y, -y)
        a = step_length(ds, dZ, dY, dy)
        gap_aff = float(np.einsum('mab,mab->', Z + a * dZ, Y + a * dY)
                        + (s + a * ds) @ (y + a * dy))
        sigma = min(1.0, (gap_aff / gap) ** 3)
        R = sigma * mu * Z_inv - Y - Z_inv @ dZ @ dY
        rho = sigma * mu / s - y - ds * dy / s
        dq, ds, dB, dZ, dY, dy = direction(R, rho)
        a = step_length(ds, dZ, dY, dy)
        q = q + a * dq
        s = s + a * ds
        B = B + a * dB
        Y = Y + a * dY
        y = y + a * dy
    B = ops.apply(q)
    # s_i >= lambda_max(B_i) + tau holds at every iterate; the smallest such slack is as good.
    s = np.maximum(np.linalg.eigvalsh(B)[:, -1] + tau, 0.0)
    return SolveResult(q=q, slack=s, status=status, solver='ipm', iterations=it,
                       solve_time=time.perf_counter() - t0, setup_time=setup,
                       primal_residual=0.0, dual_residual=float(np.linalg.norm(r_q) / scale_q),
                       duality_gap=gap, cone_rows=m * n * (n + 1) // 2)
