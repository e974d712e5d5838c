"""
The model gate: a new fit replaces the current model only if it is valid and not much worse.

Both models are scored on the same data, the demonstrations the new fit was trained on, by the
relative velocity error ``sqrt(sum |f(x_i) - v_i|^2 / sum |v_i|^2)`` over every sample ``x_i``
with its demonstrated velocity ``v_i`` (estimated from positions and stamps): 0 reproduces the
demonstrated velocities exactly, 1 is no better than standing still. A new fit is

- **invalid** when its error is not finite or above ``max_error`` (the trainer's default 0.95:
  a fit of two interleaved pose streams scored 0.99, good fits lower (how low depends on the data
  and on whether the speed is learned apart), and demonstrations of one path at very different
  speeds about 0.9, since no field matches both speeds);
- **much worse** when its error exceeds both ``max_ratio`` times the current model's and the
  current model's plus ``MIN_DIFFERENCE`` (so 0.02 against 0.01 is not "much worse").

The current model is scored only where it can be (same dimension and dims); otherwise the new
fit is judged on its own, and the answer says so. The demonstrations are the states the fit was
trained on; a model that commands orientation has its own goal orientation and scale, so the
current one is scored on the same poses encoded in its own state space (``current_demos``).
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence

import numpy as np

MIN_DIFFERENCE = 0.05


def velocity_error(field, demos: Sequence) -> float:
    """
    Return the relative velocity error of ``field`` on ``demos`` (see the module docstring).

    :param field: callable (N, n) -> (N, n) velocities.
    :param demos: Demonstrations of dimension n (positions (T, n), times (T,) s).
    :returns: the error (unitless, >= 0), inf when the field gives non-finite velocities.
    """
    num = den = 0.0
    for demo in demos:
        v = np.asarray(demo.velocity_estimate(), dtype=float)
        f = np.asarray(field(np.asarray(demo.positions, dtype=float)), dtype=float)
        if f.shape != v.shape or not np.isfinite(f).all():
            return math.inf
        num += float(np.sum((f - v) ** 2))
        den += float(np.sum(v ** 2))
    return math.sqrt(num / den) if den > 0.0 else math.inf


@dataclass(frozen=True)
class Verdict:
    """
    The gate's decision.

    :param accepted: publish the new fit.
    :param new_error: its velocity error on its demonstrations.
    :param current_error: the current model's on the same ones (None: no comparable model).
    :param text: one line: the comparison and the decision.
    """

    accepted: bool
    new_error: float
    current_error: Optional[float]
    text: str


def _comparable(current, new) -> bool:
    if current is None:
        return False
    if int(getattr(current, 'n_dims_', -1)) != int(new.n_dims_):
        return False
    dims = (getattr(current, 'annotations', None) or {}).get('dims')
    return dims is None or list(dims) == list(new.annotations.get('dims', dims))


def judge(new, current, demos: Sequence, max_error: float, max_ratio: float,
          current_demos: Optional[Sequence] = None) -> Verdict:
    """
    Decide whether ``new`` replaces ``current`` (None: there is none), both scored on ``demos``.

    :param demos: the demonstrations (states) ``new`` was fitted on.
    :param max_error: the largest velocity error of a valid fit.
    :param max_ratio: how many times the current model's error the new one may have; 0
        turns the comparison off.
    :param current_demos: the same demonstrations as states of ``current`` (None: ``demos``).
    """
    n_demos = f'{len(demos)} demonstrations'
    new_error = velocity_error(new, demos)
    current_error = None
    if _comparable(current, new):
        try:
            current_error = velocity_error(
                current, demos if current_demos is None else current_demos)
        except Exception:   # a model the new data cannot be fed to: judged on its own
            current_error = None
    versus = ('' if current_error is None else
              f', the current model {current_error:.3g} on the same ones')
    scores = f'velocity error {new_error:.3g} on its {n_demos}{versus}'
    if not new_error <= max_error:
        return Verdict(False, new_error, current_error,
                       f'gate: refused, {scores}: above gate_max_error {max_error:g} (not a '
                       'usable fit of these demonstrations)')
    if (max_ratio > 0.0 and current_error is not None and math.isfinite(current_error)
            and new_error > max(max_ratio * current_error, current_error + MIN_DIFFERENCE)):
        return Verdict(False, new_error, current_error,
                       f'gate: refused, {scores}: more than gate_max_ratio {max_ratio:g} times '
                       'worse')
    if current is None:
        note = ' (no current model)'
    elif current_error is None:
        note = ' (the current model has other dims: not compared)'
    else:
        note = ''
    return Verdict(True, new_error, current_error, f'gate: passed, {scores}{note}')
