"""A Newton-type solver with a Riccati recursion on the inverse-dynamics FHOCP.

Same discretised problem as :class:`~idmpc.formulation.InverseDynamicsFormulation`
(fixed-base vector-space robots without contacts or general constraints), but
solved by multiple shooting and sequential quadratic programming:

* decision variables: the states x_i = (q_i, v_i), i = 0..N (infeasible iterates
  are allowed) and the accelerations a_i, i = 0..N-1; u_i = ID(q_i, v_i, a_i) (19);
* equality constraints: x_0 = x̂ (the measured state), the dynamics (31)-(32)
  q_{i+1} = q_i + dtau v_i, v_{i+1} = v_i + dtau a_i (linear), and the passive
  torque S̄ᵀ ID(q_i, v_i, a_i) = 0 (21) at every stage;
* cost: sum_i L(t_i, q_i, v_i, a_i, u_i) dtau + phi(q_N, v_N) (15).

One iteration (:meth:`NewtonRiccati.linearize`, :func:`condense_passive`,
:func:`riccati_step`, the line search):

1. **Linearise** once with Pinocchio's analytical RNEA derivatives for the whole
   horizon (:class:`~idmpc.formulation.stage_dynamics.RNEADerivativesStack`):
   J_u,i = [dID/dq, dID/dv, M]. The cost is a sum of weighted squares of the
   residuals q - q_ref, v - v_ref, a - a_ref and u - u_ref, so the **Gauss-Newton**
   Hessian of stage i in z_i = (q_i, v_i, a_i) is
   ``H_i = blkdiag(W_q, W_v, W_a) + J_u,iᵀ W_u J_u,i`` (times dtau) and its gradient
   ``g_i = (W_q r_q, W_v r_v, W_a r_a) + J_u,iᵀ W_u r_u``; the curvature of ID and
   of the passive-torque constraint is neglected (it vanishes at zero residual
   and multipliers; Gauss-Newton converges linearly to the same KKT point).
2. **Condense** each stage (:func:`condense_passive`): the np rows
   C_x dx + C_a da + c = 0 of the linearised passive torque, with C_a = S̄ᵀ M of full
   row rank, are eliminated by the null space of C_a: da = K_c dx + k_c + Z w,
   with a QR factorisation of C_aᵀ per stage (batched). The stage then is an
   unconstrained LQ stage in (dx, w), w of size nv - np. A barrier term for
   inequality constraints would be added to the stage's H_i and g_i (in
   (q, v, a), or through J_u for torque limits) *before* this condensation.
3. **Riccati** (:func:`riccati_step`): backward recursion of the value function
   (P_i, p_i) and the feedback w = K_i dx + k_i, then a forward rollout of the
   step from dx_0 = x̂ - x_0. The multipliers of the QP are recovered as
   lambda_i = P_i dx_i + p_i (dynamics and initial state) and nu_i (passive
   torque, by least squares on the stationarity in a_i). The a-blocks are scaled
   by 1/dtau, so the recursion stays defined at dtau = 0 (T(0) = 0 when alpha is set).
4. **Line search**: backtracking (Armijo) on the l1 merit function
   ``phi_rho(z) = J(z) + rho (|x̂ - x_0|_1 + sum_i |x_{i+1} - f(x_i, a_i)|_1 + sum_i |S̄ᵀ u_i|_1)``,
   ``rho = max(rho_prev, rho_factor * |(lambda, nu)|_inf + rho_min)`` from the QP
   multipliers (rho never decreases within one solve or update). Its directional
   derivative along the SQP step is D = ∇Jᵀdz - rho |h|_1 < 0; a step is accepted
   only if the merit change (computed as a difference, exact for the quadratic
   terms: sum Δxᵀ ∇J(midpoint)) is <= armijo * alpha * D < 0. If no step length
   passes, nothing is accepted: the merit never increases.

The KKT error reported (``info.residual_norm``, the stopping test) is the norm of
[the stationarity in a_i divided by dtau, the dynamics and initial-state defects,
the passive torques], with the least-squares multipliers of the current primal
point (the costates by the backward recursion, as the ID formulation's F builds
them): it is a function of the iterate alone, and at a feasible point it is the
ID formulation's residual (28), (21) minimised over nu.

The real-time iteration (:meth:`NewtonRiccati.update`) warm-starts by shifting
the previous solution: node j of the new horizon takes the previous trajectory at
the fractional stage index j + Δt/dtau (Δt the time since the previous update,
dtau the new stage length), linearly interpolated, the last state and
acceleration held beyond the end. With a fixed horizon length this is the time
shift of the trajectory; with a growing T(t) the nodes keep their indices (the
trajectory stretches with the horizon). The shifted x_0 is generally not x̂: the
Newton step embeds the new measurement (initial-value embedding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from ..formulation.stage_dynamics import RNEADerivativesStack, horizon_model
from ..problem import Problem
from ..problem.costs import FusedQuadratic
from .cgmres import SolverDivergedError, SolveResult

__all__ = [
    "Condensed",
    "IterationRecord",
    "KKTBlocks",
    "NewtonRiccati",
    "NewtonSettings",
    "NewtonUpdateInfo",
    "RiccatiStep",
    "condense_passive",
    "riccati_step",
]


@dataclass(frozen=True)
class NewtonSettings:
    """Settings of :class:`NewtonRiccati`, validated on construction.

    max_iter_per_update: SQP iterations per sampling period (1: real-time iteration).
    tol / max_iter: stopping test and iteration limit of :meth:`NewtonRiccati.solve`
    (and :meth:`NewtonRiccati.init`). armijo: sufficient-decrease constant of the
    line search; backtrack: step-length factor; max_backtracks: step halvings before
    the line search gives up. rho_factor, rho_min: the merit's penalty
    rho >= rho_factor |multipliers|_inf + rho_min. hessian: only "gauss-newton".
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
        def bad(name, why):
            raise ValueError(f"Newton settings: {name} {why}, got {getattr(self, name)!r}")

        def is_int(x):
            return not isinstance(x, bool) and isinstance(x, (int, np.integer))

        if not is_int(self.max_iter_per_update) or self.max_iter_per_update < 1:
            bad("max_iter_per_update", "must be an integer >= 1")
        if not is_int(self.max_iter) or self.max_iter < 0:
            bad("max_iter", "must be an integer >= 0")
        if not is_int(self.max_backtracks) or self.max_backtracks < 1:
            bad("max_backtracks", "must be an integer >= 1")
        for name in ("tol", "sampling_period", "max_kkt", "rho_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
                bad(name, "must be a positive number")
        if not (0.0 < self.armijo < 0.5):
            bad("armijo", "must be in (0, 0.5)")
        if not (0.0 < self.backtrack < 1.0):
            bad("backtrack", "must be in (0, 1)")
        if not (math.isfinite(self.rho_factor) and self.rho_factor > 1.0):
            bad("rho_factor", "must be > 1")
        if self.hessian != "gauss-newton":
            bad("hessian", "must be 'gauss-newton' (the only Hessian implemented)")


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
    """One SQP iteration: KKT error before it, the merit before and after the step (same rho)."""

    kkt: float
    merit: float
    merit_new: float
    rho: float
    step_size: float
    accepted: bool


@dataclass
class KKTBlocks:
    """The linearisation at an iterate. Stage variables z_i = (q_i, v_i, a_i).

    ``H``, ``g``: Gauss-Newton Hessian and gradient of L *per unit time* (the
    stage cost is dtau L); ``HT``, ``gT``: those of phi in x_N. ``Cx``, ``Ca``, ``c``:
    the passive torque S̄ᵀ u_i and its Jacobians. ``d0 = x̂ - x_0`` and
    ``d[i] = A x_i + B a_i - x_{i+1}``: the defects. ``Ju = [dID/dq, dID/dv, M]``.
    """

    t: float
    dtau: float
    H: np.ndarray  # (N, 3nv, 3nv)
    g: np.ndarray  # (N, 3nv)
    HT: np.ndarray  # (2nv, 2nv)
    gT: np.ndarray  # (2nv,)
    Cx: np.ndarray  # (N, np, 2nv)
    Ca: np.ndarray  # (N, np, nv)
    c: np.ndarray  # (N, np)
    d0: np.ndarray  # (2nv,)
    d: np.ndarray  # (N, 2nv)
    Ju: np.ndarray  # (N, nv, 3nv)
    u: np.ndarray  # (N, nv)
    cost: float

    @property
    def A(self) -> np.ndarray:
        n = self.Ca.shape[2]
        A = np.eye(2 * n)
        A[:n, n:] = self.dtau * np.eye(n)
        return A

    @property
    def B(self) -> np.ndarray:
        n = self.Ca.shape[2]
        B = np.zeros((2 * n, n))
        B[n:] = self.dtau * np.eye(n)
        return B


@dataclass
class Condensed:
    """A stage after eliminating its passive-torque rows: a = Kc x + kc + Z w.

    ``Hc``, ``gc``: the stage's Hessian and gradient (per unit time) in (x, w);
    ``Pnu = -(C_a C_aᵀ)^{-1} C_a``, so that nu/dtau = Pnu e for a stationarity e in a.
    """

    Z: np.ndarray  # (N, nv, nw)
    Kc: np.ndarray  # (N, nv, 2nv)
    kc: np.ndarray  # (N, nv)
    Hc: np.ndarray  # (N, 2nv + nw, 2nv + nw)
    gc: np.ndarray  # (N, 2nv + nw)
    Pnu: np.ndarray  # (N, np, nv)


@dataclass
class RiccatiStep:
    """The SQP step and the QP multipliers: lam[i] of x_i's constraint (lam[0]: x_0 = x̂), nu[i] of S̄ᵀu_i."""

    dX: np.ndarray  # (N+1, 2nv)
    dA: np.ndarray  # (N, nv)
    lam: np.ndarray  # (N+1, 2nv)
    nu: np.ndarray  # (N, np)
    K: np.ndarray = field(repr=False, default=None)  # (N, nw, 2nv) feedback gains
    k: np.ndarray = field(repr=False, default=None)  # (N, nw)


def condense_passive(H: np.ndarray, g: np.ndarray, Cx: np.ndarray, Ca: np.ndarray, c: np.ndarray) -> Condensed:
    """Eliminate the stage-wise constraint C_x x + C_a a + c = 0 (C_a full row rank) by its null space.

    With the QR factorisation C_aᵀ = [Q1 Z] [R; 0] (batched over the stages),
    C_a⁺ = Q1 R^{-T}, a = -C_a⁺ (C_x x + c) + Z w. A barrier for inequality
    constraints is to be added to H and g before calling this.
    """
    N, npass, nv = Ca.shape
    nx = 2 * nv
    if npass:
        Qf, Rf = np.linalg.qr(np.swapaxes(Ca, 1, 2), mode="complete")
        Q1, Z = Qf[:, :, :npass], Qf[:, :, npass:]
        Rt = np.swapaxes(Rf[:, :npass, :], 1, 2)  # R^T, lower triangular
        rhs = np.concatenate([Cx, c[:, :, None]], axis=2)
        sol = np.linalg.solve(Rt, rhs)  # R^{-T} [C_x, c]
        Kkc = -np.matmul(Q1, sol)
        Kc, kc = Kkc[:, :, :nx], Kkc[:, :, nx]
        Pnu = -np.linalg.solve(Rf[:, :npass, :], np.swapaxes(Q1, 1, 2))
    else:
        Z = np.broadcast_to(np.eye(nv), (N, nv, nv))
        Kc, kc = np.zeros((N, nv, nx)), np.zeros((N, nv))
        Pnu = np.zeros((N, 0, nv))
    nw = Z.shape[2]
    T = np.zeros((N, nx + nv, nx + nw))
    T[:, :nx, :nx] = np.eye(nx)
    T[:, nx:, :nx] = Kc
    T[:, nx:, nx:] = Z
    Tt = np.swapaxes(T, 1, 2)
    Hc = np.matmul(Tt, np.matmul(H, T))
    go = g + np.matmul(H[:, :, nx:], kc[:, :, None])[:, :, 0]
    gc = np.matmul(Tt, go[:, :, None])[:, :, 0]
    return Condensed(Z=np.ascontiguousarray(Z), Kc=Kc, kc=kc, Hc=Hc, gc=gc, Pnu=Pnu)


def riccati_step(b: KKTBlocks, cd: Condensed) -> RiccatiStep:
    """Backward Riccati recursion and forward rollout of the SQP step of the condensed LQ problem.

    Scaled by 1/dtau in the w-blocks: Qww/dtau = H_ww + dtau (B̃Z)ᵀ P (B̃Z), with
    B = dtau B̃, B̃ = [0; I], so that the recursion is defined at dtau = 0.
    """
    N, nv = b.u.shape
    nx = 2 * nv
    dt = b.dtau
    nw = cd.Z.shape[2]
    A = b.A
    Ap = np.broadcast_to(A, (N, nx, nx)).copy()
    Ap[:, nv:, :] += dt * cd.Kc  # A' = A + B Kc
    BZ = np.zeros((N, nx, nw))
    BZ[:, nv:, :] = cd.Z  # B̃ Z
    dp = b.d.copy()
    dp[:, nv:] += dt * cd.kc  # d' = d + B kc
    Hxx, Hwx, Hww = cd.Hc[:, :nx, :nx], cd.Hc[:, nx:, :nx], cd.Hc[:, nx:, nx:]
    gx, gw = cd.gc[:, :nx], cd.gc[:, nx:]
    Apt = np.swapaxes(Ap, 1, 2)
    BZt = np.swapaxes(BZ, 1, 2)
    Ps = np.empty((N + 1, nx, nx))
    ps = np.empty((N + 1, nx))
    K = np.empty((N, nw, nx))
    k = np.empty((N, nw))
    P, p = b.HT.copy(), b.gT.copy()
    Ps[N], ps[N] = P, p
    solve = np.linalg.solve
    for i in range(N - 1, -1, -1):
        PA = P @ Ap[i]
        s = P @ dp[i] + p
        BtP = BZt[i] @ P
        Qxx = dt * Hxx[i] + Apt[i] @ PA
        Qwx = Hwx[i] + BtP @ Ap[i]
        Qww = Hww[i] + dt * (BtP @ BZ[i])
        qx = dt * gx[i] + Apt[i] @ s
        qw = gw[i] + BZt[i] @ s
        sol = solve(Qww, np.column_stack([Qwx, qw]))
        K[i], k[i] = -sol[:, :nx], -sol[:, nx]
        QwxT = Qwx.T
        P = Qxx + dt * (QwxT @ K[i])
        P = 0.5 * (P + P.T)
        p = qx + dt * (QwxT @ k[i])
        Ps[i], ps[i] = P, p
    dX = np.empty((N + 1, nx))
    W = np.empty((N, nw))
    dX[0] = b.d0
    for i in range(N):
        W[i] = K[i] @ dX[i] + k[i]
        dX[i + 1] = Ap[i] @ dX[i] + dt * (BZ[i] @ W[i]) + dp[i]
    dA = (np.matmul(cd.Kc, dX[:N, :, None])[:, :, 0] + cd.kc + np.matmul(cd.Z, W[:, :, None])[:, :, 0])
    lam = np.matmul(Ps, dX[:, :, None])[:, :, 0] + ps
    # nu from the stationarity in a_i: dt (H_a dz + g_a + B̃ᵀ lam_{i+1}) + C_aᵀ nu = 0
    dZ = np.concatenate([dX[:N], dA], axis=1)
    e = np.matmul(b.H[:, nx:, :], dZ[:, :, None])[:, :, 0] + b.g[:, nx:] + lam[1:, nv:]
    nu = dt * np.matmul(cd.Pnu, e[:, :, None])[:, :, 0]
    return RiccatiStep(dX=dX, dA=dA, lam=lam, nu=nu, K=K, k=k)


def kkt_residual(b: KKTBlocks, cd: Condensed) -> tuple[np.ndarray, dict]:
    """The KKT residual with least-squares multipliers of the current iterate (see the module docstring).

    Returns the stacked vector [stationarity in a / dtau, d0, defects, passive torques]
    and the norms of its blocks.
    """
    N, nv = b.u.shape
    dt = b.dtau
    g = b.g
    lam_q, lam_v = b.gT[:nv].copy(), b.gT[nv:].copy()
    E = np.empty((N, nv))
    CxT = np.swapaxes(b.Cx, 1, 2)
    for i in range(N - 1, -1, -1):
        e = g[i, 2 * nv:] + lam_v
        E[i] = e
        nut = cd.Pnu[i] @ e
        hx = g[i, :2 * nv] + CxT[i] @ nut
        lam_v = dt * (hx[nv:] + lam_q) + lam_v
        lam_q = dt * hx[:nv] + lam_q
    # stationarity residual: the part of e not absorbed by C_aᵀ nu, Z Zᵀ e
    Zt_e = np.matmul(np.swapaxes(cd.Z, 1, 2), E[:, :, None])
    Ra = np.matmul(cd.Z, Zt_e)[:, :, 0]
    r = np.concatenate([Ra.ravel(), b.d0, b.d.ravel(), b.c.ravel()])
    comps = {"total": float(np.linalg.norm(r)), "stationarity": float(np.linalg.norm(Ra)),
             "dynamics": float(np.sqrt(b.d0 @ b.d0 + np.sum(b.d * b.d))),
             "passive_torque": float(np.linalg.norm(b.c))}
    return r, comps


class NewtonRiccati:
    """Gauss-Newton SQP with a Riccati recursion on the ID FHOCP (see the module docstring).

    The solution is kept as ``X`` (N+1, 2nv) = states (q_i, v_i) and ``A`` (N, nv)
    = accelerations; ``SolveResult.U`` packs them as ``concatenate([X.ravel(), A.ravel()])``
    (:meth:`unpack`). ``history``: the :class:`IterationRecord` of the last
    solve or update.
    """

    def __init__(self, problem: Problem, settings: NewtonSettings | None = None, **kwargs):
        if settings is None:
            settings = NewtonSettings(**kwargs)
        elif kwargs:
            raise TypeError("pass either settings or keyword settings, not both")
        if not isinstance(problem, Problem):
            raise TypeError("problem must be an idmpc Problem")
        r = problem.robot
        if not r.is_vector_space:
            raise NotImplementedError("NewtonRiccati: floating-base (Lie-group) robots are not supported yet")
        if problem.contacts:
            raise NotImplementedError("NewtonRiccati: contacts are not supported yet")
        if problem.constraints:
            raise NotImplementedError("NewtonRiccati: general equality constraints C are not supported yet")
        self.problem, self.settings, self.robot = problem, settings, r
        self.N, self.nv = N, nv = problem.horizon.N, r.nv
        self.passive = r.passive_dofs
        self.np_ = r.n_passive
        model = r.model
        self.dyn = RNEADerivativesStack(model, N)
        self._big = horizon_model(model, N)
        self._big_data = self._big.createData()
        self._data = r.create_data()
        self._fused = {}
        for var in ("q", "v", "a", "u"):
            terms = [tm for tm in problem.stage_cost if tm.variable == var]
            if terms:
                self._fused[var] = FusedQuadratic(terms)
        self._fused_T = {}
        for var in ("q", "v"):
            terms = [tm for tm in problem.terminal_cost if tm.variable == var]
            if terms:
                self._fused_T[var] = FusedQuadratic(terms)
        zero = np.zeros((nv, nv))
        W = {var: (self._fused[var].W if var in self._fused else zero) for var in ("q", "v", "a", "u")}
        self._Hdiag = np.zeros((3 * nv, 3 * nv))
        for j, var in enumerate(("q", "v", "a")):
            self._Hdiag[j * nv:(j + 1) * nv, j * nv:(j + 1) * nv] = W[var]
        self._Wu = W["u"]
        self._HT = np.zeros((2 * nv, 2 * nv))
        for j, var in enumerate(("q", "v")):
            if var in self._fused_T:
                self._HT[j * nv:(j + 1) * nv, j * nv:(j + 1) * nv] = self._fused_T[var].W
        self._mask = np.zeros(nv)
        self._mask[r.actuated_dofs] = 1.0
        self.X = np.zeros((N + 1, 2 * nv))
        self.A = np.zeros((N, nv))
        self.t = 0.0
        self.u = np.zeros(nv)
        self.info: NewtonUpdateInfo | None = None
        self.history: list[IterationRecord] = []
        self.n_updates = 0

    # ------------------------------------------------------------------ packing
    def pack(self, X: np.ndarray, A: np.ndarray) -> np.ndarray:
        return np.concatenate([X.ravel(), A.ravel()])

    def unpack(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 2nv), A (N, nv)) from a packed solution."""
        n = (self.N + 1) * 2 * self.nv
        return U[:n].reshape(self.N + 1, 2 * self.nv), U[n:].reshape(self.N, self.nv)

    # ------------------------------------------------------------------ problem functions
    def _times(self, t: float):
        dtau = self.problem.horizon.length(t) / self.N
        ti = t + dtau * np.arange(self.N + 1)
        c = {k: f.offset(ti[:self.N]) for k, f in self._fused.items()}
        cT = {}
        for k, f in self._fused_T.items():
            o = f.offset(ti[self.N:])
            cT[k] = None if o is None else (o[0] if o.ndim == 2 else o)
        return dtau, c, cT

    def _rnea(self, X: np.ndarray, A: np.ndarray) -> np.ndarray:
        """u_i = ID(q_i, v_i, a_i), i = 0..N-1, in one call on the horizon model."""
        nv, N = self.nv, self.N
        Q = np.ascontiguousarray(X[:N, :nv]).reshape(-1)
        V = np.ascontiguousarray(X[:N, nv:]).reshape(-1)
        return pin.rnea(self._big, self._big_data, Q, V, np.ascontiguousarray(A).reshape(-1)).reshape(N, nv).copy()

    def _defects(self, dtau, X, A, xhat):
        nv = self.nv
        d = np.empty((self.N, 2 * nv))
        d[:, :nv] = X[:-1, :nv] + dtau * X[:-1, nv:] - X[1:, :nv]
        d[:, nv:] = X[:-1, nv:] + dtau * A - X[1:, nv:]
        return xhat - X[0], d

    def _stage_vars(self, X, A, u):
        nv, N = self.nv, self.N
        return {"q": X[:N, :nv], "v": X[:N, nv:], "a": A, "u": u}

    def cost(self, t: float, X: np.ndarray, A: np.ndarray) -> float:
        """J = sum_i L(t_i, q_i, v_i, a_i, ID(q_i, v_i, a_i)) dtau + phi(t_N, q_N, v_N)."""
        dtau = self.problem.horizon.length(t) / self.N
        ti = t + dtau * np.arange(self.N + 1)
        s = self._stage_vars(X, A, self._rnea(X, A))
        J = dtau * sum(float(f.value(s[k], ti[:self.N]).sum()) for k, f in self._fused.items())
        xN = {"q": X[self.N:, :self.nv], "v": X[self.N:, self.nv:]}
        J += sum(float(f.value(xN[k], ti[self.N:]).sum()) for k, f in self._fused_T.items())
        return J

    def constraints(self, t: float, X: np.ndarray, A: np.ndarray, q, v):
        """(x̂ - x_0, defects (N, 2nv), passive torques S̄ᵀ u_i (N, np)) at an iterate."""
        dtau = self.problem.horizon.length(t) / self.N
        d0, d = self._defects(dtau, X, A, np.concatenate([q, v]))
        return d0, d, self._rnea(X, A)[:, self.passive]

    def linearize(self, t: float, X: np.ndarray, A: np.ndarray, q, v) -> KKTBlocks:
        """The Gauss-Newton KKT blocks at the iterate (X, A) for the measured state (q, v)."""
        nv, N = self.nv, self.N
        dtau, c, cT = self._times(t)
        Q = np.ascontiguousarray(X[:N, :nv])
        V = np.ascontiguousarray(X[:N, nv:])
        A = np.ascontiguousarray(A)
        dyn = self.dyn
        dyn.compute(Q, V, A)
        u = np.array(dyn.tau)
        Ju = np.concatenate([dyn.dq, dyn.dv, dyn.M], axis=2)
        s = {"q": Q, "v": V, "a": A, "u": u}
        grads = {k: f.gradient(s[k], c[k]) for k, f in self._fused.items()}
        z = np.zeros((N, nv))
        g = np.concatenate([grads.get("q", z), grads.get("v", z), grads.get("a", z)], axis=1)
        if "u" in grads:
            g += np.matmul(grads["u"][:, None, :], Ju)[:, 0]
        JuT = np.swapaxes(Ju, 1, 2)
        H = self._Hdiag + np.matmul(JuT, np.matmul(self._Wu, Ju))
        xN = {"q": X[N, :nv], "v": X[N, nv:]}
        gT = np.concatenate([self._fused_T[k].gradient(xN[k], cT[k]) if k in self._fused_T else np.zeros(nv)
                             for k in ("q", "v")])
        Cj = Ju[:, self.passive, :]
        d0, d = self._defects(dtau, X, A, np.concatenate([q, v]))
        ti = t + dtau * np.arange(N + 1)
        J = dtau * sum(float(f.value(s[k], ti[:N]).sum()) for k, f in self._fused.items())
        J += sum(float(f.value(np.atleast_2d(xN[k]), ti[N:]).sum()) for k, f in self._fused_T.items())
        return KKTBlocks(t=t, dtau=dtau, H=H, g=g, HT=self._HT.copy(), gT=gT, Cx=Cj[:, :, :2 * nv],
                         Ca=Cj[:, :, 2 * nv:], c=u[:, self.passive].copy(), d0=d0, d=d, Ju=Ju, u=u, cost=J)

    def _merit_change(self, b: KKTBlocks, X, A, Xn, An, un, q, v, rho) -> tuple[float, float]:
        """(phi_rho(new) - phi_rho(old), h1(new)) with the cost change as sum Δxᵀ ∇J(midpoint)."""
        nv, N = self.nv, self.N
        dtau, c, cT = self._times(b.t)
        old = self._stage_vars(X, A, b.u)
        new = self._stage_vars(Xn, An, un)
        dJ = 0.0
        for k, f in self._fused.items():
            dx = new[k] - old[k]
            dJ += dtau * float(np.sum(dx * f.gradient(0.5 * (new[k] + old[k]), c[k])))
        for j, k in enumerate(("q", "v")):
            if k in self._fused_T:
                x0, x1 = X[N, j * nv:(j + 1) * nv], Xn[N, j * nv:(j + 1) * nv]
                dJ += float((x1 - x0) @ self._fused_T[k].gradient(0.5 * (x0 + x1), cT[k]))
        d0, d = self._defects(dtau, Xn, An, np.concatenate([q, v]))
        h1_new = float(np.abs(d0).sum() + np.abs(d).sum() + np.abs(un[:, self.passive]).sum())
        h1_old = float(np.abs(b.d0).sum() + np.abs(b.d).sum() + np.abs(b.c).sum())
        return dJ + rho * (h1_new - h1_old), h1_new

    # ------------------------------------------------------------------ one SQP iteration
    def _iterate(self, b: KKTBlocks, cd: Condensed, kkt: float, X, A, q, v, rho: float):
        """Riccati step + line search. Returns (X, A, rho, record); X, A unchanged if rejected."""
        s = self.settings
        st = riccati_step(b, cd)
        ymax = max(float(np.abs(st.lam).max(initial=0.0)), float(np.abs(st.nu).max(initial=0.0)))
        rho = max(rho, s.rho_factor * ymax + s.rho_min)
        h1 = float(np.abs(b.d0).sum() + np.abs(b.d).sum() + np.abs(b.c).sum())
        merit = b.cost + rho * h1
        N = self.N
        gdz = b.dtau * float(np.sum(b.g * np.concatenate([st.dX[:N], st.dA], axis=1))) + float(b.gT @ st.dX[N])
        D = gdz - rho * h1
        alpha = 1.0
        if D < 0.0 and math.isfinite(D):
            for _ in range(s.max_backtracks):
                Xn, An = X + alpha * st.dX, A + alpha * st.dA
                un = self._rnea(Xn, An)
                dphi, _ = self._merit_change(b, X, A, Xn, An, un, q, v, rho)
                if math.isfinite(dphi) and dphi <= s.armijo * alpha * D:
                    return Xn, An, rho, IterationRecord(kkt, merit, merit + dphi, rho, alpha, True), st
                alpha *= s.backtrack
        return X, A, rho, IterationRecord(kkt, merit, merit, rho, 0.0, False), st

    def _linearize_kkt(self, t, X, A, q, v):
        b = self.linearize(t, X, A, q, v)
        cd = condense_passive(b.H, b.g, b.Cx, b.Ca, b.c)
        _r, comps = kkt_residual(b, cd)
        return b, cd, comps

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
            X, A = self.X.copy(), self.A.copy()
        else:
            U0 = np.asarray(U0, dtype=float)
            if U0.shape != ((self.N + 1) * 2 * self.nv + self.N * self.nv,):
                raise ValueError(f"U0 has shape {U0.shape}; expected the packed (X, A) of this solver")
            X, A = (x.copy() for x in self.unpack(U0))
        self.history = []
        rho = 0.0
        it = 0
        msg = ""
        while True:
            b, cd, comps = self._linearize_kkt(t, X, A, q, v)
            kkt = comps["total"]
            if not math.isfinite(kkt):
                msg = "the KKT error is not finite"
                break
            if kkt <= tol:
                break
            if it >= max_iter:
                break
            X, A, rho, rec, _ = self._iterate(b, cd, kkt, X, A, q, v, rho)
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
        return SolveResult(U=self.pack(X, A), converged=converged, iterations=it, residual_norm=kkt,
                           message=message)

    def init(self, t0: float, q0, v0, U0: np.ndarray | None = None) -> SolveResult:
        """Initial solution at (t0, x0): from U0, or from x_i = x0 and a_i = 0, to settings.tol."""
        q0, v0 = self.robot.check_state(q0, v0)
        if U0 is None:
            self.X[:] = np.concatenate([q0, v0])
            self.A[:] = 0.0
        res = self.solve(t0, q0, v0, U0=U0)
        self.X, self.A = (x.copy() for x in self.unpack(res.U))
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
        idx = np.arange(N + 1) + delta
        self.X = _interp_rows(self.X, np.clip(idx, 0.0, N))
        self.A = _interp_rows(self.A, np.clip(idx[:N], 0.0, N - 1))

    def update(self, t: float, q, v) -> np.ndarray:
        """One sampling period: shift, then ``max_iter_per_update`` SQP iterations at x̂ = (q, v); the torque (33)."""
        s = self.settings
        q, v = self.robot.check_state(q, v)
        self.shift(t)
        X, A = self.X, self.A
        self.history = []
        rho = 0.0
        kkt0 = None
        comps0 = None
        failed = False
        alpha = float("nan")
        it = 0
        for it in range(s.max_iter_per_update):
            b, cd, comps = self._linearize_kkt(t, X, A, q, v)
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
            X, A, rho, rec, _ = self._iterate(b, cd, kkt, X, A, q, v, rho)
            self.history.append(rec)
            if not rec.accepted:
                failed = True
                break
            alpha = rec.step_size
        self.X, self.A = X, A
        self.t = float(t)
        self.n_updates += 1
        self.info = NewtonUpdateInfo(residual_norm=kkt0, iterations=len(self.history), step_size=alpha,
                                     line_search_failed=failed, components=comps0)
        self.u = self.control(q, v)
        return self.u

    def control(self, q, v) -> np.ndarray:
        """(33): u = ID(q, v, a_0) at the measured state."""
        return pin.rnea(self.robot.model, self._data, np.asarray(q, dtype=float), np.asarray(v, dtype=float),
                        np.ascontiguousarray(self.A[0])).copy()


def _interp_rows(Y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows of Y at fractional indices idx (already within [0, len(Y) - 1]), linearly interpolated."""
    lo = np.minimum(np.floor(idx).astype(int), Y.shape[0] - 1)
    hi = np.minimum(lo + 1, Y.shape[0] - 1)
    w = (idx - lo)[:, None]
    return (1.0 - w) * Y[lo] + w * Y[hi]
