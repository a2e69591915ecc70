"""Committed results that prove themselves: re-run a slice of each from its own config.json, compare rows.

For every result under results/ that a study script wrote (a folder with config.json, or a
sensitivity design's <design>_config.json, or reproduce_paper_config.json), run the same script again
with `--config` pointing at that file, so with the options it was made with, narrowed to a slice:

    monte_carlo   the first --seeds seeds                       per_seed.csv, by seed
    robustness    --seeds seeds of one point (dob or the first   per_seed.csv, by controller, group,
                  controller, the first group, the largest       error, seed
                  error up to 0.3)
    estimation    --seeds seeds of one vehicle and controller     per_seed.csv, by vehicle, controller,
                  (the first), at a sensed level (and perfect,    actuators, sensing, seed
                  where the run had it)
    sensitivity   oat: one coefficient (X_dvx, or the design's    oat.csv, by parameter, scale
                  first parameter without it), all its seeds
                  grad: one coefficient (X_dvx)                  gradients.csv, by parameter: grad_fd,
                                                                 grad_fd_coarse
                  sobol: the first 2 (D + 2) sample rows          sobol_sample.csv, row by row
    reproduce     the kinematic plant, the linear reading        table2.csv, table3.csv, table_readings.csv
    margin table  the real-hardware margin.csv from its runs     margin.csv, whole file (no simulation)

Each compared row must be byte for byte the committed row (the header too). A result is
"reproduced" when every row of its slice is, "differs" when one is not (the report names the first
column that differs and the largest relative difference over the differing rows), "failed" when the
script did not finish.
Benchmarks and solver anchors are timings and are not re-run. --quick runs the cheap slices (the
margin table and the main job's first seeds); it is part of the test suite. Exit 0 only when every
result run is reproduced.

    python experiments/verify_results.py --out results/verify_results.csv
    python experiments/verify_results.py --quick
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import json
import os
import subprocess
import sys
import tempfile
import time
from typing import NamedTuple

from auvjax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAIN_JOB = "results/monte_carlo/raster_random_dynamic_damping0p05_float64_s1000"
MARGIN = "results/robustness/real/margin.csv"
NOT_RE_RUN = ("results/benchmark.csv", "results/benchmark_kinematic", "results/qp_anchors.csv",
              "results/thrusters/hardware_split.json")  # timings: measured, not reproducible byte for byte
ROBUSTNESS_ERROR = 0.3  # a margin slice: the largest listed error up to this (dob where it was run)
OAT_GRAD_PARAM = "X_dvx"  # the coefficient of the sensitivity slices (the largest OAT range of the paper's loop)
GRAD_FD_COLUMNS = ("parameter", "grad_fd", "grad_fd_coarse")
REPORT_COLUMNS = ("result", "tool", "slice", "table", "rows_compared", "rows_identical", "outcome", "detail", "wall_s")


class Table(NamedTuple):
    """A committed CSV, the CSV the slice writes in OUT, the key columns of a row, and the columns compared
    (None: the whole row as text)."""

    committed: str
    written: str
    keys: tuple[str, ...]
    columns: tuple[str, ...] | None = None


@dataclasses.dataclass(frozen=True)
class Slice:
    """One result and how to re-run part of it: the script, its extra flags, the tables and their row keys."""

    result: str  # the committed folder or config file, relative to the checkout
    tool: str  # the script (experiments/<tool>.py) or "margin_table"
    describe: str
    argv: tuple[str, ...]  # after the script's name; OUT stands for the slice's output folder
    tables: tuple[Table, ...]
    quick: bool = False

    @property
    def config(self) -> str | None:
        """The committed config the slice is run from (None for the margin table)."""
        return self.argv[self.argv.index("--config") + 1] if "--config" in self.argv else None


def _options(config: str) -> dict:
    with open(os.path.join(ROOT, config)) as fh:
        return json.load(fh)["options"]


def _tool(folder: str) -> str | None:
    """The script that wrote a run folder: run.json's tool, else (older runs) what its config.json holds."""
    run = os.path.join(ROOT, folder, "run.json")
    if os.path.isfile(run):
        with open(run) as fh:
            return json.load(fh).get("tool")
    with open(os.path.join(ROOT, folder, "config.json")) as fh:
        config = json.load(fh)
    return "robustness" if "error_zero" in config else ("monte_carlo" if "n_lost" in config else None)


