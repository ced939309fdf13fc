"""
Command line: inspect bags, learn offline from them, synthesise demo bags.

    python -m elirl_ros.bag info  BAG.mcap
    python -m elirl_ros.bag recover BAG.mcap OUT.mcap  (a bag not closed -> a closed copy)
    python -m elirl_ros.bag learn BAG.mcap [--config CFG.yaml] [--out rewards.json]
                                         [--knowledge-base DIR] [--reoptimize]
    python -m elirl_ros.bag synth OUT.mcap [--tasks N] [--size 8] [--demos 5] [--seed 0]
    python -m elirl_ros.bag generate OUT.mcap --domain objectworld|objectworld_small|highway|chain
                                     [--tasks N] [--demos M] [--size N] [--seed S] ...
                                     (see elirl_ros.bag.generate; true rewards included)

``learn`` needs no ROS: it decodes TaskDescription / Demonstration messages (on
any topic of those types) with :mod:`elirl_ros.bag.cdr` and feeds a
:class:`elirl_ros.engine.LearnerEngine` in recorded order with the engine's
processing rule (one ``step()`` after every message), which is what the live
learner node does.

A bag that was not closed (the recorder was killed, the disk filled up) is read
as far as its complete chunks go: ``info`` and ``learn`` say so and how many
messages that recovered; ``recover`` writes those messages to a new, closed and
indexed bag (never in place, never over an existing file).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path
from typing import List, Optional

# One BLAS thread unless the caller chose otherwise, set before numpy is imported
# (OpenBLAS/OpenMP/MKL read these once, when loaded): multi-threaded reductions
# round differently, and live learning (the learner node) equals offline learning
# (``learn`` here) bit for bit only with the same BLAS threading in both processes.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')
del _var

import numpy as np  # noqa: E402

TASK_TYPE = 'elirl_msgs/msg/TaskDescription'
DEMO_TYPE = 'elirl_msgs/msg/Demonstration'


def _load_config(path: Optional[str]):
    from elirl_ros.engine import EngineConfig
    if path is None:
        return EngineConfig()
    import yaml
    data = yaml.safe_load(Path(path).read_text())
    if isinstance(data, dict) and len(data) == 1:
        (inner,) = data.values()
        if isinstance(inner, dict) and 'ros__parameters' in inner:
            # A ROS parameter file: take the engine's keys, leave node-only ones.
            params = inner['ros__parameters'] or {}
            names = set(EngineConfig.__dataclass_fields__)
            return EngineConfig.from_dict({k: v for k, v in params.items() if k in names})
    return EngineConfig.from_dict(data or {})


def cmd_info(args) -> int:
    from elirl_ros.bag.mcap_io import BagReader
    with BagReader(args.bag, recover=True) as r:
        dur = (r.end_time_ns - r.start_time_ns) / 1e9 if r.message_count else 0.0
        meta = r.metadata or {}
        print(f'bag:        {args.bag}')
        if r.recovery is not None:
            print(f'WARNING:    {r.recovery.describe()}; `python -m elirl_ros.bag recover '
                  f'{args.bag} OUT.mcap` writes a closed copy')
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


def learn_from_bag(bag: str, config, *, log=None):
    """
    Replay a bag into a fresh engine with the engine's processing rule.

    Returns
    -------
    engine : LearnerEngine
    counts : dict
        Messages read per kind ('tasks', 'demos'; 'skipped': on other topics).

    """
    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.convert import demo_from_msg, task_spec_from_msg
    from elirl_ros.engine import LearnerEngine
    engine = LearnerEngine(config)
    counts = {'tasks': 0, 'demos': 0, 'skipped': 0}
    with BagReader(bag, recover=True) as r:
        if r.recovery is not None and log is not None:
            log(f'warning: {bag}: {r.recovery.describe()}')
        topics = [t for t, info in r.topics.items() if info.type_name in (TASK_TYPE, DEMO_TYPE)]
        if not topics:
            return engine, counts
        counts['skipped'] = r.message_count - sum(r.topics[t].message_count for t in topics)
        for m, msg in r.read_messages(topics):
            if m.type_name == TASK_TYPE:
                sub = engine.submit_task(task_spec_from_msg(msg))
                counts['tasks'] += 1
            else:
                sub = engine.submit_demo(demo_from_msg(msg))
                counts['demos'] += 1
            if not sub.accepted and log is not None:
                log(f'rejected ({sub.reason}) at {m.log_time_ns} ns: {sub.message}')
            engine.step()
    return engine, counts


def _reward_json(engine) -> dict:
    tasks = []
    for rw in engine.rewards():
        tasks.append({
            'task_id': rw.task_id, 'group_id': rw.group_id,
            'theta': rw.theta.tolist(), 'code': rw.s.tolist(), 'alpha': rw.alpha.tolist(),
            'num_demonstrations': rw.n_demos, 'converged': rw.converged,
            'nll': rw.nll, 'state_rewards': rw.state_rewards.tolist()})
    return tasks


def cmd_learn(args) -> int:
    from elirl_ros.engine import EngineConfig
    config = _load_config(args.config)
    if args.knowledge_base is not None:
        if (Path(args.knowledge_base) / 'MANIFEST.json').exists():
            print(f'error: knowledge base {args.knowledge_base} already exists; replaying the '
                  'bag into it would add its demonstrations a second time', file=sys.stderr)
            return 2
        config = EngineConfig(**{**config.__dict__, 'knowledge_base': args.knowledge_base})
    if args.out is not None and Path(args.out).exists() and not args.force:
        print(f'error: {args.out} exists; refusing to overwrite it (use --force)',
              file=sys.stderr)
        return 2
    if not args.verbose:
        warnings.simplefilter('ignore')
    engine, counts = learn_from_bag(args.bag, config,
                                    log=lambda s: print(s, file=sys.stderr))
    if args.reoptimize:
        engine.reoptimize()
    stats = engine.stats()
    print(f'{counts["tasks"]} task descriptions, {counts["demos"]} demonstrations read; '
          f'{stats["fits"]} fits, version {stats["version"]}, '
          f'{stats["rejected_total"]} rejected {stats["rejects"] or ""}')
    print(f'{"task":24} {"group":10} {"demos":>5} {"conv":>5} {"nll":>12} '
          f'{"|theta|":>10}  code')
    for rw in engine.rewards():
        code = ' '.join(f'{x:+.3g}' for x in rw.s)
        print(f'{rw.task_id:24} {rw.group_id or "-":10} {rw.n_demos:>5} '
              f'{"yes" if rw.converged else "NO":>5} {rw.nll:>12.4f} '
              f'{float(np.linalg.norm(rw.theta)):>10.4f}  {code}')
    for t in engine.list_tasks():
        if not t.has_reward:
            print(f'{t.task_id:24} {t.group_id or "-":10} {"(no demonstrations)":>5}')
    if args.out is not None:
        doc = {'bag': str(args.bag), 'version': engine.version,
               'config': engine.config.learning_params(), 'reoptimized': bool(args.reoptimize),
               'stats': stats, 'tasks': _reward_json(engine)}
        Path(args.out).write_text(json.dumps(doc, indent=1) + '\n')
        print(f'wrote {args.out}')
    return 0


def cmd_recover(args) -> int:
    from elirl_ros.bag.mcap_io import recover_bag
    recovery, n = recover_bag(args.bag, args.out)
    if recovery is None:
        print(f'{args.bag} was closed; copied its {n} messages to {args.out}')
    else:
        print(f'{args.bag}: {recovery.describe()}')
        print(f'wrote {args.out}: {n} messages, closed and indexed')
    return 0


def write_task_bag(path, tasks, *, start_ns: int = 1_000_000_000, step_ns: int = 1_000_000,
                   interleave: bool = False):
    """
    Write domain tasks (``elirl_ros.domains.Task``) as a bag.

    Each task's description comes first, then its demonstrations, one message
    per ``step_ns``; with ``interleave`` all descriptions come first and the
    demonstrations follow round-robin over tasks.
    """
    from elirl_ros.bag.mcap_io import BagWriter, QosProfile
    from elirl_ros.convert import demo_to_dict, task_spec_from_mdp, task_spec_to_dict
    from elirl_ros.engine import DemoRecord
    from elirl_ros.bag.generate import message_order
    order = message_order(tasks, interleave)
    with BagWriter(path) as w:
        w.add_topic('/elirl/tasks', TASK_TYPE, [QosProfile.latched(depth=1000)])
        w.add_topic('/elirl/demonstrations', DEMO_TYPE, [QosProfile(depth=100)])
        ts = start_ns
        for kind, task, demo in order:
            if kind == 'task':
                spec = task_spec_from_mdp(task.task_id, task.mdp)
                w.write_message('/elirl/tasks', task_spec_to_dict(spec, ts), ts)
            else:
                rec = DemoRecord(task_id=task.task_id, states=demo[0], actions=demo[1],
                                 stamp_ns=ts)
                w.write_message('/elirl/demonstrations', demo_to_dict(rec), ts)
            ts += step_ns


def cmd_synth(args) -> int:
    from elirl_ros.domains.objectworld import small_objectworld_tasks
    if Path(args.out).exists():
        print(f'error: {args.out} exists; refusing to overwrite it', file=sys.stderr)
        return 2
    tasks = small_objectworld_tasks(n_tasks=args.tasks, size=args.size, n_demos=args.demos,
                                    seed=args.seed)
    write_task_bag(args.out, tasks, interleave=args.interleave)
    print(f'wrote {args.out}: {len(tasks)} tasks x {args.demos} demonstrations '
          f'({args.size}x{args.size} Objectworld, seed {args.seed})')
    return 0


def main(argv: Optional[List[str]] = None) -> int:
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
    from elirl_ros.bag import generate as _generate
    pg = sub.add_parser('generate', help='write a demonstration bag (with true rewards) from a '
                                         'benchmark domain')
    _generate.add_arguments(pg)
    pg.set_defaults(func=_generate.run)
    args = p.parse_args(argv)
    from elirl_ros.bag.mcap_io import BagError
    from elirl_ros.engine import KnowledgeBaseError
    try:
        return args.func(args)
    except (BagError, KnowledgeBaseError, FileNotFoundError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
