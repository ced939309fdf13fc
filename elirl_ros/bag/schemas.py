r"""
ROS 2 ``.msg`` definitions: parsing, rosbag2 schema text and REP-2011 type hashes.

This module is ROS-free. It knows the message definitions the project records
(``elirl_msgs`` plus the few dependencies ``std_msgs/msg/Header`` and
``builtin_interfaces/msg/Time``) as embedded text (``_msg_texts.py``, generated
from ``msg_schemas/`` by :func:`write_embedded_module`; a test checks the two are
identical byte for byte), and falls back to ``share/<pkg>/msg/<Type>.msg`` under
``AMENT_PREFIX_PATH`` for any other type, the way rosbag2 looks definitions up.

Three products:

* :func:`parse_msg` / :func:`get_spec` -- a field list per type, used by the CDR
  codec (:mod:`elirl_ros.bag.cdr`) and the type hash;
* :func:`schema_text` -- the MCAP ``ros2msg`` schema data exactly as rosbag2's
  ``rosbag2_storage_mcap`` message-definition cache builds it: the type's ``.msg``
  file text, then for every dependency not yet emitted (each type's dependencies
  in sorted order, depth first) ``"\\n" + "=" * 80 + "\\nMSG: " + name + "\\n" +
  text``, where ``name`` is the dependency as written in the field
  (``std_msgs/Header``, not ``std_msgs/msg/Header``);
* :func:`type_hash` -- the ``RIHS01_<sha256>`` type-description hash of REP-2011
  (what rosidl writes to ``share/<pkg>/msg/<Type>.json`` and rosbag2 stores as
  ``topic_type_hash``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

__all__ = [
    'Field',
    'MsgSpec',
    'SchemaError',
    'PRIMITIVE_SIZES',
    'normalize_type_name',
    'parse_msg',
    'get_msg_text',
    'get_spec',
    'schema_text',
    'type_hash',
    'known_types',
    'write_embedded_module',
]


class SchemaError(ValueError):
    """A message definition is missing or cannot be parsed."""


#: CDR size (= alignment) in bytes of every primitive type a ``.msg`` may use.
PRIMITIVE_SIZES: Dict[str, int] = {
    'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1,
    'int16': 2, 'uint16': 2, 'int32': 4, 'uint32': 4, 'float32': 4,
    'int64': 8, 'uint64': 8, 'float64': 8,
}

# REP-2011 / type_description_interfaces FieldType ids. In ROS 2 a .msg ``char``
# is an IDL uint8 and ``byte`` an octet.
_TYPE_IDS: Dict[str, int] = {
    'int8': 2, 'uint8': 3, 'char': 3, 'int16': 4, 'uint16': 5, 'int32': 6,
    'uint32': 7, 'int64': 8, 'uint64': 9, 'float32': 10, 'float64': 11,
    'bool': 15, 'byte': 16, 'string': 17, 'wstring': 18,
}
_NESTED_TYPE_ID = 1
_BOUNDED_STRING_ID = 21
_BOUNDED_WSTRING_ID = 22
_ARRAY_OFFSET = 48
_BOUNDED_SEQUENCE_OFFSET = 96
_UNBOUNDED_SEQUENCE_OFFSET = 144

# rosbag2_storage_mcap's dependency scan: the first token of every line that
# starts (after whitespace) with a type name, optionally followed by [...].
_DEPENDENCY_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_DEP_PRIMITIVES = frozenset(
    ['bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
     'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'])
_TYPE_NAME_RE = re.compile(
    r'^([a-zA-Z][a-zA-Z0-9_]*)/(?:(msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_FIELD_TYPE_RE = re.compile(
    r'^(?P<base>[a-zA-Z][a-zA-Z0-9_/]*)(?:<=(?P<strbound>\d+))?'
    r'(?:\[(?P<arr>(?:<=)?\d*)\])?$')
_NAME_RE = re.compile(r'^[a-zA-Z][a-zA-Z0-9_]*$')
_CONSTANT_RE = re.compile(r'^(\S+)\s+([A-Za-z][A-Za-z0-9_]*)\s*=(.*)$')


@dataclass(frozen=True)
class Field:
    """
    One field of a message.

    Attributes
    ----------
    name : str
    base_type : str
        A primitive (``'float64'``), ``'string'``/``'wstring'``, or a nested type
        in full form (``'std_msgs/msg/Header'``).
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
    """A parsed ``.msg``: its fields in order and its constants."""

    type_name: str
    fields: Tuple[Field, ...]
    constants: Tuple[Tuple[str, str, str], ...]  # (type, name, value text)


