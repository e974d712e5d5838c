"""
Defaults from the data: bandwidth, regularization and kernel chosen by validation.

Three stages, all scale-free because the data are normalised (``field.py``), so the candidate
grids are the same for every shape and unit:

1. Regularization, per kernel and bandwidth, by leave-one-demonstration-out velocity error of
   the regularised least squares. Each demonstration's normal equations are computed once per
   bandwidth, so every fold and every lambda costs one small linear solve; with a single
   demonstration, its two halves (alternate samples) are the folds. A fit to the
   demonstrations' average is scored on the demonstrations instead.
2. Kernel and bandwidth by rollouts: each stage-1 winner is fitted exactly as the final fit
   (every contraction point, the estimator's solver and tolerance) and integrated from every
   demonstration's start; per kernel, the bandwidth whose rollouts stay closest to the
   demonstrations (the paper's TrajectoryError, normalised units) is that kernel's candidate.
   Each demonstration's score adds the rollouts from starts displaced across its initial
   direction (``perturbed_errors``: distance to its path, and to the goal at the end): the
   demonstrated starts alone say nothing of how the field behaves off the demonstrations,
   and a robot seldom starts exactly where it was shown.
   A cheaper screen (100 points, tolerance 1e-3) was used before: its ranking differed from the
   full fits' (LASA GShape, seed 4: best screen, 12.9 mm full training error, 11.2 mm test).
3. Kernel: the candidate with the lower rollout error, unless the two differ by no more than
   one standard error of their paired per-demonstration difference (the one-standard-error
   rule): the rollouts then do not tell the kernels apart and stage 1's held-out velocity error
   decides (each kernel's best, whichever bandwidth). Taking the lower rollout error regardless
   chose curl-free on LASA CShape at every seed on a difference within the demonstrations'
   scatter (seed 0: 8.4 vs 8.8 mm, test error 10.5 vs 7.9). On the 26 LASA shapes outside the
   benchmark (seeds 0-7), choosing by the rollout error alone gives a higher test error in
   geometric mean, the interval over resampled shapes above 1 (docs/protocols.md).

Stage 1 scores unconstrained fits because they are closed-form; stage 2 judges what the user
will see, constrained rollouts. Stage 2 scores rollouts from each demonstration's start against
that demonstration: when the field is fitted to their average (``average``), the individual
demonstrations are data the fit never saw; otherwise they are the fitted samples (the
rollouts, unlike the velocity fit, are not what the least squares optimises). Holding one
demonstration out of stage 2 costs four times the fits and chose no better on LASA shapes
outside the benchmark (README).
"""

from concurrent.futures import CancelledError
from concurrent.futures.process import BrokenProcessPool
import contextlib
import pickle
import time

from cvf_ros.learning.cone_program import is_solved
from cvf_ros.learning.displaced_copies import OFFSET, start_normals
from cvf_ros.learning.features import KERNELS, RandomFeatureMap, sample_frequencies
from cvf_ros.learning.fixed_step import rk4_step
from cvf_ros.learning.workers import shutdown_workers, submit, usable_cpus, worker_pool
import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial import cKDTree

BANDWIDTHS = (0.1, 0.15, 0.2, 0.3)
REGULARIZATIONS = (1e-6, 1e-5, 1e-4, 1e-3)
STAGE1_STRIDE = 2          # every second sample: the folds' ranking, not their fit, matters
# Stage 2's candidates run on worker processes from this dimension on. A first use starts the
# pool (tenths of a second, longer than a 2-D candidate's fit), which ``cvf train`` hides by
# starting it before its own imports (``workers.start_workers``).
PARALLEL_MIN_DIMS = 2
MAX_WORKERS = None         # worker processes for stage 2; None = usable_cpus()
# Stage 2 also rolls out from starts displaced across each demonstration's initial direction
# by these distances (normalised length), scored by their distance to the demonstrated path.
PERTURBATIONS = (OFFSET,)   # the displaced copies' offset: the starts they teach the fit
PERTURBED_HORIZON = 2.0    # the displaced and path rollouts run this many demo durations
PERTURBED_STEPS = 100      # fixed RK4 steps over that horizon, all displaced starts at once
ARRIVED = 0.01             # normalised distance from the goal: a path rollout has arrived


