"""
Minimal ROS 2 CDR (XCDR1 / plain CDR) codec driven by ``.msg`` definitions.

Why this exists: the offline learner (``python -m elirl_ros.bag learn``) and the
bag tests must run with plain Python, without rclpy or a built ``elirl_msgs``.
The encoding is the one rmw_fastrtps writes in Jazzy: a 4-byte encapsulation
header (``00 01 00 00`` = CDR little endian; ``00 00`` big endian is read too),
then the fields in order, every primitive aligned to its size relative to the
end of the header; strings as uint32 length (including the NUL) + UTF-8 bytes
+ NUL; sequences as uint32 count + elements (primitive elements aligned only
when the sequence is non-empty, as Fast-CDR does); fixed arrays without count;
nested messages inline. Tests check bytes against rosbags' serializer and, where
rclpy is present, against ``rclpy.serialization``.

Decoded messages are :class:`CdrMessage` objects (attribute access, like rclpy
messages); numeric arrays and sequences decode to numpy arrays.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any, Dict, Tuple

import numpy as np

from elirl_ros.bag.schemas import PRIMITIVE_SIZES, Field, get_spec, normalize_type_name

__all__ = ['CdrError', 'CdrMessage', 'serialize', 'deserialize', 'CDR_LE_HEADER']

CDR_LE_HEADER = b'\x00\x01\x00\x00'

_STRUCT_CODES = {
    'bool': '?', 'byte': 'B', 'char': 'B', 'int8': 'b', 'uint8': 'B',
    'int16': 'h', 'uint16': 'H', 'int32': 'i', 'uint32': 'I', 'float32': 'f',
    'int64': 'q', 'uint64': 'Q', 'float64': 'd',
}
_NP_CODES = {
    'bool': 'u1', 'byte': 'u1', 'char': 'u1', 'int8': 'i1', 'uint8': 'u1',
    'int16': 'i2', 'uint16': 'u2', 'int32': 'i4', 'uint32': 'u4', 'float32': 'f4',
    'int64': 'i8', 'uint64': 'u8', 'float64': 'f8',
}
_INT_RANGES = {
    t: (int(np.iinfo(np.dtype(c)).min), int(np.iinfo(np.dtype(c)).max))
    for t, c in _NP_CODES.items() if t not in ('bool', 'float32', 'float64')
}


class CdrError(ValueError):
    """Bytes that are not a valid CDR encoding of the type, or an unencodable value."""


class CdrMessage(SimpleNamespace):
    """A decoded message: fields as attributes; ``_type`` holds the full type name."""


# --------------------------------------------------------------------------- decode

class _Reader:
    __slots__ = ('buf', 'pos', 'end', 'endian', 'type_name')

    def __init__(self, buf: bytes, endian: str, type_name: str):
        self.buf = buf
        self.pos = 4
        self.end = len(buf)
        self.endian = endian
        self.type_name = type_name

    def align(self, size: int) -> None:
        rem = (self.pos - 4) % size
        if rem:
            self.pos += size - rem

    def need(self, n: int, what: str) -> None:
        if self.pos + n > self.end:
            raise CdrError(
                f'{self.type_name}: data ends at byte {self.end} while reading {what} '
                f'({n} bytes at offset {self.pos}); truncated or not this type')

    def primitive(self, ptype: str, what: str) -> Any:
        size = PRIMITIVE_SIZES[ptype]
        self.align(size)
        self.need(size, what)
        (value,) = struct.unpack_from(self.endian + _STRUCT_CODES[ptype], self.buf, self.pos)
        self.pos += size
        return value

    def count(self, what: str) -> int:
        return self.primitive('uint32', f'length of {what}')

    def string(self, what: str) -> str:
        n = self.count(what)
        if n == 0:
            raise CdrError(f'{self.type_name}: string {what} has length 0 (no NUL terminator)')
        self.need(n, what)
        raw = self.buf[self.pos:self.pos + n]
        self.pos += n
        if raw[-1:] != b'\x00':
            raise CdrError(f'{self.type_name}: string {what} is not NUL-terminated')
        try:
            return raw[:-1].decode('utf-8')
        except UnicodeDecodeError as exc:
            raise CdrError(f'{self.type_name}: string {what} is not UTF-8: {exc}') from None

    def array(self, ptype: str, n: int, what: str) -> np.ndarray:
        size = PRIMITIVE_SIZES[ptype]
        if n == 0:
            return np.empty(0, dtype=np.bool_ if ptype == 'bool' else _NP_CODES[ptype])
        self.align(size)
        self.need(n * size, what)
        dt = np.dtype(_NP_CODES[ptype]).newbyteorder(self.endian)
        arr = np.frombuffer(self.buf, dtype=dt, count=n, offset=self.pos)
        self.pos += n * size
        arr = arr.astype(dt.newbyteorder('='), copy=True)
        return arr.astype(np.bool_) if ptype == 'bool' else arr


def _read_value(r: _Reader, field: Field, what: str) -> Any:
    if field.array == '':
        return _read_scalar(r, field.base_type, what)
    if field.array == 'fixed':
        n = field.array_size
    else:
        n = r.count(what)
        if field.array == 'bounded' and n > field.array_size:
            raise CdrError(
                f'{r.type_name}: {what} has {n} elements; its bound is {field.array_size}')
        if n > r.end:
            raise CdrError(f'{r.type_name}: {what} claims {n} elements in {r.end} bytes')
    if field.base_type in PRIMITIVE_SIZES:
        return r.array(field.base_type, n, what)
    return [_read_scalar(r, field.base_type, f'{what}[{i}]') for i in range(n)]


def _read_scalar(r: _Reader, base: str, what: str) -> Any:
    if base in PRIMITIVE_SIZES:
        return r.primitive(base, what)
    if base == 'string':
        return r.string(what)
    if base == 'wstring':
        raise CdrError('wstring fields are not supported')
    return _read_struct(r, base, what)


def _read_struct(r: _Reader, type_name: str, prefix: str) -> CdrMessage:
    spec = get_spec(type_name)
    values: Dict[str, Any] = {}
    for f in spec.fields:
        values[f.name] = _read_value(r, f, f'{prefix}.{f.name}' if prefix else f.name)
    if not spec.fields:
        r.primitive('uint8', 'structure_needs_at_least_one_member')
    return CdrMessage(_type=spec.type_name, **values)


def deserialize(data: bytes, type_name: str, *, strict: bool = False) -> CdrMessage:
    """
    Decode CDR bytes of ``type_name``.

    Parameters
    ----------
    data : bytes
        The serialized message, encapsulation header included.
    type_name : str
        ``pkg/msg/Type``.
    strict : bool
        Also reject more than 3 bytes after the message. Off by default:
        ``rclpy.serialization.serialize_message`` (rmw_fastrtps) returns a
        buffer of the *estimated* size, with junk after the message.

    Returns
    -------
    CdrMessage

    Raises
    ------
    CdrError
        On a bad header or truncated data (or trailing data when ``strict``).

    """
    full = normalize_type_name(type_name)
    data = bytes(data)
    if len(data) < 4:
        raise CdrError(f'{full}: {len(data)} bytes is shorter than the 4-byte CDR header')
    if data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(
            f'{full}: unsupported encapsulation {data[:2].hex()}; expected 0001 (CDR LE) '
            'or 0000 (CDR BE)')
    r = _Reader(data, '<' if data[1] == 1 else '>', full)
    msg = _read_struct(r, full, '')
    if strict and r.end - r.pos > 3:
        raise CdrError(
            f'{full}: {r.end - r.pos} bytes left after the message; not this type?')
    return msg


# --------------------------------------------------------------------------- encode

class _Writer:
    __slots__ = ('parts', 'pos', 'type_name', 'pad')

    def __init__(self, type_name: str, pad: bytes = b'\x00'):
        self.parts = [CDR_LE_HEADER]
        self.pos = 0
        self.type_name = type_name
        self.pad = pad

    def align(self, size: int) -> None:
        rem = self.pos % size
        if rem:
            self.parts.append(self.pad * (size - rem))
            self.pos += size - rem

    def raw(self, b: bytes) -> None:
        self.parts.append(b)
        self.pos += len(b)

    def primitive(self, ptype: str, value: Any, what: str) -> None:
        size = PRIMITIVE_SIZES[ptype]
        self.align(size)
        value = _check_scalar(ptype, value, what, self.type_name)
        self.raw(struct.pack('<' + _STRUCT_CODES[ptype], value))


def _check_scalar(ptype: str, value: Any, what: str, type_name: str) -> Any:
    if ptype == 'bool':
        return bool(value)
    if ptype in ('float32', 'float64'):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise CdrError(f'{type_name}.{what} must be a number; got {value!r}') from None
    if isinstance(value, (bytes, bytearray)) and len(value) == 1:
        value = value[0]
    try:
        ivalue = int(value)
    except (TypeError, ValueError):
        raise CdrError(f'{type_name}.{what} must be an integer; got {value!r}') from None
    if ivalue != value:
        raise CdrError(f'{type_name}.{what} must be an integer; got {value!r}')
    lo, hi = _INT_RANGES[ptype]
    if not lo <= ivalue <= hi:
        raise CdrError(f'{type_name}.{what} must be in [{lo}, {hi}] ({ptype}); got {value!r}')
    return ivalue


def _as_array(ptype: str, value: Any, what: str, type_name: str) -> np.ndarray:
    if isinstance(value, (bytes, bytearray, memoryview)):
        value = np.frombuffer(bytes(value), dtype=np.uint8)
    arr = np.asarray(value)
    if arr.ndim != 1:
        arr = arr.reshape(-1) if arr.ndim > 1 else arr.reshape(1)
    target = np.dtype(_NP_CODES[ptype])
    if ptype == 'bool':
        return arr.astype(np.bool_).astype(np.uint8)
    if ptype in ('float32', 'float64'):
        try:
            return arr.astype(target.newbyteorder('<'), casting='unsafe')
        except (TypeError, ValueError):
            raise CdrError(f'{type_name}.{what} must hold numbers') from None
    if arr.size:
        if arr.dtype.kind not in 'iub':
            if arr.dtype.kind == 'f' and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
                pass
            else:
                raise CdrError(
                    f'{type_name}.{what} must hold integers ({ptype}); got dtype {arr.dtype}')
        lo, hi = _INT_RANGES[ptype]
        amin, amax = arr.min(), arr.max()
        if amin < lo or amax > hi:
            bad = amin if amin < lo else amax
            raise CdrError(
                f'{type_name}.{what} must be in [{lo}, {hi}] ({ptype}); got {bad!r}')
    return arr.astype(target.newbyteorder('<'))


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        if name not in obj:
            raise KeyError(name)
        return obj[name]
    return getattr(obj, name)


def _write_struct(w: _Writer, type_name: str, obj: Any, prefix: str) -> None:
    spec = get_spec(type_name)
    for f in spec.fields:
        what = f'{prefix}.{f.name}' if prefix else f.name
        try:
            value = _get(obj, f.name)
        except (KeyError, AttributeError):
            raise CdrError(f'{w.type_name}: value has no field {what!r}') from None
        _write_value(w, f, value, what)
    if not spec.fields:
        w.primitive('uint8', 0, 'structure_needs_at_least_one_member')


def _write_scalar(w: _Writer, base: str, value: Any, what: str) -> None:
    if base in PRIMITIVE_SIZES:
        w.primitive(base, value, what)
    elif base == 'string':
        if not isinstance(value, str):
            raise CdrError(f'{w.type_name}.{what} must be a str; got {value!r}')
        b = value.encode('utf-8')
        if b'\x00' in b:
            raise CdrError(f'{w.type_name}.{what} must not contain NUL characters')
        w.primitive('uint32', len(b) + 1, what)
        w.raw(b + b'\x00')
    elif base == 'wstring':
        raise CdrError('wstring fields are not supported')
    else:
        _write_struct(w, base, value, what)


def _write_value(w: _Writer, field: Field, value: Any, what: str) -> None:
    if field.array == '':
        if field.string_bound and len(value.encode('utf-8')) > field.string_bound:
            raise CdrError(f'{w.type_name}.{what} is longer than {field.string_bound} bytes')
        _write_scalar(w, field.base_type, value, what)
        return
    if field.base_type in PRIMITIVE_SIZES:
        arr = _as_array(field.base_type, value, what, w.type_name)
        n = int(arr.size)
    else:
        items = list(value)
        n = len(items)
    if field.array == 'fixed':
        if n != field.array_size:
            raise CdrError(
                f'{w.type_name}.{what} must have exactly {field.array_size} elements; got {n}')
    else:
        if field.array == 'bounded' and n > field.array_size:
            raise CdrError(
                f'{w.type_name}.{what} may have at most {field.array_size} elements; got {n}')
        w.primitive('uint32', n, f'length of {what}')
    if field.base_type in PRIMITIVE_SIZES:
        if n:
            w.align(PRIMITIVE_SIZES[field.base_type])
            w.raw(arr.tobytes())
    else:
        for i, item in enumerate(items):
            _write_scalar(w, field.base_type, item, f'{what}[{i}]')


def serialize(message: Any, type_name: str, *, _pad: bytes = b'\x00') -> bytes:
    """
    Encode a message (object with the fields as attributes, or a dict) as CDR LE.

    Parameters
    ----------
    message : object or dict
        Field values; nested messages likewise; numeric sequences any 1-D
        array-like.
    type_name : str
        ``pkg/msg/Type``.

    Returns
    -------
    bytes
        Encapsulation header + payload, no trailing padding. Alignment padding
        is zero (rclpy leaves it uninitialised; readers ignore it).

    Raises
    ------
    CdrError
        On a missing field, a value of the wrong kind or out of range, or a
        wrong fixed-array length.

    """
    full = normalize_type_name(type_name)
    w = _Writer(full, _pad)
    _write_struct(w, full, message, '')
    return b''.join(w.parts)


def message_fields(type_name: str) -> Tuple[str, ...]:
    """Field names of a type, in order."""
    return tuple(f.name for f in get_spec(type_name).fields)
