"""
The knowledge-base store: the engine's state on disk, on top of :mod:`elirl_ros.core.io`.

A knowledge base is a directory. Each save (a *snapshot*) writes a new generation:

* ``tasks.bin`` (:data:`TASKS_LOG`): the task descriptions, written once each
  (descriptions are immutable) into ONE append-only file of checksummed records
  (the :mod:`elirl_ros.engine.journal` framing: magic, then records of a length, a
  SHA-256 and a body); a snapshot appends one record with the tasks described
  since the previous one;
* ``elirl-<gen>.npz``: the lifelong learner (``LifelongLearner.save``; for ELIRL a
  checked :mod:`elirl_ros.core.io` file of format ``elirl_ros.core.elirl``);
* ``engine-<gen>.npz``: the engine state (per-task statistics, alpha and stored
  demonstrations, stacked into a few arrays rather than members per task;
  buffered and pending demonstrations, counters, the learning parameters), a
  checked file of format :data:`STATE_FORMAT`;

and then atomically replaces ``MANIFEST.json`` (format :data:`FORMAT`), which names
the learner and engine files with their SHA-256 and the task log's valid length
and number of descriptions. A crash at any point leaves the previous
generation loadable (bytes of the task log beyond the length the manifest names
are ignored, and cut off by the next append). Every array file is written and
verified by :func:`elirl_ros.core.io.write_checked_npz` /
:func:`~elirl_ros.core.io.read_checked_npz` (the project's checked file format);
the manifest's digests also tie the files of one generation together.

Between snapshots (``snapshot_every`` > 1), :meth:`KnowledgeBaseStore.commit`
appends one record per saved step to ``log-<gen>.bin`` (:mod:`.journal`),
carrying the descriptions of the tasks it added; loading replays it. The log is
fsynced after every record, or (``EngineConfig.log_sync_every = n > 1``, group
commit) after every ``n``-th record, a snapshot and :meth:`KnowledgeBaseStore.sync`:
a record is in the page cache once written, so a crash of the process loses
nothing, and a power cut or kernel crash at most the ``n - 1`` records after the
last fsync (measured at d = 218: the fsync is 1.2 of a record's 1.6 ms on a quiet
disk, 3.6 ms whatever the size on a busy one; ``benchmarks/results/lstep.md``).

Loading reads three files and the task log's prefix whatever the number of
tasks (no file per task), and builds a task's model (its MDP) only when it is
first used.

Earlier layouts are verified, loaded and migrated (rewritten in the current
layout at once, the old files removed):

* :data:`V2_FORMAT`: one checked file per task description
  (``tasks/spec-<i>.npz``, format :data:`TASK_FORMAT` version 2, named with
  their SHA-256 in the manifest and in the update log's records), per-task
  members in the engine file (version 2);
* :data:`LEGACY_FORMAT`, written by the single-module engine: npz archives with
  their own ``meta`` and ``checksum`` members, verified with that layout's
  checksum.

Any other manifest format is refused with a message naming the accepted ones.

Guarding the directory (:meth:`KnowledgeBaseStore.acquire`): a learner that owns a
knowledge base first checks that the directory can be created and written (a
probe file is written, fsynced and removed, so a read-only mount, a full disk or a
path below a regular file are found at start-up, also for root, whom permission
bits do not stop), then takes an exclusive ``fcntl.flock`` on
``<directory>/LOCK`` (:data:`LOCK_NAME`) and writes its PID into it. The lock
belongs to the open file, so the kernel releases it when the process dies, even
by SIGKILL: a stale LOCK file never blocks a restart. A second learner on the
same directory gets :class:`KnowledgeBaseLockedError` naming the holder's PID.
The lock is advisory: only stores that :meth:`~KnowledgeBaseStore.acquire`
respect it (the learner node and ``python -m elirl_ros.bag learn`` do).

A failed save (an ``OSError`` such as ENOSPC) leaves the previous generation
intact: the manifest is replaced last, and only after every file of the new
generation was written.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import functools
import hashlib
import itertools
import json
import math
import os
import tempfile
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from elirl_ros.core.base import TaskFit
from elirl_ros.core.io import StateFileError, atomic_write, read_checked_npz, write_checked_npz
from elirl_ros.engine.fits import FitRecord
from elirl_ros.engine.journal import Delta, LogError, append_record, encode_record, read_log
from elirl_ros.engine.kinds import Demo, find_kind, unsupported_message
from elirl_ros.engine.lifelong import EngineTaskData, LearnerFactory, LifelongLearner
from elirl_ros.engine.records import (
    DemoRecord, EngineConfig, KnowledgeBaseError, TaskSpec,
)

__all__ = ['FORMAT', 'V2_FORMAT', 'LEGACY_FORMAT', 'STATE_FORMAT', 'TASK_FORMAT', 'VERSION',
           'TASKS_LOG', 'LOCK_NAME',
           'TaskState', 'EngineState', 'KnowledgeBaseStore', 'KnowledgeBaseLockedError',
           'build_task']

#: The lock file of a knowledge-base directory (holds the owner's PID).
LOCK_NAME = 'LOCK'


class KnowledgeBaseLockedError(KnowledgeBaseError):
    """Another process holds the knowledge base's lock (``pid``: its PID, or None)."""

    def __init__(self, message: str, pid: Optional[int]) -> None:
        super().__init__(message)
        self.pid = pid


