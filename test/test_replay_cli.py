"""
``replay`` as a user drives it (issue 29 item 1): names, interruptions, damaged bags.

* the topics it waits on are printed as resolved (after ``--ros-args -r`` remapping);
* Ctrl-C (SIGINT) prints what was done so far and exits 130;
* a bag that was not closed is replayed as far as it goes, with the warning that
  ``bag info`` and ``bag learn`` print (not a cryptic MCAP error).

The exit codes when the learner accepts nothing are in ``test_rejections.py``.
"""

import json
import signal
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / 'bags' / 'objectworld_sample.mcap'

pytestmark = pytest.mark.ros


def _ros():
    import ros_helpers
    ros_helpers.require_ros()
    return ros_helpers


def _events(stdout):
    return [json.loads(line) for line in stdout.splitlines() if line.startswith('{')]


def test_replay_names_remapped_topics_as_resolved():
    h = _ros()
    proc = subprocess.run(
        [h.executable('replay'), str(SAMPLE), '--json', '--wait-timeout', '2',
         '--ros-args', '-r', 'tasks:=/robot1/tasks', '-r', 'demonstrations:=/robot1/demos'],
        env=h.ros_env(), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr + proc.stdout
    waiting = [e for e in _events(proc.stdout) if e['event'] == 'waiting']
    assert waiting and set(waiting[0]['topics']) == {'/robot1/tasks', '/robot1/demos'}
    assert "'/robot1/tasks'" in proc.stderr and "'/tasks'" not in proc.stderr


def test_ctrl_c_prints_the_counts_so_far():
    h = _ros()
    rp = h.spawn_executable('replay', SAMPLE, '--json', '--wait-timeout', '120', name='replay')
    with rp:
        rp.wait_event('waiting', timeout=90)       # no learner: it waits for subscribers
        rp.proc.send_signal(signal.SIGINT)
        rc = rp.finish(timeout=60)
    assert rc == 130, rp.describe()
    assert 'replay: interrupted after 0 of 80 messages sent: 0 rewarded, 0 rejected, ' \
           '0 timed out' in rp.stderr, rp.describe()


#: A child that runs replay's main with the signal race made certain: the 5th
#: spin_once finds the context shut down (as rclpy's signal thread does on SIGINT)
#: and fails as the wait-set build then does, with RCLError, before any
#: KeyboardInterrupt.
RACE = """
import sys
import rclpy
import rclpy.executors as executors
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
calls = [0]
real = executors.SingleThreadedExecutor.spin_once
def spin_once(self, timeout_sec=None):
    calls[0] += 1
    if calls[0] == 5:
        rclpy.shutdown()
        raise _rclpy.RCLError('failed to initialize wait set: the given context is not '
                              'valid, either rcl_init() was not called or rcl_shutdown() '
                              'was called.')
    return real(self, timeout_sec=timeout_sec)
executors.SingleThreadedExecutor.spin_once = spin_once
from elirl_ros.node.replay import main
sys.exit(main(['replay', sys.argv[1], '--wait-timeout', '60']))
"""


def test_a_signal_that_shuts_the_context_mid_call_is_an_interruption():
    """
    The race CI once hit: Ctrl-C while waiting for subscribers, the context shut first.

    rclpy's signal thread shut the context down between the executor's check and
    its wait-set build: ``RCLError`` instead of KeyboardInterrupt, and replay
    exited 1 with a traceback. It is an interruption: counts so far, exit 130.
    """
    import sys
    h = _ros()
    proc = subprocess.run([sys.executable, '-c', RACE, str(SAMPLE)], env=h.ros_env(),
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130, proc.stderr
    assert 'Traceback' not in proc.stderr, proc.stderr
    assert 'replay: interrupted after 0 of 80 messages sent' in proc.stderr, proc.stderr


def test_a_bag_that_was_not_closed_replays_as_far_as_it_goes(tmp_path):
    h = _ros()
    from elirl_ros.bag.generate import make_tasks, write_tasks_bag
    from elirl_ros.bag.mcap_io import BagReader, BagWriter
    closed = tmp_path / 'closed.mcap'
    write_tasks_bag(closed, make_tasks('objectworld_small', 2, n_demos=2, size=5, demo_len=8,
                                       seed=0), true_rewards=False)
    src = tmp_path / 'rec.mcap'                  # one chunk per message, as a recorder writes
    with BagReader(closed) as r, BagWriter(src, flush_every=1) as w:
        for name, t in r.topics.items():
            w.add_topic(name, t.type_name, t.qos)
        for m in r.messages():
            w.write(m.topic, m.data, m.log_time_ns)
    data = src.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 3 // 4])
    with BagReader(cut, recover=True) as r:
        n, warning = r.recovery.messages, r.recovery.warning(str(cut))
    with h.spawn_executable('learner', '--ros-args', '--log-level', 'error', name='learner'):
        proc = subprocess.run([h.executable('replay'), str(cut), '--json'], env=h.ros_env(),
                              cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    events = _events(proc.stdout)
    recovered = [e for e in events if e['event'] == 'recovered']
    assert recovered and recovered[0]['messages'] == n
    assert events[-1]['event'] == 'done' and events[-1]['sent'] == n
    assert 'RecordLengthLimitExceeded' not in proc.stderr
    plain = subprocess.run([h.executable('replay'), str(cut), '--wait-timeout', '1'],
                           env=h.ros_env(), cwd=REPO, capture_output=True, text=True,
                           timeout=120)
    assert warning in plain.stdout, plain.stdout + plain.stderr
