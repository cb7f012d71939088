"""The limit options of the experiment commands, and the constraint summary of a run.

``idmpc swingup``: ``--torque-limit`` (|u_j| <= X on the actuated joints, :class:`~idmpc.problem.TorqueLimits`,
and the plant's motors: MuJoCo's ctrlrange, the Pinocchio plant's clipping) and ``--joint-limits``
(:class:`~idmpc.problem.JointPositionLimits`, the URDF's or given ranges, and MuJoCo's joint ranges).
``idmpc anymal``: ``--mu`` (:class:`~idmpc.problem.FrictionCone` on the four feet, and MuJoCo's contact
friction, elliptic cone, so that mu is the same Coulomb coefficient in both) and ``--torque-limits``.

:class:`ConstraintMonitor` records, off the timed update path (in the loop's ``on_step``, after the
update was timed), the inequality values g of the controller's plan every ``every`` updates and MuJoCo's
measured contact forces at every step; :meth:`ConstraintMonitor.summary` gives, per constraint kind,
the largest violation in the plan and in the plant and the fraction of updates in which a constraint
was active (g within :data:`ACTIVE_TOLERANCE` of its bound).
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pinocchio as pin

from ..problem import FrictionCone, JointPositionLimits, TorqueLimits
from ..problem.inequalities import JointVelocityLimits

#: a row g <= 0 counts as active when g > -ACTIVE_TOLERANCE, in the row's units (N m, rad, rad/s, N): the
#: real-time interior-point iterate (its barrier parameter fixed) stays a distance of order mu / zeta inside
#: an active bound, a few hundredths of the row's units on the swing-up
ACTIVE_TOLERANCE = 5e-2
#: the plan's inequalities are evaluated every this many updates
PLAN_EVERY = 10
#: a measured contact force is inside the cone when ||f_t|| <= mu f_n (1 + CONE_TOLERANCE) + 1e-9 N
CONE_TOLERANCE = 1e-6
#: ``idmpc anymal --torque-limits`` choices
TORQUE_LIMIT_CHOICES = ("none", "urdf")


# ---------------------------------------------------------------------------------------- checks
def check_torque_limit(value, n_actuated: int | None = None, names=None):
    """``value`` as a float or a tuple of ``n_actuated`` floats, each positive and finite; ``ValueError``."""
    if value is None:
        return None
    try:
        x = [float(v) for v in np.ravel(np.asarray(value, dtype=float))]
    except (TypeError, ValueError):
        raise ValueError(f"torque limit must be a positive number or one per actuated joint, got {value!r}") from None
    bad = [v for v in x if not (math.isfinite(v) and v > 0)]
    if bad or not x:
        raise ValueError(f"torque limit must be positive and finite [N m], got {value!r}")
    if len(x) > 1 and n_actuated is not None and len(x) != n_actuated:
        joints = f" ({', '.join(names)})" if names else ""
        raise ValueError(f"torque limit: {len(x)} values given, the robot has {n_actuated} actuated joints{joints}: "
                         "give one number (every actuated joint) or one per actuated joint")
    return x[0] if len(x) == 1 else tuple(x)


def check_mu(value):
    """``value`` as a positive finite float (a friction coefficient); ``ValueError``."""
    if value is None:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if isinstance(value, bool) or not (math.isfinite(x) and x > 0):
        raise ValueError(f"mu (the friction coefficient) must be a positive finite number, got {value!r}")
    return x


def check_joint_limits(value):
    """None, 'urdf' or a tuple of (lower, upper) pairs (+-inf: no bound); ``ValueError``. The component
    checks that each lower bound is below its upper one (against the robot)."""
    if value is None or value == "urdf":
        return value
    if isinstance(value, str):
        raise ValueError(f"joint limits must be 'urdf' or (lower, upper) pairs, got {value!r}")
    pairs = []
    for p in value:
        lo, hi = (float(x) for x in p)
        if math.isnan(lo) or math.isnan(hi):
            raise ValueError(f"joint limits contain NaN: {tuple(value)}")
        pairs.append((lo, hi))
    if not pairs:
        raise ValueError("joint limits: no (lower, upper) pair given")
    return tuple(pairs)


# ---------------------------------------------------------------------------------------- argparse
def _torque_limit_arg(text: str):
    try:
        return check_torque_limit(tuple(float(x) for x in text.split(",")) if "," in text else float(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{e} (expected X or X1,X2,...)") from None


def _mu_arg(text: str) -> float:
    try:
        return check_mu(float(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _joint_limits_arg(text: str):
    if text.strip() == "urdf":
        return "urdf"
    try:
        pairs = []
        for item in text.split(","):
            lo, sep, hi = item.partition(":")
            if not sep:
                raise ValueError
            pairs.append((float(lo), float(hi)))
        return check_joint_limits(pairs)
    except ValueError as e:
        detail = f": {e}" if str(e) else ""
        raise argparse.ArgumentTypeError(f"expected 'urdf' or LO:HI[,LO:HI...] [rad], one pair (every joint) or one "
                                         f"per joint, got {text!r}{detail}") from None


SUMMARY_HELP = (f" With limits, the JSON summary's 'constraints' gives per constraint kind the largest violation "
                f"in the controller's plan (every {PLAN_EVERY} updates) and in the plant, and the fraction of "
                f"updates with the constraint active (within {ACTIVE_TOLERANCE:g} of its bound).")


def add_swingup_limit_arguments(parser: argparse.ArgumentParser) -> None:
    """``--torque-limit`` and ``--joint-limits`` (an argument group) on ``idmpc swingup``."""
    g = parser.add_argument_group(
        "limits", "Inequality constraints of the controller's problem, enforced by the plant too. Off by default "
                  "(the paper's problem). C/GMRES takes no inequalities (exit 2): use --controller newton "
                  "(interior point) or ipopt (variable bounds)." + SUMMARY_HELP)
    g.add_argument("--torque-limit", type=_torque_limit_arg, default=None, metavar="X[,X2,...]",
                   help="|u_j| <= X [N m] on the actuated joints (one number, or one per actuated joint): "
                        "TorqueLimits in the problem, and the plant's motors (MuJoCo ctrlrange, the Pinocchio "
                        "plant clips) (default: none)")
    g.add_argument("--joint-limits", type=_joint_limits_arg, nargs="?", const="urdf", default=None,
                   metavar="urdf|LO:HI,...",
                   help="joint position limits: the flag alone takes the URDF's; or --joint-limits=LO:HI[,...] "
                        "[rad] (one pair for every joint or one per joint; inf for none): JointPositionLimits in "
                        "the problem and MuJoCo's joint ranges (the Pinocchio plant has none) (default: none)")


def add_anymal_limit_arguments(parser: argparse.ArgumentParser) -> None:
    """``--mu`` and ``--torque-limits`` (an argument group) on ``idmpc anymal``."""
    g = parser.add_argument_group(
        "limits", "Inequality constraints of the controller's problem (interior point: --controller newton; "
                  "C/GMRES takes none, exit 2)." + SUMMARY_HELP)
    g.add_argument("--mu", type=_mu_arg, default=None, metavar="MU",
                   help="friction coefficient: FrictionCone(mu) on the four feet in the controller (a 4-facet "
                        "pyramid inscribed in the cone, and f_n >= 0) and MuJoCo's contact friction = MU (elliptic "
                        "cone). Default: no cone in the controller, MuJoCo friction 1 (today's experiment)")
    g.add_argument("--torque-limits", choices=TORQUE_LIMIT_CHOICES, default="none",
                   help="'urdf': TorqueLimits at the URDF's effort limits (80 N m) in the controller; 'none': "
                        "none in the controller. The MuJoCo motors keep the URDF's effort limits either way "
                        "(the actuators' saturation, as before)")


# ---------------------------------------------------------------------------------------- components
def swingup_inequalities(torque_limit=None, joint_limits=None) -> list:
    """The components of the swing-up's limit options (new, unbound instances)."""
    out = []
    if torque_limit is not None:
        out.append(TorqueLimits(limit=np.asarray(torque_limit, dtype=float)))
    if joint_limits == "urdf":
        out.append(JointPositionLimits())
    elif joint_limits is not None:
        lo, hi = (np.array([p[k] for p in joint_limits]) for k in (0, 1))
        out.append(JointPositionLimits(lower=lo if len(lo) > 1 else lo[0], upper=hi if len(hi) > 1 else hi[0]))
    return out


