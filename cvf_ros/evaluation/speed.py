"""
Speed benchmark (``cvf benchmark --speed``): training, scaling and field evaluation.

Every figure is printed with its ratio to a baseline measured in the same run, because these
machines are noisy:

- training a LASA shape (200 features, 250 contraction points, default solver accuracy): the
  constrained fit (``fit_normalised``) with the compact cone program on SCS (the estimator's
  default) and on Clarabel, of the demonstrations' average with the contraction tube (the
  estimator's default) and of all 4 x 1000 samples; the latter against the paper's problem
  written the obvious way in cvxpy (the least-squares sum over every sample as a cvxpy
  expression, one ``>>`` LMI per point, SCS at the same tolerance); the estimator's whole
  ``fit`` and hyperparameter selection are reported beside it;
- the scaling study of the paper: the S shape embedded in a random 2-D subspace of R^n, our
  interior-point method (``solve_ipm``) against Clarabel (lazy LMIs from n = 20) and the
  paper's solver (SCS, 6000 iterations) where the latter finishes in reasonable time; each
  row runs in a fresh process so that its peak memory is its own;
- field evaluation, one state and batches: ``FieldEvaluator`` against the estimator's own
  ``__call__`` and a textbook design-matrix evaluation; a LASA rollout with each, beside the
  paper's IntegrationSpeed;
- training in 3-D and 6-D, the default selection included: a 3-D pick-to-place motion
  (``pick_and_place``) and LASA shapes embedded in R^n (``lasa_in``); the estimator's defaults
  (``solver='auto'``, stage 2 on worker processes) against the previous ones (SCS, stage 2
  in this process), the region's share of the fit, and the selection's time against its
  number of candidates; ``cvf train`` as a whole process on a bag of the 3-D motion and on
  LASA Angle, against ``--solver scs``;
- the control loop: ``python -m cvf_ros.evaluation.loop_benchmark`` in a subprocess (policy_node at
  1 kHz across processes over DDS, a retrain running, with its same-run busy-loop baseline of
  the machine's stalls); skipped with a message where rclpy is not installed. This module does
  not import rclpy.
"""

from concurrent.futures import ProcessPoolExecutor
import importlib.util
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time

from cvf_ros.data.lasa import load_lasa
from cvf_ros.learning.fast_eval import FieldEvaluator
from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
from cvf_ros.learning.field import ContractingVectorField, DEFAULT_TUBE_RADIUS
from cvf_ros.learning.fitting import fit_normalised, NormalisedData
import numpy as np

TRAINING = {'kernel': 'curl_free', 'n_features': 200, 'bandwidth': 0.3,
            'regularization': 1e-4, 'n_contraction_points': 250}
PAPER_TRAINING_SECONDS = (22.6, 25.2)
PAPER_INTEGRATION_SECONDS = 0.04        # the paper's CVF IntegrationSpeed on Angle
BASELINE_MAX_DIMS = 8                   # SCS: n = 16 31 s, n = 32 over 14 min (not run here)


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


def constrained_fit(demos, solver='scs', eps=1e-4, max_iters=20000, seed=0, average=True,
                    tube_radius=DEFAULT_TUBE_RADIUS, **settings):
    """
    One constrained fit as ``ContractingVectorField.fit`` does it, without the extras.

    Normalisation, contraction points and ``fit_normalised``; no selection, no certification.
    ``average``: fit the demonstrations' phase-aligned average (the estimator's default for
    repetitions of one motion, the paper's protocol); False fits all their samples.
    ``tube_radius`` as the estimator's. Returns the fit dict of ``fit_normalised``.
    """
    s = dict(TRAINING, **settings)
    n = demos[0].n_dims
    goal = np.mean([d.positions[-1] for d in demos], axis=0)
    data = NormalisedData.from_demonstrations(demos, goal)
    if average:
        data = data.averaged(demos)
    points = data.contraction_points(s['n_contraction_points'], np.random.default_rng(seed),
                                     tube_radius)
    return fit_normalised(data, np.zeros((1, n)), points, s['kernel'], s['n_features'],
                          s['bandwidth'], s['regularization'], 0.1, seed, solver=solver,
                          eps=eps, max_iters=max_iters)


