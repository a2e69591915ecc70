"""The loop a user would otherwise write: NumPy prediction and QP assembly plus ProxSuite, seed by seed.

This is the benchmark's baseline and an independent cross-check of the JAX closed loop
(``closedloop.simulate``): the same Algorithm 1, written plainly in NumPy without any JAX
and without the structure ``mpc``/``structure`` exploit, so that agreement of the two
(cross-track error series to 1e-6, ``tests/test_benchmark.py``) checks the prediction,
the QP, the plants and the inversion together.

- Prediction, eqs (19)-(29): A = [[I, G T], [0, I]], B = [[G T], [I]] with G = J(s) frozen at
  the measured pose (eq. 6); Abar stacks A^i, Bbar the blocks A^(i-j) B, both by repeated
  matrix products, i = 1..N.
- QP (49) at every step: H = 2 (Bbar' Qbar_x Bbar + Qbar_u), f = 2 Bbar' Qbar_x (Abar X - Xbar_d),
  Q_x weighting the positions only (Q_y = qy I_3, docs/conventions.md), Y_d((k + i) T), i = 1..N;
  rows of X with a finite bound become rows C = Bbar[rows], l = X_min - (Abar X)[rows],
  u = X_max - (Abar X)[rows], in the order of ``mpc.build_qp`` (by stage: z, angles, velocities);
  the box u_min <= U <= u_max (eqs 30-33).
- ProxSuite dense, one ``QP`` object per seed, ``update`` (with the preconditioner) and ``solve`` every
  step, warm-started explicitly at the previous step's x and row multipliers z. The box is passed as
  rows of C (ProxSuite 0.8's box mode and explicit warm starts do not mix: docs/solver.md). eps_abs = 1e-12:
  at 1e-10 (or with ``WARM_START_WITH_PREVIOUS_RESULT``) single warm solutions of the dynamic run can
  land up to about 6e-6 off a cold solve, which the closed loop carries into the cross-track error.
  The rows are hard here; auvjax softens them with an exact penalty, which gives the same
  solution whenever the hard QP is feasible (the paper's scenarios; ``qp_status`` records it).
- Plants (``plants.py``): RK4 with ``substeps`` sub-steps per period T. Kinematic: s_dot = G(s) v_cmd + [d; 0].
  Dynamic: eqs (5), (9) with M, C(v), D(v) and the ENU/FLU restoring vector g(s) of ``model.g``,
  forces from the dynamic inversion (52) tau = M u/T + N_nom(s, v) evaluated at every RK4 stage
  (``SimConfig.inversion = "stage"``).
- Disturbance: the inertial velocity d(k) per period is *input data* (``disturbance_series``
  takes it from ``auvjax.disturbances.velocity`` for a seed so both loops see the same numbers).

It takes ProxSuite from ``check.py`` (its generic build), as the studies' check does; the benchmark's
timed loop imports the fastest build first (``experiments/benchmark.py``). It imports no JAX
(``disturbance_series`` imports JAX lazily to produce the input data; the loop itself never touches
it). float64 only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from auvjax.check import proxsuite
from auvjax.params import FALCON, PAPER_MPC, MPCConfig, VehicleParams

BIG = 1e20  # ProxSuite's stand-in for an infinite bound


# ----- desired trajectories, eqs (64)-(65), NumPy --------------------------------------------------------------
def raster(t: float) -> np.ndarray:
    """eq. (64), m; the last leg continues past 220 s."""
    z = 3.0 * t / 22.0 - 50.0
    if t < 60.0:
        x, y = t, 0.0
    elif t < 80.0:
        x, y = 60.0, t - 60.0
    elif t < 140.0:
        x, y = 140.0 - t, 20.0
    elif t < 160.0:
        x, y = 0.0, t - 120.0
    else:
        x, y = t - 160.0, 40.0
    return np.array([x, y, z])


def sinusoid(t: float) -> np.ndarray:
    """eq. (65), m."""
    return np.array([t, 25.0 * np.sin(0.1 * t), 3.0 * t / 10.0 - 50.0])


TRAJECTORIES = {"raster": (raster, 220.0), "sinusoid": (sinusoid, 100.0)}


# ----- kinematics and dynamics, eqs (1)-(13), (59) ------------------------------------------------------------
def G1(att) -> np.ndarray:
    """eq. (2), ZYX Euler angles."""
    cx, cy, cz = np.cos(att)
    sx, sy, sz = np.sin(att)
    return np.array([[cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
                     [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
                     [-sy, sx * cy, cx * cy]])


def G2(att) -> np.ndarray:
    """eq. (4)."""
    cx, cy, sx, ty = np.cos(att[0]), np.cos(att[1]), np.sin(att[0]), np.tan(att[1])
    return np.array([[1.0, sx * ty, cx * ty], [0.0, cx, -sx], [0.0, sx / cy, cx / cy]])


def J(s) -> np.ndarray:
    """eq. (6): blockdiag(G1, G2)."""
    G = np.zeros((6, 6))
    G[:3, :3] = G1(s[3:])
    G[3:, 3:] = G2(s[3:])
    return G


def mass(p: VehicleParams) -> np.ndarray:
    """eq. (9): diagonal of M = M_RB + M_A."""
    return np.array([p.m - p.X_dvx, p.m - p.Y_dvy, p.m - p.Z_dvz, p.Ix - p.K_dwx, p.Iy - p.M_dwy, p.Iz - p.N_dwz])


def coriolis(p: VehicleParams, v) -> np.ndarray:
    """eqs (10)-(12): C_RB(v) + C_A(v)."""
    vx, vy, vz, wx, wy, wz = v
    m = p.m
    C_RB = np.array([[0, 0, 0, 0, m * vz, -m * vy],
                     [0, 0, 0, -m * vz, 0, m * vx],
                     [0, 0, 0, m * vy, -m * vx, 0],
                     [0, m * vz, -m * vy, 0, p.Iz * wz, -p.Iy * wy],
                     [-m * vz, 0, m * vx, -p.Iz * wz, 0, p.Ix * wx],
                     [m * vy, -m * vx, 0, p.Iy * wy, -p.Ix * wx, 0]], dtype=float)
    Xa, Ya, Za = p.X_dvx * vx, p.Y_dvy * vy, p.Z_dvz * vz
    Ka, Ma, Na = p.K_dwx * wx, p.M_dwy * wy, p.N_dwz * wz
    C_A = np.array([[0, 0, 0, 0, -Za, Ya],
                    [0, 0, 0, Za, 0, -Xa],
                    [0, 0, 0, -Ya, Xa, 0],
                    [0, -Za, Ya, 0, -Na, Ma],
                    [Za, 0, -Xa, Na, 0, -Ka],
                    [-Ya, Xa, 0, -Ma, Ka, 0]], dtype=float)
    return C_RB + C_A


def damping(p: VehicleParams, v) -> np.ndarray:
    """D(v): diagonal, linear plus quadratic."""
    lin = np.array([p.X_vx, p.Y_vy, p.Z_vz, p.K_wx, p.M_wy, p.N_wz])
    quad = np.array([p.X_vxvx, p.Y_vyvy, p.Z_vzvz, p.K_wxwx, p.M_wywy, p.N_wzwz])
    return lin + quad * np.abs(v)


def restoring(p: VehicleParams, s) -> np.ndarray:
    """g(s) in ENU/FLU (``model.g``): weight down at the CG, buoyancy up at r_B = (x_B, -y_B, -z_B)."""
    W, B = p.m * p.g, p.b * p.g
    k = np.array([-np.sin(s[4]), np.sin(s[3]) * np.cos(s[4]), np.cos(s[3]) * np.cos(s[4])])  # G1' e_z
    rx, ry, rz = p.xB, -p.yB, -p.zB
    rB_x_k = np.array([ry * k[2] - rz * k[1], rz * k[0] - rx * k[2], rx * k[1] - ry * k[0]])  # r_B x k
    return np.concatenate([-(B - W) * k, -B * rB_x_k])


def nonlinear(p: VehicleParams, s, v) -> np.ndarray:
    """eq. (59): N(s, v) = C(v) v + D(v) v + g(s)."""
    return coriolis(p, v) @ v + damping(p, v) * v + restoring(p, s)


def kinematics(s, v) -> np.ndarray:
    """eq. (5): s_dot = G(s) v."""
    return J(s) @ v


# ----- plants ----------------------------------------------------------------------------------------------------
def rk4(fun, x, dt: float, substeps: int):
    h = dt / substeps
    for _ in range(substeps):
        k1 = fun(x)
        k2 = fun(x + 0.5 * h * k1)
        k3 = fun(x + 0.5 * h * k2)
        k4 = fun(x + h * k3)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def kinematic_step(s, v_cmd, d, T: float, substeps: int):
    drift = np.concatenate([d, np.zeros(3)])
    return rk4(lambda s_: kinematics(s_, v_cmd) + drift, s, T, substeps), v_cmd


def dynamic_step(plant: VehicleParams, nominal: VehicleParams, s, v, u, d, T: float, substeps: int):
    """Dynamic plant with the inversion (52) at every RK4 stage: tau = M_nom u/T + N_nom(s, v)."""
    drift = np.concatenate([d, np.zeros(3)])
    M_plant, M_nom, vdot = mass(plant), mass(nominal), u / T

    def f(x):
        s_, v_ = x[:6], x[6:]
        tau = M_nom * vdot + nonlinear(nominal, s_, v_)  # eq. (52)
        return np.concatenate([kinematics(s_, v_) + drift, (tau - nonlinear(plant, s_, v_)) / M_plant])  # eq. (9)

    x = rk4(f, np.concatenate([s, v]), T, substeps)
    return x[:6], x[6:]


# ----- MPC: prediction and QP, eqs (19)-(49) --------------------------------------------------------------------
def prediction(cfg: MPCConfig, s):
    """eqs (22)-(23), (28)-(29): Abar (12N, 12), Bbar (12N, 6N) with G frozen at s."""
    N, T = cfg.N, cfg.T
    GT = J(s) * T
    A = np.block([[np.eye(6), GT], [np.zeros((6, 6)), np.eye(6)]])
    B = np.vstack([GT, np.eye(6)])
    powers = [np.eye(12)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    Abar = np.vstack(powers[1:])
    Bbar = np.zeros((12 * N, 6 * N))
    for i in range(N):  # prediction i + 1
        for j in range(i + 1):  # input j
            Bbar[12 * i:12 * i + 12, 6 * j:6 * j + 6] = powers[i - j] @ B
    return Abar, Bbar


class QPData(NamedTuple):
    H: np.ndarray
    f: np.ndarray
    C: np.ndarray  # general rows (predicted-state bounds) only
    l: np.ndarray
    u: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


def qp_matrices(cfg: MPCConfig, trajectory, s, v_prev, k: int) -> QPData:
    """QP (49) at instant k for X(k) = [s; v(k-1)]."""
    N = cfg.N
    Abar, Bbar = prediction(cfg, s)
    X = np.concatenate([s, v_prev])
    free = Abar @ X
    Qx = np.diag([cfg.qy] * 3 + [0.0] * 9)  # eq. (43): positions only
    Qbar = np.kron(np.eye(N), Qx)
    Xd = np.zeros(12 * N)
    for i in range(N):
        Xd[12 * i:12 * i + 3] = trajectory((k + i + 1) * cfg.T)
    H = 2.0 * (Bbar.T @ Qbar @ Bbar + cfg.qu * np.eye(6 * N))
    f = 2.0 * Bbar.T @ Qbar @ (free - Xd)
    lo, hi = np.asarray(cfg.X_min), np.asarray(cfg.X_max)
    rows = [i for i in range(12) if np.isfinite(lo[i]) or np.isfinite(hi[i])]
    sel = np.array([12 * i + r for i in range(N) for r in rows])
    return QPData(H=H, f=f, C=Bbar[sel], l=np.tile(lo[rows], N) - free[sel], u=np.tile(hi[rows], N) - free[sel],
                  lb=np.tile(cfg.u_min, N), ub=np.tile(cfg.u_max, N))


class LoopResult(NamedTuple):
    t: np.ndarray  # (steps,)
    s: np.ndarray  # (steps, 6) pose at instant k, before the input is applied
    v: np.ndarray  # (steps, 6) measured body velocity
    cte: np.ndarray  # (steps,) cross-track error, m
    qp_x: np.ndarray  # (steps, 6N)
    qp_iters: np.ndarray  # (steps,) ProxSuite iterations
    qp_solved: np.ndarray  # (steps,) bool


def run_seed(d: np.ndarray, plant: str = "kinematic", cfg: MPCConfig = PAPER_MPC, trajectory: str = "raster",
             plant_p: VehicleParams = FALCON, nominal_p: VehicleParams = FALCON, substeps: int = 10,
             eps_abs: float = 1e-12) -> LoopResult:
    """One seed of Algorithm 1 (the ``paper`` controller); ``d`` (steps, 3): disturbance velocity of each period."""
    if plant not in ("kinematic", "dynamic"):
        raise ValueError(f"plant must be 'kinematic' or 'dynamic', got {plant!r}")
    traj = TRAJECTORIES[trajectory][0]
    d = np.asarray(d, dtype=np.float64)
    steps, N = d.shape[0], cfg.N
    n = 6 * N
    s, v = np.array(cfg.s0, dtype=float), np.array(cfg.v0, dtype=float)
    out = LoopResult(t=np.arange(steps) * cfg.T, s=np.zeros((steps, 6)), v=np.zeros((steps, 6)),
                     cte=np.zeros(steps), qp_x=np.zeros((steps, n)), qp_iters=np.zeros(steps, dtype=int),
                     qp_solved=np.zeros(steps, dtype=bool))
    solver, x, z = None, None, None
    for k in range(steps):
        t = k * cfg.T
        out.s[k], out.v[k] = s, v
        out.cte[k] = np.linalg.norm(s[:3] - traj(t))
        q = qp_matrices(cfg, traj, s, v, k)  # v(k-1) = the measured velocity (paper controller)
        C = np.vstack([q.C, np.eye(n)])  # box as rows of C
        lo = np.clip(np.concatenate([q.l, q.lb]), -BIG, BIG)
        hi = np.clip(np.concatenate([q.u, q.ub]), -BIG, BIG)
        if solver is None:
            solver = proxsuite.proxqp.dense.QP(n, 0, C.shape[0])
            solver.settings.eps_abs, solver.settings.eps_rel = eps_abs, 0.0
            solver.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
            solver.init(q.H, q.f, None, None, C, lo, hi)
            solver.solve()  # no previous step: a cold start
        else:
            solver.update(H=q.H, g=q.f, C=C, l=lo, u=hi, update_preconditioner=True)
            solver.solve(x, None, z)  # warm start at the previous step's primal and row multipliers
        x, z = np.array(solver.results.x), np.array(solver.results.z)  # the next step's warm start
        out.qp_x[k] = x
        out.qp_iters[k] = solver.results.info.iter
        out.qp_solved[k] = str(solver.results.info.status).endswith("SOLVED")
        u = x[:6]  # eq. (50)
        v_cmd = v + u  # eq. (18)
        if plant == "kinematic":
            s, v = kinematic_step(s, v_cmd, d[k], cfg.T, substeps)
        else:
            s, v = dynamic_step(plant_p, nominal_p, s, v, u, d[k], cfg.T, substeps)
    return out


def disturbance_series(dist, key, steps: int, T: float = PAPER_MPC.T) -> np.ndarray:
    """Input data, not solver code: d(k), k < steps, exactly as ``closedloop.step`` draws it for the
    run's disturbance key (``montecarlo.seed_keys(base, seed).disturbance``), float64, (steps, 3)."""
    import jax
    import jax.numpy as jnp

    from auvjax import disturbances

    k = jnp.arange(steps)
    vel = jax.jit(jax.vmap(lambda k_: disturbances.velocity(dist, key, k_, k_.astype(jnp.float64) * T)))
    return np.asarray(vel(k), dtype=np.float64)
