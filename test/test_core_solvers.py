"""Tests for ELIRL's L-step solvers (elirl_ros.core.lifelong.solvers, issue 30)."""

import copy
import types

import numpy as np
import pytest

from elirl_ros.core import elirl as elirl_mod
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.io import read_checked_npz, write_checked_npz
from elirl_ros.core.lasso import kkt_violation
from elirl_ros.core.lifelong import solvers
from elirl_ros.core.lifelong.solvers import (Factor, IterativeSolver, cholesky_step, make_solver,
                                             pcg)
from elirl_ros.engine import parameters

#: The promised agreement of the iterative L with the exact solve (relative).
L_RTOL = 1e-9


def _stream(seed, n, d, rank, revisit=0.0):
    """Return ``n`` observations (task_id, alpha (d,), H (d, d) of rank ``rank``)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        tid = int(rng.integers(0, i)) if i > 10 and rng.random() < revisit else i
        B = rng.standard_normal((d, rank))
        out.append((tid, rng.standard_normal(d), B @ B.T / rank))
    return out


def _exact_error(m):
    """Return how far ``m.L`` is from the exact solve of its (A, b, T) (drawn columns out)."""
    x, _ = cholesky_step(m.A, m.b, m.n_tasks, m.lam)
    X = x.reshape(m.L.shape, order="F")
    solved = (X * X).sum(axis=0) >= 1e-10        # the others were re-drawn (step 6)
    return float(np.linalg.norm((m.L - X)[:, solved]) / np.linalg.norm(X[:, solved]))


def _random_system(rng, n, T, lam, rank=None):
    """Return ``A0`` (n, n) = G G^T (G of ``rank`` columns, default n), ``b`` and R of M0."""
    G0 = rng.standard_normal((n, rank or n))
    A0 = np.asfortranarray(G0 @ G0.T)
    b = rng.standard_normal(n)
    _, c = cholesky_step(A0, b, T, lam)
    return A0, b, c


def _saved_state(m, path):
    """Save ``m`` to ``path``; return the file's (header, arrays), to edit into an old one."""
    m.save(path)
    return read_checked_npz(path, expected_format=elirl_mod.FORMAT_NAME,
                            supported_versions=set(elirl_mod.SUPPORTED_VERSIONS))


def _run(stream, check_every, **kwargs):
    m = ELIRL(kwargs.pop("k", 4), kwargs.pop("mu", 0.5), 1e-2, seed=3, **kwargs)
    worst = 0.0
    for i, (tid, alpha, H) in enumerate(stream):
        m.observe(tid, alpha, H)
        if i % check_every == 0 or i == len(stream) - 1:
            worst = max(worst, _exact_error(m))
    return m, worst


@pytest.mark.parametrize("d, k, rank, revisit", [(6, 3, 2, 0.0), (8, 4, 8, 0.2),
                                                 (12, 5, 3, 0.1)])
def test_iterative_L_equals_the_exact_solve_on_streams_of_1000_tasks(d, k, rank, revisit):
    stream = _stream(d + k, 1000, d, rank, revisit)
    it, worst = _run(stream, 10, k=k, solver="iterative")
    assert worst <= L_RTOL
    ex, _ = _run(stream, 10 ** 9, k=k, solver="exact")
    st = it.solver_stats()
    assert st["solver"] == "iterative" and st["solves"] >= 1000
    # the factorisations are refreshes, not one per step (the point of the solver)
    assert st["factorisations"] < st["solves"] / 3
    assert ex.solver_stats()["factorisations"] == ex.solver_stats()["solves"]
    # the two learners only differ by the solves' rounding, carried through the codes
    np.testing.assert_allclose(it.L, ex.L, rtol=1e-6, atol=1e-9)


def test_iterative_L_at_d_50():
    stream = _stream(50, 1000, 50, 10)
    it, worst = _run(stream, 50, k=5, solver="iterative")
    assert worst <= L_RTOL
    assert it.solver_stats()["factorisations"] < it.solver_stats()["solves"] / 3


