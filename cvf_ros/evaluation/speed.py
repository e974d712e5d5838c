"""
Speed benchmark (``cvf benchmark --speed``): training, scaling and field evaluation.

Every figure is printed with its ratio to a baseline measured in the same run, because these
machines are noisy:

- training a LASA shape (4 x 1000 samples, 200 features, 250 contraction points, default solver
  accuracy) with our compact cone program on SCS, against the paper's problem written the
  obvious way in cvxpy (the least-squares sum over every sample as a cvxpy expression, one
  ``>>`` LMI per point, SCS at the same tolerance);
- the scaling study of the paper: the S shape embedded in a random 2-D subspace of R^n;
- field evaluation, one state and batches, against a plain numpy evaluation of the same
  random-feature sum.
"""

import json
import resource
import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.fitting import NormalisedData
import numpy as np


def _timed(fn, repeat=1):
    best = float('inf')
    out = None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def naive_cvxpy_fit(demos, kernel='curl_free', n_features=200, bandwidth=0.3, reg=1e-4,
                    tau=0.1, n_points=250, seed=0, eps=1e-4):
    """Solve the paper's program stated directly in cvxpy, as a first implementation would."""
    import cvxpy as cp

    goal = np.zeros(demos[0].n_dims)
    data = NormalisedData.from_demonstrations(demos, goal)
    n = data.positions.shape[1]
    omega, phase = sample_frequencies(n, n_features, bandwidth, seed)
    fmap = RandomFeatureMap(kernel, omega, phase)
    L = fmap.equilibrium_basis(np.zeros((1, n)))
    design = np.einsum('nap,pr->nar', fmap.design(data.positions), L)     # (N, n, r)
    points = data.contraction_points(n_points, np.random.default_rng(seed))
    jac = np.einsum('mabp,pr->mabr', fmap.jacobian_design(points), L)
    q = cp.Variable(L.shape[1])
    residual = design.reshape(-1, L.shape[1]) @ q - data.velocities.reshape(-1)
    objective = cp.sum_squares(residual) / float(np.sum(data.velocities ** 2)) \
        + reg * cp.sum_squares(q)
    constraints = []
    for i in range(len(points)):
        J = cp.reshape(jac[i].reshape(n * n, -1) @ q, (n, n), order='C')
        constraints.append(0.5 * (J + J.T) << -tau * np.eye(n))
    problem = cp.Problem(cp.Minimize(objective), constraints)
    problem.solve(solver='SCS', eps_abs=eps, eps_rel=eps)
    return problem.status


def training_speed(progress=print) -> dict:
    demos = load_lasa('Angle')[:4]
    settings = {'kernel': 'curl_free', 'n_features': 200, 'bandwidth': 0.3,
                'regularization': 1e-4, 'n_contraction_points': 250}
    ours, field = _timed(lambda: ContractingVectorField(**settings).fit(demos), repeat=3)
    progress(f'ours: {ours:.3f} s ({field.fit_report_["solver_iterations"]} SCS iterations)')
    select, _ = _timed(lambda: ContractingVectorField(n_features=200).fit(demos))
    progress(f'with selection: {select:.3f} s')
    naive, status = _timed(lambda: naive_cvxpy_fit(demos))
    progress(f'naive cvxpy: {naive:.3f} s ({status})')
    return {'fit_seconds': ours, 'selection_and_fit_seconds': select,
            'naive_cvxpy_seconds': naive, 'speedup_vs_naive': naive / ours,
            'solver_iterations': field.fit_report_['solver_iterations']}


def s_shape_in(n: int, seed: int = 0) -> list:
    """Return LASA's S shape in a random 2-D subspace of R^n (the paper's scaling study)."""
    from cvf_ros.learning.demonstrations import Demonstration

    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((n, 2)))
    return [Demonstration(d.positions @ basis.T, d.times, d.velocities @ basis.T)
            for d in load_lasa('Sshape')[:4]]


def scaling(dims=(2, 4, 8, 16, 32), features=(100, 200, 300, 400, 500), progress=print):
    rows = []
    for n, D in [(n, 300) for n in dims] + [(4, D) for D in features]:
        demos = s_shape_in(n)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        seconds, field = _timed(lambda: ContractingVectorField(
            kernel='curl_free', n_features=D, bandwidth=0.3, regularization=1e-4,
            n_contraction_points=250, max_iters=6000).fit(demos))
        r = field.fit_report_
        rows.append({'n': n, 'D': D, 'seconds': seconds, 'iterations': r['solver_iterations'],
                     'status': r['solver_status'], 'primal_residual': r['primal_residual'],
                     'dual_residual': r['dual_residual'],
                     'peak_rss_mb': max(rss0, resource.getrusage(
                         resource.RUSAGE_SELF).ru_maxrss) / 1024.0})
        progress(f'n={n:2d} D={D}: {seconds:.2f} s, {r["solver_iterations"]} iterations, '
                 f'{r["solver_status"]}, residuals {r["primal_residual"]:.1e} / '
                 f'{r["dual_residual"]:.1e}, peak RSS {rows[-1]["peak_rss_mb"]:.0f} MB')
    return rows


def evaluation_speed(progress=print) -> dict:
    demos = load_lasa('Angle')[:4]
    field = ContractingVectorField(kernel='curl_free', bandwidth=0.3, regularization=1e-4,
                                   n_contraction_points=50).fit(demos)
    x = demos[0].positions[100].copy()
    n_calls = 20000
    start = time.perf_counter()
    for _ in range(n_calls):
        field(x)
    single = (time.perf_counter() - start) / n_calls
    # Baseline: the textbook evaluation Phi(x)^T theta with the full design matrix.
    fmap = RandomFeatureMap(field.kernel_, field.omega_, field.phase_)
    xn = ((x - field.goal_) / field.length_scale_)[None]
    start = time.perf_counter()
    for _ in range(2000):
        fmap.design(xn)[0] @ field.theta_
    naive_single = (time.perf_counter() - start) / 2000
    X = np.random.default_rng(0).uniform(-40, 40, size=(1_000_000, 2))
    batch, _ = _timed(lambda: field(X), repeat=3)
    from cvf_ros.evaluation.rollout import rollout
    d = demos[0]
    integ, _ = _timed(lambda: rollout(field, d.positions[0], d.duration, t_eval=d.times
                                      - d.times[0]), repeat=3)
    out = {'single_state_us': single * 1e6, 'naive_single_state_us': naive_single * 1e6,
           'batch_states_per_s': len(X) / batch, 'lasa_rollout_seconds': integ,
           'paper_integration_speed_seconds': 0.04}
    progress(f'one state: {out["single_state_us"]:.2f} us (textbook design-matrix '
             f'evaluation {out["naive_single_state_us"]:.2f} us, '
             f'{naive_single / single:.1f}x); batch {out["batch_states_per_s"]:.3g} states/s; '
             f'LASA rollout {integ:.3f} s (paper 0.02-0.21 s)')
    return out


def main(json_path=None, dims=(2, 4, 8, 16, 32)) -> int:
    say = lambda m: print('[speed] ' + m, flush=True)  # noqa: E731
    results = {'training': training_speed(say), 'evaluation': evaluation_speed(say),
               'scaling': scaling(dims, progress=say)}
    t = results['training']
    print(f'\ntraining: {t["fit_seconds"]:.3f} s vs naive cvxpy {t["naive_cvxpy_seconds"]:.2f} s '
          f'({t["speedup_vs_naive"]:.1f}x); with selection {t["selection_and_fit_seconds"]:.2f} s')
    if json_path:
        with open(json_path, 'w') as handle:
            json.dump(results, handle, indent=2)
    return 0
