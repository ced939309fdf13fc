"""Tests of the MTMLIRL baseline (elirl_ros.baselines.mtmlirl, spec 6.3)."""

import numpy as np
import pytest

from elirl_ros.baselines.mtmlirl import (MTMLIRL, DemoStatistics, _soft_vi_dense,
                                         weighted_log_likelihood)
from elirl_ros.core.maxent import negative_log_likelihood, soft_policy, soft_value_iteration
from elirl_ros.domains.common import sample_trajectories
from elirl_ros.domains.objectworld import small_objectworld_tasks


@pytest.fixture(scope="module")
def shared_tasks():
    return small_objectworld_tasks(4, size=5, n_outer=2, n_inner=1, n_demos=3, demo_len=8,
                                   seed=3)


def test_weighted_log_likelihood_equals_weighted_maxent_nll(shared_tasks):
    mdp = shared_tasks[0].mdp
    stats = DemoStatistics(mdp, [t.demos for t in shared_tasks])
    rng = np.random.default_rng(0)
    theta = rng.normal(size=mdp.n_features)
    w = rng.uniform(size=len(shared_tasks))
    unit_ll, grad = weighted_log_likelihood(mdp, stats, theta, w, vi_tol=1e-12)
    for u, t in enumerate(shared_tasks):
        value, _ = negative_log_likelihood(mdp, t.demos, theta)
        assert unit_ll[u] == pytest.approx(-value, rel=1e-9, abs=1e-9)
    ref = sum(wi * negative_log_likelihood(mdp, t.demos, theta)[1]
              for wi, t in zip(w, shared_tasks))
    np.testing.assert_allclose(grad, -ref, rtol=1e-7, atol=1e-9)


def test_weighted_gradient_matches_finite_differences(shared_tasks):
    mdp = shared_tasks[0].mdp
    stats = DemoStatistics(mdp, [t.demos for t in shared_tasks])
    rng = np.random.default_rng(1)
    theta = 0.5 * rng.normal(size=mdp.n_features)
    w = rng.uniform(size=len(shared_tasks))
    _, grad = weighted_log_likelihood(mdp, stats, theta, w, vi_tol=1e-13)
    eps = 1e-5
    fd = np.empty_like(theta)
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = eps
        up = weighted_log_likelihood(mdp, stats, theta + e, w, vi_tol=1e-13)[0] @ w
        dn = weighted_log_likelihood(mdp, stats, theta - e, w, vi_tol=1e-13)[0] @ w
        fd[i] = (up - dn) / (2 * eps)
    assert np.max(np.abs(fd - grad)) / max(1.0, np.max(np.abs(grad))) < 1e-5


def test_dense_soft_value_iteration_matches_core(shared_tasks):
    mdp = shared_tasks[0].mdp
    S, A = mdp.n_states, mdp.n_actions
    P = mdp.P.toarray().reshape(S, A, S)
    r = mdp.features @ np.random.default_rng(2).normal(size=mdp.n_features)
    V, Q, pi, P_pi = _soft_vi_dense(P, r, mdp.discount, 1e-12)
    V_ref, Q_ref, pi_ref = soft_value_iteration(mdp, r, tol=1e-12)
    np.testing.assert_allclose(V, V_ref, atol=1e-9)
    np.testing.assert_allclose(pi, pi_ref, atol=1e-9)
    np.testing.assert_allclose(P_pi.sum(axis=1), 1.0, atol=1e-12)
    # Warm start reaches the same fixed point.
    V2 = _soft_vi_dense(P, r, mdp.discount, 1e-12, V0=V + 0.3)[0]
    np.testing.assert_allclose(V2, V, atol=1e-9)


