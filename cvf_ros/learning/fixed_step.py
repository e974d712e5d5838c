"""One fixed RK4 step of many states at once: the cheap rollouts of selection and checks."""

import numpy as np


def rk4_step(field, x: np.ndarray, h: float) -> np.ndarray:
    """Return the states (N, n) after one classical Runge-Kutta step ``h`` of ``field``."""
    k1 = field(x)
    k2 = field(x + 0.5 * h * k1)
    k3 = field(x + 0.5 * h * k2)
    k4 = field(x + h * k3)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