#: Manifest format written now; :data:`V2_FORMAT` and :data:`LEGACY_FORMAT` manifests
#: are migrated on load.
FORMAT = 'elirl_ros.engine/3'
V2_FORMAT = 'elirl_ros.engine/2'
LEGACY_FORMAT = 'elirl_ros.engine/1'
#: :mod:`elirl_ros.core.io` format of the engine-state file, and its version (the
#: task files of :data:`V2_FORMAT` had :data:`TASK_FORMAT`, version 2).
STATE_FORMAT = 'elirl_ros.engine.state'
TASK_FORMAT = 'elirl_ros.engine.task'
VERSION = 3
#: The append-only log of task descriptions (:mod:`elirl_ros.engine.journal` records).
TASKS_LOG = 'tasks.bin'

_DEMO_SCALARS = ('task_id', 'kind', 'state_dim', 'action_dim', 'stamp_ns')
_DEMO_ARRAYS = ('states', 'actions', 'state_sequence', 'action_sequence')
_FIT_SCALARS = ('task_id', 'group_id', 'base_learner', 'n_demos', 'nll', 'converged',
                'fitter_id', 'task_digest', 'stamp_ns')


@dataclasses.dataclass
class TaskState:
    """
    Engine-side state of one described task.

    ``model`` is what its kind builds from ``spec`` (not stored: a loaded task
    builds it on first use, so resuming does not build every task's model);
    ``demos`` the validated demonstrations fitted so far; ``alpha`` (d,) the last
    base-learner optimum (None before the first fit).
    """

    spec: TaskSpec
    _model: Any = dataclasses.field(default=None, repr=False)
    demos: List[Demo] = dataclasses.field(default_factory=list)
    alpha: Optional[np.ndarray] = None
    n_fit: int = 0
    converged: bool = False
    nll: float = float('nan')
    iterations: int = 0
    fitted: bool = False
    #: Where its (alpha, hessian) come from: '' (not yet), 'demos' (fitted here) or
    #: 'fits' (TaskFit messages from a fitter); one source per task.
    source: str = ''

    @property
    def model(self) -> Any:
        """The kind's model of ``spec`` (built on first use)."""
        if self._model is None:
            kind = find_kind(self.spec.kind)
            if kind is None:
                raise ValueError(unsupported_message(self.spec.task_id, self.spec.kind))
            self._model = kind.build_model(self.spec)
        return self._model


@dataclasses.dataclass
class EngineState:
    """Everything the engine persists besides the lifelong learner."""

    tasks: 'OrderedDict[str, TaskState]' = dataclasses.field(default_factory=OrderedDict)
    groups: Dict[str, int] = dataclasses.field(default_factory=dict)
    pending: 'OrderedDict[str, List[DemoRecord]]' = dataclasses.field(
        default_factory=OrderedDict)
    buffered: List[DemoRecord] = dataclasses.field(default_factory=list)
    version: int = 0
    fits: int = 0
    demos_accepted: int = 0
    rejects: 'Counter[str]' = dataclasses.field(default_factory=Counter)
    last_error: str = ''
    #: Fits (FitRecord) accepted, and those held for tasks not described yet.
    fits_accepted: int = 0
    buffered_fits: List[FitRecord] = dataclasses.field(default_factory=list)
    #: (arrival sequence number, FitRecord) accepted and not yet applied. Always
    #: empty when saved: the engine saves at the end of a step.
    pending_fits: List[Tuple[int, FitRecord]] = dataclasses.field(default_factory=list)


def build_task(spec: TaskSpec) -> TaskState:
    """Build a task's state from its description (ValueError if its kind is unknown)."""
    kind = find_kind(spec.kind)
    if kind is None:
        raise ValueError(unsupported_message(spec.task_id, spec.kind))
    return TaskState(spec, kind.build_model(spec))


def _read_pid(fd: int) -> Optional[int]:
    try:
        text = os.pread(fd, 64, 0).decode('ascii', 'replace').strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


