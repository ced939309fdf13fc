"""
Write demonstration bags from the benchmark domains (ROS-free).

    python -m elirl_ros.bag generate
        --domain objectworld|objectworld_small|highway|chain|navigation
        [--tasks N] [--demos M] [--demo-len T] [--size N] [--seed S]
        [--namespace /] [--interleave] [--compression zstd|none|lz4] [--feature-names] OUT.mcap

(also ``python -m elirl_ros.offline.generate ...`` and, for older scripts,
``python -m elirl_ros.bag.generate ...``).

:func:`write_tasks_bag` is the one writer of task bags: ``generate`` and
``synth`` (:func:`write_synth_bag`) both use it.

The bag holds, in this order per task (or, with ``--interleave``, all descriptions
first and then the demonstrations round-robin over tasks):

* ``<ns>/tasks`` -- one ``elirl_msgs/msg/TaskDescription`` per task (its MDP:
  features with the bias column, sparse transitions, discount);
* ``<ns>/demonstrations`` -- the task's ``elirl_msgs/msg/Demonstration``
  messages, sampled from the soft-optimal policy of the true reward by the
  domain generator (:mod:`elirl_ros.domains`);
* ``<ns>/true_rewards`` -- one ``elirl_msgs/msg/TaskReward`` per task carrying the
  TRUE reward: ``theta`` = theta_true (d,), ``alpha`` = theta_true,
  ``code`` empty, ``num_demonstrations`` = the task's demonstrations in the bag,
  ``version`` 0, ``converged`` true, ``nll`` 0. Evaluation (EVD, spec 6.5)
  reads it with :func:`read_true_rewards`; the learner never sees it (the
  replayer skips TaskReward topics unless asked, the offline learner reads
  only descriptions and demonstrations).

We keep the truth inside the bag (not in a JSON sidecar) so one installed
``.mcap`` file is a complete experiment.

Messages are encoded with :mod:`elirl_ros.bag.cdr` (byte-identical to
``rclpy.serialization``, checked by the tests), so no ROS install is needed.
Times are synthetic and deterministic: message ``i`` is logged (and stamped) at
``start_ns + i * step_ns``. The same arguments give a byte-identical file.

The recorded QoS (``offered_qos_profiles``) is what a live publisher of these
topics offers, matching the learner's subscriptions (the interface table,
:mod:`elirl_ros.interfaces`): descriptions and true rewards reliable +
transient_local (latched), demonstrations reliable + volatile; keep_last 1000.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros import interfaces
from elirl_ros.bag.mcap_io import BagReader, BagWriter
from elirl_ros.bag.qos import bag_profile
from elirl_ros.domains.objectworld import objectworld_feature_names
from elirl_ros.interfaces import DEMO_TYPE, REWARD_TYPE, TASK_TYPE

__all__ = [
    'DOMAINS', 'TASK_TYPE', 'DEMO_TYPE', 'REWARD_TYPE', 'TASK_QOS', 'DEMO_QOS', 'TRUTH_QOS',
    'make_tasks', 'chain_tasks', 'message_order', 'write_tasks_bag', 'write_synth_bag',
    'read_true_rewards', 'topic_names', 'main',
]

#: Offered QoS recorded for each topic (see module docstring), from the interface table.
TASK_QOS = bag_profile('tasks')
DEMO_QOS = bag_profile('demonstrations')
TRUTH_QOS = bag_profile('true_rewards')

#: Domains whose states are the cells of a square grid (s = y * size + x): their task
#: descriptions carry the grid geometry (1 m cells, origin 0), so the learner maps them.
GRID_DOMAINS = ('objectworld', 'objectworld_small')
#: domains whose features ``--feature-names`` can name
NAMED_DOMAINS = GRID_DOMAINS

#: Domain name -> (generator description, default size, default demos per task).
DOMAINS = {
    'objectworld': ('Objectworld (spec 6.1): 5 outer + 2 inner colours, a new layout '
                    'and reward per task; --size is the grid side', 16, 8),
    'objectworld_small': ('small Objectworld (spec 6.3): 3 outer + 2 inner colours, one '
                          'layout shared by all tasks; --size is the grid side', 8, 5),
    'highway': ('Highway (spec 6.2): 3 lanes x 4 speeds, 17 cars placed per task; '
                '--size is the road length', 32, 16),
    'chain': ('tiny ring MDP for load tests and benchmarks (fits take milliseconds): '
              '--size states, 2 actions, one-hot features + bias', 4, 5),
    'navigation': ('continuous navigation (spec 6.4): point mass, --size x --size Gaussian '
                   'bumps + control cost, latent weights, optimised demonstrations with '
                   'action noise 0.1; --demo-len is T', 3, 2),
}


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f'{name} must be an integer >= {minimum}; got {name}={value!r}')
    return int(value)


def make_tasks(domain: str, n_tasks: int, n_demos: Optional[int] = None,
               size: Optional[int] = None, demo_len: int = 16, seed: int = 0) -> list:
    """
    Generate ``n_tasks`` tasks of ``domain`` with demonstrations.

    Parameters
    ----------
    domain : {'objectworld', 'objectworld_small', 'highway', 'chain'}
        Domain name (a key of :data:`DOMAINS`).
    n_tasks : int
        Number of tasks (>= 1).
    n_demos : int, optional
        Demonstrations per task (>= 0); default per domain (:data:`DOMAINS`).
    size : int, optional
        Grid side (Objectworld) or road length (Highway); default per domain.
    demo_len : int
        Length T of every demonstration.
    seed : int
        Seed of the domain generator (deterministic).

    Returns
    -------
    list of elirl_ros.domains.Task (or NavigationTask for 'navigation')
        Each with ``mdp`` (S states, features (S, d)), ``theta_true`` (d,) and
        ``demos`` (``n_demos`` pairs of int arrays of shape (T,)); a
        navigation task has ``task`` (a ContinuousTask) instead of ``mdp`` and
        demos of float arrays (T, n), (T, m).

    Raises
    ------
    ValueError
        On an unknown domain or an out-of-range count.

    """
    if domain not in DOMAINS:
        raise ValueError(f'domain must be one of {sorted(DOMAINS)}; got domain={domain!r}')
    _, default_size, default_demos = DOMAINS[domain]
    n_tasks = _check_int('n_tasks', n_tasks, 1)
    n_demos = default_demos if n_demos is None else _check_int('n_demos', n_demos, 0)
    size = default_size if size is None else _check_int('size', size, 1)
    demo_len = _check_int('demo_len', demo_len, 1)
    seed = _check_int('seed', seed, 0)
    if domain == 'objectworld':
        from elirl_ros.domains.objectworld import objectworld_tasks
        return objectworld_tasks(n_tasks, size=size, n_demos=n_demos, demo_len=demo_len,
                                 seed=seed)
    if domain == 'objectworld_small':
        from elirl_ros.domains.objectworld import small_objectworld_tasks
        return small_objectworld_tasks(n_tasks, size=size, n_demos=n_demos,
                                       demo_len=demo_len, seed=seed)
    if domain == 'chain':
        return chain_tasks(n_tasks, n_demos=n_demos, size=size, demo_len=demo_len, seed=seed)
    if domain == 'navigation':
        from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
        if n_demos < 1:
            raise ValueError(f'n_demos must be >= 1 for navigation; got n_demos={n_demos}')
        config = NavigationConfig(grid=size, horizon=demo_len, n_demos=n_demos, noise=0.1,
                                  k=min(4, size * size + 1))
        return navigation_tasks(n_tasks, config, seed=seed)[0]
    from elirl_ros.domains.highway import highway_tasks
    return highway_tasks(n_tasks, n_demos=n_demos, demo_len=demo_len, seed=seed, length=size)


def chain_tasks(n_tasks: int, n_demos: int = 5, size: int = 4, demo_len: int = 16,
                seed: int = 0) -> list:
    """
    Tiny ring-MDP tasks (load tests, latency benchmarks; not a paper domain).

    ``size`` states on a ring; action 0 stays, action 1 moves to the next state
    with probability 0.9 (else stays); features are one-hot states plus a bias
    column (d = size + 1); theta_true ~ N(0, 1) per task; gamma = 0.9.
    Demonstrations come from the soft-optimal policy of theta_true, uniform
    random start states. Task i uses a generator spawned from
    ``SeedSequence(seed)``.

    Returns
    -------
    list of elirl_ros.domains.Task
        ids ``"chain-{i:03d}"``; ``meta["domain"]`` is "chain".

    """
    from elirl_ros.core.mdp import TabularMDP
    from elirl_ros.domains.common import Task, soft_optimal_demos, task_rngs

    n_tasks = _check_int('n_tasks', n_tasks, 1)
    size = _check_int('size', size, 2)
    S = size
    P = np.zeros((S, 2, S))
    P[np.arange(S), 0, np.arange(S)] = 1.0
    P[np.arange(S), 1, (np.arange(S) + 1) % S] = 0.9
    P[np.arange(S), 1, np.arange(S)] += 0.1
    features = np.hstack([np.eye(S), np.ones((S, 1))])
    mdp = TabularMDP(P, features, discount=0.9)
    tasks = []
    for i, rng in enumerate(task_rngs(seed, n_tasks)):
        theta = rng.normal(size=S + 1)
        demos = soft_optimal_demos(mdp, theta, n_demos, demo_len, rng)
        tasks.append(Task(f'chain-{i:03d}', mdp, theta, tuple(demos),
                          {'domain': 'chain', 'size': S}))
    return tasks


def topic_names(namespace: str = '/') -> Dict[str, str]:
    """
    Absolute topic names under ``namespace``: keys 'tasks', 'demonstrations', 'true_rewards'.

    Raises
    ------
    ValueError
        If ``namespace`` is not absolute (``'/'`` or ``'/name'``).

    """
    if not isinstance(namespace, str) or not namespace.startswith('/') or \
            (len(namespace) > 1 and namespace.endswith('/')) or '//' in namespace:
        raise ValueError(
            f"namespace must be '/' or an absolute name like '/elirl' (no trailing '/'); "
            f'got namespace={namespace!r}')
    prefix = '' if namespace == '/' else namespace
    return {key: f'{prefix}/{interfaces.TOPICS[key].name}'
            for key in ('tasks', 'demonstrations', 'true_rewards')}


def message_order(tasks: Sequence, interleave: bool) -> List[tuple]:
    """
    Order in which a bag carries the tasks' descriptions and demonstrations.

    Parameters
    ----------
    tasks : sequence of elirl_ros.domains.Task
        The tasks (each with ``demos``).
    interleave : bool
        All descriptions first, then the demonstrations round-robin over tasks
        (``demos[0]`` of every task, then ``demos[1]``, ...); otherwise each
        task's description followed by its demonstrations.

    Returns
    -------
    list of tuple
        ``('task', task, None)`` and ``('demo', task, (states, actions))`` items.

    """
    order: List[tuple] = []
    if interleave:
        order += [('task', t, None) for t in tasks]
        n = max((len(t.demos) for t in tasks), default=0)
        for i in range(n):
            order += [('demo', t, t.demos[i]) for t in tasks if i < len(t.demos)]
    else:
        for t in tasks:
            order.append(('task', t, None))
            order += [('demo', t, d) for d in t.demos]
    return order


def _group_of(task: Any, group_ids: Optional[Dict[str, str]]) -> str:
    """Return a task's group id: ``group_ids[task_id]``, else ``meta['group_id']``, else ''."""
    if group_ids and task.task_id in group_ids:
        return str(group_ids[task.task_id])
    meta = getattr(task, 'meta', None) or {}
    return str(meta.get('group_id', ''))


