"""Task-space cost terms: 0.5 r(q, v)ᵀ W r(q, v) with a residual r of the robot's kinematics.

Each term states its residual against a reference that may depend on time:

* :class:`FramePositionCost`: r = p_frame(q) - p_ref (world);
* :class:`FramePlacementCost`: r = log6(M_ref⁻¹ M_frame(q)) (the SE(3) log, local to the frame);
* :class:`FrameVelocityCost`: r = the frame's linear and/or angular velocity (world-aligned or local) - ref;
* :class:`CenterOfMassCost`: r = c(q) - c_ref;
* :class:`CenterOfMassVelocityCost`: r = ċ(q, v) - ċ_ref;
* :class:`CentroidalMomentumCost`: r = h_G(q, v) - h_ref, the centroidal momentum (linear, angular or both).

A term gives its residual and the residual's Jacobian in the tangent increments (dq, dv), q perturbed
as q ⊕ dq (``pinocchio.integrate``), from Pinocchio's kinematics computed once for all the terms by
:class:`idmpc.stage.TaskSpaceCosts` (which of them it needs: :attr:`TaskCostTerm.needs`): the frame
position and placement terms at the K stages at once (:meth:`TaskCostTerm.residual_batch`, on
:class:`idmpc.stage.task_space.HorizonKinematics`), the others per stage (:meth:`TaskCostTerm.residual`).
The solvers take from there the gradient Jᵀ W r and the Gauss-Newton Hessian Jᵀ W J.

References are an array (or, for a placement, a ``pinocchio.SE3`` or a 4x4 homogeneous matrix), or a
callable ``t -> reference``; a callable marked with :func:`idmpc.problem.vectorized` takes the K stage
times at once and returns the K references stacked. ``None``: zero (the identity for a placement).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .costs import Weight

__all__ = ["CenterOfMassCost", "CenterOfMassVelocityCost", "CentroidalMomentumCost", "FramePlacementCost", "FramePositionCost",
           "FrameVelocityCost", "TaskCostTerm"]

#: the kinematics a term reads from the stage pass (:class:`idmpc.stage.TaskSpaceCosts`)
KINEMATICS, VELOCITY, COM, CENTROIDAL = "kinematics", "velocity", "com", "centroidal"

_REFERENCE_FRAMES = {"world_aligned": pin.LOCAL_WORLD_ALIGNED, "local": pin.LOCAL}


def frame_index(robot, name) -> int:
    """The Pinocchio frame id of ``name``; an unknown name raises ``ValueError`` naming it and a few known frames."""
    model = robot.model
    if not isinstance(name, str):
        raise TypeError(f"a frame is named by a string, got {type(name).__name__}")
    if model.existFrame(name):
        return model.getFrameId(name)
    names = [f.name for f in model.frames if f.type in (pin.FrameType.OP_FRAME, pin.FrameType.BODY)]
    names = names or [f.name for f in model.frames]
    shown = ", ".join(names[-8:])
    more = f" (and {len(names) - 8} more)" if len(names) > 8 else ""
    raise ValueError(f"unknown frame {name!r} in robot {robot.name!r}; known frames include: {shown}{more}")


class TaskCostTerm:
    """``0.5 r(t, q, v)ᵀ W r(t, q, v)``, r of dimension :attr:`dim`, on the robot's kinematics.

    Subclasses set ``dim``, ``needs`` (the stage kinematics read), ``uses_velocity`` (whether r depends
    on v) and implement :meth:`residual` (per stage) or, with ``batched = True``, :meth:`residual_batch`
    (K stages at once). ``weight``: scalar, (dim,) or (dim, dim) symmetric positive
    semidefinite.
    """

    dim: int = 0
    needs: frozenset = frozenset()
    uses_velocity = False
    #: whether the term is evaluated for K stages at once (:meth:`residual_batch`) instead of per stage
    batched = False
    #: the shape of one reference
    ref_shape: tuple = ()

    def __init__(self, weight, reference=None, name: str | None = None):
        self._weight_in = weight
        self._reference_in = reference
        self.name = name or type(self).__name__
        self.time_varying = callable(reference)
        self.vectorized = bool(getattr(reference, "vectorized", False)) if self.time_varying else False
        self.bound = False

    # ------------------------------------------------------------------ binding
    def bind(self, robot) -> TaskCostTerm:
        """Check the weight and the reference against ``robot``; resolve the frame; return self."""
        self.model = robot.model
        self.nv = robot.nv
        self._bind_frame(robot)
        self.weight = Weight(self._weight_in, self.dim, self.name)
        ref = self._reference_in
        if ref is None:
            self._ref = self._zero_reference()
        elif self.time_varying:
            self._ref = ref
            if self.vectorized:
                r0 = self._convert_many(ref(np.zeros(2)), 2)
            else:
                r0 = self._convert(ref(0.0))
            if not np.all(np.isfinite(r0)):
                raise ValueError(f"{self.name}: reference(0) contains NaN or inf")
        else:
            self._ref = self._convert(ref)
            if not np.all(np.isfinite(self._ref)):
                raise ValueError(f"{self.name}: reference contains NaN or inf")
        self.bound = True
        return self

    def _bind_frame(self, robot) -> None:
        pass

    def _zero_reference(self) -> np.ndarray:
        return np.zeros(self.ref_shape)

    def _convert(self, r) -> np.ndarray:
        """One reference as an array of :attr:`ref_shape`, else ``ValueError`` naming the term."""
        a = np.asarray(r, dtype=float)
        if a.shape != self.ref_shape:
            raise ValueError(f"{self.name}: reference must have shape {self.ref_shape}, got {a.shape}")
        return a

    def _convert_many(self, r, K: int) -> np.ndarray:
        a = np.asarray(r, dtype=float)
        if a.shape != (K, *self.ref_shape):
            raise ValueError(f"{self.name}: a vectorized reference(t) must return shape (K, "
                             f"{', '.join(map(str, self.ref_shape))}) for K times, got {a.shape} for K = {K}")
        return a

    def references(self, times) -> np.ndarray:
        """The references at the K times: (K, *ref_shape)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        K = times.shape[0]
        if not self.time_varying:
            return np.broadcast_to(self._ref, (K, *self.ref_shape))
        if self.vectorized:
            return self._convert_many(self._ref(times), K)
        return np.array([self._convert(self._ref(float(t))) for t in times]).reshape(K, *self.ref_shape)

    # ------------------------------------------------------------------ evaluation
    def residual(self, kin, ref, jacobian: bool):
        """(r (dim,), J (dim, 2 nv) in (dq, dv) or None) from the stage kinematics ``kin``
        (:class:`idmpc.stage.task_space.StageKinematics`) and one reference."""
        raise NotImplementedError

    def residual_batch(self, hk, refs, r, J) -> None:
        """At K stages, from their frame placements and Jacobians ``hk``
        (:class:`idmpc.stage.task_space.HorizonKinematics`) and the K references, write r (K, dim) and, unless
        J is None, J (K, dim, 2 nv) in place (``batched`` terms)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


class _FrameTerm(TaskCostTerm):
    def __init__(self, frame: str, weight, reference=None, name: str | None = None):
        if not isinstance(frame, str):
            raise TypeError(f"a frame is named by a string, got {type(frame).__name__}")
        self.frame = frame
        super().__init__(weight, reference, name or f"{type(self).__name__}({frame})")

    def _bind_frame(self, robot) -> None:
        self.frame_id = frame_index(robot, self.frame)


class FramePositionCost(_FrameTerm):
    """r = p(q) - p_ref: the frame's origin in the world against a (3,) reference.

    J = the first three rows of the frame's world-aligned Jacobian."""

    dim = 3
    ref_shape = (3,)
    needs = frozenset({KINEMATICS})
    batched = True

    def residual_batch(self, hk, refs, r, J):
        """r (K, 3) and, unless J is None, J (K, 3, 2 nv) in place at the K stages of ``hk``
        (:class:`idmpc.stage.task_space.HorizonKinematics`) against the references (K, 3)."""
        hk.positions((self.frame_id,), (0,), np.asarray(refs, dtype=float)[:, None], J is not None, r, J)


