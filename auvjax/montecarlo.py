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
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import check, closedloop, metrics
from auvjax.disturbances import DisturbanceParams

# the --param-error groups and spec parser live in params (no JAX import); re-exported here
from auvjax.params import FALCON, GROUPS, OFFSET_OF, PERTURBABLE, VehicleParams, parse_param_error  # noqa: F401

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
    ``loss_after_s`` moves the 5 s: a path slowed by a time scale S (``trajectories.time_scaled``) is given
    T_SKIP / S, its start-up transient (closing the initial offset at the slower speeds) scaled with it.
    """

    sim: closedloop.SimConfig = closedloop.SimConfig()
    param_error: tuple[tuple[str, float], ...] = ()  # from parse_param_error
    vector_width: int = 1
    loss_threshold_m: float = 5.0
    vehicle: VehicleParams = FALCON  # the nominal model; each seed's plant perturbs it by param_error
    loss_after_s: float = metrics.T_SKIP  # s: losses count from here (a slowed path: T_SKIP / its time scale)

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
    """Independent uniform draws, one per name of ``param_error``: the scale factor 1 + U(-e, e) of a
    coefficient, the offset U(-e, e) (m) of a ``params.OFFSETS`` name.

    ``fractions``: a traced (P,) array of the e's replacing ``param_error``'s (whose names stay),
    so a sweep over error sizes compiles once; seed i then draws the same U(-1, 1) at every size.
    The offsets (last in ``param_error``) draw from their own key, so a spec without them draws
    exactly what it drew before they existed.
    """
    if not param_error:
        return jnp.zeros((0,))
    e = jnp.asarray([frac for _, frac in param_error]) if fractions is None else fractions
    n_off = sum(name in OFFSET_OF for name, _ in param_error)
    n_rel = len(param_error) - n_off
    if any(name in OFFSET_OF for name, _ in param_error[:n_rel]):
        raise ValueError("param_error: the offsets must come last (params.parse_param_error's order)")
    u = jax.random.uniform(key, (n_rel,), minval=-1.0, maxval=1.0)
    if not n_off:
        return 1.0 + e * u
    u_off = jax.random.uniform(jax.random.fold_in(key, 1), (n_off,), minval=-1.0, maxval=1.0)
    return jnp.concatenate([1.0 + e[:n_rel] * u, e[n_rel:] * u_off])


def perturb(p: VehicleParams, param_error, scales) -> VehicleParams:
    """The plant of one draw: each coefficient times its scale, then each offset added to its centre."""
    names = [name for name, _ in param_error]
    p = p._replace(**{n: getattr(p, n) * scales[i] for i, n in enumerate(names) if n not in OFFSET_OF})
    return p._replace(**{OFFSET_OF[n]: getattr(p, OFFSET_OF[n]) + scales[i] for i, n in enumerate(names)
                         if n in OFFSET_OF})


class SeedResult(NamedTuple):
    scales: jax.Array  # (P,) drawn scale factors (offsets in m for params.OFFSETS names)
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
    s: jax.Array  # the MPC's s(k): the plant's pose, or the filter's estimate when sensing is on
    v: jax.Array  # the MPC's v(k-1) (``Trace.v_prev``; the measured velocity for the paper controller)
    qp_x: jax.Array
    qp_relaxed: jax.Array
    lost: jax.Array  # bool: lost the path (``MCConfig.loss_threshold_m``; diverged seeds are lost)
    time_to_loss: jax.Array  # s, time of the first lost step; NaN when never lost
    thrusters: ThrusterResult | None = None  # thrusters on (``SimConfig.actuators``); None: ideal actuators
    sensing: SensingResult | None = None  # sensors and filter on (``SimConfig.sensing``); None: perfect sensing


class SensingResult(NamedTuple):
    """A run's estimation statistics (``sensing.Record``, one sample per step at t = (k + 1) T, all steps)."""

    est_rmse_pos_m: jax.Array  # sqrt(mean ||p_hat - p||^2)
    est_rmse_att_rad: jax.Array  # sqrt(mean ||wrap(att_hat - att)||^2)
    est_rmse_vel_mps: jax.Array  # sqrt(mean ||v_lin_hat - v_lin||^2)
    est_rmse_rate_radps: jax.Array  # sqrt(mean ||w_hat - w||^2)
    nees_mean: jax.Array  # mean over steps of the 18-state NEES (degrees of freedom: nees_dim)
    nees_in_bounds_fraction: jax.Array  # fraction of steps inside the per-step 95 % chi-square bounds
    dvl_dropouts: jax.Array  # DVL samples due and dropped over the run
    fix_dropouts: jax.Array  # position fixes due and dropped over the run


