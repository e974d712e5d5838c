"""Generated 3-D motions besides the pick-to-place: the generator, and the default field on two."""

import functools
import subprocess
import sys

from cvf_ros.evaluation import motion_families as mf
from cvf_ros.evaluation.pick_place import default_methods, score_methods
import numpy as np
import pytest


@pytest.mark.parametrize('family', mf.FAMILIES)
@pytest.mark.parametrize('size', [0.06, 0.6])
def test_motions_go_from_rest_to_rest_and_the_held_out_start_is_further_out(family, size):
    train, held_out = mf.make_motion(family, seed=1, size=size)
    goal = mf.START + size * mf.DIRECTION
    noise = mf.NOISE_FRACTION * size
    for demo in train + [held_out]:
        assert np.linalg.norm(demo.positions[-1] - goal) < 6 * noise
        assert np.all(np.diff(demo.times) > 0)
        # At rest at both ends: the first and last 5 samples within the noise of each other.
        for end in (demo.positions[:5], demo.positions[-5:]):
            assert np.ptp(end, axis=0).max() < 8 * noise
        # A curve, not the straight line: it swings a tenth of the size or more off the chord.
        chord = (goal - demo.positions[0]) / np.linalg.norm(goal - demo.positions[0])
        rel = demo.positions - demo.positions[0]
        off_chord = np.linalg.norm(rel - (rel @ chord)[:, None] * chord, axis=1)
        assert off_chord.max() > 0.1 * size
    starts = np.array([d.positions[0] for d in train])
    assert np.abs(starts - mf.START).max() <= mf.START_SPREAD_FRACTION * size + 6 * noise
    offset = np.linalg.norm(held_out.positions[0] - mf.START)
    assert abs(offset - mf.HELD_OUT_OFFSET_FRACTION * size) < 6 * noise
    assert offset > np.linalg.norm(starts - mf.START, axis=1).max()
    again, _ = mf.make_motion(family, seed=1, size=size)
    assert np.array_equal(again[0].positions, train[0].positions)


def test_recording_conditions_and_bad_requests():
    train, held_out = mf.make_motion('arc', seed=0, n_train=2, rest=1.0, durations=(8.0, 10.0))
    assert len(train) == 2
    for demo in train + [held_out]:
        resting = demo.times < 0.99
        assert np.ptp(demo.positions[resting], axis=0).max() < 8 * mf.NOISE_FRACTION * mf.SIZE
        assert 9.0 <= demo.duration <= 11.0
    with pytest.raises(ValueError, match='family must be one of'):
        mf.make_motion('circle')
    with pytest.raises(ValueError, match='n_train must be'):
        mf.make_motion('arc', n_train=0)
    with pytest.raises(ValueError, match='unknown motions'):
        mf.run_motions(['arc-9'], progress=lambda m: None)


def test_streamed_otherwise_a_rest_at_the_goal_another_rate_and_lost_messages():
    goal = mf.START + mf.SIZE * mf.DIRECTION
    noise = mf.NOISE_FRACTION * mf.SIZE
    plain, _ = mf.make_motion('helix', seed=0)
    resting, _ = mf.make_motion(*mf.CASES['helix-end-rest'][:2], **mf.CASES['helix-end-rest'][2])
    # The first demonstration is drawn the same, then held a second at the goal.
    assert resting[0].duration == pytest.approx(plain[0].duration + 1.0, abs=0.02)
    for demo in resting:
        still = demo.times > demo.duration - 1.0
        assert np.linalg.norm(demo.positions[still] - goal, axis=1).max() < 6 * noise
        moving = demo.times < demo.duration - 1.5
        assert np.linalg.norm(demo.positions[moving] - goal, axis=1).min() > 20 * noise
    slow, _ = mf.make_motion(*mf.CASES['helix-30hz'][:2], **mf.CASES['helix-30hz'][2])
    for demo in slow:
        assert np.median(np.diff(demo.times)) == pytest.approx(1.0 / 30.0, abs=0.002)
    lossy, _ = mf.make_motion(*mf.CASES['helix-dropped'][:2], **mf.CASES['helix-dropped'][2])
    kept = sum(d.n_samples for d in lossy) / sum(d.n_samples for d in plain)
    assert 0.75 < kept < 0.85
    for before, demo in zip(plain, lossy):
        assert np.linalg.norm(demo.positions[-1] - goal) < 6 * noise
        assert demo.times[0] == 0.0
        assert np.diff(demo.times).max() > 2.5 / mf.RATE_HZ      # runs of lost messages


