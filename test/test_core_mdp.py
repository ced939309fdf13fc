"""Tests for elirl_ros.core.mdp: TabularMDP, demo validation, sampling."""

import numpy as np
import pytest
import scipy.sparse as sp

from elirl_ros.core.mdp import (TabularMDP, policy_transition, sample_demos,
                                sample_trajectories, validate_demos)


def random_P(rng, S, A, density=0.5):
    P = rng.random((S, A, S)) * (rng.random((S, A, S)) < density)
    P[:, :, 0] += 0.01
    return P / P.sum(axis=-1, keepdims=True)


@pytest.fixture
def small():
    rng = np.random.default_rng(0)
    S, A, d = 6, 3, 4
    return random_P(rng, S, A), rng.normal(size=(S, d))


# ---------------------------------------------------------------------- #
# construction
def test_dense_and_sparse_construction_agree(small):
    P, F = small
    S, A, _ = P.shape
    dense = TabularMDP(P, F, discount=0.9)
    sparse = TabularMDP(sp.csr_matrix(P.reshape(S * A, S)), F, discount=0.9)
    flat = TabularMDP(P.reshape(S * A, S), F, discount=0.9)
    coo = TabularMDP(sp.coo_array(P.reshape(S * A, S)), F, discount=0.9)
    for mdp in (dense, sparse, flat, coo):
        assert mdp.n_states == S and mdp.n_actions == A and mdp.n_features == F.shape[1]
        assert sp.isspmatrix_csr(mdp.P) and mdp.P.shape == (S * A, S)
        np.testing.assert_allclose(mdp.P.toarray(), P.reshape(S * A, S), rtol=0, atol=0)
        np.testing.assert_array_equal(mdp.features, F)
        assert mdp.discount == 0.9 and mdp.horizon is None and not mdp.is_finite_horizon
    np.testing.assert_allclose(dense.transition(2, 1), P[2, 1])
    np.testing.assert_allclose(dense.PT.toarray(), P.reshape(S * A, S).T)


def test_finite_horizon_properties(small):
    P, F = small
    mdp = TabularMDP(P, F, horizon=np.int64(5))
    assert mdp.horizon == 5 and mdp.discount is None and mdp.is_finite_horizon
    assert "horizon=5" in repr(mdp)


def test_inputs_are_copied_and_features_read_only(small):
    P, F = small
    mdp = TabularMDP(P, F, discount=0.5)
    F[0, 0] = 123.0
    P[0, 0, :] = 0.0
    assert mdp.features[0, 0] != 123.0
    assert abs(mdp.P[0].sum() - 1) < 1e-12
    with pytest.raises(ValueError):
        mdp.features[0, 0] = 1.0


def test_explicit_zeros_are_dropped():
    P = sp.csr_matrix((np.array([1.0, 0.0, 1.0, 1.0]), np.array([0, 1, 1, 0]),
                       np.array([0, 2, 3, 4])), shape=(3, 3)).toarray()
    # 3 states, 1 action: rows are already (S*A, S)
    mdp = TabularMDP(sp.csr_matrix(P), np.eye(3), discount=0.9)
    assert mdp.P.nnz == 3


def test_from_triples_sums_duplicates(small):
    P, F = small
    S, A, _ = P.shape
    flat = P.reshape(S * A, S)
    rows, cols = np.nonzero(flat)
    probs = flat[rows, cols]
    # split every entry into two halves: duplicates must be summed
    mdp = TabularMDP.from_triples(S, A, np.r_[rows, rows], np.r_[cols, cols],
                                  np.r_[probs / 2, probs / 2], F, horizon=3)
    np.testing.assert_allclose(mdp.P.toarray(), flat, atol=1e-15)
    assert mdp.horizon == 3


