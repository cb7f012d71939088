"""A quadruped (ANYmal, or another of :mod:`.quadruped`) walking and trotting in MuJoCo: a gait from a
command, the Newton real-time iteration.

The robot is a :class:`~.quadruped.QuadrupedConfig` (``--robot``; its feet, standing joints, plant, default
speed and gait weights are all that is robot-specific). ANYmal's plant is experiment 4.3's
(:func:`idmpc.closedloop.mujoco_anymal.anymal_plant`: a floor, 1 cm foot spheres), another robot's the generic
:class:`~idmpc.closedloop.mujoco_plant.MujocoPlant` of its configuration; the friction ``mu`` with MuJoCo's
elliptic cone, settled under the configuration's joint PD. The length criteria (lateral drift, base height,
slip), the fall height and the default step height are ANYmal's times the robot's length scale (its standing
base height over ANYmal's; 1 for ANYmal, :func:`criteria`); the velocity criteria are ANYmal's. The controller
:class:`~idmpc.gait.GaitController` (N = 18 over T = 0.5 s by default, one Newton iteration per
2.5 ms update) imposes the friction cone (a :class:`~idmpc.problem.FrictionCone` of the same ``mu``,
the inscribed 4-facet pyramid, on the four feet; an inactive foot's rows are dropped at its swing
stages) and, with ``torque_limits="urdf"``, the URDF's effort limits (:class:`~idmpc.problem.TorqueLimits`),
solved by the interior-point method of :class:`~idmpc.solver.NewtonRiccati`. The summary: fell, the mean base velocity over the last ``window`` seconds of walking
against the command (heading frame), the yaw rate, the lateral drift (the base's distance from its
reference line, across the heading, at the end), the base height error against the reference, the
stance-foot slip (the largest horizontal displacement of a foot over one of its stances, from the
plant's contact spheres while the controller's set has it in stance, after the first 20 ms of the
stance), the update time median / p99 / max (noisy on a shared machine). The outputs: the log, three
figures (:mod:`.gait_plots`) and, with --video, a replay video rendered from the log, listed in the
summary's ``files``.

A script (``--script``, :func:`load_script`) replaces the constant command by a schedule of segments
(:class:`~idmpc.gait.Schedule`: stand or a gait, each with its command) in one closed loop; the summary
then judges each segment (:func:`segment_summary`) and names the one it fell in.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..argtypes import HelpFormatter as _Formatter
from ..argtypes import output_dir as _output_dir
from ..argtypes import positive_float as _positive_float
from ..argtypes import positive_int as _positive_int
from .common import machine_line, timing_stats_ms, write_json
from .floors import newton_update_floor
from .anymal import FALL_HEIGHT  # ANYmal's base is considered fallen below it, as in its twist
from .limit_options import TORQUE_LIMIT_CHOICES as TORQUE_LIMITS

log = logging.getLogger(__name__)

#: the simulated time [s] of a run without a script
DEFAULT_DURATION = 10.0
#: ANYmal's swing apex height [m]; a robot's default is this times its length scale (standing base height
#: over ANYmal's, :meth:`~.quadruped.QuadrupedConfig.length_scale`)
STEP_HEIGHT = 0.1
#: a stance's first seconds left out of the slip (the touchdown's settling into the soft floor)
SLIP_SKIP = 0.02
#: the scripted run (``--script default``): stand, trot forward at 0.3 m/s, turn by pi in place (trotting
#: at pi / 10.5 = 0.299 rad/s, the acceptance's turn rate, for 10.5 s: at pi / 6 rad/s the hind feet slipped
#: up to 6 cm), trot forward again (back to the start), stand; 0.5 s cycles (0.25 s swings) fit each
#: segment whole
DEFAULT_SCRIPT = (
    {"duration": 1.0, "gait": "stand"},
    {"duration": 4.0, "gait": "trot", "vx": 0.3},
    {"duration": 10.5, "gait": "trot", "yaw_rate": math.pi / 10.5},
    {"duration": 4.0, "gait": "trot", "vx": 0.3},
    {"duration": 1.5, "gait": "stand"},
)
#: a segment's first seconds (at most half of it) left out of its judgement (the transition into it)
SEGMENT_SETTLE = 1.0
#: a segment's criteria: each nonzero command component (vx, vy, yaw rate) within 10 % of it over the
#: segment's window, each zero one within 0.05 (m/s, rad/s) of zero
SEGMENT_RATIO, SEGMENT_ZERO = 0.1, 0.05


def load_script(spec: str):
    """The :class:`~idmpc.gait.Schedule` of ``--script``: ``"default"`` (:data:`DEFAULT_SCRIPT`) or a JSON
    file, a list of segments (objects with duration, gait, vx, vy, yaw_rate) or an object with such a list
    under "segments"; ``ValueError`` naming the file and the problem."""
    from ..gait import Schedule
    if spec == "default":
        return Schedule(DEFAULT_SCRIPT)
    path = Path(spec)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"script {spec}: cannot read it ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"script {spec}: not JSON ({e})") from None
    if isinstance(data, dict):
        if set(data) != {"segments"}:
            raise ValueError(f"script {spec}: an object must have one key, \"segments\", got {sorted(data)}")
        data = data["segments"]
    if not isinstance(data, list):
        raise ValueError(f"script {spec}: a script is a list of segments, got {type(data).__name__}")
    try:
        return Schedule(data)
    except (ValueError, TypeError) as e:
        raise ValueError(f"script {spec}: {e}") from None


def segment_summary(t: np.ndarray, vh: np.ndarray, schedule, starts: np.ndarray) -> list:
    """Per segment of ``schedule`` (starting at ``starts``): its window (from :data:`SEGMENT_SETTLE`, at most
    half of it, after its start to its end), the mean heading-frame velocity and yaw rate ``vh`` over it
    against the command, and whether it met the criteria (:data:`SEGMENT_RATIO`, :data:`SEGMENT_ZERO`);
    a segment the run did not reach to its end (it ended or stopped before) did not."""
    out = []
    for seg, a in zip(schedule.segments, starts):
        lo, hi = a + min(SEGMENT_SETTLE, 0.5 * seg.duration), a + seg.duration
        win = (t >= lo) & (t < hi)
        row = {"gait": seg.gait, "start": float(a), "end": float(hi), "window": [float(lo), float(hi)],
               "command": [seg.vx, seg.vy, seg.yaw_rate], "reached": bool(len(t) and t[-1] >= hi - 0.01)}
        if not win.any():
            row.update({"mean": None, "errors": None, "met": False})
            out.append(row)
            continue
        mean = vh[win].mean(axis=0)
        errors, met = {}, row["reached"]
        for name, c, m in zip(("vx", "vy", "yaw_rate"), row["command"], mean):
            if c:
                errors[name] = float(abs(m - c) / abs(c))
                met = met and errors[name] <= SEGMENT_RATIO
            else:
                errors[name] = float(abs(m))
                met = met and errors[name] <= SEGMENT_ZERO
        row.update({"mean": [float(x) for x in mean], "errors": errors, "met": bool(met)})
        out.append(row)
    return out


@dataclass
class GaitRunSettings:
    gait: str = "trot"
    vx: float | None = None  # None: the robot's default speed (QuadrupedConfig.gait_speed; ANYmal's 0.3 m/s)
    vy: float = 0.0
    yaw_rate: float = 0.0
    duration: float | None = None  # None: with a script, its end (t_start + its segments), else DEFAULT_DURATION
    swing_time: float = 0.25
    stance_time: float | None = None  # None: swing_time (pair gaits), 3 x swing_time (walk, or a script with one)
    step_height: float | None = None  # None: STEP_HEIGHT x the robot's length scale (ANYmal's 0.1 m)
    t_start: float = 0.5
    N: int = 18
    T: float = 0.5
    sampling_period: float = 2.5e-3
    k_v: float = 40.0
    k_q: float = 400.0
    settle: float = 0.5
    window: float = 5.0
    touchdown_target: str = "planned"
    max_lead: float | None = None
    iterations: int = 1
    mu: float = 0.5
    torque_limits: str = "urdf"
    foot_weight: float | None = None  # None: GaitWeights' default
    joint_weight: float | None = None  # the joint posture weight; None: GaitWeights' default
    script: str | None = None  # "default" or a JSON file of segments (load_script); replaces gait and command
    #: the quadruped (a configuration of :mod:`.quadruped`: feet, standing pose, foot radius, plant, speed)
    robot: str = "anymal"

    def __post_init__(self):
        from .quadruped import quadruped_config
        cfg = quadruped_config(self.robot)  # an unknown robot raises naming the configured ones
        if self.vx is None:
            self.vx = cfg.gait_speed
        if self.step_height is None:
            self.step_height = STEP_HEIGHT * cfg.standing_scale()

    @property
    def config(self):
        """The robot's :class:`~.quadruped.QuadrupedConfig`."""
        from .quadruped import quadruped_config
        return quadruped_config(self.robot)

    def schedule(self):
        """The script's :class:`~idmpc.gait.Schedule`, None without one: read and checked once per script (the
        run's settings, its controller and its summary all ask for it)."""
        if self.script is None:
            return None
        loaded = self.__dict__.get("_loaded_script")
        if loaded is None or loaded[0] != self.script:
            loaded = self.__dict__["_loaded_script"] = (self.script, load_script(self.script))
        return loaded[1]

    def resolved_stance(self) -> float:
        if self.stance_time is not None:
            return self.stance_time
        sched = self.schedule()
        walk = any(seg.gait == "walk" for seg in sched.segments) if sched is not None else self.gait == "walk"
        return 3.0 * self.swing_time if walk else self.swing_time

    def resolved_duration(self) -> float:
        if self.duration is not None:
            return self.duration
        sched = self.schedule()
        return self.t_start + sched.duration if sched is not None else DEFAULT_DURATION

    def gait_settings(self):
        """The :class:`~idmpc.gait.GaitSettings` of the run: its times; without a script, the gait and the
        cycles that fit the duration (with one, the planner uses only the times: a gait they fit, so that
        each segment's gait is checked by :meth:`~idmpc.gait.Schedule.timing`, naming the segment)."""
        from ..gait import GaitSettings
        stance = self.resolved_stance()
        sched = self.schedule()
        if sched is not None:
            gait = "walk" if stance >= 3.0 * self.swing_time - 1e-12 else "trot"
            return GaitSettings(gait=gait, swing_time=self.swing_time, stance_time=stance,
                                step_height=self.step_height, t_start=self.t_start, cycles=0)
        cycles = max(0, int(math.floor((self.resolved_duration() - self.t_start) / (self.swing_time + stance))))
        return GaitSettings(gait=self.gait, swing_time=self.swing_time, stance_time=stance,
                            step_height=self.step_height, t_start=self.t_start, cycles=cycles)


