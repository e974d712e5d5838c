"""
What a new user trips over, without DDS.

Recording checks, list/drop, the model gate, frames, speed limits fitted to the
demonstrations, diagnostics values, and the CLI's train and plot paths.
"""

import math
import os

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.cli import main as cvf_main
from cvf_ros.control.admission import ModelSlot
from cvf_ros.control.demonstration_buffer import DemonstrationBuffer
from cvf_ros.control.field_view import field_grid, ViewChange
from cvf_ros.control.frames import FrameGate
from cvf_ros.control.gate import judge, velocity_error
from cvf_ros.control.policy import Limits, NODE_DEFAULTS, PolicyController, served_limits
from cvf_ros.control.speed_limits import demonstrated_peaks, fit_limits, served_text
from cvf_ros.control.status import RateMeter, Status, WARN
from cvf_ros.control.stream_checks import stream_rejection
from cvf_ros.control.training import ModelTrainer
from cvf_ros.data.bags import DemonstrationStore, write_pose_bag
from cvf_ros.learning.demonstrations import Demonstration, rests_on_the_way
import numpy as np
import pytest

QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 60}
# The gate scores velocities. With the speed learned apart, the good fit of these curved
# demonstrations has velocity error 0.34 and the 10 times too wide kernel 0.68 (twice it);
# speed_profile 'auto' keeps the variant whose rollouts follow closer, which for the good fit is
# the one fitted to the demonstrated timing (0.55), so the two would be only 1.2 times apart.
GATE = dict(QUICK, speed_profile=True)


def xyz(demo):
    """Return (T, 3) positions (z = 0) and times of a 2-D demonstration."""
    return np.column_stack([demo.positions, np.zeros(demo.n_samples)]), demo.times


def stream(n=60, period=0.05):
    """Return a smooth recorded motion: (T,) stamps s and (T, 3) positions m."""
    t = 100.0 + period * np.arange(n)
    s = 0.5 - 0.5 * np.cos(np.pi * (t - t[0]) / (t[-1] - t[0]))
    return t, np.column_stack([0.3 * (1 - s), 0.1 * np.sin(np.pi * s), np.zeros(n)])


@pytest.fixture(scope='module')
def field():
    return ContractingVectorField(**QUICK).fit(curved_demos())


# -- recording: gaps, bursts, jumps, two publishers ---------------------------------------------

def test_a_clean_stream_passes_and_each_fault_is_named_with_the_streams_own_statistics():
    t, p = stream()
    assert stream_rejection(t, p) is None
    # Stalled 1.2 s, then the queued poses burst out 0.2 ms apart (stamped when sent).
    stalled = t.copy()
    stalled[30:] += 1.2
    assert 'a 1.25 s gap' in stream_rejection(stalled, p)
    burst = t.copy()
    burst[30:40] = burst[30] + 0.0002 * np.arange(10)
    burst[40:] = burst[40:] - burst[40] + burst[39] + 0.05
    reason = stream_rejection(burst, p)
    assert 'a burst of 10 poses 0.2 ms apart' in reason and 'median period 50 ms' in reason
    # A tracking glitch: one pose 0.2 m away.
    jumped = p.copy()
    jumped[20] += [0.2, 0.0, 0.0]
    assert 'the pose jumps 0.2' in stream_rejection(t, jumped)
    # Two publishers interleaved: every other pose from a second, offset stream.
    mixed = p.copy()
    mixed[1::2] += [0.0, 0.05, 0.0]
    assert 'two interleaved pose streams' in stream_rejection(t, mixed)
    # A 0.4 s stall in a 20 Hz stream is under the bag reader's 1 s gap: the motion passes.
    slow = t.copy()
    slow[30:] += 0.4
    assert stream_rejection(slow, p) is None


