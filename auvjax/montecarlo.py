"""Monte Carlo engine: the closed loop over disturbance seeds x plant-parameter perturbations.

Seed i's randomness comes only from ``fold_in(base_key, i)`` (split into a disturbance and
a parameter subkey), so its results do not depend on the batch size, the chunk it runs
in, or ``seed_start``. One compiled function per batch shape runs all seeds of a batch
(``vmap`` in chunks of ``MCConfig.vector_width``); the last batch is padded. Per-step series are reduced inside the
compiled function to per-seed statistics and a per-step histogram of the cross-track
error, so host memory grows with the batch, not with the number of seeds.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import check, closedloop, metrics
from auvjax.disturbances import DisturbanceParams

# the --param-error groups and spec parser live in params (no JAX import); re-exported here
from auvjax.params import FALCON, GROUPS, PERTURBABLE, VehicleParams, parse_param_error  # noqa: F401

# Per-step histogram of the cross-track error: log-spaced bin edges (m).
HIST_EDGES = np.concatenate([[0.0], np.logspace(-6, 3, 181)])


@dataclasses.dataclass(frozen=True)
class MCConfig:
    """Static Monte Carlo settings.

    vehicle: the controller's model and the plant before perturbation (``params.load_vehicle``), a
    NamedTuple of floats (static: its numbers are constants of the compiled program, as Table 1's are).

    vector_width: seeds computed together by ``vmap`` inside a batch (``lax.map`` over the
    groups). A seed's results are bit-identical whatever the batch size (a multiple of the
    width), chunk or ``seed_start``: a vmapped while loop freezes finished lanes, so a lane does
    not depend on its neighbours. Different widths agree to rounding (~1e-12), not bit for bit.
    1 (the default here) is the single-seed program; ``monte_carlo.py`` uses 16 where it divides the batch
    (``cli.vector_width``): a few seeds per vmap share each dispatched op, but very wide vmaps waste
    iterations, because the early-exit loops run until every lane has finished (docs/performance.md).

    loss_threshold_m: a seed has *lost* the path at the first step with t >= 5 s (the start-up
    transient of ``metrics.T_SKIP``) whose cross-track error exceeds it, or at the first step
    outside the sane envelope (non-finite state, |pitch| near pi/2, error above 1 km).
    """

    sim: closedloop.SimConfig = closedloop.SimConfig()
    param_error: tuple[tuple[str, float], ...] = ()  # from parse_param_error
    vector_width: int = 1
    loss_threshold_m: float = 5.0
    vehicle: VehicleParams = FALCON  # the nominal model; each seed's plant perturbs it by param_error

    def __post_init__(self):
        if self.vector_width < 1:
            raise ValueError(f"vector_width must be a positive int, got {self.vector_width!r}")
        if not self.loss_threshold_m > 0:
            raise ValueError(f"loss_threshold_m must be positive, got {self.loss_threshold_m!r}")


class SeedKeys(NamedTuple):
    disturbance: jax.Array
    params: jax.Array


def seed_keys(base_key, seed) -> SeedKeys:
    k = jax.random.fold_in(base_key, seed)
    return SeedKeys(jax.random.fold_in(k, 0), jax.random.fold_in(k, 1))


def draw_scales(key, param_error, fractions=None) -> jax.Array:
    """Independent uniform scale factors 1 + U(-e, e), one per perturbed coefficient.

    ``fractions``: a traced (P,) array of the e's replacing ``param_error``'s (whose names stay),
    so a sweep over error sizes compiles once; seed i then draws the same U(-1, 1) at every size.
    """
    if not param_error:
        return jnp.zeros((0,))
    e = jnp.asarray([frac for _, frac in param_error]) if fractions is None else fractions
    return 1.0 + e * jax.random.uniform(key, (len(param_error),), minval=-1.0, maxval=1.0)


def perturb(p: VehicleParams, param_error, scales) -> VehicleParams:
    return p._replace(**{name: getattr(p, name) * scales[i] for i, (name, _) in enumerate(param_error)})


class SeedResult(NamedTuple):
    scales: jax.Array  # (P,) drawn scale factors
    cte_mean: jax.Array
    cte_max: jax.Array
    cte_min: jax.Array
    cte_rms: jax.Array
    cte_final: jax.Array
    qp_residual_max: jax.Array
    relaxed_steps: jax.Array
    not_converged_steps: jax.Array
    diverged: jax.Array
    cte_bins: jax.Array  # (steps,) histogram bin of the cross-track error at each step
    # what the ProxSuite check needs to rebuild every QP of the run
    s: jax.Array
    v: jax.Array  # the MPC's v(k-1) (``Trace.v_prev``; the measured velocity for the paper controller)
    qp_x: jax.Array
    qp_relaxed: jax.Array
    lost: jax.Array  # bool: lost the path (``MCConfig.loss_threshold_m``; diverged seeds are lost)
    time_to_loss: jax.Array  # s, time of the first lost step; NaN when never lost


def loss(tr: closedloop.Trace, threshold_m: float):
    """(lost, time_to_loss_s) of one run: the first step with t >= ``metrics.T_SKIP`` and a
    cross-track error above ``threshold_m``, or any step outside the sane envelope."""
    bad = metrics.off_track(tr.t, tr.s, tr.cte, threshold_m)
    lost = jnp.any(bad)
    return lost, jnp.where(lost, tr.t[jnp.argmax(bad)], jnp.nan)


def run_seed(cfg: MCConfig, dist: DisturbanceParams, base_key, seed, fractions=None) -> SeedResult:
    """One seed: draw the plant's parameters, run the closed loop, reduce its series.

    Args:
        cfg: static settings (closed loop, parameter errors, loss threshold).
        dist: the disturbance model's parameters.
        base_key: the run's base PRNG key; the seed's keys are ``seed_keys(base_key, seed)``.
        seed: the seed index (an int or a traced int scalar).
        fractions: optional traced (P,) error sizes replacing ``cfg.param_error``'s (``draw_scales``).

    Returns:
        The seed's ``SeedResult``: drawn scales, cross-track statistics, QP counts, diverged and
        lost flags, and the per-step data the ProxSuite check needs.
    """
    scales = draw_scales(seed_keys(base_key, seed).params, cfg.param_error, fractions)
    return reduce_trace(cfg, scales, _trace_seed(cfg, dist, base_key, seed, fractions))


def reduce_trace(cfg: MCConfig, scales, tr: closedloop.Trace) -> SeedResult:
    """A run's series -> per-seed statistics (shared by ``run_seed`` and ``run_seed_scaled``)."""
    st = metrics.stats(tr.cte, tr.t)
    # diverged: non-finite anywhere in what the run returns, or a step outside metrics' sane envelope
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in (tr.s, tr.v, tr.cte, tr.u, tr.tau, tr.qp_x)]))
    diverged = ~finite | jnp.any(metrics.outside_envelope(tr.s, tr.cte))
    bins = jnp.searchsorted(jnp.asarray(HIST_EDGES[1:-1], tr.cte.dtype), tr.cte)
    lost, time_to_loss = loss(tr, cfg.loss_threshold_m)
    return SeedResult(
        scales=scales, cte_mean=st.mean, cte_max=st.max, cte_min=st.min, cte_rms=st.rms,
        cte_final=st.final, qp_residual_max=jnp.max(jnp.maximum(tr.qp_prim_res, tr.qp_dual_res)),
        relaxed_steps=jnp.sum(tr.qp_relaxed), not_converged_steps=jnp.sum(~tr.qp_converged),
        diverged=diverged, cte_bins=bins, s=tr.s, v=tr.v_prev, qp_x=tr.qp_x, qp_relaxed=tr.qp_relaxed,
        lost=lost | diverged, time_to_loss=time_to_loss,  # a diverged seed is lost
    )