def write_tasks_bag(path, tasks: Sequence, *, namespace: str = '/', interleave: bool = False,
                    start_ns: int = 1_000_000_000, step_ns: int = 10_000_000,
                    compression: str = 'zstd', true_rewards: bool = True,
                    custom_data: Optional[Dict[str, str]] = None,
                    group_ids: Optional[Dict[str, str]] = None,
                    grid: Optional[Any] = None,
                    feature_names: Optional[Dict[str, Sequence[str]]] = None
                    ) -> Dict[str, int]:
    """
    Write domain tasks as a rosbag2 MCAP bag (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create (never overwritten).
    tasks : sequence of elirl_ros.domains.Task
        The tasks to write, e.g. from :func:`make_tasks` (discrete ``Task`` or
        continuous ``NavigationTask``).
    namespace : str
        Topic namespace (``'/'``: ``/tasks``, ``/demonstrations``, ``/true_rewards``).
    interleave : bool
        All descriptions first, then demonstrations round-robin over tasks.
    start_ns, step_ns : int
        Log time (and header stamp) of message ``i`` is ``start_ns + i * step_ns``.
    compression : {'zstd', 'none', 'lz4'}
        MCAP chunk compression (the features compress very well).
    true_rewards : bool
        Also write the ``true_rewards`` topic (after everything else).
    custom_data : dict of str to str, optional
        Stored as rosbag2 ``custom_data``.
    group_ids : dict of str to str, optional
        Each task's ``group_id`` (cross-domain groups) by task id; a task not in it
        takes ``task.meta['group_id']`` if it has one, else '' (the default group).
    grid : (int, int) or dict of str to (int, int), optional
        ``(grid_width, grid_height)`` written into every task description (1 m
        cells, origin 0) when the states are a grid's cells, or such a pair per
        task id (a task not in it is not a grid); None: not a grid.
    feature_names : dict of str to sequence of str, optional
        ``TaskDescription.feature_names`` by task id (one name per feature, what
        each feature means: cross-domain ELIRL's correspondence prior); a task not
        in it is unnamed.

    Returns
    -------
    dict of str to int
        Messages written per topic.

    Raises
    ------
    ValueError
        Empty ``tasks``, duplicate task ids, bad namespace or times;
        :class:`elirl_ros.bag.BagExistsError` if ``path`` exists.

    """
    from elirl_ros.convert import (demo_from_continuous, demo_to_dict, ns_to_stamp,
                                   task_spec_from_continuous, task_spec_from_mdp,
                                   task_spec_to_dict)
    from elirl_ros.engine import DemoRecord

    tasks = list(tasks)
    if not tasks:
        raise ValueError('tasks must hold at least one task; got none')
    ids = [t.task_id for t in tasks]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f'task ids must be unique; got duplicates {dup}')
    start_ns = _check_int('start_ns', start_ns, 0)
    step_ns = _check_int('step_ns', step_ns, 0)
    names = topic_names(namespace)

    order = message_order(tasks, interleave)
    if true_rewards:
        order += [('truth', t, None) for t in tasks]

    counts = {names['tasks']: 0, names['demonstrations']: 0}
    with BagWriter(path, compression=compression, custom_data=custom_data) as w:
        w.add_topic(names['tasks'], TASK_TYPE, [TASK_QOS])
        w.add_topic(names['demonstrations'], DEMO_TYPE, [DEMO_QOS])
        if true_rewards:
            w.add_topic(names['true_rewards'], REWARD_TYPE, [TRUTH_QOS])
            counts[names['true_rewards']] = 0
        for i, (kind, task, demo) in enumerate(order):
            ts = start_ns + i * step_ns
            continuous = not hasattr(task, 'mdp')     # a NavigationTask (spec 6.4)
            if kind == 'task':
                group = _group_of(task, group_ids)
                spec = (task_spec_from_continuous(task.task_id, task.task, group) if continuous
                        else task_spec_from_mdp(task.task_id, task.mdp, group))
                if feature_names and task.task_id in feature_names:
                    spec = dataclasses.replace(
                        spec, feature_names=tuple(feature_names[task.task_id]))
                topic, msg = names['tasks'], task_spec_to_dict(spec, ts)
                cells = grid.get(task.task_id) if isinstance(grid, dict) else grid
                if cells is not None:
                    msg.update(grid_width=int(cells[0]), grid_height=int(cells[1]),
                               grid_resolution=1.0)
            elif kind == 'demo':
                rec = (demo_from_continuous(task.task_id, demo[0], demo[1], stamp_ns=ts)
                       if continuous else
                       DemoRecord(task_id=task.task_id, states=demo[0], actions=demo[1],
                                  stamp_ns=ts))
                topic, msg = names['demonstrations'], demo_to_dict(rec)
            else:
                theta = np.asarray(task.theta_true, dtype=np.float64)
                topic = names['true_rewards']
                msg = {'header': {'stamp': ns_to_stamp(ts), 'frame_id': ''},
                       'task_id': task.task_id,
                       'group_id': _group_of(task, group_ids), 'theta': theta,
                       'code': np.zeros(0), 'alpha': theta,
                       'num_demonstrations': len(task.demos), 'version': 0,
                       'converged': True, 'nll': 0.0}
            w.write_message(topic, msg, ts)
            counts[topic] += 1
    return counts


