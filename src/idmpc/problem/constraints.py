"""General equality constraints C(t, q, v, a, u, f) = 0, eq. (14) / (22).

A constraint is evaluated batched over the K stages of the horizon:
``calc`` returns a (K, m) stack and ``calc_diff`` the Jacobian stacks
``Cq, Cv, Ca, Cu`` (each (K, m, n) in tangent coordinates, or ``None`` when C
does not depend on that variable). The constraint is imposed at every stage
i = 0..N-1; since q_0 and v_0 are fixed there, C must depend on a or u to be
well posed at stage 0.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np


class EqualityConstraint:
    """Base class. Subclasses set ``dim`` and implement :meth:`calc` and :meth:`calc_diff`."""

    dim: int = 0
    name = "constraint"

    def bind(self, robot) -> EqualityConstraint:
        """Check against ``robot``; return self."""
        return self

    def calc(self, t, q, v, a, u) -> np.ndarray:
        raise NotImplementedError

    def calc_diff(self, t, q, v, a, u) -> dict[str, np.ndarray | None]:
        raise NotImplementedError


def checked_rhs(name: str, b, dim: int):
    """The right-hand side b of a linear constraint or inequality, checked: None, a constant of shape
    (dim,) without NaN, or a callable b(t) returning that shape."""
    if b is None:
        return None
    if callable(b):
        b0 = np.asarray(b(0.0), dtype=float)
        if b0.shape != (dim,):
            raise ValueError(f"{name}: b(t) must return shape ({dim},), got {b0.shape}")
        return b
    b = np.asarray(b, dtype=float)
    if b.shape != (dim,):
        raise ValueError(f"{name}: b must have shape ({dim},), got {b.shape}")
    if np.isnan(b).any():
        raise ValueError(f"{name}: b contains NaN")
    return b


def linear_rows(name: str, A: dict, x: dict, b, t, dim: int) -> np.ndarray:
    """sum_k x_k A_kᵀ - b(t) over the stages (K, dim): the values of a linear constraint or inequality."""
    rhs = 0.0
    if callable(b):
        rhs = np.array([np.asarray(b(float(ti)), dtype=float) for ti in np.atleast_1d(t)])
        if np.isnan(rhs).any():
            raise ValueError(f"{name}: b(t) returned NaN")
    elif b is not None:
        rhs = b
    K = len(next(x[k] for k, m in A.items() if m is not None))
    out = -np.broadcast_to(rhs, (K, dim)).astype(float)
    for k, m in A.items():
        if m is not None:
            out = out + x[k] @ m.T
    return out


class LinearEqualityConstraint(EqualityConstraint):
    """``C = Aq q + Av v + Aa a + Au u - b(t)`` on a vector-space robot.

    Each ``A*`` is an (m, n) matrix or ``None``; ``b`` is an (m,) array, a callable
    ``t -> (m,)`` or ``None`` (zero).
    """

    name = "linear"

    def __init__(self, Aq=None, Av=None, Aa=None, Au=None, b: np.ndarray | Callable | None = None,
                 name: str | None = None):
        mats = {"q": Aq, "v": Av, "a": Aa, "u": Au}
        self.A = {k: (None if m is None else np.atleast_2d(np.asarray(m, dtype=float))) for k, m in mats.items()}
        dims = {m.shape[0] for m in self.A.values() if m is not None}
        if not dims:
            raise ValueError("a linear constraint needs at least one of Aq, Av, Aa, Au")
        if len(dims) != 1:
            raise ValueError(f"the matrices of a linear constraint must have the same number of rows, got {dims}")
        self.dim = dims.pop()
        if self.A["a"] is None and self.A["u"] is None:
            raise ValueError("the constraint must depend on a or u: q_0 and v_0 are fixed at stage 0")
        self.b = b
        if name:
            self.name = name

    def bind(self, robot):
        if self.A["q"] is not None and not robot.is_vector_space:
            raise ValueError(f"{self.name}: a linear constraint on q needs a vector-space robot")
        for k, m in self.A.items():
            if m is not None and m.shape[1] != robot.nv:
                raise ValueError(f"{self.name}: A{k} must have {robot.nv} columns, got {m.shape[1]}")
        self.b = checked_rhs(self.name, self.b, self.dim)
        return self

    def calc(self, t, q, v, a, u):
        return linear_rows(self.name, self.A, {"q": q, "v": v, "a": a, "u": u}, self.b, t, self.dim)

    def calc_diff(self, t, q, v, a, u):
        K = len(a)
        return {k: (None if m is None else np.broadcast_to(m, (K,) + m.shape)) for k, m in self.A.items()}


class TorqueEqualityConstraint(LinearEqualityConstraint):
    """Prescribe the generalized torque of some actuated joints: ``u_j = value(t)``.

    Example: a joint driven by a known, constant torque (a spring preload, a
    motor held at fixed current) while the others are optimised.
    ``joints`` are joint names or 0-based joint indices, like ``Robot``'s passive joints.
    """

    name = "torque_equality"

    def __init__(self, joints: Iterable[int | str], value: float | np.ndarray | Callable = 0.0):
        self.joints = list(joints) if not isinstance(joints, (str, int)) else [joints]
        self.value = value
        self.dim = len(self.joints)
        self.A = {"q": None, "v": None, "a": None, "u": None}
        self.b = None

    def bind(self, robot):
        jids = robot._resolve_joints(self.joints)
        dofs = []
        for jid in jids:
            j = robot.model.joints[jid]
            if j.nv != 1:
                raise ValueError(f"{self.name}: joint {robot.model.names[jid]!r} has {j.nv} dofs; only 1-dof joints")
            if j.idx_v in set(robot.passive_dofs):
                raise ValueError(f"{self.name}: joint {robot.model.names[jid]!r} is passive (its torque is zero already)")
            dofs.append(j.idx_v)
        Au = np.zeros((self.dim, robot.nv))
        Au[np.arange(self.dim), dofs] = 1.0
        self.A["u"] = Au
        value = self.value
        if callable(value):
            self.b = lambda t: np.broadcast_to(np.asarray(value(t), dtype=float), (self.dim,))
        else:
            self.b = np.broadcast_to(np.asarray(value, dtype=float), (self.dim,)).copy()
        return super().bind(robot)
