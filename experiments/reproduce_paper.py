"""Reproduce Tables 2 and 3 and Figs 2-9 of the paper with auvjax.

Runs the raster (eq. 64) and sinusoid (eq. 65) trajectories under no disturbance and the
random (61), current (62) and wave (63) disturbances, on the kinematic and the dynamic
plant, writes results/table2.csv and results/table3.csv (cross-track error after 5 s,
ours beside the paper's), figures under results/figures/, and results/qp_check.csv: every
QP of every run solved again by ProxSuite (float64 runs; and the raster runs in float32).

    python experiments/reproduce_paper.py            # about a minute on 2 cores
    python experiments/reproduce_paper.py --help
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from auvjax import cli  # noqa: E402  (plain Python: options are checked before JAX is imported)

TOOL = "reproduce_paper"
DISTURBANCES = ("none", "random", "current", "wave")
PLANTS = ("kinematic", "dynamic")
# Tables 2 and 3 of the paper: (max, min, mean) in m after 5 s.
PAPER = {
    "raster": {"none": (0.6613, 0.0000, 0.0137), "random": (1.4399, 0.0172, 0.3235),
               "current": (1.5343, 0.1425, 0.2597), "wave": (1.1683, 0.0183, 0.3087)},
    "sinusoid": {"none": (0.3174, 0.0000, 0.0066), "random": (1.0083, 0.0557, 0.3331),
                 "current": (0.5782, 0.2184, 0.2414), "wave": (1.1629, 0.0286, 0.2804)},
}
TABLES = {"raster": "table2.csv", "sinusoid": "table3.csv"}
CHECK_TOL = {"float64": 1e-6, "float32": 1e-4}


def parse_args(argv=None):
    """Options, all checked before any work or file (one line on stderr, exit 2)."""
    p = cli.ArgumentParser(description=__doc__.split("\n\n")[0],
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seed", type=int, default=0, help="seed of the random disturbance realisation")
    p.add_argument("--check", choices=("all", "none"), default="all",
                   help="solve every QP again with ProxSuite and report the largest difference")
    p.add_argument("--steps", type=int, default=None,
                   help="limit each run to this many steps (smoke test; tables then differ)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--plants", default=",".join(PLANTS),
                   help="comma-separated plants to run (kinematic, dynamic); the tables hold their rows only")
    p.add_argument("--velocity-limit", type=float, default=2.0,
                   help="bound on |vx|, |vy|, |vz| in the state constraints (31), m/s (the paper: 2)")
    p.add_argument("--controller", default="paper",
                   help="paper (the published method; the tables compare it), innerloop or attitude "
                        "(README, 'Robustness to model error')")
    cli.add_out_options(p, default="results")
    args = p.parse_args(argv)
    with cli.usage_errors(p):
        cli.int_range("--seed", args.seed, 0, 2**63 - 1)
        cli.number("--velocity-limit", args.velocity_limit, lo=0.0, lo_open=True)
        cli.choice("--controller", args.controller, ("paper", "innerloop", "attitude"))
        args.plants = cli.name_list("--plants", args.plants, PLANTS)
        if args.steps is not None and not 11 <= args.steps <= cli.MAX_STEPS:
            raise cli.UsageError(f"--steps must be an integer from 11 (statistics start at 5 s = step 10) "
                                 f"to {cli.MAX_STEPS}, got {args.steps}")
        args.run_options = cli.options(args)
        args.out_state = cli.check_out(args.out, TOOL, args.run_options, cli.defaults(p), overwrite=args.overwrite)
    return args


def mpc_config(velocity_limit):
    from auvjax.params import PAPER_MPC

    X_max, X_min = list(PAPER_MPC.X_max), list(PAPER_MPC.X_min)
    for i in (6, 7, 8):
        X_max[i], X_min[i] = velocity_limit, -velocity_limit
    return dataclasses.replace(PAPER_MPC, X_max=tuple(X_max), X_min=tuple(X_min))


def run_batch(traj_name, plant, dtype, seed, steps, velocity_limit, controller="paper"):
    """The four disturbances of one (trajectory, plant) in one vmapped call."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import closedloop, disturbances, trajectories
    from auvjax.params import FALCON

    cfg = closedloop.SimConfig(mpc=mpc_config(velocity_limit), trajectory=trajectories.get(traj_name),
                               plant=plant, dtype=dtype, n_steps=steps, controller=controller)
    dists = [disturbances.parse(d) for d in DISTURBANCES]
    stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *dists)
    key = jax.random.key(seed)
    sim = jax.vmap(lambda d: closedloop.simulate(cfg, FALCON, FALCON, d, key))
    return cfg, jax.tree.map(np.asarray, sim(stacked))