@functools.lru_cache(maxsize=8)
def _upper_indices(d: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return ``np.triu_indices(d)`` (cached: every update of a knowledge base has one d)."""
    return np.triu_indices(d)


def pack_symmetric(hessian: Any) -> Optional[np.ndarray]:
    """
    Return the upper triangle (d (d + 1) / 2,) of an exactly symmetric (d, d) matrix.

    Row by row (``np.triu_indices`` order); None when ``hessian`` is not a square
    float matrix equal to its transpose bit for bit (the log then keeps all of it,
    so that a replay observes exactly the array the live engine observed).
    """
    H = np.asarray(hessian)
    if (H.ndim != 2 or H.shape[0] != H.shape[1] or H.dtype != np.float64
            or not np.array_equal(H, H.T)):
        return None
    packed: np.ndarray = H[_upper_indices(H.shape[0])]
    return packed


def unpack_symmetric(packed: np.ndarray, d: int, where: str) -> np.ndarray:
    """
    Return the (d, d) symmetric matrix whose upper triangle is ``packed`` (d (d + 1) / 2,).

    The inverse of :func:`pack_symmetric`, bit for bit; a wrong length is a
    :class:`KnowledgeBaseError` naming ``where``.
    """
    if d < 0 or packed.shape != (d * (d + 1) // 2,):
        raise KnowledgeBaseError(f'{where}: a packed Hessian of d = {d} has '
                                 f'{d * (d + 1) // 2} entries; got shape {packed.shape}')
    H = np.empty((d, d))
    rows, cols = _upper_indices(d)
    H[rows, cols] = packed
    H[cols, rows] = packed
    return H


def _json_float(x: float) -> Any:
    return x if math.isfinite(x) else repr(x)


def _counters(state: EngineState) -> Dict[str, Any]:
    return {'version': state.version, 'fits': state.fits,
            'demos_accepted': state.demos_accepted, 'fits_accepted': state.fits_accepted,
            'rejects': dict(state.rejects), 'last_error': state.last_error}


def _set_counters(state: EngineState, c: Mapping[str, Any]) -> None:
    state.version = int(c['version'])
    state.fits = int(c['fits'])
    state.demos_accepted = int(c['demos_accepted'])
    state.fits_accepted = int(c['fits_accepted'])
    state.rejects = Counter(c['rejects'])
    state.last_error = str(c['last_error'])


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with :func:`elirl_ros.core.io.atomic_write`."""
    path = Path(path)
    atomic_write(path, lambda f: f.write(data), prefix=f'.{path.name}.', suffix='.tmp')


def _read(path: Path, fmt: str, versions: Tuple[int, ...] = (VERSION,)
          ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    try:
        header: Dict[str, Any]
        arrays: Dict[str, np.ndarray]
        header, arrays = read_checked_npz(path, expected_format=fmt,
                                          supported_versions=versions)
    except (StateFileError, OSError) as exc:
        raise KnowledgeBaseError(f'knowledge base file {path}: {exc}') from None
    return header, arrays


class KnowledgeBaseStore:
    """
    Saves and loads an :class:`EngineState` and its learner in one directory.

    Parameters
    ----------
    directory : str or Path
        The knowledge base (created on the first save).
    config : EngineConfig
        Its :meth:`~EngineConfig.learning_params` are stored and must match on load.
    factory : LearnerFactory
        Loads the saved lifelong learner.
    snapshot_every : int, default 1
        Write a full snapshot every this many updates of L; in between,
        :meth:`commit` appends the step to the update log
        (:mod:`elirl_ros.engine.journal`), so the bytes written per update do not
        grow with the number of tasks. 1: every save is a snapshot (no log).

    """

    def __init__(self, directory: 'str | Path', config: EngineConfig,
                 factory: LearnerFactory, *, snapshot_every: int = 1) -> None:
        if isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int) \
                or snapshot_every < 1:
            raise ValueError(f'snapshot_every must be an integer >= 1; got '
                             f'snapshot_every={snapshot_every!r}')
        self.directory = Path(directory)
        self.config = config
        self.factory = factory
        self.snapshot_every = snapshot_every
        self.generation = 0
        self._tasks_logged = 0        # descriptions in the task log's valid prefix
        self._tasks_bytes: Optional[int] = None  # that prefix's length (None: no log yet)
        self._logged = 0              # updates in the log since the snapshot
        self._log_bytes: Optional[int] = None   # valid length of the log (None: none yet)
        self._must_snapshot = False   # after a failed append
        self._unsynced = 0            # log records written since its last fsync
        #: bytes written by the last :meth:`commit` (snapshot or log record)
        self.last_write_bytes = 0
        self._lock_fd: Optional[int] = None

    # ---------------------------------------------------------------- guard
    @property
    def lock_path(self) -> Path:
        """``<directory>/LOCK``."""
        return self.directory / LOCK_NAME

    @property
    def locked(self) -> bool:
        """Whether this store holds the directory's lock."""
        return self._lock_fd is not None

    def check_writable(self) -> None:
        """
        Create the directory if needed and write, fsync and remove a probe file there.

        Raises
        ------
        KnowledgeBaseError
            Naming the directory and the OS error if it cannot be created or written.

        """
        d = self.directory
        if d.exists() and not d.is_dir():
            raise KnowledgeBaseError(f'knowledge base {d} is not a directory')
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise KnowledgeBaseError(
                f'knowledge base directory {d} cannot be created: {exc.strerror or exc} '
                f'({type(exc).__name__})') from None
        try:
            fd, probe = tempfile.mkstemp(prefix='.write-probe-', dir=d)
            try:
                os.write(fd, b'elirl_ros write probe\n')
                os.fsync(fd)
            finally:
                os.close(fd)
                os.unlink(probe)
        except OSError as exc:
            raise KnowledgeBaseError(
                f'knowledge base directory {d} is not writable: {exc.strerror or exc} '
                f'({type(exc).__name__}, errno {exc.errno})') from None

    def acquire(self) -> None:
        """
        Check the directory is writable, then take its exclusive lock (see the module doc).

        Idempotent. Raises :class:`KnowledgeBaseError` if the directory is not
        writable and :class:`KnowledgeBaseLockedError` (naming the holder's PID) if
        another process holds the lock.
        """
        if self._lock_fd is not None:
            return
        self.check_writable()
        path = self.lock_path
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise KnowledgeBaseError(f'cannot open the lock file {path}: {exc}') from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise KnowledgeBaseError(f'cannot lock {path}: {exc}') from None
            who = f'PID {holder}' if holder is not None else 'a process of unknown PID'
            raise KnowledgeBaseLockedError(
                f'knowledge base {self.directory} is in use by another learner ({who} holds '
                f'{path}); stop it or use another knowledge_base directory', holder) from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f'{os.getpid()}\n'.encode(), 0)
            os.fsync(fd)
        except OSError as exc:
            os.close(fd)
            raise KnowledgeBaseError(f'cannot write the lock file {path}: {exc}') from None
        self._lock_fd = fd

    def release(self) -> None:
        """Release the lock if held (the LOCK file stays; a dead holder's lock is void)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    @property
    def log_path(self) -> Path:
        """The update log of the current generation, ``log-<generation>.bin``."""
        return self.directory / f'log-{self.generation:08d}.bin'

    def commit(self, state: EngineState, learner: Optional[LifelongLearner],
               delta: Delta) -> None:
        """
        Persist a step: append ``delta`` to the update log, or write a snapshot.

        A snapshot (:meth:`save`) is written when there is none yet, when
        ``snapshot_every`` updates are logged, or after a failed append (whose
        torn record, if any, the new generation leaves behind). A log record
        carries the descriptions of the step's new tasks itself (one file
        appended and fsynced per step); the next snapshot moves them to the
        task log.
        """
        n = len(delta.updates)
        if (self.snapshot_every <= 1 or self.generation == 0 or self._must_snapshot
                or self._logged + n >= self.snapshot_every):
            self.save(state, learner)
            return
        specs = [state.tasks[tid].spec for tid in delta.new_tasks]
        spec_meta, arrays = _spec_members(specs, 'n')
        header: Dict[str, Any] = {
            'kind': 'step', 'new_tasks': list(delta.new_tasks), 'specs': spec_meta,
            'reencoded': delta.reencoded, 'updates': [], 'counters': _counters(state)}
        for i, u in enumerate(delta.updates):
            header['updates'].append({'task_id': u.task_id, 'n_fit': u.n_fit,
                                      'converged': u.converged, 'nll': _json_float(u.nll),
                                      'iterations': u.iterations, 'source': u.source,
                                      'demo_arrays': sorted(u.new_demos)})
            if u.note is not None:
                header['updates'][-1]['note'] = u.note
            arrays[f'u{i}.alpha'] = u.alpha
            packed = pack_symmetric(u.hessian)
            if packed is None:
                arrays[f'u{i}.hessian'] = u.hessian
            else:   # an exactly symmetric Hessian: its upper triangle, half the bytes
                header['updates'][-1]['hessian_d'] = int(np.shape(u.hessian)[0])
                arrays[f'u{i}.hessian_upper'] = packed
            for name, arr in u.new_demos.items():
                arrays[f'u{i}.{name}'] = arr
        if delta.buffers_changed:
            bh, ba = self._buffer_members(state)
            header['buffers'] = bh
            arrays.update(ba)
        record = encode_record(header, arrays)
        group = max(1, int(getattr(self.config, 'log_sync_every', 1)))
        fsync = self._unsynced + 1 >= group
        try:
            self._log_bytes = append_record(self.log_path, record, valid_bytes=self._log_bytes,
                                            fsync=fsync)
        except OSError:
            self._must_snapshot = True
            raise
        self._unsynced = 0 if fsync else self._unsynced + 1
        self._logged += n
        self.last_write_bytes = len(record)

    def sync(self) -> None:
        """Flush the update log to disk if records were written since the last flush."""
        if self._unsynced and self._log_bytes is not None:
            fd = os.open(self.log_path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self._unsynced = 0

    @property
    def manifest_path(self) -> Path:
        """``<directory>/MANIFEST.json``."""
        return self.directory / 'MANIFEST.json'

    @property
    def tasks_path(self) -> Path:
        """The append-only log of task descriptions, ``<directory>/tasks.bin``."""
        return self.directory / TASKS_LOG

    def exists(self) -> bool:
        """Whether a knowledge base has been saved here."""
        return self.manifest_path.exists()

    # ---------------------------------------------------------------- save
    def save(self, state: EngineState, learner: Optional[LifelongLearner]) -> None:
        """
        Write a new generation, then the manifest naming it; drop older generations.

        The descriptions of tasks the task log does not hold yet are appended to
        it first (one record); the manifest names the log's valid length.
        """
        kb = self.directory
        kb.mkdir(parents=True, exist_ok=True)
        gen = self.generation + 1
        written = 0
        if self._tasks_logged < len(state.tasks):
            new = [t.spec for t in itertools.islice(state.tasks.values(),
                                                    self._tasks_logged, None)]
            meta, arrays = _spec_members(new, 's')
            record = encode_record({'kind': 'tasks', 'specs': meta}, arrays)
            if self._tasks_bytes is None and self.tasks_path.exists():
                self.tasks_path.unlink()   # no manifest names it: left by a crashed first save
            self._tasks_bytes = append_record(self.tasks_path, record,
                                              valid_bytes=self._tasks_bytes)
            self._tasks_logged += len(new)
            written += len(record)
        files: Dict[str, str] = {}
        digests: Dict[str, str] = {}
        if learner is not None:
            name = f'elirl-{gen:08d}.npz'
            learner.save(str(kb / name))
            if not (kb / name).is_file():
                raise KnowledgeBaseError(f'the learner did not save {kb / name}')
            files['elirl'], digests['elirl'] = name, _sha256_file(kb / name)
        name = f'engine-{gen:08d}.npz'
        header, arrays = self._state_members(state)
        write_checked_npz(kb / name, header, arrays)
        files['engine'], digests['engine'] = name, _sha256_file(kb / name)
        manifest = {'format': FORMAT, 'generation': gen, 'files': files, 'sha256': digests,
                    'tasks': {'log': TASKS_LOG, 'count': self._tasks_logged,
                              'bytes': self._tasks_bytes or 0}}
        _atomic_write(self.manifest_path,
                      json.dumps(manifest, indent=1, sort_keys=True).encode())
        self.generation = gen
        self._logged, self._log_bytes, self._must_snapshot = 0, None, False
        self._unsynced = 0
        self.last_write_bytes = written + sum((kb / f).stat().st_size for f in files.values())
        keep = set(files.values())
        for p in kb.iterdir():
            if p.name not in keep and (p.name.startswith(('elirl-', 'engine-'))
                                       and p.suffix == '.npz'
                                       or p.name.startswith('log-') and p.suffix == '.bin'):
                try:
                    p.unlink()
                except OSError:
                    pass

    @staticmethod
    def _buffer_members(state: EngineState) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
        """Return the held demonstrations and fits (tasks not described yet) for a log record."""
        arrays: Dict[str, np.ndarray] = {}
        demos, fits = [], []
        for j, d in enumerate(state.buffered):
            demos.append({f: getattr(d, f) for f in _DEMO_SCALARS})
            for name in _DEMO_ARRAYS:
                arrays[f'b{j}.{name}'] = np.asarray(getattr(d, name))
        for j, fit in enumerate(state.buffered_fits):
            fits.append({f: getattr(fit, f) for f in _FIT_SCALARS})
            fits[-1]['nll'] = _json_float(fit.nll)
            arrays[f'f{j}.alpha'] = fit.alpha
            arrays[f'f{j}.hessian'] = fit.hessian
        return {'demos': demos, 'fits': fits}, arrays

    @staticmethod
    def _load_buffers(state: EngineState, header: Mapping[str, Any],
                      arrays: Mapping[str, np.ndarray]) -> None:
        state.buffered = [
            DemoRecord(**{**dm, **{n: arrays[f'b{j}.{n}'] for n in _DEMO_ARRAYS}})
            for j, dm in enumerate(header['demos'])]
        state.buffered_fits = [
            FitRecord(**{**fm, 'nll': float(fm['nll'])}, alpha=arrays[f'f{j}.alpha'],
                      hessian=arrays[f'f{j}.hessian'])
            for j, fm in enumerate(header['fits'])]

    def _replay_log(self, state: EngineState, learner: Optional[LifelongLearner],
                    v2: bool = False) -> Optional[LifelongLearner]:
        """
        Re-apply the update log of the loaded generation (see :mod:`.journal`).

        ``v2``: a log of the ``elirl_ros.engine/2`` layout, whose records name
        each new task's description file (``[task_id, file, sha256]``) instead
        of carrying the description.
        """
        path = self.log_path
        if not path.exists():
            return learner
        try:
            records, valid, _torn = read_log(path)
        except (LogError, OSError, ValueError, KeyError) as exc:
            raise KnowledgeBaseError(f'update log {path}: {exc}') from None
        kb = self.directory
        bases: Dict[int, Any] = {}    # kind -> base learner (made when a mode reads one)

        def data(task: TaskState) -> EngineTaskData:
            def base() -> Any:
                if task.spec.kind not in bases:
                    kind = find_kind(task.spec.kind)
                    assert kind is not None
                    bases[task.spec.kind] = kind.make_learner(self.config)
                return bases[task.spec.kind]
            return EngineTaskData(task, base, task.demos, state.tasks)

        for header, arrays in records:
            if v2:
                specs = [_read_spec_file(kb, tname, tdigest, tid)
                         for tid, tname, tdigest in header['new_tasks']]
            else:
                specs = _specs_from(header['specs'], arrays, 'n')
                if [s.task_id for s in specs] != list(header['new_tasks']):
                    raise KnowledgeBaseError(f'update log {path}: the descriptions do not '
                                             'match the record\'s new tasks')
            for spec in specs:
                state.tasks[spec.task_id] = _lazy_task(spec, f'update log {path}')
                state.groups.setdefault(spec.group_id, spec.feature_dim)
            for i, u in enumerate(header['updates']):
                task = state.tasks[u['task_id']]
                if learner is None:
                    learner = self.factory.new(self.config)
                alpha = arrays[f'u{i}.alpha']
                if u['demo_arrays']:
                    kind = find_kind(task.spec.kind)
                    assert kind is not None
                    task.demos = list(task.demos) + kind.unpack_demos(
                        {n: arrays[f'u{i}.{n}'] for n in u['demo_arrays']})
                if 'note' in u:   # what the learner keeps besides the fit (selection)
                    learner.expect_note(u['note'])
                # the logged fit as it was observed, with all demonstrations up to it
                if 'hessian_d' in u:
                    hessian = unpack_symmetric(arrays[f'u{i}.hessian_upper'],
                                               int(u['hessian_d']), f'update log {path}')
                else:
                    hessian = arrays[f'u{i}.hessian']
                learner.observe_fit(u['task_id'], TaskFit(
                    alpha=alpha, hessian=hessian, n_demos=int(u['n_fit']),
                    nll=float(u['nll']), iterations=int(u['iterations']),
                    converged=bool(u['converged'])), data(task), refit=False)
                task.alpha = alpha.copy()
                task.n_fit, task.converged = int(u['n_fit']), bool(u['converged'])
                task.nll, task.iterations = float(u['nll']), int(u['iterations'])
                task.fitted, task.source = True, str(u['source'])
                self._logged += 1
            if header['reencoded'] and learner is not None:
                learner.reencode({tid: data(t) for tid, t in state.tasks.items() if t.fitted})
            if 'buffers' in header:
                self._load_buffers(state, header['buffers'], arrays)
            _set_counters(state, header['counters'])
        self._log_bytes = valid
        return learner

    def _state_members(self, state: EngineState
                       ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
        """
        Return the engine file's header and arrays.

        Per-task arrays are stacked, not one member per task: ``task.alpha`` is
        the tasks' alphas concatenated (``alpha_len`` entries each, in the task
        list), and each packed demonstration array ``name`` (of dtype ``dt``)
        of every task is flattened into ``demos.<name>.<dt>``, the task's
        ``demos`` entry listing ``[name, dt, shape]``.
        """
        arrays: Dict[str, np.ndarray] = {}
        tasks_meta = []
        alphas: List[np.ndarray] = []
        stacks: Dict[str, List[np.ndarray]] = {}
        for tid, t in state.tasks.items():
            demo_meta = []
            if t.demos:
                kind = find_kind(t.spec.kind)
                assert kind is not None, t.spec.kind  # only registered kinds are stored
                for name, arr in kind.pack_demos(t.demos).items():
                    arr = np.asarray(arr)
                    key = f'demos.{name}.{arr.dtype.str}'
                    stacks.setdefault(key, []).append(arr.reshape(-1))
                    demo_meta.append([name, arr.dtype.str, list(arr.shape)])
            if t.alpha is not None:
                alphas.append(np.asarray(t.alpha, dtype=np.float64).reshape(-1))
            tasks_meta.append({'task_id': tid, 'n_fit': t.n_fit, 'converged': t.converged,
                               'nll': _json_float(t.nll), 'iterations': t.iterations,
                               'fitted': t.fitted, 'source': t.source, 'demos': demo_meta,
                               'alpha_len': -1 if t.alpha is None else int(t.alpha.size)})
        arrays['task.alpha'] = np.concatenate(alphas) if alphas else np.zeros(0)
        for key, parts in stacks.items():
            arrays[key] = np.concatenate(parts)
        demo_meta_bp: Dict[str, List[Dict[str, Any]]] = {}
        pending = [d for ds in state.pending.values() for d in ds]
        for prefix, demos in (('b', state.buffered), ('p', pending)):
            demo_meta_bp[prefix] = []
            for j, d in enumerate(demos):
                demo_meta_bp[prefix].append({f: getattr(d, f) for f in _DEMO_SCALARS})
                for name in _DEMO_ARRAYS:
                    arrays[f'{prefix}{j}.{name}'] = np.asarray(getattr(d, name))
        fit_meta = []
        for j, fit in enumerate(state.buffered_fits):
            fit_meta.append({f: getattr(fit, f) for f in _FIT_SCALARS})
            fit_meta[-1]['nll'] = _json_float(fit.nll)
            arrays[f'f{j}.alpha'] = fit.alpha
            arrays[f'f{j}.hessian'] = fit.hessian
        header = {
            'format': STATE_FORMAT, 'version': VERSION,
            'config': self.config.learning_params(),
            'state_version': state.version, 'fits': state.fits,
            'demos_accepted': state.demos_accepted,
            'rejects': dict(state.rejects), 'last_error': state.last_error,
            'groups': state.groups, 'tasks': tasks_meta,
            'buffered': demo_meta_bp['b'], 'pending': demo_meta_bp['p'],
            'fits_accepted': state.fits_accepted, 'buffered_fits': fit_meta,
        }
        return header, arrays

    # ---------------------------------------------------------------- load
    def _read_task_log(self, entry: Any) -> List[TaskSpec]:
        """Read the first ``entry['bytes']`` bytes of the task log: ``entry['count']`` specs."""
        if not isinstance(entry, dict) or entry.get('log') != TASKS_LOG:
            raise KnowledgeBaseError(f'{self.manifest_path} names no task log ({entry!r})')
        count, nbytes = int(entry['count']), int(entry['bytes'])
        if count == 0:
            return []
        path = self.tasks_path
        try:
            records, valid, torn = read_log(path, limit=nbytes)
        except FileNotFoundError:
            raise KnowledgeBaseError(f'knowledge base file {path} is missing') from None
        except (LogError, OSError, ValueError, KeyError) as exc:
            raise KnowledgeBaseError(f'task log {path}: {exc}') from None
        specs: List[TaskSpec] = []
        for header, arrays in records:
            specs += _specs_from(header['specs'], arrays, 's')
        if torn or valid != nbytes or len(specs) != count:
            raise KnowledgeBaseError(
                f'task log {path} holds {len(specs)} complete descriptions in {valid} bytes; '
                f'MANIFEST.json expects {count} in {nbytes} bytes (cut short or modified)')
        self._tasks_logged, self._tasks_bytes = count, nbytes
        return specs

    def load(self) -> Tuple[EngineState, Optional[LifelongLearner]]:
        """
        Read the generation the manifest names (migrating an older layout).

        Raises
        ------
        KnowledgeBaseError
            If a file is missing, unreadable or fails its digest, the manifest has
            another format, or the knowledge base was learned with other parameters.

        """
        kb, mpath = self.directory, self.manifest_path
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise KnowledgeBaseError(f'{mpath} is unreadable: {exc}') from None
        fmt = manifest.get('format') if isinstance(manifest, dict) else manifest
        if fmt not in (FORMAT, V2_FORMAT, LEGACY_FORMAT):
            raise KnowledgeBaseError(
                f'{mpath} has format {fmt!r}; expected {LEGACY_FORMAT!r} or {V2_FORMAT!r} '
                f'(earlier layouts, migrated on load) or {FORMAT!r}')
        legacy, v2 = fmt == LEGACY_FORMAT, fmt == V2_FORMAT
        files = manifest.get('files', {})
        checks = [(kb / name, manifest['sha256'].get(key)) for key, name in files.items()]
        task_files: List[Any] = manifest.get('tasks', []) if legacy or v2 else []
        checks += [(kb / name, digest) for name, digest in task_files]
        for path, digest in checks:
            if not path.is_file():
                raise KnowledgeBaseError(f'knowledge base file {path} is missing')
            if _sha256_file(path) != digest:
                raise KnowledgeBaseError(
                    f'knowledge base file {path} does not match its SHA-256 in MANIFEST.json '
                    '(corrupt or modified)')
        if 'engine' not in files:
            raise KnowledgeBaseError(f'{mpath} names no engine state file')
        if legacy:
            header, arrays = _read_legacy(kb / files['engine'])
            header['state_version'] = header.pop('version')
        else:
            header, arrays = _read(kb / files['engine'], STATE_FORMAT, (2,) if v2 else (VERSION,))
        saved, now = header['config'], self.config.learning_params()
        if saved != now:
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise KnowledgeBaseError(
                f'knowledge base {kb} was learned with different parameters {diff} '
                f'(saved {[saved.get(k) for k in diff]}, configured '
                f'{[now.get(k) for k in diff]}); '
                'use another knowledge_base directory or the same parameters')
        if legacy or v2:
            if len(task_files) != len(header['tasks']):
                raise KnowledgeBaseError(f'{mpath} lists {len(task_files)} task files; the '
                                         f'engine state has {len(header["tasks"])} tasks')
            specs = [_read_spec_file(kb, tname, None, None, legacy=legacy)
                     for tname, _ in task_files]
        else:
            specs = self._read_task_log(manifest.get('tasks'))
            if len(specs) != len(header['tasks']):
                raise KnowledgeBaseError(f'{self.tasks_path} holds {len(specs)} task '
                                         f'descriptions; the engine state has '
                                         f'{len(header["tasks"])} tasks')
        learner = self.factory.load(str(kb / files['elirl'])) if 'elirl' in files else None
        state = EngineState()
        if legacy or v2:
            _load_tasks_v2(state, header, arrays, specs, kb)
        else:
            _load_tasks(state, header, arrays, specs, kb / files['engine'])

        def demo(prefix: str, dm: Mapping[str, Any]) -> DemoRecord:
            fields: Dict[str, Any] = dict(dm)
            fields.update((n, arrays[f'{prefix}.{n}']) for n in _DEMO_ARRAYS)
            return DemoRecord(**fields)

        state.buffered = [demo(f'b{j}', dm) for j, dm in enumerate(header['buffered'])]
        for k, dm in enumerate(header['pending']):
            state.pending.setdefault(dm['task_id'], []).append(demo(f'p{k}', dm))
        state.groups = dict(header['groups'])
        state.version = header['state_version']
        state.fits = header['fits']
        state.demos_accepted = header['demos_accepted']
        state.rejects = Counter(header['rejects'])
        state.last_error = header['last_error']
        state.fits_accepted = int(header.get('fits_accepted', 0))
        state.buffered_fits = [
            FitRecord(**{**fm, 'nll': float(fm['nll'])}, alpha=arrays[f'f{j}.alpha'],
                      hessian=arrays[f'f{j}.hessian'])
            for j, fm in enumerate(header.get('buffered_fits', []))]
        self.generation = int(manifest.get('generation', 0))
        if not legacy:
            learner = self._replay_log(state, learner, v2=v2)
        if legacy or v2:  # migrate: rewrite in the current layout, then drop the old files
            self._tasks_logged, self._tasks_bytes = 0, None
            if self.tasks_path.exists():   # left by an interrupted migration
                self.tasks_path.unlink()
            self.save(state, learner)
            # the manifest's task files, and (v2) those only the update log named
            old = {kb / tname for tname, _ in task_files}
            old.update((kb / 'tasks').glob('spec-*.npz') if v2 else ())
            for path in old:
                try:
                    path.unlink()
                except OSError:
                    pass
            try:
                (kb / 'tasks').rmdir()
            except OSError:
                pass
        return state, learner


def _spec_members(specs: List[TaskSpec], prefix: str
                  ) -> Tuple[List[Dict[str, Any]], Dict[str, np.ndarray]]:
    """Return task descriptions as record members: scalars (JSON) and ``<prefix><j>.<array>``."""
    meta: List[Dict[str, Any]] = []
    arrays: Dict[str, np.ndarray] = {}
    for j, spec in enumerate(specs):
        meta.append(spec.scalars())
        for name in TaskSpec._ARRAYS:
            arrays[f'{prefix}{j}.{name}'] = np.asarray(getattr(spec, name))
    return meta, arrays


def _specs_from(meta: List[Mapping[str, Any]], arrays: Mapping[str, np.ndarray],
                prefix: str) -> List[TaskSpec]:
    """Invert :func:`_spec_members`."""
    out = []
    for j, m in enumerate(meta):
        fields: Dict[str, Any] = dict(m)
        fields.update((n, arrays[f'{prefix}{j}.{n}']) for n in TaskSpec._ARRAYS)
        out.append(TaskSpec(**fields))
    return out


def _lazy_task(spec: TaskSpec, where: Any) -> TaskState:
    """Return a loaded task's state; its model is built on first use (checked when saved)."""
    if find_kind(spec.kind) is None:
        raise KnowledgeBaseError(f'{where}: {unsupported_message(spec.task_id, spec.kind)}')
    return TaskState(spec, None)


