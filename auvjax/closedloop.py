"""The closed loop of Algorithm 1: one step function, ``lax.scan`` over steps, one ``jit``."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import actuators, controllers, disturbances, estimator, metrics, mpc, plants, qp, sensing, structure
from auvjax.disturbances import DisturbanceParams
from auvjax.params import FALCON, PAPER_MPC, MPCConfig, VehicleParams
from auvjax.sensors import SensorConfig
from auvjax.trajectories import RASTER, Trajectory

PLANTS = ("kinematic", "dynamic")
INVERSIONS = ("stage", "hold")
CONTROLLERS = controllers.NAMES  # ("paper", "innerloop", "attitude", "dob", "dob_attitude")


# The solver settings for the MPC QPs: ADMM penalty rho = 0.05 instead of the generic 0.1. After 25
# warm-started iterations the guessed active set is then right more often, so a vmapped group runs
# fewer polish rounds. Lower rho guesses too many bounds (more escalations to the larger polish tiers
# and more unconverged QPs). The counts and timings are in docs/performance.md.
MPC_QP = qp.Settings(rho=0.05)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that fixes shapes or code paths (static under ``jit``).

    plant: "kinematic" (the commanded velocity is the velocity) or "dynamic" (eqs 9-13).
    inversion (dynamic plant only): "stage" evaluates eq. (52)'s N(s, v) at the measured
    state at every RK4 stage of the period (continuous dynamic inversion, the default);
    "hold" evaluates it once at the sampling instant and holds tau over the period.

    controller: the controller value (``controllers``: ``Paper``, ``InnerLoop``, ``Attitude``, ``Observed``,
    ``ObservedAttitude``) with its own gains, or its name ("paper", "innerloop", "attitude", "dob",
    "dob_attitude"; ``controllers.named``), which stands for the value with the default gains. "paper" is
    Algorithm 1 as published; the variants (docs/robustness.md) keep the MPC and the solver and change
    what happens around them. A name is replaced by its value when the config is made.
    ``inversion="hold"`` is ``Paper(hold=True)``: either sets both.

    stop_lost_m: 0 (the default) simulates every step. A positive value simulates in chunks of
    ``stop_chunk`` steps (the same ``lax.scan`` of ``step`` inside a ``lax.while_loop``) and skips
    the chunks after the one holding the run's first off-track step (``metrics.off_track`` with
    this threshold, counted from ``stop_after_s``: where it lost the path; ``MCConfig.stop_when_lost``
    sets both to its loss's). Skipped steps record the last simulated pose, held,
    its cross-track error against the moving reference, zero inputs and forces, and converged
    QPs. The loss and its time are those of the full run, and a run that keeps the path is bit
    for bit the full run (tests/test_sensitivity.py); the other statistics of a lost run are not
    the full run's. For designs that count a lost run as the threshold (``sensitivity``): a lost
    run of the paper controller, whose QPs stop converging, costs far more than a tracked one to the
    end (docs/sensitivity.md). Under ``vmap`` the loop runs until every lane is lost.

    sensing: None (the default) or a perfect ``sensors.SensorConfig``: the controller sees the true state
    (today's loop, unchanged). A ``SensorConfig`` that is not perfect (dynamic plant only) puts the sensors
    and the EKF in the loop (``sensing``): the period runs at the sensors' control rate, the MPC, the law,
    the inner loop and the observer use the estimate; ``est_noise`` is the filter's process noise and
    ``est_init`` its initial error. The control rate must equal the thrusters' (``actuators.control_hz``).
    """

    mpc: MPCConfig = PAPER_MPC
    trajectory: Trajectory = RASTER
    plant: str = "kinematic"
    inversion: str = "stage"
    substeps: int = 10
    qp: qp.Settings = MPC_QP
    n_steps: int | None = None  # None: the trajectory's duration / T
    dtype: str = "float64"
    cold_steps: int = 2  # first steps solved with qp.iters_cold (start-up transient, no useful warm start)
    qp_structure: bool = True  # solve with ``structure.operators`` (constant-H MPC QPs); False: dense
    controller: controllers.Controller | str = "paper"  # a name becomes controllers.named(name)
    stop_lost_m: float = 0.0  # > 0: skip the rest of a run once it lost the path (see above)
    stop_chunk: int = 20  # steps simulated between two checks of stop_lost_m
    stop_after_s: float = metrics.T_SKIP  # s: errors above stop_lost_m count from here (``MCConfig.loss_after_s``)
    actuators: actuators.Actuators | None = None  # None: the exact wrench (ideal); thrusters: ``actuators``
    sensing: SensorConfig | None = None  # None or perfect: the true state; otherwise sensors and EKF (``sensing``)
    est_noise: estimator.ProcessNoise = estimator.ProcessNoise()  # the filter's process noise (sensing on)
    est_init: estimator.InitStd = estimator.InitStd()  # the filter's initial error (sensing on)

    def __post_init__(self):
        if self.sensed:
            if self.plant != "dynamic":
                raise ValueError("sensing (sensors and filter in the loop) needs plant='dynamic'")
            sensing.samples(self.sensing, self.mpc.T, self.substeps)
            if self.actuators is not None and abs(self.actuators.control_hz - self.sensing.control_rate) > 1e-9:
                raise ValueError(f"sensing: control_rate {self.sensing.control_rate:g} Hz must equal the thrusters' "
                                 f"control_hz {self.actuators.control_hz:g} Hz")
        if self.actuators is not None:
            if self.plant != "dynamic":
                raise ValueError("actuators (thrusters) need plant='dynamic'")
            self.actuators.samples(self.mpc.T, self.substeps)
        if not self.stop_lost_m >= 0.0:
            raise ValueError(f"stop_lost_m must be >= 0 (0: never stop), got {self.stop_lost_m!r}")
        if self.stop_chunk < 1:
            raise ValueError(f"stop_chunk must be a positive int, got {self.stop_chunk!r}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.inversion not in INVERSIONS:
            raise ValueError(f"inversion must be one of {INVERSIONS}, got {self.inversion!r}")
        self._set_controller()
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be 'float64' or 'float32', got {self.dtype!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be a positive int, got {self.substeps!r}")
        if self.n_steps is not None and self.n_steps < 1:
            raise ValueError(f"n_steps must be a positive int or None, got {self.n_steps!r}")
        if self.qp.iters < 1:
            raise ValueError(f"qp.iters must be a positive int, got {self.qp.iters!r}")

    @property
    def sensed(self) -> bool:
        """Sensors and the filter in the loop (``sensing`` set and not perfect)."""
        return sensing.active(self.sensing)

    @property
    def steps(self) -> int:
        return self.n_steps if self.n_steps is not None else self.trajectory.n_steps(self.mpc.T)

    def _set_controller(self):
        """Replace a name by its value, fold ``inversion`` into ``Paper.hold`` and check the gains."""
        ctrl = self.controller
        if isinstance(ctrl, str):
            if ctrl not in CONTROLLERS:
                raise ValueError(f"controller must be one of {CONTROLLERS}, got {ctrl!r}")
            ctrl = controllers.named(ctrl)
        if not isinstance(ctrl, controllers.VARIANTS):
            raise ValueError(f"controller must be a name in {CONTROLLERS} or a controllers value, got {ctrl!r}")
        if isinstance(ctrl, controllers.Paper):
            ctrl = dataclasses.replace(ctrl, hold=ctrl.hold or self.inversion == "hold")
            object.__setattr__(self, "inversion", "hold" if ctrl.hold else "stage")
        elif self.inversion != "stage":
            raise ValueError(f"controller {ctrl.name!r} needs inversion='stage', got {self.inversion!r}")
        ctrl.validate(self.mpc.T, self.substeps)
        object.__setattr__(self, "controller", ctrl)


class Carry(NamedTuple):
    s: jax.Array  # pose at the sampling instant (the plant's; the controller sees ``sense.est`` when sensed)
    v: jax.Array  # body velocity = v(k-1) of the incremental state (eq. 21) for "paper" (the estimate's when sensed)
    warm: qp.Warm  # last QP solution, shifted before use
    v_cmd: jax.Array  # last command v(k-1) + u(k-1): the incremental state of the variants
    dhat: jax.Array  # "dob": the observer's residual estimate (N, N m); zeros otherwise
    act: actuators.State | None = None  # the thrusters' state (None: ideal actuators)
    sense: sensing.State | None = None  # the filter and the sensors (None: the true state is measured)


class Trace(NamedTuple):
    """Per-step records (leading axis: step k, time t = k T, before the input is applied)."""

    t: jax.Array
    s: jax.Array  # (6,) pose
    v: jax.Array  # (6,) measured body velocity
    pd: jax.Array  # (3,) desired position Y_d(kT)
    cte: jax.Array  # cross-track error, m
    u: jax.Array  # (6,) applied increment u(k) (eq. 50)
    v_cmd: jax.Array  # (6,) v(k) = v(k-1) + u(k)
    tau: jax.Array  # (6,) eq. (52) at the sampling instant, N and N m
    d: jax.Array  # (3,) disturbance velocity over [kT, (k+1)T)
    qp_x: jax.Array  # (6N,) full QP solution (for the ProxSuite check)
    qp_prim_res: jax.Array
    qp_dual_res: jax.Array
    qp_violation: jax.Array
    qp_converged: jax.Array
    qp_polished: jax.Array
    qp_relaxed: jax.Array
    qp_status: jax.Array
    v_prev: jax.Array  # (6,) the MPC's v(k-1) (eq. 21): v for "paper", the previous command otherwise
    dhat: jax.Array  # (6,) "dob": observer estimate of the model residual at kT (zeros otherwise)
    act: ActTrace | None = None  # thrusters on: what they did over the period (None: ideal actuators)
    est: sensing.Record | None = None  # sensing on: estimation errors at (k + 1) T, dropouts (None: perfect)


class ActTrace(NamedTuple):
    """Per-step records of the thrusters (``SimConfig.actuators``)."""

    u_lo: jax.Array  # (6,) thrust-aware lower bound on every stage's increment (-u_max where not aware)
    u_hi: jax.Array  # (6,)
    period: actuators.Period  # per control sample of the period (leading axes: step, sample)
    fault_index: jax.Array  # the seed's failed thruster (-1: none)
    fault_t: jax.Array  # s, its failure time (inf: none)


def _cast(tree, dtype):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), tree)


