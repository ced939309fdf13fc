#!/usr/bin/env python3
"""
Fleet benchmark (ROS-free engine): parallel fits, fits from fitters, many tasks.

Three parts, all through :class:`elirl_ros.engine.LearnerEngine` in this process:

* **burst** -- tasks per second of a burst: ``n`` small Objectworld tasks (with
  their demonstrations) submitted at once, then one ``step()`` (what the node's
  worker does with a queue full of demonstrations of different tasks), with
  ``fit_workers`` = 1 and 2 (worker processes started and warmed before timing;
  median of the repeats). The rewards of the 1- and 2-worker runs are checked
  bit-identical.
* **stream** -- a synthetic stream of fits as ``fitter`` nodes send them
  (``submit_fit`` + ``step()`` per fit, every fit of a new task): d in {50, 218},
  k in {5, 10}, up to 100 / 1,000 / 10,000 tasks, with a knowledge base in log
  mode (``snapshot_every``). At each milestone: update latency p50 / p99 over the
  last updates (steps that wrote a snapshot excluded and reported apart), RSS
  and its growth per task against the stated bytes per task, bytes written per
  update (the log record; and amortised with the snapshots), bytes a reward
  output of only what changed publishes per update (one ``TaskReward`` in CDR)
  beside a ``KnowledgeBase`` message (its codes grow as T k), and tasks per
  second through the learner.
* **resume** -- constructing a learner on the knowledge base at the end of the
  largest stream run (snapshot load plus the update log's replay).

Usage (inside the dev env: ``source tools/env.sh``)::

    python benchmarks/bench_fleet.py                      # default grid (a few minutes)
    python benchmarks/bench_fleet.py --quick              # smoke run (seconds)
    python benchmarks/bench_fleet.py --full               # 10,000 tasks for every (d, k)
    python benchmarks/bench_fleet.py --output benchmarks/results/fleet.md --overwrite

``OPENBLAS_NUM_THREADS`` (and OMP/MKL) are 1 here and in the fit workers.
Timings are printed, never asserted.
"""

import os

if __name__ == '__main__':  # before numpy is imported
    for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ[_var] = '1'

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from elirl_ros.blas import hold_blas_threads  # noqa: E402

hold_blas_threads(threads=1)

from elirl_ros.engine import DemoRecord, EngineConfig, LearnerEngine, TaskSpec  # noqa: E402
from elirl_ros.engine.fits import FitRecord, task_digest  # noqa: E402
from elirl_ros.engine.records import task_memory_bytes  # noqa: E402


def rss_bytes():
    """Resident set size of this process (Linux /proc), bytes."""
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) * 1024
    return 0


_PROBE = None


def probe_ms():
    """
    Median time (ms) of a fixed piece of work: the machine's speed right now.

    The Cholesky factorisation and solve of one 500 x 500 SPD matrix (the ELIRL
    update's kind of work), median of 7. The machine is shared: dividing a
    latency by the probe measured at the same moment removes most of the load's
    effect from a comparison across milestones.
    """
    global _PROBE
    import scipy.linalg
    if _PROBE is None:
        g = np.random.default_rng(0).normal(size=(500, 500))
        _PROBE = g @ g.T + 500 * np.eye(500)
    ts = []
    for _ in range(7):
        t0 = time.perf_counter()
        c = scipy.linalg.cho_factor(_PROBE)
        scipy.linalg.cho_solve(c, np.ones(500))
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def held_rss_bytes():
    """
    RSS after a garbage collection and ``malloc_trim(0)``: the memory held, bytes.

    Without the trim, RSS also counts heap pages glibc keeps after ``free`` (a
    snapshot's buffers, say) until it needs them again: growth between two
    milestones then depends on where the last snapshot fell. ``None`` where
    glibc's ``malloc_trim`` is not available.
    """
    import ctypes
    import gc
    gc.collect()
    try:
        ctypes.CDLL('libc.so.6').malloc_trim(0)
    except (OSError, AttributeError):
        return None
    return rss_bytes()


# --------------------------------------------------------------------------- burst

