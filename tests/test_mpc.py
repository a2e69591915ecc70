"""Tests of the incremental-model MPC, eqs (19)-(49), against explicit NumPy constructions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import model, mpc, qp, trajectories
from auvjax.params import PAPER_MPC, MPCConfig

CFG = PAPER_MPC
TRAJ = trajectories.RASTER
SEED = 7_2024

_pred = jax.jit(mpc.prediction_matrices, static_argnums=0)
_build = jax.jit(mpc.build_qp, static_argnums=(0, 1))


def random_state(rng):
    pos = rng.normal(size=3) * np.array([20.0, 20.0, 5.0]) + np.array([0.0, 0.0, -50.0])
    att = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)])
    v_prev = rng.normal(size=6) * np.array([0.5, 0.5, 0.5, 0.1, 0.1, 0.1])
    return np.concatenate([pos, att]), v_prev


def explicit_AB(cfg, s):
    G = np.asarray(model.J(jnp.asarray(s)))
    T = cfg.T
    I6, Z6 = np.eye(6), np.zeros((6, 6))
    A = np.block([[I6, G * T], [Z6, I6]])  # eq. (22)
    B = np.vstack([G * T, I6])  # eq. (23)
    return A, B


def explicit_prediction(cfg, s):
    """eqs (28)-(29) with matrix powers."""
    A, B = explicit_AB(cfg, s)
    N = cfg.N
    Abar = np.vstack([np.linalg.matrix_power(A, i) for i in range(1, N + 1)])
    Bbar = np.zeros((12 * N, 6 * N))
    for i in range(N):  # block row i is X(k+i+1)
        for j in range(i + 1):  # u(k+j)
            Bbar[12 * i : 12 * (i + 1), 6 * j : 6 * (j + 1)] = np.linalg.matrix_power(A, i - j) @ B
    return Abar, Bbar


def explicit_weights(cfg):
    N = cfg.N
    Cout = np.hstack([np.eye(3), np.zeros((3, 9))])  # eq. (25), Y = C X
    Qy = cfg.qy * np.eye(3)
    Qx = Cout.T @ Qy @ Cout  # eq. (43)
    Qu = cfg.qu * np.eye(6)
    return Cout, np.kron(np.eye(N), Qx), np.kron(np.eye(N), Qu)


def explicit_Xd(cfg, traj, k):
    Cout, _, _ = explicit_weights(cfg)
    Cplus = np.linalg.pinv(Cout)
    Yd = [np.asarray(traj(jnp.asarray((k + i) * cfg.T))) for i in range(1, cfg.N + 1)]
    return np.concatenate([Cplus @ y for y in Yd])


@pytest.mark.parametrize("seed", range(4))
def test_prediction_matrices_match_matrix_powers(seed):
    rng = np.random.default_rng(SEED + seed)
    s, _ = random_state(rng)
    Abar, Bbar = (np.asarray(a) for a in _pred(CFG, jnp.asarray(s)))
    Abar_ref, Bbar_ref = explicit_prediction(CFG, s)
    assert Abar.shape == (12 * CFG.N, 12) and Bbar.shape == (12 * CFG.N, 6 * CFG.N)
    np.testing.assert_allclose(Abar, Abar_ref, rtol=0, atol=1e-12 * max(1.0, np.abs(Abar_ref).max()))
    np.testing.assert_allclose(Bbar, Bbar_ref, rtol=0, atol=1e-12 * max(1.0, np.abs(Bbar_ref).max()))


def test_prediction_matrices_other_horizon():
    cfg = MPCConfig(N=3, T=0.2)
    rng = np.random.default_rng(SEED + 10)
    s, _ = random_state(rng)
    Abar, Bbar = (np.asarray(a) for a in _pred(cfg, jnp.asarray(s)))
    Abar_ref, Bbar_ref = explicit_prediction(cfg, s)
    np.testing.assert_allclose(Abar, Abar_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Bbar, Bbar_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_stacked_prediction_equals_stepwise_propagation(seed):
    rng = np.random.default_rng(SEED + 20 + seed)
    s, v_prev = random_state(rng)
    X = np.concatenate([s, v_prev])
    U = rng.normal(size=6 * CFG.N) * np.tile(CFG.u_max, CFG.N)
    A, B = explicit_AB(CFG, s)
    Xs, x = [], X
    for i in range(CFG.N):  # eq. (27)
        x = A @ x + B @ U[6 * i : 6 * (i + 1)]
        Xs.append(x)
    Xs = np.concatenate(Xs)
    Abar, Bbar = (np.asarray(a) for a in _pred(CFG, jnp.asarray(s)))
    np.testing.assert_allclose(Abar @ X + Bbar @ U, Xs, rtol=0, atol=1e-12 * max(1.0, np.abs(Xs).max()))


def _explicit_case(seed):
    """A random state and instant, the package's QP there, and the explicit Abar, Bbar."""
    rng = np.random.default_rng(seed)
    s, v_prev = random_state(rng)
    k = int(rng.integers(0, TRAJ.n_steps(CFG.T)))
    prob = _build(CFG, TRAJ, jnp.asarray(s), jnp.asarray(v_prev), k)
    Abar, Bbar = explicit_prediction(CFG, s)
    return rng, k, np.concatenate([s, v_prev]), prob, Abar, Bbar


