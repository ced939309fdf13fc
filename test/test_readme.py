"""
README.md's command blocks, executed (so the README cannot go stale).

Each test takes a block from the README by its section heading, runs it the way a
user would and checks its quoted output. Blocks that need a running learner get
one (the installed executable, in this test run's private ROS domain).
"""

import os
import re

import pytest

import ros_helpers

ROOT = ros_helpers.REPO_ROOT
README = os.path.join(ROOT, 'README.md')
TIMEOUT = 90.0


def section(heading):
    """Return the README text under ``heading`` (a full heading line) up to the next one."""
    text = open(README).read()
    start = text.index(heading + '\n')
    level = heading.split(' ')[0]
    rest = text[start + len(heading) + 1:]
    m = re.search(rf'^#{{1,{len(level)}}} ', rest, re.M)
    return rest[:m.start()] if m else rest


def blocks(heading, lang=None):
    """Return the fenced code blocks under a heading, optionally only those tagged ``lang``."""
    found = re.findall(r'^```(\w*)\n(.*?)^```', section(heading), re.M | re.S)
    return [body for tag, body in found if lang is None or tag == lang]


@pytest.mark.ros
@pytest.mark.slow
def test_python_publish_example_and_late_subscriber_example():
    ros_helpers.require_ros()
    publish, = blocks('### Sending tasks and demonstrations from Python', 'python')
    python_blocks = blocks('### Rewards a late subscriber can trust', 'python')
    late, = python_blocks
    with ros_helpers.spawn_executable('learner', name='learner') as learner:
        assert ros_helpers.wait_until(lambda: 'learner up' in learner.stderr, TIMEOUT), \
            learner.describe()
        pub = ros_helpers.spawn_python(publish, name='README publish example')
        assert pub.finish(TIMEOUT) == 0, pub.describe()
        line = ("update: task 'two-states', 1 demos, fit + ELIRL update ")
        assert ros_helpers.wait_until(lambda: line in learner.stderr, TIMEOUT), \
            learner.describe()
        assert re.search(r"fit \+ ELIRL update [0-9.]+ s, version 1, 1 tasks", learner.stderr)
        sub = ros_helpers.spawn_python(late, name='README late subscriber example')
        assert sub.finish(TIMEOUT) == 0, sub.describe()
        assert sub.text == ['version 1 tasks 1'], sub.describe()