def write_synth_bag(path, tasks: Sequence, *, interleave: bool = False,
                    start_ns: int = 1_000_000_000, step_ns: int = 1_000_000,
                    group_ids: Optional[Dict[str, str]] = None) -> Dict[str, int]:
    """
    Write the ``synth`` command's bag with :func:`write_tasks_bag`.

    Topics under ``/elirl`` (``/elirl/tasks``, ``/elirl/demonstrations``), messages
    ``step_ns`` apart (1 ms), uncompressed, no true rewards; ``group_ids`` as there.
    """
    return write_tasks_bag(path, tasks, namespace='/elirl', interleave=interleave,
                           start_ns=start_ns, step_ns=step_ns, compression='none',
                           true_rewards=False, group_ids=group_ids)


def read_true_rewards(path, topic: Optional[str] = None) -> Dict[str, np.ndarray]:
    """
    Read the true rewards written by :func:`write_tasks_bag`.

    Parameters
    ----------
    path : str or Path
        The bag.
    topic : str, optional
        The topic (default: the one TaskReward topic whose name ends in
        ``true_rewards``).

    Returns
    -------
    dict of str to ndarray of shape (d,)
        theta_true per task id, in recorded order.

    Raises
    ------
    ValueError
        If the bag has no (or more than one) such topic.

    """
    with BagReader(path) as r:
        if topic is None:
            found = [n for n, t in r.topics.items()
                     if t.type_name == REWARD_TYPE and n.rsplit('/', 1)[-1] == 'true_rewards']
            if len(found) != 1:
                raise ValueError(
                    f"bag {str(path)!r} must have exactly one {REWARD_TYPE} topic named "
                    f"'.../true_rewards'; found {found}")
            topic = found[0]
        elif topic not in r.topics:
            raise ValueError(f'bag {str(path)!r} has no topic {topic!r}; it has '
                             f'{sorted(r.topics)}')
        out: Dict[str, np.ndarray] = {}
        for _m, msg in r.read_messages([topic]):
            out[str(msg.task_id)] = np.array(msg.theta, dtype=np.float64)
    return out


