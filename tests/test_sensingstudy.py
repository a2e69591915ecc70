"""The sensing study (``auvjax.sensingstudy``, ``experiments/estimation.py``) on a tiny design: Falcon, dob, ideal
actuators, perfect and default sensing, 2 seeds, 12 steps (two compiles), and its row reductions by hand."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os

import jax
import numpy as np
import pandas as pd
import pytest

from auvjax import cli, closedloop, disturbances, mcstudy, montecarlo, runstore, sensing, sensingstudy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script():
    spec = importlib.util.spec_from_file_location("estimation", os.path.join(ROOT, "experiments", "estimation.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_point_row_by_hand():
    """A lost seed leaves the cte median, a diverged seed the estimation columns; perfect rows have none."""
    pt = sensingstudy.Point("falcon", "dob", "ideal", "default")
    per_seed = pd.DataFrame(dict(lost=[False, False, True, True], diverged=[False, False, False, True],
                                 cte_mean_m=[1.0, 3.0, 50.0, float("nan")],
                                 est_rmse_pos_m=[0.1, 0.2, 0.9, float("nan")],
                                 est_rmse_vel_mps=[0.01, 0.03, 0.02, float("nan")],
                                 nees_mean=[10.0, 20.0, 60.0, float("nan")],
                                 nees_in_bounds_fraction=[1.0, 0.5, 0.0, float("nan")]))
    row = sensingstudy.point_row(pt, per_seed)
    assert (row["n_seeds"], row["lost_fraction"], row["cte_mean_median_m"]) == (4, 0.5, 2.0)
    assert (row["est_rmse_pos_median_m"], row["est_rmse_vel_median_mps"]) == (0.2, 0.02)
    assert (row["nees_mean"], row["state_dim"], row["nees_in_bounds_fraction"]) == (30.0, 18, 0.5)
    perfect = sensingstudy.point_row(pt._replace(sensing="perfect"), per_seed.iloc[:, :3])
    assert all(math.isnan(perfect[c]) for c in sensingstudy.ESTIMATION_COLUMNS)
    ci = sensingstudy.with_intervals(sensingstudy.table([row]))
    assert 0.0 < ci.lost_ci95_low[0] < 0.5 < ci.lost_ci95_high[0] < 1.0


def test_estimation_script_tiny(tmp_path):
    # the direct run first: the script's perfect point is the same program (its in-memory cache is cleared
    # after each point, so run after the script this one would be traced again)
    a = argparse.Namespace(vehicle="falcon", plant="dynamic", controller="dob", trajectory="raster", dtype="float64",
                           steps=12, qp_iters=100)
    sim, vehicle = cli.study_config(a)
    cfg = montecarlo.MCConfig(sim=sim, vector_width=cli.vector_width(0), vehicle=vehicle)
    st = mcstudy.run_study(cfg, disturbances.parse("random"), jax.random.key(0), 0, 2, 64, 0, runstore.NoStore())
    direct = mcstudy.seed_table(st.batches, [])
    out = tmp_path / "est"
    argv = ["--vehicles", "falcon", "--controllers", "dob", "--sensing", "perfect,default", "--actuators", "ideal",
            "--seeds", "2", "--steps", "12", "--quiet", "--out", str(out)]
    assert _script().main(argv) == 0
    df = pd.read_csv(out / "consistency.csv")
    assert list(df.columns) == list(sensingstudy.COLUMNS)
    assert list(df.sensing) == ["perfect", "default"] and (df.n_seeds == 2).all()
    perfect, sensed = df.iloc[0], df.iloc[1]
    assert perfect[list(sensingstudy.ESTIMATION_COLUMNS)].isna().all()
    assert sensed.state_dim == sensing.NEES_DIM and 0.0 <= sensed.nees_in_bounds_fraction <= 1.0
    seeds = pd.read_csv(out / "per_seed.csv")
    mine = seeds[seeds.sensing == "default"]
    assert len(mine) == 2 and mine.nees_mean.notna().all()
    # nees_mean is the mean over seeds of the per-seed mean over steps; the RMSE columns are medians
    np.testing.assert_allclose(sensed.nees_mean, mine.nees_mean.mean(), rtol=1e-12)
    np.testing.assert_allclose(sensed.est_rmse_pos_median_m, mine.est_rmse_pos_m.median(), rtol=1e-12)

    # the perfect row equals a direct Monte Carlo run of the same closed loop, configured without the study
    assert perfect.cte_mean_median_m == pytest.approx(float(np.median(direct.cte_mean_m)), rel=1e-12)
    assert perfect.lost_fraction == direct.lost.mean()

    cfg_json = json.loads((out / "config.json").read_text())
    assert cfg_json["options"]["seeds"] == 2 and len(cfg_json["points_s"]) == 2 and "git_commit" in cfg_json
    assert (out / "consistency.png").is_file()
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary files left


def test_bad_input_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x"
    bad = tmp_path / "s.toml"
    # a valid [sensors] table at 10 Hz, but the thrusters' control rate is 20 Hz
    bad.write_text("[sensors]\ncontrol_rate = 10.0\n" + "".join(f"[sensors.{s}]\nrate = 10.0\n" for s in
                                                                ("ahrs", "gyro", "depth")))
    for argv, needle in ((["--sensing", "perfect,noisy"], "--sensing"), (["--actuators", "ideal,magic"], "--actuators"),
                         (["--sensing", str(bad), "--actuators", "thrusters", "--vehicles", "falcon"], "control_rate"),
                         (["--water-noise", "redraw", "--disturbance", "random+current"], "--water-noise redraw"),
                         (["--water-noise", "often"], "--water-noise")):
        with pytest.raises(SystemExit) as e:
            _script().main(argv + ["--out", str(out)])
        assert e.value.code == 2 and needle in capsys.readouterr().err
    assert not out.exists()


def test_matched_water_noise_by_hand():
    """--water-noise matched: q_c,i = sigma_i^2 / T for the paper's random disturbance (0.4, 0.3, 0.2 m/s,
    T = 0.5 s: 0.32, 0.18, 0.08 (m/s)^2/s), the default q_c where there is no random part; the rest of q
    unchanged; and the point's loop carries it."""
    from auvjax import estimator

    q = estimator.ProcessNoise()
    m = estimator.matched_water_noise(q, disturbances.PAPER["random"], 0.5)
    np.testing.assert_allclose(m.q_c, [0.32, 0.18, 0.08], rtol=1e-12)
    assert m._replace(q_c=q.q_c) == q
    assert estimator.matched_water_noise(q, disturbances.parse("current"), 0.5) == q
    cfg = montecarlo.MCConfig(sim=closedloop.SimConfig(plant="dynamic", n_steps=12))
    c = sensingstudy.configure(cfg, sensingstudy.Point("falcon", "dob", "ideal", "default"), m)
    assert c.sim.est_noise == m and c.sim.sensed


