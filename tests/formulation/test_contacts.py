"""Contacts in the ID formulation: every derivative against central finite differences on the manifold.

The references below are independent of the formulation: Pinocchio's frame
kinematics (``getFrameVelocity`` / ``getFrameClassicalAcceleration`` in
LOCAL_WORLD_ALIGNED, which are the world-aligned *values*) and ``rnea`` with
``fext`` built from the frame placement, differentiated numerically with
``idmpc.utils.numdiff`` (configurations through ``pin.integrate``).
"""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Cost, Horizon, Problem
from idmpc.problem.contacts import Baumgarte, PointContact, SurfaceContact
from idmpc.utils import numdiff
from tests.conftest import floating_arm

# Central differences with eps = 1e-6 of smooth O(1..100) functions: truncation ~1e-10
# relative, rounding ~1e-9; the derivatives agree to ~1e-8 relative when right, and are
# O(1) off when a term is missing (e.g. the world-aligned force term of dID/dq).
RTOL = 1e-6
KV, KQ = 3.0, 7.0


def contact_robot():
    """floating_arm(2) with two extra frames: one on the base, one on the tip link."""
    robot = floating_arm(2)
    m = robot.model
    m.addFrame(pin.Frame("tip", m.getJointId("j2"), pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.5),
                                                           np.array([0.02, -0.03, 0.3])), pin.FrameType.OP_FRAME))
    m.addFrame(pin.Frame("corner", m.getJointId("root"), pin.SE3(np.eye(3), np.array([0.2, -0.15, -0.1])),
                         pin.FrameType.OP_FRAME))
    return robot


OFFSET = pin.SE3(pin.rpy.rpyToMatrix(-0.4, 0.1, 0.2), np.array([0.01, 0.04, -0.02]))


def contacts_of(kind):
    if kind == "point":
        return [PointContact("tip", offset=[0.01, 0.02, 0.03]), PointContact("corner")]
    return [SurfaceContact("tip", offset=OFFSET), PointContact("corner")]


def make(kind, rng, N=3):
    robot = contact_robot()
    stage = Cost().velocity(0.1).acceleration(0.01).torque(1e-2)
    problem = Problem(robot, stage, Cost(terminal=True).velocity(0.1), Horizon(N=N, Tf=0.3, alpha=None),
                      contacts=contacts_of(kind), baumgarte=Baumgarte(k_v=KV, k_q=KQ))
    f = InverseDynamicsFormulation(problem)
    qt = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    f.set_contact_targets(qt)
    # move the targets away from any configuration used below
    f.targets.p_ref = f.targets.p_ref + rng.standard_normal(f.targets.p_ref.shape) * 0.1
    if f.targets.R_ref is not None:
        f.targets.R_ref = np.array([R @ pin.exp3(rng.standard_normal(3) * 0.2) for R in f.targets.R_ref])
    return robot, problem, f


def frame_placement(robot, data, c):
    return data.oMi[c.joint_id] * c.placement


def ref_psi(robot, f, q, v, a):
    """Psi of (20) for all contacts, independently: a frame per contact added to a copy of the model."""
    model = robot.model.copy()
    fids = [model.addFrame(pin.Frame(f"c{k}", c.joint_id, c.placement, pin.FrameType.OP_FRAME))
            for k, c in enumerate(f.contacts)]
    data = model.createData()
    pin.forwardKinematics(model, data, q, v, a)
    pin.updateFramePlacements(model, data)
    out, s = [], 0
    for k, (c, fid) in enumerate(zip(f.contacts, fids)):
        M = data.oMf[fid]
        vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        out.append(acc.linear + KV * vel.linear + KQ * (M.translation - f.targets.p_ref[k]))
        if c.dim == 6:
            E = M.rotation @ f.targets.R_ref[s].T
            err = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
            out.append(acc.angular + KV * vel.angular + KQ * err)
            s += 1
    return np.concatenate(out)


def ref_id(robot, f, q, v, a, forces):
    """ID(q, v, a, f) with world-aligned forces, through rnea's fext built from the placements."""
    model, data = robot.model, robot.create_data()
    pin.forwardKinematics(model, data, q)
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    k = 0
    for c in f.contacts:
        oMc = frame_placement(robot, data, c)
        lin, ang = forces[k:k + 3], (forces[k + 3:k + 6] if c.dim == 6 else np.zeros(3))
        k += c.dim
        # world-aligned wrench at the contact point -> contact frame -> joint frame
        local = pin.Force(oMc.rotation.T @ lin, oMc.rotation.T @ ang)
        fext[c.joint_id] = fext[c.joint_id] + c.placement.act(local)
    return pin.rnea(model, data, q, v, a, pin.StdVec_Force(fext))


