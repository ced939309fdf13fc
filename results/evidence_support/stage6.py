"""Stage 6 (after version 4 was fixed): the evidence support's size and prior weights, seeds 105-108."""
import sys, json, time, concurrent.futures
import numpy as np
from stage1 import weighted_refit, L2, _child_seed
from stage2 import top
from stage3 import zstats
from elirl_ros.experiments.confirmatory import POLICIES, Regime, base_learners, variant_tasks
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import evaluate_tasks

#: name -> (support size, prior weight on the support, prior weight outside)
OPTIONS = {"z12-3": (12, L2, 3.0), "z12-1": (12, L2, 1.0), "z12-10": (12, L2, 10.0),
           "z16-3": (16, L2, 3.0), "z10-3": (10, L2, 3.0), "z12-3-in0.1": (12, 0.1, 3.0),
           "z16-10-in0.1": (16, 0.1, 10.0)}

def run(job):
    name, size, nd, nt, seed, extra = job
    regime = Regime(name, size, nd, nt, **extra)
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    d = tasks[0].mdp.n_features
    # the product's statistic: ELIRL's per-demonstration Hessian, H + l2 I (stage 5)
    Z, _ = zstats(fits, 1)
    thetas = {"own": np.stack([f.alpha for f in fits])}
    for o, (r, w_in, w_out) in OPTIONS.items():
        w = np.full(d, w_out); w[top(Z, r)] = w_in
        thetas[o] = np.stack([weighted_refit(refit, t.mdp, t.demos, w) for t in tasks])
    ev = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {o: {p: np.asarray(v).tolist() for p, v in evaluate_tasks(ev, th, POLICIES).items()} for o, th in thetas.items()}
    return dict(job=job, evd=evd, seconds=time.perf_counter() - t0)

if __name__ == "__main__":
    out = sys.argv[1]
    jobs = [tuple(j) for j in json.loads(sys.argv[2])]
    workers = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    rows = []
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
        for r in pool.map(run, jobs):
            rows.append(r)
            e = r["evd"]; own = np.mean(e["own"]["soft"])
            print(r["job"][:5], f"{r['seconds']:.0f}s", " ".join(f"{o}={np.mean(v['soft'])/own:.2f}" for o, v in e.items()), flush=True)
            json.dump(rows, open(out, "w"))
