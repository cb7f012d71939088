"""idmpc: nonlinear MPC of rigid-body robots on the inverse-dynamics formulation.

Layers, data flowing one way:
robot -> problem -> formulation -> solver -> closedloop -> experiments / cli.
"""

import logging as _logging

__version__ = "0.1.0"

_logging.getLogger(__name__).addHandler(_logging.NullHandler())

from .robot import Robot, planar_arm  # noqa: E402,F401
