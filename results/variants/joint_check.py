"""
Feasibility check (issue 14): the paper's multi-task objective on the ACTUAL likelihoods.

ELIRL (and every mode of the study) learns ``L`` from each task's second-order
expansion around ``alpha_t``.  This check starts from the paper mode's online
solution ``(L, s_1..s_T)`` and minimises spec 1's objective with the tasks'
actual likelihoods in place of their expansions::

    J(L, S) = (1/T) sum_t [ f_t(L s_t) + mu ||s_t||_1 ] + lam ||L||_F^2,
    f_t = (2 / n_t) NLL_t       (ELIRL's scale: a quadratic NLL gives spec 1)

by alternation: ``L`` by L-BFGS with the codes fixed (gradient
``(1/T) sum_t grad f_t(L s_t) s_t^T + 2 lam L``), then every code by direct
encoding with ``L`` fixed.  Prints the tuning set's grid (mean soft / greedy
EVD, ratio to MaxEnt) and, for the setting chosen there, the evaluation sets'.

It also prints how much of the true latent basis (the delta = 3 outer-colour
features of spec 6.1, as in ``basis_check.py``) lies inside span(L).

Usage: ``python results/variants/joint_check.py SIZE N_DEMOS N_TASKS [ROUNDS [K,..
[MU,.. [LAM,..]]]]`` (defaults: 3 rounds, k = 10, mu in 0.1 1, lam in 0.01 0.1).
"""
import itertools
import sys
import time
import warnings

import numpy as np
from scipy.optimize import minimize

from elirl_ros.core.base import ConvergenceWarning
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.maxent import NLLObjective
from elirl_ros.core.variants import direct_encode
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

from checks import captured, evd, print_summary, true_basis

warnings.simplefilter("ignore", ConvergenceWarning)
size, n_demos, n_tasks = (int(a) for a in sys.argv[1:4])
rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 3


def _floats(i, default):
    return tuple(float(x) for x in sys.argv[i].split(",")) if len(sys.argv) > i else default


KS = tuple(int(k) for k in _floats(5, (10,)))
MUS = _floats(6, (0.1, 1.0))
LAMS = _floats(7, (0.01, 0.1))
regime = v.StudyRegime("joint", size, n_demos, n_tasks)
PAPER = dict(k=10, mu=1.0, lam=0.1)          # the study's choice at 16x16-d2-T24


def task_set(seed):
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    objs = [NLLObjective(t.mdp, t.demos) for t in tasks]
    evals = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    return tasks, fits, objs, evals


def paper_solution(fits, k, mu, lam, seed=0):
    model = ELIRL(k, mu, lam, seed=seed)
    for i, f in enumerate(fits):
        model.observe(i, f.alpha, f.hessians[v.HESSIAN])
    model.reencode_all()
    return model.L.copy(), np.stack([model.code(i) for i in range(len(fits))])


def joint(objs, L, S, mu, lam, rounds, l_iters=30, log=None):
    d, k = L.shape
    T = len(objs)
    for r in range(rounds):
        def fun(x):
            Lm = x.reshape(d, k)
            val = lam * float(np.sum(Lm * Lm))
            grad = 2.0 * lam * Lm
            for obj, s in zip(objs, S):
                fv, g = obj(Lm @ s)
                val += fv / T
                grad = grad + np.outer(g, s) / T
            return val, grad.ravel()
        res = minimize(fun, L.ravel(), jac=True, method="L-BFGS-B",
                       options=dict(maxiter=l_iters))
        L = res.x.reshape(d, k)
        S = np.stack([direct_encode(obj, L, mu, s0=s, max_iter=30).s for obj, s in zip(objs, S)])
        J = res.fun + mu * float(np.sum(np.abs(S))) / T
        if log:
            log(f"  round {r + 1}: J(L) {res.fun:.4f} (+ l1 {J - res.fun:.4f}), "
                f"{res.nit} L-BFGS its, zero codes {int(np.sum(~S.any(1)))}")
    return L, S


def say(msg):
    print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)


t0 = time.perf_counter()
tune = task_set(1000)
say("tuning set fitted")
base = evd(tune[3], [f.alpha for f in tune[1]])
L0, S0 = paper_solution(tune[1], **PAPER)
pap = evd(tune[3], list((L0 @ S0.T).T))
say(f"tuning: maxent soft {base['soft'].mean():.3g} greedy {base['greedy'].mean():.3g}; "
    f"paper {pap['soft'].mean() / base['soft'].mean():.2f}x / "
    f"{pap['greedy'].mean() / base['greedy'].mean():.2f}x")
L_true = true_basis(regime, L0.shape[0])
say(f"paper L (k={PAPER['k']}): true basis in span {captured(L0, L_true):.2f}")
scores = {}
starts = {}
for k in KS:
    starts[k] = paper_solution(tune[1], k, PAPER["mu"], PAPER["lam"])
    for mu, lam in itertools.product(MUS, LAMS):
        L, S = joint(tune[2], *starts[k], mu, lam, rounds, log=say)
        r = evd(tune[3], list((L @ S.T).T))
        scores[(k, mu, lam)] = r["soft"].mean()
        say(f"tuning k={k} mu={mu} lam={lam}: soft {r['soft'].mean() / base['soft'].mean():.2f}x "
            f"greedy {r['greedy'].mean() / base['greedy'].mean():.2f}x, "
            f"true basis in span {captured(L, L_true):.2f}")
k, mu, lam = min(scores, key=scores.get)
say(f"chosen k={k} mu={mu} lam={lam}")
out = {m: {"soft": [], "greedy": []} for m in ("maxent", "paper", "joint")}
for seed in (0, 1):
    tasks, fits, objs, evals = task_set(seed)
    L0, S0 = paper_solution(fits, **PAPER)
    L, S = joint(objs, *paper_solution(fits, k, PAPER["mu"], PAPER["lam"]), mu, lam, rounds,
                 log=say)
    say(f"seed {seed}: true basis in span: paper {captured(L0, L_true):.2f}, "
        f"joint {captured(L, L_true):.2f}")
    for m, th in (("maxent", [f.alpha for f in fits]), ("paper", list((L0 @ S0.T).T)),
                  ("joint", list((L @ S.T).T))):
        r = evd(evals, th)
        for p in r:
            out[m][p].extend(r[p].tolist())
    say(f"evaluation seed {seed} done")
print_summary(out)
