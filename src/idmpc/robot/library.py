"""Robots of example-robot-data by name.

example-robot-data is installed as a cmeel package without a Python loader:
its files live under ``<site-packages>/cmeel.prefix/share/example-robot-data/robots``.
:func:`load` builds a :class:`Robot` from one of the URDFs listed in
:data:`EXAMPLE_ROBOTS` (kinematics and inertias only: no geometry, so the
``package://`` meshes are not needed); legged robots get a free-flyer base and
name their feet, the frames a contact model puts its contacts at.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

from .robot import Robot

__all__ = ["ExampleRobot", "EXAMPLE_ROBOTS", "example_robot_data_dir", "example_robot_urdf", "load",
           "standing_configuration"]

_ROBOTS_RELATIVE = Path("share/example-robot-data/robots")


@dataclass(frozen=True)
class ExampleRobot:
    """A URDF of example-robot-data and how to load it.

    ``urdf`` is relative to the ``robots`` folder; ``floating_base`` adds a
    free-flyer root joint; ``feet`` are the contact frames of a legged robot
    (Pinocchio's leg order), empty for a fixed-base one.
    """

    urdf: str
    floating_base: bool
    feet: tuple[str, ...] = ()


#: the robots :func:`load` knows, by name
EXAMPLE_ROBOTS: dict[str, ExampleRobot] = {
    "anymal": ExampleRobot("anymal_b_simple_description/robots/anymal.urdf", True,
                           ("LF_FOOT", "LH_FOOT", "RF_FOOT", "RH_FOOT")),
    "solo12": ExampleRobot("solo_description/robots/solo12.urdf", True, ("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT")),
    "go1": ExampleRobot("go1_description/urdf/go1.urdf", True, ("FL_foot", "FR_foot", "RL_foot", "RR_foot")),
    "panda": ExampleRobot("panda_description/urdf/panda.urdf", False),
    "ur5": ExampleRobot("ur_description/urdf/ur5_robot.urdf", False),
}


def _candidate_roots() -> list[Path]:
    roots: list[Path] = []
    spec = importlib.util.find_spec("cmeel")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            roots.append(Path(loc).parent / "cmeel.prefix")
    for entry in sys.path:
        if entry:
            roots.append(Path(entry) / "cmeel.prefix")
    roots.append(Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
                 / "site-packages" / "cmeel.prefix")
    return roots


def example_robot_urdf(relative: str | Path) -> Path:
    """Path of a file of example-robot-data's ``robots`` folder, e.g. ``"solo_description/robots/solo12.urdf"``.

    Raises ``FileNotFoundError`` listing where it looked.
    """
    tried: list[str] = []
    for root in _candidate_roots():
        path = root / _ROBOTS_RELATIVE / relative
        if path.is_file():
            return path
        if str(path) not in tried:
            tried.append(str(path))
    raise FileNotFoundError(
        f"{relative} of example-robot-data not found; install it with `pip install example-robot-data` "
        "(6.x, a cmeel package). Looked for:\n  " + "\n  ".join(tried))


def example_robot_data_dir() -> Path:
    """The ``robots`` folder of example-robot-data (``FileNotFoundError`` if it is not installed)."""
    return example_robot_urdf(EXAMPLE_ROBOTS["anymal"].urdf).parents[2]


def load(name: str, passive=(), label: str | None = None) -> Robot:
    """The :class:`Robot` of example-robot-data's robot ``name`` (a key of :data:`EXAMPLE_ROBOTS`).

    A legged robot has a free-flyer base (always passive); ``passive`` names
    further passive joints; ``label`` is the robot's name (default ``name``).
    Raises ``ValueError`` for an unknown name, listing the known ones.
    """
    entry = EXAMPLE_ROBOTS.get(name) if isinstance(name, str) else None
    if entry is None:
        raise ValueError(f"unknown robot {name!r}; known robots: {', '.join(sorted(EXAMPLE_ROBOTS))}")
    robot = Robot.from_urdf(example_robot_urdf(entry.urdf), passive=passive, floating_base=entry.floating_base,
                            name=label or name)
    for frame in entry.feet:
        robot.frame_id(frame)  # raises naming the frame if the URDF lacks it
    return robot


def standing_configuration(robot: Robot, joints, feet, foot_radius: float, base_height: float | None = None):
    """A legged robot's standing configuration: identity base orientation at (0, 0, base_height), the joints
    at ``joints``; without ``base_height``, the height putting the foot frames ``feet`` (their mean height:
    a symmetric pose) ``foot_radius`` above the floor z = 0, the plant's contact spheres just touching it."""
    import numpy as np
    import pinocchio as pin
    q = pin.neutral(robot.model)
    q[:7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    q[7:] = joints
    if base_height is None:
        if not np.isfinite(foot_radius) or foot_radius < 0:
            raise ValueError(f"foot_radius must be non-negative, got {foot_radius}")
        data = robot.create_data()
        pin.framesForwardKinematics(robot.model, data, q)
        base_height = float(foot_radius - np.mean([data.oMf[robot.frame_id(f)].translation[2] for f in feet]))
    elif not np.isfinite(base_height):
        raise ValueError(f"base_height must be finite, got {base_height}")
    q[2] = float(base_height)
    return q
