"""Solver layer: C/GMRES and its GMRES, a Gauss-Newton/Riccati solver, the Ipopt baseline (solver.ipopt)."""

from .cgmres import CGMRES, CGMRESSettings, SolverDivergedError, SolveResult, UpdateInfo
from .gmres import gmres
from .newton import NewtonRiccati, NewtonSettings

__all__ = ["CGMRES", "CGMRESSettings", "SolveResult", "SolverDivergedError", "UpdateInfo", "gmres", "NewtonRiccati", "NewtonSettings"]
