"""
What ELIRL and cross-domain ELIRL have in common: task records, ids, revisits, files.

:class:`LifelongBase` is the base of :class:`elirl_ros.core.elirl.ELIRL` (spec 2) and
:class:`elirl_ros.core.crossdomain.CrossDomainELIRL` (spec 5). It holds what does not
depend on how the basis is updated:

* the per-task records (frozen dataclasses with at least ``task_id``, ``index``,
  ``s``, ``n_observations`` and ``metadata``), in arrival order, and the version
  counter ``update_count``;
* the rule of spec 2 for one-hot codes on arrival and on a revisit
  (:meth:`LifelongBase._one_hot_index`);
* the lifelong-learner protocol (:mod:`elirl_ros.core.lifelong.model`):
  :meth:`~LifelongBase.observe_fit` (one task's base-learner fit and its data),
  :meth:`~LifelongBase.reencode` (every task against the final basis),
  :meth:`~LifelongBase.projections`;
* the save/load skeleton: per-task metadata to and from archive members
  (:func:`pack_metadata`, :func:`unpack_metadata`) and :meth:`LifelongBase.load`,
  which turns every way a file can be bad into the learner's own
  :class:`~elirl_ros.core.io.StateFileError` subclass.

Validation helpers shared by both learners: :func:`check_task_id`,
:func:`check_metadata`, :func:`copy_rng`.
"""

from __future__ import annotations

import numbers
import types
from typing import (TYPE_CHECKING, Any, Callable, Dict, Generic, List, Mapping, Optional,
                    Protocol, Sequence, Tuple, Type, TypeVar, Union)

import numpy as np
import numpy.typing as npt

from elirl_ros.core.base import FloatArray, TaskFit
from elirl_ros.core.io import PathArg, StateFileError, read_checked_npz

if TYPE_CHECKING:  # pragma: no cover - typing only
    from elirl_ros.core.lifelong.model import TaskDataLike

__all__ = ['TaskId', 'MetaValue', 'Progress', 'LifelongBase', 'TaskRecordLike', 'check_task_id',
           'check_metadata', 'copy_rng', 'pack_metadata', 'unpack_metadata']

TaskId = Union[str, int]
MetaValue = Union[npt.NDArray[Any], str, int, float, bool]
#: A re-encode's progress callback: ``progress(done, total)`` after each task's new
#: code (to report it, or to cancel by raising: nothing is stored before the last).
Progress = Callable[[int, int], None]


class TaskRecordLike(Protocol):
    """What every learner's per-task record has (``TaskRecord``, ``CrossDomainTaskRecord``)."""

    @property
    def task_id(self) -> TaskId:
        """The task's id."""

    @property
    def index(self) -> int:
        """Arrival position (0-based) among distinct tasks."""

    @property
    def s(self) -> FloatArray:
        """Current code, ndarray of shape (k,)."""

    @property
    def n_observations(self) -> int:
        """How many times the task was observed."""

    @property
    def metadata(self) -> Mapping[str, MetaValue]:
        """Free-form per-task data (read-only)."""


R = TypeVar('R', bound=TaskRecordLike)
Self = TypeVar('Self', bound='LifelongBase[Any]')


def check_task_id(task_id: object) -> TaskId:
    """Return ``task_id`` as a str or int; ``ValueError`` for anything else or ''."""
    if isinstance(task_id, bool) or not isinstance(task_id, (str, numbers.Integral)):
        raise ValueError(
            f"task_id must be a str or an int; got {task_id!r} of type {type(task_id).__name__}")
    if isinstance(task_id, str):
        if not task_id:
            raise ValueError("task_id must be a non-empty string; got ''")
        return task_id
    return int(task_id)


def check_metadata(metadata: object) -> Optional[Mapping[str, MetaValue]]:
    """Validate and freeze a metadata dict (str -> ndarray/str/int/float/bool)."""
    if metadata is None:
        return None
    if not isinstance(metadata, Mapping):
        raise ValueError(f"metadata must be a dict; got {type(metadata).__name__}")
    out: Dict[str, MetaValue] = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"metadata keys must be non-empty strings; got {key!r}")
        if isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, str):
            out[key] = value
        elif isinstance(value, numbers.Integral):
            out[key] = int(value)
        elif isinstance(value, numbers.Real):
            out[key] = float(value)
        elif isinstance(value, np.ndarray):
            if value.dtype.kind not in "biuf":
                raise ValueError(
                    f"metadata[{key!r}] must be a numeric or bool array; got dtype {value.dtype}")
            arr = value.copy()
            arr.flags.writeable = False
            out[key] = arr
        else:
            raise ValueError(
                f"metadata[{key!r}] must be an ndarray, str, int, float or bool; "
                f"got {type(value).__name__}")
    return types.MappingProxyType(out)