def normalised_field(fit: dict, kernel: str, speed=None):
    """
    Return the fitted field of ``fit_normalised`` as a callable on normalised states.

    Both take (n,) or (K, n) states: the path field ``g``, or with ``speed`` (a SpeedProfile)
    the field ``f = s g`` the user gets.
    """
    fmap = RandomFeatureMap(kernel, fit['omega'], fit['phase'])
    out = fmap.output_weights(fit['theta'])
    omega, phase = fit['omega'], fit['phase']
    pull = fit.get('pull', 0.0)
    act = np.sin if kernel == 'curl_free' else np.cos

    # Without the pull away from the demonstrations (away_pull.py): these rollouts stay within
    # its ``near`` distance of them, where it is zero, but for the displaced starts' first
    # steps (PERTURBATIONS, just past ``near``: a small fraction of its rate there), and it is
    # the costliest term to evaluate.
    def g(x):
        return act((omega @ x if x.ndim == 1 else x @ omega.T) + phase) @ out - pull * x

    if speed is None or speed.is_identity:
        return g

    def f(x):
        return g(x) * (speed.one(x) if x.ndim == 1 else speed(x)[:, None])
    return f


def rollout_errors_from_starts(field, scored) -> np.ndarray:
    """
    Return (n_demos,): each demonstration's mean distance to a rollout from its start.

    Each at its own times (from 0); inf where the integration failed before its end.

    All starts are integrated at once, as one system of (n_demos, n) states (``field`` takes
    (K, n) states), up to the longest demonstration: one call of the field per stage instead
    of one per demonstration. The step control is on the RMS of all states' errors, so the
    tolerances are divided by sqrt(n_demos): each rollout's own local error stays within them.
    """
    starts = np.array([scored.positions[piece.start] for piece in scored.demo_slices])
    k, n = starts.shape
    end = max(float(times[-1]) for times in scored.times)
    scale = 1.0 / np.sqrt(k)
    sol = solve_ivp(lambda _, y: field(y.reshape(k, n)).reshape(-1), (0.0, end),
                    starts.reshape(-1), dense_output=True, rtol=1e-4 * scale,
                    atol=1e-6 * scale)
    reached = float(sol.t[-1])
    errors = np.full(k, np.inf)
    for i, (piece, times) in enumerate(zip(scored.demo_slices, scored.times)):
        if sol.status != 0 and times[-1] > reached:     # failed before this one's end
            continue
        states = sol.sol(times)[i * n:(i + 1) * n].T
        errors[i] = np.mean(np.linalg.norm(states - scored.positions[piece], axis=1))
    return errors


def velocity_cv_scores(data, equilibria, kernel, n_features, bandwidths, regs, seed,
                       pull: float = 0.0) -> list:
    """
    Stage 1: held-out relative velocity error for each (bandwidth, lambda).

    Folds are the demonstrations (leave one out); a single demonstration is split into its
    alternate samples. A fit to the demonstrations' average (``data.validation`` set) is
    scored on the demonstrations instead: alternate samples of one smooth curve are near
    copies of each other, so holding half of them out always favours the smallest lambda,
    whereas the demonstrations the average was made of are data that fit never sees.
    """
    from cvf_ros.learning.fitting import scalar_features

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

        def projected(x, v):
            # The features fit what the goal pull leaves: v + pull x (fit_normalised).
            G, h, yy = fmap.normal_equations(x, v + pull * x)
            return basis.T @ G @ basis, basis.T @ h, yy

        if data.validation is not None:
            # The one split: the average against the demonstrations, scored on its predictions
            # there (cheaper than their normal equations, several times the average's samples).
            v = data.validation
            x_t = v.positions[::STAGE1_STRIDE]
            splits = [(projected(data.positions, data.velocities),
                       _PredictedError(fmap, basis, x_t, v.velocities[::STAGE1_STRIDE]
                                       + pull * x_t))]
        else:
            parts = [projected(data.positions[g], data.velocities[g]) for g in groups]
            total = tuple(sum(p[k] for p in parts) for k in range(3))
            splits = [(tuple(a - b for a, b in zip(total, part)), _QuadraticError(*part))
                      for part in parts]
        tested = sum(test.yy for _, test in splits)
        for reg in regs:
            error = sum(_held_out_error(train, test, reg) for train, test in splits)
            scores.append({'kernel': kernel, 'bandwidth': float(bandwidth),
                           'regularization': float(reg),
                           'velocity_error': float(np.sqrt(error / max(tested, 1e-300)))})
    return scores


