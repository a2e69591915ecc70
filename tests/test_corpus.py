"""The QP stress corpus (``auvjax.corpus``, tests/data/stress_corpus.npz): 480 MPC QPs (49) at states the
studies reach (nominal, extreme attitudes, velocities at their limits, near the surface and off the path,
state rows no input meets, recorded sinusoid and edge-of-loss runs), each against its ProxSuite reference.

Tolerance 1e-6 (the product's float64 bound). The references are ProxSuite's at eps_abs 1e-10
(``corpus.references``), stored with the corpus; ``test_stored_references_are_proxsuites`` re-solves a
sample here. A relaxed reference (state rows no input meets) is the exact-penalty problem's solution (eps_abs
1e-11 where ProxSuite ends solved, ``check.penalty_reference``): the JAX solver solves the same penalty problem
(``qp.Settings.penalty``).

Every path the product uses is checked on all 480: the generic solver cold (the interior point) and
warm-started (ADMM, polish, interior-point fallback), and the structured operators of the closed loop
(``structure.operators``) cold and warm. The warm start is the receding-horizon shift (``mpc.shift``) of
the cold solution, as in the closed loop. Solves are vmapped 16 at a time (the main job's width).
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import check, closedloop, corpus, mpc, qp, structure
from auvjax.params import PAPER_MPC

PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "stress_corpus.npz")
S = closedloop.MPC_QP  # the closed loop's settings (rho 0.05); the generic default differs only in rho
TOL64 = 1e-6
GAP = 1e-9  # relaxed QPs: penalty objective above the reference's, relative (``_assert_all_right``)


def _solve(data, warm, states, settings, structured):
    def one(a):
        q, w, s = a
        ops = structure.operators(PAPER_MPC, s, settings) if structured else None
        return qp.solve(q, settings, w, ops)

    return jax.lax.map(one, (data, warm, states), batch_size=16)


_solve_jit = jax.jit(_solve, static_argnums=(3, 4))


@pytest.fixture(scope="module")
def stress():
    c = corpus.load(PATH)
    return c, corpus.qps(c)


def _run(stress, warm_from, structured, settings=S):
    c, q = stress
    warm = None if warm_from is None else jax.vmap(lambda x, yb, yc: mpc.shift(PAPER_MPC, qp.Warm(x, yb, yc)))(
        warm_from.x, warm_from.y_box, warm_from.y_c)
    return jax.tree.map(np.asarray, _solve_jit(q, warm, jnp.asarray(c["s"]), settings, structured))


@pytest.fixture(scope="module")
def cold(stress):
    return _run(stress, None, False)


def _penalty_gap(stress, x):
    """Penalty-problem objective of x minus the reference's, relative to |reference| (relaxed QPs)."""
    c, q = stress
    A = [np.asarray(a)[c["relaxed"]] for a in q]
    ref = check.objectives(*A[:5], c["x_ref"][c["relaxed"]], S.penalty)
    return (check.objectives(*A[:5], x[c["relaxed"]], S.penalty) - ref) / np.abs(ref)


def _penalty_gap_all(stress, x):
    gap = np.zeros(x.shape[0])
    gap[stress[0]["relaxed"]] = _penalty_gap(stress, x)
    return gap


def _assert_all_right(stress, r):
    """Every QP converged with the reference's status. A QP that meets its rows: within 1e-6 of the
    reference. A relaxed one is judged on the penalty problem it is: an exact active-set point (the
    polish's KKT test passed), within 1e-6 of it too, and its objective at most the reference's (relative
    1e-9: at 1e-11 apart the penalty terms, up to 1e6, move the objective by about that). The penalty
    problems are flat (H >= 0.2 I against penalty terms up to 1e6), so their references are ProxSuite's
    at eps_abs 1e-11 (``check.penalty_reference``): at 1e-9 one edge-of-loss reference was 3e-5 from
    ours with an objective 3e-9 above ours (docs/solver.md)."""
    c, _ = stress
    err = np.max(np.abs(r.x - c["x_ref"]), axis=1)
    bad = np.flatnonzero((err > TOL64) & ~c["relaxed"])
    assert bad.size == 0, [(int(i), corpus.CLASSES[c["cls"][i]], float(err[i])) for i in bad[:10]]
    assert np.all(_penalty_gap(stress, r.x) <= GAP) and np.all(err[c["relaxed"]] <= TOL64)
    assert np.all(r.converged & r.polished)
    assert np.all(r.status == np.where(c["relaxed"], qp.RELAXED, qp.SOLVED))
    assert np.array_equal(r.relaxed, c["relaxed"])


