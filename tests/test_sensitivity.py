"""Sensitivity designs: AD gradients against central differences, the Sobol path on the Ishigami
function, one-at-a-time at scale 1.0 against the Monte Carlo engine, and the CLI end to end.

Every closed-loop call here uses one static configuration and one batch shape (``BATCH`` runs),
so the evaluation and the jacfwd program compile once each and the in-process CLI runs reuse them.
"""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from kill import kill_at_first_batch

from auvjax import closedloop, disturbances, montecarlo, params, runstore, sensitivity, sensors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 14  # statistics start after 5 s (step 11): 3 samples of the error, after 7 s of closed loop
SIM = closedloop.SimConfig(plant="dynamic", n_steps=STEPS)
CFG = montecarlo.MCConfig(sim=SIM)
DIST = disturbances.parse("random")
KEY = jax.random.key(0)
BATCH = 10
FD_COEFFS = ("X_dvx", "Y_vy", "X_vxvx", "m", "b")  # Table 1 order, as parameters() returns them
TINY = ["--steps", str(STEPS), "--batch-size", str(BATCH), "--vector-width", "1", "--quiet"]  # CFG's width


def test_ad_gradient_matches_central_differences():
    """jacfwd through the closed loop (QP iterations and polish included) against central
    differences by the evaluation engine, relative step h = 1e-6.

    Tolerance 1e-5 relative: the central difference's truncation error is h^2 |J'''| / 6 (on this
    run it fell as h^2 from h = 1e-2 to 1e-5: about 2e-10 relative at 1e-6), its round-off about
    delta / h with delta ~ 1e-13 m the noise of J (a sum of polished QP solutions; 1e-7 m / unit
    scale, i.e. <= 1e-6 relative for gradients above 0.1 m). h is small because the closed loop is
    piecewise smooth: an active-set change of some QP lies within 1e-4 of nominal for X_dvx here,
    so coarser steps measure a secant, not the derivative (h = 1e-2 differs by 20 %).
    """
    seeds = np.arange(1)
    J, g_ad, n_lost = sensitivity.grad_ad(CFG, DIST, KEY, seeds, FD_COEFFS)
    g_fd, lost = sensitivity.grad_fd(CFG, DIST, KEY, seeds, FD_COEFFS, 1e-6, BATCH)
    assert n_lost == 0 and not lost.any()
    assert np.all(np.abs(g_fd) > 0.01)  # every coefficient chosen moves J (m per unit scale)
    np.testing.assert_allclose(g_ad, g_fd, rtol=1e-5)
    r = sensitivity.evaluate(CFG, DIST, KEY, seeds, np.ones((1, len(sensitivity.COEFFS))), BATCH)
    np.testing.assert_allclose(J, r.cte_mean.mean(), rtol=1e-12)  # the AD program's J is the engine's


def test_oat_at_scale_one_equals_the_nominal_monte_carlo_run():
    """The oat points at 1.0 are the engine's nominal run bit for bit: the same seeds, keys and
    reduction, every coefficient multiplied by exactly 1.0 (the engine with zero-width errors,
    ``all=0``, multiplies by its drawn 1.0 the same way). The engine's ``param_error=()`` run keeps
    Table 1 as compile-time constants, which XLA folds (a / c -> a * (1 / c)): equal to rounding."""
    seeds = np.arange(2)
    prm = sensitivity.parameters("X_dvx,damping", expand_groups=False)
    grid = sensitivity.oat_grid(0.5, 3)
    assert list(grid) == [0.5, 1.0, 1.5]
    r = sensitivity.evaluate(CFG, DIST, KEY, seeds, sensitivity.oat_design(prm, grid), BATCH)
    zero = montecarlo.MCConfig(sim=SIM, param_error=params.parse_param_error("all=0"))
    mc = jax.tree.map(np.asarray, montecarlo.run_batch(zero, DIST, KEY, jnp.asarray(seeds)))
    assert np.all(mc.scales == 1.0) and mc.scales.shape == (2, len(sensitivity.COEFFS))
    for row in (1, 4):  # X_dvx at 1.0, damping at 1.0
        for f in ("cte_mean", "cte_max", "diverged"):
            np.testing.assert_array_equal(getattr(r, f)[row], getattr(mc, f), err_msg=f)
    table = sensitivity.oat_table(prm, grid, r, sensitivity.loss_threshold(CFG))
    nominal = table[table.scale == 1.0]
    assert list(nominal.parameter) == ["X_dvx", "damping"] and not mc.diverged.any()
    assert (nominal.cte_mean_mean == mc.cte_mean.mean()).all()
    assert (nominal.cte_max_mean == mc.cte_max.mean()).all()
    assert (nominal.lost_fraction == 0).all() and (nominal.n_seeds == 2).all()
    half = 1.959964 * mc.cte_mean.std(ddof=1) / np.sqrt(2)
    np.testing.assert_allclose(nominal.cte_mean_ci95_low, mc.cte_mean.mean() - half, rtol=1e-14)