FAULT_KEY = 2**31 - 1  # fold_in data of a run's fault key (disturbances fold in step indices, far below)


def initial_carry(cfg: SimConfig, key=None) -> Carry:
    """The carry at k = 0; ``key`` (the run's key) draws the thruster fault when ``cfg.actuators`` is set."""
    dtype = jnp.dtype(cfg.dtype)
    n, m = 6 * cfg.mpc.N, mpc.n_rows(cfg.mpc)
    warm = qp.Warm(jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.zeros(m, dtype))
    v0 = jnp.asarray(cfg.mpc.v0, dtype)
    key = jax.random.key(0) if key is None else key
    act = None
    if cfg.actuators is not None:
        act = actuators.init(cfg.actuators, jax.random.fold_in(key, FAULT_KEY), cfg.steps * cfg.mpc.T, dtype)
    s0 = jnp.asarray(cfg.mpc.s0, dtype)
    sense = None
    if cfg.sensed:
        sense = sensing.init(cfg.sensing, key, s0, v0, cfg.est_init, accel=bool(cfg.est_noise.q_a))
    return Carry(s0, v0, warm, v0, jnp.zeros(6, dtype), act, sense)


def build_qp(cfg: SimConfig, s, v_prev, k, box=None) -> qp.QP:
    """The controller's QP (49) at instant k, with the variant's extra cost terms, if any; ``box``: the
    thrust-aware (lo, hi) bounds (6,) on every stage's increment (``actuators.box_bounds``)."""
    q = mpc.build_qp(cfg.mpc, cfg.trajectory, s, v_prev, k, cfg.controller.cost(cfg.mpc))
    if box is None:
        return q
    return q._replace(lb=jnp.tile(box[0], cfg.mpc.N), ub=jnp.tile(box[1], cfg.mpc.N))


