"""Thrusters in the loop (issue 30): the configuration matrices of the shipped layouts by hand, the allocation
QP against ProxSuite and the pseudoinverse, what a thruster delivers (deadband, limits, curve, lag, faults),
fault records and fault-aware allocation in a closed loop, vmap over seeds, perfect thrusters against the
ideal wrench, bad [thrusters] tables and hardware options at the CLI, and the feasible time scale by hand.

Compile budget: four closed loops (one seed, the same under vmap, ideal and perfect thrusters), two
allocation batches and one control period, each compiled once (module-level jit / module fixtures). The
closed loops use the MPC solver without its interior-point fallback and polish tiers (``LIGHT_QP``): it
halves their compile time, and the MPC solver is not under test here.
"""

import dataclasses
import importlib.util
import math
import os
import re

import jax
import jax.numpy as jnp
import lanes
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from auvjax import (
    actuators,
    allocation,
    check,
    closedloop,
    disturbances,
    model,
    montecarlo,
    params,
    plants,
    thrusters,
    trajectories,
)
from auvjax.params import VehicleFileError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BLUE_TOML = os.path.join(params.VEHICLES_DIR, "bluerov2_heavy.toml")

BLUE = thrusters.read_thrusters("bluerov2_heavy")
FALC = thrusters.read_thrusters("falcon")
BLUE_P, BLUE_MPC = params.read_vehicle("bluerov2_heavy")
FALCON_P = params.load_vehicle("falcon")

# BlueROV2 Heavy's T200 limits as printed in its file (N)
T200_MAX, T200_MIN = 51.436, -39.908
# Falcon's horizontal directions as printed, (0.8593, +-0.5115, 0), normalised by read_thrusters
_N = math.hypot(0.8593, 0.5115)
FC, FS = 0.8593 / _N, 0.5115 / _N
FALCON_H, FALCON_V = 119.83, 127.49  # N, horizontal and vertical limits (symmetric)

LIGHT_QP = closedloop.MPC_QP._replace(fallback=False, polish_first=None, polish_mid=None)


def _cast(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tree)


# --- 1. the configuration matrices B = [d; r x d], by hand -------------------------------------------------------


def test_bluerov2_heavy_configuration_matrix_by_hand():
    """Columns of B from the positions and directions printed in bluerov2_heavy.toml; r x d written out as
    (ry dz - rz dy, rz dx - rx dz, rx dy - ry dx). Tolerance 1e-12: the file's 0.70711 normalises to 1/sqrt(2)
    to rounding (1e-16)."""
    a = 1.0 / math.sqrt(2.0)
    B = BLUE.B
    assert B.shape == (6, 8) and BLUE.n == 8 and BLUE.actuated == (0, 1, 2, 3, 4, 5)
    cols = {
        # T1 r = (0.156, -0.111, -0.085), d = (-a, -a, 0): (0 - 0.085 a, 0.085 a - 0, -0.156 a - 0.111 a)
        0: [-a, -a, 0.0, -0.085 * a, 0.085 * a, -0.267 * a],
        # T4 r = (-0.156, 0.111, -0.085), d = (a, a, 0): (0 + 0.085 a, -0.085 a - 0, -0.156 a - 0.111 a)
        3: [a, a, 0.0, 0.085 * a, -0.085 * a, -0.267 * a],
        # T5 r = (0.120, -0.218, 0), d = (0, 0, -1): (0.218, 0.120, 0)
        4: [0.0, 0.0, -1.0, 0.218, 0.120, 0.0],
        # T8 r = (-0.120, 0.218, 0), d = (0, 0, -1): (-0.218, -0.120, 0)
        7: [0.0, 0.0, -1.0, -0.218, -0.120, 0.0],
    }
    for i, col in cols.items():
        np.testing.assert_allclose(B[:, i], col, rtol=0, atol=1e-12, err_msg=BLUE.names[i])


def test_falcon_configuration_matrix_by_hand():
    """Falcon: 4 vectored horizontals in the plane z = 0 (no roll or pitch moment) and a centreline vertical."""
    B = FALC.B
    assert B.shape == (6, 5) and FALC.actuated == (0, 1, 2, 5)
    cols = {
        # T1 r = (0.30, -0.20, 0), d = (c, s, 0): (0, 0, 0.30 s + 0.20 c)
        0: [FC, FS, 0.0, 0.0, 0.0, 0.30 * FS + 0.20 * FC],
        # T2 r = (0.30, 0.20, 0), d = (c, -s, 0): (0, 0, -0.30 s - 0.20 c)
        1: [FC, -FS, 0.0, 0.0, 0.0, -0.30 * FS - 0.20 * FC],
        # T3 r = (-0.30, -0.20, 0), d = (c, -s, 0): (0, 0, 0.30 s + 0.20 c)
        2: [FC, -FS, 0.0, 0.0, 0.0, 0.30 * FS + 0.20 * FC],
        # T5 r = (0, 0, 0.10), d = (0, 0, 1): (0, 0, 0)
        4: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    }
    for i, col in cols.items():
        np.testing.assert_allclose(B[:, i], col, rtol=0, atol=1e-12, err_msg=FALC.names[i])


def test_axis_capacity_by_hand():
    """The LP per axis against optima found by hand: each term of the axis' row at its own bound, the other
    actuated axes at zero. BlueROV2: surge a(-f1-f2+f3+f4) with f3 = f4 = f_max, f1 = f2 = f_min (its pitch
    0.085 a (f1+f2-f3-f4) is taken up by the verticals); roll 0.218 (f5-f6+f7-f8) with the reverse limit binding
    (heave zero makes f6 + f8 = -(f5 + f7)); heave forward (up) from four f_min. Tolerance rtol 1e-9 (HiGHS)."""
    a = 1.0 / math.sqrt(2.0)
    dF = T200_MAX - T200_MIN
    blue = [[2 * a * dF] * 2, [2 * a * dF] * 2, [4 * T200_MAX, -4 * T200_MIN], [0.218 * 4 * -T200_MIN] * 2,
            [0.120 * 4 * -T200_MIN] * 2, [2 * 0.267 * a * dF] * 2]
    np.testing.assert_allclose(thrusters.axis_capacity(BLUE), blue, rtol=1e-9)
    yaw = 4 * FALCON_H * (0.30 * FS + 0.20 * FC)
    falcon = [[4 * FALCON_H * FC] * 2, [4 * FALCON_H * FS] * 2, [FALCON_V] * 2, [0, 0], [0, 0], [yaw] * 2]
    np.testing.assert_allclose(thrusters.axis_capacity(FALC), falcon, rtol=1e-9, atol=1e-9)