def copy_rng(rng: np.random.Generator) -> np.random.Generator:
    """Return an independent generator in ``rng``'s exact state."""
    bit_gen = type(rng.bit_generator)()
    bit_gen.state = rng.bit_generator.state
    return np.random.Generator(bit_gen)


def pack_metadata(i: int, metadata: Mapping[str, MetaValue],
                  arrays: Dict[str, npt.NDArray[Any]]
                  ) -> Tuple[Dict[str, List[Any]], List[List[str]]]:
    """
    Split task ``i``'s metadata into header scalars and archive members.

    Array values go into ``arrays`` as ``t<i>_meta<j>``; returns
    ``(scalars, array_keys)``: ``{key: [type name, value]}`` and ``[[key, member]]``.
    """
    scalars: Dict[str, List[Any]] = {}
    array_keys: List[List[str]] = []
    for j, (key, value) in enumerate(metadata.items()):
        if isinstance(value, np.ndarray):
            arrays[f"t{i}_meta{j}"] = value
            array_keys.append([key, f"t{i}_meta{j}"])
        else:
            scalars[key] = [type(value).__name__, value]
    return scalars, array_keys


def unpack_metadata(entry: Mapping[str, Any], arrays: Mapping[str, npt.NDArray[Any]]
                    ) -> Mapping[str, MetaValue]:
    """Return the frozen metadata of a task entry written with :func:`pack_metadata`."""
    meta: Dict[str, MetaValue] = {}
    for key, (kind, value) in entry["meta_scalars"].items():
        meta[key] = {"str": str, "int": int, "float": float, "bool": bool}[kind](value)
    for key, name in entry["meta_arrays"]:
        meta[key] = arrays[name]
    return check_metadata(meta) or types.MappingProxyType({})