# ---------------------------------------------------------------------- #
# validation errors
@pytest.mark.parametrize("mutate, match", [
    (lambda P: P * 1.1, "sum to 1"),
    (lambda P: np.where(np.arange(P.size).reshape(P.shape) == 1, -0.1, P), "non-negative"),
    (lambda P: np.where(np.arange(P.size).reshape(P.shape) == 0, np.nan, P), "finite"),
    (lambda P: P[:, :, :-1], r"shape \(S, A, S\)"),
    (lambda P: P[None], r"shape \(S, A, S\) or \(S\*A, S\)"),
])
def test_bad_transitions_raise(small, mutate, match):
    P, F = small
    with pytest.raises(ValueError, match=match):
        TabularMDP(mutate(P.copy()), F, discount=0.9)


def test_row_sum_error_names_row(small):
    P, F = small
    P = P.copy()
    P[4, 2] *= 0.5
    with pytest.raises(ValueError, match=r"row 14 \(state 4, action 2\) sums to 0\.5"):
        TabularMDP(P, F, discount=0.9)


def test_sparse_shape_errors(small):
    P, F = small
    S, A, _ = P.shape
    flat = sp.csr_matrix(P.reshape(S * A, S))
    with pytest.raises(ValueError, match="features has 5 rows"):
        TabularMDP(flat, F[:5], discount=0.9)
    with pytest.raises(ValueError, match="S\\*A rows for S=6 states; got 17 rows"):
        TabularMDP(flat[:17], F, discount=0.9)


@pytest.mark.parametrize("features, match", [
    (np.ones(6), r"shape \(S, d\)"),
    (np.ones((6, 0)), "at least one"),
    (np.full((6, 2), np.inf), "finite"),
    ([["a", "b"]] * 6, "numeric"),
])
def test_bad_features_raise(small, features, match):
    P, _ = small
    with pytest.raises(ValueError, match=match):
        TabularMDP(P, features, discount=0.9)


@pytest.mark.parametrize("kwargs, match", [
    ({}, "exactly one of discount and horizon"),
    (dict(discount=0.9, horizon=3), "exactly one of discount and horizon"),
    (dict(discount=1.0), r"0 < discount < 1; got 1\.0"),
    (dict(discount=0.0), r"0 < discount < 1; got 0\.0"),
    (dict(discount="0.9"), "discount must be a float"),
    (dict(horizon=0), "horizon must be an integer >= 1; got 0"),
    (dict(horizon=2.5), "horizon must be an integer >= 1; got 2.5"),
    (dict(horizon=True), "horizon must be an integer >= 1; got True"),
])
def test_bad_time_raises(small, kwargs, match):
    P, F = small
    with pytest.raises(ValueError, match=match):
        TabularMDP(P, F, **kwargs)


def test_from_triples_errors(small):
    _, F = small
    with pytest.raises(ValueError, match=(r"rows must lie in \[0, n_states\*n_actions\) = "
                                          r"\[0, 12\); got row 12")):
        TabularMDP.from_triples(6, 2, [12], [0], [1.0], F, discount=0.9)
    with pytest.raises(ValueError,
                       match=r"cols must lie in \[0, n_states\) = \[0, 6\); got col -1"):
        TabularMDP.from_triples(6, 2, [0], [-1], [1.0], F, discount=0.9)
    with pytest.raises(ValueError, match="same length; got 2, 1 and 1"):
        TabularMDP.from_triples(6, 2, [0, 1], [0], [1.0], F, discount=0.9)
    with pytest.raises(ValueError, match="rows must be integers"):
        TabularMDP.from_triples(6, 2, [0.5], [0], [1.0], F, discount=0.9)
    with pytest.raises(ValueError, match="n_actions must be an integer >= 1; got 0"):
        TabularMDP.from_triples(6, 0, [], [], [], F, discount=0.9)
    # rows not covered at all sum to 0
    with pytest.raises(ValueError, match="sum to 1"):
        TabularMDP.from_triples(6, 2, [0], [0], [1.0], F, discount=0.9)


# ---------------------------------------------------------------------- #
# demonstrations
def test_validate_demos_canonical(small):
    P, F = small
    mdp = TabularMDP(P, F, discount=0.9)
    demos = [([0, 1, 5], np.array([2, 0, 1], dtype=np.int32)), (np.array([3]), (1,))]
    out = validate_demos(mdp, demos)
    assert isinstance(out, list) and len(out) == 2
    for (s, a), (s0, a0) in zip(out, demos):
        assert s.dtype == np.int64 and a.dtype == np.int64
        np.testing.assert_array_equal(s, s0)
        np.testing.assert_array_equal(a, a0)
    assert isinstance(out[0], tuple)
    # generators are accepted too
    assert len(validate_demos(mdp, (d for d in demos))) == 2


