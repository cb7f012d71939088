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
  takes H by its factors, and the term Gᵀ Sigma G enters in the cheapest of three exact forms
  (:func:`_factor_plan`): a torque limit on a row d of Ju that Wu weighs (its G is ±Ju_d) adds its
  Sigma_upper + Sigma_lower to that row's weight (the kernel's per-stage ``wadd``, :func:`_split_plan`);
  a point contact's friction pyramid (1 + facets rows in its 3 force components) is its 3 x 3 block
  Gᵀ Sigma G in the contact's force (the kernel's ``Mb``, which merges it with the force's own weight);
  any other row is a factor row R under Ju's with unit weight, Rᵀ R = Gᵀ Sigma G (one per box-limited
  entry: its upper and lower rows have opposite G), Ju then copied with them. ANYmal with pyramids and
  torque limits: no factor row, Ju not copied. At x_N the
  term is added to the terminal Hessian HT (dense, (2 nv)²) and gradient. After the Riccati step ds and
  dzeta are recovered row by row from the linearised rows (:meth:`InteriorPoint.recover`).
* **the KKT error** (the stopping test) is the norm of [the stationarity of the Lagrangian with the
  current duals (the kernel's residual with the gradient g_J + Gᵀ zeta), the equality blocks,
  g + s, s zeta - mu].
* **the rows the measurement fixes** are not imposed: those of a component of (q, v) alone at stage 0
  (x_0 = x̂) and those of a component of q alone at stage 1 too (q_1 = q_0 ⊕ dtau v_0): no plan can
  change them, and a start outside a joint limit would leave the barrier problem without an interior.
  Their rows of G are zero and their g is taken as -s (satisfied). From a start outside a joint range
  the plan returns inside from stage 2 on when the horizon allows it (a fixed horizon; with T(t) growing
  from 0 the first stages stay at q_0 and the barrier problem has no interior).

The line search (:meth:`~.NewtonRiccati._iterate`) works on the merit function

    phi(z, s) = J(z) - mu (dtau sum_i sum_j log s_ij + sum_j log s_Tj) + sum_j rho_j |h_j|
                + dtau sum_ij rho_ij |g_ij + s_ij| + sum_j rho_Tj |g_Tj + s_Tj|,

the penalties of the inequality rows rho >= rho_factor |zeta + dzeta| + rho_min (their QP multipliers),
non-decreasing within an update, and within a solve at one mu, as the equality rows' (a decrease of mu
changes the merit function: all penalties start again). Its directional derivative along the step
adds -mu (dtau sum ds/s + sum ds_T/s_T) and minus the inequality rows' penalty (the step satisfies
their linearisation). **Fraction to boundary**: the primal step length starts from the largest
alpha_p <= 1 with s + alpha_p ds >= (1 - tau) s and backtracks from there, so that a trial point that
makes a slack non-positive is never evaluated nor accepted; the duals take their own step length
alpha_d (the largest with zeta + alpha_d dzeta >= (1 - tau) zeta, not backtracked: separate primal and
dual step lengths as in Ipopt, since the merit does not depend on zeta), then are kept within
[mu / (kappa_Sigma s), kappa_Sigma mu / s] (kappa_Sigma = 1e10, Ipopt's safeguard on Sigma). The
tiny-step rule (a predicted decrease below the merit's rounding) takes alpha_p, not 1. In the real-time
:meth:`~.NewtonRiccati.update` a full step (alpha_p = 1) keeps the torque (33) of the line search's
evaluation; a shorter one evaluates (33) at x̂ anew.

Slacks start positive from any (infeasible) point: s = max(-g, s_min), zeta = mu / s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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

    def summary(self) -> tuple[float, float, float]:
        """(smallest slack, smallest dual, the complementarity max_j s_j zeta_j) over all rows."""
        a = _extremes(self.s.reshape(-1), self.z.reshape(-1))
        if self.sT.size:
            b = _extremes(self.sT, self.zT)
            a = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]))
        return a

    @property
    def complementarity(self) -> float:
        """max_j s_j zeta_j over all rows (0 without rows)."""
        return self.summary()[2]

    @property
    def slack_min(self) -> float:
        return self.summary()[0]

    @property
    def dual_min(self) -> float:
        return self.summary()[1]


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
    dlog: float = 0.0  # sum over the stage rows of ds / s (the barrier's directional derivative, over -mu dtau)


