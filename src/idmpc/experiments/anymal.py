"""Experiment 4.3: whole-body twisting of ANYmal on four point contacts, C/GMRES (ID), MuJoCo plant.

The problem is the paper's (44) with Table 3, where Q_u = 1e-4 I has 18 components (u has n_v = 18;
the paper prints I_16), Baumgarte's Psi = psi_a + k_v psi_v + k_q psi, and the twist's period
T = 5 s (the paper leaves it implicit: y_v,ref = 0.15 = 2 pi y_ref / T with y_ref = 0.12), on the
configuration coordinates (quaternion as numbers, gradient mapped to the tangent
space). Its terminal cost, which the paper does not state, repeats the q and v terms.

Weights:

``paper``
    Q_u |u|^2 and Q_f |f|^2 on the absolute torques and forces, exactly (44).
``default``
    the same weights, but (a) Q_u and Q_f on the deviations from the
    gravity-compensating torques and forces at the initial standing state
    (least-norm forces balancing the base wrench,
    :func:`idmpc.problem.contacts.gravity_compensating_forces`), and (b) the base
    position weights of Q_q,base 100 times the paper's (diag{100, 100, 1000}
    instead of diag{1, 1, 10}). Measured (MuJoCo, kmax = 50): with the paper's
    weights the base sinks 4.3 mm/s while standing; with (a) alone it stands
    (0.6 um in 2 s) but sinks once the twist starts (13 mm by t = 6 s, a fall at
    12.7 s); with (a) and (b) the height error stays at 0.6 mm over 6 s, with the
    same yaw tracking (rms 0.012 rad, amplitude ratio 0.87); and (c) the base
    orientation (quaternion) weights 4 times the paper's (400 instead of 100): with
    (a) and (b) alone the yaw amplitude is 0.876-0.879 of the reference whichever
    solver (C/GMRES at kmax = 400, Gauss-Newton converged to 1e-3): the optimum of
    the problem trades yaw for the other terms; with (c), 0.943 (Gauss-Newton, 7.5 s,
    rms 0.0048 rad; x10: 0.973).

References: base at its initial position (x, y) and height (the plant's standing
height, not the paper's nominal 0.48 m, whose foot geometry differs), yaw
``theta_ref(t) = y_ref sin(2 pi (t - t1) / T)`` on [t1, t1 + t2] (42) in
q6 = sin(theta/2), q7 = cos(theta/2), yaw rate its derivative (43), joints at Table 3.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..argtypes import HelpFormatter as _Formatter
from ..argtypes import output_dir as _output_dir
from ..argtypes import output_file as _output_file
from ..argtypes import positive_float as _positive_float
from ..argtypes import positive_int as _positive_int
from ..closedloop import ClosedLoopError, simulate
from ..problem import Cost, Horizon, Problem, vectorized
from ..problem.contacts import (
    Baumgarte,
    PointContact,
    gravity_compensating_forces,
    gravity_compensating_torques,
)
from ..robot.anymal import FOOT_FRAMES, STANDING_JOINTS, standing_configuration
from ..utils.timing import median_call_time
from .common import machine_line, timing_stats_ms, write_json
from .disturbance_options import add_disturbance_arguments, disturbances_from_args
from .floors import FloorSampler, NewtonFloor
from .limit_options import (
    TORQUE_LIMIT_CHOICES,
    ConstraintMonitor,
    add_anymal_limit_arguments,
    anymal_inequalities,
    check_mu,
)
from .quadruped import quadruped_config

log = logging.getLogger(__name__)

WEIGHTS = ("default", "paper")
#: the closed-loop controllers: the paper's C/GMRES, or the Gauss-Newton/Riccati real-time iteration
CONTROLLERS = ("cgmres", "newton")
#: base position weights of the default, times the paper's Q_q,base[:3] = (1, 1, 10)
DEFAULT_BASE_POSITION_SCALE = 100.0
#: base orientation (quaternion) weights of the default, times the paper's Q_q,base[3:7] = 100
DEFAULT_BASE_ORIENTATION_SCALE = 4.0
WEIGHTS_REASON = (
    "default weights = the paper's Table 3 weights, with (a) Q_u and Q_f on the deviations from the "
    "gravity-compensating torques and forces of the initial standing state instead of on |u| and |f|, and "
    "(b) base position weights 100 x the paper's (diag{100, 100, 1000} for x, y, z). Measured in MuJoCo "
    "(kmax = 50): with the paper's weights the base sinks 4.3 mm/s while standing (its absolute penalties "
    "pull torques and forces towards zero, against gravity compensation); with (a) alone it stands but sinks "
    "once the twist starts (13 mm by t = 6 s, falls at 12.7 s); with (a) and (b) the height error stays "
    "at 0.6 mm over 6 s with the same yaw tracking (rms 0.012 rad); and (c) base orientation (quaternion) "
    "weights 4 x the paper's (400): with (a) and (b) alone the yaw amplitude reached 0.876-0.879 of the "
    "reference with either solver (the problem's optimum trades yaw for the other terms), with (c) 0.943 "
    "(Gauss-Newton, 7.5 s).")
#: the base is considered fallen below this height [m]
FALL_HEIGHT = 0.3
#: Newton: the floor's stage calls are timed every this many updates during the run (outside them)
FLOOR_EVERY = 250


@dataclass
class AnymalSettings:
    """Settings of experiment 4.3; the defaults are the paper's (Section 4.3)."""

    N: int = 20
    kmax: int = 400
    Tf: float = 0.2
    alpha: float = 0.3
    sampling_period: float = 2.5e-3
    k_v: float = 20.0
    k_q: float = 400.0
    t1: float = 2.0
    t2: float = 10.0
    y_ref: float = 0.12
    period: float = 5.0
    duration: float = 14.0
    weights: str = "default"
    h: float = 1e-8
    init_tol: float = 1e-6
    #: seconds the plant settles under a joint PD plus gravity-compensating torques before the run (0: start
    #: as is). The contact targets are taken from the settled state: started as is, the feet sink 0.23 mm
    #: into MuJoCo's soft floor, k_q psi then asks for a constant upward foot acceleration, which the plant
    #: realises as extra leg thrust, and the base rises.
    settle: float = 0.5
    #: "cgmres" (the paper's) or "newton" (Gauss-Newton/Riccati, ``newton_iterations`` per update)
    controller: str = "cgmres"
    newton_iterations: int = 1
    #: the quadruped (a configuration of :mod:`idmpc.experiments.quadruped`: feet, standing pose, foot radius)
    robot: str = "anymal"
    #: the friction coefficient: FrictionCone(mu) on the feet in the controller, and MuJoCo's contact friction
    #: (elliptic cone); None: no cone in the controller, MuJoCo friction 1
    mu: float | None = None
    #: "urdf": TorqueLimits at the URDF's effort limits in the controller; "none": none (the plant's motors
    #: are limited to the URDF's either way)
    torque_limits: str = "none"

    def __post_init__(self):
        quadruped_config(self.robot)  # an unknown robot raises naming the configured ones
        self.mu = check_mu(self.mu)
        if self.torque_limits not in TORQUE_LIMIT_CHOICES:
            raise ValueError(f"torque_limits must be one of {TORQUE_LIMIT_CHOICES}, got {self.torque_limits!r}")
        if self.weights not in WEIGHTS:
            raise ValueError(f"weights must be one of {WEIGHTS}, got {self.weights!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        v = self.newton_iterations
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"newton_iterations must be an integer >= 1, got {v!r}")
        for name in ("N", "kmax"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("Tf", "alpha", "sampling_period", "duration", "period", "h", "init_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("k_v", "k_q", "t1", "t2", "y_ref", "settle"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        n = self.duration / self.sampling_period
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"duration {self.duration} is not a multiple of the sampling period {self.sampling_period}")

    # ------------------------------------------------------------------ references
    def yaw_ref(self, t: float) -> float:
        """theta_ref(t) of (42)."""
        if self.t1 <= t <= self.t1 + self.t2:
            return self.y_ref * math.sin(2.0 * math.pi * (t - self.t1) / self.period)
        return 0.0

    def yaw_rate_ref(self, t: float) -> float:
        """d theta_ref / dt, (43) (amplitude 2 pi y_ref / T = 0.151 rad/s for the defaults)."""
        if self.t1 <= t <= self.t1 + self.t2:
            return self.y_ref * 2.0 * math.pi / self.period * math.cos(2.0 * math.pi * (t - self.t1) / self.period)
        return 0.0


def paper_weights():
    """Table 3 (with Q_u on all 18 components of u): (Qq (19,), Qv (18,), Qa (18,), Qu (18,), Qf (12,))."""
    Qq = np.concatenate([[1.0, 1.0, 10.0, 100.0, 100.0, 100.0, 100.0], np.full(12, 0.1)])
    Qv = np.concatenate([np.full(6, 10.0), np.full(12, 0.1)])
    Qa = np.concatenate([np.full(6, 0.1), np.full(12, 0.01)])
    return Qq, Qv, Qa, np.full(18, 1e-4), np.full(12, 1e-4)


def build_problem(settings: AnymalSettings, robot, q0: np.ndarray):
    """The FHOCP of (44) around the initial configuration ``q0`` (its base position is the reference)."""
    cfg = quadruped_config(settings.robot)
    contacts = [PointContact(f) for f in cfg.feet]
    Qq, Qv, Qa, Qu, Qf = paper_weights()
    base = np.asarray(q0[:3], dtype=float).copy()

    q_template = np.concatenate([base, [0.0, 0.0, 0.0, 1.0], cfg.joints])
    last = {"key": None}  # the controllers ask for q_ref and v_ref at the same times: computed once per time grid

    def references(t, s=settings):
        """(q_ref, v_ref) at the times t (K,): theta_ref (42) in the base quaternion, its rate (43) in v_ref
        (read-only arrays, shared by the two callables)."""
        key = t.tobytes()
        if last["key"] != key:
            K = len(t)
            w = 2.0 * math.pi / s.period
            ph = w * (t - s.t1)
            on = (t >= s.t1) & (t <= s.t1 + s.t2)
            q = np.empty((K, 19))
            q[:] = q_template
            v = np.zeros((K, 18))
            half = (0.5 * s.y_ref) * np.sin(ph) * on
            q[:, 5], q[:, 6] = np.sin(half), np.cos(half)
            v[:, 5] = (s.y_ref * w) * np.cos(ph) * on
            q.flags.writeable = v.flags.writeable = False
            last["key"], last["q"], last["v"] = key, q, v
        return last["q"], last["v"]

    @vectorized
    def q_ref(t):
        return references(t)[0]

    @vectorized
    def v_ref(t):
        return references(t)[1]

    if settings.weights == "paper":
        u_ref, f_ref = None, None
    else:
        Qq = Qq.copy()
        Qq[:3] *= DEFAULT_BASE_POSITION_SCALE
        Qq[3:7] *= (DEFAULT_BASE_ORIENTATION_SCALE if cfg.base_orientation_scale is None
                    else cfg.base_orientation_scale)
        bound = Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact(f) for f in cfg.feet])
        f_ref = gravity_compensating_forces(robot, bound.contacts, q0)
        u_ref = gravity_compensating_torques(robot, bound.contacts, q0, f_ref)
        u_ref[robot.passive_dofs] = 0.0
    stage = (Cost().configuration(Qq, q_ref, mode="coordinates").velocity(Qv, v_ref).acceleration(Qa)
             .torque(Qu, u_ref).contact_force(Qf, f_ref))
    terminal = Cost(terminal=True).configuration(Qq, q_ref, mode="coordinates").velocity(Qv, v_ref)
    problem = Problem(robot, stage, terminal, Horizon(N=settings.N, Tf=settings.Tf, alpha=settings.alpha),
                      contacts=contacts, baumgarte=Baumgarte(k_v=settings.k_v, k_q=settings.k_q),
                      inequalities=anymal_inequalities(settings.mu, settings.torque_limits))
    return problem, {"u_ref": u_ref, "f_ref": f_ref}



