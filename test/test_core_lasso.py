"""Tests for the ELIRL encoder (elirl_ros.core.lasso, spec 2 step 3)."""

import itertools
import warnings

import numpy as np
import pytest
import scipy.optimize

from elirl_ros.core.lasso import (LassoConvergenceWarning, LassoKKTError, encode,
                                  kkt_violation, lasso_objective, psd_sqrt,
                                  quadratic_kkt_violation, relative_kkt_violation,
                                  solve_quadratic_lasso)


def _problem(rng, d, k, rank, scale=1.0, alpha_scale=1.0):
    B = rng.standard_normal((d, rank)) * scale
    H = B @ B.T / max(rank, 1)
    L = rng.standard_normal((d, k))
    alpha = rng.standard_normal(d) * alpha_scale
    return alpha, H, L


def _enumerate(alpha, H, L, mu):
    """Exhaustive lasso solve: every support and sign pattern with a nonsingular block."""
    Q = L.T @ H @ L
    c = L.T @ H @ alpha
    k = L.shape[1]
    best_f, best_s = lasso_objective(np.zeros(k), alpha, H, L, mu), np.zeros(k)
    for size in range(1, k + 1):
        for support in itertools.combinations(range(k), size):
            idx = list(support)
            Qss = Q[np.ix_(idx, idx)]
            if np.linalg.cond(Qss) > 1e10:
                continue
            for signs in itertools.product((-1.0, 1.0), repeat=size):
                sigma = np.array(signs)
                x = np.linalg.solve(Qss, c[idx] - 0.5 * mu * sigma)
                if not np.array_equal(np.sign(x), sigma):
                    continue
                s = np.zeros(k)
                s[idx] = x
                f = lasso_objective(s, alpha, H, L, mu)
                if f < best_f:
                    best_f, best_s = f, s
    return best_s, best_f


