r"""
ROS 2 message definitions for the bag layer, on top of ``rosbags``' type system.

ROS-free. What comes from where:

* ``.msg`` **texts** are files read at run time: ``elirl_msgs`` from
  ``msg_schemas/msg`` (the source tree, or the copy ``setup.py`` installs to
  ``share/elirl_ros/interfaces/elirl_msgs/msg``, found through ament_index /
  ``AMENT_PREFIX_PATH``), ``std_msgs/msg/Header`` and ``builtin_interfaces/msg/Time``
  from the Jazzy files shipped as package data (``elirl_ros/bag/msg_deps``), and
  any other type from ``share/<pkg>/msg/<Type>.msg`` under ``AMENT_PREFIX_PATH``,
  the way rosbag2 looks definitions up (:func:`get_msg_text`);
* **parsing** and the REP-2011 ``RIHS01`` **type hash** are rosbags'
  (``rosbags.typesys.get_types_from_msg``, ``Typestore.hash_rihs01``): types are
  registered on first use in one module-level :func:`typestore`, which
  :mod:`elirl_ros.bag.cdr` uses for CDR;
* the MCAP ``ros2msg`` **schema text** is built here (:func:`schema_text`), because
  rosbag2 writes the ``.msg`` files verbatim (comments included) while rosbags'
  writer emits a normalised definition: the type's ``.msg`` text, then for every
  dependency not yet emitted (each type's dependencies in sorted order, depth
  first) ``"\\n" + "=" * 80 + "\\nMSG: " + name + "\\n" + text``, where ``name`` is
  the dependency as written in the field (``std_msgs/Header``, not
  ``std_msgs/msg/Header``), as ``rosbag2_storage_mcap``'s definition cache does.

:func:`get_spec` gives a typed view (:class:`MsgSpec`, :class:`Field`) of rosbags'
parse, for input checking and for tests.

One known difference from rosidl: rosbags hashes a ``.msg`` ``char`` field as
the IDL ``char`` (type id 13) where rosidl maps it to ``uint8`` (3); no recorded
type uses ``char``.
"""

from __future__ import annotations

import os
import re
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Set, Tuple

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError
from rosbags.typesys.store import Typestore

from elirl_ros.core.errors import ElirlError

__all__ = [
    'Field',
    'MsgSpec',
    'SchemaError',
    'normalize_type_name',
    'parse_msg',
    'get_msg_text',
    'get_spec',
    'register_msg',
    'schema_text',
    'type_hash',
    'typestore',
    'ensure_type',
    'known_types',
]


class SchemaError(ElirlError, ValueError):
    """A message definition is missing or cannot be parsed."""


#: Where the package's own interface texts live: ``<dir>/<pkg>/msg/<Type>.msg``.
_HERE = Path(__file__).resolve().parent
_DEPS_DIR = _HERE / 'msg_deps'
#: The source checkout (``colcon --symlink-install`` links the package to it).
_SOURCE_ROOT = _HERE.parents[1]
#: Installed copy of ``msg_schemas`` (setup.py ``data_files``), under share/elirl_ros.
_SHARE_SUBDIR = Path('interfaces')

