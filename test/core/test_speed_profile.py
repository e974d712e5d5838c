"""The speed along the path learned apart from it: retiming, the profile s(x), f = s g."""

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField, Demonstration
from cvf_ros.evaluation.pick_place import make_variant, minimum_jerk
from cvf_ros.learning.fast_eval import FieldEvaluator
from cvf_ros.learning.model_file import decode, encode
from cvf_ros.learning.speed_profile import (ACROSS, BANDWIDTH, MIN_RATIO, path_tangents,
                                            retime, servable_timing, SpeedProfile, thin,
                                            without_rest)
import numpy as np
import pytest


def from_rest(pause: float = 0.0, n: int = 400) -> Demonstration:
    t = np.linspace(0.0, 2.0 + pause, n)
    s = minimum_jerk(np.clip((t - pause) / 2.0, 0.0, 1.0))
    positions = np.stack([np.cos(np.pi * s), np.sin(np.pi * s)], axis=1)
    return Demonstration(positions, t)


def segment_speeds(demo: Demonstration) -> np.ndarray:
    steps = np.linalg.norm(np.diff(demo.positions, axis=0), axis=1)
    return steps / np.diff(demo.times)


def test_retimed_speed_never_increases_and_the_path_is_kept():
    demo = from_rest()
    new, centres, ratios = retime(demo, decay_rate=0.0)
    speed = segment_speeds(new)
    # The retimed demonstration starts at its peak speed and only slows down (to the
    # interpolation's resolution), along the same curve: every point is on the unit circle.
    assert speed[0] > 0.9 * speed.max()
    assert np.all(np.diff(speed) <= 5e-3 * speed.max())
    np.testing.assert_allclose(np.linalg.norm(new.positions, axis=1), 1.0, atol=2e-3)
    assert new.duration < demo.duration
    assert np.all((ratios >= MIN_RATIO) & (ratios <= 1.0))
    assert ratios[0] == pytest.approx(MIN_RATIO) and ratios[-1] == pytest.approx(1.0)


