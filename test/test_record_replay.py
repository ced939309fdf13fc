"""
Tests for the bag generator, the sample bags and the record / replay executables.

Modules: elirl_ros.bag.generate, elirl_ros.node.record, elirl_ros.node.replay.

The generator and sample-bag tests are ROS-free. The record/replay tests start
real processes (the installed ``record``, ``replay`` and ``learner``
executables) that talk over DDS on loopback; they skip without rclpy.
"""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import committed

from elirl_ros.bag import cdr, schemas
from elirl_ros.bag.generate import (
    DEMO_QOS, DEMO_TYPE, REWARD_TYPE, TASK_QOS, TASK_TYPE, TRUTH_QOS, main as generate_main,
    make_tasks, read_true_rewards, topic_names, write_tasks_bag,
)
from elirl_ros.bag.mcap_io import BagExistsError, BagReader, BagWriter, QosProfile
from elirl_ros.convert import task_spec_from_mdp, task_spec_from_msg

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / 'bags'


def tiny_tasks(n_tasks=3, n_demos=3, seed=0):
    """Small Objectworld 5x5 tasks: fits take milliseconds."""
    return make_tasks('objectworld_small', n_tasks, n_demos=n_demos, size=5, demo_len=8,
                      seed=seed)


def wire(data):
    """
    Pad ``data`` as rmw_fastrtps puts it on the wire: zeros to a multiple of 4 bytes.

    ``rclpy.serialization.serialize_message`` returns the unpadded CDR stream; the
    DDS payload (what a raw subscription receives and rosbag2 records) carries up
    to 3 trailing zero bytes of alignment padding.
    """
    return data + b'\x00' * (-len(data) % 4)


def same_cdr(got, expected, type_name):
    """
    Whether two lists of CDR payloads hold the same messages, byte length for length.

    rmw_fastrtps does not zero the CDR alignment bytes of a payload (between a
    4-byte count and a float64 array, and the trailing pad), so a recorded payload
    can differ from rclpy's ``serialize_message`` + :func:`wire` in bytes that carry
    no field. Each payload must have the expected length and re-encode (decoded,
    then serialised with zeroed padding) to the expected payload's re-encoding.
    """
    def canon(data):
        return cdr.serialize(cdr.deserialize(data, type_name), type_name)
    return ([len(d) for d in got] == [len(d) for d in expected]
            and [canon(d) for d in got] == [canon(d) for d in expected])


def bag_messages(path, topics=None):
    with BagReader(path) as r:
        return [(m.topic, m.type_name, m.data) for m in r.messages(topics)]


# =========================================================================== generator

def test_generate_contents(tmp_path):
    tasks = tiny_tasks()
    path = tmp_path / 'g.mcap'
    counts = write_tasks_bag(path, tasks, start_ns=5_000, step_ns=7)
    assert counts == {'/tasks': 3, '/demonstrations': 9, '/true_rewards': 3}
    with BagReader(path) as r:
        assert {t: i.type_name for t, i in r.topics.items()} == {
            '/tasks': TASK_TYPE, '/demonstrations': DEMO_TYPE, '/true_rewards': REWARD_TYPE}
        assert r.topics['/tasks'].qos == (TASK_QOS,)
        assert r.topics['/demonstrations'].qos == (DEMO_QOS,)
        assert r.topics['/true_rewards'].qos == (TRUTH_QOS,)
        assert TASK_QOS.durability == 'transient_local' and DEMO_QOS.durability == 'volatile'
        for t, info in r.topics.items():
            assert info.schema_text == schemas.schema_text(info.type_name)
            assert info.type_hash == schemas.type_hash(info.type_name)
        msgs = list(r.read_messages())
    # Order: each task's description, then its demonstrations; truth at the end.
    kinds = [(m.topic, msg.task_id) for m, msg in msgs]
    expect = []
    for t in tasks:
        expect += [('/tasks', t.task_id)] + [('/demonstrations', t.task_id)] * 3
    expect += [('/true_rewards', t.task_id) for t in tasks]
    assert kinds == expect
    assert [m.log_time_ns for m, _ in msgs] == [5_000 + 7 * i for i in range(len(msgs))]
    by_id = {t.task_id: t for t in tasks}
    demo_i = {t.task_id: 0 for t in tasks}
    for m, msg in msgs:
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == m.log_time_ns
        task = by_id[msg.task_id]
        if m.topic == '/tasks':
            assert task_spec_from_msg(msg) == task_spec_from_mdp(task.task_id, task.mdp)
        elif m.topic == '/demonstrations':
            states, actions = task.demos[demo_i[msg.task_id]]
            demo_i[msg.task_id] += 1
            np.testing.assert_array_equal(msg.states, states)
            np.testing.assert_array_equal(msg.actions, actions)
            assert msg.kind == 0
    truth = read_true_rewards(path)
    assert list(truth) == [t.task_id for t in tasks]
    for t in tasks:
        np.testing.assert_array_equal(truth[t.task_id], t.theta_true)
        # the features reproduce the true reward
        np.testing.assert_allclose(t.mdp.features @ truth[t.task_id], t.reward)