def test_stopping_lost_runs_keeps_loss_and_tracked_runs_bit_for_bit():
    """``MCConfig.stop_when_lost`` (``SimConfig.stop_lost_m`` at the loss; what oat and sobol use) skips a
    run's chunks after the one where it lost the path: the lost flags are the full runs', a run that keeps
    the path is the full run bit for bit (the same scan of ``step``, chunked), and a lost run skips its
    QPs. Chunks of 4 steps here: a -50 % X_dvx error loses the path at 5 s (step 10, chunk 2), so chunk 3 is skipped."""
    seeds = np.arange(2)
    design = sensitivity.oat_design(sensitivity.parameters("X_dvx", expand_groups=False), [0.5, 1.0, 1.5])
    full = sensitivity.evaluate(CFG, DIST, KEY, seeds, design, BATCH)
    sim = dataclasses.replace(SIM, stop_chunk=4)
    stop = sensitivity.evaluate(montecarlo.MCConfig(sim=sim, stop_when_lost=True), DIST, KEY, seeds, design, BATCH)
    assert full.lost[0].all() and not full.lost[1].any()  # both kinds of run are exercised
    np.testing.assert_array_equal(stop.lost, full.lost)
    ok = ~full.lost
    for f in ("cte_mean", "cte_max", "not_converged_steps", "relaxed_steps"):
        np.testing.assert_array_equal(getattr(stop, f)[ok], getattr(full, f)[ok], err_msg=f)
    # a stopped run records its skipped QPs as neither relaxed nor unconverged: the full lost run relaxes
    # state rows after the loss (its QPs all converge: the interior-point fallback), the stopped one fewer
    assert (stop.relaxed_steps[0] < full.relaxed_steps[0]).all()
    assert (stop.not_converged_steps[0] <= full.not_converged_steps[0]).all()


def ishigami(X, a=7.0, b=0.1):
    return {"y": np.sin(X[:, 0]) + a * np.sin(X[:, 1]) ** 2 + b * X[:, 2] ** 4 * np.sin(X[:, 0])}


