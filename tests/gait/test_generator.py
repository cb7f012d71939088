"""The gait planner: timing of each gait, the command and settings ranges, the base reference against a
numerical integration of the command, Raibert's footholds, the swing references' shape."""

import math

import numpy as np
import pinocchio as pin
import pytest

from idmpc.gait import Command, GaitPlanner, GaitSettings, gait_sequence
from idmpc.robot.anymal import FOOT_FRAMES, anymal, standing_configuration

LF, LH, RF, RH = range(4)


@pytest.fixture(scope="module")
def robot():
    return anymal()


def swinging(seq, t):
    return ~seq.active_at(t)


@pytest.mark.parametrize("gait, pairs", [("trot", [(LF, RH), (RF, LH)]), ("pace", [(LF, LH), (RF, RH)]),
                                         ("bound", [(LF, RF), (LH, RH)])])
def test_pair_gaits(gait, pairs):
    gs = GaitSettings(gait=gait, swing_time=0.25, stance_time=0.25, t_start=0.5, cycles=2)
    seq = gait_sequence(FOOT_FRAMES, gs)
    t = np.arange(0.0, 2.0, 0.01) + 0.005
    sw = swinging(seq, t)
    assert not sw[t < 0.5].any() and not sw[t > gs.t_end].any()
    (a1, a2), (b1, b2) = pairs
    first = (t > 0.5) & (t < 0.75)
    second = (t > 0.75) & (t < 1.0)
    assert sw[first][:, [a1, a2]].all() and not sw[first][:, [b1, b2]].any()
    assert sw[second][:, [b1, b2]].all() and not sw[second][:, [a1, a2]].any()
    assert gs.t_end == pytest.approx(0.5 + 1.5 * 0.5 + 0.25)


def test_walk_one_foot_at_a_time():
    gs = GaitSettings(gait="walk", swing_time=0.2, stance_time=0.6, t_start=0.0, cycles=2)
    seq = gait_sequence(FOOT_FRAMES, gs)
    t = np.arange(0.0, 1.6, 0.01) + 0.005
    sw = swinging(seq, t)
    assert sw.sum(axis=1).max() == 1
    order = [int(np.flatnonzero(sw[i])[0]) for i in (10, 30, 50, 70)]  # the lateral sequence
    assert order == [LH, LF, RH, RF]


@pytest.mark.parametrize("kwargs, message", [
    ({"gait": "gallop"}, "gait must be one of"),
    ({"swing_time": 0.05}, r"swing_time = 0.05 is out of its range \[0.1, 1\]"),
    ({"stance_time": float("nan")}, "stance_time must be a finite number"),
    ({"step_height": 0.3}, r"step_height = 0.3 is out of its range \[0, 0.25\]"),
    ({"gait": "walk", "swing_time": 0.25, "stance_time": 0.5}, "at least 3 x swing_time"),
    ({"gait": "trot", "swing_time": 0.3, "stance_time": 0.2}, "no flight phase"),
    ({"cycles": -1}, "cycles must be an integer >= 0"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GaitSettings(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"vx": 1.5}, r"command vx = 1.5 is out of its range \[-1, 1\]"),
    ({"vy": -0.6}, r"command vy = -0.6 is out of its range \[-0.5, 0.5\]"),
    ({"yaw_rate": 2.0}, r"command yaw_rate = 2 is out of its range \[-1, 1\]"),
    ({"vx": float("nan")}, "command vx must be a finite number"),
])
def test_command_out_of_range(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Command(**kwargs)


def yawed(robot, yaw):
    q = standing_configuration(robot=robot)
    q[:2] = [0.3, -0.2]
    q[3:7] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
    return q


def test_base_reference_integrates_the_command(robot):
    """p(t), yaw(t) against an explicit Euler integration of the command (rotated by yaw) on a fine grid."""
    cmd = Command(0.4, -0.1, 0.5)
    gs = GaitSettings(t_start=0.5, cycles=3)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, cmd, yawed(robot, 0.3))
    dt = 1e-5
    t = np.arange(0.0, gs.t_end + 0.5, dt)
    on = (t >= gs.t_start) & (t < gs.t_end)
    yaw = 0.3 + np.concatenate([[0.0], np.cumsum(on[:-1] * cmd.yaw_rate * dt)])
    vx = np.cos(yaw) * cmd.vx - np.sin(yaw) * cmd.vy
    vy = np.sin(yaw) * cmd.vx + np.cos(yaw) * cmd.vy
    x = 0.3 + np.concatenate([[0.0], np.cumsum(on[:-1] * vx[:-1] * dt)])
    y = -0.2 + np.concatenate([[0.0], np.cumsum(on[:-1] * vy[:-1] * dt)])
    pick = np.arange(0, len(t), 20000)
    ref = pl.base_position(t[pick])
    np.testing.assert_allclose(ref[:, 0], x[pick], atol=1e-4)
    np.testing.assert_allclose(ref[:, 1], y[pick], atol=1e-4)
    np.testing.assert_allclose(pl.base_yaw(t[pick]), yaw[pick], atol=1e-4)
    qr = pl.configuration_reference(t[pick], np.zeros(12))
    np.testing.assert_allclose(np.linalg.norm(qr[:, 3:7], axis=1), 1.0)
    vr = pl.velocity_reference(np.array([0.0, 1.0]), 18)
    np.testing.assert_array_equal(vr[:, [0, 1, 5]], [[0, 0, 0], [0.4, -0.1, 0.5]])


