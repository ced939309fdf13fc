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
* :class:`FitterState` is a :class:`TaskFitter`'s memory on disk (``state_dir``):
  a killed and restarted fitter resumes with every task's demonstrations and
  the last fit it published of each, so its next fit of a task is again made
  from ALL the task's demonstrations (see the class docstring for the format,
  the fsync policy and what a crash at each point loses).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import threading
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.base import BaseLearner, TaskFit
from elirl_ros.engine import journal
from elirl_ros.engine.fits import FitRecord, base_learner_name, task_digest
from elirl_ros.engine.kinds import Demo, find_kind
from elirl_ros.engine.lifelong import default_factory
from elirl_ros.engine.records import (
    REJECT_REASONS, DemoRecord, DemoRejected, EngineConfig, KnowledgeBaseError, Submission,
    TaskSpec,
)
from elirl_ros.engine.store import KnowledgeBaseLockedError, KnowledgeBaseStore

__all__ = ['fit_task', 'FitPool', 'TaskFitter', 'FITTER_REJECT_REASONS', 'FitterState',
           'FitterStateError', 'ResumeReport', 'STATE_LOG_NAME', 'STATE_FORMAT']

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

    def start(self, jobs: Sequence[Tuple[str, Any, Tuple[Any, ...]]]
              ) -> Dict[str, Tuple[Any, Callable[[], Any]]]:
        """
        Start the fit of every job ``(task_id, demos, fit_task arguments)``.

        Returns task_id -> (demos, ``result``): ``result()`` returns the task's
        TaskFit, or the error the fit raised (never raises itself). With more than
        one worker the fits run in the worker processes, submitted in the jobs'
        order, and ``result()`` waits for that one fit only, so the caller can apply
        the first task's ELIRL update while later tasks are still being fitted (the
        updates' order, and so every bit of the result, is that of one worker);
        with one worker each fit runs here, in order, before this returns.
        """
        out: Dict[str, Tuple[Any, Callable[[], Any]]] = {}
        errors = (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError)

        def resolved(value: Any) -> Callable[[], Any]:
            return lambda: value

        def waited(fut: Any) -> Callable[[], Any]:
            def result() -> Any:
                try:
                    return fut.result()
                except errors as exc:   # BrokenProcessPool (a dead worker) is one
                    return exc
                except Exception as exc:  # e.g. unpicklable: that task's fit failed
                    return RuntimeError(f'fit worker: {type(exc).__name__}: {exc}')
            return result
        if self.workers > 1 and jobs:
            for tid, demos, args in jobs:
                out[tid] = (demos, waited(self.submit(*args)))
            return out
        for tid, demos, args in jobs:
            try:
                out[tid] = (demos, resolved(fit_task(*args)))
            except errors as exc:
                out[tid] = (demos, resolved(exc))
        return out

    def close(self) -> None:
        """Stop the workers (waits for running fits)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


#: The fitter state's log inside ``state_dir`` (the records of :mod:`elirl_ros.engine.journal`).
STATE_LOG_NAME = 'fitter-log.bin'
#: ``format`` of the log's first record (the configuration record).
STATE_FORMAT = 'elirl_ros.fitter.state/1'

_RECORD_TYPES = ('config', 'task', 'demo', 'fit', 'published', 'failed')


class FitterStateError(KnowledgeBaseError):
    """
    The fitter's ``state_dir`` is locked, damaged or from another configuration.

    ``pid``: the PID holding the directory's lock (when that is the reason), else None.
    """

    def __init__(self, message: str, pid: Optional[int] = None) -> None:
        super().__init__(message)
        self.pid = pid


@dataclasses.dataclass
class ResumeReport:
    """
    What a :class:`TaskFitter` with a ``state_dir`` found there on start-up.

    ``records``: complete records read; ``tasks``, ``demos``: descriptions and
    demonstrations restored; ``fits``: fits published before the restart (none is
    refitted); ``pending``: restored demonstrations without a published fit (the
    crash came before their fit was published): the next :meth:`TaskFitter.step`
    fits them; ``unconfirmed``: tasks whose fit was written but not confirmed as
    published (the crash came between the two records): refitted and published
    again, perhaps a second time; ``torn_bytes``: length of the cut-short
    last record that was dropped (0: none).
    """

    state_dir: str
    new: bool = True
    records: int = 0
    tasks: int = 0
    demos: int = 0
    fits: int = 0
    pending: int = 0
    unconfirmed: List[str] = dataclasses.field(default_factory=list)
    torn_bytes: int = 0

    def summary(self) -> str:
        """One line for the log."""
        if self.new:
            return f'fitter state {self.state_dir}: new (no earlier state)'
        text = (f'fitter state {self.state_dir}: resumed {self.tasks} task(s), {self.demos} '
                f'demonstration(s), {self.fits} published fit(s) from {self.records} '
                f'record(s); {self.pending} demonstration(s) to fit')
        if self.unconfirmed:
            text += (f'; fit(s) of {self.unconfirmed} not confirmed as published: '
                     'published again')
        if self.torn_bytes:
            text += (f'; dropped a torn last record ({self.torn_bytes} bytes, cut short '
                     'by a crash while it was written)')
        return text


def _spec_record(spec: TaskSpec) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    scalars = spec.scalars()
    return ({'type': 'task', 'spec': scalars},
            {n: np.asarray(getattr(spec, n)) for n in TaskSpec._ARRAYS})


_DEMO_ARRAY_FIELDS = ('states', 'actions', 'state_sequence', 'action_sequence')


def _demo_record(demo: DemoRecord) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    scalars = {f.name: getattr(demo, f.name) for f in dataclasses.fields(demo)
               if f.name not in _DEMO_ARRAY_FIELDS}
    return ({'type': 'demo', 'demo': scalars},
            {n: np.asarray(getattr(demo, n)) for n in _DEMO_ARRAY_FIELDS})


class FitterState:
    """
    A fitter's state on disk: one append-only log of checksummed records in ``directory``.

    The log ``<directory>/fitter-log.bin`` (:data:`STATE_LOG_NAME`) has the
    format of the knowledge base's update log (:mod:`elirl_ros.engine.journal`:
    magic, then records ``magic | length | SHA-256 | body``). Its records, in the
    order the fitter made them:

    * ``config``: first; :data:`STATE_FORMAT` and the base learner's parameters
      (``EngineConfig.learning_params``), which must match on restart;
    * ``task``: a task description it received (an identical re-sent one only once);
    * ``demo``: a demonstration it received (:meth:`TaskFitter.receive`), written
      before it is queued, so before it is validated and fitted;
    * ``fit``: the fit number ``seq`` (1, 2, ... over the fitter's life) of a task
      with ``n_demos`` demonstrations and its alpha (the next fit's warm start),
      written before the fit is published;
    * ``published``: ``seq``, written after the fit was handed to the publisher;
    * ``failed``: a task's new demonstrations whose fit failed (dropped, as live).

    Replaying the records re-submits the descriptions and demonstrations in the
    order they were received (the outcome of each submission is a function of
    that order), applies each published fit to the first ``n_demos`` of its
    task's demonstrations and leaves the rest pending, in the order they were
    queued: exactly the state the live fitter had, whatever the interleaving of
    receptions and fits.

    fsync policy: every record is flushed and fsynced before the call that wrote
    it returns (one ``os.fsync`` per demonstration, two per fit), and the
    directory once when the log is created. Hence, for a crash (SIGKILL, power
    loss) at any point: a demonstration whose record was written is never lost;
    a fit whose ``published`` record was written is never made again; a fit
    written without its ``published`` record is made again and published, so it
    reaches the learner at least once (twice if the crash fell between
    publishing and the ``published`` record). Made again, it is the same fit,
    bit for bit (the base learner is a pure function of the demonstrations and
    the warm start), unless more demonstrations of that task were received while
    it was being published: then it is made from those too. A record cut
    short by the crash is dropped and reported (:attr:`ResumeReport.torn_bytes`);
    a record damaged before the end of the log is an error.

    The directory is guarded by the knowledge base's lock
    (:meth:`elirl_ros.engine.store.KnowledgeBaseStore.acquire`: a writable probe,
    then an ``fcntl.flock`` on ``<directory>/LOCK`` holding the PID, released by
    the kernel when the process dies): a second fitter, or a learner, on the same
    directory gets :class:`FitterStateError` naming the holder's PID.

    Parameters
    ----------
    directory : str or Path
        The state directory (created if missing).
    config : EngineConfig
        The fitter's configuration (its learning parameters are recorded).

    """

    def __init__(self, directory: 'str | Path', config: EngineConfig) -> None:
        self.directory = Path(directory)
        self.path = self.directory / STATE_LOG_NAME
        self.config = config
        self._guard = KnowledgeBaseStore(self.directory, config, default_factory(config))
        self._lock = threading.Lock()

    @property
    def locked(self) -> bool:
        """Whether this process holds the directory's lock."""
        return self._guard.locked

    def _params(self) -> Dict[str, Any]:
        loaded: Dict[str, Any] = json.loads(json.dumps(self.config.learning_params()))
        return loaded

    def open(self) -> Tuple[List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]], ResumeReport]:
        """
        Lock the directory, read the log (dropping a torn last record), check its config.

        Returns
        -------
        records : list of (header, arrays)
            Every record after the ``config`` one, in order.
        report : ResumeReport
            ``new``, ``records`` and ``torn_bytes`` filled in.

        Raises
        ------
        FitterStateError
            The directory is locked by another process (its PID named), cannot be
            written, or holds a damaged log or one from another configuration.

        """
        d = self.directory
        try:
            self._guard.acquire()
        except KnowledgeBaseLockedError as exc:
            who = f'PID {exc.pid}' if exc.pid is not None else 'a process of unknown PID'
            raise FitterStateError(
                f'fitter state_dir {d} is in use by another process ({who} holds '
                f'{self._guard.lock_path}); stop it or use another state_dir', exc.pid) from None
        except KnowledgeBaseError as exc:
            raise FitterStateError(f'fitter state_dir: {exc}') from None
        try:
            return self._read()
        except BaseException:
            self.close()
            raise

    def _read(self) -> Tuple[List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]], ResumeReport]:
        report = ResumeReport(str(self.directory))
        records: List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]] = []
        if self.path.exists():
            try:
                records, valid, torn = journal.read_log(self.path)
            except (journal.LogError, OSError, ValueError, KeyError) as exc:
                raise FitterStateError(f'fitter state {self.path} is damaged: {exc}; move it '
                                       'away to start without state') from None
            size = self.path.stat().st_size
            if torn:
                report.torn_bytes = size - valid
            if valid < len(journal.LOG_MAGIC) or not records:
                self.path.unlink()       # nothing complete: start afresh
            elif torn:
                with open(self.path, 'r+b') as f:
                    f.truncate(valid)
                    f.flush()
                    os.fsync(f.fileno())
        if not records:
            self.append({'type': 'config', 'format': STATE_FORMAT, 'params': self._params()})
            fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            return [], report
        head = records[0][0]
        if head.get('type') != 'config' or head.get('format') != STATE_FORMAT:
            raise FitterStateError(f'fitter state {self.path} does not start with a '
                                   f'{STATE_FORMAT!r} config record (got {head!r})')
        saved, now = head['params'], self._params()
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise FitterStateError(
                f'fitter state {self.path} was made with different parameters {diff} (saved '
                f'{[saved.get(k) for k in diff]}, configured {[now.get(k) for k in diff]}); '
                'use another state_dir or the same parameters')
        for header, _ in records[1:]:
            if header.get('type') not in _RECORD_TYPES:
                raise FitterStateError(f'fitter state {self.path}: unknown record type '
                                       f'{header.get("type")!r}')
        report.new = False
        report.records = len(records)
        return records[1:], report

    def append(self, header: Dict[str, Any],
               arrays: Optional[Dict[str, np.ndarray]] = None) -> None:
        """Append one record and fsync it (see the class docstring); thread-safe."""
        record = journal.encode_record(header, arrays or {})
        with self._lock:
            journal.append_record(self.path, record, fsync=True)

    def close(self) -> None:
        """Release the directory's lock (the log stays)."""
        self._guard.release()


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

    With a ``state_dir`` it keeps what it received on disk (:class:`FitterState`)
    and, made again on the same directory after a crash, resumes: every task's
    description, demonstrations and last published alpha are restored (nothing
    published is refitted; :attr:`resumed` says what was found), and the next
    fit of a task is made from ALL its demonstrations, as if it had never
    stopped. Call :meth:`close` to release the directory.

    Parameters
    ----------
    config : EngineConfig, optional
        The base learner's parameters (must equal the learner's, whose
        ``base_learner`` check refuses fits of another Hessian method).
    fitter_id : str
        Put in every fit (the ``fitter`` node uses its fully qualified name).
    base_learner : BaseLearner, optional
        Overrides the kind's base learner.
    state_dir : str or Path, optional
        Where to keep the state (None: keep none; a restart forgets every task).

    Raises
    ------
    FitterStateError
        ``state_dir`` is locked by another process (its PID named), not writable,
        damaged, or was written with other base-learner parameters.

    """

    def __init__(self, config: Optional[EngineConfig] = None, *, fitter_id: str = '',
                 base_learner: Optional[BaseLearner] = None,
                 state_dir: 'Optional[str | Path]' = None) -> None:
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
        self._state: Optional[FitterState] = None
        self._logged_specs: Dict[str, TaskSpec] = {}
        self._queued_at: Optional[Dict[int, int]] = None   # replay: id(demo) -> record index
        self._replay_index = 0
        #: What ``state_dir`` held at start-up (None without a ``state_dir``).
        self.resumed: Optional[ResumeReport] = None
        if state_dir is not None:
            state = FitterState(state_dir, self.config)
            records, report = state.open()
            try:
                self._replay(records, report)
            except BaseException:
                state.close()
                raise
            self.resumed = report
            self._state = state

    def _log(self, header: Dict[str, Any],
             arrays: Optional[Dict[str, np.ndarray]] = None) -> None:
        if self._state is not None:
            self._state.append(header, arrays)

    def receive(self, item: 'TaskSpec | DemoRecord') -> None:
        """
        Record a description or demonstration as received, before it is submitted.

        With a ``state_dir`` the message is written (and fsynced) to the log; a
        description identical to one already logged is not written again. A node
        that queues messages for a worker calls this as each one arrives and
        later submits it with ``received=True``: a crash while the message waits
        in the queue then loses nothing. Without a ``state_dir`` a no-op.
        Thread-safe with respect to :meth:`step` and itself (not to ``submit_*``
        run concurrently from several threads, which the node does not do).
        """
        if self._state is None:
            return
        if isinstance(item, TaskSpec):
            with self._state._lock:
                known = self._logged_specs.get(item.task_id)
                if known is not None and known == item:
                    return
                self._logged_specs[item.task_id] = item
            self._log(*_spec_record(item))
        elif isinstance(item, DemoRecord):
            self._log(*_demo_record(item))
        else:
            raise TypeError(f'item must be a TaskSpec or DemoRecord; got {type(item).__name__}')

    def _replay(self, records: List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]],
                report: ResumeReport) -> None:
        """Rebuild the state from the log's records (no fit is run)."""
        where = str(report.state_dir)
        intents: Dict[int, Tuple[str, int, np.ndarray]] = {}
        self._queued_at = {}
        for self._replay_index, (header, arrays) in enumerate(records):
            kind = header['type']
            if kind == 'task':
                spec = TaskSpec(**{**header['spec'], **arrays})
                self._logged_specs[spec.task_id] = spec
                if self.submit_task(spec, received=True).status == 'accepted':
                    report.tasks += 1
            elif kind == 'demo':
                if self.submit_demo(DemoRecord(**{**header['demo'], **arrays}),
                                    received=True).accepted:
                    report.demos += 1
            elif kind == 'fit':
                intents[int(header['seq'])] = (str(header['task_id']), int(header['n_demos']),
                                               arrays['alpha'])
            elif kind == 'published':
                seq = int(header['seq'])
                if seq not in intents:
                    raise FitterStateError(f'fitter state {where}: fit {seq} is marked '
                                           'published but was never recorded')
                tid, n_demos, alpha = intents.pop(seq)
                self._restore_fit(tid, n_demos, alpha, where)
                self.fits = max(self.fits, seq)
                report.fits += 1
            elif kind == 'failed':
                self._take_pending(str(header['task_id']), int(header['n_new']), where)
        # what is left pending, in the order the live fitter queued it
        order = self._queued_at
        self._pending = OrderedDict(sorted(self._pending.items(),
                                           key=lambda item: order[id(item[1][0])]))
        self._queued_at = None
        report.unconfirmed = [tid for tid, _, _ in intents.values()]
        report.pending = self.n_pending
        self.rejects = {}          # the earlier run's counters; this run counts afresh
        self.last_error = ''

    def _take_pending(self, tid: str, n: int, where: str) -> List[DemoRecord]:
        """Remove and return the first ``n`` pending demonstrations of ``tid`` (replay)."""
        queued = self._pending.get(tid, [])
        if len(queued) < n:
            raise FitterStateError(f'fitter state {where}: a fit of task {tid!r} took {n} new '
                                   f'demonstration(s); the log holds {len(queued)}')
        taken, rest = queued[:n], queued[n:]
        if rest:
            self._pending[tid] = rest
        else:
            self._pending.pop(tid, None)
        return taken

    def _restore_fit(self, tid: str, n_demos: int, alpha: np.ndarray, where: str) -> None:
        task = self._tasks.get(tid)
        if task is None:
            raise FitterStateError(f'fitter state {where}: a published fit of task {tid!r}, '
                                   'which was never described')
        new = self._take_pending(tid, n_demos - len(task.demos), where)
        kind = find_kind(task.spec.kind)
        assert kind is not None
        demos = list(task.demos) + [kind.validate_demo(task.model, d) for d in new]
        task.demos = demos
        task.alpha = np.asarray(alpha, dtype=np.float64).copy()

    def close(self) -> None:
        """Release ``state_dir`` (a no-op without one); the state stays on disk."""
        if self._state is not None:
            self._state.close()
            self._state = None

    def _reject(self, reason: str, task_id: str, message: str) -> Submission:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1
        self.last_error = f'{reason}: {message}'
        return Submission('rejected', task_id, reason, message)

    @property
    def n_pending(self) -> int:
        """Demonstrations of described tasks not yet fitted."""
        return sum(len(v) for v in self._pending.values())

    def submit_task(self, spec: TaskSpec, *, received: bool = False) -> Submission:
        """
        Register a task description (releases its buffered demonstrations).

        ``received``: it was already recorded by :meth:`receive` (else it is now).
        """
        if not isinstance(spec, TaskSpec):
            raise TypeError(f'spec must be a TaskSpec; got {type(spec).__name__}')
        if not received:
            self.receive(spec)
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
        if self._queued_at is not None:
            self._queued_at[id(demo)] = self._replay_index
        return Submission('accepted', demo.task_id)

    def submit_demo(self, demo: DemoRecord, *, received: bool = False) -> Submission:
        """
        Queue a demonstration for the next :meth:`step` (buffered if its task is unknown).

        ``received``: it was already recorded by :meth:`receive` (else it is now).
        """
        if not isinstance(demo, DemoRecord):
            raise TypeError(f'demo must be a DemoRecord; got {type(demo).__name__}')
        if not received:
            self.receive(demo)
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

    def step(self, publish: Optional[Callable[[FitRecord], None]] = None) -> List[FitRecord]:
        """
        Refit every task with new demonstrations once; return their fits in order.

        A failed fit drops that task's new demonstrations (``fit_failed``).

        Parameters
        ----------
        publish : callable, optional
            Called with each fit as soon as it is made. With a ``state_dir`` the
            fit is recorded before the call and confirmed after it, so a crash
            never loses a fit handed to ``publish`` (:class:`FitterState`);
            without ``publish`` a fit is confirmed when it is made, before the
            caller sees it.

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
                self._log({'type': 'failed', 'task_id': tid, 'n_new': len(new)})
                continue
            task.demos = demos
            task.alpha = np.asarray(fit.alpha, dtype=np.float64).copy()
            self.fits += 1
            self._log({'type': 'fit', 'seq': self.fits, 'task_id': tid, 'n_demos': len(demos)},
                      {'alpha': task.alpha})
            record = FitRecord(
                task_id=tid, group_id=task.spec.group_id,
                base_learner=self._names.setdefault(
                    task.spec.kind, base_learner_name(kind, self.config, self._base_learner)),
                alpha=task.alpha, hessian=np.asarray(fit.hessian, np.float64).reshape(-1),
                n_demos=int(fit.n_demos), nll=float(fit.nll), converged=bool(fit.converged),
                fitter_id=self.fitter_id, task_digest=task.digest)
            if publish is not None:
                publish(record)
            self._log({'type': 'published', 'seq': self.fits})
            out.append(record)
        return out

    def stats(self) -> Dict[str, Any]:
        """Counters for diagnostics."""
        return {'tasks': len(self._tasks), 'fits': self.fits,
                'demos_pending': self.n_pending, 'demos_buffered': len(self._buffered),
                'rejects': dict(self.rejects), 'rejected_total': sum(self.rejects.values()),
                'last_error': self.last_error}
