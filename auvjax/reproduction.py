"""The paper's Tables 2 and 3, the readings of its state bounds, and where its single runs fall in ours.

Tables 2 and 3 give max, min and mean of the cross-track error "after 5 seconds" of one run per
disturbance. Two things in them are read, not printed (docs/reproduction.md has the evidence):

- the window: ``metrics.T_SKIP`` with samples t >= 5 s (``strict=False``) or t > 5 s;
- the velocity bounds of eq. (31) on the sinusoid (65), which asks for up to 2.5 m/s sideways
  against the printed 2 m/s: ``READINGS`` lift some of them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses

import numpy as np

from auvjax.params import PAPER_MPC, MPCConfig, read_vehicle

DISTURBANCES = ("none", "random", "current", "wave")
# (max, min, mean) in m after 5 s, Tables 2 (raster) and 3 (sinusoid)
PAPER = {
    "raster": {"none": (0.6613, 0.0000, 0.0137), "random": (1.4399, 0.0172, 0.3235),
               "current": (1.5343, 0.1425, 0.2597), "wave": (1.1683, 0.0183, 0.3087)},
    "sinusoid": {"none": (0.3174, 0.0000, 0.0066), "random": (1.0083, 0.0557, 0.3331),
                 "current": (0.5782, 0.2184, 0.2414), "wave": (1.1629, 0.0286, 0.2804)},
}
METRICS = ("max", "min", "mean")
# Readings of the state bounds X_max, X_min (eq. 31, Section 4): the indices of the extended state
# [s; v] whose bounds are lifted to +-inf, so that their rows leave the QP (``mpc.constraint_rows``;
# a large finite bound instead keeps rows that cost float32 accuracy: docs/reproduction.md).
READINGS = {  # the best fit to Table 3 first: reproduce_paper.py's default
    "linear": (6, 7, 8),  # the three linear-velocity bounds lifted, the rate bounds kept (the default)
    "printed": (),  # Section 4 as printed: |v_lin| <= 2 m/s, |w| <= pi/18 rad/s
    "all": (6, 7, 8, 9, 10, 11),  # all six velocity bounds lifted
}
LIFTED = float("inf")


def mpc_config(reading: str, base: MPCConfig = PAPER_MPC) -> MPCConfig:
    """Section 4's settings under a reading of the velocity bounds (``READINGS``)."""
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {tuple(READINGS)}, got {reading!r}")
    X_max, X_min = list(base.X_max), list(base.X_min)
    for i in READINGS[reading]:
        X_max[i], X_min[i] = LIFTED, -LIFTED
    return dataclasses.replace(base, X_max=tuple(X_max), X_min=tuple(X_min))


def percentile_of(sample, value) -> float:
    """Mid-rank percentile (0-100) of ``value`` within ``sample``: 100 (#below + #equal / 2) / n."""
    x = np.asarray(sample, dtype=float)
    if x.size == 0:
        raise ValueError("empty sample")
    return float(100.0 * (np.sum(x < value) + 0.5 * np.sum(x == value)) / x.size)


def run_table(traj: str, plant: str, reading: str, dtype: str, seed: int, steps=None, controller: str = "paper",
              vehicle: str = "falcon"):
    """The four disturbance runs of one table (trajectory, plant, reading) in one vmapped call, the
    random one with key(seed), on ``vehicle`` (a file or shipped name, ``params.read_vehicle``; the reading
    applies to its MPC settings). Returns (SimConfig, {disturbance: Trace of NumPy arrays})."""
    import jax
    import jax.numpy as jnp

    from auvjax import closedloop, disturbances, trajectories

    p, mpc = read_vehicle(vehicle)
    cfg = closedloop.SimConfig(mpc=mpc_config(reading, mpc), trajectory=trajectories.get(traj), plant=plant,
                               dtype=dtype, n_steps=steps, controller=controller)
    dists = [disturbances.parse(d) for d in DISTURBANCES]
    stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *dists)
    key = jax.random.key(seed)
    tr = jax.tree.map(np.asarray, jax.vmap(lambda d: closedloop.simulate(cfg, p, p, d, key))(stacked))
    return cfg, {d: jax.tree.map(lambda a, i=i: a[i], tr) for i, d in enumerate(DISTURBANCES)}


def table_row(traj: str, disturbance: str, plant: str, reading: str, tr, strict: bool = True) -> dict:
    """One row of Table 2 or 3 from a run: max, min, mean after 5 s (window ``strict``: t > 5 s, else
    t >= 5 s), the time of the maximum, and the paper's values."""
    from auvjax import metrics

    st = metrics.stats(np.asarray(tr.cte), np.asarray(tr.t), strict=strict)
    keep = metrics.window(tr.t, strict=strict)
    pm = PAPER[traj][disturbance]
    return dict(trajectory=traj, disturbance=disturbance, plant=plant, bounds=reading, max_m=float(st.max),
                min_m=float(st.min), mean_m=float(st.mean), paper_max_m=pm[0], paper_min_m=pm[1],
                paper_mean_m=pm[2], t_max_s=float(tr.t[keep][np.argmax(tr.cte[keep])]))


