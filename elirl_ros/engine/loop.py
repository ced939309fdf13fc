"""
The learner engine: the one place ELIRL's online loop lives (ROS-free).

The ROS node and the offline bag learner (``python -m elirl_ros.bag learn``) are
thin adapters: they convert messages to :class:`TaskSpec` / :class:`DemoRecord`
(:mod:`elirl_ros.convert`) and drive a :class:`LearnerEngine`.

Per-task update (spec section 2): when a task has new demonstrations, the base
learner of its kind (:mod:`elirl_ros.engine.kinds`; MaxEnt IRL, spec 3, for
discrete tasks) is fitted on ALL the task's demonstrations, warm started from its
previous alpha; the lifelong learner's ``observe`` (:class:`LifelongLearner`,
ELIRL by default) then encodes the task and updates L (a revisit replaces the
task's earlier contribution).

Processing rule (determinism)
-----------------------------
Messages are handled in arrival order, and the engine is stepped after EVERY
message: ``submit_task``/``submit_demo`` followed by ``step()``. One step fits
each task that has new demonstrations once, tasks in the order in which their
first pending demonstration arrived. Demonstrations that arrive while a step is
running (live node, busy worker) are coalesced into the next step's single fit
for their task; demonstrations buffered for a task that was not yet described
are released together when its description arrives. The offline learner
replays a bag with exactly this rule, so a live run that never queues (e.g. a
replay that waits for each reward before sending the next demonstration) and
the offline run give bit-identical theta.

Diagnostics: :meth:`LearnerEngine.stats` (tasks, demonstrations accepted,
rejects by reason, fits, last error, version).

Persistence: with ``config.knowledge_base`` set (a directory), the engine saves
after every step that changed state and loads on construction
(:class:`~elirl_ros.engine.store.KnowledgeBaseStore`). A restart resumes with the
same L, tasks, codes and statistics, and a revisit after the restart behaves as
without it. With ``lock_knowledge_base=True`` (the learner node, the offline
learner) the directory is checked for writability and locked on construction
(:meth:`KnowledgeBaseStore.acquire`; :meth:`LearnerEngine.close` releases it). A
save that fails with an ``OSError`` (full disk, read-only file system) does not
raise from :meth:`~LearnerEngine.step`: the in-memory state and the step's updates
are kept, :attr:`~LearnerEngine.save_error` says why, and the next step or
:meth:`~LearnerEngine.save` retries; the previous generation on disk stays valid.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np

from elirl_ros.core.base import BaseLearner
from elirl_ros.engine.kinds import Demo, find_kind, unsupported_message
from elirl_ros.engine.lifelong import ELIRLFactory, LearnerFactory, LifelongLearner
from elirl_ros.engine.records import (
    REJECT_REASONS, DemoRecord, DemoRejected, EngineConfig, KnowledgeBaseError,
    KnowledgeBaseState, Rejection, Submission, TaskReward, TaskSpec, TaskSummary, TaskUpdate,
    UnknownTaskError,
)
from elirl_ros.engine.store import EngineState, KnowledgeBaseStore, TaskState, build_task

__all__ = ['LearnerEngine', 'MAX_REJECTIONS']

#: Rejections :meth:`LearnerEngine.take_rejections` holds at most (oldest dropped).
MAX_REJECTIONS = 10000


class LearnerEngine:
    """
    Online ELIRL over a stream of task descriptions and demonstrations.

    Parameters
    ----------
    config : EngineConfig or dict, optional
    base_learner : BaseLearner, optional
        Anything with ``fit(task, demos, init=None) -> TaskFit``, used for every
        task; default: each kind's own (``MaxEntIRL`` from the config for discrete).
    learner_factory : LearnerFactory, optional
        Makes / loads the lifelong learner; default :class:`ELIRLFactory`.
    lock_knowledge_base : bool
        Check that ``config.knowledge_base`` is writable and lock it before
        loading (raises :class:`KnowledgeBaseError`, or
        :class:`~elirl_ros.engine.store.KnowledgeBaseLockedError` naming the
        holder's PID); release with :meth:`close`.

    Notes
    -----
    Not thread-safe: one thread (the node's worker) must own the engine.

    """

    def __init__(self, config: Union[EngineConfig, Dict[str, Any], None] = None, *,
                 base_learner: Optional[BaseLearner] = None,
                 learner_factory: Optional[LearnerFactory] = None,
                 lock_knowledge_base: bool = False) -> None:
        if config is None:
            config = EngineConfig()
        elif isinstance(config, dict):
            config = EngineConfig.from_dict(config)
        elif not isinstance(config, EngineConfig):
            raise ValueError(f'config must be an EngineConfig or dict; got {config!r}')
        self.config = config
        self._base_learner = base_learner
        self._learners: Dict[int, BaseLearner] = {}
        self._factory: LearnerFactory = learner_factory or ELIRLFactory()
        self._elirl: Optional[LifelongLearner] = None
        self._s = EngineState()
        self._dirty = False
        self._rejections: 'deque[Rejection]' = deque(maxlen=MAX_REJECTIONS)
        self._store: Optional[KnowledgeBaseStore] = None
        self._save_error: Optional[str] = None
        self.save_failures = 0
        if config.knowledge_base is not None:
            store = KnowledgeBaseStore(config.knowledge_base, config, self._factory)
            if lock_knowledge_base:
                store.acquire()
            try:
                if store.exists():
                    self._s, self._elirl = store.load()
            except OSError as exc:      # e.g. migrating a legacy knowledge base on a full disk
                store.release()
                raise KnowledgeBaseError(f'knowledge base {store.directory}: '
                                         f'{type(exc).__name__}: {exc}') from None
            except BaseException:
                store.release()
                raise
            self._store = store

    def close(self) -> None:
        """Release the knowledge base's lock (if held); the engine stays usable."""
        if self._store is not None:
            self._store.release()

    def _reject(self, reason: str, task_id: str, message: str, source: str = 'demonstration',
                stamp_ns: int = 0) -> Submission:
        assert reason in REJECT_REASONS, reason
        self._s.rejects[reason] += 1
        self._s.last_error = f'{reason}: {message}'
        self._rejections.append(Rejection(source, task_id, reason, message, int(stamp_ns)))
        return Submission('rejected', task_id, reason, message)

    def take_rejections(self) -> List[Rejection]:
        """
        Return the inputs rejected since the last call (arrival order) and forget them.

        Every counted reject is reported once, including demonstrations dropped
        after they were taken in ('buffer_overflow', 'fit_failed', a released
        buffered demonstration that its task refuses), each with its own
        ``stamp_ns``. At most :data:`MAX_REJECTIONS` are held between calls.
        """
        out = list(self._rejections)
        self._rejections.clear()
        return out

    @property
    def version(self) -> int:
        """Learner update counter: increments on every update of L (and re-optimisation)."""
        return self._s.version

    @property
    def elirl(self) -> Optional[LifelongLearner]:
        """The underlying lifelong learner (``ELIRL``; None before the first fit)."""
        return self._elirl

    # ---------------------------------------------------------------- tasks
    def submit_task(self, spec: TaskSpec) -> Submission:
        """
        Register a task description.

        A re-sent identical description is a no-op ('duplicate'); a different
        one for a known task id is rejected ('conflicting_task'). Demonstrations
        buffered for the task are validated and queued for the next step.
        """
        if not isinstance(spec, TaskSpec):
            raise TypeError(f'spec must be a TaskSpec; got {type(spec).__name__}')
        tid, tasks = spec.task_id, self._s.tasks
        if not tid:
            return self._reject('empty_task_id', tid, 'task_id must be non-empty', 'task')
        known = tasks.get(tid)
        if known is not None:
            if known.spec == spec:
                return Submission('duplicate', tid)
            return self._reject(
                'conflicting_task', tid,
                f'task {tid!r} was already described differently (fields '
                f'{known.spec.differences(spec)} differ); a re-sent description must be '
                'identical', source='task')
        if find_kind(spec.kind) is None:
            return self._reject('unsupported_kind', tid, unsupported_message(tid, spec.kind),
                                'task')
        gdim = self._s.groups.get(spec.group_id)
        if gdim is not None and gdim != spec.feature_dim:
            return self._reject(
                'group_dim_mismatch', tid,
                f'task {tid!r} has feature_dim={spec.feature_dim} but group '
                f'{spec.group_id!r} has feature_dim={gdim}', source='task')
        ddim = next((t.spec.feature_dim for t in tasks.values()), None)
        if ddim is not None and ddim != spec.feature_dim:
            return self._reject(
                'feature_dim_mismatch', tid,
                f'task {tid!r} has feature_dim={spec.feature_dim} but the shared basis L '
                f'has {ddim} rows (cross-domain transfer is not enabled)', source='task')
        try:
            tasks[tid] = build_task(spec)
        except ValueError as exc:
            return self._reject('invalid_task', tid, f'task {tid!r}: {exc}', 'task')
        self._s.groups.setdefault(spec.group_id, spec.feature_dim)
        self._dirty = True
        # Release demonstrations buffered for this task, in arrival order.
        mine = [d for d in self._s.buffered if d.task_id == tid]
        self._s.buffered = [d for d in self._s.buffered if d.task_id != tid]
        for demo in mine:
            self._queue_demo(tasks[tid], demo)
        return Submission('accepted', tid)

    # ---------------------------------------------------------------- demos
    def _validate_demo(self, task: TaskState, demo: DemoRecord) -> Demo:
        if demo.kind != task.spec.kind:
            raise DemoRejected('kind_mismatch',
                               f'demonstration for {demo.task_id!r} has kind={demo.kind}; '
                               f'its task has kind={task.spec.kind}')
        kind = find_kind(task.spec.kind)
        assert kind is not None  # only tasks of registered kinds are accepted
        return kind.validate_demo(task.model, demo)

    def _queue_demo(self, task: TaskState, demo: DemoRecord) -> Submission:
        try:
            self._validate_demo(task, demo)
        except DemoRejected as exc:
            return self._reject(exc.reason, demo.task_id, exc.message,
                                stamp_ns=demo.stamp_ns)
        self._s.pending.setdefault(demo.task_id, []).append(demo)
        self._s.demos_accepted += 1
        self._dirty = True
        return Submission('accepted', demo.task_id)

    def submit_demo(self, demo: DemoRecord) -> Submission:
        """
        Queue a demonstration for the next :meth:`step`.

        A demonstration of a task not yet described is buffered (bounded by
        ``config.max_buffered_demos``; on overflow the oldest buffered one is
        dropped and counted as 'buffer_overflow').
        """
        if not isinstance(demo, DemoRecord):
            raise TypeError(f'demo must be a DemoRecord; got {type(demo).__name__}')
        if not demo.task_id:
            return self._reject('empty_task_id', '', 'demonstration task_id must be non-empty',
                                stamp_ns=demo.stamp_ns)
        task = self._s.tasks.get(demo.task_id)
        if task is not None:
            return self._queue_demo(task, demo)
        buffered, limit = self._s.buffered, self.config.max_buffered_demos
        buffered.append(demo)
        self._dirty = True
        while len(buffered) > limit:
            old = buffered.pop(0)
            self._reject('buffer_overflow', old.task_id,
                         f'dropped the oldest buffered demonstration (task {old.task_id!r}, '
                         f'not described yet): more than {limit} buffered',
                         stamp_ns=old.stamp_ns)
            if old is demo:
                return Submission('rejected', demo.task_id, 'buffer_overflow',
                                  self._s.last_error)
        return Submission('buffered', demo.task_id)

    @property
    def n_pending(self) -> int:
        """Demonstrations accepted for described tasks and not yet fitted."""
        return sum(len(v) for v in self._s.pending.values())

    @property
    def n_buffered(self) -> int:
        """Demonstrations held for tasks not yet described."""
        return len(self._s.buffered)

    # ---------------------------------------------------------------- learning
    def step(self) -> List[TaskUpdate]:
        """
        Fit every task with new demonstrations once and update ELIRL.

        Returns
        -------
        list of TaskUpdate
            The refit tasks, in processing order. Every other task's theta also
            changes when L does: publish all of :meth:`rewards` after a non-empty
            step.

        A failed fit (base learner or ELIRL error) drops that task's new
        demonstrations ('fit_failed', ``last_error``) and leaves the task and L
        as they were; other tasks are still processed.

        """
        pending, self._s.pending = self._s.pending, OrderedDict()
        updates: List[TaskUpdate] = []
        for tid, new in pending.items():
            try:
                updates.append(self._fit(self._s.tasks[tid], new))
            except (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError) as exc:
                self._s.rejects['fit_failed'] += len(new)
                self._s.last_error = (f'fit_failed: task {tid!r} with {len(new)} new '
                                      f'demonstration(s): {type(exc).__name__}: {exc}')
                self._rejections.extend(
                    Rejection('demonstration', tid, 'fit_failed', self._s.last_error,
                              int(d.stamp_ns)) for d in new)
        if self._dirty or updates:
            self._save()
        return updates

    def _base(self, code: int) -> BaseLearner:
        if self._base_learner is not None:
            return self._base_learner
        if code not in self._learners:
            kind = find_kind(code)
            assert kind is not None
            self._learners[code] = kind.make_learner(self.config)
        return self._learners[code]

    def _fit(self, task: TaskState, new: Sequence[DemoRecord]) -> TaskUpdate:
        demos = list(task.demos) + [self._validate_demo(task, d) for d in new]
        init = task.alpha if (self.config.warm_start and task.alpha is not None) else None
        fit = self._base(task.spec.kind).fit(task.model, demos, init=init)
        alpha = np.asarray(fit.alpha, dtype=np.float64)
        hessian = np.asarray(fit.hessian, dtype=np.float64)
        if not (np.all(np.isfinite(alpha)) and np.all(np.isfinite(hessian))):
            raise ValueError('base learner returned non-finite alpha or Hessian')
        elirl = self._elirl if self._elirl is not None else self._factory.new(self.config)
        s = elirl.observe(task.spec.task_id, alpha, hessian)
        # Commit only after every step succeeded.
        self._elirl = elirl
        task.demos = demos
        task.alpha = alpha.copy()
        task.n_fit, task.converged = int(fit.n_demos), bool(fit.converged)
        task.nll, task.iterations, task.fitted = float(fit.nll), int(fit.iterations), True
        self._s.fits += 1
        self._s.version += 1
        self._dirty = True
        return TaskUpdate(task.spec.task_id, task.spec.group_id,
                          np.array(elirl.theta(task.spec.task_id), dtype=np.float64),
                          np.array(s, dtype=np.float64), alpha.copy(), task.n_fit,
                          self._s.version, task.converged, task.nll)

    def reoptimize(self) -> None:
        """
        Re-encode every task against the final L ("ELIRL re-optimised", spec 2).

        A, b and L stay untouched; codes (and so theta) change. Bumps the version.
        """
        if self._elirl is None:
            return
        self._elirl.reencode_all()
        self._s.version += 1
        self._dirty = True
        self._save()

    def _save(self) -> None:
        if self._store is not None:
            try:
                self._store.save(self._s, self._elirl)
            except OSError as exc:   # full disk, read-only fs, ...: keep state; retry later
                self._save_error = (f'saving the knowledge base {self._store.directory} '
                                    f'failed: {type(exc).__name__}: {exc}')
                self.save_failures += 1
                return
        self._save_error = None
        self._dirty = False

    def save(self) -> bool:
        """
        Save now if anything changed since the last successful save; return success.

        True without persistence or with nothing to save. On failure the state is
        kept and :attr:`save_error` says why.
        """
        if self._store is not None and self._dirty:
            self._save()
        return self._save_error is None

    @property
    def save_error(self) -> Optional[str]:
        """Why the last save failed, or None (the last save succeeded / none was tried)."""
        return self._save_error

    @property
    def unsaved(self) -> bool:
        """Whether a persistent engine has state its knowledge base does not hold yet."""
        return self._store is not None and self._dirty

    # ---------------------------------------------------------------- queries
    def reward(self, task_id: str) -> TaskReward:
        """
        Return the current estimate of one task.

        ``state_rewards`` is the kind's per-state reward of theta ((S,) = F theta
        for discrete tasks), or shape (0,) for a kind without a state list.

        Raises
        ------
        UnknownTaskError
            If the task is unknown or has no estimate yet (message says which).

        """
        task = self._s.tasks.get(task_id)
        if task is None:
            if any(d.task_id == task_id for d in self._s.buffered):
                raise UnknownTaskError(
                    f'task {task_id!r} has buffered demonstrations but no description yet')
            raise UnknownTaskError(f'task {task_id!r} is unknown')
        if not task.fitted or self._elirl is None or task.alpha is None:
            raise UnknownTaskError(f'task {task_id!r} has no reward estimate yet '
                                   '(no demonstration fitted)')
        theta = np.array(self._elirl.theta(task_id), dtype=np.float64)
        s = np.array(self._elirl.code(task_id), dtype=np.float64)
        kind = find_kind(task.spec.kind)
        assert kind is not None
        rewards = kind.state_rewards(task.model, theta)
        return TaskReward(task_id, task.spec.group_id, theta, s, task.alpha.copy(),
                          task.n_fit, self._s.version, task.converged, task.nll,
                          np.zeros(0) if rewards is None else rewards,
                          kind.learner_name(self._base(task.spec.kind)))

    def rewards(self) -> List[TaskReward]:
        """Estimates of every task that has one, in arrival order."""
        return [self.reward(t) for t, task in self._s.tasks.items() if task.fitted]

    def knowledge_base(self) -> KnowledgeBaseState:
        """Return L, the tasks that updated it (arrival order), their codes and the version."""
        elirl = self._elirl
        if elirl is None or elirl.L is None:
            return KnowledgeBaseState(np.zeros((0, 0)), (), np.zeros((0, 0)), 0,
                                      self._s.version)
        ids = tuple(elirl.task_ids)
        L = np.array(elirl.L, dtype=np.float64)
        codes = np.array([elirl.code(t) for t in ids], dtype=np.float64).reshape(
            len(ids), L.shape[1])
        return KnowledgeBaseState(L, ids, codes, int(elirl.n_tasks), self._s.version)

    def list_tasks(self) -> List[TaskSummary]:
        """Every described task in arrival order."""
        return [TaskSummary(t, task.spec.group_id, task.n_fit, task.fitted)
                for t, task in self._s.tasks.items()]

    def task_spec(self, task_id: str) -> TaskSpec:
        """Return the stored description of a task (KeyError if unknown)."""
        return self._s.tasks[task_id].spec

    def stats(self) -> Dict[str, Any]:
        """Counters for diagnostics."""
        s = self._s
        return {
            'tasks': len(s.tasks),
            'tasks_with_reward': sum(t.fitted for t in s.tasks.values()),
            'demos_accepted': s.demos_accepted,
            'demos_pending': self.n_pending,
            'demos_buffered': self.n_buffered,
            'rejects': {r: s.rejects[r] for r in REJECT_REASONS if s.rejects[r]},
            'rejected_total': sum(s.rejects.values()),
            'fits': s.fits,
            'version': s.version,
            'last_error': s.last_error,
        }