def test_raibert_footholds(robot):
    """The footholds of the next stances from a measured state, by the formula (own evaluation)."""
    cmd = Command(0.3, 0.1, 0.0)
    gs = GaitSettings(t_start=0.0, cycles=4)
    q0 = yawed(robot, 0.0)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, cmd, q0)
    q = q0.copy()
    q[:2] += [0.05, 0.01]
    v = np.zeros(18)
    v[:2] = [0.5, -0.1]  # the base frame is the world's at yaw 0
    t = 0.1  # LF, RH swing over [0, 0.25); RF, LH stand until 0.25 and swing until 0.5
    pl.update(t, q, v)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q0)
    feet0 = np.array([data.oMf[robot.model.getFrameId(f)].translation for f in FOOT_FRAMES])
    ground = feet0[:, 2].mean()
    k = math.sqrt((q0[2] - ground) / 9.81)
    vc = np.array([0.3, 0.1])
    for j, t_td in ((LF, 0.25), (RH, 0.25), (RF, 0.5), (LH, 0.5)):
        r = feet0[j, :2] - q0[:2]
        expect = q[:2] + v[:2] * (t_td - t) + r + 0.5 * 0.25 * vc + k * (v[:2] - vc)
        _, P = pl.seq.sets_at([t_td + 1e-6])
        np.testing.assert_allclose(P[0, j, :2], expect, atol=1e-12)
        assert P[0, j, 2] == pytest.approx(ground)


def test_footholds_inside_the_horizon(robot):
    """A swing that starts inside the horizon aims at a Raibert foothold from the measured state, not at the
    stance's initial foothold (the standing feet): LF, 1 m ahead of its start at t = 2.1 (swing until
    2.25, stance until 2.5, swing until 2.75), with the horizon's end at 2.6 gets its touchdown at 2.75
    planned; the one at 3.25 (its swing from 3.0, beyond the horizon) not until ``until`` allows it."""
    cmd = Command(0.3)
    gs = GaitSettings(t_start=0.0, cycles=10)
    q0 = yawed(robot, 0.0)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, cmd, q0)
    initial = pl.seq.sets_at([3.3])[1][0, LF].copy()
    q = q0.copy()
    q[0] += 1.0
    v = np.zeros(18)
    v[0] = 0.3  # the command: the capture term is zero
    t = 2.1
    pl.update(t, q, v, until=t + 0.5)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q0)
    r = data.oMf[robot.model.getFrameId(FOOT_FRAMES[LF])].translation[:2] - q0[:2]
    for t_td in (2.25, 2.75):
        expect = q[:2] + v[:2] * (t_td - t) + r + 0.5 * 0.25 * np.array([0.3, 0.0])
        np.testing.assert_allclose(pl.seq.sets_at([t_td + 1e-6])[1][0, LF, :2], expect, atol=1e-12)
    np.testing.assert_array_equal(pl.seq.sets_at([3.3])[1][0, LF], initial)
    ti = np.linspace(2.25, t + 0.5, 13)  # from the current swing's touchdown to the horizon's end
    hip = q[0] + r[0] + 0.3 * (ti - t)
    assert np.all(np.abs(pl.foot_references(ti)[:, LF, 0] - hip) < 0.1)
    pl.update(t, q, v)  # until=None: every later touchdown
    expect = q[:2] + v[:2] * (3.25 - t) + r + 0.5 * 0.25 * np.array([0.3, 0.0])
    np.testing.assert_allclose(pl.seq.sets_at([3.3])[1][0, LF, :2], expect, atol=1e-12)


