"""ProxSuite reference solutions for the QPs the JAX solver was given.

The module that loads proxsuite (its generic build, ``_import_generic_proxsuite``); NumPy float64 in,
never called inside ``jit``.
For a QP the JAX solver solved with hard rows (not relaxed) the reference is the hard
QP; for one it relaxed, the same exact-penalty problem written with explicit slacks s:
min 1/2 x'Hx + f'x + penalty 1's  s.t.  Cx - s <= u, Cx + s >= l, s >= 0, lb <= x <= ub.
Box rows are passed as rows of C (ProxSuite's box mode breaks explicit warm starts).

Warm start from a JAX solution x: the multipliers z of the rows x meets with equality come from
least squares on stationarity, clipped to the sign each side allows, and ProxSuite starts from
(x, z) without Ruiz scaling. Its stopping test is then a KKT certificate: stationarity and
primal feasibility within eps, z sign-feasible and zero off the active rows by construction. A
polished JAX solution passes it in 0 iterations; any other x gets ordinary ProxSuite iterations.
A relaxed QP's slack problem is certified the same way, at (x, its violations s) and their
multipliers (``slack_certificate``, eps_abs 1e-9: the multipliers reach the penalty 1e5); where that
fails, it is warm-started from x alone at eps_abs 1e-9 (tighter targets make ProxSuite slow on it), and
where that solve stops unsolved or away from x, it is solved again cold at eps_abs 1e-11
(``penalty_reference``).
This start is cheaper than one from x alone with scaling, and more accurate: the scaled stopping
test loosens the accuracy in the original units (docs/performance.md, docs/reproduction.md). A
failed warm solve falls back to a cold, scaled one. ProxSuite's quirks relied on here: docs/solver.md.
"""

from __future__ import annotations

import sys
import types
from typing import NamedTuple

import numpy as np


def _import_generic_proxsuite():
    """ProxSuite's generic build (no AVX2, no AVX-512). The package picks a SIMD build at import; the
    AVX2 build's last bits vary from call to call with the alignment of its own buffers, and ill-conditioned
    QPs grow them into different check values. The generic build gives the same answer on every call, by
    one code path on any x86 CPU; its iterations are slower, its certificates as fast (docs/verification.md).
    A process holds one build: where proxsuite was imported before this module,
    that build stays (``BUILD`` names it), as in the benchmark's timed loop, which takes the fastest."""
    if "proxsuite" not in sys.modules:
        sys.modules["proxsuite.instructionset"] = types.SimpleNamespace(has_AVX2=lambda: False,
                                                                        has_AVX512F=lambda: False)
        try:
            import proxsuite  # noqa: F401
        finally:
            del sys.modules["proxsuite.instructionset"]
    return sys.modules["proxsuite"]


proxsuite = _import_generic_proxsuite()
BUILD = proxsuite.proxqp.__name__.split(".")[1]  # "proxsuite_pywrap" (generic) or a SIMD build's name

# the studies' tolerance on |x_jax - x_proxsuite|_inf per dtype (docs/solver.md)
TOLERANCE = {"float64": 1e-6, "float32": 1e-4}
BIG = 1e20  # ProxSuite's stand-in for an infinite bound
RELAXED_AGREE = 1e-9  # ``penalty_reference``: a solution this far from x0 is solved again, cold, at
RELAXED_EPS, RELAXED_MAX_ITER = 1e-11, 1000  # this eps_abs and iteration cap (it takes 50-110 where it ends)
# ``slack_certificate``: eps_abs of the KKT test at x0, at most CERT_EPS and CERT_X_TOL * lambda_min(H), so that a
# certified x0 is within about CERT_X_TOL of the penalty problem's optimum (rounding at |y| ~ penalty = 1e5
# keeps the residuals above 1e-11)
CERT_EPS, CERT_X_TOL = 1e-9, 1e-8


class CheckResult(NamedTuple):
    err_inf: float  # ||x_jax - x_ref||_inf
    obj_gap: float  # objective(x_jax) - objective(x_ref) (``objectives``)
    max_violation: float  # largest violation of the hard constraints by x_jax
    ref_status: str  # ProxSuite's status
    ref_iters: int
    x_ref: np.ndarray


def _fin(a):
    return np.clip(np.asarray(a, dtype=np.float64), -BIG, BIG)


def _mv(A, x):
    """Batched A x: (B, m, n), (B, n) -> (B, m). A batched matmul, cheaper than np.einsum's loops
    here (docs/performance.md)."""
    return np.matmul(A, x[..., None])[..., 0]


