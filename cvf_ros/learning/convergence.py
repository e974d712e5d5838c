"""
Convergence from anywhere: a certified region and a minimal Lyapunov correction outside it.

Inside the certified region the learned field is kept as it is.

**Tube lemma.** Let ``gamma`` be a trajectory of ``f`` and suppose ``lambda_max(S) <= -m < 0``
(``S`` the symmetric Jacobian) on every ball ``B(gamma(t), rho)``, t >= 0. A trajectory ``x``
with ``|x(0) - gamma(0)| < rho`` has ``e = x - gamma`` with
``d/dt |e|^2 / 2 = e . (f(x) - f(gamma)) = e . (int_0^1 S(gamma + s e) ds) e <= -m |e|^2``
while ``x`` is in that ball (the ball is convex), so ``|e|`` decays like ``exp(-m t)`` and ``x``
never leaves: ``x`` follows ``gamma`` to its equilibrium.

**The region.** ``certificate.py`` proves ``lambda_max(S) <= -m`` on a ball of radius ``r(p)``
around any point ``p``. We roll ``f`` out from the demonstration starts and points near the
demonstrations, sample each rollout every ``<= delta``, and give sample
``i`` the radius ``rho_i = min_{j >= i} r(p_j) - 2 delta`` (the ``2 delta`` covers the path
between samples), ending in a certified ball around an equilibrium, or in a ball already in
the region (then ``rho_i`` is also capped by how deep the rollout is inside that ball). By the
lemma every state in a ball ``B(p_i, rho_i)`` converges to that equilibrium and stays within
``rho_i + delta`` of the samples after ``p_i``: the union of the balls (the *certified region*)
is where ``f`` is used unchanged.

**Outside.** With ``V = |x - goal|^2`` and a rate ``k``, the corrected field

    F(x) = f(x) - max(0, (x - g) . f(x) + k |x - g|^2) (x - g) / |x - g|^2

has ``dV/dt <= -2 k V``: the state reaches the certified ball around the goal (part of the
region) in finite time, unless it enters the region before. ``F = f`` wherever ``f`` already
decreases ``V`` at rate ``k``, so the correction is minimal.

**The closed loop** (a hybrid controller with a clock): the learned field ``f`` for the first
``trust_time`` (default 2 mean demonstration durations: the demonstrated motions are reproduced
exactly, even where they move away from the goal); then, unless the state is in the certified
region, ``F`` until it enters it; then ``f`` for good. Every start converges to an equilibrium,
and with one equilibrium (the goal) the closed loop is globally asymptotically stable: after
the trusted phase, ``V`` decays exponentially until the state is in the region, where the
tube lemma takes over; near the goal the certified ball gives Lyapunov stability. Moving the
goal translates everything (the region is stored relative to the goal). What is not claimed:
that ``f`` alone converges from everywhere (it does not, see the grid figures).

**Several equilibria** (``fit(..., equilibria=...)``): ``F`` corrects towards the nearest one,
so within each one's Voronoi cell the distance to it decays; the region holds tubes to each.
Proven: a state in a ball of the region converges to that ball's equilibrium. Not proven: which
equilibrium a start outside the region ends at, and the motion along the boundary between two
cells, where ``F`` switches.

All arrays are in the estimator's normalised coordinates (``field.py``) unless said otherwise.
"""

from dataclasses import dataclass

from cvf_ros.learning.certificate import DEFAULT_MARGIN, FieldDerivatives
import numpy as np
from scipy.integrate import RK45
from scipy.spatial import cKDTree

DEFAULT_RATE = 0.5          # k of the correction, in 1 / time_scale_
DEFAULT_TRUST_TIME = 2.0    # the learned field runs unchanged this long, in time_scale_
SAMPLE_SPACING = 0.01       # delta, in length_scale_
ROLLOUT_HORIZON = 30.0      # in time_scale_ (the paper's 30 T)
DEEP = 0.5                  # a rollout stops this deep (relative) inside a ball of the region


