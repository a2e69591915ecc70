"""The EKF against independent references: a closed-form NumPy Kalman filter (linear system, and the AUV's
measurement blocks with hand-written Jacobians), scipy's DOP853 for the process model, finite differences
for its Jacobian; dropouts leave it predicting; NEES of simulated systems inside the chi-square bounds."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import lanes
import numpy as np
import pytest
from frames import R_of, wrap_np
from scipy.integrate import solve_ivp
from scipy.stats import chi2

from auvjax import estimator, model, params, sensors
from auvjax.estimator import EstState

P_NOM = params.FALCON
CFG = sensors.DEFAULT

# ---------------------------------------------------------------------------------------------------------
# a linear test system: 2-D constant velocity, position measured (x only on odd steps)

DT = 0.1
A = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
B = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)])
Q = np.diag([1e-4, 2e-4, 3e-3, 1e-3])
Hm = np.hstack([np.eye(2), np.zeros((2, 2))])
Rm = np.diag([0.04, 0.09])
X0 = np.array([1.0, -2.0, 0.5, 0.3])
P0 = np.diag([0.5, 0.4, 0.2, 0.1])


def lin_filter(x, P, u, z, valid):
    """The generic core on the linear system: one predict, one masked update."""
    x, P = estimator.kf_predict(x, P, lambda x_: jnp.asarray(A) @ x_ + jnp.asarray(B) @ u, jnp.asarray(Q))
    return estimator.kf_update(x, P, z, lambda x_: jnp.asarray(Hm) @ x_, jnp.asarray(Rm), valid)


def lin_run(x0, us, zs, valid):
    def body(c, a):
        x, P = lin_filter(*c, *a)
        return (x, P), (x, P)

    return jax.lax.scan(body, (x0, jnp.asarray(P0)), (us, zs, valid))[1]


lin_run_jit = jax.jit(lin_run)


def numpy_kf(x0, us, zs, valid):
    """Textbook Kalman filter (covariance update P - K S K^T), written without the package."""
    x, P, out = x0.copy(), P0.copy(), []
    for u, z, ok in zip(us, zs, valid):
        x = A @ x + B @ u
        P = A @ P @ A.T + Q
        if ok:
            S = Hm @ P @ Hm.T + Rm
            K = P @ Hm.T @ np.linalg.inv(S)
            x = x + K @ (z - Hm @ x)
            P = P - K @ S @ K.T
        out.append((x.copy(), P.copy()))
    return out


def test_generic_filter_equals_closed_form_kalman_filter():
    rng = np.random.default_rng(0)
    T = 40
    us = rng.normal(size=(T, 2))
    zs = rng.normal(size=(T, 2)) + 1.0
    valid = rng.random(T) > 0.3
    xs, Ps = lin_run_jit(jnp.asarray(X0), jnp.asarray(us), jnp.asarray(zs), jnp.asarray(valid))
    for k, (x, P) in enumerate(numpy_kf(X0, us, zs, valid)):
        # 1e-10: both are exact algebra on O(1) numbers over 40 steps; Joseph and P - K S K^T agree for
        # the optimal gain up to rounding (about 1e-15 per operation)
        np.testing.assert_allclose(np.asarray(xs[k]), x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(Ps[k]), P, rtol=0, atol=1e-10)


def lin_truth_and_filter(key, T: int):
    """One run of the linear system with its true noises, filtered: the NEES at each step."""
    kx, kw, kv = jax.random.split(key, 3)
    x_true = jnp.asarray(X0) + jnp.sqrt(jnp.diag(jnp.asarray(P0))) * jax.random.normal(kx, (4,))
    Lq, Lr = jnp.linalg.cholesky(jnp.asarray(Q)), jnp.linalg.cholesky(jnp.asarray(Rm))
    us = jnp.zeros((T, 2))

    def body(c, k):
        xt, x, P = c
        xt = jnp.asarray(A) @ xt + Lq @ jax.random.normal(jax.random.fold_in(kw, k), (4,))
        z = jnp.asarray(Hm) @ xt + Lr @ jax.random.normal(jax.random.fold_in(kv, k), (2,))
        x, P = lin_filter(x, P, us[k], z, k % 3 != 2)  # every third measurement dropped
        return (xt, x, P), estimator.nees(x - xt, P)

    return jax.lax.scan(body, (x_true, jnp.asarray(X0), jnp.asarray(P0)), jnp.arange(T))[1]


def test_nees_of_linear_system_inside_bounds():
    runs, T = 400, 60
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(3), i))(jnp.arange(runs))
    e = np.asarray(jax.jit(jax.vmap(lin_truth_and_filter, in_axes=(0, None)), static_argnums=1)(keys, T))
    lo, hi = estimator.nees_bounds(4, runs)
    inside = ((e.mean(0) > lo) & (e.mean(0) < hi)).mean()
    # each step's mean NEES is exactly chi2(4 runs) / runs for a correct filter, so 95 % of steps are
    # inside on average; steps are correlated, so allow 90 %
    assert inside >= 0.9, inside
    # the grand mean: within 10 % of 4; its standard deviation is at most sqrt(2 * 4 / runs) = 0.14
    # (steps fully correlated), so 0.4 is about 3 of them
    assert abs(e.mean() - 4.0) < 0.4, e.mean()


def test_nees_bounds_cover_95_percent():
    rng = np.random.default_rng(1)
    for dim, runs in ((3, 1), (18, 1), (18, 100)):
        lo, hi = estimator.nees_bounds(dim, runs)
        draws = rng.chisquare(dim * runs, 20000) / runs
        frac = ((draws > lo) & (draws < hi)).mean()
        assert abs(frac - 0.95) < 4.5 * math.sqrt(0.95 * 0.05 / 20000), (dim, runs, frac)
    assert estimator.nees_bounds(18, 100)[0] == pytest.approx(chi2.ppf(0.025, 1800) / 100)


# ---------------------------------------------------------------------------------------------------------
# the AUV filter

S0 = np.array([3.0, 6.0, -52.0, 0.1, -0.05, math.pi - 0.01])
V0 = np.array([0.8, 0.1, -0.05, 0.05, 0.04, 0.1])  # no component changes sign over a tick (|v| is a kink)
TAU = np.array([20.0, 5.0, -3.0, 0.2, 0.1, 1.0])




step_jit = jax.jit(lambda est, tau, meas: estimator.step(est, tau, meas, P_NOM, CFG))
update_jit = jax.jit(lambda est, meas, mask: estimator.update(est, meas, CFG, mask))
predict_jit = jax.jit(lambda est, tau: estimator.predict(est, tau, P_NOM, CFG.h))


def meas_of(x, rng):
    """A measurement near the state x (18,), yaw wrapped as the AHRS reports it."""
    return sensors.Measurement(
        dvl=jnp.asarray(x[6:9] + 0.02 * rng.normal(size=3)),
        att=jnp.asarray(wrap_np(x[3:6] + 0.01 * rng.normal(size=3))),
        gyro=jnp.asarray(x[9:12] + 1e-3 * rng.normal(size=3)), depth=jnp.asarray(-x[2] + 0.02 * rng.normal()),
        fix=jnp.asarray(x[:3] + 0.1 * rng.normal(size=3)),
        mask=sensors.SensorMask(*(jnp.array(True),) * 5))


def test_auv_update_equals_numpy_kalman_with_handwritten_jacobians():
    rng = np.random.default_rng(2)
    x0 = np.concatenate([S0, V0, np.zeros(6)])  # c = 0: the DVL's d(G1^T c)/d att vanishes, H is hand-writable
    P0_ = np.diag(rng.uniform(0.01, 0.3, 18))  # diagonal, so the blocks before the DVL leave c at 0
    meas = meas_of(x0 + 0.05 * rng.normal(size=18), rng)
    mask = sensors.SensorMask(*(jnp.array(b) for b in (True, True, True, False, True)))  # no depth this tick
    got = update_jit(EstState(jnp.asarray(x0), jnp.asarray(P0_)), meas, mask)

    x, P = x0.copy(), P0_.copy()
    a = CFG.ahrs

    def upd(x, P, z, H, R, residual=lambda y: y):
        y = residual(z - H @ x)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        return x + K @ y, P - K @ S @ K.T

    E = np.eye(18)
    x, P = upd(x, P, np.asarray(meas.fix), E[0:3], CFG.fix.sigma**2 * np.eye(3))
    x, P = upd(x, P, np.asarray(meas.att), E[3:6], np.diag([a.sigma_roll, a.sigma_pitch, a.sigma_yaw]) ** 2, wrap_np)
    x, P = upd(x, P, np.asarray(meas.gyro), E[9:12] + E[12:15], CFG.gyro.sigma**2 * np.eye(3))
    H_dvl = np.hstack([np.zeros((3, 6)), np.eye(3), np.zeros((3, 6)), R_of(x[3:6]).T])
    x, P = upd(x, P, np.asarray(meas.dvl), H_dvl, CFG.dvl.sigma**2 * np.eye(3))
    # 1e-10: the same algebra in another form (Joseph vs P - K S K^T, autodiff vs written Jacobians)
    np.testing.assert_allclose(np.asarray(got.x), x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(got.P), P, rtol=0, atol=1e-10)
    assert abs(got.x[5] - x0[5]) < 0.1  # the yaw innovation was wrapped (measured yaw is near -pi)


def test_predict_mean_against_dop853_and_jacobian_against_finite_differences():
    x0 = np.concatenate([S0, V0, [1e-4, -2e-4, 3e-4], [-0.2, 0.2, 0.1]])
    h = CFG.h

    acc = jax.jit(lambda s, v: model.acceleration(P_NOM, s, v, jnp.asarray(TAU)))  # eq. (9), tested in test_model

    def f(t, x):
        # eq. (5) written out in NumPy (R_of and the Euler-rate matrix), plus the water velocity c
        s, v, c = x[:6], x[6:12], x[15:]
        phi, th = s[3], s[4]
        T = np.array([[1, np.sin(phi) * np.tan(th), np.cos(phi) * np.tan(th)], [0, np.cos(phi), -np.sin(phi)],
                      [0, np.sin(phi) / np.cos(th), np.cos(phi) / np.cos(th)]])
        s_dot = np.concatenate([R_of(s[3:]) @ v[:3] + c, T @ v[3:]])
        return np.concatenate([s_dot, np.asarray(acc(s, v)), np.zeros(6)])

    sol = solve_ivp(f, (0.0, h), x0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    v_path = sol.sol(np.linspace(0.0, h, 50))[6:12]
    assert (np.sign(v_path) == np.sign(V0)[:, None]).all()  # D(v)'s |v| is smooth along this tick
    est = estimator.predict(EstState(jnp.asarray(x0), jnp.eye(18)), jnp.asarray(TAU), P_NOM, h)
    # one RK4 step of 0.05 s: its truncation error here is 2.9e-8 (it falls 16-fold per halving of the
    # step, so it is RK4's h^5 term, not a model difference); 1e-7 leaves room
    np.testing.assert_allclose(np.asarray(est.x), sol.y[:, -1], rtol=0, atol=1e-7)

    tr = jax.jit(jax.vmap(lambda x: estimator.transition(P_NOM, x, jnp.asarray(TAU), h)))
    F = np.asarray(jax.jit(jax.jacfwd(lambda x: estimator.transition(P_NOM, x, jnp.asarray(TAU), h)))(jnp.asarray(x0)))
    eps = 1e-6
    E = eps * np.eye(18)
    Ffd = (np.asarray(tr(jnp.asarray(x0 + E))) - np.asarray(tr(jnp.asarray(x0 - E)))).T / (2 * eps)
    # central differences: truncation ~ eps^2 |f'''| and rounding ~ 1e-16 / eps = 1e-10
    np.testing.assert_allclose(F, Ffd, rtol=0, atol=1e-7)


def test_dropout_leaves_the_filter_predicting():
    rng = np.random.default_rng(4)
    x0 = np.concatenate([S0, V0, np.zeros(6)])
    est = estimator.init(jnp.asarray(S0), jnp.asarray(V0))
    none = sensors.SensorMask(*(jnp.array(False),) * 5)
    tau = jnp.asarray(TAU)
    traces = []
    for k in range(20):
        meas = meas_of(x0, rng)._replace(mask=none)
        pred = predict_jit(est, tau)
        est = step_jit(est, tau, meas)
        # state = prediction, covariance = predicted covariance; to rounding only (predict alone and the
        # step are different compiled programs: 1 ulp seen)
        np.testing.assert_allclose(np.asarray(est.x), np.asarray(pred.x), rtol=1e-14, atol=0)
        np.testing.assert_allclose(np.asarray(est.P), np.asarray(pred.P), rtol=1e-13, atol=1e-20)
        traces.append(float(jnp.trace(est.P[:3, :3])))
    assert all(b > a for a, b in zip(traces, traces[1:]))  # position covariance grows without fixes
    # then one fix shrinks it again
    est2 = update_jit(est, meas_of(x0, rng), sensors.SensorMask(*(jnp.array(b) for b in (False,) * 4 + (True,))))
    assert float(jnp.trace(est2.P[:3, :3])) < traces[-1]


# the open-loop AUV: truth = the nominal model with the filter's own process noise, sensors without the
# (unmodelled) DVL scale error; the filter should then be consistent
CFG_NEES = dataclasses.replace(CFG, dvl=dataclasses.replace(CFG.dvl, scale_sigma=0.0))
TICKS = 200


def auv_run(key):
    k_init, k_sens, k_proc, k_d = (jax.random.fold_in(key, i) for i in range(4))
    s0, v0 = jnp.asarray(S0), jnp.asarray(V0)
    c_true = 0.3 * jax.random.normal(k_d, (3,))  # water velocity ~ the filter's prior N(0, 0.3^2)
    est = estimator.init(s0, v0, key=k_init)  # initial error ~ N(0, P0); truth starts at (s0, v0, b0, c)
    st = sensors.init(CFG_NEES, k_sens)
    est = est._replace(x=est.x.at[estimator.BIAS].add(st.gyro_bias))  # bias prior centred like the others
    est = est._replace(x=est.x.at[estimator.CURRENT].add(c_true))
    tau = jnp.asarray(TAU)
    q = estimator.ProcessNoise()
    idx = np.r_[0:12, 15:18]  # s, v, c: the true bias lives in the sensor state

    def body(c, k):
        xt, est, st = c
        m, st1 = sensors.measure(CFG_NEES, st, xt[:6], xt[6:12], k_sens, k, xt[15:])
        est = estimator.update(est, m, CFG_NEES)
        e = estimator.error(est, xt[:6], xt[6:12], st.gyro_bias, xt[15:])
        n = estimator.nees(e, est.P)
        # truth over the next tick: the process model plus a draw of its discrete noise (b excluded)
        F = jax.jacfwd(lambda x: estimator.transition(P_NOM, x, tau, CFG.h))(xt)
        Qd = estimator.process_covariance(F, q, CFG.h)[np.ix_(idx, idx)]
        w = jnp.linalg.cholesky(Qd) @ jax.random.normal(jax.random.fold_in(k_proc, k), (idx.size,))
        xt = estimator.transition(P_NOM, xt, tau, CFG.h).at[idx].add(w)
        est = estimator.predict(est, tau, P_NOM, CFG.h, q)
        return (xt, est, st1), (n, est.P)

    xt0 = jnp.concatenate([s0, v0, jnp.zeros(3), c_true])
    n, P = jax.lax.scan(body, (xt0, est, st), jnp.arange(TICKS))[1]
    return n, jnp.linalg.eigvalsh(P[-1])


auv_batch = jax.jit(jax.vmap(auv_run))


def keys_of(seeds):
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.key(11), i))(jnp.asarray(seeds))


@pytest.fixture(scope="module")
def auv_nees():
    return jax.tree.map(np.asarray, auv_batch(keys_of(np.arange(48))))


def test_auv_filter_consistent_on_its_own_model(auv_nees):
    n, eig = auv_nees
    runs = n.shape[0]
    lo, hi = estimator.nees_bounds(18, runs)
    inside = ((n.mean(0) > lo) & (n.mean(0) < hi)).mean()
    # as for the linear system: 95 % expected, 90 % required (steps correlated; the EKF linearises)
    assert inside >= 0.9, (inside, n.mean())
    assert abs(n.mean() - 18.0) < 0.1 * 18.0, n.mean()
    assert (eig > 0).all()  # P positive definite after 200 ticks in every run


def test_a_seeds_run_depends_only_on_its_key(auv_nees):
    """The 48 seeds again in reverse order through the same program: each seed's NEES and final P are
    those of its first run, bit for bit (keys folded per seed, nothing read from the lane)."""
    n, eig = auv_nees
    lanes.assert_lanes_follow_keys((n, eig), auv_batch(keys_of(np.arange(48)[::-1])))


# the acceleration bias (24 states): truth = the nominal model plus a constant acceleration the filter does not
# know (a centre-of-buoyancy moment of about 1 N m on the BlueROV2 Heavy is 3 rad/s^2), default sensors
A_TRUE = np.array([0.01, -0.005, 0.008, 1.0, -2.0, 0.5])  # within the prior (estimator.ACCEL_INIT_STD)


def biased_run(q, key):
    k_sens, k_init = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    s0, v0, tau = jnp.asarray(S0), jnp.asarray(V0), jnp.asarray(TAU)
    st = sensors.init(CFG_NEES, k_sens)
    est = estimator.init(s0, v0, key=k_init, accel=bool(q.q_a))
    est = est._replace(x=est.x.at[estimator.BIAS].add(st.gyro_bias))
    xt0 = jnp.concatenate([s0, v0, jnp.zeros(6), jnp.asarray(A_TRUE)])  # truth: a held constant

    def body(c, k):
        xt, est, st = c
        xt = estimator.transition(P_NOM, xt, tau, CFG.h)
        est = estimator.predict(est, tau, P_NOM, CFG.h, q)
        m, st1 = sensors.measure(CFG_NEES, st, xt[:6], xt[6:12], k_sens, k + 1, xt[15:18])
        est = estimator.update(est, m, CFG_NEES)
        e = estimator.error(est, xt[:6], xt[6:12], st.gyro_bias, xt[15:18])
        return (xt, est, st1), estimator.nees(e, est.P[:18, :18])

    (_, est, _), n = jax.lax.scan(body, (xt0, est, st), jnp.arange(TICKS))
    return est, n


def test_acceleration_bias_is_estimated_and_keeps_the_filter_consistent():
    """With the bias states the filter finds the unmodelled acceleration and its 18-state NEES stays below its
    chi-square bound; the 18-state filter on the same truth does not (so the states are what matters). The
    truth here has no process noise, so the filter may be conservative (NEES below 18), not overconfident."""
    q = estimator.with_accel_bias(estimator.ProcessNoise())
    est, n = jax.jit(lambda k: biased_run(q, k))(jax.random.key(5))
    _, n18 = jax.jit(lambda k: biased_run(estimator.ProcessNoise(), k))(jax.random.key(5))
    a_hat, sd = np.asarray(est.x[estimator.ACCEL]), np.sqrt(np.diag(np.asarray(est.P))[estimator.ACCEL])
    assert est.x.shape == (24,) and (np.linalg.eigvalsh(np.asarray(est.P)) > 0).all()
    # after 10 s each component within 4 sigma of the truth, the angular spread a tenth of its prior's (3)
    assert (np.abs(a_hat - A_TRUE) < 4 * sd).all(), (a_hat, sd)
    assert (sd[3:] < 0.3).all(), sd
    _, hi = estimator.nees_bounds(18)
    late = np.asarray(n)[TICKS // 2:]  # once the bias has been found
    assert late.mean() < hi and (late < hi).mean() >= 0.9, late.mean()
    assert np.asarray(n18)[TICKS // 2:].mean() > 100 * hi  # without the states: far outside (measured ~4e4)
