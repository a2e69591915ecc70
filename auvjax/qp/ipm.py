"""The interior point: a Mehrotra predictor-corrector from scratch, then the dense polish on the active set
it identifies (``fallback``), for QPs the ADMM's polish left unsolved and for cold QPs (``Settings.cold_ipm``)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax.qp import polish
from auvjax.qp.problem import QP, Outcome, Scaled, Settings, inv

# hard rows (penalty = inf) in the interior point: an l1 penalty of this times 1 + |f|_inf, so that a
# feasible QP's multipliers stay below it and an infeasible one's rows saturate (float64, float32)
IPM_DELTA = 1e-10
IPM_FLOOR = {True: 1e-14, False: 1e-8}
HARD_PENALTY = {True: 1e8, False: 1e4}


class ScaledData(NamedTuple):
    """The scaled problem the interior point solves: min 1/2 x'Hs x + fs'x over lbs <= x <= ubs and
    ls <= Cs x <= us, the rows softened with penalties ``mus`` (None: hard)."""

    Hs: jax.Array
    fs: jax.Array
    Cs: jax.Array
    ls: jax.Array
    us: jax.Array
    lbs: jax.Array
    ubs: jax.Array
    mus: jax.Array | None


class IpmPoint(NamedTuple):
    """An interior-point iterate: x, slacks s of G x <= h, multipliers z, elastic variables t of the soft
    rows and their multipliers w (all stacked as G: [x <= ub; -x <= -lb; Cx <= u; -Cx <= -l])."""

    x: jax.Array
    s: jax.Array
    z: jax.Array
    t: jax.Array
    w: jax.Array


class IpmLoop(NamedTuple):
    """The early-exit loop's carry: iterations run, the iterate, whether it stopped."""

    i: jax.Array
    point: IpmPoint
    stopped: jax.Array


class FallbackInput(NamedTuple):
    """The traced data ``fallback`` reads, passed in so that a while loop's barrier can tie them to its
    carry (XLA would otherwise hoist the loop-invariant body and run it always)."""

    f: jax.Array
    l: jax.Array
    u: jax.Array
    lb: jax.Array
    ub: jax.Array
    rows: jax.Array  # the row indices (``Operators.rows`` reads them; dense callers: all rows)


class IpmData(NamedTuple):
    """What every iteration reads: the scaled problem with its inequalities stacked as G x <= h, which
    rows are active (a finite side) and soft, and the stop floor."""

    Hs: jax.Array
    fs: jax.Array
    Cs: jax.Array
    h: jax.Array
    act: jax.Array
    soft: jax.Array
    af: jax.Array  # act, soft as 0/1 of the problem's dtype
    sf: jax.Array
    n_comp: jax.Array
    floor: float


def _G(Cs, x):
    cx = Cs @ x
    return jnp.concatenate([x, -x, cx, -cx])


def _Gt(Cs, v):
    m, n = Cs.shape
    return v[:n] - v[n:2 * n] + Cs.T @ (v[2 * n:2 * n + m] - v[2 * n + m:])


def _h(lbs, ubs, ls, us):
    """The right-hand side of G x <= h (an infinite side's row is masked out, its h set to 0)."""
    return jnp.concatenate([ubs, -lbs, jnp.where(jnp.isfinite(us), us, 0.0), jnp.where(jnp.isfinite(ls), -ls, 0.0)])


