"""Bad input is rejected with a clear message naming the problem (property-based)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from idmpc import planar_arm
from idmpc.closedloop import PinocchioPlant
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, quadratic_problem
from idmpc.solver import CGMRES, CGMRESSettings

ROBOT = planar_arm(3, passive=[2])
SOLVER = CGMRES(InverseDynamicsFormulation(
    quadratic_problem(ROBOT, np.zeros(3), 1.0, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=0.5, alpha=1.0))))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 8).filter(lambda n: n != 3))
def test_wrong_state_size_is_named(n):
    with pytest.raises(ValueError, match=r"q must have shape \(3,\)"):
        SOLVER.update(0.0, np.zeros(n), np.zeros(3))
    with pytest.raises(ValueError, match=r"v must have shape \(3,\)"):
        SOLVER.update(0.0, np.zeros(3), np.zeros(n))


@settings(max_examples=40, deadline=None)
@given(i=st.integers(0, 2), bad=st.sampled_from([np.nan, np.inf, -np.inf]), which=st.sampled_from(["q", "v"]))
def test_non_finite_state_is_named(i, bad, which):
    q, v = np.zeros(3), np.zeros(3)
    (q if which == "q" else v)[i] = bad
    with pytest.raises(ValueError, match=f"{which} contains NaN or inf"):
        SOLVER.update(0.0, q, v)
    with pytest.raises(ValueError, match="NaN or inf"):
        PinocchioPlant(ROBOT).reset(q, v)


@settings(max_examples=30, deadline=None)
@given(N=st.integers(-5, 0) | st.floats(0.1, 50.0).filter(lambda x: not float(x).is_integer()))
def test_impossible_horizon_steps(N):
    with pytest.raises(ValueError, match="N must be an integer >= 1"):
        Horizon(N=N)


@settings(max_examples=30, deadline=None)
@given(Tf=st.floats(max_value=0.0, allow_nan=False) | st.just(float("nan")) | st.just(float("inf")))
def test_impossible_horizon_length(Tf):
    with pytest.raises(ValueError, match="Tf must be a positive number"):
        Horizon(Tf=Tf)


@settings(max_examples=30, deadline=None)
@given(kmax=st.integers(-10, 0))
def test_impossible_kmax(kmax):
    with pytest.raises(ValueError, match="kmax must be an integer >= 1"):
        CGMRESSettings(kmax=kmax)


@settings(max_examples=30, deadline=None)
@given(name=st.text(min_size=1, max_size=12).filter(lambda s: s not in ROBOT.joint_names))
def test_unknown_joint_name_is_named(name):
    with pytest.raises(ValueError, match="unknown joint"):
        planar_arm(3, passive=[name])


@settings(max_examples=20, deadline=None)
@given(shape=st.sampled_from([(2,), (4,), (3, 3), (1, 3)]))
def test_wrong_torque_shape_is_named(shape):
    with pytest.raises(ValueError, match=r"torque must have shape \(3,\)"):
        PinocchioPlant(ROBOT).step(np.zeros(shape), 1e-3)