def test_corpus_covers_the_classes(stress):
    c, q = stress
    counts = np.bincount(c["cls"], minlength=len(corpus.CLASSES))
    assert c["cls"].size >= 400 and np.all(counts >= 60)
    # hard QPs: many active constraints at the references, and relaxed ones in several classes
    x, A = c["x_ref"], [np.asarray(a) for a in q]
    at_box = np.isclose(x, A[5], atol=1e-9) | np.isclose(x, A[6], atol=1e-9)
    Cx = np.einsum("bmn,bn->bm", A[2], x)
    at_row = np.isclose(Cx, A[3], atol=1e-7) | np.isclose(Cx, A[4], atol=1e-7)
    assert np.mean(at_box.sum(1) + at_row.sum(1)) >= 15 and np.max(at_box.sum(1) + at_row.sum(1)) >= 40
    assert len(set(c["cls"][c["relaxed"]])) >= 3 and c["relaxed"].sum() >= 60


def test_stored_references_are_proxsuites(stress):
    """Every 12th QP re-solved by ProxSuite here (cold, eps_abs 1e-10; 1e-11 for the penalty problems
    of the relaxed ones): the stored reference is its solution. 1e-7: the penalty problems are badly
    scaled (penalty 1e5 against H ~ 1) and ProxSuite's own accuracy on them is about 1e-8."""
    c, q = stress
    idx = np.arange(0, c["cls"].size, 12)
    sub = jax.tree.map(lambda a: a[idx], q)
    x_ref, relaxed = corpus.references(sub, S.penalty)
    assert np.array_equal(relaxed, c["relaxed"][idx])
    assert np.max(np.abs(x_ref - c["x_ref"][idx])) <= 1e-7


def test_generic_cold_solves_every_qp(stress, cold):
    _assert_all_right(stress, cold)
    assert np.all(cold.fallback)  # cold, no operators: the interior point


def test_generic_warm_solves_every_qp(stress, cold):
    _assert_all_right(stress, _run(stress, cold, False))


def test_structured_cold_solves_every_qp(stress):
    _assert_all_right(stress, _run(stress, None, True))


def test_structured_warm_solves_every_qp(stress, cold):
    r = _run(stress, cold, True)
    _assert_all_right(stress, r)
    assert 0 < np.sum(r.fallback) < r.fallback.size  # the ADMM's polish solves some, the fallback the rest


def test_no_qp_is_reported_converged_while_off(stress):
    """A budget too small to finish (8 interior-point iterations, one polish round, no ADMM polish
    before the fallback) leaves many QPs off; every one of them must be flagged unconverged."""
    c, _ = stress
    short = S._replace(ipm_iters=8, polish_rounds=1)
    r = _run(stress, None, False, short)
    err = np.max(np.abs(r.x - c["x_ref"]), axis=1)
    assert np.sum(err > TOL64) >= 50  # the test has teeth
    off = (err > TOL64) | (_penalty_gap_all(stress, r.x) > GAP)
    assert not np.any(r.converged & off)
    assert np.all(r.status[~r.converged] != qp.SOLVED)


def test_float32_every_10th_qp(stress):
    """float32 (the generic cold path, every 10th QP): finite, inside the box, and every QP reported
    converged within 1e-3 of the float64 reference (float32 rounding, 6e-8, times the penalty problems'
    scale of up to 1e5 leaves about 1e-3; measured on all 480: median 3e-6, none converged above 1e-3)."""
    c, q = stress
    idx = np.arange(0, c["cls"].size, 10)
    q32 = jax.tree.map(lambda a: jnp.asarray(a[idx], jnp.float32), q)
    r = jax.tree.map(np.asarray, _solve_jit(q32, None, jnp.asarray(c["s"][idx], jnp.float32), S, False))
    x = r.x.astype(np.float64)
    assert np.all(np.isfinite(x)) and np.all(x >= np.asarray(q32.lb)) and np.all(x <= np.asarray(q32.ub))
    err = np.max(np.abs(x - c["x_ref"][idx]), axis=1)
    assert np.sum(r.converged) >= 0.9 * idx.size and np.all(err[r.converged] <= 1e-3)


# Three relaxed QPs of a margin-study run (paper controller, dynamic plant, +-1 % error on every
# coefficient, seeds that kept the path): pose s, MPC state v(k-1) and step k on the raster.
MARGIN_RELAXED = (
    ([59.257498591674775, 8.311956208672553, -40.63997588441353, 3.152156898779798, -1.251159980848184,
      0.03549994780140335], [0.7280144912100645, -0.7433436657747782, 0.5048951477822705, -0.19737073879582956,
                             -0.01375668059058988, 0.12667843397044337], 137),
    ([40.76690716759007, 40.0612625605962, -22.46945693523858, 3.1290568030410686, 1.2579646131535478,
      -1.7053336751061454], [-0.21039525654833874, -1.3261274786736708, 0.6504923959215676, -0.24439008959351258,
                             -0.003977683681382626, -0.06312327305940252], 401),
    ([9.890114664591927, 19.587340626203712, -31.998520440822904, 3.110869805164943, 0.43703461568176033,
      1.3834903770395421], [-0.32808124974533215, -1.2913547393352676, 0.1385486205015073, -0.06420654921845832,
                            -0.05298555540120877, -0.22791176246776335], 261),
)


