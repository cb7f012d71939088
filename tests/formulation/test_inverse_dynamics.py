"""The assembled ID residual against the gradient of the discrete Lagrangian (23).

With the states eliminated by the rollout (31)-(32) and u_i = ID(q_i, v_i, a_i),
the Lagrangian (23) reduces to

    L(U) = phi(q_N, v_N) + sum_i [L(q_i, v_i, a_i, u_i) + nu_i^T S̄^T u_i + mu_i^T C_i] dtau,

and F(U) = grad L(U) / dtau must hold block by block: (28) is dL/da_i, (21) is
dL/dnu_i, (22) is dL/dmu_i. The reference evaluation below is written
independently of the formulation: plain per-stage pin.integrate / pin.rnea.
"""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import (
    Cost,
    Horizon,
    Problem,
    TorqueEqualityConstraint,
    quadratic_problem,
)
from idmpc.utils import numdiff
from tests.conftest import floating_arm

# Central differences of an O(1..10) Lagrangian with eps = 1e-6: truncation ~1e-10,
# rounding ~1e-10; 1e-7 relative to the gradient's scale leaves a wide margin.
RTOL = 1e-7


def reduced_lagrangian(robot, U, dtau, q0, v0, N, w, qref, ctorque=None, d=None):
    """Independent evaluation of (23) with the states eliminated; with a disturbance d, u = ID - d."""
    nv, npas = robot.nv, robot.n_passive
    m = 0 if ctorque is None else 1
    Us = U.reshape(N, nv + npas + m)
    data = robot.create_data()
    q, v = q0.copy(), v0.copy()

    def qerr(q):
        return pin.difference(robot.model, qref, q)

    total = 0.0
    for i in range(N):
        a, nu, mu = Us[i, :nv], Us[i, nv:nv + npas], Us[i, nv + npas:]
        u = pin.rnea(robot.model, data, q, v, a).copy()
        if d is not None:
            u -= d
        e = qerr(q)
        L = 0.5 * (w["q"] * e) @ e + 0.5 * (w["v"] * v) @ v + 0.5 * (w["a"] * a) @ a + 0.5 * (w["u"] * u) @ u
        L += nu @ u[robot.passive_dofs]
        if ctorque is not None:
            j, value = ctorque
            L += mu[0] * (u[j] - value)
        total += L * dtau
        q, v = pin.integrate(robot.model, q, v * dtau), v + a * dtau
    e = qerr(q)
    return total + 0.5 * (w["q"] * e) @ e + 0.5 * (w["v"] * v) @ v


def _check(robot, problem, w, qref, q0, v0, t, rng, ctorque=None, backend="auto", d=None, path=None):
    f = InverseDynamicsFormulation(problem, backend=backend)
    if path == "numpy-fast":  # the vector-space fast path in numpy, not the fused one
        f.__dict__["_fused_id"] = False
    if d is not None:
        f.set_disturbance(d)
    U = 0.5 * rng.standard_normal(f.dim)
    F = f.residual(U, t, q0, v0)
    h = problem.horizon
    dtau = (h.Tf if h.alpha is None else h.Tf * (1 - np.exp(-h.alpha * t))) / h.N  # T(t) of (37)
    grad = numdiff(lambda x: reduced_lagrangian(robot, x, dtau, q0, v0, h.N, w, qref, ctorque, d), U)
    scale = np.abs(grad).max()
    assert np.abs(grad - F * dtau).max() <= RTOL * scale, np.abs(grad - F * dtau).max() / scale


