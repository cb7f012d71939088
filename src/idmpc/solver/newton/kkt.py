"""The linearised KKT system of one Newton iteration and its plain-numpy solution.

:class:`KKTBlocks` holds the linearisation of the multiple-shooting problem at an
iterate (the Gauss-Newton Hessian by its factors, the gradients, the dynamics'
Jacobians and defects, the stage constraints [S̄ᵀ u_i; Psi_i] (21), (20)).
:func:`condense` eliminates each stage's constraints by the null space of C_w (a QR
factorisation of C_wᵀ), :func:`riccati_step` runs the backward recursion of the value
function and the forward rollout, and :func:`kkt_residual` evaluates the KKT error.
This is the reference of the compiled step (:func:`.kernel.sqp_step`), which
computes the same step with a pivoted elimination of C_w; the tests compare the two.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Condensed", "KKTBlocks", "RiccatiStep", "condense", "kkt_residual", "riccati_step"]


@dataclass
class KKTBlocks:
    """The linearisation at an iterate. Stage variables z_i = (dq_i, dv_i, da_i, df_i) (tangent).

    ``H``, ``g``: Gauss-Newton Hessian and gradient of L *per unit time* (the
    stage cost is dtau L), H by its factors H_i = blkdiag(Dxx_i, Dww) + Ju_iᵀ Wu Ju_i, Dxx_i =
    blkdiag(Dq_i, Dv) (formed only on request, :attr:`H`, :attr:`Dxx`); ``HT``, ``gT``: those of phi
    in x_N. ``c``: the stage constraints [S̄ᵀ u_i; Psi_i; C_i], their Jacobians in z = (x, w) the rows
    ``u_con`` of ``Ju`` (the passive torques) and ``Jc`` (N, nf + n_eq, nz) (Psi's, then those of the
    ``n_eq`` general constraints C (22)); :attr:`Cx`, :attr:`Cw`
    split them in x and w = (a, f). ``Aq``: the q rows of the dynamics' Jacobian in x_i, :attr:`Ax` = [Aq; 0, I]
    (v_{i+1} = v_i + dtau a_i: the a-columns are dtau on the v rows, B = dtau B̃). ``d0 = x̂ ⊖ x_0``
    and ``d[i]``, with dx_{i+1} = Ax dx_i + B da_i + d_i, the defects.
    ``Ju = dID/dz = [dID/dq, dID/dv, M, -J_cᵀ]``; with task-space cost terms (frame, centre of mass) their
    residuals' Jacobians [J_q, J_v, 0, 0] follow as more factor rows, ``Wu`` = blkdiag(W_u, W_task)
    (``task_cost``: those terms' stage and terminal values at the iterate). Constant blocks (``Dq`` without Lie-group
    configuration terms, ``Aq`` on a vector space, ``Dww``, ``Wu``) are shared between linearisations:
    read them, do not write them.
    """

    t: float
    dtau: float
    Dq: np.ndarray  # (N, nv, nv)
    Dv: np.ndarray  # (nv, nv)
    Dww: np.ndarray  # (nw, nw)
    Wu: np.ndarray  # (nv (+ m_task), nv (+ m_task))
    g: np.ndarray  # (N, nz)
    HT: np.ndarray  # (nx, nx)
    gT: np.ndarray  # (nx,)
    Aq: np.ndarray  # (N, nv, nx)
    Jc: np.ndarray  # (N, nr - len(u_con), nz)
    u_con: np.ndarray  # (n_P,) int64: the rows of Ju in the constraint, before Jc's
    c: np.ndarray  # (N, nr)
    d0: np.ndarray  # (nx,)
    d: np.ndarray  # (N, nx)
    Ju: np.ndarray  # (N, nv (+ m_task), nz)
    u: np.ndarray  # (N, nv)
    cost: float
    n_eq: int = 0  # the general constraints' rows, the last of c and Jc
    task_cost: tuple = (0.0, 0.0)  # the task-space terms' sum_i L_i (per unit time) and phi
    ineq: object = None  # the inequality rows' linearisation (.interior_point.InequalityLinearization) or None

    @property
    def Dxx(self) -> np.ndarray:
        """(N, nx, nx): blkdiag(Dq_i, Dv) (formed on request)."""
        N, nv = self.Dq.shape[:2]
        D = np.zeros((N, 2 * nv, 2 * nv))
        D[:, :nv, :nv] = self.Dq
        D[:, nv:, nv:] = self.Dv
        return D

    @property
    def Ax(self) -> np.ndarray:
        """(N, nx, nx): the dynamics' Jacobian in x_i, [Aq; 0, I] (formed on request)."""
        N, nv, nx = self.Aq.shape
        A = np.zeros((N, nx, nx))
        A[:, :nv] = self.Aq
        A[:, nv:, nv:] = np.eye(nx - nv)
        return A

    @property
    def C(self) -> np.ndarray:
        """(N, nr, nz): the stage constraints' Jacobian [C_x, C_w] (formed on request)."""
        return np.concatenate([self.Ju[:, self.u_con], self.Jc], axis=1)

    @property
    def Cx(self) -> np.ndarray:
        """(N, nr, nx)."""
        return self.C[:, :, :self.Aq.shape[2]]

    @property
    def Cw(self) -> np.ndarray:
        """(N, nr, nw)."""
        return self.C[:, :, self.Aq.shape[2]:]

    @property
    def H(self) -> np.ndarray:
        """(N, nz, nz): the stage Hessians blkdiag(Dxx_i, Dww) + Ju_iᵀ Wu Ju_i."""
        N, nx = self.Dxx.shape[:2]
        nz = self.Ju.shape[2]
        H = np.matmul(np.swapaxes(self.Ju, 1, 2), np.matmul(self.Wu, self.Ju))
        H[:, :nx, :nx] += self.Dxx
        H[:, nx:, nx:] += self.Dww
        assert H.shape == (N, nz, nz)
        return H


