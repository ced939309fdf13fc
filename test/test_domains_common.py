"""Tests for elirl_ros.domains.common: Task record, slip transitions, sampling."""

import numpy as np
import pytest
import scipy.sparse as sp

from elirl_ros.core.mdp import TabularMDP
from elirl_ros.domains.common import Task, sample_trajectories, slip_transitions, transition_csr


def _random_mdp(rng, S=4, A=3, d=3):
    P = rng.random((S, A, S)) * (rng.random((S, A, S)) < 0.7)
    P[:, :, 0] += 1e-3
    P /= P.sum(axis=2, keepdims=True)
    return TabularMDP(P, rng.normal(size=(S, d)), discount=0.9)


def _random_policy(rng, S, A):
    pi = rng.random((S, A)) + 0.05
    return pi / pi.sum(axis=1, keepdims=True)


# ---------------------------------------------------------------- slip_transitions
def test_slip_transitions_probabilities_and_duplicates():
    # 2 states, 3 actions; in state 0 actions 0 and 1 both lead to state 0
    succ = np.array([[0, 0, 1], [1, 0, 1]])
    P = slip_transitions(succ, p_intended=0.6)
    dense = P.toarray().reshape(2, 3, 2)
    other = 0.2
    assert dense[0, 0, 0] == pytest.approx(0.6 + other)   # intended 0, slip to 1 (also 0)
    assert dense[0, 0, 1] == pytest.approx(other)
    assert dense[0, 2, 1] == pytest.approx(0.6)
    assert dense[1, 1, 0] == pytest.approx(0.6)
    np.testing.assert_allclose(dense.sum(axis=2), 1.0, atol=1e-15)


def test_slip_transitions_errors():
    with pytest.raises(ValueError, match="p_intended must be in"):
        slip_transitions(np.zeros((2, 2), dtype=int), p_intended=1.5)
    with pytest.raises(ValueError, match="integer array of shape"):
        slip_transitions(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="at least 2 actions"):
        slip_transitions(np.zeros((2, 1), dtype=int))


def test_transition_csr_accepts_dense_sparse_and_mdp():
    rng = np.random.default_rng(0)
    mdp = _random_mdp(rng)
    dense = mdp.P.toarray().reshape(4, 3, 4)
    for P in (mdp, dense, sp.coo_matrix(mdp.P)):
        np.testing.assert_array_equal(transition_csr(P).toarray(), mdp.P.toarray())
    with pytest.raises(ValueError, match=r"dense P must have shape \(S, A, S\)"):
        transition_csr(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="sparse P must have shape"):
        transition_csr(mdp.P, n_states=5, n_actions=3)


# ---------------------------------------------------------------- Task
def test_task_is_immutable_and_validated():
    rng = np.random.default_rng(1)
    mdp = _random_mdp(rng)
    task = Task("t", mdp, np.ones(3), [(np.array([0, 1]), np.array([2, 0]))], {"a": 1})
    assert task.demos[0][0].dtype == np.int64
    assert not task.theta_true.flags.writeable
    assert not task.demos[0][1].flags.writeable
    meta = Task("t", mdp, np.ones(3), [], {"layout": np.arange(3)}).meta
    assert not meta["layout"].flags.writeable
    np.testing.assert_allclose(task.reward, mdp.features @ np.ones(3))
    with pytest.raises(AttributeError):
        task.task_id = "u"


@pytest.mark.parametrize("kwargs, match", [
    (dict(task_id=""), "task_id must be a non-empty str"),
    (dict(theta_true=np.ones(4)), r"theta_true must have shape \(3,\)"),
    (dict(demos=[(np.array([0, 1]), np.array([0]))]), "equal length"),
    (dict(demos=[(np.array([0.0]), np.array([0]))]), "states must be integers"),
    (dict(demos=[(np.array([4]), np.array([0]))]), r"states must lie in \[0, 4\)"),
    (dict(demos=[(np.array([0]), np.array([3]))]), r"actions must lie in \[0, 3\)"),
    (dict(demos=[(np.array([0]),)]), "must be a \\(states, actions\\) pair"),
    (dict(mdp="mdp"), "mdp must be a TabularMDP"),
])
def test_task_errors(kwargs, match):
    mdp = _random_mdp(np.random.default_rng(2))
    args = dict(task_id="t", mdp=mdp, theta_true=np.zeros(3), demos=[], meta={})
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Task(**args)


