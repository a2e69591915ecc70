"""Command-line validation shared by the experiment scripts: one line on stderr, exit 2, nothing written.

Every CLI in ``experiments/`` checks all of its options before any work and before it creates
any file or folder. A bad option ends the program with one line on stderr that names the
option, the value received and what is allowed, exit status 2, and no traceback. This module
imports only the standard library, NumPy and plain-Python ``auvjax`` modules (never JAX), so a bad command
fails in a fraction of a second. Name tables that live in JAX modules are repeated here
(``TRAJECTORIES``, ``DISTURBANCES``, ``PLANTS``, ``DTYPES``); a test keeps them equal.

Use from a script::

    from auvjax import cli, runstore

    parser = cli.ArgumentParser(description=...)          # one-line errors for argparse's own checks too
    parser.add_argument("--seeds", type=int, default=100)
    cli.add_out_options(parser, default=None, resume=True)  # --out, --overwrite, --resume
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):                        # UsageError -> one line, exit 2
        cli.int_range("--seeds", args.seeds, 1, cli.MAX_SEEDS)
        traj = cli.trajectory(args.trajectory)            # returns the validated name
        perr = cli.param_error(args.param_error)           # ((coefficient, fraction), ...)
        options = cli.options(args)                       # what identifies the run
        out = cli.check_out(args.out, "my_tool", options, cli.defaults(parser),
                            overwrite=args.overwrite, resume=args.resume)
    import jax                                            # only now: the work
    store = runstore.RunStore.open(args.out, "my_tool", options, resume=out.resume,
                                   outputs=("table.csv",) if out.replace else ())  # stale files of other options

Validators (each returns the validated value or raises ``UsageError``, whose text starts with
the option's name):

- ``int_range(option, value, lo, hi) -> int``; ``number(option, value, lo=None, hi=None, lo_open=False)
  -> float`` (finite, within the bounds)
- ``choice(option, value, allowed) -> str``; ``trajectory(name)``, ``plant(name)``, ``dtype(name)``
- ``disturbance(spec, option="--disturbance") -> str``: 'none' or a '+'-sum of random, current, wave
- ``param_error(spec, option="--param-error") -> tuple[(coefficient, fraction), ...]``: unknown
  coefficient or group, malformed item, fraction outside [0, 1)
- ``count_or_all(option, value) -> "all" | "none" | int``: e.g. ``--check``; ``checked_seeds(check, seeds)``
- ``seed_range(seed_start, seeds)``: seed indices must fit the 32-bit ``fold_in`` data
- ``vector_width(width) -> int``: --vector-width 0 resolved (16, every batch padded up to a multiple)
- ``add_study_options(parser, names, **defaults)``, ``check_study_options(args)``, ``study_config(args)``:
  the options the experiments share (``STUDY_OPTIONS``: seeds, base seed, trajectory or waypoint file,
  disturbance, plant, controller, vehicle file, loss threshold, dtype, QP iterations, steps), declared,
  checked and turned into ``(SimConfig, VehicleParams)`` in one place (by ``studyconfig.sim_config``,
  from the plain values); ``ArgumentParser`` reads ``--config``
- ``options(args, exclude=OUTPUT_ONLY) -> dict``: the options that define a run (everything but
  where and how outputs are shown: --out, --quiet, --overwrite, --resume, --no-figures,
  --save-traces, and the process layout --coordinator, --num-processes, --process-id, --cpu-devices);
  ``defaults(parser) -> dict``
- ``warn(message)``: an end-of-run warning line on stderr (the run still exits 0)
- ``compilation_cache()``: before JAX starts, JAX's persistent compilation cache on in ``cache_dir()``
  ($XDG_CACHE_HOME/auvjax/jax or ~/.cache/auvjax/jax; JAX_COMPILATION_CACHE_DIR wins), off with AUVJAX_NO_CACHE=1;
  ``compile_clock()``: the seconds JAX traces, lowers and compiles inside a block
- ``check_out(path, tool, options, defaults, overwrite=False, resume=False, option="--out") -> OutState``:
  refuses a path that is a file, lies under a file, or is not writable; a folder that holds a run of
  another tool or with other options (unless ``overwrite``); ``resume`` with other options;
  ``resume`` together with ``overwrite``. Rerunning the same options is allowed (outputs replaced).
  ``OutState(found, resume, replace)``: a run of these options is there; continue it; an
  ``--overwrite`` replaces a run of other options (pass its outputs to ``RunStore.open`` to remove them).
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import math
import os
import sys
import tempfile
from typing import NamedTuple

from auvjax import io, params, runstore, studyconfig, waypoints

# Names defined in JAX modules, repeated so validation does not import JAX (tests/test_reliability.py
# checks them against trajectories.TRAJECTORIES, disturbances.PAPER, closedloop.PLANTS).
TRAJECTORIES = ("raster", "sinusoid")
DISTURBANCES = ("random", "current", "wave")
PLANTS = ("kinematic", "dynamic")
DTYPES = ("float64", "float32")

MAX_SEEDS = 10_000_000
MAX_BATCH = 65_536
MAX_QP_ITERS = 100_000
MAX_STEPS = 100_000
SEED_SPACE = 2**32  # fold_in folds 32-bit data: seed indices beyond it would repeat

OUTPUT_ONLY = runstore.OUTPUT_ONLY  # the options that are not part of a run's identity (defined with it)
# closedloop.CONTROLLERS (a test keeps them equal)
CONTROLLERS = ("paper", "innerloop", "attitude", "dob", "dob_attitude")
MARGIN_CONTROLLERS = CONTROLLERS[:4]  # robustness.py's default: the controllers of the ideal-hardware margin study
VEHICLES = ("falcon", "bluerov2_heavy")  # the files in auvjax/vehicles/


class UsageError(ValueError):
    """Bad command-line input; the message starts with the option's name."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``prog: error: <message> (see --help)``, exit 2, and a study file.

    ``--config PATH`` (unless ``config=False``) reads any of the parser's options from a TOML file
    (``seeds = 100``, ``param-error = "all=0.2"``: long names, '-' or '_') or from a run's
    ``config.json`` (its ``options``, so ``--config run/config.json`` repeats the run); flags on the command
    line override the file, and an unknown key is refused like an unknown flag. ``derived`` names the
    values a script computes from its options and records beside them in its config.json: a run's JSON
    may hold them, and they are left out (the script derives them again).
    """

    def __init__(self, *args, config: bool = True, derived: tuple[str, ...] = (), **kwargs):
        super().__init__(*args, **kwargs)
        self.derived = tuple(derived)
        if config:
            self.add_argument("--config", default=None, metavar="PATH",
                              help="study file: options as TOML keys (or a run's config.json); flags given here "
                                   "override it")

    def error(self, message):
        line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {line} (see --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        path = _config_path(args) if any(a.option_strings == ["--config"] for a in self._actions) else None
        if path is not None:
            namespace = namespace or argparse.Namespace()
            for k, v in self._study_file(path).items():
                setattr(namespace, k, v)
        return super().parse_known_args(args, namespace)

    def _study_file(self, path: str) -> dict:
        """The options of a study file, converted like the flags they stand for."""
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError as e:
            self.error(f"--config {path!r}: cannot read ({e.strerror})")
        try:
            if path.lower().endswith(".json"):
                doc = json.loads(raw)
                doc = doc.get("options", doc) if isinstance(doc, dict) else doc
                if isinstance(doc, dict):
                    doc.pop("cmd", None)  # sensitivity's subcommand: given on the command line
                    for k in self.derived:
                        doc.pop(k, None)
                    # a comma-separated option the script recorded as its list (``name_list``)
                    doc = {k: ",".join(map(str, v)) if isinstance(v, list) and all(isinstance(x, (str, int, float))
                                                                                     for x in v) else v
                           for k, v in doc.items()}
            else:
                doc = io.tomllib.loads(raw.decode())
        except (ValueError, UnicodeDecodeError) as e:
            self.error(f"--config {path!r}: not valid {'JSON' if path.lower().endswith('.json') else 'TOML'} ({e})")
        if not isinstance(doc, dict):
            self.error(f"--config {path!r}: must hold a table of options")
        actions = {a.dest: a for a in self._actions
                   if a.option_strings and a.dest not in ("help", "config") and a.help != argparse.SUPPRESS}
        out = {}
        for key, value in doc.items():
            dest = str(key).replace("-", "_")
            act = actions.get(dest)
            flag = f"--{dest.replace('_', '-')}"
            if act is None:
                self.error(f"--config {path!r}: unknown option {key!r}")
            if isinstance(act, argparse._StoreTrueAction):
                if not isinstance(value, bool):
                    self.error(f"--config {path!r}: {flag} is a switch: true or false, got {value!r}")
            elif isinstance(value, (dict, list)):
                self.error(f"--config {path!r}: {flag} must be a single value, got {value!r}")
            elif value is not None and act.type is not None:
                try:
                    value = act.type(value) if isinstance(value, str) else value
                except (TypeError, ValueError):
                    self.error(f"--config {path!r}: {flag}: invalid value {value!r}")
            if act.choices is not None and value not in act.choices:
                self.error(f"--config {path!r}: {flag} must be one of {', '.join(map(str, act.choices))}, "
                           f"got {value!r}")
            out[dest] = value
        return out


def script_parser(doc: str, *, defaults: bool = False, help_position: int | None = None, epilog_after: int = 1,
                  **kwargs) -> ArgumentParser:
    """The parser of a script whose module docstring is ``doc``: its first paragraph the description, the
    paragraphs after the first ``epilog_after`` the epilog. ``defaults``: each option's help ends with its
    default (argparse's ArgumentDefaultsHelpFormatter); otherwise the epilog is shown as written.
    ``help_position``: the column the options' help starts at. Other keywords go to ``ArgumentParser``."""
    parts = doc.split("\n\n", epilog_after)
    base = argparse.ArgumentDefaultsHelpFormatter if defaults else argparse.RawDescriptionHelpFormatter
    fmt = base if help_position is None else (lambda prog: base(prog, max_help_position=help_position))
    return ArgumentParser(description=parts[0], epilog=parts[epilog_after], formatter_class=fmt, **kwargs)


def _config_path(args) -> str | None:
    """The value of the last --config among the command-line arguments (None when absent)."""
    path = None
    for i, a in enumerate(args):
        if a == "--config" and i + 1 < len(args):
            path = args[i + 1]
        elif a.startswith("--config="):
            path = a.split("=", 1)[1]
    return path


@contextlib.contextmanager
def usage_errors(parser: argparse.ArgumentParser):
    """Turn a ``UsageError`` raised inside the block into ``parser.error`` (one line, exit 2)."""
    try:
        yield
    except UsageError as e:
        parser.error(str(e))


def add_out_options(parser, default=None, resume=False, help_out="output folder"):
    """--out, --overwrite and (``resume=True``) --resume with the shared meaning."""
    parser.add_argument("--out", default=default, help=help_out)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a run of other options in --out (the same options replace it anyway)")
    if resume:
        parser.add_argument("--resume", action="store_true",
                            help="continue the killed run in --out from its saved batches (same options only); "
                                 "starts it if --out holds no run")


def add_devices_option(parser) -> None:
    parser.add_argument("--cpu-devices", type=int, default=0,
                        help="XLA host devices the CPU is split into, the seeds sharded over them (0: one per core; "
                             "a row's tracking statistics are bit-identical for any count, its QP residual to the "
                             "last bits)")


# The options the experiments share, declared once: dest -> (default, type, help). A script takes the
# ones it has with ``add_study_options`` (its own defaults where they differ), ``check_study_options``
# validates them and ``study_config`` turns them into the closed loop's configuration.
STUDY_OPTIONS = {
    "seeds": (1000, int, "number of seeds (Monte Carlo samples)"),
    "base_seed": (0, int, "base PRNG key; seed i uses fold_in(key(base), i)"),
    "trajectory": ("raster", None, "raster (eq. 64), sinusoid (eq. 65), or a waypoint file PATH.csv with columns "
                                   "t,x,y,z (s, m, ENU; interpolated linearly, docs/own-vehicle.md)"),
    "disturbance": ("random", None, "none, random (61), current (62), wave (63), or a sum such as random+current"),
    "plant": ("dynamic", None, "kinematic (the commanded velocity is the velocity) or dynamic (eqs 9-13, RK4)"),
    "controller": ("paper", None, "paper (Algorithm 1 as published), innerloop (inner velocity loop, K = 10 1/s), "
                                  "attitude (innerloop plus attitude and rate weights in the MPC cost) or dob "
                                  "(innerloop plus a disturbance observer, L = 2 1/s; docs/robustness.md)"),
    "vehicle": ("falcon", None, f"vehicle file PATH.toml (coefficients of Table 1 by name, optional [mpc] limits "
                                f"and weights; docs/own-vehicle.md) or a shipped one: {', '.join(VEHICLES)}"),
    "loss_threshold": (5.0, float, "m: a seed has lost the path when its cross-track error exceeds this after 5 s"),
    "dtype": ("float64", None, "float64 or float32"),
    "qp_iters": (100, int, "ADMM iterations per warm-started QP (static)"),
    "steps": (None, int, "steps per run (default: the whole trajectory)"),
    # the vehicle's hardware (docs/thrusters.md)
    "actuators": ("ideal", None, "ideal (the exact wrench the controller asks for, the paper's) or thrusters (the "
                                 "vehicle file's [thrusters] table: limits, deadband, lag, allocation; dynamic plant)"),
    "allocation": ("qp", None, "thrusters: qp (the allocation QP, solved by the JAX solver, checked by ProxSuite) or "
                               "pinv (pseudoinverse, then each thruster clipped)"),
    "allocation_weights": ("1,1,1,1,1,1", None, "thrusters, allocation QP: the weight of each axis' shortfall, "
                                                "surge, sway, heave, roll, pitch, yaw (N and N m; above 1 on roll "
                                                "and pitch keeps the vehicle upright when the thrust falls short)"),
    "thrust_margin": (0.8, float, "thrusters, thrust-aware MPC: the share (0, 1] of each axis' capacity the MPC "
                                  "may plan for"),
    "thruster_fault": ("none", None, "thrusters: none, random (per seed: one thruster or none fails at a random "
                                     "time) or I@T (thruster I, from 0, fails at T s)"),
    "fault_mode": ("zero", None, "what a failed thruster gives: zero, stuck (its force at the failure time) or "
                                 "efficiency (half its force)"),
    "fault_aware": ("no", None, "yes: the allocation learns of the fault 1 s after it (the failed thruster left out); "
                                "no: never"),
    "time_scale": ("1", None, "speed factor on the trajectory (0 < S <= 4; 0.5 flies it at half speed), or "
                              "feasible (the vehicle's: its reference at most 80 %% of the speed its thrust holds)"),
    "sensors": ("perfect", None, "perfect (the controller sees the true state), default (DVL, AHRS, gyro, depth, "
                                 "position fixes and an EKF in the loop at 20 Hz; docs/estimation.md), default_x2, "
                                 "default_x4 (their noise doubled, quadrupled) or a [sensors] file PATH.toml; "
                                 "dynamic plant"),
}
STUDY_OPTIONS["filter_angular_noise"] = (
    1.0, float, "EKF with --sensors: its process noise on the angular accelerations times this (1: the default "
                "tuning); above 1 the filter follows unmodelled moments such as a centre-of-buoyancy error "
                "(docs/robustness.md)")
STUDY_OPTIONS["filter_bias"] = (
    "no", None, "EKF with --sensors: yes adds six states, the body acceleration the nominal model misses (a "
                "random walk per axis), estimated with the rest; no: the 18-state filter (docs/estimation.md)")
STUDY_OPTIONS["filter_water"] = (
    "default", None, "EKF with --sensors: its model of the water velocity: default (a slow current, a random "
                     "walk), matched (a random walk of sigma^2 / T per axis, matched to the random disturbance's "
                     "redraw every period) or redraw (redrawn at each sampling instant with mean 0 and std sigma, "
                     "as eq. 61 draws it; the random disturbance alone)")
HARDWARE = ("actuators", "allocation", "allocation_weights", "thrust_margin", "thruster_fault", "fault_mode",
            "fault_aware", "time_scale", "sensors", "filter_angular_noise", "filter_bias", "filter_water")
MAX_NOISE_SCALE = 1e8
ACTUATORS = ("ideal", "thrusters")
ALLOCATIONS = ("qp", "pinv")  # allocation.METHODS (a test keeps them equal)


def add_study_options(parser, names, **defaults) -> None:
    """Declare the shared options ``names`` (keys of ``STUDY_OPTIONS``) on ``parser``; ``defaults``
    replaces a default (``seeds=100``) or a help text (``plant_help="..."``)."""
    for n in names:
        default, typ, help_ = STUDY_OPTIONS[n]
        kw = dict(default=defaults.get(n, default), help=defaults.get(f"{n}_help", help_))
        if typ is not None:
            kw["type"] = typ
        parser.add_argument(f"--{n.replace('_', '-')}", **kw)


def check_study_options(a) -> None:
    """Validate the shared options ``a`` has (raises ``UsageError``); the vehicle and waypoint files are read."""
    have = vars(a)
    if "seeds" in have:
        int_range("--seeds", a.seeds, 1, MAX_SEEDS)
        seed_range(getattr(a, "seed_start", 0), a.seeds)
    if "base_seed" in have:
        int_range("--base-seed", a.base_seed, 0, 2**63 - 1)
    w = None  # a waypoint file's waypoints, read once (the speed warning below needs them)
    if "trajectory" in have:
        if waypoints.is_file(a.trajectory):
            w = _waypoint_file(a.trajectory)
        else:
            trajectory(a.trajectory)
    if "disturbance" in have:
        disturbance(a.disturbance)
    if "plant" in have:
        plant(a.plant)
    if "controller" in have:
        choice("--controller", a.controller, CONTROLLERS)
    mpc = _vehicle_file(a.vehicle)[1] if "vehicle" in have else None
    if w is not None:
        mpc = params.read_vehicle("falcon")[1] if mpc is None else mpc
        fast, limit = waypoints.max_speed(w), min(mpc.X_max[6:9])
        if fast > limit:
            warn(f"{os.path.basename(a.trajectory)} asks for up to {fast:.3g} m/s, above the vehicle's "
                 f"smallest velocity limit ({limit:g} m/s per body axis): the vehicle may fall behind the reference")
    if "loss_threshold" in have:
        number("--loss-threshold", a.loss_threshold, lo=0.0, lo_open=True)
    if "dtype" in have:
        dtype(a.dtype)
    if "qp_iters" in have:
        int_range("--qp-iters", a.qp_iters, 1, MAX_QP_ITERS)
    if "steps" in have:
        steps(a.steps)
    if "actuators" in have:
        hardware(a)


def hardware(a) -> None:
    """Validate the hardware options (``HARDWARE``); the vehicle's [thrusters] table is read when used."""
    from auvjax import thrusters

    choice("--actuators", a.actuators, ACTUATORS)
    choice("--allocation", a.allocation, ALLOCATIONS)
    choice("--fault-mode", a.fault_mode, thrusters.FAULT_MODES)
    choice("--fault-aware", a.fault_aware, ("no", "yes"))
    try:
        kind, idx, _ = thrusters.parse_fault(a.thruster_fault)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if a.time_scale != "feasible":
        number("--time-scale", _float("--time-scale", a.time_scale), lo=0.0, hi=MAX_TIME_SCALE, lo_open=True)
    if "sensors" in vars(a):
        check_sensors(a)
    have = vars(a)
    if "filter_angular_noise" in have:
        number("--filter-angular-noise", a.filter_angular_noise, lo=0.0, hi=MAX_NOISE_SCALE, lo_open=True)
    if "filter_bias" in have:
        choice("--filter-bias", a.filter_bias, ("no", "yes"))
    if "filter_water" in have:
        water_model("--filter-water", a.filter_water, getattr(a, "disturbance", "random"))
    for name in ("filter_angular_noise", "filter_bias", "filter_water"):  # the filter's options need one
        if name in have and have[name] != STUDY_OPTIONS[name][0] and getattr(a, "sensors", "perfect") == "perfect":
            raise UsageError(f"--{name.replace('_', '-')} {have[name]:{'g' if isinstance(have[name], float) else ''}} "
                             "needs --sensors (perfect sensing has no filter)")
    if "allocation_weights" in have:
        allocation_weights(a.allocation_weights)
    if "thrust_margin" in have:
        number("--thrust-margin", a.thrust_margin, lo=0.0, hi=1.0, lo_open=True)
    if a.actuators == "ideal":
        for name in ("thruster_fault", "time_scale", "allocation_weights", "thrust_margin"):
            val = have.get(name, STUDY_OPTIONS[name][0])
            if val == "feasible" or (name != "time_scale" and _differs(have, name)):  # a time scale alone is fine
                raise UsageError(f"--{name.replace('_', '-')} {val} needs --actuators thrusters")
        return
    if getattr(a, "plant", "dynamic") != "dynamic":
        raise UsageError(f"--actuators thrusters needs --plant dynamic (forces), got --plant {a.plant}")
    layout = _thruster_table(getattr(a, "vehicle", "falcon"))
    if kind == "fixed" and idx >= layout.n:
        raise UsageError(f"--thruster-fault: thruster {idx} does not exist ({getattr(a, 'vehicle', 'falcon')} has "
                         f"{layout.n}: 0 .. {layout.n - 1})")


MAX_TIME_SCALE = 4.0  # trajectories.MAX_TIME_SCALE (a test keeps them equal)


def _float(option: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{option} must be a number or 'feasible', got {text!r}") from None


def _thruster_table(path: str):
    from auvjax import studyconfig

    try:
        return studyconfig.thruster_layout(path)
    except params.VehicleFileError as e:
        raise UsageError(f"--vehicle: {e}") from None
    except studyconfig.NoThrusters as e:
        raise UsageError(f"--actuators thrusters: {e}") from None


def time_scale(a) -> float:
    """The trajectory's speed factor of checked options (``studyconfig.scale_of``). Imports JAX."""
    from auvjax import studyconfig

    return studyconfig.scale_of(getattr(a, "vehicle", "falcon"), getattr(a, "trajectory", "raster"),
                                getattr(a, "time_scale", "1"))


def loss_after_s(a) -> float:
    """When losses count (``MCConfig.loss_after_s``): 5 s, divided by the time scale of a slowed path."""
    from auvjax import metrics

    return metrics.T_SKIP / min(1.0, time_scale(a))


SENSOR_NAMES = ("perfect", "default", "default_x2", "default_x4")  # sensors.NAMED (a test keeps them equal)


def check_sensors(a) -> None:
    """Validate ``--sensors`` (raises ``UsageError``): a name is checked without JAX; a PATH.toml is read
    (``sensors.load_sensors``, which imports JAX)."""
    spec = getattr(a, "sensors", "perfect")
    if spec not in SENSOR_NAMES and not spec.endswith(".toml"):
        raise UsageError(f"--sensors must be one of {', '.join(SENSOR_NAMES)} or a .toml file, got {spec!r}")
    if spec != "perfect" and getattr(a, "plant", "dynamic") != "dynamic":
        raise UsageError(f"--sensors {spec} needs --plant dynamic (the filter's model is the dynamic one)")
    if spec.endswith(".toml"):
        sensor_config(a)


def sensor_config(a):
    """The ``sensors.SensorConfig`` of ``--sensors`` (None: perfect sensing). Imports JAX."""
    from auvjax import sensors, studyconfig

    try:
        return studyconfig.sensor_config(getattr(a, "sensors", "perfect"))
    except sensors.SensorFileError as e:
        raise UsageError(f"--sensors: {e}") from None


def study_config(a, **overrides):
    """(``closedloop.SimConfig``, ``VehicleParams``) of checked shared options, built by
    ``studyconfig.sim_config`` from those the script has; ``overrides`` are further ``SimConfig``
    fields (or option values). Imports JAX."""
    have = {n: getattr(a, n) for n in STUDY_CONFIG_OPTIONS if hasattr(a, n)}
    return studyconfig.sim_config(**{**have, **overrides})


# the options ``studyconfig.sim_config`` takes: its keywords, each the option of the same name
STUDY_CONFIG_OPTIONS = tuple(n for n, q in inspect.signature(studyconfig.sim_config).parameters.items()
                             if q.kind is q.KEYWORD_ONLY)


def vehicle(path: str, option: str = "--vehicle") -> str:
    """A vehicle file (or shipped name) that ``params.read_vehicle`` accepts."""
    _vehicle_file(path, option)
    return path


def _vehicle_file(path: str, option: str = "--vehicle"):
    """``params.read_vehicle(path)``, its errors as ``UsageError``."""
    try:
        return params.read_vehicle(path)
    except params.VehicleFileError as e:
        raise UsageError(f"{option}: {e}") from None


def _differs(opts: dict, name: str) -> bool:
    return opts.get(name, STUDY_OPTIONS[name][0]) != STUDY_OPTIONS[name][0]


def filter_tags(opts: dict) -> list:
    """The filter's settings that are not the defaults, as labels ("filter angular noise x100", "filter bias",
    "water redraw"), from a script's options (``vars(args)`` or a config.json's ``options``)."""
    out = []
    if _differs(opts, "filter_angular_noise"):
        out.append(f"filter angular noise x{opts['filter_angular_noise']:g}")
    if _differs(opts, "filter_bias"):
        out.append("filter bias")
    if _differs(opts, "filter_water"):
        out.append(f"water {opts['filter_water']}")
    return out


def thruster_tags(opts: dict) -> list:
    """The thrusters' allocation weights and thrust margin where not the defaults, as labels."""
    out = []
    if _differs(opts, "allocation_weights"):
        out.append(f"weights {opts['allocation_weights']}")
    if _differs(opts, "thrust_margin"):
        out.append(f"margin {opts['thrust_margin']:g}")
    return out


def tag(value: str) -> str:
    """A file-name part for an option value: a file's name without folder or extension."""
    return os.path.splitext(os.path.basename(value))[0] if os.sep in value or "." in value else value


VECTOR_WIDTH = 16  # --vector-width 0


def vector_width(width: int) -> int:
    """--vector-width 0: 16 seeds per vmap, whatever the batch size (a batch is padded up to a
    multiple of the width), so that a seed's row is bit-identical for every batch size and
    --seed-start chunk. Several seeds per vmap share each dispatched op, and 16 is where wider stops
    paying (the early-exit loops of a vmap wait for its slowest lane; docs/performance.md)."""
    return width or VECTOR_WIDTH


# XLA:CPU compiles a while loop with no product, scatter or custom call into one kernel when its buffers
# are small (1 kB by default); above that it dispatches every op of every iteration. Raised, the polish's
# Gauss-Jordan inverses, the plant's RK4 sub-steps and the random-number loops run as one kernel each:
# fewer dispatches per closed-loop step, the same bits (docs/performance.md).
SMALL_LOOP_FLAG = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def fuse_small_loops() -> None:
    """Before JAX starts: add ``SMALL_LOOP_FLAG`` to XLA_FLAGS unless it already sets backend extra options."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_extra_options" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {SMALL_LOOP_FLAG}".strip()


def use_cpu_devices(n: int) -> int:
    """Before JAX starts: split the CPU into n XLA host devices (0: one per core) unless XLA_FLAGS
    already sets a count, and ``fuse_small_loops``. A closed-loop batch keeps about one core busy, so
    seeds sharded over one device per core use all the cores (docs/performance.md, docs/scale-out.md).
    Returns the count asked for."""
    n = n or os.cpu_count() or 1
    fuse_small_loops()
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return n


NO_CACHE = "AUVJAX_NO_CACHE"  # set (not '' or '0'): the CLIs leave JAX's persistent cache off


def cache_dir() -> str:
    """The CLIs' compilation cache: $XDG_CACHE_HOME/auvjax/jax, else ~/.cache/auvjax/jax."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "auvjax", "jax")


def compilation_cache() -> str | None:
    """Before JAX starts: JAX's persistent compilation cache on, in JAX_COMPILATION_CACHE_DIR where
    that is set, else ``cache_dir()``, for every program however fast it compiles, so that a second
    run of the same study loads its executables instead of compiling them (the same executables, the
    same bits). Subprocesses inherit it through the environment. Off when ``NO_CACHE`` is set.
    Returns the folder, or None when off."""
    if os.environ.get(NO_CACHE, "") not in ("", "0"):
        return None
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    return os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir())


COMPILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
                  "/jax/core/compile/backend_compile_duration": "compile_s"}


