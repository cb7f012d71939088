"""Per-stage ABA derivatives of the horizon, results stacked as (N, ...) arrays.

The forward-dynamics formulation (Appendix B) and the Ipopt baseline need, at
every stage i, ``a_i = FD(q_i, v_i, tau_i)`` and its derivatives
``dFD/dq``, ``dFD/dv`` and ``dFD/dtau = M(q_i)^-1``. One
``pin.computeABADerivatives`` call per stage gives all four (the acceleration is
left in ``data.ddq``); the results are copied into preallocated stacks.

Only the per-stage backend exists: a stacked horizon model (see
:mod:`.stage_dynamics`) was measured to be much slower for ABA derivatives,
whose cost on the horizon model grows with the square of N * nv.

Unlike RNEA in the inverse-dynamics formulation, the forward dynamics sits
*inside* the rollout (a_i depends on q_i, v_i, which depend on a_{i-1}), so
:meth:`ABADerivativesStack.rollout` integrates the states and evaluates the
derivatives in the same loop; :meth:`ABADerivativesStack.compute` evaluates
at given states (multiple shooting).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class ABADerivativesStack:
    """``a = FD(q_i, v_i, tau_i)`` and its derivatives for N stages.

    After :meth:`compute` or :meth:`rollout`, ``a`` is (N, nv) and ``dq``, ``dv``,
    ``Minv`` are (N, nv, nv): ``dq[i] = dFD/dq`` (tangent), ``dv[i] = dFD/dv``,
    ``Minv[i] = dFD/dtau``. The arrays are overwritten by the next call.
    """

    backend = "per_stage"

    def __init__(self, model: pin.Model, N: int):
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
            raise ValueError(f"N must be an integer >= 1, got {N!r}")
        nv, nq = model.nv, model.nq
        self.model, self.N, self.nv, self.nq = model, int(N), nv, nq
        self._data = model.createData()
        self.a = np.zeros((N, nv))
        self.dq = np.zeros((N, nv, nv))
        self.dv = np.zeros((N, nv, nv))
        self.Minv = np.zeros((N, nv, nv))
        # rollout buffers
        self.Q = np.zeros((N + 1, nq))
        self.V = np.zeros((N + 1, nv))
        self._rows = [(self.a[i], self.dq[i], self.dv[i], self.Minv[i]) for i in range(N)]
        self._vector_space = all(j.nq == j.nv for j in model.joints[1:]) and nq == nv
        # Pinocchio writes the acceleration into data.ddq in place: keep the view.
        pin.computeABADerivatives(model, self._data, pin.neutral(model), np.zeros(nv), np.zeros(nv))
        self._ddq = self._data.ddq
        self._tmp = np.zeros(nv)
        self._Qrows = list(self.Q)
        self._Vrows = list(self.V)

    def _stage(self, i, q, v, tau):
        a, dq, dv, Minv = self._rows[i]
        dq_i, dv_i, Minv_i = pin.computeABADerivatives(self.model, self._data, q, v, tau)
        np.copyto(a, self._ddq)
        np.copyto(dq, dq_i)
        np.copyto(dv, dv_i)
        np.copyto(Minv, Minv_i)
        return a

    def compute(self, Q: np.ndarray, V: np.ndarray, TAU: np.ndarray) -> None:
        """Evaluate at the given (N, nq) configurations, (N, nv) velocities and torques."""
        stage = self._stage
        for i in range(self.N):
            stage(i, Q[i], V[i], TAU[i])

    def rollout(self, q0: np.ndarray, v0: np.ndarray, TAU: np.ndarray, dtau: float):
        """Explicit Euler rollout q_{i+1} = q_i ⊕ v_i dtau, v_{i+1} = v_i + a_i dtau,
        a_i = FD(q_i, v_i, tau_i), with the derivatives at every stage.

        Returns the internal buffers ``(Q, V)``, shapes (N+1, nq), (N+1, nv).
        """
        Q, V = self.Q, self.V
        Q[0] = q0
        V[0] = v0
        m, d, ddq = self.model, self._data, self._ddq
        aba_d, copy, mul, add = pin.computeABADerivatives, np.copyto, np.multiply, np.add
        tmp = self._tmp
        Qr, Vr = self._Qrows, self._Vrows
        vs = self._vector_space
        for i, (a, dq, dv, Minv) in enumerate(self._rows):
            q, v = Qr[i], Vr[i]
            dq_i, dv_i, Minv_i = aba_d(m, d, q, v, TAU[i])
            copy(a, ddq)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(Minv, Minv_i)
            mul(v, dtau, out=tmp)
            if vs:
                add(q, tmp, out=Qr[i + 1])
            else:
                Qr[i + 1][:] = pin.integrate(m, q, tmp)
            mul(a, dtau, out=tmp)
            add(v, tmp, out=Vr[i + 1])
        return Q, V