def gait_inequalities(mu: float, torque_limits: str = "urdf", feet=None) -> list:
    """The controller's inequalities: the friction cone of ``mu`` on the four feet ``feet`` (None: ANYmal's) and, with
    ``torque_limits="urdf"``, the URDF's effort limits on the twelve joints (``"none"``: no torque rows);
    the components of ``idmpc anymal``'s limit options (:func:`.limit_options.anymal_inequalities`)."""
    from ..robot.anymal import FOOT_FRAMES
    from .limit_options import anymal_inequalities
    return anymal_inequalities(mu, torque_limits, contacts=list(FOOT_FRAMES if feet is None else feet))


def cone_violation(forces: np.ndarray, active: np.ndarray, mu: float) -> dict:
    """The controller's first-stage contact forces against Coulomb's cone, over the run's updates.

    ``forces`` (n, 3 n_feet) world-aligned forces on the robot, ``active`` (n, n_feet) the stance mask:
    the largest ``||f_t|| - mu f_n`` [N] over stance feet (<= 0: inside the exact cone; the controller
    imposes the inscribed pyramid, so up to its slack is admissible), the largest ``||f_t|| / f_n``, the
    smallest stance normal force and the share of stance samples outside the cone."""
    forces = np.asarray(forces, dtype=float).reshape(len(active), -1, 3)
    on = np.asarray(active, dtype=bool)
    if not on.any():
        return {"max_cone_excess": None, "max_tangential_ratio": None, "min_normal_force": None,
                "outside_share": None}
    f = forces[on]
    ft, fn = np.linalg.norm(f[:, :2], axis=1), f[:, 2]
    excess = ft - mu * fn
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(fn > 0, ft / fn, np.inf)
    return {"max_cone_excess": float(excess.max()), "max_tangential_ratio": float(ratio.max()),
            "min_normal_force": float(fn.min()), "outside_share": float(np.mean(excess > 1e-6))}


