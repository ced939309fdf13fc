"""
Fault injection against real processes (issue 12 item 5).

- SIGKILL of the learner at a random point of a replay (10 seeds: while idle, while a
  demonstration is in flight, during its fit, during its save), restart on the same
  knowledge base, finish the replay: the final rewards are bit-identical to an
  uninterrupted run's (offline learning, which the live learner equals bit for bit:
  test_node_learner), and nothing that had been rewarded before the kill is lost.
- A flood of the demonstration topic from 4 publisher processes beyond the learner's
  queue bound (``max_queued_messages``): every demonstration is either accepted or
  counted as dropped (``rejects.queue_overflow`` and one ``rejections`` sample each,
  naming it), and every accepted one is learned.

Set ``ELIRL_FAULTS_REPORT=path`` to append one JSON line per run (fault, data lost,
time to recover).
"""

import json
import os
import signal
import time

import numpy as np
import pytest

from ros_helpers import require_ros, ros_context, spawn_python

rclpy = require_ros()

from elirl_msgs.msg import Rejection  # noqa: E402

from elirl_ros.bag.__main__ import learn_from_bag, write_task_bag  # noqa: E402
from elirl_ros.domains.objectworld import small_objectworld_tasks  # noqa: E402
from elirl_ros.node import qos  # noqa: E402

from test_node_learner import (Client, bag_messages, engine_config,  # noqa: E402
                               final_thetas, start_learner)

pytestmark = [pytest.mark.ros, pytest.mark.slow]
TIMEOUT = 60.0


def report(**fields):
    path = os.environ.get('ELIRL_FAULTS_REPORT')
    if path:
        with open(path, 'a') as f:
            f.write(json.dumps(fields) + '\n')


@pytest.fixture(scope='module')
def small(tmp_path_factory):
    """3 small Objectworld tasks (5x5) x 3 demonstrations, interleaved, and the offline run."""
    path = tmp_path_factory.mktemp('faults') / 'ow.mcap'
    tasks = small_objectworld_tasks(n_tasks=3, size=5, n_demos=3, seed=7)
    write_task_bag(path, tasks, interleave=True)
    offline, _ = learn_from_bag(str(path), engine_config())
    return path, tasks, {r.task_id: r.theta for r in offline.rewards()}


def connect_fresh(ctx, name):
    c = Client(ctx, name)
    c.connect()
    return c


@pytest.mark.parametrize('seed', range(10))
def test_sigkill_at_a_random_point_then_resume(small, tmp_path, seed):
    path, tasks, offline = small
    messages = bag_messages(path)
    rng = np.random.default_rng(seed)
    demos = [i for i, (kind, _) in enumerate(messages) if kind == 'demo']
    j = int(rng.choice(demos[:-1]))             # the demonstration in flight at the kill
    delay = float(rng.uniform(0.0, 0.08))       # before receipt .. fit .. save .. idle
    params = {'knowledge_base': str(tmp_path / 'kb')}
    with ros_context() as ctx, start_learner(params) as first:
        client = connect_fresh(ctx, f'faults_client_{seed}')
        for kind, msg in messages[:j]:
            client.send(kind, msg)
        rewarded = {t: int(r.num_demonstrations) for t, r in client.rewards.items()}
        client.send(*messages[j], wait=False)
        time.sleep(delay)
        first.proc.send_signal(signal.SIGKILL)
        assert first.proc.wait(10) == -9
        client.destroy()
    t0 = time.monotonic()
    with ros_context() as ctx, start_learner(params):
        client = connect_fresh(ctx, f'faults_client_{seed}_b')   # a fresh participant
        recover_s = time.monotonic() - t0
        listing = client.list_tasks()
        done = dict(zip(listing.task_ids, listing.num_demonstrations))
        lost = sum(max(0, n - done.get(t, 0)) for t, n in rewarded.items())
        assert lost == 0, (rewarded, done)      # nothing rewarded before the kill is lost
        in_flight_kept = sum(done.values()) - sum(rewarded.values())
        assert in_flight_kept in (0, 1)
        seen, rest = {}, []
        for kind, msg in messages:              # finish the replay: what it does not hold
            if kind == 'demo':
                seen[msg.task_id] = seen.get(msg.task_id, 0) + 1
                if seen[msg.task_id] <= done.get(msg.task_id, 0):
                    continue
            rest.append((kind, msg))
        client.sent = dict(done)
        for kind, msg in rest:
            client.send(kind, msg)
        live = final_thetas(client, [t.task_id for t in tasks])
        client.destroy()
    for t, theta in offline.items():
        assert np.array_equal(live[t], theta), t   # bit-identical to the uninterrupted run
    report(fault='sigkill', seed=seed, at_message=j + 1, delay_s=round(delay, 3),
           data_lost=lost, in_flight_kept=in_flight_kept, recover_s=round(recover_s, 2))


_FLOOD = r'''
import json, sys
import rclpy
from elirl_msgs.msg import Demonstration
from ros_helpers import emit, wait_for_subscribers
from elirl_ros.node import qos
p, n, task_id = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
states, actions = json.loads(sys.argv[4]), json.loads(sys.argv[5])
rclpy.init()
node = rclpy.create_node(f'flood_{p}')
pub = node.create_publisher(Demonstration, 'demonstrations', qos.demonstrations_qos())
assert wait_for_subscribers(pub, 1, timeout=60), 'no learner subscription'
emit('ready')
sys.stdin.readline()                    # go: all publishers at once
for i in range(n):
    m = Demonstration()
    m.header.stamp.sec, m.header.stamp.nanosec = 100 + p, i
    m.task_id = task_id
    m.states, m.actions = states, actions
    pub.publish(m)
pub.wait_for_all_acked()
emit('sent', n=n)
sys.stdin.readline()
'''


