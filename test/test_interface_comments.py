"""
The interface files' comments (msg_schemas/) say what the learner does.

``TaskReward.msg`` says that ``task_rewards`` carries the refit task's reward after each
update (not every task's), and ``GetTaskReward.srv`` what its ``message`` holds when a
reward is found and when it is not, and its ``configuration`` (``select_configuration``);
all are checked against the node's code, with a small engine and stand-ins for the rclpy
node (the messages are the built ones).
"""

import os
import re
import types

import pytest

from test_engine import config, feed, make_demo, make_spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCHEMAS = os.path.join(ROOT, 'msg_schemas')


def field_comment(relpath, field):
    """Return the comment of ``field`` in an interface file, its continuation lines joined."""
    with open(os.path.join(SCHEMAS, relpath), encoding='utf-8') as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        code, _, comment = line.partition('#')
        if code.split()[1:2] == [field]:
            out = [comment.strip()]
            for more in lines[i + 1:]:
                if not more.startswith(' ') or not more.strip().startswith('#'):
                    break
                out.append(more.strip()[1:].strip())
            return ' '.join(out)
    raise AssertionError(f'{relpath} has no field {field!r}')


def header_comment(relpath):
    """Return the comment lines that open an interface file, joined."""
    with open(os.path.join(SCHEMAS, relpath), encoding='utf-8') as f:
        lines = f.read().splitlines()
    out = []
    for line in lines:
        if not line.startswith('#'):
            break
        out.append(line[1:].strip())
    return ' '.join(out)


def test_field_comment_reader():
    text = field_comment('srv/GetTaskReward.srv', 'state_rewards')
    assert text.startswith('discrete tasks:') and text.endswith('empty for continuous tasks')


def _engine(n_tasks=3, **over):
    pytest.importorskip('elirl_ros.core.elirl')
    from elirl_ros.engine import LearnerEngine
    engine = LearnerEngine(config(hessian='covariance', **over))
    msgs = []
    for t in range(n_tasks):
        msgs += [make_spec(f't{t}', 100 + t), make_demo(f't{t}', 1000 + t)]
    feed(engine, msgs)
    return engine


class _Publisher:
    def __init__(self):
        self.sent = []

    def publish(self, msg):
        self.sent.append(msg)


class _Node:
    """The part of an rclpy node that :class:`Outputs` uses."""

    def __init__(self):
        self.publishers = []

    def create_publisher(self, *args):
        self.publishers.append(_Publisher())
        return self.publishers[-1]

    def get_clock(self):
        now = types.SimpleNamespace(nanoseconds=1, to_msg=lambda: None)
        return types.SimpleNamespace(now=lambda: now)


def test_task_reward_comment_says_only_the_refit_task_is_published():
    """After an update of one task, task_rewards gets that task's reward only."""
    pytest.importorskip('elirl_msgs.msg', reason='needs the built interfaces (make setup)')
    pytest.importorskip('nav_msgs.msg', reason='needs the ROS wheels')
    from elirl_ros.node.publishing import Outputs, build_snapshot
    comment = header_comment('msg/TaskReward.msg')
    assert 'refit task(s) only' in comment and 'after each update' in comment, comment
    assert 'every update of the task or of L' not in comment
    engine = _engine(3)
    out = Outputs(_Node(), pub_lock=None)
    out.publish_all(build_snapshot(engine, {}, ''), ['t1'], 'map')
    assert [m.task_id for m in out.pub_rewards.sent] == ['t1']      # 1 of 3 tasks
    assert len(out.pub_kb.sent) == 1 and out.pub_rewards.sent[0].version == engine.version


def test_get_task_reward_message_comment_is_what_the_service_answers():
    """A found reward's message names its base learner; an unknown task's says why not."""
    srv = pytest.importorskip('elirl_msgs.srv', reason='needs the built interfaces')
    pytest.importorskip('nav_msgs.msg', reason='needs the ROS wheels')
    from elirl_ros.node.learner import LearnerNode
    from elirl_ros.node.publishing import build_snapshot
    comment = field_comment('srv/GetTaskReward.srv', 'message')
    example = re.search(r'"([^"]+)"', comment).group(1)
    assert comment.startswith('found: how the reward was fitted') and 'not found: why not' \
        in comment, comment
    engine = _engine(1)
    node = types.SimpleNamespace(_snapshot=build_snapshot(engine, {}, ''),
                                 out=types.SimpleNamespace(now_ns=lambda: 1))

    def call(task_id):
        return LearnerNode._on_get_task_reward(node, srv.GetTaskReward.Request(task_id=task_id),
                                               srv.GetTaskReward.Response())
    found = call('t0')
    assert found.found and found.message == example            # the learner's default
    missing = call('nope')
    assert not missing.found and missing.message == "task 'nope' is unknown"


def test_get_task_reward_configuration_comment_is_what_the_service_answers():
    """``configuration``: the served configuration with selection on; empty off or not found."""
    srv = pytest.importorskip('elirl_msgs.srv', reason='needs the built interfaces')
    pytest.importorskip('nav_msgs.msg', reason='needs the ROS wheels')
    from elirl_ros.node.learner import LearnerNode
    from elirl_ros.node.publishing import build_snapshot
    comment = field_comment('srv/GetTaskReward.srv', 'configuration')
    assert comment.startswith('select_configuration on: the ELIRL configuration that serves '
                              'theta (a selection_grid name, or "single-task"'), comment
    assert comment.endswith('empty when it is off or not found'), comment

    def call(engine, task_id):
        node = types.SimpleNamespace(_snapshot=build_snapshot(engine, {}, ''),
                                     out=types.SimpleNamespace(now_ns=lambda: 1))
        return LearnerNode._on_get_task_reward(node, srv.GetTaskReward.Request(task_id=task_id),
                                               srv.GetTaskReward.Response())
    on = _engine(2, select_configuration=True, selection_grid='paper; k3: k=3')
    serving = on.stats()['selection']['serving']
    assert serving in ('paper', 'k3', 'single-task')
    assert call(on, 't0').configuration == serving
    assert call(on, 'nope').configuration == ''
    assert call(_engine(1), 't0').configuration == ''
