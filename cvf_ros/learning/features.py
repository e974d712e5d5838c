"""
Matrix-valued random Fourier feature maps and their projection onto fields vanishing on Z.

Both maps give a field linear in the parameters, ``f(x) = Phi(x)^T theta``, with closed-form
Jacobians (paper, section "Faster Solutions using Random Feature Approximations"):

- curl-free, ``Phi_cf(x)`` rows ``c sin(w_j.x + b_j) w_j^T`` with ``c = sqrt(2/D)``: approximates
  the curl-free Gaussian kernel (the Hessian of the scalar Gaussian), so ``f = -grad V`` with
  ``V(x) = c sum_j theta_j cos(w_j.x + b_j)`` and the Jacobian is symmetric;
- Gaussian separable, ``Phi_sigma(x) = phi(x) kron I_n`` with ``phi_j(x) = c cos(w_j.x + b_j)``:
  approximates ``exp(-|x-y|^2 / 2 sigma^2) I_n``; ``theta`` is then an (s, n) matrix.

Frequencies ``w_j ~ N(0, sigma^-2 I)``, phases ``b_j ~ U[0, 2 pi]``. Fitting works in the subspace
of parameters for which the field vanishes on the equilibria Z: ``theta = L theta'`` with the
columns of ``L`` an orthonormal basis of the null space of ``Phi(Z)^T``, so that
``P_perp = L L^T`` exactly as in the paper's ``Phi^Z = L^T Phi``.

All arrays here are in the estimator's normalised coordinates (see ``field.py``).
"""

import numpy as np

KERNELS = ('curl_free', 'gaussian_separable')


def sample_frequencies(n_dims: int, n_features: int, bandwidth: float, seed) -> tuple:
    """Draw ``(omega (D, n), phase (D,))`` for a Gaussian kernel of the given bandwidth."""
    if not bandwidth > 0:
        raise ValueError(f'bandwidth must be > 0, got {bandwidth}')
    if int(n_features) < 1:
        raise ValueError(f'n_features must be >= 1, got {n_features}')
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((int(n_features), int(n_dims))) / float(bandwidth)
    phase = rng.uniform(0.0, 2.0 * np.pi, int(n_features))
    return omega, phase


