"""
Base-learner fits away from the lifelong learner: one function, a pool, a fitter (ROS-free).

* :func:`fit_task` runs the base learner of a task's kind on its demonstrations
  (spec 2 step 2; MaxEnt IRL, spec 3, for discrete tasks). It is a pure function
  of its arguments (the base learners draw their randomness from the config's
  seed on every call), so where it runs -- in the engine, in a worker process,
  on a robot -- does not change its result, bit for bit, given one BLAS thread.
* :class:`FitPool` runs :func:`fit_task` for several tasks at once in worker
  processes (``concurrent.futures.ProcessPoolExecutor`` with a ``forkserver``
  context where the platform has one, else ``spawn``: never ``fork``, the node
  has threads; one BLAS thread per worker). The engine uses it for
  ``fit_workers > 1`` and applies the ELIRL updates itself, in arrival order.
* :class:`TaskFitter` is what the ``fitter`` executable holds: it hears task
  descriptions and demonstrations, refits each task with new demonstrations on
  ALL its demonstrations (warm started, like the learner engine) and returns a
  :class:`~elirl_ros.engine.fits.FitRecord` per refit task, for the learner's
  :meth:`~elirl_ros.engine.loop.LearnerEngine.submit_fit`. With the same
  config and the same processing rule (one :meth:`TaskFitter.step` after every
  message) a learner fed its fits learns exactly what a learner fed the
  demonstrations learns.
"""

from __future__ import annotations

import multiprocessing
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from elirl_ros.core.base import BaseLearner, TaskFit
from elirl_ros.engine.fits import FitRecord, base_learner_name, task_digest
from elirl_ros.engine.kinds import Demo, find_kind
from elirl_ros.engine.records import (
    REJECT_REASONS, DemoRecord, DemoRejected, EngineConfig, Submission, TaskSpec,
)

__all__ = ['fit_task', 'FitPool', 'TaskFitter', 'FITTER_REJECT_REASONS']

#: Reasons :class:`TaskFitter` rejects a message for (a subset of the engine's).
FITTER_REJECT_REASONS = tuple(r for r in REJECT_REASONS if r in (
    'empty_task_id', 'unsupported_kind', 'invalid_task', 'conflicting_task', 'kind_mismatch',
    'invalid_demo', 'buffer_overflow', 'fit_failed'))

#: Base learners made in this process, per (kind code, config): a worker process
#: builds each once.
_LEARNERS: Dict[Any, BaseLearner] = {}


def fit_task(kind_code: int, model: Any, demos: Sequence[Demo], init: Optional[np.ndarray],
             config: EngineConfig, base_learner: Optional[BaseLearner] = None) -> TaskFit:
    """
    Fit one task: ``base_learner.fit(model, demos, init)`` (spec 2 step 2).

    Parameters
    ----------
    kind_code : int
        ``TaskSpec.kind``; its kind makes the base learner from ``config`` when
        ``base_learner`` is None.
    model : object
        The task model its kind built (a ``TabularMDP`` for discrete tasks).
    demos : sequence of (states, actions)
        ALL the task's validated demonstrations.
    init : ndarray of shape (d,) or None
        Warm start (the task's previous alpha).
    config : EngineConfig
        The base learner's parameters.
    base_learner : BaseLearner, optional
        Used instead of the kind's own.

    Returns
    -------
    TaskFit
        ``alpha`` (d,), per-demonstration ``hessian`` (d, d), ``n_demos``, ...

    Raises
    ------
    ValueError
        If the fit returned non-finite alpha or Hessian (or the base learner raised).

    """
    learner = base_learner
    if learner is None:
        key = (int(kind_code), config)
        learner = _LEARNERS.get(key)
        if learner is None:
            kind = find_kind(kind_code)
            if kind is None:
                raise ValueError(f'kind={kind_code} is not registered')
            learner = _LEARNERS[key] = kind.make_learner(config)
    fit = learner.fit(model, list(demos), init=init)
    if not (np.all(np.isfinite(fit.alpha)) and np.all(np.isfinite(fit.hessian))):
        raise ValueError('base learner returned non-finite alpha or Hessian')
    return fit