@dataclass
class Condensed:
    """A stage after eliminating its constraint rows: w = Kc x + kc + Z s.

    ``Hc``, ``gc``: the stage's Hessian and gradient (per unit time) in (x, s);
    ``Pnu = -(C_w C_wᵀ)^{-1} C_w``, so that nu/dtau = Pnu e for a stationarity e in w.
    """

    Z: np.ndarray  # (N, nw, ns)
    Kc: np.ndarray  # (N, nw, nx)
    kc: np.ndarray  # (N, nw)
    Hc: np.ndarray  # (N, nx + ns, nx + ns)
    gc: np.ndarray  # (N, nx + ns)
    Pnu: np.ndarray  # (N, nr, nw)


@dataclass
class RiccatiStep:
    """The SQP step and the QP multipliers: lam[i] of x_i's constraint (lam[0]: x_0 = x̂), nu[i] of stage i's."""

    dX: np.ndarray  # (N+1, nx) tangent
    dW: np.ndarray  # (N, nw) = (da, df)
    lam: np.ndarray  # (N+1, nx)
    nu: np.ndarray  # (N, nr)
    K: np.ndarray = field(repr=False, default=None)  # (N, ns, nx) feedback gains
    k: np.ndarray = field(repr=False, default=None)  # (N, ns)
    ineq: object = None  # the slack and dual steps (.interior_point.InequalityStep) with inequality rows


