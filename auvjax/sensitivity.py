"""Sensitivity of tracking to plant-coefficient errors (and, with the sensors in the loop, to each sensor's
noise): one-at-a-time, Sobol (SALib) and AD gradients.

Every design is a matrix of scale factors, one row per design point and one column per coefficient
of ``COEFFS`` (all perturbable Table 1 coefficients): the dynamic plant's coefficient j is Table 1's
times ``scales[:, j]``; the controller and the dynamic inversion keep Table 1. With the sensors in the
loop the matrix has the five ``NOISE`` columns after them (``columns``): each sensor's error sigmas times
its factor (``with_noise``). Coefficients a design
does not vary are scaled by exactly 1.0, so one compiled program serves every design and a point at
1.0 is bit-identical to the Monte Carlo engine's run with zero-width errors (``param_error`` all 0).
Each point runs over the same seeds (common random numbers: seed i's disturbance key is
``montecarlo.seed_keys(base_key, i).disturbance`` at every point), through
``montecarlo.run_seed_scaled`` (the engine's keys and per-seed reduction), batched like
``montecarlo.run_batch``: ``lax.map`` over (point, seed) runs, ``vmap`` in chunks of
``MCConfig.vector_width``, fixed padded batches so there is one compile.

The output all three methods study is the tracking error over the seeds with loss of tracking
counted, not averaged away: a seed is lost (``is_lost``) when it diverged or its cross-track error
exceeded the loss threshold (``MCConfig.loss_threshold_m``, 5 m by default) after the 5 s start-up,
and ``J = mean over seeds of c_s`` with ``c_s`` the seed's mean cross-track error after 5 s, or the
threshold if it was lost (``censored``).
A tracked seed never exceeds the threshold, so J is bounded and moves continuously from tracking to
loss. Sobol indices and gradients are of log J (relative changes; the error spans a decade between
tracking and loss); the lost fraction is reported beside every value and gets its own Sobol indices.
The designs and their results: docs/sensitivity.md.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from SALib.analyze import sobol as salib_analyze
from SALib.sample import sobol as salib_sample

from auvjax import metrics, montecarlo, runstore, sensors
from auvjax import params as vparams

COEFFS = vparams.PERTURBABLE  # the columns of every scale matrix
OAT_DEFAULT = (*COEFFS, "added_mass", "linear_damping", "quadratic_damping", "all")
# sensor-noise factors (sensors in the loop only): noise_<sensor> scales every error sigma of that sensor
# (``sensors.scale_noise``); a sensed design's scale matrix has these 5 columns after COEFFS
NOISE = tuple(f"noise_{n}" for n in sensors.SENSORS)
FACTORS = (*COEFFS, *NOISE)
NOISE_GROUP = "sensor_noise"  # the five together


# --- what a design varies ---------------------------------------------------------------------

def parameters(spec: str, expand_groups: bool) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """'X_dvx,damping' -> ((label, coefficients), ...).

    A label is a coefficient name, a ``params.GROUPS`` name ('all': every coefficient), a sensor-noise
    factor of ``NOISE`` (noise_dvl, ...) or 'sensor_noise' (all five; they need sensors in the loop).
    With ``expand_groups`` (Sobol, gradients: one factor per coefficient) a group becomes its
    coefficients; otherwise (one-at-a-time) a group is one parameter whose coefficients are
    scaled together. 'default' is ``OAT_DEFAULT`` (the 23 coefficients and 4 groups).
    """
    items = [s.strip() for s in spec.split(",") if s.strip()]
    if items == ["default"]:
        items = list(OAT_DEFAULT)
    if not items:
        raise ValueError(f"--params: expected coefficient or group names, got {spec!r}")
    out: dict[str, tuple[str, ...]] = {}
    for name in items:
        if name in vparams.GROUPS:
            coeffs = vparams.GROUPS[name]
        elif name == NOISE_GROUP:
            coeffs = NOISE
        elif name in FACTORS:
            coeffs = (name,)
        else:
            raise ValueError(f"--params: unknown coefficient or group {name!r}; groups: "
                             f"{sorted(vparams.GROUPS) + [NOISE_GROUP]}, coefficients: {list(COEFFS)}, "
                             f"sensor noise: {list(NOISE)}")
        if expand_groups:
            out.update({c: (c,) for c in coeffs})
        else:
            out[name] = coeffs
    if expand_groups:  # Table 1 order, then the sensors', each factor once
        return tuple((c, (c,)) for c in FACTORS if c in out)
    return tuple(out.items())


def columns(cfg: montecarlo.MCConfig) -> tuple[str, ...]:
    """The columns of a design's scale matrix: ``COEFFS``, and ``NOISE`` after them when the sensors are in the
    loop (``FACTORS``), so a sensed design runs one program whichever factors it varies."""
    return FACTORS if cfg.sim.sensed else COEFFS


def full_scales(coeffs, x, names=COEFFS) -> np.ndarray:
    """(rows, len(coeffs)) scale factors of the named factors -> (rows, len(names)), the others 1.0."""
    x = np.asarray(x, dtype=float)
    out = np.ones((x.shape[0], len(names)))
    for j, c in enumerate(coeffs):
        out[:, names.index(c)] = x[:, j]
    return out


def oat_design(params, grid, names=COEFFS) -> np.ndarray:
    """One-at-a-time: for each parameter, every grid scale on all its coefficients, the rest 1.0.

    Args:
        params: ((label, coefficients), ...) as returned by ``parameters``.
        grid: the scale factors (``oat_grid``).
        names: the matrix's columns (``columns``).

    Returns:
        Scale factors (len(params) * len(grid), len(names)), parameter-major.
    """
    rows = []
    for _, coeffs in params:
        for s in grid:
            rows.append(full_scales(coeffs, np.full((1, len(coeffs)), s), names)[0])
    return np.stack(rows)


def oat_grid(half_range: float, points: int) -> np.ndarray:
    """Scales 1 - r .. 1 + r in ``points`` equal steps; 1.0 exactly when ``points`` is odd."""
    g = 1.0 + np.linspace(-half_range, half_range, points)
    if points % 2:
        g[points // 2] = 1.0
    return g


# --- the closed loop over (point, seed) runs ----------------------------------------------------

class RunStats(NamedTuple):
    """Per-run statistics (after 5 s), what the sensitivity outputs need."""

    cte_mean: jax.Array
    cte_max: jax.Array
    diverged: jax.Array
    lost: jax.Array
    relaxed_steps: jax.Array
    not_converged_steps: jax.Array


def loss_threshold(cfg: montecarlo.MCConfig) -> float:
    """The cross-track error (m) above which a seed has lost the path: ``cfg.loss_threshold_m``."""
    return float(cfg.loss_threshold_m)


def is_lost(res: montecarlo.SeedResult) -> jax.Array:
    """Loss of tracking: the engine's ``lost`` flag (diverged, or a cross-track error above
    ``MCConfig.loss_threshold_m`` after the start-up; ``montecarlo.loss``)."""
    return res.lost


def censored(cte_mean, lost, threshold):
    """A seed's contribution to J: its mean cross-track error, or the threshold if it lost the path."""
    return jnp.where(lost, threshold, cte_mean)


