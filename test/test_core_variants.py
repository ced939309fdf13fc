"""Tests for the ELIRL variants (elirl_ros.core.variants; issue 14)."""

import warnings

import numpy as np
import pytest
import scipy.optimize

from elirl_ros.core import lasso, variants
from elirl_ros.core.base import ConvergenceWarning
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.io import read_checked_npz, write_checked_npz
from elirl_ros.core.maxent import MaxEntIRL, NLLObjective, negative_log_likelihood, soft_policy
from elirl_ros.core.mdp import TabularMDP, sample_demos
from elirl_ros.core.variants import (DirectCode, basis_informed_fit, direct_encode,
                                     direct_kkt_violation, revisit_tasks, row_group_kkt_violation,
                                     row_sparse_basis, shared_support, support_refit)


def _random_task(seed, S=9, A=3, d=4, n_demos=2, length=6):
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.5)
    P[np.arange(S), :, rng.integers(0, S, size=S)] += 0.05
    P /= P.sum(axis=-1, keepdims=True)
    F = np.c_[rng.random((S, d - 1)) < 0.5, np.ones(S)].astype(float)
    mdp = TabularMDP(P, F, discount=0.9)
    theta = np.r_[rng.normal(size=d - 1) * 2, 0.0]
    demos = sample_demos(mdp, soft_policy(mdp, theta), n_demos, length, rng)
    return mdp, demos, rng


def _fd(f, x, eps=1e-6):
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)])


class _Quadratic:
    """``f(theta) = (theta - alpha)^T H (theta - alpha) + c``: a quadratic NLL at ELIRL's scale."""

    def __init__(self, alpha, H, c=3.0):
        self.alpha, self.H, self.c = alpha, H, c

    def __call__(self, theta):
        r = theta - self.alpha
        return float(r @ self.H @ r + self.c), 2.0 * self.H @ r

    def hessian(self, theta):
        return 2.0 * self.H


# ------------------------------------------------------------ the objective
def test_nll_objective_is_two_over_n_nll_with_exact_derivatives():
    mdp, demos, rng = _random_task(1, n_demos=3)
    f = NLLObjective(mdp, demos)
    theta = rng.normal(size=4)
    value, grad = f(theta)
    nll, nll_grad = negative_log_likelihood(mdp, demos, theta)
    assert value == pytest.approx(2 / 3 * nll, rel=1e-12)
    np.testing.assert_allclose(grad, 2 / 3 * nll_grad, rtol=1e-10)
    np.testing.assert_allclose(grad, _fd(lambda t: f(t)[0], theta), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(f.hessian(theta), _fd(lambda t: f(t)[1], theta),
                               rtol=1e-5, atol=1e-7)
    assert MaxEntIRL().encoding_objective(mdp, demos).scale == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="scale must be a positive float"):
        NLLObjective(mdp, demos, scale=-1.0)


# ---------------------------------------------------------- direct encoding
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mu", [1e-3, 0.1, 1.0])
def test_direct_encoding_satisfies_subgradient_kkt(seed, mu):
    mdp, demos, rng = _random_task(10 + seed)
    L = rng.normal(size=(4, 3))
    f = NLLObjective(mdp, demos)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        out = direct_encode(f, L, mu)
    assert isinstance(out, DirectCode) and out.converged
    _, grad = f(L @ out.s)
    assert direct_kkt_violation(out.s, L.T @ grad, mu) < 1e-6
    assert out.kkt < 1e-6
    # no better point nearby (a local minimum of the composite objective)
    F = out.objective
    for _ in range(20):
        s = out.s + 1e-4 * rng.normal(size=3)
        assert f(L @ s)[0] + mu * np.abs(s).sum() >= F - 1e-12


def test_direct_encoding_of_a_quadratic_nll_equals_elirls_encoder():
    rng = np.random.default_rng(3)
    d, k = 6, 4
    for rank in (6, 3):
        B = rng.normal(size=(d, rank))
        H = B @ B.T / rank
        alpha, L = rng.normal(size=d), rng.normal(size=(d, k))
        for mu in (1e-3, 0.3, 3.0):
            paper = lasso.encode(alpha, H, L, mu)
            f = _Quadratic(alpha, H)
            cold = direct_encode(f, L, mu)
            # Both minimise one convex objective: the proximal Newton code meets its
            # (default) KKT tolerance and has the paper's objective value; the codes
            # agree as well as that tolerance implies (2.6e-9 apart was seen; a
            # tolerance of 1e-10 is not reached at mu=3: the line search stalls at
            # round-off, KKT 1.3e-8, which is why it is not asked for here).
            assert cold.converged, cold
            value = f(L @ paper)[0] + mu * np.abs(paper).sum()
            assert cold.objective == pytest.approx(value, rel=1e-13, abs=1e-13)
            assert direct_kkt_violation(paper, L.T @ f(L @ paper)[1], mu) < 1e-12
            np.testing.assert_allclose(cold.s, paper, rtol=1e-6, atol=1e-9)
            warm = direct_encode(_Quadratic(alpha, H), L, mu, s0=paper)
            np.testing.assert_array_equal(warm.s, paper)        # already optimal: exact
            assert warm.iterations == 0