class _QuadraticError:
    """
    A held-out part's squared velocity error at projected parameters q, from its normal form.

    ``(G, h, yy)`` as ``RandomFeatureMap.normal_equations`` (projected): the error is
    ``q^T G q - 2 h^T q + yy``.
    """

    def __init__(self, G, h, yy):
        self.G, self.h, self.yy = G, h, yy

    def __call__(self, q: np.ndarray) -> float:
        return max(q @ self.G @ q - 2 * self.h @ q + self.yy, 0.0)


class _PredictedError:
    """
    A held-out part's squared velocity error at projected parameters q, from predictions.

    The features' predictions at its (N, n) states ``x`` against the (N, n) targets ``y``.
    """

    def __init__(self, fmap, basis, x, y):
        self.activations = fmap.activations(x)                       # (N, D)
        self.fmap, self.basis, self.y = fmap, basis, y
        self.yy = float(np.sum(y * y))

    def __call__(self, q: np.ndarray) -> float:
        residual = self.activations @ self.fmap.output_weights(self.basis @ q) - self.y
        return float(np.sum(residual * residual))


def _held_out_error(train: tuple, test, reg: float) -> float:
    """
    Squared velocity error on ``test`` of the ridge fit to ``train``; inf if that is degenerate.

    ``train``: projected normal equations ``(G, h, yy)``; ``test``: a ``_QuadraticError`` or
    ``_PredictedError``. lambda is relative to ``train``'s mean squared velocity, as in
    ``fit_normalised``.
    """
    G, h, yy = train
    if not yy > 0:      # the training part does not move: nothing to predict from
        return np.inf
    try:
        q = np.linalg.solve(G / yy + reg * np.eye(len(h)), h / yy)
    except np.linalg.LinAlgError:      # degenerate folds: this setting loses
        return np.inf
    return test(q)


def rollout_errors(fit: dict, kernel: str, scored, speed=None) -> np.ndarray:
    """
    Stage 2's scores of one fit: (n_demos,) rollout errors on ``scored``; inf if failed.

    Per demonstration, the mean distance of the rollout from its start to it at equal times
    (``rollout_errors_from_starts``), plus ``perturbed_errors`` from the displaced starts.
    ``speed``: the SpeedProfile the field will be served with (``normalised_field``).
    """
    if not is_solved(fit['result'].status):
        return np.full(scored.n_demos, np.inf)
    errors = rollout_errors_from_starts(normalised_field(fit, kernel, speed), scored)
    errors = errors + perturbed_errors(fit, kernel, scored)
    return np.where(np.isfinite(errors), errors, np.inf)


def perturbed_starts(scored, distances=PERTURBATIONS) -> tuple:
    """
    Return starts displaced across each demonstration's first direction: (K, n), (K,) owner.

    Per demonstration and distance, both ways along each of the n - 1 directions normal to the
    heading (``displaced_copies.start_normals``): deterministic, no random draw.
    """
    starts, owner = [], []
    n = scored.positions.shape[1]
    for k, piece in enumerate(scored.demo_slices):
        positions = scored.positions[piece]
        basis = start_normals(positions)
        if basis is None:
            continue
        for distance in distances:
            for normal in basis.T:
                for sign in (1.0, -1.0):
                    starts.append(positions[0] + sign * distance * normal)
                    owner.append(k)
    return np.array(starts).reshape(-1, n), np.array(owner, dtype=int)