def with_noise(cfg: montecarlo.MCConfig, factors) -> montecarlo.MCConfig:
    """``cfg`` with each sensor's error sigmas times its factor (``NOISE`` order; traced values allowed, so a
    batch varies them per run). The filter is told the scaled sigmas, as it is told the shipped ones."""
    sensed = sensors.scale_noise(cfg.sim.sensing, **dict(zip(sensors.SENSORS, factors)))
    return dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensing=sensed))


def _run(cfg, dist, base_key, seed, scales) -> RunStats:
    if scales.shape[-1] == len(FACTORS):  # a sensed design: its last columns scale the sensors' noise
        cfg, scales = with_noise(cfg, scales[len(COEFFS):]), scales[:len(COEFFS)]
    r = montecarlo.run_seed_scaled(cfg, dist, base_key, seed, COEFFS, scales)
    return RunStats(r.cte_mean, r.cte_max, r.diverged, is_lost(r), r.relaxed_steps, r.not_converged_steps)


def _run_many(cfg, dist, base_key, seeds, scales):
    width = cfg.vector_width if cfg.vector_width > 1 else None
    return jax.lax.map(lambda a: _run(cfg, dist, base_key, *a), (seeds, scales), batch_size=width)


_run_many_jit = jax.jit(_run_many, static_argnames=("cfg",))


@functools.cache
def _run_many_sharded(cfg, n_devices):
    return montecarlo.shard_seeds(lambda dist, key, seeds, scales: _run_many(cfg, dist, key, seeds, scales), 2,
                                  n_devices)


def _run_many_on_devices(cfg, dist, base_key, seeds, scales):
    """``_run_many`` with the runs split over the local devices when the batch divides (same rows)."""
    n_dev = montecarlo.devices_for(seeds.shape[0], cfg.vector_width)
    if n_dev == 1:
        return _run_many_jit(cfg, dist, base_key, jnp.asarray(seeds), jnp.asarray(scales))
    fn, sharding = _run_many_sharded(cfg, n_dev)
    put = lambda a: jax.device_put(jnp.asarray(a), sharding)  # noqa: E731
    return fn(dist, base_key, put(seeds), put(scales))


