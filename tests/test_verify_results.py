"""experiments/verify_results.py: each committed result re-run from its own config.json; --quick in the suite."""

import importlib
import subprocess

import pandas as pd
import pytest
from auvjax_experiments import verify_results as vr

from auvjax import cli


def _parse(tool, argv):
    mod = importlib.import_module(f"auvjax_experiments.{tool}")
    return (mod.parse_args if tool == "reproduce_paper" else lambda a: mod.build_parser().parse_args(a))(argv)


@pytest.mark.parametrize("s", [s for s in vr.slices(2) if s.tool != "margin_table"], ids=lambda s: s.result)
def test_every_committed_config_is_a_valid_study_file(s, tmp_path):
    """Each result's config.json, given back as --config with its slice's flags, parses: the derived values
    a script records beside its options (robustness's held_error, reproduce_paper's readings) and the lists
    it records for comma-separated options are taken back, nothing is refused."""
    argv = [a.replace("OUT", str(tmp_path / "o")) if a.startswith("OUT") else a for a in s.argv]
    a = _parse(s.tool, argv)
    opts = vr._options(s.config)
    assert a.config == s.config
    for key in ("vehicle", "plant", "disturbance", "trajectory"):
        if key in opts:
            assert getattr(a, key) == opts[key], key


def _csv(path, rows):
    pd.DataFrame(rows, columns=["seed", "cte_mean_m", "lost"]).to_csv(path, index=False)


def test_compare_counts_identical_rows_and_names_the_first_difference(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    _csv(a, [[0, 0.5, False], [1, 0.25, False], [2, 0.125, True]])
    _csv(b, [[2, 0.125, True], [1, 0.2500001, False]])  # a slice: fewer rows, any order
    n, same, detail = vr.compare(str(a), str(b), ("seed",))
    assert (n, same) == (2, 1)
    assert detail == ("first at row ('1',): cte_mean_m 0.25 against 0.2500001 (relative 4.0e-07); "
                      "largest relative difference 4.0e-07")
    _csv(b, [[1, 0.5, True], [3, 0.1, False]])
    assert vr.compare(str(a), str(b), ("seed",)) == (
        2, 0, "first at row ('1',): cte_mean_m 0.25 against 0.5 (relative 5.0e-01); largest relative difference "
              "5.0e-01; 1 rows not in the committed table")
    _csv(b, [[1, 0.25, True]])
    assert vr.compare(str(a), str(b), ("seed",), ("seed", "cte_mean_m")) == (1, 1, "")  # those columns only
    pd.DataFrame([[0, 0.5]], columns=["seed", "cte_mean"]).to_csv(b, index=False)
    assert vr.compare(str(a), str(b), ("seed",)) == (0, 0, "header differs")


def test_quick_reproduces_the_main_job_and_the_margin_table(tmp_path, capsys, shipped_compiler):
    """The cheap slices: the main job's first 2 seeds (every QP checked) and the real-hardware margin.csv
    from its runs, byte for byte, compiled as a user's run is (``shipped_compiler``); the report says so
    per file."""
    out = tmp_path / "report.csv"
    assert vr.main(["--quick", "--out", str(out)]) == 0
    rep = pd.read_csv(out)
    assert list(rep.columns) == list(vr.REPORT_COLUMNS)
    assert set(rep.result) == {vr.MAIN_JOB, vr.MARGIN}
    assert (rep.outcome == "reproduced").all() and (rep.rows_identical == rep.rows_compared).all()
    assert rep.set_index("result").rows_compared.to_dict() == {vr.MAIN_JOB: 2, vr.MARGIN: 62}  # 7 x 8 + 6
    assert "2 of 2 reproduced" in capsys.readouterr().out


def test_bad_input_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        vr.main(["--quick", "--only", "no-such-result"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no committed result matches --only 'no-such-result'" in err


def test_git_clean_tells_a_modified_tree(tmp_path):
    """config.json's git_clean: True for a checkout at its commit, False once a tracked file changes (an
    untracked file or another run's output under results/ does not count), None outside git."""
    assert cli.git_clean(str(tmp_path)) is None

    def run(*a):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=tmp_path, check=True,
                       capture_output=True)

    run("init", "-q")
    (tmp_path / "f.txt").write_text("a")
    run("add", "f.txt")
    run("commit", "-q", "-m", "x")
    (tmp_path / "new.txt").write_text("untracked")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.csv").write_text("1")
    run("add", "results/r.csv")
    run("commit", "-q", "-m", "r")
    (tmp_path / "results" / "r.csv").write_text("2")  # another run's output
    assert cli.git_clean(str(tmp_path)) is True
    (tmp_path / "f.txt").write_text("b")
    assert cli.git_clean(str(tmp_path)) is False
    commit = cli.git_commit()
    assert cli.provenance(commit)["git_clean"] == cli._CLEAN_AT[commit]  # as it was when the run started