@pytest.mark.parametrize("backend", ["stacked", "per_stage"])
@pytest.mark.parametrize("constrained", [False, True])
def test_residual_is_lagrangian_gradient_arm_with_passive_joint(backend, constrained, rng):
    """Without C the fast (closed-form) path runs, with C the general one."""
    robot = planar_arm(4, passive=[3])
    w = {"q": np.array([1.0, 2.0, 0.5, 1.5]), "v": 0.1, "a": 0.005, "u": 1e-2}
    cons = [TorqueEqualityConstraint([1], 0.3)] if constrained else []
    problem = quadratic_problem(robot, np.zeros(4), w["q"], w["v"], w["a"], w["u"], Horizon(N=6, Tf=1.5, alpha=1.0),
                                constraints=cons)
    assert InverseDynamicsFormulation(problem).fast is not constrained
    q0, v0 = rng.standard_normal(4), rng.standard_normal(4)
    _check(robot, problem, w, np.zeros(4), q0, v0, 0.8, rng, ctorque=(1, 0.3) if constrained else None,
           backend=backend)


@pytest.mark.parametrize("path", ["fused", "numpy-fast", "constrained"])
def test_residual_with_disturbance_is_lagrangian_gradient(path, rng):
    """u = ID - d in the cost, the passive rows and C, on the fused, numpy fast and general paths."""
    robot = planar_arm(4, passive=[3])
    w = {"q": np.array([1.0, 2.0, 0.5, 1.5]), "v": 0.1, "a": 0.005, "u": np.array([1e-2, 2e-2, 5e-3, 1e-2])}
    constrained = path == "constrained"
    cons = [TorqueEqualityConstraint([1], 0.3)] if constrained else []
    problem = quadratic_problem(robot, np.zeros(4), w["q"], w["v"], w["a"], w["u"], Horizon(N=6, Tf=1.5, alpha=1.0),
                                constraints=cons)
    d = 3.0 * rng.standard_normal(4)
    q0, v0 = rng.standard_normal(4), rng.standard_normal(4)
    _check(robot, problem, w, np.zeros(4), q0, v0, 0.8, rng, ctorque=(1, 0.3) if constrained else None, d=d,
           path=path)


def test_residual_with_disturbance_floating_base(rng):
    """The Lie-group path with u = ID - d (d on the base's passive rows too)."""
    robot = floating_arm(2)
    qref = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    w = {"q": np.linspace(0.5, 2.0, robot.nv), "v": 0.2, "a": 0.05, "u": 1e-2}
    stage = Cost().configuration(w["q"], qref).velocity(w["v"]).acceleration(w["a"]).torque(w["u"])
    terminal = Cost(terminal=True).configuration(w["q"], qref).velocity(w["v"])
    problem = Problem(robot, stage, terminal, Horizon(N=5, Tf=0.5, alpha=2.0))
    q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    _check(robot, problem, w, qref, q0, rng.standard_normal(robot.nv), 0.6, rng, d=rng.standard_normal(robot.nv))


def test_disturbance_in_control_and_state_derivative(rng):
    robot = planar_arm(3, passive=[2])
    problem = quadratic_problem(robot, np.zeros(3), 1, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=1.0, alpha=None))
    f = InverseDynamicsFormulation(problem)
    U = rng.standard_normal(f.dim)
    q0, v0, tau, d = (rng.standard_normal(3) for _ in range(4))
    data = robot.create_data()
    u0 = pin.rnea(robot.model, data, q0, v0, U[:3]).copy()
    F0 = f.residual(U, 0.5, q0, v0)
    f.set_disturbance(d)
    np.testing.assert_allclose(f.control(U, q0, v0), u0 - d, atol=1e-12)  # (33) with u = ID - d
    np.testing.assert_allclose(f.state_derivative(U, q0, v0, tau), pin.aba(robot.model, data, q0, v0, tau + d),
                               atol=1e-12)
    tr = f.trajectory(U, 0.5, q0, v0)
    np.testing.assert_allclose(tr.u[0], u0 - d, atol=1e-12)
    assert not np.allclose(f.residual(U, 0.5, q0, v0), F0)
    f.set_disturbance(None)
    np.testing.assert_array_equal(f.residual(U, 0.5, q0, v0), F0)
    for bad, message in ((np.zeros(2), r"disturbance must have shape \(3,\), got \(2,\)"),
                         (np.array([0.0, np.nan, 0.0]), "disturbance contains NaN or inf")):
        with pytest.raises(ValueError, match=message):
            f.set_disturbance(bad)


