"""Gaits of a quadruped from a command: the contact sequence, the footholds, the swing and base references.

A planner above the problem: it builds a :class:`~idmpc.problem.contact_sequence.ContactSequence` and
keeps its footholds up to date from the measured state; the controller
(:class:`~idmpc.gait.controller.GaitController`) samples it at the horizon's stage times.

**Timing.** Each foot swings ``swing_time`` T_sw and stands ``stance_time`` T_st, with the cycle period
P = T_sw + T_st; foot j lifts off at t_start + (o_j + n) P, n = 0, 1, ..., its offset o_j:

* ``trot``: LF, RH at 0; RF, LH at 1/2 (diagonal pairs);
* ``pace``: LF, LH at 0; RF, RH at 1/2 (lateral pairs);
* ``bound``: LF, RF at 0; LH, RH at 1/2 (front and hind pairs);
* ``walk``: LH 0, LF 1/4, RH 1/2, RF 3/4 (one foot at a time, the lateral sequence).

The pair gaits need T_st >= T_sw (no flight phase), the walk T_st >= 3 T_sw (at most one foot in the air,
statically stable). Before t_start and after the last full cycle (``cycles``) all four feet stand.

**Command** (vx, vy) [m/s] in the base's heading frame and a yaw rate [rad/s], within
|vx| <= 1.0, |vy| <= 0.5, |yaw rate| <= 1.0 (:data:`COMMAND_RANGES`).

**Schedule** (:class:`Schedule`): the command is piecewise constant, segments k = 0, 1, ... of
(duration D_k, gait or ``"stand"``, vx, vy, yaw rate) one after the other from t_start (A_0 = t_start,
A_(k+1) = A_k + D_k). A gait's segment holds c_k = floor(D_k / P) cycles from A_k on (foot j lifts off at
A_k + (o_j + n) P, n < c_k) and walks over [a_k, b_k) = [A_k, A_k + (c_k - 1 + max_j o_j) P + T_sw)
(from its first lift-off to its last touchdown); all four feet stand in a stand segment, in the rest
of a segment after b_k and after the last segment. The constant command of :class:`GaitSettings` is the
one-segment schedule of ``cycles`` periods (:meth:`Schedule.constant`): [a_0, b_0) = [t_start, t_end).

**Base reference** integrated from the command from the initial pose (x0, y0, yaw0), segment by
segment: with s = t - a_k clipped to [0, b_k - a_k] (the walking time of the segment k holding t, the
last that starts at or before it) and the pose (p_k, yaw_k) the reference reached at a_k,
yaw(t) = yaw_k + w s and
p(t) = p_k + R(yaw_k) [ (vx sin(w s) - vy (1 - cos(w s))) / w, (vx (1 - cos(w s)) + vy sin(w s)) / w ]
(the limit w -> 0: p_k + R(yaw_k) (vx, vy) s), (p_0, yaw_0) = (x0, y0, yaw0); height and roll/pitch kept
at the initial ones; base velocity reference (vx, vy, 0, 0, 0, w) in the base frame (Pinocchio's
free-flyer velocity) while walking, zero while standing.

**Lag allowance** (``max_lead``, default None: none): at each update the reference may be shifted
(:attr:`GaitPlanner.shift`, xy) so that at the current time it is at most ``max_lead`` from the measured
base: a robot that falls behind the integrated reference is then asked to catch up by at most that
distance. Off by default: on the trot it slowed the robot down far more than the lag it removed
(BENCHMARKS.md).

**Footholds** (Raibert's heuristic): for a stance starting at touchdown t_td in the future,
p_td,xy = c(t) + v_xy (t_td - t) + R(yaw_td) r_j + (T_st / 2) v_cmd,w(t_td) + k (v_xy - v_cmd,w(t)),
c(t) and v_xy the measured base position and world velocity, v_cmd,w the commanded velocity in the
world (rotated by the reference yaw), r_j foot j's offset from the base in the heading frame at the
initial standing pose (c(t) + v_xy (t_td - t): the hip where the measured motion takes it, so that a
robot slower than the command does not place its feet ahead of its hips), k = sqrt(z_0 / g) (z_0 the
base height above the feet); z = the ground height (the feet's initial height). Every touchdown whose
swing starts before the horizon's end is planned so at each update, not only each foot's next one: with
T = one period the swing after a foot's next stance reaches into the horizon's tail, and a foothold left
at its initial value (the standing feet) would aim that swing back at where the robot started, a pull
growing with the distance walked. A stance that has begun keeps its foothold (``touchdown_target="planned"``,
the default): the planned foothold, frozen at touchdown, is the contact target, so that a foot that lands
late (still moving towards it at the scheduled touchdown) is still driven to where its swing aimed;
the alternative ``"measured"`` (the foot's (x, y) at the first sample of the stance, z the ground's: psi
(10) starts at zero) would take the position of a foot still in the air and moving, which Baumgarte's
k_q psi then pulls back after it lands; its target therefore follows the foot over the stance's first
samples until it is down (within 3 mm of the ground).

**Swing references** between the lift-off position p_lo (the previous stance's foothold) and the
foothold p_td, s = (t - t_lo) / T_sw in [0, 1]:
p(s) = p_lo + (p_td - p_lo)(3 s^2 - 2 s^3) + (0, 0, h 16 s^2 (1 - s)^2), h = ``step_height``: a cubic
in xy and a quartic bump in z, both with zero velocity at lift-off and touchdown. In stance the
reference is the foothold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..problem.contact_sequence import ContactSequence, Phase
from ._references import base_references, displacement, foot_references

__all__ = ["COMMAND_RANGES", "GAITS", "STAND", "Command", "GaitPlanner", "GaitSettings", "Schedule", "Segment"]

#: lift-off offsets (fractions of the cycle) per foot name suffix (legs LF, LH, RF, RH)
GAITS = {
    "trot": {"LF": 0.0, "RH": 0.0, "RF": 0.5, "LH": 0.5},
    "pace": {"LF": 0.0, "LH": 0.0, "RF": 0.5, "RH": 0.5},
    "bound": {"LF": 0.0, "RF": 0.0, "LH": 0.5, "RH": 0.5},
    "walk": {"LH": 0.0, "LF": 0.25, "RH": 0.5, "RF": 0.75},
}
#: a schedule segment's gait while all four feet stand (its command is zero)
STAND = "stand"
#: the command's stated ranges (inclusive): |vx|, |vy| [m/s], |yaw rate| [rad/s]
COMMAND_RANGES = {"vx": 1.0, "vy": 0.5, "yaw_rate": 1.0}
#: stated ranges of the timing settings [s] and of the step height [m]
SWING_TIME_RANGE = (0.1, 1.0)
STANCE_TIME_RANGE = (0.1, 3.0)
STEP_HEIGHT_RANGE = (0.0, 0.25)
GRAVITY = 9.81
#: the contact target of a stance that has begun: the planned foothold (frozen at touchdown) or the foot's
#: measured position at the first sample of the stance
TOUCHDOWN_TARGETS = ("planned", "measured")
#: "measured": a foot within this height of the ground [m] is down (its target then no longer follows it)
TOUCH_TOLERANCE = 3e-3


def _number(name, x, lo=None, hi=None):
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {x!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ValueError(f"{name} = {x:g} is out of its range [{lo:g}, {hi:g}]")
    return float(x)


@dataclass(frozen=True)
class Command:
    """The commanded base velocity: vx, vy [m/s] in the heading frame, yaw_rate [rad/s]; out of
    :data:`COMMAND_RANGES` -> ``ValueError`` naming the component and its range."""

    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0

    def __post_init__(self):
        for name, bound in COMMAND_RANGES.items():
            _number(f"command {name}", getattr(self, name), -bound, bound)


@dataclass(frozen=True)
class GaitSettings:
    """gait (one of :data:`GAITS`), swing_time, stance_time [s], step_height [m], t_start (first lift-off) [s],
    cycles (number of gait cycles; then all feet stand)."""

    gait: str = "trot"
    swing_time: float = 0.25
    stance_time: float = 0.25
    step_height: float = 0.1
    t_start: float = 0.5
    cycles: int = 20

    def __post_init__(self):
        if self.gait not in GAITS:
            raise ValueError(f"gait must be one of {tuple(GAITS)}, got {self.gait!r}")
        _number("swing_time", self.swing_time, *SWING_TIME_RANGE)
        _number("stance_time", self.stance_time, *STANCE_TIME_RANGE)
        _number("step_height", self.step_height, *STEP_HEIGHT_RANGE)
        _number("t_start", self.t_start, 0.0)
        if isinstance(self.cycles, bool) or not isinstance(self.cycles, (int, np.integer)) or self.cycles < 0:
            raise ValueError(f"cycles must be an integer >= 0, got {self.cycles!r}")
        if self.gait == "walk" and self.stance_time < 3.0 * self.swing_time - 1e-12:
            raise ValueError(f"walk: stance_time {self.stance_time:g} must be at least 3 x swing_time "
                             f"({3 * self.swing_time:g}) so that one foot at a time swings")
        if self.gait != "walk" and self.stance_time < self.swing_time - 1e-12:
            raise ValueError(f"{self.gait}: stance_time {self.stance_time:g} must be at least swing_time "
                             f"{self.swing_time:g} (no flight phase)")

    @property
    def period(self) -> float:
        return self.swing_time + self.stance_time

    @cached_property
    def t_end(self) -> float:
        """The time after which every foot stands (the last touchdown)."""
        P = self.period
        last = max(GAITS[self.gait].values())
        return self.t_start + (self.cycles - 1 + last) * P + self.swing_time if self.cycles else self.t_start


@dataclass(frozen=True)
class Segment:
    """One segment of a :class:`Schedule`: ``duration`` [s] (> 0), ``gait`` (one of :data:`GAITS`, or
    :data:`STAND`: all four feet down) and its command (vx, vy [m/s] in the heading frame, yaw_rate
    [rad/s], within :data:`COMMAND_RANGES`; zero for a stand). Bad values raise ``ValueError`` naming them."""

    duration: float
    gait: str = STAND
    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0

    def __post_init__(self):
        d = _number("duration", self.duration)
        if not d > 0:
            raise ValueError(f"duration must be positive, got {d:g}")
        if self.gait != STAND and self.gait not in GAITS:
            raise ValueError(f"gait must be one of {(STAND, *GAITS)}, got {self.gait!r}")
        cmd = self.command
        if self.gait == STAND and (cmd.vx, cmd.vy, cmd.yaw_rate) != (0.0, 0.0, 0.0):
            raise ValueError(f"a stand segment's command must be zero, got vx = {cmd.vx:g}, vy = {cmd.vy:g}, "
                             f"yaw_rate = {cmd.yaw_rate:g}")

    @property
    def command(self) -> Command:
        return Command(self.vx, self.vy, self.yaw_rate)

    @property
    def walking(self) -> bool:
        return self.gait != STAND


class Schedule:
    """A piecewise-constant command: :class:`Segment` s one after the other from ``t_start`` (module
    docstring). ``segments``: Segments or dicts of their fields (a script's JSON); the errors name the
    segment by its index from 0: a bad field, an unknown key, no segment."""

    def __init__(self, segments):
        if isinstance(segments, (str, bytes, dict)) or not hasattr(segments, "__iter__"):
            raise TypeError(f"a schedule is a sequence of segments, got {type(segments).__name__}")
        out = []
        for k, seg in enumerate(segments):
            try:
                if isinstance(seg, dict):
                    known = Segment.__dataclass_fields__
                    unknown = [key for key in seg if key not in known]
                    if unknown:
                        raise ValueError(f"unknown key {unknown[0]!r} (known: {', '.join(known)})")
                    if "duration" not in seg:
                        raise ValueError("no duration")
                    seg = Segment(**seg)
                elif not isinstance(seg, Segment):
                    raise TypeError(f"a segment is a Segment or a dict, got {type(seg).__name__}")
            except ValueError as e:
                raise ValueError(f"segment {k}: {e}") from None
            out.append(seg)
        if not out:
            raise ValueError("a schedule needs at least one segment")
        self.segments = tuple(out)

    @classmethod
    def constant(cls, settings: GaitSettings, command: Command) -> Schedule:
        """The constant command of ``settings``: one segment of its ``cycles`` periods of its gait (a stand
        of one period when ``cycles`` is 0)."""
        if not settings.cycles:
            return cls([Segment(settings.period)])
        return cls([Segment(settings.cycles * settings.period, settings.gait, command.vx, command.vy,
                            command.yaw_rate)])

    def __len__(self) -> int:
        return len(self.segments)

    @property
    def duration(self) -> float:
        return float(sum(seg.duration for seg in self.segments))

    def timing(self, settings: GaitSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, a, b, c): per segment its start A_k = t_start + D_0 + ... + D_(k-1), its walking interval
        [a_k, b_k) (empty, a_k = b_k = A_k, for a stand) and its cycles c_k, with the swing and stance times
        of ``settings``. A gait segment shorter than one cycle, or whose gait the times do not fit (the
        walk's T_st >= 3 T_sw, the pair gaits' T_st >= T_sw), raises ``ValueError`` naming the segment."""
        P, Tsw = settings.period, settings.swing_time
        n = len(self.segments)
        A = settings.t_start + np.concatenate([[0.0], np.cumsum([seg.duration for seg in self.segments])[:-1]])
        a, b, c = A.copy(), A.copy(), np.zeros(n, dtype=np.int64)
        for k, seg in enumerate(self.segments):
            if not seg.walking:
                continue
            try:
                GaitSettings(gait=seg.gait, swing_time=settings.swing_time, stance_time=settings.stance_time,
                             step_height=settings.step_height)
            except ValueError as e:
                raise ValueError(f"segment {k}: {e}") from None
            c[k] = int(math.floor(seg.duration / P + 1e-9))
            if not c[k]:
                raise ValueError(f"segment {k}: its duration {seg.duration:g} s is shorter than one {seg.gait} "
                                 f"cycle ({P:g} s)")
            b[k] = a[k] + (c[k] - 1 + max(GAITS[seg.gait].values())) * P + Tsw
        return A, a, b, c


#: the leg of a foot frame's name prefix: ANYmal's (left/right first) and the front/hind-first names of
#: Solo12's URDF (FL_FOOT, ...) and Go1's (rear: RL_foot, RR_foot)
LEG_PREFIXES = {"LF": "LF", "LH": "LH", "RF": "RF", "RH": "RH", "FL": "LF", "HL": "LH", "FR": "RF", "HR": "RH",
                "RL": "LH", "RR": "RH"}


def _leg(name: str) -> str:
    for prefix, leg in LEG_PREFIXES.items():
        if name.startswith(prefix):
            return leg
    raise ValueError(f"foot {name!r} does not name a leg (its name starts with one of "
                     f"{', '.join(LEG_PREFIXES)})")


def gait_sequence(feet, settings: GaitSettings, t0: float = 0.0, schedule: Schedule | None = None) -> ContactSequence:
    """The contact sequence over the feet (names starting with LF, LH, RF, RH or another of
    :data:`LEG_PREFIXES`), from t0: of ``schedule`` (each gait segment's cycles, all feet down elsewhere;
    module docstring) with the times of ``settings``, or without one of ``settings``' constant gait
    (:meth:`Schedule.constant`); footholds not set (the planner sets them)."""
    if schedule is None:
        schedule = Schedule.constant(settings, Command())
    P, Tsw = settings.period, settings.swing_time
    _, start, _, cycles = schedule.timing(settings)
    swings = {f: [] for f in feet}
    for f in feet:
        leg = _leg(f)
        for seg, a0, ck in zip(schedule.segments, start, cycles):
            if not seg.walking:
                continue
            o = GAITS[seg.gait][leg]
            for n in range(ck):
                a = a0 + (o + n) * P
                swings[f].append((a, a + Tsw))
    events = sorted({t0, *(x for s in swings.values() for iv in s for x in iv)})
    events = [e for e in events if e >= t0]
    phases = []
    for k, a in enumerate(events):
        b = events[k + 1] if k + 1 < len(events) else a + P
        mid = 0.5 * (a + b)
        active = [f for f in feet if not any(lo <= mid < hi for lo, hi in swings[f])]
        if phases and tuple(active) == phases[-1].active:
            phases[-1].end = b
            continue
        phases.append(Phase(a, b, active))
    return ContactSequence(feet, phases)


class GaitPlanner:
    """The sequence of a gait and its references for a quadruped (see the module docstring).

    ``robot``: the :class:`~idmpc.robot.Robot`; ``feet``: the foot frames (also the contacts' names);
    ``command``: a constant :class:`Command` (the one-segment schedule of ``settings``' gait and cycles)
    or a :class:`Schedule` (with ``settings``' swing, stance and start times; its gait and cycles unused);
    ``q0``: the initial standing configuration (its foot positions are the first footholds, its base
    pose the start of the base reference).
    """

    def __init__(self, robot, feet, settings: GaitSettings, command: Command | Schedule, q0, t0: float = 0.0,
                 touchdown_target: str = "planned", max_lead: float | None = None):
        import pinocchio as pin
        self.max_lead = math.inf if max_lead is None else _number("max_lead", max_lead, 0.0)
        self.shift = np.zeros(2)
        if touchdown_target not in TOUCHDOWN_TARGETS:
            raise ValueError(f"touchdown_target must be one of {TOUCHDOWN_TARGETS}, got {touchdown_target!r}")
        self.touchdown_target = touchdown_target
        if not isinstance(settings, GaitSettings):
            raise TypeError("settings must be a GaitSettings")
        if isinstance(command, Command):
            command = Schedule.constant(settings, command)
        elif not isinstance(command, Schedule):
            raise TypeError("command must be a Command or a Schedule")
        self.robot, self.feet, self.settings, self.schedule = robot, tuple(feet), settings, command
        self.seq = gait_sequence(self.feet, settings, t0, command)
        self._data = robot.create_data()
        self._fids = [robot.frame_id(f) for f in self.feet]
        q0 = np.asarray(q0, dtype=float)
        p0 = self.foot_positions(q0)
        self.ground = float(np.mean(p0[:, 2]))
        R0 = pin.Quaternion(q0[6], q0[3], q0[4], q0[5]).toRotationMatrix()
        self.yaw0 = math.atan2(R0[1, 0], R0[0, 0])
        self.base0 = q0[:3].copy()
        self.q0 = q0.copy()
        self._schedule_references()
        c, s = math.cos(self.yaw0), math.sin(self.yaw0)
        Rz0 = np.array([[c, -s], [s, c]])
        self.offsets = (Rz0.T @ (p0[:, :2] - q0[:2]).T).T  # r_j in the heading frame
        self.k_raibert = math.sqrt(max(q0[2] - self.ground, 0.0) / GRAVITY)
        for j, f in enumerate(self.feet):  # every stance until the first lift-off at the initial feet
            for run in self.seq.stances(j):
                self.seq.write_footholds(run, j, [p0[j, 0], p0[j, 1], self.ground])
        # per foot, the phases at which it touches down (a stance following a swing)
        self._touchdowns = [np.flatnonzero(self.seq.mask[1:, j] & ~self.seq.mask[:-1, j]) + 1
                            for j in range(len(self.feet))]
        self._plans: dict = {}  # (current phase, phases starting before the horizon's end) -> _foothold_plan
        self._landed = {}  # foot -> start time of the stance whose touchdown position is recorded
        for j, f in enumerate(self.feet):
            self._landed[f] = self.seq.stance_bounds(f, t0)[0] if self.seq.mask[0, j] else None

    # ------------------------------------------------------------------ kinematics
    def foot_positions(self, q) -> np.ndarray:
        """(n_feet, 3) world positions of the feet at q (Pinocchio's frame placements)."""
        import pinocchio as pin
        pin.framesForwardKinematics(self.robot.model, self._data, q)
        return np.array([self._data.oMf[i].translation for i in self._fids])

    # ------------------------------------------------------------------ base reference
    def _schedule_references(self) -> None:
        """Per segment of the schedule: its walking interval [a_k, b_k), its command (vx, vy, w) and the
        reference pose (p_k, yaw_k) reached at a_k (module docstring), integrated segment by segment."""
        _, a, b, _ = self.schedule.timing(self.settings)
        self._seg_a, self._seg_b, self._seg_len = a, b, b - a
        self._seg_cmd = np.array([[seg.vx, seg.vy, seg.yaw_rate] for seg in self.schedule.segments], dtype=float)
        self._z0 = float(self.base0[2])
        self._no_rows, self._no_times, self._no_flags = np.empty((0, 7)), np.empty(0), np.empty(0, dtype=bool)
        n = len(a)
        self._seg_yaw, self._seg_p = np.empty(n), np.empty((n, 2))
        yaw, p = self.yaw0, self.base0[:2].copy()
        for k in range(n):
            self._seg_yaw[k], self._seg_p[k] = yaw, p
            vx, vy, w = self._seg_cmd[k]
            d = np.array(displacement(vx, vy, w, self._seg_len[k], yaw))
            yaw, p = yaw + w * self._seg_len[k], p + d
        #: the time after which every foot stands (the last touchdown of the schedule)
        self.t_end = float(max((bk for bk, ln in zip(b, self._seg_len) if ln > 0), default=self.settings.t_start))

    def _base_references(self, t, **out) -> dict:
        """The base references at the times t (K,) in one compiled pass (:func:`._references.base_references`):
        ``out`` names the outputs wanted (pos, q, yaw, cmd, on, v, vw) and gives their arrays (K rows)."""
        none = self._no_rows
        g = out.get
        base_references(np.atleast_1d(np.asarray(t, dtype=float)), self._seg_a, self._seg_b, self._seg_len,
                        self._seg_p, self._seg_yaw, self._seg_cmd, self.shift, self._z0, g("pos", none), g("q", none),
                        g("yaw", self._no_times), g("cmd", none), g("on", self._no_flags), g("v", none),
                        g("vw", none))
        return out

    def base_yaw(self, t) -> np.ndarray:
        """(K,) the yaw reference yaw_k + w s (module docstring)."""
        return self._base_references(t, yaw=np.empty(np.size(t)))["yaw"]

    def base_position(self, t) -> np.ndarray:
        """(K, 3) the base position reference: :meth:`nominal_base_position` shifted by the lag allowance
        (:attr:`shift`, see :meth:`update`)."""
        out = self.nominal_base_position(t)
        out[:, :2] += self.shift
        return out

    def nominal_base_position(self, t) -> np.ndarray:
        """(K, 3) the base position integrated from the schedule's command (module docstring)."""
        return self._base_references(t, pos=np.empty((np.size(t), 3)))["pos"]

    def walking(self, t) -> np.ndarray:
        """(K,) bool: t in a segment's walking interval [a_k, b_k)."""
        return self._base_references(t, on=np.empty(np.size(t), dtype=bool))["on"]

    def command_at(self, t) -> np.ndarray:
        """(K, 3) the command (vx, vy, yaw rate) of the segment holding t while walking, zero while standing."""
        return self._base_references(t, cmd=np.empty((np.size(t), 3)))["cmd"]

    def command_world(self, t) -> np.ndarray:
        """(K, 2) the commanded base velocity in the world (zero while standing)."""
        return self._base_references(t, vw=np.empty((np.size(t), 2)))["vw"]

    def configuration_reference(self, t, joints) -> np.ndarray:
        """(K, nq): the base position and yaw reference (quaternion of the yaw), the joints ``joints``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        q = np.empty((len(t), 7 + len(joints)))
        q[:, 7:] = joints
        return self._base_references(t, q=q)["q"]

    def velocity_reference(self, t, nv: int) -> np.ndarray:
        """(K, nv): (vx, vy, 0, 0, 0, yaw rate) in the base frame while walking, zero joints."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        v = np.zeros((len(t), nv))
        return self._base_references(t, v=v)["v"]

    # ------------------------------------------------------------------ footholds
    def update(self, t: float, q, v, until: float | None = None) -> None:
        """Footholds from the measured state at time t: each foot's next stance gets Raibert's foothold
        (module docstring), and so does every later one whose swing starts before ``until`` (the end of
        the controller's horizon; None: every later one); a stance that has begun keeps its target
        (``touchdown_target``)."""
        import pinocchio as pin
        seq = self.seq
        q = np.asarray(q, dtype=float)
        k_now = int(seq.phase_index(t)[0])
        if self.max_lead < math.inf:  # the lag allowance: the reference at t at most max_lead from the base (xy)
            lead = self.nominal_base_position(np.array([t]))[0, :2] + self.shift - q[:2]
            dist = float(np.hypot(lead[0], lead[1]))
            if dist > self.max_lead:
                self.shift -= lead * (1.0 - self.max_lead / dist)
        if self.touchdown_target == "measured":
            feet_now = self.foot_positions(q)
            for j, f in enumerate(self.feet):
                if seq.mask[k_now, j]:
                    start = seq.stance_bounds(f, t)[0]
                    if self._landed[f] != start:
                        seq.set_foothold(f, t, [feet_now[j, 0], feet_now[j, 1], self.ground])
                        if feet_now[j, 2] <= self.ground + TOUCH_TOLERANCE:  # down: the target is kept
                            self._landed[f] = start
        plan = self._foothold_plan(k_now, until)
        if plan is None:
            return
        t_td, hip_off, step, walking, rows, cols, which = plan
        R = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
        v_world = (R @ v[:3])[:2]
        cmd0 = self.command_world(np.array([t]))[0]
        hip = q[:2] + v_world * (t_td - t)[:, None] + hip_off
        # the final stance (walking over): under the hip, no step ahead
        p = hip + walking[:, None] * (step + self.k_raibert * (v_world - cmd0))
        P = np.empty((len(rows), 3))
        P[:, :2], P[:, 2] = p[which], self.ground
        seq.write_footholds(rows, cols, P)

    def _foothold_plan(self, k_now: int, until: float | None):
        """What :meth:`update` needs that depends on the time only through the current phase ``k_now`` and
        the phases starting before ``until``, kept per such pair: the touchdowns it plans (of each foot
        after t: the next one, the stance following its current or next swing, and the later ones whose
        swing starts before ``until``, so that no swing in the horizon aims at a stale foothold), their
        times t_td, the feet's offsets rotated by the reference yaw at t_td, the step (T_st / 2) v_cmd,w(t_td),
        whether t_td is in a walking interval, and the (phase, foot) entries of the footholds each fills
        (its whole stance). None: no touchdown to plan."""
        seq = self.seq
        m_until = None if until is None else int(np.searchsorted(seq.starts, until, side="left"))
        key = (k_now, m_until)
        plans = self._plans
        if key in plans:
            return plans[key]
        feet, phases = [], []
        for j in range(len(self.feet)):
            tds = self._touchdowns[j]
            m = int(np.searchsorted(tds, k_now, side="right"))
            for n in range(m, len(tds)):
                # the swing before touchdown tds[n] starts at or after `until` (starts sorted: index >= m_until)
                if n > m and m_until is not None and seq.run_lo[tds[n] - 1, j] >= m_until:
                    break
                feet.append(j)
                phases.append(tds[n])
        plan = None
        if feet:
            t_td = seq.starts[phases]
            n_td = len(t_td)
            ref = self._base_references(t_td, vw=np.empty((n_td, 2)), yaw=np.empty(n_td),
                                        on=np.empty(n_td, dtype=bool))  # one pass for the three
            cmd, yaw = ref["vw"], ref["yaw"]
            c, s = np.cos(yaw), np.sin(yaw)
            off = self.offsets[feet]
            hip_off = np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1]], axis=1)
            rows, cols, which = [], [], []
            for n, (j, k) in enumerate(zip(feet, phases)):
                run = range(k, seq.run_hi[k, j] + 1)
                rows.extend(run)
                cols.extend([j] * len(run))
                which.extend([n] * len(run))
            plan = (t_td, hip_off, 0.5 * self.settings.stance_time * cmd, ref["on"],
                    np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), np.array(which, dtype=np.int64))
        if len(plans) >= 64:
            plans.clear()
        plans[key] = plan
        return plan

    def foot_references(self, t) -> np.ndarray:
        """(K, n_feet, 3): per time and foot, the foothold in stance, the swing curve in swing (every
        (time, foot) pair in swing at once)."""
        seq = self.seq
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((len(t), seq.nc, 3))
        foot_references(t, seq.phase_index(t), seq.mask, seq.run_lo, seq.run_hi, seq.starts, seq.ends,
                        seq.filled_footholds(), float(self.settings.step_height), out)
        return out
