"""Margin studies side by side: one table of several robustness.py runs, with the hardware each ran on.

Reads each RUN folder's margin.csv, qp_check.csv and config.json (written by experiments/robustness.py)
and writes one CSV with the columns vehicle, time_scale, actuators, sensing, controller, group, error,
n_seeds, lost_fraction, lost_ci95_low, lost_ci95_high, cte_mean_median_m, n_qps_checked, n_qps_over_1e-6:
the vehicle, the path's time scale (``cli.time_scale``: "feasible" resolved, 1 for a run without one), --actuators
and --sensors (with --filter-angular-noise where it is not 1) of each run from its config.json, the counts of
QPs checked against ProxSuite (the MPC's and, with thrusters, the allocation's) and of those more than 1e-6 away.
Held errors (--held) are part of a run's identity: runs with different held errors are refused.

    python experiments/margin_table.py results/robustness/real/bluerov2_heavy results/robustness/real/falcon \
        --out results/robustness/real/margin.csv
"""

from __future__ import annotations

import json
import os
import sys
import types

from auvjax import cli

COLUMNS = ("vehicle", "time_scale", "actuators", "sensing", "controller", "group", "error", "n_seeds", "lost_fraction",
           "lost_ci95_low", "lost_ci95_high", "cte_mean_median_m", "n_qps_checked", "n_qps_over_1e-6")
TOLERANCE = 1e-6  # the column n_qps_over_1e-6 counts against this; a run checked at another is refused


def build_parser():
    p = cli.script_parser(__doc__, config=False)
    p.add_argument("runs", nargs="+", metavar="RUN", help="output folders of experiments/robustness.py")
    p.add_argument("--out", required=True, help="the CSV to write (parent folders are made)")
    p.add_argument("--figure", metavar="PNG",
                   help="also draw the lost fractions there, one panel per vehicle (parent folders are made)")
    return p


def read_run(path: str):
    """(config, margin, qp_check) of one finished robustness.py run; UsageError naming what is wrong."""
    import pandas as pd

    files = {n: os.path.join(path, n) for n in ("config.json", "margin.csv", "qp_check.csv")}
    missing = [n for n, f in files.items() if not os.path.isfile(f)]
    if missing:
        raise cli.UsageError(f"RUN {path}: no {missing[0]} (not a finished robustness.py run)")
    try:
        with open(files["config.json"]) as fh:
            config = json.load(fh)
        absent = [k for k in ("vehicle", "actuators", "sensors") if k not in config["options"]]
        margin, checks = pd.read_csv(files["margin.csv"]), pd.read_csv(files["qp_check.csv"])
    except (OSError, ValueError, KeyError, TypeError, pd.errors.ParserError) as e:
        raise cli.UsageError(f"RUN {path}: unreadable ({type(e).__name__}: {e})") from None
    if absent:
        raise cli.UsageError(f"RUN {path}: unreadable (config.json options lack {', '.join(absent)})")
    if len(checks) and not (checks.tolerance == TOLERANCE).all():
        raise cli.UsageError(f"RUN {path}: QPs checked at tolerance {checks.tolerance.iloc[0]:g}, not {TOLERANCE:g}")
    return config, margin, checks


def table(runs):
    """The combined table from ``read_run``'s triples, in the order given."""
    import pandas as pd

    parts = []
    for config, margin, checks in runs:
        opts = config["options"]
        key = ["controller", "group", "error"]
        if len(checks):
            m = margin.merge(checks[key + ["n_qps", "n_over_tolerance"]], on=key, how="left", validate="1:1")
        else:
            m = margin.assign(n_qps=0, n_over_tolerance=0)
        m = m.fillna({"n_qps": 0, "n_over_tolerance": 0})
        sensing = ", ".join([opts["sensors"], *cli.filter_tags(opts)])  # the filter's tuning is part of it
        actuators = ", ".join([opts["actuators"], *cli.thruster_tags(opts)])
        time_scale = cli.time_scale(types.SimpleNamespace(**opts))  # "feasible" resolved; 1 where a run has none
        parts.append(m.assign(vehicle=opts["vehicle"], time_scale=time_scale, actuators=actuators, sensing=sensing,
                              n_qps_checked=m.n_qps.astype(int), **{"n_qps_over_1e-6": m.n_over_tolerance.astype(int)}))
    return pd.concat(parts, ignore_index=True)[list(COLUMNS)]


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        if args.figure and os.path.splitext(args.figure)[1].lower() not in (".png", ".pdf", ".svg"):
            raise cli.UsageError(f"--figure must end in .png, .pdf or .svg, got {args.figure!r}")
        runs = [read_run(r) for r in args.runs]
        held = {json.dumps(c.get("held", {}), sort_keys=True) for c, _, _ in runs}
        if len(held) > 1:
            raise cli.UsageError(f"RUN: the runs hold different errors (--held): {sorted(held)}")
    from auvjax import io

    t = table(runs)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    io.write_csv(t, args.out)
    if args.figure:
        from auvjax import plots

        os.makedirs(os.path.dirname(os.path.abspath(args.figure)), exist_ok=True)
        plots.margin_runs(t, args.figure)
    print(t.to_string(index=False))
    print(f"\n{len(t)} rows from {len(runs)} runs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
