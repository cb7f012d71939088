import re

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
    """With Qa = 0, dF/dU becomes singular on this problem and C/GMRES diverges: the run stops with a
    specific error and its log. The safeguard's re-convergence is held to one Newton iteration
    per update, which cannot rescue a singular problem either, so that the run reaches its divergence soon."""
    robot, problem = _arm_problem(Qa=0.0, N=30)
    s = CGMRES(InverseDynamicsFormulation(problem), kmax=5, reconverge_max_iter=1)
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


@pytest.mark.parametrize("kwargs, message", [
    ({"reconverge_residual": 0.0}, "C/GMRES settings: reconverge_residual must be a positive number (or None), got 0.0"),
    ({"reconverge_residual": 1.0, "reconverge_tol": 2.0},
     "C/GMRES settings: reconverge_tol must be below reconverge_residual = 1.0, got 2.0"),
    ({"reconverge_tol": -1.0}, "C/GMRES settings: reconverge_tol must be a positive number, got -1.0"),
    ({"reconverge_max_iter": 0}, "C/GMRES settings: reconverge_max_iter must be an integer >= 1, got 0"),
    ({"warm_start": "last"},
     "C/GMRES settings: warm_start must be one of 'scaled', 'previous', 'zero', got 'last'"),
])
def test_bad_safeguard_settings(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        CGMRESSettings(**kwargs)


class _NoisyPlant:
    """The plant with seeded Gaussian noise on the state it reports (the measurement)."""

    def __init__(self, plant, sigma_q, sigma_v, seed):
        self.plant, self.sigma_q, self.sigma_v = plant, sigma_q, sigma_v
        self.rng = np.random.default_rng(seed)

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def state(self):
        q, v = self.plant.state()
        return q + self.sigma_q * self.rng.standard_normal(q.shape), v + self.sigma_v * self.rng.standard_normal(v.shape)


def _recorded(s):
    """Each update's UpdateInfo, appended as ``s`` runs."""
    infos = []
    update = s.update

    def recording_update(t, q, v):
        u = update(t, q, v)
        infos.append(s.info)
        return u

    s.update = recording_update
    return infos


def _start(settings, plant=None, duration=0.3, N=15, on_step=None):
    robot, problem = _arm_problem(N=N)
    s = CGMRES(InverseDynamicsFormulation(problem), settings)
    infos = _recorded(s)
    plant = plant(PinocchioPlant(robot, dt=5e-4)) if plant else PinocchioPlant(robot, dt=5e-4)
    run = simulate(plant, s, np.array([-np.pi, 0, 0, 0]), np.zeros(4), duration, 1e-3, on_step=on_step)
    return s, run, infos


def _pushed_run(settings, dv=5.0, at=99):
    """0.3 s of the swing-up start with a velocity push of the plant after update ``at``."""

    def push(k, plant):
        if k == at:
            q, v = plant.state()
            plant.reset(q, v + dv * np.array([1.0, -1.0, 1.0, -1.0]), plant.time)

    s, run, infos = _start(settings, on_step=push)
    return s, run, np.array([i.reconverge_iterations for i in infos])


def test_safeguard_reconverges_after_a_state_jump():
    """A push of 5 rad/s makes |F| ~ 50 at the next update: Newton-GMRES re-converges it there, and
    the continuation tracks again within a few updates; without the safeguard the continuation
    alone takes tens of updates to bring |F| back below 0.5."""
    s, run, newton = _pushed_run(CGMRESSettings(reconverge_residual=10.0, reconverge_tol=1e-3))
    F = run.optimality_error
    assert s.n_reconvergences == 1 and np.flatnonzero(newton).tolist() == [100]
    assert F[100] <= 1e-3  # the solution the continuation goes on from
    assert F[:100].max() < 0.05 and F[104:].max() < 0.05
    plain, run, newton = _pushed_run(CGMRESSettings(reconverge_residual=None))
    F = run.optimality_error
    assert plain.n_reconvergences == 0 and not newton.any()
    assert F[100] > 10.0 and F[101:110].min() > 0.5


def test_nominal_start_warm_start_is_the_previous_and_no_safeguard():
    """Along the noise-free start the scaled warm start is the previous U̇ (c = 1 within a few %),
    so it gives the torques of the plain warm start, and |F| never comes near a threshold of 0.05."""
    s, run, infos = _start(CGMRESSettings(reconverge_residual=0.05))
    c = np.array([i.warm_start_scale for i in infos])
    assert s.n_reconvergences == 0
    assert np.percentile(np.abs(c[1:] - 1.0), 90) < 0.05  # update 0 starts from U̇ = 0
    plain, plain_run, _ = _start(CGMRESSettings(warm_start="previous", reconverge_residual=None))
    assert run.optimality_error.max() < 0.002 and plain_run.optimality_error.max() < 0.002
    assert np.abs(run.u - plain_run.u).max() < 3e-3 * np.abs(plain_run.u).max()  # the same torques to 0.3 %


def test_warm_start_scale_under_measurement_noise():
    """Under noise the previous U̇ stops helping: c spreads away from 1, and |F| stays small."""
    s, run, infos = _start(CGMRESSettings(), plant=lambda p: _NoisyPlant(p, 1e-3, 1e-2, seed=0))
    c = np.array([i.warm_start_scale for i in infos])
    assert s.n_reconvergences == 0
    assert np.median(np.abs(c - 1.0)) > 0.3
    assert run.optimality_error.max() < 1.0


def test_zero_warm_start_tracks_worse_than_the_scaled_one():
    """Starting GMRES from 0 loses what the previous U̇ knows along a smooth trajectory: kmax = 5
    iterations leave |F| over ten times larger on the nominal start."""
    s, run, infos = _start(CGMRESSettings(warm_start="zero"))
    assert all(i.warm_start_scale == 0.0 for i in infos)
    _, scaled_run, _ = _start(CGMRESSettings())
    assert run.optimality_error.max() > 10 * scaled_run.optimality_error.max()


@pytest.mark.slow
def test_swingup_holds_under_measurement_noise():
    """The swing-up (N = 30, kmax = 5) with noise of 1e-3 rad on q and 1e-2 rad/s on v in the
    measured state: with the scaled warm start |F| stays bounded without the safeguard; with the
    previous U̇ as the start, the same noise makes it diverge within 4 s."""
    noisy = lambda p: _NoisyPlant(p, 1e-3, 1e-2, seed=0)  # noqa: E731
    s, run, _ = _start(CGMRESSettings(kmax=5), plant=noisy, duration=4.0, N=30)
    assert run.optimality_error.max() < 5.0
    assert s.n_reconvergences == 0
    with pytest.raises(ClosedLoopError, match="C/GMRES diverged"):
        _start(CGMRESSettings(kmax=5, warm_start="previous", reconverge_residual=None), plant=noisy,
               duration=4.0, N=30)


@pytest.mark.slow
def test_nominal_swingup_unchanged_by_the_safeguard():
    """The noise-free swing-up (the experiment's settings, 7 s) ends upright by the summary's
    criterion, and the safeguard never runs: its |F| stays far below the threshold."""
    from idmpc.experiments.swingup import SwingupSettings, build, make_plant, summarize
    settings = SwingupSettings(simulator="pinocchio", duration=7.0)
    robot, problem, controller = build(settings)
    assert controller.settings.reconverge_residual == 10.0
    run = simulate(make_plant(robot, settings), controller, *settings.initial_state(), settings.duration,
                   settings.sampling_period)
    assert summarize(run, settings, robot)["success"]
    assert controller.n_reconvergences == 0
    assert run.optimality_error.max() < 0.1


def test_disturbance_needs_the_inverse_dynamics_formulation():
    from idmpc.formulation.forward_dynamics import ForwardDynamicsFormulation
    robot = planar_arm(2, passive=[1])
    problem = quadratic_problem(robot, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=3, Tf=0.5))
    with pytest.raises(TypeError, match="the 'fd' formulation does not take a disturbance"):
        CGMRES(ForwardDynamicsFormulation(problem)).set_disturbance(np.zeros(2))
    f = InverseDynamicsFormulation(problem)
    CGMRES(f).set_disturbance(np.ones(2))
    np.testing.assert_array_equal(f.disturbance, np.ones(2))


def test_inequalities_are_refused_naming_the_remedy():
    from idmpc.problem import TorqueLimits
    r = planar_arm(3)
    p = quadratic_problem(r, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4),
                          inequalities=[TorqueLimits(limit=2.0)])
    with pytest.raises(NotImplementedError, match=r"C/GMRES does not take inequality constraints \(the problem has "
                                                  r"torque_limits\); use NewtonRiccati.*--controller newton"):
        CGMRES(InverseDynamicsFormulation(p))