def _names(opts: dict, key: str) -> list[str]:
    """A comma-separated option of a run, as the script read it (``cli.name_list``)."""
    return cli.name_list(f"--{key}", str(opts[key]))


def _first(opts: dict, key: str) -> str:
    return _names(opts, key)[0]


def slices(seeds: int) -> list[Slice]:
    """Every committed result's slice, in a fixed order (the main job first)."""
    out = []
    folders = sorted(os.path.relpath(os.path.dirname(p), ROOT)
                     for p in glob.glob(os.path.join(ROOT, "results", "**", "config.json"), recursive=True))
    folders.sort(key=lambda f: f != MAIN_JOB)
    for folder in folders:
        cfg = os.path.join(folder, "config.json")
        opts, tool = _options(cfg), _tool(folder)
        common = ("--config", cfg, "--seeds", str(seeds), "--batch-size", str(seeds), "--quiet", "--no-figures",
                  "--out", "OUT")
        per_seed = os.path.join(folder, "per_seed.csv")
        if tool == "monte_carlo":
            out.append(Slice(folder, tool, f"seeds {opts.get('seed_start', 0)}..+{seeds}", common,
                             (Table(per_seed, "per_seed.csv", ("seed",)),), quick=folder == MAIN_JOB))
        elif tool == "robustness":
            errors = [float(e) for e in _names(opts, "errors")]
            err = max(e for e in errors if e <= ROBUSTNESS_ERROR or e == min(errors))
            names = _names(opts, "controllers")
            ctrl = "dob" if "dob" in names else names[0]
            point = ("--controllers", ctrl, "--groups", _first(opts, "groups"), "--errors", repr(err))
            out.append(Slice(folder, tool, f"{ctrl}, {_first(opts, 'groups')}, error {err:g}, "
                             f"{seeds} seeds", common + point,
                             (Table(per_seed, "per_seed.csv", ("controller", "group", "error", "seed")),)))
        elif tool == "estimation":
            levels = _names(opts, "sensing")
            level = next((x for x in levels if x != "perfect"), levels[0])
            if "perfect" in levels and level != "perfect":  # its empty filter columns make the table's floats
                level = f"perfect,{level}"
            point = ("--vehicles", _first(opts, "vehicles"), "--controllers", _first(opts, "controllers"),
                     "--sensing", level, "--check", str(min(int(opts.get("check", 0)), seeds)))  # within the slice
            out.append(Slice(folder, tool, f"{_first(opts, 'vehicles')}, {_first(opts, 'controllers')}, {level}, "
                             f"{seeds} seeds", common + point,
                             (Table(per_seed, "per_seed.csv", ("vehicle", "controller", "actuators", "sensing",
                                                               "seed")),)))
    for cfg in sorted(glob.glob(os.path.join(ROOT, "results", "**", "*_config.json"), recursive=True)):
        cfg = os.path.relpath(cfg, ROOT)
        folder, name = os.path.split(cfg)
        design = name[: -len("_config.json")]
        if design == "reproduce_paper":
            argv = ("--config", cfg, "--plants", "kinematic", "--bounds", "linear", "--percentile-seeds", "0",
                    "--quiet", "--no-figures", "--out", "OUT")
            keys = ("trajectory", "disturbance", "plant", "bounds")
            tables = tuple(Table(os.path.join(folder, t), t, keys) for t in ("table2.csv", "table3.csv"))
            out.append(Slice(cfg, "reproduce_paper", "kinematic plant, linear reading", argv,
                             tables + (Table(os.path.join(folder, "table_readings.csv"), "table_readings.csv",
                                             keys + ("window",)),)))
            continue
        base = (design, "--config", cfg, "--quiet", "--no-figures", "--out", "OUT")
        if design == "oat":
            with open(os.path.join(ROOT, cfg)) as fh:
                labels = list(json.load(fh).get("parameters", [OAT_GRAD_PARAM]))
            p = OAT_GRAD_PARAM if OAT_GRAD_PARAM in labels else labels[0]  # a design without X_dvx: its first
            out.append(Slice(cfg, "sensitivity", f"oat, {p}", base + ("--params", p),
                             (Table(os.path.join(folder, "oat.csv"), "oat.csv", ("parameter", "scale")),)))
        elif design == "grad":
            # jacfwd's tangents are batched: one coefficient's AD columns (and J, which scales the dlogJ columns)
            # are not the 22-coefficient run's to the bit; the finite differences are runs of their own
            out.append(Slice(cfg, "sensitivity", f"grad, {OAT_GRAD_PARAM}, finite differences",
                             base + ("--params", OAT_GRAD_PARAM),
                             (Table(os.path.join(folder, "gradients.csv"), "gradients.csv", ("parameter",),
                                    GRAD_FD_COLUMNS),)))
        elif design == "sobol":
            out.append(Slice(cfg, "sensitivity", "sobol, base sample 2", base + ("--n-base", "2"),
                             (Table(os.path.join(folder, "sobol_sample.csv"), "sobol_sample.csv", ()),)))
    runs = [os.path.join("results", "robustness", "real", r)  # as docs/robustness.md
            for r in ("bluerov2_heavy_attitude_first_ts0p43", "bluerov2_heavy_ts0p43_paper",
                      "falcon_dob_attitude_ts0p45", "bluerov2_heavy_attitude_first", "bluerov2_heavy_dob_attitude",
                      "bluerov2_heavy_stopfix", "falcon_dob_attitude_s100")]
    if os.path.isfile(os.path.join(ROOT, MARGIN)):
        out.insert(1, Slice(MARGIN, "margin_table", "from its runs", (*runs, "--out", "OUT/margin.csv"),
                            (Table(MARGIN, "margin.csv", ("*",)),), quick=True))
    return out


