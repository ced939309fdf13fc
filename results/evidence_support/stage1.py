"""Scratch development study for issue 25 (dev seeds only)."""
import sys, json, time, concurrent.futures
import numpy as np
from elirl_ros.core.lifelong import TaskData
from elirl_ros.core.selection import Setting
from elirl_ros.core.variants import shared_support
from elirl_ros.experiments.confirmatory import POLICIES, Regime, base_learners, variant_tasks
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import _child_seed, evaluate_tasks
from elirl_ros.domains import objectworld as ow

BASIS = Setting("basis", 10, 0.1, 0.01, 10.0, 16)
L2 = 0.01

def weighted_refit(refit, mdp, demos, w):
    scale = np.sqrt(L2 / np.asarray(w, float))
    fit = refit.fit(mdp.scale_features(scale), list(demos))
    return np.asarray(fit.alpha) * scale

def dedup_support(L, size, cos=0.95):
    n = np.linalg.norm(L, axis=1)
    order = np.argsort(-n, kind="stable")
    chosen = []
    for j in order:
        if n[j] == 0 or len(chosen) >= size:
            break
        u = L[j] / n[j]
        if all(abs(u @ (L[i] / n[i])) < cos for i in chosen):
            chosen.append(j)
    return np.sort(np.array(chosen, int))

def weights_soft(d, rows, outside):
    w = np.full(d, float(outside)); w[rows] = L2; return w

def run(job):
    name, size, nd, nt, seed, extra = job
    regime = Regime(name, size, nd, nt, **extra)
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    T = len(tasks); d = tasks[0].mdp.n_features
    model = BASIS.model(_child_seed(seed, 2, 0))
    for t in np.random.default_rng(_child_seed(seed, 17, 0)).permutation(T):
        model.observe(tasks[t].task_id, fits[t], TaskData(task=tasks[t].mdp, demos=tasks[t].demos, base_learner=refit))
    L = model.L
    n = np.linalg.norm(L, axis=1)
    nc = regime.n_outer + regime.n_inner
    oracle_rows = np.array([ow.feature_index(c, regime.reward_delta, nc) for c in range(regime.n_outer)])
    r16 = shared_support(L, 16)
    n16 = np.sort(n)[::-1][15]
    opts = {}
    opts["soft16-3"] = weights_soft(d, r16, 3.0)
    opts["oracle-3"] = weights_soft(d, oracle_rows, 3.0)
    opts["dedup16-3"] = weights_soft(d, dedup_support(L, 16), 3.0)
    opts["dedup8-3"] = weights_soft(d, dedup_support(L, 8), 3.0)
    with np.errstate(divide="ignore"):
        opts["graded-3"] = np.clip(L2 * (n16 / n) ** 2, L2, 3.0)
        opts["graded-10"] = np.clip(L2 * (n16 / n) ** 2, L2, 10.0)
        nmax = n.max()
        opts["ard-3"] = np.clip(L2 * (nmax / n) ** 2, L2, 3.0)
    opts["soft32-3"] = weights_soft(d, shared_support(L, 32), 3.0)
    thetas = {"own": np.stack([f.alpha for f in fits])}
    for o, w in opts.items():
        thetas[o] = np.stack([weighted_refit(refit, t.mdp, t.demos, w) for t in tasks])
    ev = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {o: {p: np.asarray(v).tolist() for p, v in evaluate_tasks(ev, th, POLICIES).items()} for o, th in thetas.items()}
    info = dict(r16=r16.tolist(), dedup16=dedup_support(L, 16).tolist(), oracle=oracle_rows.tolist(),
                nnz=int((n > 0).sum()))
    return dict(job=job, evd=evd, info=info, seconds=time.perf_counter() - t0)

if __name__ == "__main__":
    out = sys.argv[1]
    specs = json.loads(sys.argv[2])
    jobs = [tuple(j) for j in specs]
    rows = []
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        for r in pool.map(run, jobs):
            rows.append(r)
            e = r["evd"]; own = np.mean(e["own"]["soft"])
            print(r["job"][:5], f"{r['seconds']:.0f}s", " ".join(f"{o}={np.mean(v['soft'])/own:.2f}" for o, v in e.items()), flush=True)
            json.dump(rows, open(out, "w"))
