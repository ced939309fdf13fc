"""Tests for elirl_ros.bag.mcap_io: rosbag2-compatible MCAP writer and reader."""

from pathlib import Path

import numpy as np
import pytest

from elirl_ros.bag import cdr, schemas
from elirl_ros.bag.mcap_io import (
    DURATION_INFINITE, BagError, BagExistsError, BagNotFoundError, BagReader, BagWriter,
    QosProfile, dump_qos_profiles, dump_yaml, parse_qos_profiles,
)

from test_bag_cdr import ELIRL_TYPES, sample_messages

TOPICS = {
    '/elirl/tasks': ('elirl_msgs/msg/TaskDescription', (QosProfile.latched(depth=100),)),
    '/elirl/demonstrations': ('elirl_msgs/msg/Demonstration', (QosProfile(depth=50),)),
    '/elirl/rewards': ('elirl_msgs/msg/TaskReward',
                       (QosProfile(durability='transient_local', depth=1),
                        QosProfile(reliability='best_effort', history='keep_all', depth=0))),
    '/elirl/knowledge_base': ('elirl_msgs/msg/KnowledgeBase', (QosProfile.latched(),)),
}


def write_sample_bag(path, n_rounds=3, **kwargs):
    """Write messages on every topic; return the list of what was written."""
    rng = np.random.default_rng(5)
    written = []
    with BagWriter(path, **kwargs) as w:
        for topic, (tname, qos) in TOPICS.items():
            w.add_topic(topic, tname, qos)
        t = 1_700_000_000_000_000_000
        for i in range(n_rounds):
            msgs = sample_messages(rng)
            for topic, (tname, _) in TOPICS.items():
                t += 1000 + i
                data = w.write_message(topic, msgs[tname], t, publish_time_ns=t - 7)
                written.append((topic, tname, data, t))
    return written


@pytest.mark.parametrize('compression', ['none', 'zstd', 'lz4'])
def test_round_trip_bytes(tmp_path, compression):
    path = tmp_path / 'run.mcap'
    written = write_sample_bag(path, compression=compression, chunk_size=512)
    with BagReader(path) as r:
        got = [(m.topic, m.type_name, m.data, m.log_time_ns) for m in r.messages()]
        assert got == written
        seqs = [m.sequence for m in r.messages(['/elirl/tasks'])]
        assert seqs == [1, 2, 3]
        assert all(m.publish_time_ns == m.log_time_ns - 7 for m in r.messages())
        assert r.message_count == len(written)
        assert r.start_time_ns == written[0][3] and r.end_time_ns == written[-1][3]
        for topic, (tname, qos) in TOPICS.items():
            info = r.topics[topic]
            assert info.type_name == tname
            assert info.qos == qos
            assert info.message_count == 3
            assert info.type_hash == schemas.type_hash(tname)
            assert info.schema_text == schemas.schema_text(tname)
            assert info.serialization_format == 'cdr'
        decoded = [msg.task_id for m, msg in r.read_messages(['/elirl/demonstrations'])]
        assert decoded == ['t', 't', 't']


def test_metadata_record(tmp_path):
    path = tmp_path / 'meta.mcap'
    written = write_sample_bag(path, custom_data={'experiment': 'unit test'})
    with BagReader(path) as r:
        meta = r.metadata
    assert meta['version'] == 9
    assert meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == 'jazzy'
    assert meta['message_count'] == len(written)
    assert meta['starting_time'] == {'nanoseconds_since_epoch': written[0][3]}
    assert meta['duration'] == {'nanoseconds': written[-1][3] - written[0][3]}
    assert meta['relative_file_paths'] == ['meta.mcap']
    assert meta['files'][0]['message_count'] == len(written)
    assert meta['custom_data'] == {'experiment': 'unit test'}
    assert meta['compression_format'] == '' and meta['compression_mode'] == ''
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert set(topics) == set(TOPICS)
    tm = topics['/elirl/tasks']['topic_metadata']
    assert tm['type'] == 'elirl_msgs/msg/TaskDescription'
    assert tm['serialization_format'] == 'cdr'
    assert tm['type_description_hash'] == schemas.type_hash(tm['type'])
    # rosbag2 v9: a sequence of profiles in the bag metadata (yaml-cpp refuses a
    # string there: 'bad conversion'); the channel metadata keeps the string
    assert isinstance(tm['offered_qos_profiles'], list)
    assert parse_qos_profiles(tm['offered_qos_profiles']) == TOPICS['/elirl/tasks'][1]
    assert topics['/elirl/tasks']['message_count'] == 3


