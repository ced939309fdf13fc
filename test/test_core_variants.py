"""Tests for the ELIRL variants (elirl_ros.core.variants; issue 14)."""

import warnings

import numpy as np
import pytest
import scipy.optimize

from elirl_ros.core import lasso
from elirl_ros.core.base import ConvergenceWarning
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.io import read_checked_npz, write_checked_npz
from elirl_ros.core.maxent import MaxEntIRL, NLLObjective, negative_log_likelihood, soft_policy
from elirl_ros.core.mdp import TabularMDP, sample_demos
from elirl_ros.core.variants import (DirectCode, basis_informed_fit, direct_encode,
                                     direct_kkt_violation, revisit_tasks)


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
            cold = direct_encode(_Quadratic(alpha, H), L, mu, kkt_tol=1e-13)
            np.testing.assert_allclose(cold.s, paper, rtol=1e-9, atol=1e-12)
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
    for key in ("encoding", "prior_weight", "map_rounds"):
        del header["params"][key]
    write_checked_npz(tmp_path / "old.npz", header, arrays)
    old = ELIRL.load(tmp_path / "old.npz")
    assert old.encoding == "paper"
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
