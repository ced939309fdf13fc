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
  every case, and a summary of what was recorded is printed.

With ``--json`` it prints one JSON line per event instead of text:
``{"event": "ready", "topics": [...]}`` once subscribed to the named topics,
``{"event": "subscribed", "topic": ..., "type": ...}`` for each subscription,
``{"event": "message", "topic": ..., "size": ...}`` for each recorded message
and ``{"event": "done", "path": ..., "counts": {...}, "messages": N}``.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from typing import Dict, List, Optional, Sequence

from elirl_ros.bag.mcap_io import BagWriter, QosProfile
from elirl_ros.node import qos as _qos
from elirl_ros.node._cli import counts_text, event_printer

__all__ = ['DEFAULT_TOPICS', 'Recorder', 'message_class', 'adapted_qos', 'main']

#: Topics recorded by default (relative names).
DEFAULT_TOPICS = (_qos.TOPIC_TASKS, _qos.TOPIC_DEMONSTRATIONS, _qos.TOPIC_TASK_REWARDS,
                  _qos.TOPIC_KNOWLEDGE_BASE, _qos.TOPIC_TASK_FITS)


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
        Called as ``on_event(name, **fields)`` for 'subscribed' / 'message'.

    Attributes
    ----------
    counts : dict of str to int
        Messages recorded per resolved topic.
    done : bool
        True once ``max_count`` messages were recorded.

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
        self._subs: Dict[str, object] = {}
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

    @property
    def subscribed(self) -> tuple:
        """Resolved topics subscribed so far."""
        return tuple(self._subs)

    @property
    def waiting(self) -> tuple:
        """Resolved topics not yet discovered (no publisher seen)."""
        return tuple(self._waiting)

    def _subscribe(self, topic: str, type_name: str, profile) -> None:
        cls = message_class(type_name)
        self._types[topic] = type_name
        self.counts.setdefault(topic, 0)
        self._subs[topic] = self.node.create_subscription(
            cls, topic, lambda data, t=topic: self._on_message(t, data), profile, raw=True)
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
        self.writer.write(topic, bytes(data), self.node.get_clock().now().nanoseconds)
        self.counts[topic] += 1
        self.total += 1
        self.on_event('message', topic=topic, size=len(data))
        if self.max_count is not None and self.total >= self.max_count:
            self.done = True

    def close(self) -> None:
        """Destroy the subscriptions and finalise the bag (safe to call twice)."""
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
        self._subs = {}
        if self._timer is not None:
            self.node.destroy_timer(self._timer)
            self._timer = None
        self.writer.close()


def _parse(argv):
    p = argparse.ArgumentParser(
        prog='record', description='Record elirl_ros topics (raw CDR) into a rosbag2 '
        'MCAP bag.', epilog=f'default topics: {" ".join(DEFAULT_TOPICS)}')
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


def main(argv=None):
    """Entry point of ``ros2 run elirl_ros record``; returns the exit code."""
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

    stop = {'signal': None}

    def on_signal(signum, _frame):
        stop['signal'] = signal.Signals(signum).name

    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    recorder = None
    try:
        node = rclpy.create_node('elirl_recorder')

        def on_event(name, **fields):
            if args.json:   # 'subscribed' and, per recorded message, 'message'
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
        recorder.close()
        counts = {t: n for t, n in recorder.counts.items()}
        text = counts_text(f'recorded {recorder.total} messages to {args.out} '
                           f'(stopped: {reason})', counts)
        say('done', text, path=args.out, counts=counts, messages=recorder.total,
            reason=reason)
        return 0
    finally:
        if recorder is not None:
            recorder.close()
        else:
            writer.close()
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == '__main__':
    sys.exit(main())
