"""The contraction certificate: sound bounds, proven boxes, refused boxes."""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.learning.certificate import certify, FieldDerivatives
import numpy as np
import pytest


@pytest.fixture(scope='module', params=['curl_free', 'gaussian_separable'])
def contracting(request):
    """Fit a smooth field with a strong contraction rate around its goal."""
    return ContractingVectorField(kernel=request.param, bandwidth=0.5, regularization=1e-3,
                                  n_features=60, n_contraction_points=80, tau=1.0,
                                  ).fit(curved_demos())


@pytest.fixture(scope='module')
def expanding():
    """Fit the same data without contraction constraints: it expands somewhere."""
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-4, n_features=80,
                                   n_contraction_points=0).fit(curved_demos())
    return field


def sym_max_eig(field, x):
    # The certificate is about the contracting path field g (f = s g has the same paths).
    jac = field.path_jacobian(np.atleast_2d(x))
    return np.linalg.eigvalsh(0.5 * (jac + jac.transpose(0, 2, 1)))[:, -1]


def test_derivatives_match_finite_differences(contracting):
    d = FieldDerivatives(contracting)
    x = np.random.default_rng(0).normal(size=(200, 2)) * 0.5
    field_x = x * contracting.length_scale_ + contracting.goal_
    own = sym_max_eig(contracting, field_x) * contracting.time_scale_
    np.testing.assert_allclose(d.field_max_eigenvalue(x), own, rtol=1e-9, atol=1e-9)
    # The bounds' eigenvalue is the field's where the away pull is zero (room > 0).
    x = x[d.room(x) > 0][:6]
    assert len(x) == 6
    lam, slope = d.max_eigenvalue_and_slope(x)
    field_x = x * contracting.length_scale_ + contracting.goal_
    np.testing.assert_allclose(lam, sym_max_eig(contracting, field_x) * contracting.time_scale_,
                               rtol=1e-9, atol=1e-9)
    eps = 1e-6
    for i, p in enumerate(x):
        parts = []
        for k in range(2):
            step = np.zeros(2)
            step[k] = eps
            jp = contracting.path_jacobian((p + step) * contracting.length_scale_
                                           + contracting.goal_) * contracting.time_scale_
            jm = contracting.path_jacobian((p - step) * contracting.length_scale_
                                           + contracting.goal_) * contracting.time_scale_
            dj = (jp - jm) / (2 * eps)
            parts.append(0.5 * (dj + dj.T))
        assert slope[i] == pytest.approx(np.sqrt(sum(np.sum(a ** 2) for a in parts)), rel=1e-5)


def test_both_forms_of_the_slope_agree(contracting):
    # G^2 from the n^3 derivatives (n^3 <= D) and from the (D, D) quadratic form (else).
    stacked = FieldDerivatives(contracting)
    assert stacked._symmetric_terms()[2]
    quadratic = FieldDerivatives(contracting)
    sym = quadratic._symmetric_terms()[0]
    quadratic._terms = (sym, (quadratic.omega @ quadratic.omega.T) * (sym @ sym.T), False)
    x = np.random.default_rng(1).normal(size=(300, 2))
    lam, slope = stacked.max_eigenvalue_and_slope(x)
    lam_q, slope_q = quadratic.max_eigenvalue_and_slope(x)
    np.testing.assert_array_equal(lam, lam_q)
    np.testing.assert_allclose(slope, slope_q, rtol=1e-10)


def test_certified_balls_really_contract(contracting, expanding):
    # Sample points in each certified ball, out to its edge: all must contract by the margin.
    # A bound that is too optimistic (a wrong L1 or M2) makes this fail.
    for field in (contracting, expanding):
        check_balls(field)


def check_balls(field):
    d = FieldDerivatives(field)
    rng = np.random.default_rng(1)
    centres = rng.uniform(-1.5, 1.5, (400, 2))
    radii = d.certified_radii(centres, margin=0.01)
    assert np.any(radii > 0)
    inside = []
    for c, r in zip(centres[radii > 0], radii[radii > 0]):
        u = rng.standard_normal((20, 2))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        inside.append(c + r * rng.uniform(0.5, 1.0, (20, 1)) * u)
    lam, _ = d.max_eigenvalue_and_slope(np.vstack(inside))
    assert lam.max() <= -0.01
    # The field's own Jacobian (the away pull's included) agrees: the balls lie where it is 0.
    scale, rate = field.length_scale_, 1.0 / field.time_scale_
    own = sym_max_eig(field, np.vstack(inside) * scale + field.goal_) / rate
    assert own.max() <= -0.01