def step(cfg: SimConfig, plant_p: VehicleParams, nominal_p: VehicleParams,
         dist: DisturbanceParams, key, carry: Carry, k):
    """One pass of Algorithm 1's loop body at sampling instant k."""
    c = cfg.mpc
    dtype = carry.s.dtype
    t = k.astype(dtype) * c.T
    seen = carry  # line 12: measure X(k) = [s(k); v(k-1)]; sensing on: the filter's estimate
    if cfg.sensed:
        seen = carry._replace(s=carry.sense.est.s, v=carry.sense.est.v)
    s, v = seen.s, seen.v
    ctrl = cfg.controller
    v_prev = ctrl.v_prev(v, seen.v_cmd)  # "paper": the measured v; the variants: the previous command
    act = cfg.actuators
    if act is not None:  # anti-windup: a command the thrusters could not follow is drawn back toward v
        w = actuators.windup_band(act, c, nominal_p)
        v_prev = v + jnp.clip(v_prev - v, -w, w)
    pd = cfg.trajectory(t)
    box = None
    if act is not None and act.thrust_aware:  # the increments the thrusters can deliver, at this state
        box = actuators.box_bounds(act, c, nominal_p, s, v, carry.dhat)
    qpk = build_qp(cfg, s, v_prev, k, box)  # lines 5-6: G, A, B, Abar, Bbar, L, l
    warm = mpc.shift(c, carry.warm)
    cold = cfg.qp._replace(iters=cfg.qp.iters_cold)
    # line 7: QP (49); the start-up QPs (no useful warm start, the input saturated) get the
    # larger ADMM budget (k is the scan index, never batched).
    ops = structure.operators(c, s, cfg.qp) if cfg.qp_structure and ctrl.structured else None
    if cfg.qp.early_exit:  # one compiled solver, the budget traced
        sol = qp.solve(qpk, cfg.qp, warm, ops, budget=jnp.where(k < cfg.cold_steps, cold.iters, cfg.qp.iters))
    else:
        sol = jax.lax.cond(k < cfg.cold_steps, lambda: qp.solve(qpk, cold, warm, ops),
                           lambda: qp.solve(qpk, cfg.qp, warm, ops))
    u = sol.x[:6]  # line 8, eq. (50)
    v_cmd = v_prev + u  # eq. (18)
    ctx = controllers.Context(plant_p, nominal_p, s, v, v_prev, u, carry.dhat, None, c.T, cfg.substeps)
    tau = ctrl.tau0(ctx)  # line 9, eq. (52) (or a variant)
    d = disturbances.velocity(dist, key, k, t)
    ctx = ctx._replace(d=d, tau0=tau)
    act_next, act_out, sense_next, est_out = None, None, None, None
    if cfg.sensed:  # sensors and filter in the loop, at the control rate (``sensing``)
        s_next, v_next, dhat_next, act_next, act_out, sense_next, est_out = _advance_sensed(cfg, ctx, key, carry, k,
                                                                                            t=t, box=box)
    elif cfg.plant == "kinematic":  # line 10
        s_next, v_next, dhat_next = plants.kinematic_step(s, v_cmd, d, c.T, cfg.substeps), v_cmd, carry.dhat
    elif act is None:
        s_next, v_next, dhat_next = ctrl.advance(ctx)
    else:  # controller -> allocation -> thrusters -> plant at the control rate
        s_next, v_next, dhat_next, act_next, act_out = _advance_thrusters(cfg, ctx, carry, t=t, box=box)
    out = Trace(
        t=t, s=carry.s, v=carry.v, pd=pd, cte=metrics.cross_track_error(carry.s[:3], pd), u=u, v_cmd=v_cmd,
        tau=tau, d=d, qp_x=sol.x, qp_prim_res=sol.prim_res, qp_dual_res=sol.dual_res,
        qp_violation=sol.violation, qp_converged=sol.converged, qp_polished=sol.polished,
        qp_relaxed=sol.relaxed, qp_status=sol.status, v_prev=v_prev, dhat=carry.dhat, act=act_out, est=est_out,
    )
    return Carry(s_next, v_next, qp.Warm(sol.x, sol.y_box, sol.y_c), v_cmd, dhat_next, act_next, sense_next), out