def _worker_init() -> None:
    from elirl_ros.blas import hold_blas_threads
    from elirl_ros.engine.kinds import registered_kinds
    hold_blas_threads()  # the rule of the parent: one thread unless set (elirl_ros.blas)
    # Import every kind's learning code now, not during the first timed fit.
    for code in registered_kinds():
        kind = find_kind(code)
        if kind is not None:
            kind.make_learner(EngineConfig())


class FitPool:
    """
    Worker processes for :func:`fit_task` (``workers`` of them, started on first use).

    Parameters
    ----------
    workers : int
        Number of processes (>= 1).

    """

    def __init__(self, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f'fit_workers must be an integer >= 1; got fit_workers={workers!r}')
        self.workers = workers
        self._pool: Optional[ProcessPoolExecutor] = None

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context('forkserver' if 'forkserver' in methods
                                              else 'spawn')
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx,
                                             initializer=_worker_init)
        return self._pool

    def submit(self, *args: Any) -> 'Future[TaskFit]':
        """Run :func:`fit_task` ``(*args)`` in a worker; return its future."""
        return self._executor().submit(fit_task, *args)

    def close(self) -> None:
        """Stop the workers (waits for running fits)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class _FitterTask:
    __slots__ = ('spec', 'model', 'digest', 'demos', 'alpha')

    def __init__(self, spec: TaskSpec, model: Any) -> None:
        self.spec = spec
        self.model = model
        self.digest = task_digest(spec)
        self.demos: List[Demo] = []
        self.alpha: Optional[np.ndarray] = None


class TaskFitter:
    """
    Fits tasks from their demonstrations and returns :class:`FitRecord` s (no ELIRL).

    Same rules as :class:`~elirl_ros.engine.loop.LearnerEngine` for what it
    hears: a re-sent identical description is a no-op, a different one is
    rejected; demonstrations of a task not yet described are buffered (bounded by
    ``config.max_buffered_demos``); :meth:`step` refits each task with new
    demonstrations once, tasks in the order of their first new demonstration.

    Parameters
    ----------
    config : EngineConfig, optional
        The base learner's parameters (must equal the learner's, whose
        ``base_learner`` check refuses fits of another Hessian method).
    fitter_id : str
        Put in every fit (the ``fitter`` node uses its fully qualified name).
    base_learner : BaseLearner, optional
        Overrides the kind's base learner.

    """

    def __init__(self, config: Optional[EngineConfig] = None, *, fitter_id: str = '',
                 base_learner: Optional[BaseLearner] = None) -> None:
        self.config = config if config is not None else EngineConfig()
        if not isinstance(self.config, EngineConfig):
            raise ValueError(f'config must be an EngineConfig; got {self.config!r}')
        self.fitter_id = str(fitter_id)
        self._base_learner = base_learner
        self._tasks: 'OrderedDict[str, _FitterTask]' = OrderedDict()
        self._pending: 'OrderedDict[str, List[DemoRecord]]' = OrderedDict()
        self._buffered: List[DemoRecord] = []
        self._names: Dict[int, str] = {}
        self.rejects: Dict[str, int] = {}
        self.fits = 0
        self.last_error = ''

    def _reject(self, reason: str, task_id: str, message: str) -> Submission:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1
        self.last_error = f'{reason}: {message}'
        return Submission('rejected', task_id, reason, message)

    @property
    def n_pending(self) -> int:
        """Demonstrations of described tasks not yet fitted."""
        return sum(len(v) for v in self._pending.values())

    def submit_task(self, spec: TaskSpec) -> Submission:
        """Register a task description (releases its buffered demonstrations)."""
        if not isinstance(spec, TaskSpec):
            raise TypeError(f'spec must be a TaskSpec; got {type(spec).__name__}')
        tid = spec.task_id
        if not tid:
            return self._reject('empty_task_id', tid, 'task_id must be non-empty')
        known = self._tasks.get(tid)
        if known is not None:
            if known.spec == spec:
                return Submission('duplicate', tid)
            return self._reject('conflicting_task', tid,
                                f'task {tid!r} was already described differently (fields '
                                f'{known.spec.differences(spec)} differ)')
        kind = find_kind(spec.kind)
        if kind is None:
            return self._reject('unsupported_kind', tid, f'task {tid!r} has kind={spec.kind}; '
                                'no registered task kind')
        try:
            self._tasks[tid] = _FitterTask(spec, kind.build_model(spec))
        except ValueError as exc:
            return self._reject('invalid_task', tid, f'task {tid!r}: {exc}')
        mine = [d for d in self._buffered if d.task_id == tid]
        self._buffered = [d for d in self._buffered if d.task_id != tid]
        for demo in mine:
            self._queue(self._tasks[tid], demo)
        return Submission('accepted', tid)

    def _queue(self, task: _FitterTask, demo: DemoRecord) -> Submission:
        if demo.kind != task.spec.kind:
            return self._reject('kind_mismatch', demo.task_id,
                                f'demonstration for {demo.task_id!r} has kind={demo.kind}; '
                                f'its task has kind={task.spec.kind}')
        kind = find_kind(task.spec.kind)
        assert kind is not None
        try:
            kind.validate_demo(task.model, demo)
        except DemoRejected as exc:
            return self._reject(exc.reason, demo.task_id, exc.message)
        self._pending.setdefault(demo.task_id, []).append(demo)
        return Submission('accepted', demo.task_id)

    def submit_demo(self, demo: DemoRecord) -> Submission:
        """Queue a demonstration for the next :meth:`step` (buffered if its task is unknown)."""
        if not isinstance(demo, DemoRecord):
            raise TypeError(f'demo must be a DemoRecord; got {type(demo).__name__}')
        if not demo.task_id:
            return self._reject('empty_task_id', '', 'demonstration task_id must be non-empty')
        task = self._tasks.get(demo.task_id)
        if task is not None:
            return self._queue(task, demo)
        self._buffered.append(demo)
        limit = self.config.max_buffered_demos
        while len(self._buffered) > limit:
            old = self._buffered.pop(0)
            sub = self._reject('buffer_overflow', old.task_id,
                               f'dropped the oldest buffered demonstration (task '
                               f'{old.task_id!r}): more than {limit} buffered')
            if old is demo:
                return sub
        return Submission('buffered', demo.task_id)

    def step(self) -> List[FitRecord]:
        """
        Refit every task with new demonstrations once; return their fits in order.

        A failed fit drops that task's new demonstrations (``fit_failed``).
        """
        pending, self._pending = self._pending, OrderedDict()
        out: List[FitRecord] = []
        for tid, new in pending.items():
            task = self._tasks[tid]
            kind = find_kind(task.spec.kind)
            assert kind is not None
            demos = list(task.demos) + [kind.validate_demo(task.model, d) for d in new]
            init = task.alpha if (self.config.warm_start and task.alpha is not None) else None
            try:
                fit = fit_task(task.spec.kind, task.model, demos, init, self.config,
                               self._base_learner)
            except (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError) as exc:
                self._reject('fit_failed', tid, f'task {tid!r} with {len(new)} new '
                             f'demonstration(s): {type(exc).__name__}: {exc}')
                continue
            task.demos = demos
            task.alpha = np.asarray(fit.alpha, dtype=np.float64).copy()
            self.fits += 1
            out.append(FitRecord(
                task_id=tid, group_id=task.spec.group_id,
                base_learner=self._names.setdefault(
                    task.spec.kind, base_learner_name(kind, self.config, self._base_learner)),
                alpha=task.alpha, hessian=np.asarray(fit.hessian, np.float64).reshape(-1),
                n_demos=int(fit.n_demos), nll=float(fit.nll), converged=bool(fit.converged),
                fitter_id=self.fitter_id, task_digest=task.digest))
        return out

    def stats(self) -> Dict[str, Any]:
        """Counters for diagnostics."""
        return {'tasks': len(self._tasks), 'fits': self.fits,
                'demos_pending': self.n_pending, 'demos_buffered': len(self._buffered),
                'rejects': dict(self.rejects), 'rejected_total': sum(self.rejects.values()),
                'last_error': self.last_error}
