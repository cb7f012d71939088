"""Utilities shared across layers."""

from .numdiff import numdiff

__all__ = ["numdiff"]