def test_the_overshoot_passes_the_goal_and_comes_back_and_the_durations_can_differ():
    train, _ = mf.make_motion('overshoot', seed=0)
    goal = mf.START + mf.SIZE * mf.DIRECTION
    for demo in train:
        beyond = (demo.positions - goal) @ mf.DIRECTION       # > 0: past the goal
        assert beyond.max() > 0.1 * mf.SIZE
        assert abs(beyond[-1]) < 6 * mf.NOISE_FRACTION * mf.SIZE
    train, _ = mf.make_motion(*mf.CASES['arc-unequal'][:2], **mf.CASES['arc-unequal'][2])
    durations = [demo.duration for demo in train]
    assert max(durations) > 1.5 * min(durations)
    assert 1.5 <= min(durations) and max(durations) <= 4.5 + 0.05


def test_summary_counts_the_motions_that_meet_every_target():
    good = {'mean_deviation': 0.004, 'reached': True,
            'passes': {'deviation': True, 'table': True, 'reached': True, 'duration': True}}
    bad = {'mean_deviation': 0.020, 'reached': True,
           'passes': {'deviation': False, 'table': True, 'reached': True, 'duration': True}}
    rows = mf.summary({'a': {'CVF': good, 'DMP': bad}, 'b': {'CVF': bad, 'DMP': bad}})
    assert rows == [
        {'method': 'CVF', 'motions': 2, 'all_targets': 1, 'reached': 2,
         'median_deviation': pytest.approx(0.012), 'max_deviation': 0.020},
        {'method': 'DMP', 'motions': 2, 'all_targets': 0, 'reached': 2,
         'median_deviation': pytest.approx(0.020), 'max_deviation': 0.020}]


@functools.lru_cache(maxsize=None)
def _held_out_results(name: str) -> tuple:
    """Return the targets met by the default field and its closed loop on ``name``."""
    family, seed, settings = mf.CASES[name]
    train, held_out = mf.make_motion(family, seed, **settings)
    field_and_loop = [m for m in default_methods(seed=0)
                      if m.name in ('CVF', 'CVF closed loop')]
    results = score_methods(field_and_loop, train, held_out, 30.0,
                            settings.get('size', mf.SIZE) / mf.SIZE)
    for method, result in results.items():
        print(name, method, {k: round(v, 4) if isinstance(v, float) else v
                             for k, v in result.items()})
    return tuple(result['passes'] for result in results.values())


# Two motions the default was not developed on, chosen before their figures were known.
UNSEEN = ['approach-0', 'arc-rest']


@pytest.mark.slow
@pytest.mark.parametrize('name', UNSEEN)
def test_default_field_reaches_an_unseen_motions_goal_in_its_time_above_the_table(name):
    # No more than 2 mm below the lowest demonstrated height near the goal (the approach
    # comes straight down onto it), at the goal, in 0.8-1.2x the demonstrated durations.
    for met in _held_out_results(name):
        assert (met['table'], met['reached'], met['duration']) == (True, True, True)


@pytest.mark.slow
@pytest.mark.parametrize('name', [
    pytest.param('approach-0', marks=pytest.mark.xfail(
        strict=True, reason='a known miss (docs/motions.md): the held-out approach starts '
        'above the training ones and stays off them, and the field joins them sooner')),
    'arc-rest'])
def test_default_field_follows_an_unseen_motion_within_10_mm_on_average(name):
    for met in _held_out_results(name):
        assert met['deviation']


@pytest.mark.slow
def test_cli_runs_one_motion_and_refuses_a_second_mode(tmp_path):
    out = tmp_path / 'motions.json'
    run = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--motions',
                          '--shapes', 'arc-6cm', '--json', str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert '| arc-6cm | CVF |' in run.stdout and '| DMP |' in run.stdout
    assert out.exists()
    refused = subprocess.run([sys.executable, '-m', 'cvf_ros.cli', 'benchmark', '--motions',
                              '--pick-place'], capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2
    assert 'choose one of' in refused.stderr


@pytest.mark.parametrize('case', ['arc-wide', 'helix-wide', 'corner-wide'])
def test_the_wide_cases_start_further_apart_with_the_held_out_start_among_them(case):
    size, noise = mf.SIZE, mf.NOISE_FRACTION * mf.SIZE
    train, held_out = mf.make_motion(*mf.CASES[case][:2], **mf.CASES[case][2])
    starts = np.array([d.positions[0] for d in train])
    spread = np.abs(starts - mf.START).max()
    assert 2.5 * mf.START_SPREAD_FRACTION * size < spread
    assert spread <= mf.WIDE_SPREAD_FRACTION * size + 6 * noise
    offset = np.linalg.norm(held_out.positions[0] - mf.START)
    assert abs(offset - mf.WIDE_SPREAD_FRACTION * size) < 6 * noise
    # Among the demonstrated starts, not beyond all of them as in the other cases.
    assert offset < np.linalg.norm(starts - mf.START, axis=1).max()
