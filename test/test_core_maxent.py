"""
Tests for elirl_ros.core.maxent (spec 3) and elirl_ros.core.base.

Every analytic quantity is checked against an independent computation:
central finite differences (gradients, Hessians), dense fixed-point loops
(soft value iteration, visitation), truncated power series and trajectory
enumeration (covariances), brute-force trajectory enumeration (Appendix A).
"""

import itertools
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from elirl_ros.core import maxent
from elirl_ros.core.base import (BaseLearner, ConvergenceWarning, FitError, TaskFit,
                                 project_psd)
from elirl_ros.core.maxent import (MaxEntIRL, discounted_occupancy, hessian_at,
                                   negative_log_likelihood, sampled_horizon, soft_policy,
                                   soft_value_iteration, state_visitation, visitation)
from elirl_ros.core.mdp import TabularMDP, sample_demos

TIGHT = 1e-12


def random_P(rng, S, A, density=0.5):
    P = rng.random((S, A, S)) * (rng.random((S, A, S)) < density)
    P[np.arange(S), :, rng.integers(0, S, size=S)] += 0.05
    return P / P.sum(axis=-1, keepdims=True)


def make_task(seed, *, S=9, A=3, d=4, discount=None, horizon=None, sparse=False,
              n_demos=6, length=5):
    rng = np.random.default_rng(seed)
    P = random_P(rng, S, A)
    F = np.c_[rng.normal(size=(S, d - 1)), np.ones(S)]
    P_in = sp.csr_matrix(P.reshape(S * A, S)) if sparse else P
    mdp = TabularMDP(P_in, F, discount=discount, horizon=horizon)
    theta = rng.normal(size=d)
    if horizon is not None:
        length = min(length, horizon)
    demos = sample_demos(mdp, soft_policy(mdp, theta, tol=TIGHT), n_demos, length, rng)
    return mdp, P, demos, theta, rng


def rel_err(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b))


def fd_grad(f, x, eps=1e-5):
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(x.size)])


# ---------------------------------------------------------------------- #
# soft value iteration
def reference_soft_vi(P, r, gamma, n_iter=3000):
    V = np.zeros(P.shape[0])
    for _ in range(n_iter):
        Q = r[:, None] + gamma * P @ V
        m = Q.max(1)
        V = m + np.log(np.exp(Q - m[:, None]).sum(1))
    Q = r[:, None] + gamma * P @ V
    return V, Q, np.exp(Q - V[:, None])


