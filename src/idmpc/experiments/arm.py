"""A manipulator's end effector tracks a circle, orientation held: Newton (one iteration per update) at 1 kHz
on the inverse-dynamics formulation, in MuJoCo under the URDF's torque limits and joint ranges.

The task: the tool frame's origin follows a circle of radius ``radius`` at ``frequency`` in the plane
``plane`` of the world through its initial position (the circle starts there: the centre is one radius
along the plane's second axis), the radius ramped up smoothly (3 s² - 2 s³ of s = t / ramp) over the
first ``ramp`` seconds, the tool's orientation held at its initial one. The cost is the tool's
placement error in SE(3), log6(M_ref(t)⁻¹ M(q)) (:class:`~idmpc.problem.task_costs.FramePlacementCost`),
with small posture, velocity, acceleration and torque terms; the terminal cost is the velocity term
(``terminal_placement`` adds the placement term there too).

What is the robot's is a configuration (:class:`ArmConfig`): the tool frame and the initial joint
angles. The UR5 is the default: 6 joints against the Panda's 7 plus 2 finger joints (nv 9), so a
shorter update, and on this circle it tracks closer and asks for a smaller fraction of its URDF torque
limits than the Panda (the paired figures are in BENCHMARKS.md). Any URDF path runs with ``tip`` given (initial angles: the middle
of the joint ranges, or zero without range).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

from ..argtypes import HelpFormatter as _Formatter
from ..argtypes import output_dir as _output_dir
from ..argtypes import output_file as _output_file
from ..argtypes import positive_float as _positive_float
from ..argtypes import positive_int as _positive_int
from ..closedloop import ClosedLoopError, simulate
from ..problem import Cost, Horizon, Problem, vectorized
from .common import machine_line, timing_stats_ms, write_json
from .floors import FloorSampler, NewtonFloor, newton_update_floor

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ArmConfig:
    """What is a manipulator's own: the tool frame and the initial joint angles (None: the middle of the
    joint ranges)."""

    tip: str
    q0: tuple[float, ...] | None = None


#: the manipulators of example-robot-data the command knows by name
ARM_CONFIGS: dict[str, ArmConfig] = {
    # elbow bent, tool pointing down: the shoulder holds 35 N m of gravity (limit 150)
    "ur5": ArmConfig("tool0", (0.0, -1.0, 1.8, -2.37, -1.5708, 0.0)),
    # Franka's "ready" pose, fingers half open
    "panda": ArmConfig("panda_hand_tcp", (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02, 0.02)),
}

#: the circle's plane: its two axes in the world
PLANES = {"yz": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), "xz": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
          "xy": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))}


@dataclass
class ArmSettings:
    """The manipulator demo's settings (its defaults are the acceptance run's)."""

    robot: str = "ur5"
    #: the tool frame (default: the robot's :class:`ArmConfig`)
    tip: str | None = None
    radius: float = 0.1
    frequency: float = 0.5
    ramp: float = 1.0
    plane: str = "yz"
    duration: float = 6.0
    #: the window of the tracking statistics: the last ``window`` seconds
    window: float = 4.0
    #: 6 stages over 0.1 s: within the tracking target with the fewest stages (BENCHMARKS.md); a shorter
    #: horizon tracks worse, a longer one costs stages the 1 kHz update cannot afford
    N: int = 6
    Tf: float = 0.1
    sampling_period: float = 1e-3
    #: placement weights: (linear, angular), per axis
    W_position: float = 1e4
    W_orientation: float = 1e3
    Qq: float = 1e-2
    Qv: float = 1e-1
    Qa: float = 1e-5
    #: a smaller torque weight lets the first updates ask the shoulder for nearly its whole limit
    Qu: float = 1e-5
    newton_iterations: int = 1
    #: the placement term in the terminal cost too. Off by default: the tracking stays within its targets
    #: without it and the update is shorter (one task term fewer to evaluate; figures in BENCHMARKS.md)
    terminal_placement: bool = False
    q0: tuple[float, ...] | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.plane not in PLANES:
            raise ValueError(f"plane must be one of {tuple(PLANES)}, got {self.plane!r}")
        for name in ("N", "newton_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("radius", "frequency", "duration", "window", "Tf", "sampling_period", "W_position",
                     "W_orientation"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("ramp", "Qq", "Qv", "Qa", "Qu"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        n = self.duration / self.sampling_period
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"duration {self.duration} is not a multiple of the sampling period {self.sampling_period}")


# ---------------------------------------------------------------------------------------- robot
def load_arm(name_or_urdf: str):
    """(Robot, ArmConfig or None) of an example-robot-data name or a URDF path (fixed base).

    Raises ``ValueError`` naming the problem: an unknown name that is no file, a floating-base robot."""
    from ..robot import Robot
    from ..robot.library import EXAMPLE_ROBOTS
    from ..robot.library import load as load_example
    if name_or_urdf in EXAMPLE_ROBOTS:
        if EXAMPLE_ROBOTS[name_or_urdf].floating_base:
            raise ValueError(f"robot {name_or_urdf!r} is a legged robot (free-flyer base), not a manipulator; "
                             f"manipulators: {', '.join(sorted(ARM_CONFIGS))} or a URDF path")
        return load_example(name_or_urdf), ARM_CONFIGS.get(name_or_urdf)
    path = Path(name_or_urdf)
    if path.suffix.lower() != ".urdf" or not path.is_file():
        raise ValueError(f"robot {name_or_urdf!r} is neither a manipulator of example-robot-data "
                         f"({', '.join(sorted(ARM_CONFIGS))}) nor a URDF file")
    return Robot.from_urdf(path, name=path.stem), None


def initial_configuration(robot, config: ArmConfig | None, q0=None) -> np.ndarray:
    """q0 given, else the configuration's, else the middle of the joint ranges (zero where a joint has none)."""
    if q0 is None and config is not None and config.q0 is not None:
        q0 = config.q0
    if q0 is not None:
        q = np.asarray(q0, dtype=float)
        if q.shape != (robot.nq,):
            raise ValueError(f"q0 must have {robot.nq} entries for {robot.name!r}, got {q.shape}")
        return q
    lo, hi = robot.position_limits
    return np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)


