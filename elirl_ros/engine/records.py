"""
Plain records of the learner engine: what goes in, what comes out, the config.

:class:`TaskSpec` and :class:`DemoRecord` mirror the ``elirl_msgs`` task
description and demonstration messages; :class:`Submission`,
:class:`TaskUpdate`, :class:`TaskReward`, :class:`KnowledgeBaseState` and
:class:`TaskSummary` are the engine's answers; :class:`EngineConfig` holds its
hyper-parameters. This module imports numpy only (no learning code), so
:mod:`elirl_ros.convert`, the bag layer and the replay tool can use the records
without pulling in the learning loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from elirl_ros.core.errors import ElirlError
from elirl_ros.engine.parameters import (ENCODING_MODES, HESSIAN_METHODS, PARAMETERS,
                                         check_config, engine_default)
from elirl_ros.engine.parameters import learning_params as _learning_params

__all__ = [
    'KIND_DISCRETE', 'KIND_CONTINUOUS', 'HESSIAN_METHODS', 'ENCODING_MODES', 'EngineConfig',
    'TaskSpec',
    'DemoRecord', 'Submission', 'TaskUpdate', 'TaskReward', 'TaskSummary',
    'KnowledgeBaseState', 'KnowledgeBaseError', 'UnknownTaskError', 'DemoRejected',
    'REJECT_REASONS', 'Rejection', 'TASK_OBJECT_BYTES', 'TASK_ALLOCATOR_BYTES',
    'task_memory_bytes',
]

KIND_DISCRETE = 0
KIND_CONTINUOUS = 1

#: Every reason a submission or a fit can be rejected for (keys of ``stats()['rejects']``).
REJECT_REASONS = (
    'empty_task_id',       # task_id is ''
    'unsupported_kind',    # kind not registered (not 0 discrete / 1 continuous)
    'invalid_task',        # sizes, feature length, non-finite values, bad transitions
    'conflicting_task',    # a re-sent description that differs from the first one
    'group_dim_mismatch',  # feature_dim differs from the group's
    'feature_dim_mismatch',  # feature_dim differs from L's rows (cross-domain not enabled)
    'kind_mismatch',       # demonstration kind differs from its task's
    'invalid_demo',        # indices out of range, unequal lengths, empty, too long
    'buffer_overflow',     # oldest buffered demo (for an undescribed task) dropped
    'fit_failed',          # base learner or ELIRL update raised; the demos are dropped
    'rollout_mismatch',    # continuous demo: states are not the rollout of its actions
    'invalid_fit',         # a TaskFit with bad dimensions, non-finite values, non-PSD Hessian
    'digest_mismatch',     # a TaskFit made on another description of its task
    'base_learner_mismatch',  # a TaskFit of another base learner / Hessian method
    'source_conflict',     # fits and raw demonstrations for one task (one source per task)
    'stale_fit',           # a TaskFit on no more demonstrations than the task's fit has
)

#: Bytes of Python objects the engine and ELIRL hold per task besides its arrays:
#: the records (TaskState, TaskRecord, the fit), their dicts and slots, the task id
#: and digest strings, numpy array headers; measured with tracemalloc at 4.0-4.1 KB
#: for d = 50, 100 and 218 (``test/test_engine_memory.py`` checks it).
TASK_OBJECT_BYTES = 4200

#: What RSS adds to that per task and tracemalloc does not see: glibc malloc's
#: overhead on the ~76 heap blocks a task's objects and arrays take (16 bytes each:
#: the chunk header and 16-byte alignment, ~1.2 KB) and heap fragmentation by the
#: dk x dk temporaries of the L update. Set from the fleet benchmark, where RSS
#: (after ``malloc_trim``) grew by 1.1-1.9 KB per task more than tracemalloc saw.
TASK_ALLOCATOR_BYTES = 2000


def task_memory_bytes(d: int, k: int) -> int:
    """
    Memory one task holds in a :class:`~elirl_ros.engine.loop.LearnerEngine`, in bytes.

    ``8 (d^2 + 4 d + 2 k)`` bytes of float64 arrays -- ELIRL's record: alpha (d),
    the per-demonstration Hessian (d x d, kept to handle revisits and re-encoding:
    it dominates), the code s and its basis copy (k each); the engine's alpha (d);
    a one-state description's features (d) and its model's copy (d) -- plus
    :data:`TASK_OBJECT_BYTES` and :data:`TASK_ALLOCATOR_BYTES`. A real task adds
    its description's and model's arrays (features S x d, transitions) and its
    stored demonstrations.

    Parameters
    ----------
    d : int
        Feature dimension (length of theta).
    k : int
        Number of basis columns (latent components).

    Returns
    -------
    int
        Bytes; at d = 50, k = 5: 27,880; at d = 218, k = 5: 393,448.

    """
    return 8 * (d * d + 4 * d + 2 * k) + TASK_OBJECT_BYTES + TASK_ALLOCATOR_BYTES


class KnowledgeBaseError(ElirlError, ValueError):
    """The knowledge base on disk is missing pieces, corrupt, or from another config."""


class UnknownTaskError(ElirlError, KeyError):
    """The task is unknown or has no reward estimate yet."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep messages readable
        return str(self.args[0]) if self.args else ''