@pytest.mark.parametrize("sparse", [False, True])
def test_soft_vi_matches_dense_fixed_point(sparse):
    mdp, P, _, theta, _ = make_task(0, discount=0.7, sparse=sparse)
    r = mdp.features @ theta * 3
    V, Q, pi = soft_value_iteration(mdp, r, tol=TIGHT)
    V_ref, Q_ref, pi_ref = reference_soft_vi(P, r, 0.7)
    assert V.shape == (9,) and Q.shape == (9, 3) and pi.shape == (9, 3)
    np.testing.assert_allclose(V, V_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(Q, Q_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(pi.sum(1), 1.0, atol=1e-14)
    np.testing.assert_allclose(pi, pi_ref, atol=1e-11)
    # warm start reaches the same fixed point
    V2, _, _ = soft_value_iteration(mdp, r, tol=TIGHT, V0=V_ref + 1.0)
    np.testing.assert_allclose(V2, V_ref, atol=1e-11)


def test_soft_vi_large_rewards_is_stable():
    mdp, P, _, theta, _ = make_task(1, discount=0.9)
    r = mdp.features @ theta * 500
    V, Q, pi = soft_value_iteration(mdp, r)
    assert np.all(np.isfinite(V)) and np.all(np.isfinite(pi))
    np.testing.assert_allclose(pi.sum(1), 1.0, atol=1e-12)
    Q2 = r[:, None] + 0.9 * P @ V
    m = Q2.max(1)
    np.testing.assert_allclose(m + np.log(np.exp(Q2 - m[:, None]).sum(1)), V,
                               rtol=1e-12, atol=1e-9)


def test_finite_horizon_soft_vi_matches_recursion():
    mdp, P, _, theta, _ = make_task(2, horizon=5)
    r = mdp.features @ theta
    V, Q, pi = soft_value_iteration(mdp, r)
    assert V.shape == (5, 9) and Q.shape == (5, 9, 3) and pi.shape == (5, 9, 3)
    V_next = np.zeros(9)
    for t in range(4, -1, -1):
        Q_t = r[:, None] + P @ V_next
        V_t = np.log(np.exp(Q_t).sum(1))
        np.testing.assert_allclose(Q[t], Q_t, atol=1e-12)
        np.testing.assert_allclose(V[t], V_t, atol=1e-12)
        V_next = V_t
    np.testing.assert_allclose(pi[4], 1 / 3)       # last step: Q = r for all a
    np.testing.assert_allclose(soft_policy(mdp, theta), pi)


# ---------------------------------------------------------------------- #
# NLL and its gradient
@pytest.mark.parametrize("kind", ["discounted-dense", "discounted-sparse", "finite-dense",
                                  "finite-sparse"])
def test_nll_gradient_matches_finite_differences(kind):
    timing, storage = kind.split("-")
    kw = dict(discount=0.8) if timing == "discounted" else dict(horizon=6)
    for seed in (3, 4):
        mdp, P, demos, _, rng = make_task(seed, sparse=storage == "sparse", **kw)
        theta = rng.normal(size=mdp.n_features) * 2   # a random reward, not the true one
        value, grad = negative_log_likelihood(mdp, demos, theta, vi_tol=TIGHT)
        fd = fd_grad(lambda th: negative_log_likelihood(mdp, demos, th, vi_tol=TIGHT)[0], theta)
        assert grad.shape == (mdp.n_features,)
        assert rel_err(grad, fd) < 1e-5


@pytest.mark.parametrize("kw", [dict(discount=0.8), dict(horizon=6)])
def test_nll_value_is_minus_sum_log_pi(kw):
    mdp, P, demos, theta, _ = make_task(5, **kw)
    pi = soft_policy(mdp, theta, tol=TIGHT)
    expected = 0.0
    for s, a in demos:
        for t in range(s.size):
            p = pi[t] if mdp.is_finite_horizon else pi
            expected -= np.log(p[s[t], a[t]])
    value, _ = negative_log_likelihood(mdp, demos, theta, vi_tol=TIGHT)
    assert value == pytest.approx(expected, rel=1e-11)


def test_state_visitation_discounted_solves_its_equation():
    mdp, P, demos, theta, _ = make_task(6, discount=0.8)
    pi = soft_policy(mdp, theta, tol=TIGHT)
    D = state_visitation(mdp, pi, demos)
    D0 = np.zeros(9)
    for s, a in demos:
        for t in range(s.size):
            D0[s[t]] += 1
            D0 -= 0.8 * P[s[t], a[t]]
    P_pi = np.einsum("sa,sat->st", pi, P)
    np.testing.assert_allclose(D, D0 + 0.8 * P_pi.T @ D, atol=1e-12)
    mu_E = sum(mdp.features[s].sum(0) for s, _ in demos)
    _, grad = negative_log_likelihood(mdp, demos, theta, vi_tol=TIGHT)
    np.testing.assert_allclose(grad, mdp.features.T @ D - mu_E, atol=1e-10)


def reference_visitation(P, pi, start):
    H = pi.shape[0]
    D = np.zeros((H, P.shape[0]))
    D[0] = start
    for t in range(H - 1):
        for s in range(P.shape[0]):
            for a in range(P.shape[1]):
                D[t + 1] += D[t, s] * pi[t, s, a] * P[s, a]
    return D


def test_visitation_matches_imitation_style_loop_and_nll_sources():
    """
    Check the visitation against the ``imitation``-style forward loop.

    That is imitation's mce_occupancy_measures recursion; on deterministic dynamics
    with full-length demos the NLL's exact sources reduce to it (times n).
    """
    rng = np.random.default_rng(7)
    S, A, H = 5, 3, 4
    nxt = rng.integers(0, S, size=(S, A))
    P = np.zeros((S, A, S))
    P[np.arange(S)[:, None], np.arange(A)[None, :], nxt] = 1.0
    mdp = TabularMDP(P, rng.normal(size=(S, 3)), horizon=H)
    theta = rng.normal(size=3)
    pi = soft_policy(mdp, theta)
    start = rng.random(S)
    start /= start.sum()
    D = visitation(mdp, pi, start)
    np.testing.assert_allclose(D, reference_visitation(P, pi, start), atol=1e-14)
    np.testing.assert_allclose(D.sum(1), 1.0, atol=1e-14)
    np.testing.assert_allclose(visitation(mdp, pi)[0], 1 / S)
    demos = sample_demos(mdp, pi, 7, H, rng)
    empirical = np.bincount([s[0] for s, _ in demos], minlength=S) / 7
    np.testing.assert_allclose(state_visitation(mdp, pi, demos),
                               7 * visitation(mdp, pi, empirical), atol=1e-12)


def test_discounted_occupancy():
    mdp, P, _, theta, _ = make_task(8, discount=0.9)
    pi = soft_policy(mdp, theta, tol=TIGHT)
    D = discounted_occupancy(mdp, pi)
    P_pi = np.einsum("sa,sat->st", pi, P)
    np.testing.assert_allclose(D, 1 / 9 + 0.9 * P_pi.T @ D, atol=1e-12)
    assert D.sum() == pytest.approx(10.0, rel=1e-12)
    start = np.eye(9)[3]
    np.testing.assert_allclose(discounted_occupancy(mdp, pi, start),
                               np.linalg.solve(np.eye(9) - 0.9 * P_pi.T, start), atol=1e-12)


# ---------------------------------------------------------------------- #
# exact Hessian
@pytest.mark.parametrize("kw, sparse", [(dict(discount=0.8), False), (dict(discount=0.9), True),
                                        (dict(horizon=6), False), (dict(horizon=4), True)])
def test_exact_hessian_matches_fd_of_gradient(kw, sparse):
    for seed in (9, 10):
        mdp, P, demos, _, rng = make_task(seed, sparse=sparse, **kw)
        theta = rng.normal(size=mdp.n_features)
        H = hessian_at(mdp, demos, theta, "exact", vi_tol=TIGHT, project=False)
        fd = fd_grad(lambda th: negative_log_likelihood(mdp, demos, th, vi_tol=TIGHT)[1],
                     theta) / len(demos)
        assert H.shape == (mdp.n_features, mdp.n_features)
        np.testing.assert_array_equal(H, H.T)
        assert rel_err(H, fd) < 1e-4
        Hp = hessian_at(mdp, demos, theta, "exact", vi_tol=TIGHT)
        np.testing.assert_array_equal(Hp, Hp.T)
        assert np.linalg.eigvalsh(Hp).min() >= -1e-12 * np.abs(Hp).max()
        # the projection only removes the negative part
        w, V = np.linalg.eigh(H)
        np.testing.assert_allclose(Hp, (V * np.maximum(w, 0)) @ V.T, atol=1e-12)


def test_exact_hessian_can_be_indefinite_before_projection():
    """With stochastic dynamics D can be negative; the projection must then act."""
    found = False
    for seed in range(30):
        mdp, P, demos, _, rng = make_task(seed, discount=0.9, n_demos=2, length=3)
        H = hessian_at(mdp, demos, rng.normal(size=4) * 3, "exact", project=False)
        if np.linalg.eigvalsh(H).min() < -1e-10:
            found = True
            break
    if not found:
        pytest.skip("no indefinite exact Hessian among the sampled tasks")
    Hp = project_psd(H)
    assert np.linalg.eigvalsh(Hp).min() >= -1e-12


# ---------------------------------------------------------------------- #
# covariance and sampled Hessians
def test_covariance_matches_truncated_moment_series():
    gamma = 0.6
    mdp, P, demos, theta, _ = make_task(11, discount=gamma)
    F = mdp.features
    pi = soft_policy(mdp, theta, tol=TIGHT)
    P_pi = np.einsum("sa,sat->st", pi, P)
    S = P_pi.shape[0]
    T = 150                                    # gamma^T ~ 1e-33
    powers = [np.eye(S)]
    for _ in range(T):
        powers.append(powers[-1] @ P_pi)
    # E[phi(s_t) phi(s_u)^T] = sum_s p_t(s) phi(s) (P^{u-t} F)(s)^T  for t <= u
    tail = sum(gamma ** k * powers[k] @ F for k in range(1, T))     # (S, d)
    Ex = np.zeros(F.shape[1])
    Exx = np.zeros((F.shape[1],) * 2)
    p = np.full(S, 1 / S)
    for t in range(T):
        Ex += gamma ** t * p @ F
        A = gamma ** (2 * t) * (F.T * p)
        Exx += A @ F + A @ tail + (A @ tail).T
        p = p @ P_pi
    cov_ref = Exx - np.outer(Ex, Ex)
    cov = hessian_at(mdp, demos, theta, "covariance", vi_tol=TIGHT, project=False)
    assert rel_err(cov, cov_ref) < 1e-10


def enumerate_paths(P, pi, H, start):
    """All (probability, states) of H-step paths of a time-indexed policy."""
    S, A, _ = P.shape
    paths = [(start[s], (s,)) for s in range(S) if start[s] > 0]
    for t in range(H - 1):
        new = []
        for prob, states in paths:
            s = states[-1]
            for a in range(A):
                for s2 in range(S):
                    q = prob * pi[t, s, a] * P[s, a, s2]
                    if q > 0:
                        new.append((q, states + (s2,)))
        paths = new
    return paths


def test_finite_horizon_covariance_matches_path_enumeration():
    rng = np.random.default_rng(12)
    S, A, H = 3, 2, 4
    P = random_P(rng, S, A, density=0.7)
    F = rng.normal(size=(S, 3))
    mdp = TabularMDP(P, F, horizon=H)
    theta = rng.normal(size=3)
    pi = soft_policy(mdp, theta)
    paths = enumerate_paths(P, pi, H, np.full(S, 1 / S))
    probs = np.array([q for q, _ in paths])
    X = np.array([F[list(states)].sum(0) for _, states in paths])
    assert probs.sum() == pytest.approx(1.0, abs=1e-12)
    mean = probs @ X
    cov_ref = (X - mean).T @ (probs[:, None] * (X - mean))
    demos = [([0], [0])]
    cov = hessian_at(mdp, demos, theta, "covariance", project=False)
    assert rel_err(cov, cov_ref) < 1e-10


@pytest.mark.parametrize("kw", [dict(discount=0.5), dict(horizon=5)])
def test_sampled_agrees_with_covariance_within_sampling_error(kw):
    mdp, P, demos, theta, _ = make_task(13, **kw)
    n = 20000
    cov = hessian_at(mdp, demos, theta, "covariance", vi_tol=TIGHT, project=False)
    samp = hessian_at(mdp, demos, theta, "sampled", n_sampled=n, seed=1, project=False)
    # CLT standard error of a sample covariance entry (Gaussian fourth moments)
    diag = np.abs(np.diag(cov))        # the bias column has zero variance
    se = np.sqrt((np.outer(diag, diag) + cov ** 2) / n) + 1e-12
    truncation = 0.5 ** (sampled_horizon(0.5) + 1) * 4 * np.abs(mdp.features).max() ** 2
    assert np.all(np.abs(samp - cov) <= 6 * se + (truncation if mdp.discount else 0))
    # and it is not trivially equal: a different seed gives a different sample
    other = hessian_at(mdp, demos, theta, "sampled", n_sampled=n, seed=2, project=False)
    assert not np.allclose(other, samp)
    np.testing.assert_array_equal(
        samp, hessian_at(mdp, demos, theta, "sampled", n_sampled=n, seed=1, project=False))


def test_sampled_horizon():
    assert sampled_horizon(0.9) == 88
    assert sampled_horizon(0.5) == 14


# ---------------------------------------------------------------------- #
# Appendix A: deterministic finite-horizon MDP, brute-force enumeration
def test_deterministic_finite_horizon_matches_trajectory_enumeration():
    S, A, H = 3, 2, 4
    nxt = np.array([[0, 1], [1, 2], [2, 0]])      # action 0 stays, action 1 moves on
    P = np.zeros((S, A, S))
    P[np.arange(S)[:, None], np.arange(A)[None, :], nxt] = 1.0
    rng = np.random.default_rng(14)
    F = np.c_[rng.normal(size=(S, 2)), np.ones(S)]
    mdp = TabularMDP(P, F, horizon=H)
    theta = rng.normal(size=3)
    pi = soft_policy(mdp, theta)

    s0 = 0
    seqs = list(itertools.product(range(A), repeat=H))
    X, states_of, logp_policy = [], [], []
    for seq in seqs:
        s, states, lp = s0, [], 0.0
        for t, a in enumerate(seq):
            states.append(s)
            lp += np.log(pi[t, s, a])
            s = nxt[s, a]
        X.append(F[states].sum(0))
        states_of.append(states)
        logp_policy.append(lp)
    X = np.array(X)
    logits = X @ theta
    p_enum = np.exp(logits - logits.max())
    p_enum /= p_enum.sum()
    # P(zeta) from the soft policy == exp(theta^T x_zeta) / Z
    np.testing.assert_allclose(np.exp(logp_policy), p_enum, rtol=1e-12, atol=1e-15)

    mean = p_enum @ X
    cov = (X - mean).T @ (p_enum[:, None] * (X - mean))
    picks = [1, 6, 6, 11, 15]
    demos = [(np.array(states_of[i]), np.array(seqs[i])) for i in picks]
    n = len(demos)
    # NLL (trajectory form) and gradient n E[x] - sum_j x_j
    value, grad = negative_log_likelihood(mdp, demos, theta)
    assert value == pytest.approx(-np.log(p_enum[picks]).sum(), rel=1e-12)
    np.testing.assert_allclose(grad, n * mean - X[picks].sum(0), atol=1e-11)
    # exact Hessian: hess NLL = n Cov(x), so the per-demo H is Cov(x)
    H = hessian_at(mdp, demos, theta, "exact", project=False)
    np.testing.assert_allclose(n * H, n * cov, rtol=1e-10, atol=1e-12)
    fd = fd_grad(lambda th: negative_log_likelihood(mdp, demos, th)[1], theta)
    np.testing.assert_allclose(fd, n * cov, rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------- #
# the estimator
def test_fit_converges_on_normal_problem():
    mdp, P, demos, theta, _ = make_task(15, discount=0.9, n_demos=20, length=8)
    est = MaxEntIRL(l2=1e-2)
    fit = est.fit(mdp, demos)
    assert isinstance(fit, TaskFit) and est.result_ is fit
    assert fit.converged and fit.n_demos == 20 and fit.iterations >= 1
    assert fit.alpha.shape == (4,) and fit.hessian.shape == (4, 4)
    assert fit.grad_norm < 1e-3 and fit.hessian_method == "exact"
    tight = MaxEntIRL(l2=1e-2, tol=1e-14).fit(mdp, demos)
    np.testing.assert_allclose(fit.alpha, tight.alpha, atol=1e-4)
    assert tight.grad_norm < 1e-5

    def J(th):
        return negative_log_likelihood(mdp, demos, th)[0] + 0.5e-2 * th @ th
    assert fit.objective == pytest.approx(J(fit.alpha), rel=1e-12)
    assert fit.nll == pytest.approx(negative_log_likelihood(mdp, demos, fit.alpha)[0], rel=1e-12)
    assert fit.objective <= J(theta) and fit.objective <= J(np.zeros(4))
    np.testing.assert_allclose(fit.hessian, hessian_at(mdp, demos, fit.alpha, "exact"),
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(fit.hessian, fit.hessian.T)
    assert np.linalg.eigvalsh(fit.hessian).min() >= -1e-12
    with pytest.raises(ValueError):
        fit.alpha[0] = 1.0
    # warm start from the optimum: almost no work, same answer
    warm = MaxEntIRL(l2=1e-2).fit(mdp, demos, init=fit.alpha)
    assert warm.converged and warm.iterations <= 2
    np.testing.assert_allclose(warm.alpha, fit.alpha, atol=1e-4)


def test_fit_finite_horizon():
    mdp, P, demos, theta, _ = make_task(16, horizon=8, n_demos=20, length=8)
    fit = MaxEntIRL(l2=1e-2).fit(mdp, demos)
    assert fit.converged and fit.grad_norm < 1e-3
    np.testing.assert_allclose(fit.hessian, hessian_at(mdp, demos, fit.alpha),
                               rtol=1e-6, atol=1e-9)


def avoiding_task():
    """
    Build a 3-state line; the demonstrator never enters state 2 although it could.

    The only feature is 1[s = 2], so with l2 = 0 the NLL decreases forever as its
    weight goes to -inf: no finite minimiser.
    """
    S, A = 3, 3                                     # actions: left, stay, right
    P = np.zeros((S, A, S))
    for s in range(S):
        for a, step in enumerate((-1, 0, 1)):
            P[s, a, min(max(s + step, 0), S - 1)] = 1.0
    mdp = TabularMDP(P, np.array([[0.0], [0.0], [1.0]]), discount=0.9)
    demos = [(np.array([0, 1, 1, 0]), np.array([2, 1, 0, 1])),
             (np.array([1, 1, 0]), np.array([1, 0, 2]))]
    return mdp, demos


def test_fit_without_finite_minimiser_stops_and_says_so():
    mdp, demos = avoiding_task()
    est = MaxEntIRL(l2=0.0, max_iter=5, tol=1e-15)
    with pytest.warns(ConvergenceWarning, match="did not converge after 5 iterations"):
        fit = est.fit(mdp, demos)
    assert not fit.converged and fit.iterations == 5
    assert np.all(np.isfinite(fit.alpha)) and fit.alpha[0] < -1.0
    assert np.all(np.isfinite(fit.hessian))
    # the prior gives a finite optimum
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        prior = MaxEntIRL(l2=1e-1).fit(mdp, demos)
    assert prior.converged and np.isfinite(prior.alpha[0])
    assert prior.grad_norm < 1e-6


@pytest.mark.parametrize("method", ["covariance", "sampled", "identity"])
def test_fit_hessian_methods(method):
    mdp, P, demos, theta, _ = make_task(17, discount=0.8, n_demos=10, length=5)
    fit = MaxEntIRL(method, seed=3).fit(mdp, demos)
    assert fit.hessian_method == method
    expected = hessian_at(mdp, demos, fit.alpha, method, seed=3)
    np.testing.assert_allclose(fit.hessian, expected, rtol=1e-6, atol=1e-9)
    if method == "identity":
        np.testing.assert_array_equal(fit.hessian, np.eye(4))
    if method == "sampled":      # 10 N rollouts by default; reproducible
        again = MaxEntIRL(method, seed=3).fit(mdp, demos)
        np.testing.assert_array_equal(again.hessian, fit.hessian)
        other = MaxEntIRL(method, seed=4, n_sampled=50).fit(mdp, demos)
        assert not np.allclose(other.hessian, fit.hessian)


def test_fit_raises_fit_error_on_nan_hessian(monkeypatch):
    mdp, P, demos, theta, _ = make_task(18, discount=0.8)

    def nan_hessian(*args, **kwargs):
        return np.full((4, 4), np.nan)
    monkeypatch.setattr(maxent, "_hessian", nan_hessian)
    with pytest.raises(FitError, match="exact Hessian is not finite"):
        MaxEntIRL().fit(mdp, demos)
    assert issubclass(FitError, RuntimeError)


def test_maxent_is_a_base_learner():
    assert isinstance(MaxEntIRL(), BaseLearner)
    est = MaxEntIRL("covariance", l2=0.5, tol=1e-6, max_iter=7, vi_tol=1e-9, n_sampled=4, seed=2)
    assert (est.hessian, est.l2, est.tol, est.max_iter, est.vi_tol, est.n_sampled, est.seed) \
        == ("covariance", 0.5, 1e-6, 7, 1e-9, 4, 2)
    assert "covariance" in repr(est)


@pytest.mark.parametrize("kwargs, match", [
    (dict(hessian="newton"), "hessian method must be one of"),
    (dict(l2=-1.0), r"l2 must be a finite float >= 0; got l2=-1\.0"),
    (dict(l2=np.nan), "l2 must be a finite float"),
    (dict(tol=0.0), "tol must be a positive float; got 0.0"),
    (dict(max_iter=0), "max_iter must be an integer >= 1; got 0"),
    (dict(vi_tol=-1e-3), "vi_tol must be a positive float"),
    (dict(n_sampled=1), "n_sampled must be None or an integer >= 2; got 1"),
])
def test_fit_parameter_errors(kwargs, match):
    mdp, P, demos, theta, _ = make_task(19, discount=0.8)
    with pytest.raises(ValueError, match=match):
        MaxEntIRL(**kwargs).fit(mdp, demos)


def test_input_errors():
    mdp, P, demos, theta, _ = make_task(20, discount=0.8)
    fh, _, fh_demos, _, _ = make_task(20, horizon=3, length=3)
    with pytest.raises(ValueError, match=r"init must have shape \(4,\)"):
        MaxEntIRL().fit(mdp, demos, init=np.zeros(3))
    with pytest.raises(ValueError, match="init must be finite"):
        MaxEntIRL().fit(mdp, demos, init=np.array([0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="mdp must be a TabularMDP"):
        MaxEntIRL().fit(P, demos)
    with pytest.raises(ValueError, match="demos is empty"):
        MaxEntIRL().fit(mdp, [])
    with pytest.raises(ValueError,
                       match=r"theta must have shape \(4,\) \(n_features\); got shape \(2,\)"):
        negative_log_likelihood(mdp, demos, np.zeros(2))
    with pytest.raises(ValueError, match=r"reward must have shape \(9,\)"):
        soft_value_iteration(mdp, np.zeros(4))
    with pytest.raises(ValueError, match="tol must be a positive float"):
        soft_value_iteration(mdp, np.zeros(9), tol=0)
    with pytest.raises(ValueError, match="V0 is only used for discounted MDPs"):
        soft_value_iteration(fh, np.zeros(9), V0=np.zeros(9))
    with pytest.raises(ValueError, match="hessian method must be one of"):
        hessian_at(mdp, demos, theta, "hessian")
    with pytest.raises(ValueError, match=r"pi must have shape \(3, 9, 3\)"):
        state_visitation(fh, np.full((9, 3), 1 / 3), fh_demos)
    with pytest.raises(ValueError, match="discounted_occupancy needs a discounted MDP"):
        discounted_occupancy(fh, np.full((3, 9, 3), 1 / 3))
    with pytest.raises(ValueError, match="visitation needs a finite-horizon MDP"):
        visitation(mdp, np.full((9, 3), 1 / 3))
    with pytest.raises(ValueError, match=r"start must be a finite ndarray of shape \(9,\)"):
        discounted_occupancy(mdp, np.full((9, 3), 1 / 3), start=np.ones(3))


# ---------------------------------------------------------------------- #
# base.py
def test_project_psd():
    rng = np.random.default_rng(21)
    V, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    M = (V * np.array([3.0, 1.0, -2.0, 0.0])) @ V.T
    P = project_psd(M + 1e-3 * np.triu(np.ones((4, 4)), 1))
    np.testing.assert_array_equal(P, P.T)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(P)), [0, 0, 1, 3], atol=2e-3)
    good = V @ np.diag([1.0, 2.0, 3.0, 4.0]) @ V.T
    np.testing.assert_allclose(project_psd(good), 0.5 * (good + good.T), atol=0)
    with pytest.raises(ValueError, match=r"hessian must be square \(d, d\); got shape \(2, 3\)"):
        project_psd(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="hessian must be finite"):
        project_psd(np.full((2, 2), np.inf))


def test_task_fit_validation():
    fit = TaskFit(alpha=[1.0, 2.0], hessian=np.eye(2), n_demos=3, nll=1.0, iterations=4,
                  converged=True)
    assert fit.n_features == 2 and fit.alpha.dtype == np.float64
    with pytest.raises(AttributeError):
        fit.nll = 2.0
    with pytest.raises(ValueError, match=r"hessian must have shape \(2, 2\) to match alpha"):
        TaskFit(alpha=np.zeros(2), hessian=np.eye(3), n_demos=1, nll=0, iterations=0,
                converged=True)
    with pytest.raises(ValueError, match=r"alpha must have shape \(d,\)"):
        TaskFit(alpha=np.zeros((2, 1)), hessian=np.eye(2), n_demos=1, nll=0, iterations=0,
                converged=True)
    with pytest.raises(ValueError, match="n_demos must be >= 1; got 0"):
        TaskFit(alpha=np.zeros(2), hessian=np.eye(2), n_demos=0, nll=0, iterations=0,
                converged=True)


# ---------------------------------------------------------------------- #
# the linear-solver internals (GMRES with a reused LU, LU fallback)
def test_policy_system_solves_accurately_with_stale_or_no_preconditioner():
    mdp, P, _, theta, rng = make_task(22, S=30, A=4, discount=0.99)
    S, A = 30, 4
    uniform = np.full((S, A), 1 / A)
    greedy = np.eye(A)[rng.integers(0, A, size=S)]
    cache = maxent._FactorCache()
    maxent._PolicySystem(mdp, uniform, 0.99, cache).solve(np.ones(S))    # factors
    assert cache.n_factor == 1 and cache.lu is not None
    b = rng.normal(size=S)
    M = np.eye(S) - 0.99 * np.einsum("sa,sat->st", greedy, P)
    for trans, Mt in (("N", M), ("T", M.T)):
        system = maxent._PolicySystem(mdp, greedy, 0.99, cache)
        x = system.solve(b, trans=trans)
        assert np.max(np.abs(Mt @ x - b)) <= 1e-12 * np.max(np.abs(b))
        X = system.solve(np.c_[b, 2 * b], trans=trans)                  # matrix rhs: LU
        np.testing.assert_allclose(X[:, 1], 2 * X[:, 0], rtol=1e-10)
        np.testing.assert_allclose(X[:, 0], x, rtol=1e-9, atol=1e-12)
    assert cache.n_gmres >= 1


def test_gmres_reports_failure_and_success():
    rng = np.random.default_rng(23)
    n = 60
    A = np.eye(n) + np.diag(rng.uniform(1, 1e4, size=n))     # ill-conditioned for no precond
    A[0, 1] = 5.0
    b = rng.normal(size=n)
    x, k = maxent._gmres(lambda v: A @ v, lambda v: v, b, 1e-13)
    assert x is None and k == maxent._GMRES_MAX_ITER
    inv = np.linalg.inv(A)
    x, k = maxent._gmres(lambda v: A @ v, lambda v: inv @ v, b, 1e-13)
    assert k == 0 and np.max(np.abs(A @ x - b)) <= 1e-13 * np.max(np.abs(b))
    approx = np.linalg.inv(A + 1e-3 * np.diag(np.diag(A)))
    x, k = maxent._gmres(lambda v: A @ v, lambda v: approx @ v, b, 1e-13, x0=np.zeros(n))
    assert 0 < k <= maxent._GMRES_MAX_ITER and np.max(np.abs(A @ x - b)) <= 1e-13 * np.abs(b).max()


def grid_task(n=10, d=12, seed=24):
    """Build an n x n slip grid (stay/up/right/down/left, 0.7 intended), binary features."""
    rng = np.random.default_rng(seed)
    S, A = n * n, 5
    moves = [(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1)]
    rows, cols, probs = [], [], []
    for s in range(S):
        x, y = divmod(s, n)
        for a in range(A):
            for b, (dx, dy) in enumerate(moves):
                t = min(max(x + dx, 0), n - 1) * n + min(max(y + dy, 0), n - 1)
                rows.append(s * A + a)
                cols.append(t)
                probs.append(0.7 if a == b else 0.075)
    F = np.c_[(rng.random((S, d - 1)) < 0.2).astype(float), np.ones(S)]
    mdp = TabularMDP.from_triples(S, A, rows, cols, probs, F, discount=0.9)
    theta = np.r_[rng.normal(size=d - 1) * 2, 0.0]
    demos = sample_demos(mdp, soft_policy(mdp, theta), 16, 12, rng)
    return mdp, demos, theta, rng


def test_grid_fit_and_directional_hessian_check():
    mdp, demos, theta, rng = grid_task()
    fit = MaxEntIRL().fit(mdp, demos)
    assert fit.converged and np.all(np.isfinite(fit.alpha))
    # directional finite differences of the gradient at alpha, 3 random directions
    H = hessian_at(mdp, demos, fit.alpha, "exact", vi_tol=TIGHT, project=False) * len(demos)
    for _ in range(3):
        u = rng.normal(size=mdp.n_features)
        u /= np.linalg.norm(u)
        eps = 1e-5
        gp = negative_log_likelihood(mdp, demos, fit.alpha + eps * u, vi_tol=TIGHT)[1]
        gm = negative_log_likelihood(mdp, demos, fit.alpha - eps * u, vi_tol=TIGHT)[1]
        assert rel_err(H @ u, (gp - gm) / (2 * eps)) < 1e-5
    # the optimum is a stationary point of J = NLL + l2/2 |alpha|^2
    _, g = negative_log_likelihood(mdp, demos, fit.alpha)
    assert np.max(np.abs(g + 1e-2 * fit.alpha)) == pytest.approx(fit.grad_norm, rel=1e-6)


# ---------------------------------------------------------------------- #
# edge cases (issue 8, item 6)
def test_fit_reports_divergence_even_when_the_optimiser_says_converged():
    """No finite minimiser: L-BFGS 'converges' on the flat tail; TaskFit says diverged."""
    mdp, demos = avoiding_task()
    with pytest.warns(ConvergenceWarning, match="no finite minimiser"):
        fit = MaxEntIRL(l2=0.0).fit(mdp, demos)
    assert fit.diverged and not fit.converged
    assert fit.alpha[0] < -5.0
    # a finite minimiser (the prior) is not a divergence
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        prior = MaxEntIRL(l2=1e-1).fit(mdp, demos)
        # nor is a problem with a finite NLL minimiser and a flat bias direction
        mdp2, _, demos2, _, _ = make_task(15, discount=0.9, n_demos=20, length=8)
        plain = MaxEntIRL(l2=0.0).fit(mdp2, demos2)
    assert not prior.diverged and prior.converged
    assert not plain.diverged and plain.converged


def test_fit_stopped_by_the_iteration_cap_on_a_finite_problem_is_not_diverged():
    mdp, _, demos, _, _ = make_task(15, discount=0.9, n_demos=20, length=8)
    with pytest.warns(ConvergenceWarning, match="did not converge after 2 iterations"):
        fit = MaxEntIRL(l2=0.0, max_iter=2).fit(mdp, demos)
    assert not fit.converged and not fit.diverged


def test_soft_vi_stops_on_stagnation_at_rounding_level_without_warning():
    """At |V| ~ 1e5 the Newton residual stalls near 1e-11 |V|: converged, no warning."""
    mdp, P, _, theta, _ = make_task(1, S=30, discount=0.99)
    r = mdp.features @ theta * 1e3
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        V, Q, pi = soft_value_iteration(mdp, r)
    assert np.max(np.abs(V)) > 1e4
    Q2 = r[:, None] + 0.99 * P @ V
    m = Q2.max(1)
    V2 = m + np.log(np.exp(Q2 - m[:, None]).sum(1))
    assert np.max(np.abs(V2 - V)) < 1e-10 * np.max(np.abs(V))
    sol = maxent._solve(mdp, r, 1e-10)
    assert sol.n_newton < maxent._MAX_NEWTON


def test_soft_vi_still_warns_when_it_cannot_converge(monkeypatch):
    mdp, P, _, theta, _ = make_task(1, S=30, discount=0.99)
    monkeypatch.setattr(maxent, "_MAX_NEWTON", 1)
    monkeypatch.setattr(maxent, "_MAX_SWEEPS", 1)
    with pytest.warns(ConvergenceWarning, match="soft value iteration stopped"):
        soft_value_iteration(mdp, mdp.features @ theta, tol=1e-12)


def _imitation_gradient(mdp, demos, theta):
    """``imitation``'s MCE IRL gradient: F^T sum_t n D_t - mu_E, D_t from the empirical start."""
    n = len(demos)
    start = np.bincount([s[0] for s, _ in demos], minlength=mdp.n_states) / n
    D = visitation(mdp, soft_policy(mdp, theta), start)
    mu_E = sum(mdp.features[s].sum(0) for s, _ in demos)
    return mdp.features.T @ (n * D.sum(0)) - mu_E


def test_finite_horizon_gradient_is_the_exact_one_not_imitations():
    """
    Spec 3.2 pinned: the gradient is that of -sum log pi_t(a|s) (finite differences).

    Under stochastic dynamics imitation's forward-visitation gradient differs per
    sample (it is only equal in expectation); with deterministic dynamics and
    full-length demonstrations the two coincide.
    """
    mdp, P, demos, _, rng = make_task(41, horizon=5, n_demos=8, length=5)
    theta = rng.normal(size=mdp.n_features)
    _, grad = negative_log_likelihood(mdp, demos, theta)
    fd = fd_grad(lambda th: negative_log_likelihood(mdp, demos, th)[0], theta)
    assert rel_err(grad, fd) < 1e-6
    imitation = _imitation_gradient(mdp, demos, theta)
    assert rel_err(imitation, fd) > 1e-2          # a different vector, not rounding
    # deterministic dynamics, full-length demos: the two agree
    S, A = 6, 3
    nxt = rng.integers(0, S, size=(S, A))
    Pd = np.zeros((S, A, S))
    Pd[np.arange(S)[:, None], np.arange(A)[None, :], nxt] = 1.0
    det = TabularMDP(Pd, np.c_[rng.normal(size=(S, 2)), np.ones(S)], horizon=4)
    th = rng.normal(size=3)
    det_demos = sample_demos(det, soft_policy(det, th), 6, 4, rng)
    _, g_det = negative_log_likelihood(det, det_demos, th)
    np.testing.assert_allclose(g_det, _imitation_gradient(det, det_demos, th), atol=1e-12)
