"""C/GMRES (Ohtsuka 2004) on any :class:`~idmpc.formulation.Formulation`.

Continuation (35)-(36): instead of solving F(U, x, t) = 0 at every sampling time,
track its solution with

    dF/dU · U̇ = -dF/dx · ẋ - dF/dt - zeta F,        U(t + Δt) = U(t) + U̇ Δt,

where the products with the Jacobians are forward differences with increment h
and U̇ comes from kmax GMRES iterations. One update costs kmax + 3 evaluations of F.

Measured states. The continuation assumes that F(U, x, t) stays near 0: (35)
follows the solution along the model's ẋ, and its -zeta F term removes what is
left over. A measured state that jumps (measurement noise, a push, a model
mismatch) moves F by dF/dx · δx, which no ẋ predicted, at every update; with
zeta = 1 / Δt, (35)-(36) aim to cancel that jump within the next period.

Warm start. GMRES starts from the previous U̇ scaled by the c that minimises
|b - c dF/dU U̇_prev| (b the right-hand side of (35)). Along a smooth state
trajectory c is 1 and this is the usual warm start. Under measurement noise the
previous U̇ is mostly the term that cancelled the previous update's jump, which
(36) has already applied, and the new jump is independent of it: started from it
unscaled, kmax iterations have to undo it, the part they leave behind goes into
U and so into F, and F grows from update to update. With
the scaled start c falls towards 0 when U̇_prev does not help, and the initial
residual is no larger than that of either the zero start or U̇_prev. The product
dF/dU U̇_prev is the one the initial residual needs anyway: the scaling costs two
dot products and no evaluation of F.

Safeguard. When |F| at an update exceeds ``reconverge_residual`` (the jump was
too large for kmax iterations to follow), the update first re-converges
F(U, x, t) = 0 at the measured state by Newton-GMRES (:meth:`CGMRES.solve`, to
``reconverge_tol``, at most ``reconverge_max_iter`` iterations) and the
continuation goes on from the re-converged U (kept only if its |F| is smaller).
Below the threshold an update costs nothing more (|F| is computed anyway). At an
update where it runs, each Newton iteration costs up to 5 restarts of up to
min(dim U, 200) GMRES iterations, 2 evaluations of F each (central differences),
plus up to 20 evaluations of its backtracking, and one more evaluation of F
afterwards: hundreds of evaluations, against kmax + 3 for a plain update.
It keeps the continuation from diverging after a large jump; it does not keep
that update within a sampling period.
``UpdateInfo.reconverge_iterations`` and ``CGMRES.n_reconvergences`` count it.

The solver follows jaxopt's shape: :meth:`CGMRES.init` returns the starting
state (Newton-GMRES at t0), :meth:`CGMRES.update` advances one sampling period
and returns the torque to apply, :meth:`CGMRES.solve` converges the FHOCP at a
fixed state and time.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass

import numpy as np
import pinocchio as pin

from ..formulation import Formulation
from .base import SettingsCheck, SolverDivergedError, SolveResult
from .gmres import gmres

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CGMRESSettings:
    """Settings of C/GMRES, validated on construction.

    kmax: GMRES iterations per update. h: forward-difference increment.
    sampling_period: Δt of (36). zeta: stabilisation of (35), default 1 / Δt.
    delay_compensation: apply (34) with t_app - t = ``delay`` (default one period).
    init_tol / init_max_iter: Newton-GMRES of the initial solution at t0, stopped
    when |F| <= init_tol. warm_start: GMRES's start at an update, "scaled" (c U̇_prev, module
    docstring), "previous" (U̇_prev, the usual warm start) or "zero" (one evaluation of F fewer).
    reconverge_residual: |F| above which an update first
    re-converges the solution at the measured state by Newton-GMRES, to
    reconverge_tol in at most reconverge_max_iter iterations (None: never).
    max_residual: |F| above which an update raises :class:`SolverDivergedError`
    (checked after the safeguard). record_components: also keep the norms of the
    residual's blocks at each update (``UpdateInfo.components``).
    """

    kmax: int = 5
    h: float = 1e-8
    sampling_period: float = 1e-3
    zeta: float | None = None
    delay_compensation: bool = False
    delay: float | None = None
    init_tol: float = 1e-8
    init_max_iter: int = 50
    warm_start: str = "scaled"
    reconverge_residual: float | None = 10.0
    reconverge_tol: float = 1e-3
    reconverge_max_iter: int = 10
    max_residual: float = 1e6
    record_components: bool = False

    def __post_init__(self):
        check = SettingsCheck(self, "C/GMRES")
        check.integer("kmax", 1)
        check.positive("h", "sampling_period", "init_tol", "max_residual", "reconverge_tol")
        check.positive("zeta", "reconverge_residual", optional=True)
        check.nonnegative("delay", optional=True)
        check.integer("init_max_iter", 0)
        check.integer("reconverge_max_iter", 1)
        check.choice("warm_start", ("scaled", "previous", "zero"))
        if self.reconverge_residual is not None and self.reconverge_tol >= self.reconverge_residual:
            check.bad("reconverge_tol", f"must be below reconverge_residual = {self.reconverge_residual!r}")

    @property
    def zeta_value(self) -> float:
        return 1.0 / self.sampling_period if self.zeta is None else float(self.zeta)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["zeta"] = self.zeta_value
        return d


@dataclass
class UpdateInfo:
    """Diagnostics of the last :meth:`CGMRES.update`."""

    residual_norm: float  # |F(U(t), x(t), t)|: the optimality error at this update
    gmres_residual: float
    gmres_iterations: int
    components: dict | None = None  # block norms of F, with settings.record_components
    reconverge_iterations: int = 0  # Newton-GMRES iterations of the safeguard at this update
    warm_start_scale: float = 1.0  # the c of GMRES's start c U̇_prev (module docstring)


class CGMRES:
    """The C/GMRES method on a formulation. See the module docstring."""

    def __init__(self, formulation: Formulation, settings: CGMRESSettings | None = None, **kwargs):
        if settings is None:
            settings = CGMRESSettings(**kwargs)
        elif kwargs:
            raise TypeError("pass either settings or keyword settings, not both")
        ineq = getattr(getattr(formulation, "problem", None), "inequalities", ())
        if ineq:
            # C/GMRES solves the equality-constrained optimality conditions F(U) = 0 by continuation; it has no
            # treatment of inequalities (no barrier in F, no active set)
            raise NotImplementedError(
                f"CGMRES: C/GMRES does not take inequality constraints (the problem has "
                f"{', '.join(g.name for g in ineq)}); use NewtonRiccati, the interior-point Newton/Riccati solver "
                "(on the command line: --controller newton), or drop the inequalities")
        self.formulation = formulation
        self.settings = settings
        self.robot = formulation.robot
        self._data = self.robot.create_data()
        self._mask = np.zeros(self.robot.nv)
        self._mask[self.robot.actuated_dofs] = 1.0
        self.U = formulation.initial_guess()
        self.Udot = np.zeros_like(self.U)
        self.u = np.zeros(self.robot.nv)  # last torque output
        self.t = 0.0
        self.n_updates = 0
        self.n_reconvergences = 0  # updates at which the safeguard ran
        self.info: UpdateInfo | None = None
        self.n_evaluations = 0
        self._qshape, self._vshape = (self.robot.nq,), (self.robot.nv,)
        self._refresh_disturbance = None  # the formulation's, once a disturbance is bound (bind_disturbance)

    # ------------------------------------------------------------------ helpers
    def _F(self, U, t, q, v):
        self.n_evaluations += 1
        return self.formulation.residual(U, t, q, v)

    def _check_state(self, q, v):
        # Fast path of the check on the hot path: one dot product each catches NaN
        # and inf; anything unusual goes through the full check and its message.
        if (type(q) is np.ndarray and type(v) is np.ndarray and q.shape == self._qshape and v.shape == self._vshape
                and q.dtype == np.float64 and v.dtype == np.float64 and math.isfinite(float(q @ q) + float(v @ v))):
            return q, v
        return self.robot.check_state(q, v)

    # ------------------------------------------------------------------ API
    def init(self, t0: float, q0, v0, U0: np.ndarray | None = None) -> SolveResult:
        """Initial solution at (t0, x0) by Newton-GMRES, to ``settings.init_tol``.

        Also compiles (or loads from numba's on-disk cache) every kernel :meth:`update` calls,
        so that the first update of a closed loop pays no compilation."""
        q0, v0 = self._check_state(q0, v0)
        res = self.solve(t0, q0, v0, U0=U0, tol=self.settings.init_tol, max_iter=self.settings.init_max_iter)
        if not res.converged:
            log.warning("C/GMRES init: Newton-GMRES stopped at |F| = %.3e > tol %.1e after %d iterations",
                        res.residual_norm, self.settings.init_tol, res.iterations)
        self.U = res.U.copy()
        self.Udot = np.zeros_like(self.U)
        self.t = float(t0)
        self.n_updates = 0
        self.u = self.formulation.control(self.U, q0, v0)
        # GMRES of the updates' size on the identity: its kernels compiled (or loaded from numba's
        # on-disk cache) and its workspace allocated here, not in the first update
        gmres(lambda w: w, np.ones_like(self.U), np.zeros_like(self.U), self.settings.kmax)
        return res

    def solve(self, t: float, q, v, U0: np.ndarray | None = None, tol: float = 1e-8,
              max_iter: int = 50, kmax: int | None = None) -> SolveResult:
        """Converge F(U, x, t) = 0 at fixed (t, x) by Newton-GMRES.

        Directional derivatives are central differences with a scaled increment
        (accurate to ~1e-10 relative); GMRES (restarted, up to ``kmax`` = dim
        per restart) is stopped by the Eisenstat-Walker-type forcing term 1e-3.
        """
        q, v = self._check_state(q, v)
        if self._refresh_disturbance is not None:
            self._refresh_disturbance()
        f = self.formulation
        U = (self.U if U0 is None else np.asarray(U0, dtype=float)).copy()
        if U.shape != (f.dim,):
            raise ValueError(f"U0 must have shape ({f.dim},), got {U.shape}")
        kmax = kmax or min(f.dim, 200)
        F = self._F(U, t, q, v)
        fn = float(np.linalg.norm(F))
        it = 0
        while fn > tol and it < max_iter:
            if not np.isfinite(fn):
                break
            def matvec(w, U=U):
                wn = float(np.linalg.norm(w))
                eps = 1e-6 * (1.0 + float(np.linalg.norm(U))) / max(wn, 1e-300)
                return (self._F(U + eps * w, t, q, v) - self._F(U - eps * w, t, q, v)) / (2 * eps)
            dU = np.zeros_like(U)
            r = -F
            for _restart in range(5):
                dU, rn, _ = gmres(matvec, -F, dU, kmax, r0=r)
                if rn <= 1e-3 * fn:
                    break
                r = -F - matvec(dU)
            # backtracking on |F| keeps Newton from overshooting far from the solution
            step = 1.0
            for _ in range(20):
                Un = U + step * dU
                Fn = self._F(Un, t, q, v)
                fnn = float(np.linalg.norm(Fn))
                if np.isfinite(fnn) and fnn < fn:
                    break
                step *= 0.5
            U, F, fn = Un, Fn, fnn
            it += 1
        converged = bool(fn <= tol)
        msg = f"|F| = {fn:.3e} after {it} Newton-GMRES iterations" + ("" if converged else f" (tol {tol:.1e})")
        return SolveResult(U=U, converged=converged, iterations=it, residual_norm=fn, message=msg)

    def update(self, t: float, q, v) -> np.ndarray:
        """One sampling period of C/GMRES at the measured (q, v); returns the torque (33)."""
        s = self.settings
        q, v = self._check_state(q, v)
        if self._refresh_disturbance is not None:
            self._refresh_disturbance()
        f, m, h = self.formulation, self.robot.model, s.h
        U = self.U
        F0 = self._F(U, t, q, v)
        fn = float(np.sqrt(F0 @ F0))
        newton_iterations = 0
        if s.reconverge_residual is not None and math.isfinite(fn) and fn > s.reconverge_residual:
            # the safeguard (module docstring)
            res = self.solve(t, q, v, U0=U, tol=s.reconverge_tol, max_iter=s.reconverge_max_iter)
            log.debug("C/GMRES at t = %.4f s: |F| = %.3e > %.1e, re-converged by Newton-GMRES: %s",
                      t, fn, s.reconverge_residual, res.message)
            newton_iterations = res.iterations
            if res.residual_norm < fn:
                U = res.U
                F0 = self._F(U, t, q, v)
                fn = float(np.sqrt(F0 @ F0))
            self.n_reconvergences += 1
        # ẋ from the input actually applied: the passive joints receive no torque.
        vdot = f.state_derivative(U, q, v, self.u * self._mask)
        if self.robot.is_vector_space:
            qh = q + h * v
        else:
            qh = pin.integrate(m, q, h * v)
        vh = v + h * vdot
        th = t + h
        Fxt = self._F(U, th, qh, vh)
        if not math.isfinite(fn) or fn > s.max_residual:
            raise SolverDivergedError(
                f"C/GMRES diverged at t = {t:.4f} s (update {self.n_updates}): |F| = {fn:.3e}"
                f" > {s.max_residual:.1e}" if math.isfinite(fn) else
                f"C/GMRES diverged at t = {t:.4f} s (update {self.n_updates}): F is not finite",
                time=t, update=self.n_updates, residual_norm=fn)
        inv_h = 1.0 / h
        # (35): right-hand side -zeta F - (F(U, x + h ẋ, t + h) - F) / h
        b = (-s.zeta_value) * F0 - (Fxt - F0) * inv_h
        # GMRES's start c U̇_prev; "scaled": c = argmin |b - c A U̇_prev| (module docstring)
        Udot0 = self.Udot
        if s.warm_start == "zero":
            c, Udot0, r0 = 0.0, np.zeros_like(U), b
        else:
            AUdot0 = (self._F(U + h * Udot0, th, qh, vh) - Fxt) * inv_h
            c = 1.0
            if s.warm_start == "scaled":
                aa = float(AUdot0 @ AUdot0)
                c = float(AUdot0 @ b) / aa if aa > 0.0 and math.isfinite(aa) else 0.0
            Udot0, r0 = (c * Udot0, b - c * AUdot0) if c != 0.0 else (np.zeros_like(U), b)

        def matvec(w):
            return (self._F(U + h * w, th, qh, vh) - Fxt) * inv_h

        Udot, gres, k = gmres(matvec, b, Udot0, s.kmax, r0=r0)
        Unew = U + s.sampling_period * Udot  # (36)
        if not math.isfinite(float(Udot @ Udot)):
            raise SolverDivergedError(
                f"C/GMRES diverged at t = {t:.4f} s (update {self.n_updates}): the solution is not finite",
                time=t, update=self.n_updates, residual_norm=fn)
        self.U, self.Udot = Unew, Udot
        self.t = t + s.sampling_period
        self.n_updates += 1
        self.info = UpdateInfo(residual_norm=fn, gmres_residual=gres, gmres_iterations=k,
                               components=f.split_residual_norms(F0) if s.record_components else None,
                               reconverge_iterations=newton_iterations, warm_start_scale=c)
        self.u = self.control(q, v)
        return self.u

    def set_disturbance(self, d) -> None:
        """The constant generalized disturbance d (nv,) of the model from the next update on, u = ID - d
        (the formulation's ``set_disturbance``; None: none)."""
        self._disturbance_method("set_disturbance")(d)
        self._refresh_disturbance = None

    def bind_disturbance(self, d: np.ndarray) -> None:
        """As :meth:`set_disturbance`, with d read in place from the caller's float64 (nv,) array at the start
        of every update and solve (an observer's estimate, which its owner keeps finite): no copy, check or
        new object per update (the formulation's ``bind_disturbance``)."""
        self._disturbance_method("bind_disturbance")(d)
        self._refresh_disturbance = self.formulation.refresh_disturbance

    def _disturbance_method(self, name: str):
        """The formulation's method ``name`` of the disturbance; ``TypeError`` for one without a disturbance."""
        method = getattr(self.formulation, name, None)
        if method is None:
            raise TypeError(f"the {self.formulation.name!r} formulation does not take a disturbance "
                            "(the inverse-dynamics one does)")
        return method

    def control(self, q, v) -> np.ndarray:
        """(33), or (34)+(33) with delay compensation, from the current solution."""
        s = self.settings
        if s.delay_compensation:
            d = s.sampling_period if s.delay is None else s.delay
            a0 = self.formulation.first_acceleration(self.U, q, v)
            q = pin.integrate(self.robot.model, q, d * v)
            v = v + d * a0
        return self.formulation.control(self.U, q, v)
