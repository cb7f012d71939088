"""The finite-horizon optimal control problem (FHOCP), Section 3.1.

``Problem`` gathers what the user states: the robot, the stage cost L, the
terminal cost phi, the equality constraints C, the inequality components g <= 0 and the horizon
T(t) = Tf (1 - exp(-alpha t)) of eq. (37) discretised in N steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..robot import Robot
from .constraints import EqualityConstraint
from .contacts import Baumgarte, Contact, gravity_forces
from .costs import Cost
from .inequalities import InequalityConstraint


@dataclass(frozen=True)
class Horizon:
    """``T(t) = Tf (1 - exp(-alpha t))`` (37); ``alpha=None`` keeps T = Tf."""

    N: int = 30
    Tf: float = 1.5
    alpha: float | None = 1.0

    def __post_init__(self):
        if isinstance(self.N, bool) or not isinstance(self.N, (int, np.integer)) or self.N < 1:
            raise ValueError(f"horizon: N must be an integer >= 1, got {self.N!r}")
        if not (isinstance(self.Tf, (int, float, np.floating)) and math.isfinite(self.Tf) and self.Tf > 0):
            raise ValueError(f"horizon: Tf must be a positive number, got {self.Tf!r}")
        if self.alpha is not None and not (math.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"horizon: alpha must be positive (or None for a fixed horizon), got {self.alpha!r}")

    def length(self, t: float) -> float:
        if self.alpha is None:
            return float(self.Tf)
        return float(self.Tf * (1.0 - math.exp(-self.alpha * t)))


@dataclass
class Problem:
    """An FHOCP: minimise phi(t_N, q_N, v_N) + sum_i L(t_i, q_i, v_i, a_i, u_i, f_i) dtau (15)
    subject to the dynamics, Baumgarte's contact constraint (20), S̄ᵀ u_i = 0 (21) and C(t_i, ...) = 0 (22).

    ``contacts``: :class:`~idmpc.problem.contacts.PointContact` /
    :class:`~idmpc.problem.contacts.SurfaceContact` objects (their forces are the
    cost variable ``"f"``, of size ``n_contact``). ``baumgarte``: the gains of (20),
    default :class:`~idmpc.problem.contacts.Baumgarte` () when there are contacts;
    giving it without contacts is an error. A contact-force cost term may take
    ``reference="gravity"``: the total weight split equally among the contacts.

    ``inequalities``: components g(t_i, q_i, v_i, a_i, u_i, f_i) <= 0 imposed at every stage
    (:mod:`~idmpc.problem.inequalities`: torque, joint position and velocity limits, friction
    cones, the user's own), bound to the robot and the contacts here; ``n_inequalities`` is
    their number of rows per stage. A solver that does not treat them raises
    ``NotImplementedError`` rather than ignore them.
    """

    robot: Robot
    stage_cost: Cost
    terminal_cost: Cost
    horizon: Horizon = field(default_factory=Horizon)
    constraints: list[EqualityConstraint] = field(default_factory=list)
    contacts: list[Contact] = field(default_factory=list)
    baumgarte: Baumgarte | None = None
    inequalities: list[InequalityConstraint] = field(default_factory=list)

    def __post_init__(self):
        if not isinstance(self.robot, Robot):
            raise TypeError("robot must be an idmpc Robot")
        if not isinstance(self.horizon, Horizon):
            raise TypeError("horizon must be an idmpc Horizon")
        if not self.terminal_cost.terminal:
            self.terminal_cost = Cost(self.terminal_cost.terms + self.terminal_cost.tasks, terminal=True)
        nv = self.robot.nv
        dims = {"q": nv, "v": nv, "a": nv, "u": nv}
        self.contacts = list(self.contacts)
        names = set()
        for c in self.contacts:
            if not isinstance(c, Contact):
                raise TypeError(f"contacts must be PointContact or SurfaceContact objects, got {type(c).__name__}")
            c.bind(self.robot)
            if c.name in names:
                raise ValueError(f"two contacts are named {c.name!r}")
            names.add(c.name)
        self.n_contact = sum(c.dim for c in self.contacts)
        if self.contacts:
            dims["f"] = self.n_contact
            if self.baumgarte is None:
                self.baumgarte = Baumgarte()
            elif not isinstance(self.baumgarte, Baumgarte):
                raise TypeError(f"baumgarte must be a Baumgarte object, got {type(self.baumgarte).__name__}")
        elif self.baumgarte is not None:
            raise ValueError("Baumgarte gains were given but the problem has no contacts")
        for term in self.stage_cost:
            ref = term._reference_in
            if term.variable == "f" and isinstance(ref, str):
                if not self.contacts:
                    raise ValueError(f"{term.name}: a contact-force cost needs contacts; the problem has none")
                if ref != "gravity":
                    raise ValueError(f"{term.name}: unknown force reference {ref!r}; use 'gravity', an array "
                                     "or a callable")
                term._reference_in = gravity_forces(self.robot, self.contacts)
        self.stage_cost.bind(self.robot, dims)
        self.terminal_cost.bind(self.robot, dims)
        for c in self.constraints:
            if not isinstance(c, EqualityConstraint):
                raise TypeError(f"constraints must be EqualityConstraint objects, got {type(c).__name__}")
            c.bind(self.robot)
        self.n_constraints = sum(c.dim for c in self.constraints)
        if isinstance(self.inequalities, InequalityConstraint):
            raise TypeError("inequalities must be a list of inequality components, got a single "
                            f"{type(self.inequalities).__name__} (wrap it in a list)")
        self.inequalities = list(self.inequalities)
        names = set()
        for k, g in enumerate(self.inequalities):
            if not isinstance(g, InequalityConstraint):
                raise TypeError("inequalities must be inequality components (TorqueLimits, JointPositionLimits, "
                                "JointVelocityLimits, FrictionCone, Inequality, LinearInequality), got "
                                f"{type(g).__name__}")
            if any(g is h for h in self.inequalities[:k]):
                raise ValueError(f"inequality {g.name!r} is listed twice")
            g.bind(self.robot, self.contacts)
            if g.name in names:
                raise ValueError(f"two inequalities are named {g.name!r}; give them distinct name=")
            names.add(g.name)
        self.n_inequalities = sum(g.dim for g in self.inequalities)

    @property
    def has_task_costs(self) -> bool:
        """Whether the stage or terminal cost has task-space terms (:mod:`.task_costs`)."""
        return bool(self.stage_cost.tasks or self.terminal_cost.tasks)


def quadratic_problem(robot: Robot, q_ref, Qq, Qv, Qa, R, horizon: Horizon,
                      terminal_Qq=None, terminal_Qv=None, constraints=(), inequalities=()) -> Problem:
    """The cost of (38)-(39): terminal 1/2|q - q_ref|²_Qq + 1/2|v|²_Qv and the stage
    cost adding 1/2|a|²_Qa + 1/2|u|²_R; ``constraints`` and ``inequalities`` as in :class:`Problem`."""
    stage = Cost().configuration(Qq, q_ref).velocity(Qv).acceleration(Qa).torque(R)
    terminal = Cost(terminal=True).configuration(Qq if terminal_Qq is None else terminal_Qq, q_ref) \
        .velocity(Qv if terminal_Qv is None else terminal_Qv)
    return Problem(robot, stage, terminal, horizon, list(constraints), inequalities=list(inequalities))
