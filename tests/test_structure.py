"""The structured operators of the MPC QP against their dense construction, and the solver with
them against ProxSuite on MPC QPs at random attitudes and velocities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import check, mpc, qp, structure
from auvjax.params import PAPER_MPC
from auvjax.trajectories import RASTER

SETTINGS = qp.Settings()
N_QP = 12


def _states(rng, n):
    """Near the path at t = kT (as in closed loop): position within ~0.5 m, attitudes to 0.6 rad."""
    p = np.asarray(RASTER(jnp.asarray(20 * PAPER_MPC.T)))
    s = np.c_[p + 0.5 * rng.normal(size=(n, 3)), rng.uniform(-0.6, 0.6, size=(n, 3))]
    v = rng.normal(size=(n, 6)) * 0.1
    return jnp.asarray(s), jnp.asarray(v)


@jax.jit
def _build(s, v):
    def one(s_, v_):
        q = mpc.build_qp(PAPER_MPC, RASTER, s_, v_, jnp.asarray(20))
        o = structure.operators(PAPER_MPC, s_, SETTINGS)
        r = jnp.asarray(np.random.default_rng(0).normal(size=60))
        y = jnp.asarray(np.random.default_rng(1).normal(size=100))
        return (q, o.d, o.e, o.kinv(r), o.cs(r), o.cst(y), o.hinv, qp.solve(q, SETTINGS, None, o),
                o.rows(jnp.arange(100)[::-1]))
    return jax.vmap(one)(s, v)


@pytest.fixture(scope="module")
def built():
    return _build(*_states(np.random.default_rng(3), N_QP))


def test_operators_equal_dense_construction(built):
    """kinv, cs, cst against K = Hs + (sigma + rho) I + rho Cs'Cs built densely with the same
    scaling; round-off only (K's condition number is ~1e3: 1e-11 is generous). rows(idx) is C[idx]
    bit for bit (the same products and sum as mpc's two Kronecker terms)."""
    q, d, e, kinv_r, cs_r, cst_y, hinv, _, rows = built
    r = np.random.default_rng(0).normal(size=60)
    y = np.random.default_rng(1).normal(size=100)
    for i in range(N_QP):
        H, C = np.asarray(q.H[i]), np.asarray(q.C[i])
        di, ei = np.asarray(d[i]), np.asarray(e[i])
        Cs = ei[:, None] * C * di[None, :]
        K = di[:, None] * H * di[None, :] + (SETTINGS.sigma + SETTINGS.rho) * np.eye(60) + SETTINGS.rho * Cs.T @ Cs
        np.testing.assert_allclose(np.asarray(kinv_r[i]), np.linalg.solve(K, r), atol=1e-11)
        np.testing.assert_allclose(np.asarray(cs_r[i]), Cs @ r, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cst_y[i]), Cs.T @ y, atol=1e-12)
        np.testing.assert_allclose(np.asarray(hinv[i]) @ H, np.eye(60), atol=1e-10)
        np.testing.assert_array_equal(np.asarray(rows[i]), C[::-1])
        # the constant row scaling keeps the scaled rows within a factor ~2 of unit norm
        assert 0.3 < np.abs(Cs).max(axis=1).min() and np.abs(Cs).max() < 3.0


def test_structured_solve_matches_proxsuite(built):
    """Cold solves (400-iteration budget, range-space polish) of MPC QPs with random states:
    1e-6 is the product's float64 bound; a polished solution is exact to ~1e-12. Cold QPs with
    random v(k-1) and ~20 active bounds are harder than the closed loop's warm-started ones: a
    few end unpolished, and must then say so (status MAX_ITER, converged False)."""
    q, *_, res, _ = built
    for i in range(N_QP):
        data = [np.asarray(a[i]) for a in q]
        c = check.check(*data, np.asarray(res.x[i]), relaxed=bool(res.relaxed[i]), penalty=SETTINGS.penalty)
        if bool(res.converged[i]):
            assert c.err_inf <= 1e-6, (i, c.err_inf)
        else:
            assert int(res.status[i]) == qp.MAX_ITER and c.err_inf > 1e-9
    assert int(jnp.sum(res.converged)) >= N_QP - 3


def test_unsupported_structure_falls_back():
    """A configuration whose rows differ from the paper's gets no operators (dense path)."""
    cfg = PAPER_MPC.__class__(**{**PAPER_MPC.__dict__, "X_min": (-np.inf,) * 12, "X_max": (np.inf,) * 12})
    assert structure.operators(cfg, jnp.zeros(6), SETTINGS) is None
