"""
Replay a bag's messages over ROS 2 (``ros2 run elirl_ros replay``).

    replay BAG.mcap [--rate R | --timing] [--topics T [T ...]] [--wait-for N]
                    [--wait-timeout S] [--no-wait-for-rewards] [--reward-timeout S]
                    [--learner-namespace NS] [--json] [--ros-args ...]

What is published
-----------------
Every topic of the bag except learner OUTPUTS (``elirl_msgs/TaskReward`` and
``elirl_msgs/KnowledgeBase`` topics such as ``task_rewards`` or the generator's
``true_rewards``), unless ``--topics`` names the topics to publish. Each
message is published as its recorded raw CDR bytes (``Publisher.publish``
accepts ``bytes`` and calls ``publish_raw``), in recorded (file) order, on its
recorded topic name (remap with ``--ros-args -r /old:=/new``), with the QoS
recorded in the bag (the offered profile; several different ones are merged:
reliable / transient_local only if all are, the largest depth).

Before the first message, every publisher waits until it has ``--wait-for``
(default 1) matched subscriptions, so nothing is lost to DDS discovery; after
the last one, reliable publishers wait until every subscriber acknowledged.

Timing: by default as fast as possible (in the fast modes reliable publishers
also wait for acknowledgements every half history depth, so a keep_last
history never overwrites an undelivered message); ``--timing`` keeps the
recorded gaps between log times; ``--rate R`` scales them by 1/R.

Waiting for rewards (default on): bit-identical to offline learning
-----------------------------------------------------------------------
The learner engine's rule (:mod:`elirl_ros.engine`) is: messages in arrival
order, one ``step()`` after every message, demonstrations that queue while a
step runs are coalesced into one fit. Offline learning
(``python -m elirl_ros.bag learn``) steps after every message, so it never
coalesces. The live learner gives the same theta exactly when no two
fit-triggering messages are ever queued together, which this replayer
guarantees: after a message that makes the learner fit, it waits until the
learner publishes a ``TaskReward`` whose ``version`` reaches the expected one
before it sends anything else.

Which messages trigger a fit is decided by a *shadow* engine
(:class:`elirl_ros.engine.LearnerEngine`, never stepped, so it only validates):
a message triggers a fit iff it adds demonstrations to the shadow's pending
queue (an accepted demonstration of a described task, or a description that
releases buffered demonstrations). Other messages (descriptions that release
nothing, buffered or rejected demonstrations) cause no fit and are not waited
for: reaching the learner together with later messages cannot change what it
learns -- with one exception, handled by a barrier. The two topics are separate
DDS streams, so a description may overtake a demonstration sent just before it;
if that demonstration belongs to the described task and would have been
buffered, the description would release only part of the buffer and the late
demonstration would cause a second fit. So before a description that releases
buffered demonstrations, the replayer waits until the learner's
``/diagnostics`` (keys ``demonstrations_accepted`` + ``demonstrations_buffered``
of a status named ``<learner namespace>/...``, published about once a second)
show every demonstration sent so far taken in. (A demonstration overtaking its
description is harmless: it is buffered and released by it into the same single
fit.)

Demonstrations of tasks the learner already knows from its knowledge base but
the bag does not describe count as fit-triggering. The expected versions start
at the learner's ``list_tasks`` version; the reward subscription is
``task_rewards`` in the learner's namespace (``--learner-namespace``; default:
the namespace of the replayed ``Demonstration`` topic). If an expected reward
does not come within ``--reward-timeout`` (e.g. the learner's fit failed), the
replayer warns, re-reads the learner's version and goes on.

Rejected messages (fail fast)
-----------------------------
The learner reports every rejected description or demonstration on
``rejections`` in its namespace (``elirl_msgs/Rejection``: source, task_id, the
rejected message's header stamp, reason, message). The replayer matches each
report to the message it sent (source, task_id, ``header.stamp``; the earliest
unmatched one of equal identity), prints which message was rejected and why,
and stops waiting for its reward at once. A description rejected for a task the
learner did not know means that task's demonstrations are only buffered by the
learner and never fitted: the replayer waits for none of them (they count as
rejected, reason ``task_rejected:<reason>``). The summary at the end counts
messages sent, rewarded, rejected and timed out.

``--no-wait-for-rewards`` turns this off (pure rosbag2-style playback; the
learner may then coalesce demonstrations and theta may differ from offline).
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

from elirl_ros import interfaces
from elirl_ros.bag.mcap_io import BagReader, QosProfile
from elirl_ros.core.errors import ElirlError
from elirl_ros.node import qos as _qos
from elirl_ros.node._cli import (counts_text, end_ros_signal_handling, event_printer,
                                 report_crashes, shut_down_under_us, startup_watchdog)

__all__ = ['OUTPUT_TYPES', 'Replayer', 'ReplayError', 'replay_qos', 'main']

#: Rejection.source values (elirl_msgs/Rejection SOURCE_TASK, SOURCE_DEMONSTRATION, SOURCE_FIT).
_SOURCE_TASK, _SOURCE_DEMO, _SOURCE_FIT = 0, 1, 2
_SOURCE_NAMES = {_SOURCE_TASK: 'task description', _SOURCE_DEMO: 'demonstration',
                 _SOURCE_FIT: 'fit'}

TASK_TYPE = interfaces.TASK_TYPE
DEMO_TYPE = interfaces.DEMO_TYPE
FIT_TYPE = interfaces.FIT_TYPE
#: The learner's /diagnostics keys (elirl_ros.node.learner): demonstrations queued
#: for described tasks (released buffered ones included) and demonstrations held
#: for tasks not described yet. Their sum only grows (a released demonstration
#: moves from one to the other), so it tells how many demonstrations the
#: learner has taken in.
DIAG_ACCEPTED = 'demonstrations_accepted'
DIAG_BUFFERED = 'demonstrations_buffered'
#: Types of learner outputs, not replayed unless named with ``topics``.
OUTPUT_TYPES = (interfaces.REWARD_TYPE, interfaces.KNOWLEDGE_BASE_TYPE)


class ReplayError(ElirlError, RuntimeError):
    """Replay could not proceed (no subscriber matched, no learner service, ...)."""


def replay_qos(profiles: Sequence[QosProfile], topic: str = ''):
    """
    Return the rclpy QoS to publish a recorded topic with.

    Parameters
    ----------
    profiles : sequence of elirl_ros.bag.QosProfile
        The topic's recorded offered profiles.
    topic : str
        Its name; with no recorded profile a named topic (:mod:`elirl_ros.node.qos`)
        gets its named profile, any other reliable + volatile keep_last 1000.

    Returns
    -------
    rclpy.qos.QoSProfile
        The single profile if there is one; several are merged: reliable /
        transient_local only if all are, keep_last with the largest depth
        (keep_all if any is keep_all). A recorded history 'unknown' / depth 0
        (what DDS discovery reports for live publishers) gets the named
        profile's depth, or 1000.

    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    profiles = list(profiles)
    if not profiles:
        try:
            return _qos.profile(topic)
        except ValueError:
            return QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
    reliable = all(p.reliability == 'reliable' for p in profiles)
    latched = all(p.durability == 'transient_local' for p in profiles)
    keep_all = any(p.history == 'keep_all' for p in profiles)
    # DDS discovery does not carry history/depth, so bags recorded from live
    # publishers (rosbag2's and ours) say history 'unknown', depth 0: use the
    # named profile's depth then (1000 for other topics).
    depths = [p.depth for p in profiles if p.history == 'keep_last' and p.depth > 0]
    if depths:
        depth = max(depths)
    else:
        try:
            depth = _qos.profile(topic).depth
        except ValueError:
            depth = 1000
    kwargs: Dict[str, Any] = {}
    if len(profiles) == 1:
        v = profiles[0].rmw_values()
        from rclpy.duration import Duration
        from rclpy.qos import LivelinessPolicy
        if v['deadline_ns'] < 2**63 - 1:
            kwargs['deadline'] = Duration(nanoseconds=v['deadline_ns'])
        if v['lifespan_ns'] < 2**63 - 1:
            kwargs['lifespan'] = Duration(nanoseconds=v['lifespan_ns'])
        if v['liveliness'] in (1, 3):
            kwargs['liveliness'] = LivelinessPolicy(v['liveliness'])
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        **kwargs)