_TYPE_NAME_RE = re.compile(
    r'^([a-zA-Z][a-zA-Z0-9_]*)/(?:(msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
# rosbag2_storage_mcap's dependency scan: the first token of every line that
# starts (after whitespace) with a type name, optionally followed by [...].
_DEPENDENCY_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_DEP_PRIMITIVES = frozenset(
    ['bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
     'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'])


@dataclass(frozen=True)
class Field:
    """
    One field of a message (a view of rosbags' field descriptor).

    Attributes
    ----------
    name : str
    base_type : str
        A primitive (``'float64'``), ``'string'``, or a nested type in full form
        (``'std_msgs/msg/Header'``).
    string_bound : int
        ``N`` for ``string<=N``; 0 when unbounded.
    array : str
        ``''`` (scalar), ``'fixed'`` (``T[N]``), ``'bounded'`` (``T[<=N]``) or
        ``'sequence'`` (``T[]``).
    array_size : int
        ``N`` for fixed/bounded arrays, else 0.

    """

    name: str
    base_type: str
    string_bound: int = 0
    array: str = ''
    array_size: int = 0

    @property
    def is_nested(self) -> bool:
        """Whether the base type is another message."""
        return '/' in self.base_type


@dataclass(frozen=True)
class MsgSpec:
    """A parsed ``.msg``: its fields in order and its constants ``(type, name, value)``."""

    type_name: str
    fields: Tuple[Field, ...]
    constants: Tuple[Tuple[str, str, object], ...]


def normalize_type_name(type_name: str) -> str:
    """
    Return ``pkg/msg/Type`` for ``pkg/Type`` or ``pkg/msg/Type``.

    Raises
    ------
    SchemaError
        If the name has neither form.

    """
    m = _TYPE_NAME_RE.match(type_name or '') if isinstance(type_name, str) else None
    if not m:
        raise SchemaError(
            f"type name must look like 'pkg/msg/Type' or 'pkg/Type'; got {type_name!r}")
    return f'{m.group(1)}/{m.group(2) or "msg"}/{m.group(3)}'


# --------------------------------------------------------------------------- texts

def _share_dirs() -> List[Path]:
    """``share/elirl_ros`` of every install prefix that has it (ament_index first)."""
    out: List[Path] = []
    try:
        from ament_index_python.packages import (
            PackageNotFoundError, get_package_share_directory)
        try:
            out.append(Path(get_package_share_directory('elirl_ros')))
        except (PackageNotFoundError, ValueError, OSError):
            pass    # OSError: AMENT_PREFIX_PATH unset (plain Python, no ROS environment)
    except ImportError:  # plain Python without ROS: scan the prefixes ourselves
        pass
    prefixes = os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) + [sys.prefix]
    out += [Path(p) / 'share' / 'elirl_ros' for p in prefixes if p]
    return [p for p in dict.fromkeys(out) if p.is_dir()]