def objectives(H, f, C, l, u, x, penalty):
    """1/2 x'Hx + f'x, plus penalty * (l1 violation of l <= Cx <= u) where penalty (B,) is finite; batched."""
    return _objectives(f, l, u, x, penalty, _mv(H, x), _mv(C, x))


def _objectives(f, l, u, x, penalty, Hx, Cx):
    val = np.sum(x * (0.5 * Hx + f), axis=1)
    pen = np.sum(np.maximum(l - Cx, 0) + np.maximum(Cx - u, 0), axis=1)
    return val + np.where(np.isfinite(penalty), penalty, 0.0) * pen


def violations(C, l, u, lb, ub, x):
    """Largest violation of l <= Cx <= u and lb <= x <= ub per QP (0 when feasible); batched."""
    return _violations(l, u, lb, ub, x, _mv(C, x))


def _violations(l, u, lb, ub, x, Cx):
    parts = [np.maximum(l - Cx, 0), np.maximum(Cx - u, 0), np.maximum(lb - x, 0), np.maximum(x - ub, 0)]
    return np.maximum(np.max(np.concatenate(parts, axis=1), axis=1, initial=0.0), 0.0)


def reference(H, f, C, l, u, lb, ub, penalty=np.inf, *, x0=None, eps=1e-12, max_iter=1000, slack_eps=1e-9):
    """Solve with ProxSuite dense; returns (x, status name, iterations). ``slack_eps``: the tightest
    eps_abs used on the exact-penalty problem (finite ``penalty``)."""
    H, f, C = (np.asarray(a, dtype=np.float64) for a in (H, f, C))
    n, m = f.shape[0], C.shape[0]
    if np.isfinite(penalty):
        Hx, fx, Cs, ls, us, lbs, ubs = slack_problem(H, f, C, l, u, lb, ub, penalty)
        # ProxSuite's rows: the slack problem's, then s >= 0, then the box of x
        order = np.r_[n:n + m, :n]
        Cx = np.vstack([Cs, np.eye(n + m)[order]])
        lo, hi = _fin(np.concatenate([ls, lbs[order]])), _fin(np.concatenate([us, ubs[order]]))
        x_init = None if x0 is None else np.concatenate([x0, _violations_of_rows(C, l, u, x0)])
        # the slack problem is badly scaled (penalty 1e5 against H ~ 1): a looser target
        x, status, iters = solve_dense(Hx, fx, Cx, lo, hi, x_init, eps=max(eps, slack_eps), max_iter=max_iter)
        return x[:n], status, iters
    Cfull, lo, hi = (a[0] for a in with_box(C[None], *(np.asarray(a, dtype=np.float64)[None] for a in (l, u, lb, ub))))
    if x0 is None:
        return solve_dense(H, f, Cfull, lo, hi, None, eps=eps, max_iter=max_iter)
    x0 = np.asarray(x0, dtype=np.float64)
    z0 = active_duals(*(np.asarray(a, dtype=np.float64)[None] for a in (H, f, C, l, u, lb, ub, x0)))[0]
    return solve_dense(H, f, Cfull, lo, hi, x0, eps=eps, max_iter=max_iter, z0=z0, scale=False)


def slack_problem(H, f, C, l, u, lb, ub, penalty):
    """The exact-penalty problem as a hard QP in (x, s): min 1/2 x'Hx + f'x + penalty 1's subject to
    Cx - s <= u, Cx + s >= l, lb <= x <= ub, s >= 0 (infinite bounds as inf)."""
    n, m = f.shape[0], C.shape[0]
    Hs = np.zeros((n + m, n + m))
    Hs[:n, :n] = H
    eye = np.eye(m)
    return (Hs, np.concatenate([f, np.full(m, penalty)]), np.block([[C, -eye], [C, eye]]),
            np.concatenate([np.full(m, -np.inf), l]), np.concatenate([u, np.full(m, np.inf)]),
            np.concatenate([lb, np.zeros(m)]), np.concatenate([ub, np.full(m, np.inf)]))


def _violations_of_rows(C, l, u, x):
    """s of the slack problem at x: how far each row's Cx lies outside [l, u]."""
    Cx = C @ x
    return np.maximum(np.maximum(_fin(l) - Cx, Cx - _fin(u)), 0.0)


