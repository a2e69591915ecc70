"""Tests of the plants (RK4 integration of eqs 5 and 9) and of the dynamic inversion (51)-(60)."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

from auvjax import inversion, model, plants
from auvjax.params import FALCON

P = FALCON
T = 0.5
SUBSTEPS = 10

# A moderate state with no velocity component crossing zero over [0, T] (checked below):
# D(v) contains |v|, so a sign change would make the right-hand side non-smooth and
# spoil RK4's h^4 convergence that the tolerance below relies on.
S0 = np.array([1.0, 2.0, -50.0, 0.05, -0.05, 0.3])
V0 = np.array([0.5, -0.2, 0.1, 0.1, -0.1, 0.1])
TAU = np.array([20.0, -10.0, 5.0, 4.0, -4.0, 0.5])
D = np.array([0.1, -0.05, 0.02])

_kin = jax.jit(model.kinematics)
_acc = jax.jit(lambda s, v, tau: model.acceleration(P, s, v, tau))


def _drift(d):
    return np.concatenate([d, np.zeros(3)])


def _dyn_rhs(t, x):
    s, v = x[:6], x[6:]
    return np.concatenate([np.asarray(_kin(s, v)) + _drift(D), np.asarray(_acc(s, v, TAU))])


def _dynamic(substeps):
    s, v = plants.dynamic_step(
        P, jnp.asarray(S0), jnp.asarray(V0), lambda s, v: jnp.asarray(TAU), jnp.asarray(D), T, substeps
    )
    return np.concatenate([np.asarray(s), np.asarray(v)])


def test_dynamic_step_matches_dop853():
    sol = solve_ivp(
        _dyn_rhs, (0.0, T), np.concatenate([S0, V0]), method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True
    )
    assert sol.success
    ref = sol.y[:, -1]
    # precondition of the smoothness argument: no velocity changes sign
    V = sol.sol(np.linspace(0.0, T, 101))[6:]
    assert np.all(np.sign(V) == np.sign(V0)[:, None])
    # The vehicle really moves (otherwise the comparison would be vacuous).
    assert np.abs(ref[6:] - V0).max() > 0.1

    # Tolerance. RK4's local error is O(h^5) per step, so the global error after T/h steps
    # is ~ c h^4. With h = T/10 = 0.05 s and the fastest time scale of this state ~ 1 s
    # (roll/pitch restoring, omega ~ 1.5 rad/s, and |D v / M| ~ 0.4 /s) the relative local
    # error is ~ (lambda h)^5 / 120 ~ 2e-8, i.e. ~ 1e-7 over 10 steps for O(1) states.
    # Measured: 4.8e-7 (max over the 12 components, in the angular rates), and 2.9e-8 with
    # 20 substeps (ratio ~16.6 = 2^4, the h^4 regime). DOP853 at rtol 1e-10 contributes
    # < 1e-9. Bound: 5e-6, ~10x the measured error.
    err10 = np.abs(_dynamic(SUBSTEPS) - ref).max()
    assert err10 < 5e-6, err10
    # ... and the order of the method: halving h divides the error by ~16.
    err20 = np.abs(_dynamic(2 * SUBSTEPS) - ref).max()
    assert 10.0 < err10 / err20 < 25.0, (err10, err20)


def test_kinematic_step_matches_dop853():
    v_cmd = np.array([0.8, -0.3, 0.2, 0.1, -0.15, 0.2])

    def rhs(t, s):
        return np.asarray(_kin(s, v_cmd)) + _drift(D)

    sol = solve_ivp(rhs, (0.0, T), S0, method="DOP853", rtol=1e-10, atol=1e-12)
    assert sol.success
    ref = sol.y[:, -1]
    assert np.abs(ref - S0).max() > 0.1

    def kin(substeps):
        return np.asarray(plants.kinematic_step(jnp.asarray(S0), jnp.asarray(v_cmd), jnp.asarray(D), T, substeps))

    # Same RK4 argument; here the only time scale is the turn rate |w| ~ 0.3 rad/s, so
    # (lambda h)^5 / 120 ~ 1e-11 per step. Measured: 1.3e-11 with 10 substeps, 8e-13 with 20
    # (ratio 16). The DOP853 reference (rtol 1e-10 on |s| ~ 50) is itself only good to
    # ~1e-9 in z, so the bound is 1e-8 (set by the reference, >10x the measured error).
    err10 = np.abs(kin(SUBSTEPS) - ref).max()
    assert err10 < 1e-8, err10
    # the drift d enters the inertial position rate
    no_d = np.asarray(plants.kinematic_step(jnp.asarray(S0), jnp.asarray(v_cmd), jnp.zeros(3), T, SUBSTEPS))
    np.testing.assert_allclose(kin(SUBSTEPS)[:3] - no_d[:3], D * T, atol=1e-12)
    np.testing.assert_allclose(kin(SUBSTEPS)[3:], no_d[3:], atol=1e-15)


def test_dynamic_inversion_realises_commanded_acceleration():
    rng = np.random.default_rng(12345)
    step = jax.jit(
        lambda s, v, vdot, d: plants.dynamic_step(
            P, s, v, lambda s_, v_: inversion.tau(P, s_, v_, vdot), d, T, SUBSTEPS
        )
    )
    for _ in range(5):
        s = np.concatenate([rng.normal(size=3) * 10.0, rng.uniform(-0.5, 0.5, 3)])
        v = rng.normal(size=6) * np.array([0.5, 0.5, 0.5, 0.1, 0.1, 0.1])
        vdot = rng.normal(size=6) * np.array([0.4, 0.4, 0.4, 0.1, 0.1, 0.1])
        d = rng.normal(size=3) * 0.1
        s1, v1 = step(jnp.asarray(s), jnp.asarray(v), jnp.asarray(vdot), jnp.asarray(d))
        np.testing.assert_allclose(np.asarray(v1), v + vdot * T, rtol=0, atol=1e-10)
        # the applied tau is far from zero: the inversion is doing real work
        tau0 = np.asarray(inversion.tau(P, jnp.asarray(s), jnp.asarray(v), jnp.asarray(vdot)))
        assert np.abs(tau0).max() > 1.0
    # without the inversion (tau = 0) the velocity would not follow the command
    s0, v0 = jnp.asarray(s), jnp.asarray(v)
    _, v_free = plants.dynamic_step(P, s0, v0, lambda s_, v_: jnp.zeros(6), jnp.asarray(d), T, SUBSTEPS)
    assert np.abs(np.asarray(v_free) - (v + vdot * T)).max() > 1e-3
