"""Sensing study: tracking and estimator consistency per vehicle, controller, actuators and sensor noise level.

Each point runs --seeds closed loops on the nominal model (raster, random disturbance, dynamic plant): the
controller sees the true state (sensing perfect) or the EKF's estimate of the shipped sensors (default), their
noise doubled (default_x2) or quadrupled (default_x4), or a [sensors] file PATH.toml. --actuators ideal gives
the exact wrench on the paper's path; thrusters puts the vehicle's [thrusters] table in the loop (allocation
--allocation) on the path slowed by --time-scale (default: each vehicle's feasible one). Outputs in --out:
consistency.csv (one row per point: lost fraction, median per-seed mean cross-track error, median estimation
RMSE of position and velocity, mean NEES, its degrees of freedom and the fraction of steps inside the per-step
95 % chi-square bounds; perfect rows leave the estimation columns empty), per_seed.csv, config.json and
consistency.png.

    python experiments/estimation.py                                   # the full design: 48 points x 100 seeds
    python experiments/estimation.py --actuators ideal --seeds 16      # ideal actuators only
    python experiments/estimation.py --vehicles falcon --controllers dob --sensing perfect,default --seeds 2 --steps 40
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

from auvjax import cli  # (plain Python: validation runs before JAX is imported)

TOOL = "estimation"
OUTPUTS = ("consistency.csv", "per_seed.csv", "config.json", "consistency.png")


def build_parser():
    p = cli.script_parser(__doc__, prog="estimation.py", defaults=True)
    cli.add_study_options(p, ("seeds", "base_seed"), seeds=100, seeds_help="seeds per point")
    p.add_argument("--vehicles", default="falcon,bluerov2_heavy", help="comma-separated vehicle files or names")
    p.add_argument("--controllers", default="paper,innerloop,dob",
                   help=f"comma-separated, from {', '.join(cli.CONTROLLERS)}")
    p.add_argument("--sensing", default="perfect,default,default_x2,default_x4",
                   help=f"comma-separated, from {', '.join(cli.SENSOR_NAMES)} or [sensors] files PATH.toml")
    p.add_argument("--actuators", default="ideal,thrusters", help="comma-separated, from ideal, thrusters")
    p.add_argument("--allocation", default="qp", help="thrusters: qp (the allocation QP) or pinv (pseudoinverse "
                                                      "and clip)")
    p.add_argument("--time-scale", default="feasible", help="thrusters: speed factor on the trajectory (0 < S <= 4), "
                                                            "or feasible (each vehicle's); ideal runs the paper's path")
    cli.add_study_options(p, ("trajectory", "disturbance", "loss_threshold", "qp_iters", "steps"))
    p.add_argument("--water-noise", default="default",
                   help="the filter's water-velocity process noise: default (estimator.ProcessNoise, a slow "
                        "current), matched (a random walk of sigma^2 / T, matched to the random disturbance's "
                        "redraw every period) or redraw (the water redrawn at each sampling instant, mean 0 and "
                        "std sigma, as the random disturbance (61) alone draws it)")
    cli.add_study_options(p, ("filter_bias",), filter_bias_help="yes: the EKF with six more states, the body "
                          "acceleration the nominal model misses (a random walk per axis); no: the 18-state filter")
    p.add_argument("--batch-size", type=int, default=64, help="seeds per compiled vmapped batch")
    p.add_argument("--check", type=int, default=0, help="seeds per point whose MPC (and allocation) QPs ProxSuite "
                                                        "checks")
    cli.add_out_options(p, default=os.path.join("results", "estimation"))
    p.add_argument("--no-figures", action="store_true", help="skip the figure")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def validate(a):
    cli.check_study_options(argparse.Namespace(seeds=a.seeds, base_seed=a.base_seed, trajectory=a.trajectory,
                                               disturbance=a.disturbance, loss_threshold=a.loss_threshold,
                                               qp_iters=a.qp_iters, steps=a.steps))
    cli.int_range("--batch-size", a.batch_size, 1, cli.MAX_BATCH)
    cli.int_range("--check", a.check, 0, a.seeds)
    vehicles = [cli.vehicle(v, "--vehicles") for v in cli.name_list("--vehicles", a.vehicles)]
    controllers = cli.name_list("--controllers", a.controllers, cli.CONTROLLERS)
    levels = cli.name_list("--sensing", a.sensing)
    acts = cli.name_list("--actuators", a.actuators, cli.ACTUATORS)
    cli.choice("--allocation", a.allocation, cli.ALLOCATIONS)
    cli.water_model("--water-noise", a.water_noise, a.disturbance)
    cli.choice("--filter-bias", a.filter_bias, ("no", "yes"))
    for v in vehicles:  # each vehicle's [thrusters] table and each sensing level, through the shared checks
        for act in acts:
            for s in levels:
                try:
                    cli.hardware(vehicle_args(a, v, act, s))
                except cli.UsageError as e:  # the shared check names --sensors; this script's option is --sensing
                    raise cli.UsageError(str(e).replace("--sensors", "--sensing", 1)) from None
    return vehicles, controllers, acts, levels


def vehicle_args(a, v, act, sensing="perfect"):
    """The shared options of one vehicle and actuators (``cli.study_config``): ideal on the paper's path."""
    return argparse.Namespace(**{**vars(a), "vehicle": v, "plant": "dynamic", "controller": "paper",
                                 "actuators": act, "thruster_fault": "none", "fault_mode": "zero",
                                 "fault_aware": "no", "dtype": "float64", "sensors": sensing,
                                 "time_scale": a.time_scale if act == "thrusters" else "1"})