def test_generate_interleave_and_namespace(tmp_path):
    tasks = tiny_tasks(n_tasks=2, n_demos=2)
    path = tmp_path / 'i.mcap'
    write_tasks_bag(path, tasks, namespace='/robot1', interleave=True, true_rewards=False)
    with BagReader(path) as r:
        assert set(r.topics) == {'/robot1/tasks', '/robot1/demonstrations'}
        got = [(m.topic, msg.task_id) for m, msg in r.read_messages()]
    a, b = tasks[0].task_id, tasks[1].task_id
    d = '/robot1/demonstrations'
    assert got == [('/robot1/tasks', a), ('/robot1/tasks', b), (d, a), (d, b), (d, a), (d, b)]


def test_generate_deterministic_bytes(tmp_path):
    args = ['--domain', 'objectworld_small', '--tasks', '2', '--demos', '2', '--size', '5',
            '--seed', '3']
    for d in 'abc':
        (tmp_path / d).mkdir()
    # (the file name is part of the rosbag2 metadata: same name, other directories)
    assert generate_main(args + [str(tmp_path / 'a' / 'g.mcap')]) == 0
    assert generate_main(args + [str(tmp_path / 'b' / 'g.mcap')]) == 0
    assert (tmp_path / 'a' / 'g.mcap').read_bytes() == (tmp_path / 'b' / 'g.mcap').read_bytes()
    assert generate_main(args[:-1] + ['4', str(tmp_path / 'c' / 'g.mcap')]) == 0
    assert (tmp_path / 'a' / 'g.mcap').read_bytes() != (tmp_path / 'c' / 'g.mcap').read_bytes()


@pytest.mark.parametrize('domain,size,shape', [
    ('objectworld', 8, (64, 5, 7 * 7 + 1)),        # spec 6.1: 7 colours x delta 1..n-1 + bias
    ('objectworld_small', 5, (25, 5, 5 * 4 + 1)),  # spec 6.3: 3 + 2 colours
    ('highway', 32, (384, 5, 72)),                 # spec 6.2
    ('chain', 4, (4, 2, 5)),                       # tiny ring: one-hot + bias
])
def test_make_tasks_domains(domain, size, shape):
    tasks = make_tasks(domain, 2, n_demos=1, size=size, demo_len=4, seed=1)
    S, A, d = shape
    assert [t.mdp.features.shape for t in tasks] == [(S, d)] * 2
    assert all(t.mdp.n_actions == A and len(t.demos) == 1 for t in tasks)
    assert tasks[0].task_id != tasks[1].task_id
    assert not np.array_equal(tasks[0].theta_true, tasks[1].theta_true)
    assert all(len(t.demos[0][0]) == 4 for t in tasks)
    assert make_tasks(domain, 1, n_demos=1, size=size, demo_len=4, seed=1)[0].task_id == \
        tasks[0].task_id


def test_generator_errors(tmp_path):
    with pytest.raises(ValueError, match="domain must be one of .*got domain='grid'"):
        make_tasks('grid', 2)
    with pytest.raises(ValueError, match='n_tasks must be an integer >= 1; got n_tasks=0'):
        make_tasks('objectworld_small', 0)
    with pytest.raises(ValueError, match='n_demos must be an integer >= 0; got n_demos=-1'):
        make_tasks('objectworld_small', 1, n_demos=-1)
    with pytest.raises(ValueError, match="namespace must be '/' or an absolute name.*"
                                         "got namespace='robot'"):
        topic_names('robot')
    with pytest.raises(ValueError, match="got namespace='/robot/'"):
        topic_names('/robot/')
    with pytest.raises(ValueError, match='tasks must hold at least one task; got none'):
        write_tasks_bag(tmp_path / 'e.mcap', [])
    t = tiny_tasks(n_tasks=1, n_demos=1)
    with pytest.raises(ValueError, match=r'task ids must be unique; got duplicates \[.*000'):
        write_tasks_bag(tmp_path / 'e.mcap', t + t)
    with pytest.raises(ValueError, match='step_ns must be an integer >= 0; got step_ns=-1'):
        write_tasks_bag(tmp_path / 'e.mcap', t, step_ns=-1)
    path = tmp_path / 'x.mcap'
    write_tasks_bag(path, t)
    with pytest.raises(BagExistsError):
        write_tasks_bag(path, t)
    assert generate_main(['--domain', 'objectworld_small', '--size', '5', str(path)]) == 2
    with pytest.raises(ValueError, match=r"no topic '/nope'"):
        read_true_rewards(path, topic='/nope')
    bare = tmp_path / 'bare.mcap'
    write_tasks_bag(bare, t, true_rewards=False)
    with pytest.raises(ValueError, match="exactly one elirl_msgs/msg/TaskReward topic named "
                                         r"'.../true_rewards'; found \[\]"):
        read_true_rewards(bare)


