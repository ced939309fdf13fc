"""
MTMLIRL: multi-task maximum-likelihood IRL by EM over reward clusters.

Babes, Marivate, Subramanian & Littman (2011), "Apprenticeship learning about
multiple intentions", ICML; the batch peer of ELIRL in the paper's Appendix B
(spec 6.3). Every demonstration unit ``u`` (a task's demonstrations together,
``unit="task"``, or each trajectory alone, ``unit="trajectory"`` as in Babes et
al.) is assumed to come from one of ``K`` reward clusters with weights
``theta[j]`` and prior ``rho[j]``. EM alternates

* E-step: ``z[u, j] ∝ rho[j] · P(demos_u | theta[j])``, the likelihood being the
  product over demonstrated steps of the Boltzmann (soft-optimal) policy
  ``pi_j(a|s) = exp(Q_j(s,a) − V_j(s))`` of the soft value iteration of spec 3.1
  (the same policy model as single-task MaxEnt IRL, so the comparison isolates
  the clustering);
* M-step: ``rho[j] = mean_u z[u, j]`` and, for each cluster, MLIRL: ``n_steps``
  steps of gradient ascent with a fixed ``learning_rate`` on the weighted
  log-likelihood ``Σ_u z[u, j] log P(demos_u | theta[j])`` (Babes et al. used
  the sum, not the mean; the spec's hyper-parameters are 8 clusters, 20 EM
  steps, 50 MLIRL steps of learning rate 0.003).

The gradient of the weighted log-likelihood is exact (spec 3.1 with weighted
demonstration statistics): ``∇ = μ_E − Fᵀ D`` with ``μ_E = Σ_u z_u Σ φ(s_i)``,
``D = D₀ + γ P_πᵀ D`` and ``D₀ = Σ_u z_u (visits_u − γ Σ_i P(·|s_i, a_i))``.
All tasks must share one MDP (MTMLIRL's assumption: a common state space, e.g.
the small Objectworld with its fixed object layout).

A task's reward is the weight vector of its maximum-a-posteriori cluster given
all its demonstrations.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.special import logsumexp

from elirl_ros.core.maxent import soft_value_iteration

__all__ = ["MTMLIRL", "weighted_log_likelihood", "DemoStatistics"]

_DENSE_MAX_STATES = 400


class DemoStatistics:
    """
    Sufficient statistics of demonstration units on one discounted MDP.

    Parameters
    ----------
    mdp : TabularMDP
        Discounted MDP (``mdp.P`` CSR of shape (S*A, S), ``mdp.features`` (S, d)).
    units : sequence of sequences of (states, actions)
        ``units[u]`` is the list of demonstrations that form unit ``u``.

    Attributes
    ----------
    d0_terms : ndarray of shape (U, S)
        ``visits_u(s) − γ Σ_i P(s | s_i, a_i)`` per unit (spec 3.1's D₀).
    mu_e : ndarray of shape (U, d)
        Undiscounted empirical feature counts ``Σ_i φ(s_i)`` per unit.
    step_unit, step_state, step_action : ndarray of shape (N,)
        Unit, state and action of every demonstrated step.

    """

    def __init__(self, mdp, units):
        if mdp.discount is None:
            raise ValueError(
                "MTMLIRL needs a discounted MDP (spec 3.1); got horizon="
                f"{mdp.horizon!r} and discount=None")
        n_states, n_actions = mdp.n_states, mdp.n_actions
        P = sp.csr_matrix(mdp.P)
        self.n_units = len(units)
        if self.n_units == 0:
            raise ValueError("MTMLIRL needs at least one demonstration unit; got 0")
        step_unit, step_state, step_action = [], [], []
        for u, demos in enumerate(units):
            if len(demos) == 0:
                raise ValueError(f"unit {u} has no demonstrations; each unit needs >= 1")
            for j, (states, actions) in enumerate(demos):
                states = np.asarray(states)
                actions = np.asarray(actions)
                if states.shape != actions.shape or states.ndim != 1 or states.size == 0:
                    raise ValueError(
                        f"unit {u} demo {j}: states and actions must be non-empty 1-D "
                        f"arrays of equal length; got shapes {states.shape} and {actions.shape}")
                if not (np.issubdtype(states.dtype, np.integer)
                        and np.issubdtype(actions.dtype, np.integer)):
                    raise ValueError(
                        f"unit {u} demo {j}: states and actions must be integer arrays; got "
                        f"dtypes {states.dtype} and {actions.dtype}")
                bad_s = (states < 0) | (states >= n_states)
                bad_a = (actions < 0) | (actions >= n_actions)
                if bad_s.any() or bad_a.any():
                    raise ValueError(
                        f"unit {u} demo {j}: state/action out of range (S={n_states}, "
                        f"A={n_actions}); got states {states[bad_s][:3].tolist()} actions "
                        f"{actions[bad_a][:3].tolist()}")
                step_unit.append(np.full(states.size, u, dtype=np.int64))
                step_state.append(states.astype(np.int64))
                step_action.append(actions.astype(np.int64))
        self.step_unit = np.concatenate(step_unit)
        self.step_state = np.concatenate(step_state)
        self.step_action = np.concatenate(step_action)
        rows = self.step_state * n_actions + self.step_action
        U = self.n_units
        # visits[u, s] and sa_counts[u, s*A + a] as sparse count matrices.
        visits = sp.csr_matrix(
            (np.ones(rows.size), (self.step_unit, self.step_state)), shape=(U, n_states))
        sa_counts = sp.csr_matrix(
            (np.ones(rows.size), (self.step_unit, rows)), shape=(U, n_states * n_actions))
        expected_next = (sa_counts @ P).toarray()                       # (U, S)
        self.d0_terms = visits.toarray() - mdp.discount * expected_next  # (U, S)
        self.mu_e = visits @ np.asarray(mdp.features, dtype=float)       # (U, d)
        # Dense P[s, a, s'] for small MDPs (see _soft_vi_dense).
        self.dense_P = (P.toarray().reshape(n_states, n_actions, n_states)
                        if n_states <= _DENSE_MAX_STATES else None)


def _lse_rows(Q):
    """Row-wise log-sum-exp of a (S, A) array (stable)."""
    top = Q.max(axis=1)
    return top + np.log(np.exp(Q - top[:, None]).sum(axis=1))


def _soft_vi_dense(P, r, gamma, tol, V0=None, max_sweeps=100000):
    """
    Soft value iteration on a dense P (S, A, S): sweeps, then Newton steps.

    The fixed point of ``V = logsumexp_a (r + γ P V)`` (spec 3.1) to ``tol``,
    the same fixed point as :func:`elirl_ros.core.maxent.soft_value_iteration`,
    which MTMLIRL uses for larger MDPs (dense algebra is much faster on the
    small shared-state-space MDPs MTMLIRL is run on).

    Returns
    -------
    V : (S,), Q : (S, A), pi : (S, A), P_pi : (S, S)

    """
    S = P.shape[0]
    if V0 is None:      # sweeps to get near the fixed point; warm starts skip them
        V = np.zeros(S)
        for _ in range(max_sweeps):
            V_new = _lse_rows(r[:, None] + gamma * (P @ V))
            delta = np.max(np.abs(V_new - V))
            V = V_new
            if delta < 1e-3:
                break
    else:
        V = np.array(V0, dtype=float)
    eye = np.eye(S)
    for _ in range(100):
        Q = r[:, None] + gamma * (P @ V)
        V_new = _lse_rows(Q)
        pi = np.exp(Q - V_new[:, None])
        P_pi = np.einsum("sa,sat->st", pi, P)
        step = V_new - V
        if np.max(np.abs(step)) < max(tol, 1e-13 * np.max(np.abs(V_new))):
            return V_new, Q, pi, P_pi
        V = V + np.linalg.solve(eye - gamma * P_pi, step)
    raise FloatingPointError("soft value iteration did not converge in 100 Newton steps")


def _policy_matrix(mdp, pi):
    """P_π of shape (S, S): ``P_π[s, s'] = Σ_a π[s, a] P(s'|s, a)``."""
    n_states, n_actions = mdp.n_states, mdp.n_actions
    P = sp.csr_matrix(mdp.P)
    weights = sp.diags(np.asarray(pi, dtype=float).reshape(-1))
    collapse = sp.csr_matrix(
        (np.ones(n_states * n_actions),
         (np.repeat(np.arange(n_states), n_actions), np.arange(n_states * n_actions))),
        shape=(n_states, n_states * n_actions))
    return (collapse @ weights @ P).tocsc()


def weighted_log_likelihood(mdp, stats, theta, weights, vi_tol=1e-10, V0=None,
                            return_value=False):
    """
    Per-unit log-likelihoods and the gradient of their weighted sum.

    Parameters
    ----------
    mdp : TabularMDP
        Discounted MDP shared by all units.
    stats : DemoStatistics
        Statistics of the units on ``mdp``.
    theta : ndarray of shape (d,)
        Reward weights, ``r = mdp.features @ theta``.
    weights : ndarray of shape (U,)
        Non-negative unit weights ``z[:, j]``.
    vi_tol : float
        Soft value iteration tolerance (the gradient is exact at convergence).
    V0 : ndarray of shape (S,), optional
        Warm start of the soft value iteration.
    return_value : bool
        Also return the soft value V (S,) (a warm start for the next call).

    Returns
    -------
    unit_ll : ndarray of shape (U,)
        ``log P(demos_u | theta) = Σ_i log π(a_i | s_i)`` per unit.
    grad : ndarray of shape (d,)
        ``∇_θ Σ_u weights[u] · unit_ll[u]`` (spec 3.1 gradient, sign flipped).
    V : ndarray of shape (S,)
        Only with ``return_value=True``.

    """
    features = np.asarray(mdp.features, dtype=float)
    theta = np.asarray(theta, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if theta.shape != (features.shape[1],):
        raise ValueError(
            f"theta must have shape ({features.shape[1]},); got shape {theta.shape}")
    if weights.shape != (stats.n_units,):
        raise ValueError(
            f"weights must have shape ({stats.n_units},); got shape {weights.shape}")
    dense = stats.dense_P
    if dense is not None:
        V, Q, pi, P_pi = _soft_vi_dense(dense, features @ theta, mdp.discount, vi_tol, V0)
    else:
        V, Q, pi = soft_value_iteration(mdp, features @ theta, tol=vi_tol, V0=V0)
    log_pi = np.asarray(Q) - np.asarray(V)[:, None]
    step_ll = log_pi[stats.step_state, stats.step_action]
    unit_ll = np.bincount(stats.step_unit, weights=step_ll, minlength=stats.n_units)
    d0 = weights @ stats.d0_terms                                    # (S,)
    mu_e = weights @ stats.mu_e                                      # (d,)
    if dense is not None:
        D = np.linalg.solve(np.eye(mdp.n_states) - mdp.discount * P_pi.T, d0)
    else:
        P_pi = _policy_matrix(mdp, pi)
        system = (sp.identity(mdp.n_states, format="csc") - mdp.discount * P_pi.T).tocsc()
        D = spla.spsolve(system, d0)
    grad = mu_e - features.T @ D
    if return_value:
        return unit_ll, grad, V
    return unit_ll, grad


class MTMLIRL:
    """
    Multi-task maximum-likelihood IRL (EM over reward clusters), in batch.

    Parameters
    ----------
    n_clusters : int
        Number of reward clusters K (spec 6.3: 8).
    n_em_iter : int
        EM iterations (spec 6.3: 20).
    n_steps : int
        MLIRL gradient-ascent steps per cluster per M-step (spec 6.3: 50).
    learning_rate : float
        Fixed MLIRL step size on the summed log-likelihood (spec 6.3: 0.003).
    unit : {"task", "trajectory"}
        What EM clusters: each task's demonstrations together (the task label is
        known to every method in the protocol) or each trajectory alone (Babes et
        al.'s original setting).
    init_low, init_high : float
        Cluster weights start ``U[init_low, init_high]^d`` (default ``U[0, 1]``,
        the original MaxEnt initialisation).
    vi_tol : float
        Soft value iteration tolerance.
    seed : int or numpy.random.Generator
        Randomness of the initialisation.

    Attributes (after fit)
    ----------------------
    theta_ : ndarray of shape (K, d)
        Cluster reward weights.
    rho_ : ndarray of shape (K,)
        Cluster priors.
    responsibilities_ : ndarray of shape (U, K)
        Final E-step posteriors of the units.
    task_cluster_ : ndarray of shape (T,)
        MAP cluster of each task given all its demonstrations.
    task_theta_ : ndarray of shape (T, d)
        ``theta_[task_cluster_]``: each task's learned reward.
    log_likelihood_ : ndarray of shape (n_em_iter + 1,)
        Marginal log-likelihood ``Σ_u log Σ_j rho_j P(demos_u|theta_j)`` before
        each M-step and after the last one.
    fit_time_ : float
        Wall-clock seconds of ``fit``.

    """

    def __init__(self, *, n_clusters=8, n_em_iter=20, n_steps=50, learning_rate=0.003,
                 unit="task", init_low=0.0, init_high=1.0, vi_tol=1e-10, seed=0):
        self.n_clusters = n_clusters
        self.n_em_iter = n_em_iter
        self.n_steps = n_steps
        self.learning_rate = learning_rate
        self.unit = unit
        self.init_low = init_low
        self.init_high = init_high
        self.vi_tol = vi_tol
        self.seed = seed

    def _validate(self):
        for name in ("n_clusters", "n_em_iter", "n_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < (
                    1 if name != "n_em_iter" else 0):
                raise ValueError(f"{name} must be a positive int; got {name}={value!r}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(
                f"learning_rate must be a finite positive float; got "
                f"learning_rate={self.learning_rate!r}")
        if self.unit not in ("task", "trajectory"):
            raise ValueError(
                f"unit must be 'task' or 'trajectory'; got unit={self.unit!r}")
        if not self.init_low <= self.init_high:
            raise ValueError(
                f"init_low must be <= init_high; got init_low={self.init_low!r}, "
                f"init_high={self.init_high!r}")

    def _e_step(self, unit_ll):
        """Posteriors z (U, K) and the marginal log-likelihood from ll (U, K)."""
        with np.errstate(divide="ignore"):
            log_joint = unit_ll + np.log(self.rho_)[None, :]
        log_marginal = logsumexp(log_joint, axis=1)
        z = np.exp(log_joint - log_marginal[:, None])
        return z, float(log_marginal.sum())

    def _all_unit_ll(self, mdp, stats):
        ll = np.empty((stats.n_units, self.n_clusters))
        zero = np.zeros(stats.n_units)
        for j in range(self.n_clusters):
            ll[:, j], _ = weighted_log_likelihood(mdp, stats, self.theta_[j], zero,
                                                  self.vi_tol)
        return ll

    def fit(self, mdp, task_demos):
        """
        Fit K reward clusters to all tasks' demonstrations (batch).

        Parameters
        ----------
        mdp : TabularMDP
            The discounted MDP every task shares.
        task_demos : sequence of sequences of (states, actions)
            ``task_demos[t]`` are task t's demonstrations.

        Returns
        -------
        self

        """
        self._validate()
        if len(task_demos) == 0:
            raise ValueError("task_demos must hold at least one task; got 0 tasks")
        start = time.perf_counter()
        if self.unit == "task":
            units = [list(demos) for demos in task_demos]
            unit_task = np.arange(len(task_demos))
        else:
            units = [[demo] for demos in task_demos for demo in demos]
            unit_task = np.repeat(np.arange(len(task_demos)),
                                  [len(demos) for demos in task_demos])
        for t, demos in enumerate(task_demos):
            if len(demos) == 0:
                raise ValueError(f"task {t} has no demonstrations; each task needs >= 1")
        stats = DemoStatistics(mdp, units)
        rng = np.random.default_rng(self.seed)
        d = np.asarray(mdp.features).shape[1]
        self.theta_ = rng.uniform(self.init_low, self.init_high, size=(self.n_clusters, d))
        self.rho_ = np.full(self.n_clusters, 1.0 / self.n_clusters)
        history = []
        unit_ll = self._all_unit_ll(mdp, stats)
        for _ in range(self.n_em_iter):
            z, total = self._e_step(unit_ll)
            history.append(total)
            self.rho_ = z.mean(axis=0)
            for j in range(self.n_clusters):
                if self.rho_[j] == 0.0:
                    continue          # a dead cluster keeps its weights
                theta = self.theta_[j].copy()
                V = None
                for _ in range(self.n_steps):
                    _, grad, V = weighted_log_likelihood(mdp, stats, theta, z[:, j],
                                                         self.vi_tol, V0=V, return_value=True)
                    theta = theta + self.learning_rate * grad
                if not np.all(np.isfinite(theta)):
                    raise FloatingPointError(
                        f"MTMLIRL cluster {j} diverged (non-finite weights); lower "
                        f"learning_rate={self.learning_rate!r}")
                self.theta_[j] = theta
            unit_ll = self._all_unit_ll(mdp, stats)
        z, total = self._e_step(unit_ll)
        history.append(total)
        self.responsibilities_ = z
        self.log_likelihood_ = np.asarray(history)
        # MAP cluster of each task given all its units.
        n_tasks = len(task_demos)
        task_ll = np.zeros((n_tasks, self.n_clusters))
        np.add.at(task_ll, unit_task, unit_ll)
        with np.errstate(divide="ignore"):
            task_post = task_ll + np.log(self.rho_)[None, :]
        self.task_cluster_ = np.argmax(task_post, axis=1)
        self.task_theta_ = self.theta_[self.task_cluster_].copy()
        self.fit_time_ = time.perf_counter() - start
        return self
