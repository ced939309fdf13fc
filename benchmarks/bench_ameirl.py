#!/usr/bin/env python3
"""
AME-IRL benchmark: fit time against the demonstration length T and the feature count d.

Task: the navigation point mass (dt 0.1, damping 0.5; 2-D actions) with
``d - 1`` Gaussian bumps (random centres on [-1, 1]^2, width 0.35) plus the
control cost; true weights: bumps N(0, 1.5^2), control cost 0.2.  N = 8
demonstrations per task, each optimised under the true reward from a random
start (one L-BFGS-B run from zeros) and perturbed by N(0, 0.05^2) action
noise (so ``g_r != 0``, as with a person's demonstrations).  Demonstration
generation is not timed.

Rows (each the median of ``--repeats`` runs, ``OPENBLAS_NUM_THREADS=1``):

* ``loglik``: one Laplace log-likelihood + gradient evaluation over the N
  demonstrations (the Riccati pass, O(T) per demonstration),
* ``loglik_dense``: the same value from dense ``g``, ``H`` and a Cholesky of
  ``-H_r`` (reference, O(d T^2 m^2) to form ``H_r`` plus O((Tm)^3)),
* ``fit_identity``: ``AMEIRL("identity").fit`` (stage terms + L-BFGS only),
* ``fit``: ``AMEIRL().fit`` with the continuous default Hessian
  (``covariance``: dense derivatives, one Cholesky and 200 sampled rollouts per
  demonstration) and the default evaluation (``auto``: dense up to
  ``DENSE_MAX_ACTIONS`` = 160 action entries per demonstration, Riccati above),
* ``fit_riccati``: the same fit with ``evaluation="riccati"`` (the evaluation
  before issue 24: one Riccati pass per evaluation, a Python loop over T),
* ``fit_loglik``: the part of ``fit`` spent in likelihood evaluations (timed
  inside the fit; the rest is stage terms, dense derivatives, the optimiser's
  own work and the Hessian),
* ``hessian_exact``: the exact (observed-information) Hessian at alpha,
  O(d (Tm)^3) per demonstration; skipped where ``d (Tm)^3 > 2e9``.

The growth exponent of a row is the least-squares slope of log(time) against
log(T) at the middle d.

Usage::

    python3 benchmarks/bench_ameirl.py                      # T 25..200, d 10/20/40
    python3 benchmarks/bench_ameirl.py --output benchmarks/results/ameirl.md
    python3 benchmarks/bench_ameirl.py --quick               # smoke run (tests)
"""

import os


import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from elirl_ros.blas import hold_blas_threads  # noqa: E402
from elirl_ros.core import ameirl  # noqa: E402
from elirl_ros.core.ameirl import (AMEIRL, demo_terms, dense_log_likelihood,  # noqa: E402
                                   laplace_log_likelihood, nll_hessian)
from elirl_ros.core.continuous import (make_task, optimise_actions,  # noqa: E402
                                       reward_derivatives, rollout)

ROWS = [("loglik", "log-likelihood + gradient (Riccati)"),
        ("loglik_dense", "log-likelihood, dense Cholesky (reference)"),
        ("fit_identity", "fit, identity Hessian"),
        ("fit", "fit, default (covariance) Hessian"),
        ("fit_riccati", "fit, default Hessian, Riccati evaluation"),
        ("fit_loglik", "of which likelihood evaluations"),
        ("hessian_exact", "exact Hessian at alpha")]
EXACT_BUDGET = 2e9


def make_problem(T: int, d: int, n_demos: int, seed: int):
    """Build the task, true weights and ``n_demos`` noisy optimal demonstrations."""
    rng = np.random.default_rng(seed)
    m = d - 1
    centres = rng.uniform(-1.0, 1.0, size=(m, 2))
    task = make_task("point_mass", [0.1, 0.5], "gaussian_bumps+control_cost",
                     np.concatenate([[m], centres.ravel(), np.full(m, 0.35)]))
    theta = np.concatenate([1.5 * rng.standard_normal(m), [0.2]])
    demos = []
    for _ in range(n_demos):
        x0 = np.concatenate([rng.uniform(-1, 1, 2), [0.0, 0.0]])
        u, _ = optimise_actions(task, theta, x0, T, inits=[np.zeros((T, 2))], u_max=6.0,
                                tol=1e-6)
        u = u + 0.05 * rng.standard_normal(u.shape)
        demos.append((rollout(task, x0, u)[:-1], u))
    return task, theta, demos