def perturbed_errors(fit: dict, kernel: str, scored) -> np.ndarray:
    """
    (n_demos,) mean over each demonstration's displaced starts of the rollout's distance to it.

    A rollout of the path field ``g`` (the served field has the same orbits) from each start of
    ``perturbed_starts`` for ``PERTURBED_HORIZON`` durations, by fixed-step RK4 on all starts
    at once; its score is the mean distance of its states to the nearest demonstrated sample
    plus its final distance to the goal (a rollout that stalls on the path still loses). A
    field that generalises badly off the demonstrations loses here even when the rollouts from
    the demonstrated starts follow them. Zero where a demonstration has no displaced start.
    """
    starts, owner = perturbed_starts(scored)
    scores = np.zeros(scored.n_demos)
    if len(starts) == 0:
        return scores
    path = _path_rollouts(normalised_field(fit, kernel), starts, scored, PERTURBED_STEPS)
    for k, piece in enumerate(scored.demo_slices):
        mine = owner == k
        if not np.any(mine):
            continue
        states = path[mine].reshape(-1, path.shape[2])
        if not np.all(np.isfinite(states)):
            scores[k] = np.inf
            continue
        nearest = cKDTree(scored.positions[piece]).query(states)[0]
        final = np.linalg.norm(path[mine, -1], axis=1)
        scores[k] = float(np.mean(nearest) + np.mean(final))
    return scores


def _path_rollouts(g, starts: np.ndarray, scored, steps: int) -> np.ndarray:
    """
    Return (K, steps + 1, n): fixed-step RK4 rollouts of ``g`` from ``starts`` (K, n) at once.

    Over ``PERTURBED_HORIZON`` times the longest demonstration of ``scored``; non-finite where
    a rollout ran away.
    """
    h = PERTURBED_HORIZON * max(float(times[-1]) for times in scored.times) / steps
    x = np.array(starts, dtype=float)
    path = [x]
    with np.errstate(over='ignore', invalid='ignore'):
        for _ in range(steps):
            x = rk4_step(g, x, h)
            path.append(x)
    return np.stack(path, axis=1)


def clearly_lower(lower: np.ndarray, higher: np.ndarray) -> bool:
    """
    Return whether per-demonstration errors ``lower`` beat ``higher`` beyond the noise.

    True when their paired difference's mean exceeds one standard error, or when fewer than
    two demonstrations (or a failed rollout) leave no standard error to compare with.
    """
    lower, higher = np.asarray(lower, dtype=float), np.asarray(higher, dtype=float)
    if len(lower) < 2 or not (np.all(np.isfinite(lower)) and np.all(np.isfinite(higher))):
        return True
    diff = higher - lower
    return float(np.mean(diff)) > float(np.std(diff, ddof=1) / np.sqrt(len(diff)))


def choose_kernel(best: dict) -> tuple:
    """
    Stage 3: ``(kernel, reason)`` from each kernel's best stage-2 row.

    ``best`` maps kernel -> row with ``per_demo`` ((n_demos,) rollout errors),
    ``trajectory_error`` (their mean) and ``velocity_error`` (the kernel's best stage-1
    score). Rollouts decide unless their paired per-demonstration difference is within one
    standard error of zero; then the lower held-out velocity error does.
    """
    def score(k):     # NaN (a caller's) ranks as a failure, not first
        e = float(best[k]['trajectory_error'])
        return np.inf if np.isnan(e) else e

    ranked = sorted(best, key=score)           # stable: ties keep the order of ``best``
    if len(ranked) == 1:
        return ranked[0], 'the only kernel'
    first, second = ranked[:2]
    if not np.isfinite(score(first)):
        return first, 'no candidate succeeded'
    lower, higher = (np.asarray(best[k]['per_demo'], dtype=float) for k in (first, second))
    if clearly_lower(lower, higher):
        return first, 'rollouts'
    by_velocity = min((first, second), key=lambda k: best[k]['velocity_error'])
    return by_velocity, 'velocity error (rollouts tied within one standard error)'