def test_codes_stay_kkt_optimal_with_the_iterative_solver():
    mu = 0.5
    m = ELIRL(4, mu, 1e-2, seed=3, init_with_first_k=False, solver="iterative")
    for tid, alpha, H in _stream(7, 300, 8, 4, revisit=0.2):
        m.observe(tid, alpha, H)
        # the code was encoded against the basis without the task
        rec = m.task(tid)
        L_without = m._without.L
        assert kkt_violation(rec.s, rec.alpha, rec.hessian, L_without, mu) <= 1e-6
    m.reencode_all()
    for tid in m.task_ids:
        rec = m.task(tid)
        assert kkt_violation(rec.s, rec.alpha, rec.hessian, m.L, mu) <= 1e-6


def test_max_iter_1_falls_back_to_the_exact_solve_every_step():
    stream = _stream(11, 200, 6, 3, revisit=0.2)
    it, _ = _run(stream, 10 ** 9, solver="iterative", solver_max_iter=1)
    ex, _ = _run(stream, 10 ** 9, solver="exact")
    st = it.solver_stats()
    # the first step has no factor yet; every later PCG misses its tolerance in 1 iteration
    assert st["fallbacks"] == st["solves"] - 1 == st["factorisations"] - 1
    assert st["iterations"] == st["fallbacks"]
    # each fallback is the exact solve: bit-identical learners
    assert np.array_equal(it.L, ex.L) and np.array_equal(it.A, ex.A)


def test_pcg_reports_non_convergence_and_the_solver_falls_back():
    rng = np.random.default_rng(0)
    G = rng.standard_normal((20, 20))
    A = np.asfortranarray(G @ G.T)
    b = rng.standard_normal(20)
    x_exact, c = cholesky_step(A, b, 3, 0.1)
    stale, _ = cholesky_step(np.asfortranarray(np.eye(20)), b, 1, 0.1)
    _, c_stale = cholesky_step(np.asfortranarray(np.eye(20)), b, 1, 0.1)
    x, its, ok = pcg(A, b, 3, 0.1, np.zeros(20), Factor(c_stale), max_iter=2)
    assert not ok and its == 2
    x, its, ok = pcg(A, b, 3, 0.1, np.zeros(20), Factor(c_stale), max_iter=200)
    assert ok and np.linalg.norm(x - x_exact) <= 1e-10 * np.linalg.norm(x_exact)
    step = IterativeSolver(2).solve(A, b, 3, 0.1, np.zeros(20), Factor(c_stale))
    assert step.fell_back and step.factorised and np.array_equal(step.vec_L, x_exact)
    assert step.factor.c.dtype == np.float32
    assert np.array_equal(step.factor.c, c.astype(np.float32))
    # a good preconditioner and start: converged at once
    x, its, ok = pcg(A, b, 3, 0.1, x_exact, Factor(c), max_iter=1)
    assert ok and its <= 1


def test_refresh_is_planned_by_the_cost_model():
    stream = _stream(5, 400, 10, 10)
    m = ELIRL(5, 0.5, 1e-2, seed=3, solver="iterative", solver_max_iter=10 ** 4)
    for tid, alpha, H in stream:
        m.observe(tid, alpha, H)
    st = m.solver_stats()
    assert st["fallbacks"] == 0 and 1 < st["factorisations"] < st["solves"] / 3
    assert solvers.refresh_cost(1090) == 4 + 1090 // 30


def test_save_load_continues_bit_identically(tmp_path):
    stream = _stream(21, 160, 7, 3, revisit=0.25)
    a = ELIRL(4, 0.5, 1e-2, seed=3, solver="iterative")
    for tid, alpha, H in stream[:80]:
        a.observe(tid, alpha, H)
    a.save(tmp_path / "m.npz")
    b = ELIRL.load(tmp_path / "m.npz")
    assert b.solver == "iterative" and b.solver_stats() == a.solver_stats()
    assert np.array_equal(a._factor.c, b._factor.c) and a._factor.state() == b._factor.state()
    last = stream[79][0]
    rest = [(last, stream[81][1], stream[81][2])] + stream[80:]   # a revisit of the last task
    for tid, alpha, H in rest:
        a.observe(tid, alpha, H)
        b.observe(tid, alpha, H)
        assert np.array_equal(a.L, b.L) and np.array_equal(a.A, b.A)
        assert a.solver_stats() == b.solver_stats()
    for tid in a.task_ids:
        assert np.array_equal(a.code(tid), b.code(tid))


