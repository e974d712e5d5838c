"""Defaults from the data: bandwidth, regularization and kernel chosen by validation.

Two stages, both scale-free because the data are normalised (``field.py``), so the candidate
grids are the same for every shape and unit:

1. Bandwidth and regularization, per kernel, by leave-one-demonstration-out velocity error of
   the regularised least squares. Each demonstration's normal equations are computed once per
   bandwidth, so every fold and every lambda costs one small linear solve; with a single
   demonstration, its two halves (alternate samples) are the folds.
2. The kernel (when 'auto'): each kernel's best setting is fitted with the contraction
   constraints and integrated from every demonstration's start; the kernel whose rollouts
   stay closest to the demonstrations (the paper's TrajectoryError, normalised units) wins, and
   its fit is the final one (no extra solve).

Stage 1 scores unconstrained fits because they are closed-form; the constraints change the
field mostly away from the data, which stage 2 then judges by rollouts.
"""

import time

import numpy as np
from scipy.integrate import solve_ivp

from cvf_ros.learning.features import KERNELS, RandomFeatureMap, sample_frequencies

BANDWIDTHS = (0.1, 0.15, 0.2, 0.3)
REGULARIZATIONS = (1e-6, 1e-5, 1e-4, 1e-3)
STAGE1_STRIDE = 2          # every second sample: the folds' ranking, not their fit, matters


def normalised_field(fit: dict, kernel: str):
    """The fitted field of ``fit_normalised`` as a callable on normalised states (n,)."""
    fmap = RandomFeatureMap(kernel, fit['omega'], fit['phase'])
    out = fmap.output_weights(fit['theta'])
    omega, phase = fit['omega'], fit['phase']
    act = np.sin if kernel == 'curl_free' else np.cos
    return lambda x: act(omega @ x + phase) @ out


def rollout_error(field, start, positions, times) -> float:
    """Mean distance between a rollout of ``field`` from ``start`` and ``positions``."""
    sol = solve_ivp(lambda _, x: field(x), (times[0], times[-1]), start, t_eval=times,
                    rtol=1e-4, atol=1e-6)
    if sol.y.shape[1] < len(times):        # the integration failed: worst score
        return float('inf')
    return float(np.mean(np.linalg.norm(sol.y.T - positions, axis=1)))


def velocity_cv_scores(data, equilibria, kernel, n_features, bandwidths, regs, seed) -> list:
    """Stage 1: held-out relative velocity error for each (bandwidth, lambda)."""
    from cvf_ros.learning.field import scalar_features

    n = data.positions.shape[1]
    if data.n_demos > 1:
        groups = [np.arange(s.start, s.stop)[::STAGE1_STRIDE] for s in data.demo_slices]
    else:
        idx = np.arange(data.n_samples)
        groups = [idx[0::2], idx[1::2]]
    scores = []
    for bandwidth in bandwidths:
        omega, phase = sample_frequencies(n, scalar_features(kernel, n_features, n),
                                          bandwidth, seed)
        fmap = RandomFeatureMap(kernel, omega, phase)
        basis = fmap.equilibrium_basis(equilibria)
        parts = []
        for g in groups:
            G, h, yy = fmap.normal_equations(data.positions[g], data.velocities[g])
            parts.append((basis.T @ G @ basis, basis.T @ h, yy))
        G_all = sum(p[0] for p in parts)
        h_all = sum(p[1] for p in parts)
        yy_all = sum(p[2] for p in parts)
        for reg in regs:
            error = 0.0
            for G_i, h_i, yy_i in parts:
                G_tr, h_tr, yy_tr = G_all - G_i, h_all - h_i, yy_all - yy_i
                q = np.linalg.solve(G_tr / yy_tr + reg * np.eye(len(h_tr)), h_tr / yy_tr)
                error += max(q @ G_i @ q - 2 * h_i @ q + yy_i, 0.0)
            scores.append({'kernel': kernel, 'bandwidth': float(bandwidth),
                           'regularization': float(reg),
                           'velocity_error': float(np.sqrt(error / yy_all))})
    return scores


def select_and_fit(estimator, data, equilibria, points, fit_fn) -> tuple:
    """Choose the free settings of ``estimator`` and return ``(final fit, selection report)``.

    Args:
        estimator: the ContractingVectorField whose None/'auto' settings are to be chosen.
        data: NormalisedData of the demonstrations.
        equilibria: (k, n) normalised equilibria.
        points: (m, n) normalised contraction points.
        fit_fn: callable(kernel, bandwidth, regularization) -> fit dict (``fit_normalised``).
    """
    start = time.perf_counter()
    kernels = KERNELS if estimator.kernel == 'auto' else (estimator.kernel,)
    bandwidths = BANDWIDTHS if estimator.bandwidth is None else (estimator.bandwidth,)
    regs = REGULARIZATIONS if estimator.regularization is None else (estimator.regularization,)
    stage1, best = [], {}
    for kernel in kernels:
        scores = velocity_cv_scores(data, equilibria, kernel, estimator.n_features,
                                    bandwidths, regs, estimator.seed)
        stage1.extend(scores)
        best[kernel] = min(scores, key=lambda s: s['velocity_error'])
        estimator._say(f'  {kernel}: bandwidth={best[kernel]["bandwidth"]:g} '
                       f'lambda={best[kernel]["regularization"]:g} (held-out velocity error '
                       f'{best[kernel]["velocity_error"]:.3f})')
    stage2, fits = [], {}
    for kernel in kernels:
        choice = best[kernel]
        fit = fit_fn(kernel, choice['bandwidth'], choice['regularization'])
        fits[kernel] = fit
        if len(kernels) == 1:
            break
        field = normalised_field(fit, kernel)
        errors = [rollout_error(field, data.positions[s.start], data.positions[s], t)
                  for s, t in zip(data.demo_slices, data.times)]
        stage2.append({'kernel': kernel, 'trajectory_error': float(np.mean(errors))})
        estimator._say(f'  {kernel}: rollout error {stage2[-1]["trajectory_error"]:.4f}')
    kernel = (min(stage2, key=lambda s: s['trajectory_error'])['kernel'] if stage2
              else kernels[0])
    report = {'kernel': kernel, 'bandwidth': best[kernel]['bandwidth'],
              'regularization': best[kernel]['regularization'], 'velocity_cv': stage1,
              'kernel_rollouts': stage2, 'time': time.perf_counter() - start}
    return fits[kernel], report
