"""
Cross-domain ELIRL: groups with their own feature spaces share one basis (Appendix C).

Implements spec section 5 (``/work/shared/spec/ELIRL.md``) on top of the
single-domain learner of :mod:`elirl_ros.core.elirl`.  Tasks come in groups
``g``; every task of group ``g`` has features of dimension ``d_g`` (fixed by
the group's first task).  A projection ``Psi_g`` of shape (d_g, d) per group
specialises the shared basis ``L`` of shape (d, k), so a task's reward
weights are ``theta_t = Psi_g L s_t`` (shape (d_g,), the group's own feature
space).  The objective (Appendix C, Eq. C.1, with the group terms weighted
``1/T_g`` as in the original code and averaged over the ``G`` groups that
have tasks, so that one group is exactly spec 1)::

    J = 1/G sum_g [ 1/T_g sum_{t in g} { (alpha_t - Psi_g L s_t)^T H~_t (alpha_t - Psi_g L s_t)
                                         + mu ||s_t||_1 }
                    + psi_ridge ||Psi_g||_F^2 ]
        + basis_ridge ||L||_F^2                                              (C.1)

Keyword names of the spec's hyper-parameters: ``mu`` = mu_1 (lasso weight of
the encoder), ``psi_ridge`` = mu_2 (the appendix's gamma, ridge on every
``Psi_g``), ``basis_ridge`` = mu_3 (the appendix's lambda, ridge on ``L``),
``k`` (columns of ``L``), ``latent_dim`` = d (rows of ``L``, the shared
latent feature dimension).  Original values: k=6, d=6, mu=10, psi_ridge=10,
basis_ridge=1e-3.

Per-task update (:meth:`CrossDomainELIRL.observe`; the original's order)::

    H   <- symmetrise(H), negative eigenvalues clipped to 0           (spec 2 step 2)
    s   <- argmin_s (alpha - Psi_g L s)^T H (alpha - Psi_g L s) + mu ||s||_1
    H~  <- H / (alpha^T H alpha)     (kept as H when alpha^T H alpha is ~0)
    A_g <- A_g + (s s^T) kron H~     (d_g k, d_g k)
    b_g <- b_g + vec(H~ alpha s^T)   (d_g k,), vec column-major
    one round:  vec(Psi_g) <- closed-form ridge solve (below)
                L          <- block-coordinate descent over L's columns
                columns of L with squared norm < 1e-10 <- fresh N(0, 1) draws

Ridge update of ``Psi_g`` (``L`` and the codes fixed; the minimiser of J in
``Psi_g``, with ``K_L = L kron I_{d_g}``)::

    (K_L A_g K_L^T / T_g + psi_ridge I) vec(Psi_g) = K_L b_g / T_g     (d_g d unknowns)

Block-coordinate update of ``L`` (every ``Psi_g`` and code fixed): J is the
quadratic ``vec(L)^T M vec(L) - 2 r^T vec(L) + const`` with::

    M = 1/G sum_g 1/T_g (I_k kron Psi_g^T) A_g (I_k kron Psi_g) + basis_ridge I_{dk}
    r = 1/G sum_g 1/T_g (I_k kron Psi_g^T) b_g

and each block step sets column ``j`` to its exact minimiser with the other
columns fixed, ``M_jj l_j = r_j - sum_{i != j} M_ji l_i`` (block Gauss-Seidel,
warm-started from the current ``L``), sweeping ``j = 0 .. k-1`` until
``||L_new - L_old||_F <= basis_tol ||L_old||_F`` or ``basis_max_sweeps``
sweeps (spec: 100 and 1e-3).  Every step of the round minimises J exactly
over its block, so J never increases over a round (before a zero column is
re-drawn).

Initialisation: ``L0 ~ N(0, 1)^{d x k}`` is drawn from
``np.random.default_rng(seed)`` at construction; a new group's ``Psi_g`` is
drawn from the same generator as ``N(0, 1/d)^{d_g x d}`` when its first task
arrives (random, not zeros: the original started group 1 at zeros, which
makes every code 0 and keeps ``Psi`` at 0).  With ``init_with_first_k`` the
first ``k`` distinct tasks (over all groups) get the one-hot codes
``e_0 .. e_{k-1}``; a revisit of one of them keeps its one-hot code only while
no more than ``k`` tasks have arrived, as in :class:`~elirl_ros.core.elirl.ELIRL`.
A ridge solve that would leave ``Psi_g`` numerically zero
(``||Psi_g||_F^2 < 1e-10``: every code of the group is 0) keeps the previous
``Psi_g`` instead (counted in :attr:`CrossDomainELIRL.psi_kept`), since a zero
projection could never be left again.

Revisits (spec 2): the task's stored contribution is removed from ``A_g`` and
``b_g``, one round is run with ``T_g - 1`` tasks (a group left empty gets back
its initial ``Psi_g``; with no task left at all ``L`` is ``L0``), the task is
encoded against that ``Psi_g L``, added back and a round run with ``T_g``
tasks.  As in :class:`~elirl_ros.core.elirl.ELIRL`, the exact state from
which the most recent observe started is kept, so observing the same task
again restores it bit for bit instead of subtracting.

With one group whose projection is fixed to the identity
(:meth:`CrossDomainELIRL.fix_projection`) and ``rescale_hessian=False`` the
learner is plain ELIRL with ``lam = basis_ridge`` (tested to rounding, with
a tight ``basis_tol``).

Correspondence-anchored priors (ours, beyond the spec; ``psi_prior="correspondence"``).
A group may say what its features mean: one name per feature (``feature_names``
of its first task, e.g. Objectworld's ``"outer2_d3"`` = "within distance 3 of
outer colour 2").  The learner's ``vocabulary`` (V distinct names, V <= d) is
the shared space: latent coordinate ``j < V`` means ``vocabulary[j]``.  The
names of a group induce the map (:func:`correspondence_map`)::

    P_g[i, j] = 1 if feature_names[i] == vocabulary[j] else 0        (d_g, d)

which is the named group's ``Psi0_g`` (its initial projection and the centre
of its ridge: ``psi_ridge ||Psi_g - P_g||_F^2`` in C.1).  ``Psi_g`` is still
learned; its ridge step is solved in the ``d_g k`` unknowns of ``Q = Psi_g L``
instead of the ``d_g d`` of ``Psi_g`` (:func:`ridge_psi_reduced`, exact)::

    (rho T_g I + (G kron I_{d_g}) A_g) vec(Q) = rho T_g vec(P_g L) + (G kron I_{d_g}) b_g
    Psi_g = P_g + (B_g - mat(A_g vec(Q))) L^T / (rho T_g)

with ``rho = psi_ridge``, ``G = L^T L`` (k, k) and ``vec(B_g) = b_g``.  While a
named group is young (``T_g <= young_tasks`` after the new task arrives) the
update round is followed by ``young_alternations`` alternations: every task of
the group is re-encoded against ``Psi_g L``, ``A_g`` and ``b_g`` are rebuilt
from the new codes, and one round (``Psi_g`` ridge, ``L`` columns) is run.
Observing the most recent task of such a group again is then a revisit
computed by subtraction, not the bit-for-bit restore.  Groups without names
behave exactly as with ``psi_prior="initial"`` (random ``Psi0_g``, the ridge
of :func:`ridge_psi`, no alternations); under ``"zero"`` and ``"initial"``
names are only kept (validated, saved), not used.

Persistence: :meth:`CrossDomainELIRL.save` / :meth:`CrossDomainELIRL.load`
(atomic, no pickle, SHA-256 checked, :mod:`elirl_ros.core.io`).  A learner
with neither the correspondence prior nor named groups writes version 1,
exactly as before; otherwise version 2 (vocabulary, young-group settings and
each group's names; ``Psi0_g`` holds the map).
"""

from __future__ import annotations

