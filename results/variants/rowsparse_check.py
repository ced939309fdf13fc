"""
Feasibility check (issue 14): a row-sparse basis (shared feature selection) in ELIRL's L step.

ELIRL's basis update minimises spec 1's quadratic objective with a Frobenius
penalty, which is rotation invariant: nothing makes the tasks agree on WHICH
features matter.  Multi-task feature selection (Obozinski, Taskar & Jordan,
"Joint covariate selection and joint subspace selection for multiple
classification problems", Stat. Comput. 2010; Argyriou, Evgeniou & Pontil,
"Convex multi-task feature learning", Mach. Learn. 2008) adds a group lasso
over the rows of ``L``::

    min_L (1/T) sum_t ||alpha_t - L s_t||_{H_t}^2 + lam ||L||_F^2 + rho sum_i ||L_i,:||_2

(``rho = 0`` is ELIRL's L step).  This check starts from the paper mode's
online solution and alternates the L step (FISTA, with the row group-lasso's
proximal map) and the paper's encoder for every task, ``ROUNDS`` times, on
ELIRL's own ``(alpha_t, H_t)`` (no likelihood evaluations).  Grid on the
tuning set, the chosen setting on the evaluation sets, as the study does.

Usage: ``python results/variants/rowsparse_check.py SIZE N_DEMOS N_TASKS [ROUNDS]``.
"""
import itertools
import sys
import time

import numpy as np

from elirl_ros.core import lasso
from elirl_ros.core.maxent import NLLObjective
from elirl_ros.core.variants import direct_encode
from elirl_ros.core.elirl import ELIRL
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

from checks import captured, evd, print_summary, true_basis

size, n_demos, n_tasks = (int(a) for a in sys.argv[1:4])
rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 10
regime = v.StudyRegime("rowsparse", size, n_demos, n_tasks)
KS, MUS, LAMS = (5, 10), (0.1, 1.0), (0.01, 0.1)
RHOS = tuple(float(x) for x in sys.argv[5].split(",")) if len(sys.argv) > 5 else (
    0.0, 0.1, 0.3, 1.0, 3.0, 10.0)
MU_DIRECT = (0.1, 1.0, 10.0)


def task_set(seed):
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    alphas = [f.alpha for f in fits]
    Hs = [0.5 * (f.hessians[v.HESSIAN] + f.hessians[v.HESSIAN].T) for f in fits]
    return (alphas, Hs, [TaskEvaluator(t.mdp, t.theta_true) for t in tasks],
            [NLLObjective(t.mdp, t.demos) for t in tasks])


def direct_codes(objs, L, S, mu):
    """Codes on the actual likelihoods against the final (row-sparse) L."""
    keep = np.linalg.norm(L, axis=0) > 0
    out = np.zeros_like(S)
    if keep.any():
        out[:, keep] = np.stack([direct_encode(o, L[:, keep], mu, s0=s[keep], max_iter=30).s
                                 for o, s in zip(objs, S)])
    return out


def paper_solution(alphas, Hs, k, mu, lam, seed=0):
    model = ELIRL(k, mu, lam, seed=seed)
    for i, (a, H) in enumerate(zip(alphas, Hs)):
        model.observe(i, a, H)
    model.reencode_all()
    return model.L.copy(), np.stack([model.code(i) for i in range(len(alphas))])


def l_step(alphas, Hs, S, L, lam, rho, iters=300):
    """FISTA on (1/T) sum ||alpha - L s||_H^2 + lam ||L||^2 + rho sum_i ||L_i||."""
    T = len(alphas)
    # gradient of the smooth part: (2/T) sum_t H_t (L s_t - alpha_t) s_t^T + 2 lam L
    HA = [H @ a for H, a in zip(Hs, alphas)]

    def grad(Lm):
        g = 2.0 * lam * Lm
        for H, ha, s in zip(Hs, HA, S):
            g += (2.0 / T) * np.outer(H @ (Lm @ s) - ha, s)
        return g

    lip = 2.0 * (sum(np.linalg.eigvalsh(H)[-1] * float(s @ s) for H, s in zip(Hs, S)) / T
                 + lam)
    step = 1.0 / max(lip, 1e-12)
    X, Y, t = L.copy(), L.copy(), 1.0
    for _ in range(iters):
        Z = Y - step * grad(Y)
        norms = np.linalg.norm(Z, axis=1, keepdims=True)
        X_new = Z * np.maximum(0.0, 1.0 - step * rho / np.maximum(norms, 1e-300))
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        Y = X_new + ((t - 1.0) / t_new) * (X_new - X)
        X, t = X_new, t_new
    return X