def test_a_sensor_noise_factor_is_the_sensor_config_it_scales():
    """A sensed design's noise_<sensor> column scales that sensor's error sigmas in the run (traced, one program
    for every factor value): its row at DVL noise x3 is the run of a static configuration whose DVL is
    ``sensors.scale_noise(DEFAULT, dvl=3)`` (same seeds, keys and draws; the filter is told the scaled sigmas
    in both), and the factor moves the result far more than that (so the test would see it ignored).
    Tolerance 1e-12 relative: the static program holds the sigmas as compile-time constants, which XLA folds
    (a / c -> a * (1 / c)), so the two agree to rounding (measured 5e-16), not bit for bit."""
    seeds = np.arange(2)
    cfg = montecarlo.MCConfig(sim=dataclasses.replace(SIM, sensing=sensors.DEFAULT))
    names = sensitivity.columns(cfg)
    assert names == sensitivity.FACTORS and names[-5:] == ("noise_dvl", "noise_ahrs", "noise_gyro", "noise_depth",
                                                           "noise_fix")
    design = sensitivity.oat_design(sensitivity.parameters("noise_dvl", expand_groups=False), [1.0, 3.0], names)
    assert design.shape == (2, len(names)) and design[1, names.index("noise_dvl")] == 3.0
    r = sensitivity.evaluate(cfg, DIST, KEY, seeds, design, BATCH)
    x3 = montecarlo.MCConfig(sim=dataclasses.replace(SIM, sensing=sensors.scale_noise(sensors.DEFAULT, dvl=3.0)))
    static = sensitivity.evaluate(x3, DIST, KEY, seeds, np.ones((1, len(sensitivity.COEFFS))), BATCH)
    for f in ("cte_mean", "cte_max"):
        np.testing.assert_allclose(getattr(r, f)[1], getattr(static, f)[0], rtol=1e-12, atol=0, err_msg=f)
    np.testing.assert_array_equal(r.diverged[1], static.diverged[0])
    assert not r.diverged.any() and np.all(np.abs(r.cte_mean[1] / r.cte_mean[0] - 1) > 1e-6)


def test_sobol_path_recovers_the_ishigami_indices():
    """The closed loop's Sobol path (sample, evaluate in chunks, analyse) on Ishigami's function,
    whose indices are known in closed form (Ishigami & Homma 1990; a = 7, b = 0.1):
    V1 = (1 + b pi^4 / 5)^2 / 2, V2 = a^2 / 8, V13 = 8 b^2 pi^8 / 225, V = V1 + V2 + V13."""
    a, b = 7.0, 0.1
    v1, v2, v13 = 0.5 * (1 + b * np.pi**4 / 5) ** 2, a**2 / 8, 8 * b**2 * np.pi**8 / 225
    v = v1 + v2 + v13
    s1, st = np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v
    problem = sensitivity.sobol_problem(["x1", "x2", "x3"], [(-np.pi, np.pi)] * 3)
    X, out, idx = sensitivity.sobol(problem, 2048, ishigami, seed=1, rows_per_call=3000)
    assert X.shape == (2048 * 5, 3) and out["y"].shape == (2048 * 5,)
    si = idx["y"]
    assert np.all(si["S1_conf"] < 0.1) and np.all(si["ST_conf"] < 0.1)  # intervals narrow enough to test
    assert np.all(np.abs(si["S1"] - s1) <= si["S1_conf"]), (si["S1"], s1, si["S1_conf"])
    assert np.all(np.abs(si["ST"] - st) <= si["ST_conf"]), (si["ST"], st, si["ST_conf"])


def test_parameters_and_tornado():
    assert sensitivity.parameters("damping", expand_groups=False) == (("damping", params.GROUPS["damping"]),)
    assert [c for c, _ in sensitivity.parameters("m,added_mass", expand_groups=True)] == [*params.ADDED_MASS, "m"]
    assert len(sensitivity.parameters("default", expand_groups=False)) == 27
    with pytest.raises(ValueError, match="--params: unknown coefficient or group 'fins'"):
        sensitivity.parameters("fins", expand_groups=False)
    assert sensitivity.parameters("noise_fix,sensor_noise", expand_groups=True) == tuple(
        (n, (n,)) for n in sensitivity.NOISE)  # FACTORS order, each once
    assert sensitivity.parameters("sensor_noise,X_dvx", expand_groups=False) == (
        ("sensor_noise", sensitivity.NOISE), ("X_dvx", ("X_dvx",)))
    np.testing.assert_array_equal(sensitivity.full_scales(["noise_gyro"], [[2.0]], sensitivity.FACTORS),
                                  [[1.0] * (len(sensitivity.COEFFS) + 2) + [2.0, 1.0, 1.0]])
    oat = pd.DataFrame({"parameter": ["a"] * 3 + ["b"] * 3, "scale": [0.5, 1.0, 1.5] * 2,
                        "cte_censored_mean": [1.0, 1.0, 1.1, 5.0, 1.0, 0.5], "lost_fraction": [0, 0, 0, 1, 0, 0]})
    tor = sensitivity.tornado_table(oat)
    assert list(tor.parameter) == ["b", "a"] and list(tor.columns) == sensitivity.TORNADO_COLUMNS
    np.testing.assert_allclose(tor[["delta_low", "delta_high", "lost_low"]].to_numpy(), [[4, -0.5, 1], [0, 0.1, 0]])


