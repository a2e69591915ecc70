"""The QP solver's problem types, statuses, scaling and residuals (shared by every solve path)."""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Status(enum.IntEnum):
    """``Result.status``: what a solve ended with (as diffrax's RESULTS: a code and its message)."""

    SOLVED = 0
    MAX_ITER = 1
    RELAXED = 2
    INFEASIBLE = 3

    @property
    def message(self) -> str:
        return MESSAGES[self]


MESSAGES = {
    Status.SOLVED: "solved: primal and dual residuals within tolerance (or an active-set polish accepted)",
    Status.MAX_ITER: "iteration budget spent: the point returned is not certified",
    Status.RELAXED: "solved with some rows relaxed: they could not be met and the exact penalty pays for them",
    Status.INFEASIBLE: "infeasible: an empty box, or (hard rows) a certificate that no point meets the rows",
}
# plain ints (jnp.where and comparisons with traced arrays take them as they are)
SOLVED, MAX_ITER, RELAXED, INFEASIBLE = (int(s) for s in Status)
STATUS_NAMES = {int(s): s.name.lower() for s in Status}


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
    fallback: bool = True  # QPs the ADMM's polish left unsolved: interior point (``ipm.ipm``) + polish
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
    status: jax.Array  # int: a ``Status`` code (SOLVED, MAX_ITER, RELAXED or INFEASIBLE)
    fallback: jax.Array  # bool: solved by the interior point (cold IPM path, or the ADMM's fallback)


class Solution(NamedTuple):
    """A primal-dual point in original units."""

    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array


class Outcome(NamedTuple):
    """A solve path's answer before ``finish`` reports it: the point (original units), the rows paid
    for, whether a polish was accepted, whether it converged, and an infeasibility certificate."""

    x: jax.Array
    y_b: jax.Array
    y_c: jax.Array
    sat: jax.Array
    polished: jax.Array
    converged: jax.Array
    certificate: jax.Array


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
    tol: float  # absolute tolerance (``tolerance``)
    u_fin: jax.Array  # u, its infinite entries 0 (the primal residual's scale)
    scale_d: jax.Array  # 1 + |f|_inf (the dual residual's scale)


def tolerance(settings: Settings, dtype):
    if settings.tol is not None:
        return settings.tol
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def row_violation(Cx, l, u):
    return jnp.maximum(jnp.maximum(l - Cx, Cx - u), 0.0)


def inv(A, leaf: int = 32):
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
        B = inv(A11, leaf)
        X, Y = B @ A12, A21 @ B
        Si = inv(A22 - A21 @ X, leaf)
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
    """Jacobi scaling (diag(Hs) = 1, unit row norms) and K^-1 (``inv``), for any QP."""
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
    Kinv = inv(K)
    return Operators(d=d, e=e, kinv=lambda r: Kinv @ r, cs=lambda x: Cs @ x, cst=lambda y: Cs.T @ y)


def scaled(qp: QP, settings: Settings, ops: Operators | None) -> Scaled:
    """The problem in scaled units; ``ops`` None builds them densely."""
    f, l, u, lb, ub = qp.f, qp.l, qp.u, qp.lb, qp.ub
    tol = tolerance(settings, f.dtype)
    mu = settings.penalty
    if ops is None:
        ops = dense_operators(qp, settings)
    d, e = ops.d, ops.e
    mus = mu / e if mu != float("inf") else None
    return Scaled(qp, ops, d * f, lb / d, ub / d, e * l, e * u, mus, tol, jnp.where(jnp.isfinite(u), u, 0.0),
                  1.0 + jnp.max(jnp.abs(f)))


def cx(ops: Operators, x):
    """C x from the scaled operators (Cs = E C D): structured when ``ops`` is; no dense C product."""
    return ops.cs(x / ops.d) / ops.e


def ctx(ops: Operators, y):
    """C' y from the scaled operators."""
    return ops.cst(y / ops.e) / ops.d


def residuals(sp: Scaled, x, y_b, y_c, sat):
    """(primal residual of the box and the rows not paid for, dual residual, max row violation)."""
    q = sp.qp
    Cx = cx(sp.ops, x)
    viol_rows = row_violation(Cx, q.l, q.u)
    box = jnp.max(jnp.maximum(jnp.maximum(q.lb - x, x - q.ub), 0.0))
    prim = jnp.maximum(box, jnp.max(jnp.where(sat, 0.0, viol_rows), initial=0.0))
    dual = jnp.max(jnp.abs(q.H @ x + q.f + y_b + ctx(sp.ops, y_c)))
    return prim, dual, jnp.max(viol_rows, initial=0.0)
