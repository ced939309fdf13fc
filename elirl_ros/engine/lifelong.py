"""
What the engine needs from a lifelong learner, and how it makes one.

:class:`LifelongLearner` is the protocol :class:`~elirl_ros.engine.loop.LearnerEngine`
holds its shared-knowledge model through: ``observe`` one task's base-learner
result (alpha, per-demonstration Hessian; spec section 2), read back ``theta`` and
the ``code`` of a task, ``reencode_all`` against the final L, and ``save`` /
``load`` the whole state. :class:`elirl_ros.core.elirl.ELIRL` satisfies it, and so
does :class:`elirl_ros.core.crossdomain.CrossDomainELIRL` (one L shared by groups of
different feature spaces through per-group projections Psi_g), which also
satisfies :class:`GroupedLearner`: its ``observe`` takes the task's group, and it
exposes every ``projection``.

A :class:`LearnerFactory` makes a fresh learner from the config (constructors
differ between learners) and loads a saved one; :class:`ELIRLFactory` is the
default.

ELIRL's encoding mode (``config.encoding``, :mod:`elirl_ros.core.variants`):
:func:`observe_task` takes the task's likelihood (``objective``) for
``'direct'``, built by :func:`direct_objective`; ``'map'`` refits happen in the
engine before the update (:meth:`ELIRL.observe_task`), and what is observed is
the MAP fit, so the update log replays it as a plain ``observe``.
"""

from __future__ import annotations

from typing import Any, Optional, Protocol, Sequence, cast

import numpy as np

from elirl_ros.engine.records import EngineConfig

__all__ = ['LifelongLearner', 'GroupedLearner', 'LearnerFactory', 'ELIRLFactory',
           'CrossDomainFactory', 'default_factory', 'observe_task', 'direct_objective',
           'reencode_all']


class LifelongLearner(Protocol):
    """
    A lifelong IRL model over tasks that share a basis L (spec section 2).

    ``L`` is (d, k) or None before the first task; ``task_ids`` the tasks that
    updated it in arrival order; ``n_tasks`` their number.
    """

    @property
    def L(self) -> Optional[np.ndarray]:
        """Shared basis, shape (d, k); None before the first observed task."""

    @property
    def task_ids(self) -> Sequence[Any]:
        """Observed tasks, in arrival order."""

    @property
    def n_tasks(self) -> int:
        """Number of observed tasks."""

    def observe(self, task_id: str, alpha: np.ndarray, hessian: np.ndarray) -> np.ndarray:
        """Add or revisit a task with alpha (d,) and Hessian (d, d); return its code s (k,)."""

    def theta(self, task_id: str) -> np.ndarray:
        """Return theta = L s of a task, shape (d,)."""

    def code(self, task_id: str) -> np.ndarray:
        """Return the code s of a task, shape (k,)."""

    def reencode_all(self) -> Any:
        """Re-encode every task against the current L (L itself unchanged)."""

    def save(self, path: str) -> None:
        """Write the whole state to ``path`` (a checked :mod:`elirl_ros.core.io` file)."""

    @classmethod
    def load(cls, path: str) -> 'LifelongLearner':
        """Return the learner :meth:`save` wrote to ``path``."""


class GroupedLearner(LifelongLearner, Protocol):
    """A lifelong learner over groups of tasks (cross-domain, spec 5)."""

    @property
    def groups(self) -> Sequence[Any]:
        """Groups seen, in order of their first task."""

    def observe(self, task_id: str, alpha: np.ndarray, hessian: np.ndarray,
                metadata: Any = None, *, group: Any = None) -> np.ndarray:
        """Add or revisit a task of ``group`` (alpha (d_g,), Hessian (d_g, d_g)); return s."""

    def projection(self, group: Any) -> np.ndarray:
        """Return Psi_g of a known group, shape (d_g, d)."""


class LearnerFactory(Protocol):
    """Makes the engine's lifelong learner: fresh from the config, or loaded from a file."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return a learner with no tasks, configured by ``config``."""

    def load(self, path: str) -> LifelongLearner:
        """Return the learner saved at ``path`` by :meth:`LifelongLearner.save`."""


