"""
How the engine makes its lifelong learner, and what it tells the learner of a task.

The lifelong-learner protocol lives in core (:mod:`elirl_ros.core.lifelong`): a
:class:`~elirl_ros.core.lifelong.model.LifelongModel` is the learner (ELIRL with its
encoder, or cross-domain ELIRL) and its reward read-out, and every mode
(``encoding``, ``rho``, ``support_size``, ``cross_domain``) is in those parts. The
engine calls ``observe(task_id, fit, data)``, ``theta(task_id, data)``,
``reencode_all(data)`` and never branches on a mode.

A :class:`LearnerFactory` makes a fresh learner from the config (constructors
differ between learners) and loads a saved one; :func:`default_factory` picks
:class:`ELIRLFactory`, :class:`CrossDomainFactory` or :class:`SelectingFactory`
(``select_configuration``: a grid of ELIRL configurations side by side, the one the
held-out likelihood prefers serving); :func:`make_model` puts the config's read-out
on it. :class:`EngineTaskData` is the
:class:`~elirl_ros.core.lifelong.model.TaskDataLike` of an engine task: its model
and base learner are made only when a mode reads them (a resumed task's model is
built on first use).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Optional, Protocol, Sequence, Tuple

from elirl_ros.core.lifelong.base import LifelongBase
from elirl_ros.core.lifelong.model import LifelongModel
from elirl_ros.core.lifelong.readout import make_readout
from elirl_ros.engine.parameters import CROSS_DOMAIN, ELIRL, learner_kwargs
from elirl_ros.engine.records import EngineConfig

__all__ = ['LifelongLearner', 'LearnerFactory', 'ELIRLFactory', 'CrossDomainFactory',
           'default_factory', 'make_model', 'EngineTaskData', 'group_feature_names']

#: What a factory makes: ``ELIRL`` or ``CrossDomainELIRL`` (their common base).
LifelongLearner = LifelongBase[Any]


class LearnerFactory(Protocol):
    """Makes the engine's lifelong learner: fresh from the config, or loaded from a file."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return a learner with no tasks, configured by ``config``."""

    def load(self, path: str) -> LifelongLearner:
        """Return the learner saved at ``path`` by its ``save``."""


class ELIRLFactory:
    """The default factory: :class:`elirl_ros.core.elirl.ELIRL` (k, mu, lam, seed, mode)."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return ``ELIRL(**kwargs)`` with the parameter table's ELIRL keywords of ``config``."""
        from elirl_ros.core.elirl import ELIRL as Learner
        return Learner(**learner_kwargs(config, ELIRL))

    def load(self, path: str) -> LifelongLearner:
        """Return the ELIRL model saved at ``path`` (``ELIRL.load``)."""
        from elirl_ros.core.elirl import ELIRL
        return ELIRL.load(path)


