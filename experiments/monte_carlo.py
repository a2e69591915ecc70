"""Monte Carlo robustness sweep of the paper's MPC: disturbance seeds x plant-parameter errors.

Each seed i draws its own disturbance realisation and its own plant coefficients (uniform
relative errors around Table 1; the controller keeps the nominal model) from
fold_in(base_key, i), runs the closed loop, and becomes one row of per_seed.csv. Every QP
the JAX solver solved can be solved again by ProxSuite (--check).

Defaults (the product's robustness sweep): raster, random disturbance (61), dynamic plant,
independent +-5 % errors on the 12 linear and quadratic damping coefficients. Added-mass
errors of only +-1 % already make the paper's controller lose the path in some seeds (roll
drifts, the state limits become infeasible; docs/robustness.md), so the default perturbs the
damping, where the sweep measures robustness rather than a screen of lost seeds. --controller
innerloop or attitude (docs/robustness.md) survive added-mass errors; a seed is
lost (per_seed.csv: lost, time_to_loss_s) when its cross-track error exceeds --loss-threshold after
5 s or its state leaves the sane envelope; summary.csv excludes lost seeds and counts them.

    python experiments/monte_carlo.py --seeds 1000
"""

from __future__ import annotations

import os
import sys
import time

from auvjax import cli  # plain Python: validation runs before JAX is imported

TOOL = "monte_carlo"
DEFAULT_PARAM_ERROR = "damping=0.05"


def build_parser():
    p = cli.script_parser(__doc__, prog="monte_carlo.py", defaults=True, help_position=32)
    cli.add_study_options(p, ("seeds",))
    p.add_argument("--seed-start", type=int, default=0, help="first seed index; seed i is the same run in any chunk")
    cli.add_study_options(p, ("base_seed", "trajectory", "disturbance", "plant", "controller", "vehicle",
                              "loss_threshold"))
    p.add_argument("--param-error", default=DEFAULT_PARAM_ERROR,
                   help="relative plant-coefficient errors, uniform +-fraction, e.g. added_mass=0.2,damping=0.3; "
                        "groups: added_mass, linear_damping, quadratic_damping, damping, mass, buoyancy, cob, "
                        "restoring, hydrodynamic, all, or any coefficient name; cob_offset=0.01 (or xB_offset, "
                        "...) adds an absolute +-0.01 m to the centre of buoyancy; 'none' for the nominal plant")
    cli.add_study_options(p, ("dtype", "qp_iters"))
    p.add_argument("--check", default="all",
                   help="ProxSuite check: 'all' QPs, K = all QPs of the first K seeds, or 'none' "
                        "(diverged seeds are not checked)")
    p.add_argument("--batch-size", type=int, default=64, help="seeds per compiled vmapped batch")
    p.add_argument("--vector-width", type=int, default=0,
                   help="seeds vmapped together (a batch is padded up to a multiple of it); 0: 16 (the seeds of a "
                        "vmap share its ops, but a vmap waits for its slowest lane: docs/performance.md). A seed's "
                        "row is bit-identical in every run of the same width, whatever the batch size or chunk; "
                        "other widths agree to about 1e-12")
    p.add_argument("--save-traces", type=int, default=0, help="keep full time series of the first K seeds (traces.npz)")
    cli.add_study_options(p, ("steps",))
    g = p.add_argument_group("hardware (docs/thrusters.md)")
    cli.add_study_options(g, cli.HARDWARE)
    cli.add_devices_option(p)
    cli.add_out_options(p, resume=True,
                        help_out="output folder (default: results/monte_carlo/<trajectory>_<disturbance>_<plant>_"
                                 "..._<seeds>); each finished batch is saved in <out>/batches/ until the run ends")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("multi-host (jax.distributed); every process runs the same command with its own "
                             "--process-id, and process 0 gathers and writes the outputs")
    g.add_argument("--coordinator", default=None, help="HOST:PORT of process 0's coordinator service")
    g.add_argument("--num-processes", type=int, default=1, help="number of processes")
    g.add_argument("--process-id", type=int, default=0, help="this process's index, 0 .. num-processes - 1")
    return p


