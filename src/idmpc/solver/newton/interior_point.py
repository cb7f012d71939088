"""Primal-dual interior-point treatment of the inequality components g <= 0 in :class:`.NewtonRiccati`.

The problem's inequalities (:mod:`idmpc.problem.inequalities`, rows g <= 0) are imposed at the
stages i = 0..N-1 (all components) and at the terminal state x_N (the components of (q, v) alone:
joint position and velocity limits), as in robotoc's Riccati-based interior-point method:

* **slacks and duals**: g(z) + s = 0, s > 0, with duals zeta > 0 (``BarrierState``: (N, m) per stage,
  (m_T,) at x_N). The barrier problem adds -mu sum log s to the cost; a stage's barrier is weighted by
  dtau like its cost (the integral of -mu sum log s over the horizon), so that the stage duals are per
  unit time as the stage's Hessian and gradient are, and its perturbed complementarity is s zeta = mu.
* **the primal-dual step**: Newton on [stationarity; g + s = 0; S zeta = mu] with the linearised rows
  G dz + ds = -(g + s) and zeta ds + s dzeta = mu - s zeta eliminates ds and dzeta per row:
  dzeta = Sigma (g + s + G dz) - zeta + mu/s, Sigma = zeta/s, so that the stage's Gauss-Newton Hessian
  and gradient become

      H + Gᵀ Sigma G,   g_J + Gᵀ (Sigma (g + s) + mu / s)

  **before the equality elimination** (:func:`.kkt.condense`, the compiled :func:`.kernel.sqp_step`):
  the step in (x, w) is the Riccati step of that LQ problem, unchanged otherwise. The compiled step
  takes H by its factors; the term Gᵀ Sigma G enters as m more factor rows sqrt(Sigma) G under Ju's
  with unit weight, exact (it is the same product) and with no change to the kernel: its cost grows
  with the rows (few: two per torque limit, 5 per point contact's pyramid) and nothing else. At x_N the
  term is added to the terminal Hessian HT (dense, (2 nv)²) and gradient. After the Riccati step ds and
  dzeta are recovered row by row from the linearised rows (:meth:`InteriorPoint.recover`).
* **the KKT error** (the stopping test) is the norm of [the stationarity of the Lagrangian with the
  current duals (the kernel's residual with the gradient g_J + Gᵀ zeta), the equality blocks,
  g + s, s zeta - mu].
* **stage 0**: the rows of a component of (q, v) alone are not imposed at stage 0 (x_0 = x̂ is the
  measurement, which no plan can change): their rows of G are zero and their g is taken as -s there.

The line search (:meth:`~.NewtonRiccati._iterate`) works on the merit function

    phi(z, s) = J(z) - mu (dtau sum_i sum_j log s_ij + sum_j log s_Tj) + sum_j rho_j |h_j|
                + dtau sum_ij rho_ij |g_ij + s_ij| + sum_j rho_Tj |g_Tj + s_Tj|,

the penalties of the inequality rows rho >= rho_factor |zeta + dzeta| + rho_min (their QP multipliers),
non-decreasing within a solve or update as the equality rows'. Its directional derivative along the step
adds -mu (dtau sum ds/s + sum ds_T/s_T) and minus the inequality rows' penalty (the step satisfies
their linearisation). **Fraction to boundary**: the primal step length starts from the largest
alpha_p <= 1 with s + alpha_p ds >= (1 - tau) s and backtracks from there, so that a trial point that
makes a slack non-positive is never evaluated nor accepted; the duals take their own step length
alpha_d (the largest with zeta + alpha_d dzeta >= (1 - tau) zeta, not backtracked: separate primal and
dual step lengths as in Ipopt, since the merit does not depend on zeta), then are kept within
[mu / (kappa_Sigma s), kappa_Sigma mu / s] (kappa_Sigma = 1e10, Ipopt's safeguard on Sigma).

Slacks start positive from any (infeasible) point: s = max(-g, s_min), zeta = mu / s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...stage import StageInequalities
from .assembly import interpolate_rows

__all__ = ["BarrierState", "InequalityLinearization", "InequalityStep", "InteriorPoint"]

#: the duals are kept within [mu / (K s), K mu / s] after each step (Ipopt's kappa_Sigma)
_KAPPA_SIGMA = 1e10


@dataclass
class BarrierState:
    """Slacks and duals of the inequality rows and the barrier parameter.

    ``s``, ``z`` (N, m): the stage rows (z per unit time); ``sT``, ``zT`` (m_T,): the terminal rows of x_N.
    """

    s: np.ndarray
    z: np.ndarray
    sT: np.ndarray
    zT: np.ndarray
    mu: float

    def copy(self) -> BarrierState:
        return BarrierState(self.s.copy(), self.z.copy(), self.sT.copy(), self.zT.copy(), float(self.mu))

    @property
    def complementarity(self) -> float:
        """max_j s_j zeta_j over all rows (0 without rows)."""
        out = float(np.max(self.s * self.z)) if self.s.size else 0.0
        return max(out, float(np.max(self.sT * self.zT))) if self.sT.size else out

    @property
    def slack_min(self) -> float:
        return min(float(self.s.min()) if self.s.size else math.inf, float(self.sT.min()) if self.sT.size else math.inf)

    @property
    def dual_min(self) -> float:
        return min(float(self.z.min()) if self.z.size else math.inf, float(self.zT.min()) if self.zT.size else math.inf)


@dataclass
class InequalityLinearization:
    """g (N, m) and G (N, m, nz) at the stages (stage 0's rows of x_0 alone: G zero, see :attr:`mask`),
    gT (m_T,), GT (m_T, nx) at x_N."""

    g: np.ndarray
    G: np.ndarray
    gT: np.ndarray
    GT: np.ndarray


@dataclass
class InequalityStep:
    """The slack and dual steps recovered after the Riccati step, and the barrier's merit terms."""

    ds: np.ndarray
    dz: np.ndarray
    dsT: np.ndarray
    dzT: np.ndarray
    alpha_p: float  # fraction-to-boundary bound on the primal step length
    alpha_d: float  # the duals' step length


class InteriorPoint:
    """The inequality rows of one :class:`.NewtonRiccati` (see the module docstring)."""

    def __init__(self, problem, N: int, settings):
        self.ineq = StageInequalities(problem, N)
        self.settings = settings
        self.N, self.m, self.mT = N, self.ineq.m, self.ineq.m_terminal
        nv = problem.robot.nv
        self.nx = 2 * nv
        # the rows of the state-only components, not imposed at stage 0 (x_0 is the measurement)
        self.mask = np.ones((N, self.m), dtype=bool)
        for g, rows in zip(self.ineq.components, self.ineq.slices):
            if set(g.variables) <= {"q", "v"}:
                self.mask[0, rows] = False
        self._masked = not bool(self.mask.all())
        self._wu_cache = None

    # ------------------------------------------------------------------ evaluation
    def linearize(self, ti, Q, V, A, U, F, Ju, xN) -> InequalityLinearization:
        """g, G at the N stages and at x_N (``ti`` (N + 1,) the stage times and t_N); Ju (N, nv, nz) the
        torque's Jacobian."""
        g, G = self.ineq.linearize(ti[:self.N], Q, V, A, U, F, Ju)
        if self._masked:
            G[~self.mask] = 0.0
        nq = Q.shape[1]
        gT, GT = self.ineq.terminal(float(ti[self.N]), xN[:nq], xN[nq:])
        return InequalityLinearization(g=g, G=G, gT=gT, GT=GT)

    def values(self, ti, Q, V, A, U, F, xN) -> tuple[np.ndarray, np.ndarray]:
        """(g (N, m), gT (m_T,)) at a trial point (``ti`` as :meth:`linearize`'s)."""
        g = self.ineq.values(ti[:self.N], Q, V, A, U, F)
        nq = Q.shape[1]
        gT = self.ineq.terminal(float(ti[self.N]), xN[:nq], xN[nq:])[0] if self.mT else np.zeros(0)
        return g, gT

    def _effective(self, g, s):
        """g with stage 0's unimposed rows replaced by -s (satisfied)."""
        return np.where(self.mask, g, -s) if self._masked else g

    # ------------------------------------------------------------------ slacks
    def start(self, lin: InequalityLinearization, mu: float) -> BarrierState:
        """s = max(-g, s_min), zeta = mu / s (positive from any point)."""
        smin = float(self.settings.slack_min)
        s = np.maximum(-lin.g, smin)
        sT = np.maximum(-lin.gT, smin)
        return BarrierState(s=s, z=mu / s, sT=sT, zT=mu / sT, mu=float(mu))

    # ------------------------------------------------------------------ the step
    def augment(self, b, lin: InequalityLinearization, bs: BarrierState):
        """The condensed stage data of the primal-dual step: (Ju with the rows sqrt(Sigma) G, Wu with unit
        weights on them, the step's gradient, the residual's gradient, HT, the step's gT, the residual's gT)
        and the squared norms (|g + s|², |s zeta - mu|²)."""
        mu = bs.mu
        g = self._effective(lin.g, bs.s)
        sig = bs.z / bs.s
        rp = g + bs.s
        Ju = np.concatenate([b.Ju, np.sqrt(sig)[:, :, None] * lin.G], axis=1)
        nu = b.Wu.shape[0]
        key = id(b.Wu)
        if self._wu_cache is None or self._wu_cache[0] != key:
            W = np.zeros((nu + self.m, nu + self.m))
            W[:nu, :nu] = b.Wu
            W[nu:, nu:] = np.eye(self.m)
            self._wu_cache = (key, b.Wu, W)  # b.Wu kept alive so that its id stays its own
        Wu = self._wu_cache[2]
        g_step = b.g + np.einsum("imz,im->iz", lin.G, sig * rp + mu / bs.s)
        g_res = b.g + np.einsum("imz,im->iz", lin.G, bs.z)
        rc = bs.s * bs.z - mu
        HT, gT_step, gT_res = b.HT, b.gT, b.gT
        rpT = lin.gT + bs.sT
        rcT = bs.sT * bs.zT - mu
        if self.mT:
            sigT = bs.zT / bs.sT
            HT = b.HT + lin.GT.T @ (sigT[:, None] * lin.GT)
            gT_step = b.gT + lin.GT.T @ (sigT * rpT + mu / bs.sT)
            gT_res = b.gT + lin.GT.T @ bs.zT
        sq = (float(np.sum(rp * rp) + np.sum(rpT * rpT)), float(np.sum(rc * rc) + np.sum(rcT * rcT)))
        return (np.ascontiguousarray(Ju), Wu, g_step, g_res, np.ascontiguousarray(HT), gT_step, gT_res), sq

    def recover(self, lin: InequalityLinearization, bs: BarrierState, dX, dW) -> InequalityStep:
        """ds = -(g + s) - G dz, dzeta = (mu - s zeta - zeta ds) / s, row by row; the fraction-to-boundary
        step lengths."""
        N, nx, mu = self.N, self.nx, bs.mu
        g = self._effective(lin.g, bs.s)
        dz_all = np.concatenate([dX[:N], dW], axis=1)
        ds = -(g + bs.s) - np.einsum("imz,iz->im", lin.G, dz_all)
        dz = (mu - bs.s * bs.z - bs.z * ds) / bs.s
        dsT = -(lin.gT + bs.sT) - lin.GT @ dX[N, :nx]
        dzT = (mu - bs.sT * bs.zT - bs.zT * dsT) / bs.sT
        tau = float(self.settings.fraction_to_boundary)
        ap = min(_boundary(bs.s, ds, tau), _boundary(bs.sT, dsT, tau))
        ad = min(_boundary(bs.z, dz, tau), _boundary(bs.zT, dzT, tau))
        return InequalityStep(ds=ds, dz=dz, dsT=dsT, dzT=dzT, alpha_p=ap, alpha_d=ad)

    # ------------------------------------------------------------------ merit terms
    def new_penalties(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((self.N, self.m)), np.zeros(self.mT)

    def update_penalties(self, rho, bs: BarrierState, st: InequalityStep, fac: float, lo: float) -> bool:
        """rho >= fac |zeta + dzeta| + lo in place (the rows' QP multipliers); returns whether one grew."""
        grew = False
        for r, z, dz in ((rho[0], bs.z, st.dz), (rho[1], bs.zT, st.dzT)):
            v = fac * np.abs(z + dz) + lo
            if r.size and bool(np.any(v > r)):
                grew = True
                np.maximum(r, v, out=r)
        return grew

    def barrier(self, s, sT, mu: float, dtau: float) -> float:
        """-mu (dtau sum log s + sum log s_T)."""
        return -mu * (dtau * float(np.sum(np.log(s))) + float(np.sum(np.log(sT))))

    def penalty(self, rho, g, s, gT, sT, dtau: float) -> float:
        """dtau sum rho |g + s| + sum rho_T |g_T + s_T| (stage 0's unimposed rows: zero)."""
        return dtau * float(np.sum(rho[0] * np.abs(self._effective(g, s) + s))) + float(np.sum(rho[1] * np.abs(gT + sT)))

    def directional(self, bs: BarrierState, st: InequalityStep, dtau: float) -> float:
        """The barrier's derivative along the step, -mu (dtau sum ds/s + sum ds_T/s_T)."""
        return -bs.mu * (dtau * float(np.sum(st.ds / bs.s)) + float(np.sum(st.dsT / bs.sT)))

    def advance(self, bs: BarrierState, st: InequalityStep, alpha: float) -> BarrierState:
        """The slacks at the primal step length alpha, the duals at their own (alpha_d), safeguarded."""
        s = bs.s + alpha * st.ds
        sT = bs.sT + alpha * st.dsT
        mu = bs.mu
        z = np.clip(bs.z + st.alpha_d * st.dz, mu / (_KAPPA_SIGMA * s), _KAPPA_SIGMA * mu / s)
        zT = np.clip(bs.zT + st.alpha_d * st.dzT, mu / (_KAPPA_SIGMA * sT), _KAPPA_SIGMA * mu / sT)
        return BarrierState(s=s, z=z, sT=sT, zT=zT, mu=mu)

    # ------------------------------------------------------------------ warm start
    def shift(self, bs: BarrierState, delta: float) -> BarrierState:
        """The slacks and duals at the fractional stage index j + delta (the primal's shift), the last stage's
        held beyond the end; the terminal rows kept. Interpolation keeps them positive."""
        if delta == 0.0:
            return bs
        s, z = np.empty_like(bs.s), np.empty_like(bs.z)
        interpolate_rows(bs.s, delta, self.N - 1, 0, s)
        interpolate_rows(bs.z, delta, self.N - 1, 0, z)
        return BarrierState(s=s, z=z, sT=bs.sT.copy(), zT=bs.zT.copy(), mu=bs.mu)


def _boundary(x: np.ndarray, dx: np.ndarray, tau: float) -> float:
    """The largest alpha in (0, 1] with x + alpha dx >= (1 - tau) x (x > 0)."""
    neg = dx < 0.0
    if not np.any(neg):
        return 1.0
    return float(min(1.0, np.min(-tau * x[neg] / dx[neg])))
