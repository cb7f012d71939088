"""Solver layer: C/GMRES and its GMRES, a Gauss-Newton/Riccati solver, the Ipopt baseline (solver.ipopt)."""

from .base import SolverDivergedError, SolveResult
from .cgmres import CGMRES, CGMRESSettings, UpdateInfo
from .gmres import gmres
from .newton import NewtonRiccati, NewtonSettings

__all__ = ["CGMRES", "CGMRESSettings", "SolveResult", "SolverDivergedError", "UpdateInfo", "gmres", "NewtonRiccati", "NewtonSettings"]
