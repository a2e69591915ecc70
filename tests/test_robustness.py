"""Loss-of-tracking detection, the margin study's intervals and grids, and experiments/robustness.py end to end."""

import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy import stats

from auvjax import cli, closedloop, mcstudy, montecarlo, params, robustness

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "robustness.py")


class _Tr:
    """The fields of a closedloop.Trace that ``montecarlo.loss`` reads."""

    def __init__(self, t, s, cte):
        self.t, self.s, self.cte = jnp.asarray(t), jnp.asarray(s), jnp.asarray(cte)


def _planted(n=100, T=0.5):
    t = np.arange(n) * T
    return t, np.zeros((n, 6)), np.full(n, 0.3)


def test_loss_detection_on_planted_divergences():
    t, s, cte = _planted()
    lost, ttl = montecarlo.loss(_Tr(t, s, cte), 5.0)
    assert not bool(lost) and np.isnan(float(ttl))
    cte1 = cte.copy()
    cte1[:10] = 6.3  # the start-up transient (t < 5 s) does not count
    assert not bool(montecarlo.loss(_Tr(t, s, cte1), 5.0)[0])
    cte2 = cte.copy()
    cte2[40:] = 5.01  # passes the threshold at t = 20 s
    lost, ttl = montecarlo.loss(_Tr(t, s, cte2), 5.0)
    assert bool(lost) and float(ttl) == 20.0
    assert not bool(montecarlo.loss(_Tr(t, s, cte2), 6.0)[0])  # the threshold is an option
    s3 = s.copy()
    s3[30:, 4] = 0.5 * np.pi  # pitch at the singularity at t = 15 s (sane envelope)
    assert float(montecarlo.loss(_Tr(t, s3, cte), 5.0)[1]) == 15.0
    s4 = s.copy()
    s4[4, 0] = np.nan  # non-finite at t = 2 s, inside the start-up: still lost
    cte4 = cte.copy()
    cte4[4] = np.nan
    assert float(montecarlo.loss(_Tr(t, s4, cte4), 5.0)[1]) == 2.0


def _per_seed(lost, cte_mean):
    n = len(lost)
    lost = np.asarray(lost, bool)
    return pd.DataFrame(dict(seed=np.arange(n), cte_mean_m=cte_mean, cte_max_m=np.asarray(cte_mean) * 3,
                             cte_min_m=0.0, cte_rms_m=cte_mean, cte_final_m=cte_mean, qp_residual_max=1e-9,
                             qp_check_max_err=np.nan, state_limit_relaxed_steps=0, qp_not_converged_steps=0,
                             diverged=False, lost=lost, time_to_loss_s=np.where(lost, 12.0, np.nan)))


def test_summary_excludes_lost_seeds_and_counts_them():
    """summary.csv (mcstudy.summary_table): statistics over the seeds that kept the path, the lost
    ones counted beside every statistic (n_lost, lost_fraction) and in the row 'lost'."""
    cte = np.array([0.4, 0.5, 30.0, 0.6, 45.0])
    summ = mcstudy.summary_table(_per_seed([False, False, True, False, True], cte)).set_index("metric")
    row = summ.loc["cte_mean_m"]
    assert row["n"] == 3
    np.testing.assert_allclose(row["mean"], 0.5)
    assert row["n_lost"] == 2 and row["lost_fraction"] == pytest.approx(0.4)
    assert summ.loc["lost", "n"] == 5 and summ.loc["lost", "mean"] == pytest.approx(0.4)


@pytest.mark.parametrize("k, n", [(0, 100), (1, 100), (37, 100), (99, 100), (100, 100), (3, 7), (0, 1), (1, 1)])
def test_wilson_interval_equals_scipy(k, n):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(robustness.wilson_interval(k, n), (ref.low, ref.high), rtol=1e-12, atol=1e-15)


