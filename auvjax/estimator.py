"""Extended Kalman filter of pose, body velocity, gyro bias and water velocity, at the control rate.

State (n = 18): x = [s (6), v (6), b (3), c (3)]: the pose s = [x, y, z, phi_x, phi_y, phi_z] (ENU),
the body velocity v (FLU), the gyro bias b (rad/s, ``sensors.GyroConfig``) and the inertial-frame water
velocity c (m/s), the plant's disturbance d (``plants.drift``). c is in the state because a bottom-track
DVL measures the velocity over ground, v + G1^T d (``sensors.measure``), and the position moves with
G1 v + d: without c every current would be a bias of the filter.

Process model (``predict``): the controller's nominal model, eqs (5) and (9) with the applied wrench tau
held over the tick, s' = G(s) v + [c; 0], M v' = tau - N(s, v), b' = 0, c' = 0, one RK4 step of dt;
F = jacfwd of that step; white process noise of spectral densities ``ProcessNoise`` on every derivative,
discretised by the trapezoid Qd = (F Qc F^T + Qc) dt / 2 (exact to first order in dt, and it keeps the
kinematic coupling of velocity noise into the pose).

Measurement update (``update``): one block per sensor (fix, depth, AHRS, gyro, DVL), applied in that
order, each only where the sensor's mask is set (``jnp.where``, no Python branch on traced values), each
in Joseph form (I - K H) P (I - K H)^T + K R K^T and symmetrised, so P stays symmetric positive
definite. Innovations of the AHRS angles are wrapped to [-pi, pi) (the state's angles are not wrapped:
they stay continuous like the plant's). The filter ignores the DVL's per-seed scale error (0.1 %: about
1 mm/s at 1 m/s against 20 mm/s of noise).

Optional acceleration bias (``ProcessNoise.q_a`` not empty, n = 24): six more states a, a body-frame
acceleration the nominal model misses (model error, a trim moment from the centres), v' = M^-1 (tau - N) + a,
a' = white noise of density q_a (a random walk). The statistics stay on the first 18 states (``error``,
``nees``): a has no true value to compare with.

Why not a library: dynamax (probml) was the candidate. Its extended_kalman_filter runs a whole emission
sequence of one fixed dimension inside its own scan; here the filter is one stage of the closed loop's
scan (the controller needs the estimate every tick), the measurement blocks arrive at different rates and
are masked, the angle innovations need wrapping, and its update is the plain P - K S K^T (symmetrised),
not Joseph form. It also pins a nightly tensorflow-probability and pulls optax and jaxtyping. The filter
below is about a hundred lines on jax alone; its core (``kf_predict``, ``kf_update``) is generic and is
what the tests compare with a closed-form NumPy Kalman filter.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

from auvjax import model, plants
from auvjax.params import VehicleParams
from auvjax.sensors import Measurement, SensorConfig, SensorMask, fix_sigma, wrap

N_STATE = 18  # the states with a true value (the statistics' degrees of freedom)
POS, ATT, VEL, RATE, BIAS, CURRENT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18)
ACCEL = slice(18, 24)  # the optional acceleration bias


class EstState(NamedTuple):
    x: jax.Array  # (18,) [s, v, b, c], or (24,) [s, v, b, c, a] with the acceleration bias
    P: jax.Array  # (n, n)

    @property
    def s(self):
        return self.x[:6]

    @property
    def v(self):
        return self.x[6:12]


class ProcessNoise(NamedTuple):
    """Spectral densities of the white noise on each state derivative (units^2 / s).

    Defaults are tuning values (assumed): velocity noise for unmodelled accelerations of a few cm/s^2 and
    mrad/s^2, a small pose term, the gyro's own bias walk, and a water velocity that wanders by about
    0.05 m/s in 10 s.
    """

    q_s: tuple = (1e-6,) * 3 + (1e-8,) * 3  # m^2/s, rad^2/s
    q_v: tuple = (1e-3,) * 3 + (1e-5,) * 3  # (m/s^2)^2 s, (rad/s^2)^2 s
    q_b: tuple = ((10.0 * math.pi / 180 / 3600) ** 2 / 1000.0,) * 3  # (rad/s)^2/s: sensors.DEFAULT.gyro.bias_walk^2
    q_c: tuple = (2.5e-4,) * 3  # (m/s)^2/s
    # not a density: the std (m/s) of a water velocity redrawn at every sampling instant, independent of the
    # past (the random disturbance of eq. 61; ``redraw_water_noise``); 0 on an axis: no redraw there
    redraw: tuple = (0.0,) * 3
    # the acceleration bias' random walk, (m/s^2)^2/s and (rad/s^2)^2/s per body axis; () : no bias states
    q_a: tuple = ()


# tuning values (assumed, then chosen by the margin study's runs, docs/robustness.md): a linear bias that moves
# by about 0.01 m/s^2 in a second (a slow trim force; more lets the filter trade v for the water velocity c,
# which the DVL cannot tell apart) and an angular one by about 0.3 rad/s^2 (a 1 cm centre error's moment is
# about 3 rad/s^2 on the BlueROV2 Heavy, ``angular_noise``, within its initial spread)
ACCEL_NOISE = (1e-4,) * 3 + (1e-1,) * 3  # (m/s^2)^2/s, (rad/s^2)^2/s
ACCEL_INIT_STD = (0.01,) * 3 + (3.0,) * 3  # m/s^2, rad/s^2


def with_accel_bias(q: ProcessNoise, q_a=ACCEL_NOISE) -> ProcessNoise:
    """q with the acceleration-bias states on (24 states)."""
    return q._replace(q_a=tuple(float(x) for x in q_a))


def angular_noise(q: ProcessNoise, k: float) -> ProcessNoise:
    """q with its noise on the angular accelerations (q_v's last three) times k. The default density,
    1e-5 (rad/s^2)^2 s, lets the filter's angular rate wander by about 3e-3 rad/s in a second; a 1 cm
    centre-of-buoyancy error on the BlueROV2 Heavy is an unmodelled angular acceleration of about
    3 rad/s^2 (1.3 N m over 0.37-0.45 kg m^2 with added inertia; docs/robustness.md)."""
    return q._replace(q_v=tuple(q.q_v[:3]) + tuple(float(k) * float(x) for x in q.q_v[3:]))


def matched_water_noise(q: ProcessNoise, dist, T: float) -> ProcessNoise:
    """q with the water velocity's noise matched to the random disturbance (eq. 61): it redraws the water
    velocity every period T with std sigma_i, so the filter lets c move by sigma_i per period, q_c,i =
    sigma_i^2 / T, where that is above q's own (the current and the wave are slow: q's q_c covers them)."""
    return q._replace(q_c=tuple(max(float(a), float(sd) ** 2 / T) for a, sd in zip(q.q_c, dist.random_std)))


def redraw_water_noise(q: ProcessNoise, dist) -> ProcessNoise:
    """q with the water velocity modelled as the random disturbance alone (eq. 61): at every sampling instant
    c is redrawn, mean 0 and std sigma_i, independent of the past (``redraw_water``). The slow parts (the
    current of eq. 62, the wave of eq. 63) are not in this model: a ``dist`` with either is refused."""
    if any(dist.current) or any(dist.wave_amp):
        raise ValueError("the redraw model is of the random disturbance alone (eq. 61); this one has a current "
                         "or a wave")
    return q._replace(redraw=tuple(float(sd) for sd in dist.random_std))


def redraw_water(est: EstState, std) -> EstState:
    """The filter at a redraw of the water velocity (``ProcessNoise.redraw``): on each axis with std > 0, c's
    mean 0, its variance std^2, its covariance with every other state 0 (a fresh independent draw)."""
    x, P = est
    for i, sd in enumerate(std):
        if sd > 0:
            j = CURRENT.start + i
            x = x.at[j].set(0.0)
            P = P.at[j, :].set(0.0).at[:, j].set(0.0).at[j, j].set(float(sd) ** 2)
    return EstState(x, P)


class InitStd(NamedTuple):
    """Standard deviations of the initial estimate's error (assumed: a vehicle started near a surveyed point)."""

    pos: float = 0.5  # m
    att: float = 0.05  # rad
    vel: float = 0.05  # m/s
    rate: float = 0.01  # rad/s
    bias: float = 10.0 * math.pi / 180 / 3600  # rad/s (sensors.DEFAULT.gyro.bias_sigma0)
    current: float = 0.3  # m/s
    accel: tuple = ACCEL_INIT_STD  # the acceleration bias' (with ``ProcessNoise.q_a``)


