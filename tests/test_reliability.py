"""Reliability: bad input fails in one line before any work; outputs are atomic; a killed run
resumes to byte-identical tables; a diverging seed is flagged without touching the others.

docs/reliability.md ("Bad input") lists the inputs tried here and the message each gets.
"""

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pandas as pd
import pytest
from kill import kill_at_first_batch
from lanes import SIM, engine_lanes

from auvjax import check, cli, closedloop, disturbances, io, montecarlo, runstore, trajectories
from auvjax.params import FALCON

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MC = os.path.join(ROOT, "experiments", "monte_carlo.py")
REPRO = os.path.join(ROOT, "experiments", "reproduce_paper.py")


def load_script(path):
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = load_script(MC)


def listing(folder):
    """Every folder under ``folder``, and every file with its size and mtime: 'nothing created or changed'."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        out.update({os.path.relpath(os.path.join(dirpath, n), folder): "dir" for n in dirnames})
        for n in filenames:
            st = os.stat(os.path.join(dirpath, n))
            out[os.path.relpath(os.path.join(dirpath, n), folder)] = (st.st_size, st.st_mtime_ns)
    return out


def assert_usage_error(r, needle):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(lines) == 1, r.stderr
    assert needle in lines[0] and "error:" in lines[0], lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""


# --- bad input: one subprocess per class (exit 2, one line, nothing written) ---------------------

BAD_MC = [
    (["--seeds", "0"], "--seeds must be an integer from 1 to 10000000"),  # non-positive count
    (["--seeds", "abc"], "argument --seeds: invalid int value"),  # not a number (argparse)
    (["--batch-size", "100000"], "--batch-size must be an integer from 1 to 65536"),  # absurd size
    (["--qp-iters", "0"], "--qp-iters must be an integer from 1 to 100000"),
    (["--trajectory", "zigzag"], "--trajectory must be one of raster, sinusoid"),  # unknown name
    (["--param-error", "fins=0.1"], "--param-error: unknown coefficient or group 'fins'"),  # malformed spec
    (["--param-error", "damping=1"], "--param-error damping: fraction must be in [0, 1)"),  # >= 100 %
    (["--frobnicate"], "unrecognized arguments: --frobnicate"),
    (["--resume", "--overwrite"], "--resume continues the run in --out and --overwrite replaces it"),
]


@pytest.mark.parametrize("args, needle", BAD_MC, ids=[" ".join(a) for a, _ in BAD_MC])
def test_monte_carlo_bad_input_subprocess(tmp_path, args, needle):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, MC, *args, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, needle)
    assert os.listdir(tmp_path) == []


SCRIPTS = sorted(n for n in os.listdir(os.path.join(ROOT, "experiments")) if n.endswith(".py"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_cli_rejects_an_unknown_option_in_one_line(tmp_path, script):
    """Every CLI in experiments/ uses cli.ArgumentParser: one line on stderr, exit 2, nothing written."""
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", script), "--frobnicate", "--out",
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, "error:")
    assert os.listdir(tmp_path) == []


def test_stress_corpus_references_only_needs_a_corpus(tmp_path):
    """``stress_corpus.py --references-only`` keeps the states of an existing corpus: without one, one line,
    exit 2, nothing written."""
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "stress_corpus.py"), "--references-only",
                        "--out", str(tmp_path / "none.npz")], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, "--references-only")
    assert os.listdir(tmp_path) == []


def test_bad_input_fails_before_jax_is_imported():
    """Validation imports no JAX: the CLI module and auvjax.cli load without it."""
    code = (f"import sys; sys.argv = ['monte_carlo.py', '--seeds', '0']; sys.path.insert(0, {ROOT!r});"
            f"import auvjax.cli, runpy\ntry:\n    runpy.run_path({MC!r}, run_name='__main__')\n"
            "except SystemExit as e:\n    assert e.code == 2\nassert 'jax' not in sys.modules, 'jax imported'\n"
            "print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "ok", r.stderr


def _run_mc_inprocess(capsys, argv):
    with pytest.raises(SystemExit) as e:
        mc.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, err


BAD_MC_INPROCESS = [
    (["--seeds", "-5"], "--seeds must be an integer from 1 to 10000000, got -5"),
    (["--seeds", "20000000"], "--seeds must be an integer from 1 to 10000000, got 20000000"),
    (["--cpu-devices", "-1"], "--cpu-devices must be an integer from 0 to 256, got -1"),
    (["--batch-size", "0"], "--batch-size must be an integer from 1 to 65536, got 0"),
    (["--qp-iters", "1000000"], "--qp-iters must be an integer from 1 to 100000, got 1000000"),
    (["--seed-start", "-1"], "--seed-start must be an integer from 0 to 4294967295, got -1"),
    (["--seed-start", "4294967295", "--seeds", "2"], "--seed-start + --seeds must be at most 4294967296"),
    (["--base-seed", "-1"], "--base-seed must be an integer from 0 to 9223372036854775807, got -1"),
    (["--vector-width", "-1"], "--vector-width must be an integer from 0 to 65536, got -1"),
    (["--save-traces", "-1"], "--save-traces must be an integer from 0 to 65536, got -1"),
    (["--steps", "5"], "--steps must be an integer from 12 (statistics start after 5 s, at step 11) to 100000, got 5"),
    (["--disturbance", "storm"], "--disturbance must be 'none' or a '+'-sum of random, current, wave"),
    (["--disturbance", "random+"], "--disturbance must be 'none' or a '+'-sum of random, current, wave"),
    (["--plant", "hybrid"], "--plant must be one of kinematic, dynamic, got 'hybrid'"),
    (["--dtype", "float16"], "--dtype must be one of float64, float32, got 'float16'"),
    (["--check", "some"], "--check must be 'all', 'none' or a non-negative number of seeds, got 'some'"),
    (["--check", "-2"], "--check must be 'all', 'none' or a non-negative number of seeds, got '-2'"),
    (["--param-error", "damping"], "--param-error items must be NAME=FRACTION, got 'damping'"),
    (["--param-error", "damping=abc"], "--param-error damping: fraction must be a number, got 'abc'"),
    (["--param-error", "damping=-0.1"], "--param-error damping: fraction must be in [0, 1), got -0.1"),
    (["--param-error", "damping=nan"], "--param-error damping: fraction must be in [0, 1), got nan"),
    (["--param-error", "damping=0.1,"], "--param-error items must be NAME=FRACTION, got ''"),
]


@pytest.mark.parametrize("args, needle", BAD_MC_INPROCESS, ids=[" ".join(a) for a, _ in BAD_MC_INPROCESS])
def test_monte_carlo_bad_input_messages(tmp_path, capsys, args, needle):
    code, err = _run_mc_inprocess(capsys, [*args, "--out", str(tmp_path / "out")])
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert os.listdir(tmp_path) == []


def test_unwritable_out(tmp_path):
    """A folder we cannot create files in (/sys refuses even root), and a path under a file."""
    r = subprocess.run([sys.executable, MC, "--out", "/sys/auvjax-out"], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, "--out '/sys/auvjax-out' is not writable")
    (tmp_path / "afile").write_text("x")
    r = subprocess.run([sys.executable, MC, "--out", str(tmp_path / "afile" / "run")], capture_output=True,
                       text=True, timeout=120)
    assert_usage_error(r, "cannot be created")
    r = subprocess.run([sys.executable, MC, "--out", str(tmp_path / "afile")], capture_output=True, text=True,
                       timeout=120)
    assert_usage_error(r, "is a file, not a folder")
    assert os.listdir(tmp_path) == ["afile"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_read_only_out(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = subprocess.run([sys.executable, MC, "--out", str(ro / "run")], capture_output=True, text=True, timeout=120)
        assert_usage_error(r, "is not writable")
        assert os.listdir(ro) == []
    finally:
        ro.chmod(0o700)


TINY = ["--seeds", "24", "--batch-size", "1", "--steps", "12", "--check", "all", "--plant", "kinematic",
        "--param-error", "none", "--no-figures", "--quiet"]


def _fake_run(out, argv, tool="monte_carlo"):
    """Record in ``out`` the identity of a run of ``argv`` without running it (no JAX)."""
    a = mc.build_parser().parse_args([*argv, "--out", str(out)])
    mc.validate(a)
    runstore.RunStore.open(str(out), tool, cli.options(a))


def test_out_of_another_configuration_is_refused(tmp_path):
    out = tmp_path / "run"
    _fake_run(out, TINY)
    before = listing(tmp_path)
    other = [*TINY[:1], "25", *TINY[2:]]
    r = subprocess.run([sys.executable, MC, *other, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, "holds a run with other options (--seeds 24 there, 25 here); choose another --out or "
                          "pass --overwrite to replace it")
    r = subprocess.run([sys.executable, MC, *other, "--resume", "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert_usage_error(r, "--resume: --out")
    r = subprocess.run([sys.executable, REPRO, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert_usage_error(r, "holds a monte_carlo run, not a reproduce_paper run")
    assert listing(tmp_path) == before
    # the same options are accepted (the outputs are replaced), with --resume as well; --overwrite replaces another run
    p = mc.build_parser()
    same = p.parse_args([*TINY, "--out", str(out)])
    mc.validate(same)
    assert cli.check_out(str(out), "monte_carlo", cli.options(same), cli.defaults(p)) == cli.OutState(True, False)
    assert cli.check_out(str(out), "monte_carlo", cli.options(same), cli.defaults(p), resume=True).resume
    a = p.parse_args([*other, "--out", str(out)])
    mc.validate(a)
    assert cli.check_out(str(out), "monte_carlo", cli.options(a), cli.defaults(p), overwrite=True).replace


def test_run_of_an_older_version_is_identified_by_its_config(tmp_path):
    """A folder written before run.json existed (config.json with 'options') is compared by those options;
    an option it does not know counts as its default."""
    out = tmp_path / "old"
    out.mkdir()
    a = mc.build_parser().parse_args([*TINY, "--out", str(out)])
    mc.validate(a)
    opts = dict(vars(a))
    opts.pop("controller", None)  # an option added later
    (out / "config.json").write_text(json.dumps({"options": opts, "wall_s": 1.0}))
    p = mc.build_parser()
    assert cli.check_out(str(out), "monte_carlo", cli.options(a), cli.defaults(p)).found
    b = p.parse_args([*TINY, "--steps", "20", "--out", str(out)])
    with pytest.raises(cli.UsageError, match="--steps 12 there, 20 here"):
        cli.check_out(str(out), "monte_carlo", cli.options(b), cli.defaults(p))


BAD_REPRO = [
    (["--steps", "3"], "--steps must be an integer from 12"),
    (["--bounds", "linear,wide"], "--bounds: unknown 'wide'; allowed: linear, printed, all"),
    (["--percentile-seeds", "-1"], "--percentile-seeds must be an integer from 0"),
    (["--check", "some"], "argument --check: invalid choice: 'some'"),
    (["--plants", "dynamic,fins"], "--plants: unknown 'fins'; allowed: kinematic, dynamic"),
]


@pytest.mark.parametrize("args, needle", BAD_REPRO, ids=[" ".join(a) for a, _ in BAD_REPRO])
def test_reproduce_paper_bad_input(tmp_path, args, needle):
    r = subprocess.run([sys.executable, REPRO, *args, "--out", str(tmp_path / "out")], capture_output=True,
                       text=True, timeout=120)
    assert_usage_error(r, needle)
    assert os.listdir(tmp_path) == []


def test_name_tables_match_the_package():
    """auvjax.cli repeats these names so validation needs no JAX; they must stay equal."""
    assert cli.TRAJECTORIES == tuple(trajectories.TRAJECTORIES)
    assert cli.DISTURBANCES == tuple(disturbances.PAPER)
    assert cli.PLANTS == closedloop.PLANTS
    assert set(cli.DTYPES) == set(check.TOLERANCE)
    for spec in ("none", "random", "random+current", "wave+random+current", "storm", "random+", "", "Random"):
        try:
            disturbances.parse(spec)
            ok = True
        except ValueError:
            ok = False
        try:
            cli.disturbance(spec)
            ok_cli = True
        except cli.UsageError:
            ok_cli = False
        assert ok == ok_cli, spec


# --- atomic outputs ------------------------------------------------------------------------------

def test_atomic_path_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "t.csv"
    io.write_csv(pd.DataFrame({"a": [1, 2]}), str(target))
    before = target.read_bytes()
    with pytest.raises(RuntimeError):
        with io.atomic_path(str(target)) as tmp:
            with open(tmp, "w") as fh:
                fh.write("half")
            raise RuntimeError("killed while writing")
    assert target.read_bytes() == before and os.listdir(tmp_path) == ["t.csv"]


def test_sigkill_during_writes_leaves_a_complete_file(tmp_path):
    """A process rewriting a 2 MB JSON file in a loop, killed at an arbitrary moment: the file is
    complete (one of the two contents written), a stale temporary file at most, which
    ``remove_stale_temps`` clears."""
    target = tmp_path / "big.json"
    code = ("from auvjax import io\n"
            "a = {'v': list(range(200000)), 'k': 'a'}; b = {'v': list(range(200000)), 'k': 'b'}\n"
            "i = 0\nwhile True:\n    io.write_json(a if i % 2 else b, " + repr(str(target)) + ")\n    i += 1\n")
    p = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.time() + 60
        while not target.exists() and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(0.7)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    d = json.loads(target.read_text())
    assert d["k"] in ("a", "b") and d["v"] == list(range(200000))
    io.remove_stale_temps(str(tmp_path))
    assert os.listdir(tmp_path) == ["big.json"]


WRITE_CALL = re.compile(r"(?:\.to_csv|\.savefig|np\.save\w*|json\.dump|\.tofile)\(\s*(\w*)|\.write_(?:text|bytes)\(")
BUFFER = re.compile(r"(\w+)\s*=\s*[\w.]*(?:BytesIO|StringIO)\(")


def test_every_output_goes_through_io():
    """No module of the package or the experiments writes a file except through auvjax.io
    (serialising into an in-memory BytesIO/StringIO buffer is not a file write; a scratch file
    that is no output may say so on its line with the comment '# io: not an output')."""
    offenders = []
    for folder in ("auvjax", "experiments"):
        for name in sorted(os.listdir(os.path.join(ROOT, folder))):
            if not name.endswith(".py") or (folder, name) == ("auvjax", "io.py"):
                continue
            text = open(os.path.join(ROOT, folder, name)).read()
            buffers = set(BUFFER.findall(text))
            for n, line in enumerate(text.splitlines(), 1):
                if "# io: not an output" in line:
                    continue
                calls = [m for m in WRITE_CALL.finditer(line) if m.group(1) not in buffers or not m.group(1)]
                if calls or ("open(" in line and any(f"{q}{m}{q}" in line for m in ("w", "wb", "a", "x")
                                                     for q in "\"'")):
                    offenders.append(f"{folder}/{name}:{n}: {line.strip()}")
    assert offenders == []


# --- batch persistence ---------------------------------------------------------------------------

def test_runstore_saves_loads_and_skips_unreadable_batches(tmp_path):
    store = runstore.RunStore.open(str(tmp_path / "r"), "t", {"a": 1})
    store.save(8, {"seed": np.arange(8, 12), "x": np.ones((4, 3))})
    store.save(0, {"seed": np.arange(4)})
    assert store.completed() == [0, 8]
    np.testing.assert_array_equal(store.load(8)["x"], np.ones((4, 3)))
    with open(store.path(8), "wb") as fh:
        fh.write(b"PK\x03\x04 truncated")
    assert store.load(8) is None and store.load(16) is None
    assert runstore.read_identity(str(tmp_path / "r")) == {"tool": "t", "options": {"a": 1}}
    store.finish()
    assert store.completed() == []


def _mc(args, out, env, **kw):
    return subprocess.Popen([sys.executable, MC, *args, "--out", str(out)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_kill_and_resume_gives_identical_tables(tmp_path):
    """24 one-seed batches with the ProxSuite check. Uninterrupted run; the same run SIGKILLed as
    soon as its first batch file exists, refused a resume with other options, resumed: per_seed.csv,
    summary.csv and cte_time.csv are byte-identical. The compiled program is shared through the suite's
    persistent JAX cache (tests/conftest.py) with the other kinematic 12-step CLI runs: one compile."""
    env = dict(os.environ)
    full, killed = tmp_path / "full", tmp_path / "killed"
    t0 = time.time()
    p = _mc(TINY, full, env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    t_full = time.time() - t0

    t0 = time.time()
    p = _mc(TINY, killed, env)
    kill_at_first_batch(p, killed / "batches" / "batch_0.npz")
    t_kill = time.time() - t0
    saved = runstore.RunStore(str(killed)).completed()
    assert not (killed / "per_seed.csv").exists() and 1 <= len(saved) < 24, saved

    other = [*TINY[:1], "23", *TINY[2:]]
    r = subprocess.run([sys.executable, MC, *other, "--resume", "--out", str(killed)], capture_output=True,
                       text=True, timeout=120)
    assert_usage_error(r, "--resume: --out")
    assert runstore.RunStore(str(killed)).completed() == saved

    t0 = time.time()
    p = _mc([*TINY, "--resume"], killed, env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    t_resume = time.time() - t0
    assert f"{len(saved)} batches loaded" in out
    for name in ("per_seed.csv", "summary.csv", "cte_time.csv"):
        assert (full / name).read_bytes() == (killed / name).read_bytes(), name
    assert not (killed / "batches").exists() and not [n for n in os.listdir(killed) if n.startswith(".")]
    cfg = json.loads((killed / "config.json").read_text())
    assert cfg["batches_resumed"] == len(saved) and cfg["qp_check"]["n_qps_checked"] == 24 * 12
    print(f"\nresume test: uninterrupted {t_full:.1f} s, killed after {t_kill:.1f} s with {len(saved)} of 24 "
          f"batches saved, resumed in {t_resume:.1f} s")


# --- failures flagged, never fatal ---------------------------------------------------------------

ZERO_MASS = FALCON._replace(m=0.0, X_dvx=0.0)  # no mass at all along x: M singular, the state goes NaN
PLANTED = ["--seeds", "4", "--batch-size", "4", "--steps", "12", "--plant", "dynamic", "--disturbance", "random",
           "--param-error", "X_dvx=0.05,m=0.05", "--loss-threshold", "1000", "--check", "none", "--no-figures",
           "--quiet"]


@pytest.fixture(scope="module")
def planted():
    """The engine's batch for seeds 0-3 through ``lanes.rollout``, clean and with seed 2's plant
    replaced by ZERO_MASS (same compiled program)."""
    a = mc.build_parser().parse_args([*PLANTED, "--out", "unused"])
    cfg = montecarlo.MCConfig(sim=SIM, param_error=mc.validate(a))
    dist, key, seeds = disturbances.parse("random"), jax.random.key(0), np.arange(4)
    clean = jax.tree.map(np.asarray, engine_lanes(cfg, dist, key, seeds))
    bad = jax.tree.map(np.asarray, engine_lanes(cfg, dist, key, seeds, {2: ZERO_MASS}))
    return clean, bad


def test_planted_divergence_is_flagged_and_isolated(planted):
    clean, bad = planted
    assert bool(bad.diverged[2]) and bool(bad.lost[2]) and not np.any(clean.diverged)
    assert not np.isfinite(bad.s[2]).all()  # the state really went non-finite
    for f in clean._fields:  # the other seeds of the same vmapped batch: bit-identical
        if getattr(clean, f) is None:  # ideal actuators: no thruster record
            continue
        np.testing.assert_array_equal(getattr(bad, f)[[0, 1, 3]], getattr(clean, f)[[0, 1, 3]], err_msg=f)


def test_planted_divergence_through_the_cli(planted, tmp_path, capsys, monkeypatch):
    """monte_carlo.py with the engine's batch replaced by the planted one: exit 0, the diverged seed's
    metrics empty in per_seed.csv, the summary over the 3 others and counting the fourth, a warning;
    the other rows identical to the clean run's."""
    clean, bad = planted
    results = {}
    for name, res in (("clean", clean), ("planted", bad)):
        monkeypatch.setattr(montecarlo, "run_batch", lambda cfg, dist, key, seeds, *a, _r=res, **k: _r)
        out = tmp_path / name
        assert mc.main([*PLANTED, "--out", str(out)]) == 0
        results[name] = (out, capsys.readouterr())
    out, cap = results["planted"]
    rows = pd.read_csv(out / "per_seed.csv")
    assert rows.diverged.tolist() == [False, False, True, False]
    assert rows.loc[2, ["cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m"]].isna().all()
    assert rows.loc[2, ["scale_X_dvx", "scale_m"]].tolist() == [0.0, 0.0]
    assert rows.loc[2, "qp_not_converged_steps"] > 0  # QP trouble counted for the seed
    clean_lines = (results["clean"][0] / "per_seed.csv").read_text().splitlines()
    planted_lines = (out / "per_seed.csv").read_text().splitlines()
    assert [planted_lines[i] for i in (0, 1, 2, 4)] == [clean_lines[i] for i in (0, 1, 2, 4)]
    summary = pd.read_csv(out / "summary.csv").set_index("metric")
    assert summary.loc["cte_mean_m", "n"] == 3
    np.testing.assert_allclose(summary.loc["cte_mean_m", "mean"], rows.cte_mean_m.dropna().mean())
    assert summary.loc["diverged", "n"] == 4 and summary.loc["diverged", "mean"] == 0.25
    warnings = [ln for ln in cap.err.splitlines() if ln.startswith("warning:")]
    assert any("diverged" in w and "summary excludes" in w for w in warnings), cap.err
    assert any("QP steps did not converge" in w for w in warnings), cap.err
    assert "diverged" in cap.out  # the printed summary says how many it excluded
    assert json.loads((out / "config.json").read_text())["n_diverged"] == 1

    # the same command again into the same folder replaces its outputs (here: with the clean batch)
    monkeypatch.setattr(montecarlo, "run_batch", lambda cfg, dist, key, seeds, *a, **k: clean)
    assert mc.main([*PLANTED, "--out", str(out)]) == 0
    assert (out / "per_seed.csv").read_text().splitlines() == clean_lines
    # other options need --overwrite, which first removes the old run's outputs (a stale figure here)
    (out / "cte_time.png").write_bytes(b"stale")
    with pytest.raises(SystemExit):
        mc.main([*PLANTED, "--base-seed", "1", "--out", str(out)])
    assert mc.main([*PLANTED, "--base-seed", "1", "--overwrite", "--out", str(out)]) == 0
    assert not (out / "cte_time.png").exists() and runstore.read_identity(str(out))["options"]["base_seed"] == 1


def test_compilation_cache_folder_and_switch(monkeypatch, tmp_path):
    """``cli.compilation_cache``: JAX's persistent cache in the user's cache folder (XDG_CACHE_HOME, else
    ~/.cache), JAX_COMPILATION_CACHE_DIR where the user set one, nothing with AUVJAX_NO_CACHE set."""
    env = {"XDG_CACHE_HOME": str(tmp_path), cli.NO_CACHE: "1"}
    monkeypatch.setattr(os, "environ", env)  # the function reads and writes os.environ only
    assert cli.compilation_cache() is None and "JAX_COMPILATION_CACHE_DIR" not in env
    env[cli.NO_CACHE] = "0"
    assert cli.compilation_cache() == str(tmp_path / "auvjax" / "jax") == env["JAX_COMPILATION_CACHE_DIR"]
    assert env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0"  # every program, also the quick ones
    env.clear()
    env.update(HOME=str(tmp_path), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "mine"))
    assert cli.compilation_cache() == str(tmp_path / "mine")
    del env["JAX_COMPILATION_CACHE_DIR"]
    assert cli.compilation_cache() == str(tmp_path / ".cache" / "auvjax" / "jax")