def test_direct_elirl_with_quadratic_objectives_equals_the_paper():
    rng = np.random.default_rng(4)
    d, k = 5, 2
    tasks = []
    for _ in range(6):
        B = rng.normal(size=(d, d))
        tasks.append((rng.normal(size=d), B @ B.T / d))
    paper = ELIRL(k, 0.1, 0.05, seed=1)
    direct = ELIRL(k, 0.1, 0.05, seed=1, encoding="direct")
    for t, (alpha, H) in enumerate(tasks):
        paper.observe(t, alpha, H)
        direct.observe(t, alpha, H, objective=_Quadratic(alpha, H))
    for attr in ("A", "b", "L"):
        np.testing.assert_array_equal(getattr(direct, attr), getattr(paper, attr))
    codes = direct.reencode_all({t: _Quadratic(a, H) for t, (a, H) in enumerate(tasks)})
    ref = paper.reencode_all()
    for t in ref:
        np.testing.assert_array_equal(codes[t], ref[t])


def test_direct_encoding_errors():
    f = _Quadratic(np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="L must be a finite"):
        direct_encode(f, np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="mu must be a finite number >= 0"):
        direct_encode(f, np.eye(3), -1.0)
    with pytest.raises(ValueError, match=r"s0 must be a finite array of shape \(3,\)"):
        direct_encode(f, np.eye(3), 0.1, s0=np.zeros(2))
    with pytest.warns(ConvergenceWarning, match="direct encoding stopped after 0"):
        out = direct_encode(_Quadratic(np.ones(3), np.eye(3)), np.eye(3), 0.1, max_iter=0)
    assert not out.converged
    m = ELIRL(1, 0.1, 0.1, encoding="direct")
    m.observe("a", np.ones(3), np.eye(3))                       # one-hot: no objective needed
    with pytest.raises(ValueError, match="encoding='direct' needs the task's objective"):
        m.observe("b", np.ones(3), np.eye(3))
    with pytest.raises(ValueError, match="needs objectives for every task; missing"):
        m.reencode_all()
    with pytest.raises(ValueError, match="encoding must be one of"):
        ELIRL(2, 0.1, 0.1, encoding="taylor")
    with pytest.raises(ValueError, match="prior_weight must be a finite number >= 0"):
        ELIRL(2, 0.1, 0.1, encoding="map", prior_weight=-1)
    with pytest.raises(ValueError, match="map_rounds must be an integer >= 1"):
        ELIRL(2, 0.1, 0.1, encoding="map", map_rounds=0)


# ------------------------------------------------------------- the MAP fit
def test_map_fit_gradient_equals_finite_differences(monkeypatch):
    mdp, demos, rng = _random_task(5)
    m, w, l2 = rng.normal(size=4), 0.7, 1e-2
    captured = {}
    real = scipy.optimize.minimize

    def spy(fun, x0, **kwargs):
        captured["fun"] = fun
        return real(fun, x0, **kwargs)

    monkeypatch.setattr(scipy.optimize, "minimize", spy)
    fit = MaxEntIRL(l2=l2).fit(mdp, demos, prior_mean=m, prior_weight=w)

    def J(theta):
        return (negative_log_likelihood(mdp, demos, theta)[0] + 0.5 * l2 * theta @ theta
                + 0.5 * w * (theta - m) @ (theta - m))

    for theta in (rng.normal(size=4), fit.alpha):
        value, grad = captured["fun"](theta)
        assert value == pytest.approx(J(theta), rel=1e-12)
        np.testing.assert_allclose(grad, _fd(J, theta), rtol=1e-5, atol=1e-7)
    assert fit.objective == pytest.approx(J(fit.alpha), rel=1e-12)
    assert fit.grad_norm < 1e-4 and fit.converged
    assert fit.nll == pytest.approx(negative_log_likelihood(mdp, demos, fit.alpha)[0])


def test_map_fit_with_zero_prior_weight_is_the_plain_fit():
    mdp, demos, rng = _random_task(6)
    plain = MaxEntIRL(hessian="covariance").fit(mdp, demos)
    for kwargs in (dict(prior_mean=rng.normal(size=4), prior_weight=0.0),
                   dict(prior_mean=None, prior_weight=2.0)):
        zero = MaxEntIRL(hessian="covariance").fit(mdp, demos, **kwargs)
        np.testing.assert_array_equal(zero.alpha, plain.alpha)
        np.testing.assert_array_equal(zero.hessian, plain.hessian)
        assert zero.objective == plain.objective and zero.nll == plain.nll
    with pytest.raises(ValueError, match="prior_weight must be a finite float >= 0"):
        MaxEntIRL().fit(mdp, demos, prior_mean=np.zeros(4), prior_weight=-1.0)


