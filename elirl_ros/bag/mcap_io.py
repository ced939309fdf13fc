"""
rosbag2-compatible MCAP bags: :class:`BagWriter` and :class:`BagReader`.

Files are laid out the way rosbag2 (Jazzy, ``rosbag2_storage_mcap``, bag metadata
version 9) writes them, so ``ros2 bag info/play`` and independent readers
(rosbags, mcap tools) read them:

* MCAP profile ``ros2``; chunked, uncompressed by default (rosbag2's default),
  with message indexes, chunk indexes, statistics and summary offsets;
* one schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data
  = the ``.msg`` text with its dependencies in rosbag2's layout
  (:func:`elirl_ros.bag.schemas.schema_text`);
* one channel per topic: message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (YAML list of QoS profiles, v9 form: policy names as
  strings, durations as ``{sec, nsec}``) and ``topic_type_hash`` (REP-2011
  ``RIHS01_...``);
* messages: raw CDR bytes, ``log_time`` (receive time) and ``publish_time`` in
  integer nanoseconds, per-channel sequence numbers;
* a metadata record ``rosbag2`` whose ``serialized_metadata`` is the bag
  metadata YAML (version 9, storage ``mcap``, per-topic counts, ``ros_distro``);
  there, as in rosbag2 v9, each topic's ``offered_qos_profiles`` is a YAML
  *sequence* of profiles (the channel metadata holds the same as a string).

The library string is ours (``elirl_ros.bag ...``); rosbag2 itself writes
``libmcap <version>`` (1.1.0 in Jazzy). Readers do not interpret it.
"""

from __future__ import annotations

import functools
import io
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import (
    IO, Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Protocol,
    Sequence, Tuple, TypedDict, Union,
)

import yaml

from elirl_ros.bag import cdr as _cdr
from elirl_ros.bag import schemas as _schemas
from elirl_ros.core.errors import ElirlError

__all__ = [
    'BagError', 'BagExistsError', 'BagNotFoundError', 'BagWriteError',
    'QosProfile', 'TopicInfo', 'BagMessage', 'BagWriter', 'BagReader',
    'DURATION_INFINITE', 'METADATA_VERSION', 'dump_qos_profiles', 'parse_qos_profiles',
    'dump_yaml', 'Recovery', 'recover_bag',
]

#: rosbag2 bag-metadata version written (Jazzy).
METADATA_VERSION = 9
#: RMW_DURATION_INFINITE as (sec, nsec): what Jazzy records for unset durations.
DURATION_INFINITE = (9223372036, 854775807)
#: MCAP chunk size rosbag2 uses by default (mcap C++ DefaultChunkSize).
DEFAULT_CHUNK_SIZE = 768 * 1024
LIBRARY = 'elirl_ros.bag 0.1 (rosbag2 jazzy layout)'

#: A bag path argument: str or os.PathLike.
_PathArg = Union[str, 'os.PathLike[str]']


class BagError(ElirlError, ValueError):
    """A bag cannot be written or read (corrupt, truncated, wrong profile, misuse)."""


class BagExistsError(BagError, FileExistsError):
    """The writer refuses to overwrite an existing file."""


class BagNotFoundError(BagError, FileNotFoundError):
    """The bag file does not exist."""


class BagWriteError(BagError, OSError):
    """
    The file could not be written (a full disk, a file-size limit, an I/O error).

    The writer is closed without summary: what reached closed chunks before is
    read with ``BagReader(path, recover=True)`` / :func:`recover_bag`.
    """


# --------------------------------------------------------------------------- QoS

_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
_RELIABILITY = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                4: 'best_available'}
_DURABILITY = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
               4: 'best_available'}
_LIVELINESS = {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
               5: 'best_available'}


def _policy(table: Dict[int, str], value: Any, what: str) -> str:
    if isinstance(value, bool):
        raise BagError(f'QoS {what} must be a policy name or rmw enum value; got {value!r}')
    if isinstance(value, int):
        if value not in table:
            raise BagError(f'QoS {what} enum value must be one of {sorted(table)}; got {value}')
        return table[value]
    name = getattr(value, 'name', value)  # rclpy enums
    if isinstance(name, str):
        name = name.lower()
        if name in table.values():
            return name
    raise BagError(f'QoS {what} must be one of {sorted(table.values())}; got {value!r}')


def _duration(value: Any, what: str) -> Tuple[int, int]:
    if hasattr(value, 'nanoseconds'):  # rclpy.duration.Duration
        value = divmod(int(value.nanoseconds), 10**9)
    if isinstance(value, dict):
        value = (value.get('sec'), value.get('nsec'))
    try:
        sec, nsec = (int(v) for v in value)
    except (TypeError, ValueError):
        raise BagError(f'QoS {what} must be (sec, nsec); got {value!r}') from None
    if sec < 0 or not 0 <= nsec < 10**9:
        raise BagError(f'QoS {what} must have sec >= 0 and 0 <= nsec < 1e9; got {value!r}')
    return sec, nsec


