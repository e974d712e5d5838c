"""The control layer without DDS: limiter, hybrid closed loop, policy ticks, their threads."""

import copy
import math
import sys
import threading

from core_helpers import curved_demos
from cvf_ros import ContractingVectorField
from cvf_ros.control.admission import admit, ModelSlot
from cvf_ros.control.closed_loop import HybridLoop, Mode
from cvf_ros.control.limiter import clamp, ramp, VelocityLimiter
from cvf_ros.control.pacing import TickSlices
from cvf_ros.control.policy import (Limits, NODE_DEFAULTS, PolicyController,
                                    served_limits, simulate)
import numpy as np
import pytest

QUICK = {'kernel': 'curl_free', 'bandwidth': 0.3, 'regularization': 1e-4, 'n_features': 60,
         'n_contraction_points': 60}


@pytest.fixture(scope='module')
def field():
    return ContractingVectorField(**QUICK).fit(curved_demos())


def far_point(field):
    """Return a state (2,) well outside the certified region."""
    x = field.goal_ + np.array([6.0, -5.0]) * field.length_scale_
    assert not field.global_field().inside(x, grow=True)
    return x


def in_the_margin(g):
    """Return a state (2,) outside the region but inside the region grown by its spacing."""
    rng = np.random.default_rng(0)
    centres = g.region.centres * g.field.length_scale_ + g.field.goal_
    radii = g.region.radii * g.field.length_scale_
    step = g.region.spacing * g.field.length_scale_
    for _ in range(2000):
        i = rng.integers(len(radii))
        direction = rng.standard_normal(2)
        x = centres[i] + (radii[i] + 0.5 * step) * direction / np.linalg.norm(direction)
        if not g.inside(x) and g.inside(x, grow=True):
            return x
    pytest.fail('no state between the region and the grown region')


# -- limiter ------------------------------------------------------------------------------------

def test_clamp_keeps_the_direction_and_leaves_slow_velocities_alone():
    np.testing.assert_allclose(clamp(np.array([3.0, 4.0]), 1.0), [0.6, 0.8])
    slow = np.array([0.1, -0.2])
    assert clamp(slow, 1.0) is slow


def test_ramp_changes_by_at_most_the_step_and_reaches_the_target():
    command = np.zeros(2)
    target = np.array([1.0, 0.0])
    command = ramp(command, target, 0.25)
    np.testing.assert_allclose(command, [0.25, 0.0])
    for _ in range(3):
        command = ramp(command, target, 0.25)
    np.testing.assert_allclose(command, target)
    np.testing.assert_allclose(ramp(command, None, 0.4), [0.6, 0.0])   # None: towards zero
    np.testing.assert_allclose(ramp(np.array([0.1, 0.0]), None, 0.4), [0.0, 0.0])


def test_limiter_clamps_the_target_and_wins_when_the_speed_limit_drops():
    limiter = VelocityLimiter(2)
    for _ in range(100):
        command = limiter.step(np.array([10.0, 10.0]), max_speed=1.0, max_change=0.1)
        assert math.hypot(*command) <= 1.0 + 1e-12
    np.testing.assert_allclose(command, [math.sqrt(0.5)] * 2)
    # A lower limit at run time applies at once, not after a ramp.
    command = limiter.step(np.array([10.0, 10.0]), max_speed=0.5, max_change=0.1)
    assert math.hypot(*command) == pytest.approx(0.5)
    np.testing.assert_array_equal(limiter.command, command)


# -- the hybrid closed loop ---------------------------------------------------------------------

def test_trust_time_then_the_mode_of_the_state(field):
    g = field.global_field()
    loop = HybridLoop(field, g)
    x = far_point(field)
    assert loop.trust_seconds == pytest.approx(field.trust_time * field.time_scale_)
    assert loop.trust_seconds > 0
    assert loop.state is None
    np.testing.assert_array_equal(loop.velocity(x, 10.0), field(x))        # the start
    assert loop.state.start == 10.0 and loop.state.mode is Mode.TRUSTED
    assert loop.mode(x, 10.0 + loop.trust_seconds) is Mode.TRUSTED         # inclusive
    t = 10.0 + loop.trust_seconds + 1e-6
    np.testing.assert_array_equal(loop.velocity(x, t), g.corrected(x))
    assert loop.state.mode is Mode.CORRECTED
    assert loop.mode(field.goal_, t) is Mode.LEARNED                       # in the region


