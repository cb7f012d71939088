"""The one numerical-differentiation helper of idmpc: central differences.

Configurations are perturbed through the Lie-group ``pin.integrate`` when a
Pinocchio model is given, so derivatives come out in tangent coordinates and
floating bases are covered. Tests compare analytical blocks against it with a
stated tolerance; the truncation error of central differences is O(eps²) and
the rounding error O(1e-16 / eps), so eps ~ 1e-6 gives about 1e-9 relative.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin


def numdiff(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, eps: float = 1e-6,
            model: pin.Model | None = None) -> np.ndarray:
    """Jacobian of ``f`` at ``x`` by central differences.

    ``f`` maps an array to an array (or a scalar). With ``model``, ``x`` is a
    configuration of that model and column j is the derivative along the j-th
    tangent direction: (f(x ⊕ eps e_j) - f(x ⊕ -eps e_j)) / (2 eps).
    Returns an array of shape ``f(x).shape + (n,)``, n = model.nv or x.size.
    """
    x = np.asarray(x, dtype=float)
    n = model.nv if model is not None else x.size
    f0 = np.asarray(f(x), dtype=float)
    J = np.zeros(f0.shape + (n,))
    for j in range(n):
        e = np.zeros(n)
        e[j] = eps
        if model is not None:
            xp, xm = pin.integrate(model, x, e), pin.integrate(model, x, -e)
        else:
            xp, xm = x + e.reshape(x.shape), x - e.reshape(x.shape)
        J[..., j] = (np.asarray(f(xp), dtype=float) - np.asarray(f(xm), dtype=float)) / (2 * eps)
    return J
