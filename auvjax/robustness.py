"""Margin study helpers: model-error grids over coefficient groups, and the lost fraction with its interval.

A margin point is (controller, group, error e): every coefficient of the group gets the plant
scale factor 1 + e U, U ~ U(-1, 1) drawn per seed and coefficient (``montecarlo.draw_scales``),
the others stay at Table 1, or at a held error (``held``, e.g. the rigid body at measurement
accuracy, ``params.RIGID_BODY``). All points of one controller run through one compiled
``montecarlo.run_batch``: the perturbed names are always all of ``params.PERTURBABLE`` (and the
centre offsets where the design has them) and the group and size enter only as the traced
``fractions`` vector (e on the group, the held sizes, 0 elsewhere, so the other coefficients are
multiplied by exactly 1). Seed i draws the same U at every point.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from auvjax import params

GROUPS = ("all", "added_mass", "linear_damping", "quadratic_damping", "restoring")
ERRORS = (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
Z95 = 1.959963984540054  # standard normal 97.5 % quantile
PARAM_ERROR = tuple((name, 0.0) for name in params.PERTURBABLE)  # names only; sizes come as fractions
# the names of a design that holds or sweeps centre offsets (``param_error``): a design without them
# keeps PARAM_ERROR, and so every draw it made before offsets existed
PARAM_ERROR_OFFSETS = tuple((name, 0.0) for name in params.ERROR_NAMES)


def param_error(groups, held=()) -> tuple:
    """The names every point of a design perturbs: ``PARAM_ERROR``, or ``PARAM_ERROR_OFFSETS`` where a
    group or a held error (``params.parse_param_error``'s items) has a centre offset."""
    names = {n for g in groups for n in params.GROUPS[g]} | {n for n, _ in held}
    return PARAM_ERROR_OFFSETS if names & set(params.OFFSETS) else PARAM_ERROR


def fractions(group: str, error: float, held=(), names=PARAM_ERROR) -> np.ndarray:
    """The error sizes of a margin point, one per name of ``names`` (a ``param_error``): ``error`` on the
    group's coefficients, each held item's size (``params.parse_param_error``'s items, e.g. of
    ``params.RIGID_BODY``) on its own, 0 elsewhere; where both name a coefficient, the larger size (a
    held error is a floor: error 0 is then the same held-only plant for every group)."""
    if group not in params.GROUPS:
        raise ValueError(f"group must be one of {sorted(params.GROUPS)}, got {group!r}")
    if not 0.0 <= error < 1.0:
        raise ValueError(f"error must be in [0, 1), got {error!r}")
    members, sizes = set(params.GROUPS[group]), dict(held)
    missing = (members | set(sizes)) - {n for n, _ in names}
    if missing:
        raise ValueError(f"names {sorted(missing)} are not perturbed by this design (robustness.param_error)")
    return np.array([max(error if name in members else 0.0, sizes.get(name, 0.0)) for name, _ in names])


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (95 % for the default z).

    centre (k + z^2/2) / (n + z^2), half-width z sqrt(k (n - k) / n + z^2 / 4) / (n + z^2); it stays
    inside [0, 1] and keeps its coverage near 0 and 1, where the margin curves live.
    """
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k!r}, n={n!r}")
    z2 = z * z
    centre = (k + 0.5 * z2) / (n + z2)
    half = z * math.sqrt(k * (n - k) / n + 0.25 * z2) / (n + z2)
    return max(0.0, centre - half), min(1.0, centre + half)


def margin_row(controller: str, group: str, error: float, lost, time_to_loss, cte_mean) -> dict:
    """One margin.csv row from a point's per-seed arrays: the lost fraction with its Wilson
    interval, the median time to loss over the lost seeds and the median per-seed mean
    cross-track error over the seeds that kept the path (NaN where there are none)."""
    lost = np.asarray(lost, dtype=bool)
    n, k = lost.size, int(lost.sum())
    lo, hi = wilson_interval(k, n)
    ttl = np.asarray(time_to_loss, dtype=float)[lost]
    kept = np.asarray(cte_mean, dtype=float)[~lost]
    return dict(controller=controller, group=group, error=float(error), n_seeds=n, lost_fraction=k / n,
                lost_ci95_low=lo, lost_ci95_high=hi,
                time_to_loss_median_s=float(np.median(ttl)) if ttl.size else float("nan"),
                cte_mean_median_m=float(np.median(kept)) if kept.size else float("nan"))


MARGIN_COLUMNS = ("controller", "group", "error", "n_seeds", "lost_fraction", "lost_ci95_low", "lost_ci95_high",
                  "time_to_loss_median_s", "cte_mean_median_m")


class MarginBatch(NamedTuple):
    """One batch of a margin point: the seeds' statistics (``PER_SEED``) and the ProxSuite check errors."""

    seed: np.ndarray
    lost: np.ndarray
    time_to_loss: np.ndarray
    cte_mean: np.ndarray
    cte_max: np.ndarray
    relaxed_steps: np.ndarray
    not_converged_steps: np.ndarray
    diverged: np.ndarray
    check_err: np.ndarray  # err_inf of every MPC QP of the checked seeds, flat
    alloc_check_err: np.ndarray  # the allocation QPs' (thrusters with allocation "qp"), flat


PER_SEED = MarginBatch._fields[:-2]  # the per-seed statistics: seed, then SeedResult fields of the same name


SEED_COLUMNS = ("controller", "group", "error", "seed", "lost", "time_to_loss_s", "cte_mean_m", "cte_max_m",
                "state_limit_relaxed_steps", "qp_not_converged_steps", "diverged")


class Margin(NamedTuple):
    """A margin study's tables (``run_margin``)."""

    margin: object  # margin.csv (pandas DataFrame, MARGIN_COLUMNS)
    per_seed: object  # per_seed.csv (SEED_COLUMNS)
    qp_check: object  # qp_check.csv: one row per (controller, group, error)
    timing: dict  # controller -> first_batch_s_incl_compile, seconds_per_seed, seeds_timed
    n_runs: int  # closed-loop runs (error 0 once per controller)


def run_margin(configs: dict, groups, errors, dist, base_key, n_seeds: int, batch_size: int, n_check: int, *,
               tol: float, store, saved=(), progress=None, held=()) -> Margin:
    """Every (controller, group, error) point of the margin study through the Monte Carlo engine.

    Args:
        configs: controller name -> its ``montecarlo.MCConfig`` (param_error ``param_error(groups, held)``).
        groups, errors: the coefficient groups and error sizes (error 0 is one run per controller).
        held: errors held at every point, the nominal one included (``params.parse_param_error``'s
            items, e.g. of ``params.RIGID_BODY``); none by default.
        dist, base_key: the disturbance model and base key; seed i draws the same U at every point.
        n_seeds, batch_size: seeds per point, seeds per compiled call.
        n_check: the QPs of seeds 0 .. n_check - 1 that kept the path are checked against ProxSuite.
        tol: the check's tolerance (qp_check.csv counts the QPs above it).
        store, saved: the run store and the batch keys it holds from an interrupted run of the same options.
        progress: called with each batch's number of real seeds.

    Returns:
        ``Margin``.
    """
    import jax
    import jax.numpy as jnp
    import pandas as pd

    from auvjax import mcstudy, montecarlo, runstore, study

    names = param_error(groups, held)
    if any(cfg.param_error != names for cfg in configs.values()):
        raise ValueError("run_margin: each configuration's param_error must be robustness.param_error(groups, held)")
    points = {}  # unique runs per controller: error 0 is the same nominal plant for every group
    for g in groups:
        for e in errors:
            points.setdefault(tuple(fractions(g, e, held, names)), []).append((g, e))
    seed_batches = list(montecarlo.batches(0, n_seeds, min(batch_size, n_seeds)))
    margin, per_seed, checks, timing = [], [], [], {}
    key = 0  # global batch index: the RunStore key
    for c, cfg in configs.items():
        plan, frac_of = [], {}
        for frac in points:
            for seeds, n in seed_batches:
                plan.append(study.Batch(key, seeds, n))
                frac_of[key], key = frac, key + 1
        walls = []

        def compute(bt, cfg=cfg, frac_of=frac_of, walls=walls):
            tb = time.time()
            fr = jnp.asarray(np.asarray(frac_of[bt.key]), dtype=cfg.sim.dtype)
            n_dev = montecarlo.devices_for(len(bt.seeds), cfg.vector_width)
            res = jax.tree.map(np.asarray, montecarlo.run_batch_sharded(cfg, dist, base_key, jnp.asarray(bt.seeds),
                                                                        n_dev, fr))
            walls.append((time.time() - tb, bt.n))
            b = MarginBatch(np.asarray(bt.seeds[:bt.n], dtype=np.int64),
                            *(np.asarray(getattr(res, k))[:bt.n] for k in PER_SEED[1:]), np.zeros(0), np.zeros(0))
            todo = [i for i in range(bt.n) if bt.seeds[i] < n_check and not b.lost[i]]
            if not todo:
                return b, None

            def checks(b=b, res=res, todo=todo):
                b = b._replace(check_err=mcstudy.check_runs(cfg.sim, res, todo).reshape(-1))
                act = cfg.sim.actuators
                if act is not None and act.allocation == "qp":  # the allocation QPs as well ("pinv" has none)
                    b = b._replace(alloc_check_err=mcstudy.check_alloc_runs(cfg.sim, res, todo).reshape(-1))
                return b
            return b, checks

        done, _ = study.run_batches(plan, compute, store, saved, progress=progress,
                                    decode=lambda arrays: runstore.unflatten(MarginBatch, arrays),
                                    valid=lambda b, bt: all(v is not None for v in b))
        for frac, members in points.items():
            parts = [done[bt.key] for bt in plan if frac_of[bt.key] == frac]
            cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in MarginBatch._fields}
            alloc = cat.pop("alloc_check_err")
            errs = np.concatenate([cat.pop("check_err"), alloc])  # the MPC's QPs, then the allocation's
            for g, e in members:
                margin.append(margin_row(c, g, e, cat["lost"], cat["time_to_loss"], cat["cte_mean"]))
                checks.append(dict(controller=c, group=g, error=e, n_qps=errs.size,
                                   max_err=float(errs.max()) if errs.size else float("nan"),
                                   n_over_tolerance=int((errs > tol).sum()), tolerance=tol,
                                   **({"n_alloc_qps": alloc.size} if configs[c].sim.actuators is not None else {})))
                per_seed.append(pd.DataFrame(dict(controller=c, group=g, error=e, **cat)))
        warm = walls[1:]
        timing[c] = dict(first_batch_s_incl_compile=walls[0][0] if walls else None,
                         seconds_per_seed=sum(w for w, _ in warm) / sum(n for _, n in warm) if warm else None,
                         seeds_timed=sum(n for _, n in warm))

    rank = {**{c: i for i, c in enumerate(configs)}, **{g: i for i, g in enumerate(groups)}}
    margin = pd.DataFrame(sorted(margin, key=lambda r: (rank[r["controller"]], rank[r["group"]], r["error"])),
                          columns=list(MARGIN_COLUMNS))
    seeds = pd.concat(per_seed, ignore_index=True).rename(columns=mcstudy.COLUMN_OF)
    return Margin(margin, seeds[list(SEED_COLUMNS)], pd.DataFrame(checks), timing,
                  len(configs) * len(points) * n_seeds)
