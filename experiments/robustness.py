"""Margin study: the fraction of seeds that lose the path against the size of the plant's model error.

For each controller (paper: Algorithm 1 as published; innerloop: an inner velocity loop around
the dynamic inversion; attitude: innerloop plus attitude and rate weights in the MPC cost; dob:
innerloop plus a disturbance observer that cancels the estimated model residual), each
coefficient group (all, added_mass, linear_damping, quadratic_damping, restoring) and each error
size e, runs --seeds seeds through the Monte Carlo engine (montecarlo.run_batch). Seed i draws its
disturbance and plant scale factors 1 + e U (U ~ U(-1, 1) per coefficient of the group) from
fold_in(key(base), i), the same U at every e. A seed is lost when its cross-track error exceeds
--loss-threshold after the 5 s start-up, or its state leaves the sane envelope (non-finite,
|pitch| near pi/2). Error 0 is the nominal plant for every group: run once per controller.

Outputs in --out: margin.csv (controller, group, error, n_seeds, lost_fraction and its 95 % Wilson
score interval, median time to loss over the lost seeds, median per-seed mean cross-track error over
the seeds that kept the path), per_seed.csv (a lost run stops at the end of the 20-step chunk where
it was lost: its mean and max error are over the steps it ran), config.json (options, versions,
seconds per seed per controller, the ProxSuite check), margin.png; with --mechanism-only just
lost_seed_attitude.png and mechanism.csv: one run per controller (--disturbance, seed --base-seed,
--steps, default the whole trajectory) on a plant whose --mechanism-coefficients (default: every
added-mass and damping coefficient) are multiplied by --mechanism-scale. --timing-only times one
seed per controller through the engine, the controllers interleaved, --timing-repeats times (compile
excluded): timing.csv.

    python experiments/robustness.py                      # the default study: 4 x (1 + 10) x 100 runs
    python experiments/robustness.py --groups added_mass,linear_damping,quadratic_damping,restoring  # by group
    python experiments/robustness.py --seeds 4 --errors 0,0.05 --steps 60   # a quick look
    python experiments/robustness.py --mechanism-only --disturbance none   # the mechanism figure
"""

from __future__ import annotations

import os
import sys
import time

from auvjax import cli, params  # plain Python: validation runs before JAX is imported

TOOL = "robustness"
GROUPS = ("all", "added_mass", "linear_damping", "quadratic_damping", "restoring")  # robustness.GROUPS
ERRORS = "0,0.005,0.01,0.02,0.05,0.1,0.2,0.3,0.5,0.7,0.9"
MECHANISM_PLOT_S = 30.0  # the mechanism figure shows the first 30 s
OUTPUTS = ("margin.csv", "per_seed.csv", "qp_check.csv", "config.json", "margin.png")


