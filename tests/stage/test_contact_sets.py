"""Per-stage contact sets of the stage layer: stages with four, two or no contacts in one horizon.

The grouped evaluation (one evaluator per set, the compiled in-place path on ANYmal) against the numpy
reference of each set (a :class:`ContactDynamicsStack` of that set's contacts with
:func:`~idmpc.stage.model.stack_jacobians`) and against central differences of the stage values
(configurations perturbed through pin.integrate); the numpy fallback (a surface contact) likewise.
"""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.experiments.anymal import AnymalSettings, build_problem
from idmpc.robot.anymal import anymal, standing_configuration
from idmpc.stage import ContactDynamicsStack, StageModel, contact_sets
from idmpc.stage.model import stack_jacobians
from idmpc.utils.numdiff import numdiff
from tests.stage.test_contact_kinematics import contact_problem

DIAGONAL = ["LF_FOOT", "RH_FOOT"]


def anymal_problem(N):
    robot = anymal()
    q0 = standing_configuration(robot=robot)
    problem, _refs = build_problem(AnymalSettings(N=N), robot, q0)
    return robot, problem, q0


def switching_sets(problem):
    """Four contacts, the two diagonal feet (LF, RH) twice, none, four."""
    names = [c.name for c in problem.contacts]
    return [names, DIAGONAL, DIAGONAL, [], names]


def random_stages(robot, N, nf, rng, q0=None):
    m = robot.model
    if q0 is None:
        Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
    else:  # near a configuration (ANYmal's standing one: its feet where the targets are)
        Q = np.array([pin.integrate(m, q0, 0.1 * rng.standard_normal(m.nv)) for _ in range(N)])
    return Q, rng.standard_normal((N, m.nv)), rng.standard_normal((N, m.nv)), 10.0 * rng.standard_normal((N, nf))


def _reference(robot, problem, sm, Q, V, A, F):
    """Per stage, the numpy stack of the stage's active contacts alone: (u, Psi, Ju, Jpsi) in the problem's
    layout (zero on the inactive contacts), without sharing the grouped code."""
    N, nv, nf = sm.N, sm.nv, sm.nf
    nz = 3 * nv + nf
    P, R = sm.stage_targets()
    dims = [c.dim for c in problem.contacts]
    starts = np.concatenate([[0], np.cumsum(dims)[:-1]])
    surf_index = np.cumsum([d == 6 for d in dims]) - 1
    bg = problem.baumgarte
    u, psi = np.zeros((N, nv)), np.zeros((N, nf))
    Ju, Jpsi = np.zeros((N, nv, nz)), np.zeros((N, nf, nz))
    data = robot.create_data()
    for i in range(N):
        S = np.flatnonzero(sm.active[i])
        if not S.size:
            u[i] = pin.rnea(robot.model, data, Q[i], V[i], A[i])
            dq, dv, M = pin.computeRNEADerivatives(robot.model, data, Q[i], V[i], A[i])
            Ju[i, :, :nv], Ju[i, :, nv:2 * nv], Ju[i, :, 2 * nv:3 * nv] = dq, dv, M
            continue
        cols = np.concatenate([np.arange(starts[c], starts[c] + dims[c]) for c in S])
        zc = np.concatenate([np.arange(3 * nv), 3 * nv + cols])
        cd = ContactDynamicsStack(robot, [problem.contacts[c] for c in S], 1)
        Fi = F[i:i + 1, cols]
        cd.compute(Q[i:i + 1], V[i:i + 1], A[i:i + 1], Fi)
        surf = [surf_index[c] for c in S if dims[c] == 6]
        Ri = R[i:i + 1, surf] if surf else None
        p, ju, jp = stack_jacobians(cd, Fi, np.ascontiguousarray(P[i:i + 1, S]), Ri, bg.k_v, bg.k_q)
        u[i], psi[i, cols] = cd.tau[0], p[0]
        Ju[i][np.ix_(np.arange(nv), zc)] = ju[0]
        Jpsi[i][np.ix_(cols, zc)] = jp[0]
    return u, psi, Ju, Jpsi


def _finite_differences(robot, sm, Q, V, A, F, i):
    """d[u_i, Psi_i]/d(q_i, v_i, a_i, f_i) by central differences of the grouped values (q_i through
    pin.integrate)."""
    def rows(q, v, a, f):
        Qp, Vp, Ap, Fp = Q.copy(), V.copy(), A.copy(), F.copy()
        Qp[i], Vp[i], Ap[i], Fp[i] = q, v, a, f
        u, psi = sm.values(Qp, Vp, Ap, Fp)
        return np.concatenate([u[i], psi[i]])
    return np.concatenate([numdiff(lambda x: rows(x, V[i], A[i], F[i]), Q[i], model=robot.model),
                           numdiff(lambda x: rows(Q[i], x, A[i], F[i]), V[i]),
                           numdiff(lambda x: rows(Q[i], V[i], x, F[i]), A[i]),
                           numdiff(lambda x: rows(Q[i], V[i], A[i], x), F[i])], axis=1)


