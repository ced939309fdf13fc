"""
The managed (lifecycle) learner ``managed_learner``: ``elirl_learner`` as a ROS 2 managed node.

``ros2 run elirl_ros managed_learner`` (or ``ros2 launch elirl_ros learner.launch.py
managed:=true``) starts the learner of :mod:`elirl_ros.node.learner` as an
``rclpy.lifecycle.LifecycleNode``, the way nav2's servers are made, in the
**unconfigured** state; ``ros2 lifecycle set`` or a lifecycle manager drives it:

configure
    reads the parameters (declared, with their descriptors, at start-up, so
    ``ros2 param`` works in every state and values set while unconfigured are
    used) and opens the knowledge base, taking its lock (a locked or unwritable
    directory, or invalid parameters: the transition FAILS with the reason in the
    log and the node stays unconfigured).
activate
    creates the publishers, subscriptions, services, the ``reoptimize`` action,
    the diagnostics timer and the worker thread; publishes the latched state.
deactivate
    the worker processes what is queued and saves; then everything activate
    created is destroyed: an inactive learner takes no messages and publishes
    nothing, its knowledge base stays locked and in memory.
cleanup
    releases the knowledge base (its lock): another learner may open it.
shutdown
    (from any state) deactivates and cleans up as needed, logs ``saved version N
    to DIR; exiting`` and the process exits with status 0.

Ctrl-C / SIGTERM in any state does the same as shutdown. The plain ``learner``
stays the default executable: it is what every tool, test and launch file of the
package has used, and a managed learner is only useful with something that
drives its transitions (docs/lifecycle.md).
"""

import argparse
import sys
import threading

from elirl_ros.node.learner import (LearnerNode, NODE_NAME,  # also holds BLAS threads
                                    split_ros_args, start_node)
from elirl_ros.engine import KnowledgeBaseError
from elirl_ros.node._cli import (STARTUP_TIMEOUT_S, first_sigint_only, report_crashes,
                                 run_then_shut_down)

__all__ = ['ManagedLearner', 'main']


