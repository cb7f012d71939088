"""A Newton-type solver with a Riccati recursion on the inverse-dynamics FHOCP.

Same discretised problem as :class:`~idmpc.formulation.InverseDynamicsFormulation`
(passive joints, point contacts with Baumgarte's constraint, the floating base on
SE(3)), solved by multiple shooting and sequential quadratic programming:

* decision variables: the states x_i = (q_i, v_i), i = 0..N (infeasible iterates
  are allowed), the accelerations a_i and the contact forces f_i, i = 0..N-1;
  u_i = ID(q_i, v_i, a_i, f_i) (19) (world-aligned forces, as the formulation);
* equality constraints: x_0 = x̂ (the measured state), the dynamics (31)-(32)
  q_{i+1} = q_i ⊕ dtau v_i, v_{i+1} = v_i + dtau a_i, and per stage the
  passive torque S̄ᵀ ID(q_i, v_i, a_i, f_i) = 0 (21) and Baumgarte's contact
  constraint Psi(q_i, v_i, a_i) = psi_a + k_v psi_v + k_q psi = 0 (20);
* cost: sum_i L(t_i, q_i, v_i, a_i, u_i, f_i) dtau + phi(q_N, v_N) (15).

Increments live in the tangent spaces: q ⊕ dq (``pinocchio.integrate``), so the
state increment dx = (dq, dv) has 2 nv entries and the stage variables are
z_i = (dq_i, dv_i, w_i), w_i = (da_i, df_i).

One iteration (:meth:`NewtonRiccati.linearize`, :func:`condense`,
:func:`riccati_step`, the line search):

1. **Linearise** once with Pinocchio's analytical derivatives for the whole
   horizon: RNEA derivatives (with the contact forces as fext and the correction
   for world-aligned forces) give J_u,i = [dID/dq, dID/dv, M, -J_cᵀ]; the contact
   bodies' kinematic derivatives give dPsi/d(q, v, a). Per stage only the Pinocchio
   calls are made (with contacts on one ``Data`` per stage, whose buffers compiled
   kernels read in place: :class:`_ContactLinearization`; else, or as the fallback,
   :class:`~idmpc.formulation.contact_kinematics.ContactDynamicsStack`); cost
   gradients, the Gauss-Newton factors and the constraint rows are assembled by a
   few compiled calls over the horizon (``_newton_assembly``), and ``integrate`` /
   ``difference`` of all nodes are one call each on the horizon model of N copies.
   On a Lie group the dynamics (32) are
   linearised with the Jacobians of integrate and difference:
   dq_{i+1} = Jd (J0 dq_i + dtau J1 dv_i) + e_i, e_i = q_{i+1} ⊖ (q_i ⊕ dtau v_i)...
   (J0, J1 = dIntegrate, Jd = dDifference in its second argument). The cost is a
   sum of weighted squares of residuals, so the **Gauss-Newton** Hessian of stage i is
   ``H_i = blkdiag(R_qᵀ W_q R_q, W_v, W_a, W_f) + J_u,iᵀ W_u J_u,i`` (per unit time),
   R_q the Jacobian of the configuration residual (the tangent map for the
   paper's coordinate cost, dDifference for q ⊖ q_ref); the curvature of ID, Psi
   and the manifold is neglected (it vanishes at zero residuals and multipliers:
   Gauss-Newton converges linearly to the same KKT point).
2. **Condense** each stage (:func:`condense`): the n_P + n_f rows
   C_x dx + C_w w + c = 0 of the linearised passive torque and contact
   constraint, with C_w = [S̄ᵀ M, -S̄ᵀ J_cᵀ; J_c, 0] of full row rank, are
   eliminated by the null space of C_w: w = K_c dx + k_c + Z s (in the compiled
   step a pivoted Gauss-Jordan elimination of C_w per stage, Z = [-C_B^{-1} C_N; I];
   the numpy reference :func:`condense` uses a QR factorisation of C_wᵀ: the step
   does not depend on the basis). The stage then is an unconstrained
   LQ stage in (dx, s), s of size nv + n_f - n_P - n_f = nv - n_P. **A barrier
   term for inequality constraints (torque, joint and friction-cone limits) is
   added to the stage's H_i and g_i** (in (q, v, a, f), or through J_u for
   torque limits) **before this condensation**: nothing after it changes.
3. **Riccati** (:func:`riccati_step`): backward recursion of the value function
   (P_i, p_i) and the feedback s = K_i dx + k_i, then a forward rollout of the
   step from dx_0 = x̂ ⊖ x_0. The multipliers are recovered as
   lambda_i = P_i dx_i + p_i (dynamics and initial state) and nu_i (stage
   constraints, by least squares on the stationarity in w_i). The w-blocks are
   scaled by 1/dtau, so the recursion stays defined at dtau = 0 (T(0) = 0 when
   alpha is set). Chosen by measurement over a banded factorisation of the whole
   KKT matrix: the recursion costs O(N) small dense products and runs compiled
   (:func:`._newton_kernel.sqp_step`, numba, with the null space and the KKT
   error in the same call), where a banded LU of the (N (4 nv + n_f))-sized
   system would be O(N) too but with a band ~3x wider and no compiled path.
4. **Line search**: backtracking (Armijo) on the l1 merit function
   ``phi_rho(z) = J(z) + sum_j rho_j |h_j(z)|``, h = (x̂ ⊖ x_0, the defects, S̄ᵀ u_i, Psi_i)
   row by row, with one penalty per constraint row
   ``rho_j = max(rho_j,prev, rho_factor * |y_j| + rho_min)`` from the row's QP
   multiplier y_j (lambda or nu; rho never decreases within one solve or update).
   Per-row penalties keep the merit exact (rho_j > |y_j*|) without charging the
   Baumgarte rows, whose multipliers are ~1e-4, at the rate of the costates (~1):
   measured on ANYmal from rest at t = 2.5 s, one rho for all rows accepted steps of
   1/64 to 1/16 (the k_q-amplified second-order violation of Psi) and took 30
   iterations to reduce the KKT error 3x. Its directional
   derivative along the SQP step is D = ∇Jᵀdz - sum_j rho_j |h_j| < 0; a step is accepted
   only if the merit change (the cost change computed as a difference, exact for
   the quadratic terms: sum Δxᵀ ∇J(midpoint)) is <= armijo * alpha * D < 0. If no
   step length passes, nothing is accepted: the merit never increases. The one
   exception is the tiny-step rule: when -D <= 1e-14 (1 + |phi|), below the rounding
   of the merit's evaluation (a KKT error of ~1e-9 on an O(1) cost), the full step is
   taken (``IterationRecord.tiny``).

The KKT error reported (``info.residual_norm``, the stopping test) is the norm of
[the stationarity in w_i divided by dtau, the dynamics and initial-state defects,
the stage constraints], with the least-squares multipliers of the current primal
point (the costates by the backward recursion, as the ID formulation's F builds
them): it is a function of the iterate alone, and at a feasible point it is the
ID formulation's residual (28)-(30), (21) minimised over (eta, nu).

The real-time iteration (:meth:`NewtonRiccati.update`) warm-starts by shifting
the previous solution: node j of the new horizon takes the previous trajectory at
the fractional stage index j + Δt/dtau (Δt the time since the previous update,
dtau the new stage length), interpolated (``pinocchio.interpolate`` for q), the
last state, acceleration and force held beyond the end. The shifted x_0 is
generally not x̂: the Newton step embeds the new measurement (initial-value embedding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from ..formulation._id_kernels import (
    _FEXT,
    _OMI,
    _address_table,
    _joint_forces,
    _LayoutError,
    se3_array_base,
    sixvector_base,
    stage_datas,
    zero_fext,
)
from ..formulation.contact_kinematics import ContactDynamicsStack
from ..formulation.stage_dynamics import RNEADerivativesStack, horizon_model
from ..problem import Problem
from ..problem.contacts import SurfaceContact, contact_placements
from ..problem.costs import FusedQuadratic
from ..utils.timing import median_call_time
from ._newton_assembly import (
    VARS,
    constraint_norms,
    contact_linearization,
    contact_values,
    coordinate_change,
    coordinate_terms,
    directional,
    euclidean_defects,
    euclidean_dynamics_jacobian,
    euclidean_step,
    fused_change,
    fused_gradient,
    interpolate_rows,
    lie_dynamics_rows,
    pack_torque_jacobian,
    penalty,
    reference_offsets,
    stage_constraints,
    update_penalties,
)
from ._newton_kernel import contact_jacobians, sqp_step, sqp_workspace
from .base import SettingsCheck, SolverDivergedError, SolveResult

__all__ = [
    "Condensed",
    "IterationRecord",
    "KKTBlocks",
    "NewtonRiccati",
    "NewtonSettings",
    "NewtonUpdateInfo",
    "RiccatiStep",
    "condense",
    "riccati_step",
]


@dataclass(frozen=True)
class NewtonSettings:
    """Settings of :class:`NewtonRiccati`, validated on construction.

    max_iter_per_update: SQP iterations per sampling period (1: real-time iteration).
    tol / max_iter: stopping test and iteration limit of :meth:`NewtonRiccati.solve`
    (and :meth:`NewtonRiccati.init`). armijo: sufficient-decrease constant of the
    line search; backtrack: step-length factor; max_backtracks: step halvings before
    the line search gives up. rho_factor, rho_min: the merit's per-row penalties
    rho_j >= rho_factor |y_j| + rho_min (y_j the row's QP multiplier). hessian: only "gauss-newton".
    max_kkt: KKT error above which an update raises :class:`SolverDivergedError`.
    """

    max_iter_per_update: int = 1
    tol: float = 1e-8
    max_iter: int = 50
    armijo: float = 1e-4
    backtrack: float = 0.5
    max_backtracks: int = 30
    rho_factor: float = 1.5
    rho_min: float = 1e-6
    sampling_period: float = 1e-3
    hessian: str = "gauss-newton"
    max_kkt: float = 1e6

    def __post_init__(self):
        check = SettingsCheck(self, "Newton")
        check.integer("max_iter_per_update", 1)
        check.integer("max_iter", 0)
        check.integer("max_backtracks", 1)
        check.positive("tol", "sampling_period", "max_kkt", "rho_min")
        check.within("armijo", 0.0, 0.5)
        check.within("backtrack", 0.0, 1.0)
        check.within("rho_factor", 1.0)
        check.choice("hessian", ("gauss-newton",), "must be 'gauss-newton' (the only Hessian implemented)")


@dataclass
class NewtonUpdateInfo:
    """Diagnostics of the last update (the fields simulate() reads, as C/GMRES's UpdateInfo)."""

    residual_norm: float  # KKT error at the start of the update (after the shift, with the new x̂)
    gmres_residual: float = float("nan")
    iterations: int = 0
    step_size: float = float("nan")  # last accepted step length (nan: none accepted)
    line_search_failed: bool = False
    components: dict | None = None


@dataclass
class IterationRecord:
    """One SQP iteration: KKT error before it, the merit before and after the step (same penalties);
    ``rho`` is the largest of the per-row penalties."""

    kkt: float
    merit: float
    merit_new: float
    rho: float
    step_size: float
    accepted: bool
    tiny: bool = False  # taken by the tiny-step rule (the predicted decrease is below the merit's rounding)
    rho_increased: bool = True  # some row's penalty grew at this iteration (the merit function changed)


@dataclass
class KKTBlocks:
    """The linearisation at an iterate. Stage variables z_i = (dq_i, dv_i, da_i, df_i) (tangent).

    ``H``, ``g``: Gauss-Newton Hessian and gradient of L *per unit time* (the
    stage cost is dtau L), H by its factors H_i = blkdiag(Dxx_i, Dww) + Ju_iᵀ Wu Ju_i, Dxx_i =
    blkdiag(Dq_i, Dv) (formed only on request, :attr:`H`, :attr:`Dxx`); ``HT``, ``gT``: those of phi
    in x_N. ``c``: the stage constraints [S̄ᵀ u_i; Psi_i], their Jacobians in z = (x, w) the rows
    ``u_con`` of ``Ju`` (the passive torques) and ``Jc`` (N, nf, nz) (Psi's); :attr:`Cx`, :attr:`Cw`
    split them in x and w = (a, f). ``Aq``: the q rows of the dynamics' Jacobian in x_i, :attr:`Ax` = [Aq; 0, I]
    (v_{i+1} = v_i + dtau a_i: the a-columns are dtau on the v rows, B = dtau B̃). ``d0 = x̂ ⊖ x_0``
    and ``d[i]``, with dx_{i+1} = Ax dx_i + B da_i + d_i, the defects.
    ``Ju = dID/dz = [dID/dq, dID/dv, M, -J_cᵀ]``. Constant blocks (``Dq`` without Lie-group
    configuration terms, ``Aq`` on a vector space, ``Dww``, ``Wu``) are shared between linearisations:
    read them, do not write them.
    """

    t: float
    dtau: float
    Dq: np.ndarray  # (N, nv, nv)
    Dv: np.ndarray  # (nv, nv)
    Dww: np.ndarray  # (nw, nw)
    Wu: np.ndarray  # (nv, nv)
    g: np.ndarray  # (N, nz)
    HT: np.ndarray  # (nx, nx)
    gT: np.ndarray  # (nx,)
    Aq: np.ndarray  # (N, nv, nx)
    Jc: np.ndarray  # (N, nr - len(u_con), nz)
    u_con: np.ndarray  # (n_P,) int64: the rows of Ju in the constraint, before Jc's
    c: np.ndarray  # (N, nr)
    d0: np.ndarray  # (nx,)
    d: np.ndarray  # (N, nx)
    Ju: np.ndarray  # (N, nv, nz)
    u: np.ndarray  # (N, nv)
    cost: float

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
    npass = b.c.shape[1] - (nw - nv)
    comps["passive_torque"] = float(np.linalg.norm(b.c[:, :npass]))
    if nw > nv:
        comps["contact"] = float(np.linalg.norm(b.c[:, npass:]))
    return r, comps


@dataclass
class _References:
    """Cost references at the stage times of one t (``ref`` by id of the term, (K, n)) and the fused offsets."""

    t: float
    dtau: float
    ti: np.ndarray
    ref: dict = field(default_factory=dict)
    offs: np.ndarray | None = None  # the fused offsets (K, 5, n) as the compiled assembly takes them
    offsT: np.ndarray | None = None
    const: float = 0.0  # the fused terms' constants (stage, terminal)
    constT: float = 0.0


#: K nv up to which the values' horizon model of K copies is built (its Data holds (K nv)² matrices)
_VALUES_MODEL_SIZE = 256

#: relative size of a predicted merit decrease below which the line search cannot judge a step
_TINY = 1e-14


class _Rows:
    """A persistent (K, n) buffer and the list of its row views, for the per-stage Pinocchio loops.

    Iterating a numpy array creates a view per row (~65 ns each, three per stage in a loop over q, v, a);
    the loops iterate this list instead, the stack copied into the buffer once per call (:meth:`load`).
    """

    __slots__ = ("buf", "rows")

    def __init__(self, K: int, n: int):
        self.buf = np.empty((K, n))
        self.rows = list(self.buf)

    def load(self, a) -> list:
        np.copyto(self.buf, a)
        return self.rows


class _ContactLinearization:
    """u, Ju, Psi, Jpsi of point contacts on one Pinocchio ``Data`` that every stage reuses, read in place;
    and u, Psi alone (:meth:`values`: the line search's evaluations, ``forwardKinematics(q)`` and ``rnea``).

    First, for all stages at once: the placements by ``forwardKinematics`` on horizon models of K
    copies (one call per K stages, :meth:`_placements`), then the joint-local fext of the world-aligned
    forces (``_joint_forces`` of the ID formulation's compiled path). Then per stage
    ``computeRNEADerivatives`` with fext and :func:`._newton_assembly.contact_linearization` on the
    Data's addresses, which copies the stage's results into the (N, ...) stacks while the Data is still
    in cache. One Data rather than one per stage: the N Data (30 kB each for ANYmal) do not stay in
    the core's cache between updates (in the closed loop, with another process streaming memory, the
    20 stages' calls took 328-414 us on 20 Data, 216-229 us on one; in alternating full runs this
    session's memory changes together gained 2-4 %, BENCHMARKS.md). Built only when every non-root
    joint has one dof and Pinocchio's storage has the layout the kernels read (else :func:`build`
    returns None and :class:`ContactDynamicsStack` is used); checked against it at construction.
    """

    @classmethod
    def build(cls, robot, contacts, N: int, reference: ContactDynamicsStack):
        if not reference._one_dof:
            return None
        try:
            lin = cls(robot, contacts, N)
        except _LayoutError:
            return None
        return lin if lin._agrees(reference) else None

    def __init__(self, robot, contacts, N: int):
        m = self.model = robot.model
        self.N, self.nv, self.nf = N, robot.nv, 3 * len(contacts)
        nJ = m.njoints
        datas, fexts = stage_datas(m, 1)
        self.data = datas[0]
        addr, self.dq_rows = _address_table(m, datas, fexts, robot.nv)
        # the placements: horizon models of K copies (their Data hold (K nv)² matrices: K nv <= 256)
        chunks = -(-N // max(1, min(N, _VALUES_MODEL_SIZE // robot.nv)))
        self.K = K = -(-N // chunks)
        self.big = horizon_model(m, K)
        self.big_datas = [self.big.createData() for _ in range(chunks)]
        self._Qb = np.tile(pin.neutral(m), (chunks, K))  # the unused copies of the last chunk stay neutral
        # stage i's row: the one Data's addresses, its own fext and its placements in copy i % K of its chunk
        self.fexts = [fexts[0]] + [zero_fext(m) for _ in range(N - 1)]
        self.addr = np.repeat(addr, N, axis=0)
        bases = [se3_array_base(bd.oMi, self.big.njoints, "the horizon model's oMi") for bd in self.big_datas]
        for i in range(N):
            c, k = divmod(i, K)
            self.addr[i, _OMI] = bases[c] + 96 * k * (nJ - 1)
            self.addr[i, _FEXT] = sixvector_base(self.fexts[i], nJ, "fext", writeable=True)
        nc = len(contacts)
        self.cj = np.array([c.joint_id for c in contacts], dtype=np.int64)
        self.p_loc = np.ascontiguousarray([c.placement.translation for c in contacts], dtype=float)
        self.ci = np.full((nc, 3), -1, dtype=np.int64)
        self.ci[:, 0] = 3 * np.arange(nc)
        self.cf = np.zeros((nc, 12))
        self.cf[:, :3] = self.p_loc
        sups = []
        for j in self.cj:
            dofs = [k for i in m.supports[int(j)][1:] for k in range(m.idx_vs[i], m.idx_vs[i] + m.nvs[i])]
            sups.append(dofs)
        self.sup = np.zeros((nc, max(len(x) for x in sups)), dtype=np.int64)
        self.nsup = np.array([len(x) for x in sups], dtype=np.int64)
        for c, dofs in enumerate(sups):
            self.sup[c, :len(dofs)] = dofs
        self.root = np.zeros(robot.nv, dtype=np.int64)
        for j in range(1, nJ):
            if m.parents[j] == 0:
                self.root[m.idx_vs[j]:m.idx_vs[j] + m.nvs[j]] = 1
        self._q, self._v, self._a = _Rows(N, m.nq), _Rows(N, robot.nv), _Rows(N, robot.nv)
        # the joints' local velocities and accelerations with gravity, as RNEA leaves them (the values)
        self.vaddr = np.full(N, sixvector_base(self.data.v, nJ, "data.v"), dtype=np.int64)
        self.aaddr = np.full(N, sixvector_base(self.data.a_gf, nJ, "data.a_gf"), dtype=np.int64)
        self.grav = np.ascontiguousarray(m.gravity.linear, dtype=float)

    def _placements(self, Q, F) -> list:
        """The stages' placements (``forwardKinematics`` on the horizon models) and fext of the forces F;
        returns the rows of q."""
        K, nq, N, big, Qb = self.K, self.model.nq, self.N, self.big, self._Qb
        rows = self._q.load(Q)
        Q = self._q.buf
        fk = pin.forwardKinematics
        for c, bd in enumerate(self.big_datas):
            n = min(K, N - c * K)
            Qb[c, :n * nq] = Q[c * K:c * K + n].reshape(-1)
            fk(big, bd, Qb[c])
        _joint_forces(F, self.addr, self.model.njoints, self.cj, self.ci, self.cf, 0, 0, N)
        return rows

    def values(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (N, nv), Psi (N, nf)) without derivatives (the line search's evaluations): the placements,
        then per stage ``rnea`` with fext, whose joint velocities and accelerations give Psi."""
        m, d, N = self.model, self.data, self.N
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        addr, vaddr, aaddr, nJ, cj, p_loc, grav = (self.addr, self.vaddr, self.aaddr, m.njoints, self.cj,
                                                   self.p_loc, self.grav)
        k_v, k_q = float(k_v), float(k_q)
        psi, u = np.empty((N, self.nf)), np.empty((N, self.nv))
        rnea = pin.rnea
        for i, (q, v, a, fx) in enumerate(zip(Q, V, A, self.fexts)):
            rnea(m, d, q, v, a, fx)
            contact_values(addr, vaddr, aaddr, nJ, cj, p_loc, grav, p_ref, k_v, k_q, u, psi, i, i + 1)
        return u, psi

    def linearize(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (N, nv), Psi (N, nf), Ju (N, nv, nz), Jpsi (N, nf, nz)) with world-aligned forces F."""
        m, d, N, nv, nf = self.model, self.data, self.N, self.nv, self.nf
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        Vb, Ab = self._v.buf, self._a.buf
        addr, dq_rows, nJ, cj, p_loc, sup, nsup, root = (self.addr, self.dq_rows, m.njoints, self.cj, self.p_loc,
                                                         self.sup, self.nsup, self.root)
        k_v, k_q = float(k_v), float(k_q)
        nz = 3 * nv + nf
        u, psi = np.empty((N, nv)), np.empty((N, nf))
        Ju, Jpsi = np.empty((N, nv, nz)), np.empty((N, nf, nz))
        rnead = pin.computeRNEADerivatives
        for i, (q, v, a, fx) in enumerate(zip(Q, V, A, self.fexts)):
            rnead(m, d, q, v, a, fx)
            contact_linearization(addr, dq_rows, nJ, cj, p_loc, sup, nsup, root, Vb, Ab, F, p_ref, k_v, k_q, u,
                                  Ju, Jpsi, psi, i, i + 1)
        return u, psi, Ju, Jpsi

    def _agrees(self, cd: ContactDynamicsStack) -> bool:
        """The same u, Psi, Ju, Jpsi as the numpy stack and the compiled Jacobians at random states."""
        m, N, nv, nf = self.model, self.N, self.nv, self.nf
        rng = np.random.default_rng(2)
        Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
        V, A, F = rng.standard_normal((N, nv)), rng.standard_normal((N, nv)), rng.standard_normal((N, nf))
        p_ref = rng.standard_normal((len(self.cj), 3))
        k_v, k_q = 3.0, 7.0
        got = self.linearize(Q, V, A, F, p_ref, k_v, k_q)
        cd.compute(Q, V, A, F)
        nz = 3 * nv + nf
        Ju, Jpsi, psi = np.zeros((N, nv, nz)), np.zeros((N, nf, nz)), np.empty((N, nf))
        contact_jacobians(np.ascontiguousarray(cd.mats), np.ascontiguousarray(cd.p), np.ascontiguousarray(cd.w),
                          np.ascontiguousarray(cd.aw), np.ascontiguousarray(cd.vp), np.ascontiguousarray(cd.ap),
                          F, p_ref, k_v, k_q, cd.dq, cd.dv, cd.M, Ju, Jpsi, psi)
        ref = (cd.tau, psi, Ju, Jpsi)
        got += self.values(Q, V, A, F, p_ref, k_v, k_q)
        ref += (cd.tau, psi)
        return all(np.allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, float(np.abs(b).max())))
                   for a, b in zip(got, ref))


class _StageFunctions:
    """u_i = ID(q_i, v_i, a_i, f_i) and Psi_i over the horizon, with their Jacobians in z_i.

    Without contacts: :class:`RNEADerivativesStack` (and one ``rnea`` on the horizon
    model for values). With point contacts: :class:`ContactDynamicsStack`, whose
    world kinematic derivatives of the contact bodies give, for a point p with
    ``ov = (u, w)``, ``oa = (au, aw)`` (see formulation/contact_kinematics.py):
    J_p = J_lin - [p]x J_ang, dv_p/dq = Vq_lin - [p]x Vq_ang + [w]x J_p,
    da_p/dq = Aq_lin - [p]x Aq_ang + [aw]x J_p - [v_p]x Vq_ang + [w]x dv_p/dq,
    da_p/dv = Av_lin - [p]x Av_ang - [v_p]x J_ang + [w]x J_p, dv_p/dv = da_p/da = J_p,
    and dID/dq gains -J_pᵀ [f]x J_ang (the forces are world-aligned; RNEA's
    derivatives hold them fixed in the joint frames).
    """

    def __init__(self, problem: Problem, N: int):
        robot = problem.robot
        self.robot, self.N = robot, N
        self.nv, self.nq = robot.nv, robot.nq
        self.contacts = problem.contacts
        self.nc = len(self.contacts)
        self.nf = problem.n_contact
        if self.nc:
            bg = problem.baumgarte
            self.k_v, self.k_q = float(bg.k_v), float(bg.k_q)
            self.cd = ContactDynamicsStack(robot, self.contacts, N)
            self.cd1 = ContactDynamicsStack(robot, self.contacts, 1)
            # the compiled path on one Data per stage when Pinocchio's storage allows it (else the stack)
            self.lin = _ContactLinearization.build(robot, self.contacts, N, self.cd)
            self.lin1 = _ContactLinearization.build(robot, self.contacts, 1, self.cd1)
        else:
            self.dyn = RNEADerivativesStack(robot.model, N)
            # values by rnea in chunks of K stages on a horizon model of K copies (its Data holds
            # (K nv)² matrices: K nv <= 256, as the stacked RNEA backend)
            self._K = K = max(1, min(N, _VALUES_MODEL_SIZE // robot.nv))
            self._big = horizon_model(robot.model, K)
            self._big_data = self._big.createData()
            self._u = np.empty((N, robot.nv))
            self._no_rows, self._no_rows_z = np.zeros((N, 0)), np.zeros((N, 0, 3 * robot.nv))
        self._data = robot.create_data()
        self.p_ref: np.ndarray | None = None

    def set_targets(self, q: np.ndarray) -> None:
        """Contact targets: the user's, else the contact points at ``q`` (as the ID formulation)."""
        pl = contact_placements(self.robot, self.contacts, q)
        self.p_ref = np.array([pl[k].translation.copy() if c.target is None else np.asarray(c.target, dtype=float)
                               for k, c in enumerate(self.contacts)])

    def values(self, Q, V, A, F) -> tuple[np.ndarray, np.ndarray]:
        """(u (N, nv), Psi (N, nf)) at the N stages."""
        N, nv = self.N, self.nv
        if not self.nc:
            K, big, bd, u = self._K, self._big, self._big_data, self._u
            Q, V, A = (np.ascontiguousarray(x) for x in (Q, V, A))
            for s in range(0, N, K):
                e = min(s + K, N)
                if e - s == K:
                    u[s:e] = pin.rnea(big, bd, Q[s:e].reshape(-1), V[s:e].reshape(-1), A[s:e].reshape(-1)).reshape(
                        K, nv)
                else:
                    m, d = self.robot.model, self._data
                    for i in range(s, e):
                        u[i] = pin.rnea(m, d, Q[i], V[i], A[i])
            return u.copy(), np.zeros((N, 0))
        if self.lin is not None:
            return self.lin.values(Q, V, A, F, self.p_ref, self.k_v, self.k_q)
        cd = self.cd
        cd.compute(Q, V, A, F)
        psi = cd.ap + self.k_v * cd.vp + self.k_q * (cd.p - self.p_ref[None])
        return cd.tau.copy(), psi.reshape(N, self.nf)

    def linearize(self, Q, V, A, F):
        """(u, Psi, Ju (N, nv, nz), Jpsi (N, nf, nz)), z = (dq, dv, da, df)."""
        N, nv, nf = self.N, self.nv, self.nf
        nz = 3 * nv + nf
        if not self.nc:
            dyn = self.dyn
            dyn.compute(Q, V, A)
            Ju = np.empty((N, nv, nz))
            pack_torque_jacobian(dyn.dq, dyn.dv, dyn.M, Ju)
            return dyn.tau.copy(), self._no_rows, Ju, self._no_rows_z
        if self.lin is not None:
            return self.lin.linearize(Q, V, A, F, self.p_ref, self.k_v, self.k_q)
        Ju = np.zeros((N, nv, nz))
        cd = self.cd
        cd.compute(Q, V, A, F)
        psi = np.empty((N, nf))
        Jpsi = np.zeros((N, nf, nz))
        contact_jacobians(np.ascontiguousarray(cd.mats), np.ascontiguousarray(cd.p), np.ascontiguousarray(cd.w),
                          np.ascontiguousarray(cd.aw), np.ascontiguousarray(cd.vp), np.ascontiguousarray(cd.ap),
                          np.ascontiguousarray(F), self.p_ref, self.k_v, self.k_q, cd.dq, cd.dv, cd.M, Ju, Jpsi, psi)
        return cd.tau.copy(), psi, Ju, Jpsi

    def control(self, q, v, a0, f0) -> np.ndarray:
        """(33): u = ID(q, v, a_0, f_0) at one state."""
        if not self.nc:
            return pin.rnea(self.robot.model, self._data, q, v, np.ascontiguousarray(a0)).copy()
        a0, f0 = np.ascontiguousarray(a0)[None], np.ascontiguousarray(f0)[None]
        if self.lin1 is not None:
            return self.lin1.values(q[None], v[None], a0, f0, self.p_ref, self.k_v, self.k_q)[0][0]
        cd = self.cd1
        cd.compute(q[None], v[None], a0, f0)
        return cd.tau[0].copy()


class NewtonRiccati:
    """Gauss-Newton SQP with a Riccati recursion on the ID FHOCP (see the module docstring).

    The solution is kept as ``X`` (N+1, nq + nv) = states (q_i, v_i) (coordinates),
    ``A`` (N, nv) = accelerations and ``F`` (N, n_f) = contact forces;
    ``SolveResult.U`` packs them as ``concatenate([X.ravel(), A.ravel(), F.ravel()])``
    (:meth:`unpack`). ``history``: the :class:`IterationRecord` of the last solve or update.
    Point contacts only (a :class:`~idmpc.problem.contacts.SurfaceContact` raises
    ``NotImplementedError``); general equality constraints C are not supported yet.
    """

    def __init__(self, problem: Problem, settings: NewtonSettings | None = None, **kwargs):
        if settings is None:
            settings = NewtonSettings(**kwargs)
        elif kwargs:
            raise TypeError("pass either settings or keyword settings, not both")
        if not isinstance(problem, Problem):
            raise TypeError("problem must be an idmpc Problem")
        if problem.constraints:
            raise NotImplementedError("NewtonRiccati: general equality constraints C are not supported yet")
        if any(isinstance(c, SurfaceContact) for c in problem.contacts):
            raise NotImplementedError("NewtonRiccati: surface contacts are not supported yet (point contacts are)")
        r = problem.robot
        self.problem, self.settings, self.robot = problem, settings, r
        self.N, self.nv, self.nq = N, nv, nq = problem.horizon.N, r.nv, r.nq
        self.nf = nf = problem.n_contact
        self.lie = not r.is_vector_space
        self.passive = r.passive_dofs
        self.np_ = r.n_passive
        self.model = r.model
        self.stages = _StageFunctions(problem, N)
        # costs: Euclidean terms fused per variable; configuration terms on a Lie group kept apart
        self._fused, self._fused_T, self._lie_terms, self._lie_terms_T = {}, {}, [], []
        for var in ("q", "v", "a", "u", "f"):
            terms = [tm for tm in problem.stage_cost if tm.variable == var]
            if var == "q" and self.lie:
                self._lie_terms = terms
            elif terms:
                self._fused[var] = FusedQuadratic(terms)
        for var in ("q", "v"):
            terms = [tm for tm in problem.terminal_cost if tm.variable == var]
            if var == "q" and self.lie:
                self._lie_terms_T = terms
            elif terms:
                self._fused_T[var] = FusedQuadratic(terms)
        nx, nw = 2 * nv, nv + nf
        self.nx, self.nw, self.nz = nx, nw, nx + nw
        # the compiled assembly's tables (solver/_newton_assembly.py)
        self._dims = (nv, nv, nv, nv, nf)
        self._tab = self._weight_tables(self._fused)
        self._tabT = self._weight_tables(self._fused_T)
        self._passive_idx = np.asarray(self.passive, dtype=np.int64)
        self.nr = len(self.passive) + nf
        self._all_rows = np.arange(self.nr, dtype=np.int64)
        self._no_psi = np.zeros((N, 0))
        self._terminal_dummies = (np.zeros((1, nv)), np.zeros((1, nv)), np.zeros((1, nf)), np.zeros((1, nv, nx + nw)))
        self._Aq_cache: tuple | None = None
        self._big_models: dict = {}
        self._diagonals: dict = {}
        # the per-stage loops' row buffers (_Rows): the dynamics' q_i, q_{i+1}, dtau v_i, q_i (+) dtau v_i,
        # and the configuration terms' q by number of rows
        self._dyn_rows = (_Rows(N, nq), _Rows(N, nq), _Rows(N, nv), _Rows(N, nq))
        self._q_rows: dict = {}
        self._no_stage = (np.zeros((0, nv)), np.zeros((0, nf)), np.zeros((0, nv + nf)))
        self._stage_index = np.arange(N + 1, dtype=float)
        self._ws_key, self._ws = None, None  # sqp_step's workspace
        zero = np.zeros((nv, nv))
        W = {var: (self._fused[var].W if var in self._fused else zero) for var in ("q", "v", "a", "u")}
        W["f"] = self._fused["f"].W if "f" in self._fused else np.zeros((nf, nf))
        # the constant blocks of the Gauss-Newton factors: blkdiag(W_q, W_v) and blkdiag(W_a, W_f)
        self._Dq0, self._Dv = np.ascontiguousarray(W["q"], dtype=float), np.ascontiguousarray(W["v"], dtype=float)
        self._Dww = np.zeros((nw, nw))
        self._Dww[:nv, :nv], self._Dww[nv:, nv:] = W["a"], W["f"]
        self._Wu = W["u"]
        self._HT = np.zeros((nx, nx))
        for j, var in enumerate(("q", "v")):
            if var in self._fused_T:
                self._HT[j * nv:(j + 1) * nv, j * nv:(j + 1) * nv] = self._fused_T[var].W
        self.X = np.zeros((N + 1, nq + nv))
        self.A = np.zeros((N, nv))
        self.F = np.zeros((N, nf))
        self.t = 0.0
        self.u = np.zeros(nv)
        self._ref_cache: _References | None = None
        self._trial_values: tuple | None = None  # (X, A, F, u, alpha) of the last line-search evaluation
        self._plan: tuple | None = None  # what the references need once (_reference_plan)
        self._diag_key = None
        self.info: NewtonUpdateInfo | None = None
        self.history: list[IterationRecord] = []
        self.n_updates = 0

    def _weight_tables(self, fused):
        """(W (5, n, n), diagonals (5, n), flags (5, 2) = (present, diagonal)) over VARS, zero-padded to
        n = max(nv, nf): the compiled assembly's weight tables."""
        n = max(self._dims)
        W, w, flags = np.zeros((5, n, n)), np.zeros((5, n)), np.zeros((5, 2), dtype=np.int64)
        for k, (var, nk) in enumerate(zip(VARS, self._dims)):
            f = fused.get(var)
            if f is not None:
                W[k, :nk, :nk] = f.W
                w[k, :nk] = np.diag(f.W)
                flags[k] = (1, f.w is not None)
        return W, w, flags

    # ------------------------------------------------------------------ packing
    def pack(self, X: np.ndarray, A: np.ndarray, F: np.ndarray | None = None) -> np.ndarray:
        F = np.zeros((self.N, self.nf)) if F is None else F
        return np.concatenate([X.ravel(), A.ravel(), F.ravel()])

    def unpack(self, U: np.ndarray):
        """(X (N+1, nq+nv), A (N, nv)), and F (N, n_f) as a third item when the problem has contacts."""
        n = (self.N + 1) * (self.nq + self.nv)
        m = n + self.N * self.nv
        X, A = U[:n].reshape(self.N + 1, self.nq + self.nv), U[n:m].reshape(self.N, self.nv)
        if self.nf:
            return X, A, U[m:].reshape(self.N, self.nf)
        return X, A

    def _unpack3(self, U):
        out = self.unpack(U)
        return out if self.nf else (out[0], out[1], np.zeros((self.N, 0)))

    @property
    def contact_targets(self):
        """(p_ref (nc, 3), None) once fixed (as the ID formulation's), else None."""
        return None if self.stages.p_ref is None else (self.stages.p_ref, None)

    # ------------------------------------------------------------------ problem functions
    def _times(self, t: float):
        dtau = self.problem.horizon.length(t) / self.N
        ti = t + dtau * self._stage_index
        return dtau, ti

    def _refs(self, t: float) -> _References:
        """The cost references at the stage times of t, evaluated once per t (callables are Python).

        ``ref`` by term; for the compiled assembly the fused offsets c_i = sum_j W_j r_j(t_i)
        as (K, 5, n) arrays (``offs``, ``offsT``) and the terms' constants
        0.5 sum_i r_iᵀ W r_i (``const``, ``constT``: the fused value is 0.5 yᵀ W y - yᵀ c_i). What
        does not depend on t is computed at the first call (:meth:`_reference_plan`).
        """
        prev = self._ref_cache
        if prev is not None and prev.t == t:
            return prev
        dtau, ti = self._times(t)
        plan = self._plan
        if plan is None:
            plan = self._plan = self._reference_plan(ti)
        const_refs, callables, varying, offs0, offsT0, c0, cT0 = plan
        rc = _References(t=t, dtau=dtau, ti=ti, ref=dict(const_refs), offs=offs0, offsT=offsT0, const=c0,
                         constT=cT0)
        if not callables:  # constant references: only the times change
            self._ref_cache = rc
            return rc
        N = self.N
        for fn, stage_terms, terminal_terms in callables:  # one evaluation over the N + 1 times per callable
            r = np.asarray(fn(ti), dtype=float)
            for key in stage_terms:
                rc.ref[key] = r[:N]
            for key in terminal_terms:
                rc.ref[key] = r[N:]
        if varying:
            rc.offs, rc.offsT = offs0.copy(), offsT0.copy()
            for key, W, wd, diag, slot, terminal in varying:
                if terminal:
                    rc.constT += reference_offsets(rc.ref[key], W, wd, diag, rc.offsT, slot)
                else:
                    rc.const += reference_offsets(rc.ref[key], W, wd, diag, rc.offs, slot)
        self._ref_cache = rc
        return rc

    def _reference_plan(self, ti):
        """What :meth:`_refs` needs that does not depend on t: the constant references (by term), the
        time-varying reference callables (each evaluated once per t for all its terms), the time-varying
        fused terms (key, W, its diagonal, diagonal?, slot in VARS, terminal?) and the offsets and
        constants of the constant fused terms."""
        N = self.N
        const_refs, callables = {}, {}
        for terms, K, terminal in ((self.problem.stage_cost, N, False), (self.problem.terminal_cost, 1, True)):
            for tm in terms:
                if tm.time_varying:
                    entry = callables.setdefault(id(tm._ref), (tm.reference, [], []))
                    entry[2 if terminal else 1].append(id(tm))
                else:
                    r = np.asarray(tm.reference(ti[:1]), dtype=float)
                    const_refs[id(tm)] = np.broadcast_to(r, (K, r.shape[-1]))
        n_max = max(self._dims)
        offs, offsT = np.zeros((N, 5, n_max)), np.zeros((1, 5, n_max))
        consts = [0.0, 0.0]
        varying = []
        for terms, out, terminal in ((self.problem.stage_cost, offs, False), (self.problem.terminal_cost, offsT, True)):
            for tm in terms:
                if (tm.variable == "q" and self.lie) or tm.is_zero_reference:
                    continue  # Lie-group configuration terms apart; a zero reference adds nothing
                slot = VARS.index(tm.variable)
                n = self._dims[slot]
                if tm.time_varying:
                    wd = tm.weight.diag
                    varying.append((id(tm), np.ascontiguousarray(tm.weight.matrix, dtype=float),
                                    np.zeros(n) if wd is None else np.ascontiguousarray(wd, dtype=float),
                                    wd is not None, slot, terminal))
                    continue
                r = const_refs[id(tm)]
                Wr = tm.weight.apply(r)
                out[:, slot, :n] += Wr
                consts[terminal] += 0.5 * float(np.vdot(r, Wr))
        return const_refs, list(callables.values()), varying, offs, offsT, consts[0], consts[1]

    def _value(self, rc: _References, terms, x) -> float:
        return float(sum(float(tm.value(x, rc.ref[id(tm)]).sum()) for tm in terms))

    def _split(self, X):
        nq = self.nq
        return X[:, :nq], X[:, nq:]

    def _dynamics(self, dtau, X, A, xhat, jac: bool):
        """Defects (d0 = x̂ ⊖ x_0, d (N, nx)) and, with jac, the q rows Aq (N, nv, nx) of the Jacobians of
        (31)-(32) (their v rows are [0, I])."""
        N, nv, nq = self.N, self.nv, self.nq
        qh, vh = xhat
        d = np.empty((N, 2 * nv))
        d0 = np.empty(2 * nv)
        euclidean_defects(X, A, vh, qh, float(dtau), nq, self.lie, d0, d)
        Aq = None
        if not self.lie:
            if jac:  # constant for a given dtau (which changes with t while T(t) grows)
                if self._Aq_cache is None or self._Aq_cache[0] != dtau:
                    Aq = np.empty((N, nv, 2 * nv))
                    euclidean_dynamics_jacobian(float(dtau), Aq)
                    self._Aq_cache = (dtau, Aq)
                Aq = self._Aq_cache[1]
            return d0, d, Aq
        m = self.model
        d0[:nv] = pin.difference(m, X[0, :nq], qh)
        # integrate and difference of all stages in one call each, on the horizon model of N copies
        rq0, rq1, rdv, rqn = self._dyn_rows
        Q0r, Q1r, dVr = rq0.load(X[:N, :nq]), rq1.load(X[1:, :nq]), rdv.rows
        np.multiply(X[:N, nq:], dtau, out=rdv.buf)
        big = self._big_model(N)
        qn = pin.integrate(big, rq0.buf.reshape(-1), rdv.buf.reshape(-1))
        d[:, :nv] = pin.difference(big, rq1.buf.reshape(-1), qn).reshape(N, nv)
        if not jac:
            return d0, d, None
        qnr = rqn.load(qn.reshape(N, nq))
        dDiff, dInt, ARG1, rows, dt = pin.dDifference, pin.dIntegrate, pin.ARG1, lie_dynamics_rows, float(dtau)
        Aq = np.empty((N, nv, 2 * nv))
        for i, (q0, dv, q1, qi) in enumerate(zip(Q0r, dVr, Q1r, qnr)):
            J0, J1 = dInt(m, q0, dv)
            rows(dDiff(m, q1, qi, ARG1), J0, J1, dt, Aq, i)
        return d0, d, Aq

    def _diagonal(self, tm) -> np.ndarray:
        """The diagonal of a configuration term's weight matrix, contiguous, once per term."""
        d = self._diagonals.get(id(tm))
        if d is None:
            d = self._diagonals[id(tm)] = np.ascontiguousarray(np.diag(tm.weight.matrix))
        return d

    def _rows(self, Q) -> list:
        """The rows of Q (K, nq) as a list of views of a buffer kept per K (:class:`_Rows`)."""
        r = self._q_rows.get(len(Q))
        if r is None:
            r = self._q_rows[len(Q)] = _Rows(len(Q), self.nq)
        return r.load(Q)

    def _big_model(self, K: int):
        """The horizon model of K copies (``integrate`` and ``difference`` of K nodes in one call), once per K."""
        big = self._big_models.get(K)
        if big is None:
            big = self._big_models[K] = horizon_model(self.model, K)
        return big

    def _stage_vars(self, X, A, F, u):
        N = self.N
        Q, V = self._split(X)
        return {"q": Q[:N], "v": V[:N], "a": A, "u": u, "f": F}

    def _cost(self, rc: _References, s, XN) -> float:
        J = sum(self._value(rc, f.terms, s[k]) for k, f in self._fused.items())
        J += self._value(rc, self._lie_terms, s["q"])
        J *= rc.dtau
        QN, VN = self._split(XN)
        xN = {"q": QN, "v": VN}
        J += sum(self._value(rc, f.terms, xN[k]) for k, f in self._fused_T.items())
        J += self._value(rc, self._lie_terms_T, QN)
        return J

    def cost(self, t: float, X: np.ndarray, A: np.ndarray, F: np.ndarray | None = None) -> float:
        """J = sum_i L(t_i, q_i, v_i, a_i, ID(q_i, v_i, a_i, f_i), f_i) dtau + phi(t_N, q_N, v_N)."""
        F = np.zeros((self.N, self.nf)) if F is None else F
        Q, V = self._split(X)
        u, _ = self.stages.values(Q[:self.N], V[:self.N], A, F)
        return self._cost(self._refs(t), self._stage_vars(X, A, F, u), X[self.N:])

    def constraints(self, t: float, X: np.ndarray, A: np.ndarray, q, v, F: np.ndarray | None = None):
        """(x̂ ⊖ x_0, defects (N, nx), stage constraints [S̄ᵀ u_i, Psi_i] (N, n_P + n_f)) at an iterate."""
        F = np.zeros((self.N, self.nf)) if F is None else F
        dtau, _ = self._times(t)
        d0, d, _ = self._dynamics(dtau, X, A, (q, v), jac=False)
        Q, V = self._split(X)
        u, psi = self.stages.values(Q[:self.N], V[:self.N], A, F)
        return d0, d, np.concatenate([u[:, self.passive], psi], axis=1)

    def linearize(self, t: float, X: np.ndarray, A: np.ndarray, q, v, F: np.ndarray | None = None) -> KKTBlocks:
        """The Gauss-Newton KKT blocks at the iterate (X, A, F) for the measured state (q, v)."""
        nv, N, nx, nq = self.nv, self.N, self.nx, self.nq
        F = np.zeros((N, self.nf)) if F is None else np.ascontiguousarray(F, dtype=float)
        if self.nf and self.stages.p_ref is None:
            self.stages.set_targets(q)
        rc = self._refs(t)
        dtau = rc.dtau
        X, A = np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(A, dtype=float)
        Qs, Vs = np.ascontiguousarray(X[:N, :nq]), np.ascontiguousarray(X[:N, nq:])
        u, psi, Ju, Jpsi = self.stages.linearize(Qs, Vs, A, F)
        # the fused Euclidean terms: gradient in z (u through Ju) and value, one compiled call per part
        g = np.empty((N, self.nz))
        J = fused_gradient(X, A, u, F, Ju, *self._tab, rc.offs, nq, nv, g) + rc.const
        if self._lie_terms:
            Dq = np.empty((N, nv, nv))
            Dq[:] = self._Dq0
            J += self._configuration_terms(self._lie_terms, Qs, rc, g, Dq)
        else:
            Dq = self._Dq_const()
        J *= dtau
        gt = np.empty((1, self.nz))
        Ad, Ud, Fd, Jd = self._terminal_dummies
        J += fused_gradient(X[N:], Ad, Ud, Fd, Jd, *self._tabT, rc.offsT, nq, nv, gt) + rc.constT
        gT = gt[0, :nx].copy()
        HT = self._HT
        if self._lie_terms_T:
            HT = HT.copy()
            J += self._configuration_terms(self._lie_terms_T, X[N:, :nq], rc, gT[None], HT[None])
        c = np.empty((N, self.nr))
        stage_constraints(u, psi, self._passive_idx, c)
        d0, d, Aq = self._dynamics(dtau, X, A, (q, v), jac=True)
        return KKTBlocks(t=t, dtau=dtau, Dq=Dq, Dv=self._Dv, Dww=self._Dww, Wu=self._Wu, g=g, HT=HT, gT=gT, Aq=Aq,
                         Jc=Jpsi, u_con=self._passive_idx, c=c, d0=d0, d=d, Ju=Ju, u=u, cost=J)

    def _configuration_terms(self, terms, Q, rc, g, D) -> float:
        """Add the Lie-group configuration terms at the K rows of Q (K, nq): their gradient in dq to
        g[:, :nv] and their Gauss-Newton Hessian R_qᵀ W R_q to D[:, :nv, :nv] (D: the stages' Dq or the
        terminal HT); returns their value
        (stage terms per unit time, or the terminal ones with K = 1)."""
        nv, m = self.nv, self.model
        J = 0.0
        for tm in terms:
            if tm.mode == "coordinates":  # through the tangent map, compiled
                tmap = pin.tangentMap
                R = np.array([tmap(m, qi) for qi in self._rows(Q)])
                J += coordinate_terms(Q, np.ascontiguousarray(rc.ref[id(tm)]), tm.weight.matrix, self._diagonal(tm),
                                      tm.weight.diag is not None, R, g, D)
                continue
            # on q ⊖ q_ref: the residual and its Jacobian in q by Pinocchio, per row
            ref, W = rc.ref[id(tm)], tm.weight.matrix
            r = np.array([pin.difference(m, rr, qi) for rr, qi in zip(ref, Q)])
            R = np.array([pin.dDifference(m, rr, qi, pin.ARG1) for rr, qi in zip(ref, Q)])
            rW = r @ W
            g[:, :nv] += np.matmul(rW[:, None, :], R)[:, 0]
            D[:, :nv, :nv] += np.matmul(np.swapaxes(R, 1, 2), np.matmul(W, R))
            J += 0.5 * float(np.sum(rW * r))
        return J

    def _Dq_const(self):
        """(N, nv, nv) copies of W_q (no Lie-group configuration terms), once (shared: not to be written)."""
        if getattr(self, "_Dq_stack", None) is None:
            D = np.empty((self.N, self.nv, self.nv))
            D[:] = self._Dq0
            self._Dq_stack = D
        return self._Dq_stack

    def _retract(self, X, dX, alpha):
        """X ⊕ alpha dX, node by node (integrate on q, + on v)."""
        return self._trial(X, dX, None, None, None, alpha)[0]

    def _trial(self, X, dX, A, F, dW, alpha):
        """(X ⊕ alpha dX, A + alpha dW_a, F + alpha dW_f): q integrated on the horizon model on a Lie group."""
        nq = self.nq
        if A is None:
            A, F, dW = self._no_stage
        Xn, An, Fn = np.empty_like(X), np.empty_like(A), np.empty_like(F)
        euclidean_step(X, dX, A, F, dW, float(alpha), nq, self.lie, Xn, An, Fn)
        if self.lie:
            K = X.shape[0]
            Xn[:, :nq] = pin.integrate(self._big_model(K), np.ascontiguousarray(X[:, :nq]).reshape(-1),
                                       (alpha * dX[:, :self.nv]).reshape(-1)).reshape(K, nq)
        return Xn, An, Fn

    def _penalty_old(self, rho, b: KKTBlocks) -> float:
        """sum_j rho_j |h_j| over the rows (initial state, defects, stage constraints) at the linearisation point."""
        return penalty(rho[0], b.d0, rho[1], b.d, rho[2], b.c, self._all_rows, self._no_psi)

    def _merit_change(self, b: KKTBlocks, X, A, F, Xn, An, Fn, q, v, rho, pen_old, alpha) -> tuple[float, float]:
        """(phi_rho(new) - phi_rho(old), penalty(new)) with the cost change as sum Δxᵀ ∇J(midpoint);
        pen_old: the penalty at the linearisation point; (Xn, An, Fn): the trial point at step size alpha."""
        N, nq = self.N, self.nq
        rc = self._refs(b.t)
        dtau = rc.dtau
        un, psi = self.stages.values(Xn[:N, :nq], Xn[:N, nq:], An, Fn)
        dJ = fused_change(X, A, b.u, F, Xn, An, un, Fn, *self._tab, rc.offs, nq)
        if self._lie_terms:
            dJ += self._lie_change(rc, self._lie_terms, X[:N, :nq], Xn[:N, :nq])
        dJ *= dtau
        Ad, Ud, Fd, _ = self._terminal_dummies
        dJ += fused_change(X[N:], Ad, Ud, Fd, Xn[N:], Ad, Ud, Fd, *self._tabT, rc.offsT, nq)
        if self._lie_terms_T:
            dJ += self._lie_change(rc, self._lie_terms_T, X[N:, :nq], Xn[N:, :nq])
        d0, d, _ = self._dynamics(dtau, Xn, An, (q, v), jac=False)
        pen_new = penalty(rho[0], d0, rho[1], d, rho[2], un, self._passive_idx, psi)
        self._trial_values = (Xn, An, Fn, un, alpha)  # u_0 there is (33)'s torque after a full step
        return dJ + pen_new - pen_old, pen_new

    def _lie_change(self, rc, terms, Q0, Q1) -> float:
        """Change of the Lie-group configuration terms: exact midpoint form on coordinates, else a difference."""
        out = 0.0
        for tm in terms:
            ref = rc.ref[id(tm)]
            if tm.mode == "coordinates":
                W = tm.weight.matrix
                out += coordinate_change(Q0, Q1, np.ascontiguousarray(ref), W, self._diagonal(tm),
                                         tm.weight.diag is not None)
            else:
                out += float(tm.value(Q1, ref).sum() - tm.value(Q0, ref).sum())
        return out

    # ------------------------------------------------------------------ one SQP iteration
    def _iterate(self, b: KKTBlocks, st: RiccatiStep, kkt: float, X, A, F, q, v, rho):
        """Line search along the SQP step st. Returns (X, A, F, rho, record); unchanged if rejected.

        ``rho``: the per-row penalties (initial state (nx,), defects (N, nx), stage rows
        (N, nr)), or None at the first iteration of a solve or update.
        """
        s = self.settings
        first = rho is None
        if first:
            rho = (np.empty(self.nx), np.empty((self.N, self.nx)), np.empty((self.N, self.nr)))
        grew, rmax = update_penalties(st.lam, st.nu, rho[0], rho[1], rho[2], float(s.rho_factor), float(s.rho_min),
                                      first)
        pen = self._penalty_old(rho, b)
        merit = b.cost + pen
        D = directional(b.g, st.dX, st.dW, b.gT, float(b.dtau)) - pen
        alpha = 1.0
        if math.isfinite(D) and -D <= _TINY * (1.0 + abs(merit)):
            # the predicted decrease is below the rounding of the merit's evaluation (KKT error ~1e-9 on an
            # O(1) cost): the merit cannot judge the step, take it whole (as Ipopt's tiny-step rule)
            Xn, An, Fn = self._trial(X, st.dX, A, F, st.dW, 1.0)
            dphi, _ = self._merit_change(b, X, A, F, Xn, An, Fn, q, v, rho, pen, 1.0)
            return Xn, An, Fn, rho, IterationRecord(kkt, merit, merit + dphi, rmax, 1.0, True, tiny=True,
                                                    rho_increased=grew)
        if D < 0.0 and math.isfinite(D):
            for _ in range(s.max_backtracks):
                Xn, An, Fn = self._trial(X, st.dX, A, F, st.dW, alpha)
                dphi, _ = self._merit_change(b, X, A, F, Xn, An, Fn, q, v, rho, pen, alpha)
                if math.isfinite(dphi) and dphi <= s.armijo * alpha * D:
                    return Xn, An, Fn, rho, IterationRecord(kkt, merit, merit + dphi, rmax, alpha, True,
                                                            rho_increased=grew)
                alpha *= s.backtrack
        return X, A, F, rho, IterationRecord(kkt, merit, merit, rmax, 0.0, False, rho_increased=grew)

    def step(self, b: KKTBlocks) -> tuple[RiccatiStep, dict]:
        """The SQP step (compiled null space, condensation and Riccati recursion) and the KKT error's blocks.

        The same as ``riccati_step(b, condense(...))`` and ``kkt_residual`` (their
        numpy code is the reference, with a QR null space), in one compiled call
        (:func:`._newton_kernel.sqp_step`: a pivoted elimination of C_w per stage)
        into a workspace allocated once.
        """
        N, nv, nw, nx = self.N, self.nv, self.nw, self.nx
        nr = b.c.shape[1]
        if self._ws_key != (N, nr):
            self._ws = sqp_workspace(N, nx, nw, nr, b.Ju.shape[1])
            self._ws_key = (N, nr)
        dX = np.empty((N + 1, nx))
        dW = np.empty((N, nw))
        lam = np.empty((N + 1, nx))
        nu = np.empty((N, nr))
        E = np.empty((N, nw))
        Dww, Wu = b.Dww, b.Wu
        key = (id(Dww), id(Wu))
        if self._diag_key != key:  # the weights' diagonals and whether they are diagonal, once per matrix
            dww, wu = np.ascontiguousarray(np.diag(Dww)), np.ascontiguousarray(np.diag(Wu))
            self._diag = (dww, bool(np.array_equal(Dww, np.diag(dww))), wu, bool(np.array_equal(Wu, np.diag(wu))))
            self._diag_key = key
        dww, diag_w, wu, diag_u = self._diag
        sq = sqp_step(b.Dq, b.Dv, Dww, dww, diag_w, Wu, wu, diag_u, b.u_con, b.Ju, b.Jc, b.g, b.HT, b.gT, b.Aq, b.c,
                      b.d0, b.d, float(b.dtau), nv, dX, dW, lam, nu, E, self._ws)
        dyn2, c2p, c2f = constraint_norms(b.d0, b.d, b.c, self.np_)
        comps = {"total": math.sqrt(sq + dyn2 + c2p + c2f), "stationarity": math.sqrt(sq),
                 "dynamics": math.sqrt(dyn2), "passive_torque": math.sqrt(c2p)}
        if self.nf:
            comps["contact"] = math.sqrt(c2f)
        return RiccatiStep(dX=dX, dW=dW, lam=lam, nu=nu), comps

    def _linearize_kkt(self, t, X, A, F, q, v):
        b = self.linearize(t, X, A, q, v, F)
        st, comps = self.step(b)
        return b, st, comps

    # ------------------------------------------------------------------ API
    def solve(self, t: float, q, v, tol: float | None = None, max_iter: int | None = None,
              U0: np.ndarray | None = None) -> SolveResult:
        """Converge the FHOCP at fixed (t, x̂ = (q, v)) from U0 (default: the current solution).

        Stops when the KKT error is <= tol, after max_iter iterations, or when the
        line search finds no merit decrease (nothing is then accepted). Does not
        change the solver's stored solution (:meth:`init` does).
        """
        s = self.settings
        q, v = self.robot.check_state(q, v)
        tol = s.tol if tol is None else float(tol)
        max_iter = s.max_iter if max_iter is None else int(max_iter)
        if U0 is None:
            X, A, F = self.X.copy(), self.A.copy(), self.F.copy()
        else:
            U0 = np.asarray(U0, dtype=float)
            size = (self.N + 1) * (self.nq + self.nv) + self.N * (self.nv + self.nf)
            if U0.shape != (size,):
                raise ValueError(f"U0 has shape {U0.shape}; expected the packed (X, A, F) of this solver ({size},)")
            X, A, F = (x.copy() for x in self._unpack3(U0))
        self.history = []
        rho = None
        it = 0
        msg = ""
        while True:
            b, st, comps = self._linearize_kkt(t, X, A, F, q, v)
            kkt = comps["total"]
            if not math.isfinite(kkt):
                msg = "the KKT error is not finite"
                break
            if kkt <= tol:
                break
            if it >= max_iter:
                break
            X, A, F, rho, rec = self._iterate(b, st, kkt, X, A, F, q, v, rho)
            self.history.append(rec)
            if not rec.accepted:
                msg = "line search found no merit decrease"
                break
            it += 1
        converged = bool(kkt <= tol)
        message = f"KKT error {kkt:.3e} after {it} Gauss-Newton iterations"
        if not converged:
            message += f" (tol {tol:.1e})" + (f": {msg}" if msg else "")
        self._last_components = comps
        return SolveResult(U=self.pack(X, A, F), converged=converged, iterations=it, residual_norm=kkt,
                           message=message)

    def initial_guess(self, q0, v0) -> np.ndarray:
        """x_i = x0, a_i = 0 and, with contacts, the gravity-compensating forces of the problem's
        force reference when it has one (else the weight split equally)."""
        X = np.tile(np.concatenate([q0, v0]), (self.N + 1, 1))
        A = np.zeros((self.N, self.nv))
        F = np.zeros((self.N, self.nf))
        if self.nf:
            from ..problem.contacts import gravity_forces
            F[:] = gravity_forces(self.robot, self.problem.contacts)
        return self.pack(X, A, F)

    def init(self, t0: float, q0, v0, U0: np.ndarray | None = None) -> SolveResult:
        """Initial solution at (t0, x0): from U0, or from :meth:`initial_guess`, to settings.tol.

        With contacts, the contact targets (when the contacts have none) are the
        contact points at q0, as the ID formulation fixes them.
        """
        q0, v0 = self.robot.check_state(q0, v0)
        if self.nf:
            self.stages.set_targets(q0)
        if U0 is None:
            U0 = self.initial_guess(q0, v0)
        res = self.solve(t0, q0, v0, U0=U0)
        self.X, self.A, self.F = (x.copy() for x in self._unpack3(res.U))
        self.t = float(t0)
        self.n_updates = 0
        self.info = NewtonUpdateInfo(residual_norm=res.residual_norm, iterations=res.iterations,
                                     components=dict(self._last_components))
        self.u = self.control(q0, v0)
        return res

    def shift(self, t: float) -> None:
        """Warm start for time t: the previous solution at the fractional index j + (t - t_prev)/dtau."""
        N = self.N
        dtau = self.problem.horizon.length(t) / N
        delta = (t - self.t) / dtau if dtau > 0 else 0.0
        if delta == 0.0:
            return
        nq = self.nq
        X = np.empty_like(self.X)
        interpolate_rows(self.X, delta, N, nq if self.lie else 0, X)
        if self.lie and delta < 0.0:  # backwards in time (unusual): node by node, clipped at the first node
            Y, m = self.X, self.model
            for j in range(N + 1):
                x = max(0.0, min(j + delta, N))
                lo = min(math.floor(x), N)
                hi, w = min(lo + 1, N), x - lo
                X[j, :nq] = pin.interpolate(m, Y[lo, :nq], Y[hi, :nq], w) if hi != lo and w > 0.0 else Y[lo, :nq]
        elif self.lie:  # the configurations on the group: the nodes j < N - delta share the weight frac(delta)
            Y = self.X
            s0, w = math.floor(delta), delta - math.floor(delta)
            J = max(0, min(N + 1, math.ceil(N - delta)))  # the nodes with j + delta < N
            if J and w > 0.0:
                X[:J, :nq] = pin.interpolate(self._big_model(J), np.ascontiguousarray(Y[s0:s0 + J, :nq]).reshape(-1),
                                             np.ascontiguousarray(Y[s0 + 1:s0 + J + 1, :nq]).reshape(-1),
                                             w).reshape(J, nq)
            elif J:
                X[:J, :nq] = Y[s0:s0 + J, :nq]
            X[J:, :nq] = Y[N, :nq]
        A = np.empty_like(self.A)
        interpolate_rows(self.A, delta, N - 1, 0, A)
        F = np.empty_like(self.F)
        interpolate_rows(self.F, delta, N - 1, 0, F)
        self.X, self.A, self.F = X, A, F

    def update(self, t: float, q, v) -> np.ndarray:
        """One sampling period: shift, then ``max_iter_per_update`` SQP iterations at x̂ = (q, v); the torque (33)."""
        s = self.settings
        q, v = self.robot.check_state(q, v)
        self.shift(t)
        X, A, F = self.X, self.A, self.F
        self.history = []
        rho = None
        kkt0 = None
        comps0 = None
        failed = False
        alpha = float("nan")
        for _ in range(s.max_iter_per_update):
            b, st, comps = self._linearize_kkt(t, X, A, F, q, v)
            kkt = comps["total"]
            if kkt0 is None:
                kkt0, comps0 = kkt, comps
                if not math.isfinite(kkt) or kkt > s.max_kkt:
                    raise SolverDivergedError(
                        f"Newton diverged at t = {t:.4f} s (update {self.n_updates}): KKT error {kkt:.3e}"
                        + (f" > {s.max_kkt:.1e}" if math.isfinite(kkt) else ""),
                        time=t, update=self.n_updates, residual_norm=kkt)
            if kkt <= s.tol:
                break
            X, A, F, rho, rec = self._iterate(b, st, kkt, X, A, F, q, v, rho)
            self.history.append(rec)
            if not rec.accepted:
                failed = True
                break
            alpha = rec.step_size
        self.X, self.A, self.F = X, A, F
        self.t = float(t)
        self._xhat = (q, v)
        self.n_updates += 1
        self.info = NewtonUpdateInfo(residual_norm=kkt0, iterations=len(self.history), step_size=alpha,
                                     line_search_failed=failed, components=comps0)
        self.u = self._torque_of_trial()
        if self.u is None:
            self.u = self.control(q, v)
        return self.u

    def _torque_of_trial(self):
        """(33) from the last line-search evaluation when it was the accepted iterate at a full step: the
        step satisfies the linearised initial condition, dx_0 = x̂ ⊖ x_0, so that its node 0 is
        x_0 ⊕ (x̂ ⊖ x_0) = x̂ to rounding and u_0 = ID(x̂, a_0, f_0) was computed there (checked by
        tests/solver/test_newton.py). Else None."""
        tv = self._trial_values
        self._trial_values = None
        if tv is None or tv[4] != 1.0 or tv[0] is not self.X or tv[1] is not self.A or tv[2] is not self.F:
            return None
        return tv[3][0].copy()

    def kkt_after_update(self) -> dict:
        """The KKT error's blocks at the solution the last update left (at its t and x̂): the optimality
        of what the controller applies. ``info.residual_norm`` is the error *before* the update's
        iterations (after the shift, at the new x̂), as C/GMRES reports |F| before its update.
        Costs one linearization: a diagnostic, call it outside timed loops."""
        if self.n_updates == 0:
            raise ValueError("no update yet")
        q, v = self._xhat
        _b, _st, comps = self._linearize_kkt(self.t, self.X, self.A, self.F, q, v)
        return comps

    def contact_error(self, q) -> np.ndarray:
        """The original contact constraint psi(q) (10) at a configuration: (n_f,), world-aligned."""
        if self.stages.p_ref is None:
            raise ValueError("the contact targets are not fixed yet (init fixes them)")
        pl = contact_placements(self.robot, self.problem.contacts, np.asarray(q, dtype=float))
        return np.concatenate([M.translation - p for M, p in zip(pl, self.stages.p_ref)])

    def _timing_fext(self, f):
        """The fext of the timing loops: on each contact joint the force f[:3] (ones without f), else zero."""
        fext = zero_fext(self.model)
        f3 = np.asarray(f, dtype=float)[:3] if f is not None else np.ones(3)
        for c in self.problem.contacts:
            fext[c.joint_id] = pin.Force(np.r_[f3, np.zeros(3)])
        return fext

    def stage_call_time(self, q, v, a, f=None, repeats: int = 200) -> float:
        """Median time (s) of the Pinocchio calls one stage of :meth:`linearize` makes, at (q, v, a, f).

        The floor of issue 6 is N times this. The calls: with contacts
        ``computeRNEADerivatives`` with fext and one K-th of the ``forwardKinematics`` on the horizon
        model of K copies that gives the placements of K stages (``forwardKinematics`` per stage on the
        numpy fallback path), else ``computeRNEADerivatives``; on a Lie group ``dIntegrate`` and
        ``dDifference`` of the dynamics (32), one N-th of the ``integrate`` and ``difference`` that
        the linearisation makes for all stages at once on the horizon model of N
        copies, and, per configuration cost term, ``tangentMap`` or ``dDifference``.
        The line search's evaluations and the compiled algebra are what the floor
        leaves out.
        """
        m, d = self.model, self.robot.create_data()
        q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
        fext = self._timing_fext(f)
        dv = 0.01 * v
        q1 = pin.integrate(m, q, dv)
        ref = pin.neutral(m)
        lie = self.lie
        nterms = len(self._lie_terms)
        coords = [tm.mode == "coordinates" for tm in self._lie_terms]
        contacts = bool(self.nf)
        lin = self.stages.lin if contacts else None

        def stage():
            if contacts:
                if lin is None:
                    pin.forwardKinematics(m, d, q)
                pin.computeRNEADerivatives(m, d, q, v, a, fext)
            else:
                pin.computeRNEADerivatives(m, d, q, v, a)
            if lie:
                pin.dIntegrate(m, q, dv)
                pin.dDifference(m, q1, q, pin.ARG1)
                for j in range(nterms):
                    if coords[j]:
                        pin.tangentMap(m, q)
                    else:
                        pin.dDifference(m, ref, q, pin.ARG1)

        t = median_call_time(stage, repeats) + self._placement_call_time(q, repeats)
        if lie:
            N = self.N
            big = self._big_model(N)
            Qb, dVb, Q1b = np.tile(q, N), np.tile(dv, N), np.tile(q1, N)

            def horizon():
                pin.difference(big, Q1b, pin.integrate(big, Qb, dVb))

            t += median_call_time(horizon, repeats) / N
        return t

    def _placement_call_time(self, q, repeats: int) -> float:
        """One K-th of the time of ``forwardKinematics`` on the compiled contact path's horizon model of K
        copies (the placements of K stages), at q; 0 without it (no contacts, or the numpy fallback)."""
        lin = self.stages.lin if self.nf else None
        if lin is None:
            return 0.0
        if getattr(self, "_timing_big_data", None) is None:
            self._timing_big_data = lin.big.createData()
        Qb, bd = np.tile(q, lin.K), self._timing_big_data
        return median_call_time(lambda: pin.forwardKinematics(lin.big, bd, Qb), repeats) / lin.K

    def line_search_call_time(self, q, v, a, f=None, repeats: int = 200) -> float:
        """Median time (s) per stage of the Pinocchio calls of one line-search trial at (q, v, a, f).

        Not part of issue 6's floor (:meth:`stage_call_time`); reported beside it, because
        every iteration evaluates at least one trial point: with contacts ``rnea`` with fext and the
        placements (as in :meth:`stage_call_time`), else the share of one stage of ``rnea`` on
        the horizon model of the values' chunk; on a Lie group one N-th of the retraction's
        ``integrate`` and of the defects' ``integrate`` and ``difference`` on the horizon model.
        """
        m, d = self.model, self.robot.create_data()
        q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
        N = self.N
        if self.nf:
            fext = self._timing_fext(f)

            if self.stages.lin is None:
                def stage():
                    pin.forwardKinematics(m, d, q)
                    pin.rnea(m, d, q, v, a, fext)
            else:
                def stage():
                    pin.rnea(m, d, q, v, a, fext)

            t = median_call_time(stage, repeats) + self._placement_call_time(q, repeats)
        else:
            st = self.stages
            K = st._K
            Qb, Vb, Ab = np.tile(q, K), np.tile(v, K), np.tile(a, K)
            t = median_call_time(lambda: pin.rnea(st._big, st._big_data, Qb, Vb, Ab), repeats) / K
        if self.lie:
            big, big1 = self._big_model(N), self._big_model(N + 1)
            dv = 0.01 * v
            Qb, dVb, Q1 = np.tile(q, N), np.tile(dv, N), np.tile(q, N + 1)
            dV1 = np.tile(dv, N + 1)

            def horizon():
                pin.integrate(big1, Q1, dV1)
                pin.difference(big, Qb, pin.integrate(big, Qb, dVb))

            t += median_call_time(horizon, repeats) / N
        return t

    def control(self, q, v) -> np.ndarray:
        """(33): u = ID(q, v, a_0, f_0) at the measured state."""
        return self.stages.control(np.asarray(q, dtype=float), np.asarray(v, dtype=float), self.A[0],
                                   self.F[0] if self.nf else None)
