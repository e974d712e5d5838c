"""
Speed and acceleration limits that fit the demonstrated motion.

A model carries the peak speed and acceleration of the demonstrations it was trained on
(annotations ``peak_speed``, unit/s, and ``peak_accel``, unit/s^2, written by the trainer and
``cvf train``). The policy then limits the speed to ``min(max_linear_speed, margin x peak
speed)``: a model never drives faster than ``margin`` times what it was shown. The acceleration
limit stays ``max_linear_accel`` (what the robot can do). Below the demonstrated peak
acceleration the field is served slower, at ``time_scale = sqrt(max_linear_accel / peak
accel)`` of its speed (its clock as slowly, ``cvf_ros.control.closed_loop``): scaling an
autonomous field keeps its paths and scales its accelerations by ``time_scale**2``, so the robot
keeps the demonstrated path at a slower pace instead of lagging the field off it. Either cap
below what the demonstrations needed is reported with what it costs. A model without the
annotations (trained before they existed) runs at the caps. A model that commands orientation
also carries the peak angular speed and acceleration of its demonstrations
(``peak_angular_speed``, rad/s, and ``peak_angular_accel``, rad/s^2, world frame); its
``peak_speed`` and ``peak_accel`` are then those of the position part alone, and the field,
which couples the two, is served at the smaller of the two time scales, and slow enough that
neither speed cap acts on the demonstrated motion
(:func:`cvf_ros.control.policy.served_limits`).
"""

from dataclasses import dataclass
import math
from typing import List, Mapping, Optional, Sequence

from cvf_ros.learning.demonstrations import estimate_velocities
import numpy as np


# Accelerations are estimated over this much time (s): the second derivative of recorded poses
# is mostly sensor noise over the few samples that suit velocities, and a hand-guided or
# planned motion changes its acceleration over tenths of a second, not faster.
ACCEL_WINDOW_S = 0.25


def _accel_half_window(times: np.ndarray) -> int:
    """Return the samples on each side that span ``ACCEL_WINDOW_S`` at these (T,) times."""
    rate = (len(times) - 1) / max(float(times[-1] - times[0]), 1e-12)   # samples per s
    return max(2, int(round(0.5 * ACCEL_WINDOW_S * rate)))


def _peak_norms(values: np.ndarray, times: np.ndarray) -> tuple:
    """Return the peak norms of (T, m) rates and of their time derivative."""
    derivative = estimate_velocities(values, times, _accel_half_window(times))
    return (float(np.linalg.norm(values, axis=1).max()),
            float(np.linalg.norm(derivative, axis=1).max()))


def demonstrated_peaks(demos: Sequence, space=None) -> dict:
    """
    Return ``{'peak_speed': unit/s, 'peak_accel': unit/s^2}`` of validated demonstrations.

    Velocities are estimated by the same local quadratic fits over the real timestamps that
    the learning uses, accelerations by such fits to them over ``ACCEL_WINDOW_S``, so sensor
    noise does not make a peak.

    :param demos: the demonstrations the field is fitted on (states (T, n)).
    :param space: their :class:`~cvf_ros.learning.pose_space.PoseSpace`; with orientation
        axes the speed and acceleration are those of the position part, and
        ``peak_angular_speed`` (rad/s) and ``peak_angular_accel`` (rad/s^2) of the world-frame
        angular velocity are added.
    """
    orientation = space is not None and space.has_orientation
    speed = accel = angular_speed = angular_accel = 0.0
    for demo in demos:
        times = np.asarray(demo.times, dtype=float)
        velocity = np.asarray(demo.velocity_estimate(), dtype=float)
        linear = velocity[:, :space.n_position] if orientation else velocity
        peaks = _peak_norms(linear, times)
        speed, accel = max(speed, peaks[0]), max(accel, peaks[1])
        if orientation:
            # The angular rates over ACCEL_WINDOW_S too: a held orientation's sensor noise,
            # differentiated over a few samples, reads as a fast turn, and would slow the whole
            # motion down to it (docs/orientation.md).
            positions = np.asarray(demo.positions, dtype=float)
            smooth = estimate_velocities(positions, times, _accel_half_window(times))
            omega = space.angular_velocities(positions, smooth)
            peaks = _peak_norms(omega, times)
            angular_speed = max(angular_speed, peaks[0])
            angular_accel = max(angular_accel, peaks[1])
    peaks = {'peak_speed': speed, 'peak_accel': accel}
    if orientation:
        peaks.update(peak_angular_speed=angular_speed, peak_angular_accel=angular_accel)
    return peaks