def training_speed(progress=print, repeat=3) -> dict:
    """Return the training figures (seconds, iterations, ratio to naive cvxpy)."""
    demos = load_lasa('Angle')[:4]
    out = {}
    # The default protocol (the average, contraction tube), then all samples (average=False).
    for prefix, average, tube in (('', True, DEFAULT_TUBE_RADIUS), ('all_samples_', False, 0.0)):
        for solver in ('scs', 'clarabel'):
            solves = []       # the cone program's own share: built and solved (solve_time)

            def one_fit():
                fit = constrained_fit(demos, solver=solver, average=average, tube_radius=tube)
                solves.append(fit['report']['solve_time'])
                return fit
            seconds, fit = _timed(one_fit, repeat=repeat)
            r = fit['report']
            out[prefix + solver] = {
                'fit_seconds': seconds, 'solve_seconds': min(solves),
                'iterations': r['solver_iterations'],
                'status': r['solver_status'], 'fit_error': r['fit_error'],
                'max_constraint_eigenvalue': r['max_constraint_eigenvalue'],
                'max_slack': r['max_slack']}
            progress(f'fit{" of all samples" if prefix else ""} ({solver}): {seconds:.3f} s '
                     f'(solve {min(solves):.3f} s), {r["solver_iterations"]} iterations, '
                     f'{r["solver_status"]}, fit error {r["fit_error"]:.4f}, max eig(Sym J) '
                     f'{r["max_constraint_eigenvalue"]:+.4f} (tau 0.1), max slack '
                     f'{r["max_slack"]:.1e}')
    estimator, _ = _timed(lambda: ContractingVectorField(**TRAINING).fit(demos))
    progress(f'ContractingVectorField.fit (fit and what the estimator adds): {estimator:.3f} s')
    select, field = _timed(lambda: ContractingVectorField(n_features=200).fit(demos))
    selection = field.fit_report_['selection']['time']
    progress(f'with selection: {select:.3f} s (selection itself {selection:.3f} s)')
    naive, status = _timed(lambda: naive_cvxpy_fit(demos))
    progress(f'naive cvxpy: {naive:.3f} s ({status})')
    out.update({
        'fit_seconds': out['scs']['fit_seconds'],
        'estimator_fit_seconds': estimator, 'selection_seconds': selection,
        'selection_and_fit_seconds': select, 'naive_cvxpy_seconds': naive,
        'naive_cvxpy_status': status,
        # The naive program fits all samples: compared with our fit of the same program.
        'speedup_vs_naive': naive / out['all_samples_scs']['fit_seconds'],
        'speedup_clarabel_vs_naive': naive / out['all_samples_clarabel']['fit_seconds'],
        'paper_training_seconds': list(PAPER_TRAINING_SECONDS)})
    return out


def lasa_in(shape: str, n: int, seed: int = 0) -> list:
    """Return a LASA shape's first 4 demonstrations in a random 2-D subspace of R^n."""
    from cvf_ros.learning.demonstrations import Demonstration

    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((n, 2)))
    return [Demonstration(d.positions @ basis.T, d.times, d.velocities @ basis.T)
            for d in load_lasa(shape)[:4]]


def s_shape_in(n: int, seed: int = 0) -> list:
    """Return LASA's S shape in a random 2-D subspace of R^n (the paper's scaling study)."""
    return lasa_in('Sshape', n, seed)


def pick_and_place(n_demos: int = 4, seed: int = 0, rate_hz: float = 100.0,
                   duration: float = 3.3, noise: float = 5e-4) -> list:
    """
    Minimum-jerk pick-to-place motions in metres: 0.65 m from start to goal, a 0.25 m lift.

    ``n_demos`` demonstrations at ``rate_hz`` of ``duration`` s each (331 samples at the
    defaults), start points scattered by 2 cm (s.d.), the lift by 3 %, ``noise`` m (s.d.)
    of sensor noise on every coordinate.
    """
    from cvf_ros.learning.demonstrations import Demonstration

    rng = np.random.default_rng(seed)
    goal = np.array([0.55, 0.25, 0.10])
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate_hz)
    s = t / duration
    phase = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    demos = []
    for _ in range(n_demos):
        start = np.array([0.30, -0.35, 0.12]) + rng.normal(0.0, 0.02, 3)
        path = start + (goal - start) * phase[:, None]
        path[:, 2] += 0.25 * np.sin(np.pi * phase) ** 2 * (1.0 + rng.normal(0.0, 0.03))
        demos.append(Demonstration(path + rng.normal(0.0, noise, path.shape), t))
    return demos


