r"""
The fitter node ``elirl_fitter`` (``ros2 run elirl_ros fitter``): fits where the data is.

Runs the base learner (spec 2 step 2; MaxEnt IRL for discrete tasks) for the
tasks and demonstrations it hears and publishes one ``elirl_msgs/TaskFit`` per
refit task; a learner (``elirl_learner``) subscribed to the same ``task_fits``
topic does only the ELIRL update for each (spec 2 steps 3-6). Start one fitter
per robot, in the robot's namespace, and remap its ``task_fits`` to the
learner's (or run the learner in the same namespace)::

    fitter --ros-args -r __ns:=/robot1 -r task_fits:=/fleet/task_fits \\
        --params-file config/learner.yaml
    learner --ros-args -r __ns:=/fleet --params-file config/learner.yaml

Interfaces (relative names; QoS from :mod:`elirl_ros.node.qos`)
-----------------------------------------------------------------
Subscriptions
    ``tasks`` (TaskDescription; reliable, transient_local, 1000),
    ``demonstrations`` (Demonstration; reliable, volatile, 1000).
Publications
    ``task_fits`` (TaskFit; reliable, volatile, 1000), ``/diagnostics``.

The ROS-free work is :class:`elirl_ros.engine.fitter.TaskFitter`: a worker thread
takes every queued message, submits them in arrival order, runs one
``step()`` (demonstrations that arrived during a fit are coalesced into their
task's next fit, as in the learner) and publishes the fits. The base-learner
parameters (``hessian``, ``l2``, ``tol``, ``max_iter``, ``vi_tol``,
``n_sampled``, ``seed``, ``warm_start``, ``max_buffered_demos``) have the
learner's names and defaults, so one parameter file configures both; the
learner refuses fits of another Hessian method (``base_learner_mismatch``).
``fitter_id`` (default: the node's fully qualified name) is put in every fit.

State and restart
-----------------
``state_dir`` (default empty: no state, and a WARN at start-up) names a
directory where the fitter keeps what it received: the task descriptions and
every demonstration (written and fsynced by the subscription callback, before
the message waits in the worker's queue) and, per fit, its sequence number and
alpha, recorded before it is published and confirmed after
(:class:`elirl_ros.engine.fitter.FitterState`: checksummed append-only records
in the format of the knowledge base's update log, locked with the knowledge
base's ``LOCK``). Killed (even by SIGKILL) and restarted on the same directory,
the fitter reloads it, refits nothing it had published, fits and publishes the
demonstrations it had received but not yet published a fit of, and fits every
later demonstration of a task together with ALL the task's earlier ones. A record
cut short by the kill is dropped and reported (WARN); a damaged log, other
base-learner parameters or a directory locked by another process (a second
fitter: its PID is named) make ``main`` exit with status 2. Without a
``state_dir`` a restarted fitter has lost every task's earlier demonstrations,
and its next fit of a task (from the new demonstrations only) would replace the
learner's better one.

No fit is sent into the void
-----------------------------
``task_fits`` is volatile: a fit published while no subscription is matched
reaches nobody, not even a learner that matches a moment later. So the fitter
publishes only while ``task_fits`` has a matched subscription (the publisher's
*matched* event wakes it): until then, demonstrations and task descriptions are
received, recorded (``state_dir``) and queued as usual, and fitted, coalesced per
task, as soon as a subscriber matches; ``/diagnostics`` says
``waiting for a task_fits subscriber`` meanwhile. A sample published once the
subscription is matched on the fitter's side is delivered reliably (RTPS: the
subscriber that has not yet matched the fitter asks for it on the first
heartbeat). This matters most after a restart on a ``state_dir``: the restored
tasks let the fitter fit the first new demonstration at once, often before the
learner (on another host) has discovered the new process.

A subscriber other than the learner (a recorder) also counts as matched: a
learner that starts later gets only later fits (a fitter refits a task on all its
demonstrations, so its next fit of each task catches up).

Demonstrations are volatile too: those published while no fitter runs are not
received. A sender that must not lose any waits for the (restarted) fitter's
subscription to match before publishing, as ``replay`` does.
"""

