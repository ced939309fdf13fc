#!/usr/bin/env python3
r"""
L-step benchmark (issue 30): ELIRL's exact and iterative L steps through the engine.

A stream of fits as ``fitter`` nodes send them (``submit_task`` + ``submit_fit`` +
``step()`` per fit, every fit a new task: :func:`bench_fleet.synthetic`, rank-10 PSD
Hessians) into a :class:`elirl_ros.engine.LearnerEngine` with a knowledge base in log
mode (one snapshot at the first update, then one update-log record per update, fsynced
every ``--log-sync-every`` records), for d in {50, 218, 442}, k in {5, 10}, up to
100 / 1,000 / 10,000 tasks, ``solver='exact'`` and ``solver='iterative'``. At each
milestone, over the last 100 updates: p50 / p99 latency, tasks per second (1 / mean),
the iterative solver's PCG iterations and factorisations per update, and the relative
error of the learner's L against the exact solve of its own ``(A, b, T)`` (columns that
step 6 re-drew left out). Each (d, k, solver) runs in a fresh process.

Usage (inside the dev env: ``source tools/env.sh``)::

    python benchmarks/bench_lstep.py --quick              # smoke run (seconds)
    python benchmarks/bench_lstep.py --only 218:5 --json /tmp/lstep_218_5.json   # one (d, k)
    python benchmarks/bench_lstep.py --from-json /tmp/lstep_*.json \
        --output benchmarks/results/lstep.md              # the committed table, from the runs

``OPENBLAS_NUM_THREADS`` (and OMP/MKL) are 1. Timings are printed, never asserted.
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
sys.path.insert(0, str(REPO / 'benchmarks'))

from elirl_ros.blas import hold_blas_threads  # noqa: E402

hold_blas_threads(threads=1)

from bench_fleet import _isolated, probe_ms, synthetic, write_results  # noqa: E402
from elirl_ros.core.lifelong.solvers import cholesky_step  # noqa: E402
from elirl_ros.engine import EngineConfig, LearnerEngine  # noqa: E402

#: (d, k, milestones): 10,000 tasks where a run fits in minutes on the 2-core machine.
GRID = [(50, 5, [100, 1000, 10000]), (50, 10, [100, 1000, 10000]),
        (218, 5, [100, 1000, 10000]), (218, 10, [100, 1000]),
        (442, 5, [100, 1000]), (442, 10, [100])]
QUICK = [(20, 3, [30, 60]), (40, 5, [30])]
WINDOW = 100


def exact_error(learner):
    """Relative distance of ``learner.L`` from the exact solve of its (A, b, T)."""
    x, _ = cholesky_step(learner.A, learner.b, learner.n_tasks, learner.lam)
    X = x.reshape(learner.L.shape, order='F')
    solved = (X * X).sum(axis=0) >= 1e-10
    return float(np.linalg.norm((learner.L - X)[:, solved]) / np.linalg.norm(X[:, solved]))


def run(d, k, solver, milestones, kb_dir, log_sync_every, window=WINDOW):
    """Feed fits of new tasks up to the last milestone; measure at each milestone."""
    rng = np.random.default_rng(d * 100 + k)
    cfg = EngineConfig(k=k, knowledge_base=str(kb_dir), solver=solver,
                       log_sync_every=log_sync_every)
    eng = LearnerEngine(cfg, snapshot_every=10 ** 9)
    rows, lat, its, facts = [], [], [], []
    prev = None
    t_start = time.perf_counter()
    for i in range(milestones[-1]):
        spec, fit = synthetic(i, d, rng)
        gen = eng.store.generation
        t0 = time.perf_counter()
        eng.submit_task(spec)
        sub = eng.submit_fit(fit)
        eng.step()
        dt = time.perf_counter() - t0
        assert sub.accepted, sub.message
        st = eng.elirl.solver_stats()
        if prev is not None and eng.store.generation == gen:
            lat.append(dt)
            its.append(st['iterations'] - prev['iterations'])
            facts.append(st['factorisations'] - prev['factorisations'])
        prev = st
        if i + 1 in milestones:
            w = np.array(lat[-window:])
            rows.append({
                'd': d, 'k': k, 'solver': solver, 'tasks': i + 1,
                'p50_ms': 1e3 * float(np.median(w)), 'p99_ms': 1e3 * float(np.percentile(w, 99)),
                'tasks_per_s': float(len(w) / w.sum()),
                'iterations_per_update': float(np.mean(its[-window:])),
                'factorisations_per_update': float(np.mean(facts[-window:])),
                'fallbacks': st['fallbacks'], 'L_error': exact_error(eng.elirl),
                'probe_ms': probe_ms(), 'log_bytes': eng.store.last_write_bytes,
                'elapsed_s': time.perf_counter() - t_start})
            r = rows[-1]
            print(f'  d={d} k={k} {solver:9s} {i + 1:>6} tasks: p50 {r["p50_ms"]:.1f} ms, '
                  f'{r["tasks_per_s"]:.1f}/s, its {r["iterations_per_update"]:.1f}, '
                  f'err {r["L_error"]:.1e}, {r["elapsed_s"]:.0f} s', flush=True)
    eng.close()
    return rows


def journal_costs(d=218, n=200):
    """
    Median ms to encode and append one update-log record, with and without its fsync.

    Records as the store writes them (:func:`elirl_ros.engine.journal.encode_record`,
    ``append_record``): alpha (d,) with the full Hessian (d, d), with its upper
    triangle only, and without it; ``n`` appends each to a fresh log in a temporary
    directory. Returns rows ``(what, bytes, fsync, encode ms, append ms, append p99 ms)``.
    """
    from elirl_ros.engine.journal import append_record, encode_record
    rng = np.random.default_rng(0)
    B = rng.normal(size=(d, 10))
    H, alpha = B @ B.T / 10, rng.normal(size=d)
    kinds = [('alpha + Hessian (d x d)', {'u0.alpha': alpha, 'u0.hessian': H}),
             ('alpha + upper triangle', {'u0.alpha': alpha, 'u0.h': H[np.triu_indices(d)]}),
             ('alpha only', {'u0.alpha': alpha})]
    out = []
    tmp = Path(tempfile.mkdtemp(prefix='bench_lstep_log_'))
    try:
        for what, arrays in kinds:
            for fsync in (True, False):
                path = tmp / 'log.bin'
                path.unlink(missing_ok=True)
                enc, app = [], []
                for i in range(n):
                    t0 = time.perf_counter()
                    rec = encode_record({'kind': 'step', 'i': i}, arrays)
                    t1 = time.perf_counter()
                    append_record(path, rec, fsync=fsync)
                    app.append(time.perf_counter() - t1)
                    enc.append(t1 - t0)
                out.append((what, len(rec), fsync, 1e3 * float(np.median(enc)),
                            1e3 * float(np.median(app)), 1e3 * float(np.percentile(app, 99))))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


#: Timing fields of a row: over repeated runs of one (d, k, solver, tasks) the report
#: gives their median (the other fields are deterministic and equal across runs).
TIMED = ('p50_ms', 'p99_ms', 'tasks_per_s', 'probe_ms')


def merge_runs(rows):
    """
    Return one row per (d, k, solver, tasks): medians of :data:`TIMED` over its runs.

    Each merged row has ``runs`` (how many) and ``tasks_per_s_range`` (min, max).
    """
    groups = {}
    for r in rows:
        groups.setdefault((r['d'], r['k'], r['solver'], r['tasks']), []).append(r)
    out = []
    for key in sorted(groups, key=lambda g: (g[0], g[1], g[3], g[2])):
        runs = groups[key]
        merged = dict(runs[0])
        for field in TIMED:
            merged[field] = float(np.median([r[field] for r in runs]))
        rates = [r['tasks_per_s'] for r in runs]
        merged['runs'] = len(runs)
        merged['tasks_per_s_range'] = (min(rates), max(rates))
        out.append(merged)
    return out


def report(rows, args, elapsed):
    lines = ['# L step: exact vs iterative, through the engine (issue 30)', '',
             f'Measured {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())} with '
             f'`python benchmarks/bench_lstep.py {" ".join(args.argv)}` ({elapsed:.0f} s).',
             '', f'Machine: {platform.platform()}, Python {platform.python_version()}, '
             f'{os.cpu_count()} CPUs shared with other engineers\' test runs (load average '
             f'at the end {", ".join(f"{x:.2f}" for x in os.getloadavg())}); '
             'OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1; run with `nice`.', '',
             '| d | k | dk | solver | tasks | runs | p50 (ms) | p99 (ms) | tasks/s (range) '
             '| PCG iterations /update | factorisations /update | fallbacks (total) '
             '| L error vs exact solve | probe (ms) |', '|' + '---|' * 14]
    for r in merge_runs(rows):
        lo, hi = r['tasks_per_s_range']
        spread = f' ({lo:.1f} - {hi:.1f})' if r['runs'] > 1 else ''
        lines.append(
            f'| {r["d"]} | {r["k"]} | {r["d"] * r["k"]} | {r["solver"]} | {r["tasks"]} | '
            f'{r["runs"]} | {r["p50_ms"]:.1f} | {r["p99_ms"]:.1f} | '
            f'{r["tasks_per_s"]:.1f}{spread} | '
            f'{r["iterations_per_update"]:.1f} | {r["factorisations_per_update"]:.2f} | '
            f'{r["fallbacks"]} | {r["L_error"]:.1e} | {r["probe_ms"]:.2f} |')
    lines += ['', f'* Stream of fits from fitters (`submit_task` + `submit_fit` + `step()` per '
              'fit, a new task each; `bench_fleet.synthetic`: rank-10 PSD Hessians, random '
              f'alpha), knowledge base in log mode, update log fsynced every '
              f'{args.log_sync_every} record(s) (`log_sync_every`). p50 / p99 / tasks/s: the '
              f'last {WINDOW} updates before the milestone (tasks/s = 1 / their mean); the '
              'first update (the snapshot) is left out. `runs`: runs of the row, each in '
              'a fresh process (`--repeats`, or several `--from-json` files holding the '
              'row); with more than one, p50, p99, tasks/s and the probe are medians over '
              'them and the range is that of tasks/s (the 10,000-task rows take minutes '
              'each). The machine is shared: compare rows through the '
              'probe (a 500 x 500 Cholesky factorisation and solve measured at the '
              'milestone) and iterations, not only through milliseconds.',
              '* L error: ||L - L*|| / ||L*|| with L* the exact (Cholesky) solve of the '
              "learner's own A, b and T at the milestone (0 for the exact solver: it is that "
              'solve). PCG iterations, factorisations: per update over the same window '
              '(the exact solver factorises every update).',
              '* Scaled down for time: 10,000 tasks only at d = 50 and at d = 218, k = 5; '
              '1,000 at d = 218, k = 10 and d = 442, k = 5; 100 at d = 442, k = 10.']
    if args.journal:
        lines += ['', '## Update log: what one record costs (d = 218)', '',
                  '| record | bytes | fsync | encode (ms) | append (ms) | append p99 (ms) |',
                  '|---|---|---|---|---|---|']
        for what, n, fsync, enc, app, p99 in journal_costs():
            lines.append(f'| {what} | {n} | {"yes" if fsync else "no"} | {enc:.2f} | '
                         f'{app:.2f} | {p99:.2f} |')
        lines += ['', '* Median of 200 appends to a fresh log (`journal.encode_record`, '
                  '`append_record`) on this machine\'s disk; "append" with fsync includes '
                  'it. What the fsync adds depends on the disk\'s load as much as on the '
                  'bytes: see the notes below.']
    return '\n'.join(lines) + '\n'


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='smoke run (small sizes)')
    p.add_argument('--log-sync-every', type=int, default=10)
    p.add_argument('--journal', action='store_true',
                   help='also measure what one update-log record costs (d = 218)')
    p.add_argument('--only', default='', help='comma-separated d:k pairs to run, e.g. 218:5')
    p.add_argument('--solvers', default='exact,iterative',
                   help='comma-separated solvers to run (default both)')
    p.add_argument('--repeats', type=int, default=1,
                   help='runs of each (d, k, solver), each in a fresh process; the report '
                        'gives medians')
    p.add_argument('--from-json', type=Path, nargs='*', default=None,
                   help='write the report from the rows of these --json files (no runs)')
    p.add_argument('--output', type=Path, default=None, help='write the Markdown table here')
    p.add_argument('--json', type=Path, default=None, help='write the raw results here')
    p.add_argument('--overwrite', action='store_true')
    args = p.parse_args(argv)
    args.argv = argv
    for path in (args.output, args.json):
        if path is not None and path.exists() and not args.overwrite:
            p.error(f'{path} exists; pass --overwrite')
    unknown = set(args.solvers.split(',')) - {'exact', 'iterative'}
    if unknown or args.repeats < 1:
        p.error(f'--solvers takes exact and/or iterative (got {args.solvers!r}); '
                f'--repeats >= 1 (got {args.repeats})')
    grid = QUICK if args.quick else GRID
    if args.only:
        keep = {tuple(int(x) for x in pair.split(':')) for pair in args.only.split(',')}
        grid = [g for g in grid if (g[0], g[1]) in keep]
    t0 = time.perf_counter()
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix='bench_lstep_'))
    if args.from_json is not None:
        grid = []
        for path in args.from_json:
            rows += json.loads(path.read_text())
    try:
        for d, k, milestones in grid:
            for solver in args.solvers.split(','):
                for rep in range(args.repeats):
                    kb = tmp / f'kb-{d}-{k}-{solver}-{rep}'
                    rows += _isolated(run, d, k, solver, milestones, kb, args.log_sync_every)
                    shutil.rmtree(kb, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows.sort(key=lambda r: (r['d'], r['k'], r['tasks'], r['solver']))
    write_results(report(rows, args, time.perf_counter() - t0), rows, args)
    return 0


if __name__ == '__main__':
    sys.exit(main())