class DesignBatch(NamedTuple):
    """One batch of a design's runs (``evaluate``): their seeds and plant scales, and their statistics."""

    seed: np.ndarray  # (n,) the runs' disturbance seeds
    scales: np.ndarray  # (n, len(columns(cfg))) the runs' plant (and sensor-noise) scale factors
    stats: RunStats  # (n,) each


def load_batch(arrays: dict) -> DesignBatch:
    """A ``DesignBatch`` from its run-store arrays."""
    return runstore.unflatten(DesignBatch, arrays, {"stats": RunStats})


def evaluate(cfg: montecarlo.MCConfig, dist, base_key, seeds, scales, batch_size: int | None = None,
             on_batch: Callable[[int], None] | None = None, *, store=None, saved=(), key_offset: int = 0) -> RunStats:
    """Every row of ``scales`` over every seed, split over the local devices when a batch divides.

    Args:
        cfg: the Monte Carlo settings (closed loop, vector width, loss threshold); its
            ``param_error`` is unused.
        dist: the disturbance model's parameters.
        base_key: the base PRNG key; seed i's disturbance key is the engine's for seed i.
        seeds: (S,) seed indices, the same at every point.
        scales: (points, len(COEFFS)) scale factors of the dynamic plant's coefficients; with the sensors in
            the loop, (points, len(FACTORS)): then also of the sensors' noise (``with_noise``).
        batch_size: runs per compiled call (default: all points x seeds); a multiple of
            ``cfg.vector_width``. The last batch is padded by repeating its first run, so every
            batch has one shape.
        on_batch: called with the number of real runs after each batch (progress).
        store, saved: the run store the batches are saved to (``runstore.RunStore``; None: nothing saved)
            and the keys it holds from an interrupted run of the same options (``--resume``): those batches
            are loaded, if their seeds and scales are this design's, instead of computed (``study.run_batches``).
        key_offset: the run-store key of the first run (a design evaluated in several calls gives each
            call its own keys: the index of its first run in the whole design).

    Returns:
        ``RunStats`` of NumPy arrays with axes (points, seeds).
    """
    from auvjax import study

    seeds = np.asarray(seeds)
    scales = np.asarray(scales, dtype=float)
    width = len(columns(cfg))
    if scales.ndim != 2 or scales.shape[1] not in {len(COEFFS), width}:
        raise ValueError(f"scales must have shape (points, {width}), got {scales.shape}")
    n_pts, n_seeds = scales.shape[0], seeds.size
    all_seeds = np.tile(seeds, n_pts)
    all_scales = np.repeat(scales, n_seeds, axis=0)
    total = all_seeds.size
    batch_size = batch_size or total
    if batch_size % cfg.vector_width:
        raise ValueError(f"batch_size ({batch_size}) must be a multiple of vector_width ({cfg.vector_width})")
    plan, rows = [], {}
    for lo in range(0, total, batch_size):
        n = min(batch_size, total - lo)
        idx = np.concatenate([np.arange(lo, lo + n), np.full(batch_size - n, lo)])
        plan.append(study.Batch(key_offset + lo, all_seeds[idx], n))
        rows[key_offset + lo] = idx

    def compute(bt):
        idx = rows[bt.key]
        res = _run_many_on_devices(cfg, dist, base_key, all_seeds[idx], all_scales[idx])
        stats = jax.tree.map(lambda a: np.asarray(a)[:bt.n], res)
        return DesignBatch(bt.seeds[:bt.n], all_scales[idx][:bt.n], stats), None

    def valid(b, bt):  # the design's points: the same seeds (checked by run_batches) and scales
        return (b.stats is not None and all(f is not None for f in b.stats)
                and np.array_equal(b.scales, all_scales[rows[bt.key]][:bt.n]))

    done, _ = study.run_batches(plan, compute, store if store is not None else runstore.NoStore(), saved,
                                valid=valid, progress=on_batch, decode=load_batch)
    parts = [done[bt.key].stats for bt in plan]
    return RunStats(*(np.concatenate(f).reshape(n_pts, n_seeds) for f in zip(*parts)))


def summarise(r: RunStats, threshold: float) -> pd.DataFrame:
    """Per point (row of RunStats (points, seeds)): statistics over the seeds.

    ``cte_mean_*`` and ``cte_max_mean`` are over the seeds that kept tracking (NaN if none did);
    ``cte_censored_mean`` is J (lost seeds counted as the threshold); ``log_J`` its log.
    """
    rows = []
    for cm, cx, dv, lo in zip(r.cte_mean, r.cte_max, r.diverged, r.lost):
        ok = ~lo
        lo_ci, hi_ci = metrics.ci95_mean(cm[ok])
        J = float(np.mean(np.where(lo, threshold, cm)))
        rows.append(dict(n_seeds=cm.size, cte_mean_mean=float(cm[ok].mean()) if ok.any() else float("nan"),
                         cte_mean_ci95_low=lo_ci, cte_mean_ci95_high=hi_ci,
                         cte_max_mean=float(cx[ok].mean()) if ok.any() else float("nan"),
                         diverged=int(dv.sum()), lost_fraction=float(lo.mean()), cte_censored_mean=J,
                         log_J=float(np.log(J))))
    return pd.DataFrame(rows)


