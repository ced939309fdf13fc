"""
Helpers shared by the node executables: output, crash reports, Ctrl-C, shutdown order.

No ROS import at module level (rclpy is imported where a helper needs it).
"""

import contextlib
import faulthandler
import json
import signal
import sys
from typing import Callable, Iterator, List, Mapping, Optional


def event_printer(json_lines: bool) -> Callable[..., None]:
    """
    Return ``say(event, text, **fields)``, the executables' one output channel.

    With ``json_lines`` every call prints one JSON object ``{"event": event,
    **fields}``; otherwise it prints ``text`` (nothing when ``text`` is None or
    empty). Lines are flushed at once, so a parent process can follow them.
    """
    def say(event: str, text: Optional[str], **fields) -> None:
        if json_lines:
            print(json.dumps({'event': event, **fields}), flush=True)
        elif text:
            print(text, flush=True)
    return say


def report_crashes() -> None:
    """
    Print every Python thread's stack to stderr if the process dies of a fatal signal.

    Call first in an executable's ``main``. A segfault in the middleware (seen
    once in a learner during shutdown under load) then says which Python code
    each thread was running (:mod:`faulthandler`: SIGSEGV, SIGFPE, SIGABRT,
    SIGBUS, SIGILL); the process still dies of the signal (exit code -11 for a
    segfault, a core dump where the core limit allows it). ``kill -USR1 <pid>``
    prints the same stacks at any time and the process goes on: where a hung
    executable is waiting.
    """
    if not faulthandler.is_enabled():
        faulthandler.enable(file=sys.stderr, all_threads=True)
    # ``kill -USR1 <pid>``: every thread's stack now, the process goes on (a hang)
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)


def end_ros_signal_handling() -> None:
    """
    Take down rclpy's signal handling; call first when an executable starts its shutdown.

    ``rclpy.init`` starts a thread that, on SIGINT or SIGTERM, triggers the guard
    condition of every executor. A signal that arrives while the executable
    destroys its executor and node (``ros2 launch`` and the tests send SIGTERM
    when a clean shutdown takes longer than their grace period) had that thread
    trigger a guard condition being destroyed: a fitter died of SIGSEGV in
    ``rcl_trigger_guard_condition`` while its main thread was in
    ``Node.destroy_node`` (make soak, under load). Uninstalling the handlers
    joins that thread first. From then on a SIGTERM is ignored, as rclpy's
    handler did at this point (it only shut the context down); SIGINT stays
    with :func:`first_sigint_only`'s handler, and SIGKILL stops the process.
    """
    try:
        from rclpy.signals import uninstall_signal_handlers
    except ImportError:                 # no rclpy: no handlers to take down
        pass
    else:
        uninstall_signal_handlers()     # a no-op when they are not installed
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


#: seconds an executable may take to start: ``rclpy.init`` and creating its node
#: (the DDS participant), normally well under a second (:func:`startup_watchdog`)
STARTUP_TIMEOUT_S = 60.0


@contextlib.contextmanager
def startup_watchdog(seconds: float = STARTUP_TIMEOUT_S) -> Iterator[None]:
    """
    Bound an executable's start: past ``seconds``, print every stack and exit 1.

    Wrap ``rclpy.init`` and the node's creation. Fast DDS 2.14 waits for good,
    in native code, when the shared-memory port its new participant opens is a
    file that a killed process created and never sized (``/dev/shm/fastrtps_port
    <N>``, 0 bytes): ``Node.__init__`` never returns, Python's signal handlers
    never run, and the process ignores SIGINT and SIGTERM and prints nothing
    (seen on the development machine; reproduced with a 0-byte port file). The
    watchdog (:func:`faulthandler.dump_traceback_later`, a native
    thread) then prints ``Timeout (0:01:00)!`` and the stacks, the main thread's
    ending in ``rclpy/node.py ... __init__``, and exits with status 1; docs/persistence.md
    says how to clean such files. Cancelled when the block
    ends, by return or exception.
    """
    _arm_watchdog(seconds)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


#: seconds the middleware teardown and the interpreter's exit may take once the
#: node's own work is done (:func:`run_then_shut_down`); ``ros2 launch`` escalates
#: to SIGTERM 5 s after its SIGINT (ignored by then) and to SIGKILL 10 s later
TEARDOWN_GRACE_S = 10.0


