"""The JAX QP solver against ProxSuite (an independent interior/proximal solver)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import check, qp

N_VAR, N_ROW, N_QP = 20, 15, 40
SETTINGS = qp.Settings()
# Tolerance: ProxSuite is run to eps_abs = 1e-12; the polished JAX solution is exact up to
# the LU solve (~1e-12 here). 1e-6 is the product's stated float64 bound.
TOL64 = 1e-6


def random_qp(rng, n=N_VAR, m=N_ROW):
    """Strictly convex QP with box and two-sided rows, several active at the optimum."""
    A = rng.normal(size=(n, n))
    H = A @ A.T + 0.1 * np.eye(n)
    f = 5.0 * rng.normal(size=n)
    C = rng.normal(size=(m, n))
    c0 = 0.3 * rng.normal(size=m)
    l = c0 - rng.uniform(0.1, 1.0, size=m)
    u = c0 + rng.uniform(0.1, 1.0, size=m)
    l[:3] = -np.inf  # one-sided rows
    lb, ub = -rng.uniform(0.1, 1.0, size=n), rng.uniform(0.1, 1.0, size=n)
    return [H, f, C, l, u, lb, ub]


def stack(qps):
    return qp.QP(*(jnp.asarray(np.stack(a)) for a in zip(*qps)))


_solve_batch = jax.jit(jax.vmap(lambda q: qp.solve(q, SETTINGS)))
_solve = jax.jit(qp.solve, static_argnums=1)


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(1)
    qps = [random_qp(rng) for _ in range(N_QP)]
    return qps, _solve_batch(stack(qps))


def test_random_qps_match_proxsuite(batch):
    qps, res = batch
    n_active_box = n_active_rows = 0
    for i, d in enumerate(qps):
        c = check.check(*d, np.asarray(res.x[i]))
        assert c.ref_status == "PROXQP_SOLVED"
        assert c.err_inf <= TOL64, (i, c.err_inf)
        x_cold, status, _ = check.reference(*d)  # no warm start: ProxSuite on its own
        assert status == "PROXQP_SOLVED" and np.max(np.abs(x_cold - c.x_ref)) <= TOL64, i
        assert c.max_violation <= 1e-9
        obj_ref = check.objectives(*(np.asarray(a)[None] for a in (*d[:5], c.x_ref)), np.inf)[0]
        assert abs(c.obj_gap) <= 1e-8 * (1 + abs(obj_ref))
        n_active_box += int(np.sum(np.isclose(c.x_ref, d[5]) | np.isclose(c.x_ref, d[6])))
        Cx = d[2] @ c.x_ref
        n_active_rows += int(np.sum(np.isclose(Cx, d[3]) | np.isclose(Cx, d[4])))
    # the family exercises both kinds of constraint
    assert n_active_box > N_QP and n_active_rows > N_QP
    assert bool(jnp.all(res.converged)) and bool(jnp.all(res.status == qp.SOLVED))


def test_active_duals_equal_least_squares_over_every_active_row(batch):
    """``check.active_duals`` uses the box's structure (the box multipliers take up what the rest
    leaves on the bound components). At the fixture's optima, whose active rows are linearly
    independent, it must equal plain least squares over every active row of [C; I]
    (np.linalg.lstsq) and zero the stationarity residual; ``check_many`` must give ``check``'s
    answers QP by QP. 1e-8: the solutions are exact to about 1e-12, the rows well conditioned."""
    qps, res = batch
    arrays = [np.stack(a) for a in zip(*qps)]
    x = np.asarray(res.x)
    z = check.active_duals(*arrays, x)
    many = check.check_many(arrays, x, np.zeros(N_QP, bool))
    n_general = 0
    for i, (H, f, C, l, u, lb, ub) in enumerate(qps):
        Cf, r = np.vstack([C, np.eye(N_VAR)]), np.concatenate([C @ x[i], x[i]])
        act = np.zeros(r.size, bool)
        for b in (np.concatenate([l, lb]), np.concatenate([u, ub])):
            act |= np.isfinite(b) & (np.abs(r - b) <= 1e-9 * np.maximum(1, np.abs(b)))
        g = H @ x[i] + f
        z_ls = np.zeros(Cf.shape[0])
        z_ls[act] = np.linalg.lstsq(Cf[act].T, -g, rcond=None)[0]
        np.testing.assert_allclose(z[i], z_ls, atol=1e-8, err_msg=str(i))
        assert np.max(np.abs(g + Cf.T @ z[i])) <= 1e-8
        n_general += int(act[:N_ROW].sum())
        one = check.check(H, f, C, l, u, lb, ub, x[i])
        assert many["err_inf"][i] == one.err_inf and many["ref_status"][i] == one.ref_status
    assert n_general > N_QP  # the general rows' least squares is exercised, not only the box


def test_check_many_reused_proxsuite_object_solves_each_qp(batch):
    """``check_many`` reuses one ProxSuite object (``update`` with each QP's data). Warm-started
    off the optimum (every other QP's x moved by 1e-3 inside the box), each reference must still be
    that QP's own cold ProxSuite solution (1e-6, as above): an object that kept an earlier QP's data
    would give that QP's optimum, and the moved QPs must report about the move as err_inf."""
    qps, res = batch
    arrays = [np.stack(a) for a in zip(*qps)]
    x = np.asarray(res.x).copy()
    moved = np.arange(N_QP) % 2 == 1
    x[moved] = np.clip(x[moved] + 1e-3, arrays[5][moved], arrays[6][moved])
    many = check.check_many(arrays, x, np.zeros(N_QP, bool))
    for i, d in enumerate(qps):
        x_cold, status, _ = check.reference(*d)
        assert status == "PROXQP_SOLVED" and many["ref_status"][i] == "PROXQP_SOLVED", i
        assert np.max(np.abs(many["x_ref"][i] - x_cold)) <= TOL64, i
    assert np.all(many["err_inf"][moved] >= 5e-4) and np.all(many["err_inf"][~moved] <= TOL64)
    assert np.all(many["ref_iters"][moved] > 0)


def test_kkt_residuals_small(batch):
    _, res = batch
    assert float(jnp.max(res.prim_res)) <= 1e-9
    assert float(jnp.max(res.dual_res)) <= 1e-7


def test_check_certifies_an_optimum_and_is_not_fooled_by_a_wrong_sign_kkt_point():
    """check's warm start (x, active-set multipliers) must certify only true optima.
    min 1/2 x'x - x_1 + x_2 over the box [0, 2]^2: the optimum (1, 0) is accepted without
    iterating; (0, 0) meets stationarity with x_1's lower-bound multiplier of the wrong
    sign, so ProxSuite must iterate back to (1, 0) and report the distance 1."""
    H, f = np.eye(2), np.array([-1.0, 1.0])
    C, l, u = np.zeros((1, 2)), np.array([-np.inf]), np.array([np.inf])
    lb, ub = np.zeros(2), np.full(2, 2.0)
    good = check.check(H, f, C, l, u, lb, ub, np.array([1.0, 0.0]))
    assert good.ref_status == "PROXQP_SOLVED" and good.ref_iters == 0 and good.err_inf <= 1e-12
    bad = check.check(H, f, C, l, u, lb, ub, np.array([0.0, 0.0]))
    assert bad.ref_status == "PROXQP_SOLVED" and bad.ref_iters > 0
    assert abs(bad.err_inf - 1.0) <= 1e-9 and np.allclose(bad.x_ref, [1.0, 0.0], atol=1e-9)


def test_vmap_equals_single_solves(batch):
    qps, res = batch
    for i in (0, 7):
        r = _solve(qp.QP(*map(jnp.asarray, qps[i])), SETTINGS)
        np.testing.assert_allclose(np.asarray(r.x), np.asarray(res.x[i]), rtol=0, atol=1e-12)


def test_warm_start_at_solution_is_kept(batch):
    qps, res = batch
    q = qp.QP(*map(jnp.asarray, qps[3]))
    warm = qp.Warm(res.x[3], res.y_box[3], res.y_c[3])
    r = _solve(q, SETTINGS._replace(iters=5), warm)
    assert bool(r.polished)
    np.testing.assert_allclose(np.asarray(r.x), np.asarray(res.x[3]), atol=1e-10)


def _stepped(q, s, warm):
    """``solve`` by hand through the public steps: prepare, init, update by chunks, finish."""
    sp = qp.prepare(q, s)
    k, n_chunks = qp.chunk(s, warm is not None)
    state = qp.init(sp, s, warm)
    for _ in range(n_chunks):  # the fixed schedule (early_exit=False): every chunk, unrolled here
        state = qp.update(sp, s, state, k)
    return qp.finish(sp, s, state)


_stepped_jit = jax.jit(_stepped, static_argnums=1)


def test_public_steps_give_solves_answer(batch):
    """init / update / finish, stepped in Python inside one jit, against ``solve``'s loop (the same
    arithmetic: every Result field equal to rounding, 1e-12), from a warm start away from the optimum;
    ``run`` is ``solve``; every status has its message."""
    qps, res = batch
    s = SETTINGS._replace(early_exit=False)
    q = qp.QP(*map(jnp.asarray, qps[5]))
    warm = qp.Warm(0.5 * res.x[5], 0.5 * res.y_box[5], 0.5 * res.y_c[5])
    a, b = _solve(q, s, warm), _stepped_jit(q, s, warm)
    for name in qp.Result._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=0, atol=1e-12,
                                   err_msg=name)
    assert bool(b.polished) and int(b.iters) == s.iters  # the whole schedule ran, a polish was accepted
    # run is solve: the same program (compared as jaxprs, so that it needs no compile of its own)
    assert str(jax.make_jaxpr(qp.run, static_argnums=1)(q, SETTINGS, warm)) == \
        str(jax.make_jaxpr(qp.solve, static_argnums=1)(q, SETTINGS, warm))
    assert [int(c) for c in qp.Status] == [qp.SOLVED, qp.MAX_ITER, qp.RELAXED, qp.INFEASIBLE]
    assert all(qp.Status(c).message == qp.MESSAGES[c] for c in qp.Status)
    assert qp.Status(int(res.status[0])) is qp.Status.SOLVED and qp.STATUS_NAMES[qp.RELAXED] == "relaxed"


def test_same_result_without_jit():
    rng = np.random.default_rng(5)
    d = random_qp(rng, n=6, m=4)
    q = qp.QP(*map(jnp.asarray, d))
    s = SETTINGS._replace(iters_cold=10, polish_rounds=1)  # op by op: keep it short
    with jax.disable_jit():
        r0 = qp.solve(q, s)
    r1 = _solve(q, s)
    np.testing.assert_allclose(np.asarray(r0.x), np.asarray(r1.x), atol=1e-12)


def test_infeasible_rows_are_relaxed_not_nan():
    """Rows that no point of the box meets: soft mode relaxes them (exact penalty) and
    matches ProxSuite on the same penalty problem; hard mode reports infeasibility."""
    n = 4
    H, f = np.eye(n), np.zeros(n)
    C = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    l, u = np.array([3.0, -0.5]), np.array([4.0, 0.5])  # x0 + x1 >= 3 impossible in [-1, 1]^2
    lb, ub = -np.ones(n), np.ones(n)
    q = qp.QP(*map(jnp.asarray, (H, f, C, l, u, lb, ub)))
    r = _solve(q, SETTINGS)
    assert bool(jnp.all(jnp.isfinite(r.x)))
    assert bool(r.relaxed) and int(r.status) == qp.RELAXED
    np.testing.assert_allclose(np.asarray(r.violation), 1.0, atol=1e-9)  # best is x0 = x1 = 1
    c = check.check(H, f, C, l, u, lb, ub, np.asarray(r.x), relaxed=True, penalty=SETTINGS.penalty)
    assert c.err_inf <= 1e-6
    hard = _solve(q, SETTINGS._replace(penalty=float("inf")))
    assert bool(jnp.all(jnp.isfinite(hard.x)))
    assert bool(hard.infeasible) and int(hard.status) == qp.INFEASIBLE


def test_empty_box_reported():
    q = qp.QP(jnp.eye(2), jnp.zeros(2), jnp.zeros((1, 2)), jnp.array([-1.0]), jnp.array([1.0]),
              jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0]))
    r = _solve(q, SETTINGS)
    assert bool(r.infeasible) and bool(jnp.all(jnp.isfinite(r.x)))


