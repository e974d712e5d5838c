"""
A precompiled evaluator of a fitted field for hot paths: one state and large batches.

``ContractingVectorField.__call__`` validates its input and allocates every intermediate; a
control loop calling it at 1 kHz, or a rollout calling it thousands of times, pays for that
more than for the arithmetic. ``FieldEvaluator`` takes the fitted arrays once (the same fold of
normalisation, goal and parameters as ``field.py``) and then evaluates

    f(x) = act(x W + b) U        act = sin (curl-free) or cos (Gaussian separable)

into preallocated buffers with no checks: the caller passes float64 states of the right shape.
Batches are cut into chunks small enough that the (chunk, D) angles stay in the L2 cache, and
with ``threads > 1`` the chunks are shared by a thread pool (numpy releases the GIL in the
ufuncs and BLAS calls). Results equal ``field(x)`` to rounding (float64, same formula).

numpy's float64 ``sin`` and ``cos`` call the scalar libm (numpy 1.25 took their SIMD versions
out for accuracy), but its float64 ``tan`` is vectorised where numpy dispatches AVX-512
(SVML). Where it does, float64 batches use the half-angle identity

    cos a = 2 / (1 + tan(a/2)^2) - 1,     sin a = cos(a - pi/2)

with the halving and the pi/2 folded into the weights and bias (halving is exact in binary):
in place, faster per angle than libm (docs/speed.md) and within a few 1e-16 of it in
absolute terms (the field's error is absolute: angles enter through a weighted sum). tan(a/2)
is finite for every float a (pi/2 is not a float), so no pole is ever hit.

``batch_dtype=np.float32`` computes batches in single precision: numpy's float32 ``sin`` and
``cos`` are vectorised (SIMD) everywhere, with a relative error near single precision's (the
speed benchmark reports it): for grids, plots and sampling, not for the control loop (``one``
is always float64 with libm).
"""

from concurrent.futures import ThreadPoolExecutor
import os

from cvf_ros.learning.features import RandomFeatureMap
import numpy as np

try:        # numpy's CPU dispatch table (private; numpy is pinned, but do not depend on it)
    from numpy._core._multiarray_umath import __cpu_features__
except ImportError:
    __cpu_features__ = {}

# numpy dispatches its SVML (vectorised float64 tan) on AVX-512 Skylake-X and later.
VECTORISED_TAN = bool(__cpu_features__.get('AVX512_SKX', False))

CHUNK_BYTES = 256 * 1024      # angles per chunk: about half an L2 cache
PARALLEL_MIN_STATES = 8192    # below this a thread pool costs more than it saves


def sin_and_cos(z: np.ndarray, sin: bool = True, cos: bool = True) -> tuple:
    """
    Return ``(sin z or None, cos z or None)``, elementwise float64.

    Where numpy's tan is vectorised, both come from one ``t = tan(z / 2)``: ``sin z = 2 t / (1 +
    t^2)``, ``cos z = 2 / (1 + t^2) - 1`` (the half-angle identities of the module docstring;
    within a few 1e-16 of libm in absolute terms, tested); elsewhere from numpy's sin and cos.
    """
    if not VECTORISED_TAN:
        return (np.sin(z) if sin else None), (np.cos(z) if cos else None)
    t = np.tan(0.5 * z)
    inverse = t * t
    inverse += 1.0
    np.divide(2.0, inverse, out=inverse)          # 2 / (1 + t^2)
    sine = t * inverse if sin else None
    if cos:
        inverse -= 1.0
    return sine, (inverse if cos else None)