def test_a_recording_with_two_publishers_or_a_fault_is_rejected_with_its_reason_in_the_answer():
    buffer = DemonstrationBuffer(['x', 'y'])
    ok, message = buffer.start_recording(2, lambda: ['/cvf_sim', '/teleop'])
    assert not ok and '2 publishers are on pose (/cvf_sim, /teleop)' in message
    assert buffer.recording is None
    assert buffer.start_recording(1)[0]
    t, p = stream()
    for stamp, position in zip(t, p):
        buffer.recording.add(stamp, position, 'world')
    buffer.recording.note_publishers(2, lambda: ['/cvf_sim', '/teleop'])
    ok, message = buffer.stop_recording()
    assert not ok and message.startswith('recording[0] rejected: 2 publishers were on pose')
    assert len(buffer) == 0

    # Poses refused for their frame: the answer says so, not only "no valid pose".
    buffer.start_recording(1)
    for _ in range(5):
        buffer.recording.ignore("pose is in frame 'base_link', expected 'world'")
    ok, message = buffer.stop_recording()
    assert not ok and message == ('recording[0] rejected: no valid pose arrived while recording;'
                                  " ignored 5 poses: 5 x pose is in frame 'base_link', "
                                  "expected 'world'")

    buffer.start_recording(1)
    stalled = t.copy()
    stalled[30:] += 1.2
    for stamp, position in zip(stalled, p):
        buffer.recording.add(stamp, position, 'world')
    ok, message = buffer.stop_recording()
    assert not ok and 'gap in the pose stamps' in message
    assert buffer.snapshot().rejected[-1].startswith('recording[0]: a 1.25 s gap')

    # Stamps a microsecond apart (counting samples, not time) time no motion, as in bags.
    buffer.start_recording(1)
    for k, position in enumerate(p):
        buffer.recording.add(1000.0 + k * 1e-6, position, 'world')
    ok, message = buffer.stop_recording()
    span = (len(p) - 1) * 1000
    assert not ok and message.startswith(f'recording[0] rejected: poses span only {span} ns')
    assert message.endswith('(stamps that count samples, not time?): header.stamp must give '
                            'the timing of the poses')
    assert len(buffer) == 0


def test_demonstrations_are_listed_with_source_and_spread_and_dropped_by_name_or_last(tmp_path):
    store = DemonstrationStore(tmp_path / 'data')
    buffer = DemonstrationBuffer(['x', 'y'], store=store)
    demos = curved_demos(n_demos=3)
    for k, demo in enumerate(demos):
        assert buffer.accept(*xyz(demo), 'world', f'demonstrations[{k}]')[0] == k + 1
    outlier = Demonstration(demos[0].positions + [0.0, 0.5], demos[0].times)
    buffer.accept(*xyz(outlier), 'world', 'demonstrations[3]')
    listing = buffer.listing()
    assert listing.startswith("4 demonstrations held on ['x', 'y'] in frame 'world': [0] "
                              'demonstrations[0]: topic, data_dir demo_000000, 200 samples, 2 s')
    spreads = [float(part.split('spread ')[1].split(' ')[0])
               for part in listing.split('; ')]
    assert int(np.argmax(spreads)) == 3 and spreads[3] > 0.4 > max(spreads[:3])

    ok, message = buffer.drop('nothing')
    assert not ok and message.startswith("no demonstration named 'nothing'; held: ")
    ok, message = buffer.drop('demo_000001')          # by its bag in data_dir
    assert ok and message == ('dropped demonstrations[1] (topic, 200 samples over 2 s), '
                              'deleted demo_000001 from data_dir; 3 demonstrations held')
    ok, message = buffer.drop()                       # the last
    assert ok and message.startswith('dropped demonstrations[3]')
    assert sorted(os.listdir(store.directory)) == ['demo_000000', 'demo_000002']
    restarted = DemonstrationBuffer(['x', 'y'], store=store)
    restarted.load_store()
    assert [h.demo.name for h in restarted.held()] == ['demo_000000', 'demo_000002']
    assert restarted.drop('demo_000002')[0] and len(restarted) == 1


# -- the model gate -----------------------------------------------------------------------------