def condense(H: np.ndarray, g: np.ndarray, Cx: np.ndarray, Cw: np.ndarray, c: np.ndarray) -> Condensed:
    """Eliminate the stage-wise constraint C_x x + C_w w + c = 0 (C_w full row rank) by its null space.

    With the QR factorisation C_wᵀ = [Q1 Z] [R; 0] (batched over the stages),
    C_w⁺ = Q1 R^{-T}, w = -C_w⁺ (C_x x + c) + Z s. A barrier for inequality
    constraints is to be added to H and g before calling this.
    """
    N, nr, nw = Cw.shape
    nx = Cx.shape[2]
    if nr:
        Qf, Rf = np.linalg.qr(np.swapaxes(Cw, 1, 2), mode="complete")
        Q1, Z = Qf[:, :, :nr], Qf[:, :, nr:]
        Rt = np.swapaxes(Rf[:, :nr, :], 1, 2)  # R^T, lower triangular
        rhs = np.concatenate([Cx, c[:, :, None]], axis=2)
        sol = np.linalg.solve(Rt, rhs)  # R^{-T} [C_x, c]
        Kkc = -np.matmul(Q1, sol)
        Kc, kc = Kkc[:, :, :nx], Kkc[:, :, nx]
        Pnu = -np.linalg.solve(Rf[:, :nr, :], np.swapaxes(Q1, 1, 2))
    else:
        Z = np.broadcast_to(np.eye(nw), (N, nw, nw))
        Kc, kc = np.zeros((N, nw, nx)), np.zeros((N, nw))
        Pnu = np.zeros((N, 0, nw))
    ns = Z.shape[2]
    T = np.zeros((N, nx + nw, nx + ns))
    T[:, :nx, :nx] = np.eye(nx)
    T[:, nx:, :nx] = Kc
    T[:, nx:, nx:] = Z
    Tt = np.swapaxes(T, 1, 2)
    Hc = np.matmul(Tt, np.matmul(H, T))
    go = g + np.matmul(H[:, :, nx:], kc[:, :, None])[:, :, 0]
    gc = np.matmul(Tt, go[:, :, None])[:, :, 0]
    return Condensed(Z=np.ascontiguousarray(Z), Kc=np.ascontiguousarray(Kc), kc=np.ascontiguousarray(kc),
                     Hc=Hc, gc=gc, Pnu=Pnu)


def _riccati_numpy(Ap, BZ, Hxx, Hwx, Hww, gx, gw, dp, PT, pT, dt, d0, K, k, Ps, ps, dX, S):
    """The recursion of :func:`riccati_step` (numpy)."""
    N, nx = Ap.shape[0], Ap.shape[1]
    P, p = PT.copy(), pT.copy()
    Ps[N], ps[N] = P, p
    for i in range(N - 1, -1, -1):
        Api, BZi = Ap[i], BZ[i]
        PA = P @ Api
        s = P @ dp[i] + p
        BtP = BZi.T @ P
        Qxx = dt * Hxx[i] + Api.T @ PA
        Qwx = Hwx[i] + BtP @ Api
        Qww = Hww[i] + dt * (BtP @ BZi)
        qx = dt * gx[i] + Api.T @ s
        qw = gw[i] + BZi.T @ s
        sol = np.linalg.solve(Qww, np.column_stack([Qwx, qw]))
        K[i], k[i] = -sol[:, :nx], -sol[:, nx]
        QwxT = Qwx.T
        P = Qxx + dt * (QwxT @ K[i])
        P = 0.5 * (P + P.T)
        p = qx + dt * (QwxT @ k[i])
        Ps[i], ps[i] = P, p
    dX[0] = d0
    for i in range(N):
        S[i] = K[i] @ dX[i] + k[i]
        dX[i + 1] = Ap[i] @ dX[i] + dt * (BZ[i] @ S[i]) + dp[i]


