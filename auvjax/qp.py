"""Fixed-iteration dense QP solver in pure JAX (knows nothing of AUVs).

    minimise   1/2 x'Hx + f'x + penalty * sum_j dist(C_j x, [l_j, u_j])
    subject to lb <= x <= ub

The box is hard; the general rows l <= Cx <= u are softened with an exact l1 penalty,
so the problem is always feasible and, when the hard QP is feasible and ``penalty``
exceeds its largest multiplier, the solution is the hard QP's. ``penalty = inf`` gives
the hard QP (and an ADMM infeasibility certificate instead of relaxation).

Method: OSQP-style ADMM (Stellato et al. 2020) on the Jacobi-scaled problem, a fixed
number of iterations (static), then one active-set "polish": the equality-constrained
QP on the guessed active set is solved exactly (a dense (n + k) LU, k = the number of
general rows it may keep) and accepted only if it is primal and dual feasible; otherwise
the ADMM iterate is returned. No Python control flow on traced values: it jits, vmaps
and differentiates (through the unrolled iterations), in float64 and float32.
Statuses are reported, never raised.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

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
    polish_rows: int = 12  # general rows the polish can hold active (k)
    polish_rounds: int = 4  # active-set rounds: the ADMM guess, then primal-dual updates
    tol: float | None = None  # absolute tolerance; None = 1e-8 (float64) / 1e-6 (float32)


class Warm(NamedTuple):
    """A warm start: primal x and the box and row multipliers (original units)."""

    x: jax.Array
    y_box: jax.Array
    y_c: jax.Array


class Result(NamedTuple):
    x: jax.Array  # solution (n,), always inside the box
    y_box: jax.Array  # box multipliers (<= 0 at lb, >= 0 at ub)
    y_c: jax.Array  # row multipliers (<= 0 at l, >= 0 at u), |y_c| <= penalty
    iters: jax.Array  # ADMM iterations run (the static count)
    prim_res: jax.Array  # max violation of the box and of the rows not relaxed
    dual_res: jax.Array  # ||Hx + f + y_box + C'y_c||_inf
    violation: jax.Array  # max violation of the hard rows l <= Cx <= u (> 0 when relaxed)
    converged: jax.Array  # bool: residuals within tolerance (or polish accepted)
    polished: jax.Array  # bool: the exact active-set solution was accepted
    relaxed: jax.Array  # bool: some rows could not be met and were paid for by the penalty
    infeasible: jax.Array  # bool: empty box, or (penalty = inf) ADMM infeasibility certificate
    status: jax.Array  # int: SOLVED, MAX_ITER, RELAXED or INFEASIBLE


def _tol(settings: Settings, dtype):
    if settings.tol is not None:
        return settings.tol
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def _row_violation(Cx, l, u):
    return jnp.maximum(jnp.maximum(l - Cx, Cx - u), 0.0)


def solve(qp: QP, settings: Settings = Settings(), warm: Warm | None = None) -> Result:
    """Solve one QP. Batch with ``jax.vmap``; jit at the caller's boundary."""
    H, f, C, l, u, lb, ub = qp
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    tol = _tol(settings, dtype)
    mu = settings.penalty
    soft = mu != float("inf")
    rho, sigma, alpha = settings.rho, settings.sigma, settings.alpha
    iters = settings.iters if warm is not None else settings.iters_cold
    tiny = jnp.finfo(dtype).tiny

    # Jacobi scaling: x = d * xs, rows scaled by e, so diag(Hs) = 1 and rows have unit norm.
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(H), tiny))
    Hs = d[:, None] * H * d[None, :]
    fs = d * f
    Cd = C * d[None, :]
    rn = jnp.max(jnp.abs(Cd), axis=1)
    e = jnp.where(rn > 0, 1.0 / jnp.where(rn > 0, rn, 1.0), 1.0)
    Cs = e[:, None] * Cd
    ls, us = e * l, e * u
    lbs, ubs = lb / d, ub / d
    mus = mu / e if soft else None

    K = Hs + (sigma + rho) * jnp.eye(n, dtype=dtype) + rho * Cs.T @ Cs
    Kinv = jsl.cho_solve(jsl.cho_factor(K), jnp.eye(n, dtype=dtype))

    if warm is None:
        xs0 = jnp.zeros(n, dtype)
        yb0 = jnp.zeros(n, dtype)
        yc0 = jnp.zeros(m, dtype)
    else:
        xs0 = warm.x / d
        yb0 = warm.y_box * d
        yc0 = warm.y_c / e
        if soft:
            yc0 = jnp.clip(yc0, -mus, mus)
    zb0 = jnp.clip(xs0, lbs, ubs)
    zc0 = Cs @ xs0

    def prox_rows(v):
        """z and y of the row update: projection (hard) or l1-distance prox (soft)."""
        p = jnp.clip(v, ls, us)
        r = v - p
        y = rho * r
        if soft:
            y = jnp.clip(y, -mus, mus)
        return v - y / rho, y

    def body(_, c):
        xs, zb, zc, yb, yc, _, _ = c
        rhs = sigma * xs - fs + rho * zb - yb + Cs.T @ (rho * zc - yc)
        xt = Kinv @ rhs
        zct = Cs @ xt
        xs = alpha * xt + (1 - alpha) * xs
        wb = alpha * xt + (1 - alpha) * zb
        wc = alpha * zct + (1 - alpha) * zc
        vb = wb + yb / rho
        zb_new = jnp.clip(vb, lbs, ubs)
        yb_new = rho * (vb - zb_new)
        zc_new, yc_new = prox_rows(wc + yc / rho)
        return xs, zb_new, zc_new, yb_new, yc_new, yb_new - yb, yc_new - yc

    init = (xs0, zb0, zc0, yb0, yc0, jnp.zeros(n, dtype), jnp.zeros(m, dtype))
    xs, zb, zc, yb, yc, dyb, dyc = jax.lax.fori_loop(0, iters, body, init)

    # ADMM iterate in original units; the box is hard, so clip.
    x_a = jnp.clip(d * zb, lb, ub)
    yb_a = yb / d
    yc_a = yc * e
    sat = (jnp.abs(yc) >= mus * (1 - 1e-9)) if soft else jnp.zeros(m, bool)
    sat_sign = jnp.where(sat, jnp.sign(yc), 0.0)

    def residuals(x, y_b, y_c):
        Cx = C @ x
        viol_rows = _row_violation(Cx, l, u)
        box = jnp.max(jnp.maximum(jnp.maximum(lb - x, x - ub), 0.0))
        prim = jnp.maximum(box, jnp.max(jnp.where(sat, 0.0, viol_rows), initial=0.0))
        dual = jnp.max(jnp.abs(H @ x + f + y_b + C.T @ y_c))
        return prim, dual, jnp.max(viol_rows, initial=0.0)

    u_fin = jnp.where(jnp.isfinite(u), u, 0.0)
    scale_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(x_a)), jnp.max(jnp.abs(u_fin), initial=0.0))
    scale_d = 1.0 + jnp.max(jnp.abs(f))
    prim_a, dual_a, _ = residuals(x_a, yb_a, yc_a)
    ok_a = (prim_a <= tol * scale_p) & (dual_a <= tol * scale_d)

    x_p, yb_p, yc_p, ok_p = x_a, yb_a, yc_a, jnp.array(False)
    if settings.polish:
        # Polish rounds: the first guesses the active set from the ADMM iterate, later ones
        # from the previous round (a primal-dual active-set step); keep the first accepted.
        guess = (zb, zc, yb, yc)
        for _ in range(settings.polish_rounds):
            x_r, yb_r, yc_r, ok_r = _polish(qp, *guess, lbs, ubs, ls, us, sat, sat_sign,
                                            mu if soft else 0.0, settings.polish_rows, tol,
                                            scale_p, scale_d)
            take = ok_r & ~ok_p
            x_p = jnp.where(take, jnp.clip(x_r, qp.lb, qp.ub), x_p)
            yb_p = jnp.where(take, yb_r, yb_p)
            yc_p = jnp.where(take, yc_r, yc_p)
            ok_p = ok_p | ok_r
            guess = (x_r / d, e * (C @ x_r), yb_r * d, yc_r / e)

    x = jnp.where(ok_p, x_p, x_a)
    y_b = jnp.where(ok_p, yb_p, yb_a)
    y_c = jnp.where(ok_p, yc_p, yc_a)
    prim, dual, viol = residuals(x, y_b, y_c)
    converged = ok_p | ok_a

    box_empty = jnp.any(lb > ub)
    if soft:
        # some row is paid for, not met: the penalty's slope is active, or the returned point
        # misses a row by far more than the solver's accuracy (ADMM still accumulating it)
        relaxed = jnp.any(sat) | (viol > 1e-3 * scale_p)
        cert = jnp.array(False)
    else:
        relaxed = jnp.array(False)
        # OSQP primal infeasibility certificate on the last multiplier step (scaled).
        dy_n = jnp.maximum(jnp.max(jnp.abs(dyc), initial=0.0), jnp.max(jnp.abs(dyb)))
        At_dy = dyb + Cs.T @ dyc
        sup = (jnp.sum(jnp.where(dyc > 0, jnp.where(jnp.isfinite(us), us * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.where(dyc < 0, jnp.where(jnp.isfinite(ls), ls * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.maximum(dyb, 0) * ubs + jnp.minimum(dyb, 0) * lbs))
        cert = (dy_n > 0) & (jnp.max(jnp.abs(At_dy)) <= 1e-6 * dy_n) & (sup < -1e-6 * dy_n) & ~converged
    infeasible = box_empty | cert
    status = jnp.where(infeasible, INFEASIBLE,
                       jnp.where(relaxed, RELAXED, jnp.where(converged, SOLVED, MAX_ITER)))
    return Result(
        x=x, y_box=y_b, y_c=y_c, iters=jnp.asarray(iters), prim_res=prim, dual_res=dual,
        violation=viol, converged=converged, polished=ok_p, relaxed=relaxed,
        infeasible=infeasible, status=status,
    )


def _polish(qp, zb, zc, yb, yc, lbs, ubs, ls, us, sat, sat_sign, mu, k, tol, scale_p, scale_d):
    """Exact solve on the active set guessed from the ADMM iterate (OSQP's rule, scaled)."""
    H, f, C, l, u, lb, ub = qp
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    k = min(k, m)
    box_lo = zb - lbs < -yb
    box_hi = (ubs - zb < yb) & ~box_lo
    row_lo = (zc - ls < -yc) & ~sat
    row_hi = (us - zc < yc) & ~sat & ~row_lo
    active = row_lo | row_hi
    n_active = jnp.sum(active)

    free = (~(box_lo | box_hi)).astype(dtype)
    xb = jnp.where(box_lo, lb, jnp.where(box_hi, ub, 0.0))
    f_p = f + C.T @ (sat_sign * mu)  # saturated rows: penalty slope, eq. of the l1 term
    Ht = free[:, None] * H * free[None, :] + jnp.diag(1.0 - free)
    rx = free * (-f_p - H @ xb) + xb

    if k > 0:
        score = active.astype(dtype) + jnp.abs(yc) / (1.0 + jnp.max(jnp.abs(yc)))
        _, idx = jax.lax.top_k(score, k)
        e_k = active[idx].astype(dtype)
        tgt = jnp.where(row_lo[idx], jnp.where(jnp.isfinite(l[idx]), l[idx], 0.0),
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
    lu = jsl.lu_factor(K_reg)
    sol = jsl.lu_solve(lu, rhs)
    for _ in range(3):  # iterative refinement against the unregularised system
        sol = sol + jsl.lu_solve(lu, rhs - K_exact @ sol)
    x_p = sol[:n]
    y_c = sat_sign * mu
    if k > 0:
        y_c = y_c.at[idx].add(sol[n:] * e_k)
    g = H @ x_p + f + C.T @ y_c
    y_b = -g * (1.0 - free)

    Cx = C @ x_p
    tp, td = tol * scale_p, tol * scale_d
    box_viol = jnp.max(jnp.maximum(jnp.maximum(lb - x_p, x_p - ub), 0.0))
    row_viol = jnp.max(jnp.where(sat, 0.0, _row_violation(Cx, l, u)), initial=0.0)
    sat_ok = jnp.all(jnp.where(sat_sign > 0, Cx - u >= -tp, True) & jnp.where(sat_sign < 0, l - Cx >= -tp, True))
    sign_ok = (jnp.all(jnp.where(box_lo, y_b <= td, True) & jnp.where(box_hi, y_b >= -td, True))
               & jnp.all(jnp.where(row_lo, y_c <= td, True) & jnp.where(row_hi, y_c >= -td, True)))
    if mu:
        sign_ok &= jnp.all(jnp.abs(y_c) <= mu * (1 + 1e-9) + td)
    ok = ((box_viol <= tp) & (row_viol <= tp) & sat_ok & sign_ok & (n_active <= k)
          & jnp.all(jnp.isfinite(sol)))
    return x_p, y_b, y_c, ok  # unclipped: the next round reads its box violations