def select_and_fit(estimator, data, equilibria, fit_fn) -> tuple:
    """
    Choose the free settings of ``estimator`` and return ``(final fit, selection report)``.

    Parameters
    ----------
    estimator
        the ContractingVectorField whose None/'auto' settings are to be chosen.
    data
        NormalisedData of the demonstrations.
    equilibria
        (k, n) normalised equilibria.
    fit_fn
        callable(kernel, bandwidth, regularization) -> fit dict (``fit_normalised``), the
        final fit's settings: stage 2 fits each candidate with it and holds each kernel's best;
        the chosen kernel's is returned (no refit).

    """
    return finish_selection(start_selection(estimator, data, equilibria, fit_fn))


def start_selection(estimator, data, equilibria, fit_fn, stage1=None) -> dict:
    """
    Stage 1 of :func:`select_and_fit`, and stage 2's candidates handed to the workers.

    Returns the state :func:`finish_selection` completes. Between the two this process is
    free (e.g. to start another selection, whose candidates queue behind these on the same
    workers); the fits and the choice are those of :func:`select_and_fit` either way.
    ``stage1``: the rows of a selection on the same data, seed and grids (its
    ``state['stage1']``), whose fits do not depend on ``fit_fn``; None computes them.
    """
    start = time.perf_counter()
    kernels = KERNELS if estimator.kernel == 'auto' else (estimator.kernel,)
    bandwidths = BANDWIDTHS if estimator.bandwidth is None else (estimator.bandwidth,)
    regs = REGULARIZATIONS if estimator.regularization is None else (estimator.regularization,)
    pull = float(estimator.goal_pull) if len(equilibria) == 1 else 0.0     # as field.fit
    if stage1 is None:
        stage1 = []
        for kernel in kernels:
            stage1.extend(velocity_cv_scores(data, equilibria, kernel, estimator.n_features,
                                             bandwidths, regs, estimator.seed_, pull))
    else:
        stage1 = [row for row in stage1 if row['kernel'] in kernels]
    # Stage 2 candidates: per kernel and bandwidth, the lambda with the best held-out velocity.
    candidates = []
    for kernel in kernels:
        for bandwidth in bandwidths:
            rows = [r for r in stage1 if r['kernel'] == kernel and r['bandwidth'] == bandwidth]
            candidates.append(min(rows, key=lambda r: r['velocity_error']))
    pending = None
    if len(candidates) > 1:
        # Rollouts are scored against the demonstrations themselves, also when the field is
        # fitted to their average (then they are data the fit did not see).
        # With the speed learned apart, the served field s g is scored against the
        # demonstrations' own timing, not the retimed data g was fitted to.
        scored = data.scored if data.scored is not None else (
            data.validation if data.validation is not None else data)
        pending = submit_candidates(fit_fn, candidates, scored, data.positions.shape[1],
                                    estimator._say, speed=data.speed)
    return {'estimator': estimator, 'fit_fn': fit_fn, 'stage1': stage1,
            'candidates': candidates, 'pending': pending, 'start': start}


def cancel_selection(state: dict) -> None:
    """Drop the candidates of :func:`start_selection` that no worker has started."""
    if state['pending'] is not None:
        state['pending'].cancel()