def scaling_row(n: int, D: int, solver: str) -> dict:
    """Fit the embedded S shape once (run in a fresh process: peak RSS is this fit's)."""
    demos = s_shape_in(n)
    max_iters = 6000 if solver == 'scs' else 20000
    # All samples, no tube: the program of the paper's scaling study, comparable across runs.
    seconds, fit = _timed(lambda: constrained_fit(
        demos, solver=solver, max_iters=max_iters, n_features=D, average=False,
        tube_radius=0.0))
    r = fit['report']
    return {'n': n, 'D': D, 'solver': solver, 'seconds': seconds,
            'iterations': r['solver_iterations'], 'rounds': r['solver_rounds'],
            'cone_rows': r['cone_rows'], 'status': r['solver_status'],
            'primal_residual': r['primal_residual'], 'dual_residual': r['dual_residual'],
            'fit_error': r['fit_error'], 'max_slack': r['max_slack'],
            'max_constraint_eigenvalue': r['max_constraint_eigenvalue'],
            'peak_rss_mb': peak_rss_mb()}


def peak_rss_mb() -> float:
    """Peak resident memory of this process (VmHWM: unlike ru_maxrss, not the parent's)."""
    try:
        with open('/proc/self/status') as handle:
            for line in handle:
                if line.startswith('VmHWM:'):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _in_fresh_process(fn, *args):
    context = multiprocessing.get_context('spawn')
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        return pool.submit(fn, *args).result()


SCALING_DIMS = (2, 3, 4, 6, 8, 16, 32)
SCALING_FEATURES = (100, 200, 300, 400, 500)


def scaling(dims=SCALING_DIMS, features=SCALING_FEATURES, progress=print,
            baseline_max_dims=BASELINE_MAX_DIMS) -> list:
    """Scaling rows: ours (``solve_ipm``) and Clarabel for every (n, D), SCS up to n = 8."""
    rows = []
    sweep = [(4, D) for D in features if not (D == 300 and 4 in dims)]
    for n, D in [(n, 300) for n in dims] + sweep:
        row = _in_fresh_process(scaling_row, n, D, 'ipm')
        row['clarabel'] = _in_fresh_process(scaling_row, n, D, 'clarabel')
        row['speedup_vs_clarabel'] = row['clarabel']['seconds'] / row['seconds']
        if n <= baseline_max_dims:
            row['baseline'] = _in_fresh_process(scaling_row, n, D, 'scs')
            row['speedup_vs_scs'] = row['baseline']['seconds'] / row['seconds']
        rows.append(row)
        cl, base = row['clarabel'], row.get('baseline')
        against = (f'; SCS {base["seconds"]:.2f} s, {base["iterations"]} it, '
                   f'{base["peak_rss_mb"]:.0f} MB ({row["speedup_vs_scs"]:.1f}x)' if base
                   else '')
        progress(f'n={n:2d} D={D}: {row["seconds"]:.2f} s, {row["iterations"]} iterations, '
                 f'{row["status"]}, fit error {row["fit_error"]:.3f}, max eig(Sym J) '
                 f'{row["max_constraint_eigenvalue"]:+.4f}, max slack {row["max_slack"]:.3f} '
                 f'(tau 0.1), peak RSS '
                 f'{row["peak_rss_mb"]:.0f} MB; Clarabel {cl["seconds"]:.2f} s, '
                 f'{cl["iterations"]} it in {cl["rounds"]} rounds, {cl["peak_rss_mb"]:.0f} MB '
                 f'({row["speedup_vs_clarabel"]:.1f}x){against}')
    return rows


DIMENSION_CASES = (('pick_and_place', 3), ('Sshape', 3), ('Sshape', 6), ('Sshape', 8))
PREVIOUS_DEFAULT_MAX_DIMS = 3     # SCS baselines beyond: 141 s at n = 6 (not run here)
FIXED_8D = {'kernel': 'curl_free', 'bandwidth': 0.15, 'regularization': 1e-6,
            'n_features': 300}
FIXED_2D = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4}


def demonstrations_for(name: str, n: int) -> list:
    """``pick_and_place()`` for 'pick_and_place' (n = 3), else ``lasa_in(name, n)``."""
    return pick_and_place() if name == 'pick_and_place' else lasa_in(name, n)


def estimator_fit(demos, workers=None, **settings) -> dict:
    """One ``ContractingVectorField(**settings).fit`` with its timings and LMI figures."""
    from cvf_ros.learning import selection

    saved = selection.MAX_WORKERS
    selection.MAX_WORKERS = workers
    try:
        seconds, field = _timed(lambda: ContractingVectorField(**settings).fit(demos))
    finally:
        selection.MAX_WORKERS = saved
    r = field.fit_report_
    chosen = r.get('selection') or {}
    return {'seconds': seconds, 'selection_seconds': chosen.get('time', 0.0),
            'candidates': len(chosen.get('rollout_scores') or []) or 1,
            'region_seconds': r['region']['seconds'], 'solver': r['solver'],
            'kernel': field.kernel_, 'bandwidth': field.bandwidth_,
            'regularization': field.regularization_, 'fit_error': r['fit_error'],
            'max_constraint_eigenvalue': r['max_constraint_eigenvalue'],
            'max_slack': r['max_slack'], 'solve_seconds': r['solve_time'],
            'rollout_errors': [row['trajectory_error'] for row in
                               chosen.get('rollout_scores') or []]}


