"""Desired trajectories Y_d(t) (eq. 14): raster scan (64), sinusoid (65), or any traceable t -> position."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax.numpy as jnp


def raster(t):
    """eq. (64), m. Past t = 220 s the last leg continues (needed by the prediction horizon)."""
    z = 3.0 * t / 22.0 - 50.0
    legs = [
        (t, 0.0 * t),
        (60.0 + 0.0 * t, t - 60.0),
        (140.0 - t, 20.0 + 0.0 * t),
        (0.0 * t, t - 120.0),
        (t - 160.0, 40.0 + 0.0 * t),
    ]
    conds = [t < 60.0, t < 80.0, t < 140.0, t < 160.0]
    x = jnp.select(conds, [leg[0] for leg in legs[:4]], legs[4][0])
    y = jnp.select(conds, [leg[1] for leg in legs[:4]], legs[4][1])
    return jnp.stack([x, y, z])


def sinusoid(t):
    """eq. (65), m."""
    return jnp.stack([t, 25.0 * jnp.sin(0.1 * t), 3.0 * t / 10.0 - 50.0])


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A desired path: ``fn(t) -> (3,)`` position in m (ENU), traced by JAX, and its duration in s."""

    name: str
    fn: Callable
    duration: float

    def __call__(self, t):
        return self.fn(t)

    def n_steps(self, T: float) -> int:
        """Sampling instants k with 0 <= k T < duration."""
        return int(round(self.duration / T))


RASTER = Trajectory("raster", raster, 220.0)
SINUSOID = Trajectory("sinusoid", sinusoid, 100.0)
TRAJECTORIES = {"raster": RASTER, "sinusoid": SINUSOID}


def get(name: str) -> Trajectory:
    if name not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {sorted(TRAJECTORIES)}, got {name!r}")
    return TRAJECTORIES[name]