def test_learned_mode_is_kept_in_the_grown_region_only(field):
    g = field.global_field()
    loop = HybridLoop(field, g)
    margin = in_the_margin(g)
    assert loop.next_mode(Mode.LEARNED, margin) is Mode.LEARNED
    assert loop.next_mode(Mode.CORRECTED, margin) is Mode.CORRECTED
    assert loop.next_mode(Mode.TRUSTED, margin) is Mode.CORRECTED
    after = loop.trust_seconds + 1.0
    loop.mode(field.goal_, 0.0)
    assert loop.mode(field.goal_, after) is Mode.LEARNED
    assert loop.mode(margin, after) is Mode.LEARNED
    assert loop.mode(far_point(field), after) is Mode.CORRECTED
    assert loop.mode(margin, after) is Mode.CORRECTED
    # The event form says the same: each boundary falls through 0 where the mode changes.
    assert loop.boundary(Mode.LEARNED)(margin) > 0 > loop.boundary(Mode.LEARNED)(far_point(field))
    assert loop.boundary(Mode.CORRECTED)(margin) > 0 > loop.boundary(Mode.CORRECTED)(field.goal_)
    assert loop.boundary(Mode.TRUSTED) is None
    assert loop.across(Mode.CORRECTED) is Mode.LEARNED
    assert loop.across(Mode.LEARNED) is Mode.CORRECTED


def test_reset_starts_the_trust_time_again(field):
    loop = HybridLoop(field, field.global_field())
    x = far_point(field)
    loop.mode(x, 0.0)
    assert loop.mode(x, 2 * loop.trust_seconds) is Mode.CORRECTED
    loop.reset()
    assert loop.state is None
    assert loop.mode(x, 3 * loop.trust_seconds) is Mode.TRUSTED
    assert loop.state.start == 3 * loop.trust_seconds


def test_without_a_global_field_the_loop_is_the_learned_field(field):
    loop = HybridLoop(field)
    x = far_point(field)
    for t in (0.0, 1e6):
        assert loop.mode(x, t) is Mode.LEARNED
        np.testing.assert_array_equal(loop.velocity(x, t), field(x))
    assert loop.boundary(Mode.LEARNED) is None and loop.trust_seconds == 0.0


def test_rollout_steps_a_copy_of_the_state_machine(field):
    loop = HybridLoop(field, field.global_field())
    x = far_point(field)
    points = loop.rollout(x, 0.0, 30 * field.time_scale_, 600, field.goal_,
                          1e-3 * field.length_scale_)
    assert loop.state is None                      # the running loop was not touched
    np.testing.assert_array_equal(points[0], x)
    assert np.linalg.norm(points[-1] - field.goal_) < 1e-2 * field.length_scale_
    # Until the trust time is over the rollout is the learned field's (midpoint rule).
    dt = 30 * field.time_scale_ / 600
    expected = x + dt * field(x + 0.5 * dt * field(x))
    np.testing.assert_allclose(points[1], expected, rtol=1e-12)


def test_rollout_calls_between_after_each_step_and_its_points_do_not_depend_on_it(field):
    loop = HybridLoop(field, field.global_field())
    x, calls = far_point(field), []
    args = (x, 0.0, 30 * field.time_scale_, 200, field.goal_, 1e-3 * field.length_scale_)
    paced = loop.rollout(*args, between=lambda: calls.append(1))
    np.testing.assert_array_equal(paced, loop.rollout(*args))
    assert len(paced) - 2 <= len(calls) <= len(paced) - 1


def test_a_slower_served_loop_scales_its_fields_and_its_clock_alike(field):
    loop = HybridLoop(field, field.global_field())
    x, c = far_point(field), 0.4
    np.testing.assert_allclose(loop.velocity(x, 0.0, c), c * field(x), rtol=1e-15)
    # The trust time lasts 1 / c as long on the caller's clock.
    assert loop.mode(x, 0.99 * loop.trust_seconds / c, c) is Mode.TRUSTED
    assert loop.mode(x, 1.01 * loop.trust_seconds / c, c) is Mode.CORRECTED
    np.testing.assert_allclose(loop.velocity(x, 2.0 * loop.trust_seconds / c, c),
                               c * loop.global_field.corrected(x), rtol=1e-15)
    # The rollout 1 / c as long at c is the rollout at full speed: the same points.
    loop.reset()
    horizon, tolerance = 30 * field.time_scale_, 1e-3 * field.length_scale_
    full = loop.rollout(x, 5.0, horizon, 300, field.goal_, tolerance)
    slow = loop.rollout(x, 5.0, horizon / c, 300, field.goal_, tolerance, scale=c)
    np.testing.assert_allclose(slow, full, rtol=0.0, atol=1e-12 * field.length_scale_)


