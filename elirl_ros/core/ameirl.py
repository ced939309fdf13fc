"""
AME-IRL: Laplace-approximated maximum-entropy IRL in continuous spaces (spec 4).

Levine & Koltun (2012), "Continuous inverse optimal control with locally
optimal examples", as Appendix D of Mendez, Shivkumar & Eaton (NeurIPS 2018)
uses it.  For one demonstration (start ``x0``, actions ``u``, ``d_u = T m``)
with ``g_i = dR_i/du`` and ``H_i = d^2 R_i/du^2`` (through the dynamics,
:mod:`elirl_ros.core.continuous`), ``g_r = sum_i theta_i g_i`` and
``H_r = sum_i theta_i H_i``, the Laplace log-likelihood (spec 4, Appendix D.1) is::

    log P(u | theta) = 1/2 g_r^T H_r^{-1} g_r + 1/2 log|-H_r| - (d_u / 2) log 2 pi

It is the exact log-density of ``u`` under ``P(u) ∝ exp(R(u))`` when ``R`` is
quadratic in ``u`` (linear dynamics, quadratic features).  It is defined only
where ``-H_r`` is positive definite (the feasible set Theta_+, convex because
``H_r`` is linear in theta); towards its boundary ``log|-H_r| -> -inf``, so the
NLL is a barrier and its minimiser lies inside.

Evaluation in O(T) (per likelihood evaluation: linear in T)
    ``R`` is exactly quadratic in ``du`` along the linear-dynamics chain of
    :func:`elirl_ros.core.continuous.stage_terms`, so ``-log P`` is the log of a
    Gaussian integral over ``du[0], ..., du[T-1]``, done backward in time (a
    Riccati recursion, the block-LDL^T of ``H_r`` in reverse time order)::

        Q_xx = C_xx + A^T P A   Q_xu = C_xu + A^T P B   Q_uu = C_uu + B^T P B
        q_x  = c_x + A^T p      q_u  = c_u + B^T p      M = -Q_uu   (must be PD)
        P <- Q_xx + Q_xu M^{-1} Q_ux,   p <- q_x + Q_xu M^{-1} q_u
        log P(u) = sum_t [ -1/2 q_u^T M^{-1} q_u + 1/2 log|M| - (m/2) log 2 pi ]

    ``-H_r`` is PD exactly when every ``M[t]`` is.  The gradient,
    ``dlogP/dtheta_i = g_i^T h - 1/2 h^T H_i h + 1/2 tr(H_r^{-1} H_i)`` with
    ``h = H_r^{-1} g_r``, comes from a forward pass: the Newton step
    ``z* = (dx*, du*)`` (``du*[t] = M^{-1}(q_u + Q_ux dx*[t])``, ``h = -du*``) and
    the covariances ``Sigma[t] = Cov z[t]`` of the Gaussian ``∝ exp(model)``
    (``tr(H_r^{-1} H_i) = -sum_t <C_i[t], Sigma[t]>``)::

        dlogP/dtheta_i = -sum_t ( c_i[t].z*[t] + 1/2 z*[t]^T C_i[t] z*[t]
                                  + 1/2 <C_i[t], Sigma[t]> )

    Cost O(T d (n+m)^2 + T (n+m)^3) per demonstration and evaluation, the
    stage terms computed once per fit (O(T d (n+m)^2)).

Dense evaluation (``AMEIRL(evaluation="auto")``'s choice for short demonstrations)
    The fit's default up to :data:`DENSE_MAX_ACTIONS` action entries per
    demonstration.
    From the dense ``g_i``, ``H_i`` (built once per fit; the ``exact`` and
    ``covariance`` Hessians reuse them): ``M = -theta . H`` in one product over
    all demonstrations, its Cholesky ``L`` and ``M^{-1}`` (LAPACK ``potri``),
    ``log P = -1/2 g_r^T M^{-1} g_r + sum log diag L - (D/2) log 2 pi`` and
    ``dlogP/dtheta_i = g_i^T h - 1/2 <h h^T + M^{-1}, H_i>``.  O(d (Tm)^2 +
    (Tm)^3) per demonstration and evaluation but a few BLAS/LAPACK calls instead
    of the Riccati pass's Python loop over T: at 8 demonstrations x T = 50,
    d = 20 an evaluation takes about a quarter of the time
    (``benchmarks/results/ameirl.md``).  The same values to rounding (tests).

Hessians handed to ELIRL (``TaskFit.hessian``, per demonstration, PSD)
    ``exact``: ``(1/n) hess NLL(alpha)``, the observed information.  With
    ``v_i = g_i - H_i h``, differentiating the gradient above gives::

        d^2 log P / dtheta_i dtheta_j = v_j^T H_r^{-1} v_i - 1/2 tr(H_r^{-1} H_i H_r^{-1} H_j)

    SIGN OF THE TRACE TERM: Appendix D's printed D.2 has ``+1/2 tr(...)``; the
    finite-difference test ``test_core_ameirl.py::test_nll_hessian_matches_fd``
    settles it as MINUS (the printed sign gives an error of ~200 %), as spec 4
    says.  So ``hess NLL = V^T (-H_r)^{-1} V + 1/2 [<X_i, X_j>]`` with
    ``X_i = L^{-1} H_i L^{-T}``, ``-H_r = L L^T``: a sum of two Gram matrices, PSD.
    Computed densely once per fit: O(d T^2 m^2) to build ``g``, ``H`` and
    O(d (T m)^3) for the ``X_i`` (the only cubic step; it runs once, not per
    evaluation).
    ``covariance``: the sample covariance of the feature counts
    ``Phi(u') = sum_t phi(x'[t+1], u'[t])`` of action sequences ``u'`` drawn
    from each demonstration's Laplace model ``N(u - h, (-H_r)^{-1})`` at alpha,
    rolled out through the NONLINEAR dynamics and features, averaged over the
    demonstrations.  It is the continuous counterpart of the discrete
    ``covariance``/``sampled`` Hessian: for ``P(u) ∝ exp(theta^T Phi(u))`` the
    NLL Hessian per demonstration is ``Cov_P[Phi]``; the exact one equals the
    covariance only in the quadratic model, the sampled one also sees how the
    features vary away from the demonstration (``spread`` scales the sample
    standard deviation).
    ``perturbed``: the sample covariance of ``Phi(u + spread * eps)``,
    ``eps ~ N(0, I)``, over each demonstration's actions perturbed by noise of a
    FIXED size (``spread`` in action units), averaged over demonstrations.  It
    does not shrink as the fitted reward sharpens, so features near (not only
    on) the demonstrated paths get curvature: a more global measure, like the
    discrete ``covariance``.  Its scale is that of the feature counts, not of
    ``1/|alpha|^2`` as for ``exact``.
    ``identity``.

    For features quadratic in ``u`` the ``covariance`` Hessian's expectation IS
    the exact one (Gaussian moments: ``Cov[Phi_i, Phi_j] = v_i^T (-H_r)^{-1} v_j
    + 1/2 tr(H_r^{-1} H_i H_r^{-1} H_j)``); they differ by the non-quadratic
    features' higher-order terms and by sampling noise.

Where ``-H_r`` is not PD (documented behaviour, never NaN)
    :func:`laplace_log_likelihood` raises :class:`NotNegativeDefiniteError`
    (a ``ValueError``) naming the demonstration and time step.  ``AMEIRL.fit``
    only ever evaluates feasible theta: it starts from ``init`` (or zeros) and,
    if that is infeasible, increases the weights of the concave features
    (``control_cost``, ``goal_distance``) geometrically until ``-H_r`` is PD
    for every demonstration (a :class:`~elirl_ros.core.base.FitError` when no
    such start exists); its line search halves any step that would leave the
    feasible set.  So alpha is always a feasible, finite point.

The fit minimises ``J = NLL + (l2 / 2) |alpha|^2`` (default ``l2 = 1e-2``): an
exactly optimal demonstration has ``g_r = 0`` and ``log P = 1/2 log|-H_r|``
grows without bound with the reward's scale, so the prior sets the scale.
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import (Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple,
                    TypeVar)

import numpy as np
import scipy.linalg

from elirl_ros.core.base import (BaseLearner, ConvergenceWarning, FitError, TaskFit,
                                 project_psd)
from elirl_ros.core.continuous import (ContinuousTask, StageTerms, reward_derivatives,
                                       feature_counts, stage_terms,
                                       validate_continuous_demos)
from elirl_ros.core.errors import ElirlError

__all__ = [
    "AME_HESSIAN_METHODS",
    "AME_EVALUATIONS",
    "DENSE_MAX_ACTIONS",
    "DenseTerms",
    "dense_terms",
    "dense_laplace_log_likelihood",
    "NotNegativeDefiniteError",
    "DemoTerms",
    "demo_terms",
    "laplace_log_likelihood",
    "dense_log_likelihood",
    "nll_hessian",
    "AMEIRL",
]

#: Accepted values of ``AMEIRL(hessian=...)``.
AME_HESSIAN_METHODS = ("exact", "covariance", "perturbed", "identity")

_LOG_2PI = math.log(2.0 * math.pi)

#: ``objective(theta) -> (J, grad J)``.
_Objective = Callable[[np.ndarray], Tuple[float, np.ndarray]]


class NotNegativeDefiniteError(ElirlError, ValueError):
    """``-H_r`` is not positive definite: the Laplace likelihood is undefined."""


class DemoTerms(NamedTuple):
    """Stage terms of demonstrations of equal length, stacked (leading axis N)."""

    positions: np.ndarray   # (N,) positions of these demos in the fit's demo list
    A: np.ndarray       # (N, T, n, n)
    B: np.ndarray       # (N, T, n, m)
    c: np.ndarray       # (N, d, T, q)
    C: np.ndarray       # (N, d, T, q, q)


def demo_terms(task: ContinuousTask, demos: Sequence[Tuple[np.ndarray, np.ndarray]]
               ) -> Tuple[List[DemoTerms], List[StageTerms]]:
    """
    Stage terms of every demonstration, batched by length.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    demos : list of (states (T, n), actions (T, m))
        Validated demonstrations; ``states[0]`` is the start.

    Returns
    -------
    batches : list of DemoTerms
        One per distinct T.
    terms : list of StageTerms
        Per demonstration, in input order.

    """
    terms = [stage_terms(task, xs[0], us) for xs, us in demos]
    by_T: Dict[int, List[int]] = {}
    for k, (_, us) in enumerate(demos):
        by_T.setdefault(us.shape[0], []).append(k)
    batches = []
    for T in sorted(by_T):
        idx = by_T[T]
        batches.append(DemoTerms(
            positions=np.array(idx), A=np.stack([terms[k].A for k in idx]),
            B=np.stack([terms[k].B for k in idx]), c=np.stack([terms[k].c for k in idx]),
            C=np.stack([terms[k].C for k in idx])))
    return batches, terms


def _batch_loglik(theta: np.ndarray, b: DemoTerms, need_grad: bool
                  ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Riccati pass over one batch: (log P (N,), grad (N, d) or None)."""
    N, d, T, q = b.c.shape
    n = b.A.shape[2]
    c = np.einsum("i,nitq->ntq", theta, b.c)
    C = np.einsum("i,nitab->ntab", theta, b.C)
    A, B = b.A, b.B
    At, Bt = A.transpose(0, 1, 3, 2), B.transpose(0, 1, 3, 2)
    P = np.zeros((N, n, n))
    p = np.zeros((N, n))
    logp = np.zeros(N)
    K = np.empty((T, N, q - n, n))
    k = np.empty((T, N, q - n))
    Minv = np.empty((T, N, q - n, q - n))
    m = q - n
    for t in range(T - 1, -1, -1):
        PA = P @ A[:, t]
        PB = P @ B[:, t]
        Qxx = C[:, t, :n, :n] + At[:, t] @ PA
        Qxu = C[:, t, :n, n:] + At[:, t] @ PB
        Quu = C[:, t, n:, n:] + Bt[:, t] @ PB
        qx = c[:, t, :n] + np.einsum("nji,nj->ni", A[:, t], p)
        qu = c[:, t, n:] + np.einsum("nji,nj->ni", B[:, t], p)
        M = -0.5 * (Quu + Quu.transpose(0, 2, 1))
        try:
            Lc = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            bad = [int(b.positions[j]) for j in range(N)
                   if np.linalg.eigvalsh(M[j]).min() <= 0 or not np.all(np.isfinite(M[j]))]
            raise NotNegativeDefiniteError(
                f"-H_r is not positive definite for demonstration(s) {bad} (time step {t}): "
                "the Laplace likelihood is undefined at this theta") from None
        Mi = np.linalg.inv(M)
        Mi = 0.5 * (Mi + Mi.transpose(0, 2, 1))
        kt = np.einsum("nab,nb->na", Mi, qu)
        Kt = Mi @ Qxu.transpose(0, 2, 1)
        logp += (-0.5 * np.einsum("na,na->n", qu, kt)
                 + np.log(np.diagonal(Lc, axis1=1, axis2=2)).sum(axis=1) - 0.5 * m * _LOG_2PI)
        P = Qxx + Qxu @ Kt
        P = 0.5 * (P + P.transpose(0, 2, 1))
        p = qx + np.einsum("nab,nb->na", Qxu, kt)
        K[t], k[t], Minv[t] = Kt, kt, Mi
    if not need_grad:
        return logp, None
    Z = np.empty((N, T, q))
    S = np.empty((N, T, q, q))
    dx = np.zeros((N, n))
    Sx = np.zeros((N, n, n))
    for t in range(T):
        du = k[t] + np.einsum("nab,nb->na", K[t], dx)
        Z[:, t, :n], Z[:, t, n:] = dx, du
        SxK = Sx @ K[t].transpose(0, 2, 1)
        S[:, t, :n, :n] = Sx
        S[:, t, :n, n:] = SxK
        S[:, t, n:, :n] = SxK.transpose(0, 2, 1)
        S[:, t, n:, n:] = K[t] @ SxK + Minv[t]
        AB = np.concatenate([A[:, t], B[:, t]], axis=2)            # (N, n, q)
        dx = np.einsum("naq,nq->na", AB, Z[:, t])
        Sx = AB @ S[:, t] @ AB.transpose(0, 2, 1)
        Sx = 0.5 * (Sx + Sx.transpose(0, 2, 1))
    lin = np.einsum("nitq,ntq->ni", b.c, Z)
    quad = np.einsum("nitab,ntab->ni", b.C, 0.5 * (Z[..., :, None] * Z[..., None, :] + S))
    return logp, -(lin + quad)