def initial_covariance(std: InitStd = InitStd(), dtype=None, accel: bool = False):
    dtype = dtype or jnp.zeros(()).dtype
    parts = [jnp.full(3, std.pos), jnp.full(3, std.att), jnp.full(3, std.vel), jnp.full(3, std.rate),
             jnp.full(3, std.bias), jnp.full(3, std.current)]
    if accel:
        parts.append(jnp.asarray(std.accel))
    sd = jnp.concatenate(parts).astype(dtype)
    return jnp.diag(sd**2)


def init(s, v, std: InitStd = InitStd(), key=None, b=None, c=None, accel: bool = False) -> EstState:
    """The filter at tick 0: mean [s, v, b, c] (b, c zero when None; with ``accel`` the bias a = 0 appended),
    covariance diag(std^2).

    With ``key`` the mean of the 18 true states is the given state plus one draw of N(0, P0), so that the
    initial error is distributed as the filter believes (what a consistency test needs when s, v are the true
    state); the bias starts at 0, its unknown value within its spread.
    """
    dtype = s.dtype
    b = jnp.zeros(3, dtype) if b is None else b
    c = jnp.zeros(3, dtype) if c is None else c
    x = jnp.concatenate([s, v, b, c])
    P = initial_covariance(std, dtype, accel)
    if key is not None:
        x = x + jnp.sqrt(jnp.diag(P)[:N_STATE]) * jax.random.normal(key, (N_STATE,), dtype)
    if accel:
        x = jnp.concatenate([x, jnp.zeros(6, dtype)])
    return EstState(x, P)