def test_fast_and_general_paths_agree(rng):
    robot = planar_arm(5, passive=[1, 4])
    qref = rng.standard_normal(5)
    problem = quadratic_problem(robot, qref, 1.0, np.linspace(0.1, 0.5, 5), 0.01, 1e-3, Horizon(N=7, Tf=1.0, alpha=1.0))
    fast = InverseDynamicsFormulation(problem)
    general = InverseDynamicsFormulation(problem)
    general.fast = False
    assert fast.fast
    for _ in range(3):
        U, q0, v0 = rng.standard_normal(fast.dim), rng.standard_normal(5), rng.standard_normal(5)
        t = float(rng.uniform(0.1, 2.0))
        assert np.allclose(fast.residual(U, t, q0, v0), general.residual(U, t, q0, v0), rtol=1e-11, atol=1e-10)


def test_residual_is_lagrangian_gradient_fully_actuated(rng):
    robot = planar_arm(3)
    w = {"q": 1.0, "v": 0.1, "a": 0.1, "u": 0.01}
    problem = quadratic_problem(robot, np.zeros(3), 1.0, 0.1, 0.1, 0.01, Horizon(N=5, Tf=1.0, alpha=None))
    _check(robot, problem, w, np.zeros(3), rng.standard_normal(3), rng.standard_normal(3), 0.0, rng)


def test_residual_is_lagrangian_gradient_floating_base(rng):
    """Lie-group path: SE(3) base (passive), configuration cost on q ⊖ q_ref."""
    robot = floating_arm(2)
    qref = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    w = {"q": np.linspace(0.5, 2.0, robot.nv), "v": 0.2, "a": 0.05, "u": 1e-2}
    stage = Cost().configuration(w["q"], qref).velocity(w["v"]).acceleration(w["a"]).torque(w["u"])
    terminal = Cost(terminal=True).configuration(w["q"], qref).velocity(w["v"])
    problem = Problem(robot, stage, terminal, Horizon(N=5, Tf=0.5, alpha=2.0))
    q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    v0 = rng.standard_normal(robot.nv)
    _check(robot, problem, w, qref, q0, v0, 0.6, rng)


def test_rollout_and_control(rng):
    robot = planar_arm(3, passive=[2])
    problem = quadratic_problem(robot, np.zeros(3), 1, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=1.0, alpha=None))
    f = InverseDynamicsFormulation(problem)
    U = rng.standard_normal(f.dim)
    q0, v0 = rng.standard_normal(3), rng.standard_normal(3)
    traj = f.trajectory(U, 0.0, q0, v0)
    a = U.reshape(4, -1)[:, :3]
    assert np.allclose(traj.v[1:], v0 + 0.25 * np.cumsum(a, axis=0))  # (31)
    assert np.allclose(traj.q[1:], q0 + 0.25 * np.cumsum(traj.v[:-1], axis=0))  # (32)
    assert np.allclose(f.control(U, q0, v0), pin.rnea(robot.model, robot.create_data(), q0, v0, a[0]))  # (33)
    assert f.dim == 4 * (3 + 1)


# ---------------------------------------------------------------------------------------- contacts
def _psi_world(model, data, fid, p_ref, R_ref, kv, kq, surface):
    """Psi of (20) at a frame, from Pinocchio's frame kinematics (forwardKinematics(q, v, a) done)."""
    M = data.oMf[fid]
    vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
    acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
    out = [acc.linear + kv * vel.linear + kq * (M.translation - p_ref)]
    if surface:
        E = M.rotation @ R_ref.T
        err = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        out.append(acc.angular + kv * vel.angular + kq * err)
    return np.concatenate(out)