def _check_switching_horizon(robot, problem, sm, Q, V, A, F):
    N, nv = sm.N, sm.nv
    got = sm.linearize(Q, V, A, F)
    ref = _reference(robot, problem, sm, Q, V, A, F)
    for a, b, what in zip(got, ref, ("u", "Psi", "Ju", "Jpsi")):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(b).max()), err_msg=what)
    u, psi = sm.values(Q, V, A, F)
    np.testing.assert_allclose(u, got[0], rtol=1e-11, atol=1e-11 * np.abs(u).max())
    np.testing.assert_allclose(psi, got[1], rtol=1e-11, atol=1e-11 * max(1.0, np.abs(psi).max()))
    off = sm.active_forces
    for i in range(N):
        # an inactive force does not enter u, its rows of Psi are zero
        assert not got[2][i, :, 3 * nv:][:, ~off[i]].any() and not got[1][i, ~off[i]].any()
        fd = _finite_differences(robot, sm, Q, V, A, F, i)
        J = np.concatenate([got[2][i], got[3][i]])
        np.testing.assert_allclose(J, fd, atol=2e-6 * max(1.0, np.abs(fd).max()), err_msg=f"stage {i}")


def test_anymal_switching_horizon_against_the_reference_and_finite_differences(rng):
    """ANYmal, stages with four contacts, the two diagonal feet, none, four: u, Psi and their Jacobians
    (compiled in-place path, grouped by set) against each set's numpy stack and central differences."""
    robot, problem, q0 = anymal_problem(5)
    sm = StageModel(problem, 5)
    sm.set_contact_sets(switching_sets(problem))
    assert sm.lin is not None and not sm.uniform
    assert [ev.lin is not None for ev, _ in sm.groups] == [True, True, False]  # the empty set: rnea per stage
    Q, V, A, F = random_stages(robot, 5, sm.nf, rng, q0)
    sm.targets.fix(q0)
    P = sm.stage_targets()[0] + 0.01 * rng.standard_normal((5, 4, 3))  # a target of its own at every stage
    sm.set_contact_targets(P)
    _check_switching_horizon(robot, problem, sm, Q, V, A, F)


def test_surface_contact_switching_horizon_on_the_numpy_path(rng):
    """The numpy fallback (a surface contact) with per-stage sets and per-stage targets, R_ref included."""
    robot, problem = contact_problem(True, N=4)
    sm = StageModel(problem, 4)
    sm.set_contact_sets([["tip", "corner"], ["tip"], ["corner"], []])
    Q, V, A, F = random_stages(robot, 4, sm.nf, rng)
    sm.targets.fix(Q[0])
    P, R = sm.stage_targets()
    R = np.array([R[0, 0] @ pin.exp3(0.1 * rng.standard_normal(3)) for _ in range(4)])[:, None]
    sm.set_contact_targets(P + 0.05 * rng.standard_normal(P.shape), R)
    _check_switching_horizon(robot, problem, sm, Q, V, A, F)


def test_switching_reuses_one_evaluator_per_set_and_the_default_is_unchanged(rng):
    """A set's evaluator is built at its first use and kept; all contacts again gives the default path's
    numbers bit for bit, and the control (33) uses stage 0's set."""
    robot, problem, q0 = anymal_problem(5)
    sm = StageModel(problem, 5)
    Q, V, A, F = random_stages(robot, 5, sm.nf, rng, q0)
    sm.targets.fix(q0)
    default = sm.linearize(Q, V, A, F)
    sets = switching_sets(problem)
    sm.set_contact_sets(sets)
    first = {ev.S: ev for ev, _ in sm.groups}
    sm.set_contact_sets(sets[::-1])  # the same sets on other stages, in other group sizes
    assert {ev.S: ev for ev, _ in sm.groups} == first
    assert all(first[S] is ev for ev, _ in sm.groups for S in [ev.S])
    sm.linearize(Q, V, A, F)
    assert first[(0, 1, 2, 3)].lin is sm.lin  # every contact: the default path's evaluator
    sm.set_contact_sets(None)
    assert sm.uniform
    for a, b in zip(sm.linearize(Q, V, A, F), default):
        np.testing.assert_array_equal(a, b)
    sm.set_contact_sets([DIAGONAL, [], [], [], []])
    names = [c.name for c in problem.contacts]
    S = [names.index(n) for n in DIAGONAL]
    expect = pin.rnea(robot.model, robot.create_data(), Q[0], V[0], A[0]) - _contact_torque(robot, problem, Q[0],
                                                                                           F[0], S)
    np.testing.assert_allclose(sm.control(Q[0], V[0], A[0], F[0]), expect, atol=1e-9 * np.abs(expect).max())


