"""Random feature maps: kernel approximation, closed-form Jacobians, the equilibrium projection."""

from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
import numpy as np
import pytest


def curl_free_kernel(x, y, sigma):
    d = x - y
    scale = np.exp(-d @ d / (2 * sigma ** 2)) / sigma ** 2
    return scale * (np.eye(len(x)) - np.outer(d, d) / sigma ** 2)


def gaussian_kernel(x, y, sigma):
    d = x - y
    return np.exp(-d @ d / (2 * sigma ** 2)) * np.eye(len(x))


def feature_kernel(fmap, x, y):
    return fmap.design(x[None])[0] @ fmap.design(y[None])[0].T


@pytest.mark.parametrize('kernel,exact', [('curl_free', curl_free_kernel),
                                          ('gaussian_separable', gaussian_kernel)])
def test_random_features_approximate_the_kernel_better_as_d_grows(kernel, exact):
    rng = np.random.default_rng(1)
    sigma = 0.7
    pairs = [(rng.normal(size=3), rng.normal(size=3)) for _ in range(20)]
    errors = []
    for D in (50, 500, 5000):
        fmap = RandomFeatureMap(kernel, *sample_frequencies(3, D, sigma, seed=2))
        errors.append(np.mean([np.abs(feature_kernel(fmap, x, y) - exact(x, y, sigma)).max()
                               for x, y in pairs]))
    assert errors[2] < errors[1] < errors[0]
    assert errors[2] < 0.1 * np.abs(exact(pairs[0][0], pairs[0][0], sigma)).max()


@pytest.mark.parametrize('kernel', ['curl_free', 'gaussian_separable'])
@pytest.mark.parametrize('n', [1, 2, 3, 5])
def test_jacobian_design_matches_finite_differences(kernel, n):
    rng = np.random.default_rng(n)
    fmap = RandomFeatureMap(kernel, *sample_frequencies(n, 40, 0.5, seed=3))
    theta = rng.normal(size=fmap.n_params)
    x = rng.normal(size=n)
    J = fmap.jacobian_design(x[None])[0] @ theta
    eps = 1e-6
    numeric = np.empty((n, n))
    for b in range(n):
        step = np.zeros(n)
        step[b] = eps
        numeric[:, b] = (fmap.design((x + step)[None])[0] @ theta
                         - fmap.design((x - step)[None])[0] @ theta) / (2 * eps)
    np.testing.assert_allclose(J, numeric, atol=1e-7 * max(1.0, np.abs(J).max()))


def test_normal_equations_equal_the_explicit_sum():
    rng = np.random.default_rng(0)
    for kernel in ('curl_free', 'gaussian_separable'):
        fmap = RandomFeatureMap(kernel, *sample_frequencies(2, 30, 0.4, seed=1))
        x, y = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
        G, h, yy = fmap.normal_equations(x, y)
        F = fmap.design(x)
        np.testing.assert_allclose(G, np.einsum('nap,naq->pq', F, F), atol=1e-10)
        np.testing.assert_allclose(h, np.einsum('nap,na->p', F, y), atol=1e-10)
        assert yy == pytest.approx(np.sum(y * y))


@pytest.mark.parametrize('kernel', ['curl_free', 'gaussian_separable'])
def test_projected_features_vanish_on_every_equilibrium(kernel):
    rng = np.random.default_rng(4)
    fmap = RandomFeatureMap(kernel, *sample_frequencies(3, 60, 0.6, seed=5))
    Z = rng.normal(size=(4, 3))
    L = fmap.equilibrium_basis(Z)
    assert np.allclose(L.T @ L, np.eye(L.shape[1]))
    for _ in range(5):
        theta = L @ rng.normal(size=L.shape[1])
        values = np.einsum('kap,p->ka', fmap.design(Z), theta)
        assert np.abs(values).max() < 1e-12


def test_equilibrium_of_wrong_dimension_is_refused():
    fmap = RandomFeatureMap('curl_free', *sample_frequencies(2, 10, 0.5, seed=0))
    with pytest.raises(ValueError, match='dimension 3'):
        fmap.equilibrium_basis(np.zeros((1, 3)))


def test_bad_bandwidth_is_refused():
    with pytest.raises(ValueError, match='bandwidth must be > 0'):
        sample_frequencies(2, 10, 0.0, seed=0)