def test_the_gate_refuses_a_fit_much_worse_than_the_current_model_and_keeps_it(tmp_path):
    demos = curved_demos()
    good = ContractingVectorField(**GATE).fit(demos)
    assert velocity_error(good, demos) < 0.5
    # A field that points the wrong way: invalid on its own.
    backwards = ContractingVectorField(**GATE).fit(
        [Demonstration(d.positions[::-1], d.times) for d in demos])
    verdict = judge(backwards, None, demos, max_error=0.75, max_ratio=1.5)
    assert not verdict.accepted and 'above gate_max_error 0.75' in verdict.text
    # A fit with a 10 times too wide kernel: valid alone, but much worse than the current one.
    coarse = ContractingVectorField(**dict(GATE, bandwidth=3.0)).fit(demos)
    alone = judge(coarse, None, demos, max_error=0.75, max_ratio=1.5)
    assert alone.accepted and alone.text.endswith('(no current model)')
    verdict = judge(coarse, good, demos, max_error=0.75, max_ratio=1.5)
    assert not verdict.accepted and verdict.current_error == pytest.approx(
        velocity_error(good, demos))
    assert 'more than gate_max_ratio 1.5 times worse' in verdict.text
    assert judge(coarse, good, demos, max_error=0.75, max_ratio=0.0).accepted

    # Through the trainer: the refused fit is not saved, the answer has both scores.
    path = tmp_path / 'model.npz'
    buffer = DemonstrationBuffer(['x', 'y'])
    for k, demo in enumerate(demos):
        buffer.accept(*xyz(demo), 'world', f'demo[{k}]')
    trainer = ModelTrainer(buffer, str(path))
    first = trainer.retrain(GATE)
    assert first.success and 'gate: passed, velocity error' in first.message
    saved = path.read_bytes()
    answer = trainer.retrain(dict(GATE, bandwidth=3.0))
    assert not answer.success and answer.data is None
    assert answer.message.startswith('not published: gate: refused, velocity error ')
    assert 'the current model' in answer.message and 'previous model kept' in answer.message
    assert path.read_bytes() == saved and trainer.field.bandwidth_ == GATE['bandwidth']
    # The model carries what the policy needs: frame, dims, demonstrated peaks.
    model = ContractingVectorField.load(str(path))
    peaks = demonstrated_peaks(buffer.snapshot().demos)
    assert model.annotations['frame_id'] == 'world' and model.annotations['dims'] == ['x', 'y']
    assert model.annotations['peak_speed'] == pytest.approx(peaks['peak_speed'])


def test_a_cancelled_retrain_ends_at_its_next_step_and_keeps_the_model():
    buffer = DemonstrationBuffer(['x', 'y'])
    buffer.accept(*xyz(curved_demos(n_demos=1)[0]), '', 'demo')
    trainer = ModelTrainer(buffer)
    trainer.cancel()
    answer = trainer.retrain(QUICK)
    assert not answer.success and answer.message.startswith('cancelled: the node is shutting')
    assert trainer.field is None and trainer.wait_idle(0.1)


# -- speed limits, frames, goal on a model swap, start_enabled ----------------------------------

