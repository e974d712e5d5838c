"""
Certificates of contraction on whole regions, not only at the constraint points.

The LMIs hold at sampled points; between them the field is only as contracting as its
smoothness allows. For a random-feature field ``f(x) = sum_j a(w_j.x + b_j) u_j`` (``a`` = sin
for curl-free, cos for Gaussian separable, ``u_j`` the output weights) every derivative is a
weighted sum of the same terms, so the symmetric Jacobian ``S(x) = (J + J^T) / 2`` obeys, for
any step ``d``:

    lambda_max(S(p + d)) <= lambda_max(S(p)) + G(p) |d| + M2 |d|^2 / 2        (Taylor)
    lambda_max(S(p + d)) <= lambda_max(S(p)) + L1 |d|                          (Lipschitz)

with ``G(p)^2 = sum_k |dS/dx_k (p)|_F^2`` computed at ``p``, ``L1 = sum_j |u_j| |w_j|^2`` (for
curl-free ``|u_j| = c |theta_j| |w_j|``: the ``|w_j|^3`` terms) and ``M2 = sum_j |u_j| |w_j|^3``
(Weyl's inequality, ``|a''|, |a'''| <= 1``). So ``lambda_max(S) <= -margin`` on the whole ball
of radius ``certified_radii(p)`` around ``p``: a proof, not a sample.

Everything here is in the estimator's normalised coordinates (``field.py``): lengths in units
of ``length_scale_``, rates in units of ``1 / time_scale_``.
"""

from dataclasses import dataclass, field as dataclass_field
import itertools

from cvf_ros.learning.fast_eval import sin_and_cos
from cvf_ros.learning.features import RandomFeatureMap
import numpy as np

DEFAULT_MARGIN = 0.01       # certify lambda_max(S) <= -margin, in 1 / time_scale_
_CHUNK = 4096               # points per vectorised block (bounds the temporary arrays)