def _max_step(v, dv, mask):
    ratio = jnp.where(mask & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def _start(p: ScaledData) -> tuple[IpmData, IpmPoint]:
    """G, h and the masks; the start: x in the box; a soft row's t covers its violation there plus 1, so
    that s = h - G x + t >= 1 and the start is primal feasible on those rows; its multiplier midway in
    [0, mus]."""
    Hs, fs, Cs, ls, us, lbs, ubs, mus = p
    n, m = fs.shape[0], Cs.shape[0]
    dtype = fs.dtype
    fin_u, fin_l = jnp.isfinite(us), jnp.isfinite(ls)
    h = _h(lbs, ubs, ls, us)
    act = jnp.concatenate([jnp.ones(2 * n, bool), fin_u, fin_l])
    if mus is None:
        soft = jnp.zeros(2 * n + 2 * m, bool)
        cap = jnp.ones(2 * n + 2 * m, dtype)
    else:
        soft = jnp.concatenate([jnp.zeros(2 * n, bool), fin_u, fin_l])
        cap = jnp.concatenate([jnp.ones(2 * n, dtype), mus, mus])
    af, sf = act.astype(dtype), soft.astype(dtype)
    k = IpmData(Hs, fs, Cs, h, act, soft, af, sf, jnp.sum(af) + jnp.sum(sf), IPM_FLOOR[jnp.dtype(dtype) == jnp.float64])
    x = jnp.clip(jnp.zeros(n, dtype), lbs, ubs)
    gap = h - _G(Cs, x)
    t = sf * (jnp.maximum(-gap, 0.0) + 1.0)
    s = jnp.where(act, jnp.maximum(gap + t, 1.0), 1.0)
    z = jnp.where(soft, 0.5 * cap, af)
    w = jnp.where(soft, cap - z, 1.0)
    return k, IpmPoint(x, s, z, t, w)


def _iterate(k: IpmData, c: IpmPoint) -> tuple[IpmPoint, jax.Array]:
    """One predictor-corrector step (the point kept where it converged or broke down), and whether it stopped."""
    x, s, z, t, w = c
    n, m, dtype = k.fs.shape[0], k.Cs.shape[0], k.fs.dtype
    act, soft, af, sf = k.act, k.soft, k.af, k.sf
    zz = jnp.where(act, z, 1.0)
    rd = k.Hs @ x + k.fs + _Gt(k.Cs, z)
    rp = af * (_G(k.Cs, x) + s - sf * t - k.h)
    mu = (jnp.sum(af * s * z) + jnp.sum(sf * t * w)) / k.n_comp
    W = af / (s / zz + sf * t / w + IPM_DELTA)
    K = k.Hs + jnp.diag(W[:n] + W[n:2 * n]) + k.Cs.T @ ((W[2 * n:2 * n + m] + W[2 * n + m:])[:, None] * k.Cs)
    dk = 1.0 / jnp.sqrt(jnp.diag(K))  # unit diagonal first: the weights of active rows grow to ~1/mu
    Kinv = dk[:, None] * inv(dk[:, None] * K * dk[None, :]) * dk[None, :]

    def direction(c1, c2) -> IpmPoint:
        r = rp + af * c1 / zz - sf * c2 / w
        rhs = -rd - _Gt(k.Cs, W * r)
        dx = Kinv @ rhs
        dx = dx + Kinv @ (rhs - K @ dx)  # one refinement step: K is ill-conditioned late in the run
        dz = W * (_G(k.Cs, dx) + r)
        ds = af * (c1 - s * dz) / zz
        dt = sf * (c2 + t * dz) / w
        return IpmPoint(dx, ds, dz, dt, -sf * dz)

    def step_to_boundary(d: IpmPoint):
        return jnp.minimum(jnp.minimum(_max_step(s, d.s, act), _max_step(z, d.z, act)),
                           jnp.minimum(_max_step(t, d.t, soft), _max_step(w, d.w, soft)))

    aff = direction(-af * s * z, -sf * t * w)
    a = step_to_boundary(aff)
    mu_aff = (jnp.sum(af * (s + a * aff.s) * (z + a * aff.z))
              + jnp.sum(sf * (t + a * aff.t) * (w + a * aff.w))) / k.n_comp
    sigma = jnp.clip(mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
    d = direction(af * (sigma * mu - s * z - aff.s * aff.z), sf * (sigma * mu - t * w - aff.t * aff.w))
    a = 0.99 * step_to_boundary(d)
    new = IpmPoint(x + a * d.x, s + a * d.s, z + a * d.z, t + a * d.t, w + a * d.w)
    # converged to rounding (mu below the floor), or a step that broke down: keep the point
    go = (mu > k.floor) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
    return jax.tree.map(lambda a_, b_: jnp.where(go, a_, b_), new, c), ~go


def ipm(p: ScaledData, iters: int, early_exit: bool = False) -> IpmPoint:
    """Mehrotra predictor-corrector interior point (Mehrotra 1992; the QP form of Vandenberghe's CVXOPT
    notes) on the scaled problem, ``iters`` iterations, no branches: the fallback for the QPs the ADMM
    and its polish leave unconverged, whatever the size of the active set.

    Inequalities G x <= h stacked as [x <= ub; -x <= -lb; Cx <= u; -Cx <= -l] (infinite sides masked
    out), slacks s, multipliers z. A soft row (``mus`` not None: the exact l1 penalty) gets an elastic
    variable t >= 0 with cost mus t, G x - t + s = h; its multiplier is then bounded, 0 <= z <= mus,
    with w = mus - z >= 0 the multiplier of t >= 0 (kept exact: dw = -dz). Eliminating ds, dt leaves one
    (n, n) SPD system per direction, Hs + G' W G with W = 1 / (s/z + t/w) (t = 0 for hard rows): the
    diagonal box weights plus Cs' diag(w) Cs, inverted by ``inv`` once per iteration and used for the
    affine and the corrector directions."""
    k, c = _start(p)
    if early_exit:  # under vmap: until every lane has stopped
        c = jax.lax.while_loop(lambda c: ~c.stopped & (c.i < iters),
                               lambda c: IpmLoop(c.i + 1, *_iterate(k, c.point)),
                               IpmLoop(jnp.array(0, jnp.int32), c, jnp.array(False))).point
    else:
        c = jax.lax.fori_loop(0, iters, lambda i, c: _iterate(k, c)[0], c)
    return c


def fallback(sp: Scaled, settings: Settings, inp: FallbackInput) -> Outcome:
    """The interior point from scratch, then the dense polish on the active set it identifies."""
    H, C = sp.qp.H, sp.qp.C
    ops = sp.ops
    d, e = ops.d, ops.e
    n, m, dtype = sp.fs.shape[0], sp.ls.shape[0], sp.fs.dtype
    soft = sp.mus is not None
    mu = settings.penalty
    Cd = C if ops.rows is None else ops.rows(inp.rows)  # the dense C only here (structured callers)
    q = QP(H, inp.f, Cd, inp.l, inp.u, inp.lb, inp.ub)
    Hs, Cs = d[:, None] * H * d[None, :], e[:, None] * Cd * d[None, :]
    fs_, ls_, us_, lbs_, ubs_ = d * inp.f, e * inp.l, e * inp.u, inp.lb / d, inp.ub / d
    mu_o = mu if soft else HARD_PENALTY[jnp.dtype(dtype) == jnp.float64] * (1.0 + jnp.max(jnp.abs(inp.f)))
    mus_ = mu_o / e
    p = ipm(ScaledData(Hs, fs_, Cs, ls_, us_, lbs_, ubs_, mus_), settings.ipm_iters, settings.early_exit)
    xs, z = p.x, p.z
    yb, yc = z[:n] - z[n:2 * n], z[2 * n:2 * n + m] - z[2 * n + m:]
    u_f = jnp.where(jnp.isfinite(inp.u), inp.u, 0.0)
    sc_d = 1.0 + jnp.max(jnp.abs(inp.f))
    saturated = (lambda zc, yc: _saturated(ls_, us_, mus_, zc, yc)) if soft else \
        (lambda zc, yc: (jnp.zeros(m, bool), jnp.zeros(m, dtype)))  # hard rows: nothing is paid for

    def one_round(c: polish.RoundCarry) -> polish.RoundCarry:
        s = c.start
        sat, sat_sign = saturated(s.zc, s.yc)
        sc_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(d * s.zb)), jnp.max(jnp.abs(u_f), initial=0.0))
        r = polish.dense(q, ops, polish.Point(s.zb, s.zc, s.yb, s.yc, lbs_, ubs_, ls_, us_, sat, sat_sign),
                         mu if soft else 0.0, settings.ipm_rows, polish.Accuracy(sp.tol, sc_p, sc_d))
        c = polish.keep_first(c, r, inp.lb, inp.ub, sat)
        xs_r = r.x / d
        return c._replace(round=c.round + 1, start=polish.Iterate(xs_r, Cs @ xs_r, r.y_b * d, r.y_c / e))

    sat0, _ = saturated(Cs @ xs, yc)
    c = polish.RoundCarry(jnp.array(0, jnp.int32), polish.Iterate(xs, Cs @ xs, yb, yc),
                          jnp.clip(d * xs, inp.lb, inp.ub), yb / d, yc * e, sat0, jnp.array(False))
    c = polish.rounds(one_round, c, settings)
    ok_f = c.ok  # the interior point's residual test alone can pass points 1e-3 off (docs/solver.md)
    cert_f = jnp.array(False) if soft else ~ok_f & _farkas(Cs, _h(lbs_, ubs_, ls_, us_), z)
    return Outcome(c.x, c.y_b, c.y_c, c.sat, c.ok, ok_f, cert_f)


def _saturated(ls_, us_, mus_, zc, yc):
    """Rows paid for: the primal-dual active-set rule for the l1 penalty's prox (ADMM's ``prox_rows`` with
    unit step): v = Cx + y beyond its bound by at least the penalty; and the side (+1 upper, -1 lower)."""
    v = zc + yc
    hi = jnp.isfinite(us_) & (v - jnp.where(jnp.isfinite(us_), us_, 0.0) >= mus_)
    lo = jnp.isfinite(ls_) & (jnp.where(jnp.isfinite(ls_), ls_, 0.0) - v >= mus_) & ~hi
    return hi | lo, jnp.where(hi, 1.0, jnp.where(lo, -1.0, 0.0))


def _farkas(Cs, h, z):
    """Farkas: y = z / max z >= 0 with G'y ~ 0 and h'y < 0 proves G x <= h empty (hard rows)."""
    y = z / jnp.maximum(jnp.max(z), jnp.finfo(z.dtype).tiny)
    return (jnp.max(jnp.abs(_Gt(Cs, y))) <= 1e-6) & (h @ y < -1e-6)
