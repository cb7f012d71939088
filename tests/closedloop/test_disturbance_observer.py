"""The momentum observer against plants with a known disturbance, and the controller wrapper that feeds it.

The plants integrate ABA (forward dynamics) by RK4 sub-steps; the observer evaluates RNEA
at each period's midpoint, so a wrong term (the end state for the midpoint, a sign) shows
as an O(1) or first-order estimate where the disturbance is zero. Its measurement is also
checked against the sampled momentum balance, evaluated here from CRBA's M, Pinocchio's
C and g (none of which the observer calls).
"""

import math

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.closedloop import (
    DisturbanceCompensation,
    MomentumObserver,
    PinocchioPlant,
    simulate,
)
from tests.conftest import floating_arm

DT = 1e-3


def _trajectory(robot, d_true, n, tau_of_k, q0, v0, dt=DT):
    """The sampled states (n + 1 of each) and held torques (n) of a plant that receives tau + d_true."""
    plant = PinocchioPlant(robot)
    plant.reset(q0, v0)
    Q, V, U = [], [], []
    for k in range(n):
        q, v = plant.state()
        Q.append(q), V.append(v), U.append(tau_of_k(k * dt))
        plant.step(U[-1] + d_true, dt)
    q, v = plant.state()
    return Q + [q], V + [v], U


def _momentum_measurement(robot, q0, v0, q1, v1, tau, dt):
    """The sampled momentum observer's e = (p1 - p0) / dt - tau - (w0 + w1) / 2, p = M v, w = Cᵀ v - g."""
    m, d = robot.model, robot.create_data()

    def p_w(q, v):
        M = pin.crba(m, d, q)
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(m, d, q, v).copy()
        return M @ v, C.T @ v - pin.computeGeneralizedGravity(m, d, q)

    (p0, w0), (p1, w1) = p_w(q0, v0), p_w(q1, v1)
    return (p1 - p0) / dt - tau - 0.5 * (w0 + w1)


def _swinging_arm():
    """A fully actuated 2-link arm, its constant disturbance and the varying torque it is driven by (of t)."""
    return (planar_arm(2), np.array([1.5, -0.7]), lambda t: np.array([2.0 * math.sin(5.0 * t), math.cos(7.0 * t)]),
            np.array([-2.5, 0.4]), np.array([0.5, -1.0]))


def test_measurement_is_the_momentum_balance_to_second_order():
    """Over every period of a swinging arm under a constant d, the midpoint RNEA's e_k and the momentum
    balance's both measure d; their errors (and difference) are second order in the period: halving it
    divides them by about 4."""
    robot, d, tau_of_t, q0, v0 = _swinging_arm()
    err_mid, err_mom, diff = [], [], []
    for dt in (2e-3, 1e-3):
        obs = MomentumObserver(robot, 0.05, dt)
        Q, V, U = _trajectory(robot, d, int(round(1.0 / dt)), tau_of_t, q0, v0, dt)
        e_mid = np.array([obs.measurement(Q[k], V[k], Q[k + 1], V[k + 1], U[k]) for k in range(len(U))])
        e_mom = np.array([_momentum_measurement(robot, Q[k], V[k], Q[k + 1], V[k + 1], U[k], dt)
                          for k in range(len(U))])
        err_mid.append(np.abs(e_mid - d).max())
        err_mom.append(np.abs(e_mom - d).max())
        diff.append(np.abs(e_mid - e_mom).max())
    # measured, dt = 2 ms / 1 ms: 2.0e-4 / 4.9e-5 (midpoint), 4.2e-4 / 1.0e-4 (momentum), 3.9e-4 / 9.9e-5
    # (difference), with |d| = 1.5
    assert err_mid[0] < 5e-4 * np.abs(d).max(), err_mid
    for e in (err_mid, err_mom, diff):
        assert 3.0 < e[0] / e[1] < 5.0, e


def test_measurement_ignores_the_torque_on_passive_joints_and_takes_pinocchios_midpoint(rng):
    """The torque on a passive joint (which has no motor) does not enter e; on a vector space (the arm)
    and on a Lie group (the floating arm) e is RNEA at pin.interpolate's midpoint minus the motors' torque."""
    for robot in (planar_arm(3, passive=[2]), floating_arm()):
        m, d = robot.model, robot.create_data()
        o = MomentumObserver(robot, 0.05, DT)
        q0 = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq))
        q1 = pin.integrate(m, q0, 1e-2 * rng.standard_normal(robot.nv))
        v0, v1, tau = (rng.standard_normal(robot.nv) for _ in range(3))
        motors = np.zeros(robot.nv)
        motors[robot.actuated_dofs] = 1.0
        want = pin.rnea(m, d, pin.interpolate(m, q0, q1, 0.5), 0.5 * (v0 + v1), (v1 - v0) / DT) - motors * tau
        np.testing.assert_allclose(o.measurement(q0, v0, q1, v1, tau), want, rtol=1e-12, atol=1e-9)
        tau_passive = tau.copy()
        tau_passive[robot.passive_dofs] += 10.0
        np.testing.assert_array_equal(o.measurement(q0, v0, q1, v1, tau_passive), o.measurement(q0, v0, q1, v1, tau))


