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

import argparse
import concurrent.futures
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from auvjax import cli  # noqa: E402  (plain Python: validation runs before JAX is imported)

TOOL = "monte_carlo"
DEFAULT_PARAM_ERROR = "damping=0.05"
SUMMARY_METRICS = ("cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m", "qp_residual_max",
                   "qp_check_max_err", "state_limit_relaxed_steps", "qp_not_converged_steps")
CHECK_TOL = {"float64": 1e-6, "float32": 1e-4}
CHECK_DIGITS = 12  # ProxSuite check errors are reported to 1e-12 (the reference is solved to eps_abs 1e-12)


def build_parser():
    f = argparse.ArgumentDefaultsHelpFormatter
    p = cli.ArgumentParser(prog="monte_carlo.py", description=__doc__.split("\n\n")[0],
                           epilog=__doc__.split("\n\n", 1)[1],
                           formatter_class=lambda prog: f(prog, max_help_position=32))
    cli.add_study_options(p, ("seeds",))
    p.add_argument("--seed-start", type=int, default=0, help="first seed index; seed i is the same run in any chunk")
    cli.add_study_options(p, ("base_seed", "trajectory", "disturbance", "plant", "controller", "vehicle",
                              "loss_threshold"))
    p.add_argument("--param-error", default=DEFAULT_PARAM_ERROR,
                   help="relative plant-coefficient errors, uniform +-fraction, e.g. added_mass=0.2,damping=0.3; "
                        "groups: added_mass, linear_damping, quadratic_damping, damping, mass, buoyancy, cob, "
                        "restoring, all, or any coefficient name; 'none' for the nominal plant")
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
        a.out = os.path.join("results", "monte_carlo", f"{cli.tag(a.trajectory)}_{a.disturbance}_{a.plant}{ctrl}{veh}_"
                                                       f"{tag}_{a.dtype}_s{a.seeds}")
    return perr


# SeedResult fields that are per-step series: reduced (cte_bins) or checked (the rest), not saved
SERIES = ("cte_bins", "s", "v", "qp_x", "qp_relaxed")


def batch_arrays(res, seeds, n, steps, n_bins):
    """What the tables need from one computed batch (rows [:n] are real seeds): every per-seed
    field of ``SeedResult``, the seeds, and the per-step histogram of the seeds that did not diverge."""
    import numpy as np

    b = {f: np.asarray(getattr(res, f))[:n] for f in res._fields if f not in SERIES}
    b["seed"] = np.asarray(seeds[:n], dtype=np.int64)
    hist = np.zeros((steps, n_bins), dtype=np.int64)
    for i in range(n):
        if not b["diverged"][i]:
            np.add.at(hist, (np.arange(steps), res.cte_bins[i]), 1)
    b["hist"] = hist
    b["check_seed"] = np.zeros(0, dtype=np.int64)  # filled by the ProxSuite check
    b["check_err"] = np.zeros((0, steps))
    return b


def seed_rows(b, names):
    """per_seed.csv rows of one batch; a diverged seed keeps its inputs and QP counts, its metrics stay empty."""
    nan = float("nan")
    err_max = {int(s): float(e.max()) for s, e in zip(b["check_seed"], b["check_err"])}
    rows = []
    for i, seed in enumerate(b["seed"].tolist()):
        div = bool(b["diverged"][i])
        row = {"seed": seed}
        row.update({f"scale_{nm}": float(b["scales"][i, j]) for j, nm in enumerate(names)})
        for col, key in (("cte_mean_m", "cte_mean"), ("cte_max_m", "cte_max"), ("cte_min_m", "cte_min"),
                         ("cte_rms_m", "cte_rms"), ("cte_final_m", "cte_final"),
                         ("qp_residual_max", "qp_residual_max")):
            row[col] = nan if div else float(b[key][i])
        row["qp_check_max_err"] = err_max.get(seed, nan)
        row["state_limit_relaxed_steps"] = int(b["relaxed_steps"][i])
        row["qp_not_converged_steps"] = int(b["not_converged_steps"][i])
        row["diverged"] = div
        row["lost"] = bool(b["lost"][i])
        row["time_to_loss_s"] = float(b["time_to_loss"][i])  # NaN (empty) when never lost
        rows.append(row)
    return rows