def anymal_inequalities(mu=None, torque_limits: str = "none", contacts=None) -> list:
    """The components of ANYmal's limit options (new, unbound instances); ``contacts``: the feet's names."""
    out = []
    if mu is not None:
        out.append(FrictionCone(mu, contacts=contacts))
    if torque_limits == "urdf":
        out.append(TorqueLimits())
    elif torque_limits != "none":
        raise ValueError(f"torque_limits must be one of {TORQUE_LIMIT_CHOICES}, got {torque_limits!r}")
    return out


def check_components(robot, components, q0=None, contacts=()) -> None:
    """Bind ``components`` to ``robot`` (their own checks: counts, lower below upper, the robot's URDF limits
    present) and check the initial configuration ``q0`` against the position limits: ``ValueError`` naming
    the joint and by how much its limit is violated."""
    for g in components:
        g.bind(robot, list(contacts))
        if q0 is not None and isinstance(g, JointPositionLimits):
            q = np.asarray(q0, dtype=float)
            m = robot.model
            by_q = {m.joints[j].idx_q: m.names[j] for j in range(1, m.njoints) if m.joints[j].nq == 1}
            for e, lo, hi in zip(g.entries, g.lower, g.upper):
                x = q[e]
                if x < lo or x > hi:
                    side, bound, by = ("lower", lo, lo - x) if x < lo else ("upper", hi, x - hi)
                    raise ValueError(f"the initial state violates {by_q[int(e)]}'s {side} position limit "
                                     f"({bound:g} rad) by {by:.4g} rad (q = {x:.4g}); start inside the limits or "
                                     "widen them")


