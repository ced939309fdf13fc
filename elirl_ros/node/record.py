"""
Record elirl_ros topics into a rosbag2-compatible MCAP bag (``ros2 run elirl_ros record``).

    record OUT.mcap [--topics T [T ...]] [--count N] [--duration S]
                    [--compression none|zstd|lz4] [--json] [--ros-args ...]

By default it records the learner's four topics, as RELATIVE names resolved in
the recorder's namespace (so ``--ros-args -r __ns:=/robot1`` records
``/robot1/tasks`` etc.): ``tasks``, ``demonstrations``, ``task_rewards`` and
``knowledge_base``. ``--topics`` replaces that list (relative or absolute names).

How it records
--------------
* Subscriptions are RAW (``create_subscription(..., raw=True)``): the CDR bytes
  that arrive are written unchanged with :class:`elirl_ros.bag.BagWriter`
  (rosbag2 Jazzy MCAP layout), with the receive time as log and publish time
  (rclpy's raw callbacks carry no source timestamp).
* A topic whose last name component is one of the node layer's named topics
  (:mod:`elirl_ros.node.qos`) is subscribed at start with that type and the
  named QoS (reliable; transient_local for the latched ``tasks``,
  ``task_rewards`` and ``knowledge_base``, so their history is received). Any
  other topic is subscribed once discovery shows a publisher of it, with its
  graph type and a QoS adapted to the offered ones (reliable / transient_local
  only if every publisher offers it, as rosbag2 does).
* A topic enters the bag with its first message; its ``offered_qos_profiles``
  metadata are the profiles of its publishers at that moment
  (``get_publishers_info_by_topic``; as in rosbag2, DDS discovery reports
  history ``unknown`` and depth 0 for them), falling back to our
  subscription's profile if the graph does not list one yet; its
  ``topic_type_hash`` is the RIHS01 hash the publishers announce (else the one
  :mod:`elirl_ros.bag.schemas` computes).
* It stops on SIGINT / SIGTERM, after ``--count`` messages or after
  ``--duration`` seconds; the bag is finalised (summary, rosbag2 metadata) in
  every case, and a summary of what was recorded is printed. If the bag cannot
  be written (a full disk) it stops at once with exit code 1, saying how many
  messages are safe in closed chunks.

What a crash can lose
---------------------
Messages are written into MCAP chunks; a chunk is closed and handed to the OS
(so it survives SIGKILL of the recorder; ``fsync`` only at the end) after
``flush_every_messages`` messages, or once ``flush_interval_s`` seconds passed
since the last flush (checked on every message and every 0.1 s), or at 768 KiB.
A recorder killed (or a disk that fills up) loses at most the open chunk: fewer
than ``flush_every_messages`` messages, received in the last
``flush_interval_s`` + 0.1 s. The rest is read back with ``python -m
elirl_ros.bag info|learn`` (which say the bag was not closed and how many
messages they recovered) and copied to a closed bag with ``python -m
elirl_ros.bag recover BAG OUT``. ROS parameters (``--ros-args -p NAME:=VALUE``):

* ``flush_every_messages`` (int, default 100; 0: no count bound);
* ``flush_interval_s`` (float, default 1.0; 0: no time bound).

With ``--json`` it prints one JSON line per event instead of text:
``{"event": "ready", "topics": [...]}`` once subscribed to the named topics,
``{"event": "subscribed", "topic": ..., "type": ...}`` for each subscription,
``{"event": "matched", "topic": ..., "publishers": N}`` each time the number of
publishers a subscription is connected to changes (a publisher's samples reach
the bag only once it is matched: a client that must not lose the first messages
of a volatile topic, or of a latched one with depth 1, waits for this),
``{"event": "message", "topic": ..., "size": ...}`` for each recorded message,
``{"event": "flushed", "messages": N}`` each time the first N messages are safe
on disk (a chunk closed) and ``{"event": "done", "path": ..., "counts": {...},
"messages": N}``.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from elirl_ros.bag.mcap_io import BagWriteError, BagWriter, QosProfile
from elirl_ros.node import qos as _qos
from elirl_ros.node._cli import counts_text, event_printer, report_crashes, startup_watchdog

__all__ = ['DEFAULT_TOPICS', 'PARAMETERS', 'Recorder', 'message_class', 'adapted_qos',
           'main']

#: Topics recorded by default (relative names).
#: ``task_fits`` (fits from fitters) is recorded when named (``--topics ... task_fits``):
#: its type and QoS come from the interface table like the defaults'.
DEFAULT_TOPICS = (_qos.TOPIC_TASKS, _qos.TOPIC_DEMONSTRATIONS, _qos.TOPIC_TASK_REWARDS,
                  _qos.TOPIC_KNOWLEDGE_BASE)

#: The recorder's ROS parameters: name -> (default, description).
PARAMETERS = {
    'flush_every_messages': (100, 'close the open MCAP chunk (safe from a crash) after this '
                                  'many messages; 0: only by time and size'),
    'flush_interval_s': (1.0, 'close the open MCAP chunk once this many seconds passed since '
                              'the last one; 0: only by count and size'),
}
#: How often the recorder checks ``flush_interval_s`` between messages (seconds).
FLUSH_CHECK_PERIOD_S = 0.1


def message_class(type_name: str):
    """
    Import the rclpy message class of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

    Raises
    ------
    ValueError
        If the name is malformed or the package is not importable.

    """
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts) or parts[1] != 'msg':
        raise ValueError(f"message type must be 'pkg/msg/Type'; got {type_name!r}")
    try:
        module = importlib.import_module(f'{parts[0]}.msg')
        return getattr(module, parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {type_name!r} is not importable here '
                         f'({type(exc).__name__}: {exc}); is its package built and sourced?'
                         ) from None


def _known_name(topic: str) -> Optional[str]:
    key = topic.rstrip('/').rsplit('/', 1)[-1]
    return key if key in _qos.PROFILES and key != 'diagnostics' else None


def adapted_qos(offered: Sequence, depth: int = 1000):
    """
    Choose a subscription QoS compatible with every offered profile (rosbag2's rule).

    Parameters
    ----------
    offered : sequence of rclpy.qos.QoSProfile
        The publishers' profiles (may be empty).
    depth : int
        Keep-last depth of the subscription.

    Returns
    -------
    rclpy.qos.QoSProfile
        Reliable if every publisher is reliable (else best effort),
        transient_local if every publisher is (else volatile); an empty
        ``offered`` gives reliable + volatile.

    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    offered = list(offered)
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder:
    """
    Subscribe (raw) to topics and write what arrives into a bag.

    Parameters
    ----------
    node : rclpy.node.Node
        The node to subscribe with (spun by the caller).
    writer : elirl_ros.bag.BagWriter
        An open writer; :meth:`close` closes it.
    topics : sequence of str
        Relative or absolute topic names (resolved in ``node``'s namespace).
    max_count : int, optional
        Stop (``done`` becomes True) after this many messages.
    on_event : callable, optional
        Called as ``on_event(name, **fields)`` for 'subscribed' / 'matched' /
        'message' / 'flushed'.

    Attributes
    ----------
    counts : dict of str to int
        Messages recorded per resolved topic.
    done : bool
        True once ``max_count`` messages were recorded, or the bag could not be
        written (then ``error`` holds why).
    flushed : int
        Messages safe on disk (in closed chunks) so far.

    """

    def __init__(self, node, writer: BagWriter, topics: Sequence[str] = DEFAULT_TOPICS, *,
                 max_count: Optional[int] = None, on_event=None):
        if max_count is not None and (isinstance(max_count, bool) or max_count < 1):
            raise ValueError(f'max_count must be an integer >= 1; got max_count={max_count!r}')
        self.node = node
        self.writer = writer
        self.max_count = max_count
        self.on_event = on_event or (lambda name, **kw: None)
        self.counts: Dict[str, int] = {}
        self.total = 0
        self.done = False
        self._types: Dict[str, str] = {}
        self._subs: Dict[str, Any] = {}
        self._added: set = set()
        self._failed: set = set()
        self._waiting: List[str] = []
        resolved = []
        for name in topics:
            full = node.resolve_topic_name(name)
            if full not in resolved:
                resolved.append(full)
        self.topics = tuple(resolved)
        for full in self.topics:
            key = _known_name(full)
            if key is not None:
                self._subscribe(full, _qos.TOPIC_TYPES[key], _qos.profile(key))
            else:
                self._waiting.append(full)
        self._timer = None
        if self._waiting:
            self._timer = node.create_timer(0.1, self._discover)
        self.flushed = 0
        self.error: Optional[BagWriteError] = None
        self._flush_timer = None
        if writer.flush_interval_s is not None:
            self._flush_timer = node.create_timer(
                min(FLUSH_CHECK_PERIOD_S, writer.flush_interval_s), self._check_flush)

    @property
    def subscribed(self) -> tuple:
        """Resolved topics subscribed so far."""
        return tuple(self._subs)

    @property
    def waiting(self) -> tuple:
        """Resolved topics not yet discovered (no publisher seen)."""
        return tuple(self._waiting)

    def _subscribe(self, topic: str, type_name: str, profile) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks
        cls = message_class(type_name)
        self._types[topic] = type_name
        self.counts.setdefault(topic, 0)

        def matched(info, t=topic):
            self.on_event('matched', topic=t, publishers=int(info.current_count))
        self._subs[topic] = self.node.create_subscription(
            cls, topic, lambda data, t=topic: self._on_message(t, data), profile, raw=True,
            event_callbacks=SubscriptionEventCallbacks(matched=matched))
        self.on_event('subscribed', topic=topic, type=type_name)

    def _discover(self) -> None:
        graph = dict(self.node.get_topic_names_and_types())
        for topic in list(self._waiting):
            types = graph.get(topic)
            if not types:
                continue
            infos = self.node.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            if len(types) > 1:
                self.node.get_logger().warning(
                    f'topic {topic} has several types {types}; recording {types[0]}')
            self._waiting.remove(topic)
            try:
                self._subscribe(topic, types[0], adapted_qos([i.qos_profile for i in infos]))
            except ValueError as exc:
                self.node.get_logger().error(f'cannot record {topic}: {exc}')
        if not self._waiting and self._timer is not None:
            self._timer.cancel()

    def _check_flush(self) -> None:
        """Flush when the writer's policy says so; report what is now safe on disk."""
        if not self.writer.closed:
            try:
                self.writer.maybe_flush()
            except BagWriteError as exc:
                self._write_failed(exc)
                return
            self._note_flushed()

    def _write_failed(self, exc: BagWriteError) -> None:
        self.error = exc
        self.done = True
        self.node.get_logger().error(str(exc))

    def _note_flushed(self) -> None:
        if not self.writer.closed and self.writer.unflushed == 0 and self.total > self.flushed:
            self.flushed = self.total
            self.on_event('flushed', messages=self.flushed)

    def _offered(self, topic: str):
        """Return the publishers' offered profiles and the type hash they announce."""
        out: List[QosProfile] = []
        type_hash = None
        for info in self.node.get_publishers_info_by_topic(topic):
            digest = str(getattr(info, 'topic_type_hash', ''))
            if type_hash is None and digest.startswith('RIHS01_'):
                type_hash = digest
            try:
                out.append(QosProfile.from_rclpy(info.qos_profile))
            except ValueError:
                continue
        if not out:
            out.append(QosProfile.from_rclpy(self._subs[topic].qos_profile))
        return out, type_hash

    def _on_message(self, topic: str, data: bytes) -> None:
        if self.done or self.writer.closed or topic in self._failed:
            return
        if topic not in self._added:
            profiles, type_hash = self._offered(topic)
            try:
                self.writer.add_topic(topic, self._types[topic], profiles, type_hash=type_hash)
            except ValueError as exc:   # e.g. no .msg definition found for the schema
                self._failed.add(topic)
                self.node.get_logger().error(f'cannot record {topic}: {exc}')
                return
            self._added.add(topic)
        try:
            self.writer.write(topic, bytes(data), self.node.get_clock().now().nanoseconds)
        except BagWriteError as exc:    # disk full, file too large, I/O error: stop
            self._write_failed(exc)
            return
        self.counts[topic] += 1
        self.total += 1
        self.on_event('message', topic=topic, size=len(data))
        self._note_flushed()
        if self.max_count is not None and self.total >= self.max_count:
            self.done = True

    def close(self) -> None:
        """Destroy the subscriptions and finalise the bag (safe to call twice)."""
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
        self._subs = {}
        for name in ('_timer', '_flush_timer'):
            if getattr(self, name) is not None:
                self.node.destroy_timer(getattr(self, name))
                setattr(self, name, None)
        self.writer.close()


def _parse(argv):
    params = '; '.join(f'{k} (default {d}): {text}' for k, (d, text) in PARAMETERS.items())
    p = argparse.ArgumentParser(
        prog='record', description='Record elirl_ros topics (raw CDR) into a rosbag2 '
        'MCAP bag.', epilog=f'default topics: {" ".join(DEFAULT_TOPICS)}. ROS parameters '
        f'(--ros-args -p NAME:=VALUE): {params}.')
    p.add_argument('out', help='the .mcap file to create (never overwritten)')
    p.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                   help='topics to record (relative names resolve in the node namespace)')
    p.add_argument('--count', type=int, default=None,
                   help='stop after this many messages in total')
    p.add_argument('--duration', type=float, default=None,
                   help='stop after this many seconds')
    p.add_argument('--compression', choices=('none', 'zstd', 'lz4'), default='none',
                   help="MCAP chunk compression (rosbag2's default: none)")
    p.add_argument('--json', action='store_true', help='print JSON event lines')
    args = p.parse_args(argv)
    if args.count is not None and args.count < 1:
        p.error(f'--count must be >= 1; got {args.count}')
    if args.duration is not None and not args.duration > 0:
        p.error(f'--duration must be > 0; got {args.duration}')
    return args