@dataclass
class ConvergenceRegion:
    """
    A union of balls from each of which the learned field provably converges.

    Attributes
    ----------
        centres: (K, n) ball centres, normalised.
        radii: (K,) entry radii rho_i: a state inside ``B(centres[i], radii[i])`` converges.
        spacing: delta: a converging state stays in the union of the balls grown by delta.
        equilibrium: (K,) index of the equilibrium each ball converges to.
        margin: the contraction margin m proven on the tubes, 1 / time_scale_.

    """

    centres: np.ndarray
    radii: np.ndarray
    spacing: float
    equilibrium: np.ndarray
    margin: float

    def __post_init__(self):
        self.centres = np.asarray(self.centres, dtype=float)
        self.radii = np.asarray(self.radii, dtype=float)
        self.equilibrium = np.asarray(self.equilibrium, dtype=int)
        self._tree = cKDTree(self.centres) if len(self.radii) else None
        self._max_radius = float(self.radii.max()) if len(self.radii) else 0.0

    @classmethod
    def empty(cls, n: int) -> 'ConvergenceRegion':
        """Return a region with no balls (the corrected field applies everywhere)."""
        return cls(np.zeros((0, n)), np.zeros(0), SAMPLE_SPACING, np.zeros(0, int), 0.0)

    def __len__(self) -> int:
        return int(len(self.radii))

    def _near(self, x: np.ndarray, reach: float) -> tuple:
        """Return (indices (k,), distances (k,)) of the centres within ``reach`` of x."""
        if self._tree is None:
            return np.zeros(0, int), np.zeros(0)
        near = np.asarray(self._tree.query_ball_point(x, reach), dtype=int)
        return near, np.linalg.norm(self.centres[near] - x, axis=1)

    def depth(self, x: np.ndarray, grow: float = 0.0) -> float:
        """``max_i (radii_i + grow - |x - centres_i|)``: > 0 inside; -inf if none is near."""
        near, gaps = self._near(x, self._max_radius + grow)
        return float(np.max(self.radii[near] + grow - gaps)) if len(near) else -np.inf

    def relative_depths(self, points: np.ndarray) -> tuple:
        """
        Return ``(ball (m,), relative depth (m,))`` of the ball each point (m, n) is deepest in.

        The relative depth ``1 - |x - centres_i| / radii_i`` is 1 at a centre, > 0 inside;
        points near no ball get ``(-1, -inf)``.
        """
        points = np.asarray(points, dtype=float)
        ball = np.full(len(points), -1)
        best = np.full(len(points), -np.inf)
        if self._tree is None or not len(points):
            return ball, best
        pairs = cKDTree(points).sparse_distance_matrix(self._tree, self._max_radius,
                                                       output_type='ndarray')
        relative = 1.0 - pairs['v'] / self.radii[pairs['j']]
        np.maximum.at(best, pairs['i'], relative)
        hit = relative == best[pairs['i']]
        ball[pairs['i'][hit]] = pairs['j'][hit]
        return ball, best

    def distance(self, x: np.ndarray):
        """
        Return a lower bound on the distance from x to the region (0 inside; inf if empty).

        x (n,) gives a float, (m, n) an (m,) array.
        """
        x = np.asarray(x, dtype=float)
        if self._tree is None:
            return np.inf if x.ndim == 1 else np.full(len(x), np.inf)
        nearest, _ = self._tree.query(x)
        bound = np.maximum(nearest - self._max_radius, 0.0)
        return float(bound) if x.ndim == 1 else bound

    def contains(self, x: np.ndarray, grow: float = 0.0) -> bool:
        """Whether the normalised state x (n,) is inside the (grown) region."""
        return self.depth(x, grow) > 0.0

    def to_arrays(self) -> dict:
        """Arrays for the model file."""
        return {'region_centres': self.centres, 'region_radii': self.radii,
                'region_equilibrium': self.equilibrium,
                'region_scalars': np.array([self.spacing, self.margin])}

    @classmethod
    def from_arrays(cls, arrays: dict, n: int) -> 'ConvergenceRegion':
        """Inverse of :meth:`to_arrays`; ValueError if inconsistent."""
        centres = np.asarray(arrays['region_centres'], dtype=float)
        radii = np.asarray(arrays['region_radii'], dtype=float).reshape(-1)
        eq = np.asarray(arrays['region_equilibrium']).reshape(-1)
        scalars = np.asarray(arrays['region_scalars'], dtype=float).reshape(-1)
        if (centres.ndim != 2 or centres.shape != (len(radii), n) or eq.shape != radii.shape
                or scalars.shape != (2,) or not np.all(np.isfinite(centres))
                or not np.all(radii > 0) or not np.all(np.isfinite(scalars))):
            raise ValueError('the certified region arrays are inconsistent')
        return cls(centres, radii, float(scalars[0]), eq.astype(int), float(scalars[1]))

    def summary(self) -> dict:
        """JSON-able description for reports."""
        return {'balls': len(self), 'spacing': self.spacing, 'margin': self.margin,
                'max_radius': self._max_radius,
                'mean_radius': float(self.radii.mean()) if len(self) else 0.0}