@pytest.mark.parametrize('module', [['elirl_ros.bag.generate'], ['elirl_ros.bag', 'generate']])
def test_generate_cli(tmp_path, module):
    """
    Check the generator's command lines.

    ``python -m elirl_ros.bag.generate`` and ``python -m elirl_ros.bag generate`` (no ROS
    needed) write the same bag as the library and print what they wrote.
    """
    (tmp_path / 'cli').mkdir()
    out = tmp_path / 'cli' / 'g.mcap'
    proc = subprocess.run(
        [sys.executable, '-m', *module, '--domain', 'objectworld_small',
         '--tasks', '2', '--demos', '1', '--size', '5', '--seed', '2', str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
        env={**os.environ, 'PYTHONPATH': str(REPO)})
    assert proc.returncode == 0, proc.stderr
    assert 'wrote' in proc.stdout and '/demonstrations' in proc.stdout
    assert len(bag_messages(out)) == 2 + 2 + 2
    (tmp_path / 'lib').mkdir()
    assert generate_main(['--domain', 'objectworld_small', '--tasks', '2', '--demos', '1',
                          '--size', '5', '--seed', '2', str(tmp_path / 'lib' / 'g.mcap')]) == 0
    assert (tmp_path / 'lib' / 'g.mcap').read_bytes() == out.read_bytes()


def test_generated_bag_rosbags_reader(tmp_path):
    """The independent rosbags reader reads a generated bag with the schema in the file."""
    pytest.importorskip('rosbags')
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    tasks = tiny_tasks(n_tasks=2, n_demos=2)
    path = tmp_path / 'rb.mcap'
    write_tasks_bag(path, tasks)
    check_rosbags(path, {'/tasks': 2, '/demonstrations': 4, '/true_rewards': 2})
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        demos = [ar.deserialize(raw, c.msgtype) for c, _, raw in ar.messages()
                 if c.topic == '/demonstrations']
    np.testing.assert_array_equal(demos[0].states, tasks[0].demos[0][0])


def check_rosbags(path, counts, qos=None, raw=None):
    """
    Read ``path`` with rosbags: topic counts, types, QoS and (optionally) raw bytes.

    ``qos`` maps topic -> (reliability, durability) expected for every offered
    profile; ``raw`` maps topic -> list of expected CDR byte strings.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    with Reader(path) as r:
        conns = {c.topic: c for c in r.connections}
        assert {t: c.msgcount for t, c in conns.items()} == counts
        for t, c in conns.items():
            assert c.ext.serialization_format == 'cdr'
            assert c.ext.offered_qos_profiles, t
            if qos and t in qos:
                for p in c.ext.offered_qos_profiles:
                    assert (p.reliability.name.lower(), p.durability.name.lower()) == qos[t]
    got = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as ar:
        for c, _, data in ar.messages():
            msg = ar.deserialize(data, c.msgtype)   # types from the schema text in the file
            assert hasattr(msg, 'task_id') or c.msgtype.endswith('KnowledgeBase')
            got.setdefault(c.topic, []).append(bytes(data))
            assert c.msgtype == schemas.normalize_type_name(c.msgtype)
    for t, expected in (raw or {}).items():
        assert same_cdr(got.get(t, []), expected, conns[t].msgtype), t


# =========================================================================== sample bags

SAMPLES = json.loads((BAGS / 'samples.json').read_text()) if (BAGS / 'samples.json').exists() \
    else {}


#: The sample bags' fields that come out of an optimiser (the navigation
#: demonstrations' trajectories): compared within committed.OPTIMISED; every
#: other field, the topics, QoS, times and metadata exactly.
OPTIMISER_FIELDS = committed.FieldRule(frozenset({'state_sequence', 'action_sequence'}),
                                       **committed.OPTIMISED)


def decoded_bag(path):
    """``(topics, metadata, [(topic, log ns, publish ns, sequence, message)])`` of a bag."""
    with BagReader(path) as r:
        return r.topics, r.metadata, [
            (m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, msg)
            for m, msg in r.read_messages()]


def assert_same_bag_content(path, committed_path):
    """Assert a bag holds the committed bag's messages (optimiser fields within tolerance)."""
    topics, meta, msgs = decoded_bag(path)
    c_topics, c_meta, c_msgs = decoded_bag(committed_path)
    assert topics == c_topics
    assert meta == c_meta
    assert len(msgs) == len(c_msgs)
    for i, (got, want) in enumerate(zip(msgs, c_msgs)):
        assert got[:4] == want[:4], (i, got[:4], want[:4])
        committed.assert_same_message(got[4], want[4], tolerant=OPTIMISER_FIELDS,
                                      what=f'message {i} on {got[0]}')


@pytest.fixture(scope='module')
def regenerated(tmp_path_factory):
    """Each sample bag generated twice by its documented command (cached per name)."""
    made = {}

    def make(name):
        if name not in made:
            spec = SAMPLES[name]
            outs = []
            for i in range(2):
                out = tmp_path_factory.mktemp(f'gen{i}') / name
                assert generate_main(shlex.split(spec['args']) + [str(out)]) == 0
                outs.append(out)
            made[name] = outs
        return made[name]
    return make


@pytest.mark.parametrize('name', sorted(SAMPLES))
def test_sample_bags_regenerate_to_their_committed_content(regenerated, name):
    """
    Every committed sample bag is what its documented command produces.

    Field by field against the committed bag (decoded), the optimised trajectories
    within a tolerance that another BLAS kernel passes; bytes only between the two
    generations of this run.
    """
    spec = SAMPLES[name]
    first, second = regenerated(name)
    assert first.read_bytes() == second.read_bytes(), 'generation is not deterministic'
    try:
        assert_same_bag_content(first, BAGS / name)
    except AssertionError as exc:
        raise AssertionError(f'bags/{name} differs from `{spec["command"]}`: regenerate it '
                             f'(bags/README.md): {exc}') from None
    with BagReader(BAGS / name) as r:
        assert {t: i.message_count for t, i in r.topics.items()} == spec['counts']
    assert len(read_true_rewards(BAGS / name)) == spec['counts']['/tasks']


def test_sample_bag_comparison_refuses_a_perturbed_bag():
    """The tolerance passes kernel noise (2e-9) and fails a 1e-5 change or any exact field."""
    _, _, msgs = decoded_bag(BAGS / 'navigation_sample.mcap')
    k, msg = next((k, m[4]) for k, m in enumerate(msgs) if m[0] == '/demonstrations')

    def changed(**fields):
        return type(msg)(**{**msg.__dict__, **fields})

    def moved(scale):
        seq = msg.state_sequence.copy()
        seq[3] += scale * np.max(np.abs(seq))
        return changed(state_sequence=seq)

    committed.assert_same_message(moved(2e-9), msg, tolerant=OPTIMISER_FIELDS)
    with pytest.raises(committed.Mismatch, match=r'\.state_sequence: entry \(3,\)'):
        committed.assert_same_message(moved(1e-5), msg, tolerant=OPTIMISER_FIELDS)
    with pytest.raises(committed.Mismatch, match=r'\.task_id'):
        committed.assert_same_message(changed(task_id=msg.task_id + 'x'), msg,
                                      tolerant=OPTIMISER_FIELDS)
    with pytest.raises(committed.Mismatch, match=r'\.state_dim'):
        committed.assert_same_message(changed(state_dim=msg.state_dim + 1), msg,
                                      tolerant=OPTIMISER_FIELDS)


def test_sample_bags_exist_and_small():
    for name in ('objectworld_sample.mcap', 'highway_sample.mcap'):
        assert name in SAMPLES, f'bags/samples.json lacks {name}'
        assert (BAGS / name).stat().st_size < 1_500_000
    assert sum((BAGS / n).stat().st_size for n in SAMPLES) < 3_000_000
    readme = (BAGS / 'README.md').read_text()
    for spec in SAMPLES.values():
        assert spec['command'] in readme


# =========================================================================== ROS: helpers

def _ros():
    import ros_helpers
    ros_helpers.require_ros()
    return ros_helpers


def _offline_rewards(bag):
    from elirl_ros.bag.__main__ import learn_from_bag
    from elirl_ros.engine import EngineConfig
    engine, _ = learn_from_bag(str(bag), EngineConfig())
    return {r.task_id: (r.theta, r.s, r.n_demos) for r in engine.rewards()}, engine.version


_QUERY = r'''
import json, sys
import rclpy
from elirl_msgs.srv import GetTaskReward, ListTasks
from ros_helpers import call_service, emit
rclpy.init()
node = rclpy.create_node('f2_query')
lt = call_service(node, node.create_client(ListTasks, 'list_tasks'), ListTasks.Request())
out = {'version': int(lt.version), 'tasks': {}}
cli = node.create_client(GetTaskReward, 'get_task_reward')
for tid, n in zip(lt.task_ids, lt.num_demonstrations):
    res = call_service(node, cli, GetTaskReward.Request(task_id=tid))
    out['tasks'][tid] = {'found': res.found, 'theta': res.reward.theta.tobytes().hex(),
                         'code': res.reward.code.tobytes().hex(), 'n': int(n)}
emit('rewards', **out)
node.destroy_node()
rclpy.shutdown()
'''


def query_learner(h):
    """Ask the running learner (list_tasks + get_task_reward) for every task's reward."""
    with h.spawn_python(_QUERY, name='query') as q:
        ev = q.wait_event('rewards', timeout=60)
    tasks = {t: (np.frombuffer(bytes.fromhex(v['theta'])), np.frombuffer(bytes.fromhex(v['code'])),
                 v['n']) for t, v in ev['tasks'].items() if v['found']}
    return tasks, ev['version']


def assert_same_rewards(a, b):
    assert list(a) == list(b)
    for t in a:
        assert a[t][0].tobytes() == b[t][0].tobytes(), t   # bit-identical theta
        assert a[t][1].tobytes() == b[t][1].tobytes(), t
        assert a[t][2] == b[t][2], t


def run_exe(h, name, *args, timeout=180):
    proc = subprocess.run([h.executable(name), *map(str, args)], env=h.ros_env(),
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)
    return proc


def start_learner(h):
    return h.spawn_executable('learner', name='learner')


def start_recorder(h, out, *args):
    rec = h.spawn_executable('record', str(out), '--json', *args, name='record')
    rec.wait_event('ready', timeout=60)
    return rec


def wait_matched(rec, topics, timeout=60):
    """
    Wait until the recorder's subscriptions to ``topics`` are matched with a publisher.

    The learner publishes ``task_rewards`` and ``knowledge_base`` latched with a
    small depth: a recorder that matches the learner after its first updates
    gets only the latest. That the replay's publishers matched the recorder
    says nothing about the learner's (discovery is per pair of endpoints): the
    round-trip test once recorded 8 of 9 rewards that way (make soak run 10 at
    fae055b, under load).
    """
    def last():
        return {e['topic']: e['publishers'] for e in list(rec.events)
                if e.get('event') == 'matched'}
    h = _ros()
    if not h.wait_until(lambda: all(last().get(t, 0) >= 1 for t in topics), timeout):
        raise TimeoutError(f'recorder matched {last()}, expected {list(topics)}\n'
                           + rec.describe())
    return last()


def wait_recorded(rec, counts, timeout=60):
    """Wait until the recorder's 'message' events reach ``counts`` per topic."""
    import time
    deadline = time.monotonic() + timeout
    while True:
        got = {}
        for e in list(rec.events):
            if e.get('event') == 'message':
                got[e['topic']] = got.get(e['topic'], 0) + 1
        if all(got.get(t, 0) >= n for t, n in counts.items()):
            return got
        if time.monotonic() > deadline:
            raise TimeoutError(f'recorder has {got}, expected {counts}\n' + rec.describe())
        time.sleep(0.05)


# =========================================================================== ROS: record

_PUBLISH = r'''
import sys
import rclpy
from rclpy.serialization import serialize_message
from elirl_msgs.msg import Demonstration
from ros_helpers import emit, reliable_qos, sample_demonstration, wait_for_subscribers
n, n_subs = int(sys.argv[1]), int(sys.argv[2])
rclpy.init()
node = rclpy.create_node('f2_publisher')
pub = node.create_publisher(Demonstration, 'demonstrations', reliable_qos(depth=50))
assert wait_for_subscribers(pub, n_subs, timeout=60), 'no subscriber'
sent = []
for i in range(n):
    msg = sample_demonstration(i)
    pub.publish(msg)
    sent.append(serialize_message(msg).hex())
pub.wait_for_all_acked()
emit('sent', data=sent)
input()   # keep the publisher alive until the test is done
'''


def test_record_published_messages_byte_for_byte(tmp_path):
    """
    Record another process's messages byte for byte.

    Messages published by another process are recorded raw, in order, byte for byte,
    with the publisher's offered QoS; ``--count`` ends the recording by itself.
    """
    h = _ros()
    out = tmp_path / 'rec.mcap'
    n = 40
    rec = start_recorder(h, out, '--count', n)
    with rec, h.spawn_python(_PUBLISH, n, 1, name='publisher') as pub:
        sent = [wire(bytes.fromhex(x)) for x in pub.wait_event('sent', timeout=60)['data']]
        done = rec.wait_event('done', timeout=60)
        assert rec.finish(timeout=30) == 0
    assert done['counts']['/demonstrations'] == n and done['reason'] == 'count'
    assert same_cdr([d for _, _, d in bag_messages(out)], sent, DEMO_TYPE)
    with BagReader(out) as r:
        assert set(r.topics) == {'/demonstrations'}   # topics enter with their first message
        info = r.topics['/demonstrations']
        assert info.type_name == DEMO_TYPE and info.message_count == n
        assert [(q.reliability, q.durability) for q in info.qos] == [('reliable', 'volatile')]
        assert info.type_hash == schemas.type_hash(DEMO_TYPE)
        assert r.metadata['message_count'] == n
        times = [m.log_time_ns for m in r.messages()]
        assert times == sorted(times)
    check_rosbags(out, {'/demonstrations': n},
                  qos={'/demonstrations': ('reliable', 'volatile')},
                  raw={'/demonstrations': sent})
    # E's decoder agrees with what rclpy serialised
    first = cdr.deserialize(sent[0], DEMO_TYPE)
    assert first.task_id == 'task-0' and first.header.frame_id == 'frame0'


@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_record_stops_on_signal_and_finalises(tmp_path, sig):
    import signal
    h = _ros()
    out = tmp_path / f'{sig}.mcap'
    rec = start_recorder(h, out)
    with rec, h.spawn_python(_PUBLISH, 5, 1, name='publisher') as pub:
        pub.wait_event('sent', timeout=60)
        wait_recorded(rec, {'/demonstrations': 5})
        rec.proc.send_signal(getattr(signal, sig))
        done = rec.wait_event('done', timeout=30)
        assert rec.finish(timeout=30) == 0
    assert done['reason'] == sig and done['messages'] == 5
    with BagReader(out) as r:        # summary and rosbag2 metadata were written
        assert r.message_count == 5 and r.metadata['message_count'] == 5


def test_record_duration_and_errors(tmp_path):
    h = _ros()
    out = tmp_path / 'empty.mcap'
    proc = run_exe(h, 'record', out, '--duration', '0.5', '--topics', '/nothing/here')
    assert proc.returncode == 0, proc.stderr
    assert 'recorded 0 messages' in proc.stdout and 'stopped: duration' in proc.stdout
    with BagReader(out) as r:
        assert r.message_count == 0 and r.topics == {}
    again = run_exe(h, 'record', out, '--duration', '0.5')
    assert again.returncode == 2
    assert 'exists' in again.stderr and 'refus' in again.stderr
    bad = run_exe(h, 'record', tmp_path / 'b.mcap', '--count', '0')
    assert bad.returncode == 2 and '--count must be >= 1; got 0' in bad.stderr


def test_record_discovers_other_topics(tmp_path):
    """
    Record a topic discovered at run time.

    A topic outside the named ones is subscribed when its publisher appears, with
    the publisher's type and a compatible (here transient_local) QoS.
    """
    h = _ros()
    out = tmp_path / 'disc.mcap'
    code = r'''
import rclpy
from rclpy.serialization import serialize_message
from std_msgs.msg import String
from ros_helpers import emit, reliable_qos
rclpy.init()
node = rclpy.create_node('f2_latched')
pub = node.create_publisher(String, '/f2/status', reliable_qos(depth=5, transient_local=True))
sent = []
for i in range(3):
    m = String(data=f'status {i}')
    pub.publish(m)
    sent.append(serialize_message(m).hex())
emit('sent', data=sent)
input()
'''
    with h.spawn_python(code, name='latched') as pub:
        sent = [wire(bytes.fromhex(x)) for x in pub.wait_event('sent', timeout=60)['data']]
        rec = h.spawn_executable('record', str(out), '--json', '--topics', '/f2/status',
                                 '--count', '3', name='record')
        with rec:   # started after the messages: transient_local delivers them
            sub = rec.wait_event('subscribed', timeout=60)
            assert sub == {'event': 'subscribed', 'topic': '/f2/status',
                           'type': 'std_msgs/msg/String'}
            rec.wait_event('done', timeout=60)
            assert rec.finish(timeout=30) == 0
    assert [d for _, _, d in bag_messages(out)] == sent
    with BagReader(out) as r:
        assert [(q.reliability, q.durability) for q in r.topics['/f2/status'].qos] == [
            ('reliable', 'transient_local')]


# =========================================================================== ROS: replay

@pytest.mark.slow
def test_record_replay_round_trip_matches_offline(tmp_path):
    """
    Replay a generated bag into a learner while recording.

    The recording holds every replayed message byte for byte (plus the learner's
    rewards), the learner's rewards are bit-identical to offline learning, and
    replaying the RECORDING into a fresh learner gives the same rewards again.
    """
    h = _ros()
    gen = tmp_path / 'gen.mcap'
    tasks = tiny_tasks(n_tasks=3, n_demos=3)
    write_tasks_bag(gen, tasks)
    offline, version = _offline_rewards(gen)
    assert version == 9 and len(offline) == 3
    rec_path = tmp_path / 'rec.mcap'
    with start_learner(h) as learner:
        rec = start_recorder(h, rec_path)
        with rec:
            wait_matched(rec, ['/task_rewards', '/knowledge_base'])
            proc = run_exe(h, 'replay', gen, '--wait-for', 2, '--json')
            assert proc.returncode == 0, proc.stderr + proc.stdout
            done = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith('{')][-1]
            assert done['event'] == 'done'
            assert done['counts'] == {'/tasks': 3, '/demonstrations': 9}   # not true_rewards
            assert done['rewards_waited'] == 9 and done['reward_timeouts'] == 0
            live, live_version = query_learner(h)
            assert live_version == version
            assert_same_rewards(live, offline)
            # each fit publishes the refit task's reward (what changed) and the knowledge base
            wait_recorded(rec, {'/tasks': 3, '/demonstrations': 9, '/task_rewards': 9,
                                '/knowledge_base': 9})
            rec.stop()
        assert learner.proc.poll() is None, learner.describe()
    replayed = {t: [d for _, _, d in bag_messages(gen, [t])]
                for t in ('/tasks', '/demonstrations')}
    recorded = {t: [d for _, _, d in bag_messages(rec_path, [t])] for t in replayed}
    assert all(same_cdr(recorded[t], replayed[t], ty)
               for t, ty in (('/tasks', TASK_TYPE), ('/demonstrations', DEMO_TYPE)))
    with BagReader(rec_path) as r:
        qos = {t: [(q.reliability, q.durability) for q in i.qos] for t, i in r.topics.items()}
        assert qos['/tasks'] == [('reliable', 'transient_local')]
        assert qos['/demonstrations'] == [('reliable', 'volatile')]
        assert qos['/task_rewards'] == [('reliable', 'transient_local')]
        counts = {t: i.message_count for t, i in r.topics.items()}
        assert all(i.schema_text == schemas.schema_text(i.type_name) for i in r.topics.values())
    check_rosbags(rec_path, counts, qos={'/tasks': ('reliable', 'transient_local'),
                                         '/demonstrations': ('reliable', 'volatile')},
                  raw=replayed)
    # The last recorded knowledge base holds every task's final estimate (theta = L s),
    # and each recorded reward is its task's estimate at that update's version.
    from elirl_ros.node.qos import rewards_from_knowledge_base
    kbs = [msg for _, msg in BagReader(rec_path).read_messages(['/knowledge_base'])]
    rewards = [msg for _, msg in BagReader(rec_path).read_messages(['/task_rewards'])]
    assert [m.version for m in kbs] == [m.version for m in rewards] == list(range(1, 10))
    final = rewards_from_knowledge_base(kbs[-1])
    for t, (theta, s, n) in offline.items():
        assert final[t].tobytes() == theta.tobytes()
    assert rewards[-1].version == version
    assert np.asarray(rewards[-1].theta).tobytes() == offline[rewards[-1].task_id][0].tobytes()
    # Replay the recording (its task_rewards / knowledge_base outputs are skipped).
    with start_learner(h):
        proc = run_exe(h, 'replay', rec_path)
        assert proc.returncode == 0, proc.stderr + proc.stdout
        assert 'replayed 12 messages' in proc.stdout and '9 rewards waited for' in proc.stdout
        again, v2 = query_learner(h)
    assert v2 == version
    assert_same_rewards(again, offline)


