"""The inverse-dynamics residual's vector-space fast path, fused stage by stage.

Same residual as ``InverseDynamicsFormulation._residual_fast`` (vector-space
robot, no contact, no general constraint, Euclidean costs), for *diagonal*
weights, in three kinds of calls:

1. one compiled call before the stage loop (:func:`_pre`): the rollout (31)-(32)
   v_{i+1} = v_i + a_i dtau, q_{i+1} = q_i + v_i dtau and the part of (29) that
   does not depend on u_i, b_i = S̄ nu_i - c_u,i;
2. per chunk of K stages, one ``computeRNEADerivatives`` on a horizon model of K
   copies (:func:`idmpc.stage.horizon_model`; K = 1: the robot's model) and
   one compiled call (:func:`_stage`) that, while Pinocchio's outputs are still in
   the cache, forms beta_i = L_u^T + S̄ nu_i = W_u u_i + b_i (29) and the three
   stage products the residual needs, beta_i^T ID_q,i, beta_i^T ID_v,i and
   beta_i^T M_i (the terms of (25), (27), (28)). Nothing nv x nv is stored: the
   stage's derivative matrices are read in place (through raw addresses, see
   :mod:`idmpc.stage.buffers`) and overwritten by the next call;
3. one compiled call after the loop (:func:`_post`): the costates
   lambda (24)-(25) and gamma (26)-(27) as reverse recursions and the residual
   rows (28) and (21).

This is possible for ID and not for FD: every stage term of the ID costates is a
product with beta_i, known right after stage i's call, whereas FD's costate
recursion needs every stage Jacobian after the whole rollout.

Hook (the formulation keeps its numpy path for non-diagonal weights): in
``InverseDynamicsFormulation``'s residual, ``return fused_residual(self, Us, q0, v0,
dtau, c, cT, fm)`` in place of ``return self._residual_fast(Us, q0, v0, c, cT, fm)``.
It reads the formulation's ``fast``, ``_fused``, ``_fused_T``, ``passive``, ``np_``,
``nx`` and falls back to ``_residual_fast``.
"""

from __future__ import annotations

import numba
import numpy as np
import pinocchio as pin
from numba import njit

from ..stage.buffers import f64_pointer
from ..stage.dynamics import auto_chunk, chunk_plan
from .base import kernel_offsets

#: columns of a stage descriptor row (addresses, strides in elements)
_D_TAU, _D_DQ, _D_DV, _D_M = 0, 1, 2, 3
_D_STRIDES = 4  # dq s0, s1, dv s0, s1, M s0, s1 at 4..9
_D_TAU_OUT, _D_B, _D_WU, _D_H, _D_NV = 10, 11, 12, 13, 14
_D_COLS = 15


@njit(cache=True, nogil=True)
def _pre(Us, q0, v0, dtau, passive, Cu, Q, V, A, B):
    """(31)-(32) into Q, V (N+1, nv) and A (N, nv); b_i = S̄ nu_i - c_u,i into B (N, nv)."""
    N, nv = A.shape
    npp = passive.shape[0]
    tv = Cu.shape[0] > 1
    for j in range(nv):
        Q[0, j] = q0[j]
        V[0, j] = v0[j]
    for i in range(N):
        r = i if tv else 0
        for j in range(nv):
            a = Us[i, j]
            A[i, j] = a
            Q[i + 1, j] = Q[i, j] + dtau * V[i, j]
            V[i + 1, j] = V[i, j] + dtau * a
            B[i, j] = -Cu[r, j]
        for k in range(npp):
            B[i, passive[k]] += Us[i, nv + k]