class ThrusterResult(NamedTuple):
    """A run's thruster statistics and what the ProxSuite check of its allocation QPs needs."""

    failed_thruster: jax.Array  # -1: none
    fault_time: jax.Array  # s (inf: none)
    shortfall_max: jax.Array  # the largest ||tau_cmd - B f|| over the actuated axes, N (N m)
    saturated_fraction: jax.Array  # the fraction of control samples with some thruster at a limit
    axis_saturated_fraction: jax.Array  # (6,) per axis, the fraction of control samples it fell short
    # series (steps, ...): the thrust-aware MPC box and the allocation QPs (steps, samples, ...)
    u_lo: jax.Array
    u_hi: jax.Array
    alloc: object  # ``allocation.Record`` with leading axes (steps, samples)


def loss(tr: closedloop.Trace, threshold_m: float, after_s: float = metrics.T_SKIP):
    """(lost, time_to_loss_s) of one run: the first step with t >= ``after_s`` (``metrics.T_SKIP``) and a
    cross-track error above ``threshold_m``, or any step outside the sane envelope."""
    bad = metrics.off_track(tr.t, tr.s, tr.cte, threshold_m, after_s)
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
    lost, time_to_loss = loss(tr, cfg.loss_threshold_m, cfg.loss_after_s)
    res = SeedResult(
        scales=scales, cte_mean=st.mean, cte_max=st.max, cte_min=st.min, cte_rms=st.rms,
        cte_final=st.final, qp_residual_max=jnp.max(jnp.maximum(tr.qp_prim_res, tr.qp_dual_res)),
        relaxed_steps=jnp.sum(tr.qp_relaxed), not_converged_steps=jnp.sum(~tr.qp_converged),
        diverged=diverged, cte_bins=bins, s=tr.s, v=tr.v_prev, qp_x=tr.qp_x, qp_relaxed=tr.qp_relaxed,
        lost=lost | diverged, time_to_loss=time_to_loss,  # a diverged seed is lost
        thrusters=None if tr.act is None else _thruster_result(tr.act),
        sensing=None if tr.est is None else _sensing_result(tr.est),
    )
    if tr.est is not None:  # the QPs were built on the estimate
        res = res._replace(s=tr.est.s_hat)
    return res


def _sensing_result(e) -> SensingResult:
    def rms(x):
        return jnp.sqrt(jnp.mean(x**2))

    return SensingResult(
        est_rmse_pos_m=rms(e.err_pos), est_rmse_att_rad=rms(e.err_att), est_rmse_vel_mps=rms(e.err_vel),
        est_rmse_rate_radps=rms(e.err_rate), nees_mean=jnp.mean(e.nees),
        nees_in_bounds_fraction=jnp.mean(e.nees_in.astype(e.nees.dtype)), dvl_dropouts=jnp.sum(e.dvl_dropouts),
        fix_dropouts=jnp.sum(e.fix_dropouts))


def _thruster_result(a: closedloop.ActTrace) -> ThrusterResult:
    per = a.period
    return ThrusterResult(
        failed_thruster=a.fault_index[0], fault_time=a.fault_t[0], shortfall_max=jnp.max(per.shortfall),
        saturated_fraction=jnp.mean(jnp.any(per.saturated, axis=-1)),
        axis_saturated_fraction=jnp.mean(per.axes, axis=(0, 1)), u_lo=a.u_lo, u_hi=a.u_hi, alloc=per.alloc)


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


# --- the Monte Carlo study: batches of seeds through the run store, and its tables -------------------------------

# SeedResult fields that are per-step series: reduced (cte_bins) or checked (the rest), not saved
SERIES = ("cte_bins", "s", "v", "qp_x", "qp_relaxed")
THRUSTER_SERIES = ("u_lo", "u_hi", "alloc")
THRUSTER_METRICS = ("shortfall_max", "saturated_fraction", "alloc_check_max_err")
SENSING_METRICS = ("est_rmse_pos_m", "est_rmse_att_rad", "est_rmse_vel_mps", "est_rmse_rate_radps", "nees_mean",
                   "nees_in_bounds_fraction", "dvl_dropouts", "fix_dropouts")
CHECK_DIGITS = 12  # ProxSuite check errors are kept to 1e-12 (the reference is solved to eps_abs 1e-12)
SUMMARY_METRICS = ("cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m", "qp_residual_max",
                   "qp_check_max_err", "state_limit_relaxed_steps", "qp_not_converged_steps")