@pytest.mark.parametrize("convention", ["planned", "measured"])
def test_touchdown_target(robot, convention):
    """Once LF's stance has begun its target no longer moves: the planned foothold frozen at touchdown
    (default), or the foot's measured position at the first sample of the stance."""
    gs = GaitSettings(t_start=0.0, cycles=4)
    q0 = yawed(robot, 0.0)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, Command(0.3), q0, touchdown_target=convention)
    v = np.zeros(18)
    pl.update(0.2, q0, v)
    planned = pl.seq.sets_at([0.3])[1][0, LF].copy()
    q = q0.copy()
    q[0] += 0.02  # the base (and the feet) 2 cm ahead at the first sample of LF's stance
    pl.update(0.2525, q, v)
    landed = pl.foot_positions(q)[LF]
    _, P = pl.seq.sets_at([0.3])
    if convention == "planned":
        np.testing.assert_array_equal(P[0, LF], planned)
    else:
        np.testing.assert_allclose(P[0, LF, :2], landed[:2])
        assert abs(landed[0] - planned[0]) > 0.01
    q[0] += 0.05
    v[0] = 0.4
    pl.update(0.3, q, v)  # later samples of the same stance keep it
    _, P2 = pl.seq.sets_at([0.3])
    np.testing.assert_array_equal(P2[0, LF], P[0, LF])
    with pytest.raises(ValueError, match="touchdown_target must be one of"):
        GaitPlanner(robot, FOOT_FRAMES, gs, Command(0.3), q0, touchdown_target="late")


def test_swing_reference_shape(robot):
    """Every foot's first swing [a, b): lift-off at the previous foothold, touchdown at the next, zero
    velocity at both ends, the apex step_height above the straight line at mid-swing; the foothold in
    stance (all feet evaluated in one call, the diagonal pairs swinging in turns)."""
    gs = GaitSettings(t_start=0.0, cycles=4, step_height=0.08)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, Command(0.3), yawed(robot, 0.0))
    pl.update(0.0, pl.q0, np.zeros(18))
    eps = 1e-6
    for j, (a, b) in {LF: (0.0, 0.25), RH: (0.0, 0.25), RF: (0.25, 0.5), LH: (0.25, 0.5)}.items():
        assert pl.seq.stance_bounds(FOOT_FRAMES[j], 0.5 * (a + b)) == (a, b)
        _, P = pl.seq.sets_at([a - 1e-3, b + 0.05])
        p_lo, p_td = P[0, j], P[1, j]
        ref = pl.foot_references(np.array([a, a + eps, 0.5 * (a + b), b - eps, b, b + 0.05]))[:, j]
        np.testing.assert_allclose(ref[0], p_lo, atol=1e-12)
        np.testing.assert_allclose(ref[4], p_td, atol=1e-12)
        np.testing.assert_allclose(ref[5], p_td, atol=1e-12)
        np.testing.assert_allclose((ref[1] - ref[0]) / eps, 0.0, atol=1e-4)
        np.testing.assert_allclose((ref[4] - ref[3]) / eps, 0.0, atol=1e-4)
        np.testing.assert_allclose(ref[2], 0.5 * (p_lo + p_td) + [0, 0, 0.08], atol=1e-12)