def base_configs(a, vehicles, acts):
    """{(vehicle, actuators): MCConfig with perfect sensing}, {(vehicle, actuators): time scale}."""
    from auvjax import montecarlo

    cfgs, scales = {}, {}
    for v in vehicles:
        for act in acts:
            va = vehicle_args(a, v, act)
            sim, vehicle = cli.study_config(va)
            cfgs[v, act] = montecarlo.MCConfig(sim=sim, vector_width=cli.vector_width(0),
                                               loss_threshold_m=a.loss_threshold, vehicle=vehicle,
                                               loss_after_s=cli.loss_after_s(va))
            scales[v, act] = cli.time_scale(va)
    return cfgs, scales


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        vehicles, controllers, acts, levels = validate(args)
        options = cli.options(args)
        out_state = cli.check_out(args.out, TOOL, options, cli.defaults(parser), overwrite=args.overwrite)
        commit = cli.git_commit()
        cli.compilation_cache()
        import jax

        jax.config.update("jax_enable_x64", True)
        from auvjax import disturbances, estimator, sensingstudy, studyconfig

        cfgs, scales = base_configs(args, vehicles, acts)
        dist = disturbances.parse(args.disturbance)
        est_noise = None
        if args.water_noise != "default" or args.filter_bias != "no":
            est_noise = studyconfig.filter_noise(water=args.water_noise, bias=args.filter_bias,
                                                 disturbance=args.disturbance, T=cfgs[vehicles[0], acts[0]].sim.mpc.T)
        pts = sensingstudy.points(vehicles, controllers, acts, levels)
        for pt in pts:  # every point's closed loop is built (and refused) before anything is written
            try:
                sensingstudy.configure(cfgs[pt.vehicle, pt.actuators], pt, est_noise)
            except ValueError as e:
                raise cli.UsageError(f"--sensing {pt.sensing} with --actuators {pt.actuators}: {e}") from None
    import pandas as pd

    from auvjax import io, runstore, sensing, sensors

    runstore.RunStore.open(args.out, TOOL, options, outputs=OUTPUTS if out_state.replace else ())
    key = jax.random.key(args.base_seed)
    rows, seeds, checks, firsts, t0 = [], [], [], [], time.time()
    for i, pt in enumerate(pts):
        tp = time.time()
        row, per_seed, chk, first = sensingstudy.run_point(cfgs[pt.vehicle, pt.actuators], pt, dist, key,
                                                           args.seeds, args.batch_size, args.check, est_noise)
        row["vehicle"] = per_seed["vehicle"] = cli.tag(pt.vehicle)
        row["sensing"] = per_seed["sensing"] = cli.tag(pt.sensing)
        rows.append(row)
        seeds.append(per_seed)
        checks.append(chk)
        jax.clear_caches()  # each point is its own program: keep one in memory, not all (the disk cache stays)
        firsts.append(dict(vehicle=row["vehicle"], controller=pt.controller, actuators=pt.actuators,
                           sensing=row["sensing"], first_batch_s=first, point_s=time.time() - tp))
        if not args.quiet:
            nees = "" if math.isnan(row["nees_mean"]) else (f", NEES {row['nees_mean']:.1f} (dim {row['state_dim']}), "
                                                             f"{row['nees_in_bounds_fraction']:.2f} of steps in bounds")
            print(f"[{i + 1}/{len(pts)}] {row['vehicle']} {pt.controller} {pt.actuators} {row['sensing']}: "
                  f"lost {row['lost_fraction']:.2f}, cte {row['cte_mean_median_m']:.3f} m{nees} "
                  f"({time.time() - tp:.0f} s; {time.time() - t0:.0f} s in all)", flush=True)
    consistency = sensingstudy.table(rows)
    io.write_csv(consistency, os.path.join(args.out, "consistency.csv"))
    io.write_csv(pd.concat(seeds, ignore_index=True), os.path.join(args.out, "per_seed.csv"))
    config = dict(options=options, **cli.provenance(commit), wall_s=time.time() - t0, n_points=len(pts),
                  points_s=firsts,
                  time_scale={f"{cli.tag(v)} {a}": scales[v, a] for v, a in scales},
                  nees_bounds_per_step=dict(state_dim=sensing.NEES_DIM, level=0.95,
                                            bounds=list(sensing.estimator.nees_bounds(sensing.NEES_DIM))),
                  sensors={cli.tag(s): dataclasses.asdict(sensors.load_sensors(s)) for s in levels},
                  process_noise=(est_noise or estimator.ProcessNoise())._asdict(),
                  qp_check=dict(n_mpc_qps=sum(c["n_qps_checked"] for c in checks),
                                mpc_over_1e6=sum(c["n_over_tolerance"] for c in checks),
                                n_alloc_qps=sum(c.get("allocation", {}).get("n_qps_checked", 0) for c in checks),
                                alloc_over_1e6=sum(c.get("allocation", {}).get("n_over_tolerance", 0)
                                                   for c in checks)))
    io.write_json(config, os.path.join(args.out, "config.json"))
    if not args.no_figures:
        from auvjax import plots

        plots.sensing_consistency(sensingstudy.with_intervals(consistency), os.path.join(args.out, "consistency.png"))
    print(consistency.to_string(index=False))
    print(f"outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
