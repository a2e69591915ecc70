"""A user's own path and study as files: waypoint CSVs and --config study files (checked before JAX)."""

import json
import os
import subprocess
import sys

import pytest

from auvjax import cli, waypoints

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MC = os.path.join(ROOT, "experiments", "monte_carlo.py")


def _csv(tmp_path, text, name="path.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD = "t,x,y,z\n0,0,0,-50\n10,10,0,-50\n30,10,20,-48\n"


def test_waypoint_file_is_read_with_its_duration_and_peak_speed(tmp_path):
    w = waypoints.read(_csv(tmp_path, GOOD))
    assert w.t == (0.0, 10.0, 30.0) and w.p[2] == (10.0, 20.0, -48.0) and w.duration == 30.0
    assert waypoints.max_speed(w) == pytest.approx(404**0.5 / 20)  # legs: 10 m in 10 s, sqrt(404) m in 20 s


BAD_CSV = [
    ("x,y,z\n0,0,0\n1,1,1\n", "columns must be t,x,y,z"),
    ("t,x,y,z\n0,0,0,-50\n", "needs at least two waypoints, got 1"),
    ("t,x,y,z\n0,0,0,-50\n10,nan,0,-50\n", "row 3, column x: must be a finite number, got 'nan'"),
    ("t,x,y,z\n0,0,0,-50\n10,abc,0,-50\n", "row 3, column x: must be a finite number, got 'abc'"),
    ("t,x,y,z\n1,0,0,-50\n10,1,0,-50\n", "the first time must be 0"),
    ("t,x,y,z\n0,0,0,-50\n10,1,0,-50\n10,2,0,-50\n", "times must increase strictly; row 4 has t = 10.0"),
    ("t,x,y,z\n0,0,0,-50\n10,1,0\n", "row 3 has 3 values, expected 4"),
    ("", "empty"),
]


@pytest.mark.parametrize("text, message", BAD_CSV, ids=[m for _, m in BAD_CSV])
def test_bad_waypoint_files_are_refused_naming_row_and_problem(tmp_path, text, message):
    with pytest.raises(waypoints.WaypointFileError) as e:
        waypoints.read(_csv(tmp_path, text))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_short_waypoint_path_is_refused(tmp_path):
    with pytest.raises(cli.UsageError, match="lasts 5 s; at least 6 s"):
        cli.trajectory(_csv(tmp_path, "t,x,y,z\n0,0,0,-50\n5,5,0,-50\n"))


def _parse(argv):
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import monte_carlo

    return monte_carlo.build_parser().parse_args(argv)


def test_study_file_equals_the_flags_it_holds_and_flags_override_it(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text('seeds = 12\nbase-seed = 3\ntrajectory = "sinusoid"\nparam_error = "all=0.2"\n'
                     'loss-threshold = 4\nquiet = true\nsteps = 40\n')
    flags = ["--seeds", "12", "--base-seed", "3", "--trajectory", "sinusoid", "--param-error", "all=0.2",
             "--loss-threshold", "4", "--quiet", "--steps", "40"]
    a, b = _parse(["--config", str(study)]), _parse(flags)
    assert cli.options(a) == cli.options(b)  # the options that define the rows
    assert a.quiet and b.quiet
    c = _parse(["--config", str(study), "--seeds", "5"])
    assert c.seeds == 5 and c.steps == 40


def test_a_runs_config_json_is_a_study_file(tmp_path):
    a = _parse(["--seeds", "7", "--plant", "kinematic", "--steps", "30"])
    conf = tmp_path / "config.json"
    conf.write_text(json.dumps(dict(options=cli.options(a), git_commit="x")))
    assert cli.options(_parse(["--config", str(conf)])) == cli.options(a)


@pytest.mark.parametrize("text, needle", [
    ("seeds = 4\nfins = 2\n", "unknown option 'fins'"),
    ("seeds = [4]\n", "--seeds must be a single value"),
    ("quiet = 1\n", "--quiet is a switch"),
    ("seeds = \n", "not valid TOML"),
    ('seeds = "four"\n', "--seeds: invalid value 'four'"),
    ("seeds = 0\n", "--seeds must be an integer from 1"),
])
def test_bad_study_files_one_line_exit_2_nothing_written(tmp_path, text, needle):
    study = tmp_path / "study.toml"
    study.write_text(text)
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, MC, "--config", str(study), "--out", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert needle in r.stderr.strip().splitlines()[-1] and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


EXPERIMENTS = ["monte_carlo.py", "robustness.py", "reproduce_paper.py", "sensitivity.py oat"]


@pytest.mark.parametrize("script", EXPERIMENTS)
@pytest.mark.parametrize("option, value, needle", [
    ("--vehicle", "bad_vehicle", "--vehicle: "),
    ("--config", "missing.toml", "--config 'missing.toml': cannot read"),
    ("--trajectory", "short.csv", "--trajectory: short.csv lasts 5 s"),
])
def test_every_experiment_refuses_bad_files_one_line_exit_2(tmp_path, script, option, value, needle):
    if option == "--trajectory" and script.startswith("reproduce_paper"):
        pytest.skip("reproduce_paper runs the paper's two paths: no --trajectory")
    bad = tmp_path / "bad_vehicle.toml"
    bad.write_text(open(os.path.join(ROOT, "auvjax", "vehicles", "falcon.toml")).read().replace("Iz = 13.1", ""))
    (tmp_path / "short.csv").write_text("t,x,y,z\n0,0,0,-50\n5,5,0,-50\n")
    value = {"bad_vehicle": str(bad), "short.csv": str(tmp_path / "short.csv")}.get(value, value)
    name, *sub = script.split()
    out = tmp_path / "never"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", name), *sub, option, value,
                        "--out", str(out)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert needle in line and len(r.stderr.strip().splitlines()) == 1, r.stderr
    if option == "--vehicle":
        assert "missing key rigid_body.Iz" in line
    assert not out.exists()


def test_study_file_values_are_checked_against_an_options_choices(tmp_path, capsys):
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import reproduce_paper

    study = tmp_path / "study.toml"
    study.write_text('check = "some"\n')
    with pytest.raises(SystemExit) as e:
        reproduce_paper.parse_args(["--config", str(study), "--out", str(tmp_path / "never")])
    assert e.value.code == 2 and "--check must be one of all, none, got 'some'" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_a_study_config_is_built_by_the_library_from_plain_values(tmp_path):
    """``studyconfig.sim_config`` builds what a script's parsed options give (``cli.study_config`` only
    gathers them): the paper's loop by default; thrusters on the BlueROV2 Heavy with its own table, its
    feasible time scale and the MPC at the thrusters' top speed; a vehicle without a [thrusters] table
    refused with a ValueError that names it."""
    import argparse

    from auvjax import actuators, closedloop, params, studyconfig, thrusters, trajectories

    sim, p = studyconfig.sim_config()
    assert p == params.FALCON and sim == closedloop.SimConfig(mpc=sim.mpc)
    assert sim.mpc == params.read_vehicle("falcon")[1]
    blue = os.path.join(params.VEHICLES_DIR, "bluerov2_heavy.toml")
    opts = dict(vehicle=blue, plant="dynamic", actuators="thrusters", time_scale="feasible", thruster_fault="random",
                fault_aware="yes", controller="dob", steps=12)
    sim, p = studyconfig.sim_config(**opts)
    layout = thrusters.read_thrusters(blue)
    scale = thrusters.feasible_time_scale(p, layout, trajectories.RASTER)
    assert sim.actuators.layout == layout and sim.actuators.fault.aware and sim.actuators.fault.kind == "random"
    assert sim.trajectory == trajectories.time_scaled(trajectories.RASTER, scale) and 0.0 < scale < 1.0
    assert sim.mpc == actuators.top_speed_mpc(sim.actuators, p, params.read_vehicle(blue)[1])
    assert sim.steps == 12 and sim.controller.name == "dob"
    a = argparse.Namespace(**opts, dtype="float64", qp_iters=100, seeds=3)  # seeds: not a config option
    assert cli.study_config(a) == (sim, p)

    bare = tmp_path / "v.toml"
    with open(blue) as f:
        text = f.read()
    bare.write_text(text[:text.index("[thrusters]")])
    with pytest.raises(studyconfig.NoThrusters, match=r"v\.toml has no \[thrusters\] table"):
        studyconfig.sim_config(vehicle=str(bare), actuators="thrusters")


def test_the_options_defaults_are_the_librarys():
    """A shared option's default is ``studyconfig.sim_config``'s for the same keyword, where that has one
    (None: the SimConfig's own default, e.g. the raster), so a script and a library call build the same run."""
    import inspect

    from auvjax import studyconfig

    kw = inspect.signature(studyconfig.sim_config).parameters
    assert cli.STUDY_CONFIG_OPTIONS == tuple(n for n in kw if n != "overrides")
    assert set(cli.HARDWARE) <= set(kw)
    for n in cli.STUDY_CONFIG_OPTIONS:
        if kw[n].default is not None:
            assert cli.STUDY_OPTIONS[n][0] == kw[n].default, n
    assert sum(kw[n].default is not None for n in cli.STUDY_CONFIG_OPTIONS) >= 11
