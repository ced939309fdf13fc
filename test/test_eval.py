"""Tests for elirl_ros.eval.metrics: EVD (spec 6.5) and reward distance (spec 6.6)."""

import numpy as np
import pytest

from elirl_ros.core.maxent import discounted_occupancy
from elirl_ros.core.mdp import TabularMDP
from elirl_ros.eval import expected_value_difference, greedy_policy, normalised_reward_distance

GAMMA = 0.9


def _two_state_mdp():
    """
    States 0, 1; action 0 stays, action 1 switches, deterministically.

    One-hot features, so r = theta.
    """
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[1, 0, 1] = 1.0      # stay
    P[0, 1, 1] = P[1, 1, 0] = 1.0      # switch
    return TabularMDP(P, np.eye(2), discount=GAMMA)


def _random_mdp(rng, S=6, A=3, d=4):
    P = rng.random((S, A, S)) ** 4
    P /= P.sum(axis=2, keepdims=True)
    return TabularMDP(P, rng.normal(size=(S, d)), discount=GAMMA)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_greedy_evd_two_state_by_hand():
    # r_true = (0, 1). Optimal: go to / stay in state 1.
    #   V*(1) = 1 / (1 - 0.9) = 10,  V*(0) = 0 + 0.9 * 10 = 9.
    # Learned r = (1, 0): go to / stay in state 0. Its value under r_true:
    #   V(0) = 0 (stays in 0),  V(1) = 1 + 0.9 * V(0) = 1.
    # EVD = mu0 . (V* - V) = 0.5 (9 + 10) - 0.5 (0 + 1) = 9.0
    mdp = _two_state_mdp()
    evd = expected_value_difference(mdp, [0.0, 1.0], [1.0, 0.0], policy="greedy")
    assert evd == pytest.approx(9.0, abs=1e-10)
    V, pi = greedy_policy(mdp, np.array([0.0, 1.0]))
    np.testing.assert_allclose(V, [9.0, 10.0], atol=1e-10)
    np.testing.assert_array_equal(pi, [[0, 1], [1, 0]])


@pytest.mark.parametrize("c", [0.0, 0.5, 3.0])
def test_soft_evd_two_state_by_hand(c):
    # Reward (0, c): soft VI gives V(1) = V(0) + c, and
    #   pi(switch | 0) = pi(stay | 1) = e^{g c} / (1 + e^{g c}) = sigmoid(g c) =: p,
    # so from either state the next state is 1 with probability p. With a uniform
    # start, D(1) = 0.5 + g p (D(0) + D(1)) = 0.5 + 0.9 p / (1 - 0.9) = 0.5 + 9 p,
    # and the true reward (0, 1) collects D . r_true = D(1).
    # EVD(true = (0, 1), learned = (0, c)) = 9 (sigmoid(0.9) - sigmoid(0.9 c)).
    mdp = _two_state_mdp()
    evd = expected_value_difference(mdp, [0.0, 1.0], [0.0, c])
    assert evd == pytest.approx(9.0 * (_sigmoid(0.9) - _sigmoid(0.9 * c)), abs=1e-8)


def test_soft_evd_negative_for_scaled_up_reward():
    # learned = c * true with c > 1: a more deterministic policy collects more
    # true reward than the soft-optimal policy of the true reward.
    mdp = _two_state_mdp()
    assert expected_value_difference(mdp, [0.0, 1.0], [0.0, 4.0]) < -0.5
    rng = np.random.default_rng(0)
    mdp = _random_mdp(rng)
    theta = rng.normal(size=4)
    assert expected_value_difference(mdp, theta, 5.0 * theta) < 0.0
    # while the greedy variant is invariant to positive scaling
    assert expected_value_difference(mdp, theta, 5.0 * theta, policy="greedy") == \
        pytest.approx(0.0, abs=1e-10)


@pytest.mark.parametrize("policy", ["soft", "greedy"])
def test_evd_zero_for_the_true_reward(policy):
    rng = np.random.default_rng(1)
    mdp = _random_mdp(rng)
    theta = rng.normal(size=4)
    assert expected_value_difference(mdp, theta, theta.copy(), policy=policy) == 0.0