def test_margin_row_and_fractions():
    lost = np.array([True, False, True, False, False])
    row = robustness.margin_row("paper", "all", 0.05, lost, [10.0, np.nan, 14.0, np.nan, np.nan],
                                [20.0, 0.4, 30.0, 0.5, 0.6])
    assert list(row) == list(robustness.MARGIN_COLUMNS)
    assert row["lost_fraction"] == 0.4 and row["time_to_loss_median_s"] == 12.0 and row["cte_mean_median_m"] == 0.5
    ref = stats.binomtest(2, 5).proportion_ci(method="wilson")
    np.testing.assert_allclose([row["lost_ci95_low"], row["lost_ci95_high"]], [ref.low, ref.high], rtol=1e-12)
    f = robustness.fractions("added_mass", 0.1)
    assert f.shape == (len(params.PERTURBABLE),)
    assert {n for n, x in zip(params.PERTURBABLE, f) if x == 0.1} == set(params.ADDED_MASS)
    assert np.all(robustness.fractions("all", 0.0) == 0.0)
    with pytest.raises(ValueError, match="group must be one of"):
        robustness.fractions("fins", 0.1)


def test_held_rigid_body_errors_and_centre_offsets():
    """The rigid body at measurement accuracy held under a group's sweep: relative sizes on m and b,
    absolute ones (m) on the centre offsets, the design's names with the offsets only where it needs them."""
    held = params.parse_param_error(params.RIGID_BODY)
    assert held == (("m", 0.02), ("b", 0.02), ("xB_offset", 0.01), ("yB_offset", 0.01), ("zB_offset", 0.01))
    assert robustness.param_error(["hydrodynamic"]) is robustness.PARAM_ERROR  # old designs draw as before
    names = robustness.param_error(["hydrodynamic"], held)
    assert [n for n, _ in names] == list(params.PERTURBABLE) + list(params.OFFSETS)
    f = dict(zip([n for n, _ in names], robustness.fractions("hydrodynamic", 0.3, held, names)))
    assert {n for n, x in f.items() if x == 0.3} == set(params.GROUPS["hydrodynamic"])
    assert f["m"] == f["b"] == 0.02 and f["zB_offset"] == 0.01 and f["xB"] == 0.0
    m = list(f).index("m")
    assert robustness.fractions("restoring", 0.5, held, names)[m] == 0.5  # the larger size
    np.testing.assert_array_equal(robustness.fractions("all", 0.0, held, names),  # error 0: held only, any group
                                  robustness.fractions("added_mass", 0.0, held, names))
    with pytest.raises(ValueError, match="not perturbed"):
        robustness.fractions("cob_offset", 0.01)  # the old names have no offsets


def test_offsets_are_added_and_leave_the_relative_draws_alone():
    """``draw_scales``: without offsets exactly 1 + e U(-1, 1) of the key (the draws of every earlier
    study); with them the relative draws unchanged and each offset e U' from the key folded with 1,
    which ``perturb`` adds (m) to its centre after the scales."""
    import jax

    key = jax.random.key(7)
    rel = params.parse_param_error("added_mass=0.3,zB=0.5")
    u = jax.random.uniform(key, (len(rel),), minval=-1.0, maxval=1.0)
    np.testing.assert_array_equal(montecarlo.draw_scales(key, rel), 1.0 + jnp.asarray([0.3] * 6 + [0.5]) * u)
    both = params.parse_param_error("added_mass=0.3,zB=0.5,cob_offset=0.01")
    d = np.asarray(montecarlo.draw_scales(key, both))
    np.testing.assert_array_equal(d[:7], montecarlo.draw_scales(key, rel))
    u_off = jax.random.uniform(jax.random.fold_in(key, 1), (3,), minval=-1.0, maxval=1.0)
    np.testing.assert_array_equal(d[7:], 0.01 * np.asarray(u_off))
    assert np.all(np.abs(d[7:]) <= 0.01) and np.all(d[7:] != 0.0)
    p = montecarlo.perturb(params.FALCON, both, d)
    assert p.zB == params.FALCON.zB * d[6] + d[9]  # scaled, then offset
    assert (p.xB, p.yB) == (params.FALCON.xB + d[7], params.FALCON.yB + d[8])
    assert p.X_dvx == params.FALCON.X_dvx * d[0] and p.m == params.FALCON.m
    with pytest.raises(ValueError, match="last"):
        montecarlo.draw_scales(key, both[::-1])


