"""Tests of elirl_ros.core.ameirl: Laplace likelihood, its derivatives, the fit, Hessians."""

import warnings

import numpy as np
import pytest
import scipy.stats

from elirl_ros.core.ameirl import (AMEIRL, NotNegativeDefiniteError, demo_terms,
                                   dense_laplace_log_likelihood, dense_log_likelihood,
                                   dense_terms, laplace_log_likelihood, nll_hessian)
from elirl_ros.core.base import BaseLearner, ConvergenceWarning, FitError
from elirl_ros.core.continuous import (make_task, optimise_actions, reward_derivatives,
                                       rollout)
from elirl_ros.core.errors import ElirlError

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
    # tol 1e-8: at 1e-9 the relative-decrease test (1e-12) is at the objective's rounding,
    # so the evaluation count is rounding noise (the dense evaluation took 36 vs 28 there)
    a = AMEIRL("identity", tol=1e-8).fit(task, demos)
    b = AMEIRL("identity", tol=1e-8).fit(task, demos, init=a.alpha)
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


# ---------------------------------------------------------------------- #
# property test of the exact Hessian: a seeded generator of problems (hypothesis is not
# among the pinned development dependencies, so the generator draws them instead)
def _generated_problem(seed):
    """
    Draw one derivative-test problem; its ``-H_r`` has a drawn condition number.

    Dynamics alternate (point mass with random dt and damping, unicycle with random
    dt); 1 to 4 bumps at random centres and widths plus control cost and goal
    distance; 1 to 4 demonstrations of random start and actions, T from 2 to 50
    (every fifth problem T = 50, the others' lengths differ by demonstration). The
    bump and goal weights are random; the control weight is bisected (the largest
    condition number over the demonstrations decreases in it) so that
    cond(-H_r) hits a target drawn log-uniformly in a stratum of [1, 1e4].
    """
    rng = np.random.default_rng([24, seed])
    name = ("point_mass", "unicycle")[seed % 2]
    nb = int(rng.integers(1, 5))
    fparams = ([nb] + list(rng.uniform(-1, 1, 2 * nb)) + list(rng.uniform(0.2, 0.6, nb))
               + list(rng.uniform(-1, 1, 2)))
    dparams = ([rng.uniform(0.05, 0.2), rng.uniform(0.0, 1.0)] if name == "point_mass"
               else [rng.uniform(0.05, 0.2)])
    task = make_task(name, dparams, FEATURES, fparams)
    n = int(rng.integers(1, 5))
    T = 50 if seed % 5 == 0 else int(rng.integers(2, 51))
    demos = []
    for k in range(n):
        u = 0.3 * rng.standard_normal((max(2, T - int(rng.integers(0, 3)) * k), 2))
        x0 = np.zeros(task.state_dim)
        x0[:2] = rng.uniform(-1, 1, 2)
        x0[2:] = 0.2 * rng.standard_normal(task.state_dim - 2)
        demos.append((rollout(task, x0, u)[:-1], u))
    target = 10.0 ** min(4.0, 0.5 * (seed % 8) + rng.uniform(0.0, 0.5))
    fixed = np.concatenate([0.5 * rng.standard_normal(nb), [0.0, 10.0 ** rng.uniform(-1, 1)]])
    derivs = [reward_derivatives(task, xs[0], us) for xs, us in demos]

    def condition(theta):
        worst = 0.0
        for _, H in derivs:
            ev = np.linalg.eigvalsh(-np.tensordot(theta, H, axes=1))
            if ev.min() <= 0:
                return np.inf
            worst = max(worst, ev.max() / ev.min())
        return worst

    lo, hi = -8.0, 8.0                  # log10 of the control weight
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        fixed[nb] = 10.0 ** mid
        if condition(fixed) > target:
            lo = mid
        else:
            hi = mid
    fixed[nb] = 10.0 ** hi
    return task, demos, derivs, fixed.copy(), condition(fixed), target