def swing_clearance(heights: np.ndarray, active: np.ndarray) -> dict:
    """Swing-foot clearance: per complete swing (a run of ``active`` False between two stances) of each
    foot, its highest point above its height at lift-off; ``heights`` (n, n_feet) the feet's world z.
    The smallest and the mean over the swings, and how many there were."""
    heights, on = np.asarray(heights, dtype=float), np.asarray(active, dtype=bool)
    apex = []
    for j in range(on.shape[1]):
        k = 1
        while k < len(on):
            if on[k - 1, j] and not on[k, j]:
                e = k
                while e < len(on) and not on[e, j]:
                    e += 1
                if e < len(on):  # landed again: a complete swing
                    apex.append(float(heights[k:e, j].max() - heights[k - 1, j]))
                k = e
            else:
                k += 1
    if not apex:
        return {"min_swing_clearance": None, "mean_swing_clearance": None, "swings": 0}
    return {"min_swing_clearance": min(apex), "mean_swing_clearance": float(np.mean(apex)), "swings": len(apex)}


def heading_velocity(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3): the base's linear velocity in the heading frame (the world velocity rotated by -yaw; forward,
    lateral) and its yaw rate (the base frame's angular z, as the command's)."""
    import pinocchio as pin
    from .anymal import yaw_of
    if not len(q):
        return np.zeros((0, 3))
    yaw = yaw_of(q)
    vw = np.array([pin.Quaternion(qk[6], qk[3], qk[4], qk[5]).toRotationMatrix() @ vk[:3] for qk, vk in zip(q, v)])
    c, sn = np.cos(yaw), np.sin(yaw)
    return np.stack([c * vw[:, 0] + sn * vw[:, 1], -sn * vw[:, 0] + c * vw[:, 1], v[:, 5]], axis=1)


def gait_controller(s: GaitRunSettings, robot, q0):
    """The :class:`~idmpc.gait.GaitController` of the run's settings for ``robot`` (the one of ``s.robot``'s
    configuration) standing at ``q0``: its feet, its standing joints as the joint reference, its gait weights
    (the configuration's, then the settings' foot and joint weights)."""
    from ..gait import Command, GaitController, GaitWeights
    cfg = s.config
    schedule = s.schedule()
    command = Command(s.vx, s.vy, s.yaw_rate) if schedule is None else schedule
    weights = dict(cfg.gait_weights)
    weights.update({k: w for k, w in (("foot", s.foot_weight), ("joints", s.joint_weight)) if w is not None})
    return GaitController(robot, cfg.feet, s.gait_settings(), command, q0, cfg.joints, s.sampling_period,
                          s.N, s.T, k_v=s.k_v, k_q=s.k_q, touchdown_target=s.touchdown_target, max_lead=s.max_lead,
                          iterations=s.iterations, inequalities=gait_inequalities(s.mu, s.torque_limits, cfg.feet),
                          weights=GaitWeights(**weights))


def run_gait(s: GaitRunSettings, out_dir: str | Path | None = None, progress: bool = False, plot: bool = True,
             video: bool = False) -> dict:
    """Run the gait in closed loop; return the summary (also written as JSON to ``out_dir``, with the log,
    the figures of :mod:`.gait_plots` unless ``plot=False``, and with ``video=True`` an MP4 replay of the
    log rendered offscreen by MuJoCo (:func:`~idmpc.closedloop.video.render_log_video`); the summary's
    ``files`` lists them)."""
    from ..closedloop import ClosedLoopError, simulate
    from ..gait import Command
    from .anymal import initial_state, yaw_of

    schedule = s.schedule()
    gs = s.gait_settings()
    duration = s.resolved_duration()
    cfg = s.config
    feet_names = cfg.feet
    robot = cfg.load()
    # the plant's friction is the controller's mu (MuJoCo's elliptic cone, the configurations' default)
    plant = cfg.plant(robot, friction=s.mu)
    q0, v0 = initial_state(plant, robot, s.settle, config=cfg)
    # the length criteria and the fall height are ANYmal's times the robot's length scale (1 for ANYmal)
    scale = cfg.standing_scale()
    fall_height = FALL_HEIGHT * scale
    ctrl = gait_controller(s, robot, q0)
    active, feet, forces, trials = [], [], [], []

    def on_step(k, plant):
        active.append(ctrl.active_now.copy())
        forces.append(ctrl.solver.F[0].copy())
        trials.append(ctrl.solver.info.trials)

    failure = None
    try:
        run = simulate(plant, ctrl, q0, v0, duration, s.sampling_period, progress=progress, on_step=on_step)
    except ClosedLoopError as e:
        failure, run = str(e), e.log
    plant.close()
    n = len(run)
    t, q, v = run.t[:n], run.q[:n], run.v[:n]
    feet = np.array([ctrl.planner.foot_positions(qk) for qk in q]) if n else np.zeros((0, 4, 3))
    active = np.array(active[:n], dtype=bool).reshape(n, 4)
    fell = bool(failure is not None or n == 0 or np.min(q[:, 2]) < fall_height)
    planner = ctrl.planner
    t_walk_end = min(planner.t_end, duration)
    # the window: the last ``window`` seconds of walking (a script: all of its walking, judged by segment)
    win = (t >= max(gs.t_start, t_walk_end - (s.window if schedule is None else math.inf))) & (t < t_walk_end)
    out = {"fell": fell, "failure": failure, "n_updates": int(n), "simulated_time": float(n * s.sampling_period),
           "robot": s.robot, "length_scale": scale, "fall_height": fall_height, "criteria": criteria(scale)}
    vh = heading_velocity(q, v)
    if n and win.any():
        yaw = yaw_of(q)
        ref = planner.nominal_base_position(t)  # the commanded line from the start, without the lag allowance
        yref = planner.base_yaw(t)
        d = q[:, :2] - ref[:, :2]
        lateral = -np.sin(yref) * d[:, 0] + np.cos(yref) * d[:, 1]
        along = np.cos(yref) * d[:, 0] + np.sin(yref) * d[:, 1]
        z_err = q[:, 2] - ref[:, 2]
        # stance-foot slip: horizontal travel of each foot over each stance of the controller's set
        slip = 0.0
        for j in range(4):
            on = active[:, j]
            k = 0
            while k < n:
                if on[k]:
                    e = k
                    while e < n and on[e]:
                        e += 1
                    seg = np.arange(k, e)
                    seg = seg[t[seg] >= t[k] + SLIP_SKIP]
                    if len(seg) > 1:
                        p = feet[seg, j, :2]
                        slip = max(slip, float(np.max(np.linalg.norm(p - p[0], axis=1))))
                    k = e
                else:
                    k += 1
        dur = float(t[win][-1] - t[win][0]) if win.sum() > 1 else float("nan")
        if schedule is None:
            out.update({
                "command": asdict(Command(s.vx, s.vy, s.yaw_rate)),
                "window": [float(t[win][0]), float(t[win][-1])],
                "mean_velocity": [float(vh[win, 0].mean()), float(vh[win, 1].mean())],
                "mean_velocity_from_displacement": [
                    float((np.cos(yref[win][-1]) * (q[win][-1, 0] - q[win][0, 0])
                           + np.sin(yref[win][-1]) * (q[win][-1, 1] - q[win][0, 1])) / dur) if dur > 0 else None],
                "mean_yaw_rate": float(np.mean(v[win, 5])),
                "velocity_error_ratio": (float(abs(vh[win, 0].mean() - s.vx) / abs(s.vx)) if s.vx else None)})
        out.update({
            "lateral_drift_final": float(lateral[-1]),
            "lateral_drift_max": float(np.max(np.abs(lateral))),
            "along_track_error_final": float(along[-1]),
            "max_base_height_error": float(np.max(np.abs(z_err[t >= gs.t_start]))),
            "max_base_height_error_window": float(np.max(np.abs(z_err[win]))),
            "yaw_error_final": float(yaw[-1] - yref[-1]),
            "max_stance_foot_slip": slip,
        })
        out["contact_forces"] = cone_violation(np.array(forces[:n]), active, s.mu)
        out["swing"] = swing_clearance(feet[:, :, 2], active)
        # the commanded torques over the URDF's effort limits (> 0: the plant's motors clip them)
        lim = robot.effort_limit
        fin = np.isfinite(lim)
        out["max_torque_over_limit"] = float(np.max(np.abs(run.u[:n][:, fin]) - lim[fin])) if fin.any() else None
    if schedule is not None:
        out["script"] = s.script
        starts = schedule.timing(gs)[0]
        out["segments"] = segment_summary(t, vh, schedule, starts)
        low = q[:, 2] < fall_height
        t_fell = t[int(np.argmax(low))] if low.any() else (t[-1] if n else 0.0)
        out["fell_in_segment"] = (int(np.clip(np.searchsorted(starts, t_fell, side="right") - 1, 0,
                                              len(starts) - 1)) if fell else None)
    out["update_time_ms"] = timing_stats_ms(run.update_time[:n]) if n else None
    if n:
        # the floor of one update (the Pinocchio calls of its iterations and line-search trials, every
        # stage with all four contacts, as the compiled linearisation evaluates them), timed after the run
        # at the last iterate: against it the update's median and p99
        sv = ctrl.solver
        x0 = sv.X[0]
        floor_ms = newton_update_floor(sv, x0[:robot.nq], x0[robot.nq:], sv.A[0], sv.F[0],
                                       trials=float(np.mean(trials)) if trials else 1.0,
                                       iterations=s.iterations)["floor_ms"]
        stats = out["update_time_ms"]
        out["timing"] = {"update_floor_ms": floor_ms,
                         "floor": ("iterations x (N t(stage) + the feet terms' Pinocchio calls) + mean trials x "
                                   "(N t(line-search stage) + the feet terms' trial)"),
                         "median_update_over_floor": stats["median"] / floor_ms,
                         "p99_update_over_floor": stats["p99"] / floor_ms,
                         "line_search_trials_mean": float(np.mean(trials)) if trials else None}
    out["settings"] = asdict(s)
    out["gait_settings"] = asdict(gs)
    out["machine"] = machine_line()
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        tag = (f"gait_{s.gait}_vx{s.vx:g}_vy{s.vy:g}_w{s.yaw_rate:g}" if schedule is None
               else f"gait_script_{Path(s.script).stem}")
        if s.robot != "anymal":  # ANYmal's files keep their names
            tag = f"{s.robot}_{tag}"
        run.extra.update({
            "active": active.astype(float), "velocity_heading": vh,
            "velocity_command": planner.velocity_reference(t, robot.nv)[:, [0, 1, 5]],
            "foot_heights": feet[:, :, 2], "forces": np.array(forces[:n]).reshape(n, 3 * len(feet_names))})
        files = {"log": str(run.save(out_dir / f"{tag}.npz"))}
        if n and plot:
            from .gait_plots import plot_gait_contacts, plot_gait_forces, plot_gait_velocity
            title = (f"{cfg.label} {s.gait}, command ({s.vx:g}, {s.vy:g}) m/s, {s.yaw_rate:g} rad/s"
                     if schedule is None else f"{cfg.label}, script {s.script}")
            files["velocity_figure"] = str(plot_gait_velocity(run, out_dir / f"{tag}_velocity.png", title))
            files["contacts_figure"] = str(plot_gait_contacts(run, out_dir / f"{tag}_contacts.png",
                                                              feet_names, title))
            files["forces_figure"] = str(plot_gait_forces(run, out_dir / f"{tag}_forces.png", feet_names,
                                                          s.mu, title))
        if n and video:
            from ..closedloop.video import render_log_video
            replay = cfg.plant(robot, friction=s.mu)
            try:
                files["video"] = str(render_log_video(run, robot=robot, path=out_dir / f"{tag}.mp4", plant=replay))
            finally:
                replay.close()
        files["json"] = str(out_dir / f"{tag}.json")
        out["files"] = files
        write_json(out_dir / f"{tag}.json", out)
    return out


#: the acceptance criteria of a run (the summary's "criteria"): velocity within 10 % of a nonzero command,
#: lateral drift at most 0.1 m, base height within 3 cm of its reference, stance-foot slip at most 2 cm
CRITERIA = {"velocity_error_ratio": 0.1, "lateral_drift_max": 0.1, "max_base_height_error": 0.03,
            "max_stance_foot_slip": 0.02}
#: the criteria that are lengths [m] (scaled by the robot's length scale, :func:`criteria`)
LENGTH_CRITERIA = ("lateral_drift_max", "max_base_height_error", "max_stance_foot_slip")


def criteria(scale: float = 1.0) -> dict:
    """:data:`CRITERIA` for a robot of length scale ``scale`` (its standing base height over ANYmal's): the
    lengths times ``scale``, the velocity ratio as it is."""
    return {k: b * scale if k in LENGTH_CRITERIA else b for k, b in CRITERIA.items()}


def judge(summary: dict) -> dict:
    """{criterion: met} and "success" (not fell and every criterion met, against the summary's "criteria",
    the robot's :func:`criteria`, or :data:`CRITERIA`; the velocity only with vx != 0; a
    script's velocity by segment, :func:`segment_summary`: "segments" met if every segment did)."""
    met = {}
    for key, bound in summary.get("criteria", CRITERIA).items():
        x = summary.get(key)
        if key == "velocity_error_ratio" and x is None and (summary.get("mean_velocity") is not None
                                                           or "segments" in summary):
            continue
        met[key] = x is not None and abs(x) <= bound
    if "segments" in summary:
        met["segments"] = all(row["met"] for row in summary["segments"])
    return {"met": met, "success": bool(not summary["fell"] and all(met.values()))}


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``gait`` subcommand to an argparse subparsers object."""
    from ..gait.generator import COMMAND_RANGES, GAITS
    from .quadruped import SOLO12_GAIT_SPEED
    d = GaitRunSettings(vx=0.0, step_height=STEP_HEIGHT)  # the defaults of the options without a robot's
    p = subparsers.add_parser(
        "gait", formatter_class=_Formatter,
        help="ANYmal trotting, walking, pacing or bounding from a command (MuJoCo, Newton)",
        description="Walk ANYmal in MuJoCo with a gait from a command: the contact sequence sampled at the "
                    "horizon's stage times, Raibert footholds, swing-foot references, one Newton/Riccati "
                    "iteration per update. Writes the log (.npz), figures (.png: base velocity against the "
                    "command, the contact schedule with the foot heights, the contact forces with the cone "
                    "bound), with --video an MP4 replay, and a JSON summary listing them, also printed "
                    "(fell, mean velocity against the command over the last 5 s, lateral drift, base height error, stance-foot slip, update time). Exit code 0 "
                    "if it did not fall and met the criteria (velocity within 10 %, drift <= 0.1 m, height "
                    "within 3 cm, slip <= 2 cm), 1 otherwise, 2 bad usage. Command ranges: |vx| <= "
                    f"{COMMAND_RANGES['vx']:g} m/s, |vy| <= {COMMAND_RANGES['vy']:g} m/s, |yaw rate| <= "
                    f"{COMMAND_RANGES['yaw_rate']:g} rad/s.")
    p.add_argument("--gait", choices=tuple(GAITS), default=d.gait, help="the gait")
    p.add_argument("--robot", default=d.robot,
                   help="the quadruped: a configured robot of example-robot-data (anymal, solo12; "
                        "idmpc.experiments.quadruped); its length criteria (drift, height, slip), fall height and "
                        "default step height are ANYmal's times its standing height over ANYmal's")
    p.add_argument("--vx", type=float, default=None,
                   help="forward velocity command [m/s] (default: the robot's, anymal 0.3, solo12 "
                        f"{SOLO12_GAIT_SPEED:g})")
    p.add_argument("--vy", type=float, default=d.vy, help="lateral velocity command [m/s]")
    p.add_argument("--yaw-rate", type=float, default=d.yaw_rate, help="yaw rate command [rad/s]")
    p.add_argument("--duration", type=_positive_float, default=None,
                   help=f"simulated time [s] (default: {DEFAULT_DURATION}; with --script, the script's end)")
    p.add_argument("--script", default=None, metavar="default|FILE.json",
                   help="a command script in place of --gait, --vx, --vy, --yaw-rate: 'default' (stand 1 s, trot "
                        "forward at 0.3 m/s for 4 s, turn by pi in place in 10.5 s, trot forward 4 s, stand 1.5 s) "
                        "or a JSON list of segments {\"duration\": s, \"gait\": \"stand\" or a gait, \"vx\", "
                        "\"vy\", \"yaw_rate\"} run one after the other from 0.5 s; each segment is judged "
                        "(each nonzero command component within 10 %%, each zero one within 0.05)")
    p.add_argument("--swing-time", type=_positive_float, default=d.swing_time, help="swing time [s]")
    p.add_argument("--stance-time", type=_positive_float, default=None,
                   help="stance time [s] (default: the swing time; a walk: 3 x the swing time)")
    p.add_argument("--step-height", type=float, default=None,
                   help=f"swing apex height [m] (default: {STEP_HEIGHT:g} x the robot's length scale, anymal "
                        f"{STEP_HEIGHT:g})")
    p.add_argument("--mu", type=_positive_float, default=d.mu,
                   help="friction coefficient: the controller's friction cone and the plant's (elliptic cone)")
    p.add_argument("--torque-limits", choices=TORQUE_LIMITS, default=d.torque_limits,
                   help="torque limits in the controller: the URDF's effort limits, or none")
    p.add_argument("--touchdown-target", choices=("planned", "measured"), default=d.touchdown_target,
                   help="a stance's contact target: the planned foothold, or the foot's position at touchdown")
    p.add_argument("--foot-weight", type=_positive_float, default=None,
                   help="weight of the feet's position costs (default: GaitWeights' 3e4)")
    p.add_argument("--N", type=_positive_int, default=d.N, help="horizon stages")
    p.add_argument("--T", type=_positive_float, default=d.T, help="horizon length [s]")
    p.add_argument("--out", type=_output_dir, default="out/gait",
                   help="output directory (log, figures, video, JSON)")
    p.add_argument("--video", action=argparse.BooleanOptionalAction, default=False,
                   help="also write an MP4 replay of the run (in --out), rendered offscreen by MuJoCo from the log "
                        "(off by default, as idmpc anymal's: software rendering takes about a second per frame "
                        "on a loaded 2-core machine)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run the ``gait`` subcommand; print the JSON summary; return the exit code."""
    from ..gait import Command
    try:
        s = GaitRunSettings(gait=args.gait, vx=args.vx, vy=args.vy, yaw_rate=args.yaw_rate, duration=args.duration,
                            swing_time=args.swing_time, stance_time=args.stance_time, step_height=args.step_height,
                            N=args.N, T=args.T, mu=args.mu, torque_limits=args.torque_limits,
                            touchdown_target=args.touchdown_target, foot_weight=args.foot_weight,
                            script=args.script, robot=args.robot)
        Command(s.vx, s.vy, s.yaw_rate)
        gait_inequalities(s.mu, s.torque_limits, s.config.feet)
        gs = s.gait_settings()
        sched = s.schedule()
        if sched is not None:
            sched.timing(gs)  # each segment's gait against the times
    except ValueError as e:
        log.error("bad settings: %s", e)
        return 2
    summary = run_gait(s, out_dir=args.out, progress=not args.no_progress, video=args.video)
    summary.update(judge(summary))
    if "files" in summary:
        write_json(summary["files"]["json"], summary)
    keys = ["success", "met", "fell", "robot", "criteria", "failure", "script", "segments", "fell_in_segment", "command", "window",
            "mean_velocity", "mean_yaw_rate", "velocity_error_ratio", "lateral_drift_final", "lateral_drift_max",
            "max_base_height_error", "max_stance_foot_slip", "contact_forces", "swing", "max_torque_over_limit",
            "update_time_ms", "timing", "n_updates", "files"]
    sys.stdout.write(json.dumps({k: summary.get(k) for k in keys}, indent=2) + "\n")
    return 0 if summary["success"] else 1