def _run_batch(cfg: MCConfig, dist, base_key, seeds, fractions=None):
    """All seeds of a batch in one compiled call: ``vmap`` over chunks of ``cfg.vector_width``
    seeds, ``lax.map`` over the chunks. ``run_batch`` is this function under ``jit`` (``cfg`` static).

    Args:
        cfg: static settings; its ``vector_width`` must divide the batch size.
        dist: the disturbance model's parameters.
        base_key: the run's base PRNG key.
        seeds: (B,) int array of seed indices.
        fractions: optional traced (P,) error sizes (see ``draw_scales``).

    Returns:
        A ``SeedResult`` whose fields have a leading axis of B, row i for ``seeds[i]``.
    """
    if cfg.vector_width == 1:
        return jax.lax.map(lambda i: run_seed(cfg, dist, base_key, i, fractions), seeds)
    # lax.map(batch_size=w) by hand: it cannot reshape zero-size outputs (no parameter error: scales (0,))
    n, w = seeds.shape[0], cfg.vector_width
    out = jax.lax.map(jax.vmap(lambda i: run_seed(cfg, dist, base_key, i, fractions)), seeds.reshape(n // w, w))
    return jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), out)


run_batch = jax.jit(_run_batch, static_argnames=("cfg",))


def shard_seeds(fn, n_replicated: int, n_devices: int):
    """jit(shard_map(fn)) over the first n_devices local devices: fn's first n_replicated arguments
    are passed whole to every device, the rest (and the outputs) split along their leading axis.
    Returns (the sharded function, the NamedSharding for its split arguments)."""
    mesh = jax.sharding.Mesh(np.asarray(jax.local_devices()[:n_devices]), ("seeds",))
    rep, spec = jax.sharding.PartitionSpec(), jax.sharding.PartitionSpec("seeds")
    n_args = len(inspect.signature(fn).parameters)
    in_specs = tuple(rep if i < n_replicated else spec for i in range(n_args))
    sharded = jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=spec, check_vma=False)
    return jax.jit(sharded), jax.sharding.NamedSharding(mesh, spec)


def devices_for(n_runs: int, unit: int = 1, n_devices: int | None = None) -> int:
    """The number of local devices a batch of n_runs is split over (1 when it does not divide)."""
    n_devices = n_devices or len(jax.local_devices())
    return n_devices if n_devices > 1 and n_runs % (n_devices * unit) == 0 else 1