# ---------------------------------------------------------------- sampling
def test_sample_trajectories_frequencies_match_policy_and_dynamics():
    rng = np.random.default_rng(3)
    S, A = 4, 3
    mdp = _random_mdp(rng, S, A)
    pi = _random_policy(rng, S, A)
    demos = sample_trajectories(mdp, pi, 40000, 3, np.random.default_rng(4))
    states = np.stack([d[0] for d in demos])
    actions = np.stack([d[1] for d in demos])
    assert states.shape == actions.shape == (40000, 3)
    # uniform start
    start_freq = np.bincount(states[:, 0], minlength=S) / 40000
    assert np.all(np.abs(start_freq - 1 / S) < 5 * np.sqrt(0.25 * 0.75 / 40000))
    # actions given states follow pi (all steps)
    counts = np.zeros((S, A))
    np.add.at(counts, (states.ravel(), actions.ravel()), 1)
    n_s = counts.sum(axis=1, keepdims=True)
    sigma = np.sqrt(pi * (1 - pi) / n_s)
    assert np.all(np.abs(counts / n_s - pi) < 5 * sigma + 5 / n_s)
    # next states given (s, a) follow P
    trans = np.zeros((S * A, S))
    np.add.at(trans, (states[:, :-1].ravel() * A + actions[:, :-1].ravel(),
                      states[:, 1:].ravel()), 1)
    n_sa = trans.sum(axis=1, keepdims=True)
    P = mdp.P.toarray()
    sigma = np.sqrt(P * (1 - P) / n_sa) + 1e-12
    assert np.all(np.abs(trans / n_sa - P) <= 5 * sigma + 5 / n_sa)
    assert np.all(trans[P == 0] == 0)


def test_sample_trajectories_is_deterministic_and_honours_start():
    rng = np.random.default_rng(5)
    mdp = _random_mdp(rng)
    pi = _random_policy(rng, 4, 3)
    a = sample_trajectories(mdp, pi, 7, 5, 11)
    b = sample_trajectories(mdp, pi, 7, 5, np.random.default_rng(11))
    for (sa, aa), (sb, ab) in zip(a, b):
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(aa, ab)
    fixed = sample_trajectories(mdp, pi, 3, 2, 0, start=np.array([2, 0, 3]))
    assert [d[0][0] for d in fixed] == [2, 0, 3]
    onehot = sample_trajectories(mdp, pi, 50, 1, 0, start=np.array([0.0, 0.0, 1.0, 0.0]))
    assert all(d[0][0] == 2 for d in onehot)
    assert sample_trajectories(mdp, pi, 0, 3, 0) == []


@pytest.mark.parametrize("kwargs, match", [
    (dict(pi=np.full((4, 2), 0.5)), r"pi must have shape \(S, A\)"),
    (dict(pi=np.full((4, 3), 0.5)), "rows summing to 1"),
    (dict(n=-1), "n must be a non-negative integer"),
    (dict(length=0), "length must be a positive integer"),
    (dict(start=np.array([0, 9])), "integer start must be n=2 states"),
    (dict(start=np.array([0.5, 0.6, 0.0, 0.0])), "start distribution must be"),
])
def test_sample_trajectories_errors(kwargs, match):
    mdp = _random_mdp(np.random.default_rng(6))
    args = dict(mdp=mdp, pi=np.full((4, 3), 1 / 3), n=2, length=3, rng=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sample_trajectories(**args)