def _main(argv):
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    try:
        import sensitivity as cli_sensitivity  # experiments/sensitivity.py
    finally:
        sys.path.pop(0)
    assert cli_sensitivity.main(argv) == 0


def test_cli_end_to_end_writes_every_file_with_the_documented_columns(tmp_path):
    out = str(tmp_path / "sens")
    _main(["oat", "--params", "Y_vy,damping", "--points", "3", "--seeds", "2", "--out", out, *TINY])
    _main(["sobol", "--params", "X_vx,Y_vy", "--n-base", "2", "--seeds", "1", "--resamples", "20", "--out", out,
           *TINY])
    _main(["grad", "--params", ",".join(FD_COEFFS), "--seeds", "1", "--out", out, *TINY])
    oat = pd.read_csv(os.path.join(out, "oat.csv"))
    assert list(oat.columns) == ["parameter", "scale", "n_seeds", "cte_mean_mean", "cte_mean_ci95_low",
                                 "cte_mean_ci95_high", "cte_max_mean", "diverged", "lost_fraction",
                                 "cte_censored_mean"]
    assert len(oat) == 6 and (oat.n_seeds == 2).all()
    tor = pd.read_csv(os.path.join(out, "oat_tornado.csv"))
    assert list(tor.columns) == ["parameter", "scale_low", "scale_high", "delta_low", "delta_high", "lost_low",
                                 "lost_high"]
    sob = pd.read_csv(os.path.join(out, "sobol.csv"))
    assert list(sob.columns) == ["parameter", "S1", "S1_conf", "ST", "ST_conf", "lost_fraction", "S1_lost",
                                 "S1_lost_conf", "ST_lost", "ST_lost_conf"]
    assert list(sob.parameter) == ["X_vx", "Y_vy"]
    sample = pd.read_csv(os.path.join(out, "sobol_sample.csv"))
    assert list(sample.columns) == ["scale_X_vx", "scale_Y_vy", "log_J", "lost_fraction", "cte_mean_tracked"]
    assert len(sample) == 2 * (2 + 2) and sample.iloc[:, :2].apply(lambda c: c.between(0.7, 1.3)).all().all()
    grad = pd.read_csv(os.path.join(out, "gradients.csv"))
    assert list(grad.columns) == ["parameter", "grad_ad", "grad_fd", "rel_err", "dlogJ_dlogp_ad", "dlogJ_dlogp_fd",
                                  "grad_fd_coarse"]
    assert list(grad.parameter) == list(FD_COEFFS) and (grad.rel_err < 1e-5).all()
    for cmd in ("oat", "sobol", "grad"):
        cfg = json.load(open(os.path.join(out, f"{cmd}_config.json")))
        assert cfg["options"]["cmd"] == cmd and cfg["runs"] > 0
    for png in ("oat_curves.png", "oat_tornado.png", "sobol.png", "gradients.png"):
        assert os.path.getsize(os.path.join(out, png)) > 1000, png
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary files left


