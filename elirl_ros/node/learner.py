"""
The lifelong IRL learner node ``elirl_learner`` (``ros2 run elirl_ros learner``).

A thin rclpy adapter over :class:`elirl_ros.engine.LearnerEngine`, which holds
all of ELIRL's online loop (spec 2): messages are converted at the edge
(:mod:`elirl_ros.convert`) and handed to the engine in arrival order.

Interfaces
----------
Relative names, so namespaces and remapping work; QoS from :mod:`elirl_ros.node.qos`.

Subscriptions
    ``tasks`` (elirl_msgs/TaskDescription; reliable, transient_local, 1000),
    ``demonstrations`` (elirl_msgs/Demonstration; reliable, volatile, 1000),
    ``task_fits`` (elirl_msgs/TaskFit; reliable, volatile, 1000): base-learner
    fits made by ``fitter`` nodes where the demonstrations are; each accepted fit
    is one ELIRL update (no base-learner fit here), see
    :meth:`elirl_ros.engine.LearnerEngine.submit_fit`.
Publications
    ``task_rewards`` (elirl_msgs/TaskReward; reliable, transient_local, depth 1):
    after every update, the reward of each refit task (only what changed), with
    the new ``version``; the one latched sample is the latest update's, current.
    ``knowledge_base`` (elirl_msgs/KnowledgeBase; latched, depth 1): after every
    update, L and every task's code: a late subscriber gets exactly one message,
    the current one, and every task's theta_t = L s_t from it.
    ``/diagnostics`` (diagnostic_msgs/DiagnosticArray): every
    ``diagnostics_period`` seconds and right after a batch with a reject or a
    failed fit (level WARN after a reject, ERROR after a failed fit).
    ``rejections`` (elirl_msgs/Rejection; reliable, volatile, 1000): one sample
    per rejected task description or demonstration, as soon as it is rejected
    (at arrival, or later for a buffered demonstration dropped or a failed fit),
    carrying ``source``, ``task_id``, the rejected message's header
    (``source_header``), ``reason`` and ``message``, so that any sender can
    match it to what it sent and stop waiting for a reward (``replay`` does).
Services
    ``get_task_reward`` (elirl_msgs/GetTaskReward), ``list_tasks``
    (elirl_msgs/ListTasks), ``reoptimize`` (std_srvs/Trigger: re-encode every
    task against the current L -- "ELIRL re-optimised" -- and republish),
    ``save_knowledge_base`` (std_srvs/Trigger).
Actions
    ``reoptimize`` (elirl_msgs/Reoptimize): the same re-optimisation as the
    service, with feedback (tasks done of total, at most every
    :data:`FEEDBACK_PERIOD_S` and always for the first and last task) and cancel:
    every new code is computed before any is stored, so a cancelled goal leaves
    the learner exactly as before (codes, version, knowledge base). The goal's
    status (EXECUTING) is published again with every feedback: a client drops a
    status that arrives before its goal response (ros2/rclcpp#2782, the same in
    rclpy), and without a second status ``ros2 action send_goal`` would not know
    the goal runs and would not cancel it on Ctrl-C.

Logs (INFO unless said)
-----------------------
Start-up: the parameters that differ from the table's defaults, then ``learner
up: ...``; one line per update (its version); ``saved version N to DIR`` for a
``save_knowledge_base`` call and after ``reoptimize`` (with its task count and
time); at exit ``saved version N to DIR; exiting`` (ERROR when the last save
failed). The save after each update is logged at DEBUG only (``--log-level
debug``): the update line already names the version, and with ``snapshot_every``
1 an INFO line per save would double the log.

Threading
---------
Subscription callbacks only append the message to a queue. One worker thread
owns the engine: it takes EVERYTHING queued, submits it in arrival order and
runs one ``engine.step()`` (so demonstrations that arrived while a fit ran are
coalesced into the next fit of their task: the engine's determinism rule, see
:mod:`elirl_ros.engine`), publishes, and then replaces an immutable
:class:`Snapshot`. Queries (``get_task_reward``, ``list_tasks``, diagnostics)
read the current snapshot and never wait for a fit. ``reoptimize`` and
``save_knowledge_base`` are queued behind the messages received before them
and answered when the worker has run them (their callback group is separate,
so they never block the queries).

Bit-identical replay: a sender that waits, after each demonstration, for the
``task_rewards`` sample of that task with the new ``num_demonstrations`` (or
for its ``rejections`` sample) never makes the learner coalesce, and the
learner then computes exactly what ``python -m elirl_ros.bag learn`` computes --
given the same BLAS threading in both processes (``OPENBLAS_NUM_THREADS``:
multi-threaded reductions round differently, so e.g. 1 thread vs 2 differ in
the last bits). Both therefore default to one BLAS thread: this module and
``elirl_ros.bag.__main__`` call :func:`elirl_ros.blas.hold_blas_threads`
(threadpoolctl in-process; ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and
``MKL_NUM_THREADS`` set to 1 for child processes unless already set).

Knowledge base
--------------
With ``knowledge_base`` set, start-up checks the directory is writable and takes
its lock (:meth:`elirl_ros.engine.store.KnowledgeBaseStore.acquire`: an
``fcntl.flock`` on ``<dir>/LOCK`` that the kernel drops when the process dies, so
SIGKILL leaves no stale lock); an unwritable directory or one locked by another
learner (its PID named) makes ``main`` exit with status 2 and the reason. A save
that fails (full disk, read-only file system) is ERROR on ``/diagnostics``
(``save_error``, ``save_failures``) and is retried by the worker with backoff
(:data:`SAVE_RETRY_MIN_S` doubling up to :data:`SAVE_RETRY_MAX_S`); learning,
rewards and queries go on from the in-memory state, and the last saved
generation stays valid on disk.

Services and discovery
----------------------
Every service callback, the learner's own and rclpy's parameter services alike,
first waits (at most :data:`~elirl_ros.node.services.REPLY_DISCOVERY_WAIT_S`) until
the learner's graph shows as many response readers on the service's reply topic
as request writers on its request topic (:func:`elirl_ros.node.services.guard_replies`):
rmw_fastrtps writes a response only to the client's response reader once it is
matched and waits just 100 ms for that, so a request that arrives before the
server has discovered the client's response reader (a fresh client on a loaded
machine) would otherwise lose its response and leave the client waiting forever.

Parameters are the learner's rows of the one parameter table
(:data:`elirl_ros.engine.parameters.PARAMETERS`; :data:`PARAMETERS` here, defaults
also in ``config/learner.yaml``), declared by :mod:`elirl_ros.node.params`;
learning parameters are read-only (they are fixed for a knowledge base).

Modules of the node: :mod:`elirl_ros.node.params` (parameters),
:mod:`elirl_ros.node.publishing` (the snapshot and the publications),
:mod:`elirl_ros.node.diagnostics` (``/diagnostics``); this one holds the node, its
worker thread, its services and ``main``.
"""

