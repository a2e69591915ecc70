"""The thruster-fault study: lost fractions per vehicle, controller, allocation, fault awareness, failed
thruster and hydrodynamic-model error (``experiments/thrusters.py``; docs/thrusters.md).

Each point is a Monte Carlo study (``mcstudy.run_study``) of ``n_seeds`` seeds: seed i draws its
disturbance, its plant's errors and its failure time from its own key, so the points share their
disturbance draws. A point's failed thruster fails at a time uniform over the run (``FaultSpec`` kind
"thruster"); "none" runs the healthy vehicle. Model errors: uniform +-e on the hydrodynamic
coefficients (added mass, linear and quadratic damping) and +-2 % on the mass and the buoyancy
(``error_spec``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from auvjax import mcstudy, montecarlo, robustness, runstore
from auvjax.thrusters import FaultSpec

RIGID_BODY_ERROR = 0.02  # +-2 % on m and b: measured to a few percent (docs/thrusters.md)
COLUMNS = ("vehicle", "controller", "allocation", "fault_aware", "failed_thruster", "error", "n_seeds",
           "lost_fraction", "lost_ci95_low", "lost_ci95_high", "cte_mean_median_m", "shortfall_max_median")


def error_spec(error: float) -> str:
    """The --param-error spec of a point: the hydrodynamic coefficients at +-error, m and b at +-2 %."""
    return f"hydrodynamic={error:g},mass={RIGID_BODY_ERROR:g},buoyancy={RIGID_BODY_ERROR:g}"


class Point(NamedTuple):
    vehicle: str
    controller: str
    allocation: str
    fault_aware: bool
    failed_thruster: int  # -1: none
    error: float


def configure(cfg: montecarlo.MCConfig, pt: Point, param_error) -> montecarlo.MCConfig:
    """``cfg`` (the vehicle's, thrusters on) with the point's allocation, fault and model error."""
    act = cfg.sim.actuators
    fault = FaultSpec() if pt.failed_thruster < 0 else FaultSpec(kind="thruster", index=pt.failed_thruster,
                                                                 aware=pt.fault_aware)
    act = dataclasses.replace(act, allocation=pt.allocation, fault=fault)
    sim = dataclasses.replace(cfg.sim, actuators=act, controller=pt.controller)
    return dataclasses.replace(cfg, sim=sim, param_error=param_error)


def point_row(pt: Point, per_seed) -> dict:
    """One fault_margin.csv row from a point's per_seed table (``mcstudy.seed_table``)."""
    lost = per_seed.lost.to_numpy(dtype=bool)
    n, k = lost.size, int(lost.sum())
    lo, hi = robustness.wilson_interval(k, n)
    kept = per_seed[~per_seed.lost]
    return dict(vehicle=pt.vehicle, controller=pt.controller, allocation=pt.allocation, fault_aware=pt.fault_aware,
                failed_thruster=pt.failed_thruster, error=pt.error, n_seeds=n, lost_fraction=k / n,
                lost_ci95_low=lo, lost_ci95_high=hi,
                cte_mean_median_m=float(np.median(kept.cte_mean_m)) if len(kept) else float("nan"),
                shortfall_max_median=float(np.median(per_seed.shortfall_max.dropna()))
                if per_seed.shortfall_max.notna().any() else float("nan"))


def run_point(cfg: montecarlo.MCConfig, pt: Point, dist, key, n_seeds: int, batch_size: int, n_check: int):
    """(row, per_seed table, ProxSuite check summary) of one point."""
    from auvjax.params import parse_param_error

    c = configure(cfg, pt, parse_param_error(error_spec(pt.error)))
    st = mcstudy.run_study(c, dist, key, 0, n_seeds, batch_size, n_check, runstore.NoStore())
    per_seed = mcstudy.seed_table(st.batches, [n for n, _ in c.param_error])
    check = mcstudy.check_summary(st.batches, 1e-6)
    for name, value in reversed(pt._asdict().items()):
        if name not in per_seed:  # failed_thruster is the run's own column (the same thruster)
            per_seed.insert(0, name, value)
    return point_row(pt, per_seed), per_seed, check, st.first_batch_s


def points(vehicles, controllers, allocations, aware, n_thrusters: dict, errors, failed: str = "each"):
    """The design: every combination, "none" once per (vehicle, controller, allocation, error) with
    fault_aware False (there is nothing to learn of), then each thruster failed with each awareness."""
    out = []
    for v in vehicles:
        ids = [-1] + (list(range(n_thrusters[v])) if failed == "each" else [])
        for c in controllers:
            for a in allocations:
                for e in errors:
                    for i in ids:
                        for fa in ([False] if i < 0 else aware):
                            out.append(Point(v, c, a, fa, i, e))
    return out
