"""Fitting the phase-aligned average of demonstrations (the paper's protocol), on request."""

from conftest import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.learning.averaging import average_demonstration, worst_spread
from cvf_ros.learning.demonstrations import Demonstration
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
    assert not ContractingVectorField(**QUICK).fit(similar).fit_report_['averaged']


def test_bad_average_setting_is_refused():
    with pytest.raises(ValueError, match='average must be'):
        ContractingVectorField(average='sometimes', **QUICK).fit(curved_demos())
