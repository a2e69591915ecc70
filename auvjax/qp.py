"""Fixed-iteration dense QP solver in pure JAX (knows nothing of AUVs).

    minimise   1/2 x'Hx + f'x + penalty * sum_j dist(C_j x, [l_j, u_j])
    subject to lb <= x <= ub

The box is hard; the general rows l <= Cx <= u are softened with an exact l1 penalty,
so the problem is always feasible and, when the hard QP is feasible and ``penalty``
exceeds its largest multiplier, the solution is the hard QP's. ``penalty = inf`` gives
the hard QP (and an ADMM infeasibility certificate instead of relaxation).

Method: OSQP-style ADMM (Stellato et al. 2020) on the Jacobi-scaled problem, in chunks of
``polish_every`` iterations (static budget), each followed by an active-set "polish": the equality-constrained
QP on the guessed active set is solved exactly (a dense (n + k) Gauss-Jordan inverse, k = the number of
general rows it may keep) and accepted only if it is primal and dual feasible. A QP no polish
solved goes to a Mehrotra interior point followed by the same polish (``Settings.fallback``,
``_ipm``); a cold QP without operators goes there directly (``Settings.cold_ipm``). No Python
control flow on traced values: it jits, vmaps and differentiates (through the unrolled iterations),
in float64 and float32. Statuses are reported, never raised. Details: docs/solver.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

SOLVED, MAX_ITER, RELAXED, INFEASIBLE = 0, 1, 2, 3
STATUS_NAMES = {SOLVED: "solved", MAX_ITER: "max_iter", RELAXED: "relaxed", INFEASIBLE: "infeasible"}


class QP(NamedTuple):
    """Problem data: H (n, n) symmetric positive definite, f (n,), C (m, n), l, u (m,)
    (may be +-inf), lb, ub (n,) finite."""

    H: jax.Array
    f: jax.Array
    C: jax.Array
    l: jax.Array
    u: jax.Array
    lb: jax.Array
    ub: jax.Array


class Settings(NamedTuple):
    """Static solver settings (hashable; iteration counts fix shapes of the unrolled loop)."""

    iters: int = 100  # ADMM iterations before the polish, warm-started QPs
    iters_cold: int = 400  # ADMM iterations without a warm start (and the first QP of a run)
    rho: float = 0.1  # ADMM penalty on the scaled problem
    sigma: float = 1e-6
    alpha: float = 1.6  # over-relaxation
    penalty: float = 1e5  # exact-penalty weight on general-row violation; inf = hard rows
    polish: bool = True
    polish_rows: int = 12  # general rows the dense polish can hold active (k)
    polish_active: int = 32  # box entries the range-space polish (known H^-1) can hold active
    polish_first: tuple[int, int] | None = (12, 2)  # range-space polish: (box, rows) tried first; the
    # (polish_active, polish_rows) one runs only where the guessed active set does not fit (None: always)
    polish_mid: tuple[int, int] | None = (28, 4)  # a (box, rows) tier between the two (None: none)
    polish_rounds: int = 3  # active-set rounds per polish: the ADMM guess, then primal-dual updates
    polish_every: int = 25  # polish after every this many ADMM iterations (0: once, after all of them)
    early_exit: bool = True  # stop at the first accepted polish (a while loop: reverse-mode AD needs False)
    tol: float | None = None  # absolute tolerance; None = 1e-8 (float64) / 1e-6 (float32)
    fallback: bool = True  # QPs the ADMM's polish left unsolved: interior point (``_ipm``) + polish
    ipm_iters: int = 40  # interior-point iterations (static budget; early_exit: until mu reaches its floor)
    ipm_rows: int = 24  # general rows the polish after the interior point can hold active
    cold_ipm: bool = True  # a QP without warm start or operators: the interior point directly, no ADMM


class Warm(NamedTuple):
    """A warm start: primal x and the box and row multipliers (original units)."""

    x: jax.Array
    y_box: jax.Array
    y_c: jax.Array


class Operators(NamedTuple):
    """The scaled problem as linear maps, for a caller that knows its QP's structure.

    Scaled variables xs = x / d, scaled rows e * (C x); the operators act on the scaled problem:
    kinv(r) = (Hs + (sigma + rho) I + rho Cs'Cs)^-1 r with Hs = D H D, Cs = E C D;
    cs(x) = Cs x; cst(y) = Cs' y. hinv: H^-1 (original units) for the range-space polish, or
    None for the dense KKT polish; rows(idx): the rows C[idx] (original units), which the range-space
    polish then reads instead of qp.C, so that a caller's dense C can go unbuilt. ``dense_operators``
    builds them for any QP.
    """

    d: jax.Array
    e: jax.Array
    kinv: Callable
    cs: Callable
    cst: Callable
    hinv: jax.Array | None = None
    rows: Callable | None = None  # rows(idx) = C[idx] (k, n) without the dense C (None: index qp.C)


class Result(NamedTuple):
    x: jax.Array  # solution (n,), always inside the box
    y_box: jax.Array  # box multipliers (<= 0 at lb, >= 0 at ub)
    y_c: jax.Array  # row multipliers (<= 0 at l, >= 0 at u), |y_c| <= penalty
    iters: jax.Array  # ADMM iterations run (the static budget unless early_exit stopped sooner)
    prim_res: jax.Array  # max violation of the box and of the rows not relaxed
    dual_res: jax.Array  # ||Hx + f + y_box + C'y_c||_inf
    violation: jax.Array  # max violation of the hard rows l <= Cx <= u (> 0 when relaxed)
    converged: jax.Array  # bool: residuals within tolerance (or polish accepted)
    polished: jax.Array  # bool: the exact active-set solution was accepted
    relaxed: jax.Array  # bool: some rows could not be met and were paid for by the penalty
    infeasible: jax.Array  # bool: empty box, or (penalty = inf) ADMM infeasibility certificate
    status: jax.Array  # int: SOLVED, MAX_ITER, RELAXED or INFEASIBLE
    fallback: jax.Array  # bool: solved by the interior point (cold IPM path, or the ADMM's fallback)


def _tol(settings: Settings, dtype):
    if settings.tol is not None:
        return settings.tol
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def _row_violation(Cx, l, u):
    return jnp.maximum(jnp.maximum(l - Cx, Cx - u), 0.0)


def _inv(A, leaf: int = 32):
    """A^-1 for A symmetric positive definite or quasi-definite ([PD C'; C -PD], the polish's KKT
    matrix), by block elimination without pivoting: with A = [A11 A12; A21 A22] and S = A22 - A21
    A11^-1 A12 (SPD, or quasi-definite, like A), A^-1 is assembled from A11^-1 and S^-1, each found
    the same way down to ``leaf`` x ``leaf`` blocks, which Gauss-Jordan exchange steps invert (every
    pivot is that of an LDL' and nonzero). Batched GEMMs instead of one rank-1 step per pivot (faster
    for 60 x 60, docs/solver.md), and no LAPACK, whose vmapped factorisations and triangular
    solves split their batch over XLA's CPU thread pool from a pool thread and deadlock when several
    host devices run at once (docs/solver.md)."""
    k = A.shape[-1]
    if k > leaf:
        h = k // 2
        A11, A12, A21, A22 = A[:h, :h], A[:h, h:], A[h:, :h], A[h:, h:]
        B = _inv(A11, leaf)
        X, Y = B @ A12, A21 @ B
        Si = _inv(A22 - A21 @ X, leaf)
        XS = X @ Si
        return jnp.concatenate([jnp.concatenate([B + XS @ Y, -XS], axis=1),
                                jnp.concatenate([-Si @ Y, Si], axis=1)], axis=0)
    i = jnp.arange(k)

    def exchange(j, A):
        p = A[j, j]
        c = A[:, j] / p
        r = A[j]
        B = A - jnp.outer(c, r)  # a_il - a_ij a_jl / p
        B = jnp.where(i[None, :] == j, c[:, None], B)  # column j: a_ij / p
        B = jnp.where(i[:, None] == j, -r[None, :] / p, B)  # row j: -a_jl / p
        return B.at[j, j].set(1.0 / p)

    return jax.lax.fori_loop(0, k, exchange, A)


def dense_operators(qp: QP, settings: Settings = Settings()) -> Operators:
    """Jacobi scaling (diag(Hs) = 1, unit row norms) and K^-1 (``_inv``), for any QP."""
    H, f, C = qp.H, qp.f, qp.C
    n, dtype = f.shape[0], f.dtype
    rho, sigma = settings.rho, settings.sigma
    tiny = jnp.finfo(dtype).tiny
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(H), tiny))
    Hs = d[:, None] * H * d[None, :]
    Cd = C * d[None, :]
    rn = jnp.max(jnp.abs(Cd), axis=1)
    e = jnp.where(rn > 0, 1.0 / jnp.where(rn > 0, rn, 1.0), 1.0)
    Cs = e[:, None] * Cd
    K = Hs + (sigma + rho) * jnp.eye(n, dtype=dtype) + rho * Cs.T @ Cs
    Kinv = _inv(K)
    return Operators(d=d, e=e, kinv=lambda r: Kinv @ r, cs=lambda x: Cs @ x, cst=lambda y: Cs.T @ y)


class Scaled(NamedTuple):
    """A QP in the solver's scaled units (xs = x / d, rows e * C x) and what every piece of ``solve`` reads."""

    qp: QP  # the original data
    ops: Operators
    fs: jax.Array  # d * f
    lbs: jax.Array  # lb / d
    ubs: jax.Array
    ls: jax.Array  # e * l
    us: jax.Array
    mus: jax.Array | None  # the rows' penalties mu / e (None: hard rows)
    tol: float  # absolute tolerance (``_tol``)
    u_fin: jax.Array  # u, its infinite entries 0 (the primal residual's scale)
    scale_d: jax.Array  # 1 + |f|_inf (the dual residual's scale)


class ADMMState(NamedTuple):
    """The ADMM iterate on the scaled problem; dyb, dyc: the last multiplier step (hard rows: the
    infeasibility certificate reads it; zeros otherwise)."""

    xs: jax.Array
    zb: jax.Array
    zc: jax.Array
    yb: jax.Array
    yc: jax.Array
    dyb: jax.Array
    dyc: jax.Array


class Outcome(NamedTuple):
    """A solve path's answer before ``_finish`` reports it: the point (original units), the rows paid
    for, whether a polish was accepted, whether it converged, and an infeasibility certificate."""

    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array
    sat: jax.Array
    polished: jax.Array
    converged: jax.Array
    certificate: jax.Array


def solve(qp: QP, settings: Settings = Settings(), warm: Warm | None = None,
          ops: Operators | None = None, budget=None) -> Result:
    """Solve one QP. Batch with ``jax.vmap``; jit at the caller's boundary.

    The pieces: ``_scaled`` (the problem in scaled units), ``_init`` (the ADMM state, cold or warm),
    ``_admm`` (iterations), ``_polish_admm`` (the active-set polish of an iterate), ``_fallback`` (the
    interior point and its polish), ``_finish`` (residuals, status, ``Result``).

    Args:
        qp: the problem data.
        settings: static solver settings.
        warm: a warm start (ADMM from it), or None (cold: ``iters_cold``, and without ``ops`` the
            interior point directly when ``settings.cold_ipm``).
        ops: the scaled problem's linear maps when the caller knows a structure (they must describe
            exactly ``qp``); None builds them densely.
        budget: a traced ADMM iteration budget replacing the static one (``early_exit`` only: it bounds
            the while loop), so that one compiled solver serves QPs with different budgets.

    Returns:
        ``Result``: the solution (inside the box), multipliers, residuals, ADMM iterations run and
        status flags (converged, polished, relaxed, infeasible, fallback); it never raises.
    """
    sp = _scaled(qp, settings, ops)
    if warm is None and ops is None and settings.cold_ipm:
        out = _fallback(sp, settings, (qp.f, qp.l, qp.u, qp.lb, qp.ub, jnp.arange(qp.C.shape[0])))
        return _finish(sp, settings, out, jnp.array(0, jnp.int32), jnp.array(True), None)
    return _finish(sp, settings, *_run_admm(sp, settings, _init(sp, warm), warm is not None, budget))


def _scaled(qp: QP, settings: Settings, ops: Operators | None) -> Scaled:
    f, l, u, lb, ub = qp.f, qp.l, qp.u, qp.lb, qp.ub
    tol = _tol(settings, f.dtype)
    mu = settings.penalty
    if ops is None:
        ops = dense_operators(qp, settings)
    d, e = ops.d, ops.e
    mus = mu / e if mu != float("inf") else None
    return Scaled(qp, ops, d * f, lb / d, ub / d, e * l, e * u, mus, tol, jnp.where(jnp.isfinite(u), u, 0.0),
                  1.0 + jnp.max(jnp.abs(f)))


def _init(sp: Scaled, warm: Warm | None) -> ADMMState:
    """The ADMM's start: zero (cold) or the warm start in scaled units (row multipliers within the penalty)."""
    n, m, dtype = sp.fs.shape[0], sp.ls.shape[0], sp.fs.dtype
    d, e = sp.ops.d, sp.ops.e
    if warm is None:
        xs0 = jnp.zeros(n, dtype)
        yb0 = jnp.zeros(n, dtype)
        yc0 = jnp.zeros(m, dtype)
    else:
        xs0 = warm.x / d
        yb0 = warm.y_box * d
        yc0 = warm.y_c / e
        if sp.mus is not None:
            yc0 = jnp.clip(yc0, -sp.mus, sp.mus)
    return ADMMState(xs0, jnp.clip(xs0, sp.lbs, sp.ubs), sp.ops.cs(xs0), yb0, yc0, jnp.zeros(n, dtype),
                     jnp.zeros(m, dtype))


def _admm(sp: Scaled, settings: Settings, state: ADMMState, k: int) -> ADMMState:
    """k ADMM iterations (OSQP's, on the scaled problem) from ``state``."""
    rho, sigma, alpha = settings.rho, settings.sigma, settings.alpha
    soft = sp.mus is not None
    ops = sp.ops

    def prox_rows(v):
        """z and y of the row update: projection (hard) or l1-distance prox (soft)."""
        p = jnp.clip(v, sp.ls, sp.us)
        y = rho * (v - p)
        if soft:
            y = jnp.clip(y, -sp.mus, sp.mus)
        return v - y / rho, y

    def body(_, c):
        # the iterate packed as (3, n) [xs; zb; yb] and (2, m) [zc; yc] (+ the multiplier steps when the rows
        # are hard, for the certificate): one fused update per stack instead of one per vector (docs/performance.md)
        (xs, zb, yb), (zc, yc) = c[0], c[1]
        rhs = sigma * xs - sp.fs + rho * zb - yb + ops.cst(rho * zc - yc)
        xt = ops.kinv(rhs)
        zct = ops.cs(xt)
        xs = alpha * xt + (1 - alpha) * xs
        wb = alpha * xt + (1 - alpha) * zb
        wc = alpha * zct + (1 - alpha) * zc
        vb = wb + yb / rho
        zb_new = jnp.clip(vb, sp.lbs, sp.ubs)
        yb_new = rho * (vb - zb_new)
        zc_new, yc_new = prox_rows(wc + yc / rho)
        out = (jnp.stack([xs, zb_new, yb_new]), jnp.stack([zc_new, yc_new]))
        return out if soft else out + (yb_new - yb, yc_new - yc)

    s = state
    c = (jnp.stack([s.xs, s.zb, s.yb]), jnp.stack([s.zc, s.yc])) + (() if soft else (s.dyb, s.dyc))
    c = jax.lax.fori_loop(0, k, body, c)
    (xs, zb, yb), (zc, yc) = c[0], c[1]
    return ADMMState(xs, zb, zc, yb, yc, *((s.dyb, s.dyc) if soft else c[2:]))


def _admm_point(sp: Scaled, state: ADMMState):
    """The ADMM iterate in original units (the box is hard, so clip), the rows paid for (the multiplier at
    the penalty) with the side they miss, and the primal residual's scale."""
    d, e = sp.ops.d, sp.ops.e
    m = sp.ls.shape[0]
    x_a = jnp.clip(d * state.zb, sp.qp.lb, sp.qp.ub)
    sat = (jnp.abs(state.yc) >= sp.mus * (1 - 1e-9)) if sp.mus is not None else jnp.zeros(m, bool)
    scale_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(x_a)), jnp.max(jnp.abs(sp.u_fin), initial=0.0))
    return x_a, state.yb / d, state.yc * e, sat, jnp.where(sat, jnp.sign(state.yc), 0.0), scale_p


