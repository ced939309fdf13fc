"""
The knowledge base's append-only update log: what changed since the last snapshot.

With ``snapshot_every = n > 1`` the store (:mod:`elirl_ros.engine.store`) writes a
full snapshot (the checked :mod:`elirl_ros.core.io` files) only every ``n``
updates and, in between, appends one record per saved step to
``log-<generation>.bin``: the step's :class:`Delta` -- the tasks described since
the last save, every ELIRL update's inputs (task, alpha (d,), per-demonstration
Hessian (d, d), fit statistics, the demonstrations it added), whether the codes
were re-encoded, the held (buffered) messages when they changed, and the
engine's counters. A Hessian that equals its transpose bit for bit (what the base
learners produce) is kept as its upper triangle, ``u<i>.hessian_upper`` with
its ``hessian_d`` in the update's header (half the bytes: 193 KB instead of
382 KB at d = 218; ``store.pack_symmetric``); any other is kept whole,
``u<i>.hessian``, so the replay observes the same array either way. A record's
size depends on d, k and what the step did, not on the number of tasks, so the
bytes written per update stay flat.

Resuming loads the snapshot and re-applies the log's records in order: each
update is ``LifelongLearner.observe(task_id, alpha, hessian)`` with the logged
arrays, the same call on the same state as the live engine made, so the
resumed L, codes and theta are bit-identical (no solve is skipped or
approximated; the resume cost is one ELIRL update per logged update). A learner
that needs more than the fit to redo an update (``select_configuration``: the
task's held-out scores) puts it in the update's ``note``
(``LifelongBase.update_note``), handed back before the replayed observe, so a
replay fits no folds; records without one are exactly as before.

File layout: the 8-byte magic :data:`LOG_MAGIC`, then records, each
``RECORD_MAGIC (4 bytes) | body length (uint64 LE) | SHA-256 of the body (32
bytes) | body``; the body is ``JSON length (uint64 LE) | JSON | array bytes``,
the JSON holding the record's header and, per array, its name, dtype and shape
(little-endian ``<f8`` / ``<i8`` / ``<b1`` only; no pickle). A record cut short at the
end of the file (a crash while appending: that step was never reported as
saved) is dropped; a damaged record before the end is an error.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from elirl_ros.core.errors import ElirlError

__all__ = ['LOG_MAGIC', 'RECORD_MAGIC', 'Update', 'Delta', 'LogError', 'encode_record',
           'read_log', 'append_record']

LOG_MAGIC = b'ELRLOG1\n'
RECORD_MAGIC = b'ELR1'
_HEAD = struct.Struct('<4sQ32s')
_DTYPES = ('<f8', '<i8', '<b1')


class LogError(ElirlError, ValueError):
    """The update log is damaged before its end (not only cut short)."""


@dataclasses.dataclass
class Update:
    """
    One ELIRL update as the log keeps it (enough to redo it exactly).

    ``alpha`` (d,), ``hessian`` (d, d) as passed to ``observe``; ``new_demos``
    packed by the task's kind (``pack_demos``) for the demonstrations this
    update added (empty for a received fit). ``note``: what the lifelong learner
    must be handed back to redo the update (``LifelongBase.update_note``; the
    held-out scores of ``select_configuration``), None for ELIRL: a record
    without one is exactly as before.
    """

    task_id: str
    alpha: np.ndarray
    hessian: np.ndarray
    n_fit: int
    converged: bool
    nll: float
    iterations: int
    source: str
    new_demos: Dict[str, np.ndarray]
    note: Optional[Dict[str, Any]] = None


@dataclasses.dataclass
class Delta:
    """What the engine changed since its last save (reset after each save)."""

    new_tasks: List[str] = dataclasses.field(default_factory=list)
    updates: List[Update] = dataclasses.field(default_factory=list)
    reencoded: bool = False
    buffers_changed: bool = False

    def __bool__(self) -> bool:
        return bool(self.new_tasks or self.updates or self.reencoded or self.buffers_changed)


def encode_record(header: Dict[str, Any], arrays: Dict[str, np.ndarray]) -> bytes:
    """Return one framed, checksummed record (see the module docstring)."""
    specs: List[Tuple[str, str, List[int]]] = []
    blobs: List[bytes] = []
    for name, arr in arrays.items():
        a = np.asarray(arr)
        if a.dtype == bool:
            dt = '<b1'
        elif np.issubdtype(a.dtype, np.integer):
            dt = '<i8'
        else:
            dt = '<f8'
        a = np.ascontiguousarray(a, dtype=dt)
        specs.append((name, dt, list(a.shape)))
        blobs.append(a.tobytes())
    meta = json.dumps({'header': header, 'arrays': specs}, sort_keys=True).encode('utf-8')
    body = struct.pack('<Q', len(meta)) + meta + b''.join(blobs)
    return _HEAD.pack(RECORD_MAGIC, len(body), hashlib.sha256(body).digest()) + body


def _decode_body(body: bytes) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    (n,) = struct.unpack_from('<Q', body, 0)
    meta = json.loads(body[8:8 + n].decode('utf-8'))
    pos = 8 + n
    arrays: Dict[str, np.ndarray] = {}
    for name, dt, shape in meta['arrays']:
        if dt not in _DTYPES:
            raise LogError(f'array {name!r} has dtype {dt!r}; expected one of {_DTYPES}')
        count = int(np.prod(shape)) if shape else 1
        size = count * np.dtype(dt).itemsize
        arrays[name] = np.frombuffer(body, dtype=dt, count=count, offset=pos).reshape(
            shape).copy()
        pos += size
    if pos != len(body):
        raise LogError(f'record body has {len(body) - pos} trailing bytes')
    header: Dict[str, Any] = meta['header']
    return header, arrays


def read_log(path: 'str | Path', limit: Optional[int] = None
             ) -> Tuple[List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]], int, bool]:
    """
    Read every complete record of a log (of its first ``limit`` bytes if given).

    Returns
    -------
    records : list of (header, arrays)
    valid_bytes : int
        Length of the prefix holding the magic and the complete records.
    torn : bool
        Whether bytes after ``valid_bytes`` (an incomplete last record) were dropped.

    Raises
    ------
    LogError
        A wrong magic, or a record whose checksum fails although more data follows
        it (damage, not a crash while appending).

    """
    with open(path, 'rb') as f:
        data = f.read() if limit is None else f.read(limit)
    if len(data) < len(LOG_MAGIC):
        return [], 0, bool(data)
    if data[:len(LOG_MAGIC)] != LOG_MAGIC:
        raise LogError(f'{path} does not start with {LOG_MAGIC!r}: not an update log')
    pos = len(LOG_MAGIC)
    out: List[Tuple[Dict[str, Any], Dict[str, np.ndarray]]] = []
    while pos < len(data):
        if len(data) - pos < _HEAD.size:
            return out, pos, True
        magic, n, digest = _HEAD.unpack_from(data, pos)
        end = pos + _HEAD.size + n
        if magic != RECORD_MAGIC:
            raise LogError(f'{path}: no record at byte {pos} (magic {magic!r})')
        if end > len(data):
            return out, pos, True
        body = data[pos + _HEAD.size:end]
        if hashlib.sha256(body).digest() != digest:
            if end == len(data):
                return out, pos, True
            raise LogError(f'{path}: the record at byte {pos} fails its SHA-256 (corrupt)')
        out.append(_decode_body(body))
        pos = end
    return out, pos, False


def append_record(path: 'str | Path', record: bytes, *, valid_bytes: Optional[int] = None,
                  fsync: bool = True) -> int:
    """
    Append one encoded record to the log at ``path`` (creating it); return its new size.

    ``valid_bytes``: truncate the file to this length first (drops a torn tail).
    """
    path = Path(path)
    new = not path.exists()
    with open(path, 'r+b' if not new else 'wb') as f:
        if new:
            f.write(LOG_MAGIC)
        elif valid_bytes is not None:
            f.truncate(valid_bytes)
        f.seek(0, os.SEEK_END)
        f.write(record)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
        return f.tell()
