"""ProxSuite reference solutions for the QPs the JAX solver was given.

The only module that imports proxsuite; NumPy float64 in, never called inside ``jit``.
For a QP the JAX solver solved with hard rows (not relaxed) the reference is the hard
QP; for one it relaxed, the same exact-penalty problem written with explicit slacks s:
min 1/2 x'Hx + f'x + penalty 1's  s.t.  Cx - s <= u, Cx + s >= l, s >= 0, lb <= x <= ub.
Box rows are passed as rows of C (ProxSuite's box mode breaks explicit warm starts).

Warm start from a JAX solution x: the multipliers z of the rows x meets with equality come from
least squares on stationarity, clipped to the sign each side allows, and ProxSuite starts from
(x, z) without Ruiz scaling. Its stopping test is then a KKT certificate: stationarity and
primal feasibility within eps, z sign-feasible and zero off the active rows by construction. A
polished JAX solution passes it in 0 iterations; any other x gets ordinary ProxSuite iterations.
Measured on the 440 QPs of a raster seed (dynamic plant): 0.33 ms per QP against 1.9 ms with
x only and scaling, and 5e-14 from the exact active-set solution against 4e-9 (the scaled
stopping test loosened the unscaled accuracy). A failed warm solve falls back to a cold,
scaled one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import proxsuite

BIG = 1e20  # ProxSuite's stand-in for an infinite bound


class CheckResult(NamedTuple):
    err_inf: float  # ||x_jax - x_ref||_inf
    obj_gap: float  # objective(x_jax) - objective(x_ref)
    max_violation: float  # largest violation of the hard constraints by x_jax
    ref_status: str  # ProxSuite's status
    ref_iters: int
    x_ref: np.ndarray


def _fin(a):
    return np.clip(np.asarray(a, dtype=np.float64), -BIG, BIG)


def objective(H, f, C, l, u, x, penalty=np.inf):
    val = 0.5 * x @ H @ x + f @ x
    if np.isfinite(penalty):
        Cx = C @ x
        val += penalty * np.sum(np.maximum(l - Cx, 0) + np.maximum(Cx - u, 0))
    return float(val)


def violation(C, l, u, lb, ub, x):
    Cx = C @ x
    parts = [np.maximum(l - Cx, 0), np.maximum(Cx - u, 0), np.maximum(lb - x, 0), np.maximum(x - ub, 0)]
    return float(max(np.max(p, initial=0.0) for p in parts))


def reference(H, f, C, l, u, lb, ub, penalty=np.inf, x0=None, eps=1e-12, max_iter=1000):
    """Solve with ProxSuite dense; returns (x, status name, iterations)."""
    H, f, C = (np.asarray(a, dtype=np.float64) for a in (H, f, C))
    n, m = f.shape[0], C.shape[0]
    if np.isfinite(penalty):
        Hx = np.zeros((n + m, n + m))
        Hx[:n, :n] = H
        fx = np.concatenate([f, np.full(m, penalty)])
        I = np.eye(m)
        Z = np.zeros((m, n))
        Cx = np.block([[C, -I], [C, I], [Z, I], [np.eye(n), np.zeros((n, m))]])
        lo = np.concatenate([np.full(m, -BIG), _fin(l), np.zeros(m), _fin(lb)])
        hi = np.concatenate([_fin(u), np.full(m, BIG), np.full(m, BIG), _fin(ub)])
        x_init = None if x0 is None else np.concatenate([x0, np.maximum(
            np.maximum(_fin(l) - C @ x0, C @ x0 - _fin(u)), 0.0)])
        # the slack problem is badly scaled (penalty 1e5 against H ~ 1): a looser target
        x, status, iters = _solve(Hx, fx, Cx, lo, hi, x_init, max(eps, 1e-9), max_iter)
        return x[:n], status, iters
    Cfull = np.vstack([C, np.eye(n)])
    lo = np.concatenate([_fin(l), _fin(lb)])
    hi = np.concatenate([_fin(u), _fin(ub)])
    if x0 is None:
        return _solve(H, f, Cfull, lo, hi, None, eps, max_iter)
    x0 = np.asarray(x0, dtype=np.float64)
    return _solve(H, f, Cfull, lo, hi, x0, eps, max_iter, z0=active_duals(H, f, Cfull, lo, hi, x0), scale=False)


def active_duals(H, f, C, lo, hi, x, tol=1e-9):
    """Multipliers z (ProxSuite's sign: z >= 0 at an upper bound, <= 0 at a lower one) of the rows
    x meets within tol * max(1, |bound|), by least squares on H x + f + C'z = 0; zero elsewhere."""
    r = C @ x
    at_lo = np.abs(r - lo) <= tol * np.maximum(1.0, np.abs(lo))
    at_hi = np.abs(r - hi) <= tol * np.maximum(1.0, np.abs(hi))
    act = at_lo | at_hi
    z = np.zeros(C.shape[0])
    if act.any():
        z[act] = np.linalg.lstsq(C[act].T, -(H @ x + f), rcond=None)[0]
    z[at_hi & ~at_lo] = np.maximum(z[at_hi & ~at_lo], 0.0)
    z[at_lo & ~at_hi] = np.minimum(z[at_lo & ~at_hi], 0.0)
    return z


def _solve(H, f, C, lo, hi, x0, eps, max_iter, z0=None, scale=True):
    qp = proxsuite.proxqp.dense.QP(H.shape[0], 0, C.shape[0])
    st = qp.settings
    st.eps_abs, st.eps_rel, st.max_iter = eps, 0.0, max_iter
    # The default infeasibility threshold declared feasible MPC QPs with a row 1e-6 from
    # its bound infeasible; a feasible QP must never be reported infeasible here.
    st.eps_primal_inf = st.eps_dual_inf = 1e-20
    if x0 is not None:
        st.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
    qp.init(H, f, None, None, C, lo, hi, compute_preconditioner=scale)
    if x0 is None:
        qp.solve()
    else:
        qp.solve(np.asarray(x0, dtype=np.float64), None, z0)
    r = qp.results
    return np.array(r.x), str(r.info.status).split(".")[-1], int(r.info.iter)


def check(H, f, C, l, u, lb, ub, x_jax, relaxed=False, penalty=np.inf, eps=1e-12) -> CheckResult:
    """Compare one JAX solution with ProxSuite's solution of exactly the same QP."""
    H, f, C, l, u, lb, ub, x_jax = (np.asarray(a, dtype=np.float64) for a in (H, f, C, l, u, lb, ub, x_jax))
    pen = penalty if relaxed else np.inf
    x_ref, status, iters = reference(H, f, C, l, u, lb, ub, penalty=pen, x0=x_jax, eps=eps)
    if status != "PROXQP_SOLVED":
        # ProxSuite 0.8 sometimes reports PRIMAL_INFEASIBLE from a primal-only warm start
        # of a feasible QP; a cold solve settles it.
        x_ref, status, it2 = reference(H, f, C, l, u, lb, ub, penalty=pen, x0=None, eps=eps)
        iters += it2
    return CheckResult(
        err_inf=float(np.max(np.abs(x_jax - x_ref))),
        obj_gap=objective(H, f, C, l, u, x_jax, pen) - objective(H, f, C, l, u, x_ref, pen),
        max_violation=violation(C, l, u, lb, ub, x_jax),
        ref_status=status,
        ref_iters=iters,
        x_ref=x_ref,
    )


def check_many(qps, x, relaxed, penalty=np.inf, eps=1e-12, threads: int = 2) -> dict:
    """Check a batch of QPs (arrays with a leading axis, as exported from a JAX run).

    ProxSuite releases the GIL, so a thread pool runs the solves in parallel. Returns arrays
    ``err_inf``, ``obj_gap``, ``max_violation`` and the list ``ref_status``.
    """
    from concurrent.futures import ThreadPoolExecutor

    arrays = [np.asarray(a, dtype=np.float64) for a in qps]
    x = np.asarray(x, dtype=np.float64)
    relaxed = np.asarray(relaxed, dtype=bool)

    def one(i):
        return check(*(a[i] for a in arrays), x[i], relaxed=bool(relaxed[i]), penalty=penalty, eps=eps)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        out = list(pool.map(one, range(x.shape[0])))
    return {
        "err_inf": np.array([o.err_inf for o in out]),
        "obj_gap": np.array([o.obj_gap for o in out]),
        "max_violation": np.array([o.max_violation for o in out]),
        "ref_status": [o.ref_status for o in out],
    }
