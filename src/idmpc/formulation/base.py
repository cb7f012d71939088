"""What every formulation provides to the solvers: the optimality residual F(U, x, t)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..problem import Problem


def kernel_offsets(c: dict, cT: dict, N: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    """The compiled residuals' cost offsets from the fused ones (by variable, None when zero): C (R, 4, nv)
    of q, v, a, u (R = N if one varies over the stages, else 1) and CT (2, nv) of the terminal q, v."""
    R = N if any(x is not None and np.ndim(x) == 2 for x in c.values()) else 1
    C = np.zeros((R, 4, nv))
    for j, k in enumerate("qvau"):
        if c.get(k) is not None:
            C[:, j] = c[k]
    CT = np.zeros((2, nv))
    for j, k in enumerate("qv"):
        if cT.get(k) is not None:
            CT[j] = cT[k]
    return C, CT


@dataclass
class Trajectory:
    """A rolled-out horizon, for diagnostics and logs (not used on the hot path)."""

    t: np.ndarray  # (N+1,) stage times
    q: np.ndarray  # (N+1, nq)
    v: np.ndarray  # (N+1, nv)
    a: np.ndarray  # (N, nv)
    u: np.ndarray  # (N, nv) generalized torques
    cost: float


class Formulation(ABC):
    """F(U, x, t) = 0 characterises the solution U of the discretised FHOCP at state x."""

    name = "formulation"

    def __init__(self, problem: Problem):
        self.problem = problem
        self.robot = problem.robot
        self.N = problem.horizon.N
        self._ref_cache: dict[float, tuple] = {}

    #: size of U
    dim: int

    @abstractmethod
    def residual(self, U: np.ndarray, t: float, q0: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """F(U, x, t) for x = (q0, v0). Returns a new (dim,) array."""

    @abstractmethod
    def control(self, U: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The generalized torque (nv,) to apply at state (q, v) from the solution U."""

    @abstractmethod
    def first_acceleration(self, U: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The planned acceleration at stage 0 (used by the delay compensation (34))."""

    @abstractmethod
    def trajectory(self, U: np.ndarray, t: float, q0: np.ndarray, v0: np.ndarray) -> Trajectory:
        """The horizon that U describes."""

    def state_derivative(self, U: np.ndarray, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """v̇ of the plant model under the applied generalized torque ``tau``: FD(q, v, tau) by ABA.

        C/GMRES feeds (v, v̇) to the continuation (35) as ẋ. Formulations with
        contacts override this to include the planned contact forces.
        """
        data = self.__dict__.get("_sd_data")
        if data is None:
            data = self._sd_data = self.robot.create_data()
        return pin.aba(self.robot.model, data, q, v, tau)

    def horizon_cost(self, X: dict, XN: dict, dtau: float, srefs: list, trefs: list) -> float:
        """J of (15): sum_i L(t_i, ...) dtau + phi(t_N, q_N, v_N), for the stage stacks ``X`` and
        terminal stacks ``XN`` (variable name -> array) and the references of :meth:`references`."""
        cost = sum(float(term.value(X[term.variable], srefs[j]).sum()) * dtau
                   for j, term in enumerate(self.problem.stage_cost))
        return cost + sum(float(term.value(XN[term.variable], trefs[j]).sum())
                          for j, term in enumerate(self.problem.terminal_cost))

    def initial_guess(self) -> np.ndarray:
        return np.zeros(self.dim)

    def residual_components(self, U, t, q0, v0) -> dict[str, float]:
        """Norms of the residual's blocks (the whole residual under ``"total"``)."""
        return self.split_residual_norms(self.residual(U, t, q0, v0))

    def split_residual_norms(self, F: np.ndarray) -> dict[str, float]:
        """Norms of the blocks of an evaluated residual ``F``; ``"total"`` is |F|."""
        return {"total": float(np.linalg.norm(F))}

    # ------------------------------------------------------------------ times and references
    def stage_times(self, t: float) -> tuple[float, np.ndarray]:
        """``(dtau, t_i)`` with t_i = t + i dtau for i = 0..N (15)."""
        dtau = self.problem.horizon.length(t) / self.N
        return dtau, t + dtau * np.arange(self.N + 1)

    def references(self, t: float):
        """(dtau, stage times, stage references per term, terminal references per term), cached per t."""
        hit = self._ref_cache.get(t)
        if hit is not None:
            return hit
        dtau, ti = self.stage_times(t)
        stage = [term.reference(ti[:-1]) for term in self.problem.stage_cost]
        terminal = [term.reference(ti[-1:]) for term in self.problem.terminal_cost]
        terminal = [r[0] if r.ndim == 2 else r for r in terminal]
        if len(self._ref_cache) > 8:
            self._ref_cache.clear()
        out = (dtau, ti, stage, terminal)
        self._ref_cache[t] = out
        return out