def test_tick_slices_run_within_a_slice_then_wait_for_the_next_tick():
    now = [0.0]
    slices = TickSlices(slice_s=1.0, timeout=30.0, clock=lambda: now[0])
    slices.start()
    now[0] = 0.5
    slices()                          # within the slice: returns at once, no tick needed
    now[0] = 1.5                      # the slice is spent: wait for the end of a tick
    released = threading.Event()
    worker = threading.Thread(target=lambda: (slices(), released.set()))
    worker.start()
    assert not released.wait(0.3)     # blocked while no tick has ended
    slices.tick_done()
    assert released.wait(30.0)
    worker.join()
    now[0] = 2.0
    slices()                          # a new slice began when it went on


def test_concurrent_resets_while_ticking_never_raise(field):
    # The policy's executor thread resets (enable, stale pose) while the command thread
    # ticks; with a short trust time the ticks cross the trust boundary all the time.
    loop = HybridLoop(field, field.global_field(trust_time=0.01))
    x = far_point(field)
    step = loop.trust_seconds / 3
    stop = threading.Event()
    errors = []

    def resetter():
        while not stop.is_set():
            loop.reset()

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)         # switch threads as often as the interpreter can
    thread = threading.Thread(target=resetter)
    thread.start()
    try:
        for k in range(5000):
            try:
                velocity = loop.velocity(x, k * step)
                assert velocity.shape == (2,) and np.isfinite(velocity).all()
            except Exception as error:   # what the old check-then-use raised
                errors.append(error)
                break
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    assert not errors, errors
    loop.reset()
    assert loop.state is None and loop.mode(x, 0.0) is Mode.TRUSTED


def test_a_reset_in_the_middle_of_a_tick_is_not_lost(field):
    # The executor thread may run at any point of a tick; here it runs while the field is
    # evaluated, after the tick has read and stored the loop's state.
    loop = None

    def field_and_a_reset(x):
        loop.reset()
        return field(x)

    loop = HybridLoop(field_and_a_reset, field.global_field())
    x = far_point(field)
    late = 5 * loop.trust_seconds
    loop.velocity(x, 0.0)
    assert loop.state is None
    loop.velocity(x, late)
    assert loop.state is None
    assert loop.mode(x, late) is Mode.TRUSTED and loop.state.start == late


# -- one policy tick ----------------------------------------------------------------------------

def controller_for(field, **limits):
    models = ModelSlot(['x', 'y'])
    models.install(field, 'test')
    settings = {'rate_hz': 100.0, 'max_speed': 0.5 * field.length_scale_ / field.time_scale_,
                'max_accel': 5.0 * field.length_scale_ / field.time_scale_ ** 2,
                'pose_timeout': 0.2, 'goal_tolerance': 1e-3 * field.length_scale_}
    settings.update(limits)
    return PolicyController(models, Limits(**settings))


def test_a_model_swapped_in_is_commanded_with_its_own_limits_from_its_first_tick(field):
    # The node fits the limits to a new model after swapping it in; meanwhile the command loop
    # ticks. Demonstrated faster than the arm may accelerate, the new model is served slower.
    params = dict(NODE_DEFAULTS, rate_hz=100.0)
    fitted = []

    def limits_for(model):
        fitted.append(model.source)
        return served_limits(model.base.annotations, params)[0]

    calm, brisk = copy.copy(field), copy.copy(field)
    calm.annotations = {'peak_speed': 0.1, 'peak_accel': 0.1}
    brisk.annotations = {'peak_speed': 0.1, 'peak_accel': 4.0 * params['max_linear_accel']}
    models = ModelSlot(['x', 'y'])
    models.install(calm, 'calm')
    controller = PolicyController(models, served_limits(calm.annotations, params)[0],
                                  limits_for=limits_for)
    assert controller.limits.time_scale == 1.0
    x = far_point(field)
    controller.command(x, 0.0, 0.0)
    assert fitted == []                  # the limits set were fitted for this model
    models.install(brisk, 'brisk')       # not fitted by the caller yet
    controller.command(x, 0.0, 0.01)
    expected = served_limits(brisk.annotations, params)[0]
    assert controller.limits == expected and expected.time_scale < 0.6
    controller.command(x, 0.0, 0.02)
    assert fitted == ['brisk']           # once per model
    # The caller's own fit for the model in use is kept; without limits_for, any model
    # is commanded with the limits set.
    controller.set_limits(served_limits(calm.annotations, params)[0], models.current)
    controller.command(x, 0.0, 0.03)
    assert controller.limits.time_scale == 1.0 and fitted == ['brisk']
    plain = PolicyController(models, served_limits(calm.annotations, params)[0])
    models.install(brisk, 'brisk again')
    plain.command(x, 0.0, 0.0)
    assert plain.limits.time_scale == 1.0


