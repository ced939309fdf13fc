"""
Batched expected value difference (spec 6.5) for the experiments.

:func:`elirl_ros.eval.expected_value_difference` evaluates one learned reward
at a time and recomputes the true reward's policy each call. The protocol needs
the EVD of tens of rewards per task, so :class:`TaskEvaluator` caches the true
reward's value and evaluates many learned rewards on one MDP at once: value
iteration runs on a value matrix ``V[s, r]`` (one sparse product per sweep for
all rewards) and policy evaluation likewise. The result equals
``expected_value_difference`` (checked in ``test/test_experiments_protocol.py``).

EVD (spec 6.5): ``Σ_s D*(s) r(s) − Σ_s D̂(s) r(s)`` with discounted occupancies
from the uniform start (each sums to 1/(1−γ)); ``policy="soft"`` uses the
soft-optimal policies (logsumexp backup), ``policy="greedy"`` the optimal
deterministic ones.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


__all__ = ["TaskEvaluator", "batched_policies", "batched_policy_values"]

DENSE_MAX_STATES = 128    # batched dense solves below this size, sparse sweeps above
GREEDY_TIE_RTOL = 1e-10   # as elirl_ros.eval.greedy_policy


def _lse_actions(Q):
    """log-sum-exp over axis 1 of Q (S, A, R), stable."""
    top = Q.max(axis=1)
    return top + np.log(np.exp(Q - top[:, None, :]).sum(axis=1))


def _check_mdp(mdp):
    if mdp.discount is None:
        raise ValueError(
            "EVD here needs a discounted MDP (spec 6.5); got discount=None, "
            f"horizon={mdp.horizon!r}")


def batched_policies(mdp, rewards, policy="soft", tol=1e-12, max_iter=100000):
    """
    Soft-optimal or greedy policies of many rewards on one discounted MDP.

    Parameters
    ----------
    mdp : TabularMDP
        Discounted MDP, ``mdp.P`` CSR of shape (S*A, S).
    rewards : ndarray of shape (S, R)
        State rewards, one column per reward.
    policy : {"soft", "greedy"}
        Soft-optimal (logsumexp backup) or optimal deterministic policies.
    tol : float
        Stop when ``max |ΔV| < tol``.
    max_iter : int
        Sweep cap.

    Returns
    -------
    pi : ndarray of shape (S, A, R)
        ``pi[s, a, r]``; greedy policies are one-hot (ties as in
        :func:`elirl_ros.eval.greedy_policy`: the lowest action index whose Q
        is within ``1e-10 (1 + max|Q|)`` of the state's maximum).

    """
    _check_mdp(mdp)
    if policy not in ("soft", "greedy"):
        raise ValueError(f"policy must be 'soft' or 'greedy'; got policy={policy!r}")
    rewards = np.asarray(rewards, dtype=float)
    S, A = mdp.n_states, mdp.n_actions
    if rewards.ndim != 2 or rewards.shape[0] != S:
        raise ValueError(f"rewards must have shape ({S}, R); got shape {rewards.shape}")
    P = sp.csr_matrix(mdp.P)
    gamma = float(mdp.discount)
    R = rewards.shape[1]
    if S <= DENSE_MAX_STATES:
        return _dense_policy_iteration(P.toarray().reshape(S, A, S), rewards, gamma, policy,
                                       tol)
    V = np.zeros((S, R))
    for _ in range(max_iter):
        Q = rewards[:, None, :] + gamma * (P @ V).reshape(S, A, R)
        V_new = _lse_actions(Q) if policy == "soft" else Q.max(axis=1)
        delta = np.max(np.abs(V_new - V)) if V.size else 0.0
        V = V_new
        if delta < tol:
            break
    Q = rewards[:, None, :] + gamma * (P @ V).reshape(S, A, R)
    if policy == "soft":
        return np.exp(Q - _lse_actions(Q)[:, None, :])
    return _greedy_from_q(Q)


def _greedy_from_q(Q):
    """One-hot greedy policies (S, A, R) from Q (S, A, R), ties as greedy_policy."""
    S, A, R = Q.shape
    top = Q.max(axis=1, keepdims=True)
    slack = GREEDY_TIE_RTOL * (1.0 + np.abs(Q).max(axis=(0, 1)))       # (R,)
    near = Q >= top - slack[None, None, :]
    first = np.argmax(near, axis=1)                     # (S, R)
    pi = np.zeros((S, A, R))
    np.put_along_axis(pi, first[:, None, :], 1.0, axis=1)
    return pi


def _dense_policy_iteration(P, rewards, gamma, policy, tol, max_iter=1000):
    """
    Batched (soft) policy iteration with dense solves, for small MDPs.

    Soft: ``pi = softmax(Q)``, ``V = (I − γ P_pi)⁻¹ (r − Σ_a pi log pi)``
    (Newton's method on the soft Bellman equation, globally convergent);
    greedy: standard policy iteration. Same fixed points as the sweeps.
    """
    S, A, _ = P.shape
    R = rewards.shape[1]
    eye = np.eye(S)
    V = np.zeros((S, R))
    actions = None
    for _ in range(max_iter):
        Q = rewards[:, None, :] + gamma * np.einsum("sat,tr->sar", P, V)
        if policy == "soft":
            logpi = Q - _lse_actions(Q)[:, None, :]
            pi = np.exp(logpi)
            source = rewards - np.einsum("sar,sar->sr", pi, logpi)
        else:
            pi = _greedy_from_q(Q)
            new_actions = np.argmax(pi, axis=1)
            if actions is not None and np.array_equal(new_actions, actions):
                return pi
            actions = new_actions
            source = rewards
        P_pi = np.einsum("sar,sat->rst", pi, P)                        # (R, S, S)
        V_new = np.linalg.solve(eye[None] - gamma * P_pi, source.T[:, :, None])[:, :, 0].T
        delta = np.max(np.abs(V_new - V))
        V = V_new
        if policy == "soft" and delta < max(tol, 1e-12 * (1.0 + np.max(np.abs(V)))):
            Q = rewards[:, None, :] + gamma * np.einsum("sat,tr->sar", P, V)
            return np.exp(Q - _lse_actions(Q)[:, None, :])
    raise FloatingPointError(f"policy iteration did not converge in {max_iter} steps")


def batched_policy_values(mdp, pi, reward, start=None, tol=1e-12, max_iter=100000):
    """
    ``Σ_s D_π(s) r(s)`` for many policies: value of each policy under ``reward``.

    Parameters
    ----------
    mdp : TabularMDP
        Discounted MDP.
    pi : ndarray of shape (S, A, R)
        Policies ``pi[s, a, r]``.
    reward : ndarray of shape (S,)
        The reward the policies are scored on (the true one).
    start : ndarray of shape (S,), optional
        Start distribution (default uniform 1/S).
    tol : float
        Policy evaluation tolerance (sparse sweeps on larger MDPs).
    max_iter : int
        Sweep cap.

    Returns
    -------
    ndarray of shape (R,)
        ``startᵀ V^π`` where ``V^π = r + γ P_π V^π`` (iterative policy
        evaluation, batched; equals ``Σ_s D(s) r(s)``).

    """
    _check_mdp(mdp)
    S, A = mdp.n_states, mdp.n_actions
    P = sp.csr_matrix(mdp.P)
    gamma = float(mdp.discount)
    reward = np.asarray(reward, dtype=float)
    start = np.full(S, 1.0 / S) if start is None else np.asarray(start, dtype=float)
    R = pi.shape[2]
    if S <= DENSE_MAX_STATES:
        P_pi = np.einsum("sar,sat->rst", pi, P.toarray().reshape(S, A, S))
        b = np.broadcast_to(reward, (R, S))[:, :, None]
        V = np.linalg.solve(np.eye(S)[None] - gamma * P_pi, b)[:, :, 0]
        return V @ start
    V = np.zeros((S, R))
    for _ in range(max_iter):
        V_new = reward[:, None] + gamma * np.einsum(
            "sar,sar->sr", pi, (P @ V).reshape(S, A, R))
        delta = np.max(np.abs(V_new - V)) if V.size else 0.0
        V = V_new
        if delta < tol:
            break
    return start @ V


class TaskEvaluator:
    """
    EVD of learned rewards on one task instance (cached true-reward values).

    Parameters
    ----------
    mdp : TabularMDP
        Discounted task MDP; ``mdp.features`` (S, d).
    theta_true : ndarray of shape (d,)
        True reward weights.
    tol : float
        Value iteration / policy evaluation tolerance.

    """

    def __init__(self, mdp, theta_true, tol=1e-12):
        _check_mdp(mdp)
        self.mdp = mdp
        self.features = np.asarray(mdp.features, dtype=float)
        self.theta_true = np.asarray(theta_true, dtype=float)
        if self.theta_true.shape != (self.features.shape[1],):
            raise ValueError(
                f"theta_true must have shape ({self.features.shape[1]},); got shape "
                f"{self.theta_true.shape}")
        self.r_true = self.features @ self.theta_true
        self.tol = tol
        self._optimal = {}

    def values(self, thetas, policy="soft"):
        """True-reward value ``Σ D̂ r_true`` of the policies of rewards (R, d) → (R,)."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        if thetas.shape[1] != self.features.shape[1]:
            raise ValueError(
                f"thetas must have shape (R, {self.features.shape[1]}); got shape "
                f"{thetas.shape}")
        rewards = self.features @ thetas.T
        pi = batched_policies(self.mdp, rewards, policy, tol=self.tol)
        return batched_policy_values(self.mdp, pi, self.r_true, tol=self.tol)

    def optimal_value(self, policy="soft"):
        """Value of the true reward's own (soft or greedy) optimal policy."""
        if policy not in self._optimal:
            self._optimal[policy] = float(self.values(self.theta_true[None], policy)[0])
        return self._optimal[policy]

    def evd(self, thetas, policy="soft"):
        """EVD (spec 6.5) of learned rewards ``thetas`` (R, d) → (R,)."""
        return self.optimal_value(policy) - self.values(thetas, policy)
