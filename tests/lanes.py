"""One compiled closed loop over 4 lanes from arbitrary initial states, shared by
test_properties.py (random finite inputs) and test_reliability.py (a planted divergence),
so the suite compiles it once.

``rollout(s0, v0, plant, dist, key)`` (each with a leading lane axis) runs ``closedloop.step``
for ``SIM.steps`` steps from the given pose and velocity (the rest of the carry as
``closedloop.initial_carry``) and reduces the trace with the Monte Carlo engine's
``montecarlo.reduce_trace``: it returns ``(Trace, SeedResult)``.

``assert_lanes_follow_keys(batched, swapped)`` compares a batched program's output with the same
program's on the batch reversed (test_sensing_loop.py, test_estimator.py, test_thrusters.py).
"""

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import closedloop, disturbances, montecarlo
from auvjax.params import FALCON

LANES = 4
SIM = closedloop.SimConfig(plant="dynamic", n_steps=12)  # 6 s: two samples after the 5 s skip
MC = montecarlo.MCConfig(sim=SIM, loss_threshold_m=1e3)  # lost = left the sane envelope (diverged) only


def _rollout(s0, v0, plant, dist, key):
    c0 = closedloop.initial_carry(SIM)._replace(s=s0, v=v0)
    _, tr = jax.lax.scan(lambda c, k: closedloop.step(SIM, plant, FALCON, dist, key, c, k), c0,
                         jnp.arange(SIM.steps))
    return tr, montecarlo.reduce_trace(MC, jnp.zeros(0), tr)


rollout = jax.jit(jax.vmap(_rollout))


def stack(trees):
    """A list of LANES pytrees (VehicleParams, DisturbanceParams) -> one with a lane axis."""
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x, jnp.float64) for x in a]), *trees)


def nominal_start():
    s0 = np.broadcast_to(np.asarray(SIM.mpc.s0), (LANES, 6))
    v0 = np.broadcast_to(np.asarray(SIM.mpc.v0), (LANES, 6))
    return jnp.asarray(s0), jnp.asarray(v0)


def engine_lanes(cfg, dist: disturbances.DisturbanceParams, base_key, seeds, plant_override=None):
    """What ``montecarlo.run_batch(cfg, dist, base_key, seeds)`` computes, through ``rollout``:
    seed i's drawn plant and disturbance key from the nominal start; ``plant_override``
    maps a seed to the (absurd) VehicleParams its plant gets instead. ``cfg.sim`` must be SIM."""
    assert len(seeds) == LANES and cfg.sim.steps == SIM.steps
    keys = [montecarlo.seed_keys(base_key, int(s)) for s in seeds]
    scales = [montecarlo.draw_scales(k.params, cfg.param_error) for k in keys]
    plants = [montecarlo.perturb(FALCON, cfg.param_error, sc) for sc in scales]
    for i, s in enumerate(seeds):
        if plant_override and int(s) in plant_override:
            plants[i] = plant_override[int(s)]
            scales[i] = jnp.asarray([getattr(plants[i], n) / getattr(FALCON, n) for n, _ in cfg.param_error])
    s0, v0 = nominal_start()
    _, res = rollout(s0, v0, stack(plants), stack([dist] * LANES), jnp.stack([k.disturbance for k in keys]))
    return res._replace(scales=jnp.stack(scales).reshape(LANES, len(cfg.param_error)))


def assert_lanes_follow_keys(batched, swapped):
    """Lane i of ``batched`` equals lane n - 1 - i of ``swapped`` (the same program run on the batch
    reversed), every leaf bit for bit: a seed's run depends on its key, not on its lane or neighbours."""
    assert jax.tree.structure(batched) == jax.tree.structure(swapped)
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(batched)[0], jax.tree.leaves(swapped)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[::-1], err_msg=jax.tree_util.keystr(path))
