"""Process rules of the node executables: /diagnostics never go backwards; Ctrl-C handling."""

import threading
import time

from elirl_ros.node.diagnostics import Reporter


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
    Here the build is slowed so the two threads interleave every time (the
    learner's and the fitter's /diagnostics go through this Reporter).
    """
    published = []
    publisher = type('P', (), {'publish': lambda self, m: published.append(m.status[0])})()
    state = {'version': 0}

    def status(level=None):
        seen = state['version']       # what the snapshot says now ...
        time.sleep(0.002)             # ... and a preemption before it is published
        return seen

    reporter = Reporter(_Node(), publisher, status, _Array, threading.Lock())
    stop = threading.Event()

    def timer():
        while not stop.is_set():
            reporter.publish()

    t = threading.Thread(target=timer)
    t.start()
    try:
        for _ in range(100):          # the worker: one more reject, then its report
            state['version'] += 1
            reporter.publish(level=1)
    finally:
        stop.set()
        t.join()
    assert published == sorted(published), 'a report went out after a newer one'
    assert published[-1] == 100


def test_only_the_first_sigint_stops_and_sigint_is_ignored_at_exit():
    """
    The executables' Ctrl-C rule (node/_cli.py), in a child process.

    The first SIGINT raises KeyboardInterrupt, a second one is swallowed, and after
    ignore_sigint() a SIGINT is ignored also while the interpreter exits (Python
    would reset a function handler to the default action there: a late SIGINT from
    ``ros2 launch`` killed a cleanly stopped learner with exit code -2 in CI).
    """
    import subprocess
    import sys
    code = (
        'import os, signal, sys, threading, time\n'
        'from elirl_ros.node._cli import first_sigint_only, ignore_sigint\n'
        'flag = first_sigint_only()\n'
        'try:\n'
        '    os.kill(os.getpid(), signal.SIGINT); time.sleep(0.5)\n'
        '    sys.exit("no KeyboardInterrupt")\n'
        'except KeyboardInterrupt:\n'
        '    pass\n'
        'assert flag[0]\n'
        'os.kill(os.getpid(), signal.SIGINT); time.sleep(0.2)   # swallowed\n'
        'ignore_sigint()\n'
        'assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN\n'
        '# a late SIGINT while the interpreter finalises\n'
        'threading.Thread(target=lambda: (time.sleep(0.05),\n'
        '                 os.kill(os.getpid(), signal.SIGINT)), daemon=True).start()\n'
        'print("done", flush=True)\n'
        'time.sleep(0.02)\n')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60)
    assert (proc.returncode, proc.stdout.strip()) == (0, 'done'), (proc.returncode,
                                                                   proc.stderr)


def test_run_then_shut_down_keeps_the_safe_order_and_the_status():
    """
    The learner's and the fitter's shutdown: one sequence, in one order, whatever ends the spin.

    rclpy's signal thread must be down before anything is destroyed (a SIGTERM that
    reached it during ``destroy_node`` once crashed a fitter), and the node's work
    (a running fit, the save) must finish before the executor and the node go.
    """
    import signal

    import pytest
    from rclpy.executors import ExternalShutdownException

    from elirl_ros.node import _cli

    calls = []

    class _Executor:
        def shutdown(self, timeout_sec):
            calls.append('executor.shutdown')

    real_end, real_arm = _cli.end_ros_signal_handling, _cli._arm_watchdog
    _cli.end_ros_signal_handling = lambda: calls.append('end_ros_signal_handling')
    # (the real watchdog would end this test process 10 s later)
    _cli._arm_watchdog = lambda seconds: calls.append(f'watchdog {seconds:g}')
    old = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        for body, status in ((lambda: 3, 3), (lambda: (_ for _ in ()).throw(KeyboardInterrupt), 0),
                             (lambda: (_ for _ in ()).throw(ExternalShutdownException), 0)):
            calls.clear()
            flag = [False]
            assert _cli.run_then_shut_down(body, flag, _Executor(),
                                           stop=lambda: calls.append('stop'),
                                           destroy=lambda: calls.append('destroy'),
                                           stop_budget_s=30.0) == status
            assert flag == [True]
            assert calls == ['watchdog 40', 'end_ros_signal_handling', 'stop', 'watchdog 10',
                             'executor.shutdown', 'destroy']
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        # rclpy's signal thread shut the context down mid-call: RCLError, an interruption
        import rclpy
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        assert not rclpy.ok()                      # this process has no default context
        calls.clear()
        assert _cli.run_then_shut_down(
            lambda: (_ for _ in ()).throw(_rclpy.RCLError('the given context is not valid')),
            [False], _Executor(), stop=lambda: calls.append('stop'),
            destroy=lambda: calls.append('destroy')) == 0
        assert calls == ['watchdog 10', 'end_ros_signal_handling', 'stop', 'watchdog 10',
                         'executor.shutdown', 'destroy']
        real_ok = rclpy.ok
        rclpy.ok = lambda *a, **k: True            # the context up: a RuntimeError is a bug
        try:
            with pytest.raises(RuntimeError):
                _cli.run_then_shut_down(
                    lambda: (_ for _ in ()).throw(RuntimeError('a bug')), [False],
                    _Executor(), stop=lambda: None, destroy=lambda: None)
        finally:
            rclpy.ok = real_ok
        calls.clear()
        with pytest.raises(ValueError):            # other errors still propagate, after
            _cli.run_then_shut_down(lambda: int('x'), [False], _Executor(),   # the shutdown
                                    stop=lambda: calls.append('stop'),
                                    destroy=lambda: calls.append('destroy'))
        assert calls == ['watchdog 10', 'end_ros_signal_handling', 'stop', 'watchdog 10',
                         'executor.shutdown', 'destroy']
    finally:
        _cli.end_ros_signal_handling, _cli._arm_watchdog = real_end, real_arm
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])


def test_a_hung_shutdown_prints_every_stack_and_exits():
    """
    A teardown that never returns ends the process within the watchdog's grace, with stacks.

    In a child: ``run_then_shut_down`` whose ``destroy`` blocks for good (a middleware
    teardown that never returns). The process exits with status 1 about
    ``TEARDOWN_GRACE_S`` after ``stop`` returned, and stderr holds the blocked frame.
    """
    import subprocess
    import sys
    import time as _time

    from elirl_ros.node import _cli
    code = (
        'import threading\n'
        'from elirl_ros.node import _cli\n'
        'class Executor:\n'
        '    def shutdown(self, timeout_sec):\n'
        '        pass\n'
        'def destroy_that_hangs():\n'
        '    threading.Event().wait()\n'
        '_cli.run_then_shut_down(lambda: 0, [False], Executor(), stop=lambda: None,\n'
        '                        destroy=destroy_that_hangs, stop_budget_s=1.0)\n')
    t0 = _time.monotonic()
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60)
    took = _time.monotonic() - t0
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert 'destroy_that_hangs' in proc.stderr and 'Timeout' in proc.stderr, proc.stderr
    assert _cli.TEARDOWN_GRACE_S <= took < _cli.TEARDOWN_GRACE_S + 30, took


def test_the_startup_watchdog_ends_a_start_that_hangs_and_only_that():
    """
    ``startup_watchdog``: a block past its bound exits 1 with stacks; one that ends disarms it.

    The hang it bounds: Fast DDS waiting in native code on an unsized port file
    (test_shm_cleanup reproduces that against a real learner).
    """
    import subprocess
    import sys

    code = ('import sys, threading, time\nfrom elirl_ros.node import _cli\n'
            'def node_init_that_hangs():\n    threading.Event().wait()\n'
            "if sys.argv[1] == 'hang':\n"
            '    with _cli.startup_watchdog(0.5):\n        node_init_that_hangs()\n'
            "if sys.argv[1] == 'raise':\n"
            '    try:\n        with _cli.startup_watchdog(0.5):\n'
            "            raise ValueError('bad parameter')\n    except ValueError:\n        pass\n"
            "if sys.argv[1] == 'ok':\n    with _cli.startup_watchdog(0.5):\n        pass\n"
            "time.sleep(1.5)\nprint('still running', flush=True)\n")

    def run(how):
        return subprocess.run([sys.executable, '-c', code, how], capture_output=True,
                              text=True, timeout=60)

    hung = run('hang')
    assert hung.returncode == 1, (hung.returncode, hung.stderr)
    assert 'Timeout (0:00:00.500000)!' in hung.stderr, hung.stderr
    assert 'node_init_that_hangs' in hung.stderr and 'still running' not in hung.stdout
    for how in ('ok', 'raise'):
        done = run(how)
        assert done.returncode == 0 and done.stdout == 'still running\n', (how, done.stderr)