# ---------------------------------------------------------------------------------------- task
class CircleTarget:
    """The tool's reference placement M_ref(t) (4x4): the circle in the plane through the initial position,
    radius ramped up over [0, ramp], rotation the initial one; ``positions(t)`` (K, 3)."""

    def __init__(self, M0: np.ndarray, radius: float, frequency: float, ramp: float, plane: str):
        self.R0 = np.array(M0[:3, :3])
        self.p0 = np.array(M0[:3, 3])
        self.e1, self.e2 = (np.array(a, dtype=float) for a in PLANES[plane])
        self.radius, self.frequency, self.ramp = float(radius), float(frequency), float(ramp)
        self._template = np.eye(4)
        self._template[:3, :3] = self.R0

    def radius_at(self, t) -> np.ndarray:
        """rho(t): the radius, ramped up by 3 s² - 2 s³, s = t / ramp clipped to [0, 1]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return _circle(t, self._template, self.p0, self.e1, self.e2, self.radius,
                                                      2.0 * math.pi * self.frequency, self.ramp, np.empty((0, 4, 4)))

    def positions(self, t) -> np.ndarray:
        """p_ref(t) (K, 3): p0 + rho(t) (sin(w t) e1 + (1 - cos(w t)) e2): the circle through p0, centre
        p0 + rho e2, starting at p0 towards e1."""
        return self(t)[:, :3, 3]

    def __call__(self, t) -> np.ndarray:
        """M_ref at the K times (K, 4, 4), a new array per call (the solver keeps a grid's references)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        M = np.empty((t.shape[0], 4, 4))
        _circle(t, self._template, self.p0, self.e1, self.e2, self.radius, 2.0 * math.pi * self.frequency,
                self.ramp, M)
        return M


@njit(cache=True)
def _circle(t, template, p0, e1, e2, radius, w, ramp, out):
    """rho(t) (K,) and, if ``out`` has K rows, out[k] = the template with translation p_ref(t_k) (the
    target's equations, compiled: the solver asks for them twice per update)."""
    K = t.shape[0]
    rho = np.empty(K)
    for k in range(K):
        if ramp > 0.0:
            s = min(1.0, max(0.0, t[k] / ramp))
            rho[k] = radius * s * s * (3.0 - 2.0 * s)
        else:
            rho[k] = radius
        if out.shape[0] == K:
            a, b = rho[k] * math.sin(w * t[k]), rho[k] * (1.0 - math.cos(w * t[k]))
            for i in range(4):
                for j in range(4):
                    out[k, i, j] = template[i, j]
            for i in range(3):
                out[k, i, 3] = p0[i] + a * e1[i] + b * e2[i]
    return rho


def tool_placements(robot, tip: str, Q: np.ndarray) -> np.ndarray:
    """The tool frame's placements (K, 4, 4) at the configurations Q (K, nq)."""
    data = robot.create_data()
    fid = robot.frame_id(tip)
    out = np.empty((len(Q), 4, 4))
    for k, q in enumerate(Q):
        pin.framesForwardKinematics(robot.model, data, q)
        out[k] = data.oMf[fid].homogeneous
    return out


def build_problem(settings: ArmSettings, robot, tip: str, q0: np.ndarray):
    """(problem, target): the placement-tracking FHOCP from q0."""
    M0 = tool_placements(robot, tip, q0[None])[0]
    target = CircleTarget(M0, settings.radius, settings.frequency, settings.ramp, settings.plane)
    ref = vectorized(target)
    W = np.r_[np.full(3, settings.W_position), np.full(3, settings.W_orientation)]
    stage = (Cost().frame_placement(tip, W, ref).configuration(settings.Qq, q0).velocity(settings.Qv)
             .acceleration(settings.Qa).torque(settings.Qu))
    terminal = Cost(terminal=True).velocity(settings.Qv)
    if settings.terminal_placement:
        terminal.frame_placement(tip, W, ref)
    problem = Problem(robot, stage, terminal, Horizon(N=settings.N, Tf=settings.Tf, alpha=1.0))
    return problem, target


# ---------------------------------------------------------------------------------------- run
def tracking_errors(robot, tip: str, target: CircleTarget, t, Q):
    """(position error norms (K,) m, orientation error angles (K,) rad) of the tool against the target."""
    M = tool_placements(robot, tip, Q)
    pos = np.linalg.norm(M[:, :3, 3] - target.positions(t), axis=1)
    ori = np.array([np.linalg.norm(pin.log3(target.R0.T @ Mk[:3, :3])) for Mk in M])
    return pos, ori, M


def summarize(run, settings, robot, tip, target, failure, floor_ms, trials, plant_desc):
    t, n = run.t, len(run.t)
    targets = {"position_rms_mm": 1.0, "orientation_rms_mrad": 2.0, "median_update_ms": 0.5}
    out = {"robot": robot.name, "tip": tip, "failure": failure, "n_updates": int(n), "targets": targets}
    if n == 0:
        out["success"] = False
        return out
    pos, ori, M = tracking_errors(robot, tip, target, t, run.q)
    win = t >= (t[-1] + settings.sampling_period) - settings.window - 1e-9
    lim = robot.effort_limit[robot.actuated_dofs]
    ua = np.abs(run.u_applied[:, robot.actuated_dofs])
    uc = np.abs(run.u[:, robot.actuated_dofs])
    lo, hi = robot.position_limits
    finite = np.isfinite(lo) & np.isfinite(hi)
    margin = np.minimum(run.q - lo, hi - run.q)[:, finite] if finite.any() else np.zeros((n, 0))
    stats = timing_stats_ms(run.update_time)
    pos_rms = float(np.sqrt(np.mean(pos[win] ** 2)))
    ori_rms = float(np.sqrt(np.mean(ori[win] ** 2)))
    torque_violation = bool(np.any(uc > lim * (1 + 1e-9)))
    joint_violation = bool(margin.size and margin.min() < 0)
    met = (failure is None and 1e3 * pos_rms <= targets["position_rms_mm"]
           and 1e3 * ori_rms <= targets["orientation_rms_mrad"] and not torque_violation and not joint_violation
           and abs(t[-1] + settings.sampling_period - settings.duration) < 1e-6)
    # the update time is the machine's as much as the controller's: reported beside the outcome, not in it
    fast = stats["median"] is not None and stats["median"] <= targets["median_update_ms"]
    out.update({
        "success": bool(met),
        "update_time_target_met": bool(fast),
        "tracking": {"window_s": settings.window,
                     "position_rms_mm": 1e3 * pos_rms, "position_max_mm": 1e3 * float(pos[win].max()),
                     "orientation_rms_mrad": 1e3 * ori_rms, "orientation_max_mrad": 1e3 * float(ori[win].max()),
                     "position_max_whole_run_mm": 1e3 * float(pos.max())},
        "limits": {"torque_violation": torque_violation, "joint_limit_violation": joint_violation,
                   "max_torque_over_limit_commanded": float((uc / lim).max()),
                   "max_torque_over_limit_applied": float((ua / lim).max()),
                   "effort_limit": lim.tolist(),
                   "min_joint_limit_margin_rad": float(margin.min()) if margin.size else None},
        "update_time_ms": stats,
        "timing": {"update_floor_ms": floor_ms,
                   "floor": "N x (t(stage) + mean trials x t(line-search stage)) + the task terms' Pinocchio calls",
                   "median_update_over_floor": (stats["median"] / floor_ms) if stats["median"] and floor_ms else None,
                   "line_search_trials_mean": float(np.mean(trials)) if trials else None},
        "plant": plant_desc,
    })
    return out


class CpuTimed:
    """A controller whose updates also record their CPU time (``time.thread_time``) in ``cpu_seconds``: on a
    shared machine the wall time (the log's ``update_time``) also counts the waits for a core."""

    def __init__(self, controller):
        import time
        self._controller, self._clock = controller, time.thread_time
        self.cpu_seconds: list[float] = []

    def update(self, t, q, v):
        s = self._clock()
        u = self._controller.update(t, q, v)
        self.cpu_seconds.append(self._clock() - s)
        return u

    def __getattr__(self, name):
        return getattr(self._controller, name)


def run_arm(settings: ArmSettings, out_dir="out/arm", json_path=None, progress: bool = True, video=None,
            plot: bool = True) -> dict:
    """Run the demo; write the log (.npz), the figures (.png), the JSON summary and, with ``video`` (a path),
    an MP4 replay. Returns the summary."""
    from ..closedloop.mujoco_plant import MujocoPlant
    from ..solver.newton import NewtonRiccati, NewtonSettings
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    robot, config = load_arm(settings.robot)
    tip = settings.tip or (config.tip if config is not None else None)
    if tip is None:
        raise ValueError(f"robot {settings.robot!r} has no known tool frame: name it (tip / --tip)")
    robot.frame_id(tip)  # an unknown frame raises naming it
    q0 = initial_configuration(robot, config, settings.q0)
    problem, target = build_problem(settings, robot, tip, q0)
    controller = NewtonRiccati(problem, NewtonSettings(sampling_period=settings.sampling_period,
                                                       max_iter_per_update=settings.newton_iterations))
    plant = MujocoPlant(robot, joint_limits=True)
    trials = []
    timed = CpuTimed(controller)
    newton_floor = NewtonFloor(controller)

    def measure():
        q, v = plant.state()
        return newton_floor.stage(q, v, controller.A[0], None, repeats=40)
    floor = FloorSampler(None, every=500, measure=measure)

    def on_step(k, plant_):
        trials.append(controller.info.trials)
        if k > 0:
            floor(k, plant_)
    tag = f"arm_{robot.name}"
    meta = {"experiment": "arm", "settings": asdict(settings), "robot": robot.name, "tip": tip, "q0": q0.tolist()}
    failure = None
    try:
        run = simulate(plant, timed, q0, np.zeros(robot.nv), settings.duration, settings.sampling_period,
                       progress=progress, meta=meta, on_step=on_step)
    except ClosedLoopError as e:
        failure, run = str(e), e.log
        log.error("%s", failure)
    plant_desc = plant.describe()
    qs = run.q[-1] if len(run) else q0
    fl = newton_update_floor(controller, qs, np.zeros(robot.nv), controller.A[0], None,
                             trials=float(np.mean(trials)) if trials else 1.0,
                             iterations=settings.newton_iterations,
                             stage_s=floor.seconds if floor.samples else None)
    floor_ms = fl["floor_ms"]
    files = {"log": str(run.save(out_dir / f"{tag}.npz"))}
    summary = summarize(run, settings, robot, tip, target, failure, floor_ms, trials, plant_desc)
    if "timing" in summary:
        cpu = timing_stats_ms(np.asarray(timed.cpu_seconds))
        summary["update_cpu_time_ms"] = cpu
        summary["timing"]["median_update_cpu_over_floor"] = cpu["median"] / floor_ms if cpu["median"] else None
        summary["timing"].update({"stage_pinocchio_us": 1e6 * fl["stage_s"],
                                  "stage_line_search_us": 1e6 * fl["line_search_s"],
                                  "task_pinocchio_us": 1e6 * fl["task_s"],
                                  "task_trial_pinocchio_us": 1e6 * fl["task_trial_s"],
                                  "floor_samples": len(floor.samples)})
    if len(run) and plot:
        files.update(plot_arm_tracking(run, robot, tip, target, settings, out_dir / tag))
    if video and len(run):
        from ..closedloop.video import render_log_video
        files["video"] = str(render_log_video(run, robot=robot, path=video, plant=plant))
    plant.close()
    summary.update({"settings": asdict(settings), "machine": machine_line()})
    json_path = Path(json_path) if json_path else out_dir / f"{tag}.json"
    files["json"] = str(json_path)
    summary["files"] = files
    write_json(json_path, summary)
    return summary


def plot_arm_tracking(run, robot, tip, target, settings, stem: Path) -> dict:
    """Figures: the path (target and tool in the circle's plane), the errors over time, the torques against
    their limits. Returns {name: path}."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = run.t
    pos, ori, M = tracking_errors(robot, tip, target, t, run.q)
    e1, e2 = target.e1, target.e2
    ref = target.positions(t) - target.p0
    act = M[:, :3, 3] - target.p0
    files = {}
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(1e3 * ref @ e1, 1e3 * ref @ e2, "k--", lw=1, label="target")
    ax.plot(1e3 * act @ e1, 1e3 * act @ e2, "C0", lw=1, label="tool")
    ax.set_xlabel(f"{settings.plane[0]} [mm]")
    ax.set_ylabel(f"{settings.plane[1]} [mm]")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title(f"{robot.name}: {tip} on a {1e3 * settings.radius:.0f} mm circle at {settings.frequency} Hz")
    files["path"] = str(_save(fig, stem.with_name(stem.name + "_path.png")))
    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axs[0].semilogy(t, np.maximum(1e3 * pos, 1e-6))
    axs[0].set_ylabel("position error [mm]")
    axs[1].semilogy(t, np.maximum(1e3 * ori, 1e-6))
    axs[1].set_ylabel("orientation error [mrad]")
    axs[1].set_xlabel("t [s]")
    for a in axs:
        a.axvspan(t[-1] - settings.window, t[-1], color="0.9", zorder=0)
        a.grid(True, which="both", alpha=0.3)
    files["errors"] = str(_save(fig, stem.with_name(stem.name + "_errors.png")))
    act_dofs = robot.actuated_dofs
    lim = robot.effort_limit[act_dofs]
    fig, ax = plt.subplots(figsize=(7, 4))
    for j, dof in enumerate(act_dofs):
        ax.plot(t, run.u_applied[:, dof] / lim[j], lw=1, label=robot.joint_names[dof] if dof < len(robot.joint_names)
                else str(dof))
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.axhline(-1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("torque / URDF limit")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7, ncol=3)
    files["torques"] = str(_save(fig, stem.with_name(stem.name + "_torques.png")))
    return files


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------- CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``arm`` subcommand."""
    d = ArmSettings()
    p = subparsers.add_parser(
        "arm", formatter_class=_Formatter,
        help="a manipulator's tool tracks a circle, orientation held (Newton at 1 kHz, MuJoCo, URDF limits)",
        description="The end effector of a manipulator (UR5 by default) tracks a circle (0.1 m, 0.5 Hz, the radius "
                    "ramped up over the first second) with its orientation held, by the Gauss-Newton/Riccati "
                    "real-time iteration (one iteration per update) at 1 kHz in MuJoCo, under the URDF's torque "
                    "limits and joint ranges. Writes the log (.npz), figures (.png), the JSON summary (also "
                    "printed) and, with --video, an MP4. Exit code 0 if it met its targets (1 mm rms position, "
                    "2 mrad rms orientation over the last 4 s, no limit violation), 1 otherwise, 2 bad usage; "
                    "the summary's update_time_target_met says whether the median update was <= 0.5 ms on "
                    "this machine.")
    p.add_argument("--robot", default=d.robot,
                   help=f"an example-robot-data manipulator ({', '.join(sorted(ARM_CONFIGS))}) or a URDF path "
                        "(then --tip)")
    p.add_argument("--tip", default=None, help="the tool frame (default: the robot's)")
    p.add_argument("--duration", type=_positive_float, default=d.duration, help="simulated time [s]")
    p.add_argument("--radius", type=_positive_float, default=d.radius, help="circle radius [m]")
    p.add_argument("--frequency", type=_positive_float, default=d.frequency, help="[Hz]")
    p.add_argument("--plane", choices=tuple(PLANES), default=d.plane, help="the circle's plane (world axes)")
    p.add_argument("--N", type=_positive_int, default=d.N, help="horizon discretisation steps")
    p.add_argument("--Tf", type=_positive_float, default=d.Tf, help="horizon length [s]")
    p.add_argument("--newton-iterations", type=_positive_int, default=d.newton_iterations,
                   help="Gauss-Newton iterations per update")
    p.add_argument("--out", type=_output_dir, default="out/arm", help="output directory")
    p.add_argument("--json", type=_output_file, default=None, help="JSON summary path (default: in --out)")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=False,
                   help="also write an MP4 replay of the run (in --out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run the ``arm`` subcommand; print the JSON summary; return the exit code."""
    import json
    try:
        settings = ArmSettings(robot=args.robot, tip=args.tip, duration=args.duration, radius=args.radius,
                               frequency=args.frequency, plane=args.plane, N=args.N, Tf=args.Tf,
                               newton_iterations=args.newton_iterations,
                               window=min(ArmSettings.window, args.duration))
        robot, config = load_arm(settings.robot)
        tip = settings.tip or (config.tip if config is not None else None)
        if tip is None:
            raise ValueError(f"robot {settings.robot!r} has no known tool frame: name it with --tip")
        robot.frame_id(tip)
    except (ValueError, FileNotFoundError) as e:
        log.error("bad settings: %s", e)
        return 2
    out = Path(args.out)
    video = out / f"arm_{robot.name}.mp4" if args.video else None
    summary = run_arm(settings, out_dir=out, json_path=args.json, progress=not args.no_progress, video=video)
    keys = ["success", "failure", "robot", "tip", "tracking", "limits", "update_time_ms", "update_time_target_met",
            "update_cpu_time_ms", "timing", "n_updates", "files"]
    sys.stdout.write(json.dumps({k: summary.get(k) for k in keys}, indent=2) + "\n")
    return 0 if summary["success"] else 1