def test_revisit_of_the_most_recent_task_equals_its_first_arrival():
    stream = _stream(31, 120, 6, 3)
    alpha_new, H_new = stream[-1][1] + 0.1, stream[-1][2] * 1.5
    a = ELIRL(3, 0.5, 1e-2, seed=3, solver="iterative")
    b = ELIRL(3, 0.5, 1e-2, seed=3, solver="iterative")
    for tid, alpha, H in stream[:-1]:
        a.observe(tid, alpha, H)
        b.observe(tid, alpha, H)
    a.observe("last", stream[-1][1], stream[-1][2])
    a.observe("last", alpha_new, H_new)
    b.observe("last", alpha_new, H_new)
    assert np.array_equal(a.L, b.L) and np.array_equal(a.code("last"), b.code("last"))
    assert np.array_equal(a._factor.c, b._factor.c)


def test_a_file_from_before_the_solver_loads_as_exact(tmp_path):
    m = ELIRL(3, 0.5, 1e-2, seed=3, solver="exact")
    for tid, alpha, H in _stream(41, 20, 5, 2):
        m.observe(tid, alpha, H)
    header, arrays = _saved_state(m, tmp_path / "new.npz")
    for key in ("solver", "solver_max_iter"):
        del header["params"][key]
    for key in ("solver_stats", "factor_state"):
        del header[key]
    write_checked_npz(tmp_path / "old.npz", header, arrays)
    old = ELIRL.load(tmp_path / "old.npz")
    assert old.solver == "exact" and old.solver_stats()["solves"] == 0
    assert np.array_equal(old.L, m.L)
    alpha, H = _stream(42, 1, 5, 2)[0][1:]
    m.observe("x", alpha, H)
    old.observe("x", alpha, H)
    assert np.array_equal(old.L, m.L)


def test_a_file_with_a_double_precision_factor_continues_in_double_precision(tmp_path):
    # files from before the single-precision preconditioner hold a float64 factor:
    # it is kept as it is (dtrsv), so such a learner continues as it would have
    stream = _stream(43, 120, 6, 2, revisit=0.2)
    m = ELIRL(3, 0.5, 1e-2, seed=3, solver="iterative")
    for tid, alpha, H in stream[:60]:
        m.observe(tid, alpha, H)
    header, arrays = _saved_state(m, tmp_path / "new.npz")
    assert arrays["factor"].dtype == np.float32
    arrays["factor"] = arrays["factor"].astype(np.float64)
    write_checked_npz(tmp_path / "old.npz", header, arrays)
    a, b = ELIRL.load(tmp_path / "old.npz"), ELIRL.load(tmp_path / "old.npz")
    assert a._factor.c.dtype == np.float64 and a._factor.c.flags.f_contiguous
    for tid, alpha, H in stream[60:]:
        a.observe(tid, alpha, H)
        b.observe(tid, alpha, H)
        assert np.array_equal(a.L, b.L)
    assert _exact_error(a) <= L_RTOL
    assert a._factor.c.dtype == np.float32     # refreshed since: single precision again


