"""Sensitivity of tracking to errors in the plant's hydrodynamic coefficients: oat, sobol, grad.
With the sensors in the loop (--sensors), oat and sobol also take each sensor's noise as a factor.

The dynamic plant uses scaled Table 1 coefficients, the controller and the dynamic inversion keep
Table 1. Every design point runs over the same disturbance seeds (common random numbers) through
the Monte Carlo engine. The output studied is J, the mean over seeds of the per-seed mean
cross-track error after 5 s, where a seed that lost the path (cross-track error above
--loss-threshold after 5 s, or diverged) counts as the threshold; the lost fraction is reported
beside every value (docs/sensitivity.md).

  oat    one parameter (coefficient or group) at a time over a grid of scales -> oat.csv,
         oat_tornado.csv, oat_curves.png, oat_tornado.png
  sobol  first-order and total Sobol indices of log J (SALib) -> sobol.csv, sobol_sample.csv, sobol.png
  grad   d J / d scale by jax.jacfwd through the closed loop, against central finite differences
         -> gradients.csv, gradients.png

Each also writes <subcommand>_config.json (options, versions, timings). Examples:

    python experiments/sensitivity.py oat
    python experiments/sensitivity.py sobol
    python experiments/sensitivity.py grad
    python experiments/sensitivity.py oat --params X_dvx,damping --points 5 --seeds 4 --steps 40
    python experiments/sensitivity.py oat --params sensor_noise,noise_fix --sensors default --controller dob
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from auvjax import cli  # no JAX: bad options fail fast

KINEMATIC_MSG = ("--plant kinematic: the kinematic plant applies the commanded velocity directly and uses no "
                 "hydrodynamic coefficient, so every sensitivity is zero; use --plant dynamic")
DEFAULTS = {  # per subcommand: seeds, params
    "oat": dict(seeds=100, params="default"),
    "sobol": dict(seeds=16, params="damping"),  # docs/sensitivity.md: why not all 23 with the paper controller
    "grad": dict(seeds=16, params="all"),
}


def _common(p, cmd):
    d = DEFAULTS[cmd]
    cli.add_study_options(p, ("seeds", "base_seed"), seeds=d["seeds"],
                          seeds_help="disturbance seeds, the same at every design point (common random numbers)")
    p.add_argument("--params", default=d["params"],
                   help="comma-separated coefficients and groups (added_mass, linear_damping, quadratic_damping, "
                        "damping, mass, buoyancy, cob, restoring, all), and with sensors in the loop (--sensors) "
                        "sensor-noise factors (noise_dvl, noise_ahrs, noise_gyro, noise_depth, noise_fix; "
                        "sensor_noise: all five), each scaling every error sigma of its sensor"
                        + (", not in grad" if cmd == "grad" else "") + "; "
                        + ("a group is one parameter scaled together; 'default': the 23 coefficients and the groups "
                           "added_mass, linear_damping, quadratic_damping, all" if cmd == "oat"
                           else "groups expand to one factor per coefficient"))
    cli.add_study_options(p, ("trajectory", "disturbance", "plant", "controller", "vehicle", "loss_threshold", "dtype",
                              "qp_iters", "steps"),
                          plant_help="dynamic (eqs 9-13); kinematic is refused (no coefficients)")
    g = p.add_argument_group("hardware (docs/thrusters.md)")
    cli.add_study_options(g, cli.HARDWARE)
    p.add_argument("--batch-size", type=int, default=0,
                   help="closed-loop runs per compiled call (0: " + {
                       "oat": "all points of one parameter x all seeds", "sobol": "32 sample rows x all seeds",
                       "grad": "2 runs per coefficient, the number of finite-difference points"}[cmd] + ")")
    p.add_argument("--vector-width", type=int, default=cli.VECTOR_WIDTH,
                   help="runs vmapped together inside a batch (must divide --batch-size when given; the default "
                        "batch is padded to a multiple; docs/performance.md)")
    if cmd != "grad":
        p.add_argument("--full-runs", action="store_true",
                       help="simulate a run to its end after it lost the path (default: skip the rest once "
                            "lost, montecarlo.MCConfig.stop_when_lost; a lost run counts as the threshold either way, "
                            "and 'diverged' then counts only divergence by the time of the loss)")
    cli.add_devices_option(p)
    p.add_argument("--out", default=os.path.join("results", "sensitivity"),
                   help="output folder (the three subcommands write different files into it)")
    p.add_argument("--resume", action="store_true",
                   help=f"continue the killed {cmd} run in --out from its saved batches (same options only; in "
                        f"<out>/{cmd}_run/ while the run lasts" + (", the AD gradient computed again" if cmd == "grad"
                                                                   else "") + "); starts it if there is none")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser():
    f = argparse.ArgumentDefaultsHelpFormatter

    def fmt(prog):
        return f(prog, max_help_position=30)

    top = cli.script_parser(__doc__, config=False)
    sub = top.add_subparsers(dest="cmd", required=True, metavar="{oat,sobol,grad}", parser_class=cli.ArgumentParser)
    oat = sub.add_parser("oat", formatter_class=fmt, help="one at a time over a grid of scales",
                         description="One parameter at a time: every grid scale x every seed; oat.csv, tornado.")
    _common(oat, "oat")
    oat.add_argument("--range", type=float, default=0.5, help="grid from 1 - RANGE to 1 + RANGE (0.5: -50..+50 %%)")
    oat.add_argument("--points", type=int, default=11, help="grid points (odd, so that 1.0 is on the grid)")
    sob = sub.add_parser("sobol", formatter_class=fmt, help="global Sobol indices (SALib)",
                         description="Sobol first-order and total indices of log J with SALib (Saltelli scheme on "
                                     "a scrambled Sobol' sequence, first and total order): N (D + 2) sample rows, "
                                     "each run over every seed. Default factors: the 12 damping coefficients (with the "
                                     "paper's controller +-30 % added-mass or restoring errors lose the path in "
                                     "nearly every run; docs/sensitivity.md).")
    _common(sob, "sobol")
    sob.add_argument("--bound", type=float, default=0.3, help="uniform relative error +-BOUND on every factor")
    sob.add_argument("--n-base", type=int, default=128,
                     help="SALib base sample size N (a power of 2): N (D + 2) rows; 12 factors: 1792 rows")
    sob.add_argument("--sample-seed", type=int, default=0, help="seed of the Sobol' scrambling and of the bootstrap")
    sob.add_argument("--resamples", type=int, default=1000, help="bootstrap resamples for the 95 %% intervals")
    grd = sub.add_parser("grad", formatter_class=fmt, help="AD gradients through the closed loop vs finite differences",
                         description="dJ/d(scale) at Table 1 by jax.jacfwd through the closed loop (QP included), "
                                     "checked against central differences by the same engine as oat and sobol.")
    _common(grd, "grad")
    grd.add_argument("--fd-step", type=float, default=1e-6,
                     help="relative step h of the central differences (small: stay on the nominal smooth piece)")
    grd.add_argument("--fd-step-coarse", type=float, default=1e-2,
                     help="a second, coarse central difference (secant over +-h) for how far the slope holds; 0: none")
    return top


def validate(p, a):
    """Every check before any work or any file: one line on stderr, exit 2."""
    with cli.usage_errors(p):
        cli.check_study_options(a)
        if a.plant == "kinematic":
            raise cli.UsageError(KINEMATIC_MSG)
        cli.int_range("--batch-size", a.batch_size, 0, cli.MAX_BATCH)
        cli.int_range("--cpu-devices", a.cpu_devices, 0, 256)
        cli.int_range("--vector-width", a.vector_width, 1, cli.MAX_BATCH)
        if a.batch_size and a.batch_size % a.vector_width:
            raise cli.UsageError(f"--vector-width must divide --batch-size ({a.batch_size}), got {a.vector_width}")
        if a.cmd == "oat":
            cli.number("--range", a.range, 0.0, 1.0, lo_open=True)
            if a.range >= 1.0:
                raise cli.UsageError(f"--range must be below 1 (scales stay positive), got {a.range!r}")
            cli.int_range("--points", a.points, 3, 1001)
            if a.points % 2 == 0:
                raise cli.UsageError(f"--points must be odd (the nominal scale 1.0 on the grid), got {a.points}")
        if a.cmd == "sobol":
            cli.number("--bound", a.bound, 0.0, 1.0, lo_open=True)
            if a.bound >= 1.0:
                raise cli.UsageError(f"--bound must be below 1 (scales stay positive), got {a.bound!r}")
            cli.int_range("--n-base", a.n_base, 2, 2**20)
            if a.n_base & (a.n_base - 1):
                raise cli.UsageError(f"--n-base must be a power of 2 (Sobol' sequence balance), got {a.n_base}")
            cli.int_range("--sample-seed", a.sample_seed, 0, 2**31 - 1)
            cli.int_range("--resamples", a.resamples, 10, 100_000)
        if a.cmd == "grad":
            cli.number("--fd-step", a.fd_step, 0.0, 0.5, lo_open=True)
            cli.number("--fd-step-coarse", a.fd_step_coarse, 0.0, 0.5)
        cli.check_out(a.out, f"sensitivity {a.cmd}", cli.options(a))
        cli.check_out(run_dir(a), f"sensitivity {a.cmd}", cli.options(a), overwrite=not a.resume, resume=a.resume)
        from auvjax import sensitivity  # JAX: only for the checks that need its tables

        try:
            prm = sensitivity.parameters(a.params, expand_groups=a.cmd != "oat")
        except ValueError as e:
            raise cli.UsageError(str(e)) from None
        if a.cmd == "sobol" and len(prm) < 2:
            raise cli.UsageError(f"--params: Sobol indices need at least 2 factors, got {a.params!r}")
        noise = [c for _, cs in prm for c in cs if c in sensitivity.NOISE]
        if noise and a.cmd == "grad":
            raise cli.UsageError(f"--params {noise[0]}: grad differentiates by plant coefficients only; use oat or "
                                 "sobol for sensor noise")
        if noise and a.sensors == "perfect":
            raise cli.UsageError(f"--params {noise[0]}: sensor noise needs the sensors in the loop (--sensors default "
                                 "or a sensors file), got --sensors perfect")
    return prm


def run_dir(a) -> str:
    """The run store of a design while it runs (``--resume``): <out>/<cmd>_run/ (run.json, batches/)."""
    return os.path.join(a.out, f"{a.cmd}_run")


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    prm = validate(parser, args)
    cli.use_cpu_devices(args.cpu_devices)
    cli.compilation_cache()
    commit = cli.git_commit()  # the code this run starts with (HEAD may move while it runs)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from tqdm import tqdm

    from auvjax import disturbances, io, montecarlo, runstore
    from auvjax import sensitivity as sens

    # oat, sobol: skip the rest of a lost run (its J is the threshold)
    sim, vehicle = cli.study_config(args)
    cfg = montecarlo.MCConfig(sim=sim, vector_width=args.vector_width, loss_threshold_m=args.loss_threshold,
                              vehicle=vehicle, loss_after_s=cli.loss_after_s(args),
                              stop_when_lost=not getattr(args, "full_runs", True))
    dist, key, seeds = disturbances.parse(args.disturbance), jax.random.key(args.base_seed), np.arange(args.seeds)
    names = [c for c, _ in prm]
    total = {"oat": len(prm) * args.points if args.cmd == "oat" else 0,
             "sobol": args.n_base * (len(names) + 2) if args.cmd == "sobol" else 0,
             "grad": 2 * len(names) * (1 + (args.fd_step_coarse > 0)) if args.cmd == "grad" else 0}[args.cmd]
    bar = tqdm(total=total * args.seeds, unit="run", disable=args.quiet, desc=args.cmd, smoothing=0.1)
    timer = sens.Timer(bar)
    store = runstore.RunStore.open(run_dir(args), f"sensitivity {args.cmd}", cli.options(args), resume=args.resume)
    saved = store.completed() if args.resume else ()
    if args.resume:
        print(f"--resume: {len(saved)} saved batches in {run_dir(args)}" if saved else
              f"--resume: no saved batches in {run_dir(args)}, starting the run", file=sys.stderr)
    kw = dict(timer=timer, store=store, saved=saved)
    t0 = time.time()
    if args.cmd == "oat":
        d = sens.run_oat(cfg, dist, key, seeds, prm, args.range, args.points, args.batch_size, **kw)
    elif args.cmd == "sobol":
        d = sens.run_sobol(cfg, dist, key, seeds, names, args.bound, args.n_base, args.sample_seed,
                           resamples=args.resamples, batch_size=args.batch_size, **kw)
    else:
        if not args.quiet:
            print(f"jax.jacfwd through the closed loop: {len(names)} tangents x {args.seeds} seeds ...",
                  file=sys.stderr)
        d = sens.run_grad(cfg, dist, key, seeds, names, args.fd_step, args.fd_step_coarse, args.batch_size, **kw)
    bar.close()
    wall = time.time() - t0
    print(d.text)
    os.makedirs(args.out, exist_ok=True)
    for name, table in d.tables.items():
        io.write_csv(table, os.path.join(args.out, name))
    if not args.no_figures:
        for name, draw in d.figures:
            draw(os.path.join(args.out, name))
    io.write_json(dict(options=cli.options(args), **cli.provenance(commit), vehicle=vehicle._asdict(), wall_s=wall,
                       loss_threshold_m=sens.loss_threshold(cfg), output=sens.OUTPUT, **timer.report(), **d.extra),
                  os.path.join(args.out, f"{args.cmd}_config.json"))
    store.finish(whole=True)
    report(args, timer.report(), wall, d.lost_fraction, sens.loss_threshold(cfg))
    return 0


def report(a, rep, wall, lost, threshold):
    per = rep["s_per_run_after_first_batch"]
    print(f"\n{a.cmd}: {rep['runs']} closed-loop runs in {wall:.1f} s (first batch incl. compile "
          f"{rep['first_batch_s_incl_compile'] or 0:.1f} s" + (f", then {per:.3f} s per run" if per else "") + ")")
    if a.cmd == "sobol" and lost > 0.9:
        cli.warn("most runs of the sample lost the path: log J is nearly constant and its indices describe loss, "
                 "not tracking; try a smaller --bound, fewer --params or another --controller")
    if lost > 0:
        cli.warn(f"{lost:.1%} of the runs lost the path (counted at {threshold:g} m in J, see lost_fraction)")
    print(f"outputs in {a.out}/")


if __name__ == "__main__":
    sys.exit(main())