def finish_selection(state: dict) -> tuple:
    """Gather stage 2 of :func:`start_selection`, choose; ``(final fit, selection report)``."""
    estimator, candidates, pending = state['estimator'], state['candidates'], state['pending']
    stage2, reason = [], 'given'
    if pending is not None:
        best, fits = {}, {}     # per kernel: the best row and fit so far (only those are kept)
        for c, (candidate_fit, per_demo) in zip(candidates, pending.results()):
            row = dict(c, trajectory_error=float(np.mean(per_demo)),
                       per_demo=per_demo.tolist())
            stage2.append(row)
            estimator._say(f'  {c["kernel"]} bandwidth={c["bandwidth"]:g} '
                           f'lambda={c["regularization"]:g}: rollout error '
                           f'{row["trajectory_error"]:.4f}')
            k = c['kernel']
            if k not in best or row['trajectory_error'] < best[k]['trajectory_error']:
                best[k], fits[k] = row, candidate_fit
        for k in best:      # the kernel's best held-out velocity error, whichever bandwidth
            best[k] = dict(best[k], velocity_error=min(
                r['velocity_error'] for r in candidates if r['kernel'] == k))
        kernel, reason = choose_kernel(best)
        estimator._say(f'  kernel {kernel}, chosen by {reason}')
        best, fit = best[kernel], fits[kernel]
    else:
        best = candidates[0]
        kernel = best['kernel']
        fit = state['fit_fn'](kernel, best['bandwidth'], best['regularization'])
    report = {'kernel': kernel, 'bandwidth': best['bandwidth'],
              'regularization': best['regularization'], 'kernel_chosen_by': reason,
              'velocity_cv': state['stage1'], 'rollout_scores': stage2,
              'time': time.perf_counter() - state['start']}
    return fit, report


class CandidateFit:
    """
    Stage 2's ``fit_fn`` in a form worker processes can run: ``fit`` with all but 3 settings.

    ``CandidateFit(fit, data, equilibria, points, settings)(kernel, bandwidth, lambda)`` is
    ``fit(data, equilibria, points, kernel, n_features, bandwidth, lambda, tau, seed,
    slack_penalty, solver, eps, max_iters, pull=pull)`` with those from the ``settings``
    dict. It pickles (without ``say``, the progress callable) when ``fit`` does, i.e. when
    ``fit`` is a module's function such as ``fitting.fit_normalised``; otherwise the
    candidates run in this process.
    """

    SETTINGS = ('n_features', 'tau', 'seed', 'slack_penalty', 'solver', 'eps', 'max_iters',
                'pull')

    def __init__(self, fit, data, equilibria, points, settings: dict, say=None):
        self.fit = fit
        self.data, self.equilibria, self.points = data, equilibria, points
        self.settings = {name: settings[name] for name in self.SETTINGS}
        self.settings['transverse'] = bool(settings.get('transverse', False))
        self.say = say

    def describe(self, kernel, bandwidth, regularization) -> str:
        """Return the progress line of one fit."""
        return (f'fitting {kernel} field: D={self.settings["n_features"]}, '
                f'bandwidth={bandwidth:.3g}, lambda={regularization:.3g}, '
                f'tau={self.settings["tau"]:.3g}, {len(self.points)} contraction points')

    def __call__(self, kernel, bandwidth, regularization) -> dict:
        """Fit one candidate; returns ``fit``'s dict."""
        if self.say is not None:
            self.say(self.describe(kernel, bandwidth, regularization))
        s = self.settings
        return self.fit(self.data, self.equilibria, self.points, kernel, s['n_features'],
                        bandwidth, regularization, s['tau'], s['seed'], s['slack_penalty'],
                        s['solver'], s['eps'], s['max_iters'], pull=s['pull'],
                        transverse=s['transverse'])

    def __getstate__(self) -> dict:
        return dict(self.__dict__, say=None)


def _fit_and_score(fit_fn, candidate: dict, scored, speed=None) -> tuple:
    """``(fit, per-demonstration rollout errors)`` of one stage-2 candidate."""
    fit = fit_fn(candidate['kernel'], candidate['bandwidth'], candidate['regularization'])
    return fit, rollout_errors(fit, candidate['kernel'], scored, speed)


def _picklable(value) -> bool:
    try:
        pickle.dumps(value)
    except (pickle.PicklingError, AttributeError, TypeError):
        return False
    return True


