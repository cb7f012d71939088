"""Ipopt NMPC baseline: derivatives of its NLP, one swing-up horizon against C/GMRES (ID)."""

import math

import numpy as np
import pytest

import idmpc
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, quadratic_problem
from idmpc.solver import CGMRES
from idmpc.utils import numdiff

cyipopt = pytest.importorskip("cyipopt")
from idmpc.solver.ipopt import IpoptMPC, IpoptSettings  # noqa: E402

DERIV_TOL = 1e-6  # central differences, relative to max(1, |reference|)
# Ipopt stops at tol 0.005 (scaled optimality error): its objective is within this
# relative distance of the converged (1e-9) C/GMRES (ID) cost of the same NLP.
COST_TOL = 1e-2


def _swingup_problem(N=30):
    r = idmpc.planar_arm(4, passive=[3])
    return r, quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=1.5, alpha=1.0))


def test_nlp_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    r, p = _swingup_problem(N=5)
    c = IpoptMPC(p)
    nlp = c.nlp
    nlp.set_state(0.8, rng.standard_normal(4), rng.standard_normal(4))
    x = rng.standard_normal(nlp.n)
    J = np.zeros((nlp.m, nlp.n))
    rows, cols = nlp.jacobianstructure()
    assert len(rows) == len(set(zip(rows.tolist(), cols.tolist())))  # no duplicate entries
    np.add.at(J, (rows, cols), nlp.jacobian(x))
    Jn = numdiff(lambda y: nlp.constraints(y), x)
    assert np.abs(J - Jn).max() < DERIV_TOL * max(1.0, np.abs(Jn).max())
    # the structure covers every nonzero of the finite-difference Jacobian
    mask = np.zeros_like(J, dtype=bool)
    mask[rows, cols] = True
    assert np.abs(Jn[~mask]).max() < 1e-8
    g = nlp.gradient(x)
    gn = numdiff(lambda y: nlp.objective(y), x)
    assert np.abs(g - gn).max() < DERIV_TOL * max(1.0, np.abs(gn).max())


def test_settings_validation():
    with pytest.raises(ValueError, match="tol"):
        IpoptSettings(tol=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        IpoptSettings(max_iter=0)


def test_one_swingup_horizon_against_cgmres_id():
    r, p = _swingup_problem()
    q, v, t = np.array([-np.pi, 0.0, 0.0, 0.0]), np.zeros(4), 1.0
    fi = InverseDynamicsFormulation(p)
    ri = CGMRES(fi).solve(t, q, v, tol=1e-9, max_iter=100)
    assert ri.converged, ri.message
    ref = fi.trajectory(ri.U, t, q, v)
    c = IpoptMPC(p, IpoptSettings(max_iter=1000), sampling_period=1e-3)
    res = c.solve(t, q, v)
    assert res.converged and res.info.status == 0, res.info.status_msg
    assert res.info.residual_norm <= 0.005 * 1.0001 or res.info.inf_pr < 1e-6
    assert res.info.inf_pr < 1e-6  # dynamics satisfied
    assert abs(res.cost - ref.cost) <= COST_TOL * ref.cost
    assert abs(res.rollout_cost - res.cost) <= 1e-4 * res.cost
    assert res.cost >= ref.cost * (1 - 1e-6)  # C/GMRES's point is the (local) optimum
    assert np.all(res.trajectory.u[:, r.passive_dofs] == 0.0)
    assert res.trajectory.q.shape == (31, 4) and res.trajectory.u.shape == (30, 4)


def test_controller_interface_updates():
    r, p = _swingup_problem(N=10)
    c = IpoptMPC(p, IpoptSettings(), sampling_period=1e-3)
    q, v = np.array([-np.pi + 0.1, 0.0, 0.0, 0.0]), np.zeros(4)
    c.init(0.5, q, v)
    u = c.update(0.5, q, v)
    assert u.shape == (4,) and u[3] == 0.0
    assert math.isnan(c.info.gmres_residual) and c.info.residual_norm <= 0.01
    # the warm start from the previous solution converges quickly
    u2 = c.update(0.501, q + 1e-3, v)
    assert c.info.iterations <= 30 and np.all(np.isfinite(u2))


def test_constraints_not_supported():
    from idmpc.problem import TorqueEqualityConstraint
    r = idmpc.planar_arm(3)
    p = quadratic_problem(r, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4),
                          constraints=[TorqueEqualityConstraint([0], 0.0)])
    with pytest.raises(NotImplementedError):
        IpoptMPC(p)
