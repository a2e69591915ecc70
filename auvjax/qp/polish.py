"""The active-set polish: from a primal-dual point, guess the active set, solve the equality-constrained QP
on it exactly and accept the answer only if it is primal and dual feasible (OSQP's polish, made exact).

Two solves: the dense KKT inverse (``dense``, any QP) and the range-space solve with a known H^-1
(``range_space``, in tiers of capacity, ``tiers``). ``rounds`` is the one polish-round driver the
ADMM (``admm.polish``) and the interior point (``ipm.fallback``) share.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax.qp.problem import QP, Operators, Settings, ctx, cx, inv, row_violation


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


class Iterate(NamedTuple):
    """The scaled iterate a polish round starts from: box and row values, their multipliers."""

    zb: jax.Array
    zc: jax.Array
    yb: jax.Array
    yc: jax.Array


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


class Polished(NamedTuple):
    """One polish's answer: x (unclipped: the next round reads its box violations), the multipliers,
    and whether it was accepted."""

    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array
    ok: jax.Array


class RoundCarry(NamedTuple):
    """The carry of ``rounds``: the round, the next round's start, the first accepted answer (original
    units, clipped to the box), the rows it paid for (the interior point's rounds; None for the ADMM's)
    and whether one was accepted."""

    round: jax.Array
    start: Iterate
    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array
    sat: jax.Array | None
    ok: jax.Array


class Escalation(NamedTuple):
    """``escalate``'s while-loop carry: the answer, whether its active set fitted, whether the loop ran."""

    out: Polished
    fits: jax.Array
    done: jax.Array


def rounds(one_round, c: RoundCarry, settings: Settings) -> RoundCarry:
    """Up to ``polish_rounds`` rounds of ``one_round`` on c: under early_exit a while loop to the first
    accepted round (under vmap, until every lane has one), otherwise all of them unrolled (reverse-mode AD)."""
    if settings.early_exit:
        return jax.lax.while_loop(lambda c: ~c.ok & (c.round < settings.polish_rounds), one_round, c)
    for _ in range(settings.polish_rounds):
        c = one_round(c)
    return c


def keep_first(c: RoundCarry, r: Polished, lb, ub, sat=None) -> RoundCarry:
    """The carry after a round's answer r: r taken (clipped to the box) where it is the first accepted."""
    take = r.ok & ~c.ok
    return c._replace(x=jnp.where(take, jnp.clip(r.x, lb, ub), c.x), y_b=jnp.where(take, r.y_b, c.y_b),
                      y_c=jnp.where(take, r.y_c, c.y_c),
                      sat=None if sat is None else jnp.where(take, sat, c.sat), ok=c.ok | r.ok)


def guess(pt: Point) -> ActiveSet:
    """Active set guessed from a (scaled) primal-dual point: OSQP's polish rule."""
    box_lo = pt.zb - pt.lbs < -pt.yb
    box_hi = (pt.ubs - pt.zb < pt.yb) & ~box_lo
    row_lo = (pt.zc - pt.ls < -pt.yc) & ~pt.sat
    row_hi = (pt.us - pt.zc < pt.yc) & ~pt.sat & ~row_lo
    return ActiveSet(box_lo, box_hi, row_lo, row_hi)


def compact(active, k, dtype):
    """Indices of the first k True entries (padded with 0) and a mask of the real ones. A
    cumulative sum and a scatter: much cheaper than top_k on CPU. The polish is accepted only
    when all active entries fit (sum(active) <= k), so which k are kept otherwise is moot."""
    pos = jnp.where(active, jnp.cumsum(active) - 1, k)
    idx = jnp.zeros(k, jnp.int32).at[pos].set(jnp.arange(active.shape[0], dtype=jnp.int32), mode="drop")
    return idx, (jnp.arange(k) < jnp.sum(active)).astype(dtype)


def accept(qp: QP, ops: Operators, x_p, y_b, y_c, act: ActiveSet, pt: Point, mu, *, acc: Accuracy):
    """An active-set solution (x_p, y_b, y_c) is the QP's when it is primal and dual feasible."""
    Cx = cx(ops, x_p)
    tp, td = acc.tol * acc.scale_p, acc.tol * acc.scale_d
    box_viol = jnp.max(jnp.maximum(jnp.maximum(qp.lb - x_p, x_p - qp.ub), 0.0))
    row_viol = jnp.max(jnp.where(pt.sat, 0.0, row_violation(Cx, qp.l, qp.u)), initial=0.0)
    sat_ok = jnp.all(jnp.where(pt.sat_sign > 0, Cx - qp.u >= -tp, True)
                     & jnp.where(pt.sat_sign < 0, qp.l - Cx >= -tp, True))
    sign_ok = (jnp.all(jnp.where(act.box_lo, y_b <= td, True) & jnp.where(act.box_hi, y_b >= -td, True))
               & jnp.all(jnp.where(act.row_lo, y_c <= td, True) & jnp.where(act.row_hi, y_c >= -td, True)))
    if mu:
        sign_ok &= jnp.all(jnp.abs(y_c) <= mu * (1 + 1e-9) + td)
    return (box_viol <= tp) & (row_viol <= tp) & sat_ok & sign_ok


def tiers(qp: QP, ops: Operators, pt: Point, mu, settings: Settings, acc: Accuracy) -> Polished:
    """The range-space polish, first with the small (box, rows) capacity ``polish_first``, then
    ``polish_mid``, then the full (polish_active, polish_rows) one, each only where the guessed active
    set did not fit the one before. Its Gauss-Jordan inverse costs about k^2 per step over k steps, and
    most closed-loop MPC QPs have under 8 active bounds and at most 1 active row (docs/solver.md)."""
    def tier(p, kb, kr):
        return range_space(qp, ops, p, mu, kb, kr, acc)

    sizes = [t for t in (settings.polish_first, settings.polish_mid) if t is not None]
    sizes.append((settings.polish_active, settings.polish_rows))
    out, fits = tier(pt, *sizes[0])
    for t in sizes[1:]:
        out, fits = escalate(out, fits, pt, lambda p, t=t: tier(p, *t), settings.early_exit)
    return out