def reduced_lagrangian_contacts(robot, contacts, targets, U, dtau, q0, v0, N, w, refs, kv, kq, d=None):
    """(23) with the states eliminated, contacts included, written with plain per-stage Pinocchio calls.

    Stage block (a, f, eta, nu); f world-aligned at the contact points; cost on q in
    coordinates (the quaternion as numbers), on v, a, u - u_ref and f - f_ref.
    """
    model = robot.model.copy()
    fids = [model.addFrame(pin.Frame(f"c{k}", c.joint_id, c.placement, pin.FrameType.OP_FRAME))
            for k, c in enumerate(contacts)]
    data = model.createData()
    nv, npas = robot.nv, robot.n_passive
    nf = sum(c.dim for c in contacts)
    Us = U.reshape(N, nv + 2 * nf + npas)
    q, v = q0.copy(), v0.copy()
    total = 0.0
    for i in range(N):
        a, f, eta, nu = Us[i, :nv], Us[i, nv:nv + nf], Us[i, nv + nf:nv + 2 * nf], Us[i, nv + 2 * nf:]
        pin.forwardKinematics(model, data, q, v, a)
        pin.updateFramePlacements(model, data)
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        psi, k = [], 0
        for c, fid, (p_ref, R_ref) in zip(contacts, fids, targets):
            oMc = data.oMf[fid]
            lin = f[k:k + 3]
            ang = f[k + 3:k + 6] if c.dim == 6 else np.zeros(3)
            k += c.dim
            fext[c.joint_id] = fext[c.joint_id] + c.placement.act(pin.Force(oMc.rotation.T @ lin,
                                                                             oMc.rotation.T @ ang))
            psi.append(_psi_world(model, data, fid, p_ref, R_ref, kv, kq, c.dim == 6))
        u = pin.rnea(model, data, q, v, a, pin.StdVec_Force(fext)).copy()
        if d is not None:
            u -= d
        eq, eu, ef = q - refs["q"], u - refs["u"], f - refs["f"]
        L = 0.5 * (w["q"] * eq) @ eq + 0.5 * (w["v"] * v) @ v + 0.5 * (w["a"] * a) @ a
        L += 0.5 * (w["u"] * eu) @ eu + 0.5 * (w["f"] * ef) @ ef
        L += nu @ u[robot.passive_dofs] + eta @ np.concatenate(psi)
        total += L * dtau
        q, v = pin.integrate(robot.model, q, v * dtau), v + a * dtau
    eq = q - refs["q"]
    return total + 0.5 * (w["q"] * eq) @ eq + 0.5 * (w["v"] * v) @ v


@pytest.mark.parametrize("path", ["compiled", "numpy"])
@pytest.mark.parametrize("surface, disturbed", [(False, False), (True, False), (False, True)],
                         ids=["point-contacts", "surface-contact", "point-contacts-disturbance"])
