"""
The learner's ``reoptimize`` action (issue 29 item 4): feedback, result and cancel.

A learner node runs in this process (its engine fed directly: four tasks), so a
test can slow its re-encode down (a sleep in the progress callback) and cancel
mid-way; clients are an rclpy ``ActionClient`` here and the real ``ros2 action``
(``list -t``, ``info``, ``send_goal --feedback``, and Ctrl-C to ``send_goal``,
which cancels the goal) in child processes. A cancelled goal leaves the learner
exactly as before: version, codes and thetas.

``ros2 action list`` has no ``--no-daemon``: it asks the ros2 daemon, whose first
answer after the start can be empty (cold daemon), so it is polled.
"""

import os
import re
import signal
import threading
import time

import numpy as np
import pytest

import ros_helpers
from ros_helpers import require_ros, ros2_until, run_ros2, spawn_ros2, wait_until

rclpy = require_ros()

from test_engine import stream  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NS = '/act'
ACTION = f'{NS}/reoptimize'
TYPE = 'elirl_msgs/action/Reoptimize'
TIMEOUT = 90.0
N_TASKS = 4


@pytest.fixture(scope='module')
def learner():
    """Yield an in-process learner under /act with four fitted tasks, spun by three threads."""
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter

    from elirl_ros.engine import TaskSpec
    from elirl_ros.node.learner import LearnerNode
    with ros_helpers.ros_context() as ctx:
        node = LearnerNode(context=ctx, namespace=NS, parameter_overrides=[
            Parameter('k', value=2), Parameter('mu', value=0.1), Parameter('lam', value=1e-2)])
        eng = node.engine
        for m in stream(n_tasks=N_TASKS):          # the worker is idle: feed the engine
            (eng.submit_task if isinstance(m, TaskSpec) else eng.submit_demo)(m)
            eng.step()
        node._commit(updated=())
        ex = MultiThreadedExecutor(num_threads=3, context=ctx)
        ex.add_node(node.node)
        spinner = threading.Thread(target=ex.spin, daemon=True)
        spinner.start()
        node.delay = 0.0                            # seconds per task (the cancel tests)
        real = eng.reoptimize

        def slowed(progress=None):
            def step(done, total):
                time.sleep(node.delay)
                if progress is not None:
                    progress(done, total)
            return real(step)
        eng.reoptimize = slowed
        try:
            yield node
        finally:
            node.shutdown(10.0)
            ex.shutdown(timeout_sec=2.0)
            node.destroy()


def _state(node):
    return node.engine.version, {r.task_id: r.theta.copy() for r in node.engine.rewards()}


