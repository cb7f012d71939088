"""Problem layer: costs, equality constraints, inequality components, contacts, horizon."""

from .constraints import (
           EqualityConstraint,
           LinearEqualityConstraint,
           TorqueEqualityConstraint,
)
from .contacts import Baumgarte, PointContact, SurfaceContact
from .costs import Cost, CostTerm, Weight, vectorized
from .inequalities import (
           FrictionCone,
           Inequality,
           InequalityConstraint,
           JointPositionLimits,
           JointVelocityLimits,
           LinearInequality,
           TorqueLimits,
)
from .problem import Horizon, Problem, quadratic_problem

__all__ = [
           "Baumgarte",
           "Cost",
           "CostTerm",
           "EqualityConstraint",
           "FrictionCone",
           "Horizon",
           "Inequality",
           "InequalityConstraint",
           "JointPositionLimits",
           "JointVelocityLimits",
           "LinearEqualityConstraint",
           "LinearInequality",
           "PointContact",
           "Problem",
           "SurfaceContact",
           "TorqueEqualityConstraint",
           "TorqueLimits",
           "Weight",
           "quadratic_problem",
           "vectorized",
]