def test_residual_is_lagrangian_gradient_with_contacts_floating_base(surface, disturbed, path, rng):
    """ID residual with contacts (forces, Baumgarte rows, multipliers) on an SE(3) base, on both paths; with
    a disturbance d, u = ID - d."""
    from idmpc.problem.contacts import Baumgarte, PointContact, SurfaceContact
    from tests.formulation.test_contacts import OFFSET, contact_robot

    robot = contact_robot()
    first = SurfaceContact("tip", offset=OFFSET) if surface else PointContact("tip", offset=[0.01, 0.02, 0.03])
    contacts = [first, PointContact("corner")]
    nf = sum(c.dim for c in contacts)
    kv, kq = 3.0, 7.0
    qref = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    w = {"q": np.linspace(0.5, 2.0, robot.nq), "v": 0.2, "a": 0.05, "u": 1e-2, "f": np.linspace(1e-3, 1e-2, nf)}
    refs = {"q": qref, "u": rng.standard_normal(robot.nv), "f": rng.standard_normal(nf)}
    stage = (Cost().configuration(w["q"], qref, mode="coordinates").velocity(w["v"]).acceleration(w["a"])
             .torque(w["u"], refs["u"]).contact_force(w["f"], refs["f"]))
    terminal = Cost(terminal=True).configuration(w["q"], qref, mode="coordinates").velocity(w["v"])
    N = 4
    problem = Problem(robot, stage, terminal, Horizon(N=N, Tf=0.4, alpha=2.0), contacts=contacts,
                      baumgarte=Baumgarte(k_v=kv, k_q=kq))
    f = InverseDynamicsFormulation(problem)
    assert f._kern is not None
    if path == "numpy":
        f._kern = None
    q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    v0 = rng.standard_normal(robot.nv)
    qt = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    f.set_contact_targets(qt)
    p_ref, R_ref = f.contact_targets
    targets = [(p_ref[0], R_ref[0] if surface else None), (p_ref[1], None)]
    d = rng.standard_normal(robot.nv) if disturbed else None
    f.set_disturbance(d)
    t = 0.7
    U = 0.5 * rng.standard_normal(f.dim)
    F = f.residual(U, t, q0, v0)
    dtau = 0.4 * (1 - np.exp(-2.0 * t)) / N
    grad = numdiff(lambda x: reduced_lagrangian_contacts(robot, contacts, targets, x, dtau, q0, v0, N, w, refs,
                                                         kv, kq, d), U)
    scale = np.abs(grad).max()
    err = np.abs(grad - F * dtau).max() / scale
    assert err <= RTOL, err
    comps = f.split_residual_norms(F)
    assert {"total", "stationarity", "baumgarte", "without_baumgarte"} <= set(comps)
    assert np.isclose(comps["total"] ** 2, comps["baumgarte"] ** 2 + comps["without_baumgarte"] ** 2)


# ---------------------------------------------------------------------------------------- compiled contact path
def _contact_case(kind, rng, N=5):
    """A problem with contacts for the compiled-vs-numpy checks: robot, problem, (q0, v0) sampler."""
    from idmpc.problem.contacts import Baumgarte, PointContact, SurfaceContact
    from tests.formulation.test_contacts import OFFSET, contact_robot

    if kind == "vector-space":
        robot = planar_arm(3, passive=[1])
        contacts = [PointContact("tip", offset=[0.02, 0.0, -0.03]), PointContact("link2")]
    else:
        robot = contact_robot()
        first = SurfaceContact("tip", offset=OFFSET) if kind == "surface" else PointContact("tip", offset=[0.01, 0.02,
                                                                                                      0.03])
        contacts = [first, PointContact("corner")]
        if kind == "same-joint":
            contacts.append(PointContact("tip", offset=[-0.03, 0.01, 0.05], name="tip2"))
    nf = sum(c.dim for c in contacts)
    qref = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    coord = {"mode": "coordinates"} if not robot.is_vector_space else {}

    def vref(t, n=robot.nv):
        return np.sin(t + np.arange(n))

    stage = (Cost().configuration(np.linspace(0.5, 2.0, robot.nq), qref, **coord)
             .configuration(0.3, lambda t, q=qref: q + 0.1 * np.sin(t), **coord)
             .velocity(np.linspace(0.1, 0.3, robot.nv), vref).acceleration(0.05)
             .torque(1e-2, rng.standard_normal(robot.nv)).contact_force(np.linspace(1e-3, 1e-2, nf),
                                                                        rng.standard_normal(nf)))
    terminal = Cost(terminal=True).configuration(2.0, qref, **coord).velocity(0.2, vref)
    problem = Problem(robot, stage, terminal, Horizon(N=N, Tf=0.4, alpha=2.0), contacts=contacts,
                      baumgarte=Baumgarte(k_v=3.0, k_q=7.0))

    def state():
        q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
        return q0, rng.standard_normal(robot.nv)
    return robot, problem, state