def test_the_speed_limit_follows_the_demonstrated_peak_and_low_caps_are_reported():
    t = np.linspace(0.0, 2.0, 401)
    # 0.5 m along x in 2 s, rest to rest: peak speed pi/4 * 0.5 = 0.39 m/s.
    s = 0.5 - 0.5 * np.cos(np.pi * t / 2.0)
    peaks = demonstrated_peaks([Demonstration(np.column_stack([0.5 * s, 0 * s]), t)])
    assert peaks['peak_speed'] == pytest.approx(0.25 * math.pi * 0.5, rel=1e-3)
    assert peaks['peak_accel'] == pytest.approx(0.125 * math.pi ** 2 * 0.5, rel=2e-2)
    fitted = fit_limits(peaks, speed_cap=1.0, accel_cap=1.0, margin=1.25)
    assert fitted.max_speed == pytest.approx(1.25 * peaks['peak_speed']) and not fitted.warnings
    low = fit_limits(peaks, speed_cap=0.25, accel_cap=0.2, margin=1.25)
    assert low.max_speed == 0.25 and low.max_accel == 0.2
    assert low.warnings[0].startswith('max_linear_speed 0.25 m/s is below the 0.393 m/s the '
                                      'demonstrations needed (64 % of it): motions take about '
                                      '1.6 times as long')
    assert low.warnings[1].startswith('max_linear_accel 0.2 m/s^2 is below the 0.6')
    # Below the demonstrated acceleration the field is served slower, by the square root.
    assert fitted.time_scale == 1.0
    assert low.time_scale == pytest.approx(math.sqrt(0.2 / peaks['peak_accel']), rel=1e-12)
    assert f'served at most at {low.time_scale:.2g} of its speed' in low.warnings[1]
    assert f'served at most at {low.time_scale:.3g}' in low.text
    old = fit_limits({}, speed_cap=0.3, accel_cap=1.0, margin=1.25)
    assert old.max_speed == 0.3 and 'gives no demonstrated peak' in old.text
    assert old.time_scale == 1.0
    assert fit_limits(peaks, 1.0, 1.0, margin=0.0).max_speed == 1.0


def test_the_coupled_pose_field_is_served_at_the_slower_of_its_two_time_scales():
    peaks = {'peak_speed': 0.5, 'peak_accel': 4.0, 'peak_angular_speed': 1.0,
             'peak_angular_accel': 16.0}
    params = dict(NODE_DEFAULTS, max_linear_accel=1.0, max_angular_accel=4.0)
    limits, linear, angular = served_limits(peaks, params, orientation=True)
    assert (linear.time_scale, angular.time_scale, limits.time_scale) == (0.5, 0.5, 0.5)
    limits, linear, angular = served_limits(peaks, dict(params, max_angular_accel=1.0), True)
    assert (linear.time_scale, angular.time_scale, limits.time_scale) == (0.5, 0.25, 0.25)
    # A speed cap below a demonstrated peak slows the whole pose command (position alone
    # keeps its path when clamped, and is not slowed by it).
    limits = served_limits(peaks, dict(params, max_linear_speed=0.1), True)[0]
    assert limits.time_scale == pytest.approx(0.2) and limits.max_speed == 0.1
    limits = served_limits(peaks, dict(params, max_angular_speed=0.3), True)[0]
    assert limits.time_scale == pytest.approx(0.3)
    assert served_limits(peaks, dict(params, max_linear_speed=0.1))[0].time_scale == 0.5
    # The speed limit in use, not the cap: speed_margin 0.8 limits both parts to 0.8 x peak.
    limits = served_limits(peaks, dict(params, speed_margin=0.8), True)[0]
    assert limits.time_scale == pytest.approx(0.5) and limits.max_speed == 0.4
    limits = served_limits(peaks, dict(params, speed_margin=0.8, max_linear_accel=4.0,
                                       max_angular_accel=16.0), True)[0]
    assert limits.time_scale == pytest.approx(0.8)
    # A model that gives no peaks is served at full speed.
    assert served_limits({}, params, True)[0].time_scale == 1.0
    with pytest.raises(ValueError, match='time_scale'):
        Limits(rate_hz=100.0, max_speed=1.0, max_accel=1.0, time_scale=0.0)
    limits, linear, angular = served_limits(peaks, params)
    assert angular is None and limits.time_scale == 0.5
    assert limits.max_speed == 1.25 * 0.5 and limits.rate_hz == NODE_DEFAULTS['rate_hz']