# --------------------------------------------------------------------------- config

@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """
    Hyper-parameters of the engine, ELIRL and the base learner.

    Each field is a row of the one parameter table,
    :data:`elirl_ros.engine.parameters.PARAMETERS`: its default, bounds and
    allowed values come from there (the nodes declare the same rows), and so do
    the refused combinations (:data:`~elirl_ros.engine.parameters.RULES`). An
    invalid value raises ``ValueError`` naming the field and the value.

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
    cross_domain : bool
        Learn groups of different feature dimensions together with
        :class:`elirl_ros.core.crossdomain.CrossDomainELIRL` (spec 5, Appendix C):
        ``theta_t = Psi_g L s_t`` in the task's own feature space, the group from
        ``TaskSpec.group_id``; the first task of a group fixes its ``d_g``. Off by
        default: one ELIRL basis over tasks of one feature dimension, exactly as
        before (the cross-domain keys below are then unused and not part of
        :meth:`learning_params`). In this mode ``k`` and ``mu`` are the basis
        columns and the lasso weight mu_1, ``lam`` the ridge on L (mu_3).
    latent_dim : int
        Cross-domain only: rows d of the shared L (the latent feature dimension).
    psi_ridge : float
        Cross-domain only: ridge weight mu_2 on every projection Psi_g.
    psi_prior : {'zero', 'initial', 'correspondence'}
        Cross-domain only: centre of that ridge (``'zero'`` is C.1; ``'initial'``
        centres it at the group's random initial Psi_g; ``'correspondence'`` at
        the map a named group's ``TaskSpec.feature_names`` induce into
        ``feature_vocabulary``, unnamed groups as ``'initial'``; see
        ``results/crossdomain/report.md``).
    feature_vocabulary : str
        ``psi_prior='correspondence'`` only (required there): the shared feature
        names, separated by commas or whitespace (latent coordinate j = name j).
    young_tasks : int
        ``psi_prior='correspondence'`` only: a named group is young while it has
        at most this many tasks; 0 = never.
    young_alternations : int
        ``psi_prior='correspondence'`` only: re-encode-and-update alternations
        after each update of a young group.
    rescale_hessian : bool
        Cross-domain only: rescale H by 1/(alpha^T H alpha) after encoding (orig).
    encoding : {'paper', 'direct', 'map'}
        ELIRL's encoding mode (``ELIRL(encoding=...)``, beyond the paper; see
        :mod:`elirl_ros.core.variants` and ``results/variants/report.md``):
        ``'paper'`` (default) the paper's Taylor-expansion code; ``'direct'`` the
        code minimises the task's actual likelihood with L fixed (needs each
        task's demonstrations: a received TaskFit is refused); ``'map'`` each
        task's alpha is refitted as a MAP estimate with a prior at ``L s`` before
        it is observed (a received TaskFit is observed as it is). Single-domain
        only. Not ``'paper'``: part of :meth:`learning_params`.
    prior_weight : float
        ``encoding='map'`` only: weight w of the prior ``(w/2) ||alpha - L s||^2``
        (units of the summed NLL); 0 makes ``'map'`` the paper's mode.
    map_rounds : int
        ``encoding='map'`` only: alternations of the code and the MAP fit.
    rho : float
        Weight of a group lasso over the rows of ``L`` in ELIRL's L step
        (``ELIRL(rho=...)``: shared feature selection, beyond the paper;
        :func:`elirl_ros.core.variants.row_sparse_basis`); 0 (default) is the
        paper's step. Single-domain only; part of :meth:`learning_params` when
        not 0.
    support_size : int
        > 0: each task's reward is its base learner refitted on the
        ``support_size`` features with the largest row norms of ``L`` (the
        shared support: :func:`elirl_ros.core.variants.shared_support` and
        ``support_refit``, beyond the paper; meant with ``rho > 0``), not
        ``L s_t``; 0 (default) is the paper's ``theta_t = L s_t``. Needs each
        task's demonstrations (a received TaskFit is refused) and discrete
        tasks; single-domain only. ``L``, the codes and every update are the
        same as with 0: only the rewards differ. Part of :meth:`learning_params`
        when not 0.
    support_outside_l2 : float
        With ``support_size > 0``: > 0 makes the support soft, each task refitted
        on every feature with this prior weight outside the support and the base
        learner's ``l2`` on it (:func:`elirl_ros.core.variants.soft_support_refit`);
        0 (default) removes the features outside. Part of :meth:`learning_params`
        when not 0.
    support_rank : {'basis', 'evidence'}
        With ``support_size > 0``: how the support is ranked. ``'basis'``
        (default) the largest rows of ``L``; ``'evidence'`` the features with the
        most evidence in the tasks' own fits
        (:class:`elirl_ros.core.lifelong.readout.EvidenceSupportReadout`). Part
        of :meth:`learning_params` when not ``'basis'``.
    select_configuration : bool
        Run every configuration of ``selection_grid`` side by side and serve the
        one whose bases predicted held-out demonstrations best
        (:class:`elirl_ros.core.lifelong.selecting.SelectingELIRL`, issue 25):
        ``k``, ``mu``, ``lam``, ``rho`` and ``support_size`` then come from each
        configuration (``rho`` and ``support_size`` must be 0 here). Discrete
        tasks, ``encoding='paper'``, single-domain only. Off (default): one
        configuration, exactly as before; part of :meth:`learning_params` when on.
    selection_grid : str
        ``select_configuration`` only: the configurations
        (:func:`elirl_ros.core.lifelong.selecting.parse_grid`); '' = the default
        grid (:data:`elirl_ros.core.selection.DEFAULT_GRID`).
    solver : {'exact', 'iterative'}
        How ELIRL's L step is solved (``ELIRL(solver=...)``,
        :mod:`elirl_ros.core.lifelong.solvers`): a Cholesky factorisation on
        every update (default), or preconditioned conjugate gradients warm
        started from the previous L; the same L to 1e-9. Not part of
        :meth:`learning_params`: a loaded knowledge base keeps its own.
    solver_max_iter : int
        ``solver='iterative'`` only: iterations before a step falls back to the
        exact solve.
    log_sync_every : int
        With a knowledge base in log mode: fsync the update log after every this
        many records (group commit, :mod:`elirl_ros.engine.store`); 1 (default)
        after each. Not part of :meth:`learning_params`.

    """

    k: int = engine_default('k')
    mu: float = engine_default('mu')
    lam: float = engine_default('lam')
    seed: int = engine_default('seed')
    init_with_first_k: bool = engine_default('init_with_first_k')
    hessian: str = engine_default('hessian')
    l2: float = engine_default('l2')
    tol: float = engine_default('tol')
    max_iter: int = engine_default('max_iter')
    vi_tol: Optional[float] = engine_default('vi_tol')
    n_sampled: Optional[int] = engine_default('n_sampled')
    warm_start: bool = engine_default('warm_start')
    max_buffered_demos: int = engine_default('max_buffered_demos')
    knowledge_base: Optional[str] = engine_default('knowledge_base')
    cross_domain: bool = engine_default('cross_domain')
    latent_dim: int = engine_default('latent_dim')
    psi_ridge: float = engine_default('psi_ridge')
    psi_prior: str = engine_default('psi_prior')
    feature_vocabulary: str = engine_default('feature_vocabulary')
    young_tasks: int = engine_default('young_tasks')
    young_alternations: int = engine_default('young_alternations')
    rescale_hessian: bool = engine_default('rescale_hessian')
    encoding: str = engine_default('encoding')
    prior_weight: float = engine_default('prior_weight')
    map_rounds: int = engine_default('map_rounds')
    rho: float = engine_default('rho')
    support_size: int = engine_default('support_size')
    support_outside_l2: float = engine_default('support_outside_l2')
    support_rank: str = engine_default('support_rank')
    select_configuration: bool = engine_default('select_configuration')
    selection_grid: str = engine_default('selection_grid')
    solver: str = engine_default('solver')
    solver_max_iter: int = engine_default('solver_max_iter')
    log_sync_every: int = engine_default('log_sync_every')

    #: The fields that only the cross-domain learner reads.
    CROSS_DOMAIN_FIELDS = tuple(n for n, p in PARAMETERS.items()
                                if p.only_when == ('cross_domain', True))
    #: The fields that only ``encoding='map'`` reads.
    MAP_FIELDS = tuple(n for n, p in PARAMETERS.items() if p.only_when == ('encoding', 'map'))

    def __post_init__(self) -> None:
        # every field's kind and bounds, then the refused combinations: from the
        # one parameter table (elirl_ros.engine.parameters)
        check_config(self)

    @classmethod
    def from_dict(cls, values: Optional[Dict[str, Any]]) -> 'EngineConfig':
        """
        Build from a mapping (e.g. a YAML file); unknown keys are an error.

        As in the nodes' parameters, 0 / '' of ``vi_tol``, ``n_sampled`` and
        ``knowledge_base`` mean None, and a numeric string is accepted for a float.
        """
        if values is None:
            return cls()
        if not isinstance(values, dict):
            raise ValueError(f'config must be a mapping; got {type(values).__name__}')
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f'unknown config keys {unknown}; expected some of {sorted(names)}')
        values = dict(values)
        for key, value in list(values.items()):
            p = PARAMETERS[key]
            if p.type is float and isinstance(value, str):
                # YAML 1.1 (PyYAML) reads "1e-2" as a string; accept numeric strings.
                try:
                    value = float(value)
                except ValueError:
                    pass
            if p.optional and isinstance(value, (int, float, str)) and not value \
                    and not isinstance(value, bool):
                value = None
            values[key] = value
        return cls(**values)

    def learning_params(self) -> Dict[str, Any]:
        """
        Return the parameters that determine what is learned (checked on resume).

        Single-domain (``cross_domain`` False): exactly the keys of the
        single-domain engine, so knowledge bases saved before the cross-domain
        mode existed still resume. Likewise the encoding keys appear only when
        ``encoding`` is not ``'paper'`` (``prior_weight`` and ``map_rounds`` only
        with ``'map'``), so a knowledge base of the paper's mode saved before
        the modes existed resumes, and one learned in another mode does not
        resume under different settings; ``rho`` and ``support_size`` likewise
        only when not 0. Which field is left out when is in the parameter table
        (:func:`elirl_ros.engine.parameters.learning_params`).
        """
        return _learning_params(self)