def test_estimate_matches_the_momentum_observers():
    """The filtered estimates of both measurements, over the same swinging arm: both converge to d,
    and they differ by far less than their distance to d at any time."""
    robot, d, tau_of_t, q0, v0 = _swinging_arm()
    T = 0.05
    obs = MomentumObserver(robot, T, DT)
    Q, V, U = _trajectory(robot, d, 1000, tau_of_t, q0, v0)
    ref = np.zeros(robot.nv)
    diff = 0.0
    for k in range(len(U)):
        est = obs.update(Q[k], V[k], U[k - 1] if k else np.zeros(robot.nv))
        if k:
            ref += obs.gain * (_momentum_measurement(robot, Q[k - 1], V[k - 1], Q[k], V[k], U[k - 1], DT) - ref)
        diff = max(diff, np.abs(est - ref).max())
    est = obs.update(Q[-1], V[-1], U[-1])
    ref += obs.gain * (_momentum_measurement(robot, Q[-2], V[-2], Q[-1], V[-1], U[-1], DT) - ref)
    np.testing.assert_allclose(est, d, rtol=2e-4)
    np.testing.assert_allclose(ref, d, rtol=2e-4)
    assert diff < 1e-4 * np.abs(d).max(), diff  # measured: 4.0e-5 |d|


def _observe(robot, d_true, time_constant, n, tau_of_k, q0, v0):
    """Estimates (n, nv) of the observer told tau while the plant receives tau + d_true."""
    plant = PinocchioPlant(robot)
    plant.reset(q0, v0)
    obs = MomentumObserver(robot, time_constant, DT)
    out = np.empty((n, robot.nv))
    tau = np.zeros(robot.nv)
    for k in range(n):
        q, v = plant.state()
        out[k] = obs.update(q, v, tau)
        tau = tau_of_k(k)
        plant.step(tau + d_true, DT)
    return out


def test_estimate_converges_to_a_constant_disturbance():
    """A fully actuated 2-link arm swinging under varying torques and a constant d: the estimate follows the
    first-order response d (1 - exp(-t / T)) and ends at d."""
    robot = planar_arm(2)
    d = np.array([1.5, -0.7])
    T = 0.05
    est = _observe(robot, d, T, 1001, lambda k: np.array([2.0 * math.sin(5e-3 * k), math.cos(7e-3 * k)]),
                   np.array([-2.5, 0.4]), np.array([0.5, -1.0]))
    # measured: 3e-6 relative up to t = 2 T, 1.5e-5 at the end (the midpoint rule over each period)
    for k in (25, 50, 100):  # k estimates after the first measurement: d (1 - exp(-k dt / T))
        np.testing.assert_allclose(est[k], d * (1.0 - math.exp(-k * DT / T)), rtol=1e-4)
    np.testing.assert_allclose(est[-1], d, rtol=2e-4)


@pytest.mark.parametrize("case", ["arm-passive", "floating-base"])
def test_estimate_is_zero_without_disturbance(case):
    """The plant is the model: the estimate stays at the quadrature error (second order in the period)."""
    if case == "arm-passive":
        robot = planar_arm(3, passive=[2])
        q0, v0 = np.array([-2.0, 0.5, 0.3]), np.array([1.0, -0.5, 2.0])
    else:
        robot = floating_arm(2)
        pin.seed(3)
        q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
        v0 = np.random.default_rng(0).standard_normal(robot.nv)
    mask = np.zeros(robot.nv)
    mask[robot.actuated_dofs] = 1.0
    est = _observe(robot, np.zeros(robot.nv), 0.05, 500, lambda k: mask * math.sin(6e-3 * k), q0, v0)
    g = np.abs(pin.computeGeneralizedGravity(robot.model, robot.create_data(), q0)).max()
    # measured: 6e-7 |g| on the arm, 1.5e-5 |g| on the spinning floating base
    assert np.abs(est).max() < 2e-4 * g, np.abs(est).max() / g


def test_bad_observer_settings_are_named():
    robot = planar_arm(2)
    with pytest.raises(ValueError, match="time_constant must be a positive number, got 0"):
        MomentumObserver(robot, 0.0, DT)
    with pytest.raises(ValueError, match="sampling_period must be a positive number, got nan"):
        MomentumObserver(robot, 0.1, float("nan"))
    with pytest.raises(TypeError, match="object does not take a disturbance estimate"):
        DisturbanceCompensation(object(), MomentumObserver(robot, 0.1, DT))


