"""Disturbances of the closed loop: sensor noise, actuation delay, model mismatch, joint friction, pushes.

:class:`Disturbances` holds them all, validated on construction; ``simulate(...,
disturbances=...)`` applies the loop's (noise, delay, pushes, the plant's joint
friction), the plant's model is built from :meth:`Disturbances.plant_robot` (or
changed in place by :meth:`Disturbances.apply_to_mujoco` for a MuJoCo model not
built from the robot); the controller keeps its nominal model.

* Measurement noise: the controller sees ``q (+) sigma_q * n_q`` (``pin.integrate``,
  so floating bases stay on their Lie group) and ``v + sigma_v * n_v``, with
  ``n`` standard normal, drawn from ``numpy.random.default_rng(seed)``; ``sigma_q``
  and ``sigma_v`` are per degree of freedom (tangent space, size nv) or one number.
* Delay: the torque computed from the measurement at step k is applied over step
  k + ``delay``; the loop starts with the first command already in the actuators
  (it is applied over steps 0 .. ``delay``).
* Model mismatch: every link's mass and rotational inertia scaled by
  ``mass_scale`` (centres of mass unchanged), links named in ``link_mass_scale``
  (a joint name, or a frame name standing for its parent joint's body) scaled
  again, and a point mass of ``payload[frame]`` kg at each named frame's origin.
* Joint friction in the plant: viscous ``damping`` and Coulomb ``friction``
  torques per degree of freedom (one number: every joint but a floating base's).
* Pushes: :class:`Push`, a force (world axes) at a frame's origin over a time
  interval. Within a sampling period the force is the interval's average over the
  period, so the impulse is exact whatever the grid.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import pinocchio as pin

from ..robot import Robot

__all__ = ["Disturbances", "Push", "NoiseAndDelay", "push_forces"]


def _check_finite(name: str, value, minimum: float = 0.0, strict: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x) or x < minimum or (strict and x <= minimum):
        bound = ">" if strict else ">="
        raise ValueError(f"{name} must be a finite number {bound} {minimum}, got {value!r}")
    return x


def _per_dof(name: str, value) -> float | tuple[float, ...]:
    """One number >= 0, or a tuple of them (its length is checked against a robot later)."""
    if np.ndim(value) == 0:
        return _check_finite(name, value)
    return tuple(_check_finite(f"{name}[{i}]", x) for i, x in enumerate(np.asarray(value, dtype=object).ravel()))


@dataclass(frozen=True)
class Push:
    """A force ``force`` (N, world axes) at the origin of ``frame`` during [``time``, ``time + duration``).

    ``frame`` ``None``: the frame of the robot's root body (the base of a floating-base robot).
    """

    time: float
    duration: float
    force: tuple[float, float, float]
    frame: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "time", _check_finite("push time", self.time))
        object.__setattr__(self, "duration", _check_finite("push duration", self.duration, strict=True))
        force = np.asarray(self.force, dtype=float).ravel()
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise ValueError(f"push force must be 3 finite numbers (N, world axes), got {self.force!r}")
        object.__setattr__(self, "force", tuple(float(x) for x in force))
        if self.frame is not None and not isinstance(self.frame, str):
            raise ValueError(f"push frame must be a frame name, got {self.frame!r}")

    @classmethod
    def from_dict(cls, d: dict) -> Push:
        if isinstance(d, Push):
            return d
        if not isinstance(d, dict):
            raise ValueError(f"a push is a dict with time, duration, force and optionally frame; got {d!r}")
        unknown = set(d) - {"time", "duration", "force", "frame"}
        if unknown or not {"time", "duration", "force"} <= set(d):
            raise ValueError(f"a push has keys time, duration, force (and frame); got {sorted(d)}")
        return cls(**d)


@dataclass(frozen=True)
class Disturbances:
    """Every disturbance of a closed-loop run; the defaults disturb nothing. See the module."""

    noise_q: float | tuple[float, ...] = 0.0
    noise_v: float | tuple[float, ...] = 0.0
    delay: int = 0
    mass_scale: float = 1.0
    link_mass_scale: dict = field(default_factory=dict)
    payload: dict = field(default_factory=dict)
    damping: float | tuple[float, ...] = 0.0
    friction: float | tuple[float, ...] = 0.0
    pushes: tuple[Push, ...] = ()
    seed: int = 0

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "noise_q", _per_dof("noise_q (sigma of q)", self.noise_q))
        set_(self, "noise_v", _per_dof("noise_v (sigma of v)", self.noise_v))
        set_(self, "damping", _per_dof("damping", self.damping))
        set_(self, "friction", _per_dof("friction", self.friction))
        for name in ("delay", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
            set_(self, name, int(v))
        set_(self, "mass_scale", _check_finite("mass_scale", self.mass_scale, strict=True))
        for name in ("link_mass_scale", "payload"):
            d = getattr(self, name)
            if not isinstance(d, dict):
                raise ValueError(f"{name} must map link or frame names to numbers, got {d!r}")
            strict = name == "link_mass_scale"
            set_(self, name, {str(k): _check_finite(f"{name}[{k!r}]", v, strict=strict) for k, v in d.items()})
        set_(self, "pushes", tuple(Push.from_dict(p) for p in self.pushes))

    @classmethod
    def from_dict(cls, d: dict | None) -> Disturbances:
        """From :meth:`to_dict`'s form (JSON-friendly); unknown keys are an error naming them."""
        d = dict(d or {})
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown disturbance {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")
        return cls(**d)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["pushes"] = [asdict(p) for p in self.pushes]
        return out

    # ------------------------------------------------------------------ what is on
    @property
    def noisy(self) -> bool:
        return np.any(np.asarray(self.noise_q) > 0) or np.any(np.asarray(self.noise_v) > 0)

    @property
    def mismatch(self) -> bool:
        return self.mass_scale != 1.0 or any(s != 1.0 for s in self.link_mass_scale.values()) or \
            any(m > 0 for m in self.payload.values())

    @property
    def joint_friction(self) -> bool:
        return np.any(np.asarray(self.damping) > 0) or np.any(np.asarray(self.friction) > 0)

    @property
    def active(self) -> bool:
        return bool(self.noisy or self.delay or self.mismatch or self.joint_friction or self.pushes)

    # ------------------------------------------------------------------ sizes
    @staticmethod
    def _vector(name: str, value, robot: Robot, joints_only: bool) -> np.ndarray:
        if isinstance(value, tuple):
            x = np.asarray(value, dtype=float)
            if x.shape != (robot.nv,):
                raise ValueError(f"{name} has {x.size} entries; robot {robot.name!r} has nv = {robot.nv} "
                                 "(give one number, or one per degree of freedom)")
            if joints_only and robot.floating_base and np.any(x[:6] != 0):
                raise ValueError(f"{name}: the floating base's six entries must be 0 (it has no joint friction)")
            return x
        x = np.full(robot.nv, float(value))
        if joints_only and robot.floating_base:
            x[:6] = 0.0
        return x

    def sigma_q(self, robot: Robot) -> np.ndarray:
        return self._vector("noise_q", self.noise_q, robot, False)

    def sigma_v(self, robot: Robot) -> np.ndarray:
        return self._vector("noise_v", self.noise_v, robot, False)

    def joint_damping(self, robot: Robot) -> np.ndarray:
        return self._vector("damping", self.damping, robot, True)

    def joint_coulomb(self, robot: Robot) -> np.ndarray:
        return self._vector("friction", self.friction, robot, True)

    def check(self, robot: Robot) -> None:
        """Raise ``ValueError`` if a size or a name does not fit ``robot``."""
        self.sigma_q(robot), self.sigma_v(robot), self.joint_damping(robot), self.joint_coulomb(robot)
        link_joints(robot, self.link_mass_scale)
        for frame in self.payload:
            robot.frame_id(frame)
        for p in self.pushes:
            push_frame(robot, p.frame)

    # ------------------------------------------------------------------ the plant's model
    def link_scales(self, robot: Robot) -> np.ndarray:
        """The mass scale of every joint's body (index = Pinocchio joint id; 0, the universe, is 1)."""
        scale = np.full(robot.model.njoints, self.mass_scale)
        scale[0] = 1.0
        for j, s in link_joints(robot, self.link_mass_scale).items():
            scale[j] *= s
        return scale

    def plant_robot(self, robot: Robot) -> Robot:
        """A copy of ``robot`` with the mismatched inertias (``robot`` itself without mismatch)."""
        self.check(robot)
        if not self.mismatch:
            return robot
        model = robot.model.copy()
        for j, s in enumerate(self.link_scales(robot)):
            if j and s != 1.0:
                I = model.inertias[j]  # noqa: E741
                model.inertias[j] = pin.Inertia(s * I.mass, I.lever.copy(), s * I.inertia)
        for frame, mass in self.payload.items():
            f = model.frames[robot.frame_id(frame)]
            model.inertias[f.parentJoint] = model.inertias[f.parentJoint] + \
                pin.Inertia(mass, f.placement.translation.copy(), np.zeros((3, 3)))
        return Robot(model, passive=[j - 1 for j in robot.passive_joints], name=robot.name)

    def apply_to_mujoco(self, plant) -> None:
        """Mismatch and joint friction applied in place to a ``MujocoPlant``'s model.

        ``plant.robot`` must be the nominal robot (its joint names name the MuJoCo
        joints). Every MuJoCo body moving with a Pinocchio joint (its own body and
        those welded to it) is scaled as that joint's body; a payload is added to the
        body of the frame's parent joint, whose frame must be the joint's.
        """
        import mujoco
        robot, m = plant.robot, plant.mjmodel
        self.check(robot)
        if self.mismatch:
            scales = self.link_scales(robot)
            owner = _mujoco_body_joints(m, robot)
            for b in range(1, m.nbody):
                s = scales[owner[b]]
                m.body_mass[b] *= s
                m.body_inertia[b] *= s
            for frame, mass in self.payload.items():
                f = robot.model.frames[robot.frame_id(frame)]
                _add_point_mass(m, _joint_body(m, robot, f.parentJoint), mass, f.placement.translation)
            mujoco.mj_setConst(m, plant.mjdata)
        self.configure_plant(plant)

    def configure_plant(self, plant) -> None:
        """Set the plant's joint damping and Coulomb friction (idempotent)."""
        if self.joint_friction:
            plant.set_joint_friction(self.joint_damping(plant.robot), self.joint_coulomb(plant.robot))


def link_joints(robot: Robot, names: dict) -> dict[int, float]:
    """Joint ids of link names (joint names, or frame names standing for their parent joint) -> their values."""
    out: dict[int, float] = {}
    model = robot.model
    for name, value in names.items():
        if name in robot.joint_names:
            j = model.getJointId(name)
        elif model.existFrame(name):
            j = model.frames[model.getFrameId(name)].parentJoint
        else:
            raise ValueError(f"link {name!r} is neither a joint nor a frame of robot {robot.name!r}; joints: "
                             f"{', '.join(robot.joint_names)}")
        if j == 0:
            raise ValueError(f"link {name!r} is fixed to the world: it has no motion to scale")
        out[j] = out.get(j, 1.0) * value
    return out


def push_frame(robot: Robot, frame: str | None) -> int:
    """The frame id a push acts at: ``frame``, or the root joint's body frame for ``None``."""
    if frame is not None:
        return robot.frame_id(frame)
    model = robot.model
    for i, f in enumerate(model.frames):
        if f.parentJoint == 1 and f.type == pin.FrameType.BODY:
            return i
    for i, f in enumerate(model.frames):
        if f.parentJoint == 1:
            return i
    raise ValueError(f"robot {robot.name!r} has no frame on its root joint; name the push's frame")


def _mujoco_body_joints(m, robot: Robot) -> np.ndarray:
    """For each MuJoCo body, the Pinocchio joint id it moves with (0: fixed to the world)."""
    import mujoco
    owner = np.zeros(m.nbody, dtype=int)
    for b in range(1, m.nbody):
        if m.body_jntnum[b] > 1:
            raise ValueError(f"MuJoCo body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)!r} has several "
                             "joints: no Pinocchio joint to scale it by")
        if m.body_jntnum[b] == 1:
            jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.body_jntadr[b])
            if jname in robot.joint_names:
                owner[b] = robot.model.getJointId(jname)
            elif m.jnt_type[m.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE and robot.floating_base:
                owner[b] = 1
            else:
                raise ValueError(f"MuJoCo joint {jname!r} is not a joint of robot {robot.name!r}")
        else:
            owner[b] = owner[m.body_parentid[b]]
    return owner


def _joint_body(m, robot: Robot, joint: int) -> int:
    """The MuJoCo body carrying Pinocchio joint ``joint``, checked to sit at the joint's frame."""
    owner = _mujoco_body_joints(m, robot)
    for b in range(1, m.nbody):
        if owner[b] == joint and m.body_jntnum[b] == 1:
            if np.any(np.abs(m.jnt_pos[m.body_jntadr[b]]) > 1e-12):
                raise ValueError(f"the MuJoCo joint of {robot.model.names[joint]!r} is not at its body's origin")
            return b
    raise ValueError(f"no MuJoCo body carries joint {robot.model.names[joint]!r}")


def _add_point_mass(m, body: int, mass: float, point: np.ndarray) -> None:
    """Add a point mass at ``point`` (body frame) to a MuJoCo body's inertia (pin.Inertia arithmetic)."""
    w, x, y, z = m.body_iquat[body]
    R = pin.Quaternion(w, x, y, z).toRotationMatrix()
    old = pin.Inertia(float(m.body_mass[body]), m.body_ipos[body].copy(), R @ np.diag(m.body_inertia[body]) @ R.T)
    new = old + pin.Inertia(float(mass), np.asarray(point, dtype=float).copy(), np.zeros((3, 3)))
    principal, axes = np.linalg.eigh(new.inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] *= -1.0
    xyzw = pin.Quaternion(axes).coeffs()
    m.body_mass[body] = new.mass
    m.body_ipos[body] = new.lever
    m.body_iquat[body] = [xyzw[3], xyzw[0], xyzw[1], xyzw[2]]
    m.body_inertia[body] = np.maximum(principal, 0.0)


def push_forces(pushes, t: float, period: float) -> dict[str | None, np.ndarray]:
    """The average force of each pushed frame over [t, t + period): {frame: force (3,)} for those pushed."""
    out: dict[str | None, np.ndarray] = {}
    for p in pushes:
        overlap = min(t + period, p.time + p.duration) - max(t, p.time)
        if overlap > 0:
            out[p.frame] = out.get(p.frame, np.zeros(3)) + np.asarray(p.force) * (overlap / period)
    return out


class NoiseAndDelay:
    """The signal path of the loop: the measurement the controller sees and the torque the plant gets."""

    def __init__(self, disturbances: Disturbances, robot: Robot):
        self.d = disturbances
        self.robot = robot
        self.sq, self.sv = disturbances.sigma_q(robot), disturbances.sigma_v(robot)
        self.noisy = bool(np.any(self.sq > 0) or np.any(self.sv > 0))
        self.rng = np.random.default_rng(disturbances.seed) if self.noisy else None
        self._queue: list[np.ndarray] = []

    def measure(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(q (+) sigma_q n_q, v + sigma_v n_v)``: the true state measured."""
        if not self.noisy:
            return q, v
        nq = self.sq * self.rng.standard_normal(self.robot.nv)
        nv = self.sv * self.rng.standard_normal(self.robot.nv)
        q_meas = q + nq if self.robot.is_vector_space else pin.integrate(self.robot.model, q, nq)
        return q_meas, v + nv

    def actuate(self, u: np.ndarray) -> np.ndarray:
        """The torque to apply now, given the one just computed: that of ``delay`` steps ago."""
        k = self.d.delay
        if k == 0:
            return u
        if not self._queue:  # the loop starts with the first command in the actuators
            self._queue = [u.copy() for _ in range(k)]
        self._queue.append(u.copy())
        return self._queue.pop(0)
