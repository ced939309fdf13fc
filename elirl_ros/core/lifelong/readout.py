"""
Reward read-outs: how a lifelong learner's state becomes a task's ``theta_t``.

* :class:`BasisReadout` (the paper): ``theta_t = L s_t`` (``Psi_g L s_t`` for
  cross-domain ELIRL), the learner's own ``theta``;
* :class:`SupportReadout` (``support_size > 0``, beyond the paper): the task's base
  learner refitted on the ``size`` features with the largest row norms of ``L`` (the
  shared support, :func:`elirl_ros.core.variants.shared_support` and
  :func:`~elirl_ros.core.variants.support_refit`; meant with ``rho > 0``). ``L``, the
  codes and every update are those of the basis read-out: only the rewards differ. A
  refit is cached per task and recomputed only when the support or the task's
  demonstrations change;
* :class:`SoftSupportReadout` (``support_size > 0`` and ``outside_l2 > 0``): the same
  refit on every feature, the ones outside the support under the prior weight
  ``outside_l2`` instead of removed
  (:func:`~elirl_ros.core.variants.soft_support_refit`);
* :class:`EvidenceSupportReadout` (``support_rank='evidence'``): the same refits, on
  the ``size`` features with the most evidence in the tasks' own fits
  (:func:`~elirl_ros.core.variants.evidence_scores`: the sum over tasks of each
  weight's Wald statistic, from the ``(alpha_t, H_t)`` pairs the learner keeps)
  instead of the largest rows of ``L``.

:func:`make_readout` builds one from ``support_size``, ``outside_l2`` and ``rank``.
"""

from __future__ import annotations

import numbers
from typing import TYPE_CHECKING, Any, Dict, Optional, Tuple

import numpy as np

from elirl_ros.core.base import FloatArray
from elirl_ros.core.variants import (evidence_scores, evidence_support, shared_support,
                                     support_theta)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from elirl_ros.core.lifelong.base import TaskId
    from elirl_ros.core.lifelong.model import TaskDataLike

__all__ = ['Readout', 'BasisReadout', 'SupportReadout', 'SoftSupportReadout',
           'EvidenceSupportReadout', 'SUPPORT_RANKS', 'make_readout']

#: how a shared support ranks the features: by the rows of ``L``, or by evidence
SUPPORT_RANKS = ('basis', 'evidence')


class Readout:
    """The paper's read-out, ``theta_t = L s_t``; the base of the others."""

    size = 0

    def __repr__(self) -> str:
        return f'{type(self).__name__}()'

    def check(self, task_id: 'TaskId', data: 'TaskDataLike') -> None:
        """Raise ``ValueError`` if :meth:`theta` could not serve this task (before its update)."""

    def theta(self, learner: Any, task_id: 'TaskId', data: Optional['TaskDataLike']) -> FloatArray:
        """Return the task's reward parameters, a new ndarray (the learner's ``theta``)."""
        return np.array(learner.theta(task_id), dtype=np.float64)

    def fit_refusal(self) -> Optional[str]:
        """Why a fit made elsewhere (no demonstrations) cannot be read out; None if it can."""
        return None


BasisReadout = Readout


