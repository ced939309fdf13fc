"""
Highway (spec 6.2, the original ELIRL ``highway2`` domain).

Modelling choices (where the spec is silent we follow the original code):

State
    The ego car's position x on a circular road of length 32, its lane l
    (0..2, spec lanes 1..3; "left" is l - 1) and its speed v (0..3, spec speeds
    1..4): ``s = (x * lanes + l) * speeds + v``, 384 states. The 17 other cars are
    static obstacles in the road frame, so a state is the ego position relative
    to that fixed traffic; they are placed per task (below).

Dynamics (deterministic move of each action, then slip)
    Actions 0 left, 1 right, 2 slow down, 3 speed up, 4 no-op. Left / right ask
    for lane ``l -/+ 1`` (clamped), slow / speed up for speed ``v -/+ 1``
    (clamped). A lane change into a cell ``(x, l')`` holding a car is blocked
    (the lane stays l). Then the ego advances v' cells in its (new) lane, where
    v' is the new speed (speed 1 stands still, speed 4 moves 3 cells); if a car
    sits o <= v' cells ahead, the ego stops in the cell behind it and its speed
    becomes ``o - 1`` (forward motion blocked by the car ahead). The intended
    action's move happens with probability 0.7, each other action's move with
    0.075; gamma = 0.9.

Traffic placement (per task, the original's rules)
    Cars are placed one at a time at uniform random cells ``(x, l)`` by rejection:
    a cell is accepted if it is empty and either its column x holds no car, the
    two neighbouring columns x +/- 1 hold at most one car together, and not both
    x + 1 and x + 2 (nor both x - 1 and x - 2) hold cars; or its column holds one
    car and both neighbouring columns are empty. At most 400 attempts per car.
    This keeps some lane open around every column.

Features (d = 72)
    0..3 speed thermometer ``1[v >= j]`` (column 0 is always 1, as in the
    original); 4..6 lane one-hot; then 8 groups of 8 binary features, groups in
    the order (same lane, front), (same, back), (left, front), (left, back),
    (right, front), (right, back), (any lane, front), (any, back), within a group
    ``1[dist < delta]`` for delta = 1..8. ``dist`` is the circular distance
    ``(x_car - x) mod 32`` (front) or ``(x - x_car) mod 32`` (back) to the
    nearest car in that lane (32 if none); "left" / "right" of the outer lanes
    is the lane itself (clamped, as in the original); a car alongside in the
    looked-at lane is at distance 0 in both directions. Column 71 is the bias.

Reward
    ``r = r_lane 1[lane = fav_lane] + r_speed 1[speed = fav_speed]``,
    fav_lane in {1, 3}, fav_speed in {2, 4} (spec numbering), r_lane, r_speed ~
    U(0, 5). It is exactly linear in the features: the lane one-hot column, and
    ``1[speed = 2] = 1[v >= 1] - 1[v >= 2]``, ``1[speed = 4] = 1[v >= 3]``. The
    four (fav_lane, fav_speed) combinations are the k = 4 latent "corner"
    rewards: ``corner = 2 * (fav_lane == 3) + (fav_speed == 4)`` (0..3).
"""

from __future__ import annotations

import numpy as np

from elirl_ros.core.mdp import TabularMDP
from elirl_ros.domains.common import Task, slip_transitions, soft_optimal_demos, task_rngs

__all__ = [
    "ACTIONS",
    "DISCOUNT",
    "LENGTH",
    "LANES",
    "N_CARS",
    "P_INTENDED",
    "SPEEDS",
    "highway_cars",
    "highway_features",
    "highway_reward_params",
    "highway_state",
    "highway_successors",
    "highway_task",
    "highway_tasks",
    "highway_theta",
    "highway_transfer_task",
    "highway_transfer_tasks",
]

LENGTH = 32
LANES = 3
SPEEDS = 4
N_CARS = 17
N_DELTA = 8
DISCOUNT = 0.9
P_INTENDED = 0.7
R_SCALE = 5.0
ACTIONS = ("left", "right", "slow", "speed", "noop")


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {name}={value!r}")
    return int(value)


