"""Per-stage ABA derivatives of the horizon, results stacked as (N, ...) arrays.

The forward-dynamics formulation (Appendix B) and the Ipopt baseline need, at
every stage i, ``a_i = FD(q_i, v_i, tau_i)`` and its derivatives
``dFD/dq``, ``dFD/dv`` and ``dFD/dtau = M(q_i)^-1``. One
``pin.computeABADerivatives`` call per stage gives all four (the acceleration is
left in ``data.ddq``).

Only the per-stage backend exists: a stacked horizon model (see
:mod:`.stage_dynamics`) was measured to be much slower for ABA derivatives,
whose cost on the horizon model grows with the square of N * nv.

Unlike RNEA in the inverse-dynamics formulation, the forward dynamics sits
*inside* the rollout (a_i depends on q_i, v_i, which depend on a_{i-1}), so
:meth:`ABADerivativesStack.rollout` integrates the states and evaluates the
derivatives in the same loop; :meth:`ABADerivativesStack.compute` evaluates
at given states (multiple shooting).

Hot-loop layout (measured): on a vector space the rollout keeps one row
``[q_i, v_i, a_i]`` per stage, so that a stage costs the Pinocchio call, four
copies (``data.ddq`` and the three derivative matrices) and one product
``x_{i+1} = [q_i, v_i, a_i] @ K`` with ``K = [[I, 0], [dtau I, I], [0, dtau I]]``
(``np.dot`` with ``out``: cheaper than a multiply and an add). One Data per
stage (Pinocchio returns views of its buffers, so the matrix copies could be
replaced by one ``np.concatenate`` each after the loop) was measured slower
for every nv, in the residual: the N Data objects evict each other from the
caches and each Pinocchio call slows down more than the copies cost.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class ABADerivativesStack:
    """``a = FD(q_i, v_i, tau_i)`` and its derivatives for N stages.

    After :meth:`compute` or :meth:`rollout`, ``a`` is (N, nv) and ``dq``, ``dv``,
    ``Minv`` are (N, nv, nv): ``dq[i] = dFD/dq`` (tangent), ``dv[i] = dFD/dv``,
    ``Minv[i] = dFD/dtau``. ``dqv`` is (N, nv, 2 nv), ``[dq[i], dv[i]]`` side by side
    (``dq`` and ``dv`` are views of it). The arrays are overwritten by the next call
    and may be strided views.
    """

    backend = "per_stage"

    def __init__(self, model: pin.Model, N: int):
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
            raise ValueError(f"N must be an integer >= 1, got {N!r}")
        nv, nq = model.nv, model.nq
        N = int(N)
        self.model, self.N, self.nv, self.nq = model, N, nv, nq
        self._vector_space = all(j.nq == j.nv for j in model.joints[1:]) and nq == nv
        self.dqv = np.zeros((N, nv, 2 * nv))
        self.dq = self.dqv[:, :, :nv]
        self.dv = self.dqv[:, :, nv:]
        self.Minv = np.zeros((N, nv, nv))
        self._tmp = np.zeros(nv)
        q_n, z = pin.neutral(model), np.zeros(nv)
        if self._vector_space:
            # rows [q_i, v_i, a_i] (row N: [q_N, v_N, unused])
            self.X = np.zeros((N + 1, 3 * nv))
            self.Q = self.X[:, :nv]
            self.V = self.X[:, nv:2 * nv]
            self.a = self.X[:N, 2 * nv:]
            self._K = np.zeros((3 * nv, 2 * nv))
            self._K[np.arange(2 * nv), np.arange(2 * nv)] = 1.0
            self._Kdiag = self._K[nv:, :].reshape(-1)[::2 * nv + 1]  # the dtau entries
            self._Kdtau = None
        else:
            self.X = None
            self.Q = np.zeros((N + 1, nq))
            self.V = np.zeros((N + 1, nv))
            self.a = np.zeros((N, nv))
        self._data = model.createData()
        pin.computeABADerivatives(model, self._data, q_n, z, z)
        # Pinocchio writes the acceleration into data.ddq in place: keep the view.
        self._ddq = self._data.ddq
        self._rows = [(self.a[i], self.dq[i], self.dv[i], self.Minv[i]) for i in range(N)]
        self._loop = None
        self._loop_tau = None

    # ------------------------------------------------------------------ evaluation at given states
    def compute(self, Q: np.ndarray, V: np.ndarray, TAU: np.ndarray) -> None:
        """Evaluate at the given (N, nq) configurations, (N, nv) velocities and torques."""
        m, aba_d, copy = self.model, pin.computeABADerivatives, np.copyto
        d, ddq = self._data, self._ddq
        for i, (a, dq, dv, Minv) in enumerate(self._rows):
            dq_i, dv_i, Minv_i = aba_d(m, d, Q[i], V[i], TAU[i])
            copy(a, ddq)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(Minv, Minv_i)

    # ------------------------------------------------------------------ rollout
    def _loop_args(self, TAU):
        """Per-stage argument tuples of the vector-space rollout (cached per TAU buffer)."""
        if self._loop is not None and self._loop_tau is TAU:
            return self._loop
        X, nv, N = self.X, self.nv, self.N
        T = [TAU[i] for i in range(N)]
        q = [X[i, :nv] for i in range(N)]
        v = [X[i, nv:2 * nv] for i in range(N)]
        a = [X[i, 2 * nv:] for i in range(N)]
        x = [X[i] for i in range(N)]
        xn = [X[i + 1, :2 * nv] for i in range(N)]
        loop = list(zip(q, v, T, a, x, xn, self.dq, self.dv, self.Minv))
        self._loop, self._loop_tau = loop, TAU
        return loop

    def rollout(self, q0: np.ndarray, v0: np.ndarray, TAU: np.ndarray, dtau: float):
        """Explicit Euler rollout q_{i+1} = q_i ⊕ v_i dtau, v_{i+1} = v_i + a_i dtau,
        a_i = FD(q_i, v_i, tau_i), with the derivatives at every stage.

        The per-stage views of the buffers are built once per ``TAU`` object: pass the
        same (N, nv) buffer at every call. Returns the internal buffers ``(Q, V)``,
        shapes (N+1, nq), (N+1, nv).
        """
        if not self._vector_space:
            return self._rollout_lie(q0, v0, TAU, dtau)
        nv = self.nv
        X, K = self.X, self._K
        X[0, :nv] = q0
        X[0, nv:2 * nv] = v0
        if dtau != self._Kdtau:
            self._Kdiag[:] = dtau
            self._Kdtau = dtau
        m, aba_d, copy, dot = self.model, pin.computeABADerivatives, np.copyto, np.dot
        d, ddq = self._data, self._ddq
        for q, v, tau, a, x, xn, dq, dv, Minv in self._loop_args(TAU):
            dq_i, dv_i, Minv_i = aba_d(m, d, q, v, tau)
            copy(a, ddq)
            dot(x, K, xn)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(Minv, Minv_i)
        return self.Q, self.V

    def _rollout_lie(self, q0, v0, TAU, dtau):
        Q, V = self.Q, self.V
        Q[0] = q0
        V[0] = v0
        m, aba_d, copy = self.model, pin.computeABADerivatives, np.copyto
        tmp = self._tmp
        for i, (a, dq, dv, Minv) in enumerate(self._rows):
            q, v = Q[i], V[i]
            dq_i, dv_i, Minv_i = aba_d(m, self._data, q, v, TAU[i])
            copy(a, self._ddq)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(Minv, Minv_i)
            np.multiply(v, dtau, out=tmp)
            Q[i + 1] = pin.integrate(m, q, tmp)
            V[i + 1] = v + a * dtau
        return Q, V
