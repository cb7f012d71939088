"""Solver layer: C/GMRES and its GMRES."""

from .cgmres import CGMRES, CGMRESSettings, SolveResult, SolverDivergedError, UpdateInfo
from .gmres import gmres

__all__ = ["CGMRES", "CGMRESSettings", "SolveResult", "SolverDivergedError", "UpdateInfo", "gmres"]