def test_replay_buffered_demos_and_timing(tmp_path):
    """
    Replay demonstrations that come before their description, and with ``--timing``.

    Demonstrations before their description are buffered (no reward to wait for) and
    released by it into one fit, as offline; ``--timing`` keeps recorded gaps.
    """
    h = _ros()
    tasks = tiny_tasks(n_tasks=2, n_demos=2)
    from elirl_ros.convert import demo_to_dict, task_spec_to_dict
    from elirl_ros.engine import DemoRecord
    path = tmp_path / 'late.mcap'
    step = 150_000_000
    with BagWriter(path) as w:
        w.add_topic('/tasks', TASK_TYPE, [TASK_QOS])
        w.add_topic('/demonstrations', DEMO_TYPE, [DEMO_QOS])
        t = 10**9
        for task in tasks:   # demos first, then the description
            for s, a in task.demos:
                w.write_message('/demonstrations', demo_to_dict(DemoRecord(
                    task.task_id, states=s, actions=a, stamp_ns=t)), t)
                t += step
            w.write_message('/tasks', task_spec_to_dict(task_spec_from_mdp(task.task_id,
                                                                           task.mdp), t), t)
            t += step
    offline, version = _offline_rewards(path)
    assert version == 2      # one fit per task: its two buffered demonstrations together
    with start_learner(h):
        proc = run_exe(h, 'replay', path, '--timing', '--json')
        assert proc.returncode == 0, proc.stderr + proc.stdout
        done = json.loads(proc.stdout.splitlines()[-1])
        assert done['rewards_waited'] == 2 and done['messages'] == 6
        assert done['seconds'] >= 5 * step / 1e9 * 0.95
        live, v = query_learner(h)
    assert v == version
    assert_same_rewards(live, offline)


