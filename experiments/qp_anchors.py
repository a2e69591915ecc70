"""The QP solvers side by side on the stress corpus: accuracy against ProxSuite's references and QPs/s.

Solvers, all in this one process on the same QPs (``auvjax.corpus``, tests/data/stress_corpus.npz):
auvjax's ``qp.solve`` (generic and with the closed loop's structured operators, cold and warm-started,
vmapped 16 at a time as in the main job), qpax (a JAX primal-dual interior point, vmapped), jaxopt's
BoxOSQP (vmapped), and ProxSuite and OSQP in a Python loop (cold). The problem every solver gets is
the product's: QP (49) with the rows softened by the exact l1 penalty (``qp.Settings.penalty``), which
a generic solver needs written with explicit slacks t >= 0 (n + m variables); auvjax takes it as it is.
On the QPs whose reference meets every row (not relaxed) the hard QP is also timed, for the solvers
that take it directly (``--set feasible``).

    pip install -e ".[anchors]"                      # qpax, jaxopt, osqp
    python experiments/qp_anchors.py                 # writes results/qp_anchors.csv
    python experiments/qp_anchors.py --solvers auvjax,proxsuite --repeats 1
"""

from __future__ import annotations

import os
import time

from auvjax import cli

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SOLVERS = ("auvjax", "auvjax_structured", "auvjax_warm", "qpax", "jaxopt", "proxsuite", "osqp")
TOL = 1e-6
JAXOPT_STRIDE = 8


def parse_args(argv=None):
    ap = cli.script_parser(__doc__, epilog_after=2)
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma-separated subset of {', '.join(SOLVERS)}")
    ap.add_argument("--corpus", default=os.path.join(ROOT, "tests", "data", "stress_corpus.npz"),
                    help="corpus file (experiments/stress_corpus.py writes it)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per solver (median reported), >= 1")
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "qp_anchors.csv"), help="CSV to write")
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in names if s not in SOLVERS]
    if bad or not names:
        ap.error(f"--solvers: unknown {', '.join(bad) or '(none given)'}; choose from {', '.join(SOLVERS)}")
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    if not os.path.isfile(args.corpus):
        ap.error(f"--corpus: no file {args.corpus!r} (python experiments/stress_corpus.py writes it)")
    args.solvers = names
    return args


def elastic(H, f, C, l, u, lb, ub, penalty, big=1e20):
    """The penalty problem with explicit slacks, for one QP (NumPy): variables [x; t], t >= 0,
    min 1/2 x'Hx + f'x + penalty 1't  s.t.  l - t <= Cx <= u + t, lb <= x <= ub. Returned as
    (P, q, A, lo, hi) with the box and t >= 0 as rows of A (infinite bounds as +-big)."""
    import numpy as np

    n, m = f.size, l.size
    P = np.zeros((n + m, n + m))
    P[:n, :n] = H
    q = np.concatenate([f, np.full(m, penalty)])
    I = np.eye(m)
    A = np.block([[C, -I], [C, I], [np.eye(n), np.zeros((n, m))], [np.zeros((m, n)), I]])
    fin = lambda a: np.clip(a, -big, big)  # noqa: E731
    lo = np.concatenate([np.full(m, -big), fin(l), lb, np.zeros(m)])
    hi = np.concatenate([fin(u), np.full(m, big), ub, np.full(m, big)])
    return P, q, A, lo, hi


def timed(fn, repeats):
    """(result, median seconds) of fn() over ``repeats`` runs after one warm-up (compile) call."""
    import numpy as np

    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times)), first


