"""
``ContractingVectorField``: the estimator, scikit-learn style.

Learning happens in normalised coordinates so that no setting depends on units::

    x~ = (x - goal) / length_scale        t~ = t / time_scale
    f(x) = (length_scale / time_scale) f~(x~)

``length_scale`` is the RMS distance of the demonstration samples to the goal and ``time_scale``
the mean demonstration duration. ``bandwidth`` is therefore in units of ``length_scale`` and
``tau`` in units of ``1 / time_scale``; the same defaults work for LASA in millimetres and the
same motion in metres. The field is learned relative to the goal, so moving the goal
(``with_goal``) translates it.
"""

import copy
import json
import time
from typing import Optional

from cvf_ros.learning import model_file
from cvf_ros.learning.averaging import worst_spread
from cvf_ros.learning.away_pull import AwayPull, check_starts, RATES, unreached
from cvf_ros.learning.cone_program import is_solved, SOLVER_NAMES, SolverError
from cvf_ros.learning.convergence import (build_region, ConvergenceRegion, DEFAULT_RATE,
                                          DEFAULT_TRUST_TIME, GlobalField, region_starts)
from cvf_ros.learning.demonstrations import validate_demonstrations
from cvf_ros.learning.displaced_copies import displaced_copies
from cvf_ros.learning.features import KERNELS, RandomFeatureMap
from cvf_ros.learning.fitting import fit_normalised, goal_ball_radius, NormalisedData
from cvf_ros.learning.selection import (cancel_selection, CandidateFit, clearly_lower,
                                        finish_selection, rollout_errors, start_selection)
from cvf_ros.learning.speed_profile import (path_tangents, retime, servable_timing,
                                            SpeedProfile, without_rest)
import numpy as np

SOLVERS = SOLVER_NAMES
DEFAULT_TAU = 0.1
AVERAGE_SPREAD = 0.3        # 'auto' averages demos that stay this close to their average
DEFAULT_TUBE_RADIUS = 0.05  # contraction points around the fitted curve, normalised
DEFAULT_GOAL_PULL = 2.0     # the field's own pull towards the goal, 1 / time_scale
DEFAULT_COPY_WEIGHT = 0.1   # the displaced copies' weight against the fitted samples'
CONTRACTION_MODES = ('auto', 'full', 'transverse')


