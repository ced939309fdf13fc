"""Tests of elirl_ros.core.ameirl: Laplace likelihood, its derivatives, the fit, Hessians."""

import warnings

import numpy as np
import pytest
import scipy.stats

from elirl_ros.core.ameirl import (AMEIRL, NotNegativeDefiniteError, demo_terms,
                                   dense_log_likelihood, laplace_log_likelihood, nll_hessian)
from elirl_ros.core.base import BaseLearner, FitError
from elirl_ros.core.continuous import (make_task, optimise_actions, reward_derivatives,
                                       rollout)

FEATURES = "gaussian_bumps+control_cost+goal_distance"
PARAMS = [3, 0.0, 0.0, 0.3, 0.2, -0.2, 0.1, 0.5, 0.4, 0.6, 0.25, -0.1]
THETA = np.array([0.3, -0.2, 0.5, 5.0, 0.4])
CASES = {
    "point_mass": ([0.1, 0.5], np.array([0.1, -0.2, 0.3, 0.1])),
    "unicycle": ([0.1], np.array([0.1, -0.2, 0.4])),
}


def _demos(name, n=3, T=6, seed=0):
    params, x0 = CASES[name]
    task = make_task(name, params, FEATURES, PARAMS)
    rng = np.random.default_rng(seed)
    demos = []
    for k in range(n):
        u = 0.3 * rng.standard_normal((T + k, 2))     # two lengths: batching by T
        demos.append((rollout(task, x0 + 0.1 * k, u)[:-1], u))
    return task, demos


def _rel(a, b):
    return np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("name", sorted(CASES))
