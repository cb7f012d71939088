"""Per-stage rigid-body calls of the horizon, results stacked as (N, ...) arrays.

The formulations need, at every stage i of the horizon, Pinocchio's RNEA
derivatives (``dID/dq``, ``dID/dv``, ``M = dID/da`` and ``ID`` itself) or ABA
derivatives. Everything else is batched numpy over the stacks these classes
fill. Two interchangeable backends, chosen by measurement (BENCHMARKS.md):

``"per_stage"``
    one Pinocchio call per stage, its results copied into preallocated stacks.
``"stacked"``
    one *horizon model*: N independent copies of the robot under the universe,
    so that a single Pinocchio call evaluates every stage. Its derivative
    matrices are block diagonal; the stacks are zero-copy strided views of their
    diagonal blocks. It removes N-1 calls and every copy, and wins while
    N * nv is small (the dense (N nv)² outputs grow quadratically).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.lib.stride_tricks import as_strided

#: N * nv up to which "auto" picks the stacked horizon model for RNEA derivatives
STACKED_RNEA_MAX_SIZE = 256


def horizon_model(model: pin.Model, copies: int) -> pin.Model:
    """A model made of ``copies`` independent copies of ``model`` (same order of joints)."""
    big = pin.Model()
    big.name = f"{model.name}x{copies}"
    big.gravity = model.gravity
    for c in range(copies):
        offset = big.njoints - 1
        for j in range(1, model.njoints):
            p = model.parents[j]
            jid = big.addJoint(0 if p == 0 else p + offset, model.joints[j], model.jointPlacements[j],
                               f"{model.names[j]}@{c}")
            big.appendBodyToJoint(jid, model.inertias[j], pin.SE3.Identity())
    big.armature = np.tile(model.armature, copies)
    return big


def _block_diagonal_view(a: np.ndarray, N: int, n: int) -> np.ndarray:
    """Zero-copy (N, n, n) view of the diagonal n x n blocks of an (N n, N n) array."""
    s0, s1 = a.strides
    return as_strided(a, shape=(N, n, n), strides=(n * (s0 + s1), s0, s1), writeable=False)


class RNEADerivativesStack:
    """``tau = ID(q_i, v_i, a_i)`` and its derivatives for N stages.

    After :meth:`compute`, ``tau`` is (N, nv) and ``dq``, ``dv``, ``M`` are
    (N, nv, nv): ``dq[i] = dID/dq`` (tangent), ``dv[i] = dID/dv``, ``M[i] = dID/da``.
    The arrays are overwritten by the next call.
    """

    def __init__(self, model: pin.Model, N: int, backend: str = "auto"):
        if backend not in ("auto", "stacked", "per_stage"):
            raise ValueError(f"backend must be 'auto', 'stacked' or 'per_stage', got {backend!r}")
        nv = model.nv
        if backend == "auto":
            backend = "stacked" if N * nv <= STACKED_RNEA_MAX_SIZE else "per_stage"
        self.backend = backend
        self.model, self.N, self.nv, self.nq = model, N, nv, model.nq
        if backend == "stacked":
            self._big = horizon_model(model, N)
            self._data = self._big.createData()
            q = np.tile(pin.neutral(model), N)
            z = np.zeros(N * nv)
            dq, dv, M = pin.computeRNEADerivatives(self._big, self._data, q, z, z)
            # Pinocchio writes into the same Data buffers on every call: views stay valid.
            self.dq = _block_diagonal_view(dq, N, nv)
            self.dv = _block_diagonal_view(dv, N, nv)
            self.M = _block_diagonal_view(M, N, nv)
            self.tau = self._data.tau.reshape(N, nv)
            if not np.shares_memory(self.tau, self._data.tau):
                raise RuntimeError("pinocchio's data.tau is not exposed as a view; use backend='per_stage'")
        else:
            self._data = model.createData()
            self.tau = np.zeros((N, nv))
            self.dq = np.zeros((N, nv, nv))
            self.dv = np.zeros((N, nv, nv))
            self.M = np.zeros((N, nv, nv))
            self._tau_view = self._data.tau
            self._rows = [(self.tau[i], self.dq[i], self.dv[i], self.M[i]) for i in range(N)]

    def compute(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray) -> None:
        """Evaluate at the (N, nq) configurations ``Q`` and (N, nv) ``V``, ``A``."""
        if self.backend == "stacked":
            pin.computeRNEADerivatives(self._big, self._data, Q.reshape(-1), V.reshape(-1),
                                       np.ascontiguousarray(A).reshape(-1))
            return
        m, d, tau_d, rnea_d = self.model, self._data, self._tau_view, pin.computeRNEADerivatives
        copy = np.copyto
        for i, (tau, dq, dv, M) in enumerate(self._rows):
            dq_i, dv_i, M_i = rnea_d(m, d, Q[i], V[i], A[i])
            copy(tau, tau_d)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(M, M_i)
