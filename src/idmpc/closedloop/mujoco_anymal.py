"""ANYmal B on a floor in MuJoCo, from the same URDF as the Pinocchio model.

The URDF of example-robot-data does not compile in MuJoCo as shipped (the dummy
``base`` link has a non-positive-definite inertia and the ``package://`` meshes
cannot be found), so :func:`anymal_mjmodel` edits its text first: the bogus
off-diagonal terms of ``base`` are zeroed (they are 1e-6 kg m^2, against base
inertias of 0.2 to 0.6 kg m^2) and every ``<visual>``/``<collision>`` is dropped.
Then, in the ``MjSpec``: a free joint ``root_joint`` on ``base``, no joint
limits or effort limits (Pinocchio's dynamics has none), motors on the 12 leg
joints, a floor, and one contact sphere of radius ``foot_radius`` *centred at*
each foot frame, so that the point the controller constrains is where the plant's
contact really is (see the paper notes: the stock 3.1 cm spheres, offset 2.3 cm
from the foot frame, roll under a position-stabilised contact).

Collisions: the feet and a few coarse link geoms (base box, hips, thighs,
knees) collide with the floor only, so a fall shows as a contact of the body
with the floor; links never collide with each other.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET

import numpy as np

from ..robot import Robot
from ..robot.anymal import (
    FOOT_FRAMES,
    FOOT_RADIUS,
    JOINT_NAMES,
    LEGS,
    anymal,
    anymal_urdf_path,
)
from .mujoco_plant import MAX_RENDER_SIZE, MujocoPlant, integrator_enum, mujoco

logger = logging.getLogger(__name__)

__all__ = ["anymal_mjmodel", "anymal_plant", "anymal_contact_settings", "FLOOR_GEOM", "foot_geom_names"]

FLOOR_GEOM = "floor"
# collision bits: the floor collides with robot geoms, robot geoms not with each other
_FLOOR_TYPE, _FLOOR_AFFINITY = 1, 2
_ROBOT_TYPE, _ROBOT_AFFINITY = 2, 1


def foot_geom_names() -> tuple[str, ...]:
    """Names of the MuJoCo contact spheres: the foot frame names."""
    return tuple(FOOT_FRAMES)


def anymal_contact_settings(timestep: float = 5e-4, foot_radius: float = FOOT_RADIUS, friction: float = 1.0,
                            noslip_iterations: int = 20, noslip_tolerance: float = 1e-10,
                            solref: tuple[float, float] = (0.004, 1.0),
                            solimp: tuple[float, ...] = (0.95, 0.99, 0.001, 0.5, 2.0),
                            cone: str = "elliptic", impratio: float = 1.0, solver: str = "Newton",
                            iterations: int = 100, tolerance: float = 1e-10,
                            integrator: str = "implicitfast") -> dict:
    """Every setting of the ANYmal contact model, checked, as a JSON-friendly dict.

    Defaults (see the module and the tests for what they give):

    * ``timestep`` 0.5 ms;
    * ``integrator`` ``"implicitfast"`` (MuJoCo's recommended integrator with
      contacts; there is no joint damping, so it is semi-implicit Euler here);
    * foot spheres of radius ``foot_radius`` 1 cm centred at the foot frames,
      ``condim`` 3 (point contact, sliding friction, no torsional/rolling
      friction, as the controller's point-contact model), ``friction`` 1.0;
    * ``solref`` (0.004 s, 1.0): a time constant five times shorter than MuJoCo's
      default (0.02, 1), still four times MuJoCo's stability floor of
      2 x ``timestep`` (1 ms); with ``solimp`` (0.95, 0.99, 1 mm, 0.5, 2), harder
      than the default (0.9, 0.95, ...), ANYmal standing under a joint PD sinks
      0.3 mm into the floor instead of 6.5 to 9 mm with the defaults;
    * elliptic friction cones (isotropic, the friction cone of a point-contact
      controller), Newton solver, 100 iterations, tolerance 1e-10;
    * MuJoCo's no-slip post-processing, ``noslip_iterations`` 20, which removes
      the creep of soft sticking contacts: standing 3 s under a joint PD, the
      feet moved 0.13 mm with it and 24 mm without it.

    With ``timestep`` above 2 ms, ``solref[0]`` falls below MuJoCo's floor and
    a warning is logged (MuJoCo then uses 2 x ``timestep``).
    """
    timestep = float(timestep)
    if not np.isfinite(timestep) or timestep <= 0:
        raise ValueError(f"timestep must be positive, got {timestep}")
    for label, value in (("foot_radius", foot_radius), ("friction", friction)):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{label} must be positive, got {value}")
    if int(noslip_iterations) < 0 or int(iterations) < 1:
        raise ValueError("noslip_iterations must be >= 0 and iterations >= 1")
    solref = tuple(float(x) for x in solref)
    solimp = tuple(float(x) for x in solimp)
    if len(solref) != 2 or len(solimp) != 5:
        raise ValueError(f"solref has 2 numbers and solimp 5, got {solref} and {solimp}")
    if solref[0] > 0 and solref[0] < 2 * timestep:
        logger.warning("solref time constant %g s is below 2 x timestep = %g s: MuJoCo will use %g s",
                       solref[0], 2 * timestep, 2 * timestep)
    if cone.lower() not in ("elliptic", "pyramidal"):
        raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {cone!r}")
    if solver.lower() not in ("newton", "cg", "pgs"):
        raise ValueError(f"solver must be 'Newton', 'CG' or 'PGS', got {solver!r}")
    integrator_enum(integrator)
    return {
        "timestep": timestep,
        "integrator": integrator,
        "foot_radius": float(foot_radius),
        "foot_geom": "sphere centred at the foot frame",
        "condim": 3,
        "friction": float(friction),
        "solref": list(solref),
        "solimp": list(solimp),
        "cone": cone.lower(),
        "impratio": float(impratio),
        "solver": solver,
        "iterations": int(iterations),
        "tolerance": float(tolerance),
        "noslip_iterations": int(noslip_iterations),
        "noslip_tolerance": float(noslip_tolerance),
        "collisions": "feet and base/hip/thigh/knee geoms with the floor only; no self-collision",
        "joint_limits": False,
        "effort_limits": False,
    }


def _clean_urdf_text(path) -> str:
    """The URDF without visuals/collisions and with a valid inertia on the dummy base link."""
    root = ET.parse(str(path)).getroot()
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for element in link.findall(tag):
                link.remove(element)
        inertia = link.find("inertial/inertia")
        if inertia is not None:
            full = np.array([[float(inertia.get("ixx", 0)), float(inertia.get("ixy", 0)), float(inertia.get("ixz", 0))],
                             [float(inertia.get("ixy", 0)), float(inertia.get("iyy", 0)), float(inertia.get("iyz", 0))],
                             [float(inertia.get("ixz", 0)), float(inertia.get("iyz", 0)), float(inertia.get("izz", 0))]])
            if np.linalg.eigvalsh(full).min() <= 0.0:
                logger.debug("link %s: non-positive-definite inertia, off-diagonal terms dropped",
                             link.get("name"))
                for key in ("ixy", "ixz", "iyz"):
                    inertia.set(key, "0")
    for element in root.iter():  # no mesh can be resolved: drop any left
        for child in list(element):
            if child.tag == "mesh":
                element.remove(child)
    return ET.tostring(root, encoding="unicode")


def anymal_mjmodel(robot: Robot | None = None, timestep: float = 5e-4, foot_radius: float = FOOT_RADIUS,
                   friction: float = 1.0, noslip_iterations: int = 20, solref=(0.004, 1.0),
                   solimp=(0.95, 0.99, 0.001, 0.5, 2.0), cone: str = "elliptic", impratio: float = 1.0,
                   solver: str = "Newton", iterations: int = 100, tolerance: float = 1e-10,
                   integrator: str = "implicitfast", noslip_tolerance: float = 1e-10) -> mujoco.MjModel:
    """The MuJoCo model of ANYmal B on a floor; settings as :func:`anymal_contact_settings`.

    ``robot``, if given, is checked against the result (joint names, total mass).
    Bodies and joints keep their URDF names, plus the free joint ``root_joint``
    (Pinocchio's name); the contact spheres are geoms named after the foot
    frames and the floor is the geom :data:`FLOOR_GEOM`. The settings as a dict:
    :func:`anymal_contact_settings` with the same arguments, which
    :func:`anymal_plant` hands to the plant for :meth:`MujocoPlant.describe`.
    """
    settings = anymal_contact_settings(timestep=timestep, foot_radius=foot_radius, friction=friction,
                                       noslip_iterations=noslip_iterations, solref=solref, solimp=solimp,
                                       cone=cone, impratio=impratio, solver=solver, iterations=iterations,
                                       tolerance=tolerance, integrator=integrator,
                                       noslip_tolerance=noslip_tolerance)
    spec = mujoco.MjSpec.from_string(_clean_urdf_text(anymal_urdf_path()))
    spec.modelname = "anymal"
    c = spec.compiler
    c.fusestatic = False  # keep the FOOT/ADAPTER bodies and their names
    c.discardvisual = False
    c.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE  # URDF inertias only
    c.balanceinertia = False
    c.autolimits = False

    o = spec.option
    o.timestep = settings["timestep"]
    o.integrator = integrator_enum(settings["integrator"])
    o.gravity = [0.0, 0.0, -9.81]
    o.cone = mujoco.mjtCone.mjCONE_ELLIPTIC if settings["cone"] == "elliptic" else mujoco.mjtCone.mjCONE_PYRAMIDAL
    o.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG,
                "pgs": mujoco.mjtSolver.mjSOL_PGS}[settings["solver"].lower()]
    o.iterations = settings["iterations"]
    o.tolerance = settings["tolerance"]
    o.noslip_iterations = settings["noslip_iterations"]
    o.noslip_tolerance = settings["noslip_tolerance"]
    o.impratio = settings["impratio"]
    spec.visual.global_.offwidth, spec.visual.global_.offheight = MAX_RENDER_SIZE
    spec.visual.quality.shadowsize = 8192

    for joint in spec.joints:
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
        joint.damping = [0.0] * len(joint.damping) if np.ndim(joint.damping) else 0.0
        joint.frictionloss = 0.0
        joint.armature = 0.0
        joint.stiffness = [0.0] * len(joint.stiffness) if np.ndim(joint.stiffness) else 0.0
    spec.body("base").add_freejoint(name="root_joint")
    for name in JOINT_NAMES:
        spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT, gear=[1.0, 0, 0, 0, 0, 0],
                          ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE,
                          forcelimited=mujoco.mjtLimited.mjLIMITED_FALSE)

    _add_scene(spec, settings)
    _add_robot_geoms(spec, settings)
    model = spec.compile()
    if robot is not None:
        _check_against_robot(model, robot)
    logger.debug("built MuJoCo ANYmal: nbody=%d ngeom=%d nu=%d, settings %s",
                 model.nbody, model.ngeom, model.nu, settings)
    return model


def _add_scene(spec, settings: dict) -> None:
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.32, 0.36, 0.42], rgb2=[0.22, 0.25, 0.3], width=512, height=512,
                     mark=mujoco.mjtMark.mjMARK_EDGE, markrgb=[0.6, 0.6, 0.6])
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.55, 0.7, 0.85], rgb2=[0.1, 0.1, 0.15],
                     width=256, height=256)
    material = spec.add_material(name="grid", texrepeat=[4.0, 4.0], texuniform=True, reflectance=0.1)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    world = spec.worldbody
    world.add_light(name="sun", pos=[0.0, 0.0, 5.0], dir=[0.2, 0.3, -1.0],
                    type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.8, 0.8, 0.8], castshadow=True)
    world.add_light(name="spot", pos=[0.0, -2.0, 3.0], dir=[0.0, 0.6, -1.0], diffuse=[0.4, 0.4, 0.4],
                    targetbody="base", castshadow=False)
    world.add_geom(name=FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05], material="grid",
                   contype=_FLOOR_TYPE, conaffinity=_FLOOR_AFFINITY, condim=settings["condim"],
                   friction=[settings["friction"], 0.005, 0.0001],
                   solref=settings["solref"], solimp=settings["solimp"])


def _add_robot_geoms(spec, settings: dict) -> None:
    """Foot contact spheres, coarse floor-only collision geoms and visual capsules."""
    orange, grey, dark = [0.9, 0.45, 0.1, 1.0], [0.55, 0.55, 0.58, 1.0], [0.12, 0.12, 0.12, 1.0]
    coarse = dict(contype=_ROBOT_TYPE, conaffinity=_ROBOT_AFFINITY, condim=3, group=1)
    visual = dict(contype=0, conaffinity=0, group=2)
    capsule, box, sphere = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE
    base = spec.body("base")
    base.add_geom(name="base_box", type=box, pos=[0.0, 0.0, 0.08], size=[0.2655, 0.135, 0.12],
                  rgba=grey, **coarse)
    for leg in LEGS:
        hip, thigh, shank = spec.body(f"{leg}_HIP"), spec.body(f"{leg}_THIGH"), spec.body(f"{leg}_SHANK")
        adapter, foot = spec.body(f"{leg}_ADAPTER"), spec.body(f"{leg}_FOOT")
        hip.add_geom(name=f"{leg}_hip", type=capsule, fromto=[0.0, 0.0, 0.0, *thigh.pos], size=[0.05, 0, 0],
                     rgba=orange, **coarse)
        thigh.add_geom(name=f"{leg}_thigh", type=capsule, fromto=[0.0, 0.0, 0.0, *shank.pos], size=[0.04, 0, 0],
                       rgba=orange, **coarse)
        shank.add_geom(name=f"{leg}_knee", type=capsule, fromto=[0.0, 0.0, 0.0, *adapter.pos], size=[0.035, 0, 0],
                       rgba=grey, **coarse)
        # the lower leg: visual only, ending just above the contact sphere so it never touches the floor
        end = np.asarray(foot.pos, dtype=float)
        end = end * (1.0 - 0.03 / np.linalg.norm(end))
        adapter.add_geom(name=f"{leg}_shin", type=capsule, fromto=[0.0, 0.0, 0.0, *end], size=[0.015, 0, 0],
                         rgba=dark, **visual)
        foot.add_geom(name=f"{leg}_FOOT", type=sphere, pos=[0.0, 0.0, 0.0], size=[settings["foot_radius"], 0, 0],
                      rgba=dark, contype=_ROBOT_TYPE, conaffinity=_ROBOT_AFFINITY, condim=settings["condim"],
                      friction=[settings["friction"], 0.005, 0.0001], solref=settings["solref"],
                      solimp=settings["solimp"], priority=1, group=1)


def _check_against_robot(model: mujoco.MjModel, robot: Robot) -> None:
    names = set(robot.joint_names)
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if name not in names:
            raise ValueError(f"MuJoCo joint {name!r} is not a joint of robot {robot.name!r}")
    pin_mass = sum(robot.model.inertias[j].mass for j in range(1, robot.model.njoints))
    mj_mass = float(model.body_mass.sum())
    if abs(pin_mass - mj_mass) > 1e-9 * max(1.0, pin_mass):
        raise ValueError(f"MuJoCo mass {mj_mass} kg differs from Pinocchio's {pin_mass} kg")


def anymal_plant(robot: Robot | None = None, **kwargs) -> MujocoPlant:
    """A :class:`MujocoPlant` of ANYmal on a floor; ``kwargs`` go to :func:`anymal_mjmodel`."""
    robot = anymal() if robot is None else robot
    model = anymal_mjmodel(robot, **kwargs)
    keys = ("timestep", "foot_radius", "friction", "noslip_iterations", "solref", "solimp", "cone", "impratio",
            "solver", "iterations", "tolerance", "integrator", "noslip_tolerance")
    settings = anymal_contact_settings(**{k: v for k, v in kwargs.items() if k in keys})
    return MujocoPlant(robot, mjmodel=model, contact_settings=settings)
