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
    with pytest.raises(ValueError, match="objective_scale must be a positive number"):
        IpoptSettings(objective_scale=0.0)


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


# ---------------------------------------------------------------------------- limits

def _limited_arm():
    """The swing-up arm with URDF-style limits: joint 1 effort 6 Nm, joint 2 unspecified (0), joint 3 none."""
    r, p = _swingup_problem(N=10)
    m = r.model
    m.effortLimit = np.array([6.0, 0.0, np.finfo(float).max, 2.0])
    m.lowerPositionLimit = np.array([-4.0, -0.3, -np.finfo(float).max, 0.0])
    m.upperPositionLimit = np.array([4.0, 0.3, np.finfo(float).max, 0.0])
    m.velocityLimit = np.array([np.inf, 1.5, 0.0, 8.0])
    return r, p


def test_limits_from_urdf_treat_zero_inf_and_huge_as_no_limit():
    from idmpc.solver.ipopt import Limits
    r, _ = _limited_arm()
    L = Limits.of(r, torque_limits="urdf", joint_limits="urdf", velocity_limits="urdf")
    assert np.array_equal(L.torque_upper, [6.0, np.inf, np.inf])  # the actuated dofs 0, 1, 2
    assert np.array_equal(L.torque_lower, -L.torque_upper)
    assert np.array_equal(L.position_lower, [-4.0, -0.3, -np.inf, -np.inf])  # (0, 0) on joint 4: unspecified
    assert np.array_equal(L.position_upper, [4.0, 0.3, np.inf, np.inf])
    assert np.array_equal(L.velocity_upper, [np.inf, 1.5, np.inf, 8.0])
    assert L.any and not Limits.of(r).any