def summarize(per_seed):
    """summary.csv: each metric over the seeds that kept the path (lost seeds, diverged ones included,
    are excluded and counted beside every statistic: n_lost, lost_fraction of all seeds); the rows
    'lost' and 'diverged' count them (n = all seeds, mean = the fraction)."""
    import pandas as pd

    from auvjax import montecarlo

    ok = per_seed[~per_seed.lost]
    n_lost, n_all = int(per_seed.lost.sum()), len(per_seed)
    rows = []
    for m in SUMMARY_METRICS:
        rows.append(_describe(m, ok[m].dropna().to_numpy(dtype=float), montecarlo.ci95_mean))
    rows.append(_describe("lost", per_seed.lost.to_numpy(dtype=float), montecarlo.ci95_mean))
    rows.append(_describe("diverged", per_seed.diverged.to_numpy(dtype=float), montecarlo.ci95_mean))
    for r in rows:
        r.update(n_lost=n_lost, lost_fraction=n_lost / n_all if n_all else float("nan"))
    cols = ["metric", "n", "mean", "std", "min", "p05", "p50", "p95", "max", "ci95_low", "ci95_high", "n_lost",
            "lost_fraction"]
    return pd.DataFrame(rows, columns=cols)


def _describe(name, x, ci95):
    import numpy as np

    if x.size == 0:
        return {"metric": name, "n": 0}
    lo, hi = ci95(x)
    return dict(metric=name, n=x.size, mean=x.mean(), std=x.std(ddof=1) if x.size > 1 else float("nan"),
                min=x.min(), p05=np.quantile(x, 0.05), p50=np.quantile(x, 0.5), p95=np.quantile(x, 0.95),
                max=x.max(), ci95_low=lo, ci95_high=hi)