class SupportReadout(Readout):
    """
    Each reward is the task refitted on the shared support of ``L`` (module docstring).

    Parameters
    ----------
    size : int >= 1
        Number of features (rows of ``L``) in the shared support.

    """

    #: the prior weight on the features outside the support; 0: they are removed
    outside_l2: float = 0.0

    def __init__(self, size: int) -> None:
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 1:
            raise ValueError(f'support_size must be an integer >= 1; got {size!r}')
        self.size = int(size)
        # task_id -> (support rows, number of demonstrations, theta) of its last refit
        self._cache: Dict[Any, Tuple[Tuple[int, ...], int, FloatArray]] = {}

    def __repr__(self) -> str:
        return f'SupportReadout(size={self.size})'

    def check(self, task_id: 'TaskId', data: 'TaskDataLike') -> None:
        """Refuse a task without demonstrations or whose features cannot be restricted."""
        if data.demos is None:
            raise ValueError(f'support_size={self.size} needs the '
                             "task's demonstrations; a TaskFit cannot be refitted")
        if not hasattr(data.task, 'restrict_features'):
            raise ValueError(f'support_size={self.size} refits on a '
                             'subset of the features, which needs a discrete task '
                             f'(TabularMDP); task {task_id!r} is not one')

    def rows(self, learner: Any, data: 'TaskDataLike') -> Tuple[int, ...]:
        """Return the current shared support: the ``size`` largest rows of ``L``."""
        L = learner.L
        assert L is not None
        return tuple(int(i) for i in shared_support(L, self.size))

    def theta(self, learner: Any, task_id: 'TaskId', data: Optional['TaskDataLike']) -> FloatArray:
        """Return the task's refit on the current shared support (cached)."""
        assert data is not None and data.demos is not None
        rows = self.rows(learner, data)
        n_demos = len(data.demos)
        hit = self._cache.get(task_id)
        if hit is not None and hit[0] == rows and hit[1] == n_demos:
            return hit[2].copy()
        theta = support_theta(data.base_learner, data.task, list(data.demos),
                              np.asarray(rows, dtype=np.intp), self.outside_l2)
        theta.setflags(write=False)
        self._cache[task_id] = (rows, n_demos, theta)
        return theta.copy()

    def fit_refusal(self) -> Optional[str]:
        """Return why a fit is refused: the refit needs the task's demonstrations."""
        return (f'support_size={self.size} refits each task on the shared '
                "support, which needs the task's demonstrations, not a fit")


class SoftSupportReadout(SupportReadout):
    """
    Each reward is the task refitted on every feature, with a stronger prior off the support.

    :func:`elirl_ros.core.variants.soft_support_refit`: the base learner's ``l2`` on
    the ``size`` features with the largest row norms of ``L``, ``outside_l2`` on
    the others (a feature the support missed can still carry reward, at a price).

    Parameters
    ----------
    size : int >= 1
        Number of features (rows of ``L``) in the shared support.
    outside_l2 : float > 0
        The prior weight on the features outside it.

    """

    def __init__(self, size: int, outside_l2: float) -> None:
        super().__init__(size)
        self.outside_l2 = _outside_l2(outside_l2)

    def __repr__(self) -> str:
        return f'SoftSupportReadout(size={self.size}, outside_l2={self.outside_l2!r})'

    def check(self, task_id: 'TaskId', data: 'TaskDataLike') -> None:
        """Refuse what :class:`SupportReadout` refuses, and a task that cannot scale features."""
        super().check(task_id, data)
        _check_scalable(task_id, data)