def test_lag_allowance(robot):
    """A base 30 cm behind its integrated reference: the reference is shifted back to max_lead ahead of it
    (the nominal reference unchanged); a base within max_lead leaves the shift as it is."""
    gs = GaitSettings(t_start=0.0, cycles=20)
    q0 = yawed(robot, 0.0)
    pl = GaitPlanner(robot, FOOT_FRAMES, gs, Command(0.3), q0, max_lead=0.05)
    t = 2.0
    nominal = pl.nominal_base_position([t])[0]
    q = q0.copy()
    q[:2] = nominal[:2] - [0.3, 0.0]
    pl.update(t, q, np.zeros(18))
    np.testing.assert_allclose(pl.base_position([t])[0, :2] - q[:2], [0.05, 0.0], atol=1e-12)
    np.testing.assert_array_equal(pl.nominal_base_position([t])[0], nominal)
    shift = pl.shift.copy()
    q[0] += 0.02
    pl.update(t, q, np.zeros(18))
    np.testing.assert_array_equal(pl.shift, shift)


def _planner(robot, command, gs, yaw=0.3):
    return GaitPlanner(robot, FOOT_FRAMES, gs, command, yawed(robot, yaw))


def test_constant_command_is_the_one_segment_schedule(robot):
    """A Command gives the one-segment schedule of the settings' cycles; its base references are the
    closed form of the module docstring from t_start to t_end (own evaluation), its phases the trot's."""
    from idmpc.gait import Schedule, Segment
    gs = GaitSettings(t_start=0.5, cycles=2, stance_time=0.3)
    cmd = Command(0.4, -0.1, 0.5)
    sched = Schedule.constant(gs, cmd)
    assert sched.segments == (Segment(2 * 0.55, "trot", 0.4, -0.1, 0.5),)
    pl, pl2 = _planner(robot, cmd, gs), _planner(robot, sched, gs)
    t = np.linspace(0.0, 2.5, 501)
    s = np.clip(t - 0.5, 0.0, gs.t_end - 0.5)
    assert pl.t_end == gs.t_end == pytest.approx(0.5 + 1.5 * 0.55 + 0.25)
    yaw = 0.3 + 0.5 * s
    a = (0.4 * np.sin(0.5 * s) + 0.1 * (1 - np.cos(0.5 * s))) / 0.5
    b = (0.4 * (1 - np.cos(0.5 * s)) - 0.1 * np.sin(0.5 * s)) / 0.5
    x, y = 0.3 + math.cos(0.3) * a - math.sin(0.3) * b, -0.2 + math.sin(0.3) * a + math.cos(0.3) * b
    on = (t >= 0.5) & (t < gs.t_end)
    for p in (pl, pl2):
        np.testing.assert_allclose(p.base_yaw(t), yaw, atol=1e-14)
        np.testing.assert_allclose(p.nominal_base_position(t)[:, :2], np.stack([x, y], 1), atol=1e-14)
        np.testing.assert_array_equal(p.walking(t), on)
        vw = np.stack([np.cos(yaw) * 0.4 + np.sin(yaw) * 0.1, np.sin(yaw) * 0.4 - np.cos(yaw) * 0.1], 1)
        np.testing.assert_allclose(p.command_world(t), vw * on[:, None], atol=1e-14)
    # LF, RH swing over [0.5 + n P, 0.75 + n P), RF, LH over [0.775 + n P, 1.025 + n P), n = 0, 1 (P = 0.55)
    lf_rh, rf_lh, four = ["LF_FOOT", "RH_FOOT"], ["LH_FOOT", "RF_FOOT"], sorted(FOOT_FRAMES)
    want = [(0.0, 0.5, four), (0.5, 0.75, rf_lh), (0.75, 0.775, four), (0.775, 1.025, lf_rh), (1.025, 1.05, four),
            (1.05, 1.3, rf_lh), (1.3, 1.325, four), (1.325, 1.575, lf_rh), (1.575, 2.125, four)]
    got = [(ph.start, ph.end, sorted(ph.active)) for ph in pl.seq.phases]
    assert len(got) == len(want)
    for (a0, b0, act), (a1, b1, act1) in zip(got, want):
        assert a0 == pytest.approx(a1, abs=1e-12) and b0 == pytest.approx(b1, abs=1e-12) and act == act1
    assert [(ph.start, ph.end, ph.active) for ph in pl2.seq.phases] == [(ph.start, ph.end, ph.active)
                                                                       for ph in pl.seq.phases]