_NO_JACOBIAN = np.zeros((0, 6, 0))


def _placement_kernel():
    """The compiled log6 kernel (imported on first use: :mod:`idmpc.stage` imports this module)."""
    global _PLACEMENT_KERNEL
    if _PLACEMENT_KERNEL is None:
        from ..stage._task_kernels import placement_residuals
        _PLACEMENT_KERNEL = placement_residuals
    return _PLACEMENT_KERNEL


_PLACEMENT_KERNEL = None


class FramePlacementCost(_FrameTerm):
    """r = log6(M_ref⁻¹ M(q)) (6,): the frame's placement error in SE(3), (linear, angular), in the frame.

    The reference is a ``pinocchio.SE3``, a 4x4 homogeneous matrix or a callable returning one;
    J = Jlog6(M_ref⁻¹ M) J_local, J_local the frame's local Jacobian (M(q ⊕ dq) = M exp(J_local dq)).
    """

    dim = 6
    ref_shape = (4, 4)
    needs = frozenset({KINEMATICS})
    batched = True

    def _zero_reference(self):
        return np.eye(4)

    def _convert(self, r):
        if isinstance(r, pin.SE3):
            return np.array(r.homogeneous)
        a = super()._convert(r)
        if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]) or not np.allclose(a[:3, :3] @ a[:3, :3].T, np.eye(3),
                                                                               atol=1e-9):
            raise ValueError(f"{self.name}: reference must be a rigid transform (rotation block orthonormal, "
                             "last row 0 0 0 1)")
        return a

    def _convert_many(self, r, K):
        if isinstance(r, (list, tuple)) and all(isinstance(x, pin.SE3) for x in r):
            r = [x.homogeneous for x in r]
        return super()._convert_many(r, K)

    def residual_batch(self, hk, refs, r, J):
        """r (K, 6) and, unless J is None, J (K, 6, 2 nv) in place at the K stages of ``hk`` against the
        references (K, 4, 4): the log and its Jacobian in one compiled call
        (:func:`idmpc.stage._task_kernels.placement_residuals`)."""
        kernel = _placement_kernel()
        M = hk.placements(self.frame_id)
        refs = refs if refs.flags.c_contiguous else np.ascontiguousarray(refs)
        if J is None:
            kernel(M, refs, _NO_JACOBIAN, False, r, _NO_JACOBIAN)
            return
        kernel(M, refs, hk.jacobians(self.frame_id, local=True), True, r, J[:, :, :self.nv])
        J[:, :, self.nv:] = 0.0


