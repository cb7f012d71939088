"""Experiment 4.1: swing-up of the n-link arm with a passive joint."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..closedloop import ClosedLoopError, DisturbanceCompensation, MomentumObserver, PinocchioPlant, simulate
from ..plotting import plot_arm_run
from ..problem import Horizon, quadratic_problem
from ..robot import planar_arm
from .common import machine_line, timing_stats_ms, write_json
from .floors import FloorSampler, NewtonFloor, stage_call, stages_per_call
from .limit_options import (
    ConstraintMonitor,
    check_components,
    check_joint_limits,
    check_torque_limit,
    limit_plant,
    swingup_inequalities,
)

log = logging.getLogger(__name__)

SIMULATORS = ("mujoco", "pinocchio")
FORMULATIONS = ("id", "fd")
CONTROLLERS = ("cgmres", "ipopt", "newton")


@dataclass
class SwingupSettings:
    """The paper's settings of Section 4.1 are the defaults."""

    links: int = 4
    passive: tuple[int, ...] = (4,)  # 1-based joint indices, as in the paper
    N: int = 30
    kmax: int = 5
    Tf: float = 1.5
    alpha: float = 1.0
    sampling_period: float = 1e-3
    duration: float = 10.0
    Qq: float = 1.0
    Qv: float = 0.1
    Qa: float = 0.005
    R: float = 1e-4
    h: float = 1e-8
    simulator: str = "mujoco"
    formulation: str = "id"
    controller: str = "cgmres"
    delay_compensation: bool = False
    disturbance_estimate: bool = False  # offset-free: a momentum observer's estimate in the model (u = ID - d)
    disturbance_time_constant: float = 0.1  # [s], the observer's
    q0: tuple[float, ...] | None = None  # default: hanging, [-pi, 0, ..., 0]
    #: |u_j| <= torque_limit [N m] on the actuated joints (one number or one per actuated joint), in the problem
    #: (TorqueLimits) and the plant; None: none (the paper's problem)
    torque_limit: float | tuple[float, ...] | None = None
    #: joint position limits in the problem (JointPositionLimits) and MuJoCo's joint ranges: 'urdf' (the robot's)
    #: or (lower, upper) pairs [rad], one for every joint or one per joint; None: none
    joint_limits: str | tuple | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.simulator not in SIMULATORS:
            raise ValueError(f"simulator must be one of {SIMULATORS}, got {self.simulator!r}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if isinstance(self.links, bool) or not isinstance(self.links, int) or self.links < 1:
            raise ValueError(f"links must be an integer >= 1, got {self.links!r}")
        for j in self.passive:
            if not 1 <= j <= self.links:
                raise ValueError(f"passive joint {j} out of range 1..{self.links} (1-based, as in the paper)")
        if len(set(self.passive)) >= self.links:
            raise ValueError("at least one joint must be actuated")
        if not (self.duration > 0 and np.isfinite(self.duration)):
            raise ValueError(f"duration must be positive, got {self.duration}")
        if not (self.sampling_period > 0 and np.isfinite(self.sampling_period)):
            raise ValueError(f"sampling period must be positive, got {self.sampling_period}")
        if self.disturbance_estimate and (self.controller == "ipopt" or
                                          (self.controller == "cgmres" and self.formulation == "fd")):
            raise ValueError("the disturbance estimate needs the inverse-dynamics model: controller 'cgmres' with "
                             "formulation 'id', or 'newton'")
        if not (self.disturbance_time_constant > 0 and np.isfinite(self.disturbance_time_constant)):
            raise ValueError(f"disturbance time constant must be positive, got {self.disturbance_time_constant}")
        actuated = [f"joint{j}" for j in range(1, self.links + 1) if j not in set(self.passive)]
        self.torque_limit = check_torque_limit(self.torque_limit, len(actuated), actuated)
        self.joint_limits = check_joint_limits(self.joint_limits)

    def initial_state(self):
        q0 = np.zeros(self.links) if self.q0 is None else np.asarray(self.q0, dtype=float)
        if self.q0 is None:
            q0[0] = -np.pi
        return q0, np.zeros(self.links)


def make_robot(settings: SwingupSettings):
    """The n-link arm of the settings (the controller's model)."""
    return planar_arm(settings.links, passive=[j - 1 for j in settings.passive])


def check_limits(settings: SwingupSettings) -> None:
    """The limit settings against the robot (the components' checks) and the initial state inside the joint
    limits; ``ValueError`` naming the problem."""
    q0, _ = settings.initial_state()
    robot = make_robot(settings)
    try:
        check_components(robot, swingup_inequalities(settings.torque_limit, settings.joint_limits), q0)
    except ValueError as e:
        if settings.joint_limits == "urdf" and "no finite position limit" in str(e):
            raise ValueError(f"{e}: the robot {robot.name!r} has no position limits in its model (URDF); give them "
                             "as --joint-limits=LO:HI[,...]") from None
        raise


def build(settings: SwingupSettings):
    """The robot, the problem (38)-(39) and the controller of the settings."""
    robot = make_robot(settings)
    horizon = Horizon(N=settings.N, Tf=settings.Tf, alpha=settings.alpha)
    problem = quadratic_problem(robot, np.zeros(robot.nq), settings.Qq, settings.Qv, settings.Qa, settings.R, horizon,
                                inequalities=swingup_inequalities(settings.torque_limit, settings.joint_limits))
    controller = make_controller(problem, settings)
    return robot, problem, controller


def make_controller(problem, settings: SwingupSettings):
    if settings.controller == "ipopt":
        from ..solver.ipopt import IpoptMPC, IpoptSettings
        return IpoptMPC(problem, IpoptSettings(), sampling_period=settings.sampling_period)
    if settings.controller == "newton":
        from ..solver.newton import NewtonRiccati, NewtonSettings
        return NewtonRiccati(problem, NewtonSettings(sampling_period=settings.sampling_period))
    from ..solver import CGMRES, CGMRESSettings
    if settings.formulation == "fd":
        from ..formulation.forward_dynamics import ForwardDynamicsFormulation
        formulation = ForwardDynamicsFormulation(problem)
    else:
        from ..formulation import InverseDynamicsFormulation
        formulation = InverseDynamicsFormulation(problem)
    return CGMRES(formulation, CGMRESSettings(kmax=settings.kmax, h=settings.h,
                                              sampling_period=settings.sampling_period,
                                              delay_compensation=settings.delay_compensation))


def loop_controller(controller, robot, settings: SwingupSettings):
    """What the closed loop runs: the controller, or with ``disturbance_estimate`` the controller fed by a
    momentum observer's estimate of the disturbance."""
    if not settings.disturbance_estimate:
        return controller
    observer = MomentumObserver(robot, settings.disturbance_time_constant, settings.sampling_period)
    return DisturbanceCompensation(controller, observer)


def make_plant(robot, settings: SwingupSettings):
    if settings.simulator == "mujoco":
        from ..closedloop.mujoco_plant import MujocoPlant
        return MujocoPlant(robot)
    return PinocchioPlant(robot)


def summarize(run, settings: SwingupSettings, robot, failure: str | None = None, floor: FloorSampler | None = None,
              line_search=None) -> dict:
    """The JSON summary of a swing-up run."""
    t = run.t
    last = t >= (t[-1] - 1.0 + 1e-9) if len(t) else np.zeros(0, bool)
    passive = robot.passive_dofs
    fin_q = float(np.abs(run.q[last]).max()) if last.any() else float("nan")  # q_ref = 0
    fin_v = float(np.abs(run.v[last]).max()) if last.any() else float("nan")
    err = run.optimality_error
    ok = failure is None and fin_q < 0.05 and fin_v < 0.1
    return {
        "success": bool(ok),
        "failure": failure,
        "final_config_error": fin_q,
        "final_velocity": fin_v,
        "max_abs_passive_torque_applied": float(np.abs(run.u_applied[:, passive]).max()) if len(t) else 0.0,
        "max_abs_passive_torque_planned": float(np.abs(run.u[:, passive]).max()) if len(t) else 0.0,
        "update_time_ms": timing_stats_ms(run.update_time),
        "optimality_error": {"mean": float(np.mean(err)) if len(err) else None,
                             "max": float(np.max(err)) if len(err) else None,
                             "final": float(err[-1]) if len(err) else None},
        "n_updates": int(len(t)),
        **_floor_entry(run, settings, floor, line_search),
        "simulated_time": float(t[-1] + settings.sampling_period) if len(t) else 0.0,
        "settings": asdict(settings),
        "machine": machine_line(),
    }


def _floor_entry(run, settings, floor, line_search=None) -> dict:
    """The floor of the update, measured during the run: (kmax + 3) N t(stage call) for C/GMRES; for a
    Gauss-Newton iteration N (t(stage call) + mean trials x t(line-search stage)), every Pinocchio call
    the iteration makes (``line_search`` = (seconds per stage of one trial point, trials per update))."""
    if floor is None or floor.call is None or settings.controller == "ipopt":
        return {}
    stage = floor.seconds
    evaluations = settings.kmax + 3 if settings.controller == "cgmres" else 1
    floor_ms = evaluations * settings.N * stage * 1e3
    extra = {}
    if line_search is not None:
        t_trial, trials = line_search
        mean_trials = float(np.mean(trials)) if len(trials) else 0.0
        floor_ms += mean_trials * settings.N * t_trial * 1e3
        extra = {"line_search_call_us": t_trial * 1e6, "line_search_trials_mean": mean_trials,
                 "line_search_trials_max": int(np.max(trials)) if len(trials) else 0}
    med = float(np.median(run.update_time)) * 1e3 if len(run) else float("nan")
    return {"floor_ms": floor_ms, "stage_call_us": stage * 1e6, "stages_per_call": floor.stages,
            "stage_call": "computeRNEADerivatives" if settings.formulation == "id" else "computeABADerivatives",
            **extra, "median_update_over_floor": med / floor_ms}


def run_swingup(settings: SwingupSettings, out_dir: str | Path = "out/swingup", json_path: str | Path | None = None,
                progress: bool = True, plot: bool = True, on_step=None, disturbances=None) -> dict:
    """Run the swing-up in closed loop; write the log (.npz), the figure (.png) and the JSON summary.

    Returns the summary. On divergence the log of the run so far is written too,
    and the summary has ``success = False`` and ``failure`` set. ``disturbances``
    (:class:`~idmpc.closedloop.disturbances.Disturbances`): the plant is built from
    its mismatched model, the loop disturbed by the rest; the summary records them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    robot, problem, controller = build(settings)
    plant = make_plant(robot if disturbances is None else disturbances.plant_robot(robot), settings)
    limit_plant(plant, problem)
    monitor = ConstraintMonitor(problem, controller, plant) if problem.inequalities else None
    q0, v0 = settings.initial_state()
    # Ipopt solves the FD NLP, Newton the ID one
    formulation = {"ipopt": "fd", "newton": "id"}.get(settings.controller, settings.formulation)
    tag = f"swingup_{settings.controller}_{formulation}_{settings.simulator}"
    meta = {"experiment": "swingup", "settings": asdict(settings), "robot": robot.name,
            "passive_dofs": robot.passive_dofs.tolist()}
    failure = None
    floor = FloorSampler(None)
    trials = []

    def step_hook(k, p):
        if floor.call is None:  # after the controller's init: how its stage loop calls Pinocchio
            K = stages_per_call(controller) if settings.formulation == "id" or settings.controller == "newton" else 1
            floor.call, floor.stages = stage_call(robot, "id" if settings.controller == "newton" else
                                                  settings.formulation, K), K
        floor(k, p)
        if settings.controller == "newton":
            trials.append(controller.info.trials)
        if monitor is not None:
            monitor(k, p)
        if on_step is not None:
            on_step(k, p)

    try:
        run = simulate(plant, loop_controller(controller, robot, settings), q0, v0, settings.duration,
                       settings.sampling_period, progress=progress, meta=meta, on_step=step_hook,
                       disturbances=disturbances)
    except ClosedLoopError as e:
        failure = str(e)
        run = e.log
        log.error("%s", failure)
    finally:
        plant.close()
    files = {"log": str(run.save(out_dir / f"{tag}.npz"))}
    if plot and len(run):
        title = {"cgmres": f"{settings.links}-link swing-up, C/GMRES ({settings.formulation.upper()})",
                 "ipopt": f"{settings.links}-link swing-up, Ipopt (FD)",
                 "newton": f"{settings.links}-link swing-up, Gauss-Newton/Riccati (ID)"}[settings.controller]
        files["figure"] = str(plot_arm_run(run, out_dir / f"{tag}.png", title=title + f", {settings.simulator}",
                                           passive_dofs=robot.passive_dofs))
    line_search = None
    if settings.controller == "newton" and len(run):
        t_trial = NewtonFloor(controller).line_search(run.q[-1], run.v[-1], controller.A[0])
        line_search = (t_trial, trials)
    summary = summarize(run, settings, robot, failure, floor, line_search)
    if disturbances is not None:
        summary["disturbances"] = disturbances.to_dict()
    if monitor is not None:
        summary["constraints"] = monitor.summary(run)
    summary["files"] = files
    json_path = Path(json_path) if json_path else out_dir / f"{tag}.json"
    summary["files"]["json"] = str(json_path)
    write_json(json_path, summary)
    return summary
