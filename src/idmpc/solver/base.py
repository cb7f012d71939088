"""What every solver shares: the result of a solve, the divergence error, and the settings checks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class SolverDivergedError(RuntimeError):
    """The solution blew up: NaN, or an optimality error above the stated bound."""

    def __init__(self, message: str, time: float | None = None, update: int | None = None,
                 residual_norm: float | None = None):
        super().__init__(message)
        self.time, self.update, self.residual_norm = time, update, residual_norm


@dataclass
class SolveResult:
    """What a solver's ``solve`` and ``init`` return (scipy-style)."""

    U: np.ndarray
    converged: bool
    iterations: int
    residual_norm: float
    message: str = ""


class SettingsCheck:
    """Validation of a settings dataclass: each check raises ``ValueError`` naming the solver, the
    field, the rule it breaks and the value given."""

    def __init__(self, settings, solver: str):
        self.settings, self.solver = settings, solver

    def bad(self, name: str, why: str):
        raise ValueError(f"{self.solver} settings: {name} {why}, got {getattr(self.settings, name)!r}")

    def integer(self, name: str, minimum: int) -> None:
        v = getattr(self.settings, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
            self.bad(name, f"must be an integer >= {minimum}")

    def positive(self, *names: str, optional: bool = False) -> None:
        """Each of ``names`` a finite number > 0 (or None where ``optional``)."""
        for name in names:
            v = getattr(self.settings, name)
            if optional and v is None:
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
                self.bad(name, "must be a positive number" + (" (or None)" if optional else ""))

    def nonnegative(self, *names: str, optional: bool = False, why: str | None = None) -> None:
        """Each of ``names`` a finite number >= 0 (or None where ``optional``)."""
        for name in names:
            v = getattr(self.settings, name)
            if optional and v is None:
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0):
                self.bad(name, why or "must be nonnegative" + (" (or None)" if optional else ""))

    def within(self, name: str, low: float, high: float = math.inf) -> None:
        """``low < value < high`` (``high`` infinite: ``value > low``, finite)."""
        v = getattr(self.settings, name)
        if isinstance(v, bool) or not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and low < v < high):
            self.bad(name, f"must be in ({low:g}, {high:g})" if math.isfinite(high) else f"must be > {low:g}")

    def choice(self, name: str, allowed: tuple, why: str | None = None) -> None:
        """The value is one of ``allowed``."""
        if getattr(self.settings, name) not in allowed:
            self.bad(name, why or "must be one of " + ", ".join(repr(a) for a in allowed))