def _richardson_fd_hessian(theta, batches, derivs):
    """
    Per-demonstration NLL Hessians (n, d, d) from the Riccati gradient (an independent path).

    Richardson-extrapolated central differences. Each step is small against
    theta's size and against the distance to the feasibility boundary along that
    coordinate (lambda_min(-H_r) / |H_i|_2), so cond 1e4 needs no looser tolerance.
    """
    lam = min(np.linalg.eigvalsh(-np.tensordot(theta, H, axes=1)).min() for _, H in derivs)
    cols = []
    for i in range(theta.size):
        norm = max(np.linalg.norm(H[i], 2) for _, H in derivs)
        h = min(1e-2 * max(1.0, abs(theta[i])), 2e-2 * lam / max(norm, 1e-300))

        def central(step, i=i):
            e = np.zeros_like(theta)
            e[i] = step
            return -(laplace_log_likelihood(theta + e, batches)[1]
                     - laplace_log_likelihood(theta - e, batches)[1]) / (2 * step)
        cols.append((4 * central(h / 2) - central(h)) / 3)
    return np.stack(cols, axis=2)


@pytest.mark.parametrize("seed", range(24))
def test_exact_hessian_matches_fd_on_generated_problems(seed):
    """Property: each demonstration's exact Hessian equals FD of its gradient to rtol 1e-6."""
    task, demos, derivs, theta, cond, target = _generated_problem(seed)
    assert cond <= 1e4 * 1.001 and cond == pytest.approx(target, rel=1e-3)
    batches, _ = demo_terms(task, demos)
    fd = _richardson_fd_hessian(theta, batches, derivs)
    hessians = [nll_hessian(theta, g, H) for g, H in derivs]
    for k, (hess, want) in enumerate(zip(hessians, fd)):
        assert _rel(hess, want) < 1e-6, (seed, task.dynamics.name, len(demos), k, cond)
        assert np.linalg.eigvalsh(hess).min() >= -1e-9 * np.abs(hess).max()
    # the learner's exact Hessian is their mean (per-demonstration scale)
    got = AMEIRL("exact").hessian_at(task, demos, theta)
    assert np.allclose(got, np.mean(hessians, axis=0), rtol=1e-9, atol=1e-12 * np.abs(got).max())


# ---------------------------------------------------------------------- #
# edge cases (issue 24 item 2): a clear error or a warning, never NaN or a raw LinAlgError
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_theta_is_a_value_error(bad):
    task, demos = _demos("point_mass")
    batches, _ = demo_terms(task, demos)
    theta = THETA.copy()
    theta[1] = bad
    for need_grad in (False, True):
        with pytest.raises(ValueError, match=r"theta must be a finite ndarray of shape \(5,\)"):
            laplace_log_likelihood(theta, batches, need_grad=need_grad)
    xs, us = demos[0]
    g, H = reward_derivatives(task, xs[0], us)
    for function in (nll_hessian, dense_log_likelihood):
        with pytest.raises(ValueError, match="theta must be a finite"):
            function(theta, g, H)
    with pytest.raises(ValueError, match=r"theta must be a finite ndarray of shape \(5,\)"):
        laplace_log_likelihood(THETA[:3], batches)