def test_check_keeps_a_relaxed_qps_optimum():
    """The study's check must not call the penalty problem's optimum off. Warm-started at it, ProxSuite
    (eps_abs 1e-9) stops up to 7.8e-3 away on these QPs (the failure the check guards against, asserted
    so the test has teeth); ``check_many`` then solves again cold at eps_abs 1e-11 and agrees with the
    optimum to 1e-9. The optimum here is ProxSuite's own at 1e-11, which the JAX solver reached within
    3e-12 in the run."""
    s, v, k = (np.array(a) for a in zip(*MARGIN_RELAXED))
    q = corpus.qps(dict(traj=np.full(k.size, corpus.TRAJECTORIES.index("raster")), k=k, s=s, v_prev=v))
    A = [np.asarray(a) for a in q]
    one = [[a[i] for a in A] for i in range(len(MARGIN_RELAXED))]
    opt = [check.reference(*d, S.penalty, eps=1e-11, max_iter=1000, slack_eps=1e-11) for d in one]
    assert all(o[1] == "PROXQP_SOLVED" for o in opt)
    x_opt = np.stack([o[0] for o in opt])
    warm = np.stack([check.reference(*d, S.penalty, x0=x, eps=1e-12)[0] for d, x in zip(one, x_opt)])
    assert np.max(np.abs(warm - x_opt)) > 1e-3
    out = check.check_many(q, x_opt, np.ones(len(MARGIN_RELAXED), bool), penalty=S.penalty)
    assert np.all(out["err_inf"] <= 1e-9)


def test_a_relaxed_qps_certificate_holds_at_its_optimum_only(stress, cold):
    """``check.slack_certificate`` on the corpus's relaxed QPs at the JAX solver's cold solutions: it holds
    on most, and where it holds the solution is within the product's 1e-6 of the stored ProxSuite reference
    (measured: 1.5e-7 at most, on a QP where the stored reference's objective is the higher and a cold
    ProxSuite solve at eps_abs 1e-12 ends 4e-14 from ours); each solution moved by 1e-7 in one free component
    fails it (the test has teeth: with H >= 0.2 I the move leaves a stationarity residual near 2e-8, far
    above its eps 1e-9). ``check_many`` then gives such a QP the solution itself as its reference, in 0
    iterations."""
    c, q = stress
    rel = np.flatnonzero(c["relaxed"])
    A = [np.asarray(a) for a in q]
    x = cold.x.astype(np.float64)
    held = np.array([check.slack_certificate(*[a[i] for a in A], S.penalty, x[i]) for i in rel])
    assert held.mean() >= 0.8
    err = np.max(np.abs(x[rel] - c["x_ref"][rel]), axis=1)
    assert np.all(err[held] <= TOL64)
    for i in rel[held][:20]:
        j = np.flatnonzero((x[i] > A[5][i] + 1e-3) & (x[i] < A[6][i] - 1e-3))[0]
        moved = x[i].copy()
        moved[j] += 1e-7
        assert not check.slack_certificate(*[a[i] for a in A], S.penalty, moved)
    out = check.check_many([a[rel] for a in A], x[rel], np.ones(rel.size, bool), penalty=S.penalty)
    assert np.all(out["ref_iters"][held] == 0) and np.all(out["err_inf"][held] == 0)
    assert np.all(out["err_inf"] <= TOL64)


REPEAT_CHECK = """
import sys
import numpy as np
from auvjax import check
with np.load(sys.argv[1]) as z:
    q, x = [z[k] for k in ("H", "f", "C", "l", "u", "lb", "ub")], z["x"]
outs = [check.check_many(q, x, np.zeros(x.shape[0], bool))["x_ref"] for _ in range(3)]
print(check.BUILD, sum(int(np.any(o != outs[0])) for o in outs[1:]))
"""


def test_the_check_gives_the_same_reference_on_every_call(stress, tmp_path):
    """A study's check loads ProxSuite's generic build: the same QPs checked three times in one process
    give the same references bit for bit. The corpus's 345 hard QPs, each x moved by 1e-4 so that
    ProxSuite iterates; in a fresh process, as a study has it (a test process may hold another build).
    ProxSuite's AVX2 build fails this here: its repeats differed on 100 of these QPs (docs/verification.md)."""
    import subprocess
    import sys

    c, q = stress
    hard = ~c["relaxed"]
    x = c["x_ref"][hard] + 1e-4 * np.random.default_rng(0).standard_normal(c["x_ref"][hard].shape)
    names = ("H", "f", "C", "l", "u", "lb", "ub")
    np.savez(tmp_path / "qps.npz", x=x, **{k: np.asarray(a)[hard] for k, a in zip(names, q)})
    out = subprocess.run([sys.executable, "-c", REPEAT_CHECK, str(tmp_path / "qps.npz")], capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["proxsuite_pywrap", "0"]
