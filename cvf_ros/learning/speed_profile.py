"""
The speed along the path, learned apart from the path: ``f(x) = s(x) g(x)``.

Where ``Sym J_g <= -tau I`` holds, ``d/dt |g|^2 = 2 g^T J_g g <= -2 tau |g|^2``: the speed of a
contracting field (identity metric) can only decay along its flow. Every real demonstration
starts at rest and accelerates, so a field fitted to it directly must trade shape for that
constraint. Instead:

1. ``retime`` gives each demonstration a new timing along the same path in which the speed
   never increases (the speed from the end backwards, raised to the running maximum, so that
   it decays at least at the rate ``tau``): the path field ``g`` is fitted to these timings and
   can follow them without violating its contraction constraints.
2. ``SpeedProfile`` is the ratio of demonstrated to retimed speed, ``s(x)`` in
   ``[MIN_RATIO, 1]``, a kernel-weighted average of the ratios at the demonstration samples
   that falls back to 1 (the path field's own speed) away from them. It averages slowness
   (``1 / s``, time per length), not speed: the time to cross a stretch of path is the integral
   of the slowness along it, so smoothing slowness keeps the demonstrated duration, where
   smoothing speed lets the slow start and the slow corners of a motion be crossed too fast
   (a field that leaves its start early is ahead of the demonstration for the whole motion).

Multiplying a field by a positive scalar function keeps its orbits: ``f`` and ``g`` have the same
paths, equilibria, basins and certified region (a state moves along the same curve, at another
speed); since ``s >= MIN_RATIO > 0`` every trajectory of ``g`` that reaches the goal is also one
of ``f``, reached in at most ``1 / MIN_RATIO`` times the time. What ``f`` gives up is the
contraction of neighbouring trajectories in time (two states on one path keep their distance
where the speed rises); transverse to the flow they still converge onto the path.

Lengths here are normalised (``field.py``): ``(x - goal) / length_scale``.
"""

from dataclasses import dataclass
from functools import cached_property
import math
from typing import Optional

from cvf_ros.learning.demonstrations import Demonstration
import numpy as np
from scipy.interpolate import PchipInterpolator

MIN_RATIO = 0.1        # s(x) >= this: the robot leaves its start at a tenth of the path speed
THINNING = 0.005       # kept samples are this fraction of the path length apart (noise, pauses)
BANDWIDTH = 0.12       # s(x)'s kernel width along the path, normalised length
ACROSS = 0.2           # and across it: the speed varies with progress, hardly across the path
PRIOR_DISTANCE = 3.0   # kernel widths from every sample beyond which s falls back to 1
MAX_CENTRES = 600      # samples s(x) keeps (a stride over all of them)


def thin(positions: np.ndarray, times: np.ndarray, spacing: float) -> tuple:
    """
    Keep samples at least ``spacing`` apart along the path, always the first and the last.

    Rests (a pause before the motion) collapse into one sample and the noise of a slow start no
    longer sets the direction. Returns ``(positions (K, n), times (K,))``, K >= 2.
    """
    # Plain floats, not a np.linalg.norm call per sample: this runs on every demonstration
    # before a fit. The square root of the sum of squares, as numpy's norms that set
    # ``spacing``, so both underflow alike at tiny scales (math.dist guards against it).
    rows = np.asarray(positions, dtype=float).tolist()

    def distance(a: list, b: list) -> float:
        return math.sqrt(sum((p - q) * (p - q) for p, q in zip(a, b)))

    last = len(rows) - 1
    keep = [0]
    for i in range(1, last):
        if distance(rows[i], rows[keep[-1]]) >= spacing:
            keep.append(i)
    if distance(rows[last], rows[keep[-1]]) < 0.5 * spacing and len(keep) > 1:
        keep[-1] = last        # the end is the goal's neighbourhood: keep it, not a neighbour
    else:
        keep.append(last)
    return positions[keep], times[keep]