def test_cli_names_match_the_package():
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import robustness as script

    assert cli.CONTROLLERS == closedloop.CONTROLLERS
    assert set(cli.VEHICLES) == {f[:-5] for f in os.listdir(params.VEHICLES_DIR) if f.endswith(".toml")}
    assert script.GROUPS == robustness.GROUPS
    assert tuple(float(x) for x in script.ERRORS.split(",")) == robustness.ERRORS


def test_cli_tiny_margin_run_end_to_end(tmp_path):
    """One controller (the attitude variant: attitude-dependent H), two groups, errors 0 and 20 % with the
    rigid body held at measurement accuracy, 3 seeds, 24 steps (one compile): the CSV columns of the issue,
    intervals equal scipy's for the same counts, per-seed rows agree with margin.csv, error 0 run once and
    shared, QPs checked against ProxSuite."""
    out = tmp_path / "rob"
    r = subprocess.run([sys.executable, SCRIPT, "--seeds", "3", "--errors", "0.2,0", "--groups", "added_mass,all",
                        "--controllers", "attitude", "--steps", "24", "--batch-size", "2", "--check", "1",
                        "--held", "rigid_body", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    m = pd.read_csv(out / "margin.csv")
    assert list(m.columns) == ["controller", "group", "error", "n_seeds", "lost_fraction", "lost_ci95_low",
                               "lost_ci95_high", "time_to_loss_median_s", "cte_mean_median_m"]
    assert list(zip(m.group, m.error)) == [("added_mass", 0.0), ("added_mass", 0.2), ("all", 0.0), ("all", 0.2)]
    seeds = pd.read_csv(out / "per_seed.csv")
    for _, row in m.iterrows():
        d = seeds[(seeds.group == row.group) & (seeds.error == row.error)]
        k = int(d.lost.sum())
        assert row.n_seeds == 3 == len(d) and row.lost_fraction == k / 3
        ref = stats.binomtest(k, 3).proportion_ci(method="wilson")
        np.testing.assert_allclose([row.lost_ci95_low, row.lost_ci95_high], [ref.low, ref.high], rtol=1e-12)
        kept = d.cte_mean_m[~d.lost]
        assert np.isclose(row.cte_mean_median_m, kept.median()) if len(kept) else np.isnan(row.cte_mean_median_m)
    nominal = seeds[seeds.error == 0.0]
    np.testing.assert_array_equal(nominal[nominal.group == "all"].cte_mean_m, nominal[nominal.group == "added_mass"]
                                  .cte_mean_m)
    assert not nominal.lost.any()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["n_runs"] == 3 * 3  # error 0 once, 20 % for each group
    qpc = pd.read_csv(out / "qp_check.csv")
    assert (qpc.n_qps == 24).all() and qpc.max_err.max() <= 1e-6  # seed 0 kept the path at every point
    assert cfg["qp_check"]["n_qps"] == 3 * 24  # the error-0 run's QPs once, not once per group
    assert "Wilson" in cfg["interval"]
    assert cfg["held"] == dict(params.parse_param_error(params.RIGID_BODY))  # held at every point, error 0 too
    assert (out / "margin.png").exists() and not (out / "batches").exists()


@pytest.mark.parametrize("args, needle", [
    (["--errors", "0,1.5"], "--errors"),
    (["--groups", "fins"], "--groups"),
    (["--held", "rigid=0.02"], "--held"),
    (["--held", "cob_offset=1.5"], "--held"),
    (["--filter-angular-noise", "100"], "needs --sensors"),
    (["--filter-angular-noise", "0", "--sensors", "default"], "--filter-angular-noise"),
    (["--filter-bias", "yes"], "needs --sensors"),
    (["--filter-water", "redraw", "--sensors", "default", "--disturbance", "random+current"],
     "random disturbance alone"),
    (["--allocation-weights", "1,1,1,0,1,1", "--actuators", "thrusters", "--vehicle", "bluerov2_heavy"],
     "--allocation-weights"),
    (["--thrust-margin", "0.5"], "needs --actuators thrusters"),
    (["--controllers", "pid"], "--controllers"),
    (["--loss-threshold", "0"], "--loss-threshold"),
    (["--seeds", "0"], "--seeds"),
    (["--mechanism-only", "--mechanism-coefficients", "fins"], "--mechanism-coefficients"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, args, needle):
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, SCRIPT, *args, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert needle in r.stderr.strip().splitlines()[-1] and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("script", ["monte_carlo.py", "reproduce_paper.py"])
def test_controller_option_of_the_other_clis(tmp_path, script):
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", script), "--controller", "pid",
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--controller" in r.stderr and not out.exists()


def _fake_run(folder, vehicle, actuators, sensors, held=None, tol=1e-6, k=1.0, **opts):
    """A finished robustness.py run's three files, with made-up numbers."""
    folder.mkdir()
    cfg = dict(options=dict(vehicle=vehicle, actuators=actuators, sensors=sensors, filter_angular_noise=k, **opts))
    if held:
        cfg["held"] = held
    (folder / "config.json").write_text(json.dumps(cfg))
    rows = [dict(controller="dob", group="hydrodynamic", error=e, n_seeds=4, lost_fraction=k / 4,
                 lost_ci95_low=0.0, lost_ci95_high=0.5, time_to_loss_median_s=float("nan"),
                 cte_mean_median_m=0.5 + e) for e, k in ((0.0, 0), (0.5, 1))]
    pd.DataFrame(rows, columns=list(robustness.MARGIN_COLUMNS)).to_csv(folder / "margin.csv", index=False)
    pd.DataFrame([dict(controller="dob", group="hydrodynamic", error=0.5, n_qps=100, max_err=2e-6,
                       n_over_tolerance=3, tolerance=tol),
                  dict(controller="dob", group="hydrodynamic", error=0.0, n_qps=200, max_err=1e-9,
                       n_over_tolerance=0, tolerance=tol)]).to_csv(folder / "qp_check.csv", index=False)


def test_margin_table_joins_runs_with_their_hardware(tmp_path, capsys):
    """experiments/margin_table.py: each run's rows with its vehicle, time scale, actuators and sensing, the QP counts
    matched to their point (not to their row order); runs that hold different errors, or a folder that
    is not a run, refused with one line and no file."""
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import margin_table

    _fake_run(tmp_path / "a", "bluerov2_heavy", "thrusters", "default", held={"m": 0.02})
    _fake_run(tmp_path / "b", "falcon", "ideal", "perfect", held={"m": 0.02}, k=100.0, time_scale="0.45")
    out, fig = tmp_path / "t" / "margin.csv", tmp_path / "f" / "margin.png"
    assert margin_table.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out), "--figure", str(fig)]) == 0
    assert fig.stat().st_size > 1000
    t = pd.read_csv(out)
    assert list(t.columns) == list(margin_table.COLUMNS)
    assert list(t.vehicle) == ["bluerov2_heavy"] * 2 + ["falcon"] * 2
    assert list(t.time_scale) == [1.0] * 2 + [0.45] * 2  # a run without the option ran at 1
    assert list(t.sensing) == ["default"] * 2 + ["perfect, filter angular noise x100"] * 2
    assert list(t.n_qps_checked) == [200, 100] * 2 and list(t["n_qps_over_1e-6"]) == [0, 3] * 2
    assert list(t.lost_fraction) == [0.0, 0.25] * 2
    _fake_run(tmp_path / "c", "falcon", "ideal", "perfect")
    _fake_run(tmp_path / "d", "falcon", "ideal", "perfect", held={"m": 0.02})
    cfg = json.loads((tmp_path / "d" / "config.json").read_text())
    del cfg["options"]["sensors"]  # a run of a version without sensors
    (tmp_path / "d" / "config.json").write_text(json.dumps(cfg))
    for args, needle in (([str(tmp_path / "a"), str(tmp_path / "c")], "different errors"),
                         ([str(tmp_path / "a"), str(tmp_path / "nowhere")], "no config.json"),
                         ([str(tmp_path / "a"), str(tmp_path / "d")], "config.json options lack sensors"),
                         ([str(tmp_path / "a"), "--figure", str(tmp_path / "m.txt")], "--figure must end in")):
        bad = tmp_path / "bad.csv"
        with pytest.raises(SystemExit) as e:
            margin_table.main([*args, "--out", str(bad)])
        assert e.value.code == 2 and needle in capsys.readouterr().err and not bad.exists()


def test_filter_angular_noise_reaches_the_filter_and_nothing_else():
    """--filter-angular-noise K: the EKF's process noise on the three angular accelerations times K, the
    rest of its tuning as it was; K = 1 leaves the configuration exactly the default one."""
    from auvjax import estimator

    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import robustness as script

    def sim_of(*extra):
        a = script.build_parser().parse_args(["--vehicle", "bluerov2_heavy", "--sensors", "default", *extra])
        script.validate(a)
        return script.sim_config(a, "dob")[0]

    base, q = estimator.ProcessNoise(), sim_of("--filter-angular-noise", "100").est_noise
    assert q.q_v[:3] == base.q_v[:3] and q.q_v[3:] == tuple(100.0 * x for x in base.q_v[3:])
    assert (q.q_s, q.q_b, q.q_c) == (base.q_s, base.q_b, base.q_c)
    assert sim_of() == sim_of("--filter-angular-noise", "1") and sim_of().est_noise == base
    # the filter's bias states and water model, and the thrusters' allocation weights and margin
    q = sim_of("--filter-bias", "yes", "--filter-water", "redraw").est_noise
    assert q.q_a == estimator.ACCEL_NOISE and q.redraw == (0.4, 0.3, 0.2)  # eq. (61)'s std (disturbances)
    assert (q.q_s, q.q_v, q.q_b, q.q_c) == (base.q_s, base.q_v, base.q_b, base.q_c)
    act = sim_of("--actuators", "thrusters", "--allocation-weights", "1,1,1,100,100,1",
                 "--thrust-margin", "1").actuators
    assert act.weights == (1.0, 1.0, 1.0, 100.0, 100.0, 1.0) and act.margin == 1.0
    assert sim_of("--actuators", "thrusters").actuators.weights == (1.0,) * 6


def test_the_figure_title_names_the_vehicle_and_the_hardware():
    """robustness.figure_title: the paper's setting reads as before plus the vehicle; a real-hardware run names
    its time scale, thrusters, sensors, filter tuning and held errors (the title wraps in plots.margin)."""
    from auvjax_experiments import robustness as script  # experiments/robustness.py, installed

    p = script.build_parser()
    assert script.figure_title(p.parse_args([])) == ("falcon, raster, random disturbance, dynamic plant, "
                                                     "100 seeds per point")
    real = script.figure_title(p.parse_args(["--vehicle", "bluerov2_heavy", "--actuators", "thrusters",
                                             "--sensors", "default", "--filter-angular-noise", "100",
                                             "--time-scale", "feasible", "--held", "rigid_body", "--seeds", "16"]))
    assert real == ("bluerov2_heavy, raster, random disturbance, dynamic plant, time scale feasible, thrusters (qp), "
                    "sensors default, filter angular noise x100, held rigid_body, 16 seeds per point")


def test_a_stopped_run_stops_where_its_loss_counts():
    """A margin run stops once lost (``MCConfig.stop_when_lost``): the stop must count errors from the loss's
    ``loss_after_s``, which a slowed path moves (T_SKIP / S, 8.1 s for the BlueROV2 Heavy at its feasible
    S = 0.617): a stop at 5 s would freeze seeds still closing the start offset and score them lost.
    ``MCConfig`` derives the stop from its loss and refuses one set on the closed loop by hand."""
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import robustness as script

    a = script.build_parser().parse_args(["--vehicle", "bluerov2_heavy", "--actuators", "thrusters",
                                          "--time-scale", "feasible"])
    script.validate(a)
    cfg = script.mc_config(a, "dob", robustness.PARAM_ERROR)
    after = cli.loss_after_s(a)
    assert after > 8.0 and (cfg.loss_threshold_m, cfg.loss_after_s) == (a.loss_threshold, after)
    assert cfg.stop_when_lost and cfg.sim.stop_lost_m == 0.0
    assert (cfg.run_sim.stop_lost_m, cfg.run_sim.stop_after_s) == (a.loss_threshold, after)
    assert dataclasses.replace(cfg.run_sim, stop_lost_m=0.0, stop_after_s=5.0) == cfg.sim  # nothing else differs
    assert dataclasses.replace(cfg, stop_when_lost=False).run_sim is cfg.sim
    with pytest.raises(ValueError, match="set MCConfig.stop_when_lost"):
        montecarlo.MCConfig(sim=cfg.run_sim)
