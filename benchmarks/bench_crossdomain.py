#!/usr/bin/env python3
"""
Cross-domain ELIRL update cost (spec 5, Appendix C) against plain per-group ELIRL.

A learner holds ``G`` groups of feature dimension ``d_g`` with 3 tasks each
(random ``alpha`` and PSD Hessians of rank ``d_g``), k = 5.  Timed, each the median
of ``--repeats`` runs on a fresh copy of that learner:

* ``CrossDomainELIRL.observe`` of a new task of one group: encode against
  ``Psi_g L``, accumulate, one round (ridge solve of ``d_g * d`` unknowns for
  ``Psi_g``, block-coordinate sweeps over L's columns), with ``psi_prior`` zero;
* a revisit of an older task of that group (remove its contribution, one round
  without it, encode, add, one round);
* ``ELIRL.observe`` of the same new task into that group's own ELIRL (the
  ``pergroup`` baseline: Cholesky solve of ``d_g * k`` unknowns).

Only the updated group is re-projected onto vec(L) per round (the others come from
a cache), so the cost grows with ``G`` only through assembling the dk x dk system.
``OPENBLAS_NUM_THREADS`` (and OMP / MKL) are set to 1 before numpy is imported.
Each cell: wall time, process CPU time in brackets (they differ when other
processes share the cores).  Timings are printed, never asserted.

Usage::

    python3 benchmarks/bench_crossdomain.py                 # the table below
    python3 benchmarks/bench_crossdomain.py --quick         # smoke run (tests)
"""

import os


import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from elirl_ros.blas import hold_blas_threads  # noqa: E402

from elirl_ros.core.crossdomain import CrossDomainELIRL  # noqa: E402
from elirl_ros.core.elirl import ELIRL  # noqa: E402

K = 5
FULL = [(4, 20, 5), (16, 20, 5), (64, 20, 5), (16, 140, 5), (16, 140, 10)]
QUICK = [(2, 8, 3)]


def _pair(rng, dim):
    B = rng.standard_normal((dim, dim))
    return rng.standard_normal(dim), B @ B.T / dim


def _median(setup, op, repeats):
    """Median (wall, process CPU) seconds of ``op(setup())`` over fresh setups (not timed)."""
    wall, cpu = [], []
    for _ in range(repeats):
        obj = setup()
        t0, c0 = time.perf_counter(), time.process_time()
        op(obj)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return [statistics.median(wall), statistics.median(cpu)]


def _learners(G, d_g, latent, seed):
    """Build the cross-domain learner (G groups x 3 tasks) and group 0's own ELIRL."""
    rng = np.random.default_rng(seed)
    cross = CrossDomainELIRL(k=K, latent_dim=latent, mu=0.1, psi_ridge=1e-2,
                             basis_ridge=1e-3, seed=seed)
    own = ELIRL(K, 0.1, 1e-2, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in range(3):
            for g in range(G):
                alpha, H = _pair(rng, d_g)
                cross.observe(f"g{g}-t{t}", alpha, H, group=g)
                if g == 0:
                    own.observe(f"g{g}-t{t}", alpha, H)
    return cross, own


def measure(G, d_g, latent, repeats, seed=0):
    """Median seconds of the three updates for one (G, d_g, latent_dim)."""
    rng = np.random.default_rng(seed + 1)
    alpha, H = _pair(rng, d_g)
    new_alpha, new_H = _pair(rng, d_g)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        new = _median(lambda: _learners(G, d_g, latent, seed)[0],
                      lambda m: m.observe("new", alpha, H, group=0), repeats)
        revisit = _median(lambda: _learners(G, d_g, latent, seed)[0],
                          lambda m: m.observe("g0-t0", new_alpha, new_H), repeats)
        own = _median(lambda: _learners(1, d_g, latent, seed)[1],
                      lambda m: m.observe("new", alpha, H), repeats)
    return {"G": G, "d_g": d_g, "latent_dim": latent, "k": K, "crossdomain_new": new,
            "crossdomain_revisit": revisit, "pergroup_new": own}


def _ms(x):
    return f"{1e3 * x[0]:.2f} ms ({1e3 * x[1]:.2f})"


def table(rows, repeats):
    lines = [f"cross-domain ELIRL update vs per-group ELIRL (k = {K}; medians of {repeats} "
             f"runs, wall time with process CPU time in brackets; "
             f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '?')})", "",
             "| groups G | d_g | latent d | cross-domain new task | cross-domain revisit of an "
             "older task | per-group ELIRL new task |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['G']} | {r['d_g']} | {r['latent_dim']} | {_ms(r['crossdomain_new'])} "
                     f"| {_ms(r['crossdomain_revisit'])} | {_ms(r['pergroup_new'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--quick", action="store_true", help="one toy size, 1 repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None, help="also write the numbers as JSON here")
    args = p.parse_args(argv)
    sizes, repeats = (QUICK, 1) if args.quick else (FULL, args.repeats)
    rows = [measure(G, d_g, latent, repeats) for G, d_g, latent in sizes]
    out = table(rows, repeats)
    sys.stdout.write(out)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "repeats": repeats}, indent=1))
    return 0


if __name__ == "__main__":
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