def _polish_admm(sp: Scaled, settings: Settings, state: ADMMState):
    """Polish rounds: the first guesses the active set from the ADMM iterate, later ones
    from the previous round (a primal-dual active-set step); keep the first accepted.
    early_exit: a while loop that stops at it (under vmap, once every lane has one).
    Returns ((x, y_box, y_c), accepted)."""
    qp, ops = sp.qp, sp.ops
    d, e = ops.d, ops.e
    mu = settings.penalty if sp.mus is not None else 0.0
    x_a, yb_a, yc_a, sat, sat_sign, scale_p = _admm_point(sp, state)
    acc = Accuracy(sp.tol, scale_p, sp.scale_d)

    def one_round(c):
        r, (zb, zc, yb, yc), x_p, yb_p, yc_p, ok_p = c
        pt = Point(zb, zc, yb, yc, sp.lbs, sp.ubs, sp.ls, sp.us, sat, sat_sign)
        if ops.hinv is None:
            x_r, yb_r, yc_r, ok_r = _polish(qp, ops, pt, mu, settings.polish_rows, acc)
        else:
            x_r, yb_r, yc_r, ok_r = _polish_tiers(qp, ops, pt, mu, settings, acc)
        take = ok_r & ~ok_p
        x_p = jnp.where(take, jnp.clip(x_r, qp.lb, qp.ub), x_p)
        yb_p = jnp.where(take, yb_r, yb_p)
        yc_p = jnp.where(take, yc_r, yc_p)
        xs_r = x_r / d
        return r + 1, (xs_r, ops.cs(xs_r), yb_r * d, yc_r / e), x_p, yb_p, yc_p, ok_p | ok_r

    c = (jnp.array(0, jnp.int32), (state.zb, state.zc, state.yb, state.yc), x_a, yb_a, yc_a, jnp.array(False))
    c = _rounds(one_round, c, settings)
    return c[2:5], c[5]


