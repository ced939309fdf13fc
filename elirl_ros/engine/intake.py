"""
What comes into the learner engine: descriptions, demonstrations, fits (ROS-free).

:class:`Intake` is the part of :class:`~elirl_ros.engine.loop.LearnerEngine` that
checks each input and queues it for the next step, or rejects it with its reason
(:data:`~elirl_ros.engine.records.REJECT_REASONS`, counted in the engine's state and
reported once by :meth:`Intake.take_rejections`). A demonstration or fit of a task
not described yet is held, bounded by ``config.max_buffered_demos``, and released
in arrival order when the description arrives. What the lifelong learner's mode
refuses (a ``TaskFit`` for ``encoding='direct'`` or ``support_size``, tasks of
different feature dimensions without cross-domain ELIRL) it says itself
(:meth:`~elirl_ros.core.lifelong.model.LifelongModel.fit_refusal`,
``one_feature_space``). :class:`Unsaved` is what changed since the last save, which
the intake and the engine's step both add to.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict, deque
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from elirl_ros.core.lifelong.model import LifelongModel
from elirl_ros.engine.fits import FitRecord, FitRejected, check_fit, task_digest
from elirl_ros.engine.journal import Delta
from elirl_ros.engine.kinds import Demo, find_kind, unsupported_message
from elirl_ros.engine.lifelong import group_feature_names
from elirl_ros.engine.parameters import vocabulary_names
from elirl_ros.engine.records import (REJECT_REASONS, DemoRecord, DemoRejected, EngineConfig,
                                      Rejection, Submission, TaskSpec)
from elirl_ros.engine.store import EngineState, TaskState, build_task

__all__ = ['Intake', 'Unsaved', 'MAX_REJECTIONS']

#: Rejections :meth:`Intake.take_rejections` holds at most (oldest dropped).
MAX_REJECTIONS = 10000


@dataclasses.dataclass
class Unsaved:
    """What changed since the last successful save: a flag and the update log's delta."""

    dirty: bool = False
    delta: Delta = dataclasses.field(default_factory=Delta)

    def clear(self) -> None:
        """Forget the changes (they were saved)."""
        self.dirty = False
        self.delta = Delta()


