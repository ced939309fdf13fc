#!/usr/bin/env python3
r"""
Where one ELIRL update's time goes through the engine (issue 30), and what bounds it.

The stream of :mod:`bench_lstep` (fits from fitters, a new task each,
:func:`bench_fleet.synthetic`, knowledge base in log mode, ``log_sync_every`` 10) is
fed up to ``--tasks`` tasks; over the next ``--window`` updates the time spent in each
phase is summed by wrapping the functions that do the work (the wrappers add about a
microsecond per call):

* intake: ``submit_task`` (the description checked and its model built) and
  ``submit_fit`` (the fit checked: digest, dimensions, PSD test);
* ``step()``, and inside it: the PSD projection of the Hessian, the lasso code, the
  Kronecker update of ``A``, PCG, the Cholesky factorisations (refreshes), and the
  commit (log record encoded, appended, group-committed fsync).

The run is repeated ``--repeats`` times in fresh processes and medians are reported.
A second table gives what one PCG iteration costs at the same ``dk`` (a ``symv`` with
``A`` in double precision, and two triangular solves with the factor in double and in
single precision) and the bytes each reads, which bound an iteration by the memory
bandwidth they reach.

Usage (inside the dev env: ``source tools/env.sh``)::

    python benchmarks/bench_lstep_phases.py --quick            # smoke run (seconds)
    python benchmarks/bench_lstep_phases.py --d 218 --k 5 --tasks 1000 --window 300 \
        --repeats 3 --output benchmarks/results/lstep_phases.md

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

from bench_fleet import _isolated, synthetic  # noqa: E402

#: (label, module, attribute): the functions whose time is summed, inside step().
PHASES = [('PSD projection', 'elirl_ros.core.elirl', 'project_psd'),
          ('lasso code', 'elirl_ros.core.lasso', '_solve_quadratic_lasso'),
          ('Kronecker update of A', 'elirl_ros.core.elirl', '_kron_update'),
          ('PCG', 'elirl_ros.core.lifelong.solvers', 'pcg'),
          ('Cholesky (refresh)', 'elirl_ros.core.lifelong.solvers', 'cholesky_step'),
          ('commit (log record, fsync)', 'elirl_ros.engine.store',
           'KnowledgeBaseStore.commit')]


def _wrap(acc, label, module, attr):
    """Replace ``module.attr`` (``Class.method`` allowed) by a timed wrapper."""
    import importlib
    owner = importlib.import_module(module)
    parts = attr.split('.')
    for part in parts[:-1]:
        owner = getattr(owner, part)
    inner = getattr(owner, parts[-1])

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            acc[label] = acc.get(label, 0.0) + time.perf_counter() - t0

    setattr(owner, parts[-1], timed)


def phases(d, k, tasks, window, solver='iterative'):
    """Feed ``tasks`` fits, then time ``window`` more by phase; return ms per update."""
    from elirl_ros.engine import EngineConfig, LearnerEngine
    rng = np.random.default_rng(d * 100 + k)
    kb = Path(tempfile.mkdtemp(prefix='bench_lstep_phases_'))
    try:
        eng = LearnerEngine(EngineConfig(k=k, knowledge_base=str(kb), solver=solver,
                                         log_sync_every=10), snapshot_every=10 ** 9)
        items = [synthetic(i, d, rng) for i in range(tasks + window)]
        for spec, fit in items[:tasks]:
            eng.submit_task(spec)
            eng.submit_fit(fit)
            eng.step()
        acc = {}
        for label, module, attr in PHASES:
            _wrap(acc, label, module, attr)
        before = eng.elirl.solver_stats()
        t_task = t_fit = t_step = 0.0
        for spec, fit in items[tasks:]:
            t0 = time.perf_counter()
            eng.submit_task(spec)
            t1 = time.perf_counter()
            sub = eng.submit_fit(fit)
            t2 = time.perf_counter()
            eng.step()
            t3 = time.perf_counter()
            assert sub.accepted, sub.message
            t_task, t_fit, t_step = t_task + t1 - t0, t_fit + t2 - t1, t_step + t3 - t2
        after = eng.elirl.solver_stats()
        dtype = str(eng.elirl._factor.c.dtype) if eng.elirl._factor is not None else '-'
        eng.close()
    finally:
        shutil.rmtree(kb, ignore_errors=True)
    ms = {label: 1e3 * t / window for label, t in acc.items()}
    ms.update({'submit_task': 1e3 * t_task / window, 'submit_fit': 1e3 * t_fit / window,
               'step()': 1e3 * t_step / window})
    ms['total'] = ms['submit_task'] + ms['submit_fit'] + ms['step()']
    ms['step() other'] = ms['step()'] - sum(ms.get(label, 0.0) for label, _, _ in PHASES)
    its = (after['iterations'] - before['iterations']) / window
    facts = (after['factorisations'] - before['factorisations']) / window
    return {'ms': ms, 'iterations_per_update': its, 'factorisations_per_update': facts,
            'factor_dtype': dtype}


def iteration_costs(n, repeats=50):
    """Median ms and bytes read of one PCG iteration's parts at ``dk = n``."""
    from scipy.linalg import blas, cho_factor
    rng = np.random.default_rng(0)
    G = rng.standard_normal((n, n))
    M = np.asfortranarray(G @ G.T / n + np.eye(n))
    c = np.asfortranarray(cho_factor(M, lower=False)[0])
    c32 = np.asfortranarray(c, dtype=np.float32)
    v = rng.standard_normal(n)
    v32 = v.astype(np.float32)
    tri = n * (n + 1) // 2

    def symv():
        blas.dsymv(1.0, M, v, lower=0)

    def trsv64():
        blas.dtrsv(c, blas.dtrsv(c, v, trans=1, lower=0), lower=0)

    def trsv32():
        blas.strsv(c32, blas.strsv(c32, v32, trans=1, lower=0), lower=0)

    # as in PCG, the product with A and the solves with the factor alternate, so
    # neither matrix is read from a cache the other one has not flushed
    times = {'symv': [], 'trsv64': [], 'trsv32': []}
    for trsv, key in ((trsv64, 'trsv64'), (trsv32, 'trsv32')):
        for _ in range(repeats):
            t0 = time.perf_counter()
            symv()
            t1 = time.perf_counter()
            trsv()
            times['symv'].append(t1 - t0)
            times[key].append(time.perf_counter() - t1)
    med = {key: 1e3 * float(np.median(ts)) for key, ts in times.items()}
    return [('symv with A (float64)', tri * 8, med['symv']),
            ('two trsv, float64 factor', 2 * tri * 8, med['trsv64']),
            ('two trsv, float32 factor', 2 * tri * 4, med['trsv32'])]


