"""The quadrupeds of the standing-and-twisting experiment (:mod:`idmpc.experiments.anymal`): what is each
robot's own is a :class:`QuadrupedConfig`, the rest of the experiment is shared.

A configuration names the robot of example-robot-data (its foot frames are the library's, Pinocchio's
leg order), its standing joint angles (the joint reference and the initial pose), the radius of the
plant's contact spheres, the coarse link geoms that show a fall as a contact with the floor, and the
joint PD gains that settle it on the floor before the run. The length targets of the summary (base
height error, foot slip, the fall height) are ANYmal's times :meth:`QuadrupedConfig.length_scale`, the
robot's standing base height over ANYmal's; the angle targets (yaw amplitude ratio, yaw rms) are ANYmal's.

Solo12 is the second robot (2.5 kg, standing 0.48 x ANYmal's height): it stands and twists with the
experiment's default weights, its base orientation weight raised (see its configuration), and trots under
``idmpc gait --robot solo12`` with the gait's default weights (ANYmal's), its step height and the summary's
length criteria scaled by the same factor, at its own default speed (:data:`SOLO12_GAIT_SPEED`). Go1's URDF
loads and builds in MuJoCo too, but it is not configured here (no measured standing pose and gains).
"""

from __future__ import annotations

import dataclasses

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["QuadrupedConfig", "QUADRUPEDS", "quadruped_config"]


@dataclass(frozen=True)
class QuadrupedConfig:
    """A quadruped of example-robot-data in the twisting experiment.

    ``name``: the robot of :data:`idmpc.robot.library.EXAMPLE_ROBOTS` (its ``feet`` are the contact frames);
    ``standing_joints``: the 12 joint angles (Pinocchio's order) of the standing pose and of the joint
    reference; ``foot_radius``: the plant's contact spheres (m), centred at the foot frames; ``body_geoms``:
    :class:`~idmpc.closedloop.mujoco_plant.CollisionGeom` on the links (a fall is their touching the
    floor); ``settle_gains``: (kp N m/rad, kd N m s/rad) of the joint PD of the settling;
    ``base_orientation_scale``: the default weights' base orientation factor, if not the experiment's; ``loader`` and
    ``plant_factory``: the robot's own loader / plant builder if it has one (ANYmal's checks its joint
    order and keeps its plant), else :func:`idmpc.robot.load` and :meth:`plant`.
    """

    name: str
    standing_joints: tuple[float, ...]
    foot_radius: float
    body_geoms: tuple = ()
    settle_gains: tuple[float, float] = (200.0, 5.0)
    friction: float = 1.0
    #: the base orientation (quaternion) weights, times the paper's (None: the experiment's default)
    base_orientation_scale: float | None = None
    loader: Callable | None = None
    plant_factory: Callable | None = None
    #: the name in figure titles
    label: str = ""
    #: ``idmpc gait``'s default forward speed [m/s] (its command without --vx)
    gait_speed: float = 0.3
    #: ``idmpc gait``'s weights: (name, value) pairs of :class:`~idmpc.gait.GaitWeights` in place of its
    #: defaults (ANYmal's), () for none
    gait_weights: tuple = ()

    @property
    def feet(self) -> tuple[str, ...]:
        from ..robot.library import EXAMPLE_ROBOTS
        return EXAMPLE_ROBOTS[self.name].feet

    @property
    def joints(self) -> np.ndarray:
        q = np.array(self.standing_joints, dtype=float)
        q.setflags(write=False)
        return q

    def load(self):
        """The robot (free-flyer base), its foot frames checked."""
        if self.loader is not None:
            return self.loader()
        from ..robot.library import load
        robot = load(self.name)
        if robot.nq != 7 + len(self.standing_joints):
            raise ValueError(f"{self.name}: {robot.nq - 7} joint coordinates, the configuration gives "
                             f"{len(self.standing_joints)} standing angles")
        return robot

    def standing_configuration(self, robot) -> np.ndarray:
        """Identity base orientation, legs at the standing angles, the base at the height where the foot
        frames (their mean height) are one foot radius above the floor z = 0."""
        from ..robot.library import standing_configuration
        return standing_configuration(robot, self.standing_joints, self.feet, self.foot_radius)

    def contacts(self):
        from ..closedloop.mujoco_plant import FloorContact
        return FloorContact(frames=self.feet, radius=self.foot_radius, friction=self.friction, condim=3,
                            body_geoms=self.body_geoms)

    def plant(self, robot, friction: float | None = None):
        """The MuJoCo plant: the floor, the foot spheres and link geoms, motors at the URDF's effort limits,
        0.5 ms implicitfast steps (as ANYmal's); ``friction``: the contacts' friction coefficient (elliptic
        cone), None: the configuration's."""
        if self.plant_factory is not None:
            return self.plant_factory(robot, **({} if friction is None else {"friction": friction}))
        from ..closedloop.mujoco_plant import MujocoPlant
        contacts = self.contacts()
        if friction is not None:
            contacts = dataclasses.replace(contacts, friction=float(friction))
        return MujocoPlant(robot, timestep=5e-4, integrator="implicitfast", contacts=contacts,
                           effort_limits=True, joint_limits=False)

    def length_scale(self, robot) -> float:
        """The robot's standing base height over ANYmal's: the factor on the summary's length targets."""
        anymal = quadruped_config("anymal")
        own = self.standing_configuration(robot)[2]
        ref = anymal.standing_configuration(anymal.load())[2] if self.name != "anymal" else own
        return float(own / ref)

    def standing_scale(self) -> float:
        """:meth:`length_scale` of the robot as :meth:`load` loads it (computed once per configuration): the
        gait's factor on ANYmal's step height and on its length criteria (1 for ANYmal)."""
        if self.name not in _SCALES:
            _SCALES[self.name] = self.length_scale(self.load())
        return _SCALES[self.name]