class InteriorPoint:
    """The inequality rows of one :class:`.NewtonRiccati` (see the module docstring)."""

    def __init__(self, problem, N: int, settings):
        self.ineq = StageInequalities(problem, N)
        self.settings = settings
        self.N, self.m, self.mT = N, self.ineq.m, self.ineq.m_terminal
        nv = problem.robot.nv
        self.nx = 2 * nv
        # the rows that the measurement fixes, not imposed: the state-only components' at stage 0 (x_0 = x̂)
        # and the configuration-only components' at stage 1 too (q_1 = q_0 ⊕ dtau v_0)
        self.mask = np.ones((N, self.m), dtype=bool)
        for g, rows in zip(self.ineq.components, self.ineq.slices):
            if set(g.variables) <= {"q", "v"}:
                self.mask[0, rows] = False
            if set(g.variables) <= {"q"} and N > 1:
                self.mask[1, rows] = False
        self._measured_mask = self.mask.copy()
        self._active_table = None  # the contact table of the last set_contact_sets
        self._masks: dict = {}  # the mask of each contact table met (a gait's tables recur once per cycle)
        # the rows of each contact (:meth:`InequalityConstraint.contact_rows`), not imposed where it is inactive
        rows_of = {c.name: [] for c in problem.contacts}
        for g, sl in zip(self.ineq.components, self.ineq.slices):
            for name, rows in g.contact_rows().items():
                rows_of[name].append(sl.start + rows)
        self._contact_rows = [np.concatenate(r).astype(np.int64) if r else np.zeros(0, dtype=np.int64)
                              for r in rows_of.values()]
        self._masked = not bool(self.mask.all())
        self._wu_cache = None
        self._no_rows = np.zeros(0)
        self._no_terminal = (np.zeros(0), np.zeros((0, self.nx)))
        self._lin_buffers = None
        # whether the unimposed rows keep their zeros in the buffers (constant rows, not rewritten): those of
        # the state-only components (stage 0) and of the per-contact ones (inactive contacts)
        self._masked_constant = all(const is not None and const[1] is None
                                    for g, const in zip(self.ineq.components, self.ineq._constant)
                                    if set(g.variables) <= {"q", "v"} or g.contact_rows())
        self._terminal_names = [f"{g.name}: {r}" for g in self.ineq.state_components for r in g.row_names]
        self._plan = _factor_plan(self.ineq, nv)
        self._support = _row_support(self.ineq, nv)

    def set_contact_sets(self, active: np.ndarray) -> None:
        """Each stage's active contacts ((N, n_contacts) boolean): the rows of a contact inactive at a stage
        (its friction cone, whose force is held at zero there) are not imposed there, as the rows the
        measurement fixes. A change of the table re-forms the Jacobian buffers (their constant rows are
        written once per table; the table of the previous call gives its mask back at once, and a table met
        before its mask from a cache: a gait's tables recur once per cycle)."""
        prev = self._active_table
        if prev is not None and np.array_equal(prev, active):
            return
        self._active_table = np.array(active, dtype=bool)
        key = self._active_table.tobytes()
        mask = self._masks.get(key)
        if mask is None:
            mask = self._measured_mask.copy()
            for c, rows in enumerate(self._contact_rows):
                if rows.size:
                    off = np.flatnonzero(~active[:, c])
                    mask[off[:, None], rows[None, :]] = False
            if len(self._masks) >= 64:
                self._masks.clear()
            self._masks[key] = mask
        if np.array_equal(mask, self.mask):
            return
        self.mask = mask
        self._masked = not bool(mask.all())
        self._lin_buffers = None

    # ------------------------------------------------------------------ evaluation
    def linearize(self, ti, Q, V, A, U, F, Ju, xN) -> InequalityLinearization:
        """g, G at the N stages and at x_N (``ti`` (N + 1,) the stage times and t_N); Ju (N, nv, nz) the
        torque's Jacobian."""
        # into buffers kept from one linearisation to the next (the solver keeps one linearisation at a time):
        # the constant rows are written once, and stage 0's unimposed rows zeroed once
        first = self._lin_buffers is None
        g, G = self.ineq.linearize(ti[:self.N], Q, V, A, U, F, Ju, out=self._lin_buffers)
        self._lin_buffers = (g, G)
        if self._masked and (first or not self._masked_constant):
            G[~self.mask] = 0.0
        nq = Q.shape[1]
        gT, GT = self.ineq.terminal(float(ti[self.N]), xN[:nq], xN[nq:]) if self.mT else self._no_terminal
        return InequalityLinearization(g=g, G=G, gT=gT, GT=GT)

    def values(self, ti, Q, V, A, U, F, xN) -> tuple[np.ndarray, np.ndarray]:
        """(g (N, m), gT (m_T,)) at a trial point (``ti`` as :meth:`linearize`'s)."""
        g = self.ineq.values(ti[:self.N], Q, V, A, U, F)
        nq = Q.shape[1]
        gT = self.ineq.terminal(float(ti[self.N]), xN[:nq], xN[nq:])[0] if self.mT else self._no_rows
        return g, gT

    def _effective(self, g, s):
        """g with stage 0's unimposed rows replaced by -s (satisfied)."""
        return np.where(self.mask, g, -s) if self._masked else g

    def violated(self, t: float, q, v) -> list[str]:
        """The rows of the state-only components that a state violates, as 'name (by amount)'."""
        if not self.mT:
            return []
        gT = self.ineq.terminal(float(t), np.asarray(q, dtype=float), np.asarray(v, dtype=float))[0]
        return [f"{self._terminal_names[k]} (by {gT[k]:.3g})" for k in np.flatnonzero(gT > 0)]

    # ------------------------------------------------------------------ slacks
    def start(self, lin: InequalityLinearization, mu: float) -> BarrierState:
        """s = max(-g, s_min), zeta = mu / s (positive from any point)."""
        smin = float(self.settings.slack_min)
        s = np.maximum(-lin.g, smin)
        sT = np.maximum(-lin.gT, smin)
        return BarrierState(s=s, z=mu / s, sT=sT, zT=mu / sT, mu=float(mu))

    # ------------------------------------------------------------------ the step
    def augment(self, b, lin: InequalityLinearization, bs: BarrierState):
        """The condensed stage data of the primal-dual step: (Ju, with the factor rows sqrt(Sigma) G under it
        if any (else Ju itself), Wu with unit weights on them, the per-stage additions ``wadd`` to its
        rows' weights (the torque limits' Sigma), the friction cones' 3 x 3 blocks ``Mb`` in w and their
        columns ``bcols`` (:func:`.kernel.sqp_step`), the step's gradient g_J + Gᵀ (Sigma (g + s) + mu/s),
        the residual's gradient g_J + Gᵀ zeta, HT + G_Tᵀ Sigma_T G_T, the step's gT, the residual's gT) and
        the squared norms (|g + s|², |s zeta - mu|²). The stage part in one compiled call
        (:func:`_stage_terms`) into buffers kept between calls (read them before the next call)."""
        mu = bs.mu
        N, nu, nz = b.Ju.shape
        key = (id(b.Wu), nu, nz, id(b.u_con))
        if self._wu_cache is None or self._wu_cache[0] != key:
            plan = _split_plan(self._plan, b.Wu, b.u_con)
            nfac = plan[-1]
            W = b.Wu
            if nfac:
                W = np.zeros((nu + nfac, nu + nfac))
                W[:nu, :nu] = b.Wu
                W[nu:, nu:] = np.eye(nfac)
            grows, gcols = plan[-3], plan[-2]
            wadd = np.zeros((N if len(plan[2]) else 0, nu + nfac))
            # b.Wu and b.u_con kept alive so that their ids stay their own; the buffers of the augmented data
            self._wu_cache = (key, (b.Wu, b.u_con), W, np.empty((N, nu + nfac, nz)) if nfac else None, wadd,
                              np.zeros((N, len(grows), 3, 3)), np.ascontiguousarray(gcols - self.nx),
                              np.empty((N, nz)), np.empty((N, nz)), plan[:-1])
        _, _, Wu, Ju, wadd, Mb, bcols, g_step, g_res, plan = self._wu_cache
        if Ju is None:  # no factor rows: Ju as it is
            Ju = b.Ju
        rp2, rc2 = _stage_terms(b.Ju, lin.G, lin.g, bs.s, bs.z, self.mask, float(mu), b.g, *plan,
                                *self._support, Ju, wadd, Mb, g_step, g_res)
        HT, gT_step, gT_res = b.HT, b.gT, b.gT
        if self.mT:
            rpT = lin.gT + bs.sT
            rcT = bs.sT * bs.zT - mu
            sigT = bs.zT / bs.sT
            HT = np.ascontiguousarray(b.HT + lin.GT.T @ (sigT[:, None] * lin.GT))
            gT_step = b.gT + lin.GT.T @ (sigT * rpT + mu / bs.sT)
            gT_res = b.gT + lin.GT.T @ bs.zT
            rp2 += float(rpT @ rpT)
            rc2 += float(rcT @ rcT)
        return (Ju, Wu, wadd, Mb, bcols, g_step, g_res, HT, gT_step, gT_res), (rp2, rc2)

    def recover(self, lin: InequalityLinearization, bs: BarrierState, dX, dW) -> InequalityStep:
        """ds = -(g + s) - G dz, dzeta = (mu - s zeta - zeta ds) / s, row by row; the fraction-to-boundary
        step lengths (compiled for the stages, :func:`_stage_step`)."""
        N, nx, mu = self.N, self.nx, bs.mu
        tau = float(self.settings.fraction_to_boundary)
        ds, dz = np.empty((N, self.m)), np.empty((N, self.m))
        ap, ad, dlog = _stage_step(lin.G, lin.g, bs.s, bs.z, self.mask, float(mu), dX, dW, tau, *self._support, ds,
                                   dz)
        dsT = dzT = self._no_rows
        if self.mT:
            dsT = -(lin.gT + bs.sT) - lin.GT @ dX[N, :nx]
            dzT = (mu - bs.sT * bs.zT - bs.zT * dsT) / bs.sT
            ap = min(ap, _boundary(bs.sT, dsT, tau))
            ad = min(ad, _boundary(bs.zT, dzT, tau))
        return InequalityStep(ds=ds, dz=dz, dsT=dsT, dzT=dzT, alpha_p=ap, alpha_d=ad, dlog=dlog)

    # ------------------------------------------------------------------ merit terms
    def new_penalties(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((self.N, self.m)), np.zeros(self.mT)

    def update_penalties(self, rho, bs: BarrierState, st: InequalityStep, fac: float, lo: float) -> tuple[bool, float]:
        """rho >= fac |zeta + dzeta| + lo in place (the rows' QP multipliers); returns (whether one grew, the
        largest rho)."""
        grew, top = _raise_penalties(rho[0].reshape(-1), bs.z.reshape(-1), st.dz.reshape(-1), fac, lo)
        if self.mT:
            grew_T, top_T = _raise_penalties(rho[1], bs.zT, st.dzT, fac, lo)
            grew, top = grew or grew_T, max(top, top_T)
        return grew, top

    def merit_terms(self, rho, g, gT, bs: BarrierState, st: InequalityStep | None, alpha: float, dtau: float):
        """(the barrier -mu (dtau sum log s + sum log s_T), the rows' penalty dtau sum rho |g + s| +
        sum rho_T |g_T + s_T|) at the slacks s + alpha ds (``st`` None: at s), g the rows there
        (stage 0's unimposed rows: no penalty)."""
        ds = bs.s if st is None else st.ds
        logs, pen = _log_and_penalty(rho[0], g, bs.s, ds, 0.0 if st is None else float(alpha), self.mask)
        bar, pen = -bs.mu * dtau * logs, dtau * pen
        if self.mT:
            sT = bs.sT if st is None else bs.sT + alpha * st.dsT
            bar -= bs.mu * float(np.sum(np.log(sT)))
            pen += float(np.sum(rho[1] * np.abs(gT + sT)))
        return bar, pen

    def directional(self, bs: BarrierState, st: InequalityStep, dtau: float) -> float:
        """The barrier's derivative along the step, -mu (dtau sum ds/s + sum ds_T/s_T)."""
        out = dtau * st.dlog
        if self.mT:
            out += float(np.sum(st.dsT / bs.sT))
        return -bs.mu * out

    def advance(self, bs: BarrierState, st: InequalityStep, alpha: float) -> BarrierState:
        """The slacks at the primal step length alpha, the duals at their own (alpha_d), kept within
        [mu / (kappa_Sigma s), kappa_Sigma mu / s]."""
        mu = bs.mu
        s, z = np.empty_like(bs.s), np.empty_like(bs.z)
        _advance(bs.s, bs.z, st.ds, st.dz, float(alpha), float(st.alpha_d), float(mu), s, z)
        sT, zT = bs.sT, bs.zT
        if self.mT:
            sT = bs.sT + alpha * st.dsT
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


def _factor_plan(ineq: StageInequalities, nv: int):
    """How the rows' Gᵀ Sigma G enters the kernel's Hessian, exactly and with fewer terms than rows where the
    structure allows:

    * the upper and lower rows of one entry of a box limit (torque, joint position and velocity) have
      opposite G: one factor row sqrt(Sigma_upper + Sigma_lower) G_upper (``pa``, ``pb``; pb = -1: a row
      on its own), or for a torque limit that sum added to its row's weight (:func:`_split_plan`);
    * a point contact's friction-pyramid rows (1 + facets of them) depend on its 3 force components only:
      their 3 x 3 Gᵀ Sigma G, a block of the kernel's ``Mb`` (``grows`` (groups, rows), ``gcols``
      (groups, 3): the z columns);
    * any other row is its own factor row.

    Returns (pa, pb, pd, grows, gcols); ``pd``: for a torque limit's pair the row of Ju its G selects
    (-1 otherwise), whose weight :func:`_split_plan` may raise instead of adding a factor row."""
    from ...problem.inequalities import FrictionCone, JointPositionLimits, JointVelocityLimits, TorqueLimits
    pa, pb, pd, groups = [], [], [], []
    for comp, sl in zip(ineq.components, ineq.slices):
        k0 = sl.start
        if isinstance(comp, (TorqueLimits, JointPositionLimits, JointVelocityLimits)):  # rows: upper, then lower
            iu, il = list(comp._iu), list(comp._il)
            lower = {e: j for j, e in enumerate(il)}
            paired = set()
            torque = isinstance(comp, TorqueLimits)  # G = ±(row e of Ju): a candidate for Ju's own row
            for j, e in enumerate(iu):
                pa.append(k0 + j)
                pb.append(k0 + len(iu) + lower[e] if e in lower else -1)
                pd.append(int(e) if torque else -1)
                if e in lower:
                    paired.add(lower[e])
            for j in range(len(il)):
                if j not in paired:
                    pa.append(k0 + len(iu) + j)
                    pb.append(-1)
                    pd.append(int(il[j]) if torque else -1)
        elif isinstance(comp, FrictionCone) and comp._rows_per > 3:
            rp = comp._rows_per
            for c, off in enumerate(comp.offsets):
                groups.append((k0 + c * rp + np.arange(rp), 3 * nv + off + np.arange(3)))
        else:
            pa += list(range(sl.start, sl.stop))
            pb += [-1] * (sl.stop - sl.start)
            pd += [-1] * (sl.stop - sl.start)
    width = max((len(r) for r, _ in groups), default=1)
    grows = np.full((len(groups), width), -1, dtype=np.int64)
    gcols = np.zeros((len(groups), 3), dtype=np.int64)
    for k, (r, c) in enumerate(groups):
        grows[k, :len(r)] = r
        gcols[k] = c
    return (np.asarray(pa, dtype=np.int64), np.asarray(pb, dtype=np.int64), np.asarray(pd, dtype=np.int64),
            grows, gcols)


def _split_plan(plan, Wu, u_con):
    """The factor plan for the weight Wu: a torque limit's pair whose row d of Ju has a weight (Wu[d, d] > 0,
    so that the kernel keeps the row; not a passive row of the constraint) is not a factor row: its
    Sigma G_dᵀ G_d = Sigma Ju_dᵀ Ju_d is Sigma added to row d's weight (the same Hessian, with a factor row
    fewer). Returns (pa, pb, the raised pairs' (sa, sb, sd), grows, gcols, the number of factor rows)."""
    pa, pb, pd, grows, gcols = plan
    W = np.asarray(Wu)
    passive = set(np.asarray(u_con).tolist())
    own = np.array([d >= 0 and d not in passive and W[d, d] > 0.0 for d in pd], dtype=bool)
    return pa[~own], pb[~own], pa[own], pb[own], pd[own], grows, gcols, int((~own).sum())


def _row_support(ineq: StageInequalities, nv: int):
    """The z columns where each row's G may be nonzero: (cols (m, w), counts (m,)); a count of nz: all.
    A friction cone's rows: its contact's 3 force components; any other row: all columns."""
    from ...problem.inequalities import FrictionCone
    nz, m = ineq.nz, ineq.m
    cols = np.tile(np.arange(nz, dtype=np.int64), (max(m, 1), 1))[:m]
    counts = np.full(m, nz, dtype=np.int64)
    for comp, sl in zip(ineq.components, ineq.slices):
        if isinstance(comp, FrictionCone):
            rp = comp._rows_per
            for c, off in enumerate(comp.offsets):
                for k in range(sl.start + c * rp, sl.start + (c + 1) * rp):
                    cols[k, :3] = 3 * nv + off + np.arange(3)
                    counts[k] = 3
    return cols, counts


@njit(cache=True)
def _stage_terms(Ju, G, g, s, z, mask, mu, gJ, pa, pb, sa, sb, sd, grows, gcols, rcols, rn, Ju_out, wadd, Mb,
                 g_step, g_res):  # pragma: no cover - compiled
    """The stages' barrier terms in the forms of :func:`_factor_plan`, Gᵀ Sigma G = the torque limits'
    ``wadd`` on their rows of Ju + the cones' blocks ``Mb`` + Rᵀ R (Ju_out = [Ju; R], written when R has
    rows), g_step = g_J + Gᵀ (Sigma (g + s) + mu/s), g_res = g_J + Gᵀ zeta (Sigma = zeta/s, g = -s on the
    unimposed rows); returns (|g + s|², |s zeta - mu|²)."""
    N, nu, nz = Ju.shape
    m = G.shape[1]
    npair = pa.shape[0]
    ng, width = grows.shape
    rp2 = 0.0
    rc2 = 0.0
    for i in range(N):
        if npair > 0:
            for a in range(nu):
                for j in range(nz):
                    Ju_out[i, a, j] = Ju[i, a, j]
        for p in range(sa.shape[0]):  # the torque rows' weights raised in place of a factor row (_split_plan)
            w = z[i, sa[p]] / s[i, sa[p]]
            if sb[p] >= 0:
                w += z[i, sb[p]] / s[i, sb[p]]
            wadd[i, sd[p]] = w
        for j in range(nz):
            g_step[i, j] = gJ[i, j]
            g_res[i, j] = gJ[i, j]
        for k in range(m):
            si, zi = s[i, k], z[i, k]
            gk = g[i, k] if mask[i, k] else -si
            rp = gk + si
            rc = si * zi - mu
            rp2 += rp * rp
            rc2 += rc * rc
            c = zi / si * rp + mu / si
            if rn[k] == nz:
                for j in range(nz):
                    Gj = G[i, k, j]
                    g_step[i, j] += c * Gj
                    g_res[i, j] += zi * Gj
            else:
                for t in range(rn[k]):
                    j = rcols[k, t]
                    Gj = G[i, k, j]
                    g_step[i, j] += c * Gj
                    g_res[i, j] += zi * Gj
        r = nu
        for p in range(npair):
            a = pa[p]
            w = z[i, a] / s[i, a]
            if pb[p] >= 0:
                w += z[i, pb[p]] / s[i, pb[p]]
            sq = np.sqrt(w)
            for j in range(nz):
                Ju_out[i, r, j] = sq * G[i, a, j]
            r += 1
        for q in range(ng):  # a cone's block Gᵀ Sigma G in its contact's force (zero where it is not imposed)
            M = Mb[i, q]
            for a in range(3):
                for b in range(3):
                    M[a, b] = 0.0
            for t in range(width):
                k = grows[q, t]
                if k < 0:
                    break
                if not mask[i, k]:
                    continue
                w = z[i, k] / s[i, k]
                for a in range(3):
                    ga = w * G[i, k, gcols[q, a]]
                    for b in range(3):
                        M[a, b] += ga * G[i, k, gcols[q, b]]
    return rp2, rc2


@njit(cache=True)
def _stage_step(G, g, s, z, mask, mu, dX, dW, tau, rcols, rn, ds, dz):  # pragma: no cover - compiled
    """ds = -(g + s) - G (dx_i, dw_i), dzeta = (mu - s zeta - zeta ds)/s at the stages; returns the
    fraction-to-boundary step lengths (slacks, duals) and sum ds/s."""
    N, m = s.shape
    nx = dX.shape[1]
    nw = dW.shape[1]
    ap = 1.0
    ad = 1.0
    dlog = 0.0
    for i in range(N):
        for k in range(m):
            si, zi = s[i, k], z[i, k]
            acc = -((g[i, k] if mask[i, k] else -si) + si)
            if rn[k] == nx + nw:
                for j in range(nx):
                    acc -= G[i, k, j] * dX[i, j]
                for j in range(nw):
                    acc -= G[i, k, nx + j] * dW[i, j]
            else:
                for t in range(rn[k]):
                    j = rcols[k, t]
                    acc -= G[i, k, j] * (dX[i, j] if j < nx else dW[i, j - nx])
            ds[i, k] = acc
            d = (mu - si * zi - zi * acc) / si
            dz[i, k] = d
            dlog += acc / si
            if acc < 0.0:
                ap = min(ap, -tau * si / acc)
            if d < 0.0:
                ad = min(ad, -tau * zi / d)
    return ap, ad, dlog


@njit(cache=True)
def _log_and_penalty(rho, g, s, ds, alpha, mask):  # pragma: no cover - compiled
    """(sum log(s + alpha ds), sum rho |g + s + alpha ds|) over the stage rows (the unimposed: no penalty)."""
    N, m = s.shape
    lg = 0.0
    pen = 0.0
    for i in range(N):
        for k in range(m):
            sn = s[i, k] + alpha * ds[i, k]
            lg += np.log(sn)
            if mask[i, k]:
                pen += rho[i, k] * abs(g[i, k] + sn)
    return lg, pen


@njit(cache=True)
def _raise_penalties(rho, z, dz, fac, lo):  # pragma: no cover - compiled
    """rho = max(rho, fac |z + dz| + lo) in place (flat); returns (whether one grew, the largest)."""
    grew = False
    top = 0.0
    for k in range(rho.shape[0]):
        v = fac * abs(z[k] + dz[k]) + lo
        if v > rho[k]:
            rho[k] = v
            grew = True
        top = max(top, rho[k])
    return grew, top


@njit(cache=True)
def _advance(s, z, ds, dz, alpha, alpha_d, mu, s_out, z_out):  # pragma: no cover - compiled
    """s + alpha ds, and zeta + alpha_d dzeta kept within [mu / (kappa_Sigma s), kappa_Sigma mu / s]."""
    N, m = s.shape
    for i in range(N):
        for k in range(m):
            sn = s[i, k] + alpha * ds[i, k]
            zn = z[i, k] + alpha_d * dz[i, k]
            lo = mu / (_KAPPA_SIGMA * sn)
            hi = _KAPPA_SIGMA * mu / sn
            s_out[i, k] = sn
            z_out[i, k] = min(max(zn, lo), hi)


@njit(cache=True)
def _extremes(s, z):  # pragma: no cover - compiled
    """(min s, min z, max s z) of flat arrays (inf, inf, 0 when empty)."""
    smin = np.inf
    zmin = np.inf
    c = 0.0
    for k in range(s.shape[0]):
        smin = min(smin, s[k])
        zmin = min(zmin, z[k])
        c = max(c, s[k] * z[k])
    return smin, zmin, c
