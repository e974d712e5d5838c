"""
A pull towards the goal that only acts away from the demonstrations.

Random Fourier features do not decay away from the data, and where no demonstration goes the
fitted features and the goal pull can cancel: a spurious equilibrium that stops a start off the
demonstrations short of the goal. The path field therefore has a second pull that is zero near
the demonstrations and grows away from them, and the features fade out where it acts
(normalised units, goal at the origin)::

    g(x) = (1 - a(x)) Phi(x)^T theta - (goal_pull + rate a(x)) x,
    a(x) = h((d(x) - near) / (far - near))

with ``h(t) = 3 t^2 - 2 t^3`` on [0, 1] (0 below, 1 above: a C^1 step) and ``d(x)`` (Lipschitz,
with kinks where two anchors are equally near) the distance to
the nearest *anchor* (the fitted and demonstrated samples, thinned to ``spacing``); a is zero
in the ball of contraction points around the goal too (``d`` is ``near`` at its edge and grows
from there, where nearer than the anchors). ``near`` exceeds the tube of
contraction points plus the anchors' spacing, so a = 0 (and its gradient too) at every sample
and at every point where the LMIs are imposed: the fit, its LMIs and the region's certificate
(which only certifies balls where a = 0, ``room``) are those of the field without it.
The term is fixed, not fitted, and ``-a x`` points to the goal, so far away the field heads
home at least at ``goal_pull + rate``. Where a = 1 the features are faded out altogether, so the
field there is the two pulls alone and has no equilibrium but the goal; a pull without the fade
(``fade=False``, model files written before it) adds the term to the features as they are.

The rate is the first of ``RATES`` at which the path field takes every start of a check (quasi-
random starts over the anchors' box, ``check_starts`` and ``unreached``) to the goal, else the
one that leaves the fewest stalled: a fit whose features would cancel the weak pull somewhere
in the box gets the stronger one. Stronger rates than ``RATES`` bend the paths of starts off the
demonstrations towards the goal more than they help (docs/learning.md).
"""

import math

from cvf_ros.learning.fixed_step import rk4_step
from cvf_ros.learning.speed_profile import thin
import numpy as np

RATE = 4.0              # the weakest rate far from the demonstrations, 1 / time_scale
RATES = (RATE, 2 * RATE)    # tried in turn by the fit until no check start stalls (else fewest)
CHECK_STARTS = 64       # quasi-random starts over the anchors' box, grown by CHECK_PAD a side
CHECK_PAD = 0.15
FLAT_AXIS = 0.01        # an axis narrower than this fraction of the widest is padded as it
CHECK_HORIZON = 30.0    # normalised time (mean demonstration durations)
CHECK_STEP = 0.02       # fixed RK4 step, normalised time
CHECK_GOAL = 0.02       # a check rollout has reached the goal within this normalised distance
NEAR = 0.1              # a = 0 within this distance of an anchor, normalised length
FAR = 0.6               # a = 1 beyond this distance
SPACING = 0.025         # anchors kept at least this far apart along each path
MAX_ANCHORS = 1500      # beyond, the spacing grows (and ``near`` with it)
BRUTE_FORCE_PAIRS = 65536   # nearest anchors by one product up to this many pairs, else k-d tree


def _thin(path: np.ndarray, spacing: float) -> np.ndarray:
    """Return the samples of ``path`` (K, n) that ``thin`` keeps (others within 1.5 spacing)."""
    if len(path) < 3:
        return path
    return thin(path, np.arange(len(path), dtype=float), spacing)[0]