def validate(a):
    """Every check before any work or any file, without importing JAX; raises cli.UsageError."""
    cli.check_study_options(a)
    cli.int_range("--batch-size", a.batch_size, 1, cli.MAX_BATCH)
    cli.int_range("--cpu-devices", a.cpu_devices, 0, 256)
    cli.int_range("--vector-width", a.vector_width, 0, cli.MAX_BATCH)
    cli.int_range("--save-traces", a.save_traces, 0, cli.MAX_BATCH)
    cli.count_or_all("--check", a.check)
    perr = cli.param_error(a.param_error)
    cli.int_range("--num-processes", a.num_processes, 1, 4096)
    cli.int_range("--process-id", a.process_id, 0, a.num_processes - 1)
    if a.num_processes > 1:
        host, _, port = (a.coordinator or "").rpartition(":")
        if not host or not port.isdigit():
            raise cli.UsageError(f"--coordinator must be HOST:PORT when --num-processes > 1, got {a.coordinator!r}")
        if a.resume:
            raise cli.UsageError("--resume is for single-process runs; rerun a multi-process run without it")
    if a.out is None:
        tag = a.param_error.replace("=", "").replace(",", "-").replace(".", "p")
        ctrl = "" if a.controller == "paper" else f"_{a.controller}"
        veh = "" if a.vehicle == "falcon" else f"_{cli.tag(a.vehicle)}"
        hw = "" if a.actuators == "ideal" else f"_thrusters-{a.allocation}"
        hw += "" if a.sensors == "perfect" else f"_sensors-{cli.tag(a.sensors)}"
        name = f"{cli.tag(a.trajectory)}_{a.disturbance}_{a.plant}{ctrl}{veh}{hw}_{tag}_{a.dtype}_s{a.seeds}"
        a.out = os.path.join("results", "monte_carlo", name)
    return perr


CI_METHOD = "normal approximation: mean +- 1.959964 std / sqrt(n), lost seeds excluded"
OUTPUTS = ("per_seed.csv", "summary.csv", "cte_time.csv", "config.json", "traces.npz", "cte_time.png",
           "cte_hist.png", "paths_3d.png")


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        perr = validate(args)
        options = cli.options(args)
        out_state = cli.check_out(args.out, TOOL, options, cli.defaults(parser), overwrite=args.overwrite,
                                  resume=args.resume)
    cli.use_cpu_devices(args.cpu_devices)
    cli.compilation_cache()
    commit = cli.git_commit()  # the code this run starts with (HEAD may move while it runs)
    jax = start_jax(args)
    from tqdm import tqdm

    from auvjax import check, disturbances, io, mcstudy, montecarlo, runstore
    sim, vehicle = cli.study_config(args)
    cfg = montecarlo.MCConfig(sim=sim, param_error=perr, vector_width=cli.vector_width(args.vector_width),
                              loss_threshold_m=args.loss_threshold, vehicle=vehicle,
                              loss_after_s=cli.loss_after_s(args))
    dist, key = disturbances.parse(args.disturbance), jax.random.key(args.base_seed)
    lead = args.process_id == 0  # process 0 alone writes into --out
    store = runstore.RunStore.open(args.out, TOOL, options, resume=out_state.resume,
                                   outputs=OUTPUTS if out_state.replace else ()) if lead else runstore.NoStore()
    if args.resume and not out_state.found:
        print(f"--resume: no run in {args.out} yet, starting it", file=sys.stderr)
    n_check = cli.checked_seeds(args.check, args.seeds)
    bar = tqdm(total=args.seeds if args.num_processes == 1 else None, unit="seed", disable=args.quiet or not lead,
               desc="seeds", smoothing=0.1)
    t0 = time.time()
    fractions = montecarlo.error_sizes(perr)  # traced: the figures' nominal run reuses the batches' program
    with cli.compile_clock() as jit_s:
        st = mcstudy.run_study(cfg, dist, key, args.seed_start, args.seeds, args.batch_size, n_check, store,
                               saved=store.completed() if out_state.resume else (), process_id=args.process_id,
                               num_processes=args.num_processes, progress=bar.update, fractions=fractions)
    bar.close()
    if not lead:
        return 0
    wall = time.time() - t0
    per_seed = mcstudy.seed_table(st.batches, [n for n, _ in perr])
    summary = mcstudy.summary_table(per_seed)
    qp_check = mcstudy.check_summary(st.batches, check.TOLERANCE[args.dtype])
    config = dict(options=options, param_error=dict(perr), vehicle=vehicle._asdict(), **cli.provenance(commit),
                  n_local_devices=len(jax.local_devices()), vector_width=cfg.vector_width, wall_s=wall,
                  first_batch_s_incl_compile=st.first_batch_s, check_s=st.check_s, seeds_per_s=args.seeds / wall,
                  **{f"jax_{k}": v for k, v in jit_s.items()},
                  batches_resumed=st.n_loaded, n_diverged=int(per_seed.diverged.sum()),
                  n_lost=int(per_seed.lost.sum()), qp_check=qp_check, ci_method=CI_METHOD)
    io.write_csv(per_seed, os.path.join(args.out, "per_seed.csv"))
    io.write_csv(summary, os.path.join(args.out, "summary.csv"))
    cte_time = mcstudy.cte_time_table(st.batches, sim.mpc.T) if (~per_seed.lost).any() else None
    if cte_time is not None:
        io.write_csv(cte_time, os.path.join(args.out, "cte_time.csv"))
    io.write_json(config, os.path.join(args.out, "config.json"))
    write_traces_and_figures(args, cfg, dist, key, st.paths_s, per_seed[~per_seed.lost], cte_time, st.batch_size,
                             fractions)
    store.finish()
    report(args, summary, per_seed, qp_check, wall, st)
    return 0