def build_parser(prog: str = 'python -m elirl_ros.offline.generate') -> argparse.ArgumentParser:
    """Return the command-line parser (also used by ``python -m elirl_ros.bag generate``)."""
    p = argparse.ArgumentParser(
        prog=prog, description='Write a demonstration bag (TaskDescription, Demonstration, '
        'true rewards) from a benchmark domain.',
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog='domains:\n' + '\n'.join(f'  {k:18} {v[0]} (default size {v[1]}, '
                                        f'{v[2]} demos)' for k, v in DOMAINS.items()))
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the generator's arguments to ``p``."""
    p.add_argument('out', help='the .mcap file to create (never overwritten)')
    p.add_argument('--domain', choices=sorted(DOMAINS), action='append', default=None,
                   help='the domain (default objectworld); repeat it for one bag of several '
                        'task sets, e.g. cross-domain groups (with --group per domain)')
    p.add_argument('--group', action='append', default=None,
                   help="each domain's task group (TaskDescription.group_id, cross-domain "
                        "transfer); once per --domain; default '' (the default group)")
    p.add_argument('--tasks', type=int, default=6, help='number of tasks (default 6)')
    p.add_argument('--demos', type=int, default=None,
                   help='demonstrations per task (default: per domain)')
    p.add_argument('--demo-len', type=int, default=16, help='steps per demonstration')
    p.add_argument('--size', type=int, action='append', default=None,
                   help='grid side (objectworld) or road length (highway); once, or once '
                        'per --domain'),
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--feature-names', action='store_true',
                   help='name every feature in the task descriptions (TaskDescription.'
                        'feature_names; Objectworld domains: "outer<c>_d<delta>", '
                        '"inner<c>_d<delta>", "bias")')
    p.add_argument('--namespace', default='/',
                   help="topic namespace (default '/': /tasks, /demonstrations, ...)")
    p.add_argument('--interleave', action='store_true',
                   help='all descriptions first, then demonstrations round-robin')
    p.add_argument('--step-ns', type=int, default=10_000_000,
                   help='recorded time between messages (default 10 ms)')
    p.add_argument('--compression', choices=('zstd', 'none', 'lz4'), default='zstd')
    p.add_argument('--no-true-rewards', action='store_true',
                   help='leave out the true_rewards topic')