def test_a_recurring_table_reuses_its_groups_and_gives_the_same_numbers(rng):
    """A table seen before gets its groups back (the same objects) and the same linearisation, bit for bit,
    after another table in between; a full cache starts afresh."""
    from idmpc.stage import model as stage_model
    robot, problem, q0 = anymal_problem(5)
    sm = StageModel(problem, 5)
    Q, V, A, F = random_stages(robot, 5, sm.nf, rng, q0)
    sm.targets.fix(q0)
    sets = switching_sets(problem)
    sm.set_contact_sets(sets)
    groups, first = sm._groups, sm.linearize(Q, V, A, F)
    first = [np.copy(x) for x in first]
    sm.set_contact_sets(sets[::-1])
    assert sm._groups is not groups
    sm.linearize(Q, V, A, F)
    sm.set_contact_sets(sets)
    assert sm._groups is groups
    for a, b in zip(sm.linearize(Q, V, A, F), first):
        np.testing.assert_array_equal(a, b)
    names = [c.name for c in problem.contacts]
    for k in range(stage_model.GROUP_CACHE):  # more tables than the cache keeps
        sm.set_contact_sets([names if (k >> i) & 1 else DIAGONAL for i in range(5)] if k < 32 else
                            [names if (k >> i) & 1 else [] for i in range(5)])
    assert len(sm._group_cache) <= stage_model.GROUP_CACHE
    sm.set_contact_sets(sets)
    for a, b in zip(sm.linearize(Q, V, A, F), first):
        np.testing.assert_array_equal(a, b)


def _contact_torque(robot, problem, q, f, S):
    """sum_c J_c(q)ᵀ f_c over the point contacts S (world-aligned forces): Pinocchio's joint Jacobians
    (LOCAL_WORLD_ALIGNED) moved to the contact points."""
    m, data = robot.model, robot.create_data()
    pin.computeJointJacobians(m, data, q)
    out = np.zeros(robot.nv)
    for c in S:
        contact = problem.contacts[c]
        Jj = pin.getJointJacobian(m, data, contact.joint_id, pin.LOCAL_WORLD_ALIGNED)
        oMj = data.oMi[contact.joint_id]
        r = (oMj * contact.placement).translation - oMj.translation
        out += (Jj[:3] - pin.skew(r) @ Jj[3:]).T @ f[3 * c:3 * c + 3]
    return out


def test_bad_contact_sets_and_targets():
    robot, problem = contact_problem(False, N=3)
    sm = StageModel(problem, 3)
    cases = [(np.ones((2, 2), dtype=bool), ValueError, r"contact sets have shape \(2, 2\); expected \(N, n_contacts\) "
                                                       r"= \(3, 2\)"),
             (np.ones((3, 2)), TypeError, "must be boolean"),
             ([["tip"], ["corner"]], ValueError, "contact sets given for 2 stages; the horizon has N = 3 stages"),
             ([["tip"], ["toe"], []], ValueError, "stage 1: unknown contact 'toe' \\(the problem's contacts: 'tip', "
                                                  "'corner'\\)"),
             ([["tip"], "corner", []], TypeError, "stage 1's contact set must be a sequence of contact names"),
             ("tip", TypeError, "one sequence of contact names per stage")]
    for bad, kind, message in cases:
        with pytest.raises(kind, match=message):
            sm.set_contact_sets(bad)
        with pytest.raises(kind, match=message):
            contact_sets(problem.contacts, 3, bad)
    assert sm.uniform
    for bad, message in ((np.zeros((2, 2, 3)), r"p_ref has shape \(2, 2, 3\); expected \(N, n_contacts, 3\) = "
                                                r"\(3, 2, 3\)"),
                         (np.full((2, 3), np.nan), "p_ref contains NaN or inf")):
        with pytest.raises(ValueError, match=message):
            sm.set_contact_targets(bad)
    with pytest.raises(ValueError, match="R_ref given but the problem has no surface contact"):
        sm.set_contact_targets(np.zeros((2, 3)), np.eye(3)[None])
    with pytest.raises(ValueError, match="the contact targets are not fixed yet"):
        sm.stage_targets()