@dataclass(frozen=True)
class FittedLimits:
    """
    The limits in use for one model, and what to tell the user about them.

    :param max_speed: speed limit, unit/s.
    :param max_accel: acceleration limit, unit/s^2.
    :param peak_speed: the demonstrations' peak speed (None: the model does not say).
    :param peak_accel: their peak acceleration (None: the model does not say).
    :param warnings: one line per cap below what the demonstrations needed.
    :param text: one line describing the limits and where they come from.
    :param time_scale: the fraction of its speed the field is served at so that its
        acceleration keeps within ``max_accel``, in (0, 1] (module docstring).
    """

    max_speed: float
    max_accel: float
    peak_speed: Optional[float]
    peak_accel: Optional[float]
    warnings: List[str]
    text: str
    time_scale: float = 1.0


def _peak(annotations: Mapping, key: str) -> Optional[float]:
    try:
        value = float(annotations.get(key))
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) and value > 0.0 else None


# The annotations, parameter names and units of each part of a command.
_PARTS = {'linear': (('peak_speed', 'max_linear_speed', 'm/s'),
                     ('peak_accel', 'max_linear_accel', 'm/s^2')),
          'angular': (('peak_angular_speed', 'max_angular_speed', 'rad/s'),
                      ('peak_angular_accel', 'max_angular_accel', 'rad/s^2'))}


def served_text(time_scale: float) -> str:
    """Return what serving the field at ``time_scale`` (0, 1] of its speed does, for users."""
    if time_scale >= 1.0:
        return 'the field is served at full speed'
    return (f'the field is served at {time_scale:.2g} of its speed: the same path, about '
            f'{1.0 / time_scale:.2g} times as long')


def fit_limits(annotations: Optional[Mapping], speed_cap: float, accel_cap: float,
               margin: float, part: str = 'linear') -> FittedLimits:
    """
    Return the limits for a model with ``annotations`` under the caps (see module docstring).

    :param speed_cap: ``max_linear_speed``, unit/s (``max_angular_speed``, rad/s).
    :param accel_cap: ``max_linear_accel``, unit/s^2 (``max_angular_accel``, rad/s^2).
    :param margin: the factor over the demonstrated peak speed (``speed_margin``); 0 = the
        cap.
    :param part: ``'linear'``, or ``'angular'`` for the orientation part of a command (the
        annotations ``peak_angular_speed``, rad/s, and ``peak_angular_accel``, rad/s^2).
    """
    annotations = annotations or {}
    (speed_key, speed_name, speed_unit), (accel_key, accel_name, accel_unit) = _PARTS[part]
    peak_speed, peak_accel = _peak(annotations, speed_key), _peak(annotations, accel_key)
    speed, accel, warnings, parts = float(speed_cap), float(accel_cap), [], []
    scale = 1.0 if peak_accel is None else min(1.0, math.sqrt(accel / peak_accel))
    for name, unit, cap, peak in ((speed_name, speed_unit, speed_cap, peak_speed),
                                  (accel_name, accel_unit, accel_cap, peak_accel)):
        if peak is None:
            parts.append(f'{cap:g} {unit} ({name}; the model gives no demonstrated peak)')
            continue
        limit = cap
        if name == speed_name and margin > 0.0:
            speed = limit = min(cap, margin * peak)
        source = name if limit == cap else f'{margin:g} x the demonstrated {peak:.3g} {unit}'
        parts.append(f'{limit:.3g} {unit} ({source})')
        if cap < peak:
            effect = (f'motions take about {peak / cap:.2g} times as long as demonstrated'
                      if name == speed_name else
                      f'the field is served at most at {scale:.2g} of its speed: motions keep '
                      f'their path and take {1.0 / scale:.2g} times as long as demonstrated or '
                      'more')
            warnings.append(f'{name} {cap:g} {unit} is below the {peak:.3g} {unit} the '
                            f'demonstrations needed ({100 * cap / peak:.0f} % of it): {effect}; '
                            f'raise it to at least {peak:.3g}')
    if scale < 1.0:
        parts.append(f'field served at most at {scale:.3g} of its speed')
    return FittedLimits(speed, accel, peak_speed, peak_accel, warnings,
                        ('limits ' if part == 'linear' else 'angular limits ')
                        + ', '.join(parts), scale)