def _anymal():
    from ..robot.anymal import anymal
    return anymal()


def _anymal_plant(robot, **kwargs):
    from ..closedloop.mujoco_anymal import anymal_plant
    return anymal_plant(robot, **kwargs)


def _solo_geoms():
    from ..closedloop.mujoco_plant import CollisionGeom
    grey = (0.55, 0.55, 0.58, 1.0)
    return (CollisionGeom("base_link", "box", (0.19, 0.07, 0.025), name="base_box", rgba=grey),) + tuple(
        geom for leg in ("FL", "FR", "HL", "HR") for geom in (
            CollisionGeom(f"{leg}_UPPER_LEG", "capsule", (0.015,), to_frame=f"{leg}_LOWER_LEG", name=f"{leg}_thigh",
                          rgba=grey),))


def _anymal_config() -> QuadrupedConfig:
    from ..closedloop.mujoco_anymal import BODY_GEOMS
    from ..robot.anymal import FOOT_RADIUS, STANDING_JOINTS
    return QuadrupedConfig("anymal", tuple(STANDING_JOINTS), FOOT_RADIUS, BODY_GEOMS, (200.0, 5.0), 1.0,
                           loader=_anymal, plant_factory=_anymal_plant, label="ANYmal")


def _solo12_config() -> QuadrupedConfig:
    # knees bent to 1.6 rad, front knees backwards and hind knees forwards (Solo12's usual stance);
    # settle gains scaled from ANYmal's by the mass ratio (2.5 kg against 30 kg). Base orientation weights
    # 25 x the paper's (ANYmal's default: 4 x): the light robot's yaw lags the twist's reference with
    # smaller ones (the amplitude ratios per weight are in BENCHMARKS.md)
    return QuadrupedConfig("solo12", (0.0, 0.8, -1.6) * 2 + (0.0, -0.8, 1.6) * 2, 0.015, _solo_geoms(),
                           (20.0, 0.5), 1.0, base_orientation_scale=25.0, label="Solo12",
                           gait_speed=SOLO12_GAIT_SPEED, gait_weights=())


#: Solo12's default trot speed [m/s]: ANYmal's 0.3 m/s at the same Froude number v^2 / (g h) (h the standing
#: base height): 0.3 sqrt(0.484) = 0.209 m/s, rounded down
SOLO12_GAIT_SPEED = 0.2

_BUILDERS = {"anymal": _anymal_config, "solo12": _solo12_config}
#: the configured quadrupeds, by name (built on first use)
QUADRUPEDS: dict[str, QuadrupedConfig] = {}
#: :meth:`QuadrupedConfig.standing_scale` by name
_SCALES: dict[str, float] = {}


def quadruped_config(name: str) -> QuadrupedConfig:
    """The :class:`QuadrupedConfig` of ``name``; ``ValueError`` naming the configured ones otherwise (a URDF
    path included: a quadruped needs its configuration, feet and standing pose, to stand)."""
    if name not in _BUILDERS:
        raise ValueError(f"no quadruped configuration for {name!r}; configured: {', '.join(sorted(_BUILDERS))} "
                         "(a new robot needs a QuadrupedConfig in idmpc.experiments.quadruped: its feet, "
                         "standing joint angles and foot radius)")
    if name not in QUADRUPEDS:
        QUADRUPEDS[name] = _BUILDERS[name]()
    return QUADRUPEDS[name]
