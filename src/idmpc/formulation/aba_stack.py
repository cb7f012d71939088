"""Per-stage ABA derivatives of the horizon, results stacked as (N, ...) arrays.

The forward-dynamics formulation (Appendix B) and the Ipopt baseline need, at
every stage i, ``a_i = FD(q_i, v_i, tau_i)`` and its derivatives
``dFD/dq``, ``dFD/dv`` and ``dFD/dtau = M(q_i)^-1``. One
``pin.computeABADerivatives`` call per stage gives all four (the acceleration is
left in ``data.ddq``).

Only the per-stage backend exists: on a stacked horizon model (see
:mod:`idmpc.stage.dynamics`) the cost of ABA derivatives grows with the square of
N * nv.

Unlike RNEA in the inverse-dynamics formulation, the forward dynamics sits
*inside* the rollout (a_i depends on q_i, v_i, which depend on a_{i-1}), so
:meth:`ABADerivativesStack.rollout` integrates the states and evaluates the
derivatives in the same loop; :meth:`ABADerivativesStack.compute` evaluates
at given states (multiple shooting).

Hot-loop layout: on a vector space the rollout keeps one row ``[q_i, v_i, a_i]``
per stage; after its Pinocchio call a stage makes one compiled call
(:func:`._fd_kernels.rollout_stage`) that copies ``data.ddq`` and the three
derivative matrices into the stacks (through an address table, see
:mod:`idmpc.stage.buffers`) and takes the Euler step into the next row. One Data
serves all stages: N Data would evict each other from the caches, and each
Pinocchio call would slow down more than the copies cost.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..stage.buffers import check_table, copy_table, gather
from ._fd_kernels import rollout_stage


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
        else:
            self.X = None
            self.Q = np.zeros((N + 1, nq))
            self.V = np.zeros((N + 1, nv))
            self.a = np.zeros((N, nv))
        self._data = model.createData()
        outs = (self._data.ddq, *pin.computeABADerivatives(model, self._data, q_n, z, z))
        # Pinocchio writes into the same Data buffers on every call: copy them by address.
        check_table(copy_table([(x, x) for x in outs]),
                    (self._data.ddq, *pin.computeABADerivatives(model, self._data, q_n, z, z)))
        self._outs = outs
        self._ddq = outs[0]
        self._tables = [copy_table(zip(outs, (self.a[i], self.dq[i], self.dv[i], self.Minv[i]))) for i in range(N)]
        self._loop = None
        self._loop_tau = None
        self._Qin, self._Vin, self._Tin = np.zeros((N, nq)), np.zeros((N, nv)), np.zeros((N, nv))
        self._compute_loop = list(zip(self._Qin, self._Vin, self._Tin, self._tables))
        gather(self._tables[0])  # compile (or load from the cache) now
        if self._vector_space:
            rollout_stage(self._tables[0], np.zeros((2, 3 * nv)), 0, 0.0)
            self.a[0] = 0.0

    def __reduce_ex__(self, protocol):
        # the copy tables hold raw addresses of this object's Data and stacks: a copy would write
        # into the original's memory. Build a new one instead.
        raise TypeError(f"{type(self).__name__} cannot be copied or pickled (it holds raw buffer addresses)")

    # ------------------------------------------------------------------ evaluation at given states
    def compute(self, Q: np.ndarray, V: np.ndarray, TAU: np.ndarray) -> None:
        """Evaluate at the given (N, nq) configurations, (N, nv) velocities and torques."""
        N = self.N  # the arrays may hold more rows (e.g. a terminal state): stages 0..N-1
        np.copyto(self._Qin, Q[:N])
        np.copyto(self._Vin, V[:N])
        np.copyto(self._Tin, TAU[:N])
        m, aba_d, g, d = self.model, pin.computeABADerivatives, gather, self._data
        for q, v, tau, table in self._compute_loop:
            aba_d(m, d, q, v, tau)
            g(table)

    # ------------------------------------------------------------------ rollout
    def _loop_args(self, TAU):
        """Per-stage argument tuples of the vector-space rollout (cached per TAU buffer)."""
        if self._loop is not None and self._loop_tau is TAU:
            return self._loop
        X, nv, N = self.X, self.nv, self.N
        loop = [(X[i, :nv], X[i, nv:2 * nv], TAU[i], i, self._tables[i]) for i in range(N)]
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
        X = self.X
        X[0, :nv] = q0
        X[0, nv:2 * nv] = v0
        self.rollout_from_start(TAU, dtau)
        return self.Q, self.V

    def rollout_from_start(self, TAU: np.ndarray, dtau: float) -> None:
        """:meth:`rollout` from the initial state already in ``X[0]`` (vector spaces only)."""
        m, aba_d, step = self.model, pin.computeABADerivatives, rollout_stage
        d, X = self._data, self.X
        dtau = float(dtau)
        for q, v, tau, i, table in self._loop_args(TAU):
            aba_d(m, d, q, v, tau)
            step(table, X, i, dtau)

    def _rollout_lie(self, q0, v0, TAU, dtau):
        Q, V = self.Q, self.V
        Q[0] = q0
        V[0] = v0
        m, aba_d, g = self.model, pin.computeABADerivatives, gather
        tmp = self._tmp
        for i, table in enumerate(self._tables):
            q, v = Q[i], V[i]
            aba_d(m, self._data, q, v, TAU[i])
            g(table)
            np.multiply(v, dtau, out=tmp)
            Q[i + 1] = pin.integrate(m, q, tmp)
            V[i + 1] = v + self.a[i] * dtau
        return Q, V