@pytest.mark.parametrize("scale", [1e-30, 1.0, 1e30])
@pytest.mark.parametrize("cond", [1e2, 1e3, 1e8])
def test_pcg_with_a_single_precision_factor_reaches_the_double_precision_solve(scale, cond):
    # ill-conditioned systems and residuals far outside float32's range: the factor is
    # rounded to float32, the answer is still the exact solve to the promised tolerance
    rng = np.random.default_rng(int(np.log10(cond)))
    n = 60
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    A = np.asfortranarray((Q * np.geomspace(1.0, cond, n)) @ Q.T)
    A = np.asfortranarray(0.5 * (A + A.T))
    b = scale * rng.standard_normal(n)
    x_exact, c = cholesky_step(A, b, 4, 1e-3)
    A2 = np.asfortranarray(A + 0.05 * np.diag(rng.random(n)) * cond)   # the system moved on
    x2, _ = cholesky_step(A2, b, 5, 1e-3)
    rcond = solvers.reciprocal_condition(A, 4, 1e-3, c)
    assert rcond == pytest.approx(1.0 / np.linalg.cond(A / 4 + 1e-3 * np.eye(n), 1), rel=0.5)
    if rcond < solvers.SINGLE_RCOND:
        # the solver keeps such a factor in double precision: a fresh step says which
        step = IterativeSolver().solve(A, b, 4, 1e-3, np.zeros(n), None)
        assert step.factor.c.dtype == np.float64 and np.array_equal(step.factor.c, c)
        return
    x, its, ok = pcg(A2, b, 5, 1e-3, x_exact, Factor(solvers.single_precision(c)),
                     max_iter=200)
    assert ok and np.linalg.norm(x - x2) <= L_RTOL * np.linalg.norm(x2)


@pytest.mark.parametrize("kwargs, match", [
    ({"solver": "cg"}, r"solver must be one of \('exact', 'iterative'\); got solver='cg'"),
    ({"solver_max_iter": 0}, "solver_max_iter must be an integer >= 1; got solver_max_iter=0"),
    ({"solver_max_iter": True}, "solver_max_iter must be an integer >= 1"),
])
def test_bad_solver_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ELIRL(3, 0.5, 1e-2, **kwargs)


def test_solver_names_agree_with_the_parameter_table():
    assert set(parameters.SOLVERS) == set(solvers.SOLVERS)
    assert parameters.PARAMETERS["solver"].default == "exact" == ELIRL(2, 1.0, 1.0).solver
    assert parameters.PARAMETERS["solver_max_iter"].default == solvers.DEFAULT_MAX_ITER
    assert repr(make_solver("iterative", max_iter=7)) == "IterativeSolver(max_iter=7)"
    assert "solver='iterative'" in repr(ELIRL(2, 1.0, 1.0, solver="iterative"))
    assert "solver" not in repr(ELIRL(2, 1.0, 1.0))


@pytest.mark.parametrize("counted", [True, False])
def test_a_failure_inside_the_iterative_step_leaves_the_state_unchanged(monkeypatch, counted):
    if not counted:   # the spare buffers' other guard alone: never a state array
        monkeypatch.setattr(elirl_mod, "sys", types.SimpleNamespace(getrefcount=lambda o: 0))
    m = ELIRL(3, 0.5, 1e-2, seed=3, init_with_first_k=False, solver="iterative")
    stream = _stream(51, 40, 5, 2)
    for tid, alpha, H in stream[:-1]:
        m.observe(tid, alpha, H)
    before = (m.L, m._A, m.b, m._factor, m._without, m.solver_stats(), m.update_count)
    values = (m.A, m._without.A.copy())      # the spare buffers a failed step wrote are not these

    def boom(*args, **kwargs):
        raise FloatingPointError("simulated failure")

    monkeypatch.setattr(solvers.blas, "dsymv", boom)           # inside PCG
    monkeypatch.setattr(solvers, "cholesky_step", boom)        # a refresh or fallback
    for tid in (99, 0, stream[-2][0]):   # new task, older revisit, most-recent revisit
        with pytest.raises(FloatingPointError):
            m.observe(tid, *stream[-1][1:])
        after = (m.L, m._A, m.b, m._factor, m._without, m.solver_stats(), m.update_count)
        assert all(x is y or x == y for x, y in zip(before, after))
        assert np.array_equal(m.A, values[0]) and np.array_equal(m._without.A, values[1])


# ---- the low-rank terms of the preconditioner (the tasks added since its factor)