@pytest.mark.parametrize("seed", range(40))
def test_kkt_holds_on_random_problems(seed):
    rng = np.random.default_rng(seed)
    d = int(rng.integers(2, 25))
    k = int(rng.integers(1, 12))
    rank = [d, max(1, d // 3), int(rng.integers(0, d + 1))][seed % 3]  # incl. rank-deficient H
    alpha, H, L = _problem(rng, d, k, rank, scale=10 ** rng.uniform(-1, 1))
    if seed % 4 == 0 and k > 2:
        L[:, 1] = L[:, 0]                  # duplicated column: singular Q
        L[:, 2] = L[:, 0] - 2 * L[:, 1]    # dependent column
    mu = 10 ** rng.uniform(-3, 1)
    s = encode(alpha, H, L, mu)
    assert s.shape == (k,)
    assert kkt_violation(s, alpha, H, L, mu) <= 1e-6


def test_kkt_checker_detects_a_wrong_solution():
    rng = np.random.default_rng(0)
    alpha, H, L = _problem(rng, 8, 4, 8)
    mu = 0.1
    s = encode(alpha, H, L, mu)
    assert kkt_violation(s, alpha, H, L, mu) <= 1e-9
    assert kkt_violation(s + 1e-3, alpha, H, L, mu) > 1e-4
    assert kkt_violation(np.zeros(4), alpha, H, L, 1e-6) > 1e-3


@pytest.mark.parametrize("seed", range(30))
def test_matches_exhaustive_support_enumeration(seed):
    rng = np.random.default_rng(100 + seed)
    k = int(rng.integers(1, 5))
    d = int(rng.integers(k, 9))
    rank = d if seed % 2 == 0 else max(1, k - 1)   # odd seeds: singular Q
    alpha, H, L = _problem(rng, d, k, rank)
    mu = 10 ** rng.uniform(-2, 0.5)
    s = encode(alpha, H, L, mu)
    s_ref, f_ref = _enumerate(alpha, H, L, mu)
    f = lasso_objective(s, alpha, H, L, mu)
    assert f == pytest.approx(f_ref, rel=1e-10, abs=1e-12)
    if rank >= k:  # Q nonsingular: the minimiser is unique
        np.testing.assert_allclose(s, s_ref, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("seed", range(8))
def test_matches_lbfgsb_on_the_half_root_lasso(seed):
    """Independent solve of 1/2||M alpha - M L s||^2 + (mu/2)||s||_1, s = p - q."""
    rng = np.random.default_rng(200 + seed)
    d, k = 12, 6
    alpha, H, L = _problem(rng, d, k, d)
    mu = [0.05, 0.3, 1.0, 3.0][seed % 4]
    M = psd_sqrt(H)
    y, X = M @ alpha, M @ L

    def fun(z):
        p, q = z[:k], z[k:]
        r = y - X @ (p - q)
        f = 0.5 * r @ r + 0.5 * mu * np.sum(p + q)
        g = -X.T @ r
        return f, np.concatenate([g + 0.5 * mu, -g + 0.5 * mu])

    res = scipy.optimize.minimize(fun, np.zeros(2 * k), jac=True, method="L-BFGS-B",
                                  bounds=[(0, None)] * (2 * k),
                                  options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})
    s_ref = res.x[:k] - res.x[k:]
    s = encode(alpha, H, L, mu)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)
    # Same minimiser in both scalings: objective(s) <= objective(s_ref).
    assert lasso_objective(s, alpha, H, L, mu) <= lasso_objective(s_ref, alpha, H, L, mu) + 1e-10


def test_zero_hessian_gives_zero_code():
    rng = np.random.default_rng(1)
    alpha, _, L = _problem(rng, 5, 3, 5)
    s = encode(alpha, np.zeros((5, 5)), L, 0.5)
    assert np.array_equal(s, np.zeros(3))


def test_large_mu_gives_zero_code_and_threshold_is_exact():
    rng = np.random.default_rng(2)
    alpha, H, L = _problem(rng, 6, 4, 6)
    c = L.T @ H @ alpha
    mu_max = 2 * np.max(np.abs(c))
    assert np.array_equal(encode(alpha, H, L, mu_max * (1 + 1e-9)), np.zeros(4))
    s = encode(alpha, H, L, mu_max * 0.9)
    assert np.count_nonzero(s) >= 1


def test_zero_column_of_L_gets_zero_coefficient():
    rng = np.random.default_rng(3)
    alpha, H, L = _problem(rng, 6, 4, 6)
    L[:, 2] = 0.0
    s = encode(alpha, H, L, 0.01)
    assert s[2] == 0.0
    assert kkt_violation(s, alpha, H, L, 0.01) <= 1e-9


def test_mu_zero_is_minimum_norm_least_squares():
    rng = np.random.default_rng(4)
    alpha, H, L = _problem(rng, 6, 4, 3)   # rank 3 < k: many least-squares solutions
    s = encode(alpha, H, L, 0.0)
    Q, c = L.T @ H @ L, L.T @ H @ alpha
    np.testing.assert_allclose(Q @ s, c, atol=1e-9)
    np.testing.assert_allclose(s, np.linalg.pinv(Q, rtol=1e-10, hermitian=True) @ c, atol=1e-7)
    assert kkt_violation(s, alpha, H, L, 0.0) <= 1e-8


def test_deterministic():
    rng = np.random.default_rng(5)
    alpha, H, L = _problem(rng, 10, 5, 4)
    assert np.array_equal(encode(alpha, H, L, 0.1), encode(alpha, H, L, 0.1))


def test_solve_quadratic_lasso_direct():
    Q = np.array([[2.0, 0.5], [0.5, 1.0]])
    c = np.array([1.0, -0.2])
    s = solve_quadratic_lasso(Q, c, 0.3)
    assert quadratic_kkt_violation(s, Q, c, 0.3) <= 1e-12
    # 1-d closed form: min q s^2 - 2 c s + mu |s| -> s = soft(c, mu/2) / q
    s1 = solve_quadratic_lasso(np.array([[4.0]]), np.array([3.0]), 2.0)
    assert s1[0] == pytest.approx((3.0 - 1.0) / 4.0, rel=1e-14)


@pytest.mark.parametrize("kwargs, match", [
    (dict(alpha=np.ones((2, 2))), r"alpha must be a 1-d array"),
    (dict(alpha=np.array([1.0, np.nan, 0.0])), r"alpha must be finite"),
    (dict(hessian=np.ones((3, 2))), r"hessian must have shape \(3, 3\)"),
    (dict(hessian=np.full((3, 3), np.inf)), r"hessian must be finite"),
    (dict(L=np.ones((4, 2))), r"L must have shape \(3, k\)"),
    (dict(mu=-1.0), r"mu must be a finite number >= 0; got mu=-1.0"),
    (dict(mu="x"), r"mu must be a real number"),
    (dict(hessian=-np.eye(3)), r"positive semi-definite"),
])
def test_bad_input_raises(kwargs, match):
    args = dict(alpha=np.ones(3), hessian=np.eye(3), L=np.ones((3, 2)), mu=0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        encode(**args)


def test_psd_sqrt():
    rng = np.random.default_rng(6)
    _, H, _ = _problem(rng, 7, 1, 4)
    M = psd_sqrt(H)
    np.testing.assert_allclose(M @ M, H, atol=1e-12)
    np.testing.assert_array_equal(M, M.T)


def test_check_psd_can_be_skipped_for_projected_input():
    rng = np.random.default_rng(7)
    alpha, H, L = _problem(rng, 6, 3, 6)
    assert np.array_equal(encode(alpha, H, L, 0.1), encode(alpha, H, L, 0.1, check_psd=False))


# ------------------------------------------------------- KKT check on return
def test_solver_warns_when_its_result_violates_kkt():
    """A capped solve that stops short must say so, not return its best iterate silently."""
    rng = np.random.default_rng(5)
    alpha, H, L = _problem(rng, 8, 6, 8)
    Q, c = L.T @ H @ L, L.T @ H @ alpha
    with pytest.warns(LassoConvergenceWarning, match=r"relative KKT violation .* > 1e-06"):
        s = solve_quadratic_lasso(Q, c, 1e-3, max_iter=1)
    assert quadratic_kkt_violation(s, Q, c, 1e-3) > 1e-6 * np.max(np.abs(2 * c))
    with pytest.raises(LassoKKTError, match=r"relative KKT violation .* > 1e-06"):
        solve_quadratic_lasso(Q, c, 1e-3, max_iter=1, on_violation="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solve_quadratic_lasso(Q, c, 1e-3, max_iter=1, on_violation="ignore")
        s_full = solve_quadratic_lasso(Q, c, 1e-3)      # uncapped: exact, no warning
    assert relative_kkt_violation(s_full, Q, c, 1e-3) < 1e-12
    with pytest.raises(ValueError, match="on_violation must be one of"):
        solve_quadratic_lasso(Q, c, 1e-3, on_violation="loud")


def test_encode_never_warns_on_random_problems():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for seed in range(20):
            rng = np.random.default_rng(100 + seed)
            alpha, H, L = _problem(rng, 6, 4, int(rng.integers(0, 7)), scale=10.0 ** seed % 7)
            encode(alpha, H, L, 10.0 ** -(seed % 5))