# --- 8. top speeds, passive limits and the feasible time scale, by hand --------------------------------------------


def _root(lin, quad, cap):
    """v > 0 with lin v + quad v^2 = cap (quadratic formula; cap / lin without quadratic drag)."""
    return cap / lin if quad == 0 else (-lin + math.sqrt(lin * lin + 4 * quad * cap)) / (2 * quad)


def _hand_speeds():
    """(BlueROV2 (top, passive), Falcon (top, passive)) of the translational axes, from the files' numbers."""
    a = 1.0 / math.sqrt(2.0)
    dF = T200_MAX - T200_MIN
    blue_top = [_root(13.7, 141.0, 2 * a * dF), _root(0.0, 217.0, 2 * a * dF), _root(33.0, 190.0, -4 * T200_MIN)]
    blue_passive = [math.inf] * 3  # roll and pitch actuated
    falcon_top = [_root(26.9, 241.3, 4 * FALCON_H * FC), _root(35.8, 503.8, 4 * FALCON_H * FS),
                  _root(6.19, 119.1, FALCON_V)]
    # metacentric stiffness b g z_BG = 116.2 * 9.8 * 0.04298 N m/rad against the Munk stiffness (|A_j| - |A_i|) V^2:
    # pitch limits surge (|Z_dvz| 235.7 > |X_dvx| 167.6), roll limits heave (|Y_dvy| 477.2 > |Z_dvz| 235.7)
    K = 116.2 * 9.8 * 0.04298
    falcon_passive = [math.sqrt(K / (235.7 - 167.6)), math.inf, math.sqrt(K / (477.2 - 235.7))]
    return (blue_top, blue_passive), (falcon_top, falcon_passive)


def test_top_speed_and_passive_limit_by_hand():
    (bt, bp), (ft, fp) = _hand_speeds()
    np.testing.assert_allclose(thrusters.top_speed(BLUE_P, BLUE)[:3], bt, rtol=1e-9)  # rtol: the LP's capacity
    np.testing.assert_allclose(thrusters.top_speed(FALCON_P, FALC)[:3], ft, rtol=1e-9)
    np.testing.assert_allclose(thrusters.passive_speed_limit(BLUE_P, BLUE), bp, rtol=1e-12)
    np.testing.assert_allclose(thrusters.passive_speed_limit(FALCON_P, FALC), fp, rtol=1e-12)
    # Falcon's roll and pitch are unactuated: no thrust, so no top speed about them
    assert thrusters.top_speed(FALCON_P, FALC)[3] == 0.0 and thrusters.top_speed(FALCON_P, FALC)[4] == 0.0


def test_feasible_time_scale_of_the_raster_by_hand():
    """S = min(1, 0.8 min(top_i, passive_i) / peak_i) over x, y, z: the raster's legs run at 1 m/s in x and y
    and its depth at 3/22 m/s. Both vehicles are limited by their sway top speed. Tolerance 1e-6: the peak
    speed is measured on a float32 time grid (the x and y legs' differences are exact there; z carries float32
    rounding, 6e-4 relative, but does not bind)."""
    peak = [1.0, 1.0, 3.0 / 22.0]
    cases = ((_hand_speeds()[0], BLUE_P, BLUE, 1), (_hand_speeds()[1], FALCON_P, FALC, 1))
    for (top, passive), p, lay, limiting in cases:
        ratios = [0.8 * min(top[i], passive[i]) / peak[i] for i in range(3)]
        assert int(np.argmin(ratios)) == limiting
        want = min(1.0, min(ratios))
        assert thrusters.feasible_time_scale(p, lay, trajectories.RASTER) == pytest.approx(want, rel=1e-6)
    # by number: BlueROV2 0.8 sqrt(129.18 / 217) = 0.617, Falcon 0.530 (below the passive limits' 0.678 and 2.64)
    assert 0.61 < thrusters.feasible_time_scale(BLUE_P, BLUE, trajectories.RASTER) < 0.62
    assert 0.52 < thrusters.feasible_time_scale(FALCON_P, FALC, trajectories.RASTER) < 0.54


# --- 3. what a thruster delivers: deadband, limits, curve, lag ----------------------------------------------------


def test_steady_deadband_and_limits():
    f_cmd = jnp.array([0.39, -0.39, 0.41, -0.41, 60.0, -50.0, 0.4, 0.0])
    want = [0.0, 0.0, 0.41, -0.41, T200_MAX, T200_MIN, 0.4, 0.0]  # deadband 0.4 N: |f| < 0.4 gives nothing
    np.testing.assert_array_equal(np.asarray(thrusters.steady(BLUE, f_cmd)), want)


CURVED = thrusters.parse_table("curved.toml", {"actuated": ["surge"], "unit": [
    {"position": [0, 0, 0], "direction": [1, 0, 0], "f_max": 40.0, "f_min": -20.0,
     "curve_command": [-1, -0.5, 0, 0.5, 1], "curve_thrust": [-18, -6, 0, 10, 44]},
    {"position": [0, 0, 0], "direction": [2, 0, 0], "f_max": 40.0, "f_min": -20.0, "deadband": 1.0}]})


