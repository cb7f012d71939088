"""Closed-loop outcome: the 4-link arm with a passive tip ends upright, in each plant.

The plants do not share the controller's code path: MuJoCo integrates its own
model built from the robot; the Pinocchio plant integrates ABA (forward
dynamics), while the controller only uses RNEA (inverse dynamics).
"""

import pytest

from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.closedloop.disturbances import Disturbances
from idmpc.experiments.swingup import (
    SwingupSettings,
    build,
    loop_controller,
    run_swingup,
    summarize,
)


@pytest.mark.slow
@pytest.mark.parametrize("simulator", ["pinocchio", "mujoco"])
def test_swingup_ends_upright(simulator, tmp_path):
    s = SwingupSettings(simulator=simulator, duration=7.0)
    summary = run_swingup(s, out_dir=tmp_path, progress=False)
    assert summary["success"], summary
    assert summary["final_config_error"] < 0.05 and summary["final_velocity"] < 0.1
    assert summary["max_abs_passive_torque_applied"] == 0.0  # no motor on the passive joint
    assert summary["max_abs_passive_torque_planned"] < 0.1
    assert summary["n_updates"] == 7000
    for key in ("log", "figure", "json"):
        assert (tmp_path / summary["files"][key].split("/")[-1]).exists()


@pytest.mark.slow
def test_newton_swingup_ends_upright_pinocchio(tmp_path):
    """The Gauss-Newton/Riccati controller (issue 6, first part) on the same swing-up."""
    s = SwingupSettings(simulator="pinocchio", controller="newton", duration=7.0)
    summary = run_swingup(s, out_dir=tmp_path, progress=False, plot=False)
    assert summary["success"], summary
    assert summary["max_abs_passive_torque_applied"] == 0.0
    assert summary["floor_ms"] > 0 and summary["median_update_over_floor"] > 1.0


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["cgmres", "newton"])
def test_swingup_with_heavier_links_ends_upright_with_the_disturbance_estimate(controller):
    """Plant link masses and inertias 10 % above the model's: without the estimate both solvers settle
    about 0.26 rad from upright; with it (u = ID - d̂, d̂ from the momentum observer) they end upright."""
    s = SwingupSettings(simulator="pinocchio", controller=controller, duration=7.0, disturbance_estimate=True)
    robot, _problem, inner = build(s)
    plant = PinocchioPlant(Disturbances(mass_scale=1.1).plant_robot(robot))
    q0, v0 = s.initial_state()
    run = simulate(plant, loop_controller(inner, robot, s), q0, v0, s.duration, s.sampling_period)
    summary = summarize(run, s, robot)
    assert summary["success"], summary
    assert summary["max_abs_passive_torque_applied"] == 0.0


def test_ipopt_settles_near_upright_pinocchio():
    """The Ipopt baseline on its defaults (the paper's tolerance) settles from a state near the upright,
    as the arm is after its swing-up (t = 3 s, horizon nearly full), by the swing-up summary's criterion.
    With the objective unscaled (``objective_scale=1``) it does not: over the same 2 s it ends about 0.1 rad
    and 0.17 rad/s off, the warm-started plans drifting from optimal as tol lets them."""
    s = SwingupSettings(simulator="pinocchio", controller="ipopt", duration=2.0, q0=(0.1, -0.1, 0.05, -0.1))
    robot, _problem, controller = build(s)
    q0, v0 = s.initial_state()
    run = simulate(PinocchioPlant(robot), controller, q0, v0, s.duration, s.sampling_period, t0=3.0)
    summary = summarize(run, s, robot)
    assert summary["success"], summary
    assert summary["max_abs_passive_torque_applied"] == 0.0