class AwayPull:
    """
    The term ``-rate a(x) x`` of the module docstring, in normalised units (goal at 0).

    Attributes
    ----------
        anchors: (A, n) samples that ``a`` is zero near; rate: in 1 / time_scale; near, far:
        the distances (normalised) where ``a`` leaves 0 and reaches 1; goal_radius: the ball
        around the goal that counts as near too; fade: whether the features are multiplied by
        ``1 - a`` (``modulate``).

    """

    def __init__(self, anchors: np.ndarray, rate: float, near: float = NEAR, far: float = FAR,
                 goal_radius: float = 0.0, fade: bool = False):
        self.anchors = np.ascontiguousarray(anchors, dtype=float)
        self.rate, self.near, self.far = float(rate), float(near), float(far)
        self.goal_radius = float(goal_radius)
        self.fade = bool(fade)
        if self.anchors.ndim != 2:
            raise ValueError(f'anchors must be (A, n), got shape {self.anchors.shape}')
        if not (np.all(np.isfinite(self.anchors)) and np.isfinite(self.rate)
                and self.rate >= 0 and 0 <= self.near < self.far < np.inf
                and self.goal_radius >= 0):
            raise ValueError(f'an away pull needs finite anchors, rate >= 0 and 0 <= near < '
                             f'far, got rate {self.rate}, near {self.near}, far {self.far}, '
                             f'goal radius {self.goal_radius}')
        self._build()

    def _build(self) -> None:
        # Built here, not on first use: evaluators call the pull from several threads.
        from scipy.spatial import cKDTree
        self._tree = cKDTree(self.anchors) if len(self.anchors) else None
        self._last = 0         # index of the anchor found nearest to the last single state
        self._last_rows = np.zeros(0, int)    # and to each state of the last batch
        self._norms = np.einsum('ak,ak->a', self.anchors, self.anchors)

    @classmethod
    def identity(cls, n: int) -> 'AwayPull':
        """Return the pull that is zero everywhere (fits with further equilibria, old files)."""
        return cls(np.zeros((0, n)), 0.0)

    @classmethod
    def from_paths(cls, paths, rate: float = RATE, tube_radius: float = 0.0,
                   goal_radius: float = 0.0, fade: bool = True) -> 'AwayPull':
        """
        Anchor the pull on ``paths`` (each (K, n), normalised): zero near all of them.

        ``near`` is ``NEAR``, or more where the tube of contraction points (``tube_radius``)
        plus the anchors' spacing (a dropped sample lies within 1.5 spacing of an anchor)
        would reach it.
        """
        spacing = SPACING
        while True:
            anchors = np.vstack([_thin(np.asarray(p, dtype=float), spacing) for p in paths])
            if len(anchors) <= MAX_ANCHORS:
                break
            spacing *= 1.5
        near = max(NEAR, float(tube_radius) + 2.0 * spacing)
        return cls(anchors, rate, near, max(FAR, 2.0 * near), goal_radius, fade)

    def with_rate(self, rate: float) -> 'AwayPull':
        """Return the same pull (anchors, distances, fade) at another rate."""
        return AwayPull(self.anchors, rate, self.near, self.far, self.goal_radius, self.fade)

    @property
    def is_identity(self) -> bool:
        return self.rate == 0.0 or len(self.anchors) == 0

    def __getstate__(self):
        state = dict(self.__dict__)
        state['_tree'] = None          # rebuilt on unpickling: small to the stage-2 workers
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._build()

    def _nearest(self, x: np.ndarray) -> tuple:
        """Return ``(distance (N,), nearest anchor's index (N,))`` for states (N, n)."""
        if len(x) * len(self.anchors) <= BRUTE_FORCE_PAIRS:
            # A few states (a batch of rollout steps): |a|^2 - 2 a.x + |x|^2, one product.
            squared = self._norms - 2.0 * (x @ self.anchors.T)
            index = np.argmin(squared, axis=1)
            closest = squared[np.arange(len(x)), index]
            return np.sqrt(np.maximum(closest + np.einsum('nk,nk->n', x, x), 0.0)), index
        return self._tree.query(x)

    def _distance(self, x: np.ndarray, gradient: bool = False) -> tuple:
        """
        Return ``(d (N,), dd/dx (N, n) or None)``, the distance that ``a`` steps on.

        The nearest anchor's distance, or ``near`` plus the distance to the goal ball,
        whichever is smaller (a = 0 in that ball too). Without the gradient, when every
        anchor distance is within ``near``, those are returned (a = 0 either way).
        """
        d, index = self._nearest(x)
        self._last_rows = index
        if not gradient and (self.goal_radius <= 0.0 or float(d.max()) <= self.near):
            return d, None
        radius = np.linalg.norm(x, axis=1)
        ball = self.near + np.maximum(radius - self.goal_radius, 0.0)
        use_ball = (ball < d) & (self.goal_radius > 0.0)
        d = np.where(use_ball, ball, d)
        if not gradient:
            return d, None
        away = x - self.anchors[index]
        towards = np.where(use_ball[:, None], x, away)
        length = np.where(use_ball, radius, np.linalg.norm(away, axis=1))
        return d, towards / np.maximum(length, 1e-300)[:, None]

    def _step(self, x: np.ndarray, gradient: bool = False) -> tuple:
        """Return ``(a (N,), da/dx (N, n) or None)`` at states (N, n)."""
        if not len(x):
            return np.zeros(0), (np.zeros((0, x.shape[1])) if gradient else None)
        if not gradient:
            # As in ``_one``: each state's anchor found nearest in the last batch of as many
            # states (a rollout's next stage) bounds d from above, and settles a = 0 when all
            # are within ``near`` (exact either way; another thread's batch only makes it miss).
            last = self._last_rows
            if len(last) == len(x):
                gap = self.anchors[last] - x
                if float(np.einsum('nk,nk->n', gap, gap).max()) <= self.near * self.near:
                    return np.zeros(len(x)), None
        d, dd = self._distance(x, gradient)
        width = self.far - self.near
        t = np.clip((d - self.near) / width, 0.0, 1.0)
        a = t * t * (3.0 - 2.0 * t)
        if not gradient:
            return a, None
        return a, (6.0 * t * (1.0 - t) / width)[:, None] * dd

    def _one(self, x: np.ndarray) -> float:
        """Return ``a`` at one state (n,) as ``_step``, in few array operations (a tick)."""
        # Any anchor bounds d from above: the last one found nearest usually settles a = 0 for
        # the next state of a rollout or a control loop without a search (exact either way,
        # also when another thread's call has just replaced the index).
        step = self.anchors[self._last] - x
        if float(step @ step) <= self.near * self.near:
            return 0.0
        squared = self._norms - 2.0 * (self.anchors @ x)
        nearest = int(np.argmin(squared))      # read once: another thread may replace _last
        self._last = nearest
        xx = float(x @ x)
        d = math.sqrt(max(float(squared[nearest]) + xx, 0.0))
        if self.goal_radius > 0.0:
            d = min(d, self.near + max(math.sqrt(xx) - self.goal_radius, 0.0))
        t = (d - self.near) / (self.far - self.near)
        if t <= 0.0:
            return 0.0
        return 1.0 if t >= 1.0 else t * t * (3.0 - 2.0 * t)

    def coefficient(self, x: np.ndarray) -> np.ndarray:
        """Return ``a(x)`` in [0, 1]: (n,) -> float, (N, n) -> (N,)."""
        x = np.asarray(x, dtype=float)
        if self.is_identity:
            return 0.0 if x.ndim == 1 else np.zeros(x.shape[:-1])
        if x.ndim == 1:
            return self._one(x)
        if len(x) == 1:
            return np.array([self._one(x[0])])
        return self._step(x)[0]

    def term(self, x: np.ndarray) -> np.ndarray:
        """Return ``-rate a(x) x``: (n,) or (N, n), normalised velocity."""
        x = np.asarray(x, dtype=float)
        if self.is_identity:
            return np.zeros_like(x)
        if x.ndim == 1:
            return (-self.rate * self._one(x)) * x
        if len(x) == 1:
            return (-self.rate * self._one(x[0])) * x
        return (-self.rate * self._step(x)[0])[:, None] * x

    def modulate(self, x: np.ndarray, features: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """
        Return ``(1 - a(x)) features + scale * term(x)`` at states (N, n): (N, n).

        ``features`` (N, n) are the features' velocities at ``x`` in any unit, ``scale`` takes
        the term (normalised) to that unit. Without the fade the features are kept as they are.
        """
        x = np.atleast_2d(np.asarray(x, dtype=float))
        features = np.asarray(features, dtype=float)
        if self.is_identity:
            return features.copy()
        a = self._step(x)[0]
        out = features * (1.0 - a)[:, None] if self.fade else features.copy()
        return out - (scale * self.rate * a)[:, None] * x

    def modulated_jacobian(self, x: np.ndarray, features: np.ndarray,
                           feature_jacobians: np.ndarray) -> np.ndarray:
        """
        Return the Jacobian of ``modulate`` at (N, n) states, scale 1: (N, n, n).

        ``(1 - a) J_F - F (grad a)^T + jacobian(x)`` (without the fade ``J_F + jacobian(x)``),
        from the features' velocities F (N, n) and Jacobians J_F (N, n, n) there.
        """
        x = np.atleast_2d(np.asarray(x, dtype=float))
        J = np.array(feature_jacobians, dtype=float)
        if self.is_identity:
            return J
        a, grad = self._step(x, gradient=True)          # one search for both terms
        if self.fade:
            J = (1.0 - a)[:, None, None] * J - features[:, :, None] * grad[:, None, :]
        return J + self._term_jacobian(x, a, grad)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Return ``d(-rate a x)/dx = -rate (a I + x (grad a)^T)`` at (N, n): (N, n, n)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if self.is_identity:
            return np.zeros((len(x), x.shape[1], x.shape[1]))
        return self._term_jacobian(x, *self._step(x, gradient=True))

    def _term_jacobian(self, x: np.ndarray, a: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``jacobian`` from ``a`` (N,) and its gradient (N, n) at the states (N, n)."""
        return -self.rate * (a[:, None, None] * np.eye(x.shape[1])
                             + x[:, :, None] * grad[:, None, :])

    def room(self, x: np.ndarray) -> np.ndarray:
        """Return (N,) how far a ball around x may reach keeping a = 0 (<= 0: a may not be)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if self.is_identity:
            return np.full(len(x), np.inf)
        d, _ = self._nearest(x)
        return np.maximum(self.near - d, self.goal_radius - np.linalg.norm(x, axis=1))

    def to_arrays(self) -> dict:
        """Return the arrays for the model file (none for the identity)."""
        if self.is_identity:
            return {}
        return {'away_anchors': self.anchors,
                'away_scalars': np.array([self.rate, self.near, self.far, self.goal_radius,
                                          float(self.fade)])}

    @classmethod
    def from_arrays(cls, arrays: dict, n: int) -> 'AwayPull':
        """
        Rebuild from ``to_arrays``. ValueError if bad.

        A file without the arrays (older) has no pull; one whose scalars lack the fade flag
        (four of them, older) has the pull without the fade.
        """
        if 'away_anchors' not in arrays:
            return cls.identity(n)
        anchors = np.asarray(arrays['away_anchors'], dtype=float)
        scalars = np.asarray(arrays.get('away_scalars', []), dtype=float).reshape(-1)
        if anchors.ndim != 2 or anchors.shape[1] != n or scalars.shape not in ((4,), (5,)):
            raise ValueError(f'away pull arrays of shapes {anchors.shape}, {scalars.shape} '
                             f'for n = {n}')
        if len(scalars) == 5 and scalars[4] not in (0.0, 1.0):
            raise ValueError(f'away pull fade flag {scalars[4]!r}: must be 0 or 1')
        return cls(anchors, *scalars[:4], fade=len(scalars) == 5 and bool(scalars[4]))


def check_starts(anchors: np.ndarray, rng: np.random.Generator,
                 n_starts: int = CHECK_STARTS) -> np.ndarray:
    """
    Return (n_starts, n) quasi-random starts over the box of ``anchors``.

    The box is grown by ``CHECK_PAD`` of its size on each side (of the widest size along an axis
    narrower than ``FLAT_AXIS`` of it): starts off the demonstrations but among them, where a
    user would start the robot. The points are the additive recurrence
    ``frac(u + k alpha)`` with ``alpha_j = phi^-(j + 1)``, ``phi`` the root of ``phi^(n + 1) =
    phi + 1`` (Roberts' generalised golden ratio: low discrepancy in any n), shifted by a
    uniform ``u`` from ``rng``; scipy.stats' Halton would add that module's import to every
    ``cvf train``.
    """
    n = anchors.shape[1]
    phi = 2.0
    for _ in range(60):         # fixed point of phi = (1 + phi)^(1 / (n + 1)), converges fast
        phi = (1.0 + phi) ** (1.0 / (n + 1))
    alpha = phi ** -np.arange(1.0, n + 1.0)
    unit = (rng.uniform(size=n) + np.arange(int(n_starts))[:, None] * alpha) % 1.0
    lower, upper = anchors.min(0), anchors.max(0)
    extent = upper - lower
    # A flat axis (a planar motion recorded in 3-D, an orientation that does not turn) is
    # padded as the widest, so that starts off the plane are checked too.
    flat = extent < FLAT_AXIS * extent.max()
    pad = CHECK_PAD * np.where(flat, extent.max(), extent)
    return lower - pad + unit * (extent + 2.0 * pad)


def unreached(path_field, starts: np.ndarray, horizon: float = CHECK_HORIZON,
              step: float = CHECK_STEP, goal_radius: float = CHECK_GOAL) -> np.ndarray:
    """
    (N,) bool: which rollouts from ``starts`` (N, n) do not reach the goal (the origin).

    ``path_field`` maps normalised states (N, n) to normalised velocities. Fixed-step RK4 of
    all starts at once for ``horizon``; a rollout counts as reached once within
    ``goal_radius``. It stops early once every rollout left has stalled (moved less than
    ``goal_radius`` / 10 in the last 50 steps): a spurious equilibrium.
    """
    x = np.array(starts, dtype=float)
    alive = np.linalg.norm(x, axis=1) > goal_radius
    before = x.copy()
    with np.errstate(over='ignore', invalid='ignore'):
        for k in range(int(np.ceil(horizon / step))):
            if not alive.any():
                break
            x[alive] = rk4_step(path_field, x[alive], step)
            alive &= np.isfinite(x).all(axis=1) & (np.linalg.norm(x, axis=1) > goal_radius)
            if k % 50 == 49:
                moved = np.linalg.norm(x[alive] - before[alive], axis=1)
                if np.all(moved < 0.1 * goal_radius):
                    break
                before = x.copy()
    return alive | ~np.isfinite(x).all(axis=1)