def test_gradient_through_solver_matches_finite_differences(batch):
    """d sum(x*)/d f through the unrolled solver (the polish makes it exact on the active set).
    Reverse mode needs the fixed schedule (early_exit=False); forward mode works with either."""
    qps, _ = batch
    d = qps[0]
    q = qp.QP(*map(jnp.asarray, d))
    fixed = SETTINGS._replace(early_exit=False)

    @jax.jit
    def loss(f):
        return jnp.sum(qp.solve(q._replace(f=f), fixed).x)

    g = jax.grad(loss)(q.f)
    h = 1e-6
    fd = np.array([(loss(q.f.at[i].add(h)) - loss(q.f.at[i].add(-h))) / (2 * h) for i in range(4)])
    # central differences: O(h^2) truncation (zero here, piecewise linear), 1e-16/h roundoff
    np.testing.assert_allclose(np.asarray(g[:4]), fd, atol=1e-6)
    g_fwd = jax.jit(jax.jacfwd(lambda f: jnp.sum(qp.solve(q._replace(f=f), SETTINGS).x)))(q.f)  # early exit
    np.testing.assert_allclose(np.asarray(g_fwd[:4]), fd, atol=1e-6)


def _box_active_qp(rng, n, k, m=4):
    """A QP with exactly k box bounds active at its known optimum x* (KKT built in: f = -H x* - y_box,
    multipliers of the right sign and 0.5 or more), rows far from their bounds."""
    A = rng.normal(size=(n, n))
    H = A @ A.T / n + np.eye(n)
    lb, ub = -np.ones(n), np.ones(n)
    x = rng.uniform(-0.5, 0.5, size=n)
    y = np.zeros(n)
    on = rng.choice(n, size=k, replace=False)
    up = rng.random(k) < 0.5
    x[on] = np.where(up, 1.0, -1.0)
    y[on] = np.where(up, 1.0, -1.0) * rng.uniform(0.5, 2.0, size=k)
    C = rng.normal(size=(m, n)) / np.sqrt(n)
    l, u = C @ x - 10.0, C @ x + 10.0
    return [H, -H @ x - y, C, l, u, lb, ub], x


