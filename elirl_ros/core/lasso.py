"""
Sparse-code encoder of ELIRL: the weighted lasso of spec section 2, step 3.

The code of a task with single-task optimum ``alpha`` (shape (d,)) and
per-demonstration Hessian ``hessian`` (shape (d, d), symmetric PSD) against a
basis ``L`` (shape (d, k)) is::

    s = argmin_s  (alpha - L s)^T H (alpha - L s) + mu * ||s||_1          (spec 2.3)

With ``Q = L^T H L`` (k, k) and ``c = L^T H alpha`` (k,) this is, up to the
constant ``alpha^T H alpha``::

    s = argmin_s  s^T Q s - 2 c^T s + mu * ||s||_1

and, with ``M = H^{1/2}``, the same minimiser as the lasso
``1/2 ||M alpha - M L s||^2 + (mu/2) ||s||_1`` (the original code's SPAMS LARS
with lambda = mu/2).

Optimality (KKT) conditions, with ``g = 2 (Q s - c)`` the gradient of the
smooth part::

    s_j != 0  ->  g_j + mu * sign(s_j) = 0
    s_j == 0  ->  |g_j| <= mu

The solver (:func:`solve_quadratic_lasso`) is deterministic: feature-sign
search, an exact finite active-set method that solves the KKT system on the
active set with fixed signs at every step, so its result satisfies the KKT
conditions to rounding error (far below 1e-6).  It checks that on return:
when the relative violation (:func:`relative_kkt_violation`) exceeds
``KKT_RTOL = 1e-6`` (an iteration cap, or rounding on a very ill-conditioned
``Q``) it warns with :class:`LassoConvergenceWarning` (default) or raises
:class:`LassoKKTError` (``on_violation="raise"``), naming the violation.

Edge cases:

* a rank-deficient ``H`` (or ``L``) makes ``Q`` singular; the minimiser may then
  not be unique and any minimiser satisfying the KKT conditions is returned
  (coordinates with zero curvature ``Q_jj = 0`` get ``s_j = 0``);
* an all-zero ``H`` gives ``s = 0``;
* ``mu = 0`` is plain least squares ``Q s = c``; the minimum-norm solution is
  returned (``numpy.linalg.lstsq`` on ``M L``, ``M alpha``).
"""

from __future__ import annotations

import warnings

from typing import Optional

import numpy as np
import numpy.typing as npt

from elirl_ros.core.base import ConvergenceWarning, FloatArray, f64
from elirl_ros.core.errors import ElirlError

__all__ = [
    "KKT_RTOL",
    "LassoConvergenceWarning",
    "LassoKKTError",
    "encode",
    "kkt_violation",
    "relative_kkt_violation",
    "lasso_objective",
    "solve_quadratic_lasso",
    "quadratic_kkt_violation",
    "psd_sqrt",
]

# A symmetric H with an eigenvalue below -_PSD_RTOL * max|eig| is not PSD.
_PSD_RTOL = 1e-8
#: Largest relative KKT violation accepted from the solver (spec 2 step 3).
KKT_RTOL = 1e-6
_ON_VIOLATION = ("warn", "raise", "ignore")


class LassoConvergenceWarning(ConvergenceWarning):
    """The encoder's result violates the lasso KKT conditions by more than KKT_RTOL."""


class LassoKKTError(ElirlError, RuntimeError):
    """Raised instead of the warning with ``on_violation="raise"``."""