def test_update_directions_take_in_a_low_rank_hessian_exactly():
    rng = np.random.default_rng(7)
    d, k = 9, 3
    B = rng.standard_normal((d, 4))
    H = B @ B.T
    s = rng.standard_normal(k)
    W = solvers.update_directions(s, H, 5, 1e-2)
    assert W.shape == (d * k, 4)          # rank(H) columns, fewer than UPDATE_RANK
    full = np.kron(np.outer(s, s), H)
    assert np.allclose(W @ W.T, full, rtol=0, atol=1e-12 * np.abs(full).max())
    assert solvers.update_directions(np.zeros(k), H, 5, 1e-2) is None
    assert solvers.update_directions(s, 1e-12 * H, 5, 1e-2) is None   # too small to matter


@pytest.mark.parametrize("cond", [1e2, 1e8])
def test_update_directions_leave_only_a_small_psd_remainder(cond):
    # a full-rank Hessian: what W leaves is PSD and below UPDATE_RTOL lam along every
    # coordinate (the stopping rule), or UPDATE_RANK columns were taken
    rng = np.random.default_rng(int(np.log10(cond)))
    d, k, T, lam = 30, 2, 7, 1e-3
    Q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    H = (Q * np.geomspace(1.0, 1.0 / cond, d)) @ Q.T
    H = 0.5 * (H + H.T)
    s = rng.standard_normal(k)
    W = solvers.update_directions(s, H, T, lam)
    rest = np.kron(np.outer(s, s), H) - W @ W.T
    assert np.linalg.eigvalsh(rest).min() >= -1e-12
    if W.shape[1] < solvers.UPDATE_RANK:
        assert np.diag(rest).max() / T <= solvers.UPDATE_RTOL * lam * (1 + 1e-9)


@pytest.mark.parametrize("single", [False, True])
def test_an_extended_factor_preconditions_with_the_updated_system(single):
    # A1 = A0 + W W^T at the factor's T: the extended factor is exactly M1's inverse
    # (Woodbury), so PCG needs one iteration; the bordered U is the Cholesky factor
    # of I + Z^T Z, Z = R^{-T} W / sqrt(T)
    rng = np.random.default_rng(11)
    n, T, lam = 48, 6, 1e-2
    A0, b, c = _random_system(rng, n, T, lam)
    factor = Factor(solvers.single_precision(c) if single else solvers.frozen_factor(c), T0=T)
    W1, W2 = rng.standard_normal((n, 3)), rng.standard_normal((n, 2))
    ext = solvers.extend_factor(solvers.extend_factor(factor, W1), W2)
    assert ext.rank == 5 and solvers.extend_factor(factor, None) is factor
    R = np.triu(np.asarray(ext.c, dtype=np.float64))
    W = np.hstack([W1, W2])
    tol = 1e-5 if single else 1e-12
    assert np.allclose(R.T @ ext.Z * np.sqrt(T), W, rtol=0, atol=tol * np.abs(W).max())
    C = np.eye(5) + ext.Z.T @ ext.Z
    assert np.array_equal(ext.U, np.triu(ext.U))
    assert np.allclose(ext.U.T @ ext.U, C, rtol=0, atol=1e-12 * np.abs(C).max())
    A1 = np.asfortranarray(A0 + W @ W.T)
    x1, _ = cholesky_step(A1, b, T, lam)
    x, its, ok = pcg(A1, b, T, lam, np.zeros(n), ext, max_iter=50)
    assert ok and np.linalg.norm(x - x1) <= L_RTOL * np.linalg.norm(x1)
    _, its_plain, _ = pcg(A1, b, T, lam, np.zeros(n), factor, max_iter=50)
    assert its <= (3 if single else 2) < its_plain
    # no more than max_update_rank columns: past it the factor is left as it is
    big = rng.standard_normal((n, solvers.max_update_rank(n) - 4))
    assert solvers.extend_factor(ext, big) is ext


