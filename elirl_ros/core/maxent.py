"""
Maximum-entropy IRL on tabular MDPs with its exact Hessian (spec section 3).

Ziebart et al. (2008, 2010) as used by Mendez, Shivkumar & Eaton, "Lifelong
Inverse Reinforcement Learning" (NeurIPS 2018).  The reward is state-only and
linear, ``r = F @ theta`` with ``F`` of shape (S, d).

Discounted MDPs (spec 3.1)
    Soft value iteration ``Q[s, a] = r[s] + gamma * sum_s' P[s'|s, a] V[s']``,
    ``V[s] = logsumexp_a Q[s, a]``, ``pi[s, a] = exp(Q[s, a] - V[s])``.
    We run sweeps from ``V = 0`` and finish with soft policy-iteration
    (Newton) steps ``V <- (I - gamma P_pi)^{-1} (r + entropy(pi))``, so the
    fixed point is met to ~1e-12 and the analytic gradient is exact.  The
    sparse systems ``I - gamma P_pi`` are solved by GMRES preconditioned with
    the LU of a recent policy's system (re-factorised when GMRES needs more
    than a few steps); during a fit each evaluation warm-starts from the last.
    NLL ``= -sum_i log pi(a_i|s_i)`` over all demonstration steps (not divided
    by n), gradient ``F^T D - mu_E`` with ``D = D0 + gamma P_pi^T D``,
    ``D0[s] = #visits(s) - gamma sum_i P(s|s_i, a_i)``.

Finite horizon H (spec 3.2, maximum causal entropy)
    ``Q[t, s, a] = r[s] + sum_s' P[s'|s, a] V[t+1, s']``, ``V[H] = 0``,
    ``pi[t]`` acts at time t.  A demo's step t uses ``pi[t]``.  NLL
    ``= -sum_i log pi[t_i](a_i|s_i)``; its exact gradient is
    ``F^T sum_t D[t] - mu_E`` with ``D[0] = b[0]``,
    ``D[t] = b[t] + P_{pi[t-1]}^T D[t-1]`` and sources
    ``b[t, s] = #visits(s at t) - sum_{i: t_i = t-1} P(s|s_i, a_i)``.  For
    deterministic dynamics and demos of length H, ``b[t] = 0`` for t >= 1 and
    ``D`` is exactly the forward visitation from the demonstrations' empirical
    start distribution (times n), as computed by the ``imitation`` library's
    MCE IRL (see :func:`visitation`); with stochastic dynamics it adds the
    zero-mean correction that makes the gradient exact for the NLL above.

Hessians (spec 3.3), all returned PER DEMONSTRATION (divided by n, spec 1)
    ``exact``: with ``G = dV/dtheta`` (``G = F + gamma P_pi G``) and the
    feature advantage ``Delta[s, a] = gamma (P_a(s, .) - P_pi(s, .)) G`` the
    spec's ``F^T X`` simplifies (because ``sum_a pi Delta = 0``) to the
    weighted Gram matrix::

        hess NLL = sum_{s, a} D[s] pi[s, a] Delta[s, a] Delta[s, a]^T

    and, for finite horizon, ``sum_t sum_{s,a} D[t, s] pi[t, s, a]
    Delta_t Delta_t^T`` with ``Delta_t[s, a] = (P_a(s,.) - P_{pi_t}(s,.)) G[t+1]``,
    ``G[t] = F + P_{pi_t} G[t+1]``, ``G[H] = 0``.  It is symmetric by
    construction, PSD whenever D >= 0 (e.g. deterministic dynamics), and is
    projected onto the PSD cone before use.
    ``covariance``: exact covariance of feature counts of the soft policy's
    chain from the uniform start (closed form of spec 3.3; for finite horizon
    the counts are ``sum_{t<H} phi(s_t)``).
    ``sampled``: sample covariance of ``10 n`` rollouts (spec 3.3).
    ``identity``.

The L2 prior: :class:`MaxEntIRL` minimises ``J = NLL + (l2 / 2) ||alpha||^2``
(default ``l2 = 1e-2``, on every weight, bias included: the NLL is flat along
the bias direction, which the prior pins at 0).  ``TaskFit.hessian`` does NOT
include the prior's ``l2 * I`` (it is ``(1/n) hess NLL``, spec section 1).
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import Any, Callable, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt
import scipy.optimize
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elirl_ros.core.base import (BaseLearner, ConvergenceWarning, FitError, FloatArray,
                                 IntArray, TaskFit, f64, project_psd)
from elirl_ros.core.mdp import (Demo, RngLike, TabularMDP, sample_trajectories,
                                validate_demos)

__all__ = [
    "soft_value_iteration",
    "soft_policy",
    "state_visitation",
    "discounted_occupancy",
    "visitation",
    "negative_log_likelihood",
    "hessian_at",
    "HESSIAN_METHODS",
    "MaxEntIRL",
    "NLLObjective",
    "sampled_horizon",
]

#: Accepted values of ``hessian`` / ``method``.
HESSIAN_METHODS = ("exact", "covariance", "sampled", "identity")

_DEFAULT_VI_TOL = 1e-10
_NEWTON_SWITCH = 1e-2   # sweeps until max|dV| < this, then Newton steps
_MAX_SWEEPS = 100       # at most this many sweeps before Newton regardless
_MAX_NEWTON = 100
_STALL_STEPS = 3        # Newton steps without halving the residual: stagnation ...
_STALL_RTOL = 1e-9      # ... accepted as converged when residual <= this * max|V|
# L-BFGS memory: the nested-threshold features make the NLL ill-conditioned;
# a long memory halves the evaluations on 32x32 Objectworld (d = 218).
_LBFGS_MEMORY = 100


# ---------------------------------------------------------------------- #
# small helpers
def _check_mdp(mdp: object) -> TabularMDP:
    if not isinstance(mdp, TabularMDP):
        raise ValueError(f"mdp must be a TabularMDP; got {type(mdp).__name__}")
    return mdp


def _check_vector(mdp: TabularMDP, theta: npt.ArrayLike, name: str = "theta") -> FloatArray:
    try:
        out = np.array(theta, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array; {exc}") from None
    if out.shape != (mdp.n_features,):
        raise ValueError(
            f"{name} must have shape ({mdp.n_features},) (n_features); got shape "
            f"{out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite; got {out!r}")
    return out


def _check_reward(mdp: TabularMDP, reward_in: npt.ArrayLike) -> FloatArray:
    reward = np.asarray(reward_in, dtype=np.float64)
    if reward.shape != (mdp.n_states,):
        raise ValueError(
            f"reward must have shape ({mdp.n_states},) (n_states); got shape "
            f"{reward.shape}")
    if not np.all(np.isfinite(reward)):
        raise ValueError("reward must be finite; got NaN or inf entries")
    return reward


def _check_tol(tol: object, name: str) -> float:
    if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not float(tol) > 0:
        raise ValueError(f"{name} must be a positive float; got {tol!r}")
    return float(tol)


def _gamma(mdp: TabularMDP) -> float:
    """Return the discount of a discounted MDP (callers checked it is one)."""
    assert mdp.discount is not None
    return mdp.discount


def _horizon(mdp: TabularMDP) -> int:
    """Return the horizon of a finite-horizon MDP (callers checked it is one)."""
    assert mdp.horizon is not None
    return mdp.horizon


def _logsumexp_rows(Q: FloatArray) -> FloatArray:
    m = Q.max(axis=-1)
    return f64(m + np.log(np.exp(Q - m[..., None]).sum(axis=-1)))


def _check_pi(mdp: TabularMDP, pi_in: npt.ArrayLike) -> FloatArray:
    pi = np.asarray(pi_in, dtype=np.float64)
    S, A = mdp.n_states, mdp.n_actions
    shape = (_horizon(mdp), S, A) if mdp.is_finite_horizon else (S, A)
    if pi.shape != shape:
        raise ValueError(f"pi must have shape {shape}; got shape {pi.shape}")
    return pi


def _check_start(mdp: TabularMDP, start_in: Optional[npt.ArrayLike]) -> FloatArray:
    S = mdp.n_states
    if start_in is None:
        return np.full(S, 1.0 / S)
    start = np.asarray(start_in, dtype=np.float64)
    if start.shape != (S,) or not np.all(np.isfinite(start)):
        raise ValueError(
            f"start must be a finite ndarray of shape ({S},); got shape {start.shape}")
    return start


# ---------------------------------------------------------------------- #
# soft value iteration
class _Solution(NamedTuple):
    V: FloatArray            # (S,) or (H, S)
    Q: FloatArray            # (S, A) or (H, S, A)
    pi: FloatArray           # (S, A) or (H, S, A)
    lu: Optional["_PolicySystem"]   # of I - gamma P_pi (discounted) or None
    residual: float          # max |T V - V| (0 for finite horizon)
    n_sweeps: int
    n_newton: int


def _bellman(mdp: TabularMDP, r: FloatArray, V: FloatArray, scale: float) -> FloatArray:
    return f64(r[:, None] + scale * (mdp.P @ V).reshape(mdp.n_states, mdp.n_actions))


class _FactorCache:
    """
    Holds the most recent sparse LU, reused as a preconditioner.

    Successive L-BFGS evaluations have nearby policies, so the LU of an earlier
    ``I - gamma P_pi`` is an excellent right preconditioner for GMRES on the
    current one; a fresh factorisation is made only when GMRES stalls.
    """

    def __init__(self) -> None:
        self.lu: Any = None
        self.n_factor = 0
        self.n_gmres = 0


_EMPTY: FloatArray = np.empty(0)   # placeholder V, Q where only pi is needed
_GMRES_MAX_ITER = 12   # Krylov steps before giving up on a stale preconditioner
_GMRES_REFRESH = 8     # more steps than this: refactor so later solves are cheap
_SOLVE_RTOL = 1e-13


def _gmres(matvec: Callable[[FloatArray], FloatArray],
           precond: Callable[[FloatArray], FloatArray], b: FloatArray, rtol: float,
           x0: Optional[FloatArray] = None) -> Tuple[Optional[FloatArray], int]:
    """
    Right-preconditioned GMRES (Givens rotations, no restart).

    Solves ``A x = b`` with ``matvec(v) = A v`` and ``precond(v) ~ A^{-1} v``,
    from the initial guess ``x0 + precond(b - A x0)`` (x0 defaults to 0).
    Returns ``(x, n_iter)``, ``x`` None when the true residual
    ``max|b - A x| <= rtol * max|b|`` is not reached within _GMRES_MAX_ITER steps.
    """
    bnorm = np.max(np.abs(b))
    if bnorm == 0.0:
        return np.zeros_like(b), 0
    if x0 is None:
        x0 = precond(b)
    else:
        x0 = x0 + precond(b - matvec(x0))
    r = b - matvec(x0)
    if np.max(np.abs(r)) <= rtol * bnorm:
        return x0, 0
    m = _GMRES_MAX_ITER
    beta = np.linalg.norm(r)
    Vk = np.empty((m + 1, b.shape[0]))
    Hk = np.zeros((m + 1, m))
    cs = np.zeros(m)
    sn = np.zeros(m)
    g = np.zeros(m + 1)
    g[0] = beta
    Vk[0] = r / beta
    # the 2-norm target is a little tighter than the max-norm test below
    target = 0.1 * rtol * bnorm
    k_used = 0
    for k in range(m):
        w = matvec(precond(Vk[k]))
        for _ in range(2):                        # classical Gram-Schmidt, twice
            h = Vk[:k + 1] @ w
            Hk[:k + 1, k] += h
            w -= h @ Vk[:k + 1]
        hnext = np.linalg.norm(w)
        for j in range(k):                        # apply previous rotations
            t = cs[j] * Hk[j, k] + sn[j] * Hk[j + 1, k]
            Hk[j + 1, k] = -sn[j] * Hk[j, k] + cs[j] * Hk[j + 1, k]
            Hk[j, k] = t
        denom = math.hypot(Hk[k, k], hnext)
        cs[k], sn[k] = Hk[k, k] / denom, hnext / denom
        Hk[k, k] = denom
        g[k + 1] = -sn[k] * g[k]
        g[k] = cs[k] * g[k]
        k_used = k + 1
        if abs(g[k + 1]) <= target or hnext <= 1e-300:
            break
        Vk[k + 1] = w / hnext
    y = np.linalg.solve(np.triu(Hk[:k_used, :k_used]), g[:k_used])
    x = x0 + precond(y @ Vk[:k_used])
    r = b - matvec(x)
    if np.max(np.abs(r)) <= rtol * bnorm:
        return x, k_used
    return None, k_used


class _PolicySystem:
    """
    The linear system ``M = I - coef * P_pi`` of one policy, shape (S, S).

    ``solve(b, trans)`` solves ``M x = b`` (``trans="N"``) or ``M^T x = b``
    (``"T"``), for b of shape (S,) or (S, k): through GMRES preconditioned by
    the cache's LU when one exists (vector right-hand sides), else through a
    fresh sparse LU, which then becomes the cache's. Results are accurate to
    ~1e-13 relative residual either way.

    ``M`` is assembled straight into CSR from the MDP's cached pattern; the
    LU is that of ``M^T`` (whose CSC arrays are M's CSR arrays), so the
    ``trans`` flags are swapped when it is applied.
    """

    def __init__(self, mdp: TabularMDP, pi: FloatArray, coef: float,
                 cache: Optional[_FactorCache] = None):
        S = mdp.n_states
        indptr, indices, entry_pos, diag_pos, entry_row = mdp.policy_pattern()
        data = f64(np.bincount(entry_pos, weights=mdp.P.data * pi.reshape(-1)[entry_row],
                               minlength=indices.shape[0]))
        data *= -coef
        data[diag_pos] += 1.0
        self._arrays = (data, indices, indptr)
        self._M = sp.csr_matrix(self._arrays, shape=(S, S))
        self._cache = cache if cache is not None else _FactorCache()
        self._lu: Any = None

    def _own_lu(self) -> Any:
        if self._lu is None:
            S = self._M.shape[0]
            MT = sp.csc_matrix(self._arrays, shape=(S, S))     # CSC of M^T
            self._lu = spla.splu(MT, permc_spec="MMD_AT_PLUS_A")
            self._cache.lu = self._lu
            self._cache.n_factor += 1
        return self._lu

    def solve(self, b: FloatArray, trans: str = "N", x0: Optional[FloatArray] = None,
              rtol: float = _SOLVE_RTOL) -> FloatArray:
        """
        Solve with M (``trans="N"``) or M^T (``"T"``).

        ``x0`` is an initial guess and ``rtol`` the relative residual accepted
        from GMRES.
        """
        b = np.asarray(b, dtype=np.float64)
        lu_trans = "N" if trans == "T" else "T"      # the LUs are of M^T
        pre = self._cache.lu
        if self._lu is None and pre is not None and b.ndim == 1:
            M = self._M.T if trans == "T" else self._M
            x, n_iter = _gmres(M.__matmul__, lambda v: pre.solve(v, trans=lu_trans),
                               b, rtol, x0)
            self._cache.n_gmres += 1
            if x is not None:
                if n_iter > _GMRES_REFRESH:
                    self._own_lu()   # stale preconditioner: refresh for later solves
                return x
        return f64(self._own_lu().solve(b, trans=lu_trans))


def _solve_discounted(mdp: TabularMDP, r: FloatArray, tol: float,
                      V0: Optional[FloatArray] = None,
                      cache: Optional[_FactorCache] = None) -> _Solution:
    gamma = _gamma(mdp)
    S = mdp.n_states
    cache = cache if cache is not None else _FactorCache()
    V = np.zeros(S) if V0 is None else np.array(V0, dtype=np.float64)
    n_sweeps = 0
    # Sweeps: cheap contraction until close enough for Newton's quadratic phase.
    # A warm start goes straight to Newton: pi(V) does not depend on the
    # (state-only) reward, so the first Newton step from the previous fixed
    # point is its linear prediction V0 + (I - gamma P_pi)^{-1} (r - r_old).
    while V0 is None and n_sweeps < _MAX_SWEEPS:
        Q = _bellman(mdp, r, V, gamma)
        V_new = _logsumexp_rows(Q)
        delta = np.max(np.abs(V_new - V))
        V = V_new
        n_sweeps += 1
        if delta < max(_NEWTON_SWITCH, tol):
            break
    n_newton = 0
    best_residual, n_stalled = np.inf, 0
    while True:
        Q = _bellman(mdp, r, V, gamma)
        V_new = _logsumexp_rows(Q)
        residual = float(np.max(np.abs(V_new - V)))
        v_scale = max(1.0, float(np.max(np.abs(V_new))))
        tol_eff = max(tol, 1e-13 * v_scale)
        # Stagnation: Newton converges quadratically, so a residual that has not
        # halved for _STALL_STEPS steps is the floor set by rounding in the
        # linear solves (~ eps |V| / (1 - gamma)); below _STALL_RTOL * |V| that
        # floor is accepted as convergence, without a warning.
        if residual < 0.5 * best_residual:
            best_residual, n_stalled = residual, 0
        else:
            n_stalled += 1
        stalled = n_stalled >= _STALL_STEPS and best_residual <= _STALL_RTOL * v_scale
        if residual < tol_eff or stalled or n_newton >= _MAX_NEWTON:
            if residual >= tol_eff and not stalled:
                warnings.warn(
                    f"soft value iteration stopped after {n_newton} Newton steps "
                    f"with residual {residual:.3g} >= tol {tol_eff:.3g}",
                    ConvergenceWarning, stacklevel=3)
            V = V_new
            Q = _bellman(mdp, r, V, gamma)
            V = _logsumexp_rows(Q)
            pi = np.exp(Q - V[:, None])
            return _Solution(V, Q, pi, _PolicySystem(mdp, pi, gamma, cache), residual,
                             n_sweeps, n_newton)
        # Newton step = soft policy evaluation of pi(V_new):
        # V = (I - gamma P_pi)^{-1} (r + H(pi)), H(pi) = -sum_a pi log pi.
        # Inexact Newton: the solve need only be as accurate as the quadratic
        # convergence can use (rho^2); the stopping test above is exact.
        logpi = Q - V_new[:, None]
        pi = np.exp(logpi)
        b = r + _entropy(pi, logpi)
        rho = residual / max(1.0, float(np.max(np.abs(b))))
        V = _PolicySystem(mdp, pi, gamma, cache).solve(
            b, x0=V_new, rtol=max(_SOLVE_RTOL, min(1e-6, rho * rho)))
        n_newton += 1


def _entropy(pi: FloatArray, logpi: FloatArray) -> FloatArray:
    """Return ``-sum_a pi log pi`` given both (0 log 0 = 0), ndarray of shape (S,)."""
    return f64(-(pi * logpi).sum(axis=-1))


def _solve_finite(mdp: TabularMDP, r: FloatArray) -> _Solution:
    H, S, A = _horizon(mdp), mdp.n_states, mdp.n_actions
    V = np.zeros((H + 1, S))
    Q = np.empty((H, S, A))
    for t in range(H - 1, -1, -1):
        Q[t] = _bellman(mdp, r, V[t + 1], 1.0)
        V[t] = _logsumexp_rows(Q[t])
    pi = np.exp(Q - V[:H, :, None])
    return _Solution(V[:H], Q, pi, None, 0.0, H, 0)


def _solve(mdp: TabularMDP, r: FloatArray, tol: float,
           V0: Optional[FloatArray] = None,
           cache: Optional[_FactorCache] = None) -> _Solution:
    if mdp.is_finite_horizon:
        return _solve_finite(mdp, r)
    return _solve_discounted(mdp, r, tol, V0, cache)


def soft_value_iteration(mdp: TabularMDP, reward: npt.ArrayLike,
                         tol: float = _DEFAULT_VI_TOL, V0: Optional[npt.ArrayLike] = None
                         ) -> Tuple[FloatArray, FloatArray, FloatArray]:
    """
    Soft (maximum-entropy) value iteration, spec 3.1 / 3.2.

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP (discounted or finite horizon).
    reward : ndarray of shape (S,)
        State reward ``r[s]``.
    tol : float, default 1e-10
        Discounted only: stop when ``max_s |(T V)[s] - V[s]| < tol`` (floored at
        ``1e-13 * max|V|`` for round-off), or when the Newton residual stagnates
        (not halved in 3 steps) at rounding level (``<= 1e-9 * max|V|``; large
        rewards put the floor of the linear solves above ``1e-13 |V|``); a
        ConvergenceWarning only when neither holds after 100 Newton steps.
        Sweeps from ``V0`` (default 0) run
        until ``max|dV| < 1e-2``, then exact soft policy-iteration (Newton)
        steps finish; the finite-horizon recursion is exact and ignores tol.
    V0 : ndarray of shape (S,), optional
        Discounted warm start.

    Returns
    -------
    V : ndarray of shape (S,) — discounted — or (H, S) — ``V[t, s]``, t < H.
    Q : ndarray of shape (S, A) or (H, S, A) — ``Q[t, s, a]``.
    pi : ndarray of shape (S, A) or (H, S, A) — ``pi[t, s, a] = exp(Q - V)``.

    """
    mdp = _check_mdp(mdp)
    r = _check_reward(mdp, reward)
    tol = _check_tol(tol, "tol")
    if V0 is not None:
        if mdp.is_finite_horizon:
            raise ValueError("V0 is only used for discounted MDPs; got V0 for a "
                             f"finite-horizon MDP (H={mdp.horizon})")
    sol = _solve(mdp, r, tol, None if V0 is None else _check_reward(mdp, V0))
    return sol.V, sol.Q, sol.pi


def soft_policy(mdp: TabularMDP, theta: npt.ArrayLike,
                tol: float = _DEFAULT_VI_TOL) -> FloatArray:
    """
    Soft-optimal policy of the reward ``r = F @ theta``.

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    theta : ndarray of shape (d,)
        Reward weights, ``r = features @ theta``.
    tol : float
        Value-iteration tolerance (discounted), see :func:`soft_value_iteration`.

    Returns
    -------
    pi : ndarray of shape (S, A) (discounted) or (H, S, A) (finite horizon;
        ``pi[t]`` acts at time t); rows sum to 1.

    """
    mdp = _check_mdp(mdp)
    return soft_value_iteration(mdp, mdp.features @ _check_vector(mdp, theta), tol)[2]


# ---------------------------------------------------------------------- #
# demonstrations -> sources
class _DemoStats(NamedTuple):
    n_demos: int
    n_steps: int
    mu_E: FloatArray            # (d,)  sum_i phi(s_i)
    state_idx: IntArray         # (N,) s_i
    row_idx: IntArray           # (N,) s_i * A + a_i
    time_idx: IntArray          # (N,) t_i
    source: FloatArray          # (S,) D0 (discounted) or (H, S) b (finite)


def _demo_stats(mdp: TabularMDP, demos: Sequence[Demo]) -> _DemoStats:
    S, A = mdp.n_states, mdp.n_actions
    states = np.concatenate([d[0] for d in demos])
    actions = np.concatenate([d[1] for d in demos])
    times = np.concatenate([np.arange(d[0].shape[0]) for d in demos])
    rows = states * A + actions
    mu_E = mdp.features[states].sum(axis=0)
    if mdp.is_finite_horizon:
        H = _horizon(mdp)
        visits = np.bincount(times * S + states, minlength=H * S).reshape(H, S)
        row_counts = sp.csr_matrix(
            (np.ones(rows.shape[0]), (times, rows)), shape=(H, S * A))
        predicted = np.asarray((row_counts @ mdp.P).todense())  # (H, S)
        source = visits.astype(np.float64)
        source[1:] -= predicted[:-1]
    else:
        visits = np.bincount(states, minlength=S).astype(np.float64)
        row_counts = np.bincount(rows, minlength=S * A).astype(np.float64)
        source = visits - _gamma(mdp) * (mdp.PT @ row_counts)
    return _DemoStats(len(demos), int(states.shape[0]), mu_E, states, rows, times,
                      source)


def _nll_value(mdp: TabularMDP, sol: _Solution, stats: _DemoStats) -> float:
    S, A = mdp.n_states, mdp.n_actions
    if mdp.is_finite_horizon:
        q = sol.Q.reshape(-1)[stats.time_idx * S * A + stats.row_idx]
        v = sol.V.reshape(-1)[stats.time_idx * S + stats.state_idx]
    else:
        q = sol.Q.reshape(-1)[stats.row_idx]
        v = sol.V[stats.state_idx]
    return float(np.sum(v - q))


def _visitation_from_sources(mdp: TabularMDP, sol: _Solution,
                             source: FloatArray) -> FloatArray:
    """
    Propagate a visitation source through the policy's transitions.

    Solve ``D = source + gamma P_pi^T D`` (discounted, D (S,)) or the forward
    recursion ``D[t] = source[t] + P_{pi[t-1]}^T D[t-1]`` (finite, D (H, S)).
    """
    if not mdp.is_finite_horizon:
        assert sol.lu is not None
        return sol.lu.solve(source, trans="T")
    H = _horizon(mdp)
    D = np.empty_like(source)
    D[0] = source[0]
    for t in range(1, H):
        D[t] = source[t] + mdp.PT @ (D[t - 1][:, None] * sol.pi[t - 1]).ravel()
    return D


def _nll_and_grad(mdp: TabularMDP, sol: _Solution, stats: _DemoStats
                  ) -> Tuple[float, FloatArray, FloatArray]:
    D = _visitation_from_sources(mdp, sol, stats.source)
    D_total = D.sum(axis=0) if mdp.is_finite_horizon else D
    grad = mdp.features.T @ D_total - stats.mu_E
    return _nll_value(mdp, sol, stats), grad, D


def state_visitation(mdp: TabularMDP, pi: npt.ArrayLike, demos: Any) -> FloatArray:
    """
    Compute the expected visitation ``D`` whose ``F^T D - mu_E`` is the exact NLL gradient.

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    pi : ndarray of shape (S, A) or (H, S, A)
        The soft policy (from :func:`soft_policy`) at which to differentiate.
    demos : sequence of (states, actions)
        The task's demonstrations (their visits and transitions give ``D0``).

    Returns
    -------
    D : ndarray of shape (S,) (discounted) solving ``D = D0 + gamma P_pi^T D``
        with ``D0[s] = #visits(s) - gamma sum_i P(s|s_i, a_i)`` (spec 3.1); or
        of shape (H, S) (finite horizon) with ``D[0] = b[0]`` and
        ``D[t] = b[t] + P_{pi[t-1]}^T D[t-1]``,
        ``b[t, s] = #visits(s at t) - sum_{i: t_i = t-1} P(s|s_i, a_i)``
        (spec 3.2; see the module docstring).  Gradient:
        ``F^T D - mu_E`` resp. ``F^T D.sum(0) - mu_E``.

    """
    mdp = _check_mdp(mdp)
    pi_a = _check_pi(mdp, pi)
    stats = _demo_stats(mdp, validate_demos(mdp, demos))
    lu = None if mdp.is_finite_horizon else _PolicySystem(mdp, pi_a, _gamma(mdp))
    sol = _Solution(_EMPTY, _EMPTY, pi_a, lu, 0.0, 0, 0)
    return _visitation_from_sources(mdp, sol, stats.source)


def discounted_occupancy(mdp: TabularMDP, pi: npt.ArrayLike,
                         start: Optional[npt.ArrayLike] = None) -> FloatArray:
    """
    Discounted state occupancy of a stationary policy (spec 6.5).

    Parameters
    ----------
    mdp : TabularMDP (discounted)
        The task's MDP.
    pi : ndarray of shape (S, A)
        Stationary policy ``pi[s, a]``.
    start : ndarray of shape (S,), optional
        Start distribution ``mu0`` (uniform ``1/S`` if None).

    Returns
    -------
    D : ndarray of shape (S,) solving ``D = start + gamma P_pi^T D`` (sparse
        LU); sums to ``sum(start) / (1 - gamma)``.

    """
    mdp = _check_mdp(mdp)
    if mdp.is_finite_horizon:
        raise ValueError(
            f"discounted_occupancy needs a discounted MDP; got horizon={mdp.horizon} "
            "(use visitation)")
    return _PolicySystem(mdp, _check_pi(mdp, pi), _gamma(mdp)).solve(
        _check_start(mdp, start), trans="T")


def visitation(mdp: TabularMDP, pi: npt.ArrayLike,
               start: Optional[npt.ArrayLike] = None) -> FloatArray:
    """
    Compute the finite-horizon state visitation, ``imitation``'s MCE occupancy (spec 3.2).

    Parameters
    ----------
    mdp : TabularMDP (finite horizon H)
        The task's MDP.
    pi : ndarray of shape (H, S, A)
        Time-indexed policy ``pi[t, s, a]``.
    start : ndarray of shape (S,), optional
        Start distribution (uniform if None).

    Returns
    -------
    D : ndarray of shape (H, S), ``D[0] = start``,
        ``D[t+1, s'] = sum_{s,a} D[t, s] pi[t, s, a] P(s'|s, a)``.

    """
    mdp = _check_mdp(mdp)
    if not mdp.is_finite_horizon:
        raise ValueError(
            f"visitation needs a finite-horizon MDP; got discount={mdp.discount} "
            "(use discounted_occupancy)")
    pi_a = _check_pi(mdp, pi)
    source = np.zeros((_horizon(mdp), mdp.n_states))
    source[0] = _check_start(mdp, start)
    sol = _Solution(_EMPTY, _EMPTY, pi_a, None, 0.0, 0, 0)
    return _visitation_from_sources(mdp, sol, source)


def negative_log_likelihood(mdp: TabularMDP, demos: Any, theta: npt.ArrayLike,
                            vi_tol: float = _DEFAULT_VI_TOL) -> Tuple[float, FloatArray]:
    """
    Compute the MaxEnt NLL of the demonstrations and its exact gradient (spec 3.1 / 3.2).

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    demos : sequence of (states, actions)
        The task's demonstrations (int arrays).
    theta : ndarray of shape (d,)
        Reward weights, ``r = features @ theta``.
    vi_tol : float
        Soft value-iteration tolerance (discounted).

    Returns
    -------
    value : float
        ``-sum_i log pi(a_i|s_i)`` (discounted) or ``-sum_i log pi[t_i](a_i|s_i)``
        over all demonstration steps, not divided by n.
    gradient : ndarray of shape (d,)
        ``F^T D - mu_E`` with ``D`` from :func:`state_visitation`.

    Notes
    -----
    Finite horizon, the choice spec 3.2 leaves open: this is the EXACT
    gradient of ``-sum_i log pi[t_i](a_i|s_i)``, whose visitation sources
    telescope through the DEMONSTRATED next states
    (``b[t] = #visits at t - sum_{i: t_i = t-1} P(.|s_i, a_i)``), so it equals
    finite differences of the value and is consistent with the Hessian.  It is
    NOT the ``imitation`` library's MCE IRL gradient ``F^T sum_t n D_t - mu_E``
    (``D_t`` forward from the empirical start distribution): the two agree
    for deterministic dynamics with full-length demonstrations, and only in
    expectation under stochastic dynamics (test:
    ``test_finite_horizon_gradient_is_the_exact_one_not_imitations``).

    """
    mdp = _check_mdp(mdp)
    checked = validate_demos(mdp, demos)
    theta_a = _check_vector(mdp, theta)
    vi_tol = _check_tol(vi_tol, "vi_tol")
    sol = _solve(mdp, mdp.features @ theta_a, vi_tol)
    value, grad, _ = _nll_and_grad(mdp, sol, _demo_stats(mdp, checked))
    return value, grad


# ---------------------------------------------------------------------- #
# Hessians (spec 3.3); all return hess NLL-scale quantities, see callers
def _sensitivity_G(mdp: TabularMDP, sol: _Solution) -> FloatArray:
    """``G = dV/dtheta``: (S, d) discounted, (H + 1, S, d) finite (G[H] = 0)."""
    F = mdp.features
    if not mdp.is_finite_horizon:
        assert sol.lu is not None
        return sol.lu.solve(F)
    H, S, A, d = _horizon(mdp), mdp.n_states, mdp.n_actions, mdp.n_features
    G = np.zeros((H + 1, S, d))
    for t in range(H - 1, -1, -1):
        PG = (mdp.P @ G[t + 1]).reshape(S, A, d)
        G[t] = F + np.einsum("sa,sad->sd", sol.pi[t], PG)
    return G


def _exact_hessian_sum(mdp: TabularMDP, sol: _Solution, D: FloatArray,
                       G: FloatArray) -> FloatArray:
    """``hess NLL = sum D pi Delta Delta^T`` (not divided by n), shape (d, d)."""
    S, A, d = mdp.n_states, mdp.n_actions, mdp.n_features

    def gram(pi_t: FloatArray, D_t: FloatArray, G_next: FloatArray,
             scale: float) -> FloatArray:
        PG = (mdp.P @ G_next).reshape(S, A, d)
        mean = np.einsum("sa,sad->sd", pi_t, PG)
        delta = (scale * (PG - mean[:, None, :])).reshape(S * A, d)
        w = (D_t[:, None] * pi_t).reshape(S * A)
        keep = w != 0.0
        dk = delta[keep]
        return f64(dk.T @ (w[keep, None] * dk))

    if not mdp.is_finite_horizon:
        Hs = gram(sol.pi, D, G, _gamma(mdp))
    else:
        Hs = np.zeros((d, d))
        for t in range(_horizon(mdp) - 1):  # Delta at t = H-1 is 0 (G[H] = 0)
            Hs += gram(sol.pi[t], D[t], G[t + 1], 1.0)
    return 0.5 * (Hs + Hs.T)


def _covariance_hessian(mdp: TabularMDP, sol: _Solution, G: FloatArray) -> FloatArray:
    """Closed-form covariance of feature counts from the uniform start, (d, d)."""
    F = mdp.features
    S = mdp.n_states
    mu0 = np.full(S, 1.0 / S)
    if not mdp.is_finite_horizon:
        # x = sum_t gamma^t phi(s_t);  D2 = (I - gamma^2 P_pi^T)^{-1} mu0
        D2 = _PolicySystem(mdp, sol.pi, _gamma(mdp) ** 2).solve(mu0, trans="T")
        Ex = mu0 @ G
        FD = F.T * D2
        Exx = FD @ G + (FD @ G).T - FD @ F
    else:
        # x = sum_{t<H} phi(s_t); p_t forward from mu0, G[t] = E[sum_{u>=t} phi | s_t]
        H = _horizon(mdp)
        p = visitation(mdp, sol.pi, mu0)
        Ex = mu0 @ G[0]
        Exx = np.zeros((F.shape[1], F.shape[1]))
        for t in range(H):
            FD = F.T * p[t]
            FG = FD @ G[t]
            Exx += FG + FG.T - FD @ F
    cov = Exx - np.outer(Ex, Ex)
    return 0.5 * (cov + cov.T)


def sampled_horizon(discount: float) -> int:
    """``T_h = ceil(log(1e-4) / log(gamma))`` (88 for gamma = 0.9), spec 3.3."""
    return int(math.ceil(math.log(1e-4) / math.log(discount)))


def _sampled_hessian(mdp: TabularMDP, sol: _Solution, n_samples: int,
                     rng: np.random.Generator) -> FloatArray:
    """Sample covariance (ddof=1) of feature counts of ``n_samples`` rollouts."""
    F = mdp.features
    if mdp.is_finite_horizon:
        length = _horizon(mdp)
        weights = np.ones(length)
    else:
        length = sampled_horizon(_gamma(mdp))
        weights = f64(_gamma(mdp) ** np.arange(length + 1))
    states, _ = sample_trajectories(mdp, sol.pi, n_samples, length, rng)
    X = np.zeros((n_samples, F.shape[1]))
    for t in range(weights.shape[0]):
        X += weights[t] * F[states[:, t]]
    cov = np.cov(X, rowvar=False, ddof=1).reshape(F.shape[1], F.shape[1])
    return 0.5 * (cov + cov.T)


def _hessian(mdp: TabularMDP, sol: _Solution, stats: _DemoStats, method: str,
             D: Optional[FloatArray], n_sampled: Optional[int],
             rng: np.random.Generator) -> FloatArray:
    """Per-demonstration Hessian (before PSD projection), shape (d, d)."""
    d = mdp.n_features
    if method == "identity":
        return np.eye(d)
    if method == "sampled":
        n = 10 * stats.n_demos if n_sampled is None else n_sampled
        return _sampled_hessian(mdp, sol, n, rng)
    G = _sensitivity_G(mdp, sol)
    if method == "covariance":
        return _covariance_hessian(mdp, sol, G)
    if D is None:
        D = _visitation_from_sources(mdp, sol, stats.source)
    return _exact_hessian_sum(mdp, sol, D, G) / stats.n_demos


def _check_method(method: object) -> str:
    if method not in HESSIAN_METHODS:
        raise ValueError(
            f"hessian method must be one of {HESSIAN_METHODS}; got {method!r}")
    return method


def _check_n_sampled(n_sampled: object) -> Optional[int]:
    if n_sampled is None:
        return None
    if (isinstance(n_sampled, bool) or not isinstance(n_sampled, numbers.Integral)
            or n_sampled < 2):
        raise ValueError(f"n_sampled must be None or an integer >= 2; got {n_sampled!r}")
    return int(n_sampled)


def hessian_at(mdp: TabularMDP, demos: Any, theta: npt.ArrayLike, method: str = "exact", *,
               n_sampled: Optional[int] = None, seed: RngLike = 0,
               vi_tol: float = _DEFAULT_VI_TOL, project: bool = True) -> FloatArray:
    """
    Per-demonstration Hessian of the MaxEnt NLL at ``theta`` (spec 1, 3.3).

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    demos : sequence of (states, actions)
        The task's demonstrations (int arrays).
    theta : ndarray of shape (d,)
        Reward weights at which to evaluate the Hessian.
    method : {"exact", "covariance", "sampled", "identity"}
        ``exact``: ``(1/n) hess NLL(theta)`` (module docstring);
        ``covariance``: closed-form covariance of discounted (finite horizon:
        summed) feature counts of the soft policy from the uniform start;
        ``sampled``: sample covariance of ``n_sampled`` (default ``10 n``)
        rollouts of ``T_h = ceil(log 1e-4 / log gamma)`` steps (finite
        horizon: H steps) from uniform starts; ``identity``.
    n_sampled : int, optional
        Rollouts for ``sampled`` (>= 2).
    seed : int or numpy.random.Generator
        Randomness for ``sampled``.
    vi_tol : float
        Soft value-iteration tolerance.
    project : bool, default True
        Symmetrise and clip negative eigenvalues (spec 2, step 2); with False
        the symmetric matrix is returned as computed.

    Returns
    -------
    ndarray of shape (d, d)

    """
    mdp = _check_mdp(mdp)
    checked = validate_demos(mdp, demos)
    theta_a = _check_vector(mdp, theta)
    method = _check_method(method)
    n_checked = _check_n_sampled(n_sampled)
    vi_tol = _check_tol(vi_tol, "vi_tol")
    sol = _solve(mdp, mdp.features @ theta_a, vi_tol)
    stats = _demo_stats(mdp, checked)
    hess = _hessian(mdp, sol, stats, method, None, n_checked, np.random.default_rng(seed))
    if not np.all(np.isfinite(hess)):
        raise FitError(f"{method} Hessian is not finite at theta={theta_a!r}")
    return project_psd(hess) if project else hess


# ---------------------------------------------------------------------- #
# divergence test
_RECEDE_REACH = 10.0   # probe this many times the fit's drift beyond alpha


def _recedes(mdp: TabularMDP, stats: _DemoStats, vi_tol: float, alpha: FloatArray,
             iterates: Sequence[FloatArray], nll: float) -> bool:
    """
    Whether the NLL has no finite minimiser along the fit's drift (divergence).

    With ``u`` the drift over the second half of the iterates
    (``alpha - iterates[len // 2]``, else ``alpha - iterates[0]``) and
    ``R = _RECEDE_REACH``, the fit diverged when the NLL is still no larger at
    ``alpha + R u`` and at ``alpha + 2 R u`` than at ``alpha`` (to within
    ``1e-9 max(1, |NLL|)``, the accuracy of the value iteration), i.e. alpha
    moved along a direction in which the NLL keeps flattening toward its
    infimum.  At a finite minimiser the NLL rises along every non-flat
    direction and a fit stopped short moves less than R times its drift
    from its optimum, so neither counts.  Directions in which the NLL is exactly
    flat (the bias) are never drift directions (their gradient is zero).
    """
    ref = iterates[len(iterates) // 2] if len(iterates) > 2 else iterates[0]
    u = alpha - ref
    if not np.any(u):
        u = alpha - iterates[0]
        if not np.any(u):
            return False
    noise = 1e-9 * max(1.0, abs(nll))
    F = mdp.features
    previous = nll
    for reach in (_RECEDE_REACH, 2.0 * _RECEDE_REACH):
        theta = alpha + reach * u
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            sol = _solve(mdp, F @ theta, vi_tol)
        value = _nll_value(mdp, sol, stats)
        if not np.isfinite(value) or value > previous + noise:
            return False
        previous = value
    return True


class NLLObjective:
    """
    A task's MaxEnt NLL at ELIRL's scale, ``f(theta) = scale * NLL(theta)``.

    The :class:`elirl_ros.core.variants.EncodingObjective` of direct encoding:
    ``scale`` defaults to ``2 / n`` (n demonstrations), so that a quadratic
    NLL gives ELIRL's encoder exactly (see :mod:`elirl_ros.core.variants`).
    ``f(theta)`` returns ``(value, gradient)``; ``f.hessian(theta)`` the exact
    Hessian ``scale * hess NLL(theta)`` (spec 3.3 ``exact``, not projected).
    Every evaluation solves value iteration from scratch (``warm_start=False``,
    the default), so ``f`` is a pure function of ``theta`` and direct
    encoding is deterministic whatever was evaluated before; with
    ``warm_start=True`` each solve starts from the previous one (faster,
    results then depend on the evaluation history at rounding level).

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    demos : sequence of (states, actions)
        The task's demonstrations.
    scale : float, optional
        Default ``2 / n``.
    vi_tol : float
        Soft value-iteration tolerance.
    warm_start : bool, default False
        See above.

    """

    def __init__(self, mdp: TabularMDP, demos: Any, *, scale: Optional[float] = None,
                 vi_tol: float = _DEFAULT_VI_TOL, warm_start: bool = False) -> None:
        self.warm_start = bool(warm_start)
        self.mdp = _check_mdp(mdp)
        self._stats = _demo_stats(self.mdp, validate_demos(self.mdp, demos))
        self.scale = 2.0 / self._stats.n_demos if scale is None else float(scale)
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a positive float; got scale={scale!r}")
        self.vi_tol = _check_tol(vi_tol, "vi_tol")
        self._V: Optional[FloatArray] = None
        self._cache = _FactorCache()

    def _solution(self, theta: npt.ArrayLike) -> _Solution:
        th = _check_vector(self.mdp, theta)
        if not self.warm_start:
            return _solve(self.mdp, self.mdp.features @ th, self.vi_tol)
        sol = _solve(self.mdp, self.mdp.features @ th, self.vi_tol, self._V, self._cache)
        if not self.mdp.is_finite_horizon:
            self._V = sol.V
        return sol

    def __call__(self, theta: FloatArray) -> Tuple[float, FloatArray]:
        """Return ``(scale * NLL(theta), scale * grad NLL(theta))``."""
        value, grad, _ = _nll_and_grad(self.mdp, self._solution(theta), self._stats)
        return self.scale * value, self.scale * grad

    def hessian(self, theta: FloatArray) -> FloatArray:
        """Return ``scale * hess NLL(theta)``, ndarray of shape (d, d) (exact, symmetric)."""
        sol = self._solution(theta)
        rng = np.random.default_rng(0)          # unused by "exact"
        per_demo = _hessian(self.mdp, sol, self._stats, "exact", None, None, rng)
        return (self.scale * self._stats.n_demos) * per_demo


class _FitCache:
    """State shared by one fit's objective evaluations (warm starts, counts)."""

    def __init__(self) -> None:
        self.V: Optional[FloatArray] = None
        self.n_eval = 0
        self.lu = _FactorCache()


# ---------------------------------------------------------------------- #
class MaxEntIRL(BaseLearner):
    """
    Single-task MaxEnt IRL with L-BFGS and a Hessian for ELIRL (spec 3).

    Minimises ``J(alpha) = NLL(alpha) + (l2 / 2) ||alpha||^2`` where NLL is
    summed over all demonstration steps (spec 3.1 / 3.2), then computes the
    per-demonstration Hessian ``H`` (spec 1, 3.3) at the optimum.

    Parameters
    ----------
    hessian : {"exact", "covariance", "sampled", "identity"}, default "exact"
    l2 : float, default 1e-2
        Weight of the L2 prior on every entry of alpha (bias included).
        ``TaskFit.hessian`` does not include the prior's ``l2 * I``.
        With ``l2 = 0`` the NLL may have no finite minimiser; the fit still
        stops (tolerance / ``max_iter``) and reports ``converged``.
    tol : float, default 1e-8
        Relative tolerance: L-BFGS (scipy's L-BFGS-B, memory 100) stops when
        the relative reduction of J is below ``tol`` (scipy's ``ftol``) or
        ``max|grad J| <= tol * max(1, |J(init)|)``.
    max_iter : int, default 500
        L-BFGS iteration cap.
    vi_tol : float, default 1e-10
        Soft value-iteration tolerance (discounted MDPs).
    n_sampled : int, optional
        Rollouts for ``hessian="sampled"`` (default ``10 n``).
    seed : int, default 0
        Seed for ``hessian="sampled"``.

    """

    def __init__(self, hessian: str = "exact", *, l2: float = 1e-2, tol: float = 1e-8,
                 max_iter: int = 500, vi_tol: float = _DEFAULT_VI_TOL,
                 n_sampled: Optional[int] = None, seed: int = 0) -> None:
        self.hessian = hessian
        self.l2 = l2
        self.tol = tol
        self.max_iter = max_iter
        self.vi_tol = vi_tol
        self.n_sampled = n_sampled
        self.seed = seed

    def __repr__(self) -> str:
        return (f"MaxEntIRL(hessian={self.hessian!r}, l2={self.l2!r}, tol={self.tol!r}, "
                f"max_iter={self.max_iter!r}, vi_tol={self.vi_tol!r}, "
                f"n_sampled={self.n_sampled!r}, seed={self.seed!r})")

    def _validate_params(self) -> Tuple[str, float, float, int, float, Optional[int]]:
        method = _check_method(self.hessian)
        l2 = self.l2
        if (isinstance(l2, bool) or not isinstance(l2, numbers.Real)
                or not np.isfinite(l2) or l2 < 0):
            raise ValueError(f"l2 must be a finite float >= 0; got l2={l2!r}")
        tol = _check_tol(self.tol, "tol")
        if (isinstance(self.max_iter, bool) or not isinstance(self.max_iter, numbers.Integral)
                or self.max_iter < 1):
            raise ValueError(f"max_iter must be an integer >= 1; got {self.max_iter!r}")
        vi_tol = _check_tol(self.vi_tol, "vi_tol")
        n_sampled = _check_n_sampled(self.n_sampled)
        return method, float(l2), tol, int(self.max_iter), vi_tol, n_sampled

    def encoding_objective(self, mdp: TabularMDP, demos: Any) -> NLLObjective:
        """Return the task's :class:`NLLObjective` (``(2/n) NLL``) for direct encoding."""
        return NLLObjective(mdp, demos, vi_tol=_check_tol(self.vi_tol, "vi_tol"))

    def fit(self, mdp: TabularMDP, demos: Any, init: Optional[npt.ArrayLike] = None, *,
            prior_mean: Optional[npt.ArrayLike] = None, prior_weight: float = 0.0
            ) -> TaskFit:
        """
        Fit alpha and the Hessian on one task (optionally a MAP fit).

        Parameters
        ----------
        mdp : TabularMDP
            The task's MDP.
        demos : sequence of (states, actions)
            Validated with :func:`elirl_ros.core.mdp.validate_demos`.
        init : ndarray of shape (d,), optional
            Warm start (default zeros).
        prior_mean : ndarray of shape (d,), optional
            Centre ``m`` of a Gaussian prior: the fit minimises
            ``NLL + (l2/2) ||alpha||^2 + (prior_weight/2) ||alpha - m||^2``
            (the MAP base learner of :mod:`elirl_ros.core.variants`, with
            ``m = L s``).  ``prior_weight`` is in units of the summed NLL.
            ``TaskFit.hessian`` stays the NLL's; ``TaskFit.objective`` and
            ``grad_norm`` include the prior.  With ``prior_weight = 0`` (or
            no mean) the fit is the plain one, bit for bit.
        prior_weight : float >= 0, default 0
            Weight of that prior (0: no prior).

        Returns
        -------
        TaskFit
            Also stored as ``self.result_``.

        Raises
        ------
        ValueError
            On invalid parameters or input.
        FitError
            If alpha, the NLL or the Hessian is not finite.

        """
        method, l2, tol, max_iter, vi_tol, n_sampled = self._validate_params()
        mdp = _check_mdp(mdp)
        checked = validate_demos(mdp, demos)
        x0 = np.zeros(mdp.n_features) if init is None else _check_vector(mdp, init, "init")
        stats = _demo_stats(mdp, checked)
        F = mdp.features
        cache = _FitCache()
        w = float(prior_weight)
        if not (math.isfinite(w) and w >= 0):
            raise ValueError(f"prior_weight must be a finite float >= 0; got {prior_weight!r}")
        if w > 0.0 and prior_mean is not None:
            m = _check_vector(mdp, prior_mean, "prior_mean")

            def penalty(theta: FloatArray) -> Tuple[float, FloatArray]:
                r = theta - m
                return (float(0.5 * l2 * theta @ theta + 0.5 * w * r @ r),
                        l2 * theta + w * r)
        else:
            w = 0.0

            def penalty(theta: FloatArray) -> Tuple[float, FloatArray]:
                return float(0.5 * l2 * theta @ theta), l2 * theta

        def objective(theta: FloatArray) -> Tuple[float, FloatArray]:
            cache.n_eval += 1
            if not np.all(np.isfinite(theta)):
                raise FitError(f"L-BFGS produced a non-finite alpha: {theta!r}")
            sol = _solve(mdp, F @ theta, vi_tol, cache.V, cache.lu)
            if not np.all(np.isfinite(sol.V)):
                return np.inf, np.zeros_like(theta)
            if not mdp.is_finite_horizon:
                cache.V = sol.V
            value, grad, _ = _nll_and_grad(mdp, sol, stats)
            pen_value, pen_grad = penalty(theta)
            return float(value + pen_value), grad + pen_grad

        f0 = objective(x0)[0]
        gtol = tol * max(1.0, abs(f0))
        iterates = [x0]
        res = scipy.optimize.minimize(
            objective, x0, jac=True, method="L-BFGS-B",
            callback=lambda xk: iterates.append(np.array(xk, dtype=np.float64)),
            options={"maxiter": max_iter, "ftol": tol, "gtol": gtol,
                     "maxfun": 20 * max_iter + 20, "maxcor": _LBFGS_MEMORY})
        alpha = np.asarray(res.x, dtype=np.float64)
        if not np.all(np.isfinite(alpha)):
            raise FitError(f"MaxEnt IRL produced a non-finite alpha: {alpha!r}")
        sol = _solve(mdp, F @ alpha, vi_tol, cache.V)
        nll, grad_nll, D = _nll_and_grad(mdp, sol, stats)
        pen_value, pen_grad = penalty(alpha)
        grad = grad_nll + pen_grad
        objective_value = nll + pen_value
        grad_norm = float(np.max(np.abs(grad)))
        if not (np.isfinite(nll) and np.isfinite(grad_norm)):
            raise FitError(f"MaxEnt IRL NLL is not finite at alpha (nll={nll!r})")
        converged = bool(res.success) or grad_norm <= gtol
        message = str(res.message)
        diverged = l2 == 0.0 and w == 0.0 and _recedes(mdp, stats, vi_tol, alpha, iterates, nll)
        if diverged:
            converged = False
            message = ("diverged: the NLL has no finite minimiser (it keeps decreasing "
                       f"along the fit's drift direction); optimiser: {message}")
            warnings.warn(
                f"MaxEnt IRL did not converge after {res.nit} iterations: the NLL has no "
                "finite minimiser (alpha grows without bound while the NLL flattens; "
                f"stopped at max|alpha| = {float(np.max(np.abs(alpha))):.3g}); "
                "use l2 > 0 for a finite alpha", ConvergenceWarning, stacklevel=2)
        elif not converged:
            warnings.warn(
                f"MaxEnt IRL did not converge after {res.nit} iterations "
                f"(max|grad J| = {grad_norm:.3g}, {message})",
                ConvergenceWarning, stacklevel=2)
        hess = _hessian(mdp, sol, stats, method, D, n_sampled,
                        np.random.default_rng(self.seed))
        if not np.all(np.isfinite(hess)):
            raise FitError(f"{method} Hessian is not finite at alpha={alpha!r}")
        result = TaskFit(
            alpha=alpha, hessian=project_psd(hess), n_demos=stats.n_demos,
            nll=nll, iterations=int(res.nit), converged=converged, diverged=diverged,
            message=message,
            grad_norm=grad_norm, hessian_method=method, objective=float(objective_value),
            n_evaluations=cache.n_eval)
        self.result_ = result
        return result
