"""
The package's bags with the real ``ros2 bag`` (rosbag2 Jazzy, MCAP storage plugin).

rosbag2 is a test tool here (``tools/setup.sh`` builds it from ``../shared/rosbag2``
once per machine); without it every test skips, saying why.

* ``ros2 bag info`` reads every sample bag and every kind of bag the package writes
  (``bag generate``, ``bag recover``, the ``record`` executable), with the right
  counts, types and QoS;
* ``ros2 bag play`` of a sample bag into a live learner gives the rewards of the
  package's own replay, bit for bit (both equal offline learning on this machine):
  the player starts paused and is stepped one message at a time with its
  ``play_next`` service, waiting for each demonstration's reward, as ``replay``
  does; it goes on past the first message (a transient_local description) once
  the learner's diagnostics say its demonstrations subscription matched the player,
  so no volatile demonstration is lost to discovery;
* ``ros2 bag record`` of a live learner's topics, learned offline with
  ``python -m elirl_ros.bag learn``, gives the rewards of learning the sample bag;
* that recording (made by rosbag2, not by the package) replays with the package's
  ``replay`` into a learner and gives the same rewards again.
"""

import json
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

import ros_helpers as h
from elirl_ros.bag.mcap_io import BagReader
from test_record_replay import (
    _PUBLISH, SAMPLES, BAGS, REPO, _offline_rewards, assert_same_rewards, query_learner,
    run_exe, start_learner, start_recorder,
)

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli, pytest.mark.slow]

SAMPLE = BAGS / 'objectworld_sample.mcap'


def bag_info(path, env, timeout=120):
    """Run ``ros2 bag info PATH``; return ``(messages, {topic: (type, count, format)})``."""
    proc = h.run_ros2('bag', 'info', path, env=env, timeout=timeout)
    out = proc.stdout
    assert 'Storage id:' in out and re.search(r'Storage id:\s+mcap', out), out
    messages = int(re.search(r'Messages:\s+(\d+)', out).group(1))
    topics = {}
    for m in re.finditer(r'Topic: (\S+) \| Type: (\S+) \| Count: (\d+) \| '
                         r'Serialization Format: (\w+)', out):
        topics[m.group(1)] = (m.group(2), int(m.group(3)), m.group(4))
    return messages, topics, out


def expected_info(path):
    """Return what the package's own reader says of a bag, in ``bag_info``'s form."""
    with BagReader(path) as r:
        return r.message_count, {t: (i.type_name, i.message_count, i.serialization_format)
                                 for t, i in r.topics.items()}


@pytest.fixture(scope='module')
def bag_env():
    """Return the environment with the real ``ros2 bag`` (skips without it)."""
    return h.require_ros2_bag()


# ----------------------------------------------------------------------------- bag info

@pytest.mark.parametrize('name', sorted(SAMPLES))
def test_ros2_bag_info_reads_every_sample_bag(bag_env, name):
    messages, topics, out = bag_info(BAGS / name, bag_env)
    assert (messages, topics) == expected_info(BAGS / name), out
    assert {t: c for t, (_, c, _) in topics.items()} == SAMPLES[name]['counts']
    assert 'yaml-cpp' not in out and 'bad conversion' not in out


def test_ros2_bag_info_readme_block(bag_env):
    """The Bags page's ``ros2 bag info`` output (topic lines in any order)."""
    import test_readme
    heading = '## With the real `ros2 bag`'
    quoted = test_readme.output_after(heading, 'source tools/env.sh && source '
                                               '.venv/opt/rosbag2/local_setup.bash',
                                      doc='docs/bags.md')
    assert quoted.startswith('$ ros2 bag info bags/objectworld_sample.mcap\n')
    out = h.run_ros2('bag', 'info', 'bags/objectworld_sample.mcap', env=bag_env).stdout
    head, _, topic_lines = quoted.split('\n', 1)[1].partition('Topic information:')
    test_readme.quoted_output_matches(head, out)
    lines = re.compile(r'Topic: (\S+) \| Type: (\S+) \| Count: (\d+)')
    assert sorted(lines.findall(topic_lines)) == sorted(lines.findall(out)), out


