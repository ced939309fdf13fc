"""Product path check: Setting('evidence-r12').model, one ordering, dev seeds."""
import sys, json, time, concurrent.futures
import numpy as np
from stage1 import _child_seed
from elirl_ros.core.lifelong import TaskData
from elirl_ros.experiments.confirmatory import POLICIES, Regime, base_learners, variant_tasks, EVIDENCE_SUPPORT, SOFT_SUPPORT, _final_theta
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import evaluate_tasks

def run(job):
    name, size, nd, nt, seed, extra = job
    regime = Regime(name, size, nd, nt, **extra)
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    data = [TaskData(task=t.mdp, demos=t.demos, base_learner=refit) for t in tasks]
    T = len(tasks)
    thetas = {"own": np.stack([f.alpha for f in fits])}
    for st in (SOFT_SUPPORT, EVIDENCE_SUPPORT):
        model = st.model(_child_seed(seed, 2, 0))
        for t in np.random.default_rng(_child_seed(seed, 17, 0)).permutation(T):
            model.observe(tasks[t].task_id, fits[t], data[t])
        thetas[st.name] = np.stack([_final_theta(model, st, tasks[u].task_id, fits[u], data[u]) for u in range(T)])
    ev = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {o: {p: np.asarray(v).tolist() for p, v in evaluate_tasks(ev, th, POLICIES).items()} for o, th in thetas.items()}
    return dict(job=job, evd=evd, seconds=time.perf_counter() - t0)

if __name__ == "__main__":
    out = sys.argv[1]
    jobs = [tuple(j) for j in json.loads(sys.argv[2])]
    rows = []
    with concurrent.futures.ProcessPoolExecutor(2) as pool:
        for r in pool.map(run, jobs):
            rows.append(r)
            e = r["evd"]; own = np.mean(e["own"]["soft"])
            print(r["job"][:5], f"{r['seconds']:.0f}s", " ".join(f"{o}={np.mean(v['soft'])/own:.2f}/{np.mean(v['greedy'])/np.mean(e['own']['greedy']):.2f}" for o, v in e.items()), flush=True)
            json.dump(rows, open(out, "w"))
