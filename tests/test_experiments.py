"""The experiment scripts end to end on a tiny run."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COLUMNS = ["trajectory", "disturbance", "plant", "bounds", "max_m", "min_m", "mean_m",
           "paper_max_m", "paper_min_m", "paper_mean_m"]


def test_reproduce_paper_smoke(tmp_path):
    """The kinematic plant only, one reading (one compile per table; the dynamic closed loop is
    test_closedloop's), no percentile seeds (``test_percentiles_of_the_paper_among_our_seeds``)."""
    out = tmp_path / "res"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "reproduce_paper.py"),
                        "--steps", "14", "--no-figures", "--check", "none", "--plants", "kinematic",
                        "--bounds", "printed", "--percentile-seeds", "0", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for name, traj in (("table2.csv", "raster"), ("table3.csv", "sinusoid")):
        df = pd.read_csv(out / name)
        assert list(df.columns) == COLUMNS
        assert len(df) == 4 and set(df.trajectory) == {traj} and set(df.plant) == {"kinematic"}
        assert set(df.disturbance) == {"none", "random", "current", "wave"} and set(df.bounds) == {"printed"}
        assert df[["max_m", "min_m", "mean_m"]].notna().all().all()
    rd = pd.read_csv(out / "table_readings.csv")
    assert len(rd) == 16 and set(rd.window) == {"t>5", "t>=5"}
    strict = rd[rd.window == "t>5"].reset_index(drop=True)
    tables = pd.concat([pd.read_csv(out / n) for n in ("table2.csv", "table3.csv")]).reset_index(drop=True)
    pd.testing.assert_frame_equal(strict[COLUMNS], tables[COLUMNS])  # the tables use the window t > 5 s
    assert (strict.t_max_s > 5.0).all() and (rd[rd.window == "t>=5"].t_max_s >= 5.0).all()
    assert not (out / "paper_percentiles.csv").exists()
    cfg = json.loads((out / "reproduce_paper_config.json").read_text())
    assert cfg["vehicle"]["m"] == 116.0 and cfg["options"]["vehicle"] == "falcon" and "git_commit" in cfg
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary files left


def test_reproduce_paper_rejects_bad_steps(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "reproduce_paper.py"),
                        "--steps", "3", "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "--steps" in r.stderr
    assert not (tmp_path / "x").exists()


def test_readings_and_percentiles():
    """The default reading comes first, 'printed' is Section 4 unchanged, a lifted reading lifts exactly
    its indices; the mid-rank percentile against a direct count."""
    from auvjax import reproduction
    from auvjax.params import PAPER_MPC

    assert next(iter(reproduction.READINGS)) == "linear"
    assert reproduction.mpc_config("printed") == PAPER_MPC
    lin = reproduction.mpc_config("linear")
    changed = [i for i in range(12) if lin.X_max[i] != PAPER_MPC.X_max[i] or lin.X_min[i] != PAPER_MPC.X_min[i]]
    assert changed == [6, 7, 8] and lin.X_max[9] == PAPER_MPC.X_max[9]
    x = [0.1, 0.2, 0.2, 0.3]
    assert reproduction.percentile_of(x, 0.2) == 50.0 and reproduction.percentile_of(x, 0.05) == 0.0
    assert reproduction.percentile_of(x, 0.3) == 87.5 and reproduction.percentile_of(x, 1.0) == 100.0


def test_percentiles_of_the_paper_among_our_seeds():
    """Per-seed statistics of a few raster seeds through the engine, and the percentile table built
    from them (columns, one row per metric, each percentile the mid-rank one)."""
    from auvjax import reproduction

    per = reproduction.per_seed_random("raster", "printed", 3, steps=14, quiet=True)
    assert set(per) == {"max", "min", "mean"} and all(v.shape == (3,) and np.isfinite(v).all() for v in per.values())
    assert len(set(per["mean"].tolist())) == 3  # three different seeds
    pct = reproduction.percentile_table({"raster": per}, 3)
    assert list(pct.columns) == ["trajectory", "disturbance", "plant", "metric", "paper_value", "percentile",
                                 "n_seeds"]
    assert len(pct) == 3 and (pct.n_seeds == 3).all()
    for _, r in pct.iterrows():
        assert r.percentile == reproduction.percentile_of(per[r.metric], r.paper_value)