@pytest.mark.parametrize("kind", ["point", "surface", "same-joint", "vector-space"])
def test_compiled_contact_residual_matches_numpy(kind, rng):
    """The compiled contact residual against the whole-horizon numpy residual (itself checked against (23) above)."""
    _, problem, state = _contact_case(kind, rng)
    f = InverseDynamicsFormulation(problem)
    assert f._kern is not None
    f.set_contact_targets(state()[0])
    f.targets.p_ref = f.targets.p_ref + 0.1 * rng.standard_normal(f.targets.p_ref.shape)
    for _ in range(3):
        q0, v0 = state()
        U = rng.standard_normal(f.dim)
        t = float(rng.uniform(0.05, 2.0))
        F1, F0 = f.residual(U, t, q0, v0), f._residual_numpy(U, t, q0, v0)
        assert np.abs(F1 - F0).max() <= 1e-11 * max(1.0, np.abs(F0).max())
        assert np.array_equal(F1, f.residual(U.copy(), t, q0.copy(), v0.copy()))  # no state kept between calls


def test_compiled_contact_residual_anymal(rng):
    """The experiment's problem (free flyer, 4 point feet, time-varying references) on both paths."""
    from idmpc.experiments import anymal as exp
    from idmpc.robot.anymal import anymal, standing_configuration

    robot = anymal()
    q0 = standing_configuration(robot=robot)
    problem, refs = exp.build_problem(exp.AnymalSettings(N=6), robot, q0)
    f = InverseDynamicsFormulation(problem)
    assert f._kern is not None
    f.set_contact_targets(q0)
    for t in (0.5, 2.7, 3.1):
        U = 0.3 * rng.standard_normal(f.dim)
        U.reshape(f.N, f.nx)[:, f.nv:f.nv + f.nf] += refs["f_ref"]
        q = pin.integrate(robot.model, q0, 0.05 * rng.standard_normal(robot.nv))
        v = 0.2 * rng.standard_normal(robot.nv)
        F1, F0 = f.residual(U, t, q, v), f._residual_numpy(U, t, q, v)
        assert np.abs(F1 - F0).max() <= 1e-11 * max(1.0, np.abs(F0).max())


def test_compiled_contact_path_falls_back_outside_its_scope(rng):
    """Multi-dof non-root joints, Lie-group difference costs, full weights and constraints keep the numpy path."""
    from idmpc.problem.contacts import Baumgarte, PointContact
    from tests.formulation.test_contacts import contact_robot
    from tests.stage.test_contact_kinematics import spherical_robot

    def problem(robot, stage, constraints=()):
        return Problem(robot, stage, Cost(terminal=True).velocity(0.1), Horizon(N=3, Tf=0.3, alpha=None),
                       contacts=[PointContact("tip")], baumgarte=Baumgarte(k_v=3.0, k_q=7.0),
                       constraints=list(constraints))

    base = Cost().velocity(0.1).acceleration(0.01)
    r = contact_robot()
    cases = [problem(spherical_robot(), Cost().velocity(0.1).acceleration(0.01)),
             problem(r, Cost().velocity(0.1).acceleration(0.01).configuration(1.0)),  # q ⊖ q_ref
             problem(r, Cost().velocity(np.eye(r.nv) + 0.1).acceleration(0.01)),  # a full weight
             problem(r, base, [TorqueEqualityConstraint(["j2"], 0.3)])]
    for p in cases:
        f = InverseDynamicsFormulation(p)
        assert f._kern is None
        q0 = pin.randomConfiguration(p.robot.model, -np.ones(p.robot.nq), np.ones(p.robot.nq))
        F = f.residual(0.1 * rng.standard_normal(f.dim), 0.2, q0, rng.standard_normal(p.robot.nv))
        assert np.all(np.isfinite(F))
