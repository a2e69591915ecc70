"""Figures like the paper's Figs 2-9 (reads recorded runs, computes nothing new)."""

from __future__ import annotations

import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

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


def cross_track(runs: dict, title: str, path: str, t_skip: float | None = None) -> None:
    """Fig. 4 / 8: cross-track error against time; with ``t_skip``, the window t > t_skip of the
    tables shaded off before it and each run's maximum in it marked."""
    fig, ax = plt.subplots(figsize=(8, 3.8))
    for name, tr in runs.items():
        ax.plot(tr["t"], tr["cte"], lw=1, color=_color(name), label=name)
        if t_skip is not None and np.any(tr["t"] > t_skip):
            keep = tr["t"] > t_skip
            i = np.argmax(np.where(keep, tr["cte"], -np.inf))
            ax.plot(tr["t"][i], tr["cte"][i], "v", ms=7, color=_color(name))
            ax.annotate(f"{tr['cte'][i]:.2f} m, {tr['t'][i]:g} s", (tr["t"][i], tr["cte"][i]), fontsize=7,
                        xytext=(4, 4), textcoords="offset points", color=_color(name))
    if t_skip is not None:
        ax.axvspan(0.0, t_skip, color="0.9", zorder=0, label=f"t <= {t_skip:g} s (not counted)")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cross-track error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def paper_figures(cfg, traces: dict, tag: str, title: str, folder: str) -> None:
    """Figs 2-5 (raster) or 6-9 (sinusoid) of one table's runs: ``traces`` disturbance -> Trace."""
    import os

    import jax
    import jax.numpy as jnp

    from auvjax import metrics

    runs = {d: t._asdict() for d, t in traces.items()}
    ref = np.asarray(jax.vmap(cfg.trajectory)(jnp.asarray(next(iter(traces.values())).t)))
    paths_3d(runs, ref, title, os.path.join(folder, f"{tag}_3d.png"))
    per_axis(runs, title, os.path.join(folder, f"{tag}_axes.png"))
    cross_track(runs, title, os.path.join(folder, f"{tag}_cte.png"), t_skip=metrics.T_SKIP)
    forces(runs, title, os.path.join(folder, f"{tag}_tau.png"))


