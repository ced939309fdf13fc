"""
Continuous expected value difference for navigation tasks (spec 6.4, 6.5).

For held-out starts ``x0_j``, action sequences are optimised under the learned
reward and under the true reward with the same optimiser, bounds and restart
initialisations (:func:`elirl_ros.core.continuous.optimise_actions`); both are
scored by the TRUE return ``R*(u) = theta_true^T Phi(u)``::

    EVD = mean_j [ R*(u*_j) - R*(u_hat_j) ]

``u*_j`` optimised under ``theta_true``, ``u_hat_j`` under the learned theta.
The sign follows spec 6.5 (lower is better; 0 when the learned reward plans
the same sequences).  It is normally >= 0; it can be slightly negative when
the restarts miss the true reward's global optimum and the learned reward's
plan finds a better one.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import numpy as np

from elirl_ros.core.continuous import ContinuousTask, optimise_actions, reward_and_gradient

__all__ = ["Plans", "plan", "continuous_evd"]


class Plans(NamedTuple):
    """Planned action sequences and their true returns."""

    actions: np.ndarray       # (n_starts, T, m)
    true_return: np.ndarray   # (n_starts,)


def plan(task: ContinuousTask, theta_plan: np.ndarray, theta_true: np.ndarray,
         starts: np.ndarray, horizon: int, *, inits: Sequence[np.ndarray],
         u_max: float) -> Plans:
    """
    Optimise actions under ``theta_plan`` from each start; score them under ``theta_true``.

    Parameters
    ----------
    task : ContinuousTask
        The task model.
    theta_plan : ndarray of shape (d,)
        Reward the sequences are optimised for.
    theta_true : ndarray of shape (d,)
        Reward they are scored by.
    starts : ndarray of shape (n_starts, n)
        Start states.
    horizon : int
        Sequence length T.
    inits : sequence of ndarray of shape (T, m)
        Restart initialisations (the same for every reward).
    u_max : float
        Action bound.

    Returns
    -------
    Plans

    """
    theta_plan = _check(task, theta_plan, "theta_plan")
    theta_true = _check(task, theta_true, "theta_true")
    starts = np.atleast_2d(np.asarray(starts, dtype=np.float64))
    actions, returns = [], []
    for x0 in starts:
        u, _ = optimise_actions(task, theta_plan, x0, horizon, inits=inits, u_max=u_max)
        actions.append(u)
        returns.append(reward_and_gradient(task, theta_true, x0, u)[0])
    return Plans(np.array(actions), np.array(returns))


def continuous_evd(task: ContinuousTask, theta_true: np.ndarray,
                   theta_learned: np.ndarray, starts: np.ndarray, horizon: int, *,
                   inits: Sequence[np.ndarray], u_max: float,
                   optimal: Optional[Plans] = None) -> float:
    """
    Continuous EVD of a learned reward (module docstring).

    Parameters
    ----------
    task : ContinuousTask
        The task model.
    theta_true, theta_learned : ndarray of shape (d,)
        True and learned reward weights.
    starts : ndarray of shape (n_starts, n)
        Held-out start states.
    horizon : int
        Sequence length T.
    inits : sequence of ndarray of shape (T, m)
        Restart initialisations shared by both optimisations.
    u_max : float
        Action bound.
    optimal : Plans, optional
        ``plan(task, theta_true, theta_true, ...)`` computed before (reused
        across learned rewards of one task).

    Returns
    -------
    float

    """
    if optimal is None:
        optimal = plan(task, theta_true, theta_true, starts, horizon, inits=inits, u_max=u_max)
    learned = plan(task, theta_learned, theta_true, starts, horizon, inits=inits, u_max=u_max)
    return float(np.mean(optimal.true_return - learned.true_return))


def _check(task: ContinuousTask, theta, name: str) -> np.ndarray:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (task.n_features,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"{name} must be a finite ndarray of shape ({task.n_features},); "
                         f"got shape {theta.shape}")
    return theta