def test_basis_informed_fit_pulls_alpha_towards_the_basis():
    mdp, demos, rng = _random_task(7, n_demos=1)
    learner = MaxEntIRL(hessian="covariance")
    L = rng.normal(size=(4, 2))
    plain = learner.fit(mdp, demos)
    same, s0 = basis_informed_fit(learner, mdp, demos, L, 0.01, prior_weight=0.0)
    np.testing.assert_array_equal(same.alpha, plain.alpha)
    fit, s = basis_informed_fit(learner, mdp, demos, L, 0.01, prior_weight=5.0, rounds=3)
    assert np.linalg.norm(fit.alpha - L @ s) < np.linalg.norm(plain.alpha - L @ s0)
    np.testing.assert_array_equal(s, lasso.encode(fit.alpha, fit.hessian, L, 0.01))
    with pytest.raises(ValueError, match="rounds must be an integer >= 1"):
        basis_informed_fit(learner, mdp, demos, L, 0.01, prior_weight=1.0, rounds=0)


# ------------------------------------------- every mode: determinism, save/load
def _run_mode(encoding, tasks, n=None):
    model = ELIRL(2, 0.05, 0.1, seed=3, encoding=encoding, prior_weight=2.0)
    learner = MaxEntIRL(hessian="covariance")
    for t, (mdp, demos) in enumerate(tasks[:n]):
        model.observe_task(t, learner, mdp, demos)
    return model, learner


def _same(a, b):
    for attr in ("A", "b", "L", "L0"):
        np.testing.assert_array_equal(getattr(a, attr), getattr(b, attr))
    assert a.task_ids == b.task_ids
    for t in a.task_ids:
        np.testing.assert_array_equal(a.code(t), b.code(t))
        np.testing.assert_array_equal(a.task(t).alpha, b.task(t).alpha)


@pytest.mark.parametrize("encoding", ["paper", "direct", "map"])
def test_every_mode_is_deterministic_and_round_trips(encoding, tmp_path):
    tasks = [_random_task(20 + i, n_demos=1)[:2] for i in range(5)]
    a, learner = _run_mode(encoding, tasks)
    b, _ = _run_mode(encoding, tasks)
    _same(a, b)
    # save after 3 tasks, load, continue: identical to never saving
    c, _ = _run_mode(encoding, tasks, n=3)
    c.save(tmp_path / "m.npz")
    d = ELIRL.load(tmp_path / "m.npz")
    assert (d.encoding, d.prior_weight, d.map_rounds) == (encoding, 2.0, 2)
    for t in (3, 4):
        d.observe_task(t, learner, *tasks[t])
    _same(a, d)
    if encoding != "paper":
        paper, _ = _run_mode("paper", tasks)
        assert not np.array_equal(paper.L, a.L)       # the mode changes the result
    objectives = {t: learner.encoding_objective(*tasks[t]) for t in range(5)}
    np.testing.assert_array_equal(a.reencode_all(objectives)[4], d.reencode_all(objectives)[4])


def test_files_without_the_encoding_keys_load_as_paper(tmp_path):
    m = ELIRL(2, 0.1, 0.1)
    m.observe("a", np.ones(3), np.eye(3))
    m.save(tmp_path / "new.npz")
    header, arrays = read_checked_npz(tmp_path / "new.npz",
                                      expected_format="elirl_ros.core.elirl.ELIRL",
                                      supported_versions={1, 2})
    for key in ("encoding", "prior_weight", "map_rounds", "rho"):
        del header["params"][key]
    write_checked_npz(tmp_path / "old.npz", header, arrays)
    old = ELIRL.load(tmp_path / "old.npz")
    assert old.encoding == "paper" and old.rho == 0.0
    np.testing.assert_array_equal(old.L, m.L)


# ------------------------------------- revisiting every task with the final basis
def _revisit_setup(encoding, seed=0, n=6):
    tasks = [_random_task(40 + 7 * seed + i, n_demos=2)[:2] for i in range(n)]
    learner = MaxEntIRL(hessian="covariance")
    fits = [learner.fit(*t) for t in tasks]
    model = ELIRL(2, 0.05, 0.1, seed=3, encoding=encoding, prior_weight=2.0)
    for t, (mdp, demos) in enumerate(tasks):
        model.observe_task(t, learner, mdp, demos, start=fits[t])
    data = {t: (tasks[t][0], tasks[t][1], fits[t]) for t in range(n)}
    return model, learner, data


def _batch_objective(m):
    """Spec 1's multi-task objective at the stored (alpha, H, s_basis) and L."""
    L, total = m.L, 0.0
    for t in m.task_ids:
        r = m.task(t)
        e = r.alpha - L @ r.s_basis
        total += float(e @ r.hessian @ e) + m.mu * float(np.sum(np.abs(r.s_basis)))
    return total / m.n_tasks + m.lam * float(np.sum(L ** 2))


def test_revisit_zero_rounds_changes_nothing():
    model, learner, data = _revisit_setup("map")
    L, A = np.array(model.L), np.array(model.A)
    codes = revisit_tasks(model, learner, data, 0)
    np.testing.assert_array_equal(model.L, L)
    np.testing.assert_array_equal(model.A, A)
    assert list(codes) == list(model.task_ids)


def test_revisit_in_the_paper_mode_is_the_spec_revisit_of_every_task():
    a, learner, data = _revisit_setup("paper")
    b, _, _ = _revisit_setup("paper")
    revisit_tasks(a, learner, data, 2)
    for _ in range(2):
        for t in b.task_ids:
            fit = data[t][2]
            b.observe(t, fit.alpha, fit.hessian)
    _same(a, b)