def build_parser():
    p = cli.script_parser(__doc__, defaults=True, help_position=32, derived=("held_error", "mechanism_names"))
    cli.add_study_options(p, ("seeds", "base_seed"), seeds=100, seeds_help="seeds per (controller, group, error) point")
    p.add_argument("--errors", default=ERRORS, help="comma-separated relative error sizes e (fractions in [0, 1))")
    p.add_argument("--groups", default="all",
                   help="comma-separated coefficient groups (any --param-error group of monte_carlo.py); "
                        "'all' = added mass, damping and restoring")
    p.add_argument("--held", default="none",
                   help="errors held at every point, the nominal one included: a --param-error spec of "
                        "monte_carlo.py (offsets such as cob_offset=0.01 in metres), or 'rigid_body' for "
                        f"the rigid body at measurement accuracy ({params.RIGID_BODY})")
    p.add_argument("--controllers", default=",".join(cli.MARGIN_CONTROLLERS),
                   help=f"comma-separated controller variants, from {', '.join(cli.CONTROLLERS)}")
    cli.add_study_options(p, ("loss_threshold",))
    p.add_argument("--inner-gain", type=float, default=10.0, help="K (1/s) of the inner velocity loop")
    p.add_argument("--obs-gain", type=float, default=2.0,
                   help="dob and dob_attitude: disturbance-observer bandwidth L (1/s) per axis")
    p.add_argument("--q-att", type=float, default=1.0,
                   help="attitude and dob_attitude: weight on roll, pitch, yaw error")
    p.add_argument("--q-rate", type=float, default=1.0, help="attitude and dob_attitude: weight on the angular rates")
    cli.add_study_options(p, ("trajectory", "disturbance", "plant", "vehicle", "dtype", "qp_iters"))
    p.add_argument("--dense-qp", action="store_true",
                   help="solve every QP with the generic dense path (attitude and dob_attitude always do: their H "
                        "depends on the attitude); default: the structured constant-H path where it applies")
    cli.add_study_options(p, ("steps",))
    g = p.add_argument_group("hardware (docs/thrusters.md)")
    cli.add_study_options(g, cli.HARDWARE)
    p.add_argument("--batch-size", type=int, default=50, help="seeds per compiled batch")
    p.add_argument("--check", default="1",
                   help="ProxSuite check of every QP of those of the first K seeds of each point that kept the "
                        "path (a lost run's QPs are flagged relaxed or not converged), 'all' or 'none'")
    p.add_argument("--mechanism-only", action="store_true",
                   help="only the mechanism figure and mechanism.csv: one run per controller on a plant whose "
                        "--mechanism-coefficients are multiplied by --mechanism-scale")
    p.add_argument("--mechanism-scale", type=float, default=1.05, help="plant scale factor of --mechanism-only")
    p.add_argument("--mechanism-coefficients", default="added_mass,damping",
                   help="comma-separated groups or coefficient names scaled in --mechanism-only")
    p.add_argument("--timing-only", action="store_true",
                   help="only timing.csv: seconds per seed of each controller (nominal plant, interleaved repeats, "
                        "median, compile excluded)")
    p.add_argument("--timing-repeats", type=int, default=5, help="repeats of --timing-only")
    p.add_argument("--timing-error", type=float, default=0.0,
                   help="--timing-only plant: uniform error of this size on every coefficient (group 'all'), "
                        "seed r's draw in repeat r")
    cli.add_devices_option(p)
    cli.add_out_options(p, default=os.path.join("results", "robustness"), resume=True,
                        help_out="output folder; finished batches are kept in <out>/batches/ until the run ends")
    p.add_argument("--no-figures", action="store_true", help="skip margin.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p



def validate(a):
    """Every check before any work or file (one line on stderr, exit 2); returns (errors, groups, controllers)."""
    cli.check_study_options(a)
    errors = []
    for x in cli.name_list("--errors", a.errors):
        try:
            e = float(x)
        except ValueError:
            raise cli.UsageError(f"--errors items must be numbers in [0, 1), got {x!r}") from None
        if not 0.0 <= e < 1.0:
            raise cli.UsageError(f"--errors items must be numbers in [0, 1), got {x!r}")
        errors.append(e)
    if len(set(errors)) != len(errors):
        raise cli.UsageError(f"--errors must not repeat a value, got {a.errors!r}")
    groups = cli.name_list("--groups", a.groups, tuple(params.GROUPS))
    a.held_error = cli.param_error(params.RIGID_BODY if a.held.strip() == "rigid_body" else a.held, "--held")
    controllers = cli.name_list("--controllers", a.controllers, cli.CONTROLLERS)
    cli.number("--inner-gain", a.inner_gain, lo=0.0, hi=40.0, lo_open=True)  # 2 substeps / T (RK4 stability)
    cli.number("--obs-gain", a.obs_gain, lo=0.0, hi=40.0, lo_open=True)  # 2 substeps / T (RK4 stability)
    cli.number("--q-att", a.q_att, lo=0.0)
    cli.number("--q-rate", a.q_rate, lo=0.0)
    cli.int_range("--batch-size", a.batch_size, 1, cli.MAX_BATCH)
    cli.int_range("--cpu-devices", a.cpu_devices, 0, 256)
    cli.count_or_all("--check", a.check)
    cli.number("--mechanism-scale", a.mechanism_scale, lo=0.0, hi=10.0, lo_open=True)
    cli.int_range("--timing-repeats", a.timing_repeats, 1, 1000)
    cli.number("--timing-error", a.timing_error, lo=0.0, hi=0.99)
    if a.mechanism_only and a.timing_only:
        raise cli.UsageError("--mechanism-only and --timing-only: give one of them")
    items = cli.name_list("--mechanism-coefficients", a.mechanism_coefficients)
    bad = [x for x in items if x not in params.GROUPS and x not in params.PERTURBABLE]
    if bad:
        raise cli.UsageError(f"--mechanism-coefficients: unknown {', '.join(map(repr, bad))}; groups: "
                             f"{', '.join(params.GROUPS)}, or coefficient names ({', '.join(params.PERTURBABLE)})")
    a.mechanism_names = [n for n, _ in params.parse_param_error(",".join(f"{x}=0" for x in items))]
    return sorted(errors), groups, controllers


def sim_config(a, controller):
    """(SimConfig, vehicle) of one controller."""
    from auvjax import controllers

    law = controllers.named(controller, inner_gain=a.inner_gain, q_att=a.q_att, q_rate=a.q_rate, obs_gain=a.obs_gain)
    return cli.study_config(a, qp_structure=not a.dense_qp, controller=law)


def mc_config(a, controller, names):
    """The margin study's ``MCConfig`` of one controller: a run stops once lost (``MCConfig.stop_when_lost``),
    so its loss and time to loss are the full run's."""
    from auvjax import montecarlo

    sim, vehicle = sim_config(a, controller)
    return montecarlo.MCConfig(sim=sim, param_error=names, loss_threshold_m=a.loss_threshold, vehicle=vehicle,
                               loss_after_s=cli.loss_after_s(a), stop_when_lost=True)


def mechanism(a, controllers):
    """One run per controller on the x --mechanism-scale plant: the evidence figure and its numbers."""
    import jax
    import numpy as np
    import pandas as pd

    from auvjax import closedloop, disturbances, io, metrics, model, montecarlo, plots
    nominal = sim_config(a, controllers[0])[1]
    plant = nominal._replace(**{n: a.mechanism_scale * getattr(nominal, n) for n in a.mechanism_names})
    dist = disturbances.parse(a.disturbance)
    runs, rows, residual = {}, [], {}
    n_err = jax.jit(jax.vmap(lambda s, v: (model.N(nominal, s, v) - model.N(plant, s, v))[3:]))
    for c in controllers:
        tr = closedloop.simulate(sim_config(a, c)[0], plant, nominal, dist, jax.random.key(a.base_seed))
        lost, ttl = montecarlo.loss(tr, a.loss_threshold)
        st = metrics.stats(tr.cte, tr.t)
        residual[c] = np.asarray(n_err(tr.s, tr.v))
        tr = jax.tree.map(np.asarray, tr)
        runs[c] = tr
        rows.append(dict(controller=c, coefficients=a.mechanism_coefficients, plant_scale=a.mechanism_scale,
                         disturbance=a.disturbance,
                         steps=tr.t.size, lost=bool(lost),
                         time_to_loss_s=float(ttl), cte_mean_m=float(st.mean), cte_max_m=float(st.max),
                         roll_abs_max_rad=float(np.abs(tr.s[:, 3]).max()),
                         pitch_abs_max_rad=float(np.abs(tr.s[:, 4]).max()),
                         rate_abs_max_rad_s=float(np.abs(tr.v[:, 3:]).max()),
                         tau_force_abs_max_n=float(np.abs(tr.tau[:, :3]).max()),
                         tau_moment_abs_max_nm=float(np.abs(tr.tau[:, 3:]).max()),
                         relaxed_steps=int(tr.qp_relaxed.sum())))
    os.makedirs(a.out, exist_ok=True)
    io.write_csv(pd.DataFrame(rows), os.path.join(a.out, "mechanism.csv"))
    keep = {c: r.t <= MECHANISM_PLOT_S for c, r in runs.items()}
    first = {c: jax.tree.map(lambda x, k=keep[c]: x[k], r) for c, r in runs.items()}
    dname = "no" if a.disturbance == "none" else a.disturbance
    what = a.mechanism_coefficients.replace(",", " + ").replace("_", " ")
    plots.attitude_rates(first, f"{cli.tag(a.trajectory)}, {a.plant} plant, {what} x{a.mechanism_scale:g}, "
                                f"{dname} disturbance", os.path.join(a.out, "lost_seed_attitude.png"),
                         residual={c: residual[c][keep[c]] for c in runs})
    print(pd.DataFrame(rows).round(4).to_string(index=False))
    print(f"outputs in {a.out}/ (lost_seed_attitude.png, mechanism.csv)")
    return 0


def time_controllers(a, controllers):
    """Seconds per seed through ``montecarlo.run_batch`` (one seed, --timing-error on group 'all'), controllers
    interleaved."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import pandas as pd

    from auvjax import disturbances, io, montecarlo, robustness

    dist, key = disturbances.parse(a.disturbance), jax.random.key(a.base_seed)
    fns, compile_s = {}, {}
    for c in controllers:
        sim, vehicle = sim_config(a, c)
        cfg = montecarlo.MCConfig(sim=sim, param_error=robustness.PARAM_ERROR, vehicle=vehicle,
                                  loss_after_s=cli.loss_after_s(a))
        fr = jnp.asarray(robustness.fractions("all", a.timing_error), cfg.sim.dtype)
        t0 = time.perf_counter()
        fns[c] = montecarlo.run_batch.lower(cfg, dist, key, jnp.zeros(1, jnp.int32), fr).compile()
        compile_s[c] = time.perf_counter() - t0
        fns[c] = (fns[c], fr)
    times = {c: [] for c in controllers}
    for r in range(a.timing_repeats + 1):  # round 0 warms up
        for c in controllers:
            fn, fr = fns[c]
            t0 = time.perf_counter()
            jax.block_until_ready(fn(dist, key, jnp.asarray([r], jnp.int32), fr))
            if r:
                times[c].append(time.perf_counter() - t0)
    base = np.median(times[controllers[0]])
    rows = [dict(controller=c, steps=sim_config(a, c)[0].steps, plant_error=a.timing_error,
                 dense_qp=a.dense_qp, seconds_per_seed_median=np.median(t),
                 seconds_per_seed_min=np.min(t), seconds_per_seed_max=np.max(t), repeats=len(t),
                 ratio_to_first=np.median(t) / base, compile_s=compile_s[c], device=str(jax.devices()[0]),
                 jax=jax.__version__) for c, t in times.items()]
    os.makedirs(a.out, exist_ok=True)
    io.write_csv(pd.DataFrame(rows), os.path.join(a.out, "timing.csv"))
    print(pd.DataFrame(rows).drop(columns=["device", "jax"]).round(4).to_string(index=False))
    print(f"outputs in {a.out}/ (timing.csv)")
    return 0


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        errors, groups, controllers = validate(args)
        options = cli.options(args)
        out_state = cli.check_out(args.out, TOOL, options, cli.defaults(parser), overwrite=args.overwrite,
                                  resume=args.resume)
    cli.use_cpu_devices(args.cpu_devices)
    cli.compilation_cache()
    commit = cli.git_commit()  # the code this run starts with (HEAD may move while it runs)
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.mechanism_only:
        return mechanism(args, controllers)
    if args.timing_only:
        return time_controllers(args, controllers)

    from tqdm import tqdm

    from auvjax import check, disturbances, io, robustness, runstore

    names = robustness.param_error(groups, args.held_error)
    configs = {c: mc_config(args, c, names) for c in controllers}
    tol = check.TOLERANCE[args.dtype]
    n_check = cli.checked_seeds(args.check, args.seeds)
    store = runstore.RunStore.open(args.out, TOOL, options, outputs=OUTPUTS, resume=out_state.resume)
    n_points = len({tuple(robustness.fractions(g, e, args.held_error, names)) for g in groups for e in errors})
    bar = tqdm(total=len(controllers) * n_points * args.seeds, unit="run", disable=args.quiet, desc="margin",
               smoothing=0.05)
    t0 = time.time()
    m = robustness.run_margin(configs, groups, errors, disturbances.parse(args.disturbance),
                              jax.random.key(args.base_seed), args.seeds, args.batch_size, n_check, tol=tol,
                              store=store, saved=store.completed() if out_state.resume else (), progress=bar.update,
                              held=args.held_error)
    bar.close()
    vehicle = configs[controllers[-1]].vehicle  # the nominal model (every controller's is the same)
    config = run_record(args, options, commit, vehicle, m, time.time() - t0, groups, tol)
    io.write_csv(m.margin, os.path.join(args.out, "margin.csv"))
    io.write_csv(m.per_seed, os.path.join(args.out, "per_seed.csv"))
    io.write_csv(m.qp_check, os.path.join(args.out, "qp_check.csv"))
    io.write_json(config, os.path.join(args.out, "config.json"))
    if not args.no_figures:
        from auvjax import plots

        plots.margin(m.margin, figure_title(args), os.path.join(args.out, "margin.png"))
    store.finish()
    report(args, m, config)
    return 0


def figure_title(a) -> str:
    """The margin figure's title: vehicle, path, disturbance, plant, hardware where not ideal, seeds."""
    parts = [cli.tag(a.vehicle), cli.tag(a.trajectory), f"{a.disturbance} disturbance", f"{a.plant} plant"]
    if str(a.time_scale) not in ("1", "1.0"):
        parts.append(f"time scale {a.time_scale}")
    if a.actuators != "ideal":
        parts += [f"{a.actuators} ({a.allocation})", *cli.thruster_tags(vars(a))]
    if a.sensors != "perfect":
        parts.append(", ".join([f"sensors {cli.tag(a.sensors)}", *cli.filter_tags(vars(a))]))
    if a.held != "none":
        parts.append(f"held {a.held}")
    return ", ".join(parts) + f", {a.seeds} seeds per point"


def run_record(a, options, commit, vehicle, m, wall, groups, tol):
    """config.json: the options, provenance, pace, definitions and the ProxSuite check's totals."""
    q = m.qp_check
    if len(q):  # error 0 is one run per controller, reported for every group: its QPs counted once
        q = q[(q.error != 0) | (q.group == groups[0])]
    n_qps = int(q.n_qps.sum()) if len(q) else 0
    qp_check = dict(n_qps=n_qps, max_err=float(q.max_err.max()) if n_qps else None,
                    n_over_tolerance=int(q.n_over_tolerance.sum()) if len(q) else 0, tolerance=tol)
    if "n_alloc_qps" in q:  # thrusters: n_qps counts the MPC's and the allocation's QPs
        qp_check["n_alloc_qps"] = int(q.n_alloc_qps.sum())
    held = {}
    if a.held_error:
        held = dict(held=dict(a.held_error), held_note="held at every point; *_offset names are absolute "
                    "errors (m) added to xB, yB, zB, the others relative")
    return dict(
        options=options, **cli.provenance(commit), vehicle=vehicle._asdict(), wall_s=wall,
        timing=m.timing, n_runs=m.n_runs,
        interval="Wilson score interval, 95 % (z = 1.959964), of the lost fraction k / n",
        loss=f"cross-track error > {a.loss_threshold} m at any step with t >= 5 s, or state outside the envelope "
             f"(non-finite, |pitch| >= pi/2 - 1e-3, error >= 1 km)",
        error_zero="error 0 (nominal plant) is run once per controller and reported for every group",
        groups={g: list(params.GROUPS[g]) for g in groups}, qp_check=qp_check, **held)


def report(a, m, config):
    """The margin table, each controller's pace and the ProxSuite check."""
    import pandas as pd

    pd.set_option("display.width", 160)
    print(m.margin.round(4).to_string(index=False))
    for c, tm in m.timing.items():
        if tm["seconds_per_seed"] is not None:
            print(f"{c}: {tm['seconds_per_seed']:.3f} s per seed (first batch incl. compile "
                  f"{tm['first_batch_s_incl_compile']:.1f} s)")
    q, tol = config["qp_check"], config["qp_check"]["tolerance"]
    print(f"\n{m.n_runs} runs in {config['wall_s']:.1f} s; ProxSuite check: {q['n_qps']} QPs"
          + (f", max err {q['max_err']:.2e}, {q['n_over_tolerance']} over {tol:g}" if q["n_qps"] else ""))
    if q["n_over_tolerance"]:
        cli.warn(f"{q['n_over_tolerance']} QPs differ from ProxSuite by more than {tol:g} (qp_check.csv)")
    print(f"outputs in {a.out}/")


if __name__ == "__main__":
    sys.exit(main())
