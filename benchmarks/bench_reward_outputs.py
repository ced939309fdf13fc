#!/usr/bin/env python3
"""
Bytes and time the learner publishes per update, against the number of tasks T.

Two designs of the learner's reward outputs, on synthetic state (d = 50 reward
features, k = 5 latent components, task ids like ``objectworld-00042``):

* ``all`` (before issue 11): after every update, one ``TaskReward`` for EVERY
  task (theta_t = L s_t changes for all of them when L does) plus the
  ``KnowledgeBase``;
* ``changed`` (now): the refit task's ``TaskReward`` (what changed) plus the
  latched ``KnowledgeBase`` (L and every code s_t, from which a late subscriber
  has every theta_t).

Per update it measures what the node does before handing the messages to DDS:
filling the messages (``elirl_ros.convert.fill_task_reward`` /
``fill_knowledge_base``, as ``LearnerNode._publish_all``) and serialising them
(``rclpy.serialization.serialize_message``, what ``publish`` does); bytes are the
serialised CDR sizes. Not included: DDS transmission, and the node's snapshot
rebuild (which computes every task's reward for the query services: issue 13).

Usage (inside the dev env, ``source tools/env.sh``)::

    python benchmarks/bench_reward_outputs.py
    python benchmarks/bench_reward_outputs.py --output benchmarks/results/reward_outputs.md
    python benchmarks/bench_reward_outputs.py --quick        # smoke run

Medians of ``--repeats`` runs; ``OPENBLAS_NUM_THREADS=1``. Timings are printed,
never asserted.
"""

import os

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def synthetic_state(n_tasks, d=50, k=5, seed=0):
    """Return (rewards dict task_id -> engine TaskReward, KnowledgeBaseState) for T tasks."""
    from elirl_ros.engine import KnowledgeBaseState, TaskReward
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(d, k))
    ids = tuple(f'objectworld-{i:05d}' for i in range(n_tasks))
    codes = rng.normal(size=(n_tasks, k))
    rewards = {}
    for i, t in enumerate(ids):
        rewards[t] = TaskReward(t, '', L @ codes[i], codes[i], rng.normal(size=d), 4, n_tasks,
                                True, 60.0, np.zeros(0))
    return rewards, KnowledgeBaseState(L, ids, codes, n_tasks, n_tasks)


def one_update(design, rewards, kb, refit):
    """Fill and serialise one update's messages; return (bytes, seconds)."""
    from elirl_msgs.msg import KnowledgeBase, TaskReward
    from rclpy.serialization import serialize_message

    from elirl_ros.convert import fill_knowledge_base, fill_task_reward
    t0 = time.perf_counter()
    order = list(rewards) if design == 'all' else [refit]
    total = 0
    for t in order:
        total += len(serialize_message(fill_task_reward(TaskReward(), rewards[t], 1)))
    total += len(serialize_message(fill_knowledge_base(KnowledgeBase(), kb, 1)))
    return total, time.perf_counter() - t0


def run(sizes, repeats):
    """Return one result row per (T, design): median bytes and seconds per update."""
    rows = []
    for n in sizes:
        rewards, kb = synthetic_state(n)
        refit = kb.task_ids[-1]
        for design in ('all', 'changed'):
            reps = max(1, repeats if n <= 1000 or design == 'changed' else min(repeats, 3))
            runs = [one_update(design, rewards, kb, refit) for _ in range(reps)]
            rows.append({'tasks': n, 'design': design, 'repeats': reps,
                         'bytes': runs[0][0],
                         'seconds': statistics.median(r[1] for r in runs)})
    return rows


def render(rows, command):
    """Return the Markdown report of ``rows``."""
    load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    lines = ['# Reward outputs: bytes and time per update', '',
             f'`{command}`: medians per update, d = 50, k = 5, OPENBLAS_NUM_THREADS=1, '
             f'load average {load:.2f} at the end. `all`: every task\'s TaskReward + '
             'KnowledgeBase (before); `changed`: the refit task\'s TaskReward + the latched '
             'KnowledgeBase (now). Fill + serialise only (no DDS transmission).', '',
             '| tasks T | design | bytes / update | KiB / update | ms / update | repeats |',
             '|---:|---|---:|---:|---:|---:|']
    for r in rows:
        lines.append(f"| {r['tasks']} | {r['design']} | {r['bytes']} | "
                     f"{r['bytes'] / 1024:.1f} | {r['seconds'] * 1e3:.2f} | {r['repeats']} |")
    by = {(r['tasks'], r['design']): r for r in rows}
    lines += ['', 'Bytes per update of `changed`: one TaskReward (~0.9 KiB at d = 50) plus '
              'the KnowledgeBase, 8 d k bytes of L plus, per task, its code (8 k bytes) and '
              'id (4-byte length + text, padded): the O(T k) state ELIRL itself holds. '
              'Ratio all / changed:']
    for n in sorted({r['tasks'] for r in rows}):
        a, c = by[(n, 'all')], by[(n, 'changed')]
        lines.append(f"- T = {n}: {a['bytes'] / c['bytes']:.1f}x the bytes, "
                     f"{a['seconds'] / c['seconds']:.1f}x the time")
    return '\n'.join(lines) + '\n'


def main(argv=None):
    """Run the benchmark, print the table, optionally write it; return 0."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--sizes', type=int, nargs='+', default=[10, 1000, 10000])
    p.add_argument('--repeats', type=int, default=7)
    p.add_argument('--quick', action='store_true', help='T = 10 and 100, 1 repeat')
    p.add_argument('--output', help='write the Markdown table here')
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [10, 100], 1
    rows = run(args.sizes, args.repeats)
    report = render(rows, 'python benchmarks/bench_reward_outputs.py' + (
        ' --quick' if args.quick else ''))
    print(report)
    if args.output:
        with open(args.output, 'w') as f:
            f.write(report)
    return 0


if __name__ == '__main__':
    from elirl_ros.blas import hold_blas_threads
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
