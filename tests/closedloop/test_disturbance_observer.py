"""The momentum observer against plants with a known disturbance, and the controller wrapper that feeds it.

The plants integrate ABA (forward dynamics) by RK4 sub-steps; the observer uses the
momentum M v and Cᵀ v - g only, so a wrong term (C for Cᵀ, a sign) shows as an O(1)
estimate where the disturbance is zero.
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
    # measured: 3e-6 relative up to t = 2 T, 2e-5 at the end (the quadrature of w over each period)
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
    # measured: 6e-7 |g| on the arm, 1.3e-5 |g| on the spinning floating base
    assert np.abs(est).max() < 2e-4 * g, np.abs(est).max() / g


def test_bad_observer_settings_are_named():
    robot = planar_arm(2)
    with pytest.raises(ValueError, match="time_constant must be a positive number, got 0"):
        MomentumObserver(robot, 0.0, DT)
    with pytest.raises(ValueError, match="sampling_period must be a positive number, got nan"):
        MomentumObserver(robot, 0.1, float("nan"))
    with pytest.raises(TypeError, match="object does not take a disturbance estimate"):
        DisturbanceCompensation(object(), MomentumObserver(robot, 0.1, DT))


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