class FieldDerivatives:
    """
    The normalised field's Jacobian terms and the global derivative bounds.

    Parameters
    ----------
    field
        a fitted ContractingVectorField.

    Attributes
    ----------
        omega: (D, n) frequencies, phase: (D,), weights: (D, n) output weights ``u_j``.
        lipschitz: ``L1``, a Lipschitz constant of the Jacobian (1 / (time_scale_ *
            length_scale_) in normalised units).
        curvature: ``M2``, a bound of the Jacobian's second derivative.

    """

    def __init__(self, field):
        fmap = RandomFeatureMap(field.kernel_, field.omega_, field.phase_)
        self.omega = fmap.omega
        self.phase = fmap.phase
        self.weights = fmap.output_weights(field.theta_)
        self.curl_free = field.kernel_ == 'curl_free'
        # The goal pull -k x shifts every eigenvalue of S by -k; its second derivative is 0.
        self.pull = float(getattr(field, 'goal_pull_', 0.0))
        # The pull away from the demonstrations is zero within ``near`` of them: the bounds
        # below are the field's there, and certified balls are kept inside (``room``).
        away = getattr(field, 'away_pull_', None)
        self.away = None if away is None or away.is_identity else away
        w_norm = np.linalg.norm(self.omega, axis=1)
        u_norm = np.linalg.norm(self.weights, axis=1)
        self.lipschitz = float(np.sum(u_norm * w_norm ** 2))
        self.curvature = float(np.sum(u_norm * w_norm ** 3))

    def _derivative_weights(self, z: np.ndarray) -> tuple:
        """(a'(z), a''(z)) for the activation of this kernel."""
        sine, cosine = sin_and_cos(z)
        if self.curl_free:                 # a = sin
            return cosine, -sine
        return -sine, -cosine              # a = cos

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """(N, n) normalised velocities at (N, n) normalised states."""
        sine, cosine = sin_and_cos(x @ self.omega.T + self.phase, sin=self.curl_free,
                                   cos=not self.curl_free)
        v = (sine if self.curl_free else cosine) @ self.weights
        if self.away is not None:
            v = self.away.modulate(x, v)
        return v - self.pull * x

    def _feature_symmetric(self, a1: np.ndarray, n: int) -> np.ndarray:
        """(N, n, n) Sym J of the features alone, from a'(z) (N, D)."""
        return (a1 @ self._symmetric_terms()[0]).reshape(-1, n, n)

    def field_max_eigenvalue(self, x: np.ndarray) -> np.ndarray:
        """(N,) lambda_max of the path field's own Sym J at (N, n) states, away pull included."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        a1, a2 = self._derivative_weights(x @ self.omega.T + self.phase)
        if self.away is None:
            S = self._feature_symmetric(a1, x.shape[1])
        else:       # the features faded and the pull's term added: the whole Jacobian
            J = self.away.modulated_jacobian(x, -a2 @ self.weights,       # act = -act''
                                             np.einsum('nd,da,db->nab', a1, self.weights,
                                                       self.omega))
            S = 0.5 * (J + J.transpose(0, 2, 1))
        return np.linalg.eigvalsh(S - self.pull * np.eye(x.shape[1]))[:, -1]

    def room(self, x: np.ndarray) -> np.ndarray:
        """(N,) how far a ball around each state may reach where the bounds hold (inf: all)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        return np.full(len(x), np.inf) if self.away is None else self.away.room(x)

    def _symmetric_terms(self) -> tuple:
        """
        ``(S (D, n^2), Q, stacked)``: Sym J(x) = a'(z) @ S, and G(x)^2 from a''(z) and Q.

        ``S_j = Sym(u_j w_j^T)``; d Sym J / dx_k = sum_j a''_j w_jk S_j, so ``G^2 = sum_k
        |d Sym J / dx_k|_F^2``. Where n^3 <= D (``stacked``), Q is the (D, n^3) stack of
        ``w_jk S_j`` over k and ``G^2 = |a'' @ Q|^2`` (n^3 per feature); otherwise Q is the
        (D, D) matrix ``(W W^T) o (S S^T)`` and ``G^2 = a''^T Q a''`` (D per feature). Built
        once per field; no (N, n, n, n) derivative exists.
        """
        if getattr(self, '_terms', None) is None:
            D, n = self.omega.shape
            uw = self.weights[:, :, None] * self.omega[:, None, :]              # (D, n, n)
            sym = (0.5 * (uw + uw.transpose(0, 2, 1))).reshape(-1, n * n)
            stacked = n ** 3 <= D
            if stacked:
                terms = (self.omega[:, :, None] * sym[:, None, :]).reshape(D, n ** 3)
            else:
                terms = (self.omega @ self.omega.T) * (sym @ sym.T)
            self._terms = (sym, terms, stacked)
        return self._terms

    def max_eigenvalue_and_slope(self, x: np.ndarray) -> tuple:
        """
        Return ``(lambda_max(S(x_i)) (N,), G(x_i) (N,))`` at (N, n) normalised states.

        Both are the features' and the goal pull's: the field's where ``room(x) > 0``.
        """
        x = np.atleast_2d(np.asarray(x, dtype=float))
        n = x.shape[1]
        _, terms, stacked = self._symmetric_terms()
        lam, slope = np.empty(len(x)), np.empty(len(x))
        for start in range(0, len(x), _CHUNK):
            block = x[start:start + _CHUNK]
            a1, a2 = self._derivative_weights(block @ self.omega.T + self.phase)
            lam[start:start + len(block)] = _largest_eigenvalues(
                self._feature_symmetric(a1, n)) - self.pull
            if stacked:
                derivatives = a2 @ terms                           # (N, n^3): d Sym J / dx_k
                squared = np.einsum('nj,nj->n', derivatives, derivatives)
            else:
                squared = np.maximum(np.einsum('nj,nj->n', a2 @ terms, a2), 0.0)
            slope[start:start + len(block)] = np.sqrt(squared)
        return lam, slope

    def certified_radii(self, x: np.ndarray, margin: float = DEFAULT_MARGIN) -> np.ndarray:
        """
        (N,) radii r_i such that ``lambda_max(S) <= -margin`` on the ball B(x_i, r_i).

        0 where ``x_i`` itself is not that contracting. Normalised units.
        """
        lam, slope = self.max_eigenvalue_and_slope(x)
        radii = radii_from_bounds(lam, slope, self.lipschitz, self.curvature, margin)
        return np.minimum(radii, np.maximum(self.room(x), 0.0))


