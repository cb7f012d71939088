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
from idmpc.problem import Cost, Horizon, Problem, TorqueEqualityConstraint, quadratic_problem
from idmpc.utils import numdiff
from tests.conftest import floating_arm

# Central differences of an O(1..10) Lagrangian with eps = 1e-6: truncation ~1e-10,
# rounding ~1e-10; 1e-7 relative to the gradient's scale leaves a wide margin.
RTOL = 1e-7


def reduced_lagrangian(robot, U, dtau, q0, v0, N, w, qref, ctorque=None):
    """Independent evaluation of (23) with the states eliminated."""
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


def _check(robot, problem, w, qref, q0, v0, t, rng, ctorque=None, backend="auto"):
    f = InverseDynamicsFormulation(problem, backend=backend)
    U = 0.5 * rng.standard_normal(f.dim)
    F = f.residual(U, t, q0, v0)
    h = problem.horizon
    dtau = (h.Tf if h.alpha is None else h.Tf * (1 - np.exp(-h.alpha * t))) / h.N  # T(t) of (37)
    grad = numdiff(lambda x: reduced_lagrangian(robot, x, dtau, q0, v0, h.N, w, qref, ctorque), U)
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