@pytest.mark.parametrize("seed", range(3))
def test_revisit_rounds_lower_the_batch_objective_and_keep_L_optimal(seed):
    model, learner, data = _revisit_setup("paper", seed=seed)
    values = [_batch_objective(model)]
    for _ in range(3):
        revisit_tasks(model, learner, data, 1)
        values.append(_batch_objective(model))
        # L is the exact minimiser given the codes: (A/T + lam I) vec L = b/T
        T, d, k = model.n_tasks, model.d, model.k
        M = model.A / T + model.lam * np.eye(d * k)
        resid = M @ model.L.reshape(-1, order="F") - model.b / T
        assert np.max(np.abs(resid)) <= 1e-10 * max(1.0, np.max(np.abs(model.b / T)))
    assert all(b <= a + 1e-12 for a, b in zip(values, values[1:])), values
    assert values[-1] < values[0]


def test_revisit_in_the_map_mode_is_deterministic_and_round_trips(tmp_path):
    a, learner, data = _revisit_setup("map")
    b, _, _ = _revisit_setup("map")
    c, _, _ = _revisit_setup("map")
    revisit_tasks(a, learner, data, 2)
    revisit_tasks(b, learner, data, 2)
    _same(a, b)
    revisit_tasks(c, learner, data, 1)
    c.save(tmp_path / "m.npz")
    d = ELIRL.load(tmp_path / "m.npz")
    revisit_tasks(d, learner, data, 1)
    _same(a, d)
    # the MAP refits moved every task's alpha off its plain fit
    e, _, _ = _revisit_setup("map")
    assert any(not np.array_equal(e.task(t).alpha, a.task(t).alpha) for t in a.task_ids)


def test_revisit_errors():
    model, learner, data = _revisit_setup("paper", n=3)
    with pytest.raises(ValueError, match=r"rounds must be an integer >= 0; got rounds=-1"):
        revisit_tasks(model, learner, data, -1)
    L = np.array(model.L)
    with pytest.raises(ValueError, match=r"missing \[2\]"):
        revisit_tasks(model, learner, {t: data[t] for t in (0, 1)}, 1)
    np.testing.assert_array_equal(model.L, L)                 # checked before any change


# ------------------------------------------------- a row-sparse basis (group lasso)
def _spd_problem(seed, d=7, k=3):
    rng = np.random.default_rng(seed)
    n = d * k
    B = rng.normal(size=(n, n))
    return B @ B.T / n + 0.05 * np.eye(n), rng.normal(size=n), d, k


def _group_objective(M, c, rho, L):
    v = np.ravel(L, order="F")
    return float(v @ M @ v - 2 * c @ v + rho * np.sum(np.linalg.norm(L, axis=1)))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("rho", [0.1, 0.5, 2.0])
def test_row_sparse_basis_satisfies_the_group_lasso_kkt_conditions(seed, rho):
    M, c, d, k = _spd_problem(seed)
    res = row_sparse_basis(M, c, rho, d, k, kkt_tol=1e-9)
    G = (2 * (M @ np.ravel(res.L, order="F") - c)).reshape((d, k), order="F")
    assert res.converged and row_group_kkt_violation(res.L, G, rho) <= 1e-6
    assert res.objective == pytest.approx(_group_objective(M, c, rho, res.L), rel=1e-12)
    # a minimiser: no perturbation (of all rows, or with a row left alone) does better,
    # nor does zeroing a row
    rng = np.random.default_rng(seed)
    for _ in range(50):
        P = rng.normal(size=(d, k)) * 1e-3
        if rng.random() < 0.5:
            P[rng.integers(d)] = 0.0
        assert _group_objective(M, c, rho, res.L + P) >= res.objective - 1e-12
    for i in range(d):
        Z = res.L.copy()
        Z[i] = 0.0
        assert _group_objective(M, c, rho, Z) >= res.objective - 1e-12


def test_row_sparse_basis_edge_cases():
    M, c, d, k = _spd_problem(9)
    plain = row_sparse_basis(M, c, 0.0, d, k)
    np.testing.assert_allclose(np.ravel(plain.L, order="F"), np.linalg.solve(M, c), atol=1e-12)
    # L = 0 is optimal exactly when every row of the gradient at 0, -2c, is within rho
    rho0 = float(np.max(np.linalg.norm((2 * c).reshape((d, k), order="F"), axis=1)))
    assert not np.any(row_sparse_basis(M, c, rho0 * 1.0001, d, k).L)
    assert np.any(row_sparse_basis(M, c, rho0 * 0.9, d, k).L)
    # rows drop out as rho grows
    nz = [int(np.sum(np.linalg.norm(row_sparse_basis(M, c, r, d, k).L, axis=1) > 0))
          for r in np.linspace(0, rho0 * 1.0001, 8)]
    assert nz[0] == d and nz[-1] == 0 and any(0 < n < d for n in nz), nz
    # the start does not change the answer
    a = row_sparse_basis(M, c, 0.5, d, k, kkt_tol=1e-10)
    b = row_sparse_basis(M, c, 0.5, d, k, kkt_tol=1e-10, start=np.zeros((d, k)))
    np.testing.assert_allclose(a.L, b.L, atol=1e-7)
    # one FISTA step, then the active-set Newton finish: the same minimiser
    c1 = row_sparse_basis(M, c, 0.5, d, k, kkt_tol=1e-10, max_iter=1)
    assert c1.converged and c1.iterations == 1
    np.testing.assert_allclose(c1.L, a.L, atol=1e-7)
    for rho, tol in ((-1.0, 1e-7), (float("nan"), 1e-7), (0.5, 0.0)):
        with pytest.raises(ValueError):
            row_sparse_basis(M, c, rho, d, k, kkt_tol=tol)
    with pytest.raises(ValueError, match="must be"):
        row_sparse_basis(M[:-1, :-1], c, 0.5, d, k)