def slack_certificate(H, f, C, l, u, lb, ub, penalty, x0) -> bool:
    """Whether x0 is the exact-penalty problem's optimum by ProxSuite's KKT test: the slack problem
    (``slack_problem``) warm-started unscaled at (x0, s0 = the rows' violations) and their active-set
    multipliers (``active_duals``), as the hard QPs are certified, passes in 0 iterations at eps_abs
    min(``CERT_EPS``, ``CERT_X_TOL`` lambda_min(H)). Then x0 solves the problem with its gradient and
    bounds moved by at most that eps, and so lies within about ``CERT_X_TOL`` of the optimum (the
    objective is strongly convex in x with modulus lambda_min(H))."""
    H, f, C, l, u, lb, ub, x0 = (np.asarray(a, dtype=np.float64) for a in (H, f, C, l, u, lb, ub, x0))
    eps = min(CERT_EPS, CERT_X_TOL * float(np.linalg.eigvalsh(H)[0]))
    if eps <= 0:
        return False
    x_s = np.concatenate([x0, _violations_of_rows(C, l, u, x0)])
    _, status, iters = reference(*slack_problem(H, f, C, l, u, lb, ub, penalty), x0=x_s, eps=eps, max_iter=1)
    return status == "PROXQP_SOLVED" and iters == 0


def penalty_reference(H, f, C, l, u, lb, ub, penalty, *, x0=None, eps=1e-12, max_iter=1000):
    """The exact-penalty problem's ProxSuite solution, as ``reference``, made sure of. First, where x0
    is given, its certificate (``slack_certificate``): a certified x0 is the reference (0 iterations).
    Otherwise: the slack problem is flat and badly scaled, and at eps_abs 1e-9, warm-started at a point
    x0 or cold, ProxSuite can stop at a worse point (up to 7.8e-3 away, objective 2e-5 higher,
    docs/solver.md). Where that solve stops unsolved (1,000 iterations can leave a point 1e-5 off and
    outside the box) or more than ``RELAXED_AGREE`` from x0 (always, without x0), the problem is solved
    again cold at eps_abs 1e-11, and that solution is the reference where ProxSuite reports it solved.
    Returns (x, status name, iterations of both solves)."""
    if x0 is not None and slack_certificate(H, f, C, l, u, lb, ub, penalty, x0):
        return np.array(x0, dtype=np.float64), "PROXQP_SOLVED", 0
    x, status, iters = reference(H, f, C, l, u, lb, ub, penalty, x0=x0, eps=eps, max_iter=max_iter)
    if status != "PROXQP_SOLVED" or x0 is None or np.max(np.abs(x - x0)) > RELAXED_AGREE:
        x_t, st_t, it_t = reference(H, f, C, l, u, lb, ub, penalty, eps=RELAXED_EPS, max_iter=RELAXED_MAX_ITER,
                                    slack_eps=RELAXED_EPS)
        iters += it_t
        if st_t == "PROXQP_SOLVED":
            x, status = x_t, st_t
    return x, status, iters


def active_duals(H, f, C, l, u, lb, ub, x, *, tol=1e-9):
    """Multipliers (B, m + n) of the rows [C; I] (ProxSuite's sign: >= 0 at an upper bound, <= 0
    at a lower one) that x (B, n) meets within tol * max(1, |bound|), zero elsewhere; batched.

    Least squares on stationarity H x + f + C'z_c + z_b = 0 over the active rows, using the box's
    structure: the box multipliers z_b of the components at a bound take up whatever the other
    terms leave there, so only the free components constrain the active general rows' z_c (a
    small least-squares problem, for the QPs that have such rows), and z_b = -(g + C'z_c) on the
    bound components. Then each multiplier is clipped to the sign its side allows.
    """
    return _duals(C, l, u, lb, ub, x, _mv(H, x) + f, _mv(C, x), tol=tol)


def _duals(C, l, u, lb, ub, x, g, Cx, *, tol=1e-9):
    """``active_duals`` given the gradient g = Hx + f and Cx."""

    def sides(r, lo, hi):
        lo, hi = _fin(lo), _fin(hi)
        at_lo = np.abs(r - lo) <= tol * np.maximum(1.0, np.abs(lo))
        at_hi = np.abs(r - hi) <= tol * np.maximum(1.0, np.abs(hi))
        return at_lo, at_hi

    lo_c, hi_c = sides(Cx, l, u)
    lo_b, hi_b = sides(x, lb, ub)
    act_c, act_b = lo_c | hi_c, lo_b | hi_b
    z_c = np.zeros(Cx.shape)
    Cz = np.zeros(g.shape)  # C'z_c, computed where a general row is active (few QPs)
    rows = np.flatnonzero(act_c.any(axis=1))
    for i in rows:
        free = ~act_b[i]
        if free.any():
            z_c[i, act_c[i]] = np.linalg.lstsq(C[i][act_c[i]][:, free].T, -g[i, free], rcond=None)[0]
    if rows.size:
        Cz[rows] = _mv(np.swapaxes(C[rows], 1, 2), z_c[rows])
    z_b = np.where(act_b, -(g + Cz), 0.0)
    z = np.concatenate([z_c, z_b], axis=1)
    at_lo, at_hi = np.concatenate([lo_c, lo_b], axis=1), np.concatenate([hi_c, hi_b], axis=1)
    z = np.where(at_hi & ~at_lo, np.maximum(z, 0.0), z)
    return np.where(at_lo & ~at_hi, np.minimum(z, 0.0), z)