class ELIRLFactory:
    """The default factory: :class:`elirl_ros.core.elirl.ELIRL` (k, mu, lam, seed, mode)."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return ``ELIRL(k, mu, lam, seed, init_with_first_k, encoding=..., rho=...)``."""
        from elirl_ros.core.elirl import ELIRL
        learner: LifelongLearner = ELIRL(
            k=config.k, mu=config.mu, lam=config.lam, seed=config.seed,
            init_with_first_k=config.init_with_first_k, encoding=config.encoding,
            prior_weight=config.prior_weight, map_rounds=config.map_rounds, rho=config.rho)
        return learner

    def load(self, path: str) -> LifelongLearner:
        """Return the ELIRL model saved at ``path`` (``ELIRL.load``)."""
        from elirl_ros.core.elirl import ELIRL
        learner: LifelongLearner = ELIRL.load(path)
        return learner


class CrossDomainFactory:
    """Makes :class:`elirl_ros.core.crossdomain.CrossDomainELIRL` (``config.cross_domain``)."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return ``CrossDomainELIRL`` with k, latent_dim, mu, psi_ridge, lam as basis ridge."""
        from elirl_ros.core.crossdomain import CrossDomainELIRL
        learner: LifelongLearner = CrossDomainELIRL(
            k=config.k, latent_dim=config.latent_dim, mu=config.mu,
            psi_ridge=config.psi_ridge, basis_ridge=config.lam, seed=config.seed,
            init_with_first_k=config.init_with_first_k,
            rescale_hessian=config.rescale_hessian, psi_prior=config.psi_prior)
        return learner

    def load(self, path: str) -> LifelongLearner:
        """Return the cross-domain model saved at ``path`` (``CrossDomainELIRL.load``)."""
        from elirl_ros.core.crossdomain import CrossDomainELIRL
        learner: LifelongLearner = CrossDomainELIRL.load(path)
        return learner


def default_factory(config: EngineConfig) -> LearnerFactory:
    """Return the factory ``config`` asks for: cross-domain or plain ELIRL."""
    return CrossDomainFactory() if config.cross_domain else ELIRLFactory()


def observe_task(learner: LifelongLearner, config: EngineConfig, task_id: str, group_id: str,
                 alpha: np.ndarray, hessian: np.ndarray, objective: Any = None) -> np.ndarray:
    """
    Apply one update: ``learner.observe`` with the task's group in cross-domain mode.

    The one place the engine's live loop and the update-log replay make the call, so
    both make exactly the same one. ``objective``: the task's likelihood
    (:func:`direct_objective`), passed on with ``config.encoding == 'direct'``.
    Returns the task's code s (k,).
    """
    if config.cross_domain:
        grouped = cast(GroupedLearner, learner)
        return grouped.observe(task_id, alpha, hessian, group=group_id)
    if config.encoding == 'direct':
        s: np.ndarray = cast(Any, learner).observe(task_id, alpha, hessian,
                                                   objective=objective)
        return s
    return learner.observe(task_id, alpha, hessian)


def direct_objective(config: EngineConfig, kind_code: int, model: Any, demos: Sequence[Any],
                     base_learner: Any = None) -> Any:
    """
    Return a task's ``(2/n) NLL`` for ``encoding='direct'`` (``encoding_objective``).

    ``base_learner`` (default: the kind's own, from ``config``) must have
    ``encoding_objective(model, demos)``, as ``MaxEntIRL`` has; ``demos`` are ALL
    the task's demonstrations. Raises ``ValueError`` if it has none.
    """
    learner = base_learner
    if learner is None:
        from elirl_ros.engine.kinds import find_kind
        kind = find_kind(kind_code)
        if kind is None:
            raise ValueError(f'kind={kind_code} is not registered')
        learner = kind.make_learner(config)
    make = getattr(learner, 'encoding_objective', None)
    if make is None:
        raise ValueError(f"encoding='direct' needs a base learner with encoding_objective "
                         f'(the task likelihood); {type(learner).__name__} has none')
    return make(model, list(demos))


def reencode_all(learner: LifelongLearner, config: EngineConfig,
                 objectives: Optional[Any] = None) -> None:
    """Re-encode every task (``learner.reencode_all``), with their likelihoods in ``'direct'``."""
    if config.encoding == 'direct' and not config.cross_domain:
        cast(Any, learner).reencode_all(objectives)
    else:
        learner.reencode_all()