def without_rest(demo: Demonstration) -> Demonstration:
    """
    Return the demonstration from the last sample of its initial rest on.

    A rest is a run of samples within the thinning spacing of the first. No field can rest
    at its start and then leave it, so rollouts are scored against the motion after it.
    """
    steps = np.linalg.norm(np.diff(demo.positions, axis=0), axis=1)
    spacing = THINNING * max(float(steps.sum()), 1e-300)
    moved = np.linalg.norm(demo.positions - demo.positions[0], axis=1) >= spacing
    first = int(np.argmax(moved)) if np.any(moved) else 0
    start = max(first - 1, 0)
    if start == 0 or demo.n_samples - start < 3:
        return demo
    velocities = None if demo.velocities is None else demo.velocities[start:]
    return Demonstration(demo.positions[start:], demo.times[start:], velocities, demo.name)


def _segment_speeds(demo: Demonstration, decay_rate: float) -> tuple:
    """
    Return the thinned path's segments, their demonstrated speeds and the envelope.

    The envelope is the speed never increasing along the path that ``retime`` gives.

    Returns ``(points (K, n), indices (K,) of the kept samples, arcs (K-1,), speed (K-1,),
    envelope (K-1,))``, K >= 2, speeds in length units per second.
    """
    positions = demo.positions
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    index = thin(positions, np.arange(len(positions), dtype=float),
                 THINNING * max(float(steps.sum()), 1e-300))[1].astype(int)
    points, stamps = positions[index], demo.times[index]
    arcs = np.linalg.norm(np.diff(points, axis=0), axis=1)               # (K-1,)
    speed = arcs / np.maximum(np.diff(stamps), 1e-9)                     # per segment
    envelope = speed.copy()
    for k in range(len(speed) - 2, -1, -1):
        # Backwards: at least the next segment's speed grown by exp(rate * its duration).
        growth = np.exp(decay_rate * arcs[k + 1] / envelope[k + 1])
        envelope[k] = max(speed[k], envelope[k + 1] * growth)
    return points, index, arcs, speed, envelope


def servable_timing(demo: Demonstration, decay_rate: float) -> Demonstration:
    """
    Return the demonstration with every stretch slower than the served field can go sped up.

    The served speed is at least ``MIN_RATIO`` of the retimed one (``retime``'s envelope at
    ``decay_rate``). Where the demonstration is slower (a pause or a hesitation on the way) no
    field follows its timing: that segment of the thinned path takes the time it takes at
    ``MIN_RATIO`` of the retimed speed, the samples after it come that much earlier, and its
    own samples are replaced by samples along its chord at the demonstration's mean sample
    period, no more than it had (the raw samples of a pause sit at one point, with no
    velocity; orientations are held at the segment's first). Elsewhere the samples and their
    timing are the demonstrated ones, and so are the slow segments before the first at the
    served speed (an initial rest and the start out of it, which the scores trim with
    ``without_rest``); a demonstration with no other slow segment is returned as it is.
    """
    points, index, arcs, speed, envelope = _segment_speeds(demo, decay_rate)
    if len(points) < 3:        # hardly moves
        return demo
    slow = speed < MIN_RATIO * envelope
    slow[:int(np.argmax(~slow))] = False       # the start: ``without_rest``'s
    if not slow.any():
        return demo
    stamps = demo.times[index]
    durations = np.diff(stamps)
    durations[slow] = arcs[slow] / (MIN_RATIO * envelope[slow])
    new_stamps = np.concatenate([[stamps[0]], stamps[0] + np.cumsum(durations)])
    # The mean period: stamps that come in bursts have a median period near zero.
    period = demo.duration / (demo.n_samples - 1)
    pieces = []                # (times, the raw sample each row stands for, positions, velocity)
    for k in range(len(arcs)):
        if slow[k]:            # straight across the segment (a chord of THINNING's length)
            t = np.arange(new_stamps[k], new_stamps[k + 1] - 0.5 * period, period)
            count = index[k + 1] - index[k]
            if len(t) > count or len(t) == 0:
                t = new_stamps[k] + durations[k] * np.arange(count) / count
            velocity = (points[k + 1] - points[k]) / durations[k]
            pieces.append((t, np.full(len(t), index[k]),
                           points[k] + (t - new_stamps[k])[:, None] * velocity, velocity))
        else:
            raw = np.arange(index[k], index[k + 1])
            pieces.append((demo.times[raw] - stamps[k] + new_stamps[k], raw,
                           demo.positions[raw], None))           # None: the raw velocities
    last = np.array([demo.n_samples - 1])
    pieces.append((new_stamps[-1:], last, demo.positions[last], None))
    source = np.concatenate([p[1] for p in pieces])
    velocities = None
    if demo.velocities is not None:
        velocities = np.vstack([demo.velocities[rows] if velocity is None
                                else np.broadcast_to(velocity, (len(rows), len(velocity)))
                                for _, rows, _, velocity in pieces])
    return Demonstration(np.vstack([p[2] for p in pieces]),
                         np.concatenate([p[0] for p in pieces]), velocities, demo.name,
                         None if demo.orientations is None else demo.orientations[source])