def _ill_conditioned_problem(seed, d=12, k=3, cond=1e7):
    """Return a random rotation of a spectrum spanning ``cond`` (FISTA: rate ~ 1 - 1/cond)."""
    rng = np.random.default_rng(seed)
    n = d * k
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    ev = np.logspace(0, np.log10(cond), n)
    M = (Q * ev) @ Q.T
    M = (M + M.T) / 2
    c = rng.normal(size=n) * np.sqrt(ev.mean())
    rho0 = float(np.max(np.linalg.norm((2 * c).reshape((d, k), order="F"), axis=1)))
    return M, c, d, k, 0.8 * rho0


@pytest.mark.parametrize("seed", range(6))
def test_block_minimiser_satisfies_its_kkt_and_beats_brute_force(seed):
    """One row's exact minimiser (the active-set finish's block sweep)."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(3, 3))
    A = B @ B.T + 0.1 * np.eye(3) * 10.0 ** rng.uniform(-2, 2)
    g = rng.normal(size=3) * 3.0
    for rho in (0.0, 0.5 * np.linalg.norm(g), 0.99 * np.linalg.norm(g), 1.01 * np.linalg.norm(g)):
        x = variants._block_minimiser(A, g, rho)

        def F(v):
            return float(v @ A @ v + g @ v + rho * np.linalg.norm(v))
        if np.linalg.norm(g) <= rho:
            assert not np.any(x)
        else:
            assert np.linalg.norm(2 * A @ x + g + rho * x / np.linalg.norm(x)) <= 1e-9 * (
                1 + np.linalg.norm(g))
        best = scipy.optimize.minimize(F, rng.normal(size=3), method="Nelder-Mead",
                                       options=dict(xatol=1e-10, fatol=1e-12, maxiter=20000))
        assert F(x) <= best.fun + 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_row_sparse_basis_finishes_badly_conditioned_steps_by_newton(seed, monkeypatch):
    """
    FISTA alone stops far from the minimiser at condition number 1e7; Newton finishes.

    Seen in the study: about 30 L steps at 8x8 with one demonstration hit FISTA's cap
    with a relative KKT violation of ~1e-3 (and a ConvergenceWarning).
    """
    M, c, d, k, rho = _ill_conditioned_problem(seed)
    with monkeypatch.context() as mp:            # FISTA alone: the old behaviour
        mp.setattr(variants, "_active_set_newton",
                   lambda M, c, rho, d, k, x, tol: (x, float("inf"), 0))
        with pytest.warns(ConvergenceWarning, match="FISTA iterations and 0 Newton"):
            fista = row_sparse_basis(M, c, rho, d, k, max_iter=2000)
    assert not fista.converged
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        res = row_sparse_basis(M, c, rho, d, k, max_iter=2000)
    G = (2 * (M @ np.ravel(res.L, order="F") - c)).reshape((d, k), order="F")
    scale = max(1.0, rho, float(np.max(np.linalg.norm((2 * c).reshape((d, k), order="F"),
                                                      axis=1))))
    assert res.converged and row_group_kkt_violation(res.L, G, rho) <= 1e-6 * scale
    assert res.objective <= fista.objective
    # FISTA hands over when it stalls, not at its cap (there it ran all 2000 iterations)
    assert fista.iterations == 2000 and res.iterations <= 2 * variants.STALL_WINDOW
    assert 0 < int(np.sum(np.linalg.norm(res.L, axis=1) > 0)) < d      # a real support
    for i in range(d):                                                  # no row to drop
        Z = res.L.copy()
        Z[i] = 0.0
        assert _group_objective(M, c, rho, Z) >= res.objective - 1e-9 * abs(res.objective)


def test_row_sparse_basis_resumes_fista_when_the_newton_finish_fails(monkeypatch):
    """A stall's Newton finish that fails: FISTA goes on from its iterate, then Newton again."""
    M, c, d, k, rho = _ill_conditioned_problem(0)
    real = variants._active_set_newton
    calls = []

    def fail_once(M, c, rho, d, k, x, tol):
        calls.append(x.copy())
        if len(calls) == 1:
            return x + 1e-3, float("inf"), 0          # moved, not finished
        return real(M, c, rho, d, k, x, tol)

    monkeypatch.setattr(variants, "_active_set_newton", fail_once)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        res = row_sparse_basis(M, c, rho, d, k, max_iter=2000)
    assert res.converged and len(calls) == 2
    assert variants.STALL_WINDOW < res.iterations < 2000        # a second FISTA round ran
    want = row_sparse_basis(M, c, rho, d, k, max_iter=2000, kkt_tol=1e-10)
    np.testing.assert_allclose(res.L, want.L, atol=1e-4 * np.abs(want.L).max())


