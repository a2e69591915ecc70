"""The thrusters in the loop: controller wrench -> allocation -> thrusters -> plant, at a control rate.

With ``SimConfig.actuators`` set (a dynamic plant only), the sampling period T is split into
``samples`` control samples of h = T / samples (20 Hz by default). At each sample the controller's
law gives a wrench from the state sampled then (zero-order hold: the inner loop and the observer
of ``innerloop`` / ``dob`` run at this rate, not at every RK4 stage); the allocation turns it into
thruster forces (``allocation``); each thruster settles toward what it delivers for that command
with its lag (``thrusters.steady``, ``thrusters.lag``); a fault acts on what the thrusters give; the
plant integrates tau(t) = B f(t) by RK4 over the sample. The observer is driven by the wrench the
controller's model of the thrusters predicts (limits, deadband and lag, the faults it knows of;
not the measured curve), not by the command.

Thrust-aware MPC (``thrust_aware``): the increments u of every stage are kept where the
inversion's wrench M u / T + N(s, v) - delta_hat, at the current state, stays within ``margin``
times each actuated axis' capacity (``thrusters.axis_capacity``); the MPC's velocity bounds are
the vehicle's top speeds (``thrusters.top_speed``). Both are a linearisation at the sampling
instant; the allocation handles what is left.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import allocation, model, plants, qp, thrusters
from auvjax.allocation import Allocator, Knowledge
from auvjax.thrusters import FaultSpec, Thrusters


@functools.cache
def capacity(layout: Thrusters) -> np.ndarray:
    """``thrusters.axis_capacity``, computed once per layout."""
    return thrusters.axis_capacity(layout)


@dataclasses.dataclass(frozen=True)
class Actuators:
    """Static settings of the thrusters in the loop (part of ``SimConfig``)."""

    layout: Thrusters
    allocation: str = "qp"  # allocation.METHODS
    fault: FaultSpec = FaultSpec()
    thrust_aware: bool = True
    control_hz: float = 20.0
    margin: float = 0.8  # share of each axis' capacity the MPC may plan for (thrust-aware)
    windup: float = 1.0  # anti-windup band (``windup_band``) in periods of full thrust (0: v(k-1) = v)
    weights: tuple = (1.0,) * 6  # the allocation QP's W per axis (``allocation.Allocator.weights``)

    def __post_init__(self):
        if self.allocation not in allocation.METHODS:
            raise ValueError(f"allocation must be one of {allocation.METHODS}, got {self.allocation!r}")
        if not self.control_hz > 0:
            raise ValueError(f"control_hz must be > 0, got {self.control_hz!r}")
        if not (0.0 < self.margin <= 1.0):
            raise ValueError(f"margin must be in (0, 1], got {self.margin!r}")
        if self.fault.kind in ("fixed", "thruster") and not 0 <= self.fault.index < self.layout.n:
            raise ValueError(f"--thruster-fault: thruster {self.fault.index} does not exist "
                             f"(the vehicle has {self.layout.n}: 0 .. {self.layout.n - 1})")

    @property
    def allocator(self) -> Allocator:
        return Allocator(self.layout, self.allocation, self.weights)

    @property
    def model_layout(self) -> Thrusters:
        """The controller's model of the thrusters: the layout without its measured curve."""
        return dataclasses.replace(self.layout, curve=(None,) * self.layout.n)

    def samples(self, T: float, substeps: int) -> int:
        """Control samples per period; the RK4 sub-steps must split evenly among them."""
        n = int(round(T * self.control_hz))
        if n < 1 or abs(n - T * self.control_hz) > 1e-9 or substeps % n:
            raise ValueError(f"control_hz {self.control_hz:g} must give a whole number of samples per T = {T:g} s "
                             f"that divides substeps = {substeps}")
        return n


class State(NamedTuple):
    """The thrusters' state in the carry."""

    f: jax.Array  # (n,) each thruster's force (before a fault acts on it)
    f_model: jax.Array  # (n,) the controller's model of it
    f_stuck: jax.Array  # (n,) the force at the fault time (held from then on)
    warm: qp.Warm  # the allocation QP's last solution
    fault: thrusters.Fault