import dataclasses
import numbers
import os
import types
import warnings
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt
import scipy.linalg

from elirl_ros.core.base import ConvergenceWarning, TaskFit
from elirl_ros.core.base import project_psd as _project_psd
from elirl_ros.core.io import StateFileError
from elirl_ros.core.io import write_checked_npz as _write_checked_npz
from elirl_ros.core.lasso import encode as _encode
from elirl_ros.core.lifelong.base import (LifelongBase, MetaValue, Progress, TaskId,
                                          check_metadata, check_task_id, copy_rng,
                                          pack_metadata, unpack_metadata)
from elirl_ros.core.lifelong.model import TaskDataLike

__all__ = ["CrossDomainELIRL", "CrossDomainTaskRecord", "GroupState",
           "CrossDomainStateError", "RoundStats", "ridge_psi", "project_group",
           "basis_system", "basis_column_sweeps", "ridge_psi_reduced", "correspondence_map",
           "check_feature_names", "PSI_PRIORS"]

FloatArray = npt.NDArray[np.float64]
GroupId = Union[str, int]

FORMAT_NAME = "elirl_ros.core.crossdomain.CrossDomainELIRL"
FORMAT_VERSION = 1
#: Version written when the correspondence prior or feature names are in use.
FORMAT_VERSION_NAMES = 2
#: The centres of the Psi_g ridge (``psi_prior``).
PSI_PRIORS = ("zero", "initial", "correspondence")
#: Squared column norm under which a column of L is re-drawn (spec 2 step 6).
ZERO_COLUMN_TOL = 1e-10
#: Squared Frobenius norm under which a ridge-updated Psi_g counts as zero.
ZERO_PSI_TOL = 1e-10
#: alpha^T H alpha <= RESCALE_FLOOR * ||alpha||^2 * trace(H) counts as 0 (no rescale).
RESCALE_FLOOR = 1e-12
#: A fixed projection whose smallest singular value is below this times its
#: largest is singular.
SINGULAR_RTOL = 1e-10


class CrossDomainStateError(StateFileError):
    """A saved cross-domain state file is corrupt, tampered with or of another version."""


def _ro(arr: Any) -> FloatArray:
    """
    Read-only C-ordered float64 array; shares memory with one that already is that.

    C order everywhere: a loaded state (``.npz`` arrays are C-ordered) then
    computes with the same memory layouts, hence the same rounding, as the
    learner that saved it.
    """
    if (isinstance(arr, np.ndarray) and arr.dtype == np.float64 and not arr.flags.writeable
            and arr.flags.c_contiguous):
        return arr
    out: FloatArray = np.array(arr, dtype=np.float64, copy=True, order="C")
    out.flags.writeable = False
    return out


def _check_group_id(group: Any) -> GroupId:
    if isinstance(group, bool) or not isinstance(group, (str, numbers.Integral)):
        raise ValueError(
            f"group must be a str or an int; got {group!r} of type {type(group).__name__}")
    if isinstance(group, str):
        return group                    # '' is a valid id: the default group
    return int(group)


def _real(name: str, value: Any, *, positive: bool) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number; got {name}={value!r}") from None
    if not np.isfinite(out) or out < 0 or (positive and out == 0):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"{name} must be a finite number {bound}; got {name}={value!r}")
    return out


