"""The planner's references at a grid of times, compiled: the base pose and velocity integrated from the
schedule's command, and the feet's references (the foothold in stance, the swing curve in swing).

The formulas are those of :mod:`idmpc.gait.generator` (its module docstring), evaluated time by time in
the order of its numpy expressions (no fast-math), so that the values are those of the numpy evaluation
to the last bit: one call per grid instead of a few dozen small numpy operations.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def displacement(vx, vy, w, s, yaw):  # pragma: no cover - compiled
    """The base's world displacement (dx, dy) after walking time s at the command (vx, vy, w) from the
    heading yaw: R(yaw) ((vx sin(w s) - vy (1 - cos(w s))) / w, (vx (1 - cos(w s)) + vy sin(w s)) / w),
    R(yaw) (vx, vy) s for |w| < 1e-9."""
    ws = w * s
    sw, cw = np.sin(ws), 1.0 - np.cos(ws)
    if abs(w) < 1e-9:
        a, b = vx * s, vy * s
    else:
        inv = 1.0 / w
        a, b = (vx * sw - vy * cw) * inv, (vx * cw + vy * sw) * inv
    c, sn = np.cos(yaw), np.sin(yaw)
    return c * a - sn * b, sn * a + c * b


@njit(cache=True)
def base_references(t, seg_a, seg_b, seg_len, seg_p, seg_yaw, seg_cmd, shift, z0, pos, q, yaw, cmd, on, v,
                    vw):  # pragma: no cover - compiled
    """At the times t (K,): the segment k holding t_i (the last starting at or before it, the first before
    the schedule), its walking time s = t_i - a_k clipped to [0, b_k - a_k] and whether it walks
    (a_k <= t_i < b_k); from there, into the outputs with K rows (an output with no rows is skipped):

    * pos (K, 3): the base position p_k + :func:`displacement` (s from yaw_k), at the height z0;
    * q (K, >= 7): that position + ``shift`` in xy and the quaternion (x, y, z, w) of the yaw; the other
      columns are left as they are;
    * yaw (K,): the reference yaw yaw_k + w s;
    * cmd (K, 3), on (K,): the command (vx, vy, yaw rate) of the segment while walking (zero while
      standing), whether it walks;
    * v (K, >= 6): the command in columns 0, 1, 5 (Pinocchio's free-flyer velocity in the base frame);
    * vw (K, 2): the command's (vx, vy) rotated by the reference yaw (the world frame).
    """
    for i in range(t.shape[0]):
        ti = t[i]
        k = max(np.searchsorted(seg_a, ti, side="right") - 1, 0)
        ak = seg_a[k]
        walks = ti >= ak and ti < seg_b[k]
        f = 1.0 if walks else 0.0
        s = min(max(ti - ak, 0.0), seg_len[k])
        vx, vy, w = seg_cmd[k, 0] * f, seg_cmd[k, 1] * f, seg_cmd[k, 2] * f
        y = seg_yaw[k] + seg_cmd[k, 2] * s
        if pos.shape[0] or q.shape[0]:
            dx, dy = displacement(seg_cmd[k, 0], seg_cmd[k, 1], seg_cmd[k, 2], s, seg_yaw[k])
            px, py = seg_p[k, 0] + dx, seg_p[k, 1] + dy
            if pos.shape[0]:
                pos[i, 0], pos[i, 1], pos[i, 2] = px, py, z0
            if q.shape[0]:
                q[i, 0], q[i, 1], q[i, 2] = px + shift[0], py + shift[1], z0
                half = 0.5 * y
                q[i, 3], q[i, 4], q[i, 5], q[i, 6] = 0.0, 0.0, np.sin(half), np.cos(half)
        if yaw.shape[0]:
            yaw[i] = y
        if cmd.shape[0]:
            cmd[i, 0], cmd[i, 1], cmd[i, 2] = vx, vy, w
        if on.shape[0]:
            on[i] = walks
        if v.shape[0]:
            v[i, 0], v[i, 1], v[i, 5] = vx, vy, w
        if vw.shape[0]:
            c, sn = np.cos(y), np.sin(y)
            vw[i, 0] = c * vx - sn * vy
            vw[i, 1] = sn * vx + c * vy


@njit(cache=True)
def foot_references(t, idx, mask, run_lo, run_hi, starts, ends, P, step_height, out):  # pragma: no cover
    """out (K, n_feet, 3): at the times t (K,) of the phases idx (K,), each foot's foothold P[idx_i, j] in
    stance; in swing (from the previous stance's foothold p_lo to the next one's p_td, over the swing
    [t_lo, t_td), s = (t - t_lo) / (t_td - t_lo) clipped to [0, 1])
    p_lo + (p_td - p_lo)(3 s² - 2 s³) + (0, 0, h 16 s² (1 - s)²). P (phases, n_feet, 3): the footholds
    with an inactive foot's the next stance's
    (:meth:`~idmpc.problem.contact_sequence.ContactSequence.filled_footholds`)."""
    last = P.shape[0] - 1
    for i in range(t.shape[0]):
        k = idx[i]
        for j in range(P.shape[1]):
            if mask[k, j]:
                for c in range(3):
                    out[i, j, c] = P[k, j, c]
                continue
            lo, hi = run_lo[k, j], run_hi[k, j]
            t_lo = starts[lo]
            s = min(max((t[i] - t_lo) / (ends[hi] - t_lo), 0.0), 1.0)
            poly = 3.0 * s * s - 2.0 * s ** 3.0
            b, e = max(lo - 1, 0), min(hi + 1, last)
            for c in range(3):
                out[i, j, c] = P[b, j, c] + (P[e, j, c] - P[b, j, c]) * poly
            x = s * (1.0 - s)
            out[i, j, 2] += step_height * 16.0 * (x * x)
