"""Shared fixtures: small robots for fast tests."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import Robot, planar_arm


def floating_arm(n_links: int = 2) -> Robot:
    """A free-flying box carrying an n-link arm: a small floating-base robot (Lie group SE(3))."""
    m = pin.Model()
    m.name = "floating_arm"
    base = m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    m.appendBodyToJoint(base, pin.Inertia.FromBox(3.0, 0.4, 0.3, 0.2), pin.SE3.Identity())
    parent = base
    for i in range(n_links):
        jm = pin.JointModelRY() if i % 2 == 0 else pin.JointModelRX()
        jid = m.addJoint(parent, jm, pin.SE3(np.eye(3), np.array([0.1, 0.05, 0.3 if i else 0.1])), f"j{i + 1}")
        m.appendBodyToJoint(jid, pin.Inertia(0.7, np.array([0.0, 0.0, 0.15]), np.diag([0.01, 0.012, 0.003])),
                            pin.SE3.Identity())
        parent = jid
    return Robot(m)


def scaled_mass_robot(robot: Robot, scale: float) -> Robot:
    """The robot on a copy of its model with every body's mass and rotational inertia times ``scale``
    (same lever): a plant that the controller's model gets wrong."""
    model = pin.Model(robot.model)
    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        model.inertias[j] = pin.Inertia(scale * inertia.mass, inertia.lever, scale * inertia.inertia)
    return Robot(model, passive=[j - 1 for j in robot.passive_joints], name=f"{robot.name}-mass-x{scale:g}")


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def arm4():
    return planar_arm(4, passive=[3])


@pytest.fixture
def floating():
    return floating_arm(2)
