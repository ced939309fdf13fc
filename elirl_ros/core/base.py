"""
The base-learner interface that ELIRL's per-task step consumes (spec section 2).

A base learner fits one task's demonstrations and returns a :class:`TaskFit`:
the single-task optimum ``alpha`` of its negative log-likelihood and the
PER-DEMONSTRATION Hessian ``H = (1/n) * hess NLL(alpha)`` there (spec section 1),
already symmetrised and projected onto the PSD cone (spec 2, step 2).

Implementations: :class:`elirl_ros.core.maxent.MaxEntIRL` (discrete MDPs,
spec 3) and, later, AME-IRL (continuous tasks, spec 4), where ``task`` is a
continuous task object and ``demos`` are ``(states, actions)`` float arrays.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from elirl_ros.core.errors import ElirlError, ElirlWarning

#: Float arrays of the core (alpha, hessian, L, s, theta, ...).
FloatArray = npt.NDArray[np.float64]
#: Integer arrays (states, actions).
IntArray = npt.NDArray[np.int64]

__all__ = [
    "TaskFit",
    "BaseLearner",
    "FitError",
    "ConvergenceWarning",
    "project_psd",
    "positive_definite_after_shift",
    "rounding_tolerance",
    "FloatArray",
    "IntArray",
    "f64",
]


def f64(x: npt.ArrayLike) -> FloatArray:
    """Return ``x`` as a float64 ndarray (the same object when it already is one)."""
    return np.asarray(x, dtype=np.float64)


class FitError(ElirlError, RuntimeError):
    """A base learner produced a non-finite result (NaN/inf in alpha or H)."""


class ConvergenceWarning(ElirlWarning):
    """A base learner stopped before its convergence test was met."""


def positive_definite_after_shift(sym: FloatArray, shift: float) -> bool:
    """
    Say whether ``sym + shift I`` has a Cholesky factor (LAPACK ``potrf`` succeeds).

    A cheap certificate that the smallest eigenvalue of ``sym`` is at least about
    ``-shift``: a Cholesky factorisation costs ``d^3 / 3`` flops, an eigenvalue
    decomposition first reduces to tridiagonal form (``4 d^3 / 3``) and at d = 218
    measured 20-30x the factorisation's time. Factorisation succeeding means the
    shifted matrix is positive definite up to the factorisation's backward error
    (``O(d eps ||sym||)``); failing means it is not, up to the same error.

    Parameters
    ----------
    sym : ndarray of shape (d, d)
        A finite symmetric matrix (its lower triangle is read).
    shift : float
        Added to the diagonal (of a copy).

    Returns
    -------
    bool
        True when the factorisation succeeded.

    """
    from scipy.linalg.lapack import dpotrf
    d = sym.shape[0]
    if d == 0:
        return True
    a = np.array(sym, dtype=np.float64, order="F", copy=True)
    a.flat[::d + 1] += shift
    _, info = dpotrf(a, lower=1, clean=0, overwrite_a=1)
    return int(info) == 0


def rounding_tolerance(sym: FloatArray) -> float:
    """
    Return ``4 d eps ||sym||_F``: eigenvalues above its negative are zero up to rounding.

    The clipped product ``V max(w, 0) V^T`` of :func:`project_psd`, evaluated in
    floating point, has eigenvalues of this size itself (negative ones included),
    so clipping eigenvalues above ``-rounding_tolerance`` would change the matrix
    without making it any more PSD.

    Parameters
    ----------
    sym : ndarray of shape (d, d)
        A finite symmetric matrix.

    Returns
    -------
    float
        A number >= 0.

    """
    tol: float = 4.0 * sym.shape[0] * float(np.finfo(np.float64).eps) * float(np.linalg.norm(sym))
    return tol


def project_psd(hessian: npt.ArrayLike) -> FloatArray:
    """
    Symmetrise a square matrix and clip its negative eigenvalues to 0.

    Parameters
    ----------
    hessian : ndarray of shape (d, d)
        Matrix to project (the raw per-demonstration Hessian).

    Returns
    -------
    ndarray of shape (d, d)
        ``V max(w, 0) V^T`` for the eigendecomposition ``(H + H^T)/2 = V w V^T``
        (spec 2, step 2), exactly symmetric; ``(H + H^T)/2`` itself when it has
        no eigenvalue below ``-rounding_tolerance`` (certified by a Cholesky
        factorisation, :func:`positive_definite_after_shift`), so PSD input, and
        PSD input whose zero eigenvalues came out at rounding level below zero,
        is not perturbed. The eigendecomposition runs only when there is
        something to clip.

    Raises
    ------
    ValueError
        If the matrix is not square or holds NaN/inf.

    """
    hessian = np.asarray(hessian, dtype=np.float64)
    if hessian.ndim != 2 or hessian.shape[0] != hessian.shape[1]:
        raise ValueError(f"hessian must be square (d, d); got shape {hessian.shape}")
    if not np.all(np.isfinite(hessian)):
        raise ValueError("hessian must be finite; got NaN or inf entries")
    sym: FloatArray = 0.5 * (hessian + hessian.T)
    if positive_definite_after_shift(sym, rounding_tolerance(sym)):
        return sym
    w, V = np.linalg.eigh(sym)
    out: FloatArray = (V * np.maximum(w, 0.0)) @ V.T
    return 0.5 * (out + out.T)


@dataclasses.dataclass(frozen=True)
class TaskFit:
    """
    Result of fitting one task with a base learner.

    Attributes
    ----------
    alpha : ndarray of shape (d,)
        Single-task optimum of the learner's objective.
    hessian : ndarray of shape (d, d)
        Per-demonstration Hessian ``(1/n) hess NLL(alpha)`` (or the method's
        substitute, e.g. a feature-count covariance), symmetric PSD.
    n_demos : int
        Number of demonstrations ``n`` the fit used.
    nll : float
        Negative log-likelihood at ``alpha`` (summed over all demonstration
        steps, prior excluded).
    iterations : int
        Optimiser iterations used.
    converged : bool
        Whether the optimiser's convergence test was met (False when it hit
        the iteration cap or failed its line search away from a stationary
        point) and the fit did not diverge.
    message : str
        The optimiser's termination message.
    grad_norm : float
        ``max |grad J(alpha)|`` of the minimised objective ``J`` (prior included).
    hessian_method : str
        How ``hessian`` was computed ("exact", "covariance", "sampled", "identity").
    objective : float
        Value of the minimised objective ``J(alpha)`` (NLL plus prior).
    n_evaluations : int
        Objective/gradient evaluations used.
    diverged : bool
        The minimised objective has no finite minimiser: alpha grew without
        bound while the objective flattened (the optimiser's own test may have
        been met on the flat tail); ``alpha`` is where the fit stopped.  Then
        ``converged`` is False.  Only possible without a prior (``l2 = 0``).

    """

    alpha: FloatArray
    hessian: FloatArray
    n_demos: int
    nll: float
    iterations: int
    converged: bool
    message: str = ""
    grad_norm: float = float("nan")
    hessian_method: str = "exact"
    objective: float = float("nan")
    n_evaluations: int = 0
    diverged: bool = False

    def __post_init__(self) -> None:
        alpha = np.array(self.alpha, dtype=np.float64, copy=True)
        hessian = np.array(self.hessian, dtype=np.float64, copy=True)
        if alpha.ndim != 1:
            raise ValueError(f"alpha must have shape (d,); got shape {alpha.shape}")
        d = alpha.shape[0]
        if hessian.shape != (d, d):
            raise ValueError(
                f"hessian must have shape ({d}, {d}) to match alpha; got shape "
                f"{hessian.shape}")
        if int(self.n_demos) < 1:
            raise ValueError(f"n_demos must be >= 1; got {self.n_demos!r}")
        alpha.setflags(write=False)
        hessian.setflags(write=False)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "hessian", hessian)
        object.__setattr__(self, "n_demos", int(self.n_demos))
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "converged", bool(self.converged))
        object.__setattr__(self, "diverged", bool(self.diverged))
        if self.diverged and self.converged:
            raise ValueError("a diverged fit cannot be converged; got diverged=True, "
                             "converged=True")

    @property
    def n_features(self) -> int:
        """Dimension ``d`` of alpha."""
        return int(self.alpha.shape[0])


@runtime_checkable
class BaseLearner(Protocol):
    """
    What ELIRL needs from a single-task learner.

    ``fit(task, demos, init=None)`` validates its input, fits the task (warm
    started from ``init``, an ndarray of shape (d,), when given) and returns a
    :class:`TaskFit` whose ``hessian`` is per demonstration and PSD.
    """

    def fit(self, task: Any, demos: Any, init: Optional[FloatArray] = None) -> TaskFit:
        ...