def test_greedy_evd_nonnegative_on_random_cases():
    rng = np.random.default_rng(2)
    values = []
    for _ in range(25):
        mdp = _random_mdp(rng, S=int(rng.integers(2, 9)), A=int(rng.integers(1, 4)))
        values.append(expected_value_difference(
            mdp, rng.normal(size=4), rng.normal(size=4), policy="greedy"))
    assert min(values) >= -1e-10
    assert max(values) > 0.1


def test_greedy_policy_is_optimal_and_ties_are_deterministic():
    rng = np.random.default_rng(3)
    mdp = _random_mdp(rng, S=5, A=3)
    r = rng.normal(size=5)
    V, pi = greedy_policy(mdp, r)
    # brute force over all 3**5 deterministic policies: V is the pointwise maximum
    import itertools
    best = np.full(5, -np.inf)
    for acts in itertools.product(range(3), repeat=5):
        p = np.zeros((5, 3))
        p[np.arange(5), acts] = 1.0
        D = np.linalg.solve(np.eye(5) - GAMMA * (p[:, :, None] * mdp.P.toarray()
                                                 .reshape(5, 3, 5)).sum(axis=1), r)
        best = np.maximum(best, D)
    np.testing.assert_allclose(V, best, atol=1e-10)
    # a constant reward: every action ties, the lowest index wins
    _, pi0 = greedy_policy(mdp, np.ones(5))
    np.testing.assert_array_equal(pi0.argmax(axis=1), 0)


def test_evd_occupancies_sum_to_horizon():
    mdp = _random_mdp(np.random.default_rng(4))
    _, pi = greedy_policy(mdp, np.arange(6.0))
    assert discounted_occupancy(mdp, pi).sum() == pytest.approx(1 / (1 - GAMMA))


@pytest.mark.parametrize("kwargs, match", [
    (dict(policy="optimal"), r"policy must be one of \('soft', 'greedy'\)"),
    (dict(true_theta=np.ones(3)), r"true_theta must have shape \(4,\)"),
    (dict(learned_theta=np.array([np.nan, 0, 0, 0])), "learned_theta must be finite"),
    (dict(mdp="mdp"), "mdp must be a TabularMDP"),
])
def test_evd_errors(kwargs, match):
    mdp = _random_mdp(np.random.default_rng(5))
    args = dict(mdp=mdp, true_theta=np.ones(4), learned_theta=np.zeros(4))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        expected_value_difference(**args)


def test_evd_rejects_finite_horizon():
    P = np.full((2, 1, 2), 0.5)
    mdp = TabularMDP(P, np.eye(2), horizon=3)
    with pytest.raises(ValueError, match="EVD needs a discounted MDP"):
        expected_value_difference(mdp, np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match=r"reward must have shape \(2,\)"):
        greedy_policy(_two_state_mdp(), np.ones(3))


def test_normalised_reward_distance():
    rng = np.random.default_rng(6)
    S = 10
    F = np.column_stack([rng.normal(size=(S, 3)), np.ones(S)])   # bias column last
    theta = np.array([1.0, -2.0, 0.5, 0.0])
    assert normalised_reward_distance(F, theta, theta) == 0.0
    # invariant to positive scale and to a constant shift (bias weight)
    shifted = 3.0 * theta + np.array([0, 0, 0, 7.0])
    assert normalised_reward_distance(F, theta, shifted) == pytest.approx(0.0, abs=1e-12)
    # a negated reward: z_b = -z_a, ||2 z_a|| = 2 sqrt(S)
    assert normalised_reward_distance(F, theta, -theta) == pytest.approx(2 * np.sqrt(S))
    # constant rewards standardise to zeros
    const = np.array([0, 0, 0, 2.0])
    assert normalised_reward_distance(F, const, 5 * const) == 0.0
    assert normalised_reward_distance(F, theta, const) == pytest.approx(np.sqrt(S))
    # a hand case: r_a = (0, 1), r_b = (1, 0): z_a = (-1, 1), z_b = (1, -1), dist = 2 sqrt 2
    mdp = _two_state_mdp()
    assert normalised_reward_distance(mdp, [0, 1], [1, 0]) == pytest.approx(2 * np.sqrt(2))
    with pytest.raises(ValueError, match=r"theta_b must have shape \(4,\)"):
        normalised_reward_distance(F, theta, np.ones(2))
    with pytest.raises(ValueError, match=r"features must have shape \(S, d\)"):
        normalised_reward_distance(np.ones(3), theta, theta)