def build(settings: AnymalSettings, q0: np.ndarray, robot=None):
    """Robot, problem, formulation and controller (C/GMRES or Newton) for the initial configuration q0.

    With ``controller="newton"`` the formulation is still built, its contact targets
    fixed at q0 as the solver's: it serves the diagnostics (psi of (10)).
    """
    from ..formulation import InverseDynamicsFormulation
    from ..solver import CGMRES, CGMRESSettings
    robot = quadruped_config(settings.robot).load() if robot is None else robot
    problem, refs = build_problem(settings, robot, q0)
    formulation = InverseDynamicsFormulation(problem)
    if settings.controller == "newton":
        from ..solver.newton import NewtonRiccati, NewtonSettings
        formulation.set_contact_targets(q0)
        controller = NewtonRiccati(problem, NewtonSettings(sampling_period=settings.sampling_period,
                                                           max_iter_per_update=settings.newton_iterations))
        return robot, problem, formulation, controller, refs
    # no Newton-GMRES safeguard: the Baumgarte rows hold |F| near 0.3 all run long, and one re-convergence
    # of this 960-dimensional U takes thousands of residuals, many sampling periods
    controller = CGMRES(formulation, CGMRESSettings(
        kmax=settings.kmax, h=settings.h, sampling_period=settings.sampling_period,
        init_tol=settings.init_tol, record_components=True, reconverge_residual=None))
    return robot, problem, formulation, controller, refs


