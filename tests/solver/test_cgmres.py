import numpy as np
import pytest

from idmpc import planar_arm
from idmpc.closedloop import ClosedLoopError, PinocchioPlant, simulate
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, quadratic_problem
from idmpc.solver import CGMRES, CGMRESSettings, SolverDivergedError


def _arm_problem(Qa=0.005, N=10):
    robot = planar_arm(4, passive=[3])
    return robot, quadratic_problem(robot, np.zeros(4), 1.0, 0.1, Qa, 1e-4, Horizon(N=N, Tf=1.5, alpha=1.0))


@pytest.mark.parametrize("kwargs, message", [
    ({"kmax": 0}, "kmax must be an integer >= 1"), ({"kmax": 2.5}, "kmax"), ({"h": 0.0}, "h must be a positive"),
    ({"sampling_period": -1e-3}, "sampling_period"), ({"zeta": -1.0}, "zeta"), ({"h": float("nan")}, "h must be"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CGMRESSettings(**kwargs)


def test_zeta_defaults_to_inverse_sampling_period():
    assert CGMRESSettings(sampling_period=2e-3).zeta_value == 500.0


def test_hanging_rest_at_t0_is_solved_by_zero():
    robot, problem = _arm_problem()
    s = CGMRES(InverseDynamicsFormulation(problem))
    res = s.init(0.0, np.array([-np.pi, 0, 0, 0]), np.zeros(4))
    assert res.converged and res.iterations == 0 and res.residual_norm < 1e-12


def test_solve_converges_at_a_fixed_state(rng):
    robot, problem = _arm_problem()
    f = InverseDynamicsFormulation(problem)
    q, v = np.array([-2.0, 0.4, -0.3, 0.2]), np.array([0.5, -0.2, 0.1, 0.3])
    res = CGMRES(f).solve(1.0, q, v, tol=1e-9)
    assert res.converged, res.message
    assert np.linalg.norm(f.residual(res.U, 1.0, q, v)) <= 1e-9
    assert res.iterations <= 15


def test_update_tracks_the_solution():
    """Along a closed-loop run the optimality error stays small: C/GMRES tracks F = 0."""
    robot, problem = _arm_problem(N=15)
    s = CGMRES(InverseDynamicsFormulation(problem), kmax=5)
    run = simulate(PinocchioPlant(robot, dt=5e-4), s, np.array([-np.pi, 0, 0, 0]), np.zeros(4), 0.3, 1e-3)
    assert len(run) == 300
    assert run.optimality_error.max() < 0.05
    assert np.all(run.u_applied[:, 3] == 0.0)


def test_bad_state_rejected():
    robot, problem = _arm_problem()
    s = CGMRES(InverseDynamicsFormulation(problem))
    with pytest.raises(ValueError, match="NaN"):
        s.init(0.0, np.array([np.nan, 0, 0, 0]), np.zeros(4))
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        s.update(0.0, np.zeros(3), np.zeros(4))


def test_divergence_raises_and_keeps_the_log():
    """Qa = 0 makes dF/dU singular (NOTES.md): the run stops with a specific error and its log."""
    robot, problem = _arm_problem(Qa=0.0, N=30)
    s = CGMRES(InverseDynamicsFormulation(problem), kmax=5)
    with pytest.raises(ClosedLoopError) as info:
        simulate(PinocchioPlant(robot, dt=5e-4), s, np.array([-np.pi, 0, 0, 0]), np.zeros(4), 2.0, 1e-3)
    err = info.value
    assert isinstance(err.cause, SolverDivergedError)
    assert err.cause.update is not None and err.cause.time is not None
    assert f"update {err.cause.update}" in str(err) and "t = " in str(err)
    assert len(err.log) == err.cause.update > 0
    assert np.all(np.isfinite(err.log.q))


def test_delay_compensation_applies_eq_34():
    """(34): q̃ = q ⊕ d v, ṽ = v + d â_0, then (33) at (q̃, ṽ)."""
    robot, problem = _arm_problem()
    f = InverseDynamicsFormulation(problem)
    d = 2e-3
    s = CGMRES(f, CGMRESSettings(delay_compensation=True, delay=d))
    q, v = np.array([-2.0, 0.4, -0.3, 0.2]), np.array([0.5, -0.2, 0.1, 0.3])
    s.init(0.5, q, v)
    u = s.update(0.5, q, v)
    a0 = s.U[:4]
    assert np.allclose(u, f.control(s.U, q + d * v, v + d * a0))
    assert not np.allclose(u, f.control(s.U, q, v))
    plain = CGMRES(InverseDynamicsFormulation(problem))
    plain.init(0.5, q, v)
    assert np.allclose(plain.update(0.5, q, v), f.control(plain.U, q, v))


def test_swingup_start_with_delay_compensation_tracks():
    robot, problem = _arm_problem(N=15)
    s = CGMRES(InverseDynamicsFormulation(problem), kmax=5, delay_compensation=True)
    run = simulate(PinocchioPlant(robot, dt=5e-4), s, np.array([-np.pi, 0, 0, 0]), np.zeros(4), 0.3, 1e-3)
    assert run.optimality_error.max() < 0.05


def test_disturbance_needs_the_inverse_dynamics_formulation():
    from idmpc.formulation.forward_dynamics import ForwardDynamicsFormulation
    robot = planar_arm(2, passive=[1])
    problem = quadratic_problem(robot, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=3, Tf=0.5))
    with pytest.raises(TypeError, match="the 'fd' formulation does not take a disturbance"):
        CGMRES(ForwardDynamicsFormulation(problem)).set_disturbance(np.zeros(2))
    f = InverseDynamicsFormulation(problem)
    CGMRES(f).set_disturbance(np.ones(2))
    np.testing.assert_array_equal(f.disturbance, np.ones(2))