def test_replay_errors(tmp_path):
    h = _ros()
    gen = tmp_path / 'g.mcap'
    write_tasks_bag(gen, tiny_tasks(n_tasks=1, n_demos=1))
    proc = run_exe(h, 'replay', gen, '--wait-timeout', '1', '--no-wait-for-rewards')
    assert proc.returncode == 2
    assert 'fewer than 1 matched subscriptions after 1.0 s' in proc.stderr
    proc = run_exe(h, 'replay', gen, '--topics', '/nope')
    assert proc.returncode == 2 and "topics ['/nope'] are not in bag" in proc.stderr
    proc = run_exe(h, 'replay', tmp_path / 'missing.mcap')
    assert proc.returncode == 2 and 'does not exist' in proc.stderr
    proc = run_exe(h, 'replay', gen, '--rate', '0')
    assert proc.returncode == 2 and '--rate must be > 0; got 0.0' in proc.stderr
    # a subscriber but no learner service: waiting for rewards is impossible. The
    # timeout also bounds the replayer's discovery of the recorder's subscriptions,
    # which takes seconds on a loaded machine (make soak): 2 s failed there.
    with h.spawn_executable('record', str(tmp_path / 'r.mcap'), '--json', name='record') as rec:
        rec.wait_event('ready', timeout=60)
        proc = run_exe(h, 'replay', gen, '--wait-timeout', '15')
    assert proc.returncode == 2, proc.stderr
    assert 'no learner service /list_tasks within 15.0 s' in proc.stderr, proc.stderr