def highway_state(x, lane, speed, lanes: int = LANES, speeds: int = SPEEDS):
    """State index ``(x * lanes + lane) * speeds + speed`` (0-based lane and speed)."""
    return (np.asarray(x) * lanes + np.asarray(lane)) * speeds + np.asarray(speed)


def highway_cars(rng, length: int = LENGTH, lanes: int = LANES,
                 n_cars: int = N_CARS) -> np.ndarray:
    """
    Place the other cars (module docstring), bool ndarray of shape (length, lanes).

    Raises
    ------
    ValueError
        If ``n_cars`` cars cannot be placed within ``400 * n_cars`` attempts.

    """
    length = _check_int("length", length, 3)
    lanes = _check_int("lanes", lanes, 1)
    n_cars = _check_int("n_cars", n_cars, 0)
    rng = np.random.default_rng(rng)
    occ = np.zeros((length, lanes), dtype=bool)
    placed = 0
    for _ in range(400 * n_cars):
        if placed == n_cars:
            break
        x = int(rng.integers(length))
        lane = int(rng.integers(lanes))
        if occ[x, lane]:
            continue
        col = occ.sum(axis=1)
        here = col[x]
        b, f = col[(x - 1) % length], col[(x + 1) % length]
        bb, ff = col[(x - 2) % length], col[(x + 2) % length]
        if (here == 0 and b + f <= 1 and (ff == 0 or f == 0) and (bb == 0 or b == 0)) or \
                (here == 1 and b == 0 and f == 0):
            occ[x, lane] = True
            placed += 1
    if placed < n_cars:
        raise ValueError(
            f"could not place n_cars={n_cars} cars on a road of length {length} with "
            f"{lanes} lanes (placed {placed})")
    return occ


def _check_occ(occ, speeds):
    """Validate a car occupancy and a speed count; return ``(occ, length, lanes, speeds)``."""
    occ = np.asarray(occ, dtype=bool)
    if occ.ndim != 2:
        raise ValueError(f"occ must have shape (length, lanes); got shape {occ.shape}")
    length, lanes = occ.shape
    return occ, length, lanes, _check_int("speeds", speeds, 1)


def highway_successors(occ: np.ndarray, speeds: int = SPEEDS) -> np.ndarray:
    """
    Deterministic move of each action, ndarray of shape (S, 5) (module docstring).

    Parameters
    ----------
    occ : bool ndarray of shape (length, lanes)
        Car occupancy from :func:`highway_cars`.
    speeds : int
        Number of speed levels.

    """
    occ, length, lanes, speeds = _check_occ(occ, speeds)
    x, lane, v = (a.reshape(-1, 1) for a in np.meshgrid(
        np.arange(length), np.arange(lanes), np.arange(speeds), indexing="ij"))
    # desired lane and speed for each of the 5 actions
    new_lane = np.concatenate([np.maximum(lane - 1, 0), np.minimum(lane + 1, lanes - 1),
                               lane, lane, lane], axis=1)
    new_v = np.concatenate([v, v, np.maximum(v - 1, 0), np.minimum(v + 1, speeds - 1), v],
                           axis=1)
    x = np.broadcast_to(x, new_lane.shape)
    lane = np.broadcast_to(lane, new_lane.shape)
    new_lane = np.where(occ[x, new_lane], lane, new_lane)        # lane change blocked
    advance = new_v.copy()
    for o in range(speeds - 1, 0, -1):                            # nearest blocking car wins
        blocked = (o <= new_v) & occ[(x + o) % length, new_lane]
        advance = np.where(blocked, o - 1, advance)
    return highway_state((x + advance) % length, new_lane, advance, lanes, speeds).astype(
        np.int64)


