"""The RNEA derivative stacks against central finite differences (configurations through pin.integrate)."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.stage import RNEADerivativesStack, auto_chunk, horizon_model
from idmpc.stage.buffers import check_table, copy_table, gather
from idmpc.utils import numdiff
from tests.conftest import floating_arm

TOL = 1e-6  # central differences with eps = 1e-6 on torques of O(10)


def _states(robot, N, rng):
    Q = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(N)])
    return Q, rng.standard_normal((N, robot.nv)), rng.standard_normal((N, robot.nv))


@pytest.mark.parametrize("make", [lambda: planar_arm(4, passive=[3]), lambda: floating_arm(2)])
@pytest.mark.parametrize("backend", ["stacked", "chunked", "per_stage"])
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


@pytest.mark.parametrize("make", [lambda: planar_arm(3, passive=[2]), lambda: floating_arm(2)])
def test_backends_agree_and_auto_choice(make, rng):
    r = make()
    N = 7
    Q, V, A = _states(r, N, rng)
    ref = RNEADerivativesStack(r.model, N, "stacked")
    ref.compute(Q, V, A)
    for backend, chunk in (("per_stage", None), ("chunked", 1), ("chunked", 2), ("chunked", 3), ("chunked", 7),
                           ("chunked", 50), ("auto", None)):
        b = RNEADerivativesStack(r.model, N, backend, chunk=chunk)
        b.compute(Q, V, A)
        for k in ("tau", "dq", "dv", "M"):
            assert np.array_equal(getattr(b, k), getattr(ref, k)), (backend, chunk, k)
        # a second evaluation overwrites everything (no stale stage)
        b.compute(Q[::-1].copy(), V[::-1].copy(), A[::-1].copy())
        for k in ("tau", "dq", "dv", "M"):
            assert np.array_equal(getattr(b, k), getattr(ref, k)[::-1]), (backend, chunk, k)
    assert RNEADerivativesStack(r.model, 5).backend == "chunked"
    assert RNEADerivativesStack(planar_arm(32).model, 50).backend == "chunked"
    assert RNEADerivativesStack(planar_arm(40).model, 50).backend == "per_stage"
    assert [auto_chunk(nv, 50) for nv in (4, 8, 16, 32, 40)] == [10, 5, 2, 2, 1]
    with pytest.raises(ValueError, match="backend"):
        RNEADerivativesStack(r.model, 5, "gpu")
    with pytest.raises(ValueError, match="chunk"):
        RNEADerivativesStack(r.model, 5, "chunked", chunk=0)


def test_copy_table_strided_sources_and_destinations(rng):
    """gather copies any 1-D/2-D strided float64 view into any other of the same shape."""
    src = rng.standard_normal((6, 8))
    dst = np.zeros((4, 6, 10))
    pairs = [(src[:3, :4], dst[0, :3, :4]),  # row-major blocks
             (src.T[:4, :3], dst[1, :4, 2:5]),  # column-major source
             (src.T[:4, :3], dst[2].T[:4, :3]),  # both column-major
             (src[::2, 1::3], dst[3, ::2, 1:8:3]),  # general strides
             (src[2], dst[3, 1, 1:9])]  # 1-D
    gather(copy_table(pairs))
    for a, b in pairs:
        np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(dst) == sum(a.size for a, _ in pairs)  # nothing else written
    check_table(copy_table(pairs), [a for a, _ in pairs])
    with pytest.raises(RuntimeError, match="moved"):
        check_table(copy_table(pairs), [src[1:4, :4]] + [a for a, _ in pairs[1:]])
    with pytest.raises(ValueError, match="shape"):
        copy_table([(src[:3], dst[0, :2])])
    with pytest.raises(TypeError):
        copy_table([(src.astype(np.float32), dst[0])])


def _id_problem(n, passive, tv=False, full=False, N=6):
    from idmpc.problem import Cost, Horizon, Problem

    rng = np.random.default_rng(n + 10 * len(passive))
    r = planar_arm(n, passive=passive)
    ref = (lambda t: np.linspace(-1.0, 1.0, n) * np.cos(t)) if tv else np.full(n, 0.3)
    d = lambda: rng.uniform(0.1, 2.0, n)  # noqa: E731
    wu = np.diag(d()) + 0.1 if full else d()
    stage = Cost().configuration(d(), ref).velocity(d()).acceleration(d(), ref).torque(wu, ref)
    terminal = Cost(terminal=True).configuration(d(), ref).velocity(d(), np.full(n, 0.2))
    return r, Problem(r, stage, terminal, Horizon(N=N, Tf=1.0, alpha=1.0), [])


@pytest.mark.parametrize("n,passive,tv,N", [(3, [], False, 6), (4, [3], True, 7), (5, [1, 4], True, 1),
                                            (5, [0, 2], False, 2)])
def test_fused_id_residual_equals_numpy_fast_path(n, passive, tv, N, rng):
    """The fused ID residual (_stack_id) equals the formulation's numpy fast path, for every chunk size."""
    from idmpc.formulation import InverseDynamicsFormulation
    from idmpc.formulation._stack_id import FusedIDResidual, applies, fused_residual

    r, p = _id_problem(n, passive, tv, N=N)
    f = InverseDynamicsFormulation(p)
    assert f.fast and applies(f)
    for _ in range(2):
        U = rng.standard_normal(f.dim)
        q0, v0 = rng.standard_normal((2, n))
        t = float(rng.uniform(0, 2))
        dtau, ti, srefs, trefs, c, cT, fm = f.time_data(t)
        Us = U.reshape(f.N, f.nx)
        F = f._residual_fast(Us, q0, v0, c, cT, fm).copy()
        np.testing.assert_allclose(f.residual(U, t, q0, v0), F, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(F).max()))
        for K in (1, 2, 3, N):
            Fk = FusedIDResidual(f, chunk=K)(Us, q0, v0, dtau, c, cT)
            np.testing.assert_allclose(Fk, F, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(F).max()))
        Fh = fused_residual(f, Us, q0, v0, dtau, c, cT, fm)
        np.testing.assert_allclose(Fh, F, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(F).max()))
        assert fused_residual(f, Us, q0, v0, dtau, c, cT, fm) is not Fh  # a new array each call


