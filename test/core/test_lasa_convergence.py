"""Every LASA shape: with ``cvf train``'s defaults, every start reaches the goal (closed loop)."""

from cvf_ros.data.lasa import load_lasa
from cvf_ros.evaluation.convergence_survey import (all_shapes, ENLARGE, GOAL_RADIUS, GRID_SIZE,
                                                   HORIZON)
from cvf_ros.evaluation.metrics import FieldSystem, GlobalFieldSystem, grid_starts
from cvf_ros.learning.field import ContractingVectorField
import numpy as np
import pytest


def test_there_are_thirty_shapes():
    assert len(all_shapes()) == 30


@pytest.mark.slow
@pytest.mark.parametrize('shape', all_shapes())
def test_every_start_reaches_the_goal(shape):
    demos = load_lasa(shape)
    field = ContractingVectorField().fit(demos[:4])
    system = GlobalFieldSystem(field.global_field())
    horizon = HORIZON * float(np.mean([d.duration for d in demos[:4]]))
    starts = np.vstack([[d.positions[0] for d in demos], grid_starts(demos, GRID_SIZE, ENLARGE)])
    missed = [s for s in starts if not system.simulate(s, horizon, goal=field.goal_,
                                                       goal_radius=GOAL_RADIUS).reached]
    assert not missed, f'{len(missed)} of {len(starts)} starts missed the 1 mm ball: {missed[:3]}'
    # The learned field alone reaches it from every demonstration's start too, the held-out
    # ones included (Multi_Models' start where no training demonstration goes).
    alone = FieldSystem(field)
    stalled = [d.name for d in demos if not alone.simulate(
        d.positions[0], horizon, goal=field.goal_, goal_radius=GOAL_RADIUS).reached]
    assert not stalled, f'the field alone stops short of the goal from {stalled}'
    # The goal is a constraint point: the field contracts at the equilibrium itself (to SCS's
    # tolerance on the normalised LMI), so the goal is locally exponentially stable under f.
    J = field.jacobian(field.goal_) * field.time_scale_
    assert np.linalg.eigvalsh(0.5 * (J + J.T)).max() <= -0.9 * field.tau_
    assert field.region_.summary()['balls'] > 0
