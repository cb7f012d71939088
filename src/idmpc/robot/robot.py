"""A rigid-body robot: a Pinocchio ``Model`` and which of its joints are passive.

The robot never holds a ``Data``: every consumer creates its own with
:meth:`Robot.create_data`, as Pinocchio keeps ``Model`` and ``Data`` apart.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

#: limits at or above this are Pinocchio's "none" (it stores ``DBL_MAX``)
_NO_LIMIT = 1e300

#: Pinocchio joint types whose configuration space is a vector space (q_next = q + v dt)
VECTOR_SPACE_JOINTS = (
    "JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
    "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned",
    "JointModelTranslation",
)


class Robot:
    """A Pinocchio model with a passive-joint selection.

    Parameters
    ----------
    model:
        The Pinocchio model. It is not copied: do not modify it afterwards.
    passive:
        Passive joints, each a joint name (``str``) or a 0-based joint index
        counting the model's joints without the universe (``int``). A
        floating-base (free-flyer) joint is always passive.
    name:
        A label used in logs and reports.

    Attributes
    ----------
    S_bar : ndarray, shape (nv, n_p)
        The passive-selection matrix of eq. (9): ``S_bar.T @ u`` extracts the
        generalized torques of the passive joints.
    passive_dofs, actuated_dofs : ndarray of int
        Velocity (tangent) indices of the passive and actuated degrees of freedom.
    """

    def __init__(self, model: pin.Model, passive: Iterable[int | str] = (), name: str | None = None):
        if not isinstance(model, pin.Model):
            raise TypeError(f"model must be a pinocchio.Model, got {type(model).__name__}")
        if model.njoints < 2:
            raise ValueError("the model has no joints")
        self.model = model
        self.name = name or model.name or "robot"
        self.joint_names: tuple[str, ...] = tuple(model.names[1:])
        joints = self._resolve_joints(passive)
        self.floating_base = model.joints[1].shortname() == "JointModelFreeFlyer"
        if self.floating_base and 1 not in joints:
            joints = [1] + joints
        self.passive_joints: tuple[int, ...] = tuple(sorted(set(joints)))
        dofs: list[int] = []
        for jid in self.passive_joints:
            j = model.joints[jid]
            dofs.extend(range(j.idx_v, j.idx_v + j.nv))
        self.passive_dofs = np.array(sorted(dofs), dtype=int)
        self.actuated_dofs = np.array([i for i in range(model.nv) if i not in set(dofs)], dtype=int)
        if self.actuated_dofs.size == 0:
            raise ValueError("every joint is passive: the robot has no actuator")
        self.S_bar = np.zeros((model.nv, self.passive_dofs.size))
        self.S_bar[self.passive_dofs, np.arange(self.passive_dofs.size)] = 1.0
        self.S = np.zeros((self.actuated_dofs.size, model.nv))
        self.S[np.arange(self.actuated_dofs.size), self.actuated_dofs] = 1.0
        self.is_vector_space = all(j.shortname() in VECTOR_SPACE_JOINTS for j in model.joints[1:])

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_urdf(cls, path: str | Path, passive: Iterable[int | str] = (), floating_base: bool = False,
                  name: str | None = None) -> Robot:
        """Load a URDF; ``floating_base=True`` adds a free-flyer root joint (passive).

        A missing file raises ``FileNotFoundError``, a file Pinocchio cannot read as a URDF
        ``ValueError``; both name the file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"URDF not found: {path}" + (" (a directory)" if path.is_dir() else ""))
        try:
            if floating_base:
                model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
            else:
                model = pin.buildModelFromUrdf(str(path))
        except (ValueError, RuntimeError) as e:  # Pinocchio's parser: malformed XML, not a URDF, unreadable
            raise ValueError(f"cannot load the URDF {path}: {e}") from None
        return cls(model, passive=passive, name=name or path.stem)

    @classmethod
    def from_model(cls, model: pin.Model, passive: Iterable[int | str] = (), name: str | None = None) -> Robot:
        return cls(model, passive=passive, name=name)

    # ------------------------------------------------------------------ sizes
    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    @property
    def n_passive(self) -> int:
        return self.passive_dofs.size

    @property
    def n_actuated(self) -> int:
        return self.actuated_dofs.size

    def create_data(self) -> pin.Data:
        return self.model.createData()

    def neutral(self) -> np.ndarray:
        return pin.neutral(self.model)

    # ------------------------------------------------------------------ limits
    @property
    def effort_limit(self) -> np.ndarray:
        """Torque (force) limit of each degree of freedom, shape ``(nv,)``, ``inf`` where there is none.

        Pinocchio's ``model.effortLimit``, read from the URDF's ``<limit effort=...>``.
        A joint without a limit (Pinocchio stores ``DBL_MAX``), with a zero limit
        (URDFs write 0 for "unspecified") or a non-finite one gets ``inf``, as does
        the free-flyer base. The limit is symmetric: ``|u_i| <= effort_limit[i]``.
        """
        return _unbounded(self.model.effortLimit, zero_is_none=True)

    @property
    def velocity_limit(self) -> np.ndarray:
        """Velocity limit of each degree of freedom, shape ``(nv,)``, ``inf`` where there is none.

        Pinocchio's ``model.velocityLimit`` (the URDF's ``<limit velocity=...>``);
        missing, zero and non-finite limits are ``inf``, as for :attr:`effort_limit`.
        """
        return _unbounded(self.model.velocityLimit, zero_is_none=True)

    @property
    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper configuration limits, each of shape ``(nq,)``, ``-inf``/``inf`` where there is none.

        Pinocchio's ``model.lowerPositionLimit`` and ``model.upperPositionLimit``
        (the URDF's ``<limit lower upper>``); ``DBL_MAX`` (no limit) and
        non-finite entries become infinite, and so does a coordinate whose lower
        limit is not below its upper one (a URDF's unspecified range, (0, 0)): it
        bounds nothing. The base of a floating robot has none.
        """
        lower = -_unbounded(-np.asarray(self.model.lowerPositionLimit, dtype=float))
        upper = _unbounded(self.model.upperPositionLimit)
        unset = lower >= upper
        lower[unset], upper[unset] = -np.inf, np.inf
        return lower, upper

    @property
    def has_effort_limits(self) -> bool:
        """Whether some actuated degree of freedom has a finite :attr:`effort_limit`."""
        return bool(np.isfinite(self.effort_limit[self.actuated_dofs]).any())

    # ------------------------------------------------------------------ checks
    def check_state(self, q, v, what: str = "state") -> tuple[np.ndarray, np.ndarray]:
        """Return ``(q, v)`` as float arrays, or raise ``ValueError`` naming the problem."""
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"{what}: q must have shape ({self.nq},), got {q.shape}")
        if v.shape != (self.nv,):
            raise ValueError(f"{what}: v must have shape ({self.nv},), got {v.shape}")
        if math.isfinite(q.dot(q) + v.dot(v)):  # NaN and inf propagate to the squared norms (fast path)
            return q, v
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{what}: q contains NaN or inf: {q}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{what}: v contains NaN or inf: {v}")
        return q, v  # finite entries whose squares overflow

    def check_generalized_force(self, f, what: str = "generalized force") -> np.ndarray:
        """Return ``f`` as a float array of shape (nv,), or raise ``ValueError`` naming the problem."""
        f = np.array(f, dtype=float)
        if f.shape != (self.nv,):
            raise ValueError(f"{what} must have shape ({self.nv},), got {f.shape}")
        # per element in Python: for the few entries of a generalized force several times cheaper than
        # np.isfinite and its reduction (a solver takes a new disturbance estimate at every update)
        if not all(map(math.isfinite, f.tolist())):
            raise ValueError(f"{what} contains NaN or inf: {f}")
        return f

    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            known = ", ".join(f.name for f in self.model.frames)
            raise ValueError(f"unknown frame {name!r} in model {self.name!r}; frames: {known}")
        return self.model.getFrameId(name)

    def _resolve_joints(self, joints: Iterable[int | str]) -> list[int]:
        if isinstance(joints, (str, int, np.integer)):
            joints = [joints]
        out = []
        for j in joints:
            if isinstance(j, str):
                if j not in self.joint_names:
                    raise ValueError(f"unknown joint {j!r}; joints of {self.name!r}: {', '.join(self.joint_names)}")
                out.append(self.joint_names.index(j) + 1)
            elif isinstance(j, (int, np.integer)) and not isinstance(j, bool):
                if not 0 <= j < len(self.joint_names):
                    raise ValueError(f"joint index {j} out of range: the model has {len(self.joint_names)} joints "
                                     f"(0-based indices 0..{len(self.joint_names) - 1})")
                out.append(int(j) + 1)
            else:
                raise TypeError(f"a passive joint is a name or a 0-based index, got {j!r}")
        return out

    def __repr__(self) -> str:
        passive = [self.joint_names[j - 1] for j in self.passive_joints]
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, passive={passive})"


def _unbounded(values, zero_is_none: bool = False) -> np.ndarray:
    """``values`` as floats with Pinocchio's "no limit" (``DBL_MAX``, non-finite, or 0 if asked) as ``inf``."""
    out = np.array(values, dtype=float)
    none = ~np.isfinite(out) | (out >= _NO_LIMIT)
    if zero_is_none:
        none |= out == 0.0
    out[none] = np.inf
    return out


def as_index_list(values: Sequence[int] | None) -> list[int]:
    return [] if values is None else [int(v) for v in values]