def laplace_log_likelihood(theta: np.ndarray, batches: Sequence[DemoTerms],
                           need_grad: bool = True) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """
    Laplace log-likelihood of every demonstration and its gradient in theta.

    Parameters
    ----------
    theta : ndarray of shape (d,)
        Reward weights.
    batches : list of DemoTerms
        From :func:`demo_terms`.
    need_grad : bool
        Whether to compute the gradient (the forward pass).

    Returns
    -------
    logp : ndarray of shape (n_demos,)
        ``log P(u_k | theta)`` per demonstration (input order).
    grad : ndarray of shape (n_demos, d) or None
        ``d log P(u_k | theta) / d theta``.

    Raises
    ------
    ValueError
        If theta is not a finite vector of shape (d,) (a NaN theta has no
        likelihood: it is refused, not propagated).
    NotNegativeDefiniteError
        If ``-H_r`` is not positive definite for some demonstration.

    """
    return _over_batches(theta, batches, batches[0].c.shape[1], _batch_loglik, need_grad)


_B = TypeVar("_B", DemoTerms, "DenseTerms")


def _over_batches(theta: object, batches: Sequence[_B], d: int,
                  one: Callable[[np.ndarray, _B, bool], Tuple[np.ndarray, Optional[np.ndarray]]],
                  need_grad: bool) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Check theta, run ``one`` on every batch, scatter to input order: (logp, grad)."""
    theta = _check_vector(theta, d, "theta")
    n_demos = sum(b.positions.size for b in batches)
    logp = np.empty(n_demos)
    grad = np.empty((n_demos, d)) if need_grad else None
    for b in batches:
        lp, gr = one(theta, b, need_grad)
        logp[b.positions] = lp
        if grad is not None:
            grad[b.positions] = gr
    return logp, grad


#: ``AMEIRL(evaluation="auto")`` evaluates densely when every demonstration has at
#: most this many action entries (T m) and the dense Hessians fit in
#: :data:`DENSE_MAX_BYTES`; the Riccati recursion otherwise (its per-step work is
#: Python-loop bound, the dense one is a few BLAS calls per demonstration but
#: O((T m)^3)): at 8 demonstrations x T = 50 x m = 2, d = 20, about 4x faster.
DENSE_MAX_ACTIONS = 160
DENSE_MAX_BYTES = 256 * 2 ** 20

#: Accepted values of ``AMEIRL(evaluation=...)``.
AME_EVALUATIONS = ("auto", "dense", "riccati")


class DenseTerms(NamedTuple):
    """Dense derivatives of demonstrations of equal length, stacked (N demonstrations)."""

    positions: np.ndarray   # (N,) positions of these demos in the fit's demo list
    g: np.ndarray           # (N, d, D) per-feature gradients g_i = dR_i/du
    H: np.ndarray           # (d, N, D, D) per-feature Hessians, feature-major


def dense_terms(derivatives: Sequence[Tuple[np.ndarray, np.ndarray]]) -> List[DenseTerms]:
    """
    Stack :func:`~elirl_ros.core.continuous.reward_derivatives` outputs by length.

    Parameters
    ----------
    derivatives : list of (g (d, D), H (d, D, D))
        Per demonstration, in the fit's order.

    Returns
    -------
    list of DenseTerms
        One per distinct ``D = T m``.

    """
    by_D: Dict[int, List[int]] = {}
    for k, (g, _) in enumerate(derivatives):
        by_D.setdefault(g.shape[1], []).append(k)
    out = []
    for D in sorted(by_D):
        idx = by_D[D]
        out.append(DenseTerms(positions=np.array(idx),
                              g=np.stack([derivatives[k][0] for k in idx]),
                              H=np.ascontiguousarray(
                                  np.stack([derivatives[k][1] for k in idx], axis=1))))
    return out


def dense_laplace_log_likelihood(theta: np.ndarray, batches: Sequence[DenseTerms],
                                 need_grad: bool = True
                                 ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """
    Compute :func:`laplace_log_likelihood` from dense derivatives (same values).

    Per demonstration, with ``M = -H_r = L L^T``: ``log P = -1/2 g_r^T M^{-1} g_r +
    sum log diag L - (D/2) log 2 pi`` and, with ``h = H_r^{-1} g_r`` and
    ``Q = h h^T + M^{-1}``, ``dlogP/dtheta_i = g_i^T h - 1/2 <Q, H_i>``: one product
    ``theta . H`` over all demonstrations, one Cholesky and one inverse each, one
    matrix-vector product for the gradient; no loop over time steps.

    Parameters
    ----------
    theta : ndarray of shape (d,)
        Reward weights.
    batches : list of DenseTerms
        From :func:`dense_terms`.
    need_grad : bool
        Whether to compute the gradient.

    Returns
    -------
    logp : ndarray of shape (n_demos,)
    grad : ndarray of shape (n_demos, d) or None

    Raises
    ------
    ValueError
        If theta is not a finite vector of shape (d,).
    NotNegativeDefiniteError
        If ``-H_r`` is not positive definite for some demonstration.

    """
    return _over_batches(theta, batches, batches[0].g.shape[1], _dense_batch_loglik, need_grad)


def _dense_batch_loglik(theta: np.ndarray, b: DenseTerms, need_grad: bool
                        ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Dense evaluation of one batch: (log P (N,), grad (N, d) or None)."""
    N, d, D = b.g.shape
    g_r = np.einsum("i,nid->nd", theta, b.g)
    M = (theta @ b.H.reshape(d, -1)).reshape(N, D, D)
    M *= -1.0
    try:
        Lc = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        bad = [int(b.positions[j]) for j in range(N)
               if not np.all(np.isfinite(M[j])) or np.linalg.eigvalsh(M[j]).min() <= 0]
        raise NotNegativeDefiniteError(
            f"-H_r is not positive definite for demonstration(s) {bad}: the Laplace "
            "likelihood is undefined at this theta") from None
    logp = np.log(np.diagonal(Lc, axis1=1, axis2=2)).sum(axis=1) - 0.5 * D * _LOG_2PI
    grad = np.empty((N, d)) if need_grad else None
    for j in range(N):
        if grad is None:
            w = scipy.linalg.solve_triangular(Lc[j], g_r[j], lower=True)
            logp[j] -= 0.5 * float(w @ w)
            continue
        # M^-1's lower triangle; the upper one stays L's (zeros)
        low, info = scipy.linalg.lapack.dpotri(Lc[j], lower=1)
        if info != 0:
            raise NotNegativeDefiniteError(f"-H_r is singular for demonstration "
                                           f"{int(b.positions[j])} (dpotri info {info})")
        Minv = low + low.T
        Minv.flat[::D + 1] *= 0.5
        h = -(Minv @ g_r[j])                                  # H_r^{-1} g_r
        logp[j] += 0.5 * float(g_r[j] @ h)
        Minv += np.outer(h, h)                                # Q = h h^T + M^-1
        grad[j] = b.g[j] @ h - 0.5 * (b.H[:, j].reshape(d, D * D) @ Minv.reshape(-1))
    return logp, grad


