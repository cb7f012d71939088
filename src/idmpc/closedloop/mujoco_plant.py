"""A plant simulated by MuJoCo.

:func:`mjmodel_from_robot` mirrors the kinematic tree of a Pinocchio model in a
``mujoco.MjModel`` (same joint placements, axes, body inertias and gravity, no
damping or joint friction, motors only on the actuated degrees of freedom,
limited to the robot's effort limits), optionally on a floor with contact
spheres at named contact frames (:class:`FloorContact`) and with the robot's
joint ranges. :class:`MujocoPlant` drives any MuJoCo model whose joints carry the
Pinocchio joint names, converting states between the two conventions:

==============  ===================================  ==========================================
joint           Pinocchio ``q`` / ``v``              MuJoCo ``qpos`` / ``qvel``
==============  ===================================  ==========================================
free flyer      ``[p, qx qy qz qw]``                 ``[p, qw qx qy qz]``
                ``[R^T dp/dt, omega_local]``         ``[dp/dt (world), omega_local]``
hinge / slide   angle / displacement                 same
==============  ===================================  ==========================================

Generalized forces on a free joint follow the velocity map (the linear part is
rotated the same way), so power is the same in both conventions.
"""

from __future__ import annotations

import copy
import difflib
import logging
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from ..robot import Robot  # noqa: E402
from .plant import Plant  # noqa: E402

logger = logging.getLogger(__name__)

__all__ = ["mjmodel_from_robot", "MujocoPlant", "FloorContact", "CollisionGeom", "FLOOR_GEOM", "INTEGRATORS"]

#: integrator names accepted by :func:`mjmodel_from_robot` and :class:`MujocoPlant`
INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
_INTEGRATOR_NAMES = {
    int(mujoco.mjtIntegrator.mjINT_EULER): "Euler",
    int(mujoco.mjtIntegrator.mjINT_RK4): "RK4",
    int(mujoco.mjtIntegrator.mjINT_IMPLICIT): "implicit",
    int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST): "implicitfast",
}

_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0),
         "JointModelPX": (1.0, 0.0, 0.0), "JointModelPY": (0.0, 1.0, 0.0), "JointModelPZ": (0.0, 0.0, 1.0)}
_REVOLUTE = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
_PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")

_CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}
_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG, "pgs": mujoco.mjtSolver.mjSOL_PGS}

#: name of the floor geom of models with a :class:`FloorContact`
FLOOR_GEOM = "floor"
# collision bits: the floor collides with robot geoms, robot geoms not with each other
_FLOOR_TYPE, _FLOOR_AFFINITY = 1, 2
_ROBOT_TYPE, _ROBOT_AFFINITY = 2, 1

#: largest offscreen image the models built here can render
MAX_RENDER_SIZE = (1920, 1080)


def integrator_enum(integrator: str) -> mujoco.mjtIntegrator:
    """The MuJoCo integrator of a name (``"Euler"``, ``"RK4"``, ``"implicit"``, ``"implicitfast"``)."""
    if not isinstance(integrator, str) or integrator.lower() not in INTEGRATORS:
        raise ValueError(f"unknown MuJoCo integrator {integrator!r}; "
                         f"choose one of {', '.join(_INTEGRATOR_NAMES.values())}")
    return INTEGRATORS[integrator.lower()]


def _check_timestep(timestep: float) -> float:
    timestep = float(timestep)
    if not np.isfinite(timestep) or timestep <= 0:
        raise ValueError(f"timestep must be positive, got {timestep}")
    return timestep


