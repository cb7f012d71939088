"""Problem layer: costs, constraints, horizon."""

from .constraints import (
           EqualityConstraint,
           LinearEqualityConstraint,
           TorqueEqualityConstraint,
)
from .contacts import Baumgarte, PointContact, SurfaceContact
from .costs import Cost, CostTerm, Weight, vectorized
from .problem import Horizon, Problem, quadratic_problem

__all__ = [
           "Baumgarte",
           "Cost",
           "CostTerm",
           "EqualityConstraint",
           "Horizon",
           "LinearEqualityConstraint",
           "PointContact",
           "Problem",
           "SurfaceContact",
           "TorqueEqualityConstraint",
           "Weight",
           "quadratic_problem",
           "vectorized",
]
