"""Benchmark: auvjax against the per-seed loop a user would otherwise write, and against the machine.

Scenario: raster (64), random disturbance (61), nominal plant, the paper's controller; kinematic and
dynamic plant. In one run, side by side:

- loop: ``auvjax.baseline`` (NumPy prediction and QP assembly + ProxSuite dense, warm-started from the
  previous step, seed after seed) on --loop-seeds seeds; it doubles as a cross-check: its cross-track
  error series are compared with auvjax's for the same seeds (``loop_vs_auvjax_cte`` in benchmark.json).
- auvjax (``montecarlo.run_batch``, one compiled call per batch; the batch split over the host devices, each
  device's share ``lax.map`` over vmaps of --vector-width seeds, ``MCConfig.vector_width``) in float64
  and float32, over --seeds-list at --batch-size ("auvjax" rows) and over
  --batch-sizes ("auvjax_batch_sweep" rows, seeds = max(batch size, --sweep-seeds)). compile_s is the
  AOT lower + compile of the batch program alone; after one untimed warm-up batch, wall_s is the run of
  all batches with the compiled program (``jax.block_until_ready``), the median of --repeats runs when
  one run takes under 5 s. qp_max_err: the largest infinity-norm difference from ProxSuite
  (``check.check_many`` on ``closedloop.qp_data_from_states``) over every QP of the first --check-seeds
  seeds of the configuration. The plant is nominal (a zero error on X_vx, see ``run_config``).
- proxsuite_check: the ProxSuite check of every QP of one batch of --check-batch seeds on its own, as the
  main job runs it (``mcstudy.check_runs``: the QPs of 4 runs at a time rebuilt in JAX as arrays, then
  ``check.check_many`` (one thread, see its docstring) warm-started at the JAX solution); QPs/s in the table
  and benchmark.json, with the rebuild's share (``build_s``, timed apart).
- --check-rate-only: nothing else but ``check_rates``: every QP of --check-batch seeds (dynamic plant,
  nominal) rebuilt once, then on those same QPs, interleaved, the median of --repeats runs of each: a
  new ProxSuite object per QP (its ProxSuite part alone, the NumPy work done beforehand),
  ``check.check_many``, and ``mcstudy.check_runs`` (the rebuild included); QPs/s printed and written
  to <out>/check_rate.json.
- --hardware-only: nothing else but ``hardware_split``: the compiled closed loop's time per MPC step
  (best of --repeats, compile excluded) on the BlueROV2 Heavy, `dob`, raster at its feasible time scale,
  random disturbance, 16 lanes, --steps steps (100), with ideal actuators and with thrusters as pinv,
  allocation QP without and with the thrust-aware box, and the last without the MPC's fallback (its
  polished fraction is then the ADMM's own); ideal actuators and the allocation QP again with the default
  sensors and the filter in the loop; printed and written to <out>/hardware_split.json.
- main_check_all / main_check_none: ``experiments/monte_carlo.py --check all`` and ``--check none``, end
  to end in subprocesses at --main-seeds seeds (its defaults otherwise); the overhead ratio all / none.
- roofline: this CPU's rate for a shared matrix times a batch, (S, 60) x (60, 60), float64 and float32,
  S = --roofline-width, measured in this run; and the structured QP path's ADMM iteration on S QPs of
  a recorded run (``structure.operators``, no polish, fixed iterations; the time of 120 minus 20
  iterations). Flops of one ADMM iteration (``qp.solve``'s body with ``structure.operators``): the four
  products with small shared constants, M (20x20) times (20x3), P = [T Lw; L1] (20x10) times (10x6), P'
  times (20x6) and M' times (20x3): 2 (1200 + 1200 + 1200 + 1200) = 9,600, plus elementwise work counted
  as 3,600 (about 20 operations per variable and per row, n = 60, m = 100, and the 3x3 per-mode
  algebra): 13,200 flops per QP and iteration. The achieved rate is reported as a fraction of the
  measured GEMM rate (which the small products, far from a GEMM's shape, cannot reach).

Each auvjax configuration runs in its own subprocess (peak RSS per configuration: the process's VmHWM);
--in-process (implied by --quick) runs them in this process, where peak RSS is the process's high-water
mark so far. Writes <out>/benchmark.csv (columns ``COLUMNS``), <out>/benchmark.json (configuration,
versions, device, roofline, check rates, cross-check) and <out>/benchmark.png.

    python experiments/benchmark.py            # the full benchmark
    python experiments/benchmark.py --quick    # a reduced version (minutes)
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

from auvjax import cli  # plain Python: validation runs before JAX is imported

COLUMNS = ("method", "plant", "dtype", "seeds", "batch_size", "qp_iters", "wall_s", "compile_s", "seeds_per_s",
           "speedup_vs_loop", "qp_max_err", "peak_rss_mib")
PARTS = ("loop", "auvjax", "batch", "check", "main", "roofline")
FLOPS_GEMM = 2 * (1200 + 1200 + 1200 + 1200)  # the four shared-matrix products of one ADMM iteration
FLOPS_ELEMENTWISE = 3600
FLOPS_ITER = FLOPS_GEMM + FLOPS_ELEMENTWISE
HERE = os.path.dirname(os.path.abspath(__file__))
QUICK = dict(seeds_list="16,64", batch_size=16, batch_sizes="16", sweep_seeds=16, loop_seeds=1, check_seeds=1,
             check_batch=8, main_seeds=8, plants="dynamic", roofline_width=256, repeats=1)


def _ints(option, text, lo, hi):
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise cli.UsageError(f"{option} must be a comma-separated list of integers, got {text!r}") from None
    if not vals:
        raise cli.UsageError(f"{option} must list at least one integer, got {text!r}")
    for v in vals:
        cli.int_range(option, v, lo, hi)
    return vals


def build_parser():
    p = cli.script_parser(__doc__, prog="benchmark.py", defaults=True, help_position=30)
    p.add_argument("--quick", action="store_true",
                   help=f"reduced run (minutes): in-process, defaults {QUICK} unless given")
    p.add_argument("--device", default="cpu", help="cpu or gpu (jax's GPU backend; exit 2 if there is none)")
    p.add_argument("--out", default="results", help="output folder")
    p.add_argument("--plants", default=None, help="comma-separated: kinematic,dynamic (default both)")
    p.add_argument("--dtypes", default="float64,float32", help="comma-separated: float64,float32")
    p.add_argument("--seeds-list", default=None, help="seed counts of the 'auvjax' rows (default 100,1000,10000)")
    p.add_argument("--batch-size", type=int, default=None, help="batch size of the seed sweep (default 256)")
    p.add_argument("--batch-sizes", default=None,
                   help="batch sizes of the batch sweep (default 1,4,16,64,256,1024,4096)")
    p.add_argument("--sweep-seeds", type=int, default=None, help="seeds per batch-sweep row, at least the batch (256)")
    p.add_argument("--loop-seeds", type=int, default=None, help="seeds run by the NumPy + ProxSuite loop (3)")
    p.add_argument("--check-seeds", type=int, default=None, help="seeds per configuration whose QPs are checked (2)")
    p.add_argument("--check-batch", type=int, default=None, help="seeds of the stand-alone ProxSuite check (32)")
    p.add_argument("--main-seeds", type=int, default=None, help="seeds of the monte_carlo.py comparison (64)")
    p.add_argument("--roofline-width", type=int, default=None, help="S of the (S, 60) x (60, 60) roofline (1024)")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per configuration when one is short (3)")
    p.add_argument("--qp-iters", type=int, default=100, help="ADMM iteration budget per warm-started QP")
    p.add_argument("--vector-width", type=int, default=16,
                   help="seeds vmapped together on a device; a batch's share of a device is lax.map over such "
                        "chunks (the largest width up to this that divides it); 0: the share is one vmap")
    p.add_argument("--parts", default=",".join(PARTS), help=f"what to run, comma-separated from {','.join(PARTS)}")
    p.add_argument("--check-rate-only", action="store_true",
                   help="only the ProxSuite check's rates on the QPs of --check-batch seeds (check_rate.json)")
    p.add_argument("--hardware-only", action="store_true",
                   help="only the loop's time per step with and without thrusters and sensors (hardware_split.json)")
    cli.add_devices_option(p)
    p.add_argument("--in-process", action="store_true", help="run configurations in this process (no per-config RSS)")
    p.add_argument("--steps", type=int, default=None, help=argparse.SUPPRESS)  # tests: shorter runs
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # internal: one configuration as JSON
    return p


def validate(a):
    """All checks before any work or file (no JAX import); fills the defaults; raises cli.UsageError."""
    cli.choice("--device", a.device, ("cpu", "gpu"))
    defaults = dict(seeds_list="100,1000,10000", batch_size=256, batch_sizes="1,4,16,64,256,1024,4096",
                    sweep_seeds=256, loop_seeds=3, check_seeds=2, check_batch=32, main_seeds=64,
                    plants="kinematic,dynamic", roofline_width=1024, repeats=3)
    for k, v in defaults.items():
        if getattr(a, k) is None:
            setattr(a, k, QUICK[k] if a.quick and k in QUICK else v)
    if a.quick:
        a.in_process = True
    a.plant_list = cli.name_list("--plants", a.plants, cli.PLANTS)
    a.dtype_list = cli.name_list("--dtypes", a.dtypes, cli.DTYPES)
    a.part_list = cli.name_list("--parts", a.parts, PARTS)
    a.seeds_vals = _ints("--seeds-list", a.seeds_list, 1, 1_000_000)
    a.batch_vals = _ints("--batch-sizes", a.batch_sizes, 1, cli.MAX_BATCH)
    cli.int_range("--batch-size", a.batch_size, 1, cli.MAX_BATCH)
    cli.int_range("--cpu-devices", a.cpu_devices, 0, 256)
    cli.int_range("--sweep-seeds", a.sweep_seeds, 1, 1_000_000)
    cli.int_range("--loop-seeds", a.loop_seeds, 0, 10_000)
    cli.int_range("--check-seeds", a.check_seeds, 0, 10_000)
    cli.int_range("--check-batch", a.check_batch, 1, 100_000)
    cli.int_range("--main-seeds", a.main_seeds, 1, 1_000_000)
    cli.int_range("--roofline-width", a.roofline_width, 1, 1_000_000)
    cli.int_range("--repeats", a.repeats, 1, 100)
    cli.int_range("--qp-iters", a.qp_iters, 1, cli.MAX_QP_ITERS)
    cli.int_range("--vector-width", a.vector_width, 0, cli.MAX_BATCH)
    if a.steps is not None:
        cli.int_range("--steps", a.steps, 11, cli.MAX_STEPS)
    if a.out is None or not a.out:
        raise cli.UsageError(f"--out must be a folder path, got {a.out!r}")
    cli.writable_folder(a.out, "--out")


def _rss_mib():
    """Peak RSS of this process since its exec (VmHWM): getrusage's ru_maxrss of a spawned child also
    counts the parent's RSS at the fork, so it cannot give a per-configuration figure."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# runs a script as __main__ and writes its peak RSS (VmHWM) to a file: per-process RSS of monte_carlo.py