def _two_intention_tasks(n_per=3, n_demos=12, seed=0):
    """Tasks on one MDP from two very different rewards (ground-truth clusters)."""
    base = small_objectworld_tasks(1, size=5, n_outer=2, n_inner=1, n_demos=1, demo_len=8,
                                   seed=5)[0]
    mdp = base.mdp
    d = mdp.n_features
    theta_a = np.zeros(d)
    theta_b = np.zeros(d)
    F = mdp.features
    # Reward a: go to states with the highest first non-bias feature sum; b: the opposite.
    theta_a[:d - 1] = np.linspace(1.0, -1.0, d - 1)
    theta_b[:d - 1] = -theta_a[:d - 1]
    assert np.ptp(F @ theta_a) > 0
    rng = np.random.default_rng(seed)
    demos, labels = [], []
    for label, theta in ((0, 3 * theta_a), (1, 3 * theta_b)):
        pi = soft_policy(mdp, theta)
        for _ in range(n_per):
            demos.append(sample_trajectories(mdp, pi, n_demos, 8, rng))
            labels.append(label)
    return mdp, demos, np.array(labels)


@pytest.mark.parametrize("unit", ["task", "trajectory"])
def test_mtmlirl_recovers_two_intentions(unit):
    mdp, demos, labels = _two_intention_tasks()
    model = MTMLIRL(n_clusters=2, n_em_iter=6, n_steps=20, learning_rate=0.01, unit=unit,
                    seed=0).fit(mdp, demos)
    clusters = model.task_cluster_
    # Same partition as the ground truth (up to relabelling).
    assert len(set(clusters[labels == 0])) == 1 and len(set(clusters[labels == 1])) == 1
    assert clusters[labels == 0][0] != clusters[labels == 1][0]
    assert model.log_likelihood_[-1] > model.log_likelihood_[0]
    assert model.task_theta_.shape == (len(demos), mdp.n_features)
    np.testing.assert_allclose(model.responsibilities_.sum(axis=1), 1.0)
    assert model.fit_time_ > 0


def test_mtmlirl_is_deterministic_from_seed():
    mdp, demos, _ = _two_intention_tasks(n_per=2, n_demos=4)
    a = MTMLIRL(n_clusters=3, n_em_iter=2, n_steps=5, seed=7).fit(mdp, demos)
    b = MTMLIRL(n_clusters=3, n_em_iter=2, n_steps=5, seed=7).fit(mdp, demos)
    np.testing.assert_array_equal(a.theta_, b.theta_)
    np.testing.assert_array_equal(a.task_cluster_, b.task_cluster_)


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_clusters=0), "n_clusters must be a positive int; got n_clusters=0"),
    (dict(n_steps=1.5), "n_steps must be a positive int"),
    (dict(learning_rate=-1.0), "learning_rate must be a finite positive float"),
    (dict(unit="demo"), "unit must be 'task' or 'trajectory'; got unit='demo'"),
    (dict(init_low=2.0, init_high=1.0), "init_low must be <= init_high"),
])
def test_mtmlirl_parameter_errors(kwargs, match, shared_tasks):
    with pytest.raises(ValueError, match=match):
        MTMLIRL(**kwargs).fit(shared_tasks[0].mdp, [t.demos for t in shared_tasks])


def test_mtmlirl_input_errors(shared_tasks):
    mdp = shared_tasks[0].mdp
    with pytest.raises(ValueError, match="at least one task; got 0"):
        MTMLIRL().fit(mdp, [])
    with pytest.raises(ValueError, match="task 1 has no demonstrations"):
        MTMLIRL().fit(mdp, [shared_tasks[0].demos, []])
    bad = [(np.array([0, mdp.n_states]), np.array([0, 1]))]
    with pytest.raises(ValueError, match="out of range"):
        MTMLIRL().fit(mdp, [bad])
    with pytest.raises(ValueError, match="integer arrays"):
        MTMLIRL().fit(mdp, [[(np.array([0.0, 1.0]), np.array([0, 1]))]])
    stats = DemoStatistics(mdp, [t.demos for t in shared_tasks])
    with pytest.raises(ValueError, match=r"weights must have shape \(4,\)"):
        weighted_log_likelihood(mdp, stats, np.zeros(mdp.n_features), np.ones(3))
    with pytest.raises(ValueError, match="theta must have shape"):
        weighted_log_likelihood(mdp, stats, np.zeros(2), np.ones(4))