def burst(n_tasks, size, n_demos, repeats, workers_list):
    """Tasks per second of one step over ``n_tasks`` tasks, per worker count."""
    from elirl_ros.convert import task_spec_from_mdp
    from elirl_ros.domains.objectworld import small_objectworld_tasks
    tasks = small_objectworld_tasks(n_tasks=n_tasks, size=size, n_demos=n_demos, seed=3)
    msgs = []
    for t in tasks:
        msgs.append(task_spec_from_mdp(t.task_id, t.mdp))
        msgs += [DemoRecord(t.task_id, states=s, actions=a) for s, a in t.demos]
    cfg = EngineConfig()
    out, thetas = {}, {}
    for workers in workers_list:
        times = []
        for _ in range(repeats):
            eng = LearnerEngine(cfg, fit_workers=workers)
            try:
                if workers > 1:   # start and warm the worker processes (not timed)
                    warm = LearnerEngine(cfg, fit_workers=workers)
                    warm._pool = eng._pool
                    for m in msgs[:2 * (n_demos + 1)]:
                        warm.submit_task(m) if isinstance(m, TaskSpec) else warm.submit_demo(m)
                    warm.step()
                for m in msgs:
                    eng.submit_task(m) if isinstance(m, TaskSpec) else eng.submit_demo(m)
                t0 = time.perf_counter()
                updates = eng.step()
                times.append(time.perf_counter() - t0)
                assert len(updates) == n_tasks
            finally:
                eng.close()
        thetas[workers] = {r.task_id: r.theta for r in eng.rewards()}
        out[workers] = float(np.median(times))
    base = thetas[workers_list[0]]
    identical = all(all(np.array_equal(base[t], th[t]) for t in base) for th in thetas.values())
    return out, identical, tasks[0].mdp.n_states, tasks[0].mdp.n_features


# --------------------------------------------------------------------------- stream

def synthetic(i, d, rng):
    """Task ``i`` (a one-state description with d features) and a fit for it."""
    spec = TaskSpec(task_id=f'task-{i:05d}', num_states=1, num_actions=1, feature_dim=d,
                    features=rng.normal(size=d), transition_rows=[0], transition_cols=[0],
                    transition_probs=[1.0], discount=0.9)
    B = rng.normal(size=(d, 10))
    H = B @ B.T / 10.0                         # rank-10 PSD, like a feature covariance
    fit = FitRecord(task_id=spec.task_id, base_learner='MaxEntIRL(hessian=covariance)',
                    alpha=rng.normal(size=d), hessian=H.reshape(-1), n_demos=4, nll=1.0,
                    converged=True, fitter_id='/robot/elirl_fitter',
                    task_digest=task_digest(spec))
    return spec, fit


def cdr_bytes(d, k, n_tasks):
    """CDR sizes: one TaskReward (d, k) and a KnowledgeBase with ``n_tasks`` codes."""
    from elirl_ros.bag.cdr import serialize
    header = {'stamp': {'sec': 0, 'nanosec': 0}, 'frame_id': ''}
    reward = serialize({'header': header, 'task_id': 'task-00000', 'group_id': '',
                        'theta': np.zeros(d), 'code': np.zeros(k), 'alpha': np.zeros(d),
                        'num_demonstrations': 4, 'version': 1, 'converged': True,
                        'nll': 1.0}, 'elirl_msgs/msg/TaskReward')
    kb = serialize({'header': header, 'rows': d, 'cols': k, 'basis': np.zeros(d * k),
                    'task_ids': [f'task-{i:05d}' for i in range(n_tasks)],
                    'codes': np.zeros(n_tasks * k), 'num_tasks_trained': n_tasks,
                    'version': 1, 'projections': []}, 'elirl_msgs/msg/KnowledgeBase')
    return len(reward), len(kb)