def test_the_low_rank_terms_are_saved_and_continue_bit_identically(tmp_path):
    stream = _stream(51, 90, 20, 2, revisit=0.2)
    a = ELIRL(4, 0.5, 1e-2, seed=3, solver="iterative")
    for tid, alpha, H in stream[:60]:
        a.observe(tid, alpha, H)
    assert a._factor.rank > 0
    header, arrays = _saved_state(a, tmp_path / "m.npz")
    assert np.array_equal(arrays["factor_lowrank_Z"], a._factor.Z)
    # the "without" state's factor: the same R, the first m directions: stored once
    w = a._without.factor
    assert w.c is a._factor.c and 0 < w.rank < a._factor.rank
    assert header["without"]["factor"] == "own_shared_c"
    assert header["without"]["factor_rank"] == w.rank
    assert not any(key.startswith("without_factor") for key in arrays)
    b = ELIRL.load(tmp_path / "m.npz")
    assert np.array_equal(b._factor.Z, a._factor.Z) and np.array_equal(b._factor.U, a._factor.U)
    assert np.array_equal(b._without.factor.Z, w.Z) and np.array_equal(b._without.factor.U, w.U)
    # a file from before the low-rank terms (no Z), or from the version that kept
    # them unscaled as key_Z, key_G: the factor alone preconditions
    # and whose factor state does not say T0 (taken as the number of tasks)
    renamed = {key.replace("_lowrank_Z", "_Z").replace("_lowrank_U", "_G"): value
               for key, value in arrays.items()}
    header["factor_state"] = header["factor_state"][:3]
    header["without"]["factor_state"] = header["without"]["factor_state"][:3]
    write_checked_npz(tmp_path / "old.npz", header, renamed)
    old = ELIRL.load(tmp_path / "old.npz")
    assert old._factor.rank == 0 and old._factor.T0 == old.n_tasks == a.n_tasks
    assert old._without.factor.T0 == a.n_tasks        # the shared R's
    assert b._factor.T0 == a._factor.T0 < a.n_tasks
    last = stream[59][0]
    rest = [(last, stream[61][1], stream[61][2])] + stream[60:]   # a revisit of the last task
    for tid, alpha, H in rest:
        for m in (a, b, old):
            m.observe(tid, alpha, H)
        assert np.array_equal(a.L, b.L) and a.solver_stats() == b.solver_stats()
    assert _exact_error(old) <= L_RTOL and _exact_error(a) <= L_RTOL


def test_the_low_rank_terms_cut_the_iterations():
    # the same stream with and without them (a solver that ignores the directions)
    stream = _stream(61, 300, 16, 2)
    plain_solver = IterativeSolver()
    plain_solver.uses_updates = False
    with_terms = ELIRL(5, 0.5, 1e-3, seed=3, solver="iterative")
    plain = ELIRL(5, 0.5, 1e-3, seed=3, solver="iterative")
    plain.basis_solver = plain_solver
    for tid, alpha, H in stream:
        with_terms.observe(tid, alpha, H)
        plain.observe(tid, alpha, H)
    a, b = with_terms.solver_stats(), plain.solver_stats()
    refresh = solvers.refresh_cost(80)
    cost_a = a["iterations"] + a["factorisations"] * refresh
    cost_b = b["iterations"] + b["factorisations"] * refresh
    assert cost_a < 0.8 * cost_b
    assert _exact_error(with_terms) <= L_RTOL


def test_extending_appends_in_place_and_never_changes_a_factor_handed_out():
    # successive extensions share one buffer (no copy of Z per update); extending a
    # factor that is not the newest (a revisit continues from the "without" state's)
    # copies it instead, so no Z or U handed out ever changes
    rng = np.random.default_rng(12)
    n, T, lam = 48, 6, 1e-2
    _, _, c = _random_system(rng, n, T, lam)
    factor = Factor(solvers.frozen_factor(c))
    W1, W2, W3 = (rng.standard_normal((n, r)) for r in (3, 2, 4))
    f1 = solvers.extend_factor(factor, W1)
    f2 = solvers.extend_factor(f1, W2)
    assert f2.store is f1.store and np.shares_memory(f1.Z, f2.Z)
    assert not f2.Z.flags.writeable and not f2.U.flags.writeable
    before = [a.copy() for a in (f1.Z, f1.U, f2.Z, f2.U)]
    branch = solvers.extend_factor(f1, W3)
    assert branch.store is not f1.store and branch.rank == 7
    for a, b in zip((f1.Z, f1.U, f2.Z, f2.U), before):
        assert np.array_equal(a, b)
    # the branch holds what extending a store-less copy of f1 gives: Z = R^{-T} W and
    # U the upper Cholesky factor of I + Z^T Z (bordered: f1's U is its leading block)
    plain = solvers.extend_factor(f1._replace(Z=before[0], U=before[1], store=None), W3)
    assert np.array_equal(branch.Z, plain.Z) and np.array_equal(branch.U, plain.U)
    assert np.array_equal(branch.U[:3, :3], f1.U)
    R = np.triu(c)
    Z = np.linalg.solve(R.T, np.hstack([W1, W3]))
    assert np.allclose(branch.Z, Z, rtol=0, atol=1e-12 * np.abs(Z).max())
    U = np.linalg.cholesky(np.eye(7) + Z.T @ Z).T
    assert np.array_equal(branch.U, np.triu(branch.U))
    assert np.allclose(branch.U, U, rtol=0, atol=1e-10 * np.abs(U).max())


