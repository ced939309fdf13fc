"""Tests for elirl_ros.domains.objectworld (spec 6.1, 6.3)."""

import time

import numpy as np
import pytest

from elirl_ros.core.maxent import soft_policy
from elirl_ros.domains.objectworld import (REWARD_DELTA, feature_index, grid_successors,
                                           objectworld_features, objectworld_layout,
                                           objectworld_reward_weights, objectworld_task,
                                           objectworld_tasks, objectworld_theta,
                                           objectworld_transfer_task,
                                           objectworld_transfer_tasks, small_objectworld_tasks)


def _brute_force_features(outer, inner, n, c1, c2):
    """Loop-over-everything reference: 1[dist(s, nearest colour c) < delta] + bias."""
    C = c1 + c2
    F = np.zeros((n * n, C * (n - 1) + 1))
    for s in range(n * n):
        y, x = divmod(s, n)
        for c in range(C):
            mask = (outer == c) if c < c1 else (inner == c - c1)
            best = np.sqrt(2 * n * n)
            for o in np.flatnonzero(mask):
                oy, ox = divmod(o, n)
                best = min(best, np.sqrt((ox - x) ** 2 + (oy - y) ** 2))
            for delta in range(1, n):
                F[s, (delta - 1) * C + c] = best < delta
        F[s, -1] = 1.0
    return F


def _tasks_equal(a, b):
    np.testing.assert_array_equal(a.mdp.features, b.mdp.features)
    np.testing.assert_array_equal(a.mdp.P.toarray(), b.mdp.P.toarray())
    np.testing.assert_array_equal(a.theta_true, b.theta_true)
    assert len(a.demos) == len(b.demos)
    for (sa, aa), (sb, ab) in zip(a.demos, b.demos):
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(aa, ab)


def test_grid_successors_clamp_at_edges():
    succ = grid_successors(3)          # s = y * 3 + x
    np.testing.assert_array_equal(succ[0], [0, 3, 1, 0, 0])    # corner (0, 0)
    np.testing.assert_array_equal(succ[4], [4, 7, 5, 1, 3])    # centre
    np.testing.assert_array_equal(succ[8], [8, 8, 8, 5, 7])    # corner (2, 2)


def test_transitions_slip_probabilities():
    task = objectworld_task("t", 0, size=5, n_demos=0)
    P = task.mdp.P.toarray().reshape(25, 5, 25)
    np.testing.assert_allclose(P.sum(axis=2), 1.0, atol=1e-14)
    s = 2 * 5 + 2                              # interior cell (2, 2)
    assert P[s, 2, s + 1] == pytest.approx(0.7)      # intended +x
    assert P[s, 2, s] == pytest.approx(0.075)        # slip: stay
    assert P[s, 2, s + 5] == pytest.approx(0.075)    # slip: +y
    assert P[0, 0, 0] == pytest.approx(0.7 + 2 * 0.075)   # stay, -y and -x clamp
    assert task.mdp.discount == 0.9
    assert task.mdp.n_actions == 5


def test_layout_rounds_and_colours():
    outer, inner = objectworld_layout(32, 5, 2, np.random.default_rng(0))
    placed = outer >= 0
    np.testing.assert_array_equal(placed, inner >= 0)
    assert set(np.unique(outer[placed])) <= set(range(5))
    assert set(np.unique(inner[placed])) <= {0, 1}
    # about 1024 * (1 - 0.95 * 0.95 * 0.975) ~ 125 objects
    counts = [int((objectworld_layout(32, 5, 2, seed)[0] >= 0).sum()) for seed in range(20)]
    assert 100 < np.mean(counts) < 150
    # every colour is placed at 0.025 per still-empty cell: two colours at 0.05 in a
    # round, the odd last colour alone at 0.025 (round r sees ~0.95**r empty cells)
    total = np.zeros(5)
    for seed in range(40):
        o = objectworld_layout(32, 5, 2, seed)[0]
        total += np.bincount(o[o >= 0], minlength=5)
    expected = 40 * 1024 * 0.025 * 0.95 ** np.array([0, 0, 1, 1, 2])
    np.testing.assert_allclose(total, expected, rtol=0.1)