def _law(cfg: SimConfig, ctx: controllers.Context):
    """The controller's law at a control sample and its observer's update, as ``actuators.period`` and
    ``sensing.period`` call them."""
    ctrl = cfg.controller

    def wrench(tj, s_, v_, z_):
        return ctrl.wrench(ctx, tj, s_, v_, z_)

    def observe(s_, v_, z_, tau_m, h):
        return ctrl.observe(ctx, s_, v_, z_, tau_m, h)

    return wrench, observe


def _act_record(cfg: SimConfig, carry: Carry, per, box) -> ActTrace:
    umax = jnp.asarray(cfg.mpc.u_max, carry.s.dtype)
    lo, hi = box if box is not None else (-umax, umax)
    return ActTrace(lo, hi, per, carry.act.fault.index, carry.act.fault.t)


def _advance_thrusters(cfg: SimConfig, ctx: controllers.Context, carry: Carry, *, t, box):
    """One period with the thrusters in the loop (``actuators.period``); returns the next (s, v, dhat), the
    thrusters' state and the step's ``ActTrace``."""
    wrench, observe = _law(cfg, ctx)
    s1, v1, z1, st1, per = actuators.period(cfg.actuators, ctx.plant_p, ctx.T, cfg.substeps, wrench, observe,
                                            s=carry.s, v=carry.v, z=cfg.controller.z0(ctx), st=carry.act, d=ctx.d,
                                            t0=t)
    return s1, v1, cfg.controller.dhat_of(ctx, v1, z1), st1, _act_record(cfg, carry, per, box)


