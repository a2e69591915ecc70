"""The QP stress corpus: MPC states whose QPs (49) the solver must get right.

Each entry is (trajectory, k, s, v(k-1), class); its QP is ``mpc.build_qp`` at that state with the
paper's settings (Section 4), so a corpus file holds states, not matrices, and ``qps`` rebuilds the
QPs. Classes:

- nominal: near the path, moderate attitude and velocity;
- attitude: roll and yaw near +-pi, pitch near its 2 pi / 5 limit;
- velocity: velocities v(k-1) at their limits (2 m/s, pi/18 rad/s);
- surface: near the surface (z in (-1, 0) m) and 5-30 m off the path;
- infeasible: state rows that no input meets (velocities or pitch beyond their limits, z above 0),
  whose reference is the penalty problem;
- sinusoid: states recorded from a sinusoid run (kinematic plant, random disturbance);
- edge: states recorded from dynamic-plant runs of the paper controller with +-1 % error on every
  coefficient (the margin study's edge of loss), seeds that lose the path, around the loss.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import check, closedloop, disturbances, montecarlo, mpc, params, qp, trajectories

CLASSES = ("nominal", "attitude", "velocity", "surface", "infeasible", "sinusoid", "edge")
TRAJECTORIES = ("raster", "sinusoid")
PER_CLASS = 60  # entries per synthetic class (and the sinusoid class; the edge class has twice as many)
SEED = 20261217


def synthetic(rng, cls, n, traj_names, durations):
    """n states of one synthetic class (NumPy): (trajectory index, k, s, v_prev)."""
    ti = rng.integers(0, len(traj_names), n)
    k = np.array([rng.integers(0, int(durations[i] / 0.5)) for i in ti])
    pd = np.stack([np.asarray(trajectories.get(traj_names[i])(0.5 * kk)) for i, kk in zip(ti, k)])
    s = np.zeros((n, 6))
    v = np.zeros((n, 6))
    s[:, :3] = pd + rng.normal(0.0, 0.5, (n, 3))
    s[:, 3:] = rng.uniform(-0.2, 0.2, (n, 3))
    v[:, :3] = rng.uniform(-0.5, 1.2, (n, 3))
    v[:, 3:] = rng.uniform(-0.05, 0.05, (n, 3))
    sign = rng.choice([-1.0, 1.0], (n, 6))
    if cls == "attitude":
        s[:, 3] = sign[:, 0] * (np.pi - rng.uniform(0.0, 0.15, n))
        s[:, 4] = sign[:, 1] * (2 * np.pi / 5 - rng.uniform(0.0, 0.08, n))
        s[:, 5] = sign[:, 2] * (np.pi - rng.uniform(0.0, 0.15, n))
        keep = rng.random((n, 3)) < 0.7  # not every angle extreme at once
        s[:, 3:] = np.where(keep, s[:, 3:], rng.uniform(-0.3, 0.3, (n, 3)))
        v[:, 3:] = rng.uniform(-np.pi / 18, np.pi / 18, (n, 3))
    elif cls == "velocity":
        v[:, :3] = sign[:, :3] * rng.uniform(1.8, 2.0, (n, 3))
        v[:, 3:] = sign[:, 3:] * rng.uniform(0.9, 1.0, (n, 3)) * np.pi / 18
        s[:, 3:] = rng.uniform(-0.8, 0.8, (n, 3))
    elif cls == "surface":
        off = rng.uniform(5.0, 30.0, n)
        ang = rng.uniform(0, 2 * np.pi, n)
        s[:, 0] = pd[:, 0] + off * np.cos(ang)
        s[:, 1] = pd[:, 1] + off * np.sin(ang)
        s[:, 2] = -rng.uniform(0.0, 1.0, n)
        s[:, 3:] = rng.uniform(-0.6, 0.6, (n, 3))
        v[:, 2] = rng.uniform(0.0, 1.5, n)  # rising toward the surface
    elif cls == "infeasible":
        which = rng.integers(0, 3, n)
        v[:, :3] = np.where((which == 0)[:, None], sign[:, :3] * rng.uniform(2.0, 3.0, (n, 3)), v[:, :3])
        v[:, 3:] = np.where((which == 0)[:, None], sign[:, 3:] * rng.uniform(0.2, 0.4, (n, 3)), v[:, 3:])
        s[:, 4] = np.where(which == 1, sign[:, 4] * rng.uniform(1.3, 1.45, n), s[:, 4])
        s[:, 2] = np.where(which == 2, rng.uniform(0.2, 2.0, n), s[:, 2])
        v[:, 2] = np.where(which == 2, rng.uniform(0.5, 1.5, n), v[:, 2])
    return ti, k, s, v


def recorded(traj_names):
    """States recorded from closed-loop runs: the sinusoid class and the edge-of-loss class."""
    out = []
    sim = closedloop.SimConfig(trajectory=trajectories.SINUSOID, plant="kinematic", cold_steps=2)
    tr = closedloop.simulate(sim, dist=disturbances.PAPER["random"], key=jax.random.key(SEED))
    ks = np.linspace(0, sim.steps - 1, PER_CLASS).astype(int)
    out.append(("sinusoid", np.full(ks.size, traj_names.index("sinusoid")), ks,
                np.asarray(tr.s)[ks], np.asarray(tr.v_prev)[ks]))
    err = params.parse_param_error("all=0.01")
    mc = montecarlo.MCConfig(sim=closedloop.SimConfig(plant="dynamic"), param_error=err)
    trs = montecarlo.traces(mc, disturbances.PAPER["random"], jax.random.key(0), jnp.arange(8))
    lost = [i for i in range(8) if bool(montecarlo.loss(jax.tree.map(lambda a: a[i], trs), 5.0)[0])]
    picks = []
    for i in lost[:4]:
        one = jax.tree.map(lambda a: np.asarray(a[i]), trs)
        t_loss = float(montecarlo.loss(jax.tree.map(jnp.asarray, one), 5.0)[1])
        k_loss = int(round(t_loss / 0.5))
        ks = np.clip(np.linspace(k_loss - 40, k_loss + 10, PER_CLASS // 2).astype(int), 0, one.t.size - 1)
        picks.append((ks, one.s[ks], one.v_prev[ks]))
    if not picks:
        raise RuntimeError("no seed of the edge-of-loss runs lost the path")
    ks = np.concatenate([p[0] for p in picks])[:PER_CLASS * 2]
    out.append(("edge", np.full(ks.size, traj_names.index("raster")), ks,
                np.concatenate([p[1] for p in picks])[:ks.size], np.concatenate([p[2] for p in picks])[:ks.size]))
    return out



def generate(seed: int = SEED) -> dict:
    """The corpus as arrays: cls, traj (indices into CLASSES, TRAJECTORIES), k, s, v_prev."""
    durations = [trajectories.get(n).duration for n in TRAJECTORIES]
    rng = np.random.default_rng(seed)
    parts = [(c, *synthetic(rng, c, PER_CLASS, TRAJECTORIES, durations)) for c in CLASSES[:5]]
    parts += recorded(list(TRAJECTORIES))
    cls = np.concatenate([[CLASSES.index(p[0])] * len(p[1]) for p in parts])
    return dict(cls=cls, traj=np.concatenate([p[1] for p in parts]), k=np.concatenate([p[2] for p in parts]),
                s=np.concatenate([p[3] for p in parts]), v_prev=np.concatenate([p[4] for p in parts]))


def load(path: str) -> dict:
    """A corpus file: the states (``generate``) and, where stored, the ProxSuite references."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _build(traj: str):
    tr = trajectories.get(traj)
    return jax.jit(jax.vmap(lambda s, v, k: mpc.build_qp(params.PAPER_MPC, tr, s, v, k)))


