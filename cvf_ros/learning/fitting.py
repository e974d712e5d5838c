"""
One constrained fit in normalised coordinates: the data, the contraction points, the cone program.

``ContractingVectorField`` (``field.py``) normalises the demonstrations into ``NormalisedData``
and calls ``fit_normalised`` once per setting tried (``selection.py``) and for the final fit.
"""

from cvf_ros.learning.averaging import average_demonstration
from cvf_ros.learning.cone_program import ContractionProblem, LowRankJacobians, solve
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
import numpy as np
from scipy.spatial import cKDTree

GOAL_BALL_POINTS = 25       # contraction points near the goal (see contraction_points)
GOAL_BALL_RADIUS = 0.2      # in units of the RMS distance to the goal, at most
RETURN_MARGIN = 0.05        # a sample still leaves the goal if the path later gets this further


def scalar_features(kernel: str, n_features: int, n_dims: int) -> int:
    """Return the number of frequencies: D (curl-free) or D / n (separable): D parameters."""
    return int(n_features) if kernel == 'curl_free' else max(1, int(n_features) // n_dims)


class NormalisedData:
    """
    Demonstration samples in normalised, goal-relative coordinates.

    Attributes
    ----------
        positions: (N, n) all samples, ``(x - goal) / length_scale``.
        velocities: (N, n) in normalised units per normalised time.
        demo_slices: list of slices of each demonstration in the arrays above.
        times: list of (T_i,) normalised times, starting at 0.
        validation: optional NormalisedData (same scales) of the demonstrations that selection
            scores rollouts against, when these arrays hold their average instead.
        scored: optional NormalisedData of the demonstrations in their own timing, when these
            arrays are retimed (``speed_profile.py``): selection scores rollouts against it.
        speed: optional SpeedProfile the fitted field is served with (f = s g).
        copies: optional ``(positions (K, n), velocities (K, n), weights (K,))`` that join
            the least squares beside the samples (``displaced_copies.py``), or None.

    """

    validation = None
    scored = None
    speed = None
    copies = None
    ball_radius = GOAL_BALL_RADIUS

    def __init__(self, positions, velocities, demo_slices, times, goal, length_scale,
                 time_scale):
        self.positions = positions
        self.velocities = velocities
        self.demo_slices = demo_slices
        self.times = times
        self.goal = goal
        self.length_scale = length_scale
        self.time_scale = time_scale

    @property
    def n_samples(self) -> int:
        return int(self.positions.shape[0])

    def paths(self) -> list:
        """Return each demonstration's (T_i, n) normalised positions, in order."""
        return [self.positions[piece] for piece in self.demo_slices]

    @property
    def n_demos(self) -> int:
        return len(self.demo_slices)

    @classmethod
    def from_demonstrations(cls, demos, goal, scales=None) -> 'NormalisedData':
        """Normalise ``demos``; ``scales`` = (length_scale, time_scale) to reuse, else own."""
        positions = np.vstack([d.positions for d in demos])
        if scales is None:
            length_scale = float(np.sqrt(np.mean(np.sum((positions - goal) ** 2, axis=1))))
            time_scale = float(np.mean([d.duration for d in demos]))
        else:
            length_scale, time_scale = (float(s) for s in scales)
        # Relative tests only, so that any unit works (1e-20 m as well as 1e20 mm).
        magnitude = max(float(np.max(np.abs(goal))), float(np.max(np.abs(positions))))
        if not length_scale > 1e-12 * magnitude:
            raise ValueError('the demonstrations do not move away from the goal: '
                             'nothing to learn')
        extent = float(np.max(positions.max(axis=0) - positions.min(axis=0)))
        motion = max(float(np.max(d.positions.max(axis=0) - d.positions.min(axis=0)))
                     for d in demos)
        if motion < 1e-9 * length_scale and extent >= 1e-9 * length_scale:
            raise ValueError('no demonstration moves (each stays at one point): nothing to '
                             'learn')
        if extent < 1e-9 * length_scale:
            raise ValueError(f'the goal is {length_scale / max(extent, 1e-300):.3g} times '
                             'farther from the demonstrations than they move: nothing to learn '
                             '(is the goal in the same unit and frame?)')
        velocities = np.vstack([d.velocity_estimate() for d in demos])
        slices, start = [], 0
        for d in demos:
            slices.append(slice(start, start + d.n_samples))
            start += d.n_samples
        times = [(d.times - d.times[0]) / time_scale for d in demos]
        return cls((positions - goal) / length_scale,
                   velocities * (time_scale / length_scale), slices, times, goal,
                   length_scale, time_scale)

    def averaged(self, demos) -> 'NormalisedData':
        """
        Return the phase-aligned average of ``demos`` (those these data hold), same scales.

        Its ``validation`` is these data: the demonstrations selection scores against.
        """
        times, positions = average_demonstration(demos)
        average = NormalisedData.from_demonstrations(
            [Demonstration(positions, times, name='average')], self.goal,
            (self.length_scale, self.time_scale))
        average.validation = self
        average.scored, average.speed = self.scored, self.speed
        return average

    def contraction_points(self, count: int, rng, tube_radius: float = 0.0) -> np.ndarray:
        """
        (m, n) points where the LMIs are imposed.

        A uniform sample of the demonstration samples, plus the goal and ``GOAL_BALL_POINTS``
        - 1 drawn uniformly in a ball of radius ``ball_radius`` around it: contraction on a
        convex set around the equilibrium makes |x - goal| decrease there, so rollouts that
        come near the goal cannot stall short of it. With ``tube_radius`` > 0 every second
        sample is moved uniformly within that distance, so the LMIs cover a tube around the
        fitted samples (the demonstrations' average by default; same count, so the solve costs
        the same).
        """
        if count <= 0:
            return np.zeros((0, self.positions.shape[1]))
        n = self.positions.shape[1]
        n_ball = min(GOAL_BALL_POINTS, max(count // 5, 1))
        idx = rng.choice(self.n_samples, size=min(count - n_ball, self.n_samples),
                         replace=False)
        direction = rng.standard_normal((n_ball, n))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = self.ball_radius * rng.uniform(0.0, 1.0, (n_ball, 1)) ** (1.0 / n)
        # The first is the goal itself: a ball sample can miss the equilibrium by enough for a
        # bandwidth-0.1 field to expand there (BendedLine: Sym J eigenvalue +0.02 at the goal).
        radius[0] = 0.0
        samples = self.positions[np.sort(idx)]
        if tube_radius > 0:
            moved = samples[1::2]
            offset = rng.standard_normal(moved.shape)
            offset /= np.linalg.norm(offset, axis=1, keepdims=True)
            moved += offset * tube_radius * rng.uniform(0.0, 1.0, (len(moved), 1)) ** (1.0 / n)
        return np.vstack([samples, radius * direction])


def goal_ball_radius(paths) -> float:
    """
    Radius (normalised) of the goal's ball of contraction points: ``GOAL_BALL_RADIUS`` or less.

    Contraction on a ball around the equilibrium makes ``|x - goal|`` decrease in it, so no
    part of a demonstrated path that still leaves the goal (moves more than ``RETURN_MARGIN``
    further from it later) may lie in the ball, nor near its edge, where the field could not
    turn from heading home to the demonstrated direction: the radius is at most half the
    distance to the goal of the nearest such sample. ``paths``: (T_i, n) goal-relative arrays.
    """
    radius = GOAL_BALL_RADIUS
    for path in paths:
        distance = np.linalg.norm(path, axis=1)
        if len(distance) < 2:
            continue
        later = np.maximum.accumulate(distance[::-1])[::-1]             # max over j >= i
        leaves = np.append(later[1:], 0.0) - distance > RETURN_MARGIN
        if leaves.any():
            radius = min(radius, 0.5 * float(distance[leaves].min()))
    return radius


def transverse_projectors(data: NormalisedData, points: np.ndarray) -> np.ndarray:
    """
    (m, n, n) projectors ``I - t t^T`` off the demonstrated direction at each contraction point.

    ``t`` is the unit velocity of the nearest fitted sample. Inside the goal's ball (radius
    ``data.ball_radius``), and where that sample hardly moves, the projector is the identity:
    there the full LMI keeps ``|x - goal|`` decreasing and the direction is noise.
    """
    m, n = points.shape
    projectors = np.broadcast_to(np.eye(n), (m, n, n)).copy()
    if m == 0 or data.n_samples == 0:
        return projectors
    _, nearest = cKDTree(data.positions).query(points)
    velocity = data.velocities[nearest]
    speed = np.linalg.norm(velocity, axis=1)
    typical = float(np.median(np.linalg.norm(data.velocities, axis=1)))
    along = (np.linalg.norm(points, axis=1) > data.ball_radius) & (speed > 1e-3 * typical)
    t = velocity[along] / speed[along, None]
    projectors[along] -= t[:, :, None] * t[:, None, :]
    return projectors


def fit_normalised(data: NormalisedData, equilibria, points, kernel, n_features, bandwidth,
                   regularization, tau, seed, slack_penalty=10.0, solver='auto', eps=1e-4,
                   max_iters=20000, pull=0.0, transverse=False) -> dict:
    """
    One fit with fixed settings in normalised coordinates.

    The field is ``g(x) = Phi(x)^T theta - pull x``: the random features fit the residual of
    a fixed pull towards the goal (rate ``pull``), so where the data say nothing g still
    heads home, and the LMIs on the features' part are ``Sym J <= (pull - tau) I``.

    ``transverse``: outside the goal's ball the LMIs bound ``P Sym J P`` instead, ``P`` the
    projector off the demonstrated direction (``transverse_projectors``): neighbouring paths
    still converge onto each other, but the flow may speed up, slow down or turn back along
    the path, which a path that leaves the goal before it returns needs.

    Returns a dict with ``omega``, ``phase``, ``theta`` (full parameters), ``result``
    (SolveResult) and ``report`` (JSON-able numbers for the fit report).
    """
    n = data.positions.shape[1]
    omega, phase = sample_frequencies(n, scalar_features(kernel, n_features, n), bandwidth, seed)
    fmap = RandomFeatureMap(kernel, omega, phase)
    basis = fmap.equilibrium_basis(equilibria)                          # (p, r)
    if basis.shape[1] == 0:
        raise ValueError(f'n_features={n_features} leaves no free parameters once the field '
                         f'must vanish at the {len(equilibria)} equilibria (goal included): '
                         f'use more features')
    G, h, yy = fmap.normal_equations(data.positions, data.velocities + pull * data.positions)
    speed2 = max(float(np.sum(data.velocities ** 2)), 1e-300)
    # The program's least squares: the samples and, at their weights, the displaced copies
    # (lambda relative to both); the fit error reported below is the samples' alone.
    G_all, h_all, yy_all = G, h, yy
    if data.copies is not None and len(data.copies[0]):
        x_c, v_c, w_c = data.copies
        G_c, h_c, yy_c = fmap.normal_equations(x_c, v_c + pull * x_c, w_c)
        G_all, h_all, yy_all = G + G_c, h + h_c, yy + yy_c
    yy_all = max(yy_all, 1e-300)
    quadratic = basis.T @ G_all @ basis / yy_all + regularization * np.eye(basis.shape[1])
    linear = -2.0 * (basis.T @ h_all) / yy_all
    factors = None
    if len(points) and kernel == 'curl_free' and n > 2 and not transverse:
        # J(x_i) = sum_j c cos(w_j . x_i + b_j) theta_j w_j w_j^T (features.jacobian_design):
        # (m, D) weights instead of an (m, n, n, D) tensor; solvers build only what they need.
        factors = LowRankJacobians(fmap.scale * np.cos(points @ omega.T + phase), omega, basis)
        sym_q = None
    elif len(points):
        jac = fmap.jacobian_design(points)                               # (m, n, n, p)
        sym_q = 0.5 * (jac + jac.transpose(0, 2, 1, 3)) @ basis          # (m, n, n, r)
        if transverse:      # dense: the projection mixes the factored form's rank-one terms
            P = transverse_projectors(data, points)
            sym_q = np.einsum('mab,mbcr,mcd->madr', P, sym_q, P, optimize=True)
    else:
        sym_q = np.zeros((0, n, n, basis.shape[1]))
    problem = ContractionProblem(quadratic, linear, sym_q, float(tau) - float(pull),
                                 float(slack_penalty),
                                 factors)
    result = solve(problem, solver, eps=eps, max_iters=max_iters)
    theta = basis @ result.q
    # Relative RMS velocity error from the normal equations: no (N, n, p) design tensor.
    fit_error = float(np.sqrt(max(theta @ G @ theta - 2 * h @ theta + yy, 0.0) / speed2))
    max_eig = float('nan')
    if len(points):
        eig = np.linalg.eigvalsh(problem.jacobians_at(result.q))
        max_eig = float(eig.max()) - float(pull)
    report = {
        'kernel': kernel, 'bandwidth': float(bandwidth), 'regularization': float(regularization),
        'tau': float(tau), 'pull': float(pull), 'n_features': int(n_features),
        'n_contraction_points': len(points), 'transverse': bool(transverse),
        'solver': result.solver, 'solver_status': result.status,
        'solver_iterations': result.iterations, 'solve_time': result.solve_time,
        'solver_rounds': result.rounds, 'cone_rows': result.cone_rows,
        'primal_residual': result.primal_residual, 'dual_residual': result.dual_residual,
        'fit_error': fit_error, 'max_slack': float(result.slack.max()) if result.slack.size
        else 0.0, 'max_constraint_eigenvalue': max_eig,
    }
    return {'omega': omega, 'phase': phase, 'theta': theta, 'pull': float(pull),
            'result': result, 'report': report}