class ContractingVectorField:
    """
    A vector field ``x' = f(x) = s(x) g(x)`` learned from demonstrations.

    The path field ``g`` vanishes at the goal and is contracting (symmetric Jacobian
    <= -tau I) at the constraint points; the speed profile ``s > 0`` (``speed_profile``)
    sets the speed along g's paths without changing them.

    Parameters
    ----------
    kernel
        'curl_free' (a gradient flow, f = -grad V), 'gaussian_separable', or 'auto'
        (chosen by held-out validation).
    n_features
        parameters D of the field (curl-free: D frequencies; Gaussian separable:
        D / n frequencies, each with an n-vector of weights).
    bandwidth
        kernel bandwidth in units of the demonstrations' RMS distance to the goal;
        None = chosen by held-out validation.
    regularization
        lambda of ``lambda |theta|^2``, relative to the mean squared
        demonstrated velocity; None = chosen by held-out validation.
    tau
        contraction rate in units of 1 / (mean demonstration duration).
    n_contraction_points
        points where the LMI is imposed; 0 = plain regression.
    tube_radius
        move every second fitted sample among the contraction points by up to this
        distance (units of the RMS distance to the goal), so that contraction is imposed on a
        tube around the fitted curve, not only on it; 0 = at the samples. Default 0.05,
        half the smallest bandwidth of the selection (docs/learning.md).
    seed
        seed of the random features and of the contraction point sample (an integer >= 0);
        None draws a new one per fit, kept as ``seed_`` (and in the model file) so that a fit
        with ``seed=field.seed_`` and the same data reproduces the model exactly.
    slack_penalty
        weight of the mean LMI slack; <= 0 makes the LMIs hard constraints.
    solver
        'auto' (default: by the dimension, ``cone_program.resolve_solver``), 'scs' (SCS
        called directly, the paper's solver), 'ipm' (the interior-point method written for
        this program: every LMI with its slack holds exactly), 'clarabel' (Clarabel called
        directly) or 'cvxpy-scs' (the same program through cvxpy). docs/speed.md compares
        them.
    solver_eps
        the solver's absolute and relative tolerance.
    max_iters
        SCS iteration cap.
    convergence_rate
        k of the correction that makes the closed loop converge from
        anywhere (``global_field``), in 1 / (mean demonstration duration).
    trust_time
        how long the closed loop follows the learned field unchanged from a
        start before the correction may apply, in mean demonstration durations.
    average
        fit the phase-aligned average of the demonstrations instead of all their
        samples (the paper's protocol): 'auto' (default) = when every demonstration stays
        within ``AVERAGE_SPREAD`` (RMS, in units of the RMS distance to the goal) of the
        average, True, or False. The individual demonstrations then validate the settings
        (data the fit never saw). Off the one averaged curve only the contraction tube
        (``tube_radius``) constrains the field, so the two go together (docs/learning.md).
    speed_profile
        learn the speed along the path apart from the path (``speed_profile.py``): the
        contracting path field ``g`` is fitted to the demonstrations retimed so that their
        speed never increases, and ``f = s g`` restores the demonstrated speed with a
        positive scalar ``s(x)``, which keeps ``g``'s paths, equilibria and certified region.
        False: ``f = g`` fitted to the demonstrations' own timing. 'auto' (default): both,
        each with its own selection, and the profile is kept unless the rollouts without it
        follow the demonstrations (in their own timing) closer by more than one standard
        error of the paired per-demonstration difference (``fit_report_['speed_profile']``).
    goal_pull
        rate (1 / mean demonstration duration) of a fixed pull towards the goal that the
        field has on top of its random features, ``g = Phi^T theta - goal_pull (x - goal)``:
        where the data say nothing (far from the demonstrations, where the features' part
        fades to noise) the field still heads home and never escapes to infinity. The LMIs
        keep ``Sym J_g <= -tau I``. Fits with further ``equilibria`` have none (a linear pull
        cannot vanish at two points). With it, g also has a pull that is zero near the
        demonstrations and grows away from them, where the features fade out with it
        (``away_pull.py``; attribute ``away_pull_``), so that no spurious equilibrium stops a
        start far from them.
    displaced_copies
        total least-squares weight (a fraction of the fitted samples') of copies of the
        fitted demonstrations displaced at their start, the displacement fading along the
        path (``displaced_copies.py``): how a start off the demonstrations joins them. 0: none.
    contraction
        where the LMIs bound the path field's symmetric Jacobian: 'full' (``Sym J_g <= -tau
        I``, the paper's), 'transverse' (outside the goal's ball only across the demonstrated
        direction, ``P Sym J_g P``: neighbouring paths converge onto each other while the flow
        may speed up from rest along the path, or turn back along it, as a motion that leaves
        the goal's side before it returns must; the goal's ball kept clear of the paths that
        still leave the goal) or 'auto' (default): transverse, unless that field leaves some of
        the away pull's check starts stalled (without contraction along the path the flow may
        stop on it) and the full LMIs' field, fitted too, leaves no more
        (``fit_report_['contraction']``).
    progress
        optional callable(str) told about long steps (selection, solve).

    Attributes set by ``fit``: ``kernel_``, ``bandwidth_``, ``regularization_``, ``tau_``,
    ``goal_`` (n,), ``equilibria_`` (k, n) user units, ``length_scale_``, ``time_scale_``,
    ``omega_`` (D, n), ``phase_`` (D,), ``theta_``, ``n_dims_``, ``seed_`` (the seed used),
    ``fit_report_`` (dict),
    ``region_`` (the certified ConvergenceRegion, see ``convergence.py``), ``speed_profile_``
    (the SpeedProfile s, identity when ``speed_profile`` is False), ``away_pull_`` (the
    AwayPull, identity without a goal pull).
    ``annotations`` is a free dict of JSON-able extras (e.g. ``dims``, ``frame_id``) that is
    saved with the model.

    """

    def __init__(self, kernel: str = 'auto', n_features: int = 200,
                 bandwidth: Optional[float] = None, regularization: Optional[float] = None,
                 tau: float = DEFAULT_TAU, n_contraction_points: int = 250, seed: int = 0,
                 slack_penalty: float = 10.0, solver: str = 'auto', solver_eps: float = 1e-4,
                 max_iters: int = 20000, convergence_rate: float = DEFAULT_RATE,
                 trust_time: float = DEFAULT_TRUST_TIME, average='auto',
                 tube_radius: float = DEFAULT_TUBE_RADIUS, speed_profile='auto',
                 goal_pull: float = DEFAULT_GOAL_PULL,
                 displaced_copies: float = DEFAULT_COPY_WEIGHT, contraction: str = 'auto',
                 progress=None):
        self.kernel = kernel
        self.n_features = n_features
        self.bandwidth = bandwidth
        self.regularization = regularization
        self.tau = tau
        self.n_contraction_points = n_contraction_points
        self.seed = seed
        self.slack_penalty = slack_penalty
        self.solver = solver
        self.solver_eps = solver_eps
        self.max_iters = max_iters
        self.convergence_rate = convergence_rate
        self.trust_time = trust_time
        self.average = average
        self.tube_radius = tube_radius
        self.speed_profile = speed_profile
        self.goal_pull = goal_pull
        self.displaced_copies = displaced_copies
        self.contraction = contraction
        self.progress = progress
        self.annotations = {}

    # -- settings ------------------------------------------------------------------------------

    def get_params(self) -> dict:
        """Return the constructor settings (scikit-learn convention)."""
        return {name: getattr(self, name) for name in (
            'kernel', 'n_features', 'bandwidth', 'regularization', 'tau',
            'n_contraction_points', 'seed', 'slack_penalty', 'solver', 'solver_eps',
            'max_iters', 'convergence_rate', 'trust_time', 'average', 'tube_radius',
            'speed_profile', 'goal_pull', 'displaced_copies', 'contraction')}

    def _check_settings(self) -> None:
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(
                self.seed, (int, np.integer)) or self.seed < 0):
            raise ValueError(f'seed must be an integer >= 0 or None, got {self.seed!r}')
        if self.kernel not in KERNELS + ('auto',):
            raise ValueError(f'kernel must be one of {KERNELS + ("auto",)}, got {self.kernel!r}')
        if int(self.n_features) < 1:
            raise ValueError(f'n_features must be >= 1, got {self.n_features}')
        if self.bandwidth is not None and not (np.isfinite(self.bandwidth)
                                               and self.bandwidth > 0):
            raise ValueError(f'bandwidth must be > 0, got {self.bandwidth}')
        if self.regularization is not None and not (np.isfinite(self.regularization)
                                                    and self.regularization >= 0):
            raise ValueError(f'regularization must be >= 0, got {self.regularization}')
        if not (np.isfinite(self.tau) and self.tau >= 0):
            raise ValueError(f'tau must be >= 0, got {self.tau}')
        if int(self.n_contraction_points) < 0:
            raise ValueError('n_contraction_points must be >= 0, got '
                             f'{self.n_contraction_points}')
        if not (np.isfinite(self.convergence_rate) and self.convergence_rate > 0):
            raise ValueError(f'convergence_rate must be > 0, got {self.convergence_rate}')
        if not (np.isfinite(self.trust_time) and self.trust_time >= 0):
            raise ValueError(f'trust_time must be >= 0, got {self.trust_time}')
        if not (np.isfinite(self.tube_radius) and self.tube_radius >= 0):
            raise ValueError(f'tube_radius must be >= 0, got {self.tube_radius}')
        if self.average not in (True, False, 'auto'):
            raise ValueError(f"average must be True, False or 'auto', got {self.average!r}")
        if not (np.isfinite(self.goal_pull) and self.goal_pull >= 0):
            raise ValueError(f'goal_pull must be >= 0, got {self.goal_pull}')
        if not (np.isfinite(self.displaced_copies) and self.displaced_copies >= 0):
            raise ValueError(f'displaced_copies must be >= 0, got {self.displaced_copies}')
        if self.speed_profile not in (True, False, 'auto'):
            raise ValueError("speed_profile must be True, False or 'auto', got "
                             f'{self.speed_profile!r}')
        if self.contraction not in CONTRACTION_MODES:
            raise ValueError(f'contraction must be one of {CONTRACTION_MODES}, got '
                             f'{self.contraction!r}')
        if self.solver not in SOLVERS:
            raise ValueError(f'solver must be one of {SOLVERS}, got {self.solver!r}')

    def _say(self, message: str) -> None:
        if self.progress is not None:
            self.progress(message)

    # -- fitting -------------------------------------------------------------------------------

    def fit(self, demonstrations, goal=None, equilibria=None) -> 'ContractingVectorField':
        """
        Learn the field.

        Parameters
        ----------
        demonstrations
            list of Demonstration or (positions (T, n), times (T,)) pairs.
        goal
            (n,) attractor in user units; default the mean of the demonstrations' ends.
        equilibria
            optional (k, n) further points where the field must vanish.

        Returns
        -------
            self.

        """
        self._check_settings()
        if self.contraction == 'auto':
            return self._fit_transverse_unless_stalled(demonstrations, goal, equilibria)
        start = time.perf_counter()
        self._certify_region(self._fit(demonstrations, goal, equilibria, {}))
        self.fit_report_['training_time'] = time.perf_counter() - start
        return self

    def _fit(self, demonstrations, goal, equilibria, shared: dict) -> np.ndarray:
        """
        Fit as :meth:`fit` with ``contraction`` 'full' or 'transverse', all but the region.

        ``shared``: what fits of the same demonstrations, goal and settings but
        ``contraction`` and ``speed_profile`` have in common, filled by the first and read
        by the others (the retimed demonstrations and each variant's stage 1 of the
        selection): a fit is the same with it as without. Returns the (K, n) normalised
        starts the region is certified from (:meth:`_certify_region`). The caller sets
        ``fit_report_['training_time']``.
        """
        # One seed for every random draw of this fit (features of each candidate, points).
        seed = (int(np.random.SeedSequence().generate_state(1)[0]) if self.seed is None
                else int(self.seed))
        self.seed_ = seed
        demos = validate_demonstrations(demonstrations)
        # No field can pause on its way: a pause or hesitation sped up to the slowest speed
        # the served field has there, so that neither the fit, its time scale nor its scores
        # ask for a stop (an initial rest is left, and trimmed where it is scored).
        decay = float(self.tau) / float(np.mean([d.duration for d in demos]))
        demos = [servable_timing(d, decay) for d in demos]
        n = demos[0].n_dims
        goal = self._check_point(np.mean([d.positions[-1] for d in demos], axis=0)
                                 if goal is None else goal, n, 'goal')
        extra = (np.zeros((0, n)) if equilibria is None
                 else self._check_points(equilibria, n, 'equilibria'))
        data = NormalisedData.from_demonstrations(demos, goal)
        spread = worst_spread(demos, data.length_scale) if len(demos) > 1 else 0.0
        averaged = len(demos) > 1 and (self.average is True or (
            self.average == 'auto' and spread <= AVERAGE_SPREAD))
        if averaged:
            self._say(f'fitting the average of {len(demos)} demonstrations (worst spread '
                      f'{spread:.2f})')
        # The demonstrations in their own timing, an initial rest trimmed: what rollouts of
        # the served field are scored against when the speed is learned apart.
        timed = NormalisedData.from_demonstrations(
            [without_rest(d) for d in demos], goal, (data.length_scale, data.time_scale))
        eq = np.vstack([np.zeros((1, n)), (extra - goal) / data.length_scale])
        pull = float(self.goal_pull) if len(extra) == 0 else 0.0
        settings = {'n_features': self.n_features, 'tau': self.tau, 'seed': seed,
                    'slack_penalty': self.slack_penalty, 'solver': self.solver,
                    'eps': self.solver_eps, 'max_iters': self.max_iters, 'pull': pull,
                    'transverse': self.contraction == 'transverse'}
        modes = (True, False) if self.speed_profile == 'auto' else (bool(self.speed_profile),)
        # Each variant's candidates go to the workers as soon as its stage 1 is done, so the
        # next variant is prepared (and its candidates queued) while they fit; the one without
        # the profile first, since it needs no retiming: the workers start sooner.
        started = {}
        try:
            for mode in sorted(modes):
                started[mode] = self._start_variant(self._variant(
                    demos, goal, data, timed, averaged, seed, mode, pull > 0, shared), eq,
                    settings, shared)
            tried = [self._finish_variant(started[mode], timed if len(modes) > 1 else None)
                     for mode in modes]
        except BaseException:
            for s in started.values():
                if s['selection'] is not None:
                    cancel_selection(s['selection'])
            raise
        # The profile (tried[0]) is kept unless the rollouts without it are closer beyond the
        # noise: on held-out demonstrations the demonstrated timing does worse (learning.md).
        best = tried[0]
        if len(tried) > 1 and tried[1]['score'] < tried[0]['score'] and clearly_lower(
                tried[1]['per_demo'], tried[0]['per_demo']):
            best = tried[1]
        fit, selection, (data, profile, _, demo_starts) = (best['fit'], best['selection'],
                                                           best['variant'])
        kernel, bandwidth, reg = best['settings']
        speed_choice = None
        if len(tried) > 1:
            speed_choice = {'used': not profile.is_identity,
                            'rollout_error_with': tried[0]['score'],
                            'rollout_error_without': tried[1]['score'],
                            'per_demo_with': [float(e) for e in tried[0]['per_demo']],
                            'per_demo_without': [float(e) for e in tried[1]['per_demo']]}
            self._say(f'speed profile {"kept" if speed_choice["used"] else "dropped"}: rollout '
                      f'error {tried[0]["score"]:.4f} with it, {tried[1]["score"]:.4f} without')
        self.kernel_, self.bandwidth_, self.regularization_ = kernel, float(bandwidth), float(reg)
        self.tau_ = float(self.tau)
        self.n_dims_ = n
        self.goal_ = goal
        self.equilibria_ = goal + eq * data.length_scale
        self.length_scale_, self.time_scale_ = data.length_scale, data.time_scale
        self.omega_, self.phase_ = fit['omega'], fit['phase']
        self.theta_ = fit['theta']
        self.goal_pull_ = pull
        self.away_pull_ = data.away
        self.speed_profile_ = profile
        self.fit_report_ = fit['report']
        self._compile()
        check = self._choose_away_rate(np.random.default_rng([seed, 2]))
        self.fit_report_.update(n_demonstrations=len(demos),
                                n_samples=int(sum(d.n_samples for d in demos)),
                                n_fitted_samples=data.n_samples,
                                averaged=bool(averaged), spread=float(spread),
                                selection=selection, speed_profile=speed_choice,
                                contraction=None,
                                displaced_copies=0 if data.copies is None
                                else len(data.copies[0]),
                                away_pull=None if check is None else dict(
                                    check, anchors=len(self.away_pull_.anchors),
                                    near=self.away_pull_.near, far=self.away_pull_.far),
                                region=None)
        return region_starts(data.positions, demo_starts, np.random.default_rng([seed, 1]))

    def _certify_region(self, starts: np.ndarray) -> None:
        """Certify ``region_`` from ``starts`` (:meth:`_fit`), reported in ``fit_report_``."""
        self._say('certifying the region where the field is kept as learned')
        tic = time.perf_counter()
        self.region_, stats = build_region(self, starts)
        self.fit_report_['region'] = dict(self.region_.summary(), **stats,
                                          seconds=time.perf_counter() - tic)

    def _fit_transverse_unless_stalled(self, demonstrations, goal,
                                       equilibria) -> 'ContractingVectorField':
        """
        Fit with ``contraction='transverse'``; where that stalls, with 'full' too, keep one.

        The transverse LMIs let the flow speed up from rest along the path (the full ones make
        the speed decay along every rollout where they hold), but without contraction along
        the path it may also stop on it. So when the transverse field leaves some of the away
        pull's check starts stalled (``fit_report_['away_pull']``, after its stronger rate), the
        full LMIs are fitted too, with the same seed and the speed profile kept or dropped as
        the first fit chose, and kept if they leave no more. Both fits choose their settings
        (the full LMIs suit other bandwidths); the second selects for one speed-profile variant
        where the first selected for two, and (``kernel='auto'``) among the Gaussian separable
        kernel's bandwidths only. It reuses the first fit's retiming and stage 1, and only the
        field kept is certified. ``fit_report_['contraction']`` says which was kept and the
        stalls of each.
        """
        params, start, shared = self.get_params(), time.perf_counter(), {}

        def fitted(mode: str, seed, **settings):
            field = type(self)(**dict(params, contraction=mode, seed=seed, **settings),
                               progress=self.progress)
            starts = field._fit(demonstrations, goal, equilibria, shared)
            return field, (field.fit_report_.get('away_pull') or {}).get('stalled', 0), starts

        chosen, stalled, starts = fitted('transverse', self.seed)
        stalled_full = None
        if stalled:
            self._say(f'{stalled} check starts stall with the LMIs across the path only: '
                      'fitting with the full LMIs too')
            # Where the kernel is chosen, the separable one's candidates alone: with the full
            # LMIs a curl-free field descends a potential that is convex where they hold, and
            # the full fits measured on LASA and the 3-D motions never chose it (learning.md).
            kernel = {'kernel': 'gaussian_separable'} if self.kernel == 'auto' else {}
            full, stalled_full, full_starts = fitted(
                'full', chosen.seed_, speed_profile=not chosen.speed_profile_.is_identity,
                **kernel)
            if stalled_full <= stalled:
                chosen, starts = full, full_starts
        chosen._certify_region(starts)     # only the field kept: its region is its own
        for name, value in vars(chosen).items():      # the learned state, and what it compiled
            if name not in params and name not in ('progress', 'annotations'):
                setattr(self, name, value)
        self.fit_report_ = dict(chosen.fit_report_, training_time=time.perf_counter() - start,
                                contraction={'used': chosen.contraction,
                                             'stalled_transverse': stalled,
                                             'stalled_full': stalled_full})
        return self

    def _variant(self, demos, goal, data, timed, averaged: bool, seed: int,
                 retimed: bool, away: bool, shared: dict) -> tuple:
        """
        Return ``(data, profile, contraction points, demonstration starts)`` of one fit.

        ``retimed``: the demonstrations retimed with their speed profile; else as
        demonstrated, with no profile. Either is scored against ``timed``. ``data.away`` is
        the pull away from the demonstrations (``away_pull``; none unless ``away``), anchored on
        the fitted samples and the demonstrations.
        """
        profile = SpeedProfile.identity(data.positions.shape[1])
        if retimed:
            if 'retimed' not in shared:
                shared['retimed'] = self._retimed(demos, goal, data.length_scale,
                                                  data.time_scale)
            demos, profile = shared['retimed']
            data = NormalisedData.from_demonstrations(demos, goal,
                                                      (data.length_scale, data.time_scale))
            data.speed = profile
        data.scored = timed
        demo_starts = np.array([data.positions[s.start] for s in data.demo_slices])
        if averaged:
            data = data.averaged(demos)
        n = data.positions.shape[1]
        if self.displaced_copies > 0:
            data.copies = displaced_copies(data.positions, data.velocities, data.demo_slices,
                                           float(self.displaced_copies))
        if self.contraction == 'transverse':
            data.ball_radius = goal_ball_radius(data.paths())
        data.away = self._away_pull(data, timed) if away else AwayPull.identity(n)
        return data, profile, self._contraction_points(data, seed), demo_starts

    def _contraction_points(self, data, seed: int) -> np.ndarray:
        """Return the LMIs' points of ``data`` (``NormalisedData.contraction_points``)."""
        return data.contraction_points(int(self.n_contraction_points),
                                       np.random.default_rng(seed), float(self.tube_radius))

    def _away_pull(self, data, timed) -> AwayPull:
        """Return the pull away from the demonstrations, anchored on fitted and timed samples."""
        return AwayPull.from_paths(
            data.paths() + timed.paths(),
            tube_radius=float(self.tube_radius), goal_radius=data.ball_radius)

    def _choose_away_rate(self, rng: np.random.Generator) -> Optional[dict]:
        """
        Set the away pull's rate: the first of ``RATES`` that leaves no check start stalled.

        If every rate leaves some, the one that leaves the fewest (the weaker on a tie). The
        pull is zero near the demonstrations, so the fit and its rollouts from the demonstrated
        starts are the same at any rate (``away_pull.py``). Returns the report's figures, None
        without a pull.
        """
        if self._away is None:
            return None
        pull = self._away
        starts = check_starts(pull.anchors, rng)
        scale = self.time_scale_ / self.length_scale_

        def path_field(z, rate):    # normalised states -> velocities, the pull at ``rate``
            # The pull's term is linear in its rate: the field is left as it is until chosen.
            g = self._path_velocity(z * self.length_scale_ + self.goal_) * scale
            return g + (rate / pull.rate - 1.0) * pull.term(z)

        stalled = {}
        for rate in RATES:
            stalled[rate] = int(np.sum(unreached(lambda z: path_field(z, rate), starts)))
            if stalled[rate] == 0:
                break
        rate = min(stalled, key=lambda r: (stalled[r], r))
        if rate != RATES[0] or stalled[rate]:
            self._say(f'away pull at rate {rate:g}: {stalled[rate]} of {len(starts)} check '
                      f'starts stall ({", ".join(f"{r:g}: {k}" for r, k in stalled.items())})')
        if rate != pull.rate:
            self.away_pull_ = pull.with_rate(rate)
            self._compile()
        return {'rate': rate, 'check_starts': len(starts), 'stalled': stalled[rate],
                'stalled_by_rate': {f'{r:g}': k for r, k in stalled.items()}}

    def _start_variant(self, variant: tuple, eq, settings: dict, shared: dict) -> dict:
        """
        Start fitting one variant of ``_variant``: a selection's stage 1, its candidates queued.

        Stage 1 (unconstrained fits) is the same whatever the contraction: taken from
        ``shared`` when a fit before this one did it. Returns the state
        :meth:`_finish_variant` completes (the given settings: nothing yet).
        """
        data, profile, points, _ = variant
        fit_with = CandidateFit(fit_normalised, data, eq, points, settings, say=self._say)
        selection = None
        if self.kernel == 'auto' or self.bandwidth is None or self.regularization is None:
            self._say('choosing settings from the data (held-out validation)'
                      + ('' if profile.is_identity else ', speed learned apart'))
            key = ('stage1', profile.is_identity)
            selection = start_selection(self, data, eq, fit_with, shared.get(key))
            shared.setdefault(key, selection['stage1'])
        return {'variant': variant, 'fit_with': fit_with, 'selection': selection}

    def _finish_variant(self, started: dict, scored) -> dict:
        """
        Choose the settings (or take the given ones): the variant :meth:`_start_variant` began.

        Returns ``{'fit', 'selection', 'variant', 'settings' (kernel, bandwidth, lambda),
        'score', 'per_demo'}``: the rollout errors on ``scored`` per demonstration (inf where
        a rollout failed) and their mean (0 when ``scored`` is None: nothing to compare).
        """
        variant = started['variant']
        profile = variant[1]
        selection = None
        if started['selection'] is not None:
            fit, selection = finish_selection(started['selection'])
            kernel, bandwidth, reg = (selection['kernel'], selection['bandwidth'],
                                      selection['regularization'])
        else:
            kernel, bandwidth, reg = self.kernel, self.bandwidth, self.regularization
            fit = started['fit_with'](kernel, bandwidth, reg)
        if not is_solved(fit['result'].status):
            raise SolverError(f'solver {fit["result"].solver} failed: status '
                              f'{fit["result"].status}', fit['result'].status)
        per_demo = np.zeros(1) if scored is None else rollout_errors(
            fit, kernel, scored, None if profile.is_identity else profile)
        return {'fit': fit, 'selection': selection, 'variant': variant,
                'settings': (kernel, bandwidth, reg), 'score': float(np.mean(per_demo)),
                'per_demo': per_demo}

    def _retimed(self, demos, goal, length_scale: float, time_scale: float) -> tuple:
        """Return the demonstrations retimed (speed never increasing) and the profile s."""
        retimed, centres, ratios, tangents = [], [], [], []
        for demo in demos:
            new, points, ratio = retime(demo, float(self.tau) / time_scale)
            retimed.append(new)
            centres.append((points - goal) / length_scale)
            ratios.append(ratio)
            tangents.append(path_tangents(points))
        profile = SpeedProfile.from_samples(np.vstack(centres), np.concatenate(ratios),
                                            np.vstack(tangents))
        self._say(f'speed along the path learned apart: {len(profile.ratios)} samples kept, '
                  f'slowest ratio {np.min(np.concatenate(ratios)):.2f}')
        return retimed, profile

    @staticmethod
    def _check_point(point, n: int, what: str) -> np.ndarray:
        try:
            point = np.asarray(point, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f'{what} must be a numeric vector') from None
        if point.shape != (n,):
            raise ValueError(f'{what} has dimension {point.size}, the demonstrations have {n}')
        if not np.all(np.isfinite(point)):
            raise ValueError(f'{what} is not finite: {point}')
        return point

    @staticmethod
    def _check_points(points, n: int, what: str) -> np.ndarray:
        try:
            points = np.atleast_2d(np.asarray(points, dtype=float))
        except (TypeError, ValueError):
            raise ValueError(f'{what} must be a numeric (k, n) array') from None
        if points.ndim != 2 or points.shape[1] != n:
            raise ValueError(f'{what} have shape {points.shape}, expected (k, {n})')
        if not np.all(np.isfinite(points)):
            raise ValueError(f'{what} are not finite')
        return points

    # -- evaluation ----------------------------------------------------------------------------

    def _compile(self) -> None:
        """Fold normalisation, goal and parameters into the arrays the hot path uses."""
        fmap = RandomFeatureMap(self.kernel_, self.omega_, self.phase_)
        self._in = self.omega_ / self.length_scale_                       # (D, n)
        self._bias = self.phase_ - self._in @ self.goal_                  # (D,)
        self._out = fmap.output_weights(self.theta_) * (self.length_scale_ / self.time_scale_)
        self._curl_free = self.kernel_ == 'curl_free'
        self._pull = getattr(self, 'goal_pull_', 0.0) / self.time_scale_          # 1/s
        away = getattr(self, 'away_pull_', None)
        self._away = None if away is None or away.is_identity else away

    def _require_fitted(self) -> None:
        if not hasattr(self, 'theta_'):
            raise RuntimeError('this ContractingVectorField is not fitted: call fit() or load()')

    def _as_states(self, x) -> tuple:
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        x2 = x[None, :] if single else x
        if x2.ndim != 2 or x2.shape[1] != self.n_dims_:
            raise ValueError(f'states must have shape ({self.n_dims_},) or (N, {self.n_dims_}),'
                             f' got {x.shape}')
        return x2, single

    def __call__(self, x) -> np.ndarray:
        """Return the velocity at ``x``: (n,) -> (n,) or (N, n) -> (N, n), units per second."""
        self._require_fitted()
        x2, single = self._as_states(x)
        v = self._path_velocity(x2)
        if not self.speed_profile_.is_identity:
            v *= self.speed_profile_((x2 - self.goal_) / self.length_scale_)[:, None]
        return v[0] if single else v

    def _feature_velocity(self, z: np.ndarray) -> np.ndarray:
        """Return the features' part of g (N, n), units per second, from their angles z (N, D)."""
        return (np.sin(z) if self._curl_free else np.cos(z)) @ self._out

    def _path_velocity(self, x2: np.ndarray) -> np.ndarray:
        z = x2 @ self._in.T + self._bias
        v = self._feature_velocity(z)
        if self._away is not None:      # the features faded where the away pull acts, plus it
            v = self._away.modulate((x2 - self.goal_) / self.length_scale_, v,
                                    self.length_scale_ / self.time_scale_)
        if self._pull:
            v -= self._pull * (x2 - self.goal_)
        return v

    def path_field(self, x) -> np.ndarray:
        """Return ``g(x)``, the contracting field before the speed profile: f = s g."""
        self._require_fitted()
        x2, single = self._as_states(x)
        v = self._path_velocity(x2)
        return v[0] if single else v

    def speed_ratio(self, x) -> np.ndarray:
        """Return ``s(x)`` in (0, 1]: () for (n,), (N,) for (N, n)."""
        self._require_fitted()
        x2, single = self._as_states(x)
        s = self.speed_profile_((x2 - self.goal_) / self.length_scale_)
        return s[0] if single else s

    def jacobian(self, x) -> np.ndarray:
        """
        Return the Jacobian ``df/dx`` at ``x``: (n, n) or (N, n, n), 1/second.

        With a speed profile, ``J_f = s J_g + g (grad s)^T``; the contraction constraints hold
        for ``path_jacobian`` (``J_g``).
        """
        self._require_fitted()
        x2, single = self._as_states(x)
        J = self._path_jacobian(x2)
        if not self.speed_profile_.is_identity:
            xn = (x2 - self.goal_) / self.length_scale_
            g = self._path_velocity(x2)
            s = self.speed_profile_(xn)
            grad = self.speed_profile_.gradient(xn) / self.length_scale_
            J = s[:, None, None] * J + g[:, :, None] * grad[:, None, :]
        return J[0] if single else J

    def path_jacobian(self, x) -> np.ndarray:
        """Return ``dg/dx`` of the path field: (n, n) or (N, n, n), 1/second."""
        self._require_fitted()
        x2, single = self._as_states(x)
        J = self._path_jacobian(x2)
        return J[0] if single else J

    def _path_jacobian(self, x2: np.ndarray) -> np.ndarray:
        z = x2 @ self._in.T + self._bias
        d = np.cos(z) if self._curl_free else -np.sin(z)                   # act'(z), (N, D)
        J = np.einsum('nd,da,db->nab', d, self._out, self._in)
        if self._away is not None:      # in normalised units: velocities x T / L, J x T
            features = self._feature_velocity(z) * (self.time_scale_ / self.length_scale_)
            J = self._away.modulated_jacobian((x2 - self.goal_) / self.length_scale_, features,
                                              J * self.time_scale_) / self.time_scale_
        if self._pull:
            J -= self._pull * np.eye(self.n_dims_)
        return J

    def potential(self, x) -> np.ndarray:
        """
        Return the potential V of a curl-free field: g = -grad V, V(goal) = 0.

        With a speed profile ``f = -s grad V``: V still decreases along the flow. Where the
        pull away from the demonstrations acts (``away_pull``: beyond its ``near`` distance of
        them) g is not ``-grad V``: the features' part is faded by ``1 - a(x)`` and the pull's
        ``-a(x) x`` added, which V does not include.

        Shape () or (N,), units^2 per second.
        """
        self._require_fitted()
        if not self._curl_free:
            raise ValueError('potential() exists only for the curl_free kernel, this field is '
                             f'{self.kernel_}')
        x2, single = self._as_states(x)
        z = x2 @ self._in.T + self._bias
        weights = (np.sqrt(2.0 / self.omega_.shape[0]) * self.theta_
                   * self.length_scale_ ** 2 / self.time_scale_)
        v = (np.cos(z) - np.cos(self.phase_)) @ weights
        if self._pull:
            v = v + 0.5 * self._pull * np.sum((x2 - self.goal_) ** 2, axis=1)
        return v[0] if single else v

    def global_field(self, rate=None, trust_time=None) -> GlobalField:
        """Return the closed loop that converges from anywhere (``convergence.py``)."""
        self._require_fitted()
        return GlobalField(self, rate, trust_time)

    def with_goal(self, goal) -> 'ContractingVectorField':
        """Return a copy of this field translated so that its attractor is at ``goal``."""
        self._require_fitted()
        goal = self._check_point(goal, self.n_dims_, 'goal')
        moved = copy.copy(self)
        moved.equilibria_ = self.equilibria_ - self.goal_ + goal
        moved.goal_ = goal
        moved.annotations = dict(self.annotations)
        moved._compile()
        return moved

    def summary(self) -> str:
        """
        Return one line: data, kernel, settings chosen, fit error, solve time, solver status.

        It ends with how many of the away pull's check starts the learned field alone leaves
        short of the goal, when any: a user should know the robot will wait there for the
        policy's correction (:meth:`global_field`) rather than follow the field home.
        """
        self._require_fitted()
        r = self.fit_report_
        fitted = ' (fitted to their average)' if r.get('averaged') else ''
        return (f'{r.get("n_demonstrations", "?")} demos, {r.get("n_samples", "?")} samples'
                f'{fitted}, '
                f'{self.kernel_} D={self.theta_.shape[0]}, bandwidth={self.bandwidth_:.3g}, '
                f'lambda={self.regularization_:.3g}, tau={self.tau_:.3g}, '
                f'{"LMIs across the path only, " if r.get("transverse") else ""}'
                f'fit error {r.get("fit_error", float("nan")):.3f}, '
                f'solve {r.get("solve_time", float("nan")):.2f} s, '
                f'status {r.get("solver_status", "?")}, max slack '
                f'{r.get("max_slack", 0.0):.2g}, {self._region_summary()}{self._stall_summary()}')

    def _stall_summary(self) -> str:
        check = self.fit_report_.get('away_pull') or {}
        if not check.get('stalled'):
            return ''
        return (f'; the field alone stops {check["stalled"]} of {check["check_starts"]} starts '
                "over the demonstrations' box short of the goal (the policy's correction takes "
                'them there after trust_time; demonstrations from there would help)')

    def _region_summary(self) -> str:
        region = getattr(self, 'region_', None)
        if region is None or not len(region):
            return 'no certified region (the correction applies everywhere)'
        eq = (region.equilibrium == 0) & np.all(region.centres == 0.0, axis=1)
        goal_radius = float(region.radii[eq].max()) if np.any(eq) else 0.0
        return (f'certified region {len(region)} balls, goal ball radius '
                f'{goal_radius * self.length_scale_:.3g}, margin {region.margin:.2g}/T')

    # -- persistence ---------------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        """Return the model file's bytes (pickle-free npz, see ``model_file``)."""
        self._require_fitted()
        metadata = {
            'settings': _jsonable(self.get_params()),
            'kernel': self.kernel_, 'bandwidth': self.bandwidth_,
            'regularization': self.regularization_, 'tau': self.tau_,
            'n_dims': self.n_dims_, 'seed': self.seed_, 'goal_pull': self.goal_pull_,
            'length_scale': self.length_scale_,
            'time_scale': self.time_scale_,
            'fit_report': _jsonable(self.fit_report_),
            'annotations': _jsonable(self.annotations),
        }
        arrays = {'omega': self.omega_, 'phase': self.phase_, 'theta': self.theta_,
                  'goal': self.goal_, 'equilibria': (self.equilibria_ - self.goal_)
                  / self.length_scale_, **self.region_.to_arrays()}
        if not self.speed_profile_.is_identity:
            arrays.update(self.speed_profile_.to_arrays())
        arrays.update(getattr(self, 'away_pull_', AwayPull.identity(self.n_dims_)).to_arrays())
        return model_file.encode(arrays, metadata)

    @classmethod
    def from_bytes(cls, data: bytes) -> 'ContractingVectorField':
        """Rebuild a field from ``to_bytes()`` output; ModelFileError if unusable."""
        arrays, meta = model_file.decode(data)
        try:
            settings = {k: v for k, v in meta['settings'].items()
                        if k in cls().get_params()}
            settings.setdefault('contraction', 'full')     # older files: the full LMIs only
            field = cls(**settings)
            field.kernel_ = str(meta['kernel'])
            field.bandwidth_ = float(meta['bandwidth'])
            field.regularization_ = float(meta['regularization'])
            field.tau_ = float(meta['tau'])
            field.n_dims_ = int(meta['n_dims'])
            # Files written before the seed was resolved per fit: their settings' seed.
            field.seed_ = meta.get('seed', field.seed)
            field.goal_pull_ = float(meta.get('goal_pull', 0.0))    # none before it existed
            if not (np.isfinite(field.goal_pull_) and field.goal_pull_ >= 0):
                raise ValueError(f'goal_pull {field.goal_pull_}')
            field.length_scale_ = float(meta['length_scale'])
            field.time_scale_ = float(meta['time_scale'])
            field.fit_report_ = dict(meta.get('fit_report') or {})
            field.annotations = dict(meta.get('annotations') or {})
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise model_file.ModelFileError(f'model metadata is incomplete: {error}') from None
        dims = field.annotations.get('dims')
        if dims is not None and not (isinstance(dims, list)
                                     and all(isinstance(name, str) for name in dims)):
            raise model_file.ModelFileError(f'model annotations give dims {dims!r}, not a list '
                                            'of axis names')
        field.omega_, field.phase_, field.theta_ = (arrays['omega'], arrays['phase'],
                                                    arrays['theta'])
        field.goal_ = arrays['goal']
        n, D = field.n_dims_, field.omega_.shape[0]
        expected_params = D if field.kernel_ == 'curl_free' else D * n
        if (field.kernel_ not in KERNELS or field.omega_.shape != (D, n)
                or field.phase_.shape != (D,) or field.theta_.shape != (expected_params,)
                or field.goal_.shape != (n,) or arrays['equilibria'].shape[1:] != (n,)
                or not 0 < field.length_scale_ < np.inf or not 0 < field.time_scale_ < np.inf):
            raise model_file.ModelFileError('model arrays are inconsistent with its metadata '
                                            f'(kernel {field.kernel_}, n={n}, D={D})')
        field.equilibria_ = field.goal_ + arrays['equilibria'] * field.length_scale_
        try:
            field.region_ = (ConvergenceRegion.from_arrays(arrays, n) if 'region_radii' in arrays
                             else ConvergenceRegion.empty(n))
        except (KeyError, ValueError) as error:
            raise model_file.ModelFileError(f'model region is unusable: {error}') from None
        try:
            field.speed_profile_ = SpeedProfile.from_arrays(arrays, n)
        except (KeyError, ValueError) as error:
            raise model_file.ModelFileError(f'model speed profile is unusable: {error}') from None
        try:
            field.away_pull_ = AwayPull.from_arrays(arrays, n)       # none in older files
        except (KeyError, ValueError) as error:
            raise model_file.ModelFileError(f'model away pull is unusable: {error}') from None
        field._compile()
        return field

    def save(self, path: str) -> None:
        """Write the model file atomically (temp file + rename)."""
        model_file.write_atomically(path, self.to_bytes())

    @classmethod
    def load(cls, path: str) -> 'ContractingVectorField':
        """Read a model file written by ``save``; ModelFileError if missing or unusable."""
        return cls.from_bytes(model_file.read(path))


def _jsonable(value):
    """Round-trip through JSON, turning numpy scalars/arrays into plain Python values."""
    return json.loads(json.dumps(value, default=_json_default))


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