def initial_state(plant, robot, settle: float = 0.0, config=None):
    """The standing configuration at rest (``config``'s, a :class:`~idmpc.experiments.quadruped.QuadrupedConfig`;
    default ANYmal's standing_configuration()), optionally settled by a joint PD on the plant for ``settle`` s."""
    q0 = standing_configuration(robot=robot) if config is None else config.standing_configuration(robot)
    joints = STANDING_JOINTS if config is None else config.joints
    kp, kd = (200.0, 5.0) if config is None else config.settle_gains
    feet = FOOT_FRAMES if config is None else config.feet
    v0 = np.zeros(robot.nv)
    if settle > 0:
        contacts = Problem(robot, Cost(), Cost(terminal=True), contacts=[PointContact(f) for f in feet]).contacts
        u_g = gravity_compensating_torques(robot, contacts, q0, gravity_compensating_forces(robot, contacts, q0))
        plant.reset(q0, v0)
        dt = 2.5e-3
        act = robot.actuated_dofs
        for _ in range(int(round(settle / dt))):
            q, v = plant.state()
            u = np.zeros(robot.nv)
            u[act] = u_g[act] + kp * (joints - q[7:]) - kd * v[act]
            plant.step(u, dt)
        q0, v0 = plant.state()
        log.info("settled %.2f s: base height %.5f m, |v| %.2e", settle, q0[2], np.linalg.norm(v0))
    return q0, v0