def escalate(out: Polished, fits, pt: Point, fn, early_exit):
    """out replaced by fn(pt) (an (answer, fits) pair) where its active set did not fit. early_exit:
    a while loop run at most once (under vmap: once, masked, when any lane needs it); otherwise fn
    always runs and is selected where needed."""
    if not early_exit:
        new = fn(pt)
        return jax.tree.map(lambda a, b: jnp.where(fits, a, b), (out, fits), new)

    def body(c):
        # the barrier ties the inputs to the carry: XLA would otherwise hoist the loop-invariant
        # body out of the loop and run it always
        p, _ = jax.lax.optimization_barrier((pt, c))
        return Escalation(*fn(p), jnp.array(True))

    c = jax.lax.while_loop(lambda c: ~c.done, body, Escalation(out, fits, fits))
    return c.out, c.fits


def range_space(qp: QP, ops: Operators, pt: Point, mu, kb: int, kr: int, acc: Accuracy):
    """Range-space solve on the guessed active set with a known H^-1. Equality rows: the kb most
    likely active box entries and kr general rows; the Schur complement A H^-1 A' is a gather of
    H^-1 for the box part, so its cost is in the (few) general rows. Returns (``Polished``, fits)."""
    H, f, C, l, u, lb, ub = qp
    hinv = ops.hinv
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    kb, kr = min(kb, n), min(kr, m)
    act = guess(pt)
    box, row = act.box_lo | act.box_hi, act.row_lo | act.row_hi

    iB, eB = compact(box, kb, dtype)
    iR, eR = compact(row, kr, dtype)
    f_p = f + ctx(ops, pt.sat_sign * mu)  # saturated rows: the penalty's slope
    Hf = hinv @ f_p
    CR = (C[iR] if ops.rows is None else ops.rows(iR)) * eR[:, None]
    HCt = hinv @ CR.T  # (n, kr)
    bB = eB * jnp.where(act.box_lo[iB], lb[iB], ub[iB])
    bR = eR * jnp.where(act.row_lo[iR], jnp.where(jnp.isfinite(l[iR]), l[iR], 0.0),
                        jnp.where(jnp.isfinite(u[iR]), u[iR], 0.0))
    Sinv = _schur_inv(hinv, HCt, CR, iB, eB, eR)
    rhs = -jnp.concatenate([bB + eB * Hf[iB], bR + CR @ Hf])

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
    ok = accept(qp, ops, x_p, y_b, y_c, act, pt, mu, acc=acc) & fits & jnp.all(jnp.isfinite(lam))
    return Polished(x_p, y_b, y_c, ok), fits


def _schur_inv(hinv, HCt, CR, iB, eB, eR):
    """(A H^-1 A')^-1 of the active rows A (kb box entries, kr general rows), unused slots set to the identity
    and a small ridge for dependent active rows (a velocity row equal to a box row)."""
    dtype = eB.dtype
    S_BB = hinv[iB][:, iB] * (eB[:, None] * eB[None, :])
    S_BR = HCt[iB] * eB[:, None]
    S = jnp.concatenate([jnp.concatenate([S_BB, S_BR], axis=1),
                         jnp.concatenate([S_BR.T, CR @ HCt], axis=1)])
    e_k = jnp.concatenate([eB, eR])
    S = S + jnp.diag(1.0 - e_k)  # unused slots: lambda = 0
    delta = 1e-12 if dtype == jnp.float64 else 1e-6
    k = e_k.shape[0]
    return inv(S + delta * jnp.trace(S) / k * jnp.eye(k, dtype=dtype))


def dense(qp: QP, ops: Operators, pt: Point, mu, k: int, acc: Accuracy) -> Polished:
    """Exact solve on the active set guessed from the ADMM iterate (OSQP's rule, scaled), with up to
    k general rows active: a dense (n + k) KKT inverse."""
    H, f, C, l, u, lb, ub = qp
    n, m = f.shape[0], C.shape[0]
    dtype = f.dtype
    k = min(k, m)
    act = guess(pt)
    active = act.row_lo | act.row_hi
    n_active = jnp.sum(active)

    free = (~(act.box_lo | act.box_hi)).astype(dtype)
    xb = jnp.where(act.box_lo, lb, jnp.where(act.box_hi, ub, 0.0))
    f_p = f + ctx(ops, pt.sat_sign * mu)  # saturated rows: penalty slope, eq. of the l1 term
    Ht = free[:, None] * H * free[None, :] + jnp.diag(1.0 - free)
    rx = free * (-f_p - H @ xb) + xb

    if k > 0:
        idx, e_k = compact(active, k, dtype)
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
    Kinv = inv(K_reg)  # quasi-definite: Ht PD, -(1 - e_k) - delta e_k < 0
    sol = Kinv @ rhs
    for _ in range(3):  # iterative refinement against the unregularised system
        sol = sol + Kinv @ (rhs - K_exact @ sol)
    x_p = sol[:n]
    y_c = pt.sat_sign * mu
    if k > 0:
        y_c = y_c.at[idx].add(sol[n:] * e_k)
    g = H @ x_p + f + ctx(ops, y_c)
    y_b = -g * (1.0 - free)
    ok = accept(qp, ops, x_p, y_b, y_c, act, pt, mu, acc=acc) & (n_active <= k) & jnp.all(jnp.isfinite(sol))
    return Polished(x_p, y_b, y_c, ok)