def test_a_decay_rate_makes_the_retimed_speed_decay_at_least_that_fast():
    new, _, _ = retime(from_rest(), decay_rate=0.5)
    speed = segment_speeds(new)
    mid = slice(5, len(speed) // 3)       # the part the envelope raised
    rate = -np.diff(np.log(speed[mid])) / np.diff(new.times[mid])
    assert np.median(rate) >= 0.45


def test_a_pause_collapses_and_is_trimmed_for_scoring():
    demo = from_rest(pause=1.0)
    points, _ = thin(demo.positions, demo.times, 0.01)
    assert np.sum(np.linalg.norm(points - demo.positions[0], axis=1) < 1e-9) == 1
    trimmed = without_rest(demo)
    assert trimmed.times[0] > 0.9                      # the second of rest is gone
    assert trimmed.n_samples < demo.n_samples
    # Without a pause only the samples that stay within the thinning spacing of the start go.
    plain = from_rest()
    kept = without_rest(plain)
    assert np.linalg.norm(kept.positions[0] - plain.positions[0]) < 0.005 * np.pi
    assert kept.times[0] < 0.25


def paused_on_the_way(pause: float, n_per_second: int = 200) -> Demonstration:
    """Return the half circle of ``from_rest``, stopped ``pause`` s half-way (held there)."""
    t = np.arange(0.0, 2.0 + pause + 1e-9, 1.0 / n_per_second)
    u = np.where(t < 1.0, t, np.where(t < 1.0 + pause, 1.0, t - pause)) / 2.0
    s = minimum_jerk(np.clip(u, 0.0, 1.0))
    return Demonstration(np.stack([np.cos(np.pi * s), np.sin(np.pi * s)], axis=1), t)


def test_a_pause_on_the_way_is_sped_up_and_the_rest_kept():
    plain, paused = paused_on_the_way(0.0), paused_on_the_way(1.5)
    served = servable_timing(paused, decay_rate=0.05)
    # The stop takes at most what the slowest served speed takes over one thinned segment.
    assert served.duration < plain.duration + 0.2
    assert not np.any(served.times[:-1] >= served.times[1:])
    # Same path; before the pause the very same samples.
    np.testing.assert_allclose(np.linalg.norm(served.positions, axis=1), 1.0, atol=1e-3)
    before = paused.times < 0.9
    np.testing.assert_array_equal(served.positions[:before.sum()], paused.positions[before])
    np.testing.assert_array_equal(served.times[:before.sum()], paused.times[before])
    # No sample is left standing still at the pause: every speed is at least the slowest the
    # served field has there (a tenth of the speed around it).
    speed = segment_speeds(served)
    around = segment_speeds(plain)[len(plain.times) // 2 - 20:len(plain.times) // 2 + 20]
    middle = (served.times[1:] > 0.8) & (served.times[1:] < 1.4)
    assert speed[middle].min() > 0.9 * MIN_RATIO * around.min()
    assert segment_speeds(paused).min() < 1e-12
    # However long the pause, the same timing follows from it.
    longer = servable_timing(paused_on_the_way(3.0), decay_rate=0.05)
    assert longer.duration == pytest.approx(served.duration, abs=0.02)
    # Measured velocities are kept where the samples are, and sped up where they are not.
    measured = Demonstration(paused.positions, paused.times, paused.velocity_estimate())
    kept = servable_timing(measured, decay_rate=0.05)
    assert kept.velocities.shape == kept.positions.shape
    np.testing.assert_array_equal(kept.velocities[:before.sum()], measured.velocities[before])
    assert np.linalg.norm(kept.velocities, axis=1)[(kept.times > 0.8) & (kept.times < 1.4)].min() \
        > 0.9 * MIN_RATIO * around.min()
    # Stamps that come in bursts (a median period near zero) add no samples.
    bursts = paused.times + np.tile([0.0, -0.004, -0.008], len(paused.times))[:len(paused.times)]
    bursts[0] = 0.0
    burst = Demonstration(paused.positions, np.maximum.accumulate(bursts + 1e-6 * np.arange(
        len(bursts))))
    assert servable_timing(burst, decay_rate=0.05).n_samples <= burst.n_samples
    # A demonstration without a pause, or with one before it moves, is left as it is.
    assert servable_timing(plain, decay_rate=0.05) is plain
    resting = from_rest(pause=1.0)
    assert servable_timing(resting, decay_rate=0.05) is resting


def test_a_pause_on_the_way_does_not_change_the_fit():
    # One fixed candidate, the speed learned apart: the paused demonstrations give the field
    # the unpaused ones give (the pause only slows its speed near the stop a little).
    kwargs = {'kernel': 'gaussian_separable', 'bandwidth': 0.3, 'regularization': 1e-3,
              'speed_profile': True, 'n_contraction_points': 60, 'seed': 0}
    demos = [paused_on_the_way(p) for p in (0.0, 0.0)]
    demos[1] = Demonstration(demos[1].positions * 1.05, demos[1].times)
    paused = [paused_on_the_way(p) for p in (1.0, 2.0)]
    paused[1] = Demonstration(paused[1].positions * 1.05, paused[1].times)
    plain = ContractingVectorField(**kwargs).fit(demos)
    other = ContractingVectorField(**kwargs).fit(paused)
    assert other.fit_report_['fit_error'] < 1.2 * plain.fit_report_['fit_error'] + 0.02
    x = np.array([[0.9, 0.3], [0.0, 1.0], [-0.7, 0.6]])
    np.testing.assert_allclose(other.path_field(x), plain.path_field(x),
                               atol=0.1 * np.abs(plain.path_field(x)).max())


def test_profile_is_bounded_smooth_and_one_far_away():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(50, 2))
    ratios = rng.uniform(MIN_RATIO, 1.0, 50)
    profile = SpeedProfile.from_samples(centres, ratios)
    x = rng.normal(scale=2.0, size=(200, 2))
    s = profile(x)
    assert np.all((s >= ratios.min() - 1e-12) & (s <= 1.0 + 1e-12))
    assert profile(np.array([[50.0, 50.0]]))[0] == pytest.approx(1.0)
    eps = 1e-6
    numeric = np.stack([(profile(x + eps * e) - profile(x - eps * e)) / (2 * eps)
                        for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(profile.gradient(x), numeric, atol=1e-6)


def crossing_time(profile: SpeedProfile, path: np.ndarray) -> float:
    """Time to run along ``path`` (K, n) at speed s(x) times a unit path speed."""
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    middle = 0.5 * (path[1:] + path[:-1])
    return float(np.sum(steps / profile(middle)))


def test_averaging_slowness_keeps_the_demonstrated_crossing_time():
    # A straight path at unit path-field speed whose demonstration crawls (ratio 0.1) over a
    # stretch as short as the kernel is wide: the time it took is the integral of 1 / r.
    line = np.linspace(0.0, 2.0, 201)
    centres = np.stack([line, np.zeros_like(line)], axis=1)
    ratios = np.where(np.abs(line - 1.0) < 0.04, 0.1, 1.0)
    demonstrated = float(np.sum(np.diff(line) / (0.5 * (ratios[1:] + ratios[:-1]))))
    path = np.stack([np.linspace(0.0, 2.0, 4001), np.zeros(4001)], axis=1)
    slowness = crossing_time(SpeedProfile(centres, ratios, 0.08), path)
    speed = crossing_time(SpeedProfile(centres, ratios, 0.08, slowness=False), path)
    # Averaging the ratios spreads the crawl into its fast neighbours and crosses it in a
    # fraction of the time; averaging slowness conserves it to the kernel's edge effects.
    assert abs(slowness - demonstrated) < 0.05 * demonstrated
    assert speed < demonstrated - 0.4


def test_profile_files_keep_the_mean_they_were_fitted_with():
    rng = np.random.default_rng(2)
    centres = rng.normal(size=(30, 2))
    ratios = rng.uniform(MIN_RATIO, 1.0, 30)
    x = rng.normal(size=(40, 2))
    tangents = path_tangents(centres)
    for slowness, tangent in ((True, None), (False, None), (True, tangents)):
        profile = SpeedProfile(centres, ratios, 0.3, slowness=slowness, tangents=tangent,
                               across=0.7)
        again = SpeedProfile.from_arrays(profile.to_arrays(), 2)
        np.testing.assert_array_equal(again(x), profile(x))
        eps = 1e-6
        numeric = np.stack([(profile(x + eps * e) - profile(x - eps * e)) / (2 * eps)
                            for e in np.eye(2)], axis=1)
        np.testing.assert_allclose(profile.gradient(x), numeric, atol=1e-6)
    # A file from before the slowness was averaged has no 'speed_slowness': the ratios' mean.
    old = {k: v for k, v in SpeedProfile(centres, ratios, 0.3).to_arrays().items()
           if k != 'speed_slowness'}
    legacy = SpeedProfile.from_arrays(old, 2)
    assert not legacy.slowness
    np.testing.assert_array_equal(legacy(x), SpeedProfile(centres, ratios, 0.3, False)(x))
    assert not np.allclose(legacy(x), SpeedProfile(centres, ratios, 0.3)(x))


def test_the_profile_varies_along_the_path_and_hardly_across_it():
    # A slow start (ratio 0.1) on a straight path, then the path speed.
    line = np.linspace(0.0, 1.0, 101)
    centres = np.stack([line, np.zeros_like(line)], axis=1)
    ratios = np.where(line < 0.1, 0.1, 1.0)
    profile = SpeedProfile.from_samples(centres, ratios, path_tangents(centres))
    # Beside the start and ahead past the slow part, both 2.5-3.75 kernel widths along the path
    # (BANDWIDTH) away, but beside within 2.25 widths across it (ACROSS).
    start, beside, ahead = np.array([[0.0, 0.0], [0.0, 3.75 * BANDWIDTH],
                                     [0.1 + 2.5 * BANDWIDTH, 0.0]])
    assert 3.75 * BANDWIDTH <= 2.25 * ACROSS
    s = profile(np.array([start, beside, ahead]))
    # A start beside the demonstrated one leaves nearly as slowly; ahead is past the slow part
    # (the isotropic kernel, as wide as along the path, leaves beside faster).
    assert s[1] < 2.0 * s[0] and s[0] < 0.2
    assert s[2] > 0.9
    isotropic = SpeedProfile.from_samples(centres, ratios)
    assert isotropic(beside[None])[0] > 1.5 * s[1]
    # The fast evaluator's kernel is the same.
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-4, n_features=80,
                                   n_contraction_points=60).fit(curved_demos())
    assert field.speed_profile_.tangents is not None
    x = np.random.default_rng(3).normal(scale=0.5, size=(25, 2))
    fast = FieldEvaluator(field, threads=1)
    np.testing.assert_allclose(fast(x), field(x), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast(x[0]), field(x[0]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize('arrays', [
    {'speed_centres': np.zeros((2, 3)), 'speed_ratios': np.ones(2),
     'speed_bandwidth': np.ones(1)},                       # wrong dimension
    {'speed_centres': np.zeros((2, 2)), 'speed_ratios': np.array([0.5, 1.5]),
     'speed_bandwidth': np.ones(1)},                       # ratio above 1
    {'speed_centres': np.zeros((2, 2)), 'speed_ratios': np.array([0.5, 0.5]),
     'speed_bandwidth': np.array([0.0])},                  # no width
    {'speed_centres': np.zeros((2, 2)), 'speed_ratios': np.array([0.5, 0.5]),
     'speed_bandwidth': np.ones(1), 'speed_slowness': np.array([2])},   # unknown mean
    {'speed_centres': np.zeros((2, 2)), 'speed_ratios': np.array([0.5, 0.5]),
     'speed_bandwidth': np.ones(1), 'speed_tangents': np.ones((2, 2)),
     'speed_across': np.ones(1)},                          # tangents not unit
    {'speed_centres': np.zeros((2, 2)), 'speed_ratios': np.array([0.5, 0.5]),
     'speed_bandwidth': np.ones(1), 'speed_tangents': np.eye(2),
     'speed_across': np.array([-1.0])},                    # no width across
])
def test_bad_profile_arrays_are_refused(arrays):
    with pytest.raises(ValueError, match='speed profile'):
        SpeedProfile.from_arrays(arrays, 2)


def test_field_is_the_path_field_times_the_profile_and_old_files_have_none():
    field = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-4, n_features=80,
                                   n_contraction_points=60).fit(curved_demos())
    assert not field.speed_profile_.is_identity
    x = np.random.default_rng(1).normal(scale=0.5, size=(20, 2))
    np.testing.assert_allclose(field(x), field.speed_ratio(x)[:, None] * field.path_field(x))
    eps = 1e-6
    numeric = np.stack([(field(x + eps * e) - field(x - eps * e)) / (2 * eps)
                        for e in np.eye(2)], axis=2)
    np.testing.assert_allclose(field.jacobian(x), numeric, atol=1e-5)
    again = ContractingVectorField.from_bytes(field.to_bytes())
    np.testing.assert_array_equal(again(x), field(x))
    # A file written before the speed profile (no such arrays) loads with s = 1.
    arrays, meta = decode(field.to_bytes())
    old = {k: v for k, v in arrays.items() if not k.startswith('speed_')}
    legacy = ContractingVectorField.from_bytes(encode(old, meta))
    assert legacy.speed_profile_.is_identity
    np.testing.assert_allclose(legacy(x), field.path_field(x))


def test_without_the_profile_the_field_is_fitted_to_the_demonstrated_timing():
    demos = curved_demos()
    plain = ContractingVectorField(kernel='gaussian_separable', bandwidth=0.3,
                                   regularization=1e-4, n_features=80, n_contraction_points=60,
                                   speed_profile=False).fit(demos)
    assert plain.speed_profile_.is_identity
    x = demos[0].positions[::25]
    np.testing.assert_array_equal(plain(x), plain.path_field(x))


def test_pick_place_generator_starts_and_ends_at_rest_and_holds_one_out():
    train, held_out = make_variant('lift', seed=0)
    assert len(train) == 4
    for demo in train + [held_out]:
        # Speeds over 0.1 s (10 samples), above the 0.5 mm noise: from rest, to rest.
        step = np.linalg.norm(demo.positions[10:] - demo.positions[:-10], axis=1)
        speed = step / (demo.times[10:] - demo.times[:-10])
        assert speed[0] < 0.1 * speed.max() and speed[-1] < 0.1 * speed.max()
        assert 2.5 <= demo.duration <= 4.0
    starts = np.array([d.positions[0] for d in train])
    assert np.linalg.norm(held_out.positions[0] - starts.mean(axis=0)) > 0.03