import argparse
import collections
import sys
import threading
import time
from typing import Any, Dict, Tuple

# One BLAS thread unless the caller chose otherwise (elirl_ros.blas): live learning
# (the learner node) equals offline learning (``python -m elirl_ros.bag learn``, the
# demo) bit for bit only with the same BLAS threading in both processes.
from elirl_ros.blas import hold_blas_threads

hold_blas_threads()

from elirl_ros.engine import KnowledgeBaseError, LearnerEngine  # noqa: E402
from elirl_ros.engine.parameters import vocabulary_names  # noqa: E402
from elirl_ros.core.errors import ElirlError  # noqa: E402
from elirl_ros.node import qos  # noqa: E402
from elirl_ros.node.diagnostics import (NODE_REJECT_REASONS, Reporter,  # noqa: E402
                                        learner_status)
from elirl_ros.node.params import (ENGINE_PARAMETERS, LEARNER_NODE,  # noqa: E402
                                   LEARNER_PARAMETERS, NODE_NAMES, check_parameter,
                                   constraint_text, declare, engine_config,
                                   params_file_error, undeclared_overrides,
                                   unknown_parameter_message, unmatched_sections_messages)
from elirl_ros.node.publishing import (Outputs, Snapshot, build_snapshot,  # noqa: E402
                                       doubles)
from elirl_ros.node.services import guard_replies  # noqa: E402
from elirl_ros.node._cli import (STARTUP_TIMEOUT_S, first_sigint_only,  # noqa: E402
                                 report_crashes, run_then_shut_down, startup_watchdog)
from elirl_ros.convert import (demo_from_msg, fill_task_reward,  # noqa: E402
                               fit_from_msg, task_spec_from_msg)

__all__ = ['LearnerNode', 'main', 'NODE_NAME', 'PARAMETERS', 'SAVE_RETRY_MIN_S',
           'SAVE_RETRY_MAX_S', 'FEEDBACK_PERIOD_S', 'update_line', 'changed_parameters_line',
           # made in the node's other modules; importable from here as before
           'NODE_REJECT_REASONS', 'ENGINE_PARAMETERS', 'Snapshot', 'check_parameter',
           'constraint_text', 'engine_config', 'params_file_error', 'undeclared_overrides',
           'unknown_parameter_message']

NODE_NAME = NODE_NAMES[LEARNER_NODE]
#: Least time between two feedback messages of a ``reoptimize`` goal (seconds); the
#: first task and the last are always reported.
FEEDBACK_PERIOD_S = 0.1
#: Backoff of knowledge-base save retries after a failed save (seconds).
SAVE_RETRY_MIN_S = 0.5
SAVE_RETRY_MAX_S = 30.0

#: The learner's parameters: name -> :class:`elirl_ros.engine.parameters.Parameter`.
#: Engine parameters keep EngineConfig's names so that the same YAML file also
#: configures ``python -m elirl_ros.bag learn --config config/learner.yaml``.
PARAMETERS = LEARNER_PARAMETERS


def update_line(update: Any, seconds: float, n_updates: int = 1, n_tasks: int = 0) -> str:
    """
    Return the learner's INFO line for one update (one refit task).

    ``update`` is an :class:`elirl_ros.engine.TaskUpdate`; ``seconds`` is the
    wall time of the step (base-learner fit + ELIRL update + save) that produced
    it, shared by ``n_updates`` tasks when demonstrations were coalesced.
    """
    shared = f' (one step, {n_updates} tasks)' if n_updates > 1 else ''
    return (f'update: task {update.task_id!r}, {update.n_demos} demos, fit + ELIRL update '
            f'{seconds:.3f} s{shared}, version {update.version}, {n_tasks} tasks')


