import numpy as np
import pinocchio as pin
import pytest

from idmpc import Robot, planar_arm
from tests.conftest import floating_arm


def test_arm_geometry_upright_at_zero():
    r = planar_arm(4)
    d = r.create_data()
    pin.framesForwardKinematics(r.model, d, np.zeros(4))
    assert np.allclose(d.oMf[r.frame_id("tip")].translation, [0, 0, 4.0])
    pin.framesForwardKinematics(r.model, d, np.array([-np.pi, 0, 0, 0]))
    assert np.allclose(d.oMf[r.frame_id("tip")].translation, [0, 0, -4.0], atol=1e-12)
    # hanging at rest is an equilibrium; gravity torque of the horizontal arm is m g sum of lever arms
    assert np.allclose(pin.rnea(r.model, d, np.array([np.pi, 0, 0, 0]), np.zeros(4), np.zeros(4)), 0, atol=1e-9)
    tau = pin.rnea(r.model, d, np.array([np.pi / 2, 0, 0, 0]), np.zeros(4), np.zeros(4))
    assert np.allclose(np.abs(tau), 9.81 * np.array([8.0, 4.5, 2.0, 0.5]))


def test_arm_inertia_uniform_box():
    r = planar_arm(1)
    I = r.model.inertias[1]
    assert I.mass == 1.0
    assert np.allclose(I.lever, [0, 0, 0.5])
    assert np.isclose(I.inertia[0, 0], (1.0 + 0.01) / 12)


def test_passive_selection_by_index_and_name():
    a = planar_arm(4, passive=[3])
    b = planar_arm(4, passive=["joint4"])
    assert np.array_equal(a.S_bar, b.S_bar)
    assert a.S_bar.shape == (4, 1) and a.S_bar[3, 0] == 1.0
    assert list(a.actuated_dofs) == [0, 1, 2]
    assert np.allclose(a.S @ a.S_bar, 0)


def test_floating_base_is_passive():
    r = floating_arm(2)
    assert r.floating_base and not r.is_vector_space
    assert list(r.passive_dofs) == list(range(6))
    assert r.S_bar.shape == (8, 6)


@pytest.mark.parametrize("passive, message", [(["elbow"], "unknown joint 'elbow'"), ([7], "out of range"),
                                              ([0, 1, 2, 3], "every joint is passive"), ([1.5], "name or a 0-based")])
def test_bad_passive(passive, message):
    with pytest.raises((ValueError, TypeError), match=message):
        planar_arm(4, passive=passive)


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_bad_link_count(n):
    with pytest.raises(ValueError, match="n_links"):
        planar_arm(n)


def test_check_state_errors():
    r = planar_arm(2)
    with pytest.raises(ValueError, match=r"q must have shape \(2,\)"):
        r.check_state(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        r.check_state(np.array([0.0, np.nan]), np.zeros(2))
    with pytest.raises(ValueError, match="v contains NaN or inf"):
        r.check_state(np.zeros(2), np.array([-np.inf, 1.0]))
    with pytest.raises(ValueError, match="q contains NaN or inf"):
        r.check_state(np.array([np.inf, -np.inf]), np.zeros(2))
    big = np.array([1e200, -1e200])  # finite, but its squares overflow: accepted
    q, v = r.check_state(big, big)
    assert np.array_equal(q, big) and np.array_equal(v, big)
    with pytest.raises(ValueError, match="unknown frame 'foot'"):
        r.frame_id("foot")


def test_from_model_rejects_other_types():
    with pytest.raises(TypeError, match="pinocchio.Model"):
        Robot("not a model")


def test_limits_of_a_model_without_any_are_infinite():
    r = planar_arm(3)
    assert np.isposinf(r.effort_limit).all() and r.effort_limit.shape == (3,)
    assert np.isposinf(r.velocity_limit).all()
    lower, upper = r.position_limits
    assert np.isneginf(lower).all() and np.isposinf(upper).all()
    assert not r.has_effort_limits


def test_limits_are_pinocchio_s_with_none_as_inf():
    model = planar_arm(3).model.copy()
    model.effortLimit = np.array([5.0, 0.0, np.inf])
    model.velocityLimit = np.array([2.0, 3.0, 0.0])
    model.lowerPositionLimit = np.array([-1.0, -np.finfo(float).max, 0.0])
    model.upperPositionLimit = np.array([1.0, 2.0, np.finfo(float).max])
    r = Robot(model, passive=[0])
    np.testing.assert_array_equal(r.effort_limit, [5.0, np.inf, np.inf])  # 0 is "unspecified"
    np.testing.assert_array_equal(r.velocity_limit, [2.0, 3.0, np.inf])
    lower, upper = r.position_limits
    np.testing.assert_array_equal(lower, [-1.0, -np.inf, 0.0])  # a zero position limit is a limit
    np.testing.assert_array_equal(upper, [1.0, 2.0, np.inf])
    assert not r.has_effort_limits  # joint 0, the only limited one, is passive
    assert Robot(model).has_effort_limits


def test_floating_base_has_no_limits():
    r = floating_arm()
    assert np.isposinf(r.effort_limit[:6]).all()
    assert np.isneginf(r.position_limits[0][:7]).all()


def test_from_urdf_names_a_missing_or_malformed_file(tmp_path):
    missing = tmp_path / "nope.urdf"
    with pytest.raises(FileNotFoundError, match=f"URDF not found: {missing}"):
        Robot.from_urdf(missing)
    with pytest.raises(FileNotFoundError, match=r"a directory"):
        Robot.from_urdf(tmp_path)
    for text in ('<robot name="x"><link name="a"></robot', "not xml at all", "<html></html>"):
        bad = tmp_path / "bad.urdf"
        bad.write_text(text)
        with pytest.raises(ValueError, match=f"cannot load the URDF {bad}"):
            Robot.from_urdf(bad)