def _tiered(q, settings):
    """qp.solve with the range-space polish (known H^-1), which is where the polish tiers live."""
    ops = qp.dense_operators(q, settings)._replace(hinv=jnp.linalg.inv(q.H))
    return qp.solve(q, settings, None, ops)


_solve_tiered = jax.jit(_tiered, static_argnums=1)


@pytest.mark.parametrize("early_exit", [True, False])
def test_polish_tiers_escalate_to_the_first_that_holds_the_active_set(early_exit):
    """The ADMM polish tiers alone (no interior-point fallback, which would solve what they cannot)."""
    # 20 active bounds: more than the small tier holds, fewer than the middle one; 30: more than that
    rng = np.random.default_rng(7)
    base = dict(iters_cold=400, polish_every=400, early_exit=early_exit, polish_first=(4, 1), fallback=False)
    for k, mid_holds in ((20, True), (30, False)):
        data, x_star = _box_active_qp(rng, 40, k)
        q = qp.QP(*(jnp.asarray(a) for a in data))
        # the full tier too small: only the middle one can polish the 20-bound QP
        r = _solve_tiered(q, qp.Settings(**base, polish_mid=(24, 2), polish_active=8, polish_rows=1))
        assert bool(r.polished) == mid_holds
        if mid_holds:
            np.testing.assert_allclose(np.asarray(r.x), x_star, atol=1e-9)
        if not early_exit:
            continue  # the selects of the fixed schedule: checked above; the rest is the tier order
        r = _solve_tiered(q, qp.Settings(**base, polish_mid=None, polish_active=8, polish_rows=1))
        assert not bool(r.polished)  # no middle tier: nothing holds 20 (or 30) active bounds
        # with a full tier that holds 30, every QP is polished to the optimum, whatever tier ran
        r = _solve_tiered(q, qp.Settings(**base, polish_mid=(24, 2), polish_active=36, polish_rows=4))
        assert bool(r.polished)
        np.testing.assert_allclose(np.asarray(r.x), x_star, atol=1e-9)
        ref, status, _ = check.reference(*data)
        assert status == "PROXQP_SOLVED"
        np.testing.assert_allclose(np.asarray(r.x), ref, atol=1e-8)  # ProxSuite to eps 1e-12
