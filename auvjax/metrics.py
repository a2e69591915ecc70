"""Cross-track error (Section 4.1: distance between actual and desired position) and its statistics."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

T_SKIP = 5.0  # s: Tables 2 and 3 report the error "after 5 seconds" (statistics: t > T_SKIP)
# A run is outside the sane envelope when its state is non-finite or leaves these bounds.
ENVELOPE_CTE_M = 1e3
ENVELOPE_PITCH = 0.5 * math.pi - 1e-3


def cross_track_error(p, pd):
    """Euclidean distance between actual and desired positions.

    Args:
        p, pd: actual and desired positions (m), last axis of size 3 (any leading shape).

    Returns:
        The cross-track error (m), shape ``p.shape[:-1]``.
    """
    return jnp.sqrt(jnp.sum((p - pd) ** 2, axis=-1))


class CTEStats(NamedTuple):
    max: jnp.ndarray
    min: jnp.ndarray
    mean: jnp.ndarray
    rms: jnp.ndarray
    final: jnp.ndarray


def window(t, t_skip: float = T_SKIP, strict: bool = True):
    """The samples the statistics count: t > t_skip (``strict``), else t >= t_skip."""
    return t > t_skip if strict else t >= t_skip


def stats(cte, t, t_skip: float = T_SKIP, strict: bool = True) -> CTEStats:
    """Statistics over the samples with t > t_skip (``strict``; else t >= t_skip), one run (vmap for many).

    "After 5 seconds" read as t > 5 s, the first sample at 5.5 s: it reproduces the paper's
    deterministic rows of Table 2 where t >= 5 s does not (docs/reproduction.md).

    Args:
        cte: (steps,) cross-track error of one run (m).
        t: (steps,) sample times (s).
        t_skip: the start-up the statistics leave out (s).
        strict: window t > t_skip (True) or t >= t_skip.

    Returns:
        ``CTEStats``: max, min, mean, rms and final error over the window.
    """
    keep = window(t, t_skip, strict)
    n = jnp.sum(keep)
    return CTEStats(
        max=jnp.max(jnp.where(keep, cte, -jnp.inf)),
        min=jnp.min(jnp.where(keep, cte, jnp.inf)),
        mean=jnp.sum(jnp.where(keep, cte, 0.0)) / n,
        rms=jnp.sqrt(jnp.sum(jnp.where(keep, cte**2, 0.0)) / n),
        final=cte[-1],
    )


def outside_envelope(s, cte):
    """Per step (leading axes free): non-finite pose or error, |pitch| near pi/2, or error above 1 km."""
    finite = jnp.all(jnp.isfinite(s), axis=-1) & jnp.isfinite(cte)
    return ~finite | ~(jnp.abs(s[..., 4]) < ENVELOPE_PITCH) | ~(cte < ENVELOPE_CTE_M)


def off_track(t, s, cte, threshold_m, after_s: float = T_SKIP):
    """Per step: outside the envelope, or at t >= after_s (T_SKIP) a cross-track error above threshold_m
    (a NaN error counts). A run's first such step is where it lost the path."""
    return outside_envelope(s, cte) | ((t >= after_s) & ~(cte <= threshold_m))


def ci95_mean(x: np.ndarray) -> tuple[float, float]:
    """Normal-approximation 95 % interval of the mean: mean -+ 1.959964 std / sqrt(n)."""
    n = x.size
    if n < 2:
        return (float("nan"), float("nan"))
    half = 1.959964 * x.std(ddof=1) / np.sqrt(n)
    return (float(x.mean() - half), float(x.mean() + half))
