"""The problem's inequality components g <= 0 at the N stages, with their Jacobians in z = (dq, dv, da, df).

The components (:mod:`idmpc.problem.inequalities`) give g(t, q, v, a, u, f) and its
partial Jacobians; in the inverse-dynamics problem the torque is not a variable but
u = ID(q, v, a, f) - d (19), so the total Jacobian in the stage's increments
z = (dq, dv, da, df) (tangent dq, as :class:`.model.StageModel`) is

    G_z = [G_q, G_v, G_a, G_f] + G_u Ju,

with ``Ju = [dID/dq, dID/dv, M, -J_cᵀ]`` the Jacobian that :meth:`.model.StageModel.linearize`
returns (d is constant). Nothing of ID is differentiated here.
"""

from __future__ import annotations

import numpy as np

from ..problem import Problem

__all__ = ["StageInequalities"]


def _times(t, K: int) -> np.ndarray:
    """The stage times as a (K,) array (a scalar broadcast)."""
    if isinstance(t, np.ndarray) and t.shape == (K,) and t.dtype == float:
        return t
    return np.broadcast_to(np.asarray(t, dtype=float), (K,))


class StageInequalities:
    """g (N, m) and G_z (N, m, nz), nz = 3 nv + n_f, of the problem's inequalities over N stages.

    Rows in the order of ``problem.inequalities``, each component's rows in its own order
    (``row_names``); ``slices[j]`` are component j's rows. ``U`` and ``Ju`` are the stage
    torques and their Jacobian from :class:`.model.StageModel` (``values`` / ``linearize``)
    at the same (Q, V, A, F).
    """

    def __init__(self, problem: Problem, N: int):
        self.problem, self.N = problem, N
        self.components = list(problem.inequalities)
        self.nv, self.nf = problem.robot.nv, problem.n_contact
        self.nz = 3 * self.nv + self.nf
        self.m = problem.n_inequalities
        self.slices, k = [], 0
        for g in self.components:
            self.slices.append(slice(k, k + g.dim))
            k += g.dim
        self.row_names = [f"{g.name}: {r}" for g in self.components for r in g.row_names]
        self.kinds = np.array([g.kind for g in self.components for _ in range(g.dim)], dtype=object)
        # the components of the state alone, which also bound the terminal state x_N (:meth:`terminal`)
        self.state_components = [g for g in self.components if set(g.variables) <= {"q", "v"}]
        self.m_terminal = sum(g.dim for g in self.state_components)
        self.cols = {"q": slice(0, self.nv), "v": slice(self.nv, 2 * self.nv), "a": slice(2 * self.nv, 3 * self.nv),
                     "f": slice(3 * self.nv, self.nz)}
        self._constant = [self._constant_blocks(g) if g.constant_jacobian else None for g in self.components]

    def _constant_blocks(self, g):
        """A constant Jacobian formed once: (the (q, v, a, f) blocks (m, nz), the u block): the u block as
        (dofs, scales) when each of its rows has at most one nonzero (G_u Ju is then a scaled selection of Ju's
        rows), as a matrix otherwise, None when g does not depend on u."""
        robot = self.problem.robot
        z = np.zeros((1, self.nv))
        J = g.calc_diff(np.zeros(1), robot.neutral()[None], z, z, z, np.zeros((1, self.nf)))
        C = np.zeros((g.dim, self.nz))
        for x, c in self.cols.items():
            if J.get(x) is not None:
                C[:, c] = J[x][0]
        Gu = None if J.get("u") is None else np.array(J["u"][0])
        if Gu is not None and np.all((Gu != 0).sum(axis=1) <= 1):
            dofs = np.argmax(Gu != 0, axis=1)
            Gu = (dofs, Gu[np.arange(g.dim), dofs][:, None])
        return C, Gu

    def values(self, t, Q, V, A, U, F) -> np.ndarray:
        """g at the stages, (K, m), K = len(A); ``t`` (K,) stage times."""
        K = len(A)
        F = np.zeros((K, 0)) if F is None or self.nf == 0 else F
        if not self.components:
            return np.zeros((K, 0))
        t = _times(t, K)
        return np.concatenate([g.calc(t, Q, V, A, U, F) for g in self.components], axis=1)

    def linearize(self, t, Q, V, A, U, F, Ju, out=None) -> tuple[np.ndarray, np.ndarray]:
        """(g (K, m), G_z (K, m, nz)) with ``Ju`` (K, nv, nz) the Jacobian of u = ID - d in z.

        ``out``: the (g, G_z) of an earlier call with the same K, filled again in place; the rows of
        the components with a constant Jacobian that does not depend on u are not written again (the
        caller may have changed them: they keep what it wrote)."""
        K, nv, nf = len(A), self.nv, self.nf
        F = np.zeros((K, 0)) if F is None or nf == 0 else F
        t = _times(t, K)
        first = out is None
        G, Gz = (np.empty((K, self.m)), np.empty((K, self.m, self.nz))) if first else out
        for g, rows, const in zip(self.components, self.slices, self._constant):
            G[:, rows] = g.calc(t, Q, V, A, U, F)
            if const is not None:
                C, Gu = const
                if Gu is None:
                    if first:
                        Gz[:, rows] = C
                elif isinstance(Gu, tuple) and not C.any():  # a scaled selection of Ju's rows
                    np.multiply(np.take(Ju, Gu[0], axis=1), Gu[1], out=Gz[:, rows])
                else:
                    Gz[:, rows] = C
                    if isinstance(Gu, tuple):
                        Gz[:, rows] += np.take(Ju, Gu[0], axis=1) * Gu[1]
                    else:
                        Gz[:, rows] += np.matmul(Gu, Ju)
                continue
            J = g.calc_diff(t, Q, V, A, U, F)
            Gz[:, rows] = 0.0
            for x, c in self.cols.items():
                if J.get(x) is not None:
                    Gz[:, rows, c] += J[x]
            if J.get("u") is not None:
                Gz[:, rows] += np.matmul(J["u"], Ju)
        return G, Gz

    def terminal(self, t: float, q, v) -> tuple[np.ndarray, np.ndarray]:
        """(g (m_T,), G_x (m_T, 2 nv)) of the components of (q, v) alone at the terminal state (q_N, v_N),
        G_x in (dq, dv) (tangent dq); the other components have no terminal rows."""
        nv = self.nv
        G, Gx = np.empty(self.m_terminal), np.zeros((self.m_terminal, 2 * nv))
        Q, V = np.asarray(q, dtype=float)[None], np.asarray(v, dtype=float)[None]
        z, f, tt = np.zeros((1, nv)), np.zeros((1, self.nf)), np.array([float(t)])
        k = 0
        for g in self.state_components:
            rows = slice(k, k + g.dim)
            G[rows] = g.calc(tt, Q, V, z, z, f)[0]
            J = g.calc_diff(tt, Q, V, z, z, f)
            if J.get("q") is not None:
                Gx[rows, :nv] = J["q"][0]
            if J.get("v") is not None:
                Gx[rows, nv:] = J["v"][0]
            k += g.dim
        return G, Gx
