"""FieldEvaluator returns what ContractingVectorField.__call__ returns, in every entry point."""

from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.fast_eval import FieldEvaluator
from cvf_ros.learning.field import ContractingVectorField
import numpy as np
import pytest


def demos(n, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 150)
    out = []
    for _ in range(2):
        start = rng.uniform(1.0, 2.0, n)
        positions = start[None, :] * np.exp(-2.0 * t)[:, None] \
            + 0.1 * np.sin(3.0 * t)[:, None] * (1.0 - t / 2.0)[:, None]
        out.append(Demonstration(positions + 0.5, t))
    return out


@pytest.fixture(scope='module', params=[('curl_free', 2), ('gaussian_separable', 2),
                                        ('curl_free', 3)])
def field(request):
    kernel, n = request.param
    return ContractingVectorField(kernel=kernel, n_features=60, bandwidth=0.5,
                                  regularization=1e-4, n_contraction_points=40).fit(demos(n))


def close(a, b):
    scale = max(float(np.max(np.abs(b))), 1e-300)
    return float(np.max(np.abs(a - b))) <= 1e-12 * scale


def test_one_state_equals_the_estimator(field):
    fast = FieldEvaluator(field)
    rng = np.random.default_rng(1)
    buffer = np.empty(field.n_dims_)
    for x in rng.uniform(-1.0, 3.0, (50, field.n_dims_)):
        expected = field(x)
        assert close(fast.one(x), expected)
        assert fast.one(x, buffer) is buffer and close(buffer, expected)
        assert close(fast(x), expected) and fast(x).shape == (field.n_dims_,)


@pytest.mark.parametrize('threads', [1, 2])
@pytest.mark.parametrize('count', [1, 7, 1000, 20000])
def test_batches_equal_the_estimator(field, threads, count):
    fast = FieldEvaluator(field, threads=threads)
    X = np.random.default_rng(count).uniform(-5.0, 5.0, (count, field.n_dims_))
    expected = field(X)
    assert close(fast.batch(X), expected)
    out = np.full_like(X, np.nan)
    assert fast.batch(X, out) is out and close(out, expected)
    assert close(fast(X.tolist()), expected)
    fast.close()


def test_rebuilt_for_a_moved_goal(field):
    moved = field.with_goal(field.goal_ + 1.0)
    x = field.goal_ + 0.3
    assert close(FieldEvaluator(moved).one(x), moved(x))
    assert not close(FieldEvaluator(field).one(x), moved(x))


@pytest.mark.parametrize('threads', [1, 2])
def test_single_precision_batches_are_close(field, threads):
    X = np.random.default_rng(7).normal(size=(20000, field.n_dims_)) * field.length_scale_
    X += field.goal_
    expected = field(X)
    got = FieldEvaluator(field, threads=threads, batch_dtype=np.float32).batch(X)
    assert got.dtype == np.float64
    error = np.abs(got - expected).max() / np.abs(expected).max()
    assert 1e-12 < error < 1e-5    # single precision: not exact, but ~1e-6


def test_other_batch_precisions_are_refused(field):
    with pytest.raises(ValueError, match='batch_dtype'):
        FieldEvaluator(field, batch_dtype=np.float16)


@pytest.mark.parametrize('half_angle', [False, True])
def test_both_float64_batch_paths_equal_the_estimator(field, half_angle):
    # The half-angle path (tan) is the default only where numpy vectorises tan; both must
    # give the estimator's values to rounding wherever they run, far angles included.
    X = np.random.default_rng(5).uniform(-40.0, 40.0, (3000, field.n_dims_))
    fast = FieldEvaluator(field, threads=1, half_angle=half_angle)
    assert fast.half_angle is half_angle
    assert close(fast.batch(X), field(X))


@pytest.mark.parametrize('vectorised', [True, False])
def test_sin_and_cos_match_libm_to_rounding(monkeypatch, vectorised):
    import cvf_ros.learning.fast_eval as fast_eval

    monkeypatch.setattr(fast_eval, 'VECTORISED_TAN', vectorised)
    z = np.random.default_rng(5).uniform(-60.0, 60.0, (300, 40))
    z[0, :6] = [0.0, np.pi, -np.pi, np.pi / 2, 3 * np.pi, np.nextafter(np.pi, 0.0)]
    sine, cosine = fast_eval.sin_and_cos(z)
    assert np.max(np.abs(sine - np.sin(z))) < 1e-15
    assert np.max(np.abs(cosine - np.cos(z))) < 1e-15
    assert fast_eval.sin_and_cos(z, cos=False)[1] is None
    assert np.array_equal(fast_eval.sin_and_cos(z, sin=False)[1], cosine)