class Period(NamedTuple):
    """What one period of control samples reports (leading axis: sample)."""

    alloc: allocation.Record
    tau_cmd: jax.Array  # (samples, 6) the wrench the law asked for
    tau_model: jax.Array  # (samples, 6) the wrench the controller's model predicts the thrusters give
    shortfall: jax.Array  # (samples,) ||tau_cmd - B f_alloc|| on the actuated axes, N (N m)
    saturated: jax.Array  # (samples, n) a thruster's command at or beyond a limit
    axes: jax.Array  # (samples, 6) per-axis |shortfall| above ``SAT_TOL``


SAT_TOL = 1e-6  # N (N m): an axis whose allocated wrench misses the command by more is saturated


def init(act: Actuators, key, duration: float, dtype) -> State:
    z = jnp.zeros(act.layout.n, dtype)
    fault = thrusters.draw_fault(act.fault, key, act.layout.n, duration)
    fault = thrusters.Fault(*(jnp.asarray(a, dtype) if i in (1, 3) else jnp.asarray(a, jnp.int32)
                              for i, a in enumerate(fault)))
    return State(z, z, z, allocation.init_warm(act.allocator, dtype), fault)


def knowledge(act: Actuators, st: State, t) -> Knowledge:
    """What the allocation knows of the fault at time t: nothing, unless fault-aware and ``delay`` s after it."""
    n, dt = act.layout.n, st.f.dtype
    if not act.fault.aware:
        return allocation.healthy(act.allocator, dt)
    known = (jnp.arange(n) == st.fault.index) & (t >= st.fault.t + act.fault.delay)
    gain = jnp.where(known, jnp.where(st.fault.mode == 2, st.fault.efficiency, 0.0), 1.0).astype(dt)
    stuck = jnp.where(known & (st.fault.mode == 1), st.f_stuck, 0.0).astype(dt)
    return Knowledge(gain, stuck)


def model_wrench(act: Actuators, f_model, know: Knowledge):
    """The wrench the controller's model predicts for its modelled forces and what it knows of the fault."""
    B = jnp.asarray(act.layout.B, f_model.dtype)
    return B @ (f_model * know.gain + know.stuck)


def box_bounds(act: Actuators, mpc_cfg, nominal_p, s, v, dhat):
    """Thrust-aware bounds (6,) on each stage's increment u: M u / T + N(s, v) - dhat within the margin of each
    actuated axis' capacity, intersected with the paper's |u| <= u_max; unactuated axes keep u_max."""
    dt = s.dtype
    cap = jnp.asarray(capacity(act.layout), dt) * act.margin
    M = model.M_diag(nominal_p)
    bias = model.N(nominal_p, s, v) - dhat
    T = mpc_cfg.T
    umax = jnp.asarray(mpc_cfg.u_max, dt)
    lo = jnp.maximum(-umax, T * (-cap[:, 0] - bias) / M)
    hi = jnp.minimum(umax, T * (cap[:, 1] - bias) / M)
    lo = jnp.minimum(lo, hi)  # nothing reachable: hold the closest bound
    mask = np.zeros(6, bool)
    mask[list(act.layout.actuated)] = True
    return jnp.where(mask, lo, -umax), jnp.where(mask, hi, umax)


def windup_band(act: Actuators, mpc_cfg, nominal_p):
    """(6,) how far the variants' v(k-1) (their last command) may run ahead of the measured v: the velocity
    change ``windup`` periods of each axis' capacity give (T cap / M; 0 on an axis the thrusters do not
    produce, where v(k-1) is the measured v). A command the thrusters could not follow does not wind up."""
    cap = jnp.asarray(capacity(act.layout).min(axis=1), nominal_p.m.dtype if hasattr(nominal_p.m, "dtype") else None)
    return act.windup * mpc_cfg.T * cap / model.M_diag(nominal_p)


def top_speed_mpc(act: Actuators, p, mpc_cfg):
    """The MPC settings with the translational velocity bounds at most the speeds the vehicle can hold
    (``thrusters.sustained_speed``: its top speed, within the passive-stability limit of an unactuated
    roll or pitch), and no bound on the rate of a rotation the thrusters do not produce."""
    top = thrusters.sustained_speed(p, act.layout)
    X_max, X_min = list(mpc_cfg.X_max), list(mpc_cfg.X_min)
    for i in range(3):
        if np.isfinite(top[i]):
            X_max[6 + i] = min(X_max[6 + i], float(top[i]))
            X_min[6 + i] = max(X_min[6 + i], -float(top[i]))
    for i in range(3, 6):  # a rate no thruster controls is not the MPC's to bound (its rows would only relax)
        if i not in act.layout.actuated:
            X_max[6 + i], X_min[6 + i] = math.inf, -math.inf
    return dataclasses.replace(mpc_cfg, X_max=tuple(X_max), X_min=tuple(X_min))


