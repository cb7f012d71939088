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
        self._stage_terms = {k: [(j, t) for j, t in enumerate(problem.stage_cost) if t.variable == k]
                             for k in ("q", "v", "a", "u")}
        self._terminal_terms = {k: [(j, t) for j, t in enumerate(problem.terminal_cost) if t.variable == k]
                                for k in ("q", "v")}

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

    def _cost_gradients(self, terms, X: dict, refs: list, n: int):
        """Sum of the gradients of the terms of each variable: dict var -> (K, nv) or 0."""
        out = {}
        for var, lst in terms.items():
            g = 0.0
            for j, term in lst:
                g = g + term.gradient(X[var], refs[j])
            out[var] = g
        return out

    def _constraint_terms(self, ti, Q, V, a, u, mu):
        """C stack and the products C_x^T mu for x in q, v, a, u."""
        cons = self.problem.constraints
        if not cons:
            return None, {}
        C = np.concatenate([c.calc(ti, Q, V, a, u) for c in cons], axis=1)
        prods = {"q": 0.0, "v": 0.0, "a": 0.0, "u": 0.0}
        k = 0
        for c in cons:
            J = c.calc_diff(ti, Q, V, a, u)
            mu_c = mu[:, k:k + c.dim]
            for var in prods:
                if J.get(var) is not None:
                    prods[var] = prods[var] + np.einsum("kmi,km->ki", J[var], mu_c)
            k += c.dim
        return C, prods

    # ------------------------------------------------------------------ residual
    def residual(self, U, t, q0, v0):
        N, nv = self.N, self.nv
        a, nu, mu = self.unpack(U)
        dtau, ti, srefs, trefs = self.references(t)
        Q, V = self.rollout(a, dtau, q0, v0)
        Qs, Vs = Q[:N], V[:N]
        dyn = self.dyn
        dyn.compute(Qs, Vs, a)
        u = dyn.tau
        X = {"q": Qs, "v": Vs, "a": a, "u": u}
        Lx = self._cost_gradients(self._stage_terms, X, srefs, nv)
        C, Cmu = self._constraint_terms(ti[:N], Qs, Vs, a, u, mu)
        # (29): beta_i = L_u^T + S̄ nu_i + C_u^T mu_i
        beta = np.zeros((N, nv)) + Lx["u"]
        if self.np_:
            beta[:, self.passive] += nu
        if C is not None:
            beta = beta + Cmu["u"]
        # H_q, H_v: the stage terms of (25) and (27) divided by dtau, stages 1..N-1
        b = beta[1:, None, :]
        Hq = (b @ dyn.dq[1:])[:, 0] + (Lx["q"][1:] if np.ndim(Lx["q"]) else 0.0)
        Hv = (b @ dyn.dv[1:])[:, 0] + (Lx["v"][1:] if np.ndim(Lx["v"]) else 0.0)
        if C is not None:
            Hq = Hq + (Cmu["q"][1:] if np.ndim(Cmu["q"]) else 0.0)
            Hv = Hv + (Cmu["v"][1:] if np.ndim(Cmu["v"]) else 0.0)
        # terminal cost gradients
        XN = {"q": Q[N:], "v": V[N:]}
        phi = self._cost_gradients(self._terminal_terms, XN, trefs, nv)
        phi_q = phi["q"][0] if np.ndim(phi["q"]) else np.zeros(nv)
        phi_v = phi["v"][0] if np.ndim(phi["v"]) else np.zeros(nv)
        # costates lam[k] = lambda_{k+1}, gam[k] = gamma_{k+1}, k = 0..N-1
        lam = self._lambdas(Q, phi_q, Hq, dtau)
        gam = np.empty((N, nv))
        gam[N - 1] = phi_v
        if N > 1:
            # (27): gamma_i = gamma_{i+1} + dtau (lambda_{i+1} + H_v,i), i = 1..N-1
            gam[:N - 1] = phi_v + dtau * _revcumsum(lam[1:] + Hv)
        # (28): L_a^T + gamma_{i+1} + M_i beta_i + C_a^T mu_i
        Fa = gam + (beta[:, None, :] @ dyn.M)[:, 0] + Lx["a"]
        if C is not None and np.ndim(Cmu["a"]):
            Fa = Fa + Cmu["a"]
        F = np.empty((N, self.nx))
        F[:, :nv] = Fa
        if self.np_:
            F[:, nv:nv + self.np_] = u[:, self.passive]  # (21)
        if C is not None:
            F[:, nv + self.np_:] = C  # (22)
        return F.reshape(-1)

    def _lambdas(self, Q, phi_q, Hq, dtau):
        """lam[k] = lambda_{k+1}, k = 0..N-1, from (24)-(25)."""
        N, nv = self.N, self.nv
        lam = np.empty((N, nv))
        if self.vector_space:
            # delta(q+, q-) = q+ - q-: (24) lambda_N = phi_q, (25) lambda_i = lambda_{i+1} + dtau H_q,i
            lam[N - 1] = phi_q
            if N > 1:
                lam[:N - 1] = phi_q + dtau * _revcumsum(Hq)
            return lam
        m = self.robot.model
        # Jp[i] = d delta/d q+ (q_i, q_{i-1}), Jm[i] = d delta / d q- (q_i, q_{i-1}), i = 1..N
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

    def residual_components(self, U, t, q0, v0):
        F = self.residual(U, t, q0, v0).reshape(self.N, self.nx)
        nv, npp = self.nv, self.np_
        return {"total": float(np.linalg.norm(F)),
                "stationarity": float(np.linalg.norm(F[:, :nv])),
                "passive_torque": float(np.linalg.norm(F[:, nv:nv + npp])),
                "constraint": float(np.linalg.norm(F[:, nv + npp:]))}

    def planned_passive_torque(self, U, q, v):
        """|S̄ᵀ ID(q, v, a_0)|: the passive torque the solution asks for at the current state."""
        return self.control(U, q, v)[self.passive]