#: reassociation lets LLVM vectorise the sums of the stage products (no assumption on NaN/inf:
#: a non-finite residual must stay non-finite for C/GMRES's divergence check)
_FAST = {"reassoc", "contract"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def _stage(desc):
    """For each stage of a chunk (rows of ``desc``): u_i = tau, beta_i = W_u u_i + b_i (29) and
    H_i = (beta_i^T ID_q,i, beta_i^T ID_v,i, beta_i^T M_i) from Pinocchio's buffers."""
    nv = desc[0, _D_NV]
    beta = np.empty(nv)
    acc = np.empty(nv)
    for s in range(desc.shape[0]):
        tau = numba.carray(f64_pointer(desc[s, _D_TAU]), (nv,))
        u = numba.carray(f64_pointer(desc[s, _D_TAU_OUT]), (nv,))
        b = numba.carray(f64_pointer(desc[s, _D_B]), (nv,))
        wu = numba.carray(f64_pointer(desc[s, _D_WU]), (nv,))
        H = numba.carray(f64_pointer(desc[s, _D_H]), (3 * nv,))
        for r in range(nv):
            u[r] = tau[r]
            beta[r] = wu[r] * tau[r] + b[r]
        for m in range(3):
            s0, s1 = desc[s, _D_STRIDES + 2 * m], desc[s, _D_STRIDES + 2 * m + 1]
            base = desc[s, _D_DQ + m]
            o = m * nv
            # one unit-stride carray per row or column: indices LLVM knows nonnegative (vectorised)
            if s1 == 1:  # row-major: acc += beta_r D[r, :]
                for c in range(nv):
                    acc[c] = 0.0
                for r in range(nv):
                    br = beta[r]
                    row = numba.carray(f64_pointer(base + 8 * r * s0), (nv,))
                    for c in range(nv):
                        acc[c] += br * row[c]
                for c in range(nv):
                    H[o + c] = acc[c]
            elif s0 == 1:  # column-major: H[c] = beta . D[:, c]
                for c in range(nv):
                    col = numba.carray(f64_pointer(base + 8 * c * s1), (nv,))
                    t = 0.0
                    for r in range(nv):
                        t += beta[r] * col[r]
                    H[o + c] = t
            else:
                D = numba.carray(f64_pointer(base), ((nv - 1) * (s0 + s1) + 1,))
                for c in range(nv):
                    t = 0.0
                    for r in range(nv):
                        t += beta[r] * D[r * s0 + c * s1]
                    H[o + c] = t


@njit(cache=True, nogil=True)
def _post(Q, V, A, Tq, H, W, C, CT, dtau, passive, dp, F):
    """lambda (24)-(25), gamma (26)-(27) and the rows (28), (21) of F (N, nx); ``dp`` (npp,) the disturbance
    d on the passive joints, whose rows (21) are S̄ᵀ(ID - d)."""
    N, nv = A.shape
    npp = passive.shape[0]
    tv = C.shape[0] > 1
    lam = np.empty(nv)  # lambda_{k+1} while k goes down
    gam = np.empty(nv)  # gamma_{k+1}
    for j in range(nv):
        lam[j] = W[4, j] * Q[N, j] - CT[0, j]  # (24) lambda_N = phi_q
        gam[j] = W[5, j] * V[N, j] - CT[1, j]  # (26) gamma_N = phi_v
    for k in range(N - 1, -1, -1):
        r = k if tv else 0
        # (28): L_a^T + gamma_{k+1} + M_k beta_k
        for j in range(nv):
            F[k, j] = gam[j] + H[k, 2, j] + W[2, j] * A[k, j] - C[r, 2, j]
        for m in range(npp):
            F[k, nv + m] = Tq[k, passive[m]] - dp[m]  # (21)
        if k > 0:
            for j in range(nv):
                # (27) gamma_k = gamma_{k+1} + dtau (lambda_{k+1} + H_v,k), H_v = L_v^T + beta^T ID_v
                gam[j] += dtau * (lam[j] + H[k, 1, j] + W[1, j] * V[k, j] - C[r, 1, j])
                # (25) lambda_k = lambda_{k+1} + dtau H_q,k, H_q = L_q^T + beta^T ID_q
                lam[j] += dtau * (H[k, 0, j] + W[0, j] * Q[k, j] - C[r, 0, j])


class FusedIDResidual:
    """Buffers, horizon models and stage descriptors of the fused residual of one formulation."""

    def __init__(self, f, chunk: int | None = None):
        N, nv = f.N, f.nv
        model = f.robot.model
        self.N, self.nv, self.nx = N, nv, f.nx
        self.passive = np.ascontiguousarray(f.passive, dtype=np.int64)
        self._no_d = np.zeros(len(self.passive))  # no disturbance on the passive rows (21)
        fz, fT = f._fused, f._fused_T

        def w(fused, k):
            t = fused.get(k)
            return np.zeros(nv) if t is None else t.w

        self.W = np.array([w(fz, "q"), w(fz, "v"), w(fz, "a"), w(fz, "u"), w(fT, "q"), w(fT, "v")], dtype=float)
        self.wu = np.ascontiguousarray(self.W[3])
        self.Q, self.V = np.zeros((N + 1, nv)), np.zeros((N + 1, nv))
        self.A, self.B = np.zeros((N, nv)), np.zeros((N, nv))
        self.tau = np.zeros((N, nv))  # the torques u_i = ID(q_i, v_i, a_i) (19)
        self.H = np.zeros((N, 3, nv))
        K = auto_chunk(nv, N) if chunk is None else max(1, min(int(chunk), N))
        self.chunk = K
        self._chunks = []
        it = 8
        plan = chunk_plan(model, N, K)
        for i0, k, (m, d, (tau_d, dq_d, dv_d, M_d)) in plan:
            desc = np.zeros((k, _D_COLS), dtype=np.int64)
            for j in range(k):
                i = i0 + j
                b = slice(j * nv, (j + 1) * nv)
                row = desc[j]
                row[_D_TAU] = tau_d[b].ctypes.data
                for mm, D in enumerate((dq_d, dv_d, M_d)):
                    blk = D[b, b]
                    row[_D_DQ + mm] = blk.ctypes.data
                    row[_D_STRIDES + 2 * mm] = blk.strides[0] // it
                    row[_D_STRIDES + 2 * mm + 1] = blk.strides[1] // it
                row[_D_TAU_OUT] = self.tau[i].ctypes.data
                row[_D_B] = self.B[i].ctypes.data
                row[_D_WU] = self.wu.ctypes.data
                row[_D_H] = self.H[i].ctypes.data
                row[_D_NV] = nv
            rows = slice(i0, i0 + k)
            self._chunks.append((m, d, self.Q[rows].reshape(-1), self.V[rows].reshape(-1),
                                 self.A[rows].reshape(-1), desc))
        self._per_size = plan  # the descriptors hold addresses into these Data: keep them alive
        self._offsets = {}

    def __reduce_ex__(self, protocol):
        # the copy tables hold raw addresses of this object's Data and stacks: a copy would write
        # into the original's memory. Build a new one instead.
        raise TypeError(f"{type(self).__name__} cannot be copied or pickled (it holds raw buffer addresses)")

    def offsets(self, c, cT):
        """The kernels' offsets: Cu (R, nv), C (R, 4, nv) of q, v, a, u (R = N if any varies, else 1), CT (2, nv)."""
        key = (id(c), id(cT))
        hit = self._offsets.get(key)
        if hit is not None and hit[0] is c and hit[1] is cT:
            return hit[2]
        C, CT = kernel_offsets(c, cT, self.N, self.nv)
        out = (np.ascontiguousarray(C[:, 3]), C, CT)
        if len(self._offsets) > 8:
            self._offsets.clear()
        self._offsets[key] = (c, cT, out)
        return out

    def refresh_offsets(self, c) -> None:
        """Rewrite the cached tables of the offsets ``c`` whose torque entry changed in place (a bound
        disturbance's W_u d: :meth:`.inverse_dynamics.InverseDynamicsFormulation.refresh_disturbance`)."""
        for cc, _cT, (Cu, C, _CT) in self._offsets.values():
            if cc is c:
                C[:, 3] = c["u"]
                Cu[:] = C[:, 3]

    def __call__(self, Us, q0, v0, dtau, c, cT, d_passive=None):
        """The residual F (N nx,); ``d_passive`` (npp,) the disturbance on the passive joints (None: none), the
        torque cost's offset W_u d being in ``c`` (the formulation's ``set_disturbance``)."""
        Cu, C, CT = self.offsets(c, cT)
        dtau = float(dtau)
        q0, v0 = np.asarray(q0, dtype=np.float64), np.asarray(v0, dtype=np.float64)
        _pre(Us, q0, v0, dtau, self.passive, Cu, self.Q, self.V, self.A, self.B)
        rnea_d, stage = pin.computeRNEADerivatives, _stage
        for m, d, q, v, a, desc in self._chunks:
            rnea_d(m, d, q, v, a)
            stage(desc)
        F = np.empty((self.N, self.nx))
        _post(self.Q, self.V, self.A, self.tau, self.H, self.W, C, CT, dtau, self.passive,
              self._no_d if d_passive is None else d_passive, F)
        return F.reshape(-1)


def applies(f) -> bool:
    """Whether the fused path computes ``f``'s fast residual: diagonal weights on every fused term."""
    return bool(getattr(f, "fast", False)) and all(
        t.w is not None for t in (*f._fused.values(), *f._fused_T.values())) and f.nx == f.nv + f.np_


def fused_residual(f, Us, q0, v0, dtau, c, cT, fm):
    """``f._residual_fast`` through :class:`FusedIDResidual` when :func:`applies`, else the numpy path."""
    st = f.__dict__.get("_fused_id")
    if st is None:
        st = f.__dict__["_fused_id"] = FusedIDResidual(f) if applies(f) else False
    if st is False:
        return f._residual_fast(Us, q0, v0, c, cT, fm)
    return st(Us, q0, v0, dtau, c, cT, f._d_passive)