def start_jax(args):
    """JAX in float64; with --num-processes > 1, jax.distributed (CPU collectives over gloo) first."""
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.num_processes > 1:  # before any computation
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    return jax


def trace_arrays(tr, keep: int) -> dict:
    """The first ``keep`` seeds of a ``closedloop.Trace`` as named arrays; a stage's record (thrusters:
    ``act``, sensing: ``est``) gives one array per field, named by its path: ``act_tau``, ``est_nees``, ..."""
    import numpy as np

    from auvjax import closedloop

    out = {}

    def add(name, val):
        if val is None:
            return
        if hasattr(val, "_fields"):
            for g in val._fields:
                add(f"{name}_{g}", getattr(val, g))
        else:
            out[name] = np.asarray(val)[:keep]

    for f in closedloop.Trace._fields:
        add(f, getattr(tr, f))
    return out


def write_traces_and_figures(args, cfg, dist, key, paths_s, kept, cte_time, size, fractions):
    """traces.npz (--save-traces) and the figures: the error band with the nominal run (``mcstudy.nominal_run``:
    the batches' program, batches of ``size`` with ``fractions``), the histograms, the first seeds' paths."""
    import jax
    import numpy as np

    from auvjax import closedloop, disturbances, io, mcstudy, montecarlo

    k_paths = min(3, args.seeds)
    if args.save_traces > 0 or (not args.no_figures and paths_s is None):  # a resumed first batch has no poses
        k = min(max(args.save_traces, k_paths), args.seeds)
        tr = jax.tree.map(np.asarray, montecarlo.traces(cfg, dist, key, np.arange(args.seed_start,
                                                                                args.seed_start + k)))
        paths_s = tr.s[:k_paths]
        if args.save_traces > 0:
            keep = min(args.save_traces, args.seeds)
            io.write_npz(os.path.join(args.out, "traces.npz"), seeds=np.arange(args.seed_start, args.seed_start + keep),
                         **trace_arrays(tr, keep))
    if args.no_figures:
        return
    from auvjax import plots

    sim, vehicle, traj = cfg.sim, cfg.vehicle, cfg.sim.trajectory
    nominal = mcstudy.nominal_run(cfg, key, size, fractions)
    if nominal is None:  # sensing on: the one-seed closed loop, which records the true pose
        tr = jax.tree.map(np.asarray, closedloop.simulate(sim, vehicle, vehicle, disturbances.DisturbanceParams()))
        nominal = tr.t, tr.s, tr.pd, tr.cte
    t, _, ref, nominal_cte = nominal
    q = None if cte_time is None else cte_time[["cte_p05_m", "cte_p50_m", "cte_p95_m"]].to_numpy()
    plots.mc_cte_band(t, q, nominal_cte, f"{len(kept)} seeds", os.path.join(args.out, "cte_time.png"))
    plots.mc_histograms(kept, os.path.join(args.out, "cte_hist.png"))
    plots.paths_3d({f"seed {args.seed_start + i}": {"s": paths_s[i]} for i in range(k_paths)}, ref,
                   ", ".join([traj.name, f"{args.plant} plant"]
                             + ([f"{args.controller} controller"] if args.controller != "paper" else [])
                             + ([cli.tag(args.vehicle)] if args.vehicle != "falcon" else [])
                             + [f"first {k_paths} seeds"]),
                   os.path.join(args.out, "paths_3d.png"))


