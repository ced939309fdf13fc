"""Tests for elirl_ros.domains.highway (spec 6.2)."""

import numpy as np
import pytest

from elirl_ros.domains.highway import (highway_cars, highway_features, highway_reward_params,
                                       highway_state, highway_successors, highway_task,
                                       highway_tasks, highway_theta, highway_transfer_task,
                                       highway_transfer_tasks)

LEFT, RIGHT, SLOW, SPEED, NOOP = range(5)


def _occ(length, cars, lanes=3):
    occ = np.zeros((length, lanes), dtype=bool)
    for x, lane in cars:
        occ[x, lane] = True
    return occ


def _coords(s, lanes=3, speeds=4):
    xl, v = divmod(int(s), speeds)
    x, lane = divmod(xl, lanes)
    return x, lane, v


def test_shapes_and_rows():
    task = highway_task("h", np.random.default_rng(0), n_demos=0)
    assert task.mdp.features.shape == (384, 72)
    assert task.mdp.n_actions == 5
    assert task.mdp.discount == 0.9
    np.testing.assert_allclose(np.asarray(task.mdp.P.sum(axis=1)).ravel(), 1.0, atol=1e-14)
    np.testing.assert_array_equal(task.mdp.features[:, -1], 1.0)
    assert task.meta["occ"].sum() == 17


def test_state_index_round_trip():
    s = highway_state(5, 2, 3)
    assert s == (5 * 3 + 2) * 4 + 3
    assert _coords(s) == (5, 2, 3)


def test_car_placement_rules():
    for seed in range(10):
        occ = highway_cars(seed)
        assert occ.shape == (32, 3) and occ.sum() == 17
        col = occ.sum(axis=1)
        for x in range(32):
            # never a full column; a column with 2 cars has empty neighbours
            assert col[x] <= 2
            if col[x] == 2:
                assert col[x - 1] == 0 and col[(x + 1) % 32] == 0
    with pytest.raises(ValueError, match="could not place n_cars=40 cars"):
        highway_cars(0, length=8, n_cars=40)


def test_blocking_rules_on_hand_picked_states():
    occ = _occ(8, [(3, 1)])                      # one car at x = 3 in the middle lane
    succ = highway_successors(occ)

    def move(x, lane, v, a):
        return _coords(succ[highway_state(x, lane, v), a])

    # free road: speed index v advances v cells (speed 1 stands still)
    assert move(2, 0, 2, NOOP) == (4, 0, 2)
    assert move(2, 0, 0, NOOP) == (2, 0, 0)
    assert move(7, 0, 3, NOOP) == (2, 0, 3)            # circular road
    # forward motion blocked by the car ahead: stop behind it, speed drops
    assert move(1, 1, 3, NOOP) == (2, 1, 1)            # car 2 cells ahead
    assert move(2, 1, 3, NOOP) == (2, 1, 0)            # car right in front
    assert move(2, 1, 2, SPEED) == (2, 1, 0)
    # changing into the car's lane, then blocked by it
    assert move(2, 0, 2, RIGHT) == (2, 1, 0)
    # lane change into an occupied cell is blocked; the car moves on in its lane
    assert move(3, 0, 1, RIGHT) == (4, 0, 1)
    assert move(3, 2, 1, LEFT) == (4, 2, 1)
    # clamps: left of lane 0, right of lane 2, slower than 1, faster than 4
    assert move(5, 0, 1, LEFT) == (6, 0, 1)
    assert move(5, 2, 1, RIGHT) == (6, 2, 1)
    assert move(5, 1, 0, SLOW) == (5, 1, 0)
    assert move(4, 1, 3, SPEED) == (7, 1, 3)
    # speed changes act before moving
    assert move(4, 1, 1, SPEED) == (6, 1, 2)
    assert move(4, 1, 1, SLOW) == (4, 1, 0)


def test_slip_probabilities():
    task = highway_task("h", 0, n_demos=0, occ=_occ(32, [(3, 1)]))
    P = task.mdp.P
    s = highway_state(10, 1, 1)
    row = P[s * 5 + SPEED].toarray().ravel()
    assert row[highway_state(12, 1, 2)] == pytest.approx(0.7)
    assert row[highway_state(11, 0, 1)] == pytest.approx(0.075)      # slipped to left
    assert row[highway_state(11, 1, 1)] == pytest.approx(0.075)      # slipped to no-op


