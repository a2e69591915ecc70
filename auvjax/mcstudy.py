"""The Monte Carlo study around the engine: batches of seeds through the run store, their check, its tables.

``run_study`` runs the seeds of a study through ``montecarlo.run_batch_sharded`` in batches
(``study.run_batches``: each loaded from the run store or computed, its QPs checked against ProxSuite,
saved); each batch becomes a ``SeedBatch``, the named record the tables read (``seed_table``,
``summary_table``, ``check_summary``, ``cte_time_table``) and the run store saves. ``check_runs`` and
``check_alloc_runs`` rebuild and check a batch's MPC and allocation QPs (the margin study uses them too).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import check, closedloop, metrics, montecarlo, runstore, study
from auvjax.disturbances import DisturbanceParams
from auvjax.montecarlo import HIST_EDGES, OFFSET_OF, MCConfig, SeedResult, SensingResult, ThrusterResult

CHECK_RUNS = 4  # runs whose QPs are rebuilt and checked together (1,760 dense QPs on the raster)


def check_runs(sim: closedloop.SimConfig, res: SeedResult, idx) -> np.ndarray:
    """Every QP of the runs ``idx`` of a batch's results against ProxSuite: the QPs of up to
    ``CHECK_RUNS`` runs at a time rebuilt from their recorded poses and MPC states in one JAX
    call, then ``check.check_many``. Small pieces bound the memory the dense QPs take; a whole
    batch at once would hold all of them (docs/performance.md). Returns err_inf, (len(idx), steps)."""
    idx = np.asarray(idx, dtype=np.int64)
    steps = np.asarray(res.qp_x).shape[1]
    errs = [np.zeros((0, steps))]
    for lo in range(0, idx.size, CHECK_RUNS):
        part = idx[lo:lo + CHECK_RUNS]
        qp_x = np.asarray(res.qp_x)[part]
        box = None
        if res.thrusters is not None and sim.actuators.thrust_aware:
            box = (np.asarray(res.thrusters.u_lo)[part], np.asarray(res.thrusters.u_hi)[part])
        q = closedloop.qp_data_from_states(sim, np.asarray(res.s)[part], np.asarray(res.v)[part], box)
        out = check.check_many(q, qp_x.reshape(part.size * steps, -1),
                               np.asarray(res.qp_relaxed)[part].reshape(-1), penalty=sim.qp.penalty)
        errs.append(out["err_inf"].reshape(part.size, steps))
    return np.concatenate(errs)


def check_alloc_runs(sim: closedloop.SimConfig, res: SeedResult, idx) -> np.ndarray:
    """Every allocation QP of the runs ``idx`` (``allocation.qp_of``, rebuilt from the recorded wrench rows
    and column gains) against ProxSuite; the "pinv" method has none (zeros). Returns err_inf,
    (len(idx), steps, samples)."""
    from auvjax import allocation

    idx = np.asarray(idx, dtype=np.int64)
    rec = res.thrusters.alloc
    steps, samples = np.asarray(rec.x).shape[1:3]
    if sim.actuators.allocation != "qp" or idx.size == 0:
        return np.zeros((idx.size, steps, samples))
    alloc = sim.actuators.allocator
    tau = np.asarray(rec.tau)[idx].reshape(-1, alloc.m)
    gain = np.asarray(rec.gain)[idx].reshape(-1, alloc.layout.n)
    q = _alloc_qps_jit(alloc, jnp.asarray(tau), jnp.asarray(gain))
    x = np.asarray(rec.x)[idx].reshape(tau.shape[0], -1)
    out = check.check_many(q, x, np.asarray(rec.relaxed)[idx].reshape(-1), penalty=allocation.PENALTY)
    return out["err_inf"].reshape(idx.size, steps, samples)


def _alloc_qps(alloc, tau, gain):
    from auvjax import allocation

    return jax.vmap(lambda t, g: allocation.qp_of(alloc, t, g))(tau, gain)


_alloc_qps_jit = jax.jit(_alloc_qps, static_argnums=0)


def hist_quantiles(counts: np.ndarray, qs) -> np.ndarray:
    """Per-step quantiles (upper bin edges) from per-step histograms counts (steps, bins)."""
    cum = np.cumsum(counts, axis=1)
    tot = cum[:, -1:]
    out = []
    for q in qs:
        idx = np.argmax(cum >= np.maximum(q * tot, 1e-12), axis=1)
        out.append(HIST_EDGES[np.minimum(idx + 1, HIST_EDGES.size - 1)])
    return np.stack(out, axis=1)


# SeedResult fields that are per-step series: reduced (cte_bins) or checked (the rest), not kept in a batch
SERIES = ("cte_bins", "s", "v", "qp_x", "qp_relaxed")
THRUSTER_SERIES = ("u_lo", "u_hi", "alloc")
THRUSTER_METRICS = ("shortfall_max", "saturated_fraction", "cmd_jitter", "alloc_check_max_err")
SENSING_METRICS = tuple(SensingResult._fields)
CHECK_DIGITS = 12  # ProxSuite check errors are kept to 1e-12 (the reference is solved to eps_abs 1e-12)
SUMMARY_METRICS = ("cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m", "qp_residual_max",
                   "qp_check_max_err", "state_limit_relaxed_steps", "qp_not_converged_steps")
# per_seed.csv's column of each SeedResult field it shows (the margin study's per_seed.csv uses the same names)
COLUMN_OF = {"cte_mean": "cte_mean_m", "cte_max": "cte_max_m", "cte_min": "cte_min_m", "cte_rms": "cte_rms_m",
             "cte_final": "cte_final_m", "qp_residual_max": "qp_residual_max", "time_to_loss": "time_to_loss_s",
             "relaxed_steps": "state_limit_relaxed_steps", "not_converged_steps": "qp_not_converged_steps"}
CTE_FIELDS = ("cte_mean", "cte_max", "cte_min", "cte_rms", "cte_final", "qp_residual_max")  # empty when diverged


class SeedBatch(NamedTuple):
    """One batch of a Monte Carlo study as its tables need it (rows: the batch's real seeds, in order)."""

    seed: np.ndarray  # (n,) int64
    result: SeedResult  # the per-seed fields [:n]; the series (``SERIES``, ``THRUSTER_SERIES``) None
    hist: np.ndarray  # (steps, bins) per-step histogram of the cross-track error of the seeds that did not diverge
    check_seed: np.ndarray  # the seeds whose QPs ProxSuite checked
    check_err: np.ndarray  # (checked, steps) err_inf of every MPC QP, to ``CHECK_DIGITS``
    alloc_check_err: np.ndarray | None = None  # thrusters on: (checked, steps, samples) of the allocation QPs


# the nested records of a saved SeedBatch (``runstore.unflatten``)
_NESTED = {"result": SeedResult, "result.thrusters": ThrusterResult, "result.sensing": SensingResult}


def load_batch(arrays: dict) -> SeedBatch:
    """A ``SeedBatch`` from its run-store arrays (``runstore.flatten``)."""
    return runstore.unflatten(SeedBatch, arrays, _NESTED)


def _per_seed(rec, n: int, series=()):
    return rec._replace(**{f: None if f in series or getattr(rec, f) is None else np.asarray(getattr(rec, f))[:n]
                           for f in rec._fields})


def seed_batch(res: SeedResult, seeds, n: int, steps: int, n_bins: int) -> SeedBatch:
    """What the tables need from one computed batch (rows [:n] are real seeds): every per-seed
    field of ``SeedResult``, the seeds, and the per-step histogram of the seeds that did not diverge."""
    r = _per_seed(res._replace(thrusters=None, sensing=None), n, SERIES)
    alloc_err = None
    if res.sensing is not None:
        r = r._replace(sensing=_per_seed(res.sensing, n))
    if res.thrusters is not None:
        r = r._replace(thrusters=_per_seed(res.thrusters, n, THRUSTER_SERIES))
        alloc_err = np.zeros((0, steps, np.asarray(res.thrusters.alloc.x).shape[2]))
    hist = np.zeros((steps, n_bins), dtype=np.int64)
    for i in range(n):
        if not r.diverged[i]:
            np.add.at(hist, (np.arange(steps), res.cte_bins[i]), 1)
    return SeedBatch(np.asarray(seeds[:n], dtype=np.int64), r, hist, np.zeros(0, dtype=np.int64),
                     np.zeros((0, steps)), alloc_err)


class Study(NamedTuple):
    """A Monte Carlo study's batches and how they were obtained (``run_study``)."""

    batches: list  # the ``SeedBatch`` of every batch, in seed order (with the ProxSuite check)
    first_batch_s: float | None  # wall time of the first batch computed here, compile included
    n_loaded: int  # batches loaded from an earlier run instead of computed
    paths_s: np.ndarray | None  # (k_paths, steps + 1, 6) poses of the first seeds, when computed here
    check_s: float = 0.0  # seconds inside the ProxSuite check of the batches computed here, summed over its threads
    batch_size: int = 0  # seeds per compiled call (``study_batch_size``): the shape of the study's program


def study_batch_size(n_seeds: int, batch_size: int, vector_width: int, n_devices: int) -> int:
    """Seeds per compiled call: ``batch_size``, but no more than the run needs, rounded up to a
    multiple of the devices x the vector width (one shape, one compile)."""
    size = min(batch_size, -(-n_seeds // vector_width) * vector_width)
    unit = n_devices * vector_width
    return -(-size // unit) * unit


def run_study(cfg: MCConfig, dist: DisturbanceParams, base_key, seed_start: int, n_seeds: int, batch_size: int,
              n_check: int, store, *, saved=(), k_paths: int = 3, process_id: int = 0, num_processes: int = 1,
              progress=None, fractions=None) -> Study:
    """Seeds ``seed_start`` .. ``seed_start + n_seeds - 1`` through ``run_batch_sharded`` in batches,
    each loaded from ``store`` (keys in ``saved``) or computed, the QPs of its first ``n_check`` seeds
    (diverged ones excepted) checked against ProxSuite (``check_runs``), and saved
    (``study.run_batches``).

    Args:
        cfg, dist, base_key: the engine's settings, disturbance model and base key.
        seed_start, n_seeds: the seeds of this run (a chunk of a larger study gives its rows unchanged).
        batch_size: requested seeds per call (``study_batch_size`` shapes it).
        n_check: the first n_check seeds of the run are checked by ProxSuite.
        store, saved: the run store and the keys (first seeds) it holds from an interrupted run.
        k_paths: poses of this many first seeds are kept for the 3-D figure.
        process_id, num_processes: with ``jax.distributed``, each process runs every
            num_processes-th batch; the batches are then gathered on every process.
        progress: called with each batch's number of real seeds.
        fractions: ``montecarlo.error_sizes(cfg.param_error)`` to run the batches with the error sizes traced
            (the same rows; ``nominal_run`` then needs no compile of its own), or None.

    Returns:
        ``Study``.
    """
    n_bins = HIST_EDGES.size - 1
    steps = cfg.sim.steps
    size = study_batch_size(n_seeds, batch_size, cfg.vector_width, len(jax.local_devices()))
    share = [study.Batch(int(seeds[0]), seeds, n)
             for i, (seeds, n) in enumerate(montecarlo.batches(seed_start, n_seeds, size))
             if i % num_processes == process_id]
    first, paths, checked = [], [], []

    def compute(bt):
        tb = time.time()
        res = jax.tree.map(np.asarray, montecarlo.run_batch_sharded(cfg, dist, base_key, jnp.asarray(bt.seeds),
                                                                            fractions=fractions))
        first.append(time.time() - tb)
        b = seed_batch(res, bt.seeds, bt.n, steps, n_bins)
        if bt.key == seed_start and bt.n >= k_paths:
            paths.append(res.s[:k_paths].copy())
        idx = [i for i in range(bt.n) if bt.seeds[i] - seed_start < n_check and not b.result.diverged[i]]

        def check_batch():
            tc = time.time()
            err = check_runs(cfg.sim, res, idx)
            # to 1e-12, the reference's own accuracy (eps_abs): ProxSuite's last bits depend on its
            # memory layout, which differs between processes; a resumed run must give the same tables
            alloc = None if res.thrusters is None else np.round(check_alloc_runs(cfg.sim, res, idx), CHECK_DIGITS)
            checked.append(time.time() - tc)
            return b._replace(check_seed=b.seed[np.asarray(idx, dtype=np.int64)],
                              check_err=np.round(err, CHECK_DIGITS), alloc_check_err=alloc)

        return b, (check_batch if idx else None)

    def valid(b, bt):  # older files lack the loss fields
        return (b.hist is not None and b.hist.shape == (steps, n_bins) and b.result is not None
                and b.result.lost is not None)

    done, n_loaded = study.run_batches(share, compute, store, saved, progress=progress, valid=valid,
                                       decode=load_batch)
    if num_processes > 1:
        done = {lo: load_batch(b) for lo, b in runstore.gather(
            {lo: runstore.flatten(b) for lo, b in done.items()}).items()}  # every process's batches, on every process
    return Study([done[lo] for lo in sorted(done)], first[0] if first else None, n_loaded, paths[0] if paths else None,
                 float(sum(checked)), size)


def nominal_run(cfg: MCConfig, base_key, size: int, fractions=None):
    """The nominal vehicle without disturbance through a study's own batch program (``run_study`` with these
    ``size`` and ``fractions``, so nothing new to compile): every lane runs it (error sizes 0, the disturbance
    zero), lane 0 is kept. Returns (t, s, pd, cte) over the steps (pd: the reference), or None with sensing on,
    whose batches record the filter's estimate, not the pose."""
    if cfg.sim.sensed:
        return None
    zero = None if fractions is None else jnp.zeros_like(fractions)
    seeds, _ = next(montecarlo.batches(0, 1, size))  # the study's batch shape and dtype
    res = montecarlo.run_batch_sharded(cfg, DisturbanceParams(), base_key, jnp.asarray(seeds), fractions=zero)
    s = np.asarray(res.s[0])
    t = np.arange(s.shape[0]) * cfg.sim.mpc.T
    pd = jax.vmap(cfg.sim.trajectory)(jnp.asarray(t))
    return t, s, np.asarray(pd), np.asarray(metrics.cross_track_error(jnp.asarray(s[:, :3]), pd))


def seed_table(batches, names):
    """per_seed.csv: one row per seed; a diverged seed keeps its inputs and QP counts, its metrics stay empty."""
    import pandas as pd

    nan = float("nan")
    rows = []
    for b in batches:
        r = b.result
        err_max = {int(s): float(e.max()) for s, e in zip(b.check_seed, b.check_err)}
        for i, seed in enumerate(b.seed.tolist()):
            div = bool(r.diverged[i])
            row = {"seed": seed}
            row.update({(f"{nm}_m" if nm in OFFSET_OF else f"scale_{nm}"): float(r.scales[i, j])
                        for j, nm in enumerate(names)})
            for f in CTE_FIELDS:
                row[COLUMN_OF[f]] = nan if div else float(getattr(r, f)[i])
            row["qp_check_max_err"] = err_max.get(seed, nan)
            row["state_limit_relaxed_steps"] = int(r.relaxed_steps[i])
            row["qp_not_converged_steps"] = int(r.not_converged_steps[i])
            row["diverged"] = div
            row["lost"] = bool(r.lost[i])
            row["time_to_loss_s"] = float(r.time_to_loss[i])  # NaN (empty) when never lost
            if r.thrusters is not None:
                row.update(_thruster_row(b, i, seed))
            if r.sensing is not None:
                row.update(_sensing_row(r.sensing, i))
            rows.append(row)
    return pd.DataFrame(rows)


def _thruster_row(b: SeedBatch, i, seed) -> dict:
    from auvjax.thrusters import AXES

    th = b.result.thrusters
    alloc_err = {int(s): float(e.max()) for s, e in zip(b.check_seed, b.alloc_check_err)}
    ft = float(th.fault_time[i])
    row = {"failed_thruster": int(th.failed_thruster[i]), "fault_time_s": ft if np.isfinite(ft) else float("nan"),
           "shortfall_max": float(th.shortfall_max[i]), "saturated_fraction": float(th.saturated_fraction[i])}
    row.update({f"saturated_fraction_{a}": float(th.axis_saturated_fraction[i, j]) for j, a in enumerate(AXES)})
    row["cmd_jitter"] = float(th.cmd_jitter[i])
    row["alloc_check_max_err"] = alloc_err.get(seed, float("nan"))
    return row


def _sensing_row(sen: SensingResult, i) -> dict:
    from auvjax import sensing

    row = {m: float(getattr(sen, m)[i]) for m in SENSING_METRICS if m not in ("dvl_dropouts", "fix_dropouts")}
    row["nees_dim"] = sensing.NEES_DIM
    row.update({m: int(getattr(sen, m)[i]) for m in ("dvl_dropouts", "fix_dropouts")})
    return row


def summary_table(per_seed):
    """summary.csv: each metric over the seeds that kept the path (lost seeds, diverged ones included,
    are excluded and counted beside every statistic: n_lost, lost_fraction of all seeds); the rows
    'lost' and 'diverged' count them (n = all seeds, mean = the fraction)."""
    import pandas as pd

    ok = per_seed[~per_seed.lost]
    n_lost, n_all = int(per_seed.lost.sum()), len(per_seed)
    metrics_ = SUMMARY_METRICS + tuple(m for m in THRUSTER_METRICS + SENSING_METRICS if m in per_seed)
    rows = [_describe(m, ok[m].dropna().to_numpy(dtype=float)) for m in metrics_]
    rows.append(_describe("lost", per_seed.lost.to_numpy(dtype=float)))
    rows.append(_describe("diverged", per_seed.diverged.to_numpy(dtype=float)))
    for r in rows:
        r.update(n_lost=n_lost, lost_fraction=n_lost / n_all if n_all else float("nan"))
    cols = ["metric", "n", "mean", "std", "min", "p05", "p50", "p95", "max", "ci95_low", "ci95_high", "n_lost",
            "lost_fraction"]
    return pd.DataFrame(rows, columns=cols)


def _describe(name, x):
    if x.size == 0:
        return {"metric": name, "n": 0}
    lo, hi = metrics.ci95_mean(x)
    return dict(metric=name, n=x.size, mean=x.mean(), std=x.std(ddof=1) if x.size > 1 else float("nan"),
                min=x.min(), p05=np.quantile(x, 0.05), p50=np.quantile(x, 0.5), p95=np.quantile(x, 0.95),
                max=x.max(), ci95_low=lo, ci95_high=hi)


def check_summary(batches, tol: float) -> dict:
    """The ProxSuite check over a study's batches: QPs and seeds checked, max and p99 error, count over ``tol``;
    with thrusters, the allocation QPs' as ``allocation``."""
    out = _err_summary([b.check_err for b in batches], tol)
    out = dict(n_qps_checked=out.pop("n_qps_checked"), n_seeds_checked=int(sum(b.check_seed.size for b in batches)),
               **out)
    if batches and batches[0].alloc_check_err is not None:
        out["allocation"] = _err_summary([b.alloc_check_err for b in batches], tol)
    return out


def _err_summary(parts, tol: float) -> dict:
    errs = np.concatenate([np.zeros(0)] + [e.reshape(-1) for e in parts])
    return dict(n_qps_checked=int(errs.size), tolerance=tol, max_err=float(errs.max()) if errs.size else None,
                p99_err=float(np.quantile(errs, 0.99)) if errs.size else None, n_over_tolerance=int((errs > tol).sum()))


def cte_time_table(batches, T: float):
    """cte_time.csv: the 5/50/95 % quantiles of the cross-track error at each step over the seeds that
    did not diverge (from the per-step histograms)."""
    import pandas as pd

    hist = np.sum([b.hist for b in batches], axis=0)
    q = hist_quantiles(hist, (0.05, 0.5, 0.95))
    return pd.DataFrame({"t_s": np.arange(hist.shape[0]) * T, "cte_p05_m": q[:, 0], "cte_p50_m": q[:, 1],
                         "cte_p95_m": q[:, 2]})