def _rows(path: str, keys: tuple[str, ...], columns: tuple[str, ...] | None = None):
    """(header line, {key: line}) of a CSV read as text; keys () or ("*",) number the rows. ``columns``: each
    line (and the header) cut to those columns' texts, in that order."""
    with open(path, newline="") as fh:
        lines = fh.read().splitlines()
    header, body = lines[0], lines[1:]
    names = next(csv.reader([header]))
    idx = [names.index(k) for k in keys if k != "*"]
    cut = None if columns is None else [names.index(c) for c in columns if c in names]
    if cut is not None:
        header = ",".join(names[j] for j in cut)
    rows = {}
    for i, line in enumerate(body):
        fields = next(csv.reader([line]))
        if cut is not None:
            line = ",".join(fields[j] for j in cut)
        rows[i if keys in ((), ("*",)) else tuple(fields[j] for j in idx)] = line
    return header, rows


def _differences(names: list[str], a: str, b: str) -> list[tuple[str, str, str, float]]:
    """(column, committed, new, relative difference; nan where not both numbers) where two rows differ."""
    out = []
    for n, x, y in zip(names, next(csv.reader([a])), next(csv.reader([b]))):
        if x != y:
            try:
                fx, fy = float(x), float(y)
                rel = 0.0 if fx == fy else abs(fx - fy) / max(abs(fx), abs(fy), 1e-300)
            except ValueError:
                rel = float("nan")
            out.append((n, x, y, rel))
    return out


def compare(committed: str, written: str, keys: tuple[str, ...], columns: tuple[str, ...] | None = None
            ) -> tuple[int, int, str]:
    """(rows compared, rows identical, detail): every row of ``written`` against the committed row of its key
    (``columns``: those columns of each)."""
    h0, ref = _rows(committed, keys, columns)
    h1, new = _rows(written, keys, columns)
    if h0 != h1:
        return 0, 0, "header differs"
    if not new:
        return 0, 0, "the slice wrote no rows"
    names = next(csv.reader([h0]))
    same, first, missing, worst = 0, None, 0, 0.0
    for k, line in new.items():
        if ref.get(k) == line:
            same += 1
        elif k not in ref:
            missing += 1
        else:
            d = _differences(names, ref[k], line)
            first = first or (k, d[0])
            worst = max([worst] + [r for *_, r in d if r == r])
    if same == len(new):
        return len(new), same, ""
    parts = []
    if first:
        k, (col, x, y, rel) = first
        parts.append(f"first at row {k}: {col} {x} against {y}" + (f" (relative {rel:.1e})" if rel == rel else ""))
        parts.append(f"largest relative difference {worst:.1e}")
    if missing:
        parts.append(f"{missing} rows not in the committed table")
    return len(new), same, "; ".join(parts)