def state(robot, rng):
    q = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    return q, rng.standard_normal(robot.nv), rng.standard_normal(robot.nv)


def evaluate(f, q, v, a, forces, beta, eta):
    """The formulation's products at one stage (the stack needs N rows: all stages equal)."""
    N = f.N
    rep = lambda x: np.tile(x, (N, 1))  # noqa: E731
    f.cdyn.compute(rep(q), rep(v), rep(a), rep(forces))
    Pq, Pv, Pa, Ff, Psi = f._contact_products(rep(beta), rep(forces), rep(eta))
    cd = f.cdyn
    return dict(tau=cd.tau[0].copy(), dq=cd.dq[0].copy(), dv=cd.dv[0].copy(), M=cd.M[0].copy(),
                Pq=Pq[0], Pv=Pv[0], Pa=Pa[0], Ff=Ff[0], Psi=Psi[0])


def close(x, ref):
    scale = max(1.0, np.abs(ref).max())
    err = np.abs(x - ref).max() / scale
    return err <= RTOL, err


@pytest.mark.parametrize("kind", ["point", "surface"])
def test_baumgarte_value_and_derivatives(kind, rng):
    robot, problem, f = make(kind, rng)
    q, v, a = state(robot, rng)
    forces = rng.standard_normal(f.nf)
    eta = rng.standard_normal(f.nf)
    out = evaluate(f, q, v, a, forces, np.zeros(robot.nv), eta)
    ok, err = close(out["Psi"], ref_psi(robot, f, q, v, a))
    assert ok, f"Psi value: {err:.2e}"
    gq = numdiff(lambda x: eta @ ref_psi(robot, f, x, v, a), q, model=robot.model)
    gv = numdiff(lambda x: eta @ ref_psi(robot, f, q, x, a), v)
    ga = numdiff(lambda x: eta @ ref_psi(robot, f, q, v, x), a)
    for name, got, ref in (("dPsi/dq", out["Pq"], gq), ("dPsi/dv", out["Pv"], gv), ("dPsi/da", out["Pa"], ga)):
        ok, err = close(got, ref)
        assert ok, f"{name}: relative error {err:.2e}"


@pytest.mark.parametrize("kind", ["point", "surface"])
def test_inverse_dynamics_with_contact_forces(kind, rng):
    robot, problem, f = make(kind, rng)
    q, v, a = state(robot, rng)
    forces = 5.0 * rng.standard_normal(f.nf)
    beta = rng.standard_normal(robot.nv)
    out = evaluate(f, q, v, a, forces, beta, np.zeros(f.nf))
    ok, err = close(out["tau"], ref_id(robot, f, q, v, a, forces))
    assert ok, f"ID value: {err:.2e}"
    gq = numdiff(lambda x: beta @ ref_id(robot, f, x, v, a, forces), q, model=robot.model)
    gv = numdiff(lambda x: beta @ ref_id(robot, f, q, x, a, forces), v)
    ga = numdiff(lambda x: beta @ ref_id(robot, f, q, v, x, forces), a)
    gf = numdiff(lambda x: beta @ ref_id(robot, f, q, v, a, x), forces)
    # Pinocchio's dq alone misses the world-aligned force term: the formulation adds it in Pq
    assert not close(beta @ out["dq"], gq)[0]
    for name, got, ref in (("dID/dq", beta @ out["dq"] + out["Pq"], gq), ("dID/dv", beta @ out["dv"], gv),
                           ("dID/da", beta @ out["M"], ga), ("dID/df", out["Ff"], gf)):
        ok, err = close(got, ref)
        assert ok, f"{name}: relative error {err:.2e}"


def test_unknown_frame_and_contacts_options_without_contacts():
    robot = contact_robot()
    stage = Cost().velocity(0.1).acceleration(0.01)
    with pytest.raises(ValueError, match="unknown frame 'nope'"):
        Problem(robot, stage, Cost(terminal=True), contacts=[PointContact("nope")])
    with pytest.raises(ValueError, match="no contacts"):
        Problem(robot, stage, Cost(terminal=True), baumgarte=Baumgarte())
    with pytest.raises(ValueError, match="contact"):
        Problem(robot, Cost().contact_force(1e-3), Cost(terminal=True))
    with pytest.raises(ValueError, match="contact"):
        Problem(robot, Cost().contact_force(1e-3, reference="gravity"), Cost(terminal=True))
    with pytest.raises(ValueError, match="k_q"):
        Baumgarte(k_v=1.0, k_q=-1.0)
    f = InverseDynamicsFormulation(Problem(robot, stage, Cost(terminal=True)))
    with pytest.raises(ValueError, match="no contacts"):
        f.set_contact_targets(robot.neutral())