def dimension_speed(progress=print, cases=DIMENSION_CASES) -> dict:
    """
    Time default fits (selection included) in 3-D to 8-D, each beside the previous defaults.

    Ours: the estimator's defaults. Baseline, same run: SCS (the previous default) with stage
    2 in this process up to ``PREVIOUS_DEFAULT_MAX_DIMS``, beyond it ``solver='clarabel'``
    (the previous advice for large n), also in this process. Then one 8-D fit with fixed
    settings (``FIXED_8D``) against SCS, and the 3-D selection's time against its number of
    candidates (1, 4 and 8: all settings given, the kernel given, all chosen).
    """
    from cvf_ros.learning.selection import usable_cpus

    out = {'usable_cpus': usable_cpus(), 'cases': []}
    progress(f'CPUs idle for stage 2 workers now: {out["usable_cpus"]}')

    def say(label, r):
        progress(f'{label}: {r["seconds"]:.2f} s (selection {r["selection_seconds"]:.2f} s, '
                 f'{r["candidates"]} candidates; region {r["region_seconds"]:.2f} s = '
                 f'{100 * r["region_seconds"] / r["seconds"]:.0f} %), {r["solver"]}, '
                 f'{r["kernel"]} {r["bandwidth"]:g} {r["regularization"]:g}, max eig(Sym J) '
                 f'{r["max_constraint_eigenvalue"]:+.4f}, max slack {r["max_slack"]:.1e}')

    for name, n in cases:
        demos = demonstrations_for(name, n)
        ours = estimator_fit(demos)
        previous = 'scs' if n <= PREVIOUS_DEFAULT_MAX_DIMS else 'clarabel'
        base = estimator_fit(demos, workers=1, solver=previous)
        case = {'name': name, 'n': n, 'ours': ours, 'baseline': base,
                'baseline_solver': previous, 'speedup': base['seconds'] / ours['seconds']}
        out['cases'].append(case)
        say(f'{name} n={n} default fit', ours)
        say(f'  previous ({previous}, one process)', base)
    demos = lasa_in('Sshape', 8)
    out['fixed_8d'] = {'ours': estimator_fit(demos, **FIXED_8D),
                       'baseline': estimator_fit(demos, solver='scs', **FIXED_8D)}
    say('Sshape n=8 D=300 fixed settings', out['fixed_8d']['ours'])
    say('  SCS', out['fixed_8d']['baseline'])
    # 2-D with the settings given: the fit is short, so the region is its largest share.
    demos = load_lasa('Angle')[:4]
    out['fixed_2d'] = {'ours': estimator_fit(demos, **FIXED_2D),
                       'baseline': estimator_fit(demos)}
    say('LASA Angle, settings given', out['fixed_2d']['ours'])
    say('  the default fit', out['fixed_2d']['baseline'])
    demos = pick_and_place()
    counts = []
    for settings in ({'kernel': 'gaussian_separable', 'bandwidth': 0.1, 'regularization': 1e-4},
                     {'kernel': 'gaussian_separable'}, {}):
        r = estimator_fit(demos, **settings)
        counts.append(r)
        progress(f'3-D selection, {r["candidates"]} candidates: {r["selection_seconds"]:.2f} s '
                 f'({r["selection_seconds"] / r["candidates"]:.2f} s a candidate)')
    out['candidates'] = counts
    return out


