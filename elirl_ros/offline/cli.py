"""
Command line: inspect bags, learn offline from them, synthesise demo bags.

    python -m elirl_ros.bag info  BAG.mcap
    python -m elirl_ros.bag recover BAG.mcap OUT.mcap  (a bag not closed -> a closed copy)
    python -m elirl_ros.bag learn BAG.mcap [--config CFG.yaml] [--out rewards.json]
                                         [--knowledge-base DIR] [--reoptimize]
    python -m elirl_ros.bag synth OUT.mcap [--tasks N] [--size 8] [--demos 5] [--seed 0]
    python -m elirl_ros.bag generate OUT.mcap --domain objectworld|objectworld_small|highway|chain
                                     [--tasks N] [--demos M] [--size N] [--seed S] ...
                                     (see elirl_ros.offline.generate; true rewards included)

``learn`` needs no ROS: it decodes TaskDescription / Demonstration messages (on
any topic of those types) and feeds a :class:`elirl_ros.engine.LearnerEngine` in
recorded order with the engine's processing rule (one ``step()`` after every
message), which is what the live learner node does
(:mod:`elirl_ros.offline.learn`). ``synth`` and ``generate`` write their bags
with the one task-bag writer, :func:`elirl_ros.offline.generate.write_tasks_bag`.

A bag that was not closed (the recorder was killed, the disk filled up) is read
as far as its complete chunks go: ``info`` and ``learn`` say so and how many
messages that recovered; ``recover`` (:mod:`elirl_ros.bag.info`) writes those
messages to a new, closed and indexed bag (never in place, never over a file).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, List, Optional

__all__ = ['cmd_synth', 'build_parser', 'main']


def cmd_synth(args: Any) -> int:
    """Run ``synth`` with parsed arguments; return the exit code."""
    from elirl_ros.domains.objectworld import small_objectworld_tasks
    from elirl_ros.offline.generate import write_synth_bag
    if Path(args.out).exists():
        print(f'error: {args.out} exists; refusing to overwrite it', file=sys.stderr)
        return 2
    tasks = small_objectworld_tasks(n_tasks=args.tasks, size=args.size, n_demos=args.demos,
                                    seed=args.seed)
    write_synth_bag(args.out, tasks, interleave=args.interleave)
    print(f'wrote {args.out}: {len(tasks)} tasks x {args.demos} demonstrations '
          f'({args.size}x{args.size} Objectworld, seed {args.seed})')
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the ``python -m elirl_ros.bag`` parser (info, recover, learn, synth, generate)."""
    from elirl_ros.bag.info import cmd_info, cmd_recover
    from elirl_ros.offline import generate as _generate
    from elirl_ros.offline.learn import cmd_learn
    p = argparse.ArgumentParser(prog='python -m elirl_ros.bag', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest='command', required=True)
    pi = sub.add_parser('info', help='topics, types, counts and QoS of a bag')
    pi.add_argument('bag')
    pi.set_defaults(func=cmd_info)
    pr = sub.add_parser('recover', help='copy what is readable of a bag that was not closed '
                                        '(crash, full disk) to a new closed bag')
    pr.add_argument('bag')
    pr.add_argument('out', help='the .mcap file to create (never overwritten)')
    pr.set_defaults(func=cmd_recover)
    pl = sub.add_parser('learn', help='learn rewards offline from a bag')
    pl.add_argument('bag')
    pl.add_argument('--config', help='YAML: EngineConfig keys, or a ROS parameter file')
    pl.add_argument('--out', help='write rewards as JSON here (not overwritten)')
    pl.add_argument('--force', action='store_true', help='overwrite --out')
    pl.add_argument('--knowledge-base',
                    help='save the learned state to this new directory (the node can start '
                         'from it)')
    pl.add_argument('--reoptimize', action='store_true',
                    help='re-encode every task against the final L at the end')
    pl.add_argument('--verbose', action='store_true', help='show convergence warnings')
    pl.set_defaults(func=cmd_learn)
    ps = sub.add_parser('synth', help='write a small Objectworld bag (no ROS needed)')
    ps.add_argument('out')
    ps.add_argument('--tasks', type=int, default=6)
    ps.add_argument('--size', type=int, default=8)
    ps.add_argument('--demos', type=int, default=5)
    ps.add_argument('--seed', type=int, default=0)
    ps.add_argument('--interleave', action='store_true',
                    help='all descriptions first, then demonstrations round-robin')
    ps.set_defaults(func=cmd_synth)
    pg = sub.add_parser('generate', help='write a demonstration bag (with true rewards) from a '
                                         'benchmark domain')
    _generate.add_arguments(pg)
    pg.set_defaults(func=_generate.run)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    """Parse ``argv`` and run the subcommand; return the exit code."""
    args = build_parser().parse_args(argv)
    from elirl_ros.bag.mcap_io import BagError
    from elirl_ros.engine import KnowledgeBaseError
    try:
        return int(args.func(args))
    except (BagError, KnowledgeBaseError, FileNotFoundError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