@functools.cache
def sharded_batch(cfg: MCConfig, n_devices: int, with_fractions: bool = False):
    """(jit(shard_map(``run_batch``)) over n_devices, the seeds' NamedSharding): called as
    fn(dist, key, seeds) or, with_fractions, fn(dist, key, fractions, seeds)."""
    if with_fractions:
        return shard_seeds(lambda dist, key, fractions, seeds: _run_batch(cfg, dist, key, seeds, fractions), 3,
                           n_devices)
    return shard_seeds(lambda dist, key, seeds: _run_batch(cfg, dist, key, seeds), 2, n_devices)


def run_batch_sharded(cfg: MCConfig, dist, base_key, seeds, n_devices: int | None = None, fractions=None):
    """``run_batch`` with the seeds split over the local devices (``shard_map``): each device
    runs the same single-seed program on its share, so every seed's row is bit-identical to a
    one-device run. ``len(seeds)`` must be a multiple of n_devices x vector_width."""
    n_devices = n_devices or len(jax.local_devices())
    if n_devices == 1:
        return run_batch(cfg, dist, base_key, seeds, fractions)
    if len(seeds) % (n_devices * cfg.vector_width):
        raise ValueError(f"batch of {len(seeds)} seeds is not a multiple of {n_devices} devices x "
                         f"vector_width {cfg.vector_width}")
    fn, sharding = sharded_batch(cfg, n_devices, fractions is not None)
    seeds = jax.device_put(jnp.asarray(seeds), sharding)
    return fn(dist, base_key, seeds) if fractions is None else fn(dist, base_key, fractions, seeds)


def batches(seed_start: int, n_seeds: int, batch_size: int):
    """(seed array padded to batch_size, number of real seeds) for each batch; one shape, one compile."""
    for lo in range(seed_start, seed_start + n_seeds, batch_size):
        n = min(batch_size, seed_start + n_seeds - lo)
        seeds = np.arange(lo, lo + batch_size)
        seeds[n:] = lo  # padding repeats a real seed; its rows are dropped
        yield seeds, n


def _trace_seed(cfg: MCConfig, dist, base_key, seed, fractions=None) -> closedloop.Trace:
    keys = seed_keys(base_key, seed)
    scales = draw_scales(keys.params, cfg.param_error, fractions)
    plant = perturb(jax.tree.map(jnp.asarray, cfg.vehicle), cfg.param_error, scales)
    return closedloop.simulate_traced(cfg.sim, plant, cfg.vehicle, dist, keys.disturbance)


_traces_jit = jax.jit(lambda cfg, dist, key, seeds: jax.vmap(lambda i: _trace_seed(cfg, dist, key, i))(seeds),
                      static_argnums=0)


def traces(cfg: MCConfig, dist, base_key, seeds) -> closedloop.Trace:
    """Full time series of the given seeds (same draws as ``run_seed``), for figures and --save-traces."""
    return _traces_jit(cfg, dist, base_key, jnp.asarray(seeds))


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
        q = closedloop.qp_data_from_states(sim, np.asarray(res.s)[part], np.asarray(res.v)[part])
        out = check.check_many(q, qp_x.reshape(part.size * steps, -1),
                               np.asarray(res.qp_relaxed)[part].reshape(-1), penalty=sim.qp.penalty)
        errs.append(out["err_inf"].reshape(part.size, steps))
    return np.concatenate(errs)


def ci95_mean(x: np.ndarray) -> tuple[float, float]:
    """Normal-approximation 95 % interval of the mean: mean -+ 1.959964 std / sqrt(n)."""
    n = x.size
    if n < 2:
        return (float("nan"), float("nan"))
    half = 1.959964 * x.std(ddof=1) / np.sqrt(n)
    return (float(x.mean() - half), float(x.mean() + half))


def hist_quantiles(counts: np.ndarray, qs) -> np.ndarray:
    """Per-step quantiles (upper bin edges) from per-step histograms counts (steps, bins)."""
    cum = np.cumsum(counts, axis=1)
    tot = cum[:, -1:]
    out = []
    for q in qs:
        idx = np.argmax(cum >= np.maximum(q * tot, 1e-12), axis=1)
        out.append(HIST_EDGES[np.minimum(idx + 1, HIST_EDGES.size - 1)])
    return np.stack(out, axis=1)


def run_seed_scaled(cfg: MCConfig, dist: DisturbanceParams, base_key, seed, names, scales) -> SeedResult:
    """One seed with given plant scale factors (coefficient ``names[i]`` times ``scales[i]``, not drawn):
    the seed's disturbance key and ``run_seed``'s reduction, for sensitivity designs. ``cfg.param_error`` is unused."""
    plant = perturb(jax.tree.map(jnp.asarray, cfg.vehicle), tuple((n, 0.0) for n in names), scales)
    tr = closedloop.simulate_traced(cfg.sim, plant, cfg.vehicle, dist, seed_keys(base_key, seed).disturbance)
    return reduce_trace(cfg, scales, tr)