def test_steady_with_a_measured_curve():
    """Unit 0 is driven by the linear command c = f / f_max (f >= 0) or f / |f_min| and gives curve(c), linear
    between the points: f = 30 gives c = 0.75, 10 + (44 - 10) / 2 = 27; f = -15 gives c = -0.75, -6 - 6 = -12;
    f = -5 gives c = -0.25, -3; beyond the limits c stays at +-1. Unit 1 (no curve) keeps deadband and limits."""
    assert CURVED.has_curve and CURVED.direction[1] == (1.0, 0.0, 0.0)
    for cmd, want in (([30.0, 50.0], [27.0, 40.0]), ([-15.0, 0.5], [-12.0, 0.0]), ([-5.0, -25.0], [-3.0, -20.0]),
                      ([100.0, 1.5], [44.0, 1.5]), ([-100.0, -0.9], [-18.0, 0.0])):
        np.testing.assert_allclose(np.asarray(thrusters.steady(CURVED, jnp.array(cmd))), want, rtol=0, atol=1e-12)


def test_lag_step_response_and_zero_order():
    """Step response 1 - exp(-t/T) for each thruster's time constant; T = 0: the target at once (t = 0 too)."""
    tcs = (0.03, 0.0, 0.15, 0.03, 0.0, 0.1, 0.2, 0.5)
    lay = dataclasses.replace(BLUE, time_constant=tcs)
    f0, target = jnp.zeros(8), jnp.ones(8)
    for t in (0.0, 0.01, 0.05, 0.3):
        want = [1.0 if T == 0 else 1.0 - math.exp(-t / T) for T in tcs]
        np.testing.assert_allclose(np.asarray(thrusters.lag(lay, f0, target, t)), want, rtol=0, atol=1e-15)


def test_lag_against_an_ode_solver():
    """The exact lag from arbitrary forces against DOP853 on f' = (target - f) / T (rtol 1e-11, so 1e-9 here)."""
    tcs = np.array([0.03, 0.15, 0.1, 0.5])
    lay = thrusters.parse_table("lag.toml", {"actuated": ["surge"], "unit": [
        {"position": [0, 0, 0], "direction": [1, 0, 0], "f_max": 50.0, "f_min": -50.0, "time_constant": float(T)}
        for T in tcs]})
    f0, target = np.array([3.0, -20.0, 40.0, 0.5]), np.array([-10.0, 25.0, 40.0, -1.0])
    ref = solve_ivp(lambda t, f: (target - f) / tcs, (0.0, 0.2), f0, method="DOP853", rtol=1e-11, atol=1e-12,
                    t_eval=[0.02, 0.07, 0.2])
    for j, t in enumerate(ref.t):
        got = np.asarray(thrusters.lag(lay, jnp.asarray(f0), jnp.asarray(target), t))
        np.testing.assert_allclose(got, ref.y[:, j], rtol=0, atol=1e-9)
    # two samples of the exact lag are one of twice the length (the solution composes; rounding only)
    half = thrusters.lag(lay, jnp.asarray(f0), jnp.asarray(target), 0.05)
    np.testing.assert_allclose(np.asarray(thrusters.lag(lay, half, jnp.asarray(target), 0.05)),
                               np.asarray(thrusters.lag(lay, jnp.asarray(f0), jnp.asarray(target), 0.1)), atol=1e-13)


# --- 4. faults: the unit function, a control period against an RK4 reference, records and fault-aware allocation ---


def _fault(index, t, mode, eff=0.0):
    return thrusters.Fault(jnp.asarray(index, jnp.int32), jnp.asarray(t, jnp.float64),
                           jnp.asarray(thrusters.FAULT_MODES.index(mode), jnp.int32), jnp.asarray(eff, jnp.float64))


def test_faulted_modes():
    f, stuck = jnp.arange(1.0, 9.0), jnp.arange(10.0, 90.0, 10.0)
    for mode, value in (("zero", 0.0), ("stuck", 30.0), ("efficiency", 0.3 * 3.0)):
        fault = _fault(2, 1.0, mode, 0.3)
        np.testing.assert_array_equal(np.asarray(thrusters.faulted(fault, f, stuck, 0.999)), np.asarray(f))
        want = np.asarray(f).copy()
        want[2] = value
        np.testing.assert_allclose(np.asarray(thrusters.faulted(fault, f, stuck, 1.0)), want, rtol=0, atol=1e-15)
    none = thrusters.Fault(*(jnp.asarray(a) for a in thrusters.NO_FAULT))
    np.testing.assert_array_equal(np.asarray(thrusters.faulted(none, f, stuck, 1e9)), np.asarray(f))


# One control period (T = 0.5 s, 10 samples of one RK4 step) of BlueROV2 Heavy with its geometry and lag, the
# limits and deadband taken away, "pinv" allocation, a constant commanded wrench: each thruster's force is then
# F (1 - exp(-t / 0.03)) from rest, F = B^+ tau, and the fault acts on it from its time. The reference integrates
# the plant with plants.dynamic_step (the same RK4 steps at the same stage times) under tau(t) = B f(t).
LAGGED = dataclasses.replace(BLUE, f_max=(1e6,) * 8, f_min=(-1e6,) * 8, deadband=(0.0,) * 8)
ACT_LAGGED = actuators.Actuators(LAGGED, allocation="pinv", thrust_aware=False)
TAU_C = np.array([30.0, -20.0, 15.0, 1.0, -0.5, 2.0])
F_C = np.linalg.pinv(BLUE.B) @ TAU_C
S0 = jnp.array([0.0, 0.0, -5.0, 0.05, -0.03, 0.3])
V0 = jnp.array([0.3, 0.1, -0.1, 0.05, 0.02, 0.1])
TC = 0.03


@jax.jit
def _period(fault):
    st = actuators.init(ACT_LAGGED, jax.random.key(0), 0.5, jnp.float64)._replace(fault=fault)
    s1, v1, _, st1, rec = actuators.period(ACT_LAGGED, _cast(BLUE_P), 0.5, 10, lambda t, s, v, z: jnp.asarray(TAU_C),
                                           lambda s, v, z, tau_m, h: z, s=S0, v=V0, z=jnp.zeros(6), st=st,
                                           d=jnp.zeros(3), t0=0.0)
    return jnp.concatenate([s1, v1]), st1, rec