def test_features_on_hand_picked_states():
    occ = _occ(16, [(3, 1), (10, 0)])
    F = highway_features(occ)
    assert F.shape == (16 * 3 * 4, 72)

    def group(s, g):           # delta = 1..8 block of group g
        return F[s, 7 + 8 * g: 7 + 8 * (g + 1)]

    def expect(dist):          # 1[dist < delta], delta = 1..8
        return (dist < np.arange(1, 9)).astype(float)

    s = highway_state(0, 1, 2)
    np.testing.assert_array_equal(F[s, :4], [1, 1, 1, 0])          # thermometer
    np.testing.assert_array_equal(F[s, 4:7], [0, 1, 0])            # lane one-hot
    np.testing.assert_array_equal(group(s, 0), expect(3))          # same lane, front
    np.testing.assert_array_equal(group(s, 1), expect(13))         # same lane, back
    np.testing.assert_array_equal(group(s, 2), expect(10))         # left lane 0, front
    np.testing.assert_array_equal(group(s, 3), expect(6))          # left lane 0, back
    np.testing.assert_array_equal(group(s, 4), expect(16))         # right lane 2: no car
    np.testing.assert_array_equal(group(s, 5), expect(16))
    np.testing.assert_array_equal(group(s, 6), expect(3))          # any lane, front
    np.testing.assert_array_equal(group(s, 7), expect(6))          # any lane, back
    # lane 0: "left" is clamped to the lane itself; a car alongside is at distance 0
    s = highway_state(3, 0, 0)
    np.testing.assert_array_equal(group(s, 2), group(s, 0))
    np.testing.assert_array_equal(group(s, 4), expect(0))          # car at (3, 1)
    np.testing.assert_array_equal(group(s, 5), expect(0))
    assert F[s, 7 + 8 * 6] == 1.0                                   # any lane, dist 0 < 1


@pytest.mark.parametrize("fav_lane, fav_speed", [(1, 2), (1, 4), (3, 2), (3, 4)])
def test_reward_is_exactly_linear(fav_lane, fav_speed):
    occ = highway_cars(1)
    F = highway_features(occ)
    theta = highway_theta(fav_lane, fav_speed, 1.25, 3.5)
    lane = np.arange(384) // 4 % 3
    speed = np.arange(384) % 4
    expected = 1.25 * (lane == fav_lane - 1) + 3.5 * (speed == fav_speed - 1)
    np.testing.assert_allclose(F @ theta, expected, atol=1e-15)


def test_reward_params_and_corners():
    corners = set()
    rng = np.random.default_rng(2)
    for _ in range(40):
        r = highway_reward_params(rng)
        assert r["fav_lane"] in (1, 3) and r["fav_speed"] in (2, 4)
        assert 0 <= r["r_lane"] < 5 and 0 <= r["r_speed"] < 5
        assert r["corner"] == 2 * (r["fav_lane"] == 3) + (r["fav_speed"] == 4)
        corners.add(r["corner"])
    assert corners == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="fav_lane must be in 1..3"):
        highway_theta(0, 2, 1.0, 1.0)
    with pytest.raises(ValueError, match="fav_speed must be in 1..4"):
        highway_theta(1, 5, 1.0, 1.0)


def test_tasks_deterministic_and_transfer():
    a = highway_tasks(2, n_demos=4, demo_len=5, seed=3)
    b = highway_tasks(2, n_demos=4, demo_len=5, seed=3)
    for ta, tb in zip(a, b):
        np.testing.assert_array_equal(ta.meta["occ"], tb.meta["occ"])
        np.testing.assert_array_equal(ta.mdp.P.toarray(), tb.mdp.P.toarray())
        np.testing.assert_array_equal(ta.theta_true, tb.theta_true)
        for (sa, aa), (sb, ab) in zip(ta.demos, tb.demos):
            np.testing.assert_array_equal(sa, sb)
            np.testing.assert_array_equal(aa, ab)
    assert a[0].task_id == "highway-000" and len(a[0].demos) == 4
    assert not np.array_equal(a[0].meta["occ"], a[1].meta["occ"])
    transfer = highway_transfer_tasks(a, seed=9)
    for t, u in zip(a, transfer):
        np.testing.assert_array_equal(t.theta_true, u.theta_true)
        assert u.meta["corner"] == t.meta["corner"]
        assert not np.array_equal(t.meta["occ"], u.meta["occ"])
        assert u.task_id == t.task_id + "/transfer"
    with pytest.raises(ValueError, match="must be a Highway task"):
        highway_transfer_task(
            type(a[0])("x", a[0].mdp, a[0].theta_true, (), {"domain": "objectworld"}), 0)


def test_default_demos_prefer_the_favourite_lane():
    task = highway_task("h", np.random.default_rng(4),
                        reward=dict(fav_lane=3, fav_speed=4, r_lane=5.0, r_speed=0.5))
    assert len(task.demos) == 256 and task.demos[0][0].shape == (16,)
    lanes = np.concatenate([s for s, _ in task.demos]) // 4 % 3
    # the last steps of the demonstrations sit mostly in lane 3 (index 2)
    late = np.concatenate([s[-4:] for s, _ in task.demos]) // 4 % 3
    assert np.mean(late == 2) > 0.6 > np.mean(lanes == 0)


def test_highway_task_errors():
    with pytest.raises(ValueError, match=r"occ must have shape \(32, 3\)"):
        highway_task("h", 0, n_demos=0, occ=np.zeros((8, 3), bool))
    with pytest.raises(ValueError, match="n_demos must be an integer >= 0"):
        highway_task("h", 0, n_demos=-2)
    with pytest.raises(ValueError, match=r"occ must have shape \(length, lanes\)"):
        highway_features(np.zeros(4, bool))
