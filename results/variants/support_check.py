"""
Check (issue 14): MaxEnt IRL refitted on the features the row-sparse basis selected.

The row-sparse basis (``rowsparse``, ``ELIRL(rho=...)``) makes the tasks agree on
which features matter: the rows of ``L`` it keeps.  Its rewards are still
``theta_t = L s_t``, a Taylor-step code in a k-dimensional span.  This check keeps
the shared *selection* and drops the shared *span*: each task's reward is
single-task MaxEnt IRL (the study's L2 prior and settings) on the features of the
non-zero rows of the final ``L`` only ("multi-task feature selection, then
per-task refit": the relaxed lasso's second stage, Meinshausen, Comput. Stat.
Data Anal. 2007, applied to the group lasso over tasks of Obozinski, Taskar &
Jordan, Stat. Comput. 2010).  Fewer free parameters per task than MaxEnt on all
d features, more freedom than the span of ``L``.

Tuning as the study does: (k, rho) of the online row-sparse ELIRL on the tuning
tasks (seed 1000, one ordering), scored by the refit's own soft EVD, with the
paper mode's (mu, lam) from the study's run of the regime; then the chosen point
on evaluation seeds 0 and 1, 2 orderings each.  Prints mean ± SE soft / greedy
EVD (ratio to MaxEnt) of MaxEnt, the row-sparse ELIRL's rewards (``L s``,
re-encoded against the final ``L``) and the refit, the number of selected rows,
and the paired refit − MaxEnt difference.

Usage: ``python results/variants/support_check.py SIZE N_DEMOS N_TASKS MU LAM [OUT.json]``
(the target regime: ``16 2 24 1.0 0.1``).
"""
import json
import sys
import time

import numpy as np

from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.mdp import TabularMDP
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

from checks import evd, print_summary

size, n_demos, n_tasks = (int(a) for a in sys.argv[1:4])
mu, lam = float(sys.argv[4]), float(sys.argv[5])
regime = v.StudyRegime("support", size, n_demos, n_tasks)
KS, RHOS = (5, 10), (1.0, 3.0, 10.0, 30.0)


def task_set(seed):
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    return tasks, fits, [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]


def online(fits, order, k, rho, seed):
    """Return the final L and every task's reward L s (re-encoded), as the study's rowsparse."""
    model = ELIRL(k, mu, lam, seed=seed, rho=rho)
    H = [f.hessians[v.HESSIAN] for f in fits]
    for t in order:
        model.observe(f"task-{t}", fits[t].alpha, H[t])
    L = np.array(model.L)
    return L, [L @ np.asarray(model.encode(f.alpha, h)) for f, h in zip(fits, H)]


def refit(tasks, L):
    """Return per-task MaxEnt rewards on the features of L's non-zero rows, and the rows."""
    rows = np.flatnonzero(np.linalg.norm(L, axis=1) > 0)
    learner = MaxEntIRL(l2=v.L2, **v.MAXENT)
    thetas = []
    for task in tasks:
        theta = np.zeros(task.mdp.features.shape[1])
        if rows.size:
            reduced = TabularMDP(task.mdp._P, task.mdp.features[:, rows],
                                 discount=task.mdp.discount)
            theta[rows] = learner.fit(reduced, task.demos).alpha
        thetas.append(theta)
    return thetas, rows.size


t0 = time.perf_counter()
tasks, fits, evals = task_set(1000)
order = np.random.default_rng(v._child_seed(1000, 17)).permutation(len(fits))
scores = {}
for k in KS:
    for rho in RHOS:
        L, _ = online(fits, order, k, rho, v._child_seed(1000, 2))
        thetas, n_rows = refit(tasks, L)
        scores[(k, rho)] = evd(evals, thetas)["soft"].mean()
        print(f"[{time.perf_counter() - t0:5.0f} s] tuning k={k} rho={rho}: refit soft "
              f"{scores[(k, rho)]:.3g}, rows {n_rows}", flush=True)
k, rho = min(scores, key=scores.get)
print(f"chosen k={k} rho={rho} (MaxEnt tuning soft "
      f"{evd(evals, [f.alpha for f in fits])['soft'].mean():.3g})", flush=True)
out = {m: {"soft": [], "greedy": []} for m in ("maxent", "rowsparse", "refit")}
rows_used = []
for seed in (0, 1):
    tasks, fits, evals = task_set(seed)
    rng = np.random.default_rng(v._child_seed(seed, 17))
    orders = [rng.permutation(len(fits)) for _ in range(2)]
    per = {m: {"soft": [], "greedy": []} for m in ("rowsparse", "refit")}
    for i, o in enumerate(orders):
        L, thetas = online(fits, o, k, rho, v._child_seed(seed, 2, i))
        refits, n_rows = refit(tasks, L)
        rows_used.append(n_rows)
        for m, th in (("rowsparse", thetas), ("refit", refits)):
            for p, x in evd(evals, th).items():
                per[m][p].append(x)
    for m in per:                               # each task averaged over the orderings
        for p in ("soft", "greedy"):
            out[m][p].extend(np.mean(per[m][p], axis=0).tolist())
    for p, x in evd(evals, [f.alpha for f in fits]).items():
        out["maxent"][p].extend(x.tolist())
    print(f"[{time.perf_counter() - t0:5.0f} s] seed {seed} done", flush=True)
print_summary(out)
diff = np.array(out["refit"]["soft"]) - np.array(out["maxent"]["soft"])
print(f"rows selected {rows_used}; paired refit - MaxEnt soft {diff.mean():.3g} ± "
      f"{diff.std(ddof=1) / np.sqrt(diff.size):.2g} ({diff.size} tasks)")
if len(sys.argv) > 6:
    with open(sys.argv[6], "w") as fh:
        json.dump(dict(chosen=dict(k=k, rho=rho, mu=mu, lam=lam), out=out, rows=rows_used,
                       tune={f"{a},{b}": s for (a, b), s in scores.items()}), fh)