def se3_to_pos_quat(placement: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """Position and MuJoCo quaternion ``[w x y z]`` of a Pinocchio placement."""
    xyzw = pin.Quaternion(placement.rotation).coeffs()
    quat = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return placement.translation.copy(), quat / np.linalg.norm(quat)


@dataclass(frozen=True)
class CollisionGeom:
    """A robot geom that collides with the floor (never with the robot's other geoms).

    It sits on the body of the joint that carries Pinocchio frame ``frame``,
    positioned in that frame. ``shape`` is ``"sphere"`` (``size = (radius,)``,
    centred at ``pos``), ``"box"`` (``size`` = the three half sizes, centred at
    ``pos``) or ``"capsule"`` (``size = (radius,)``, from the frame's origin to
    the origin of ``to_frame``, taken at the neutral configuration: a point
    fixed on the body, e.g. the next joint's origin).
    """

    frame: str
    shape: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    to_frame: str | None = None
    name: str | None = None
    rgba: tuple[float, float, float, float] = (0.55, 0.55, 0.58, 1.0)

    def __post_init__(self):
        sizes = {"sphere": 1, "capsule": 1, "box": 3}
        if self.shape not in sizes:
            raise ValueError(f"collision geom on {self.frame!r}: shape must be one of {', '.join(sizes)}, "
                             f"got {self.shape!r}")
        size = tuple(float(x) for x in np.atleast_1d(self.size))
        if len(size) != sizes[self.shape] or not all(np.isfinite(x) and x > 0 for x in size):
            raise ValueError(f"collision geom on {self.frame!r}: a {self.shape} takes {sizes[self.shape]} "
                             f"positive size(s), got {self.size}")
        if (self.shape == "capsule") != (self.to_frame is not None):
            raise ValueError(f"collision geom on {self.frame!r}: a capsule, and only a capsule, needs to_frame")
        object.__setattr__(self, "size", size)


@dataclass(frozen=True)
class FloorContact:
    """A floor (the plane ``z = 0``) and contact spheres at the robot's contact frames.

    Each frame of ``frames`` gets a sphere of radius ``radius`` *centred at* the
    frame (named after it), so the point the controller constrains is where the
    plant's contact is. Contacts have friction coefficient ``friction`` (the
    controller's ``mu``: with ``cone="elliptic"`` the cone is
    ``||f_t|| <= mu f_n``), ``condim`` 3 (point contact with sliding friction;
    1 is frictionless, 4 and 6 add torsional and rolling friction). The sphere
    has priority over the floor, so its friction and solver parameters are used.
    ``body_geoms`` are further geoms colliding with the floor (the links, so a
    fall shows as a contact of the body with the floor).

    The solver settings default to stiff, nearly rigid contacts, as the
    controller assumes: ``solref`` (0.004 s, 1.0), a time constant five times
    shorter than MuJoCo's default (MuJoCo needs at least 2 timesteps: above a
    2 ms step a warning is logged and MuJoCo uses 2 timesteps), ``solimp``
    (0.95, 0.99, 1 mm, 0.5, 2), Newton's solver with 100 iterations and
    tolerance 1e-10, and ``noslip_iterations`` 20 of MuJoCo's no-slip
    post-processing, which removes the creep of soft sticking contacts.
    """

    frames: tuple[str, ...] = ()
    radius: float = 0.01
    friction: float = 1.0
    condim: int = 3
    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    cone: str = "elliptic"
    impratio: float = 1.0
    solver: str = "Newton"
    iterations: int = 100
    tolerance: float = 1e-10
    noslip_iterations: int = 20
    noslip_tolerance: float = 1e-10
    body_geoms: tuple[CollisionGeom, ...] = ()

    def __post_init__(self):
        if isinstance(self.frames, str):
            raise TypeError(f"frames must be a sequence of frame names, got the string {self.frames!r}")
        object.__setattr__(self, "frames", tuple(str(f) for f in self.frames))
        repeated = sorted({f for f in self.frames if self.frames.count(f) > 1})
        if repeated:  # one sphere per frame: a second would double the contact
            raise ValueError(f"contact frames listed more than once: {', '.join(repeated)}")
        object.__setattr__(self, "body_geoms", tuple(self.body_geoms))
        for label in ("radius", "friction", "impratio", "tolerance", "noslip_tolerance"):
            value = getattr(self, label)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{label} must be positive, got {value}")
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"condim must be 1, 3, 4 or 6, got {self.condim}")
        if int(self.noslip_iterations) < 0 or int(self.iterations) < 1:
            raise ValueError("noslip_iterations must be >= 0 and iterations >= 1")
        solref = tuple(float(x) for x in self.solref)
        solimp = tuple(float(x) for x in self.solimp)
        if len(solref) != 2 or len(solimp) != 5:
            raise ValueError(f"solref has 2 numbers and solimp 5, got {solref} and {solimp}")
        object.__setattr__(self, "solref", solref)
        object.__setattr__(self, "solimp", solimp)
        if self.cone.lower() not in _CONES:
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.solver.lower() not in _SOLVERS:
            raise ValueError(f"solver must be 'Newton', 'CG' or 'PGS', got {self.solver!r}")
        for geom in self.body_geoms:
            if not isinstance(geom, CollisionGeom):
                raise TypeError(f"body_geoms must be CollisionGeom, got {type(geom).__name__}")

    def describe(self) -> dict:
        """The settings as a JSON-friendly dict."""
        return {
            "floor": "plane z = 0",
            "contact_frames": list(self.frames),
            "foot_radius": float(self.radius),
            "foot_geom": "sphere centred at the contact frame",
            "condim": int(self.condim),
            "friction": float(self.friction),
            "solref": list(self.solref),
            "solimp": list(self.solimp),
            "cone": self.cone.lower(),
            "impratio": float(self.impratio),
            "solver": self.solver,
            "iterations": int(self.iterations),
            "tolerance": float(self.tolerance),
            "noslip_iterations": int(self.noslip_iterations),
            "noslip_tolerance": float(self.noslip_tolerance),
            "collisions": ("contact spheres" + (" and " + ", ".join(g.name or g.frame for g in self.body_geoms)
                                                 if self.body_geoms else "")
                           + " with the floor only; no self-collision"),
        }


