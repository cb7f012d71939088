"""The RNEA derivative stacks against central finite differences (configurations through pin.integrate)."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.formulation.stage_dynamics import RNEADerivativesStack, horizon_model
from idmpc.utils import numdiff
from tests.conftest import floating_arm

TOL = 1e-6  # central differences with eps = 1e-6 on torques of O(10)


def _states(robot, N, rng):
    Q = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(N)])
    return Q, rng.standard_normal((N, robot.nv)), rng.standard_normal((N, robot.nv))


@pytest.mark.parametrize("make", [lambda: planar_arm(4, passive=[3]), lambda: floating_arm(2)])
@pytest.mark.parametrize("backend", ["stacked", "per_stage"])
def test_rnea_stack_matches_finite_differences(make, backend, rng):
    r = make()
    N = 3
    Q, V, A = _states(r, N, rng)
    s = RNEADerivativesStack(r.model, N, backend=backend)
    s.compute(Q, V, A)
    d = r.create_data()
    for i in range(N):
        assert np.allclose(s.tau[i], pin.rnea(r.model, d, Q[i], V[i], A[i]), atol=1e-12)
        Jq = numdiff(lambda q: pin.rnea(r.model, d, q, V[i], A[i]).copy(), Q[i], model=r.model)
        Jv = numdiff(lambda v: pin.rnea(r.model, d, Q[i], v, A[i]).copy(), V[i])
        Ja = numdiff(lambda a: pin.rnea(r.model, d, Q[i], V[i], a).copy(), A[i])
        assert np.allclose(s.dq[i], Jq, atol=TOL)
        assert np.allclose(s.dv[i], Jv, atol=TOL)
        assert np.allclose(s.M[i], Ja, atol=TOL)


def test_backends_agree_and_auto_choice(rng):
    r = planar_arm(3)
    Q, V, A = _states(r, 5, rng)
    a = RNEADerivativesStack(r.model, 5, "stacked")
    b = RNEADerivativesStack(r.model, 5, "per_stage")
    a.compute(Q, V, A)
    b.compute(Q, V, A)
    for k in ("tau", "dq", "dv", "M"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    assert RNEADerivativesStack(r.model, 5).backend == "stacked"
    assert RNEADerivativesStack(planar_arm(32).model, 50).backend == "per_stage"
    with pytest.raises(ValueError, match="backend"):
        RNEADerivativesStack(r.model, 5, "gpu")


def test_horizon_model_is_copies():
    r = floating_arm(1)
    big = horizon_model(r.model, 3)
    assert big.nq == 3 * r.nq and big.nv == 3 * r.nv
    assert [big.parents[j] for j in range(1, big.njoints)] == [0, 1, 0, 3, 0, 5]