def _load_tasks(state: EngineState, header: Mapping[str, Any],
                arrays: Mapping[str, np.ndarray], specs: List[TaskSpec], where: Path) -> None:
    """Fill ``state.tasks`` from an engine file of this layout (stacked arrays)."""
    alphas = arrays['task.alpha']
    apos = 0
    pos: Dict[str, int] = {}
    for tm, spec in zip(header['tasks'], specs):
        if spec.task_id != tm['task_id']:
            raise KnowledgeBaseError(f'the task log holds task {spec.task_id!r} where {where} '
                                     f'expects {tm["task_id"]!r}')
        task = _lazy_task(spec, where)
        if tm['demos']:
            kind = find_kind(spec.kind)
            assert kind is not None
            packed = {}
            for name, dt, shape in tm['demos']:
                key = f'demos.{name}.{dt}'
                start = pos.get(key, 0)
                n = int(np.prod(shape)) if shape else 1
                packed[name] = arrays[key][start:start + n].reshape(shape)
                pos[key] = start + n
            task.demos = kind.unpack_demos(packed)
        if tm['alpha_len'] >= 0:
            task.alpha = alphas[apos:apos + tm['alpha_len']].copy()
            apos += tm['alpha_len']
        _set_task_stats(task, tm)
        state.tasks[spec.task_id] = task