def mjmodel_from_robot(robot: Robot, timestep: float = 5e-4, integrator: str = "RK4", *,
                       contacts: FloorContact | None = None, effort_limits: bool = True,
                       joint_limits: bool = False) -> mujoco.MjModel:
    """Build a MuJoCo model mirroring the Pinocchio kinematic tree of ``robot``.

    Each Pinocchio joint becomes a MuJoCo body placed at the joint placement,
    carrying a hinge (``RX``/``RY``/``RZ``/``RevoluteUnaligned``) or slide
    (``PX``/``PY``/``PZ``/``PrismaticUnaligned``) joint of the same name and axis
    and the joint's spatial inertia (mass, centre of mass, full inertia matrix),
    so masses and inertias are Pinocchio's. A free-flyer root joint with
    identity placement becomes a free joint. Gravity is ``model.gravity``;
    joints have no damping or friction (Pinocchio's ABA has none) and
    ``model.armature`` is copied (ABA uses it). Motors, gear 1, sit only on
    ``robot.actuated_dofs``.

    * ``effort_limits``: each motor's control and force range is
      ``robot.effort_limit`` (unlimited where the robot has none);
    * ``joint_limits``: hinge and slide joints with finite
      ``robot.position_limits`` (both bounds) get that range; else no joint is limited;
    * ``contacts``: a floor and contact spheres (:class:`FloorContact`); without
      it, contact is disabled and every geom is visual (an arm swings through itself).

    Raises ``ValueError`` for any other joint type, and for a contact frame the
    robot does not have.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"robot must be an idmpc Robot, got {type(robot).__name__}")
    if contacts is not None and not isinstance(contacts, FloorContact):
        raise TypeError(f"contacts must be a FloorContact, got {type(contacts).__name__}")
    timestep = _check_timestep(timestep)
    integ = integrator_enum(integrator)
    model = robot.model
    _check_joints(robot)
    contact_frames = [] if contacts is None else [_contact_frame(robot, f) for f in contacts.frames]
    if contacts is not None:
        for geom in contacts.body_geoms:
            _contact_frame(robot, geom.frame)
            if geom.to_frame is not None:
                _contact_frame(robot, geom.to_frame)

    spec = mujoco.MjSpec()
    spec.modelname = robot.name
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = False
    spec.compiler.degree = False  # joint ranges in radians, as Pinocchio's
    spec.option.timestep = timestep
    spec.option.integrator = integ
    spec.option.gravity = np.asarray(model.gravity.linear, dtype=float).copy()
    if contacts is None:
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    else:
        _set_contact_options(spec.option, contacts)
        if 0 < contacts.solref[0] < 2 * timestep:
            logger.warning("solref time constant %g s is below 2 x timestep = %g s: MuJoCo will use %g s",
                           contacts.solref[0], 2 * timestep, 2 * timestep)
    spec.visual.global_.offwidth, spec.visual.global_.offheight = MAX_RENDER_SIZE
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.75, 0.82, 0.9], rgb2=[0.35, 0.4, 0.5],
                     width=256, height=256)
    spec.worldbody.add_light(name="top", pos=[0.0, -2.0, 6.0], dir=[0.0, 0.3, -1.0],
                             type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.7, 0.7, 0.7])

    # children positions, for the visual capsules
    children: dict[int, list[np.ndarray]] = {j: [] for j in range(model.njoints)}
    for j in range(1, model.njoints):
        children[model.parents[j]].append(model.jointPlacements[j].translation.copy())
    for frame in model.frames:
        if frame.type == pin.FrameType.OP_FRAME and frame.parentJoint > 0:
            children[frame.parentJoint].append(frame.placement.translation.copy())
    for fid in contact_frames:  # the link reaches the contact sphere
        frame = model.frames[fid]
        end = frame.placement.translation.copy()
        if frame.parentJoint > 0 and np.linalg.norm(end) > contacts.radius:
            children[frame.parentJoint].append(end * (1.0 - contacts.radius / np.linalg.norm(end)))

    effort = robot.effort_limit
    lower, upper = robot.position_limits
    bodies = {0: spec.worldbody}
    actuated = set(int(i) for i in robot.actuated_dofs)
    colors = ([0.85, 0.45, 0.1, 1.0], [0.25, 0.45, 0.8, 1.0])
    for j in range(1, model.njoints):
        jm = model.joints[j]
        kind = jm.shortname()
        name = model.names[j]
        parent = bodies[model.parents[j]]
        placement = model.jointPlacements[j]
        inertia = model.inertias[j]
        pos, quat = se3_to_pos_quat(placement)
        body = parent.add_body(name=name, pos=pos, quat=quat)
        mass = float(inertia.mass)
        if mass > 0.0:
            body.mass = mass
            body.ipos = np.asarray(inertia.lever, dtype=float).copy()
            I = np.asarray(inertia.inertia, dtype=float)  # noqa: E741 - about the centre of mass
            body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
            body.explicitinertial = True
        if kind == "JointModelFreeFlyer":
            body.add_freejoint(name=name)
        else:
            axis = _AXES.get(kind)
            if axis is None:
                axis = np.asarray(jm.extract().axis, dtype=float)
                axis = axis / np.linalg.norm(axis)
            jtype = mujoco.mjtJoint.mjJNT_HINGE if kind in _REVOLUTE else mujoco.mjtJoint.mjJNT_SLIDE
            lo, hi = float(lower[jm.idx_q]), float(upper[jm.idx_q])
            limited = joint_limits and np.isfinite(lo) and np.isfinite(hi)
            joint = body.add_joint(name=name, type=jtype, axis=np.asarray(axis, dtype=float),
                                   limited=mujoco.mjtLimited.mjLIMITED_TRUE if limited
                                   else mujoco.mjtLimited.mjLIMITED_FALSE,
                                   actfrclimited=mujoco.mjtLimited.mjLIMITED_FALSE,
                                   armature=float(model.armature[jm.idx_v]))
            if limited:
                joint.range = [lo, hi]
            if jm.idx_v in actuated:
                limit = float(effort[jm.idx_v])
                bounded = effort_limits and np.isfinite(limit)
                flag = mujoco.mjtLimited.mjLIMITED_TRUE if bounded else mujoco.mjtLimited.mjLIMITED_FALSE
                actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                             gear=[1.0, 0, 0, 0, 0, 0], ctrllimited=flag, forcelimited=flag)
                if bounded:
                    actuator.ctrlrange = [-limit, limit]
                    actuator.forcerange = [-limit, limit]
        _add_link_visual(body, children[j], inertia, colors[(j - 1) % 2], name)
        bodies[j] = body
    if contacts is not None:
        _add_floor(spec, contacts, model.names[1])
        _add_contact_geoms(robot, bodies, contacts, contact_frames)
    mjmodel = spec.compile()
    logger.debug("built MuJoCo model %r: nq=%d nv=%d nu=%d ngeom=%d", robot.name, mjmodel.nq, mjmodel.nv,
                 mjmodel.nu, mjmodel.ngeom)
    return mjmodel


def _check_joints(robot: Robot) -> None:
    """Raise a ``ValueError`` naming the first joint the builder cannot mirror, its type and the supported ones."""
    model = robot.model
    for j in range(1, model.njoints):
        kind, name = model.joints[j].shortname(), model.names[j]
        if kind == "JointModelFreeFlyer":
            if model.parents[j] != 0 or not model.jointPlacements[j].isIdentity(1e-12):
                raise ValueError(f"joint {name!r} of robot {robot.name!r} has type {kind} (a URDF 'floating' "
                                 "joint), which mjmodel_from_robot supports only as the root joint with an identity "
                                 "placement")
        elif kind not in _REVOLUTE + _PRISMATIC:
            if kind.startswith("JointModelRU"):
                hint = (" (a URDF 'continuous' joint: Pinocchio parametrizes it by (cos, sin); give it limits to "
                        "make it revolute)")
            elif kind == "JointModelPlanar":
                hint = " (a URDF 'planar' joint)"
            else:
                hint = ""
            raise ValueError(f"joint {name!r} of robot {robot.name!r} has type {kind}{hint}, which "
                             f"mjmodel_from_robot does not support; supported: {', '.join(_REVOLUTE + _PRISMATIC)} "
                             "and a root free flyer")


def _contact_frame(robot: Robot, name: str) -> int:
    """Frame id of ``name``, or a ``ValueError`` naming it and some frames the robot has."""
    model = robot.model
    if model.existFrame(name):
        return model.getFrameId(name)
    names = [f.name for f in model.frames if f.name != "universe"]
    close = difflib.get_close_matches(name, names, n=6, cutoff=0.5)
    some = close or names[:8]
    more = "" if len(some) == len(names) else f" ({len(names)} frames in all)"
    raise ValueError(f"contact frame {name!r} is not a frame of robot {robot.name!r}; "
                     f"{'similar' if close else 'some'} frames: {', '.join(some)}{more}")


def _set_contact_options(option, contacts: FloorContact) -> None:
    option.cone = _CONES[contacts.cone.lower()]
    option.solver = _SOLVERS[contacts.solver.lower()]
    option.iterations = int(contacts.iterations)
    option.tolerance = float(contacts.tolerance)
    option.noslip_iterations = int(contacts.noslip_iterations)
    option.noslip_tolerance = float(contacts.noslip_tolerance)
    option.impratio = float(contacts.impratio)


def _add_floor(spec, contacts: FloorContact, root: str) -> None:
    spec.visual.quality.shadowsize = 8192
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.32, 0.36, 0.42], rgb2=[0.22, 0.25, 0.3], width=512, height=512,
                     mark=mujoco.mjtMark.mjMARK_EDGE, markrgb=[0.6, 0.6, 0.6])
    material = spec.add_material(name="grid", texrepeat=[4.0, 4.0], texuniform=True, reflectance=0.1)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.worldbody.add_light(name="spot", pos=[0.0, -2.0, 3.0], dir=[0.0, 0.6, -1.0], diffuse=[0.4, 0.4, 0.4],
                             targetbody=root, castshadow=False)
    spec.worldbody.add_geom(name=FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05],
                            material="grid", contype=_FLOOR_TYPE, conaffinity=_FLOOR_AFFINITY,
                            condim=contacts.condim, friction=[contacts.friction, 0.005, 0.0001],
                            solref=list(contacts.solref), solimp=list(contacts.solimp))


def _add_contact_geoms(robot: Robot, bodies: dict, contacts: FloorContact, contact_frames: list[int]) -> None:
    """The contact spheres and the body geoms, on the bodies of their frames' joints."""
    model = robot.model
    data = robot.create_data()
    pin.framesForwardKinematics(model, data, robot.neutral())
    physics = dict(contype=_ROBOT_TYPE, conaffinity=_ROBOT_AFFINITY, condim=contacts.condim,
                   friction=[contacts.friction, 0.005, 0.0001], solref=list(contacts.solref),
                   solimp=list(contacts.solimp), group=1)
    for fid in contact_frames:
        frame = model.frames[fid]
        bodies[frame.parentJoint].add_geom(name=frame.name, type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                           pos=frame.placement.translation.copy(), size=[contacts.radius, 0, 0],
                                           rgba=[0.12, 0.12, 0.12, 1.0], priority=1, **physics)
    for k, geom in enumerate(contacts.body_geoms):
        frame = model.frames[model.getFrameId(geom.frame)]
        in_joint = frame.placement  # frame -> its joint's body
        name = geom.name or f"{geom.frame}_{geom.shape}{k}"
        common = dict(name=name, rgba=list(geom.rgba), **physics)
        body = bodies[frame.parentJoint]
        if geom.shape == "capsule":
            oMi = data.oMi[frame.parentJoint]
            end = (oMi.inverse() * data.oMf[model.getFrameId(geom.to_frame)]).translation
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*in_joint.translation, *end],
                          size=[geom.size[0], 0, 0], **common)
        else:
            pos = in_joint.act(np.asarray(geom.pos, dtype=float))
            _, quat = se3_to_pos_quat(in_joint)
            shape = mujoco.mjtGeom.mjGEOM_SPHERE if geom.shape == "sphere" else mujoco.mjtGeom.mjGEOM_BOX
            size = list(geom.size) + [0.0] * (3 - len(geom.size))
            body.add_geom(type=shape, pos=pos, quat=quat, size=size, **common)