class LifelongBase(Generic[R]):
    """
    The part of a lifelong learner that does not depend on its basis update.

    Subclasses set ``k``, ``init_with_first_k``, the class attributes
    ``FORMAT_NAME``, ``SUPPORTED_VERSIONS`` and ``STATE_ERROR``, and implement
    ``theta``, ``observe_fit``, ``reencode``, ``save`` and ``_from_state``.
    """

    #: ``format`` of the learner's state files.
    FORMAT_NAME: str = ""
    #: ``version`` values :meth:`load` accepts.
    SUPPORTED_VERSIONS: Sequence[int] = ()
    #: What :meth:`load` raises for a bad file (a :class:`StateFileError`).
    STATE_ERROR: Type[StateFileError] = StateFileError

    #: Every task has the basis's d features (False: each group has its own d_g).
    one_feature_space: bool = True

    k: int
    init_with_first_k: bool

    def __init__(self) -> None:
        self._records: Dict[TaskId, R] = {}
        self._order: List[TaskId] = []
        self._update_count: int = 0

    # ------------------------------------------------------------------ state
    @property
    def task_ids(self) -> Tuple[TaskId, ...]:
        """Ids of the tasks seen (tuple), in arrival order."""
        return tuple(self._order)

    @property
    def n_tasks(self) -> int:
        """T (int): the number of distinct tasks that have updated ``L``."""
        return len(self._order)

    @property
    def update_count(self) -> int:
        """Version counter (int): +1 on every observe and every reencode_all."""
        return self._update_count

    def __contains__(self, task_id: object) -> bool:
        return task_id in self._records

    def task(self, task_id: TaskId) -> R:
        """Return the frozen record of ``task_id`` (KeyError naming the known tasks)."""
        try:
            return self._records[task_id]
        except (KeyError, TypeError):
            raise KeyError(
                f"unknown task_id {task_id!r}; known tasks: {list(self._order)[:20]}"
                + (" ..." if len(self._order) > 20 else "")) from None

    def code(self, task_id: TaskId) -> FloatArray:
        """Return the current code ``s_t``, ndarray of shape (k,) (KeyError if unknown)."""
        return self.task(task_id).s

    def theta(self, task_id: TaskId) -> FloatArray:  # pragma: no cover - abstract
        """Return the task's reward parameters (KeyError if unknown)."""
        raise NotImplementedError

    def _one_hot_index(self, task_id: TaskId) -> Optional[int]:
        """
        Return the arrival index whose one-hot code ``task_id`` would get now, or None.

        Spec 2 with ``init_with_first_k``: the first ``k`` distinct tasks get
        ``e_0 .. e_{k-1}`` on arrival; a revisit of one keeps its one-hot code
        only while no more than ``k`` tasks have arrived (later the basis without
        it holds other tasks' information, so it is encoded like any other).
        """
        old = self._records.get(task_id)
        index = old.index if old is not None else len(self._order)
        in_init_phase = old is None or self.n_tasks <= self.k
        if self.init_with_first_k and index < self.k and in_init_phase:
            return index
        return None

    # ------------------------------------------------------------- protocol
    def observe_fit(self, task_id: TaskId, fit: TaskFit, data: 'TaskDataLike', *,
                    refit: bool = True) -> Tuple[TaskFit, FloatArray]:  # pragma: no cover
        """Observe one task's fit (and data its mode needs); return (observed fit, s)."""
        raise NotImplementedError

    def reencode(self, data: Mapping[TaskId, 'TaskDataLike'],
                 progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """
        Re-encode every task against the final basis (``data``: what the mode needs).

        ``progress(done, total)`` is called after each new code; every code is
        computed before any is stored, so an exception it raises (a cancel) leaves
        the learner as it was.
        """
        raise NotImplementedError  # pragma: no cover - abstract

    def encode_task(self, task_id: Optional[TaskId], fit: TaskFit,
                    data: 'TaskDataLike') -> FloatArray:  # pragma: no cover - abstract
        """Return a task's code against the current basis; nothing changes (see subclasses)."""
        raise NotImplementedError

    def fit_refusal(self) -> Optional[str]:
        """Why a fit made elsewhere (no demonstrations) cannot be observed; None if it can."""
        return None

    def projections(self) -> Tuple[Tuple[Any, FloatArray], ...]:
        """Return ``(group, Psi_g)`` of every group (none for a single-domain learner)."""
        return ()

    def selection(self) -> Optional[Dict[str, Any]]:
        """Return what configuration selection reports (served configuration); None without it."""
        return None

    def update_note(self) -> Optional[Dict[str, Any]]:
        """
        Return what an update log must keep of the last observe to redo it, or None.

        JSON-ready; None for a learner whose logged fit is enough (ELIRL, cross-domain).
        :meth:`expect_note` hands it back before the replayed ``observe_fit``.
        """
        return None

    def expect_note(self, note: Mapping[str, Any]) -> None:
        """Take a logged :meth:`update_note` for the next ``observe_fit(refit=False)``."""
        raise ValueError(f'{type(self).__name__} keeps no update notes; got {dict(note)!r}')

    # ------------------------------------------------------------ persistence
    def save(self, path: PathArg) -> None:  # pragma: no cover - abstract
        """Write the whole learner state to ``path`` atomically."""
        raise NotImplementedError

    @classmethod
    def load(cls: Type[Self], path: PathArg) -> Self:
        """
        Read a learner written by :meth:`save`; it continues bit-identically.

        Raises
        ------
        FileNotFoundError
            If ``path`` does not exist.
        StateFileError
            The learner's subclass of it (a ``ValueError``) if the file is
            truncated, corrupt, tampered with, of another format or of an
            unsupported version, or inconsistent.

        """
        try:
            header, arrays = read_checked_npz(
                path, expected_format=cls.FORMAT_NAME,
                supported_versions=set(cls.SUPPORTED_VERSIONS))
        except cls.STATE_ERROR:
            raise
        except StateFileError as exc:
            raise cls.STATE_ERROR(str(exc)) from exc
        try:
            return cls._from_state(header, arrays)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise cls.STATE_ERROR(
                f"state file {str(path)!r} has a valid checksum but inconsistent "
                f"contents: {exc!r}") from exc

    @classmethod
    def _from_state(cls: Type[Self], header: Dict[str, Any],
                    arrays: Dict[str, npt.NDArray[Any]]) -> Self:  # pragma: no cover
        raise NotImplementedError