def test_ros2_bag_info_reads_what_the_package_writes(bag_env, tmp_path):
    """``bag generate``, ``bag recover`` of a truncated bag and a ``record`` recording."""
    gen = tmp_path / 'gen.mcap'
    proc = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'generate', str(gen),
                           '--domain', 'objectworld_small', '--tasks', '2', '--demos', '2',
                           '--size', '5'], capture_output=True, text=True, cwd=REPO,
                          timeout=300, env=h.ros_env())
    assert proc.returncode == 0, proc.stderr
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(gen.read_bytes()[:gen.stat().st_size * 2 // 3])
    fixed = tmp_path / 'fixed.mcap'
    proc = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'recover', str(cut),
                           str(fixed)], capture_output=True, text=True, cwd=REPO,
                          timeout=300, env=h.ros_env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rec = tmp_path / 'rec.mcap'
    recorder = start_recorder(h, rec, '--count', 6)
    with recorder, h.spawn_python(_PUBLISH, 6, 1, name='publisher') as pub:
        pub.wait_event('sent', timeout=60)
        recorder.wait_event('done', timeout=60)
        assert recorder.finish(timeout=30) == 0
    for path in (gen, fixed, rec):
        messages, topics, out = bag_info(path, bag_env)
        assert messages > 0, out
        assert (messages, topics) == expected_info(path), (path, out)


def test_play_qos_override_file_is_what_ros2_bag_reads(bag_env):
    """``config/rosbag2_play_qos.yaml`` parses with ros2bag's own reader as intended."""
    code = (
        'import sys, yaml\n'
        'from ros2bag.api import convert_yaml_to_qos_profile\n'
        'p = convert_yaml_to_qos_profile(yaml.safe_load(open(sys.argv[1])))\n'
        'q = p["/demonstrations"]\n'
        'print(sorted(p), q.reliability.name, q.durability.name, q.history.name, q.depth)\n')
    out = subprocess.run([sys.executable, '-c', code, str(REPO / 'config' /
                                                          'rosbag2_play_qos.yaml')],
                         capture_output=True, text=True, env=bag_env, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["['/demonstrations']", 'RELIABLE', 'TRANSIENT_LOCAL',
                                  'KEEP_LAST', '1000'], out.stdout


# ----------------------------------------------------------------------------- bag play

_STEP = r'''
import json, sys, time
import rclpy
from rclpy.executors import SingleThreadedExecutor
from diagnostic_msgs.msg import DiagnosticArray
from rosbag2_interfaces.srv import PlayNext
from elirl_msgs.msg import TaskReward
from elirl_msgs.srv import ListTasks
from elirl_ros.node.qos import diagnostics_qos, task_rewards_qos
from ros_helpers import call_service, emit, spin_until
plan = json.loads(sys.argv[1])          # [[topic, task_id], ...] in the bag's order
rclpy.init()
node = rclpy.create_node('bag_stepper')
ex = SingleThreadedExecutor()
ex.add_node(node)
seen, diag = {}, {}
def on_reward(msg):
    seen[msg.task_id] = max(seen.get(msg.task_id, 0), int(msg.num_demonstrations))
def on_diag(msg):
    for st in msg.status:
        if st.name.endswith('lifelong IRL'):
            diag.update({kv.key: kv.value for kv in st.values})
node.create_subscription(TaskReward, 'task_rewards', on_reward, task_rewards_qos())
node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, diagnostics_qos())
client = node.create_client(PlayNext, '/rosbag2_player/play_next')
lister = node.create_client(ListTasks, 'list_tasks')
assert client.wait_for_service(timeout_sec=60), 'no /rosbag2_player/play_next'
def player_qos():
    out = {}
    for topic in ('/tasks', '/demonstrations'):
        for info in node.get_publishers_info_by_topic(topic):
            if info.node_name == 'rosbag2_player':
                q = info.qos_profile
                out[topic] = [q.reliability.name.lower(), q.durability.name.lower()]
    return out
assert spin_until(ex, lambda: len(player_qos()) == 2, timeout=60), player_qos()
emit('qos', topics=player_qos())
demos = {}
for i, (topic, task_id) in enumerate(plan):
    res = call_service(ex, client, PlayNext.Request(), 60.0)
    assert res is not None and res.success, f'play_next {i} ({topic}, {task_id}): {res}'
    if i == 0:
        # The first message is a description (transient_local: delivered whenever the
        # player's writer matches). Go on once the learner has it and its
        # demonstrations subscription has matched the player: a volatile
        # demonstration published before that would be lost.
        assert topic == '/tasks', plan[0]
        def ready():
            listing = call_service(ex, lister, ListTasks.Request(), 30.0)
            return (listing is not None and task_id in listing.task_ids
                    and int(diag.get('demonstration_publishers', 0)) >= 1)
        assert spin_until(ex, ready, timeout=120), diag
        emit('matched', demonstration_publishers=int(diag['demonstration_publishers']))
    if topic == '/demonstrations':
        demos[task_id] = demos.get(task_id, 0) + 1
        want = demos[task_id]
        assert spin_until(ex, lambda: seen.get(task_id, 0) >= want, timeout=120), \
            f'no reward for {task_id} with {want} demonstrations'
emit('stepped', messages=len(plan))
ex.shutdown()
node.destroy_node()
rclpy.shutdown()
'''


def test_ros2_bag_play_into_a_learner_equals_the_packages_replay(bag_env):
    """``ros2 bag play`` stepped with ``play_next`` == ``replay`` == offline, bit for bit."""
    offline, version = _offline_rewards(SAMPLE)
    with BagReader(SAMPLE) as r:
        plan = [(m.topic, msg.task_id) for m, msg in r.read_messages(['/tasks',
                                                                      '/demonstrations'])]
    learner = h.spawn_executable('learner', '--ros-args', '-p', 'diagnostics_period:=0.2',
                                 name='learner')
    with learner:
        assert h.wait_until(lambda: 'learner up' in learner.stderr, 60), learner.describe()
        player = h.spawn_ros2('bag', 'play', SAMPLE, '--start-paused',
                              '--disable-keyboard-controls', '--topics', '/tasks',
                              '/demonstrations', name='ros2 bag play', env=bag_env)
        with player:
            stepper = h.spawn_python(_STEP, json.dumps(plan), name='stepper', env=bag_env)
            with stepper:
                # the player offers the QoS that rosbag2 read from the bag
                assert stepper.wait_event('qos', timeout=120)['topics'] == {
                    '/tasks': ['reliable', 'transient_local'],
                    '/demonstrations': ['reliable', 'volatile']}
                assert stepper.wait_event('matched', timeout=180)['demonstration_publishers'] \
                    == 1
                assert stepper.wait_event('stepped', timeout=600)['messages'] == len(plan)
                assert stepper.finish(60) == 0, stepper.describe()
            live, live_version = query_learner(h)
            player.proc.send_signal(signal.SIGINT)
            player.finish(60)
        assert learner.proc.poll() is None, learner.describe()
    assert live_version == version
    assert_same_rewards(live, offline)


# ----------------------------------------------------------------------------- bag record

@pytest.fixture(scope='module')
def recording(bag_env, tmp_path_factory):
    """``ros2 bag record`` of a learner's four topics while the package replays the sample."""
    out = tmp_path_factory.mktemp('ros2bag') / 'run'
    topics = ['/tasks', '/demonstrations', '/task_rewards', '/knowledge_base']
    with start_learner(h) as learner:
        rec = h.spawn_ros2('bag', 'record', '-s', 'mcap', '-o', out, *topics,
                           name='ros2 bag record', env=bag_env)
        with rec:
            # the replay waits for 2 matched subscriptions per topic: learner + recorder
            proc = run_exe(h, 'replay', SAMPLE, '--wait-for', 2, timeout=900)
            assert proc.returncode == 0, proc.stdout + proc.stderr
            live, version = query_learner(h)
            rec.proc.send_signal(signal.SIGINT)
            assert rec.finish(60) == 0, rec.describe()
        assert learner.proc.poll() is None, learner.describe()
    bags = sorted(out.glob('*.mcap'))
    assert len(bags) == 1, list(out.iterdir())
    return bags[0], live, version


def test_ros2_bag_record_then_bag_learn_equals_learning_the_sample(recording, bag_env):
    path, live, version = recording
    with BagReader(path) as r:
        counts = {t: i.message_count for t, i in r.topics.items()}
        assert r.metadata['ros_distro'] == 'jazzy'
    assert counts['/tasks'] == 16 and counts['/demonstrations'] == 64, counts
    assert counts['/task_rewards'] >= 1 and counts['/knowledge_base'] >= 1, counts
    messages, topics, out = bag_info(path, bag_env)
    assert {t: c for t, (_, c, _) in topics.items()} == counts, out
    offline, v = _offline_rewards(SAMPLE)
    learned, v2 = _offline_rewards(path)
    assert v == v2 == version
    assert_same_rewards(learned, offline)
    assert_same_rewards(live, offline)


def test_a_bag_recorded_by_ros2_bag_replays_with_the_package(recording):
    path, _, version = recording
    offline, _ = _offline_rewards(SAMPLE)
    with start_learner(h):
        proc = run_exe(h, 'replay', path, timeout=900)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert '64 rewards waited for' in proc.stdout, proc.stdout
        again, v = query_learner(h)
    assert v == version
    assert_same_rewards(again, offline)
    assert np.all([again[t][2] == 4 for t in again])