_RSS_WRAPPER = """
import runpy, sys
path, rss_file = sys.argv[1], sys.argv[2]
sys.argv = [path] + sys.argv[3:]
code = 0
try:
    runpy.run_path(path, run_name="__main__")
except SystemExit as e:
    code = e.code
peak = next(int(x.split()[1]) for x in open("/proc/self/status") if x.startswith("VmHWM:"))
open(rss_file, "w").write(str(peak / 1024.0))  # io: not an output (a scratch file the parent reads)
sys.exit(code)
"""


def _setup_jax(device):
    """Import JAX on the requested backend; None when that backend is missing."""
    if device == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    jax.config.update("jax_enable_x64", True)
    if device == "gpu":
        try:
            devs = jax.devices("gpu")
        except RuntimeError:
            devs = []
        if not devs:
            return None
        jax.config.update("jax_default_device", devs[0])
    return jax


def _sim(plant, dtype, steps, qp_iters):
    from auvjax import closedloop

    return closedloop.SimConfig(plant=plant, dtype=dtype, n_steps=steps, qp=closedloop.MPC_QP._replace(iters=qp_iters))


def run_config(spec: dict) -> dict:
    """One auvjax configuration: compile, timed runs, the ProxSuite check of a few seeds; a CSV row plus extras."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import closedloop, disturbances, mcstudy, montecarlo

    plant, dtype, seeds, bs = spec["plant"], spec["dtype"], spec["seeds"], spec["batch_size"]
    bs = min(bs, seeds)
    sim = _sim(plant, dtype, spec["steps"], spec["qp_iters"])
    # a zero error on one coefficient: the plant stays nominal (scale exactly 1.0), and the per-seed
    # scales are (1,) not (0,), which lax.map(batch_size > 1) cannot reshape (montecarlo, jax 0.10)
    # seeds split over the CPU's host devices (cli.use_cpu_devices) when the batch divides; each
    # device's share runs as lax.map over vmaps of --vector-width seeds (0: the share is one vmap)
    n_dev = montecarlo.devices_for(bs, 1, spec.get("cpu_devices", 1))
    share, w = bs // n_dev, spec.get("vector_width", 0) or bs // n_dev
    w = max(d for d in range(1, min(w, share) + 1) if share % d == 0)  # lax.map over chunks of w seeds
    cfg = montecarlo.MCConfig(sim=sim, vector_width=w, param_error=(("X_vx", 0.0),))
    dist, key = disturbances.parse("random"), jax.random.key(0)
    batches = list(montecarlo.batches(0, seeds, bs))
    if n_dev > 1:
        fn, sharding = montecarlo.sharded_batch(cfg, n_dev)
        put = lambda sd: jax.device_put(jnp.asarray(sd), sharding)  # noqa: E731
    else:
        fn, put = functools.partial(montecarlo.run_batch, cfg), jnp.asarray
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(dist, key, put(batches[0][0])).compile()
    compile_s = time.perf_counter() - t0
    first = jax.block_until_ready(compiled(dist, key, put(batches[0][0])))  # warm-up, kept for checks
    walls = []
    for r in range(spec["repeats"]):
        t0 = time.perf_counter()
        for sd, _ in batches:
            jax.block_until_ready(compiled(dist, key, put(sd)))
        walls.append(time.perf_counter() - t0)
        if walls[0] >= 5.0:
            break
    wall = float(np.median(walls))
    extra = {"walls": walls, "vector_width": w, "devices": n_dev}
    n_check = min(spec["check_seeds"], batches[0][1])
    err = mcstudy.check_runs(sim, first, range(n_check))
    extra["qps_checked"] = int(n_check * sim.steps)
    extra["not_converged_steps"] = int(np.sum(np.asarray(first.not_converged_steps)))
    ref = spec.get("loop_cte")
    if ref and dtype == "float64" and plant in ref:
        traj = np.asarray(jax.vmap(sim.trajectory)(jnp.arange(sim.steps) * sim.mpc.T))
        loop = np.asarray(ref[plant])
        k = min(loop.shape[0], batches[0][1])
        cte = np.sqrt(np.sum((np.asarray(first.s)[:k, :, :3] - traj[None]) ** 2, axis=-1))
        extra["loop_vs_auvjax_cte"] = float(np.max(np.abs(cte - loop[:k])))
    if spec.get("check_batch"):
        # the check as the main job runs it: ``mcstudy.check_runs``, the QPs of CHECK_RUNS runs at a time
        # rebuilt in one JAX call and checked by ``check.check_many`` (the whole batch in one call holds every
        # dense [C; I] of the batch at once and spends its time touching fresh memory: docs/performance.md)
        k = min(spec["check_batch"], batches[0][1])
        n_piece = min(k, mcstudy.CHECK_RUNS)
        t0 = time.perf_counter()
        jax.block_until_ready(closedloop.qp_data_from_states(sim, first.s[:n_piece], first.v[:n_piece]))
        build_compile_s = time.perf_counter() - t0  # compiles the piece's shape
        t0 = time.perf_counter()
        for lo in range(0, k, mcstudy.CHECK_RUNS):
            hi = min(k, lo + mcstudy.CHECK_RUNS)
            jax.block_until_ready(closedloop.qp_data_from_states(sim, first.s[lo:hi], first.v[lo:hi]))
        t_build = time.perf_counter() - t0  # the rebuild alone, for the breakdown
        t0 = time.perf_counter()
        err_all = mcstudy.check_runs(sim, first, range(k))
        t_all = time.perf_counter() - t0
        extra["check"] = dict(seeds=k, qps=k * sim.steps, wall_s=t_all, build_s=t_build,
                              build_compile_s=build_compile_s, qps_per_s=k * sim.steps / t_all,
                              max_err=float(np.max(err_all)))
    row = dict(method=spec["method"], plant=plant, dtype=dtype, seeds=seeds, batch_size=bs,
               qp_iters=spec["qp_iters"], wall_s=wall, compile_s=compile_s, seeds_per_s=seeds / wall,
               speedup_vs_loop=float("nan"), qp_max_err=float(np.max(err)) if err.size else float("nan"),
               peak_rss_mib=_rss_mib())
    return dict(row=row, extra=extra)


def _run_worker_subprocess(spec, device):
    env = dict(os.environ)
    if device == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec),
                          "--device", device], stdout=subprocess.PIPE, text=True, env=env)
    text = p.stdout.read()
    p.stdout.close()
    status = p.wait()
    if status != 0:
        raise RuntimeError(f"configuration {spec['method']} {spec['plant']} {spec['dtype']} seeds={spec['seeds']} "
                           f"batch={spec['batch_size']} failed (wait status {status})")
    return json.loads(text.strip().splitlines()[-1])


def run_loop(plants, n_seeds, steps):
    """The NumPy + ProxSuite loop, seed after seed: CSV rows and each plant's cross-track error series."""
    import jax
    import numpy as np
    import proxsuite  # noqa: F401  the fastest SIMD build for the timed loop, before auvjax.check loads the generic one

    from auvjax import baseline, disturbances, montecarlo
    from auvjax.params import PAPER_MPC
    from auvjax.trajectories import RASTER

    steps = steps or RASTER.n_steps(PAPER_MPC.T)
    dist, key = disturbances.parse("random"), jax.random.key(0)
    d = [baseline.disturbance_series(dist, montecarlo.seed_keys(key, i).disturbance, steps) for i in range(n_seeds)]
    rows, ctes = [], {}
    for plant in plants:
        t0 = time.perf_counter()
        runs = [baseline.run_seed(d[i], plant) for i in range(n_seeds)]
        wall = time.perf_counter() - t0
        ctes[plant] = np.stack([r.cte for r in runs]).tolist()
        iters = float(np.mean([r.qp_iters.mean() for r in runs]))
        rows.append(dict(method="loop", plant=plant, dtype="float64", seeds=n_seeds, batch_size=1,
                         qp_iters=iters, wall_s=wall, compile_s=0.0, seeds_per_s=n_seeds / wall,
                         speedup_vs_loop=1.0, qp_max_err=float("nan"), peak_rss_mib=_rss_mib()))
    return rows, ctes


