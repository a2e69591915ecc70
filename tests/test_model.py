"""Tests of the 6-DOF model, eqs (1)-(13): kinematics G1, G2 and dynamics M, C, D, g."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from auvjax import model, plants
from auvjax.params import FALCON

P = FALCON
RNG_SEED = 20240611
N_SAMPLES = 50

_C = jax.jit(jax.vmap(lambda v: model.C(P, v)))
_D = jax.jit(jax.vmap(lambda v: model.D(P, v)))
_G1 = jax.jit(jax.vmap(model.G1))
_G2 = jax.jit(jax.vmap(model.G2))
_g = jax.jit(jax.vmap(lambda s: model.g(P, s)))


def skew(a):
    """S(a) with S(a) b = a x b."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def random_velocities(rng, n=N_SAMPLES):
    scale = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
    return rng.normal(size=(n, 6)) * scale


def random_attitudes(rng, n=N_SAMPLES, pitch_max=1.2):
    roll = rng.uniform(-np.pi, np.pi, n)
    pitch = rng.uniform(-pitch_max, pitch_max, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    return np.stack([roll, pitch, yaw], axis=1)


def scipy_R(att):
    roll, pitch, yaw = att
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


# --------------------------------------------------------------------------- M, C, D


def test_mass_matrix_symmetric_positive_definite():
    Mm = np.asarray(model.M(P))
    assert Mm.shape == (6, 6)
    np.testing.assert_array_equal(Mm, Mm.T)
    eig = np.linalg.eigvalsh(Mm)
    assert eig.min() > 0
    # diagonal = rigid body + added mass (added-mass coefficients are negative in Table 1)
    expected = [P.m - P.X_dvx, P.m - P.Y_dvy, P.m - P.Z_dvz, P.Ix - P.K_dwx, P.Iy - P.M_dwy, P.Iz - P.N_dwz]
    np.testing.assert_allclose(np.diag(Mm), expected, rtol=1e-15)


def test_coriolis_skew_and_no_work():
    rng = np.random.default_rng(RNG_SEED)
    V = random_velocities(rng)
    Cs = np.asarray(_C(jnp.asarray(V)))
    Mnorm = np.abs(model.M_diag(P)).max()
    for v, Cv in zip(V, Cs):
        scale = Mnorm * np.dot(v, v)
        assert abs(v @ Cv @ v) <= 1e-9 * scale
        np.testing.assert_allclose(Cv + Cv.T, 0.0, atol=1e-9 * Mnorm * np.linalg.norm(v))
        # not trivially zero
        assert np.abs(Cv).max() > 1e-3 * Mnorm * np.abs(v).max()


def fossen_C(Md, v):
    """Fossen (2011) eq. (3.59)/(6.43)-style C(v) for diagonal M with origin at the CG:
    C(v) = [[0, -S(M1 v1)], [-S(M1 v1), -S(M2 v2)]]."""
    M1, M2 = np.diag(Md[:3]), np.diag(Md[3:])
    a1, a2 = M1 @ v[:3], M2 @ v[3:]
    top = np.hstack([np.zeros((3, 3)), -skew(a1)])
    bot = np.hstack([-skew(a1), -skew(a2)])
    return np.vstack([top, bot])


def test_fossen_sign_convention_of_reference():
    """Self-check of the reference: with C = [[0, -S(M1 v1)], [-S(M1 v1), -S(M2 v2)]] the
    Coriolis term C(v) v equals [w x (M1 v1); v1 x (M1 v1) + w x (M2 w)] (Kirchhoff's
    equations, d/dt p + w x p = f, d/dt h + w x h + v x p = m)."""
    rng = np.random.default_rng(RNG_SEED + 1)
    Md = np.asarray(model.M_diag(P))
    for v in random_velocities(rng, 10):
        p_lin = Md[:3] * v[:3]
        h_ang = Md[3:] * v[3:]
        expected = np.concatenate([np.cross(v[3:], p_lin), np.cross(v[:3], p_lin) + np.cross(v[3:], h_ang)])
        np.testing.assert_allclose(fossen_C(Md, v) @ v, expected, rtol=1e-12, atol=1e-12)


def test_coriolis_matches_fossen_construction():
    rng = np.random.default_rng(RNG_SEED + 2)
    V = random_velocities(rng)
    Md = np.asarray(model.M_diag(P))
    Cs = np.asarray(_C(jnp.asarray(V)))
    for v, Cv in zip(V, Cs):
        ref = fossen_C(Md, v)
        np.testing.assert_allclose(Cv, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_damping_dissipative():
    rng = np.random.default_rng(RNG_SEED + 3)
    V = random_velocities(rng)
    Ds = np.asarray(_D(jnp.asarray(V)))
    for v, Dv in zip(V, Ds):
        assert v @ Dv @ v > 0
    # also for tiny velocities (linear damping dominates)
    v = 1e-6 * V[0]
    assert v @ np.asarray(model.D(P, jnp.asarray(v))) @ v > 0


# --------------------------------------------------------------------------- G1, G2


def test_G1_matches_scipy_zyx():
    rng = np.random.default_rng(RNG_SEED + 4)
    A = random_attitudes(rng, pitch_max=np.pi / 2)
    Rs = np.asarray(_G1(jnp.asarray(A)))
    for att, R in zip(A, Rs):
        np.testing.assert_allclose(R, scipy_R(att), atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(R) - 1.0) < 1e-12


def test_G2_maps_body_rates_to_euler_rates():
    """R(att(t)) with att_dot = G2(att) w must satisfy R_dot = R S(w) (w in the body frame)."""
    rng = np.random.default_rng(RNG_SEED + 5)
    A = random_attitudes(rng)
    W = rng.normal(size=(N_SAMPLES, 3))
    G2s = np.asarray(_G2(jnp.asarray(A)))
    h = 1e-5  # central difference: truncation O(h^2) ~ 1e-10, rounding ~ eps / h ~ 1e-11
    for att, w, G2 in zip(A, W, G2s):
        q = G2 @ w
        R = scipy_R(att)
        Rdot_fd = (scipy_R(att + h * q) - scipy_R(att - h * q)) / (2 * h)
        scale = max(1.0, np.abs(q).max())
        np.testing.assert_allclose(Rdot_fd, R @ skew(w), atol=1e-6 * scale)


def test_J_block_structure_and_kinematics():
    rng = np.random.default_rng(RNG_SEED + 6)
    s = np.concatenate([rng.normal(size=3), random_attitudes(rng, 1)[0]])
    v = rng.normal(size=6)
    Jm = np.asarray(model.J(jnp.asarray(s)))
    np.testing.assert_allclose(Jm[:3, :3], scipy_R(s[3:]), atol=1e-12)
    np.testing.assert_allclose(Jm[3:, 3:], np.asarray(model.G2(jnp.asarray(s[3:]))), atol=0)
    np.testing.assert_array_equal(Jm[:3, 3:], 0.0)
    np.testing.assert_array_equal(Jm[3:, :3], 0.0)
    np.testing.assert_allclose(np.asarray(model.kinematics(jnp.asarray(s), jnp.asarray(v))), Jm @ v, atol=1e-12)


# --------------------------------------------------------------------------- g(s)


def _W_B_rB(p=P):
    W, B = p.m * p.g, p.b * p.g
    rB = np.array([p.xB, -p.yB, -p.zB])  # FRD (Table 1) -> FLU
    return W, B, rB


def test_restoring_at_rest():
    W, B, rB = _W_B_rB()
    assert B > W  # Falcon is slightly buoyant
    gval = np.asarray(model.g(P, jnp.zeros(6)))
    np.testing.assert_allclose(gval[:3], [0.0, 0.0, -(B - W)], atol=1e-12)
    assert gval[2] < 0  # on the left of M v' + ... + g = tau: net force is up
    np.testing.assert_allclose(gval[3:], -B * np.cross(rB, [0.0, 0.0, 1.0]), rtol=1e-12, atol=1e-14)
    # independent of position and yaw
    s = jnp.array([3.0, -4.0, -50.0, 0.0, 0.0, 1.3])
    np.testing.assert_allclose(np.asarray(model.g(P, s)), gval, atol=1e-12)


def test_restoring_matches_scipy_construction():
    W, B, rB = _W_B_rB()
    rng = np.random.default_rng(RNG_SEED + 7)
    A = random_attitudes(rng, pitch_max=np.pi / 2)
    S = np.concatenate([rng.normal(size=(N_SAMPLES, 3)), A], axis=1)
    gs = np.asarray(_g(jnp.asarray(S)))
    for att, gval in zip(A, gs):
        k = scipy_R(att).T @ np.array([0.0, 0.0, 1.0])  # inertial up, in body coordinates
        ref = -np.concatenate([(B - W) * k, np.cross(rB, B * k)])
        np.testing.assert_allclose(gval, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_restoring_moments_are_stabilising(sign):
    """Centre of buoyancy above the centre of gravity: a roll (pitch) disturbance produces
    an angular acceleration -g/M that opposes it."""
    Md = np.asarray(model.M_diag(P))
    ang = sign * np.pi / 12
    g_roll = np.asarray(model.g(P, jnp.array([0.0, 0.0, 0.0, ang, 0.0, 0.0])))
    assert np.sign(g_roll[3]) == sign
    assert -g_roll[3] / Md[3] * sign < 0
    g_pitch = np.asarray(model.g(P, jnp.array([0.0, 0.0, 0.0, 0.0, ang, 0.0])))
    assert np.sign(g_pitch[4]) == sign
    assert -g_pitch[4] / Md[4] * sign < 0


# --------------------------------------------------------------------------- energy


def test_kinetic_energy_decays_without_thrust_or_restoring():
    p = FALCON._replace(b=FALCON.m, xB=0.0, yB=0.0, zB=0.0)
    np.testing.assert_allclose(np.asarray(model.g(p, jnp.array([0, 0, 0, 0.4, -0.3, 1.0]))), 0.0, atol=1e-12)
    Md = np.asarray(model.M_diag(p))

    def zero_tau(s, v):
        return jnp.zeros(6, dtype=v.dtype)

    step = jax.jit(lambda s, v: plants.dynamic_step(p, s, v, zero_tau, jnp.zeros(3), 0.2, 4))
    rng = np.random.default_rng(RNG_SEED + 8)
    for _ in range(3):
        s = jnp.zeros(6)
        v = jnp.asarray(random_velocities(rng, 1)[0])
        E = [0.5 * float(np.sum(Md * np.asarray(v) ** 2))]
        for _ in range(40):
            s, v = step(s, v)
            E.append(0.5 * float(np.sum(Md * np.asarray(v) ** 2)))
        E = np.array(E)
        assert np.all(np.diff(E) < 0), E
        assert E[-1] < 0.5 * E[0]  # 8 s of drag removes a good share of it