def _largest_eigenvalues(symmetric: np.ndarray) -> np.ndarray:
    """(N,) largest eigenvalues of symmetric (N, n, n) matrices; closed form for n = 2."""
    if symmetric.shape[-1] == 2:
        a, b, c = symmetric[:, 0, 0], symmetric[:, 0, 1], symmetric[:, 1, 1]
        return 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)
    return np.linalg.eigvalsh(symmetric)[:, -1]


def radii_from_bounds(lam, slope, lipschitz: float, curvature: float, margin: float):
    """Largest r with ``lam + min(L1 r, G r + M2 r^2 / 2) <= -margin`` (0 if none)."""
    room = np.maximum(-float(margin) - np.asarray(lam, dtype=float), 0.0)
    first = room / lipschitz if lipschitz > 0 else np.full_like(room, np.inf)
    if curvature > 0:
        second = (np.sqrt(slope ** 2 + 2.0 * curvature * room) - slope) / curvature
    else:
        second = np.where(slope > 0, room / np.maximum(slope, 1e-300), np.inf)
    return np.maximum(first, second)


@dataclass
class Certificate:
    """
    The result of :func:`certify` on a box.

    Attributes
    ----------
        lower, upper: (n,) the box asked about, user units.
        certified: True when contraction (``lambda_max(S) <= -margin``) is proven on the
            whole box.
        refuted: True when a point of the box is shown not to contract by the margin
            (``lambda_max(S) > -margin`` there): no refinement can prove the box.
        counterexample: (n,) the worst such point (user units), or None.
        cells_lower, cells_upper: (K, n) the boxes proven to contract (user units): the
            certified region, the whole box when ``certified``.
        certified_fraction: volume of the certified cells over the box's volume.
        worst_bound: the largest proven upper bound of ``lambda_max(S)`` over the certified
            cells, 1/s (negative: the worst margin is ``-worst_bound``).
        max_eigenvalue: the largest ``lambda_max(S)`` seen at any cell centre, 1/s.
        n_evaluations: cell centres evaluated.
        margin: the margin asked for, 1/s.

    """

    lower: np.ndarray
    upper: np.ndarray
    certified: bool
    refuted: bool
    counterexample: object
    cells_lower: np.ndarray
    cells_upper: np.ndarray
    certified_fraction: float
    worst_bound: float
    max_eigenvalue: float
    n_evaluations: int
    margin: float
    notes: list = dataclass_field(default_factory=list)