class Intake:
    """
    Checks and queues the engine's input (module docstring).

    Parameters
    ----------
    config : EngineConfig
    state : EngineState
        The engine's state (tasks, buffers, queues, counters), changed in place.
    unsaved : Unsaved
        Shared with the engine: every accepted input marks it.
    mode : callable
        Returns the lifelong learner (or one of its mode), asked what it refuses.
    expected_base_learner : callable
        ``spec -> name`` of the base learner a received fit must come from.

    """

    def __init__(self, config: EngineConfig, state: EngineState, unsaved: Unsaved,
                 mode: Callable[[], LifelongModel],
                 expected_base_learner: Callable[[TaskSpec], str]) -> None:
        self.config = config
        self._s = state
        self.unsaved = unsaved
        self._mode = mode
        self._expected_base_learner = expected_base_learner
        self._rejections: 'deque[Rejection]' = deque(maxlen=MAX_REJECTIONS)
        self._seq = 0                      # arrival counter of queued demos and fits
        self._pending_seq: Dict[str, int] = {}
        self._digests: Dict[str, str] = {}
        for tid in state.pending:          # a resumed knowledge base's queued demonstrations
            self._pending_seq[tid] = self._next_seq()

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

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
                f'{spec.group_id!r} has feature_dim={gdim} (fixed by its first task)',
                source='task')
        ddim = next((t.spec.feature_dim for t in tasks.values()), None)
        if ddim is not None and ddim != spec.feature_dim and self._mode().one_feature_space:
            return self._reject(
                'feature_dim_mismatch', tid,
                f'task {tid!r} has feature_dim={spec.feature_dim} but the shared basis L '
                f'has {ddim} rows (cross-domain transfer is not enabled)', source='task')
        bad_names = self._names_error(spec, gdim is not None)
        if bad_names:
            return self._reject('invalid_task', tid, f'task {tid!r}: {bad_names}', 'task')
        try:
            tasks[tid] = build_task(spec)
        except ValueError as exc:
            return self._reject('invalid_task', tid, f'task {tid!r}: {exc}', 'task')
        self._s.groups.setdefault(spec.group_id, spec.feature_dim)
        self.unsaved.dirty = True
        self.unsaved.delta.new_tasks.append(tid)
        # Release demonstrations buffered for this task, in arrival order.
        mine = [d for d in self._s.buffered if d.task_id == tid]
        self._s.buffered = [d for d in self._s.buffered if d.task_id != tid]
        if mine:
            self.unsaved.delta.buffers_changed = True
        for demo in mine:
            self._queue_demo(tasks[tid], demo)
        fits = [f for f in self._s.buffered_fits if f.task_id == tid]
        self._s.buffered_fits = [f for f in self._s.buffered_fits if f.task_id != tid]
        if fits:
            self.unsaved.delta.buffers_changed = True
        for fit in fits:
            self._queue_fit(tasks[tid], fit)
        return Submission('accepted', tid)

    # ---------------------------------------------------------------- demos
    def _names_error(self, spec: TaskSpec, group_known: bool) -> Optional[str]:
        """
        Return why ``spec.feature_names`` are refused, or None.

        ``feature_dim`` distinct non-empty names; a group keeps the names of its
        first task (a later task sends none or the same); with ``psi_prior``
        ``'correspondence'`` every name is in ``feature_vocabulary``.
        """
        names = spec.feature_names
        if not names:
            return None
        if len(names) != spec.feature_dim:
            return (f'{len(names)} feature_names for feature_dim={spec.feature_dim} '
                    '(one name per feature, or none)')
        if any(not n for n in names) or len(set(names)) != len(names):
            dups = sorted(n for n in set(names) if names.count(n) > 1)
            return f'feature_names must be distinct and non-empty; duplicated: {dups[:10]}'
        if group_known:
            group = group_feature_names(TaskSpec(task_id='', group_id=spec.group_id),
                                        self._s.tasks)
            if not group:
                return (f'feature_names for group {spec.group_id!r}, which is unnamed (its '
                        'first task sent none)')
            if group != names:
                first = next(i for i, (a, b) in enumerate(zip(names, group)) if a != b)
                return (f'feature_names differ from those of group {spec.group_id!r} (first '
                        f'difference at feature {first}: {names[first]!r}, the group has '
                        f'{group[first]!r})')
        if self.config.cross_domain and self.config.psi_prior == 'correspondence':
            vocab = set(vocabulary_names(self.config.feature_vocabulary))
            unknown = [n for n in names if n not in vocab]
            if unknown:
                return (f'{len(unknown)} feature name(s) not in feature_vocabulary: '
                        f'{unknown[:10]}')
        return None

    def validate_demo(self, task: TaskState, demo: DemoRecord) -> Demo:
        if demo.kind != task.spec.kind:
            raise DemoRejected('kind_mismatch',
                               f'demonstration for {demo.task_id!r} has kind={demo.kind}; '
                               f'its task has kind={task.spec.kind}')
        kind = find_kind(task.spec.kind)
        assert kind is not None  # only tasks of registered kinds are accepted
        return kind.validate_demo(task.model, demo)

    def _queue_demo(self, task: TaskState, demo: DemoRecord) -> Submission:
        if task.source == 'fits' or self._has_pending_fit(demo.task_id):
            return self._reject('source_conflict', demo.task_id,
                                f'task {demo.task_id!r} is learned from TaskFit messages (a '
                                'fitter holds its demonstrations); a raw demonstration for it '
                                'is refused (one source per task)')
        try:
            self.validate_demo(task, demo)
        except DemoRejected as exc:
            return self._reject(exc.reason, demo.task_id, exc.message,
                                stamp_ns=demo.stamp_ns)
        if demo.task_id not in self._s.pending:
            self._pending_seq[demo.task_id] = self._next_seq()
        self._s.pending.setdefault(demo.task_id, []).append(demo)
        self._s.demos_accepted += 1
        self.unsaved.dirty = True
        return Submission('accepted', demo.task_id)

    def _hold(self, held: List[Any], item: Any, what: str, source: str) -> Submission:
        """
        Hold a demonstration or fit (``item``) of a task not described yet.

        ``held`` is the buffer (``self._s.buffered`` or ``buffered_fits``),
        bounded by ``config.max_buffered_demos``; on overflow the oldest is
        dropped and rejected as 'buffer_overflow' (``what`` names it; ``source``
        is the :class:`Rejection` source, 'demonstration' or 'fit').
        """
        limit = self.config.max_buffered_demos
        held.append(item)
        self.unsaved.dirty = True
        self.unsaved.delta.buffers_changed = True
        while len(held) > limit:
            old = held.pop(0)
            self._reject('buffer_overflow', old.task_id,
                         f'dropped the oldest {what} (task {old.task_id!r}, not described '
                         f'yet): more than {limit} held', source, old.stamp_ns)
            if old is item:
                return Submission('rejected', item.task_id, 'buffer_overflow',
                                  self._s.last_error)
        return Submission('buffered', item.task_id)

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
        return self._hold(self._s.buffered, demo, 'buffered demonstration', 'demonstration')

    def _has_pending_fit(self, task_id: str) -> bool:
        return any(f.task_id == task_id for _, f in self._s.pending_fits)

    def _check_fit(self, task: TaskState, fit: FitRecord) -> Tuple[np.ndarray, np.ndarray]:
        tid = fit.task_id
        digest = self._digests.get(tid)
        if digest is None:
            digest = self._digests[tid] = task_digest(task.spec)
        return check_fit(fit, task.spec, digest, self._expected_base_learner(task.spec))

    def _queue_fit(self, task: TaskState, fit: FitRecord) -> Submission:
        refusal = self._mode().fit_refusal()
        if refusal is not None:
            return self._reject('invalid_fit', fit.task_id,
                                f'TaskFit for {fit.task_id!r} refused: {refusal}', 'fit',
                                fit.stamp_ns)
        if task.source == 'demos' or fit.task_id in self._s.pending:
            return self._reject('source_conflict', fit.task_id,
                                f'task {fit.task_id!r} is learned from raw demonstrations '
                                'here; a TaskFit for it is refused (one source per task)',
                                'fit', fit.stamp_ns)
        try:
            self._check_fit(task, fit)
        except FitRejected as exc:
            return self._reject(exc.reason, fit.task_id, exc.message, 'fit', fit.stamp_ns)
        # A fitter refits a task on all its demonstrations, so its fits of a task rest
        # on ever more of them: one on no more than the learner already has (applied
        # or queued) is a repeat (a fitter restarted between publishing a fit and
        # logging that it did) or out of date. Applying it would be a second revisit
        # with the same data (or a worse fit): exactly once, it is refused.
        have = max([task.n_fit if task.source == 'fits' else 0]
                   + [f.n_demos for _, f in self._s.pending_fits if f.task_id == fit.task_id])
        if fit.n_demos <= have:
            return self._reject('stale_fit', fit.task_id,
                                f'TaskFit for {fit.task_id!r} rests on {fit.n_demos} '
                                f'demonstration(s); the learner already has a fit of this '
                                f'task on {have}: a repeat or out of date, not applied '
                                '(a fitter refits a task on all its demonstrations)',
                                'fit', fit.stamp_ns)
        self._s.pending_fits.append((self._next_seq(), fit))
        self._s.fits_accepted += 1
        self.unsaved.dirty = True
        return Submission('accepted', fit.task_id)

    def submit_fit(self, fit: FitRecord) -> Submission:
        """
        Queue a base-learner fit made elsewhere (a ``TaskFit``) for the next :meth:`step`.

        The fit is checked against the task (:func:`~elirl_ros.engine.fits.check_fit`:
        digest of the description, base learner, dimensions, finite values,
        symmetric PSD Hessian); a bad one is rejected with its reason. An accepted
        fit is applied by :meth:`step` as one ELIRL update (spec 2 steps 3-6; a
        later fit of the same task is a revisit), never merged with another, so
        what is learned does not depend on how fits are batched. A fit of a task
        not described yet is held (with the demonstrations, bounded by
        ``config.max_buffered_demos``) until its description arrives.
        """
        if not isinstance(fit, FitRecord):
            raise TypeError(f'fit must be a FitRecord; got {type(fit).__name__}')
        if not fit.task_id:
            return self._reject('empty_task_id', '', 'fit task_id must be non-empty', 'fit',
                                fit.stamp_ns)
        task = self._s.tasks.get(fit.task_id)
        if task is not None:
            return self._queue_fit(task, fit)
        return self._hold(self._s.buffered_fits, fit, 'held fit', 'fit')

    # ---------------------------------------------------------------- the step's side
    def take_pending(self) -> Tuple[List[Tuple[int, str, Any]],
                                    'OrderedDict[str, List[DemoRecord]]']:
        """
        Return the queued work in arrival order and the new demonstrations; empty the queues.

        Each work item is ``(seq, task_id, new demonstrations (list) or a
        FitRecord)``: a task with new demonstrations at the arrival of its first
        one, a received fit at its own arrival. The second value maps each task
        with new demonstrations to them (the order they were first queued in).
        """
        pending, self._s.pending = self._s.pending, OrderedDict()
        fits, self._s.pending_fits = self._s.pending_fits, []
        seqs, self._pending_seq = self._pending_seq, {}
        work: List[Tuple[int, str, Any]] = [(seqs.get(t, 0), t, new)
                                            for t, new in pending.items()]
        work += [(seq, fit.task_id, fit) for seq, fit in fits]
        work.sort(key=lambda w: w[0])
        return work, pending

    def fit_failed(self, task_id: str, item: Any, exc: BaseException) -> None:
        """Count and report a failed fit of ``item`` (new demonstrations or a FitRecord)."""
        received = isinstance(item, FitRecord)
        n = 1 if received else len(item)
        what = 'received fit' if received else f'{n} new demonstration(s)'
        self._s.rejects['fit_failed'] += n
        self._s.last_error = (f'fit_failed: task {task_id!r} with {what}: '
                              f'{type(exc).__name__}: {exc}')
        if received:
            self._rejections.append(Rejection('fit', task_id, 'fit_failed',
                                              self._s.last_error, int(item.stamp_ns)))
        else:
            self._rejections.extend(
                Rejection('demonstration', task_id, 'fit_failed', self._s.last_error,
                          int(d.stamp_ns)) for d in item)
