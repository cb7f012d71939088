"""The inverse-dynamics formulation of Section 3.1, with contacts.

Decision variables, stage-major: U = (a_i, f_i, eta_i, nu_i, mu_i), i = 0..N-1, with
a_i in R^nv the generalized acceleration, f_i in R^nc the world-aligned contact
forces (:mod:`idmpc.problem.contacts`), eta_i in R^nc the multiplier of Baumgarte's
contact constraint (20), nu_i in R^np the multiplier of the passive-torque
constraint (21) and mu_i in R^m that of C (22). Without contacts nc = 0 and U is
(a_i, nu_i, mu_i) as before.

Given U and the state x = (q_0, v_0), the residual F(U, x, t) is built as the
paper's TPBVP:

* rollout (31)-(32): v_{i+1} = v_i + a_i dtau, q_{i+1} = q_i ⊕ v_i dtau;
* u_i = ID(q_i, v_i, a_i, f_i) (19) by RNEA;
* beta_i = L_u^T + S̄ nu_i + C_u^T mu_i (29; the paper prints S̄ᵀ v_i where the multiplier S̄ nu_i is meant);
* costates lambda (24)-(25) and gamma (26)-(27), backwards, with the contact
  terms Psi_q^T eta_i and Psi_v^T eta_i;
* F = [(28) L_a^T + gamma_{i+1} + M_i beta_i + Psi_a^T eta_i + C_a^T mu_i ;
  (30) L_f^T + ID_f^T beta_i ; (20) Psi_i ; (21) S̄^T u_i ; (22) C_i].

Task-space cost terms (frame position, placement and velocity, centre of mass,
:mod:`idmpc.problem.task_costs`) enter L_q, L_v of stages 1..N-1 and phi_q, phi_v by their
gradient Jᵀ W r (:class:`idmpc.stage.TaskSpaceCosts`), on the numpy path below.

With contacts the residual is, whenever the problem is within its scope (every
non-root joint with one dof, a vector space or one free flyer, no general C,
diagonal costs), the compiled one of :mod:`._id_kernels`: per stage only the
Pinocchio calls, each stage on its own ``Data`` read in place, and all the algebra
below in three numba kernels (checked against the numpy path at construction).
Otherwise, and as the reference (:meth:`InverseDynamicsFormulation._residual_numpy`),
the per-stage Pinocchio work is done by
:class:`idmpc.stage.ContactDynamicsStack` (forward kinematics and RNEA
derivatives with the contact forces; the contact bodies' kinematic derivatives are
rebuilt from RNEA's J and dJ for the whole horizon) and the rest is whole-horizon
numpy; without contacts, by :class:`idmpc.stage.RNEADerivativesStack`.

The per-stage Pinocchio work is one ``computeRNEADerivatives`` call per stage
(or one call on the horizon model, see :mod:`idmpc.stage.dynamics`); everything else
is one numpy operation over the whole horizon. On a vector-space robot the
costate recursions are reverse cumulative sums; on a Lie group (floating base)
they use the Jacobians of delta through ``pin.dDifference``. With one free flyer
as the only Lie-group joint, the base's costate recursion is a reverse cumulative
sum of world wrenches too (:meth:`InverseDynamicsFormulation._free_flyer_lambdas`)
and the coordinate cost's tangent map is batched numpy.
"""

from __future__ import annotations

import logging

import numpy as np
import pinocchio as pin

from ..problem import Problem
from ..stage.constraints import stack_constraints
from ..problem.costs import FusedQuadratic
from ..robot.robot import VECTOR_SPACE_JOINTS
from ..stage import (
    ContactDynamicsStack,
    ContactTargets,
    RNEADerivativesStack,
    StageDisturbance,
    TaskSpaceCosts,
    contact_sets,
)
from ..stage.contact_kinematics import cross
from ._id_kernels import ContactResidualKernels
from ._stack_id import fused_residual
from .base import Formulation, Trajectory

log = logging.getLogger(__name__)

def _quaternion_map() -> np.ndarray:
    """B with R = I + (q q^T).reshape(16) @ B for unit quaternions q = (x, y, z, w) (Eigen's formula)."""
    B = np.zeros((4, 4, 3, 3))
    x, y, z, w = range(4)
    for (i, j), terms in {(0, 0): [(-2, y, y), (-2, z, z)], (1, 1): [(-2, x, x), (-2, z, z)],
                          (2, 2): [(-2, x, x), (-2, y, y)], (0, 1): [(2, x, y), (-2, z, w)],
                          (1, 0): [(2, x, y), (2, z, w)], (0, 2): [(2, x, z), (2, y, w)],
                          (2, 0): [(2, x, z), (-2, y, w)], (1, 2): [(2, y, z), (-2, x, w)],
                          (2, 1): [(2, y, z), (2, x, w)]}.items():
        for c, a, b in terms:
            B[a, b, i, j] += c
    return B.reshape(16, 9)


_QUAT_B = _quaternion_map()


def _quaternion_tangent() -> np.ndarray:
    """T with g^T dq/domega = (g q^T).reshape(16) @ T: the quaternion block of the free flyer's tangent map."""
    T = np.zeros((4, 4, 3))
    x, y, z, w = range(4)
    rows = [[(w, 0.5), (z, -0.5), (y, 0.5)], [(z, 0.5), (w, 0.5), (x, -0.5)],
            [(y, -0.5), (x, 0.5), (w, 0.5)], [(x, -0.5), (y, -0.5), (z, -0.5)]]
    for i, row in enumerate(rows):  # tangent map entry (i, k) = c * q[a]
        for k, (a, c) in enumerate(row):
            T[i, a, k] += c
    return T.reshape(16, 3)


_QUAT_TANGENT = _quaternion_tangent()


