"""Reproduce Tables 2 and 3 and Figs 2-9 of the paper with auvjax, and place its runs in our distributions.

Runs the raster (eq. 64) and sinusoid (eq. 65) trajectories under no disturbance and the
random (61), current (62) and wave (63) disturbances, on the kinematic and the dynamic plant,
for each reading of the velocity bounds in --bounds (the first is the default reading: the
figures and the percentiles use it). Writes, in --out:
  table2.csv, table3.csv   cross-track error after 5 s (t > 5 s), ours beside the paper's, a
                           column ``bounds`` naming the reading (``printed``: as printed);
  table_readings.csv       every row under both windows (t >= 5 s and t > 5 s), with the time of
                           each maximum: the evidence for the window (docs/reproduction.md);
  qp_check.csv             every QP of every run solved again by ProxSuite (float64 runs; and the
                           raster runs of the first reading in float32);
  paper_percentiles.csv    where the paper's random-disturbance max, min and mean fall within our
                           per-seed distribution over --percentile-seeds seeds (kinematic plant);
  figures/                 Figs 2-9 (first reading) and paper_percentiles.png;
  reproduce_paper_config.json  options, commit, versions, device, machine, wall time.

    python experiments/reproduce_paper.py
    python experiments/reproduce_paper.py --bounds printed --percentile-seeds 0 --check none
"""

from __future__ import annotations

import concurrent.futures
import os
import sys
import time

from auvjax import cli, params, reproduction  # plain Python: options are checked before JAX is imported

TOOL = "reproduce_paper"
PLANTS = ("kinematic", "dynamic")
READINGS = tuple(reproduction.READINGS)  # the best fit first
TABLES = dict(zip(reproduction.TRAJECTORIES, ("table2.csv", "table3.csv")))
CONFIG = "reproduce_paper_config.json"


def parse_args(argv=None):
    """Options, all checked before any work or file (one line on stderr, exit 2)."""
    p = cli.script_parser(__doc__, derived=("readings",))
    p.add_argument("--seed", type=int, default=0, help="seed of the random disturbance realisation of the tables")
    p.add_argument("--bounds", default=",".join(READINGS),
                   help="comma-separated readings of the velocity bounds: linear (the three linear-velocity "
                        "bounds lifted), printed (Section 4 as printed), all (all six lifted); default: %(default)s")
    p.add_argument("--percentile-seeds", type=int, default=1000,
                   help="seeds of the per-seed distributions the paper's random rows are placed in (0: skip); "
                        "default: %(default)s")
    p.add_argument("--check", choices=("all", "none"), default="all",
                   help="solve every QP again with ProxSuite and report the largest difference; default: all")
    cli.add_study_options(p, ("steps",),
                          steps_help="limit each run to this many steps (smoke test; tables then differ)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--plants", default=",".join(PLANTS),
                   help="comma-separated plants to run (kinematic, dynamic); the tables hold their rows only")
    cli.add_study_options(p, ("controller", "vehicle"),
                          controller_help="paper (the published method; the tables compare it), innerloop, attitude "
                                          "or dob")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_out_options(p, default="results")
    args = p.parse_args(argv)
    with cli.usage_errors(p):
        cli.int_range("--seed", args.seed, 0, 2**63 - 1)
        args.readings = cli.name_list("--bounds", args.bounds, READINGS)
        cli.int_range("--percentile-seeds", args.percentile_seeds, 0, cli.MAX_SEEDS)
        cli.check_study_options(args)
        args.plants = cli.name_list("--plants", args.plants, PLANTS)
        args.run_options = cli.options(args)
        args.out_state = cli.check_out(args.out, TOOL, args.run_options, cli.defaults(p), overwrite=args.overwrite)
    return args


def main(argv=None):
    args = parse_args(argv)
    cli.compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    import pandas as pd
    from tqdm import tqdm

    from auvjax import io, plots, runstore

    outputs = [*TABLES.values(), "table_readings.csv", "qp_check.csv", "paper_percentiles.csv", CONFIG]
    commit = cli.git_commit()  # the code this run starts with
    runstore.RunStore.open(args.out, TOOL, args.run_options, outputs=outputs if args.out_state.replace else ())
    t_start = time.time()

    def figures(cfg, traces, traj, plant, reading):
        if not args.no_figures and reading == args.readings[0]:
            plots.paper_figures(cfg, traces, f"{traj}_{plant}", f"{traj}, {plant} plant",
                                os.path.join(args.out, "figures"))

    rows, readings, checks = reproduction.run_tables(
        args.readings, args.plants, args.seed, args.steps, args.controller, args.vehicle, args.check == "all",
        on_traces=figures, progress=lambda jobs: tqdm(jobs, desc="table runs", unit="batch", disable=args.quiet))
    tables = pd.DataFrame(rows)
    for traj, fname in TABLES.items():
        io.write_csv(tables[tables.trajectory == traj], os.path.join(args.out, fname))
    io.write_csv(pd.DataFrame(readings), os.path.join(args.out, "table_readings.csv"))
    if checks:
        io.write_csv(pd.DataFrame(checks), os.path.join(args.out, "qp_check.csv"))
    pct = None
    if args.percentile_seeds:
        with concurrent.futures.ThreadPoolExecutor(max_workers=reproduction.WORKERS) as pool:  # one per trajectory
            per_seed = dict(zip(TABLES, pool.map(
                lambda traj: reproduction.per_seed_random(traj, args.readings[0], args.percentile_seeds, args.steps,
                                                          args.controller, quiet=args.quiet, vehicle=args.vehicle),
                TABLES)))
        pct = reproduction.percentile_table(per_seed, args.percentile_seeds)
        io.write_csv(pct, os.path.join(args.out, "paper_percentiles.csv"))
        if not args.no_figures:
            plots.paper_percentiles(per_seed, os.path.join(args.out, "figures", "paper_percentiles.png"))
    io.write_json(dict(options=args.run_options, wall_s=time.time() - t_start, window="t > 5 s",
                       readings={r: list(reproduction.READINGS[r]) for r in args.readings},
                       vehicle=params.load_vehicle(args.vehicle)._asdict(), **cli.provenance(commit)),
                  os.path.join(args.out, CONFIG))
    report(args, tables, checks, pct, time.time() - t_start)
    return 0


def report(args, tables, checks, pct, wall):
    import pandas as pd

    pd.set_option("display.width", 160)
    for traj in TABLES:
        print(f"\n{traj} ({TABLES[traj]}):")
        print(tables[tables.trajectory == traj].drop(columns="trajectory").round(4).to_string(index=False))
    if checks:
        c = pd.DataFrame(checks)
        print("\nProxSuite check of every QP:")
        print(c.groupby("dtype")[["n_qps", "max_err", "n_over_tol"]].agg(
            {"n_qps": "sum", "max_err": "max", "n_over_tol": "sum"}).to_string())
    if pct is not None:
        print(f"\nthe paper's random rows within {args.percentile_seeds} seeds (kinematic plant, bounds "
              f"{args.readings[0]}):")
        print(pct.round(4).to_string(index=False))
    print(f"\nwall time {wall:.1f} s; outputs in {args.out}/")


if __name__ == "__main__":
    sys.exit(main())
