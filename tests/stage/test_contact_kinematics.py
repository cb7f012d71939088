"""The batched contact kinematics against Pinocchio's own per-stage getters, and the fast paths against the general ones.

:class:`ContactDynamicsStack` never calls ``getJointAccelerationDerivatives``: it
rebuilds the contact bodies' kinematic derivatives from the stacked ``J``, ``dJ``
(and ``dAdq``, ``dAdv`` when every non-root joint has one dof) and takes their
products with coefficients without forming them. These tests pin each shortcut
to the getter it replaces, to rounding.
"""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Cost, Horizon, Problem
from idmpc.problem.contacts import Baumgarte, PointContact, SurfaceContact
from idmpc.robot import Robot
from idmpc.stage.contact_kinematics import VQ, ContactDynamicsStack, cross
from tests.formulation.test_contacts import OFFSET, contact_robot

TOL = 1e-12


def spherical_robot():
    """A free flyer carrying a spherical joint (multi-dof, not a root) and a revolute one."""
    m = pin.Model()
    base = m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    m.appendBodyToJoint(base, pin.Inertia.FromBox(3.0, 0.4, 0.3, 0.2), pin.SE3.Identity())
    sph = m.addJoint(base, pin.JointModelSpherical(), pin.SE3(np.eye(3), np.array([0.1, 0.05, 0.1])), "ball")
    m.appendBodyToJoint(sph, pin.Inertia(0.7, np.array([0.0, 0.0, 0.15]), np.diag([0.01, 0.012, 0.003])),
                        pin.SE3.Identity())
    j2 = m.addJoint(sph, pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0.0, 0.05, 0.3])), "j2")
    m.appendBodyToJoint(j2, pin.Inertia(0.5, np.array([0.0, 0.0, 0.1]), np.diag([0.01, 0.01, 0.002])),
                        pin.SE3.Identity())
    m.addFrame(pin.Frame("tip", j2, pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.5), np.array([0.02, -0.03, 0.3])),
                         pin.FrameType.OP_FRAME))
    m.addFrame(pin.Frame("corner", base, pin.SE3(np.eye(3), np.array([0.2, -0.15, -0.1])), pin.FrameType.OP_FRAME))
    return Robot(m)


def stack(robot, kind, N=3):
    first = SurfaceContact("tip", offset=OFFSET) if kind == "surface" else PointContact("tip", offset=[0.01, 0.02, 0.03])
    contacts = Problem(robot, Cost(), Cost(terminal=True), contacts=[first, PointContact("corner")]).contacts
    return ContactDynamicsStack(robot, contacts, N)


def random_inputs(robot, cd, rng):
    m = robot.model
    N = cd.N
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
    return Q, rng.standard_normal((N, m.nv)), rng.standard_normal((N, m.nv)), 3.0 * rng.standard_normal((N, cd.nf))


def getter_mats(robot, cd, Q, V, A):
    """Pinocchio's getJointAccelerationDerivatives(WORLD) per stage and contact, (N, nc, 4, 6, nv)."""
    m, d = robot.model, robot.create_data()
    out = np.zeros((cd.N, cd.nc, 4, 6, m.nv))
    for i in range(cd.N):
        fext = pin.StdVec_Force()
        for j in range(m.njoints):
            fext.append(pin.Force(cd._phi[i, j]))
        pin.computeRNEADerivatives(m, d, Q[i], V[i], A[i], fext)
        for c, j in enumerate(cd._cj):
            out[i, c] = np.array(pin.getJointAccelerationDerivatives(m, d, int(j), pin.WORLD))
    return out


@pytest.mark.parametrize("robot_fn, one_dof", [(contact_robot, True), (spherical_robot, False)],
                         ids=["one-dof-joints", "spherical-joint"])
