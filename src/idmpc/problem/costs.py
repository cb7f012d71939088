"""Cost terms: phi(t, q, v) and L(t, q, v, a, u, f) as sums of weighted quadratic terms.

Every term is ``0.5 * r^T W r`` with a residual ``r`` of one variable against a
reference that may depend on time. Terms are evaluated *batched*: ``t`` is an
array of K stage times and the variable a ``(K, n)`` stack, so one numpy call
serves the whole horizon.

Weights are a scalar, a vector (diagonal) or a matrix (symmetric positive
semidefinite). References are ``None`` (zero), an array, or a callable
``reference(t) -> array``.

A :class:`Cost` also holds task-space terms (frame position, placement and velocity, centre of
mass), whose residual is a function of the kinematics (:mod:`.task_costs`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

Reference = None | np.ndarray | Callable[[float], np.ndarray]


def vectorized(reference: Callable) -> Callable:
    """Mark a reference callable as vectorized: it takes an array of K times and returns (K, n).

    A plain callable is called once per stage time (a Python call each); a
    vectorized one once per horizon, which matters in real-time loops::

        @vectorized
        def q_ref(t):  # t: (K,) -> (K, n)
            ...
    """
    reference.vectorized = True
    return reference

VARIABLES = ("q", "v", "a", "u", "f")


class Weight:
    """A scalar, diagonal or full weight, applied to stacks of row vectors."""

    def __init__(self, weight, n: int, what: str):
        w = np.asarray(weight, dtype=float)
        if not np.all(np.isfinite(w)):
            raise ValueError(f"{what}: weight contains NaN or inf")
        if w.ndim == 0:
            w = np.full(n, float(w))
        if w.ndim == 1:
            if w.shape != (n,):
                raise ValueError(f"{what}: weight vector must have {n} entries, got {w.shape[0]}")
            if np.any(w < 0):
                raise ValueError(f"{what}: weights must be nonnegative, got {w}")
            self.diag = w
            self.matrix = np.diag(w)
        elif w.ndim == 2:
            if w.shape != (n, n):
                raise ValueError(f"{what}: weight matrix must be {n}x{n}, got {w.shape}")
            if not np.allclose(w, w.T):
                raise ValueError(f"{what}: weight matrix must be symmetric")
            if np.linalg.eigvalsh(w).min() < -1e-12 * max(1.0, np.abs(w).max()):
                raise ValueError(f"{what}: weight matrix must be positive semidefinite")
            self.diag = np.diag(w).copy() if np.allclose(w, np.diag(np.diag(w))) else None
            self.matrix = w
        else:
            raise ValueError(f"{what}: weight must be a scalar, vector or matrix, got ndim={w.ndim}")

    def apply(self, r: np.ndarray) -> np.ndarray:
        """``W r`` for a (K, n) stack ``r`` (one numpy call)."""
        return r * self.diag if self.diag is not None else r @ self.matrix


class CostTerm:
    """``0.5 (x - x_ref(t))^T W (x - x_ref(t))`` on one variable ``x``.

    Parameters
    ----------
    variable : {"q", "v", "a", "u", "f"}
    weight : scalar, (n,) or (n, n)
    reference : None, array, or callable ``t -> array`` (or, marked with :func:`vectorized`,
        ``times (K,) -> (K, n)``)
    mode : {"difference", "coordinates"}
        Only for ``variable="q"`` on a Lie group (floating base):
        ``"difference"`` uses ``r = q ⊖ q_ref`` (tangent space, n = nv);
        ``"coordinates"`` uses the coordinate vector ``r = q - q_ref`` (n = nq), as the
        paper does for the quaternion, its gradient mapped to the tangent space.
    """

    def __init__(self, variable: str, weight, reference: Reference = None, mode: str = "difference",
                 name: str | None = None):
        if variable not in VARIABLES:
            raise ValueError(f"unknown cost variable {variable!r}; expected one of {VARIABLES}")
        if mode not in ("difference", "coordinates"):
            raise ValueError(f"mode must be 'difference' or 'coordinates', got {mode!r}")
        self.variable = variable
        self.mode = mode
        self.name = name or f"{variable}-cost"
        self._weight_in = weight
        self._reference_in = reference
        self.vectorized = False
        self.model = None
        self.lie_group = False

    # ------------------------------------------------------------------ binding
    def bind(self, robot, n: int) -> CostTerm:
        """Check sizes against ``robot`` (``n`` is the variable's dimension) and return self."""
        self.lie_group = self.variable == "q" and not robot.is_vector_space
        self.model = robot.model
        if self.variable == "q":
            n_res = robot.nq if (self.mode == "coordinates" or not self.lie_group) else robot.nv
            n_ref = robot.nq
        else:
            n_res = n_ref = n
        self.n = n_res
        self.weight = Weight(self._weight_in, n_res, self.name)
        ref = self._reference_in
        self.time_varying = callable(ref)
        if ref is None:
            self._ref = np.zeros(n_ref) if not (self.variable == "q" and self.lie_group) else pin.neutral(robot.model)
        elif callable(ref):
            self._ref = ref
            self.vectorized = bool(getattr(ref, "vectorized", False))
            if self.vectorized:
                r0 = np.asarray(ref(np.zeros(2)), dtype=float)
                if r0.shape != (2, n_ref):
                    raise ValueError(f"{self.name}: a vectorized reference(t) must return shape (K, {n_ref}) for "
                                     f"K times, got {r0.shape} for K = 2")
            else:
                r0 = np.asarray(ref(0.0), dtype=float)
                if r0.shape != (n_ref,):
                    raise ValueError(f"{self.name}: reference(t) must return shape ({n_ref},), got {r0.shape}")
        else:
            r = np.asarray(ref, dtype=float)
            if r.shape != (n_ref,):
                raise ValueError(f"{self.name}: reference must have shape ({n_ref},), got {r.shape}")
            if not np.all(np.isfinite(r)):
                raise ValueError(f"{self.name}: reference contains NaN or inf")
            self._ref = r
        self.is_zero_reference = ref is None and not (self.variable == "q" and self.lie_group)
        return self

    def reference(self, t: np.ndarray) -> np.ndarray:
        """References at the K times ``t``: (K, n_ref), or (n_ref,) when constant."""
        if self.time_varying:
            if self.vectorized:
                return np.asarray(self._ref(np.atleast_1d(np.asarray(t, dtype=float))), dtype=float)
            return np.array([self._ref(float(ti)) for ti in np.atleast_1d(t)], dtype=float)
        return self._ref

    # ------------------------------------------------------------------ evaluation
    def residual(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        if self.is_zero_reference:
            return x
        if not self.lie_group or self.mode == "coordinates":
            return x - ref
        refs = np.broadcast_to(ref, x.shape)
        return np.array([pin.difference(self.model, r, xi) for r, xi in zip(refs, x)])

    def value(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Costs at the K stages, (K,)."""
        r = self.residual(x, ref)
        return 0.5 * np.einsum("ki,ki->k", r, self.weight.apply(r))

    def gradient(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Gradients in the variable's tangent space, (K, n_tangent)."""
        r = self.residual(x, ref)
        g = self.weight.apply(r)
        if not self.lie_group:
            return g
        refs = np.broadcast_to(ref, x.shape)
        if self.mode == "difference":
            # d(q ⊖ q_ref)/dq through Pinocchio's Jacobian of the difference.
            J = [pin.dDifference(self.model, r_, xi, pin.ARG1) for r_, xi in zip(refs, x)]
        else:
            # coordinates: chain rule through d q / d(tangent) at q (Pinocchio's tangent map).
            J = [pin.tangentMap(self.model, xi) for xi in x]
        return np.einsum("ki,kij->kj", g, np.array(J))

    def hessian(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Gauss-Newton Hessian, (n, n) for Euclidean terms (exact there)."""
        if self.lie_group:
            raise NotImplementedError("Hessian of a Lie-group configuration term")
        return self.weight.matrix

    def __repr__(self) -> str:
        return f"CostTerm({self.variable!r}, name={self.name!r})"


class Cost:
    """A sum of :class:`CostTerm` (quadratic in one variable, :attr:`terms`) and of task-space terms
    (:class:`~idmpc.problem.task_costs.TaskCostTerm`, on the kinematics, :attr:`tasks`); a stage cost L
    or a terminal cost phi. Iterating a Cost gives its :class:`CostTerm`."""

    def __init__(self, terms: list | None = None, terminal: bool = False):
        self.terminal = terminal
        self.terms: list[CostTerm] = []
        self.tasks: list = []
        for t in terms or []:
            self.add(t)

    def add(self, term) -> Cost:
        from .task_costs import TaskCostTerm

        if isinstance(term, TaskCostTerm):
            self.tasks.append(term)
            return self
        if not isinstance(term, CostTerm):
            raise TypeError(f"expected a CostTerm or a task-space term, got {type(term).__name__}")
        if self.terminal and term.variable not in ("q", "v"):
            raise ValueError(f"a terminal cost phi(t, q, v) cannot have a {term.variable!r} term")
        self.terms.append(term)
        return self

    # convenience builders, chaining
    def configuration(self, weight, reference: Reference = None, mode: str = "difference") -> Cost:
        return self.add(CostTerm("q", weight, reference, mode=mode, name="configuration"))

    def velocity(self, weight, reference: Reference = None) -> Cost:
        return self.add(CostTerm("v", weight, reference, name="velocity"))

    def acceleration(self, weight, reference: Reference = None) -> Cost:
        return self.add(CostTerm("a", weight, reference, name="acceleration"))

    def torque(self, weight, reference: Reference = None) -> Cost:
        return self.add(CostTerm("u", weight, reference, name="torque"))

    def contact_force(self, weight, reference: Reference = None) -> Cost:
        return self.add(CostTerm("f", weight, reference, name="contact_force"))

    def frame_position(self, frame: str, weight, reference: Reference = None) -> Cost:
        """0.5 |p_frame(q) - p_ref|²_W (:class:`~idmpc.problem.task_costs.FramePositionCost`)."""
        from .task_costs import FramePositionCost

        return self.add(FramePositionCost(frame, weight, reference))

    def frame_placement(self, frame: str, weight, reference=None) -> Cost:
        """0.5 |log6(M_ref⁻¹ M_frame(q))|²_W (:class:`~idmpc.problem.task_costs.FramePlacementCost`)."""
        from .task_costs import FramePlacementCost

        return self.add(FramePlacementCost(frame, weight, reference))

    def frame_velocity(self, frame: str, weight, reference: Reference = None, part: str = "linear",
                       reference_frame: str = "world_aligned") -> Cost:
        """0.5 |v_frame(q, v) - v_ref|²_W (:class:`~idmpc.problem.task_costs.FrameVelocityCost`)."""
        from .task_costs import FrameVelocityCost

        return self.add(FrameVelocityCost(frame, weight, reference, part=part, reference_frame=reference_frame))

    def center_of_mass(self, weight, reference: Reference = None) -> Cost:
        """0.5 |c(q) - c_ref|²_W (:class:`~idmpc.problem.task_costs.CenterOfMassCost`)."""
        from .task_costs import CenterOfMassCost

        return self.add(CenterOfMassCost(weight, reference))

    def center_of_mass_velocity(self, weight, reference: Reference = None) -> Cost:
        """0.5 |ċ(q, v) - ċ_ref|²_W (:class:`~idmpc.problem.task_costs.CenterOfMassVelocityCost`)."""
        from .task_costs import CenterOfMassVelocityCost

        return self.add(CenterOfMassVelocityCost(weight, reference))

    def centroidal_momentum(self, weight, reference: Reference = None, part: str = "spatial") -> Cost:
        """0.5 |h_G(q, v) - h_ref|²_W (:class:`~idmpc.problem.task_costs.CentroidalMomentumCost`)."""
        from .task_costs import CentroidalMomentumCost

        return self.add(CentroidalMomentumCost(weight, reference, part=part))

    def bind(self, robot, dims: dict[str, int]) -> Cost:
        for term in self.tasks:
            term.bind(robot)
        for term in self.terms:
            if term.variable not in dims:
                raise ValueError(f"{term.name}: the problem has no variable {term.variable!r} "
                                 f"(contact forces need contacts)")
            term.bind(robot, dims[term.variable])
        return self

    def uses(self, variable: str) -> bool:
        return any(t.variable == variable for t in self.terms)

    def __iter__(self):
        return iter(self.terms)

    def __len__(self) -> int:
        return len(self.terms)


class FusedQuadratic:
    """The Euclidean terms of one variable summed into one: gradient ``W x - c(t)``.

    ``W = sum_j W_j`` and ``c(t) = sum_j W_j r_j(t)``, so the gradient of any number
    of terms on the same variable costs one or two numpy calls over the horizon.
    """

    def __init__(self, terms: list[CostTerm]):
        if not terms or any(t.lie_group for t in terms):
            raise ValueError("FusedQuadratic takes Euclidean terms only")
        self.terms = terms
        diag = all(t.weight.diag is not None for t in terms)
        self.w = sum(t.weight.diag for t in terms) if diag else None
        self.W = sum(t.weight.matrix for t in terms)
        self.time_varying = any(t.time_varying for t in terms)
        self.zero_offset = all(t.is_zero_reference or (not t.time_varying and not np.any(t._ref)) for t in terms)

    def offset(self, times: np.ndarray) -> np.ndarray | None:
        """``c`` at the given times: None (zero), (n,) when constant, else (K, n)."""
        if self.zero_offset:
            return None
        return sum(t.weight.apply(np.asarray(t.reference(times))) for t in self.terms)

    def gradient(self, x: np.ndarray, c: np.ndarray | None) -> np.ndarray:
        g = x * self.w if self.w is not None else x @ self.W
        if c is not None:
            g -= c
        return g

    def value(self, x: np.ndarray, times: np.ndarray) -> np.ndarray:
        return sum(t.value(x, t.reference(times)) for t in self.terms)
