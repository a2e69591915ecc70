"""Numerics for the whole suite: float64 on, rank promotion an error (catches (6,) vs (6, 1))."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