def roofline(width, dtypes, steps, qp_iters):
    """GEMM rate of (S, 60) x (60, 60) and the structured ADMM iteration's achieved rate, per dtype."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import closedloop, qp, structure

    out = {}
    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.standard_normal((60, 60)))[0]  # orthogonal: repeated products stay bounded
    sim64 = _sim("kinematic", "float64", steps, qp_iters)
    tr = closedloop.simulate(sim64, key=jax.random.key(0))  # states of a recorded run for realistic QPs
    idx = np.arange(width) % tr.s.shape[0]
    for dt in dtypes:
        jdt = jnp.dtype(dt)
        A = jnp.asarray(Q, jdt)
        X = jnp.asarray(rng.standard_normal((width, 60)), jdt)
        reps = max(10, min(2000, int(2e9 / (2 * width * 3600))))
        chain = jax.jit(lambda X, A, r=reps: jax.lax.fori_loop(0, r, lambda _, x: x @ A, X))
        jax.block_until_ready(chain(X, A))
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(chain(X, A))
            ts.append(time.perf_counter() - t0)
        gemm = 2 * width * 3600 * reps / min(ts)
        sim = _sim("kinematic", dt, steps, qp_iters)
        s = jnp.asarray(np.asarray(tr.s)[idx], jdt)
        v = jnp.asarray(np.asarray(tr.v_prev)[idx], jdt)
        k = jnp.asarray(idx)

        def solve(s, v, k, iters, sim=sim):
            st = qp.Settings(iters=iters, polish=False, early_exit=False)

            def one(s_, v_, k_):
                q = closedloop.build_qp(sim, s_, v_, k_)
                ops = structure.operators(sim.mpc, s_, st)
                n, m = q.f.shape[0], q.C.shape[0]
                warm = qp.Warm(jnp.zeros(n, s_.dtype), jnp.zeros(n, s_.dtype), jnp.zeros(m, s_.dtype))
                return qp.solve(q, st, warm, ops).x

            return jax.vmap(one)(s, v, k)

        times = {}
        for iters in (20, 120):
            f = jax.jit(lambda s, v, k, it=iters: solve(s, v, k, it))
            jax.block_until_ready(f(s, v, k))
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(f(s, v, k))
                ts.append(time.perf_counter() - t0)
            times[iters] = min(ts)
        per_iter = max(times[120] - times[20], 1e-12) / 100.0
        admm = FLOPS_ITER * width / per_iter
        out[dt] = dict(width=width, gemm_gflops=gemm / 1e9, admm_gflops=admm / 1e9, fraction=admm / gemm,
                       admm_us_per_qp_iter=per_iter / width * 1e6, flops_per_iter=FLOPS_ITER)
    return out


def hardware_split(steps, repeats, lanes=16):
    """Time per step of the compiled closed loop with ideal actuators and with thrusters, compile excluded."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import actuators, closedloop, disturbances, params, sensors, thrusters, trajectories

    p, mpc = params.read_vehicle("bluerov2_heavy")
    lay = thrusters.read_thrusters("bluerov2_heavy")
    traj = trajectories.time_scaled(trajectories.RASTER, thrusters.feasible_time_scale(p, lay, trajectories.RASTER))
    dist = disturbances.parse("random")
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(lanes))
    no_fallback = closedloop.MPC_QP._replace(fallback=False)
    qp_box = actuators.Actuators(lay, allocation="qp")
    plain = closedloop.MPC_QP
    sensed = sensors.load_sensors("default")
    configs = (("ideal", None, plain, None),
               ("pinv", actuators.Actuators(lay, allocation="pinv"), plain, None),
               ("qp, not thrust-aware", actuators.Actuators(lay, allocation="qp", thrust_aware=False), plain, None),
               ("qp, thrust-aware", qp_box, plain, None),
               ("qp, thrust-aware, no MPC fallback", qp_box, no_fallback, None),
               ("ideal, default sensors", None, plain, sensed),
               ("qp, thrust-aware, default sensors", qp_box, plain, sensed))
    rows = []
    for name, act, qps, sensing in configs:
        m = mpc if act is None else actuators.top_speed_mpc(act, p, mpc)
        sim = closedloop.SimConfig(mpc=m, trajectory=traj, controller="dob", plant="dynamic", n_steps=steps,
                                   actuators=act, qp=qps, sensing=sensing)
        run = jax.jit(jax.vmap(lambda k, c=sim: closedloop.simulate_traced(c, p, p, dist, k).qp_polished))
        polished = np.asarray(run(keys))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(keys))
            times.append(time.perf_counter() - t0)
        # with the fallback on its answers count as polished; without it, this is the ADMM's own share
        rows.append(dict(config=name, ms_per_step=1e3 * min(times) / steps, polished_fraction=float(polished.mean())))
    return dict(rows=rows, lanes=lanes, steps=steps, repeats=repeats, vehicle="bluerov2_heavy", controller="dob")