class Bench:
    """The corpus in every form the solvers take, and the rows of the table (``record``)."""

    def __init__(self, path, repeats):
        import numpy as np

        from auvjax import closedloop, corpus

        c = corpus.load(path)
        self.Q = corpus.qps(c)
        self.A = [np.asarray(a) for a in self.Q]
        self.states, self.x_ref, self.relaxed = c["s"], c["x_ref"], c["relaxed"]
        self.B, self.n = self.x_ref.shape
        self.feas = np.flatnonzero(~self.relaxed)
        self.settings = closedloop.MPC_QP
        self.E = [elastic(*(a[i] for a in self.A), self.settings.penalty) for i in range(self.B)]  # penalty QPs
        self.repeats, self.rows = repeats, []

    def hard(self, i, big=1e20):
        """QP i with its rows hard and its box as rows: (H, f, A, lo, hi)."""
        import numpy as np

        H, f, C, l, u, lb, ub = (a[i] for a in self.A)
        return H, f, np.vstack([C, np.eye(self.n)]), np.concatenate([np.clip(l, -big, big), lb]), \
            np.concatenate([np.clip(u, -big, big), ub])

    def sets(self):
        """(name, problems (H, f, A, lo, hi)): the penalty problems of every QP, the hard feasible ones."""
        return (("all", self.E), ("feasible", [self.hard(i) for i in self.feas]))

    def record(self, solver, subset, x, seconds, first, flagged=None, note="", stride=1):
        import numpy as np

        idx = (self.feas if subset == "feasible" else np.arange(self.B))[::stride]
        flagged = None if flagged is None else np.asarray(flagged).astype(bool)  # qpax reports 0/1 integers
        err = np.max(np.abs(np.asarray(x)[:, :self.n] - self.x_ref[idx]), axis=1)
        row = dict(solver=solver, set=subset, n_qps=idx.size, qps_per_s=idx.size / seconds, first_call_s=first,
                   max_err=float(err.max()), n_over_tol=int((err > TOL).sum()),
                   n_reported_unconverged=None if flagged is None else int(np.sum(~flagged)),
                   n_converged_but_off=None if flagged is None else int(np.sum(flagged & (err > TOL))),
                   note=note)
        self.rows.append(row)
        print(f"{solver:18s} {subset:8s} {row['qps_per_s']:8.0f} QPs/s  max err {row['max_err']:.1e}  "
              f"over 1e-6: {row['n_over_tol']:3d}  {note}", flush=True)