def qps(corpus: dict, dtype=jnp.float64) -> qp.QP:
    """The corpus's QPs (49), in corpus order (leading axis)."""
    parts = []
    for i, name in enumerate(TRAJECTORIES):
        sel = corpus["traj"] == i
        parts.append((np.flatnonzero(sel), _build(name)(jnp.asarray(corpus["s"][sel], dtype),
                                                               jnp.asarray(corpus["v_prev"][sel], dtype),
                                                               jnp.asarray(corpus["k"][sel]))))
    order = np.argsort(np.concatenate([p[0] for p in parts]))
    return qp.QP(*(jnp.concatenate([getattr(p[1], f) for p in parts])[order] for f in qp.QP._fields))


REF_EPS = 1e-10  # ProxSuite's eps_abs for the references


def references(q: qp.QP, penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """ProxSuite references (``check.reference``, float64) of the corpus's QPs: the exact-penalty
    problem first (always feasible); where its solution meets every row within 1e-7, the hard QP
    warm-started from it (the same optimum, to eps_abs 1e-10), otherwise the penalty problem's
    solution (``check.penalty_reference``), flagged relaxed. Returns x_ref (B, n) and relaxed (B,)."""
    A = [np.asarray(a, dtype=np.float64) for a in q]
    b, n = A[1].shape
    x_ref, relaxed = np.zeros((b, n)), np.zeros(b, bool)
    for i in range(b):
        d = [a[i] for a in A]
        x, status, _ = check.reference(*d, penalty=penalty, eps=REF_EPS, max_iter=20000)
        if status != "PROXQP_SOLVED":
            raise RuntimeError(f"ProxSuite did not solve corpus QP {i}'s penalty problem: {status}")
        if check.violations(*(a[None] for a in (d[2], d[3], d[4], d[5], d[6], x)))[0] <= 1e-7:
            x_hard, status, _ = check.reference(*d, x0=x, eps=REF_EPS)
            if status != "PROXQP_SOLVED":
                raise RuntimeError(f"ProxSuite did not solve corpus QP {i}: {status}")
            x = x_hard
        else:  # solved again at a tighter eps: the penalty problem is flat (check.penalty_reference)
            x, _, _ = check.penalty_reference(*d, penalty=penalty, eps=REF_EPS, max_iter=20000)
            relaxed[i] = True
        x_ref[i] = x
    return x_ref, relaxed
