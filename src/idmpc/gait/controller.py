"""A gait controller: the contact sequence sampled at the horizon's stage times, one Newton iteration.

At every update (:meth:`GaitController.update`) the planner's footholds are refreshed from the measured
state (:meth:`~idmpc.gait.generator.GaitPlanner.update`), the sequence is sampled at the stage times
t_i = t + i T / N (:meth:`~idmpc.problem.contact_sequence.ContactSequence.sets_at`), the stage contact
sets and targets are passed to :class:`~idmpc.solver.newton.NewtonRiccati`, and its real-time
iteration runs (shift, one Gauss-Newton/Riccati step). The swing-foot and base references are
time-varying cost references read from the planner, so they move with the horizon.

**Touchdown**: Baumgarte's stance rows Psi = a_c + k_v v_c + k_q psi = 0 (20) hold from the first stance
stage of a foot on; at a touchdown node the foot's velocity v_c enters Psi through k_v, so the solver
plans the foot's velocity to decay as exp(-k_v t) (with k_q psi, critically damped for k_v^2 = 4 k_q)
from that stage on instead of an impulse: the impact itself is left to the plant. The swing reference
lands the foot with zero velocity, so the planned velocity at touchdown is small; no impulse stage,
because the stage layer has none and the switch needs no re-initialisation: the warm start carries
a newly active contact's force from its weight share (``NewtonRiccati.shift``).
"""

from __future__ import annotations

import numpy as np

from ..problem import Baumgarte, Cost, Horizon, PointContact, Problem, vectorized
from ..problem.contacts import gravity_compensating_forces, gravity_compensating_torques
from .generator import Command, GaitPlanner, GaitSettings

__all__ = ["GaitController", "GaitWeights", "build_gait_problem"]


class GaitWeights:
    """The cost weights of the gait problem (diagonal): base position, orientation (quaternion
    coordinates), joints; base and joint velocities; accelerations; torques (deviation from gravity
    compensation at standing); forces (towards zero: with per-stage sets a nonzero reference would be
    one contact set's share); the feet's positions (the swing reference in swing, the foothold in stance).

    Why the defaults (ANYmal in MuJoCo, trot, 0.25 s swings, 10 cm steps; the figures are in BENCHMARKS.md):
    lighter base height and orientation weights let the plan lower the base to reach the swing references;
    a larger joint-acceleration weight holds the swing legs back from their step height; a smaller force
    weight leaves a stage's condensed Hessian badly conditioned enough to lose positive definiteness.
    """

    def __init__(self, base_xy=2e3, base_z=5e4, base_rot=5e4, joints=1.0, base_v_lin=500.0,
                 base_v_ang=500.0, joints_v=0.5, acc=1e-4, torque=1e-4, force=1e-3, foot=3e4,
                 terminal_scale=1.0):
        self.Qq = np.concatenate([[base_xy, base_xy, base_z], np.full(4, base_rot), np.full(12, joints)])
        self.Qv = np.concatenate([np.full(3, base_v_lin), np.full(3, base_v_ang), np.full(12, joints_v)])
        self.Qa = np.full(18, acc)
        self.Qu = np.full(18, torque)
        self.Qf = np.full(12, force)
        self.foot = foot
        self.terminal_scale = terminal_scale


