"""The NumPy + ProxSuite baseline loop against auvjax's closed loop, and benchmark.py's smoke mode.

The baseline (``auvjax.baseline``) shares no code with the JAX path but the parameters and the
disturbance draws, so the agreement of the cross-track error series checks prediction, QP, plants and
inversion together. Tolerance 1e-6 m (the benchmark's stated bound): both solvers reach about 1e-8 on
each QP (ProxSuite at eps_abs 1e-12, the JAX solver polished), measured 3e-11 (kinematic) and 2e-9 m
(dynamic) over 20 steps. The configurations are test_closedloop's (SHORT and the dynamic 30-step one),
so the suite compiles them once.
"""

import importlib.util
import os

import jax
import numpy as np
import pandas as pd
import pytest

from auvjax import baseline, closedloop, disturbances, montecarlo
from auvjax.params import FALCON

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RANDOM = disturbances.parse("random")
COLUMNS = ["method", "plant", "dtype", "seeds", "batch_size", "qp_iters", "wall_s", "compile_s", "seeds_per_s",
           "speedup_vs_loop", "qp_max_err", "peak_rss_mib"]


@pytest.mark.parametrize("plant", ["kinematic", "dynamic"])
def test_baseline_loop_agrees_with_auvjax(plant):
    cfg = closedloop.SimConfig(plant=plant, n_steps=30)
    key = montecarlo.seed_keys(jax.random.key(0), 0).disturbance  # seed 0 of the Monte Carlo engine
    tr = closedloop.simulate(cfg, FALCON, FALCON, RANDOM, key)
    d = baseline.disturbance_series(RANDOM, key, cfg.steps)
    np.testing.assert_allclose(d, np.asarray(tr.d), rtol=0, atol=1e-14)  # the same input data
    loop = baseline.run_seed(d, plant)
    assert loop.qp_solved.all()
    np.testing.assert_allclose(loop.cte, np.asarray(tr.cte), rtol=0, atol=1e-6)
    np.testing.assert_allclose(loop.s, np.asarray(tr.s), rtol=0, atol=1e-6)
    assert np.max(np.abs(loop.qp_x - np.asarray(tr.qp_x))) < 1e-6


def _benchmark_module():
    spec = importlib.util.spec_from_file_location("benchmark", os.path.join(ROOT, "experiments", "benchmark.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmark_quick_writes_the_table(tmp_path, capsys):
    bench = _benchmark_module()
    assert list(bench.COLUMNS) == COLUMNS
    out = tmp_path / "bench"
    rc = bench.main(["--quick", "--steps", "14", "--plants", "dynamic", "--dtypes", "float64", "--loop-seeds", "1",
                     "--seeds-list", "2", "--batch-size", "2", "--check-seeds", "1", "--check-batch", "2",
                     "--parts", "loop,auvjax,check", "--out", str(out)])
    assert rc == 0
    df = pd.read_csv(out / "benchmark.csv")
    assert list(df.columns) == COLUMNS
    assert set(df["method"]) == {"loop", "auvjax", "proxsuite_check"}
    auv = df[df["method"] == "auvjax"].iloc[0]
    assert auv["seeds"] == 2 and auv["qp_max_err"] <= 1e-6 and auv["seeds_per_s"] > 0
    assert (out / "benchmark.png").stat().st_size > 0
    import json

    extra = json.loads((out / "benchmark.json").read_text())
    assert extra["configs"][0]["loop_vs_auvjax_cte"] <= 1e-6  # the benchmark's own cross-check
    assert "ProxSuite check of every QP" in capsys.readouterr().out


def test_benchmark_rejects_bad_options_before_any_work(tmp_path, capsys):
    bench = _benchmark_module()
    out = tmp_path / "never"
    for argv in (["--plants", "submarine"], ["--seeds-list", "10,x"], ["--device", "tpu"], ["--parts", "all"]):
        with pytest.raises(SystemExit) as e:
            bench.main([*argv, "--out", str(out)])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("benchmark.py: error: --") and "\n" not in err
    assert not out.exists()