def paper_percentiles(per_seed: dict, path: str) -> None:
    """Histograms of the per-seed mean cross-track error (random disturbance, one panel per trajectory),
    the paper's single run marked with its percentile."""
    from auvjax import reproduction

    fig, axes = plt.subplots(1, len(per_seed), figsize=(5 * len(per_seed), 3.6), squeeze=False)
    for ax, (traj, values) in zip(axes[0], per_seed.items()):
        x = values["mean"]
        paper = reproduction.PAPER[traj]["random"][2]
        ax.hist(x, bins=40, color="tab:blue", alpha=0.7, label=f"auvjax, {x.size} seeds")
        ax.axvline(paper, color="k", lw=1.5,
                   label=f"paper {paper:g} m: {reproduction.percentile_of(x, paper):.1f}th percentile")
        ax.set_xlabel("per-seed mean cross-track error after 5 s (m)")
        ax.set_ylabel("seeds")
        ax.set_title(f"{traj}, random disturbance, kinematic plant", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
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


def oat_curves(oat, path: str) -> None:
    """One-at-a-time sensitivity: one panel per parameter, the mean cross-track error of the seeds
    that kept tracking (95 % interval of the mean) against the scale factor, and the lost fraction."""
    names = list(dict.fromkeys(oat["parameter"]))
    ncol = min(6, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.6 * ncol, 2.1 * nrow), sharex=True, squeeze=False)
    for ax, name in zip(axes.reshape(-1), names):
        g = oat[oat["parameter"] == name]
        ax.fill_between(g["scale"], g["cte_mean_ci95_low"], g["cte_mean_ci95_high"], color="tab:blue", alpha=0.25)
        ax.plot(g["scale"], g["cte_mean_mean"], "o-", color="tab:blue", ms=2.5, lw=1)
        ax.set_title(name, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if g["lost_fraction"].max() > 0:
            ax2 = ax.twinx()
            ax2.plot(g["scale"], g["lost_fraction"], "s--", color="tab:red", ms=2.5, lw=0.8)
            ax2.set_ylim(-0.05, 1.05)
            ax2.tick_params(labelsize=6, colors="tab:red")
    for ax in axes.reshape(-1)[len(names):]:
        ax.set_visible(False)
    noise = [n.startswith("noise_") or n == "sensor_noise" for n in names]  # sensitivity.NOISE, NOISE_GROUP
    fig.supxlabel("scale factor on the sensor's error sigmas (the filter told them)" if all(noise) else
                  "scale factor on the plant coefficient (controller: Table 1)" if not any(noise) else
                  "scale factor on the plant coefficient (controller: Table 1) or the sensor's error sigmas",
                  fontsize=9)
    fig.supylabel("mean cross-track error,\ntracked seeds (m)", fontsize=9)
    fig.suptitle("one at a time (red, right axis: fraction of seeds that lost the path)", fontsize=9)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def tornado(tor, path: str) -> None:
    """Tornado chart: change of the mean cross-track error (lost seeds counted at the loss threshold)
    at the low and high ends of the grid, largest first, as ordered in ``tor``; lost fractions annotated."""
    tor = tor.iloc[::-1]
    y = np.arange(len(tor))
    fig, ax = plt.subplots(figsize=(7, 0.28 * len(tor) + 1.4))
    lo_lab = f"scale {tor['scale_low'].iloc[0]:g}" if len(tor) else "low"
    hi_lab = f"scale {tor['scale_high'].iloc[0]:g}" if len(tor) else "high"
    ax.barh(y - 0.2, tor["delta_low"], 0.4, color="tab:blue", alpha=0.8, label=lo_lab)
    ax.barh(y + 0.2, tor["delta_high"], 0.4, color="tab:orange", alpha=0.8, label=hi_lab)
    for yi, (_, r) in zip(y, tor.iterrows()):
        lost = [f"{s}: {f:.0%} lost" for s, f in (("low", r["lost_low"]), ("high", r["lost_high"])) if f > 0]
        if lost:
            ax.annotate(", ".join(lost), (max(r["delta_low"], r["delta_high"], 0.0), yi), xytext=(3, 0),
                        textcoords="offset points", va="center", fontsize=6, color="tab:red")
    ax.axvline(0.0, color="k", lw=0.8)
    if (tor[["lost_low", "lost_high"]].to_numpy() > 0).any():
        ax.margins(x=0.3)  # room for the annotations
    ax.set_yticks(y, tor["parameter"], fontsize=7)
    ax.set_xlabel("change of mean cross-track error from nominal (m; lost seeds count as the threshold)")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def sobol_bars(sob, path: str) -> None:
    """First-order and total Sobol indices with their 95 % bootstrap intervals; a second panel for the
    indices of the lost fraction when any seed lost the path."""
    lost = sob["S1_lost"].notna().any()
    fig, axes = plt.subplots(1 + lost, 1, figsize=(max(6, 0.38 * len(sob) + 2), 3.3 * (1 + lost)), squeeze=False)
    x = np.arange(len(sob))
    panels = [("", "log mean cross-track error")] + ([("_lost", "lost fraction")] if lost else [])
    for ax, (suffix, what) in zip(axes[:, 0], panels):
        ax.bar(x - 0.2, sob[f"S1{suffix}"], 0.4, yerr=sob[f"S1{suffix}_conf"], capsize=2, color="tab:blue",
               label="first order S1")
        ax.bar(x + 0.2, sob[f"ST{suffix}"], 0.4, yerr=sob[f"ST{suffix}_conf"], capsize=2, color="tab:orange",
               label="total ST")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xticks(x, sob["parameter"], rotation=60, ha="right", fontsize=7)
        ax.set_ylabel(f"Sobol index of {what}", fontsize=8)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def gradient_bars(grad, path: str) -> None:
    """Normalised sensitivities d log(mean cross-track error) / d log(coefficient) at Table 1: the AD
    gradient through the closed loop (bars) and central finite differences (markers)."""
    x = np.arange(len(grad))
    fig, ax = plt.subplots(figsize=(max(6, 0.38 * len(grad) + 2), 3.6))
    ax.bar(x, grad["dlogJ_dlogp_ad"], 0.6, color="tab:blue", label="jax.jacfwd through the closed loop")
    ax.plot(x, grad["dlogJ_dlogp_fd"], "k_", ms=12, mew=1.5, label="central finite difference")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.set_xticks(x, grad["parameter"], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("d log(error) / d log(coefficient)", fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


CONTROLLER_COLORS = {"paper": "tab:red", "innerloop": "tab:blue", "attitude": "tab:green", "dob": "tab:purple",
                     "dob_attitude": "tab:orange"}


def _lost_curve(ax, d, controller: str, label: str, style: str = "-", band: float = 0.2) -> None:
    """One lost-fraction curve of margin.csv rows d against the error size (%), its 95 % Wilson band shaded."""
    d = d.sort_values("error")
    x = 100.0 * d["error"].to_numpy()
    color = CONTROLLER_COLORS.get(controller)
    ax.fill_between(x, d["lost_ci95_low"], d["lost_ci95_high"], color=color, alpha=band)
    ax.plot(x, d["lost_fraction"], "o" + style, ms=3, lw=1.2, color=color, label=label)


def _lost_axis(ax, title: str, xlabel: str) -> None:
    """A margin panel's axes: symlog error size from 0 %, lost fraction 0 to 1."""
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(xlabel)
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)


def margin(df, title: str, path: str) -> None:
    """Margin study: lost fraction against the error size, one panel per group, one line per
    controller, the 95 % Wilson interval as a band (margin.csv columns)."""
    groups = list(dict.fromkeys(df["group"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.2), sharey=True, squeeze=False)
    for ax, g in zip(axes[0], groups):
        for c in dict.fromkeys(df["controller"]):
            _lost_curve(ax, df[(df["group"] == g) & (df["controller"] == c)], c, c)
        _lost_axis(ax, g, "relative error bound (%)")
    axes[0, 0].set_ylabel("lost fraction")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(textwrap.fill(title, int(13 * 3.2 * len(groups))), fontsize=10)  # about 13 characters an inch
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def margin_runs(df, path: str) -> None:
    """Margin runs side by side (``experiments/margin_table.py``'s columns): lost fraction against the error
    size, one panel per vehicle, one line per (controller, time scale, actuators) with its 95 % Wilson band;
    colour by controller, the line style telling apart the settings of one controller."""
    vehicles = list(dict.fromkeys(df["vehicle"]))
    fig, axes = plt.subplots(1, len(vehicles), figsize=(4.6 * len(vehicles), 3.6), sharey=True, squeeze=False)
    for ax, v in zip(axes[0], vehicles):
        dv = df[df["vehicle"] == v]
        seen = {}
        for (c, ts, act), d in dv.groupby(["controller", "time_scale", "actuators"], sort=False):
            style = ("-", "--", ":", "-.")[seen.get(c, 0) % 4]
            seen[c] = seen.get(c, 0) + 1
            _lost_curve(ax, d, c, f"{c}, time scale {ts:.3g}, {act.removeprefix('thrusters, ')}", style, band=0.12)
        _lost_axis(ax, v, "hydrodynamic error bound (%)")
        ax.legend(fontsize=6)
    axes[0, 0].set_ylabel("lost fraction")
    fig.suptitle("seeds lost on real hardware (thrusters, sensors, EKF, rigid body held)", fontsize=10)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def fault_margin(df, path: str) -> None:
    """Thruster-fault study: lost fraction per failed thruster (-1: none), one panel per (vehicle, controller),
    one line per (allocation, awareness), the 95 % Wilson interval as error bars; the largest error size of the
    design (fault_margin.csv columns)."""
    e = df["error"].max()
    d0 = df[df["error"] == e]
    panels = list(dict.fromkeys(zip(d0["vehicle"], d0["controller"])))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2), sharey=True, squeeze=False)
    for ax, (v, c) in zip(axes[0], panels):
        dp = d0[(d0["vehicle"] == v) & (d0["controller"] == c)]
        none = dp[dp["failed_thruster"] < 0]
        for j, ((a, aw), d) in enumerate(dp[dp["failed_thruster"] >= 0].groupby(["allocation", "fault_aware"])):
            d = pd.concat([none[none["allocation"] == a], d]).sort_values("failed_thruster")
            x = d["failed_thruster"].to_numpy() + 0.08 * (j - 1.5)
            y = d["lost_fraction"].to_numpy()
            err = [y - d["lost_ci95_low"].to_numpy(), d["lost_ci95_high"].to_numpy() - y]
            ax.errorbar(x, y, yerr=err, fmt="o-", ms=3, lw=1, capsize=2, label=f"{a}, {'aware' if aw else 'unaware'}")
        ax.set_title(f"{v}, {c}, error +-{100 * e:g} %", fontsize=9)
        ax.set_xlabel("failed thruster (-1: none)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("lost fraction")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def sensing_consistency(df, path: str) -> None:
    """Sensing study: lost fraction (95 % Wilson interval as error bars), median per-seed mean cross-track error
    and mean NEES (its degrees of freedom dashed) against the sensing level, one column per (vehicle, actuators),
    one line per controller (consistency.csv columns and lost_ci95_low/high)."""
    levels = list(dict.fromkeys(df["sensing"]))
    panels = list(dict.fromkeys(zip(df["vehicle"], df["actuators"])))
    fig, axes = plt.subplots(3, len(panels), figsize=(3.6 * len(panels), 7.4), sharex=True, squeeze=False)
    for j, (v, a) in enumerate(panels):
        dp = df[(df["vehicle"] == v) & (df["actuators"] == a)]
        for k, (c, d) in enumerate(dp.groupby("controller", sort=False)):
            x = np.array([levels.index(s) for s in d["sensing"]]) + 0.06 * (k - 1)
            y = d["lost_fraction"].to_numpy(dtype=float)
            err = [y - d["lost_ci95_low"].to_numpy(dtype=float), d["lost_ci95_high"].to_numpy(dtype=float) - y]
            color = CONTROLLER_COLORS.get(c, "k")
            axes[0, j].errorbar(x, y, yerr=err, fmt="o-", ms=3, lw=1, capsize=2, color=color, label=c)
            axes[1, j].plot(x, d["cte_mean_median_m"].to_numpy(dtype=float), "o-", ms=3, lw=1, color=color)
            axes[2, j].plot(x, d["nees_mean"].to_numpy(dtype=float), "o-", ms=3, lw=1, color=color)
        dims = dp["state_dim"].dropna()
        if len(dims):
            axes[2, j].axhline(float(dims.iloc[0]), color="0.4", ls="--", lw=0.8, label="state dim")
            axes[2, j].legend(fontsize=7)
        axes[0, j].set_title(f"{v}, {a} actuators", fontsize=9)
        axes[0, j].set_ylim(-0.03, 1.03)
        axes[2, j].set_yscale("log")
        axes[2, j].set_xticks(range(len(levels)), levels, rotation=20, fontsize=8)
        axes[2, j].set_xlabel("sensing")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("lost fraction")
    axes[1, 0].set_ylabel("median cte mean (m)")
    axes[2, 0].set_ylabel("mean NEES")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def attitude_rates(runs: dict, title: str, path: str, residual: dict | None = None) -> None:
    """One column per controller: cross-track error, roll/pitch/yaw, angular rates (with the pi/18
    limit of eq. 31), the MPC's angular increments u(k) (eq. 50) and, if given, ``residual[name]``
    (steps, 3): the moment error of the inversion's N(s, v) (eq. 59) at the measured state."""
    names = list(runs)
    rows = 4 if residual is None else 5
    fig, axes = plt.subplots(rows, len(names), figsize=(4.2 * len(names), 2.2 * rows + 0.6), sharex=True,
                             squeeze=False)
    labels = ("x", "y", "z")
    for j, name in enumerate(names):
        tr = runs[name]
        t = tr["t"] if isinstance(tr, dict) else tr.t
        get = (lambda f: tr[f]) if isinstance(tr, dict) else (lambda f: getattr(tr, f))
        ax = axes[0, j]
        ax.plot(t, get("cte"), color=CONTROLLER_COLORS.get(name, "k"))
        ax.set_title(name)
        ax.set_ylabel("cross-track error (m)")
        for i, lab in enumerate(("roll", "pitch", "yaw")):
            axes[1, j].plot(t, get("s")[:, 3 + i], label=lab)
            axes[2, j].plot(t, get("v")[:, 3 + i], label=f"w{labels[i]}")
            axes[3, j].plot(t, get("u")[:, 3 + i], label=f"u w{labels[i]}")
        axes[1, j].set_ylabel("attitude (rad)")
        axes[2, j].set_ylabel("angular rate (rad/s)")
        for lim in (np.pi / 18, -np.pi / 18):
            axes[2, j].axhline(lim, color="k", ls=":", lw=0.8)
        axes[3, j].set_ylabel("MPC increment u (rad/s)")
        if residual is not None:
            for i, lab in enumerate(("K", "M", "N")):
                axes[4, j].plot(t, residual[name][:, i], label=f"{lab}: N_nom - N_plant")
            axes[4, j].set_ylabel("inversion moment error (N m)")
        axes[rows - 1, j].set_xlabel("t (s)")
        for i in range(rows):
            axes[i, j].grid(alpha=0.3)
        for i in range(1, rows):
            axes[i, j].legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)


def benchmark(df, path: str) -> None:
    """experiments/benchmark.py: seeds/s against the number of seeds ("auvjax" rows, the loop as a
    dotted level per plant) and against the batch size ("auvjax_batch_sweep" rows), log-log."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    styles = {"float64": "o-", "float32": "s--"}
    colors = {"kinematic": "tab:blue", "dynamic": "tab:red"}
    for (method, ax, x) in (("auvjax", axes[0], "seeds"), ("auvjax_batch_sweep", axes[1], "batch_size")):
        d = df[df["method"] == method]
        for (plant, dt), g in d.groupby(["plant", "dtype"], sort=False):
            g = g.sort_values(x)
            ax.plot(g[x], g["seeds_per_s"], styles.get(dt, "o-"), color=colors.get(plant), ms=4,
                    label=f"auvjax {plant} {dt}")
        for _, r in df[df["method"] == "loop"].iterrows():
            ax.axhline(r["seeds_per_s"], color=colors.get(r["plant"]), ls=":", lw=1.2,
                       label=f"loop {r['plant']} (NumPy + ProxSuite)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("seeds" if x == "seeds" else "batch size (seeds per compiled call)")
        ax.set_ylabel("seeds / s")
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "not run", transform=ax.transAxes, ha="center", va="center", color="0.5")
    axes[0].set_title("throughput against the number of seeds", fontsize=9)
    axes[1].set_title("throughput against the batch size", fontsize=9)
    fig.tight_layout()
    io.save_figure(fig, path)
    plt.close(fig)