def test_replay_qos_unit():
    """Recorded QoS -> publisher QoS (unit test, needs rclpy only)."""
    pytest.importorskip('rclpy')
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    from elirl_ros.node.replay import replay_qos
    q = replay_qos([QosProfile.latched(depth=7)], '/x')
    assert (q.depth, q.durability, q.reliability) == (
        7, DurabilityPolicy.TRANSIENT_LOCAL, ReliabilityPolicy.RELIABLE)
    # what DDS discovery reports for live publishers: history unknown, depth 0
    live = QosProfile(history='unknown', depth=0, durability='transient_local')
    assert replay_qos([live], '/ns/tasks').depth == 1000
    assert replay_qos([live], '/ns/knowledge_base').depth == 1
    assert replay_qos([live], '/other').depth == 1000
    mixed = replay_qos([QosProfile(depth=3), QosProfile.latched(depth=9),
                        QosProfile(reliability='best_effort', depth=1)], '/x')
    assert (mixed.depth, mixed.durability, mixed.reliability, mixed.history) == (
        9, DurabilityPolicy.VOLATILE, ReliabilityPolicy.BEST_EFFORT, HistoryPolicy.KEEP_LAST)
    assert replay_qos([], '/a/demonstrations').depth == 1000


def test_namespaced_learner_record_replay(tmp_path):
    """
    Replay and record with relative names.

    A bag on /robot1/... replays into a learner in namespace /robot1 (rewards and
    list_tasks found there), recorded by a recorder in the same namespace.
    """
    h = _ros()
    gen = tmp_path / 'ns.mcap'
    write_tasks_bag(gen, tiny_tasks(n_tasks=2, n_demos=2), namespace='/robot1')
    offline, version = _offline_rewards(gen)
    ns = ['--ros-args', '-r', '__ns:=/robot1']
    out = tmp_path / 'rec.mcap'
    with h.spawn_executable('learner', *ns, name='learner'):
        with h.spawn_executable('record', str(out), '--json', *ns, name='record') as rec:
            ready = rec.wait_event('ready', timeout=60)
            assert ready['topics'] == ['/robot1/tasks', '/robot1/demonstrations',
                                       '/robot1/task_rewards', '/robot1/knowledge_base']
            wait_matched(rec, ['/robot1/task_rewards', '/robot1/knowledge_base'])
            proc = run_exe(h, 'replay', gen, '--wait-for', 2, '--json')
            assert proc.returncode == 0, proc.stderr + proc.stdout
            events = [json.loads(x) for x in proc.stdout.splitlines()]
            assert events[-1]['rewards_waited'] == 4 and events[-1]['reward_timeouts'] == 0
            wait_recorded(rec, {'/robot1/tasks': 2, '/robot1/demonstrations': 4,
                                '/robot1/task_rewards': 4})
            rec.stop()
        with h.spawn_python(_QUERY.replace("'list_tasks'", "'/robot1/list_tasks'").replace(
                "'get_task_reward'", "'/robot1/get_task_reward'"), name='query') as q:
            ev = q.wait_event('rewards', timeout=60)
    assert ev['version'] == version
    for t, (theta, _, n) in offline.items():
        assert bytes.fromhex(ev['tasks'][t]['theta']) == theta.tobytes()
    with BagReader(out) as r:
        assert {'/robot1/tasks', '/robot1/demonstrations', '/robot1/task_rewards'} <= set(
            r.topics)