def bench_auvjax(b, solvers):
    """auvjax on the product's problem as it is (rows softened inside the solver): generic cold and warm,
    structured cold and warm."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from auvjax import mpc, qp, structure
    from auvjax.params import PAPER_MPC

    S, Q, states, feas = b.settings, b.Q, jnp.asarray(b.states), b.feas

    def ours(structured):
        def one(a):
            q, s, w = a
            return qp.solve(q, S, w, structure.operators(PAPER_MPC, s, S) if structured else None)

        return jax.jit(lambda q, s, w: jax.lax.map(one, (q, s, w), batch_size=16))

    if {"auvjax", "auvjax_warm"} & set(solvers):
        cold_fn = ours(False)
        r, sec, first = timed(lambda: jax.block_until_ready(cold_fn(Q, states, None)), b.repeats)
        if "auvjax" in solvers:
            b.record("auvjax", "all", r.x, sec, first, r.converged, "generic, cold (interior point + polish)")
            fq = jax.tree.map(lambda a: a[feas], Q)
            rf, sec, first = timed(lambda: jax.block_until_ready(cold_fn(fq, states[feas], None)), b.repeats)
            b.record("auvjax", "feasible", rf.x, sec, first, rf.converged, "generic, cold (interior point + polish)")
        if "auvjax_warm" in solvers:
            W = jax.vmap(lambda x, yb, yc: mpc.shift(PAPER_MPC, qp.Warm(x, yb, yc)))(r.x, r.y_box, r.y_c)
            fn = ours(False)
            r2, sec, first = timed(lambda: jax.block_until_ready(fn(Q, states, W)), b.repeats)
            b.record("auvjax_warm", "all", r2.x, sec, first, r2.converged,
                     f"generic, warm (shifted solution; ADMM + polish, fallback on {int(np.sum(r2.fallback))})")
            fs = ours(True)
            r3, sec, first = timed(lambda: jax.block_until_ready(fs(Q, states, W)), b.repeats)
            b.record("auvjax_warm", "all", r3.x, sec, first, r3.converged,
                     f"structured, warm (the closed loop's path; fallback on {int(np.sum(r3.fallback))})")
    if "auvjax_structured" in solvers:
        fn = ours(True)
        r, sec, first = timed(lambda: jax.block_until_ready(fn(Q, states, None)), b.repeats)
        b.record("auvjax_structured", "all", r.x, sec, first, r.converged,
                 f"structured operators, cold (fallback on {int(np.sum(r.fallback))})")


def bench_qpax(b):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import qpax

    def as_gh(P, q, Am, lo, hi, big=1e19):  # lo <= Ax <= hi as G x <= h, the infinite sides dropped
        G = np.vstack([Am, -Am])
        h = np.concatenate([hi, -lo])
        keep = np.abs(h) < big
        return P, q, G[keep], h[keep]

    for subset, probs in b.sets():
        gh = [as_gh(*p) for p in probs]
        sizes = {g[2].shape for g in gh}
        if len(sizes) != 1:  # pad rows to one shape (0 x <= 1: inactive)
            p_max = max(s[0] for s in sizes)
            gh = [(P, q, np.vstack([G, np.zeros((p_max - G.shape[0], G.shape[1]))]),
                   np.concatenate([h, np.ones(p_max - h.size)])) for P, q, G, h in gh]
        P, q, G, h = (jnp.asarray(np.stack(a)) for a in zip(*gh))
        Aeq, beq = jnp.zeros((len(gh), 0, P.shape[1])), jnp.zeros((len(gh), 0))
        fn = jax.jit(jax.vmap(lambda P, q, A_, b_, G, h: qpax.solve_qp(P, q, A_, b_, G, h, solver_tol=1e-9,
                                                                        max_iter=50)))
        out, sec, first = timed(lambda: jax.block_until_ready(fn(P, q, Aeq, beq, G, h)), b.repeats)
        b.record("qpax", subset, out[0], sec, first, out[4], "solver_tol 1e-9, max_iter 50, vmapped")


def bench_jaxopt(b):
    import jax
    import jax.numpy as jnp
    import jaxopt
    import numpy as np

    # every 8th QP: BoxOSQP runs its full iteration budget on most of them (slow)
    for subset, probs in b.sets():
        P, q, Am, lo, hi = (jnp.asarray(np.stack(a[::JAXOPT_STRIDE])) for a in zip(*probs))
        solver = jaxopt.BoxOSQP(tol=1e-8, maxiter=4000, eq_qp_solve="lu", jit=True)
        fn = jax.jit(jax.vmap(lambda P, q, Am, lo, hi: solver.run(params_obj=(P, q), params_eq=Am,
                                                                  params_ineq=(lo, hi))))
        out, sec, first = timed(lambda: jax.block_until_ready(fn(P, q, Am, lo, hi)), b.repeats)
        conv = np.asarray(out.state.status) == 1  # BoxOSQP.SOLVED
        b.record("jaxopt", subset, out.params.primal[0], sec, first, conv,
                 f"BoxOSQP tol 1e-8, maxiter 4000, LU, vmapped; every {JAXOPT_STRIDE}th QP", JAXOPT_STRIDE)


def bench_proxsuite(b):
    import numpy as np
    import proxsuite

    def loop(probs, eps):
        xs, ok = [], []
        for P, q, Am, lo, hi in probs:
            s = proxsuite.proxqp.dense.QP(P.shape[0], 0, Am.shape[0])
            s.settings.eps_abs, s.settings.eps_rel, s.settings.max_iter = eps, 0.0, 20000
            # ProxSuite's default infeasibility thresholds call some of these feasible QPs infeasible
            s.settings.eps_primal_inf = s.settings.eps_dual_inf = 1e-20
            s.init(P, q, None, None, Am, lo, hi)
            s.solve()
            xs.append(np.array(s.results.x))
            ok.append(s.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED)
        return np.stack(xs), np.array(ok)

    # eps 1e-11 on the feasible QPs only: on the penalty problems it runs to max_iter on many (minutes)
    (_, every), (_, feasible) = b.sets()
    for eps, subset, probs in ((1e-9, "all", every), (1e-9, "feasible", feasible), (1e-11, "feasible", feasible)):
        (x, ok), sec, first = timed(lambda: loop(probs, eps), b.repeats)
        b.record("proxsuite", subset, x, sec, first, ok,
                 f"dense, cold, eps_abs {eps:g}, infeasibility tests off, Python loop")


def bench_osqp(b):
    import numpy as np
    import osqp
    import scipy.sparse as sp

    def loop(probs):
        xs, ok = [], []
        for P, q, Am, lo, hi in probs:
            s = osqp.OSQP()
            s.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(Am), lo, hi, eps_abs=1e-9, eps_rel=0.0,
                    max_iter=20000, polishing=True, verbose=False)
            res = s.solve(raise_error=False)
            xs.append(np.asarray(res.x))
            ok.append(res.info.status_val == 1)
        return np.stack(xs), np.array(ok)

    for subset, probs in b.sets():
        (x, ok), sec, first = timed(lambda: loop(probs), b.repeats)
        b.record("osqp", subset, x, sec, first, ok, "cold, eps 1e-9, polished, Python loop")


def main(argv=None):
    args = parse_args(argv)
    cli.fuse_small_loops()
    cli.compilation_cache()
    import jax

    jax.config.update("jax_enable_x64", True)
    import pandas as pd

    from auvjax import io

    b = Bench(args.corpus, args.repeats)
    if {"auvjax", "auvjax_warm", "auvjax_structured"} & set(args.solvers):
        bench_auvjax(b, args.solvers)
    for name, fn in (("qpax", bench_qpax), ("jaxopt", bench_jaxopt), ("proxsuite", bench_proxsuite),
                     ("osqp", bench_osqp)):
        if name in args.solvers:
            fn(b)
    io.write_csv(pd.DataFrame(b.rows), args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