def _per_domain(name: str, values: Optional[List[Any]], n: int, default: Any) -> List[Any]:
    """Return one value per domain: none given (``default``), one for all, or one each."""
    if not values:
        return [default] * n
    if len(values) == 1:
        return list(values) * n
    if len(values) != n:
        raise ValueError(f'--{name} must be given once or once per --domain ({n}); got '
                         f'{len(values)}')
    return list(values)


def run(args) -> int:
    """Execute parsed arguments; return the exit code."""
    if Path(args.out).exists():
        print(f'error: {args.out} exists; refusing to overwrite it', file=sys.stderr)
        return 2
    domains = list(args.domain or ['objectworld'])
    sizes = _per_domain('size', args.size, len(domains), None)
    if args.group is not None and len(args.group) != len(domains):
        raise ValueError(f'--group must be given once per --domain ({len(domains)}); got '
                         f'{len(args.group)}')
    groups = list(args.group or [''] * len(domains))
    tasks: List[Any] = []
    group_ids: Dict[str, str] = {}
    names: Dict[str, Sequence[str]] = {}
    grid: Dict[str, Tuple[int, int]] = {}
    lines = []
    for i, (domain, size, group) in enumerate(zip(domains, sizes, groups)):
        # domain i draws with seed + i: the first (or only) one is the bag it always was
        part = make_tasks(domain, args.tasks, args.demos, size, args.demo_len, args.seed + i)
        side = int(round(part[0].mdp.n_states ** 0.5)) if domain in GRID_DOMAINS else 0
        if args.feature_names and domain not in NAMED_DOMAINS:
            raise ValueError(f'--feature-names: domain {domain!r} has no feature names '
                             f'(named: {", ".join(sorted(NAMED_DOMAINS))})')
        for t in part:
            group_ids[t.task_id] = group
            if args.feature_names:
                m = t.meta
                names[t.task_id] = objectworld_feature_names(m['size'], m['n_outer'],
                                                             m['n_inner'])
            if side and side * side == t.mdp.n_states:
                grid[t.task_id] = (side, side)
        if hasattr(part[0], 'mdp'):
            mdp = part[0].mdp
            dims = f'S={mdp.n_states}, A={mdp.n_actions}, d={mdp.n_features}'
        else:
            task = part[0].task
            dims = (f'{task.dynamics.name}, n={task.state_dim}, m={task.action_dim}, '
                    f'd={task.n_features}')
        where = f' in group {group!r}' if group else ''
        lines.append(f'{len(part)} {domain} tasks{where} ({dims}), {len(part[0].demos)} '
                     f'demonstrations of length {args.demo_len} each, seed {args.seed + i}')
        tasks += part
    custom = {'generator': 'elirl_ros.bag.generate', 'domain': ','.join(domains),
              'seed': str(args.seed)}
    if any(groups):
        custom['groups'] = ','.join(groups)
    counts = write_tasks_bag(
        args.out, tasks, namespace=args.namespace, interleave=args.interleave,
        step_ns=args.step_ns, compression=args.compression,
        true_rewards=not args.no_true_rewards,
        # The generator's historical name: kept so that regenerated bags stay byte-identical.
        custom_data=custom, group_ids=group_ids, grid=grid or None,
        feature_names=names or None)
    size_kib = Path(args.out).stat().st_size / 1024
    print(f'wrote {args.out} ({size_kib:.1f} KiB): ' + '; '.join(lines))
    for topic, n in counts.items():
        print(f'  {topic:32} {n:6d} messages')
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """Command-line entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