def _advance_sensed(cfg: SimConfig, ctx: controllers.Context, key, carry: Carry, k, *, t, box):
    """One period with the sensors and the filter in the loop (``sensing``), ideal actuators or thrusters:
    returns the next (s, v, dhat), the thrusters' state and ``ActTrace`` (None when ideal), the sensing state
    and the step's ``sensing.Record``."""
    n_s = sensing.samples(cfg.sensing, ctx.T, cfg.substeps)
    sense = sensing.Tick(cfg.sensing, ctx.nominal_p, cfg.est_noise, key, ctx.d, k * n_s)
    s_hat = carry.sense.est.s
    e0 = sense.start(carry.sense)
    wrench, observe = _law(cfg, ctx)
    z = cfg.controller.z0(ctx)
    st1, rec = None, None
    if cfg.actuators is None:
        s1, v1, z1, e1, (_, drops) = sensing.period(ctx.plant_p, ctx.T, cfg.substeps, n_s, wrench, observe,
                                                    s=carry.s, v=carry.v, z=z, sense=sense, e=e0, d=ctx.d)
    else:
        s1, v1, z1, st1, per, e1, drops = actuators.period(cfg.actuators, ctx.plant_p, ctx.T, cfg.substeps, wrench,
                                                           observe, s=carry.s, v=carry.v, z=z, st=carry.act, d=ctx.d,
                                                           t0=t, sense=sense, e=e0)
        rec = _act_record(cfg, carry, per, box)
    out = sensing.record(e1, s1, v1, ctx.d, s_hat, drops)
    return s1, v1, cfg.controller.dhat_of(ctx, e1.est.v, z1), st1, rec, e1, out


