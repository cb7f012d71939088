"""Compiled kernels of the frame task terms over K stages: frame Jacobians from Pinocchio's joint Jacobians,
and the SE(3) log of the placement error with its Jacobian.

The frame Jacobians change the frame of the columns of ``computeJointJacobians``'s world Jacobian (the
joint's spatial velocity at the world origin, (linear, angular)) that support the frame: the frame's
origin p moves at v + w x p (world-aligned, ``LOCAL_WORLD_ALIGNED``), and ``LOCAL`` is that in the
frame's axes, Rᵀ (v + w x p, w): what ``getFrameJacobian`` returns, for K stages in one call.

The log is SE(3)'s: for M = (R, p), w = log3(R) (angle theta = |w|), and the linear part
nu = alpha p - 1/2 w x p + beta (w·p) w, alpha = (theta/2) cot(theta/2), beta = (1 - alpha)/theta²;
its Jacobian Jlog6 (d log6(M exp(dx)) / d dx at dx = 0, dx = (linear, angular)) is
[[Jlog3, C Jlog3], [0, Jlog3]] with Jlog3 = alpha I + beta w wᵀ + 1/2 [w]x (the inverse of SO(3)'s right
Jacobian) and C as in Pinocchio's ``Jlog6``; below theta = 1e-4 the coefficients are their Taylor
series (below theta = 1e-2 for the coefficients of the translation). These are the formulas of Pinocchio's ``log6`` and ``Jlog6``; the tests check the kernels
against those functions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .buffers import view_at

_SMALL = 1e-4  # below this angle log3's theta / (2 sin theta) is its Taylor series
_NEAR_PI = 1e-3
#: below this angle alpha, beta and beta'(theta)/theta are their Taylor series: the closed forms lose
#: eps/theta^4 to cancellation (beta'/theta), the series' truncation error is below theta^4/1e5 here
_SERIES = 1e-2  # within this of pi the rotation axis comes from the symmetric part of R


@njit(cache=True)
def joint_placements(bases, piece, joints, out):
    """out[k] (4, 4): the homogeneous matrix of the world placement of joint joints[k] of the horizon model of
    piece piece[k], read in place from the joint placements ``oMi`` of that piece's Data (``bases[p]`` the
    address of its contiguous [R (column-major) | t] array, :func:`idmpc.stage.buffers.se3_array_base`): a
    copy, no arithmetic."""
    for k in range(joints.shape[0]):
        oM = view_at(bases[piece[k]] + 96 * joints[k], 12)
        for r in range(3):
            for c in range(3):
                out[k, r, c] = oM[3 * c + r]
            out[k, r, 3] = oM[9 + r]
        out[k, 3, 0] = out[k, 3, 1] = out[k, 3, 2] = 0.0
        out[k, 3, 3] = 1.0


@njit(cache=True, inline="always")
def _origin_column(Jw, j, px, py, pz):  # pragma: no cover - compiled
    """Column j of the world joint Jacobian Jw (6, n) moved to the point p: (v + w x p, w), world-aligned."""
    wx, wy, wz = Jw[3, j], Jw[4, j], Jw[5, j]
    return Jw[0, j] + wy * pz - wz * py, Jw[1, j] + wz * px - wx * pz, Jw[2, j] + wx * py - wy * px, wx, wy, wz


@njit(cache=True, fastmath={"contract"})
def frame_placements(H, fMi, out):  # pragma: no cover - compiled
    """out[n, k] = H[n, k] fMi[n] (4, 4): the placements of n frames at K stages from their parent joints'
    H (n, K, 4, 4) and their placements in those joints fMi (n, 4, 4), each entry one multiply-add chain
    over the inner index in order (a BLAS product's rounding)."""
    for n in range(H.shape[0]):
        for k in range(H.shape[1]):
            for i in range(4):
                for j in range(4):
                    acc = 0.0
                    for e in range(4):
                        acc += H[n, k, i, e] * fMi[n, e, j]
                    out[n, k, i, j] = acc


@njit(cache=True)
def position_rows(Jw, M, frames, cols, ncols, offs, nv, refs, jacobian, r, J):  # pragma: no cover - compiled
    """Frame position terms a = 0, 1, ... at K stages, the frame of term a the placements M[frames[a]]
    (K, 4, 4), its rows offs[a]:offs[a] + 3 of r (K, m) and J (K, m, 2 nv): r = p - p_ref (p the frame's
    origin, refs (K, n, 3)) and, if ``jacobian``, J = the first three rows of the frame's world-aligned
    Jacobian (:func:`_origin_column`, as :func:`frame_jacobians`) in dq, zero in dv; the frame is supported by the dofs
    cols[a, :ncols[a]]; Jw the horizon model's world joint Jacobian (6, K nv)."""
    K = M.shape[1]
    for a in range(frames.shape[0]):
        f, o = frames[a], offs[a]
        for k in range(K):
            px, py, pz = M[f, k, 0, 3], M[f, k, 1, 3], M[f, k, 2, 3]
            r[k, o] = px - refs[k, a, 0]
            r[k, o + 1] = py - refs[k, a, 1]
            r[k, o + 2] = pz - refs[k, a, 2]
            if not jacobian:
                continue
            for b in range(3):
                for c in range(2 * nv):
                    J[k, o + b, c] = 0.0
            for m in range(ncols[a]):
                c = cols[a, m]
                J[k, o, c], J[k, o + 1, c], J[k, o + 2, c] = _origin_column(Jw, k * nv + c, px, py, pz)[:3]


@njit(cache=True)
def frame_jacobians(Jw, M, cols, nv, local, out):
    """out[k] (6, nv): the frame Jacobians at K stages, from the world joint Jacobian Jw (6, K nv) of the
    horizon model (stage k's dofs at k nv) and the frame placements M (K, 4, 4); ``cols``: the dofs that
    support the frame (the others stay zero in ``out``)."""
    K = M.shape[0]
    for k in range(K):
        px, py, pz = M[k, 0, 3], M[k, 1, 3], M[k, 2, 3]
        for c in cols:
            lx, ly, lz, wx, wy, wz = _origin_column(Jw, k * nv + c, px, py, pz)
            if local:
                for a in range(3):
                    out[k, a, c] = M[k, 0, a] * lx + M[k, 1, a] * ly + M[k, 2, a] * lz
                    out[k, 3 + a, c] = M[k, 0, a] * wx + M[k, 1, a] * wy + M[k, 2, a] * wz
            else:
                out[k, 0, c], out[k, 1, c], out[k, 2, c] = lx, ly, lz
                out[k, 3, c], out[k, 4, c], out[k, 5, c] = wx, wy, wz


@njit(cache=True)
def _log3(R, w):
    """w = log3(R) (3,) in place; returns theta = |w| in [0, pi]."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    sx, sy, sz = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    # sin(theta) = |vee(R - Rᵀ)| / 2: atan2 keeps full precision at small and large angles
    theta = math.atan2(0.5 * math.sqrt(sx * sx + sy * sy + sz * sz), c)
    if theta < _SMALL:
        f = 0.5 * (1.0 + theta * theta / 6.0)
        w[0], w[1], w[2] = f * sx, f * sy, f * sz
    elif theta > math.pi - _NEAR_PI:
        # R = I + sin(theta)[n]x + (1 - cos(theta))[n]x²: n_i² = (R_ii - c) / (1 - c), signs from the
        # largest component and R_im + R_mi = 2 (1 - c) n_i n_m, the overall sign from the skew part
        m = 0
        for i in range(1, 3):
            if R[i, i] > R[m, m]:
                m = i
        nm = math.sqrt(max(0.0, (R[m, m] - c) / (1.0 - c)))
        s = (sx, sy, sz)[m]
        if s < 0.0:
            nm = -nm
        for i in range(3):
            if i == m:
                w[i] = theta * nm
            else:
                w[i] = theta * (R[i, m] + R[m, i]) / (2.0 * (1.0 - c) * nm)
    else:
        f = theta / (2.0 * math.sin(theta))
        w[0], w[1], w[2] = f * sx, f * sy, f * sz
    return theta


@njit(cache=True)
def placement_residuals(M, Mref, Jl, jacobian, r, J):
    """r[k] = log6(Mref[k]⁻¹ M[k]) (6,: linear, angular) and, if ``jacobian``, J[k] = Jlog6(err) Jl[k]
    (6, n) with Jl (K, 6, n) the frame's local Jacobian, for the K stages."""
    K = M.shape[0]
    n = J.shape[2]
    Re = np.empty((3, 3))
    pe = np.empty(3)
    w = np.empty(3)
    A = np.empty((3, 3))
    C = np.empty((3, 3))
    L = np.zeros((6, 6))
    for k in range(K):
        for a in range(3):
            pe[a] = 0.0
            for b in range(3):
                s = 0.0
                for e in range(3):
                    s += Mref[k, e, a] * M[k, e, b]
                Re[a, b] = s
                pe[a] += Mref[k, b, a] * (M[k, b, 3] - Mref[k, b, 3])
        theta = _log3(Re, w)
        t2 = theta * theta
        if theta < _SERIES:
            alpha = 1.0 - t2 / 12.0 - t2 * t2 / 720.0
            beta = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
            beta_dot = 1.0 / 360.0 + t2 / 7560.0
        else:
            st, ct = math.sin(theta), math.cos(theta)
            inv = 1.0 / (2.0 * (1.0 - ct))
            alpha = theta * st * inv
            beta = 1.0 / t2 - st / theta * inv
            beta_dot = -2.0 / (t2 * t2) + (1.0 + st / theta) / t2 * inv
        wp = w[0] * pe[0] + w[1] * pe[1] + w[2] * pe[2]
        cx = (w[1] * pe[2] - w[2] * pe[1], w[2] * pe[0] - w[0] * pe[2], w[0] * pe[1] - w[1] * pe[0])
        for a in range(3):
            r[k, a] = alpha * pe[a] - 0.5 * cx[a] + beta * wp * w[a]
            r[k, 3 + a] = w[a]
        if not jacobian:
            continue
        for a in range(3):
            for b in range(3):
                A[a, b] = beta * w[a] * w[b]
                C[a, b] = ((beta_dot * wp) * w[a] - (t2 * beta_dot + 2.0 * beta) * pe[a]) * w[b] \
                    + beta * w[a] * pe[b]
            A[a, a] += alpha
            C[a, a] += wp * beta
        A[0, 1] -= 0.5 * w[2]
        A[0, 2] += 0.5 * w[1]
        A[1, 0] += 0.5 * w[2]
        A[1, 2] -= 0.5 * w[0]
        A[2, 0] -= 0.5 * w[1]
        A[2, 1] += 0.5 * w[0]
        C[0, 1] -= 0.5 * pe[2]
        C[0, 2] += 0.5 * pe[1]
        C[1, 0] += 0.5 * pe[2]
        C[1, 2] -= 0.5 * pe[0]
        C[2, 0] -= 0.5 * pe[1]
        C[2, 1] += 0.5 * pe[0]
        for a in range(3):
            for b in range(3):
                L[a, b] = A[a, b]
                L[3 + a, 3 + b] = A[a, b]
                s = 0.0
                for e in range(3):
                    s += C[a, e] * A[e, b]
                L[a, 3 + b] = s
        for a in range(6):
            for b in range(n):
                s = 0.0
                for e in range(6):
                    s += L[a, e] * Jl[k, e, b]
                J[k, a, b] = s