@dataclass(frozen=True)
class QosProfile:
    """
    One offered QoS profile as rosbag2 stores it (v9: policy names as strings).

    The defaults are what Jazzy records for an rclpy publisher created with
    ``depth=10`` and otherwise default policies: keep_last 10, reliable,
    volatile, automatic liveliness, infinite deadline/lifespan/lease.
    """

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline: Tuple[int, int] = DURATION_INFINITE
    lifespan: Tuple[int, int] = DURATION_INFINITE
    liveliness: str = 'automatic'
    liveliness_lease_duration: Tuple[int, int] = DURATION_INFINITE
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, 'history', _policy(_HISTORY, self.history, 'history'))
        set_(self, 'reliability', _policy(_RELIABILITY, self.reliability, 'reliability'))
        set_(self, 'durability', _policy(_DURABILITY, self.durability, 'durability'))
        set_(self, 'liveliness', _policy(_LIVELINESS, self.liveliness, 'liveliness'))
        for name in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            set_(self, name, _duration(getattr(self, name), name))
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise BagError(f'QoS depth must be an integer >= 0; got {self.depth!r}')
        set_(self, 'avoid_ros_namespace_conventions', bool(self.avoid_ros_namespace_conventions))

    @classmethod
    def latched(cls, depth: int = 1) -> 'QosProfile':
        """Reliable, transient_local, keep_last ``depth`` (latched topics)."""
        return cls(depth=depth, durability='transient_local')

    @classmethod
    def from_rclpy(cls, profile: Any) -> 'QosProfile':
        """Build from an ``rclpy.qos.QoSProfile`` (attribute access only, no import)."""
        return cls(
            history=_policy(_HISTORY, int(profile.history), 'history'),
            depth=int(profile.depth),
            reliability=_policy(_RELIABILITY, int(profile.reliability), 'reliability'),
            durability=_policy(_DURABILITY, int(profile.durability), 'durability'),
            deadline=profile.deadline, lifespan=profile.lifespan,
            liveliness=_policy(_LIVELINESS, int(profile.liveliness), 'liveliness'),
            liveliness_lease_duration=profile.liveliness_lease_duration,
            avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)

    def rmw_values(self) -> Dict[str, Any]:
        """Policies as rmw enum integers and durations as nanoseconds (for rclpy)."""
        inv = {k: {v: i for i, v in t.items()} for k, t in
               (('history', _HISTORY), ('reliability', _RELIABILITY),
                ('durability', _DURABILITY), ('liveliness', _LIVELINESS))}
        return {
            'history': inv['history'][self.history], 'depth': self.depth,
            'reliability': inv['reliability'][self.reliability],
            'durability': inv['durability'][self.durability],
            'liveliness': inv['liveliness'][self.liveliness],
            'deadline_ns': self.deadline[0] * 10**9 + self.deadline[1],
            'lifespan_ns': self.lifespan[0] * 10**9 + self.lifespan[1],
            'liveliness_lease_duration_ns': (self.liveliness_lease_duration[0] * 10**9
                                             + self.liveliness_lease_duration[1]),
            'avoid_ros_namespace_conventions': self.avoid_ros_namespace_conventions,
        }


def _qos_dict(p: QosProfile) -> Dict[str, Any]:
    return {
        'history': p.history, 'depth': p.depth, 'reliability': p.reliability,
        'durability': p.durability,
        'deadline': {'sec': p.deadline[0], 'nsec': p.deadline[1]},
        'lifespan': {'sec': p.lifespan[0], 'nsec': p.lifespan[1]},
        'liveliness': p.liveliness,
        'liveliness_lease_duration': {'sec': p.liveliness_lease_duration[0],
                                      'nsec': p.liveliness_lease_duration[1]},
        'avoid_ros_namespace_conventions': p.avoid_ros_namespace_conventions,
    }


def dump_qos_profiles(profiles: Sequence[QosProfile]) -> str:
    """Serialize profiles as rosbag2 Jazzy does (yaml-cpp block style, no final newline)."""
    return dump_yaml([_qos_dict(p) for p in profiles])


#: libyaml's safe loader where PyYAML was built with it (same results, ~10x faster).
_SafeLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def _load_yaml(text: str, what: str) -> Any:
    try:
        return yaml.load(text, Loader=_SafeLoader)
    except yaml.YAMLError as exc:
        raise BagError(f'{what} is not valid YAML: {exc}') from None


def parse_qos_profiles(value: Any) -> Tuple[QosProfile, ...]:
    """
    Parse ``offered_qos_profiles``: a YAML string or an already-decoded sequence.

    The channel metadata holds a string; rosbag2's v9 bag metadata a sequence of
    mappings. Policies may be v9 names or pre-v9 integers.
    """
    if isinstance(value, (list, tuple)):
        return _profiles(list(value), repr(value)[:80])
    if value is None:
        return ()
    return _parse_qos_text(str(value))


@functools.lru_cache(maxsize=256)
def _parse_qos_text(text: str) -> Tuple[QosProfile, ...]:
    """Parse an ``offered_qos_profiles`` string (cached: one per topic type)."""
    if not text or not text.strip():
        return ()
    items = _load_yaml(text, 'offered_qos_profiles')
    if items is None:
        return ()
    return _profiles(items, text[:80])


