"""
Beyond the paper: two ELIRL variants for tasks with one or two demonstrations.

ELIRL encodes a task through the second-order expansion of its NLL around the
single-task optimum ``alpha_t`` (spec 1-2).  With one or two demonstrations
``alpha_t`` is poorly determined (the NLL is flat) and that expansion is a poor
model away from it.  Both variants keep ELIRL's basis update (spec 2 steps
4-6, the ``(alpha, H)`` form) and change only what goes into it:

``direct`` encoding (:func:`direct_encode`)
    The code minimises the task's ACTUAL likelihood with ``L`` fixed::

        s_t = argmin_s  f_t(L s) + mu ||s||_1,     f_t = (2 / n_t) NLL_t   (k dims)

    The factor ``2 / n`` puts ``f`` at the scale of ELIRL's encoder: for a
    quadratic NLL, ``(1/n) NLL(theta) = c + 1/2 (theta - alpha)^T H (theta -
    alpha)``, so ``f(L s) = 2c + (alpha - L s)^T H (alpha - L s)`` and the
    minimiser is ELIRL's code exactly (same ``mu``).  Gradient ``L^T grad f(L s)``.
    Solver: proximal Newton (Lee, Sun & Saunders, "Proximal Newton-type
    methods for minimizing composite functions", SIAM J. Optim. 2014): the
    model ``g^T p + 1/2 p^T B p`` with ``B = L^T [hess f(L s)]_+ L`` (the
    objective's Hessian projected to PSD) is minimised with the exact lasso
    solver of :mod:`elirl_ros.core.lasso`, then a backtracking line search on
    ``f(L s) + mu ||s||_1`` with sufficient decrease; damping ``tau I`` is
    added to ``B`` when a step fails or is longer than a trust radius (which
    doubles after every full step), so flat directions of a one-demonstration
    likelihood do not send the trial point to rewards of 1e12.  Warm start:
    ELIRL's own code.  It stops when the subgradient KKT conditions
    (:func:`direct_kkt_violation`) hold to ``kkt_tol`` (default 1e-7,
    relative to the gradient's size at the start, inside the required 1e-6;
    the objective's own accuracy, set by value iteration, is ~1e-10
    relative).  The sufficient-decrease test allows a rounding-level slack ``4 eps |F|`` so
    that the final, KKT-improving Newton steps are not refused for changes in
    ``F`` below its precision.

``map`` base learner (:func:`basis_informed_fit`)
    Once ``L`` exists, the task's ``alpha_t`` is a MAP estimate under a
    Gaussian prior centred at the basis' reconstruction ``L s``::

        alpha_t = argmin_a  NLL_t(a) + (l2 / 2) ||a||^2 + (w / 2) ||a - L s||^2

    alternating ``s`` (ELIRL's encoder at the new ``(alpha, H)``) and ``alpha``
    for ``rounds`` rounds, so the expansion point is no longer the flat
    single-task optimum.  ``w`` (``prior_weight``) is in units of the summed
    NLL, so the prior's pull does not grow with the number of demonstrations
    (the data's does): ``w = 1`` is a unit-variance prior ``N(L s, I)`` on
    ``alpha``.  ``H_t`` stays the NLL's (per demonstration, prior excluded,
    spec 1): the prior's information is ``L``'s own, counting it in ``A``
    would count it twice.  A maximum-a-posteriori estimate centred on a shared
    model is the hierarchical-Bayes reading of multi-task IRL (Dimitrakakis &
    Rothkopf, "Bayesian multitask inverse reinforcement learning", EWRL 2011;
    Choi & Kim, "Nonparametric Bayesian inverse reinforcement learning for
    multiple reward functions", NeurIPS 2012); here the shared model is ELIRL's
    ``L s``.

A row-sparse basis (:func:`row_sparse_basis`, ``ELIRL(rho=...)``)
    ELIRL's L step (spec 2 step 5) has a Frobenius penalty, which is rotation
    invariant: nothing in it makes the tasks agree on WHICH features matter,
    and with one or two demonstrations per task the basis spreads over
    features that no task needs.  A group lasso over the rows of ``L`` (one
    group per feature) adds that agreement, multi-task feature selection
    (Obozinski, Taskar & Jordan, "Joint covariate selection and joint subspace
    selection for multiple classification problems", Stat. Comput. 2010;
    Argyriou, Evgeniou & Pontil, "Convex multi-task feature learning", Mach.
    Learn. 2008)::

        L = argmin_L  vec(L)^T M vec(L) - 2 c^T vec(L) + rho sum_i ||L_i,:||_2,
        M = A / T + lam I,   c = b / T

    the paper's quadratic with the same sufficient statistics ``A`` and ``b``;
    ``rho = 0`` is the paper's linear solve.  Convex; solved by FISTA (Beck &
    Teboulle, SIAM J. Imaging Sci. 2009) with backtracking and adaptive
    restart (O'Donoghue & Candes, Found. Comput. Math. 2015) from the
    ``rho = 0`` solution, so the step is a pure function of ``(A, b, T)`` like
    the paper's, until the group-lasso KKT conditions
    (:func:`row_group_kkt_violation`) hold to ``kkt_tol``.  Where FISTA's
    linear rate is too slow (a badly conditioned ``M``: condition numbers of
    1e7 were seen), an active-set method finishes from its last iterate
    (:func:`_active_set_newton`: sweeps of exact one-row minimisation move rows
    in and out of the support, Newton's method converges on the non-zero rows,
    where the objective is smooth; in the spirit of the active-set strategy of
    Roth & Fischer, "The group-lasso for generalized linear models", ICML
    2008).  Checked on the
    target regime (``results/variants/rowsparse_check.py``) before it became
    an option.

A shared support, then each task's own fit in it (:func:`shared_support`, :func:`support_refit`)
    The row-sparse basis makes the tasks agree on which features matter; its
    rewards are still ``L s_t``, a Taylor-step code in a k-dimensional span.
    Here the basis only *selects*: the ``r`` features with the largest row
    norms ``||L_i,:||_2`` (the ones the tasks share most), and each task's
    reward is its base learner refitted on those features alone::

        rows = top_r ||L_i,:||_2,     theta_t[rows] = argmin_a NLL_t(a; F[:, rows])
                                                      + (l2/2) ||a||^2,  0 elsewhere

    the relaxed (group) lasso's second stage (Meinshausen, "Relaxed Lasso",
    Comput. Stat. Data Anal. 2007) on the multi-task group lasso's support
    (Obozinski, Taskar & Jordan 2010, above), with a support *budget* ``r``
    instead of the lasso's own support, which with one or two demonstrations
    per task holds 30-40 of 106 features (``results/variants/
    support_check.py``: refitting on all of them gave 0.89x MaxEnt's EVD;
    ``select_check.py``: the top 12 gave 0.66x).  The refit is the plain
    single-task fit on ``r`` instead of ``d`` features: fewer parameters to
    pin down with few demonstrations, and no Taylor step.

The evidence support (:func:`evidence_scores`, :func:`evidence_support`)
    The rows of ``L`` are a poor ranking with one or two demonstrations per
    task: ``A`` weights each task's features by its Hessian, so frequently
    visited features that carry no reward get large rows (on development seeds,
    none of the five rewarded features among ``L``'s five largest rows in one
    of four task sets).  Ranked instead by the evidence the tasks' own fits give
    each feature, the sum over tasks of its Wald statistic under the Laplace
    approximation of each fit::

        z_j = sum_t alpha_tj^2 / [(H_t + l2 I)^{-1}]_jj

    (``H_t`` ELIRL's per-demonstration Hessian, ``l2`` the base learner's
    prior; with equal demonstration counts a constant multiple of the Wald
    statistic of the posterior ``N(alpha_t, (n H_t + n l2 I)^{-1})``), a
    weight that is large relative to how well the demonstrations pin it down
    counts, one that only the prior holds near zero does not.  The marginal
    variance ``[(H + l2 I)^{-1}]_jj`` includes the other features, so a
    feature whose effect another one can take over (a near-duplicate) gets
    less evidence than it would alone, and the budget is not spent on both
    (``results/evidence_support/``: the design study).  The refit on the
    support is the soft one above.

Both are deterministic functions of their inputs.  :class:`ELIRL`
(``encoding="direct"`` / ``"map"``) uses them; the paper's encoder stays the
default.

Revisiting every task with the final basis (:func:`revisit_tasks`)
    ELIRL is an online approximation of the batch multi-task objective
    (spec 1; paper eq. 2-3): each task is encoded once, against the basis of
    its arrival, and never again.  Revisiting every stored task, in arrival
    order, for a few rounds after the last arrival (each revisit: the task's
    contribution removed from ``A`` and ``b``, the task fitted and encoded in
    the learner's mode against the basis without it, ``A``, ``b`` and ``L``
    updated; spec 2, "revisiting a task") is alternating minimisation over
    ``(L, s_1..s_T)`` from ELIRL's online solution (the GO-MTL alternation,
    Kumar & Daume, "Learning task grouping and overlap in multi-task
    learning", ICML 2012, which ELIRL's ELLA ancestor approximates online).
    With ``encoding="map"`` every revisit also refits ``alpha_t`` with the
    prior at the reconstruction of the current ``L`` (the basis-informed base
    learner above), so the early tasks, fitted when there was no basis or a
    poor one, get the prior of the final basis as well.  The cost is one
    revisit (mode fit + two basis solves) per task per round; it changes no
    model of the paper, only how far its objective is optimised.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings
from typing import (TYPE_CHECKING, Any, Callable, Dict, Mapping, Optional, Protocol, Tuple,
                    Union, runtime_checkable)

import numpy as np
import numpy.typing as npt
import scipy.linalg

from elirl_ros.core import lasso
from elirl_ros.core.base import ConvergenceWarning, FloatArray, TaskFit, f64, project_psd

if TYPE_CHECKING:  # pragma: no cover - typing only (elirl imports this module)
    from elirl_ros.core.elirl import ELIRL

__all__ = [
    "ENCODINGS",
    "EncodingObjective",
    "DirectCode",
    "direct_encode",
    "direct_kkt_violation",
    "PriorLearner",
    "basis_informed_fit",
    "revisit_tasks",
    "RowSparseBasis",
    "row_sparse_basis",
    "row_group_kkt_violation",
    "shared_support",
    "support_refit",
    "soft_support_refit",
    "support_theta",
    "evidence_scores",
    "evidence_support",
]

#: ELIRL's encoding modes: the paper's, direct encoding, the MAP base learner.
ENCODINGS = ("paper", "direct", "map")


@runtime_checkable
class EncodingObjective(Protocol):
    """
    A task's smooth objective ``f(theta)`` at ELIRL's scale, ``(2 / n) NLL(theta)``.

    ``f(theta)`` returns ``(value, gradient)`` (float, ndarray of shape (d,));
    ``f.hessian(theta)`` returns its Hessian, ndarray of shape (d, d) (may be
    indefinite: the solver projects it).
    """

    def __call__(self, theta: FloatArray) -> Tuple[float, FloatArray]:
        ...

    def hessian(self, theta: FloatArray) -> FloatArray:
        ...


@dataclasses.dataclass(frozen=True)
class DirectCode:
    """
    Result of :func:`direct_encode`.

    Attributes
    ----------
    s : ndarray of shape (k,)
        The code.
    objective : float
        ``f(L s) + mu ||s||_1``.
    kkt : float
        Subgradient KKT violation at ``s`` (:func:`direct_kkt_violation`).
    iterations : int
        Proximal Newton steps taken.
    n_evaluations : int
        Objective evaluations (line search included).
    converged : bool
        ``kkt`` within the tolerance (see :func:`direct_encode`).

    """

    s: FloatArray
    objective: float
    kkt: float
    iterations: int
    n_evaluations: int
    converged: bool


def direct_kkt_violation(s: npt.ArrayLike, grad_s: npt.ArrayLike, mu: float) -> float:
    """
    Largest subgradient KKT violation of ``min_s f(L s) + mu ||s||_1``.

    Parameters
    ----------
    s : ndarray of shape (k,)
        Candidate code.
    grad_s : ndarray of shape (k,)
        ``L^T grad f(L s)``.
    mu : float >= 0
        L1 weight.

    Returns
    -------
    float
        ``max_j |g_j + mu sign(s_j)|`` over ``s_j != 0`` and
        ``max(0, |g_j| - mu)`` over ``s_j == 0`` (0 at a minimiser of a convex
        ``f``; a stationary point otherwise).

    """
    s_a = f64(s)
    g = f64(grad_s)
    viol = np.where(s_a != 0, np.abs(g + mu * np.sign(s_a)), np.maximum(np.abs(g) - mu, 0.0))
    return float(np.max(viol)) if viol.size else 0.0


def direct_encode(objective: EncodingObjective, L: npt.ArrayLike, mu: float, *,
                  s0: Optional[npt.ArrayLike] = None, kkt_tol: float = 1e-7,
                  max_iter: int = 100) -> DirectCode:
    """
    Direct encoding: ``s = argmin_s f(L s) + mu ||s||_1`` by proximal Newton.

    See the module docstring for the method.

    Parameters
    ----------
    objective : EncodingObjective
        ``f`` and its Hessian, at ELIRL's scale (``(2/n) NLL``).
    L : ndarray of shape (d, k)
        The basis (fixed).
    mu : float >= 0
        L1 weight (the same ``mu`` as ELIRL's encoder).
    s0 : ndarray of shape (k,), optional
        Start (default zeros; ELIRL passes its own code).
    kkt_tol : float, default 1e-7
        Subgradient KKT tolerance, relative to ``max(1, mu, max|g(s0)|)`` with
        ``g(s0) = L^T grad f(L s0)`` at the start.
    max_iter : int, default 100
        Proximal Newton step cap; a ConvergenceWarning when it is hit.

    Returns
    -------
    DirectCode

    Raises
    ------
    ValueError
        On a bad ``L``, ``mu``, ``s0``, tolerance or a non-finite objective
        at the start.

    """
    L_a = f64(L)
    if L_a.ndim != 2 or L_a.shape[1] < 1 or not np.all(np.isfinite(L_a)):
        raise ValueError(f"L must be a finite (d, k) array with k >= 1; got shape {L_a.shape}")
    if not (math.isfinite(float(mu)) and float(mu) >= 0):
        raise ValueError(f"mu must be a finite number >= 0; got mu={mu!r}")
    if not (math.isfinite(float(kkt_tol)) and float(kkt_tol) > 0):
        raise ValueError(f"kkt_tol must be a positive float; got kkt_tol={kkt_tol!r}")
    if int(max_iter) < 0:
        raise ValueError(f"max_iter must be >= 0; got max_iter={max_iter!r}")
    mu = float(mu)
    k = L_a.shape[1]
    s = np.zeros(k) if s0 is None else np.array(s0, dtype=np.float64)
    if s.shape != (k,) or not np.all(np.isfinite(s)):
        raise ValueError(f"s0 must be a finite array of shape ({k},); got shape {s.shape}")

    n_eval = 0

    def evaluate(code: FloatArray) -> Tuple[float, FloatArray]:
        nonlocal n_eval
        n_eval += 1
        value, grad = objective(L_a @ code)
        return float(value) + mu * float(np.sum(np.abs(code))), L_a.T @ f64(grad)

    F, g = evaluate(s)
    if not (math.isfinite(F) and np.all(np.isfinite(g))):
        raise ValueError(f"the objective is not finite at the start s0={s!r}")
    kkt = direct_kkt_violation(s, g, mu)
    tol = float(kkt_tol) * max(1.0, mu, float(np.max(np.abs(g))))
    it = 0
    tau = 0.0
    radius = max(1.0, 2.0 * float(np.max(np.abs(s))))
    while kkt > tol and it < int(max_iter):
        it += 1
        B = L_a.T @ project_psd(objective.hessian(L_a @ s)) @ L_a
        B = 0.5 * (B + B.T)
        scale = max(float(np.max(np.abs(np.diag(B)))), 1e-300)
        accepted = False
        for _ in range(40):                       # damping escalations
            Bd = B + (tau * scale) * np.eye(k)
            s_hat = lasso.solve_quadratic_lasso(0.5 * Bd, 0.5 * (Bd @ s - g), mu,
                                                on_violation="ignore")
            p = s_hat - s
            step = float(np.max(np.abs(p)))
            if step > radius:                     # flat directions: damp, do not leap
                tau = max(10.0 * tau, 1e-6)
                continue
            delta = float(g @ p) + mu * (float(np.sum(np.abs(s_hat))) - float(np.sum(np.abs(s))))
            if not delta < 0.0:
                break                                 # no descent left in the model
            t = 1.0
            for _ in range(30):
                s_new = s + t * p
                F_new, g_new = evaluate(s_new)
                slack = 4.0 * np.finfo(float).eps * abs(F)
                if math.isfinite(F_new) and F_new <= F + 1e-4 * t * delta + slack:
                    accepted = True
                    break
                t *= 0.5
            if accepted:
                radius = 2.0 * radius if t == 1.0 else max(t * step, 1e-12)
                break
            tau = max(10.0 * tau, 1e-6)
        if not accepted:
            break
        s, F, g = s_new, F_new, g_new
        kkt = direct_kkt_violation(s, g, mu)
        tau = 0.1 * tau if tau > 1e-6 else 0.0
    converged = kkt <= tol
    if not converged:
        warnings.warn(
            f"direct encoding stopped after {it} proximal Newton steps with KKT violation "
            f"{kkt:.3g} > {tol:.3g} (k={k}, mu={mu:g})", ConvergenceWarning, stacklevel=2)
    return DirectCode(s=s, objective=F, kkt=kkt, iterations=it, n_evaluations=n_eval,
                      converged=converged)


@runtime_checkable
class PriorLearner(Protocol):
    """A base learner whose ``fit`` accepts a Gaussian prior (``prior_mean``, ``prior_weight``)."""

    def fit(self, task: Any, demos: Any, init: Optional[npt.ArrayLike] = None, *,
            prior_mean: Optional[npt.ArrayLike] = None,
            prior_weight: float = 0.0) -> TaskFit:
        ...


def basis_informed_fit(learner: PriorLearner, task: Any, demos: Any, L: npt.ArrayLike,
                       mu: float, *, prior_weight: float, rounds: int = 2,
                       start: Optional[TaskFit] = None) -> Tuple[TaskFit, FloatArray]:
    """
    MAP base learner with a prior centred at ``L s``, alternating ``s`` and ``alpha``.

    Parameters
    ----------
    learner : PriorLearner
        E.g. :class:`elirl_ros.core.maxent.MaxEntIRL`.
    task, demos
        What ``learner.fit`` takes.
    L : ndarray of shape (d, k)
        The current basis.
    mu : float >= 0
        ELIRL's L1 weight (the encoder of each round).
    prior_weight : float >= 0
        ``w`` of the module docstring; 0 returns the plain fit.
    rounds : int >= 1
        Alternations: encode ``s`` at the current ``(alpha, H)``, refit alpha
        with the prior at ``L s`` (warm started), ``rounds`` times.
    start : TaskFit, optional
        The plain fit, if already computed (else ``learner.fit(task, demos)``).

    Returns
    -------
    fit : TaskFit
        The last MAP fit (its ``hessian`` is the NLL's, per demonstration).
    s : ndarray of shape (k,)
        ELIRL's code of that fit against ``L``.

    Raises
    ------
    ValueError
        On a negative ``prior_weight`` or ``rounds < 1``.

    """
    w = float(prior_weight)
    if not (math.isfinite(w) and w >= 0):
        raise ValueError(f"prior_weight must be a finite number >= 0; got {prior_weight!r}")
    if int(rounds) < 1:
        raise ValueError(f"rounds must be an integer >= 1; got rounds={rounds!r}")
    L_a = f64(L)
    fit = start if start is not None else learner.fit(task, demos)
    s = lasso.encode(fit.alpha, fit.hessian, L_a, mu, check_psd=False)
    if w == 0.0:
        return fit, s
    for _ in range(int(rounds)):
        fit = learner.fit(task, demos, init=fit.alpha, prior_mean=L_a @ s, prior_weight=w)
        s = lasso.encode(fit.alpha, fit.hessian, L_a, mu, check_psd=False)
    return fit, s


def revisit_tasks(model: "ELIRL", learner: Any,
                  data: Mapping[Union[str, int], Tuple[Any, Any, Optional[TaskFit]]],
                  rounds: int = 1) -> Dict[Union[str, int], FloatArray]:
    """
    Revisit every task of ``model`` ``rounds`` times in arrival order (module docstring).

    Each revisit is ``model.observe_task(task_id, learner, task, demos,
    start=fit)``: the learner's own mode (``"paper"``: the stored fit again,
    so only the codes and ``L`` move; ``"map"``: a MAP refit with the prior at
    the current ``L s``; ``"direct"``: direct encoding) against the basis
    without the task, then the basis update.

    Parameters
    ----------
    model : ELIRL
        The learner (changed in place).
    learner : BaseLearner
        What :meth:`ELIRL.observe_task` takes (e.g. ``MaxEntIRL``).
    data : mapping of task_id -> (task, demos, fit or None)
        Every stored task's base-learner input and, optionally, its plain fit
        (the ``start`` of :meth:`ELIRL.observe_task`; None refits it).
    rounds : int >= 0
        Passes over all tasks (0: nothing changes).

    Returns
    -------
    dict of task_id -> ndarray of shape (k,)
        The codes after the last round (``model.code``).

    Raises
    ------
    ValueError
        On ``rounds < 0`` or a stored task missing from ``data`` (checked
        before anything changes).  An error of the base learner part-way
        leaves the tasks revisited so far revisited.

    """
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 0:
        raise ValueError(f"rounds must be an integer >= 0; got rounds={rounds!r}")
    order = model.task_ids
    missing = [tid for tid in order if tid not in data]
    if missing:
        raise ValueError(f"revisit_tasks needs every stored task in data; missing "
                         f"{missing[:10]}")
    for _ in range(rounds):
        for tid in order:
            task, demos, start = data[tid]
            model.observe_task(tid, learner, task, demos, start=start)
    return {tid: model.code(tid) for tid in order}


@dataclasses.dataclass(frozen=True)
class RowSparseBasis:
    """
    Result of :func:`row_sparse_basis`.

    Attributes
    ----------
    L : ndarray of shape (d, k)
        The basis.
    objective : float
        ``vec(L)^T M vec(L) - 2 c^T vec(L) + rho sum_i ||L_i,:||_2``.
    kkt : float
        Group-lasso KKT violation at ``L`` (:func:`row_group_kkt_violation`).
    iterations : int
        FISTA iterations taken.
    converged : bool
        ``kkt`` within the tolerance.

    """

    L: FloatArray
    objective: float
    kkt: float
    iterations: int
    converged: bool


def row_group_kkt_violation(L: npt.ArrayLike, G: npt.ArrayLike, rho: float) -> float:
    """
    Largest KKT violation of ``min_L f(L) + rho sum_i ||L_i,:||_2`` (rows as groups).

    Parameters
    ----------
    L : ndarray of shape (d, k)
        Candidate basis.
    G : ndarray of shape (d, k)
        Gradient of the smooth part ``f`` at ``L``.
    rho : float >= 0
        Group weight.

    Returns
    -------
    float
        ``max_i ||G_i + rho L_i / ||L_i||||`` over non-zero rows and
        ``max(0, ||G_i|| - rho)`` over zero rows (0 at the minimiser of a
        convex ``f``).

    """
    L_a, G_a = f64(L), f64(G)
    norms = np.linalg.norm(L_a, axis=1)
    nz = norms > 0
    viol = np.maximum(np.linalg.norm(G_a, axis=1) - float(rho), 0.0)
    if np.any(nz):
        viol[nz] = np.linalg.norm(G_a[nz] + float(rho) * L_a[nz] / norms[nz, None], axis=1)
    return float(np.max(viol)) if viol.size else 0.0


def _row_prox(Z: FloatArray, threshold: float) -> FloatArray:
    """Proximal map of ``threshold * sum_i ||Z_i,:||``: shrink every row's norm."""
    norms = np.linalg.norm(Z, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.where(norms > threshold, 1.0 - threshold / norms, 0.0)
    return Z * shrink


def _block_minimiser(A: FloatArray, g: FloatArray, rho: float) -> FloatArray:
    """
    Return the minimiser of ``x^T A x + g^T x + rho ||x||_2`` over ``x`` in R^k (``A`` SPD).

    Zero when ``||g|| <= rho``; otherwise ``x = -(2 A + (rho / r) I)^-1 g`` with
    ``r = ||x|| > 0`` the root of ``sum_j beta_j^2 / (2 a_j + rho / r)^2 = r^2``
    (``A = Q diag(a) Q^T``, ``beta = Q^T g``), found by bisection on ``r``: the
    left side minus the right is decreasing in ``r`` (one root).
    """
    g_norm = float(np.linalg.norm(g))
    if g_norm <= rho:
        return np.zeros_like(g)
    a, Q = np.linalg.eigh(A)
    beta = Q.T @ g

    def excess(r: float) -> float:
        return float(np.sqrt(np.sum((beta / (2.0 * a + rho / r)) ** 2))) - r

    lo, hi = 0.0, (g_norm - rho) / (2.0 * float(a[0]))   # excess(hi) <= 0 <= excess(0+)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if excess(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    r = hi
    out: FloatArray = -(Q @ (beta / (2.0 * a + rho / r)))
    return out


def _newton_on_rows(M: FloatArray, c: FloatArray, rho: float, d: int, k: int,
                    x: FloatArray, rows: npt.NDArray[np.int_], gtol: float,
                    max_newton: int) -> Tuple[FloatArray, npt.NDArray[np.int_], int]:
    """
    Take damped Newton steps on the rows ``rows`` of ``x`` (all non-zero), others held.

    See :func:`_active_set_newton`.  Stops when the gradient on those rows is at
    most ``gtol`` per row, the line search fails, or rows collapse towards zero
    (their norm falls below 1e-8 of its start: their kink, which the next block
    sweep handles); those rows are returned (set to zero).

    Returns
    -------
    x : ndarray of shape (d*k,)
    collapsed : ndarray of int
        Rows set to zero.
    steps : int

    """
    cols = d * np.arange(k)
    idx = (rows[:, None] + cols[None, :]).ravel()          # row-major over the rows
    held = np.ones(x.size, dtype=bool)
    held[idx] = False
    M_S = M[np.ix_(idx, idx)]
    c_S = c[idx] - M[np.ix_(idx, np.flatnonzero(held))] @ x[held]
    n_rows = rows.size

    def F_S(z: FloatArray) -> float:
        return (float(z @ (M_S @ z)) - 2.0 * float(c_S @ z)
                + rho * float(np.sum(np.linalg.norm(z.reshape((n_rows, k)), axis=1))))

    def grad_S(z: FloatArray) -> FloatArray:
        Z = z.reshape((n_rows, k))
        out: FloatArray = (2.0 * (M_S @ z - c_S)
                           + rho * (Z / np.linalg.norm(Z, axis=1)[:, None]).ravel())
        return out

    x = x.copy()
    z = x[idx]
    start = np.linalg.norm(z.reshape((n_rows, k)), axis=1)
    steps = 0
    collapsed = np.zeros(0, dtype=int)
    for _ in range(max_newton):
        Z = z.reshape((n_rows, k))
        norms = np.linalg.norm(Z, axis=1)
        grad = grad_S(z)
        if float(np.max(np.linalg.norm(grad.reshape((n_rows, k)), axis=1))) <= gtol:
            break
        H = 2.0 * M_S
        for r in range(n_rows):
            u = Z[r] / norms[r]
            b = slice(r * k, (r + 1) * k)
            H[b, b] += rho * (np.eye(k) - np.outer(u, u)) / norms[r]
        try:
            step = -np.linalg.solve(H, grad)
        except np.linalg.LinAlgError:
            break
        f0, slope, t = F_S(z), float(grad @ step), 1.0
        z_new = z + step
        # Armijo; at t = 1 also a halved gradient (near the minimiser F's decrease
        # drowns in rounding while the gradient still shrinks)
        ok = (F_S(z_new) <= f0 + 1e-4 * slope
              or float(np.linalg.norm(grad_S(z_new))) < 0.5 * float(np.linalg.norm(grad)))
        while not ok and t > 1e-10:
            t *= 0.5
            z_new = z + t * step
            ok = F_S(z_new) <= f0 + 1e-4 * t * slope
        if not ok:
            break
        z = z_new
        steps += 1
        small = np.linalg.norm(z.reshape((n_rows, k)), axis=1) <= 1e-8 * start
        if np.any(small):
            z.reshape((n_rows, k))[small] = 0.0
            collapsed = rows[small]
            break
    x[idx] = z
    return x, collapsed, steps


def _active_set_newton(M: FloatArray, c: FloatArray, rho: float, d: int, k: int,
                       x: FloatArray, tol: float, max_outer: int = 50,
                       max_newton: int = 30) -> Tuple[FloatArray, float, int]:
    """
    Finish :func:`row_sparse_basis` from ``x``: block sweeps, then Newton on the active rows.

    Each round is one sweep of exact block minimisation over the rows
    (:func:`_block_minimiser`: a row becomes exactly zero where zero is its best
    value given the others, a zero row comes back where it is not; a descent
    that converges for this convex, row-separable problem: Tseng, J. Optim.
    Theory Appl. 2001), which fixes the support, then damped Newton steps on the
    non-zero rows, where ``F(v) = v^T M v - 2 c^T v + rho sum_i ||v_i||`` is
    smooth (gradient ``2 (M v - c)_S + rho u_i``, ``u_i = v_i / ||v_i||``;
    Hessian ``2 M_SS + rho blockdiag((I - u_i u_i^T) / ||v_i||)``, positive
    definite), which converge fast where the sweep alone crawls (a badly
    conditioned ``M`` couples the rows).  Until the KKT conditions
    (:func:`row_group_kkt_violation`) hold to ``tol``.  Row ``i`` of ``L`` is
    ``v[i + d j]``, ``j < k`` (column-major ``vec``).

    Returns
    -------
    x : ndarray of shape (d*k,)
        The last iterate.
    kkt : float
        Its KKT violation.
    iterations : int
        Newton steps taken.

    """
    cols = d * np.arange(k)
    blocks = [i + cols for i in range(d)]
    M_blocks = [M[np.ix_(ii, ii)] for ii in blocks]

    def kkt_of(v: FloatArray) -> float:
        return row_group_kkt_violation(v.reshape((d, k), order="F"),
                                       (2.0 * (M @ v - c)).reshape((d, k), order="F"), rho)

    x = x.copy()
    steps = 0
    kkt = kkt_of(x)
    for _ in range(max_outer):
        if kkt <= tol:
            break
        for i, ii in enumerate(blocks):            # one sweep of exact block minimisation
            # F as a function of row i alone: x_i^T M_ii x_i + g^T x_i + rho ||x_i||
            g = 2.0 * (M[ii] @ x - c[ii]) - 2.0 * (M_blocks[i] @ x[ii])
            x[ii] = _block_minimiser(M_blocks[i], g, rho)
        row_norms = np.linalg.norm(x.reshape((d, k), order="F"), axis=1)
        # rows near their kink (tiny next to the largest) stay where the sweep put
        # them: in Newton's Hessian their rho / ||v_i|| would swamp everything else
        rows = np.flatnonzero(row_norms > 1e-6 * float(np.max(row_norms, initial=0.0)))
        for _ in range(5):                 # rows that collapse leave S; Newton goes on
            if not rows.size:
                break
            x, collapsed, n = _newton_on_rows(M, c, rho, d, k, x, rows, 0.1 * tol,
                                              max_newton)
            steps += n
            if not collapsed.size:
                break
            rows = np.setdiff1d(rows, collapsed)
        kkt = kkt_of(x)
    return x, kkt, steps


#: FISTA hands over to the active-set finish when its best KKT violation has not
#: halved for this many iterations (a stall: seen at d = 217, k = 10, where all 5000
#: iterations ran at 57 ms each before Newton finished in seconds)
STALL_WINDOW = 100


def _fista(M: FloatArray, c: FloatArray, rho: float, mat: Callable[[FloatArray], FloatArray],
           vec: Callable[[FloatArray], FloatArray],
           kkt_at: Callable[[FloatArray, FloatArray], float], x: FloatArray, Mx: FloatArray,
           kkt: float, lip: float, tol: float, it: int, max_iter: int
           ) -> Tuple[FloatArray, FloatArray, float, int]:
    """
    FISTA iterations of :func:`row_sparse_basis` from ``x`` (``Mx = M x``, momentum reset).

    Stops when the KKT violation is at most ``tol``, at ``max_iter`` iterations in
    all (``it`` counts those already made), or when the best violation has not
    halved in :data:`STALL_WINDOW` iterations. Returns ``(x, M x, kkt, it)``.
    """
    y, My, x_prev, Mx_prev, t = x.copy(), Mx.copy(), x.copy(), Mx.copy(), 1.0
    best, best_it = kkt, it
    while kkt > tol and it < max_iter:
        it += 1
        g = 2.0 * (My - c)
        f_y = float(y @ My) - 2.0 * float(c @ y)
        for _ in range(60):
            x_new = vec(_row_prox(mat(y - g / lip), rho / lip))
            Mx_new = M @ x_new
            f_x = float(x_new @ Mx_new) - 2.0 * float(c @ x_new)
            diff = x_new - y
            bound = f_y + float(g @ diff) + 0.5 * lip * float(diff @ diff)
            if f_x <= bound + 8.0 * np.finfo(float).eps * max(abs(f_y), 1.0):
                break
            lip *= 2.0
        if float((y - x_new) @ (x_new - x)) > 0.0:       # adaptive restart
            t = 1.0
        t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        beta = (t - 1.0) / t_new
        x_prev, Mx_prev, x, Mx = x, Mx, x_new, Mx_new
        y = x + beta * (x - x_prev)
        My = Mx + beta * (Mx - Mx_prev)
        t = t_new
        kkt = kkt_at(x, Mx)
        if kkt <= 0.5 * best:
            best, best_it = kkt, it
        elif it - best_it >= STALL_WINDOW:
            break
    return x, Mx, kkt, it


def row_sparse_basis(M: npt.ArrayLike, c: npt.ArrayLike, rho: float, d: int, k: int, *,
                     start: Optional[npt.ArrayLike] = None, kkt_tol: float = 1e-6,
                     max_iter: int = 5000) -> RowSparseBasis:
    """
    Solve ELIRL's L step with a group lasso over the rows of ``L`` (module docstring).

    Minimises ``v^T M v - 2 c^T v + rho sum_i ||L_i,:||_2`` over
    ``v = vec(L)`` (column-major, the layout of ELIRL's ``A`` and ``b``).

    Parameters
    ----------
    M : ndarray of shape (d*k, d*k)
        Symmetric positive definite (ELIRL: ``A / T + lam I``).
    c : ndarray of shape (d*k,)
        ELIRL: ``b / T``.
    rho : float >= 0
        Group weight (0: the plain quadratic, ``M v = c``).
    d, k : int
        Shape of ``L``.
    start : ndarray of shape (d, k), optional
        Start of the iteration (default: the ``rho = 0`` solution).
    kkt_tol : float, default 1e-6
        Stop when the KKT violation is at most ``kkt_tol * max(1, rho,
        max_i ||2 c_i||)`` (the scale of the gradient at ``L = 0``).  FISTA
        converges linearly here (``M`` is strongly convex) but slowly where
        a row's norm hovers at the threshold; 1e-6 relative is far below the
        accuracy of ELIRL's inputs (the Hessians) and is reached in a few
        hundred iterations on the study's problems (16x16 Objectworld, d =
        106, k = 10: 0.1-2 s per update), where 1e-7 sometimes took 20000.
    max_iter : int, default 5000
        FISTA iteration cap (over all its rounds).  When FISTA stalls (its best
        KKT violation has not halved in :data:`STALL_WINDOW` iterations) or hits
        the cap, :func:`_active_set_newton` finishes from its last iterate; if
        that does not finish either, FISTA resumes from Newton's iterate until
        the next stall or the cap.  A ConvergenceWarning only if the last finish
        fails too (the result is then the last iterate).

    Returns
    -------
    RowSparseBasis

    Raises
    ------
    ValueError
        On bad shapes, a negative or non-finite ``rho`` or tolerance.

    """
    M_a, c_a = f64(M), f64(c)
    n = int(d) * int(k)
    if M_a.shape != (n, n) or c_a.shape != (n,):
        raise ValueError(f"M must be ({n}, {n}) and c ({n},) for d={d}, k={k}; got "
                         f"{M_a.shape} and {c_a.shape}")
    if not (math.isfinite(float(rho)) and float(rho) >= 0):
        raise ValueError(f"rho must be a finite number >= 0; got rho={rho!r}")
    if not (math.isfinite(float(kkt_tol)) and float(kkt_tol) > 0):
        raise ValueError(f"kkt_tol must be a positive float; got kkt_tol={kkt_tol!r}")
    rho = float(rho)

    def mat(v: FloatArray) -> FloatArray:
        return v.reshape((d, k), order="F")

    def vec(L: FloatArray) -> FloatArray:
        return np.ravel(L, order="F")

    x: FloatArray
    if start is None:
        x = f64(np.linalg.solve(M_a, c_a))
    else:
        x = vec(np.array(start, dtype=np.float64))
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"start must be a finite ({d}, {k}) array")
    Mx = M_a @ x
    tol = float(kkt_tol) * max(1.0, rho, float(np.max(np.linalg.norm(mat(2.0 * c_a), axis=1))))

    def kkt_at(v: FloatArray, Mv: FloatArray) -> float:
        return row_group_kkt_violation(mat(v), mat(2.0 * (Mv - c_a)), rho)

    kkt = kkt_at(x, Mx)
    # Lipschitz constant of the smooth part's gradient, 2 lambda_max(M): a power
    # iteration's estimate; the backtracking below doubles it where it is too small
    u = np.ones(n) / math.sqrt(n)
    for _ in range(20):
        w = M_a @ u
        norm = float(np.linalg.norm(w))
        if norm == 0.0:
            break
        u = w / norm
    lip = max(2.0 * float(u @ (M_a @ u)), 1e-300)
    it = newton = 0
    while True:
        x, Mx, kkt, it = _fista(M_a, c_a, rho, mat, vec, kkt_at, x, Mx, kkt, lip, tol, it,
                                int(max_iter))
        if kkt <= tol:
            break
        # FISTA stalled or hit its cap: finish by Newton on the support
        x, kkt, steps = _active_set_newton(M_a, c_a, rho, int(d), int(k), x, tol)
        newton += steps
        Mx = M_a @ x
        if kkt <= tol or it >= int(max_iter):
            break
        kkt = kkt_at(x, Mx)        # Newton did not finish: FISTA resumes from its iterate
    L = mat(x).copy()
    L[np.linalg.norm(L, axis=1) == 0.0] = 0.0
    objective = (float(x @ Mx) - 2.0 * float(c_a @ x)
                 + rho * float(np.sum(np.linalg.norm(L, axis=1))))
    converged = kkt <= tol
    if not converged:
        warnings.warn(f"row-sparse basis stopped after {it} FISTA iterations and {newton} "
                      f"Newton steps with KKT violation {kkt:.3g} > {tol:.3g} (d={d}, k={k}, "
                      f"rho={rho:g})",
                      ConvergenceWarning, stacklevel=2)
    return RowSparseBasis(L=L, objective=objective, kkt=kkt, iterations=it,
                          converged=converged)


# --------------------------------------------------------------------------
# a shared support, then each task's own fit inside it

def shared_support(L: npt.ArrayLike, size: int) -> npt.NDArray[np.intp]:
    """
    Return the ``size`` rows of ``L`` with the largest norms (non-zero rows only), ascending.

    Parameters
    ----------
    L : ndarray of shape (d, k)
        A basis (the row-sparse one of ``ELIRL(rho=...)`` is made for this).
    size : int >= 1
        The support budget ``r``.

    Returns
    -------
    ndarray of int, shape (min(size, number of non-zero rows),)
        Row (feature) indices, ascending; ties in norm go to the lower index.

    Raises
    ------
    ValueError
        On an ``L`` that is not a finite 2-D array or a ``size`` below 1.

    """
    L_a = f64(L)
    if L_a.ndim != 2 or not np.all(np.isfinite(L_a)):
        raise ValueError(f"L must be a finite array of shape (d, k); got shape {L_a.shape}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size must be an integer >= 1; got size={size!r}")
    norms = np.linalg.norm(L_a, axis=1)
    ranked = np.argsort(-norms, kind="stable")[:int(size)]
    return np.sort(ranked[norms[ranked] > 0.0])


def evidence_scores(alphas: npt.ArrayLike, hessians: npt.ArrayLike, l2: float
                    ) -> FloatArray:
    """
    Return each feature's evidence over the tasks, ``z_j`` (module docstring).

    ``z_j = sum_t alpha_tj^2 / [(H_t + l2 I)^{-1}]_jj``; the inverse's diagonal
    from a Cholesky factor of ``H_t + l2 I`` (``H_t`` projected onto the PSD cone
    first, as ELIRL's updates use it).

    Parameters
    ----------
    alphas : array-like of shape (T, d)
        The tasks' single-task optima ``alpha_t``.
    hessians : array-like of shape (T, d, d)
        Their per-demonstration Hessians ``H_t`` (symmetric).
    l2 : float > 0
        The base learner's prior weight.

    Returns
    -------
    ndarray of shape (d,)
        ``z >= 0``; zeros for ``T = 0``.

    Raises
    ------
    ValueError
        On shapes that do not match, non-finite entries or ``l2`` not > 0.

    """
    a = f64(alphas)
    H = f64(hessians)
    if a.ndim != 2 or H.shape != (a.shape[0], a.shape[1], a.shape[1]):
        raise ValueError(f"alphas must have shape (T, d) and hessians (T, d, d); got "
                         f"{a.shape} and {H.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(H))):
        raise ValueError("alphas and hessians must be finite")
    if isinstance(l2, bool) or not isinstance(l2, numbers.Real) or not np.isfinite(l2) \
            or not l2 > 0:
        raise ValueError(f"l2 must be a finite float > 0; got {l2!r}")
    z = np.zeros(a.shape[1])
    eye = np.eye(a.shape[1])
    for alpha, hess in zip(a, H):
        # diag((H + l2 I)^{-1}) = squared column norms of C^{-1} (C C^T = H + l2 I)
        C = np.linalg.cholesky(project_psd(hess) + float(l2) * eye)
        Cinv = scipy.linalg.solve_triangular(C, eye, lower=True)
        z += alpha * alpha / np.einsum("ij,ij->j", Cinv, Cinv)
    return z


def evidence_support(scores: npt.ArrayLike, size: int) -> npt.NDArray[np.intp]:
    """
    Return the ``size`` features with the largest evidence (non-zero only), ascending.

    Parameters
    ----------
    scores : array-like of shape (d,)
        :func:`evidence_scores`.
    size : int >= 1
        The support budget ``r``.

    Returns
    -------
    ndarray of int, shape (min(size, number of non-zero scores),)
        Ties go to the lower index (as :func:`shared_support`).

    """
    z = f64(scores)
    if z.ndim != 1 or not np.all(np.isfinite(z)):
        raise ValueError(f"scores must be a finite array of shape (d,); got shape {z.shape}")
    return shared_support(z[:, None], size)


def soft_support_refit(learner: Any, task: Any, demos: Any, rows: npt.ArrayLike,
                       outside_l2: float) -> FloatArray:
    """
    Refit one task on all features, with a stronger prior outside the support ``rows``.

    The MAP reward of MaxEnt IRL with the prior ``sum_j w_j theta_j^2 / 2``, ``w_j =
    learner.l2`` on ``rows`` and ``outside_l2`` elsewhere: a feature outside the
    shared support is not removed (as :func:`support_refit` does) but has to earn
    its weight, so a task whose reward uses a feature the support missed can still
    use it. Computed as the learner's own fit on the MDP with the features outside
    ``rows`` scaled by ``sqrt(l2 / outside_l2)``
    (:meth:`elirl_ros.core.mdp.TabularMDP.scale_features`).

    Parameters
    ----------
    learner : MaxEntIRL
        Its ``l2`` (> 0) is the prior on the support.
    task : TabularMDP
        The task.
    demos
        The task's demonstrations.
    rows : array-like of int, shape (r,)
        The support (:func:`shared_support`).
    outside_l2 : float > 0
        The prior's weight on every other feature.

    Returns
    -------
    ndarray of shape (d,)

    Raises
    ------
    ValueError
        On a learner without a positive ``l2``, a task that cannot scale its
        features, or an ``outside_l2`` that is not finite and > 0.

    """
    l2 = getattr(learner, "l2", None)
    if isinstance(l2, bool) or not isinstance(l2, numbers.Real) or not float(l2) > 0:
        raise ValueError(f"a soft support needs a base learner with l2 > 0; got l2={l2!r}")
    if isinstance(outside_l2, bool) or not isinstance(outside_l2, numbers.Real) \
            or not np.isfinite(outside_l2) or outside_l2 <= 0:
        raise ValueError(f"outside_l2 must be a finite float > 0; got {outside_l2!r}")
    scale_features = getattr(task, "scale_features", None)
    if scale_features is None:
        raise ValueError(f"a soft support needs a task with scale_features (a TabularMDP); "
                         f"got {type(task).__name__}")
    scale = np.full(int(task.n_features), float(np.sqrt(float(l2) / float(outside_l2))))
    scale[np.asarray(rows, dtype=np.intp).reshape(-1)] = 1.0
    fit = learner.fit(scale_features(scale), demos)
    return f64(np.asarray(fit.alpha, dtype=np.float64) * scale)


def support_theta(learner: Any, task: Any, demos: Any, rows: npt.ArrayLike,
                  outside_l2: float = 0.0) -> FloatArray:
    """
    Return a task's reward (d,) read out on the support ``rows``, hard or soft.

    ``outside_l2 = 0``: :func:`support_refit`'s (the features outside ``rows``
    removed); ``> 0``: :func:`soft_support_refit`'s (kept, under that prior weight).
    """
    if outside_l2:
        return soft_support_refit(learner, task, demos, rows, outside_l2)
    theta, _ = support_refit(learner, task, demos, rows)
    return f64(theta)


def support_refit(learner: Any, task: Any, demos: Any, rows: npt.ArrayLike
                  ) -> Tuple[FloatArray, Optional[TaskFit]]:
    """
    Refit one task's base learner on the features ``rows`` only (module docstring).

    Parameters
    ----------
    learner : BaseLearner
        E.g. :class:`elirl_ros.core.maxent.MaxEntIRL` (its own prior and settings).
    task
        What ``learner.fit`` takes, with ``restrict_features(rows)`` and
        ``n_features`` (:class:`elirl_ros.core.mdp.TabularMDP`).
    demos
        The task's demonstrations (all of them).
    rows : array-like of int, shape (r,)
        The support (:func:`shared_support`); empty gives ``theta = 0``.

    Returns
    -------
    theta : ndarray of shape (d,)
        The refit's alpha on ``rows``, 0 elsewhere.
    fit : TaskFit or None
        The reduced fit (its ``alpha`` and ``hessian`` have shape (r,), (r, r));
        None for an empty support.

    """
    restrict = getattr(task, "restrict_features", None)
    if restrict is None:
        raise ValueError(f"a support refit needs a task with restrict_features (a TabularMDP); "
                         f"got {type(task).__name__}")
    idx = np.asarray(rows, dtype=np.intp).reshape(-1)
    theta = np.zeros(int(task.n_features))
    if idx.size == 0:
        return theta, None
    fit = learner.fit(restrict(idx), demos)
    theta[idx] = fit.alpha
    return theta, fit
