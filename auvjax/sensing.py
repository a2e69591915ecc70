"""Sensors and the state estimator in the closed loop (issue 31, item 3).

With ``SimConfig.sensing`` set to a ``sensors.SensorConfig`` that is not perfect (dynamic plant), each
sampling period T runs at the sensors' control rate (``control_rate``, 20 Hz by default: T / h samples
of h = 1 / control_rate): at every sample the controller's law, the inner loop and the ``dob`` observer
see the filter's estimate (s_hat, v_hat), not the plant's state; the wrench is held over the sample
(zero-order hold) while the plant integrates; then the filter predicts over the sample with that wrench
(thrusters on: the delivered wrench the controller's model of the thrusters predicts) and the sensors
measure the true state at the end of the sample, which the filter takes in (``Tick.tick``). The MPC at
the sampling instant uses the estimate, already updated with that instant's samples. Where the filter models the
water as redrawn each period (``ProcessNoise.redraw``), ``Tick.start`` resets its water velocity at the
instant, before sample 0.

Ticks: the sample j of period k ends at tick n = k T / h + j + 1, the tick index handed to
``sensors.measure``. Tick 0 is not sampled: the filter starts from its prior (``estimator.init`` with one
draw of its initial error), so the first fix (1 Hz) arrives at tick 20.

Keys: the sensors draw from ``fold_in(run_key, SENSOR_KEY)``, the filter's initial error from
``fold_in(run_key, FILTER_KEY)`` (the thruster fault uses 2**31 - 1; the disturbances fold in step
indices, far below), so a seed's samples do not depend on its batch.

The statistics (``Record``) are taken at the end of each period, t = (k + 1) T, against the true state,
the sensors' gyro bias and the water velocity d of the period that just ended: e = x_hat - x over the 18
states of the filter, the NEES e^T P^-1 e (18 degrees of freedom) and whether it lies inside its
per-step two-sided 95 % chi-square interval (``estimator.nees_bounds(18)``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax import estimator, plants, sensors
from auvjax.estimator import EstState, InitStd, ProcessNoise
from auvjax.sensors import SensorConfig, SensorState

SENSOR_KEY = 2**31 - 2  # fold_in data of a run's sensor key
FILTER_KEY = 2**31 - 3  # fold_in data of a run's filter key (its initial error)
NEES_DIM = estimator.N_STATE


class State(NamedTuple):
    """The carry's sensing stage: the filter and the sensors' own state."""

    est: EstState
    sens: SensorState


class Record(NamedTuple):
    """Per step k, at t = (k + 1) T (the end of the period): estimation errors and sensor dropouts."""

    s_hat: jax.Array  # (6,) the estimate the MPC used at kT
    err_pos: jax.Array  # m, ||p_hat - p||
    err_att: jax.Array  # rad, ||wrap(att_hat - att)||
    err_vel: jax.Array  # m/s, ||v_lin_hat - v_lin||
    err_rate: jax.Array  # rad/s, ||w_hat - w||
    nees: jax.Array  # e^T P^-1 e over the 18 states
    nees_in: jax.Array  # bool: inside the per-step 95 % chi-square interval of NEES_DIM
    dvl_dropouts: jax.Array  # int: DVL samples due over the period and dropped
    fix_dropouts: jax.Array  # int: position fixes due over the period and dropped


def active(cfg: SensorConfig | None) -> bool:
    """Whether ``cfg`` puts sensors and the filter in the loop (None and ``perfect``: today's loop)."""
    return cfg is not None and not cfg.perfect


def samples(cfg: SensorConfig, T: float, substeps: int) -> int:
    """Control samples per period; the RK4 sub-steps must split evenly among them."""
    n = int(round(T * cfg.control_rate))
    if n < 1 or abs(n - T * cfg.control_rate) > 1e-9 or substeps % n:
        raise ValueError(f"sensing: control_rate {cfg.control_rate:g} Hz must give a whole number of samples per "
                         f"T = {T:g} s that divides substeps = {substeps}")
    return n


def init(cfg: SensorConfig, key, s0, v0, std: InitStd = InitStd(), accel: bool = False) -> State:
    """The stage at k = 0 for the run's ``key``: the sensors' per-seed draws, the filter's prior (with
    ``accel``, the acceleration-bias states, ``estimator.with_accel_bias``)."""
    sens = sensors.init(cfg, jax.random.fold_in(key, SENSOR_KEY), s0.dtype)
    est = estimator.init(s0, v0, std, key=jax.random.fold_in(key, FILTER_KEY), accel=accel)
    return State(est, sens)


@dataclasses.dataclass(frozen=True)
class Tick:
    """The sensing stage over one period (built inside ``closedloop.step``; holds traced values)."""

    cfg: SensorConfig
    nominal_p: object
    q: ProcessNoise
    key: jax.Array  # the run's key (the sensor key is folded from it)
    d: jax.Array  # (3,) the plant's water velocity over the period
    n0: jax.Array  # tick index of the period's sampling instant, k T / h

    def view(self, e: State):
        """What the controller sees: (s_hat, v_hat)."""
        return e.est.s, e.est.v

    def start(self, e: State) -> State:
        """The stage at the sampling instant, before sample 0: the water velocity redrawn (eq. 61) where the
        filter models the redraw (``ProcessNoise.redraw``); otherwise e as it is."""
        if not any(self.q.redraw):
            return e
        return e._replace(est=estimator.redraw_water(e.est, self.q.redraw))

    def tick(self, e: State, s, v, tau, j):
        """After sample j (true state s, v at its end; wrench tau held over it): predict, measure, update."""
        cfg = self.cfg
        est = estimator.predict(e.est, tau, self.nominal_p, cfg.h, self.q)
        n = self.n0 + j + 1
        meas, sens = sensors.measure(cfg, e.sens, s, v, jax.random.fold_in(self.key, SENSOR_KEY), n, self.d)
        est = estimator.update(est, meas, cfg)
        drops = (sensors.scheduled(cfg.dvl.rate, cfg.control_rate, n) & ~meas.mask.dvl,
                 sensors.scheduled(cfg.fix.rate, cfg.control_rate, n) & ~meas.mask.fix)
        return State(est, sens), drops


def period(plant_p, T: float, substeps: int, n_s: int, wrench, observe, *, s, v, z, sense: Tick, e: State, d):
    """One sampling period of ``n_s`` control samples with the exact wrench (ideal actuators).

    Args:
        wrench(t, s_hat, v_hat, z) -> tau: the controller's law at sample time t (since the sampling instant).
        observe(s_hat, v_hat, z, tau, h) -> z: the observer's update over a sample (identity without one).
        s, v: the plant's state at the sampling instant; z: the observer's state; e: the sensing state.

    Returns:
        (s, v, z, e) at the next instant and the per-sample (tau, dropouts) records.
    """
    h = T / n_s
    sub = substeps // n_s

    def sample(c, j):
        s, v, z, e = c
        sv, vv = sense.view(e)
        tau = wrench(j.astype(s.dtype) * h, sv, vv, z)
        s1, v1 = plants.dynamic_step(plant_p, s, v, lambda s_, v_: tau, d, h, sub)
        z1 = observe(sv, vv, z, tau, h)
        e1, drops = sense.tick(e, s1, v1, tau, j)
        return (s1, v1, z1, e1), (tau, drops)

    (s1, v1, z1, e1), rec = jax.lax.scan(sample, (s, v, z, e), jnp.arange(n_s))
    return s1, v1, z1, e1, rec


def record(e: State, s, v, d, s_hat, drops) -> Record:
    """The step's ``Record``: e at the period's end against the true (s, v), gyro bias and water velocity d."""
    err = estimator.error(e.est, s, v, e.sens.gyro_bias, d)
    n = estimator.N_STATE
    nees = estimator.nees(err, e.est.P[:n, :n])  # the marginal of the 18 true states
    lo, hi = estimator.nees_bounds(NEES_DIM)
    return Record(s_hat=s_hat, err_pos=jnp.linalg.norm(err[estimator.POS]),
                  err_att=jnp.linalg.norm(err[estimator.ATT]), err_vel=jnp.linalg.norm(err[estimator.VEL]),
                  err_rate=jnp.linalg.norm(err[estimator.RATE]), nees=nees, nees_in=(nees >= lo) & (nees <= hi),
                  dvl_dropouts=jnp.sum(drops[0]).astype(jnp.int32), fix_dropouts=jnp.sum(drops[1]).astype(jnp.int32))