def test_bad_limits_are_named():
    r, p = _swingup_problem(N=4)
    cases = [
        ({"torque_limits": "effort"}, "torque_limits must be None, 'urdf', a positive number or 3 positive numbers"),
        ({"torque_limits": [1.0, 2.0]}, r"torque_limits must be .* got shape \(2,\)"),
        ({"torque_limits": [1.0, -2.0, 3.0]}, "torque_limits must be positive"),
        ({"torque_limits": 0.0}, "torque_limits must be positive"),
        ({"velocity_limits": [1.0, np.nan, 1.0, 1.0]}, "velocity_limits contains NaN"),
        ({"torque_limits": np.nan}, "torque_limits contains NaN"),
        ({"velocity_limits": [1.0, 2.0, 1.0]}, r"velocity_limits must be .* got shape \(3,\)"),
        ({"joint_limits": ([0.0, np.nan, 0.0, 0.0], [1.0] * 4)}, "joint_limits contains NaN"),
        ({"joint_limits": "yes"}, "joint_limits must be None, 'urdf' or a pair"),
        ({"joint_limits": ([0.0] * 4, [1.0] * 3)}, r"joint_limits must be .* got shapes \(4,\) and \(3,\)"),
        ({"joint_limits": ([0.0, 0.0, 2.0, 0.0], [1.0] * 4)}, "lower must be below upper, not at joint3"),
        ({"joint_limits": 3.0}, "joint_limits must be None, 'urdf' or a pair"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            IpoptMPC(p, **kwargs)


def test_tight_limits_are_respected():
    """A solve from hanging: unlimited, the torques exceed 5 Nm and joint 2 swings past 0.2 rad."""
    r, p = _swingup_problem(N=10)
    q, v, t = np.array([-np.pi + 0.1, 0.0, 0.0, 0.0]), np.zeros(4), 0.5
    free = IpoptMPC(p, IpoptSettings(max_iter=1000)).solve(t, q, v)
    assert free.converged
    act = r.actuated_dofs
    assert np.abs(free.trajectory.u[:, act]).max() > 10.0
    assert np.abs(free.trajectory.q[1:, 1]).max() > 0.3
    lo, hi = np.full(4, -np.inf), np.full(4, np.inf)
    lo[1], hi[1] = -0.2, 0.2
    c = IpoptMPC(p, IpoptSettings(max_iter=1000), torque_limits=5.0, joint_limits=(lo, hi), velocity_limits=[np.inf, 2.0, np.inf, np.inf])
    res = c.solve(t, q, v)
    assert res.converged, res.info.status_msg
    assert res.info.inf_pr < 1e-4  # Ipopt's constr_viol_tol
    slack = 1e-6  # Ipopt relaxes bounds by bound_relax_factor (1e-8) relative
    assert np.abs(res.trajectory.u[:, act]).max() <= 5.0 + slack
    assert np.abs(res.trajectory.q[1:, 1]).max() <= 0.2 + slack
    assert np.abs(res.trajectory.v[1:, 1]).max() <= 2.0 + slack
    assert np.abs(res.trajectory.u[:, act]).max() > 4.9  # the torque limit is active
    assert res.cost > free.cost


def test_updates_with_limits_warm_start_the_bound_multipliers():
    """In closed-loop use the bound multipliers of one solve start the next: the bound stays respected and
    the warm-started update converges in a few iterations."""
    r, p = _swingup_problem(N=10)
    q, v = np.array([-np.pi + 0.1, 0.0, 0.0, 0.0]), np.zeros(4)
    c = IpoptMPC(p, IpoptSettings(), torque_limits=5.0)
    res = c.init(0.5, q, v)
    assert res.converged and np.abs(res.trajectory.u).max() > 4.9  # active
    assert c.zl.shape == (c.nlp.n,) and np.all(c.zl >= 0) and np.any(c.zl > 0)
    u = c.update(0.501, q + 1e-3, v)
    assert c.info.status in (0, 1) and c.info.iterations <= 30, c.info
    assert np.abs(u).max() <= 5.0 + 1e-6


# ---------------------------------------------------------------------------- the tolerance near the upright

def _stage_optimality_error(c: IpoptMPC) -> float:
    """max |grad_x L| / dtau of the controller's last solution, L = f + lam^T c - zl^T x + zu^T x with f
    the unscaled objective: the stage's optimality conditions (dH/du_i, the costate equation), since
    every entry of grad_x L is dtau times one of them."""
    nlp = c.nlp
    rows, cols = nlp.jacobianstructure()
    jt_lam = np.zeros(nlp.n)
    np.add.at(jt_lam, cols, nlp.jacobian(c.x) * c.lam[rows])
    return float(np.abs(nlp.gradient(c.x) + jt_lam - c.zl + c.zu).max() / nlp.dtau)


def _near_upright_updates(settings: IpoptSettings, duration: float):
    """The swing-up controller in closed loop (Pinocchio plant) from a state near the upright at t = 3 s,
    where the horizon is nearly full and the arm is after its swing-up: the stage optimality error of the
    first solve and of every update."""
    from idmpc.closedloop import PinocchioPlant, simulate
    r, p = _swingup_problem()
    c = IpoptMPC(p, settings, sampling_period=1e-3)
    errors = []
    run = simulate(PinocchioPlant(r), c, np.array([0.1, -0.1, 0.05, -0.1]), np.zeros(4), duration, 1e-3, t0=3.0,
                   on_step=lambda k, plant: errors.append(_stage_optimality_error(c)))
    return run, np.array(errors)


@pytest.mark.parametrize("scale, within_tol", [(None, True), (1.0, False)])
def test_tol_bounds_the_stage_optimality_conditions_near_upright(scale, within_tol):
    """With the objective scaled by N / Tf (the default), tol = 0.005 bounds the stage's optimality
    conditions, for every warm-started update near the upright. Unscaled (objective_scale = 1), the
    objective sum L_i dtau makes tol bound dtau (about 0.05) times them: Ipopt accepts plans whose stage
    optimality error drifts up to tol / dtau (about 0.1), the drift that made the swing-up's torque jump
    near the upright instead of settling."""
    s = IpoptSettings(objective_scale=scale)
    run, errors = _near_upright_updates(s, duration=0.2)
    assert len(errors) == 200
    steady = errors[50:]  # after the first updates catch up with the plant
    if within_tol:
        assert steady.max() <= 2 * s.tol, steady.max()
    else:  # unscaled, the check above fails: it catches the accepted plans far from optimal
        assert steady.max() > 10 * s.tol, steady.max()


# ---------------------------------------------------------------------------- limits from the problem

def _problem_with(r, inequalities, N=10):
    return quadratic_problem(r, np.zeros(r.nq), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=1.5, alpha=1.0),
                             inequalities=inequalities)


def test_problem_limits_are_the_same_bounds_as_the_options():
    """TorqueLimits / JointPositionLimits / JointVelocityLimits in the problem give the NLP exactly the bounds
    of the constructor options with the same numbers (and the components' asymmetric or partial ones)."""
    from idmpc.problem import JointPositionLimits, JointVelocityLimits, TorqueLimits
    r, p = _swingup_problem(N=10)
    lo, hi = np.full(4, -np.inf), np.full(4, np.inf)
    lo[1], hi[1] = -0.2, 0.2
    vel = [np.inf, 2.0, np.inf, np.inf]
    by_options = IpoptMPC(p, torque_limits=[5.0, 6.0, 7.0], joint_limits=(lo, hi), velocity_limits=vel)
    by_problem = IpoptMPC(_problem_with(r, [TorqueLimits(limit=[5.0, 6.0, 7.0]),
                                            JointPositionLimits(joints=["joint2"], lower=-0.2, upper=0.2),
                                            JointVelocityLimits(joints=[1], limit=2.0)]))
    for f in ("torque_lower", "torque_upper", "position_lower", "position_upper", "velocity_lower",
              "velocity_upper"):
        assert np.array_equal(getattr(by_problem.limits, f), getattr(by_options.limits, f)), f
    assert np.array_equal(by_problem._ipopt_bounds(), by_options._ipopt_bounds())
    # a subset of joints and one side: the others stay unbounded; two components of one kind intersect
    c = IpoptMPC(_problem_with(r, [TorqueLimits(joints=["joint2"], upper=3.0, lower=-4.0),
                                   TorqueLimits(joints=["joint2", "joint3"], limit=3.5, name="second")]))
    assert np.array_equal(c.limits.torque_upper, [np.inf, 3.0, 3.5])
    assert np.array_equal(c.limits.torque_lower, [-np.inf, -3.5, -3.5])


def test_problem_limits_and_options_together_are_refused():
    from idmpc.problem import TorqueLimits
    r, _ = _swingup_problem(N=4)
    with pytest.raises(ValueError, match="either by the problem's inequalities or by torque_limits, not both"):
        IpoptMPC(_problem_with(r, [TorqueLimits(limit=5.0)], N=4), torque_limits=5.0)


def test_components_ipopt_cannot_express_are_named():
    from idmpc.problem import LinearInequality
    r, _ = _swingup_problem(N=4)
    g = LinearInequality(Av=np.eye(4)[:1], b=np.ones(1), name="my_rows")
    with pytest.raises(NotImplementedError, match=r"'my_rows' \(LinearInequality\) is not supported.*--controller "
                                                  "newton"):
        IpoptMPC(_problem_with(r, [g], N=4))


def test_problem_torque_limit_is_respected_by_the_solve():
    """The same solve as with torque_limits=5: the bound binds and holds."""
    from idmpc.problem import TorqueLimits
    r, _ = _swingup_problem(N=10)
    q, v, t = np.array([-np.pi + 0.1, 0.0, 0.0, 0.0]), np.zeros(4), 0.5
    res = IpoptMPC(_problem_with(r, [TorqueLimits(limit=5.0)]), IpoptSettings(max_iter=1000)).solve(t, q, v)
    assert res.converged, res.info.status_msg
    u = res.trajectory.u[:, r.actuated_dofs]
    assert np.abs(u).max() <= 5.0 + 1e-6 and np.abs(u).max() > 4.9