@pytest.mark.slow
def test_replay_fast_mode_loses_nothing(tmp_path):
    """
    Replay with ``--no-wait-for-rewards`` and lose nothing.

    1000 demonstrations as fast as possible (with the acknowledgement flow control)
    all reach the learner.
    """
    h = _ros()
    from elirl_ros.bag.generate import chain_tasks
    path = tmp_path / 'burst.mcap'
    write_tasks_bag(path, chain_tasks(20, n_demos=50, size=4, demo_len=8), step_ns=0)
    with start_learner(h) as learner:
        proc = run_exe(h, 'replay', path, '--no-wait-for-rewards', '--json')
        assert proc.returncode == 0, proc.stderr + proc.stdout
        done = json.loads(proc.stdout.splitlines()[-1])
        assert done['counts'] == {'/tasks': 20, '/demonstrations': 1000}
        import time
        deadline = time.monotonic() + 120
        while True:
            tasks, version = query_learner(h)
            total = sum(n for _, _, n in tasks.values())
            if total == 1000 or time.monotonic() > deadline:
                break
        assert total == 1000 and len(tasks) == 20
        assert all(n == 50 for _, _, n in tasks.values())
        assert version <= 1000      # coalesced: usually far fewer fits than messages
        assert learner.proc.poll() is None


