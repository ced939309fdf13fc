"""
ROS 2 CDR for the recorded message types, with rosbags' serializer.

Why this exists: the offline learner (``python -m elirl_ros.bag learn``) and the
bag tests must run with plain Python, without rclpy or a built ``elirl_msgs``.
The encoding (XCDR1 / plain CDR, as rmw_fastrtps writes it in Jazzy) is done by
rosbags' generated (de)serializers over the types of
:func:`elirl_ros.bag.schemas.typestore`; this module adds what callers need on
top:

* :func:`serialize` takes a message as an object with the fields as attributes
  *or* a dict (nested likewise; numeric sequences any 1-D array-like), checks
  every value against its field (a missing field, a value of the wrong kind, an
  integer out of range, a NUL in a string, a wrong fixed-array length or a bound
  exceeded is a :class:`CdrError` naming the field) and builds the rosbags
  message from it;
* :func:`deserialize` reads little- and big-endian data and, unlike
  ``Typestore.deserialize_cdr``, accepts the trailing bytes that
  ``rclpy.serialization.serialize_message`` leaves after a message (its buffer
  has the *estimated* size) unless ``strict``; errors are :class:`CdrError`.

Decoded messages are rosbags message objects (dataclasses; attribute access like
rclpy messages; ``__msgtype__`` holds the full type name); numeric arrays and
sequences decode to read-only numpy arrays viewing the data.
"""

from __future__ import annotations

import struct
from typing import Any, Dict, List, Tuple

import numpy as np
from rosbags.serde import SerdeError

from elirl_ros.bag.schemas import Field, get_spec, normalize_type_name, typestore
from elirl_ros.core.errors import ElirlError

__all__ = ['CdrError', 'serialize', 'deserialize', 'CDR_LE_HEADER']

CDR_LE_HEADER = b'\x00\x01\x00\x00'

_NP_CODES = {
    'bool': 'u1', 'byte': 'u1', 'char': 'u1', 'int8': 'i1', 'uint8': 'u1',
    'int16': 'i2', 'uint16': 'u2', 'int32': 'i4', 'uint32': 'u4', 'float32': 'f4',
    'int64': 'i8', 'uint64': 'u8', 'float64': 'f8',
}
_INT_RANGES = {
    t: (int(np.iinfo(np.dtype(c)).min), int(np.iinfo(np.dtype(c)).max))
    for t, c in _NP_CODES.items() if t not in ('bool', 'float32', 'float64')
}
#: numpy dtype rosbags expects for each primitive array (bool arrays are numpy bool).
_ARRAY_DTYPES = {t: np.dtype(np.bool_ if t == 'bool' else c) for t, c in _NP_CODES.items()}


#: The uint8 member an empty message gets on the wire (rosidl's, and rosbags' too).
_EMPTY_MEMBER = 'structure_needs_at_least_one_member'


class CdrError(ElirlError, ValueError):
    """Bytes that are not a valid CDR encoding of the type, or an unencodable value."""


# --------------------------------------------------------------------------- decode

_DECODERS: Dict[str, Tuple[str, Any]] = {}


def _msgdef(type_name: str) -> Tuple[str, Any]:
    """``(full name, rosbags Msgdef)`` of a type, cached by the name as given."""
    entry = _DECODERS.get(type_name)
    if entry is None:
        full = normalize_type_name(type_name)
        get_spec(full)  # registers the type and its dependencies
        entry = (full, typestore().get_msgdef(full))
        _DECODERS[type_name] = entry
    return entry


def deserialize(data: bytes, type_name: str, *, strict: bool = False) -> Any:
    """
    Decode CDR bytes of ``type_name``.

    Parameters
    ----------
    data : bytes
        The serialized message, encapsulation header included.
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).
    strict : bool
        Also reject more than 3 bytes after the message. Off by default:
        ``rclpy.serialization.serialize_message`` (rmw_fastrtps) returns a
        buffer of the *estimated* size, with junk after the message.

    Returns
    -------
    object
        A rosbags message of the type.

    Raises
    ------
    CdrError
        On a bad header or truncated data (or trailing data when ``strict``).

    """
    full, msgdef = _msgdef(type_name)
    if len(data) < 4:
        raise CdrError(f'{full}: {len(data)} bytes is shorter than the 4-byte CDR header')
    if data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(
            f'{full}: unsupported encapsulation {bytes(data[:2]).hex()}; expected 0001 '
            '(CDR LE) or 0000 (CDR BE)')
    body = memoryview(data)[4:]
    decode = msgdef.deserialize_cdr_le if data[1] == 1 else msgdef.deserialize_cdr_be
    try:
        message, pos = decode(body, 0, msgdef.cls, typestore())
    except (SerdeError, struct.error, UnicodeDecodeError, ValueError, IndexError) as exc:
        raise CdrError(
            f'{full}: cannot decode {len(data)} bytes ({exc}); truncated or not this '
            'type') from None
    if pos > len(body):
        raise CdrError(
            f'{full}: data ends at byte {len(data)} but the message needs {pos + 4}; '
            'truncated or not this type')
    if strict and len(body) - pos > 3:
        raise CdrError(
            f'{full}: {len(body) - pos} bytes left after the message; not this type?')
    return message