def _profiles(items: Any, shown: str) -> Tuple[QosProfile, ...]:
    if not isinstance(items, list):
        raise BagError(f'offered_qos_profiles must be a YAML list; got {shown!r}')
    out = []
    for item in items:
        if not isinstance(item, dict):
            raise BagError(f'offered_qos_profiles entry must be a mapping; got {item!r}')
        try:
            out.append(QosProfile(**{k: item[k] for k in QosProfile.__dataclass_fields__
                                     if k in item}))
        except TypeError as exc:
            raise BagError(f'bad offered_qos_profiles entry {item!r}: {exc}') from None
    return tuple(out)


# --------------------------------------------------------------------------- YAML out

# Strings yaml-cpp leaves plain; everything else is double-quoted, as it does.
_PLAIN_RE = re.compile(r'^[A-Za-z_/][A-Za-z0-9_/.\-]*$')
_YAML_WORDS = {'true', 'false', 'null', 'yes', 'no', 'on', 'off', 'y', 'n', '~'}


class _Rosbag2Dumper(yaml.SafeDumper):
    """PyYAML in yaml-cpp's block style, the layout rosbag2 writes its YAML in."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        # yaml-cpp indents a sequence under a mapping key; PyYAML by default does not.
        return super().increase_indent(flow, False)


def _represent_str(dumper: yaml.SafeDumper, value: str) -> yaml.ScalarNode:
    plain = _PLAIN_RE.match(value) and value.lower() not in _YAML_WORDS
    return dumper.represent_scalar('tag:yaml.org,2002:str', value,
                                   style=None if plain else '"')


def _represent_none(dumper: yaml.SafeDumper, _value: None) -> yaml.ScalarNode:
    return dumper.represent_scalar('tag:yaml.org,2002:null', '~')


def _represent_dict(dumper: yaml.SafeDumper, value: Dict[Any, Any]) -> yaml.Node:
    if not value:  # yaml-cpp writes an empty map node as null
        return _represent_none(dumper, None)
    return dumper.represent_mapping('tag:yaml.org,2002:map', value.items())


_Rosbag2Dumper.add_representer(str, _represent_str)
_Rosbag2Dumper.add_representer(type(None), _represent_none)
_Rosbag2Dumper.add_representer(dict, _represent_dict)


def dump_yaml(value: Any) -> str:
    """
    Dump ``value`` (dicts, lists, str, int, bool, None) as rosbag2's YAML.

    Block style with sequences indented under their key, mapping keys in
    insertion order, plain strings where yaml-cpp writes them plain and
    double-quoted otherwise, ``~`` for None and empty maps, ``[]`` for empty
    lists, lines never wrapped, no final newline.
    """
    text = yaml.dump(value, Dumper=_Rosbag2Dumper, default_flow_style=False,
                     sort_keys=False, allow_unicode=True, width=2**31 - 1, indent=2)
    return text[:-1] if text.endswith('\n') else text


# --------------------------------------------------------------------------- records

@dataclass(frozen=True)
class TopicInfo:
    """
    A recorded topic.

    Attributes
    ----------
    name, type_name : str
        Topic and message type (``pkg/msg/Type``).
    serialization_format : str
        ``'cdr'``.
    qos : tuple of QosProfile
        Offered QoS profiles recorded for the topic.
    type_hash : str
        ``RIHS01_...`` or ``''``.
    message_count : int
    schema_text : str
        The ``ros2msg`` schema data.

    """

    name: str
    type_name: str
    serialization_format: str
    qos: Tuple[QosProfile, ...]
    type_hash: str
    message_count: int
    schema_text: str


class BagMessage(NamedTuple):
    """One recorded message: raw CDR bytes and integer-nanosecond times."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int


# --------------------------------------------------------------------------- writer

class _McapWriter(Protocol):
    """
    The part of :class:`mcap.writer.Writer` the bag writer uses.

    mcap (1.6) leaves some of these methods unannotated (``flush``, ``finish``;
    the return of ``register_schema``); this states what they return.
    """

    def start(self, profile: str = ..., library: str = ...) -> None: ...

    def register_schema(self, name: str, encoding: str, data: bytes) -> int: ...

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Dict[str, str] = ...) -> int: ...

    def add_message(self, channel_id: int, log_time: int, data: bytes,
                    publish_time: int, sequence: int = ...) -> None: ...

    def add_metadata(self, name: str, data: Dict[str, str]) -> None: ...

    def flush(self) -> None: ...

    def finish(self) -> None: ...


class _TopicRecord(TypedDict):
    """What the writer keeps per topic (for the channel and the bag metadata)."""

    type: str
    channel: int
    qos: List[Dict[str, Any]]
    hash: str
    count: int
    seq: int