def test_far_balls_are_not_certified_where_the_away_pull_acts(contracting):
    d = FieldDerivatives(contracting)
    far = np.random.default_rng(6).uniform(-3.0, 3.0, (400, 2))
    room = d.room(far)
    assert np.any(room <= 0)
    assert np.all(d.certified_radii(far)[room <= 0] == 0.0)
    assert np.all(d.certified_radii(far) <= np.maximum(room, 0.0))


def test_contracting_field_is_certified_on_a_box_around_the_goal(contracting):
    g = contracting.goal_
    # A box within the goal's ball, where the away pull is zero: certified as a whole.
    half = 0.14 * contracting.length_scale_
    cert = certify(contracting, g - half, g + half, margin=0.01)
    assert cert.certified and not cert.refuted
    assert cert.certified_fraction == pytest.approx(1.0)
    assert cert.worst_bound <= -0.01
    # Spot check the claim on a dense sample of the box.
    xs = np.linspace(-1, 1, 41)
    grid = np.array([[a, b] for a in xs for b in xs]) * half + g
    assert sym_max_eig(contracting, grid).max() <= -0.01


def test_without_the_away_pull_a_larger_box_is_certified(contracting):
    # The same fit without a goal pull has no away pull: the bounds hold everywhere.
    plain = ContractingVectorField(**dict(contracting.get_params(), goal_pull=0.0)).fit(
        curved_demos())
    assert plain.away_pull_.is_identity
    g, half = plain.goal_, 0.2 * plain.length_scale_
    cert = certify(plain, g - half, g + half, margin=0.01)
    assert cert.certified and not cert.refuted and cert.certified_fraction == pytest.approx(1.0)
    # With it, the cells where it acts are not proven by these bounds: refuted by the field's
    # own Jacobian at a centre, or left unproven and said so.
    wide = certify(contracting, g - 2 * half, g + 2 * half, margin=0.01)
    assert not wide.certified and 0 < wide.certified_fraction < 1
    assert any('away pull' in note for note in wide.notes)
    if wide.refuted:
        assert sym_max_eig(contracting, wide.counterexample)[0] > -0.01


def test_box_with_an_expanding_spot_is_refused(expanding):
    # Find a point where the unconstrained fit expands; a box around it must be refused and
    # the counterexample must really expand.
    rng = np.random.default_rng(2)
    pts = expanding.goal_ + rng.uniform(-1, 1, (4000, 2)) * 2 * expanding.length_scale_
    lam = sym_max_eig(expanding, pts)
    assert lam.max() > 0, 'the unconstrained fit should expand somewhere'
    spot = pts[np.argmax(lam)]
    half = 0.2 * expanding.length_scale_
    cert = certify(expanding, spot - half, spot + half, margin=0.0)
    assert cert.refuted and not cert.certified
    assert sym_max_eig(expanding, cert.counterexample)[0] > 0
    # The certified part (if any) is made of cells that do contract.
    for lo, hi in zip(cert.cells_lower[:50], cert.cells_upper[:50]):
        assert sym_max_eig(expanding, 0.5 * (lo + hi))[0] <= 0


def test_certify_rejects_bad_boxes(contracting):
    with pytest.raises(ValueError, match='upper > lower'):
        certify(contracting, [1.0, 1.0], [0.0, 2.0])
    with pytest.raises(ValueError, match='dimension'):
        certify(contracting, [0.0], [1.0])


def test_tube_points_make_the_field_contract_near_the_demonstrations():
    # Contraction imposed on a tube around the demonstrations (all their samples fitted, so
    # the tube is around each of them): more of the tube contracts than with the LMIs at the
    # samples only. The full LMIs: across the path only, Sym J is not bounded along it.
    demos = curved_demos()
    settings = {'kernel': 'gaussian_separable', 'bandwidth': 0.15, 'regularization': 1e-4,
                'n_features': 80, 'n_contraction_points': 80, 'average': False,
                'contraction': 'full'}
    rng = np.random.default_rng(5)
    positions = np.vstack([d.positions for d in demos])
    u = rng.standard_normal((3000, 2))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    fractions = []
    for tube in (0.0, 0.15):
        field = ContractingVectorField(tube_radius=tube, **settings).fit(demos)
        near = (positions[rng.integers(len(positions), size=3000)]
                + 0.1 * field.length_scale_ * rng.uniform(0, 1, (3000, 1)) * u)
        fractions.append(np.mean(sym_max_eig(field, near) < 0))
    assert fractions[1] > fractions[0], fractions
    with pytest.raises(ValueError, match='tube_radius'):
        ContractingVectorField(tube_radius=-1.0, **settings).fit(demos)