def check_rates(n_seeds, steps, qp_iters, repeats):
    """QPs/s of the ProxSuite check on the same QPs, each way the median of ``repeats`` interleaved runs."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import check, closedloop, disturbances, mcstudy, montecarlo

    sim = _sim("dynamic", "float64", steps, qp_iters)
    cfg = montecarlo.MCConfig(sim=sim, vector_width=min(16, n_seeds), param_error=(("X_vx", 0.0),))
    res = jax.block_until_ready(montecarlo.run_batch(cfg, disturbances.parse("random"), jax.random.key(0),
                                                     jnp.arange(n_seeds)))
    qps = [np.asarray(a) for a in closedloop.qp_data_from_states(sim, res.s, res.v)]
    x, relaxed = np.asarray(res.qp_x).reshape(-1, qps[1].shape[1]), np.asarray(res.qp_relaxed).reshape(-1)
    hard = np.flatnonzero(~relaxed)
    C_full, lo, hi = check.with_box(*qps[2:])
    z0 = check.active_duals(*qps, x)

    def per_qp_object():  # a new dense object, init and solve per QP (ProxSuite's part alone)
        for i in hard:
            check.solve_dense(qps[0][i], qps[1][i], C_full[i], lo[i], hi[i], x[i], eps=1e-12, max_iter=1000, z0=z0[i],
                              scale=False)

    ways = {"new ProxSuite object per QP": per_qp_object,
            "check_many": lambda: check.check_many(qps, x, relaxed, sim.qp.penalty),
            "check_runs (rebuild included)": lambda: mcstudy.check_runs(sim, res, range(n_seeds))}
    ways["check_runs (rebuild included)"]()  # compiles the rebuild
    walls = {k: [] for k in ways}
    for _ in range(repeats):
        for k, fn in ways.items():
            t0 = time.perf_counter()
            fn()
            walls[k].append(time.perf_counter() - t0)
    qps_per_s = {k: (hard.size if k.startswith("new") else x.shape[0]) / float(np.median(w)) for k, w in walls.items()}
    return dict(seeds=n_seeds, qps=int(x.shape[0]), relaxed=int(relaxed.sum()), repeats=repeats,
                cpu_count=os.cpu_count(), walls_s=walls, qps_per_s=qps_per_s)


def run_main_job(seeds, steps, device):
    """monte_carlo.py --check all vs --check none, end to end in subprocesses; rows and the ratio."""
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("all", "none"):
            out = os.path.join(tmp, mode)
            rss_file = os.path.join(tmp, f"rss_{mode}")
            cmd = [sys.executable, "-c", _RSS_WRAPPER, os.path.join(HERE, "monte_carlo.py"), rss_file,
                   "--seeds", str(seeds), "--check", mode,
                   "--batch-size", str(max(1, seeds // 4)), "--no-figures", "--quiet", "--out", out]
            if steps:
                cmd += ["--steps", str(steps)]
            env = dict(os.environ)
            if device == "cpu":
                env["JAX_PLATFORMS"] = "cpu"
            t0 = time.perf_counter()
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
            err = p.stderr.read()
            p.stderr.close()
            status = p.wait()
            wall = time.perf_counter() - t0
            if status != 0:
                raise RuntimeError(f"monte_carlo.py --check {mode} failed: {err.strip()[-300:]}")
            with open(os.path.join(out, "config.json")) as fh:
                conf = json.load(fh)
            with open(rss_file) as fh:
                rss = float(fh.read())
            qc = conf.get("qp_check") or {}
            rows[mode] = dict(method=f"main_check_{mode}", plant=conf["options"]["plant"],
                              dtype=conf["options"]["dtype"], seeds=seeds,
                              batch_size=conf["options"]["batch_size"], qp_iters=conf["options"]["qp_iters"],
                              wall_s=wall, compile_s=conf.get("first_batch_s_incl_compile") or float("nan"),
                              seeds_per_s=seeds / wall, speedup_vs_loop=float("nan"),
                              qp_max_err=qc.get("max_err") if qc.get("max_err") is not None else float("nan"),
                              peak_rss_mib=rss)
    return rows


def plan(args, parts, n_dev, loop_cte):
    """The benchmark's configurations: auvjax at each --seeds (part auvjax) and each --batch-sizes (part
    batch), per plant and dtype; the cross-check against the loop and the ProxSuite check ride on the
    first float64 configuration of each plant."""
    specs = []
    base = dict(steps=args.steps, qp_iters=args.qp_iters, repeats=args.repeats, check_seeds=args.check_seeds,
                cpu_devices=n_dev, vector_width=args.vector_width)
    for plant in args.plant_list:
        for dt in args.dtype_list:
            if "auvjax" in parts:
                for n in args.seeds_vals:
                    specs.append(dict(base, method="auvjax", plant=plant, dtype=dt, seeds=n,
                                      batch_size=args.batch_size))
            if "batch" in parts:
                for b in args.batch_vals:
                    specs.append(dict(base, method="auvjax_batch_sweep", plant=plant, dtype=dt,
                                      seeds=max(b, args.sweep_seeds), batch_size=b))
    seen = set()
    for sp in specs:
        if sp["dtype"] == "float64" and sp["plant"] not in seen:
            seen.add(sp["plant"])
            sp["loop_cte"] = {sp["plant"]: loop_cte[sp["plant"]]} if sp["plant"] in loop_cte else None
            sp["check_batch"] = args.check_batch if "check" in parts else 0
    return specs


def result_rows(res, loop_sps):
    """benchmark.csv rows of one configuration's result: its own, with its ratio to the loop, and the
    stand-alone ProxSuite check's when it ran one."""
    r, ex = res["row"], res["extra"]
    r["speedup_vs_loop"] = r["seeds_per_s"] / loop_sps[r["plant"]] if r["plant"] in loop_sps else float("nan")
    rows = [r]
    if "check" in ex:
        c = ex["check"]
        rows.append(dict(method="proxsuite_check", plant=r["plant"], dtype="float64", seeds=c["seeds"],
                         batch_size=c["seeds"], qp_iters=float("nan"), wall_s=c["wall_s"], compile_s=float("nan"),
                         seeds_per_s=c["seeds"] / c["wall_s"], speedup_vs_loop=float("nan"),
                         qp_max_err=c["max_err"], peak_rss_mib=r["peak_rss_mib"]))
    print(f"{r['method']:>18} {r['plant']:>9} {r['dtype']} seeds={r['seeds']} batch={r['batch_size']}: "
          f"{r['seeds_per_s']:.3g} seeds/s, compile {r['compile_s']:.1f} s, qp_max_err {r['qp_max_err']:.1e}",
          flush=True)
    return rows


