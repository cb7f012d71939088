"""Inequality components g(t, q, v, a, u, f) <= 0 of the FHOCP, imposed at every stage i = 0..N-1.

**Sign convention: a component's rows g are feasible when g <= 0** (each row is
"value minus bound", or "bound minus value" for a lower bound); a positive row is
the amount by which that bound is violated.

A component is evaluated batched over K stages, as the equality constraints are
(:mod:`.constraints`): ``calc(t, q, v, a, u, f)`` returns the (K, m) stack of g and
``calc_diff`` its partial Jacobians ``{x: (K, m, n_x) or None}`` for x in
(q, v, a, u, f), ``None`` where g does not depend on x; the q block is in the tangent
space (n_q = nv, the derivative along ``pin.integrate``), f is the problem's stack
of world-aligned contact forces (n_f = ``problem.n_contact``, zero columns without
contacts). The torque u is not a decision variable of the inverse-dynamics
problem but u = ID(q, v, a, f) (19): the stage layer
(:class:`idmpc.stage.StageInequalities`) composes the u block with the Jacobian
of ID that :class:`idmpc.stage.StageModel` computes, so the components here state
only their partial derivatives.

At stage 0, q_0 and v_0 are the measured state: a row that depends on them only
(a joint position or velocity limit) is a fixed number there.

Components: :class:`TorqueLimits`, :class:`JointPositionLimits`,
:class:`JointVelocityLimits`, :class:`FrictionCone`, and for users
:class:`Inequality` (a callable with its Jacobian) and :class:`LinearInequality`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import pinocchio as pin

from .constraints import checked_rhs, linear_rows

__all__ = ["FrictionCone", "Inequality", "InequalityConstraint", "JointPositionLimits", "JointVelocityLimits",
           "LinearInequality", "TorqueLimits"]

VARIABLES = ("q", "v", "a", "u", "f")


def _finite_scalar(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{what} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return x


class InequalityConstraint:
    """Base class of the inequality components g <= 0.

    Subclasses set ``dim`` (rows), ``variables`` (the variables g depends on, a
    subset of (q, v, a, u, f)) and ``kind`` (a label for reports) in :meth:`bind`,
    and implement :meth:`calc` and :meth:`calc_diff`. ``row_names`` names each row.
    """

    dim: int = 0
    name = "inequality"
    kind = "inequality"
    variables: tuple[str, ...] = ()
    #: True when the Jacobian does not depend on the point (a linear g): the stage layer forms it once
    constant_jacobian = False

    def __init__(self):
        self.row_names: list[str] = []
        self._bound = False

    def bind(self, robot, contacts) -> InequalityConstraint:
        """Resolve against ``robot`` and the problem's (bound) ``contacts``; return self."""
        self.nv = robot.nv
        self.nf = sum(c.dim for c in contacts)
        self._bound = True
        return self

    @property
    def sizes(self) -> dict[str, int]:
        """The tangent dimension of each variable: nv for q, v, a, u and n_f for f."""
        return {"q": self.nv, "v": self.nv, "a": self.nv, "u": self.nv, "f": self.nf}

    def contact_rows(self) -> dict[str, np.ndarray]:
        """The rows that belong to one contact, by contact name: rows that are not imposed at a stage where
        that contact is inactive (its force is zero there). Default: none (every row at every stage)."""
        return {}

    def calc(self, t, q, v, a, u, f) -> np.ndarray:
        """g at the K stages, (K, dim)."""
        raise NotImplementedError

    def calc_diff(self, t, q, v, a, u, f) -> dict[str, np.ndarray | None]:
        """The partial Jacobians of g, ``{x: (K, dim, n_x) or None}`` for x in (q, v, a, u, f)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim})"


# ------------------------------------------------------------------------------------------- box limits
class _BoxLimits(InequalityConstraint):
    """``lower_j <= x_j <= upper_j`` on selected entries of one variable; rows only where a bound is finite.

    Rows: ``x_j - upper_j`` for every finite upper bound, then ``lower_j - x_j`` for every
    finite lower bound, in the order of the selected entries.
    """

    variable = "u"
    what = "limit"
    constant_jacobian = True

    def __init__(self, joints, lower, upper, limit, name):
        super().__init__()
        if limit is not None and (lower is not None or upper is not None):
            raise ValueError(f"{name}: give either limit (symmetric, |x| <= limit) or lower/upper, not both")
        self._joints_in = joints
        self._lower_in, self._upper_in, self._limit_in = lower, upper, limit
        self.name = name

    # the model's limits and the candidate entries, per subclass
    def _entries(self, robot) -> tuple[list[int], list[str], list[int]]:
        """(entries of x, their names, the tangent columns of their derivative) for the selected joints."""
        raise NotImplementedError

    def _model_bounds(self, robot) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _given(self, value, n: int, what: str) -> np.ndarray:
        x = np.asarray(value, dtype=float)
        if x.ndim == 0:
            x = np.full(n, float(x))
        if x.shape != (n,):
            raise ValueError(f"{self.name}: {what} must be a number or have shape ({n},) (one per selected "
                             f"degree of freedom), got shape {x.shape}")
        if np.isnan(x).any():
            raise ValueError(f"{self.name}: {what} contains NaN: {x}")
        return x

    def bind(self, robot, contacts):
        super().bind(robot, contacts)
        entries, names, cols = self._entries(robot)
        n = len(entries)
        lo_m, up_m = self._model_bounds(robot)
        lo, up = lo_m[entries], up_m[entries]
        if self._limit_in is not None:
            lim = self._given(self._limit_in, n, "limit")
            if np.any(lim <= 0):
                raise ValueError(f"{self.name}: limit must be positive, got {lim}")
            lo, up = -lim, lim
        else:
            if self._lower_in is not None:
                lo = self._given(self._lower_in, n, "lower")
            if self._upper_in is not None:
                up = self._given(self._upper_in, n, "upper")
        bad = lo >= up  # an equal pair leaves no interior (fix a value by an equality constraint instead)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{self.name}: the lower limit must be below the upper, not at {names[j]} "
                             f"({lo[j]} >= {up[j]})")
        iu, il = np.flatnonzero(np.isfinite(up)), np.flatnonzero(np.isfinite(lo))
        if iu.size + il.size == 0:
            raise ValueError(self._no_limits_message(robot))
        ent = np.asarray(entries, dtype=int)
        self.entries = ent
        self.lower, self.upper = lo, up
        self._iu, self._il = ent[iu], ent[il]
        self._bu, self._bl = up[iu], lo[il]
        self.dim = iu.size + il.size
        self.row_names = [f"{names[k]} upper" for k in iu] + [f"{names[k]} lower" for k in il]
        J = np.zeros((self.dim, robot.nv))
        J[np.arange(iu.size), np.asarray(cols, dtype=int)[iu]] = 1.0
        J[iu.size + np.arange(il.size), np.asarray(cols, dtype=int)[il]] = -1.0
        self._J = J
        self.variables = (self.variable,)
        return self

    def _no_limits_message(self, robot) -> str:
        return f"{self.name}: no finite {self.what} on the selected joints"

    def calc(self, t, q, v, a, u, f):
        x = {"q": q, "v": v, "u": u}[self.variable]
        return np.concatenate([x[:, self._iu] - self._bu, self._bl - x[:, self._il]], axis=1)

    def calc_diff(self, t, q, v, a, u, f):
        K = len(a)
        out = dict.fromkeys(VARIABLES)
        out[self.variable] = np.broadcast_to(self._J, (K,) + self._J.shape)
        return out


def _joint_dofs(robot, jids) -> tuple[list[int], list[str]]:
    dofs, names = [], []
    for jid in jids:
        j = robot.model.joints[jid]
        name = robot.model.names[jid]
        for k in range(j.nv):
            dofs.append(j.idx_v + k)
            names.append(name if j.nv == 1 else f"{name}[{k}]")
    return dofs, names


class TorqueLimits(_BoxLimits):
    """``lower <= u_j <= upper`` on the torques of actuated joints, u = ID(q, v, a, f) (19).

    ``joints``: names or 0-based indices of actuated joints (default: all of them).
    The limits default to the model's (the URDF's ``<limit effort>``,
    :attr:`idmpc.robot.Robot.effort_limit`, symmetric); ``limit`` gives symmetric
    ones (|u_j| <= limit, a number or one per selected dof), ``lower``/``upper``
    one side or both (the side not given stays the model's). Only finite bounds
    get rows. A robot without effort limits needs ``limit`` or ``lower``/``upper``.
    The derivative in (q, v, a, f) is that of ID, composed in the stage layer.
    """

    variable = "u"
    what = "torque limit"
    kind = "torque"

    def __init__(self, joints: Iterable[int | str] | None = None, limit=None, lower=None, upper=None,
                 name: str = "torque_limits"):
        super().__init__(joints, lower, upper, limit, name)

    def _entries(self, robot):
        if self._joints_in is None:
            dofs, names = _joint_dofs(robot, [j for j in range(1, robot.model.njoints)
                                              if j not in set(robot.passive_joints)])
            return dofs, names, dofs
        jids = robot._resolve_joints(self._joints_in)
        passive = set(robot.passive_joints)
        for jid in jids:
            if jid in passive:
                raise ValueError(f"{self.name}: joint {robot.model.names[jid]!r} is passive (its torque is zero by "
                                 "the passive-torque constraint); torque limits are on actuated joints")
        dofs, names = _joint_dofs(robot, jids)
        return dofs, names, dofs

    def _model_bounds(self, robot):
        lim = robot.effort_limit
        return -lim, lim

    def _no_limits_message(self, robot):
        if self._limit_in is None and self._lower_in is None and self._upper_in is None:
            return (f"{self.name}: robot {robot.name!r} has no effort limits (the URDF's <limit effort>) on the "
                    "selected joints; give limit= (or lower=/upper=)")
        return super()._no_limits_message(robot)


class JointVelocityLimits(_BoxLimits):
    """``lower <= v_j <= upper`` on joint velocities (tangent dofs, passive joints included).

    ``joints``: names or 0-based indices (default: every joint but a floating base,
    which can be named to bound its 6 velocities). Defaults: the model's symmetric limits (the URDF's
    ``<limit velocity>``, :attr:`idmpc.robot.Robot.velocity_limit`); ``limit`` /
    ``lower`` / ``upper`` as in :class:`TorqueLimits`. Only finite bounds get rows.
    """

    variable = "v"
    what = "velocity limit"
    kind = "velocity"

    def __init__(self, joints: Iterable[int | str] | None = None, limit=None, lower=None, upper=None,
                 name: str = "velocity_limits"):
        super().__init__(joints, lower, upper, limit, name)

    def _entries(self, robot):
        if self._joints_in is None:
            jids = list(range(2 if robot.floating_base else 1, robot.model.njoints))
        else:
            jids = robot._resolve_joints(self._joints_in)
        dofs, names = _joint_dofs(robot, jids)
        return dofs, names, dofs

    def _model_bounds(self, robot):
        lim = robot.velocity_limit
        return -lim, lim


class JointPositionLimits(_BoxLimits):
    """``lower <= q_j <= upper`` on the coordinates of one-coordinate joints (revolute, prismatic).

    ``joints``: names or 0-based indices of joints with one configuration coordinate
    (nq = nv = 1, where the coordinate moves with its tangent dof: ``q ⊕ dq = q + dq``);
    default: all such joints. Defaults: the model's ``lowerPositionLimit`` /
    ``upperPositionLimit`` (the URDF's ``<limit lower upper>``,
    :attr:`idmpc.robot.Robot.position_limits`); ``lower`` / ``upper`` override one side
    or both. Only finite bounds get rows.
    """

    variable = "q"
    what = "position limit"
    kind = "position"

    def __init__(self, joints: Iterable[int | str] | None = None, lower=None, upper=None,
                 name: str = "position_limits"):
        super().__init__(joints, lower, upper, None, name)

    def _entries(self, robot):
        m = robot.model
        if self._joints_in is None:
            jids = [j for j in range(1, m.njoints) if m.joints[j].nq == 1 and m.joints[j].nv == 1]
        else:
            jids = robot._resolve_joints(self._joints_in)
            for jid in jids:
                j = m.joints[jid]
                if not (j.nq == 1 and j.nv == 1):
                    raise ValueError(f"{self.name}: joint {m.names[jid]!r} has nq = {j.nq}, nv = {j.nv}; position "
                                     "limits are on one-coordinate joints (revolute, prismatic) only")
        return ([m.joints[j].idx_q for j in jids], [m.names[j] for j in jids], [m.joints[j].idx_v for j in jids])

    def _model_bounds(self, robot):
        return robot.position_limits


# ------------------------------------------------------------------------------------------- friction cone
class FrictionCone(InequalityConstraint):
    """Coulomb friction at point contacts: a minimum normal force and the friction cone.

    With f_c the world-aligned force on the robot at contact c, n the unit ground
    normal (default world z) and f_t = T^T f_c its tangential part (T = [t1, t2] an
    orthonormal basis of the ground plane), the rows per contact are

    * the minimum normal force: ``f_min - n·f_c <= 0``;
    * ``cone="pyramid"`` (the default): the linearised cone, a pyramid of ``facets``
      facets (default 4) *inscribed* in the exact cone,
      ``d_k·f_t - mu cos(pi / facets) n·f_c <= 0`` with d_k = (cos theta_k, sin theta_k),
      theta_k = 2 pi k / facets: every force it admits is inside the exact cone (with 4
      facets, |f_t1|, |f_t2| <= mu n·f_c / sqrt(2));
    * ``cone="exact"``: the second-order cone, one row ``||f_t|| - mu n·f_c <= 0``
      (mu f_n - ||f_t|| >= 0). Its derivative is ``f_t / ||f_t||`` in the tangential
      components, undefined at f_t = 0, where the subgradient 0 is returned.

    The pyramid's cross-section is (facets / 2 pi) sin(2 pi / facets) of the cone's:
    64 % with 4 facets, 90 % with 8.

    Why the pyramid is the default: its rows are linear in f (a constant Jacobian, no
    curvature for the interior-point method to neglect), and it is conservative; the
    exact cone admits the forces the pyramid cuts off (up to 1 - cos(pi / facets) of mu,
    29 % with 4 facets) at the price of a nonlinear row with a kink at f_t = 0. Which one
    serves the controller better is to be measured with both available.

    ``mu``: the friction coefficient, a positive number or one per selected contact.
    ``contacts``: names of point contacts of the problem (default: all its point
    contacts). ``min_normal_force``: f_min >= 0 (default 0). ``normal``: the unit
    ground normal in world axes.
    """

    kind = "friction"

    def __init__(self, mu, contacts: Sequence[str] | str | None = None, cone: str = "pyramid", facets: int = 4,
                 min_normal_force: float = 0.0, normal=(0.0, 0.0, 1.0), name: str = "friction_cone"):
        super().__init__()
        self.name = name
        try:
            mu_arr = np.asarray(mu, dtype=float) if not isinstance(mu, bool) else np.asarray(np.nan)
        except (TypeError, ValueError):
            mu_arr = np.asarray(np.nan)
        if mu_arr.ndim > 1 or not np.all(np.isfinite(mu_arr)) or np.any(mu_arr <= 0):
            raise ValueError(f"{name}: mu must be a positive finite number (or one per contact), got {mu!r}")
        self._mu_in = mu_arr
        if cone not in ("pyramid", "exact"):
            raise ValueError(f"{name}: cone must be 'pyramid' or 'exact', got {cone!r}")
        self.cone = cone
        if isinstance(facets, bool) or not isinstance(facets, (int, np.integer)) or facets < 3:
            raise ValueError(f"{name}: a pyramid needs an integer number of facets >= 3, got {facets!r}")
        self.facets = int(facets)
        self.min_normal_force = _finite_scalar(min_normal_force, f"{name}: min_normal_force")
        if self.min_normal_force < 0:
            raise ValueError(f"{name}: min_normal_force must be >= 0, got {min_normal_force!r}")
        nrm = np.asarray(normal, dtype=float)
        if nrm.shape != (3,) or not np.all(np.isfinite(nrm)) or np.linalg.norm(nrm) < 1e-12:
            raise ValueError(f"{name}: normal must be a nonzero finite 3-vector, got {normal!r}")
        self.normal = nrm / np.linalg.norm(nrm)
        # an orthonormal basis of the plane: t1 along the world axis least aligned with n
        e = np.eye(3)[int(np.argmin(np.abs(self.normal)))]
        t1 = e - (e @ self.normal) * self.normal
        t1 /= np.linalg.norm(t1)
        self.tangents = np.stack([t1, np.cross(self.normal, t1)], axis=1)  # (3, 2)
        if contacts is not None and isinstance(contacts, str):
            contacts = [contacts]
        self._contacts_in = None if contacts is None else list(contacts)
        self.variables = ("f",)

    def bind(self, robot, contacts):
        super().bind(robot, contacts)
        by_name = {c.name: c for c in contacts}
        offsets, o = {}, 0
        for c in contacts:
            offsets[c.name] = o
            o += c.dim
        if self._contacts_in is None:
            chosen = [c for c in contacts if c.kind == "point"]
            if not chosen:
                raise ValueError(f"{self.name}: the problem has no point contacts"
                                 + (" (surface contacts are not supported)" if contacts else ""))
        else:
            if not self._contacts_in:
                raise ValueError(f"{self.name}: contacts is empty")
            chosen = []
            for nm in self._contacts_in:
                if nm not in by_name:
                    known = ", ".join(by_name) or "none"
                    raise ValueError(f"{self.name}: unknown contact {nm!r}; contacts of the problem: {known}")
                c = by_name[nm]
                if c.kind != "point":
                    raise ValueError(f"{self.name}: contact {nm!r} is a {c.kind} contact; friction cones are on point "
                                     "contacts only")
                if c in chosen:
                    raise ValueError(f"{self.name}: contact {nm!r} is listed twice")
                chosen.append(c)
        nc = len(chosen)
        mu = self._mu_in
        if mu.ndim == 0:
            mu = np.full(nc, float(mu))
        if mu.shape != (nc,):
            raise ValueError(f"{self.name}: mu must be a number or have shape ({nc},) (one per contact), got shape "
                             f"{mu.shape}")
        self.mu = mu
        self.contact_names = [c.name for c in chosen]
        self.offsets = np.array([offsets[c.name] for c in chosen], dtype=int)
        rows_per = 1 + (self.facets if self.cone == "pyramid" else 1)
        self.dim = nc * rows_per
        self.row_names = []
        # the linear rows (all rows of the pyramid; the minimum normal force of the exact cone): g = f A^T + b
        n, T = self.normal, self.tangents
        th = 2 * np.pi * np.arange(self.facets) / self.facets
        D = np.stack([np.cos(th), np.sin(th)], axis=1) @ T.T  # (facets, 3): d_k in world axes
        A = np.zeros((self.dim, self.nf))
        b = np.zeros(self.dim)
        for c in range(nc):
            r, cols = c * rows_per, slice(self.offsets[c], self.offsets[c] + 3)
            A[r, cols] = -n
            b[r] = self.min_normal_force
            self.row_names.append(f"{self.contact_names[c]} normal force")
            if self.cone == "pyramid":
                A[r + 1:r + 1 + self.facets, cols] = D - mu[c] * math.cos(math.pi / self.facets) * n
                self.row_names += [f"{self.contact_names[c]} facet {k}" for k in range(self.facets)]
            else:
                self.row_names.append(f"{self.contact_names[c]} cone")
        self._A, self._b = A, b
        self._rows_per = rows_per
        self.constant_jacobian = self.cone == "pyramid"
        return self

    def contact_rows(self) -> dict[str, np.ndarray]:
        """Each selected contact's rows (its minimum normal force and cone rows)."""
        rp = self._rows_per
        return {name: np.arange(c * rp, (c + 1) * rp) for c, name in enumerate(self.contact_names)}

    def _forces(self, f):
        """The selected contacts' forces, (K nc, 3), stage-major (a view when they are consecutive in f)."""
        o, nc = self.offsets, len(self.offsets)
        if np.array_equal(o, o[0] + 3 * np.arange(nc)):
            return f[:, o[0]:o[0] + 3 * nc].reshape(-1, 3)
        return f[:, o[:, None] + np.arange(3)[None]].reshape(-1, 3)

    def calc(self, t, q, v, a, u, f):
        if self.cone == "pyramid":
            return f @ self._A.T + self._b
        g = f @ self._A.T + self._b  # the minimum normal force rows; the cone rows are overwritten
        ft, nt = self._tangential(f)
        fn = self._forces(f) @ self.normal  # (K nc,)
        g[:, 1::2] = (nt - self._mu_rows(len(f)) * fn).reshape(len(f), -1)
        return g

    def _tangential(self, f):
        """(f_t (K nc, 2), |f_t| (K nc,)) of the selected contacts, stage-major."""
        ft = self._forces(f) @ self.tangents
        return ft, np.hypot(ft[:, 0], ft[:, 1])

    def _mu_rows(self, K):
        return np.tile(self.mu, K)

    def calc_diff(self, t, q, v, a, u, f):
        K = len(f)
        out = dict.fromkeys(VARIABLES)
        if self.cone == "pyramid":
            out["f"] = np.broadcast_to(self._A, (K,) + self._A.shape)
            return out
        J = np.repeat(self._A[None], K, axis=0)
        ft, nt = self._tangential(f)
        unit = ft / np.where(nt > 0, nt, 1.0)[:, None]  # f_t / |f_t|, and the subgradient 0 at f_t = 0
        grad = unit @ self.tangents.T - self._mu_rows(K)[:, None] * self.normal  # (K nc, 3)
        nc = len(self.offsets)
        J[:, (2 * np.arange(nc) + 1)[:, None], self.offsets[:, None] + np.arange(3)] = grad.reshape(K, nc, 3)
        out["f"] = J
        return out