@pytest.mark.parametrize("kind", ["point", "surface"])
def test_kinematic_derivatives_match_pinocchio_getters(robot_fn, one_dof, kind, rng):
    robot = robot_fn()
    cd = stack(robot, kind)
    assert cd._views and cd._one_dof is one_dof
    Q, V, A, F = random_inputs(robot, cd, rng)
    modes = [True, False] if one_dof else [False]
    for mode in modes:
        cd._one_dof = mode
        cd.compute(Q, V, A, F)
        ref = getter_mats(robot, cd, Q, V, A)
        assert np.abs(cd.mats - ref).max() <= TOL * max(1.0, np.abs(ref).max())
        # products with coefficients, without forming the matrices
        C = rng.standard_normal((cd.N, 3, cd.nc, 4, 6))
        want = np.einsum("nscky,nckyv->nsv", C, ref)
        assert np.abs(cd.products(C) - want).max() <= TOL * max(1.0, np.abs(want).max())
        # contact kinematics: velocities from ov = J v, accelerations from the getter's J a + Av v / 2
        ov = np.einsum("ncrv,nv->ncr", ref[:, :, 3], V)
        assert np.allclose(cd.w, ov[..., 3:], rtol=0, atol=1e-12)
        x = rng.standard_normal((cd.N, robot.nv))
        Jp, Ja = cd.point_jacobian_times(x)
        Jx = np.einsum("ncrv,nv->ncr", ref[:, :, 3], x)
        assert np.allclose(Ja, Jx[..., 3:], rtol=0, atol=1e-12)
        assert np.allclose(Jp, Jx[..., :3] - np.cross(cd.p, Jx[..., 3:]), rtol=0, atol=1e-12)


def test_per_element_fallback_matches_views(rng):
    """Without the numpy views of Pinocchio's storage (another binding layout) the results are the same."""
    robot = contact_robot()
    fast, slow = stack(robot, "surface"), stack(robot, "surface")
    slow._views = False
    Q, V, A, F = random_inputs(robot, fast, rng)
    fast.compute(Q, V, A, F)
    slow.compute(Q, V, A, F)
    for name in ("tau", "dq", "dv", "M", "JdJ", "p", "vp", "ap", "w", "aw"):
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
    assert np.array_equal(fast.mats, slow.mats)


def test_cross():
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((5, 4, 3)), rng.standard_normal((4, 3))
    assert np.allclose(cross(a, b), np.cross(a, b), rtol=0, atol=1e-15)
    assert VQ == 0


def contact_problem(surface, N=4):
    robot = contact_robot()
    first = SurfaceContact("tip", offset=OFFSET) if surface else PointContact("tip", offset=[0.01, 0.02, 0.03])
    contacts = [first, PointContact("corner")]
    nf = sum(c.dim for c in contacts)
    rng = np.random.default_rng(5)
    qref = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    stage = (Cost().configuration(np.linspace(0.5, 2.0, robot.nq), qref, mode="coordinates").velocity(0.2)
             .acceleration(0.05).torque(1e-2, rng.standard_normal(robot.nv)).contact_force(1e-3, rng.standard_normal(nf)))
    terminal = Cost(terminal=True).configuration(2.0, qref, mode="coordinates").velocity(0.2)
    problem = Problem(robot, stage, terminal, Horizon(N=N, Tf=0.4, alpha=2.0), contacts=contacts,
                      baumgarte=Baumgarte(k_v=3.0, k_q=7.0))
    return robot, problem


@pytest.mark.parametrize("surface", [False, True], ids=["point", "surface"])
def test_free_flyer_shortcuts_match_general_lie_group_path(surface, rng):
    """World-wrench costates and the batched coordinate-cost tangent map against dDifference / tangentMap."""
    robot, problem = contact_problem(surface)
    fast, general = InverseDynamicsFormulation(problem), InverseDynamicsFormulation(problem)
    assert fast._ff is not None
    general._ff = None
    q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    v0 = rng.standard_normal(robot.nv)
    for f in (fast, general):
        f.set_contact_targets(q0)
    for _ in range(3):
        U = 0.5 * rng.standard_normal(fast.dim)
        t = float(rng.uniform(0.1, 1.0))
        F1, F0 = fast.residual(U, t, q0, v0), general.residual(U, t, q0, v0)
        assert np.abs(F1 - F0).max() <= 1e-11 * max(1.0, np.abs(F0).max())


def test_coordinate_gradient_matches_cost_term(rng):
    robot, problem = contact_problem(False)
    f = InverseDynamicsFormulation(problem)
    term = next(t for t in problem.stage_cost if t.variable == "q")
    x = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(5)])
    ref = term.reference(np.zeros(1))
    from idmpc.formulation.inverse_dynamics import _quat_to_rotation
    R = _quat_to_rotation(x[:, f._ff[1]][:, 3:7])
    assert np.allclose(R, [pin.XYZQUATToSE3(xi[:7]).rotation for xi in x], rtol=0, atol=1e-15)
    assert np.allclose(f._coordinate_gradient(term, x, ref, R), term.gradient(x, ref), rtol=0, atol=1e-13)