def run_slice(s: Slice, work: str) -> dict:
    """Run one slice in its own process (its own JAX, devices and cache) and compare its tables."""
    out = os.path.join(work, s.result.replace(os.sep, "+"))
    os.makedirs(out, exist_ok=True)
    argv = [a.replace("OUT", out) if a.startswith("OUT") else a for a in s.argv]
    cmd = [sys.executable, "-m", f"auvjax_experiments.{s.tool}", *argv]
    t0 = time.time()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    row = dict(result=s.result, tool=s.tool, slice=s.describe, wall_s=round(time.time() - t0, 1))
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["(no message)"])[-1]
        return [dict(row, table="", rows_compared=0, rows_identical=0, outcome="failed",
                     detail=f"exit {r.returncode}: {last}")]
    rows = []
    for t in s.tables:
        n, same, detail = compare(os.path.join(ROOT, t.committed), os.path.join(out, t.written), t.keys, t.columns)
        rows.append(dict(row, table=t.committed, rows_compared=n, rows_identical=same,
                         outcome="reproduced" if n and same == n else "differs", detail=detail))
    return rows


def build_parser():
    p = cli.script_parser(__doc__, config=False)
    p.add_argument("--quick", action="store_true", help="only the cheap slices (the margin table, the main job)")
    p.add_argument("--seeds", type=int, default=2, help="seeds per slice of a seeded run; default: %(default)s")
    p.add_argument("--only", default=None, metavar="TEXT[,TEXT...]",
                   help="only the results whose path contains one of the TEXTs")
    p.add_argument("--list", action="store_true", help="print the slices and exit")
    p.add_argument("--out", default=None, help="write the report as CSV here")
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        cli.int_range("--seeds", args.seeds, 1, 64)
        if args.out is not None:
            cli.writable_folder(os.path.dirname(os.path.abspath(args.out)), "--out")
    only = None if args.only is None else [t for t in args.only.split(",") if t]
    todo = [s for s in slices(args.seeds)
            if (s.quick or not args.quick) and (only is None or any(t in s.result for t in only))]
    if not todo:
        parser.error("no committed result matches" + (f" --only {args.only!r}" if args.only else ""))
    if args.list:
        for s in todo:
            print(f"{s.result}  [{s.tool}] {s.describe}")
        return 0
    report = []
    with tempfile.TemporaryDirectory(prefix="auvjax-verify-") as work:
        for i, s in enumerate(todo, 1):
            rows = run_slice(s, work)
            report += rows
            for r in rows:
                print(f"[{i}/{len(todo)}] {r['outcome']:10s} {r['result']}  ({r['slice']}; "
                      f"{r['rows_identical']}/{r['rows_compared']} rows{'; ' + r['table'] if len(rows) > 1 else ''}"
                      f"{'; ' + r['detail'] if r['detail'] else ''}; {r['wall_s']:.0f} s)", flush=True)
    if not args.quick:
        for name in NOT_RE_RUN:
            if os.path.exists(os.path.join(ROOT, name)):
                report.append(dict(result=name, tool="", slice="", table="", rows_compared=0, rows_identical=0,
                                   outcome="not re-run", detail="timings", wall_s=0.0))
    if args.out:
        import pandas as pd

        from auvjax import io

        io.write_csv(pd.DataFrame(report, columns=REPORT_COLUMNS), args.out)
    bad = [r for r in report if r["outcome"] in ("differs", "failed")]
    print(f"{len(report) - len(bad)} of {len(report)} reproduced or not re-run; {len(bad)} not reproduced")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
