"""
Load test of the learner node.

A burst of 1,000 demonstrations over 20 tasks from 4 publisher processes is
consumed completely (nothing dropped, counts match).

Real processes over DDS on loopback: the installed ``learner`` executable and
four ``python -c`` publishers, each owning 5 tasks (tiny ring MDPs from
``elirl_ros.bag.generate.chain_tasks``, so a fit takes milliseconds) and
publishing its descriptions (latched) and its 250 demonstrations as raw CDR
bytes as fast as it can, all four released at the same moment. The learner
coalesces what queued while it was fitting, which is what makes the burst
feasible. Checked: ``list_tasks`` (20 tasks, 50 demonstrations each, all with a
reward) and the ``/diagnostics`` counters (1,000 accepted, nothing buffered,
pending, queued or rejected).
"""

import json
import time

import pytest

from elirl_ros.bag import cdr
from elirl_ros.bag.generate import DEMO_TYPE, TASK_TYPE, chain_tasks
from elirl_ros.convert import demo_to_dict, task_spec_from_mdp, task_spec_to_dict
from elirl_ros.engine import DemoRecord

N_PUBLISHERS = 4
N_TASKS = 20
N_DEMOS = 50           # per task: 20 * 50 = 1000

_PUBLISHER = r'''
import json, sys
import rclpy
from elirl_msgs.msg import Demonstration, TaskDescription
from elirl_ros.node import qos
from ros_helpers import emit, wait_for_subscribers
data = json.load(open(sys.argv[1]))
rclpy.init()
node = rclpy.create_node('load_publisher_' + sys.argv[2])
tasks = node.create_publisher(TaskDescription, qos.TOPIC_TASKS, qos.tasks_qos())
demos = node.create_publisher(Demonstration, qos.TOPIC_DEMONSTRATIONS, qos.demonstrations_qos())
ok = wait_for_subscribers(tasks, 1, 60) and wait_for_subscribers(demos, 1, 60)
emit('ready', ok=ok)
sys.stdin.readline()            # 'go': all publishers start together
for hexdata in data['tasks']:
    tasks.publish(bytes.fromhex(hexdata))
for hexdata in data['demos']:
    demos.publish(bytes.fromhex(hexdata))
acked = demos.wait_for_all_acked() and tasks.wait_for_all_acked()
emit('sent', tasks=len(data['tasks']), demos=len(data['demos']), acked=acked)
sys.stdin.readline()            # stay alive (latched descriptions) until told
'''


def _payloads(tmp_path):
    """Write each publisher's raw CDR messages to a JSON file; return the paths."""
    tasks = chain_tasks(N_TASKS, n_demos=N_DEMOS, size=4, demo_len=8, seed=11)
    files = []
    for p in range(N_PUBLISHERS):
        mine = tasks[p::N_PUBLISHERS]
        data = {'tasks': [], 'demos': []}
        for t in mine:
            data['tasks'].append(cdr.serialize(
                task_spec_to_dict(task_spec_from_mdp(t.task_id, t.mdp)), TASK_TYPE).hex())
        for i in range(N_DEMOS):       # round-robin over this publisher's tasks
            for t in mine:
                s, a = t.demos[i]
                data['demos'].append(cdr.serialize(demo_to_dict(
                    DemoRecord(t.task_id, states=s, actions=a)), DEMO_TYPE).hex())
        path = tmp_path / f'pub{p}.json'
        path.write_text(json.dumps(data))
        files.append(path)
    return [t.task_id for t in tasks], files


def _diag_values(msg):
    for status in msg.status:
        if 'lifelong IRL' in status.name:
            return {kv.key: kv.value for kv in status.values}
    return None


@pytest.mark.slow
def test_burst_of_1000_demonstrations_from_4_publishers(tmp_path, ros_context):
    import rclpy
    import ros_helpers as h
    from diagnostic_msgs.msg import DiagnosticArray
    from elirl_msgs.srv import ListTasks
    from rclpy.executors import SingleThreadedExecutor

    from elirl_ros.node import qos

    task_ids, files = _payloads(tmp_path)
    node = rclpy.create_node('load_test', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    latest = {}
    node.create_subscription(DiagnosticArray, qos.TOPIC_DIAGNOSTICS,
                             lambda m: latest.update(_diag_values(m) or {}),
                             qos.diagnostics_qos())
    lister = node.create_client(ListTasks, qos.SERVICE_LIST_TASKS)

    def list_tasks():
        res = h.call_service(executor, lister, ListTasks.Request(), 30)
        assert res is not None, 'no response from list_tasks'
        return res

    with h.spawn_executable('learner', '--ros-args', '-p', 'diagnostics_period:=0.25',
                            name='learner') as learner:
        pubs = [h.spawn_python(_PUBLISHER, f, i, name=f'publisher{i}')
                for i, f in enumerate(files)]
        try:
            for p in pubs:
                assert p.wait_event('ready', timeout=90)['ok'], p.describe()
            t0 = time.monotonic()
            for p in pubs:
                p.send('go')
            sent = [p.wait_event('sent', timeout=120) for p in pubs]
            assert all(s['acked'] for s in sent)
            assert sum(s['demos'] for s in sent) == N_TASKS * N_DEMOS
            t_sent = time.monotonic() - t0
            deadline = time.monotonic() + 240
            while True:
                res = list_tasks()
                total = sum(res.num_demonstrations)
                if total >= N_TASKS * N_DEMOS or time.monotonic() > deadline:
                    break
                executor.spin_once(timeout_sec=0.2)
            t_done = time.monotonic() - t0
            assert sorted(res.task_ids) == sorted(task_ids)
            assert list(res.num_demonstrations) == [N_DEMOS] * N_TASKS, dict(
                zip(res.task_ids, res.num_demonstrations))
            assert all(res.has_reward)
            # diagnostics (published every 0.25 s) agree once the worker is idle
            ok = h.spin_until(executor, lambda: latest.get('demonstrations_accepted') == str(
                N_TASKS * N_DEMOS) and latest.get('queued_messages') == '0', timeout=30)
            assert ok, latest
            assert latest['tasks'] == str(N_TASKS)
            assert latest['tasks_with_reward'] == str(N_TASKS)
            assert latest['demonstrations_pending'] == '0'
            assert latest['demonstrations_buffered'] == '0'
            assert latest['rejected_total'] == '0', latest
            fits = int(latest['fits'])
            assert N_TASKS <= fits <= N_TASKS * N_DEMOS
            assert int(latest['version']) == res.version == fits
            print(f'\n1000 demonstrations / 20 tasks / 4 publishers: sent in {t_sent:.2f} s, '
                  f'all consumed after {t_done:.2f} s, {fits} fits (coalesced), '
                  f'{latest["batches"]} worker batches')
            assert learner.proc.poll() is None, learner.describe()
        finally:
            for p in pubs:
                p.stop()
    node.destroy_node()


@pytest.mark.slow
def test_bench_node_quick(tmp_path):
    """benchmarks/bench_node.py --quick runs end to end and prints its table."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import ros_helpers as h
    h.require_ros()
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / 'node.md'
    proc = subprocess.run(
        [sys.executable, str(repo / 'benchmarks' / 'bench_node.py'), '--quick',
         '--output', str(out), '--domain-id', os.environ['ROS_DOMAIN_ID']],
        cwd=repo, env=h.ros_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert proc.stdout.strip() == text.strip()
    assert '| chain (ring MDP) | 4 | 5 |' in text
    assert '| objectworld sample bag | 64 | 50 | 2 |' in text
    assert 'OPENBLAS_NUM_THREADS=1' in text