def test_riccati_likelihood_equals_dense(name):
    task, demos = _demos(name)
    batches, terms = demo_terms(task, demos)
    logp, _ = laplace_log_likelihood(THETA, batches, need_grad=False)
    dense = [dense_log_likelihood(THETA, *reward_derivatives(task, xs[0], us))
             for xs, us in demos]
    assert np.allclose(logp, dense, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", sorted(CASES))
def test_log_likelihood_gradient_matches_fd(name):
    task, demos = _demos(name)
    batches, _ = demo_terms(task, demos)
    _, grad = laplace_log_likelihood(THETA, batches)
    eps = 1e-6
    fd = np.stack([(laplace_log_likelihood(THETA + eps * e, batches, False)[0]
                    - laplace_log_likelihood(THETA - eps * e, batches, False)[0]) / (2 * eps)
                   for e in np.eye(THETA.size)], axis=1)
    assert _rel(grad, fd) < 1e-4


@pytest.mark.parametrize("name", sorted(CASES))
def test_nll_hessian_matches_fd(name):
    """Settles the sign of Appendix D's trace term: minus in hess log P (spec 4)."""
    task, demos = _demos(name)
    batches, _ = demo_terms(task, demos)
    xs, us = demos[0]
    g, H = reward_derivatives(task, xs[0], us)
    hess = nll_hessian(THETA, g, H)
    eps = 1e-5
    fd = np.stack([-(laplace_log_likelihood(THETA + eps * e, batches)[1][0]
                     - laplace_log_likelihood(THETA - eps * e, batches)[1][0]) / (2 * eps)
                   for e in np.eye(THETA.size)], axis=1)
    assert _rel(hess, fd) < 1e-4
    assert np.linalg.eigvalsh(hess).min() > -1e-10
    # the printed D.2 (plus sign on the trace term of hess log P) is far off
    M = -np.tensordot(THETA, H, axes=1)
    Minv = np.linalg.inv(M)
    trace = np.einsum("ab,ibc,cd,jda->ij", Minv, H, Minv, H)
    printed = hess - trace          # NLL Hessian with the opposite trace sign
    assert _rel(printed, fd) > 0.5


def _problem_with_condition(rng, d, D, cond):
    """Return ``theta`` (d,), ``g`` (d, D), ``H`` (d, D, D); ``-theta . H`` has condition cond."""
    Q, _ = np.linalg.qr(rng.standard_normal((D, D)))
    M = (Q * np.logspace(0.0, np.log10(cond), D)) @ Q.T
    theta = rng.uniform(0.5, 2.0, d) * rng.choice([-1.0, 1.0], d)
    theta[0] = abs(theta[0])
    H = rng.standard_normal((d, D, D))
    H = 0.5 * (H + H.transpose(0, 2, 1))
    H[0] = -(M + np.tensordot(theta[1:], H[1:], axes=1)) / theta[0]
    return theta, rng.standard_normal((d, D)), H, M


@pytest.mark.parametrize("seed", range(15))
def test_nll_hessian_equals_the_dense_formula_on_generated_problems(seed):
    """Against ``V^T M^-1 V + tr(M^-1 H_i M^-1 H_j) / 2`` with M = -H_r, cond up to 1e4."""
    rng = np.random.default_rng(seed)
    d, D = int(rng.integers(1, 7)), int(rng.integers(2, 13))
    cond = (1.0, 1e2, 1e4)[seed % 3]
    theta, g, H, M = _problem_with_condition(rng, d, D, cond)
    Minv = np.linalg.inv(M)
    V = g - H @ (-Minv @ (theta @ g))                   # g_i - H_i h, h = H_r^-1 g_r
    want = V @ Minv @ V.T + 0.5 * np.einsum("ab,ibc,cd,jda->ij", Minv, H, Minv, H)
    got = nll_hessian(theta, g, H)
    assert _rel(got, want) < 1e-9, (d, D, cond)
    np.testing.assert_array_equal(got, got.T)


#: (dynamics, its parameters, start, control weight, goal weight, T, demonstrations):
#: the regimes where the old trace term was 4e-3 to 2e-1 off (-H_r far from c I).
FD_REGIMES = [
    ("point_mass", [0.1, 0.5], [0.1, -0.2, 0.3, 0.1], 1.0, 1.0, 30, 1),
    ("point_mass", [0.1, 0.5], [0.1, -0.2, 0.3, 0.1], 0.1, 5.0, 30, 2),
    ("point_mass", [0.2, 0.3], [0.0, 0.4, -0.2, 0.0], 0.5, 2.0, 50, 4),
    ("unicycle", [0.1], [0.1, -0.2, 0.4], 1.0, 1.0, 30, 1),
    ("unicycle", [0.1], [-0.3, 0.2, 0.1], 0.3, 3.0, 12, 3),
]


@pytest.mark.parametrize("regime", FD_REGIMES, ids=lambda r: f"{r[0]}-c{r[3]}-g{r[4]}-T{r[5]}")
def test_nll_hessian_matches_fd_where_minus_h_r_is_ill_conditioned(regime):
    """Each demonstration's Hessian equals central differences of its Laplace gradient."""
    name, params, x0, c, goal, T, n = regime
    task = make_task(name, params, FEATURES, PARAMS)
    theta = np.array([0.3, -0.2, 0.5, c, goal])
    rng = np.random.default_rng(T + n)
    demos = []
    for k in range(n):
        u = 0.3 * rng.standard_normal((T - k, 2))
        demos.append((rollout(task, np.asarray(x0) + 0.05 * k, u)[:-1], u))
    batches, _ = demo_terms(task, demos)
    eps = 1e-5 * np.maximum(1.0, np.abs(theta))
    fd = np.stack([-(laplace_log_likelihood(theta + e * eps[i], batches)[1]
                     - laplace_log_likelihood(theta - e * eps[i], batches)[1]) / (2 * eps[i])
                   for i, e in enumerate(np.eye(theta.size))], axis=2)      # (n, d, d)
    M = -np.tensordot(theta, reward_derivatives(task, demos[0][0][0], demos[0][1])[1], axes=1)
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    assert ev.max() / ev.min() > 2.0        # not a multiple of the identity: the old bug shows
    for k, (xs, us) in enumerate(demos):
        g, H = reward_derivatives(task, xs[0], us)
        assert _rel(nll_hessian(theta, g, H), fd[k]) < 1e-5, k


def test_linear_quadratic_laplace_is_the_gaussian_density():
    """Linear dynamics, quadratic features: P(u) ∝ exp(R(u)) is Gaussian, Laplace exact."""
    task = make_task("point_mass", [0.1, 0.3], "control_cost+goal_distance", [0.7, -0.4])
    theta = np.array([0.8, 2.5])
    x0 = np.array([0.2, 0.1, -0.5, 0.3])
    T, m = 8, 2
    u = 0.4 * np.random.default_rng(4).standard_normal((T, m))
    # independent construction: positions are affine in u, p_t = p0_t + M_t u
    zero = rollout(task, x0, np.zeros((T, m)))[1:, :2]                  # (T, 2)
    Mt = np.stack([rollout(task, np.zeros(4), e.reshape(T, m))[1:, :2]
                   for e in np.eye(T * m)], axis=-1)                     # (T, 2, T*m)
    Mflat = Mt.reshape(2 * T, T * m)
    goal = np.array([0.7, -0.4])
    # R(u) = -theta_c/2 |u|^2 - theta_g/2 |zero + M u - goal|^2
    prec = theta[0] * np.eye(T * m) + theta[1] * Mflat.T @ Mflat         # -H
    lin = -theta[1] * Mflat.T @ (zero - goal).reshape(-1)                # R = lin.u - u P u/2
    mean = np.linalg.solve(prec, lin)
    expected = scipy.stats.multivariate_normal(mean, np.linalg.inv(prec)).logpdf(u.reshape(-1))
    batches, _ = demo_terms(task, [(rollout(task, x0, u)[:-1], u)])
    logp, _ = laplace_log_likelihood(theta, batches, need_grad=False)
    assert logp[0] == pytest.approx(expected, rel=1e-10, abs=1e-10)


def test_one_optimal_demo_recovers_theta_direction():
    """One exactly optimal demo (max|dR/du| ~ 2e-7); the prior weak against its 60 dims."""
    centres = [0.4, 0.3, 0.8, 0.9, 1.3, 0.6, 0.6, 1.4]
    task = make_task("point_mass", [0.1, 0.5], "gaussian_bumps+control_cost",
                     [4] + centres + [0.35] * 4)
    theta_star = np.array([2.0, 1.5, -1.0, 1.0, 0.5])
    x0 = np.zeros(4)
    T = 30
    inits = [np.zeros((T, 2)), np.full((T, 2), 0.5)]
    u, _ = optimise_actions(task, theta_star, x0, T, inits=inits, u_max=20.0, tol=1e-12)
    fit = AMEIRL("exact", l2=1e-4).fit(task, [(rollout(task, x0, u)[:-1], u)])
    cos = fit.alpha @ theta_star / np.linalg.norm(fit.alpha) / np.linalg.norm(theta_star)
    assert cos > 0.95
    assert fit.converged and np.all(np.isfinite(fit.hessian))


def test_indefinite_hessian_raises_clear_error():
    task, demos = _demos("point_mass")
    batches, _ = demo_terms(task, demos)
    bad = THETA.copy()
    bad[3] = -1.0                    # negative control-cost weight: -H_r indefinite
    with pytest.raises(NotNegativeDefiniteError, match=r"-H_r is not positive definite for "
                       r"demonstration\(s\) \[0\] \(time step 5\)"):
        laplace_log_likelihood(bad, batches)
    assert issubclass(NotNegativeDefiniteError, ValueError)
    xs, us = demos[0]
    with pytest.raises(NotNegativeDefiniteError, match="not positive definite"):
        nll_hessian(bad, *reward_derivatives(task, xs[0], us))


def test_fit_from_infeasible_init_stays_feasible():
    task, demos = _demos("unicycle", n=4)
    fit = AMEIRL("exact").fit(task, demos, init=-np.ones(task.n_features))
    assert np.all(np.isfinite(fit.alpha)) and np.all(np.isfinite(fit.hessian))
    batches, _ = demo_terms(task, demos)
    logp, _ = laplace_log_likelihood(fit.alpha, batches, need_grad=False)
    assert np.all(np.isfinite(logp))
    assert fit.nll == pytest.approx(-logp.sum())


def test_no_feasible_start_is_a_fit_error():
    # a single far-away bump: its action Hessian is ~0, so no theta makes -H_r PD
    task = make_task("point_mass", [0.1, 0.5], "gaussian_bumps", [1, 50.0, 50.0, 0.1])
    u = np.zeros((5, 2))
    with pytest.raises(FitError, match="no feasible start"):
        AMEIRL("exact").fit(task, [(rollout(task, np.zeros(4), u)[:-1], u)])


@pytest.mark.parametrize("method", ["exact", "covariance", "perturbed", "identity"])
def test_fit_returns_psd_per_demo_hessian(method):
    task, demos = _demos("point_mass", n=4)
    learner = AMEIRL(method, seed=3)
    assert isinstance(learner, BaseLearner)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = learner.fit(task, demos)
    H = fit.hessian
    assert H.shape == (5, 5) and np.array_equal(H, H.T)
    assert np.linalg.eigvalsh(H).min() >= -1e-12
    assert fit.hessian_method == method and fit.n_demos == 4
    assert fit.grad_norm <= 1e-6 * max(1.0, abs(fit.objective)) * 1e3
    if method == "exact":
        by_hand = np.mean([nll_hessian(fit.alpha, *reward_derivatives(task, xs[0], us))
                           for xs, us in demos], axis=0)
        assert np.allclose(H, by_hand, rtol=1e-10, atol=1e-12)
    if method in ("covariance", "perturbed"):     # reproducible from the seed
        again = AMEIRL(method, seed=3).fit(task, demos)
        assert np.array_equal(again.hessian, H)


def test_fit_warm_start_reaches_same_alpha():
    task, demos = _demos("point_mass", n=4)
    a = AMEIRL("identity", tol=1e-9).fit(task, demos)
    b = AMEIRL("identity", tol=1e-9).fit(task, demos, init=a.alpha)
    assert np.allclose(a.alpha, b.alpha, rtol=1e-5, atol=1e-6)
    assert b.n_evaluations < a.n_evaluations


@pytest.mark.parametrize("kwargs, match", [
    ({"hessian": "sampled"},
     r"hessian must be one of \('exact', 'covariance', 'perturbed', 'identity'\)"),
    ({"l2": -1.0}, r"l2 must be a finite float >= 0; got l2=-1.0"),
    ({"tol": 0.0}, r"tol must be a finite float > 0"),
    ({"max_iter": 0}, r"max_iter must be an integer >= 1"),
    ({"n_samples": 1}, r"n_samples must be an integer >= 2"),
])
def test_bad_parameters(kwargs, match):
    task, demos = _demos("point_mass")
    with pytest.raises(ValueError, match=match):
        AMEIRL(**kwargs).fit(task, demos)


def test_bad_input():
    task, demos = _demos("point_mass")
    with pytest.raises(ValueError, match="task must be a ContinuousTask"):
        AMEIRL().fit(object(), demos)
    with pytest.raises(ValueError, match=r"init must be a finite ndarray of shape \(5,\)"):
        AMEIRL().fit(task, demos, init=np.zeros(3))
    with pytest.raises(ValueError, match="states are not the rollout"):
        xs, us = demos[0]
        AMEIRL().fit(task, [(xs + 1.0, us)])


def test_covariance_hessian_estimates_the_exact_one_for_quadratic_features():
    """For features quadratic in u the Laplace-model covariance of Phi IS the exact Hessian."""
    task = make_task("point_mass", [0.1, 0.3], "control_cost+goal_distance", [0.7, -0.4])
    rng = np.random.default_rng(2)
    demos = []
    for _ in range(2):
        u = 0.4 * rng.standard_normal((6, 2))
        demos.append((rollout(task, np.array([0.2, 0.1, -0.5, 0.3]), u)[:-1], u))
    alpha = np.array([0.8, 2.5])
    exact = AMEIRL("exact").hessian_at(task, demos, alpha)
    cov = AMEIRL("covariance", n_samples=40000, seed=0).hessian_at(task, demos, alpha)
    assert np.allclose(cov, exact, rtol=0.05, atol=0.02 * np.abs(exact).max())
