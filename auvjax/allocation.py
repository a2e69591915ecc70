"""Thrust allocation: from the controller's wrench tau to thruster forces f, for one vehicle and one sample.

Two methods (``Actuators.allocation``):
- "pinv": f = clip(B_a^+ tau_a) per thruster, B_a the rows of B for the actuated axes (the common
  baseline; a saturated thruster changes the delivered wrench's direction).
- "qp": the allocation QP, solved by ``qp.solve`` and checked by ProxSuite like the MPC's QPs:

      minimise  ||B_a f - tau_a||^2 + eps ||f||^2 + penalty ||B_a f - tau_a||_1   s.t.  f_min <= f <= f_max

  The l1 term is ``qp.solve``'s exact penalty on the rows B_a f = tau_a: where tau is reachable
  within the limits and the penalty exceeds the rows' multipliers (about 2 eps |f|), the solution
  meets B_a f = tau_a exactly and is the smallest-norm such f; where it is not reachable, the
  least-squares shortfall is the QP's, each axis' shortfall shrunk by at most penalty / 2. The rows are
  weighted by ``Allocator.weights`` (||B_a f - tau_a||^2_W, W per axis; default W = I: N and N m alike).

A fault the allocation knows of (``Knowledge``) scales the failed thruster's column by what it
still gives (0 when failed or stuck; a stuck thruster's known force is taken off tau first).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from auvjax import qp
from auvjax.thrusters import Thrusters

EPS = 1e-4  # the regulariser on ||f||^2 (per N^2, against 1 per N^2 of wrench error)
PENALTY = 1.0  # the exact penalty on the wrench rows (N^-1): above the multipliers 2 eps |f| <= 0.02 for |f| < 100 N
# ADMM on a QP of n thrusters and 4-6 rows, warm-started from the last sample's solution; polished every
# 10 iterations. Equal bounds (a known failed thruster) are fine for the box. The interior-point fallback
# may take 200 iterations (early exit at its floor): on saturated QPs with attitude weights of 1e3 its
# iteration count has a long tail (median 13, some above 80; docs/robustness.md).
ALLOC_QP = qp.Settings(iters=40, iters_cold=200, rho=0.1, penalty=PENALTY, polish_rows=6, polish_active=16,
                       polish_first=None, polish_mid=None, polish_every=10, cold_ipm=False, ipm_iters=200)
METHODS = ("qp", "pinv")


@dataclasses.dataclass(frozen=True)
class Allocator:
    """The allocation of one layout (static): method, the layout, its actuated rows."""

    layout: Thrusters
    method: str = "qp"
    weights: tuple = (1.0,) * 6  # W per body axis (surge .. yaw), on the squared wrench error of the QP

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"allocation must be one of {METHODS}, got {self.method!r}")
        if len(self.weights) != 6 or not all(w > 0 for w in self.weights):
            raise ValueError(f"allocation weights must be 6 positive numbers, got {self.weights!r}")

    @property
    def rows(self) -> np.ndarray:
        return np.asarray(self.layout.actuated)

    @property
    def m(self) -> int:
        return len(self.layout.actuated)


class Knowledge(NamedTuple):
    """What the allocation knows of the thrusters at this sample: per-thruster gain (1 healthy, 0 failed or
    stuck, the efficiency of a weakened one) and the known stuck forces (0 elsewhere)."""

    gain: jnp.ndarray
    stuck: jnp.ndarray


def healthy(alloc: Allocator, dtype) -> Knowledge:
    n = alloc.layout.n
    return Knowledge(jnp.ones(n, dtype), jnp.zeros(n, dtype))


class Record(NamedTuple):
    """One allocation QP as the ProxSuite check rebuilds it (``qp_of``) and its solution."""

    tau: jnp.ndarray  # (m,) the actuated rows of the wrench asked for, the known stuck forces taken off
    gain: jnp.ndarray  # (n,) ``Knowledge.gain``
    x: jnp.ndarray  # (n,) the allocated forces
    relaxed: jnp.ndarray  # bool: tau was not reachable (rows paid for by the penalty)
    converged: jnp.ndarray


def qp_of(alloc: Allocator, tau_a, gain) -> qp.QP:
    """The allocation QP for the actuated wrench rows tau_a (m,) with column gains ``gain`` (n,)."""
    dt = tau_a.dtype
    w = jnp.sqrt(jnp.asarray(np.asarray(alloc.weights)[alloc.rows], dt))  # rows scaled: ||B f - tau||^2_W
    B = w[:, None] * jnp.asarray(alloc.layout.B[alloc.rows], dt) * gain[None, :]
    tau_a = w * tau_a
    n = alloc.layout.n
    H = 2.0 * (B.T @ B + EPS * jnp.eye(n, dtype=dt))
    return qp.QP(H=H, f=-2.0 * B.T @ tau_a, C=B, l=tau_a, u=tau_a, lb=jnp.asarray(alloc.layout.f_min, dt),
                 ub=jnp.asarray(alloc.layout.f_max, dt))


def init_warm(alloc: Allocator, dtype) -> qp.Warm:
    n = alloc.layout.n
    return qp.Warm(jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.zeros(alloc.m, dtype))


def _pinvs(alloc: Allocator) -> np.ndarray:
    """(n + 1, n, m): B_a^+ with no column removed (index 0) and with column i removed (index i + 1)."""
    B = alloc.layout.B[alloc.rows]
    out = [np.linalg.pinv(B)]
    for i in range(alloc.layout.n):
        Bi = B.copy()
        Bi[:, i] = 0.0
        out.append(np.linalg.pinv(Bi))
    return np.stack(out)


def allocate(alloc: Allocator, tau, know: Knowledge, warm: qp.Warm):
    """Thruster forces for the wrench tau (6,).

    Returns:
        (f (n,), Record, the next warm start). For "pinv" the record's relaxed flag says whether a
        thruster was clipped; a failed thruster known to the allocation (gain 0) is left out of B_a^+.
    """
    dt = tau.dtype
    lay = alloc.layout
    B = jnp.asarray(lay.B[alloc.rows], dt)
    tau_a = tau[alloc.rows] - B @ know.stuck
    if alloc.method == "pinv":
        failed = jnp.argmax(know.gain < 1.0)  # the pinv baseline knows of a failed thruster, not of efficiency
        idx = jnp.where(jnp.any(know.gain < 1.0), failed + 1, 0)
        f_raw = jnp.asarray(_pinvs(alloc), dt)[idx] @ tau_a
        f = jnp.clip(f_raw, jnp.asarray(lay.f_min, dt), jnp.asarray(lay.f_max, dt))
        rec = Record(tau_a, know.gain, f, jnp.any(f != f_raw), jnp.ones((), bool))
        return f, rec, warm
    sol = qp.solve(qp_of(alloc, tau_a, know.gain), ALLOC_QP, warm)
    rec = Record(tau_a, know.gain, sol.x, sol.relaxed, sol.converged)
    return sol.x, rec, qp.Warm(sol.x, sol.y_box, sol.y_c)


def shortfall(alloc: Allocator, tau, tau_delivered):
    """(||tau_a - delivered_a||_2, per-axis |shortfall| (6,), zero on the axes not actuated)."""
    mask = np.zeros(6)
    mask[alloc.rows] = 1.0
    e = (tau - tau_delivered) * jnp.asarray(mask, tau.dtype)
    return jnp.sqrt(jnp.sum(e * e)), jnp.abs(e)
