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

from auvjax import closedloop, metrics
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
    stop_when_lost: bool = False  # skip the rest of a run once it is lost (``run_sim``)

    def __post_init__(self):
        if self.vector_width < 1:
            raise ValueError(f"vector_width must be a positive int, got {self.vector_width!r}")
        if not self.loss_threshold_m > 0:
            raise ValueError(f"loss_threshold_m must be positive, got {self.loss_threshold_m!r}")
        if self.sim.stop_lost_m > 0:
            raise ValueError("a Monte Carlo run stops at its own loss: set MCConfig.stop_when_lost, "
                             "not sim.stop_lost_m")

    @property
    def run_sim(self) -> closedloop.SimConfig:
        """The closed loop each seed runs: ``sim``, stopped once lost (``SimConfig.stop_lost_m``) at this
        config's loss (threshold and ``loss_after_s``) where ``stop_when_lost``."""
        if not self.stop_when_lost:
            return self.sim
        return dataclasses.replace(self.sim, stop_lost_m=self.loss_threshold_m, stop_after_s=self.loss_after_s)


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


def error_sizes(param_error):
    """``param_error``'s sizes as the traced ``fractions`` of ``run_batch``: the same draws and, on the main
    job's runs, the same rows bit for bit (tests/test_montecarlo.py); one program then also runs the nominal
    vehicle (sizes 0). None without errors."""
    return jnp.asarray([frac for _, frac in param_error]) if param_error else None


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
    cmd_jitter: jax.Array  # RMS change of a thruster's command per control sample over its f_max, thrusters' mean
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
        thrusters=None if tr.act is None else _thruster_result(tr.act, cfg.sim.actuators.layout),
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


def _thruster_result(a: closedloop.ActTrace, layout) -> ThrusterResult:
    per = a.period
    return ThrusterResult(
        failed_thruster=a.fault_index[0], fault_time=a.fault_t[0], shortfall_max=jnp.max(per.shortfall),
        saturated_fraction=jnp.mean(jnp.any(per.saturated, axis=-1)),
        axis_saturated_fraction=jnp.mean(per.axes, axis=(0, 1)), cmd_jitter=command_jitter(per.alloc.x, layout.f_max),
        u_lo=a.u_lo, u_hi=a.u_hi, alloc=per.alloc)


def command_jitter(x, f_max):
    """The jitter on a run's thruster commands: per thruster, the RMS of the change of its allocated force
    from one control sample to the next over its forward limit f_max; the mean over the thrusters.
    x: (steps, samples, n) the commands in time order."""
    x = x.reshape(-1, x.shape[-1])
    return jnp.mean(jnp.sqrt(jnp.mean(jnp.diff(x, axis=0) ** 2, axis=0)) / jnp.asarray(f_max, x.dtype))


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
    return closedloop.simulate_traced(cfg.run_sim, plant, cfg.vehicle, dist, keys.disturbance)


_traces_jit = jax.jit(lambda cfg, dist, key, seeds: jax.vmap(lambda i: _trace_seed(cfg, dist, key, i))(seeds),
                      static_argnums=0)


def traces(cfg: MCConfig, dist, base_key, seeds) -> closedloop.Trace:
    """Full time series of the given seeds (same draws as ``run_seed``), for figures and --save-traces."""
    return _traces_jit(cfg, dist, base_key, jnp.asarray(seeds))


def run_seed_scaled(cfg: MCConfig, dist: DisturbanceParams, base_key, seed, names, scales) -> SeedResult:
    """One seed with given plant scale factors (coefficient ``names[i]`` times ``scales[i]``, not drawn):
    the seed's disturbance key and ``run_seed``'s reduction, for sensitivity designs. ``cfg.param_error`` is unused."""
    plant = perturb(jax.tree.map(jnp.asarray, cfg.vehicle), tuple((n, 0.0) for n in names), scales)
    tr = closedloop.simulate_traced(cfg.run_sim, plant, cfg.vehicle, dist, seed_keys(base_key, seed).disturbance)
    return reduce_trace(cfg, scales, tr)


