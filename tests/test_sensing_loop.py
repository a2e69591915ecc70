"""Sensors and the EKF in the closed loop (``SimConfig.sensing``, ``auvjax.sensing``): perfect sensing is
today's loop, seeds are independent of batching, the estimate stays close on a short nominal run, and
``--sensors`` is validated at the command line. Tiny shapes: 2-3 MPC steps of the raster."""

from __future__ import annotations

import dataclasses
import importlib.util
import os

import jax
import lanes
import numpy as np
import pytest

from auvjax import cli, closedloop, montecarlo, sensing, sensors
from auvjax.disturbances import DisturbanceParams
from auvjax.params import FALCON

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASE = closedloop.SimConfig(plant="dynamic", controller="dob", n_steps=3)
SENSED = dataclasses.replace(BASE, sensing=sensors.DEFAULT)
DIST = DisturbanceParams()


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_perfect_sensing_is_todays_loop():
    """``sensing=PERFECT`` is not a code path: the same Trace, bit for bit, as ``sensing=None``."""
    cfg = dataclasses.replace(BASE, n_steps=2)
    perfect = dataclasses.replace(cfg, sensing=sensors.PERFECT)
    assert not perfect.sensed and SENSED.sensed
    key = jax.random.key(5)
    a = closedloop.simulate(cfg, FALCON, FALCON, DIST, key)
    b = closedloop.simulate(perfect, FALCON, FALCON, DIST, key)
    assert a.est is None and b.est is None
    _leaves_equal(a, b)


@pytest.fixture(scope="module")
def sensed_runs():
    """Seeds 0 and 1 in one batch and the same program on the batch reversed: one compile."""
    keys = jax.vmap(lambda i: montecarlo.seed_keys(jax.random.key(0), i).disturbance)(np.arange(2))
    run = jax.jit(jax.vmap(lambda k: closedloop.simulate_traced(SENSED, FALCON, FALCON, DIST, k)))
    batched, swapped = run(keys), run(keys[::-1])
    single = [jax.tree.map(lambda a, i=i: np.asarray(a[i]), batched) for i in range(2)]
    return batched, swapped, single


def test_sensed_lane_depends_only_on_its_key(sensed_runs):
    """A seed's sensed run does not depend on its lane or its neighbour (the sensors' and the filter's
    keys are folded from the run's key): seed i's lane of the batch equals, bit for bit, its lane of the
    reversed batch."""
    batched, swapped, _ = sensed_runs
    lanes.assert_lanes_follow_keys(batched, swapped)
    # the two seeds draw different sensor noise
    assert not np.allclose(np.asarray(batched.est.nees[0]), np.asarray(batched.est.nees[1]))


def test_sensed_estimate_is_close(sensed_runs):
    """Nominal model, default sensors, 1.5 s: the estimate is finite and near the truth. Bounds: a few of
    the filter's own sigmas (P0: 0.5 m, 0.05 rad, 0.05 m/s; the fix is 0.1 m at 1 Hz, the DVL 0.02 m/s)."""
    _, _, single = sensed_runs
    for tr in single:
        e = tr.est
        for f in ("err_pos", "err_att", "err_vel", "err_rate", "nees"):
            assert np.all(np.isfinite(np.asarray(getattr(e, f)))), f
        assert np.max(e.err_pos) < 2.0 and np.max(e.err_att) < 0.2 and np.max(e.err_vel) < 0.2
        assert np.asarray(e.err_pos)[-1] < 0.5  # one fix (t = 1 s) in
        np.testing.assert_allclose(np.asarray(e.s_hat[0]), np.asarray(tr.s[0]), atol=2.5)  # the prior's draw
        assert np.all(np.isfinite(np.asarray(tr.cte))) and np.all(np.asarray(e.dvl_dropouts) >= 0)
        res = montecarlo.reduce_trace(montecarlo.MCConfig(sim=SENSED), np.zeros(0), tr)
        np.testing.assert_array_equal(np.asarray(res.s), np.asarray(e.s_hat))  # the QPs were built on the estimate
        assert 0.0 <= float(res.sensing.nees_in_bounds_fraction) <= 1.0


def test_sensing_config_errors():
    with pytest.raises(ValueError, match="needs plant='dynamic'"):
        closedloop.SimConfig(sensing=sensors.DEFAULT)
    with pytest.raises(ValueError, match="whole number of samples"):
        closedloop.SimConfig(plant="dynamic", substeps=4, sensing=sensors.DEFAULT)
    assert cli.SENSOR_NAMES == tuple(sensors.NAMED)
    assert sensing.NEES_DIM == 18


def _load_mc():
    path = os.path.join(ROOT, "experiments", "monte_carlo.py")
    spec = importlib.util.spec_from_file_location("monte_carlo_sensing", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv, needle", [
    (["--sensors", "bogus"], "--sensors must be one of perfect, default, default_x2, default_x4 or a .toml file"),
    (["--sensors", "default", "--plant", "kinematic"], "--sensors default needs --plant dynamic"),
    (["--sensors", "missing.toml"], "--sensors: missing.toml: cannot read"),
])
def test_bad_sensors_refused(tmp_path, capsys, argv, needle):
    """One line, exit 2, nothing written."""
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        _load_mc().main(argv + ["--seeds", "2", "--steps", "12", "--no-figures", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2
    assert len(err) == 1 and needle in err[0], err
    assert os.listdir(tmp_path) == []