@pytest.mark.parametrize("demos, match", [
    ([], "demos is empty"),
    ([([0], [0]), ([], [])], "demo 1 is empty"),
    ([([0, 1], [0])],
     "demo 0: states and actions must have equal lengths; got 2 states and 1 actions"),
    ([([0], [0]), ([6], [0])],
     r"demo 1: states\[0\] = 6 is out of range; expected 0 <= state < 6"),
    ([([0, -1], [0, 0])], r"demo 0: states\[1\] = -1 is out of range"),
    ([([0, 1], [0, 3])],
     r"demo 0: actions\[1\] = 3 is out of range; expected 0 <= action < 3"),
    ([([0.0, 1.0], [0, 0])], "demo 0: states must be integers; got dtype float64"),
    ([([True], [0])], "demo 0: states must be integers; got dtype bool"),
    ([([[0]], [[0]])], r"demo 0: states must be 1-D; got shape \(1, 1\)"),
    ([(0, 1, 2)], r"demo 0 must be a \(states, actions\) pair"),
    (5, "demos must be a sequence"),
])
def test_validate_demos_errors(small, demos, match):
    P, F = small
    mdp = TabularMDP(P, F, discount=0.9)
    with pytest.raises(ValueError, match=match):
        validate_demos(mdp, demos)


def test_validate_demos_horizon(small):
    P, F = small
    mdp = TabularMDP(P, F, horizon=3)
    validate_demos(mdp, [([0, 1, 2], [0, 0, 0])])
    with pytest.raises(ValueError, match="demo 0 has 4 steps, longer than the horizon H=3"):
        validate_demos(mdp, [([0, 1, 2, 3], [0, 0, 0, 0])])
    with pytest.raises(ValueError, match="mdp must be a TabularMDP"):
        validate_demos("mdp", [([0], [0])])


# ---------------------------------------------------------------------- #
# policies and sampling
def test_policy_transition(small):
    P, F = small
    mdp = TabularMDP(P, F, discount=0.9)
    rng = np.random.default_rng(1)
    pi = rng.random((6, 3))
    pi /= pi.sum(1, keepdims=True)
    np.testing.assert_allclose(policy_transition(mdp, pi).toarray(),
                               np.einsum("sa,sat->st", pi, P), atol=1e-15)
    with pytest.raises(ValueError, match=r"pi must have shape \(6, 3\); got shape \(3, 6\)"):
        policy_transition(mdp, pi.T)


def test_sample_trajectories_distribution(small):
    P, F = small
    S, A, _ = P.shape
    mdp = TabularMDP(sp.csr_matrix(P.reshape(S * A, S)), F, discount=0.9)
    pi = np.random.default_rng(2).random((S, A))
    pi /= pi.sum(1, keepdims=True)
    n = 40000
    states, actions = sample_trajectories(mdp, pi, n, 1, rng=3, start=2)
    assert states.shape == (n, 2) and actions.shape == (n, 1)
    assert np.all(states[:, 0] == 2)
    # joint frequency of (a, s') after s = 2 against pi(a|2) P(s'|2, a)
    expected = pi[2][:, None] * P[2]
    counts = np.zeros((A, S))
    np.add.at(counts, (actions[:, 0], states[:, 1]), 1)
    freq = counts / n
    se = np.sqrt(expected * (1 - expected) / n)
    assert np.all(np.abs(freq - expected) <= 5 * se + 1e-12)
    # deterministic given the seed
    again = sample_trajectories(mdp, pi, n, 1, rng=3, start=2)
    np.testing.assert_array_equal(again[0], states)