SCRIPT = [{"duration": 0.5}, {"duration": 1.2, "gait": "trot", "vx": 0.3, "yaw_rate": 0.4},
          {"duration": 1.0, "gait": "trot", "vx": -0.2, "vy": 0.1, "yaw_rate": -0.5}, {"duration": 0.5}]


def test_schedule_base_reference_integrates_the_piecewise_command(robot):
    """Stand, trot turning (1.2 s: two 0.5 s cycles, then all feet down), trot back and sideways turning the
    other way, stand: p(t), yaw(t) against an explicit Euler integration of the piecewise command over
    the walking intervals [1.0, 2.0) and [2.2, 3.2) (t_start = 0.5)."""
    from idmpc.gait import Schedule
    gs = GaitSettings(t_start=0.5)
    pl = _planner(robot, Schedule(SCRIPT), gs)
    assert pl.t_end == pytest.approx(3.2)
    dt = 1e-5
    t = np.arange(0.0, 4.0, dt)
    seg1, seg2 = (t >= 1.0) & (t < 2.0), (t >= 2.2) & (t < 3.2)
    vx, vy, w = 0.3 * seg1 - 0.2 * seg2, 0.1 * seg2, 0.4 * seg1 - 0.5 * seg2
    yaw = 0.3 + np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    wx, wy = np.cos(yaw) * vx - np.sin(yaw) * vy, np.sin(yaw) * vx + np.cos(yaw) * vy
    x = 0.3 + np.concatenate([[0.0], np.cumsum(wx[:-1] * dt)])
    y = -0.2 + np.concatenate([[0.0], np.cumsum(wy[:-1] * dt)])
    pick = np.arange(0, len(t), 5000)
    ref = pl.base_position(t[pick])
    np.testing.assert_allclose(ref[:, 0], x[pick], atol=1e-4)
    np.testing.assert_allclose(ref[:, 1], y[pick], atol=1e-4)
    np.testing.assert_allclose(pl.base_yaw(t[pick]), yaw[pick], atol=1e-4)
    np.testing.assert_array_equal(pl.walking(t[pick]), (seg1 | seg2)[pick])
    np.testing.assert_allclose(pl.command_world(t[pick]), np.stack([wx, wy], 1)[pick], atol=1e-12)
    vr = pl.velocity_reference(np.array([0.7, 1.5, 2.1, 2.5, 3.5]), 18)
    np.testing.assert_array_equal(vr[:, [0, 1, 5]], [[0, 0, 0], [0.3, 0, 0.4], [0, 0, 0], [-0.2, 0.1, -0.5],
                                                     [0, 0, 0]])


def test_schedule_sequence_stands_between_the_gaits():
    """The phases of a schedule: all feet down in a stand and after a segment's last cycle, a trot's pairs
    in its segment, one foot at a time in a walk's (stance 0.75 s, swing 0.25 s: both gaits fit)."""
    from idmpc.gait import Schedule
    gs = GaitSettings(t_start=0.5, swing_time=0.25, stance_time=0.75)
    sched = Schedule([{"duration": 1.0}, {"duration": 2.5, "gait": "trot"}, {"duration": 2.0, "gait": "walk"},
                      {"duration": 1.0}])
    seq = gait_sequence(FOOT_FRAMES, gs, 0.0, sched)
    t = np.arange(0.0, 7.0, 0.01) + 0.005
    sw = swinging(seq, t)
    # t_start 0.5: stand to 1.5; trot from 1.5, two 1 s cycles, its last touchdown at 1.5 + 1.5 + 0.25;
    # walk from 4.0, two cycles, the last touchdown at 4.0 + 1.75 + 0.25; stand from 6.0
    assert not sw[t < 1.5].any() and not sw[(t > 3.25) & (t < 4.0)].any() and not sw[t > 6.0].any()
    trot, walk = (t > 1.5) & (t < 3.25), (t > 4.0) & (t < 6.0)
    assert np.all(sw[trot][:, LF] == sw[trot][:, RH]) and np.all(sw[trot][:, RF] == sw[trot][:, LH])
    assert sw[trot].any(axis=0).all() and not (sw[trot][:, LF] & sw[trot][:, RF]).any()
    assert sw[walk].sum(axis=1).max() == 1 and sw[walk].any(axis=0).all()
    assert seq.phase_index(np.array([3.6]))[0] == seq.phase_index(np.array([3.3]))[0]  # one four-feet phase


