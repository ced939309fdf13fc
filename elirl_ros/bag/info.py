"""``python -m elirl_ros.bag info BAG``: topics, types, counts and QoS of a bag."""

from typing import Any

from elirl_ros.bag.mcap_io import BagReader

__all__ = ['cmd_info']


def cmd_info(args: Any) -> int:
    """Print a bag's summary (``args.bag``); return the exit code."""
    with BagReader(args.bag) as r:
        dur = (r.end_time_ns - r.start_time_ns) / 1e9 if r.message_count else 0.0
        meta = r.metadata or {}
        print(f'bag:        {args.bag}')
        print(f'library:    {r.library}')
        print(f'ros_distro: {meta.get("ros_distro", "?")}  metadata version: '
              f'{meta.get("version", "?")}')
        print(f'messages:   {r.message_count}   duration: {dur:.3f} s')
        print(f'{"topic":32} {"type":34} {"count":>6}  qos')
        for name, t in sorted(r.topics.items()):
            qos = ', '.join(f'{q.reliability}/{q.durability}/{q.history}({q.depth})'
                            for q in t.qos) or '-'
            print(f'{name:32} {t.type_name:34} {t.message_count:>6}  {qos}')
    return 0