def retime(demo: Demonstration, decay_rate: float) -> tuple:
    """
    Retime one demonstration so that its speed never increases along the path.

    Parameters
    ----------
    demo
        a validated Demonstration (positions (T, n), times (T,) s).
    decay_rate
        the speed decays at least at this rate, 1/s (the fit's tau in seconds).

    Returns
    -------
        ``(retimed Demonstration (same path, T samples evenly spaced in its new time),
        centres (K, n) the thinned samples, ratios (K,) demonstrated / retimed speed there)``.

    """
    points, _, arcs, speed, envelope = _segment_speeds(demo, decay_rate)
    if len(points) < 3:        # hardly moves: keep it as it is
        return demo, points, np.ones(len(points))
    ratio_segment = np.clip(speed / envelope, MIN_RATIO, 1.0)
    new_stamps = np.concatenate([[0.0], np.cumsum(arcs / envelope)])
    # Samples evenly spaced in the new time, as many as the demonstration had.
    count = max(demo.n_samples, 3)
    even = np.linspace(0.0, new_stamps[-1], count)
    retimed = PchipInterpolator(new_stamps, points, axis=0)(even)
    ratios = np.concatenate([[ratio_segment[0]],
                             0.5 * (ratio_segment[1:] + ratio_segment[:-1]),
                             [ratio_segment[-1]]])
    return Demonstration(retimed, even + demo.times[0], name=demo.name), points, ratios


