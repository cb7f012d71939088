"""A Newton-type solver with a Riccati recursion on the inverse-dynamics FHOCP.

Same discretised problem as :class:`~idmpc.formulation.InverseDynamicsFormulation`
(passive joints, point and surface contacts with Baumgarte's constraint, the general equality
constraints C, the floating base on SE(3)), solved by multiple shooting and sequential quadratic programming:

* decision variables: the states x_i = (q_i, v_i), i = 0..N (infeasible iterates
  are allowed), the accelerations a_i and the contact forces f_i, i = 0..N-1;
  u_i = ID(q_i, v_i, a_i, f_i) (19) (world-aligned forces, as the formulation);
* equality constraints: x_0 = x̂ (the measured state), the dynamics (31)-(32)
  q_{i+1} = q_i ⊕ dtau v_i, v_{i+1} = v_i + dtau a_i, and per stage the
  passive torque S̄ᵀ ID(q_i, v_i, a_i, f_i) = 0 (21) and Baumgarte's contact
  constraint Psi(q_i, v_i, a_i) = psi_a + k_v psi_v + k_q psi = 0 (20) and the general
  equality constraints C(t_i, q_i, v_i, a_i, u_i) = 0 (22);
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
   :class:`~idmpc.stage.ContactDynamicsStack`); cost
   gradients, the Gauss-Newton factors and the constraint rows are assembled by a
   few compiled calls over the horizon (:mod:`.assembly`), and ``integrate`` /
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
   Task-space cost terms (frame position, placement and velocity, centre of mass,
   :mod:`idmpc.problem.task_costs`) add their gradient J_iᵀ W r_i and their Gauss-Newton
   Hessian J_iᵀ W J_i: their residuals' Jacobians J_i in (dq_i, dv_i)
   (:class:`~idmpc.stage.TaskSpaceCosts`) are appended to J_u,i as more factor rows, weighted by
   blkdiag(W_u, W), so the compiled step takes them as it takes the torque's rows.
2. **Condense** each stage (:func:`condense`): the n_P + n_f + m rows
   C_x dx + C_w w + c = 0 of the linearised passive torque, contact constraint
   and general constraints (their Jacobian C_z = [Cq, Cv, Ca, 0] + Cu J_u by
   :func:`~idmpc.stage.constraint_rows`), with
   C_w = [S̄ᵀ M, -S̄ᵀ J_cᵀ; J_c, 0; Ca + Cu M, -Cu J_cᵀ] of full row rank, are
   eliminated by the null space of C_w: w = K_c dx + k_c + Z s (in the compiled
   step a pivoted Gauss-Jordan elimination of C_w per stage, Z = [-C_B^{-1} C_N; I];
   the numpy reference :func:`condense` uses a QR factorisation of C_wᵀ: the step
   does not depend on the basis). The stage then is an unconstrained
   LQ stage in (dx, s), s of size nv + n_f - n_P - n_f - m = nv - n_P - m. **The inequality
   components g <= 0** (torque, joint and friction-cone limits, the user's) enter by a primal-dual
   interior-point method (:mod:`.interior_point`): per stage and at x_N slacks s > 0 and duals
   zeta > 0, and the primal-dual step's terms G_iᵀ Sigma_i G_i and G_iᵀ (Sigma_i (g_i + s_i) + mu/s_i)
   are **added to the stage's H_i and g_i before this condensation** (as more factor rows of H_i, and
   to HT, gT): nothing after it changes; ds and dzeta are recovered after the Riccati step.
3. **Riccati** (:func:`riccati_step`): backward recursion of the value function
   (P_i, p_i) and the feedback s = K_i dx + k_i, then a forward rollout of the
   step from dx_0 = x̂ ⊖ x_0. The multipliers are recovered as
   lambda_i = P_i dx_i + p_i (dynamics and initial state) and nu_i (stage
   constraints, by least squares on the stationarity in w_i). The w-blocks are
   scaled by 1/dtau, so the recursion stays defined at dtau = 0 (T(0) = 0 when
   alpha is set). Rather than a banded factorisation of the whole
   KKT matrix: the recursion costs O(N) small dense products and runs compiled
   (:func:`.kernel.sqp_step`, numba, with the null space and the KKT
   error in the same call), where a banded LU of the (N (4 nv + n_f))-sized
   system would be O(N) too but with a band ~3x wider and no compiled path.
4. **Line search**: backtracking (Armijo) on the l1 merit function
   ``phi_rho(z) = J(z) + sum_j rho_j |h_j(z)|``, h = (x̂ ⊖ x_0, the defects, S̄ᵀ u_i, Psi_i, C_i)
   row by row, with one penalty per constraint row
   ``rho_j = max(rho_j,prev, rho_factor * |y_j| + rho_min)`` from the row's QP
   multiplier y_j (lambda or nu; rho never decreases within one solve or update).
   Per-row penalties keep the merit exact (rho_j > |y_j*|) without charging the
   Baumgarte rows, whose multipliers are ~1e-4, at the rate of the costates (~1):
   with one rho for all rows, the k_q-amplified second-order violation of Psi forces short
   steps on a legged robot. Its directional
   derivative along the SQP step is D = ∇Jᵀdz - sum_j rho_j |h_j| < 0; a step is accepted
   only if the merit change (the cost change computed as a difference, exact for
   the quadratic terms: sum Δxᵀ ∇J(midpoint)) is <= armijo * alpha * D < 0. If no
   step length passes, nothing is accepted: the merit never increases. The one
   exception is the tiny-step rule: when -D <= 1e-14 (1 + |phi|), below the rounding
   of the merit's evaluation (a KKT error of ~1e-9 on an O(1) cost), the full step is
   taken (``IterationRecord.tiny``).

With inequality rows the merit adds the barrier -mu (dtau sum_i log s_i + log s_N) and the rows
dtau rho |g_i + s_i| (rho from the duals), the directional derivative their derivatives; the step
length starts at the fraction-to-boundary bound (tau = ``fraction_to_boundary``) on the slacks, so that
no trial point has a non-positive slack, and backtracks from there; the duals take their own
fraction-to-boundary step length (:mod:`.interior_point`). In :meth:`NewtonRiccati.solve` the barrier
parameter mu decreases (monotone, when the barrier problem's KKT error is below
``barrier_tol_factor`` mu) to ``barrier_min``; in :meth:`NewtonRiccati.update` it is fixed at
``barrier_realtime`` (robotoc's real-time mode), the slacks and duals shifted with the primal.

The KKT error reported (``info.residual_norm``, the stopping test) is the norm of
[the stationarity in w_i divided by dtau, the dynamics and initial-state defects,
the stage constraints (and with inequality rows g + s and s zeta - mu, the stationarity with
the Lagrangian's Gᵀ zeta)], with the least-squares multipliers of the current primal
point (the costates by the backward recursion, as the ID formulation's F builds
them): it is a function of the iterate alone, and at a feasible point it is the
ID formulation's residual (28)-(30), (21) minimised over (eta, nu).

Per-stage contact sets (:meth:`NewtonRiccati.set_contact_sets`): the problem's contacts are the
candidates and stage i has an active subset. The arrays keep the problem's sizes (f_i has n_f entries);
a contact inactive at stage i is left out of u_i and of the cost, and its rows of Psi_i become
f_c = 0: unit rows of C_w on the force's own columns, which no other row touches, so that the
elimination of step 2 takes the force as a basic variable with C_B^{-1}'s row the unit row, its step
-f_c = 0 exactly and its null-space rows zero. The QP in the remaining variables is the one of the
stage without that contact (same step and multipliers as its dense solve, tested), at the price of
eliminating those rows.

The real-time iteration (:meth:`NewtonRiccati.update`) warm-starts by shifting
the previous solution: node j of the new horizon takes the previous trajectory at
the fractional stage index j + Δt/dtau (Δt the time since the previous update,
dtau the new stage length), interpolated (``pinocchio.interpolate`` for q), the
last state, acceleration and force held beyond the end. The shifted x_0 is
generally not x̂: the Newton step embeds the new measurement (initial-value embedding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from ...problem import Problem
from ...problem.costs import FusedQuadratic
from ...stage import (
    RowBuffer,
    StageModel,
    TaskSpaceCosts,
    constraint_rows,
    constraint_values,
    force_columns,
    horizon_model,
)
from ..base import SettingsCheck, SolverDivergedError, SolveResult
from .assembly import (
    VARS,
    constraint_norms,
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
    penalty,
    reference_offsets,
    shifted_forces,
    stage_constraints,
    update_penalties,
)
from .interior_point import BarrierState, InteriorPoint
from .kernel import NO_TERMS, sqp_step, sqp_workspace
from .kkt import KKTBlocks, RiccatiStep

__all__ = ["IterationRecord", "NewtonRiccati", "NewtonSettings", "NewtonUpdateInfo"]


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

    The interior-point method of the inequality rows (:mod:`.interior_point`): barrier_init, the barrier
    parameter mu at the start of :meth:`NewtonRiccati.solve`, decreased (monotone Fiacco-McCormick, as
    Ipopt's) to mu <- max(barrier_min, min(barrier_decrease mu, mu^1.5)) whenever the barrier problem's KKT
    error is <= barrier_tol_factor mu; ``solve`` converges when mu = barrier_min, the KKT error is <= tol and
    the complementarity max_j s_j zeta_j is <= complementarity_tol. barrier_realtime: the fixed mu of
    :meth:`NewtonRiccati.update` (and the floor of the solve in :meth:`NewtonRiccati.init`, whose solution
    the updates continue). fraction_to_boundary: tau of the fraction-to-boundary rule on the slack and dual
    steps. slack_min: the smallest initial slack, s = max(-g, slack_min).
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
    barrier_init: float = 0.1
    barrier_min: float = 1e-10
    barrier_decrease: float = 0.2
    barrier_tol_factor: float = 10.0
    barrier_realtime: float = 1e-3
    complementarity_tol: float = 1e-8
    fraction_to_boundary: float = 0.995
    slack_min: float = 1e-2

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
        check.positive("barrier_init", "barrier_min", "barrier_realtime", "complementarity_tol", "slack_min",
                       "barrier_tol_factor")
        check.within("barrier_decrease", 0.0, 1.0)
        check.within("fraction_to_boundary", 0.0, 1.0)
        if self.barrier_min > self.barrier_init:
            check.bad("barrier_min", f"must not exceed barrier_init ({self.barrier_init!r})")
        if self.barrier_min >= self.complementarity_tol:
            check.bad("barrier_min", f"must be below complementarity_tol ({self.complementarity_tol!r}): at "
                      "convergence s_j zeta_j is about barrier_min")


@dataclass
class NewtonUpdateInfo:
    """Diagnostics of the last update (the fields simulate() reads, as C/GMRES's UpdateInfo)."""

    residual_norm: float  # KKT error at the start of the update (after the shift, with the new x̂)
    gmres_residual: float = float("nan")
    iterations: int = 0
    step_size: float = float("nan")  # last accepted step length (nan: none accepted)
    line_search_failed: bool = False
    components: dict | None = None
    trials: int = 0  # line-search trial points evaluated in this update, over its iterations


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
    trials: int = 0  # trial points the line search evaluated (the Pinocchio calls of each count in the floor)
    # with inequality rows (.interior_point): the barrier parameter of the step, the smallest slack and dual
    # and the complementarity max s_j zeta_j of the iterate after it, the duals' step length
    mu: float = float("nan")
    slack_min: float = float("nan")
    dual_min: float = float("nan")
    complementarity: float = float("nan")
    step_dual: float = float("nan")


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
    tasks: tuple | None = None  # the task-space terms' references (stage, terminal), once asked for


#: relative size of a predicted merit decrease below which the line search cannot judge a step
_TINY = 1e-14


class NewtonRiccati:
    """Gauss-Newton SQP with a Riccati recursion on the ID FHOCP (see the module docstring).

    The solution is kept as ``X`` (N+1, nq + nv) = states (q_i, v_i) (coordinates),
    ``A`` (N, nv) = accelerations and ``F`` (N, n_f) = contact forces;
    ``SolveResult.U`` packs them as ``concatenate([X.ravel(), A.ravel(), F.ravel()])``
    (:meth:`unpack`). ``history``: the :class:`IterationRecord` of the last solve or update.
    Point contacts (3 rows of Psi, a 3-D force) and surface contacts (6 rows, a 6-D wrench: force and
    moment at the contact point, world-aligned). The general equality constraints C (22) are stage rows
    after [S̄ᵀ u_i, Psi_i]; n_P + m must not exceed nv (the stage's rows must be independent in w).
    The inequality components g <= 0 by a primal-dual interior-point method (:mod:`.interior_point`):
    ``barrier`` holds the slacks and duals of the stored solution.
    Per-stage contact sets: :meth:`set_contact_sets`; per-stage contact targets: :meth:`set_contact_targets`.
    """

    def __init__(self, problem: Problem, settings: NewtonSettings | None = None, **kwargs):
        if settings is None:
            settings = NewtonSettings(**kwargs)
        elif kwargs:
            raise TypeError("pass either settings or keyword settings, not both")
        if not isinstance(problem, Problem):
            raise TypeError("problem must be an idmpc Problem")
        r = problem.robot
        self.problem, self.settings, self.robot = problem, settings, r
        self.N, self.nv, self.nq = N, nv, nq = problem.horizon.N, r.nv, r.nq
        self.nf = nf = problem.n_contact
        self.lie = not r.is_vector_space
        self.passive = r.passive_dofs
        self.np_ = r.n_passive
        self.model = r.model
        self.nC = problem.n_constraints
        if self.np_ + self.nC > nv:
            raise ValueError(f"NewtonRiccati: {self.np_} passive-torque rows and {self.nC} constraint rows per stage "
                             f"exceed the {nv} accelerations: the stage constraints cannot be independent")
        self.stages = StageModel(problem, N)
        # the inequality rows by a primal-dual interior-point method (.interior_point); _barrier: the slacks and
        # duals of the stored solution (init, update), _bs: those of the iterate in hand (solve, update)
        self._ipm = InteriorPoint(problem, N, settings) if problem.inequalities else None
        self._barrier: BarrierState | None = None
        self._bs: BarrierState | None = None
        self.last_barrier: BarrierState | None = None  # the slacks and duals at the end of the last solve
        self._barrier_old = 0.0  # the barrier term at the line search's linearisation point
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
        # the compiled assembly's tables (.assembly)
        self._dims = (nv, nv, nv, nv, nf)
        self._tab = self._weight_tables(self._fused)
        self._tabT = self._weight_tables(self._fused_T)
        self._passive_idx = np.asarray(self.passive, dtype=np.int64)
        self.nr = len(self.passive) + nf + self.nC
        self._all_rows = np.arange(self.nr, dtype=np.int64)
        self._no_psi = np.zeros((N, 0))
        self._terminal_dummies = (np.zeros((1, nv)), np.zeros((1, nv)), np.zeros((1, nf)), np.zeros((1, nv, nx + nw)))
        self._Aq_cache: tuple | None = None
        self._big_models: dict = {}
        self._diagonals: dict = {}
        # the per-stage loops' row buffers (RowBuffer): the dynamics' q_i, q_{i+1}, dtau v_i, q_i (+) dtau v_i,
        # and the configuration terms' q by number of rows
        self._dyn_rows = (RowBuffer(N, nq), RowBuffer(N, nq), RowBuffer(N, nv), RowBuffer(N, nq))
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
        # task-space terms (frame, centre of mass): their residuals' Jacobians are more Gauss-Newton factor
        # rows under Ju's, weighted by blkdiag(W_u, W_task) (per stage in numpy, only when the problem has them)
        self._tasks = TaskSpaceCosts.build(r, problem.stage_cost.tasks)
        self._tasks_T = TaskSpaceCosts.build(r, problem.terminal_cost.tasks)
        self._Wu_tasks = None
        if self._tasks is not None:
            mt = self._tasks.dim
            self._Wu_tasks = np.zeros((nv + mt, nv + mt))
            self._Wu_tasks[:nv, :nv], self._Wu_tasks[nv:, nv:] = self._Wu, self._tasks.W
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
        # per-stage contact sets (set_contact_sets): the inactive forces' (stage, column) indices, the force
        # mask (N, n_f) of the stored solution F (None: every contact active), the gravity shares by set
        self._pins: tuple | None = None
        self._pins_of = None  # the force mask _pins was made of
        self._F_active: np.ndarray | None = None
        self._shares: dict = {}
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
    def barrier(self) -> BarrierState | None:
        """The slacks and duals of the stored solution (after :meth:`init`, :meth:`update`), None without
        inequality rows."""
        return self._barrier

    @property
    def contact_targets(self):
        """(p_ref (nc, 3), R_ref (n_surface, 3, 3) or None) once fixed (as the ID formulation's), else None."""
        tg = self.stages.targets
        return None if tg.p_ref is None else (tg.p_ref, tg.R_ref)

    # ------------------------------------------------------------------ per-stage contact sets
    def set_contact_sets(self, active) -> None:
        """Each stage's active contacts, from the next solve or update on: ``active`` None (every contact at
        every stage, the default), an (N, n_contacts) boolean array or N sequences of contact names
        (:meth:`~idmpc.stage.StageModel.set_contact_sets`, whose errors it raises).

        F keeps the problem's layout (N, n_f). The force of a contact inactive at stage i does not enter
        u_i, Psi_i or the cost (the force terms' references are zero there, so that with the force at zero
        a force term adds nothing); it is held at zero by its rows of Psi_i, replaced by f_c = 0, which the
        null-space elimination of the stage constraints satisfies exactly: its entries of the step and of
        the stationarity residual are zero, and its rows add nothing to the merit or the KKT error at a
        zero force. The stage keeps nv - n_P - m free directions, as with every contact. The warm start
        (:meth:`shift`) carries each force over from the stages where its contact was active; a contact that
        becomes active starts from its share of the weight (:func:`~idmpc.problem.contacts.gravity_forces`
        of the stage's active contacts).
        """
        self.stages.set_contact_sets(active)
        if self._ipm is not None:  # an inactive contact's inequality rows (its friction cone) are not imposed
            self._ipm.set_contact_sets(self.stages.active)
        mask = self.stages.active_forces
        if mask is not self._pins_of:  # the same table gives the same mask object (StageModel.active_forces)
            self._pins = None if self.stages.uniform else np.nonzero(~mask)
            self._pins_of = mask
        self._ref_cache = None

    def set_contact_targets(self, p_ref, R_ref=None) -> None:
        """Per-stage contact targets p_ref (N, n_contacts, 3) and, with surface contacts, R_ref (N, n_surface,
        3, 3) (:meth:`~idmpc.stage.StageModel.set_contact_targets`); None: the fixed targets at every stage."""
        self.stages.set_contact_targets(p_ref, R_ref)

    def _pin(self, F, psi, Jpsi=None) -> None:
        """The rows of Psi of each stage's inactive contacts become f_c = 0 (values F, Jacobian the unit rows)."""
        ii, cc = self._pins
        psi[ii, cc] = F[ii, cc]
        if Jpsi is not None:
            Jpsi[ii, cc, 3 * self.nv + cc] = 1.0

    def _gravity_share(self, active) -> np.ndarray:
        """(n_f,): the weight split equally among the contacts of one stage's active set (zero elsewhere)."""
        key = tuple(np.flatnonzero(active))
        f = self._shares.get(key)
        if f is None:
            from ...problem.contacts import gravity_forces
            f = np.zeros(self.nf)
            if key:
                cols = np.flatnonzero(active[force_columns(self.problem.contacts)[1]])
                f[cols] = gravity_forces(self.robot, [self.problem.contacts[c] for c in key])
            self._shares[key] = f
        return f

    def _force_references(self, rc: _References) -> _References:
        """rc with the force terms' references zero on each stage's inactive contacts (their values, the
        fused offsets W r and the constants 0.5 rᵀ W r)."""
        terms = [tm for tm in self.problem.stage_cost if tm.variable == "f" and not tm.is_zero_reference]
        if not terms:
            return rc
        m = self.stages.active_forces.astype(float)
        slot, nf = VARS.index("f"), self.nf
        offs, ref, const = rc.offs.copy(), dict(rc.ref), rc.const
        offs[:, slot, :nf] = 0.0
        for tm in terms:
            r = np.asarray(rc.ref[id(tm)], dtype=float)
            rm = r * m
            Wr, Wrm = tm.weight.apply(r), tm.weight.apply(rm)
            const += 0.5 * (float(np.vdot(rm, Wrm)) - float(np.vdot(r, Wr)))
            offs[:, slot, :nf] += Wrm
            ref[id(tm)] = rm
        return replace(rc, ref=ref, offs=offs, const=const)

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
        rc = _References(t=t, dtau=dtau, ti=ti, ref=dict(const_refs) if callables else const_refs, offs=offs0,
                         offsT=offsT0, const=c0, constT=cT0)  # the constant references' dict is not written
        if not callables:  # constant references: only the times change
            self._ref_cache = rc = rc if self._pins is None else self._force_references(rc)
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
        self._ref_cache = rc = rc if self._pins is None else self._force_references(rc)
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
        """The rows of Q (K, nq) as a list of views of a buffer kept per K (:class:`~idmpc.stage.RowBuffer`)."""
        r = self._q_rows.get(len(Q))
        if r is None:
            r = self._q_rows[len(Q)] = RowBuffer(len(Q), self.nq)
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
        QN, VN = self._split(XN)
        ts, tT = self._task_values(rc, s["q"], s["v"], QN, VN)
        J = (J + ts) * rc.dtau
        xN = {"q": QN, "v": VN}
        J += sum(self._value(rc, f.terms, xN[k]) for k, f in self._fused_T.items())
        J += self._value(rc, self._lie_terms_T, QN)
        return J + tT

    def _task_refs(self, rc: _References) -> tuple:
        """The task-space terms' references at the stage times of rc (stage, terminal), once per rc."""
        if rc.tasks is None:
            rc.tasks = TaskSpaceCosts.horizon_references(self._tasks, self._tasks_T, rc.ti, self.N)
        return rc.tasks

    def _task_values(self, rc: _References, Q, V, QN, VN) -> tuple[float, float]:
        """(sum_i L_task(q_i, v_i) per unit time, phi_task(q_N, v_N)): the task-space terms' values."""
        if self._tasks is None and self._tasks_T is None:
            return 0.0, 0.0
        sref, tref = self._task_refs(rc)
        ts = 0.0 if self._tasks is None else float(self._tasks.value(Q, V, sref).sum())
        tT = 0.0 if self._tasks_T is None else float(self._tasks_T.value(QN, VN, tref).sum())
        return ts, tT

    def cost(self, t: float, X: np.ndarray, A: np.ndarray, F: np.ndarray | None = None) -> float:
        """J = sum_i L(t_i, q_i, v_i, a_i, ID(q_i, v_i, a_i, f_i), f_i) dtau + phi(t_N, q_N, v_N)."""
        F = np.zeros((self.N, self.nf)) if F is None else F
        Q, V = self._split(X)
        self.stages.refresh_disturbance()
        u, _ = self.stages.values(Q[:self.N], V[:self.N], A, F)
        return self._cost(self._refs(t), self._stage_vars(X, A, F, u), X[self.N:])

    def constraints(self, t: float, X: np.ndarray, A: np.ndarray, q, v, F: np.ndarray | None = None):
        """(x̂ ⊖ x_0, defects (N, nx), stage constraints [S̄ᵀ u_i, Psi_i, C_i] (N, n_P + n_f + m)) at an
        iterate."""
        F = np.zeros((self.N, self.nf)) if F is None else F
        dtau, _ = self._times(t)
        d0, d, _ = self._dynamics(dtau, X, A, (q, v), jac=False)
        Q, V = self._split(X)
        self.stages.refresh_disturbance()
        u, psi = self.stages.values(Q[:self.N], V[:self.N], A, F)
        if self._pins is not None:
            self._pin(F, psi)
        psi = self._with_constraints(t, Q[:self.N], V[:self.N], A, u, psi)
        return d0, d, np.concatenate([u[:, self.passive], psi], axis=1)

    def _with_constraints(self, t, Q, V, A, u, psi):
        """[Psi_i, C_i] (N, n_f + m): the general constraints' values after the contact rows (Psi without C)."""
        if not self.nC:
            return psi
        C = constraint_values(self.problem.constraints, self._refs(t).ti[:self.N], Q, V, A, u)
        return np.concatenate([psi, C], axis=1)

    def linearize(self, t: float, X: np.ndarray, A: np.ndarray, q, v, F: np.ndarray | None = None) -> KKTBlocks:
        """The Gauss-Newton KKT blocks at the iterate (X, A, F) for the measured state (q, v)."""
        nv, N, nx, nq = self.nv, self.N, self.nx, self.nq
        F = np.zeros((N, self.nf)) if F is None else np.ascontiguousarray(F, dtype=float)
        if self.nf and self.stages.p_ref is None:
            self.stages.targets.fix(q)
        rc = self._refs(t)
        dtau = rc.dtau
        X, A = np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(A, dtype=float)
        Qs, Vs = np.ascontiguousarray(X[:N, :nq]), np.ascontiguousarray(X[:N, nq:])
        u, psi, Ju, Jpsi = self.stages.linearize(Qs, Vs, A, F)
        if self._pins is not None:
            self._pin(F, psi, Jpsi)
        if self.nC:  # the general constraints' rows after the contact rows, in values and Jacobian
            C, JC = constraint_rows(self.problem.constraints, rc.ti[:N], Qs, Vs, A, u, Ju)
            psi, Jpsi = np.concatenate([psi, C], axis=1), np.concatenate([Jpsi, JC], axis=1)
        # the fused Euclidean terms: gradient in z (u through Ju) and value, one compiled call per part
        g = np.empty((N, self.nz))
        J = fused_gradient(X, A, u, F, Ju, *self._tab, rc.offs, nq, nv, g) + rc.const
        if self._lie_terms:
            Dq = np.empty((N, nv, nv))
            Dq[:] = self._Dq0
            J += self._configuration_terms(self._lie_terms, Qs, rc, g, Dq)
        else:
            Dq = self._Dq_const()
        Ju_f, Wu_f, task_cost = Ju, self._Wu, (0.0, 0.0)
        if self._tasks is not None:  # gradient Jᵀ W r, and the rows J under Ju's (Gauss-Newton Jᵀ W J)
            vals, rt, Jt = self._tasks.evaluate(Qs, Vs, self._task_refs(rc)[0])
            g[:, :nx] += self._tasks.gradient(rt, Jt)
            task_cost = (float(vals.sum()), 0.0)
            J += task_cost[0]
            Ju_f = np.zeros((N, nv + self._tasks.dim, self.nz))
            Ju_f[:, :nv] = Ju
            Ju_f[:, nv:, :nx] = Jt
            Wu_f = self._Wu_tasks
        J *= dtau
        gt = np.empty((1, self.nz))
        Ad, Ud, Fd, Jd = self._terminal_dummies
        J += fused_gradient(X[N:], Ad, Ud, Fd, Jd, *self._tabT, rc.offsT, nq, nv, gt) + rc.constT
        gT = gt[0, :nx].copy()
        HT = self._HT
        if self._lie_terms_T:
            HT = HT.copy()
            J += self._configuration_terms(self._lie_terms_T, X[N:, :nq], rc, gT[None], HT[None])
        if self._tasks_T is not None:
            vals, rt, Jt = self._tasks_T.evaluate(X[N:, :nq], X[N:, nq:], self._task_refs(rc)[1])
            gT += self._tasks_T.gradient(rt, Jt)[0]
            HT = HT + Jt[0].T @ self._tasks_T.W @ Jt[0]
            task_cost = (task_cost[0], float(vals.sum()))
            J += task_cost[1]
        c = np.empty((N, self.nr))
        stage_constraints(u, psi, self._passive_idx, c)
        d0, d, Aq = self._dynamics(dtau, X, A, (q, v), jac=True)
        ineq = None if self._ipm is None else self._ipm.linearize(rc.ti, Qs, Vs, A, u, F, Ju, X[N])
        return KKTBlocks(t=t, dtau=dtau, Dq=Dq, Dv=self._Dv, Dww=self._Dww, Wu=Wu_f, g=g, HT=HT, gT=gT, Aq=Aq,
                         Jc=Jpsi, u_con=self._passive_idx, c=c, d0=d0, d=d, Ju=Ju_f, u=u, cost=J, n_eq=self.nC,
                         task_cost=task_cost, ineq=ineq)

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

    def _merit_change(self, b: KKTBlocks, X, A, F, Xn, An, Fn, q, v, rho, pen_old, alpha,
                      st: RiccatiStep | None = None) -> tuple[float, float]:
        """(phi_rho(new) - phi_rho(old), penalty(new)) with the cost change as sum Δxᵀ ∇J(midpoint);
        pen_old: the penalty at the linearisation point; (Xn, An, Fn): the trial point at step size alpha."""
        N, nq = self.N, self.nq
        rc = self._refs(b.t)
        dtau = rc.dtau
        un, psi = self.stages.values(Xn[:N, :nq], Xn[:N, nq:], An, Fn)
        if self._pins is not None:
            self._pin(Fn, psi)
        if self.nC:
            psi = self._with_constraints(b.t, Xn[:N, :nq], Xn[:N, nq:], An, un, psi)
        dJ = fused_change(X, A, b.u, F, Xn, An, un, Fn, *self._tab, rc.offs, nq)
        if self._lie_terms:
            dJ += self._lie_change(rc, self._lie_terms, X[:N, :nq], Xn[:N, :nq])
        ts, tT = 0.0, 0.0
        if self._tasks is not None or self._tasks_T is not None:
            ts, tT = self._task_values(rc, Xn[:N, :nq], Xn[:N, nq:], Xn[N:, :nq], Xn[N:, nq:])
        dJ += ts - b.task_cost[0]  # the task-space terms' change, as a difference of values
        dJ *= dtau
        Ad, Ud, Fd, _ = self._terminal_dummies
        dJ += fused_change(X[N:], Ad, Ud, Fd, Xn[N:], Ad, Ud, Fd, *self._tabT, rc.offsT, nq)
        if self._lie_terms_T:
            dJ += self._lie_change(rc, self._lie_terms_T, X[N:, :nq], Xn[N:, :nq])
        dJ += tT - b.task_cost[1]
        d0, d, _ = self._dynamics(dtau, Xn, An, (q, v), jac=False)
        pen_new = penalty(rho[0], d0, rho[1], d, rho[2], un, self._passive_idx, psi)
        if st is not None and st.ineq is not None:  # the barrier's change and the inequality rows' penalty
            ipm = self._ipm
            gn, gTn = ipm.values(rc.ti, Xn[:N, :nq], Xn[:N, nq:], An, un, Fn, Xn[N])
            bar, pen_g = ipm.merit_terms(rho[3], gn, gTn, self._bs, st.ineq, alpha, dtau)
            dJ += bar - self._barrier_old
            pen_new += pen_g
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
            rho = (np.empty(self.nx), np.empty((self.N, self.nx)), np.empty((self.N, self.nr)),
                   None if self._ipm is None else self._ipm.new_penalties())
        grew, rmax = update_penalties(st.lam, st.nu, rho[0], rho[1], rho[2], float(s.rho_factor), float(s.rho_min),
                                      first)
        pen = self._penalty_old(rho, b)
        D = directional(b.g, st.dX, st.dW, b.gT, float(b.dtau))
        alpha = 1.0
        ist, bs = st.ineq, self._bs
        if ist is not None:  # the barrier and the inequality rows' penalties in the merit (.interior_point)
            ipm, dt = self._ipm, float(b.dtau)
            grew_g, rmax_g = ipm.update_penalties(rho[3], bs, ist, float(s.rho_factor), float(s.rho_min))
            grew, rmax = grew or grew_g, max(rmax, rmax_g)
            bar, pen_g = ipm.merit_terms(rho[3], b.ineq.g, b.ineq.gT, bs, None, 0.0, dt)
            pen += pen_g
            D += ipm.directional(bs, ist, dt)
            alpha = ist.alpha_p  # fraction to boundary: no trial point has a non-positive slack
            self._barrier_old = bar
        merit = b.cost + pen + (0.0 if ist is None else bar)
        D -= pen
        if math.isfinite(D) and -D <= _TINY * (1.0 + abs(merit)):
            # the predicted decrease is below the rounding of the merit's evaluation (KKT error ~1e-9 on an
            # O(1) cost): the merit cannot judge the step, take it whole (as Ipopt's tiny-step rule)
            Xn, An, Fn = self._trial(X, st.dX, A, F, st.dW, alpha)
            dphi, _ = self._merit_change(b, X, A, F, Xn, An, Fn, q, v, rho, pen, alpha, st)
            return Xn, An, Fn, rho, self._record(kkt, merit, merit + dphi, rmax, alpha, True, st, tiny=True,
                                                 rho_increased=grew, trials=1)
        trials = 0
        if D < 0.0 and math.isfinite(D):
            for trials in range(1, s.max_backtracks + 1):
                Xn, An, Fn = self._trial(X, st.dX, A, F, st.dW, alpha)
                dphi, _ = self._merit_change(b, X, A, F, Xn, An, Fn, q, v, rho, pen, alpha, st)
                if math.isfinite(dphi) and dphi <= s.armijo * alpha * D:
                    return Xn, An, Fn, rho, self._record(kkt, merit, merit + dphi, rmax, alpha, True, st,
                                                         rho_increased=grew, trials=trials)
                alpha *= s.backtrack
        return X, A, F, rho, self._record(kkt, merit, merit, rmax, 0.0, False, st, rho_increased=grew,
                                          trials=trials)

    def _record(self, kkt, merit, merit_new, rmax, alpha, accepted, st, **kw) -> IterationRecord:
        """The iteration's record; with inequality rows, the slacks and duals advance to the accepted
        step (the primal's length for the slacks, the duals' own, :meth:`.interior_point.InteriorPoint.advance`)
        and the record reports them."""
        rec = IterationRecord(kkt, merit, merit_new, rmax, alpha, accepted, **kw)
        if st.ineq is not None:
            bs = self._bs
            if accepted:
                bs = self._bs = self._ipm.advance(bs, st.ineq, alpha)
            rec.mu = bs.mu
            rec.slack_min, rec.dual_min, rec.complementarity = bs.summary()
            rec.step_dual = st.ineq.alpha_d if accepted else 0.0
        return rec

    def step(self, b: KKTBlocks, bs: BarrierState | None = None) -> tuple[RiccatiStep, dict]:
        """The SQP step (compiled null space, condensation and Riccati recursion) and the KKT error's blocks.

        With inequality rows, the primal-dual step at the slacks and duals ``bs`` (default: those of the
        iterate in hand), the barrier's terms condensed into the stage data first
        (:meth:`.interior_point.InteriorPoint.augment`), the slack and dual steps in ``RiccatiStep.ineq``.

        The same as ``riccati_step(b, condense(...))`` and ``kkt_residual`` (their
        numpy code is the reference, with a QR null space), in one compiled call
        (:func:`.kernel.sqp_step`: a pivoted elimination of C_w per stage)
        into a workspace allocated once.
        """
        N, nv, nw, nx = self.N, self.nv, self.nw, self.nx
        nr = b.c.shape[1]
        Ju, Wu, g, gr, HT, gT, gTr = b.Ju, b.Wu, b.g, b.g, b.HT, b.gT, b.gT
        terms = None  # the kernel's per-stage weights and blocks in w (wadd, Mb, bcols)
        if b.ineq is not None:  # the barrier's primal-dual terms (.interior_point): weights, blocks, gradients, HT
            bs = self._bs if bs is None else bs
            (Ju, Wu, *terms, g, gr, HT, gT, gTr), (ineq2, comp2) = self._ipm.augment(b, b.ineq, bs)
        wkey = (N, nr, Ju.shape[1], 0 if terms is None else terms[1].shape[1])
        if self._ws_key != wkey:
            self._ws = sqp_workspace(N, nx, nw, nr, *wkey[2:])
            self._ws_key = wkey
        wadd, Mb, bcols = NO_TERMS if terms is None else terms
        dX = np.empty((N + 1, nx))
        dW = np.empty((N, nw))
        lam = np.empty((N + 1, nx))
        nu = np.empty((N, nr))
        E = np.empty((N, nw))
        Dww = b.Dww
        key = (id(Dww), id(Wu))
        if self._diag_key != key:  # the weights' diagonals and whether they are diagonal, once per matrix
            dww, wu = np.ascontiguousarray(np.diag(Dww)), np.ascontiguousarray(np.diag(Wu))
            self._diag = (dww, bool(np.array_equal(Dww, np.diag(dww))), wu, bool(np.array_equal(Wu, np.diag(wu))))
            self._diag_key = key
        dww, diag_w, wu, diag_u = self._diag
        sq = sqp_step(b.Dq, b.Dv, Dww, dww, diag_w, Wu, wu, diag_u, b.u_con, Ju, b.Jc, g, HT, gT, b.Aq, b.c,
                      b.d0, b.d, float(b.dtau), nv, dX, dW, lam, nu, E, self._ws, gr, gTr, wadd, Mb, bcols)
        dyn2, c2p, c2f = constraint_norms(b.d0, b.d, b.c, self.np_)
        comps = {"total": math.sqrt(sq + dyn2 + c2p + c2f), "stationarity": math.sqrt(sq),
                 "dynamics": math.sqrt(dyn2), "passive_torque": math.sqrt(c2p)}
        if self.nC:  # constraint_norms sums the contact and the general constraints' rows in c2f: apart here
            c2f = float(np.sum(b.c[:, self.np_:self.np_ + self.nf] ** 2))
            comps["constraint"] = math.sqrt(float(np.sum(b.c[:, self.np_ + self.nf:] ** 2)))
        if self.nf:
            comps["contact"] = math.sqrt(c2f)
        ist = None
        if b.ineq is not None:  # the slack and dual steps; g + s and s zeta - mu in the KKT error
            ist = self._ipm.recover(b.ineq, bs, dX, dW)
            comps["total"] = math.sqrt(comps["total"] ** 2 + ineq2 + comp2)
            comps["inequality"], comps["complementarity"] = math.sqrt(ineq2), math.sqrt(comp2)
        return RiccatiStep(dX=dX, dW=dW, lam=lam, nu=nu, ineq=ist), comps

    def _linearize_kkt(self, t, X, A, F, q, v):
        b = self.linearize(t, X, A, q, v, F)
        st, comps = self.step(b)
        return b, st, comps

    # ------------------------------------------------------------------ API
    def solve(self, t: float, q, v, tol: float | None = None, max_iter: int | None = None,
              U0: np.ndarray | None = None, barrier_floor: float | None = None) -> SolveResult:
        """Converge the FHOCP at fixed (t, x̂ = (q, v)) from U0 (default: the current solution).

        Stops when the KKT error is <= tol, after max_iter iterations, or when the
        line search finds no merit decrease (nothing is then accepted). Does not
        change the solver's stored solution (:meth:`init` does).

        With inequality rows: slacks and duals start from the start point (s = max(-g, slack_min),
        zeta = mu/s, mu = barrier_init); mu decreases (see :class:`NewtonSettings`) down to
        ``barrier_floor`` (default ``settings.barrier_min``); converged when mu is there, the KKT error
        (with s zeta - mu) is <= tol and, at barrier_min, max_j s_j zeta_j <= complementarity_tol. The
        final slacks and duals are :attr:`last_barrier`.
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
        ipm, saved = self._ipm, self._bs
        floor = float(s.barrier_min if barrier_floor is None else barrier_floor)
        self._bs = None
        try:
            while True:
                b = self.linearize(t, X, A, q, v, F)
                if ipm is not None and self._bs is None:
                    self._bs = ipm.start(b.ineq, max(float(s.barrier_init), floor))
                st, comps = self.step(b)
                kkt = comps["total"]
                if ipm is not None:  # monotone barrier decrease: the barrier problem is solved to k_eps mu
                    bs = self._bs
                    while bs.mu > floor and kkt <= s.barrier_tol_factor * bs.mu:
                        bs.mu = max(floor, min(s.barrier_decrease * bs.mu, bs.mu ** 1.5))
                        rho = None  # a new merit function: its penalties start again
                        st, comps = self.step(b)
                        kkt = comps["total"]
                if not math.isfinite(kkt):
                    msg = "the KKT error is not finite"
                    break
                if self._converged(kkt, tol, floor):
                    break
                if it >= max_iter:
                    break
                X, A, F, rho, rec = self._iterate(b, st, kkt, X, A, F, q, v, rho)
                self.history.append(rec)
                if not rec.accepted:
                    msg = "line search found no merit decrease"
                    break
                it += 1
            converged = self._converged(kkt, tol, floor)
            message = f"KKT error {kkt:.3e} after {it} Gauss-Newton iterations"
            if ipm is not None:
                message += f" (barrier mu {self._bs.mu:.1e}, complementarity {self._bs.complementarity:.1e})"
            if not converged:
                message += f" (tol {tol:.1e})" + (f": {msg}" if msg else "")
            self.last_barrier = self._bs
        finally:
            self._bs = saved
        self._last_components = comps
        return SolveResult(U=self.pack(X, A, F), converged=converged, iterations=it, residual_norm=kkt,
                           message=message)

    def _converged(self, kkt: float, tol: float, floor: float) -> bool:
        """The stopping test of :meth:`solve`: KKT error <= tol and, with inequality rows, mu at its floor and
        (at barrier_min) the complementarity below complementarity_tol."""
        if not kkt <= tol:
            return False
        bs = self._bs
        if bs is None:
            return True
        s = self.settings
        return bs.mu <= floor and (floor > s.barrier_min or bs.complementarity <= s.complementarity_tol)

    def initial_guess(self, q0, v0) -> np.ndarray:
        """x_i = x0, a_i = 0 and, with contacts, the weight split equally among each stage's active
        contacts."""
        X = np.tile(np.concatenate([q0, v0]), (self.N + 1, 1))
        A = np.zeros((self.N, self.nv))
        F = np.zeros((self.N, self.nf))
        if self.nf:
            for i, active in enumerate(self.stages.active):
                F[i] = self._gravity_share(active)
        return self.pack(X, A, F)

    def init(self, t0: float, q0, v0, U0: np.ndarray | None = None) -> SolveResult:
        """Initial solution at (t0, x0): from U0, or from :meth:`initial_guess`, to settings.tol (with
        inequality rows: of the barrier problem at the real-time mu, ``barrier_realtime``, which the updates
        keep).

        With contacts, the contact targets (when the contacts have none) are the
        contact points at q0, as the ID formulation fixes them.

        Ends with a warm-up (:meth:`_warm_up`) that compiles (or loads from numba's on-disk
        cache) the kernels :meth:`update` calls, so that the first update pays no compilation.
        """
        q0, v0 = self.robot.check_state(q0, v0)
        if self.nf:
            self.stages.targets.fix(q0)
        if U0 is None:
            U0 = self.initial_guess(q0, v0)
        res = self.solve(t0, q0, v0, U0=U0, barrier_floor=None if self._ipm is None else self.settings.barrier_realtime)
        self.X, self.A, self.F = (x.copy() for x in self._unpack3(res.U))
        if self._ipm is not None:  # the updates continue the barrier problem at the real-time mu
            bad = [] if res.converged else self._ipm.violated(t0, q0, v0)
            if bad:
                raise ValueError(f"NewtonRiccati.init: the initial state violates {', '.join(bad)}; the plan "
                                 "cannot leave it on this horizon (its first stages keep q_0), so the barrier "
                                 "problem has no interior: start inside the limits")
            self._barrier = self._bs = self.last_barrier.copy()
        self._F_active = None if self._pins is None else self.stages.active_forces
        self.t = float(t0)
        self.n_updates = 0
        self.info = NewtonUpdateInfo(residual_norm=res.residual_norm, iterations=res.iterations,
                                     components=dict(self._last_components))
        self._warm_up(t0, q0, v0)
        self.u = self.control(q0, v0)
        return res

    def _warm_up(self, t0: float, q0, v0) -> None:
        """Run once what :meth:`update` runs, so that its compiled kernels are compiled (or loaded from
        numba's on-disk cache) here and not in the first updates: a shift by one sampling period and a
        line search from there. The solution that :meth:`init` found is kept."""
        X, A, F, t, barrier, Fa = self.X, self.A, self.F, self.t, self._barrier, self._F_active
        if self.nf:  # the forces' shift under changing contact sets (a gait's first switch); its F is dropped
            self._shift_forces(0.0)
        self.shift(t0 + self.settings.sampling_period)
        self._bs = self._barrier
        b, st, comps = self._linearize_kkt(t0, self.X, self.A, self.F, q0, v0)
        self._iterate(b, st, comps["total"], self.X, self.A, self.F, q0, v0, None)
        self.X, self.A, self.F, self.t, self._F_active = X, A, F, t, Fa
        self._barrier = self._bs = barrier
        self._trial_values = None

    def shift(self, t: float) -> None:
        """Warm start for time t: the previous solution at the fractional index j + (t - t_prev)/dtau.

        With per-stage contact sets, a force is interpolated over the previous stages where its contact was
        active (:meth:`_shift_forces`), zero where it is inactive now."""
        N = self.N
        dtau = self.problem.horizon.length(t) / N
        delta = (t - self.t) / dtau if dtau > 0 else 0.0
        sets = self._pins is not None or self._F_active is not None
        if sets:
            self.F = self._shift_forces(delta)
            self._F_active = None if self._pins is None else self.stages.active_forces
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
        F = self.F
        if not sets:
            F = np.empty_like(self.F)
            interpolate_rows(self.F, delta, N - 1, 0, F)
        self.X, self.A, self.F = X, A, F
        if self._barrier is not None:  # the slacks and duals shift with the primal
            self._barrier = self._ipm.shift(self._barrier, delta)

    def _shift_forces(self, delta: float) -> np.ndarray:
        """F of the stages at the fractional index j + delta under the current contact sets: each active
        force interpolated over the previous stages where its contact was active (the interpolation weights
        of those renormalised), its share of the weight (:meth:`_gravity_share`) where none was; zero on an
        inactive contact."""
        N = self.N
        old = np.ones((N, self.nf)) if self._F_active is None else np.ascontiguousarray(self._F_active, dtype=float)
        F, fresh = np.empty_like(self.F), np.empty(self.F.shape, dtype=bool)
        if shifted_forces(self.F, old, self.stages.active_forces, float(delta), N - 1, F, fresh):
            for i in np.flatnonzero(fresh.any(axis=1)):
                F[i, fresh[i]] = self._gravity_share(self.stages.active[i])[fresh[i]]
        return F

    def update(self, t: float, q, v) -> np.ndarray:
        """One sampling period: shift, then ``max_iter_per_update`` SQP iterations at x̂ = (q, v); the torque (33).

        With inequality rows the slacks and duals are shifted with the primal and mu is fixed at
        ``barrier_realtime``."""
        s = self.settings
        q, v = self.robot.check_state(q, v)
        self.shift(t)
        X, A, F = self.X, self.A, self.F
        if self._ipm is not None:  # the real-time barrier: mu fixed (robotoc's real-time mode)
            self._bs = self._barrier.copy()
            self._bs.mu = float(s.barrier_realtime)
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
        if self._ipm is not None:
            self._barrier = self._bs
        self._F_active = None if self._pins is None else self.stages.active_forces
        self.t = float(t)
        self._xhat = (q, v)
        self.n_updates += 1
        self.info = NewtonUpdateInfo(residual_norm=kkt0, iterations=len(self.history), step_size=alpha,
                                     line_search_failed=failed, components=comps0,
                                     trials=sum(rec.trials for rec in self.history))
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
        if not self.stages.targets.fixed:
            raise ValueError("the contact targets are not fixed yet (init fixes them)")
        return self.stages.targets.error(q)

    def set_disturbance(self, d) -> None:
        """A constant generalized force d (nv,) on the robot besides its motors, from the next update on
        (None: none): the stage torque becomes u_i = ID(q_i, v_i, a_i, f_i) - d, so the passive rows
        S̄ᵀ(ID - d) = 0 predict d on the passive joints and the actuated torques compensate it."""
        self.stages.set_disturbance(d)

    def bind_disturbance(self, d: np.ndarray) -> None:
        """As :meth:`set_disturbance`, with d read in place from the caller's float64 (nv,) array at every
        linearization (an observer's estimate, which its owner keeps finite): no copy or check per update."""
        self.stages.bind_disturbance(d)

    def control(self, q, v) -> np.ndarray:
        """(33): u = ID(q, v, a_0, f_0) - d at the measured state."""
        return self.stages.control(np.asarray(q, dtype=float), np.asarray(v, dtype=float), self.A[0],
                                   self.F[0] if self.nf else None)
