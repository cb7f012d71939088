"""The conventional forward-dynamics formulation of Appendix B (C/GMRES (FD)).

Decision variables, stage-major: U = (u_i, mu_i), i = 0..N-1, with u_i in
R^{n_A} the torques of the actuated joints only and mu_i in R^m the
multipliers of the general constraints C (B14). The generalized torque is
tau_i = S^T u_i (zero on the passive dofs), so no passive-torque constraint is
needed.

Given U and the state x = (q_0, v_0), the states are eliminated by the rollout
(B12)-(B13), explicit Euler as in the ID formulation,

    a_i = FD(q_i, v_i, S^T u_i),  v_{i+1} = v_i + a_i dtau,  q_{i+1} = q_i ⊕ v_i dtau,

and the acceleration penalty (40), 1/(2 dtau^2) |v_{i+1} - v_i|^2_Qa, equals
1/2 a_i^T Qa a_i: it is the Problem's "a" cost term evaluated at a_i = FD(...).
The "u" cost term applies to the generalized torque tau_i (n_v), so that one
Problem is one NLP in both formulations. Constraints C(t, q, v, a, u) are
evaluated with u = tau_i and a = a_i (chain rule through FD).

The residual is the gradient of the reduced Lagrangian
J + sum_i mu_i^T C_i dtau with respect to u_i, divided by dtau, stacked with C_i.
With the stage sensitivities l_x = L_x + C_x^T mu (x in q, v, a, tau) and
A_q, A_v, M^-1 the ABA derivatives, the costates of (B17) follow from the
adjoint of the rollout (this is (B19)-(B27); (B26) prints v_{i-1} where v_{N-1} is meant):

    lambda_N = phi_q,  gamma_N = phi_v,
    w_i = l_a,i + gamma_{i+1},
    lambda_i = lambda_{i+1} + dtau (l_q,i + A_q,i^T w_i),                i = 1..N-1
    gamma_i  = gamma_{i+1} + dtau (lambda_{i+1} + l_v,i + A_v,i^T w_i),  i = 1..N-1
    F_u,i = S (l_tau,i + M_i^-1 w_i),   F_mu,i = C_i.

Written in y_i = (lambda_{i+1}, w_i), i = 0..N-1, the recursion needs no
product with l_a: y_{N-1} = (phi_q, l_a,N-1 + phi_v) and, for i = N-1..1,

    y_{i-1} = y_i G_i + c_i,   G_i = [[I, dtau I], [dtau A_q,i, I + dtau A_v,i]],
    c_i = (dtau l_q,i, l_a,i-1 - l_a,i + dtau l_v,i)

(row vectors), and F_u,i = S (l_tau,i + M_i^-1 w_i).

The per-stage Pinocchio work is one ``computeABADerivatives`` per stage, inside
the rollout (:class:`.aba_stack.ABADerivativesStack`), followed by one compiled
call that copies its outputs and takes the Euler step.

With diagonal weights and no general constraint (the paper's setting, and
``idmpc bench``'s), everything after the rollout is one compiled call
(``costate_solver = "kernel"``, :func:`._fd_kernels.residual_diagonal`): the
recursion above with y_i G_i formed from w_i^T [A_q,i, A_v,i] only. Otherwise the
numpy path below is used. The costate recursion is
a linear recursion with stage-dependent matrices (unlike the ID formulation,
where it reduces to reverse cumulative sums), i.e. one unit block-bidiagonal
(triangular) system over the horizon. It is solved either as one banded
triangular solve (LAPACK ``dtbtrs``, bandwidth 4 nv - 1, one call) for small
nv, or as N - 1 products ``[y_i, 1] @ [[G_i], [c_i]]`` (one ``np.dot`` each)
for large nv, where the band solve does twice the flops of the dense products
at level-2 speed (see ``COSTATE_BAND_MAX_NV``). Every other operation is one
numpy call over the horizon. Vector-space robots only.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dtbtrs

from ..problem import Problem
from ..stage.constraints import stack_constraints
from ..problem.costs import FusedQuadratic
from ._fd_kernels import residual_diagonal, rollout_start
from .aba_stack import ABADerivativesStack
from .base import Formulation, Trajectory, kernel_offsets

#: nv up to which the costate system is solved by one banded triangular solve (else N - 1 products,
#: which are faster for larger nv)
COSTATE_BAND_MAX_NV = 6


def _strided(base: np.ndarray, offset: int, shape, strides) -> np.ndarray:
    """A view of the flat buffer ``base`` (any order, contiguous) at element ``offset``
    with element ``strides``."""
    flat = base.reshape(-1, order="A")
    last = offset + sum((n - 1) * st for n, st in zip(shape, strides))
    if not np.shares_memory(flat, base) or min(strides) < 0 or last >= flat.size:
        raise RuntimeError("internal: bad strided view")  # pragma: no cover
    it = base.itemsize
    return np.lib.stride_tricks.as_strided(flat[offset:], shape=shape, strides=tuple(it * s for s in strides))


class ForwardDynamicsFormulation(Formulation):
    """F(U, x, t) of the forward-dynamics FHOCP of Appendix B, U = (u_i, mu_i).

    ``costate_solver``: "kernel" (the whole residual after the rollout in one compiled
    call; diagonal weights and no constraint only), "band" (numpy, one LAPACK banded
    triangular solve), "loop" (numpy, N - 1 matrix-vector products) or "auto" (kernel
    when the problem allows it, else band when nv <= :data:`COSTATE_BAND_MAX_NV`, else loop).
    """

    name = "fd"

    def __init__(self, problem: Problem, costate_solver: str = "auto"):
        super().__init__(problem)
        r = self.robot
        if problem.has_task_costs:
            raise NotImplementedError("ForwardDynamicsFormulation: task-space cost terms (frame, centre of mass) are "
                                      "evaluated by the inverse-dynamics formulation and the Newton solver only")
        if not r.is_vector_space:
            raise NotImplementedError(
                f"ForwardDynamicsFormulation supports vector-space robots only (revolute/prismatic joints); "
                f"{r.name!r} has a Lie-group configuration (e.g. a floating base). The costates would need "
                f"the Jacobians of delta(q+, q-) (B24)-(B25), which are not implemented for FD.")
        if costate_solver not in ("auto", "kernel", "band", "loop"):
            raise ValueError(f"costate_solver must be 'auto', 'kernel', 'band' or 'loop', got {costate_solver!r}")
        N, nv, nq = self.N, r.nv, r.nq
        self.nv, self.nq = nv, nq
        self.nA = r.n_actuated
        self.m = problem.n_constraints
        self.nx = self.nA + self.m
        self.dim = N * self.nx
        self.actuated = r.actuated_dofs
        self.passive = r.passive_dofs
        act = self.actuated
        contiguous = act.size > 0 and np.array_equal(act, np.arange(act[0], act[0] + act.size))
        self._asel = slice(int(act[0]), int(act[0]) + act.size) if contiguous else act
        self.dyn = ABADerivativesStack(r.model, N)
        self._data = r.create_data()
        self._tau = np.zeros((N, nv))
        self._fused = {k: FusedQuadratic([t for t in problem.stage_cost if t.variable == k])
                       for k in ("q", "v", "a", "u") if any(t.variable == k for t in problem.stage_cost)}
        self._fused_T = {k: FusedQuadratic([t for t in problem.terminal_cost if t.variable == k])
                         for k in ("q", "v") if any(t.variable == k for t in problem.terminal_cost)}
        self._time_varying = any(f.time_varying for f in (*self._fused.values(), *self._fused_T.values()))
        self._arange = np.arange(N + 1, dtype=float)
        # Diagonal weights (zero where a variable has no term) allow the fast path of the residual.
        def diag(fused, k):
            f = fused.get(k)
            return np.zeros(nv) if f is None else f.w
        self._w = {k: diag(self._fused, k) for k in ("q", "v", "a", "u")}
        self._wT = {k: diag(self._fused_T, k) for k in ("q", "v")}
        self._wu_act = None if self._w["u"] is None else self._w["u"][act].copy()
        self._diag_qv = self._w["q"] is not None and self._w["v"] is not None
        self._wqv = np.concatenate([self._w["q"], self._w["v"]]) if self._diag_qv else None
        self._diag_T = self._wT["q"] is not None and self._wT["v"] is not None
        self._wqvT = np.concatenate([self._wT["q"], self._wT["v"]]) if self._diag_T else None
        kernel_ok = (not problem.constraints and self._diag_qv and self._diag_T and self._w["a"] is not None
                     and self._w["u"] is not None)
        if costate_solver == "kernel" and not kernel_ok:
            raise ValueError("costate_solver 'kernel' needs diagonal weights and no general constraint")
        if costate_solver == "auto":
            costate_solver = "kernel" if kernel_ok else ("band" if nv <= COSTATE_BAND_MAX_NV else "loop")
        self.costate_solver = costate_solver
        self._la = np.zeros((N, nv))
        self._static = None  # cost offsets, when the references do not depend on time
        if costate_solver == "kernel":
            w, wT = self._w, self._wT
            self._W = np.array([w["q"], w["v"], w["a"], w["u"], wT["q"], wT["v"]], dtype=float)
            self._act = np.ascontiguousarray(act, dtype=np.int64)
            self._Yk = np.zeros((N, 2 * nv))
        else:
            self._init_costate_buffers()

    def _init_costate_buffers(self):
        N, nv = self.N, self.nv
        s = 2 * nv
        if self.costate_solver == "band":
            # The costate system A Y = rhs, Y = (y_0..y_{N-1}): A is unit upper triangular with
            # blocks A[k, k+1] = -G_{k+1}^T. LAPACK upper band storage (Fortran order),
            # ab[kd + i - j, j] = A[i, j], puts G_{k+1}[c, r] = -A[s k + r, s (k+1) + c] at
            # element (kd - s + s (kd + 1)) + k s (kd + 1) + c kd + r: a view with unit inner stride.
            kd = 2 * s - 1
            ab = np.zeros((kd + 1, N * s), order="F")
            self._ab = ab
            if N > 1:
                S0 = s * (kd + 1)
                base = kd - s + s * (kd + 1)
                Gv = _strided(ab, base, (N - 1, s, s), (S0, kd, 1))  # Gv[k] = -G_{k+1}
                e = np.arange(nv)
                Gv[:, e, e] = -1.0  # the constant -I block
                self._band_A = Gv[:, nv:, :]  # -dtau [A_q, A_v] - [0, I]
                self._band_Adiag = _strided(ab, base + nv * kd + nv, (N - 1, nv), (S0, kd + 1))  # Gv[:, nv+j, nv+j]
                self._band_dt = _strided(ab, base + nv, (N - 1, nv), (S0, kd + 1))  # Gv[:, j, nv+j]
            self._rhs = np.zeros((N, s))
            self._rhs_T = self._rhs[N - 1]
        else:
            # [y_i, 1] @ Gaug[i] = y_{i-1}: Gaug[i] = [[G_i], [c_i]]
            Gaug = np.zeros((N, s + 1, s))
            e = np.arange(nv)
            Gaug[:, e, e] = 1.0
            self._Gaug = Gaug
            self._Y = np.zeros((N, s + 1))
            self._Y[:, s] = 1.0
            self._rhs = Gaug[1:, s, :]  # rows 0..N-2: c_1..c_{N-1}
            self._rhs_T = self._Y[N - 1, :s]
            st = Gaug.strides[0] // Gaug.itemsize
            self._G_A = Gaug[1:, nv:s, :]
            self._G_Adiag = _strided(Gaug, st + nv * s + nv, (N - 1, nv), (st, s + 1))  # Gaug[1:, nv+j, nv+j]
            self._G_dt = _strided(Gaug, st + nv, (N - 1, nv), (st, s + 1))  # Gaug[1:, j, nv+j]
            self._costate_loop = [(self._Y[i], Gaug[i], self._Y[i - 1, :s]) for i in range(N - 1, 0, -1)]

    # ------------------------------------------------------------------ pieces
    def unpack(self, U: np.ndarray):
        """Views (u, mu) of U, shapes (N, nA), (N, m)."""
        Us = U.reshape(self.N, self.nx)
        return Us[:, :self.nA], Us[:, self.nA:]

    def torques(self, u: np.ndarray) -> np.ndarray:
        """Generalized torques S^T u_i, (N, nv) (an internal buffer)."""
        tau = self._tau
        tau[:, self._asel] = u
        return tau

    def rollout(self, u: np.ndarray, dtau: float, q0: np.ndarray, v0: np.ndarray):
        """States (N+1, nq), (N+1, nv) and accelerations (N, nv); ABA derivatives in ``self.dyn``.
        Returns internal buffers (strided views)."""
        Q, V = self.dyn.rollout(q0, v0, self.torques(u), dtau)
        return Q, V, self.dyn.a

    def time_data(self, t):
        """Per-time constants, cached: (dtau, stage times, stage offsets c, terminal offsets cT,
        fast-path constants). Every update starts with two new times: with time-invariant
        references a miss costs a few small operations."""
        key = ("fd", t)
        hit = self._ref_cache.get(key)
        if hit is not None:
            return hit
        N = self.N
        dtau = self.problem.horizon.length(t) / N
        ti = t + dtau * self._arange
        if self._time_varying or self._static is None:
            offsets = self._offsets(ti)
            if not self._time_varying:
                self._static = offsets
        else:
            offsets = self._static
        c, cT, cqv, cqvT = offsets[:4]
        fast = {"cqvT": cqvT}
        if self.costate_solver == "kernel":
            fast["C"], fast["CT"] = offsets[4]
        if self._diag_qv:
            fast["wqv"] = dtau * self._wqv
            fast["cqv"] = None if cqv is None else dtau * cqv
        out = (dtau, ti, c, cT, fast)
        if len(self._ref_cache) > 8:
            self._ref_cache.clear()
        self._ref_cache[key] = out
        return out

    def _offsets(self, ti):
        """Cost offsets at the stage times ti: (c, cT, (c_q, c_v) at stages 1..N-1, (c_q, c_v) terminal)."""
        N, nv = self.N, self.nv
        times = ti[:N] if self._time_varying else ti[:1]
        c = {k: f.offset(times) for k, f in self._fused.items()}
        cT = {k: f.offset(ti[N:]) for k, f in self._fused_T.items()}
        cT = {k: (None if x is None else (x[0] if x.ndim == 2 else x)) for k, x in cT.items()}
        cq, cv = c.get("q"), c.get("v")
        cqv = None
        if cq is not None or cv is not None:  # (2nv,) or (N-1, 2nv)
            parts = [np.zeros(nv) if x is None else (x[1:] if x.ndim == 2 else x) for x in (cq, cv)]
            if parts[0].ndim != parts[1].ndim:
                parts = [np.broadcast_to(x, (N - 1, nv)) for x in parts]
            cqv = np.concatenate(parts, axis=-1)
        cqT, cvT = cT.get("q"), cT.get("v")
        cqvT = None if cqT is None and cvT is None else np.concatenate(
            [np.zeros(nv) if x is None else x for x in (cqT, cvT)])
        return c, cT, cqv, cqvT, kernel_offsets(c, cT, N, nv)  # the kernel's: C (R, 4, nv) of q, v, a, tau; CT

    def _grad(self, fused, var, x, c, out):
        """Cost gradient in ``var`` at the (K, n) stack x with offsets c, written into ``out``."""
        f = fused.get(var)
        if f is None:
            out[...] = 0.0
            return out
        if f.w is not None:
            np.multiply(x, f.w, out=out)
        else:
            np.matmul(x, f.W, out=out)
        if c is not None:
            out -= c
        return out

    # ------------------------------------------------------------------ residual
    def residual(self, U, t, q0, v0):
        N, nv, nA = self.N, self.nv, self.nA
        if self.costate_solver == "kernel":
            dtau, ti, c, cT, fast = self.time_data(t)
            Us = np.asarray(U, dtype=np.float64).reshape(N, self.nx)
            dyn = self.dyn
            q0, v0 = np.asarray(q0, dtype=np.float64), np.asarray(v0, dtype=np.float64)
            rollout_start(dyn.X, q0, v0, self._tau, Us, self._act)  # X[0] = x, tau_i = S^T u_i
            dyn.rollout_from_start(self._tau, dtau)  # (B12)-(B13) with the ABA derivatives
            F = np.empty((N, self.nx))
            residual_diagonal(dyn.X, dyn.dqv, dyn.Minv, Us, self._act, self._W, fast["C"], fast["CT"], dtau,
                              F, self._Yk, self._la)
            return F.reshape(-1)
        Us = U.reshape(N, self.nx)
        u = Us[:, :nA]
        dtau, ti, c, cT, fast = self.time_data(t)
        dyn = self.dyn
        tau = self._tau
        tau[:, self._asel] = u
        dyn.rollout(q0, v0, tau, dtau)
        X, a = dyn.X, dyn.a  # X rows [q_i, v_i, a_i]
        cons = self.problem.constraints
        Cmu = {}
        if cons:
            C, Cmu = stack_constraints(self.problem.constraints, ti[:N], dyn.Q[:N], dyn.V[:N], a, tau, Us[:, nA:])
        la = self._grad(self._fused, "a", a, c.get("a"), self._la)
        if "a" in Cmu:
            la += Cmu["a"]
        # Right-hand sides of the costate system: rows 0..N-2 hold c_1..c_{N-1},
        # c_i = (dtau l_q,i, dtau l_v,i + l_a,i-1 - l_a,i); the terminal row y_{N-1} = (phi_q, phi_v + l_a,N-1).
        rhs = self._rhs
        if N > 1:
            R = rhs[:N - 1]
            if self._diag_qv and "q" not in Cmu and "v" not in Cmu:
                np.multiply(X[1:N, :2 * nv], fast["wqv"], out=R)
                if fast["cqv"] is not None:
                    R -= fast["cqv"]
            else:
                for k, sl, x in (("q", slice(None, nv), X[1:N, :nv]), ("v", slice(nv, None), X[1:N, nv:2 * nv])):
                    ck = c.get(k)
                    self._grad(self._fused, k, x, None if ck is None else (ck[1:] if ck.ndim == 2 else ck),
                               R[:, sl])
                    if k in Cmu:
                        R[:, sl] += Cmu[k][1:]
                R *= dtau
            Rv = R[:, nv:]
            Rv += la[:N - 1]
            Rv -= la[1:]
        RT = self._rhs_T
        if self._diag_T:
            np.multiply(X[N, :2 * nv], self._wqvT, out=RT)
            if fast["cqvT"] is not None:
                RT -= fast["cqvT"]
        else:
            self._grad(self._fused_T, "q", X[N:, :nv], cT.get("q"), RT[None, :nv])
            self._grad(self._fused_T, "v", X[N:, nv:2 * nv], cT.get("v"), RT[None, nv:])
        RT[nv:] += la[N - 1]
        w = self._solve_costates(dyn, dtau)
        # F_u = S (l_tau + M^-1 w): M^-1 is symmetric, so (M^-1 w)[act] = w @ M^-1[:, :, act]
        F = np.empty((N, self.nx))
        sel = self._asel
        Fu = F[:, :nA]
        np.matmul(w[:, None, :], dyn.Minv[:, :, sel], out=Fu[:, None, :])
        if self._wu_act is not None and "u" not in Cmu:
            Fu += u * self._wu_act
            cu = c.get("u")
            if cu is not None:
                Fu -= cu[..., sel]
        else:
            lu = self._grad(self._fused, "u", tau, c.get("u"), np.empty((N, nv)))
            if "u" in Cmu:
                lu += Cmu["u"]
            Fu += lu[:, sel]
        if cons:
            F[:, nA:] = C
        return F.reshape(-1)

    def _solve_costates(self, dyn, dtau):
        """y_i = (lambda_{i+1}, w_i) from the right-hand sides in ``self._rhs``; returns w (N, nv) (a view)."""
        N, nv = self.N, self.nv
        if self.costate_solver == "band":
            if N > 1:
                A = self._band_A
                np.multiply(dyn.dqv[1:], -dtau, out=A)
                d = self._band_Adiag
                np.subtract(d, 1.0, out=d)
                self._band_dt[...] = -dtau
            y, info = dtbtrs(self._ab, self._rhs.reshape(-1), uplo="U", trans="N", diag="U")
            if info != 0:  # pragma: no cover - unit triangular: LAPACK only fails on bad arguments
                raise RuntimeError(f"dtbtrs failed with info = {info}")
            Y = y.reshape(N, 2 * nv)
            self._Ylast = Y
            return Y[:, nv:]
        if N > 1:
            np.multiply(dyn.dqv[1:], dtau, out=self._G_A)
            d = self._G_Adiag
            np.add(d, 1.0, out=d)
            self._G_dt[...] = dtau
            dot = np.dot
            for y, G, out in self._costate_loop:
                dot(y, G, out)
        return self._Y[:, nv:2 * nv]

    def costates(self, U, t, q0, v0):
        """(lambda, gamma), each (N, nv): row k holds the costate of stage k+1 (diagnostics)."""
        self.residual(U, t, q0, v0)
        nv = self.nv
        Y = {"band": getattr(self, "_Ylast", None), "kernel": getattr(self, "_Yk", None)}.get(self.costate_solver)
        if Y is None:
            Y = self._Y[:, :2 * nv]
        return Y[:, :nv].copy(), Y[:, nv:] - self._la  # gamma_{k+1} = w_k - l_a,k

    # ------------------------------------------------------------------ outputs
    def control(self, U, q, v):
        """The generalized torque S^T u_0 (zeros on the passive dofs)."""
        tau = np.zeros(self.nv)
        tau[self.actuated] = U[:self.nA]
        return tau

    def first_acceleration(self, U, q, v):
        return pin.aba(self.robot.model, self._data, q, v, self.control(U, q, v)).copy()

    def trajectory(self, U, t, q0, v0):
        N, nv, m = self.N, self.nv, self.robot.model
        u, mu = self.unpack(U)
        dtau, ti, srefs, trefs = self.references(t)
        tau = np.zeros((N, nv))
        tau[:, self.actuated] = u
        Q = np.zeros((N + 1, self.nq))
        V = np.zeros((N + 1, nv))
        a = np.zeros((N, nv))
        Q[0], V[0] = q0, v0
        for i in range(N):
            a[i] = pin.aba(m, self._data, Q[i], V[i], tau[i])
            Q[i + 1] = pin.integrate(m, Q[i], V[i] * dtau)
            V[i + 1] = V[i] + a[i] * dtau
        X = {"q": Q[:N], "v": V[:N], "a": a, "u": tau}
        cost = self.horizon_cost(X, {"q": Q[N:], "v": V[N:]}, dtau, srefs, trefs)
        return Trajectory(t=ti, q=Q, v=V, a=a, u=tau, cost=cost)

    def split_residual_norms(self, F):
        F = F.reshape(self.N, self.nx)
        nA = self.nA
        return {"total": float(np.linalg.norm(F)),
                "stationarity": float(np.linalg.norm(F[:, :nA])),
                "passive_torque": 0.0,
                "constraint": float(np.linalg.norm(F[:, nA:]))}