def _quadratic_stream(n_tasks=8, d=6, seed=0):
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(d, 2)) * (np.arange(d) < 3)[:, None]      # 3 relevant features
    out = []
    for _ in range(n_tasks):
        B = rng.normal(size=(d, d))
        out.append((W @ rng.normal(size=2) + 0.05 * rng.normal(size=d), B @ B.T / d))
    return out


def _kkt_of_l_step(m, lam, rho):
    """Return the L step's KKT violation relative to the solver's scale (gradient at L = 0)."""
    T, d, k = m.n_tasks, m.d, m.k
    M = np.asarray(m.A) / T + lam * np.eye(d * k)
    G = (2 * (M @ np.ravel(m.L, order="F") - m.b / T)).reshape((d, k), order="F")
    scale = max(1.0, rho, np.linalg.norm((2 * m.b / T).reshape((d, k), order="F"), axis=1).max())
    return row_group_kkt_violation(m.L, G, rho) / scale


def test_elirl_with_rho_keeps_the_row_sparse_l_step_optimal_and_round_trips(tmp_path):
    stream = _quadratic_stream()
    paper = ELIRL(2, 0.05, 0.1, seed=1)
    zero = ELIRL(2, 0.05, 0.1, seed=1, rho=0.0)
    sparse = ELIRL(2, 0.05, 0.1, seed=1, rho=0.3)
    for t, (alpha, H) in enumerate(stream):
        for m in (paper, zero, sparse):
            m.observe(t, alpha, H)
        np.testing.assert_array_equal(zero.L, paper.L)          # rho = 0: the paper's step
        if t >= 1:               # after one task the unused column is re-drawn (step 6)
            assert _kkt_of_l_step(sparse, 0.1, 0.3) <= 1e-6
    assert "rho=0.3" in repr(sparse) and "rho" not in repr(paper)
    rows, rows_paper = np.linalg.norm(sparse.L, axis=1), np.linalg.norm(paper.L, axis=1)
    assert np.sum(rows == 0) >= 2 and np.all(rows_paper > 0), rows   # rows drop out
    share = lambda r: np.sum(r[3:] ** 2) / np.sum(r ** 2)            # noqa: E731
    assert share(rows) < 0.5 * share(rows_paper)        # ... mostly the irrelevant features
    # deterministic, and save after 5 tasks + load + continue = never saving
    again = ELIRL(2, 0.05, 0.1, seed=1, rho=0.3)
    for t, (alpha, H) in enumerate(stream[:5]):
        again.observe(t, alpha, H)
    again.save(tmp_path / "m.npz")
    loaded = ELIRL.load(tmp_path / "m.npz")
    assert loaded.rho == 0.3
    for t, (alpha, H) in list(enumerate(stream))[5:]:
        loaded.observe(t, alpha, H)
    _same(sparse, loaded)
    # revisiting a task keeps the step optimal (the basis without it, then with it)
    loaded.observe(2, *stream[2])
    assert _kkt_of_l_step(loaded, 0.1, 0.3) <= 1e-6
    for bad in (-0.1, float("inf"), True, "x"):
        with pytest.raises(ValueError, match="rho"):
            ELIRL(2, 0.05, 0.1, rho=bad)


# ------------------------------------------------ a shared support, refits inside it

def test_shared_support_is_the_top_rows_by_norm_non_zero_only_ascending():
    L = np.array([[0.0, 0.0], [3.0, 4.0], [0.1, 0.0], [1.0, 0.0], [0.0, -5.0], [0.0, 0.0]])
    assert shared_support(L, 1).tolist() == [1]          # norm 5, tie with row 4: lower index
    assert shared_support(L, 2).tolist() == [1, 4]
    assert shared_support(L, 3).tolist() == [1, 3, 4]
    assert shared_support(L, 10).tolist() == [1, 2, 3, 4]     # zero rows never selected
    assert shared_support(np.zeros((4, 2)), 3).tolist() == []
    # brute force on random bases: the chosen rows hold the largest possible norm sum
    rng = np.random.default_rng(3)
    for _ in range(20):
        L = rng.normal(size=(7, 2)) * (rng.random((7, 1)) < 0.7)
        r = int(rng.integers(1, 8))
        rows = shared_support(L, r)
        norms = np.linalg.norm(L, axis=1)
        assert rows.size == min(r, np.count_nonzero(norms))
        assert np.isclose(norms[rows].sum(), np.sort(norms)[::-1][:rows.size].sum())
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="size"):
            shared_support(L, bad)
    with pytest.raises(ValueError, match="L must be"):
        shared_support(np.array([1.0, np.nan]), 1)


