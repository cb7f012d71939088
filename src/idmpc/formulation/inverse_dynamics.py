"""The inverse-dynamics formulation of Section 3.1 (no contacts yet).

Decision variables, stage-major: U = (a_i, nu_i, mu_i), i = 0..N-1, with
a_i in R^nv the generalized acceleration, nu_i in R^np the multiplier of the
passive-torque constraint (21) and mu_i in R^m that of C (22).

Given U and the state x = (q_0, v_0), the residual F(U, x, t) is built as the
paper's TPBVP:

* rollout (31)-(32): v_{i+1} = v_i + a_i dtau, q_{i+1} = q_i ⊕ v_i dtau;
* u_i = ID(q_i, v_i, a_i) (19) by RNEA;
* beta_i = L_u^T + S̄ nu_i + C_u^T mu_i (29, with the typo of NOTES.md fixed);
* costates lambda (24)-(25) and gamma (26)-(27), backwards;
* F = [(28) L_a^T + gamma_{i+1} + M_i beta_i + C_a^T mu_i ; (21) S̄^T u_i ; (22) C_i].

The per-stage Pinocchio work is one ``computeRNEADerivatives`` call per stage
(or one call on the horizon model, see :mod:`.stage_dynamics`); everything else
is one numpy operation over the whole horizon. On a vector-space robot the
costate recursions are reverse cumulative sums; on a Lie group (floating base)
they use the Jacobians of delta through ``pin.dDifference``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..problem import Problem
from ..problem.costs import FusedQuadratic
from .base import Formulation, Trajectory
from .stage_dynamics import RNEADerivativesStack


def _revcumsum(x: np.ndarray) -> np.ndarray:
    """out[i] = sum_{k >= i} x[k] along axis 0."""
    return np.cumsum(x[::-1], axis=0)[::-1]


class InverseDynamicsFormulation(Formulation):
    """F(U, x, t) of the inverse-dynamics FHOCP, (20)-(22), (24)-(30)."""

    name = "id"

    def __init__(self, problem: Problem, backend: str = "auto"):
        super().__init__(problem)
        r = self.robot
        N, nv, nq = self.N, r.nv, r.nq
        self.nv, self.nq, self.np_ = nv, nq, r.n_passive
        self.m = problem.n_constraints
        self.nx = nv + self.np_ + self.m  # decision variables per stage
        self.dim = N * self.nx
        self.passive = r.passive_dofs
        self.vector_space = r.is_vector_space
        self.dyn = RNEADerivativesStack(r.model, N, backend=backend)
        self._data = r.create_data()
        # Preallocated buffers of the rollout.
        self._Q = np.zeros((N + 1, nq))
        self._V = np.zeros((N + 1, nv))
        # Cost terms: Euclidean ones fused per variable (one gradient call each),
        # Lie-group configuration terms (floating base) evaluated term by term.
        self._fused, self._other = _split_terms(problem.stage_cost, ("q", "v", "a", "u"))
        self._fused_T, self._other_T = _split_terms(problem.terminal_cost, ("q", "v"))
        p = self.passive
        contiguous = p.size > 0 and np.array_equal(p, np.arange(p[0], p[0] + p.size))
        self._psel = slice(int(p[0]), int(p[0]) + p.size) if contiguous else p
        self._lam = np.zeros((N, nv))
        # Fast path (vector-space robot, Euclidean costs, no general constraint):
        # closed-form rollout and costate sums as products with triangular matrices.
        self.fast = self.vector_space and not problem.constraints and not self._other and not self._other_T
        if self.fast:
            self._R = np.zeros((N + 2, nv))  # [a_0..a_{N-1}; v_0; q_0]
            self._XV = np.zeros((2 * (N + 1), nv))  # [v_0..v_N; q_0..q_N]
            self._G = np.zeros((N, nv))
            self._G3 = self._G[:N - 1, None, :]
            self._G2 = np.zeros((N, nv))
            self._G23 = self._G2[:N - 1, None, :]
            self._Bnu = np.zeros((self.nx, nv))  # beta += U_stage @ _Bnu adds S̄ nu_i
            self._Bnu[nv + np.arange(self.np_), self.passive] = 1.0
            self._Ba = np.zeros((self.nx, nv))
            self._Ba[np.arange(nv), np.arange(nv)] = 1.0
            self._Mb = np.zeros((N, 1, nv))
        self._init_time_data()

    # ------------------------------------------------------------------ pieces
    def unpack(self, U: np.ndarray):
        """Views (a, nu, mu) of U, shapes (N, nv), (N, np), (N, m)."""
        Us = U.reshape(self.N, self.nx)
        nv, npp = self.nv, self.np_
        return Us[:, :nv], Us[:, nv:nv + npp], Us[:, nv + npp:]

    def rollout(self, a: np.ndarray, dtau: float, q0: np.ndarray, v0: np.ndarray):
        """States (N+1, nq), (N+1, nv) from (31)-(32). Returns internal buffers."""
        Q, V = self._Q, self._V
        V[0] = v0
        np.multiply(a, dtau, out=V[1:])
        np.cumsum(V, axis=0, out=V)
        if self.vector_space:
            Q[0] = q0
            np.multiply(V[:-1], dtau, out=Q[1:])
            np.cumsum(Q, axis=0, out=Q)
        else:
            m = self.robot.model
            Q[0] = q0
            for i in range(self.N):
                Q[i + 1] = pin.integrate(m, Q[i], V[i] * dtau)
        return Q, V

    def _constraint_terms(self, ti, Q, V, a, u, mu):
        """C stack and the products C_x^T mu for x in q, v, a, u."""
        cons = self.problem.constraints
        C = np.concatenate([c.calc(ti, Q, V, a, u) for c in cons], axis=1)
        prods = {}
        k = 0
        for c in cons:
            J = c.calc_diff(ti, Q, V, a, u)
            mu_c = mu[:, k:k + c.dim]
            for var in ("q", "v", "a", "u"):
                if J.get(var) is not None:
                    p = np.einsum("kmi,km->ki", J[var], mu_c)
                    prods[var] = prods[var] + p if var in prods else p
            k += c.dim
        return C, prods

    def time_data(self, t):
        """Per-time constants, cached: dtau, stage times, references, fused offsets, fast-path matrices.

        With time-invariant references only dtau changes with t, and the
        matrices of the fast path are affine in dtau and dtau²: a cache miss
        (every update starts with two new times) costs a few small operations.
        """
        hit = self._ref_cache.get(("id", t))
        if hit is not None:
            return hit
        N = self.N
        if self._time_varying:
            dtau, ti, srefs, trefs = self.references(t)
            c = {k: f.offset(ti[:N]) for k, f in self._fused.items()}
            cT = {k: f.offset(ti[N:]) for k, f in self._fused_T.items()}
            cT = {k: (None if x is None else (x[0] if x.ndim == 2 else x)) for k, x in cT.items()}
        else:
            dtau = self.problem.horizon.length(t) / N
            ti = t + dtau * self._arange
            srefs, trefs, c, cT = self._static_srefs, self._static_trefs, self._static_c, self._static_cT
        fm = None
        if self.fast:
            K0, K1, K2, Kc0, Kc1 = self._fast_parts
            fm = (K0 + dtau * K1 + (dtau * dtau) * K2, Kc0 + dtau * Kc1)
        out = (dtau, ti, srefs, trefs, c, cT, fm)
        if len(self._ref_cache) > 8:
            self._ref_cache.clear()
        self._ref_cache[("id", t)] = out
        return out

    def _init_time_data(self):
        N = self.N
        terms = list(self.problem.stage_cost) + list(self.problem.terminal_cost)
        self._time_varying = any(t.time_varying for t in terms)
        self._arange = np.arange(N + 1, dtype=float)
        if not self._time_varying:
            zero = np.zeros(1)
            self._static_srefs = [t.reference(zero) for t in self.problem.stage_cost]
            self._static_trefs = [t.reference(zero) for t in self.problem.terminal_cost]
            self._static_c = {k: f.offset(zero) for k, f in self._fused.items()}
            self._static_cT = {k: f.offset(zero) for k, f in self._fused_T.items()}
        if self.fast:
            # K_roll @ [a; v_0; q_0] = [v_0..v_N; q_0..q_N], the closed form of (31)-(32):
            # v_i = v_0 + dtau sum_{j<i} a_j, q_i = q_0 + i dtau v_0 + dtau² sum_{k<i-1} (i-1-k) a_k.
            # K_costate @ [H_1..H_{N-1}; terminal] = lambda_1..lambda_N of (24)-(25), and
            # gamma_1..gamma_N of (26)-(27) with H = lambda_{i+1} + H_v,i:
            # x_i = terminal + dtau sum_{j >= i} H_j.
            i = np.arange(N + 1)[:, None]
            k = np.arange(N)[None, :]
            K0 = np.zeros((2 * (N + 1), N + 2))
            K1, K2 = np.zeros_like(K0), np.zeros_like(K0)
            K1[:N + 1, :N] = k < i
            K0[:N + 1, N] = 1.0
            K2[N + 1:, :N] = np.maximum(i - 1 - k, 0)
            K1[N + 1:, N] = i[:, 0]
            K0[N + 1:, N + 1] = 1.0
            Kc1 = np.triu(np.ones((N, N)))
            Kc1[:, N - 1] = 0.0
            Kc0 = np.zeros((N, N))
            Kc0[:, N - 1] = 1.0
            self._fast_parts = (K0, K1, K2, Kc0, Kc1)

    def _stage_gradient(self, var, x, rows, c, srefs):
        """Gradient of the stage cost in ``var`` at the stages ``rows`` (a slice), or None."""
        g = None
        f = self._fused.get(var)
        if f is not None:
            cr = c[var]
            g = f.gradient(x, None if cr is None else (cr[rows] if cr.ndim == 2 else cr))
        for j, term in self._other.get(var, ()):
            ref = srefs[j]
            gj = term.gradient(x, ref[rows] if ref.ndim == 2 else ref)
            g = gj if g is None else g + gj
        return g

    def _terminal_gradient(self, var, x, cT, trefs):
        g = np.zeros(x.shape[-1] if var != "q" else self.nv)
        f = self._fused_T.get(var)
        if f is not None:
            g = f.gradient(x, cT[var])
        for j, term in self._other_T.get(var, ()):
            g = g + term.gradient(x[None], trefs[j])[0]
        return g

    # ------------------------------------------------------------------ residual
    def residual(self, U, t, q0, v0):
        N, nv, npp = self.N, self.nv, self.np_
        Us = U.reshape(N, self.nx)
        a = Us[:, :nv]
        dtau, ti, srefs, trefs, c, cT, fm = self.time_data(t)
        if fm is not None:
            return self._residual_fast(Us, q0, v0, c, cT, fm)
        Q, V = self.rollout(a, dtau, q0, v0)
        Qs, Vs = Q[:N], V[:N]
        dyn = self.dyn
        dyn.compute(Qs, Vs, a)
        u = dyn.tau
        rows = slice(1, N)  # stages 1..N-1 carry the costate terms
        # (29): beta_i = L_u^T + S̄ nu_i + C_u^T mu_i
        beta = self._stage_gradient("u", u, slice(None), c, srefs)
        beta = np.zeros((N, nv)) if beta is None else beta
        if npp:
            beta[:, self._psel] += Us[:, nv:nv + npp]
        cons = self.problem.constraints
        if cons:
            C, Cmu = self._constraint_terms(ti[:N], Qs, Vs, a, u, Us[:, nv + npp:])
            if "u" in Cmu:
                beta += Cmu["u"]
        # H_q,i and H_v,i: the stage terms of (25) and (27) over dtau, i = 1..N-1
        b = beta[1:, None, :]
        Hq = np.matmul(b, dyn.dq[1:])[:, 0]
        Hv = np.matmul(b, dyn.dv[1:])[:, 0]
        g = self._stage_gradient("q", Qs[1:], rows, c, srefs)
        if g is not None:
            Hq += g
        g = self._stage_gradient("v", Vs[1:], rows, c, srefs)
        if g is not None:
            Hv += g
        if cons:
            if "q" in Cmu:
                Hq += Cmu["q"][1:]
            if "v" in Cmu:
                Hv += Cmu["v"][1:]
        phi_q = self._terminal_gradient("q", Q[N], cT, trefs)
        phi_v = self._terminal_gradient("v", V[N], cT, trefs)
        lam = self._lambdas(Q, phi_q, Hq, dtau)  # lam[k] = lambda_{k+1}
        F = np.empty((N, self.nx))
        Fa = F[:, :nv]
        # (27): gamma_i = gamma_{i+1} + dtau (lambda_{i+1} + H_v,i); Fa[k] holds gamma_{k+1}
        Hv += lam[1:]
        Hv *= dtau
        np.cumsum(Hv[::-1], axis=0, out=Fa[N - 2::-1] if N > 1 else Fa[:0])
        Fa[N - 1] = 0.0
        Fa += phi_v
        # (28): L_a^T + gamma_{i+1} + M_i beta_i + C_a^T mu_i
        Fa += np.matmul(beta[:, None, :], dyn.M)[:, 0]
        g = self._stage_gradient("a", a, slice(None), c, srefs)
        if g is not None:
            Fa += g
        if npp:
            F[:, nv:nv + npp] = u[:, self._psel]  # (21)
        if cons:
            if "a" in Cmu:
                Fa += Cmu["a"]
            F[:, nv + npp:] = C  # (22)
        return F.reshape(-1)

    def _residual_fast(self, Us, q0, v0, c, cT, fm):
        """The same residual on a vector space with Euclidean costs, in few numpy calls."""
        N, nv, npp = self.N, self.nv, self.np_
        K, Kc = fm
        R, XV, G, G2 = self._R, self._XV, self._G, self._G2
        np.matmul(Us, self._Ba, out=R[:N])  # a_i, contiguous
        R[N] = v0
        R[N + 1] = q0
        np.matmul(K, R, out=XV)  # (31)-(32)
        V, Q = XV[:N + 1], XV[N + 1:]
        a = R[:N]
        dyn = self.dyn
        dyn.compute(Q[:N], V[:N], a)
        u = dyn.tau
        f = self._fused
        # (29): beta_i = L_u^T + S̄ nu_i
        beta = np.matmul(Us, self._Bnu) if npp else np.zeros((N, nv))
        if "u" in f:
            beta += f["u"].gradient(u, c["u"])
        b = beta[1:, None, :]
        # (24)-(25): lambda from H_q,i = L_q + beta^T ID_q (i = 1..N-1) and phi_q
        np.matmul(b, dyn.dq[1:], out=self._G3)
        if "q" in f:
            cq = c["q"]
            G[:N - 1] += f["q"].gradient(Q[1:N], cq if cq is None or cq.ndim == 1 else cq[1:])
        fT = self._fused_T
        G[N - 1] = fT["q"].gradient(Q[N], cT["q"]) if "q" in fT else 0.0
        lam = np.matmul(Kc, G, out=self._lam)  # lam[k] = lambda_{k+1}
        # (26)-(27): gamma from H = lambda_{i+1} + L_v + beta^T ID_v and phi_v
        np.matmul(b, dyn.dv[1:], out=self._G23)
        if "v" in f:
            cv = c["v"]
            G2[:N - 1] += f["v"].gradient(V[1:N], cv if cv is None or cv.ndim == 1 else cv[1:])
        G2[:N - 1] += lam[1:]
        G2[N - 1] = fT["v"].gradient(V[N], cT["v"]) if "v" in fT else 0.0
        F = np.empty((N, self.nx))
        Fa = F[:, :nv]
        np.matmul(Kc, G2, out=Fa)  # gamma_{i+1}
        # (28): L_a^T + gamma_{i+1} + M_i beta_i
        Fa += np.matmul(beta[:, None, :], dyn.M, out=self._Mb)[:, 0]
        if "a" in f:
            Fa += f["a"].gradient(a, c["a"])
        if npp:
            F[:, nv:] = u[:, self._psel]  # (21)
        return F.reshape(-1)

    def _lambdas(self, Q, phi_q, Hq, dtau):
        """lam[k] = lambda_{k+1}, k = 0..N-1, from (24)-(25). Consumes Hq."""
        N = self.N
        lam = self._lam
        if self.vector_space:
            # delta(q+, q-) = q+ - q-: (24) lambda_N = phi_q, (25) lambda_i = lambda_{i+1} + dtau H_q,i
            Hq *= dtau
            if N > 1:
                np.cumsum(Hq[::-1], axis=0, out=lam[N - 2::-1])
            lam[N - 1] = 0.0
            lam += phi_q
            return lam
        m = self.robot.model
        # Jp[i] = d delta / d q+ (q_i, q_{i-1}), Jm[i] = d delta / d q- (q_i, q_{i-1}), i = 1..N
        Jp = [pin.dDifference(m, Q[i - 1], Q[i], pin.ARG1) for i in range(1, N + 1)]
        Jm = [pin.dDifference(m, Q[i - 1], Q[i], pin.ARG0) for i in range(1, N + 1)]
        lam[N - 1] = np.linalg.solve(Jp[N - 1].T, phi_q)
        for i in range(N - 1, 0, -1):  # lambda_i from lambda_{i+1}
            rhs = -Jm[i].T @ lam[i] + dtau * Hq[i - 1]
            lam[i - 1] = np.linalg.solve(Jp[i - 1].T, rhs)
        return lam

    # ------------------------------------------------------------------ outputs
    def control(self, U, q, v):
        """(33): u = ID(q, v, a_0) at the measured state."""
        a0 = np.ascontiguousarray(U[:self.nv])
        return pin.rnea(self.robot.model, self._data, q, v, a0).copy()

    def first_acceleration(self, U, q, v):
        return U[:self.nv].copy()

    def trajectory(self, U, t, q0, v0):
        N = self.N
        a, nu, mu = self.unpack(U)
        a = np.ascontiguousarray(a)
        dtau, ti, srefs, trefs = self.references(t)
        Q, V = (x.copy() for x in self.rollout(a, dtau, q0, v0))
        u = np.array([pin.rnea(self.robot.model, self._data, Q[i], V[i], a[i]) for i in range(N)])
        X = {"q": Q[:N], "v": V[:N], "a": a, "u": u}
        cost = sum(float(term.value(X[term.variable], srefs[j]).sum()) * dtau
                   for j, term in enumerate(self.problem.stage_cost))
        XN = {"q": Q[N:], "v": V[N:]}
        cost += sum(float(term.value(XN[term.variable], trefs[j]).sum())
                    for j, term in enumerate(self.problem.terminal_cost))
        return Trajectory(t=ti, q=Q, v=V, a=a, u=u, cost=cost)

    def split_residual_norms(self, F):
        F = F.reshape(self.N, self.nx)
        nv, npp = self.nv, self.np_
        return {"total": float(np.linalg.norm(F)),
                "stationarity": float(np.linalg.norm(F[:, :nv])),  # (28)
                "passive_torque": float(np.linalg.norm(F[:, nv:nv + npp])),  # (21)
                "constraint": float(np.linalg.norm(F[:, nv + npp:]))}  # (22)

    def planned_passive_torque(self, U, q, v):
        """|S̄ᵀ ID(q, v, a_0)|: the passive torque the solution asks for at the current state."""
        return self.control(U, q, v)[self.passive]


def _split_terms(cost, variables):
    """(fused Euclidean terms per variable, Lie-group terms per variable as (index, term))."""
    fused, other = {}, {}
    for var in variables:
        eu = [t for t in cost if t.variable == var and not t.lie_group]
        if eu:
            fused[var] = FusedQuadratic(eu)
        lie = [(j, t) for j, t in enumerate(cost) if t.variable == var and t.lie_group]
        if lie:
            other[var] = lie
    return fused, other
