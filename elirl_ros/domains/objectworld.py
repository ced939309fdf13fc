"""
Objectworld (spec 6.1, the original ELIRL variant) and small Objectworld (spec 6.3).

Grid and dynamics
    An n x n grid; state ``s = y * n + x`` (x is the fast index, 0-based).
    Actions 0 stay, 1 +y, 2 +x, 3 -y, 4 -x, clamped at the edges. The intended
    move happens with probability 0.7, each other action's move with 0.075
    (:func:`~elirl_ros.domains.common.slip_transitions`); gamma = 0.9.

Objects
    ``ceil(c1 / 2)`` placement rounds; in round r every still-empty cell gets an
    object with probability 0.05, its outer colour drawn uniformly from the two
    colours ``2r, 2r + 1`` of that round; when c1 is odd the last round has the
    single colour ``c1 - 1`` and probability 0.025. Every object's inner colour is
    uniform over the c2 inner colours (about 120 objects on 32 x 32). Outer colour
    ``-1`` / inner colour ``-1`` mark an empty cell.

Features (exactly as the original's ``splittable``, plus bias)
    ``C = c1 + c2`` colours, outer colours ``0..c1-1`` then inner colours
    ``c1..C-1``; ``dist_c(s)`` is the Euclidean distance from s to the nearest
    object of colour c (``sqrt(2 n^2)`` if colour c is absent). Feature
    ``(delta - 1) * C + c`` is ``1[dist_c(s) < delta]`` for ``delta = 1..n-1``
    (delta-major, colours interleaved, see :func:`feature_index`); the last column
    is the constant bias 1. d = C (n - 1) + 1 = 218 for 32 x 32, c1 = 5, c2 = 2.
    Distances are compared as exact integer squares, ``dx^2 + dy^2 < delta^2``.

Reward (spec 6.1)
    m ~ U{2, 3, 4} (at most c1) outer colours chosen without replacement, each with
    weight ``5 (3u - 2)``, u ~ U(0, 1); ``r(s) = sum_i w_i 1[dist_i(s) < 3]``, i.e.
    ``theta_true`` is non-zero only on the delta = 3 outer-colour features.
"""

from __future__ import annotations

import numpy as np

from elirl_ros.core.mdp import TabularMDP
from elirl_ros.domains.common import Task, slip_transitions, soft_optimal_demos, task_rngs

__all__ = [
    "DISCOUNT",
    "P_INTENDED",
    "REWARD_DELTA",
    "feature_index",
    "objectworld_feature_names",
    "grid_successors",
    "objectworld_features",
    "objectworld_layout",
    "objectworld_reward_weights",
    "objectworld_task",
    "objectworld_tasks",
    "objectworld_theta",
    "objectworld_transfer_task",
    "objectworld_transfer_tasks",
    "small_objectworld_tasks",
]

DISCOUNT = 0.9
P_INTENDED = 0.7
REWARD_DELTA = 3
PLACEMENT_PROB = 0.05
R_SCALE = 5.0


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {name}={value!r}")
    return int(value)


def feature_index(colour: int, delta: int, n_colours: int) -> int:
    """Column of feature ``1[dist_colour < delta]``: ``(delta - 1) * n_colours + colour``."""
    return (delta - 1) * n_colours + colour


def grid_successors(size: int) -> np.ndarray:
    """
    Deterministic move of each action, ndarray of shape (size**2, 5).

    Actions 0 stay, 1 +y, 2 +x, 3 -y, 4 -x, clamped; state ``s = y * size + x``.
    """
    size = _check_int("size", size, 1)
    y, x = np.divmod(np.arange(size * size), size)
    up = np.minimum(y + 1, size - 1) * size + x
    right = y * size + np.minimum(x + 1, size - 1)
    down = np.maximum(y - 1, 0) * size + x
    left = y * size + np.maximum(x - 1, 0)
    return np.stack([y * size + x, up, right, down, left], axis=1).astype(np.int64)