def test_support_refit_on_every_feature_is_the_plain_fit_and_zero_outside_its_rows():
    mdp, demos, _ = _random_task(4, d=5, n_demos=3)
    learner = MaxEntIRL(l2=1e-2, tol=1e-9)
    theta, fit = support_refit(learner, mdp, demos, np.arange(5))
    np.testing.assert_allclose(theta, learner.fit(mdp, demos).alpha, rtol=1e-10, atol=1e-12)
    theta, fit = support_refit(learner, mdp, demos, [0, 3])
    assert theta.shape == (5,) and fit.alpha.shape == (2,)
    assert np.all(theta[[1, 2, 4]] == 0.0)
    # the refit is MaxEnt IRL on those features: its gradient vanishes there
    reduced = mdp.restrict_features([0, 3])
    np.testing.assert_array_equal(reduced.features, mdp.features[:, [0, 3]])
    np.testing.assert_allclose(theta[[0, 3]], learner.fit(reduced, demos).alpha)
    again, _ = support_refit(learner, mdp, demos, [0, 3])
    np.testing.assert_array_equal(again, theta)                 # deterministic
    empty, none = support_refit(learner, mdp, demos, [])
    assert none is None and np.all(empty == 0.0) and empty.shape == (5,)
    with pytest.raises(ValueError, match="restrict_features"):
        support_refit(learner, object(), demos, [0])
    for bad in ([], [0, 0], [5], [-1], [0.5]):
        with pytest.raises(ValueError, match="rows must be"):
            mdp.restrict_features(bad)


@pytest.mark.parametrize("seed, outside_l2, feature_scale", [
    (0, 1.0, 1.0), (1, 0.3, 1.0), (2, 30.0, 1.0),
    (3, 1.0, 1e-3), (4, 1.0, 1e3),            # badly scaled features (ill-conditioned fits)
    (5, 1e4, 1.0)])                            # nearly the hard support
def test_soft_support_refit_is_stationary_for_the_per_feature_prior(
        seed, outside_l2, feature_scale):
    mdp, demos, rng = _random_task(seed, d=6, n_demos=3)
    mdp = mdp.scale_features(np.r_[1.0, feature_scale, 1.0, 1.0, 1.0, 1.0])
    learner = MaxEntIRL(l2=1e-2, tol=1e-11, max_iter=5000)
    rows = np.sort(rng.choice(6, size=3, replace=False))
    theta = variants.soft_support_refit(learner, mdp, demos, rows, outside_l2)
    assert theta.shape == (6,)
    # the gradient of NLL(theta) + sum_j w_j theta_j^2 / 2 vanishes (MAP's KKT condition)
    w = np.full(6, outside_l2)
    w[rows] = 1e-2
    # in the coordinates the learner works in, beta = theta / scale (its own stopping
    # rule: a small gradient there)
    scale = np.sqrt(1e-2 / w)
    value, grad = negative_log_likelihood(mdp, demos, theta)[:2]
    stationarity = np.abs(scale * (grad + w * theta)).max()
    if feature_scale == 1.0:
        assert stationarity <= 1e-6 * max(1.0, value), (stationarity, value)

    def J(th):
        v, g = negative_log_likelihood(mdp, demos, th)[:2]
        return v + 0.5 * float(w @ th ** 2), g + w * th

    # the MAP objective, minimised independently (BFGS on theta itself, from zero):
    # no lower value than the soft refit's
    best = scipy.optimize.minimize(J, np.zeros(6), jac=True, method="BFGS",
                                   options=dict(gtol=1e-10, maxiter=10000))
    assert J(theta)[0] <= best.fun + 1e-9 * max(1.0, abs(best.fun)), (J(theta)[0], best.fun)


def test_soft_support_refit_limits_and_refusals():
    mdp, demos, _ = _random_task(7, d=5, n_demos=3)
    learner = MaxEntIRL(l2=1e-2, tol=1e-10, max_iter=5000)
    # outside_l2 = l2: the plain fit on every feature
    np.testing.assert_allclose(variants.soft_support_refit(learner, mdp, demos, [0, 3], 1e-2),
                               learner.fit(mdp, demos).alpha, rtol=1e-6, atol=1e-8)
    # a very strong prior outside: the hard support's refit
    hard, _ = support_refit(learner, mdp, demos, [0, 3])
    soft = variants.soft_support_refit(learner, mdp, demos, [0, 3], 1e8)
    np.testing.assert_allclose(soft, hard, atol=1e-4)
    assert np.abs(soft[[1, 2, 4]]).max() < 1e-4
    for bad in (0.0, -1.0, np.inf, True):
        with pytest.raises(ValueError, match="outside_l2"):
            variants.soft_support_refit(learner, mdp, demos, [0], bad)
    with pytest.raises(ValueError, match="l2 > 0"):
        variants.soft_support_refit(MaxEntIRL(l2=0.0), mdp, demos, [0], 1.0)
    with pytest.raises(ValueError, match="scale_features"):
        variants.soft_support_refit(learner, object(), demos, [0], 1.0)
    for bad in (np.ones(4), np.r_[np.ones(4), 0.0], np.r_[np.ones(4), np.nan]):
        with pytest.raises(ValueError, match="scale must be"):
            mdp.scale_features(bad)
    scaled = mdp.scale_features(np.arange(1.0, 6.0))
    np.testing.assert_array_equal(scaled.features, mdp.features * np.arange(1.0, 6.0))
    assert not scaled.features.flags.writeable