def whole_process(progress=print) -> dict:
    """
    ``cvf train`` as a user runs it, in a subprocess: a 3-D bag and LASA Angle.

    Baselines in the same run: ``--solver scs`` (the previous default; 3-D) and the process
    doing only its imports (what any ``cvf train`` costs before it reads data).
    """
    from cvf_ros.data.bags import write_path_bag

    out = {}
    with tempfile.TemporaryDirectory() as work:
        bag = os.path.join(work, 'pick_and_place')
        write_path_bag(bag, '/demonstrations', pick_and_place(), dims=('x', 'y', 'z'))
        train = [sys.executable, '-m', 'cvf_ros.cli', 'train', '--out',
                 os.path.join(work, 'model.npz')]
        runs = {
            'imports': [sys.executable, '-c', 'import cvf_ros.cli, cvf_ros.learning.field, '
                        'cvf_ros.data.bags'],
            'bag_3d': train + ['--bag', bag, '--topic', '/demonstrations'],
            'bag_3d_scs': train + ['--bag', bag, '--topic', '/demonstrations', '--solver',
                                   'scs'],
            'lasa_angle': train + ['--lasa', 'Angle']}
        for key, command in runs.items():
            # Output to a file, not a pipe: the time ends when the command returns, as a shell
            # waits for it (a pipe's reader also waits for the workers' fork server, which
            # holds the pipe open while it tears down after the command has exited).
            with tempfile.TemporaryFile() as output:
                start = time.perf_counter()
                done = subprocess.run(command, stdout=output, stderr=output)
                out[key] = time.perf_counter() - start
                if done.returncode != 0:
                    output.seek(0)
                    tail = output.read().decode(errors='replace').strip()[-300:]
                    progress(f'{key}: failed ({done.returncode}): {tail}')
                    out[key] = float('nan')
    progress(f'cvf train --bag (3-D, {sum(d.n_samples for d in pick_and_place())} samples): '
             f'{out["bag_3d"]:.2f} s whole process (--solver scs {out["bag_3d_scs"]:.2f} s, '
             f'{out["bag_3d_scs"] / out["bag_3d"]:.1f}x); cvf train --lasa Angle '
             f'{out["lasa_angle"]:.2f} s; imports alone {out["imports"]:.2f} s')
    return out


def _cpu_seconds(fn) -> float:
    """CPU seconds (all threads) that ``fn()`` takes: what wall time is on an idle core."""
    start = time.process_time()
    fn()
    return time.process_time() - start


def evaluation_speed(progress=print) -> dict:
    """One-state and batch evaluation, and a LASA rollout, fast evaluator vs baselines."""
    from cvf_ros.evaluation.rollout import rollout

    demos = load_lasa('Angle')[:4]
    field = ContractingVectorField(kernel='curl_free', bandwidth=0.3, regularization=1e-4,
                                   n_contraction_points=50).fit(demos)
    fast = FieldEvaluator(field)
    x = demos[0].positions[100].copy()
    buffer = np.empty(field.n_dims_)

    def per_call(fn, calls):
        best = float('inf')
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            best = min(best, (time.perf_counter() - start) / calls)
        return best

    single = per_call(lambda: fast.one(x, buffer), 20000)
    estimator_single = per_call(lambda: field(x), 20000)
    # Textbook evaluation Phi(x)^T theta with the full design matrix.
    fmap = RandomFeatureMap(field.kernel_, field.omega_, field.phase_)
    xn = ((x - field.goal_) / field.length_scale_)[None]
    naive_single = per_call(lambda: fmap.design(xn)[0] @ field.theta_, 2000)
    X = np.random.default_rng(0).uniform(-40, 40, size=(1_000_000, 2))
    out = np.empty_like(X)
    batch, _ = _timed(lambda: fast.batch(X, out), repeat=5)
    one_thread = FieldEvaluator(field, threads=1)
    batch_1, _ = _timed(lambda: one_thread.batch(X, out), repeat=3)
    cpu_1 = min(_cpu_seconds(lambda: one_thread.batch(X, out)) for _ in range(3))
    estimator_batch, ref = _timed(lambda: field(X), repeat=3)
    relative = float(np.max(np.abs(fast.batch(X) - ref)) / np.max(np.abs(ref)))
    libm = FieldEvaluator(field, half_angle=False)      # numpy's scalar float64 cos/sin
    batch_libm, _ = _timed(lambda: libm.batch(X, out), repeat=3)
    libm.close()
    single_precision = FieldEvaluator(field, batch_dtype=np.float32)
    batch_32, _ = _timed(lambda: single_precision.batch(X, out), repeat=5)
    relative_32 = float(np.max(np.abs(single_precision.batch(X) - ref)) / np.max(np.abs(ref)))
    single_precision.close()
    d = demos[0]
    t_eval = d.times - d.times[0]
    integ, _ = _timed(lambda: rollout(fast, d.positions[0], d.duration, t_eval=t_eval),
                      repeat=5)
    estimator_integ, _ = _timed(lambda: rollout(field, d.positions[0], d.duration,
                                                t_eval=t_eval), repeat=5)
    fast.close()
    result = {
        'single_state_us': single * 1e6, 'estimator_single_state_us': estimator_single * 1e6,
        'naive_single_state_us': naive_single * 1e6,
        'batch_states_per_s': len(X) / batch, 'batch_threads': fast.threads,
        'batch_half_angle': fast.half_angle, 'batch_libm_states_per_s': len(X) / batch_libm,
        'batch_one_thread_states_per_s': len(X) / batch_1,
        'batch_states_per_cpu_second': len(X) / cpu_1,
        'estimator_batch_states_per_s': len(X) / estimator_batch,
        'batch_max_relative_difference': relative,
        'batch_float32_states_per_s': len(X) / batch_32,
        'batch_float32_max_relative_difference': relative_32,
        'lasa_rollout_seconds': integ, 'estimator_lasa_rollout_seconds': estimator_integ,
        'paper_integration_speed_seconds': PAPER_INTEGRATION_SECONDS}
    progress(f'one state: {single * 1e6:.2f} us (estimator {estimator_single * 1e6:.2f} us, '
             f'{estimator_single / single:.1f}x; textbook design matrix '
             f'{naive_single * 1e6:.2f} us, {naive_single / single:.1f}x)')
    progress(f'batch: {len(X) / batch:.3g} states/s with {fast.threads} threads, '
             f'{len(X) / batch_1:.3g} with 1, {len(X) / cpu_1:.3g} per CPU second (estimator '
             f'{len(X) / estimator_batch:.3g}, '
             f'{estimator_batch / batch:.1f}x; libm cos/sin {len(X) / batch_libm:.3g}, '
             f'{batch_libm / batch:.1f}x); half-angle {fast.half_angle}, max relative '
             f'difference {relative:.1e}')
    progress(f'batch in float32: {len(X) / batch_32:.3g} states/s, max relative difference '
             f'{relative_32:.1e}')
    progress(f'LASA rollout: {integ * 1e3:.1f} ms (estimator {estimator_integ * 1e3:.1f} ms, '
             f'{estimator_integ / integ:.1f}x; paper {PAPER_INTEGRATION_SECONDS} s, '
             f'{PAPER_INTEGRATION_SECONDS / integ:.0f}x)')
    return result