# --- one-at-a-time ------------------------------------------------------------------------------

OAT_COLUMNS = ["parameter", "scale", "n_seeds", "cte_mean_mean", "cte_mean_ci95_low", "cte_mean_ci95_high",
               "cte_max_mean", "diverged", "lost_fraction", "cte_censored_mean"]
TORNADO_COLUMNS = ["parameter", "scale_low", "scale_high", "delta_low", "delta_high", "lost_low", "lost_high"]


def oat_table(params, grid, r: RunStats, threshold: float) -> pd.DataFrame:
    """oat.csv from ``evaluate`` on ``oat_design(params, grid)``.

    Args:
        params: the ((label, coefficients), ...) the design was made from.
        grid: the design's scale factors.
        r: ``evaluate``'s result on ``oat_design(params, grid)``.
        threshold: the loss threshold, m (``loss_threshold``).

    Returns:
        One row per (parameter, scale) with the columns ``OAT_COLUMNS``.
    """
    df = summarise(r, threshold)
    df.insert(0, "scale", np.tile(np.asarray(grid, dtype=float), len(params)))
    df.insert(0, "parameter", np.repeat([label for label, _ in params], len(grid)))
    return df[OAT_COLUMNS]


def tornado_table(oat: pd.DataFrame) -> pd.DataFrame:
    """Change of J (mean cross-track error, lost seeds at the threshold) at the grid ends against the
    nominal point (scale 1.0, which the grid must contain), with the lost fractions there; sorted by
    the larger absolute change, largest first."""
    rows = []
    for name, g in oat.groupby("parameter", sort=False):
        g = g.sort_values("scale")
        nom = g[g.scale == 1.0]
        if nom.empty:
            raise ValueError("tornado_table: the oat grid must contain scale 1.0")
        j0 = float(nom.cte_censored_mean.iloc[0])
        lo, hi = g.iloc[0], g.iloc[-1]
        rows.append(dict(parameter=name, scale_low=lo.scale, scale_high=hi.scale,
                         delta_low=lo.cte_censored_mean - j0, delta_high=hi.cte_censored_mean - j0,
                         lost_low=lo.lost_fraction, lost_high=hi.lost_fraction))
    df = pd.DataFrame(rows, columns=TORNADO_COLUMNS)
    order = np.argsort(-np.maximum(df.delta_low.abs(), df.delta_high.abs()).to_numpy(), kind="stable")
    return df.iloc[order].reset_index(drop=True)


# --- Sobol (SALib) ------------------------------------------------------------------------------

SOBOL_COLUMNS = ["parameter", "S1", "S1_conf", "ST", "ST_conf", "lost_fraction",
                 "S1_lost", "S1_lost_conf", "ST_lost", "ST_lost_conf"]


def sobol_problem(names, bounds) -> dict:
    """SALib problem: one factor per name, uniform on its (low, high) bounds.

    Args:
        names: the factor names (coefficients).
        bounds: one (low, high) pair of scale factors per name.

    Returns:
        SALib's problem dict (``num_vars``, ``names``, ``bounds``).
    """
    return {"num_vars": len(names), "names": list(names), "bounds": [list(map(float, b)) for b in bounds]}


def sobol_sample(problem: dict, n_base: int, seed: int) -> np.ndarray:
    """Saltelli's scheme on a scrambled Sobol' sequence (SALib), first and total order.

    Args:
        problem: ``sobol_problem``'s dict (D factors).
        n_base: SALib's base sample size N (a power of 2).
        seed: the scrambling seed.

    Returns:
        The sample, (N (D + 2), D) factor values.
    """
    return salib_sample.sample(problem, n_base, calc_second_order=False, scramble=True, seed=seed)