def _load_tasks_v2(state: EngineState, header: Mapping[str, Any],
                   arrays: Mapping[str, np.ndarray], specs: List[TaskSpec], kb: Path) -> None:
    """Fill ``state.tasks`` from an engine file of the v1 / v2 layouts (members per task)."""
    per_task: Dict[str, Dict[str, np.ndarray]] = {}
    for key, value in arrays.items():   # one pass: 't<i>.<name>' -> per_task['t<i>'][name]
        head, dot, name = key.partition('.')
        if dot and head.startswith('t'):
            per_task.setdefault(head, {})[name] = value
    for i, (tm, spec) in enumerate(zip(header['tasks'], specs)):
        if spec.task_id != tm['task_id']:
            raise KnowledgeBaseError(
                f'{kb}: task file {i} holds task {spec.task_id!r}; expected {tm["task_id"]!r}')
        try:
            task = build_task(spec)
        except ValueError as exc:
            raise KnowledgeBaseError(f'{kb}: {exc}') from None
        kind = find_kind(spec.kind)
        assert kind is not None
        members = dict(per_task.get(f't{i}', {}))
        alpha = members.pop('alpha', None)
        task.demos = kind.unpack_demos(members)
        task.alpha = alpha.copy() if tm['has_alpha'] and alpha is not None else None
        _set_task_stats(task, tm)
        state.tasks[spec.task_id] = task


