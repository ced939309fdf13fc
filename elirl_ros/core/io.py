"""
Checked, atomic array files for core state (no pickle).

A file is an uncompressed ``.npz`` archive (``numpy.savez``) holding the
caller's arrays plus two members:

* ``__header__``: a UTF-8 JSON document (uint8 array) with at least
  ``{"format": <name>, "version": <int>}`` and whatever the caller adds;
* ``__sha256__``: the hex SHA-256 digest (uint8 array) over the header bytes
  and, for every array in sorted name order, its name, dtype, shape and raw
  C-order bytes.

Reading uses ``allow_pickle=False`` and verifies the digest, so a truncated,
tampered or foreign file raises :class:`StateFileError` (a ``ValueError``)
instead of loading garbage.  Writing goes to a temporary file in the target's
directory, is flushed and fsynced, then moved into place with ``os.replace``
(and the directory fsynced): a crash mid-write leaves the previous file intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile

from typing import IO, Any, Callable, Collection, Dict, Mapping, Tuple, Union

import numpy as np
import numpy.typing as npt

from elirl_ros.core.errors import ElirlError

#: A path argument: str or os.PathLike.
PathArg = Union[str, "os.PathLike[str]"]

__all__ = ["StateFileError", "write_checked_npz", "read_checked_npz", "atomic_write"]

_HEADER = "__header__"
_DIGEST = "__sha256__"


class StateFileError(ElirlError, ValueError):
    """A state file is missing pieces, corrupt, tampered with or of another format."""


def _digest(header_bytes: bytes, arrays: Mapping[str, npt.ArrayLike]) -> str:
    h = hashlib.sha256()
    h.update(len(header_bytes).to_bytes(8, "little"))
    h.update(header_bytes)
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        meta = json.dumps([name, arr.dtype.str, list(arr.shape)]).encode()
        h.update(len(meta).to_bytes(8, "little"))
        h.update(meta)
        h.update(arr.tobytes())
    return h.hexdigest()


def write_checked_npz(path: PathArg, header: Mapping[str, Any],
                      arrays: Mapping[str, npt.ArrayLike]) -> None:
    """
    Atomically write ``arrays`` and a JSON ``header`` with a SHA-256 digest.

    Parameters
    ----------
    path : str or os.PathLike
        Target file (replaced atomically if it exists; no suffix is added).
    header : dict
        JSON-serialisable; must contain ``"format"`` and ``"version"``.
    arrays : dict of str -> ndarray
        Numeric or bool arrays (object arrays are refused).

    Raises
    ------
    ValueError
        On a reserved or non-string array name or an object-dtype array.

    """
    path = os.fspath(path)
    for name, arr in arrays.items():
        if not isinstance(name, str) or name in (_HEADER, _DIGEST) or not name:
            raise ValueError(f"invalid array name {name!r}")
        if np.asarray(arr).dtype.kind not in "biufc":
            raise ValueError(
                f"array {name!r} must be numeric or bool; got dtype {np.asarray(arr).dtype}")
    if "format" not in header or "version" not in header:
        raise ValueError("header must contain 'format' and 'version'")
    header_bytes = json.dumps(header, sort_keys=True).encode("utf-8")
    contiguous = {name: np.ascontiguousarray(arr) for name, arr in arrays.items()}
    digest = _digest(header_bytes, contiguous)
    members: Dict[str, Any] = dict(contiguous)
    members[_HEADER] = np.frombuffer(header_bytes, dtype=np.uint8)
    members[_DIGEST] = np.frombuffer(digest.encode("ascii"), dtype=np.uint8)
    atomic_write(path, lambda fh: np.savez(fh, **members), prefix=".tmp-", suffix=".npz")


def atomic_write(path: PathArg, write: Callable[[IO[bytes]], object], *,
                 prefix: str = ".tmp-", suffix: str = ".tmp") -> None:
    """
    Write a file atomically: ``write(fh)`` fills a temporary file, then it replaces ``path``.

    The temporary file is created in the target's directory (named
    ``prefix + random + suffix``), flushed and fsynced, moved into place with
    ``os.replace`` and the directory fsynced, so a crash mid-write leaves the
    previous file intact; on any error the temporary file is removed.

    Parameters
    ----------
    path : str or os.PathLike
        Target file (replaced if it exists).
    write : callable
        Called once with the open binary file object.
    prefix, suffix : str
        Name parts of the temporary file.

    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dir_fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(dir_fd)


def read_checked_npz(path: PathArg, *, expected_format: str, supported_versions: Collection[int]
                     ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray[Any, Any]]]:
    """
    Read a file written by :func:`write_checked_npz` and verify it.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.npz`` file to read.
    expected_format : str
        The header's ``"format"`` must equal this.
    supported_versions : collection of int
        The header's ``"version"`` must be one of these.

    Returns
    -------
    header : dict
    arrays : dict of str -> ndarray

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    StateFileError
        If the file is not a readable archive, lacks header or digest, the
        digest does not match, or format / version are not the expected ones.

    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no state file at {path!r}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise StateFileError(
            f"state file {path!r} is truncated or corrupt (cannot read archive: {exc})"
        ) from exc
    except Exception as exc:  # zlib / struct errors from a damaged archive
        raise StateFileError(
            f"state file {path!r} is truncated or corrupt (cannot read archive: {exc!r})"
        ) from exc
    if _HEADER not in arrays or _DIGEST not in arrays:
        raise StateFileError(f"state file {path!r} has no header or checksum")
    header_bytes = arrays.pop(_HEADER).tobytes()
    stored = arrays.pop(_DIGEST).tobytes().decode("ascii", errors="replace")
    if _digest(header_bytes, arrays) != stored:
        raise StateFileError(
            f"state file {path!r} failed its checksum (corrupt or tampered with)")
    try:
        header: Dict[str, Any] = json.loads(header_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:  # pragma: no cover
        raise StateFileError(f"state file {path!r} has an unreadable header") from exc
    if header.get("format") != expected_format:
        raise StateFileError(
            f"state file {path!r} has format {header.get('format')!r}; "
            f"expected {expected_format!r}")
    if header.get("version") not in supported_versions:
        raise StateFileError(
            f"state file {path!r} has unsupported format version {header.get('version')!r}; "
            f"supported: {sorted(supported_versions)}")
    return header, arrays