# ------------------------------------------------------------------------------------------- user components
class LinearInequality(InequalityConstraint):
    """``g = Aq q + Av v + Aa a + Au u + Af f - b(t) <= 0``, i.e. A x <= b.

    Each ``A*`` is an (m, n) matrix or ``None`` (n = nv, n_f for ``Af``); ``b`` is an
    (m,) array, a callable ``t -> (m,)`` or ``None`` (zero). A row on q needs a
    vector-space robot (the coordinates are then the tangent space). Through ``Au``
    the torque u = ID(q, v, a, f) enters (the stage layer applies the chain rule).
    """

    kind = "linear"
    constant_jacobian = True

    def __init__(self, Aq=None, Av=None, Aa=None, Au=None, Af=None, b: np.ndarray | Callable | None = None,
                 name: str = "linear_inequality"):
        super().__init__()
        self.name = name
        mats = {"q": Aq, "v": Av, "a": Aa, "u": Au, "f": Af}
        self.A = {}
        for k, m in mats.items():
            if m is None:
                self.A[k] = None
                continue
            x = np.asarray(m, dtype=float)
            if x.ndim == 1:
                x = x[None]
            if x.ndim != 2:
                raise ValueError(f"{name}: A{k} must be a matrix (m, n), got shape {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError(f"{name}: A{k} contains NaN or inf")
            self.A[k] = x
        dims = {m.shape[0] for m in self.A.values() if m is not None}
        if not dims:
            raise ValueError(f"{name}: a linear inequality needs at least one of Aq, Av, Aa, Au, Af")
        if len(dims) != 1:
            raise ValueError(f"{name}: the matrices of a linear inequality must have the same number of rows, "
                             f"got {sorted(dims)}")
        self.dim = dims.pop()
        self.b = b
        self.variables = tuple(k for k in VARIABLES if self.A[k] is not None)
        self.row_names = [f"{name}[{i}]" for i in range(self.dim)]

    def bind(self, robot, contacts):
        super().bind(robot, contacts)
        if self.A["q"] is not None and not robot.is_vector_space:
            raise ValueError(f"{self.name}: a linear inequality on q needs a vector-space robot")
        for k, m in self.A.items():
            if m is not None and m.shape[1] != self.sizes[k]:
                raise ValueError(f"{self.name}: A{k} must have {self.sizes[k]} columns, got {m.shape[1]}")
        self.b = checked_rhs(self.name, self.b, self.dim)
        return self

    def calc(self, t, q, v, a, u, f):
        return linear_rows(self.name, self.A, {"q": q, "v": v, "a": a, "u": u, "f": f}, self.b, t, self.dim)

    def calc_diff(self, t, q, v, a, u, f):
        K = len(a)
        return {k: (None if m is None else np.broadcast_to(m, (K,) + m.shape)) for k, m in self.A.items()}


class Inequality(InequalityConstraint):
    """A user's inequality g(t, q, v, a, u, f) <= 0 with its Jacobian.

    ``fun(t, q, v, a, u, f) -> (m,)`` at one stage (q the configuration, u the torque
    u = ID(q, v, a, f), f the stacked contact forces, an empty array without contacts);
    ``jac(t, q, v, a, u, f) -> {x: (m, n_x)}`` its partial Jacobians for the variables x
    in ``variables`` (a subset of "q", "v", "a", "u", "f"; the q block in the tangent
    space, the derivative along ``pin.integrate``; a missing key is a zero block).
    Marked with :func:`idmpc.problem.vectorized`, both take the K stages' stacks
    ((K,) times, (K, n) arrays) and return (K, m) and {x: (K, m, n_x)}.
    Both are checked at the neutral configuration and zero velocities when the problem
    is built (shapes), and every evaluation is checked for NaN and inf.
    """

    kind = "user"

    def __init__(self, fun: Callable, jac: Callable, variables: Iterable[str], name: str = "inequality"):
        super().__init__()
        if not callable(fun) or not callable(jac):
            raise TypeError(f"{name}: fun and jac must be callables")
        variables = (variables,) if isinstance(variables, str) else tuple(variables)
        bad = [x for x in variables if x not in VARIABLES]
        if bad or not variables:
            raise ValueError(f"{name}: variables must be a nonempty subset of {VARIABLES}, got {variables!r}")
        self.fun, self.jac, self.name = fun, jac, name
        self.variables = tuple(x for x in VARIABLES if x in variables)
        self.vectorized = bool(getattr(fun, "vectorized", False))

    def bind(self, robot, contacts):
        super().bind(robot, contacts)
        if "f" in self.variables and not self.nf:
            raise ValueError(f"{self.name}: depends on f but the problem has no contacts")
        q = pin.neutral(robot.model)[None]
        z = np.zeros((1, robot.nv))
        g = self._fun(np.zeros(1), q, z, z, z, np.zeros((1, self.nf)))
        if g.shape[1] == 0:
            raise ValueError(f"{self.name}: fun returned no rows")
        self.dim = g.shape[1]
        self.row_names = [f"{self.name}[{i}]" for i in range(self.dim)]
        self._jac(np.zeros(1), q, z, z, z, np.zeros((1, self.nf)))
        return self

    def _fun(self, t, q, v, a, u, f) -> np.ndarray:
        K = len(t)
        if self.vectorized:
            g = np.asarray(self.fun(t, q, v, a, u, f), dtype=float)
            if g.ndim != 2 or g.shape[0] != K:
                raise ValueError(f"{self.name}: a vectorized fun must return shape (K, m) for K stages, got "
                                 f"{g.shape} for K = {K}")
        else:
            rows = [np.asarray(self.fun(float(t[i]), q[i], v[i], a[i], u[i], f[i]), dtype=float) for i in range(K)]
            if any(r.ndim != 1 for r in rows):
                raise ValueError(f"{self.name}: fun must return a 1-D array (m,), got shape "
                                 f"{next(r.shape for r in rows if r.ndim != 1)}")
            g = np.array(rows)
        if self._bound and self.dim and g.shape[1] != self.dim:
            raise ValueError(f"{self.name}: fun returned {g.shape[1]} rows, expected {self.dim}")
        if not np.all(np.isfinite(g)):
            raise ValueError(f"{self.name}: fun returned NaN or inf at t = "
                             f"{float(t[~np.isfinite(g).all(axis=1)][0])}")
        return g

    def _jac(self, t, q, v, a, u, f) -> dict[str, np.ndarray | None]:
        K, m = len(t), self.dim
        out = dict.fromkeys(VARIABLES)
        if self.vectorized:
            stages = [self.jac(t, q, v, a, u, f)]
        else:
            stages = [self.jac(float(t[i]), q[i], v[i], a[i], u[i], f[i]) for i in range(K)]
        for J in stages:
            if not isinstance(J, dict):
                raise TypeError(f"{self.name}: jac must return a dict {{variable: Jacobian}}, got "
                                f"{type(J).__name__}")
            extra = set(J) - set(self.variables)
            if extra:
                raise ValueError(f"{self.name}: jac returned blocks for {sorted(extra)}, not in variables "
                                 f"{self.variables}")
        for x in self.variables:
            n = self.sizes[x]
            want = (K, m, n) if self.vectorized else (m, n)
            blocks = []
            for J in stages:
                if J.get(x) is None:
                    blocks.append(None)
                    continue
                b = np.asarray(J[x], dtype=float)
                if b.shape != want:
                    raise ValueError(f"{self.name}: the Jacobian in {x} must have shape {want}, got {b.shape}")
                if not np.all(np.isfinite(b)):
                    raise ValueError(f"{self.name}: the Jacobian in {x} contains NaN or inf")
                blocks.append(b)
            if all(b is None for b in blocks):
                continue
            if self.vectorized:
                out[x] = blocks[0]
            else:
                out[x] = np.array([np.zeros((m, n)) if b is None else b for b in blocks])
        return out

    def calc(self, t, q, v, a, u, f):
        return self._fun(np.atleast_1d(np.asarray(t, dtype=float)), q, v, a, u, f)

    def calc_diff(self, t, q, v, a, u, f):
        return self._jac(np.atleast_1d(np.asarray(t, dtype=float)), q, v, a, u, f)
