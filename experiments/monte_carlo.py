"""Monte Carlo robustness sweep of the paper's MPC: disturbance seeds x plant-parameter errors.

Each seed i draws its own disturbance realisation and its own plant coefficients (uniform
relative errors around Table 1; the controller keeps the nominal model) from
fold_in(base_key, i), runs the closed loop, and becomes one row of per_seed.csv. Every QP
the JAX solver solved can be solved again by ProxSuite (--check).

Defaults (the product's robustness sweep): raster, random disturbance (61), dynamic plant,
independent +-5 % errors on the 12 linear and quadratic damping coefficients. Added-mass
errors of only +-1 % already make the paper's controller lose the path in some seeds (roll
drifts, the state limits become infeasible; see the README), so the default perturbs the
damping, where the sweep measures robustness rather than a screen of lost seeds.

    python experiments/monte_carlo.py --seeds 1000
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import platform
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

DEFAULT_PARAM_ERROR = "damping=0.05"
SUMMARY_METRICS = ("cte_mean_m", "cte_max_m", "cte_min_m", "cte_rms_m", "cte_final_m", "qp_residual_max",
                   "qp_check_max_err", "state_limit_relaxed_steps", "qp_not_converged_steps")
CHECK_TOL = {"float64": 1e-6, "float32": 1e-4}


def build_parser():
    f = argparse.ArgumentDefaultsHelpFormatter
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=lambda prog: f(prog, max_help_position=32))
    p.add_argument("--seeds", type=int, default=1000, help="number of seeds (Monte Carlo samples)")
    p.add_argument("--seed-start", type=int, default=0, help="first seed index; seed i is the same run in any chunk")
    p.add_argument("--base-seed", type=int, default=0, help="base PRNG key; seed i uses fold_in(key(base), i)")
    p.add_argument("--trajectory", default="raster", help="raster (eq. 64) or sinusoid (eq. 65)")
    p.add_argument("--disturbance", default="random",
                   help="none, random (61), current (62), wave (63), or a sum such as random+current")
    p.add_argument("--plant", default="dynamic", help="kinematic or dynamic (eqs 9-13, RK4)")
    p.add_argument("--param-error", default=DEFAULT_PARAM_ERROR,
                   help="relative plant-coefficient errors, uniform +-fraction, e.g. added_mass=0.2,damping=0.3; "
                        "groups: added_mass, linear_damping, quadratic_damping, damping, mass, buoyancy, cob, "
                        "restoring, all, or any coefficient name; 'none' for the nominal plant")
    p.add_argument("--dtype", default="float64", help="float64 or float32")
    p.add_argument("--qp-iters", type=int, default=100, help="ADMM iterations per warm-started QP (static)")
    p.add_argument("--check", default="all",
                   help="ProxSuite check: 'all' QPs, K = all QPs of the first K seeds, or 'none'")
    p.add_argument("--batch-size", type=int, default=64, help="seeds per compiled vmapped batch")
    p.add_argument("--vector-width", type=int, default=1,
                   help="seeds vmapped together inside a batch (must divide --batch-size); 1 keeps every seed "
                        "bit-identical across batchings and was fastest on the 2-core CPU")
    p.add_argument("--save-traces", type=int, default=0, help="keep full time series of the first K seeds (traces.npz)")
    p.add_argument("--steps", type=int, default=None, help="steps per run (default: the whole trajectory)")
    p.add_argument("--out", default=None,
                   help="output folder (default: results/monte_carlo/<trajectory>_<disturbance>_<plant>_..._<seeds>)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def validate(p, a):
    """Every check before any work or any file; p.error prints one line and exits 2."""
    from auvjax import closedloop, disturbances, montecarlo, trajectories

    if a.seeds < 1 or a.seeds > 10_000_000:
        p.error(f"--seeds must be between 1 and 10000000, got {a.seeds}")
    if a.seed_start < 0:
        p.error(f"--seed-start must be >= 0, got {a.seed_start}")
    if a.batch_size < 1 or a.batch_size > 65536:
        p.error(f"--batch-size must be between 1 and 65536, got {a.batch_size}")
    if a.qp_iters < 1 or a.qp_iters > 100_000:
        p.error(f"--qp-iters must be between 1 and 100000, got {a.qp_iters}")
    if a.vector_width < 1 or a.batch_size % a.vector_width:
        p.error(f"--vector-width must be a positive divisor of --batch-size ({a.batch_size}), got {a.vector_width}")
    if a.save_traces < 0:
        p.error(f"--save-traces must be >= 0, got {a.save_traces}")
    if a.steps is not None and a.steps < 11:
        p.error(f"--steps must be at least 11 (statistics start at 5 s = step 10), got {a.steps}")
    if a.plant not in closedloop.PLANTS:
        p.error(f"--plant must be one of {', '.join(closedloop.PLANTS)}, got {a.plant!r}")
    if a.dtype not in CHECK_TOL:
        p.error(f"--dtype must be float64 or float32, got {a.dtype!r}")
    if a.check not in ("all", "none"):
        try:
            k = int(a.check)
        except ValueError:
            p.error(f"--check must be 'all', 'none' or a non-negative number of seeds, got {a.check!r}")
        if k < 0:
            p.error(f"--check must be 'all', 'none' or a non-negative number of seeds, got {a.check!r}")
    try:
        traj = trajectories.get(a.trajectory)
        dist = disturbances.parse(a.disturbance)
        perr = montecarlo.parse_param_error(a.param_error)
    except ValueError as e:
        msg = str(e)
        opt = "--trajectory" if "trajectory" in msg else "--disturbance" if "disturbance" in msg else ""
        p.error(f"{opt} {msg}".strip() if not msg.startswith("--") else msg)
    if a.out is None:
        tag = a.param_error.replace("=", "").replace(",", "-").replace(".", "p")
        a.out = os.path.join("results", "monte_carlo",
                             f"{a.trajectory}_{a.disturbance}_{a.plant}_{tag}_{a.dtype}_s{a.seeds}")
    parent = os.path.dirname(os.path.abspath(a.out)) or "."
    probe = a.out if os.path.isdir(a.out) else parent
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.access(probe, os.W_OK):
        p.error(f"--out {a.out!r} is not writable")
    return traj, dist, perr


def git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    traj, dist, perr = validate(parser, args)

    import jax.numpy as jnp
    import numpy as np
    import pandas as pd
    import proxsuite
    from tqdm import tqdm

    from auvjax import check, closedloop, disturbances, io, montecarlo, qp
    from auvjax.params import FALCON

    sim = closedloop.SimConfig(trajectory=traj, plant=args.plant, dtype=args.dtype, n_steps=args.steps,
                               qp=qp.Settings(iters=args.qp_iters))
    cfg = montecarlo.MCConfig(sim=sim, param_error=perr, vector_width=args.vector_width)
    base_key = jax.random.key(args.base_seed)
    n_check = args.seeds if args.check == "all" else 0 if args.check == "none" else min(int(args.check), args.seeds)
    tol = CHECK_TOL[args.dtype]
    names = [n for n, _ in perr]

    t0 = time.time()
    rows, check_errs = [], []
    hist = np.zeros((sim.steps, montecarlo.HIST_EDGES.size - 1), dtype=np.int64)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)  # ProxSuite overlaps the next JAX batch
    pending = []

    def run_checks(batch_np, idx):
        out = {}
        for i in idx:
            q = closedloop.qp_data_from_states(sim, batch_np["s"][i], batch_np["v"][i])
            res = check.check_many(q, batch_np["qp_x"][i], batch_np["qp_relaxed"][i], penalty=sim.qp.penalty)
            out[i] = res["err_inf"]
        return out

    # a run smaller than one batch is not padded to a full batch
    batch_size = min(args.batch_size, -(-args.seeds // args.vector_width) * args.vector_width)
    compile_s = None
    bar = tqdm(total=args.seeds, unit="seed", disable=args.quiet, desc="seeds", smoothing=0.1)
    for seeds, n in montecarlo.batches(args.seed_start, args.seeds, batch_size):
        tb = time.time()
        res = jax.tree.map(np.asarray, montecarlo.run_batch(cfg, dist, base_key, jnp.asarray(seeds)))
        if compile_s is None:
            compile_s = time.time() - tb
        batch_rows = []
        for i in range(n):
            div = bool(res.diverged[i])
            row = {"seed": int(seeds[i])}
            row.update({f"scale_{nm}": float(res.scales[i, j]) for j, nm in enumerate(names)})
            for col, val in (("cte_mean_m", res.cte_mean), ("cte_max_m", res.cte_max), ("cte_min_m", res.cte_min),
                             ("cte_rms_m", res.cte_rms), ("cte_final_m", res.cte_final)):
                row[col] = float("nan") if div else float(val[i])
            row["qp_residual_max"] = float(res.qp_residual_max[i])
            row["qp_check_max_err"] = float("nan")
            row["state_limit_relaxed_steps"] = int(res.relaxed_steps[i])
            row["qp_not_converged_steps"] = int(res.not_converged_steps[i])
            row["diverged"] = div
            batch_rows.append(row)
            if not div:
                np.add.at(hist, (np.arange(sim.steps), res.cte_bins[i]), 1)
        to_check = [i for i in range(n) if seeds[i] - args.seed_start < n_check]
        if to_check:
            small = {k: getattr(res, k) for k in ("s", "v", "qp_x", "qp_relaxed")}
            pending.append((batch_rows, pool.submit(run_checks, small, to_check)))
        rows.extend(batch_rows)
        bar.update(n)
    for batch_rows, fut in pending:
        for i, errs in fut.result().items():
            batch_rows[i]["qp_check_max_err"] = float(errs.max())
            check_errs.append(errs)
    pool.shutdown()
    bar.close()
    wall = time.time() - t0

    per_seed = pd.DataFrame(rows)
    ok = per_seed[~per_seed.diverged]
    summary = []
    for m in SUMMARY_METRICS:
        x = ok[m].dropna().to_numpy(dtype=float)
        if x.size == 0:
            summary.append({"metric": m, "n": 0})
            continue
        lo, hi = montecarlo.ci95_mean(x)
        summary.append(dict(metric=m, n=x.size, mean=x.mean(), std=x.std(ddof=1) if x.size > 1 else float("nan"),
                            min=x.min(), p05=np.quantile(x, 0.05), p50=np.quantile(x, 0.5),
                            p95=np.quantile(x, 0.95), max=x.max(), ci95_low=lo, ci95_high=hi))
    summary = pd.DataFrame(summary, columns=["metric", "n", "mean", "std", "min", "p05", "p50", "p95", "max",
                                             "ci95_low", "ci95_high"])
    errs = np.concatenate(check_errs) if check_errs else np.zeros(0)
    qp_check = dict(n_qps_checked=int(errs.size), n_seeds_checked=n_check, tolerance=tol,
                    max_err=float(errs.max()) if errs.size else None,
                    p99_err=float(np.quantile(errs, 0.99)) if errs.size else None,
                    n_over_tolerance=int((errs > tol).sum()))
    config = dict(options=vars(args), param_error=dict(perr), git_commit=git_commit(),
                  versions=dict(python=platform.python_version(), jax=jax.__version__, numpy=np.__version__,
                                proxsuite=getattr(proxsuite, "__version__", "unknown"), pandas=pd.__version__),
                  device=str(jax.devices()[0]), wall_s=wall, first_batch_s_incl_compile=compile_s,
                  seeds_per_s=args.seeds / wall, n_diverged=int(per_seed.diverged.sum()), qp_check=qp_check,
                  ci_method="normal approximation: mean +- 1.959964 std / sqrt(n), diverged seeds excluded")

    os.makedirs(args.out, exist_ok=True)
    io.write_csv(per_seed, os.path.join(args.out, "per_seed.csv"))
    io.write_csv(summary, os.path.join(args.out, "summary.csv"))
    io.write_json(config, os.path.join(args.out, "config.json"))
    if args.save_traces > 0 or not args.no_figures:
        k = min(max(args.save_traces, 3), args.seeds)
        tr = jax.tree.map(np.asarray, montecarlo.traces(cfg, dist, base_key, np.arange(args.seed_start,
                                                                                     args.seed_start + k)))
        if args.save_traces > 0:
            keep = min(args.save_traces, args.seeds)
            with io.atomic_path(os.path.join(args.out, "traces.npz")) as tmp:
                np.savez_compressed(tmp, seeds=np.arange(args.seed_start, args.seed_start + keep),
                                    **{f: getattr(tr, f)[:keep] for f in closedloop.Trace._fields})
        if not args.no_figures:
            from auvjax import plots

            nominal = jax.tree.map(np.asarray, closedloop.simulate(sim, FALCON, FALCON,
                                                                   disturbances.DisturbanceParams()))
            q = montecarlo.hist_quantiles(hist, (0.05, 0.5, 0.95)) if len(ok) else None
            plots.mc_cte_band(nominal.t, q, nominal.cte, f"{len(ok)} seeds", os.path.join(args.out, "cte_time.png"))
            plots.mc_histograms(ok, os.path.join(args.out, "cte_hist.png"))
            ref = np.asarray(jax.vmap(traj)(jnp.asarray(nominal.t)))
            plots.paths_3d({f"seed {args.seed_start + i}": {"s": tr.s[i]} for i in range(k)}, ref,
                           f"{args.trajectory}, {args.plant} plant, first {k} seeds",
                           os.path.join(args.out, "paths_3d.png"))

    pd.set_option("display.width", 160)
    print(summary.set_index("metric").round(5).to_string())
    print(f"\n{args.seeds} seeds in {wall:.1f} s ({args.seeds / wall:.2f} seeds/s; first batch incl. compile "
          f"{compile_s:.1f} s); diverged: {config['n_diverged']}")
    if errs.size:
        print(f"ProxSuite check: {errs.size} QPs, max err {errs.max():.2e}, p99 {np.quantile(errs, 0.99):.2e}, "
              f"{qp_check['n_over_tolerance']} over {tol:g}")
    warn = []
    if config["n_diverged"]:
        warn.append(f"{config['n_diverged']} seeds diverged (excluded from the summary)")
    if per_seed.state_limit_relaxed_steps.sum():
        warn.append(f"{int(per_seed.state_limit_relaxed_steps.sum())} QP steps relaxed state limits")
    if per_seed.qp_not_converged_steps.sum():
        warn.append(f"{int(per_seed.qp_not_converged_steps.sum())} QP steps did not converge")
    if qp_check["n_over_tolerance"]:
        warn.append(f"{qp_check['n_over_tolerance']} QPs differ from ProxSuite by more than {tol:g}")
    for w in warn:
        print(f"warning: {w}", file=sys.stderr)
    print(f"outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