def period(act: Actuators, plant_p, T: float, substeps: int, wrench, observe, *, s, v, z, st: State, d, t0,
           sense=None, e=None):
    """One sampling period of control samples.

    Args:
        wrench(t, s, v, z) -> tau: the controller's law at sample time t (since the sampling instant).
        observe(s, v, z, tau_model, h) -> z: the observer's update over a sample (identity without one).
        s, v, z: the plant's pose and velocity, the observer's state, at the sampling instant.
        st: the thrusters' state; d: the disturbance velocity over the period; t0: the instant's time (s).
        sense, e: sensors and filter in the loop (``sensing.Tick`` and its ``sensing.State``), or None: the
            law and the observer then see ``sense.view(e)`` instead of the plant's state, and after each
            sample ``sense.tick`` predicts with the modelled delivered wrench and updates on the sensors.

    Returns:
        (s, v, z, State) at the next instant, and the ``Period`` records; with ``sense`` also the next ``e``
        and the per-sample records of ``sense.tick``.
    """
    n_s = act.samples(T, substeps)
    h = T / n_s
    sub = substeps // n_s
    alloc = act.allocator
    lay, mlay = act.layout, act.model_layout
    B = jnp.asarray(lay.B, s.dtype)

    def sample(c, j):
        s, v, z, st, e = c
        sv, vv = (s, v) if sense is None else sense.view(e)  # what the controller sees
        tj = j.astype(s.dtype) * h
        t_abs = t0 + tj
        tau_c = wrench(tj, sv, vv, z)
        know = knowledge(act, st, t_abs)
        f_c, rec, warm = allocation.allocate(alloc, tau_c, know, st.warm)
        target, target_m = thrusters.steady(lay, f_c), thrusters.steady(mlay, f_c)
        # a stuck thruster holds the lagged force at the fault time itself (within this sample or later)
        f_stuck = jnp.where(t_abs <= st.fault.t, thrusters.lag(lay, st.f, target, jnp.clip(st.fault.t - t_abs, 0.0, h)),
                            st.f_stuck)

        def tau_at(t, s_, v_):
            f = thrusters.faulted(st.fault, thrusters.lag(lay, st.f, target, t), f_stuck, t_abs + t)
            return B @ f

        x = plants.rk4_t(lambda t, x: jnp.concatenate([model.kinematics(x[:6], x[6:]) + plants.drift(d),
                                                       model.acceleration(plant_p, x[:6], x[6:],
                                                                          tau_at(t, x[:6], x[6:]))]),
                         jnp.concatenate([s, v]), h, sub)
        tau_m = model_wrench(act, thrusters.lag(mlay, st.f_model, target_m, 0.5 * h), know)
        z1 = observe(sv, vv, z, tau_m, h)
        e1, erec = (None, None) if sense is None else sense.tick(e, x[:6], x[6:], tau_m, j)
        f1, fm1 = thrusters.lag(lay, st.f, target, h), thrusters.lag(mlay, st.f_model, target_m, h)
        sf, ax = allocation.shortfall(alloc, tau_c, B @ (f_c * know.gain + know.stuck))
        sat = (f_c >= jnp.asarray(lay.f_max, s.dtype) - SAT_TOL) | (f_c <= jnp.asarray(lay.f_min, s.dtype) + SAT_TOL)
        out = Period(rec, tau_c, tau_m, sf, sat, ax > SAT_TOL)
        return (x[:6], x[6:], z1, State(f1, fm1, f_stuck, warm, st.fault), e1), (out, erec)

    (s1, v1, z1, st1, e1), (rec, erec) = jax.lax.scan(sample, (s, v, z, st, e), jnp.arange(n_s))
    if sense is None:
        return s1, v1, z1, st1, rec
    return s1, v1, z1, st1, rec, e1, erec