def normalize_type_name(type_name: str) -> str:
    """
    Return ``pkg/msg/Type`` for ``pkg/Type`` or ``pkg/msg/Type``.

    Raises
    ------
    SchemaError
        If the name has neither form.

    """
    m = _TYPE_NAME_RE.match(type_name or '')
    if not m:
        raise SchemaError(
            f"type name must look like 'pkg/msg/Type' or 'pkg/Type'; got {type_name!r}")
    return f'{m.group(1)}/{m.group(2) or "msg"}/{m.group(3)}'


def _strip_comment(line: str) -> str:
    i = line.find('#')
    return line if i < 0 else line[:i]


def parse_msg(type_name: str, text: str) -> MsgSpec:
    """
    Parse ``.msg`` text into a :class:`MsgSpec`.

    Nested types are resolved to their full name; a type without a package
    refers to ``type_name``'s package. Default values are accepted and ignored
    (they do not enter the CDR layout or the type hash).

    Raises
    ------
    SchemaError
        On a line that is neither a field, a constant, a comment nor blank.

    """
    type_name = normalize_type_name(type_name)
    package = type_name.split('/')[0]
    fields: List[Field] = []
    constants: List[Tuple[str, str, str]] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if not stripped or stripped.startswith('#'):
            continue
        # A constant: "TYPE NAME = VALUE" (string constant values may hold '#').
        m = _CONSTANT_RE.match(stripped)
        if m:
            ctype, cname, value = m.group(1), m.group(2), m.group(3)
            value = value.strip() if ctype in ('string', 'wstring') \
                else _strip_comment(value).strip()
            constants.append((ctype, cname, value))
            continue
        body = _strip_comment(raw).split()
        if len(body) < 2:
            raise SchemaError(
                f'{type_name} line {lineno}: expected "TYPE NAME"; got {raw!r}')
        ftype, fname = body[0], body[1]
        m = _FIELD_TYPE_RE.match(ftype)
        if not m or not _NAME_RE.match(fname):
            raise SchemaError(
                f'{type_name} line {lineno}: cannot parse field {raw.strip()!r}')
        base = m.group('base')
        strbound = int(m.group('strbound') or 0)
        arr = m.group('arr')
        if base in ('string', 'wstring'):
            pass
        elif strbound:
            raise SchemaError(
                f'{type_name} line {lineno}: only strings take a <=N bound; got {ftype!r}')
        elif base in PRIMITIVE_SIZES:
            pass
        elif '/' in base:
            base = normalize_type_name(base)
        else:
            base = f'{package}/msg/{base}'
        if arr is None:
            kind, size = '', 0
        elif arr == '':
            kind, size = 'sequence', 0
        elif arr.startswith('<='):
            kind, size = 'bounded', int(arr[2:])
        else:
            kind, size = 'fixed', int(arr)
        fields.append(Field(fname, base, strbound, kind, size))
    return MsgSpec(type_name, tuple(fields), tuple(constants))


# --------------------------------------------------------------------------- texts

def _embedded() -> Dict[str, str]:
    try:
        from elirl_ros.bag._msg_texts import MSG_TEXTS
    except ImportError:  # pragma: no cover - only before the module is generated
        return {}
    return MSG_TEXTS


def _ament_lookup(type_name: str) -> Optional[str]:
    pkg, sub, name = type_name.split('/')
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if not prefix:
            continue
        path = Path(prefix) / 'share' / pkg / sub / f'{name}.msg'
        if path.is_file():
            return path.read_text(encoding='utf-8')
    return None


def get_msg_text(type_name: str) -> str:
    """
    Return the ``.msg`` file text of a type (embedded first, then ament share).

    Raises
    ------
    SchemaError
        If no definition is found.

    """
    full = normalize_type_name(type_name)
    text = _embedded().get(full)
    if text is None:
        text = _ament_lookup(full)
    if text is None:
        raise SchemaError(
            f'no message definition for {full!r}: it is not embedded '
            f'({", ".join(sorted(_embedded())) or "none"}) and not found under '
            'AMENT_PREFIX_PATH share/<pkg>/msg/')
    return text


def known_types() -> List[str]:
    """Full names of the embedded message types."""
    return sorted(_embedded())


_SPEC_CACHE: Dict[str, MsgSpec] = {}


