"""Problem layer: costs, constraints, horizon."""

from .constraints import (
           EqualityConstraint,
           LinearEqualityConstraint,
           TorqueEqualityConstraint,
)
from .contacts import Baumgarte, PointContact, SurfaceContact
from .costs import Cost, CostTerm, Weight, vectorized
from .problem import Horizon, Problem, quadratic_problem

__all__ = ["PointContact", "SurfaceContact", "Baumgarte", "Cost", "CostTerm", "Weight", "EqualityConstraint", "LinearEqualityConstraint",
           "TorqueEqualityConstraint", "Horizon", "Problem", "quadratic_problem", "vectorized"]