@pytest.mark.parametrize("method", ["exact", "covariance"])
def test_hessian_at_infeasible_alpha_is_a_package_error(method):
    task, demos = _demos("point_mass")
    bad = THETA.copy()
    bad[3] = -1.0                    # -H_r indefinite: no Laplace model
    with pytest.raises(NotNegativeDefiniteError, match="not positive definite") as info:
        AMEIRL(method).hessian_at(task, demos, bad)
    assert not isinstance(info.value, np.linalg.LinAlgError)
    assert isinstance(info.value, ElirlError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize("scale", [1e4, 1e6, 1e9])
@pytest.mark.parametrize("method", ["exact", "covariance"])
def test_huge_actions_are_a_fit_error_not_a_swamping_hessian(scale, method):
    """Actions 1e4 to 1e9: control weight ~1/scale^2, curvature ~scale^4: refused."""
    task = make_task("point_mass", [0.1, 0.5], FEATURES, PARAMS)
    u = scale * np.random.default_rng(0).standard_normal((20, 2))
    demos = [(rollout(task, np.array([0.1, -0.2, 0.3, 0.1]), u)[:-1], u)]
    with pytest.raises(FitError, match=r"degenerate: .* largest eigenvalue .* exceeds "
                       r"max_curvature=1e\+10 .* max\|u\| = "):
        AMEIRL(method).fit(task, demos)
    # a FitError is a RuntimeError: the engine's fit_failed reject path counts it
    assert issubclass(FitError, RuntimeError)
    # the same demonstrations at a sane scale fit
    small = u / scale
    fit = AMEIRL(method).fit(task, [(rollout(task, np.array([0.1, -0.2, 0.3, 0.1]),
                                             small)[:-1], small)])
    assert np.linalg.eigvalsh(fit.hessian).max() < 1e10


def test_max_curvature_is_validated_and_adjustable():
    task, demos = _demos("point_mass")
    with pytest.raises(ValueError, match="max_curvature must be a finite float > 0"):
        AMEIRL(max_curvature=0.0).fit(task, demos)
    fit = AMEIRL("exact").fit(task, demos)
    top = np.linalg.eigvalsh(fit.hessian).max()
    with pytest.raises(FitError, match="degenerate"):
        AMEIRL("exact", max_curvature=0.5 * top).fit(task, demos)


def _optimal_demo():
    task = make_task("point_mass", [0.1, 0.5], FEATURES, PARAMS)
    x0 = np.array([0.1, -0.2, 0.3, 0.1])
    u, _ = optimise_actions(task, np.array([0.3, -0.2, 0.5, 1.0, 0.4]), x0, 20,
                            inits=[np.zeros((20, 2))], u_max=20.0, tol=1e-12)
    return task, x0, u


def test_unbounded_nll_without_prior_is_diverged_not_converged():
    """l2 = 0 on an exactly optimal demonstration: no finite minimiser."""
    task, x0, u = _optimal_demo()
    demos = [(rollout(task, x0, u)[:-1], u)]
    with pytest.warns(ConvergenceWarning, match="no finite minimiser"):
        fit = AMEIRL("exact", l2=0.0).fit(task, demos)
    assert fit.diverged and not fit.converged
    assert fit.message.startswith("diverged")
    assert np.max(np.abs(fit.alpha)) > 1e10
    # with the default prior the same demonstration has a finite, converged fit
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        prior = AMEIRL("exact").fit(task, demos)
    assert prior.converged and not prior.diverged and np.max(np.abs(prior.alpha)) < 1e3


def test_bounded_nll_without_prior_is_not_diverged():
    """l2 = 0 on noisy demonstrations: a finite optimum, reported converged."""
    task, x0, u = _optimal_demo()
    u = u + 0.1 * np.random.default_rng(1).standard_normal(u.shape)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit = AMEIRL("exact", l2=0.0).fit(task, [(rollout(task, x0, u)[:-1], u)])
    assert fit.converged and not fit.diverged and np.all(np.isfinite(fit.alpha))


# ---------------------------------------------------------------------- #
# the dense evaluation (issue 24 item 4): the Riccati values without a loop over time
@pytest.mark.parametrize("seed", [0, 1, 5, 19, 22])
def test_dense_evaluation_equals_riccati(seed):
    task, demos, derivs, theta, _, _ = _generated_problem(seed)
    batches, _ = demo_terms(task, demos)
    dense = dense_terms(derivs)
    for need_grad in (False, True):
        lp_r, gr_r = laplace_log_likelihood(theta, batches, need_grad)
        lp_d, gr_d = dense_laplace_log_likelihood(theta, dense, need_grad)
        np.testing.assert_allclose(lp_d, lp_r, rtol=1e-10, atol=1e-10)
        if need_grad:
            assert _rel(gr_d, gr_r) < 1e-9
        else:
            assert gr_d is None
    bad = theta.copy()
    bad[task.features.index("control_cost")[0]] = -1e3
    with pytest.raises(NotNegativeDefiniteError, match=r"demonstration\(s\) \[\d"):
        dense_laplace_log_likelihood(bad, dense)
    with pytest.raises(ValueError, match="theta must be a finite"):
        dense_laplace_log_likelihood(np.full_like(theta, np.nan), dense)


@pytest.mark.parametrize("name", sorted(CASES))
def test_dense_and_riccati_fits_agree(name):
    task, demos = _demos(name, n=4)
    fits = {ev: AMEIRL("exact", evaluation=ev).fit(task, demos)
            for ev in ("riccati", "dense", "auto")}
    for ev in ("dense", "auto"):
        assert np.allclose(fits[ev].alpha, fits["riccati"].alpha, rtol=1e-6, atol=1e-8)
        assert np.allclose(fits[ev].hessian, fits["riccati"].hessian, rtol=1e-5,
                           atol=1e-8 * np.abs(fits["riccati"].hessian).max())
        assert fits[ev].nll == pytest.approx(fits["riccati"].nll, rel=1e-9, abs=1e-9)
    with pytest.raises(ValueError, match=r"evaluation must be one of \('auto', 'dense', "
                       r"'riccati'\)"):
        AMEIRL(evaluation="fast").fit(task, demos)
