"""Reported rejects and fail-fast replay (issue 12 item 2)."""

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from elirl_ros.engine import DemoRecord, EngineConfig, LearnerEngine, TaskSpec

REPO = Path(__file__).resolve().parents[1]
S, A, D = 6, 2, 3


def make_spec(task_id, seed, d=D):
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 3
    P /= P.sum(axis=2, keepdims=True)
    s, a, s2 = np.nonzero(P)
    F = np.hstack([rng.normal(size=(S, d - 1)), np.ones((S, 1))])
    return TaskSpec(task_id=task_id, group_id='', kind=0, num_states=S, num_actions=A,
                    feature_dim=d, features=F.reshape(-1), transition_rows=s * A + a,
                    transition_cols=s2, transition_probs=P[s, a, s2], discount=0.9)


def make_demo(task_id, stamp, states=None):
    rng = np.random.default_rng(stamp)
    states = rng.integers(0, S, 5) if states is None else np.asarray(states)
    return DemoRecord(task_id=task_id, states=states, actions=rng.integers(0, A, len(states)),
                      stamp_ns=stamp)


def test_engine_reports_every_reject_once_with_its_identity():
    eng = LearnerEngine(EngineConfig(k=2, max_buffered_demos=1, hessian='exact'))
    eng.submit_task(make_spec('a', 1))
    eng.submit_task(make_spec('b', 2, d=4))                      # group_dim_mismatch
    eng.submit_demo(make_demo('a', 11, states=[0, S + 3]))       # invalid_demo
    eng.submit_demo(make_demo('u', 12))                          # buffered
    eng.submit_demo(make_demo('u', 13))                          # pushes 12 out
    got = eng.take_rejections()
    assert got[0][:3] == ('task', 'b', 'group_dim_mismatch') and got[0].stamp_ns == 0
    assert got[0].message.startswith("task 'b' has feature_dim=4 but group '' has feature_dim=3")
    assert got[1:] == [like('demonstration', 'a', 'invalid_demo', 11),
                       like('demonstration', 'u', 'buffer_overflow', 12)]
    assert eng.take_rejections() == []
    assert eng.stats()['rejected_total'] == 3


class like:
    """Equal to a Rejection with these fields (any message)."""

    def __init__(self, source, task_id, reason, stamp_ns):
        self.key = (source, task_id, reason, stamp_ns)

    def __eq__(self, other):
        return (other.source, other.task_id, other.reason, other.stamp_ns) == self.key

    def __repr__(self):
        return f'Rejection{self.key}'


def test_engine_reports_failed_fits_per_demonstration():
    class Failing:
        def fit(self, task, demos, init=None):
            raise RuntimeError('boom')

    eng = LearnerEngine(EngineConfig(k=2), base_learner=Failing())
    eng.submit_task(make_spec('a', 1))
    eng.submit_demo(make_demo('a', 21))
    eng.submit_demo(make_demo('a', 22))
    assert eng.take_rejections() == []
    assert eng.step() == []
    got = eng.take_rejections()
    assert got == [like('demonstration', 'a', 'fit_failed', 21),
                   like('demonstration', 'a', 'fit_failed', 22)]
    assert 'RuntimeError: boom' in got[0].message


# ------------------------------------------------------------------ ROS

def _ros():
    import ros_helpers
    ros_helpers.require_ros()
    return ros_helpers


