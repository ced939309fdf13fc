"""
The lifelong learner engine: the one place ELIRL's online loop lives (ROS-free).

The ROS node and the offline bag learner (``python -m elirl_ros.bag learn``) are
thin adapters: they convert messages to :class:`TaskSpec` / :class:`DemoRecord`
(:mod:`elirl_ros.convert`) and drive a :class:`LearnerEngine`.

Per-task update (spec section 2): when a task has new demonstrations, the base
learner (MaxEnt IRL, spec 3) is fitted on ALL the task's demonstrations, warm
started from its previous alpha; ``ELIRL.observe`` then encodes the task and
updates L (a revisit replaces the task's earlier contribution).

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
after every step that changed state and loads on construction. Each save writes
a new generation (ELIRL's own file via ``ELIRL.save`` and the engine's state
file: task descriptions, stored demonstrations, per-task statistics, buffered
demonstrations, counters) and then atomically replaces ``MANIFEST.json``, which
names both files with their SHA-256; a crash at any point leaves the previous
generation loadable. A restart resumes with the same L, tasks, codes and
statistics, and a revisit after the restart behaves as without it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import numbers
from collections import OrderedDict, Counter
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.io import atomic_write

__all__ = [
    'KIND_DISCRETE', 'KIND_CONTINUOUS', 'EngineConfig', 'TaskSpec', 'DemoRecord',
    'Submission', 'TaskUpdate', 'TaskReward', 'TaskSummary', 'KnowledgeBaseState',
    'LearnerEngine',
    'KnowledgeBaseError', 'UnknownTaskError', 'REJECT_REASONS',
]

KIND_DISCRETE = 0
KIND_CONTINUOUS = 1

#: Every reason a submission or a fit can be rejected for (keys of ``stats()['rejects']``).
REJECT_REASONS = (
    'empty_task_id',       # task_id is ''
    'unsupported_kind',    # kind not in {0, 1}, or continuous (AME-IRL not available yet)
    'invalid_task',        # sizes, feature length, non-finite values, bad transitions
    'conflicting_task',    # a re-sent description that differs from the first one
    'group_dim_mismatch',  # feature_dim differs from the group's
    'feature_dim_mismatch',  # feature_dim differs from L's rows (cross-domain not enabled)
    'kind_mismatch',       # demonstration kind differs from its task's
    'invalid_demo',        # indices out of range, unequal lengths, empty, too long
    'buffer_overflow',     # oldest buffered demo (for an undescribed task) dropped
    'fit_failed',          # base learner or ELIRL update raised; the demos are dropped
)

_FORMAT = 'elirl_ros.engine/1'


class KnowledgeBaseError(ValueError):
    """The knowledge base on disk is missing pieces, corrupt, or from another config."""


class UnknownTaskError(KeyError):
    """The task is unknown or has no reward estimate yet."""

    def __str__(self):  # KeyError quotes its argument; keep messages readable
        return str(self.args[0]) if self.args else ''


# --------------------------------------------------------------------------- config

@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """
    Hyper-parameters of the engine, ELIRL and the base learner.

    Parameters
    ----------
    k, mu, lam : int, float, float
        ELIRL latent dimension, lasso weight and ridge weight on L (spec 1). The
        per-demonstration Hessian scale (spec 1) sets their meaning.
    seed : int
        Seed of ELIRL's generator (L initialisation, column re-initialisation).
    init_with_first_k : bool
        One-hot codes for the first k tasks (spec 2, *orig*).
    hessian : {'exact', 'covariance', 'sampled', 'identity'}
        Base-learner Hessian (spec 3.3). Default ``'covariance'``: with the
        ``exact`` Hessian ELIRL's shared basis does not transfer (its rewards are
        worse than single-task MaxEnt IRL's on every benchmark we ran), with the
        closed-form covariance it does; see ``results/README.md``.
    l2, tol, max_iter : float, float, int
        MaxEnt IRL L2 prior weight, relative tolerance, L-BFGS iteration cap.
    vi_tol : float, optional
        Soft value-iteration tolerance (None: MaxEnt IRL's default).
    n_sampled : int, optional
        Rollouts for ``hessian='sampled'``.
    warm_start : bool
        Start each refit from the task's previous alpha.
    max_buffered_demos : int
        Bound on demonstrations held for tasks not yet described; on overflow
        the oldest is dropped (counted as ``buffer_overflow``).
    knowledge_base : str, optional
        Directory to persist to / resume from.

    """

    k: int = 5
    mu: float = 1.0
    lam: float = 1e-2
    seed: int = 0
    init_with_first_k: bool = True
    hessian: str = 'covariance'
    l2: float = 1e-2
    tol: float = 1e-9
    max_iter: int = 500
    vi_tol: Optional[float] = None
    n_sampled: Optional[int] = None
    warm_start: bool = True
    max_buffered_demos: int = 1000
    knowledge_base: Optional[str] = None

    def __post_init__(self):
        def integer(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < lo:
                raise ValueError(f'{name} must be an integer >= {lo}; got {name}={v!r}')

        def real(name, lo, strict):
            v = getattr(self, name)
            ok = (not isinstance(v, bool) and isinstance(v, numbers.Real)
                  and math.isfinite(v) and (v > lo if strict else v >= lo))
            if not ok:
                op = '>' if strict else '>='
                raise ValueError(f'{name} must be a finite number {op} {lo}; got {name}={v!r}')

        integer('k', 1)
        integer('seed', 0)
        integer('max_iter', 1)
        integer('max_buffered_demos', 0)
        real('mu', 0, False)
        real('lam', 0, True)
        real('l2', 0, False)
        real('tol', 0, True)
        if self.vi_tol is not None:
            real('vi_tol', 0, True)
        if self.n_sampled is not None:
            integer('n_sampled', 1)
        if self.hessian not in ('exact', 'covariance', 'sampled', 'identity'):
            raise ValueError(
                "hessian must be one of 'exact', 'covariance', 'sampled', 'identity'; "
                f'got hessian={self.hessian!r}')

    @classmethod
    def from_dict(cls, values: Dict[str, Any]) -> 'EngineConfig':
        """Build from a mapping (e.g. a YAML file); unknown keys are an error."""
        if values is None:
            return cls()
        if not isinstance(values, dict):
            raise ValueError(f'config must be a mapping; got {type(values).__name__}')
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f'unknown config keys {unknown}; expected some of {sorted(names)}')
        values = dict(values)
        for key in ('mu', 'lam', 'l2', 'tol', 'vi_tol'):
            # YAML 1.1 (PyYAML) reads "1e-2" as a string; accept numeric strings.
            if isinstance(values.get(key), str):
                try:
                    values[key] = float(values[key])
                except ValueError:
                    pass
        return cls(**values)

    def learning_params(self) -> Dict[str, Any]:
        """Return the parameters that determine what is learned (checked on resume)."""
        d = dataclasses.asdict(self)
        for key in ('knowledge_base', 'max_buffered_demos'):
            d.pop(key)
        return d


# --------------------------------------------------------------------------- records

def _array(values, dtype) -> np.ndarray:
    arr = np.array(values if values is not None else [], dtype=dtype, copy=True).reshape(-1)
    arr.setflags(write=False)
    return arr


def _int_array(values, name: str) -> np.ndarray:
    arr = np.asarray(values if values is not None else [])
    if arr.size and (arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer)):
        if np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) \
                and np.all(arr == np.round(arr)):
            pass
        else:
            raise ValueError(f'{name} must hold integers; got dtype {arr.dtype}')
    return _array(arr, np.int64)


@dataclasses.dataclass(frozen=True, eq=False)
class TaskSpec:
    """
    A task description, mirroring ``elirl_msgs/TaskDescription`` (header excluded).

    Arrays are flat, as in the message: ``features`` has shape (S * d,) row-major,
    ``transition_rows/cols/probs`` shape (nnz,). Equality compares every field
    exactly (arrays element-wise), so a re-sent identical description is equal.
    """

    task_id: str
    kind: int = KIND_DISCRETE
    group_id: str = ''
    num_states: int = 0
    num_actions: int = 0
    feature_dim: int = 0
    features: np.ndarray = ()
    transition_rows: np.ndarray = ()
    transition_cols: np.ndarray = ()
    transition_probs: np.ndarray = ()
    discount: float = 0.0
    horizon: int = 0
    state_dim: int = 0
    action_dim: int = 0
    dynamics: str = ''
    dynamics_params: np.ndarray = ()
    feature_family: str = ''
    feature_params: np.ndarray = ()

    _ARRAYS = ('features', 'transition_rows', 'transition_cols', 'transition_probs',
               'dynamics_params', 'feature_params')

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, 'task_id', str(self.task_id))
        set_(self, 'group_id', str(self.group_id))
        set_(self, 'dynamics', str(self.dynamics))
        set_(self, 'feature_family', str(self.feature_family))
        for name in ('kind', 'num_states', 'num_actions', 'feature_dim', 'horizon',
                     'state_dim', 'action_dim'):
            set_(self, name, int(getattr(self, name)))
        set_(self, 'discount', float(self.discount))
        for name in ('features', 'transition_probs', 'dynamics_params', 'feature_params'):
            set_(self, name, _array(getattr(self, name), np.float64))
        for name in ('transition_rows', 'transition_cols'):
            set_(self, name, _int_array(getattr(self, name), name))

    def __eq__(self, other):
        if not isinstance(other, TaskSpec):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None

    def differences(self, other: 'TaskSpec') -> List[str]:
        """Names of the fields that differ from ``other``."""
        out = []
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b):
                    out.append(f.name)
            elif a != b:
                out.append(f.name)
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class DemoRecord:
    """
    One demonstration, mirroring ``elirl_msgs/Demonstration``.

    ``states``/``actions`` (discrete) have shape (T,); ``state_sequence`` /
    ``action_sequence`` (continuous) are flat (T * dim,). ``stamp_ns`` is kept for
    the record only; it never influences learning.
    """

    task_id: str
    kind: int = KIND_DISCRETE
    states: np.ndarray = ()
    actions: np.ndarray = ()
    state_dim: int = 0
    action_dim: int = 0
    state_sequence: np.ndarray = ()
    action_sequence: np.ndarray = ()
    stamp_ns: int = 0

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, 'task_id', str(self.task_id))
        for name in ('kind', 'state_dim', 'action_dim', 'stamp_ns'):
            set_(self, name, int(getattr(self, name)))
        set_(self, 'states', _int_array(self.states, 'states'))
        set_(self, 'actions', _int_array(self.actions, 'actions'))
        set_(self, 'state_sequence', _array(self.state_sequence, np.float64))
        set_(self, 'action_sequence', _array(self.action_sequence, np.float64))


class Submission(NamedTuple):
    """
    Outcome of submitting a message.

    ``status`` is 'accepted', 'buffered' (demo for an undescribed task),
    'duplicate' (identical re-sent description; no-op) or 'rejected'
    (``reason`` from :data:`REJECT_REASONS`, ``message`` says why).
    """

    status: str
    task_id: str
    reason: str = ''
    message: str = ''

    @property
    def accepted(self) -> bool:
        """True unless rejected."""
        return self.status != 'rejected'


class TaskUpdate(NamedTuple):
    """
    A task refit by :meth:`LearnerEngine.step`.

    ``theta`` (d,) = L s with L after this update; ``s`` (k,); ``alpha`` (d,).
    """

    task_id: str
    group_id: str
    theta: np.ndarray
    s: np.ndarray
    alpha: np.ndarray
    n_demos: int
    version: int
    converged: bool
    nll: float


class TaskReward(NamedTuple):
    """
    A task's current reward estimate (what GetTaskReward returns).

    ``state_rewards`` has shape (S,) = F theta for discrete tasks, else (0,).
    """

    task_id: str
    group_id: str
    theta: np.ndarray
    s: np.ndarray
    alpha: np.ndarray
    n_demos: int
    version: int
    converged: bool
    nll: float
    state_rewards: np.ndarray


class KnowledgeBaseState(NamedTuple):
    """
    The shared knowledge (what the KnowledgeBase message carries).

    ``L`` has shape (d, k) (empty (0, 0) before the first fit); ``codes`` shape
    (len(task_ids), k), row i the code of ``task_ids[i]``.
    """

    L: np.ndarray
    task_ids: Tuple[str, ...]
    codes: np.ndarray
    n_tasks_trained: int
    version: int


class TaskSummary(NamedTuple):
    """One row of :meth:`LearnerEngine.list_tasks`."""

    task_id: str
    group_id: str
    n_demos: int
    has_reward: bool


class _Task:
    """Engine-side state of one described task."""

    __slots__ = ('spec', 'mdp', 'demos', 'alpha', 'n_fit', 'converged', 'nll',
                 'iterations', 'fitted')

    def __init__(self, spec: TaskSpec, mdp):
        self.spec = spec
        self.mdp = mdp
        self.demos: List[Tuple[np.ndarray, np.ndarray]] = []
        self.alpha: Optional[np.ndarray] = None
        self.n_fit = 0
        self.converged = False
        self.nll = float('nan')
        self.iterations = 0
        self.fitted = False


# --------------------------------------------------------------------------- engine

class LearnerEngine:
    """
    Online ELIRL over a stream of task descriptions and demonstrations.

    Parameters
    ----------
    config : EngineConfig or dict, optional
    base_learner : object, optional
        Anything with ``fit(mdp, demos, init=None) -> TaskFit``; default
        ``MaxEntIRL`` built from the config.

    Notes
    -----
    Not thread-safe: one thread (the node's worker) must own the engine.

    """

    def __init__(self, config=None, *, base_learner=None):
        if config is None:
            config = EngineConfig()
        elif isinstance(config, dict):
            config = EngineConfig.from_dict(config)
        elif not isinstance(config, EngineConfig):
            raise ValueError(f'config must be an EngineConfig or dict; got {config!r}')
        self.config = config
        self._base_learner = base_learner
        self._elirl = None
        self._tasks: 'OrderedDict[str, _Task]' = OrderedDict()
        self._groups: Dict[str, int] = {}
        self._pending: 'OrderedDict[str, List[DemoRecord]]' = OrderedDict()
        self._buffered: List[DemoRecord] = []
        self._version = 0
        self._fits = 0
        self._demos_accepted = 0
        self._rejects: Counter = Counter()
        self._last_error = ''
        self._dirty = False
        self._generation = 0
        self._task_files: Dict[str, Tuple[str, str]] = {}
        if config.knowledge_base is not None:
            self._kb = Path(config.knowledge_base)
            if (self._kb / 'MANIFEST.json').exists():
                self._load()
        else:
            self._kb = None

    # ---------------------------------------------------------------- helpers
    def _learner(self):
        if self._base_learner is None:
            from elirl_ros.core.maxent import MaxEntIRL
            kwargs = dict(hessian=self.config.hessian, l2=self.config.l2,
                          tol=self.config.tol, max_iter=self.config.max_iter,
                          n_sampled=self.config.n_sampled, seed=self.config.seed)
            if self.config.vi_tol is not None:
                kwargs['vi_tol'] = self.config.vi_tol
            self._base_learner = MaxEntIRL(**kwargs)
        return self._base_learner

    def _new_elirl(self):
        from elirl_ros.core.elirl import ELIRL
        c = self.config
        return ELIRL(k=c.k, mu=c.mu, lam=c.lam, seed=c.seed,
                     init_with_first_k=c.init_with_first_k)

    def _reject(self, reason: str, task_id: str, message: str) -> Submission:
        assert reason in REJECT_REASONS, reason
        self._rejects[reason] += 1
        self._last_error = f'{reason}: {message}'
        return Submission('rejected', task_id, reason, message)

    @property
    def version(self) -> int:
        """Learner update counter: increments on every update of L (and re-optimisation)."""
        return self._version

    @property
    def elirl(self):
        """The underlying ``ELIRL`` model (None before the first fit)."""
        return self._elirl

    # ---------------------------------------------------------------- tasks
    def _build_mdp(self, spec: TaskSpec):
        from elirl_ros.core.mdp import TabularMDP
        S, A, d = spec.num_states, spec.num_actions, spec.feature_dim
        if S < 1 or A < 1 or d < 1:
            raise ValueError(
                f'num_states, num_actions and feature_dim must be >= 1; got '
                f'{S}, {A} and {d}')
        if spec.features.size != S * d:
            raise ValueError(
                f'features must have num_states * feature_dim = {S} * {d} = {S * d} '
                f'entries; got {spec.features.size}')
        if not np.all(np.isfinite(spec.features)):
            raise ValueError('features must be finite; got NaN or inf')
        if not np.all(np.isfinite(spec.transition_probs)):
            raise ValueError('transition_probs must be finite; got NaN or inf')
        has_discount = spec.discount != 0.0
        has_horizon = spec.horizon != 0
        if has_discount == has_horizon:
            raise ValueError(
                'exactly one of discount (0 < discount < 1) and horizon (>= 1) must be set; '
                f'got discount={spec.discount!r}, horizon={spec.horizon!r}')
        return TabularMDP.from_triples(
            S, A, spec.transition_rows, spec.transition_cols, spec.transition_probs,
            spec.features.reshape(S, d),
            discount=spec.discount if has_discount else None,
            horizon=spec.horizon if has_horizon else None)

    def submit_task(self, spec: TaskSpec) -> Submission:
        """
        Register a task description.

        A re-sent identical description is a no-op ('duplicate'); a different
        one for a known task id is rejected ('conflicting_task'). Demonstrations
        buffered for the task are validated and queued for the next step.
        """
        if not isinstance(spec, TaskSpec):
            raise TypeError(f'spec must be a TaskSpec; got {type(spec).__name__}')
        tid = spec.task_id
        if not tid:
            return self._reject('empty_task_id', tid, 'task_id must be non-empty')
        known = self._tasks.get(tid)
        if known is not None:
            if known.spec == spec:
                return Submission('duplicate', tid)
            return self._reject(
                'conflicting_task', tid,
                f'task {tid!r} was already described differently (fields '
                f'{known.spec.differences(spec)} differ); a re-sent description must be '
                'identical')
        if spec.kind == KIND_CONTINUOUS:
            return self._reject(
                'unsupported_kind', tid,
                f'task {tid!r} is continuous (kind=1): the AME-IRL base learner is not '
                'available yet')
        if spec.kind != KIND_DISCRETE:
            return self._reject(
                'unsupported_kind', tid,
                f'task {tid!r} has kind={spec.kind}; expected 0 (discrete) or 1 (continuous)')
        gdim = self._groups.get(spec.group_id)
        if gdim is not None and gdim != spec.feature_dim:
            return self._reject(
                'group_dim_mismatch', tid,
                f'task {tid!r} has feature_dim={spec.feature_dim} but group '
                f'{spec.group_id!r} has feature_dim={gdim}')
        ddim = self._model_dim()
        if ddim is not None and ddim != spec.feature_dim:
            return self._reject(
                'feature_dim_mismatch', tid,
                f'task {tid!r} has feature_dim={spec.feature_dim} but the shared basis L '
                f'has {ddim} rows (cross-domain transfer is not enabled)')
        try:
            mdp = self._build_mdp(spec)
        except ValueError as exc:
            return self._reject('invalid_task', tid, f'task {tid!r}: {exc}')
        self._tasks[tid] = _Task(spec, mdp)
        self._groups.setdefault(spec.group_id, spec.feature_dim)
        self._dirty = True
        # Release demonstrations buffered for this task, in arrival order.
        keep = []
        for demo in self._buffered:
            if demo.task_id == tid:
                self._queue_demo(self._tasks[tid], demo)
            else:
                keep.append(demo)
        self._buffered = keep
        return Submission('accepted', tid)

    def _model_dim(self) -> Optional[int]:
        for t in self._tasks.values():
            return t.spec.feature_dim
        return None

    # ---------------------------------------------------------------- demos
    def _validate_demo(self, task: _Task, demo: DemoRecord) -> Tuple[np.ndarray, np.ndarray]:
        from elirl_ros.core.mdp import validate_demos
        if demo.kind != task.spec.kind:
            raise _DemoReject('kind_mismatch',
                              f'demonstration for {demo.task_id!r} has kind={demo.kind}; '
                              f'its task has kind={task.spec.kind}')
        try:
            ((states, actions),) = validate_demos(task.mdp, [(demo.states, demo.actions)])
        except ValueError as exc:
            msg = str(exc).replace('demo 0: ', '').replace('demo 0 ', 'demonstration ')
            raise _DemoReject('invalid_demo',
                              f'demonstration for {demo.task_id!r}: {msg}') from None
        return states, actions

    def _queue_demo(self, task: _Task, demo: DemoRecord) -> Submission:
        try:
            self._validate_demo(task, demo)
        except _DemoReject as exc:
            return self._reject(exc.reason, demo.task_id, exc.message)
        self._pending.setdefault(demo.task_id, []).append(demo)
        self._demos_accepted += 1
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
            return self._reject('empty_task_id', '', 'demonstration task_id must be non-empty')
        task = self._tasks.get(demo.task_id)
        if task is not None:
            return self._queue_demo(task, demo)
        self._buffered.append(demo)
        self._dirty = True
        while len(self._buffered) > self.config.max_buffered_demos:
            old = self._buffered.pop(0)
            self._reject('buffer_overflow', old.task_id,
                         f'dropped the oldest buffered demonstration (task {old.task_id!r}, '
                         f'not described yet): more than {self.config.max_buffered_demos} '
                         'buffered')
            if old is demo:
                return Submission('rejected', demo.task_id, 'buffer_overflow',
                                  self._last_error)
        return Submission('buffered', demo.task_id)

    @property
    def n_pending(self) -> int:
        """Demonstrations accepted for described tasks and not yet fitted."""
        return sum(len(v) for v in self._pending.values())

    @property
    def n_buffered(self) -> int:
        """Demonstrations held for tasks not yet described."""
        return len(self._buffered)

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
        pending, self._pending = self._pending, OrderedDict()
        updates: List[TaskUpdate] = []
        for tid, new in pending.items():
            task = self._tasks[tid]
            try:
                update = self._fit(task, new)
            except (ValueError, RuntimeError, ArithmeticError, np.linalg.LinAlgError) as exc:
                self._rejects['fit_failed'] += len(new)
                self._last_error = (f'fit_failed: task {tid!r} with {len(new)} new '
                                    f'demonstration(s): {type(exc).__name__}: {exc}')
                continue
            updates.append(update)
        if self._dirty or updates:
            self._save()
        return updates

    process_pending = step

    def _fit(self, task: _Task, new: Sequence[DemoRecord]) -> TaskUpdate:
        demos = list(task.demos)
        for d in new:
            demos.append(self._validate_demo(task, d))
        init = task.alpha if (self.config.warm_start and task.alpha is not None) else None
        fit = self._learner().fit(task.mdp, demos, init=init)
        alpha = np.asarray(fit.alpha, dtype=np.float64)
        hessian = np.asarray(fit.hessian, dtype=np.float64)
        if not (np.all(np.isfinite(alpha)) and np.all(np.isfinite(hessian))):
            raise ValueError('base learner returned non-finite alpha or Hessian')
        elirl = self._elirl if self._elirl is not None else self._new_elirl()
        s = elirl.observe(task.spec.task_id, alpha, hessian)
        # Commit only after every step succeeded.
        self._elirl = elirl
        task.demos = demos
        task.alpha = alpha.copy()
        task.n_fit = int(fit.n_demos)
        task.converged = bool(fit.converged)
        task.nll = float(fit.nll)
        task.iterations = int(fit.iterations)
        task.fitted = True
        self._fits += 1
        self._version += 1
        self._dirty = True
        return TaskUpdate(task.spec.task_id, task.spec.group_id,
                          np.array(elirl.theta(task.spec.task_id), dtype=np.float64),
                          np.array(s, dtype=np.float64), alpha.copy(), task.n_fit,
                          self._version, task.converged, task.nll)

    def reoptimize(self) -> None:
        """
        Re-encode every task against the final L ("ELIRL re-optimised", spec 2).

        A, b and L stay untouched; codes (and so theta) change. Bumps the version.
        """
        if self._elirl is None:
            return
        self._elirl.reencode_all()
        self._version += 1
        self._dirty = True
        self._save()

    # ---------------------------------------------------------------- queries
    def reward(self, task_id: str) -> TaskReward:
        """
        Return the current estimate of one task.

        Raises
        ------
        UnknownTaskError
            If the task is unknown or has no estimate yet (message says which).

        """
        task = self._tasks.get(task_id)
        if task is None:
            if any(d.task_id == task_id for d in self._buffered):
                raise UnknownTaskError(
                    f'task {task_id!r} has buffered demonstrations but no description yet')
            raise UnknownTaskError(f'task {task_id!r} is unknown')
        if not task.fitted:
            raise UnknownTaskError(f'task {task_id!r} has no reward estimate yet '
                                   '(no demonstration fitted)')
        theta = np.array(self._elirl.theta(task_id), dtype=np.float64)
        s = np.array(self._elirl.code(task_id), dtype=np.float64)
        rewards = task.mdp.features @ theta
        return TaskReward(task_id, task.spec.group_id, theta, s, task.alpha.copy(),
                          task.n_fit, self._version, task.converged, task.nll, rewards)

    def rewards(self) -> List[TaskReward]:
        """Estimates of every task that has one, in arrival order."""
        return [self.reward(t) for t, task in self._tasks.items() if task.fitted]

    def knowledge_base(self) -> KnowledgeBaseState:
        """Return L, the tasks that updated it (arrival order), their codes and the version."""
        if self._elirl is None or self._elirl.L is None:
            return KnowledgeBaseState(np.zeros((0, 0)), (), np.zeros((0, 0)), 0, self._version)
        ids = tuple(self._elirl.task_ids)
        L = np.array(self._elirl.L, dtype=np.float64)
        codes = np.array([self._elirl.code(t) for t in ids], dtype=np.float64).reshape(
            len(ids), L.shape[1])
        return KnowledgeBaseState(L, ids, codes, int(self._elirl.n_tasks), self._version)

    def list_tasks(self) -> List[TaskSummary]:
        """Every described task in arrival order."""
        return [TaskSummary(t, task.spec.group_id, task.n_fit, task.fitted)
                for t, task in self._tasks.items()]

    def task_spec(self, task_id: str) -> TaskSpec:
        """Return the stored description of a task (KeyError if unknown)."""
        return self._tasks[task_id].spec

    def stats(self) -> Dict[str, Any]:
        """Counters for diagnostics."""
        return {
            'tasks': len(self._tasks),
            'tasks_with_reward': sum(t.fitted for t in self._tasks.values()),
            'demos_accepted': self._demos_accepted,
            'demos_pending': self.n_pending,
            'demos_buffered': self.n_buffered,
            'rejects': {r: self._rejects[r] for r in REJECT_REASONS if self._rejects[r]},
            'rejected_total': sum(self._rejects.values()),
            'fits': self._fits,
            'version': self._version,
            'last_error': self._last_error,
        }

    # ---------------------------------------------------------------- persistence
    def _save(self) -> None:
        if self._kb is None:
            self._dirty = False
            return
        (self._kb / 'tasks').mkdir(parents=True, exist_ok=True)
        gen = self._generation + 1
        # Task descriptions are immutable: each is written once, on first save.
        for i, (tid, t) in enumerate(self._tasks.items()):
            if tid not in self._task_files:
                name = f'tasks/task-{i:06d}.npz'
                data = _task_file_bytes(t.spec)
                _atomic_write(self._kb / name, data)
                self._task_files[tid] = (name, hashlib.sha256(data).hexdigest())
        files, digests = {}, {}
        if self._elirl is not None:
            name = f'elirl-{gen:08d}.npz'
            self._elirl.save(str(self._kb / name))
            if not (self._kb / name).is_file():
                raise KnowledgeBaseError(f'ELIRL.save did not create {self._kb / name}')
            files['elirl'], digests['elirl'] = name, _sha256_file(self._kb / name)
        name = f'engine-{gen:08d}.npz'
        data = self._engine_state_bytes()
        _atomic_write(self._kb / name, data)
        files['engine'], digests['engine'] = name, hashlib.sha256(data).hexdigest()
        manifest = {'format': _FORMAT, 'generation': gen, 'files': files, 'sha256': digests,
                    'tasks': [list(self._task_files[t]) for t in self._tasks]}
        _atomic_write(self._kb / 'MANIFEST.json',
                      json.dumps(manifest, indent=1, sort_keys=True).encode())
        self._generation = gen
        self._dirty = False
        keep = set(files.values())
        for p in self._kb.iterdir():
            if p.name not in keep and p.name.startswith(('elirl-', 'engine-')) \
                    and p.suffix == '.npz':
                try:
                    p.unlink()
                except OSError:
                    pass

    def _engine_state_bytes(self) -> bytes:
        arrays: Dict[str, np.ndarray] = {}
        tasks_meta = []
        for i, (tid, t) in enumerate(self._tasks.items()):
            lengths = np.array([len(s) for s, _ in t.demos], dtype=np.int64)
            arrays[f't{i}.demo_lengths'] = lengths
            arrays[f't{i}.demo_states'] = (np.concatenate([s for s, _ in t.demos])
                                           if t.demos else np.zeros(0, np.int64))
            arrays[f't{i}.demo_actions'] = (np.concatenate([a for _, a in t.demos])
                                            if t.demos else np.zeros(0, np.int64))
            if t.alpha is not None:
                arrays[f't{i}.alpha'] = t.alpha
            tasks_meta.append({'task_id': tid, 'n_fit': t.n_fit, 'converged': t.converged,
                               'nll': _json_float(t.nll), 'iterations': t.iterations,
                               'fitted': t.fitted, 'has_alpha': t.alpha is not None})
        demo_meta = {}
        for prefix, demos in (('b', self._buffered),
                              ('p', [d for ds in self._pending.values() for d in ds])):
            demo_meta[prefix] = []
            for j, d in enumerate(demos):
                demo_meta[prefix].append({f: getattr(d, f) for f in _DEMO_SCALARS})
                for name in _DEMO_ARRAYS:
                    arrays[f'{prefix}{j}.{name}'] = np.asarray(getattr(d, name))
        meta = {
            'format': _FORMAT,
            'config': self.config.learning_params(),
            'version': self._version, 'fits': self._fits,
            'demos_accepted': self._demos_accepted,
            'rejects': dict(self._rejects), 'last_error': self._last_error,
            'groups': self._groups, 'tasks': tasks_meta,
            'buffered': demo_meta['b'], 'pending': demo_meta['p'],
        }
        return _npz_bytes(arrays, meta)

    def _load(self) -> None:
        kb = self._kb
        mpath = kb / 'MANIFEST.json'
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise KnowledgeBaseError(f'{mpath} is unreadable: {exc}') from None
        if not isinstance(manifest, dict) or manifest.get('format') != _FORMAT:
            got = manifest.get('format') if isinstance(manifest, dict) else manifest
            raise KnowledgeBaseError(f'{mpath} has format {got!r}; expected {_FORMAT!r}')
        files = manifest.get('files', {})
        checks = [(kb / name, manifest['sha256'].get(key)) for key, name in files.items()]
        checks += [(kb / name, digest) for name, digest in manifest.get('tasks', [])]
        for path, digest in checks:
            if not path.is_file():
                raise KnowledgeBaseError(f'knowledge base file {path} is missing')
            if _sha256_file(path) != digest:
                raise KnowledgeBaseError(
                    f'knowledge base file {path} does not match its SHA-256 in MANIFEST.json '
                    '(corrupt or modified)')
        if 'engine' not in files:
            raise KnowledgeBaseError(f'{mpath} names no engine state file')
        arrays, meta = _read_npz(kb / files['engine'])
        saved, now = meta['config'], self.config.learning_params()
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise KnowledgeBaseError(
                f'knowledge base {kb} was learned with different parameters {diff} '
                f'(saved {[saved.get(k) for k in diff]}, configured '
                f'{[now.get(k) for k in diff]}); '
                'use another knowledge_base directory or the same parameters')
        if len(manifest.get('tasks', [])) != len(meta['tasks']):
            raise KnowledgeBaseError(f'{mpath} lists {len(manifest.get("tasks", []))} task '
                                     f'files; the engine state has {len(meta["tasks"])} tasks')
        if 'elirl' in files:
            from elirl_ros.core.elirl import ELIRL
            self._elirl = ELIRL.load(str(kb / files['elirl']))
        for i, (tm, (tname, tdigest)) in enumerate(zip(meta['tasks'], manifest['tasks'])):
            tarrays, tmeta = _read_npz(kb / tname)
            spec = TaskSpec(**tmeta['spec'], **{n: tarrays[n] for n in TaskSpec._ARRAYS})
            if spec.task_id != tm['task_id']:
                raise KnowledgeBaseError(
                    f'{kb / tname} holds task {spec.task_id!r}; expected {tm["task_id"]!r}')
            task = _Task(spec, self._build_mdp(spec))
            lengths = arrays[f't{i}.demo_lengths']
            bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            st, ac = arrays[f't{i}.demo_states'], arrays[f't{i}.demo_actions']
            task.demos = [(st[a:b].copy(), ac[a:b].copy())
                          for a, b in zip(bounds[:-1], bounds[1:])]
            task.alpha = arrays[f't{i}.alpha'].copy() if tm['has_alpha'] else None
            task.n_fit = tm['n_fit']
            task.converged = tm['converged']
            task.nll = float(tm['nll'])
            task.iterations = tm['iterations']
            task.fitted = tm['fitted']
            self._tasks[spec.task_id] = task
            self._task_files[spec.task_id] = (tname, tdigest)

        def demo(prefix, dm):
            return DemoRecord(**dm, **{n: arrays[f'{prefix}.{n}'] for n in _DEMO_ARRAYS})

        self._buffered = [demo(f'b{j}', dm) for j, dm in enumerate(meta['buffered'])]
        for k, dm in enumerate(meta['pending']):
            self._pending.setdefault(dm['task_id'], []).append(demo(f'p{k}', dm))
        self._groups = dict(meta['groups'])
        self._version = meta['version']
        self._fits = meta['fits']
        self._demos_accepted = meta['demos_accepted']
        self._rejects = Counter(meta['rejects'])
        self._last_error = meta['last_error']
        self._generation = int(manifest.get('generation', 0))


_DEMO_SCALARS = ('task_id', 'kind', 'state_dim', 'action_dim', 'stamp_ns')
_DEMO_ARRAYS = ('states', 'actions', 'state_sequence', 'action_sequence')


def _task_file_bytes(spec: TaskSpec) -> bytes:
    scal = {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)
            if f.name not in TaskSpec._ARRAYS}
    return _npz_bytes({n: np.asarray(getattr(spec, n)) for n in TaskSpec._ARRAYS},
                      {'format': _FORMAT, 'spec': scal})


def _npz_bytes(arrays: Dict[str, np.ndarray], meta: dict) -> bytes:
    arrays = dict(arrays)
    arrays['meta'] = np.array(json.dumps(meta, sort_keys=True))
    arrays['checksum'] = np.array(_checksum(arrays))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _read_npz(path: Path):
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise KnowledgeBaseError(f'{path} is unreadable: {exc}') from None
    checksum = str(arrays.pop('checksum', ''))
    if 'meta' not in arrays or checksum != _checksum(arrays):
        raise KnowledgeBaseError(f'{path} fails its checksum (corrupt or modified)')
    meta = json.loads(str(arrays.pop('meta')))
    if meta.get('format') != _FORMAT:
        raise KnowledgeBaseError(f'{path} has format {meta.get("format")!r}; '
                                 f'expected {_FORMAT!r}')
    return arrays, meta


class _DemoReject(Exception):
    def __init__(self, reason, message):
        super().__init__(message)
        self.reason = reason
        self.message = message


def _json_float(x: float):
    return x if math.isfinite(x) else repr(x)


def _checksum(arrays: Dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` atomically (:func:`elirl_ros.core.io.atomic_write`)."""
    path = Path(path)
    atomic_write(path, lambda f: f.write(data), prefix=f'.{path.name}.', suffix='.tmp')