@pytest.mark.parametrize("seed", range(4))
def test_cost_matches_explicit_construction(seed):
    rng, k, X, prob, Abar, Bbar = _explicit_case(SEED + 30 + seed)
    _, Qbar_x, Qbar_u = explicit_weights(CFG)
    H_ref = 2.0 * (Bbar.T @ Qbar_x @ Bbar + Qbar_u)  # eq. (49)
    f_ref = 2.0 * Bbar.T @ Qbar_x @ (Abar @ X - explicit_Xd(CFG, TRAJ, k))
    H = np.asarray(prob.H)
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-9 * np.abs(H_ref).max())
    np.testing.assert_allclose(np.asarray(prob.f), f_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(f_ref).max()))
    # the QP is convex
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    assert np.linalg.eigvalsh(H).min() > 0
    # the full cost (44) up to a constant: J(U) = U'HU/2 + f'U + const
    U1, U2 = rng.normal(size=(2, 6 * CFG.N)) * 0.1

    def J(U):
        E = Abar @ X + Bbar @ U - explicit_Xd(CFG, TRAJ, k)
        return E @ Qbar_x @ E + U @ Qbar_u @ U

    def Jqp(U):
        return 0.5 * U @ H @ U + np.asarray(prob.f) @ U

    np.testing.assert_allclose(J(U1) - J(U2), Jqp(U1) - Jqp(U2), rtol=1e-9)


def test_constraint_rows_paper():
    # x and y are unbounded (eq. 31); z, the angles and the velocities are bounded
    assert mpc.constraint_rows(CFG) == tuple(range(2, 12))
    assert mpc.n_rows(CFG) == CFG.N * 10


@pytest.mark.parametrize("seed", range(3))
def test_constraints_match_explicit_rows(seed):
    _, k, X, prob, Abar, Bbar = _explicit_case(SEED + 40 + seed)
    rows = mpc.constraint_rows(CFG)
    sel = np.array([12 * i + r for i in range(CFG.N) for r in rows])
    Xmax = np.tile(CFG.X_max, CFG.N)
    Xmin = np.tile(CFG.X_min, CFG.N)
    free = Abar @ X
    np.testing.assert_allclose(np.asarray(prob.C), Bbar[sel], rtol=0, atol=1e-12 * np.abs(Bbar).max())
    # eqs (34)-(35): Xmin - Abar X <= Bbar U <= Xmax - Abar X (infinite bounds stay infinite)
    np.testing.assert_allclose(np.asarray(prob.u), (Xmax - free)[sel], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(prob.l), (Xmin - free)[sel], rtol=1e-12, atol=1e-12)
    assert np.isneginf(np.asarray(prob.l)[0])  # z has no lower bound
    assert np.asarray(prob.u)[0] == pytest.approx(-free[2])  # z <= 0
    # eqs (32)-(33): box on the increments
    np.testing.assert_array_equal(np.asarray(prob.lb), np.tile(CFG.u_min, CFG.N))
    np.testing.assert_array_equal(np.asarray(prob.ub), np.tile(CFG.u_max, CFG.N))
    # a U satisfying the rows gives predicted states inside the bounds
    U = np.zeros(6 * CFG.N)
    Cx = np.asarray(prob.C) @ U
    inside = (np.asarray(prob.l) <= Cx) & (Cx <= np.asarray(prob.u))
    Xp = (free + Bbar @ U)[sel]
    np.testing.assert_array_equal(inside, (Xmin[sel] <= Xp) & (Xp <= Xmax[sel]))


def test_shift_drops_first_stage_repeats_last():
    N = CFG.N
    r = len(mpc.constraint_rows(CFG))
    x = jnp.arange(6 * N, dtype=jnp.float64)
    yb = 100.0 + jnp.arange(6 * N, dtype=jnp.float64)
    yc = 1000.0 + jnp.arange(r * N, dtype=jnp.float64)
    out = mpc.shift(CFG, qp.Warm(x=x, y_box=yb, y_c=yc))

    def expect(a, w):
        a = np.asarray(a)
        return np.concatenate([a[w:], a[-w:]])

    np.testing.assert_array_equal(np.asarray(out.x), expect(x, 6))
    np.testing.assert_array_equal(np.asarray(out.y_box), expect(yb, 6))
    np.testing.assert_array_equal(np.asarray(out.y_c), expect(yc, r))
    assert out.x.shape == x.shape and out.y_box.shape == yb.shape and out.y_c.shape == yc.shape
    # stage 1 of the new guess is stage 2 of the old one; the last two stages are equal
    np.testing.assert_array_equal(np.asarray(out.x[:6]), np.asarray(x[6:12]))
    np.testing.assert_array_equal(np.asarray(out.x[-6:]), np.asarray(out.x[-12:-6]))
