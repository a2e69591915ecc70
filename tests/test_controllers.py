"""Controller variants (closedloop.SimConfig.controller): the paper's loop unchanged, tracking on the
nominal and a perturbed plant, the attitude cost against an explicit sum, every QP against ProxSuite."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import (
    check,
    closedloop,
    controllers,
    disturbances,
    inversion,
    metrics,
    model,
    montecarlo,
    mpc,
    observer,
    params,
    plants,
    qp,
    structure,
)
from auvjax.params import FALCON

STEPS = 140  # 70 s: the first leg and the first sharp turn of the raster (t = 60 s)
# the controllers run in closed loop below; dob_attitude (Observed's law with Attitude's cost, both run here) is
# tested as that composition, without a run of its own (one more compiled loop would cost the suite about 30 s)
CONTROLLERS = tuple(c for c in closedloop.CONTROLLERS if c != "dob_attitude")
# all added-mass and damping coefficients of the plant x 1.05: the paper's controller loses the path
HEAVY = FALCON._replace(**{n: 1.05 * getattr(FALCON, n)
                           for n in params.ADDED_MASS + params.LINEAR_DAMPING + params.QUADRATIC_DAMPING})
NONE = disturbances.DisturbanceParams()


def cfg_of(controller):
    return closedloop.SimConfig(plant="dynamic", n_steps=STEPS, controller=controller)


@pytest.fixture(scope="module")
def runs():
    """controller -> {"nominal": trace, "heavy": trace}; one compile per controller."""
    out = {}
    for c in CONTROLLERS:
        out[c] = {name: jax.tree.map(np.asarray, closedloop.simulate(cfg_of(c), p, FALCON, NONE))
                  for name, p in (("nominal", FALCON), ("heavy", HEAVY))}
    return out


def _reference_loop(cfg, plant_p, nominal_p, dist, key):
    """Algorithm 1 written out from the building blocks, without the variants' code paths."""
    c = cfg.mpc

    def body(carry, k):
        s, v, warm = carry
        t = k.astype(s.dtype) * c.T
        qpk = mpc.build_qp(c, cfg.trajectory, s, v, k)
        warm = mpc.shift(c, warm)
        ops = structure.operators(c, s, cfg.qp) if cfg.qp_structure else None  # as closedloop.step
        sol = qp.solve(qpk, cfg.qp, warm, ops, budget=jnp.where(k < cfg.cold_steps, cfg.qp.iters_cold, cfg.qp.iters))
        u = sol.x[:6]
        vdot = u / c.T
        d = disturbances.velocity(dist, key, k, t)
        s1, v1 = plants.dynamic_step(plant_p, s, v, lambda s_, v_: inversion.tau(nominal_p, s_, v_, vdot), d, c.T,
                                     cfg.substeps)
        return (s1, v1, qp.Warm(sol.x, sol.y_box, sol.y_c)), (s, v, sol.x, inversion.tau(nominal_p, s, v, vdot))

    init = closedloop.initial_carry(cfg)
    return jax.lax.scan(body, (init.s, init.v, init.warm), jnp.arange(cfg.steps))[1]


def test_paper_controller_is_the_core_loop_bit_for_bit(runs):
    """controller='paper' (the default) is exactly the loop written out from mpc, qp, inversion and plants:
    the same bits over the perturbed plant's 140 steps, saturated and relaxed QPs included (the variants'
    code paths are inert). If closedloop.step's qp.solve call changes, change the reference's the same way."""
    cfg = cfg_of("paper")
    assert closedloop.SimConfig().controller == controllers.Paper()
    tr = runs["paper"]["heavy"]
    ref = jax.jit(_reference_loop, static_argnums=0)(cfg, HEAVY, FALCON, NONE, jax.random.key(0))
    for name, a, b in zip(("s", "v", "qp_x", "tau"), (tr.s, tr.v, tr.qp_x, tr.tau), ref):
        np.testing.assert_array_equal(a, np.asarray(b), err_msg=name)
    np.testing.assert_array_equal(tr.v_prev, tr.v)  # the MPC's v(k-1) is the measured v