def _rounds(one_round, c, settings: Settings):
    """Up to ``polish_rounds`` rounds of ``one_round`` on the carry c = (round, ..., accepted): under
    early_exit a while loop to the first accepted round (under vmap, until every lane has one),
    otherwise all of them unrolled (reverse-mode AD)."""
    if settings.early_exit:
        return jax.lax.while_loop(lambda c: ~c[-1] & (c[0] < settings.polish_rounds), one_round, c)
    for _ in range(settings.polish_rounds):
        c = one_round(c)
    return c


def _residuals(sp: Scaled, x, y_b, y_c, sat):
    """(primal residual of the box and the rows not paid for, dual residual, max row violation)."""
    H, f, C, l, u, lb, ub = sp.qp
    Cx = _cx(sp.ops, x)
    viol_rows = _row_violation(Cx, l, u)
    box = jnp.max(jnp.maximum(jnp.maximum(lb - x, x - ub), 0.0))
    prim = jnp.maximum(box, jnp.max(jnp.where(sat, 0.0, viol_rows), initial=0.0))
    dual = jnp.max(jnp.abs(H @ x + f + y_b + _ctx(sp.ops, y_c)))
    return prim, dual, jnp.max(viol_rows, initial=0.0)


def _fallback(sp: Scaled, settings: Settings, inp) -> Outcome:
    """The interior point from scratch, then the dense polish on the active set it identifies.
    ``inp``: the traced data it reads, (f, l, u, lb, ub, row indices), passed in so that a while loop's
    barrier can tie them to its carry (XLA would otherwise hoist the loop-invariant body and run it always)."""
    H, C = sp.qp.H, sp.qp.C
    ops = sp.ops
    d, e = ops.d, ops.e
    n, m, dtype = sp.fs.shape[0], sp.ls.shape[0], sp.fs.dtype
    soft = sp.mus is not None
    mu = settings.penalty
    f_, l_, u_, lb_, ub_, idx = inp
    Cd = C if ops.rows is None else ops.rows(idx)  # the dense C only here (structured callers)
    q = QP(H, f_, Cd, l_, u_, lb_, ub_)
    Hs, Cs = d[:, None] * H * d[None, :], e[:, None] * Cd * d[None, :]
    fs_, ls_, us_, lbs_, ubs_ = d * f_, e * l_, e * u_, lb_ / d, ub_ / d
    mu_o = mu if soft else _HARD_PENALTY[jnp.dtype(dtype) == jnp.float64] * (1.0 + jnp.max(jnp.abs(f_)))
    xs, z, _, t, w = _ipm(Hs, fs_, Cs, ls_, us_, lbs_, ubs_, mu_o / e, settings.ipm_iters, settings.early_exit)
    yb, yc = z[:n] - z[n:2 * n], z[2 * n:2 * n + m] - z[2 * n + m:]
    mus_ = mu_o / e
    u_f = jnp.where(jnp.isfinite(u_), u_, 0.0)
    sc_d = 1.0 + jnp.max(jnp.abs(f_))

    def saturated(zc, yc):
        """Rows paid for: the primal-dual active-set rule for the l1 penalty's prox (ADMM's
        ``prox_rows`` with unit step): v = Cx + y beyond its bound by at least the penalty."""
        if not soft:  # hard rows: nothing is paid for; a row the penalty point misses is a violation
            return jnp.zeros(m, bool), jnp.zeros(m, dtype)
        v = zc + yc
        hi = jnp.isfinite(us_) & (v - jnp.where(jnp.isfinite(us_), us_, 0.0) >= mus_)
        lo = jnp.isfinite(ls_) & (jnp.where(jnp.isfinite(ls_), ls_, 0.0) - v >= mus_) & ~hi
        return hi | lo, jnp.where(hi, 1.0, jnp.where(lo, -1.0, 0.0))

    def one_round(c):
        r, (zb, zc, yb, yc), x_p, yb_p, yc_p, sat_p, ok_p = c
        sat, sat_sign = saturated(zc, yc)
        sc_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(d * zb)), jnp.max(jnp.abs(u_f), initial=0.0))
        x_r, yb_r, yc_r, ok_r = _polish(q, ops, Point(zb, zc, yb, yc, lbs_, ubs_, ls_, us_, sat, sat_sign),
                                        mu if soft else 0.0, settings.ipm_rows, Accuracy(sp.tol, sc_p, sc_d))
        take = ok_r & ~ok_p
        x_p = jnp.where(take, jnp.clip(x_r, lb_, ub_), x_p)
        yb_p, yc_p = jnp.where(take, yb_r, yb_p), jnp.where(take, yc_r, yc_p)
        sat_p = jnp.where(take, sat, sat_p)
        xs_r = x_r / d
        return r + 1, (xs_r, Cs @ xs_r, yb_r * d, yc_r / e), x_p, yb_p, yc_p, sat_p, ok_p | ok_r

    sat0, _ = saturated(Cs @ xs, yc)
    c = (jnp.array(0, jnp.int32), (xs, Cs @ xs, yb, yc), jnp.clip(d * xs, lb_, ub_), yb / d, yc * e, sat0,
         jnp.array(False))
    _, _, x_f, yb_f, yc_f, sat_i, ok_r = _rounds(one_round, c, settings)
    ok_f = ok_r  # the interior point's residual test alone can pass points 1e-3 off (docs/solver.md)
    if soft:
        cert_f = jnp.array(False)
    else:  # Farkas: y = z / |z| >= 0 with G'y ~ 0 and h'y < 0 proves G x <= h empty
        h = jnp.concatenate([ubs_, -lbs_, jnp.where(jnp.isfinite(us_), us_, 0.0),
                             jnp.where(jnp.isfinite(ls_), -ls_, 0.0)])
        y = z / jnp.maximum(jnp.max(z), jnp.finfo(dtype).tiny)
        Gty = y[:n] - y[n:2 * n] + Cs.T @ (y[2 * n:2 * n + m] - y[2 * n + m:])
        cert_f = ~ok_f & (jnp.max(jnp.abs(Gty)) <= 1e-6) & (h @ y < -1e-6)
    return Outcome(x_f, yb_f, yc_f, sat_i, ok_r, ok_f, cert_f)