# ---------------------------------------------------------------------------------------------------------
# generic EKF steps (no AUV in them)


def _sym(P):
    return 0.5 * (P + P.T)


def kf_predict(x, P, f, Q):
    """EKF prediction: x' = f(x), P' = F P F^T + Q with F = jacfwd(f)(x)."""
    F = jax.jacfwd(f)(x)
    return f(x), _sym(F @ P @ F.T + Q)


def kf_update(x, P, z, h, R, valid=True, residual=None):
    """EKF measurement update in Joseph form, applied only where ``valid`` (bool, may be traced).

    Args:
        x, P: prior mean (n,) and covariance (n, n).
        z: the measurement (m,); h: x -> predicted measurement (m,); R: (m, m) noise covariance.
        valid: when False, (x, P) come back unchanged.
        residual: innovation from (z, h(x)), e.g. wrapping angles; z - h(x) when None.

    Returns:
        (x, P) posterior.
    """
    H = jax.jacfwd(h)(x)
    y = z - h(x) if residual is None else residual(z, h(x))
    S = _sym(H @ P @ H.T + R)
    K = cho_solve(cho_factor(S, lower=True), H @ P).T  # K = P H^T S^-1 (P, S symmetric)
    A = jnp.eye(x.shape[0], dtype=x.dtype) - K @ H
    x1 = x + K @ y
    P1 = _sym(A @ P @ A.T + K @ R @ K.T)
    return jnp.where(valid, x1, x), jnp.where(valid, P1, P)


# ---------------------------------------------------------------------------------------------------------
# the AUV filter


def rate(p: VehicleParams, x, tau):
    """x' of the process model (the nominal model, eqs 5 and 9, plus the water velocity c and, with 24
    states, the acceleration bias a)."""
    s, v, c = x[:6], x[6:12], x[CURRENT]
    s_dot = model.kinematics(s, v) + jnp.concatenate([c, jnp.zeros(3, x.dtype)])
    v_dot = model.acceleration(p, s, v, tau)
    if x.shape[0] > N_STATE:
        v_dot = v_dot + x[ACCEL]
    return jnp.concatenate([s_dot, v_dot, jnp.zeros(x.shape[0] - 12, x.dtype)])


def transition(p: VehicleParams, x, tau, dt, substeps: int = 1):
    """The process model over one tick: RK4 with tau held (zero-order hold)."""
    return plants.rk4(lambda x_: rate(p, x_, tau), x, dt, substeps)


def process_covariance(F, q: ProcessNoise, dt):
    """Qd = (F Qc F^T + Qc) dt / 2, Qc = diag(q_s, q_v, q_b, q_c[, q_a])."""
    parts = [jnp.asarray(q.q_s), jnp.asarray(q.q_v), jnp.asarray(q.q_b), jnp.asarray(q.q_c)]
    if q.q_a:
        parts.append(jnp.asarray(q.q_a))
    Qc = jnp.diag(jnp.concatenate(parts).astype(F.dtype))
    return 0.5 * (F @ Qc @ F.T + Qc) * dt