def alternate(alphas, Hs, L, S, mu, lam, rho, rounds):
    for _ in range(rounds):
        L = l_step(alphas, Hs, S, L, lam, rho)
        if not np.any(L):
            break
        S = np.stack([lasso.encode(a, H, L, mu, check_psd=False, on_violation="ignore")
                      for a, H in zip(alphas, Hs)])
    return L, S


def say(msg):
    print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)


t0 = time.perf_counter()
alphas, Hs, evals, objs = task_set(1000)
d = alphas[0].size
L_true = true_basis(regime, d)
base = evd(evals, alphas)
scores = {}
for k, mu, lam in itertools.product(KS, MUS, LAMS):
    L0, S0 = paper_solution(alphas, Hs, k, mu, lam)
    for rho in RHOS:
        L, S = alternate(alphas, Hs, L0, S0, mu, lam, rho, rounds)
        r = evd(evals, list((L @ S.T).T))
        scores[(k, mu, lam, rho)] = r["soft"].mean()
        rows = int(np.sum(np.linalg.norm(L, axis=1) > 1e-8))
        say(f"tuning k={k} mu={mu} lam={lam} rho={rho}: soft "
            f"{r['soft'].mean() / base['soft'].mean():.2f}x greedy "
            f"{r['greedy'].mean() / base['greedy'].mean():.2f}x, rows {rows}/{d}, "
            f"true basis in span {captured(L, L_true):.2f}")
best = min(scores, key=scores.get)
best0 = min((p for p in scores if p[3] == 0.0), key=scores.get)
say(f"chosen {best}; best with rho = 0: {best0}")
L0, S0 = paper_solution(alphas, Hs, *best[:3])
L, S = alternate(alphas, Hs, L0, S0, *best[1:], rounds)
dscores = {}
for mu_d in MU_DIRECT:
    r = evd(evals, list((L @ direct_codes(objs, L, S, mu_d).T).T))
    dscores[mu_d] = r["soft"].mean()
    say(f"tuning direct codes mu={mu_d}: soft {r['soft'].mean() / base['soft'].mean():.2f}x "
        f"greedy {r['greedy'].mean() / base['greedy'].mean():.2f}x")
mu_d = min(dscores, key=dscores.get)
methods = ("maxent", "paper", "rho0", "rowsparse", "rowsparse_direct")
out = {m: {"soft": [], "greedy": []} for m in methods}
for seed in (0, 1):
    alphas, Hs, evals, objs = task_set(seed)
    k, mu, lam, rho = best
    L0, S0 = paper_solution(alphas, Hs, k, mu, lam)
    Lp, Sp = paper_solution(alphas, Hs, 10, 1.0, 0.1)          # the study's paper choice
    L, S = alternate(alphas, Hs, L0, S0, mu, lam, rho, rounds)
    k0, mu0, lam0, _ = best0
    L00, S00 = alternate(alphas, Hs, *paper_solution(alphas, Hs, k0, mu0, lam0), mu0, lam0,
                         0.0, rounds)
    for m, L_, S_ in (("paper", Lp, Sp), ("rho0", L00, S00), ("rowsparse", L, S),
                      ("rowsparse_direct", L, direct_codes(objs, L, S, mu_d))):
        r = evd(evals, list((L_ @ S_.T).T))
        for p in r:
            out[m][p].extend(r[p].tolist())
    r = evd(evals, alphas)
    for p in r:
        out["maxent"][p].extend(r[p].tolist())
    say(f"seed {seed}: true basis in span paper {captured(Lp, L_true):.2f}, rowsparse "
        f"{captured(L, L_true):.2f}")
paired = {p: np.asarray(out["rowsparse"][p]) - np.asarray(out["paper"][p])
          for p in ("soft", "greedy")}
print("paired rowsparse - paper: " + "; ".join(
    f"{p} {x.mean():.3g} ± {x.std(ddof=1) / np.sqrt(x.size):.2g}" for p, x in paired.items()))
print_summary(out)