class BagWriter:
    """
    Write a rosbag2-compatible ``.mcap`` file. A context manager.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create. It must not exist (never overwritten).
    compression : {'none', 'zstd', 'lz4'}
        Chunk compression; rosbag2's default is none.
    chunk_size : int
        Target uncompressed chunk size in bytes.
    ros_distro : str
        Stored in the bag metadata.
    custom_data : dict of str to str, optional
        rosbag2 ``custom_data``.
    flush_every : int, optional
        Close the open chunk and write it to the file (:meth:`flush`) after this
        many messages (None: only when it reaches ``chunk_size``).
    flush_interval_s : float, optional
        Likewise once this many seconds passed since the last flush, checked on
        :meth:`write` and :meth:`maybe_flush` (call it from a timer).

    Raises
    ------
    BagExistsError
        If ``path`` exists.

    Notes
    -----
    What a crash (SIGKILL, power loss after the OS wrote the pages, a full
    disk) can lose is the open chunk: at most ``flush_every`` messages, those
    of the last ``flush_interval_s`` seconds (plus the timer period), and at
    most ``chunk_size`` bytes. Everything in closed chunks is read back by
    ``BagReader(path, recover=True)`` and copied to a closed bag by
    :func:`recover_bag`.

    """

    def __init__(self, path: _PathArg, *, compression: str = 'none',
                 chunk_size: int = DEFAULT_CHUNK_SIZE, ros_distro: str = 'jazzy',
                 custom_data: Optional[Dict[str, str]] = None,
                 flush_every: Optional[int] = None,
                 flush_interval_s: Optional[float] = None) -> None:
        from mcap.writer import CompressionType, Writer
        comp = {'none': CompressionType.NONE, 'zstd': CompressionType.ZSTD,
                'lz4': CompressionType.LZ4}.get(compression)
        if comp is None:
            raise BagError(
                f"compression must be 'none', 'zstd' or 'lz4'; got {compression!r}")
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise BagError(f'chunk_size must be a positive integer; got {chunk_size!r}')
        if custom_data is not None and not all(
                isinstance(k, str) and isinstance(v, str) for k, v in custom_data.items()):
            raise BagError(f'custom_data must map str to str; got {custom_data!r}')
        self._flush_every: Optional[int] = None
        self._flush_interval: Optional[float] = None
        self.set_flush_policy(flush_every, flush_interval_s)
        self.path = Path(path)
        try:
            self._file: Optional[IO[bytes]] = open(self.path, 'xb')
        except FileExistsError:
            raise BagExistsError(
                f'bag {str(self.path)!r} already exists; refusing to overwrite it') from None
        self._writer: _McapWriter = Writer(self._file, chunk_size=chunk_size,
                                           compression=comp)
        self._writer.start(profile='ros2', library=LIBRARY)
        self._compression = compression
        self._ros_distro = ros_distro
        self._custom_data = dict(custom_data or {})
        self._schema_ids: Dict[str, int] = {}
        self._topics: Dict[str, _TopicRecord] = {}
        self._min_time: Optional[int] = None
        self._max_time: Optional[int] = None
        self._count = 0
        self._unflushed = 0
        self._last_flush = time.monotonic()

    def set_flush_policy(self, flush_every: Optional[int] = None,
                         flush_interval_s: Optional[float] = None) -> None:
        """
        Set when chunks are closed early (see the class parameters; None: never).

        Raises
        ------
        BagError
            If ``flush_every`` is not an integer >= 1 or ``flush_interval_s`` not > 0.

        """
        if flush_every is not None and (isinstance(flush_every, bool)
                                        or not isinstance(flush_every, int) or flush_every < 1):
            raise BagError(f'flush_every must be an integer >= 1 or None; got {flush_every!r}')
        interval = flush_interval_s
        if interval is not None and (
                isinstance(interval, bool) or not isinstance(interval, (int, float))
                or not interval > 0 or interval != interval):
            raise BagError(
                f'flush_interval_s must be a number > 0 or None; got {flush_interval_s!r}')
        self._flush_every = flush_every
        self._flush_interval = None if flush_interval_s is None else float(flush_interval_s)

    @property
    def flush_every(self) -> Optional[int]:
        """Messages after which the open chunk is closed (None: only by size)."""
        return self._flush_every

    @property
    def flush_interval_s(self) -> Optional[float]:
        """Seconds after which the open chunk is closed (None: only by size or count)."""
        return self._flush_interval

    @property
    def unflushed(self) -> int:
        """Messages written since the last flush (in the open chunk: what a crash loses)."""
        return self._unflushed

    def flush(self, *, fsync: bool = False) -> None:
        """
        Close the open chunk and hand everything written so far to the OS.

        After this a crash of the process loses nothing written before; with
        ``fsync`` the data also survive a crash of the machine.
        """
        self._check_open()
        assert self._file is not None
        try:
            self._writer.flush()        # finalises the chunk, flushes the stream
            self._file.flush()
            if fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail(exc)
        self._unflushed = 0
        self._last_flush = time.monotonic()

    def _fail(self, exc: OSError) -> None:
        """Give up on a file that cannot be written; leave it recoverable; raise."""
        safe = self._count - self._unflushed
        file, self._file = self._file, None
        if file is not None:
            try:
                file.close()        # flushing the buffer fails again: ignored
            except OSError:
                pass
        raise BagWriteError(
            f'bag {str(self.path)!r} could not be written ({exc}); the {safe} messages '
            f'flushed before are in closed chunks (`python -m elirl_ros.bag recover '
            f'{self.path} OUT.mcap` copies them to a closed bag), the {self._unflushed} '
            'after them are lost') from exc

    def maybe_flush(self) -> bool:
        """Flush if the policy says so (messages pending past the interval); return whether."""
        if self._file is None or not self._unflushed:
            return False
        due = (self._flush_every is not None and self._unflushed >= self._flush_every) or (
            self._flush_interval is not None
            and time.monotonic() - self._last_flush >= self._flush_interval)
        if due:
            self.flush()
        return due

    # -- context manager
    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._file is None

    def _check_open(self) -> None:
        if self._file is None:
            raise BagError(f'bag {str(self.path)!r} is closed')

    def add_topic(self, topic: str, type_name: str,
                  qos: Optional[Sequence[QosProfile]] = None, *,
                  schema: Optional[str] = None, type_hash: Optional[str] = None) -> None:
        """
        Declare a topic (creates its schema and channel).

        Parameters
        ----------
        topic : str
            Absolute topic name (``/elirl/demonstrations``).
        type_name : str
            ``pkg/msg/Type``.
        qos : sequence of QosProfile, optional
            Offered profiles; default ``[QosProfile()]``.
        schema, type_hash : str, optional
            Override the generated ``ros2msg`` text / ``RIHS01`` hash (for types
            whose definition is not available here).

        Re-declaring a topic with the same type is a no-op (as in rosbag2);
        with another type it is an error.

        """
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith('/'):
            raise BagError(f"topic must be an absolute name starting with '/'; got {topic!r}")
        try:
            full = _schemas.normalize_type_name(type_name)
        except _schemas.SchemaError as exc:
            raise BagError(str(exc)) from None
        if topic in self._topics:
            if self._topics[topic]['type'] != full:
                raise BagError(
                    f'topic {topic!r} is already recorded as {self._topics[topic]["type"]}; '
                    f'cannot add it again as {full}')
            return
        profiles = tuple([QosProfile()] if qos is None else qos)
        if not all(isinstance(p, QosProfile) for p in profiles):
            raise BagError(f'qos must be a sequence of QosProfile; got {qos!r}')
        try:
            text = _schemas.schema_text(full) if schema is None else schema
            digest = _schemas.type_hash(full) if type_hash is None else type_hash
        except _schemas.SchemaError as exc:
            raise BagError(f'topic {topic!r}: {exc}') from None
        if full not in self._schema_ids:
            self._schema_ids[full] = self._writer.register_schema(
                name=full, encoding='ros2msg', data=text.encode('utf-8'))
        qos_text = dump_qos_profiles(profiles)
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schema_ids[full],
            metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': digest})
        self._topics[topic] = {'type': full, 'channel': channel_id,
                               'qos': [_qos_dict(p) for p in profiles],
                               'hash': digest, 'count': 0, 'seq': 0}

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None, sequence: Optional[int] = None) -> None:
        """
        Append one serialized (CDR) message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        data : bytes
            Raw CDR bytes (encapsulation header included).
        log_time_ns : int
            Receive time, integer nanoseconds >= 0.
        publish_time_ns : int, optional
            Send time; defaults to ``log_time_ns``.
        sequence : int, optional
            Defaults to a per-topic counter starting at 1.

        """
        self._check_open()
        info = self._topics.get(topic)
        if info is None:
            raise BagError(f'topic {topic!r} was not added; known: {sorted(self._topics)}')
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise BagError(f'data must be bytes (CDR); got {type(data).__name__}')
        for what, t in (('log_time_ns', log_time_ns), ('publish_time_ns', publish_time_ns)):
            if t is not None and (isinstance(t, bool) or not isinstance(t, int)
                                  or not 0 <= t < 2**64):
                raise BagError(f'{what} must be an integer in [0, 2**64); got {t!r}')
        info['seq'] += 1
        seq = info['seq'] if sequence is None else int(sequence)
        try:
            self._writer.add_message(
                channel_id=info['channel'], log_time=log_time_ns, data=bytes(data),
                publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                sequence=seq & 0xFFFFFFFF)
        except OSError as exc:      # a chunk reached chunk_size and could not be written
            self._unflushed += 1
            self._fail(exc)
        info['count'] += 1
        self._count += 1
        self._unflushed += 1
        self._min_time = log_time_ns if self._min_time is None else min(self._min_time,
                                                                        log_time_ns)
        self._max_time = log_time_ns if self._max_time is None else max(self._max_time,
                                                                        log_time_ns)
        if self._flush_every is not None or self._flush_interval is not None:
            self.maybe_flush()

    def write_message(self, topic: str, message: Any, log_time_ns: int,
                      **kwargs: Optional[int]) -> bytes:
        """
        Serialize ``message`` (object or dict) as the topic's type and write it.

        Returns the CDR bytes written.
        """
        self._check_open()
        info = self._topics.get(topic)
        if info is None:
            raise BagError(f'topic {topic!r} was not added; known: {sorted(self._topics)}')
        data = _cdr.serialize(message, info['type'])
        self.write(topic, data, log_time_ns, **kwargs)
        return data

    def _serialized_metadata(self) -> str:
        start = self._min_time or 0
        duration = 0 if self._min_time is None or self._max_time is None \
            else self._max_time - self._min_time
        name = self.path.name
        meta = {
            'version': METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self._count,
            'topics_with_message_count': [
                {'topic_metadata': {
                    'name': topic, 'type': info['type'], 'serialization_format': 'cdr',
                    # version 9: a YAML sequence here (rosbag2_storage's yaml.hpp
                    # decodes a string only for versions 4-8); the channel
                    # metadata keeps the string form, as rosbag2 writes both.
                    'offered_qos_profiles': info['qos'],
                    'type_description_hash': info['hash']},
                 'message_count': info['count']}
                for topic, info in self._topics.items()],
            # MCAP chunk compression is storage-internal; rosbag2's own
            # compression fields stay empty (as rosbag2 writes with -s mcap).
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{'path': name,
                       'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration},
                       'message_count': self._count}],
            'custom_data': self._custom_data,
            'ros_distro': self._ros_distro,
        }
        return dump_yaml(meta)

    def close(self) -> None:
        """
        Write the rosbag2 metadata record and the MCAP summary; close the file.

        Safe to call twice. Called by ``__exit__`` also when the block raised,
        so everything written so far stays readable.
        """
        if self._file is None:
            return
        try:
            self._writer.add_metadata('rosbag2', {
                'serialized_metadata': self._serialized_metadata()})
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail(exc)
        finally:
            if self._file is not None:
                self._file.close()
                self._file = None


