"""
Learn rewards offline from a bag: what the live learner node computes, without ROS.

:func:`learn_from_bag` decodes TaskDescription / Demonstration / TaskFit messages
(on any topic of those types) and feeds a :class:`elirl_ros.engine.LearnerEngine` in
recorded order with the engine's processing rule (one ``step()`` after every
message), which is what the live learner node does. :func:`cmd_learn` is the
``python -m elirl_ros.bag learn`` command.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from elirl_ros.bag.mcap_io import BagReader
from elirl_ros.convert import demo_from_msg, fit_from_msg, task_spec_from_msg
from elirl_ros.engine import EngineConfig, KnowledgeBaseError, LearnerEngine
from elirl_ros.engine.params import config_from_params_file
from elirl_ros.interfaces import DEMO_TYPE, FIT_TYPE, TASK_TYPE

__all__ = ['learn_from_bag', 'cmd_learn', 'reward_json', 'config_from_params_file']


def learn_from_bag(bag: str, config: Any, *, log: Optional[Callable[[str], Any]] = None,
                   lock_knowledge_base: bool = False
                   ) -> Tuple[LearnerEngine, Dict[str, int]]:
    """
    Replay a bag into a fresh engine with the engine's processing rule.

    A bag that was not closed (a recorder killed, a full disk) is read as far
    as its complete chunks go; ``log`` is told so, with the messages recovered.
    ``lock_knowledge_base`` checks and locks ``config.knowledge_base`` as the
    learner node does (``learn --knowledge-base`` sets it); release with
    ``engine.close()``.

    Returns
    -------
    engine : LearnerEngine
    counts : dict
        Messages read per kind ('tasks', 'demos'; 'fits' when the bag has a TaskFit
        topic; 'skipped': on other topics).

    """
    engine = LearnerEngine(config, lock_knowledge_base=lock_knowledge_base)
    counts = {'tasks': 0, 'demos': 0, 'skipped': 0}
    types = (TASK_TYPE, DEMO_TYPE, FIT_TYPE)
    with BagReader(bag, recover=True) as r:
        if r.recovery is not None and log is not None:
            log(r.recovery.warning(bag))
        topics = [t for t, info in r.topics.items() if info.type_name in types]
        if any(r.topics[t].type_name == FIT_TYPE for t in topics):
            counts['fits'] = 0
        if not topics:
            return engine, counts
        counts['skipped'] = r.message_count - sum(r.topics[t].message_count for t in topics)
        for m, msg in r.read_messages(topics):
            if m.type_name == TASK_TYPE:
                sub = engine.submit_task(task_spec_from_msg(msg))
                counts['tasks'] += 1
            elif m.type_name == FIT_TYPE:
                sub = engine.submit_fit(fit_from_msg(msg))
                counts['fits'] += 1
            else:
                sub = engine.submit_demo(demo_from_msg(msg))
                counts['demos'] += 1
            if not sub.accepted and log is not None:
                log(f'rejected ({sub.reason}) at {m.log_time_ns} ns: {sub.message}')
            engine.step()
    return engine, counts


def reward_json(engine: LearnerEngine) -> List[Dict[str, Any]]:
    """Every task's reward estimate as JSON-ready dicts (``learn --out``)."""
    tasks = []
    for rw in engine.rewards():
        tasks.append({
            'task_id': rw.task_id, 'group_id': rw.group_id,
            'theta': rw.theta.tolist(), 'code': rw.s.tolist(), 'alpha': rw.alpha.tolist(),
            'num_demonstrations': rw.n_demos, 'converged': rw.converged,
            'nll': rw.nll, 'state_rewards': rw.state_rewards.tolist()})
        if rw.configuration:   # select_configuration: the configuration that serves it
            tasks[-1]['configuration'] = rw.configuration
    return tasks


def cmd_learn(args: Any) -> int:
    """Run ``learn`` with parsed arguments; return the exit code."""
    # the learner node's WARN for a key that is no parameter, word for word
    config = config_from_params_file(
        args.config, warn=lambda text: print(f'warning: {text}', file=sys.stderr, flush=True))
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
    try:
        engine, counts = learn_from_bag(args.bag, config,
                                        log=lambda s: print(s, file=sys.stderr),
                                        lock_knowledge_base=args.knowledge_base is not None)
    except KnowledgeBaseError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    if args.reoptimize:
        engine.reoptimize()
    unsaved = engine.save_error if not engine.save() else None
    engine.close()
    read = counts['tasks'] + counts['demos'] + counts.get('fits', 0)
    if read == 0:
        print(f'error: {args.bag} has no TaskDescription, Demonstration or TaskFit message '
              'that could be read: nothing was learned', file=sys.stderr)
        return 1
    stats = engine.stats()
    fits = f', {counts["fits"]} fits' if counts.get('fits') else ''
    print(f'{counts["tasks"]} task descriptions, {counts["demos"]} demonstrations{fits} read; '
          f'{stats["fits"]} fits, version {stats["version"]}, '
          f'{stats["rejected_total"]} rejected {stats["rejects"] or ""}')
    if 'selection' in stats:
        sel = stats['selection']
        totals = ', '.join(f'{n} {v:.4g}' for n, v in sel['totals'].items())
        print(f'configuration selection: {sel["serving"]} serves ({sel["scored"]} tasks '
              f'scored; held-out NLL totals: {totals})')
    print(f'{"task":24} {"group":10} {"demos":>5} {"conv":>5} {"nll":>12} '
          f'{"|theta|":>10}  code')
    for rw in engine.rewards():
        code = ' '.join(f'{x + 0.0:+.3g}' for x in rw.s)   # + 0.0: no '-0'
        print(f'{rw.task_id:24} {rw.group_id or "-":10} {rw.n_demos:>5} '
              f'{"yes" if rw.converged else "NO":>5} {rw.nll:>12.4f} '
              f'{float(np.linalg.norm(rw.theta)):>10.4f}  {code}')
    for t in engine.list_tasks():
        if not t.has_reward:
            print(f'{t.task_id:24} {t.group_id or "-":10} {"(no demonstrations)":>5}')
    if args.out is not None:
        doc = {'bag': str(args.bag), 'version': engine.version,
               'config': engine.config.learning_params(), 'reoptimized': bool(args.reoptimize),
               'stats': stats, 'tasks': reward_json(engine)}
        Path(args.out).write_text(json.dumps(doc, indent=1) + '\n')
        print(f'wrote {args.out}')
    if unsaved is not None:
        print(f'error: {unsaved}; the knowledge base holds the last generation saved',
              file=sys.stderr)
        return 1
    return 0