# Threads checking batches (each in pieces of montecarlo.CHECK_RUNS runs) while the next JAX batch runs. The QP
# rebuild and NumPy's matmuls release the GIL, ProxSuite's solve does not, so a second thread overlaps one
# batch's rebuild with another's solves; worker processes gained nothing over it (docs/performance.md)
CHECK_THREADS = 2
MAX_PENDING_CHECKS = CHECK_THREADS + 1  # batches in or waiting for the check: memory bounded by the batch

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
    commit = cli.git_commit()  # the code this run starts with (HEAD may move while it runs)
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.num_processes > 1:  # before any computation; CPU collectives need gloo
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    import jax.numpy as jnp
    import numpy as np
    import pandas as pd
    from tqdm import tqdm

    from auvjax import closedloop, disturbances, io, montecarlo, runstore
    sim, vehicle = cli.study_config(args)
    traj, dist = sim.trajectory, disturbances.parse(args.disturbance)
    width = cli.vector_width(args.vector_width)
    cfg = montecarlo.MCConfig(sim=sim, param_error=perr, vector_width=width,
                              loss_threshold_m=args.loss_threshold, vehicle=vehicle)
    base_key = jax.random.key(args.base_seed)
    n_check = args.seeds if args.check == "all" else 0 if args.check == "none" else min(int(args.check), args.seeds)
    tol = CHECK_TOL[args.dtype]
    names = [n for n, _ in perr]
    n_bins = montecarlo.HIST_EDGES.size - 1

    lead = args.process_id == 0  # process 0 alone writes into --out
    store = runstore.RunStore.open(args.out, TOOL, options, resume=out_state.resume,
                                   outputs=OUTPUTS if out_state.replace else ()) if lead else runstore.NoStore()
    saved = set(store.completed()) if out_state.resume else set()
    if args.resume and not out_state.found:
        print(f"--resume: no run in {args.out} yet, starting it", file=sys.stderr)

    t0 = time.time()
    done = {}  # first seed of a batch -> its arrays (batch_arrays, plus the check)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=CHECK_THREADS)  # overlaps the next JAX batch
    pending = []

    def check_and_save(lo, b, res, idx):
        err = montecarlo.check_runs(sim, res, idx)
        b["check_seed"] = b["seed"][np.asarray(idx, dtype=np.int64)]
        # to 1e-12, the reference's own accuracy (eps_abs): ProxSuite's last bits depend on its
        # memory layout, which differs between processes; a resumed run must give the same tables
        b["check_err"] = np.round(err, CHECK_DIGITS)
        store.save(lo, b)

    # a run smaller than one batch is not padded to a full batch
    batch_size = min(args.batch_size, -(-args.seeds // width) * width)
    unit = len(jax.local_devices()) * width  # seeds are split over this process's devices
    batch_size = -(-batch_size // unit) * unit
    compile_s, n_loaded = None, 0
    k_paths = min(3, args.seeds)
    paths_s = None  # poses of the first k_paths seeds, kept from their batch for paths_3d.png
    share = [(seeds, n) for i, (seeds, n) in enumerate(montecarlo.batches(args.seed_start, args.seeds, batch_size))
             if i % args.num_processes == args.process_id]  # this process's batches
    bar = tqdm(total=sum(n for _, n in share), unit="seed", disable=args.quiet or not lead, desc="seeds",
               smoothing=0.1)
    for seeds, n in share:
        lo = int(seeds[0])
        if lo in saved:
            b = store.load(lo)
            if (b is not None and np.array_equal(b.get("seed"), seeds[:n]) and b["hist"].shape == (sim.steps, n_bins)
                    and "lost" in b):  # a saved batch without the loss fields is computed again
                done[lo] = b
                n_loaded += 1
                bar.update(n)
                continue
            print(f"warning: {store.path(lo)} unreadable or not this run's, computing it again", file=sys.stderr)
        tb = time.time()
        res = jax.tree.map(np.asarray, montecarlo.run_batch_sharded(cfg, dist, base_key, jnp.asarray(seeds)))
        if compile_s is None:
            compile_s = time.time() - tb
        b = done[lo] = batch_arrays(res, seeds, n, sim.steps, n_bins)
        if lo == args.seed_start and n >= k_paths:
            paths_s = res.s[:k_paths].copy()
        to_check = [i for i in range(n) if seeds[i] - args.seed_start < n_check and not b["diverged"][i]]
        if to_check:
            if len(pending) >= MAX_PENDING_CHECKS:  # the check sets the pace
                pending.pop(0).result()
            pending.append(pool.submit(check_and_save, lo, b, res, to_check))
        else:
            store.save(lo, b)
        bar.update(n)
    for fut in pending:
        fut.result()
    pool.shutdown()
    bar.close()
    if args.num_processes > 1:
        done = runstore.gather(done)  # every process's batches, on every process
        if not lead:
            return 0
    wall = time.time() - t0

    batches = [done[lo] for lo in sorted(done)]
    per_seed = pd.DataFrame([row for b in batches for row in seed_rows(b, names)])
    summary = summarize(per_seed)
    ok = per_seed[~per_seed.lost]
    hist = np.sum([b["hist"] for b in batches], axis=0)
    errs = np.concatenate([b["check_err"].reshape(-1) for b in batches])
    qp_check = dict(n_qps_checked=int(errs.size), n_seeds_checked=int(sum(b["check_seed"].size for b in batches)),
                    tolerance=tol, max_err=float(errs.max()) if errs.size else None,
                    p99_err=float(np.quantile(errs, 0.99)) if errs.size else None,
                    n_over_tolerance=int((errs > tol).sum()))
    n_div, n_lost = int(per_seed.diverged.sum()), int(per_seed.lost.sum())
    config = dict(options=options, param_error=dict(perr), vehicle=vehicle._asdict(), **cli.provenance(commit),
                  n_local_devices=len(jax.local_devices()), vector_width=width,
                  wall_s=wall, first_batch_s_incl_compile=compile_s,
                  seeds_per_s=args.seeds / wall, batches_resumed=n_loaded, n_diverged=n_div, n_lost=n_lost,
                  qp_check=qp_check,
                  ci_method="normal approximation: mean +- 1.959964 std / sqrt(n), lost seeds excluded")

    io.write_csv(per_seed, os.path.join(args.out, "per_seed.csv"))
    io.write_csv(summary, os.path.join(args.out, "summary.csv"))
    q = montecarlo.hist_quantiles(hist, (0.05, 0.5, 0.95)) if len(ok) else None
    if q is not None:
        io.write_csv(pd.DataFrame({"t_s": np.arange(sim.steps) * sim.mpc.T, "cte_p05_m": q[:, 0],
                                   "cte_p50_m": q[:, 1], "cte_p95_m": q[:, 2]}),
                     os.path.join(args.out, "cte_time.csv"))
    io.write_json(config, os.path.join(args.out, "config.json"))
    if args.save_traces > 0 or (not args.no_figures and paths_s is None):  # a resumed first batch has no poses
        k = min(max(args.save_traces, k_paths), args.seeds)
        tr = jax.tree.map(np.asarray, montecarlo.traces(cfg, dist, base_key, np.arange(args.seed_start,
                                                                                     args.seed_start + k)))
        paths_s = tr.s[:k_paths]
        if args.save_traces > 0:
            keep = min(args.save_traces, args.seeds)
            io.write_npz(os.path.join(args.out, "traces.npz"), seeds=np.arange(args.seed_start, args.seed_start + keep),
                         **{f: getattr(tr, f)[:keep] for f in closedloop.Trace._fields})
    if not args.no_figures:
        from auvjax import plots

        nominal = jax.tree.map(np.asarray, closedloop.simulate(sim, vehicle, vehicle, disturbances.DisturbanceParams()))
        plots.mc_cte_band(nominal.t, q, nominal.cte, f"{len(ok)} seeds", os.path.join(args.out, "cte_time.png"))
        plots.mc_histograms(ok, os.path.join(args.out, "cte_hist.png"))
        ref = np.asarray(jax.vmap(traj)(jnp.asarray(nominal.t)))
        plots.paths_3d({f"seed {args.seed_start + i}": {"s": paths_s[i]} for i in range(k_paths)}, ref,
                       ", ".join([traj.name, f"{args.plant} plant"]
                                 + ([f"{args.controller} controller"] if args.controller != "paper" else [])
                                 + ([cli.tag(args.vehicle)] if args.vehicle != "falcon" else [])
                                 + [f"first {k_paths} seeds"]),
                       os.path.join(args.out, "paths_3d.png"))
    store.finish()

    pd.set_option("display.width", 160)
    print(summary.set_index("metric").round(5).to_string())
    first = "" if compile_s is None else f"; first batch incl. compile {compile_s:.1f} s"
    resumed = f"; {n_loaded} batches loaded from an earlier run" if n_loaded else ""
    print(f"\n{args.seeds} seeds in {wall:.1f} s ({args.seeds / wall:.2f} seeds/s{first}{resumed}); "
          f"summary over {len(ok)} seeds, {n_lost} lost ({n_div} of them diverged) excluded")
    if errs.size:
        print(f"ProxSuite check: {errs.size} QPs, max err {errs.max():.2e}, p99 {np.quantile(errs, 0.99):.2e}, "
              f"{qp_check['n_over_tolerance']} over {tol:g}")
    if n_lost:
        cli.warn(f"{n_lost} of {args.seeds} seeds lost the path (cross-track error above {args.loss_threshold:g} m "
                 f"after 5 s, or outside the envelope; {n_div} diverged, their metrics empty in per_seed.csv): "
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