# --------------------------------------------------------------------------- reader

_MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_HEADER = 0x01
#: Opcodes 0x01-0x10 are MCAP's; a reader skips others.
_OP_LAST_KNOWN = 0x10


@dataclass(frozen=True)
class Recovery:
    """
    How a bag that was not closed (no MCAP summary) was read.

    Attributes
    ----------
    file_size : int
        Bytes in the file.
    readable_bytes : int
        End of the last complete record: what the scan used.
    messages : int
        Messages recovered: those of every complete chunk, in file order (a
        prefix of what was written).
    chunks : int
        Complete data records (chunks, or messages outside chunks) that held them.
    stopped : str
        Why the scan stopped (where the file is cut off, or a corrupt record).

    """

    file_size: int
    readable_bytes: int
    messages: int
    chunks: int
    stopped: str

    def describe(self) -> str:
        """One line for a person: the bag was not closed, what was recovered."""
        return (f'the bag was not closed (no MCAP summary: the recorder crashed or the disk '
                f'filled up); recovered {self.messages} messages from {self.chunks} complete '
                f'chunks ({self.readable_bytes} of {self.file_size} bytes; {self.stopped})')

    def warning(self, bag: str) -> str:
        """Return the line every bag command prints for this bag: what, and how to recover it."""
        return (f'warning: {bag}: {self.describe()}; `python -m elirl_ros.bag recover {bag} '
                'OUT.mcap` writes a closed copy')


