"""
The lifelong learner engine (ROS-free), as a package whose modules show its parts.

* :mod:`~elirl_ros.engine.records`: the plain records (:class:`TaskSpec`,
  :class:`DemoRecord`, the result types, :class:`EngineConfig`, the errors);
  numpy only, importable without the learning loop.
* :mod:`~elirl_ros.engine.kinds`: the task-kind seam (:class:`TaskKind`, one object
  per kind, a registry keyed by ``TaskSpec.kind``).
* :mod:`~elirl_ros.engine.lifelong`: the factories of the lifelong learner (ELIRL or
  cross-domain ELIRL); the loop holds it through the core's protocol
  (:mod:`elirl_ros.core.lifelong`), which carries every mode.
* :mod:`~elirl_ros.engine.store`: the knowledge base on disk, on
  :mod:`elirl_ros.core.io`.
* :mod:`~elirl_ros.engine.intake`: the checks and queues of the loop's input (the
  reject reasons, the buffers of tasks not described yet).
* :mod:`~elirl_ros.engine.loop`: :class:`LearnerEngine`, the online loop.

Importing this package imports the records only; the loop, the kinds and the
learner protocol load on first use of their names, and the learning code
(``core.maxent`` / ``core.elirl``) when a task is first fitted.
"""

from typing import TYPE_CHECKING

from elirl_ros.core._lazy import lazy_attributes
from elirl_ros.engine.records import (
    HESSIAN_METHODS, KIND_CONTINUOUS, KIND_DISCRETE, REJECT_REASONS, DemoRecord,
    DemoRejected, EngineConfig, KnowledgeBaseError, KnowledgeBaseState, Rejection, Submission,
    TaskReward, TaskSpec, TaskSummary, TaskUpdate, UnknownTaskError,
)

if TYPE_CHECKING:  # pragma: no cover - the lazy names below, for type checkers
    from elirl_ros.engine.kinds import (
        DiscreteKind, TaskKind, find_kind, register_kind, registered_kinds,
    )
    from elirl_ros.engine.lifelong import (
        CrossDomainFactory, ELIRLFactory, LearnerFactory, LifelongLearner,
    )
    from elirl_ros.engine.loop import LearnerEngine
    from elirl_ros.engine.store import KnowledgeBaseLockedError

#: Names imported on first use (PEP 562), so that ``from elirl_ros.engine import
#: DemoRecord`` (convert, the bag layer, replay) does not load the loop.
_LAZY = {
    'LearnerEngine': 'loop',
    'TaskKind': 'kinds', 'DiscreteKind': 'kinds', 'register_kind': 'kinds',
    'find_kind': 'kinds', 'registered_kinds': 'kinds',
    'LifelongLearner': 'lifelong', 'LearnerFactory': 'lifelong', 'ELIRLFactory': 'lifelong',
    'CrossDomainFactory': 'lifelong',
    'KnowledgeBaseLockedError': 'store',
}


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)


__all__ = [
    'KIND_DISCRETE', 'KIND_CONTINUOUS', 'EngineConfig', 'TaskSpec', 'DemoRecord',
    'Submission', 'TaskUpdate', 'TaskReward', 'TaskSummary', 'KnowledgeBaseState',
    'LearnerEngine',
    'KnowledgeBaseError', 'UnknownTaskError', 'REJECT_REASONS', 'Rejection',
    'HESSIAN_METHODS', 'DemoRejected',
    'TaskKind', 'DiscreteKind', 'register_kind', 'find_kind', 'registered_kinds',
    'LifelongLearner', 'LearnerFactory', 'ELIRLFactory', 'CrossDomainFactory',
    'KnowledgeBaseLockedError',
]
