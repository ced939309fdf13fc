"""
Crash-safe bags: the writer's flush policy, reading a bag that was not closed, ``recover``.

Modules: elirl_ros.bag.mcap_io (BagWriter flush policy, BagReader(recover=True),
recover_bag), elirl_ros.bag.__main__ (info / learn / recover on a cut bag) and
elirl_ros.node.record (SIGKILL of a real recorder process mid-stream).

The bag tests are ROS-free; the recorder tests start the installed ``record``
executable and a publisher process and skip without rclpy.
"""

import io
import os
import shutil
import signal
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from elirl_ros.bag.mcap_io import (
    BagError, BagExistsError, BagReader, BagWriter, Recovery, recover_bag,
)

GP = 'elirl_msgs/msg/GroupProjection'


def _gp(i):
    return {'group_id': f'g{i}', 'rows': i, 'cols': 1, 'data': [float(i)]}


def write_small_bag(path, n=10, flush_every=3, **kwargs):
    """Return what was written: (topic, data, log_time, publish_time, sequence) per message."""
    written = []
    with BagWriter(path, flush_every=flush_every, **kwargs) as w:
        w.add_topic('/g', GP)
        w.add_topic('/unused', 'elirl_msgs/msg/TaskReward')   # never gets a message
        for i in range(n):
            data = w.write_message('/g', _gp(i), 1000 + i, publish_time_ns=900 + i)
            written.append(('/g', data, 1000 + i, 900 + i, i + 1))
    return written