def _outside_l2(value: float) -> float:
    """Return a soft support's ``outside_l2`` as a float; ``ValueError`` unless finite and > 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) \
            or not np.isfinite(value) or value <= 0:
        raise ValueError(f'support_outside_l2 must be a finite float > 0; got {value!r}')
    return float(value)


def _check_scalable(task_id: 'TaskId', data: 'TaskDataLike') -> None:
    """Refuse a task whose features cannot be scaled (the soft refit needs it)."""
    if not hasattr(data.task, 'scale_features'):
        raise ValueError(f'support_outside_l2 refits with scaled features, which needs '
                         f'a discrete task (TabularMDP); task {task_id!r} is not one')


class EvidenceSupportReadout(SupportReadout):
    """
    A shared support ranked by the evidence of the tasks' own fits (module docstring).

    The support is :func:`~elirl_ros.core.variants.evidence_support` of
    :func:`~elirl_ros.core.variants.evidence_scores` over every task the learner
    keeps (its stored ``(alpha_t, H_t)``), with the queried task's base learner's
    ``l2``; each reward is the refit of :class:`SupportReadout` (``outside_l2 = 0``)
    or :class:`SoftSupportReadout` (``> 0``) on it. Each task's statistic is
    cached while its stored pair and ``l2`` stay the same.

    Parameters
    ----------
    size : int >= 1
        Number of features in the support.
    outside_l2 : float >= 0
        The prior weight outside it; 0 removes those features.

    """

    def __init__(self, size: int, outside_l2: float = 0.0) -> None:
        super().__init__(size)
        self.outside_l2 = _outside_l2(outside_l2) if outside_l2 else 0.0
        # task_id -> (alpha, hessian, l2, the task's term of evidence_scores)
        self._evidence: Dict[Any, Tuple[FloatArray, FloatArray, float, FloatArray]] = {}

    def __repr__(self) -> str:
        return (f'EvidenceSupportReadout(size={self.size}, '
                f'outside_l2={self.outside_l2!r})')

    def check(self, task_id: 'TaskId', data: 'TaskDataLike') -> None:
        """Refuse what the hard or soft support refuses, and a base learner without l2 > 0."""
        super().check(task_id, data)
        if self.outside_l2:
            _check_scalable(task_id, data)
        l2 = getattr(data.base_learner, 'l2', None)
        if isinstance(l2, bool) or not isinstance(l2, numbers.Real) or not float(l2) > 0:
            raise ValueError("support_rank='evidence' weighs each fit by its base learner's "
                             f'prior; it needs l2 > 0, got l2={l2!r}')

    def scores(self, learner: Any, l2: float) -> FloatArray:
        """Return the evidence of every feature over the learner's tasks, shape (d,)."""
        total: Optional[FloatArray] = None
        kept = {}
        for tid in learner.task_ids:
            rec = learner.task(tid)
            hit = self._evidence.get(tid)
            if hit is None or hit[0] is not rec.alpha or hit[1] is not rec.hessian \
                    or hit[2] != l2:
                term = evidence_scores(rec.alpha[None], rec.hessian[None], l2)
                hit = (rec.alpha, rec.hessian, l2, term)
            kept[tid] = hit
            total = hit[3].copy() if total is None else total + hit[3]
        self._evidence = kept
        if total is None:
            raise ValueError("support_rank='evidence' ranks by the tasks seen; none yet")
        return total

    def rows(self, learner: Any, data: 'TaskDataLike') -> Tuple[int, ...]:
        """Return the ``size`` features with the most evidence."""
        z = self.scores(learner, float(data.base_learner.l2))
        return tuple(int(i) for i in evidence_support(z, self.size))


def make_readout(support_size: int = 0, outside_l2: float = 0.0,
                 rank: str = 'basis') -> Readout:
    """
    Return the read-out of ``support_size``, ``outside_l2`` and ``rank`` (module docstring).

    :class:`BasisReadout` for ``support_size = 0``; :class:`SupportReadout` for
    ``support_size > 0`` and ``outside_l2 = 0``; :class:`SoftSupportReadout` for both
    > 0; :class:`EvidenceSupportReadout` for ``rank='evidence'``. ``outside_l2 > 0``
    or ``rank='evidence'`` without a support is refused (``ValueError``).
    """
    if rank not in SUPPORT_RANKS:
        raise ValueError(f'support_rank must be one of {SUPPORT_RANKS}; got {rank!r}')
    if outside_l2 and not support_size:
        raise ValueError(f'support_outside_l2={outside_l2!r} needs support_size > 0')
    if rank != 'basis' and not support_size:
        raise ValueError(f'support_rank={rank!r} ranks a shared support, which needs '
                         'support_size > 0')
    if not support_size:
        return BasisReadout()
    if rank == 'evidence':
        return EvidenceSupportReadout(support_size, outside_l2)
    return SoftSupportReadout(support_size, outside_l2) if outside_l2 \
        else SupportReadout(support_size)
