"""The HIL plant: where the platform hangs for given cable lengths, and slack detection."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.statics import cable_tensions
from hil.physics.plant import CablePlant


@pytest.mark.parametrize("position", [(0.0, 0.0, 0.0), (3.0, -2.0, 4.0), (-6.0, 1.0, 7.5)])
def test_settles_where_lengths_with_stretch_put_it(paper_robot, position):
    plant = CablePlant(paper_robot)
    target = np.array(position)
    state = plant.settle(plant.lengths_for(target))
    assert np.linalg.norm(state.position_m - target) < 1e-6
    expected = cable_tensions(paper_robot, target).pair_tension_n[0]
    assert np.allclose(state.pair_tension_n, expected, rtol=1e-6)
    assert not state.slack.any()


def test_nominal_lengths_sag_only_by_the_elastic_stretch(paper_robot):
    plant = CablePlant(paper_robot)
    target = np.array([1.0, 2.0, 3.0])
    state = plant.settle(inverse_kinematics(paper_robot, target)[0])
    assert 0 < target[2] - state.position_m[2] < 1e-3


def test_a_pair_paid_out_far_goes_slack_and_the_others_carry_the_weight(paper_robot):
    plant = CablePlant(paper_robot)
    lengths = plant.lengths_for(np.array([0.0, 0.0, 2.0]))
    plant.settle(lengths)
    lengths[0] += 40.0
    state = plant.settle(lengths)
    assert state.slack.tolist() == [True, False, False]
    # Hanging on two pairs, the platform settles in the vertical plane through their pulleys.
    b2, b3 = paper_robot.virtual_pulleys_m[1], paper_robot.virtual_pulleys_m[2]
    normal = np.cross(b3 - b2, [0.0, 0.0, 1.0])
    assert abs(np.dot(state.position_m - b2, normal / np.linalg.norm(normal))) < 1e-3
    # And the two pairs' forces hold the weight.
    units = (paper_robot.virtual_pulleys_m[1:] - state.position_m) / np.linalg.norm(
        paper_robot.virtual_pulleys_m[1:] - state.position_m, axis=1, keepdims=True
    )
    force = (state.pair_tension_n[1:, None] * units).sum(axis=0)
    assert np.allclose(force, [0.0, 0.0, paper_robot.weight_n], atol=1.0)