def stream(d, k, milestones, snapshot_every, kb_dir, window=100, blas_threads=1):
    """
    Feed fits of new tasks up to the last milestone; measure at each milestone.

    ``blas_threads`` > 1 lets BLAS (the L solve's Cholesky) use that many threads
    in this process (``threadpoolctl``): an option measured beside the default of
    one thread, whose rewards differ in the last bits from a 1-thread run.
    """
    if blas_threads != 1:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=blas_threads, user_api='blas')
    rng = np.random.default_rng(d * 100 + k)
    cfg = EngineConfig(k=k, knowledge_base=str(kb_dir))
    eng = LearnerEngine(cfg, snapshot_every=snapshot_every)
    rows = []
    # the probe and the message sizes run in a helper process: their temporaries
    # (2 MB matrices) raise glibc's mmap threshold and would add megabytes to this
    # process's RSS between two milestones
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    helper = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'))
    helper.submit(probe_ms).result()
    lat, snaps, logs = [], [], []
    written = 0
    rss0 = rss_bytes()
    t_start = time.perf_counter()
    prev = None
    for i in range(milestones[-1]):
        spec, fit = synthetic(i, d, rng)
        gen = eng.store.generation
        t0 = time.perf_counter()
        eng.submit_task(spec)
        sub = eng.submit_fit(fit)
        eng.step()
        dt = time.perf_counter() - t0
        assert sub.accepted, sub.message
        nbytes = eng.store.last_write_bytes
        written += nbytes
        if eng.store.generation != gen:
            snaps.append((i + 1, dt, nbytes))
        else:
            lat.append(dt)
            logs.append(nbytes)
        if i + 1 in milestones:
            n = i + 1
            rss = rss_bytes()
            held = held_rss_bytes()
            w = np.array(lat[-window:])
            reward_b, kb_b = helper.submit(cdr_bytes, d, k, n).result()
            probe = helper.submit(probe_ms).result()
            growth = None if prev is None else (rss - prev[1]) / (n - prev[0])
            held_growth = (None if prev is None or held is None or prev[2] is None
                           else (held - prev[2]) / (n - prev[0]))
            rows.append({
                'd': d, 'k': k, 'blas_threads': blas_threads, 'tasks': n,
                'p50_ms': 1e3 * float(np.median(w)),
                'p99_ms': 1e3 * float(np.percentile(w, 99)), 'probe_ms': probe,
                'tasks_per_s': float(len(w) / w.sum()),
                'rss_mib': rss / 2 ** 20, 'rss_growth_per_task': growth,
                'held_rss_growth_per_task': held_growth,
                'stated_per_task': task_memory_bytes(d, k),
                'log_bytes_per_update': int(np.median(logs[-window:])) if logs else 0,
                'written_per_update': written / n,
                'snapshots': len(snaps),
                'snapshot_ms_per_update': 1e3 * sum(x[1] for x in snaps) / n,
                'last_snapshot_s': snaps[-1][1] if snaps else None,
                'last_snapshot_bytes': snaps[-1][2] if snaps else None,
                'reward_msg_bytes': reward_b, 'kb_msg_bytes': kb_b,
                'elapsed_s': time.perf_counter() - t_start})
            prev = (n, rss, held)
            print(f'  d={d} k={k} BLAS {blas_threads} {n:>6} tasks: p50 '
                  f'{rows[-1]["p50_ms"]:.1f} ms, RSS {rows[-1]["rss_mib"]:.0f} MiB, '
                  f'{rows[-1]["elapsed_s"]:.0f} s', flush=True)
    eng.close()
    del eng
    helper.shutdown()
    return rows, rss0


def resume_time(d, k, snapshot_every, kb_dir):
    """Seconds to construct a learner on ``kb_dir``: total, and the log replay's part."""
    import elirl_ros.engine.store as store_mod
    cfg = EngineConfig(k=k, knowledge_base=str(kb_dir))
    real = store_mod.KnowledgeBaseStore._replay_log
    spent = []

    def timed(self, *args, **kw):
        t0 = time.perf_counter()
        try:
            return real(self, *args, **kw)
        finally:
            spent.append(time.perf_counter() - t0)

    store_mod.KnowledgeBaseStore._replay_log = timed
    try:
        t0 = time.perf_counter()
        eng = LearnerEngine(cfg, snapshot_every=snapshot_every)
        dt = time.perf_counter() - t0
    finally:
        store_mod.KnowledgeBaseStore._replay_log = real
    n, logged = eng.stats()['tasks'], eng.store._logged
    return dt, sum(spent), n, logged