def dense_log_likelihood(theta: np.ndarray, g: np.ndarray, H: np.ndarray) -> float:
    """
    Compute the Laplace log-likelihood from dense ``g`` and ``H`` (reference, O((Tm)^3)).

    Parameters
    ----------
    theta : ndarray of shape (d,)
        Reward weights.
    g : ndarray of shape (d, D)
        Per-feature gradients ``g[i] = dR_i/du``.
    H : ndarray of shape (d, D, D)
        Per-feature Hessians ``H[i] = d^2 R_i/du^2``.

    Returns
    -------
    float
        ``1/2 g_r^T H_r^{-1} g_r + 1/2 log|-H_r| - (D/2) log 2 pi``.

    Raises
    ------
    NotNegativeDefiniteError
        If ``-H_r`` is not positive definite.

    """
    theta = _check_vector(theta, g.shape[0], "theta")
    g_r = theta @ g
    M = -np.tensordot(theta, H, axes=1)
    try:
        Lc = np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError:
        raise NotNegativeDefiniteError("-H_r is not positive definite") from None
    w = scipy.linalg.solve_triangular(Lc, g_r, lower=True)
    D = g_r.size
    return float(-0.5 * w @ w + np.log(np.diag(Lc)).sum() - 0.5 * D * _LOG_2PI)


