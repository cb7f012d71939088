"""Offset-free control: a constant generalized disturbance estimated from the measured motion.

The model's generalized momentum p = M(q) v obeys, with the applied torque tau and a
generalized force d that the model lacks (model error, unmodelled loads),

    ṗ = tau + d + C(q, v)ᵀ v - g(q)

(Ṁ = C + Cᵀ). :class:`MomentumObserver` is the momentum observer of De Luca and
Mattone in sampled form: over one sampling period, with the torque held, the momentum
change p_k - p_{k-1} is the integral of the right-hand side, so that

    e_k = (p_k - p_{k-1}) / Δt - tau_{k-1} - (w_k + w_{k-1}) / 2,    w = Cᵀ v - g,

measures d without differentiating v (the momentum increment is exact, the quadrature
of w is second order), and the estimate is its first-order filter, d̂_k = d̂_{k-1} +
γ (e_k - d̂_{k-1}), γ = 1 - exp(-Δt / T): the continuous observer's ṙ = (d - r) / T.
p = M v is ``rnea(q, 0, v) - g`` (no M formed), C and g are Pinocchio's
(``computeCoriolisMatrix``, ``computeGeneralizedGravity``).

:class:`DisturbanceCompensation` wraps a controller that has ``set_disturbance(d)``
(C/GMRES on the inverse-dynamics formulation, Gauss-Newton/Riccati): before each update
it feeds the observer's estimate to the controller's model, u = ID(q, v, a, f) - d̂,
so that a constant d is compensated at steady state.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from ..robot import Robot


class MomentumObserver:
    """The estimate d̂ (nv,) of a constant generalized disturbance, from sampled (q, v) and the applied torques.

    ``time_constant`` T [s] of the estimate's first-order response; ``sampling_period`` Δt [s]
    between the measurements given to :meth:`update`.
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
        self.estimate = np.zeros(robot.nv)
        self._zero = np.zeros(robot.nv)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # (p, w) at the previous measurement

    def reset(self, d0=None) -> None:
        """Forget the measurements; the estimate restarts from ``d0`` (default zero)."""
        self.estimate = np.zeros(self.robot.nv) if d0 is None else self.robot.check_generalized_force(d0, "d0")
        self._prev = None

    def _momentum_terms(self, q, v):
        """(p = M v, w = Cᵀ v - g) at (q, v)."""
        m, d = self.robot.model, self._data
        g = pin.computeGeneralizedGravity(m, d, q).copy()
        p = pin.rnea(m, d, q, self._zero, v) - g  # RNEA(q, 0, a) = M a + g: M v without forming M
        C = pin.computeCoriolisMatrix(m, d, q, v)
        return p, C.T @ v - g

    def update(self, q, v, tau) -> np.ndarray:
        """The estimate after the measurement (q, v), ``tau`` the generalized torque applied since the previous one
        (ignored at the first measurement). Returns the estimate (the observer's array: copy it to keep it)."""
        q, v = self.robot.check_state(q, v, "momentum observer")
        p, w = self._momentum_terms(q, v)
        if self._prev is not None:
            p0, w0 = self._prev
            e = (p - p0) / self.sampling_period - tau - 0.5 * (w + w0)
            self.estimate += self.gain * (e - self.estimate)
        self._prev = (p, w)
        return self.estimate


class DisturbanceCompensation:
    """A controller whose model takes the disturbance estimated by a :class:`MomentumObserver` at every update.

    ``controller`` has ``init(t, q, v)``, ``update(t, q, v) -> u``, ``info`` and
    ``set_disturbance(d)``. The observer sees the torque the plant applies, u with its
    passive components zero.
    """

    def __init__(self, controller, observer: MomentumObserver):
        if not callable(getattr(controller, "set_disturbance", None)):
            raise TypeError(f"{type(controller).__name__} does not take a disturbance estimate "
                            "(it has no set_disturbance)")
        self.controller = controller
        self.observer = observer
        self._mask = np.zeros(observer.robot.nv)
        self._mask[observer.robot.actuated_dofs] = 1.0
        self._applied = np.zeros(observer.robot.nv)  # the torque applied since the last measurement

    @property
    def info(self):
        return self.controller.info

    def init(self, t0: float, q0, v0):
        """The observer restarts (its first measurement is the first update's); the controller's init."""
        self.observer.reset()
        self.controller.set_disturbance(self.observer.estimate)
        return self.controller.init(t0, q0, v0)

    def update(self, t: float, q, v) -> np.ndarray:
        self.controller.set_disturbance(self.observer.update(q, v, self._applied))
        u = self.controller.update(t, q, v)
        self._applied = u * self._mask
        return u
