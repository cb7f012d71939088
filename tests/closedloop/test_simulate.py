"""simulate(): the closed loop's bookkeeping (on the arm)."""

import gc

import numpy as np
import pytest

import idmpc
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.closedloop.mujoco_plant import MujocoPlant
from idmpc.problem import Horizon, quadratic_problem
from idmpc.robot import Robot
from idmpc.solver.newton import NewtonRiccati, NewtonSettings


def _run(on_step):
    robot = idmpc.planar_arm(2)
    problem = quadratic_problem(robot, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=5, Tf=0.2, alpha=None))
    controller = NewtonRiccati(problem, NewtonSettings(sampling_period=1e-3))
    return simulate(PinocchioPlant(robot), controller, np.array([0.3, 0.0]), np.zeros(2), 0.01, 1e-3,
                    on_step=on_step)


def test_the_setup_is_frozen_out_of_the_garbage_collector_during_the_loop_only():
    assert gc.get_freeze_count() == 0
    seen = []
    run = _run(lambda k, plant: seen.append(gc.get_freeze_count()))
    assert len(run) == 10 and len(seen) == 10
    assert min(seen) > 0  # the objects that existed before the loop, frozen
    assert gc.get_freeze_count() == 0  # and unfrozen after it


def test_an_outer_freeze_is_left_alone():
    gc.freeze()
    try:
        before = gc.get_freeze_count()
        _run(None)
        assert gc.get_freeze_count() >= before
    finally:
        gc.unfreeze()


class _ConstantTorque:
    """A controller that always commands ``u``."""

    def __init__(self, u):
        self.u = np.asarray(u, dtype=float)
        self.info = type("Info", (), {"residual_norm": 0.0, "gmres_residual": np.nan})()

    def init(self, t, q, v):
        pass

    def update(self, t, q, v):
        return self.u.copy()


@pytest.mark.parametrize("plant_class", [PinocchioPlant, MujocoPlant], ids=["pinocchio", "mujoco"])
def test_the_log_holds_the_applied_torque_after_the_plant_s_clipping(plant_class):
    model = idmpc.planar_arm(3).model.copy()
    model.effortLimit = np.array([2.0, 1.0, 0.5])
    robot = Robot(model, passive=[2], name="limited_arm")
    command = np.array([5.0, -0.4, 3.0])  # joint 1 above its limit, joint 2 within, joint 3 passive
    run = simulate(plant_class(robot), _ConstantTorque(command), np.array([0.3, -0.2, 0.1]), np.zeros(3), 0.01,
                   1e-3)
    assert len(run) == 10 and run.meta["plant"]["effort_limits"]
    np.testing.assert_array_equal(run.u, np.tile(command, (10, 1)))  # what the controller asked
    np.testing.assert_array_equal(run.u_applied, np.tile([2.0, -0.4, 0.0], (10, 1)))  # what the motors gave
