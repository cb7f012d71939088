"""The touchdown treatment (Baumgarte's stance rows from the first stance stage on) against Pinocchio's
impulse dynamics on one step.

The gait controller imposes Psi = a_c + k_v v_c + k_q psi = 0 (20) from a foot's first stance stage on,
with no impulse stage. Over one step dt of a robot with every joint unactuated (u = 0 in (19): all rows
passive), with k_v = 1/dt and k_q = 0, the stage's equations

    ID(q, v, a, f) = M a + h - J^T f = 0,    J a + dJ v + v_c / dt = 0   (v_c = J v),

give v+ = v + dt a with J v+ = -dt dJ v and M (v+ - v) = J^T (dt f) - dt h: as dt -> 0 the rigid impact
with zero restitution, whose post-impact velocity and impulse are Pinocchio's ``impulseDynamics``
(r = 0), with an O(dt) error. (a, f) is solved from the stage layer's own values and Jacobians
(:class:`~idmpc.stage.model.StageModel`; the rows are affine in (a, f), so one Newton step is exact);
Pinocchio's contact dynamics is only the reference.
"""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.problem import Baumgarte, Cost, PointContact, Problem
from idmpc.robot.anymal import FOOT_FRAMES, STANDING_JOINTS, anymal
from idmpc.stage.model import StageModel


@pytest.fixture(scope="module")
def robot():
    return anymal()


def _touchdown_state(robot):
    """A standing configuration, the base falling at 0.5 m/s and the legs moving: every foot's velocity
    has a downward component (a touchdown) and tangential ones."""
    q = np.concatenate([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0], STANDING_JOINTS])
    rng = np.random.default_rng(3)
    v = 0.3 * rng.standard_normal(robot.nv)
    v[:3] = [0.2, -0.1, -0.5]
    return q, v


def _stage_step(robot, q, v, feet, dt):
    """v+ = v + dt a and dt f from the stage layer's u = 0 and Psi = 0 over one stage (k_v = 1/dt, k_q = 0),
    ``feet`` the stage's active contacts (the others' force columns and rows are left out, as the solver
    holds them by f_c = 0); also the residual of (u, Psi) at the solution."""
    problem = Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact(f) for f in FOOT_FRAMES],
                      baumgarte=Baumgarte(k_v=1.0 / dt, k_q=0.0))
    sm = StageModel(problem, 1)
    sm.set_contact_sets([list(feet)])
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    sm.set_contact_targets(np.array([data.oMf[robot.frame_id(f)].translation for f in FOOT_FRAMES]))
    nv, nf = robot.nv, 3 * len(FOOT_FRAMES)
    cols = np.concatenate([3 * FOOT_FRAMES.index(f) + np.arange(3) for f in feet])
    Q, V = q[None], v[None]
    A, F = np.zeros((1, nv)), np.zeros((1, nf))
    u, psi, Ju, Jpsi = sm.linearize(Q, V, A, F)
    # the unknowns (a, f_active): Ju's columns da (2 nv:3 nv) and df (3 nv + cols), Psi's active rows
    K = np.block([[Ju[0][:, 2 * nv:3 * nv], Ju[0][:, 3 * nv + cols]],
                  [Jpsi[0][cols, 2 * nv:3 * nv], Jpsi[0][cols][:, 3 * nv + cols]]])
    x = np.linalg.solve(K, -np.concatenate([u[0], psi[0, cols]]))
    A[0] = x[:nv]
    F[0, cols] = x[nv:]
    u1, psi1 = sm.values(Q, V, A, F)
    residual = float(np.linalg.norm(np.concatenate([u1[0], psi1[0, cols]])))
    return v + dt * A[0], dt * F[0, cols], residual


def _impulse(robot, q, v, feet):
    """Pinocchio's impulseDynamics (r = 0) on 3D point contacts at the feet, world-aligned impulses."""
    model = robot.model
    models = pin.StdVec_RigidConstraintModel()
    for f in feet:
        fr = model.frames[robot.frame_id(f)]
        models.append(pin.RigidConstraintModel(pin.ContactType.CONTACT_3D, model, fr.parentJoint, fr.placement,
                                               pin.ReferenceFrame.LOCAL_WORLD_ALIGNED))
    datas = pin.StdVec_RigidConstraintData()
    for m in models:
        datas.append(m.createData())
    data = model.createData()
    pin.initConstraintDynamics(model, data, models, datas)
    v_plus = pin.impulseDynamics(model, data, q, v, models, datas, 0.0).copy()
    return v_plus, np.concatenate([np.asarray(datas[k].contact_force.linear) for k in range(len(feet))])


@pytest.mark.parametrize("feet", [FOOT_FRAMES, ("LF_FOOT", "RH_FOOT")], ids=["four feet", "trot pair"])
def test_touchdown_converges_to_the_impulse_dynamics(robot, feet):
    """Four feet landing at once, and a trot's touchdown (one diagonal pair lands, the other lifts off at
    the same instant): v+ and dt f converge to impulseDynamics' post-impact velocity and impulse at first
    order in dt (the error halves with dt), and the landing feet's velocities to zero."""
    q, v = _touchdown_state(robot)
    v_ref, impulse_ref = _impulse(robot, q, v, feet)
    data = robot.create_data()
    pin.computeJointJacobians(robot.model, data, q)
    J = np.vstack([pin.getFrameJacobian(robot.model, data, robot.frame_id(f), pin.LOCAL_WORLD_ALIGNED)[:3]
                   for f in feet])
    assert np.all((J @ v)[2::3] < -0.1)                        # every foot moves into the ground
    assert np.linalg.norm(J @ v_ref) < 1e-9                    # the reference stops them
    dts = [4e-3, 2e-3, 1e-3, 5e-4]
    ev, ei = [], []
    for dt in dts:
        v_plus, imp, residual = _stage_step(robot, q, v, feet, dt)
        assert residual < 1e-8 * max(1.0, np.abs(imp).max() / dt)  # u = 0 and Psi = 0 solved
        ev.append(np.linalg.norm(v_plus - v_ref))
        ei.append(np.linalg.norm(imp - impulse_ref))
    ev, ei = np.array(ev), np.array(ei)
    order_v = np.log2(ev[:-1] / ev[1:])
    order_i = np.log2(ei[:-1] / ei[1:])
    assert np.all(np.abs(order_v - 1.0) < 0.15), (ev, order_v)
    assert np.all(np.abs(order_i - 1.0) < 0.15), (ei, order_i)
    # at dt = 0.5 ms the step is within 1 % of the jump v+ - v and of the impulse
    assert ev[-1] < 0.01 * np.linalg.norm(v_ref - v)
    assert ei[-1] < 0.01 * np.linalg.norm(impulse_ref)