import argparse
import collections
import sys
import threading
import time
from typing import Any, Dict, List, Optional

from elirl_ros.blas import hold_blas_threads

hold_blas_threads()

from elirl_ros.convert import (demo_from_msg, fill_task_fit,  # noqa: E402
                               task_spec_from_msg)
from elirl_ros.engine.fitter import TaskFitter  # noqa: E402
from elirl_ros.node import qos  # noqa: E402
from elirl_ros.node.services import guard_replies  # noqa: E402
from elirl_ros.node._cli import (first_sigint_only, report_crashes,  # noqa: E402
                                 run_then_shut_down, startup_watchdog)
from elirl_ros.node.diagnostics import Reporter, status  # noqa: E402
from elirl_ros.node.params import (FITTER_PARAMETERS, NODE_NAMES,  # noqa: E402
                                   check_parameter, declare, engine_config,
                                   unmatched_sections_messages)

NODE_NAME = NODE_NAMES['fitter']

#: The fitter's parameters (rows of :data:`elirl_ros.engine.parameters.PARAMETERS`): the
#: learner's base-learner, queue and reporting ones plus its own ``fitter_id`` and
#: ``state_dir``; name -> :class:`elirl_ros.engine.parameters.Parameter`.
PARAMETERS = FITTER_PARAMETERS

#: Seconds between checks of the ``task_fits`` match count while fits wait for a
#: subscriber, besides the publisher's matched event (a safety net, not a delay:
#: the event wakes the worker at once).
UNMATCHED_POLL_S = 1.0

#: The ``/diagnostics`` message while fits wait for a ``task_fits`` subscriber.
WAITING_MESSAGE = 'waiting for a task_fits subscriber'

#: The WARN of a fitter started without a ``state_dir``.
NO_STATE_WARNING = ('state_dir is empty: this fitter keeps no state. Killed and restarted, '
                    "it forgets every task's earlier demonstrations, and its next fit of a "
                    'task (from the new demonstrations only) replaces the learner\'s fit from '
                    'all of them. Set state_dir to resume after a restart.')


#: seconds the fitter's shutdown lets its worker finish what is queued
SHUTDOWN_TIMEOUT_S = 30.0


