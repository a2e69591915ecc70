"""Figures like the paper's Figs 2-9 (reads recorded runs, computes nothing new)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from auvjax import io  # noqa: E402

COLORS = {"none": "tab:red", "random": "tab:blue", "current": "tab:green", "wave": "tab:pink"}


def _color(name):
    return COLORS.get(name, None)


def paths_3d(runs: dict, ref: np.ndarray, title: str, path: str) -> None:
    """Fig. 2 / 6: 3-D paths against the reference. ``runs``: name -> trace (numpy)."""
    fig = plt.figure(figsize=(7, 5.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k-", lw=1.5, label="desired")
    for name, tr in runs.items():
        p = tr["s"][:, :3]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1, color=_color(name), label=name)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    io.save_figure(fig, path)
    plt.close(fig)


def per_axis(runs: dict, title: str, path: str) -> None:
    """Fig. 3 / 7: x, y, z against time with the reference."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    first = next(iter(runs.values()))
    for i, lab in enumerate("xyz"):
        axes[i].plot(first["t"], first["pd"][:, i], "k-", lw=1.5, label="desired")
        for name, tr in runs.items():
            axes[i].plot(tr["t"], tr["s"][:, i], lw=1, color=_color(name), label=name)
        axes[i].set_ylabel(f"{lab} (m)")
        axes[i].grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=5)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def cross_track(runs: dict, title: str, path: str) -> None:
    """Fig. 4 / 8: cross-track error against time."""
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for name, tr in runs.items():
        ax.plot(tr["t"], tr["cte"], lw=1, color=_color(name), label=name)
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cross-track error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def forces(runs: dict, title: str, path: str) -> None:
    """Fig. 5 / 9: forces and moments tau (eq. 52) against time."""
    labels = ["F_vx (N)", "F_vy (N)", "F_vz (N)", "F_wx (N m)", "F_wy (N m)", "F_wz (N m)"]
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for i, ax in enumerate(axes.T.reshape(-1)):
        for name, tr in runs.items():
            ax.plot(tr["t"], tr["tau"][:, i], lw=0.8, color=_color(name), label=name)
        ax.set_ylabel(labels[i])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[0, 0].set_title(title)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def mc_cte_band(t, quantiles, nominal_cte, label: str, path: str) -> None:
    """Monte Carlo cross-track error over time: median and 5-95 % band, and the no-disturbance run."""
    fig, ax = plt.subplots(figsize=(8, 3.8))
    if quantiles is not None:
        ax.fill_between(t, quantiles[:, 0], quantiles[:, 2], color="tab:blue", alpha=0.3, label=f"5-95 % ({label})")
        ax.plot(t, quantiles[:, 1], color="tab:blue", lw=1, label="median")
    ax.plot(t, nominal_cte, color="tab:red", lw=1, label="no disturbance, nominal plant")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cross-track error (m)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def mc_histograms(per_seed, path: str) -> None:
    """Histograms of the per-seed mean and max cross-track error (after 5 s)."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, col in zip(axes, ("cte_mean_m", "cte_max_m")):
        x = per_seed[col].dropna().to_numpy()
        ax.hist(x, bins=40, color="tab:blue", alpha=0.8)
        ax.set_xlabel(col.replace("_m", " (m)").replace("_", " "))
        ax.set_ylabel("seeds")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)