def _quat_to_rotation(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (K, 3, 3) of unit quaternions (K, 4) stored (x, y, z, w)."""
    o = quat[:, :, None] * quat[:, None, :]
    R = np.matmul(o.reshape(-1, 16), _QUAT_B).reshape(-1, 3, 3)
    R[:, [0, 1, 2], [0, 1, 2]] += 1.0
    return R


def _revcumsum(x: np.ndarray) -> np.ndarray:
    """out[i] = sum_{k >= i} x[k] along axis 0."""
    return np.cumsum(x[::-1], axis=0)[::-1]


class InverseDynamicsFormulation(Formulation):
    """F(U, x, t) of the inverse-dynamics FHOCP, (20)-(22), (24)-(30)."""

    name = "id"

    def __init__(self, problem: Problem, backend: str = "auto"):
        super().__init__(problem)
        r = self.robot
        N, nv, nq = self.N, r.nv, r.nq
        self.nv, self.nq, self.np_ = nv, nq, r.n_passive
        self.m = problem.n_constraints
        self.contacts = list(getattr(problem, "contacts", []) or [])
        self.nf = nf = int(sum(c.dim for c in self.contacts))
        self.nx = nv + 2 * nf + self.np_ + self.m  # decision variables per stage
        # offsets of f, eta, nu, mu in a stage's block
        self._of, self._oe, self._on = nv, nv + nf, nv + 2 * nf
        self._om = self._on + self.np_
        self.dim = N * self.nx
        self.passive = r.passive_dofs
        self.vector_space = r.is_vector_space
        if nf:
            if backend not in ("auto", "per_stage"):
                raise ValueError(f"with contacts only the 'per_stage' backend is available, got {backend!r}")
            self.cdyn = ContactDynamicsStack(r, self.contacts, N)
            self.dyn = self.cdyn
            k = problem.baumgarte
            self.k_v, self.k_q = float(k.k_v), float(k.k_q)
            # the contact targets of (10), fixed by set_contact_targets or at the first residual
            self.targets = ContactTargets(r, self.contacts)
            self._coef = np.zeros((N, 3, len(self.contacts), 4, 6))
        else:
            self.dyn = RNEADerivativesStack(r.model, N, backend=backend)
        self._data = r.create_data()
        self._disturbance = StageDisturbance(r)  # d of u = ID(q, v, a, f) - d (set_disturbance)
        self._d_rows = self._d_passive = self._Wd = self._static_c_d = None  # set_disturbance's constants
        self._bound_d = False  # d bound in place (bind_disturbance), its constants rewritten at each refresh
        # d on the passive rows (21) of F (zero elsewhere), written in place at each set_disturbance
        self._d_rows_buffer = np.zeros((N, self.nx)) if self.np_ else None
        # Preallocated buffers of the rollout.
        self._Q = np.zeros((N + 1, nq))
        self._V = np.zeros((N + 1, nv))
        # Cost terms: Euclidean ones fused per variable (one gradient call each),
        # Lie-group configuration terms (floating base) evaluated term by term.
        self._fused, self._other = _split_terms(problem.stage_cost, ("q", "v", "a", "u", "f"))
        self._fused_T, self._other_T = _split_terms(problem.terminal_cost, ("q", "v"))
        # task-space terms (frame, centre of mass): their gradients Jᵀ W r in (q, v), per stage in numpy
        self._tasks = TaskSpaceCosts.build(r, problem.stage_cost.tasks)
        self._tasks_T = TaskSpaceCosts.build(r, problem.terminal_cost.tasks)
        p = self.passive
        contiguous = p.size > 0 and np.array_equal(p, np.arange(p[0], p[0] + p.size))
        self._psel = slice(int(p[0]), int(p[0]) + p.size) if contiguous else p
        self._lam = np.zeros((N, nv))
        # tangent dofs of the Lie-group joints (free flyer, spherical, ...) and of the vector-space ones
        lie = [k for j in r.model.joints[1:] if j.shortname() not in VECTOR_SPACE_JOINTS
               for k in range(j.idx_v, j.idx_v + j.nv)]
        self._lie_dofs = np.array(lie, dtype=int)
        self._vec_dofs = np.array([k for k in range(nv) if k not in set(lie)], dtype=int)
        # one free flyer as the only Lie-group joint: (its dof slice, its configuration slice)
        lie_joints = [j for j in r.model.joints[1:] if j.shortname() not in VECTOR_SPACE_JOINTS]
        self._ff = None
        if len(lie_joints) == 1 and lie_joints[0].shortname() == "JointModelFreeFlyer":
            j = lie_joints[0]
            self._ff = (slice(j.idx_v, j.idx_v + 6), slice(j.idx_q, j.idx_q + 7))
            # configuration index of each vector-space dof (nq = nv on those joints)
            cfg = {k: jj.idx_q + (k - jj.idx_v) for jj in r.model.joints[1:] if jj.shortname() in VECTOR_SPACE_JOINTS
                   for k in range(jj.idx_v, jj.idx_v + jj.nv)}
            self._vec_cfg = np.array([cfg[k] for k in self._vec_dofs], dtype=int)
        # Fast path (vector-space robot, Euclidean costs, no general constraint):
        # closed-form rollout and costate sums as products with triangular matrices.
        self.fast = (self.vector_space and not problem.constraints and not self._other and not self._other_T
                     and not nf and not problem.has_task_costs)
        if self.fast:
            self._R = np.zeros((N + 2, nv))  # [a_0..a_{N-1}; v_0; q_0]
            self._XV = np.zeros((2 * (N + 1), nv))  # [v_0..v_N; q_0..q_N]
            self._G = np.zeros((N, nv))
            self._G3 = self._G[:N - 1, None, :]
            self._G2 = np.zeros((N, nv))
            self._G23 = self._G2[:N - 1, None, :]
            self._Bnu = np.zeros((self.nx, nv))  # beta += U_stage @ _Bnu adds S̄ nu_i
            self._Bnu[nv + np.arange(self.np_), self.passive] = 1.0
            self._Ba = np.zeros((self.nx, nv))
            self._Ba[np.arange(nv), np.arange(nv)] = 1.0
            self._Mb = np.zeros((N, 1, nv))
        self._init_time_data()
        # With contacts: the compiled path (Pinocchio per stage on its own Data, numba for the rest,
        # formulation/_id_kernels.py) when the problem is within it, checked once against the numpy path.
        self._kern = None
        if nf:
            self._kvq = np.array([self.k_v, self.k_q])
            self._kern = ContactResidualKernels.build(self)
            if self._kern is not None:
                self._check_kernels()

    # ------------------------------------------------------------------ pieces
    def unpack(self, U: np.ndarray):
        """Views (a, nu, mu) of U, shapes (N, nv), (N, np), (N, m) (see :meth:`unpack_all` with contacts)."""
        a, f, eta, nu, mu = self.unpack_all(U)
        return a, nu, mu

    def unpack_all(self, U: np.ndarray):
        """Views (a, f, eta, nu, mu) of U, shapes (N, nv), (N, nc), (N, nc), (N, np), (N, m)."""
        Us = U.reshape(self.N, self.nx)
        nv, of, oe, on, om = self.nv, self._of, self._oe, self._on, self._om
        return Us[:, :nv], Us[:, of:oe], Us[:, oe:on], Us[:, on:om], Us[:, om:]

    # ------------------------------------------------------------------ contacts
    def set_contact_targets(self, q: np.ndarray | None = None) -> None:
        """Fix the contact targets: the user's, else the contact points (placements) at ``q``.

        Called automatically by the first residual evaluation (C/GMRES's first
        ``init``) with the initial measured configuration; call it again, or
        :meth:`reset_contact_targets`, to re-anchor the contacts.
        """
        if not self.nf:
            raise ValueError("the problem has no contacts")
        self.targets.fix(q)
        log.info("contact targets fixed: %s",
                 {c.name: p_.round(5).tolist() for c, p_ in zip(self.contacts, self.targets.p_ref)})

    def set_contact_sets(self, active) -> None:
        """Per-stage contact sets (as :meth:`~idmpc.solver.newton.NewtonRiccati.set_contact_sets`): only every
        contact at every stage (``active`` None or all true) is accepted. The continuation of C/GMRES needs
        an unknown U of one size over the horizon, and the contacts fix the size of each stage's block:
        any other set raises ``ValueError`` naming the limitation and the solver that takes them."""
        table = contact_sets(self.contacts, self.N, active)
        if not table.all():
            stages = np.flatnonzero(~table.all(axis=1))
            raise ValueError(
                f"InverseDynamicsFormulation (C/GMRES) keeps one contact set, every contact at every stage (its "
                f"continuation needs a fixed-size U); stages {stages.tolist()} drop contacts: use NewtonRiccati "
                "for per-stage contact sets, or a Problem with only the contacts wanted")

    def reset_contact_targets(self) -> None:
        """Forget the contact targets: the next residual fixes them from its initial state."""
        if self.nf:
            self.targets.reset()

    @property
    def contact_targets(self):
        """(p_ref (nc, 3), R_ref (n_surface, 3, 3) or None), or None before they are fixed."""
        return None if not self.nf or not self.targets.fixed else (self.targets.p_ref, self.targets.R_ref)

    def contact_error(self, q: np.ndarray) -> np.ndarray:
        """The original contact constraint psi(q) (10) at a configuration: (nc,) stacked, world-aligned."""
        if not self.nf:
            raise ValueError("the contact targets are not fixed yet")
        return self.targets.error(q)

    # ------------------------------------------------------------------ disturbance
    @property
    def disturbance(self) -> np.ndarray | None:
        """d of u = ID - d (:class:`idmpc.stage.StageDisturbance`), None when there is none."""
        return self._disturbance.value

    def set_disturbance(self, d: np.ndarray | None) -> None:
        """Model a constant generalized force ``d`` (nv,) acting on the robot besides its motors (None: none).

        The stage torque becomes u_i = ID(q_i, v_i, a_i, f_i) - d (:class:`idmpc.stage.StageDisturbance`,
        the Newton solver's too): the passive rows (21) are S̄ᵀ(ID - d) = 0, so the horizon predicts the
        disturbance on the passive joints too, and the actuated torques compensate it. d is constant over
        the horizon, so no derivative changes; it enters the residual through the torque cost, whose
        gradient W_u (ID - d) - c_u is the gradient at ID with the offset c_u + W_u d, through the passive
        rows and the constraints C(q, v, a, u), and the controls (33) and ẋ (:meth:`state_derivative`)
        see it too.
        """
        self._disturbance.set(d)
        self._bound_d = False
        self._disturbance_constants()

    def bind_disturbance(self, d: np.ndarray) -> None:
        """As :meth:`set_disturbance`, with d read in place from the caller's float64 (nv,) array (an
        observer's estimate, which its owner keeps finite) at each :meth:`refresh_disturbance`, which
        C/GMRES calls at the start of every update and solve: the per-update constants are rewritten in
        their arrays, with no check and no new object."""
        self._disturbance.bind(d)
        self._bound_d = True
        self._disturbance_constants()

    def refresh_disturbance(self) -> None:
        """Read a bound d (:meth:`bind_disturbance`) into the residual's constants; nothing without one."""
        if self._bound_d:
            self._disturbance_constants(in_place=True)

    def _disturbance_constants(self, in_place: bool = False) -> None:
        """The residual's per-update constants of d: d on the passive joints (the rows (21) S̄ᵀ(ID - d): the
        numpy paths and the fused kernel subtract it where they write those rows, the compiled contact
        residual by one vector subtraction), the torque cost's offset W_u d and, with time-invariant
        references, the offsets dict itself (one object whose arrays follow d, so the compiled residual's
        offset tables are built once, not once per call). Their arrays are allocated for a new d, and
        rewritten ``in_place`` for a bound d's new value."""
        d = self._disturbance.value
        if not in_place:
            self._ref_cache.clear()  # the torque cost's offsets of time_data
            self._d_rows = self._d_passive = self._Wd = self._static_c_d = None
            if d is None:
                return
            if self.np_:
                self._d_passive = np.empty(self.np_)
                if self._kern is not None:
                    self._d_rows = self._d_rows_buffer.reshape(-1)
            if "u" in self._fused:
                self._Wd = np.empty(self.nv)
                if not self._time_varying:
                    cu = self._static_c.get("u")
                    self._static_c_d = {**self._static_c,
                                        "u": np.empty(self.nv if cu is None else np.broadcast(cu, self._Wd).shape)}
        elif self._time_varying or self._kern is not None:
            self._ref_cache.clear()  # offsets of the references' times, built with the previous d
        if self._d_passive is not None:
            np.take(d, self.passive, out=self._d_passive)
            if self._d_rows is not None:
                self._d_rows_buffer[:, self._on:self._om] = self._d_passive
        if self._Wd is not None:
            np.dot(d, self._fused["u"].W, out=self._Wd)
            if self._static_c_d is not None:
                cu, u_off = self._static_c.get("u"), self._static_c_d["u"]
                if cu is None:
                    np.copyto(u_off, self._Wd)
                else:
                    np.add(cu, self._Wd, out=u_off)
                fused = self.__dict__.get("_fused_id")
                if fused:  # its cached offset tables of this dict
                    fused.refresh_offsets(self._static_c_d)

    def _offset_torque_cost(self, c: dict) -> dict:
        """The fused offsets with the torque cost's c_u + W_u d: W_u (ID - d) - c_u = W_u ID - (c_u + W_u d)."""
        cu = c.get("u")
        return {**c, "u": self._Wd if cu is None else cu + self._Wd}

    def state_derivative(self, U, q, v, tau):
        """FD(q, v, tau + d, f_0): with contacts, the planned contact forces f_0 act as external forces.

        Without them a standing robot's ẋ would be free fall, and through the
        k_v psi_v rows of (20) the continuation would see |F| ~ k_v g at every update.
        """
        tau = self._disturbance.acting_force(tau)
        if not self.nf:
            return super().state_derivative(U, q, v, tau)
        fext = self._fext(q, U[self.nv:self.nv + self.nf])
        return pin.aba(self.robot.model, self._data, q, v, tau, fext)

    def _fext(self, q, f) -> pin.StdVec_Force:
        """Joint-local external forces of world-aligned contact forces f at configuration q."""
        cd = self.cdyn
        data = self._data
        pin.forwardKinematics(self.robot.model, data, q)
        R = np.array([data.oMi[j].rotation for j in cd.joints])[None]
        phi = cd.local_forces(R, np.asarray(f, dtype=float)[None])[0]
        fext = pin.StdVec_Force()
        for _ in range(self.robot.model.njoints):
            fext.append(pin.Force.Zero())
        for k, j in enumerate(cd.joints):
            fext[j] = pin.Force(phi[k])
        return fext

    def _contact_products(self, beta, fw, eta):
        """(Psi_q^T eta + ID_q,f^T beta, Psi_v^T eta, Psi_a^T eta) (N, nv) each, ID_f^T beta and Psi (N, nc).

        ``ID_q,f`` is the world-aligned-force correction of Pinocchio's dID/dq:
        beta^T (-J_p^T [f]x J_ang - J_ang^T [tau]x J_ang).
        """
        cd = self.cdyn
        N = self.N
        k_v, k_q = self.k_v, self.k_q
        p, w, aw, vp = cd.p, cd.w, cd.aw, cd.vp
        lr = cd.lin_rows
        el = eta[:, lr]  # (N, nc, 3)
        fl = fw[:, lr]
        Jpb, Jab = cd.point_jacobian_times(beta)

        z = cross(el, w)
        vxe = cross(vp, el)
        # the three distinct "L(y) = (y, p x y)" of the coefficients, their p x y in one call
        Y = np.empty((N, self.cdyn.nc, 3, 3))
        Y[:, :, 0] = el
        np.add(z, k_v * el, out=Y[:, :, 1])
        np.add(cross(el, aw) + cross(z, w), k_v * z + k_q * el, out=Y[:, :, 2])
        pY = cross(p[:, :, None], Y)
        C = self._coef
        VQ, AQ, AV, JJ = 0, 1, 2, 3
        C[:, 0, :, AQ, :3] = el
        C[:, 0, :, AQ, 3:] = pY[:, :, 0]
        C[:, 0, :, VQ, :3] = Y[:, :, 1]
        np.add(pY[:, :, 1], vxe, out=C[:, 0, :, VQ, 3:])
        C[:, 0, :, JJ, :3] = Y[:, :, 2]
        np.add(pY[:, :, 2], cross(fl, Jpb), out=C[:, 0, :, JJ, 3:])  # + world-aligned force correction of dID/dq
        C[:, 1, :, AV] = C[:, 0, :, AQ]
        C[:, 1, :, JJ] = C[:, 0, :, VQ]  # L(el x w + k_v el) + (0, v_p x el)
        C[:, 2, :, JJ] = C[:, 0, :, AQ]
        Ff = np.empty((N, self.nf))
        Ff[:, lr] = -Jpb
        psi, rot = cd.baumgarte(self.targets.p_ref, self.targets.R_ref, k_v, k_q)
        if cd.any_surface:
            s, ar = cd.surface, cd.ang_rows
            er, tw = eta[:, ar], fw[:, ar]
            D = rot[1]
            C[:, 0, s, AQ, 3:] += er
            C[:, 0, s, VQ, 3:] += k_v * er
            C[:, 0, s, JJ, 3:] += k_q * np.einsum("ncji,ncj->nci", D, er) + cross(tw, Jab[:, s])
            C[:, 1, s, AV, 3:] += er
            C[:, 1, s, JJ, 3:] += k_v * er
            C[:, 2, s, JJ, 3:] += er
            Ff[:, ar] = -Jab[:, s]
        prods = cd.products(C)
        return prods[:, 0], prods[:, 1], prods[:, 2], Ff, psi

    def rollout(self, a: np.ndarray, dtau: float, q0: np.ndarray, v0: np.ndarray):
        """States (N+1, nq), (N+1, nv) from (31)-(32). Returns internal buffers."""
        Q, V = self._Q, self._V
        V[0] = v0
        np.multiply(a, dtau, out=V[1:])
        np.cumsum(V, axis=0, out=V)
        if self.vector_space:
            Q[0] = q0
            np.multiply(V[:-1], dtau, out=Q[1:])
            np.cumsum(Q, axis=0, out=Q)
        else:
            m = self.robot.model
            Q[0] = q0
            Vd = V[:-1] * dtau
            integrate = pin.integrate
            for i in range(self.N):
                Q[i + 1] = integrate(m, Q[i], Vd[i])
        return Q, V

    def time_data(self, t):
        """Per-time constants, cached: dtau, stage times, references, fused offsets, fast-path matrices.

        With time-invariant references only dtau changes with t, and the
        matrices of the fast path are affine in dtau and dtau²: a cache miss
        (every update starts with two new times) costs a few small operations.
        """
        hit = self._ref_cache.get(("id", t))
        if hit is not None:
            return hit
        N = self.N
        if self._time_varying:
            dtau, ti, srefs, trefs = self.references(t)
            c = {k: f.offset(ti[:N]) for k, f in self._fused.items()}
            cT = {k: f.offset(ti[N:]) for k, f in self._fused_T.items()}
            cT = {k: (None if x is None else (x[0] if x.ndim == 2 else x)) for k, x in cT.items()}
        else:
            dtau = self.problem.horizon.length(t) / N
            ti = t + dtau * self._arange
            srefs, trefs, c, cT = self._static_srefs, self._static_trefs, self._static_c, self._static_cT
        fm = None
        if self.fast:
            K0, K1, K2, Kc0, Kc1 = self._fast_parts
            fm = (K0 + dtau * K1 + (dtau * dtau) * K2, Kc0 + dtau * Kc1)
        if self._Wd is not None:
            c = self._static_c_d if self._static_c_d is not None else self._offset_torque_cost(c)
        out = (dtau, ti, srefs, trefs, c, cT, fm)
        if len(self._ref_cache) > 8:
            self._ref_cache.clear()
        self._ref_cache[("id", t)] = out
        return out

    def _init_time_data(self):
        N = self.N
        terms = list(self.problem.stage_cost) + list(self.problem.terminal_cost)
        self._time_varying = any(t.time_varying for t in terms)
        self._arange = np.arange(N + 1, dtype=float)
        if not self._time_varying:
            zero = np.zeros(1)
            self._static_srefs = [t.reference(zero) for t in self.problem.stage_cost]
            self._static_trefs = [t.reference(zero) for t in self.problem.terminal_cost]
            self._static_c = {k: f.offset(zero) for k, f in self._fused.items()}
            self._static_cT = {k: f.offset(zero) for k, f in self._fused_T.items()}
        if self.fast:
            # K_roll @ [a; v_0; q_0] = [v_0..v_N; q_0..q_N], the closed form of (31)-(32):
            # v_i = v_0 + dtau sum_{j<i} a_j, q_i = q_0 + i dtau v_0 + dtau² sum_{k<i-1} (i-1-k) a_k.
            # K_costate @ [H_1..H_{N-1}; terminal] = lambda_1..lambda_N of (24)-(25), and
            # gamma_1..gamma_N of (26)-(27) with H = lambda_{i+1} + H_v,i:
            # x_i = terminal + dtau sum_{j >= i} H_j.
            i = np.arange(N + 1)[:, None]
            k = np.arange(N)[None, :]
            K0 = np.zeros((2 * (N + 1), N + 2))
            K1, K2 = np.zeros_like(K0), np.zeros_like(K0)
            K1[:N + 1, :N] = k < i
            K0[:N + 1, N] = 1.0
            K2[N + 1:, :N] = np.maximum(i - 1 - k, 0)
            K1[N + 1:, N] = i[:, 0]
            K0[N + 1:, N + 1] = 1.0
            Kc1 = np.triu(np.ones((N, N)))
            Kc1[:, N - 1] = 0.0
            Kc0 = np.zeros((N, N))
            Kc0[:, N - 1] = 1.0
            self._fast_parts = (K0, K1, K2, Kc0, Kc1)

    def _stage_gradient(self, var, x, rows, c, srefs, R=None):
        """Gradient of the stage cost in ``var`` at the stages ``rows`` (a slice), or None.

        ``R``: the base rotations at x (free-flyer robots, ``var == "q"``), for the coordinate terms.
        """
        g = None
        f = self._fused.get(var)
        if f is not None:
            cr = c[var]
            g = f.gradient(x, None if cr is None else (cr[rows] if cr.ndim == 2 else cr))
        for j, term in self._other.get(var, ()):
            ref = srefs[j]
            ref = ref[rows] if ref.ndim == 2 else ref
            if R is not None and term.mode == "coordinates":
                gj = self._coordinate_gradient(term, x, ref, R)
            else:
                gj = term.gradient(x, ref)
            g = gj if g is None else g + gj
        return g

    def _terminal_gradient(self, var, x, cT, trefs, R=None):
        g = np.zeros(x.shape[-1] if var != "q" else self.nv)
        f = self._fused_T.get(var)
        if f is not None:
            g = f.gradient(x, cT[var])
        for j, term in self._other_T.get(var, ()):
            if R is not None and term.mode == "coordinates":
                g = g + self._coordinate_gradient(term, x[None], trefs[j], R[None])[0]
            else:
                g = g + term.gradient(x[None], trefs[j])[0]
        return g

    def _coordinate_gradient(self, term, x, ref, R):
        """``term.gradient`` of a coordinate configuration term on a free-flyer robot, batched.

        The tangent map of the free flyer is block diagonal: R on the position and
        0.5 [[w, -z, y], [z, w, -x], [-y, x, w], [-x, -y, -z]] on the quaternion (x, y, z, w);
        the identity on the vector-space joints.
        """
        gq = term.weight.apply(x - ref)  # (K, nq)
        (vs, qs), E = self._ff, self._vec_dofs
        out = np.empty((x.shape[0], self.nv))
        out[:, E] = gq[:, self._vec_cfg]
        gb = gq[:, qs]
        v0 = vs.start
        out[:, v0:v0 + 3] = np.matmul(gb[:, None, :3], R)[:, 0]
        o = gb[:, 3:7, None] * x[:, qs][:, None, 3:7]
        out[:, v0 + 3:v0 + 6] = np.matmul(o.reshape(-1, 16), _QUAT_TANGENT)
        return out

    # ------------------------------------------------------------------ residual
    def residual(self, U, t, q0, v0):
        if self._kern is None:
            return self._residual_numpy(U, t, q0, v0)  # its rows (21) are S̄ᵀ(ID - d)
        F = self._residual_compiled(U, t, q0, v0)
        if self._d_rows is not None:
            F -= self._d_rows  # (21): S̄ᵀ(ID - d)
        return F

    def _residual_compiled(self, U, t, q0, v0):
        """The residual by :class:`._id_kernels.ContactResidualKernels` (same maths as :meth:`_residual_numpy`)."""
        if not self.targets.fixed:
            self.set_contact_targets(q0)
        key = ("idk", t)
        hit = self._ref_cache.get(key)
        if hit is None:
            dtau, _, srefs, trefs, c, cT, _ = self.time_data(t)
            hit = (dtau, self._kern.offsets(self, srefs, trefs, c, cT))
            self._ref_cache[key] = hit
        Us = np.asarray(U, dtype=float).reshape(self.N, self.nx)
        return self._kern.residual(Us, hit[0], hit[1], np.asarray(q0, dtype=float), np.asarray(v0, dtype=float),
                                   self.targets.p_ref, self.targets.R_ref, self._kvq)

    def _check_kernels(self) -> None:
        """The compiled residual against the numpy one at a random point (random contact targets); on a
        mismatch (another Pinocchio or binding behaving differently) keep the numpy path."""
        m = self.robot.model
        rng = np.random.default_rng(7)
        tg = self.targets
        saved = tg.p_ref, tg.R_ref
        q0 = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq))
        v0 = rng.standard_normal(self.nv)
        tg.p_ref = rng.standard_normal((len(self.contacts), 3))
        ns = sum(c.dim == 6 for c in self.contacts)
        tg.R_ref = np.array([pin.exp3(rng.standard_normal(3)) for _ in range(ns)]) if ns else None
        U = 0.5 * rng.standard_normal(self.dim)
        t = 0.5
        try:
            F0 = self._residual_numpy(U, t, q0, v0)
            try:
                F1 = self._residual_compiled(U, t, q0, v0)
                err = float(np.abs(F1 - F0).max()) / max(1.0, float(np.abs(F0).max()))
            except Exception as e:  # noqa: BLE001 - e.g. numba cannot compile here: keep the numpy path
                log.warning("compiled contact residual failed (%s: %s): not used", type(e).__name__, e)
                err = np.inf
        finally:
            tg.p_ref, tg.R_ref = saved
            self._ref_cache.clear()
        if not err <= 1e-10:
            if np.isfinite(err):
                log.warning("compiled contact residual differs from the numpy one (%.1e relative): not used", err)
            self._kern = None

    def _residual_numpy(self, U, t, q0, v0):
        """The residual in whole-horizon numpy (the reference, and the path outside the compiled one)."""
        N, nv, npp = self.N, self.nv, self.np_
        Us = U.reshape(N, self.nx)
        dtau, ti, srefs, trefs, c, cT, fm = self.time_data(t)
        if fm is not None:
            # the vector-space fast path, fused stage by stage in compiled calls (falls back to
            # _residual_fast for non-diagonal weights; tests/formulation check the two agree)
            return fused_residual(self, Us, q0, v0, dtau, c, cT, fm)
        a = Us[:, :nv]
        Q, V = self.rollout(a, dtau, q0, v0)
        Qs, Vs = Q[:N], V[:N]
        nf, on, om = self.nf, self._on, self._om
        dyn = self.dyn
        if nf:
            if not self.targets.fixed:
                self.set_contact_targets(q0)
            fw, eta = Us[:, nv:nv + nf], Us[:, nv + nf:nv + 2 * nf]
            dyn.compute(Qs, Vs, a, fw)
        else:
            dyn.compute(Qs, Vs, a)
        u = dyn.tau
        rows = slice(1, N)  # stages 1..N-1 carry the costate terms
        # (29): beta_i = L_u^T + S̄ nu_i + C_u^T mu_i
        beta = self._stage_gradient("u", u, slice(None), c, srefs)
        beta = np.zeros((N, nv)) if beta is None else beta
        if npp:
            beta[:, self._psel] += Us[:, on:on + npp]
        cons = self.problem.constraints
        if cons:
            C, Cmu = stack_constraints(self.problem.constraints, ti[:N], Qs, Vs, a, self._disturbance.torque(u),
                                       Us[:, om:])
            if "u" in Cmu:
                beta += Cmu["u"]
        # H_q,i and H_v,i: the stage terms of (25) and (27) over dtau, i = 1..N-1
        b = beta[1:, None, :]
        Hq = np.matmul(b, dyn.dq[1:])[:, 0]
        Hv = np.matmul(b, dyn.dv[1:])[:, 0]
        if nf:
            # eta^T Psi_q (+ the world-aligned force term of beta^T ID_q), eta^T Psi_v, eta^T Psi_a, (30), (20)
            Pq, Pv, Pa, Ff, Psi = self._contact_products(beta, fw, eta)
            Hq += Pq[1:]
            Hv += Pv[1:]
        Rb = None
        if self._ff is not None:
            # base rotations at q_1..q_N: the coordinate cost's tangent map and the costates
            Rb = self._Rb = _quat_to_rotation(Q[1:, self._ff[1]][:, 3:7])
        g = self._stage_gradient("q", Qs[1:], rows, c, srefs, None if Rb is None else Rb[:N - 1])
        if g is not None:
            Hq += g
        g = self._stage_gradient("v", Vs[1:], rows, c, srefs)
        if g is not None:
            Hv += g
        phi_q = self._terminal_gradient("q", Q[N], cT, trefs, None if Rb is None else Rb[N - 1])
        phi_v = self._terminal_gradient("v", V[N], cT, trefs)
        if self._tasks is not None or self._tasks_T is not None:
            phi_q, phi_v = self._task_gradients(t, ti, Q, V, Hq, Hv, phi_q, phi_v)
        if cons:
            if "q" in Cmu:
                Hq += Cmu["q"][1:]
            if "v" in Cmu:
                Hv += Cmu["v"][1:]
        lam = self._lambdas(Q, phi_q, Hq, dtau)  # lam[k] = lambda_{k+1}
        F = np.empty((N, self.nx))
        Fa = F[:, :nv]
        # (27): gamma_i = gamma_{i+1} + dtau (lambda_{i+1} + H_v,i); Fa[k] holds gamma_{k+1}
        Hv += lam[1:]
        Hv *= dtau
        np.cumsum(Hv[::-1], axis=0, out=Fa[N - 2::-1] if N > 1 else Fa[:0])
        Fa[N - 1] = 0.0
        Fa += phi_v
        # (28): L_a^T + gamma_{i+1} + M_i beta_i + C_a^T mu_i
        Fa += np.matmul(beta[:, None, :], dyn.M)[:, 0]
        g = self._stage_gradient("a", a, slice(None), c, srefs)
        if g is not None:
            Fa += g
        if nf:
            Fa += Pa
            g = self._stage_gradient("f", fw, slice(None), c, srefs)
            F[:, nv:nv + nf] = Ff if g is None else Ff + g  # (30)
            F[:, nv + nf:on] = Psi  # (20)
        if npp:
            F[:, on:om] = u[:, self._psel]  # (21) S̄ᵀ(ID - d)
            if self._d_passive is not None:
                F[:, on:om] -= self._d_passive
        if cons:
            if "a" in Cmu:
                Fa += Cmu["a"]
            F[:, om:] = C  # (22)
        return F.reshape(-1)

    def _residual_fast(self, Us, q0, v0, c, cT, fm):
        """The same residual on a vector space with Euclidean costs, in few numpy calls."""
        N, nv, npp = self.N, self.nv, self.np_
        K, Kc = fm
        R, XV, G, G2 = self._R, self._XV, self._G, self._G2
        np.matmul(Us, self._Ba, out=R[:N])  # a_i, contiguous
        R[N] = v0
        R[N + 1] = q0
        np.matmul(K, R, out=XV)  # (31)-(32)
        V, Q = XV[:N + 1], XV[N + 1:]
        a = R[:N]
        dyn = self.dyn
        dyn.compute(Q[:N], V[:N], a)
        u = dyn.tau
        f = self._fused
        # (29): beta_i = L_u^T + S̄ nu_i
        beta = np.matmul(Us, self._Bnu) if npp else np.zeros((N, nv))
        if "u" in f:
            beta += f["u"].gradient(u, c["u"])
        b = beta[1:, None, :]
        # (24)-(25): lambda from H_q,i = L_q + beta^T ID_q (i = 1..N-1) and phi_q
        np.matmul(b, dyn.dq[1:], out=self._G3)
        if "q" in f:
            cq = c["q"]
            G[:N - 1] += f["q"].gradient(Q[1:N], cq if cq is None or cq.ndim == 1 else cq[1:])
        fT = self._fused_T
        G[N - 1] = fT["q"].gradient(Q[N], cT["q"]) if "q" in fT else 0.0
        lam = np.matmul(Kc, G, out=self._lam)  # lam[k] = lambda_{k+1}
        # (26)-(27): gamma from H = lambda_{i+1} + L_v + beta^T ID_v and phi_v
        np.matmul(b, dyn.dv[1:], out=self._G23)
        if "v" in f:
            cv = c["v"]
            G2[:N - 1] += f["v"].gradient(V[1:N], cv if cv is None or cv.ndim == 1 else cv[1:])
        G2[:N - 1] += lam[1:]
        G2[N - 1] = fT["v"].gradient(V[N], cT["v"]) if "v" in fT else 0.0
        F = np.empty((N, self.nx))
        Fa = F[:, :nv]
        np.matmul(Kc, G2, out=Fa)  # gamma_{i+1}
        # (28): L_a^T + gamma_{i+1} + M_i beta_i
        Fa += np.matmul(beta[:, None, :], dyn.M, out=self._Mb)[:, 0]
        if "a" in f:
            Fa += f["a"].gradient(a, c["a"])
        if npp:
            F[:, nv:] = u[:, self._psel]  # (21) S̄ᵀ(ID - d)
            if self._d_passive is not None:
                F[:, nv:] -= self._d_passive
        return F.reshape(-1)

    def task_references(self, t, ti):
        """The task-space terms' references at the stage times ti of t (stage, terminal), cached per t."""
        key = ("tasks", t)
        hit = self._ref_cache.get(key)
        if hit is None:
            hit = TaskSpaceCosts.horizon_references(self._tasks, self._tasks_T, ti, self.N)
            if len(self._ref_cache) > 8:
                self._ref_cache.clear()
            self._ref_cache[key] = hit
        return hit

    def _task_gradients(self, t, ti, Q, V, Hq, Hv, phi_q, phi_v):
        """Add the stage task-space terms' gradients Jᵀ W r at stages 1..N-1 to Hq, Hv (in place), and return
        (phi_q, phi_v) with the terminal ones' (the costates' terms of (24)-(27))."""
        N, nv = self.N, self.nv
        sref, tref = self.task_references(t, ti)
        if self._tasks is not None and N > 1:
            _, r, J = self._tasks.evaluate(Q[1:N], V[1:N], [x[1:] for x in sref])
            g = self._tasks.gradient(r, J)
            Hq += g[:, :nv]
            Hv += g[:, nv:]
        if self._tasks_T is not None:
            _, r, J = self._tasks_T.evaluate(Q[N:], V[N:], tref)
            g = self._tasks_T.gradient(r, J)[0]
            phi_q, phi_v = phi_q + g[:nv], phi_v + g[nv:]
        return phi_q, phi_v

    def task_cost(self, t, Q, V) -> float:
        """The task-space terms' part of J (15) on a rolled-out horizon: sum_i L_task dtau + phi_task."""
        dtau, ti = self.stage_times(t)
        sref, tref = self.task_references(t, ti)
        N = self.N
        J = 0.0
        if self._tasks is not None:
            J += float(self._tasks.value(Q[:N], V[:N], sref).sum()) * dtau
        if self._tasks_T is not None:
            J += float(self._tasks_T.value(Q[N:], V[N:], tref).sum())
        return J

    def _lambdas(self, Q, phi_q, Hq, dtau):
        """lam[k] = lambda_{k+1}, k = 0..N-1, from (24)-(25). Consumes Hq."""
        N = self.N
        lam = self._lam
        if self.vector_space:
            # delta(q+, q-) = q+ - q-: (24) lambda_N = phi_q, (25) lambda_i = lambda_{i+1} + dtau H_q,i
            Hq *= dtau
            if N > 1:
                np.cumsum(Hq[::-1], axis=0, out=lam[N - 2::-1])
            lam[N - 1] = 0.0
            lam += phi_q
            return lam
        m = self.robot.model
        # Jp[k] = d delta / d q+ (q_{k+1}, q_k), Jm[k] = d delta / d q- (q_{k+1}, q_k), k = 0..N-1.
        # Both are block diagonal per joint, I and -I on the vector-space joints: only the
        # Lie-group dofs (e.g. the SE(3) base) need solves.
        dd, A0, A1 = pin.dDifference, pin.ARG0, pin.ARG1
        L, E = self._lie_dofs, self._vec_dofs
        Hq *= dtau
        # vector-space dofs: lambda_i = lambda_{i+1} + dtau H_q,i, a reverse cumulative sum
        if E.size:
            lam[N - 1, E] = phi_q[E]
            if N > 1:
                lam[:N - 1, E] = phi_q[E] + _revcumsum(Hq[:, E])
        if self._ff is not None:
            lam[:, self._ff[0]] = self._free_flyer_lambdas(Q, phi_q, Hq)
            return lam
        Jp = np.array([dd(m, Q[k], Q[k + 1], A1) for k in range(N)])[:, L][:, :, L]
        Jm = np.array([dd(m, Q[k], Q[k + 1], A0) for k in range(N)])[:, L][:, :, L]
        # kappa[k] = Jp[k]^T lambda_{k+1}: (24) kappa[N-1] = phi_q, (25)
        # kappa[k-1] = -(Jp[k]^-1 Jm[k])^T kappa[k] + dtau H_q,k: two batched solves, N-1 small matvecs.
        Yt = np.swapaxes(np.linalg.solve(Jp, Jm), 1, 2)
        HL = Hq[:, L]
        kap = np.empty((N, L.size))
        kap[N - 1] = phi_q[L]
        for k in range(N - 1, 0, -1):
            np.subtract(HL[k - 1], Yt[k] @ kap[k], out=kap[k - 1])
        lam[:, L] = np.linalg.solve(np.swapaxes(Jp, 1, 2), kap[..., None])[..., 0]
        return lam

    def _free_flyer_lambdas(self, Q, phi_q, Hq):
        """The free-flyer block of lam (N, 6) when it is the only Lie-group joint; Hq already times dtau.

        With M_k the base placement at q_k and delta(q_{k+1}, q_k) = log6(M_k^-1 M_{k+1}),
        Jp[k]^-1 Jm[k] = -Ad(M_{k+1}^-1 M_k). The recursion kappa[k-1] = HL[k-1] +
        Ad(M_k)^T Ad(M_{k+1})^-T kappa[k] is then a reverse cumulative sum of world wrenches:
        w_k = M_{k+1} . kappa[k] (the force action) obeys w_{k-1} = M_k . HL[k-1] + w_k, and
        w_{N-1} = M_N . phi_q. lam = Jp^-T kappa needs Jp = dDifference(ARG1) only.
        """
        N = self.N
        m = self.robot.model
        vs, qs = self._ff
        dd, A1 = pin.dDifference, pin.ARG1
        Jp = np.array([dd(m, Q[k], Q[k + 1], A1) for k in range(N)])[:, vs, vs]
        R = self._Rb  # rotations of M_1..M_N, from residual
        pos = Q[1:, qs][:, :3]
        G = np.empty((N, 3, 2))  # (lin, ang) of M_{k+1}^-T-transported wrenches, as columns
        G[:N - 1, :, 0] = Hq[:, vs][:, :3]
        G[:N - 1, :, 1] = Hq[:, vs][:, 3:]
        G[N - 1, :, 0] = phi_q[vs][:3]
        G[N - 1, :, 1] = phi_q[vs][3:]
        W = np.matmul(R, G)  # R f_lin, R f_ang
        W[:, :, 1] += cross(pos, W[:, :, 0])
        W = np.cumsum(W[::-1], axis=0)[::-1]  # w_k
        W[:, :, 1] -= cross(pos, W[:, :, 0])
        K = np.matmul(np.swapaxes(R, 1, 2), W)  # kappa[k] = M_{k+1}^-1 . w_k
        kap = np.concatenate([K[:, :, 0], K[:, :, 1]], axis=1)
        return np.linalg.solve(np.swapaxes(Jp, 1, 2), kap[..., None])[..., 0]

    # ------------------------------------------------------------------ outputs
    def control(self, U, q, v):
        """(33): u = ID(q, v, a_0, f_0) - d at the measured state."""
        a0 = np.ascontiguousarray(U[:self.nv])
        if self.nf:
            fext = self._fext(q, U[self.nv:self.nv + self.nf])
            return self._disturbance.torque(pin.rnea(self.robot.model, self._data, q, v, a0, fext).copy())
        return self._disturbance.torque(pin.rnea(self.robot.model, self._data, q, v, a0).copy())

    def first_acceleration(self, U, q, v):
        return U[:self.nv].copy()

    def trajectory(self, U, t, q0, v0):
        N = self.N
        a, f, eta, nu, mu = self.unpack_all(U)
        a = np.ascontiguousarray(a)
        dtau, ti, srefs, trefs = self.references(t)
        Q, V = (x.copy() for x in self.rollout(a, dtau, q0, v0))
        if self.nf:
            u = np.array([pin.rnea(self.robot.model, self._data, Q[i], V[i], a[i], self._fext(Q[i], f[i]))
                          for i in range(N)])
        else:
            u = np.array([pin.rnea(self.robot.model, self._data, Q[i], V[i], a[i]) for i in range(N)])
        u = self._disturbance.torque(u)
        X = {"q": Q[:N], "v": V[:N], "a": a, "u": u, "f": f}
        cost = self.horizon_cost(X, {"q": Q[N:], "v": V[N:]}, dtau, srefs, trefs)
        if self.problem.has_task_costs:
            cost += self.task_cost(t, Q, V)
        return Trajectory(t=ti, q=Q, v=V, a=a, u=u, cost=cost)

    def split_residual_norms(self, F):
        """Norms of the blocks of F: ``total``; ``stationarity`` ((28) and (30));
        ``passive_torque`` (21); ``constraint`` (22); with contacts also
        ``stationarity_a`` (28), ``stationarity_f`` (30), ``baumgarte`` (the Psi rows (20))
        and ``without_baumgarte`` (|F| without them)."""
        F = F.reshape(self.N, self.nx)
        nv, nf, on, om = self.nv, self.nf, self._on, self._om
        total = float(np.linalg.norm(F))
        out = {"total": total,
               "stationarity": float(np.linalg.norm(F[:, :nv + nf])),  # (28), (30)
               "passive_torque": float(np.linalg.norm(F[:, on:om])),  # (21)
               "constraint": float(np.linalg.norm(F[:, om:]))}  # (22)
        if nf:
            b = float(np.linalg.norm(F[:, nv + nf:on]))
            out["stationarity_a"] = float(np.linalg.norm(F[:, :nv]))
            out["stationarity_f"] = float(np.linalg.norm(F[:, nv:nv + nf]))
            out["baumgarte"] = b
            out["without_baumgarte"] = float(np.sqrt(max(total * total - b * b, 0.0)))
        return out


def _split_terms(cost, variables):
    """(fused Euclidean terms per variable, Lie-group terms per variable as (index, term))."""
    fused, other = {}, {}
    for var in variables:
        eu = [t for t in cost if t.variable == var and not t.lie_group]
        if eu:
            fused[var] = FusedQuadratic(eu)
        lie = [(j, t) for j, t in enumerate(cost) if t.variable == var and t.lie_group]
        if lie:
            other[var] = lie
    return fused, other