_LATCHED_PUBLISHER = r'''
import sys
import rclpy
from rclpy.serialization import deserialize_message
from elirl_msgs.msg import Demonstration, TaskDescription
from elirl_ros.bag.mcap_io import BagReader
from ros_helpers import emit, reliable_qos
rclpy.init()
node = rclpy.create_node('latched_demos')
types = {'/tasks': TaskDescription, '/demonstrations': Demonstration}
pubs = {t: node.create_publisher(ty, t, reliable_qos(depth=100, transient_local=True))
        for t, ty in types.items()}
n = 0
with BagReader(sys.argv[1]) as r:
    for m in r.messages(list(types)):
        pubs[m.topic].publish(deserialize_message(m.data, types[m.topic]))
        n += 1
emit('sent', messages=n)
input()   # keep the publishers (and their history) alive
'''


def test_transient_local_demonstrations_reach_a_learner_started_after_them(tmp_path):
    """
    ``demonstrations_durability:=transient_local``: history sent before the learner ran.

    Every demonstration published (transient_local) before the learner existed is
    learned; a default (volatile) learner could not have matched that publisher.
    """
    h = _ros()
    path = tmp_path / 'latched.mcap'
    write_tasks_bag(path, tiny_tasks(n_tasks=2, n_demos=3))
    with h.spawn_python(_LATCHED_PUBLISHER, path, name='latched publisher') as pub:
        assert pub.wait_event('sent', timeout=60)['messages'] == 8
        learner = h.spawn_executable('learner', '--ros-args', '-p',
                                     'demonstrations_durability:=transient_local',
                                     name='learner')
        with learner:
            def demos():
                tasks, _ = query_learner(h)
                return sorted(n for _, _, n in tasks.values())
            assert h.wait_until(lambda: demos() == [3, 3], 120, interval=0.5), demos()
            assert learner.proc.poll() is None, learner.describe()
