"""The stage layer: the inverse-dynamics problem's per-stage functions, written once for every solver.

* :class:`StageModel` (:mod:`.model`): u = ID(q, v, a, f) (19), Baumgarte's contact rows (20)
  and their Jacobians over a batch of stages; the numpy reference of the same equations is
  :class:`ContactDynamicsStack` (:mod:`.contact_kinematics`) and :class:`RNEADerivativesStack`
  (:mod:`.dynamics`);
* :func:`constraint_rows`, :func:`stack_constraints` (:mod:`.constraints`): the general equality
  constraints C (22), their Jacobian in the stage variables and their products with multipliers;
* :class:`StageInequalities` (:mod:`.inequalities`): the problem's inequality components g <= 0
  and their Jacobians in the stage's increments, the torque rows through StageModel's Ju;
* :class:`ContactTargets` (:mod:`.targets`): the contact targets of (10) and the contact error;
* :func:`contact_sets` (:mod:`.contact_sets`): per-stage contact sets (each stage's active contacts among
  the problem's), evaluated by :class:`ContactSetStages`, one per distinct set;
* :class:`StageDisturbance` (:mod:`.disturbance`): a constant generalized disturbance d in the
  stage torque, u = ID - d;
* :class:`TaskSpaceCosts` (:mod:`.task_space`): the task-space cost terms' residuals, their Jacobians
  and gradients over a batch of stages;
* :mod:`.kernels`: the compiled stage functions; :mod:`.buffers`: Pinocchio's storage read in
  place by compiled kernels.
"""

from .buffers import zero_fext
from .constraints import constraint_rows, constraint_values, stack_constraints
from .contact_kinematics import ContactDynamicsStack
from .disturbance import StageDisturbance
from .dynamics import RNEADerivativesStack, auto_chunk, chunk_plan, horizon_model
from .inequalities import StageInequalities
from .contact_sets import contact_sets, force_columns
from .model import ContactLinearization, ContactSetStages, RowBuffer, StageModel
from .targets import ContactTargets
from .task_space import StageKinematics, TaskSpaceCosts

__all__ = ["ContactDynamicsStack", "ContactLinearization", "ContactSetStages", "ContactTargets",
           "RNEADerivativesStack", "RowBuffer", "StageDisturbance", "StageInequalities", "StageKinematics",
           "StageModel", "TaskSpaceCosts", "auto_chunk", "chunk_plan", "constraint_rows", "constraint_values",
           "contact_sets", "force_columns", "horizon_model", "stack_constraints", "zero_fext"]
