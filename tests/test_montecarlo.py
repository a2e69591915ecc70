"""Monte Carlo engine and CLI: determinism across batching, agreement with the core loop, checks, outputs."""

import concurrent.futures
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

from auvjax import check, cli, closedloop, disturbances, mcstudy, metrics, montecarlo, sensors
from auvjax.params import FALCON

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIM = closedloop.SimConfig(plant="dynamic", n_steps=12)
CFG = montecarlo.MCConfig(sim=SIM, param_error=montecarlo.parse_param_error("added_mass=0.2,damping=0.2"))
DIST = disturbances.parse("random")
KEY = jax.random.key(0)
FIELDS = ("scales", "cte_mean", "cte_max", "cte_final", "qp_residual_max", "s", "qp_x")


def run(seed_start, n, batch_size):
    out = {f: [] for f in FIELDS}
    for seeds, m in montecarlo.batches(seed_start, n, batch_size):
        res = montecarlo.run_batch(CFG, DIST, KEY, jnp.asarray(seeds))
        for f in FIELDS:
            out[f].append(np.asarray(getattr(res, f))[:m])
    return {f: np.concatenate(v) for f, v in out.items()}


@pytest.fixture(scope="module")
def ref8():
    return run(0, 8, 8)


def test_per_seed_results_do_not_depend_on_batch_size(ref8):
    got = run(0, 8, 3)  # batches 0-2 | 3-5 | 6-7 + padding
    for f in FIELDS:
        np.testing.assert_array_equal(got[f], ref8[f], err_msg=f)


def test_vmapped_seeds_do_not_depend_on_their_neighbours(ref8):
    # monte_carlo.py's default width: a seed's lane sees other seeds and another position in each
    # batching, yet its row is bit-identical (vmapped while loops freeze finished lanes); against
    # the one-seed program it differs only by rounding (measured <= 3e-12 on a full raster run);
    # this CFG's diverging seed (states to 1e27, QPs of garbage) is left out of that comparison
    wide = dataclasses.replace(CFG, vector_width=8)
    a = montecarlo.run_batch(wide, DIST, KEY, jnp.arange(0, 16))
    b = montecarlo.run_batch(wide, DIST, KEY, jnp.arange(4, 20))
    healthy = ~np.asarray(a.diverged)[:8]
    assert healthy.sum() >= 6
    for f in FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        np.testing.assert_array_equal(x[4:16], y[:12], err_msg=f)
        np.testing.assert_allclose(x[:8][healthy], ref8[f][healthy], rtol=0, atol=1e-9, err_msg=f)


def test_auto_vector_width_is_16_for_every_batch_size():
    assert cli.vector_width(0) == 16  # every batch size: the batch is padded up to a multiple of it
    assert cli.vector_width(5) == 5  # an explicit width is kept


def test_seed_start_chunks_give_the_same_rows(ref8):
    a, b = run(0, 5, 3), run(5, 3, 3)
    for f in FIELDS:
        np.testing.assert_array_equal(np.concatenate([a[f], b[f]]), ref8[f], err_msg=f)


def test_batched_engine_equals_core_loop_seed_by_seed(ref8):
    for seed in (0, 5):
        keys = montecarlo.seed_keys(KEY, seed)
        scales = montecarlo.draw_scales(keys.params, CFG.param_error)
        plant = montecarlo.perturb(FALCON, CFG.param_error, scales)
        tr = closedloop.simulate(SIM, plant, FALCON, DIST, keys.disturbance)
        np.testing.assert_allclose(np.asarray(tr.s), ref8["s"][seed], rtol=0, atol=1e-9)
        st = closedloop.metrics.stats(tr.cte, tr.t)
        np.testing.assert_allclose(float(st.mean), ref8["cte_mean"][seed], rtol=1e-9)


