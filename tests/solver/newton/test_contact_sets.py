"""NewtonRiccati on a horizon whose stages carry different contact sets (ANYmal: four feet, the two diagonal
feet, none, four): the KKT blocks against central differences, the step against a dense solve of the
system without the inactive forces, a converged solve, the warm start across a switch, bad input."""

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem.contacts import gravity_forces
from idmpc.solver.newton import NewtonRiccati, condense, riccati_step
from tests.solver.newton.test_solver import _cost_gradient, _dense_kkt, _stage_jacobians, _terms
from tests.stage.test_contact_sets import DIAGONAL, anymal_problem, switching_sets

T = 2.5  # during the twist's reference: dtau > 0


def _switching(N=5):
    robot, problem, q0 = anymal_problem(N)
    s = NewtonRiccati(problem)
    s.set_contact_sets(switching_sets(problem))
    s.stages.targets.fix(q0)
    return robot, problem, q0, s


def _iterate(robot, s, q0, rng):
    """A random infeasible iterate near standing, the inactive forces zero."""
    m, N = robot.model, s.N
    X = np.array([np.concatenate([pin.integrate(m, q0, 0.05 * rng.standard_normal(m.nv)),
                                  0.1 * rng.standard_normal(m.nv)]) for _ in range(N + 1)])
    A = 0.5 * rng.standard_normal((N, m.nv))
    F = np.where(s.stages.active_forces, 100.0 + 10.0 * rng.standard_normal((N, s.nf)), 0.0)
    q = pin.integrate(m, q0, 0.02 * rng.standard_normal(m.nv))
    return X, A, F, q, 0.1 * rng.standard_normal(m.nv)


def test_kkt_blocks_of_a_switching_horizon_match_finite_differences(rng):
    """The cost gradient, the stage constraints' Jacobian [C_x, C_w] and the dynamics' rows, Ju and the
    Gauss-Newton Hessian on the active variables, against central differences (pin.integrate); an inactive
    contact's rows are f_c = 0 and its force adds nothing to the cost."""
    robot, problem, q0, s = _switching()
    N, nv, nf, nx = s.N, s.nv, s.nf, 2 * s.nv
    X, A, F, q, v = _iterate(robot, s, q0, rng)
    b = s.linearize(T, X, A, q, v, F)
    nX = (N + 1) * nx
    assert b.cost == pytest.approx(s.cost(T, X, A, F), rel=1e-13)
    expect, grad = _cost_gradient(s, b, T, X, A, F)
    np.testing.assert_allclose(expect, grad, rtol=1e-6, atol=1e-7 * np.abs(grad).max())
    # at a zero inactive force the cost does not change with it: the force term's reference is zero there
    # (with the problem's reference, -W_f f_ref would be O(Q_f |f_ref|) = O(1e-2) here)
    active = s.stages.active_forces
    gF = grad[nX + N * nv:].reshape(N, nf)
    assert np.abs(gF[~active]).max() <= 1e-9
    assert np.abs(b.g[:, nx + nv:][~active]).max() == 0.0
    d0, d, c = s.constraints(T, X, A, q, v, F)
    np.testing.assert_allclose(b.d, d, atol=1e-14)
    np.testing.assert_allclose(b.c, c, atol=1e-12)
    nr = b.c.shape[1]
    Bfull = np.zeros((nx, nv + nf))
    Bfull[nv:, :nv] = b.dtau * np.eye(nv)
    for i in range(N):
        Jz, Jr = _stage_jacobians(s, T, X, A, F, q, v, i)
        C = np.concatenate([b.Cx[i], b.Cw[i]], axis=1)
        np.testing.assert_allclose(Jz[:nr], C, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(C).max()), err_msg=f"{i}")
        np.testing.assert_allclose(Jz[nr:], np.concatenate([b.Ax[i], Bfull], axis=1), rtol=1e-6, atol=1e-7)
        off = np.flatnonzero(~active[i])
        pins = C[s.np_ + off]  # the rows f_c = 0: unit rows on the force's own columns
        unit = np.zeros_like(pins)
        unit[np.arange(off.size), nx + nv + off] = 1.0
        np.testing.assert_array_equal(pins, unit)

        Ws = [tm.weight.matrix for tm in _terms(s, "q")] + [
            sum(tm.weight.matrix for tm in _terms(s, k)) for k in ("v", "a", "u", "f")]
        Hexp = Jr.T @ scipy.linalg.block_diag(*Ws) @ Jr
        keep = np.r_[np.arange(nx + nv), nx + nv + np.flatnonzero(active[i])]  # the stage's variables
        np.testing.assert_allclose(b.H[i][np.ix_(keep, keep)], Hexp[np.ix_(keep, keep)], rtol=1e-6,
                                   atol=1e-7 * np.abs(Hexp).max())
        Ju = Jr[Jr.shape[0] - nv - nf:Jr.shape[0] - nf]
        np.testing.assert_allclose(b.Ju[i], Ju, rtol=1e-6, atol=1e-6 * np.abs(Ju).max())
        assert not b.Ju[i, :, nx + nv + off].any()  # an inactive force does not enter u


