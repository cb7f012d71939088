"""simulate(): the closed loop's bookkeeping (the plant and controller are the arm's)."""

import gc

import numpy as np

import idmpc
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.problem import Horizon, quadratic_problem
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
