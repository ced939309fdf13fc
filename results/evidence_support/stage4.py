import sys, json, time, concurrent.futures
import numpy as np
from stage1 import weighted_refit, weights_soft, BASIS, L2, _child_seed
from stage2 import top, basis_L
from stage3 import zstats
from elirl_ros.core.variants import shared_support
from elirl_ros.experiments.confirmatory import POLICIES, Regime, base_learners, variant_tasks
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import evaluate_tasks

def run(job):
    name, size, nd, nt, seed, extra = job
    regime = Regime(name, size, nd, nt, **extra)
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    T = len(tasks); d = tasks[0].mdp.n_features
    L = basis_L(tasks, fits, refit, seed, False)
    Z, _ = zstats(fits, nd)
    A = np.stack([f.alpha for f in fits])
    opts = {"soft16-3": weights_soft(d, shared_support(L, 16), 3.0),
            "z8-3": weights_soft(d, top(Z, 8), 3.0),
            "z12-3": weights_soft(d, top(Z, 12), 3.0),
            "z8-1": weights_soft(d, top(Z, 8), 1.0)}
    thetas = {"own": A}
    for o, w in opts.items():
        thetas[o] = np.stack([weighted_refit(refit, t.mdp, t.demos, w) for t in tasks])
    ev = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {o: {p: np.asarray(v).tolist() for p, v in evaluate_tasks(ev, th, POLICIES).items()} for o, th in thetas.items()}
    used = sorted(set().union(*[set(np.flatnonzero(t.theta_true).tolist()) for t in tasks]))
    info = dict(used=used, z8=top(Z, 8).tolist())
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
