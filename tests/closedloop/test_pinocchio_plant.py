"""PinocchioPlant: torques clipped to the effort limits, the applied torque recorded."""

from __future__ import annotations

import numpy as np
import pytest

from idmpc.closedloop.pinocchio_plant import PinocchioPlant
from idmpc.robot import Robot, load, planar_arm


def _limited_arm(limits) -> Robot:
    model = planar_arm(3).model.copy()
    model.effortLimit = np.asarray(limits, dtype=float)
    return Robot(model, passive=[2], name="limited_arm")


def test_torques_are_clipped_and_recorded():
    robot = _limited_arm([2.0, 0.0, 1.0])  # joint2: 0 is "no limit"
    plant = PinocchioPlant(robot)
    assert plant.describe() == {"plant": "pinocchio", "integrator": "RK4 (Lie group)", "dt": 1e-4,
                                "effort_limits": True}
    q0, v0 = np.array([0.3, -0.2, 0.1]), np.array([0.1, 0.0, -0.2])
    u = np.array([-5.0, 40.0, 3.0])
    plant.reset(q0, v0)
    plant.step(u, 1e-3)
    np.testing.assert_array_equal(plant.applied_tau, [-2.0, 40.0, 0.0])  # joint3 is passive
    # the clipped torque is what moved the arm: the same as asking for it directly
    other = PinocchioPlant(robot)
    other.reset(q0, v0)
    other.step(np.array([-2.0, 40.0, 0.0]), 1e-3)
    for a, b in zip(plant.state(), other.state()):
        np.testing.assert_array_equal(a, b)


def test_clipping_can_be_switched_off():
    robot = _limited_arm([2.0, 2.0, 2.0])
    plant = PinocchioPlant(robot, effort_limits=False)
    assert not plant.describe()["effort_limits"]
    plant.reset(np.zeros(3), np.zeros(3))
    plant.step(np.array([-5.0, 4.0, 3.0]), 1e-3)
    np.testing.assert_array_equal(plant.applied_tau, [-5.0, 4.0, 0.0])


def test_robot_without_limits_is_not_clipped():
    robot = planar_arm(2)
    plant = PinocchioPlant(robot)
    assert not plant.describe()["effort_limits"]
    plant.reset(np.zeros(2), np.zeros(2))
    plant.step(np.array([1e6, -1e6]), 1e-4)
    np.testing.assert_array_equal(plant.applied_tau, [1e6, -1e6])


def test_floating_base_robot_clips_its_joints_only():
    robot = load("go1")
    plant = PinocchioPlant(robot, dt=1e-3)
    q = robot.neutral()
    q[2] = 1.0
    plant.reset(q, np.zeros(robot.nv))
    u = np.full(robot.nv, 100.0)
    plant.step(u, 1e-3)
    expected = np.minimum(100.0, robot.effort_limit)
    expected[:6] = 0.0
    np.testing.assert_array_equal(plant.applied_tau, expected)
    assert np.abs(plant.applied_tau[6:]).max() == pytest.approx(35.55)  # the knees' limit
