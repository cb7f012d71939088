import numpy as np
import pytest

from idmpc.solver import gmres


@pytest.mark.parametrize("n", [1, 7, 40])
def test_full_krylov_space_solves_exactly(n, rng):
    A = rng.standard_normal((n, n)) + 3 * np.sqrt(n) * np.eye(n)
    b = rng.standard_normal(n)
    x, res, k = gmres(lambda w: A @ w, b, np.zeros(n), n)
    assert np.allclose(A @ x, b, atol=1e-9)
    assert res < 1e-9 and k <= n


def test_fixed_iterations_minimise_residual_and_report_it(rng):
    n = 30
    A = rng.standard_normal((n, n)) + 4 * np.eye(n)
    b = rng.standard_normal(n)
    x0 = rng.standard_normal(n)
    x, res, k = gmres(lambda w: A @ w, b, x0, 5)
    assert k == 5
    assert np.isclose(res, np.linalg.norm(b - A @ x), rtol=1e-8)
    # the GMRES iterate is the least-squares minimiser over x0 + K_5(A, r0)
    r0 = b - A @ x0
    K = np.column_stack([np.linalg.matrix_power(A, j) @ r0 for j in range(5)])
    y = np.linalg.lstsq(A @ K, r0, rcond=None)[0]
    assert np.isclose(res, np.linalg.norm(b - A @ (x0 + K @ y)), rtol=1e-6)


def test_zero_residual_returns_start():
    x0 = np.ones(3)
    x, res, k = gmres(lambda w: w, x0.copy(), x0, 5)
    assert k == 0 and res == 0.0 and np.array_equal(x, x0)