def fit_candidates(fit_fn, candidates: list, scored, n_dims: int, say=None,
                   workers=None, speed=None) -> list:
    """
    ``[(fit, per-demonstration rollout errors)]`` of every stage-2 candidate, in their order.

    The same fits and scores whether they run here or on worker processes: each candidate
    is fitted by ``fit_fn`` alone, from the same inputs, and the list keeps the candidates'
    order, so the choice made from it does not depend on how it was computed. ``speed``: the
    SpeedProfile the rollouts are scored with (``rollout_errors``). Worker processes (up to
    ``workers``, default ``MAX_WORKERS`` or the usable CPUs) are used for ``n_dims >=
    PARALLEL_MIN_DIMS`` when ``fit_fn``, ``scored`` and ``speed`` pickle; if the pool cannot
    run (e.g. no process can be started), the candidates run here. A candidate's own error
    (e.g. too few features) is raised as if it had run here.
    """
    return submit_candidates(fit_fn, candidates, scored, n_dims, say, workers, speed).results()


class PendingCandidates:
    """Stage-2 candidates handed to the worker processes (or left to run here): ``results()``."""

    def __init__(self, fit_fn, candidates, scored, speed, futures, say):
        self.fit_fn, self.candidates, self.scored, self.speed = fit_fn, candidates, scored, speed
        self.futures, self.say = futures, say

    def results(self) -> list:
        """Return :func:`fit_candidates`' list, waiting for the workers if they fit them."""
        say = self.say
        if self.futures is not None:
            say_each = getattr(self.fit_fn, 'describe', None)
            try:
                results = []
                for c, future in zip(self.candidates, self.futures):
                    results.append(future.result())
                    if say is not None and say_each is not None:
                        say('  ' + say_each(c['kernel'], c['bandwidth'], c['regularization']))
                return results
            except (BrokenProcessPool, CancelledError, OSError, pickle.PicklingError) as error:
                # CancelledError: the pool was shut down meanwhile (another selection's
                # fallback, with these candidates queued behind its own).
                self._unavailable(error)
        # One BLAS thread, as on the workers: a sum's order, and so the last bits, must not
        # depend on where a candidate ran.
        with _one_blas_thread():
            return [_fit_and_score(self.fit_fn, c, self.scored, self.speed)
                    for c in self.candidates]

    def cancel(self) -> None:
        """Drop the candidates no worker has started (their results are not wanted)."""
        for future in self.futures or ():
            future.cancel()

    def _unavailable(self, error) -> None:
        self.cancel()
        self.futures = None
        shutdown_workers()
        if self.say is not None:
            self.say(f'worker processes unavailable ({type(error).__name__}: {error}): '
                     'fitting here')


def submit_candidates(fit_fn, candidates: list, scored, n_dims: int, say=None,
                      workers=None, speed=None) -> PendingCandidates:
    """
    Hand the candidates of :func:`fit_candidates` to the workers; its list is ``results()``.

    The candidates queue on the process-wide pool: a second call before the first one's
    results are gathered queues its own behind them, which keeps the workers busy.
    """
    if workers is None:
        workers = MAX_WORKERS if MAX_WORKERS is not None else usable_cpus()
    workers = min(int(workers), len(candidates))
    pending = PendingCandidates(fit_fn, candidates, scored, speed, None, say)
    if workers > 1 and n_dims >= PARALLEL_MIN_DIMS and _picklable((fit_fn, scored, speed)):
        if say is not None:
            say(f'fitting {len(candidates)} candidates on {workers} worker processes')
        try:
            pool = worker_pool(workers)
            pending.futures = [submit(pool, _fit_and_score, fit_fn, c, scored, speed)
                               for c in candidates]
        except (BrokenProcessPool, OSError, pickle.PicklingError) as error:
            pending._unavailable(error)
    return pending


@contextlib.contextmanager
def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api='blas'):
        yield