def _reduced_dense_solve(s, b):
    """The dense KKT system of the QP without the inactive forces (and their rows f_c = 0): (dz in the
    problem's layout, the inactive entries zero; the stage multipliers, zero on those rows)."""
    N, nv, nf = s.N, s.nv, s.nf
    K, rhs, nX, nz = _dense_kkt(b, N, nv, nf)
    nw, nr = nv + nf, b.c.shape[1]
    ii, cc = np.nonzero(~s.stages.active_forces)
    var = nX + ii * nw + nv + cc
    row = nz + nX + ii * nr + s.np_ + cc
    keep = np.setdiff1d(np.arange(K.shape[0]), np.r_[var, row])
    sol = np.zeros(K.shape[0])
    sol[keep] = np.linalg.solve(K[np.ix_(keep, keep)], rhs[keep])
    return sol[:nz], sol[nz:]


def test_step_of_a_switching_horizon_equals_a_dense_solve_without_the_inactive_forces(rng):
    """The compiled step and the numpy reference (condense + riccati_step) solve the KKT system in which an
    inactive force is not a variable: the same step (its entries zero) and the same multipliers."""
    robot, _problem, q0, s = _switching(N=5)
    X, A, F, q, v = _iterate(robot, s, q0, rng)
    b = s.linearize(T, X, A, q, v, F)
    dz_ref, y_ref = _reduced_dense_solve(s, b)
    nz = dz_ref.size
    ii, cc = np.nonzero(~s.stages.active_forces)
    fast, _comps = s.step(b)
    for st in (fast, riccati_step(b, condense(b.H, b.g, b.Cx, b.Cw, b.c))):
        dz = np.concatenate([st.dX.ravel(), st.dW.ravel()])
        assert np.abs(dz - dz_ref).max() <= 1e-8 * max(1.0, np.abs(dz_ref).max())
        assert np.abs(st.dW[ii, s.nv + cc] + 0.0).max() <= 1e-12  # the inactive forces stay at zero
        y = np.concatenate([st.lam.ravel(), st.nu.ravel()])
        keep = np.ones(y.size, dtype=bool)
        keep[(s.N + 1) * s.nx + ii * b.c.shape[1] + s.np_ + cc] = False  # the rows f_c = 0: not compared
        assert np.abs(y[keep] - y_ref[keep]).max() <= 1e-7 * max(1.0, np.abs(y_ref).max())
    assert nz == (s.N + 1) * s.nx + s.N * s.nw
    assert fast.dW[ii, s.nv + cc].tolist() == [0.0] * ii.size  # exactly: eliminated by their unit rows


def test_newton_converges_on_a_switching_horizon():
    """From a perturbed standing state, a solve on the switching horizon reaches a KKT error of 1e-9; the
    inactive forces are zero, the diagonal stages carry the weight on two feet."""
    robot, problem, q0, s = _switching(N=5)
    rng = np.random.default_rng(0)
    q = q0.copy()
    q[:3] += [0.005, -0.003, 0.004]
    v = 0.05 * rng.standard_normal(robot.nv)
    res = s.solve(T, q, v, U0=s.initial_guess(q, v), tol=1e-9)
    assert res.converged, res.message
    assert res.iterations <= 12
    _X, _A, F = s.unpack(res.U)
    active = s.stages.active_forces
    assert np.array_equal(F[~active], np.zeros((~active).sum()))
    weight = gravity_forces(robot, problem.contacts).reshape(4, 3).sum(axis=0)[2]
    for i in (1, 2):  # LF and RH hold the robot (its base accelerates little)
        assert F[i].reshape(4, 3)[:, 2].sum() == pytest.approx(weight, rel=0.5)