def check_rows(cfg, traces: dict, traj: str, plant: str, reading: str, dtype: str, tol: float) -> list[dict]:
    """ProxSuite's solution of every QP of each run against ours: one qp_check.csv row per run."""
    import jax
    import jax.numpy as jnp

    from auvjax import check, closedloop

    rows = []
    for d, t in traces.items():
        q = closedloop.qp_data(cfg, jax.tree.map(jnp.asarray, t))
        res = check.check_many(q, t.qp_x, t.qp_relaxed, penalty=cfg.qp.penalty)
        e = res["err_inf"]
        rows.append(dict(trajectory=traj, disturbance=d, plant=plant, bounds=reading, dtype=dtype, n_qps=e.size,
                         max_err=e.max(), p99_err=np.quantile(e, 0.99), tol=tol, n_over_tol=int((e > tol).sum()),
                         n_polished=int(t.qp_polished.sum()), n_relaxed=int(t.qp_relaxed.sum()),
                         n_converged=int(t.qp_converged.sum()),
                         ref_not_solved=sum(s != "PROXQP_SOLVED" for s in res["ref_status"])))
    return rows


PERCENTILE_BATCH = 100  # seeds per compiled call of the percentile runs


def per_seed_random(traj: str, reading: str, n_seeds: int, steps=None, controller: str = "paper",
                    quiet: bool = False, vehicle: str = "falcon") -> dict:
    """Per-seed max, min and mean after 5 s of ``n_seeds`` random-disturbance runs on the kinematic plant
    (seed i: ``montecarlo.seed_keys(key(0), i)``, the engine's keys): {metric: (n_seeds,) array}."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from auvjax import closedloop, disturbances, montecarlo, trajectories

    p, mpc = read_vehicle(vehicle)
    sim = closedloop.SimConfig(mpc=mpc_config(reading, mpc), trajectory=trajectories.get(traj), plant="kinematic",
                               n_steps=steps, controller=controller)
    batch = min(PERCENTILE_BATCH, n_seeds)
    cfg = montecarlo.MCConfig(sim=sim, vector_width=int(np.gcd(batch, 16)), vehicle=p)
    dist, key = disturbances.parse("random"), jax.random.key(0)
    out = {m: [] for m in METRICS}
    for lo in tqdm(range(0, n_seeds, batch), desc=f"{traj} seeds", unit="batch", disable=quiet):
        seeds = np.arange(lo, lo + batch) % n_seeds  # the last batch padded with repeats, sliced off
        r = montecarlo.run_batch(cfg, dist, key, jnp.asarray(seeds, jnp.int32))
        n = min(batch, n_seeds - lo)
        for m in METRICS:
            out[m].append(np.asarray(getattr(r, f"cte_{m}"))[:n])
    return {m: np.concatenate(v) for m, v in out.items()}


def percentile_table(per_seed: dict, n_seeds: int):
    """paper_percentiles.csv: the percentile of each of the paper's random-row values within ours."""
    import pandas as pd

    rows = [dict(trajectory=traj, disturbance="random", plant="kinematic", metric=m,
                 paper_value=PAPER[traj]["random"][i], percentile=percentile_of(values[m], PAPER[traj]["random"][i]),
                 n_seeds=n_seeds)
            for traj, values in per_seed.items() for i, m in enumerate(METRICS)]
    return pd.DataFrame(rows)


TRAJECTORIES = ("raster", "sinusoid")  # Table 2, Table 3
WINDOWS = {"t>5": True, "t>=5": False}  # the windows compared: metrics.stats(strict=...)


WORKERS = 2  # table runs (or percentile trajectories) compiled and run at once: each keeps about one core busy


def run_tables(readings, plants, seed: int = 0, steps=None, controller: str = "paper", vehicle: str = "falcon",
               check: bool = True, *, on_traces=None, progress=None, workers: int = WORKERS):
    """Tables 2-3: every trajectory x disturbance x plant under each reading of the bounds. The runs are
    compiled and run ``workers`` at a time on threads (each its own program: the same bits in any order);
    their rows, checks and ``on_traces`` follow in job order on this thread.

    Args:
        readings: names of ``READINGS`` (the first is the default reading: the float32 runs use it).
        plants: "kinematic" and/or "dynamic".
        seed, steps, controller, vehicle: as for ``run_table``.
        check: every QP solved again by ProxSuite (float64 runs, and the raster in float32).
        on_traces: called as on_traces(cfg, traces, traj, plant, reading) after each float64 run (figures).
        progress: wraps the list of runs (e.g. tqdm).
        workers: runs at once (1: one after another).

    Returns:
        (table rows under t > 5 s, rows under both ``WINDOWS`` with the time of each maximum, check rows).
    """
    jobs = [(t, p, r, "float64") for r in readings for t in TRAJECTORIES for p in plants]
    if check:
        jobs += [("raster", p, readings[0], "float32") for p in plants]
    rows, by_window, checks = [], [], []
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(run_table, *job, seed, steps, controller, vehicle) for job in jobs]
        try:
            for job, future in zip((progress or list)(jobs), futures):
                _tables_of(job, future.result(), rows, by_window, checks, check, on_traces)
        except BaseException:  # an error or an interrupt: the runs not started are not started
            for future in futures:
                future.cancel()
            raise
    return rows, by_window, checks


def _tables_of(job, run, rows, by_window, checks, check, on_traces) -> None:
    """One run's table rows, checks and ``on_traces`` call (``run_tables``)."""
    from auvjax import check as reference

    traj, plant, reading, dtype = job
    cfg, traces = run
    if dtype == "float64":
        for d, tr in traces.items():
            for window, strict in WINDOWS.items():
                r = table_row(traj, d, plant, reading, tr, strict)
                by_window.append(dict(r, window=window))
                if strict:
                    rows.append({k: v for k, v in r.items() if k != "t_max_s"})
        if on_traces is not None:
            on_traces(cfg, traces, traj, plant, reading)
    if check:
        checks += check_rows(cfg, traces, traj, plant, reading, dtype, reference.TOLERANCE[dtype])
