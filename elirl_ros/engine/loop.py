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

Fits made elsewhere (spec 2 step 2 done by a fitter where the demonstrations
are, :mod:`elirl_ros.engine.fitter`) enter through :meth:`LearnerEngine.submit_fit`:
checked (:func:`elirl_ros.engine.fits.check_fit`), then one ELIRL update each,
in arrival order, never coalesced. A task takes either fits or raw
demonstrations (``source_conflict`` otherwise).

Input: :class:`~elirl_ros.engine.intake.Intake` checks every description,
demonstration and fit and queues it for the next step or rejects it with its reason;
the lifelong learner (:class:`~elirl_ros.core.lifelong.model.LifelongModel`) carries
every mode, so the loop has no mode branches.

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

from collections import OrderedDict
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np

from elirl_ros.core.base import BaseLearner, TaskFit
from elirl_ros.core.lifelong.model import LifelongModel
from elirl_ros.engine.fits import FitRecord, FitRejected, base_learner_name
from elirl_ros.engine.fitter import FitPool
from elirl_ros.engine.intake import MAX_REJECTIONS, Intake, Unsaved
from elirl_ros.engine.journal import Update
from elirl_ros.engine.kinds import Demo, find_kind
from elirl_ros.engine.lifelong import (EngineTaskData, LearnerFactory, LifelongLearner,
                                       default_factory, make_model)
from elirl_ros.engine.records import (
    REJECT_REASONS, DemoRecord, EngineConfig, KnowledgeBaseError, KnowledgeBaseState,
    Rejection, Submission, TaskReward, TaskSpec, TaskSummary, TaskUpdate, UnknownTaskError,
)
from elirl_ros.engine.store import EngineState, KnowledgeBaseStore, TaskState

