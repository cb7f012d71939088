"""NMPC with Ipopt on the forward-dynamics FHOCP: the paper's baseline of Section 4.1.

At every sampling time :class:`IpoptMPC` solves the forward-dynamics
discretisation of the Problem (same costs, horizon T(t) = Horizon.length(t), N
stages) with Ipopt through cyipopt, warm-started from the previous solution.

Transcription: **multiple shooting**. Decision variables, stage-major,
z_i = (u_i, q_{i+1}, v_{i+1}), i = 0..N-1 (u_i the actuated torques), and the
dynamics as equality constraints

    q_{i+1} - q_i - dtau v_i = 0,   v_{i+1} - v_i - dtau FD(q_i, v_i, S^T u_i) = 0,

with q_0, v_0 the measured state. The constraint Jacobian is sparse (banded
stage blocks) and comes from ``pin.computeABADerivatives`` (one call per stage,
:class:`~idmpc.formulation.aba_stack.ABADerivativesStack`). Multiple shooting
rather than single shooting because Ipopt is built for large sparse NLPs and the
states as variables keep the swing-up's strongly unstable rollout from making
the objective violently nonlinear in u (the same ill-conditioning that makes
Newton on the single-shooting FD residual fragile).

The objective is the Problem's cost, phi(q_N, v_N) + sum_i L(t_i, q_i, v_i, a_i, S^T u_i) dtau,
with the acceleration term evaluated at a_i = FD(q_i, v_i, S^T u_i). On the
feasible set this is exactly the penalty (40), 1/(2 dtau^2)|v_{i+1} - v_i|²_Qa,
and it stays defined at T(t) = 0 (dtau = 0), where (40) is not. The Hessian is
approximated by L-BFGS (``hessian_approximation="limited-memory"``), as the
paper's BFGS; MUMPS replaces HSL MA57. Ipopt sees the objective times N / Tf
(``IpoptSettings.objective_scale``), so that ``tol`` bounds the stage's
optimality conditions rather than dtau times them.

Warm start: the previous primal solution, *not shifted*: the sampling period
(1 ms) is much shorter than a stage (dtau = T/N = 50 ms on the swing-up), so a
one-stage shift would move the guess further from the new solution than not
shifting. With ``warm_start_multipliers`` the constraint multipliers are passed
too and Ipopt's ``warm_start_init_point`` is set.

``info.residual_norm`` is Ipopt's final optimality measure
max(inf_pr, inf_du): the unscaled constraint violation and the scaled dual
infeasibility of the last iterate, both max-norms, as Ipopt's intermediate
callback reports them. ``info.gmres_residual`` is NaN (no GMRES).
"""

from __future__ import annotations

import logging
import math
import time as _time
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from ..formulation.aba_stack import ABADerivativesStack
from ..formulation.base import Trajectory
from ..formulation.forward_dynamics import ForwardDynamicsFormulation
from ..problem import Problem
from .base import SettingsCheck, SolverDivergedError

log = logging.getLogger(__name__)

#: Ipopt return statuses accepted as a usable solution (0 solved, 1 acceptable,
#: -1 maximum iterations reached, -4 maximum CPU time reached)
_USABLE_STATUS = (0, 1, -1, -4)

