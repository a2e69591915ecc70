"""OSQP-style ADMM (Stellato et al. 2020) on the Jacobi-scaled problem, in chunks of ``polish_every``
iterations, each followed by the active-set polish; the pieces of the public ``init`` / ``update``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax.qp import polish
from auvjax.qp.problem import Scaled, Settings, Solution, Warm, residuals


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


class Packed(NamedTuple):
    """The iterate as ``iterate`` carries it: [xs; zb; yb] (3, n) and [zc; yc] (2, m), one fused update
    per stack instead of one per vector (docs/performance.md), and, hard rows only, the multiplier steps."""

    box: jax.Array
    rows: jax.Array
    dyb: jax.Array | None = None
    dyc: jax.Array | None = None


class AdmmPoint(NamedTuple):
    """The ADMM iterate in original units (clipped to the box), the rows paid for (the multiplier at
    the penalty) with the side they miss, and the primal residual's scale."""

    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array
    sat: jax.Array
    sat_sign: jax.Array
    scale_p: jax.Array


def start(sp: Scaled, warm: Warm | None) -> ADMMState:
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


def iterate(sp: Scaled, settings: Settings, state: ADMMState, k: int) -> ADMMState:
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

    def body(_, c: Packed) -> Packed:
        (xs, zb, yb), (zc, yc) = c.box, c.rows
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
        out = Packed(jnp.stack([xs, zb_new, yb_new]), jnp.stack([zc_new, yc_new]))
        return out if soft else out._replace(dyb=yb_new - yb, dyc=yc_new - yc)

    s = state
    c = Packed(jnp.stack([s.xs, s.zb, s.yb]), jnp.stack([s.zc, s.yc]), *(() if soft else (s.dyb, s.dyc)))
    c = jax.lax.fori_loop(0, k, body, c)
    (xs, zb, yb), (zc, yc) = c.box, c.rows
    return ADMMState(xs, zb, zc, yb, yc, *((s.dyb, s.dyc) if soft else (c.dyb, c.dyc)))


def point(sp: Scaled, state: ADMMState) -> AdmmPoint:
    """``AdmmPoint`` of an ADMM state (the box is hard, so clip)."""
    d, e = sp.ops.d, sp.ops.e
    m = sp.ls.shape[0]
    x_a = jnp.clip(d * state.zb, sp.qp.lb, sp.qp.ub)
    sat = (jnp.abs(state.yc) >= sp.mus * (1 - 1e-9)) if sp.mus is not None else jnp.zeros(m, bool)
    scale_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(x_a)), jnp.max(jnp.abs(sp.u_fin), initial=0.0))
    return AdmmPoint(x_a, state.yb / d, state.yc * e, sat, jnp.where(sat, jnp.sign(state.yc), 0.0), scale_p)


def converged(sp: Scaled, state: ADMMState):
    """(``AdmmPoint``, whether its residuals pass the tolerance test)."""
    a = point(sp, state)
    prim, dual, _ = residuals(sp, a.x, a.y_b, a.y_c, a.sat)
    return a, (prim <= sp.tol * a.scale_p) & (dual <= sp.tol * sp.scale_d)


def polish_state(sp: Scaled, settings: Settings, state: ADMMState):
    """Polish rounds: the first guesses the active set from the ADMM iterate, later ones
    from the previous round (a primal-dual active-set step); keep the first accepted.
    early_exit: a while loop that stops at it (under vmap, once every lane has one).
    Returns (``Solution``, accepted)."""
    qp, ops = sp.qp, sp.ops
    d, e = ops.d, ops.e
    mu = settings.penalty if sp.mus is not None else 0.0
    a = point(sp, state)
    acc = polish.Accuracy(sp.tol, a.scale_p, sp.scale_d)

    def one_round(c: polish.RoundCarry) -> polish.RoundCarry:
        s = c.start
        pt = polish.Point(s.zb, s.zc, s.yb, s.yc, sp.lbs, sp.ubs, sp.ls, sp.us, a.sat, a.sat_sign)
        if ops.hinv is None:
            r = polish.dense(qp, ops, pt, mu, settings.polish_rows, acc)
        else:
            r = polish.tiers(qp, ops, pt, mu, settings, acc)
        c = polish.keep_first(c, r, qp.lb, qp.ub)
        xs_r = r.x / d
        return c._replace(round=c.round + 1, start=polish.Iterate(xs_r, ops.cs(xs_r), r.y_b * d, r.y_c / e))

    c = polish.RoundCarry(jnp.array(0, jnp.int32), polish.Iterate(state.zb, state.zc, state.yb, state.yc),
                          a.x, a.y_b, a.y_c, None, jnp.array(False))
    c = polish.rounds(one_round, c, settings)
    return Solution(c.x, c.y_b, c.y_c), c.ok