def shut_down_under_us(exc: BaseException) -> bool:
    """
    Say whether ``exc`` is rclpy's context shut down under a running call (a signal's race).

    On SIGINT or SIGTERM rclpy's signal thread shuts the default context down. The
    executor checks the context before it builds a wait set and raises
    ``ExternalShutdownException`` when it is down, but a signal between that check
    and the build makes the build fail with ``RCLError`` ("the given context is not
    valid", a ``RuntimeError``) instead, before Python has raised the
    KeyboardInterrupt. Seen in CI: ``replay`` interrupted while it waited for
    subscribers exited 1 with that traceback instead of 130. Any ``RuntimeError``
    once the context is down is that interruption.

    Parameters
    ----------
    exc : BaseException
        What the call raised.

    Returns
    -------
    bool
        True when ``exc`` is a ``RuntimeError`` and ``rclpy.ok()`` is False.

    """
    import rclpy
    return isinstance(exc, RuntimeError) and not rclpy.ok()


def run_then_shut_down(body: Callable[[], int], interrupted: List[bool], executor,
                       stop: Callable[[], object], destroy: Callable[[], object],
                       stop_budget_s: Optional[float] = None) -> int:
    """
    Run ``body()`` (the executor's spin), then shut a node down in the one safe order.

    Ctrl-C, SIGTERM and an external ``rclpy`` shutdown end ``body`` quietly (also
    when the shutdown surfaces as an ``RCLError``: :func:`shut_down_under_us`); its
    return value is the exit status (0 when it was interrupted). The order, the same
    for every long-running executable: SIGINT ignored from now on (``interrupted``,
    from :func:`first_sigint_only`), rclpy's signal thread taken down
    (:func:`end_ros_signal_handling`) before anything is destroyed, ``stop()`` (the
    node finishes its work: a running fit, a save), the executor, ``destroy()`` (the
    node), the context, and SIGINT ignored until the interpreter has exited
    (:func:`ignore_sigint`).

    Parameters
    ----------
    body : callable returning int
        Typically ``lambda: executor.spin() or 0``.
    interrupted : list of bool
        The flag :func:`first_sigint_only` returned.
    executor : rclpy.executors.Executor
        The executor ``body`` spins.
    stop, destroy : callable
        Finish the node's work; destroy its rclpy node.
    stop_budget_s : float, optional
        How long ``stop`` may take (the learner's ``--shutdown-timeout``).

    A shutdown cannot hang for good: a watchdog (:func:`faulthandler.dump_traceback_later`)
    is armed for ``stop_budget_s`` plus :data:`TEARDOWN_GRACE_S` when the shutdown
    starts, and re-armed for :data:`TEARDOWN_GRACE_S` once ``stop`` has returned
    (the knowledge base is saved by then). It stays armed through the interpreter's
    exit; if it fires, the process prints every thread's stack to stderr and exits
    with status 1. (Seen in CI: a learner of ``multi_robot.launch.py`` stopped by
    Ctrl-C hung in rclpy's ``destroy_node``, inside the middleware's teardown, after
    its work was saved; a start that hangs is :func:`startup_watchdog`'s.)

    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    status = 0
    try:
        status = body()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError as exc:
        if not shut_down_under_us(exc):
            raise
    finally:
        interrupted[0] = True
        _arm_watchdog((stop_budget_s or 0.0) + TEARDOWN_GRACE_S)
        end_ros_signal_handling()
        stop()
        _arm_watchdog(TEARDOWN_GRACE_S)
        executor.shutdown(timeout_sec=1.0)
        destroy()
        rclpy.try_shutdown()
        ignore_sigint()
    return status


def _arm_watchdog(seconds: float) -> None:
    """(Re-)arm the watchdog of :func:`startup_watchdog` and :func:`run_then_shut_down`."""
    sys.stderr.flush()
    faulthandler.dump_traceback_later(seconds, exit=True, file=sys.stderr)


def counts_text(head: str, counts: Mapping[str, int]) -> str:
    """Return ``head`` followed by one ``topic  count`` line per topic."""
    return '\n'.join([head] + [f'  {t:40} {n:6d}' for t, n in counts.items()])


def first_sigint_only() -> List[bool]:
    """
    Make only the first SIGINT stop the process; return the flag that says it came.

    A Ctrl-C in a terminal reaches every process of the foreground group, and
    ``ros2 launch`` forwards its own SIGINT too: the first raises
    KeyboardInterrupt (the executor's spin ends), later ones must not abort the
    clean shutdown. Install it before ``rclpy.init`` (whose handler chains to
    it); set ``flag[0] = True`` when shutting down for another reason, and call
    :func:`ignore_sigint` when done.
    """
    interrupted = [False]

    def on_sigint(signum, frame):
        if interrupted[0]:
            return
        interrupted[0] = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)
    return interrupted


def ignore_sigint() -> None:
    """
    Ignore SIGINT until the process exits (call after ``rclpy.try_shutdown``).

    At interpreter exit Python resets a SIGINT handler that is a function to the
    default action, so a late second SIGINT (``ros2 launch``'s, forwarded after
    the terminal's) would kill the process during finalisation: ``process has
    died [exit code -2]`` after a clean shutdown. SIG_IGN is kept at exit.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