def _median(fun, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fun()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _timed_fit(task, demos, repeats: int):
    """Median (fit seconds, seconds inside likelihood evaluations, evaluations) of AMEIRL().fit."""
    spent = [0.0]
    originals = {name: getattr(ameirl, name)
                 for name in ("laplace_log_likelihood", "dense_laplace_log_likelihood")}

    def wrap(fun):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fun(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - t0
        return timed

    runs = []
    try:
        for name, fun in originals.items():
            setattr(ameirl, name, wrap(fun))
        for _ in range(repeats):
            spent[0] = 0.0
            t0 = time.perf_counter()
            fit = AMEIRL().fit(task, demos)
            runs.append((time.perf_counter() - t0, spent[0], fit.n_evaluations))
    finally:
        for name, fun in originals.items():
            setattr(ameirl, name, fun)
    runs.sort()
    return runs[len(runs) // 2]


def measure(T: int, d: int, n_demos: int, repeats: int, seed: int = 0) -> dict:
    """Time every row for one (T, d); returns ``{row: seconds or None}``."""
    task, theta, demos = make_problem(T, d, n_demos, seed)
    fit = AMEIRL("identity").fit(task, demos)
    alpha = fit.alpha
    batches, terms = demo_terms(task, demos)
    dense = [reward_derivatives(task, xs[0], us, terms=st) for (xs, us), st in zip(demos, terms)]
    out = {
        "loglik": _median(lambda: laplace_log_likelihood(alpha, batches), repeats),
        "loglik_dense": _median(lambda: [dense_log_likelihood(alpha, g, H) for g, H in dense],
                                repeats),
        "fit_identity": _median(lambda: AMEIRL("identity").fit(task, demos), repeats),
        "fit_riccati": _median(lambda: AMEIRL(evaluation="riccati").fit(task, demos), repeats),
        "hessian_exact": None,
        "iterations": fit.iterations,
    }
    out["fit"], out["fit_loglik"], out["evaluations"] = _timed_fit(task, demos, repeats)
    if d * (2 * T) ** 3 <= EXACT_BUDGET:
        out["hessian_exact"] = _median(
            lambda: [nll_hessian(alpha, *reward_derivatives(task, xs[0], us, terms=st))
                     for (xs, us), st in zip(demos, terms)], repeats)
    return out


def exponent(Ts, times) -> float:
    """Least-squares slope of log(time) against log(T) (NaN with < 2 points)."""
    pts = [(np.log(T), np.log(t)) for T, t in zip(Ts, times) if t]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def main(argv=None) -> int:
    """Run the benchmark and print (or write) the markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    parser.add_argument("--T", type=int, nargs="+", default=[25, 50, 100, 200])
    parser.add_argument("--d", type=int, nargs="+", default=[10, 20, 40])
    parser.add_argument("--demos", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="T 10/20, d 5, 2 demos, 1 repeat")
    parser.add_argument("--output", help="also write the table to this file")
    args = parser.parse_args(argv)
    if args.quick:
        args.T, args.d, args.demos, args.repeats = [10, 20], [5], 2, 1
    results = {(T, d): measure(T, d, args.demos, args.repeats)
               for d in args.d for T in args.T}
    lines = [f"# AME-IRL fit time ({args.demos} demonstrations, 2-D actions)", "",
             f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
             f"{platform.machine()}, Python {platform.python_version()}, numpy "
             f"{np.__version__}; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}; "
             f"median of {args.repeats} runs; seconds.", ""]
    for key, label in ROWS:
        lines += [f"## {label} (`{key}`)", "",
                  "| d \\ T | " + " | ".join(str(T) for T in args.T) + " | exponent in T |",
                  "|---|" + "---|" * (len(args.T) + 1)]
        for d in args.d:
            times = [results[(T, d)][key] for T in args.T]
            cells = ["skipped" if t is None else f"{t:.4f}" for t in times]
            lines.append(f"| {d} | " + " | ".join(cells) + f" | {exponent(args.T, times):.2f} |")
        lines.append("")
    lines += ["L-BFGS iterations of the identity fit: " + ", ".join(
        f"T={T} d={d}: {results[(T, d)]['iterations']}" for d in args.d for T in args.T), ""]
    lines += ["Default fit (`fit`), its time split: " + "; ".join(
        f"T={T} d={d}: {r['fit']:.3f} s = {r['fit_loglik']:.3f} s in {r['evaluations']} "
        f"likelihood evaluations + {r['fit'] - r['fit_loglik']:.3f} s the rest"
        for d in args.d for T in args.T for r in [results[(T, d)]]), ""]
    text = "\n".join(lines)
    sys.stdout.write(text)
    if args.output:
        with open(args.output, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