def test_no_model_no_pose_stale_pose_or_disabled_ramp_to_zero(field):
    controller = controller_for(field)
    x = far_point(field)
    limits = controller.limits
    for _ in range(50):
        command = controller.command(x, 0.0, 0.0)
    assert math.hypot(*command) == pytest.approx(limits.max_speed)
    previous = command
    for case in ('stale', 'no pose', 'disabled'):
        controller.set_enabled(case != 'disabled')
        for _ in range(3):
            if case == 'stale':
                command = controller.command(x, 0.0, 1.0)
            elif case == 'no pose':
                command = controller.command(None, None, 1.0)
            else:
                command = controller.command(x, 1.0, 1.0)
            assert math.hypot(*(command - previous)) <= limits.max_change * (1 + 1e-9)
            assert math.hypot(*command) < math.hypot(*previous)
            previous = command
        assert controller.models.current.loop.state is None    # the next command restarts
    controller.set_enabled(True)
    controller.models.current = None
    for _ in range(100):
        command = controller.command(x, 1.0, 1.0)
    np.testing.assert_array_equal(command, np.zeros(2))


def test_at_the_goal_the_command_ramps_to_zero(field):
    controller = controller_for(field)
    near = field.goal_ + 0.5 * controller.limits.goal_tolerance
    for _ in range(50):
        moving = controller.command(far_point(field), 0.0, 0.0)
    first = controller.command(near, 0.0, 0.0)
    assert 0 < math.hypot(*first) < math.hypot(*moving)
    for _ in range(1000):
        command = controller.command(near, 0.0, 0.0)
    np.testing.assert_array_equal(command, np.zeros(2))


def test_simulated_policy_reaches_the_goal_within_its_limits(field):
    controller = controller_for(field)
    limits = controller.limits
    start = field.goal_ + np.array([3.0, 2.0]) * field.length_scale_
    points = simulate(controller, start, 60 * field.time_scale_,
                      stop_within=limits.goal_tolerance)
    assert np.linalg.norm(points[-1] - field.goal_) <= limits.goal_tolerance
    velocities = np.diff(points, axis=0) * limits.rate_hz
    assert np.linalg.norm(velocities, axis=1).max() <= limits.max_speed * (1 + 1e-9)
    changes = np.linalg.norm(np.diff(velocities, axis=0), axis=1)
    assert changes.max() <= limits.max_change * (1 + 1e-9)


def test_swaps_and_restarts_from_another_thread_while_ticking(field):
    controller = controller_for(field)
    x = far_point(field)
    goals = [field.goal_, field.goal_ + 0.1 * field.length_scale_]
    stop = threading.Event()

    def executor():
        k = 0
        while not stop.is_set():
            controller.set_enabled(k % 3 != 0)
            controller.restart()
            controller.models.move_goal(goals[k % 2])
            k += 1

    thread = threading.Thread(target=executor)
    thread.start()
    try:
        for k in range(3000):
            command = controller.command(x, k * 0.01, k * 0.01)
            assert np.isfinite(command).all()
            assert math.hypot(*command) <= controller.limits.max_speed * (1 + 1e-9)
    finally:
        stop.set()
        thread.join()


def test_a_failing_field_is_reported_and_the_command_ramps_down(field):
    reports = []
    models = ModelSlot(['x', 'y'])
    model = models.install(field, 'test')

    def broken(x):
        raise RuntimeError('broken model')

    # The model as admitted, but its loop's field fails at run time.
    models.current = type(model)(model.base, model.field, model.goal, model.frame_id, 'test',
                                 HybridLoop(broken))
    controller = PolicyController(models, Limits(100.0, 1.0, 10.0), report=reports.append)
    command = controller.command(far_point(field), 0.0, 0.0)
    assert reports and 'broken model' in reports[0]
    np.testing.assert_array_equal(command, np.zeros(2))
    assert 'not finite' not in reports[0]


def test_admitted_model_commands_what_the_evaluation_integrates(field):
    # The policy's loop (fast evaluator) and the evaluation's (the field) agree.
    model = admit(field, ['x', 'y'])
    evaluation = HybridLoop(field, field.global_field())
    x = far_point(field)
    for t in (0.0, 10 * model.loop.trust_seconds):
        np.testing.assert_allclose(model.loop.velocity(x, t), evaluation.velocity(x, t),
                                   rtol=1e-9)