def nll_hessian(theta: np.ndarray, g: np.ndarray, H: np.ndarray) -> np.ndarray:
    """
    Hessian in theta of one demonstration's NLL (observed information).

    ``hess NLL = V^T (-H_r)^{-1} V + 1/2 [tr(H_r^{-1} H_i H_r^{-1} H_j)]_{ij}``,
    ``V = [g_i - H_i h]_i``, ``h = H_r^{-1} g_r`` (module docstring; the minus
    sign of the trace term in ``hess log P`` is the finite-difference-checked one).

    Parameters
    ----------
    theta : ndarray of shape (d,)
        Reward weights.
    g : ndarray of shape (d, D)
        Per-feature gradients ``g[i] = dR_i/du``.
    H : ndarray of shape (d, D, D)
        Per-feature Hessians ``H[i] = d^2 R_i/du^2``.

    Returns
    -------
    ndarray of shape (d, d), symmetric PSD

    Raises
    ------
    ValueError
        If theta is not finite.
    NotNegativeDefiniteError
        If ``-H_r`` is not positive definite.

    """
    d, D = g.shape
    theta = _check_vector(theta, d, "theta")
    g_r = theta @ g
    M = -np.tensordot(theta, H, axes=1)
    try:
        Lc = np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError:
        raise NotNegativeDefiniteError("-H_r is not positive definite") from None
    h = -scipy.linalg.cho_solve((Lc, True), g_r)                  # H_r^{-1} g_r
    V = g - H @ h                                                  # (d, D)
    W = scipy.linalg.solve_triangular(Lc, V.T, lower=True)         # (D, d)
    # X_i = L^{-1} H_i L^{-T} (-H_r = L L^T), so tr(H_r^-1 H_i H_r^-1 H_j) = <X_i, X_j>_F.
    # Y[a, (i, b)] = (L^{-1} H_i)[a, b]; its per-block transpose is H_i L^{-T} (H_i
    # symmetric), and L^{-1} of that is X_i. (Solving against Y itself gave
    # L^{-1} L^{-1} H_i: right only when -H_r is a multiple of the identity.)
    Y = scipy.linalg.solve_triangular(Lc, H.transpose(1, 0, 2).reshape(D, d * D), lower=True)
    Z = Y.reshape(D, d, D).transpose(2, 1, 0).reshape(D, d * D)    # [a, (i, b)]: H_i L^-T
    X = scipy.linalg.solve_triangular(Lc, Z, lower=True)            # [a, (i, b)]: X_i
    X = X.reshape(D, d, D).transpose(1, 0, 2).reshape(d, D * D)
    out: np.ndarray = W.T @ W + 0.5 * (X @ X.T)
    out = 0.5 * (out + out.T)
    return out