def get_spec(type_name: str) -> MsgSpec:
    """Return the parsed definition of a type (cached)."""
    full = normalize_type_name(type_name)
    spec = _SPEC_CACHE.get(full)
    if spec is None:
        spec = parse_msg(full, get_msg_text(full))
        _SPEC_CACHE[full] = spec
    return spec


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


# --------------------------------------------------------------------------- hash

def _field_description(field: Field) -> dict:
    if field.is_nested:
        tid = _NESTED_TYPE_ID
    elif field.base_type in ('string', 'wstring') and field.string_bound:
        tid = _BOUNDED_STRING_ID if field.base_type == 'string' else _BOUNDED_WSTRING_ID
    else:
        tid = _TYPE_IDS[field.base_type]
    tid += {'': 0, 'fixed': _ARRAY_OFFSET, 'bounded': _BOUNDED_SEQUENCE_OFFSET,
            'sequence': _UNBOUNDED_SEQUENCE_OFFSET}[field.array]
    return {
        'name': field.name,
        'type': {
            'type_id': tid,
            'capacity': field.array_size,
            'string_capacity': field.string_bound,
            'nested_type_name': field.base_type if field.is_nested else '',
        },
    }


def _individual_description(type_name: str) -> dict:
    spec = get_spec(type_name)
    fields = [_field_description(f) for f in spec.fields]
    if not fields:  # rosidl adds a dummy member to empty structures
        fields = [_field_description(Field('structure_needs_at_least_one_member', 'uint8'))]
    return {'type_name': spec.type_name, 'fields': fields}


def type_description(type_name: str) -> dict:
    """
    REP-2011 hashable type description: the type and every referenced type.

    Returns
    -------
    dict
        ``{'type_description': ..., 'referenced_type_descriptions': [...]}``,
        referenced types sorted by name, ``default_value`` omitted (not hashed).

    """
    full = normalize_type_name(type_name)
    referenced: Dict[str, dict] = {}
    stack = [full]
    while stack:
        name = stack.pop()
        for f in get_spec(name).fields:
            if f.is_nested and f.base_type not in referenced and f.base_type != full:
                referenced[f.base_type] = _individual_description(f.base_type)
                stack.append(f.base_type)
    return {
        'type_description': _individual_description(full),
        'referenced_type_descriptions': [referenced[k] for k in sorted(referenced)],
    }


def type_hash(type_name: str) -> str:
    """
    ``RIHS01_<sha256 hex>`` type hash of REP-2011, as rosidl computes it.

    The hash is SHA-256 over the compact JSON (``json.dumps`` default separators)
    of :func:`type_description`.
    """
    desc = type_description(type_name)
    digest = hashlib.sha256(json.dumps(desc).encode('utf-8')).hexdigest()
    return f'RIHS01_{digest}'


# --------------------------------------------------------------------------- generator

def write_embedded_module(msg_dir: Path, extra_texts: Dict[str, str], out: Path) -> None:
    """
    (Re)generate ``_msg_texts.py`` from ``msg_schemas/msg`` plus dependency texts.

    Parameters
    ----------
    msg_dir : Path
        ``msg_schemas/msg`` (package ``elirl_msgs``).
    extra_texts : dict of str to str
        Full type name -> ``.msg`` text for dependencies (std_msgs, builtin_interfaces).
    out : Path
        The module to write.

    """
    texts = dict(extra_texts)
    for path in sorted(Path(msg_dir).glob('*.msg')):
        texts[f'elirl_msgs/msg/{path.stem}'] = path.read_text(encoding='utf-8')
    lines = [
        '# flake8: noqa: E501  (generated; lines are .msg text)',
        '"""',
        'Embedded .msg texts (generated by elirl_ros.bag.schemas.write_embedded_module).',
        '',
        'elirl_msgs texts are copies of msg_schemas/msg/*.msg (test_bag_schemas checks',
        'they are identical); std_msgs/Header and builtin_interfaces/Time are the',
        'ROS 2 Jazzy files (std_msgs 5.3.6, builtin_interfaces 2.0.3, Apache-2.0).',
        '"""',
        '',
        'MSG_TEXTS = {',
    ]
    for name in sorted(texts):
        lines.append(f'    {name!r}: (')
        for chunk in texts[name].splitlines(keepends=True):
            lines.append(f'        {chunk!r}')
        lines.append('    ),')
    lines.append('}')
    Path(out).write_text('\n'.join(lines) + '\n', encoding='utf-8')