def _run_admm(sp: Scaled, settings: Settings, init: ADMMState, warm: bool, budget):
    """ADMM in chunks of polish_every iterations with a polish after each; the first accepted
    polish is kept. early_exit stops there (a while loop: forward-mode differentiable only);
    otherwise every chunk runs (a fixed schedule, reverse-mode differentiable). Then the fallback for
    the QPs no polish solved. Returns (Outcome, ADMM iterations run, fallback used, last ADMMState)."""
    qp = sp.qp
    n, m, dtype = sp.fs.shape[0], sp.ls.shape[0], sp.fs.dtype
    iters = settings.iters if warm else settings.iters_cold
    chunk = settings.polish_every if (settings.polish and settings.polish_every) else iters
    n_chunks = -(-iters // chunk)
    if budget is not None:
        if not settings.early_exit:
            raise ValueError("a traced budget needs early_exit=True (the fixed schedule is static)")
        chunk = settings.polish_every if (settings.polish and settings.polish_every) else settings.iters
        n_chunks = 2  # anything > 1: the while loop below, bounded by the budget

    def run_chunk(c):
        state, best, ok, it = c
        state = _admm(sp, settings, state, chunk)
        if settings.polish:
            sol, ok_r = _polish_admm(sp, settings, state)
            take = ok_r & ~ok
            best = jax.tree.map(lambda a, b: jnp.where(take, a, b), sol, best)
            ok = ok | ok_r
        return state, best, ok, it + chunk

    c0 = (init, (jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.zeros(m, dtype)), jnp.array(False),
          jnp.array(0, jnp.int32))
    if settings.early_exit and n_chunks > 1:
        limit = n_chunks * chunk if budget is None else -(-budget // chunk) * chunk
        c = jax.lax.while_loop(lambda c: ~c[2] & (c[3] < limit), run_chunk, c0)
    else:
        c = jax.lax.fori_loop(0, n_chunks, lambda _, c: run_chunk(c), c0)
    state, (x_p, yb_p, yc_p), ok_p, iters_run = c
    x_a, yb_a, yc_a, sat, _, scale_p = _admm_point(sp, state)
    prim_a, dual_a, _ = _residuals(sp, x_a, yb_a, yc_a, sat)
    ok_a = (prim_a <= sp.tol * scale_p) & (dual_a <= sp.tol * sp.scale_d)
    out = Outcome(jnp.where(ok_p, x_p, x_a), jnp.where(ok_p, yb_p, yb_a), jnp.where(ok_p, yc_p, yc_a), sat, ok_p,
                  ok_p | ok_a, jnp.array(False))
    used = jnp.array(False)
    if settings.fallback:
        # every QP the polish did not solve (an unpolished ADMM point may pass the residual test
        # and still be off by more than its residuals suggest); under vmap the while loop runs
        # its body once when any lane needs it, and not at all otherwise
        need = ~ok_p
        fallback_in = (qp.f, qp.l, qp.u, qp.lb, qp.ub, jnp.arange(m))
        if settings.early_exit:
            def body(c):
                inp, _ = jax.lax.optimization_barrier((fallback_in, c))
                return (*_fallback(sp, settings, inp), jnp.array(True))

            res = jax.lax.while_loop(lambda c: need & ~c[-1], body, (*out, jnp.array(False)))
            used, out = res[-1], Outcome(*res[:-1])
        else:
            out = jax.tree.map(lambda a, b: jnp.where(need, a, b), _fallback(sp, settings, fallback_in), out)
            used = need
    return out, iters_run, used, state


def _finish(sp: Scaled, settings: Settings, out: Outcome, iters_run, used, state: ADMMState | None) -> Result:
    """Residuals of the answer, its status (relaxed, infeasible: the box, the interior point's Farkas
    certificate or, hard rows, OSQP's on the ADMM's last multiplier step), and the ``Result``."""
    qp = sp.qp
    soft = sp.mus is not None
    x, y_b, y_c, sat, ok_p, converged, cert_i = out
    scale_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(x)), jnp.max(jnp.abs(sp.u_fin), initial=0.0))
    prim, dual, viol = _residuals(sp, x, y_b, y_c, sat)

    box_empty = jnp.any(qp.lb > qp.ub)
    if soft:
        # some row is paid for, not met: the penalty's slope is active, or the returned point
        # misses a row by far more than the solver's accuracy (ADMM still accumulating it)
        relaxed = jnp.any(sat) | (viol > 1e-3 * scale_p)
        cert = jnp.array(False)
    else:
        relaxed = jnp.array(False)
        cert = cert_i
    if not soft and state is not None:
        # OSQP primal infeasibility certificate on the last multiplier step (scaled).
        dyb, dyc, ls, us, lbs, ubs = state.dyb, state.dyc, sp.ls, sp.us, sp.lbs, sp.ubs
        dy_n = jnp.maximum(jnp.max(jnp.abs(dyc), initial=0.0), jnp.max(jnp.abs(dyb)))
        At_dy = dyb + sp.ops.cst(dyc)
        sup = (jnp.sum(jnp.where(dyc > 0, jnp.where(jnp.isfinite(us), us * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.where(dyc < 0, jnp.where(jnp.isfinite(ls), ls * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.maximum(dyb, 0) * ubs + jnp.minimum(dyb, 0) * lbs))
        cert |= (dy_n > 0) & (jnp.max(jnp.abs(At_dy)) <= 1e-6 * dy_n) & (sup < -1e-6 * dy_n) & ~converged
    infeasible = box_empty | cert
    status = jnp.where(infeasible, INFEASIBLE,
                       jnp.where(relaxed, RELAXED, jnp.where(converged, SOLVED, MAX_ITER)))
    return Result(
        x=x, y_box=y_b, y_c=y_c, iters=iters_run, prim_res=prim, dual_res=dual,
        violation=viol, converged=converged, polished=ok_p, relaxed=relaxed,
        infeasible=infeasible, status=status, fallback=used,
    )


# hard rows (penalty = inf) in the interior point: an l1 penalty of this times 1 + |f|_inf, so that a
# feasible QP's multipliers stay below it and an infeasible one's rows saturate (float64, float32)
_IPM_DELTA = 1e-10
_IPM_FLOOR = {True: 1e-14, False: 1e-8}
_HARD_PENALTY = {True: 1e8, False: 1e4}


def _cx(ops: Operators, x):
    """C x from the scaled operators (Cs = E C D): structured when ``ops`` is; no dense C product."""
    return ops.cs(x / ops.d) / ops.e


def _ctx(ops: Operators, y):
    """C' y from the scaled operators."""
    return ops.cst(y / ops.e) / ops.d


class Point(NamedTuple):
    """A scaled primal-dual point a polish guesses its active set from (box and row z, their multipliers),
    the scaled bounds it is read against, and the rows the penalty pays for (``sat``; ``sat_sign``: the
    side they miss, +1 above u, -1 below l)."""

    zb: jax.Array
    zc: jax.Array
    yb: jax.Array
    yc: jax.Array
    lbs: jax.Array
    ubs: jax.Array
    ls: jax.Array
    us: jax.Array
    sat: jax.Array
    sat_sign: jax.Array


class Accuracy(NamedTuple):
    """The acceptance test's absolute tolerance and its primal and dual scales."""

    tol: float
    scale_p: jax.Array
    scale_d: jax.Array


class ActiveSet(NamedTuple):
    """The guessed active set: box entries at lb, at ub; rows at l, at u."""

    box_lo: jax.Array
    box_hi: jax.Array
    row_lo: jax.Array
    row_hi: jax.Array


def _guess(pt: Point) -> ActiveSet:
    """Active set guessed from a (scaled) primal-dual point: OSQP's polish rule."""
    box_lo = pt.zb - pt.lbs < -pt.yb
    box_hi = (pt.ubs - pt.zb < pt.yb) & ~box_lo
    row_lo = (pt.zc - pt.ls < -pt.yc) & ~pt.sat
    row_hi = (pt.us - pt.zc < pt.yc) & ~pt.sat & ~row_lo
    return ActiveSet(box_lo, box_hi, row_lo, row_hi)


def _compact(active, k, dtype):
    """Indices of the first k True entries (padded with 0) and a mask of the real ones. A
    cumulative sum and a scatter: much cheaper than top_k on CPU. The polish is accepted only
    when all active entries fit (sum(active) <= k), so which k are kept otherwise is moot."""
    pos = jnp.where(active, jnp.cumsum(active) - 1, k)
    idx = jnp.zeros(k, jnp.int32).at[pos].set(jnp.arange(active.shape[0], dtype=jnp.int32), mode="drop")
    return idx, (jnp.arange(k) < jnp.sum(active)).astype(dtype)


def _accept(qp: QP, ops: Operators, x_p, y_b, y_c, act: ActiveSet, pt: Point, mu, acc: Accuracy):
    """An active-set solution (x_p, y_b, y_c) is the QP's when it is primal and dual feasible."""
    H, f, C, l, u, lb, ub = qp
    Cx = _cx(ops, x_p)
    tp, td = acc.tol * acc.scale_p, acc.tol * acc.scale_d
    box_viol = jnp.max(jnp.maximum(jnp.maximum(lb - x_p, x_p - ub), 0.0))
    row_viol = jnp.max(jnp.where(pt.sat, 0.0, _row_violation(Cx, l, u)), initial=0.0)
    sat_ok = jnp.all(jnp.where(pt.sat_sign > 0, Cx - u >= -tp, True) & jnp.where(pt.sat_sign < 0, l - Cx >= -tp, True))
    sign_ok = (jnp.all(jnp.where(act.box_lo, y_b <= td, True) & jnp.where(act.box_hi, y_b >= -td, True))
               & jnp.all(jnp.where(act.row_lo, y_c <= td, True) & jnp.where(act.row_hi, y_c >= -td, True)))
    if mu:
        sign_ok &= jnp.all(jnp.abs(y_c) <= mu * (1 + 1e-9) + td)
    return (box_viol <= tp) & (row_viol <= tp) & sat_ok & sign_ok


def _polish_tiers(qp: QP, ops: Operators, pt: Point, mu, settings: Settings, acc: Accuracy):
    """The range-space polish, first with the small (box, rows) capacity ``polish_first``, then
    ``polish_mid``, then the full (polish_active, polish_rows) one, each only where the guessed active
    set did not fit the one before. Its Gauss-Jordan inverse costs about k^2 per step over k steps, and
    most closed-loop MPC QPs have under 8 active bounds and at most 1 active row (docs/solver.md)."""
    def tier(p, kb, kr):
        return _polish_range(qp, ops, p, mu, kb, kr, acc)  # x, y_box, y_c, ok, fits

    tiers = [t for t in (settings.polish_first, settings.polish_mid) if t is not None]
    tiers.append((settings.polish_active, settings.polish_rows))
    out = tier(pt, *tiers[0])
    for t in tiers[1:]:
        out = _escalate(out, pt, lambda p, t=t: tier(p, *t), settings.early_exit)
    return out[:4]


def _escalate(out, pt: Point, fn, early_exit):
    """out (x, y_box, y_c, ok, fits) replaced by fn(pt) where its active set did not fit. early_exit:
    a while loop run at most once (under vmap: once, masked, when any lane needs it); otherwise fn
    always runs and is selected where needed."""
    if not early_exit:
        return jax.tree.map(lambda a, b: jnp.where(out[4], a, b), tuple(out), tuple(fn(pt)))

    def body(c):
        # the barrier ties the inputs to the carry: XLA would otherwise hoist the loop-invariant
        # body out of the loop and run it always
        p, _ = jax.lax.optimization_barrier((pt, c))
        return (*fn(p), jnp.array(True))

    return jax.lax.while_loop(lambda c: ~c[5], body, (*out, out[4]))[:5]


def _polish_range(qp: QP, ops: Operators, pt: Point, mu, kb: int, kr: int, acc: Accuracy):
    """Range-space solve on the guessed active set with a known H^-1. Equality rows: the kb most
    likely active box entries and kr general rows; the Schur complement A H^-1 A' is a gather of
    H^-1 for the box part, so its cost is in the (few) general rows. Returns x, y_box, y_c, ok, fits."""
    H, f, C, l, u, lb, ub = qp
    hinv = ops.hinv
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    kb, kr = min(kb, n), min(kr, m)
    act = _guess(pt)
    box, row = act.box_lo | act.box_hi, act.row_lo | act.row_hi

    iB, eB = _compact(box, kb, dtype)
    iR, eR = _compact(row, kr, dtype)
    f_p = f + _ctx(ops, pt.sat_sign * mu)  # saturated rows: the penalty's slope
    Hf = hinv @ f_p
    CR = (C[iR] if ops.rows is None else ops.rows(iR)) * eR[:, None]
    HCt = hinv @ CR.T  # (n, kr)
    bB = eB * jnp.where(act.box_lo[iB], lb[iB], ub[iB])
    bR = eR * jnp.where(act.row_lo[iR], jnp.where(jnp.isfinite(l[iR]), l[iR], 0.0),
                        jnp.where(jnp.isfinite(u[iR]), u[iR], 0.0))
    S_BB = hinv[iB][:, iB] * (eB[:, None] * eB[None, :])
    S_BR = HCt[iB] * eB[:, None]
    S = jnp.concatenate([jnp.concatenate([S_BB, S_BR], axis=1),
                         jnp.concatenate([S_BR.T, CR @ HCt], axis=1)])
    e_k = jnp.concatenate([eB, eR])
    S = S + jnp.diag(1.0 - e_k)  # unused slots: lambda = 0
    rhs = -jnp.concatenate([bB + eB * Hf[iB], bR + CR @ Hf])
    delta = 1e-12 if dtype == jnp.float64 else 1e-6  # dependent active rows (a velocity row = a box row)
    k = kb + kr
    Sinv = _inv(S + delta * jnp.trace(S) / k * jnp.eye(k, dtype=dtype))

    def apply_At(lam):  # A' lam, (n,)
        return jnp.zeros(n, dtype).at[iB].add(lam[:kb] * eB) + CR.T @ lam[kb:]

    def apply_A(x):
        return jnp.concatenate([eB * x[iB], CR @ x])

    lam = Sinv @ rhs
    x_p = -(Hf + hinv @ apply_At(lam))
    b = jnp.concatenate([bB, bR])
    for _ in range(2):  # iterative refinement on the KKT system [H A'; A 0] (f32: H^-1 and S are inexact)
        r1 = -(H @ x_p + f_p + apply_At(lam))
        Hr = hinv @ r1
        dlam = Sinv @ (apply_A(Hr) - (b - apply_A(x_p)))
        lam = lam + dlam
        x_p = x_p + Hr - hinv @ apply_At(dlam)
    lB, lR = lam[:kb] * eB, lam[kb:] * eR
    y_b = jnp.zeros(n, dtype).at[iB].add(lB)
    y_c = jnp.zeros(m, dtype).at[iR].add(lR) + pt.sat_sign * mu
    fits = (jnp.sum(box) <= kb) & (jnp.sum(row) <= kr)
    ok = _accept(qp, ops, x_p, y_b, y_c, act, pt, mu, acc) & fits & jnp.all(jnp.isfinite(lam))
    return x_p, y_b, y_c, ok, fits


def _polish(qp: QP, ops: Operators, pt: Point, mu, k: int, acc: Accuracy):
    """Exact solve on the active set guessed from the ADMM iterate (OSQP's rule, scaled), with up to
    k general rows active: a dense (n + k) KKT inverse. Returns x (unclipped), y_box, y_c, ok."""
    H, f, C, l, u, lb, ub = qp
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    k = min(k, m)
    act = _guess(pt)
    active = act.row_lo | act.row_hi
    n_active = jnp.sum(active)

    free = (~(act.box_lo | act.box_hi)).astype(dtype)
    xb = jnp.where(act.box_lo, lb, jnp.where(act.box_hi, ub, 0.0))
    f_p = f + _ctx(ops, pt.sat_sign * mu)  # saturated rows: penalty slope, eq. of the l1 term
    Ht = free[:, None] * H * free[None, :] + jnp.diag(1.0 - free)
    rx = free * (-f_p - H @ xb) + xb

    if k > 0:
        idx, e_k = _compact(active, k, dtype)
        tgt = jnp.where(act.row_lo[idx], jnp.where(jnp.isfinite(l[idx]), l[idx], 0.0),
                        jnp.where(jnp.isfinite(u[idx]), u[idx], 0.0))
        Ck = e_k[:, None] * C[idx] * free[None, :]
        rc = e_k * (tgt - C[idx] @ xb)
        delta = 1e-10 if dtype == jnp.float64 else 1e-6
        top = jnp.concatenate([Ht, Ck.T], axis=1)
        K_exact = jnp.concatenate([top, jnp.concatenate([Ck, -jnp.diag(1.0 - e_k)], axis=1)], axis=0)
        K_reg = K_exact - jnp.diag(jnp.concatenate([jnp.zeros(n, dtype), delta * e_k]))
        rhs = jnp.concatenate([rx, rc])
    else:
        K_exact = K_reg = Ht
        rhs = rx
    Kinv = _inv(K_reg)  # quasi-definite: Ht PD, -(1 - e_k) - delta e_k < 0
    sol = Kinv @ rhs
    for _ in range(3):  # iterative refinement against the unregularised system
        sol = sol + Kinv @ (rhs - K_exact @ sol)
    x_p = sol[:n]
    y_c = pt.sat_sign * mu
    if k > 0:
        y_c = y_c.at[idx].add(sol[n:] * e_k)
    g = H @ x_p + f + _ctx(ops, y_c)
    y_b = -g * (1.0 - free)
    ok = _accept(qp, ops, x_p, y_b, y_c, act, pt, mu, acc) & (n_active <= k) & jnp.all(jnp.isfinite(sol))
    return x_p, y_b, y_c, ok  # unclipped: the next round reads its box violations


def _ipm(Hs, fs, Cs, ls, us, lbs, ubs, mus, iters, early_exit=False):
    """Mehrotra predictor-corrector interior point (Mehrotra 1992; the QP form of Vandenberghe's CVXOPT
    notes) on the scaled problem, ``iters`` iterations, no branches: the fallback for the QPs the ADMM
    and its polish leave unconverged, whatever the size of the active set.

    Inequalities G x <= h stacked as [x <= ub; -x <= -lb; Cx <= u; -Cx <= -l] (infinite sides masked
    out), slacks s, multipliers z. A soft row (``mus`` not None: the exact l1 penalty) gets an elastic
    variable t >= 0 with cost mus t, G x - t + s = h; its multiplier is then bounded, 0 <= z <= mus,
    with w = mus - z >= 0 the multiplier of t >= 0 (kept exact: dw = -dz). Eliminating ds, dt leaves one
    (n, n) SPD system per direction, Hs + G' W G with W = 1 / (s/z + t/w) (t = 0 for hard rows): the
    diagonal box weights plus Cs' diag(w) Cs, inverted by ``_inv`` once per iteration and used for the
    affine and the corrector directions. Returns x, z (stacked as G), s, t, w."""
    n, m = fs.shape[0], Cs.shape[0]
    dtype = fs.dtype
    fin_u, fin_l = jnp.isfinite(us), jnp.isfinite(ls)
    h = jnp.concatenate([ubs, -lbs, jnp.where(fin_u, us, 0.0), jnp.where(fin_l, -ls, 0.0)])
    act = jnp.concatenate([jnp.ones(2 * n, bool), fin_u, fin_l])
    if mus is None:
        soft = jnp.zeros(2 * n + 2 * m, bool)
        cap = jnp.ones(2 * n + 2 * m, dtype)
    else:
        soft = jnp.concatenate([jnp.zeros(2 * n, bool), fin_u, fin_l])
        cap = jnp.concatenate([jnp.ones(2 * n, dtype), mus, mus])
    af, sf = act.astype(dtype), soft.astype(dtype)
    n_comp = jnp.sum(af) + jnp.sum(sf)

    def G(x):
        cx = Cs @ x
        return jnp.concatenate([x, -x, cx, -cx])

    def Gt(v):
        return v[:n] - v[n:2 * n] + Cs.T @ (v[2 * n:2 * n + m] - v[2 * n + m:])

    # start: x in the box; a soft row's t covers its violation there plus 1, so that s = h - G x + t >= 1
    # and the start is primal feasible on those rows; its multiplier midway in [0, mus]
    x = jnp.clip(jnp.zeros(n, dtype), lbs, ubs)
    gap = h - G(x)
    t = sf * (jnp.maximum(-gap, 0.0) + 1.0)
    s = jnp.where(act, jnp.maximum(gap + t, 1.0), 1.0)
    z = jnp.where(soft, 0.5 * cap, af)
    w = jnp.where(soft, cap - z, 1.0)

    def max_step(v, dv, mask):
        ratio = jnp.where(mask & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio))

    def body(_, c):
        x, s, z, t, w = c
        zz = jnp.where(act, z, 1.0)
        rd = Hs @ x + fs + Gt(z)
        rp = af * (G(x) + s - sf * t - h)
        mu = (jnp.sum(af * s * z) + jnp.sum(sf * t * w)) / n_comp
        W = af / (s / zz + sf * t / w + _IPM_DELTA)
        K = Hs + jnp.diag(W[:n] + W[n:2 * n]) + Cs.T @ ((W[2 * n:2 * n + m] + W[2 * n + m:])[:, None] * Cs)
        dk = 1.0 / jnp.sqrt(jnp.diag(K))  # unit diagonal first: the weights of active rows grow to ~1/mu
        Kinv = dk[:, None] * _inv(dk[:, None] * K * dk[None, :]) * dk[None, :]

        def direction(c1, c2):
            r = rp + af * c1 / zz - sf * c2 / w
            rhs = -rd - Gt(W * r)
            dx = Kinv @ rhs
            dx = dx + Kinv @ (rhs - K @ dx)  # one refinement step: K is ill-conditioned late in the run
            dz = W * (G(dx) + r)
            ds = af * (c1 - s * dz) / zz
            dt = sf * (c2 + t * dz) / w
            return dx, ds, dz, dt, -sf * dz

        def step_to_boundary(d):
            _, ds, dz, dt, dw = d
            return jnp.minimum(jnp.minimum(max_step(s, ds, act), max_step(z, dz, act)),
                               jnp.minimum(max_step(t, dt, soft), max_step(w, dw, soft)))

        aff = direction(-af * s * z, -sf * t * w)
        a = step_to_boundary(aff)
        _, ds, dz, dt, dw = aff
        mu_aff = (jnp.sum(af * (s + a * ds) * (z + a * dz)) + jnp.sum(sf * (t + a * dt) * (w + a * dw))) / n_comp
        sigma = jnp.clip(mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
        d = direction(af * (sigma * mu - s * z - ds * dz), sf * (sigma * mu - t * w - dt * dw))
        a = 0.99 * step_to_boundary(d)
        dx, ds, dz, dt, dw = d
        new = (x + a * dx, s + a * ds, z + a * dz, t + a * dt, w + a * dw)
        # converged to rounding (mu below the floor), or a step that broke down: keep the point
        go = (mu > floor) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
        return jax.tree.map(lambda a_, b_: jnp.where(go, a_, b_), new, c), ~go

    floor = _IPM_FLOOR[jnp.dtype(dtype) == jnp.float64]
    c = (x, s, z, t, w)
    if early_exit:  # under vmap: until every lane has stopped
        c = jax.lax.while_loop(lambda c: ~c[2] & (c[0] < iters), lambda c: (c[0] + 1, *body(0, c[1])),
                               (jnp.array(0, jnp.int32), c, jnp.array(False)))[1]
    else:
        c = jax.lax.fori_loop(0, iters, lambda i, c: body(i, c)[0], c)
    x, s, z, t, w = c
    return x, z, s, t, w
