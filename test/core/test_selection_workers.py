"""Stage 2 on worker processes: the same fits, scores and choice as one after another."""

import os
import subprocess
import sys
import time

from cvf_ros.learning import selection
from cvf_ros.learning.demonstrations import Demonstration
from cvf_ros.learning.field import ContractingVectorField
from cvf_ros.learning.fitting import fit_normalised
import numpy as np


def lifted_demos(count=3, seed=0):
    """Small 3-D pick-to-place motions: a minimum-jerk path with a lift."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 80)
    s = t / t[-1]
    phase = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    demos = []
    for _ in range(count):
        start = np.array([0.3, -0.3, 0.1]) + 0.02 * rng.standard_normal(3)
        path = start + (np.array([0.5, 0.2, 0.1]) - start) * phase[:, None]
        path[:, 2] += 0.2 * np.sin(np.pi * phase) ** 2
        demos.append(Demonstration(path + 5e-4 * rng.standard_normal(path.shape), t))
    return demos


def test_candidates_on_workers_give_the_same_selection(monkeypatch):
    demos = lifted_demos()
    reports = []
    for workers in (1, 2):
        monkeypatch.setattr(selection, 'MAX_WORKERS', workers)
        field = ContractingVectorField(n_features=60, n_contraction_points=40).fit(demos)
        reports.append((field.fit_report_['selection'], field.theta_,
                        field.fit_report_['speed_profile']))
    (one, theta_one, speed_one), (two, theta_two, speed_two) = reports
    # With the speed profile's two variants, the second's candidates queue behind the first's
    # on the workers: both variants' scores, and the choice between them, are as one by one.
    assert speed_one is not None and speed_two == speed_one
    assert two['rollout_scores'] == one['rollout_scores']
    assert (two['kernel'], two['bandwidth'], two['regularization'], two['kernel_chosen_by']) == (
        one['kernel'], one['bandwidth'], one['regularization'], one['kernel_chosen_by'])
    np.testing.assert_array_equal(theta_two, theta_one)
    selection.shutdown_workers()


def test_a_candidate_fit_that_does_not_pickle_runs_here():
    calls = []

    def local_fit(*args, **kwargs):    # a closure: not picklable, so no worker can run it
        calls.append(args[3])
        from cvf_ros.learning.fitting import fit_normalised
        return fit_normalised(*args, **kwargs)

    demos = lifted_demos(count=2)
    settings = {'n_features': 40, 'tau': 0.1, 'seed': 0, 'slack_penalty': 10.0,
                'solver': 'auto', 'eps': 1e-4, 'max_iters': 2000, 'pull': 2.0}
    fit_fn = selection.CandidateFit(local_fit, *_normalised(demos), settings)
    candidates = [{'kernel': 'curl_free', 'bandwidth': b, 'regularization': 1e-4}
                  for b in (0.2, 0.3)]
    data = fit_fn.data
    results = selection.fit_candidates(fit_fn, candidates, data, 3, workers=2)
    assert len(results) == 2 and calls == ['curl_free', 'curl_free']


def _candidate_fit(demos, n_features):
    """Return the CandidateFit of ``demos`` (fit_normalised, 20 contraction points)."""
    settings = {'n_features': n_features, 'tau': 0.1, 'seed': 0, 'slack_penalty': 10.0,
                'solver': 'auto', 'eps': 1e-4, 'max_iters': 2000, 'pull': 2.0}
    return selection.CandidateFit(fit_normalised, *_normalised(demos), settings)


def _normalised(demos):
    from cvf_ros.learning.fitting import NormalisedData

    data = NormalisedData.from_demonstrations(demos, demos[0].positions[-1])
    points = data.contraction_points(20, np.random.default_rng(0))
    return data, np.zeros((1, 3)), points


def test_usable_cpus_sees_a_stale_load_average_through_the_processes_running_now(monkeypatch):
    from cvf_ros.learning import workers

    cpus = len(os.sched_getaffinity(0))
    # A heavy command that has just ended: the load average still counts it, nothing runs.
    monkeypatch.setattr(os, 'getloadavg', lambda: (8.0, 8.0, 8.0))
    monkeypatch.setattr(workers, '_running_now', lambda: 0)
    assert workers.usable_cpus() == cpus
    # Processes running now that the average has not caught up with yet: it is kept.
    monkeypatch.setattr(os, 'getloadavg', lambda: (1.0, 1.0, 1.0))
    monkeypatch.setattr(workers, '_running_now', lambda: 8)
    assert workers.usable_cpus() == cpus
    # A niced process (the trainer's fits beside a policy) keeps to the load average.
    monkeypatch.setattr(os, 'getloadavg', lambda: (8.0, 8.0, 8.0))
    monkeypatch.setattr(workers, '_running_now', lambda: 0)
    monkeypatch.setattr(workers, '_niced', lambda: True)
    assert workers.usable_cpus() == max(1, cpus - 7)
    monkeypatch.setattr(workers, '_niced', lambda: False)
    # Where neither is low, at least one CPU is usable.
    monkeypatch.setattr(os, 'getloadavg', lambda: (64.0, 64.0, 64.0))
    monkeypatch.setattr(workers, '_running_now', lambda: 64)
    assert workers.usable_cpus() == 1


def test_processes_running_now_counts_a_busy_child():
    from cvf_ros.learning import workers

    assert workers._running_now() >= 0
    child = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
    try:
        time.sleep(0.3)
        # Any of the reads catches the spinning child on its CPU (a read that happens to find
        # it preempted would only lower the least of them, so several are tried).
        assert max(workers._running_now() for _ in range(20)) >= 1
    finally:
        child.kill()
        child.wait()


def test_a_cancelled_selection_leaves_the_workers_to_the_next_fit(monkeypatch):
    monkeypatch.setattr(selection, 'MAX_WORKERS', 2)
    demos = lifted_demos()
    estimator = ContractingVectorField(n_features=60, n_contraction_points=40, seed=0)
    estimator.seed_ = 0
    data, equilibria, points = _normalised(demos)
    settings = {'n_features': 60, 'tau': 0.1, 'seed': 0, 'slack_penalty': 10.0,
                'solver': 'auto', 'eps': 1e-4, 'max_iters': 2000, 'pull': 2.0}
    fit_fn = selection.CandidateFit(fit_normalised, data, equilibria, points, settings)
    state = selection.start_selection(estimator, data, equilibria, fit_fn)
    assert state['pending'] is not None and state['pending'].futures
    selection.cancel_selection(state)
    # Candidates already running finish; the rest are dropped, and a new fit is served.
    field = ContractingVectorField(n_features=60, n_contraction_points=40, seed=0,
                                   speed_profile=False).fit(demos)
    assert field.fit_report_['selection']['rollout_scores']
    selection.shutdown_workers()


def test_candidates_queued_on_a_pool_that_shuts_down_are_fitted_here(monkeypatch):
    monkeypatch.setattr(selection, 'MAX_WORKERS', 2)
    fit_fn = _candidate_fit(lifted_demos(count=2), n_features=40)
    data = fit_fn.data
    candidates = [{'kernel': 'curl_free', 'bandwidth': b, 'regularization': 1e-4}
                  for b in (0.2, 0.3, 0.4, 0.5)]
    pending = selection.submit_candidates(fit_fn, candidates, data, 3, workers=2)
    assert pending.futures
    selection.shutdown_workers()          # what another selection's fallback does
    results = pending.results()
    here = selection.fit_candidates(fit_fn, candidates, data, 3, workers=1)
    assert [r[1].tolist() for r in results] == [r[1].tolist() for r in here]


def test_candidates_queue_on_the_running_pool_when_its_own_workers_look_like_load(monkeypatch):
    # A second selection submitted while the first one's work keeps the pool's processes
    # busy: those processes show as load, yet these candidates must queue on them, not be
    # fitted here one after another while the pool goes idle.
    from cvf_ros.learning import workers

    selection.shutdown_workers()        # a pool of another size left by an earlier test
    fit_fn = _candidate_fit(lifted_demos(count=2), n_features=40)
    candidates = [{'kernel': 'curl_free', 'bandwidth': b, 'regularization': 1e-4}
                  for b in (0.2, 0.3)]
    # Two CPUs, both running: the load is this process's own two workers.
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0, 1})
    monkeypatch.setattr(os, 'getloadavg', lambda: (3.0, 3.0, 3.0))
    monkeypatch.setattr(workers, '_running_now', lambda: 2)
    monkeypatch.setattr(workers, '_niced', lambda: False)
    try:
        pool = workers.worker_pool(2)
        busy = [workers.submit(pool, time.sleep, 1.5) for _ in range(2)]
        assert workers.usable_cpus() == 2
        pending = selection.submit_candidates(fit_fn, candidates, fit_fn.data, 3)
        assert pending.futures is not None
        here = selection.fit_candidates(fit_fn, candidates, fit_fn.data, 3, workers=1)
        assert [r[1].tolist() for r in pending.results()] == [r[1].tolist() for r in here]
        for future in busy:
            future.result()
        # The pool idle (nothing of this process queued on it): the load alone decides, as a
        # niced trainer beside a running policy keeps to it; no CPU left, so they run here.
        assert workers.usable_cpus() == 1
        assert selection.submit_candidates(fit_fn, candidates, fit_fn.data, 3).futures is None
    finally:
        selection.shutdown_workers()