def with_box(C, l, u, lb, ub):
    """ProxSuite's general rows [C; I] and their finite bounds, for a batch (leading axis)."""
    b, n = lb.shape
    C_full = np.concatenate([C, np.broadcast_to(np.eye(n), (b, n, n))], axis=1)
    return C_full, np.concatenate([_fin(l), _fin(lb)], axis=1), np.concatenate([_fin(u), _fin(ub)], axis=1)


def _new_qp(n, m, eps, max_iter, warm):
    qp = proxsuite.proxqp.dense.QP(n, 0, m)
    st = qp.settings
    st.eps_abs, st.eps_rel, st.max_iter = eps, 0.0, max_iter
    # The default infeasibility threshold calls some feasible MPC QPs with a row 1e-6 from its
    # bound infeasible (docs/solver.md); a feasible QP must never be reported infeasible here.
    st.eps_primal_inf = st.eps_dual_inf = 1e-20
    if warm:
        st.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
    return qp


def solve_dense(H, f, C, lo, hi, x0, *, eps, max_iter, z0=None, scale=True, qp=None, fresh=True):
    """One ProxSuite solve. ``qp``: an object from ``_new_qp`` of the same sizes to reuse (unscaled
    warm solves): ``fresh`` inits it, otherwise ``update`` replaces all its data. A certificate costs
    less that way than with a new object and ``init``, with the same solutions (docs/performance.md)."""
    if qp is None:
        qp = _new_qp(H.shape[0], C.shape[0], eps, max_iter, x0 is not None)
    if fresh:
        qp.init(H, f, None, None, C, lo, hi, compute_preconditioner=scale)
    else:
        qp.update(H=H, g=f, C=C, l=lo, u=hi, update_preconditioner=False)
    if x0 is None:
        qp.solve()
    else:
        qp.solve(np.asarray(x0, dtype=np.float64), None, z0)
    r = qp.results
    return np.array(r.x), str(r.info.status).split(".")[-1], int(r.info.iter)


def check(H, f, C, l, u, lb, ub, x_jax, *, relaxed=False, penalty=np.inf, eps=1e-12) -> CheckResult:
    """Compare one JAX solution with ProxSuite's solution of exactly the same QP."""
    qp = [np.asarray(a, dtype=np.float64)[None] for a in (H, f, C, l, u, lb, ub)]
    r = _check_batch(qp, np.asarray(x_jax, dtype=np.float64)[None], np.array([bool(relaxed)]), penalty, eps)
    return CheckResult(float(r["err_inf"][0]), float(r["obj_gap"][0]), float(r["max_violation"][0]),
                       r["ref_status"][0], int(r["ref_iters"][0]), r["x_ref"][0])


def check_many(qps, x, relaxed, penalty=np.inf, eps=1e-12) -> dict:
    """Check a batch of QPs (arrays with a leading axis, as exported from a JAX run).

    The QPs the JAX solver solved hard are certified through one reused ProxSuite object, each fed
    its rows [C; I] from one buffer (``_certify``), and the errors, objectives and violations come
    from the products Hx and Cx the warm starts need; then the relaxed QPs and any unsolved
    reference are redone (``_redo``). All in this thread: ProxSuite 0.8's ``QP.solve``,
    ``dense.solve`` and ``solve_in_parallel`` hold the GIL, so more threads do not help, and worker
    processes would pipe every QP to them (docs/performance.md).

    Args:
        qps: (H, f, C, l, u, lb, ub) of B QPs: H (B, n, n), f (B, n), C (B, m, n), l and u (B, m),
            lb and ub (B, n), e.g. ``closedloop.qp_data_from_states``'s ``qp.QP``.
        x: (B, n) the JAX solutions.
        relaxed: (B,) bool, the JAX solver's ``relaxed`` flags: those QPs are compared on the
            exact-penalty problem, the others on the hard QP.
        penalty: the exact-penalty weight of the relaxed QPs (``qp.Settings.penalty``).
        eps: ProxSuite's absolute tolerance.

    Returns:
        A dict of (B,) arrays ``err_inf`` (||x - x_ref||_inf), ``obj_gap``, ``max_violation``,
        ``ref_iters``, the (B, n) array ``x_ref`` and the list ``ref_status`` (see ``CheckResult``).
    """
    arrays = [np.asarray(a, dtype=np.float64) for a in qps]
    return _check_batch(arrays, np.asarray(x, dtype=np.float64), np.asarray(relaxed, dtype=bool), penalty, eps)