def limit_plant(plant, problem, joint_ranges: bool = True) -> None:
    """The plant enforces the problem's torque limits (MuJoCo: the motors' ranges; Pinocchio: clipping) and,
    with ``joint_ranges``, its position limits (MuJoCo's joint ranges; the Pinocchio plant has none)."""
    robot = problem.robot
    torques = [g for g in problem.inequalities if isinstance(g, TorqueLimits)]
    if torques:
        lo, hi = -robot.effort_limit.astype(float), robot.effort_limit.astype(float)
        for g in torques:
            lo[g.entries] = np.maximum(lo[g.entries], g.lower)
            hi[g.entries] = np.minimum(hi[g.entries], g.upper)
        plant.set_torque_limits(lo, hi)
    positions = [g for g in problem.inequalities if isinstance(g, JointPositionLimits)]
    if joint_ranges and positions and hasattr(plant, "set_joint_ranges"):
        lo, hi = np.full(robot.nq, -np.inf), np.full(robot.nq, np.inf)
        for g in positions:
            lo[g.entries] = np.maximum(lo[g.entries], g.lower)
            hi[g.entries] = np.minimum(hi[g.entries], g.upper)
        plant.set_joint_ranges(lo, hi)


# ---------------------------------------------------------------------------------------- the plan
def planned_stages(controller, stage_model=None):
    """(t (N,), Q, V, A, U, F, (t_N, q_N, v_N)) of the plan the controller holds after its last update, or
    None for a controller whose plan is not read here. Newton/Riccati: its iterate (X, A, F), U = ID - d
    by ``stage_model`` (a :class:`~idmpc.stage.StageModel` of its problem); Ipopt: its primal solution
    (u_i, q_{i+1}, v_{i+1}) after the measured (q_0, v_0), a_i = FD by Pinocchio's ABA."""
    c = getattr(controller, "controller", controller)  # DisturbanceCompensation wraps the controller
    name = getattr(c, "name", type(c).__name__)
    if name == "ipopt" and getattr(c, "x", None) is not None:
        nlp = c.nlp
        u, qs, vs = nlp.split(c.x)
        N, nv = nlp.N, nlp.nv
        Q, V = np.vstack([nlp.q0, qs]), np.vstack([nlp.v0, vs])
        U = np.zeros((N, nv))
        U[:, nlp.act] = u
        robot = c.robot
        data = robot.create_data()
        A = np.array([pin.aba(robot.model, data, Q[i], V[i], U[i]) for i in range(N)])
        ti = np.asarray(nlp.ti, dtype=float)  # t_0..t_N
        return ti[:N], Q[:N], V[:N], A, U, np.zeros((N, 0)), (float(ti[N]), Q[N], V[N])
    if hasattr(c, "X") and hasattr(c, "A") and hasattr(c, "F") and stage_model is not None:
        N, nq = c.N, c.robot.nq
        X, A, F = c.X, c.A, c.F
        Q, V = X[:, :nq], X[:, nq:]
        dtau = c.problem.horizon.length(c.t) / N
        ti = c.t + dtau * np.arange(N)
        stages = getattr(c, "stages", None)
        stage_model.set_disturbance(getattr(stages, "disturbance", None))
        if stage_model.nc:  # the contact targets of (10) are the controller's (read only here)
            stage_model.targets = stages.targets
        U, _ = stage_model.values(Q[:N], V[:N], A, F if c.nf else None)
        return ti, Q[:N], V[:N], A, U, F, (c.t + dtau * N, Q[N], V[N])
    return None


