"""The sensing study: tracking and estimator consistency per vehicle, controller, actuators and sensor noise
level (``experiments/estimation.py``; docs/estimation.md).

Each point is a Monte Carlo study (``mcstudy.run_study``) of ``n_seeds`` seeds on the nominal model:
seed i draws its disturbance, its sensor noise and its filter's initial error from its own key, so the
points share their disturbance draws. Sensing ``perfect`` is today's loop (the controller sees the true
state); ``default``, ``default_x2``, ``default_x4`` (or a [sensors] file) put the shipped sensors, their
noise doubled or quadrupled, and the EKF in the loop (``sensing``).

A row of consistency.csv (``COLUMNS``), from the point's per_seed table (``mcstudy.seed_table``):

- lost_fraction: lost seeds (diverged ones included) over all seeds;
- cte_mean_median_m: median of the per-seed mean cross-track error over the seeds that kept the path;
- est_rmse_pos_median_m, est_rmse_vel_median_mps: medians of the per-seed estimation RMSEs of position and
  linear velocity, over the seeds that did not diverge (a lost seed's filter is part of the picture);
- nees_mean: the mean over those seeds of their mean NEES over the steps, i.e. the average over seeds and
  steps (every seed has the same steps); state_dim: its degrees of freedom (``sensing.NEES_DIM``);
- nees_in_bounds_fraction: the mean over those seeds of the fraction of steps inside the per-step 95 %
  chi-square interval of state_dim.

Perfect sensing has no filter: its estimation columns are empty.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from auvjax import mcstudy, montecarlo, robustness, runstore, sensing, sensors

COLUMNS = ("vehicle", "controller", "actuators", "sensing", "n_seeds", "lost_fraction", "cte_mean_median_m",
           "est_rmse_pos_median_m", "est_rmse_vel_median_mps", "nees_mean", "state_dim", "nees_in_bounds_fraction")
ESTIMATION_COLUMNS = ("est_rmse_pos_median_m", "est_rmse_vel_median_mps", "nees_mean", "state_dim",
                      "nees_in_bounds_fraction")


class Point(NamedTuple):
    vehicle: str
    controller: str
    actuators: str  # ideal or thrusters
    sensing: str  # a ``sensors.NAMED`` name or a [sensors] file


def points(vehicles, controllers, actuators, sensing_levels) -> list[Point]:
    """The design: every combination, in the order vehicle, actuators, controller, sensing."""
    return [Point(v, c, a, s) for v in vehicles for a in actuators for c in controllers for s in sensing_levels]


def configure(cfg: montecarlo.MCConfig, pt: Point, est_noise=None) -> montecarlo.MCConfig:
    """``cfg`` (the vehicle's, with the point's actuators and perfect sensing) with the point's controller
    and sensors, and the filter's process noise ``est_noise`` (None: the default ``estimator.ProcessNoise``)."""
    sens = sensors.load_sensors(pt.sensing)
    sim = dataclasses.replace(cfg.sim, controller=pt.controller, sensing=None if sens.perfect else sens)
    if est_noise is not None:
        sim = dataclasses.replace(sim, est_noise=est_noise)
    return dataclasses.replace(cfg, sim=sim)


def point_row(pt: Point, per_seed) -> dict:
    """One consistency.csv row from a point's per_seed table (see the module docstring)."""
    nan = float("nan")
    lost = per_seed.lost.to_numpy(dtype=bool)
    kept = per_seed[~lost]
    row = dict(pt._asdict(), n_seeds=lost.size, lost_fraction=float(lost.mean()),
               cte_mean_median_m=float(np.median(kept.cte_mean_m)) if len(kept) else nan,
               **{c: nan for c in ESTIMATION_COLUMNS})
    if "nees_mean" in per_seed:
        ok = per_seed[~per_seed.diverged.to_numpy(dtype=bool)]
        if len(ok):
            row.update(est_rmse_pos_median_m=float(np.median(ok.est_rmse_pos_m)),
                       est_rmse_vel_median_mps=float(np.median(ok.est_rmse_vel_mps)),
                       nees_mean=float(np.mean(ok.nees_mean)), state_dim=sensing.NEES_DIM,
                       nees_in_bounds_fraction=float(np.mean(ok.nees_in_bounds_fraction)))
    return row


def table(rows):
    """consistency.csv from the rows: ``COLUMNS`` in order, state_dim an integer column (empty for perfect)."""
    import pandas as pd

    df = pd.DataFrame(rows, columns=list(COLUMNS))
    df["state_dim"] = df["state_dim"].astype("Int64")
    return df


def with_intervals(consistency):
    """consistency.csv with the 95 % Wilson interval of each lost fraction (lost_ci95_low, lost_ci95_high),
    for the figure."""
    df = consistency.copy()
    ci = [robustness.wilson_interval(int(round(f * n)), int(n)) for f, n in zip(df.lost_fraction, df.n_seeds)]
    df["lost_ci95_low"], df["lost_ci95_high"] = [c[0] for c in ci], [c[1] for c in ci]
    return df


def run_point(cfg: montecarlo.MCConfig, pt: Point, dist, key, n_seeds: int, batch_size: int, n_check: int,
              est_noise=None):
    """(row, per_seed table, ProxSuite check summary, first batch's wall time) of one point."""
    c = configure(cfg, pt, est_noise)
    st = mcstudy.run_study(c, dist, key, 0, n_seeds, batch_size, n_check, runstore.NoStore())
    per_seed = mcstudy.seed_table(st.batches, [n for n, _ in c.param_error])
    check = mcstudy.check_summary(st.batches, 1e-6)
    for name, value in reversed(pt._asdict().items()):
        per_seed.insert(0, name, value)
    return point_row(pt, per_seed), per_seed, check, st.first_batch_s
