"""ANYmal B on a floor in MuJoCo: the generic model of :func:`mjmodel_from_robot` with ANYmal's settings.

What is ANYmal's here is configuration only: the contact frames (the feet), the
radius of the contact spheres centred at them, the friction, and a few coarse
link geoms (base box, hip, thigh and knee capsules) that collide with the floor
so that a fall shows as a contact of the body with the floor. Masses and
inertias are Pinocchio's (the builder copies them), the motors are limited to
the URDF's effort limits, and the joints have no range (Pinocchio's dynamics
has none). The standing pose is :func:`idmpc.robot.anymal.standing_configuration`.
"""

from __future__ import annotations

from ..robot import Robot
from ..robot.anymal import FOOT_FRAMES, FOOT_RADIUS, LEGS, anymal
from .mujoco_plant import (FLOOR_GEOM, CollisionGeom, FloorContact, MujocoPlant, _check_timestep, integrator_enum,
                           mjmodel_from_robot, mujoco)

__all__ = ["anymal_mjmodel", "anymal_plant", "anymal_contacts", "anymal_contact_settings", "FLOOR_GEOM",
           "foot_geom_names"]

_ORANGE, _GREY = (0.9, 0.45, 0.1, 1.0), (0.55, 0.55, 0.58, 1.0)
#: floor-colliding link geoms: the base box and, per leg, capsules along hip, thigh and knee
BODY_GEOMS = (CollisionGeom("base", "box", (0.2655, 0.135, 0.12), pos=(0.0, 0.0, 0.08), name="base_box",
                            rgba=_GREY),) + tuple(
    geom for leg in LEGS for geom in (
        CollisionGeom(f"{leg}_HIP", "capsule", (0.05,), to_frame=f"{leg}_THIGH", name=f"{leg}_hip", rgba=_ORANGE),
        CollisionGeom(f"{leg}_THIGH", "capsule", (0.04,), to_frame=f"{leg}_SHANK", name=f"{leg}_thigh",
                      rgba=_ORANGE),
        CollisionGeom(f"{leg}_SHANK", "capsule", (0.035,), to_frame=f"{leg}_ADAPTER", name=f"{leg}_knee",
                      rgba=_GREY),
    ))


_SOLVER_SETTINGS = ("solref", "solimp", "cone", "impratio", "solver", "iterations", "tolerance", "noslip_iterations",
                    "noslip_tolerance")


def foot_geom_names() -> tuple[str, ...]:
    """Names of the MuJoCo contact spheres: the foot frame names."""
    return tuple(FOOT_FRAMES)


def anymal_contacts(foot_radius: float = FOOT_RADIUS, friction: float = 1.0, **solver) -> FloorContact:
    """ANYmal's :class:`FloorContact`: 1 cm spheres at the four feet, ``friction`` 1, the coarse link geoms.

    ``solver`` overrides the contact solver settings of :class:`FloorContact`
    (``solref``, ``solimp``, ``cone``, ``noslip_iterations``, ...).
    """
    unknown = sorted(set(solver) - set(_SOLVER_SETTINGS))
    if unknown:
        raise TypeError(f"unexpected keyword argument {unknown[0]!r}; ANYmal's contact settings are foot_radius, "
                        f"friction, {', '.join(_SOLVER_SETTINGS)}")
    return FloorContact(frames=FOOT_FRAMES, radius=foot_radius, friction=friction, condim=3, body_geoms=BODY_GEOMS,
                        **solver)


def anymal_contact_settings(timestep: float = 5e-4, integrator: str = "implicitfast", **contacts) -> dict:
    """Every setting of the ANYmal plant, checked, as a JSON-friendly dict.

    ``timestep`` 0.5 ms; ``integrator`` ``"implicitfast"`` (MuJoCo's
    recommended integrator with contacts; there is no joint damping, so it is
    semi-implicit Euler here); ``contacts`` go to :func:`anymal_contacts`.
    """
    timestep = _check_timestep(timestep)
    integrator_enum(integrator)
    settings = anymal_contacts(**contacts)
    return {"timestep": timestep, "integrator": integrator, **settings.describe(),
            "joint_limits": False, "effort_limits": True}


def anymal_mjmodel(robot: Robot | None = None, timestep: float = 5e-4, integrator: str = "implicitfast",
                   **contacts) -> mujoco.MjModel:
    """The MuJoCo model of ANYmal B on a floor; settings as :func:`anymal_contact_settings`.

    Bodies and joints carry Pinocchio's joint names (the free joint is
    ``root_joint``); the contact spheres are geoms named after the foot frames
    and the floor is the geom :data:`FLOOR_GEOM`.
    """
    robot = anymal() if robot is None else robot
    return mjmodel_from_robot(robot, timestep, integrator, contacts=anymal_contacts(**contacts),
                              effort_limits=True, joint_limits=False)


def anymal_plant(robot: Robot | None = None, **kwargs) -> MujocoPlant:
    """A :class:`MujocoPlant` of ANYmal on a floor; ``kwargs`` go to :func:`anymal_mjmodel`."""
    robot = anymal() if robot is None else robot
    model = anymal_mjmodel(robot, **kwargs)
    return MujocoPlant(robot, mjmodel=model, contact_settings=anymal_contact_settings(**kwargs))