def report(args, summary, per_seed, qp_check, wall, st):
    """The summary table, the run's pace and a warning line for each thing a reader must not miss."""
    import pandas as pd

    n_div, n_lost, n_ok = int(per_seed.diverged.sum()), int(per_seed.lost.sum()), int((~per_seed.lost).sum())
    pd.set_option("display.width", 160)
    print(summary.set_index("metric").round(5).to_string())
    first = "" if st.first_batch_s is None else f"; first batch incl. compile {st.first_batch_s:.1f} s"
    resumed = f"; {st.n_loaded} batches loaded from an earlier run" if st.n_loaded else ""
    print(f"\n{args.seeds} seeds in {wall:.1f} s ({args.seeds / wall:.2f} seeds/s{first}{resumed}); "
          f"summary over {n_ok} seeds, {n_lost} lost ({n_div} of them diverged) excluded")
    tol = qp_check["tolerance"]
    if qp_check["n_qps_checked"]:
        print(f"ProxSuite check: {qp_check['n_qps_checked']} QPs, max err {qp_check['max_err']:.2e}, "
              f"p99 {qp_check['p99_err']:.2e}, {qp_check['n_over_tolerance']} over {tol:g}")
    alloc = qp_check.get("allocation")
    if alloc and alloc["n_qps_checked"]:
        print(f"ProxSuite check of the allocation QPs: {alloc['n_qps_checked']} QPs, max err {alloc['max_err']:.2e}, "
              f"{alloc['n_over_tolerance']} over {tol:g}")
        if alloc["n_over_tolerance"]:
            cli.warn(f"{alloc['n_over_tolerance']} allocation QPs differ from ProxSuite by more than {tol:g}")
    if n_lost:
        cli.warn(f"{n_lost} of {args.seeds} seeds lost the path (cross-track error above {args.loss_threshold:g} m "
                 f"after {cli.loss_after_s(args):g} s, or outside the envelope; {n_div} diverged, their metrics empty "
                 f"in per_seed.csv): "
                 f"the summary excludes them (columns n_lost, lost_fraction; row 'lost')")
    if per_seed.state_limit_relaxed_steps.sum():
        cli.warn(f"{int(per_seed.state_limit_relaxed_steps.sum())} QP steps relaxed state limits "
                 f"(in {int((per_seed.state_limit_relaxed_steps > 0).sum())} seeds)")
    if per_seed.qp_not_converged_steps.sum():
        cli.warn(f"{int(per_seed.qp_not_converged_steps.sum())} QP steps did not converge "
                 f"(in {int((per_seed.qp_not_converged_steps > 0).sum())} seeds)")
    if qp_check["n_over_tolerance"]:
        cli.warn(f"{qp_check['n_over_tolerance']} QPs differ from ProxSuite by more than {tol:g}")
    print(f"outputs in {args.out}/")


if __name__ == "__main__":
    sys.exit(main())