def evaluate_sample(X: np.ndarray, evaluator: Callable[[np.ndarray], dict], rows_per_call: int | None = None,
                    on_rows: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """``evaluator`` over the sample in chunks.

    Args:
        X: the sample, (rows, D).
        evaluator: ``evaluator(X_chunk) -> {output: (chunk rows,)}``.
        rows_per_call: rows per evaluator call (default: all).
        on_rows: called with the chunk's row count after each call (progress).

    Returns:
        {output: (rows,) float array}, the chunks' outputs concatenated.
    """
    rows_per_call = rows_per_call or X.shape[0]
    parts: list[dict] = []
    for lo in range(0, X.shape[0], rows_per_call):
        chunk = X[lo:lo + rows_per_call]
        parts.append({k: np.asarray(v, dtype=float) for k, v in evaluator(chunk).items()})
        if on_rows is not None:
            on_rows(chunk.shape[0])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def sobol_indices(problem: dict, y: np.ndarray, seed: int, num_resamples: int = 1000) -> dict[str, np.ndarray]:
    """SALib's first-order and total indices with 95 % bootstrap half-widths.

    Args:
        problem: ``sobol_problem``'s dict (D factors).
        y: (rows,) output at ``sobol_sample``'s rows.
        seed: the bootstrap seed.
        num_resamples: bootstrap resamples.

    Returns:
        {"S1", "S1_conf", "ST", "ST_conf"}: (D,) arrays; all NaN when y is constant or not finite.
    """
    d = problem["num_vars"]
    if not np.all(np.isfinite(y)) or np.ptp(y) == 0.0:
        nan = np.full(d, np.nan)
        return {"S1": nan, "S1_conf": nan, "ST": nan, "ST_conf": nan}
    si = salib_analyze.analyze(problem, np.asarray(y, dtype=float), calc_second_order=False,
                               num_resamples=num_resamples, conf_level=0.95, seed=seed)
    return {k: np.asarray(si[k], dtype=float) for k in ("S1", "S1_conf", "ST", "ST_conf")}


def sobol(problem: dict, n_base: int, evaluator: Callable[[np.ndarray], dict], seed: int = 0,
          rows_per_call: int | None = None, num_resamples: int = 1000, on_rows=None, analyse=None):
    """The whole Sobol path, for the closed loop and for test functions alike: sample, evaluate, analyse.

    Args:
        problem: ``sobol_problem``'s dict.
        n_base: SALib's base sample size N (a power of 2).
        evaluator: ``evaluator(X_chunk) -> {output: (chunk rows,)}``, at least ``{"y": ...}``
            (``closed_loop_evaluator`` for the closed loop).
        seed: seed of the scrambling and of the bootstrap.
        rows_per_call: sample rows per evaluator call (default: all).
        num_resamples: bootstrap resamples.
        on_rows: called with the row count after each evaluator call (progress).
        analyse: the outputs that get indices (default: all).

    Returns:
        (sample X, {output: (rows,)}, {output: ``sobol_indices``'s dict}).
    """
    X = sobol_sample(problem, n_base, seed)
    out = evaluate_sample(X, evaluator, rows_per_call, on_rows)
    names = list(out) if analyse is None else list(analyse)
    return X, out, {k: sobol_indices(problem, out[k], seed, num_resamples) for k in names}


def closed_loop_evaluator(cfg, dist, base_key, seeds, coeffs, batch_size=None, on_batch=None, *, store=None,
                          saved=()):
    """The closed loop as a Sobol evaluator.

    Args:
        cfg, dist, base_key, seeds, batch_size, on_batch, store, saved: as for ``evaluate``; the evaluator's
            calls take the sample's rows in order, each call's run-store keys after the last call's.
        coeffs: the coefficients the sample's columns scale (the others stay 1.0).

    Returns:
        ``evaluator(x)`` mapping sample rows (rows, len(coeffs)) to {"y": log J, "lost_fraction",
        "cte_mean_tracked"}, each (rows,); the last, the mean over the seeds that kept tracking, is
        for reading, not for indices.
    """
    threshold = loss_threshold(cfg)
    runs_before = 0  # runs of the earlier calls: this call's first run-store key

    def evaluator(x):
        nonlocal runs_before
        r = evaluate(cfg, dist, base_key, seeds, full_scales(coeffs, x, columns(cfg)), batch_size, on_batch,
                     store=store, saved=saved, key_offset=runs_before)
        runs_before += x.shape[0] * len(seeds)
        s = summarise(r, threshold)
        return {"y": s.log_J.to_numpy(), "lost_fraction": s.lost_fraction.to_numpy(),
                "cte_mean_tracked": s.cte_mean_mean.to_numpy()}

    return evaluator


def sobol_table(problem: dict, indices: dict, lost_fraction: float) -> pd.DataFrame:
    """sobol.csv: indices of log J, the sample's overall lost fraction, indices of the lost fraction.

    Args:
        problem: ``sobol_problem``'s dict.
        indices: ``sobol``'s {output: indices}, with "y" and optionally "lost_fraction" (NaN columns
            without it).
        lost_fraction: the fraction of all the sample's runs that were lost.

    Returns:
        One row per factor with the columns ``SOBOL_COLUMNS``.
    """
    df = pd.DataFrame({"parameter": problem["names"], **indices["y"], "lost_fraction": lost_fraction})
    lost = indices.get("lost_fraction", {k: np.full(problem["num_vars"], np.nan) for k in indices["y"]})
    for k, v in lost.items():
        df[k.replace("S1", "S1_lost").replace("ST", "ST_lost")] = v
    return df[SOBOL_COLUMNS]


# --- gradients through the closed loop ----------------------------------------------------------

def _J(cfg, dist, base_key, seeds, x, idx):
    """J at scale factors x of COEFFS[idx] (others exactly 1.0): mean over seeds of censored cte."""
    scales = jnp.ones(len(COEFFS), x.dtype).at[jnp.asarray(idx)].set(x)
    width = cfg.vector_width if cfg.vector_width > 1 else None
    r = jax.lax.map(lambda seed: _run(cfg, dist, base_key, seed, scales), seeds, batch_size=width)
    return jnp.mean(censored(r.cte_mean, r.lost, loss_threshold(cfg))), jnp.sum(r.lost)


def _grad(cfg, dist, base_key, seeds, idx):
    """(J, d J / d scale, lost seeds) at nominal by forward mode: one tangent per coefficient carried
    through every step, QP iteration and polish (memory of a few forward runs; reverse mode would
    store the whole unrolled loop)."""
    x0 = jnp.ones(len(idx), jnp.dtype(cfg.sim.dtype))

    def f(x):
        J, n_lost = _J(cfg, dist, base_key, seeds, x, idx)
        return J, (J, n_lost)

    jac, (J, n_lost) = jax.jacfwd(f, has_aux=True)(x0)
    return J, jac, n_lost


_grad_jit = jax.jit(_grad, static_argnames=("cfg", "idx"))


def grad_ad(cfg: montecarlo.MCConfig, dist, base_key, seeds, coeffs) -> tuple[float, np.ndarray, int]:
    """J and dJ/d(scale of each coefficient) at 1.0 by ``jax.jacfwd`` through the closed loop.

    The map differentiated is the fixed-iteration closed loop: piecewise smooth (QP clips and active
    sets, the polish's accept test, the norm in the cross-track error); this is the derivative of the
    piece the nominal point lies on. A lost seed contributes a constant (zero derivative).

    Args:
        cfg: the Monte Carlo settings (as for ``evaluate``).
        dist: the disturbance model's parameters.
        base_key: the base PRNG key.
        seeds: (S,) seed indices J averages over.
        coeffs: the coefficients to differentiate by (names of ``COEFFS``; the others stay 1.0).

    Returns:
        (J at Table 1 in m, (len(coeffs),) gradient in m per unit scale, number of lost seeds).
    """
    idx = tuple(COEFFS.index(c) for c in coeffs)
    J, jac, n_lost = _grad_jit(cfg, dist, base_key, jnp.asarray(np.asarray(seeds)), idx)
    return float(J), np.asarray(jac), int(n_lost)


def fd_design(coeffs, h: float) -> np.ndarray:
    """Central differences: rows 1 + h e_i, then 1 - h e_i, for each coefficient (2 P rows)."""
    eye = np.eye(len(coeffs))
    return full_scales(coeffs, np.concatenate([1.0 + h * eye, 1.0 - h * eye]))


def grad_fd(cfg, dist, base_key, seeds, coeffs, h: float, batch_size=None, on_batch=None, *, store=None, saved=(),
            key_offset: int = 0):
    """dJ/d scale by central differences (J(1 + h) - J(1 - h)) / 2h through ``evaluate`` (the same
    engine as oat and sobol).

    Args:
        cfg, dist, base_key, seeds: as for ``grad_ad``.
        coeffs: the P coefficients (names of ``COEFFS``).
        h: the relative step.
        batch_size, on_batch, store, saved, key_offset: as for ``evaluate``.

    Returns:
        ((P,) gradient in m per unit scale, (2P,) lost fraction at the points of ``fd_design``).
    """
    r = evaluate(cfg, dist, base_key, seeds, fd_design(coeffs, h), batch_size, on_batch, store=store, saved=saved,
                 key_offset=key_offset)
    s = summarise(r, loss_threshold(cfg))
    J = s.cte_censored_mean.to_numpy()
    p = len(coeffs)
    return (J[:p] - J[p:]) / (2.0 * h), s.lost_fraction.to_numpy()


GRADIENT_COLUMNS = ["parameter", "grad_ad", "grad_fd", "rel_err", "dlogJ_dlogp_ad", "dlogJ_dlogp_fd"]


def gradient_table(coeffs, J: float, g_ad, g_fd) -> pd.DataFrame:
    """gradients.csv. rel_err = |ad - fd| / max(|fd|, 1e-6 J): the floor (1e-6 of the output per unit
    relative change) keeps coefficients that do not move J from showing FD round-off as relative error."""
    g_ad, g_fd = np.asarray(g_ad), np.asarray(g_fd)
    rel = np.abs(g_ad - g_fd) / np.maximum(np.abs(g_fd), 1e-6 * abs(J))
    return pd.DataFrame({"parameter": list(coeffs), "grad_ad": g_ad, "grad_fd": g_fd, "rel_err": rel,
                         "dlogJ_dlogp_ad": g_ad / J, "dlogJ_dlogp_fd": g_fd / J})[GRADIENT_COLUMNS]


# --- the three designs as studies: what experiments/sensitivity.py runs and writes ---------------------------

class Timer:
    """Progress and pace of a design's compiled batches: the first (with compile) timed apart from the rest.
    Called with each batch's run count; ``bar`` (a tqdm bar or None) is advanced."""

    def __init__(self, bar=None):
        self.bar, self.t0, self.first_s, self.first_runs, self.runs, self.last = bar, time.time(), None, 0, 0, None

    def restart(self):
        """Time the batches from now (work before them, e.g. the AD gradient, is not a batch)."""
        self.t0 = time.time()

    def __call__(self, n):
        now = time.time()
        if self.first_s is None:
            self.first_s, self.first_runs = now - self.t0, n
        self.runs += n
        self.last = now
        if self.bar is not None:
            self.bar.update(n)

    def report(self) -> dict:
        rest = self.runs - self.first_runs
        per = (self.last - self.t0 - self.first_s) / rest if rest > 0 else None
        return dict(runs=self.runs, first_batch_s_incl_compile=self.first_s, s_per_run_after_first_batch=per)


def _plots():
    from auvjax import plots  # matplotlib: only when a figure is drawn

    return plots


class Design(NamedTuple):
    """A finished design (``run_oat``, ``run_sobol``, ``run_grad``)."""

    tables: dict  # file name -> DataFrame
    figures: list  # (file name, draw): draw(path) writes the figure (``plots``, imported when drawn)
    extra: dict  # the design's entries of <design>_config.json
    lost_fraction: float  # of all the design's runs (grad: of the nominal seeds)
    text: str  # the table to print


def batch_for(runs: int, batch_size: int, vector_width: int) -> int:
    """Runs per compiled call: ``batch_size``, or (0) ``runs`` rounded up to a multiple of the vector width."""
    return batch_size or -(-runs // vector_width) * vector_width


def run_oat(cfg: montecarlo.MCConfig, dist, base_key, seeds, params, half_range: float, points: int,
            batch_size: int = 0, *, timer: Timer | None = None, store=None, saved=()) -> Design:
    """One parameter at a time: every grid scale x every seed.

    Args:
        cfg, dist, base_key, seeds: as for ``evaluate``.
        params: ``parameters(spec, expand_groups=False)``: coefficients and groups (a group scaled together).
        half_range, points: the grid 1 -+ half_range in ``points`` (odd) scales (``oat_grid``).
        batch_size: runs per compiled call (0: all points of one parameter x all seeds).
        timer: progress.
        store, saved: the run store and its saved keys (``evaluate``; ``--resume``).

    Returns:
        ``Design`` with oat.csv and oat_tornado.csv.
    """
    threshold = loss_threshold(cfg)
    grid = oat_grid(half_range, points)
    design = oat_design(params, grid, columns(cfg))
    r = evaluate(cfg, dist, base_key, seeds, design, batch_for(points * len(seeds), batch_size, cfg.vector_width),
                 timer, store=store, saved=saved)
    table = oat_table(params, grid, r, threshold)
    tor = tornado_table(table)
    lost = float(np.mean(r.lost))
    extra = dict(grid=grid.tolist(), parameters={k: list(v) for k, v in params},
                 n_runs=int(design.shape[0] * len(seeds)), top5=tor.parameter.head(5).tolist(),
                 lost_fraction_overall=lost)
    return Design({"oat.csv": table, "oat_tornado.csv": tor},
                  [("oat_curves.png", lambda path: _plots().oat_curves(table, path)),
                   ("oat_tornado.png", lambda path: _plots().tornado(tor, path))],
                  extra, lost, tor.head(10).to_string(index=False))


def run_sobol(cfg: montecarlo.MCConfig, dist, base_key, seeds, names, bound: float, n_base: int,
              sample_seed: int = 0, *, resamples: int = 1000, batch_size: int = 0,
              timer: Timer | None = None, store=None, saved=()) -> Design:
    """First-order and total Sobol indices of log J and of the lost fraction (SALib, Saltelli sampling).

    Args:
        cfg, dist, base_key, seeds: as for ``evaluate``.
        names: the factors (coefficients of ``COEFFS``), each scaled uniformly in 1 -+ bound.
        bound: the half-width of every factor's range.
        n_base: SALib's base sample size (a power of 2): n_base (D + 2) sample rows.
        sample_seed: seed of the scrambling and of the bootstrap.
        resamples: bootstrap resamples for the 95 % intervals.
        batch_size: runs per compiled call (0: 32 sample rows x all seeds).
        timer: progress.
        store, saved: the run store and its saved keys (``evaluate``; ``--resume``).

    Returns:
        ``Design`` with sobol.csv and sobol_sample.csv.
    """
    n_seeds = len(seeds)
    problem = sobol_problem(list(names), [(1.0 - bound, 1.0 + bound)] * len(names))
    rows = n_base * (len(names) + 2)
    rows_per_call = max(1, (batch_size or 32 * n_seeds) // n_seeds)
    ev = closed_loop_evaluator(cfg, dist, base_key, seeds, list(names),
                               batch_for(rows_per_call * n_seeds, batch_size, cfg.vector_width), timer, store=store,
                               saved=saved)
    X, outs, idx = sobol(problem, n_base, ev, seed=sample_seed, rows_per_call=rows_per_call,
                         num_resamples=resamples, analyse=("y", "lost_fraction"))
    lost = float(np.mean(outs["lost_fraction"]))
    table = sobol_table(problem, idx, lost)
    sample = pd.DataFrame(X, columns=[f"scale_{n}" for n in names])
    sample["log_J"] = outs["y"]
    sample["lost_fraction"] = outs["lost_fraction"]
    sample["cte_mean_tracked"] = outs["cte_mean_tracked"]
    extra = dict(problem=problem, n_base=n_base, sample_rows=rows, n_runs=rows * n_seeds,
                 salib="SALib.sample.sobol.sample(calc_second_order=False, scramble=True) + "
                       "SALib.analyze.sobol.analyze(calc_second_order=False, conf_level=0.95)",
                 top5_ST=table.sort_values("ST", ascending=False).parameter.head(5).tolist())
    return Design({"sobol.csv": table, "sobol_sample.csv": sample},
                  [("sobol.png", lambda path: _plots().sobol_bars(table, path))],
                  extra, lost, table.round(4).to_string(index=False))


def run_grad(cfg: montecarlo.MCConfig, dist, base_key, seeds, names, fd_step: float, fd_step_coarse: float = 0.0,
             batch_size: int = 0, *, timer: Timer | None = None, store=None, saved=()) -> Design:
    """dJ/d(scale) at Table 1 by ``jax.jacfwd`` through the closed loop (``grad_ad``), against central
    differences (``grad_fd``) at ``fd_step`` and, when positive, a coarse ``fd_step_coarse``.

    Args:
        cfg, dist, base_key, seeds: as for ``evaluate``.
        names: the coefficients (of ``COEFFS``) to differentiate by.
        fd_step, fd_step_coarse: the relative steps of the differences (coarse 0: none).
        batch_size: runs per compiled call of the differences (0: 2 runs per coefficient).
        timer: progress of the differences (restarted after the AD gradient).
        store, saved: the run store and its saved keys of the differences' batches (``evaluate``; ``--resume``);
            the AD gradient, one program, is computed again on a resume.

    Returns:
        ``Design`` with gradients.csv.
    """
    names = tuple(names)
    steps_fd = [fd_step] + ([fd_step_coarse] if fd_step_coarse > 0 else [])
    tg = time.time()
    J, g_ad, n_lost = grad_ad(cfg, dist, base_key, seeds, names)
    ad_s = time.time() - tg
    if timer is not None:
        timer.restart()
    n_fd = 2 * len(names) * len(seeds)  # runs of one difference: the next one's first run-store key
    fds = [grad_fd(cfg, dist, base_key, seeds, names, h, batch_for(2 * len(names), batch_size, cfg.vector_width),
                   timer, store=store, saved=saved, key_offset=i * n_fd) for i, h in enumerate(steps_fd)]
    table = gradient_table(names, J, g_ad, fds[0][0])
    if len(fds) > 1:
        table["grad_fd_coarse"] = fds[1][0]
    top5 = table.reindex(table.dlogJ_dlogp_ad.abs().sort_values(ascending=False).index).parameter.head(5).tolist()
    extra = dict(J_nominal_m=J, lost_seeds_nominal=n_lost, fd_step=fd_step, fd_step_coarse=fd_step_coarse or None,
                 ad_s_incl_compile=ad_s, fd_lost_fraction_max=float(max(f[1].max() for f in fds)),
                 top5_abs_dlogJ_dlogp=top5)
    text = f"J = {J:.6g} m at Table 1 ({n_lost} of {len(seeds)} seeds lost)\n" + table.to_string(index=False)
    return Design({"gradients.csv": table}, [("gradients.png", lambda path: _plots().gradient_bars(table, path))],
                  extra, n_lost / len(seeds), text)


OUTPUT = ("J = mean over seeds of the per-seed mean cross-track error after 5 s, a lost seed counted as the loss "
          "threshold; sobol and grad normalised: log J")
