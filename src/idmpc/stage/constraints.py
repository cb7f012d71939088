"""The general equality constraints C(t, q, v, a, u) = 0 (22) at a batch of stages, for every solver.

Each constraint of the problem (:class:`~idmpc.problem.constraints.EqualityConstraint`) gives its
values and its Jacobians ``Cq, Cv, Ca, Cu`` (tangent coordinates, ``None`` where it does not depend on
the variable); here they are stacked over the constraints in the problem's order:

* :func:`stack_constraints`: C and the products C_xᵀ mu with the multipliers, x in (q, v, a, u), the
  terms of the costate recursions and of the stationarity in a (24)-(30) of the formulations;
* :func:`constraint_rows`: C and its Jacobian in the stage variables z = (dq, dv, da, df) of the
  Newton step, u = ID(q, v, a, f) - d entering through J_u = dID/dz:
  C_z = [Cq, Cv, Ca, 0] + Cu J_u.
"""

from __future__ import annotations

import numpy as np

__all__ = ["constraint_rows", "constraint_values", "stack_constraints"]

_VARS = ("q", "v", "a", "u")


def constraint_values(constraints, t, q, v, a, u) -> np.ndarray:
    """C (K, m): the constraints at the K stages (times t (K,)), stacked in order."""
    return np.concatenate([c.calc(t, q, v, a, u) for c in constraints], axis=1)


def _jacobians(constraints, t, q, v, a, u):
    """(first row, number of rows, {x: C_x (K, m_c, nv) or None}) of each constraint."""
    k = 0
    for c in constraints:
        yield k, c.dim, c.calc_diff(t, q, v, a, u)
        k += c.dim


def stack_constraints(constraints, t, q, v, a, u, mu):
    """All constraints at the K stages and the products with their multipliers.

    Returns ``C`` (K, m), the constraints stacked in order, and a dict
    ``{x: C_x^T mu}`` of (K, n) arrays for the variables x in (q, v, a, u) that
    some constraint depends on; ``mu`` is the (K, m) stack of multipliers.
    """
    C = constraint_values(constraints, t, q, v, a, u)
    prods: dict[str, np.ndarray] = {}
    for k, m, J in _jacobians(constraints, t, q, v, a, u):
        mu_c = mu[:, k:k + m]
        for var in _VARS:
            if J.get(var) is not None:
                p = np.einsum("kmi,km->ki", J[var], mu_c)
                prods[var] = prods[var] + p if var in prods else p
    return C, prods


def constraint_rows(constraints, t, q, v, a, u, Ju) -> tuple[np.ndarray, np.ndarray]:
    """(C (K, m), C_z (K, m, nz)): the constraints and their Jacobian in z = (dq, dv, da, df).

    ``Ju`` (K, nv, nz) is the Jacobian of u = ID(q, v, a, f) - d in z, [dID/dq, dID/dv, M, -J_cᵀ]:
    the u-dependence of C enters as Cu Ju, the direct dependence on (q, v, a) in the first 3 nv columns.
    """
    K, nv, nz = Ju.shape
    C = constraint_values(constraints, t, q, v, a, u)
    Cz = np.zeros((K, C.shape[1], nz))
    for k, m, J in _jacobians(constraints, t, q, v, a, u):
        rows = Cz[:, k:k + m]
        for j, var in enumerate(_VARS[:3]):
            if J.get(var) is not None:
                rows[:, :, j * nv:(j + 1) * nv] += J[var]
        if J.get("u") is not None:
            rows += np.matmul(J["u"], Ju)
    return C, Cz