def test_plant_parameters_are_separate_from_the_controllers(runs):
    """The heavier plant (added mass and damping x1.05) changes the run; the controller's first force,
    computed from its own (nominal) model at the same initial state, does not change."""
    a, b = runs["paper"]["nominal"], runs["paper"]["heavy"]
    assert float(np.max(np.abs(a.s - b.s))) > 1e-4
    np.testing.assert_array_equal(a.tau[0], b.tau[0])


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_variant_tracks_the_nominal_raster(runs, controller):
    """Nominal plant, no disturbance, 70 s of the raster: not lost, mean error after 5 s <= 0.1 m and
    max <= 1.5 m (paper controller, whole raster: 0.039 / 1.38 m), no state limit relaxed. With the
    controller's own model the inner loop has nothing to correct (v = v_ref) and the vehicle never
    rotates, so the variants reproduce the paper's run to solver precision (1e-6 m)."""
    tr = runs[controller]["nominal"]
    st = metrics.stats(jnp.asarray(tr.cte), jnp.asarray(tr.t))
    lost, _ = montecarlo.loss(jax.tree.map(jnp.asarray, tr), 5.0)
    assert not bool(lost)
    assert float(st.mean) <= 0.1 and float(st.max) <= 1.5
    assert not tr.qp_relaxed.any() and tr.qp_converged.all()
    np.testing.assert_allclose(tr.cte, runs["paper"]["nominal"].cte, rtol=0, atol=1e-6)


def test_paper_controller_loses_the_path_on_the_perturbed_plant(runs):
    """The premise of docs/robustness.md: plant added mass and damping x 1.05,
    no disturbance. The angular rates are not fed back, the Munk-moment residual integrates, the rate
    and angle limits become infeasible and the error passes 5 m within seconds of the start-up."""
    tr = runs["paper"]["heavy"]
    lost, t_loss = montecarlo.loss(jax.tree.map(jnp.asarray, tr), 5.0)
    assert bool(lost) and float(t_loss) <= 10.0
    assert np.abs(tr.v[:, 3:]).max() > 1.0  # rad/s, far past the pi/18 limit
    assert tr.qp_relaxed.sum() > 100


@pytest.mark.parametrize("controller, att_bound", [("innerloop", 1.0), ("attitude", 0.2), ("dob", 1.0)])
def test_variants_hold_the_path_on_the_perturbed_plant(runs, controller, att_bound):
    """Same plant: both variants keep tracking (mean <= 0.1 m, max <= 2.5 m after 5 s; measured, whole
    raster: 0.044 / 1.94 m innerloop, 0.046 / 1.72 m attitude); the attitude weights keep |roll|, |pitch|
    <= 0.2 rad (measured 0.07 / 0.02) where the inner loop alone lets pitch wander (0.42 rad)."""
    tr = runs[controller]["heavy"]
    st = metrics.stats(jnp.asarray(tr.cte), jnp.asarray(tr.t))
    lost, _ = montecarlo.loss(jax.tree.map(jnp.asarray, tr), 5.0)
    assert not bool(lost)
    assert float(st.mean) <= 0.1 and float(st.max) <= 2.5
    assert np.abs(tr.s[:, 3:5]).max() <= att_bound
    assert np.abs(tr.v[:, 3:]).max() <= np.pi / 18  # the rate limit holds
    # the MPC's incremental state is the previous command, not the measured velocity
    np.testing.assert_array_equal(tr.v_prev[1:], tr.v_prev[:-1] + tr.u[:-1])
    assert np.abs(tr.v_prev - tr.v).max() > 1e-4


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_qp_of_a_variant_matches_proxsuite(runs, controller):
    """qp_data rebuilds each variant's QP (its cost, its v(k-1) = Trace.v_prev) from the trace:
    ProxSuite's solution of every QP within 1e-6 (the float64 bound, docs/reliability.md), for the variants on
    the perturbed plant (rotating, v(k-1) != v) and for the paper controller on the nominal plant
    (its perturbed run is lost: relaxed, unpolished QPs after 3 s)."""
    cfg = cfg_of(controller)
    tr = runs[controller]["nominal" if controller == "paper" else "heavy"]
    q = closedloop.qp_data(cfg, jax.tree.map(jnp.asarray, tr))
    res = check.check_many(q, tr.qp_x, tr.qp_relaxed, penalty=cfg.qp.penalty)
    assert all(s == "PROXQP_SOLVED" for s in res["ref_status"])
    assert res["err_inf"].max() <= 1e-6
    if controller == "attitude":  # H follows the attitude through G2 (eq. 4)
        assert np.abs(q.H[-1] - q.H[0]).max() > 1e-6


