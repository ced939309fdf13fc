"""
Shared pieces of the benchmark domains: the task record and demonstration sampling.

A :class:`Task` bundles one benchmark task: its tabular MDP
(:class:`elirl_ros.core.mdp.TabularMDP`), the true reward weights ``theta_true``
(so that ``r(s) = features[s] @ theta_true`` exactly), the demonstrations sampled
from the soft-optimal policy of that reward (spec 6.1-6.3) and domain metadata.

Demonstrations are ``(states, actions)`` pairs of integer arrays of equal length
T: ``actions[t]`` is taken in ``states[t]`` (the layout of the
``elirl_msgs/Demonstration`` message; the state reached after the last action is
not stored).

Transitions are handled as a scipy CSR matrix of shape (S*A, S) whose row
``s * A + a`` is ``P(. | s, a)`` (the layout ``TabularMDP`` accepts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from elirl_ros.core.maxent import soft_policy
from elirl_ros.core.mdp import TabularMDP, sample_demos

__all__ = [
    "Task",
    "sample_trajectories",
    "soft_optimal_demos",
    "task_rngs",
    "slip_transitions",
    "transition_csr",
]


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Task:
    """
    One benchmark task (immutable record).

    Parameters
    ----------
    task_id : str
        Non-empty unique id (used as ``TaskDescription.task_id``).
    mdp : TabularMDP
        The task's MDP (:class:`elirl_ros.core.mdp.TabularMDP`); ``mdp.features``
        has shape (S, d), bias column included.
    theta_true : ndarray of shape (d,)
        True reward weights; the true reward is ``mdp.features @ theta_true``.
    demos : sequence of (ndarray of shape (T,), ndarray of shape (T,))
        Demonstrations ``(states, actions)``, integer arrays; stored as a tuple of
        read-only int64 arrays.
    meta : dict
        Domain metadata (layout, reward parameters); see each generator. Stored as a
        shallow copy whose ndarray values are read-only copies.

    """

    task_id: str
    mdp: TabularMDP
    theta_true: np.ndarray
    demos: tuple = ()
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.task_id, str) or not self.task_id:
            raise ValueError(f"task_id must be a non-empty str; got task_id={self.task_id!r}")
        if not isinstance(self.mdp, TabularMDP):
            raise ValueError(f"mdp must be a TabularMDP; got {type(self.mdp).__name__}")
        features = self.mdp.features
        n_states, d = features.shape
        n_actions = self.mdp.n_actions
        theta = np.asarray(self.theta_true, dtype=float)
        if theta.shape != (d,):
            raise ValueError(
                f"theta_true must have shape ({d},) to match features of shape "
                f"{features.shape}; got shape {theta.shape}")
        object.__setattr__(self, "theta_true", _readonly(theta))
        demos = []
        for i, demo in enumerate(self.demos):
            if len(demo) != 2:
                raise ValueError(
                    f"demos[{i}] must be a (states, actions) pair; got {len(demo)} items")
            states = np.asarray(demo[0])
            actions = np.asarray(demo[1])
            if states.ndim != 1 or states.shape != actions.shape or states.size == 0:
                raise ValueError(
                    f"demos[{i}]: states and actions must be non-empty 1-D arrays of equal "
                    f"length; got shapes {states.shape} and {actions.shape}")
            for name, arr, bound in (("states", states, n_states),
                                     ("actions", actions, n_actions)):
                if not np.issubdtype(arr.dtype, np.integer):
                    raise ValueError(
                        f"demos[{i}] {name} must be integers; got dtype {arr.dtype}")
                if arr.min() < 0 or arr.max() >= bound:
                    raise ValueError(
                        f"demos[{i}] {name} must lie in [0, {bound}); got values in "
                        f"[{arr.min()}, {arr.max()}]")
            demos.append((_readonly(states.astype(np.int64)),
                          _readonly(actions.astype(np.int64))))
        object.__setattr__(self, "demos", tuple(demos))
        object.__setattr__(self, "meta", {
            k: _readonly(v) if isinstance(v, np.ndarray) else v for k, v in self.meta.items()})

    @property
    def reward(self) -> np.ndarray:
        """True state reward, ndarray of shape (S,): ``features @ theta_true``."""
        return np.asarray(self.mdp.features) @ self.theta_true


def transition_csr(P, n_states: int | None = None, n_actions: int | None = None):
    """
    Return transitions as a CSR matrix of shape (S*A, S).

    Parameters
    ----------
    P : TabularMDP, ndarray of shape (S, A, S) or sparse matrix of shape (S*A, S)
        A ``TabularMDP`` (its ``P`` is returned as is, not copied), dense transitions
        ``P[s, a, s']`` or sparse rows ``s * A + a``.
    n_states, n_actions : int, optional
        Needed only to check a sparse matrix's shape.

    Returns
    -------
    csr_matrix of shape (S*A, S)

    """
    if isinstance(P, TabularMDP):
        return P.P                       # already canonical CSR (treat as read-only)
    if sp.issparse(P):
        P = sp.csr_matrix(P, dtype=float)
        if n_states is not None and n_actions is not None and \
                P.shape != (n_states * n_actions, n_states):
            raise ValueError(
                f"sparse P must have shape ({n_states * n_actions}, {n_states}); "
                f"got {P.shape}")
        P.sum_duplicates()
        return P
    P = np.asarray(P, dtype=float)
    if P.ndim != 3 or P.shape[0] != P.shape[2]:
        raise ValueError(f"dense P must have shape (S, A, S); got shape {P.shape}")
    S, A, _ = P.shape
    return sp.csr_matrix(P.reshape(S * A, S))


def slip_transitions(successors: np.ndarray, p_intended: float = 0.7) -> sp.csr_matrix:
    """
    Transitions where the intended action's move happens with ``p_intended``.

    Each other action's move happens with ``(1 - p_intended) / (A - 1)``
    (spec 6.1 and 6.2: 0.7 / 0.075 with A = 5).

    Parameters
    ----------
    successors : ndarray of shape (S, A)
        ``successors[s, b]`` is the state reached when the move of action b
        happens in state s.
    p_intended : float
        Probability of the intended move, in [0, 1].

    Returns
    -------
    csr_matrix of shape (S*A, S)
        Row ``s * A + a`` is ``P(. | s, a)``; duplicate successors are summed.

    """
    successors = np.asarray(successors)
    if successors.ndim != 2 or not np.issubdtype(successors.dtype, np.integer):
        raise ValueError(
            f"successors must be an integer array of shape (S, A); got shape "
            f"{successors.shape}, dtype {successors.dtype}")
    if not 0.0 <= p_intended <= 1.0:
        raise ValueError(f"p_intended must be in [0, 1]; got p_intended={p_intended}")
    S, A = successors.shape
    if A < 2:
        raise ValueError(f"slip transitions need at least 2 actions; got A={A}")
    p_other = (1.0 - p_intended) / (A - 1)
    # rows[s, a, b] = s*A + a ; cols[s, a, b] = successors[s, b]
    rows = np.broadcast_to(np.arange(S * A).reshape(S, A, 1), (S, A, A))
    cols = np.broadcast_to(successors[:, None, :], (S, A, A))
    probs = np.where(np.eye(A, dtype=bool), p_intended, p_other)
    probs = np.broadcast_to(probs[None], (S, A, A))
    P = sp.coo_matrix((probs.ravel(), (rows.ravel(), cols.ravel())), shape=(S * A, S))
    P = P.tocsr()
    P.sum_duplicates()
    P.eliminate_zeros()
    return P


def sample_trajectories(mdp, pi, n: int, length: int, rng, start=None):
    """
    Sample ``n`` trajectories of ``length`` steps from policy ``pi``.

    A thin wrapper of :func:`elirl_ros.core.mdp.sample_demos` (the one
    vectorised sampler; its draw order is fixed) that also takes dense or
    sparse transitions: all trajectories advance together, actions are drawn by
    inverse CDF over ``pi[s]``, next states by inverse CDF over the sparse row
    ``P[s * A + a]``.

    Parameters
    ----------
    mdp : TabularMDP, ndarray of shape (S, A, S) or sparse matrix of shape (S*A, S)
        The dynamics.
    pi : ndarray of shape (S, A) or (H, S, A)
        Stochastic policy (time-indexed: ``pi[t]`` acts at time t), rows sum to 1.
    n : int
        Number of trajectories (>= 0).
    length : int
        Steps per trajectory, T >= 1.
    rng : np.random.Generator or int
        Source of randomness (an int seeds a new generator).
    start : None, int, ndarray of shape (S,) float, or ndarray of shape (n,) int
        ``None``: uniform random start states. An int: that start state for all.
        A float array of shape (S,): a start distribution. An integer array of
        shape (n,): the start state of each trajectory.

    Returns
    -------
    list of (ndarray of shape (T,), ndarray of shape (T,))
        ``(states, actions)`` int64 pairs; ``actions[t]`` is taken in ``states[t]``.

    """
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer; got n={n!r}")
    if isinstance(length, bool) or int(length) != length or length < 1:
        raise ValueError(f"length must be a positive integer; got length={length!r}")
    return sample_demos(transition_csr(mdp), pi, int(n), int(length), rng, start)


def soft_optimal_demos(mdp: TabularMDP, theta, n_demos: int, length: int, rng) -> list:
    """
    Sample demonstrations from the soft-optimal policy of ``theta`` (spec 6.1-6.3).

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    theta : ndarray of shape (d,)
        The true reward weights.
    n_demos : int
        Number of demonstrations; 0 draws nothing (and solves nothing).
    length : int
        Steps per demonstration.
    rng : np.random.Generator or int
        Source of randomness.

    Returns
    -------
    list of (ndarray of shape (length,), ndarray of shape (length,))
        As :func:`sample_trajectories`, uniform random start states.

    """
    if not n_demos:
        return []
    return sample_trajectories(mdp, soft_policy(mdp, theta), n_demos, length, rng)


def task_rngs(seed, n_tasks: int) -> list:
    """Return one generator per task, spawned from ``SeedSequence(seed)`` (in task order)."""
    return [np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(n_tasks)]