def objectworld_layout(size: int, n_outer: int, n_inner: int, rng,
                       placement: float = PLACEMENT_PROB):
    """
    Place coloured objects (spec 6.1, the original's rounds).

    Parameters
    ----------
    size : int
        Grid side n.
    n_outer, n_inner : int
        Numbers of outer (c1 >= 1) and inner (c2 >= 1) colours.
    rng : np.random.Generator or int
        Source of randomness.
    placement : float in (0, 1), default 0.05
        Probability that a round puts an object in an empty cell (object density;
        halved for a single-colour round).

    Returns
    -------
    outer : ndarray of shape (size**2,), int64
        Outer colour of the object in each cell, -1 where empty.
    inner : ndarray of shape (size**2,), int64
        Inner colour, -1 where empty.

    """
    size = _check_int("size", size, 2)
    n_outer = _check_int("n_outer", n_outer, 1)
    n_inner = _check_int("n_inner", n_inner, 1)
    if not (0.0 < float(placement) < 1.0):
        raise ValueError(f"placement must be in (0, 1); got placement={placement!r}")
    rng = np.random.default_rng(rng)
    S = size * size
    outer = np.full(S, -1, dtype=np.int64)
    inner = np.full(S, -1, dtype=np.int64)
    for rnd in range(-(-n_outer // 2)):
        first = 2 * rnd
        n_choice = 1 if first + 1 == n_outer else 2
        prob = float(placement) * (0.5 if n_choice == 1 else 1.0)
        place = (rng.random(S) < prob) & (outer < 0)
        count = int(place.sum())
        outer[place] = first + rng.integers(0, n_choice, size=count)
        inner[place] = rng.integers(0, n_inner, size=count)
    return outer, inner


def _squared_distances(outer, inner, size, n_outer, n_inner):
    """Integer squared distance to the nearest object of each colour, (S, C)."""
    S = size * size
    y, x = np.divmod(np.arange(S), size)
    colour_of = [outer == c for c in range(n_outer)] + [inner == c for c in range(n_inner)]
    absent = 2 * size * size
    dist2 = np.full((S, n_outer + n_inner), absent, dtype=np.int64)
    for c, mask in enumerate(colour_of):
        if mask.any():
            dx = x[:, None] - x[None, mask]
            dy = y[:, None] - y[None, mask]
            dist2[:, c] = (dx * dx + dy * dy).min(axis=1)
    return dist2


def objectworld_features(outer, inner, size: int, n_outer: int, n_inner: int) -> np.ndarray:
    """
    Binary distance features plus bias (module docstring), shape (S, C (n-1) + 1).

    Parameters
    ----------
    outer, inner : ndarray of shape (size**2,)
        Layout from :func:`objectworld_layout`.
    size, n_outer, n_inner : int
        Grid side and numbers of outer and inner colours.

    Returns
    -------
    ndarray of shape (size**2, (n_outer + n_inner) * (size - 1) + 1), float64

    """
    size = _check_int("size", size, 2)
    outer = np.asarray(outer)
    inner = np.asarray(inner)
    S = size * size
    if outer.shape != (S,) or inner.shape != (S,):
        raise ValueError(
            f"outer and inner must have shape ({S},); got {outer.shape} and {inner.shape}")
    dist2 = _squared_distances(outer, inner, size, n_outer, n_inner)
    deltas = np.arange(1, size)
    binary = dist2[:, None, :] < (deltas * deltas)[None, :, None]  # (S, n-1, C)
    F = np.empty((S, binary.shape[1] * binary.shape[2] + 1))
    F[:, :-1] = binary.reshape(S, -1)
    F[:, -1] = 1.0
    return F


def objectworld_reward_weights(n_outer: int, rng) -> np.ndarray:
    """
    Outer-colour reward weights (spec 6.1), ndarray of shape (n_outer,).

    m ~ U{2, 3, 4} (capped at n_outer) colours get ``5 (3u - 2)``, the rest 0.
    """
    n_outer = _check_int("n_outer", n_outer, 1)
    rng = np.random.default_rng(rng)
    m = min(int(rng.integers(2, 5)), n_outer)
    chosen = rng.choice(n_outer, size=m, replace=False)
    w = np.zeros(n_outer)
    w[chosen] = R_SCALE * (3.0 * rng.random(m) - 2.0)
    return w


def objectworld_theta(weights, size: int, n_inner: int) -> np.ndarray:
    """theta_true of shape (d,) with ``weights[c]`` on feature (c, delta = 3)."""
    weights = np.asarray(weights, dtype=float)
    if weights.ndim != 1:
        raise ValueError(f"weights must be 1-D (n_outer,); got shape {weights.shape}")
    size = _check_int("size", size, REWARD_DELTA + 1)
    n_colours = weights.size + n_inner
    theta = np.zeros(n_colours * (size - 1) + 1)
    idx = [feature_index(c, REWARD_DELTA, n_colours) for c in range(weights.size)]
    theta[idx] = weights
    return theta


def objectworld_task(task_id: str, rng, *, size: int = 32, n_outer: int = 5,
                     n_inner: int = 2, n_demos: int = 32, demo_len: int = 16,
                     weights=None, layout=None) -> Task:
    """
    Build one Objectworld task.

    Parameters
    ----------
    task_id : str
        Name of the task.
    rng : np.random.Generator or int
        Draws, in order: the layout (unless given), the weights (unless given),
        the demonstrations.
    size, n_outer, n_inner : int
        Grid side and colour counts (spec 6.1: 32, 5, 2; spec 6.3: 8, 3, 2).
    n_demos, demo_len : int
        Demonstrations from the soft-optimal policy of the true reward, uniform
        random start states (n_demos may be 0).
    weights : ndarray of shape (n_outer,), optional
        Reward weights (default: drawn by :func:`objectworld_reward_weights`).
    layout : (ndarray of shape (S,), ndarray of shape (S,)), optional
        ``(outer, inner)`` (default: drawn by :func:`objectworld_layout`).

    Returns
    -------
    Task
        ``meta`` holds ``domain`` ("objectworld"), ``size``, ``n_outer``,
        ``n_inner``, ``outer`` (S,), ``inner`` (S,), ``weights`` (n_outer,),
        ``reward_delta`` (3) and ``discount``.

    """
    size = _check_int("size", size, REWARD_DELTA + 1)
    n_outer = _check_int("n_outer", n_outer, 1)
    n_inner = _check_int("n_inner", n_inner, 1)
    n_demos = _check_int("n_demos", n_demos, 0)
    demo_len = _check_int("demo_len", demo_len, 1)
    rng = np.random.default_rng(rng)
    if layout is None:
        outer, inner = objectworld_layout(size, n_outer, n_inner, rng)
    else:
        outer, inner = (np.asarray(a, dtype=np.int64).copy() for a in layout)
        S = size * size
        if outer.shape != (S,) or inner.shape != (S,):
            raise ValueError(
                f"layout arrays must have shape ({S},); got {outer.shape} and {inner.shape}")
    if weights is None:
        weights = objectworld_reward_weights(n_outer, rng)
    weights = np.asarray(weights, dtype=float)
    if weights.shape != (n_outer,):
        raise ValueError(f"weights must have shape ({n_outer},); got shape {weights.shape}")
    features = objectworld_features(outer, inner, size, n_outer, n_inner)
    P = slip_transitions(grid_successors(size), P_INTENDED)
    mdp = TabularMDP(P, features, discount=DISCOUNT)
    theta = objectworld_theta(weights, size, n_inner)
    demos = soft_optimal_demos(mdp, theta, n_demos, demo_len, rng)
    meta = dict(domain="objectworld", size=size, n_outer=n_outer, n_inner=n_inner,
                outer=outer, inner=inner, weights=weights.copy(),
                reward_delta=REWARD_DELTA, discount=DISCOUNT)
    return Task(task_id, mdp, theta, tuple(demos), meta)


def objectworld_tasks(n_tasks: int, size: int = 32, n_outer: int = 5, n_inner: int = 2,
                      n_demos: int = 32, demo_len: int = 16, seed: int = 0) -> list:
    """
    Objectworld benchmark tasks (spec 6.1): each a new layout and a new reward.

    Task i uses its own generator spawned from ``SeedSequence(seed)``, so a task
    does not depend on ``n_tasks`` (the first 3 of 10 tasks equal 3 tasks).

    Returns
    -------
    list of Task
        ids ``"objectworld-{i:03d}"``; see :func:`objectworld_task`.

    """
    n_tasks = _check_int("n_tasks", n_tasks, 0)
    return [objectworld_task(f"objectworld-{i:03d}", rng, size=size, n_outer=n_outer,
                             n_inner=n_inner, n_demos=n_demos, demo_len=demo_len)
            for i, rng in enumerate(task_rngs(seed, n_tasks))]


def objectworld_transfer_task(task: Task, rng, n_demos: int = 0, demo_len: int = 16) -> Task:
    """
    Build the transfer-evaluation instance of an Objectworld task (spec 6.5).

    Same reward weights, freshly sampled layout; ``task_id`` gets ``"/transfer"``.
    By default it has no demonstrations (it is only evaluated).
    """
    meta = task.meta
    if meta.get("domain") != "objectworld":
        raise ValueError(
            f"task must be an Objectworld task; got domain={meta.get('domain')!r}")
    return objectworld_task(task.task_id + "/transfer", rng, size=meta["size"],
                            n_outer=meta["n_outer"], n_inner=meta["n_inner"],
                            n_demos=n_demos, demo_len=demo_len, weights=meta["weights"])


def objectworld_transfer_tasks(tasks, seed: int = 1, n_demos: int = 0,
                               demo_len: int = 16) -> list:
    """:func:`objectworld_transfer_task` for each task, generators spawned from ``seed``."""
    tasks = list(tasks)
    return [objectworld_transfer_task(t, rng, n_demos, demo_len)
            for t, rng in zip(tasks, task_rngs(seed, len(tasks)))]


def small_objectworld_tasks(n_tasks: int = 30, size: int = 8, n_outer: int = 3,
                            n_inner: int = 2, n_demos: int = 5, demo_len: int = 16,
                            seed: int = 0) -> list:
    """
    Small Objectworld (spec 6.3 / Appendix B): one object layout shared by all tasks.

    The layout comes from a generator spawned from ``SeedSequence(seed)`` before
    the per-task ones; each task draws new reward weights and demonstrations.

    Returns
    -------
    list of Task
        ids ``"small-objectworld-{i:03d}"``; ``meta["domain"]`` is "objectworld".

    """
    n_tasks = _check_int("n_tasks", n_tasks, 0)
    layout_seq, task_seq = np.random.SeedSequence(seed).spawn(2)
    layout = objectworld_layout(size, n_outer, n_inner, np.random.default_rng(layout_seq))
    rngs = [np.random.default_rng(c) for c in task_seq.spawn(n_tasks)]
    return [objectworld_task(f"small-objectworld-{i:03d}", rng, size=size, n_outer=n_outer,
                             n_inner=n_inner, n_demos=n_demos, demo_len=demo_len,
                             layout=layout)
            for i, rng in enumerate(rngs)]


def objectworld_feature_names(size: int, n_outer: int, n_inner: int = 1) -> list:
    """
    Name every feature of an Objectworld group (``d_g = (c1 + c2)(n - 1) + 1`` names).

    Feature :func:`~elirl_ros.domains.objectworld.feature_index` ``(c, delta, C)`` is
    ``1[dist_c < delta]``: named ``"outer<c>_d<delta>"`` for an outer colour and
    ``"inner<c - c1>_d<delta>"`` for an inner one; the last column is ``"bias"``.
    """
    C = n_outer + n_inner
    names = [""] * (C * (size - 1) + 1)
    for delta in range(1, size):
        for c in range(C):
            colour = f"outer{c}" if c < n_outer else f"inner{c - n_outer}"
            names[feature_index(c, delta, C)] = f"{colour}_d{delta}"
    names[-1] = "bias"
    return names
