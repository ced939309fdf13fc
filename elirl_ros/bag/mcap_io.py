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
  metadata YAML (version 9, storage ``mcap``, per-topic counts, ``ros_distro``).

The library string is ours (``elirl_ros.bag ...``); rosbag2 itself writes
``libmcap <version>`` (1.1.0 in Jazzy). Readers do not interpret it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Dict, Iterable, Iterator, NamedTuple, Optional, Sequence, Tuple

import yaml

from elirl_ros.bag import cdr as _cdr
from elirl_ros.bag import schemas as _schemas

__all__ = [
    'BagError', 'BagExistsError', 'BagNotFoundError',
    'QosProfile', 'TopicInfo', 'BagMessage', 'BagWriter', 'BagReader',
    'DURATION_INFINITE', 'METADATA_VERSION', 'dump_qos_profiles', 'parse_qos_profiles',
    'dump_yaml',
]

#: rosbag2 bag-metadata version written (Jazzy).
METADATA_VERSION = 9
#: RMW_DURATION_INFINITE as (sec, nsec): what Jazzy records for unset durations.
DURATION_INFINITE = (9223372036, 854775807)
#: MCAP chunk size rosbag2 uses by default (mcap C++ DefaultChunkSize).
DEFAULT_CHUNK_SIZE = 768 * 1024
LIBRARY = 'elirl_ros.bag 0.1 (rosbag2 jazzy layout)'


class BagError(ValueError):
    """A bag cannot be written or read (corrupt, truncated, wrong profile, misuse)."""


class BagExistsError(BagError, FileExistsError):
    """The writer refuses to overwrite an existing file."""


class BagNotFoundError(BagError, FileNotFoundError):
    """The bag file does not exist."""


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

    def __post_init__(self):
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


def _load_yaml(text: str, what: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BagError(f'{what} is not valid YAML: {exc}') from None


def parse_qos_profiles(text: str) -> Tuple[QosProfile, ...]:
    """Parse an ``offered_qos_profiles`` string (v9 names or pre-v9 integers)."""
    if not text or not text.strip():
        return ()
    items = _load_yaml(text, 'offered_qos_profiles')
    if items is None:
        return ()
    if not isinstance(items, list):
        raise BagError(f'offered_qos_profiles must be a YAML list; got {text[:80]!r}')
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


def _represent_dict(dumper: yaml.SafeDumper, value: dict) -> yaml.Node:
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

    Raises
    ------
    BagExistsError
        If ``path`` exists.

    """

    def __init__(self, path, *, compression: str = 'none',
                 chunk_size: int = DEFAULT_CHUNK_SIZE, ros_distro: str = 'jazzy',
                 custom_data: Optional[Dict[str, str]] = None):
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
        self.path = Path(path)
        try:
            self._file: Optional[IO[bytes]] = open(self.path, 'xb')
        except FileExistsError:
            raise BagExistsError(
                f'bag {str(self.path)!r} already exists; refusing to overwrite it') from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile='ros2', library=LIBRARY)
        self._compression = compression
        self._ros_distro = ros_distro
        self._custom_data = dict(custom_data or {})
        self._schema_ids: Dict[str, int] = {}
        self._topics: Dict[str, dict] = {}
        self._min_time: Optional[int] = None
        self._max_time: Optional[int] = None
        self._count = 0

    # -- context manager
    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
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
        self._topics[topic] = {'type': full, 'channel': channel_id, 'qos': qos_text,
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
        self._writer.add_message(
            channel_id=info['channel'], log_time=log_time_ns, data=bytes(data),
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            sequence=seq & 0xFFFFFFFF)
        info['count'] += 1
        self._count += 1
        self._min_time = log_time_ns if self._min_time is None else min(self._min_time,
                                                                        log_time_ns)
        self._max_time = log_time_ns if self._max_time is None else max(self._max_time,
                                                                        log_time_ns)

    def write_message(self, topic: str, message: Any, log_time_ns: int, **kwargs) -> bytes:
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
        finally:
            self._file.close()
            self._file = None


# --------------------------------------------------------------------------- reader

class BagReader:
    """
    Read a rosbag2 MCAP file. A context manager.

    Parameters
    ----------
    path : str or Path

    Raises
    ------
    BagNotFoundError
        If the file does not exist.
    BagError
        If it is not an MCAP file, not of profile ``ros2``, or truncated/corrupt.

    Attributes
    ----------
    topics : dict of str to TopicInfo
    metadata : dict or None
        The rosbag2 ``serialized_metadata`` parsed, if the file has one.
    message_count : int
    start_time_ns, end_time_ns : int
        First and last log time (0, 0 for an empty bag).
    library : str

    """

    def __init__(self, path):
        from mcap.reader import SeekingReader
        self.path = Path(path)
        if not self.path.exists():
            raise BagNotFoundError(f'bag {str(self.path)!r} does not exist')
        if self.path.is_dir():
            raise BagError(
                f'{str(self.path)!r} is a directory; pass the .mcap file inside it')
        self._file: Optional[IO[bytes]] = open(self.path, 'rb')
        try:
            self._reader = SeekingReader(self._file, validate_crcs=True)
            header = self._reader.get_header()
            summary = self._reader.get_summary()
        except Exception as exc:  # mcap raises many exception types on bad input
            self.close()
            raise BagError(
                f'bag {str(self.path)!r} is not a readable MCAP file (truncated or corrupt?): '
                f'{type(exc).__name__}: {exc}') from None
        if summary is None:
            self.close()
            raise BagError(
                f'bag {str(self.path)!r} has no MCAP summary: it is truncated (the writer '
                'did not close it) or corrupt')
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
        self._types: Dict[int, str] = {}
        self.topics: Dict[str, TopicInfo] = {}
        for cid, ch in sorted(summary.channels.items()):
            schema = summary.schemas.get(ch.schema_id)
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
            self.topics[ch.topic] = TopicInfo(
                name=ch.topic, type_name=schema.name, serialization_format=ch.message_encoding,
                qos=qos, type_hash=ch.metadata.get('topic_type_hash', ''),
                message_count=int(counts.get(cid, 0)),
                schema_text=schema.data.decode('utf-8', errors='replace'))
        self.metadata: Optional[dict] = None
        try:
            for rec in self._reader.iter_metadata():
                if rec.name == 'rosbag2' and 'serialized_metadata' in rec.metadata:
                    self.metadata = _load_yaml(rec.metadata['serialized_metadata'],
                                               'rosbag2 serialized_metadata')
        except BagError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise BagError(
                f'bag {str(self.path)!r}: cannot read metadata records: '
                f'{type(exc).__name__}: {exc}') from None

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc) -> None:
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
