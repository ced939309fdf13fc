"""
``python -m elirl_ros.bag info BAG`` and ``recover BAG OUT``: bag-layer commands.

``info`` prints a bag's topics, types, counts and QoS; of a bag that was not closed
(the recorder was killed, the disk filled up) it reads every complete chunk and
says so, with the number of messages recovered. ``recover`` writes those messages
to a new, closed and indexed bag (:func:`elirl_ros.bag.mcap_io.recover_bag`; never
in place, never over an existing file).
"""

import sys
from typing import Any

from elirl_ros.bag.mcap_io import BagReader, QosProfile, recover_bag

__all__ = ['cmd_info', 'cmd_recover']


def cmd_info(args: Any) -> int:
    """Print a bag's summary (``args.bag``); return the exit code."""
    with BagReader(args.bag, recover=True) as r:
        dur = (r.end_time_ns - r.start_time_ns) / 1e9 if r.message_count else 0.0
        meta = r.metadata or {}
        print(f'bag:        {args.bag}')
        if r.recovery is not None:
            print(r.recovery.warning(args.bag), file=sys.stderr)
        print(f'library:    {r.library}')
        print(f'ros_distro: {meta.get("ros_distro", "?")}  metadata version: '
              f'{meta.get("version", "?")}')
        print(f'messages:   {r.message_count}   duration: {dur:.3f} s')
        print(f'{"topic":32} {"type":34} {"count":>6}  qos')
        for name, t in sorted(r.topics.items()):
            qos = '; '.join(qos_text(q) for q in t.qos) or '-'
            print(f'{name:32} {t.type_name:34} {t.message_count:>6}  {qos}')
        if r.recovery is not None and r.message_count == 0:
            print(f'error: {args.bag}: no message could be recovered', file=sys.stderr)
            return 1
    return 0


def qos_text(q: QosProfile) -> str:
    """
    Return a recorded QoS as rosbag2 records it: reliability, durability, then the history.

    rosbag2 records the QoS a publisher offered, in which the history is not part
    (``history: unknown``, ``depth: 0`` in its ``offered_qos_profiles``): that is
    shown as nothing rather than ``unknown(0)``.
    """
    history = '' if q.history == 'unknown' else (
        f', {q.history} {q.depth}' if q.history == 'keep_last' else f', {q.history}')
    return f'{q.reliability}, {q.durability}{history}'


def cmd_recover(args: Any) -> int:
    """Copy what is readable of ``args.bag`` to the new bag ``args.out``; return the exit code."""
    recovery, n = recover_bag(args.bag, args.out)
    if recovery is None:
        print(f'{args.bag} was closed; copied its {n} messages to {args.out}')
    else:
        print(f'{args.bag}: {recovery.describe()}')
        print(f'wrote {args.out}: {n} messages, closed and indexed')
    return 0