def _rows(reader):
    return [(m.topic, m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
            for m in reader.messages()]


# ---------------------------------------------------------------- writer

def test_flush_every_closes_chunks(tmp_path):
    from mcap.reader import make_reader
    path = tmp_path / 'f.mcap'
    write_small_bag(path, n=10, flush_every=3)
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.chunk_count == 4          # 3 + 3 + 3 + 1
    path2 = tmp_path / 'g.mcap'
    write_small_bag(path2, n=10, flush_every=None)
    with open(path2, 'rb') as f:
        assert make_reader(f).get_summary().statistics.chunk_count == 1


def test_flush_interval_and_maybe_flush(tmp_path, monkeypatch):
    from elirl_ros.bag import mcap_io
    clock = {'t': 100.0}
    monkeypatch.setattr(mcap_io.time, 'monotonic', lambda: clock['t'])
    path = tmp_path / 'i.mcap'
    w = BagWriter(path, flush_interval_s=2.0)
    w.add_topic('/g', GP)
    w.write_message('/g', _gp(0), 1)
    assert w.unflushed == 1 and not w.maybe_flush()    # 0 s since the last flush
    clock['t'] += 1.5
    w.write_message('/g', _gp(1), 2)
    assert w.unflushed == 2
    clock['t'] += 0.6                                   # 2.1 s: due
    assert w.maybe_flush() and w.unflushed == 0
    assert not w.maybe_flush()                          # nothing pending
    size = path.stat().st_size
    with BagReader(path, recover=True) as r:            # readable while still open
        assert r.recovery is not None and r.message_count == 2
    clock['t'] += 5.0
    w.write_message('/g', _gp(2), 3)                    # due at once: flushed by write()
    assert w.unflushed == 0 and path.stat().st_size > size
    w.close()
    with BagReader(path) as r:
        assert r.recovery is None and [m.log_time_ns for m in r.messages()] == [1, 2, 3]


def test_flush_policy_errors(tmp_path):
    with pytest.raises(BagError, match='flush_every must be an integer >= 1 or None; got 0'):
        BagWriter(tmp_path / 'a.mcap', flush_every=0)
    with pytest.raises(BagError, match='flush_interval_s must be a number > 0 or None'):
        BagWriter(tmp_path / 'b.mcap', flush_interval_s=-1.0)
    w = BagWriter(tmp_path / 'c.mcap')
    with pytest.raises(BagError, match=r'flush_every must be .*; got True'):
        w.set_flush_policy(True)
    w.close()
    with pytest.raises(BagError, match='is closed'):
        w.flush()
    assert not w.maybe_flush()


# ---------------------------------------------------------------- truncation

def test_truncated_at_every_byte_offset(tmp_path):
    """
    Cut a small bag at every byte: the documented error, or a prefix of what was written.

    Before the MCAP header is complete: ``BagError`` ("not a readable MCAP file").
    From there on ``BagReader(recover=True)`` reads every complete chunk (a prefix of
    the messages, never shorter as the cut moves on); without ``recover`` it is a
    ``BagError`` that names the ``recover`` command.
    """
    from mcap.reader import make_reader
    full = tmp_path / 'full.mcap'
    written = write_small_bag(full, n=10, flush_every=3)
    data = full.read_bytes()
    with open(full, 'rb') as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    in_chunk = [3, 3, 3, 1]
    header_end = chunks[0].chunk_start_offset
    cut = tmp_path / 'cut.mcap'
    shutil.copy(full, cut)
    previous = None
    errors = set()
    for size in range(len(data), -1, -1):     # shrink the same file: no re-creation
        os.truncate(cut, size)
        if size < len(data):
            with pytest.raises(BagError, match='recover'):
                BagReader(cut)
        try:
            reader = BagReader(cut, recover=True)
        except BagError as exc:
            assert size < header_end, (size, exc)
            assert 'is not a readable MCAP file' in str(exc)
            errors.add(size)
            continue
        with reader:
            rows = _rows(reader)
            rec = reader.recovery
            assert (rec is None) == (size == len(data))
            if rec is not None:
                assert isinstance(rec, Recovery) and rec.messages == len(rows)
                assert rec.file_size == size and rec.readable_bytes <= size
                assert f'recovered {len(rows)} messages' in rec.describe()
            assert reader.message_count == len(rows)
            # Topics are known from the chunks read: none before the first is complete.
            assert set(reader.topics) == ({'/g', '/unused'} if size >= ends[0] else set())
            if reader.topics:
                assert reader.topics['/g'].message_count == len(rows)
        assert rows == written[:len(rows)], size                      # a prefix
        if previous is not None:
            assert len(rows) <= previous, size                        # monotone in the cut
        previous = len(rows)
        expected = sum(n for end, n in zip(ends, in_chunk) if end <= size)
        assert len(rows) == expected, (size, len(rows), expected)     # every complete chunk
    assert errors == set(range(header_end))    # exactly the cuts inside magic + header


def test_recover_writes_a_closed_copy(tmp_path):
    full = tmp_path / 'full.mcap'
    written = write_small_bag(full, n=10, flush_every=3, custom_data={'who': 'test'})
    data = full.read_bytes()
    with BagReader(full) as r:
        topics = r.topics
    for k, size in enumerate([len(data) * 3 // 4, len(data) // 2, len(data) - 20]):
        cut = tmp_path / f'cut{k}.mcap'
        cut.write_bytes(data[:size])
        out = tmp_path / f'out{k}.mcap'
        recovery, n = recover_bag(cut, out)
        assert recovery is not None and recovery.messages == n and n > 0
        with BagReader(out) as r:       # closed: no recover needed
            assert r.recovery is None
            assert _rows(r) == written[:n]
            assert set(r.topics) == {'/g', '/unused'}      # both are in the first chunk
            for name, t in r.topics.items():
                orig = topics[name]
                assert (t.type_name, t.schema_text, t.type_hash, t.qos) == \
                    (orig.type_name, orig.schema_text, orig.type_hash, orig.qos)
            assert r.metadata['message_count'] == n
        with pytest.raises(BagExistsError, match='already exists; refusing to overwrite'):
            recover_bag(cut, out)
    with pytest.raises(BagExistsError, match='is the bag to recover'):
        recover_bag(full, full)
    recovery, n = recover_bag(full, tmp_path / 'copy.mcap')   # a closed bag: a plain copy
    assert recovery is None and n == len(written)
    with BagReader(tmp_path / 'copy.mcap') as r:
        assert _rows(r) == written and r.metadata['custom_data'] == {'who': 'test'}


def test_recovered_copy_reads_with_rosbags(tmp_path):
    pytest.importorskip('rosbags')
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    full = tmp_path / 'full.mcap'
    write_small_bag(full, n=10, flush_every=3)
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(full.read_bytes()[:full.stat().st_size // 2])
    out = tmp_path / 'out.mcap'
    _, n = recover_bag(cut, out)
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        got = [ar.deserialize(raw, c.msgtype).group_id for c, _, raw in ar.messages()]
    assert got == [f'g{i}' for i in range(n)]


def test_garbage_and_foreign_files_with_recover(tmp_path):
    g = tmp_path / 'garbage.mcap'
    g.write_bytes(b'definitely not mcap' * 20)
    with pytest.raises(BagError, match='does not start with the MCAP magic'):
        BagReader(g, recover=True)
    from mcap.writer import Writer
    other = tmp_path / 'ros1.mcap'
    with open(other, 'wb') as f:
        w = Writer(f)
        w.start(profile='ros1', library='x')
        w.flush()     # not finished: no summary
    with pytest.raises(BagError, match="profile 'ros1'; expected 'ros2'"):
        BagReader(other, recover=True)


def test_cli_info_learn_recover_on_a_cut_bag(tmp_path):
    from elirl_ros.bag.__main__ import main
    from elirl_ros.bag.generate import make_tasks, write_tasks_bag
    tasks = make_tasks('objectworld_small', 2, n_demos=2, size=5, demo_len=8, seed=0)
    closed = tmp_path / 'closed.mcap'
    write_tasks_bag(closed, tasks)
    # Re-write it chunk per message, as a recorder with flush_every_messages=1 would.
    src = tmp_path / 'rec.mcap'
    with BagReader(closed) as r, BagWriter(src, flush_every=1) as w:
        for name, t in r.topics.items():
            w.add_topic(name, t.type_name, t.qos)
        msgs = list(r.messages())
        for m in msgs:
            w.write(m.topic, m.data, m.log_time_ns)
    data = src.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    with BagReader(cut, recover=True) as r:
        n = r.recovery.messages
    assert 0 < n < len(msgs)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        assert main(['info', str(cut)]) == 0
    with BagReader(cut, recover=True) as r:   # every bag command says the same of it
        warning = r.recovery.warning(str(cut))
    assert warning.startswith(f'warning: {cut}: the bag was not closed')
    assert f'recovered {n} messages' in warning and 'python -m elirl_ros.bag recover' in warning
    assert warning in err.getvalue()
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        assert main(['learn', str(cut)]) == 0
    assert warning in err.getvalue()
    fixed = tmp_path / 'fixed.mcap'
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(['recover', str(cut), str(fixed)]) == 0
    assert f'wrote {fixed}: {n} messages, closed and indexed' in out.getvalue()
    with BagReader(fixed) as r:
        assert r.recovery is None
        assert [m.data for m in r.messages()] == [m.data for m in msgs[:n]]
    err = io.StringIO()
    with redirect_stderr(err):
        assert main(['recover', str(cut), str(fixed)]) == 1      # never overwritten
    assert 'already exists; refusing to overwrite' in err.getvalue()
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        assert main(['info', str(fixed)]) == 0
    assert 'warning' not in err.getvalue()


def test_cli_info_and_learn_fail_when_nothing_is_recovered(tmp_path):
    """A bag cut before its first complete chunk: info and learn say so and exit 1."""
    from elirl_ros.bag.__main__ import main
    from elirl_ros.bag.generate import make_tasks, write_tasks_bag
    closed = tmp_path / 'closed.mcap'
    write_tasks_bag(closed, make_tasks('objectworld_small', 1, n_demos=1, size=5, demo_len=8,
                                       seed=0))
    data = closed.read_bytes()
    cut = tmp_path / 'cut.mcap'
    for size in range(16, len(data)):      # the shortest file a recovery can open
        cut.write_bytes(data[:size])
        try:
            with BagReader(cut, recover=True) as r:
                assert r.recovery is not None and r.recovery.messages == 0
            break
        except BagError:
            continue
    for command, says in (('info', 'no message could be recovered'),
                          ('learn', 'nothing was learned')):
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            assert main([command, str(cut)]) == 1, command
        assert 'recovered 0 messages' in err.getvalue() and says in err.getvalue()


# ---------------------------------------------------------------- a real recorder, SIGKILL

_PUBLISH = r'''
import sys
import rclpy
from rclpy.serialization import serialize_message
from elirl_msgs.msg import Demonstration
from ros_helpers import emit, reliable_qos, sample_demonstration, wait_for_subscribers
n = int(sys.argv[1])
rclpy.init()
node = rclpy.create_node('crash_publisher')
pub = node.create_publisher(Demonstration, 'demonstrations', reliable_qos(depth=100))
assert wait_for_subscribers(pub, 1, timeout=60), 'no subscriber'
sent = []
for i in range(n):
    msg = sample_demonstration(i)
    pub.publish(msg)
    sent.append(serialize_message(msg).hex())
pub.wait_for_all_acked()
emit('sent', data=sent)
input()   # keep the publisher alive until the test is done
'''


def _canonical(data):
    """
    Re-encode a Demonstration's CDR bytes with zeroed alignment padding.

    rmw_fastrtps does not zero the CDR alignment bytes (nor the final padding to 4
    bytes) of what it puts on the wire, so raw wire bytes differ from rclpy's
    ``serialize_message`` in those bytes now and then; the messages are equal.
    """
    from elirl_ros.bag.cdr import deserialize, serialize
    t = 'elirl_msgs/msg/Demonstration'
    return serialize(deserialize(data, t), t)


def _ros():
    import ros_helpers
    ros_helpers.require_ros()
    return ros_helpers


def _count(rec, event, key=None):
    evs = [e for e in list(rec.events) if e.get('event') == event]
    return max((e[key] for e in evs), default=0) if key else len(evs)


@pytest.mark.parametrize('every, interval, n, expect', [
    (5, 0.0, 23, 20),      # by count: 3 messages in the open chunk are lost (bound: < 5)
    (0, 0.3, 23, 23),      # by time: the timer closed the chunk before the kill
])
def test_sigkill_recorder_mid_stream(tmp_path, every, interval, n, expect):
    """Kill a real recorder with SIGKILL: what was flushed is recovered, as a prefix."""
    h = _ros()
    out = tmp_path / 'killed.mcap'
    rec = h.spawn_executable('record', str(out), '--json', '--ros-args',
                             '-p', f'flush_every_messages:={every}',
                             '-p', f'flush_interval_s:={interval}', name='record')
    with rec, h.spawn_python(_PUBLISH, n, name='publisher') as pub:
        rec.wait_event('ready', timeout=60)
        sent = [_canonical(bytes.fromhex(x)) for x in pub.wait_event('sent', timeout=60)['data']]
        h.wait_until(lambda: _count(rec, 'message') >= n and
                     _count(rec, 'flushed', 'messages') >= expect, timeout=60)
        rec.proc.send_signal(signal.SIGKILL)
        assert rec.proc.wait(timeout=30) == -signal.SIGKILL
    with pytest.raises(BagError, match='truncated'):
        BagReader(out)
    with BagReader(out, recover=True) as r:
        assert r.recovery is not None
        got = [_canonical(m.data) for m in r.messages()]
    assert got == sent[:len(got)]                     # a prefix of what was published
    assert len(got) == expect, (len(got), expect)     # exactly what the recorder flushed
    fixed = tmp_path / 'fixed.mcap'
    assert recover_bag(out, fixed)[1] == expect
    with BagReader(fixed) as r:
        assert [_canonical(m.data) for m in r.messages()] == sent[:expect]
        assert r.topics['/demonstrations'].type_name == 'elirl_msgs/msg/Demonstration'


def test_recorder_rejects_bad_flush_parameters(tmp_path):
    h = _ros()
    out = tmp_path / 'x.mcap'
    with h.spawn_executable('record', str(out), '--ros-args', '-p',
                            'flush_every_messages:=-1', name='record') as rec:
        assert rec.finish(timeout=60) == 2
    assert 'parameter flush_every_messages must be an integer >= 0 (default 100); got -1' \
        in rec.stderr
    assert not Path(out).exists()       # the empty bag it had created is removed


# ---------------------------------------------------------------- a full disk

_FILL = r'''
import json, resource, signal, sys
from elirl_ros.bag.mcap_io import BagWriteError, BagWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # EFBIG instead of being killed
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
w = BagWriter(sys.argv[1], flush_every=2)
w.add_topic('/g', 'elirl_msgs/msg/GroupProjection')
n = 0
try:
    for i in range(1000):
        w.write_message('/g', {'group_id': 'g' * 50, 'rows': i, 'cols': 1,
                               'data': [float(i)] * 8}, 1000 + i)
        n += 1
    w.close()
except BagWriteError as exc:
    print(json.dumps({'written': n, 'error': str(exc), 'closed': w.closed}))
'''


def test_full_disk_loses_only_the_open_chunk(tmp_path):
    """A file-size limit (EFBIG, as a full disk gives ENOSPC): a BagWriteError, a prefix kept."""
    import json
    import subprocess
    import sys
    out = tmp_path / 'full.mcap'
    proc = subprocess.run([sys.executable, '-c', _FILL, str(out), '6000'],
                          capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report['closed'] and 'could not be written' in report['error']
    safe = int(report['error'].split('the ')[1].split(' messages flushed')[0])
    assert 0 < safe <= report['written'] and report['written'] - safe < 2   # bound: flush_every
    assert out.stat().st_size <= 6000
    with BagReader(out, recover=True) as r:
        rows = [m.log_time_ns for m in r.messages()]
    assert rows == [1000 + i for i in range(safe)]


def test_recorder_on_a_full_disk(tmp_path):
    """The real recorder under a file-size limit stops at once (exit 1), keeps what it flushed."""
    h = _ros()
    out = tmp_path / 'full.mcap'
    cmd = (f"trap '' XFSZ; ulimit -f 12; exec {h.executable('record')} {out} --json "
           '--ros-args -p flush_every_messages:=4 -p flush_interval_s:=0.0')
    rec = h.RosProcess(['bash', '-c', cmd], name='record')
    with rec, h.spawn_python(_PUBLISH, 80, name='publisher') as pub:   # < its depth 100
        rec.wait_event('ready', timeout=60)
        sent = [_canonical(bytes.fromhex(x)) for x in pub.wait_event('sent', timeout=60)['data']]
        done = rec.wait_event('done', timeout=60)
        assert rec.finish(timeout=30) == 1
    assert done['reason'] == 'write error' and 0 < done['flushed'] < len(sent)
    assert 'could not be written' in rec.stderr and 'recover' in rec.stderr
    with BagReader(out, recover=True) as r:
        got = [m.data for m in r.messages()]
    assert got == sent[:done['flushed']]


@pytest.mark.parametrize('compression', ['zstd', 'lz4'])
def test_recover_compressed_chunks(tmp_path, compression):
    full = tmp_path / 'full.mcap'
    written = write_small_bag(full, n=10, flush_every=3, compression=compression)
    data = full.read_bytes()
    seen = set()
    cut = tmp_path / 'cut.mcap'
    shutil.copy(full, cut)
    for size in range(len(data) - 1, 100, -7):      # every 7th byte, the header kept
        os.truncate(cut, size)
        with BagReader(cut, recover=True) as r:
            rows = _rows(r)
        assert rows == written[:len(rows)]                  # a prefix
        assert len(rows) % 3 == 0 or len(rows) == 10        # whole chunks of 3
        seen.add(len(rows))
    assert {0, 3, 6, 9, 10} <= seen