def _records(body: bytes) -> List[Any]:
    """Parse one complete top-level record (chunks decompressed, CRCs checked)."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader
    out: List[Any] = []
    it = StreamReader(io.BytesIO(body), skip_magic=True, validate_crcs=True).records
    try:
        for rec in it:
            out.append(rec)
    except EndOfFile:   # after the record: StreamReader reads on until a footer
        pass
    return out


class BagReader:
    """
    Read a rosbag2 MCAP file. A context manager.

    Parameters
    ----------
    path : str or Path
    recover : bool
        Read a bag that was not closed (a recorder killed, a disk full: no MCAP
        summary) by scanning it from the start: the messages of every complete
        chunk are read, in file order, and :attr:`recovery` says what was found.
        Without it such a bag is an error.

    Raises
    ------
    BagNotFoundError
        If the file does not exist.
    BagError
        If it is not an MCAP file, not of profile ``ros2``, or truncated/corrupt
        (with ``recover``: only if not even the MCAP magic and header are there).

    Attributes
    ----------
    topics : dict of str to TopicInfo
    metadata : dict or None
        The rosbag2 ``serialized_metadata`` parsed, if the file has one.
    message_count : int
    start_time_ns, end_time_ns : int
        First and last log time (0, 0 for an empty bag).
    library : str
    recovery : Recovery or None
        None for a closed bag; else what the recovery scan found.

    """

    def __init__(self, path: _PathArg, *, recover: bool = False) -> None:
        from mcap.reader import SeekingReader
        self.path = Path(path)
        if not self.path.exists():
            raise BagNotFoundError(f'bag {str(self.path)!r} does not exist')
        if self.path.is_dir():
            raise BagError(
                f'{str(self.path)!r} is a directory; pass the .mcap file inside it')
        self._file: Optional[IO[bytes]] = open(self.path, 'rb')
        self._reader: Any = None
        self._data_records: List[Tuple[int, int]] = []
        self.recovery: Optional[Recovery] = None
        self.metadata: Optional[Dict[str, Any]] = None
        problem = None
        try:
            self._reader = SeekingReader(self._file, validate_crcs=True)
            header = self._reader.get_header()
            summary = self._reader.get_summary()
            if summary is None:
                problem = ('has no MCAP summary: it is truncated (the writer did not close it) '
                           'or corrupt')
        except Exception as exc:  # mcap raises many exception types on bad input
            problem = (f'is not a readable MCAP file (truncated or corrupt?): '
                       f'{type(exc).__name__}: {exc}')
        if problem is not None:
            if not recover:
                self.close()
                raise BagError(
                    f'bag {str(self.path)!r} {problem}; `python -m elirl_ros.bag recover '
                    f'{self.path} OUT.mcap` copies its complete chunks to a closed bag')
            self._reader = None
            try:
                self._scan()
            except BaseException:
                self.close()
                raise
            return
        if header.profile != 'ros2':
            self.close()
            raise BagError(
                f"bag {str(self.path)!r} has MCAP profile {header.profile!r}; expected 'ros2'")
        self.library = header.library
        stats = summary.statistics
        counts = dict(stats.channel_message_counts) if stats else {}
        self.message_count = stats.message_count if stats else 0
        self.start_time_ns = stats.message_start_time if stats and self.message_count else 0
        self.end_time_ns = stats.message_end_time if stats and self.message_count else 0
        self._set_topics(summary.channels, summary.schemas, counts)
        try:
            for rec in self._reader.iter_metadata():
                self._take_metadata(rec)
        except BagError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise BagError(
                f'bag {str(self.path)!r}: cannot read metadata records: '
                f'{type(exc).__name__}: {exc}') from None

    def _take_metadata(self, rec: Any) -> None:
        if rec.name == 'rosbag2' and 'serialized_metadata' in rec.metadata:
            self.metadata = _load_yaml(rec.metadata['serialized_metadata'],
                                       'rosbag2 serialized_metadata')

    def _set_topics(self, channels: Dict[int, Any], schemas: Dict[int, Any],
                    counts: Dict[int, int]) -> None:
        self._types: Dict[int, str] = {}
        self._topic_of: Dict[int, str] = {}
        self.topics: Dict[str, TopicInfo] = {}
        for cid, ch in sorted(channels.items()):
            schema = schemas.get(ch.schema_id)
            if schema is None:
                self.close()
                raise BagError(f'bag {str(self.path)!r}: channel {ch.topic!r} has no schema')
            if ch.message_encoding != 'cdr' or schema.encoding != 'ros2msg':
                self.close()
                raise BagError(
                    f'bag {str(self.path)!r}: topic {ch.topic!r} has message encoding '
                    f'{ch.message_encoding!r} / schema encoding {schema.encoding!r}; '
                    "expected 'cdr' / 'ros2msg'")
            try:
                qos = parse_qos_profiles(ch.metadata.get('offered_qos_profiles', ''))
            except BagError as exc:
                self.close()
                raise BagError(f'bag {str(self.path)!r}: topic {ch.topic!r}: {exc}') from None
            self._types[cid] = schema.name
            self._topic_of[cid] = ch.topic
            self.topics[ch.topic] = TopicInfo(
                name=ch.topic, type_name=schema.name, serialization_format=ch.message_encoding,
                qos=qos, type_hash=ch.metadata.get('topic_type_hash', ''),
                message_count=int(counts.get(cid, 0)),
                schema_text=schema.data.decode('utf-8', errors='replace'))

    def _scan(self) -> None:
        """Read a bag without summary record by record; keep every complete one."""
        from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
        assert self._file is not None
        f = self._file
        size = os.fstat(f.fileno()).st_size
        f.seek(0)
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise BagError(
                f'bag {str(self.path)!r} is not a readable MCAP file: it does not start with '
                f'the MCAP magic ({size} bytes; empty, cut off in the first 8 bytes, or not '
                'MCAP)')
        header = None
        schemas: Dict[int, Any] = {}
        channels: Dict[int, Any] = {}
        counts: Dict[int, int] = {}
        n = 0
        times: List[int] = []
        pos = len(_MCAP_MAGIC)
        data_end = False
        stopped = f'the file ends at byte {size} after a complete record'
        while True:
            f.seek(pos)
            head = f.read(9)
            if not head:
                break
            if len(head) < 9:
                stopped = f'the record at byte {pos} is cut off at byte {size}'
                break
            opcode, length = head[0], int.from_bytes(head[1:], 'little')
            if pos + 9 + length > size:
                stopped = (f'the record at byte {pos} (opcode 0x{opcode:02x}, {9 + length} '
                           f'bytes) is cut off at byte {size}')
                break
            if header is None and opcode != _OP_HEADER:
                raise BagError(
                    f'bag {str(self.path)!r} is not a readable MCAP file: the first record '
                    f'is not a header (opcode 0x{opcode:02x})')
            try:
                records = _records(head + f.read(length))
                if not records and opcode <= _OP_LAST_KNOWN:
                    raise ValueError('the record does not parse')
                known = set(channels)
                for rec in records:
                    if isinstance(rec, Channel):
                        known.add(rec.id)
                    elif isinstance(rec, Message) and rec.channel_id not in known:
                        raise ValueError(f'message on unknown channel {rec.channel_id}')
            except Exception as exc:
                stopped = (f'the record at byte {pos} is corrupt '
                           f'({type(exc).__name__}: {exc})')
                break
            messages = 0
            for rec in records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    messages += 1
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                    times.append(int(rec.log_time))
                elif isinstance(rec, Metadata):
                    self._take_metadata(rec)
            if messages:
                n += messages
                self._data_records.append((pos, 9 + length))
            pos += 9 + length
            data_end = data_end or any(isinstance(rec, DataEnd) for rec in records)
            if any(isinstance(rec, Footer) for rec in records):
                stopped = 'the footer was reached'
                break
        if data_end:
            stopped = f'every data record is complete; in the summary after them, {stopped}'
        if header is None:
            raise BagError(
                f'bag {str(self.path)!r} is not a readable MCAP file: it is cut off before '
                f'the end of its header record ({size} bytes)')
        if header.profile != 'ros2':
            raise BagError(
                f"bag {str(self.path)!r} has MCAP profile {header.profile!r}; expected 'ros2'")
        self.library = header.library
        self.message_count = n
        self.start_time_ns = min(times) if times else 0
        self.end_time_ns = max(times) if times else 0
        self._set_topics(channels, schemas, counts)
        self.recovery = Recovery(size, pos, n, len(self._data_records), stopped)

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the file (safe to call twice)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def messages(self, topics: Optional[Iterable[str]] = None, *,
                 log_time_order: bool = False) -> Iterator[BagMessage]:
        """
        Iterate messages in recorded (file) order, or by log time.

        Parameters
        ----------
        topics : iterable of str, optional
            Only these topics (unknown names are an error).
        log_time_order : bool
            Sort by log time instead of file order (equal for bags we write).

        Yields
        ------
        BagMessage
            ``(topic, type_name, data, log_time_ns, publish_time_ns, sequence)``.

        """
        if self._file is None:
            raise BagError(f'bag {str(self.path)!r} is closed')
        wanted = None
        if topics is not None:
            wanted = list(topics)
            unknown = sorted(set(wanted) - set(self.topics))
            if unknown:
                raise BagError(f'topics {unknown} are not in the bag; it has '
                               f'{sorted(self.topics)}')
        if self._reader is None:   # recovered: the complete records the scan kept
            it: Iterator[Any] = self._recovered(wanted, log_time_order)
        else:
            it = self._reader.iter_messages(topics=wanted, log_time_order=log_time_order)
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:
                raise BagError(
                    f'bag {str(self.path)!r} is corrupt while reading messages: '
                    f'{type(exc).__name__}: {exc}') from None
            _schema, channel, msg = item
            yield BagMessage(channel.topic, self._types[channel.id], bytes(msg.data),
                             int(msg.log_time), int(msg.publish_time), int(msg.sequence))

    def _recovered(self, wanted: Optional[List[str]],
                   log_time_order: bool) -> Iterator[Tuple[None, Any, Any]]:
        from mcap.records import Message
        assert self._file is not None
        channels = {cid: _ChannelRef(cid, topic) for cid, topic in self._topic_of.items()}
        out = []
        for pos, length in self._data_records:
            self._file.seek(pos)
            for rec in _records(self._file.read(length)):
                if isinstance(rec, Message) and (
                        wanted is None or channels[rec.channel_id].topic in wanted):
                    item = (None, channels[rec.channel_id], rec)
                    if not log_time_order:
                        yield item
                    else:
                        out.append(item)
        if log_time_order:
            out.sort(key=lambda item: item[2].log_time)   # stable: file order on ties
            yield from out

    def read_messages(self, topics: Optional[Iterable[str]] = None) -> Iterator[
            Tuple[BagMessage, Any]]:
        """Like :meth:`messages`, also decoding each with :mod:`elirl_ros.bag.cdr`."""
        for m in self.messages(topics):
            try:
                yield m, _cdr.deserialize(m.data, m.type_name)
            except _cdr.CdrError as exc:
                raise BagError(
                    f'bag {str(self.path)!r}: message on {m.topic!r} at {m.log_time_ns} ns: '
                    f'{exc}') from None


class _ChannelRef(NamedTuple):
    id: int
    topic: str


# --------------------------------------------------------------------------- recovery

def recover_bag(src: _PathArg, dst: _PathArg) -> Tuple[Optional[Recovery], int]:
    """
    Copy what is readable of ``src`` (a bag maybe not closed) to a new closed bag ``dst``.

    Every topic, with its type, schema text, type hash and offered QoS, and
    every message of the complete chunks, with its times and sequence number,
    in file order; the rosbag2 metadata are written anew (``custom_data`` and
    ``ros_distro`` kept when ``src`` still has them). Never in place and never
    over an existing file.

    Returns
    -------
    recovery : Recovery or None
        What the scan of ``src`` found; None if ``src`` was a closed bag (then
        ``dst`` is a plain copy of its messages).
    messages : int
        Messages written to ``dst``.

    Raises
    ------
    BagExistsError
        If ``dst`` exists (``src`` itself included).
    BagError
        If ``src`` has not even an MCAP header.

    """
    src, dst = Path(src), Path(dst)
    if dst.exists():
        same = dst.resolve() == src.resolve()
        raise BagExistsError(
            f'{str(dst)!r} ' + ('is the bag to recover; write the copy to a new file'
                                if same else 'already exists; refusing to overwrite it'))
    with BagReader(src, recover=True) as r:
        meta = r.metadata or {}
        custom = meta.get('custom_data') if isinstance(meta.get('custom_data'), dict) else {}
        with BagWriter(dst, ros_distro=str(meta.get('ros_distro') or 'jazzy'),
                       custom_data={str(k): str(v) for k, v in (custom or {}).items()}) as w:
            for name, info in r.topics.items():
                w.add_topic(name, info.type_name, info.qos, schema=info.schema_text,
                            type_hash=info.type_hash)
            n = 0
            for m in r.messages():
                w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
                n += 1
        return r.recovery, n