def simulate_traced(cfg: SimConfig, plant_p: VehicleParams, nominal_p: VehicleParams,
                    dist: DisturbanceParams, key) -> Trace:
    """``simulate`` without its ``jit``: for use inside another traced program (vmap, grad, jit).

    Args:
        cfg: static settings (plant, controller, horizon, solver, steps, dtype).
        plant_p: the simulated plant's coefficients.
        nominal_p: the controller's (and the inversion's) model coefficients.
        dist: the disturbance model's parameters.
        key: PRNG key of the random disturbance (and, folded, of the thruster fault, the sensors and the filter).

    Returns:
        A ``Trace`` with a leading axis of ``cfg.steps`` (step k, time k T); with
        ``cfg.stop_lost_m`` > 0 the steps after a loss are held records (see ``SimConfig``).
    """
    dtype = jnp.dtype(cfg.dtype)
    plant_p, nominal_p, dist = _cast(plant_p, dtype), _cast(nominal_p, dtype), _cast(dist, dtype)

    def body(carry, k):
        return step(cfg, plant_p, nominal_p, dist, key, carry, k)

    if cfg.stop_lost_m == 0.0:
        _, trace = jax.lax.scan(body, initial_carry(cfg, key), jnp.arange(cfg.steps))
        return trace

    # chunks of steps: the same scan of ``step`` inside a while loop that ends once the run is lost
    n, w = cfg.steps, cfg.stop_chunk
    n_chunks = -(-n // w)
    ks = jnp.arange(n_chunks * w).reshape(n_chunks, w)
    c0 = initial_carry(cfg, key)
    tmpl = jax.eval_shape(lambda: body(c0, ks[0, 0]))[1]
    buf = jax.tree.map(lambda a: jnp.zeros((n_chunks, w) + a.shape, a.dtype), tmpl)

    def chunk(state):
        i, c, _, buf = state
        c, tr = jax.lax.scan(body, c, ks[i])
        lost = jnp.any(metrics.off_track(tr.t, tr.s, tr.cte, cfg.stop_lost_m, cfg.stop_after_s) & (ks[i] < n))
        buf = jax.tree.map(lambda b, a: b.at[i].set(a), buf, tr)
        return i + 1, c, lost, buf

    i, c, _, buf = jax.lax.while_loop(lambda st: (st[0] < n_chunks) & ~st[2], chunk,
                                      (jnp.zeros((), jnp.int32), c0, jnp.zeros((), bool), buf))
    held = jax.vmap(jax.vmap(lambda k: _held(cfg, c, k, tmpl)))(ks)  # skipped chunks: the last pose held
    skipped = jnp.arange(n_chunks) >= i
    buf = jax.tree.map(lambda b, h: jnp.where(skipped.reshape((-1,) + (1,) * (b.ndim - 1)), h, b), buf, held)
    return jax.tree.map(lambda b: b.reshape((n_chunks * w,) + b.shape[2:])[:n], buf)


def _held(cfg: SimConfig, c: Carry, k, tmpl: Trace) -> Trace:
    """The record of a skipped step k of a stopped run (``SimConfig.stop_lost_m``): the held pose c.s
    and its error against the moving reference; zeros where ``step`` records inputs, forces and QP
    data; QPs converged."""
    zeros = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), tmpl)
    t = k.astype(c.s.dtype) * cfg.mpc.T
    pd = cfg.trajectory(t)
    return zeros._replace(t=t, s=c.s, v=c.v, pd=pd, cte=metrics.cross_track_error(c.s[:3], pd), v_cmd=c.v_cmd,
                          qp_converged=jnp.ones_like(zeros.qp_converged), v_prev=c.v, dhat=c.dhat)


