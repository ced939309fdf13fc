"""
A crashed child is reported, never hidden (no ROS needed).

The node executables call :func:`elirl_ros.node._cli.report_crashes` first, so a
fatal signal prints every Python thread's stack to stderr; the test harness
(``ros_helpers.RosProcess``) notes a child that died of a fatal signal in
``ros_helpers.CRASHED``, and conftest fails the test during which it happened.
A learner was once seen to segfault during its shutdown under load in a test
that passed, because the test only stopped it.
"""

import signal
import sys

import pytest

import conftest
import ros_helpers

CRASHING_CHILD = r'''
import os, resource, signal, threading, time
from elirl_ros.node._cli import report_crashes

resource.setrlimit(resource.RLIMIT_CORE, (0, 0))   # a crash on purpose: no core file
report_crashes()
def busy_worker():
    time.sleep(60)
threading.Thread(target=busy_worker, name='busy_worker', daemon=True).start()
print('ready', flush=True)
time.sleep(0.2)
os.kill(os.getpid(), signal.SIGSEGV)
'''


def _wait_for_text(proc, text, timeout=30.0):
    assert ros_helpers.wait_until(lambda: text in proc.text, timeout=timeout), proc.describe()


def test_a_child_that_segfaults_is_noted_with_every_threads_python_stack():
    ros_helpers.CRASHED.clear()
    proc = ros_helpers.spawn_python(CRASHING_CHILD, name='crasher')
    _wait_for_text(proc, 'ready')
    rc = proc.wait(timeout=20.0)            # it dies by itself
    assert rc == -signal.SIGSEGV
    crashed = conftest._take_crashes()     # taken here, so this test itself passes
    assert len(crashed) == 1, crashed
    report = crashed[0]
    assert report.startswith('crasher died of SIGSEGV')
    assert 'Fatal Python error: Segmentation fault' in report
    assert 'busy_worker' in report          # every thread, not only the crashing one
    assert ros_helpers.CRASHED == []
    assert proc.stop() == -signal.SIGSEGV
    assert ros_helpers.CRASHED == []        # noted once


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_children_stopped_by_the_tests_signals_are_not_crashes(sig):
    ros_helpers.CRASHED.clear()
    # SIGINT's default action restored: a child of a background job (make soak
    # under nohup &) inherits SIGINT ignored, and Python then keeps it ignored
    code = ('import signal, time\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n'
            "print('ready', flush=True)\ntime.sleep(60)\n")
    proc = ros_helpers.spawn_python(code, name='sleeper')
    _wait_for_text(proc, 'ready')
    proc.proc.send_signal(sig)
    rc = proc.wait(timeout=20.0)
    assert rc != 0
    assert ros_helpers.CRASHED == []


def test_report_crashes_is_idempotent():
    code = ('import faulthandler\nfrom elirl_ros.node._cli import report_crashes\n'
            'report_crashes(); report_crashes()\nprint(faulthandler.is_enabled(), flush=True)\n')
    proc = ros_helpers.spawn_python(code, name='enabler')
    assert proc.finish(timeout=30.0) == 0, proc.describe()
    assert proc.text == ['True']


if __name__ == '__main__':
    sys.exit(pytest.main([__file__, '-q']))


def test_a_child_slow_to_stop_leaves_its_native_stacks():
    """``stop(stacks_after=...)``: gdb's stacks of a child still running after its SIGINT."""
    import shutil
    if shutil.which('gdb') is None:
        pytest.skip('gdb is not installed (apt install gdb)')
    code = ('import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n'
            "print('ready', flush=True)\ntime.sleep(60)\n")
    proc = ros_helpers.spawn_python(code, name='stubborn')
    _wait_for_text(proc, 'ready')
    assert proc.stop(timeout=10.0, stacks_after=1.0) == -signal.SIGTERM
    assert f'--- native stacks of {proc.proc.pid} ' in proc.stderr, proc.stderr
    assert 'still running 1 s after SIGINT' in proc.stderr and '#0 ' in proc.stderr
    assert 'time_sleep' in proc.stderr or 'nanosleep' in proc.stderr, proc.stderr