def main(argv=None):
    args = parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import pandas as pd
    from tqdm import tqdm

    from auvjax import check, closedloop, io, metrics, plots, runstore

    replaced = [*TABLES.values(), "qp_check.csv"] if args.out_state.replace else ()
    runstore.RunStore.open(args.out, TOOL, args.run_options, outputs=replaced)
    t_start = time.time()
    jobs = [(t, p, "float64") for t in TABLES for p in args.plants]
    if args.check == "all":
        jobs += [("raster", p, "float32") for p in args.plants]
    rows, checks = {t: [] for t in TABLES}, []
    fig_dir = os.path.join(args.out, "figures")
    for traj_name, plant, dtype in tqdm(jobs, desc="runs", unit="batch"):
        cfg, tr = run_batch(traj_name, plant, dtype, args.seed, args.steps, args.velocity_limit, args.controller)
        traces = {d: jax.tree.map(lambda a, i=i: a[i], tr) for i, d in enumerate(DISTURBANCES)}
        if dtype == "float64":
            for d, t in traces.items():
                st = metrics.stats(jnp.asarray(t.cte), jnp.asarray(t.t))
                pm = PAPER[traj_name][d]
                rows[traj_name].append(dict(
                    trajectory=traj_name, disturbance=d, plant=plant, max_m=float(st.max),
                    min_m=float(st.min), mean_m=float(st.mean), paper_max_m=pm[0], paper_min_m=pm[1],
                    paper_mean_m=pm[2]))
            if not args.no_figures:
                runs = {d: t._asdict() for d, t in traces.items()}
                ref = np.asarray(jax.vmap(cfg.trajectory)(jnp.asarray(traces["none"].t)))
                tag = f"{traj_name}_{plant}"
                title = f"{traj_name}, {plant} plant"
                plots.paths_3d(runs, ref, title, os.path.join(fig_dir, f"{tag}_3d.png"))
                plots.per_axis(runs, title, os.path.join(fig_dir, f"{tag}_axes.png"))
                plots.cross_track(runs, title, os.path.join(fig_dir, f"{tag}_cte.png"))
                plots.forces(runs, title, os.path.join(fig_dir, f"{tag}_tau.png"))
        if args.check == "all":
            for d, t in traces.items():
                q = closedloop.qp_data(cfg, closedloop.Trace(*map(jnp.asarray, t)))
                res = check.check_many(q, t.qp_x, t.qp_relaxed, penalty=cfg.qp.penalty)
                e = res["err_inf"]
                checks.append(dict(
                    trajectory=traj_name, disturbance=d, plant=plant, dtype=dtype, n_qps=e.size,
                    max_err=e.max(), p99_err=np.quantile(e, 0.99), tol=CHECK_TOL[dtype],
                    n_over_tol=int((e > CHECK_TOL[dtype]).sum()), n_polished=int(t.qp_polished.sum()),
                    n_relaxed=int(t.qp_relaxed.sum()), n_converged=int(t.qp_converged.sum()),
                    ref_not_solved=sum(s != "PROXQP_SOLVED" for s in res["ref_status"])))
    for traj_name, fname in TABLES.items():
        io.write_csv(pd.DataFrame(rows[traj_name]), os.path.join(args.out, fname))
    if checks:
        io.write_csv(pd.DataFrame(checks), os.path.join(args.out, "qp_check.csv"))
    wall = time.time() - t_start
    pd.set_option("display.width", 160)
    for traj_name in TABLES:
        print(f"\n{traj_name} ({TABLES[traj_name]}):")
        print(pd.DataFrame(rows[traj_name]).round(4).to_string(index=False))
    if checks:
        c = pd.DataFrame(checks)
        print("\nProxSuite check of every QP:")
        print(c.groupby("dtype")[["n_qps", "max_err", "n_over_tol"]].agg(
            {"n_qps": "sum", "max_err": "max", "n_over_tol": "sum"}).to_string())
    print(f"\nwall time {wall:.1f} s; outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