def _add_link_visual(body, ends: list[np.ndarray], inertia: pin.Inertia, rgba, name: str) -> None:
    """Visual-only geoms: a sphere at the joint and a capsule to each child joint (or to 2x the CoM)."""
    lever = np.asarray(inertia.lever, dtype=float)
    targets = [e for e in ends if np.linalg.norm(e) > 1e-6]
    if not targets and np.linalg.norm(lever) > 1e-6:
        targets = [2.0 * lever]
    size = max([np.linalg.norm(t) for t in targets] + [0.1])
    radius = min(0.05, max(0.01, 0.05 * size))
    common = dict(contype=0, conaffinity=0, group=1, density=0.0)
    body.add_geom(name=f"{name}_joint", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[1.3 * radius, 0, 0],
                  rgba=[0.2, 0.2, 0.2, 1.0], **common)
    for k, t in enumerate(targets):
        body.add_geom(name=f"{name}_link{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0.0, 0.0, 0.0, *t], size=[radius, 0, 0], rgba=rgba, **common)


class _FreeMap:
    """Index map of one free-flyer joint."""

    __slots__ = ("pin_q", "pin_v", "mj_q", "mj_v")

    def __init__(self, pin_q: int, pin_v: int, mj_q: int, mj_v: int):
        self.pin_q, self.pin_v, self.mj_q, self.mj_v = pin_q, pin_v, mj_q, mj_v


class MujocoPlant(Plant):
    """A plant stepped by ``mujoco.mj_step``.

    Parameters
    ----------
    robot:
        The idmpc robot; its Pinocchio joint names must name the MuJoCo joints.
    timestep, integrator:
        MuJoCo's step and integrator. ``None`` keeps those of ``mjmodel``, or
        ``5e-4`` s and ``"RK4"`` when the model is built here.
    mjmodel:
        A MuJoCo model to drive; by default one is built by
        :func:`mjmodel_from_robot`. It is copied, not modified.
    contact_settings:
        Description of the contact model, reported by :meth:`describe`
        (default: that of ``contacts``).
    contacts, effort_limits, joint_limits:
        The floor and contact spheres, and which limits the built model
        enforces; see :func:`mjmodel_from_robot` (by default: no contact, the
        motors limited to ``robot.effort_limit``, no joint limit). Only for a
        model built here.

    The torque ``u`` of :meth:`step` (size ``nv``, Pinocchio order) is held for
    the whole duration; only its actuated components reach the motors, clipped
    to the motors' ranges, and :attr:`applied_tau` is MuJoCo's
    ``qfrc_actuator`` (what the motors produced, after clipping) in Pinocchio's order.
    MuJoCo's automatic reset on divergence is disabled: a diverging simulation
    raises ``RuntimeError`` instead of silently restarting.
    """

    name = "mujoco"

    def __init__(self, robot: Robot, timestep: float | None = None, integrator: str | None = None,
                 mjmodel: mujoco.MjModel | None = None, contact_settings: dict | None = None, *,
                 contacts: FloorContact | None = None, effort_limits: bool = True, joint_limits: bool = False):
        super().__init__(robot)
        if mjmodel is None:
            mjmodel = mjmodel_from_robot(robot, 5e-4 if timestep is None else timestep,
                                         "RK4" if integrator is None else integrator, contacts=contacts,
                                         effort_limits=effort_limits, joint_limits=joint_limits)
            if contact_settings is None and contacts is not None:
                contact_settings = contacts.describe()
        else:
            if contacts is not None or not effort_limits or joint_limits:
                raise ValueError("contacts, effort_limits and joint_limits describe a model built here; "
                                 "they cannot be applied to a given mjmodel")
            if not isinstance(mjmodel, mujoco.MjModel):
                raise TypeError(f"mjmodel must be a mujoco.MjModel, got {type(mjmodel).__name__}")
            mjmodel = copy.deepcopy(mjmodel)
            if timestep is not None:
                mjmodel.opt.timestep = _check_timestep(timestep)
            if integrator is not None:
                mjmodel.opt.integrator = integrator_enum(integrator)
        mjmodel.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self.mjmodel = mjmodel
        self.mjdata = mujoco.MjData(mjmodel)
        self.timestep = float(mjmodel.opt.timestep)
        self.integrator = _INTEGRATOR_NAMES.get(int(mjmodel.opt.integrator), str(mjmodel.opt.integrator))
        self.contact_settings = None if contact_settings is None else dict(contact_settings)
        self._build_maps()
        self._renderer: mujoco.Renderer | None = None
        self._camera: mujoco.MjvCamera | None = None
        self._forces: dict[int, np.ndarray] = {}  # external forces: frame id -> force (world axes)
        self.reset(robot.neutral(), np.zeros(robot.nv))

    # ------------------------------------------------------------------ index maps
    def _build_maps(self) -> None:
        model, mj = self.robot.model, self.mjmodel
        if mj.nq != model.nq or mj.nv != model.nv:
            raise ValueError(f"MuJoCo model has nq={mj.nq}, nv={mj.nv}; robot {self.robot.name!r} has "
                             f"nq={model.nq}, nv={model.nv}")
        free_joints = [j for j in range(mj.njnt) if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        pin_q, pin_v, mj_q, mj_v = [], [], [], []
        self._free: list[_FreeMap] = []
        used = set()
        for j in range(1, model.njoints):
            jm, name = model.joints[j], model.names[j]
            kind = jm.shortname()
            jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0 and kind == "JointModelFreeFlyer" and len(free_joints) == 1:
                jid = free_joints[0]
            if jid < 0:
                raise ValueError(f"the MuJoCo model has no joint named {name!r}")
            jtype = mj.jnt_type[jid]
            if kind == "JointModelFreeFlyer":
                if jtype != mujoco.mjtJoint.mjJNT_FREE:
                    raise ValueError(f"joint {name!r} is a free flyer in Pinocchio but not free in MuJoCo")
                self._free.append(_FreeMap(jm.idx_q, jm.idx_v, mj.jnt_qposadr[jid], mj.jnt_dofadr[jid]))
            elif kind in _REVOLUTE + _PRISMATIC:
                expected = mujoco.mjtJoint.mjJNT_HINGE if kind in _REVOLUTE else mujoco.mjtJoint.mjJNT_SLIDE
                if jtype != expected:
                    raise ValueError(f"joint {name!r} is {kind} in Pinocchio but MuJoCo type {jtype}")
                pin_q.append(jm.idx_q)
                pin_v.append(jm.idx_v)
                mj_q.append(mj.jnt_qposadr[jid])
                mj_v.append(mj.jnt_dofadr[jid])
            else:
                raise ValueError(f"joint {name!r} has type {kind}, which MujocoPlant does not map")
            used.add(jid)
        if len(used) != mj.njnt:
            extra = [mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, k) for k in range(mj.njnt) if k not in used]
            raise ValueError(f"MuJoCo joints without a Pinocchio counterpart: {extra}")
        self._pin_q, self._pin_v = np.array(pin_q, dtype=int), np.array(pin_v, dtype=int)
        self._mj_q, self._mj_v = np.array(mj_q, dtype=int), np.array(mj_v, dtype=int)
        # actuators: pinocchio dof and gear of each
        dof_to_pin = np.full(mj.nv, -1, dtype=int)
        dof_to_pin[self._mj_v] = self._pin_v
        act_dofs, gears = [], []
        for a in range(mj.nu):
            aname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
            if mj.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
                raise ValueError(f"actuator {aname!r}: only joint transmissions are supported")
            dof = dof_to_pin[mj.jnt_dofadr[mj.actuator_trnid[a, 0]]]
            if dof < 0 or dof in set(int(i) for i in self.robot.passive_dofs):
                raise ValueError(f"actuator {aname!r} drives a passive degree of freedom")
            if (mj.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
                    or mj.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
                    or mj.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE):
                raise ValueError(f"actuator {aname!r} is not a plain motor")
            act_dofs.append(dof)
            gears.append(mj.actuator_gear[a, 0] * mj.actuator_gainprm[a, 0])
        missing = sorted(set(int(i) for i in self.robot.actuated_dofs) - set(act_dofs))
        if missing or len(set(act_dofs)) != len(act_dofs):
            raise ValueError(f"each actuated dof needs exactly one motor; missing dofs {missing}, "
                             f"motor dofs {act_dofs}")
        self._act_pin_dofs = np.array(act_dofs, dtype=int)
        self._act_scale = 1.0 / np.array(gears, dtype=float)

    # ------------------------------------------------------------------ conversions
    def to_mujoco(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos, qvel)`` of the Pinocchio state ``(q, v)``."""
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        qpos = np.empty(self.mjmodel.nq)
        qvel = np.empty(self.mjmodel.nv)
        qpos[self._mj_q] = q[self._pin_q]
        qvel[self._mj_v] = v[self._pin_v]
        for f in self._free:
            xyzw = q[f.pin_q + 3:f.pin_q + 7]
            qpos[f.mj_q:f.mj_q + 3] = q[f.pin_q:f.pin_q + 3]
            qpos[f.mj_q + 3] = xyzw[3]
            qpos[f.mj_q + 4:f.mj_q + 7] = xyzw[:3]
            R = pin.Quaternion(xyzw).toRotationMatrix()
            qvel[f.mj_v:f.mj_v + 3] = R @ v[f.pin_v:f.pin_v + 3]
            qvel[f.mj_v + 3:f.mj_v + 6] = v[f.pin_v + 3:f.pin_v + 6]
        return qpos, qvel

    def from_mujoco(self, qpos, qvel) -> tuple[np.ndarray, np.ndarray]:
        """Pinocchio ``(q, v)`` of the MuJoCo state ``(qpos, qvel)``."""
        qpos = np.asarray(qpos, dtype=float)
        qvel = np.asarray(qvel, dtype=float)
        q = np.empty(self.robot.nq)
        v = np.empty(self.robot.nv)
        q[self._pin_q] = qpos[self._mj_q]
        v[self._pin_v] = qvel[self._mj_v]
        for f in self._free:
            wxyz = qpos[f.mj_q + 3:f.mj_q + 7]
            q[f.pin_q:f.pin_q + 3] = qpos[f.mj_q:f.mj_q + 3]
            q[f.pin_q + 3:f.pin_q + 6] = wxyz[1:]
            q[f.pin_q + 6] = wxyz[0]
            R = pin.Quaternion(q[f.pin_q + 3:f.pin_q + 7]).toRotationMatrix()
            v[f.pin_v:f.pin_v + 3] = R.T @ qvel[f.mj_v:f.mj_v + 3]
            v[f.pin_v + 3:f.pin_v + 6] = qvel[f.mj_v + 3:f.mj_v + 6]
        return q, v

    def force_from_mujoco(self, qfrc, qpos=None) -> np.ndarray:
        """Pinocchio generalized force of a MuJoCo one (same power on the same motion)."""
        qfrc = np.asarray(qfrc, dtype=float)
        qpos = self.mjdata.qpos if qpos is None else np.asarray(qpos, dtype=float)
        tau = np.zeros(self.robot.nv)
        tau[self._pin_v] = qfrc[self._mj_v]
        for f in self._free:
            w, x, y, z = qpos[f.mj_q + 3:f.mj_q + 7]
            R = pin.Quaternion(w, x, y, z).toRotationMatrix()
            tau[f.pin_v:f.pin_v + 3] = R.T @ qfrc[f.mj_v:f.mj_v + 3]
            tau[f.pin_v + 3:f.pin_v + 6] = qfrc[f.mj_v + 3:f.mj_v + 6]
        return tau

    # ------------------------------------------------------------------ Plant API
    def reset(self, q, v, time: float = 0.0) -> None:
        q, v = self.robot.check_state(q, v, "plant reset")
        q = q.copy()
        for f in self._free:
            n = np.linalg.norm(q[f.pin_q + 3:f.pin_q + 7])
            if abs(n - 1.0) > 1e-3:
                raise ValueError(f"plant reset: the base quaternion has norm {n}, expected 1")
            q[f.pin_q + 3:f.pin_q + 7] /= n
        d = self.mjdata
        mujoco.mj_resetData(self.mjmodel, d)  # clears xfrc_applied
        self._forces.clear()
        d.qpos[:], d.qvel[:] = self.to_mujoco(q, v)
        d.time = float(time)
        mujoco.mj_forward(self.mjmodel, d)
        self.time = float(time)
        self.applied_tau = np.zeros(self.robot.nv)

    def step(self, u, duration: float) -> None:
        u = self._check_torque(u)
        duration = float(duration)
        if not np.isfinite(duration) or duration <= 0:
            raise ValueError(f"duration must be positive, got {duration}")
        n = int(round(duration / self.timestep))
        if n < 1 or abs(n * self.timestep - duration) > 1e-9:
            raise ValueError(f"duration {duration} s is not a multiple of the MuJoCo timestep {self.timestep} s")
        m, d = self.mjmodel, self.mjdata
        d.ctrl[:] = u[self._act_pin_dofs] * self._act_scale
        bad = int(mujoco.mjtWarning.mjWARN_BADQACC)
        warnings_before = int(d.warning[bad].number)
        for _ in range(n):
            mujoco.mj_step(m, d)
        if (int(d.warning[bad].number) != warnings_before
                or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)))):
            raise RuntimeError(f"MuJoCo simulation diverged between t={self.time:.6g} s and "
                               f"t={self.time + duration:.6g} s")
        self.applied_tau = self.force_from_mujoco(d.qfrc_actuator)
        self.time += duration

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        return self.from_mujoco(self.mjdata.qpos, self.mjdata.qvel)

    def describe(self) -> dict:
        opt = self.mjmodel.opt
        out = {"plant": self.name, "timestep": self.timestep, "integrator": self.integrator}
        contacts = not (opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)) and any(
            self.mjmodel.geom_contype[g] or self.mjmodel.geom_conaffinity[g] for g in range(self.mjmodel.ngeom))
        out["contacts"] = bool(contacts)
        out["effort_limits"] = bool(self.mjmodel.actuator_ctrllimited.any() or self.mjmodel.actuator_forcelimited.any())
        out["joint_limits"] = bool(self.mjmodel.jnt_limited.any())
        if contacts:
            out["solver"] = {
                "solver": mujoco.mjtSolver(opt.solver).name,
                "cone": mujoco.mjtCone(opt.cone).name,
                "iterations": int(opt.iterations),
                "tolerance": float(opt.tolerance),
                "noslip_iterations": int(opt.noslip_iterations),
                "noslip_tolerance": float(opt.noslip_tolerance),
                "impratio": float(opt.impratio),
            }
        if self.contact_settings is not None:
            out["contact_settings"] = dict(self.contact_settings)
        return out

    # ------------------------------------------------------------------ limits
    def set_torque_limits(self, lower, upper) -> None:
        """Each motor's control and force range: ``lower[i] <= u_i <= upper[i]`` on the actuated dof i
        (``lower``, ``upper`` of size nv in Pinocchio's order; an infinite pair: that motor unlimited).
        Replaces the ranges the model was built with (the robot's effort limits)."""
        lower, upper = self._limit_pair(lower, upper, "torque limits")
        m = self.mjmodel
        for a, dof in enumerate(self._act_pin_dofs):
            lo, hi = lower[dof] / self._act_scale[a], upper[dof] / self._act_scale[a]
            lo, hi = min(lo, hi), max(lo, hi)
            bounded = bool(np.isfinite(lo) or np.isfinite(hi))
            m.actuator_ctrllimited[a] = m.actuator_forcelimited[a] = int(bounded)
            m.actuator_ctrlrange[a] = m.actuator_forcerange[a] = (lo, hi) if bounded else (0.0, 0.0)

    def set_joint_ranges(self, lower, upper) -> None:
        """The hinge and slide joints' ranges (MuJoCo's joint limits): ``lower``, ``upper`` of size nq in
        Pinocchio's order; a joint with both bounds finite is limited to them, the others are not."""
        nq = self.robot.nq
        lower, upper = (np.asarray(x, dtype=float) for x in (lower, upper))
        if lower.shape != (nq,) or upper.shape != (nq,) or np.isnan(lower).any() or np.isnan(upper).any():
            raise ValueError(f"joint ranges must be two arrays of {nq} numbers (+-inf: no limit), got {lower}, "
                             f"{upper}")
        m = self.mjmodel
        qadr_to_joint = {int(m.jnt_qposadr[j]): j for j in range(m.njnt)}
        for pq, mq in zip(self._pin_q, self._mj_q):
            j = qadr_to_joint[int(mq)]
            lo, hi = float(lower[pq]), float(upper[pq])
            limited = np.isfinite(lo) and np.isfinite(hi)
            if limited and lo >= hi:
                raise ValueError(f"joint range of coordinate {pq}: lower {lo} must be below upper {hi}")
            m.jnt_limited[j] = int(limited)
            m.jnt_range[j] = (lo, hi) if limited else (0.0, 0.0)

    def _limit_pair(self, lower, upper, what):
        nv = self.robot.nv
        lower, upper = (np.asarray(x, dtype=float) for x in (lower, upper))
        if lower.shape != (nv,) or upper.shape != (nv,) or np.isnan(lower).any() or np.isnan(upper).any():
            raise ValueError(f"{what} must be two arrays of {nv} numbers (+-inf: no limit), got {lower}, {upper}")
        if np.any(lower >= upper):
            raise ValueError(f"{what}: lower must be below upper, got {lower}, {upper}")
        return lower, upper

    # ------------------------------------------------------------------ disturbances
    def set_joint_friction(self, damping, coulomb) -> None:
        """MuJoCo's joint ``damping`` and ``frictionloss`` (dry friction, with stiction) of each dof."""
        damping, coulomb = (np.asarray(x, dtype=float) for x in (damping, coulomb))
        for label, x in (("damping", damping), ("coulomb", coulomb)):
            if x.shape != (self.robot.nv,) or not np.all(np.isfinite(x)) or np.any(x < 0):
                raise ValueError(f"{label} must be {self.robot.nv} finite numbers >= 0, got {x}")
        for f in self._free:
            if np.any(damping[f.pin_v:f.pin_v + 6]) or np.any(coulomb[f.pin_v:f.pin_v + 6]):
                raise ValueError("a free joint has no joint friction: its entries must be 0")
        self.mjmodel.dof_damping[self._mj_v] = damping[self._pin_v]
        self.mjmodel.dof_frictionloss[self._mj_v] = coulomb[self._pin_v]

    def set_external_force(self, frame: int, force) -> None:
        """MuJoCo's ``xfrc_applied`` on the body of the frame's parent joint: ``force`` and its moment about
        the body's centre of mass, the moment arm taken at the call (held over the next :meth:`step`)."""
        forces = self._forces
        if force is None:
            forces.pop(int(frame), None)
        else:
            force = np.asarray(force, dtype=float)
            if force.shape != (3,) or not np.all(np.isfinite(force)):
                raise ValueError(f"external force must be 3 finite numbers, got {force}")
            forces[int(frame)] = force.copy()
        d = self.mjdata
        d.xfrc_applied[:] = 0.0
        model = self.robot.model
        for fid, f in forces.items():
            fr = model.frames[fid]
            b = self._joint_body(fr.parentJoint)
            point = d.xpos[b] + d.xmat[b].reshape(3, 3) @ fr.placement.translation
            d.xfrc_applied[b, :3] += f
            d.xfrc_applied[b, 3:] += np.cross(point - d.xipos[b], f)

    def _joint_body(self, joint: int) -> int:
        """The MuJoCo body carrying Pinocchio joint ``joint`` (its joint at the body's origin)."""
        mj = self.mjmodel
        if joint == 0:
            return 0
        name = self.robot.model.names[joint]
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:  # the root free joint under another name (see _build_maps)
            jid = next(j for j in range(mj.njnt) if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
        if np.any(np.abs(mj.jnt_pos[jid]) > 1e-12):
            raise ValueError(f"the MuJoCo joint {name!r} is not at its body's origin")
        return int(mj.jnt_bodyid[jid])

    # ------------------------------------------------------------------ rendering
    def default_camera(self) -> mujoco.MjvCamera:
        """A free camera looking at the robot: side view of a fixed base, 3/4 view following a floating base."""
        m, d = self.mjmodel, self.mjdata
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(m, cam)
        root = 1 if m.nbody > 1 else 0
        floating = bool(self._free)
        reach = 0.0
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == 0 or m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            reach = max(reach, np.linalg.norm(d.geom_xpos[g] - d.xpos[root]) + m.geom_rbound[g])
        reach = max(reach, 0.3)
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self._lookat(floating, root)
        if floating:
            cam.distance, cam.azimuth, cam.elevation = 3.0 * reach, 135.0, -20.0
        else:
            cam.distance, cam.azimuth, cam.elevation = 2.5 * reach, 90.0, -5.0
        return cam

    def _lookat(self, floating: bool, root: int) -> np.ndarray:
        target = self.mjdata.xpos[root].copy()
        if floating:  # halfway between the base and the floor below it
            target[2] *= 0.6
        return target

    def render(self, width: int = 640, height: int = 480, camera=None) -> np.ndarray:
        """Render the current state offscreen: an ``(height, width, 3)`` ``uint8`` image.

        ``camera`` is ``None`` (default free camera, see :meth:`default_camera`), a
        camera name or id of the model, or a ``mujoco.MjvCamera``.
        """
        width, height = int(width), int(height)
        if width < 1 or height < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        vis = self.mjmodel.vis.global_
        if width > vis.offwidth or height > vis.offheight:
            vis.offwidth, vis.offheight = max(width, vis.offwidth), max(height, vis.offheight)
            self._close_renderer()
        r = self._renderer
        if r is None or r.width != width or r.height != height:
            self._close_renderer()
            r = self._renderer = mujoco.Renderer(self.mjmodel, height=height, width=width)
        if camera is None:
            if self._camera is None:
                self._camera = self.default_camera()
            elif self._free:  # follow the floating base
                self._camera.lookat[:] = self._lookat(True, 1)
            camera = self._camera
        r.update_scene(self.mjdata, camera=camera)
        return r.render().copy()

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        self._close_renderer()