def test_warm_start_across_a_switch(rng):
    """The shift by one stage under new sets: a force whose contact stays active takes the previous
    solution's (at the next stage), a contact that becomes active its share of the weight, an inactive one
    zero; the updates then run on the moving sets."""
    robot, problem, q0, s = _switching(N=5)
    t0 = 100.0  # T(t) = Tf (1 - exp(-alpha t)) has reached Tf: the shift by dtau is one stage (to 1e-12)
    names = [c.name for c in problem.contacts]
    s.init(0.0, q0, np.zeros(robot.nv))
    dtau = problem.horizon.length(t0) / s.N
    s.update(t0, q0, np.zeros(robot.nv))
    F_prev = s.F.copy()
    sets = switching_sets(problem)
    moved = sets[1:] + [names]  # one stage later in time
    moved[1] = ["LF_FOOT", "LH_FOOT", "RH_FOOT"]  # LH becomes active at stage 1 (inactive at stage 2 before)
    s.set_contact_sets(moved)
    s.shift(t0 + dtau)
    lh = 3 * names.index("LH_FOOT")
    share = gravity_forces(robot, [problem.contacts[c] for c in (0, 1, 3)])
    np.testing.assert_allclose(s.F[1, lh:lh + 3], share[3:6], rtol=1e-9)
    lf = 3 * names.index("LF_FOOT")
    np.testing.assert_allclose(s.F[1, lf:lf + 3], F_prev[2, lf:lf + 3], rtol=1e-9)
    np.testing.assert_allclose(s.F[0], F_prev[1], rtol=1e-9)  # the diagonal pair, stage 1 before
    assert not s.F[2].any()  # no contact
    np.testing.assert_allclose(s.F[3:], F_prev[[4, 4]], rtol=1e-9)  # four feet, the last stage held beyond the end
    s.t = t0
    for k in range(1, 4):
        s.set_contact_sets(sets[k:] + [names] * k)  # the switches move towards the start of the horizon
        s.update(t0 + k * dtau, q0, np.zeros(robot.nv))
        assert np.isfinite(s.info.residual_norm) and s.info.step_size > 0.0
        assert not s.F[~s.stages.active_forces].any()


def test_all_contacts_again_is_the_default_path_bit_for_bit(rng):
    robot, problem, q0, s = _switching(N=5)
    X, A, F, q, v = _iterate(robot, s, q0, rng)
    F = np.abs(F) + 1.0
    s.linearize(T, X, A, q, v, F)
    s.set_contact_sets(None)
    fresh = NewtonRiccati(problem)
    fresh.stages.targets.fix(q0)
    b, b0 = s.linearize(T, X, A, q, v, F), fresh.linearize(T, X, A, q, v, F)
    for name in ("g", "c", "Ju", "Jc", "d", "gT"):
        np.testing.assert_array_equal(getattr(b, name), getattr(b0, name), err_msg=name)
    assert b.cost == b0.cost


def test_bad_sets_and_the_cgmres_limitation():
    robot, problem, q0, s = _switching(N=5)
    with pytest.raises(ValueError, match="stage 0: unknown contact 'LF' \\(the problem's contacts: 'LF_FOOT'"):
        s.set_contact_sets([["LF"]] + [[]] * 4)
    with pytest.raises(ValueError, match="contact sets given for 4 stages; the horizon has N = 5 stages"):
        s.set_contact_sets([DIAGONAL] * 4)
    f = InverseDynamicsFormulation(problem)
    f.set_contact_sets(None)  # every contact: accepted
    with pytest.raises(ValueError, match=r"InverseDynamicsFormulation \(C/GMRES\) keeps one contact set.*stages "
                                         r"\[1, 2, 3\] drop contacts: use NewtonRiccati"):
        f.set_contact_sets(switching_sets(problem))


def test_friction_cones_of_inactive_contacts_are_not_imposed():
    """With friction cones of a positive minimum normal force on every foot, the switching horizon stays
    solvable: a foot's cone rows are not imposed at the stages where it is inactive (its force is held at
    zero there, which its minimum normal force would forbid); at the active stages every planned force is
    inside its cone, with positive slacks and duals throughout; switching back to all contacts imposes
    every row again."""
    import dataclasses

    from idmpc.problem.inequalities import FrictionCone

    robot, problem, q0 = anymal_problem(5)
    cone = FrictionCone(0.5, min_normal_force=10.0)
    problem = dataclasses.replace(problem, inequalities=[cone])
    s = NewtonRiccati(problem)
    s.set_contact_sets(switching_sets(problem))
    s.stages.targets.fix(q0)
    ipm = s._ipm
    active = s.stages.active
    rows = cone.contact_rows()
    for c, contact in enumerate(problem.contacts):
        for i in range(s.N):
            assert ipm.mask[i, rows[contact.name]].all() == active[i, c], (i, contact.name)
    q = q0.copy()
    q[:3] += [0.005, -0.003, 0.004]
    res = s.solve(T, q, np.zeros(robot.nv), U0=s.initial_guess(q, np.zeros(robot.nv)), tol=1e-8)
    assert res.converged, res.message
    assert all(r.slack_min > 0 and r.dual_min > 0 for r in s.history)
    _X, _A, F = s.unpack(res.U)
    g = F @ cone._A.T + cone._b  # the cone's rows at the plan, (N, rows)
    assert np.all(g[ipm.mask] <= 1e-6)
    Fz = F.reshape(s.N, 4, 3)[:, :, 2]
    assert np.all(Fz[active] >= 10.0 - 1e-6) and np.all(F[~s.stages.active_forces] == 0.0)
    s.set_contact_sets(None)
    assert ipm.mask[1:].all()