@pytest.fixture
def client(learner):
    from elirl_msgs.action import Reoptimize
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    ctx = learner.node.context
    node = rclpy.create_node('action_test_client', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ac = ActionClient(node, Reoptimize, ACTION)
    assert ac.wait_for_server(timeout_sec=TIMEOUT)
    yield ac, ex, Reoptimize
    ac.destroy()
    ex.shutdown()
    node.destroy_node()


def _until(ex, future, timeout=TIMEOUT):
    ex.spin_until_future_complete(future, timeout_sec=timeout)
    assert future.done(), 'no answer in time'
    return future.result()


def test_goal_reports_every_task_and_succeeds(learner, client, capfd):
    from action_msgs.msg import GoalStatus
    ac, ex, Reoptimize = client
    learner.delay = 0.0
    before = learner.engine.version
    feedback = []
    handle = _until(ex, ac.send_goal_async(Reoptimize.Goal(),
                                           lambda fb: feedback.append(fb.feedback)))
    assert handle.accepted
    res = _until(ex, handle.get_result_async())
    assert res.status == GoalStatus.STATUS_SUCCEEDED
    assert res.result.success and res.result.tasks_reencoded == N_TASKS
    assert res.result.version == before + 1 == learner.snapshot.version
    assert res.result.message == (f're-encoded {N_TASKS} tasks against the current L; '
                                  f'version {before + 1}')
    # the first and the last task always, in order, of the right total
    assert [(f.tasks_done, f.tasks_total) for f in feedback][-1] == (N_TASKS, N_TASKS)
    assert (feedback[0].tasks_done, feedback[0].tasks_total) == (1, N_TASKS)
    # the INFO line (rcutils writes to fd 2)
    assert re.search(rf'reoptimize: re-encoded {N_TASKS} tasks against the current L in '
                     rf'[0-9.]+ s; version {before + 1} not saved \(persistence is off',
                     capfd.readouterr().err)


def test_cancelled_goal_changes_nothing(learner, client, capfd):
    from action_msgs.msg import GoalStatus
    ac, ex, Reoptimize = client
    learner.delay = 0.5
    version, thetas = _state(learner)
    feedback = []
    handle = _until(ex, ac.send_goal_async(Reoptimize.Goal(), feedback.append))
    assert handle.accepted
    t0 = time.monotonic()
    while not feedback and time.monotonic() - t0 < TIMEOUT:
        ex.spin_once(timeout_sec=0.05)
    assert feedback, 'no feedback'
    _until(ex, handle.cancel_goal_async())
    res = _until(ex, handle.get_result_async())
    learner.delay = 0.0
    assert res.status == GoalStatus.STATUS_CANCELED, res
    assert not res.result.success and res.result.tasks_reencoded == 0
    assert res.result.version == version
    assert res.result.message == f'cancelled: nothing changed (version {version})'
    v2, t2 = _state(learner)
    assert v2 == version and t2.keys() == thetas.keys()
    assert all(np.array_equal(t2[k], thetas[k]) for k in thetas)
    assert learner.snapshot.version == version
    assert re.search(rf'reoptimize cancelled after [0-9.]+ s; nothing changed \(version '
                     rf'{version}\)', capfd.readouterr().err)


def test_a_lost_early_status_is_republished_with_the_next_feedback(learner, client):
    """
    A client that lost ACCEPTED and EXECUTING learns the goal runs from the feedback's status.

    rclpy's client drops a status that arrives before its goal response (the race of
    ros2/rclcpp#2782); that is what failed CI once: ``ros2 action send_goal`` kept the
    goal UNKNOWN and did not cancel on Ctrl-C. Here the loss is made certain (the goal
    handle's status is reset after the first feedback); without the learner's
    republished status it would stay UNKNOWN until the result.
    """
    from action_msgs.msg import GoalStatus
    ac, ex, Reoptimize = client
    learner.delay = 0.3
    feedback = []
    handle = _until(ex, ac.send_goal_async(Reoptimize.Goal(), feedback.append))
    result = handle.get_result_async()
    t0 = time.monotonic()
    while not feedback and time.monotonic() - t0 < TIMEOUT:
        ex.spin_once(timeout_sec=0.05)
    assert feedback and not result.done()
    handle._status = GoalStatus.STATUS_UNKNOWN     # the race's outcome, made certain
    seen = []
    while not result.done() and time.monotonic() - t0 < TIMEOUT:
        ex.spin_once(timeout_sec=0.05)
        if not result.done():
            seen.append(handle.status)
    learner.delay = 0.0
    assert result.done() and result.result().status == GoalStatus.STATUS_SUCCEEDED
    assert GoalStatus.STATUS_EXECUTING in seen, seen


def test_ros2_action_list_info_and_send_goal_with_feedback(learner):
    ros_helpers.require_ros2()
    learner.delay = 0.0
    # the daemon's first answer may be empty (cold): poll
    listed = ros2_until(lambda p: f'{ACTION} [{TYPE}]' in p.stdout, 'action', 'list', '-t',
                        timeout=TIMEOUT).stdout
    assert f'{ACTION} [{TYPE}]' in listed, listed
    info = ros2_until(lambda p: 'Action servers: 1' in p.stdout, 'action', 'info', '-t', ACTION,
                      timeout=TIMEOUT).stdout
    # Jazzy's ros2action prints a namespaced server as '/'.join(namespace) + name
    # ('//a/c/telirl_learner' for /act/elirl_learner): check the name and the type only
    assert re.search(rf'^    \S*elirl_learner \[{TYPE}\]$', info, re.M), info
    before = learner.engine.version
    out = run_ros2('action', 'send_goal', '--feedback', ACTION, TYPE, '{}',
                   timeout=TIMEOUT).stdout
    assert f'tasks_done: {N_TASKS}\ntasks_total: {N_TASKS}' in out, out
    assert 'success: true' in out and f'tasks_reencoded: {N_TASKS}' in out, out
    assert f'version: {before + 1}' in out, out
    assert 'Goal finished with status: SUCCEEDED' in out, out


def test_ctrl_c_to_ros2_action_send_goal_cancels_and_changes_nothing(learner):
    ros_helpers.require_ros2()
    learner.delay = 1.0
    version, thetas = _state(learner)
    proc = spawn_ros2('action', 'send_goal', '--feedback', ACTION, TYPE, '{}')
    with proc:
        # send_goal cancels on Ctrl-C only once the goal's status (a separate topic)
        # says it executes; a status that reached it before the goal response was
        # dropped (ros2/rclcpp#2782), and the learner publishes the status again with
        # every feedback: two feedbacks after 'Goal accepted' (the response taken) are
        # a second, and a status, after it
        def after_accept():
            text = proc.text
            i = next((j for j, ln in enumerate(text) if ln.startswith('Goal accepted')), None)
            return i is not None and sum('tasks_done' in ln for ln in text[i:]) >= 2
        assert wait_until(after_accept, TIMEOUT), proc.describe()
        os.killpg(proc.proc.pid, signal.SIGINT)       # a terminal's Ctrl-C
        proc.wait(TIMEOUT)
    learner.delay = 0.0
    # Jazzy's send_goal sends the cancel request on Ctrl-C, but rclpy's SIGINT handler
    # has shut its context down, so it never sees the answer: it prints 'Exception
    # while canceling goal: None' and exits 1. The learner did cancel: had the goal
    # run on, the version would be one more once the learner is idle.
    assert 'Canceling goal...' in '\n'.join(proc.text), proc.describe()
    assert wait_until(lambda: learner.wait_idle(0.1), TIMEOUT)
    v2, t2 = _state(learner)
    assert v2 == version, proc.describe() and all(np.array_equal(t2[k], thetas[k]) for k in thetas)
