#!/usr/bin/env python3
"""
End-to-end benchmark of the learner node: latency and throughput over DDS.

Starts the installed ``learner`` executable (a separate process, as in use) in a
private ROS domain on loopback and talks to it from this process:

* latency -- one demonstration in, the reward out: the time from publishing a
  ``Demonstration`` (raw CDR) to receiving the ``TaskReward`` whose version
  shows the learner has refit it (the learner republishes every task's reward
  after each update; the first one is the refit task). One demonstration at a
  time, in the given order, so the learner never coalesces; median and p90
  over all of them. Beside it, the same sequence replayed into an in-process
  ``LearnerEngine`` (``submit_demo`` + ``step``) afterwards: the learning part
  of the latency; the rest is transport, conversion and publishing.
* throughput -- a burst: every demonstration published at once into a FRESH
  learner that already has the task descriptions, timed until ``list_tasks``
  reports them all consumed (demos/s), with the number of fits the learner
  needed (it coalesces what queued while it was busy).

Scenarios: ``chain`` (tiny ring MDP, S = 4, d = 5: the node's overhead) and
``objectworld`` (``bags/objectworld_sample.mcap``: 8x8 Objectworld, S = 64,
d = 50, 16 tasks x 4 demonstrations, replayed in bag order).

``--decode`` (no ROS, no learner): the bag layer's decoding speed instead, in
messages per second over every sample bag in ``bags/``: reading the raw
messages (:meth:`BagReader.messages`) and decoding each one
(:func:`elirl_ros.bag.cdr.deserialize`), the work ``learn`` and ``replay`` do
per message; median of ``--repeats`` (default 5) timed passes of process CPU
time, each pass decoding the bag's messages as many times as fit in 0.2 s.

Usage (inside the dev env: ``source tools/env.sh``)::

    python benchmarks/bench_node.py
    python benchmarks/bench_node.py --output benchmarks/results/node.md --overwrite
    python benchmarks/bench_node.py --quick           # smoke run (1 repeat)
    python benchmarks/bench_node.py --repeats 5
    python benchmarks/bench_node.py --decode --output benchmarks/results/decode.md

``OPENBLAS_NUM_THREADS`` (and OMP/MKL) are set to 1 here and for the learner.
Timings are printed, never asserted.
"""

import os


import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from elirl_ros.blas import hold_blas_threads  # noqa: E402

LEARNER = REPO / 'install' / 'elirl_ros' / 'lib' / 'elirl_ros' / 'learner'
SAMPLE = REPO / 'bags' / 'objectworld_sample.mcap'
TASK_TYPE = 'elirl_msgs/msg/TaskDescription'
DEMO_TYPE = 'elirl_msgs/msg/Demonstration'


# ----------------------------------------------------------------------------- workloads

def chain_workload(n_tasks, n_demos, seed=0):
    """Tiny ring-MDP tasks: (task CDR list, demo CDR list in round-robin order, info)."""
    from elirl_ros.bag import cdr
    from elirl_ros.bag.generate import chain_tasks
    from elirl_ros.convert import demo_to_dict, task_spec_from_mdp, task_spec_to_dict
    from elirl_ros.engine import DemoRecord
    tasks = chain_tasks(n_tasks, n_demos=n_demos, size=4, demo_len=8, seed=seed)
    descs = [cdr.serialize(task_spec_to_dict(task_spec_from_mdp(t.task_id, t.mdp)), TASK_TYPE)
             for t in tasks]
    demos = []
    for i in range(n_demos):
        for t in tasks:
            s, a = t.demos[i]
            demos.append((t.task_id, cdr.serialize(
                demo_to_dict(DemoRecord(t.task_id, states=s, actions=a)), DEMO_TYPE)))
    mdp = tasks[0].mdp
    return descs, demos, {'S': mdp.n_states, 'd': mdp.n_features, 'tasks': n_tasks}