def _candidates(pkg: str, sub: str, name: str) -> List[Path]:
    """Where the text of ``pkg/sub/name`` may be, in lookup order."""
    out = []
    if pkg == 'elirl_msgs' and (_SOURCE_ROOT / 'msg_schemas' / 'package.xml').is_file():
        out.append(_SOURCE_ROOT / 'msg_schemas' / sub / f'{name}.{sub}')
    out += [share / _SHARE_SUBDIR / pkg / sub / f'{name}.{sub}' for share in _share_dirs()]
    out.append(_DEPS_DIR / pkg / sub / f'{name}.{sub}')
    out += [Path(p) / 'share' / pkg / sub / f'{name}.{sub}'
            for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return out


_TEXTS: Dict[str, str] = {}
_LOCK = threading.RLock()


def get_msg_text(type_name: str) -> str:
    """
    Return the ``.msg`` file text of a type.

    Looked up, in order: ``elirl_msgs`` in the source tree's ``msg_schemas``; the
    installed ``share/elirl_ros/interfaces/<pkg>/msg``; the package data
    ``elirl_ros/bag/msg_deps/<pkg>/msg``; ``share/<pkg>/msg`` under
    ``AMENT_PREFIX_PATH``. Found texts are cached.

    Raises
    ------
    SchemaError
        If no definition is found.

    """
    full = normalize_type_name(type_name)
    text = _TEXTS.get(full)
    if text is not None:
        return text
    pkg, sub, name = full.split('/')
    for path in _candidates(pkg, sub, name):
        if path.is_file():
            text = path.read_text(encoding='utf-8')
            _TEXTS[full] = text
            return text
    raise SchemaError(
        f'no message definition for {full!r}: not among the package\'s interfaces '
        f'({", ".join(known_types()) or "none found"}) and no share/{pkg}/{sub}/{name}.msg '
        'under AMENT_PREFIX_PATH')


def known_types() -> List[str]:
    """Full names of the message types the package ships definitions for."""
    names: Set[str] = set()
    if (_SOURCE_ROOT / 'msg_schemas' / 'package.xml').is_file():
        names.update(f'elirl_msgs/msg/{p.stem}' for p in
                     (_SOURCE_ROOT / 'msg_schemas' / 'msg').glob('*.msg'))
    for root in [share / _SHARE_SUBDIR for share in _share_dirs()] + [_DEPS_DIR]:
        names.update(f'{p.parts[-3]}/msg/{p.stem}' for p in root.glob('*/msg/*.msg'))
    return sorted(names)


# --------------------------------------------------------------------------- rosbags

_STORE: Typestore = get_typestore(Stores.EMPTY)


def typestore() -> Typestore:
    """Return the rosbags type store of every type registered so far (:func:`ensure_type`)."""
    return _STORE


def _parse(full: str, text: str) -> Tuple[List[Any], List[Any]]:
    try:
        types = get_types_from_msg(text, full)
    except TypesysError as exc:
        detail = ' '.join(str(exc).split())
        raise SchemaError(f'{full}: cannot parse the .msg definition: {detail}') from None
    return types[full]


def _nested(fields: List[Any]) -> List[str]:
    out = []
    for _name, desc in fields:
        if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            desc = desc[1][0]
        if desc[0] == Nodetype.NAME:
            out.append(desc[1])
    return out


def register_msg(type_name: str, text: str) -> str:
    """
    Register a type from its ``.msg`` text (and its dependencies, looked up).

    Returns
    -------
    str
        The full type name.

    Raises
    ------
    SchemaError
        If the text does not parse, a dependency has no definition, or the type
        is already registered with another definition.

    """
    full = normalize_type_name(type_name)
    with _LOCK:
        consts, fields = _parse(full, text)
        try:
            _STORE.register({full: (consts, fields)})
        except TypesysError as exc:
            raise SchemaError(f'{full}: {exc}') from None
        for dep in _nested(fields):
            ensure_type(dep)
    return full


def ensure_type(type_name: str) -> str:
    """
    Register a type (from :func:`get_msg_text`) and its dependencies if not yet done.

    Returns
    -------
    str
        The full type name (``pkg/msg/Type``).

    """
    full = normalize_type_name(type_name)
    if full not in _STORE.fielddefs:
        with _LOCK:
            if full not in _STORE.fielddefs:
                register_msg(full, get_msg_text(full))
    return full


def _field(name: str, desc: Any) -> Field:
    array, size = '', 0
    if desc[0] == Nodetype.ARRAY:
        array, size, desc = 'fixed', desc[1][1], desc[1][0]
    elif desc[0] == Nodetype.SEQUENCE:
        size = desc[1][1]
        array, desc = ('bounded' if size else 'sequence'), desc[1][0]
    if desc[0] == Nodetype.NAME:
        return Field(name, desc[1], 0, array, size)
    base, bound = desc[1]
    return Field(name, base, int(bound) if base == 'string' else 0, array, size)


def parse_msg(type_name: str, text: str) -> MsgSpec:
    """
    Parse ``.msg`` text with rosbags into a :class:`MsgSpec` (nothing is registered).

    Nested types are resolved to their full name; a type without a package
    refers to ``type_name``'s package. Default values are accepted and ignored.

    Raises
    ------
    SchemaError
        If the text does not parse.

    """
    full = normalize_type_name(type_name)
    consts, fields = _parse(full, text)
    return MsgSpec(full, tuple(_field(n, d) for n, d in fields),
                   tuple((ctype, cname, value) for cname, ctype, value in consts))


_SPECS: Dict[str, MsgSpec] = {}


def get_spec(type_name: str) -> MsgSpec:
    """Return the definition of a registered type (registering it first; cached)."""
    full = ensure_type(type_name)
    spec = _SPECS.get(full)
    if spec is None:
        consts, fields = _STORE.fielddefs[full]
        spec = MsgSpec(full, tuple(_field(n, d) for n, d in fields),
                       tuple((ctype, cname, value) for cname, ctype, value in consts))
        _SPECS[full] = spec
    return spec


def type_hash(type_name: str) -> str:
    """``RIHS01_<sha256 hex>`` type hash of REP-2011 (rosbags' ``hash_rihs01``)."""
    return _STORE.hash_rihs01(ensure_type(type_name))


# --------------------------------------------------------------------------- schema text

def _text_dependencies(text: str, package: str) -> List[str]:
    deps = set()
    for m in _DEPENDENCY_RE.finditer(text):
        name = m.group(1)
        if name in _DEP_PRIMITIVES:
            continue
        deps.add(name if '/' in name else f'{package}/{name}')
    return sorted(deps)


def schema_text(type_name: str) -> str:
    r"""
    Return the MCAP ``ros2msg`` schema data of a type, in rosbag2's layout.

    Returns
    -------
    str
        The type's ``.msg`` text followed by every (transitive) dependency,
        each introduced by ``"\\n" + "=" * 80 + "\\nMSG: <pkg/Type>\\n"``.

    Raises
    ------
    SchemaError
        If a definition is missing or the nesting is deeper than 50 levels.

    """
    full = normalize_type_name(type_name)
    seen = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise SchemaError(f'definition of {full!r} nests deeper than 50 levels')
        text = get_msg_text(name)
        package = normalize_type_name(name).split('/')[0]
        out = [text]
        for dep in _text_dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                out.append('\n' + '=' * 80 + '\nMSG: ' + dep + '\n')
                out.append(append(dep, depth - 1))
        return ''.join(out)

    return append(full, 50)