def _check_vector(theta: object, d: int, name: str) -> np.ndarray:
    try:
        theta = np.array(theta, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of shape ({d},)") from None
    if theta.shape != (d,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"{name} must be a finite ndarray of shape ({d},) (n_features); "
                         f"got {theta!r}")
    return theta


class AMEIRL(BaseLearner):
    """
    Single-task AME-IRL with a Hessian for ELIRL (spec 4).

    Minimises ``J(alpha) = -sum_k log P(u_k | alpha) + (l2 / 2) |alpha|^2`` over
    the feasible set (``-H_r`` PD for every demonstration) by L-BFGS with a
    backtracking (Armijo) line search that halves steps leaving the feasible set,
    then computes the per-demonstration Hessian (module docstring).

    Parameters
    ----------
    hessian : {"exact", "covariance", "perturbed", "identity"}, default "covariance"
        ``covariance`` is the continuous default: in the navigation experiment
        (``results/navigation/``) ELIRL transfers with it (re-optimised EVD 0.39x
        single-task AME-IRL's) and as much with ``exact`` (0.38x since its trace
        term was corrected; paired, exact minus covariance is -0.17 +- 1.18): the
        two agree to second order (the covariance adds the variance of the
        non-quadratic features under the Laplace Gaussian, and sampling noise).
    l2 : float, default 1e-2
        Prior weight (``TaskFit.hessian`` excludes it).
    tol : float, default 1e-6
        Stop when ``max|grad J| <= tol * max(1, |J(init)|)`` or the relative
        decrease of J over an iteration is below ``tol * 1e-3``.
    max_iter : int, default 500
        L-BFGS-B iteration cap per restart.
    memory : int, default 20
        L-BFGS memory.
    n_samples : int, default 200
        Samples per demonstration for ``hessian="covariance"`` / ``"perturbed"``.
    spread : float, default 1.0
        Standard-deviation scale of the ``covariance`` samples; the noise
        standard deviation (action units) of the ``perturbed`` ones.
    seed : int, default 0
        Seed of the covariance samples.
    check_rollout : bool, default True
        Check that each demonstration's states are the rollout of its actions.
    evaluation : {"auto", "dense", "riccati"}, default "auto"
        How the fit evaluates the likelihood and its gradient: ``riccati``
        (:func:`laplace_log_likelihood`, O(T) per evaluation), ``dense``
        (:func:`dense_laplace_log_likelihood` from the dense derivatives, which
        the ``exact`` and ``covariance`` Hessians reuse) or ``auto`` (dense up to
        :data:`DENSE_MAX_ACTIONS` action entries per demonstration).  The same
        values either way (to rounding).
    max_curvature : float, default 1e10
        Largest eigenvalue the fit's per-demonstration Hessian may have.  A larger
        one means a degenerate fit (actions far larger than the features' scale
        drive the concave weights towards 0 and the curvature, about
        ``1 / weight^2``, towards 1e17 to 1e37): :meth:`fit` raises
        :class:`~elirl_ros.core.base.FitError` (the engine's counted
        ``fit_failed`` reject) instead of handing ELIRL a Hessian that would
        swamp its shared basis.

    Notes
    -----
    With ``l2 = 0`` the objective has no minimiser when the demonstrations are
    (numerically) optimal under some reward: the likelihood grows like
    ``(d_u / 2) log s`` along ``s theta``.  The optimiser's gradient test is then
    met on the flat tail (the gradient falls like ``1 / |alpha|``), so :meth:`fit`
    continues once in coordinates scaled by ``max|alpha|``; when alpha grows by
    more than :data:`DIVERGENCE_GROWTH` there, the fit is ``diverged`` (not
    ``converged``, with a :class:`~elirl_ros.core.base.ConvergenceWarning`).

    """

    def __init__(self, hessian: str = "covariance", *, l2: float = 1e-2, tol: float = 1e-6,
                 max_iter: int = 500, memory: int = 20, n_samples: int = 200,
                 spread: float = 1.0, seed: int = 0, check_rollout: bool = True,
                 evaluation: str = "auto", max_curvature: float = 1e10):
        self.hessian = hessian
        self.l2 = l2
        self.tol = tol
        self.max_iter = max_iter
        self.memory = memory
        self.n_samples = n_samples
        self.spread = spread
        self.seed = seed
        self.check_rollout = check_rollout
        self.evaluation = evaluation
        self.max_curvature = max_curvature

    def __repr__(self) -> str:
        return (f"AMEIRL(hessian={self.hessian!r}, l2={self.l2!r}, tol={self.tol!r}, "
                f"max_iter={self.max_iter!r}, memory={self.memory!r}, "
                f"n_samples={self.n_samples!r}, spread={self.spread!r}, seed={self.seed!r}, "
                f"evaluation={self.evaluation!r}, max_curvature={self.max_curvature!r})")

    def _validate_params(self) -> None:
        if self.hessian not in AME_HESSIAN_METHODS:
            raise ValueError(f"hessian must be one of {AME_HESSIAN_METHODS}; got "
                             f"hessian={self.hessian!r}")
        if self.evaluation not in AME_EVALUATIONS:
            raise ValueError(f"evaluation must be one of {AME_EVALUATIONS}; got "
                             f"evaluation={self.evaluation!r}")
        for name, low in (("l2", 0.0), ("tol", None), ("spread", None),
                          ("max_curvature", None)):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if ok:
                v = float(value)
                ok = math.isfinite(v) and (v >= low if low is not None else v > 0)
            if not ok:
                want = ">= 0" if low is not None else "> 0"
                raise ValueError(f"{name} must be a finite float {want}; got {name}={value!r}")
        for name, low in (("max_iter", 1), ("memory", 1), ("n_samples", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}; got {name}={value!r}")

    # ------------------------------------------------------------------ #
    def fit(self, task: ContinuousTask, demos: Sequence[Tuple[np.ndarray, np.ndarray]],
            init: Optional[np.ndarray] = None) -> TaskFit:
        """
        Fit alpha and the Hessian on one continuous task.

        Parameters
        ----------
        task : ContinuousTask
            The continuous task (dynamics and features).
        demos : sequence of (states (T, n), actions (T, m))
            Checked with :func:`~elirl_ros.core.continuous.validate_continuous_demos`.
        init : ndarray of shape (d,), optional
            Warm start (default zeros; made feasible if it is not).

        Returns
        -------
        TaskFit
            Also stored as ``self.result_``; ``nll`` is ``-sum_k log P(u_k|alpha)``.

        Raises
        ------
        ValueError
            On invalid parameters or input.
        FitError
            If no feasible start exists or a result is not finite.

        """
        self._validate_params()
        if not isinstance(task, ContinuousTask):
            raise ValueError(f"task must be a ContinuousTask; got {type(task).__name__}")
        demos = validate_continuous_demos(task, demos, check_rollout=self.check_rollout)
        d = task.n_features
        x0 = np.zeros(d) if init is None else _check_vector(init, d, "init")
        batches, terms = demo_terms(task, demos)
        derivs: Optional[List[Tuple[np.ndarray, np.ndarray]]] = None
        dense: Optional[List[DenseTerms]] = None
        if self._dense(demos, d):
            derivs = [reward_derivatives(task, xs[0], us, terms=st)
                      for (xs, us), st in zip(demos, terms)]
            dense = dense_terms(derivs)
        l2 = float(self.l2)
        n_eval = [0]

        def loglik(theta: np.ndarray, need_grad: bool
                   ) -> Tuple[np.ndarray, Optional[np.ndarray]]:
            if dense is not None:
                return dense_laplace_log_likelihood(theta, dense, need_grad)
            return laplace_log_likelihood(theta, batches, need_grad)

        def value_only(theta: np.ndarray) -> float:
            n_eval[0] += 1
            lp, _ = loglik(theta, False)
            return float(-lp.sum() + 0.5 * l2 * theta @ theta)

        def objective(theta: np.ndarray) -> Tuple[float, np.ndarray]:
            n_eval[0] += 1
            lp, gr = loglik(theta, True)
            assert gr is not None
            return float(-lp.sum() + 0.5 * l2 * theta @ theta), -gr.sum(axis=0) + l2 * theta

        theta = self._feasible_start(task, value_only, x0)
        theta, info = _lbfgs(objective, theta, tol=float(self.tol), max_iter=int(self.max_iter),
                             memory=int(self.memory))
        diverged = False
        if l2 == 0.0:
            theta, info, diverged = _continue_scaled(objective, theta, info, tol=float(self.tol),
                                                     max_iter=int(self.max_iter),
                                                     memory=int(self.memory))
        alpha = theta
        value, grad = objective(alpha)
        nll = float(value - 0.5 * l2 * alpha @ alpha)
        grad_norm = float(np.max(np.abs(grad)))
        if not (np.all(np.isfinite(alpha)) and np.isfinite(nll) and np.isfinite(grad_norm)):
            raise FitError(f"AME-IRL produced a non-finite result (alpha={alpha!r}, nll={nll!r})")
        if diverged:
            warnings.warn(
                f"AME-IRL did not converge after {info['iterations']} iterations: with l2 = 0 "
                "the NLL has no finite minimiser (the demonstrations are near-optimal under "
                "a reward direction, and alpha grows without bound while the NLL flattens; "
                f"stopped at max|alpha| = {float(np.max(np.abs(alpha))):.3g}); use l2 > 0 "
                "for a finite alpha", ConvergenceWarning, stacklevel=2)
        elif not info["converged"]:
            warnings.warn(f"AME-IRL did not converge after {info['iterations']} iterations "
                          f"(max|grad J| = {grad_norm:.3g}, {info['message']})",
                          ConvergenceWarning, stacklevel=2)
        hess = self._hessian(task, demos, terms, alpha, derivs)
        if not np.all(np.isfinite(hess)):
            raise FitError(f"{self.hessian} Hessian is not finite at alpha={alpha!r}")
        hess = project_psd(hess)
        top = float(np.linalg.eigvalsh(hess)[-1])
        if top > float(self.max_curvature):
            concave = task.features.index("control_cost") + task.features.index("goal_distance")
            scale = max(float(np.max(np.abs(us))) for _, us in demos)
            raise FitError(
                f"AME-IRL fit is degenerate: the {self.hessian} Hessian's largest eigenvalue "
                f"{top:.3g} exceeds max_curvature={float(self.max_curvature):g} (concave "
                f"weights {np.round(alpha[concave], 12).tolist() if concave else '-'}, "
                f"max|u| = {scale:.3g}): the actions are far larger than the features' "
                "scale (rescale them); the fit is refused rather than swamp ELIRL's basis")
        result = TaskFit(alpha=alpha, hessian=hess, n_demos=len(demos), nll=nll,
                         iterations=info["iterations"],
                         converged=info["converged"] and not diverged, diverged=diverged,
                         message=(f"diverged: the NLL has no finite minimiser (l2 = 0); "
                                  f"optimiser: {info['message']}" if diverged
                                  else info["message"]), grad_norm=grad_norm,
                         hessian_method=self.hessian, objective=float(value),
                         n_evaluations=n_eval[0])
        self.result_ = result
        return result

    def hessian_at(self, task: ContinuousTask, demos: Sequence[Tuple[np.ndarray, np.ndarray]],
                   alpha: np.ndarray) -> np.ndarray:
        """
        Compute this learner's Hessian method at a given alpha (no fit).

        Parameters
        ----------
        task : ContinuousTask
            The task model.
        demos : sequence of (states (T, n), actions (T, m))
            The demonstrations alpha was fitted on.
        alpha : ndarray of shape (d,)
            A feasible point (``-H_r`` PD for every demonstration).

        Returns
        -------
        ndarray of shape (d, d)
            Per-demonstration, symmetric PSD (projected).

        """
        self._validate_params()
        demos = validate_continuous_demos(task, demos, check_rollout=self.check_rollout)
        alpha = _check_vector(alpha, task.n_features, "alpha")
        terms = [stage_terms(task, xs[0], us) for xs, us in demos]
        hess = self._hessian(task, demos, terms, alpha)
        if not np.all(np.isfinite(hess)):
            raise FitError(f"{self.hessian} Hessian is not finite at alpha={alpha!r}")
        return project_psd(hess)

    @staticmethod
    def _feasible_start(task: ContinuousTask, value_only: Callable[[np.ndarray], float],
                        theta0: np.ndarray) -> np.ndarray:
        try:
            value_only(theta0)
            return theta0
        except NotNegativeDefiniteError:
            pass
        concave = task.features.index("control_cost") + task.features.index("goal_distance")
        direction = np.zeros_like(theta0)
        if concave:
            direction[concave] = 1.0
        else:
            direction[:] = 1.0
        scale = 1e-3
        for _ in range(60):
            theta = theta0 + scale * direction
            try:
                value_only(theta)
                return theta
            except NotNegativeDefiniteError:
                scale *= 2.0
        raise FitError(
            "AME-IRL found no feasible start: -H_r is not positive definite for some "
            "demonstration at init + s * e for s up to 1e15 (e = the control_cost / "
            "goal_distance weights); add a control_cost feature or pass a feasible init")

    def _dense(self, demos: Sequence[Tuple[np.ndarray, np.ndarray]], d: int) -> bool:
        """Whether the fit evaluates densely (``evaluation``, the size limits)."""
        if self.evaluation != "auto":
            return bool(self.evaluation == "dense")
        sizes = [us.size for _, us in demos]
        return (max(sizes) <= DENSE_MAX_ACTIONS
                and 8 * d * sum(D * D for D in sizes) <= DENSE_MAX_BYTES)

    def _hessian(self, task: ContinuousTask, demos: Sequence[Tuple[np.ndarray, np.ndarray]],
                 terms: Sequence[StageTerms], alpha: np.ndarray,
                 derivs: Optional[Sequence[Tuple[np.ndarray, np.ndarray]]] = None
                 ) -> np.ndarray:
        d = task.n_features
        if self.hessian == "identity":
            return np.eye(d)
        n = len(demos)
        if derivs is None and self.hessian in ("exact", "covariance"):
            derivs = [reward_derivatives(task, xs[0], us, terms=st)
                      for (xs, us), st in zip(demos, terms)]
        if self.hessian == "exact":
            assert derivs is not None
            out = np.zeros((d, d))
            for g, H in derivs:
                out += nll_hessian(alpha, g, H)
            return out / n
        rng = np.random.default_rng(self.seed)
        out = np.zeros((d, d))
        if self.hessian == "perturbed":
            for xs, us in demos:
                eps = rng.standard_normal((self.n_samples,) + us.shape)
                counts = feature_counts(task, xs[0], us + self.spread * eps)
                out += np.cov(counts, rowvar=False).reshape(d, d)
            return out / n
        assert derivs is not None
        for j, ((xs, us), (g, H)) in enumerate(zip(demos, derivs)):
            g_r = alpha @ g
            M = -np.tensordot(alpha, H, axes=1)
            try:
                Lc = np.linalg.cholesky(0.5 * (M + M.T))
            except np.linalg.LinAlgError:
                raise NotNegativeDefiniteError(
                    f"-H_r is not positive definite for demonstration {j} "
                    "at this alpha: the Laplace model the covariance Hessian samples from is "
                    "undefined (alpha must be feasible)") from None
            mode = us.reshape(-1) + scipy.linalg.cho_solve((Lc, True), g_r)   # u - h
            eps = rng.standard_normal((self.n_samples, mode.size))
            samples = mode + self.spread * scipy.linalg.solve_triangular(
                Lc, eps.T, lower=True, trans="T").T
            counts = feature_counts(task, xs[0], samples.reshape(self.n_samples, *us.shape))
            out += np.cov(counts, rowvar=False).reshape(d, d)
        return out / n


#: Growth of max|alpha| in :func:`_continue_scaled` beyond which an ``l2 = 0`` fit diverged.
DIVERGENCE_GROWTH = 100.0


def _continue_scaled(objective: _Objective, theta: np.ndarray, info: Dict[str, Any], *,
                     tol: float, max_iter: int, memory: int
                     ) -> Tuple[np.ndarray, Dict[str, Any], bool]:
    """
    Continue an ``l2 = 0`` fit in coordinates scaled by ``max|theta|``: (theta, info, diverged).

    The gradient test of :func:`_lbfgs` is absolute in theta, so on an unbounded
    objective's flat tail it is met where ``|grad| ~ 1 / |theta|`` is small only
    because theta is large.  In ``phi = theta / sigma`` the gradient is
    ``sigma grad``; a bounded fit moves little, an unbounded one runs on.
    """
    sigma = max(1.0, float(np.max(np.abs(theta))))

    def scaled(phi: np.ndarray) -> Tuple[float, np.ndarray]:
        f, g = objective(phi * sigma)
        return f, g * sigma

    phi, more = _lbfgs(scaled, theta / sigma, tol=tol, max_iter=max_iter, memory=memory)
    new = phi * sigma
    if not np.all(np.isfinite(new)):
        return theta, info, True
    growth = float(np.max(np.abs(new))) / sigma
    merged = {"iterations": info["iterations"] + more["iterations"],
              "converged": more["converged"], "message": more["message"]}
    return new, merged, growth > DIVERGENCE_GROWTH


def _lbfgs(objective: _Objective, theta: np.ndarray, *, tol: float, max_iter: int,
           memory: int) -> Tuple[np.ndarray, Dict[str, Any]]:
    """L-BFGS with Armijo backtracking that treats infeasible points as too long a step."""
    f, g = objective(theta)
    gtol = tol * max(1.0, abs(f))
    S: List[np.ndarray] = []
    Y: List[np.ndarray] = []
    message = "iteration cap reached"
    converged = False
    it = 0
    small = 0
    for it in range(1, max_iter + 1):
        if np.max(np.abs(g)) <= gtol:
            converged, message = True, "gradient below tolerance"
            it -= 1
            break
        # two-loop recursion
        q = g.copy()
        alphas = []
        for s, y in zip(reversed(S), reversed(Y)):
            a = (s @ q) / (y @ s)
            alphas.append(a)
            q -= a * y
        if S:
            q *= (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1])
        else:
            q /= max(1.0, np.linalg.norm(g))
        for (s, y), a in zip(zip(S, Y), reversed(alphas)):
            q += s * (a - (y @ q) / (y @ s))
        direction = -q
        slope = g @ direction
        if slope >= 0:
            direction, slope = -g, -(g @ g)
            S, Y = [], []
        step = 1.0
        for _ in range(60):
            new = theta + step * direction
            try:
                f_new, g_new = objective(new)
            except NotNegativeDefiniteError:
                step *= 0.5
                continue
            if f_new <= f + 1e-4 * step * slope:
                break
            step *= 0.5
        else:
            message = "line search failed"
            converged = np.max(np.abs(g)) <= 1e3 * gtol
            break
        s, y = new - theta, g_new - g
        if s @ y > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):
            S.append(s)
            Y.append(y)
            if len(S) > memory:
                S.pop(0)
                Y.pop(0)
        rel = (f - f_new) / max(1.0, abs(f))
        theta, f, g = new, f_new, g_new
        small = small + 1 if rel < 1e-3 * tol else 0
        if small >= 3:
            converged, message = True, "relative decrease below tolerance"
            break
    return theta, {"iterations": it, "converged": converged, "message": message}