class CrossDomainFactory:
    """Makes :class:`elirl_ros.core.crossdomain.CrossDomainELIRL` (``config.cross_domain``)."""

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return ``CrossDomainELIRL(**kwargs)`` (the table's keywords: ``lam`` is basis_ridge)."""
        from elirl_ros.core.crossdomain import CrossDomainELIRL
        return CrossDomainELIRL(**learner_kwargs(config, CROSS_DOMAIN))

    def load(self, path: str) -> LifelongLearner:
        """Return the cross-domain model saved at ``path`` (``CrossDomainELIRL.load``)."""
        from elirl_ros.core.crossdomain import CrossDomainELIRL
        return CrossDomainELIRL.load(path)


class SelectingFactory:
    """
    Makes :class:`elirl_ros.core.lifelong.selecting.SelectingELIRL` (``select_configuration``).

    Every configuration of ``config.selection_grid`` (default grid when empty) gets
    ``seed``, ``init_with_first_k``, ``solver`` and ``solver_max_iter`` of the config.
    """

    def new(self, config: EngineConfig) -> LifelongLearner:
        """Return a learner with no tasks running the config's grid."""
        from elirl_ros.core.lifelong.selecting import SelectingELIRL, parse_grid
        return SelectingELIRL(parse_grid(config.selection_grid), config.seed,
                              init_with_first_k=config.init_with_first_k,
                              solver=config.solver, solver_max_iter=config.solver_max_iter)

    def load(self, path: str) -> LifelongLearner:
        """Return the learner saved at ``path`` (``SelectingELIRL.load``)."""
        from elirl_ros.core.lifelong.selecting import SelectingELIRL
        return SelectingELIRL.load(path)


def default_factory(config: EngineConfig) -> LearnerFactory:
    """Return the factory ``config`` asks for: cross-domain, selecting or plain ELIRL."""
    if config.cross_domain:
        return CrossDomainFactory()
    return SelectingFactory() if config.select_configuration else ELIRLFactory()


def make_model(learner: LifelongLearner, config: EngineConfig) -> LifelongModel:
    """Return ``learner`` behind the protocol, with the read-out ``config`` asks for."""
    if config.select_configuration:
        from elirl_ros.core.lifelong.selecting import SelectingELIRL, selecting_model
        if not isinstance(learner, SelectingELIRL):
            raise ValueError('select_configuration=True needs a SelectingELIRL learner; got '
                             f'{type(learner).__name__}')
        return selecting_model(learner)
    readout = make_readout(config.support_size, config.support_outside_l2, config.support_rank)
    return LifelongModel(learner, readout)


def group_feature_names(spec: Any, tasks: Optional[Mapping[str, Any]]) -> Tuple[str, ...]:
    """
    Return the feature names of the group of the task described by ``spec``.

    ``spec.feature_names`` when it has them, else those of the first task in
    ``tasks`` (task_id -> TaskState) of the same ``group_id`` that has them;
    ``()`` for an unnamed group.
    """
    names: Tuple[str, ...] = tuple(spec.feature_names)
    if names or not tasks:
        return names
    for task in tasks.values():
        if task.spec.group_id == spec.group_id and task.spec.feature_names:
            return tuple(task.spec.feature_names)
    return ()


class EngineTaskData:
    """
    A task's data for the lifelong learner's mode, read on use (``TaskDataLike``).

    Parameters
    ----------
    task : TaskState
        The engine's task (``spec.group_id``, ``model``: built on first use).
    base_learner : callable
        Returns the task's base learner (made on first use).
    demos : sequence or None
        ALL the task's demonstrations (None: a fit made elsewhere).
    tasks : mapping of task_id -> TaskState, optional
        The engine's tasks, where :attr:`feature_names` looks for the names of
        an unnamed task's group.

    """

    __slots__ = ('_task', '_base', '_demos', '_tasks')

    def __init__(self, task: Any, base_learner: Callable[[], Any],
                 demos: Optional[Sequence[Any]],
                 tasks: Optional[Mapping[str, Any]] = None) -> None:
        self._task = task
        self._base = base_learner
        self._demos = demos
        self._tasks = tasks

    @property
    def feature_names(self) -> Tuple[str, ...]:
        """
        Return the names of the task's group's features (empty: the group is unnamed).

        The task's own ``TaskSpec.feature_names``, else those of a task of its group
        that has them (the intake lets a group have one set of names only).
        """
        return group_feature_names(self._task.spec, self._tasks)

    @property
    def group(self) -> Any:
        """Return the task's group, ``TaskSpec.group_id``."""
        return self._task.spec.group_id

    @property
    def task(self) -> Any:
        """Return the kind's model of the task, built on first use."""
        return self._task.model

    @property
    def demos(self) -> Optional[Sequence[Any]]:
        """Return ALL the task's demonstrations, or None."""
        return self._demos

    @property
    def base_learner(self) -> Any:
        """Return the task's base learner."""
        return self._base()