# --------------------------------------------------------------------------
# the evidence support

def _hessians(rng, T, d, kind):
    """T symmetric PSD (d, d) Hessians: well-conditioned, ill-conditioned or rank-deficient."""
    out = []
    for _ in range(T):
        Q, _ = np.linalg.qr(rng.normal(size=(d, d)))
        if kind == "friendly":
            ev = rng.uniform(0.5, 2.0, size=d)
        elif kind == "ill":
            ev = 10.0 ** rng.uniform(-9, 4, size=d)        # condition numbers ~ 1e13
        else:                                               # rank-deficient
            ev = np.r_[rng.uniform(0.1, 10.0, size=d // 2), np.zeros(d - d // 2)]
        out.append((Q * ev) @ Q.T)
    return np.stack(out)


@pytest.mark.parametrize("kind", ["friendly", "ill", "rank-deficient"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_evidence_scores_are_the_summed_wald_statistics(kind, seed):
    """z_j = sum_t alpha_tj^2 / [(H_t + l2 I)^{-1}]_jj, against an explicit inverse."""
    rng = np.random.default_rng(seed)
    T, d, l2 = 6, 7, 10.0 ** rng.uniform(-3, 0)
    alphas = rng.normal(size=(T, d)) * 10.0 ** rng.uniform(-2, 2, size=d)
    H = _hessians(rng, T, d, kind)
    z = variants.evidence_scores(alphas, H, l2)
    want = np.zeros(d)
    for a, h in zip(alphas, H):
        cov = np.linalg.inv(h + l2 * np.eye(d))
        want += a ** 2 / np.diag(cov)
    np.testing.assert_allclose(z, want, rtol=1e-8)
    assert np.all(z >= 0)
    # a permutation of the features permutes the scores; the task order does not matter
    perm = rng.permutation(d)
    np.testing.assert_allclose(variants.evidence_scores(alphas[:, perm],
                                                        H[:, perm][:, :, perm], l2),
                               z[perm], rtol=1e-10)
    np.testing.assert_allclose(variants.evidence_scores(alphas[::-1], H[::-1], l2), z,
                               rtol=1e-12)


def test_evidence_scores_count_what_the_demonstrations_pin_down():
    """Same weights: a well-determined feature scores high, a prior-held one near 0."""
    alphas = np.array([[1.0, 1.0, 0.0]])
    H = np.diag([100.0, 0.0, 100.0])[None]
    z = variants.evidence_scores(alphas, H, 1e-2)
    np.testing.assert_allclose(z, [100.01, 0.01, 0.0])
    np.testing.assert_array_equal(variants.evidence_support(z, 2), [0, 1])
    # two exact duplicates (information along their sum only): neither can be told
    # from the other, so neither gets the evidence one of them alone would
    dup = np.array([[1.0, 1.0]])
    Hd = np.full((1, 2, 2), 50.0)
    zd = variants.evidence_scores(dup, Hd, 1e-2)
    np.testing.assert_allclose(zd, 1.0 / np.diag(np.linalg.inv(Hd[0] + 1e-2 * np.eye(2))))
    assert zd[0] < 0.01 * variants.evidence_scores([[1.0]], [[[100.0]]], 1e-2)[0]
    # a slightly indefinite Hessian (rounding) is projected onto the PSD cone first
    Hn = np.diag([100.0, -1e-12, 100.0])[None]
    np.testing.assert_allclose(variants.evidence_scores(alphas, Hn, 1e-2), z, rtol=1e-9)


def test_evidence_support_ranks_and_refuses():
    z = np.array([0.0, 3.0, 1.0, 3.0, 0.5])
    np.testing.assert_array_equal(variants.evidence_support(z, 2), [1, 3])
    np.testing.assert_array_equal(variants.evidence_support(z, 3), [1, 2, 3])
    np.testing.assert_array_equal(variants.evidence_support(z, 10), [1, 2, 3, 4])
    np.testing.assert_array_equal(variants.evidence_support([0.0, 2.0, 2.0], 1), [1])
    np.testing.assert_array_equal(variants.evidence_scores(np.zeros((0, 3)),
                                                           np.zeros((0, 3, 3)), 1.0),
                                  np.zeros(3))
    for bad in (np.ones((2, 2)), [np.nan, 1.0]):
        with pytest.raises(ValueError, match="scores must be"):
            variants.evidence_support(bad, 1)
    with pytest.raises(ValueError, match="size must be"):
        variants.evidence_support(z, 0)
    a, H = np.ones((2, 3)), np.stack([np.eye(3)] * 2)
    with pytest.raises(ValueError, match="shape"):
        variants.evidence_scores(a, H[:, :2], 1.0)
    with pytest.raises(ValueError, match="finite"):
        variants.evidence_scores(np.r_[a[:1], [[np.inf, 0, 0]]], H, 1.0)
    for bad in (0.0, -1.0, np.nan, True):
        with pytest.raises(ValueError, match="l2 must be"):
            variants.evidence_scores(a, H, bad)