def _int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {name}={value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class CrossDomainTaskRecord:
    """
    What the cross-domain learner stores about one task (arrays read-only).

    Attributes
    ----------
    task_id : str or int
    group : str or int
        The task's group ``g``.
    index : int
        Arrival position (0-based) among distinct tasks of all groups.
    alpha : ndarray of shape (d_g,)
        Latest single-task optimum.
    hessian : ndarray of shape (d_g, d_g)
        Latest per-demonstration Hessian after projection to PSD (not rescaled;
        this is what the encoder uses).
    hessian_scale : float
        ``1 / (alpha^T H alpha)`` (or 1 when that is ~0 or rescaling is off):
        the contribution in ``A_g``, ``b_g`` uses ``hessian_scale * hessian``.
    s : ndarray of shape (k,)
        Current code (the one in ``A_g``, ``b_g`` or its re-optimised value).
    s_basis : ndarray of shape (k,)
        The code whose contribution is in ``A_g`` and ``b_g``.
    n_observations : int
        How many times :meth:`CrossDomainELIRL.observe` was called for it.
    metadata : mapping of str -> ndarray or str or int or float or bool

    """

    task_id: TaskId
    group: GroupId
    index: int
    alpha: FloatArray
    hessian: FloatArray
    hessian_scale: float
    s: FloatArray
    s_basis: FloatArray
    n_observations: int
    metadata: Mapping[str, MetaValue]

    @property
    def scaled_hessian(self) -> FloatArray:
        """``hessian_scale * hessian``, ndarray of shape (d_g, d_g): what is in ``A_g``."""
        return _scaled(self.hessian, self.hessian_scale)


def _scaled(hessian: FloatArray, scale: float) -> FloatArray:
    if scale == 1.0:
        return hessian
    out: FloatArray = hessian * scale
    return out


@dataclasses.dataclass(frozen=True)
class GroupState:
    """
    One group's learned state (arrays read-only).

    Attributes
    ----------
    group : str or int
    dim : int
        The group's feature dimension ``d_g`` (fixed by its first task).
    psi : ndarray of shape (d_g, d)
        Current projection ``Psi_g``.
    psi0 : ndarray of shape (d_g, d)
        Initial projection (random draw, or the fixed one).
    A : ndarray of shape (d_g k, d_g k)
        Sum over the group's tasks of ``(s s^T) kron H~``.
    b : ndarray of shape (d_g k,)
        Sum over the group's tasks of ``vec(H~ alpha s^T)``.
    task_ids : tuple
        The group's tasks in arrival order (``T_g = len(task_ids)``).
    fixed : bool
        ``Psi_g`` is fixed (:meth:`CrossDomainELIRL.fix_projection`), not learned.
    names : tuple of str
        What each of the ``d_g`` features means (empty: the group is unnamed).

    """

    group: GroupId
    dim: int
    psi: FloatArray
    psi0: FloatArray
    A: FloatArray
    b: FloatArray
    task_ids: Tuple[TaskId, ...]
    fixed: bool
    names: Tuple[str, ...] = ()

    @property
    def n_tasks(self) -> int:
        """``T_g`` (int)."""
        return len(self.task_ids)


class RoundStats(NamedTuple):
    """What the last update round did: L sweeps, convergence, Psi kept, columns re-drawn."""

    sweeps: int
    converged: bool
    relative_change: float
    psi_kept: bool
    redrawn_columns: Tuple[int, ...] = ()


class _Without(NamedTuple):
    """Exact state without ``task_id`` (its group's state and L), where its last observe began."""

    task_id: TaskId
    group: GroupState
    L: FloatArray
    rng_state: Mapping[str, Any]


def _contribution(s: FloatArray, hessian: FloatArray,
                  alpha: FloatArray) -> Tuple[FloatArray, FloatArray]:
    """``(s s^T) kron H`` and ``vec(H alpha s^T) = s kron (H alpha)`` (column-major vec)."""
    dA = np.asarray(np.kron(np.outer(s, s), hessian), dtype=np.float64)
    db = np.asarray(np.kron(s, hessian @ alpha), dtype=np.float64)
    return dA, db


def ridge_psi(A: FloatArray, b: FloatArray, L: FloatArray, n_tasks: int,
              psi_ridge: float, prior: Optional[FloatArray] = None) -> FloatArray:
    """
    Closed-form ridge update of ``vec(Psi_g)`` (codes and ``L`` fixed).

    Solves ``(K A K^T / T_g + psi_ridge I) vec(Psi) = K b / T_g + psi_ridge vec(P)``
    with ``K = L kron I_{d_g}`` by Cholesky: the minimiser over ``Psi`` of
    ``1/T_g sum_t (alpha_t - Psi L s_t)^T H_t (alpha_t - Psi L s_t)
    + psi_ridge ||Psi - P||_F^2`` given ``A = sum (s s^T) kron H`` and
    ``b = sum vec(H alpha s^T)``; ``P = 0`` (C.1) unless ``prior`` is given.

    Parameters
    ----------
    A : ndarray of shape (d_g k, d_g k)
        The group's accumulator ``sum (s s^T) kron H``.
    b : ndarray of shape (d_g k,)
        The group's accumulator ``sum vec(H alpha s^T)``.
    L : ndarray of shape (d, k)
        Current shared basis.
    n_tasks : int >= 1
        ``T_g``.
    psi_ridge : float > 0
        mu_2.
    prior : ndarray of shape (d_g, d), optional
        Centre ``P`` of the ridge (default 0).

    Returns
    -------
    psi : ndarray of shape (d_g, d)

    """
    d, k = L.shape
    dg = b.shape[0] // k
    A4 = A.reshape(k, dg, k, dg)                    # A4[j, a, i, b']
    # K A K^T [(p, a), (q, b')] = sum_{j, i} L[p, j] A4[j, a, i, b'] L[q, i]
    K4 = np.einsum("pj,jaib,qi->paqb", L, A4, L, optimize=True)
    M: FloatArray = K4.reshape(d * dg, d * dg) / n_tasks
    M = 0.5 * (M + M.T)
    M[np.diag_indices_from(M)] += psi_ridge
    B = b.reshape(k, dg).T                          # vec(B) = b, B of shape (d_g, k)
    rhs = (B @ L.T).reshape(-1, order="F") / n_tasks   # vec(B L^T) = K b
    if prior is not None:
        rhs = rhs + psi_ridge * prior.reshape(-1, order="F")
    factor = scipy.linalg.cho_factor(M, lower=False, overwrite_a=True, check_finite=False)
    vec_psi = scipy.linalg.cho_solve(factor, rhs, check_finite=False)
    psi: FloatArray = np.ascontiguousarray(
        np.asarray(vec_psi, dtype=np.float64).reshape((dg, d), order="F"))
    return psi


def ridge_psi_reduced(A: FloatArray, b: FloatArray, L: FloatArray, n_tasks: int,
                      psi_ridge: float, prior: FloatArray) -> FloatArray:
    """
    Solve the ridge update of :func:`ridge_psi` in ``d_g k`` unknowns instead of ``d_g d``.

    Minimises ``1/T_g sum_t (alpha_t - Psi L s_t)^T H_t (alpha_t - Psi L s_t)
    + rho ||Psi - P||_F^2`` (``rho = psi_ridge``).  Its stationarity condition
    ``rho (Psi - P) = (B - mat(A vec(Psi L))) L^T / T_g`` gives, for
    ``Q = Psi L`` of shape (d_g, k) and ``G = L^T L``::

        (rho T_g I + (G kron I_{d_g}) A) vec(Q) = rho T_g vec(P L) + (G kron I_{d_g}) b
        Psi = P + (B - mat(A vec(Q))) L^T / (rho T_g)

    (``vec`` column-major, ``vec(B) = b``, ``mat`` its inverse), so one
    (d_g k, d_g k) solve replaces the (d_g d, d_g d) Cholesky of
    :func:`ridge_psi`: the one to use when ``d`` (e.g. a shared vocabulary) is
    larger than ``k``.  ``(G kron I) A`` is a product of two PSD matrices, so
    the system matrix has eigenvalues ``>= rho T_g > 0``.

    Parameters
    ----------
    A : ndarray of shape (d_g k, d_g k)
        The group's ``sum (s s^T) kron H``.
    b : ndarray of shape (d_g k,)
        The group's ``sum vec(H alpha s^T)``.
    L : ndarray of shape (d, k)
        Current shared basis.
    n_tasks : int >= 1
        ``T_g``.
    psi_ridge : float > 0
        ``rho`` (mu_2).
    prior : ndarray of shape (d_g, d)
        Centre ``P`` of the ridge.

    Returns
    -------
    psi : ndarray of shape (d_g, d)

    """
    d, k = L.shape
    dg = b.shape[0] // k
    G = L.T @ L                                     # (k, k)
    A4 = A.reshape(k, dg, k, dg)
    GA = np.einsum("ji,iakb->jakb", G, A4, optimize=True).reshape(k * dg, k * dg)
    rho_t = psi_ridge * n_tasks
    system = GA.copy()
    system[np.diag_indices_from(system)] += rho_t
    PL = prior @ L                                  # (d_g, k)
    Gb = (b.reshape(k, dg).T @ G).reshape(-1, order="F")      # (G kron I) b = vec(B G)
    rhs = rho_t * PL.reshape(-1, order="F") + Gb
    q = scipy.linalg.solve(system, rhs, check_finite=False)
    Aq = (A @ q).reshape(k, dg).T                   # mat(A vec(Q)), (d_g, k)
    B = b.reshape(k, dg).T
    psi: FloatArray = np.ascontiguousarray(
        np.asarray(prior + ((B - Aq) @ L.T) / rho_t, dtype=np.float64))
    return psi


def check_feature_names(names: Any) -> Tuple[str, ...]:
    """
    Return ``names`` as a tuple of distinct non-empty strings (None or empty: ``()``).

    Raises
    ------
    ValueError
        On a name that is not a non-empty str, or on a duplicate name.

    """
    if names is None:
        return ()
    if isinstance(names, str):
        raise ValueError(f"feature_names must be a sequence of str, not one str; got {names!r}")
    out = tuple(names)
    for i, n in enumerate(out):
        if not isinstance(n, str) or not n:
            raise ValueError(f"feature_names[{i}] must be a non-empty str; got {n!r}")
    if len(set(out)) != len(out):
        dups = sorted(n for n in set(out) if out.count(n) > 1)
        raise ValueError(f"feature_names must be distinct; duplicated: {dups[:10]}")
    return out


def correspondence_map(names: Any, vocabulary: Any, latent_dim: int) -> FloatArray:
    """
    Return the map a group's feature names induce into the shared space, ``P_g``.

    ``P_g[i, j] = 1`` if ``names[i] == vocabulary[j]``, else 0: feature ``i`` of
    the group is latent coordinate ``vocabulary.index(names[i])``; coordinates
    ``j >= len(vocabulary)`` are no name's (their columns are 0).

    Parameters
    ----------
    names : sequence of str, length d_g
        Distinct names of the group's features.
    vocabulary : sequence of str, length V <= latent_dim
        Distinct names of the shared space's first V coordinates.
    latent_dim : int
        ``d``, rows of ``L``.

    Returns
    -------
    P : ndarray of shape (d_g, latent_dim), read-only

    Raises
    ------
    ValueError
        On no names, duplicate names (in either), a vocabulary longer than
        ``latent_dim``, or a name the vocabulary does not hold.

    """
    n = check_feature_names(names)
    if not n:
        raise ValueError("feature_names is empty: an unnamed group has no correspondence map")
    vocab = check_feature_names(vocabulary)
    if len(vocab) > latent_dim:
        raise ValueError(f"vocabulary has {len(vocab)} names, more than latent_dim="
                         f"{latent_dim} (one latent coordinate per name)")
    where = {v: j for j, v in enumerate(vocab)}
    unknown = [x for x in n if x not in where]
    if unknown:
        raise ValueError(f"{len(unknown)} feature name(s) not in the vocabulary "
                         f"({len(vocab)} names): {unknown[:10]}")
    P: FloatArray = np.zeros((len(n), latent_dim))
    P[np.arange(len(n)), [where[x] for x in n]] = 1.0
    return _ro(P)


def project_group(psi: FloatArray, A: FloatArray, b: FloatArray,
                  k: int) -> Tuple[FloatArray, FloatArray]:
    """
    Project a group's accumulators onto ``vec(L)``.

    Parameters
    ----------
    psi : ndarray of shape (d_g, d)
        The group's projection.
    A : ndarray of shape (d_g k, d_g k)
        The group's ``sum (s s^T) kron H~``.
    b : ndarray of shape (d_g k,)
        The group's ``sum vec(H~ alpha s^T)``.
    k : int
        Columns of ``L``.

    Returns
    -------
    PAP : ndarray of shape (d k, d k)
        ``(I_k kron Psi^T) A (I_k kron Psi)``.
    Pb : ndarray of shape (d k,)
        ``(I_k kron Psi^T) b = vec(Psi^T B)`` with ``vec(B) = b``.

    """
    dg, d = psi.shape
    A4 = A.reshape(k, dg, k, dg)
    # [(j, p), (i, q)] = sum_{a, b'} Psi[a, p] A4[j, a, i, b'] Psi[b', q]
    PAP = np.asarray(np.einsum("ap,jaib,bq->jpiq", psi, A4, psi, optimize=True),
                     dtype=np.float64).reshape(k * d, k * d)
    Pb = np.asarray((psi.T @ b.reshape(k, dg).T).reshape(-1, order="F"), dtype=np.float64)
    return PAP, Pb


def _assemble(projected: List[Tuple[FloatArray, FloatArray, int]], d: int, k: int,
              basis_ridge: float) -> Tuple[FloatArray, FloatArray]:
    M: FloatArray = np.zeros((k * d, k * d))
    r: FloatArray = np.zeros(k * d)
    G = len(projected)
    for PAP, Pb, T_g in projected:
        M += PAP / (G * T_g)
        r += Pb / (G * T_g)
    M = 0.5 * (M + M.T)
    M[np.diag_indices_from(M)] += basis_ridge
    return M, r


def basis_system(groups: List[Tuple[FloatArray, FloatArray, FloatArray, int]], d: int, k: int,
                 basis_ridge: float) -> Tuple[FloatArray, FloatArray]:
    """
    Build the quadratic of C.1 in ``vec(L)``: ``M`` (dk, dk) and ``r`` (dk,).

    ``M = 1/G sum_g 1/T_g (I kron Psi_g^T) A_g (I kron Psi_g) + basis_ridge I``,
    ``r = 1/G sum_g 1/T_g (I kron Psi_g^T) b_g``, so that
    ``J(L) = vec(L)^T M vec(L) - 2 r^T vec(L) + const``.

    Parameters
    ----------
    groups : list of (psi, A, b, T_g)
        ``psi`` of shape (d_g, d), ``A`` (d_g k, d_g k), ``b`` (d_g k,), ``T_g >= 1``.
    d, k : int
        Shape of ``L``.
    basis_ridge : float > 0
        mu_3.

    """
    projected = [project_group(psi, A, b, k) + (T_g,) for psi, A, b, T_g in groups]
    return _assemble(projected, d, k, basis_ridge)


def basis_column_sweeps(M: FloatArray, r: FloatArray, L: FloatArray, *, tol: float,
                        max_sweeps: int) -> Tuple[FloatArray, int, bool, float]:
    """
    Block-coordinate (block Gauss-Seidel) minimisation of ``vec(L)^T M vec(L) - 2 r^T vec(L)``.

    Each block step sets column ``j`` to ``M_jj^{-1} (r_j - sum_{i != j} M_ji l_i)``, the
    exact minimiser over that column with the others fixed.

    Parameters
    ----------
    M : ndarray of shape (dk, dk)
        SPD.
    r : ndarray of shape (dk,)
        Linear term.
    L : ndarray of shape (d, k)
        Starting point (not modified).
    tol : float >= 0
        Stop after a sweep with ``||L_new - L_old||_F <= tol * ||L_old||_F``.
    max_sweeps : int >= 1
        Sweep cap.

    Returns
    -------
    L : ndarray of shape (d, k)
    sweeps : int
    converged : bool
    relative_change : float
        Of the last sweep.

    """
    d, k = L.shape
    M4 = M.reshape(k, d, k, d)
    R = r.reshape(k, d)                              # R[j] = r_j
    X: FloatArray = np.array(L.T, dtype=np.float64, copy=True)   # X[j] = column j
    factors = [scipy.linalg.cho_factor(M4[j, :, j, :], lower=False, check_finite=False)
               for j in range(k)]
    off = M4.copy()                                  # M4 without its diagonal blocks
    for j in range(k):
        off[j, :, j, :] = 0.0
    rel = np.inf
    for sweep in range(1, max_sweeps + 1):
        X_old = X.copy()
        for j in range(k):
            rhs = R[j] - np.tensordot(off[j], X, axes=([1, 2], [0, 1]))
            X[j] = scipy.linalg.cho_solve(factors[j], rhs, check_finite=False)
        step = float(np.linalg.norm(X - X_old))
        base = float(np.linalg.norm(X_old))
        rel = step / base if base > 0 else (0.0 if step == 0 else np.inf)
        if rel <= tol:
            out: FloatArray = np.ascontiguousarray(X.T)
            return out, sweep, True, rel
    out = np.ascontiguousarray(X.T)
    return out, max_sweeps, False, float(rel)


class CrossDomainELIRL(LifelongBase[CrossDomainTaskRecord]):
    """
    ELIRL across groups of tasks with different feature spaces (spec 5, Eq. C.1).

    Parameters
    ----------
    k : int >= 1
        Number of latent components (columns of ``L``).
    latent_dim : int >= 1
        ``d``, rows of ``L``: the shared latent feature dimension.
    mu : float >= 0
        mu_1: L1 weight of the encoder, at the scale of the Hessian the encoder
        sees (the per-demonstration one, before rescaling).  ``mu = 0`` gives
        least-squares codes, which are ill-posed while ``Psi_g L`` is rank
        deficient (a group with fewer than ``k`` tasks has a low-rank ridge
        ``Psi_g``): use ``mu > 0``.
    psi_ridge : float > 0
        mu_2: ridge weight on every ``Psi_g``.
    basis_ridge : float > 0
        mu_3: ridge weight on ``L``.
    seed : int >= 0
        Seed of the generator for ``L0``, every new group's ``Psi_g`` and
        column re-draws.
    init_with_first_k : bool
        Give the first ``k`` distinct tasks the one-hot codes ``e_t``.
    rescale_hessian : bool
        Rescale ``H <- H / (alpha^T H alpha)`` after encoding (the original).
    basis_tol : float >= 0
        Relative tolerance of the block-coordinate update of ``L``.
    basis_max_sweeps : int >= 1
        Sweep cap of that update.
    psi_prior : {"zero", "initial", "correspondence"}
        Centre of the ridge on ``Psi_g``: ``"zero"`` is C.1 (the original);
        ``"initial"`` (ours, beyond the spec) penalises
        ``psi_ridge ||Psi_g - Psi0_g||_F^2`` instead; ``"correspondence"``
        (ours) centres a named group's ridge on the map its feature names
        induce (module docstring) and an unnamed group's on ``Psi0_g`` as
        ``"initial"`` does.  With the zero centre the
        ridge solution's row space lies in the span of the group's ``L s_t``,
        so its rank is at most the number of distinct code directions the
        group has produced, and codes encoded against a rank-r ``Psi_g L``
        tend to stay in that span: a group can stay at rank 1.  The random
        initial ``Psi0_g`` keeps the other directions alive.
    vocabulary : sequence of str, optional
        ``"correspondence"`` only (required there): the V <= ``latent_dim``
        distinct names of the shared space's first V latent coordinates.
    young_tasks : int >= 0
        ``"correspondence"`` only: a named group is young while it has at most
        this many tasks (0, the default: never; in the cross-domain experiment's
        development runs the alternations made the reward after one task per
        group worse, see ``results/crossdomain/report.md``).
    young_alternations : int >= 0
        ``"correspondence"`` only: re-encode-and-round alternations after each
        update of a young named group.

    Raises
    ------
    ValueError
        On a hyper-parameter of the wrong type or out of range.

    """

    FORMAT_NAME = FORMAT_NAME
    SUPPORTED_VERSIONS = (FORMAT_VERSION, FORMAT_VERSION_NAMES)
    STATE_ERROR = CrossDomainStateError
    one_feature_space = False

    def __init__(self, k: int = 6, latent_dim: int = 6, *, mu: float = 10.0,
                 psi_ridge: float = 10.0, basis_ridge: float = 1e-3, seed: int = 0,
                 init_with_first_k: bool = True, rescale_hessian: bool = True,
                 basis_tol: float = 1e-3, basis_max_sweeps: int = 100,
                 psi_prior: str = "zero", vocabulary: Optional[Any] = None,
                 young_tasks: int = 0, young_alternations: int = 3) -> None:
        super().__init__()
        self.k = _int("k", k, 1)
        self.latent_dim = _int("latent_dim", latent_dim, 1)
        self.mu = _real("mu", mu, positive=False)
        self.psi_ridge = _real("psi_ridge", psi_ridge, positive=True)
        self.basis_ridge = _real("basis_ridge", basis_ridge, positive=True)
        self.seed = _int("seed", seed, 0)
        for name, flag in (("init_with_first_k", init_with_first_k),
                           ("rescale_hessian", rescale_hessian)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool; got {name}={flag!r}")
        self.init_with_first_k = bool(init_with_first_k)
        self.rescale_hessian = bool(rescale_hessian)
        self.basis_tol = _real("basis_tol", basis_tol, positive=False)
        self.basis_max_sweeps = _int("basis_max_sweeps", basis_max_sweeps, 1)
        if psi_prior not in PSI_PRIORS:
            raise ValueError("psi_prior must be one of 'zero', 'initial', 'correspondence'; "
                             f"got psi_prior={psi_prior!r}")
        self.psi_prior = str(psi_prior)
        vocab = check_feature_names(vocabulary)
        if self.psi_prior == "correspondence":
            if not vocab:
                raise ValueError("psi_prior='correspondence' needs a vocabulary (the names "
                                 "of the shared space's coordinates); got none")
            if len(vocab) > self.latent_dim:
                raise ValueError(f"vocabulary has {len(vocab)} names, more than latent_dim="
                                 f"{self.latent_dim} (one latent coordinate per name)")
        elif vocab:
            raise ValueError(f"a vocabulary is used only with psi_prior='correspondence'; "
                             f"got psi_prior={self.psi_prior!r} and {len(vocab)} names")
        self.vocabulary: Tuple[str, ...] = vocab
        self.young_tasks = _int("young_tasks", young_tasks, 0)
        self.young_alternations = _int("young_alternations", young_alternations, 0)
        self._rng = np.random.default_rng(self.seed)
        self._L0: FloatArray = _ro(self._rng.standard_normal((self.latent_dim, self.k)))
        self._L: FloatArray = self._L0
        self._groups: Dict[GroupId, GroupState] = {}
        self._without: Optional[_Without] = None
        self._last_round: Optional[RoundStats] = None
        self._psi_kept = 0
        self._unconverged_rounds = 0
        # Derived, not saved: project_group of the GroupState object held (identity).
        self._cache: Dict[GroupId, Tuple[GroupState, FloatArray, FloatArray]] = {}

    def __repr__(self) -> str:
        return (f"CrossDomainELIRL(k={self.k}, latent_dim={self.latent_dim}, mu={self.mu!r}, "
                f"psi_ridge={self.psi_ridge!r}, basis_ridge={self.basis_ridge!r}, "
                f"seed={self.seed}; groups={len(self._groups)}, n_tasks={self.n_tasks})")

    # ------------------------------------------------------------------ state
    @property
    def d(self) -> int:
        """Latent dimension ``d`` (rows of ``L``)."""
        return self.latent_dim

    @property
    def L(self) -> FloatArray:
        """Shared basis, ndarray of shape (d, k), read-only."""
        return self._L

    @property
    def L0(self) -> FloatArray:
        """Initial random draw of ``L``, ndarray of shape (d, k), read-only."""
        return self._L0

    @property
    def groups(self) -> Tuple[GroupId, ...]:
        """Ids of the groups seen, in order of their first task."""
        return tuple(self._groups)

    @property
    def last_round(self) -> Optional[RoundStats]:
        """Statistics of the last update round (None before the first)."""
        return self._last_round

    @property
    def psi_kept(self) -> int:
        """How many ridge updates were refused because they gave a zero ``Psi_g``."""
        return self._psi_kept

    @property
    def unconverged_rounds(self) -> int:
        """How many L updates stopped at ``basis_max_sweeps`` before ``basis_tol``."""
        return self._unconverged_rounds

    def group(self, group: GroupId) -> GroupState:
        """Return the :class:`GroupState` of ``group`` (KeyError naming the known ones)."""
        try:
            return self._groups[group]
        except (KeyError, TypeError):
            raise KeyError(f"unknown group {group!r}; known groups: "
                           f"{list(self._groups)[:20]}") from None

    def feature_names(self, group: GroupId) -> Tuple[str, ...]:
        """Names of a known group's features (empty: unnamed; KeyError if unknown)."""
        return self.group(group).names

    def _anchored(self, g: GroupState) -> bool:
        """``Psi_g``'s ridge is centred on the correspondence map (named, learned group)."""
        return self.psi_prior == "correspondence" and bool(g.names) and not g.fixed

    def group_dim(self, group: GroupId) -> int:
        """Feature dimension ``d_g`` of a known group (KeyError if unknown)."""
        return self.group(group).dim

    def projection(self, group: GroupId) -> FloatArray:
        """``Psi_g``, ndarray of shape (d_g, d), read-only (KeyError if unknown)."""
        return self.group(group).psi

    def group_of(self, task_id: TaskId) -> GroupId:
        """Return the group of a known task (KeyError if unknown)."""
        return self.task(task_id).group

    def theta(self, task_id: TaskId) -> FloatArray:
        """``theta_t = Psi_g L s_t``, ndarray of shape (d_g,): the group's feature space."""
        rec = self.task(task_id)
        out: FloatArray = self._groups[rec.group].psi @ (self._L @ rec.s)
        return out

    def objective(self) -> float:
        """
        Value of C.1 at the stored codes (``s_basis``), ``Psi_g`` and ``L``.

        With ``psi_prior="initial"`` or ``"correspondence"`` the ridge term is
        ``||Psi_g - Psi0_g||_F^2`` (``Psi0_g`` of a named group is its map ``P_g``).

        Computed directly from the task records, not from ``A_g``, ``b_g``.
        """
        total = 0.0
        active = [g for g in self._groups.values() if g.n_tasks]
        for g in active:
            part = 0.0
            for tid in g.task_ids:
                rec = self._records[tid]
                res = rec.alpha - g.psi @ (self._L @ rec.s_basis)
                part += float(res @ rec.scaled_hessian @ res) + self.mu * float(
                    np.abs(rec.s_basis).sum())
            centre = g.psi - g.psi0 if self.psi_prior != "zero" else g.psi
            total += part / g.n_tasks + self.psi_ridge * float(np.sum(centre ** 2))
        if active:
            total /= len(active)
        return total + self.basis_ridge * float(np.sum(self._L ** 2))

    # ------------------------------------------------------------- validation
    def _check_pair(self, alpha: Any, hessian: Any) -> Tuple[FloatArray, FloatArray]:
        a = np.asarray(alpha, dtype=np.float64)
        h = np.asarray(hessian, dtype=np.float64)
        if a.ndim != 1 or a.shape[0] < 1:
            raise ValueError(f"alpha must have shape (d_g,) with d_g >= 1; got shape {a.shape}")
        if h.ndim != 2 or h.shape != (a.shape[0], a.shape[0]):
            raise ValueError(
                f"hessian must have shape ({a.shape[0]}, {a.shape[0]}) to match alpha; "
                f"got {h.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"alpha must be finite; got {a}")
        if not np.all(np.isfinite(h)):
            raise ValueError("hessian must be finite; got NaN or inf entries")
        return np.array(a, copy=True), _project_psd(h)

    def _check_projection(self, psi: Any, dim: int) -> FloatArray:
        p = np.asarray(psi, dtype=np.float64)
        if p.shape != (dim, self.latent_dim):
            raise ValueError(f"projection must have shape ({dim}, {self.latent_dim}) "
                             f"(d_g, latent_dim); got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("projection must be finite; got NaN or inf entries")
        sv = np.linalg.svd(p, compute_uv=False)
        if sv[0] == 0.0 or sv[-1] < SINGULAR_RTOL * sv[0]:
            raise ValueError(
                f"projection of shape {p.shape} is singular (rank < {min(p.shape)}: "
                f"singular values {sv.min():.3g} .. {sv.max():.3g}); expected full rank")
        return _ro(p)

    # --------------------------------------------------------------- updates
    def fix_projection(self, group: GroupId, psi: Any) -> None:
        """
        Fix ``Psi_g`` of a group that has no task yet (it is then never learned).

        Parameters
        ----------
        group : str or int
            A group not seen yet; its dimension becomes ``psi.shape[0]``.
        psi : ndarray of shape (d_g, d)
            Full rank.

        Raises
        ------
        ValueError
            If the group already exists, or ``psi`` has the wrong shape, is
            not finite, or is singular.  Nothing changes then.

        """
        gid = _check_group_id(group)
        if gid in self._groups:
            raise ValueError(f"group {gid!r} already exists; a projection can only be "
                             "fixed before the group's first task")
        p = np.asarray(psi, dtype=np.float64)
        if p.ndim != 2:
            raise ValueError(f"projection must be a (d_g, {self.latent_dim}) matrix; "
                             f"got shape {p.shape}")
        p_ro = self._check_projection(p, p.shape[0])
        dim = p_ro.shape[0]
        self._groups[gid] = GroupState(
            gid, dim, p_ro, p_ro, _ro(np.zeros((dim * self.k, dim * self.k))),
            _ro(np.zeros(dim * self.k)), (), True)

    def encode(self, group: GroupId, alpha: Any, hessian: Any) -> FloatArray:
        """
        Code of ``(alpha, hessian)`` against ``Psi_g L``; no state change.

        Parameters
        ----------
        group : str or int
            A known group.
        alpha : ndarray of shape (d_g,)
            Single-task optimum.
        hessian : ndarray of shape (d_g, d_g)
            Per-demonstration Hessian at ``alpha`` (projected to PSD here).

        Returns
        -------
        s : ndarray of shape (k,)

        Raises
        ------
        KeyError
            If the group is unknown.
        ValueError
            On a dimension other than the group's, or bad input.

        """
        g = self.group(group)
        shape = np.shape(alpha)
        if len(shape) == 1 and shape[0] != g.dim:
            raise ValueError(f"group {group!r} has feature dimension {g.dim}; "
                             f"got alpha of dimension {shape[0]}")
        a, h = self._check_pair(alpha, hessian)
        return _encode(a, h, g.psi @ self._L, self.mu, check_psd=False)

    def _hessian_scale(self, alpha: FloatArray, hessian: FloatArray) -> float:
        if not self.rescale_hessian:
            return 1.0
        quad = float(alpha @ hessian @ alpha)
        floor = RESCALE_FLOOR * float(alpha @ alpha) * float(np.trace(hessian))
        if not quad > floor or not quad > 0.0:
            return 1.0
        return 1.0 / quad

    def _projected(self, g: GroupState) -> Tuple[FloatArray, FloatArray]:
        """:func:`project_group` of ``g``, cached per group (a pure function of ``g``)."""
        hit = self._cache.get(g.group)
        if hit is not None and hit[0] is g:
            return hit[1], hit[2]
        PAP, Pb = project_group(g.psi, g.A, g.b, self.k)
        self._cache[g.group] = (g, PAP, Pb)
        return PAP, Pb

    def _round(self, groups: Dict[GroupId, GroupState], gid: GroupId, L: FloatArray,
               rng: np.random.Generator) -> Tuple[GroupState, FloatArray, RoundStats]:
        """One update round: ridge ``Psi_g`` (if learned), then L's columns, then step 6."""
        g = groups[gid]
        kept = False
        if g.n_tasks == 0:
            g = dataclasses.replace(g, psi=g.psi0)
        elif self._anchored(g):
            psi = ridge_psi_reduced(g.A, g.b, L, g.n_tasks, self.psi_ridge, g.psi0)
            if float(np.sum(psi ** 2)) < ZERO_PSI_TOL:
                kept = True                         # pragma: no cover - P_g != 0
            else:
                g = dataclasses.replace(g, psi=_ro(psi))
        elif not g.fixed:
            psi = ridge_psi(g.A, g.b, L, g.n_tasks, self.psi_ridge,
                            g.psi0 if self.psi_prior != "zero" else None)
            if float(np.sum(psi ** 2)) < ZERO_PSI_TOL:
                kept = True
            else:
                g = dataclasses.replace(g, psi=_ro(psi))
        d, k = self.latent_dim, self.k
        projected = []
        for key in groups:
            h = g if key == gid else groups[key]
            if h.n_tasks:
                projected.append(self._projected(h) + (h.n_tasks,))
        if not projected:
            return g, self._L0, RoundStats(0, True, 0.0, kept)
        M, r = _assemble(projected, d, k, self.basis_ridge)
        L_new, sweeps, converged, rel = basis_column_sweeps(
            M, r, L, tol=self.basis_tol, max_sweeps=self.basis_max_sweeps)
        L_new = np.array(L_new, copy=True)
        redrawn = []
        for j in range(k):
            if L_new[:, j] @ L_new[:, j] < ZERO_COLUMN_TOL:
                L_new[:, j] = rng.standard_normal(d)
                redrawn.append(j)
        return g, _ro(L_new), RoundStats(sweeps, converged, rel, kept, tuple(redrawn))

    def observe(self, task_id: TaskId, alpha: Any, hessian: Any,
                metadata: Optional[Mapping[str, Any]] = None, *,
                group: Optional[GroupId] = None,
                feature_names: Optional[Any] = None) -> FloatArray:
        """
        Add a task, or revisit one, and run one update round (spec 5; revisits spec 2).

        Parameters
        ----------
        task_id : str or int
            Task identifier (a new one adds the task).
        alpha : ndarray of shape (d_g,)
            Single-task optimum on ALL the task's demonstrations so far.
        hessian : ndarray of shape (d_g, d_g)
            Per-demonstration Hessian at ``alpha`` (symmetrised, projected to PSD).
        metadata : dict or None
            Replaces the stored dict; None keeps it (empty for a new task).
        group : str or int, keyword-only
            The task's group: required for a new task, optional (must match)
            for a known one.  A new group gets ``d_g = len(alpha)`` and a
            random ``Psi_g`` (or, named under ``psi_prior="correspondence"``,
            its correspondence map).
        feature_names : sequence of str, keyword-only, optional
            What each of the ``d_g`` features means.  A new group's first task
            names the group (None or empty: unnamed); a later task may omit
            them or repeat the group's names exactly.

        Returns
        -------
        s : ndarray of shape (k,)
            The task's code, now in ``A_g`` and ``b_g``.

        Raises
        ------
        ValueError
            On a bad id, a missing or changed group, a dimension other than the
            group's ``d_g``, non-finite input, bad metadata, or feature names
            that are not ``d_g`` distinct strings, differ from the group's, or
            (correspondence prior) are not all in the vocabulary.  Nothing changes.

        """
        tid = check_task_id(task_id)
        old = self._records.get(tid)
        if group is None:
            if old is None:
                raise ValueError(f"task {tid!r} is new: observe needs its group=")
            gid = old.group
        else:
            gid = _check_group_id(group)
            if old is not None and old.group != gid:
                raise ValueError(f"task {tid!r} belongs to group {old.group!r}; got "
                                 f"group={gid!r} (a task cannot change group)")
        known = self._groups.get(gid)
        shape = np.shape(alpha)
        if known is not None and len(shape) == 1 and shape[0] != known.dim:
            raise ValueError(
                f"group {gid!r} has feature dimension d_g={known.dim} (fixed by its first "
                f"task); got alpha of dimension {shape[0]} for task {tid!r}")
        a, h = self._check_pair(alpha, hessian)
        meta = check_metadata(metadata)
        names = check_feature_names(feature_names)
        if names and len(names) != a.shape[0]:
            raise ValueError(f"task {tid!r} has {a.shape[0]} features but {len(names)} "
                             "feature_names (one name per feature)")
        if names and known is not None and names != known.names:
            why = ("the group is unnamed: its first task fixed that" if not known.names else
                   "first difference at feature " + str(next(
                       i for i, (x, y) in enumerate(zip(names, known.names)) if x != y)))
            raise ValueError(f"feature_names of task {tid!r} differ from those of its group "
                             f"{gid!r} ({why})")
        k = self.k
        rng = copy_rng(self._rng)
        groups = dict(self._groups)
        # ---- the state without this task
        if known is None:
            dim = a.shape[0]
            if names and self.psi_prior == "correspondence":
                psi0 = correspondence_map(names, self.vocabulary, self.latent_dim)
            else:
                psi0 = _ro(rng.standard_normal((dim, self.latent_dim))
                           / np.sqrt(self.latent_dim))
            groups[gid] = GroupState(gid, dim, psi0, psi0, _ro(np.zeros((dim * k, dim * k))),
                                     _ro(np.zeros(dim * k)), (), False, names)
            L = self._L
        elif old is None:
            L = self._L
        elif self._without is not None and self._without.task_id == tid:
            groups[gid] = self._without.group
            L = self._without.L
            rng.bit_generator.state = self._without.rng_state
        else:
            g = groups[gid]
            H_o = old.scaled_hessian
            A_w = _ro(g.A - np.kron(np.outer(old.s_basis, old.s_basis), H_o))
            b_w = _ro(g.b - np.kron(old.s_basis, H_o @ old.alpha))
            ids = tuple(t for t in g.task_ids if t != tid)
            groups[gid] = dataclasses.replace(g, A=A_w, b=b_w, task_ids=ids)
            groups[gid], L, _ = self._round(groups, gid, self._L, rng)
        g = groups[gid]
        without = _Without(tid, g, L, rng.bit_generator.state)
        # ---- encode against Psi_g L (or one-hot initialisation), then rescale H
        index = old.index if old is not None else len(self._order)
        one_hot = self._one_hot_index(tid)   # as in ELIRL (LifelongBase)
        if one_hot is not None:
            s: FloatArray = np.zeros(k)
            s[one_hot] = 1.0
        else:
            s = _encode(a, h, g.psi @ L, self.mu, check_psd=False)
        scale = self._hessian_scale(a, h)
        dA, db = _contribution(s, _scaled(h, scale), a)
        ids = g.task_ids if tid in g.task_ids else g.task_ids + (tid,)
        groups[gid] = dataclasses.replace(g, A=_ro(g.A + dA), b=_ro(g.b + db), task_ids=ids)
        # ---- one round: Psi_g ridge, L columns, zero columns
        groups[gid], L_new, stats = self._round(groups, gid, L, rng)
        # ---- a young named group: alternate (codes of its tasks, round)
        recoded: Dict[TaskId, FloatArray] = {}
        if self._anchored(groups[gid]) and groups[gid].n_tasks <= self.young_tasks:
            pairs = {t: (self._records[t].alpha, self._records[t].hessian,
                         self._records[t].hessian_scale) for t in groups[gid].task_ids
                     if t != tid}
            pairs[tid] = (a, h, scale)
            for _ in range(self.young_alternations):
                g = groups[gid]
                basis = g.psi @ L_new
                A_new: FloatArray = np.zeros_like(g.A)
                b_new: FloatArray = np.zeros_like(g.b)
                for t in g.task_ids:
                    a_t, h_t, sc_t = pairs[t]
                    recoded[t] = _encode(a_t, h_t, basis, self.mu, check_psd=False)
                    dA, db = _contribution(recoded[t], _scaled(h_t, sc_t), a_t)
                    A_new += dA
                    b_new += db
                groups[gid] = dataclasses.replace(g, A=_ro(A_new), b=_ro(b_new))
                groups[gid], L_new, stats = self._round(groups, gid, L_new, rng)
            if recoded:
                s = recoded.pop(tid)
        if not (np.all(np.isfinite(L_new)) and np.all(np.isfinite(groups[gid].psi))):
            raise FloatingPointError("non-finite L or Psi after the update")  # pragma: no cover
        # ---- commit (nothing above mutated self)
        if meta is None:
            meta = old.metadata if old is not None else types.MappingProxyType({})
        s_ro = _ro(s)
        self._records[tid] = CrossDomainTaskRecord(
            task_id=tid, group=gid, index=index, alpha=_ro(a), hessian=_ro(h),
            hessian_scale=scale, s=s_ro, s_basis=s_ro,
            n_observations=(old.n_observations + 1) if old is not None else 1,
            metadata=meta)
        for t, s_t in recoded.items():
            self._records[t] = dataclasses.replace(self._records[t], s=_ro(s_t),
                                                   s_basis=_ro(s_t))
        if old is None:
            self._order.append(tid)
        self._groups = groups
        self._L = L_new
        self._rng = rng
        # Other tasks' codes changed: the state "without tid" no longer matches them.
        self._without = None if recoded else without
        self._last_round = stats
        self._psi_kept += int(stats.psi_kept)
        self._update_count += 1
        if not stats.converged:
            self._unconverged_rounds += 1
            warnings.warn(
                f"block-coordinate update of L stopped after {stats.sweeps} sweeps with "
                f"relative change {stats.relative_change:.3g} > basis_tol={self.basis_tol}",
                ConvergenceWarning, stacklevel=2)
        return s_ro

    def set_metadata(self, task_id: TaskId, metadata: Mapping[str, Any]) -> None:
        """Replace the metadata dict of a known task (KeyError if unknown)."""
        rec = self.task(task_id)
        meta = check_metadata(metadata)
        self._records[rec.task_id] = dataclasses.replace(
            rec, metadata=meta if meta is not None else types.MappingProxyType({}))

    def reencode_all(self, progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """
        Re-encode every task against ``Psi_g L`` ("ELIRL re-optimised").

        ``A_g``, ``b_g``, ``Psi_g`` and ``L`` are untouched; codes and theta change.
        ``progress(done, total)``, when given, is called after each new code; every
        code is computed before any is stored, so an exception it raises (a cancel)
        leaves the learner exactly as before the call.

        Returns
        -------
        dict of task_id -> ndarray of shape (k,)

        """
        if not self._records:
            return {}
        bases = {gid: g.psi @ self._L for gid, g in self._groups.items()}
        new = {}
        for done, (tid, rec) in enumerate(self._records.items(), 1):
            new[tid] = _encode(rec.alpha, rec.hessian, bases[rec.group], self.mu,
                               check_psd=False)
            if progress is not None:
                progress(done, len(self._records))
        for tid, s in new.items():
            self._records[tid] = dataclasses.replace(self._records[tid], s=_ro(s))
        self._update_count += 1
        return {tid: self._records[tid].s for tid in self._order}

    def observe_fit(self, task_id: TaskId, fit: TaskFit, data: TaskDataLike, *,
                    refit: bool = True) -> Tuple[TaskFit, FloatArray]:
        """
        Observe a task's fit in its group ``data.group`` (the protocol's observe).

        ``data.feature_names`` (when ``data`` has it) is passed on as ``feature_names``.
        """
        return fit, self.observe(task_id, fit.alpha, fit.hessian, group=data.group,
                                 feature_names=getattr(data, "feature_names", None))

    def encode_task(self, task_id: Optional[TaskId], fit: TaskFit,
                    data: TaskDataLike) -> FloatArray:
        """Return a task's code against ``Psi_g L`` (a known task: its stored fit); no change."""
        rec = self._records.get(task_id) if task_id is not None else None
        if rec is None:
            return self.encode(data.group, fit.alpha, fit.hessian)
        return _encode(rec.alpha, rec.hessian, self._groups[rec.group].psi @ self._L, self.mu,
                       check_psd=False)

    def reencode(self, data: Mapping[TaskId, TaskDataLike],
                 progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """Return :meth:`reencode_all` (the encoder needs nothing of ``data``)."""
        return self.reencode_all(progress)

    def projections(self) -> Tuple[Tuple[GroupId, FloatArray], ...]:
        """Return ``(group, Psi_g)`` of every group, in order of their first task."""
        return tuple((g.group, g.psi) for g in self._groups.values())

    # ------------------------------------------------------------ persistence
    def save(self, path: Union[str, "os.PathLike[str]"]) -> None:
        """
        Write the whole learner state to ``path`` atomically (no pickle, SHA-256 checked).

        Holds ``L``, ``L0``, every group's ``Psi_g``, ``Psi0_g``, ``A_g``,
        ``b_g``, every task record with its metadata, the exact state without
        the most recently observed task, the generator state, the
        hyper-parameters, the counters and the last round's statistics.
        """
        arrays: Dict[str, Any] = {"L": self._L, "L0": self._L0}
        # Version 1 (byte for byte as before) unless names or the correspondence prior are used.
        named = self.psi_prior == "correspondence" or any(
            g.names for g in self._groups.values())
        groups: List[Dict[str, Any]] = []
        for i, g in enumerate(self._groups.values()):
            arrays[f"g{i}_psi"], arrays[f"g{i}_psi0"] = g.psi, g.psi0
            arrays[f"g{i}_A"], arrays[f"g{i}_b"] = g.A, g.b
            groups.append({"group": g.group, "dim": g.dim, "task_ids": list(g.task_ids),
                           "fixed": g.fixed})
            if named:
                groups[-1]["names"] = list(g.names)
        tasks = []
        for i, tid in enumerate(self._order):
            rec = self._records[tid]
            arrays[f"t{i}_alpha"], arrays[f"t{i}_hessian"] = rec.alpha, rec.hessian
            arrays[f"t{i}_s"], arrays[f"t{i}_s_basis"] = rec.s, rec.s_basis
            scalars, array_keys = pack_metadata(i, rec.metadata, arrays)
            tasks.append({"task_id": tid, "group": rec.group, "index": rec.index,
                          "hessian_scale": rec.hessian_scale,
                          "n_observations": rec.n_observations,
                          "meta_scalars": scalars, "meta_arrays": array_keys})
        without = None
        if self._without is not None:
            w = self._without
            wg = w.group
            arrays["w_L"], arrays["w_psi"], arrays["w_psi0"] = w.L, wg.psi, wg.psi0
            arrays["w_A"], arrays["w_b"] = wg.A, wg.b
            without = {"task_id": w.task_id, "rng_state": w.rng_state, "group": wg.group,
                       "dim": wg.dim, "task_ids": list(wg.task_ids), "fixed": wg.fixed}
            if named:
                without["names"] = list(wg.names)
        header: Dict[str, Any] = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION_NAMES if named else FORMAT_VERSION,
            "params": {"k": self.k, "latent_dim": self.latent_dim, "mu": self.mu,
                       "psi_prior": self.psi_prior,
                       "psi_ridge": self.psi_ridge, "basis_ridge": self.basis_ridge,
                       "seed": self.seed, "init_with_first_k": self.init_with_first_k,
                       "rescale_hessian": self.rescale_hessian, "basis_tol": self.basis_tol,
                       "basis_max_sweeps": self.basis_max_sweeps},
            "update_count": self._update_count, "psi_kept": self._psi_kept,
            "unconverged_rounds": self._unconverged_rounds,
            "last_round": None if self._last_round is None else [
                *self._last_round[:4], list(self._last_round.redrawn_columns)],
            "rng_state": self._rng.bit_generator.state,
            "groups": groups, "tasks": tasks, "without": without,
        }
        if named:
            header["params"].update(vocabulary=list(self.vocabulary),
                                    young_tasks=self.young_tasks,
                                    young_alternations=self.young_alternations)
        _write_checked_npz(path, header, arrays)

    @classmethod
    def _from_state(cls, header: Dict[str, Any],
                    arrays: Dict[str, FloatArray]) -> "CrossDomainELIRL":
        obj = cls(**header["params"])
        obj._rng.bit_generator.state = header["rng_state"]
        obj._update_count = int(header["update_count"])
        obj._psi_kept = int(header["psi_kept"])
        obj._unconverged_rounds = int(header["unconverged_rounds"])
        lr = header["last_round"]
        obj._last_round = None if lr is None else RoundStats(
            int(lr[0]), bool(lr[1]), float(lr[2]), bool(lr[3]), tuple(int(j) for j in lr[4]))
        obj._L, obj._L0 = _ro(arrays["L"]), _ro(arrays["L0"])
        kd = (obj.latent_dim, obj.k)
        if obj._L.shape != kd or obj._L0.shape != kd:
            raise ValueError(f"L has shape {obj._L.shape}; expected {kd}")

        def _group(entry: Dict[str, Any], prefix: str) -> GroupState:
            dim = int(entry["dim"])
            g = GroupState(entry["group"], dim, _ro(arrays[f"{prefix}psi"]),
                           _ro(arrays[f"{prefix}psi0"]), _ro(arrays[f"{prefix}A"]),
                           _ro(arrays[f"{prefix}b"]), tuple(entry["task_ids"]),
                           bool(entry["fixed"]), check_feature_names(entry.get("names")))
            dk = dim * obj.k
            if (g.psi.shape != (dim, obj.latent_dim) or g.psi0.shape != g.psi.shape
                    or g.A.shape != (dk, dk) or g.b.shape != (dk,)
                    or (g.names and len(g.names) != dim)):
                raise ValueError(f"arrays of group {g.group!r} disagree with d_g={dim}")
            return g

        for i, entry in enumerate(header["groups"]):
            g = _group(entry, f"g{i}_")
            obj._groups[g.group] = g
        for i, t in enumerate(header["tasks"]):
            rec = CrossDomainTaskRecord(
                task_id=t["task_id"], group=t["group"], index=int(t["index"]),
                alpha=_ro(arrays[f"t{i}_alpha"]), hessian=_ro(arrays[f"t{i}_hessian"]),
                hessian_scale=float(t["hessian_scale"]), s=_ro(arrays[f"t{i}_s"]),
                s_basis=_ro(arrays[f"t{i}_s_basis"]),
                n_observations=int(t["n_observations"]),
                metadata=unpack_metadata(t, arrays))
            if rec.alpha.shape != (obj._groups[rec.group].dim,):
                raise ValueError(f"task {rec.task_id!r} disagrees with its group's d_g")
            obj._records[rec.task_id] = rec
            obj._order.append(rec.task_id)
        w = header["without"]
        if w is not None:
            obj._without = _Without(w["task_id"], _group(w, "w_"), _ro(arrays["w_L"]),
                                    w["rng_state"])
        return obj