def build_gait_problem(robot, feet, planner: GaitPlanner, joints, weights: GaitWeights | None = None,
                       N: int = 18, T: float = 0.5, k_v: float = 40.0, k_q: float = 400.0, inequalities=()):
    """The gait FHOCP: four point contacts (per-stage sets set by the controller), the base and joint
    references of the planner, one frame-position cost per foot with the planner's foot references
    (the foothold in stance, the swing curve in swing), Baumgarte's (20) with (k_v, k_q); a fixed horizon
    T with N stages. ``inequalities`` go to the Problem as given (friction cones, torque limits)."""
    w = weights or GaitWeights()
    contacts = [PointContact(f) for f in feet]
    joints = np.asarray(joints, dtype=float)
    q0 = planner.q0
    bound = Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact(f) for f in feet])
    f_g = gravity_compensating_forces(robot, bound.contacts, q0)
    u_ref = gravity_compensating_torques(robot, bound.contacts, q0, f_g)
    u_ref[robot.passive_dofs] = 0.0
    cache = {"t": np.zeros(0), "bytes": b""}

    def refs(t):
        """The planner's references at the times t, evaluated once for the N + 1 stage times of an update:
        the stage terms' times (its first N) are served from that evaluation. The times are compared by
        their bytes (one call; a -0.0 for 0.0 only costs a new evaluation)."""
        t = np.ascontiguousarray(t, dtype=float)
        tb, cb = t.tobytes(), cache["bytes"]
        if len(tb) <= len(cb) and cb.startswith(tb):
            n = len(t)
            return cache if n == len(cache["t"]) else {k: cache[k][:n] for k in "qvp"}
        q = planner.configuration_reference(t, joints)
        v = planner.velocity_reference(t, robot.nv)
        p = planner.foot_references(t)
        for a in (q, v, p):
            a.flags.writeable = False
        cache.update(t=t.copy(), bytes=tb, q=q, v=v, p=p)
        return cache

    @vectorized
    def q_ref(t):
        return refs(t)["q"]

    @vectorized
    def v_ref(t):
        return refs(t)["v"]

    stage = (Cost().configuration(w.Qq, q_ref, mode="coordinates").velocity(w.Qv, v_ref).acceleration(w.Qa)
             .torque(w.Qu, u_ref).contact_force(w.Qf))
    terminal = (Cost(terminal=True).configuration(w.terminal_scale * w.Qq, q_ref, mode="coordinates")
                .velocity(w.terminal_scale * w.Qv, v_ref))
    for j, f in enumerate(feet):
        @vectorized
        def foot_ref(t, j=j):
            return refs(t)["p"][:, j]
        stage = stage.frame_position(f, w.foot, foot_ref)
    return Problem(robot, stage, terminal, Horizon(N=N, Tf=T, alpha=None), contacts=contacts,
                   baumgarte=Baumgarte(k_v=k_v, k_q=k_q), inequalities=list(inequalities))


class GaitController:
    """The closed-loop controller of a gait: ``init(t, q, v)``, ``update(t, q, v) -> u``, ``info`` (as the
    solvers, for :func:`~idmpc.closedloop.simulate`). ``planner`` built at the initial state ``q0``."""

    def __init__(self, robot, feet, settings: GaitSettings, command: Command, q0, joints,
                 sampling_period: float = 2.5e-3, N: int = 18, T: float = 0.5, weights: GaitWeights | None = None,
                 k_v: float = 40.0, k_q: float = 400.0, inequalities=(), touchdown_target: str = "planned",
                 max_lead: float | None = None, iterations: int = 1):
        from ..solver.newton import NewtonRiccati, NewtonSettings
        self.planner = GaitPlanner(robot, feet, settings, command, q0, touchdown_target=touchdown_target,
                                   max_lead=max_lead)
        self.problem = build_gait_problem(robot, feet, self.planner, joints, weights, N, T, k_v, k_q, inequalities)
        self.solver = NewtonRiccati(self.problem, NewtonSettings(sampling_period=sampling_period,
                                                                 max_iter_per_update=iterations))
        self.N, self.T = N, T
        self._index = np.arange(N, dtype=float)
        self.active_log: list = []

    def _sample(self, t: float, q, v) -> None:
        self.planner.update(t, q, v, until=t + self.T)
        ti = t + (self.T / self.N) * self._index
        active, targets = self.planner.seq.sets_at(ti)
        self.solver.set_contact_sets(active)
        self.solver.set_contact_targets(targets)
        self.active_now = active[0]

    def init(self, t0: float, q0, v0):
        self._sample(t0, q0, v0)
        return self.solver.init(t0, q0, v0)

    def update(self, t: float, q, v) -> np.ndarray:
        """Sample the sequence at the horizon's stage times, one Newton iteration; a failed factorisation
        (the condensed Hessian not positive definite) is raised as ``SolverDivergedError``."""
        self._sample(t, q, v)
        try:
            return self.solver.update(t, q, v)
        except np.linalg.LinAlgError as e:
            from ..solver import SolverDivergedError
            raise SolverDivergedError(f"Newton failed at t = {t:.4f} s: {e}", time=t,
                                      update=self.solver.n_updates) from e

    @property
    def info(self):
        return self.solver.info