def _as_float_array(name: str, value: npt.ArrayLike, ndim: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != ndim:
        raise ValueError(
            f"{name} must be a {ndim}-d array; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got non-finite entries in {name}")
    return arr


def _validate(alpha: npt.ArrayLike, hessian: npt.ArrayLike, L: npt.ArrayLike, mu: float
              ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Check shapes, finiteness and mu; return float arrays and symmetric H."""
    alpha_a = _as_float_array("alpha", alpha, 1)
    H = _as_float_array("hessian", hessian, 2)
    L_a = _as_float_array("L", L, 2)
    d = alpha_a.shape[0]
    if H.shape != (d, d):
        raise ValueError(
            f"hessian must have shape ({d}, {d}) to match alpha of shape ({d},); "
            f"got {H.shape}")
    if L_a.shape[0] != d or L_a.shape[1] < 1:
        raise ValueError(
            f"L must have shape ({d}, k) with k >= 1 to match alpha of shape ({d},); "
            f"got {L_a.shape}")
    return alpha_a, 0.5 * (H + H.T), L_a, _check_mu(mu)


def _check_mu(mu: object) -> float:
    try:
        mu_f = float(mu)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"mu must be a real number >= 0; got mu={mu!r}") from None
    if not np.isfinite(mu_f) or mu_f < 0:
        raise ValueError(f"mu must be a finite number >= 0; got mu={mu!r}")
    return mu_f


def _check_psd(hessian: FloatArray) -> FloatArray:
    w = np.linalg.eigvalsh(hessian)
    top = float(np.max(np.abs(w))) if w.size else 0.0
    if w.size and w[0] < -_PSD_RTOL * max(top, 1e-300):
        raise ValueError(
            "hessian must be symmetric positive semi-definite; got smallest "
            f"eigenvalue {w[0]:.3g} (largest magnitude {top:.3g}); project it first "
            "(elirl_ros.core.base.project_psd)")
    return f64(w)


def psd_sqrt(hessian: npt.ArrayLike) -> FloatArray:
    """
    Symmetric square root ``M = H^{1/2}`` of a symmetric PSD matrix.

    Parameters
    ----------
    hessian : ndarray of shape (d, d)
        Symmetric positive semi-definite (negative eigenvalues are clipped).

    Returns
    -------
    M : ndarray of shape (d, d)
        Exactly symmetric, ``M @ M ~= H``; eigenvalues below
        ``d * eps * max|eig|`` are treated as 0.

    """
    H = np.asarray(hessian, dtype=np.float64)
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    if w.size:
        # Eigenvalues at rounding level are zero (their square roots would not be).
        w = np.where(w > w.size * np.finfo(float).eps * max(float(np.max(np.abs(w))), 0.0),
                     w, 0.0)
    M: FloatArray = (V * np.sqrt(w)) @ V.T
    return 0.5 * (M + M.T)


def lasso_objective(s: npt.ArrayLike, alpha: npt.ArrayLike, hessian: npt.ArrayLike,
                    L: npt.ArrayLike, mu: float) -> float:
    """
    Objective of spec 2.3: ``(alpha - L s)^T H (alpha - L s) + mu ||s||_1``.

    Parameters
    ----------
    s : ndarray of shape (k,)
        Task code.
    alpha : ndarray of shape (d,)
        Single-task optimum.
    hessian : ndarray of shape (d, d)
        Per-demonstration Hessian at ``alpha``.
    L : ndarray of shape (d, k)
        Shared latent basis.
    mu : float
        Weight of the L1 penalty on ``s``.

    Returns
    -------
    float

    """
    alpha_a, H, L_a, mu_f = _validate(alpha, hessian, L, mu)
    s_a = np.asarray(s, dtype=np.float64)
    r = alpha_a - L_a @ s_a
    return float(r @ H @ r + mu_f * np.sum(np.abs(s_a)))


def quadratic_kkt_violation(s: npt.ArrayLike, Q: npt.ArrayLike, c: npt.ArrayLike,
                            mu: float) -> float:
    """
    Largest KKT violation of ``min_s s^T Q s - 2 c^T s + mu ||s||_1``.

    Parameters
    ----------
    s : ndarray of shape (k,)
        Candidate solution.
    Q : ndarray of shape (k, k), symmetric PSD
        Quadratic term of the objective.
    c : ndarray of shape (k,)
        Linear term of the objective.
    mu : float >= 0
        Weight of the L1 penalty on ``s``.

    Returns
    -------
    float
        ``max_j`` of ``|g_j + mu sign(s_j)|`` for ``s_j != 0`` and
        ``max(0, |g_j| - mu)`` for ``s_j == 0``, with ``g = 2 (Q s - c)``
        (absolute, in the objective's units).

    """
    return _kkt(np.asarray(s, dtype=np.float64), np.asarray(Q, dtype=np.float64),
                np.asarray(c, dtype=np.float64), mu)


def _kkt(s: FloatArray, Q: FloatArray, c: FloatArray, mu: float) -> float:
    """Implement :func:`quadratic_kkt_violation` on float arrays."""
    g = 2.0 * (Q @ s - c)
    viol = np.where(s != 0, np.abs(g + mu * np.sign(s)), np.maximum(np.abs(g) - mu, 0.0))
    return float(viol.max()) if viol.size else 0.0


def relative_kkt_violation(s: npt.ArrayLike, Q: npt.ArrayLike, c: npt.ArrayLike,
                           mu: float) -> float:
    """
    KKT violation of :func:`quadratic_kkt_violation` relative to the problem's scale.

    Parameters
    ----------
    s : ndarray of shape (k,)
        Candidate solution.
    Q : ndarray of shape (k, k), symmetric PSD
        Quadratic term of the objective.
    c : ndarray of shape (k,)
        Linear term of the objective.
    mu : float >= 0
        Weight of the L1 penalty on ``s``.

    Returns
    -------
    float
        ``quadratic_kkt_violation(s, Q, c, mu) / scale`` with
        ``scale = max(mu, max|2 c|, max|2 Q s|)`` (the size of the terms
        that must cancel in ``g + mu sign(s)``); 0 when all of them are 0.

    """
    s_a = np.asarray(s, dtype=np.float64)
    Q_a = np.asarray(Q, dtype=np.float64)
    c_a = np.asarray(c, dtype=np.float64)
    viol = quadratic_kkt_violation(s_a, Q_a, c_a, mu)
    terms = [float(mu)]
    if c_a.size:
        terms += [2.0 * float(np.max(np.abs(c_a))), 2.0 * float(np.max(np.abs(Q_a @ s_a)))]
    scale = max(terms)
    if scale == 0.0:
        return 0.0 if viol == 0.0 else float("inf")
    return viol / scale


def _check_kkt(s: FloatArray, Q: FloatArray, c: FloatArray, mu: float, on_violation: str,
               n_steps: int) -> None:
    """Warn or raise when ``s`` violates the KKT conditions by more than KKT_RTOL."""
    if on_violation == "ignore":
        return
    rel = relative_kkt_violation(s, Q, c, mu)
    if not rel > KKT_RTOL:
        return
    message = (f"lasso encoder: relative KKT violation {rel:.3g} > {KKT_RTOL:g} after "
               f"{n_steps} feature-sign steps (k={c.shape[0]}, mu={mu:g}, "
               f"absolute {quadratic_kkt_violation(s, Q, c, mu):.3g}); the code returned is "
               "the best iterate, not a minimiser")
    if on_violation == "raise":
        raise LassoKKTError(message)
    warnings.warn(message, LassoConvergenceWarning, stacklevel=3)


def kkt_violation(s: npt.ArrayLike, alpha: npt.ArrayLike, hessian: npt.ArrayLike,
                  L: npt.ArrayLike, mu: float) -> float:
    """
    Largest KKT violation of ``s`` for the encoder problem of spec 2.3.

    Parameters
    ----------
    s : ndarray of shape (k,)
        Candidate task code.
    alpha : ndarray of shape (d,)
        Single-task optimum.
    hessian : ndarray of shape (d, d), symmetric PSD
        Per-demonstration Hessian at ``alpha``.
    L : ndarray of shape (d, k)
        Shared latent basis.
    mu : float >= 0
        Weight of the L1 penalty on ``s``.

    Returns
    -------
    float
        See :func:`quadratic_kkt_violation`; 0 at an exact minimiser.

    """
    alpha_a, H, L_a, mu_f = _validate(alpha, hessian, L, mu)
    s_a = np.asarray(s, dtype=np.float64)
    if s_a.shape != (L_a.shape[1],):
        raise ValueError(f"s must have shape ({L_a.shape[1]},); got {s_a.shape}")
    HL = H @ L_a
    return quadratic_kkt_violation(s_a, L_a.T @ HL, HL.T @ alpha_a, mu_f)


def solve_quadratic_lasso(Q: npt.ArrayLike, c: npt.ArrayLike, mu: float, *,
                          max_iter: Optional[int] = None,
                          on_violation: str = "warn") -> FloatArray:
    """
    Minimise ``s^T Q s - 2 c^T s + mu ||s||_1`` (Q symmetric PSD).

    Feature-sign search (Lee, Battle, Raina & Ng, NIPS 2006): an exact,
    finite active-set method.  Each step solves the KKT system on the active
    set with fixed signs and line-searches over the zero crossings between
    the current point and that solution, so the objective never increases.
    To keep every active block solvable when ``Q`` is singular, the blocks are
    solved with ``Q + eps I``, ``eps = 1e-13 * max(diag Q)``; along a null
    direction this moves until a coefficient hits zero, which is how a
    minimiser with linearly independent active columns is reached.  The
    added term changes the KKT residual by at most ``2 eps |s_j|``.

    Parameters
    ----------
    Q : ndarray of shape (k, k)
        Symmetric positive semi-definite.
    c : ndarray of shape (k,)
        Linear term of the objective.
    mu : float >= 0
        For ``mu = 0`` the minimum-norm solution of ``Q s = c`` is returned.
    max_iter : int or None
        Cap on feature-sign steps (default ``50 * k + 100``; a finite method,
        the cap only guards against rounding-induced cycling: the iterate
        with the smallest KKT violation is returned).
    on_violation : {"warn", "raise", "ignore"}, default "warn"
        What to do when the returned ``s`` has a relative KKT violation
        (:func:`relative_kkt_violation`) above ``KKT_RTOL = 1e-6``: warn with
        :class:`LassoConvergenceWarning`, raise :class:`LassoKKTError`, or
        nothing.

    Returns
    -------
    s : ndarray of shape (k,)

    Raises
    ------
    ValueError
        On a shape mismatch, a bad ``mu`` or a bad ``on_violation``.
    LassoKKTError
        With ``on_violation="raise"``, see above.

    """
    return _solve_quadratic_lasso(np.asarray(Q, dtype=np.float64),
                                  np.asarray(c, dtype=np.float64), mu, max_iter, on_violation)


def _solve_quadratic_lasso(Q: FloatArray, c: FloatArray, mu_in: float,
                           max_iter: Optional[int], on_violation: str) -> FloatArray:
    """Implement :func:`solve_quadratic_lasso` on float arrays."""
    k = c.shape[0]
    if Q.shape != (k, k):
        raise ValueError(f"Q must have shape ({k}, {k}); got {Q.shape}")
    mu = _check_mu(mu_in)
    if on_violation not in _ON_VIOLATION:
        raise ValueError(
            f"on_violation must be one of {_ON_VIOLATION}; got on_violation={on_violation!r}")
    if mu == 0.0:
        s_ls = f64(np.linalg.lstsq(Q, c, rcond=None)[0])
        _check_kkt(s_ls, Q, c, mu, on_violation, 0)
        return s_ls
    s = np.zeros(k)
    diag = np.diag(Q)
    dmax = float(diag.max()) if k else 0.0
    if dmax <= 0.0:
        return s
    if max_iter is None:
        max_iter = 50 * k + 100
    Qe = Q + (1e-13 * dmax) * np.eye(k)
    half_mu = 0.5 * mu
    c_max = float(np.max(np.abs(c)))
    best, best_viol = s.copy(), _kkt(s, Q, c, mu)
    n_steps = 0
    for n_steps in range(1, max_iter + 1):
        g = 2.0 * (Qe @ s - c)
        scale = max(c_max, mu, float(np.max(np.abs(Q @ s))))
        tol = 1e-12 * scale
        nz = s != 0
        signs = np.sign(s)
        nz_viol = np.abs(g[nz] + mu * signs[nz])
        if nz_viol.size == 0 or float(np.max(nz_viol)) <= tol:
            zero_viol = np.where(nz, -np.inf, np.abs(g) - mu)
            i = int(np.argmax(zero_viol))
            if zero_viol[i] <= tol:
                break
            signs[i] = -np.sign(g[i])
            nz = nz.copy()
            nz[i] = True
        act = np.flatnonzero(nz)
        th = signs[act]
        x0 = s[act]
        Q_act = Qe[np.ix_(act, act)]
        x1 = np.linalg.solve(Q_act, c[act] - half_mu * th)
        # Candidate points: x1 and each zero crossing of a nonzero x0_j on the segment.
        cands: list[FloatArray] = []
        step = x1 - x0
        cross = (x0 != 0) & (np.sign(x1) != np.sign(x0))
        for j in np.flatnonzero(cross):
            t = x0[j] / (x0[j] - x1[j])
            x = x0 + t * step
            x[j] = 0.0
            cands.append(x)
        cands.append(f64(x1))
        # Objective change relative to s, in a form that keeps its precision
        # when the change is tiny compared with the objective itself.
        g_act = g[act]
        l1_cur = float(np.sum(np.abs(x0)))
        d_best, x_best = np.inf, cands[-1]
        for x in cands:
            delta = x - x0
            d_f = float(delta @ Q_act @ delta + g_act @ delta
                        + mu * (np.sum(np.abs(x)) - l1_cur))
            if d_f < d_best:
                d_best, x_best = d_f, x
        if not d_best < 0.0:
            break
        s = np.zeros(k)
        s[act] = x_best
        viol = _kkt(s, Q, c, mu)
        if viol < best_viol:
            best, best_viol = s.copy(), viol
    # Polish on the final support with the unregularised Q (removes the eps term).
    polished = _polish(Q, c, mu, best)
    if polished is not None and _kkt(polished, Q, c, mu) < best_viol:
        best = polished
    _check_kkt(best, Q, c, mu, on_violation, n_steps)
    return best


def _polish(Q: FloatArray, c: FloatArray, mu: float, s: FloatArray) -> Optional[FloatArray]:
    """Newton polish on the support of ``s`` with its signs; None if a sign flips."""
    act = np.flatnonzero(s)
    if act.size == 0:
        return None
    th = np.sign(s[act])
    Qaa = Q[np.ix_(act, act)]
    rhs = c[act] - 0.5 * mu * th
    x = s[act].copy()
    for _ in range(2):
        x = x + np.linalg.lstsq(Qaa, rhs - Qaa @ x, rcond=None)[0]
    if not np.array_equal(np.sign(x), th):
        return None
    out = np.zeros_like(s)
    out[act] = x
    return out


def encode(alpha: npt.ArrayLike, hessian: npt.ArrayLike, L: npt.ArrayLike, mu: float, *,
           check_psd: bool = True, on_violation: str = "warn") -> FloatArray:
    """
    Sparse code of one task against the basis ``L`` (spec 2.3).

    ``s = argmin_s (alpha - L s)^T H (alpha - L s) + mu ||s||_1``.

    Parameters
    ----------
    alpha : ndarray of shape (d,)
        Single-task optimum of the base learner.
    hessian : ndarray of shape (d, d)
        Per-demonstration Hessian at ``alpha``; symmetric positive
        semi-definite (it is symmetrised; a clearly negative eigenvalue is an
        error: project with ``elirl_ros.core.base.project_psd`` first).
    L : ndarray of shape (d, k)
        Shared basis.
    mu : float >= 0
        Weight of the L1 penalty; ``mu = 0`` gives the minimum-norm least
        squares code.
    check_psd : bool, default True
        Verify that ``hessian`` is PSD (one eigen-decomposition); callers that
        projected it already (ELIRL) may skip this.
    on_violation : {"warn", "raise", "ignore"}, default "warn"
        See :func:`solve_quadratic_lasso`: the KKT check on return.

    Returns
    -------
    s : ndarray of shape (k,)
        Satisfies the KKT conditions (see :func:`kkt_violation`) to well below
        1e-6.

    Raises
    ------
    ValueError
        On shape mismatch, non-finite input, ``mu < 0`` or a non-PSD ``hessian``.

    """
    alpha_a, H, L_a, mu_f = _validate(alpha, hessian, L, mu)
    if on_violation not in _ON_VIOLATION:
        raise ValueError(
            f"on_violation must be one of {_ON_VIOLATION}; got on_violation={on_violation!r}")
    if check_psd:
        _check_psd(H)
    HL = H @ L_a
    Q = L_a.T @ HL
    Q = 0.5 * (Q + Q.T)
    c = HL.T @ alpha_a
    if mu_f == 0.0:
        M = psd_sqrt(H)
        s = f64(np.linalg.lstsq(M @ L_a, M @ alpha_a, rcond=None)[0])
        _check_kkt(s, Q, c, mu_f, on_violation, 0)
        return s
    return _solve_quadratic_lasso(Q, c, mu_f, None, on_violation)