def predict(est: EstState, tau, nominal_p: VehicleParams, dt, q: ProcessNoise = ProcessNoise(),
            substeps: int = 1) -> EstState:
    """One tick of the process model with the applied wrench ``tau`` (6,) held over ``dt`` (s)."""
    f = lambda x: transition(nominal_p, x, tau, dt, substeps)  # noqa: E731
    F = jax.jacfwd(f)(est.x)
    return EstState(f(est.x), _sym(F @ est.P @ F.T + process_covariance(F, q, dt)))


def _att_residual(z, zhat):
    return wrap(z - zhat)


def update(est: EstState, meas: Measurement, cfg: SensorConfig, mask: SensorMask | None = None) -> EstState:
    """Every sensor's measurement update, each where its mask is set (``meas.mask`` unless ``mask`` is given).

    The noise covariances are the ones ``cfg`` specifies (give the filter a different ``cfg`` than the
    sensors to study a mis-specified filter); a fix's covariance is evaluated at the estimated position.
    """
    mask = meas.mask if mask is None else mask
    x, P = est
    dt = x.dtype
    eye3 = jnp.eye(3, dtype=dt)
    sig_fix = fix_sigma(cfg.fix, x[POS])
    x, P = kf_update(x, P, meas.fix, lambda x_: x_[POS], sig_fix**2 * eye3, mask.fix)
    x, P = kf_update(x, P, jnp.reshape(meas.depth, (1,)), lambda x_: -x_[2:3],
                     jnp.full((1, 1), cfg.depth.sigma**2, dt), mask.depth)
    a = cfg.ahrs
    R_att = jnp.diag(jnp.array([a.sigma_roll, a.sigma_pitch, a.sigma_yaw], dt) ** 2)
    x, P = kf_update(x, P, meas.att, lambda x_: x_[ATT], R_att, mask.ahrs, residual=_att_residual)
    x, P = kf_update(x, P, meas.gyro, lambda x_: x_[RATE] + x_[BIAS], cfg.gyro.sigma**2 * eye3, mask.gyro)
    x, P = kf_update(x, P, meas.dvl, lambda x_: x_[VEL] + model.G1(x_[ATT]).T @ x_[CURRENT],
                     cfg.dvl.sigma**2 * eye3, mask.dvl)
    return EstState(x, P)


def step(est: EstState, tau, meas: Measurement, nominal_p: VehicleParams, cfg: SensorConfig,
         q: ProcessNoise = ProcessNoise()) -> EstState:
    """predict over one control period (1 / cfg.control_rate) with ``tau``, then update with ``meas``."""
    return update(predict(est, tau, nominal_p, cfg.h, q), meas, cfg)


# ---------------------------------------------------------------------------------------------------------
# consistency


def error(est: EstState, s, v, b=None, c=None):
    """Estimation error x_hat - x_true of the 18 true states, angle errors wrapped to [-pi, pi); b, c zero
    when None (the acceleration bias, if any, is left out)."""
    dt = s.dtype
    b = jnp.zeros(3, dt) if b is None else b
    c = jnp.zeros(3, dt) if c is None else c
    e = est.x[:N_STATE] - jnp.concatenate([s, v, b, c])
    return e.at[ATT].set(wrap(e[ATT]))


def nees(e, P, idx=None):
    """Normalised estimation error squared e^T P^-1 e; over the states ``idx`` (a static index array) if given.

    Its degrees of freedom are ``len(idx)`` (all n states when None); ``nees_bounds`` gives its intervals.
    """
    if idx is not None:
        e, P = e[idx], P[jnp.ix_(idx, idx)]
    return e @ cho_solve(cho_factor(P, lower=True), e)


def nees_bounds(dim: int, runs: int = 1, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` interval of the NEES of a consistent filter, averaged over ``runs`` independent runs.

    One run (per-step bounds): chi-square with ``dim`` degrees of freedom. The mean over N runs at one step:
    chi2(N dim) / N. Python floats (uses scipy, which SALib already requires).
    """
    from scipy.stats import chi2

    a = (1.0 - level) / 2.0
    n = dim * runs
    return float(chi2.ppf(a, n) / runs), float(chi2.ppf(1.0 - a, n) / runs)
