import sys, json, time, concurrent.futures, dataclasses
import numpy as np
from stage1 import weighted_refit, weights_soft, dedup_support, BASIS, L2
from stage1 import _child_seed
from elirl_ros.core.lifelong import TaskData
from elirl_ros.core.variants import shared_support
from elirl_ros.experiments.confirmatory import POLICIES, Regime, base_learners, variant_tasks
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import evaluate_tasks
from elirl_ros.domains import objectworld as ow

def top(v, r):
    o = np.argsort(-v, kind="stable")[:r]
    return np.sort(o[v[o] > 0])

def basis_L(tasks, fits, refit, seed, identity):
    model = BASIS.model(_child_seed(seed, 2, 0))
    for t in np.random.default_rng(_child_seed(seed, 17, 0)).permutation(len(tasks)):
        f = fits[t]
        if identity:
            f = dataclasses.replace(f, hessian=np.eye(len(f.alpha)))
        model.observe(tasks[t].task_id, f, TaskData(task=tasks[t].mdp, demos=tasks[t].demos, base_learner=refit))
    return model.L

def run(job):
    name, size, nd, nt, seed, extra = job
    regime = Regime(name, size, nd, nt, **extra)
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    T = len(tasks); d = tasks[0].mdp.n_features
    L = basis_L(tasks, fits, refit, seed, False)
    Li = basis_L(tasks, fits, refit, seed, True)
    A = np.stack([f.alpha for f in fits])
    arms = np.sqrt(np.mean(A ** 2, axis=0))
    nc = regime.n_outer + regime.n_inner
    oracle_rows = np.array([ow.feature_index(c, regime.reward_delta, nc) for c in range(regime.n_outer)])
    opts = {"soft16-3": weights_soft(d, shared_support(L, 16), 3.0),
            "oracle-3": weights_soft(d, oracle_rows, 3.0)}
    for r in (5, 8, 12, 16):
        opts[f"arms{r}-3"] = weights_soft(d, top(arms, r), 3.0)
    for r in (8, 16):
        opts[f"idL{r}-3"] = weights_soft(d, shared_support(Li, r), 3.0)
    thetas = {"own": A}
    for o, w in opts.items():
        thetas[o] = np.stack([weighted_refit(refit, t.mdp, t.demos, w) for t in tasks])
    ev = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {o: {p: np.asarray(v).tolist() for p, v in evaluate_tasks(ev, th, POLICIES).items()} for o, th in thetas.items()}
    used = sorted(set().union(*[set(np.flatnonzero(t.theta_true).tolist()) for t in tasks]))
    info = dict(used=used, arms8=top(arms, 8).tolist(), idL8=shared_support(Li, 8).tolist())
    return dict(job=job, evd=evd, info=info, seconds=time.perf_counter() - t0)

if __name__ == "__main__":
    out = sys.argv[1]
    jobs = [tuple(j) for j in json.loads(sys.argv[2])]
    rows = []
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        for r in pool.map(run, jobs):
            rows.append(r)
            e = r["evd"]; own = np.mean(e["own"]["soft"])
            print(r["job"][:5], f"{r['seconds']:.0f}s", " ".join(f"{o}={np.mean(v['soft'])/own:.2f}" for o, v in e.items()), r["info"], flush=True)
            json.dump(rows, open(out, "w"))
