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
``ipm.fallback``); a cold QP without operators goes there directly (``Settings.cold_ipm``). No Python
control flow on traced values: it jits, vmaps and differentiates (through the unrolled iterations),
in float64 and float32. Statuses are reported, never raised (``Status``). Details: docs/solver.md.

Modules: ``problem`` (types, statuses, scaling, residuals), ``admm``, ``polish``, ``ipm``; here
``solve`` and its steps in the style of jaxopt's solvers: ``prepare`` (the scaled problem), ``init``
(the solver state), ``update`` (one chunk of ADMM iterations and its polish), ``finish`` (the
fallback and the ``Result``), and ``run`` (all of them, the same as ``solve``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from auvjax.qp import admm, ipm
from auvjax.qp.problem import (
    INFEASIBLE,
    MAX_ITER,
    MESSAGES,
    QP,
    RELAXED,
    SOLVED,
    STATUS_NAMES,
    Operators,
    Outcome,
    Result,
    Scaled,
    Settings,
    Solution,
    Status,
    Warm,
    dense_operators,
    residuals,
    scaled,
)

__all__ = ["QP", "Settings", "Warm", "Operators", "Result", "Status", "MESSAGES", "STATUS_NAMES", "SOLVED",
           "MAX_ITER", "RELAXED", "INFEASIBLE", "dense_operators", "solve", "run", "prepare", "init", "update",
           "finish", "chunk", "State", "Scaled"]


class State(NamedTuple):
    """The solver state between ``update`` steps: the ADMM iterate, the first accepted polish (zeros
    until one is), whether one was, and the ADMM iterations run."""

    admm: admm.ADMMState
    best: Solution
    ok: jax.Array
    iters: jax.Array


class _FallbackCarry(NamedTuple):
    out: Outcome
    used: jax.Array


def prepare(qp: QP, settings: Settings = Settings(), ops: Operators | None = None) -> Scaled:
    """The problem in the solver's scaled units (``ops`` None: dense Jacobi scaling and K^-1)."""
    return scaled(qp, settings, ops)


def init(sp: Scaled, settings: Settings = Settings(), warm: Warm | None = None) -> State:
    """The solver state before the first ``update``: the ADMM start, cold (zero) or from ``warm``."""
    n, m, dtype = sp.fs.shape[0], sp.ls.shape[0], sp.fs.dtype
    zero = Solution(jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.zeros(m, dtype))
    return State(admm.start(sp, warm), zero, jnp.array(False), jnp.array(0, jnp.int32))


def chunk(settings: Settings, warm: bool, budget=None) -> tuple[int, int]:
    """(ADMM iterations per ``update``, the number of updates of ``solve``'s static schedule): the
    polish interval (``polish_every``), or the whole budget when there is no polish."""
    if budget is not None and not settings.early_exit:
        raise ValueError("a traced budget needs early_exit=True (the fixed schedule is static)")
    iters = settings.iters if (warm or budget is not None) else settings.iters_cold
    chunk = settings.polish_every if (settings.polish and settings.polish_every) else iters
    # a traced budget: anything > 1 updates (the while loop of ``run``, bounded by the budget)
    return chunk, 2 if budget is not None else -(-iters // chunk)


def update(sp: Scaled, settings: Settings, state: State, iters: int) -> State:
    """One step: ``iters`` ADMM iterations (static; ``chunk`` gives ``solve``'s), then the polish of the
    iterate; the first accepted polish is kept."""
    a = admm.iterate(sp, settings, state.admm, iters)
    best, ok = state.best, state.ok
    if settings.polish:
        sol, ok_r = admm.polish_state(sp, settings, a)
        take = ok_r & ~ok
        best = jax.tree.map(lambda x, y: jnp.where(take, x, y), sol, best)
        ok = ok | ok_r
    return State(a, best, ok, state.iters + iters)


def finish(sp: Scaled, settings: Settings, state: State) -> Result:
    """The ``Result`` after the updates: the accepted polish or the ADMM point, the interior-point
    fallback (``Settings.fallback``) where no polish was accepted, residuals and status."""
    m = sp.ls.shape[0]
    a, ok_a = admm.converged(sp, state.admm)
    ok_p = state.ok
    out = Outcome(jnp.where(ok_p, state.best.x, a.x), jnp.where(ok_p, state.best.y_b, a.y_b),
                  jnp.where(ok_p, state.best.y_c, a.y_c), a.sat, ok_p, ok_p | ok_a, jnp.array(False))
    used = jnp.array(False)
    if settings.fallback:
        # every QP the polish did not solve (an unpolished ADMM point may pass the residual test
        # and still be off by more than its residuals suggest); under vmap the while loop runs
        # its body once when any lane needs it, and not at all otherwise
        need = ~ok_p
        q = sp.qp
        fallback_in = ipm.FallbackInput(q.f, q.l, q.u, q.lb, q.ub, jnp.arange(m))
        if settings.early_exit:
            def body(c):
                inp, _ = jax.lax.optimization_barrier((fallback_in, c))
                return _FallbackCarry(ipm.fallback(sp, settings, inp), jnp.array(True))

            res = jax.lax.while_loop(lambda c: need & ~c.used, body, _FallbackCarry(out, jnp.array(False)))
            used, out = res.used, res.out
        else:
            out = jax.tree.map(lambda x, y: jnp.where(need, x, y), ipm.fallback(sp, settings, fallback_in), out)
            used = need
    return _report(sp, settings, out, state.iters, used, state.admm)


def run(qp: QP, settings: Settings = Settings(), warm: Warm | None = None,
        ops: Operators | None = None, budget=None) -> Result:
    """``prepare``, ``init``, ``update`` (``chunk`` iterations each) until a polish is accepted
    (early_exit) or the static schedule is spent, and ``finish``: the same as ``solve``."""
    return solve(qp, settings, warm, ops, budget)


def solve(qp: QP, settings: Settings = Settings(), warm: Warm | None = None,
          ops: Operators | None = None, budget=None) -> Result:
    """Solve one QP. Batch with ``jax.vmap``; jit at the caller's boundary.

    The pieces: ``prepare`` (the problem in scaled units), ``init`` (the ADMM state, cold or warm),
    ``update`` (a chunk of ADMM iterations and its polish, ``admm``, ``polish``), ``finish`` (the
    interior-point fallback, ``ipm``, residuals, status, ``Result``).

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
    sp = prepare(qp, settings, ops)
    if warm is None and ops is None and settings.cold_ipm:
        out = ipm.fallback(sp, settings, ipm.FallbackInput(qp.f, qp.l, qp.u, qp.lb, qp.ub, jnp.arange(qp.C.shape[0])))
        return _report(sp, settings, out, jnp.array(0, jnp.int32), jnp.array(True), None)
    k, n_chunks = chunk(settings, warm is not None, budget)
    state = init(sp, settings, warm)

    def step(s: State) -> State:
        return update(sp, settings, s, k)

    if settings.early_exit and n_chunks > 1:
        limit = n_chunks * k if budget is None else -(-budget // k) * k
        state = jax.lax.while_loop(lambda s: ~s.ok & (s.iters < limit), step, state)
    else:
        state = jax.lax.fori_loop(0, n_chunks, lambda _, s: step(s), state)
    return finish(sp, settings, state)


def _report(sp: Scaled, settings: Settings, out: Outcome, iters_run, used, state: admm.ADMMState | None) -> Result:
    """Residuals of the answer, its status (relaxed, infeasible: the box, the interior point's Farkas
    certificate or, hard rows, OSQP's on the ADMM's last multiplier step), and the ``Result``."""
    qp = sp.qp
    soft = sp.mus is not None
    x = out.x
    scale_p = 1.0 + jnp.maximum(jnp.max(jnp.abs(x)), jnp.max(jnp.abs(sp.u_fin), initial=0.0))
    prim, dual, viol = residuals(sp, x, out.y_b, out.y_c, out.sat)

    box_empty = jnp.any(qp.lb > qp.ub)
    if soft:
        # some row is paid for, not met: the penalty's slope is active, or the returned point
        # misses a row by far more than the solver's accuracy (ADMM still accumulating it)
        relaxed = jnp.any(out.sat) | (viol > 1e-3 * scale_p)
        cert = jnp.array(False)
    else:
        relaxed = jnp.array(False)
        cert = out.certificate
    if not soft and state is not None:
        # OSQP primal infeasibility certificate on the last multiplier step (scaled).
        dyb, dyc, ls, us, lbs, ubs = state.dyb, state.dyc, sp.ls, sp.us, sp.lbs, sp.ubs
        dy_n = jnp.maximum(jnp.max(jnp.abs(dyc), initial=0.0), jnp.max(jnp.abs(dyb)))
        At_dy = dyb + sp.ops.cst(dyc)
        sup = (jnp.sum(jnp.where(dyc > 0, jnp.where(jnp.isfinite(us), us * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.where(dyc < 0, jnp.where(jnp.isfinite(ls), ls * dyc, jnp.inf), 0.0))
               + jnp.sum(jnp.maximum(dyb, 0) * ubs + jnp.minimum(dyb, 0) * lbs))
        cert |= (dy_n > 0) & (jnp.max(jnp.abs(At_dy)) <= 1e-6 * dy_n) & (sup < -1e-6 * dy_n) & ~out.converged
    infeasible = box_empty | cert
    status = jnp.where(infeasible, INFEASIBLE,
                       jnp.where(relaxed, RELAXED, jnp.where(out.converged, SOLVED, MAX_ITER)))
    return Result(
        x=x, y_box=out.y_b, y_c=out.y_c, iters=iters_run, prim_res=prim, dual_res=dual,
        violation=viol, converged=out.converged, polished=out.polished, relaxed=relaxed,
        infeasible=infeasible, status=status, fallback=used,
    )