class FieldEvaluator:
    """
    Evaluate a fitted ``ContractingVectorField`` without per-call overhead.

    Parameters
    ----------
    field
        a fitted ContractingVectorField (its ``omega_``, ``phase_``, ``theta_``,
        ``goal_``, ``length_scale_``, ``time_scale_`` and ``kernel_`` are read once;
        rebuild the evaluator when the field changes).
    threads
        worker threads for batches (default: the CPUs this process may use, at
        most 4); 1 evaluates batches in the calling thread.
    batch_dtype
        precision of ``batch``: np.float64 (default, equal to ``field(x)`` to rounding) or
        np.float32 (faster, relative error ~1e-6); results are float64 either way.
    half_angle
        float64 batches through tan(a/2) (see the module docstring); default: where numpy's
        tan is vectorised. Ignored for float32 batches.

    """

    def __init__(self, field, threads=None, batch_dtype=np.float64, half_angle=None):
        fmap = RandomFeatureMap(field.kernel_, field.omega_, field.phase_)
        scale_in = field.omega_ / field.length_scale_                           # (D, n)
        self.n_dims = int(field.omega_.shape[1])
        self.n_features = int(field.omega_.shape[0])
        self._weights = np.ascontiguousarray(scale_in.T)                        # (n, D)
        self._bias = np.ascontiguousarray(field.phase_ - scale_in @ field.goal_)
        self._out = np.ascontiguousarray(fmap.output_weights(field.theta_)
                                         * (field.length_scale_ / field.time_scale_))
        self._act = np.sin if field.kernel_ == 'curl_free' else np.cos
        # The goal pull -k (x - goal), k in 1/s (0 for fields without one).
        self._pull = getattr(field, 'goal_pull_', 0.0) / field.time_scale_
        self._goal = np.ascontiguousarray(field.goal_, dtype=float)
        # The pull away from the demonstrations, -(rate / T) a(x~) (x - goal) in user units,
        # the features faded by 1 - a where it acts (``AwayPull.fade``).
        away = getattr(field, 'away_pull_', None)
        self._away = None if away is None or away.is_identity else away
        if self._away is not None:
            self._away_rate = self._away.rate / field.time_scale_
            self._inverse_length = 1.0 / field.length_scale_
        self._angles = np.empty((1, self.n_features))
        self._chunk = max(16, int(CHUNK_BYTES // (8 * self.n_features)))
        if threads is None:
            threads = min(4, len(os.sched_getaffinity(0)))
        self.threads = max(1, int(threads))
        self._pool = None
        self._buffers = {}
        self._dtype = np.dtype(batch_dtype)
        if self._dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
            raise ValueError(f'batch_dtype must be float64 or float32, got {self._dtype}')
        if half_angle is None:
            half_angle = VECTORISED_TAN
        self.half_angle = bool(half_angle) and self._dtype == np.dtype(np.float64)
        if self.half_angle:
            shift = np.pi / 2 if field.kernel_ == 'curl_free' else 0.0    # sin a = cos(a - pi/2)
            self._batch_weights = 0.5 * self._weights
            self._batch_bias = 0.5 * (self._bias - shift)
        else:
            self._batch_weights = self._weights.astype(self._dtype)
            self._batch_bias = self._bias.astype(self._dtype)
        self._batch_out = self._out.astype(self._dtype)
        # The speed profile s(x) (f = s g), folded into user units: with z = x / width,
        # w_i = exp(-|z - c_i|^2 - k ((z - c_i) . t_i)^2), k = (across / along)^2 - 1 (0 without
        # tangents), as SpeedProfile's kernel.
        profile = getattr(field, 'speed_profile_', None)
        self._speed = None
        if profile is not None and not profile.is_identity:
            wide = profile.bandwidth if profile.tangents is None else profile.across
            width = np.sqrt(2.0) * wide * field.length_scale_
            tangents = (None if profile.tangents is None
                        else np.ascontiguousarray(profile.tangents))
            stretch = (0.0 if tangents is None
                       else (profile.across / profile.bandwidth) ** 2 - 1.0)
            self._speed = (np.ascontiguousarray((profile.centres * field.length_scale_
                                                 + field.goal_) / width),
                           1.0 / width, tangents, stretch)
            self._profile = profile
            self._length_scale = field.length_scale_
            # One state, expanded so that it takes two matrix-vector products on (M, n):
            # |z - c_i|^2 = |c_i|^2 - 2 c_i . z + |z|^2 and (z - c_i) . t_i = t_i . z - c_i . t_i.
            centres = self._speed[0]
            self._speed_norms = np.einsum('mk,mk->m', centres, centres)
            self._speed_offsets = (None if tangents is None
                                   else np.einsum('mk,mk->m', centres, tangents))
            # One state's buffers: the control loop's tick allocates nothing for s(x).
            self._speed_state = np.empty(self.n_dims)
            self._speed_weights = np.empty(len(profile.ratios))
            self._speed_along = np.empty(len(profile.ratios))

    def one(self, x: np.ndarray, out: np.ndarray = None) -> np.ndarray:
        """
        Return f(x) for one state x, shape (n,) float64, unchecked.

        ``out`` (n,) receives the result if given (no allocation for the features and the
        speed profile; the pull away from the demonstrations takes a few small arrays); the
        internal angle buffer makes this method unsafe to call from two threads at once.
        """
        z = self._angles[0]
        np.dot(x, self._weights, out=z)
        z += self._bias
        self._act(z, out=z)
        if out is None:
            out = z @ self._out
        else:
            np.dot(z, self._out, out=out)
        if self._away is not None:
            offset = x - self._goal
            a = float(self._away.coefficient(offset * self._inverse_length))
            if a > 0.0:
                if self._away.fade:         # the features fade out where the pull acts
                    out *= 1.0 - a
                out -= (self._away_rate * a) * offset
        if self._pull:
            out -= self._pull * (x - self._goal)
        if self._speed is not None:
            out *= self._speed_ratio_one(x)
        return out

    def _speed_ratio_one(self, x: np.ndarray) -> float:
        """s(x) for one user-unit state (n,), into the preallocated buffers."""
        centres, inverse_width, tangents, stretch = self._speed
        state, w = self._speed_state, self._speed_weights
        np.multiply(x, inverse_width, out=state)
        np.dot(centres, state, out=w)
        w *= -2.0
        w += self._speed_norms
        w += float(state @ state)
        if tangents is not None:
            along = self._speed_along
            np.dot(tangents, state, out=along)
            np.subtract(along, self._speed_offsets, out=along)
            np.square(along, out=along)
            along *= stretch
            w += along
        np.negative(w, out=w)
        np.exp(w, out=w)
        return float(self._profile.from_weights(w))

    def _speed_ratio(self, x: np.ndarray) -> np.ndarray:
        """s(x) (N,) for user-unit states (N, n): ``SpeedProfile.__call__`` in normalised ones."""
        return self._profile((x - self._goal) / self._length_scale)

    def batch(self, x: np.ndarray, out: np.ndarray = None) -> np.ndarray:
        """Return f(x) for states x (N, n) float64, C-contiguous, unchecked; out (N, n)."""
        N = x.shape[0]
        if out is None:
            out = np.empty((N, self.n_dims))
        step = self._chunk
        starts = range(0, N, step)
        if self.threads == 1 or N < PARALLEL_MIN_STATES:
            buffer = self._buffer(0)
            for start in starts:
                self._chunk_into(x, out, start, min(start + step, N), buffer)
            return out
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads)
        # Contiguous ranges of chunks, one per thread: each thread keeps its own buffer.
        bounds = np.linspace(0, len(starts), self.threads + 1).astype(int)
        jobs = [self._pool.submit(self._range_into, x, out, starts[lo:hi], step, N, k)
                for k, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])) if hi > lo]
        for job in jobs:
            job.result()
        return out

    def _modulate(self, x, out, start, stop) -> None:
        if self._away is not None:
            offset = x[start:stop] - self._goal
            a = self._away.coefficient(offset * self._inverse_length)
            if self._away.fade:
                out[start:stop] *= (1.0 - a)[:, None]
            out[start:stop] -= (self._away_rate * a)[:, None] * offset
        if self._pull:
            out[start:stop] -= self._pull * (x[start:stop] - self._goal)
        if self._speed is not None:
            out[start:stop] *= self._speed_ratio(x[start:stop])[:, None]

    def __call__(self, x) -> np.ndarray:
        """Return f(x) for (n,) or (N, n) states, like ``ContractingVectorField.__call__``."""
        x = np.ascontiguousarray(x, dtype=float)
        return self.one(x) if x.ndim == 1 else self.batch(x)

    def close(self) -> None:
        """Stop the thread pool (it is also stopped when the evaluator is collected)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        pool = getattr(self, '_pool', None)
        if pool is not None:
            pool.shutdown(wait=False)

    # -- batches ----------------------------------------------------------------------------

    def _buffer(self, k: int) -> np.ndarray:
        buffer = self._buffers.get(k)
        if buffer is None:
            buffer = self._buffers[k] = np.empty((self._chunk, self.n_features), self._dtype)
        return buffer

    def _range_into(self, x, out, starts, step, N, k) -> None:
        buffer = self._buffer(k)
        for start in starts:
            self._chunk_into(x, out, start, min(start + step, N), buffer)

    def _chunk_into(self, x, out, start, stop, buffer) -> None:
        z = buffer[:stop - start]
        states = x[start:stop]
        if self._dtype != states.dtype:
            states = states.astype(self._dtype)
        np.matmul(states, self._batch_weights, out=z)
        z += self._batch_bias
        if self.half_angle:       # z holds a/2: cos a = 2 / (1 + tan(a/2)^2) - 1
            np.tan(z, out=z)
            np.square(z, out=z)
            z += 1.0
            np.divide(2.0, z, out=z)
            z -= 1.0
        else:
            self._act(z, out=z)
        if self._dtype == out.dtype:
            np.matmul(z, self._batch_out, out=out[start:stop])
        else:
            out[start:stop] = z @ self._batch_out
        self._modulate(x, out, start, stop)