def test_bad_measurements_are_named_and_leave_the_estimate():
    robot = planar_arm(2)
    obs = MomentumObserver(robot, 0.1, DT)
    q, v = np.array([0.1, 0.2]), np.array([0.3, -0.1])
    with pytest.raises(ValueError, match=r"momentum observer: q must have shape \(2,\), got \(3,\)"):
        obs.update(np.zeros(3), v, np.zeros(2))
    with pytest.raises(ValueError, match="momentum observer: v contains NaN or inf"):
        obs.update(q, np.array([0.0, np.nan]), np.zeros(2))
    obs.update(q, v, np.zeros(2))
    est = obs.update(q + 1e-4, v, np.array([1.0, 2.0])).copy()
    with pytest.raises(ValueError, match="momentum observer: q contains NaN or inf"):
        obs.update(np.array([np.inf, 0.0]), v, np.zeros(2))
    with pytest.raises(ValueError, match="momentum observer: the applied torque contains NaN or inf"):
        obs.update(q, v, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"momentum observer: v must have shape \(2,\), got \(1,\)"):
        obs.update(q, np.zeros(1), np.zeros(2))
    with pytest.raises(ValueError, match=r"momentum observer: the applied torque must have shape \(2,\), got \(3,\)"):
        obs.update(q, v, np.zeros(3))
    np.testing.assert_array_equal(obs.estimate, est)


class _Recorder:
    """A controller that records the disturbance it is given and applies a torque on every joint."""

    def __init__(self, nv):
        self.nv, self.given, self.info = nv, [], None

    def set_disturbance(self, d):
        self.given.append(np.array(d))

    def init(self, t, q, v):
        pass

    def update(self, t, q, v):
        from types import SimpleNamespace
        self.info = SimpleNamespace(residual_norm=0.0, gmres_residual=0.0)
        return np.ones(self.nv)


def test_wrapper_sets_the_estimate_before_each_update_with_the_applied_torque():
    """The observer sees the applied torque (passive components zero): on the model itself the estimate
    stays zero although the controller asks for torque on the passive joint too."""
    robot = planar_arm(3, passive=[2])
    inner = _Recorder(robot.nv)
    wrapped = DisturbanceCompensation(inner, MomentumObserver(robot, 0.02, DT))
    simulate(PinocchioPlant(robot), wrapped, np.array([-2.0, 0.5, 0.3]), np.zeros(3), 0.2, DT)
    assert len(inner.given) == 1 + 200  # init, then before every update
    assert np.all(inner.given[0] == 0.0) and np.all(inner.given[1] == 0.0)  # no estimate before two measurements
    assert np.abs(np.array(inner.given)).max() < 1e-4


@pytest.mark.parametrize("controller", ["newton", "cgmres"])
def test_a_bound_estimate_gives_the_torques_of_one_set_at_each_update(controller):
    """Both solvers read the observer's estimate in place (bind_disturbance): over a run whose plant is 20 %
    heavier (the estimate moving at every update) their torques are those of the same solver given the
    estimate by set_disturbance before each update."""
    from idmpc.experiments.swingup import SwingupSettings, build
    s = SwingupSettings(controller=controller, simulator="pinocchio", disturbance_estimate=True,
                        q0=(1.0, -0.5, 0.3, 0.0))
    from idmpc.closedloop.disturbances import Disturbances
    robot, _, _ = build(s)
    heavy = Disturbances(mass_scale=1.2).plant_robot(robot)
    logs = []
    for bind in (True, False):
        wrapped = DisturbanceCompensation(build(s)[2], MomentumObserver(robot, s.disturbance_time_constant, DT))
        wrapped._bind = bind
        logs.append(simulate(PinocchioPlant(heavy), wrapped, *s.initial_state(), 0.05, DT))
        assert np.abs(wrapped.observer.estimate).max() > 1e-2
        model = wrapped.controller.stages if controller == "newton" else wrapped.controller.formulation
        assert (model.disturbance is wrapped.observer.estimate) == bind
    np.testing.assert_array_equal(logs[0].u, logs[1].u)


def test_bind_takes_only_a_float_vector_of_nv():
    from idmpc.solver import NewtonRiccati  # noqa: F401  (the stage model is the solver's)
    from idmpc.experiments.swingup import SwingupSettings, build
    solver = build(SwingupSettings(controller="newton", simulator="pinocchio"))[2]
    with pytest.raises(ValueError, match=r"bind takes a float64 array of shape \(4,\), got ndarray int64 \(4,\)"):
        solver.bind_disturbance(np.zeros(4, dtype=np.int64))
    with pytest.raises(ValueError, match=r"shape \(4,\), got list"):
        solver.bind_disturbance([0.0] * 4)
    with pytest.raises(ValueError, match="disturbance contains NaN or inf"):
        solver.bind_disturbance(np.array([0.0, np.nan, 0.0, 0.0]))