def _flush_parameters(node) -> tuple:
    """
    Declare the recorder's parameters; return ``(flush_every, flush_interval_s)`` for the writer.

    Raises
    ------
    ValueError
        On a negative value or a value of the wrong type, naming the parameter.

    """
    from rcl_interfaces.msg import ParameterDescriptor
    kinds = {int: ('an integer', (int,)), float: ('a number', (int, float))}
    values = {}
    for name, (default, text) in PARAMETERS.items():
        what, types = kinds[type(default)]
        value = node.declare_parameter(
            name, default, ParameterDescriptor(description=text, dynamic_typing=True)).value
        if isinstance(value, bool) or not isinstance(value, types) or value < 0:
            raise ValueError(f'parameter {name} must be {what} >= 0 (default {default}); '
                             f'got {value!r}')
        values[name] = value
    every, interval = values['flush_every_messages'], values['flush_interval_s']
    return (every or None), (float(interval) or None)


def main(argv=None):
    """Entry point of ``ros2 run elirl_ros record``; returns the exit code."""
    report_crashes()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    argv = sys.argv if argv is None else argv
    args = _parse(rclpy.utilities.remove_ros_args(argv)[1:])

    say = event_printer(args.json)

    try:
        writer = BagWriter(args.out, compression=args.compression)
    except (ValueError, OSError) as exc:
        print(f'record: error: {exc}', file=sys.stderr)
        return 2

    stop: Dict[str, Optional[str]] = {'signal': None}

    def on_signal(signum, _frame):
        stop['signal'] = signal.Signals(signum).name

    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    recorder = None
    try:
        with startup_watchdog():         # a start that hangs prints its stacks, exits 1
            node = rclpy.create_node('elirl_recorder')
        try:
            writer.set_flush_policy(*_flush_parameters(node))
        except ValueError as exc:
            print(f'record: error: {exc}', file=sys.stderr)
            writer.close()
            Path(args.out).unlink(missing_ok=True)   # the empty bag created above
            return 2

        def on_event(name, **fields):
            if args.json:   # 'subscribed', 'matched', 'message' per message, 'flushed'
                say(name, None, **fields)

        recorder = Recorder(node, writer, args.topics or DEFAULT_TOPICS, max_count=args.count,
                            on_event=on_event)
        say('ready', f'recording {", ".join(recorder.topics)} to {args.out} '
            '(Ctrl-C to stop)', topics=list(recorder.topics), path=args.out,
            waiting=list(recorder.waiting))
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        reason = 'count'
        while not recorder.done:
            if stop['signal'] is not None:
                reason = stop['signal']
                break
            if t_end is not None and time.monotonic() >= t_end:
                reason = 'duration'
                break
            executor.spin_once(timeout_sec=0.05)
        if recorder.error is not None:
            reason = 'write error'
        try:
            recorder.close()
        except BagWriteError as exc:    # the summary could not be written
            recorder.error = recorder.error or exc
            reason = 'write error'
        counts = {t: n for t, n in recorder.counts.items()}
        text = counts_text(f'recorded {recorder.total} messages to {args.out} '
                           f'(stopped: {reason})', counts)
        say('done', text, path=args.out, counts=counts, messages=recorder.total,
            reason=reason, flushed=recorder.flushed)
        if recorder.error is not None:
            print(f'record: error: {recorder.error}', file=sys.stderr)
            return 1
        return 0
    finally:
        try:
            if recorder is not None:
                recorder.close()
            else:
                writer.close()
        except BagWriteError:
            pass                        # reported above, or the run failed already
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == '__main__':
    sys.exit(main())
