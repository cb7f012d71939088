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
from .task_costs import (
           CenterOfMassCost,
           CenterOfMassVelocityCost,
           CentroidalMomentumCost,
           FramePlacementCost,
           FramePositionCost,
           FrameVelocityCost,
           TaskCostTerm,
)

__all__ = [
           "Baumgarte",
           "CenterOfMassCost",
           "CenterOfMassVelocityCost",
           "CentroidalMomentumCost",
           "Cost",
           "CostTerm",
           "EqualityConstraint",
           "FrictionCone",
           "FramePlacementCost",
           "FramePositionCost",
           "FrameVelocityCost",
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
           "TaskCostTerm",
           "TorqueEqualityConstraint",
           "TorqueLimits",
           "Weight",
           "quadratic_problem",
           "vectorized",
]
