#!/usr/bin/env python3
"""
Core benchmarks: MaxEnt IRL fit, Hessians, ELIRL update, memory, MCE IRL peer.

Measures, on an n×n slip grid (5 actions stay/+y/+x/−y/−x, intended move with
probability 0.7, each other move 0.075; d random binary "disc" features, the
last one a bias; γ = 0.9; N demonstrations of length T sampled from the soft
policy of a sparse true reward, uniform random starts):

* ``MaxEntIRL(hessian="identity").fit`` (spec 3.1, discounted) and the full
  ``MaxEntIRL(hessian="exact").fit`` (fit + exact Hessian, spec 3.3),
* ``hessian_at`` for "exact", "covariance" and "sampled" at the fitted α,
* one NLL + gradient evaluation,
* ``ELIRL.observe`` of a new task (encode + A, b accumulation + Cholesky
  solve of the dk×dk system, spec 2 steps 2–6) after a few prior tasks, a
  revisit of that task, and ``ELIRL.encode`` alone,
* peak memory: tracemalloc peak of one fit + exact Hessian, and the worker
  process's peak RSS (``resource.getrusage``),
* the finite-horizon version of the same problem (horizon T, the
  demonstrations' empirical start distribution, the true reward): our
  ``soft_policy`` + ``visitation`` (spec 3.2) against the ``imitation``
  library's ``mce_partition_fh`` + ``mce_occupancy_measures`` (run by
  ``bench_imitation.py`` in the private env ``benchmarks/.peer_env``), their
  times, the ratio and the largest visitation difference.

Each grid size runs in its own worker subprocess (so peak RSS is per size);
every time is the median of ``--repeats`` runs.  ``OPENBLAS_NUM_THREADS``,
``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` are set to 1 here, before numpy is
imported.  Timings are printed, never asserted.

Usage::

    python3 benchmarks/bench_core.py                       # 16, 32, 64; 5 repeats
    python3 benchmarks/bench_core.py --output benchmarks/results/core.md
    python3 benchmarks/bench_core.py --quick --peer off    # smoke run (tests)
"""

import os


import argparse  # noqa: E402
import datetime  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shlex  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy.sparse as sp  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from elirl_ros.blas import hold_blas_threads  # noqa: E402

DEFAULT_PEER_PYTHON = HERE / ".peer_env" / "bin" / "python"
PEER_SCRIPT = HERE / "bench_imitation.py"

#: grid moves: stay, +y, +x, −y, −x (spec 6.1 action order)
MOVES = np.array([[0, 0], [0, 1], [1, 0], [0, -1], [-1, 0]])
P_INTENDED = 0.7

#: targets at 1024 states (issue 3), printed beside the measurements
TARGETS = {"fit_exact": 2.0, "elirl_observe": 0.2}
TARGET_STATES = 1024


# ----------------------------------------------------------------------------
# problem generation (numpy only; independent of the code being measured)
# ----------------------------------------------------------------------------

