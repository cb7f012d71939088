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
adjoint of the rollout (this is (B19)-(B27) with the typos of NOTES.md fixed):

    lambda_N = phi_q,  gamma_N = phi_v,
    w_i = l_a,i + gamma_{i+1},
    lambda_i = lambda_{i+1} + dtau (l_q,i + A_q,i^T w_i),                i = 1..N-1
    gamma_i  = gamma_{i+1} + dtau (lambda_{i+1} + l_v,i + A_v,i^T w_i),  i = 1..N-1
    F_u,i = S (l_tau,i + M_i^-1 w_i),   F_mu,i = C_i.

The per-stage Pinocchio work is one ``computeABADerivatives`` per stage, inside
the rollout (:class:`.aba_stack.ABADerivativesStack`). The costate recursion is
a linear recursion with stage-dependent matrices (unlike the ID formulation,
where it reduces to reverse cumulative sums): it is assembled as one batched
(N, 2nv, 2nv) transition stack and run as N matrix-vector products; every other
operation is one numpy call over the horizon. Vector-space robots only.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..problem import Problem
from .aba_stack import ABADerivativesStack
from .base import Formulation, Trajectory


class ForwardDynamicsFormulation(Formulation):
    """F(U, x, t) of the forward-dynamics FHOCP of Appendix B, U = (u_i, mu_i)."""

    name = "fd"

    def __init__(self, problem: Problem):
        super().__init__(problem)
        r = self.robot
        if not r.is_vector_space:
            raise NotImplementedError(
                f"ForwardDynamicsFormulation supports vector-space robots only (revolute/prismatic joints); "
                f"{r.name!r} has a Lie-group configuration (e.g. a floating base). The costates would need "
                f"the Jacobians of delta(q+, q-) (B24)-(B25), which are not implemented for FD.")
        N, nv, nq = self.N, r.nv, r.nq
        self.nv, self.nq = nv, nq
        self.nA = r.n_actuated
        self.m = problem.n_constraints
        self.nx = self.nA + self.m
        self.dim = N * self.nx
        self.actuated = r.actuated_dofs
        self.passive = r.passive_dofs
        self.dyn = ABADerivativesStack(r.model, N)
        self._data = r.create_data()
        self._tau = np.zeros((N, nv))
        # transition stack of the costate recursion, row-vector convention:
        # z_i = z_{i+1} @ G[i] + h[i], z = (lambda, gamma), G[i] = [[I, dtau I], [dtau A_q, I + dtau A_v]]
        self._G = np.zeros((N, 2 * nv, 2 * nv))
        self._G[:, np.arange(nv), np.arange(nv)] = 1.0
        self._Z = np.zeros((N, 2 * nv))
        self._eye = np.arange(nv)
        self._stage_terms = {k: [(j, t) for j, t in enumerate(problem.stage_cost) if t.variable == k]
                             for k in ("q", "v", "a", "u")}
        self._terminal_terms = {k: [(j, t) for j, t in enumerate(problem.terminal_cost) if t.variable == k]
                                for k in ("q", "v")}

    # ------------------------------------------------------------------ pieces
    def unpack(self, U: np.ndarray):
        """Views (u, mu) of U, shapes (N, nA), (N, m)."""
        Us = U.reshape(self.N, self.nx)
        return Us[:, :self.nA], Us[:, self.nA:]

    def torques(self, u: np.ndarray) -> np.ndarray:
        """Generalized torques S^T u_i, (N, nv) (an internal buffer)."""
        tau = self._tau
        tau[:, self.actuated] = u
        return tau

    def rollout(self, u: np.ndarray, dtau: float, q0: np.ndarray, v0: np.ndarray):
        """States (N+1, nq), (N+1, nv) and accelerations (N, nv); ABA derivatives in ``self.dyn``.
        Returns internal buffers."""
        Q, V = self.dyn.rollout(q0, v0, self.torques(u), dtau)
        return Q, V, self.dyn.a

    def _gradients(self, terms, X: dict, refs: list) -> dict:
        out = {}
        for var, lst in terms.items():
            g = 0.0
            for j, term in lst:
                g = g + term.gradient(X[var], refs[j])
            out[var] = g
        return out

    def _constraint_terms(self, ti, Q, V, a, tau, mu):
        """C stack and the products C_x^T mu for x in q, v, a, u (u = generalized torque)."""
        cons = self.problem.constraints
        if not cons:
            return None, {}
        C = np.concatenate([c.calc(ti, Q, V, a, tau) for c in cons], axis=1)
        prods = {"q": 0.0, "v": 0.0, "a": 0.0, "u": 0.0}
        k = 0
        for c in cons:
            J = c.calc_diff(ti, Q, V, a, tau)
            mu_c = mu[:, k:k + c.dim]
            for var in prods:
                if J.get(var) is not None:
                    prods[var] = prods[var] + np.einsum("kmi,km->ki", J[var], mu_c)
            k += c.dim
        return C, prods

    def sensitivities(self, U, t, q0, v0):
        """Rollout and stage sensitivities: (dtau, Q, V, a, tau, l, C, phi_q, phi_v) with
        l = {"q", "v", "a", "u"} -> (N, nv) arrays of L_x + C_x^T mu."""
        N, nv = self.N, self.nv
        u, mu = self.unpack(U)
        dtau, ti, srefs, trefs = self.references(t)
        Q, V, a = self.rollout(u, dtau, q0, v0)
        tau = self._tau
        Qs, Vs = Q[:N], V[:N]
        X = {"q": Qs, "v": Vs, "a": a, "u": tau}
        Lx = self._gradients(self._stage_terms, X, srefs)
        C, Cmu = self._constraint_terms(ti[:N], Qs, Vs, a, tau, mu)
        zero = np.zeros((N, nv))
        l = {}
        for k in ("q", "v", "a", "u"):
            g = Lx[k]
            if C is not None:
                g = g + Cmu[k]
            l[k] = zero if np.ndim(g) == 0 else np.broadcast_to(g, (N, nv))
        XN = {"q": Q[N:], "v": V[N:]}
        phi = self._gradients(self._terminal_terms, XN, trefs)
        phi_q = phi["q"][0] if np.ndim(phi["q"]) else np.zeros(nv)
        phi_v = phi["v"][0] if np.ndim(phi["v"]) else np.zeros(nv)
        return dtau, Q, V, a, tau, l, C, phi_q, phi_v

    # ------------------------------------------------------------------ residual
    def residual(self, U, t, q0, v0):
        N, nv, nA = self.N, self.nv, self.nA
        dtau, Q, V, a, tau, l, C, phi_q, phi_v = self.sensitivities(U, t, q0, v0)
        dyn = self.dyn
        la = l["a"]
        Z = self._Z  # Z[k] = (lambda_{k+1}, gamma_{k+1}), k = 0..N-1
        Z[N - 1, :nv] = phi_q
        Z[N - 1, nv:] = phi_v
        if N > 1:
            G = self._G
            np.multiply(dyn.dq[1:], dtau, out=G[1:, nv:, :nv])
            np.multiply(dyn.dv[1:], dtau, out=G[1:, nv:, nv:])
            G[1:, nv + self._eye, nv + self._eye] += 1.0
            G[1:, self._eye, nv + self._eye] = dtau
            # h[i] = dtau ([l_q, l_v] + l_a @ [A_q, A_v]), stages 1..N-1
            h = np.empty((N - 1, 2 * nv))
            h[:, :nv] = l["q"][1:] + (la[1:, None, :] @ dyn.dq[1:])[:, 0]
            h[:, nv:] = l["v"][1:] + (la[1:, None, :] @ dyn.dv[1:])[:, 0]
            h *= dtau
            mm = np.matmul
            for k in range(N - 2, -1, -1):  # z_{k+1} from z_{k+2}
                mm(Z[k + 1], G[k + 1], out=Z[k])
                Z[k] += h[k]
        w = la + Z[:, nv:]  # l_a,i + gamma_{i+1}
        Fu = l["u"] + (w[:, None, :] @ dyn.Minv)[:, 0]  # Minv is symmetric
        F = np.empty((N, self.nx))
        F[:, :nA] = Fu[:, self.actuated]
        if C is not None:
            F[:, nA:] = C
        return F.reshape(-1)

    def costates(self, U, t, q0, v0):
        """(lambda, gamma), each (N, nv): row k holds the costate of stage k+1 (diagnostics)."""
        self.residual(U, t, q0, v0)
        return self._Z[:, :self.nv].copy(), self._Z[:, self.nv:].copy()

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
        cost = sum(float(term.value(X[term.variable], srefs[j]).sum()) * dtau
                   for j, term in enumerate(self.problem.stage_cost))
        XN = {"q": Q[N:], "v": V[N:]}
        cost += sum(float(term.value(XN[term.variable], trefs[j]).sum())
                    for j, term in enumerate(self.problem.terminal_cost))
        return Trajectory(t=ti, q=Q, v=V, a=a, u=tau, cost=cost)

    def residual_components(self, U, t, q0, v0):
        F = self.residual(U, t, q0, v0).reshape(self.N, self.nx)
        nA = self.nA
        return {"total": float(np.linalg.norm(F)),
                "stationarity": float(np.linalg.norm(F[:, :nA])),
                "passive_torque": 0.0,
                "constraint": float(np.linalg.norm(F[:, nA:]))}

    def planned_passive_torque(self, U, q, v):
        """Always zero: the passive dofs have no decision variable in FD."""
        return np.zeros(self.robot.n_passive)