def report(args, df, extras):
    """The table, the cross-checks, the main job's check overhead and the roofline figures."""
    import pandas as pd

    pd.set_option("display.width", 200)
    print()
    print(df.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    lc = [c["loop_vs_auvjax_cte"] for c in extras["configs"] if "loop_vs_auvjax_cte" in c]
    if lc:
        print(f"\nloop vs auvjax cross-track error, largest difference: {max(lc):.2e} m")
    for c in extras["configs"]:
        if "check" in c:
            ck = c["check"]
            print(f"ProxSuite check of every QP of {ck['seeds']} {c['plant']} seeds: {ck['qps']} QPs, "
                  f"{ck['qps_per_s']:.0f} QPs/s, max err {ck['max_err']:.1e}")
    if "main_overhead_ratio" in extras:
        print(f"monte_carlo.py --check all / --check none: {extras['main_overhead_ratio']:.2f}x wall")
    for dt, r in extras.get("roofline", {}).items():
        print(f"roofline {dt}: GEMM (S={r['width']}, 60) x (60, 60) {r['gemm_gflops']:.1f} GFLOP/s; ADMM iteration "
              f"{r['admm_gflops']:.2f} GFLOP/s = {100 * r['fraction']:.1f} % ({r['admm_us_per_qp_iter']:.2f} us per "
              f"QP iteration, {FLOPS_ITER} flops)")
    print(f"device {extras['device']}; total {extras['total_wall_s']:.0f} s; outputs in {args.out}/")


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.usage_errors(parser):
        validate(args)
    if args.device == "cpu":
        cli.use_cpu_devices(args.cpu_devices)
    # the persistent compilation cache only where asked for (AUVJAX_NO_CACHE=0 or JAX_COMPILATION_CACHE_DIR):
    # compile_s is then a compile, and the main job's --check all and --check none subprocesses both start cold
    os.environ.setdefault(cli.NO_CACHE, "1")
    cli.compilation_cache()
    jax = _setup_jax(args.device)
    if jax is None:
        print(f"{parser.prog}: error: --device gpu: jax has no GPU backend here", file=sys.stderr)
        return 2
    if args.worker:
        print(json.dumps(run_config(json.loads(args.worker))))
        return 0
    commit = cli.git_commit()  # the code this run starts with
    if args.check_rate_only:
        from auvjax import io

        rates = check_rates(args.check_batch, args.steps, args.qp_iters, args.repeats)
        io.write_json(dict(rates, **cli.provenance(commit)), os.path.join(args.out, "check_rate.json"))
        for k, v in rates["qps_per_s"].items():
            print(f"{k:>30}: {v:,.0f} QPs/s")
        print(f"{rates['qps']} QPs of {rates['seeds']} seeds, median of {rates['repeats']} runs each")
        return 0
    if args.hardware_only:
        from auvjax import io

        split = hardware_split(args.steps or 100, args.repeats or 3)
        io.write_json(dict(split, **cli.provenance(commit)), os.path.join(args.out, "hardware_split.json"))
        for row in split["rows"]:
            print(f"{row['config']:>36}: {row['ms_per_step']:7.2f} ms per step, MPC QPs polished "
                  f"{row['polished_fraction']:.3f}")
        print(f"{split['lanes']} lanes, {split['steps']} steps, best of {split['repeats']} runs each")
        return 0
    import pandas as pd

    from auvjax import io, plots

    t_start = time.perf_counter()
    parts = set(args.part_list)
    rows, extras = [], {}
    loop_sps, loop_cte = {}, {}
    if "loop" in parts and args.loop_seeds:
        lrows, loop_cte = run_loop(args.plant_list, args.loop_seeds, args.steps)
        rows += lrows
        loop_sps = {r["plant"]: r["seeds_per_s"] for r in lrows}
        rates = ", ".join(f"{r['plant']} {r['seeds_per_s']:.3g} seeds/s" for r in lrows)
        print(f"loop: {rates}", flush=True)

    specs = plan(args, parts, len(jax.local_devices()) if args.device == "cpu" else 1, loop_cte)
    extras["configs"] = []
    for sp in specs:
        res = run_config(sp) if args.in_process else _run_worker_subprocess(sp, args.device)
        rows += result_rows(res, loop_sps)
        r, ex = res["row"], res["extra"]
        extras["configs"].append(dict(method=r["method"], plant=r["plant"], dtype=r["dtype"], seeds=r["seeds"],
                                      batch_size=r["batch_size"], **ex))
    if "main" in parts:
        mj = run_main_job(args.main_seeds, args.steps, args.device)
        rows += [mj["all"], mj["none"]]
        extras["main_overhead_ratio"] = mj["all"]["wall_s"] / mj["none"]["wall_s"]
    if "roofline" in parts:
        steps = args.steps or 440
        extras["roofline"] = roofline(args.roofline_width, args.dtype_list, steps, args.qp_iters)

    df = pd.DataFrame(rows, columns=list(COLUMNS))
    extras.update(options={k: v for k, v in vars(args).items() if k != "worker"}, **cli.provenance(commit),
                  cpu_count=os.cpu_count(), platform=platform.platform(),
                  total_wall_s=time.perf_counter() - t_start, flops_per_admm_iteration=FLOPS_ITER)
    io.write_csv(df, os.path.join(args.out, "benchmark.csv"))
    io.write_json(extras, os.path.join(args.out, "benchmark.json"))
    plots.benchmark(df, os.path.join(args.out, "benchmark.png"))

    report(args, df, extras)
    return 0


if __name__ == "__main__":
    sys.exit(main())
