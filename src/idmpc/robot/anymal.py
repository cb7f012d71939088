"""ANYmal B (Section 4.3) from example-robot-data's URDF.

The URDF comes from example-robot-data (see :mod:`idmpc.robot.library`); only
the kinematics and inertias are loaded.
"""

from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from .library import EXAMPLE_ROBOTS, example_robot_urdf
from .library import standing_configuration as _standing
from .robot import Robot

logger = logging.getLogger(__name__)

__all__ = ["anymal_urdf_path", "anymal", "standing_configuration", "FOOT_FRAMES", "LEGS", "JOINT_NAMES",
           "STANDING_JOINTS", "FOOT_RADIUS"]

#: legs in Pinocchio's joint order
LEGS = ("LF", "LH", "RF", "RH")
#: the 12 leg joints in Pinocchio's order (each leg: HAA, HFE, KFE)
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEGS for j in ("HAA", "HFE", "KFE"))
#: the foot frames, the controller's contact points
FOOT_FRAMES = EXAMPLE_ROBOTS["anymal"].feet
#: joint reference of Table 3 (LF, LH, RF, RH; each HAA, HFE, KFE)
STANDING_JOINTS = np.array([0.0315, 0.4, -0.806, 0.0315, -0.4, 0.806,
                            -0.0315, 0.4, -0.806, -0.0315, -0.4, 0.806])
STANDING_JOINTS.setflags(write=False)
#: radius of the MuJoCo plant's contact spheres, centred at the foot frames
FOOT_RADIUS = 0.01


def anymal_urdf_path() -> Path:
    """Path of example-robot-data's ``anymal.urdf`` (ANYmal B, simple description)."""
    return example_robot_urdf(EXAMPLE_ROBOTS["anymal"].urdf)


def anymal(name: str = "anymal") -> Robot:
    """ANYmal B with a free-flyer base (passive) and 12 actuated leg joints.

    Pinocchio orders the joints LF, LH, RF, RH, each HAA, HFE, KFE; this is
    checked, as the rest of idmpc (Table 3's reference) relies on it.
    """
    robot = Robot.from_urdf(anymal_urdf_path(), floating_base=True, name=name)
    joints = robot.joint_names[1:]
    if robot.joint_names[0] != "root_joint" or joints != JOINT_NAMES:
        raise RuntimeError(f"unexpected ANYmal joint order {robot.joint_names}; expected root_joint, "
                           f"{', '.join(JOINT_NAMES)}")
    for frame in FOOT_FRAMES:
        robot.frame_id(frame)  # raises if absent
    if robot.nq != 19 or robot.nv != 18:
        raise RuntimeError(f"unexpected ANYmal sizes nq={robot.nq}, nv={robot.nv}")
    return robot


@lru_cache(maxsize=1)
def _default_robot() -> Robot:
    return anymal()


def standing_configuration(base_height: float | None = None, foot_radius: float = FOOT_RADIUS,
                           robot: Robot | None = None) -> np.ndarray:
    """Standing configuration ``q`` (19): identity base orientation, legs at :data:`STANDING_JOINTS`.

    The base is at ``base_height`` if given, else at the height putting the foot
    frames (their mean height: the pose is symmetric) ``foot_radius`` above the
    floor ``z = 0``, i.e. the contact spheres of the plant just touching it.
    """
    robot = _default_robot() if robot is None else robot
    return _standing(robot, STANDING_JOINTS, FOOT_FRAMES, foot_radius, base_height)
