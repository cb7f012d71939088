"""Figures. Plotting only reads logs; it never runs a controller."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .closedloop.log import Log  # noqa: E402


def save_figure(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def plot_arm_run(log: Log, path: str | Path, title: str = "", passive_dofs=()) -> Path:
    """Fig. 2 of the paper: joint angles, velocities, torques (passive included), |F|."""
    fig, ax = plt.subplots(4, 1, figsize=(7.5, 9), sharex=True)
    n = log.q.shape[1]
    passive = set(int(i) for i in passive_dofs)
    for j in range(n):
        label = f"joint {j + 1}" + (" (passive)" if j in passive else "")
        ls = "--" if j in passive else "-"
        ax[0].plot(log.t, log.q[:, j], ls, label=label)
        ax[1].plot(log.t, log.v[:, j], ls, label=label)
        ax[2].plot(log.t, log.u_applied[:, j], ls, label=label)
    ax[0].set_ylabel("angle [rad]")
    ax[1].set_ylabel("velocity [rad/s]")
    ax[2].set_ylabel("applied torque [N m]")
    ax[3].semilogy(log.t, np.maximum(log.optimality_error, 1e-16), "k-")
    ax[3].set_ylabel("optimality error |F|")
    ax[3].set_xlabel("time [s]")
    ax[0].legend(loc="upper right", fontsize=8, ncol=2)
    for a in ax:
        a.grid(True, alpha=0.3)
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)
