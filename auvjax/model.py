"""6-DOF AUV model: kinematics eqs (1)-(8), dynamics eqs (9)-(13).

Every function is written for one vehicle at one instant; batch with ``jax.vmap``.
Vectors: s = [x, y, z, phi_x, phi_y, phi_z] (m, rad, ENU inertial frame),
v = [vx, vy, vz, wx, wy, wz] (m/s, rad/s, FLU body frame), tau (N, N m).
"""

from __future__ import annotations

import jax.numpy as jnp

from auvjax.params import VehicleParams


def G1(att):
    """eq. (2): body-to-inertial rotation, ZYX Euler angles att = [phi_x, phi_y, phi_z]."""
    cx, cy, cz = jnp.cos(att)
    sx, sy, sz = jnp.sin(att)
    return jnp.array(
        [
            [cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
            [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
            [-sy, sx * cy, cx * cy],
        ]
    )


def G2(att):
    """eq. (4): body rates to Euler-angle rates (singular at phi_y = +-pi/2)."""
    cx, cy, _ = jnp.cos(att)
    sx, _, _ = jnp.sin(att)
    ty = jnp.tan(att[1])
    zero, one = jnp.zeros_like(cx), jnp.ones_like(cx)
    return jnp.array(
        [
            [one, sx * ty, cx * ty],
            [zero, cx, -sx],
            [zero, sx / cy, cx / cy],
        ]
    )


def J(s):
    """eq. (6): G = blockdiag(G1, G2), so that s_dot = G v (eq. 5)."""
    att = s[3:]
    Z = jnp.zeros((3, 3), dtype=s.dtype)
    return jnp.block([[G1(att), Z], [Z, G2(att)]])


def kinematics(s, v):
    """eq. (5): s_dot = G(s) v."""
    att = s[3:]
    return jnp.concatenate([G1(att) @ v[:3], G2(att) @ v[3:]])


def M_diag(p: VehicleParams):
    """eq. (9): M = M_RB + M_A, diagonal (origin at the centre of gravity)."""
    return jnp.array(
        [
            p.m - p.X_dvx,
            p.m - p.Y_dvy,
            p.m - p.Z_dvz,
            p.Ix - p.K_dwx,
            p.Iy - p.M_dwy,
            p.Iz - p.N_dwz,
        ]
    )


def M(p: VehicleParams):
    return jnp.diag(M_diag(p))


def C(p: VehicleParams, v):
    """eqs (10)-(12): C(v) = C_RB(v) + C_A(v), skew-symmetric."""
    vx, vy, vz, wx, wy, wz = v
    m = p.m
    z = jnp.zeros_like(vx)
    C_RB = jnp.array(
        [
            [z, z, z, z, m * vz, -m * vy],
            [z, z, z, -m * vz, z, m * vx],
            [z, z, z, m * vy, -m * vx, z],
            [z, m * vz, -m * vy, z, p.Iz * wz, -p.Iy * wy],
            [-m * vz, z, m * vx, -p.Iz * wz, z, p.Ix * wx],
            [m * vy, -m * vx, z, p.Iy * wy, -p.Ix * wx, z],
        ]
    )
    Xa, Ya, Za = p.X_dvx * vx, p.Y_dvy * vy, p.Z_dvz * vz
    Ka, Ma, Na = p.K_dwx * wx, p.M_dwy * wy, p.N_dwz * wz
    C_A = jnp.array(
        [
            [z, z, z, z, -Za, Ya],
            [z, z, z, Za, z, -Xa],
            [z, z, z, -Ya, Xa, z],
            [z, -Za, Ya, z, -Na, Ma],
            [Za, z, -Xa, Na, z, -Ka],
            [-Ya, Xa, z, -Ma, Ka, z],
        ]
    )
    return C_RB + C_A


def D_diag(p: VehicleParams, v):
    """D(v) below eq. (12): linear plus quadratic drag, diagonal."""
    lin = jnp.array([p.X_vx, p.Y_vy, p.Z_vz, p.K_wx, p.M_wy, p.N_wz])
    quad = jnp.array([p.X_vxvx, p.Y_vyvy, p.Z_vzvz, p.K_wxwx, p.M_wywy, p.N_wzwz])
    return lin + quad * jnp.abs(v)


def D(p: VehicleParams, v):
    return jnp.diag(D_diag(p, v))


def g(p: VehicleParams, s):
    """Restoring forces and moments g(s), the ENU/FLU counterpart of eq. (13).

    Eq. (13) is Fossen's NED/FRD formula; used verbatim in the paper's ENU frame it would
    make the (slightly buoyant, B > W) vehicle sink. We derive g in the frame the rest of
    the paper uses instead: weight W = m g acts down at the centre of gravity (the
    origin), buoyancy B = b g acts up at r_B, and g(s) = -[f; r_B x f_B] (it sits on the
    left of eq. 9). With k = G1^T e_z = [-sin phi_y, sin phi_x cos phi_y,
    cos phi_x cos phi_y], f = (B - W) k and f_B = B k. Table 1's r_B is given in Falcon's
    FRD body frame, so r_B(FLU) = (x_B, -y_B, -z_B): the centre of buoyancy sits 4.3 cm
    above the centre of gravity and roll and pitch are statically stable, as the paper
    assumes when it cites "metacentric restoring forces". The moment rows then equal
    eq. (13)'s for y_B and z_B; the x_B terms (0.5 N m) change sign; the force rows are
    eq. (13)'s with the sign that makes a buoyant vehicle rise.
    """
    W, B = p.m * p.g, p.b * p.g
    sx, sy = jnp.sin(s[3]), jnp.sin(s[4])
    cx, cy = jnp.cos(s[3]), jnp.cos(s[4])
    k = jnp.array([-sy, sx * cy, cx * cy])
    rB = jnp.array([p.xB, -p.yB, -p.zB])
    return jnp.concatenate([-(B - W) * k, -B * jnp.cross(rB, k)])


def N(p: VehicleParams, s, v):
    """eq. (59): N(s, v) = C(v) v + D(v) v + g(s)."""
    return C(p, v) @ v + D_diag(p, v) * v + g(p, s)


def acceleration(p: VehicleParams, s, v, tau):
    """eq. (9) solved for v_dot (M is diagonal)."""
    return (tau - N(p, s, v)) / M_diag(p)