def changed_parameters_line(values: Dict[str, Any]) -> str:
    """
    Return the learner's start-up INFO line: the parameters that differ from the defaults.

    ``values`` maps the learner's parameter names to their values; the defaults are
    the table's (:data:`elirl_ros.engine.parameters.PARAMETERS`).
    """
    changed = [f'{name}={values[name]!r}' if isinstance(values[name], str)
               else f'{name}={values[name]}'
               for name, p in PARAMETERS.items()
               if name in values and values[name] != p.default]
    if not changed:
        return 'parameters: all defaults'
    return 'parameters that differ from the defaults: ' + ', '.join(changed)


class _Cancelled(ElirlError):
    """A reoptimize goal cancelled by its client (raised from the progress callback)."""


class LearnerNode:
    """
    The ``elirl_learner`` node: see the module docstring.

    Parameters
    ----------
    context : rclpy.Context, optional
    parameter_overrides : list of rclpy.parameter.Parameter, optional
        For in-process use (tests); normally from ``--ros-args``.
    node_name, namespace : str, optional
    node : rclpy.node.Node, optional
        The node to use (the managed learner's LifecycleNode); made here if None.
    start : bool, default True
        Configure and activate now (the plain learner); False: declare the
        parameters only, :meth:`configure` / :meth:`activate` follow (managed).

    Raises
    ------
    rclpy.exceptions.ParameterException
        An invalid parameter value (the exception text gives the reason).
    ValueError
        Inconsistent parameters (from :class:`EngineConfig`), or a knowledge
        base that cannot be resumed (:class:`KnowledgeBaseError`).

    """

    def __init__(self, *, context=None, parameter_overrides=None, node_name=NODE_NAME,
                 namespace=None, node=None, start=True):
        from rclpy.node import Node

        if node is None:
            node = Node(node_name, context=context, namespace=namespace,
                        parameter_overrides=parameter_overrides or [])
        self.node = node
        self.log = self.node.get_logger()
        # Validation runs for declarations too: an invalid start-up value raises
        # (and is reported once, by main(), not also as a refused runtime change).
        self._starting = True
        self.node.add_on_set_parameters_callback(self._on_set_parameters)
        values = declare(self.node, PARAMETERS)
        self._starting = False
        self._warn_undeclared_overrides()
        self.params = values
        self.engine: Any = None          # made by configure(), None again after cleanup()
        self._worker: Any = None
        self._active_entities: Tuple[Any, ...] = ()
        if start:                        # the plain learner: configured and active now
            self.configure()
            self.activate()
        else:                            # the managed one (node/managed.py): its lifecycle
            guard_replies(self.node, logger=self.log)   # services wait for reply readers

    # ---------------------------------------------------------------- phases
    def configure(self):
        """
        Read the parameters and open the knowledge base (its lock): the configure phase.

        The plain learner runs it in its constructor; the managed learner on the
        ``configure`` transition. Raises as the constructor documents.
        """
        values = {name: self.node.get_parameter(name).value for name in PARAMETERS}
        self.params = values
        self.engine = LearnerEngine(engine_config(values), fit_workers=values['fit_workers'],
                                    snapshot_every=values['snapshot_every'],
                                    lock_knowledge_base=True)
        self._save_retry_at = None       # monotonic time of the next save retry
        self._save_backoff = SAVE_RETRY_MIN_S
        self._reported_save_error = None

        self._cv = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._stopping = False
        self._busy_since = None          # monotonic time the running batch started
        self._batches = 0
        self._node_rejects: collections.Counter = collections.Counter()
        self._last_error = self.engine.stats()['last_error']
        self._last_fit_s = 0.0
        self._level_hint = 0             # worst level since the last periodic report
        self._pub_lock = threading.Lock()
        self._snapshot = self._build_snapshot()
        self.log.info(changed_parameters_line(values))

    def activate(self):
        """
        Create the publishers, subscriptions, services, timer and worker: the activate phase.

        Everything created here is destroyed again by :meth:`deactivate`.
        """
        from diagnostic_msgs.msg import DiagnosticArray
        from elirl_msgs.action import Reoptimize
        from elirl_msgs.msg import Demonstration, TaskDescription, TaskFit
        from elirl_msgs.srv import GetTaskReward, ListTasks
        from rclpy.action import ActionServer, CancelResponse
        from rclpy.callback_groups import (MutuallyExclusiveCallbackGroup,
                                           ReentrantCallbackGroup)
        from std_srvs.srv import Trigger

        before = self._entities()
        values = self.params
        self._stopping = False
        self.out = Outputs(self.node, self._pub_lock)   # rewards, kb, reward_map, rejections
        # /diagnostics, one report at a time and in order. Lock order: the reporter's,
        # then _cv (inside diagnostics_status), then _pub_lock.
        self.diagnostics = Reporter(
            self.node, self.node.create_publisher(DiagnosticArray, qos.TOPIC_DIAGNOSTICS,
                                                  qos.diagnostics_qos()),
            self.diagnostics_status, DiagnosticArray, self._pub_lock)
        self._commit(updated=())        # latched state of a resumed knowledge base

        self.sub_tasks = self.node.create_subscription(
            TaskDescription, qos.TOPIC_TASKS, lambda m: self._enqueue('task', m),
            qos.tasks_qos())
        self.sub_demos = self.node.create_subscription(
            Demonstration, qos.TOPIC_DEMONSTRATIONS, lambda m: self._enqueue('demo', m),
            qos.demonstrations_qos(self.params['demonstrations_durability']))
        self.sub_fits = self.node.create_subscription(
            TaskFit, qos.TOPIC_TASK_FITS, lambda m: self._enqueue('fit', m),
            qos.task_fits_qos())
        self.srv_reward = self.node.create_service(
            GetTaskReward, qos.SERVICE_GET_TASK_REWARD, self._on_get_task_reward)
        self.srv_list = self.node.create_service(
            ListTasks, qos.SERVICE_LIST_TASKS, self._on_list_tasks)
        slow = MutuallyExclusiveCallbackGroup()
        self.srv_reopt = self.node.create_service(
            Trigger, qos.SERVICE_REOPTIMIZE, self._on_reoptimize, callback_group=slow)
        self.srv_save = self.node.create_service(
            Trigger, qos.SERVICE_SAVE_KNOWLEDGE_BASE, self._on_save, callback_group=slow)
        # the action: reentrant, so a cancel is taken while a goal executes
        self.action_reopt = ActionServer(
            self.node, Reoptimize, qos.ACTION_REOPTIMIZE, self._on_reoptimize_goal,
            cancel_callback=lambda goal: CancelResponse.ACCEPT,
            callback_group=ReentrantCallbackGroup())
        guard_replies(self.node, logger=self.log)
        self._timer = self.node.create_timer(values['diagnostics_period'],
                                             self._on_diagnostics_timer)
        self._worker = threading.Thread(target=self._run, name='elirl_learner_worker',
                                        daemon=True)
        self._worker.start()
        self._active_entities = tuple(e for e in self._entities() if e not in before)
        kb = values['knowledge_base'] or '(no persistence)'
        s = self._snapshot.stats
        mode = ''
        if values['cross_domain']:
            mode = (f' cross_domain latent_dim={values["latent_dim"]} '
                    f'psi_ridge={values["psi_ridge"]} psi_prior={values["psi_prior"]};')
            if values['psi_prior'] == 'correspondence':
                mode = mode[:-1] + (
                    f' feature_vocabulary={len(vocabulary_names(values["feature_vocabulary"]))}'
                    f' names young_tasks={values["young_tasks"]}'
                    f' young_alternations={values["young_alternations"]};')
        if values['encoding'] != 'paper':
            mode += f' encoding={values["encoding"]}'
            if values['encoding'] == 'map':
                mode += (f' prior_weight={values["prior_weight"]} '
                         f'map_rounds={values["map_rounds"]}')
            mode += ';'
        if values['rho']:
            mode += f' rho={values["rho"]};'
        if values['support_size']:
            mode += f' support_size={values["support_size"]}'
            if values['support_outside_l2']:
                mode += f' support_outside_l2={values["support_outside_l2"]}'
            if values['support_rank'] != 'basis':
                mode += f' support_rank={values["support_rank"]}'
            mode += ';'
        if values['select_configuration']:
            mode += (f' select_configuration grid='
                     f'{values["selection_grid"] or "(default)"};')
        self.log.info(f'learner up: k={values["k"]} mu={values["mu"]} lam={values["lam"]} '
                      f'hessian={values["hessian"]};{mode} knowledge base {kb}; '
                      f'{s["tasks"]} tasks, version {s["version"]}')

    def _entities(self):
        """Every publisher, subscription, service, timer and action server of the node."""
        return (list(self.node.publishers) + list(self.node.subscriptions)
                + list(self.node.services) + list(self.node.timers)
                + [w for w in self.node.waitables if hasattr(w, 'register_execute_callback')])

    def deactivate(self, timeout=30.0):
        """
        Finish what is queued (and save), then destroy what :meth:`activate` created.

        Returns False if the worker did not finish within ``timeout`` seconds.
        """
        ok = self._stop_worker(timeout)
        for entity in reversed(self._active_entities):
            if hasattr(entity, 'register_execute_callback'):
                entity.destroy()                         # the action server
            elif entity in self.node.publishers:
                self.node.destroy_publisher(entity)
            elif entity in self.node.subscriptions:
                self.node.destroy_subscription(entity)
            elif entity in self.node.services:
                self.node.destroy_service(entity)
            elif entity in self.node.timers:
                self.node.destroy_timer(entity)
        self._active_entities = ()
        return ok

    def cleanup(self):
        """Close the engine: release the knowledge base's lock (the cleanup phase)."""
        if self.engine is not None:
            self.engine.close()
            self.engine = None

    def _warn_undeclared_overrides(self):
        """WARN once for each override (params file or ``-p``) that names no parameter."""
        for name in sorted(undeclared_overrides(self.node)):
            self.log.warning(unknown_parameter_message(name, self.node.get_name()))

    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult
        for p in params:
            err = check_parameter(p.name, p.value)
            if err:
                if not self._starting:
                    self.log.warning(f'rejected parameter change: {err}')
                return SetParametersResult(successful=False, reason=err)
        for p in params:
            if p.name == 'diagnostics_period' and hasattr(self, '_timer'):
                self._timer.timer_period_ns = int(p.value * 1e9)
                self._timer.reset()
            if hasattr(self, 'params') and p.name in self.params:
                self.params[p.name] = p.value
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- input
    def _enqueue(self, kind, msg, done=None):
        with self._cv:
            if kind != 'command' and len(self._queue) >= self.params['max_queued_messages']:
                self._node_reject('queue_overflow',
                                  f'dropped a {kind} message for task '
                                  f'{getattr(msg, "task_id", "?")!r}: '
                                  f'{len(self._queue)} messages already queued '
                                  f'(max_queued_messages={self.params["max_queued_messages"]})',
                                  kind, msg)
                return False
            self._queue.append((kind, msg, done))
            self._cv.notify()
        return True

    def _node_reject(self, reason, message, kind, msg):
        self._node_rejects[reason] += 1
        self._last_error = f'{reason}: {message}'
        self._level_hint = max(self._level_hint, 1)
        self.log.warning(f'rejected ({reason}): {message}')
        self.out.publish_rejection({'task': 'task', 'fit': 'fit'}.get(kind, 'demonstration'),
                                   str(getattr(msg, 'task_id', '')), reason, message,
                                   header=getattr(msg, 'header', None))

    # ---------------------------------------------------------------- worker
    def _run(self):
        while True:
            with self._cv:
                while not self._queue and not self._stopping:
                    if self._save_retry_at is None:
                        self._cv.wait()
                        continue
                    left = self._save_retry_at - time.monotonic()
                    if left <= 0:
                        break
                    self._cv.wait(left)
                if not self._queue and not self._stopping:
                    batch = None             # a save retry is due
                elif not self._queue:
                    if self.engine.unsaved:  # last try before exiting
                        self.engine.save()
                        self._check_save()
                    return
                else:
                    batch = list(self._queue)
                    self._queue.clear()
                self._busy_since = time.monotonic()
            try:
                if batch is None:
                    self.engine.save()
                else:
                    self._process(batch)
                self._check_save()
            except Exception as exc:   # keep the node alive; report it
                self._last_error = f'internal error: {type(exc).__name__}: {exc}'
                self._level_hint = 2
                self.log.error(f'worker: {self._last_error}')
                self._snapshot = self._build_snapshot()
                for _, _, done in batch or ():
                    if done is not None and not done[0].is_set():
                        done[1].update(success=False, message=self._last_error)
                        done[0].set()
            finally:
                with self._cv:
                    self._busy_since = None
                    self._batches += 1
                    self._cv.notify_all()

    def _process(self, batch):
        eng = self.engine
        before = eng.stats()
        updates = []
        need_step = False
        for kind, msg, done in batch:
            if kind == 'command':
                if need_step:
                    updates += self._step()
                    need_step = False
                self._command(msg, done, updates)
                updates = []
                continue
            try:
                if kind == 'task':
                    sub = eng.submit_task(task_spec_from_msg(msg))
                elif kind == 'fit':
                    sub = eng.submit_fit(fit_from_msg(msg))
                else:
                    sub = eng.submit_demo(demo_from_msg(msg))
            except (ValueError, TypeError) as exc:
                self._node_reject('malformed_message',
                                  f'{kind} message for task {getattr(msg, "task_id", "?")!r}: '
                                  f'{exc}', kind, msg)
                continue
            self.out.publish_rejections(eng.take_rejections(), kind, msg)
            if kind == 'task' and sub.accepted:
                self.out.note_grid(msg, self.log)
            if not sub.accepted:
                self._last_error = f'{sub.reason}: {sub.message}'
                self.log.warning(f'rejected {kind} for task {sub.task_id!r} '
                                 f'({sub.reason}): {sub.message}')
            need_step = True
        if need_step:
            updates += self._step()
        after = eng.stats()
        failed = (after['rejects'].get('fit_failed', 0)
                  - before['rejects'].get('fit_failed', 0))
        rejected = after['rejected_total'] - before['rejected_total'] - failed
        if failed:
            self._last_error = after['last_error']
            self.log.error(f'fit failed: {after["last_error"]}')
            self._level_hint = 2
        elif rejected:
            self._last_error = after['last_error']
            self._level_hint = max(self._level_hint, 1)
        self._commit(updated=[u.task_id for u in updates] if updates else None)
        if failed or rejected:
            self.diagnostics.publish(level=2 if failed else 1)

    def _check_save(self):
        """After a save attempt: report a failed save (ERROR) and schedule its retry."""
        err = self.engine.save_error
        if err is None or not self.engine.unsaved:
            if self._reported_save_error is not None:
                self.log.info(f'knowledge base saved again after '
                              f'{self.engine.save_failures} failed attempt(s): '
                              f'{self._saved_text()}')
                self._reported_save_error = None
                self._snapshot = self._build_snapshot()
                self.diagnostics.publish()
            self._save_retry_at = None
            self._save_backoff = SAVE_RETRY_MIN_S
            return
        first = self._reported_save_error != err
        self._reported_save_error = err
        self._last_error = err
        self._level_hint = 2
        wait = self._save_backoff
        self._save_retry_at = time.monotonic() + wait
        self._save_backoff = min(SAVE_RETRY_MAX_S, wait * 2)
        (self.log.error if first else self.log.warning)(
            f'{err}; the in-memory state is kept; retrying in {wait:.1f} s '
            f'(attempt {self.engine.save_failures})')
        self._snapshot = self._build_snapshot()
        self.diagnostics.publish(level=2)

    def _step(self):
        t0 = time.perf_counter()
        updates = self.engine.step()
        self.out.publish_rejections(self.engine.take_rejections())
        if updates:
            self._last_fit_s = time.perf_counter() - t0
            n_tasks = len(self.engine.list_tasks())
            for u in updates:
                self.log.info(update_line(u, self._last_fit_s, len(updates), n_tasks))
            if self.params['knowledge_base'] and not self.engine.unsaved:
                # one save per update: DEBUG (the update line has the version); the
                # explicit saves, reoptimize and the exit log theirs at INFO
                self.log.debug(self._saved_text())
        return updates

    def _saved_text(self):
        """Return ``saved version N to DIR``, or why version N is not saved."""
        kb = self.params['knowledge_base']
        v = self.engine.version
        if not kb:
            return f'version {v} not saved (persistence is off: knowledge_base is empty)'
        if self.engine.unsaved:
            return (f'version {v} NOT saved to {kb} ({self.engine.save_error}); the '
                    'knowledge base holds the last generation saved')
        return f'saved version {v} to {kb}'

    def _command(self, name, done, updates):
        event, result = done
        try:
            if updates:
                self._commit(updated=[u.task_id for u in updates])
            if name == 'reoptimize':
                self._reoptimize(result)
            elif name == 'save':
                kb = self.engine.config.knowledge_base
                if kb is None:
                    result.update(success=False, message='persistence is off: the '
                                                         'knowledge_base parameter is empty')
                else:
                    ok = self.engine.save()     # saves if anything changed
                    if ok and self.params['snapshot_every'] > 1:
                        try:
                            self.engine.snapshot()   # and folds the update log into a snapshot
                        except OSError as exc:
                            ok = False
                            err = f'saving a snapshot failed: {type(exc).__name__}: {exc}'
                    if ok:
                        self.log.info(f'{self._saved_text()} (save_knowledge_base)')
                        result.update(success=True, message=f'knowledge base saved in {kb} '
                                                            f'(version {self.engine.version})')
                    else:
                        err = self.engine.save_error or err
                        result.update(success=False, message=f'{err} (the in-memory state '
                                      'is kept; retried with backoff)')
            self._snapshot = self._build_snapshot()
        finally:
            event.set()

    def _reoptimize(self, result):
        """Run a reoptimize command (the service's or the action's ``goal``): fill ``result``."""
        goal = result.get('goal')
        if self.engine.elirl is None:
            result.update(success=False, message='nothing to re-optimise: no task '
                                                 'has been fitted yet')
            return
        progress = None
        if goal is not None:
            from elirl_msgs.action import Reoptimize
            last = [0.0]

            def feedback(done, total):
                if goal.is_cancel_requested:
                    raise _Cancelled
                now = time.monotonic()
                if done in (1, total) or now - last[0] >= FEEDBACK_PERIOD_S:
                    last[0] = now
                    goal.publish_feedback(Reoptimize.Feedback(tasks_done=done,
                                                              tasks_total=total))
                    self._republish_status()
            progress = feedback
        n = len([t for t in self.engine.list_tasks() if t.has_reward])
        t0 = time.perf_counter()
        try:
            self.engine.reoptimize(progress)
            if goal is not None and goal.is_cancel_requested:
                raise _Cancelled             # after the last code: still nothing stored
        except _Cancelled:
            self.log.info(f'reoptimize cancelled after {time.perf_counter() - t0:.3f} s; '
                          f'nothing changed (version {self.engine.version})')
            result.update(success=False, canceled=True, tasks=0,
                          message=f'cancelled: nothing changed (version '
                                  f'{self.engine.version})')
            return
        seconds = time.perf_counter() - t0
        self._commit(updated=())
        self.log.info(f'reoptimize: re-encoded {n} tasks against the current L in '
                      f'{seconds:.3f} s; {self._saved_text()}')
        result.update(success=True, tasks=n,
                      message=f're-encoded {n} tasks against the current L; version '
                              f'{self.engine.version}')

    def _republish_status(self):
        """
        Publish the action server's goal status array again (as at a state change).

        rclpy's action client ignores a status for a goal whose goal response it
        has not taken yet (ros2/rclcpp#2782 is the same race in rclcpp). The server
        publishes ACCEPTED and EXECUTING right after the response, so a client can
        lose both and keep the goal's status UNKNOWN until the result: Jazzy's
        ``ros2 action send_goal`` then does not cancel on Ctrl-C. rclpy has no
        public call for this: the server's handle is private, hence the guard.
        """
        server = self.action_reopt
        try:
            with server._lock:
                server._handle.publish_status()
        except (AttributeError, RuntimeError) as exc:    # a changed rclpy, a shut-down node
            self.log.debug(f'reoptimize: goal status not republished: {exc!r}')

    def _build_snapshot(self):
        return build_snapshot(self.engine, self._node_rejects, self._last_error)

    # ---------------------------------------------------------------- output
    def _commit(self, updated=None):
        """
        Replace the snapshot; then, unless ``updated`` is None, publish from it.

        Publishing after the swap means that a client which received version v
        and then queries a service sees version v or later, never an older one.
        """
        snap = self._build_snapshot()
        self._snapshot = snap
        if updated is not None:
            self.out.publish_all(snap, updated, self.params['frame_id'])

    def diagnostics_status(self, level=None):
        """Return the learner's ``diagnostic_msgs/DiagnosticStatus`` (from the snapshot)."""
        snap = self._snapshot
        with self._cv:
            queued = len(self._queue)
            busy = self._busy_since
        return learner_status(
            f'{self.node.get_fully_qualified_name()}: lifelong IRL', snap.stats,
            self._level_hint if level is None else level,
            fit_workers=self.params['fit_workers'], queued=queued, batches=self._batches,
            task_publishers=self.sub_tasks.get_publisher_count(),
            demonstration_publishers=self.sub_demos.get_publisher_count(),
            busy_seconds=0.0 if busy is None else round(time.monotonic() - busy, 3),
            last_fit_seconds=round(self._last_fit_s, 4),
            knowledge_base=self.params['knowledge_base'])

    def _on_diagnostics_timer(self):
        self.diagnostics.publish()
        self._level_hint = 0

    # ---------------------------------------------------------------- services
    def _on_get_task_reward(self, request, response):
        snap = self._snapshot
        r = snap.rewards.get(request.task_id)
        if r is None:
            response.found = False
            known = any(t.task_id == request.task_id for t in snap.tasks)
            response.message = (f'task {request.task_id!r} has no reward estimate yet '
                                '(no demonstration fitted)' if known else
                                f'task {request.task_id!r} is unknown')
            return response
        response.found = True
        response.message = f'fitted by {r.base_learner}' if r.base_learner else ''
        response.configuration = r.configuration
        fill_task_reward(response.reward, r, self.out.now_ns())
        response.state_rewards = doubles(r.state_rewards)
        return response

    def _on_list_tasks(self, request, response):
        snap = self._snapshot
        response.task_ids = [t.task_id for t in snap.tasks]
        response.group_ids = [t.group_id for t in snap.tasks]
        response.num_demonstrations = [int(t.n_demos) for t in snap.tasks]
        response.has_reward = [bool(t.has_reward) for t in snap.tasks]
        response.version = int(snap.version)
        return response

    def _run_command(self, name, response, timeout=300.0):
        done: Tuple[threading.Event, Dict[str, Any]] = (threading.Event(), {})
        self._enqueue('command', name, done)
        if not done[0].wait(timeout):
            response.success = False
            response.message = f'{name} did not finish within {timeout} s (learner busy)'
            return response
        response.success = bool(done[1].get('success', False))
        response.message = str(done[1].get('message', ''))
        return response

    def _on_reoptimize(self, request, response):
        return self._run_command('reoptimize', response)

    def _on_save(self, request, response):
        return self._run_command('save', response)

    def _on_reoptimize_goal(self, goal_handle):
        """Execute a ``reoptimize`` action goal: queued behind the messages before it."""
        from elirl_msgs.action import Reoptimize
        done: Tuple[threading.Event, Dict[str, Any]] = (threading.Event(), {})
        done[1]['goal'] = goal_handle
        self._enqueue('command', 'reoptimize', done)
        while not done[0].wait(0.5):
            worker = self._worker
            if worker is None or not worker.is_alive():
                done[1].update(success=False, message='the learner stopped before the goal ran')
                break
        out = done[1]
        result = Reoptimize.Result(success=bool(out.get('success', False)),
                                   message=str(out.get('message', '')),
                                   tasks_reencoded=int(out.get('tasks', 0)),
                                   version=int(self.engine.version if self.engine else 0))
        if out.get('canceled'):
            goal_handle.canceled()
        elif result.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return result

    # ---------------------------------------------------------------- lifecycle
    @property
    def snapshot(self):
        """The current :class:`Snapshot`."""
        return self._snapshot

    def wait_idle(self, timeout=None):
        """Block until the queue is empty and no batch runs; return whether it became idle."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._queue or self._busy_since is not None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def _stop_worker(self, timeout):
        """Let the worker process what is queued (and save), then stop it; False on timeout."""
        if self._worker is None:
            return True
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        self._worker.join(timeout)
        if self._worker.is_alive():
            self.log.warning(f'learner worker still busy after {timeout} s; exiting with the '
                             'last saved knowledge base')
            return False
        self._worker = None
        return True

    def shutdown(self, timeout=30.0):
        """
        Stop the worker after it has processed what is queued (saves when persistent).

        Logs ``saved version N to DIR; exiting`` (INFO; ERROR when the last save
        failed). Returns False if the worker did not finish within ``timeout``
        seconds (the last saved generation on disk stays valid).
        """
        if not self._stop_worker(timeout):
            return False
        if self.engine is None:          # a managed learner never configured (or cleaned up)
            self.log.info('exiting (not configured: no knowledge base open)')
            return True
        text = self._saved_text()
        failed = self.engine.unsaved
        self.engine.close()          # release the knowledge base's lock
        (self.log.error if failed else self.log.info)(f'{text}; exiting')
        return True

    def destroy(self):
        """Destroy the underlying rclpy node."""
        self.node.destroy_node()


# -------------------------------------------------------------------- executable

def _parse(argv):
    parser = argparse.ArgumentParser(
        prog='learner', description='ELIRL lifelong IRL learner node (elirl_learner).',
        epilog='ROS arguments: --ros-args --params-file config/learner.yaml -p k:=3 ...')
    parser.add_argument('--smoke', action='store_true',
                        help='start, call the own list_tasks service once, print JSON, exit')
    parser.add_argument('--timeout', type=float, default=20.0,
                        help='seconds to wait for the service in --smoke mode (default 20)')
    parser.add_argument('--shutdown-timeout', type=float, default=30.0,
                        help='seconds to let a running fit finish on shutdown (default 30)')
    parser.add_argument('--startup-timeout', type=float, default=STARTUP_TIMEOUT_S,
                        help='seconds the start (rclpy.init, creating the node) may take '
                             'before the learner prints its stacks and exits 1 '
                             f'(default {STARTUP_TIMEOUT_S:g})')
    return parser.parse_args(argv)


def split_ros_args(argv, prog):
    """
    Return ``argv`` without its ROS arguments, or None after printing why they are bad.

    A ``--params-file`` that cannot be read or invalid ROS arguments are one line,
    ``PROG: cannot start: ...`` on stderr (the caller exits with status 2).
    """
    import rclpy

    err = params_file_error(argv)
    if err is None:
        try:
            return list(rclpy.utilities.remove_ros_args(argv))
        except Exception as exc:   # RCLInvalidROSArgsError (not importable by name)
            err = ' '.join(str(exc).split(', at /')[0].split())
    print(f'{prog}: cannot start: {err}', file=sys.stderr, flush=True)
    return None


def start_node(argv, prog, make, startup_timeout, errors):
    """
    Initialise rclpy, ``make()`` the node; return ``(it, executor)``, or None if it failed.

    ``make`` raising one of ``errors`` (an invalid start-up value) is one line on
    stderr, ``PROG: cannot start: ...``, printed once (the parameter callback stays
    silent during start-up). The params-file sections that miss the node are
    WARN; the executor has three threads, the node added.
    """
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    with startup_watchdog(startup_timeout):
        rclpy.init(args=argv)
        try:
            made = make()
        except errors as exc:
            print(f'{prog}: cannot start: {exc}', file=sys.stderr, flush=True)
            rclpy.try_shutdown()
            return None
    for text in unmatched_sections_messages(argv, made.node.get_fully_qualified_name()):
        made.log.warning(text)
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(made.node)
    return made, executor


def main(argv=None):
    """
    Run the learner until Ctrl-C / SIGTERM; return the exit status.

    Exit status 2 when the parameters are invalid or the knowledge base cannot
    be resumed (the reason is logged), 0 after a clean shutdown.
    """
    report_crashes()
    from rclpy.exceptions import ParameterException

    argv = list(sys.argv if argv is None else argv)
    ros_free = split_ros_args(argv, 'learner')
    if ros_free is None:
        return 2
    args = _parse(ros_free[1:])
    # Only the first SIGINT (or SIGTERM) stops the node; later ones must not abort
    # the clean shutdown (the running fit finishes, the knowledge base is saved;
    # --shutdown-timeout bounds it, SIGKILL still stops the process).
    interrupted = first_sigint_only()
    started = start_node(argv, 'learner', LearnerNode, args.startup_timeout,
                         (ParameterException, ValueError, KnowledgeBaseError))
    if started is None:
        return 2
    learner, executor = started

    def body():
        if not args.smoke:
            executor.spin()
            return 0
        import json
        report = _smoke(learner.node, executor, args.timeout)
        print(json.dumps(report), flush=True)
        return 0 if report['ok'] else 1
    return run_then_shut_down(body, interrupted, executor,
                              stop=lambda: learner.shutdown(args.shutdown_timeout),
                              destroy=learner.destroy, stop_budget_s=args.shutdown_timeout)


def _smoke(node, executor, timeout):
    """Call the node's own ListTasks service once; return a dict of what happened."""
    from elirl_msgs.srv import ListTasks
    name = node.resolve_service_name(qos.SERVICE_LIST_TASKS)
    client = node.create_client(ListTasks, name)
    report = {'node': node.get_fully_qualified_name(), 'service': name, 'ok': False}
    if not client.wait_for_service(timeout_sec=timeout):
        report['error'] = f'service {name} not available after {timeout} s'
        return report
    future = client.call_async(ListTasks.Request())
    executor.spin_until_future_complete(future, timeout_sec=timeout)
    if not future.done():
        report['error'] = f'no ListTasks response after {timeout} s'
        return report
    response = future.result()
    report.update(ok=True, task_ids=list(response.task_ids), version=int(response.version))
    return report


if __name__ == '__main__':
    sys.exit(main())
