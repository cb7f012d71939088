"""Per-stage rigid-body calls of the horizon, results stacked as (N, ...) arrays.

The formulations need, at every stage i of the horizon, Pinocchio's RNEA
derivatives (``dID/dq``, ``dID/dv``, ``M = dID/da`` and ``ID`` itself) or ABA
derivatives. Everything else is batched over the stacks these classes fill.
Three interchangeable backends, chosen by measurement (BENCHMARKS.md):

``"per_stage"``
    one Pinocchio call per stage; its four results are copied into the stacks by
    one compiled call per stage (:mod:`.buffers`: ~0.2 us, against ~0.5 us
    for each of the four ``np.copyto`` it replaced).
``"chunked"``
    one *horizon model* of K independent copies of the robot per call, so that
    ceil(N / K) Pinocchio calls evaluate the horizon; the diagonal blocks of their
    block-diagonal outputs are copied into the stacks by one compiled call per
    chunk. A call on K copies costs less than K calls (one Python/pybind dispatch,
    one argument conversion): measured per stage, -27 % at nv = 4 (K = 10), -19 % at
    8 (K = 5), -7 % at 16, -5 % at 24 and -2 % at 32 (K = 2).
``"stacked"``
    one horizon model of all N stages; the stacks are zero-copy strided views of
    the diagonal blocks of its outputs (the dense (N nv)² outputs grow
    quadratically, so it only suits small N * nv).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.lib.stride_tricks import as_strided

from .buffers import copy_table, gather

#: "auto": stages per Pinocchio call by nv. Measured on the n-link arms, N = 50, medians of
#: interleaved stage loops (us; K = 1 / best K): nv = 4: 206 / 141 (K = 5-10), 6: 279 / 212 (5),
#: 8: 282 / 242 (5-10), 12: 465 / 419 (5), 16: 579 / 546 (2-4), 24: 978 / 949 (2), 32: 1631 / 1601 (2).
#: K * nv of about 40 below nv = 16, then two stages per call.
CHUNK_DOFS = 40
CHUNK_MAX_NV = 32


def auto_chunk(nv: int, N: int) -> int:
    """Stages per call that the "auto" backend uses (1: per stage)."""
    if nv > CHUNK_MAX_NV:
        return 1
    return max(1, min(N, CHUNK_DOFS // nv if nv < 16 else 2))


#: the largest nv of a horizon model that the stage layer gives a Data for several stages' kinematics:
#: Pinocchio's Data of a model with nv degrees of freedom holds 8 nv³ doubles (its second-order
#: derivative tensors), 134 MB at nv = 128, 2.5 GB for 19 copies of ANYmal (nv = 342).
HORIZON_DATA_MAX_NV = 128


def horizon_copies(nv: int, K: int) -> int:
    """Copies per horizon model (at most K) when K stages' kinematics are computed on horizon models with a
    Data each: their nv stays within :data:`HORIZON_DATA_MAX_NV`."""
    return max(1, min(K, HORIZON_DATA_MAX_NV // nv))


def horizon_pieces(model: pin.Model, K: int, shared_data: bool = False) -> list:
    """K stages in balanced pieces of at most :func:`horizon_copies` copies: [(first stage s, end e, the
    horizon model of e - s copies, a Data of it)], the models built once per size; the Data one per piece,
    or with ``shared_data`` one per size (for calls whose outputs are read before the next piece's)."""
    n = -(-K // horizon_copies(model.nv, K))
    models, datas, pieces, s = {}, {}, [], 0
    for c in range(n):
        k = K // n + (1 if c < K % n else 0)
        if k not in models:
            models[k] = horizon_model(model, k)
        big = models[k]
        if not shared_data:
            bd = big.createData()
        else:
            if k not in datas:
                datas[k] = big.createData()
            bd = datas[k]
        pieces.append((s, s + k, big, bd))
        s += k
    return pieces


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


def chunk_plan(model, N: int, K: int) -> list:
    """N stages in balanced chunks of at most K: [(first stage, size k, (model, data, outs))], with per
    distinct size k the horizon model of k copies (the model itself for k = 1), one Data and its
    ``computeRNEADerivatives`` output buffers outs = (tau, dtau_dq, dtau_dv, M), checked not to move
    between calls (the callers read them by address)."""
    n_chunks = math.ceil(N / K)
    sizes = [N // n_chunks + (1 if c < N % n_chunks else 0) for c in range(n_chunks)]
    per_size, plan, i0 = {}, [], 0
    for k in sizes:
        if k not in per_size:
            m = model if k == 1 else horizon_model(model, k)
            d = m.createData()
            q, z = pin.neutral(m), np.zeros(m.nv)
            outs = (d.tau, *pin.computeRNEADerivatives(m, d, q, z, z))
            again = (d.tau, *pin.computeRNEADerivatives(m, d, q, z, z))
            if any(x.ctypes.data != y.ctypes.data for x, y in zip(outs, again)):
                raise RuntimeError("Pinocchio's output buffers move between calls")  # pragma: no cover
            per_size[k] = (m, d, outs)
        plan.append((i0, k, per_size[k]))
        i0 += k
    return plan


class RNEADerivativesStack:
    """``tau = ID(q_i, v_i, a_i)`` and its derivatives for N stages.

    After :meth:`compute`, ``tau`` is (N, nv) and ``dq``, ``dv``, ``M`` are
    (N, nv, nv): ``dq[i] = dID/dq`` (tangent), ``dv[i] = dID/dv``, ``M[i] = dID/da``.
    The arrays are overwritten by the next call (with ``"stacked"``, read-only views).

    ``chunk``: stages per Pinocchio call of the ``"chunked"`` backend (default
    :func:`auto_chunk`); ``"per_stage"`` is ``"chunked"`` with one stage per call.
    """

    def __init__(self, model: pin.Model, N: int, backend: str = "auto", chunk: int | None = None):
        if backend not in ("auto", "stacked", "chunked", "per_stage"):
            raise ValueError(f"backend must be 'auto', 'stacked', 'chunked' or 'per_stage', got {backend!r}")
        nv = model.nv
        if chunk is not None and (isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1):
            raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
        if backend == "auto":
            K = auto_chunk(nv, N) if chunk is None else int(chunk)
            backend = "per_stage" if K == 1 else "chunked"
        elif backend == "chunked":
            K = auto_chunk(nv, N) if chunk is None else int(chunk)
        else:
            K = 1 if backend == "per_stage" else N
        K = min(K, N)
        self.backend = backend
        self.chunk = K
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
            return
        self.tau = np.zeros((N, nv))
        self.dq = np.zeros((N, nv, nv))
        self.dv = np.zeros((N, nv, nv))
        # Pinocchio's M is column-major: so is each M[i] (a transposed view), and its copy is contiguous
        self.M = np.zeros((N, nv, nv)).transpose(0, 2, 1)
        # the inputs are copied into these first, so that the per-chunk views are built once
        self._Qin, self._Vin, self._Ain = np.zeros((N, self.nq)), np.zeros((N, nv)), np.zeros((N, nv))
        self._chunks = []
        plan = chunk_plan(model, N, K)
        for i0, k, (m, d, (tau_d, dq_d, dv_d, M_d)) in plan:
            pairs = []
            for j in range(k):  # stage i0 + j is copy j of the chunk's model: diagonal block j
                b = slice(j * nv, (j + 1) * nv)
                i = i0 + j
                pairs += [(tau_d[b], self.tau[i]), (dq_d[b, b], self.dq[i]), (dv_d[b, b], self.dv[i]),
                          (M_d[b, b], self.M[i])]
            rows = slice(i0, i0 + k)
            self._chunks.append((m, d, self._Qin[rows].reshape(-1), self._Vin[rows].reshape(-1),
                                 self._Ain[rows].reshape(-1), copy_table(pairs)))
        self._per_size = plan  # keeps the Data (the tables hold addresses into them) alive
        gather(self._chunks[0][5])  # compile (or load from the cache) now

    def __reduce_ex__(self, protocol):
        # the copy tables hold raw addresses of this object's Data and stacks: a copy would write
        # into the original's memory. Build a new one instead.
        raise TypeError(f"{type(self).__name__} cannot be copied or pickled (it holds raw buffer addresses)")

    def compute(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray) -> None:
        """Evaluate at the (N, nq) configurations ``Q`` and (N, nv) ``V``, ``A``."""
        if self.backend == "stacked":
            N = self.N
            pin.computeRNEADerivatives(self._big, self._data, Q[:N].reshape(-1), V[:N].reshape(-1),
                                       np.ascontiguousarray(A[:N]).reshape(-1))
            return
        N = self.N  # the arrays may hold more rows (e.g. a terminal state): stages 0..N-1
        np.copyto(self._Qin, Q[:N])
        np.copyto(self._Vin, V[:N])
        np.copyto(self._Ain, A[:N])
        rnea_d, g = pin.computeRNEADerivatives, gather
        for m, d, q, v, a, table in self._chunks:
            rnea_d(m, d, q, v, a)
            g(table)