def _namespace_of(topic: str) -> str:
    head = topic.rsplit('/', 1)[0]
    return head or '/'


class Replayer:
    """
    Publish a bag's messages (see the module docstring for the rules).

    Parameters
    ----------
    node : rclpy.node.Node
        Publishes (and subscribes to rewards); spun by :meth:`run` through
        ``executor``.
    executor : rclpy.executors.Executor
        An executor that has ``node``.
    bag : str or Path
    topics : sequence of str, optional
        Topics to publish (absolute names as in the bag); default every topic
        whose type is not in :data:`OUTPUT_TYPES`.
    rate : float, optional
        None: as fast as possible; else keep the recorded timing scaled by 1/rate.
    wait_for : int
        Matched subscriptions each publisher waits for before the first message.
    wait_timeout : float
        Seconds to wait for them (and for the learner's service).
    wait_for_rewards : bool
        Wait for the learner's reward after every fit-triggering message. Either
        way, the learner's ``rejections`` are heard and counted in
        :meth:`summary`; without waiting, those that arrive while publishing and
        up to :attr:`NO_WAIT_SETTLE_S` after the last message was acknowledged.
    reward_timeout : float
        Seconds to wait for one reward before warning and going on.
    learner_namespace : str, optional
        Where the learner's ``task_rewards`` / ``list_tasks`` live.
    max_buffered_demos : int
        The learner's buffer bound (its parameter of the same name), used by
        the shadow engine.
    log : callable, optional
        ``log(event, text, **fields)`` for progress.
    group : str, optional
        Publish every TaskDescription and TaskFit with this ``group_id`` (e.g. a
        single-domain bag replayed as one group of a cross-domain learner);
        None: as recorded.

    Raises
    ------
    ValueError
        Bad arguments, unknown topics, types not importable.

    """

    #: Seconds to keep listening for rejections after the last message when not
    #: waiting for rewards (the learner may still be working through its queue).
    NO_WAIT_SETTLE_S = 2.0

    def __init__(self, node, executor, bag, *, topics: Optional[Sequence[str]] = None,
                 rate: Optional[float] = None, wait_for: int = 1, wait_timeout: float = 30.0,
                 wait_for_rewards: bool = True, reward_timeout: float = 120.0,
                 learner_namespace: Optional[str] = None, max_buffered_demos: int = 1000,
                 log=None, progress_every: float = 5.0, group: Optional[str] = None):
        from elirl_ros.node.record import message_class

        if rate is not None and not (isinstance(rate, (int, float)) and rate > 0):
            raise ValueError(f'rate must be a number > 0; got rate={rate!r}')
        if isinstance(wait_for, bool) or not isinstance(wait_for, int) or wait_for < 0:
            raise ValueError(f'wait_for must be an integer >= 0; got wait_for={wait_for!r}')
        for name, value in (('wait_timeout', wait_timeout), ('reward_timeout', reward_timeout)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f'{name} must be a number > 0; got {name}={value!r}')
        self.node = node
        self.executor = executor
        self.bag = str(bag)
        self.rate = rate
        self.wait_for = wait_for
        self.wait_timeout = float(wait_timeout)
        self.wait_for_rewards = bool(wait_for_rewards)
        self.reward_timeout = float(reward_timeout)
        self.max_buffered_demos = max_buffered_demos
        if not (isinstance(progress_every, (int, float)) and progress_every >= 0):
            raise ValueError(f'progress_every must be a number >= 0 (0: never); got '
                             f'progress_every={progress_every!r}')
        self.progress_every = float(progress_every)
        self.group = None if group is None else str(group)
        self.log = log or (lambda event, text, **kw: None)
        with BagReader(self.bag, recover=True) as r:
            self.bag_topics = dict(r.topics)
            if r.recovery is not None:      # what info and learn say of such a bag
                self.log('recovered', r.recovery.warning(self.bag),
                         messages=r.recovery.messages)
        if topics is None:
            chosen = [t for t, info in self.bag_topics.items()
                      if info.type_name not in OUTPUT_TYPES]
        else:
            chosen = list(dict.fromkeys(topics))
            unknown = sorted(set(chosen) - set(self.bag_topics))
            if unknown:
                raise ValueError(f'topics {unknown} are not in bag {self.bag!r}; it has '
                                 f'{sorted(self.bag_topics)}')
        self.topics = tuple(chosen)
        self.publishers: Dict[str, Any] = {}
        for t in self.topics:
            info = self.bag_topics[t]
            cls = message_class(info.type_name)
            self.publishers[t] = node.create_publisher(cls, t, replay_qos(info.qos, t))
        demo_topics = [t for t in self.topics
                       if self.bag_topics[t].type_name in (DEMO_TYPE, FIT_TYPE)]
        if learner_namespace is None:
            if demo_topics:
                learner_namespace = _namespace_of(self.publishers[demo_topics[0]].topic_name)
            else:
                learner_namespace = node.get_namespace()
        self.learner_namespace = learner_namespace
        self.counts: Dict[str, int] = {t: 0 for t in self.topics}
        self.rewards_waited = 0
        self.reward_timeouts = 0
        self.rewarded = 0
        #: message index -> (reason, message) of every sent message the learner rejected
        self.rejected: Dict[int, Tuple[str, str]] = {}
        self._identity: Dict[Tuple[int, str, int], List[int]] = {}
        self._ident_of: List[Optional[Tuple[int, str, int]]] = []
        self._rejected_tasks: Dict[str, str] = {}
        self._known: set = set()
        self._demo_rejects_taken = 0   # demo rejects that lower the learner's taken count
        self._rejection_sub = None
        self._latest_version = -1
        self._learner_taken: Optional[int] = None
        self._taken0 = 0
        self._diag_sub = None
        self._reward_sub: Any = None
        self._list_client: Any = None
        if self.wait_for_rewards and demo_topics:
            from elirl_msgs.msg import TaskReward
            from elirl_msgs.srv import ListTasks
            prefix = '' if learner_namespace == '/' else learner_namespace.rstrip('/')
            self.reward_topic = f'{prefix}/{_qos.TOPIC_TASK_REWARDS}'
            self.list_service = f'{prefix}/{_qos.SERVICE_LIST_TASKS}'
            self._reward_sub = node.create_subscription(
                TaskReward, self.reward_topic, self._on_reward, _qos.task_rewards_qos())
            self._list_client = node.create_client(ListTasks, self.list_service)
            self._diag_prefix = f'{prefix}/'
        else:
            self.wait_for_rewards = False
        if demo_topics:
            # Rejections are heard also without waiting for rewards: the summary
            # counts them either way (any sender can match them, see Rejection.msg).
            from elirl_msgs.msg import Rejection
            prefix = '' if learner_namespace == '/' else learner_namespace.rstrip('/')
            self.rejection_topic = f'{prefix}/{_qos.TOPIC_REJECTIONS}'
            self._rejection_sub = node.create_subscription(
                Rejection, self.rejection_topic, self._on_rejection, _qos.rejections_qos())

    # ----------------------------------------------------------------- helpers
    def _on_reward(self, msg) -> None:
        if msg.version > self._latest_version:
            self._latest_version = int(msg.version)

    def identities(self) -> List[Optional[Tuple[int, str, int]]]:
        """
        Return, per replayed message, its identity ``(source, task_id, stamp_ns)``.

        ``source`` is 0 for a ``TaskDescription``, 1 for a ``Demonstration`` and
        2 for a ``TaskFit`` (``elirl_msgs/Rejection``'s SOURCE_* values),
        ``stamp_ns`` its ``header.stamp``; None for messages of other types.
        """
        from elirl_ros.bag import cdr
        from elirl_ros.convert import stamp_to_ns

        out: List[Optional[Tuple[int, str, int]]] = []
        with BagReader(self.bag, recover=True) as r:
            for m in r.messages(self.topics):
                if m.type_name not in (TASK_TYPE, DEMO_TYPE, FIT_TYPE):
                    out.append(None)
                    continue
                msg = cdr.deserialize(m.data, m.type_name)
                source = {TASK_TYPE: _SOURCE_TASK, DEMO_TYPE: _SOURCE_DEMO}.get(
                    m.type_name, _SOURCE_FIT)
                out.append((source, str(msg.task_id), stamp_to_ns(msg.header.stamp)))
        return out

    def _regrouped(self, msg, type_name: str):
        """Return a decoded message with ``group`` as its group_id (descriptions and fits)."""
        if self.group is None or type_name not in (TASK_TYPE, FIT_TYPE):
            return msg
        import dataclasses
        return dataclasses.replace(msg, group_id=self.group)

    def _payload(self, m) -> bytes:
        """Return what to publish for bag message ``m``: its CDR, regrouped if asked."""
        if self.group is None or m.type_name not in (TASK_TYPE, FIT_TYPE):
            return m.data
        from elirl_ros.bag import cdr
        return cdr.serialize(self._regrouped(cdr.deserialize(m.data, m.type_name),
                                             m.type_name), m.type_name)

    def _on_rejection(self, msg) -> None:
        from elirl_ros.convert import stamp_to_ns
        key = (int(msg.source), str(msg.task_id), stamp_to_ns(msg.source_header.stamp))
        waiting = self._identity.get(key)
        if not waiting:
            return          # not one of ours (another sender), or not sent yet
        i = waiting.pop(0)
        reason, text = str(msg.reason), str(msg.message)
        self.rejected[i] = (reason, text)
        what = _SOURCE_NAMES.get(key[0], f'source {key[0]}')
        if key[0] == _SOURCE_TASK and key[1] not in self._known:
            self._rejected_tasks.setdefault(key[1], reason)
        if key[0] == _SOURCE_DEMO and reason != 'fit_failed':
            self._demo_rejects_taken += 1
        self.log('rejected', f'message {i + 1} ({what} of task {key[1]!r}, stamp {key[2]}) '
                 f'rejected by the learner ({reason}): {text}', index=i + 1, source=what,
                 task_id=key[1], stamp_ns=key[2], reason=reason, message=text)

    def _spin_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0:
                return bool(predicate())
            self.executor.spin_once(timeout_sec=min(0.05, left))
        return True

    def _learner_state(self):
        from elirl_msgs.srv import ListTasks
        if not self._list_client.wait_for_service(timeout_sec=self.wait_timeout):
            raise ReplayError(
                f'no learner service {self.list_service} within {self.wait_timeout} s; start '
                'the learner (or pass --learner-namespace, or --no-wait-for-rewards)')
        future = self._list_client.call_async(ListTasks.Request())
        if not self._spin_until(future.done, self.wait_timeout) or future.result() is None:
            raise ReplayError(f'{self.list_service} did not answer within '
                              f'{self.wait_timeout} s')
        res = future.result()
        return int(res.version), set(res.task_ids)

    def wait_for_subscribers(self) -> None:
        """
        Wait until every publisher has ``wait_for`` matched subscriptions.

        Raises
        ------
        ReplayError
            Naming the topics that were not matched in time.

        """
        if self.wait_for == 0:
            return
        missing = lambda: [p.topic_name for p in self.publishers.values()  # noqa: E731
                           if p.get_subscription_count() < self.wait_for]
        resolved = [p.topic_name for p in self.publishers.values()]   # after remapping
        self.log('waiting', f'waiting for {self.wait_for} subscriber(s) on '
                 f'{", ".join(resolved)}', topics=resolved)
        if not self._spin_until(lambda: not missing(), self.wait_timeout):
            raise ReplayError(
                f'topics {missing()} have fewer than {self.wait_for} matched subscriptions '
                f'after {self.wait_timeout} s (is the learner running, in the same '
                'ROS_DOMAIN_ID and namespace?)')

    # ----------------------------------------------------------------- plan
    def plan(self, known_tasks=()) -> List[Tuple[bool, Optional[int]]]:
        """
        Decide, per replayed message, whether the learner will fit after it.

        Runs the shadow engine (validation only, never stepped) over the bag.

        Parameters
        ----------
        known_tasks : iterable of str
            Tasks the learner already knows (from its knowledge base): their
            demonstrations count as fit-triggering even if the bag does not
            describe them.

        Returns
        -------
        list of (bool, int or None)
            For message i (in replay order): whether it triggers a fit, and, for
            a description that releases buffered demonstrations, how many
            demonstrations (accepted + buffered, counted from the start of the
            replay) the learner must have taken in before it is sent (else None).

        """
        from elirl_ros.bag import cdr
        from elirl_ros.convert import demo_from_msg, fit_from_msg, task_spec_from_msg
        from elirl_ros.engine import EngineConfig, LearnerEngine

        known = set(known_tasks)
        # cross_domain: the groups' own dimensions are accepted; a single-domain learner's
        # feature_dim_mismatch then comes back as a rejection, which ends that wait
        shadow = LearnerEngine(EngineConfig(max_buffered_demos=self.max_buffered_demos,
                                            cross_domain=True))
        out: List[Tuple[bool, Optional[int]]] = []
        with BagReader(self.bag, recover=True) as r:
            for m in r.messages(self.topics):
                if m.type_name not in (TASK_TYPE, DEMO_TYPE, FIT_TYPE):
                    out.append((False, None))
                    continue
                pending = shadow.n_pending + shadow.stats()['fits_pending']
                taken = shadow.stats()['demos_accepted'] + shadow.n_buffered
                msg = self._regrouped(cdr.deserialize(m.data, m.type_name), m.type_name)
                if m.type_name == TASK_TYPE:
                    shadow.submit_task(task_spec_from_msg(msg))
                    fits = shadow.n_pending + shadow.stats()['fits_pending'] > pending
                    out.append((fits, taken if fits else None))
                elif m.type_name == FIT_TYPE:
                    # A received fit is one ELIRL update (never coalesced). The
                    # shadow does not know the learner's base learner: a fit it
                    # refuses only for that is expected to be applied.
                    sub = shadow.submit_fit(fit_from_msg(msg))
                    fits = (sub.status == 'accepted' or sub.reason == 'base_learner_mismatch'
                            or (sub.status == 'buffered' and str(msg.task_id) in known))
                    out.append((fits, None))
                else:
                    sub = shadow.submit_demo(demo_from_msg(msg))
                    fits = shadow.n_pending > pending or (
                        sub.status == 'buffered' and str(msg.task_id) in known)
                    out.append((fits, None))
        return out

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if not status.name.startswith(self._diag_prefix):
                continue
            values = {kv.key: kv.value for kv in status.values}
            try:
                self._learner_taken = int(values[DIAG_ACCEPTED]) + int(values[DIAG_BUFFERED])
            except (KeyError, ValueError):
                continue

    def _wait_taken(self, n: int) -> bool:
        """Wait until the learner's diagnostics show ``n`` more demonstrations taken in."""
        return self._spin_until(
            lambda: self._learner_taken is not None
            and self._learner_taken + self._demo_rejects_taken >= self._taken0 + n,
            self.reward_timeout)

    # ----------------------------------------------------------------- run
    def run(self) -> Dict[str, int]:
        """
        Publish the bag; return messages published per topic.

        Raises
        ------
        ReplayError
            No subscriber matched in time, or no learner service when waiting
            for rewards.

        """
        from rclpy.duration import Duration

        self.wait_for_subscribers()
        plan = None
        expected = 0
        idents = self.identities() if self._rejection_sub is not None else []
        if self.wait_for_rewards:
            base, known = self._learner_state()
            self._known = set(known)
            expected = base
            self._latest_version = max(self._latest_version, base)
            plan = self.plan(known)
            fits = sum(f for f, _ in plan)
            barriers = sum(b is not None for _, b in plan)
            self.log('learner', f'learner at version {base} with {len(known)} task(s); '
                     f'{fits} fits expected, waiting for {self.reward_topic} after each',
                     version=base, tasks=len(known), fits=fits, barriers=barriers)
            if barriers:
                self._start_diagnostics()
        since_ack = {t: 0 for t in self.topics}
        t0_wall = time.monotonic()
        t0_bag = None
        total = sum(self.bag_topics[t].message_count for t in self.topics)
        next_progress = t0_wall + self.progress_every
        with BagReader(self.bag, recover=True) as r:
            for i, m in enumerate(r.messages(self.topics)):
                now = time.monotonic()
                if self.progress_every and now >= next_progress:
                    next_progress = now + self.progress_every
                    self._progress(i, total, now - t0_wall)
                if self.rate is not None:
                    if t0_bag is None:
                        t0_bag = m.log_time_ns
                    target = t0_wall + (m.log_time_ns - t0_bag) / 1e9 / self.rate
                    self._spin_until(lambda: time.monotonic() >= target,
                                     max(0.0, target - time.monotonic()) + 0.01)
                fits, barrier = plan[i] if plan is not None else (False, None)
                if barrier is not None and not self._wait_taken(barrier):
                    self.log('barrier_timeout',
                             f'warning: the learner did not report {barrier} demonstration(s) '
                             f'taken in on /diagnostics within {self.reward_timeout} s '
                             f'before message {i + 1} ({m.topic}); going on', expected=barrier)
                ident = idents[i] if idents else None
                if ident is not None:
                    self._identity.setdefault(ident, []).append(i)
                pub = self.publishers[m.topic]
                pub.publish(self._payload(m))
                self.counts[m.topic] += 1
                if fits and ident is not None and ident[0] in (_SOURCE_DEMO, _SOURCE_FIT) \
                        and ident[1] in self._rejected_tasks:
                    # Its task's description was rejected: the learner only buffers it.
                    reason = f'task_rejected:{self._rejected_tasks[ident[1]]}'
                    self.rejected[i] = (reason, f'the description of task {ident[1]!r} was '
                                                'rejected; the learner buffers its '
                                                'demonstrations and fits none')
                    self._identity[ident].remove(i)
                    fits = False
                if fits:
                    expected += 1
                    self.rewards_waited += 1
                    if not self._spin_until(
                            lambda: self._latest_version >= expected or i in self.rejected
                            or (ident is not None and ident[0] in (_SOURCE_DEMO, _SOURCE_FIT)
                                and ident[1] in self._rejected_tasks),
                            self.reward_timeout):
                        self.reward_timeouts += 1
                        base, _ = self._learner_state()
                        self.log('reward_timeout',
                                 f'warning: no reward with version >= {expected} on '
                                 f'{self.reward_topic} within {self.reward_timeout} s after '
                                 f'message {i + 1} ({m.topic}); learner at version {base}; '
                                 'going on', expected=expected, version=base)
                        expected = base
                    elif self._latest_version >= expected:
                        self.rewarded += 1
                    else:          # rejected: the learner will not fit for it
                        expected -= 1
                        if i not in self.rejected and ident is not None:
                            reason = f'task_rejected:{self._rejected_tasks[ident[1]]}'
                            self.rejected[i] = (reason, f'the description of task '
                                                        f'{ident[1]!r} was rejected')
                        self.log('not_waiting', f'message {i + 1} ({m.topic}) will not be '
                                 f'fitted ({self.rejected[i][0]}); not waiting for its '
                                 'reward', index=i + 1, reason=self.rejected[i][0])
                elif plan is None and self.rate is None:
                    since_ack[m.topic] += 1
                    if since_ack[m.topic] >= max(1, pub.qos_profile.depth // 2):
                        pub.wait_for_all_acked(Duration(seconds=self.wait_timeout))
                        since_ack[m.topic] = 0
        for t, pub in self.publishers.items():
            if not pub.wait_for_all_acked(Duration(seconds=self.wait_timeout)):
                self.log('unacked', f'warning: {t}: not every message was acknowledged '
                         f'within {self.wait_timeout} s', topic=t)
        if self._rejection_sub is not None:
            # Rejects of the last messages still in flight. Not waiting for rewards,
            # the learner may still be working through its queue: listen longer.
            self._spin_until(lambda: False,
                             0.3 if self.wait_for_rewards else self.NO_WAIT_SETTLE_S)
        return dict(self.counts)

    def _progress(self, done: int, total: int, elapsed: float) -> None:
        """Report how far the replay is: messages sent of ``total``, rewards, ETA."""
        eta = elapsed / done * (total - done) if done else float('nan')
        rewards = (f', {self.rewards_waited} rewards received' if self.wait_for_rewards
                   else '')
        late = f', {self.reward_timeouts} timed out' if self.reward_timeouts else ''
        self.log('progress', f'progress: {done}/{total} messages ({100.0 * done / total:.0f} %)'
                 f'{rewards}{late} in {elapsed:.1f} s; about {eta:.0f} s left',
                 sent=done, total=total, seconds=round(elapsed, 3),
                 rewards_waited=self.rewards_waited, reward_timeouts=self.reward_timeouts)

    def summary(self) -> Dict[str, int]:
        """
        Return the counts after :meth:`run`.

        Messages ``sent``, ``rewarded`` (fit-triggering messages whose reward
        came), ``rejected`` (messages the learner rejected, and demonstrations of
        a task whose description it rejected) and ``timed_out`` (rewards not
        received within ``reward_timeout``).
        """
        return {'sent': sum(self.counts.values()), 'rewarded': self.rewarded,
                'rejected': len(self.rejected), 'timed_out': self.reward_timeouts}

    def _start_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self._diag_sub = self.node.create_subscription(
            DiagnosticArray, _qos.TOPIC_DIAGNOSTICS, self._on_diagnostics,
            _qos.diagnostics_qos())
        if not self._spin_until(lambda: self._learner_taken is not None, self.wait_timeout):
            raise ReplayError(
                f'the bag has demonstrations before their task description; replaying it '
                f'exactly needs the learner\'s {_qos.TOPIC_DIAGNOSTICS} ({DIAG_ACCEPTED}, '
                f'{DIAG_BUFFERED} in a '
                f'status named {self._diag_prefix}...), which did not arrive within '
                f'{self.wait_timeout} s')
        self._taken0 = int(self._learner_taken or 0)

    def close(self) -> None:
        """Destroy the publishers, subscription and client."""
        for pub in self.publishers.values():
            self.node.destroy_publisher(pub)
        self.publishers = {}
        if self._reward_sub is not None:
            self.node.destroy_subscription(self._reward_sub)
            self._reward_sub = None
        if self._list_client is not None:
            self.node.destroy_client(self._list_client)
            self._list_client = None
        if self._diag_sub is not None:
            self.node.destroy_subscription(self._diag_sub)
            self._diag_sub = None
        if self._rejection_sub is not None:
            self.node.destroy_subscription(self._rejection_sub)
            self._rejection_sub = None


def interrupted_summary(replayer: 'Replayer') -> str:
    """Return what a replay stopped part-way had done: messages sent of the bag's, outcomes."""
    summary = replayer.summary()
    total = sum(replayer.bag_topics[t].message_count for t in replayer.topics)
    return (f'{summary["sent"]} of {total} messages sent: {summary["rewarded"]} rewarded, '
            f'{summary["rejected"]} rejected, {summary["timed_out"]} timed out')


def _parse(argv):
    p = argparse.ArgumentParser(
        prog='replay', description='Publish a bag\'s messages (raw CDR) with the recorded '
        'QoS, waiting for subscribers and (default) for the learner\'s rewards.')
    p.add_argument('bag', help='the .mcap file')
    pace = p.add_mutually_exclusive_group()
    pace.add_argument('--rate', type=float, default=None,
                      help='keep the recorded timing, sped up by this factor')
    pace.add_argument('--timing', action='store_true', help='keep the recorded timing')
    p.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                   help='topics to publish (default: all but TaskReward/KnowledgeBase)')
    p.add_argument('--wait-for', type=int, default=1, metavar='N',
                   help='matched subscriptions each topic waits for (default 1; 0: none)')
    p.add_argument('--wait-timeout', type=float, default=30.0,
                   help='seconds to wait for subscribers / the learner (default 30)')
    p.add_argument('--wait-for-rewards', action=argparse.BooleanOptionalAction, default=True,
                   help='wait for the learner\'s reward after each fit-triggering message '
                        '(default; makes the result bit-identical to offline learning)')
    p.add_argument('--reward-timeout', type=float, default=120.0,
                   help='seconds to wait for one reward before warning (default 120)')
    p.add_argument('--learner-namespace', default=None,
                   help='namespace of the learner (default: that of the demonstrations topic)')
    p.add_argument('--group', default=None, metavar='NAME',
                   help='publish every task description (and TaskFit) in group NAME, e.g. '
                        'a single-domain bag as one group of a cross_domain learner '
                        '(default: the groups recorded)')
    p.add_argument('--max-buffered-demos', type=int, default=1000,
                   help="the learner's max_buffered_demos parameter (default 1000)")
    p.add_argument('--progress-every', type=float, default=5.0, metavar='S',
                   help='print progress every S seconds of a long replay (default 5; 0: never)')
    p.add_argument('--json', action='store_true', help='print JSON event lines')
    args = p.parse_args(argv)
    if args.progress_every < 0:
        p.error(f'--progress-every must be >= 0; got {args.progress_every}')
    if args.rate is not None and not args.rate > 0:
        p.error(f'--rate must be > 0; got {args.rate}')
    if args.timing:
        args.rate = 1.0
    if args.wait_for < 0:
        p.error(f'--wait-for must be >= 0; got {args.wait_for}')
    return args