def _isolated(fn, *args):
    """Run ``fn(*args)`` in a fresh (spawned) process, so RSS is that run's alone."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn')) as ex:
        return ex.submit(fn, *args).result()


# --------------------------------------------------------------------------- report

def fmt(x, spec):
    return '-' if x is None else format(x, spec)


def report(res, args, elapsed):
    lines = ['# Fleet: parallel fits, fits from fitters, many tasks (ROS-free engine)', '']
    lines.append(f'Measured {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())} with '
                 f'`python benchmarks/bench_fleet.py {" ".join(args.argv)}` '
                 f'({elapsed:.0f} s).')
    lines.append('')
    lines.append(f'Machine: {platform.platform()}, Python {platform.python_version()}, '
                 f'{os.cpu_count()} CPUs (shared), load average '
                 f'{", ".join(f"{x:.2f}" for x in os.getloadavg())}; '
                 'OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1 (also in the fit '
                 'workers).')
    b = res['burst']
    lines += ['', '## Burst: tasks per second of one step, by fit_workers', '',
              '| tasks | S | d | demos/task | fit_workers | step (s) | tasks/s | speed-up |',
              '|---|---|---|---|---|---|---|---|']
    t1 = b['times']['1']
    for w, t in b['times'].items():
        lines.append(f'| {b["n_tasks"]} | {b["S"]} | {b["d"]} | {b["n_demos"]} | {w} | '
                     f'{t:.2f} | {b["n_tasks"] / t:.1f} | {t1 / t:.2f}x |')
    lines += ['', f'* Rewards bit-identical for every fit_workers value: '
              f'{"yes" if b["identical"] else "NO"}. Median of {b["repeats"]} repeat(s); '
              'worker processes (forkserver) started and warmed before timing.']
    lines += ['', '## Stream of fits from fitters (submit_fit + step per fit, a new task each)',
              '', '| d | k | BLAS threads | tasks | p50 (ms) | p99 (ms) | probe (ms) | '
              'p50 / probe | tasks/s | RSS (MiB) | RSS growth '
              '/task (B) | held RSS growth /task (B) | stated /task (B) | log B/update | '
              'written B/update (amortised) | '
              'snapshots | last snapshot (s, MB) | snapshot ms/update (amortised) | '
              'TaskReward B | KnowledgeBase B |',
              '|' + '---|' * 20]
    for r in res['stream']:
        snap = '-' if r['last_snapshot_s'] is None else \
            f'{r["last_snapshot_s"]:.2f}, {r["last_snapshot_bytes"] / 1e6:.1f}'
        lines.append(
            f'| {r["d"]} | {r["k"]} | {r.get("blas_threads", 1)} | {r["tasks"]} | '
            f'{r["p50_ms"]:.1f} | {r["p99_ms"]:.1f} | '
            f'{r["probe_ms"]:.2f} | {r["p50_ms"] / r["probe_ms"]:.1f} | '
            f'{r["tasks_per_s"]:.1f} | {r["rss_mib"]:.0f} | '
            f'{fmt(r["rss_growth_per_task"], ".0f")} | '
            f'{fmt(r.get("held_rss_growth_per_task"), ".0f")} | {r["stated_per_task"]} | '
            f'{r["log_bytes_per_update"]} | {r["written_per_update"]:.0f} | {r["snapshots"]} | '
            f'{snap} | {fmt(r.get("snapshot_ms_per_update"), ".1f")} | '
            f'{r["reward_msg_bytes"]} | {r["kb_msg_bytes"]} |')
    lines += ['', f'* Knowledge base in log mode, snapshot_every={args.snapshot_every}: a '
              'full snapshot (core.io checked files) every that many updates, one '
              'checksummed log record per update in between. p50/p99: the last 100 updates '
              'before the milestone that wrote a log record (snapshot steps apart: count, '
              'duration and size of the last one, and all snapshot time divided by the '
              'updates so far).',
              '* probe: the median time of a fixed Cholesky factorisation and solve (500 x 500) '
              'measured at the milestone (in a helper process, so that its temporaries stay out '
              'of the RSS columns); p50 / probe compares milestones under a changing '
              'machine load (the machine is shared).',
              '* RSS growth /task (each (d, k) run in a fresh process): (RSS at this '
              'milestone - RSS at the previous one) / tasks added. held RSS: the same after '
              'a garbage collection and malloc_trim(0), i.e. without the freed heap pages '
              'glibc keeps (a snapshot just written leaves its buffers there). stated /task: '
              '`engine.records.task_memory_bytes(d, k)` = 8 (d^2 + 4 d + 2 k) + 4200 + 2000 '
              'B (arrays, of which the per-task Hessian kept for revisits and re-encoding '
              'dominates; Python objects, checked with tracemalloc by '
              'test/test_engine_memory.py; malloc overhead).',
              '* TaskReward B: the CDR bytes an output of only what changed publishes per '
              'update (the updated task). KnowledgeBase B: the latched KnowledgeBase message, '
              'whose task_ids and codes grow as T k (what ELIRL itself needs).',
              '* tasks/s: 1 / mean update time of those updates: the learner\'s rate for '
              'fits arriving from fitters (the sequential dk x dk update of L is the work).',
              '* BLAS threads 2: the same stream with BLAS allowed 2 threads in the learner '
              '(threadpoolctl): an option for large d k; its rewards differ from a 1-thread '
              'run in the last bits (live and offline learning must then use the same '
              'setting).']
    r = res['resume']
    if r:
        lines += ['', '## Resume', '', f'Learner constructed on the knowledge base of the '
                  f'd={r["d"]}, k={r["k"]} run ({r["tasks"]} tasks, {r["logged"]} updates in '
                  f'the log after the last snapshot): {r["seconds"]:.2f} s, of which '
                  f'{r["replay_seconds"]:.2f} s re-applying the log; the rest loads the '
                  'snapshot: the ELIRL and engine files (per-task arrays stacked) and the '
                  'task log (all descriptions in one append-only file of checksummed '
                  'records); task models are built on first use.']
    return '\n'.join(lines) + '\n'


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='smoke run (small sizes, 1 repeat)')
    p.add_argument('--full', action='store_true', help='10,000 tasks for every (d, k)')
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--snapshot-every', type=int, default=1000)
    p.add_argument('--output', type=Path, default=None, help='write the Markdown table here')
    p.add_argument('--json', type=Path, default=None, help='write the raw results here')
    p.add_argument('--overwrite', action='store_true')
    args = p.parse_args(argv)
    args.argv = argv
    for path in (args.output, args.json):
        if path is not None and path.exists() and not args.overwrite:
            p.error(f'{path} exists; pass --overwrite')
    t0 = time.perf_counter()
    if args.quick:
        grid = [(20, 3, [10, 50], 1), (20, 3, [10], 2)]
        bt = burst(4, 6, 2, 1, [1, 2])
        repeats = 1
    else:
        big = [100, 1000, 10000]
        grid = [(50, 5, big, 1), (50, 10, big if args.full else big[:2], 1),
                (218, 5, big if args.full else big[:2], 1),
                (218, 5, big if args.full else big[:1], 2),
                (218, 10, big if args.full else big[:1], 1)]
        repeats = args.repeats
        bt = burst(8, 16, 4, repeats, [1, 2])
    times, identical, S, d = bt
    res = {'burst': {'times': {str(w): t for w, t in times.items()}, 'identical': identical,
                     'n_tasks': 4 if args.quick else 8, 'S': S, 'd': d,
                     'n_demos': 2 if args.quick else 4, 'repeats': repeats},
           'stream': [], 'resume': None}
    print(f'burst: {res["burst"]}', flush=True)
    tmp = Path(tempfile.mkdtemp(prefix='bench_fleet_'))
    try:
        resume_case = None
        for d_, k_, ms, threads in grid:
            kb = tmp / f'kb-{d_}-{k_}-{threads}'
            rows, _ = _isolated(stream, d_, k_, ms, args.snapshot_every, kb, 100, threads)
            res['stream'] += rows
            if resume_case is None or ms[-1] > resume_case[2]:
                resume_case = (d_, k_, ms[-1], kb)
            elif kb.exists():
                shutil.rmtree(kb)
        d_, k_, n, kb = resume_case
        sec, replay, tasks, logged = _isolated(resume_time, d_, k_, args.snapshot_every, kb)
        res['resume'] = {'d': d_, 'k': k_, 'tasks': tasks, 'logged': logged, 'seconds': sec,
                         'replay_seconds': replay}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    write_results(report(res, args, time.perf_counter() - t0), res, args)
    return 0


def write_results(text, raw, args):
    """Print the report ``text``; write it to ``args.output`` and ``raw`` to ``args.json``."""
    print(text)
    if args.output is not None:
        args.output.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps(raw, indent=1) + '\n')


if __name__ == '__main__':
    sys.exit(main())
