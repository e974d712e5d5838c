"""Fits in their own process: the same model as in this one, errors and cancellation kept."""

import multiprocessing
import time

from cvf_ros.control.fit_process import FitServer
from cvf_ros.learning.cone_program import SolverError
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.pose_space import fit_pose_field
import numpy as np
import pytest

SETTINGS = {'kernel': 'curl_free', 'n_features': 60, 'bandwidth': 0.5, 'regularization': 1e-3,
            'n_contraction_points': 60, 'seed': 0}


def synthetic_demonstrations():
    """Three smooth 2-D motions converging to the origin over 3 s (m)."""
    times = np.linspace(0.0, 3.0, 120)
    decay = np.exp(-1.6 * times)[:, None]
    return [Demonstration(0.1 * np.array([np.cos(a), np.sin(a)]) * decay, times, name=f'd{k}')
            for k, a in enumerate((2.6, 2.95, 3.3))]


@pytest.fixture
def server():
    fit_server = FitServer()
    yield fit_server
    fit_server.close()
    time.sleep(0.2)
    assert not [p for p in multiprocessing.active_children() if p.name == 'cvf-fit']


def test_the_fit_is_the_one_made_here_and_its_progress_comes_back(server):
    demos = synthetic_demonstrations()
    lines = []
    field, space, states = server.fit(SETTINGS, demos, ['x', 'y'], lines.append)
    here, _, _ = fit_pose_field(ContractingVectorField(**SETTINGS), demos, ['x', 'y'])
    # The same program from the same draw; only the BLAS threads (one there) may reorder sums.
    assert field.seed_ == here.seed_ and field.kernel_ == here.kernel_
    np.testing.assert_allclose(field.theta_, here.theta_, rtol=1e-4, atol=1e-6)
    x = np.array([0.05, -0.02])
    np.testing.assert_allclose(field(x), here(x), rtol=1e-4)
    assert field.annotations['dims'] == ['x', 'y'] and not space.has_orientation
    assert len(states) == len(demos) and any('certifying' in line for line in lines)


def test_errors_come_back_as_themselves_and_the_process_serves_on(server):
    demos = synthetic_demonstrations()
    with pytest.raises(ValueError, match='n_features'):
        server.fit(dict(SETTINGS, n_features=0), demos, ['x', 'y'])
    with pytest.raises(SolverError) as raised:
        server.fit(dict(SETTINGS, slack_penalty=0.0, n_features=4, tau=10.0), demos, ['x', 'y'])
    assert raised.value.status
    field, _, _ = server.fit(SETTINGS, demos, ['x', 'y'])
    assert field.n_dims_ == 2


def test_a_cancelled_fit_stops_its_process_and_the_next_fit_starts_another(server):
    demos = synthetic_demonstrations()
    server.fit(SETTINGS, demos, ['x', 'y'])     # the process is running
    first = server._process

    class Cancelled(Exception):
        pass

    def cancel():
        raise Cancelled()

    started = time.monotonic()
    with pytest.raises(Cancelled):
        server.fit(dict(SETTINGS, kernel='auto', bandwidth=None, regularization=None), demos,
                   ['x', 'y'], check=cancel)
    assert time.monotonic() - started < 5.0
    assert not first.is_alive()
    field, _, _ = server.fit(SETTINGS, demos, ['x', 'y'])
    assert field.n_dims_ == 2 and server._process is not first
