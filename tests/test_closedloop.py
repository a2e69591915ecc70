"""Closed loop (Algorithm 1): reproducibility, batching, tracking, and every QP against ProxSuite."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import check, closedloop, disturbances, metrics
from auvjax.params import FALCON

FULL = closedloop.SimConfig()  # raster, kinematic plant, 440 steps
RANDOM = disturbances.parse("random")


@pytest.fixture(scope="module")
def kin_none():
    return closedloop.simulate(FULL)


@pytest.fixture(scope="module")
def dyn_none():
    return closedloop.simulate(closedloop.SimConfig(plant="dynamic"))


def test_no_disturbance_raster_statistics_recorded(kin_none):
    """Regression values recorded from this implementation (kinematic plant, raster, no
    disturbance, samples t > 5 s). The paper's Table 2 gives max 0.6613, min 0.0000, mean 0.0137:
    the mean agrees to 0.3 mm, the max (at t = 5.5 s, the end of the start-up) to 6 cm
    (docs/reproduction.md)."""
    st = metrics.stats(kin_none.cte, kin_none.t)
    np.testing.assert_allclose(float(st.max), 0.6018706377453314, rtol=1e-6)
    np.testing.assert_allclose(float(st.mean), 0.013934722758202336, rtol=1e-6)
    assert float(st.min) < 1e-9
    assert abs(float(st.mean) - 0.0137) < 0.001 and abs(float(st.max) - 0.6613) < 0.1


def test_dynamic_plant_tracks_about_as_well_as_kinematic(kin_none, dyn_none):
    """Nominal parameters: the continuous dynamic inversion realises the commanded
    acceleration exactly, so the dynamic plant lags the kinematic one by the velocity
    ramp within each period only. Bound: mean error within 5 cm, max within 50 %."""
    k = metrics.stats(kin_none.cte, kin_none.t)
    d = metrics.stats(dyn_none.cte, dyn_none.t)
    assert float(d.mean) <= float(k.mean) + 0.05
    assert float(d.max) <= 1.5 * float(k.max)
    assert bool(jnp.all(jnp.isfinite(dyn_none.s)))


def test_every_qp_of_a_disturbed_raster_run_matches_proxsuite():
    """All 440 QPs of a raster run with random disturbance, float64: <= 1e-6 (the product's
    stated bound; measured about 5e-8)."""
    tr = closedloop.simulate(FULL, FALCON, FALCON, RANDOM, jax.random.key(3))
    res = check.check_many(closedloop.qp_data(FULL, tr), tr.qp_x, tr.qp_relaxed, penalty=FULL.qp.penalty)
    assert all(s == "PROXQP_SOLVED" for s in res["ref_status"])
    assert res["err_inf"].max() <= 1e-6
    assert bool(jnp.all(tr.qp_converged)) and not bool(jnp.any(tr.qp_relaxed))
    # the first steps saturate the input box: the check covers active constraints
    assert np.sum(np.isclose(np.abs(np.asarray(tr.qp_x[0])), 0.2)) >= 10


def test_float32_qps_within_stated_bound():
    """float32 bound 1e-4 (measured up to 4e-5 over all QPs of the 8 raster runs)."""
    cfg = closedloop.SimConfig(n_steps=30, dtype="float32")
    tr = closedloop.simulate(cfg, FALCON, FALCON, RANDOM, jax.random.key(0))
    assert tr.s.dtype == jnp.float32
    res = check.check_many(closedloop.qp_data(cfg, tr), tr.qp_x, tr.qp_relaxed, penalty=cfg.qp.penalty)
    assert res["err_inf"].max() <= 1e-4


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="plant must be one of"):
        closedloop.SimConfig(plant="submarine")
    with pytest.raises(ValueError, match="dtype must be"):
        closedloop.SimConfig(dtype="float16")
    with pytest.raises(ValueError, match="disturbance must be"):
        disturbances.parse("tsunami")


def test_waypoint_raster_from_its_corners_tracks_like_the_built_in_one(kin_none):
    """The raster's six corners as a waypoint path (linear in time, eq. 64 is piecewise linear):
    the reference agrees with eq. (64) to rounding at every sampling instant and past the end,
    and the closed loop tracks it with the same statistics (rounding differences only)."""
    from auvjax import trajectories, waypoints

    t = (0.0, 60.0, 80.0, 140.0, 160.0, 220.0)
    corners = waypoints.Waypoints(t, tuple(tuple(float(x) for x in trajectories.raster(jnp.asarray(c))) for c in t))
    path = trajectories.from_waypoints("corners", corners)
    assert path.n_steps(0.5) == FULL.steps
    ts = jnp.arange(0.0, 230.0, 0.25)  # past the end: the last leg continues, as eq. (64)'s does
    np.testing.assert_allclose(jax.vmap(path)(ts), jax.vmap(trajectories.raster)(ts), atol=1e-12)
    tr = closedloop.simulate(closedloop.SimConfig(trajectory=path))
    a, b = metrics.stats(tr.cte, tr.t), metrics.stats(kin_none.cte, kin_none.t)
    np.testing.assert_allclose([a.max, a.mean, a.rms], [b.max, b.mean, b.rms], rtol=1e-9)
    np.testing.assert_allclose(tr.s, kin_none.s, atol=1e-9)