def _symmetric_bounds(name: str, spec, urdf_values, labels: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(-limit, limit) from ``spec``: None, 'urdf' (``urdf_values``, the robot's limits, inf: none), one
    positive number or one per label (inf: none)."""
    n = len(labels)
    usage = f"None, 'urdf', a positive number or {n} positive numbers (one per {', '.join(labels)}; inf: no limit)"
    if spec is None:
        lim = np.full(n, np.inf)
    elif isinstance(spec, str):
        if spec != "urdf":
            raise ValueError(f"{name} must be {usage}, got {spec!r}")
        lim = np.array(urdf_values, dtype=float)
    else:
        try:
            lim = np.array(spec, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be {usage}, got {spec!r}") from None
        if lim.ndim == 0:
            lim = np.full(n, float(lim))
        if lim.shape != (n,):
            raise ValueError(f"{name} must be {usage}, got shape {lim.shape}")
        if np.any(np.isnan(lim)):
            raise ValueError(f"{name} contains NaN: {lim}")
        if np.any(lim <= 0):
            raise ValueError(f"{name} must be positive (inf: no limit), got {lim}")
    return -lim, lim


def _position_bounds(name: str, spec, urdf_limits, labels: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) joint positions from ``spec``: None, 'urdf' (``urdf_limits``, the robot's
    (lower, upper), +-inf: none) or a pair of arrays (+-inf: none)."""
    n = len(labels)
    usage = f"None, 'urdf' or a pair (lower, upper) of {n} positions each (one per {', '.join(labels)}; +-inf: no limit)"
    if spec is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    if isinstance(spec, str):
        if spec != "urdf":
            raise ValueError(f"{name} must be {usage}, got {spec!r}")
        return tuple(np.array(b, dtype=float) for b in urdf_limits)
    try:
        lo, hi = (np.array(b, dtype=float) for b in spec)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {usage}, got {spec!r}") from None
    if lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"{name} must be {usage}, got shapes {lo.shape} and {hi.shape}")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ValueError(f"{name} contains NaN: lower {lo}, upper {hi}")
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        raise ValueError(f"{name}: lower must be below upper, not at {', '.join(labels[i] for i in bad)} "
                         f"(lower {lo[bad]}, upper {hi[bad]})")
    return lo, hi


@dataclass(frozen=True)
class Limits:
    """Bounds of the NLP's variables: actuated torques (n_A), joint positions and velocities (n_v each).

    ``+-inf`` entries are no bound. Built from the options of :class:`IpoptMPC` by :meth:`of`.
    """

    torque_lower: np.ndarray
    torque_upper: np.ndarray
    position_lower: np.ndarray
    position_upper: np.ndarray
    velocity_lower: np.ndarray
    velocity_upper: np.ndarray

    @classmethod
    def of(cls, robot, torque_limits=None, joint_limits=None, velocity_limits=None) -> Limits:
        """The limits of the options: None (no limit), 'urdf' (the robot's :attr:`~idmpc.robot.Robot.effort_limit`
        on the actuated dofs, :attr:`~idmpc.robot.Robot.position_limits`, :attr:`~idmpc.robot.Robot.velocity_limit`)
        or arrays."""
        if joint_limits is not None and robot.nq != robot.nv:
            raise ValueError("joint_limits need a robot whose configuration is a vector space (nq = nv)")
        names = _dof_names(robot)
        act = [names[i] for i in robot.actuated_dofs]
        t_lo, t_hi = _symmetric_bounds("torque_limits", torque_limits, robot.effort_limit[robot.actuated_dofs], act)
        p_lo, p_hi = _position_bounds("joint_limits", joint_limits, robot.position_limits, names)
        v_lo, v_hi = _symmetric_bounds("velocity_limits", velocity_limits, robot.velocity_limit, names)
        return cls(t_lo, t_hi, p_lo, p_hi, v_lo, v_hi)

    @classmethod
    def of_problem(cls, problem: Problem) -> Limits:
        """The bounds of the problem's box components (:class:`~idmpc.problem.TorqueLimits`,
        :class:`~idmpc.problem.JointPositionLimits`, :class:`~idmpc.problem.JointVelocityLimits`), with
        their numbers: each component's (lower, upper) on its entries, several of one kind intersected.

        The components hold at the stages i = 0..N-1 of the ID problem, the state ones also at x_N;
        here u_i (i = 0..N-1) and (q_{i+1}, v_{i+1}) are the variables (q_0, v_0 the measured state), so
        the bounds are on the same stage values. Any other component raises ``NotImplementedError``
        naming it: this NLP has only box bounds (and no contact forces for a friction cone).
        """
        from ..problem.inequalities import JointPositionLimits, JointVelocityLimits, TorqueLimits
        robot = problem.robot
        nv = robot.nv
        act = {int(d): k for k, d in enumerate(robot.actuated_dofs)}
        b = {"torque": (np.full(len(act), -np.inf), np.full(len(act), np.inf)),
             "position": (np.full(nv, -np.inf), np.full(nv, np.inf)),
             "velocity": (np.full(nv, -np.inf), np.full(nv, np.inf))}
        for g in problem.inequalities:
            if isinstance(g, TorqueLimits):
                kind, idx = "torque", [act[int(d)] for d in g.entries]
            elif isinstance(g, JointPositionLimits):
                if robot.nq != nv:
                    raise ValueError("joint position limits need a robot whose configuration is a vector space "
                                     "(nq = nv)")
                kind, idx = "position", [int(e) for e in g.entries]  # idx_q = idx_v on a vector space
            elif isinstance(g, JointVelocityLimits):
                kind, idx = "velocity", [int(e) for e in g.entries]
            else:
                raise NotImplementedError(
                    f"IpoptMPC: the inequality {g.name!r} ({type(g).__name__}) is not supported: the Ipopt "
                    "baseline takes torque, joint position and joint velocity limits (variable bounds) only; "
                    "use NewtonRiccati (--controller newton, the interior-point method) for this component")
            lo, hi = b[kind]
            lo[idx] = np.maximum(lo[idx], g.lower)
            hi[idx] = np.minimum(hi[idx], g.upper)
        for kind, (lo, hi) in b.items():
            bad = np.flatnonzero(lo >= hi)
            if bad.size:
                raise ValueError(f"IpoptMPC: the problem's {kind} limits leave no interior at entry {bad[0]} "
                                 f"(lower {lo[bad[0]]} >= upper {hi[bad[0]]})")
        return cls(*b["torque"], *b["position"], *b["velocity"])

    @property
    def any(self) -> bool:
        return not all(np.all(np.isinf(getattr(self, f.name))) for f in fields(self))


def _dof_names(robot) -> list[str]:
    """One label per velocity dof: the joint's name, with the dof's index in a multi-dof joint."""
    names = []
    for jid, name in enumerate(robot.joint_names, start=1):
        nv = robot.model.joints[jid].nv
        names += [name] if nv == 1 else [f"{name}[{k}]" for k in range(nv)]
    return names


@dataclass(frozen=True)
class IpoptSettings:
    """Settings of :class:`IpoptMPC`, validated on construction.

    tol: Ipopt's ``tol`` (the paper: 0.005). hessian_approximation / linear_solver:
    Ipopt options. max_iter: Ipopt iterations per solve (per sampling time).
    print_level: Ipopt's verbosity (0: silent). warm_start: start each solve from
    the previous solution (else from the zero-torque rollout). warm_start_multipliers:
    also pass the previous constraint multipliers (``warm_start_init_point=yes``).
    init_max_iter: iterations of the first solve in :meth:`IpoptMPC.init`.
    max_cpu_time: Ipopt's per-solve limit in seconds (None: no limit).
    objective_scale: Ipopt's ``obj_scaling_factor``; None: N / Tf, one over the final stage length. The
    objective is sum_i L_i dtau + phi, so its gradient, and with it the dual infeasibility that Ipopt
    compares with ``tol``, is dtau times the stage's optimality conditions (dH/du_i and the costate
    equation). Unscaled, ``tol`` = 0.005 then accepts plans far from optimal near the upright, where
    those conditions are small: the warm-started updates stop after one iteration while the plan's cost
    grows, until the error crosses ``tol`` and a full re-solve makes the torque jump. Scaled by N / Tf,
    ``tol`` applies to the stage's optimality conditions themselves (dtau = Tf / N on the full horizon).
    options: any further Ipopt options, name -> value (they override the above).
    """

    tol: float = 0.005
    hessian_approximation: str = "limited-memory"
    linear_solver: str = "mumps"
    max_iter: int = 100
    print_level: int = 0
    warm_start: bool = True
    warm_start_multipliers: bool = True
    init_max_iter: int = 1000
    max_cpu_time: float | None = None
    objective_scale: float | None = None
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        check = SettingsCheck(self, "Ipopt")
        check.positive("tol")
        check.integer("max_iter", 1)
        check.integer("init_max_iter", 1)
        check.choice("print_level", tuple(range(13)), "must be an integer in 0..12")
        if isinstance(self.print_level, bool):
            check.bad("print_level", "must be an integer in 0..12")
        check.choice("hessian_approximation", ("limited-memory",),
                     "must be 'limited-memory' (no exact Hessian is provided)")
        check.positive("max_cpu_time", optional=True)
        check.positive("objective_scale", optional=True)
        if not isinstance(self.options, dict):
            check.bad("options", "must be a dict of Ipopt options")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class IpoptInfo:
    """Diagnostics of the last solve."""

    residual_norm: float  # max(inf_pr, inf_du) of Ipopt's final iterate
    gmres_residual: float  # NaN: Ipopt has no GMRES
    iterations: int
    status: int
    status_msg: str
    objective: float
    inf_pr: float
    inf_du: float
    solve_time: float  # wall-clock seconds of the solve


@dataclass
class IpoptResult:
    """What :meth:`IpoptMPC.solve` returns."""

    trajectory: Trajectory  # Ipopt's states, a_i = FD at them, tau_i = S^T u_i, cost = objective
    cost: float  # the objective at the solution
    rollout_cost: float  # the cost of the single-shooting rollout of the u_i (equal up to infeasibility)
    x: np.ndarray  # Ipopt's primal solution
    info: IpoptInfo
    lam: np.ndarray  # the multipliers of the dynamics constraints
    zl: np.ndarray  # the multipliers of the lower and upper variable bounds (zeros where unbounded)
    zu: np.ndarray

    @property
    def converged(self) -> bool:
        return self.info.status in (0, 1)


class _ShootingNLP:
    """The multiple-shooting NLP at one (t, q0, v0), in cyipopt's callback form."""

    def __init__(self, problem: Problem, formulation: ForwardDynamicsFormulation):
        self.problem = problem
        self.f = formulation
        r = problem.robot
        N, nv, nA = formulation.N, r.nv, r.n_actuated
        self.N, self.nv, self.nA = N, nv, nA
        self.nz = nA + 2 * nv
        self.n = N * self.nz
        self.m = N * 2 * nv
        self.act = r.actuated_dofs
        self.dyn = ABADerivativesStack(r.model, N)
        self.Q = np.zeros((N + 1, nv))
        self.V = np.zeros((N + 1, nv))
        self.TAU = np.zeros((N, nv))
        self._key = None
        self.set_state(0.0, np.zeros(nv), np.zeros(nv))
        self._build_structure()
        self.last_inf_pr = math.inf
        self.last_inf_du = math.inf
        self.last_obj = math.nan

    # ------------------------------------------------------------------ layout
    def set_state(self, t, q0, v0):
        self.t = float(t)
        self.q0 = np.array(q0, dtype=float)
        self.v0 = np.array(v0, dtype=float)
        self.dtau, self.ti, self.srefs, self.trefs = self.f.references(self.t)
        self._key = None

    def split(self, x):
        """Views (u (N, nA), q (N, nv), v (N, nv)) of x: u_i, q_{i+1}, v_{i+1}."""
        X = x.reshape(self.N, self.nz)
        nA, nv = self.nA, self.nv
        return X[:, :nA], X[:, nA:nA + nv], X[:, nA + nv:]

    def pack(self, u, q, v):
        x = np.empty((self.N, self.nz))
        nA, nv = self.nA, self.nv
        x[:, :nA], x[:, nA:nA + nv], x[:, nA + nv:] = u, q, v
        return x.reshape(-1)

    def _build_structure(self):
        N, nv, nA, nz = self.N, self.nv, self.nA, self.nz
        rows, cols = [], []
        e = np.arange(nv)
        i_all = np.arange(N)
        i_1 = np.arange(1, N)
        rq = lambda i: (2 * nv * i)[:, None]  # noqa: E731  first q-row of stage i
        rv = lambda i: (2 * nv * i + nv)[:, None]  # noqa: E731
        cu = lambda i: (nz * i)[:, None]  # noqa: E731  u_i
        cq = lambda i: (nz * (i - 1) + nA)[:, None]  # noqa: E731  q_i (i >= 1)
        cv = lambda i: (nz * (i - 1) + nA + nv)[:, None]  # noqa: E731  v_i (i >= 1)
        # B1: d(q-row i)/d q_{i+1} = I ; B2: d(v-row i)/d v_{i+1} = I
        rows += [rq(i_all) + e, rv(i_all) + e]
        cols += [cq(i_all + 1) + e, cv(i_all + 1) + e]
        # B3: d(q-row i)/d q_i = -I ; B4: d(q-row i)/d v_i = -dtau I   (i >= 1)
        rows += [rq(i_1) + e, rq(i_1) + e]
        cols += [cq(i_1) + e, cv(i_1) + e]
        # B5: d(v-row i)/d u_i = -dtau Minv[:, act]   (dense nv x nA)
        rr, cc = np.meshgrid(np.arange(nv), np.arange(nA), indexing="ij")
        rows.append((rv(i_all) + rr.reshape(-1)))
        cols.append((cu(i_all) + cc.reshape(-1)))
        # B6: d(v-row i)/d q_i = -dtau A_q ; B7: d(v-row i)/d v_i = -I - dtau A_v   (i >= 1)
        rr, cc = np.meshgrid(np.arange(nv), np.arange(nv), indexing="ij")
        rows += [rv(i_1) + rr.reshape(-1), rv(i_1) + rr.reshape(-1)]
        cols += [cq(i_1) + cc.reshape(-1), cv(i_1) + cc.reshape(-1)]
        self.jac_rows = np.concatenate([r.reshape(-1) for r in rows]).astype(np.int32)
        self.jac_cols = np.concatenate([c.reshape(-1) for c in cols]).astype(np.int32)
        self._nnz_fixed = 2 * N * nv
        self._eye = np.eye(nv)

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, x):
        key = x.tobytes()
        if key == self._key:
            return
        u, q, v = self.split(x)
        Q, V, TAU = self.Q, self.V, self.TAU
        Q[0], V[0] = self.q0, self.v0
        Q[1:], V[1:] = q, v
        TAU[:, self.act] = u
        self.dyn.compute(Q, V, TAU)
        self._key = key

    def _stage_X(self):
        N = self.N
        return {"q": self.Q[:N], "v": self.V[:N], "a": self.dyn.a, "u": self.TAU}

    def objective(self, x):
        self._evaluate(x)
        N = self.N
        X = self._stage_X()
        J = 0.0
        for j, term in enumerate(self.problem.stage_cost):
            J += float(term.value(X[term.variable], self.srefs[j]).sum()) * self.dtau
        XN = {"q": self.Q[N:], "v": self.V[N:]}
        for j, term in enumerate(self.problem.terminal_cost):
            J += float(term.value(XN[term.variable], self.trefs[j]).sum())
        return J

    def gradient(self, x):
        self._evaluate(x)
        N, nv, dtau = self.N, self.nv, self.dtau
        X = self._stage_X()
        g = {k: np.zeros((N, nv)) for k in ("q", "v", "a", "u")}
        for j, term in enumerate(self.problem.stage_cost):
            g[term.variable] += term.gradient(X[term.variable], self.srefs[j])
        dyn = self.dyn
        ga = g["a"][:, None, :]
        # chain rule through a_i = FD(q_i, v_i, tau_i)
        gq = g["q"] + (ga @ dyn.dq)[:, 0]
        gv = g["v"] + (ga @ dyn.dv)[:, 0]
        gu = g["u"] + (ga @ dyn.Minv)[:, 0]
        out_u = dtau * gu[:, self.act]
        out_q = np.zeros((N, nv))
        out_v = np.zeros((N, nv))
        out_q[:N - 1] = dtau * gq[1:]  # q_{k+1} <- stage k+1
        out_v[:N - 1] = dtau * gv[1:]
        XN = {"q": self.Q[N:], "v": self.V[N:]}
        for j, term in enumerate(self.problem.terminal_cost):
            (out_q if term.variable == "q" else out_v)[N - 1] += term.gradient(XN[term.variable], self.trefs[j])[0]
        return self.pack(out_u, out_q, out_v)

    def constraints(self, x):
        self._evaluate(x)
        N, nv, dtau = self.N, self.nv, self.dtau
        Q, V = self.Q, self.V
        c = np.empty((N, 2 * nv))
        c[:, :nv] = Q[1:] - Q[:-1] - dtau * V[:-1]
        c[:, nv:] = V[1:] - V[:-1] - dtau * self.dyn.a
        return c.reshape(-1)

    def jacobianstructure(self):
        return self.jac_rows, self.jac_cols

    def jacobian(self, x):
        self._evaluate(x)
        N, nv, dtau = self.N, self.nv, self.dtau
        dyn = self.dyn
        parts = [np.ones(2 * N * nv), -np.ones((N - 1) * nv), np.full((N - 1) * nv, -dtau),
                 (-dtau * dyn.Minv[:, :, self.act]).reshape(-1),
                 (-dtau * dyn.dq[1:]).reshape(-1),
                 (-(self._eye + dtau * dyn.dv[1:])).reshape(-1)]
        return np.concatenate(parts)

    def intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm, regularization_size,
                     alpha_du, alpha_pr, ls_trials):
        self.last_inf_pr, self.last_inf_du, self.last_obj = float(inf_pr), float(inf_du), float(obj_value)
        self.iterations = int(iter_count)
        return True

    # ------------------------------------------------------------------ guesses
    def rollout_guess(self, u):
        """The states of the single-shooting rollout of the (N, nA) torques u, packed."""
        Q, V, _ = self.f.rollout(np.ascontiguousarray(u), self.dtau, self.q0, self.v0)
        return self.pack(u, Q[1:], V[1:])