# ---------------------------------------------------------------------------------------- analysis
def yaw_of(q: np.ndarray) -> np.ndarray:
    """Yaw angles (rad) of the base quaternions of configurations q (K, 19) (x, y, z, w)."""
    x, y, z, w = q[:, 3], q[:, 4], q[:, 5], q[:, 6]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def foot_positions(robot, q: np.ndarray, feet=FOOT_FRAMES) -> np.ndarray:
    """World positions (K, 4, 3) of the foot frames."""
    data = robot.create_data()
    ids = [robot.frame_id(f) for f in feet]
    out = np.empty((len(q), len(ids), 3))
    for k, qk in enumerate(q):
        pin.framesForwardKinematics(robot.model, data, qk)
        for j, fid in enumerate(ids):
            out[k, j] = data.oMf[fid].translation
    return out


class _ContactWatch:
    """on_step callback: records floor contacts of bodies other than the feet (a fall)."""

    def __init__(self, plant, user_on_step=None, feet=None):
        import mujoco

        from ..closedloop.mujoco_anymal import FLOOR_GEOM, foot_geom_names
        m = plant.mjmodel
        self._mujoco = mujoco
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
        self.feet = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in (feet or foot_geom_names())}
        self.first_body_contact = None
        self.user = user_on_step

    def __call__(self, k, plant):
        d = plant.mjdata
        if self.first_body_contact is None:
            for c in d.contact[:d.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                if self.floor in (g1, g2):
                    other = g2 if g1 == self.floor else g1
                    if other not in self.feet:
                        name = self._mujoco.mj_id2name(plant.mjmodel, self._mujoco.mjtObj.mjOBJ_GEOM, other)
                        self.first_body_contact = {"time": float(plant.time), "geom": name}
                        break
        if self.user is not None:
            self.user(k, plant)


def stage_pinocchio_time(formulation, q, v, a, f, repeats: int = 200) -> dict:
    """Time (s) of one stage's Pinocchio calls of the residual, and of one whole residual evaluation.

    The stage's calls, as the residual makes them (the compiled contact residual of the ID formulation, or its numpy path): forwardKinematics (the
    contact bodies' rotations for the world-aligned forces), computeRNEADerivatives with fext,
    the integrate of the rollout (32) and the one dDifference of the costates (24)-(25); their
    arguments prepared outside the timed loop, as the residual prepares them (v_i dtau in one kernel).
    """
    robot = formulation.robot
    m, d = robot.model, robot.create_data()
    cd = formulation.cdyn
    fext = pin.StdVec_Force()
    for _ in range(m.njoints):
        fext.append(pin.Force.Zero())
    for j in cd.joints:
        fext[j] = pin.Force(np.array([0.0, 0.0, 50.0, 0.0, 0.0, 0.0]))
    vd = v * 0.01
    q1 = pin.integrate(m, q, vd)

    def stage():
        pin.forwardKinematics(m, d, q)
        pin.computeRNEADerivatives(m, d, q, v, a, fext)
        pin.integrate(m, q, vd)
        pin.dDifference(m, q, q1, pin.ARG1)

    stage_s = median_call_time(stage, repeats)
    U = formulation.initial_guess()
    Us = U.reshape(formulation.N, formulation.nx)
    Us[:, :robot.nv] = a
    Us[:, robot.nv:robot.nv + formulation.nf] = f
    residual_s = median_call_time(lambda: formulation.residual(U, 1.0, q, v), 20, warmup=1)
    return {"stage_pinocchio_s": stage_s, "residual_s": residual_s}


def summarize(run, settings: AnymalSettings, robot, formulation, watch, failure, plant_desc, timing, refs):
    t = run.t
    n = len(t)
    cfg = quadruped_config(settings.robot)
    # the length targets (and the fall height) are ANYmal's times the robot's standing height over ANYmal's
    scale = cfg.length_scale(robot)
    fall_height = FALL_HEIGHT * scale
    z = run.q[:, 2] if n else np.zeros(0)
    z_ref = float(run.meta.get("base_height_ref", np.nan))
    fell_height = bool(n and np.min(z) < fall_height)
    body = watch.first_body_contact
    fell = bool(fell_height or body is not None)
    win = (t >= settings.t1) & (t <= settings.t1 + settings.t2)
    yaw = yaw_of(run.q) if n else np.zeros(0)
    yref = np.array([settings.yaw_ref(float(x)) for x in t])
    if win.any():
        err = yaw[win] - yref[win]
        rms = float(np.sqrt(np.mean(err ** 2)))
        amp = 0.5 * float(yaw[win].max() - yaw[win].min())
        ratio = amp / settings.y_ref if settings.y_ref > 0 else float("nan")
    else:
        rms, amp, ratio = float("nan"), float("nan"), float("nan")
    feet = foot_positions(robot, run.q, cfg.feet) if n else np.zeros((0, 4, 3))
    p_ref = formulation.contact_targets[0] if formulation.contact_targets is not None else None
    slip = float(np.linalg.norm((feet - feet[:1])[..., :2], axis=-1).max()) if n else float("nan")
    psi = np.array([np.linalg.norm(formulation.contact_error(qk)) for qk in run.q]) if n and p_ref is not None \
        else np.zeros(0)
    comps = {}
    for key, arr in run.extra.items():
        if key.startswith("residual_"):
            a = np.asarray(arr, dtype=float)
            comps[key[len("residual_"):]] = {"mean": float(np.nanmean(a)), "max": float(np.nanmax(a)),
                                             "final": float(a[-1])} if a.size else None
    hz = float(np.max(np.abs(z - z_ref))) if n else float("nan")
    stats = timing_stats_ms(run.update_time)
    newton = settings.controller == "newton"
    # the floor: (kmax + 3) N t(stage) for C/GMRES, N t(stage) per Gauss-Newton iteration
    evals = settings.newton_iterations if newton else settings.kmax + 3
    floor_ms = evals * settings.N * timing["stage_pinocchio_s"] * 1e3
    trials = timing.get("line_search_trials")
    if newton and trials is not None and timing.get("stage_line_search_s") is not None:
        # a Newton iteration's floor also counts the Pinocchio calls of each line-search trial point made
        floor_ms += float(np.mean(trials)) * settings.N * timing["stage_line_search_s"] * 1e3
    if newton:  # the Newton solver's closed-loop targets are tighter
        targets = {"max_base_height_error": 0.02, "yaw_amplitude_ratio": [0.9, 1.1], "yaw_tracking_rms": 0.02,
                   "max_foot_slip": 0.02}
    else:
        targets = {"max_base_height_error": 0.03, "yaw_amplitude_ratio": [0.8, 1.2], "yaw_tracking_rms": 0.03,
                   "max_foot_slip": 0.02}
    for key in ("max_base_height_error", "max_foot_slip"):
        targets[key] *= scale
    lo, hi = targets["yaw_amplitude_ratio"]
    met = (failure is None and not fell and hz <= targets["max_base_height_error"] and lo <= ratio <= hi
           and rms <= targets["yaw_tracking_rms"] and slip <= targets["max_foot_slip"]
           and n > 0 and abs(t[-1] + settings.sampling_period - settings.duration) < 1e-6)
    return {
        "success": bool(met),
        "failure": failure,
        "fell": fell,
        "fell_reason": ("base below %.2f m" % fall_height if fell_height else None) or
                       (f"{body['geom']} touched the floor at t = {body['time']:.3f} s" if body else None),
        "min_base_height": float(np.min(z)) if n else None,
        "base_height_ref": z_ref,
        "max_base_height_error": hz,
        "final_base_height_error": float(z[-1] - z_ref) if n else None,
        "yaw_tracking_rms": rms,
        "yaw_amplitude": amp,
        "yaw_amplitude_ratio": ratio,
        "max_foot_slip": slip,
        "max_contact_error": float(psi.max()) if psi.size else None,
        "optimality_error": comps,
        "update_time_ms": stats,
        "timing": {"stage_pinocchio_us": timing["stage_pinocchio_s"] * 1e6,
                   "residual_ms": timing["residual_s"] * 1e3 if timing.get("residual_s") is not None else None,
                   "residual_floor_ms": settings.N * timing["stage_pinocchio_s"] * 1e3,
                   "update_floor_ms": floor_ms,
                   "floor": (f"N x ({evals} t(stage) + mean trials x t(line-search stage))" if newton
                             else f"{evals} x N x t(stage) (kmax + 3 residual evaluations)"),
                   "median_update_over_floor": (stats["median"] / floor_ms) if stats["median"] else None,
                   "paper_update_ms": 83.0,
                   **({} if timing.get("stage_line_search_s") is None else {
                       # the Pinocchio calls of one line-search trial point per stage, and the trials per update
                       "stage_line_search_us": timing["stage_line_search_s"] * 1e6,
                       "line_search_trials_mean": (float(np.mean(trials)) if trials else None),
                       "line_search_trials_max": (int(np.max(trials)) if trials else None),
                       # t(stage) is the median of the samples taken during the run (every FLOOR_EVERY
                       # updates); the same calls timed once after the run, for comparison
                       "stage_pinocchio_samples": timing["stage_pinocchio_samples"],
                       "stage_pinocchio_after_run_us": timing["stage_pinocchio_after_run_s"] * 1e6,
                       "pinocchio_per_update_ms": floor_ms})},
        "targets": targets,
        "robot": robot.name,
        "length_scale": scale,
        "weights_reason": WEIGHTS_REASON if settings.weights == "default" else "the paper's (44) and Table 3",
        "references": {"u_ref": None if refs["u_ref"] is None else np.asarray(refs["u_ref"]).tolist(),
                       "f_ref": None if refs["f_ref"] is None else np.asarray(refs["f_ref"]).tolist()},
        "contact_targets": None if p_ref is None else p_ref.tolist(),
        "n_updates": int(n),
        "simulated_time": float(t[-1] + settings.sampling_period) if n else 0.0,
        "plant": plant_desc,
        "settings": asdict(settings),
        "machine": machine_line(),
    }


def run_anymal(settings: AnymalSettings, out_dir: str | Path = "out/anymal", json_path: str | Path | None = None,
               progress: bool = True, snapshots: bool = False, on_step=None, disturbances=None,
               plot: bool = True) -> dict:
    """Run the twisting experiment in closed loop; write the log (.npz), Figs. 4-5 (.png), the JSON summary.

    ``snapshots=True`` also renders a few MuJoCo frames (Fig. 3). ``on_step(k, plant)``
    is called after every plant step (e.g. to record a video). ``disturbances``
    (:class:`~idmpc.closedloop.disturbances.Disturbances`): the plant's model is
    changed before it settles, the loop disturbed by the rest (push times count from
    the start of the run, after the settling); the summary records them. ``plot=False``:
    no figures. Returns the summary.
    """
    from .anymal_plots import plot_anymal_base, plot_anymal_residuals, snapshot_times
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = quadruped_config(settings.robot)
    robot = cfg.load()
    plant = cfg.plant(robot, friction=settings.mu)
    if disturbances is not None:
        disturbances.apply_to_mujoco(plant)
    tag = (f"anymal_{settings.weights}" + ("_newton" if settings.controller == "newton" else "")
           + ("" if settings.robot == "anymal" else f"_{settings.robot}"))
    q0, v0 = initial_state(plant, robot, settings.settle, cfg)
    robot, problem, formulation, controller, refs = build(settings, q0, robot)
    frames = {}
    shots = snapshot_times(settings) if snapshots else []
    watch_user = on_step
    if shots:
        steps = {int(round(ts / settings.sampling_period)) - 1: ts for ts in shots}

        def grab(k, plant, steps=steps, user=on_step):
            if k in steps:
                frames[steps[k]] = plant.render(640, 480)
            if user is not None:
                user(k, plant)
        watch_user = grab
    post_kkt, trials = [], []
    if settings.controller == "newton":  # the KKT error after each update, outside the timed update

        def record_post(k, plant, user=watch_user):
            post_kkt.append(controller.kkt_after_update()["total"])
            trials.append(controller.info.trials)
            if user is not None:
                user(k, plant)
        watch_user = record_post
    floor = None
    if settings.controller == "newton":  # the floor sampled during the run (as the swing-up's), between updates
        newton_floor = NewtonFloor(controller)

        def measure():  # at the plant's state, the iterate's a_0 and f_0
            q, v = plant.state()
            return newton_floor.stage(q, v, controller.A[0], controller.F[0], repeats=40)
        floor = FloorSampler(None, every=FLOOR_EVERY, measure=measure)

        def sample_floor(k, plant, user=watch_user):
            if k > 0:
                floor(k, plant)
            if user is not None:
                user(k, plant)
        watch_user = sample_floor
    monitor = ConstraintMonitor(problem, controller, plant) if problem.inequalities else None
    if monitor is not None:  # the plan's inequalities and MuJoCo's contact forces, after the timed update

        def record_constraints(k, plant, user=watch_user):
            monitor(k, plant)
            if user is not None:
                user(k, plant)
        watch_user = record_constraints
    watch = _ContactWatch(plant, watch_user, cfg.feet)
    meta = {"experiment": "anymal", "settings": asdict(settings), "robot": robot.name,
            "base_height_ref": float(q0[2]), "q0": q0.tolist()}
    failure = None
    try:
        run = simulate(plant, controller, q0, v0, settings.duration, settings.sampling_period,
                       progress=progress, meta=meta, on_step=watch, disturbances=disturbances)
    except ClosedLoopError as e:
        failure = str(e)
        run = e.log
        log.error("%s", failure)
    except RuntimeError as e:  # the MuJoCo plant diverged
        failure = f"plant: {e}"
        log.error("%s", failure)
        run = None
    plant_desc = plant.describe()
    if run is None:
        from ..closedloop.log import Log
        z = np.zeros(0)
        run = Log(t=z, q=np.zeros((0, robot.nq)), v=np.zeros((0, robot.nv)), u=np.zeros((0, robot.nv)),
                  u_applied=np.zeros((0, robot.nv)), optimality_error=z, update_time=z, meta=meta)
    # one stage's Pinocchio calls and one residual, timed in the same process after the run
    qs, vs = (run.q[-1], run.v[-1]) if len(run) else (q0, v0)
    if settings.controller == "newton":
        after = newton_floor.stage(qs, vs, controller.A[0], controller.F[0])
        timing = {"stage_pinocchio_s": floor.seconds if floor.samples else after,
                  "stage_pinocchio_samples": len(floor.samples), "stage_pinocchio_after_run_s": after,
                  "residual_s": None,
                  "stage_line_search_s": newton_floor.line_search(qs, vs, controller.A[0], controller.F[0]),
                  "line_search_trials": trials}
    else:
        U = controller.U.reshape(formulation.N, formulation.nx)
        timing = stage_pinocchio_time(formulation, qs, vs, np.ascontiguousarray(U[0, :robot.nv]),
                                      U[:, robot.nv:robot.nv + formulation.nf].copy())
    if len(run):
        psi = np.array([np.linalg.norm(formulation.contact_error(qk)) for qk in run.q])
        run.extra["contact_error"] = psi
        if len(post_kkt) == len(run):
            run.extra["kkt_after_update"] = np.asarray(post_kkt)
    files = {"log": str(run.save(out_dir / f"{tag}.npz"))}
    if len(run) and plot:
        files["fig4"] = str(plot_anymal_base(run, out_dir / f"{tag}_fig4.png", settings))
        files["fig5"] = str(plot_anymal_residuals(run, out_dir / f"{tag}_fig5.png"))
    if frames:
        from .anymal_plots import save_snapshots
        files["snapshots"] = [str(p) for p in save_snapshots(frames, out_dir / f"{tag}_snapshot")]
    plant.close()
    summary = summarize(run, settings, robot, formulation, watch, failure, plant_desc, timing, refs)
    if disturbances is not None:
        summary["disturbances"] = disturbances.to_dict()
    if monitor is not None:
        summary["constraints"] = monitor.summary(run)
    if post_kkt:
        a = np.asarray(post_kkt)
        summary["kkt_after_update"] = {"mean": float(a.mean()), "median": float(np.median(a)),
                                       "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    summary["files"] = files
    json_path = Path(json_path) if json_path else out_dir / f"{tag}.json"
    summary["files"]["json"] = str(json_path)
    write_json(json_path, summary)
    return summary


def _replay_video(settings: AnymalSettings, summary: dict, fps: float = 30) -> Path:
    """The run's MP4 (GIF without an encoder) beside its log, replayed in the robot's plant at ``fps``."""
    from ..closedloop.log import Log
    from ..closedloop.video import render_log_video
    cfg = quadruped_config(settings.robot)
    robot = cfg.load()
    plant = cfg.plant(robot)
    try:
        log_path = Path(summary["files"]["log"])
        return render_log_video(Log.load(log_path), robot=robot, path=log_path.with_suffix(".mp4"), plant=plant,
                                fps=fps)
    finally:
        plant.close()


# ---------------------------------------------------------------------------------------- CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``anymal`` subcommand (experiment 4.3) to an argparse subparsers object."""
    d = AnymalSettings()
    p = subparsers.add_parser(
        "anymal", formatter_class=_Formatter,
        help="experiment 4.3: whole-body twisting of ANYmal on four point contacts (MuJoCo)",
        description="Twist ANYmal's base in yaw (Section 4.3) with C/GMRES (or, --controller newton, the "
                    "Gauss-Newton/Riccati real-time iteration) on the inverse-dynamics formulation "
                    "with four point contacts, Baumgarte-stabilised, in MuJoCo. Writes the log (.npz), figures "
                    "like Figs. 4 and 5 (.png), optionally snapshots like Fig. 3, and a JSON summary (also "
                    "printed). Exit code 0 if it did not fall and met the targets, 1 otherwise, 2 bad usage.\n\n"
                    "--weights paper: the paper's (44) exactly (Q_u |u|^2, Q_f |f|^2). --weights default: "
                    "the same weights on the deviations from gravity-compensating torques and forces, and base "
                    "position weights 100 x and orientation weights 4 x the paper's, because the paper's "
                    "absolute penalties fight gravity "
                    "compensation and let the base sink (4.3 mm/s standing, measured), and with the paper's weak "
                    "base-height weight the base still sinks once the twist starts (13 mm in 4 s, measured).")
    p.add_argument("--duration", type=_positive_float, default=d.duration, help="simulated time [s]")
    p.add_argument("--N", type=_positive_int, default=d.N, help="horizon discretisation steps")
    p.add_argument("--kmax", type=_positive_int, default=d.kmax, help="GMRES iterations per update")
    p.add_argument("--controller", choices=CONTROLLERS, default=d.controller,
                   help="C/GMRES (the paper's) or the Gauss-Newton/Riccati real-time iteration on the same "
                        "inverse-dynamics problem")
    p.add_argument("--newton-iterations", type=_positive_int, default=d.newton_iterations,
                   help="Gauss-Newton iterations per update (--controller newton)")
    p.add_argument("--weights", choices=WEIGHTS, default=d.weights,
                   help="cost weights: 'paper' = (44) and Table 3; 'default' = the same on deviations from "
                        "gravity compensation, base position weights x100 (the paper's let the base sink), "
                        "base orientation weights x4 (yaw amplitude 0.88 -> 0.94)")
    p.add_argument("--Tf", type=_positive_float, default=d.Tf, help="final horizon length [s]")
    p.add_argument("--alpha", type=_positive_float, default=d.alpha, help="horizon growth rate of (37)")
    p.add_argument("--kv", type=float, default=d.k_v, help="Baumgarte velocity gain k_v")
    p.add_argument("--kq", type=float, default=d.k_q, help="Baumgarte position gain k_q")
    p.add_argument("--robot", default=d.robot,
                   help="the quadruped: a configured robot of example-robot-data (anymal, solo12; "
                        "idmpc.experiments.quadruped)")
    p.add_argument("--out", type=_output_dir, default="out/anymal", help="output directory")
    p.add_argument("--json", type=_output_file, default=None, help="JSON summary path (default: in --out)")
    p.add_argument("--snapshots", action="store_true", help="render MuJoCo snapshots like Fig. 3 (PNG)")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=False,
                   help="also write an MP4 replay of the run (in --out), rendered offscreen by MuJoCo from the log")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_disturbance_arguments(p)
    add_anymal_limit_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args, on_step=None) -> int:
    """Run the ``anymal`` subcommand; print the JSON summary; return the exit code."""
    import json
    try:
        settings = AnymalSettings(N=args.N, kmax=args.kmax, duration=args.duration, weights=args.weights,
                                  Tf=getattr(args, "Tf", AnymalSettings.Tf),
                                  alpha=getattr(args, "alpha", AnymalSettings.alpha),
                                  k_v=getattr(args, "kv", AnymalSettings.k_v),
                                  k_q=getattr(args, "kq", AnymalSettings.k_q),
                                  controller=getattr(args, "controller", AnymalSettings.controller),
                                  newton_iterations=getattr(args, "newton_iterations",
                                                            AnymalSettings.newton_iterations),
                                  robot=getattr(args, "robot", AnymalSettings.robot),
                                  mu=getattr(args, "mu", None),
                                  torque_limits=getattr(args, "torque_limits", AnymalSettings.torque_limits))
        disturbances = disturbances_from_args(args)
        if disturbances is not None:
            disturbances.check(quadruped_config(settings.robot).load())
    except ValueError as e:
        log.error("bad settings: %s", e)
        return 2
    on_step = on_step or getattr(args, "on_step", None)
    try:
        summary = run_anymal(settings, out_dir=args.out, json_path=args.json, progress=not args.no_progress,
                             snapshots=args.snapshots, on_step=on_step, disturbances=disturbances)
    except NotImplementedError as e:  # the controller cannot take the problem (C/GMRES and inequalities)
        log.error("bad settings: %s", e)
        return 2
    if getattr(args, "video", False) and summary["n_updates"]:
        summary["files"]["video"] = str(_replay_video(settings, summary))
        write_json(summary["files"]["json"], summary)
    keys = ["success", "failure", "fell", "fell_reason", "max_base_height_error", "yaw_tracking_rms",
            "yaw_amplitude_ratio", "max_foot_slip", "max_contact_error", "update_time_ms", "timing",
            "optimality_error", "kkt_after_update", "constraints", "n_updates", "weights_reason", "files"]
    sys.stdout.write(json.dumps({k: summary.get(k) for k in keys}, indent=2) + "\n")
    return 0 if summary["success"] else 1