@contextlib.contextmanager
def compile_clock():
    """Seconds JAX spends tracing, lowering and compiling (XLA; a program found in the persistent cache
    counts its load) inside the block, from ``jax.monitoring``'s events, summed over programs and threads:
    a dict with the keys ``trace_s``, ``lower_s``, ``compile_s``, filled in as the block runs."""
    import jax.monitoring

    out = dict.fromkeys(COMPILE_EVENTS.values(), 0.0)

    def listen(event, duration, **_):
        if event in COMPILE_EVENTS:
            out[COMPILE_EVENTS[event]] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield out
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def int_range(option: str, value: int, lo: int, hi: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise UsageError(f"{option} must be an integer from {lo} to {hi}, got {value!r}")
    return value


def steps(value: int | None) -> int | None:
    """--steps: None (the whole trajectory) or at least 12 (the statistics use t > 5 s: step 11 on)."""
    if value is not None and not (isinstance(value, int) and 12 <= value <= MAX_STEPS):
        raise UsageError(f"--steps must be an integer from 12 (statistics start after 5 s, at step 11) "
                         f"to {MAX_STEPS}, got {value}")
    return value


def number(option: str, value: float, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False) -> float:
    """A finite float within [lo, hi] ((lo, hi] with ``lo_open``)."""
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        lo_s = "" if lo is None else (f" > {lo:g}" if lo_open else f" >= {lo:g}")
        hi_s = "" if hi is None else f" <= {hi:g}"
        both = " and".join(s for s in (lo_s, hi_s) if s)
        raise UsageError(f"{option} must be a finite number{both}, got {value!r}")
    return float(value)


def allocation_weights(spec: str) -> tuple:
    """``--allocation-weights``: six positive finite numbers, comma-separated."""
    parts = spec.split(",")
    try:
        w = tuple(float(x) for x in parts)
    except ValueError:
        w = ()
    if len(w) != 6 or not all(math.isfinite(x) and x > 0 for x in w):
        raise UsageError(f"--allocation-weights must be 6 positive numbers (surge, sway, heave, roll, pitch, yaw), "
                         f"got {spec!r}")
    return w


def water_model(option: str, value: str, disturbance: str) -> str:
    """A filter water model (``studyconfig.WATER_MODELS``); redraw only with the random disturbance alone
    (``estimator.redraw_water_noise``'s rule, checked here before JAX is imported)."""
    choice(option, value, ("default", "matched", "redraw"))
    if value == "redraw" and set(disturbance.split("+")) != {"random"}:
        raise UsageError(f"{option} redraw models the random disturbance alone (eq. 61), got --disturbance "
                         f"{disturbance} (use matched or default)")
    return value


def choice(option: str, value: str, allowed) -> str:
    if value not in allowed:
        raise UsageError(f"{option} must be one of {', '.join(allowed)}, got {value!r}")
    return value


def name_list(option: str, text: str, allowed=None) -> list[str]:
    """A comma-separated list of distinct names, each in ``allowed`` (when given)."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items or len(set(items)) != len(items):
        raise UsageError(f"{option} must be a comma-separated list without repeats, got {text!r}")
    if allowed is not None:
        bad = [x for x in items if x not in allowed]
        if bad:
            raise UsageError(f"{option}: unknown {', '.join(map(repr, bad))}; allowed: {', '.join(allowed)}")
    return items


def trajectory(name: str, option: str = "--trajectory") -> str:
    """A built-in trajectory name or a waypoint file (``waypoints.read``) lasting at least 12 periods."""
    if not waypoints.is_file(name):
        return choice(option, name, TRAJECTORIES + ("PATH.csv",))
    _waypoint_file(name, option)
    return name


def _waypoint_file(name: str, option: str = "--trajectory") -> waypoints.Waypoints:
    """``waypoints.read(name)`` lasting at least 12 periods, its errors as ``UsageError``."""
    try:
        w = waypoints.read(name)
    except waypoints.WaypointFileError as e:
        raise UsageError(f"{option}: {e}") from None
    if round(w.duration / params.PAPER_MPC.T) < 12:
        raise UsageError(f"{option}: {os.path.basename(name)} lasts {w.duration:g} s; at least "
                         f"{12 * params.PAPER_MPC.T:g} s (12 periods: the statistics start after 5 s)")
    return w


def plant(name: str, option: str = "--plant") -> str:
    return choice(option, name, PLANTS)


def dtype(name: str, option: str = "--dtype") -> str:
    return choice(option, name, DTYPES)


def disturbance(spec: str, option: str = "--disturbance") -> str:
    """The grammar of ``disturbances.parse``: 'none' or a '+'-sum of the paper's disturbances."""
    if spec.strip() == "none":
        return spec
    bad = [p.strip() for p in spec.split("+") if p.strip() not in DISTURBANCES]
    if bad:
        raise UsageError(f"{option} must be 'none' or a '+'-sum of {', '.join(DISTURBANCES)} "
                         f"(e.g. random+current), got {spec!r}")
    return spec


def param_error(spec: str, option: str = "--param-error") -> tuple[tuple[str, float], ...]:
    """``params.parse_param_error`` with its ValueError turned into a UsageError naming the option."""
    try:
        return params.parse_param_error(spec)
    except ValueError as e:
        msg = str(e)
        raise UsageError(msg if msg.startswith(option) else f"{option}: {msg}") from None


def count_or_all(option: str, value: str) -> str | int:
    """'all', 'none' or a non-negative integer."""
    if value in ("all", "none"):
        return value
    try:
        k = int(value)
    except ValueError:
        k = -1
    if k < 0:
        raise UsageError(f"{option} must be 'all', 'none' or a non-negative number of seeds, got {value!r}")
    return k


def checked_seeds(check: str, n_seeds: int) -> int:
    """How many first seeds a --check value ('all', 'none' or K, already validated) has ProxSuite check."""
    return n_seeds if check == "all" else 0 if check == "none" else min(int(check), n_seeds)


def seed_range(seed_start: int, seeds: int) -> None:
    int_range("--seed-start", seed_start, 0, SEED_SPACE - 1)
    if seed_start + seeds > SEED_SPACE:
        raise UsageError(f"--seed-start + --seeds must be at most {SEED_SPACE} (seed indices are 32-bit), "
                         f"got {seed_start} + {seeds}")


def options(args: argparse.Namespace, exclude=OUTPUT_ONLY) -> dict:
    """The options that identify a run (JSON-normalised), i.e. all but those in ``exclude``."""
    return _normal({k: v for k, v in vars(args).items() if k not in exclude})


def defaults(parser: argparse.ArgumentParser) -> dict:
    return _normal({a.dest: a.default for a in parser._actions if a.dest != "help"})


def _normal(obj):
    return json.loads(json.dumps(obj, default=str))


class OutState(NamedTuple):
    found: bool  # the folder holds a run of the same tool and options
    resume: bool  # continue it from its saved batches
    replace: bool = False  # --overwrite of a run with other options: remove its outputs first


def check_out(path: str, tool: str, options: dict, defaults: dict | None = None, overwrite: bool = False,
              resume: bool = False, option: str = "--out") -> OutState:
    """Validate an output folder without creating anything (see the module docstring)."""
    if resume and overwrite:
        raise UsageError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    writable_folder(path, option)
    stored = runstore.read_identity(path)
    if stored is None:
        return OutState(found=False, resume=False)
    if stored.get("tool") not in (None, tool):
        if overwrite:
            return OutState(found=False, resume=False, replace=True)
        raise UsageError(f"{option} {path!r} holds a {stored['tool']} run, not a {tool} run; "
                         f"choose another {option} or pass --overwrite to replace it")
    diff = _differences(stored.get("options"), options, defaults or {})
    if diff:
        if resume:
            raise UsageError(f"--resume: {option} {path!r} holds a run with other options ({diff}); resume "
                             f"with the options it was started with, or drop --resume and pass --overwrite")
        if not overwrite:
            raise UsageError(f"{option} {path!r} holds a run with other options ({diff}); "
                             f"choose another {option} or pass --overwrite to replace it")
        return OutState(found=False, resume=False, replace=True)
    return OutState(found=True, resume=resume)


def _differences(stored, current: dict, defaults: dict) -> str:
    """'--seeds 8 there, 16 here; ...' or '' when the runs agree. An option missing from a stored
    run counts as its default."""
    if not isinstance(stored, dict):
        return "options unreadable"
    out = []
    for k in sorted(set(stored) | set(current)):
        there = stored.get(k, defaults.get(k))
        here = current.get(k, defaults.get(k))
        if there != here:
            out.append(f"--{k.replace('_', '-')} {_show(there)} there, {_show(here)} here")
    return "; ".join(out)


def _show(v):
    return "unset" if v is None else str(v)


def writable_folder(path: str, option: str) -> None:
    """``path`` is, or can become, a folder we can write to; probes without leaving anything."""
    if not path:
        raise UsageError(f"{option} must be a folder path, got {path!r}")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{option} {path!r} is a file, not a folder")
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise UsageError(f"{option} {path!r} cannot be created: {probe!r} is a file")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-probe.", dir=probe)
        os.close(fd)
        os.remove(tmp)
    except OSError as e:
        raise UsageError(f"{option} {path!r} is not writable ({probe!r}: {e.strerror})") from None


def warn(message: str) -> None:
    """An end-of-run warning on stderr (the run still exits 0)."""
    print(f"warning: {message}", file=sys.stderr)


def provenance(commit: str | None = None) -> dict:
    """The record every run's config carries: the commit it ran (``git_commit``, taken at the run's
    start), the versions of what it ran on, the device and the machine, and the ProxSuite build that
    checked its QPs (``check.BUILD``; "not loaded" where the run checked none)."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    import jax

    def ver(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return "unknown"

    commit = commit or git_commit()
    return dict(git_commit=commit, git_clean=_CLEAN_AT[commit] if commit in _CLEAN_AT else git_clean(),
                versions=dict(python=platform.python_version(), jax=jax.__version__,
                              **{n: ver(n) for n in ("numpy", "proxsuite", "pandas", "SALib")}),
                device=str(jax.devices()[0]), machine=f"{platform.machine()}, {os.cpu_count()} CPUs", cpu=cpu_model(),
                proxsuite_build=getattr(sys.modules.get("auvjax.check"), "BUILD", "not loaded"))


def cpu_model() -> str:
    """The CPU's model name and its widest vector extension (Linux ``/proc/cpuinfo``; "unknown" elsewhere),
    recorded beside the machine: compiled code and the reference solver's SIMD paths are the CPU's."""
    try:
        with open("/proc/cpuinfo") as fh:
            info = fh.read()
    except OSError:
        return "unknown"
    name = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "unknown")
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    simd = next((s for s in ("avx512f", "avx2", "avx", "sse4_2") if s in flags), None)
    return f"{name} ({simd})" if simd else name


def git_clean(folder: str | None = None) -> bool | None:
    """Whether the tracked files of the checkout (holding ``folder``, default this package) equal its HEAD
    commit, outside ``results/`` (the outputs of other runs change nothing a run computes); None outside git.
    A run of a dirty tree is not the commit it records."""
    import subprocess

    try:
        r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                            ":(top,exclude)results"], capture_output=True,
                           text=True, timeout=10, cwd=folder or os.path.dirname(os.path.abspath(__file__)))
    except Exception:
        return None
    return None if r.returncode else not r.stdout.strip()


_CLEAN_AT: dict[str, bool | None] = {}  # commit -> git_clean() when git_commit() first read it (a run's start)


def git_commit() -> str:
    """The checkout's HEAD commit, recorded in every run's config ("unknown" outside git); whether the
    tree was clean then goes with it into ``provenance``."""
    import subprocess

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                                cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or "unknown"
    except Exception:
        commit = "unknown"
    if commit not in _CLEAN_AT:
        _CLEAN_AT[commit] = git_clean()
    return commit
