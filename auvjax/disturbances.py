"""Ocean disturbances as inertial-frame velocities (m/s) added to the position rate.

eq. (61) random: per-axis std (0.4, 0.3, 0.2) m/s, a fresh normal draw every sampling
period T, held over the period; eq. (62) current: constant (-0.2, 0.2, 0.2) m/s;
eq. (63) wave: amplitude (-0.35, 0.35, 0.3) m/s times cos(pi t / 8).
A disturbance is the sum of the three with the magnitudes in ``DisturbanceParams``
(a pytree, so magnitudes can be batched or differentiated); "none" is all zeros.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class DisturbanceParams(NamedTuple):
    random_std: tuple = (0.0, 0.0, 0.0)  # m/s, eq. (61)
    current: tuple = (0.0, 0.0, 0.0)  # m/s, eq. (62)
    wave_amp: tuple = (0.0, 0.0, 0.0)  # m/s, eq. (63)
    wave_omega: float = math.pi / 8  # rad/s, eq. (63)


PAPER = {
    "random": DisturbanceParams(random_std=(0.4, 0.3, 0.2)),
    "current": DisturbanceParams(current=(-0.2, 0.2, 0.2)),
    "wave": DisturbanceParams(wave_amp=(-0.35, 0.35, 0.3)),
}
NAMES = ("none", *PAPER)


def parse(spec: str) -> DisturbanceParams:
    """The disturbance model of a spec.

    Args:
        spec: "none", "random" (61), "current" (62), "wave" (63) or a sum such as "random+current".

    Returns:
        ``DisturbanceParams`` with the paper's parameters of each named part.

    Raises:
        ValueError: an unknown part.
    """
    parts = [p.strip() for p in spec.split("+")]
    if spec.strip() == "none":
        return DisturbanceParams()
    bad = [p for p in parts if p not in PAPER]
    if bad or not parts:
        raise ValueError(
            f"disturbance must be 'none' or a '+'-sum of {list(PAPER)}, got {spec!r}"
        )
    out = DisturbanceParams()
    for p in parts:
        d = PAPER[p]
        out = DisturbanceParams(
            random_std=tuple(a + b for a, b in zip(out.random_std, d.random_std)),
            current=tuple(a + b for a, b in zip(out.current, d.current)),
            wave_amp=tuple(a + b for a, b in zip(out.wave_amp, d.wave_amp)),
            wave_omega=out.wave_omega,
        )
    return out


def velocity(d: DisturbanceParams, key, k, t):
    """Disturbance velocity (3,) at step k (time t = k T); the key is the run's disturbance key."""
    std = jnp.asarray(d.random_std, dtype=jnp.asarray(t).dtype)
    noise = jax.random.normal(jax.random.fold_in(key, k), (3,), dtype=std.dtype)
    return (
        std * noise
        + jnp.asarray(d.current, dtype=std.dtype)
        + jnp.asarray(d.wave_amp, dtype=std.dtype) * jnp.cos(d.wave_omega * t)
    )
