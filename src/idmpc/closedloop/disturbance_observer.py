"""Offset-free control: a constant generalized disturbance estimated from the measured motion.

A generalized force d that the model lacks (model error, unmodelled loads) enters the
equations of motion beside the applied torque tau,

    M(q) v̇ + C(q, v) v + g(q) = tau + d,   that is   d = RNEA(q, v, v̇) - tau.

Over one sampling period the torque is held (tau_{k-1} from the measurement (q_{k-1},
v_{k-1}) to the next, (q_k, v_k)) and the motion is smooth, so this balance holds at the
period's midpoint t_{k-1/2}, where the samples give the state and the acceleration to
second order:

    q_{k-1/2} = q_{k-1} ⊕ ½ (q_k ⊖ q_{k-1})    = q(t_{k-1/2}) + O(Δt²)   (``pin.interpolate``),
    v_{k-1/2} = (v_{k-1} + v_k) / 2            = v(t_{k-1/2}) + O(Δt²),
    a_{k-1/2} = (v_k - v_{k-1}) / Δt           = v̇(t_{k-1/2}) + O(Δt²)   (central difference),

and :meth:`MomentumObserver.measurement` is

    e_k = RNEA(q_{k-1/2}, v_{k-1/2}, a_{k-1/2}) - tau_{k-1} = d + O(Δt²):

one RNEA per sample (and the interpolation). It is the sampled momentum observer of De
Luca and Mattone, whose momentum p = M v obeys ṗ = tau + d + Cᵀ v - g (Ṁ = C + Cᵀ), to
the same order: (p_k - p_{k-1}) / Δt - tau_{k-1} - (w_k + w_{k-1}) / 2 with w = Cᵀ v - g
is the trapezoidal quadrature of the same balance over the period, but needs M v, C and g
at every sample (three Pinocchio calls). Both difference v over one period: measurement
noise δv enters either as M (δv_k - δv_{k-1}) / Δt, which the filter below smooths.

The estimate is the first-order filter of e_k, d̂_k = d̂_{k-1} + γ (e_k - d̂_{k-1}),
γ = 1 - exp(-Δt / T): the continuous observer's ṙ = (d - r) / T, so that a constant d is
followed as d (1 - exp(-t / T)).

:class:`DisturbanceCompensation` wraps a controller that has ``set_disturbance(d)``
(C/GMRES on the inverse-dynamics formulation, Gauss-Newton/Riccati): before each update
it feeds the observer's estimate to the controller's model, u = ID(q, v, a, f) - d̂,
so that a constant d is compensated at steady state.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numba import njit

from ..robot import Robot


# the per-sample arithmetic around the Pinocchio calls, compiled: each numpy call on these (nv,) vectors
# costs about as much as the RNEA itself
@njit(cache=True, nogil=True)
def _midpoint(q0, q1, v0, v1, rate, q_mid, v_mid, a):
    """v_mid = (v0 + v1) / 2 and a = (v1 - v0) rate: the midpoint velocity and acceleration of one period; on a
    vector space (q_mid of q0's size), q_mid = q0 + (q1 - q0) / 2, which is ``pin.interpolate(model, q0, q1,
    0.5)`` there (its formula), else q_mid is left alone."""
    for i in range(v0.shape[0]):
        v_mid[i] = 0.5 * (v0[i] + v1[i])
        a[i] = (v1[i] - v0[i]) * rate
    if q_mid.shape[0] == q0.shape[0]:
        for i in range(q0.shape[0]):
            q_mid[i] = q0[i] + 0.5 * (q1[i] - q0[i])


@njit(cache=True, nogil=True)
def _residual(id_torque, tau, motors, e):
    """e = id_torque - motors tau (the applied torque, zero on the joints without a motor); whether every entry
    is finite."""
    finite = True
    for i in range(e.shape[0]):
        e[i] = id_torque[i] - motors[i] * tau[i]
        finite = finite and math.isfinite(e[i])
    return finite


@njit(cache=True, nogil=True)
def _follow(id_torque, tau, motors, e, estimate, gain, q_prev, q, v_prev, v):
    """e = id_torque - motors tau (:func:`_residual`); if it is finite, estimate += gain (e - estimate), the
    measurement (q, v) kept as the previous one, and True; else False, with the estimate and the previous one
    as they were."""
    if not _residual(id_torque, tau, motors, e):
        return False
    for i in range(e.shape[0]):
        estimate[i] += gain * (e[i] - estimate[i])
    for i in range(q.shape[0]):
        q_prev[i] = q[i]
    for i in range(v.shape[0]):
        v_prev[i] = v[i]
    return True


class MomentumObserver:
    """The estimate d̂ (nv,) of a constant generalized disturbance, from sampled (q, v) and the applied torques.

    ``time_constant`` T [s] of the estimate's first-order response; ``sampling_period`` Δt [s]
    between the measurements given to :meth:`update`. The torques given to it are the motors': their
    components on the robot's passive joints (which have none) are taken as zero.
    """

    def __init__(self, robot: Robot, time_constant: float, sampling_period: float):
        for name, value in (("time_constant", time_constant), ("sampling_period", sampling_period)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f"momentum observer: {name} must be a positive number, got {value!r}")
        self.robot = robot
        self.time_constant = float(time_constant)
        self.sampling_period = float(sampling_period)
        self.gain = 1.0 - math.exp(-self.sampling_period / self.time_constant)
        self._data = robot.create_data()
        self._rate = 1.0 / self.sampling_period
        self.estimate = np.zeros(robot.nv)
        # the previous measurement, and the buffers of one period's midpoint velocity, acceleration and e
        self._q0, self._v0 = np.zeros(robot.nq), np.zeros(robot.nv)
        self._v_mid, self._a, self._e = np.zeros(robot.nv), np.zeros(robot.nv), np.zeros(robot.nv)
        # on a vector space the midpoint configuration is written by the midpoint kernel into this buffer;
        # else it is pin.interpolate's, and the buffer is empty
        self._q_mid = np.zeros(robot.nq if robot.is_vector_space else 0)
        self._motors = np.zeros(robot.nv)
        self._motors[robot.actuated_dofs] = 1.0
        self._started = False
        # compiled (or loaded from numba's disk cache) here, not at the first measurement of a closed loop
        _midpoint(self._q0, self._q0, self._v0, self._v0, self._rate, self._q_mid, self._v_mid, self._a)
        _residual(self._e, self._v0, self._motors, self._e)
        _follow(self._v0, self._v0, self._motors, self._e, self._v_mid, 0.0, self._q0.copy(), self._q0, self._a,
                self._v0)

    def reset(self, d0=None) -> None:
        """Forget the measurements; the estimate restarts from ``d0`` (default zero)."""
        # in place: a controller may read the estimate from this array (bind_disturbance)
        self.estimate[:] = 0.0 if d0 is None else self.robot.check_generalized_force(d0, "d0")
        self._started = False

    def _midpoint_inverse_dynamics(self, q0, v0, q1, v1) -> np.ndarray:
        """RNEA(q_{k-1/2}, v_{k-1/2}, (v_k - v_{k-1}) / Δt) (Pinocchio's array) of the period from (q0, v0) to
        (q1, v1), float64 contiguous arrays of their shapes (the kernels do not check)."""
        q_mid = self._q_mid
        _midpoint(q0, q1, v0, v1, self._rate, q_mid, self._v_mid, self._a)
        if q_mid.shape[0] != q0.shape[0]:
            q_mid = pin.interpolate(self.robot.model, q0, q1, 0.5)
        return pin.rnea(self.robot.model, self._data, q_mid, self._v_mid, self._a)

    def measurement(self, q0, v0, q1, v1, tau) -> np.ndarray:
        """e_k = RNEA(q_{k-1/2}, v_{k-1/2}, (v_k - v_{k-1}) / Δt) - tau (nv,): the disturbance measured over one
        sampling period, from (q0, v0) to (q1, v1) under the held torque ``tau`` of the motors (see the module);
        a new array."""
        q0, v0 = self.robot.check_state(q0, v0, "momentum observer")
        q1, v1 = self.robot.check_state(q1, v1, "momentum observer")
        tau = self.robot.check_generalized_force(tau, "momentum observer: the applied torque")
        _residual(self._midpoint_inverse_dynamics(*(np.ascontiguousarray(x) for x in (q0, v0, q1, v1))), tau,
                  self._motors, self._e)
        return self._e.copy()

    def update(self, q, v, tau) -> np.ndarray:
        """The estimate after the measurement (q, v), ``tau`` the generalized torque of the motors since the
        previous one (ignored at the first measurement; its passive components are taken as zero). Returns the
        estimate (the observer's array: copy it to keep it).

        Raises ``ValueError`` naming the problem for a state or a torque of the wrong shape or not finite (the
        estimate and the previous measurement are then left as they were)."""
        q, v = np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(v, dtype=float)
        tau = np.ascontiguousarray(tau, dtype=float)
        if q.shape != self._q0.shape or v.shape != self._v0.shape:
            self.robot.check_state(q, v, "momentum observer")  # raises, naming the shape
        if tau.shape != self._v0.shape:
            self.robot.check_generalized_force(tau, "momentum observer: the applied torque")  # raises
        if not self._started:
            q, v = self.robot.check_state(q, v, "momentum observer")
            np.copyto(self._q0, q)
            np.copyto(self._v0, v)
            self._started = True
            return self.estimate
        # NaN and inf in q, v or tau propagate to e
        if not _follow(self._midpoint_inverse_dynamics(self._q0, self._v0, q, v), tau, self._motors, self._e,
                       self.estimate, self.gain, self._q0, q, self._v0, v):
            self.robot.check_state(q, v, "momentum observer")  # raises for a state not finite
            self.robot.check_generalized_force(tau, "momentum observer: the applied torque")
            raise ValueError(f"momentum observer: the disturbance measured at q = {q}, v = {v} overflows")
        return self.estimate


class DisturbanceCompensation:
    """A controller whose model takes the disturbance estimated by a :class:`MomentumObserver` at every update.

    ``controller`` has ``init(t, q, v)``, ``update(t, q, v) -> u``, ``info`` and
    ``set_disturbance(d)``; one that also has ``bind_disturbance(array)`` (both solvers) reads the
    observer's estimate in place, without a copy and a check at every update. The observer sees the
    controller's u (it takes the passive components as zero, as the plant applies them).
    """

    def __init__(self, controller, observer: MomentumObserver):
        if not callable(getattr(controller, "set_disturbance", None)):
            raise TypeError(f"{type(controller).__name__} does not take a disturbance estimate "
                            "(it has no set_disturbance)")
        self.controller = controller
        self.observer = observer
        self._bind = callable(getattr(controller, "bind_disturbance", None))
        # the torque applied since the last measurement: the controller's last u, read before its next update
        self._applied = np.zeros(observer.robot.nv)

    @property
    def info(self):
        return self.controller.info

    def init(self, t0: float, q0, v0):
        """The observer restarts (its first measurement is the first update's); the controller's init."""
        self.observer.reset()
        self._applied = np.zeros(self.observer.robot.nv)
        if self._bind:
            self.controller.bind_disturbance(self.observer.estimate)
        else:
            self.controller.set_disturbance(self.observer.estimate)
        return self.controller.init(t0, q0, v0)

    def update(self, t: float, q, v) -> np.ndarray:
        d = self.observer.update(q, v, self._applied)  # updates the array the controller reads, if bound
        if not self._bind:
            self.controller.set_disturbance(d)
        u = self.controller.update(t, q, v)
        self._applied = u
        return u