def _set_task_stats(task: TaskState, tm: Mapping[str, Any]) -> None:
    task.n_fit = tm['n_fit']
    task.converged = tm['converged']
    task.nll = float(tm['nll'])
    task.iterations = tm['iterations']
    task.fitted = tm['fitted']
    task.source = str(tm.get('source', 'demos' if tm['fitted'] else ''))


def _read_spec_file(kb: Path, tname: str, digest: Optional[str], tid: Optional[str], *,
                    legacy: bool = False) -> TaskSpec:
    """Read one task-description file of the v1 / v2 layouts (``digest``: check it first)."""
    if digest is not None and _sha256_file(kb / tname) != digest:
        raise KnowledgeBaseError(f'knowledge base file {kb / tname} does not match its '
                                 'SHA-256 in the update log')
    if legacy:
        tmeta, tarrays = _read_legacy(kb / tname)
    else:
        tmeta, tarrays = _read(kb / tname, TASK_FORMAT, (2,))
    fields: Dict[str, Any] = dict(tmeta['spec'])
    fields.update((n, tarrays[n]) for n in TaskSpec._ARRAYS)
    spec = TaskSpec(**fields)
    if tid is not None and spec.task_id != tid:
        raise KnowledgeBaseError(f'{kb / tname} holds task {spec.task_id!r}; '
                                 f'the update log expects {tid!r}')
    return spec


# ------------------------------------------------------------------ legacy layout

def _legacy_checksum(arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read_legacy(path: Path) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """Read and verify an ``elirl_ros.engine/1`` npz (``meta`` JSON + ``checksum``)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise KnowledgeBaseError(f'{path} is unreadable: {exc}') from None
    checksum = str(arrays.pop('checksum', ''))
    if 'meta' not in arrays or checksum != _legacy_checksum(arrays):
        raise KnowledgeBaseError(f'{path} fails its checksum (corrupt or modified)')
    meta: Dict[str, Any] = json.loads(str(arrays.pop('meta')))
    if meta.get('format') != LEGACY_FORMAT:
        raise KnowledgeBaseError(f'{path} has format {meta.get("format")!r}; '
                                 f'expected {LEGACY_FORMAT!r}')
    return meta, arrays