class RandomFeatureMap:
    """
    A random feature map of one kernel, with the linear algebra the fit needs.

    Attributes
    ----------
        kernel: 'curl_free' or 'gaussian_separable'.
        omega: (D, n) frequencies.
        phase: (D,) phases.
        n_params: length of the full parameter vector theta (D for curl-free, D n for
            Gaussian separable, row-major over the (D, n) coefficient matrix).

    """

    def __init__(self, kernel: str, omega: np.ndarray, phase: np.ndarray):
        if kernel not in KERNELS:
            raise ValueError(f'kernel must be one of {KERNELS}, got {kernel!r}')
        self.kernel = kernel
        self.omega = np.asarray(omega, dtype=float)
        self.phase = np.asarray(phase, dtype=float)
        self.n_features, self.n_dims = self.omega.shape
        self.scale = np.sqrt(2.0 / self.n_features)
        self.n_params = self.n_features * (1 if kernel == 'curl_free' else self.n_dims)

    # -- the feature matrices -------------------------------------------------------------

    def _angles(self, x: np.ndarray) -> np.ndarray:
        return x @ self.omega.T + self.phase                       # (N, D)

    def design(self, x: np.ndarray) -> np.ndarray:
        """(N, n, n_params) matrices ``Phi(x_i)^T``: ``f(x_i) = design[i] @ theta``."""
        x = np.atleast_2d(x)
        angles = self._angles(x)
        if self.kernel == 'curl_free':
            return self.scale * np.sin(angles)[:, None, :] * self.omega.T[None, :, :]
        phi = self.scale * np.cos(angles)                          # (N, D)
        eye = np.eye(self.n_dims)
        return np.einsum('nd,ab->nadb', phi, eye).reshape(len(x), self.n_dims, self.n_params)

    def jacobian_design(self, x: np.ndarray) -> np.ndarray:
        """(N, n, n, n_params) tensors: ``J_f(x_i) = jacobian_design[i] @ theta``."""
        x = np.atleast_2d(x)
        angles = self._angles(x)
        if self.kernel == 'curl_free':
            weights = self.scale * np.cos(angles)                  # (N, D)
            return np.einsum('nd,da,db->nabd', weights, self.omega, self.omega)
        grad = -self.scale * np.sin(angles)[:, :, None] * self.omega[None]   # (N, D, n): d phi
        eye = np.eye(self.n_dims)
        # J_ab = sum_d theta[d, a] grad[d, b]
        tensor = np.einsum('ndb,ac->nabdc', grad, eye)
        return tensor.reshape(len(x), self.n_dims, self.n_dims, self.n_params)

    def normal_equations(self, x: np.ndarray, y: np.ndarray, weights=None) -> tuple:
        """
        Least-squares data reduced to its normal form, without forming the design tensor.

        Returns ``(G, h, yy)`` with ``sum_i w_i |Phi(x_i)^T theta - y_i|^2 =
        theta^T G theta - 2 h^T theta + yy``: the fit's size no longer depends on N.
        """
        x = np.atleast_2d(x)
        y = np.atleast_2d(y)
        w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=float)
        angles = self._angles(x)
        yy = float(np.sum(w * np.sum(y * y, axis=1)))
        if self.kernel == 'curl_free':
            s = self.scale * np.sin(angles)                        # (N, D)
            gram = (s * w[:, None]).T @ s                          # sum_i s_i s_i^T
            G = gram * (self.omega @ self.omega.T)
            h = np.sum((s * w[:, None]) * (y @ self.omega.T), axis=0)
            return G, h, yy
        phi = self.scale * np.cos(angles)
        gram = (phi * w[:, None]).T @ phi                          # (D, D)
        G = np.kron(gram, np.eye(self.n_dims))
        h = ((phi * w[:, None]).T @ y).reshape(-1)                 # row-major (D, n)
        return G, h, yy

    # -- evaluation with learned parameters -------------------------------------------------

    def activations(self, x: np.ndarray) -> np.ndarray:
        """(N, D) ``act(omega x_i + phase)`` (act = sin or cos), ``output_weights``' partner."""
        angles = self._angles(np.atleast_2d(x))
        return np.sin(angles) if self.kernel == 'curl_free' else np.cos(angles)

    def output_weights(self, theta: np.ndarray) -> np.ndarray:
        """(D, n) matrix ``U`` with ``f(x) = act(omega x + phase) @ U`` (act = sin or cos)."""
        theta = np.asarray(theta, dtype=float)
        if self.kernel == 'curl_free':
            return self.scale * theta[:, None] * self.omega
        return self.scale * theta.reshape(self.n_features, self.n_dims)

    # -- equilibria --------------------------------------------------------------------------

    def equilibrium_basis(self, equilibria: np.ndarray) -> np.ndarray:
        """
        ``L`` (n_params, r): orthonormal basis of parameters whose field vanishes on Z.

        Parameters
        ----------
        equilibria
            (k, n) points Z where the field must be exactly zero.

        """
        equilibria = np.atleast_2d(np.asarray(equilibria, dtype=float))
        if equilibria.shape[1] != self.n_dims:
            raise ValueError(f'equilibria have dimension {equilibria.shape[1]}, the field has '
                             f'{self.n_dims}')
        if self.kernel == 'gaussian_separable':
            # Phi(Z) = phi(Z) kron I, so the projector factorises: L = L_phi kron I.
            phi = self.scale * np.cos(self._angles(equilibria))    # (k, D)
            basis = _null_space(phi)                               # (D, D - rank)
            return np.kron(basis, np.eye(self.n_dims))
        constraint = self.design(equilibria).reshape(-1, self.n_params)   # (k n, D)
        return _null_space(constraint)


def _null_space(matrix: np.ndarray) -> np.ndarray:
    """Orthonormal basis (columns) of the null space of ``matrix`` (rows = constraints)."""
    _, singular, vt = np.linalg.svd(matrix, full_matrices=True)
    tol = max(matrix.shape) * np.finfo(float).eps * (singular[0] if singular.size else 0.0)
    rank = int(np.sum(singular > tol))
    return vt[rank:].T.copy()