def test_traced_error_sizes_give_the_same_rows_and_the_nominal_run(ref8):
    """The main job's batches take the error sizes traced (``montecarlo.error_sizes``): its rows are the
    static sizes' bit for bit. The same compiled program with sizes 0 and no disturbance
    (``mcstudy.nominal_run``, the band figure's line) is the nominal vehicle's undisturbed closed loop:
    poses and errors equal ``closedloop.simulate``'s to 1e-12 m (two programs, one of them mapped over
    the lanes, round differently: measured 6e-14 m over the whole dynamic raster). With sensing on the
    batches record the estimate, so there is no such run (None)."""
    fr = montecarlo.error_sizes(CFG.param_error)
    assert montecarlo.error_sizes(()) is None and fr.tolist() == [0.2] * len(CFG.param_error)
    res = montecarlo.run_batch(CFG, DIST, KEY, jnp.arange(3), fr)
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(res, f)), ref8[f][:3], err_msg=f)
    t, s, pd, cte = mcstudy.nominal_run(CFG, KEY, 3, fr)
    plant = montecarlo.perturb(FALCON, CFG.param_error, jnp.ones(len(CFG.param_error)))  # FALCON, as arrays
    tr = closedloop.simulate(SIM, plant, FALCON, disturbances.DisturbanceParams(),
                             montecarlo.seed_keys(KEY, 0).disturbance)
    np.testing.assert_allclose(t, np.asarray(tr.t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(s, np.asarray(tr.s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(cte, np.asarray(tr.cte), rtol=0, atol=1e-12)
    np.testing.assert_allclose(pd, np.asarray(tr.pd), rtol=0, atol=1e-12)
    assert np.abs(s - ref8["s"][0]).max() > 1e-3  # seed 0 itself (errors and disturbance) is another run
    sensed = montecarlo.MCConfig(sim=dataclasses.replace(SIM, sensing=sensors.DEFAULT), param_error=CFG.param_error)
    assert mcstudy.nominal_run(sensed, KEY, 3, fr) is None


def test_draws_are_uniform_within_the_spec(ref8):
    sc = ref8["scales"]
    assert sc.shape == (8, 18)  # 6 added masses, 6 linear and 6 quadratic damping coefficients
    assert np.all(np.abs(sc - 1.0) <= 0.2) and np.std(sc) > 0.05


def test_param_error_spec_parsing():
    spec = montecarlo.parse_param_error("added_mass=0.2,Z_vz=0.5")
    assert dict(spec)["X_dvx"] == 0.2 and dict(spec)["Z_vz"] == 0.5 and len(spec) == 7
    assert montecarlo.parse_param_error("none") == ()
    hydro = montecarlo.parse_param_error("hydrodynamic=0.3")  # added mass and both dampings, no rigid body
    assert dict(hydro) == dict(montecarlo.parse_param_error("added_mass=0.3,damping=0.3")) and len(hydro) == 18
    with pytest.raises(ValueError, match="unknown coefficient"):
        montecarlo.parse_param_error("fins=0.1")
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        montecarlo.parse_param_error("damping=1.5")


def test_check_finds_a_planted_error():
    # the nominal plant (scales 1.0) through test_batched_engine_equals_core_loop_seed_by_seed's program
    plant = montecarlo.perturb(FALCON, CFG.param_error, jnp.ones(len(CFG.param_error)))
    tr = closedloop.simulate(SIM, plant, FALCON, DIST, montecarlo.seed_keys(KEY, 0).disturbance)
    q = closedloop.qp_data(SIM, tr)
    x = np.array(tr.qp_x)
    x[4, 7] += 1e-3  # plant an error in one QP's solution
    res = check.check_many(q, x, tr.qp_relaxed)
    bad = np.where(res["err_inf"] > 1e-6)[0]
    assert list(bad) == [4]
    np.testing.assert_allclose(res["err_inf"][4], 1e-3, rtol=1e-3)


def test_check_runs_in_pieces_keeps_each_error_in_its_run(monkeypatch):
    # the check rebuilds and solves CHECK_RUNS runs at a time (memory); here 1, so runs 0 | 2
    monkeypatch.setattr(mcstudy, "CHECK_RUNS", 1)
    res = jax.tree.map(np.asarray, montecarlo.run_batch(CFG, DIST, KEY, jnp.arange(3)))
    qp_x = res.qp_x.copy()
    qp_x[0, 1, 3] += 1e-3
    qp_x[2, 2, 0] += 2e-3
    qp_x[1, 0, 0] += 1.0  # run 1 is not asked for
    err = mcstudy.check_runs(SIM, res._replace(qp_x=qp_x), [0, 2])
    assert err.shape == (2, SIM.steps)
    # CFG's 20 % added-mass errors relax or leave unconverged QPs from step 3 on; steps 0-2 are exact.
    # (ProxSuite's answers to those ill-posed ones change with the calling thread, by up to 0.2.)
    assert [tuple(i) for i in np.argwhere(err[:, :3] > 1e-6)] == [(0, 1), (1, 2)]
    np.testing.assert_allclose([err[0, 1], err[1, 2]], [1e-3, 2e-3], rtol=1e-3)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:  # monte_carlo.py checks in threads: the same errors
        np.testing.assert_array_equal(pool.submit(mcstudy.check_runs, SIM, res._replace(qp_x=qp_x), [0, 2])
                                      .result()[:, :3], err[:, :3])


def test_ci95_is_the_normal_interval():
    x = np.random.default_rng(0).normal(size=50)
    lo, hi = metrics.ci95_mean(x)
    half = 1.959964 * np.std(x, ddof=1) / np.sqrt(50)
    np.testing.assert_allclose([lo, hi], [x.mean() - half, x.mean() + half])


def test_cli_end_to_end(tmp_path):
    out = tmp_path / "mc"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "monte_carlo.py"), "--seeds", "4",
                        "--batch-size", "3", "--steps", "12", "--check", "2", "--plant", "kinematic",
                        "--param-error", "none", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    per_seed = pd.read_csv(out / "per_seed.csv")
    for col in ("seed", "cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m", "qp_residual_max",
                "qp_check_max_err", "state_limit_relaxed_steps", "diverged", "lost", "time_to_loss_s"):
        assert col in per_seed.columns
    assert not per_seed.lost.any() and per_seed.time_to_loss_s.isna().all()
    assert list(per_seed.seed) == [0, 1, 2, 3]
    assert per_seed.qp_check_max_err.notna().tolist() == [True, True, False, False]
    assert per_seed.qp_check_max_err.max() <= 1e-6
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary.columns) == ["metric", "n", "mean", "std", "min", "p05", "p50", "p95", "max",
                                     "ci95_low", "ci95_high", "n_lost", "lost_fraction"]
    row = summary.set_index("metric").loc["cte_mean_m"]
    x = per_seed.cte_mean_m.to_numpy()
    np.testing.assert_allclose([row["mean"], row["std"], row["p50"], row["max"]],
                               [x.mean(), x.std(ddof=1), np.median(x), x.max()])
    for name in ("config.json", "cte_time.png", "cte_hist.png", "paths_3d.png"):
        assert (out / name).exists(), name
    conf = json.loads((out / "config.json").read_text())
    assert conf["qp_check"]["n_qps_checked"] == 2 * 12 and 0 < conf["check_s"] < conf["wall_s"]
    assert 0 < conf["jax_trace_s"] and 0 < conf["jax_compile_s"] < conf["wall_s"] and conf["jax_lower_s"] > 0


@pytest.mark.parametrize("args, needle", [
    (["--seeds", "0"], "--seeds"),
    (["--trajectory", "zigzag"], "--trajectory"),
    (["--param-error", "fins=0.1"], "--param-error"),
    (["--check", "some"], "--check"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, args, needle):
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "monte_carlo.py"), *args,
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert needle in r.stderr.strip().splitlines()[-1]
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_cli_rows_do_not_depend_on_batch_size_or_chunk(tmp_path):
    """A 6-seed chunk (seeds 3-8) at --batch-size 3 and a 12-seed run at --batch-size 4 write the same
    per_seed.csv lines for those seeds, byte for byte: every batch is padded up to the fixed vector
    width (16), so a seed's lane runs the same program whatever the batching. The chunk takes the
    12-seed run's options from its config.json (--config), the flags given override them."""
    lines = {}
    for name, extra in (("a", ["--seeds", "12", "--batch-size", "4", "--steps", "12", "--check", "none", "--plant",
                               "kinematic", "--param-error", "none"]),
                        ("b", ["--config", str(tmp_path / "a" / "config.json"), "--seeds", "6", "--seed-start", "3",
                               "--batch-size", "3"])):
        r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "monte_carlo.py"), *extra,
                            "--no-figures", "--quiet", "--out", str(tmp_path / name)],
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr
        lines[name] = (tmp_path / name / "per_seed.csv").read_text().splitlines()
    assert lines["a"][0] == lines["b"][0]
    assert lines["a"][4:10] == lines["b"][1:]
    assert len(set(lines["b"][1:])) == 6  # six different seeds, not one row repeated
    opts = json.loads((tmp_path / "b" / "config.json").read_text())["options"]
    assert (opts["steps"], opts["plant"], opts["seed_start"], opts["seeds"]) == (12, "kinematic", 3, 6)
    # the CLI shards each batch over the 2 host devices (one per core); its tracking statistics are the
    # one-device engine's bit for bit (CSV floats are written with repr and read back exactly). The QP
    # residual, a max over matrix-vector products, may differ in its last bits between a one-device and a
    # two-device process (measured 1.7e-13 on 3e-12): compared to 1e-12.
    cfg = montecarlo.MCConfig(sim=closedloop.SimConfig(plant="kinematic", n_steps=12), vector_width=16)
    res = montecarlo.run_batch(cfg, DIST, KEY, jnp.arange(16))
    rows = pd.read_csv(tmp_path / "a" / "per_seed.csv")
    for col, f in (("cte_mean_m", "cte_mean"), ("cte_max_m", "cte_max"), ("cte_min_m", "cte_min"),
                   ("cte_rms_m", "cte_rms"), ("cte_final_m", "cte_final")):
        np.testing.assert_array_equal(rows[col].to_numpy(), np.asarray(getattr(res, f))[:12], err_msg=col)
    np.testing.assert_allclose(rows.qp_residual_max, np.asarray(res.qp_residual_max)[:12], rtol=0, atol=1e-12)


def test_save_traces_writes_every_stage_record_by_name():
    """monte_carlo.trace_arrays: a stage's record (thrusters: ``act``, with its per-sample ``period``; sensing:
    ``est``) becomes one array per field, named by its path and cut to the first K seeds; None stays out."""
    from auvjax_experiments import monte_carlo as script  # experiments/monte_carlo.py, installed

    from auvjax import actuators, sensing

    n_seeds, steps = 3, 4
    arr = lambda *shape: np.arange(n_seeds * steps * int(np.prod(shape, dtype=int))).reshape(n_seeds, steps, *shape)  # noqa: E731
    period = actuators.Period(*(arr(2) for _ in actuators.Period._fields))
    act = closedloop.ActTrace(arr(6), arr(6), period, arr(), arr())
    est = sensing.Record(*(arr() for _ in sensing.Record._fields))
    base = {f: arr() for f in closedloop.Trace._fields if f not in ("act", "est")}
    out = script.trace_arrays(closedloop.Trace(**base, act=act, est=est), keep=2)
    assert set(out) == (set(base) | {f"act_{f}" for f in ("u_lo", "u_hi", "fault_index", "fault_t")}
                        | {f"act_period_{f}" for f in actuators.Period._fields}
                        | {f"est_{f}" for f in sensing.Record._fields})
    assert all(a.shape[0] == 2 for a in out.values())
    np.testing.assert_array_equal(out["act_period_" + actuators.Period._fields[0]], period[0][:2])
    assert set(script.trace_arrays(closedloop.Trace(**base), keep=2)) == set(base)  # ideal, perfect: no stages
