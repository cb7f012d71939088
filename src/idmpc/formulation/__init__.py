"""Formulation layer: the optimality residual F(U, x, t) of the discretised FHOCP."""

from .base import Formulation, Trajectory
from .forward_dynamics import ForwardDynamicsFormulation
from .inverse_dynamics import InverseDynamicsFormulation

__all__ = ["Formulation", "Trajectory", "InverseDynamicsFormulation", "ForwardDynamicsFormulation"]