__all__ = ['LearnerEngine', 'MAX_REJECTIONS']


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
        Makes / loads the lifelong learner; default :class:`ELIRLFactory`, or
        :class:`CrossDomainFactory` when ``config.cross_domain`` (groups of
        different feature dimensions learned together, spec 5).
    fit_workers : int, default 1
        Base-learner fits of the tasks of one step run in this many worker
        processes (:class:`~elirl_ros.engine.fitter.FitPool`) when > 1; the ELIRL
        updates are applied in the same fixed order either way, so the rewards do
        not depend on it (bit for bit). Not a learning parameter (not stored).
    snapshot_every : int, default 1
        With a knowledge base: a full snapshot every this many updates, the
        update log in between (:class:`~elirl_ros.engine.store.KnowledgeBaseStore`);
        1 writes a snapshot on every save.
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
                 fit_workers: int = 1, snapshot_every: int = 1,
                 lock_knowledge_base: bool = False) -> None:
        if config is None:
            config = EngineConfig()
        elif isinstance(config, dict):
            config = EngineConfig.from_dict(config)
        elif not isinstance(config, EngineConfig):
            raise ValueError(f'config must be an EngineConfig or dict; got {config!r}')
        self.config = config
        self._base_learner = base_learner
        self._factory: LearnerFactory = learner_factory or default_factory(config)
        self._model: Optional[LifelongModel] = None
        self._probe: Optional[LifelongModel] = None   # a learner of this mode, no tasks
        self._s = EngineState()
        self._unsaved = Unsaved()          # changes since the last save (the update log)
        self._learners: Dict[int, BaseLearner] = {}
        self._pool = FitPool(fit_workers)  # validates; starts processes on first use only
        self.fit_workers = fit_workers
        self._store: Optional[KnowledgeBaseStore] = None
        self._save_error: Optional[str] = None
        self.save_failures = 0
        if config.knowledge_base is not None:
            store = KnowledgeBaseStore(config.knowledge_base, config, self._factory,
                                       snapshot_every=snapshot_every)
            if lock_knowledge_base:
                store.acquire()
            try:
                if store.exists():
                    self._s, learner = store.load()
                    if learner is not None:
                        self._model = make_model(learner, config)
            except OSError as exc:      # e.g. migrating a legacy knowledge base on a full disk
                store.release()
                raise KnowledgeBaseError(f'knowledge base {store.directory}: '
                                         f'{type(exc).__name__}: {exc}') from None
            except BaseException:
                store.release()
                raise
            self._store = store
        self._in = Intake(config, self._s, self._unsaved, self._mode,
                          self._expected_base_learner)

    def close(self) -> None:
        """Stop the fit workers, fsync the update log (group commit), release the lock."""
        self._pool.close()
        if self._store is not None:
            try:
                self._store.sync()
            except OSError:   # durability only: the records are written (page cache)
                pass
            finally:
                self._store.release()

    @property
    def version(self) -> int:
        """Learner update counter: increments on every update of L (and re-optimisation)."""
        return self._s.version

    @property
    def elirl(self) -> Optional[LifelongLearner]:
        """The underlying lifelong learner (``ELIRL``; None before the first fit)."""
        return self._model.learner if self._model is not None else None

    @property
    def model(self) -> Optional[LifelongModel]:
        """The lifelong learner behind its protocol, with its read-out (None before)."""
        return self._model

    def _mode(self) -> LifelongModel:
        """Return the lifelong learner, or one of its mode with no tasks, to ask about it."""
        if self._model is not None:
            return self._model
        if self._probe is None:
            self._probe = make_model(self._factory.new(self.config), self.config)
        return self._probe

    def _data(self, task: TaskState, demos: Optional[List[Demo]]) -> EngineTaskData:
        """Return the lifelong learner's view of ``task`` (``demos`` None: a received fit)."""
        return EngineTaskData(task, lambda: self._base(task.spec.kind), demos, self._s.tasks)

    # ---------------------------------------------------------------- input
    def submit_task(self, spec: TaskSpec) -> Submission:
        """Register a task description (:meth:`Intake.submit_task`)."""
        return self._in.submit_task(spec)

    def submit_demo(self, demo: DemoRecord) -> Submission:
        """Queue a demonstration for the next :meth:`step` (:meth:`Intake.submit_demo`)."""
        return self._in.submit_demo(demo)

    def submit_fit(self, fit: FitRecord) -> Submission:
        """Queue a fit made elsewhere for the next :meth:`step` (:meth:`Intake.submit_fit`)."""
        return self._in.submit_fit(fit)

    def take_rejections(self) -> List[Rejection]:
        """Return the inputs rejected since the last call and forget them (:class:`Intake`)."""
        return self._in.take_rejections()

    @property
    def n_pending(self) -> int:
        """Demonstrations accepted for described tasks and not yet fitted."""
        return sum(len(v) for v in self._s.pending.values())

    @property
    def n_buffered(self) -> int:
        """Demonstrations held for tasks not yet described."""
        return len(self._s.buffered)

    def _base(self, code: int) -> BaseLearner:
        """Return the base learner of a kind (for its name; fits use :func:`fit_task`)."""
        if self._base_learner is not None:
            return self._base_learner
        if code not in self._learners:
            kind = find_kind(code)
            assert kind is not None
            self._learners[code] = kind.make_learner(self.config)
        return self._learners[code]

    def _expected_base_learner(self, spec: TaskSpec) -> str:
        kind = find_kind(spec.kind)
        assert kind is not None
        return base_learner_name(kind, self.config, self._base(spec.kind))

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

        Received fits (:meth:`submit_fit`) are applied in the same pass, each as
        its own ELIRL update; updates follow arrival order (a task with new
        demonstrations at its first new one). The base-learner fits of the step's
        tasks start first; with ``fit_workers`` > 1 they run in worker processes
        while the updates are applied, each update waiting for its own task's fit
        only (fits and updates overlap; the result does not depend on it).

        A failed fit (base learner or ELIRL error) drops that task's new
        demonstrations (or the received fit) ('fit_failed', ``last_error``) and
        leaves the task and L as they were; other tasks are still processed.

        """
        work, pending = self._in.take_pending()
        local = self._base_fits(pending)
        updates: List[TaskUpdate] = []
        for _, tid, item in work:
            task = self._s.tasks[tid]
            try:
                if isinstance(item, FitRecord):   # checked when it was queued
                    alpha, hessian = item.alpha.copy(), item.hessian_matrix().copy()
                    updates.append(self._update(task, alpha, hessian, item.n_demos,
                                                item.converged, item.nll, 0, None))
                else:
                    demos, result = local[tid]
                    fit = result()
                    if isinstance(fit, BaseException):
                        raise fit
                    updates.append(self._update(
                        task, np.asarray(fit.alpha, dtype=np.float64),
                        np.asarray(fit.hessian, dtype=np.float64), fit.n_demos,
                        fit.converged, fit.nll, fit.iterations, demos, fit=fit))
            except (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError,
                    FitRejected) as exc:
                self._in.fit_failed(tid, item, exc)
        if self._unsaved.dirty or updates:
            self._save()
        return updates

    def _base_fits(self, pending: 'OrderedDict[str, List[DemoRecord]]'
                   ) -> Dict[str, Tuple[List[Demo], Callable[[], Any]]]:
        """Start the fit of every task with new demonstrations (:meth:`FitPool.start`)."""
        jobs = []
        for tid, new in pending.items():
            task = self._s.tasks[tid]
            demos = list(task.demos) + [self._in.validate_demo(task, d) for d in new]
            init = task.alpha if (self.config.warm_start and task.alpha is not None) else None
            jobs.append((tid, demos, (task.spec.kind, task.model, demos, init, self.config,
                                      self._base_learner)))
        return self._pool.start(jobs)

    def _update(self, task: TaskState, alpha: np.ndarray, hessian: np.ndarray, n_demos: int,
                converged: bool, nll: float, iterations: int,
                demos: Optional[List[Demo]], fit: Optional[TaskFit] = None) -> TaskUpdate:
        """
        One ELIRL update (spec 2 steps 3-6) with a task's fit; commit only on success.

        The lifelong learner observes it in its mode
        (:meth:`~elirl_ros.core.lifelong.model.LifelongModel.observe`; ``demos``
        None for a received fit); the fit it observed (``encoding='map'``: the
        MAP refit) is what is stored and logged.
        """
        model = (self._model if self._model is not None
                 else make_model(self._factory.new(self.config), self.config))
        start = fit if fit is not None else TaskFit(
            alpha=alpha, hessian=hessian, n_demos=int(n_demos), nll=float(nll),
            iterations=int(iterations), converged=bool(converged))
        observed, s = model.observe(task.spec.task_id, start, self._data(task, demos))
        alpha = np.asarray(observed.alpha, dtype=np.float64)
        hessian = np.asarray(observed.hessian, dtype=np.float64)
        converged, nll, iterations = observed.converged, observed.nll, observed.iterations
        self._model = model
        new_demos: Dict[str, np.ndarray] = {}
        if demos is not None:
            if self._store is not None:
                kind = find_kind(task.spec.kind)
                assert kind is not None
                new_demos = kind.pack_demos(demos[len(task.demos):])
            task.demos = demos
            task.source = 'demos'
            self._s.fits += 1
        else:
            task.source = 'fits'
        task.alpha = alpha.copy()
        task.n_fit, task.converged = int(n_demos), bool(converged)
        task.nll, task.iterations, task.fitted = float(nll), int(iterations), True
        if self._store is not None:
            self._unsaved.delta.updates.append(Update(
                task.spec.task_id, alpha, hessian, task.n_fit, task.converged, task.nll,
                task.iterations, task.source, new_demos, model.learner.update_note()))
        self._s.version += 1
        self._unsaved.dirty = True
        return TaskUpdate(task.spec.task_id, task.spec.group_id,
                          self._theta(task.spec.task_id, task),
                          np.array(s, dtype=np.float64), alpha.copy(), task.n_fit,
                          self._s.version, task.converged, task.nll)

    def reoptimize(self, progress: Optional[Callable[[int, int], None]] = None) -> None:
        """
        Re-encode every task against the final L ("ELIRL re-optimised", spec 2).

        A, b and L stay untouched; codes (and so theta) change. Bumps the version.
        ``progress(done, total)``, optional, is called after each task's new code
        (the learner's action feedback); an exception it raises (the action's
        cancel) propagates with the engine exactly as before: every code is
        computed before any is stored, and the version, the rewards and the
        knowledge base are left as they were.
        """
        if self._model is None:
            return
        self._model.reencode_all({tid: self._data(t, t.demos)
                                  for tid, t in self._s.tasks.items() if t.fitted}, progress)
        self._unsaved.delta.reencoded = True
        self._s.version += 1
        self._unsaved.dirty = True
        self._save()

    def _save(self) -> None:
        if self._store is not None:
            try:
                self._store.commit(self._s, self.elirl, self._unsaved.delta)
            except OSError as exc:   # full disk, read-only fs, ...: keep state; retry later
                self._save_error = (f'saving the knowledge base {self._store.directory} '
                                    f'failed: {type(exc).__name__}: {exc}')
                self.save_failures += 1
                return
        self._save_error = None
        self._unsaved.clear()

    def save(self) -> bool:
        """
        Save now if anything changed since the last successful save; return success.

        True without persistence or with nothing to save. On failure the state is
        kept and :attr:`save_error` says why.
        """
        if self._store is not None and self._unsaved.dirty:
            self._save()
        return self._save_error is None

    @property
    def save_error(self) -> Optional[str]:
        """Why the last save failed, or None (the last save succeeded / none was tried)."""
        return self._save_error

    @property
    def unsaved(self) -> bool:
        """Whether a persistent engine has state its knowledge base does not hold yet."""
        return self._store is not None and self._unsaved.dirty

    def snapshot(self) -> None:
        """Write a full snapshot of the knowledge base now (no-op without one)."""
        if self._store is not None:
            self._store.save(self._s, self.elirl)
        self._unsaved.clear()

    @property
    def store(self) -> Optional[KnowledgeBaseStore]:
        """Return the :class:`KnowledgeBaseStore`, or None without persistence."""
        return self._store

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
        if not task.fitted or self._model is None or task.alpha is None:
            raise UnknownTaskError(f'task {task_id!r} has no reward estimate yet '
                                   '(no demonstration fitted)')
        theta = self._theta(task_id, task)
        s = np.array(self._model.code(task_id), dtype=np.float64)
        kind = find_kind(task.spec.kind)
        assert kind is not None
        rewards = kind.state_rewards(task.model, theta)
        selection = self._model.learner.selection()
        return TaskReward(task_id, task.spec.group_id, theta, s, task.alpha.copy(),
                          task.n_fit, self._s.version, task.converged, task.nll,
                          np.zeros(0) if rewards is None else rewards,
                          kind.learner_name(self._base(task.spec.kind)),
                          '' if selection is None else str(selection['serving']))

    def _theta(self, task_id: str, task: TaskState) -> np.ndarray:
        """
        Return a task's reward parameters theta_t, ndarray of shape (d,) (a new array).

        The lifelong learner's read-out: ``L s_t``, or with ``support_size > 0``
        the task refitted on the shared support (recomputed only when that support
        or the task's demonstrations changed).
        """
        assert self._model is not None
        return self._model.theta(task_id, self._data(task, task.demos))

    def rewards(self) -> List[TaskReward]:
        """Estimates of every task that has one, in arrival order."""
        return [self.reward(t) for t, task in self._s.tasks.items() if task.fitted]

    def knowledge_base(self) -> KnowledgeBaseState:
        """Return L, the tasks that updated it (arrival order), their codes and the version."""
        elirl = self._model
        if elirl is None or elirl.L is None:
            return KnowledgeBaseState(np.zeros((0, 0)), (), np.zeros((0, 0)), 0,
                                      self._s.version)
        ids = tuple(str(t) for t in elirl.task_ids)   # the engine's ids are str
        L = np.array(elirl.L, dtype=np.float64)
        codes = np.array([elirl.code(t) for t in ids], dtype=np.float64).reshape(
            len(ids), L.shape[1])
        projections = tuple((str(g), np.array(psi, dtype=np.float64))
                            for g, psi in elirl.projections())
        return KnowledgeBaseState(L, ids, codes, int(elirl.n_tasks), self._s.version,
                                  projections)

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
        out: Dict[str, Any] = {
            'tasks': len(s.tasks),
            'tasks_with_reward': sum(t.fitted for t in s.tasks.values()),
            'demos_accepted': s.demos_accepted,
            'demos_pending': self.n_pending,
            'demos_buffered': self.n_buffered,
            'rejects': {r: s.rejects[r] for r in REJECT_REASONS if s.rejects[r]},
            'rejected_total': sum(s.rejects.values()),
            'fits': s.fits,
            'fits_accepted': s.fits_accepted,
            'fits_pending': len(s.pending_fits),
            'fits_buffered': len(s.buffered_fits),
            'version': s.version,
            'last_error': s.last_error,
            # L steps the iterative solver handed to the exact one (ELIRL.solver_stats)
            'solver_fallbacks': _solver_fallbacks(self.elirl),
        }
        # select_configuration: the served configuration and the totals (absent when off)
        model = self._model if self._model is not None else (
            self._mode() if self.config.select_configuration else None)
        selection = model.learner.selection() if model is not None else None
        if selection is not None:
            out['selection'] = selection
        return out


def _solver_fallbacks(learner: Optional[LifelongLearner]) -> int:
    """Return the learner's count of L-step fallbacks to the exact solve (0 if it has none)."""
    stats = getattr(learner, 'solver_stats', None)
    return int(stats()['fallbacks']) if stats is not None else 0
