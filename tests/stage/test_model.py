"""StageModel: the stage torque u = ID - d with a constant generalized disturbance d."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.problem import Cost, Horizon, Problem
from idmpc.problem.contacts import PointContact
from idmpc.stage import StageModel
from idmpc.utils.numdiff import numdiff
from tests.stage.test_contact_kinematics import contact_problem


def _arm_problem(N=4):
    robot = planar_arm(3, passive=[2])
    stage = Cost().configuration(1.0, np.zeros(3)).velocity(0.1).acceleration(0.01).torque(1e-3)
    return robot, Problem(robot, stage, Cost(terminal=True).velocity(0.1), Horizon(N=N, Tf=1.0, alpha=None))


def _stages(robot, N, nf, rng):
    Q = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(N)])
    return Q, rng.standard_normal((N, robot.nv)), rng.standard_normal((N, robot.nv)), rng.standard_normal((N, nf))


@pytest.mark.parametrize("contacts", [False, True], ids=["no-contacts", "point-contacts"])
def test_disturbance_offsets_the_stage_torque_only(contacts, rng):
    """values, linearize and control return ID - d; Psi and the Jacobians are those without d."""
    robot, problem = contact_problem(False) if contacts else _arm_problem()
    N = problem.horizon.N
    sm = StageModel(problem, N)
    Q, V, A, F = _stages(robot, N, sm.nf, rng)
    if contacts:
        sm.targets.fix(Q[0])
        assert sm.lin is not None  # the compiled contact path is the one exercised
    u0, psi0 = sm.values(Q, V, A, F)
    lin0 = sm.linearize(Q, V, A, F)
    c0 = sm.control(Q[0], V[0], A[0], F[0] if sm.nf else None)
    if not contacts:  # the torque itself against Pinocchio's rnea
        data = robot.create_data()
        np.testing.assert_allclose(u0, [pin.rnea(robot.model, data, *x) for x in zip(Q, V, A)], atol=1e-10)
    d = rng.standard_normal(robot.nv)
    sm.set_disturbance(d)
    u, psi = sm.values(Q, V, A, F)
    np.testing.assert_allclose(u, u0 - d, atol=1e-12)
    np.testing.assert_array_equal(psi, psi0)
    lin = sm.linearize(Q, V, A, F)
    np.testing.assert_allclose(lin[0], lin0[0] - d, atol=1e-12)
    for got, ref in zip(lin[1:], lin0[1:]):
        np.testing.assert_array_equal(got, ref)
    np.testing.assert_allclose(sm.control(Q[0], V[0], A[0], F[0] if sm.nf else None), c0 - d, atol=1e-12)
    sm.set_disturbance(None)
    np.testing.assert_array_equal(sm.values(Q, V, A, F)[0], u0)


@pytest.mark.parametrize("contacts", [False, True], ids=["no-contacts", "point-contacts"])
def test_jacobian_with_disturbance_matches_central_differences(contacts, rng):
    """d is a constant parameter: Ju of u = ID - d against central differences of the one-stage u in
    (q on its Lie group, v, a, f)."""
    robot, problem = contact_problem(False) if contacts else _arm_problem()
    N = problem.horizon.N
    sm = StageModel(problem, N)
    Q, V, A, F = _stages(robot, N, sm.nf, rng)
    if contacts:
        sm.targets.fix(Q[0])
    sm.set_disturbance(rng.standard_normal(robot.nv))
    _u, _psi, Ju, _Jpsi = sm.linearize(Q, V, A, F)
    nv = robot.nv
    for i in range(N):
        f = F[i] if sm.nf else None
        fd = [numdiff(lambda x: sm.control(x, V[i], A[i], f), Q[i], model=robot.model),
              numdiff(lambda x: sm.control(Q[i], x, A[i], f), V[i]),
              numdiff(lambda x: sm.control(Q[i], V[i], x, f), A[i])]
        if sm.nf:
            fd.append(numdiff(lambda x: sm.control(Q[i], V[i], A[i], x), F[i]))
        fd = np.concatenate(fd, axis=1)
        assert fd.shape == Ju[i].shape == (nv, 3 * nv + sm.nf)
        np.testing.assert_allclose(Ju[i], fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("contacts", [False, True], ids=["no-contacts", "point-contacts"])
def test_a_bound_disturbance_is_read_at_each_linearization(contacts, rng):
    """bind_disturbance: the caller's array, changed in place, is read by the next linearize (and
    refresh_disturbance); the values until then use the d of the last one; the torques equal those of
    set_disturbance with the same d."""
    robot, problem = contact_problem(False) if contacts else _arm_problem()
    N = problem.horizon.N
    sm, ref = StageModel(problem, N), StageModel(problem, N)
    Q, V, A, F = _stages(robot, N, sm.nf, rng)
    if contacts:
        sm.targets.fix(Q[0])
        ref.targets.fix(Q[0])
    d = rng.standard_normal(robot.nv)
    sm.bind_disturbance(d)
    for _ in range(2):
        ref.set_disturbance(d.copy())
        np.testing.assert_array_equal(sm.linearize(Q, V, A, F)[0], ref.linearize(Q, V, A, F)[0])
        np.testing.assert_array_equal(sm.values(Q, V, A, F)[0], ref.values(Q, V, A, F)[0])
        d_old = d.copy()
        d += rng.standard_normal(robot.nv)  # the owner's update, in place
        np.testing.assert_array_equal(sm.values(Q, V, A, F)[0], ref.values(Q, V, A, F)[0])  # d_old still
        np.testing.assert_allclose(sm.control(Q[0], V[0], A[0], F[0] if sm.nf else None),
                                   ref.control(Q[0], V[0], A[0], F[0] if sm.nf else None) + d_old - d, atol=1e-12)
    sm.refresh_disturbance()
    ref.set_disturbance(d.copy())
    np.testing.assert_array_equal(sm.values(Q, V, A, F)[0], ref.values(Q, V, A, F)[0])


def test_disturbance_bad_input():
    robot, problem = _arm_problem()
    sm = StageModel(problem, 4)
    for bad, message in ((np.zeros(2), r"disturbance must have shape \(3,\), got \(2,\)"),
                         (np.array([0.0, np.inf, 0.0]), "disturbance contains NaN or inf")):
        with pytest.raises(ValueError, match=message):
            sm.set_disturbance(bad)
    assert sm.disturbance is None


def test_surface_contact_rows_match_central_differences(rng):
    """A surface contact (6 rows, a wrench) before a point contact: Psi of values and of linearize agree
    (the numpy stack's rows and the compiled kernel's), and Ju, Jpsi against central differences of the
    stage's values in (q on its Lie group, v, a, f)."""
    robot, problem = contact_problem(True)
    N = problem.horizon.N
    sm = StageModel(problem, N)
    assert sm.lin is None and sm.nf == 9
    Q, V, A, F = _stages(robot, N, sm.nf, rng)
    sm.targets.fix(Q[0])
    sm.targets.R_ref = sm.targets.R_ref @ pin.exp3(np.array([0.1, -0.2, 0.15]))  # a nonzero rotation error
    u, psi, Ju, Jpsi = sm.linearize(Q, V, A, F)
    u1, psi1 = sm.values(Q, V, A, F)
    np.testing.assert_allclose(u1, u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(psi1, psi, rtol=1e-12, atol=1e-12)
    one = StageModel(problem, 1)
    one.targets.p_ref, one.targets.R_ref = sm.targets.p_ref, sm.targets.R_ref
    for i in range(N):
        def rows(q, v, a, f):
            u_, psi_ = one.values(q[None], v[None], a[None], f[None])
            return np.concatenate([u_[0], psi_[0]])
        fd = np.concatenate([numdiff(lambda x: rows(x, V[i], A[i], F[i]), Q[i], model=robot.model),
                             numdiff(lambda x: rows(Q[i], x, A[i], F[i]), V[i]),
                             numdiff(lambda x: rows(Q[i], V[i], x, F[i]), A[i]),
                             numdiff(lambda x: rows(Q[i], V[i], A[i], x), F[i])], axis=1)
        J = np.concatenate([Ju[i], Jpsi[i]])
        np.testing.assert_allclose(J, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("max_nv", [3 * 16, 3 * 3, 3])
def test_values_without_contacts_in_pieces_are_per_stage_rnea(max_nv, rng, monkeypatch):
    """Without contacts the values come from rnea on horizon models of several stages' copies, split into
    balanced pieces within HORIZON_DATA_MAX_NV (one piece, 3 + 3 + 2 + 2 stages, one per stage): each
    stage's u is Pinocchio's rnea of that stage alone, to rounding."""
    import idmpc.stage.dynamics as dynamics
    monkeypatch.setattr(dynamics, "HORIZON_DATA_MAX_NV", max_nv)
    robot, problem = _arm_problem(N=10)
    sm = StageModel(problem, 10)
    sizes = [e - s for s, e, *_ in sm.values_pieces]
    assert sum(sizes) == 10 and max(sizes) - min(sizes) <= 1 and max(sizes) == min(10, max_nv // robot.nv)
    Q, V, A, F = _stages(robot, 10, 0, rng)
    u, _ = sm.values(Q, V, A, F)
    d = robot.create_data()
    for i in range(10):
        np.testing.assert_allclose(u[i], pin.rnea(robot.model, d, Q[i], V[i], A[i]), atol=1e-12)


@pytest.mark.parametrize("N", [1, 7])
def test_compiled_contact_linearization_on_any_number_of_stages(N, rng):
    """The compiled stages (their Pinocchio calls into a few Data, each compiled call reading several) against
    the numpy stack, on every leading block of n <= N stage rows (N not a multiple of the batch)."""
    from idmpc.stage.model import DATA_BATCH, ContactLinearization, stack_jacobians
    from idmpc.stage.contact_kinematics import ContactDynamicsStack
    from tests.formulation.test_contacts import contact_robot

    robot = contact_robot()
    contacts = Problem(robot, Cost(), Cost(terminal=True),
                       contacts=[PointContact("tip", offset=[0.01, 0.02, 0.03]), PointContact("corner")]).contacts
    assert N == 1 or N % DATA_BATCH
    lin = ContactLinearization.build(robot, contacts, N, ContactDynamicsStack(robot, contacts, N))
    assert lin is not None
    Q, V, A, F = _stages(robot, N, lin.nf, rng)
    P = rng.standard_normal((N, 2, 3))
    for n in range(1, N + 1):
        got = lin.linearize(Q[:n], V[:n], A[:n], F[:n], P[:n], 3.0, 7.0) + lin.values(Q[:n], V[:n], A[:n], F[:n],
                                                                                      P[:n], 3.0, 7.0)
        cd = ContactDynamicsStack(robot, contacts, n)
        cd.compute(Q[:n], V[:n], A[:n], F[:n])
        psi, Ju, Jpsi = stack_jacobians(cd, F[:n], P[:n], None, 3.0, 7.0)
        for a, b in zip(got, (cd.tau, psi, Ju, Jpsi, cd.tau, psi)):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, float(np.abs(b).max())))