class ConstraintMonitor:
    """``on_step(k, plant)``: the plan's inequality values every ``every`` updates and, on a MuJoCo plant with
    the problem's friction cones, the measured contact forces at every step; :meth:`summary` after the run.

    Everything here runs after the update was timed (the closed loop times ``controller.update`` alone).
    """

    def __init__(self, problem, controller, plant, every: int = PLAN_EVERY):
        from ..stage import StageInequalities, StageModel
        self.problem, self.controller, self.plant, self.every = problem, controller, plant, int(every)
        N = problem.horizon.N
        self.ineq = StageInequalities(problem, N)
        c = getattr(controller, "controller", controller)
        self._stage_model = StageModel(problem, N) if hasattr(c, "X") and getattr(c, "name", "") != "ipopt" else None
        self.kinds = sorted(set(self.ineq.kinds))
        self.plan_max = {k: -math.inf for k in self.kinds}
        self.plan_active = {k: 0 for k in self.kinds}
        self.plan_samples = 0
        self.plan_unavailable = False
        # MuJoCo's contact forces against the problem's cones: per step, the largest ||f_t|| - mu f_n
        self.cones = [g for g in problem.inequalities if isinstance(g, FrictionCone)]
        self._geoms = None
        if self.cones and getattr(plant, "name", "") == "mujoco":
            import mujoco
            m = plant.mjmodel
            self._mujoco = mujoco
            self._geoms = {}
            for g in self.cones:
                for name, mu in zip(g.contact_names, g.mu):
                    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
                    if gid >= 0:
                        self._geoms[gid] = float(mu)
            self._force = np.zeros(6)
        self.cone_violation: list[float] = []  # per step: the largest ||f_t|| - mu f_n over the feet in contact
        self.cone_excess: list[float] = []  # per step: the largest ||f_t|| - mu f_n (1 + CONE_TOLERANCE) - 1e-9

    def __call__(self, k, plant):
        if self.ineq.m and k % self.every == 0:
            self._sample_plan()
        if self._geoms:
            self._sample_contacts(plant)

    def _sample_plan(self):
        stages = planned_stages(self.controller, self._stage_model)
        if stages is None:
            self.plan_unavailable = True
            return
        ti, Q, V, A, U, F, (tN, qN, vN) = stages
        g = self.ineq.values(ti, Q, V, A, U, F)
        kinds = self.ineq.kinds
        rows = [(g, kinds)]
        if self.ineq.m_terminal:
            gT, _ = self.ineq.terminal(tN, qN, vN)
            rows.append((gT[None], np.array([c.kind for c in self.ineq.state_components for _ in range(c.dim)],
                                            dtype=object)))
        for kind in self.kinds:
            worst = max(float(G[:, K == kind].max()) if (K == kind).any() else -math.inf for G, K in rows)
            self.plan_max[kind] = max(self.plan_max[kind], worst)
            self.plan_active[kind] += int(worst > -ACTIVE_TOLERANCE)
        self.plan_samples += 1

    def _sample_contacts(self, plant):
        m, d = plant.mjmodel, plant.mjdata
        worst, excess = -math.inf, -math.inf
        f = self._force
        for i in range(d.ncon):
            c = d.contact[i]
            mu = self._geoms.get(int(c.geom1), self._geoms.get(int(c.geom2)))
            if mu is None:
                continue
            self._mujoco.mj_contactForce(m, d, i, f)
            fn, ft = abs(float(f[0])), math.hypot(float(f[1]), float(f[2]))  # in the contact frame
            worst = max(worst, ft - mu * fn)
            excess = max(excess, ft - mu * fn * (1.0 + CONE_TOLERANCE) - 1e-9)
        self.cone_violation.append(worst)
        self.cone_excess.append(excess)

    def summary(self, run) -> dict:
        """Per kind: the largest violation (max g, 0 if none) in the plan and the plant, and the fraction of
        updates with an active constraint."""
        out = {"active_tolerance": ACTIVE_TOLERANCE,
               "plan": {"every_updates": self.every, "samples": self.plan_samples,
                        "evaluated": "StageInequalities on the controller's plan (stages 0..N-1 and the terminal "
                                     "state rows)"}}
        if self.plan_unavailable:
            out["plan"]["note"] = "this controller's plan is not read: no plan values"
        for kind in self.kinds:
            if self.plan_samples:
                out["plan"][kind] = {"max_violation": max(0.0, self.plan_max[kind]),
                                     "active_fraction": self.plan_active[kind] / self.plan_samples}
        out["plant"] = self._plant_summary(run)
        return out

    def _plant_summary(self, run) -> dict:
        out = {}
        n = len(run)
        if not n:
            return out
        series = {TorqueLimits: ("torque", run.u_applied, "applied torque (the plant's actuators)"),
                  JointPositionLimits: ("position", run.q, "joint positions"),
                  JointVelocityLimits: ("velocity", run.v, "joint velocities")}
        for g in self.problem.inequalities:
            entry = series.get(type(g))
            if entry is None:
                continue
            kind, x, what = entry
            X = x[:, g.entries]
            viol = np.maximum(X - g.upper, g.lower - X)  # (n, entries): > 0 outside
            worst = np.nanmax(viol, axis=1)
            prev = out.get(kind)
            cur = {"what": what, "max_violation": max(0.0, float(np.nanmax(worst))),
                   "active_fraction": float(np.mean(worst > -ACTIVE_TOLERANCE))}
            if prev is not None:  # several components of one kind: the worst of them
                cur["max_violation"] = max(cur["max_violation"], prev["max_violation"])
                cur["active_fraction"] = max(cur["active_fraction"], prev["active_fraction"])
            out[kind] = cur
        if self.cones:
            if self._geoms is None:
                out["friction"] = {"note": "contact forces are measured on the MuJoCo plant only"}
            else:
                v = np.asarray(self.cone_violation)
                has = np.isfinite(v)
                inside = np.asarray(self.cone_excess) <= 0.0  # (a step without foot contact is inside)
                out["friction"] = {
                    "what": "MuJoCo's contact forces (mj_contactForce, contact frame) against the exact cone "
                            "||f_t|| <= mu f_n",
                    "max_violation": max(0.0, float(v[has].max())) if has.any() else 0.0,
                    "fraction_inside": float(inside.mean()) if len(v) else None,
                    "active_fraction": float(np.mean(has & (v > -ACTIVE_TOLERANCE))) if len(v) else None,
                    "steps": int(len(v)),
                    "steps_with_foot_contact": int(has.sum())}
        return out