class FrameVelocityCost(_FrameTerm):
    """r = the frame's velocity - ref: ``part`` "linear" (3,), "angular" (3,) or "spatial" (6,: linear,
    angular), expressed world-aligned at the frame (``reference_frame="world_aligned"``) or in the frame
    (``"local"``). Its derivatives in (dq, dv) are Pinocchio's ``getFrameVelocityDerivatives``."""

    uses_velocity = True
    needs = frozenset({VELOCITY})
    _PARTS = {"linear": slice(0, 3), "angular": slice(3, 6), "spatial": slice(0, 6)}

    def __init__(self, frame: str, weight, reference=None, part: str = "linear",
                 reference_frame: str = "world_aligned", name: str | None = None):
        if part not in self._PARTS:
            raise ValueError(f"part must be one of {tuple(self._PARTS)}, got {part!r}")
        if reference_frame not in _REFERENCE_FRAMES:
            raise ValueError(f"reference_frame must be one of {tuple(_REFERENCE_FRAMES)}, got {reference_frame!r}")
        self.part, self.rows = part, self._PARTS[part]
        self.dim = 6 if part == "spatial" else 3
        self.ref_shape = (self.dim,)
        self.rf = _REFERENCE_FRAMES[reference_frame]
        super().__init__(frame, weight, reference, name or f"FrameVelocityCost({frame}, {part})")

    def residual(self, kin, ref, jacobian):
        r = kin.frame_velocity(self.frame_id, self.rf)[self.rows] - ref
        if not jacobian:
            return r, None
        dq, dv = kin.frame_velocity_derivatives(self.frame_id, self.rf)
        return r, np.hstack([dq[self.rows], dv[self.rows]])


class CenterOfMassCost(TaskCostTerm):
    """r = c(q) - c_ref: the centre of mass in the world; J = ``jacobianCenterOfMass``."""

    dim = 3
    ref_shape = (3,)
    needs = frozenset({COM})

    def __init__(self, weight, reference=None, name: str | None = None):
        super().__init__(weight, reference, name or "CenterOfMassCost")

    def residual(self, kin, ref, jacobian):
        r = kin.com() - ref
        if not jacobian:
            return r, None
        J = np.zeros((3, 2 * self.nv))
        J[:, :self.nv] = kin.com_jacobian()
        return r, J


class CenterOfMassVelocityCost(TaskCostTerm):
    """r = ċ(q, v) - ċ_ref, ċ = J_c(q) v; its derivative in dq is Pinocchio's
    ``getCenterOfMassVelocityDerivatives``, in dv J_c."""

    dim = 3
    ref_shape = (3,)
    needs = frozenset({COM})
    uses_velocity = True

    def __init__(self, weight, reference=None, name: str | None = None):
        super().__init__(weight, reference, name or "CenterOfMassVelocityCost")

    def residual(self, kin, ref, jacobian):
        r = kin.com_velocity() - ref
        if not jacobian:
            return r, None
        return r, np.hstack([kin.com_velocity_derivative(), kin.com_jacobian()])


class CentroidalMomentumCost(TaskCostTerm):
    """r = h_G(q, v) - h_ref: the centroidal momentum h_G = A_G(q) v (Orin and Goswami), the robot's
    spatial momentum about its centre of mass in world-aligned axes, ``part`` "linear" (3,: m ċ), "angular"
    (3,: k_G) or "spatial" (6,: linear, angular). Its derivatives are Pinocchio's
    ``computeCentroidalDynamicsDerivatives``: dh_G/dq, and dh_G/dv = A_G (the centroidal map)."""

    uses_velocity = True
    needs = frozenset({CENTROIDAL})
    _PARTS = {"linear": slice(0, 3), "angular": slice(3, 6), "spatial": slice(0, 6)}

    def __init__(self, weight, reference=None, part: str = "spatial", name: str | None = None):
        if part not in self._PARTS:
            raise ValueError(f"part must be one of {tuple(self._PARTS)}, got {part!r}")
        self.part, self.rows = part, self._PARTS[part]
        self.dim = 6 if part == "spatial" else 3
        self.ref_shape = (self.dim,)
        super().__init__(weight, reference, name or f"CentroidalMomentumCost({part})")

    def residual(self, kin, ref, jacobian):
        r = kin.centroidal_momentum()[self.rows] - ref
        if not jacobian:
            return r, None
        dq, dv = kin.centroidal_momentum_derivatives()
        return r, np.hstack([dq[self.rows], dv[self.rows]])