def highway_features(occ: np.ndarray, speeds: int = SPEEDS) -> np.ndarray:
    """
    Features of every state (module docstring), ndarray of shape (S, 72).

    Parameters
    ----------
    occ : bool ndarray of shape (length, lanes)
        Car occupancy from :func:`highway_cars`.
    speeds : int
        Number of speed levels.

    Returns
    -------
    ndarray of shape (length * lanes * speeds, speeds + lanes + 64 + 1), float64

    """
    occ, length, lanes, speeds = _check_occ(occ, speeds)
    pos = np.arange(length)
    # front[x, l] / back[x, l]: distance from column x to the nearest car in lane l
    offset = (pos[None, :] - pos[:, None]) % length               # (x, x_car)
    front = np.where(occ[None, :, :], offset[:, :, None], length).min(axis=1)
    back = np.where(occ[None, :, :], offset.T[:, :, None], length).min(axis=1)
    front_any, back_any = front.min(axis=1), back.min(axis=1)

    x, lane, v = (a.ravel() for a in np.meshgrid(
        np.arange(length), np.arange(lanes), np.arange(speeds), indexing="ij"))
    left, right = np.maximum(lane - 1, 0), np.minimum(lane + 1, lanes - 1)
    dists = np.stack([front[x, lane], back[x, lane], front[x, left], back[x, left],
                      front[x, right], back[x, right], front_any[x], back_any[x]], axis=1)
    deltas = np.arange(1, N_DELTA + 1)
    near = (dists[:, :, None] < deltas[None, None, :]).reshape(len(x), -1)
    F = np.concatenate([
        v[:, None] >= np.arange(speeds)[None, :],
        lane[:, None] == np.arange(lanes)[None, :],
        near,
        np.ones((len(x), 1), dtype=bool),
    ], axis=1)
    return F.astype(float)


def highway_reward_params(rng) -> dict:
    """Draw ``fav_lane`` (1 or 3), ``fav_speed`` (2 or 4), ``r_lane``, ``r_speed`` ~ U(0, 5)."""
    rng = np.random.default_rng(rng)
    fav_lane = int(rng.choice([1, 3]))
    fav_speed = int(rng.choice([2, 4]))
    r_lane, r_speed = R_SCALE * rng.random(2)
    return dict(fav_lane=fav_lane, fav_speed=fav_speed, r_lane=float(r_lane),
                r_speed=float(r_speed),
                corner=2 * int(fav_lane == 3) + int(fav_speed == 4))


def highway_theta(fav_lane: int, fav_speed: int, r_lane: float, r_speed: float,
                  lanes: int = LANES, speeds: int = SPEEDS) -> np.ndarray:
    """
    theta_true of shape (72,) with ``F @ theta`` the spec 6.2 reward.

    ``fav_lane`` in 1..lanes and ``fav_speed`` in 1..speeds (spec numbering).
    """
    if not 1 <= fav_lane <= lanes:
        raise ValueError(f"fav_lane must be in 1..{lanes}; got fav_lane={fav_lane}")
    if not 1 <= fav_speed <= speeds:
        raise ValueError(f"fav_speed must be in 1..{speeds}; got fav_speed={fav_speed}")
    theta = np.zeros(speeds + lanes + 8 * N_DELTA + 1)
    theta[speeds + fav_lane - 1] += r_lane
    # 1[v = j] = 1[v >= j] - 1[v >= j + 1] (0-based j = fav_speed - 1)
    theta[fav_speed - 1] += r_speed
    if fav_speed < speeds:
        theta[fav_speed] -= r_speed
    return theta


