"""Figures of ``idmpc gait``: base velocity against the command, the contact schedule with the foot
heights, the contact forces with the friction-cone bound. Plotting only reads the run's log (its
``extra`` arrays, written by :func:`idmpc.experiments.gait.run_gait`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plotting import plt, save_figure

#: the log's extra arrays the figures read: (n, 3) heading-frame base velocity (vx, vy, yaw rate) and its
#: command; (n, n_feet) the controller's stance mask and the feet's world heights; (n, 3 n_feet) the
#: first stage's contact forces (world-aligned)
GAIT_LOG_KEYS = ("velocity_heading", "velocity_command", "active", "foot_heights", "forces")


def _check(log):
    missing = [k for k in GAIT_LOG_KEYS if k not in log.extra]
    if missing:
        raise ValueError(f"the log has no {', '.join(missing)}: not a log of idmpc gait")


def plot_gait_velocity(log, path: str | Path, title: str = "") -> Path:
    """The base velocity in the heading frame (forward, lateral, yaw rate) against the command."""
    _check(log)
    t, vh, vc = log.t, log.extra["velocity_heading"], log.extra["velocity_command"]
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 7.0), sharex=True)
    for k, label in enumerate(("forward vx [m/s]", "lateral vy [m/s]", "yaw rate [rad/s]")):
        ax[k].plot(t, vh[:, k], "-", lw=0.8, label="measured")
        ax[k].plot(t, vc[:, k], "k--", lw=1.2, label="command")
        ax[k].set_ylabel(label)
        ax[k].grid(True, alpha=0.3)
    ax[0].legend(loc="best", fontsize=8)
    ax[2].set_xlabel("time [s]")
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_gait_contacts(log, path: str | Path, feet, title: str = "") -> Path:
    """The contact schedule (the controller's stance intervals per foot, bars) and the feet's heights."""
    _check(log)
    t, on, z = log.t, np.asarray(log.extra["active"], bool), log.extra["foot_heights"]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    fig, ax = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    for j, name in enumerate(feet):
        k = 0
        bars = []
        while k < len(t):
            if on[k, j]:
                e = k
                while e < len(t) and on[e, j]:
                    e += 1
                bars.append((t[k], t[e - 1] - t[k] + dt))
                k = e
            else:
                k += 1
        ax[0].broken_barh(bars, (j - 0.4, 0.8), color=f"C{j}")
        ax[1].plot(t, z[:, j], color=f"C{j}", lw=0.8, label=name)
    ax[0].set_yticks(range(len(feet)), list(feet))
    ax[0].set_ylabel("stance")
    ax[1].set_ylabel("foot height [m]")
    ax[1].set_xlabel("time [s]")
    ax[1].legend(loc="best", fontsize=8, ncol=len(feet))
    ax[1].grid(True, alpha=0.3)
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_gait_forces(log, path: str | Path, feet, mu: float, title: str = "") -> Path:
    """Per foot, the first stage's normal force f_n and tangential force ||f_t|| against the cone's
    bound mu f_n (Coulomb's cone: ||f_t|| <= mu f_n), stance samples only."""
    _check(log)
    t, on = log.t, np.asarray(log.extra["active"], bool)
    f = np.asarray(log.extra["forces"], float).reshape(len(t), len(feet), 3)
    fig, ax = plt.subplots(len(feet), 1, figsize=(7.5, 2.0 * len(feet) + 1), sharex=True)
    ax = np.atleast_1d(ax)
    for j, name in enumerate(feet):
        fn = np.where(on[:, j], f[:, j, 2], np.nan)
        ft = np.where(on[:, j], np.linalg.norm(f[:, j, :2], axis=1), np.nan)
        ax[j].plot(t, fn, "-", lw=0.8, label="f_n")
        ax[j].plot(t, ft, "-", lw=0.8, label="||f_t||")
        ax[j].plot(t, mu * fn, "k--", lw=0.8, label=f"cone bound mu f_n (mu = {mu:g})")
        ax[j].set_ylabel(f"{name} [N]")
        ax[j].grid(True, alpha=0.3)
    ax[0].legend(loc="best", fontsize=8, ncol=3)
    ax[-1].set_xlabel("time [s]")
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)