def test_redraw_water_noise_and_reset_by_hand():
    """--water-noise redraw: the filter's c is reset at every sampling instant to mean 0, variance sigma_i^2
    and no covariance with the other states, on the axes the random disturbance redraws (0.4, 0.3, 0.2 m/s);
    refused with a current or a wave; the rest of q unchanged; and the sensing stage applies the reset at the
    sampling instant (``Tick.start``), not in its samples."""
    import jax.numpy as jnp

    from auvjax import estimator, sensors

    q = estimator.ProcessNoise()
    r = estimator.redraw_water_noise(q, disturbances.PAPER["random"])
    assert r.redraw == (0.4, 0.3, 0.2) and r._replace(redraw=q.redraw) == q
    for spec in ("random+current", "random+wave", "current"):
        with pytest.raises(ValueError, match="random disturbance alone"):
            estimator.redraw_water_noise(q, disturbances.parse(spec))

    rng = np.random.default_rng(3)
    A = rng.normal(size=(18, 18))
    P = A @ A.T / 18 + 0.1 * np.eye(18)
    x = rng.normal(size=18)
    est = estimator.redraw_water(estimator.EstState(jnp.asarray(x), jnp.asarray(P)), (0.4, 0.0, 0.2))
    x1, P1 = np.asarray(est.x), np.asarray(est.P)
    c = [15, 17]  # the axes redrawn; axis 16 (std 0) is left as it was
    keep = [i for i in range(18) if i not in c]
    np.testing.assert_array_equal(x1[keep], x[keep])
    np.testing.assert_array_equal(x1[c], 0.0)
    np.testing.assert_array_equal(P1[np.ix_(keep, keep)], P[np.ix_(keep, keep)])
    np.testing.assert_array_equal(P1[np.ix_(c, c)], np.diag([0.4**2, 0.2**2]))
    np.testing.assert_array_equal(P1[np.ix_(c, keep)], 0.0)
    np.testing.assert_array_equal(P1, P1.T)
    assert np.linalg.eigvalsh(P1).min() > 0

    cfg = sensors.DEFAULT
    e = sensing.State(estimator.EstState(jnp.asarray(x), jnp.asarray(P)), sensors.init(cfg, jax.random.key(1)))
    s, v, tau, d = jnp.zeros(6), jnp.full(6, 0.1), jnp.full(6, 5.0), jnp.asarray([0.1, -0.2, 0.05])

    def tick(qn, j, e=e):
        t = sensing.Tick(cfg, montecarlo.FALCON, qn, jax.random.key(2), d, jnp.asarray(40))
        return t.tick(e, s, v, tau, jnp.asarray(j))[0].est

    def start(qn):
        return sensing.Tick(cfg, montecarlo.FALCON, qn, jax.random.key(2), d, jnp.asarray(40)).start(e)

    assert start(q) is e  # no redraw modelled: the stage as it was
    e0 = start(r)  # at the sampling instant, before sample 0: the reset
    np.testing.assert_array_equal(np.asarray(e0.est.P), np.asarray(estimator.redraw_water(e.est, r.redraw).P))
    np.testing.assert_array_equal(np.asarray(e0.est.x), np.asarray(estimator.redraw_water(e.est, r.redraw).x))
    for j in (0, 1):  # the samples themselves: the same filter with and without the redraw
        plain, redrawn = tick(q, j), tick(r, j)
        np.testing.assert_array_equal(np.asarray(redrawn.P), np.asarray(plain.P))
        np.testing.assert_array_equal(np.asarray(redrawn.x), np.asarray(plain.x))
    assert not np.allclose(np.asarray(tick(r, 0, e0).P), np.asarray(tick(r, 0).P))
