"""Robots of example-robot-data by name."""

from __future__ import annotations

import numpy as np
import pytest

from idmpc.robot import EXAMPLE_ROBOTS, load
from idmpc.robot.anymal import FOOT_FRAMES, anymal_urdf_path
from idmpc.robot.library import example_robot_data_dir, example_robot_urdf


@pytest.mark.parametrize("name", sorted(EXAMPLE_ROBOTS))
def test_every_known_robot_loads(name):
    entry = EXAMPLE_ROBOTS[name]
    robot = load(name)
    assert robot.name == name
    assert robot.floating_base == entry.floating_base
    assert robot.floating_base == bool(entry.feet)
    for frame in entry.feet:
        robot.frame_id(frame)
    # every robot listed declares effort limits on its motors
    assert robot.has_effort_limits


def test_sizes_and_passive_joints():
    solo = load("solo12")
    assert (solo.nq, solo.nv, solo.n_actuated) == (19, 18, 12)
    np.testing.assert_array_equal(solo.passive_dofs, np.arange(6))
    ur5 = load("ur5", passive=["wrist_3_joint"], label="ur5_passive")
    assert (ur5.nq, ur5.nv, ur5.n_passive, ur5.name) == (6, 6, 1, "ur5_passive")


def test_anymal_entry_is_the_anymal_module_s():
    assert EXAMPLE_ROBOTS["anymal"].feet == FOOT_FRAMES
    assert example_robot_urdf(EXAMPLE_ROBOTS["anymal"].urdf) == anymal_urdf_path()
    assert (example_robot_data_dir() / "solo_description").is_dir()


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown robot 'solo'; known robots: anymal, go1, panda, solo12, ur5"):
        load("solo")
    with pytest.raises(ValueError, match="unknown robot 12"):
        load(12)


def test_missing_file_says_where_it_looked():
    with pytest.raises(FileNotFoundError, match=r"nothing/here\.urdf of example-robot-data not found.*Looked for"):
        example_robot_urdf("nothing/here.urdf")
