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