def format_table(results) -> str:
    """Markdown table of the figures and their same-run baselines."""
    t, e = results['training'], results['evaluation']
    lines = ['| figure | ours | baseline (same run) | ratio | target |', '|---|---|---|---|---|']
    for solver, label in (('scs', 'SCS (default: the average, tube)'),
                          ('clarabel', 'Clarabel (the average, tube)')):
        ours, every = t[solver], t['all_samples_' + solver]
        lines.append(f'| LASA fit, {label} | {ours["fit_seconds"]:.3f} s (solve '
                     f'{ours["solve_seconds"]:.3f} s), '
                     f'{ours["iterations"]} it | all samples, {label.split()[0]} '
                     f'{every["fit_seconds"]:.3f} s | '
                     f'{ours["fit_seconds"] / every["fit_seconds"]:.1f}x the time | <= 0.5 s |')
    lines += [
        f'| LASA fit of all samples, SCS / Clarabel | '
        f'{t["all_samples_scs"]["fit_seconds"]:.3f} s, '
        f'{t["all_samples_scs"]["iterations"]} it / '
        f'{t["all_samples_clarabel"]["fit_seconds"]:.3f} s | naive cvxpy (all samples) '
        f'{t["naive_cvxpy_seconds"]:.1f} s | {t["speedup_vs_naive"]:.0f}x / '
        f'{t["speedup_clarabel_vs_naive"]:.0f}x | >= 10x |',
        f'| estimator fit (incl. extras) | {t["estimator_fit_seconds"]:.3f} s | paper '
        f'{PAPER_TRAINING_SECONDS[0]}-{PAPER_TRAINING_SECONDS[1]} s | '
        f'{PAPER_TRAINING_SECONDS[0] / t["estimator_fit_seconds"]:.0f}x | |',
        f'| selection with the kept fit (whole fit) | {t["selection_seconds"]:.2f} s '
        f'({t["selection_and_fit_seconds"]:.2f} s) | one fit {t["fit_seconds"]:.2f} s | '
        f'{t["selection_seconds"] / t["fit_seconds"]:.1f}x | <= 5 s |',
        f'| one state | {e["single_state_us"]:.2f} us | estimator '
        f'{e["estimator_single_state_us"]:.2f} us | '
        f'{e["estimator_single_state_us"] / e["single_state_us"]:.1f}x | <= 5 us |',
        f'| batch{" (tan half-angle)" if e.get("batch_half_angle") else ""} | '
        f'{e["batch_states_per_s"]:.3g} states/s ({e["batch_threads"]} threads; '
        f'1 thread {e["batch_one_thread_states_per_s"]:.3g}; per CPU second '
        f'{e["batch_states_per_cpu_second"]:.3g}; relative error '
        f'{e["batch_max_relative_difference"]:.1e}) | estimator '
        f'{e["estimator_batch_states_per_s"]:.3g}; libm cos '
        f'{e.get("batch_libm_states_per_s", float("nan")):.3g} | '
        f'{e["batch_states_per_s"] / e["estimator_batch_states_per_s"]:.1f}x | >= 1e6 |',
        f'| batch, float32 | {e["batch_float32_states_per_s"]:.3g} states/s (relative '
        f'error {e["batch_float32_max_relative_difference"]:.1e}) | estimator '
        f'{e["estimator_batch_states_per_s"]:.3g} | '
        f'{e["batch_float32_states_per_s"] / e["estimator_batch_states_per_s"]:.1f}x '
        f'| >= 1e6 |',
        f'| LASA rollout | {e["lasa_rollout_seconds"] * 1e3:.1f} ms | estimator '
        f'{e["estimator_lasa_rollout_seconds"] * 1e3:.1f} ms; paper '
        f'{PAPER_INTEGRATION_SECONDS * 1e3:.0f} ms | '
        f'{e["estimator_lasa_rollout_seconds"] / e["lasa_rollout_seconds"]:.1f}x | |']
    c = results.get('control_loop')
    if c:
        m = c.get('machine_stalls') or {}
        lines.append(
            f'| control loop, policy_node at {c["rate_hz"]:g} Hz, retrain running | '
            f'{c["achieved_rate_hz"]:.1f} Hz; period error p50 / p99 '
            f'{c["period_error_ms"]["p50"]:.2f} / {c["period_error_ms"]["p99"]:.2f} ms; '
            f'pose -> command p99 {c["pose_to_command_ms"]["p99"]:.2f} ms | a lone busy loop '
            f'(same run): {100 * m.get("stalled_fraction", float("nan")):.1f} % of the time in '
            f'gaps > 1 ms, largest {m.get("max_gap_ms", float("nan")):.0f} ms | | '
            f'p99 <= 2 ms |')
    lines += _dimension_lines(results)
    if results.get('scaling'):
        lines += ['', '| n | D | ours (interior point) | iterations | status | fit error | '
                  'max eig(Sym J) / max slack | peak RSS | Clarabel (same run) | '
                  'Clarabel / ours | SCS, 6000 it cap | SCS / ours |',
                  '|---|---|---|---|---|---|---|---|---|---|---|---|']
        for r in results['scaling']:
            b, cl = r.get('baseline'), r.get('clarabel')
            base = (f'{b["seconds"]:.2f} s, {b["iterations"]} it, {b["status"]}, '
                    f'{b["peak_rss_mb"]:.0f} MB' if b else 'not run')
            ratio = f'{r["speedup_vs_scs"]:.1f}x' if b else '-'
            clar = (f'{cl["seconds"]:.2f} s, {cl["iterations"]} it / {cl["rounds"]} rounds, '
                    f'{cl["peak_rss_mb"]:.0f} MB' if cl else 'not run')
            clar_ratio = f'{r["speedup_vs_clarabel"]:.1f}x' if cl else '-'
            lines.append(f'| {r["n"]} | {r["D"]} | {r["seconds"]:.2f} s | {r["iterations"]} | '
                         f'{r["status"]} | {r["fit_error"]:.3f} | '
                         f'{r["max_constraint_eigenvalue"]:+.4f} / {r["max_slack"]:.3f} | '
                         f'{r["peak_rss_mb"]:.0f} MB | {clar} | {clar_ratio} | {base} | '
                         f'{ratio} |')
    return '\n'.join(lines)