def test_fused_id_residual_falls_back_for_full_weights(rng):
    from idmpc.formulation import InverseDynamicsFormulation
    from idmpc.formulation._stack_id import applies, fused_residual

    r, p = _id_problem(4, [3], full=True)
    f = InverseDynamicsFormulation(p)
    assert f.fast and not applies(f)
    U = rng.standard_normal(f.dim)
    q0, v0 = rng.standard_normal((2, 4))
    dtau, ti, srefs, trefs, c, cT, fm = f.time_data(0.3)
    Us = U.reshape(f.N, f.nx)
    np.testing.assert_array_equal(fused_residual(f, Us, q0, v0, dtau, c, cT, fm), f._residual_fast(Us, q0, v0, c, cT, fm))


def test_fused_id_residual_propagates_nan():
    from idmpc.formulation import InverseDynamicsFormulation
    from idmpc.formulation._stack_id import fused_residual

    r, p = _id_problem(4, [3])
    f = InverseDynamicsFormulation(p)
    U = np.zeros(f.dim)
    U[6] = np.nan
    dtau, ti, srefs, trefs, c, cT, fm = f.time_data(0.0)
    F = fused_residual(f, U.reshape(f.N, f.nx), np.zeros(4), np.zeros(4), dtau, c, cT, fm)
    assert not np.all(np.isfinite(F))


def test_horizon_model_is_copies():
    r = floating_arm(1)
    big = horizon_model(r.model, 3)
    assert big.nq == 3 * r.nq and big.nv == 3 * r.nv
    assert [big.parents[j] for j in range(1, big.njoints)] == [0, 1, 0, 3, 0, 5]


def test_stacks_refuse_copies():
    """The stacks hold raw addresses of their own buffers: copying one must fail, not alias."""
    import copy

    from idmpc.formulation import InverseDynamicsFormulation
    from idmpc.formulation._stack_id import FusedIDResidual
    from idmpc.formulation.aba_stack import ABADerivativesStack

    m = planar_arm(3).model
    r, p = _id_problem(3, [])
    for obj in (RNEADerivativesStack(m, 4), RNEADerivativesStack(m, 4, "per_stage"), ABADerivativesStack(m, 4),
                FusedIDResidual(InverseDynamicsFormulation(p))):
        with pytest.raises(TypeError, match="cannot be copied"):
            copy.deepcopy(obj)