def test_flood_beyond_the_queue_bound_counts_drops_and_learns_the_rest(small):
    path, tasks, _ = small
    messages = bag_messages(path)
    first = [m for m in messages if m[1].task_id == tasks[0].task_id][:2]   # desc + 1 demo
    states, actions = (np.asarray(a).tolist() for a in tasks[0].demos[0])
    n_pub, per = 4, 60
    with ros_context() as ctx, start_learner({'max_queued_messages': 4,
                                              'diagnostics_period': 0.2}) as learner:
        client = connect_fresh(ctx, 'flood_client')
        got = []
        client.node.create_subscription(Rejection, 'rejections', got.append,
                                        qos.rejections_qos())
        for kind, msg in first:
            client.send(kind, msg)
        pubs = [spawn_python(_FLOOD, p, per, tasks[0].task_id, json.dumps(states),
                             json.dumps(actions), name=f'flood{p}') for p in range(n_pub)]
        try:
            for pr in pubs:
                pr.wait_event('ready', timeout=90)
            t0 = time.monotonic()
            for pr in pubs:
                pr.send('go')
            for pr in pubs:
                pr.wait_event('sent', timeout=90)

            def settled():
                if not client.diags:
                    return None
                v, _ = client.diag_values()
                n = int(v['demonstrations_accepted']) + int(v['rejects.queue_overflow'])
                ok = (n == 1 + n_pub * per and v['queued_messages'] == '0'
                      and v['demonstrations_pending'] == '0' and v['busy_seconds'] == '0.0')
                return v if ok else None
            assert client.spin_until(settled, 120), client.diag_values()[0]
            settle_s = time.monotonic() - t0
            values = settled()
            dropped = int(values['rejects.queue_overflow'])
            accepted = int(values['demonstrations_accepted'])
            assert dropped >= 1 and accepted >= 2, values      # beyond the bound: drops
            assert client.spin_until(lambda: len(got) >= dropped, 30)
            assert len(got) == dropped
            assert all(r.reason == 'queue_overflow' and r.task_id == tasks[0].task_id
                       and r.source == Rejection.SOURCE_DEMONSTRATION for r in got)
            ids = {(r.source_header.stamp.sec, r.source_header.stamp.nanosec) for r in got}
            assert len(ids) == dropped and all(100 <= s < 100 + n_pub and n < per
                                               for s, n in ids)
            # every accepted demonstration is learned
            listing = client.list_tasks()
            n_demos = dict(zip(listing.task_ids, listing.num_demonstrations))
            assert n_demos[tasks[0].task_id] == accepted
            resp = client.reward(tasks[0].task_id)
            assert resp.found and resp.reward.num_demonstrations == accepted
            assert learner.proc.poll() is None
        finally:
            for pr in pubs:
                pr.stop()
            client.destroy()
    report(fault='flood', publishers=n_pub, sent=n_pub * per, accepted=accepted - 1,
           dropped=dropped, data_lost=n_pub * per - (accepted - 1) - dropped,
           recover_s=round(settle_s, 2))


def test_full_disk_is_an_error_retried_and_loses_nothing(small, tmp_path):
    """A learner whose knowledge base fills up (512 KiB tmpfs) learns on, says ERROR, recovers."""
    from test_kb_guard import _fill_disk, mounted_tmpfs
    from elirl_ros.engine import LearnerEngine
    path, tasks, _ = small
    messages = bag_messages(path)
    mine = [m for m in messages if m[1].task_id == tasks[0].task_id]      # desc + 3 demos
    kb = tmp_path / 'kb'
    with mounted_tmpfs(kb, size='512k') as ok:
        if not ok:
            pytest.skip('mount -t tmpfs not allowed here (the engine test injects ENOSPC)')
        with ros_context() as ctx, start_learner({'knowledge_base': str(kb),
                                                  'diagnostics_period': 0.2}):
            client = connect_fresh(ctx, 'disk_client')
            for kind, msg in mine[:2]:
                client.send(kind, msg)
            _fill_disk(kb)
            t0 = time.monotonic()
            client.send(*mine[2])                       # still learned and rewarded
            assert client.rewards[tasks[0].task_id].num_demonstrations == 2

            def level(want):
                def check():
                    if not client.diags:
                        return False
                    v, st = client.diag_values()
                    return st.level == bytes([want]) and (want == 0) == (v['save_error'] == '')
                return check
            assert client.spin_until(level(2), 30), client.diag_values()
            v, st = client.diag_values()
            assert 'No space left on device' in st.message and int(v['save_failures']) >= 1
            for p in kb.glob('.filler-*'):
                p.unlink()
            assert client.spin_until(level(0), 60), client.diag_values()   # retried, saved
            recover_s = time.monotonic() - t0
            client.destroy()
        back = LearnerEngine(engine_config(knowledge_base=str(kb)))
        assert back.reward(tasks[0].task_id).n_demos == 2
    report(fault='disk_full', data_lost=0, recover_s=round(recover_s, 2))