def certify(field, lower, upper, margin: float = DEFAULT_MARGIN, max_evaluations: int = 400000,
            initial_cells: int = 16) -> Certificate:
    """
    Prove (or refute) ``lambda_max((J + J^T) / 2) <= -margin`` on the box [lower, upper].

    Cells are bisected where the bound at their centre does not yet cover them, until every
    cell is proven or refuted (its centre does not contract by the margin), or
    ``max_evaluations`` centres were evaluated. The proven cells are the certified region.

    Parameters
    ----------
    field
        a fitted ContractingVectorField.
    lower, upper
        (n,) corners of the box, the field's length unit.
    margin
        contraction margin to prove, 1/s.
    max_evaluations
        budget of cell centres.
    initial_cells
        cells per axis to start with (fewer in high dimension).

    Returns
    -------
        A :class:`Certificate`.

    """
    field._require_fitted()
    n = field.n_dims_
    lower = field._check_point(lower, n, 'lower')
    upper = field._check_point(upper, n, 'upper')
    if np.any(upper <= lower):
        raise ValueError(f'the box must have upper > lower on every axis, got {lower}, {upper}')
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f'margin must be >= 0, got {margin}')
    derivatives = FieldDerivatives(field)
    scale, rate = field.length_scale_, 1.0 / field.time_scale_
    lo = (lower - field.goal_) / scale
    hi = (upper - field.goal_) / scale
    margin_n = margin / rate
    per_axis = max(1, min(int(initial_cells), int(round(max(2.0, 2 ** (12 / n))))))
    size = (hi - lo) / per_axis
    grid = np.array(list(itertools.product(range(per_axis), repeat=n)), dtype=float)
    centres = lo + (grid + 0.5) * size
    sizes = np.tile(size, (len(centres), 1))
    proven_lo, proven_hi, bounds = [], [], []
    evaluations, max_eig, counterexample, refuted_cells = 0, -np.inf, None, 0
    outside_cells = 0
    while len(centres):
        if evaluations + len(centres) > max_evaluations:
            break
        lam, slope = derivatives.max_eigenvalue_and_slope(centres)
        evaluations += len(centres)
        # Where the away pull acts the bounds are not the field's: there a centre's own
        # eigenvalue can refute its cell, and a cell it does not refute is left unproven.
        room = derivatives.room(centres)
        beyond = room <= 0.0
        if np.any(beyond):
            lam[beyond] = derivatives.field_max_eigenvalue(centres[beyond])
        worst = int(np.argmax(lam))
        if lam[worst] > max_eig:
            max_eig = float(lam[worst])
            if max_eig > -margin_n:
                counterexample = centres[worst] * scale + field.goal_
        # A centre that does not contract by the margin refutes its cell: drop it, go on
        # with the others so that the certified region is as large as the budget allows.
        keep = lam <= -margin_n
        refuted_cells += int(np.sum(~keep))
        outside_cells += int(np.sum(keep & beyond))
        keep &= ~beyond
        centres, sizes, lam, slope, room = (centres[keep], sizes[keep], lam[keep], slope[keep],
                                            room[keep])
        half = 0.5 * np.linalg.norm(sizes, axis=1)
        bound = lam + np.minimum(derivatives.lipschitz * half,
                                 slope * half + 0.5 * derivatives.curvature * half ** 2)
        done = (bound <= -margin_n) & (half <= room)
        proven_lo.append(centres[done] - 0.5 * sizes[done])
        proven_hi.append(centres[done] + 0.5 * sizes[done])
        bounds.append(bound[done])
        # Bisect the rest along every axis.
        todo_c, todo_s = centres[~done], sizes[~done] * 0.5
        offsets = np.array(list(itertools.product((-0.5, 0.5), repeat=n)))
        centres = (todo_c[:, None, :] + offsets[None] * todo_s[:, None, :]).reshape(-1, n)
        sizes = np.repeat(todo_s, len(offsets), axis=0)
    cells_lo = np.vstack(proven_lo) if proven_lo else np.zeros((0, n))
    cells_hi = np.vstack(proven_hi) if proven_hi else np.zeros((0, n))
    all_bounds = np.concatenate(bounds) if bounds else np.zeros(0)
    volume = float(np.prod(hi - lo))
    fraction = float(np.sum(np.prod(cells_hi - cells_lo, axis=1)) / volume) if len(cells_lo) \
        else 0.0
    certified = counterexample is None and len(centres) == 0 and outside_cells == 0
    notes = []
    if counterexample is None and len(centres):
        notes.append(f'budget of {max_evaluations} cell evaluations reached')
    if outside_cells:
        notes.append(f"{outside_cells} cells lie beyond the away pull's near distance of the "
                     'demonstrations, where these bounds do not hold: not certified')
    return Certificate(
        lower=lower, upper=upper, certified=certified, refuted=counterexample is not None,
        counterexample=counterexample, cells_lower=cells_lo * scale + field.goal_,
        cells_upper=cells_hi * scale + field.goal_, certified_fraction=min(fraction, 1.0),
        worst_bound=float(all_bounds.max() * rate) if all_bounds.size else float('nan'),
        max_eigenvalue=float(max_eig * rate), n_evaluations=evaluations, margin=float(margin),
        notes=notes)