def _dimension_lines(results) -> list:
    """Tables of ``dimension_speed`` and ``whole_process`` (none if they were not run)."""
    lines = []
    w, d = results.get('whole_process'), results.get('dimensions')
    if w:
        lines += ['', '| cvf train, whole process | ours | baseline (same run) | ratio | '
                  'target |', '|---|---|---|---|---|',
                  f'| 3-D bag (pick-to-place, 4 demonstrations) | {w["bag_3d"]:.2f} s | '
                  f'--solver scs {w["bag_3d_scs"]:.2f} s | '
                  f'{w["bag_3d_scs"] / w["bag_3d"]:.1f}x | <= 3 s |',
                  f'| --lasa Angle | {w["lasa_angle"]:.2f} s | imports alone '
                  f'{w["imports"]:.2f} s | | <= 3 s |']
    if not d:
        return lines
    lines += ['', f'| default fit (stage 2 workers: {d["usable_cpus"]}) | ours | solver | '
              'selection | region (share) | max eig(Sym J) | baseline (same run) | ratio |',
              '|---|---|---|---|---|---|---|---|']

    def row(label, r, base, base_label):
        return (f'| {label} | {r["seconds"]:.2f} s | {r["solver"]} | '
                f'{r["selection_seconds"]:.2f} s, {r["candidates"]} candidates | '
                f'{r["region_seconds"]:.2f} s ({100 * r["region_seconds"] / r["seconds"]:.0f} '
                f'%) | {r["max_constraint_eigenvalue"]:+.4f} | {base_label} '
                f'{base["seconds"]:.2f} s, region {base["region_seconds"]:.2f} s, max eig '
                f'{base["max_constraint_eigenvalue"]:+.4f} | '
                f'{base["seconds"] / r["seconds"]:.1f}x |')

    for c in d['cases']:
        label = ('pick-to-place, n = 3' if c['name'] == 'pick_and_place'
                 else f'{c["name"]} in R^{c["n"]}')
        lines.append(row(label, c['ours'], c['baseline'],
                         f'{c["baseline_solver"]}, one process:'))
    f = d['fixed_8d']
    lines.append(row('Sshape in R^8, D = 300, settings given', f['ours'], f['baseline'], 'SCS:'))
    f = d.get('fixed_2d')
    if f:
        lines.append(row('LASA Angle (n = 2), settings given', f['ours'], f['baseline'],
                         'the default fit:'))
    lines += ['', '| 3-D selection | selection | per candidate |', '|---|---|---|']
    for r in d['candidates']:
        lines.append(f'| {r["candidates"]} candidate{"s" * (r["candidates"] > 1)} | '
                     f'{r["selection_seconds"]:.2f} s | '
                     f'{r["selection_seconds"] / r["candidates"]:.2f} s |')
    return lines