def highway_task(task_id: str, rng, *, n_demos: int = 256, demo_len: int = 16,
                 length: int = LENGTH, lanes: int = LANES, speeds: int = SPEEDS,
                 n_cars: int = N_CARS, reward=None, occ=None) -> Task:
    """
    Build one Highway task.

    Parameters
    ----------
    task_id : str
        Name of the task.
    rng : np.random.Generator or int
        Draws, in order: the traffic (unless ``occ``), the reward (unless
        ``reward``), the demonstrations.
    n_demos, demo_len : int
        Demonstrations from the soft-optimal policy of the true reward, uniform
        random start states (n_demos may be 0).
    length, lanes, speeds, n_cars : int
        Road size (spec: 32, 3, 4, 17).
    reward : dict, optional
        ``fav_lane``, ``fav_speed``, ``r_lane``, ``r_speed`` (default: drawn by
        :func:`highway_reward_params`).
    occ : bool ndarray of shape (length, lanes), optional
        Fixed traffic.

    Returns
    -------
    Task
        ``meta``: ``domain`` ("highway"), ``occ``, ``length``, ``lanes``,
        ``speeds``, ``n_cars``, ``fav_lane``, ``fav_speed``, ``r_lane``,
        ``r_speed``, ``corner``, ``discount``.

    """
    n_demos = _check_int("n_demos", n_demos, 0)
    demo_len = _check_int("demo_len", demo_len, 1)
    rng = np.random.default_rng(rng)
    if occ is None:
        occ = highway_cars(rng, length, lanes, n_cars)
    occ = np.array(occ, dtype=bool)
    if occ.shape != (length, lanes):
        raise ValueError(f"occ must have shape ({length}, {lanes}); got shape {occ.shape}")
    if reward is None:
        reward = highway_reward_params(rng)
    reward = dict(reward)
    reward["corner"] = 2 * int(reward["fav_lane"] == lanes) + int(reward["fav_speed"] == speeds)
    theta = highway_theta(reward["fav_lane"], reward["fav_speed"], reward["r_lane"],
                          reward["r_speed"], lanes, speeds)
    features = highway_features(occ, speeds)
    P = slip_transitions(highway_successors(occ, speeds), P_INTENDED)
    mdp = TabularMDP(P, features, discount=DISCOUNT)
    demos = soft_optimal_demos(mdp, theta, n_demos, demo_len, rng)
    meta = dict(domain="highway", occ=occ, length=length, lanes=lanes, speeds=speeds,
                n_cars=int(occ.sum()), discount=DISCOUNT, **reward)
    return Task(task_id, mdp, theta, tuple(demos), meta)


def highway_tasks(n_tasks: int, n_demos: int = 256, demo_len: int = 16, seed: int = 0,
                  **kwargs) -> list:
    """
    Highway benchmark tasks (spec 6.2): new traffic and a new reward per task.

    Task i uses its own generator spawned from ``SeedSequence(seed)``. Extra
    keyword arguments go to :func:`highway_task` (``length``, ``lanes``, ...).

    Returns
    -------
    list of Task
        ids ``"highway-{i:03d}"``.

    """
    n_tasks = _check_int("n_tasks", n_tasks, 0)
    return [highway_task(f"highway-{i:03d}", rng, n_demos=n_demos, demo_len=demo_len, **kwargs)
            for i, rng in enumerate(task_rngs(seed, n_tasks))]


def highway_transfer_task(task: Task, rng, n_demos: int = 0, demo_len: int = 16) -> Task:
    """Transfer-evaluation instance: same reward, freshly placed traffic (spec 6.5)."""
    meta = task.meta
    if meta.get("domain") != "highway":
        raise ValueError(f"task must be a Highway task; got domain={meta.get('domain')!r}")
    reward = {k: meta[k] for k in ("fav_lane", "fav_speed", "r_lane", "r_speed")}
    return highway_task(task.task_id + "/transfer", rng, n_demos=n_demos, demo_len=demo_len,
                        length=meta["length"], lanes=meta["lanes"], speeds=meta["speeds"],
                        n_cars=meta["n_cars"], reward=reward)


def highway_transfer_tasks(tasks, seed: int = 1, n_demos: int = 0, demo_len: int = 16) -> list:
    """:func:`highway_transfer_task` for each task, generators spawned from ``seed``."""
    tasks = list(tasks)
    return [highway_transfer_task(t, rng, n_demos, demo_len)
            for t, rng in zip(tasks, task_rngs(seed, len(tasks)))]
