"""The experiment scripts end to end on a tiny run."""

import os
import subprocess
import sys

import pandas as pd

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COLUMNS = ["trajectory", "disturbance", "plant", "max_m", "min_m", "mean_m",
           "paper_max_m", "paper_min_m", "paper_mean_m"]


def test_reproduce_paper_smoke(tmp_path):
    """The kinematic plant only (one compile per table; the dynamic closed loop is test_closedloop's)."""
    out = tmp_path / "res"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "reproduce_paper.py"),
                        "--steps", "12", "--no-figures", "--check", "none", "--plants", "kinematic", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for name, traj in (("table2.csv", "raster"), ("table3.csv", "sinusoid")):
        df = pd.read_csv(out / name)
        assert list(df.columns) == COLUMNS
        assert len(df) == 4 and set(df.trajectory) == {traj} and set(df.plant) == {"kinematic"}
        assert set(df.disturbance) == {"none", "random", "current", "wave"}
        assert df[["max_m", "min_m", "mean_m"]].notna().all().all()
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary files left


def test_reproduce_paper_rejects_bad_steps(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "reproduce_paper.py"),
                        "--steps", "3", "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "--steps" in r.stderr
    assert not (tmp_path / "x").exists()
