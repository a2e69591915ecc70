"""Thruster-fault study: seeds lost per vehicle, controller, allocation, fault awareness, failed thruster
and hydrodynamic-model error, with each vehicle's real thrusters at its feasible time scale.

Each point runs --seeds closed loops (raster, random disturbance, dynamic plant, --actuators thrusters):
the failed thruster (or none) gives nothing from a time drawn per seed; the allocation (qp: the
allocation QP, or pinv: pseudoinverse and clip) learns of it 1 s later (--aware yes) or never (no);
the plant's hydrodynamic coefficients (added mass, damping) are off by +-error, its mass and buoyancy
by +-2 %. --feasible-only prints each vehicle's top speed per axis and its feasible time scale for the
trajectory, and writes nothing.

    python experiments/thrusters.py --vehicles bluerov2_heavy --controllers dob --seeds 100
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from auvjax import cli  # plain Python: validation runs before JAX is imported

TOOL = "thrusters"
OUTPUTS = ("fault_margin.csv", "per_seed.csv", "config.json", "fault_margin.png")


def build_parser():
    p = cli.script_parser(__doc__, prog="thrusters.py", defaults=True)
    cli.add_study_options(p, ("seeds", "base_seed"), seeds=100, seeds_help="seeds per point")
    p.add_argument("--vehicles", default="bluerov2_heavy,falcon", help="comma-separated vehicle files or names")
    p.add_argument("--controllers", default="paper,dob", help=f"comma-separated, from {', '.join(cli.CONTROLLERS)}")
    p.add_argument("--allocations", default="qp,pinv", help="comma-separated, from qp, pinv")
    p.add_argument("--aware", default="no,yes", help="fault awareness of the allocation: comma-separated no, yes")
    p.add_argument("--failed", default="each", help="each (none, then every thruster in turn) or none")
    p.add_argument("--errors", default="0,0.1,0.2,0.3", help="hydrodynamic-coefficient error sizes, each in [0, 1)")
    cli.add_study_options(p, ("trajectory", "disturbance", "loss_threshold", "qp_iters", "steps"))
    p.add_argument("--time-scale", default="feasible", help="speed factor on the trajectory, or feasible (each "
                                                            "vehicle's)")
    p.add_argument("--batch-size", type=int, default=64, help="seeds per compiled vmapped batch")
    p.add_argument("--check", type=int, default=1, help="seeds per point whose MPC and allocation QPs ProxSuite checks")
    p.add_argument("--feasible-only", action="store_true", help="print top speeds and feasible time scales, and exit")
    cli.add_out_options(p, default=os.path.join("results", "thrusters"))
    p.add_argument("--no-figures", action="store_true", help="skip the figure")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def validate(a):
    cli.int_range("--seeds", a.seeds, 1, cli.MAX_SEEDS)
    cli.int_range("--batch-size", a.batch_size, 1, cli.MAX_BATCH)
    cli.int_range("--check", a.check, 0, a.seeds)
    vehicles = [cli.vehicle(v) for v in cli.name_list("--vehicles", a.vehicles)]
    controllers = cli.name_list("--controllers", a.controllers, cli.CONTROLLERS)
    allocations = cli.name_list("--allocations", a.allocations, cli.ALLOCATIONS)
    aware = [x == "yes" for x in cli.name_list("--aware", a.aware, ("no", "yes"))]
    cli.choice("--failed", a.failed, ("each", "none"))
    errors = [cli.number("--errors", e, lo=0.0, hi=0.99) for e in _floats(a.errors)]
    for v in vehicles:  # each vehicle's [thrusters] table, through the shared hardware check
        ns = argparse.Namespace(**{**vars(a), "vehicle": v, "plant": "dynamic", "actuators": "thrusters",
                                   "allocation": allocations[0], "thruster_fault": "none", "fault_mode": "zero",
                                   "fault_aware": "no"})
        cli.check_study_options(argparse.Namespace(trajectory=a.trajectory, disturbance=a.disturbance,
                                                   loss_threshold=a.loss_threshold, qp_iters=a.qp_iters,
                                                   steps=a.steps, vehicle=v))
        cli.hardware(ns)
    return vehicles, controllers, allocations, aware, errors


def _floats(text: str):
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise cli.UsageError(f"--errors must be comma-separated numbers, got {text!r}") from None


def vehicle_args(a, v):
    return argparse.Namespace(**{**vars(a), "vehicle": v, "plant": "dynamic", "controller": "paper",
                                 "actuators": "thrusters", "allocation": "qp", "thruster_fault": "none",
                                 "fault_mode": "zero", "fault_aware": "no", "dtype": "float64"})


def feasible_report(a, vehicles) -> None:
    from auvjax import params, thrusters, trajectories

    traj = trajectories.get(a.trajectory)
    for v in vehicles:
        p, lay = params.load_vehicle(v), thrusters.read_thrusters(v)
        top, sus = thrusters.top_speed(p, lay), thrusters.sustained_speed(p, lay)
        peak = thrusters.reference_peak_speed(traj)
        print(f"{cli.tag(v)}: top speed surge/sway/heave {top[0]:.3f} / {top[1]:.3f} / {top[2]:.3f} m/s "
              f"(held: {sus[0]:.3f} / {sus[1]:.3f} / {sus[2]:.3f}); {traj.name} peaks {peak[0]:.3f} / {peak[1]:.3f} / "
              f"{peak[2]:.3f} m/s; feasible time scale {thrusters.feasible_time_scale(p, lay, traj):.4f}")


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        vehicles, controllers, allocations, aware, errors = validate(args)
        if args.feasible_only:
            cli.compilation_cache()
            import jax

            jax.config.update("jax_enable_x64", True)
            feasible_report(args, vehicles)
            return 0
        options = cli.options(args)
        out_state = cli.check_out(args.out, TOOL, options, cli.defaults(parser), overwrite=args.overwrite)
    commit = cli.git_commit()
    cli.compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    import pandas as pd

    from auvjax import disturbances, faultstudy, io, montecarlo, runstore, thrusters

    runstore.RunStore.open(args.out, TOOL, options, outputs=OUTPUTS if out_state.replace else ())
    dist, key = disturbances.parse(args.disturbance), jax.random.key(args.base_seed)
    cfgs, n_thr, scales = {}, {}, {}
    for v in vehicles:
        va = vehicle_args(args, v)
        sim, vehicle = cli.study_config(va)
        cfgs[v] = montecarlo.MCConfig(sim=sim, vector_width=cli.vector_width(0), loss_threshold_m=args.loss_threshold,
                                      vehicle=vehicle, loss_after_s=cli.loss_after_s(va))
        n_thr[v], scales[v] = sim.actuators.layout.n, cli.time_scale(va)
    pts = faultstudy.points(vehicles, controllers, allocations, aware, n_thr, errors, args.failed)
    rows, seeds, checks, t0 = [], [], [], time.time()
    for i, pt in enumerate(pts):
        row, per_seed, chk, first = faultstudy.run_point(cfgs[pt.vehicle], pt, dist, key, args.seeds,
                                                         args.batch_size, args.check)
        row["vehicle"] = cli.tag(pt.vehicle)
        per_seed["vehicle"] = cli.tag(pt.vehicle)
        rows.append(row)
        seeds.append(per_seed)
        checks.append(dict(row, **{f"mpc_{k}": chk[k] for k in ("n_qps_checked", "max_err", "n_over_tolerance")},
                           **{f"alloc_{k}": chk.get("allocation", {}).get(k) for k in
                              ("n_qps_checked", "max_err", "n_over_tolerance")}))
        if not args.quiet:
            print(f"[{i + 1}/{len(pts)}] {row['vehicle']} {pt.controller} {pt.allocation} aware={pt.fault_aware} "
                  f"failed={pt.failed_thruster} error={pt.error:g}: lost {row['lost_fraction']:.2f}, "
                  f"cte {row['cte_mean_median_m']:.3f} m ({time.time() - t0:.0f} s)", flush=True)
    margin = pd.DataFrame(rows, columns=list(faultstudy.COLUMNS))
    io.write_csv(margin, os.path.join(args.out, "fault_margin.csv"))
    io.write_csv(pd.concat(seeds, ignore_index=True), os.path.join(args.out, "per_seed.csv"))
    qp = pd.DataFrame(checks)
    config = dict(options=options, **cli.provenance(commit), wall_s=time.time() - t0, n_points=len(pts),
                  time_scale={cli.tag(v): scales[v] for v in vehicles},
                  error_model=f"hydrodynamic (added_mass, damping) +-error; mass and buoyancy "
                              f"+-{faultstudy.RIGID_BODY_ERROR:g}",
                  fault="the failed thruster gives nothing from a time uniform over the run; aware: known 1 s later",
                  qp_check=dict(n_mpc_qps=int(qp.mpc_n_qps_checked.sum()),
                                mpc_over_1e6=int(qp.mpc_n_over_tolerance.sum()),
                                n_alloc_qps=int(qp.alloc_n_qps_checked.fillna(0).sum()),
                                alloc_over_1e6=int(qp.alloc_n_over_tolerance.fillna(0).sum())),
                  thrusters={cli.tag(v): thrusters.read_thrusters(v).source for v in vehicles})
    io.write_json(config, os.path.join(args.out, "config.json"))
    if not args.no_figures:
        from auvjax import plots

        plots.fault_margin(margin, os.path.join(args.out, "fault_margin.png"))
    print(margin.to_string(index=False))
    print(f"ProxSuite check: {config['qp_check']}; outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