def test_features_match_brute_force():
    rng = np.random.default_rng(1)
    n, c1, c2 = 7, 3, 2
    outer, inner = objectworld_layout(n, c1, c2, rng)
    outer[5], inner[5] = 0, 1     # make sure some colour exists; colour 2 maybe absent
    F = objectworld_features(outer, inner, n, c1, c2)
    assert F.shape == (49, 5 * 6 + 1)
    np.testing.assert_array_equal(F, _brute_force_features(outer, inner, n, c1, c2))
    # absent colour: all its features are 0
    outer2 = np.full(49, -1)
    inner2 = np.full(49, -1)
    outer2[0], inner2[0] = 0, 0
    F2 = objectworld_features(outer2, inner2, n, c1, c2)
    assert F2[:, [feature_index(1, dl, 5) for dl in range(1, n)]].sum() == 0
    assert F2[0, feature_index(0, 1, 5)] == 1          # dist 0 < 1 on the object
    assert F2[3, feature_index(0, 3, 5)] == 0          # dist exactly 3 is not < 3
    assert F2[3, feature_index(0, 4, 5)] == 1


def test_reward_weights_and_theta_give_the_spec_reward():
    n, c1, c2 = 9, 5, 2
    rng = np.random.default_rng(2)
    for _ in range(20):
        w = objectworld_reward_weights(c1, rng)
        assert np.count_nonzero(w) in (2, 3, 4)
        assert np.all((w >= -10) & (w <= 5))
    outer, inner = objectworld_layout(n, c1, c2, rng)
    w = np.array([1.5, 0.0, -7.0, 0.0, 3.0])
    theta = objectworld_theta(w, n, c2)
    assert theta.shape == (7 * 8 + 1,)
    nz = np.flatnonzero(theta)
    np.testing.assert_array_equal(nz, [feature_index(c, REWARD_DELTA, 7) for c in (0, 2, 4)])
    F = objectworld_features(outer, inner, n, c1, c2)
    # independent reward: sum_i w_i 1[dist_i < 3] via brute force distances
    y, x = np.divmod(np.arange(n * n), n)
    expected = np.zeros(n * n)
    for c in range(c1):
        objs = np.flatnonzero(outer == c)
        if objs.size:
            oy, ox = np.divmod(objs, n)
            dist = np.sqrt((x[:, None] - ox) ** 2 + (y[:, None] - oy) ** 2).min(axis=1)
            expected += w[c] * (dist < 3)
    np.testing.assert_array_equal(F @ theta, expected)


def test_full_size_task_shapes_and_build_time():
    start = time.perf_counter()
    task = objectworld_task("big", np.random.default_rng(3), n_demos=0)
    elapsed = time.perf_counter() - start
    assert task.mdp.features.shape == (1024, 218)
    assert task.mdp.P.shape == (5120, 1024)
    np.testing.assert_allclose(np.asarray(task.mdp.P.sum(axis=1)).ravel(), 1.0, atol=1e-14)
    np.testing.assert_array_equal(task.mdp.features[:, -1], 1.0)
    assert elapsed < 1.0
    assert task.meta["domain"] == "objectworld"
    assert task.meta["outer"].shape == (1024,)


def test_default_tasks_have_demos():
    tasks = objectworld_tasks(1, seed=4)
    assert len(tasks[0].demos) == 32
    assert all(s.shape == a.shape == (16,) for s, a in tasks[0].demos)
    assert tasks[0].task_id == "objectworld-000"