@pytest.mark.parametrize("segments, message", [
    ([], "a schedule needs at least one segment"),
    ([{"duration": -1.0}], "segment 0: duration must be positive, got -1"),
    ([{"duration": 1.0}, {"duration": 0.0, "gait": "trot"}], "segment 1: duration must be positive, got 0"),
    ([{"duration": float("inf")}], "segment 0: duration must be a finite number, got inf"),
    ([{"duration": 1.0, "gait": "gallop"}], r"segment 0: gait must be one of \('stand', 'trot'"),
    ([{"duration": 1.0, "gait": "trot", "vx": 1.5}], r"segment 0: command vx = 1.5 is out of its range \[-1, 1\]"),
    ([{"duration": 1.0, "gait": "trot", "yaw_rate": -2}], r"segment 0: command yaw_rate = -2 is out of its range"),
    ([{"duration": 1.0, "vx": 0.2}], "segment 0: a stand segment's command must be zero, got vx = 0.2"),
    ([{"duration": 1.0, "speed": 0.2}], r"segment 0: unknown key 'speed' \(known: duration, gait, vx, vy, yaw_rate\)"),
    ([{"gait": "trot"}], "segment 0: no duration"),
    ("trot", "a schedule is a sequence of segments, got str"),
])
def test_bad_schedules(segments, message):
    from idmpc.gait import Schedule
    with pytest.raises((ValueError, TypeError), match=message):
        Schedule(segments)


@pytest.mark.parametrize("segments, message", [
    ([{"duration": 0.4, "gait": "trot"}], r"segment 0: its duration 0.4 s is shorter than one trot cycle \(0.5 s\)"),
    ([{"duration": 1.0}, {"duration": 2.0, "gait": "walk"}], "segment 1: walk: stance_time 0.25 must be at least 3"),
])
def test_schedule_timing_errors(robot, segments, message):
    """Errors of a schedule against the gait's times, raised when the planner is built."""
    from idmpc.gait import Schedule
    with pytest.raises(ValueError, match=message):
        _planner(robot, Schedule(segments), GaitSettings())


def test_planner_takes_a_command_or_a_schedule(robot):
    with pytest.raises(TypeError, match="command must be a Command or a Schedule"):
        _planner(robot, [{"duration": 1.0}], GaitSettings())


def test_legs_of_front_hind_first_names():
    """Solo12's and Go1's foot names (front/hind first) get the trot's legs as ANYmal's: FL and HR swing
    together, as LF and RH; a name of no leg is refused naming the prefixes."""
    from idmpc.gait.generator import GaitSettings, gait_sequence
    gs = GaitSettings(t_start=0.1, cycles=1)
    for feet in (("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT"), ("FL_foot", "FR_foot", "RL_foot", "RR_foot")):
        active = gait_sequence(feet, gs).active_at(np.array([0.05, 0.2, 0.45]))
        np.testing.assert_array_equal(active, [[True] * 4, [False, True, True, False], [True, False, False, True]])
    with pytest.raises(ValueError, match="foot 'XX_FOOT' does not name a leg .*LF, LH, RF, RH, FL"):
        gait_sequence(("XX_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT"), gs)
