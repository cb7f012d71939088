"""Figures of experiment 4.3 (Figs. 3-5 of the paper). Plotting only reads logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plotting import plt, save_figure


def snapshot_times(settings) -> list[float]:
    """A few instants of the twist (Fig. 3): start, extremes of the first period, end of the twist."""
    T, t1 = settings.period, settings.t1
    times = [0.5, t1 + T / 4, t1 + 3 * T / 4, min(t1 + settings.t2, settings.duration)]
    return [t for t in times if 0 < t <= settings.duration]


def plot_anymal_base(log, path: str | Path, settings) -> Path:
    """Fig. 4: base position, base quaternion with the q6 reference, and the optimality error |F|."""
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    t = log.t
    for k, name in enumerate(("q1 (x)", "q2 (y)", "q3 (z)")):
        ax[0].plot(t, log.q[:, k], label=name)
    ax[0].set_ylabel("base position [m]")
    ax[0].legend(loc="best", fontsize=8)
    for k, name in enumerate(("q4", "q5", "q6", "q7")):
        ax[1].plot(t, log.q[:, 3 + k], label=name)
    q6 = np.sin(0.5 * np.array([settings.yaw_ref(float(x)) for x in t]))
    ax[1].plot(t, q6, "k:", label="q6 reference")
    ax[1].set_ylabel("base quaternion")
    ax[1].legend(loc="best", fontsize=8, ncol=5)
    newton = settings.controller == "newton"
    ax[2].semilogy(t, log.optimality_error)
    ax[2].set_ylabel("KKT error before the update" if newton else "|F|")
    ax[2].set_xlabel("time [s]")
    solver = "Gauss-Newton/Riccati" if newton else "C/GMRES (ID)"
    fig.suptitle(f"ANYmal twisting, {solver}, {settings.weights} weights")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_anymal_residuals(log, path: str | Path) -> Path:
    """Fig. 5: |F|, |F| without the Baumgarte rows, the Baumgarte residual (20), the contact error |psi| (10)."""
    fig, ax = plt.subplots(1, 1, figsize=(7.5, 4.0))
    t = log.t
    ax.semilogy(t, log.optimality_error, "-", label="|F| (gross)")
    e = log.extra
    if "residual_baumgarte" in e:
        ax.semilogy(t, e["residual_baumgarte"], "--", label="Baumgarte constraint (20)")
    if "residual_without_baumgarte" in e:
        ax.semilogy(t, e["residual_without_baumgarte"], ":", label="|F| without (20)")
    if "contact_error" in e:
        ax.semilogy(t, np.maximum(e["contact_error"], 1e-12), "-.", label="contact constraint |psi| (10) [m]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def save_snapshots(frames: dict, stem: str | Path) -> list[Path]:
    """Write the rendered frames {time: image} as PNGs ``<stem>_<time>.png``."""
    out = []
    stem = Path(stem)
    for ts, img in sorted(frames.items()):
        path = stem.with_name(f"{stem.name}_{ts:.2f}s.png")
        path.parent.mkdir(parents=True, exist_ok=True)
        plt.imsave(path, np.asarray(img))
        out.append(path)
    return out
