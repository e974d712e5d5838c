"""Defaults from the data: kernel, bandwidth and regularization by held-out rollouts.

Each candidate setting is fitted with every demonstration but one held out, the fitted field is
integrated from the held-out demonstration's start for its duration, and the candidate is
scored by the time-aligned trajectory error against it (the paper's TrajectoryError, in
normalised units). With one demonstration only, the demonstration scores itself. Because the
data are normalised (``field.py``), the candidate grids are the same for every shape and unit.
Folds use a smaller contraction sample and a looser solver tolerance than the final fit: the
ranking of candidates, not their exact solution, is what matters here.
"""

import time

import numpy as np
from scipy.integrate import solve_ivp

from cvf_ros.learning.cone_program import SOLVED
from cvf_ros.learning.features import KERNELS, RandomFeatureMap
from cvf_ros.learning.field import fit_normalised

BANDWIDTHS = (0.1, 0.2, 0.3)
REGULARIZATIONS = (1e-6, 1e-4)
FOLD_CONTRACTION_POINTS = 100
FOLD_EPS = 1e-3
MAX_FOLDS = 4


def normalised_field(fit: dict, kernel: str):
    """The fitted field of ``fit_normalised`` as a callable on normalised states (n,)."""
    fmap = RandomFeatureMap(kernel, fit['omega'], fit['phase'])
    out = fmap.output_weights(fit['theta'])
    omega, phase = fit['omega'], fit['phase']
    act = np.sin if kernel == 'curl_free' else np.cos
    return lambda x: act(omega @ x + phase) @ out


def rollout_error(field, start, times) -> float:
    """Mean distance between a rollout of ``field`` from ``start`` and the demonstration."""
    positions, t = times
    sol = solve_ivp(lambda _, x: field(x), (t[0], t[-1]), start, t_eval=t, rtol=1e-4,
                    atol=1e-6)
    if sol.y.shape[1] < len(t):            # integration stopped early: penalise the rest
        return float('inf')
    return float(np.mean(np.linalg.norm(sol.y.T - positions, axis=1)))


def select_hyperparameters(estimator, data, equilibria, points) -> dict:
    """Choose (kernel, bandwidth, regularization) for ``estimator`` from ``data``.

    Settings the user fixed on the estimator are kept; only the free ones are searched.

    Returns:
        dict with the chosen 'kernel', 'bandwidth', 'regularization', the 'scores' of every
        candidate (mean held-out trajectory error, normalised units) and the 'time' taken (s).
    """
    start = time.perf_counter()
    kernels = KERNELS if estimator.kernel == 'auto' else (estimator.kernel,)
    bandwidths = BANDWIDTHS if estimator.bandwidth is None else (estimator.bandwidth,)
    regs = REGULARIZATIONS if estimator.regularization is None else (estimator.regularization,)
    n_demos = data.n_demos
    folds = [[i] for i in range(min(n_demos, MAX_FOLDS))] if n_demos > 1 else [[]]
    rng = np.random.default_rng(estimator.seed)
    scores = []
    for kernel in kernels:
        for bandwidth in bandwidths:
            for reg in regs:
                errors = []
                for held_out in folds:
                    keep = [i for i in range(n_demos) if i not in held_out] or [0]
                    train = data.subset(keep)
                    fold_points = train.contraction_points(
                        min(FOLD_CONTRACTION_POINTS, len(points)), rng)
                    fit = fit_normalised(train, equilibria, fold_points, kernel,
                                         estimator.n_features, bandwidth, reg, estimator.tau,
                                         estimator.seed, estimator.slack_penalty, 'scs',
                                         FOLD_EPS, estimator.max_iters)
                    if fit['result'].status not in SOLVED:
                        errors.append(float('inf'))
                        continue
                    field = normalised_field(fit, kernel)
                    for i in (held_out or [0]):
                        s = data.demo_slices[i]
                        errors.append(rollout_error(field, data.positions[s.start],
                                                    (data.positions[s], data.times[i])))
                scores.append({'kernel': kernel, 'bandwidth': float(bandwidth),
                               'regularization': float(reg),
                               'score': float(np.mean(errors))})
                estimator._say(f'  {kernel} bandwidth={bandwidth:g} lambda={reg:g}: held-out '
                               f'error {scores[-1]["score"]:.4f}')
    best = min(scores, key=lambda s: s['score'])
    return {'kernel': best['kernel'], 'bandwidth': best['bandwidth'],
            'regularization': best['regularization'], 'scores': scores,
            'folds': len(folds), 'time': time.perf_counter() - start}