class Study(NamedTuple):
    """A Monte Carlo study's batches and how they were obtained (``run_study``)."""

    batches: list  # ``batch_arrays`` of every batch, in seed order (with the ProxSuite check)
    first_batch_s: float | None  # wall time of the first batch computed here, compile included
    n_loaded: int  # batches loaded from an earlier run instead of computed
    paths_s: np.ndarray | None  # (k_paths, steps + 1, 6) poses of the first seeds, when computed here


def study_batch_size(n_seeds: int, batch_size: int, vector_width: int, n_devices: int) -> int:
    """Seeds per compiled call: ``batch_size``, but no more than the run needs, rounded up to a
    multiple of the devices x the vector width (one shape, one compile)."""
    size = min(batch_size, -(-n_seeds // vector_width) * vector_width)
    unit = n_devices * vector_width
    return -(-size // unit) * unit


def run_study(cfg: MCConfig, dist: DisturbanceParams, base_key, seed_start: int, n_seeds: int, batch_size: int,
              n_check: int, store, *, saved=(), k_paths: int = 3, process_id: int = 0, num_processes: int = 1,
              progress=None) -> Study:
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

    Returns:
        ``Study``.
    """
    from auvjax import study

    n_bins = HIST_EDGES.size - 1
    steps = cfg.sim.steps
    size = study_batch_size(n_seeds, batch_size, cfg.vector_width, len(jax.local_devices()))
    share = [study.Batch(int(seeds[0]), seeds, n) for i, (seeds, n) in enumerate(batches(seed_start, n_seeds, size))
             if i % num_processes == process_id]
    first, paths = [], []

    def compute(bt):
        tb = time.time()
        res = jax.tree.map(np.asarray, run_batch_sharded(cfg, dist, base_key, jnp.asarray(bt.seeds)))
        first.append(time.time() - tb)
        b = batch_arrays(res, bt.seeds, bt.n, steps, n_bins)
        if bt.key == seed_start and bt.n >= k_paths:
            paths.append(res.s[:k_paths].copy())
        idx = [i for i in range(bt.n) if bt.seeds[i] - seed_start < n_check and not b["diverged"][i]]

        def check_batch():
            err = check_runs(cfg.sim, res, idx)
            b["check_seed"] = b["seed"][np.asarray(idx, dtype=np.int64)]
            # to 1e-12, the reference's own accuracy (eps_abs): ProxSuite's last bits depend on its
            # memory layout, which differs between processes; a resumed run must give the same tables
            b["check_err"] = np.round(err, CHECK_DIGITS)
            if res.thrusters is not None:
                b["alloc_check_err"] = np.round(check_alloc_runs(cfg.sim, res, idx), CHECK_DIGITS)

        return b, (check_batch if idx else None)

    done, n_loaded = study.run_batches(
        share, compute, store, saved, progress=progress,
        valid=lambda b: b["hist"].shape == (steps, n_bins) and "lost" in b)  # older files lack the loss fields
    if num_processes > 1:
        from auvjax import runstore

        done = runstore.gather(done)  # every process's batches, on every process
    return Study([done[lo] for lo in sorted(done)], first[0] if first else None, n_loaded, paths[0] if paths else None)


def batch_arrays(res: SeedResult, seeds, n: int, steps: int, n_bins: int) -> dict:
    """What the tables need from one computed batch (rows [:n] are real seeds): every per-seed
    field of ``SeedResult``, the seeds, and the per-step histogram of the seeds that did not diverge."""
    b = {f: np.asarray(getattr(res, f))[:n] for f in res._fields if f not in SERIES + ("thrusters", "sensing")}
    if res.sensing is not None:
        b.update({f"sen_{f}": np.asarray(getattr(res.sensing, f))[:n] for f in res.sensing._fields})
    if res.thrusters is not None:
        th = res.thrusters
        b.update({f"thr_{f}": np.asarray(getattr(th, f))[:n] for f in th._fields if f not in THRUSTER_SERIES})
        b["alloc_check_err"] = np.zeros((0, steps, np.asarray(th.alloc.x).shape[2]))
    b["seed"] = np.asarray(seeds[:n], dtype=np.int64)
    hist = np.zeros((steps, n_bins), dtype=np.int64)
    for i in range(n):
        if not b["diverged"][i]:
            np.add.at(hist, (np.arange(steps), res.cte_bins[i]), 1)
    b["hist"] = hist
    b["check_seed"] = np.zeros(0, dtype=np.int64)  # filled by the ProxSuite check
    b["check_err"] = np.zeros((0, steps))
    return b


def seed_table(batches, names):
    """per_seed.csv: one row per seed; a diverged seed keeps its inputs and QP counts, its metrics stay empty."""
    import pandas as pd

    nan = float("nan")
    rows = []
    for b in batches:
        err_max = {int(s): float(e.max()) for s, e in zip(b["check_seed"], b["check_err"])}
        for i, seed in enumerate(b["seed"].tolist()):
            div = bool(b["diverged"][i])
            row = {"seed": seed}
            row.update({(f"{nm}_m" if nm in OFFSET_OF else f"scale_{nm}"): float(b["scales"][i, j])
                        for j, nm in enumerate(names)})
            for col, key in (("cte_mean_m", "cte_mean"), ("cte_max_m", "cte_max"), ("cte_min_m", "cte_min"),
                             ("cte_rms_m", "cte_rms"), ("cte_final_m", "cte_final"),
                             ("qp_residual_max", "qp_residual_max")):
                row[col] = nan if div else float(b[key][i])
            row["qp_check_max_err"] = err_max.get(seed, nan)
            row["state_limit_relaxed_steps"] = int(b["relaxed_steps"][i])
            row["qp_not_converged_steps"] = int(b["not_converged_steps"][i])
            row["diverged"] = div
            row["lost"] = bool(b["lost"][i])
            row["time_to_loss_s"] = float(b["time_to_loss"][i])  # NaN (empty) when never lost
            if "thr_shortfall_max" in b:
                row.update(_thruster_row(b, i, seed))
            if "sen_nees_mean" in b:
                row.update(_sensing_row(b, i))
            rows.append(row)
    return pd.DataFrame(rows)


def _thruster_row(b, i, seed) -> dict:
    from auvjax.thrusters import AXES

    alloc_err = {int(s): float(e.max()) for s, e in zip(b["check_seed"], b["alloc_check_err"])}
    ft = float(b["thr_fault_time"][i])
    row = {"failed_thruster": int(b["thr_failed_thruster"][i]), "fault_time_s": ft if np.isfinite(ft) else float("nan"),
           "shortfall_max": float(b["thr_shortfall_max"][i]),
           "saturated_fraction": float(b["thr_saturated_fraction"][i])}
    row.update({f"saturated_fraction_{a}": float(b["thr_axis_saturated_fraction"][i, j]) for j, a in enumerate(AXES)})
    row["alloc_check_max_err"] = alloc_err.get(seed, float("nan"))
    return row


def _sensing_row(b, i) -> dict:
    from auvjax import sensing

    row = {m: float(b[f"sen_{m}"][i]) for m in SENSING_METRICS if m not in ("dvl_dropouts", "fix_dropouts")}
    row["nees_dim"] = sensing.NEES_DIM
    row.update({m: int(b[f"sen_{m}"][i]) for m in ("dvl_dropouts", "fix_dropouts")})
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
    lo, hi = ci95_mean(x)
    return dict(metric=name, n=x.size, mean=x.mean(), std=x.std(ddof=1) if x.size > 1 else float("nan"),
                min=x.min(), p05=np.quantile(x, 0.05), p50=np.quantile(x, 0.5), p95=np.quantile(x, 0.95),
                max=x.max(), ci95_low=lo, ci95_high=hi)


def check_summary(batches, tol: float) -> dict:
    """The ProxSuite check over a study's batches: QPs and seeds checked, max and p99 error, count over ``tol``;
    with thrusters, the allocation QPs' as ``allocation``."""
    out = _err_summary([b["check_err"] for b in batches], tol)
    out = dict(n_qps_checked=out.pop("n_qps_checked"), n_seeds_checked=int(sum(b["check_seed"].size for b in batches)),
               **out)
    if batches and "alloc_check_err" in batches[0]:
        out["allocation"] = _err_summary([b["alloc_check_err"] for b in batches], tol)
    return out


def _err_summary(parts, tol: float) -> dict:
    errs = np.concatenate([np.zeros(0)] + [e.reshape(-1) for e in parts])
    return dict(n_qps_checked=int(errs.size), tolerance=tol, max_err=float(errs.max()) if errs.size else None,
                p99_err=float(np.quantile(errs, 0.99)) if errs.size else None, n_over_tolerance=int((errs > tol).sum()))


def cte_time_table(batches, T: float):
    """cte_time.csv: the 5/50/95 % quantiles of the cross-track error at each step over the seeds that
    did not diverge (from the per-step histograms)."""
    import pandas as pd

    hist = np.sum([b["hist"] for b in batches], axis=0)
    q = hist_quantiles(hist, (0.05, 0.5, 0.95))
    return pd.DataFrame({"t_s": np.arange(hist.shape[0]) * T, "cte_p05_m": q[:, 0], "cte_p50_m": q[:, 1],
                         "cte_p95_m": q[:, 2]})
