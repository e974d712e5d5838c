"""Fitting the phase-aligned average of demonstrations (the paper's protocol)."""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.learning.averaging import average_demonstration, worst_spread
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.features import RandomFeatureMap, sample_frequencies
from cvf_ros.learning.fitting import NormalisedData, scalar_features
from cvf_ros.learning.selection import normalised_field, STAGE1_STRIDE, velocity_cv_scores
import numpy as np
import pytest

QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 40,
         'n_contraction_points': 40}


def test_average_of_time_scaled_copies_is_the_motion():
    demo = curved_demos(n_demos=1)[0]
    slow = Demonstration(demo.positions, 2.0 * demo.times)
    times, positions = average_demonstration([demo, slow])
    np.testing.assert_allclose(positions, demo.positions, atol=1e-12)
    assert times[-1] == pytest.approx(1.5 * demo.duration)
    assert worst_spread([demo, slow], 1.0) == pytest.approx(0.0, abs=1e-12)


def test_auto_averages_repetitions_but_not_different_motions():
    similar = curved_demos(n_demos=3)
    field = ContractingVectorField(average='auto', **QUICK).fit(similar)
    report = field.fit_report_
    assert report['averaged'] and report['n_fitted_samples'] == 200
    assert report['n_samples'] == 600 and 'fitted to their average' in field.summary()
    # The same motion from the opposite side of the goal is not a repetition: all samples are
    # fitted.
    mirrored = [Demonstration(-d.positions, d.times) for d in similar]
    mixed = ContractingVectorField(average='auto', **QUICK).fit(similar[:2] + mirrored[:2])
    assert not mixed.fit_report_['averaged'] and mixed.fit_report_['spread'] > 0.3
    assert not ContractingVectorField(average=False, **QUICK).fit(similar).fit_report_['averaged']
    # The default is 'auto': repetitions are averaged, different motions are not.
    assert ContractingVectorField(**QUICK).fit(similar).fit_report_['averaged']
    assert not ContractingVectorField(**QUICK).fit(similar[:2] + mirrored[:2]).fit_report_[
        'averaged']
    assert ContractingVectorField(average=True, **QUICK).fit(similar).fit_report_['averaged']


@pytest.mark.parametrize('kernel', ['curl_free', 'gaussian_separable'])
def test_lambda_of_an_averaged_fit_is_scored_on_the_individual_demonstrations(kernel):
    rng = np.random.default_rng(3)
    demos = [Demonstration(d.positions + 0.01 * rng.standard_normal(d.positions.shape), d.times)
             for d in curved_demos(n_demos=3)]
    goal = np.zeros(2)
    every = NormalisedData.from_demonstrations(demos, goal)
    times, positions = average_demonstration(demos)
    data = NormalisedData.from_demonstrations([Demonstration(positions, times)], goal,
                                              (every.length_scale, every.time_scale))
    data.validation = every
    equilibria = np.zeros((1, 2))
    regs = (1e-6, 1e-3)
    scores = velocity_cv_scores(data, equilibria, kernel, 40, (0.3,), regs, seed=0)
    omega, phase = sample_frequencies(2, scalar_features(kernel, 40, 2), 0.3, 0)
    fmap = RandomFeatureMap(kernel, omega, phase)
    basis = fmap.equilibrium_basis(equilibria)
    G, h, yy = fmap.normal_equations(data.positions, data.velocities)
    x, v = every.positions[::STAGE1_STRIDE], every.velocities[::STAGE1_STRIDE]
    for reg, score in zip(regs, scores):
        q = np.linalg.solve(basis.T @ G @ basis / yy + reg * np.eye(basis.shape[1]),
                            basis.T @ h / yy)
        field = normalised_field({'omega': omega, 'phase': phase, 'theta': basis @ q},
                                 kernel)
        predicted = np.array([field(p) for p in x])
        expected = np.sqrt(np.sum((predicted - v) ** 2) / np.sum(v ** 2))
        assert score['velocity_error'] == pytest.approx(expected, rel=1e-6)


def test_bad_average_setting_is_refused():
    with pytest.raises(ValueError, match='average must be'):
        ContractingVectorField(average='sometimes', **QUICK).fit(curved_demos())