def _check_batch(qps, x, relaxed, penalty, eps) -> dict:
    b = x.shape[0]
    out = _Refs(np.zeros_like(x), np.array([""] * b, dtype=object), np.zeros(b, dtype=np.int64),
                np.zeros(b), np.zeros(b), np.zeros(b))
    _certify(qps, x, relaxed, eps, out)
    _redo(qps, x, relaxed, penalty, eps, out)
    return {"err_inf": out.err_inf, "obj_gap": out.obj_gap, "max_violation": out.max_violation,
            "ref_status": list(out.status), "ref_iters": out.iters, "x_ref": out.x}


class _Refs(NamedTuple):
    """``check_many``'s answers per QP, filled in place."""

    x: np.ndarray
    status: np.ndarray
    iters: np.ndarray
    err_inf: np.ndarray
    obj_gap: np.ndarray
    max_violation: np.ndarray


def _certify(qps, x, relaxed, eps, out: _Refs) -> None:
    """The unscaled warm solves of the hard QPs through one reused ProxSuite object, fed each QP's
    rows [C; I] from one buffer whose identity rows stay (a batch's dense [C; I] spent its time
    touching fresh memory), then every QP's errors (the relaxed ones' are redone by ``_redo``)."""
    H, f, C, l, u, lb, ub = qps
    Hx, Cx = _mv(H, x), _mv(C, x)
    hard = np.flatnonzero(~relaxed)
    if hard.size:
        z0 = _duals(C, l, u, lb, ub, x, Hx + f, Cx)
        m, n = C.shape[1:]
        qp = _new_qp(n, m + n, eps, 1000, True)
        bl, bu = np.concatenate([_fin(l), _fin(lb)], axis=1), np.concatenate([_fin(u), _fin(ub)], axis=1)
        rows = np.zeros((m + n, n))
        rows[m:] = np.eye(n)
        for j, k in enumerate(hard):
            rows[:m] = C[k]
            out.x[k], out.status[k], out.iters[k] = solve_dense(
                H[k], f[k], rows, bl[k], bu[k], x[k], eps=eps, max_iter=1000, z0=z0[k], scale=False, qp=qp,
                fresh=j == 0)
    moved = np.flatnonzero(np.any(out.x != x, axis=1))  # a certificate leaves x as it is: its products hold
    Hr, Cr = Hx.copy(), Cx.copy()
    Hr[moved], Cr[moved] = _mv(H[moved], out.x[moved]), _mv(C[moved], out.x[moved])
    pen = np.full(x.shape[0], np.inf)
    out.err_inf[:] = np.max(np.abs(x - out.x), axis=1)
    out.obj_gap[:] = _objectives(f, l, u, x, pen, Hx, Cx) - _objectives(f, l, u, out.x, pen, Hr, Cr)
    out.max_violation[:] = _violations(l, u, lb, ub, x, Cx)


def _redo(qps, x, relaxed, penalty, eps, out: _Refs) -> None:
    """The relaxed QPs (``penalty_reference``) and every unsolved reference (a cold, scaled
    ``reference``), one after another in this thread, and their errors."""
    redo = np.flatnonzero(relaxed | (out.status != "PROXQP_SOLVED"))
    for i in redo:
        d = [a[i] for a in qps]
        if relaxed[i]:  # the exact-penalty problem with explicit slacks (rare)
            out.x[i], out.status[i], out.iters[i] = penalty_reference(*d, penalty, x0=x[i], eps=eps)
        if out.status[i] != "PROXQP_SOLVED":
            # ProxSuite 0.8 sometimes reports PRIMAL_INFEASIBLE from a warm start of a feasible
            # QP; a cold, scaled solve settles it.
            x_i, out.status[i], it2 = reference(*d, penalty if relaxed[i] else np.inf, eps=eps)
            out.x[i], out.iters[i] = x_i, out.iters[i] + it2
    if redo.size:
        H, f, C, l, u, lb, ub = (a[redo] for a in qps)
        xs, x_ref, pen = x[redo], out.x[redo], np.where(relaxed[redo], penalty, np.inf)
        out.err_inf[redo] = np.max(np.abs(xs - x_ref), axis=1)
        out.obj_gap[redo] = objectives(H, f, C, l, u, xs, pen) - objectives(H, f, C, l, u, x_ref, pen)
        out.max_violation[redo] = violations(C, l, u, lb, ub, xs)