def riccati_step(b: KKTBlocks, cd: Condensed) -> RiccatiStep:
    """Backward Riccati recursion and forward rollout of the SQP step of the condensed LQ problem.

    Scaled by 1/dtau in the s-blocks: Qss/dtau = H_ss + dtau (B̃Z)ᵀ P (B̃Z), with
    B = dtau B̃, B̃ = [0; I] (a moves v), so that the recursion is defined at dtau = 0.
    This numpy code is the reference of the compiled :meth:`NewtonRiccati.step`.
    """
    N, nv = b.u.shape
    nx = 2 * nv
    dt = b.dtau
    ns = cd.Z.shape[2]
    Ap = b.Ax.copy()
    Ap[:, nv:, :] += dt * cd.Kc[:, :nv]  # A' = A + B Kc
    BZ = np.zeros((N, nx, ns))
    BZ[:, nv:, :] = cd.Z[:, :nv]  # B̃ Z
    dp = b.d.copy()
    dp[:, nv:] += dt * cd.kc[:, :nv]  # d' = d + B kc
    Hc, gc = cd.Hc, cd.gc
    Hxx = np.ascontiguousarray(Hc[:, :nx, :nx])
    Hwx = np.ascontiguousarray(Hc[:, nx:, :nx])
    Hww = np.ascontiguousarray(Hc[:, nx:, nx:])
    gx, gw = np.ascontiguousarray(gc[:, :nx]), np.ascontiguousarray(gc[:, nx:])
    Ps = np.empty((N + 1, nx, nx))
    ps = np.empty((N + 1, nx))
    K = np.empty((N, ns, nx))
    k = np.empty((N, ns))
    dX = np.empty((N + 1, nx))
    S = np.empty((N, ns))
    _riccati_numpy(Ap, BZ, Hxx, Hwx, Hww, gx, gw, dp, np.ascontiguousarray(b.HT), np.ascontiguousarray(b.gT), float(dt),
        np.ascontiguousarray(b.d0), K, k, Ps, ps, dX, S)
    dW = (np.matmul(cd.Kc, dX[:N, :, None])[:, :, 0] + cd.kc + np.matmul(cd.Z, S[:, :, None])[:, :, 0])
    lam = np.matmul(Ps, dX[:, :, None])[:, :, 0] + ps
    # nu from the stationarity in w_i: dt (H_w dz + g_w + B̃ᵀ lam_{i+1}) + C_wᵀ nu = 0
    dZ = np.concatenate([dX[:N], dW], axis=1)
    e = np.matmul(b.H[:, nx:, :], dZ[:, :, None])[:, :, 0] + b.g[:, nx:]
    e[:, :nv] += lam[1:, nv:]
    nu = dt * np.matmul(cd.Pnu, e[:, :, None])[:, :, 0]
    return RiccatiStep(dX=dX, dW=dW, lam=lam, nu=nu, K=K, k=k)


def kkt_residual(b: KKTBlocks, cd: Condensed) -> tuple[np.ndarray, dict]:
    """The KKT residual with least-squares multipliers of the current iterate (see the module docstring).

    Returns the stacked vector [stationarity in w / dtau, d0, defects, stage constraints]
    and the norms of its blocks.
    """
    N, nv = b.u.shape
    nx = 2 * nv
    dt = b.dtau
    g = b.g
    nw = g.shape[1] - nx
    lam = b.gT.copy()
    E = np.empty((N, nw))
    CxT = np.swapaxes(b.Cx, 1, 2)
    AxT = np.swapaxes(b.Ax, 1, 2)
    gw = g[:, nx:]
    for i in range(N - 1, -1, -1):
        e = gw[i].copy()
        e[:nv] += lam[nv:]
        E[i] = e
        hx = g[i, :nx] + CxT[i] @ (cd.Pnu[i] @ e)
        lam = dt * hx + AxT[i] @ lam
    # stationarity residual: the part of e not absorbed by C_wᵀ nu, Z Zᵀ e
    Zt_e = np.matmul(np.swapaxes(cd.Z, 1, 2), E[:, :, None])
    Rw = np.matmul(cd.Z, Zt_e)[:, :, 0]
    r = np.concatenate([Rw.ravel(), b.d0, b.d.ravel(), b.c.ravel()])
    comps = {"total": float(np.linalg.norm(r)), "stationarity": float(np.linalg.norm(Rw)),
             "dynamics": float(np.sqrt(b.d0 @ b.d0 + np.sum(b.d * b.d)))}
    npass = b.c.shape[1] - (nw - nv) - b.n_eq
    ncon = npass + nw - nv
    comps["passive_torque"] = float(np.linalg.norm(b.c[:, :npass]))
    if nw > nv:
        comps["contact"] = float(np.linalg.norm(b.c[:, npass:ncon]))
    if b.n_eq:
        comps["constraint"] = float(np.linalg.norm(b.c[:, ncon:]))
    return r, comps