def test_the_exact_steps_buffer_never_holds_a_factor_in_use():
    # the iterative solver assembles an exact step's system in a buffer it keeps;
    # a factor kept in double precision (a badly conditioned system) is that array,
    # so the next exact step must not write into it; results equal a fresh solve
    rng = np.random.default_rng(13)
    n, T, lam = 40, 3, 1e-6
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    ill = np.asfortranarray((Q * np.logspace(0, 8, n)) @ Q.T)
    good = np.asfortranarray(ill + 1e7 * np.eye(n))
    b, x0 = rng.standard_normal(n), np.zeros(n)
    solver = IterativeSolver()
    kept = solver.solve(ill, b, T, lam, x0, None)
    assert kept.factor is not None and kept.factor.c.dtype == np.float64
    c_kept = np.array(kept.factor.c)
    assert solver._scratch is None
    for A in (good, good, ill):
        step = solver.solve(A, b, T, lam, x0, None)
        assert np.array_equal(step.vec_L, cholesky_step(A, b, T, lam)[0])
        assert np.array_equal(kept.factor.c, c_kept)
    single = solver.solve(good, b, T, lam, x0, None)
    assert single.factor is not None and single.factor.c.dtype == np.float32
    assert solver._scratch is not None and not np.shares_memory(solver._scratch,
                                                                single.factor.c)
    assert copy.deepcopy(solver)._scratch is None
    exact = make_solver("exact")
    for A in (good, ill, good):
        assert np.array_equal(exact.solve(A, b, T, lam, x0, None).vec_L,
                              cholesky_step(A, b, T, lam)[0])
    assert exact._scratch is not None


def test_the_direction_buffer_grows_by_doubling_and_keeps_every_view():
    # the memory follows m (a full store is copied into one of twice the columns, at
    # most max_update_rank); every Z and U handed out on the way keeps its values
    rng = np.random.default_rng(14)
    n, T, lam = 400, 5, 1e-2
    _, _, c = _random_system(rng, n, T, lam, rank=40)
    factor = Factor(solvers.frozen_factor(c), T0=T)
    cap = solvers.max_update_rank(n)
    seen, capacities = [], []
    while factor.rank + 7 <= cap:
        factor = solvers.extend_factor(factor, rng.standard_normal((n, 7)))
        seen.append((factor.Z, factor.Z.copy(), factor.U, factor.U.copy()))
        capacities.append(factor.store.capacity)
    assert capacities[0] == 32 and capacities[-1] <= cap and factor.rank == 7 * len(seen)
    # 32 columns first; full at 35 (twice: 70); full at 77 (twice, capped: 100)
    assert cap == 100 and sorted(set(capacities)) == [32, 70, 100]
    for Z, Z_then, U, U_then in seen:
        assert np.array_equal(Z, Z_then) and np.array_equal(U, U_then)
    Z = factor.Z
    assert np.allclose(factor.U.T @ factor.U, np.eye(Z.shape[1]) + Z.T @ Z, rtol=0,
                       atol=1e-10 * (1 + np.abs(Z.T @ Z).max()))
    assert solvers.extend_factor(factor, rng.standard_normal((n, 7))) is factor  # past cap