def test_inputs_must_be_in_the_models_frame_and_a_refusal_is_said_once(field):
    slot = ModelSlot(['x', 'y'])
    gate = FrameGate('')
    assert gate.check('pose', 'base_link', None) == (True, None)    # no model yet: any
    field.annotations['frame_id'] = 'world'
    model = slot.install(field, 'test')
    assert gate.check('pose', 'world', model) == (True, None)
    accepted, message = gate.check('pose', 'base_link', model)
    assert not accepted and message.startswith("ignoring every pose in frame 'base_link': "
                                               "'world' is the frame the model was trained in")
    assert gate.check('pose', 'base_link', model) == (False, None)   # said once
    assert gate.summary() == "2 poses in 'base_link' (expected 'world')"
    assert FrameGate('map').expected(model) == 'map'


def test_a_moved_goal_is_kept_or_reset_on_a_model_swap_as_chosen(field):
    moved = field.goal_ + np.array([0.05, -0.02])
    keep = ModelSlot(['x', 'y'])
    keep.move_goal(moved)               # before any model: applies to the first one
    np.testing.assert_allclose(keep.install(field, 'a').goal, moved)
    np.testing.assert_allclose(keep.install(field, 'b').goal, moved)
    reset = ModelSlot(['x', 'y'], keep_goal=False)
    reset.move_goal(moved)
    np.testing.assert_allclose(reset.install(field, 'a').goal, moved)
    np.testing.assert_allclose(reset.install(field, 'b').goal, field.goal_)
    assert reset.goal_override is None


def test_start_enabled_false_commands_zero_until_enabled(field):
    slot = ModelSlot(['x', 'y'])
    slot.install(field, 'test')
    controller = PolicyController(slot, Limits(100.0, 10.0, 1000.0), enabled=False)
    x = field.goal_ + np.array([0.5, 0.3])
    assert not controller.command(x, 0.0, 0.0).any() and controller.state == 'disabled'
    controller.set_enabled(True)
    assert controller.command(x, 0.01, 0.01).any() and controller.state == 'commanding'


# -- diagnostics, markers -----------------------------------------------------------------------

def test_rates_ages_and_status_levels():
    meter = RateMeter()
    assert math.isnan(meter.rate(0.0)) and math.isinf(meter.age(0.0))
    for k in range(50):
        meter.tick(0.01 * k)
    assert meter.rate(0.5) == pytest.approx(100.0) and meter.age(0.5) == pytest.approx(0.01)
    status = Status('n')
    assert status.finish('fine').message == 'fine' and status.level == 0
    status = Status('n')
    status.problem(WARN, 'no model')
    assert status.finish('fine').message == 'no model' and status.level == WARN


def test_the_field_view_is_redrawn_only_on_change(field):
    slot = ModelSlot(['x', 'y'])
    model = slot.install(field, 'test')
    points, velocities, spacing = field_grid(model.field, model.goal + 0.1)
    assert points.shape == (25, 2) and np.isfinite(velocities).all()
    np.testing.assert_allclose(velocities, field(points))
    view = ViewChange()
    assert view.due(model, model.goal)
    along = np.array([spacing, 0.0])
    assert not view.due(model, model.goal + 0.4 * along)
    assert view.due(model, model.goal + 0.6 * along)
    assert view.due(slot.move_goal(model.goal + 0.01), model.goal + 0.6 * along)


# -- the CLI ------------------------------------------------------------------------------------