def _run(h, name, *args, timeout=300):
    return subprocess.run([h.executable(name), *map(str, args)], env=h.ros_env(), cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def _highway_into_an_objectworld_learner(tmp_path, n_tasks, *replay_args, returncode=0):
    """
    Replay Objectworld tasks into a fresh learner, then the Highway sample bag.

    ``n_tasks`` tasks of 2 demonstrations each, then the Highway bag with
    ``replay_args``, which must exit with ``returncode``; return the second
    replay's JSON events (the last is its 'done' summary).
    """
    h = _ros()
    from elirl_ros.bag.generate import make_tasks
    from elirl_ros.offline.generate import write_tasks_bag
    ow = tmp_path / 'ow.mcap'
    write_tasks_bag(ow, make_tasks('objectworld_small', n_tasks, n_demos=2, size=5,
                                   demo_len=8, seed=0))
    with h.spawn_executable('learner', '--ros-args', '--log-level', 'error', name='learner'):
        first = _run(h, 'replay', ow, '--json')
        assert first.returncode == 0, first.stderr + first.stdout
        done = json.loads(first.stdout.splitlines()[-1])
        assert (done['rewarded'], done['rejected'], done['timed_out']) == (2 * n_tasks, 0, 0)
        proc = _run(h, 'replay', REPO / 'bags' / 'highway_sample.mcap', '--json',
                    *replay_args)
    assert proc.returncode == returncode, proc.stderr + proc.stdout
    if returncode:
        assert 'the learner accepted none of the 36 messages sent' in proc.stderr
    events = [json.loads(line) for line in proc.stdout.splitlines()]
    assert events[-1]['event'] == 'done'
    return events


@pytest.mark.ros
def test_replay_of_rejected_tasks_finishes_fast_and_reports(tmp_path):
    """
    The README's sequence: an Objectworld learner, then the Highway sample bag.

    Every Highway description is rejected (group_dim_mismatch: d = 72 against the
    group's 21), so none of its 32 demonstrations is fitted: replay must say so at
    once instead of waiting --reward-timeout per demonstration, and count them; it
    exits 1, since the learner took nothing of what it sent.
    """
    t0 = time.monotonic()
    events = _highway_into_an_objectworld_learner(tmp_path, 2, '--reward-timeout', '120',
                                                  returncode=1)
    elapsed = time.monotonic() - t0
    done = events[-1]
    assert (done['sent'], done['rewarded'], done['rejected'], done['timed_out']) == \
        (36, 0, 36, 0)
    rejected = [e for e in events if e['event'] == 'rejected']
    assert len(rejected) == 4 and all(e['reason'] == 'group_dim_mismatch' for e in rejected)
    assert all(e['source'] == 'task description' for e in rejected)
    assert "has feature_dim=72 but group '' has feature_dim=21" in rejected[0]['message']
    assert elapsed < 60, elapsed        # was 32 x 120 s


_CLIENT = r'''
import sys
import rclpy
from elirl_msgs.msg import Demonstration, Rejection
from ros_helpers import emit, sample_demonstration, spin_until, wait_for_subscribers
from elirl_ros.node import qos
rclpy.init()
node = rclpy.create_node('rejection_client')
got = []
node.create_subscription(Rejection, 'rejections', got.append, qos.rejections_qos())
pub = node.create_publisher(Demonstration, 'demonstrations', qos.demonstrations_qos())
assert wait_for_subscribers(pub, 1, timeout=60)
assert spin_until(node, lambda: node.count_publishers('rejections') >= 1, timeout=60)
bad = sample_demonstration(0)
bad.task_id = ''
bad.header.stamp.sec, bad.header.stamp.nanosec = 42, 7
bad.header.frame_id = 'mine'
pub.publish(bad)
assert spin_until(node, lambda: got, timeout=60), 'no rejection'
r = got[0]
emit('rejection', source=int(r.source), task_id=r.task_id, reason=r.reason,
     message=r.message, sec=int(r.source_header.stamp.sec),
     nanosec=int(r.source_header.stamp.nanosec), frame_id=r.source_header.frame_id)
'''


@pytest.mark.ros
def test_any_client_can_match_its_rejected_message(tmp_path):
    h = _ros()
    with h.spawn_executable('learner', '--ros-args', '--log-level', 'error', name='learner'):
        with h.spawn_python(_CLIENT, name='client') as c:
            ev = c.wait_event('rejection', timeout=90)
    assert (ev['source'], ev['task_id'], ev['reason']) == (1, '', 'empty_task_id')
    assert (ev['sec'], ev['nanosec'], ev['frame_id']) == (42, 7, 'mine')


@pytest.mark.ros
def test_replay_without_waiting_still_counts_rejections(tmp_path):
    """``--no-wait-for-rewards`` does not wait, but its summary still counts what was rejected."""
    events = _highway_into_an_objectworld_learner(tmp_path, 1, '--no-wait-for-rewards')
    done = events[-1]
    # The 4 descriptions are rejected (group_dim_mismatch); their 32 demonstrations
    # are only buffered by the learner, which is no reject of its own.
    assert (done['sent'], done['rewarded'], done['rejected'], done['timed_out']) == \
        (36, 0, 4, 0)
    rejected = [e for e in events if e['event'] == 'rejected']
    assert all(e['reason'] == 'group_dim_mismatch' for e in rejected)


_FIT_CLIENT = r'''
import rclpy
from elirl_msgs.msg import Rejection, TaskDescription, TaskFit
from ros_helpers import emit, spin_until, wait_for_subscribers
from elirl_ros.convert import fill_task_fit
from elirl_ros.engine import EngineConfig
from elirl_ros.engine.fits import FitRecord, base_learner_name
from elirl_ros.node import qos
import numpy as np
rclpy.init()
node = rclpy.create_node('fit_client')
got = []
node.create_subscription(Rejection, 'rejections', got.append, qos.rejections_qos())
pub = node.create_publisher(TaskFit, 'task_fits', qos.task_fits_qos())
assert wait_for_subscribers(pub, 1, timeout=60)
assert spin_until(node, lambda: node.count_publishers('rejections') >= 1, timeout=60)
d = 3
bad = FitRecord(task_id='unknown_task', group_id='', base_learner='MaxEntIRL(hessian=covariance)',
                alpha=np.zeros(d), hessian=np.eye(d).reshape(-1), n_demos=1, nll=0.0,
                converged=True, fitter_id='/fit_client', task_digest='0' * 64)
msg = fill_task_fit(TaskFit(), bad)
msg.task_id = ''
msg.header.stamp.sec, msg.header.stamp.nanosec = 43, 9
pub.publish(msg)
assert spin_until(node, lambda: got, timeout=60), 'no rejection'
r = got[0]
emit('rejection', source=int(r.source), fit_source=int(Rejection.SOURCE_FIT),
     task_id=r.task_id, reason=r.reason, sec=int(r.source_header.stamp.sec),
     nanosec=int(r.source_header.stamp.nanosec))
'''


@pytest.mark.ros
def test_a_rejected_fit_is_reported_as_a_fit():
    h = _ros()
    with h.spawn_executable('learner', '--ros-args', '--log-level', 'error', name='learner'):
        with h.spawn_python(_FIT_CLIENT, name='fit_client') as c:
            ev = c.wait_event('rejection', timeout=90)
    assert ev['fit_source'] == 2
    assert (ev['source'], ev['task_id'], ev['reason']) == (2, '', 'empty_task_id')
    assert (ev['sec'], ev['nanosec']) == (43, 9)


def test_rejections_topic_in_the_interface_table():
    from elirl_ros import interfaces
    from elirl_ros.node import qos
    t = interfaces.TOPICS['rejections']
    assert (t.name, t.type, t.qos) == ('rejections', 'elirl_msgs/msg/Rejection',
                                       interfaces.Qos('volatile', 1000))
    assert 'rejections' in interfaces.NODE_TOPICS
    assert qos.TOPIC_REJECTIONS == 'rejections' and qos.REJECTIONS_DEPTH == 1000
    assert qos.bag_profile('/robot1/rejections').reliability == 'reliable'