def main(argv=None):
    """Entry point of ``ros2 run elirl_ros replay``; returns the exit code."""
    report_crashes()
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from elirl_ros.bag.mcap_io import BagError

    argv = sys.argv if argv is None else argv
    args = _parse(rclpy.utilities.remove_ros_args(argv)[1:])

    say = event_printer(args.json)

    with startup_watchdog():             # a start that hangs prints its stacks, exits 1
        rclpy.init(args=argv)
        node = rclpy.create_node('elirl_replay')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    replayer = None
    try:
        replayer = Replayer(
            node, executor, args.bag, topics=args.topics, rate=args.rate,
            wait_for=args.wait_for, wait_timeout=args.wait_timeout,
            wait_for_rewards=args.wait_for_rewards, reward_timeout=args.reward_timeout,
            learner_namespace=args.learner_namespace,
            max_buffered_demos=args.max_buffered_demos, log=say,
            progress_every=args.progress_every, group=args.group)
        t0 = time.monotonic()
        counts = replayer.run()
        elapsed = time.monotonic() - t0
        total = sum(counts.values())
        head = f'replayed {total} messages from {args.bag} in {elapsed:.2f} s'
        summary = replayer.summary()
        if replayer.wait_for_rewards:
            late = (f', {replayer.reward_timeouts} timed out' if replayer.reward_timeouts
                    else '')
            head += f' ({replayer.rewards_waited} rewards waited for{late})'
            reasons = collections.Counter(r for r, _ in replayer.rejected.values())
            why = (' (' + ', '.join(f'{n} {r}' for r, n in sorted(reasons.items())) + ')'
                   if reasons else '')
            head += (f'; summary: {summary["sent"]} sent, {summary["rewarded"]} rewarded, '
                     f'{summary["rejected"]} rejected{why}, {summary["timed_out"]} timed out')
        say('done', counts_text(head, counts), counts=counts, messages=total, seconds=elapsed,
            rewards_waited=replayer.rewards_waited, reward_timeouts=replayer.reward_timeouts,
            **summary)
        if summary['sent'] == 0:
            print(f'replay: error: {args.bag} has no message to replay on {replayer.topics}',
                  file=sys.stderr)
            return 1
        if summary['rejected'] >= summary['sent']:
            print(f'replay: error: the learner accepted none of the {summary["sent"]} '
                  'messages sent (see the rejections above)', file=sys.stderr)
            return 1
        return 0
    except (ValueError, BagError, ReplayError) as exc:
        print(f'replay: error: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException, RuntimeError) as exc:
        if isinstance(exc, RuntimeError) and not shut_down_under_us(exc):
            raise
        print('replay: interrupted' + (f' after {interrupted_summary(replayer)}'
                                       if replayer is not None else ''), file=sys.stderr)
        return 130
    finally:
        end_ros_signal_handling()       # before anything is destroyed
        if replayer is not None:
            replayer.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == '__main__':
    sys.exit(main())
