"""Plants: what the controller's commands do to the vehicle over one sampling period T.

Both add the inertial-frame disturbance velocity d (eqs 61-63) to the position rate, so
the two plants see the same disturbance. Integration: RK4 with ``substeps`` sub-steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from auvjax import model


def rk4(fun, x, dt, substeps: int):
    """Classical RK4 for an autonomous ``fun(x) -> x_dot`` over ``substeps`` steps of dt / substeps."""
    h = dt / substeps

    def one(x, _):
        k1 = fun(x)
        k2 = fun(x + 0.5 * h * k1)
        k3 = fun(x + 0.5 * h * k2)
        k4 = fun(x + h * k3)
        return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

    return jax.lax.scan(one, x, None, length=substeps)[0]


def drift(d):
    """[d; 0]: the inertial disturbance velocity as a pose rate."""
    return jnp.concatenate([d, jnp.zeros(3, dtype=d.dtype)])


def kinematic_step(s, v_cmd, d, T, substeps: int):
    """Kinematic plant: s_dot = G(s) v_cmd + [d; 0] (eq. 5), v_cmd held over the period."""
    return rk4(lambda s: model.kinematics(s, v_cmd) + drift(d), s, T, substeps)


def rk4_t(fun, x, dt, substeps: int):
    """RK4 for a time-varying ``fun(t, x) -> x_dot``, t from 0 (the sampling instant) to dt."""
    h = dt / substeps

    def one(x, i):
        t = i * h
        k1 = fun(t, x)
        k2 = fun(t + 0.5 * h, x + 0.5 * h * k1)
        k3 = fun(t + 0.5 * h, x + 0.5 * h * k2)
        k4 = fun(t + h, x + h * k3)
        return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

    return jax.lax.scan(one, x, jnp.arange(substeps, dtype=x.dtype))[0]


def dynamic_step(p, s, v, tau_fn, d, T, substeps: int, timed: bool = False):
    """Dynamic plant, eqs (5) and (9): s_dot = G(s) v + [d; 0], M v_dot = tau - N(s, v).

    ``p`` is the plant's (possibly perturbed) model; ``tau_fn(s, v)`` gives the applied
    forces and moments at each integration stage (constant for a zero-order hold);
    with ``timed=True`` it is ``tau_fn(t, s, v)``, t in [0, T] since the sampling instant.
    """

    def f(x):
        s, v = x[:6], x[6:]
        return jnp.concatenate([model.kinematics(s, v) + drift(d), model.acceleration(p, s, v, tau_fn(s, v))])

    def f_t(t, x):
        s, v = x[:6], x[6:]
        return jnp.concatenate([model.kinematics(s, v) + drift(d), model.acceleration(p, s, v, tau_fn(t, s, v))])

    x0 = jnp.concatenate([s, v])
    x = rk4_t(f_t, x0, T, substeps) if timed else rk4(f, x0, T, substeps)
    return x[:6], x[6:]


def dynamic_step_observed(p, s, v, z, tau_fn, z_rate, d, T, *, substeps: int):
    """``dynamic_step`` (timed) with the controller's observer state z integrated alongside the plant:
    tau = ``tau_fn(t, s, v, z)`` at each RK4 stage, z' = ``z_rate(s, v, z, tau)``. Returns (s, v, z)."""

    def f_t(t, x):
        s, v, z = x[:6], x[6:12], x[12:]
        tau = tau_fn(t, s, v, z)
        return jnp.concatenate([model.kinematics(s, v) + drift(d), model.acceleration(p, s, v, tau),
                                z_rate(s, v, z, tau)])

    x = rk4_t(f_t, jnp.concatenate([s, v, z]), T, substeps)
    return x[:6], x[6:12], x[12:]