# --------------------------------------------------------------------------- records

#: Default of the array fields: any array-like is accepted on construction and
#: ``__post_init__`` stores a read-only flat ndarray (an empty one by default).
_EMPTY: Any = ()


def _array(values: Any, dtype: Any) -> np.ndarray:
    arr = np.array(values if values is not None else [], dtype=dtype, copy=True).reshape(-1)
    arr.setflags(write=False)
    return arr


def _int_array(values: Any, name: str) -> np.ndarray:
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
    ``feature_names`` (tuple of str, empty = unnamed) says what each of the
    ``feature_dim`` features means (``TaskDescription.feature_names``).
    """

    task_id: str
    kind: int = KIND_DISCRETE
    group_id: str = ''
    num_states: int = 0
    num_actions: int = 0
    feature_dim: int = 0
    features: np.ndarray = _EMPTY
    transition_rows: np.ndarray = _EMPTY
    transition_cols: np.ndarray = _EMPTY
    transition_probs: np.ndarray = _EMPTY
    discount: float = 0.0
    horizon: int = 0
    state_dim: int = 0
    action_dim: int = 0
    dynamics: str = ''
    dynamics_params: np.ndarray = _EMPTY
    feature_family: str = ''
    feature_params: np.ndarray = _EMPTY
    feature_names: Tuple[str, ...] = ()

    _ARRAYS = ('features', 'transition_rows', 'transition_cols', 'transition_probs',
               'dynamics_params', 'feature_params')

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, 'task_id', str(self.task_id))
        set_(self, 'group_id', str(self.group_id))
        set_(self, 'dynamics', str(self.dynamics))
        set_(self, 'feature_family', str(self.feature_family))
        names = self.feature_names
        if isinstance(names, str) or not all(isinstance(n, str) for n in names):
            raise ValueError(f'feature_names must be a sequence of str; got {names!r}')
        set_(self, 'feature_names', tuple(names))
        for name in ('kind', 'num_states', 'num_actions', 'feature_dim', 'horizon',
                     'state_dim', 'action_dim'):
            set_(self, name, int(getattr(self, name)))
        set_(self, 'discount', float(self.discount))
        for name in ('features', 'transition_probs', 'dynamics_params', 'feature_params'):
            set_(self, name, _array(getattr(self, name), np.float64))
        for name in ('transition_rows', 'transition_cols'):
            set_(self, name, _int_array(getattr(self, name), name))

    def __eq__(self, other: object) -> bool:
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

    __hash__ = None  # type: ignore[assignment]  # mutable arrays: unhashable, like ndarray

    def scalars(self) -> Dict[str, Any]:
        """
        Return the fields that are not arrays, as JSON-ready values (name -> value).

        ``feature_names`` is left out when empty, so that the records of an unnamed
        task are exactly what they were before the field existed.
        """
        out: Dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in self._ARRAYS:
                continue
            value = getattr(self, f.name)
            if f.name == 'feature_names':
                if not value:
                    continue
                value = list(value)
            out[f.name] = value
        return out

    def differences(self, other: 'TaskSpec') -> List[str]:
        """Names of the fields that differ from ``other``."""
        out: List[str] = []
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
    states: np.ndarray = _EMPTY
    actions: np.ndarray = _EMPTY
    state_dim: int = 0
    action_dim: int = 0
    state_sequence: np.ndarray = _EMPTY
    action_sequence: np.ndarray = _EMPTY
    stamp_ns: int = 0

    def __post_init__(self) -> None:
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


class Rejection(NamedTuple):
    """
    One rejected input, as :meth:`LearnerEngine.take_rejections` reports it.

    ``source`` is 'task' (a description), 'demonstration' or 'fit' (a received
    :class:`FitRecord`); ``task_id`` the rejected record's task id; ``reason``
    from :data:`REJECT_REASONS`; ``message`` says why; ``stamp_ns`` is the
    demonstration's :attr:`DemoRecord.stamp_ns` or the fit's
    :attr:`FitRecord.stamp_ns` (its identity for the sender together with
    ``task_id``; 0 for a description, whose sender knows it from the message).
    A demonstration dropped after it was first taken in (released from the
    buffer and then invalid, pushed out of a full buffer, or whose fit failed)
    is reported when that happens, with its own stamp.
    """

    source: str
    task_id: str
    reason: str
    message: str
    stamp_ns: int = 0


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
    ``base_learner`` names the base learner that fitted alpha, e.g.
    ``'MaxEntIRL(hessian=covariance)'`` or ``'AMEIRL(hessian=covariance)'``.
    ``configuration`` names the ELIRL configuration that serves theta with
    ``select_configuration`` on (a ``selection_grid`` name, or ``'single-task'``:
    theta is the task's own alpha); '' otherwise.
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
    base_learner: str = ''
    configuration: str = ''


class KnowledgeBaseState(NamedTuple):
    """
    The shared knowledge (what the KnowledgeBase message carries).

    ``L`` has shape (d, k) (empty (0, 0) before the first fit); ``codes`` shape
    (len(task_ids), k), row i the code of ``task_ids[i]``; ``projections`` the
    cross-domain ``(group_id, Psi_g)`` pairs, Psi_g of shape (d_g, d), in order
    of each group's first task (empty for one domain).
    """

    L: np.ndarray
    task_ids: Tuple[str, ...]
    codes: np.ndarray
    n_tasks_trained: int
    version: int
    projections: Tuple[Tuple[str, np.ndarray], ...] = ()


class TaskSummary(NamedTuple):
    """One row of :meth:`LearnerEngine.list_tasks`."""

    task_id: str
    group_id: str
    n_demos: int
    has_reward: bool


class DemoRejected(ElirlError):
    """A task kind refused a demonstration: ``reason`` from :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
