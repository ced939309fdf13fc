"""
Check (issue 14): a budget of shared features, then MaxEnt IRL inside it.

``support_check.py`` refitted MaxEnt IRL on every non-zero row of the row-sparse
basis (32-42 of 106 features: 0.89x MaxEnt's soft EVD); the oracle of
``oracle_check.py`` (MaxEnt inside the span of the 5 true features) reached 0.50x.
This check keeps only the ``r`` features the tasks share most, ranked by a
multi-task group lasso, and refits each task's MaxEnt IRL on them; ``r`` is chosen
on the tuning tasks. Two rankings:

- ``basis``: the row norms of the online row-sparse ELIRL basis ``L`` (k, rho);
- ``joint``: the row norms of ``Theta`` (d x T) minimising
  ``sum_t 1/2 (alpha_t - theta_t)' H_t (alpha_t - theta_t) + rho sum_i ||Theta_i||_2``
  on ELIRL's own per-task quadratic models (no low rank: the multi-task group lasso of
  Obozinski, Taskar & Jordan, Stat. Comput. 2010, on the second-order expansion
  ELIRL stores), solved by FISTA.

Prints, for each ranking, the tuning EVD over r, then mean +- SE soft / greedy EVD on
evaluation seeds 0 and 1 (ratio to MaxEnt), the share of the true features (spec
6.1: the delta = 3 feature of each outer colour) among the selected ones, and the
paired difference to MaxEnt.

Usage: ``python results/variants/select_check.py SIZE N_DEMOS N_TASKS [OUT.json]``
(the target regime: ``16 2 24``).
"""
import json
import sys
import time

import numpy as np

from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.mdp import TabularMDP
from elirl_ros.domains.objectworld import feature_index
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

from checks import evd, print_summary

size, n_demos, n_tasks = (int(a) for a in sys.argv[1:4])
regime = v.StudyRegime("select", size, n_demos, n_tasks)
K, MU, LAM, RHO_BASIS = 5, 1.0, 0.1, 3.0       # support_check's choice in the target regime
RHOS_JOINT = (0.3, 1.0, 3.0)
BUDGETS = (3, 5, 8, 12, 16, 24)


def task_set(seed):
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    return tasks, fits, [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]


def basis_scores(fits, order, seed):
    """Row norms of the online row-sparse ELIRL basis, shape (d,)."""
    model = ELIRL(K, MU, LAM, seed=seed, rho=RHO_BASIS)
    for t in order:
        model.observe(f"task-{t}", fits[t].alpha, fits[t].hessians[v.HESSIAN])
    return np.linalg.norm(np.asarray(model.L), axis=1)


def joint_scores(fits, rho, n_iter=2000):
    """Row norms of the multi-task group lasso on the tasks' quadratic models, shape (d,)."""
    A = np.stack([f.alpha for f in fits], axis=1)                     # (d, T)
    H = np.stack([f.hessians[v.HESSIAN] for f in fits])              # (T, d, d)
    step = 1.0 / max(np.linalg.eigvalsh(h)[-1] for h in H)
    Theta = A.copy()
    Y, t_k = Theta.copy(), 1.0
    for _ in range(n_iter):
        G = np.einsum("tij,jt->it", H, Y - A)                          # grad of the quadratic
        Z = Y - step * G
        norms = np.linalg.norm(Z, axis=1, keepdims=True)
        new = Z * np.maximum(0.0, 1.0 - step * rho / np.maximum(norms, 1e-300))
        t_next = (1 + np.sqrt(1 + 4 * t_k * t_k)) / 2
        Y = new + (t_k - 1) / t_next * (new - Theta)
        Theta, t_k = new, t_next
    return np.linalg.norm(Theta, axis=1)


def refit(tasks, rows):
    """Per-task MaxEnt rewards on the features ``rows`` only (zero elsewhere)."""
    learner = MaxEntIRL(l2=v.L2, **v.MAXENT)
    thetas = []
    for task in tasks:
        theta = np.zeros(task.mdp.features.shape[1])
        reduced = TabularMDP(task.mdp._P, task.mdp.features[:, rows],
                             discount=task.mdp.discount)
        theta[rows] = learner.fit(reduced, task.demos).alpha
        thetas.append(theta)
    return thetas


def top(scores, r):
    return np.sort(np.argsort(-scores, kind="stable")[:r])


true_rows = {feature_index(c, 3, regime.n_outer + regime.n_inner) for c in range(regime.n_outer)}
t0 = time.perf_counter()
tasks, fits, evals = task_set(1000)
order = np.random.default_rng(v._child_seed(1000, 17)).permutation(len(fits))
print(f"MaxEnt tuning soft {evd(evals, [f.alpha for f in fits])['soft'].mean():.3g}",
      flush=True)
rankings = {"basis": basis_scores(fits, order, v._child_seed(1000, 2))}
for rho in RHOS_JOINT:
    rankings[f"joint{rho:g}"] = joint_scores(fits, rho)
tune = {}
for name, scores in rankings.items():
    for r in BUDGETS:
        rows = top(scores, r)
        tune[(name, r)] = evd(evals, refit(tasks, rows))["soft"].mean()
        print(f"[{time.perf_counter() - t0:5.0f} s] tuning {name} r={r}: soft "
              f"{tune[(name, r)]:.3g}, true rows kept {len(true_rows & set(rows))}/"
              f"{len(true_rows)}", flush=True)
chosen = {}
for fam in ("basis", "joint"):
    keys = [key for key in tune if key[0].startswith(fam)]
    chosen[fam] = min(keys, key=tune.get)
print("chosen", chosen, flush=True)
out = {m: {"soft": [], "greedy": []} for m in ("maxent", "basis", "joint")}
kept = {"basis": [], "joint": []}
for seed in (0, 1):
    tasks, fits, evals = task_set(seed)
    rng = np.random.default_rng(v._child_seed(seed, 17))
    orders = [rng.permutation(len(fits)) for _ in range(2)]
    for fam, (name, r) in chosen.items():
        per = {"soft": [], "greedy": []}
        if fam == "basis":
            score_list = [basis_scores(fits, o, v._child_seed(seed, 2, i))
                          for i, o in enumerate(orders)]
        else:                                           # order-free
            score_list = [joint_scores(fits, float(name[len("joint"):]))]
        for scores in score_list:
            rows = top(scores, r)
            kept[fam].append(len(true_rows & set(rows)))
            for p, x in evd(evals, refit(tasks, rows)).items():
                per[p].append(x)
        for p in ("soft", "greedy"):
            out[fam][p].extend(np.mean(per[p], axis=0).tolist())
    for p, x in evd(evals, [f.alpha for f in fits]).items():
        out["maxent"][p].extend(x.tolist())
    print(f"[{time.perf_counter() - t0:5.0f} s] seed {seed} done", flush=True)
print_summary(out)
for fam in ("basis", "joint"):
    diff = np.array(out[fam]["soft"]) - np.array(out["maxent"]["soft"])
    print(f"{fam}: true rows kept {kept[fam]}; paired {fam} - MaxEnt soft {diff.mean():.3g} ± "
          f"{diff.std(ddof=1) / np.sqrt(diff.size):.2g} ({diff.size} tasks)")
if len(sys.argv) > 4:
    with open(sys.argv[4], "w") as fh:
        json.dump(dict(chosen={f: list(c) for f, c in chosen.items()}, out=out, kept=kept,
                       tune={f"{a},{b}": s for (a, b), s in tune.items()}), fh)