def plot_scaling(results, path: str) -> None:
    """Log-log plot of the scaling rows: seconds against n (D = 300) and against D (n = 4)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    rows = results['scaling']
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, pick, key, label in ((axes[0], lambda r: r['D'] == 300, 'n', 'dimension n (D = 300)'),
                                 (axes[1], lambda r: r['n'] == 4, 'D', 'features D (n = 4)')):
        chosen = sorted((r for r in rows if pick(r)), key=lambda r: r[key])
        for name, get in (('ours (interior point)', lambda r: r),
                          ('Clarabel', lambda r: r.get('clarabel')),
                          ('SCS', lambda r: r.get('baseline'))):
            points = [(r[key], get(r)['seconds']) for r in chosen if get(r)]
            if points:
                ax.loglog(*zip(*points), 'o-', label=name)
        ax.set_xticks([r[key] for r in chosen])
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel('one fit, s')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend()
    fig.suptitle('One fit of the embedded S shape, all samples (docs/speed.md)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def control_loop(progress=print, timeout: float = 300.0):
    """Run the loop benchmark; return its figures (dict), None without rclpy or on failure."""
    if importlib.util.find_spec('rclpy') is None:
        progress('control loop: skipped (rclpy is not installed)')
        return None
    with tempfile.TemporaryDirectory() as work:
        out = os.path.join(work, 'loop.json')
        env = dict(os.environ)
        env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        try:
            done = subprocess.run([sys.executable, '-m', 'cvf_ros.evaluation.loop_benchmark',
                                   '--json', out], capture_output=True, text=True,
                                  timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            progress(f'control loop: failed (no result after {timeout:g} s)')
            return None
        if done.returncode != 0 or not os.path.exists(out):
            progress(f'control loop: failed ({done.returncode}): {done.stderr.strip()[-300:]}')
            return None
        with open(out) as handle:
            figures = json.load(handle)
    progress('control loop: ' + done.stdout.split('\n{')[0].strip())
    return figures


def main(json_path=None, dims=SCALING_DIMS, features=SCALING_FEATURES, plot_path=None) -> int:
    """Run every part, print the figures and the table, write the JSON and plot if asked."""
    say = lambda m: print('[speed] ' + m, flush=True)  # noqa: E731
    results = {'training': training_speed(say), 'evaluation': evaluation_speed(say)}
    results['dimensions'] = dimension_speed(say)
    results['whole_process'] = whole_process(say)
    results['scaling'] = scaling(dims, features, progress=say)
    results['control_loop'] = control_loop(say)
    print('\n' + format_table(results))
    if json_path:
        with open(json_path, 'w') as handle:
            json.dump(results, handle, indent=2)
        plot_scaling(results, plot_path or os.path.splitext(json_path)[0] + '_scaling.png')
    return 0