def path_tangents(points: np.ndarray) -> np.ndarray:
    """Return unit tangents (K, n) of a sampled path (K, n), K >= 2 (central differences)."""
    tangent = np.gradient(points, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    # Where the path does not move (a zero difference) any unit vector keeps the kernel defined.
    fallback = np.zeros_like(tangent)
    fallback[:, 0] = 1.0
    return np.where(norm > 1e-12, tangent / np.maximum(norm, 1e-300), fallback)


@dataclass(frozen=True)
class SpeedProfile:
    """
    ``s(x)``: a kernel-weighted average of speed ratios, 1 far from every sample.

    With ``w_i = exp(-a_i^2 / 2h^2 - (|d_i|^2 - a_i^2) / 2H^2)``, ``d_i = x - c_i``,
    ``a_i = t_i . d_i`` its part along the path's unit tangent ``t_i`` at ``c_i`` (``H = h``:
    ``w_i = exp(-|d_i|^2 / 2h^2)`` when there are no tangents, in older model files), and
    ``w_0 = exp(-PRIOR_DISTANCE^2 / 2)``, the weighted mean of the values ``u_i`` is
    ``a(x) = (sum_i w_i(x) u_i + w_0) / (sum_i w_i(x) + w_0)``; ``s = 1 / a`` with
    ``u_i = 1 / r_i`` (``slowness``, the default: the harmonic mean of the ratios) or
    ``s = a`` with ``u_i = r_i`` (the arithmetic mean, of model files written before the
    slowness was averaged). Either is smooth and within ``[min r_i, 1]`` everywhere.
    The kernel is wider across the path than along it, so a start beside the demonstrated ones
    also leaves slowly, while the speed still changes with progress along the path.

    Attributes
    ----------
        centres: (M, n) sample positions, normalised.
        ratios: (M,) demonstrated / path-field speed there, in [MIN_RATIO, 1].
        bandwidth: h, along the path, normalised length.
        slowness: True to average ``1 / r_i`` (see above).
        tangents: (M, n) unit tangents of the path at the centres, or None (isotropic).
        across: H, across the path, normalised length (used with ``tangents``).

    """

    centres: np.ndarray
    ratios: np.ndarray
    bandwidth: float
    slowness: bool = True
    tangents: Optional[np.ndarray] = None
    across: float = ACROSS

    @classmethod
    def identity(cls, n: int) -> 'SpeedProfile':
        """Return the profile of a field with no speed modulation: s = 1."""
        return cls(np.zeros((0, n)), np.zeros(0), BANDWIDTH)

    @classmethod
    def from_samples(cls, centres: np.ndarray, ratios: np.ndarray,
                     tangents: Optional[np.ndarray] = None, bandwidth: float = BANDWIDTH,
                     across: float = ACROSS) -> 'SpeedProfile':
        """Keep at most MAX_CENTRES samples (an even stride), dropping those at ratio 1."""
        slow = ratios < 1.0 - 1e-9
        # A ratio-1 sample and the prior agree; keeping a ring of them around the slow ones
        # stops the prior from pulling s towards 1 on the path just after the acceleration.
        near = np.zeros(len(ratios), dtype=bool)
        if np.any(slow):
            distance = np.min(np.linalg.norm(centres[:, None] - centres[None, slow], axis=2),
                              axis=1) if slow.sum() * len(ratios) < 4e6 else np.zeros(len(ratios))
            near = distance < PRIOR_DISTANCE * (bandwidth if tangents is None
                                                else max(bandwidth, across))
        keep = np.flatnonzero(slow | near)
        stride = max(1, int(np.ceil(len(keep) / MAX_CENTRES)))
        keep = keep[::stride]
        return cls(np.asarray(centres[keep], dtype=float), np.asarray(ratios[keep], dtype=float),
                   float(bandwidth), True,
                   None if tangents is None else np.asarray(tangents[keep], dtype=float),
                   float(across))

    @cached_property
    def values(self) -> np.ndarray:
        """Return the averaged values u_i: (M,), 1 / ratios (slowness) or the ratios."""
        return 1.0 / self.ratios if self.slowness else self.ratios

    @property
    def is_identity(self) -> bool:
        return len(self.ratios) == 0

    @property
    def prior_weight(self) -> float:
        """Return w_0, the weight of s = 1 in the average."""
        return float(np.exp(-0.5 * PRIOR_DISTANCE ** 2))

    def _weights(self, x: np.ndarray, gradient: bool = False) -> tuple:
        """Return ``(w, dw/dx or None)`` at x: (N, n) -> (N, M), (N, M, n); (n,) -> (M,)."""
        diff = x[..., None, :] - self.centres                           # (..., M, n)
        if self.tangents is None:
            w = np.exp((-0.5 / self.bandwidth ** 2) * np.einsum('...k,...k->...', diff, diff))
            return w, (-w[..., None] * diff / self.bandwidth ** 2) if gradient else None
        along = np.einsum('...mk,mk->...m', diff, self.tangents)         # (..., M)
        excess = 1.0 / self.bandwidth ** 2 - 1.0 / self.across ** 2
        w = np.exp((-0.5 / self.across ** 2) * np.einsum('...k,...k->...', diff, diff)
                   - (0.5 * excess) * along * along)
        if not gradient:
            return w, None
        return w, -w[..., None] * (diff / self.across ** 2 + excess * along[..., None]
                                   * self.tangents)

    def from_weights(self, w: np.ndarray):
        """Return s from kernel weights w: (..., M) -> (...); the prior and the mean applied."""
        prior = self.prior_weight
        mean = (w @ self.values + prior) / (w.sum(axis=-1) + prior)
        return 1.0 / mean if self.slowness else mean

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Return s at normalised states (N, n): (N,)."""
        x = np.atleast_2d(x)
        if self.is_identity:
            return np.ones(len(x))
        return self.from_weights(self._weights(x)[0])

    def one(self, x: np.ndarray) -> float:
        """Return s at one normalised state (n,), as ``__call__`` (a rollout's hot path)."""
        if self.is_identity:
            return 1.0
        return float(self.from_weights(self._weights(x)[0]))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """Return ds/dx at normalised states (N, n): (N, n), per normalised length."""
        x = np.atleast_2d(x)
        if self.is_identity:
            return np.zeros_like(x)
        w, dw = self._weights(x, gradient=True)
        prior = self.prior_weight
        values = self.values
        num = w @ values + prior
        den = w.sum(axis=1) + prior
        dnum = np.einsum('nmk,m->nk', dw, values)
        dden = dw.sum(axis=1)
        dmean = (dnum * den[:, None] - num[:, None] * dden) / den[:, None] ** 2
        # d(1/a) = -da / a^2, and 1 / a^2 = (den / num)^2.
        return -dmean * (den / num)[:, None] ** 2 if self.slowness else dmean

    def to_arrays(self) -> dict:
        """Return the arrays for the model file."""
        return {'speed_centres': self.centres, 'speed_ratios': self.ratios,
                'speed_bandwidth': np.array([self.bandwidth]),
                'speed_slowness': np.array([1 if self.slowness else 0], dtype=np.int64),
                **({} if self.tangents is None else {
                    'speed_tangents': self.tangents, 'speed_across': np.array([self.across])})}

    @classmethod
    def from_arrays(cls, arrays: dict, n: int) -> 'SpeedProfile':
        """
        Rebuild from ``to_arrays``. ValueError if inconsistent.

        A model file without the arrays has s = 1; one without ``speed_slowness`` (written
        before the slowness was averaged) keeps the arithmetic mean it was fitted with, one
        without ``speed_tangents`` the isotropic kernel.
        """
        if 'speed_ratios' not in arrays:
            return cls.identity(n)
        centres = np.asarray(arrays['speed_centres'], dtype=float)
        ratios = np.asarray(arrays['speed_ratios'], dtype=float)
        bandwidth = np.asarray(arrays['speed_bandwidth'], dtype=float).reshape(-1)
        slowness = np.asarray(arrays.get('speed_slowness', [0])).reshape(-1)
        if (centres.ndim != 2 or centres.shape[1] != n or ratios.shape != (len(centres),)
                or bandwidth.shape != (1,) or not np.all(np.isfinite(centres))
                or not np.all((ratios > 0) & (ratios <= 1.0))
                or not (np.isfinite(bandwidth[0]) and bandwidth[0] > 0)
                or slowness.shape != (1,) or slowness[0] not in (0, 1)):
            raise ValueError('speed profile arrays are inconsistent')
        if 'speed_tangents' not in arrays:
            return cls(centres, ratios, float(bandwidth[0]), bool(slowness[0]))
        tangents = np.asarray(arrays['speed_tangents'], dtype=float)
        across = np.asarray(arrays.get('speed_across', [np.nan]), dtype=float).reshape(-1)
        if (tangents.shape != centres.shape or not np.all(np.isfinite(tangents))
                or not np.allclose(np.linalg.norm(tangents, axis=1), 1.0, atol=1e-6)
                or across.shape != (1,) or not (np.isfinite(across[0]) and across[0] > 0)):
            raise ValueError('speed profile tangent arrays are inconsistent')
        return cls(centres, ratios, float(bandwidth[0]), bool(slowness[0]), tangents,
                   float(across[0]))