def region_starts(positions: np.ndarray, demo_starts: np.ndarray, rng,
                  n_near: int = 20) -> np.ndarray:
    """
    Normalised starts whose rollouts build the region, most important first.

    The demonstration starts, then ``n_near`` demonstration samples moved by up to 0.15 (to
    cover the states near the demonstrations).
    """
    n = positions.shape[1]
    idx = rng.choice(len(positions), size=n_near)
    direction = rng.standard_normal((n_near, n))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    near = positions[idx] + 0.15 * rng.uniform(0.0, 1.0, (n_near, 1)) * direction
    return np.vstack([demo_starts, near])


def _batch_rollouts(velocity, starts: np.ndarray, stop, stalled, horizon: float,
                    spacing: float) -> list:
    """
    Roll ``velocity`` out from every start (S, n) at once; return each one's samples (K, n).

    The rollouts are one stacked ODE (RK45), restarted on the rest whenever some end: a rollout
    ends at its first sample where ``stop(states (k, n)) (k,)`` holds (arrived), or not
    arrived at a step end where ``stalled(x (k, n), v (k, n)) (k,)`` holds (``v`` the step's
    mean velocity), or at the horizon; if the integrator fails (its step below rounding), every
    rollout still running ends there, not arrived (a smaller region, never a wrong one). Each
    step is cut into pieces of equal time whose share of the step's chord is at most
    ``spacing``; along a curved step two consecutive samples can be slightly further apart (far
    inside the 2 delta the tubes leave).
    The tolerances (rtol 1e-7, atol 1e-9) bound the RMS error norm over all the rollouts, so a
    rollout's own can be up to sqrt(S) times larger: still orders of magnitude below delta.
    """
    starts = np.asarray(starts, dtype=float)
    count, n = starts.shape
    ids, states = [np.arange(count)], [starts]       # every sample, with its rollout's index
    active = np.flatnonzero(~stop(starts))
    t, y, first_step = 0.0, starts[active].ravel(), None
    while len(active):
        solver = RK45(lambda _t, s: velocity(s.reshape(-1, n)).ravel(), t, y, horizon,
                      rtol=1e-7, atol=1e-9, first_step=first_step)
        ended = np.zeros(len(active), bool)
        while not ended.any() and solver.status == 'running':
            y_old = solver.y.reshape(-1, n)
            solver.step()
            if solver.status == 'failed':
                break
            y_new = solver.y.reshape(-1, n)
            # Each rollout's step cut into ceil(chord / spacing) pieces, evaluated together.
            pieces = np.maximum(1, np.ceil(np.linalg.norm(y_new - y_old, axis=1)
                                           / spacing).astype(int))
            row = np.repeat(np.arange(len(active)), pieces)
            fraction = (np.arange(len(row)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
                        + 1) / pieces[row]
            times, column = np.unique(solver.t_old + fraction * (solver.t - solver.t_old),
                                      return_inverse=True)
            step_states = solver.dense_output()(times).reshape(len(active), n, -1)
            step_states = step_states[row, :, column]                # (P, n), time-ordered
            hit = stop(step_states)
            first_hit = np.full(len(active), len(row))
            np.minimum.at(first_hit, row[hit], np.flatnonzero(hit))
            keep = np.arange(len(row)) <= first_hit[row]
            ids.append(active[row[keep]])
            states.append(step_states[keep])
            mean_velocity = (y_new - y_old) / (solver.t - solver.t_old)
            ended |= (first_hit < len(row)) | stalled(y_new, mean_velocity)
        if solver.status != 'running':
            ended[:] = True
        # The next solver starts with the last step, shortened to what is left of the horizon.
        t = solver.t
        first_step = min(solver.step_size, horizon - t) if solver.step_size else None
        y = solver.y.reshape(-1, n)[~ended].ravel()
        active = active[~ended]
    ids, states = np.concatenate(ids), np.vstack(states)
    order = np.argsort(ids, kind='stable')
    return np.split(states[order], np.cumsum(np.bincount(ids, minlength=count))[:-1])


def _stalled(x: np.ndarray, velocity: np.ndarray, horizon: float,
             region: ConvergenceRegion) -> np.ndarray:
    """(k,) whether states x (k, n) could not reach ``region`` within ``horizon`` at velocity."""
    return horizon * np.linalg.norm(velocity, axis=1) < region.distance(x)


def _add_tube(region: ConvergenceRegion, start: np.ndarray, samples: np.ndarray,
              derivatives: FieldDerivatives, margin: float, stats: dict) -> ConvergenceRegion:
    """
    Return the region with the tube of one rollout (samples (K, n) from ``start``) added.

    The rollout is cut where it is first deep in a ball of ``region``; one that never is did
    not converge and adds nothing. Counts go to ``stats``.
    """
    stats['rollouts'] += 1
    if region.contains(start):
        stats['certified_starts'] += 1
        return region
    best, relative = region.relative_depths(samples)
    deep = np.flatnonzero(relative >= DEEP)
    if not len(deep):
        return region
    stats['converged'] += 1
    samples, best = samples[:deep[0] + 1], int(best[deep[0]])
    entry_depth = relative[deep[0]] * float(region.radii[best])    # absolute depth there
    spacing = region.spacing
    rho = np.minimum.accumulate(derivatives.certified_radii(samples, margin)[::-1])[::-1]
    rho = np.minimum(rho - 2.0 * spacing, entry_depth)
    keep = rho > 0
    if not np.any(keep):
        return region
    if keep[0]:
        stats['certified_starts'] += 1
    owner = np.full(int(keep.sum()), region.equilibrium[best])
    return ConvergenceRegion(np.vstack([region.centres, samples[keep]]),
                             np.concatenate([region.radii, rho[keep]]), spacing,
                             np.concatenate([region.equilibrium, owner]), margin)


def build_region(field, starts: np.ndarray, margin: float = DEFAULT_MARGIN,
                 spacing: float = SAMPLE_SPACING, horizon: float = ROLLOUT_HORIZON):
    """
    Certify tubes around rollouts of ``field`` from normalised ``starts`` (S, n).

    Returns
    -------
        ``(region, stats)``: the :class:`ConvergenceRegion` and a dict of counts.

    """
    derivatives = FieldDerivatives(field)
    equilibria = (field.equilibria_ - field.goal_) / field.length_scale_      # (k, n)
    eq_radii = derivatives.certified_radii(equilibria, margin)
    # Certified balls around the equilibria: a state there converges (the lemma with
    # gamma = the equilibrium itself).
    if eq_radii.max() > 0:
        spacing = min(spacing, 0.25 * float(eq_radii.max()))
    stats = {'rollouts': 0, 'converged': 0, 'certified_starts': 0,
             'equilibrium_radii': eq_radii.tolist()}
    holds = eq_radii > 0
    if not np.any(holds):
        return ConvergenceRegion.empty(field.n_dims_), stats
    region = ConvergenceRegion(equilibria[holds], eq_radii[holds], spacing,
                               np.flatnonzero(holds), margin)
    starts = np.asarray(starts, dtype=float)
    # Every start is rolled out (one stacked ODE) until it is deep in an equilibrium's ball
    # (half its radius in, so that every state within the final tube radius of it is inside
    # that ball too); a rollout that could not reach those balls within the horizon even at its
    # present speed has stalled (at a spurious equilibrium, typically) and is given up there,
    # rather than integrated to the horizon in stiff steps near that equilibrium. Then, start
    # by start, each rollout is cut where it is first deep in the region built so far (one
    # batch of rollouts to the equilibria costs fewer steps than batches that stop at the
    # growing region: the stiffest rollout sets the steps of each batch).
    balls = region
    rollouts = _batch_rollouts(
        derivatives.velocity, starts, lambda x: balls.relative_depths(x)[1] >= DEEP,
        lambda x, v: _stalled(x, v, horizon, balls), horizon, spacing)
    for start, samples in zip(starts, rollouts):
        region = _add_tube(region, start, samples, derivatives, margin, stats)
    return region, stats


class GlobalField:
    """
    The closed loop of the module docstring: ``F`` outside the certified region, ``f`` inside.

    Parameters
    ----------
    field
        a fitted ContractingVectorField with a ``region_``.
    rate
        k of the correction, 1 / time_scale_ (default the field's
        ``convergence_rate``).
    trust_time
        how long the learned field runs unchanged from a start, in time_scale_
        (default the field's ``trust_time``); ``trust_seconds`` is that in seconds.

    Which of the two applies is a mode, as in any hybrid controller: ``learned`` is entered when
    the state is inside the region and kept while it stays inside the region grown by its
    spacing (where the proof keeps it, unless pushed); see :meth:`update_mode`. All states and
    velocities here are in the field's user units.

    """

    def __init__(self, field, rate=None, trust_time=None):
        field._require_fitted()
        self.field = field
        self.region = field.region_
        self.rate = float(field.convergence_rate if rate is None else rate)
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f'the correction rate must be > 0, got {self.rate}')
        trust = float(field.trust_time if trust_time is None else trust_time)
        if not (np.isfinite(trust) and trust >= 0):
            raise ValueError(f'trust_time must be >= 0, got {trust}')
        self.trust_seconds = trust * field.time_scale_
        self._k = self.rate / field.time_scale_

    def _normalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self.field.goal_) / self.field.length_scale_

    def depth(self, x) -> float:
        """How far (normalised length) the state (n,) is inside the region; < 0 outside."""
        return max(self.region.depth(self._normalise(x)), -1e6)

    def inside(self, x, grow: bool = False) -> bool:
        """Whether the state (n,) is in the region (grown by its spacing when ``grow``)."""
        return self.region.contains(self._normalise(x), self.region.spacing if grow else 0.0)

    def update_mode(self, x, learned: bool) -> bool:
        """Return the mode after the state ``x``: enter inside, leave only outside the grown."""
        return self.inside(x, grow=learned)

    def corrected(self, x) -> np.ndarray:
        """
        Return ``F(x)`` (n,): f minimally corrected so that |x - z|^2 decays at 2k.

        ``z`` is the nearest equilibrium (the goal when it is the only one).
        """
        velocity = np.asarray(self.field(x), dtype=float)
        x = np.asarray(x, dtype=float)
        equilibria = self.field.equilibria_
        nearest = equilibria[int(np.argmin(np.sum((equilibria - x) ** 2, axis=1)))] \
            if len(equilibria) > 1 else self.field.goal_
        error = x - nearest
        size = float(error @ error)
        excess = float(error @ velocity) + self._k * size
        if excess > 0.0 and size > 0.0:
            velocity = velocity - (excess / size) * error
        return velocity

    def velocity(self, x, learned: bool) -> np.ndarray:
        """Return what the closed loop commands at a state (n,) in the given mode."""
        return np.asarray(self.field(x), dtype=float) if learned else self.corrected(x)

    def __call__(self, x) -> np.ndarray:
        """Memoryless version: f inside the grown region, F outside (for plots and checks)."""
        return self.velocity(x, self.inside(x, grow=True))