def test_oat_killed_and_resumed_gives_identical_tables(tmp_path):
    """The design through study.run_batches: an uninterrupted oat run; the same run SIGKILLed as soon as
    its first batch file exists, refused a resume with other options, resumed: oat.csv and oat_tornado.csv
    byte-identical, the run store removed. Every run a subprocess on one device with TINY's batch shape:
    one compile, the others load it from the suite's JAX cache."""
    args = ["oat", "--params", "Y_vy,damping,X_dvx", "--points", "11", "--seeds", "2", *TINY, "--cpu-devices", "1",
            "--no-figures"]  # 66 runs: 7 batches of 10
    full, killed = tmp_path / "full", tmp_path / "killed"
    script = os.path.join(ROOT, "experiments", "sensitivity.py")
    r = subprocess.run([sys.executable, script, *args, "--out", str(full)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    p = subprocess.Popen([sys.executable, script, *args, "--out", str(killed)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    kill_at_first_batch(p, killed / "oat_run" / "batches" / "batch_0.npz")
    saved = runstore.RunStore(str(killed / "oat_run")).completed()
    assert not (killed / "oat.csv").exists() and 1 <= len(saved) < 7 and saved[0] == 0, saved

    other = [a if a != "11" else "5" for a in args]
    r = subprocess.run([sys.executable, script, *other, "--resume", "--out", str(killed)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "--resume: --out" in r.stderr and "--points 11 there, 5 here" in r.stderr, r.stderr
    assert runstore.RunStore(str(killed / "oat_run")).completed() == saved

    r = subprocess.run([sys.executable, script, *args, "--resume", "--out", str(killed)], capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"--resume: {len(saved)} saved batches" in r.stderr
    for name in ("oat.csv", "oat_tornado.csv"):
        assert (full / name).read_bytes() == (killed / name).read_bytes(), name
    assert not (killed / "oat_run").exists() and not (full / "oat_run").exists()


def test_a_saved_batch_of_other_design_points_is_computed_again(tmp_path):
    """``evaluate`` loads a saved batch only if its seeds and scales are the design's: a store holding the
    batches of other scales gives the design's own results (recomputed), not the stored ones."""
    store = runstore.RunStore.open(str(tmp_path / "r"), "t", {})
    seeds, ones = np.arange(1), np.ones((1, len(sensitivity.COEFFS)))
    ref = sensitivity.evaluate(CFG, DIST, KEY, seeds, ones, BATCH, store=store)
    assert store.completed() == [0]
    again = sensitivity.evaluate(CFG, DIST, KEY, seeds, ones, BATCH, store=store, saved=[0])
    assert all(np.array_equal(a, b) for a, b in zip(ref, again))
    planted = sensitivity.load_batch(store.load(0))
    store.save(0, planted._replace(stats=planted.stats._replace(cte_mean=planted.stats.cte_mean + 1.0)))
    loaded = sensitivity.evaluate(CFG, DIST, KEY, seeds, ones, BATCH, store=store, saved=[0])
    np.testing.assert_array_equal(loaded.cte_mean, ref.cte_mean + 1.0)  # the saved batch was used
    other = sensitivity.evaluate(CFG, DIST, KEY, seeds, 1.1 * ones, BATCH, store=store, saved=[0])
    assert not np.array_equal(other.cte_mean, loaded.cte_mean)  # other scales: computed, not loaded
    assert np.array_equal(sensitivity.load_batch(store.load(0)).scales, 1.1 * ones)


@pytest.mark.parametrize("args, needle", [
    (["oat", "--plant", "kinematic"], "--plant kinematic: the kinematic plant"),
    (["oat", "--points", "4"], "--points must be odd"),
    (["sobol", "--n-base", "100"], "--n-base must be a power of 2"),
    (["grad", "--params", "fins"], "--params: unknown coefficient"),
    (["oat", "--params", "noise_dvl"], "sensor noise needs the sensors in the loop"),
    (["grad", "--params", "sensor_noise", "--sensors", "default"], "grad differentiates by plant coefficients only"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, args, needle):
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "sensitivity.py"), *args,
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not out.exists()
