"""The Gauss-Newton SQP solver with a Riccati recursion on the inverse-dynamics problem.

* :mod:`.solver`: :class:`NewtonRiccati` (linearisation, line search and merit, the real-time
  iteration) and its settings;
* :mod:`.kkt`: the linearised KKT system and its numpy solution (condensation, Riccati recursion,
  KKT error), the reference of the compiled step;
* :mod:`.kernel`: the compiled step (condensation, Riccati recursion and KKT error in one call);
* :mod:`.assembly`: the compiled assembly of the linearisation and of the merit's terms.
"""

from .kkt import Condensed, KKTBlocks, RiccatiStep, condense, kkt_residual, riccati_step
from .solver import IterationRecord, NewtonRiccati, NewtonSettings, NewtonUpdateInfo

__all__ = ["Condensed", "IterationRecord", "KKTBlocks", "NewtonRiccati", "NewtonSettings", "NewtonUpdateInfo",
           "RiccatiStep", "condense", "kkt_residual", "riccati_step"]
