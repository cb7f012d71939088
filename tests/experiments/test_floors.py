import numpy as np
import pytest

from idmpc.experiments.floors import NewtonFloor
from tests.solver.newton.test_solver import _iterate_of


@pytest.mark.parametrize("case", ["arm", "coordinates"])
def test_newton_floor_times_the_calls_the_linearisation_makes(case, rng):
    """The floor's and the line search's per-stage timings run and are positive; on the compiled contact
    path they include the placements' share of forwardKinematics on the horizon model (the arm has none)."""
    s, _X, A, F, q, v, _ = _iterate_of(case, rng, N=5)
    f = F[0] if s.nf else None
    floor = NewtonFloor(s)
    for t in (floor.stage(q, v, A[0], f, repeats=3), floor.line_search(q, v, A[0], f, repeats=3)):
        assert np.isfinite(t) and t > 0.0
    placement = floor.placements(q, 3)
    if case == "arm":
        assert placement == 0.0
    else:
        assert s.stages.lin is not None and s.stages.lin.K == 5
        assert placement > 0.0


def test_newton_update_floor_sums_its_parts():
    """The update's floor: iterations x (N t(stage) + the task terms' linearisation) + trials x (N t(line
    search) + the task terms' trial); the task terms' share is zero without them, positive with a frame
    position term."""
    from idmpc import planar_arm
    from idmpc.experiments.floors import newton_update_floor
    from idmpc.problem import Cost, Horizon, Problem
    from idmpc.solver.newton import NewtonRiccati
    robot = planar_arm(3)
    q, v = np.array([0.3, -0.2, 0.1]), np.zeros(3)
    for tip in (False, True):
        stage = Cost().configuration(1.0).velocity(0.1).acceleration(0.01)
        if tip:
            stage.frame_position("tip", 10.0, np.array([0.5, 0.0, 1.0]))
        s = NewtonRiccati(Problem(robot, stage, Cost(terminal=True).configuration(1.0), Horizon(N=4, Tf=0.2,
                                                                                               alpha=None)))
        fl = newton_update_floor(s, q, v, np.zeros(3), None, trials=1.5, iterations=2)
        assert (fl["task_s"] > 0 and fl["task_trial_s"] > 0) if tip else (fl["task_s"] == fl["task_trial_s"] == 0)
        expect = 1e3 * (2 * (4 * fl["stage_s"] + fl["task_s"]) + 1.5 * (4 * fl["line_search_s"] + fl["task_trial_s"]))
        assert fl["floor_ms"] == pytest.approx(expect, rel=1e-12) and fl["floor_ms"] > 0