def test_attitude_cost_equals_the_explicit_stage_sum():
    """1/2 U'HU + f'U + const equals the cost summed stage by stage over the model (27) propagated one
    step at a time: positions (Q_y), attitude toward (0, 0, yaw_ref) (q_att), rates (q_rate), increments
    (Q_u), at a tilted attitude where H differs from the paper's."""
    c = params.PAPER_MPC
    cost = mpc.AttitudeCost(q_att=0.7, q_rate=1.3, yaw_ref=0.2)
    rng = np.random.default_rng(0)
    s = jnp.asarray([3.0, 1.0, -50.0, 0.3, -0.4, 0.9])
    v = jnp.asarray(rng.normal(size=6) * 0.2)
    traj = closedloop.SimConfig().trajectory
    q = mpc.build_qp(c, traj, s, v, 7, cost)
    G = np.asarray(model.J(s))
    A = np.block([[np.eye(6), G * c.T], [np.zeros((6, 6)), np.eye(6)]])
    B = np.vstack([G * c.T, np.eye(6)])
    Yd = np.asarray(mpc.reference_horizon(c, traj, 7, jnp.float64))
    ref = np.array([0.0, 0.0, 0.2])

    def J(U):
        X, total = np.concatenate([s, v]), 0.0
        for i in range(c.N):
            u = U[6 * i:6 * i + 6]
            X = A @ X + B @ u
            total += c.qy * np.sum((X[:3] - Yd[i]) ** 2) + c.qu * np.sum(u ** 2)
            total += cost.q_att * np.sum((X[3:6] - ref) ** 2) + cost.q_rate * np.sum(X[9:12] ** 2)
        return total

    H, f = np.asarray(q.H), np.asarray(q.f)
    assert np.abs(H - np.asarray(mpc.hessian(c))).max() > 1e-3
    for _ in range(3):
        U = rng.normal(size=6 * c.N) * 0.1
        np.testing.assert_allclose(J(U) - J(np.zeros_like(U)), 0.5 * U @ H @ U + f @ U, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    assert np.linalg.eigvalsh(H).min() > 0


def test_inner_loop_reduces_to_the_inversion_on_the_reference():
    """tau_inner = eq. (52) when v = v_ref; the feedback term is M K (v_ref - v)."""
    s = jnp.asarray([0.0, 0.0, -50.0, 0.1, -0.2, 0.3])
    v = jnp.asarray([1.0, -0.3, 0.2, 0.05, -0.02, 0.01])
    vdot = jnp.asarray([0.1, 0.0, -0.2, 0.01, 0.0, 0.02])
    np.testing.assert_allclose(inversion.tau_inner(FALCON, s, v, vdot, v, 10.0), inversion.tau(FALCON, s, v, vdot),
                               rtol=1e-14)
    dv = jnp.asarray([0.1, 0, 0, 0, 0, 0.01])
    extra = inversion.tau_inner(FALCON, s, v, vdot, v + dv, 10.0) - inversion.tau(FALCON, s, v, vdot)
    np.testing.assert_allclose(extra, model.M_diag(FALCON) * 10.0 * dv, rtol=1e-12)


def test_bad_controller_settings_are_clear_errors():
    with pytest.raises(ValueError, match="controller must be one of"):
        closedloop.SimConfig(controller="pid")
    with pytest.raises(ValueError, match="inner_gain must be in"):
        closedloop.SimConfig(controller=controllers.InnerLoop(inner_gain=100.0))
    with pytest.raises(ValueError, match="needs inversion='stage'"):
        closedloop.SimConfig(controller="attitude", plant="dynamic", inversion="hold")
    with pytest.raises(ValueError, match="q_att and q_rate"):
        dataclasses.replace(closedloop.SimConfig(), controller=controllers.Attitude(q_att=-1.0))


def test_a_controller_name_is_its_value_with_the_default_gains():
    """SimConfig holds the controller value; a name stands for controllers.named(name); "hold" is Paper(hold=True)."""
    for name in closedloop.CONTROLLERS:
        cfg = closedloop.SimConfig(controller=name)
        assert cfg == closedloop.SimConfig(controller=controllers.named(name)) and cfg.controller.name == name
        assert hash(cfg) == hash(closedloop.SimConfig(controller=controllers.named(name)))  # static under jit
    assert closedloop.SimConfig(inversion="hold").controller == controllers.Paper(hold=True)
    assert closedloop.SimConfig(controller=controllers.Paper(hold=True)).inversion == "hold"
    dob = closedloop.SimConfig(controller=controllers.named("dob", inner_gain=8.0, obs_gain=3.0)).controller
    assert (dob.inner_gain, dob.obs_gain) == (8.0, 3.0) and dob != controllers.Observed()
    assert controllers.named("attitude", q_att=0.5).cost(closedloop.PAPER_MPC).q_att == 0.5
    with pytest.raises(ValueError, match="obs_gain must be in"):
        closedloop.SimConfig(controller=controllers.Observed(obs_gain=0.0))
    with pytest.raises(ValueError, match="q_att and q_rate"):
        closedloop.SimConfig(controller=controllers.ObservedAttitude(q_rate=-1.0))


def test_dob_attitude_is_the_observer_law_with_the_attitude_cost():
    """dob_attitude = dob's wrench, observer and v(k-1) (the same methods) + attitude's cost terms with the
    same weights (the same AttitudeCost), on the generic QP path (its H follows the attitude)."""
    da = controllers.named("dob_attitude", inner_gain=8.0, obs_gain=3.0, q_att=0.5, q_rate=2.0)
    dob = controllers.named("dob", inner_gain=8.0, obs_gain=3.0)
    att = controllers.named("attitude", inner_gain=8.0, q_att=0.5, q_rate=2.0)
    m = closedloop.PAPER_MPC
    assert da.cost(m) == att.cost(m) == mpc.AttitudeCost(q_att=0.5, q_rate=2.0, yaw_ref=m.s0[5])
    assert dob.cost(m) is None and not da.structured and dob.structured
    for method in ("tau_at", "tau0", "advance", "wrench", "z0", "observe", "dhat_of", "v_prev"):
        assert getattr(type(da), method) is getattr(controllers.Observed, method), method
    assert (da.inner_gain, da.obs_gain) == (dob.inner_gain, dob.obs_gain)
    with pytest.raises(ValueError, match="or a controllers value"):
        closedloop.SimConfig(controller=3)


def test_observer_estimates_and_rejects_a_planted_constant_force():
    """An external constant force f (N, N m) that the controller's model lacks: the plant is the nominal
    one, so the residual is exactly f and delta_hat' = L (f - delta_hat), delta_hat(t) = f (1 - exp(-L t))
    (RK4 at h L = 0.1: relative error ~1e-7 per sub-step; tolerance 1e-5). Held at rest by the dob law
    (v_ref = 0), the velocity f pushes in decays once delta_hat has caught up: after 10 s it is below
    1 % of its peak, where the inner loop alone keeps the offset f / (M K)."""
    L, K, T, sub = 2.0, 10.0, 0.5, 10
    f = jnp.asarray([30.0, -20.0, 15.0, 4.0, -3.0, 2.0])
    s0 = jnp.asarray([0.0, 0.0, -50.0, 0.0, 0.0, 0.0])
    zero = jnp.zeros(6)

    def period(carry, dob):
        s, v, dhat = carry
        z = observer.z_of(FALCON, L, v, dhat)

        def ctrl(t, s_, v_, z_):
            return inversion.tau_dob(FALCON, s_, v_, zero, zero, K, observer.estimate(FALCON, L, v_, z_) * dob)

        # the plant gets ctrl + f; the observer is told only what the controller applied
        s1, v1, z1 = plants.dynamic_step_observed(FALCON, s, v, z, lambda t, s_, v_, z_: ctrl(t, s_, v_, z_) + f,
                                                  lambda s_, v_, z_, tau: observer.rate(FALCON, L, s_, v_, z_, tau - f),
                                                  jnp.zeros(3), T, substeps=sub)
        return (s1, v1, observer.estimate(FALCON, L, v1, z1)), (v1, observer.estimate(FALCON, L, v1, z1))

    run = jax.jit(lambda dob: jax.lax.scan(lambda c, _: period(c, dob), (s0, zero, zero), None, length=20)[1])
    v, dhat = map(np.asarray, run(1.0))
    t = T * np.arange(1, 21)
    np.testing.assert_allclose(dhat, np.asarray(f) * (1 - np.exp(-L * t))[:, None], rtol=1e-5, atol=1e-9)
    speed = np.abs(v).max(axis=1)
    assert speed[-1] <= 0.01 * speed.max()
    v_inner, _ = map(np.asarray, run(0.0))  # without the estimate: the offset f / (M K) stays
    np.testing.assert_allclose(v_inner[-1][:3], np.asarray(f / (model.M_diag(FALCON) * K))[:3], rtol=0.05)
    assert np.abs(v[-1]).max() <= 0.01 * np.abs(v_inner[-1]).max()


def test_observer_loop_under_vmap_and_grad():
    """The new pieces (observer state in the RK4 integration, the dob law) batch and differentiate:
    vmap over planted forces equals separate runs, and d(final estimate)/d(force) from jax.grad equals the
    central difference (the map is linear in f here: exact to rounding, tolerance 1e-7)."""
    L, K, T = 2.0, 10.0, 0.5
    s0 = jnp.asarray([0.0, 0.0, -50.0, 0.0, 0.0, 0.0])
    zero = jnp.zeros(6)

    def final_estimate(fx):
        f = jnp.zeros(6).at[0].set(fx)

        def period(carry, _):
            s, v, dhat = carry
            z = observer.z_of(FALCON, L, v, dhat)
            s1, v1, z1 = plants.dynamic_step_observed(
                FALCON, s, v, z,
                lambda t, s_, v_, z_: inversion.tau_dob(FALCON, s_, v_, zero, zero, K,
                                                        observer.estimate(FALCON, L, v_, z_)) + f,
                lambda s_, v_, z_, tau: observer.rate(FALCON, L, s_, v_, z_, tau - f), jnp.zeros(3), T, substeps=10)
            return (s1, v1, observer.estimate(FALCON, L, v1, z1)), None

        (_, _, dhat), _ = jax.lax.scan(period, (s0, zero, zero), None, length=4)
        return dhat[0]

    fs = jnp.asarray([5.0, -10.0, 20.0])
    one = jax.jit(final_estimate)  # compiled once: eager calls would dispatch every op of every sub-step
    batched = jax.jit(jax.vmap(final_estimate))(fs)
    np.testing.assert_allclose(batched, [float(one(f)) for f in fs], rtol=1e-12)
    g = float(jax.jit(jax.grad(final_estimate))(7.0))
    fd = (float(one(7.0 + 1e-3)) - float(one(7.0 - 1e-3))) / 2e-3
    np.testing.assert_allclose(g, fd, rtol=1e-7)
    np.testing.assert_allclose(g, 1 - np.exp(-L * 4 * T), rtol=1e-5)  # delta_hat = f (1 - exp(-L t))
