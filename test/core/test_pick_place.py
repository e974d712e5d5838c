"""The generated 3-D pick-to-place: the default field from a held-out start, as the policy runs."""

from cvf_ros import ContractingVectorField
from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem
from cvf_ros.evaluation.pick_place import make_variant, passes, RATE_HZ, score
import numpy as np
import pytest


@pytest.mark.slow
@pytest.mark.parametrize('variant', ['lift', 'swerve', 'pause', 'stop'])
def test_default_field_reproduces_the_held_out_motion(variant):
    train, held_out = make_variant(variant, seed=0)
    goal = np.mean([d.positions[-1] for d in train], axis=0)
    field = ContractingVectorField().fit(train, goal=goal)
    t_eval = np.arange(0.0, 15.0, 1.0 / RATE_HZ)
    for system in (FieldSystem(field), GlobalFieldSystem(field.global_field())):
        rollout = system.simulate(held_out.positions[0], 15.0, t_eval=t_eval)
        result = score(rollout.positions, rollout.times, train, held_out, goal)
        print(variant, type(system).__name__, {k: round(v, 4) if isinstance(v, float) else v
                                               for k, v in result.items()})
        # Within 10 mm of the held-out path on average, no more than 2 mm below the place
        # height, at the goal, in 0.8-1.2x the demonstrated durations.
        assert passes(result) == {'deviation': True, 'table': True, 'reached': True,
                                  'duration': True}


def test_a_motion_starts_when_it_leaves_its_start_not_at_a_noisy_sample():
    from cvf_ros.evaluation.pick_place import _motion_start, minimum_jerk, NOISE
    from cvf_ros.learning.demonstrations import Demonstration

    rng = np.random.default_rng(0)
    times = np.arange(0.0, 3.0, 1.0 / RATE_HZ)
    phase = minimum_jerk(np.clip((times - 1.0) / 2.0, 0.0, 1.0))
    noise = rng.normal(0.0, NOISE, (len(times), 3))
    positions = phase[:, None] * np.array([0.5, 0.2, 0.0]) + noise
    positions[30] += 6 * NOISE          # one sample of the rest far out: noise, not a start
    start = _motion_start(Demonstration(positions, times))
    assert 1.0 < start < 1.2            # 5 noise levels (2.5 mm) into the motion: ~1.1 s