def report(args, results, costs, elapsed):
    d, k = args.d, args.k
    labels = ['submit_task', 'submit_fit', 'step()'] + [p[0] for p in PHASES] + \
        ['step() other', 'total']
    med = {lab: float(np.median([r['ms'].get(lab, 0.0) for r in results])) for lab in labels}
    lo = {lab: min(r['ms'].get(lab, 0.0) for r in results) for lab in labels}
    hi = {lab: max(r['ms'].get(lab, 0.0) for r in results) for lab in labels}
    its = float(np.median([r['iterations_per_update'] for r in results]))
    facts = float(np.median([r['factorisations_per_update'] for r in results]))
    lines = [f'# Where one update goes: d = {d}, k = {k}, after {args.tasks} tasks (issue 30)',
             '', f'Measured {time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())} with '
             f'`python benchmarks/bench_lstep_phases.py {" ".join(args.argv)}` '
             f'({elapsed:.0f} s).', '',
             f'Machine: {platform.platform()}, Python {platform.python_version()}, '
             f'{os.cpu_count()} CPUs shared (load average at the end '
             f'{", ".join(f"{x:.2f}" for x in os.getloadavg())}); '
             'OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1.', '',
             f'`solver: iterative`, {args.window} updates after {args.tasks} tasks, '
             f'{len(results)} run(s) in fresh processes: median (min - max) ms per update. '
             f'PCG iterations per update {its:.1f}, factorisations per update {facts:.3f}, '
             f'factor kept as {results[0]["factor_dtype"]}.', '',
             '| phase | ms per update | share |', '|---|---|---|']
    for lab in labels:
        indent = '&nbsp;&nbsp;' if lab in [p[0] for p in PHASES] + ['step() other'] else ''
        lines.append(f'| {indent}{lab} | {med[lab]:.2f} ({lo[lab]:.2f} - {hi[lab]:.2f}) | '
                     f'{100 * med[lab] / med["total"]:.0f} % |')
    n = d * k
    lines += ['', f'## One PCG iteration at dk = {n}', '',
              '| part | bytes read | ms (median, alternating as in PCG) | GB/s |',
              '|---|---|---|---|']
    for what, nbytes, ms in costs:
        lines.append(f'| {what} | {nbytes / 1e6:.2f} MB | {ms:.3f} | '
                     f'{nbytes / ms / 1e6:.1f} |')
    per_it = costs[0][2] + costs[2][2]
    lines += ['', f'* An iteration with the single-precision factor: {per_it:.2f} ms, so '
              f'{its:.1f} iterations are at least {its * per_it:.1f} ms of each update; '
              f'the Kronecker update reads the upper block triangle of `A` and writes it '
              f'into the buffer the state let go of ({d * d * k * (k + 1) // 2 * 8 / 1e6:.1f} '
              f'MB each).']
    return '\n'.join(lines) + '\n'


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--d', type=int, default=218)
    p.add_argument('--k', type=int, default=5)
    p.add_argument('--tasks', type=int, default=1000)
    p.add_argument('--window', type=int, default=300)
    p.add_argument('--repeats', type=int, default=3)
    p.add_argument('--quick', action='store_true', help='smoke run (d 20, k 3, 40 tasks)')
    p.add_argument('--output', type=Path, default=None, help='write the Markdown here')
    p.add_argument('--json', type=Path, default=None, help='write the raw results here')
    p.add_argument('--overwrite', action='store_true')
    args = p.parse_args(argv)
    args.argv = argv
    if args.quick:
        args.d, args.k, args.tasks, args.window, args.repeats = 20, 3, 40, 20, 1
    for path in (args.output, args.json):
        if path is not None and path.exists() and not args.overwrite:
            p.error(f'{path} exists; pass --overwrite')
    t0 = time.perf_counter()
    results = []
    for rep in range(args.repeats):
        results.append(_isolated(phases, args.d, args.k, args.tasks, args.window))
        print(f'  run {rep + 1}/{args.repeats}: {results[-1]["ms"]["total"]:.2f} ms per '
              f'update, {results[-1]["iterations_per_update"]:.1f} PCG iterations',
              flush=True)
    text = report(args, results, iteration_costs(args.d * args.k), time.perf_counter() - t0)
    print(text)
    if args.output is not None:
        args.output.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
