"""
Evaluation metrics: expected value difference (spec 6.5) and reward distance (spec 6.6).

Both work on discounted :class:`~elirl_ros.core.mdp.TabularMDP` tasks with
state rewards ``r = F @ theta``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elirl_ros.core.maxent import discounted_occupancy, soft_policy
from elirl_ros.core.mdp import TabularMDP, policy_transition

__all__ = [
    "expected_value_difference",
    "greedy_policy",
    "normalised_reward_distance",
]

_POLICIES = ("soft", "greedy")


def _check_discounted(mdp):
    if not isinstance(mdp, TabularMDP):
        raise ValueError(f"mdp must be a TabularMDP; got {type(mdp).__name__}")
    if mdp.discount is None:
        raise ValueError(
            f"EVD needs a discounted MDP; got horizon={mdp.horizon} and discount=None")


def _check_theta(name, theta, d):
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (d,):
        raise ValueError(f"{name} must have shape ({d},); got shape {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"{name} must be finite; got {theta}")
    return theta


def greedy_policy(mdp: TabularMDP, reward, tol: float = 1e-12, max_iter: int = 10_000):
    """
    Optimal deterministic policy for a state reward (standard value iteration).

    ``Q(s, a) = r(s) + gamma sum_s' P(s'|s, a) V(s')``, ``V = max_a Q`` from
    ``V = 0`` until ``max|dV| < tol (1 + max|V|)``; then policy iteration (exact
    sparse policy evaluation, improvement) until the policy is stable, so the
    result is optimal to round-off. Ties are broken deterministically: the
    lowest action index whose Q is within ``1e-10 (1 + max|Q|)`` of the maximum.

    Parameters
    ----------
    mdp : TabularMDP
        Discounted.
    reward : ndarray of shape (S,)
        State reward ``r(s)``.
    tol : float
        Relative tolerance of the value iteration stage.
    max_iter : int
        Most value iteration sweeps.

    Returns
    -------
    V : ndarray of shape (S,)
        Value of the returned policy.
    pi : ndarray of shape (S, A)
        One-hot rows.

    """
    _check_discounted(mdp)
    S, A, gamma = mdp.n_states, mdp.n_actions, mdp.discount
    r = np.asarray(reward, dtype=float)
    if r.shape != (S,):
        raise ValueError(f"reward must have shape ({S},); got shape {r.shape}")
    P = mdp.P
    V = np.zeros(S)
    for _ in range(max_iter):
        V_new = (r[:, None] + gamma * (P @ V).reshape(S, A)).max(axis=1)
        done = np.max(np.abs(V_new - V)) < tol * (1.0 + np.max(np.abs(V_new)))
        V = V_new
        if done:
            break

    def improve(V):
        Q = r[:, None] + gamma * (P @ V).reshape(S, A)
        slack = 1e-10 * (1.0 + np.max(np.abs(Q)))
        return np.argmax(Q >= Q.max(axis=1, keepdims=True) - slack, axis=1)

    actions = improve(V)
    identity = sp.identity(S, format="csc")
    for _ in range(100):
        pi = np.zeros((S, A))
        pi[np.arange(S), actions] = 1.0
        V = np.asarray(spla.spsolve(
            (identity - gamma * policy_transition(mdp, pi)).tocsc(), r)).ravel()
        new_actions = improve(V)
        if np.array_equal(new_actions, actions):
            break
        actions = new_actions
    return V, pi


def expected_value_difference(mdp: TabularMDP, true_theta, learned_theta,
                              policy: str = "soft") -> float:
    """
    Compute the expected value difference (spec 6.5).

    ``EVD = sum_s D*(s) r_true(s) - sum_s D_hat(s) r_true(s)`` with
    ``r_true = F @ true_theta`` and D*, D_hat the discounted state occupancies
    (uniform start ``1/S``, each summing to ``1/(1 - gamma)``;
    :func:`elirl_ros.core.maxent.discounted_occupancy`) of the policies
    optimal for ``true_theta`` and ``learned_theta``:

    * ``policy="soft"``: the soft-optimal policies
      (:func:`elirl_ros.core.maxent.soft_policy`). Can be negative: a learned
      reward ``c * true_theta`` with ``c > 1`` gives a more deterministic policy
      that collects more true reward.
    * ``policy="greedy"``: the optimal deterministic policies
      (:func:`greedy_policy`); then ``EVD >= 0`` (up to round-off).

    Parameters
    ----------
    mdp : TabularMDP
        Discounted; the task's MDP (the training layout or a transfer instance).
    true_theta, learned_theta : ndarray of shape (d,)
        True and learned reward weights.
    policy : {"soft", "greedy"}
        Which optimal policies to compare (see above).

    Returns
    -------
    float

    """
    _check_discounted(mdp)
    if policy not in _POLICIES:
        raise ValueError(f"policy must be one of {_POLICIES}; got policy={policy!r}")
    d = mdp.n_features
    true_theta = _check_theta("true_theta", true_theta, d)
    learned_theta = _check_theta("learned_theta", learned_theta, d)
    r_true = mdp.features @ true_theta
    if policy == "soft":
        pi_true = soft_policy(mdp, true_theta)
        pi_learned = soft_policy(mdp, learned_theta)
    else:
        pi_true = greedy_policy(mdp, r_true)[1]
        pi_learned = greedy_policy(mdp, mdp.features @ learned_theta)[1]
    D_true = discounted_occupancy(mdp, pi_true)
    D_learned = discounted_occupancy(mdp, pi_learned)
    return float(D_true @ r_true - D_learned @ r_true)


def _normalise(r, constant_tol=1e-12):
    centred = r - r.mean()
    std = np.sqrt(np.mean(centred * centred))
    if std <= constant_tol * max(1.0, float(np.max(np.abs(r)))):
        return np.zeros_like(r)
    return centred / std


def normalised_reward_distance(mdp_or_features, theta_a, theta_b) -> float:
    """
    Distance between two rewards after standardisation (spec 6.6).

    Each reward ``r = F @ theta`` over the states is centred and scaled to unit
    (population) standard deviation, ``z = (r - mean(r)) / std(r)``; the result is
    ``||z_a - z_b||_2`` (at most ``2 sqrt(S)``). A constant reward (std at most
    ``1e-12 max(1, max|r|)``) carries no preference between states and is
    standardised to all zeros, so two constant rewards are at distance 0 and a
    constant and a non-constant one at ``sqrt(S)``.

    Parameters
    ----------
    mdp_or_features : TabularMDP or ndarray of shape (S, d)
        The MDP or its state features ``F``.
    theta_a, theta_b : ndarray of shape (d,)
        The two reward weight vectors.

    Returns
    -------
    float

    """
    if isinstance(mdp_or_features, TabularMDP):
        F = mdp_or_features.features
    else:
        F = np.asarray(mdp_or_features, dtype=float)
        if F.ndim != 2:
            raise ValueError(f"features must have shape (S, d); got shape {F.shape}")
    d = F.shape[1]
    za = _normalise(F @ _check_theta("theta_a", theta_a, d))
    zb = _normalise(F @ _check_theta("theta_b", theta_b, d))
    return float(np.linalg.norm(za - zb))