class ManagedLearner:
    """
    The learner on a ``LifecycleNode``: see the module docstring.

    Parameters
    ----------
    context, parameter_overrides, node_name, namespace
        As :class:`~elirl_ros.node.learner.LearnerNode`.
    shutdown_timeout : float
        Seconds deactivate / shutdown let a running fit finish.

    Attributes
    ----------
    finished : threading.Event
        Set once the shutdown transition has run (``main`` then exits).

    """

    def __init__(self, *, context=None, parameter_overrides=None, node_name=NODE_NAME,
                 namespace=None, shutdown_timeout=30.0):
        from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

        owner = self
        self.finished = threading.Event()
        self._timeout = shutdown_timeout
        self._ok = TransitionCallbackReturn.SUCCESS
        self._failure = TransitionCallbackReturn.FAILURE
        self._error = TransitionCallbackReturn.ERROR

        class _Node(LifecycleNode):
            def on_configure(self, state):
                return owner._transition('configure', owner._configure)

            def on_activate(self, state):
                return owner._transition('activate', owner._activate)

            def on_deactivate(self, state):
                return owner._transition('deactivate', owner._deactivate)

            def on_cleanup(self, state):
                return owner._transition('cleanup', owner._cleanup)

            def on_shutdown(self, state):
                return owner._transition('shutdown', owner._shutdown)

            def on_error(self, state):
                return owner._transition('error processing', owner._on_error)

        self.node = _Node(node_name, context=context, namespace=namespace,
                          parameter_overrides=parameter_overrides or [])
        self.learner = LearnerNode(node=self.node, start=False)
        self.log = self.learner.log
        self.log.info('managed learner up: unconfigured; drive it with '
                      f'`ros2 lifecycle set {self.node.get_fully_qualified_name()} configure` '
                      '(then activate)')

    # ---------------------------------------------------------------- transitions
    def _transition(self, name, body):
        """Run one transition's ``body``; an exception is logged and is an ERROR."""
        try:
            return body()
        except Exception as exc:   # rclpy would swallow it silently
            self.log.error(f'{name} failed: {type(exc).__name__}: {exc}')
            return self._error

    def _configure(self):
        from rclpy.exceptions import ParameterException
        try:
            self.learner.configure()
        except (ParameterException, ValueError, KnowledgeBaseError) as exc:
            self.learner.engine = None
            self.log.error(f'configure failed: {exc}; still unconfigured')
            return self._failure
        kb = self.learner.params['knowledge_base']
        stats = self.learner.snapshot.stats
        self.log.info(f'configured: knowledge base {kb + " (locked)" if kb else "(none)"}; '
                      f'{stats["tasks"]} tasks, version {stats["version"]}')
        return self._ok

    def _activate(self):
        self.learner.activate()
        return self._ok

    def _deactivate(self):
        ok = self.learner.deactivate(self._timeout)
        self.learner.__dict__.pop('_timer', None)   # no runtime period change to a dead timer
        self.log.info(f'deactivated: {self.learner._saved_text()}; no subscriptions, '
                      'publishers or services until activate')
        return self._ok if ok else self._failure

    def _cleanup(self):
        kb = self.learner.params['knowledge_base']
        self.learner.cleanup()
        self.log.info(f'cleaned up: knowledge base {kb + " released" if kb else "(none)"}')
        return self._ok

    def _shutdown(self):
        self.stop()
        return self._ok

    def _on_error(self):
        if self.learner._active_entities:
            self.learner.deactivate(self._timeout)
        self.learner.cleanup()
        return self._ok

    # ---------------------------------------------------------------- process
    def stop(self):
        """Deactivate and clean up as needed, log ``...; exiting``; idempotent."""
        if self.finished.is_set():
            return True
        ok = True
        if self.learner._active_entities:
            ok = self.learner.deactivate(self._timeout)
        if ok:
            self.learner.shutdown(self._timeout)     # logs 'saved version N to DIR; exiting'
        self.learner.cleanup()
        self.finished.set()
        return ok

    def destroy(self):
        """Destroy the underlying rclpy node."""
        self.node.destroy_node()


def _parse(argv):
    parser = argparse.ArgumentParser(
        prog='managed_learner',
        description='ELIRL lifelong IRL learner as a managed (lifecycle) node; it starts '
                    'unconfigured: ros2 lifecycle set /elirl_learner configure, then activate.',
        epilog='ROS arguments: --ros-args --params-file config/learner.yaml -p k:=3 ...')
    parser.add_argument('--shutdown-timeout', type=float, default=30.0,
                        help='seconds to let a running fit finish on deactivate and '
                             'shutdown (default 30)')
    parser.add_argument('--startup-timeout', type=float, default=STARTUP_TIMEOUT_S,
                        help='seconds the start may take before the process prints its '
                             f'stacks and exits 1 (default {STARTUP_TIMEOUT_S:g})')
    return parser.parse_args(argv)


def main(argv=None):
    """
    Run the managed learner until its shutdown transition, Ctrl-C or SIGTERM.

    Exit status 0 after a shutdown; 2 when a params file cannot be read or a
    start-up parameter value is invalid (a knowledge base that cannot be opened
    fails the configure transition instead, and the node stays unconfigured).
    """
    report_crashes()
    from rclpy.exceptions import ParameterException

    argv = list(sys.argv if argv is None else argv)
    ros_free = split_ros_args(argv, 'managed_learner')
    if ros_free is None:
        return 2
    args = _parse(ros_free[1:])
    interrupted = first_sigint_only()
    started = start_node(argv, 'managed_learner',
                         lambda: ManagedLearner(shutdown_timeout=args.shutdown_timeout),
                         args.startup_timeout, (ParameterException, ValueError))
    if started is None:
        return 2
    managed, executor = started

    def body():
        while not managed.finished.is_set():
            executor.spin_once(timeout_sec=0.2)
        return 0
    return run_then_shut_down(body, interrupted, executor, stop=managed.stop,
                              destroy=managed.destroy, stop_budget_s=args.shutdown_timeout)


if __name__ == '__main__':
    sys.exit(main())