_simulate_jit = jax.jit(simulate_traced, static_argnames=("cfg",))


def simulate(cfg: SimConfig = SimConfig(), plant_p: VehicleParams = FALCON,
             nominal_p: VehicleParams = FALCON, dist: DisturbanceParams = DisturbanceParams(),
             key=None) -> Trace:
    """Run one closed loop (jitted, ``cfg`` static).

    Args:
        cfg: static settings (plant, controller, horizon, solver, steps, dtype).
        plant_p: the simulated plant's coefficients.
        nominal_p: the controller's (and the inversion's) model coefficients.
        dist: the disturbance model's parameters.
        key: PRNG key of the random disturbance; None means ``jax.random.key(0)``.

    Returns:
        The run's ``Trace`` (leading axis: step k, ``cfg.steps`` of them).
    """
    if key is None:
        key = jax.random.key(0)
    return _simulate_jit(cfg, plant_p, nominal_p, dist, key)


def _qp_data(cfg: SimConfig, s, v_prev, k):
    return jax.vmap(lambda s_, v_, k_: build_qp(cfg, s_, v_, k_))(s, v_prev, k)


_qp_data_jit = jax.jit(_qp_data, static_argnames=("cfg",))


def qp_data(cfg: SimConfig, trace: Trace) -> qp.QP:
    """The QPs the solver was given in a run, rebuilt from the recorded states (leading axis: step).

    ``build_qp`` is a pure function of (s, v(k-1), k) and the static ``cfg`` (which selects the
    variant's cost), so this is exactly the solver's data; v(k-1) is ``trace.v_prev``.

    Args:
        cfg: the ``SimConfig`` the run was made with.
        trace: the run's ``Trace`` (``simulate``); its ``s`` and ``v_prev`` are used.

    Returns:
        A ``qp.QP`` whose fields have a leading axis of steps, entry k the QP of step k.
    """
    k = jnp.arange(trace.t.shape[0])
    return _qp_data_jit(cfg, trace.s, trace.v_prev, k)


def _qp_data_box(cfg: SimConfig, s, v_prev, k, lo, hi):
    return jax.vmap(lambda s_, v_, k_, lo_, hi_: build_qp(cfg, s_, v_, k_, (lo_, hi_)))(s, v_prev, k, lo, hi)


_qp_data_box_jit = jax.jit(_qp_data_box, static_argnames=("cfg",))


def qp_data_from_states(cfg: SimConfig, s, v_prev, box=None) -> qp.QP:
    """``qp_data`` from the recorded (steps, 6) poses and MPC states v(k-1) (``Trace.v_prev``) of one
    run, or (runs, steps, 6) of several: their QPs in one call, run-major (leading axis runs x steps).
    ``box``: the thrust-aware increment bounds (``ActTrace.u_lo``, ``u_hi``), shaped like s.
    The run count is padded to a power of two, so a few compiled shapes serve any number."""
    s, v_prev = np.asarray(s), np.asarray(v_prev)
    steps = s.shape[-2]
    s, v_prev = s.reshape(-1, steps, 6), v_prev.reshape(-1, steps, 6)
    runs = s.shape[0]
    pad = np.resize(np.arange(runs), 1 << (runs - 1).bit_length())  # repeats of real runs, sliced off
    k = np.tile(np.arange(steps), pad.size)
    flat = [jnp.asarray(s[pad].reshape(-1, 6)), jnp.asarray(v_prev[pad].reshape(-1, 6)), jnp.asarray(k)]
    if box is None:
        q = _qp_data_jit(cfg, *flat)
    else:
        lo, hi = (np.asarray(a).reshape(-1, steps, 6)[pad].reshape(-1, 6) for a in box)
        q = _qp_data_box_jit(cfg, *flat, jnp.asarray(lo), jnp.asarray(hi))
    return qp.QP(*(a[:runs * steps] for a in q))