def grid_successors(n):
    """
    Successor table of the n×n grid.

    Returns
    -------
    succ : ndarray of shape (n*n, 5)
        ``succ[s, m]`` is the cell reached from s by move m (clamped at the
        edges), state ``s = x*n + y``.

    """
    s = np.arange(n * n)
    xy = np.stack([s // n, s % n], axis=1)
    nxt = np.clip(xy[:, None, :] + MOVES[None, :, :], 0, n - 1)
    return nxt[..., 0] * n + nxt[..., 1]


def slip_matrix(succ):
    """
    Slip dynamics as CSR of shape (S*A, S): row ``s*A + a`` is P(·|s, a).

    The intended move happens with probability 0.7, each other move with
    (1 − 0.7)/4 = 0.075; coinciding successors (edges) are summed.
    """
    n_states, n_actions = succ.shape
    p_move = np.full((n_actions, n_actions), (1 - P_INTENDED) / (n_actions - 1))
    np.fill_diagonal(p_move, P_INTENDED)                      # p_move[a, m]
    rows = np.repeat(np.arange(n_states * n_actions), n_actions)
    cols = np.repeat(succ, n_actions, axis=0).reshape(-1)     # (s, a, m) -> succ[s, m]
    vals = np.tile(p_move.reshape(-1), n_states)
    P = sp.coo_matrix((vals, (rows, cols)), shape=(n_states * n_actions, n_states))
    return P.tocsr()


def disc_features(n, d, rng):
    """
    Random binary features ``1[‖pos(s) − c_j‖ < r_j]`` plus a bias column.

    Returns
    -------
    features : ndarray of shape (n*n, d)
        d − 1 random discs (centres uniform over cells, radii U[1, n/2)) and
        a constant last column.

    """
    s = np.arange(n * n)
    xy = np.stack([s // n, s % n], axis=1).astype(float)
    centres = rng.integers(0, n, size=(d - 1, 2)).astype(float)
    radii = rng.uniform(1.0, max(1.5, n / 2), size=d - 1)
    dist = np.sqrt(((xy[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2))
    features = np.ones((n * n, d))
    features[:, :-1] = dist < radii[None, :]
    return features


def sparse_theta(d, rng, n_active=3):
    """Draw true reward weights: ``n_active`` disc features with weight 5(3u − 2)."""
    theta = np.zeros(d)
    idx = rng.choice(d - 1, size=min(n_active, d - 1), replace=False)
    theta[idx] = 5.0 * (3.0 * rng.uniform(size=idx.size) - 2.0)
    return theta


def sample_demos(succ, pi, n_demos, length, rng):
    """
    Roll out the stationary policy ``pi`` (S, A) on the slip grid.

    Returns a list of ``n_demos`` (states, actions) int64 arrays of
    ``length`` steps, uniform random start states.
    """
    n_states, n_actions = pi.shape
    cdf = np.cumsum(pi, axis=1)
    cdf[:, -1] = 1.0
    s = rng.integers(0, n_states, size=n_demos)
    states = np.empty((n_demos, length), dtype=np.int64)
    actions = np.empty((n_demos, length), dtype=np.int64)
    for t in range(length):
        a = (rng.uniform(size=n_demos)[:, None] > cdf[s]).sum(axis=1)
        a = np.minimum(a, n_actions - 1)
        slip = rng.uniform(size=n_demos) >= P_INTENDED
        other = (a + rng.integers(1, n_actions, size=n_demos)) % n_actions
        move = np.where(slip, other, a)
        states[:, t], actions[:, t] = s, a
        s = succ[s, move]
    return [(states[i], actions[i]) for i in range(n_demos)]


# ----------------------------------------------------------------------------
# worker: one grid size
# ----------------------------------------------------------------------------

def make_problem(n, args):
    """
    Build one benchmark task.

    Returns
    -------
    P : scipy.sparse.csr_matrix of shape (S*A, S)
    features : ndarray of shape (S, d)
    theta_true : ndarray of shape (d,)
    demos : list of (states, actions) int64 arrays of length ``args.demo_len``

    """
    from elirl_ros.core.maxent import soft_policy
    from elirl_ros.core.mdp import TabularMDP

    rng = np.random.default_rng([args.seed, n])
    if args.domain == "objectworld":
        from elirl_ros.domains.objectworld import objectworld_task
        task = objectworld_task("bench", rng, size=n, n_demos=args.n_demos,
                                demo_len=args.demo_len)
        if task.mdp.discount != args.discount:
            raise ValueError(f"objectworld has discount {task.mdp.discount}; "
                             f"got --discount {args.discount}")
        return (task.mdp.P, np.asarray(task.mdp.features), np.asarray(task.theta_true),
                [(np.asarray(st), np.asarray(ac)) for st, ac in task.demos])
    succ = grid_successors(n)
    P = slip_matrix(succ)
    features = disc_features(n, args.n_features, rng)
    theta_true = sparse_theta(args.n_features, rng)
    pi_true = soft_policy(TabularMDP(P, features, discount=args.discount), theta_true)
    demos = sample_demos(succ, np.asarray(pi_true), args.n_demos, args.demo_len, rng)
    return P, features, theta_true, demos


def _stamp():
    """(wall-clock, process CPU) time in seconds."""
    return time.perf_counter(), time.process_time()


def _record(res, key, wall, cpu):
    res["times"].setdefault(key, []).append(wall)
    res["cpu_times"].setdefault(key, []).append(cpu)


def _timed(res, key, fn, repeats):
    """
    Run ``fn`` ``repeats`` times, recording wall and CPU seconds under ``key``.

    Returns the last result.
    """
    out = None
    for _ in range(repeats):
        w0, c0 = _stamp()
        out = fn()
        w1, c1 = _stamp()
        _record(res, key, w1 - w0, c1 - c0)
    return out


def _maxrss_mib():
    # ru_maxrss is in KiB on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _hessian(hessian_at, mdp, demos, theta, method, seed):
    kwargs = {}
    params = inspect.signature(hessian_at).parameters
    if method == "sampled":
        for name in ("seed", "rng"):
            if name in params:
                kwargs[name] = seed if name == "seed" else np.random.default_rng(seed)
                break
    return hessian_at(mdp, demos, theta, method, **kwargs)


def run_size(n, args):
    """Measure everything for one n×n grid; return a JSON-able dict."""
    from elirl_ros.core.maxent import (MaxEntIRL, hessian_at, negative_log_likelihood,
                                       soft_policy, visitation)
    from elirl_ros.core.mdp import TabularMDP

    rss_start = _maxrss_mib()
    load_start = os.getloadavg()[0]
    repeats = args.repeats
    H = args.demo_len
    P, features, theta_true, demos = make_problem(n, args)
    d = features.shape[1]
    mdp = TabularMDP(P, features, discount=args.discount)
    S, A = mdp.n_states, mdp.n_actions
    res = {"n": n, "domain": args.domain, "n_states": S, "n_actions": A, "n_features": d,
           "nnz": int(P.nnz), "times": {}, "cpu_times": {}, "info": {},
           "env": {v: os.environ.get(v) for v in
                   ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}}

    # --- discounted MaxEnt IRL -------------------------------------------------
    learner = MaxEntIRL(hessian="identity")
    fit = _timed(res, "fit", lambda: learner.fit(mdp, demos), repeats)
    alpha = np.asarray(fit.alpha)
    res["info"]["fit"] = {"iterations": int(fit.iterations),
                          "converged": bool(fit.converged),
                          "nll": float(fit.nll), "message": str(fit.message),
                          "grad_norm": float(fit.grad_norm)}
    full = MaxEntIRL(hessian="exact")
    fit_h = _timed(res, "fit_exact", lambda: full.fit(mdp, demos), repeats)
    res["info"]["fit_exact"] = {"iterations": int(fit_h.iterations),
                                "converged": bool(fit_h.converged)}
    _timed(res, "nll_grad", lambda: negative_log_likelihood(mdp, demos, alpha), repeats)
    for method in ("exact", "covariance", "sampled"):
        _timed(res, "hessian_" + method,
               lambda m=method: _hessian(hessian_at, mdp, demos, alpha, m, args.seed), repeats)

    # --- ELIRL update ----------------------------------------------------------
    try:
        from elirl_ros.core.elirl import ELIRL
    except ImportError as exc:  # reported in the table, never silently dropped
        res["info"]["elirl_error"] = f"{type(exc).__name__}: {exc}"
    else:
        run_elirl(ELIRL, fit_h, args, res)

    # --- memory: one fit + exact Hessian under tracemalloc ----------------------
    tracemalloc.start()
    full.fit(mdp, demos)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    res["memory"] = {"tracemalloc_peak_mib": peak / 2 ** 20,
                     "maxrss_start_mib": rss_start,
                     "maxrss_core_mib": _maxrss_mib()}

    # --- finite horizon: ours ----------------------------------------------------
    mdp_fh = TabularMDP(P, features, horizon=H)
    start = np.bincount([int(st[0]) for st, _ in demos], minlength=S) / len(demos)
    reward = features @ theta_true

    def ours_fh():
        pi = soft_policy(mdp_fh, theta_true)
        return pi, visitation(mdp_fh, pi, start)

    pi_fh, D_fh = _timed(res, "fh_ours", ours_fh, repeats)
    pi_fh, D_fh = np.asarray(pi_fh), np.asarray(D_fh)
    _timed(res, "fh_nll_grad", lambda: negative_log_likelihood(mdp_fh, demos, theta_true),
           repeats)
    _timed(res, "fh_fit", lambda: MaxEntIRL(hessian="identity").fit(mdp_fh, demos), repeats)

    # --- finite horizon: imitation peer -----------------------------------------
    peer = None
    if args.peer_python is not None:
        # imitation's demonstration occupancy: state counts over the demos' H steps
        # plus the state after the last one (H + 1 per demo), per demonstration
        visits = np.bincount(np.concatenate([st for st, _ in demos]), minlength=S)
        demo_om = visits * (H + 1) / (H * len(demos))
        peer = run_peer(args.peer_python, P.toarray().reshape(S, A, S), features,
                        reward, H, start, demo_om, repeats, args.peer_timeout)
        if peer.get("ok"):
            D_imit = peer.pop("D")
            pi_imit = peer.pop("pi")
            for w, c in zip(peer["times"], peer["cpu_times"]):
                _record(res, "fh_imitation", w, c)
            for w, c in zip(peer["step_times"], peer["step_cpu_times"]):
                _record(res, "fh_imitation_step", w, c)
            peer["shapes"] = {"ours_D": list(D_fh.shape), "imitation_D": list(D_imit.shape)}
            peer["max_abs_diff_D_t"] = float(np.max(np.abs(D_imit[:H] - D_fh)))
            peer["max_abs_diff_D_sum"] = float(np.max(np.abs(D_imit[:H].sum(0) - D_fh.sum(0))))
            peer["max_abs_diff_pi"] = float(np.max(np.abs(pi_imit - pi_fh)))
            peer["imitation_Dcum_total"] = float(peer.pop("Dcum").sum())
            peer["ours_D_total"] = float(D_fh.sum())
    res["peer"] = peer
    res["loadavg"] = [load_start, os.getloadavg()[0]]
    return res


def run_elirl(ELIRL, fit_h, args, res):
    """Time ELIRL.observe (new task, then a revisit) and ELIRL.encode into ``res``."""
    d, repeats = res["n_features"], args.repeats
    hess = np.asarray(fit_h.hessian)
    alpha_h = np.asarray(fit_h.alpha)
    prior = []
    prng = np.random.default_rng([args.seed, res['n'], 1])
    for j in range(args.prior_tasks):
        B = prng.normal(size=(d, d // 4 + 1))
        prior.append((f"prior{j}", alpha_h + prng.normal(scale=0.5, size=d),
                      hess * prng.uniform(0.5, 2.0) + B @ B.T / d))

    def fresh_elirl():
        model = ELIRL(k=args.k, mu=args.mu, lam=args.lam, seed=args.seed)
        for task_id, a_j, h_j in prior:
            model.observe(task_id, a_j, h_j)
        return model

    for _ in range(repeats):
        model = fresh_elirl()
        t0 = _stamp()
        model.observe("bench", alpha_h, hess)
        t1 = _stamp()
        model.observe("bench", alpha_h, hess)
        t2 = _stamp()
        model.encode(alpha_h, hess)
        t3 = _stamp()
        for key, (a, b) in (("elirl_observe", (t0, t1)), ("elirl_revisit", (t1, t2)),
                            ("elirl_encode", (t2, t3))):
            _record(res, key, b[0] - a[0], b[1] - a[1])
    res["info"]["elirl"] = {"k": args.k, "mu": args.mu, "lam": args.lam,
                            "prior_tasks": args.prior_tasks}


def run_peer(peer_python, P_dense, features, reward, horizon, start, demo_state_om,
             repeats, timeout):
    """Run bench_imitation.py under the peer interpreter; return its results."""
    with tempfile.TemporaryDirectory(prefix="elirl_bench_") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, P=P_dense, features=features, reward=reward,
                 horizon=np.asarray(horizon), initial_state_dist=start,
                 demo_state_om=demo_state_om, repeats=np.asarray(repeats))
        try:
            proc = subprocess.run([str(peer_python), str(PEER_SCRIPT), str(src), str(dst)],
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"ok": False, "error": f"peer timed out after {timeout} s"}
        if proc.returncode != 0:
            return {"ok": False, "error": f"peer exited {proc.returncode}: "
                                          f"{proc.stderr.strip()[-2000:]}"}
        with np.load(dst, allow_pickle=False) as out:
            return {"ok": True, "D": out["D"], "Dcum": out["Dcum"], "pi": out["pi"],
                    "times": out["times"].tolist(), "cpu_times": out["cpu_times"].tolist(),
                    "step_times": out["step_times"].tolist(),
                    "step_cpu_times": out["step_cpu_times"].tolist(),
                    "step_error": str(out["step_error"]),
                    "times_partition": out["times_partition"].tolist(),
                    "times_occupancy": out["times_occupancy"].tolist(),
                    "versions": json.loads(str(out["versions"]))}


# ----------------------------------------------------------------------------
# parent: run the workers, render the table
# ----------------------------------------------------------------------------

ROWS = [
    ("fit", "MaxEnt fit, discounted (L-BFGS, H = identity)"),
    ("hessian_exact", "exact Hessian (hessian_at)"),
    ("fit_exact", "fit + exact Hessian (MaxEntIRL(hessian='exact').fit)"),
    ("hessian_covariance", "covariance Hessian (closed form)"),
    ("hessian_sampled", "sampled Hessian (10·N rollouts)"),
    ("nll_grad", "one NLL + gradient evaluation"),
    ("elirl_observe", "ELIRL.observe, new task (encode + L update)"),
    ("elirl_revisit", "ELIRL.observe, revisit of that task"),
    ("elirl_encode", "ELIRL.encode only"),
    ("fh_fit", "finite-horizon MaxEnt fit (ours)"),
    ("fh_ours", "finite-horizon soft_policy + visitation (ours)"),
    ("fh_imitation", "imitation mce_partition_fh + mce_occupancy_measures"),
    ("fh_nll_grad", "finite-horizon NLL + gradient (ours)"),
    ("fh_imitation_step", "imitation MCEIRL iteration (linear reward net)"),
]


def _fmt_time(sec):
    if sec is None or not math.isfinite(sec):
        return "—"
    if sec >= 1.0:
        return f"{sec:.2f} s"
    if sec >= 1e-3:
        return f"{sec * 1e3:.1f} ms"
    return f"{sec * 1e6:.0f} µs"


def _median(xs):
    return statistics.median(xs) if xs else None


def render(results, args, command):
    states = [r["n_states"] for r in results]
    lines = []
    add = lines.append
    add("# Core benchmark: MaxEnt IRL, Hessians, ELIRL update, MCE IRL peer")
    add("")
    add(f"Command: `{command}`")
    add("")
    add(f"Date (UTC): {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}; "
        f"machine: {platform.machine()}, {os.cpu_count()} logical cores "
        f"({_cpu_model()}), Python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}.")
    add(f"Code measured: {args.code_version or _code_version()}.")
    add("OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1 set by the script before "
        f"importing numpy; every cell is the median of {args.repeats} runs, wall-clock time "
        "with the process CPU time in brackets (they differ when other processes share "
        "the cores); the growth column and the ratios use CPU times; targets are judged "
        "on both. Each size runs in its own worker process; raw times with --json.")
    loads = ", ".join(f"{r['n']}×{r['n']}: {r['loadavg'][0]:.2f} → {r['loadavg'][1]:.2f}"
                      for r in results if "loadavg" in r)
    if loads:
        add(f"1-minute load average at the start → end of each worker: {loads}.")
    add("")
    if args.domain == "objectworld":
        add("Problem: Objectworld (spec 6.1, `elirl_ros.domains.objectworld.objectworld_task`): "
            "n×n grid, 5 actions, intended move 0.7, others 0.075, 5 outer + 2 inner "
            "colours, d = 7(n−1) + 1 binary distance features incl. bias (d grows with "
            f"n, so the growth column mixes S and d), γ = {args.discount}, "
            f"{args.n_demos} demonstrations of length "
            f"{args.demo_len} from the soft-optimal policy of the true reward, uniform "
            f"random starts; seed {args.seed}.")
    else:
        add(f"Problem: n×n slip grid (5 actions, intended move 0.7, others 0.075), d = "
            f"{args.n_features} random binary disc features (last = bias) at every size, "
            f"γ = {args.discount}, {args.n_demos} demonstrations of length {args.demo_len} "
            "from the soft policy of a sparse true reward (3 active features), uniform "
            f"random starts; seed {args.seed}.")
    add(f"MaxEnt IRL: the package defaults (`MaxEntIRL(hessian=...)`). ELIRL: k = {args.k}, "
        f"μ = {args.mu}, λ = {args.lam}, {args.prior_tasks} prior tasks (perturbed copies "
        "of the fitted α, H) observed before the timed one. Finite horizon: H = "
        "demonstration length, start distribution = the demonstrations' empirical one, "
        "reward = the true one.")
    add("")
    head = ["operation"] + [f"{r['n']}×{r['n']} (S={r['n_states']}, d={r['n_features']})"
                            for r in results]
    if len(results) > 1:
        head.append(f"growth {states[0]}→{states[-1]} (exponent)")
    head.append(f"target @ S={TARGET_STATES}")
    add("| " + " | ".join(head) + " |")
    add("|" + "---|" * len(head))
    for key, label in ROWS:
        meds = [_median(r["times"].get(key, [])) for r in results]
        cpus = [_median(r["cpu_times"].get(key, [])) for r in results]
        row = [label] + [_fmt_time(m) if c is None else f"{_fmt_time(m)} ({_fmt_time(c)})"
                         for m, c in zip(meds, cpus)]
        if len(results) > 1:
            if cpus[0] and cpus[-1]:
                ratio = cpus[-1] / cpus[0]
                expo = math.log(ratio) / math.log(states[-1] / states[0])
                row.append(f"×{ratio:.1f} (S^{expo:.2f})")
            else:
                row.append("—")
        target = TARGETS.get(key)
        if target is not None:
            verdict = ""
            for r, m, c in zip(results, meds, cpus):
                if r["n_states"] == TARGET_STATES and m is not None:
                    verdict = (f": wall {'✓' if m < target else '✗'}, "
                               f"CPU {'✓' if c is not None and c < target else '✗'}")
            row.append(f"< {_fmt_time(target)}{verdict}")
        else:
            row.append("")
        add("| " + " | ".join(row) + " |")

    # derived rows
    def derived(label, fn, fmt):
        vals = []
        for r in results:
            try:
                vals.append(fmt(fn(r)))
            except (KeyError, TypeError, ZeroDivisionError):
                vals.append("—")
        extra = [""] if len(results) == 1 else ["", ""]
        add("| " + " | ".join([label] + vals + extra) + " |")

    derived("imitation / ours, finite-horizon pass (CPU time ratio)",
            lambda r: (_median(r["cpu_times"]["fh_imitation"])
                       / _median(r["cpu_times"]["fh_ours"])),
            lambda v: f"{v:.1f}×")
    derived("imitation iteration / our NLL + gradient (CPU time ratio)",
            lambda r: (_median(r["cpu_times"]["fh_imitation_step"])
                       / _median(r["cpu_times"]["fh_nll_grad"])),
            lambda v: f"{v:.1f}×")
    derived("max abs. difference of D[t] (t < H), ours vs imitation",
            lambda r: r["peer"]["max_abs_diff_D_t"], lambda v: f"{v:.1e}")
    derived("max abs. difference of π[t], ours vs imitation",
            lambda r: r["peer"]["max_abs_diff_pi"], lambda v: f"{v:.1e}")
    derived("fit iterations (converged)",
            lambda r: (r["info"]["fit"]["iterations"], r["info"]["fit"]["converged"]),
            lambda v: f"{v[0]} ({'yes' if v[1] else 'no'})")
    derived("peak traced memory, fit + exact H (tracemalloc)",
            lambda r: r["memory"]["tracemalloc_peak_mib"], lambda v: f"{v:.1f} MiB")
    derived("peak RSS of the worker, core part (getrusage)",
            lambda r: r["memory"]["maxrss_core_mib"], lambda v: f"{v:.0f} MiB")
    derived("peak RSS after imports (baseline)",
            lambda r: r["memory"]["maxrss_start_mib"], lambda v: f"{v:.0f} MiB")
    add("")

    for r in results:
        if "elirl_error" in r["info"]:
            add(f"ELIRL not measured at {r['n']}×{r['n']}: {r['info']['elirl_error']}")
    peers = [r["peer"] for r in results if r.get("peer")]
    if not peers:
        add("imitation peer: not run (`bash benchmarks/setup_imitation_env.sh` creates "
            "benchmarks/.peer_env; or pass --peer-python).")
    else:
        for r in results:
            p = r.get("peer")
            if p and not p.get("ok"):
                add(f"imitation peer failed at {r['n']}×{r['n']}: {p['error']}")
            elif p and p.get("step_error"):
                add(f"imitation MCEIRL iteration not timed at {r['n']}×{r['n']}: "
                    f"{p['step_error']}")
        ok = [p for p in peers if p.get("ok")]
        if ok:
            v = ok[0]["versions"]
            worst = max(p["max_abs_diff_D_t"] for p in ok)
            add(f"imitation peer: imitation {v.get('imitation')}, torch {v.get('torch')}, "
                f"numpy {v.get('numpy')} (own env, dense (S, A, S) transitions, 1 thread). "
                f"Its D has H + 1 rows (row H is the state after the last action) and its "
                f"Dcum sums all of them (total {ok[0]['imitation_Dcum_total']:.6g} vs ours "
                f"{ok[0]['ours_D_total']:.6g}); we compare D[:H] with our visitation (H, S). "
                f"Largest difference over all sizes: {worst:.1e} "
                f"({'agrees to 1e-8' if worst < 1e-8 else 'DOES NOT agree to 1e-8'}).")
    return "\n".join(lines) + "\n"


def _code_version():
    """Commit of this checkout, and whether elirl_ros/ has uncommitted changes."""
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=30)
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--",
                                "elirl_ros"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return "unknown (git not available)"
    if head.returncode != 0:
        return "unknown (not a git checkout)"
    state = "with uncommitted changes in elirl_ros/" if dirty.stdout.strip() else "clean"
    return f"git {head.stdout.strip()} ({state})"


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.strip().split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64],
                   help="grid side lengths n (n×n states); default 16 32 64")
    p.add_argument("--repeats", type=int, default=5, help="runs per measurement (median)")
    p.add_argument("--domain", choices=["objectworld", "grid"], default="objectworld",
                   help="objectworld: spec 6.1 generator (d = 7(n-1)+1, 218 at 32×32); "
                        "grid: slip grid with --n-features random disc features")
    p.add_argument("--n-features", type=int, default=218,
                   help="d for --domain grid, bias included")
    p.add_argument("--n-demos", type=int, default=32)
    p.add_argument("--demo-len", type=int, default=16, help="also the finite horizon H")
    p.add_argument("--discount", type=float, default=0.9)
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--mu", type=float, default=1.0)
    p.add_argument("--lam", type=float, default=1e-2)
    p.add_argument("--prior-tasks", type=int, default=8,
                   help="tasks observed by ELIRL before the timed one")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--peer", choices=["auto", "on", "off"], default="auto",
                   help="imitation peer: auto = run if benchmarks/.peer_env exists")
    p.add_argument("--peer-python", type=Path, default=None,
                   help=f"interpreter with imitation installed (default {DEFAULT_PEER_PYTHON})")
    p.add_argument("--peer-timeout", type=float, default=1800.0)
    p.add_argument("--quick", action="store_true",
                   help="toy size for smoke tests: one 6×6 grid, d=12, 4 demos of 5 steps, "
                        "1 repeat")
    p.add_argument("--output", type=Path, default=None,
                   help="also write the markdown table here (refuses to overwrite "
                        "unless --overwrite)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--json", type=Path, default=None, help="write raw results as JSON")
    p.add_argument("--code-version", default=None,
                   help="what code was measured, for the table header (default: "
                        "git describe of this checkout, if it is one)")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats, args.n_features = [6], 1, 12
        if "--domain" not in argv:
            args.domain = "grid"
        args.n_demos, args.demo_len, args.prior_tasks, args.k = 4, 5, 3, 2
    for name in ("repeats", "n_features", "n_demos", "demo_len", "k"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1; got {getattr(args, name)}")
    if any(n < 2 for n in args.sizes):
        p.error(f"--sizes must all be >= 2; got {args.sizes}")
    if args.domain == "objectworld" and any(n < 4 for n in args.sizes):
        p.error(f"--domain objectworld needs --sizes >= 4; got {args.sizes}")
    if args.n_features < 2:
        p.error(f"--n-features must be >= 2 (one disc + bias); got {args.n_features}")
    if not 0.0 < args.discount < 1.0:
        p.error(f"--discount must be in (0, 1); got {args.discount}")
    if args.peer == "off":
        args.peer_python = None
    else:
        cand = args.peer_python or DEFAULT_PEER_PYTHON
        if Path(cand).exists():
            args.peer_python = Path(cand)
        elif args.peer == "on":
            p.error(f"--peer on but no peer interpreter at {cand}; "
                    "run bash benchmarks/setup_imitation_env.sh")
        else:
            args.peer_python = None
    return args


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.worker is not None:
        print(json.dumps(run_size(args.worker, args)))
        return 0
    if args.output is not None and args.output.exists() and not args.overwrite:
        raise SystemExit(f"refusing to overwrite {args.output}; pass --overwrite")
    command = "python3 benchmarks/bench_core.py " + " ".join(shlex.quote(a) for a in argv)
    results = []
    for n in args.sizes:
        cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--worker", str(n)]
        print(f"[bench_core] {n}×{n} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr)
            raise SystemExit(f"worker for {n}×{n} failed with exit code {proc.returncode}")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(f"[bench_core] {n}×{n} done in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr, flush=True)
    text = render(results, args, command.strip())
    print(text, end="")
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps({"argv": argv, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    hold_blas_threads(threads=1)   # timings with one BLAS thread (say so in the table)
    sys.exit(main())
