import numpy as np
import pytest

from idmpc import planar_arm
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, LinearEqualityConstraint, TorqueEqualityConstraint, quadratic_problem
from idmpc.solver import CGMRES
from idmpc.utils import numdiff


def test_linear_constraint_jacobians(rng):
    r = planar_arm(3)
    c = LinearEqualityConstraint(Av=rng.standard_normal((2, 3)), Aa=rng.standard_normal((2, 3)),
                                 Au=rng.standard_normal((2, 3)), b=lambda t: np.array([t, 2 * t])).bind(r)
    x = [rng.standard_normal((1, 3)) for _ in range(4)]
    J = c.calc_diff(np.zeros(1), *x)
    for k, var in enumerate("qvau"):
        def f(y, k=k):
            args = list(x)
            args[k] = y[None]
            return c.calc(np.array([0.5]), *args)[0]
        num = numdiff(f, x[k][0])
        expected = np.zeros((2, 3)) if J[var] is None else J[var][0]
        assert np.allclose(num, expected, atol=1e-8)
    assert np.allclose(c.calc(np.array([0.5]), *x)[0], x[1][0] @ c.A["v"].T + x[2][0] @ c.A["a"].T
                       + x[3][0] @ c.A["u"].T - [0.5, 1.0])


def test_linear_constraint_errors():
    r = planar_arm(3)
    with pytest.raises(ValueError, match="at least one"):
        LinearEqualityConstraint()
    with pytest.raises(ValueError, match="must depend on a or u"):
        LinearEqualityConstraint(Aq=np.eye(3))
    with pytest.raises(ValueError, match="same number of rows"):
        LinearEqualityConstraint(Aa=np.eye(3), Au=np.eye(2, 3))
    with pytest.raises(ValueError, match="3 columns"):
        LinearEqualityConstraint(Aa=np.eye(2)).bind(r)
    with pytest.raises(ValueError, match="unknown joint"):
        TorqueEqualityConstraint(["nope"]).bind(r)
    with pytest.raises(ValueError, match="passive"):
        TorqueEqualityConstraint([2]).bind(planar_arm(3, passive=[2]))


def test_torque_equality_constraint_is_satisfied_by_the_solution():
    """C = u_2 - 0.7 imposed on the arm with a passive tip: the converged solution obeys it."""
    r = planar_arm(3, passive=[2])
    p = quadratic_problem(r, np.zeros(3), 1.0, 0.1, 0.01, 1e-3, Horizon(N=8, Tf=0.5, alpha=None),
                          constraints=[TorqueEqualityConstraint(["joint2"], 0.7)])
    f = InverseDynamicsFormulation(p)
    q, v = np.array([-2.5, 0.3, -0.2]), np.array([0.1, 0.0, 0.2])
    res = CGMRES(f).solve(0.0, q, v, tol=1e-9)
    assert res.converged, res.message
    traj = f.trajectory(res.U, 0.0, q, v)
    assert np.allclose(traj.u[:, 1], 0.7, atol=1e-8)  # (22)
    assert np.allclose(traj.u[:, 2], 0.0, atol=1e-8)  # (21): passive tip
    assert np.ptp(traj.u[:, 0]) > 1e-3  # the free joint does work
