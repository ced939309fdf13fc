#!/usr/bin/env python3
"""
What a fitter's ``state_dir`` costs: bytes and time per record, and resume time.

The fitter (``elirl_ros.engine.fitter.TaskFitter(state_dir=...)``) writes one
fsynced record per received demonstration and two per fit (the fit with its
alpha before publishing, ``published`` after). This measures, on synthetic
discrete tasks (S states, A actions, d features, demonstrations of T steps):

* ``demo`` / ``fit`` + ``published``: bytes per record and the median time of
  ``FitterState.append`` (encode, append, flush, ``os.fsync``) on this disk;
* ``resume``: the time to open a log of N tasks x M demonstrations with one
  published fit per demonstration (lock, read, checksums, rebuild every task's
  model, validate every demonstration; no fit is run).

No base learner runs: the fits' cost (~0.1-0.4 s each) is not part of it.

Usage (inside the dev env, ``source tools/env.sh``)::

    python benchmarks/bench_fitter_state.py
    python benchmarks/bench_fitter_state.py --output benchmarks/results/fitter_state.md
    python benchmarks/bench_fitter_state.py --quick        # smoke run

Medians of ``--repeats`` runs; ``OPENBLAS_NUM_THREADS=1``. Timings are printed,
never asserted.
"""

import os

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def make_spec(task_id, seed, S, A, d):
    """Return a random discrete TaskSpec with S states, A actions, d features."""
    from elirl_ros.engine import TaskSpec
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 8
    P[P < 0.05] = 0.0
    P[np.arange(S), :, np.arange(S)] += 0.1           # every row has an entry
    P /= P.sum(axis=2, keepdims=True)
    s, a, s2 = np.nonzero(P)
    return TaskSpec(task_id=task_id, kind=0, num_states=S, num_actions=A, feature_dim=d,
                    features=rng.normal(size=S * d), transition_rows=s * A + a,
                    transition_cols=s2, transition_probs=P[s, a, s2], discount=0.9)


def make_demo(task_id, seed, S, A, T):
    """Return a random demonstration of T steps."""
    from elirl_ros.engine import DemoRecord
    rng = np.random.default_rng(seed)
    return DemoRecord(task_id=task_id, states=rng.integers(0, S, T),
                      actions=rng.integers(0, A, T), stamp_ns=seed)


def record_costs(directory, S, A, d, T, repeats):
    """Median seconds and bytes of one demo record and of one fit + published pair."""
    from elirl_ros.engine import EngineConfig
    from elirl_ros.engine import fitter as F
    state = F.FitterState(directory, EngineConfig())
    state.open()
    demo = make_demo('t0', 1, S, A, T)
    alpha = np.random.default_rng(0).normal(size=d)
    demo_s, fit_s = [], []
    for i in range(repeats):
        t0 = time.perf_counter()
        state.append(*F._demo_record(demo))
        demo_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        state.append({'type': 'fit', 'seq': i + 1, 'task_id': 't0', 'n_demos': i + 1},
                     {'alpha': alpha})
        state.append({'type': 'published', 'seq': i + 1})
        fit_s.append(time.perf_counter() - t0)
    state.close()
    from elirl_ros.engine import journal
    demo_b = len(journal.encode_record(*F._demo_record(demo)))
    fit_b = (len(journal.encode_record({'type': 'fit', 'seq': 1, 'task_id': 't0',
                                        'n_demos': 1}, {'alpha': alpha}))
             + len(journal.encode_record({'type': 'published', 'seq': 1}, {})))
    return statistics.median(demo_s), demo_b, statistics.median(fit_s), fit_b


def write_log(directory, n_tasks, n_demos, S, A, d, T):
    """Write the log of a fitter that received and fitted n_tasks x n_demos."""
    from elirl_ros.engine import EngineConfig
    from elirl_ros.engine import fitter as F
    state = F.FitterState(directory, EngineConfig())
    state.open()
    seq = 0
    rng = np.random.default_rng(1)
    for t in range(n_tasks):
        state.append(*F._spec_record(make_spec(f't{t:05d}', t, S, A, d)))
    for j in range(n_demos):
        for t in range(n_tasks):
            tid = f't{t:05d}'
            state.append(*F._demo_record(make_demo(tid, 1000 * t + j, S, A, T)))
            seq += 1
            state.append({'type': 'fit', 'seq': seq, 'task_id': tid, 'n_demos': j + 1},
                         {'alpha': rng.normal(size=d)})
            state.append({'type': 'published', 'seq': seq})
    state.close()
    return os.path.getsize(os.path.join(directory, F.STATE_LOG_NAME))


def resume_time(directory, repeats):
    """Median seconds of ``TaskFitter(state_dir=directory)`` (and its report)."""
    from elirl_ros.engine import EngineConfig
    from elirl_ros.engine.fitter import TaskFitter
    times, report = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        fitter = TaskFitter(EngineConfig(), state_dir=directory)
        times.append(time.perf_counter() - t0)
        report = fitter.resumed
        fitter.close()
    return statistics.median(times), report


def main(argv=None):
    """Run the benchmark; print (and optionally write) the Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--output', help='write the Markdown table here too')
    p.add_argument('--repeats', type=int, default=5)
    p.add_argument('--quick', action='store_true', help='one tiny size, 2 repeats')
    args = p.parse_args(argv)
    S, A, d, T = 64, 4, 50, 20
    sizes = [(10, 3), (100, 3), (1000, 3)] if not args.quick else [(5, 2)]
    repeats = args.repeats if not args.quick else 2
    lines = ['# Fitter state: bytes and time per record, resume time', '',
             f'`python benchmarks/bench_fitter_state.py`: synthetic discrete tasks, S = {S}, '
             f'A = {A}, d = {d}, demonstrations of {T} steps; medians of {repeats} runs, '
             f'OPENBLAS_NUM_THREADS=1, load average {os.getloadavg()[0]:.2f} at the start. '
             'No base learner runs (a fit costs ~0.1-0.4 s on top).', '']
    with tempfile.TemporaryDirectory(dir=os.environ.get('BENCH_TMP')) as tmp:
        demo_s, demo_b, fit_s, fit_b = record_costs(os.path.join(tmp, 'records'), S, A, d, T,
                                                    max(20, 10 * repeats))
        lines += ['| record | bytes | ms (append + fsync) |', '|---|---:|---:|',
                  f'| demo | {demo_b} | {1e3 * demo_s:.2f} |',
                  f'| fit + published | {fit_b} | {1e3 * fit_s:.2f} |', '',
                  '| tasks | demos / task | log bytes | resume s | s per demo |',
                  '|---:|---:|---:|---:|---:|']
        for n_tasks, n_demos in sizes:
            directory = os.path.join(tmp, f'log-{n_tasks}')
            size = write_log(directory, n_tasks, n_demos, S, A, d, T)
            secs, report = resume_time(directory, repeats)
            assert report.fits == n_tasks * n_demos and report.pending == 0, report
            lines.append(f'| {n_tasks} | {n_demos} | {size} | {secs:.3f} | '
                         f'{secs / (n_tasks * n_demos) * 1e3:.2f} ms |')
    text = '\n'.join(lines) + '\n'
    print(text)
    if args.output:
        with open(args.output, 'w') as f:
            f.write(text)
    return 0


if __name__ == '__main__':
    from elirl_ros.blas import hold_blas_threads
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