@jax.jit
def _reference(t_f, index, after):
    """The plant under tau(t) = B f(t), f(t) = F (1 - exp(-t/Tc)) with thruster ``index`` replaced by
    ``after(f_i(t))`` (a (2,) [scale, constant]: scale f_i + constant) from t_f on."""
    B = jnp.asarray(BLUE.B)

    def tau_fn(t, s, v):
        f = jnp.asarray(F_C) * (1.0 - jnp.exp(-t / TC))
        fi = after[0] * f[index] + after[1]
        return B @ jnp.where((jnp.arange(8) == index) & (t >= t_f), fi, f)

    s1, v1 = plants.dynamic_step(_cast(BLUE_P), S0, V0, tau_fn, jnp.zeros(3), 0.5, 10, timed=True)
    return jnp.concatenate([s1, v1])


# Tolerance 1e-10 on (s, v): the same RK4 steps at the same stage times; the two compute the same f(t) in a
# different order (the lag restarted at each sample, B B^+ tau against tau), 1e-15 relative per evaluation.
PERIOD_TOL = 1e-10


def test_period_without_fault_delivers_the_lagged_wrench():
    x, st1, rec = _period(_fault(-1, math.inf, "zero"))
    np.testing.assert_allclose(np.asarray(x), np.asarray(_reference(math.inf, 0, jnp.array([1.0, 0.0]))),
                               rtol=0, atol=PERIOD_TOL)
    np.testing.assert_allclose(np.asarray(rec.alloc.x), np.broadcast_to(F_C, (10, 8)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(st1.f), F_C * (1 - math.exp(-0.5 / TC)), rtol=0, atol=1e-12)
    assert float(np.max(np.asarray(rec.shortfall))) < 1e-12  # B B^+ tau = tau: nothing short


@pytest.mark.parametrize("index, t_f, mode, eff, after", [
    (2, 0.0, "zero", 0.0, (0.0, 0.0)),  # from the start
    (6, 0.26, "zero", 0.0, (0.0, 0.0)),  # inside sample 5 (stages at 0.25, 0.275, 0.3)
    (0, 0.26, "efficiency", 0.3, (0.3, 0.0)),
    (5, 0.1, "efficiency", 0.0, (0.0, 0.0)),  # efficiency 0 is a zero fault
], ids=["zero@0", "zero@0.26", "efficiency0.3@0.26", "efficiency0@0.1"])
def test_failed_thruster_delivers_nothing_or_its_fraction_from_its_time(index, t_f, mode, eff, after):
    x, _, _ = _period(_fault(index, t_f, mode, eff))
    np.testing.assert_allclose(np.asarray(x), np.asarray(_reference(t_f, index, jnp.array(after))), rtol=0,
                               atol=PERIOD_TOL)
    healthy = np.asarray(_reference(math.inf, 0, jnp.array([1.0, 0.0])))
    assert np.max(np.abs(np.asarray(x) - healthy)) > 1e-3  # the fault mattered (the test can tell)


def test_stuck_thruster_holds_its_force_at_the_fault_time():
    t_f = 0.07  # inside sample 1: the force there is F (1 - exp(-0.07/0.03)), 0.91 F; at the sample start 0.81 F
    x, st1, _ = _period(_fault(4, t_f, "stuck"))
    stuck = F_C[4] * (1.0 - math.exp(-t_f / TC))
    np.testing.assert_allclose(float(st1.f_stuck[4]), stuck, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(x), np.asarray(_reference(t_f, 4, jnp.array([0.0, stuck]))), rtol=0,
                               atol=PERIOD_TOL)


def test_fixed_fault_is_drawn_and_known_after_the_delay():
    for mode, gain in (("zero", 0.0), ("stuck", 0.0), ("efficiency", 0.5)):
        act = actuators.Actuators(BLUE, fault=thrusters.FaultSpec("fixed", 0, 1.0, mode=mode, aware=True))
        st = actuators.init(act, jax.random.key(3), 3.0, jnp.float64)
        got = (int(st.fault.index), float(st.fault.t), int(st.fault.mode))
        assert got == (0, 1.0, thrusters.FAULT_MODES.index(mode))
        st = st._replace(f_stuck=jnp.full(8, 7.0))
        for t, known in ((1.5, False), (1.999, False), (2.0, True), (5.0, True)):  # delay 1 s
            k = actuators.knowledge(act, st, t)
            want = np.ones(8)
            want[0] = gain if known else 1.0
            np.testing.assert_array_equal(np.asarray(k.gain), want)
            assert float(k.stuck[0]) == (7.0 if known and mode == "stuck" else 0.0)
            assert not np.any(np.asarray(k.stuck[1:]))
    blind = actuators.Actuators(BLUE, fault=thrusters.FaultSpec("fixed", 0, 1.0))  # not fault-aware: never knows
    np.testing.assert_array_equal(np.asarray(actuators.knowledge(blind, actuators.init(blind, jax.random.key(3), 3.0,
                                                                                      jnp.float64), 9.0).gain), 1.0)


def _first_random_draws(n_keys=20):
    spec = thrusters.FaultSpec("random")
    return [thrusters.draw_fault(spec, jax.random.fold_in(jax.random.key(11), i), 8, 3.0) for i in range(n_keys)]


def test_random_faults_cover_every_thruster_and_none():
    draws = _first_random_draws(40)
    idx = sorted({int(f.index) for f in draws})
    assert idx[0] == -1 and set(idx) <= set(range(-1, 8)) and len(idx) >= 6
    assert all(0.0 <= float(f.t) < 3.0 for f in draws if int(f.index) >= 0)


def test_random_draw_without_a_failed_thruster_has_no_fault_time():
    none = [f for f in _first_random_draws() if int(f.index) == -1]
    assert none, "no seed without a fault among the draws (choose more keys)"
    assert all(math.isinf(float(f.t)) for f in none)


# --- 4, 5. a short closed loop of BlueROV2 Heavy: fault records, fault-aware allocation, vmap over seeds -----------

ACT_RANDOM = actuators.Actuators(BLUE, fault=thrusters.FaultSpec("random", aware=True, delay=0.0))
SIM_RANDOM = closedloop.SimConfig(
    mpc=actuators.top_speed_mpc(ACT_RANDOM, BLUE_P, BLUE_MPC), plant="dynamic", controller="dob", n_steps=6,
    trajectory=trajectories.time_scaled(trajectories.RASTER, thrusters.feasible_time_scale(BLUE_P, BLUE,
                                                                                           trajectories.RASTER)),
    actuators=ACT_RANDOM, qp=LIGHT_QP)
DIST = disturbances.PAPER["random"]
SEED_KEYS = jnp.stack([jax.random.fold_in(jax.random.key(7), i) for i in range(4)])


def _simulate(key):
    return closedloop.simulate_traced(SIM_RANDOM, BLUE_P, BLUE_P, DIST, key)


@pytest.fixture(scope="module")
def random_runs():
    """(each seed's trace, the traces of the batch reversed): one program, run twice."""
    run = jax.jit(jax.vmap(_simulate))
    batched, swapped = run(SEED_KEYS), run(SEED_KEYS[::-1])
    one = [jax.tree.map(lambda a, i=i: np.asarray(a[i]), batched) for i in range(len(SEED_KEYS))]
    return one, batched, swapped


def _sample_times(tr):
    steps, samples = tr.act.period.alloc.gain.shape[:2]
    h = SIM_RANDOM.mpc.T / samples
    return np.asarray(tr.t)[:, None] + np.arange(samples)[None, :] * h  # as actuators.period: t0 + j h


def test_closed_loop_records_each_seeds_fault_and_aware_allocation_drops_it(random_runs):
    one, _, _ = random_runs
    faults = []
    for key, tr in zip(SEED_KEYS, one):
        drawn = thrusters.draw_fault(ACT_RANDOM.fault, jax.random.fold_in(key, closedloop.FAULT_KEY), 8,
                                     SIM_RANDOM.steps * SIM_RANDOM.mpc.T)
        idx, t_f = int(drawn.index), float(drawn.t)
        np.testing.assert_array_equal(np.asarray(tr.act.fault_index), idx)
        np.testing.assert_array_equal(np.asarray(tr.act.fault_t), t_f)
        faults.append((idx, t_f))
        gain, x = np.asarray(tr.act.period.alloc.gain), np.asarray(tr.act.period.alloc.x)
        known = np.zeros(gain.shape, bool)
        if idx >= 0:
            known[..., idx] = _sample_times(tr) >= t_f  # delay 0: known from the fault time on
        np.testing.assert_array_equal(gain, np.where(known, 0.0, 1.0))
        assert np.all(x[known] == 0.0)  # the failed thruster's column is zero: nothing allocated to it
        assert np.all(x >= np.asarray(BLUE.f_min)) and np.all(x <= np.asarray(BLUE.f_max))
    # the seeds' faults differ, and two fail within the run (3 s): thruster 3 at 0.04 s and 5 at 2.1 s
    assert len({i for i, _ in faults}) >= 3 and sum(i >= 0 and t < 3.0 for i, t in faults) >= 2
    i, t_f = next((i, t) for i, t in faults if i >= 0 and t > 1.0)
    tr = one[[f[0] for f in faults].index(i)]
    assert np.any(np.abs(np.asarray(tr.act.period.alloc.x)[..., i][_sample_times(tr) < t_f]) > 1.0)  # used before


def test_a_seeds_run_depends_only_on_its_key(random_runs):
    """The seeds under one vmap and the same program on the batch reversed: every Trace field of a seed,
    bit for bit, whatever its lane and neighbours (its fault, disturbance and allocation drawn from its key)."""
    _, batched, swapped = random_runs
    lanes.assert_lanes_follow_keys(batched, swapped)


def test_command_jitter_is_the_rms_change_of_each_command_over_its_limit(random_runs):
    """``montecarlo.command_jitter``: by hand on two thrusters (one toggling 0 / 10 N every sample: RMS
    change 10 N over f_max 50 N; one steady), then on each seed's allocated commands against a NumPy loop
    over the thrusters, in time order across the MPC steps."""
    x = jnp.asarray([[[0.0, 5.0], [10.0, 5.0]], [[0.0, 5.0], [10.0, 5.0]]])  # (steps, samples, thrusters)
    assert float(montecarlo.command_jitter(x, (50.0, 40.0))) == pytest.approx(0.1, abs=1e-15)
    one, _, _ = random_runs
    for tr in one:
        f = np.asarray(tr.act.period.alloc.x)
        flat = f.reshape(-1, f.shape[-1])
        want = np.mean([np.sqrt(np.mean(np.diff(flat[:, j]) ** 2)) / BLUE.f_max[j] for j in range(flat.shape[1])])
        got = float(montecarlo.command_jitter(jnp.asarray(f), BLUE.f_max))
        assert got == pytest.approx(want, rel=1e-12) and 0.0 < got < 1.0


# --- 6. ideal actuators, and perfect thrusters against them ---------------------------------------------------------

PERFECT = dataclasses.replace(BLUE, f_max=(1e6,) * 8, f_min=(-1e6,) * 8, deadband=(0.0,) * 8, time_constant=(0.0,) * 8)
SIM_IDEAL = closedloop.SimConfig(mpc=BLUE_MPC, plant="dynamic", n_steps=2, qp=LIGHT_QP)
SIM_PERFECT = dataclasses.replace(SIM_IDEAL, actuators=actuators.Actuators(PERFECT, allocation="pinv",
                                                                           thrust_aware=False))


@pytest.fixture(scope="module")
def ideal_and_perfect():
    return (closedloop.simulate(SIM_IDEAL, BLUE_P, BLUE_P), closedloop.simulate(SIM_PERFECT, BLUE_P, BLUE_P))


def test_perfect_thrusters_follow_the_ideal_wrench_up_to_the_control_rate_hold(ideal_and_perfect):
    """Unlimited, lag-free thrusters on all 6 axes (B B^+ = I) against the exact wrench, "paper" controller with
    the continuous inversion. The thrusters path evaluates the law at 20 Hz and holds it (h = 0.05 s), where the
    ideal one re-evaluates eq. (52) at every RK4 stage: over the first period the held wrench lags by tau' (t - t_j),
    so each axis' velocity falls short by about |tau(T) - tau(0)| h / (2 M_i). The measured shortfall must be that
    within [0.7, 1.1]: the estimate leaves out that a slower vehicle needs less drag (which shrinks the shortfall)
    and the curvature of tau(t) over the period."""
    ideal, perf = ideal_and_perfect
    assert ideal.act is None and perf.act is not None
    np.testing.assert_array_equal(np.asarray(perf.act.fault_index), -1)
    assert np.all(np.isinf(np.asarray(perf.act.fault_t)))
    # the first instant is the same state, QP and wrench
    np.testing.assert_allclose(np.asarray(perf.tau[0]), np.asarray(ideal.tau[0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(perf.act.period.tau_cmd[0, 0]), np.asarray(ideal.tau[0]), rtol=0, atol=1e-12)
    assert float(np.max(np.asarray(perf.act.period.shortfall))) < 1e-9  # the thrusters gave what was asked
    h = SIM_PERFECT.mpc.T / SIM_PERFECT.actuators.samples(SIM_PERFECT.mpc.T, SIM_PERFECT.substeps)
    est = np.abs(np.asarray(ideal.tau[1] - ideal.tau[0])) * h / (2 * np.asarray(model.M_diag(_cast(BLUE_P))))
    short = np.abs(np.asarray(perf.v[1] - ideal.v[1]))
    assert np.all(est > 1e-3), est  # every axis' wrench moves over the period
    ratio = short / est
    assert np.all((0.7 <= ratio) & (ratio <= 1.1)), ratio


# --- 2. the allocation QP against ProxSuite and the pseudoinverse ---------------------------------------------------


@jax.jit
def _alloc_blue(tau, gain):
    return _alloc_many(allocation.Allocator(BLUE, "qp"), tau, gain)


@jax.jit
def _alloc_falcon(tau, gain):
    return _alloc_many(allocation.Allocator(FALC, "qp"), tau, gain)


def _alloc_many(al, tau, gain):
    know = allocation.Knowledge(gain, jnp.zeros_like(gain))
    warm = allocation.init_warm(al, jnp.float64)
    f, rec, _ = jax.vmap(lambda t, k: allocation.allocate(al, t, k, warm))(tau, know)
    return f, rec


K = 12  # wrenches per group


def _wrenches(lay, seed):
    """Wrenches tau = B (g f) of random forces f in 10 %, 90 % and 300 % of the limits (small: nothing saturates;
    reachable; mostly unreachable), a failed thruster 1 (gain 0) in half of each group."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lay.f_min), np.asarray(lay.f_max)
    f = np.concatenate([rng.uniform(s * lo, s * hi, (K, lay.n)) for s in (0.1, 0.9, 3.0)])
    gain = np.ones_like(f)
    gain[np.arange(3 * K) % K >= K // 2, 1] = 0.0
    return (gain * f) @ lay.B.T, gain


@pytest.fixture(scope="module", params=["bluerov2_heavy", "falcon"])
def allocated(request):
    lay, fn = (BLUE, _alloc_blue) if request.param == "bluerov2_heavy" else (FALC, _alloc_falcon)
    tau, gain = _wrenches(lay, 0)
    f, rec = fn(jnp.asarray(tau), jnp.asarray(gain))
    return lay, tau, gain, np.asarray(f), jax.tree.map(np.asarray, rec)


def test_allocation_qp_against_proxsuite(allocated):
    """Every allocation QP (reachable ones hard, unreachable ones relaxed) against ProxSuite's solution of the
    same QP (``allocation.qp_of``), at the studies' tolerance 1e-6; forces never beyond a limit."""
    lay, tau, gain, f, rec = allocated
    al = allocation.Allocator(lay, "qp")
    assert rec.converged.all()
    assert not rec.relaxed[:2 * K].any() and rec.relaxed[2 * K:].sum() >= K // 2
    q = jax.vmap(lambda t, g: allocation.qp_of(al, t, g))(jnp.asarray(rec.tau), jnp.asarray(rec.gain))
    out = check.check_many(q, f, rec.relaxed, penalty=allocation.PENALTY)
    assert all(s == "PROXQP_SOLVED" for s in out["ref_status"])
    assert out["err_inf"].max() <= check.TOLERANCE["float64"], out["err_inf"]
    assert np.all(f >= np.asarray(lay.f_min)) and np.all(f <= np.asarray(lay.f_max))  # exactly, no tolerance
    assert np.all(f[gain == 0.0] == 0.0)  # a known failed thruster gets nothing


def test_allocation_qp_is_the_pseudoinverse_where_nothing_saturates(allocated):
    """Small wrenches: min ||f|| s.t. B_a f = tau_a is B_a^+ tau_a (NumPy's SVD pseudoinverse, the failed column
    zeroed), to 1e-8 (the solver's tolerance), and the wrench is met to 1e-9; reachable ones are met exactly."""
    lay, tau, gain, f, rec = allocated
    rows = list(lay.actuated)
    for i in range(2 * K):
        Ba = lay.B[rows] * gain[i]
        assert np.max(np.abs(Ba @ f[i] - tau[i, rows])) < 1e-9
        if i < K:
            fp = np.linalg.pinv(Ba) @ tau[i, rows]
            assert np.max(np.abs(fp) / np.minimum(np.asarray(lay.f_max), -np.asarray(lay.f_min))) < 0.5
            np.testing.assert_allclose(f[i], fp, rtol=0, atol=1e-8)


def test_pinv_allocation_clips_and_shortfall_masks_unactuated_axes():
    al = allocation.Allocator(FALC, "pinv")
    know = allocation.healthy(al, jnp.float64)
    big = jnp.array([2000.0, 0.0, 0.0, 5.0, 5.0, 0.0])  # surge beyond 411.9 N; roll and pitch not actuated
    f, rec, _ = allocation.allocate(al, big, know, allocation.init_warm(al, jnp.float64))
    np.testing.assert_allclose(np.asarray(f)[:4], FALCON_H, rtol=1e-15)  # all four horizontals at f_max
    assert bool(rec.relaxed)
    norm, axes = allocation.shortfall(al, big, jnp.asarray(FALC.B) @ f)
    want = 2000.0 - 4 * FALCON_H * FC  # the surge shortfall; roll and pitch (5 N m each) are not counted
    np.testing.assert_allclose(np.asarray(axes), [want, 0, 0, 0, 0, 0], rtol=1e-12, atol=1e-9)
    assert float(norm) == pytest.approx(want, rel=1e-12)


# --- 7. bad [thrusters] tables and hardware options at the CLI: one line, exit 2, nothing written ----------------


def _load_script(path):
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = _load_script(os.path.join(ROOT, "experiments", "monte_carlo.py"))


def _blue_text():
    with open(BLUE_TOML) as f:
        return f.read()


def _without_verticals(text):
    return text[:text.index('[[thrusters.unit]]\nname = "T5"')]


BAD_TABLES = [
    (lambda t: t.replace("position = [0.156, -0.111, -0.085]", "position = [0.156, -0.111]", 1),
     "thrusters.unit[0].position must be a list of 3 finite numbers, got [0.156, -0.111]"),
    (lambda t: t.replace("f_max = 51.436", "f_max = 0.0", 1),
     "thrusters.unit[0].f_max must be > 0 N (forward), got 0.0"),
    (lambda t: t.replace("f_min = -39.908", "f_min = 0.0", 1),
     "thrusters.unit[0].f_min must be < 0 N (reverse), got 0.0"),
    (lambda t: t.replace("time_constant = 0.03", "time_constant = -0.03", 1),
     "thrusters.unit[0].time_constant must be >= 0 s, got -0.03"),
    (lambda t: t.replace('name = "T1"', 'name = "T1"\ngain = 1.0', 1), "unknown key thrusters.unit[0].gain; allowed: "),
    (lambda t: t.replace("[thrusters]\n", "[thrusters]\nrpm = 3\n", 1), "unknown key thrusters.rpm"),
    (lambda t: _without_verticals(t).replace('"roll", "pitch", ', ""),
     "thrusters cannot produce heave (listed in thrusters.actuated)"),
    (_without_verticals, "thrusters cannot produce surge (listed in thrusters.actuated)"),  # its pitch needs verticals
    (lambda t: t.replace("deadband = 0.4", "deadband = 40.0", 1), "thrusters.unit[0].deadband must be in [0, min("),
    (lambda t: t.replace("direction = [-0.70711, -0.70711, 0.0]", "direction = [0, 0, 0]", 1),
     "thrusters.unit[0].direction must not be zero"),
    (lambda t: t.replace('actuated = ["surge"', 'actuated = ["surge", "surge"', 1),
     "thrusters.actuated must be a list"),
]


def _main(capsys, argv):
    with pytest.raises(SystemExit) as e:
        mc.main(argv)
    return e.value.code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize("change, needle", BAD_TABLES, ids=[n[:48] for _, n in BAD_TABLES])
def test_bad_thruster_tables_are_refused_in_one_line(tmp_path, capsys, change, needle):
    vehicle, out = tmp_path / "v.toml", tmp_path / "out"
    vehicle.write_text(change(_blue_text()))
    code, err = _main(capsys, ["--actuators", "thrusters", "--vehicle", str(vehicle), "--out", str(out)])
    assert code == 2 and len(err) == 1 and "error: --vehicle: v.toml: " + needle in err[0], err
    assert os.listdir(tmp_path) == ["v.toml"]
    with pytest.raises(VehicleFileError, match="^v.toml: " + re.escape(needle)):  # the library's own message
        thrusters.read_thrusters(str(vehicle))


BAD_OPTIONS = [
    (["--actuators", "thrusters", "--vehicle", "bluerov2_heavy", "--thruster-fault", "99@1"],
     "--thruster-fault: thruster 99 does not exist (bluerov2_heavy has 8: 0 .. 7)"),
    (["--actuators", "thrusters", "--plant", "kinematic"],
     "--actuators thrusters needs --plant dynamic (forces), got --plant kinematic"),
    (["--actuators", "thrusters", "--time-scale", "0"], "--time-scale must be a finite number > 0 and <= 4, got 0.0"),
    (["--actuators", "thrusters", "--time-scale", "fast"], "--time-scale must be a number or 'feasible', got 'fast'"),
    (["--actuators", "thrusters", "--thruster-fault", "1@"], "--thruster-fault must be none, random or I@T"),
    (["--actuators", "thrusters", "--allocation", "lsq"], "--allocation must be one of qp, pinv, got 'lsq'"),
    (["--actuators", "thrusters", "--fault-mode", "half"], "--fault-mode must be one of zero, stuck, efficiency"),
    (["--thruster-fault", "random"], "--thruster-fault random needs --actuators thrusters"),
    (["--time-scale", "feasible"], "--time-scale feasible needs --actuators thrusters"),
]


@pytest.mark.parametrize("args, needle", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_bad_hardware_options_are_refused_in_one_line(tmp_path, capsys, args, needle):
    code, err = _main(capsys, [*args, "--out", str(tmp_path / "out")])
    assert code == 2 and len(err) == 1 and needle in err[0] and "error:" in err[0], err
    assert os.listdir(tmp_path) == []


def test_vehicle_without_a_thruster_table_is_refused(tmp_path, capsys):
    vehicle = tmp_path / "v.toml"
    vehicle.write_text(_blue_text()[:_blue_text().index("[thrusters]")])
    assert thrusters.read_thrusters(str(vehicle)) is None
    code, err = _main(capsys, ["--actuators", "thrusters", "--vehicle", str(vehicle), "--out", str(tmp_path / "o")])
    assert code == 2 and len(err) == 1 and "--actuators thrusters: v.toml has no [thrusters] table" in err[0], err
    assert os.listdir(tmp_path) == ["v.toml"]


# --- the library's own argument errors -----------------------------------------------------------------------------


def test_fault_parsing_and_settings_errors():
    assert thrusters.parse_fault("none") == ("none", -1, 0.0)
    assert thrusters.parse_fault(" random ") == ("random", -1, 0.0)
    assert thrusters.parse_fault("3@2.5") == ("fixed", 3, 2.5)
    for bad in ("3@", "@1", "-1@2", "a@1", "2@-1", "2@nan", "2@inf", "2"):
        with pytest.raises(ValueError, match="--thruster-fault must be none, random or I@T"):
            thrusters.parse_fault(bad)
    with pytest.raises(ValueError, match="fault kind must be one of .*, got 'some'"):
        thrusters.FaultSpec("some")
    with pytest.raises(ValueError, match="fault mode must be one of"):
        thrusters.FaultSpec(mode="half")
    with pytest.raises(ValueError, match=r"fault efficiency must be in \[0, 1\), got 1.0"):
        thrusters.FaultSpec(efficiency=1.0)
    with pytest.raises(ValueError, match="fault detection delay must be >= 0 s, got -1"):
        thrusters.FaultSpec(delay=-1)
    with pytest.raises(ValueError, match=r"thruster 8 does not exist \(the vehicle has 8: 0 .. 7\)"):
        actuators.Actuators(BLUE, fault=thrusters.FaultSpec("fixed", 8, 1.0))
    with pytest.raises(ValueError, match="allocation must be one of"):
        allocation.Allocator(BLUE, "lsq")
    with pytest.raises(ValueError, match="control_hz 30 must give a whole number of samples per T = 0.5 s that "
                                         "divides substeps = 10"):
        closedloop.SimConfig(plant="dynamic", actuators=actuators.Actuators(BLUE, control_hz=30.0))
    with pytest.raises(ValueError, match="actuators \\(thrusters\\) need plant='dynamic'"):
        closedloop.SimConfig(plant="kinematic", actuators=actuators.Actuators(BLUE))


def test_curve_errors():
    unit = {"position": [0, 0, 0], "direction": [1, 0, 0], "f_max": 40.0, "f_min": -20.0}
    for extra, msg in (({"curve_command": [0, 1]}, "needs both curve_command and curve_thrust"),
                       ({"curve_command": [0, 1], "curve_thrust": [0]}, "must have the same length >= 2, got 2 and 1"),
                       ({"curve_command": [0, 0.5, 0.4], "curve_thrust": [0, 1, 2]}, "must increase within"),
                       ({"curve_command": [-2, 1], "curve_thrust": [0, 1]}, "must increase within")):
        with pytest.raises(VehicleFileError, match="c.toml: thrusters.unit\\[0\\]"):
            thrusters.parse_table("c.toml", {"unit": [{**unit, **extra}]})
        with pytest.raises(VehicleFileError, match=msg.replace("[", "\\[").replace("(", "\\(")):
            thrusters.parse_table("c.toml", {"unit": [{**unit, **extra}]})


def test_time_scale_with_ideal_actuators_slows_the_path(tmp_path):
    from auvjax import cli

    a = mc.build_parser().parse_args(["--time-scale", "0.5", "--out", str(tmp_path / "out")])
    mc.validate(a)
    sim, _ = cli.study_config(a)
    assert sim.actuators is None
    assert sim.trajectory.duration == 440.0 and cli.loss_after_s(a) == 10.0  # the raster's 220 s at half speed


@jax.jit
def _alloc_blue_attitude_first(tau, gain):
    return _alloc_many(allocation.Allocator(BLUE, "qp", ATTITUDE_FIRST), tau, gain)


ATTITUDE_FIRST = (1.0, 1.0, 1.0, 1e3, 1e3, 1.0)


def test_allocation_weights_put_the_heavy_axes_first():
    """W = 1000 on roll and pitch: on wrenches beyond the limits whose roll and pitch moments (3 N m at most)
    are reachable, the least-squares shortfall moves off roll and pitch onto the other axes: wherever W = I
    leaves more than 0.1 N m there, W = 1000 leaves at most 15 % of it (3-11 % on these draws; the weighted
    optimum trades W times the squared moment error against the force error, so it is not zero); the weighted
    QPs are ProxSuite's to 1e-6, and the weights are validated. (At W = 1e4 the warm ADMM left one of these
    QPs unconverged: large weights cost conditioning.)"""
    tau, gain = _wrenches(BLUE, 7)
    tau = tau[2 * K:].copy()  # the mostly unreachable group, its roll and pitch moments made small
    tau[:, 3:5] = np.random.default_rng(8).uniform(-3.0, 3.0, (K, 2))
    tau, gain = jnp.asarray(tau), jnp.asarray(gain[2 * K:])
    al = allocation.Allocator(BLUE, "qp", ATTITUDE_FIRST)
    f_w, rec = jax.tree.map(np.asarray, _alloc_blue_attitude_first(tau, gain))
    f_i, _ = jax.tree.map(np.asarray, _alloc_blue(tau, gain))

    def short(f):
        return np.abs(np.asarray(tau) - (np.asarray(BLUE.B) @ (f * np.asarray(gain)).T).T)[:, 3:5].max(axis=1)

    big = short(f_i) > 0.1
    assert big.sum() >= 3 and rec.relaxed.all() and rec.converged.all()
    assert np.all(short(f_w)[big] <= 0.15 * short(f_i)[big])
    q = jax.vmap(lambda t, g: allocation.qp_of(al, t, g))(jnp.asarray(rec.tau), jnp.asarray(rec.gain))
    out = check.check_many(q, f_w, rec.relaxed, penalty=allocation.PENALTY)
    assert out["err_inf"].max() <= check.TOLERANCE["float64"], out["err_inf"]
    with pytest.raises(ValueError, match="6 positive numbers"):
        allocation.Allocator(BLUE, "qp", (1.0, 0.0, 1.0, 1.0, 1.0, 1.0))
