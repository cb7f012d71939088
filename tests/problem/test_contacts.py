"""Contacts at the problem level: binding, force references, gravity compensation, errors."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.problem import Cost, Horizon, Problem
from idmpc.problem.contacts import (Baumgarte, PointContact, SurfaceContact, contact_jacobian, gravity_forces,
                                    gravity_compensating_forces, gravity_compensating_torques)
from idmpc.robot.anymal import FOOT_FRAMES, anymal, standing_configuration


@pytest.fixture(scope="module")
def robot():
    return anymal()


def test_contacts_bind_and_dims(robot):
    contacts = [PointContact(f) for f in FOOT_FRAMES]
    p = Problem(robot, Cost().contact_force(1e-4, reference="gravity"), Cost(terminal=True),
                Horizon(N=3, Tf=0.1), contacts=contacts)
    assert p.n_contact == 12
    assert p.baumgarte == Baumgarte(20.0, 400.0)  # the paper's gains by default
    ref = p.stage_cost.terms[0].reference(np.zeros(1))
    mass = sum(robot.model.inertias[j].mass for j in range(1, robot.model.njoints))
    assert np.allclose(ref.reshape(4, 3), [0.0, 0.0, mass * 9.81 / 4])
    assert contacts[0].joint_id == robot.model.frames[robot.frame_id("LF_FOOT")].parentJoint


def test_offset_and_surface_dims(robot):
    c = [SurfaceContact("LF_FOOT", offset=[0.0, 0.0, -0.01]), PointContact("RH_FOOT", offset=pin.SE3.Identity())]
    p = Problem(robot, Cost(), Cost(terminal=True), contacts=c)
    assert p.n_contact == 9
    assert np.allclose(c[0].placement.translation,
                       robot.model.frames[robot.frame_id("LF_FOOT")].placement.translation + [0, 0, -0.01])
    assert gravity_forces(robot, c).shape == (9,)


def test_gravity_compensation_balances_the_base(robot):
    contacts = Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact(f) for f in FOOT_FRAMES]).contacts
    q = standing_configuration(robot=robot)
    f = gravity_compensating_forces(robot, contacts, q)
    u = gravity_compensating_torques(robot, contacts, q, f)
    assert np.abs(u[:6]).max() < 1e-9  # the passive base wrench is balanced
    g = pin.computeGeneralizedGravity(robot.model, robot.create_data(), q)
    assert np.allclose(u, g - contact_jacobian(robot, contacts, q).T @ f)
    assert np.all(f.reshape(4, 3)[:, 2] > 0)


def test_errors(robot):
    with pytest.raises(ValueError, match="unknown frame 'LF_HAND'"):
        Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact("LF_HAND")])
    with pytest.raises(ValueError, match="no contacts"):
        Problem(robot, Cost(), Cost(terminal=True), baumgarte=Baumgarte(1.0, 1.0))
    with pytest.raises(ValueError, match="contact"):
        Problem(robot, Cost().contact_force(1e-4), Cost(terminal=True))
    with pytest.raises(ValueError, match="unknown force reference"):
        Problem(robot, Cost().contact_force(1e-4, reference="weight"), Cost(terminal=True),
                contacts=[PointContact("LF_FOOT")])
    with pytest.raises(ValueError, match="two contacts"):
        Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact("LF_FOOT"), PointContact("LF_FOOT")])
    with pytest.raises(ValueError, match="offset"):
        Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact("LF_FOOT", offset=[1.0, 2.0])])
    with pytest.raises(ValueError, match="target"):
        Problem(robot, Cost(), Cost(terminal=True), contacts=[SurfaceContact("LF_FOOT", target=[0, 0, 0])])
    with pytest.raises(ValueError, match="weight vector"):
        Problem(robot, Cost().contact_force(np.ones(3)), Cost(terminal=True), contacts=[PointContact("LF_FOOT"),
                                                                                    PointContact("RF_FOOT")])