class IpoptMPC:
    """NMPC controller: Ipopt on the multiple-shooting FD FHOCP at every sampling time.

    Duck-types the controller interface of :func:`idmpc.closedloop.simulate`:
    ``init(t, q, v)``, ``update(t, q, v) -> u`` (n_v generalized torque, zeros on the
    passive dofs) and ``info`` (:class:`IpoptInfo`) after each update.
    ``solve(t, q, v)`` converges one horizon and returns an :class:`IpoptResult`.

    Bounds: the problem's :class:`~idmpc.problem.TorqueLimits`, :class:`~idmpc.problem.JointPositionLimits`
    and :class:`~idmpc.problem.JointVelocityLimits` become the NLP's variable bounds with the components'
    numbers (:meth:`Limits.of_problem`), so that one Problem states the same NLP to every solver; other
    inequality components raise ``NotImplementedError`` naming them. Without inequalities in the problem,
    the options ``torque_limits``, ``joint_limits`` and ``velocity_limits`` (None, 'urdf' or numbers,
    :meth:`Limits.of`) give the same bounds; both at once is a ``ValueError``.
    """

    name = "ipopt"

    def __init__(self, problem: Problem, settings: IpoptSettings | None = None, sampling_period: float = 1e-3,
                 torque_limits=None, joint_limits=None, velocity_limits=None):
        try:
            import cyipopt
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("IpoptMPC needs cyipopt: pip install cyipopt-wheels") from e
        self._cyipopt = cyipopt
        if not isinstance(problem, Problem):
            raise TypeError("problem must be an idmpc Problem")
        if problem.constraints:
            raise NotImplementedError("IpoptMPC does not support general equality constraints C yet")
        if not (math.isfinite(sampling_period) and sampling_period > 0):
            raise ValueError(f"sampling period must be positive, got {sampling_period}")
        self.problem = problem
        self.settings = settings or IpoptSettings()
        self.sampling_period = float(sampling_period)
        self.robot = problem.robot
        self.formulation = ForwardDynamicsFormulation(problem)  # references, rollout, Lie-group check
        if problem.inequalities:
            given = [n for n, x in (("torque_limits", torque_limits), ("joint_limits", joint_limits),
                                    ("velocity_limits", velocity_limits)) if x is not None]
            if given:
                raise ValueError(f"IpoptMPC: give the limits either by the problem's inequalities or by "
                                 f"{', '.join(given)}, not both (the problem has "
                                 f"{', '.join(g.name for g in problem.inequalities)})")
            self.limits = Limits.of_problem(problem)
        else:
            self.limits = Limits.of(self.robot, torque_limits, joint_limits, velocity_limits)
        self.nlp = _ShootingNLP(problem, self.formulation)
        self._ipopt = self._make_problem()
        self.x: np.ndarray | None = None
        self.lam: np.ndarray | None = None
        self.zl: np.ndarray | None = None
        self.zu: np.ndarray | None = None
        self.u = np.zeros(self.robot.nv)
        self.info: IpoptInfo | None = None
        self.n_updates = 0

    def _ipopt_bounds(self) -> np.ndarray:
        """(lb, ub) (2, n) of the NLP's variables: the limits repeated over the stages."""
        nlp, L = self.nlp, self.limits
        lb = nlp.pack(*(np.broadcast_to(b, (nlp.N, b.size)) for b in (L.torque_lower, L.position_lower, L.velocity_lower)))
        ub = nlp.pack(*(np.broadcast_to(b, (nlp.N, b.size)) for b in (L.torque_upper, L.position_upper, L.velocity_upper)))
        return np.stack([lb, ub])

    def _make_problem(self):
        nlp = self.nlp
        zeros = np.zeros(nlp.m)
        lb, ub = self._ipopt_bounds()
        p = self._cyipopt.Problem(n=nlp.n, m=nlp.m, problem_obj=nlp, lb=lb, ub=ub, cl=zeros, cu=zeros)
        s = self.settings
        p.add_option("tol", float(s.tol))
        p.add_option("hessian_approximation", s.hessian_approximation)
        p.add_option("linear_solver", s.linear_solver)
        p.add_option("print_level", int(s.print_level))
        p.add_option("sb", "yes")
        if s.max_cpu_time is not None:
            p.add_option("max_cpu_time", float(s.max_cpu_time))
        horizon = self.problem.horizon
        p.add_option("obj_scaling_factor", float(s.objective_scale if s.objective_scale is not None
                                                 else horizon.N / horizon.Tf))
        for k, v in s.options.items():
            p.add_option(k, v)
        return p

    # ------------------------------------------------------------------ API
    def solve(self, t: float, q, v, x0: np.ndarray | None = None, lam0: np.ndarray | None = None,
              max_iter: int | None = None, zl0: np.ndarray | None = None,
              zu0: np.ndarray | None = None) -> IpoptResult:
        """Solve the FHOCP at (t, q, v); from ``x0`` (default: the zero-torque rollout).

        ``lam0`` (constraint multipliers) and, with limits, ``zl0``/``zu0`` (bound multipliers) warm-start
        the duals when ``warm_start_multipliers`` is set.
        """
        q, v = self.robot.check_state(q, v)
        nlp, s = self.nlp, self.settings
        nlp.set_state(t, q, v)
        if x0 is None:
            x0 = nlp.rollout_guess(np.zeros((nlp.N, nlp.nA)))
        p = self._ipopt
        p.add_option("max_iter", int(max_iter or s.max_iter))
        warm = lam0 is not None and s.warm_start_multipliers
        p.add_option("warm_start_init_point", "yes" if warm else "no")
        nlp.iterations = 0
        nlp.last_inf_pr = nlp.last_inf_du = math.inf
        start = _time.perf_counter()
        bounds = warm and self.limits.any and zl0 is not None and zu0 is not None
        x, info = p.solve(np.asarray(x0, dtype=float).copy(), lagrange=(lam0 if warm else []),
                          zl=(zl0 if bounds else []), zu=(zu0 if bounds else []))
        elapsed = _time.perf_counter() - start
        obj = float(info["obj_val"])
        inf = IpoptInfo(residual_norm=max(nlp.last_inf_pr, nlp.last_inf_du), gmres_residual=math.nan,
                        iterations=nlp.iterations, status=int(info["status"]),
                        status_msg=info["status_msg"].decode() if isinstance(info["status_msg"], bytes)
                        else str(info["status_msg"]),
                        objective=obj, inf_pr=nlp.last_inf_pr, inf_du=nlp.last_inf_du, solve_time=elapsed)
        u, qs, vs = nlp.split(x)
        N, nv = nlp.N, nlp.nv
        Q = np.vstack([q, qs])
        V = np.vstack([v, vs])
        tau = np.zeros((N, nv))
        tau[:, nlp.act] = u
        nlp._evaluate(x)
        traj = Trajectory(t=nlp.ti.copy(), q=Q, v=V, a=nlp.dyn.a.copy(), u=tau, cost=obj)
        rollout_cost = self.formulation.trajectory(np.ascontiguousarray(u).reshape(-1), t, q, v).cost
        return IpoptResult(trajectory=traj, cost=obj, rollout_cost=rollout_cost, x=x, info=inf,
                           lam=np.asarray(info["mult_g"], dtype=float),
                           zl=np.asarray(info["mult_x_L"], dtype=float), zu=np.asarray(info["mult_x_U"], dtype=float))

    def init(self, t0: float, q0, v0) -> IpoptResult:
        """First solve at (t0, x0) from the zero-torque rollout, with ``init_max_iter``."""
        res = self.solve(t0, q0, v0, max_iter=self.settings.init_max_iter)
        if not res.converged:
            log.warning("Ipopt init: status %d (%s) after %d iterations", res.info.status,
                        res.info.status_msg, res.info.iterations)
        self._accept(res)
        self.n_updates = 0
        return res

    def update(self, t: float, q, v) -> np.ndarray:
        """Solve at the measured (q, v), warm-started; returns the torque S^T u_0."""
        s = self.settings
        x0 = self.x if (s.warm_start and self.x is not None) else None
        duals = s.warm_start and s.warm_start_multipliers and self.x is not None
        res = self.solve(t, q, v, x0=x0, lam0=self.lam if duals else None,
                         zl0=self.zl if duals else None, zu0=self.zu if duals else None)
        if res.info.status not in _USABLE_STATUS or not np.all(np.isfinite(res.x)):
            raise SolverDivergedError(
                f"Ipopt failed at t = {t:.4f} s (update {self.n_updates}): status {res.info.status} "
                f"({res.info.status_msg})", time=t, update=self.n_updates, residual_norm=res.info.residual_norm)
        self._accept(res)
        self.n_updates += 1
        return self.u

    def _accept(self, res: IpoptResult):
        self.x = res.x.copy()
        self.lam, self.zl, self.zu = res.lam.copy(), res.zl.copy(), res.zu.copy()
        self.info = res.info
        self.u = res.trajectory.u[0].copy()

    def control(self, q=None, v=None) -> np.ndarray:
        return self.u.copy()
