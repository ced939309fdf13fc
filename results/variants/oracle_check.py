"""
Ceiling check (issue 14): ELIRL's encoders with the TRUE latent basis of spec 6.1.

The true rewards are linear in the delta = 3 features of the 5 outer colours
(spec 6.1), so ``L*`` (d, 5) selects those columns. On the study's evaluation
tasks (seeds 0 and 1, the study's MaxEnt fits and covariance Hessians) this
prints the mean ± SE soft / greedy EVD, and the ratio to single-task MaxEnt, of

* ``paper_code_mu0`` / ``paper_code_mu1``: the paper's encoder (lasso on the
  Taylor expansion around alpha) against ``L*`` with mu = 0 / 1;
* ``span_map``: MaxEnt IRL fitted in the span of ``L*`` (features ``F L*``,
  the study's L2 prior), i.e. direct encoding against ``L*`` with mu = 0.

Usage: ``python results/variants/oracle_check.py SIZE N_DEMOS N_TASKS [OUT.json]``
(the report: ``16 2 24``).
"""
import json
import sys
import time

import numpy as np

from elirl_ros.core import lasso
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.mdp import TabularMDP
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import evaluate_tasks, fit_tasks, hessians_for

from checks import true_basis

size, n_demos, n_tasks = (int(a) for a in sys.argv[1:4])
regime = v.StudyRegime("oracle", size, n_demos, n_tasks)
keys = ("maxent", "paper_code_mu0", "paper_code_mu1", "span_map")
out = {k: {"soft": [], "greedy": []} for k in keys}
t0 = time.perf_counter()
for seed in (0, 1):
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    d = fits[0].alpha.size
    L_true = true_basis(regime, d)
    evaluators = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    thetas = {k: [] for k in keys}
    learner = MaxEntIRL(hessian="exact", l2=v.L2, tol=1e-5, max_iter=500)
    for task, fit in zip(tasks, fits):
        H = fit.hessians["covariance"]
        thetas["maxent"].append(fit.alpha)
        for mu in (0.0, 1.0):
            s = lasso.encode(fit.alpha, H, L_true, mu)
            thetas[f"paper_code_mu{mu:g}"].append(L_true @ s)
        reduced = TabularMDP(task.mdp._P, task.mdp.features @ L_true,
                             discount=task.mdp.discount)
        thetas["span_map"].append(L_true @ learner.fit(reduced, task.demos).alpha)
    for k in keys:
        vals = evaluate_tasks(evaluators, np.stack(thetas[k])[None], ("soft", "greedy"))
        for p in ("soft", "greedy"):
            out[k][p].extend(vals[p][0].tolist())
    print(f"seed {seed} done {time.perf_counter() - t0:.0f} s", flush=True)
res = {k: {p: (float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))))
           for p, x in per.items()} for k, per in out.items()}
for k, per in res.items():
    print(k, {p: f"{m:.3g} ± {se:.2g} ({m / res['maxent'][p][0]:.2f}x)"
              for p, (m, se) in per.items()})
if len(sys.argv) > 4:
    with open(sys.argv[4], "w") as fh:
        json.dump(dict(res=res, per_task=out), fh)