def bag_workload(path):
    """Descriptions and demonstrations of a bag, in bag order."""
    from elirl_ros.bag import cdr
    from elirl_ros.bag.mcap_io import BagReader
    descs, demos, ids, S, d = [], [], [], None, None
    with BagReader(path) as r:
        for m in r.messages():
            if m.type_name == TASK_TYPE:
                descs.append(m.data)
                msg = cdr.deserialize(m.data, TASK_TYPE)
                ids.append(str(msg.task_id))
                if S is None:
                    S, d = int(msg.num_states), int(msg.feature_dim)
            elif m.type_name == DEMO_TYPE:
                demos.append((str(cdr.deserialize(m.data, DEMO_TYPE).task_id), m.data))
    return descs, demos, {'S': S, 'd': d, 'tasks': len(descs), 'ids': ids}


# ----------------------------------------------------------------------------- node side

class Learner:
    """The learner executable in a subprocess (stopped with SIGINT)."""

    def __init__(self, env):
        if not LEARNER.exists():
            raise SystemExit(f'{LEARNER} not found: run make setup first')
        self.proc = subprocess.Popen([str(LEARNER)], env=env, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Client:
    """This process's node: publishers for the learner's inputs, reward watcher."""

    def __init__(self):
        import rclpy
        from elirl_msgs.msg import Demonstration, TaskDescription, TaskReward
        from elirl_msgs.srv import ListTasks
        from rclpy.executors import SingleThreadedExecutor

        from elirl_ros.node import qos
        self.node = rclpy.create_node('elirl_bench_node')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.tasks = self.node.create_publisher(TaskDescription, qos.TOPIC_TASKS,
                                                qos.tasks_qos())
        self.demos = self.node.create_publisher(Demonstration, qos.TOPIC_DEMONSTRATIONS,
                                                qos.demonstrations_qos())
        self.version = -1
        self.reward_time = None
        self.node.create_subscription(TaskReward, qos.TOPIC_TASK_REWARDS, self._on_reward,
                                      qos.task_rewards_qos())
        self.lister = self.node.create_client(ListTasks, qos.SERVICE_LIST_TASKS)
        self._ListTasks = ListTasks

    def _on_reward(self, msg):
        if msg.version > self.version:
            self.version = int(msg.version)
            self.reward_time = time.perf_counter()

    def spin_until(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def connect(self, timeout=60.0):
        ok = self.spin_until(lambda: self.tasks.get_subscription_count() >= 1
                             and self.demos.get_subscription_count() >= 1, timeout)
        if not ok or not self.lister.wait_for_service(timeout_sec=timeout):
            raise SystemExit('the learner did not come up (no subscription / service)')

    def list_tasks(self):
        fut = self.lister.call_async(self._ListTasks.Request())
        if not self.spin_until(fut.done, 60):
            raise SystemExit('list_tasks did not answer')
        return fut.result()

    def describe(self, descs, timeout=120.0):
        for data in descs:
            self.tasks.publish(data)
        if not self.spin_until(lambda: len(self.list_tasks().task_ids) >= len(descs), timeout):
            raise SystemExit(f'the learner did not get all {len(descs)} task descriptions')

    def destroy(self):
        self.node.destroy_node()


def _session(fn, env):
    import rclpy
    learner = Learner(env)
    rclpy.init()
    client = Client()
    try:
        client.connect()
        return fn(client)
    finally:
        client.destroy()
        rclpy.shutdown()
        learner.stop()


def measure_latency(env, descs, demos):
    """Per-demonstration latency (s) with one demonstration in flight at a time."""
    def run(c):
        c.describe(descs)
        c.version = c.list_tasks().version
        out = []
        for _tid, data in demos:
            want = c.version + 1
            t0 = time.perf_counter()
            c.demos.publish(data)
            if not c.spin_until(lambda: c.version >= want, 300):
                raise SystemExit(f'no reward with version {want} within 300 s')
            out.append(c.reward_time - t0)
        return out
    return _session(run, env)


def measure_burst(env, descs, demos):
    """(seconds until every demonstration of a burst is consumed, fits, n)."""
    def run(c):
        c.describe(descs)
        before = c.list_tasks()
        n0, v0 = sum(before.num_demonstrations), before.version
        t0 = time.perf_counter()
        for _tid, data in demos:
            c.demos.publish(data)
        deadline = time.monotonic() + 600
        while True:
            res = c.list_tasks()
            if sum(res.num_demonstrations) - n0 >= len(demos):
                break
            if time.monotonic() > deadline:
                raise SystemExit(f'burst not consumed: {sum(res.num_demonstrations) - n0} of '
                                 f'{len(demos)}')
            c.spin_until(lambda: False, 0.005)
        return time.perf_counter() - t0, res.version - v0, len(demos)
    return _session(run, env)


# ----------------------------------------------------------------------------- decoding

def _timed_passes(fn, repeats, min_time=0.2):
    """
    CPU seconds per call of ``fn``: ``repeats`` passes, each calling it for >= ``min_time``.

    Process CPU time (``time.process_time``), not wall time: the work is
    single-threaded, and on the shared machine wall time mostly measures the
    other jobs.
    """
    fn()  # warm-up (type registration, code generation, file cache)
    out = []
    for _ in range(repeats):
        n, t0 = 0, time.process_time()
        while True:
            fn()
            n += 1
            elapsed = time.process_time() - t0
            if elapsed >= min_time:
                break
        out.append(elapsed / n)
    return out


def measure_decode(paths, repeats):
    """Per bag: message count, bytes, and the seconds per pass of read / read + decode."""
    from elirl_ros.bag import cdr
    from elirl_ros.bag.mcap_io import BagReader
    rows = []
    for path in paths:
        with BagReader(path) as r:
            raw = [(m.data, m.type_name) for m in r.messages()]

        def read(path=path):
            with BagReader(path) as r:
                for _ in r.messages():
                    pass

        def decode(raw=raw):
            for data, type_name in raw:
                cdr.deserialize(data, type_name)

        def read_decode(path=path):
            with BagReader(path) as r:
                for m in r.messages():
                    cdr.deserialize(m.data, m.type_name)

        rows.append({'bag': path.name, 'messages': len(raw),
                     'bytes': sum(len(d) for d, _ in raw),
                     'read': _timed_passes(read, repeats),
                     'decode': _timed_passes(decode, repeats),
                     'read_decode': _timed_passes(read_decode, repeats)})
    return rows


def decode_table(rows):
    head = ('| bag | messages | CDR bytes | decode only (msg/s) | read only (msg/s) '
            '| read + decode (msg/s) | read + decode per message (us) |')
    lines = [head, '|' + '---|' * 7]
    for r in rows:
        med = {k: statistics.median(r[k]) for k in ('read', 'decode', 'read_decode')}
        lines.append(
            f"| {r['bag']} | {r['messages']} | {r['bytes']} "
            f"| {r['messages'] / med['decode']:,.0f} | {r['messages'] / med['read']:,.0f} "
            f"| {r['messages'] / med['read_decode']:,.0f} "
            f"| {1e6 * med['read_decode'] / r['messages']:.1f} |")
    return '\n'.join(lines)


def decode_main(args, argv):
    """``--decode``: the decoding table over the sample bags."""
    paths = sorted((REPO / 'bags').glob('*.mcap'))
    t_start = time.monotonic()
    rows = measure_decode(paths, args.repeats)
    cmd = 'python benchmarks/bench_node.py ' + ' '.join(shlex.quote(a) for a in argv)
    try:
        rev = subprocess.run(['git', '-C', str(REPO), 'rev-parse', '--short', 'HEAD'],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = '?'
    report = '\n'.join([
        '# Bag layer: decoding speed',
        '',
        f'Measured {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC at '
        f'commit {rev} with `{cmd.strip()}` in the dev env ({time.monotonic() - t_start:.0f} s).',
        '',
        f'Machine: {machine_notes()}.',
        '',
        decode_table(rows),
        '',
        f'* Median of {args.repeats} timed passes of process CPU time (single-threaded work; '
        'wall time on the shared machine mostly measures the other jobs); each pass repeats '
        'the work for at least 0.2 s. decode only: `cdr.deserialize` over the messages '
        'already in memory; read only: `BagReader(path).messages()` (open, index, '
        'decompress, CRC check); read + '
        'decode: both, what `python -m elirl_ros.bag learn` and `replay` do per message.',
        ''])
    print(report)
    if args.output:
        Path(args.output).write_text(report)
    return 0


def engine_step_times(descs, demos):
    """Time the learning part: the same sequence through an in-process engine."""
    from elirl_ros.bag import cdr
    from elirl_ros.convert import demo_from_msg, task_spec_from_msg
    from elirl_ros.engine import LearnerEngine
    eng = LearnerEngine()
    for data in descs:
        eng.submit_task(task_spec_from_msg(cdr.deserialize(data, TASK_TYPE)))
    eng.step()
    out = []
    for _tid, data in demos:
        t0 = time.perf_counter()
        eng.submit_demo(demo_from_msg(cdr.deserialize(data, DEMO_TYPE)))
        eng.step()
        out.append(time.perf_counter() - t0)
    return out


def _p90(xs):
    return float(np.percentile(np.asarray(xs), 90))


def _progress(text):
    print(f'[{time.strftime("%H:%M:%S")}] {text}', file=sys.stderr, flush=True)


def run_scenario(name, env, descs, latency_demos, burst_demos, info, burst_descs=None,
                 repeats=1):
    """
    Measure one scenario ``repeats`` times (fresh learners each time).

    Latency and engine samples are pooled over the repeats; burst times and
    fit counts are kept per repeat (the table shows their medians).
    """
    lat, steps, bursts, fits = [], [], [], []
    for rep in range(repeats):
        tag = f'{name} [{rep + 1}/{repeats}]'
        _progress(f'{tag}: latency, {len(latency_demos)} demonstrations one at a time')
        lat += measure_latency(env, descs, latency_demos)
        _progress(f'{tag}: in-process engine steps')
        steps += engine_step_times(descs, latency_demos)
        _progress(f'{tag}: burst of {len(burst_demos)} demonstrations')
        burst_s, n_fits, n = measure_burst(env, burst_descs or descs, burst_demos)
        bursts.append(burst_s)
        fits.append(n_fits)
    return {'name': name, **info, 'latency': lat, 'engine': steps, 'burst_s': bursts,
            'burst_n': len(burst_demos), 'burst_fits': fits, 'repeats': repeats}


def table(results):
    head = ('| scenario | S | d | tasks | latency samples | latency median (ms) | p90 (ms) '
            '| engine step median (ms) | burst demos | burst consumed (s) '
            '| throughput (demos/s) | fits in burst |')
    lines = [head, '|' + '---|' * 12]
    for r in results:
        burst = statistics.median(r['burst_s'])
        spread = (f' ({min(r["burst_s"]):.2f}-{max(r["burst_s"]):.2f})'
                  if len(r['burst_s']) > 1 else '')
        fits = statistics.median(r['burst_fits'])
        lines.append(
            f"| {r['name']} | {r['S']} | {r['d']} | {r['tasks']} | {len(r['latency'])} "
            f"| {1e3 * statistics.median(r['latency']):.1f} | {1e3 * _p90(r['latency']):.1f} "
            f"| {1e3 * statistics.median(r['engine']):.1f} | {r['burst_n']} "
            f"| {burst:.2f}{spread} | {r['burst_n'] / burst:.0f} | {fits:g} |")
    return '\n'.join(lines)


def machine_notes():
    try:
        load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        load = '?'
    return (f'{platform.node()}: {platform.platform()}, Python {platform.python_version()}, '
            f'{os.cpu_count()} CPUs (shared), load average {load}; '
            f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; "
            f"RMW {os.environ.get('RMW_IMPLEMENTATION', 'default')}, "
            'DDS on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST)')


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--quick', action='store_true', help='tiny smoke run')
    p.add_argument('--scenarios', nargs='+', default=['chain', 'objectworld'],
                   choices=['chain', 'objectworld'])
    p.add_argument('--repeats', type=int, default=None,
                   help='times each scenario is measured, fresh learners each time '
                        '(default 3; --quick: 1; --decode: 5 timed passes)')
    p.add_argument('--decode', action='store_true',
                   help='measure the bag decoding speed instead (no ROS, no learner)')
    p.add_argument('--output', help='also write the report (markdown) here')
    p.add_argument('--overwrite', action='store_true', help='overwrite --output')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID to use (default: derived from the pid)')
    args = p.parse_args(argv)
    if args.output and Path(args.output).exists() and not args.overwrite:
        p.error(f'{args.output} exists; pass --overwrite')
    if args.repeats is not None and args.repeats < 1:
        p.error(f'--repeats must be >= 1; got {args.repeats}')
    if args.decode:
        args.repeats = args.repeats or (1 if args.quick else 5)
        return decode_main(args, sys.argv[1:] if argv is None else argv)
    repeats = 1 if args.quick else (args.repeats or 3)
    warnings.simplefilter('ignore')
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(args.domain_id if args.domain_id is not None
                               else 1 + (os.getpid() + 50) % 100)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    for var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
        env[var] = '1'
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})

    results = []
    t_start = time.monotonic()
    if 'chain' in args.scenarios:
        n_lat, (n_tasks, n_demos) = (10, (4, 5)) if args.quick else (100, (20, 50))
        descs, demos, info = chain_workload(n_tasks, n_demos)
        lat_descs, lat_demos, _ = chain_workload(10, 10, seed=1)
        lat_demos = lat_demos[:n_lat]
        print(f'chain: latency over {len(lat_demos)} demonstrations, burst of {len(demos)} '
              f'over {n_tasks} tasks ...', file=sys.stderr, flush=True)
        r = run_scenario('chain (ring MDP)', env, lat_descs, lat_demos, demos,
                         {**info, 'tasks': f'10 / {n_tasks}'}, burst_descs=descs,
                         repeats=repeats)
        results.append(r)
    if 'objectworld' in args.scenarios:
        descs, demos, info = bag_workload(SAMPLE)
        keep = info.pop('ids')
        if args.quick:
            keep = keep[:2]
            descs, demos = descs[:2], [d for d in demos if d[0] in keep][:4]
            info['tasks'] = len(descs)
        print(f'objectworld sample: latency and burst over {len(demos)} demonstrations ...',
              file=sys.stderr, flush=True)
        results.append(run_scenario('objectworld sample bag', env, descs, demos, demos, info,
                                    repeats=repeats))
    cmd = 'python benchmarks/bench_node.py ' + ' '.join(shlex.quote(a) for a in (argv or
                                                                                 sys.argv[1:]))
    report = '\n'.join([
        '# Learner node: end-to-end latency and throughput',
        '',
        f'Measured {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC with '
        f'`{cmd.strip()}` in the dev env (`source tools/env.sh`) '
        f'({time.monotonic() - t_start:.0f} s).',
        '',
        f'Machine: {machine_notes()}.',
        '',
        table(results),
        '',
        *[f"* {r['name']}: node overhead (median latency - median engine step) "
          f"{1e3 * (statistics.median(r['latency']) - statistics.median(r['engine'])):+.1f} ms"
          for r in results],
        f'* Each scenario measured {repeats} time(s) with fresh learners: latency samples '
        'pooled over the repeats; burst: median (min-max) of the repeats.',
        '* latency: publish one Demonstration -> the TaskReward of the refit arrives '
        '(learner in its own process, one demonstration in flight; each fit uses all the '
        "task's demonstrations so far). engine step: the same sequence through an "
        'in-process LearnerEngine (submit + step): the learning part of the latency.',
        '* burst: all demonstrations published at once to a fresh learner that has the '
        'descriptions; timed until list_tasks counts them all; the learner coalesces '
        'what queued during a fit (fits in burst < demos).',
        '* chain: ring MDP S = 4, 2 actions, one-hot + bias features; latency over '
        '10 tasks round-robin, burst over the "tasks" after the slash. objectworld: '
        '`bags/objectworld_sample.mcap` (8x8, 16 tasks x 4 demos) in bag order.',
        '* The machine is shared (2 cores, other jobs running): absolute times vary '
        'run to run (a few 10 % between runs); medians are more stable than p90, and the '
        'overhead estimate is within that noise when fits are slow.',
        ''])
    print(report)
    if args.output:
        Path(args.output).write_text(report)
    return 0


if __name__ == '__main__':
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
