"""Problem layer: costs, constraints, horizon."""

from .constraints import (
           EqualityConstraint,
           LinearEqualityConstraint,
           TorqueEqualityConstraint,
)
from .contacts import Baumgarte, PointContact, SurfaceContact
from .costs import Cost, CostTerm, Weight, vectorized
from .problem import Horizon, Problem, quadratic_problem
from .task_costs import (
           CenterOfMassCost,
           CenterOfMassVelocityCost,
           FramePlacementCost,
           FramePositionCost,
           FrameVelocityCost,
           TaskCostTerm,
)

__all__ = [
           "Baumgarte",
           "CenterOfMassCost",
           "CenterOfMassVelocityCost",
           "Cost",
           "CostTerm",
           "EqualityConstraint",
           "FramePlacementCost",
           "FramePositionCost",
           "FrameVelocityCost",
           "Horizon",
           "LinearEqualityConstraint",
           "PointContact",
           "Problem",
           "SurfaceContact",
           "TaskCostTerm",
           "TorqueEqualityConstraint",
           "Weight",
           "quadratic_problem",
           "vectorized",
]
