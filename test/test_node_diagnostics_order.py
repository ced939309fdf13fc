"""The learner's /diagnostics reports never go backwards (timer and worker both report)."""

import threading
import time

from elirl_ros.node.learner import LearnerNode


class _Array:
    def __init__(self):
        self.header = type('H', (), {})()
        self.status = []


class _Clock:
    def now(self):
        return self

    def to_msg(self):
        return 0


class _Node:
    def get_clock(self):
        return _Clock()


def test_reports_go_out_in_the_order_they_were_built():
    """
    A report built from an older snapshot must not be published after a newer one.

    Seen in a soak run: the periodic timer built its report, was preempted, the
    worker published a report with one more reject, then the timer's older report
    went out, and a client reading the latest report saw the counters go back.
    Here the build is slowed so the two threads interleave every time.
    """
    learner = LearnerNode.__new__(LearnerNode)
    learner._pub_lock = threading.Lock()
    learner._diag_lock = threading.Lock()
    learner._msg = {'DiagnosticArray': _Array}
    learner.node = _Node()
    published = []
    learner.pub_diag = type('P', (), {'publish': lambda self, m: published.append(m.status[0])})()
    state = {'version': 0}

    def status(level=None):
        seen = state['version']       # what the snapshot says now ...
        time.sleep(0.002)             # ... and a preemption before it is published
        return seen

    learner.diagnostics_status = status
    stop = threading.Event()

    def timer():
        while not stop.is_set():
            learner._publish_diagnostics()

    t = threading.Thread(target=timer)
    t.start()
    try:
        for _ in range(100):          # the worker: one more reject, then its report
            state['version'] += 1
            learner._publish_diagnostics(level=1)
    finally:
        stop.set()
        t.join()
    assert published == sorted(published), 'a report went out after a newer one'
    assert published[-1] == 100