def test_cvf_train_refuses_dims_that_drop_motion_and_records_the_bags_frame(tmp_path, capsys):
    demos = curved_demos(n_dims=3, n_demos=2, scale=0.2)
    bag = write_pose_bag(tmp_path / 'poses', '/ee_pose', demos, dims=('x', 'y', 'z'),
                         frame_id='base')
    out = str(tmp_path / 'model.npz')
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--dims', 'x,y',
                     '--out', out] + ['--kernel', 'curl_free', '--n-features', '60',
                                      '--bandwidth', '0.3', '--regularization', '1e-4',
                                      '--n-contraction-points', '60']) == 2
    assert 'which is not in dims' in capsys.readouterr().err and not os.path.exists(out)
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--frame-id', 'world',
                     '--out', out]) == 2
    assert "--frame-id 'world', but the bags are in frame 'base'" in capsys.readouterr().err
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--out', out,
                     '--kernel', 'curl_free', '--n-features', '60', '--bandwidth', '0.3',
                     '--regularization', '1e-4', '--n-contraction-points', '60']) == 0
    model = ContractingVectorField.load(out)
    assert model.annotations['frame_id'] == 'base' and model.n_dims_ == 3
    assert model.annotations['peak_speed'] > 0.0
    # It says how the policy will serve the model at its default limits.
    scale = served_limits(model.annotations)[0].time_scale
    said = capsys.readouterr().err
    assert f"at the policy's default limits {served_text(scale)}" in said, said
    assert served_text(1.0) == 'the field is served at full speed'
    assert served_text(0.5) == ('the field is served at 0.5 of its speed: the same path, '
                                'about 2 times as long')

    figure = str(tmp_path / 'field.png')
    assert cvf_main(['plot', out, '--bag', str(bag), '--topic', '/ee_pose',
                     '--out', figure]) == 0
    from PIL import Image
    width, height = Image.open(figure).size
    assert width > 3 * height     # the 3-D view and three projections side by side


def still(point: np.ndarray, seconds: float, rate: float = 100.0) -> np.ndarray:
    return np.repeat(point[None], int(seconds * rate), axis=0)


def test_a_recording_that_stands_still_on_its_way_is_pointed_out(tmp_path, capsys):
    # Two demonstrations recorded in one go: the arm rests, is moved back to the next start
    # (in 1 s), rests again, and shows the second one. Nothing in the stamps separates them.
    first, second = curved_demos(n_dims=3, n_demos=2, scale=0.2, n_samples=200)
    back = np.linspace(first.positions[-1], second.positions[0], 100)
    positions = np.vstack([first.positions, still(first.positions[-1], 1.5), back,
                           still(second.positions[0], 1.5), second.positions])
    stream = Demonstration(positions, np.arange(len(positions)) / 100.0, name='stream')
    assert len(rests_on_the_way(stream)) == 2
    # Resting before and after the motion is not on its way.
    alone = np.vstack([still(first.positions[0], 2.0), first.positions,
                       still(first.positions[-1], 2.0)])
    assert rests_on_the_way(Demonstration(alone, np.arange(len(alone)) / 100.0)) == []
    bag = write_pose_bag(tmp_path / 'session', '/ee_pose', [stream], dims=('x', 'y', 'z'))
    out = str(tmp_path / 'model.npz')
    options = [f'--{k.replace("_", "-")}={v}' for k, v in QUICK.items()]
    assert cvf_main(['train', '--bag', str(bag), '--topic', '/ee_pose', '--out', out]
                    + options) == 0
    assert 'stands still on its way 2 times for 1 s or more' in capsys.readouterr().err
    warnings = []
    buffer = DemonstrationBuffer(['x', 'y', 'z'], warn=warnings.append)
    buffer.accept(stream.positions, stream.times, '', 'recording 1', persist=False)
    assert len(buffer) == 1 and any('recording 1 stands still' in w for w in warnings)
    buffer.accept(first.positions, first.times, '', 'recording 2', persist=False)
    assert not any('recording 2' in w for w in warnings)
    # With the sensor's noise (0.5 mm) the stops are still found; a final rest that drifts
    # 1.5 % of the motion's extent over 6 s is not on its way.
    noisy = positions + np.random.default_rng(0).normal(0.0, 5e-4, positions.shape)
    assert len(rests_on_the_way(Demonstration(noisy, stream.times))) == 2
    drift = first.positions[-1] + np.linspace(0.0, 0.015 * np.ptp(first.positions, axis=0)[0],
                                              600)[:, None] * np.eye(3)[0]
    drifting = np.vstack([first.positions, drift])
    assert rests_on_the_way(Demonstration(drifting, np.arange(len(drifting)) / 100.0)) == []