def test_sample_trajectories_time_indexed_and_uniform_start(small):
    P, F = small
    mdp = TabularMDP(P, F, horizon=4)
    pi = np.zeros((4, 6, 3))
    pi[:, :, 0] = 1.0
    pi[2, :, :] = [0, 0, 1]   # at t = 2 always action 2
    states, actions = sample_trajectories(mdp, pi, 3000, 4, np.random.default_rng(4))
    assert np.all(actions[:, [0, 1, 3]] == 0) and np.all(actions[:, 2] == 2)
    counts = np.bincount(states[:, 0], minlength=6)
    assert counts.min() > 3000 / 6 - 5 * np.sqrt(3000 / 6)
    with pytest.raises(ValueError, match="length 5 exceeds the policy's horizon 4"):
        sample_trajectories(mdp, pi, 2, 5, 0)


def test_sample_demos_roundtrip(small):
    P, F = small
    mdp = TabularMDP(P, F, discount=0.9)
    pi = np.full((6, 3), 1 / 3)
    p0 = np.array([0.5, 0.5, 0, 0, 0, 0])
    demos = sample_demos(mdp, pi, 5, 7, np.random.default_rng(0), start=p0)
    assert len(demos) == 5
    assert all(s.shape == (7,) and a.shape == (7,) and s[0] in (0, 1) for s, a in demos)
    assert len(validate_demos(mdp, demos)) == 5
    with pytest.raises(ValueError, match="start must be a state index or a distribution"):
        sample_demos(mdp, pi, 2, 3, 0, start=np.ones(6))
    with pytest.raises(ValueError, match="start state must lie in"):
        sample_demos(mdp, pi, 2, 3, 0, start=6)
    with pytest.raises(ValueError, match="length must be an integer >= 1; got 0"):
        sample_demos(mdp, pi, 2, 0, 0)


def test_one_sampler_serves_demos_trajectories_and_domains(small):
    from elirl_ros.domains.common import sample_trajectories as domain_sampler
    P, F = small
    S, A, _ = P.shape
    mdp = TabularMDP(P, F, discount=0.9)
    pi = np.random.default_rng(1).dirichlet(np.ones(A), size=S)
    for start in (None, 3, np.array([5, 0, 2, 2]), np.full(S, 1 / S)):
        demos = sample_demos(mdp, pi, 4, 6, 9, start=start)
        # the same draws from the transitions alone (sparse rows) and the domain API
        again = sample_demos(mdp.P, pi, 4, 6, np.random.default_rng(9), start=start)
        dom = domain_sampler(P, pi, 4, 6, 9, start=start)
        # with the final states: one more draw at the very end, nothing else changes
        states, actions = sample_trajectories(mdp, pi, 4, 6, 9, start=start)
        assert states.shape == (4, 7) and actions.shape == (4, 6)
        for i, (s, a) in enumerate(demos):
            assert s.dtype == a.dtype == np.int64 and s.shape == a.shape == (6,)
            for other in (again[i], dom[i], (states[i, :-1], actions[i])):
                np.testing.assert_array_equal(other[0], s)
                np.testing.assert_array_equal(other[1], a)
        if start is not None and np.ndim(start) == 0:
            assert np.all(states[:, 0] == start)
        elif start is not None and start.dtype.kind == 'i':
            np.testing.assert_array_equal(states[:, 0], start)
    assert sample_demos(mdp, pi, 0, 3, 0) == []
    states, actions = sample_trajectories(mdp, pi, 3, 0, 0, start=1)
    assert states.tolist() == [[1], [1], [1]] and actions.shape == (3, 0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_demos=-1), "n_demos must be an integer >= 0; got -1"),
    (dict(pi=np.full((6, 3), 0.5)), "rows summing to 1"),
    (dict(pi=np.full((3, 6), 1 / 6)), r"pi must have shape \(S, A\) = \(6, 3\)"),
    (dict(start=np.array([0, 6])), "integer start must be n=2 states in"),
    (dict(mdp=np.zeros((18, 6))), "mdp must be a TabularMDP or a sparse matrix"),
])
def test_sample_demos_errors(small, kwargs, match):
    P, F = small
    args = dict(mdp=TabularMDP(P, F, discount=0.9), pi=np.full((6, 3), 1 / 3), n_demos=2,
                length=3, rng=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sample_demos(**args)