# --------------------------------------------------------------------------- encode

def _check_scalar(ptype: str, value: Any, what: str) -> Any:
    if ptype == 'bool':
        return bool(value)
    if ptype in ('float32', 'float64'):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise CdrError(f'{what} must be a number; got {value!r}') from None
    if isinstance(value, (bytes, bytearray)) and len(value) == 1:
        value = value[0]
    try:
        ivalue = int(value)
    except (TypeError, ValueError):
        raise CdrError(f'{what} must be an integer; got {value!r}') from None
    if ivalue != value:
        raise CdrError(f'{what} must be an integer; got {value!r}')
    lo, hi = _INT_RANGES[ptype]
    if not lo <= ivalue <= hi:
        raise CdrError(f'{what} must be in [{lo}, {hi}] ({ptype}); got {value!r}')
    return ivalue


def _check_string(value: Any, bound: int, what: str) -> str:
    if not isinstance(value, str):
        raise CdrError(f'{what} must be a str; got {value!r}')
    if '\x00' in value:
        raise CdrError(f'{what} must not contain NUL characters')
    if bound and len(value.encode('utf-8')) > bound:
        raise CdrError(f'{what} is longer than {bound} bytes')
    return value


def _check_array(ptype: str, value: Any, what: str) -> np.ndarray:
    """Return ``value`` as a 1-D little-endian array of the field's dtype (what rosbags writes)."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        value = np.frombuffer(bytes(value), dtype=np.uint8)
    arr = np.asarray(value)
    if arr.ndim != 1:
        arr = arr.reshape(-1) if arr.ndim > 1 else arr.reshape(1)
    target = _ARRAY_DTYPES[ptype].newbyteorder('<')
    if ptype == 'bool':
        return arr.astype(np.bool_)
    if ptype in ('float32', 'float64'):
        try:
            return arr.astype(target, casting='unsafe')
        except (TypeError, ValueError):
            raise CdrError(f'{what} must hold numbers') from None
    if arr.size:
        if arr.dtype.kind not in 'iub' and not (
                arr.dtype.kind == 'f' and np.all(np.isfinite(arr))
                and np.all(arr == np.round(arr))):
            raise CdrError(f'{what} must hold integers ({ptype}); got dtype {arr.dtype}')
        lo, hi = _INT_RANGES[ptype]
        amin, amax = arr.min(), arr.max()
        if amin < lo or amax > hi:
            bad = amin if amin < lo else amax
            raise CdrError(f'{what} must be in [{lo}, {hi}] ({ptype}); got {bad!r}')
    return arr.astype(target)


def _check_count(field: Field, n: int, what: str) -> None:
    if field.array == 'fixed' and n != field.array_size:
        raise CdrError(f'{what} must have exactly {field.array_size} elements; got {n}')
    if field.array == 'bounded' and n > field.array_size:
        raise CdrError(f'{what} may have at most {field.array_size} elements; got {n}')


def _value(field: Field, value: Any, what: str) -> Any:
    if not field.array:
        if field.is_nested:
            return _build(field.base_type, value, what)
        if field.base_type == 'string':
            return _check_string(value, field.string_bound, what)
        return _check_scalar(field.base_type, value, what)
    if field.is_nested or field.base_type == 'string':
        items: List[Any] = list(value)
        _check_count(field, len(items), what)
        if field.is_nested:
            return [_build(field.base_type, x, f'{what}[{i}]') for i, x in enumerate(items)]
        return [_check_string(x, field.string_bound, f'{what}[{i}]')
                for i, x in enumerate(items)]
    arr = _check_array(field.base_type, value, what)
    _check_count(field, int(arr.size), what)
    return arr


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        return obj[name]
    return getattr(obj, name)


def _build(type_name: str, obj: Any, prefix: str) -> Any:
    """Build the rosbags message of ``type_name`` from ``obj``'s checked field values."""
    spec = get_spec(type_name)
    values = []
    for f in spec.fields:
        what = f'{prefix}.{f.name}' if prefix else f.name
        try:
            value = _get(obj, f.name)
        except (KeyError, AttributeError):
            if f.name != _EMPTY_MEMBER:
                raise CdrError(f'value has no field {what!r}') from None
            value = 0   # the member rosidl (and rosbags) give an empty message
        values.append(_value(f, value, what))
    return typestore().types[spec.type_name](*values)


def serialize(message: Any, type_name: str) -> bytes:
    """
    Encode a message (object with the fields as attributes, or a dict) as CDR LE.

    Parameters
    ----------
    message : object or dict
        Field values; nested messages likewise; numeric sequences any 1-D
        array-like.
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``).

    Returns
    -------
    bytes
        Encapsulation header + payload, no trailing padding; alignment padding
        is zero (rclpy leaves it uninitialised; readers ignore it).

    Raises
    ------
    CdrError
        On a missing field, a value of the wrong kind or out of range, or a
        wrong fixed-array length; the message names the type and the field.

    """
    full, _ = _msgdef(type_name)
    try:
        obj = _build(full, message, '')
    except CdrError as exc:
        raise CdrError(f'{full}: {exc}') from None
    return bytes(typestore().serialize_cdr(obj, full, little_endian=True))