def test_layout_with_mcap_reader(tmp_path):
    """The raw MCAP records, read with the mcap package (not our reader)."""
    from mcap.reader import make_reader
    path = tmp_path / 'raw.mcap'
    write_sample_bag(path, n_rounds=2)
    with open(path, 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == 'ros2'
        assert {s.name for s in summary.schemas.values()} == {t for t, _ in TOPICS.values()}
        for s in summary.schemas.values():
            assert s.encoding == 'ros2msg'
            assert s.data.decode() == schemas.schema_text(s.name)
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
        assert summary.statistics.message_count == 2 * len(TOPICS)
        assert summary.chunk_indexes, 'rosbag2 writes chunked files'
        metas = list(reader.iter_metadata())
        assert [m.name for m in metas] == ['rosbag2']
        assert set(metas[0].metadata) == {'serialized_metadata'}
    # A linear pass that validates every CRC (chunks, data section, summary).
    from mcap.reader import NonSeekingReader
    with open(path, 'rb') as f:
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert n == 2 * len(TOPICS)


def test_independent_reader_rosbags(tmp_path):
    """Read with rosbags: the file, its QoS metadata, decoding with the file's schema."""
    pytest.importorskip('rosbags')
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    path = tmp_path / 'indep.mcap'
    written = write_sample_bag(path)
    with Reader(path) as r:
        conns = {c.topic: c for c in r.connections}
        assert set(conns) == set(TOPICS)
        assert r.message_count == len(written)
        for topic, (tname, qos) in TOPICS.items():
            c = conns[topic]
            assert c.msgtype == tname and c.msgcount == 3
            assert c.ext.serialization_format == 'cdr'
            theirs = c.ext.offered_qos_profiles
            assert len(theirs) == len(qos)
            for p, q in zip(theirs, qos):
                assert p.history.name.lower() == q.history
                assert p.depth == q.depth
                assert p.reliability.name.lower() == q.reliability
                assert p.durability.name.lower() == q.durability
                assert (p.deadline.sec, p.deadline.nsec) == q.deadline
                assert p.liveliness.name.lower() == q.liveliness
    # elirl_msgs is not in rosbags' store: AnyReader must use the schema text in the file.
    store = get_typestore(Stores.ROS2_JAZZY)
    assert 'elirl_msgs/msg/Demonstration' not in store.types
    with AnyReader([path], default_typestore=store) as ar:
        got = []
        for conn, t, raw in ar.messages():
            msg = ar.deserialize(raw, conn.msgtype)
            got.append((conn.topic, t, msg))
    assert [(tp, t) for tp, t, _ in got] == [(w[0], w[3]) for w in written]
    for (_, _, msg), w in zip(got, written):
        ours = cdr.deserialize(w[2], w[1])
        assert msg.header.stamp.sec == ours.header.stamp.sec
        if w[1] == 'elirl_msgs/msg/TaskDescription':
            np.testing.assert_array_equal(msg.features, ours.features)
            assert msg.task_id == ours.task_id == 'task-α'
        if w[1] == 'elirl_msgs/msg/KnowledgeBase':
            assert list(msg.task_ids) == ['a', 'bb', '']
            assert [p.group_id for p in msg.projections] == ['g1', 'g2']


def test_refuses_overwrite(tmp_path):
    path = tmp_path / 'exists.mcap'
    path.write_bytes(b'precious')
    with pytest.raises(BagExistsError, match='already exists; refusing to overwrite'):
        BagWriter(path)
    assert path.read_bytes() == b'precious'
    with pytest.raises(FileExistsError):
        BagWriter(path)


def test_missing_and_corrupt(tmp_path):
    with pytest.raises(BagNotFoundError, match='does not exist'):
        BagReader(tmp_path / 'nope.mcap')
    with pytest.raises(BagError, match='is a directory'):
        BagReader(tmp_path)
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(b'this is not an mcap file at all' * 10)
    with pytest.raises(BagError, match='not a readable MCAP file'):
        BagReader(garbage)
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    with pytest.raises(BagError, match='not a readable MCAP file'):
        BagReader(empty)
    good = tmp_path / 'good.mcap'
    write_sample_bag(good)
    data = good.read_bytes()
    truncated = tmp_path / 'truncated.mcap'
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match='truncated'):
        BagReader(truncated)