class FitterNode:
    """
    The ``elirl_fitter`` node: see the module docstring.

    Parameters
    ----------
    context : rclpy.Context, optional
    parameter_overrides : list of rclpy.parameter.Parameter, optional
    node_name, namespace : str, optional

    Raises
    ------
    ValueError
        An invalid parameter value (the message gives the reason).

    """

    def __init__(self, *, context: Any = None, parameter_overrides: Any = None,
                 node_name: str = NODE_NAME, namespace: Optional[str] = None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from elirl_msgs.msg import Demonstration, TaskDescription, TaskFit
        from rclpy.event_handler import PublisherEventCallbacks
        from rclpy.node import Node

        self.node = Node(node_name, context=context, namespace=namespace,
                         parameter_overrides=parameter_overrides or [])
        self.log = self.node.get_logger()
        # read once: every parameter is read-only here
        values: Dict[str, Any] = declare(self.node, PARAMETERS, runtime=False)
        for name, value in values.items():
            err = check_parameter(name, value)
            if err:
                raise ValueError(err)
        self.params = values
        fitter_id = values['fitter_id'] or self.node.get_fully_qualified_name()
        self.fitter = TaskFitter(engine_config(values), fitter_id=fitter_id,
                                 state_dir=values['state_dir'] or None)
        if self.fitter.resumed is None:
            self.log.warning(NO_STATE_WARNING)
        elif self.fitter.resumed.torn_bytes or self.fitter.resumed.unconfirmed:
            self.log.warning(self.fitter.resumed.summary())
        else:
            self.log.info(self.fitter.resumed.summary())
        self._TaskFit = TaskFit
        self._cv = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._stopping = False
        self._busy = False
        self.published = 0
        self.dropped = 0
        self._stamp = 0
        self._waiting_logged = False
        self.pub_fits = self.node.create_publisher(
            TaskFit, qos.TOPIC_TASK_FITS, qos.task_fits_qos(),
            event_callbacks=PublisherEventCallbacks(matched=self._on_fits_matched))
        self.diagnostics = Reporter(
            self.node, self.node.create_publisher(DiagnosticArray, qos.TOPIC_DIAGNOSTICS,
                                                  qos.diagnostics_qos()),
            self._status, DiagnosticArray)
        self.sub_tasks = self.node.create_subscription(
            TaskDescription, qos.TOPIC_TASKS, lambda m: self._enqueue('task', m),
            qos.tasks_qos())
        self.sub_demos = self.node.create_subscription(
            Demonstration, qos.TOPIC_DEMONSTRATIONS, lambda m: self._enqueue('demo', m),
            qos.demonstrations_qos())
        self._timer = self.node.create_timer(values['diagnostics_period'],
                                             self.diagnostics.publish)
        guard_replies(self.node, logger=self.log)     # its parameter services
        self._worker = threading.Thread(target=self._run, name='elirl_fitter_worker',
                                        daemon=True)
        self._worker.start()
        self.log.info(f'fitter up: fitter_id={fitter_id} hessian={values["hessian"]} '
                      f'state_dir={values["state_dir"] or "(none)"}; '
                      f'publishing {self.pub_fits.topic_name}')

    def _enqueue(self, kind: str, msg: Any) -> None:
        try:
            record = task_spec_from_msg(msg) if kind == 'task' else demo_from_msg(msg)
        except (ValueError, TypeError) as exc:
            self.log.warning(f'malformed {kind} message: {exc}')
            return
        with self._cv:
            if len(self._queue) >= self.params['max_queued_messages']:
                self.dropped += 1
                self.log.warning(f'dropped a {kind} message: queue full')
                return
            try:   # on disk (state_dir) before it waits in the queue
                self.fitter.receive(record)
            except OSError as exc:
                self.log.error(f'state_dir: cannot record a {kind} message ({exc}); a restart '
                               'would not have it')
            self._queue.append((kind, record))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stopping and not self._can_fit():
                    # pending demonstrations wait for a task_fits subscriber: woken by
                    # the matched event (_on_fits_matched), checked again at least
                    # every UNMATCHED_POLL_S
                    self._cv.wait(UNMATCHED_POLL_S if self.fitter.n_pending else None)
                if not self._queue and self._stopping:
                    return
                batch = list(self._queue)
                self._queue.clear()
                self._busy = True
            try:
                self._process(batch)
            except Exception as exc:  # keep the node alive; report it
                self.log.error(f'worker: internal error: {type(exc).__name__}: {exc}')
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def _subscribed(self) -> bool:
        """Whether ``task_fits`` has a matched subscription (a fit published now arrives)."""
        return self.pub_fits.get_subscription_count() > 0

    def _can_fit(self) -> bool:
        """Whether demonstrations wait to be fitted and their fits can be published now."""
        return bool(self.fitter.n_pending) and self._subscribed()

    def _on_fits_matched(self, info: Any) -> None:
        """Wake the worker when a subscriber matched (the publisher's matched event)."""
        if info.current_count_change > 0:
            with self._cv:
                self._cv.notify_all()

    def _publish_fit(self, fit: Any) -> None:
        self.pub_fits.publish(fill_task_fit(self._TaskFit(), fit, self._stamp))
        self.published += 1

    def _process(self, batch: List[Any]) -> None:
        for kind, record in batch:
            if kind == 'task':
                sub = self.fitter.submit_task(record, received=True)
            else:
                sub = self.fitter.submit_demo(record, received=True)
            if not sub.accepted:
                self.log.warning(f'rejected {kind} for task {sub.task_id!r} ({sub.reason}): '
                                 f'{sub.message}')
        if not self._subscribed():
            # a fit published now would reach nobody: fitted (coalesced per task)
            # once a subscriber matches; _run waits for it
            if self.fitter.n_pending and not self._waiting_logged:
                self.log.info(f'{WAITING_MESSAGE}: {self.fitter.n_pending} '
                              'demonstration(s) wait to be fitted')
                self._waiting_logged = True
            return
        self._waiting_logged = False
        t0 = time.perf_counter()
        self._stamp = self.node.get_clock().now().nanoseconds
        fits = self.fitter.step(self._publish_fit)
        if fits:
            self.log.info(f'published {len(fits)} fit(s) to '
                          f'{self.pub_fits.get_subscription_count()} subscriber(s) '
                          f'in {time.perf_counter() - t0:.3f} s: '
                          f'{", ".join(f"{f.task_id} ({f.n_demos} demos)" for f in fits)}')

    def _status(self, level: Optional[int] = None) -> Any:
        """Return the fitter's ``DiagnosticStatus`` (WARN once anything was rejected)."""
        s = self.fitter.stats()
        waiting = bool(s['demos_pending']) and not self._subscribed()
        message = s['last_error'] or (
            f'{WAITING_MESSAGE}: {s["demos_pending"]} demonstration(s) to fit' if waiting
            else f'ok: {s["tasks"]} tasks, {s["fits"]} fits')
        values = {'tasks': s['tasks'], 'fits': s['fits'], 'fits_published': self.published,
                  'demonstrations_pending': s['demos_pending'],
                  'demonstrations_buffered': s['demos_buffered'],
                  'rejected_total': s['rejected_total'], 'dropped_messages': self.dropped,
                  'task_fits_subscribers': self.pub_fits.get_subscription_count(),
                  'state_dir': self.params['state_dir'] or '(none)'}
        values.update({f'rejects.{k}': v for k, v in s['rejects'].items()})
        return status(f'{self.node.get_fully_qualified_name()}: task fitter',
                      1 if s['rejected_total'] else 0, message, values)

    def wait_idle(self, timeout: Optional[float] = None) -> bool:
        """Block until nothing is queued or running; return whether it became idle."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._queue or self._busy:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def shutdown(self, timeout: float = SHUTDOWN_TIMEOUT_S) -> None:
        """Stop the worker after what is queued."""
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        self._worker.join(timeout)

    def destroy(self) -> None:
        """Destroy the rclpy node and release ``state_dir``."""
        self.node.destroy_node()
        self.fitter.close()


def main(argv: Optional[List[str]] = None) -> int:
    """
    Run the fitter until Ctrl-C / SIGTERM.

    Exit status 2 on invalid parameters or a ``state_dir`` that cannot be used
    (locked by another process, damaged, other parameters; the reason is printed).
    """
    report_crashes()
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    argv = list(sys.argv if argv is None else argv)
    argparse.ArgumentParser(
        prog='fitter', description='Base-learner fits where the demonstrations are '
        '(elirl_fitter): publishes elirl_msgs/TaskFit on task_fits.',
        epilog='ROS arguments: --ros-args -r __ns:=/robot1 --params-file config/learner.yaml'
    ).parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    interrupted = first_sigint_only()   # a second Ctrl-C does not abort the shutdown
    with startup_watchdog():            # a start that hangs prints its stacks, exits 1
        rclpy.init(args=argv)
        try:
            fitter = FitterNode()
        except Exception as exc:  # ParameterException, ValueError
            print(f'fitter: cannot start: {exc}', file=sys.stderr, flush=True)
            rclpy.try_shutdown()
            return 2
    for text in unmatched_sections_messages(argv, fitter.node.get_fully_qualified_name()):
        fitter.log.warning(text)
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(fitter.node)

    def body():
        executor.spin()
        return 0
    return run_then_shut_down(body, interrupted, executor, stop=fitter.shutdown,
                              destroy=fitter.destroy, stop_budget_s=SHUTDOWN_TIMEOUT_S)


if __name__ == '__main__':
    sys.exit(main())