def test_demos_follow_the_soft_optimal_policy_of_the_true_reward():
    task = small_objectworld_tasks(1, n_demos=6000, demo_len=2, seed=5)[0]
    pi = soft_policy(task.mdp, task.theta_true)
    states = np.concatenate([s for s, _ in task.demos])
    actions = np.concatenate([a for _, a in task.demos])
    counts = np.zeros_like(pi)
    np.add.at(counts, (states, actions), 1)
    n_s = counts.sum(axis=1, keepdims=True)
    assert n_s.min() > 100
    sigma = np.sqrt(pi * (1 - pi) / n_s)
    assert np.all(np.abs(counts / n_s - pi) < 5 * sigma + 5 / n_s)   # 5 sigma, + 5 counts
    # and not from the policy of some other reward
    other = soft_policy(task.mdp, -task.theta_true)
    assert np.any(np.abs(counts / n_s - other) > 5 * sigma + 5 / n_s)


def test_tasks_are_deterministic_and_seed_dependent():
    a = objectworld_tasks(3, size=6, n_demos=3, demo_len=4, seed=7)
    b = objectworld_tasks(3, size=6, n_demos=3, demo_len=4, seed=7)
    for ta, tb in zip(a, b):
        _tasks_equal(ta, tb)
    # a prefix of the task list does not depend on n_tasks
    _tasks_equal(objectworld_tasks(1, size=6, n_demos=3, demo_len=4, seed=7)[0], a[0])
    c = objectworld_tasks(1, size=6, n_demos=3, demo_len=4, seed=8)[0]
    assert not np.array_equal(c.meta["outer"], a[0].meta["outer"])
    # each task gets a new map and a new reward
    assert not np.array_equal(a[0].meta["outer"], a[1].meta["outer"])
    assert not np.array_equal(a[0].theta_true, a[1].theta_true)


def test_transfer_instance_shares_reward_not_layout():
    tasks = objectworld_tasks(2, size=8, n_demos=0, seed=0)
    transfer = objectworld_transfer_tasks(tasks, seed=1)
    for t, u in zip(tasks, transfer):
        np.testing.assert_array_equal(t.theta_true, u.theta_true)
        np.testing.assert_array_equal(t.meta["weights"], u.meta["weights"])
        assert not np.array_equal(t.meta["outer"], u.meta["outer"])
        assert u.task_id == t.task_id + "/transfer"
        assert u.demos == ()
    again = objectworld_transfer_task(tasks[0], np.random.default_rng(5), n_demos=2, demo_len=3)
    assert len(again.demos) == 2
    with pytest.raises(ValueError, match="must be an Objectworld task"):
        objectworld_transfer_task(
            type(tasks[0])("x", tasks[0].mdp, tasks[0].theta_true, (), {"domain": "highway"}), 0)


def test_small_objectworld_fixed_layout():
    tasks = small_objectworld_tasks(4, seed=2)
    assert len(tasks) == 4
    for t in tasks:
        assert t.mdp.features.shape == (64, 5 * 7 + 1)
        assert len(t.demos) == 5 and t.demos[0][0].shape == (16,)
        np.testing.assert_array_equal(t.meta["outer"], tasks[0].meta["outer"])
        np.testing.assert_array_equal(t.meta["inner"], tasks[0].meta["inner"])
        assert np.count_nonzero(t.meta["weights"]) in (2, 3)
    assert not np.array_equal(tasks[0].theta_true, tasks[1].theta_true)


@pytest.mark.parametrize("kwargs, match", [
    (dict(size=3), "size must be an integer >= 4"),
    (dict(n_outer=0), "n_outer must be an integer >= 1"),
    (dict(n_demos=-1), "n_demos must be an integer >= 0"),
    (dict(demo_len=0), "demo_len must be an integer >= 1"),
    (dict(weights=np.ones(3)), r"weights must have shape \(5,\)"),
    (dict(layout=(np.zeros(4, int), np.zeros(4, int))), r"layout arrays must have shape"),
])
def test_objectworld_task_errors(kwargs, match):
    args = dict(size=5, n_demos=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        objectworld_task("t", 0, **args)


def test_features_errors():
    with pytest.raises(ValueError, match=r"outer and inner must have shape \(16,\)"):
        objectworld_features(np.zeros(3, int), np.zeros(3, int), 4, 1, 1)