def test_corrupt_chunk_detected(tmp_path):
    good = tmp_path / 'good.mcap'
    written = write_sample_bag(good)
    data = bytearray(good.read_bytes())
    # Flip a byte inside the first message payload (inside a chunk): CRC check fails.
    at = bytes(data).find(written[0][2][8:24])
    assert at > 0
    data[at] ^= 0xFF
    bad = tmp_path / 'flipped.mcap'
    bad.write_bytes(bytes(data))
    with BagReader(bad) as r:
        with pytest.raises(BagError, match='corrupt while reading messages'):
            list(r.messages())


def test_wrong_profile(tmp_path):
    from mcap.writer import Writer
    path = tmp_path / 'other.mcap'
    with open(path, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros1', library='x')
        w.finish()
    with pytest.raises(BagError, match="profile 'ros1'; expected 'ros2'"):
        BagReader(path)


def test_exception_inside_block_keeps_data(tmp_path):
    path = tmp_path / 'partial.mcap'
    with pytest.raises(RuntimeError):
        with BagWriter(path) as w:
            w.add_topic('/g', 'elirl_msgs/msg/GroupProjection')
            w.write_message('/g', {'group_id': 'g', 'rows': 0, 'cols': 0, 'data': []}, 5)
            raise RuntimeError('recorder interrupted')
    with BagReader(path) as r:
        assert [m.log_time_ns for m in r.messages()] == [5]


def test_empty_bag(tmp_path):
    path = tmp_path / 'empty_ok.mcap'
    with BagWriter(path) as w:
        w.add_topic('/elirl/tasks', 'elirl_msgs/msg/TaskDescription')
    with BagReader(path) as r:
        assert r.message_count == 0 and list(r.messages()) == []
        assert r.topics['/elirl/tasks'].message_count == 0
        assert r.metadata['message_count'] == 0


def test_writer_errors(tmp_path):
    w = BagWriter(tmp_path / 'err.mcap')
    with pytest.raises(BagError, match="absolute name starting with '/'"):
        w.add_topic('relative', 'elirl_msgs/msg/TaskReward')
    with pytest.raises(BagError, match="type name must look like"):
        w.add_topic('/x', 'TaskReward')
    with pytest.raises(BagError, match='no message definition'):
        w.add_topic('/x', 'nope_msgs/msg/Nope')
    w.add_topic('/r', 'elirl_msgs/msg/TaskReward')
    w.add_topic('/r', 'elirl_msgs/TaskReward')  # same type again: no-op
    with pytest.raises(BagError, match='already recorded as elirl_msgs/msg/TaskReward'):
        w.add_topic('/r', 'elirl_msgs/msg/Demonstration')
    with pytest.raises(BagError, match=r"topic '/other' was not added"):
        w.write('/other', b'\x00\x01\x00\x00', 1)
    with pytest.raises(BagError, match=r'log_time_ns must be an integer in \[0, 2\*\*64\)'):
        w.write('/r', b'\x00\x01\x00\x00', -1)
    with pytest.raises(BagError, match='data must be bytes'):
        w.write('/r', 'text', 1)
    with pytest.raises(BagError, match='qos must be a sequence of QosProfile'):
        w.add_topic('/q', 'elirl_msgs/msg/TaskReward', qos=[{'depth': 1}])
    w.close()
    w.close()
    with pytest.raises(BagError, match='is closed'):
        w.write('/r', b'\x00\x01\x00\x00', 1)
    with pytest.raises(BagError, match="compression must be 'none', 'zstd' or 'lz4'"):
        BagWriter(tmp_path / 'c.mcap', compression='gzip')
    with pytest.raises(BagError, match='topics .* are not in the bag'):
        with BagReader(tmp_path / 'err.mcap') as r:
            list(r.messages(['/missing']))


def test_qos_yaml_format():
    # Byte-exact with what rosbag2 Jazzy (yaml-cpp) writes for a default rclpy publisher.
    expected = (
        '- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n'
        '  deadline:\n    sec: 9223372036\n    nsec: 854775807\n'
        '  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n'
        '  liveliness: automatic\n'
        '  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n'
        '  avoid_ros_namespace_conventions: false')
    assert dump_qos_profiles([QosProfile()]) == expected
    assert dump_qos_profiles([]) == '[]'
    two = [QosProfile(), QosProfile.latched()]
    assert parse_qos_profiles(dump_qos_profiles(two)) == tuple(two)


def test_metadata_yaml_layout():
    """rosbag2's (yaml-cpp) block layout from PyYAML, and it reads back as written."""
    long = 'x' * 200 + ' y' * 60
    meta = {'version': 9, 'name': 'objectworld_sample.mcap', 'empty': '', 'word': 'yes',
            'spaced': 'unit test', 'none': None, 'map': {}, 'list': [], 'flag': False,
            'qos': '- history: keep_last\n  depth: 10', 'long': long, 'uni': 'é',
            'topics': [{'topic_metadata': {'name': '/t', 'hash': 'RIHS01_ab'},
                        'message_count': 3}]}
    text = dump_yaml(meta)
    assert text == (
        'version: 9\nname: objectworld_sample.mcap\nempty: ""\nword: "yes"\n'
        'spaced: "unit test"\nnone: ~\nmap: ~\nlist: []\nflag: false\n'
        'qos: "- history: keep_last\\n  depth: 10"\n'
        f'long: "{long}"\nuni: "é"\n'
        'topics:\n  - topic_metadata:\n      name: /t\n      hash: RIHS01_ab\n'
        '    message_count: 3')
    import yaml
    assert yaml.safe_load(text) == {**meta, 'map': None}


def test_qos_parse_v8_integers_and_errors():
    v8 = ('- history: 1\n  depth: 5\n  reliability: 2\n  durability: 1\n'
          '  deadline: {sec: 0, nsec: 0}\n  lifespan: {sec: 0, nsec: 0}\n  liveliness: 1\n'
          '  liveliness_lease_duration: {sec: 0, nsec: 0}\n'
          '  avoid_ros_namespace_conventions: false\n')
    (p,) = parse_qos_profiles(v8)
    assert (p.history, p.depth, p.reliability, p.durability, p.liveliness) == \
        ('keep_last', 5, 'best_effort', 'transient_local', 'automatic')
    assert p.deadline == (0, 0)
    assert p.rmw_values()['reliability'] == 2
    assert parse_qos_profiles('') == ()
    with pytest.raises(BagError, match="QoS reliability must be one of"):
        QosProfile(reliability='sometimes')
    with pytest.raises(BagError, match='QoS history enum value must be one of'):
        QosProfile(history=9)
    with pytest.raises(BagError, match='QoS depth must be an integer >= 0'):
        QosProfile(depth=-1)
    with pytest.raises(BagError, match=r'QoS deadline must be \(sec, nsec\)'):
        QosProfile(deadline='soon')
    with pytest.raises(BagError, match='must be a YAML list'):
        parse_qos_profiles('history: keep_last')
    with pytest.raises(BagError, match='not valid YAML'):
        parse_qos_profiles('- [unclosed')
    assert QosProfile().deadline == DURATION_INFINITE


def test_all_message_types_recordable(tmp_path):
    path = tmp_path / 'all.mcap'
    msgs = sample_messages(np.random.default_rng(9))
    with BagWriter(path) as w:
        for i, t in enumerate(ELIRL_TYPES):
            w.add_topic(f'/t{i}', t)
            w.write_message(f'/t{i}', msgs[t], 10 + i)
    with BagReader(path) as r:
        assert [m.type_name for m in r.messages()] == ELIRL_TYPES
        assert Path(path).stat().st_size > 0


def test_qos_from_rclpy():
    qos = pytest.importorskip('rclpy.qos')
    duration = pytest.importorskip('rclpy.duration')
    p = qos.QoSProfile(depth=3, durability=qos.DurabilityPolicy.TRANSIENT_LOCAL,
                       reliability=qos.ReliabilityPolicy.BEST_EFFORT,
                       deadline=duration.Duration(seconds=2, nanoseconds=5))
    q = QosProfile.from_rclpy(p)
    assert (q.history, q.depth, q.reliability, q.durability) == \
        ('keep_last', 3, 'best_effort', 'transient_local')
    assert q.deadline == (2, 5)
    v = q.rmw_values()
    back = qos.QoSProfile(history=v['history'], depth=v['depth'],
                          reliability=v['reliability'], durability=v['durability'])
    assert back.reliability == p.reliability and back.durability == p.durability
