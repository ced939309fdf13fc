"""Scale check of the direct mode quoted in report.md (run: PYTHONPATH=. python results/variants/scale_check.py)."""
import numpy as np, warnings, json
warnings.simplefilter("ignore")
from elirl_ros.experiments import variants_study as vs
from elirl_ros.eval import normalised_reward_distance
s = json.load(open('results/variants/summary.json'))
for name in ("8x8-d2", "8x8-d4"):
    r = next(x for x in s['results'] if x['regime']['name'] == name)
    reg = vs.StudyRegime(**r['regime'])
    ev = vs._task_set(reg, 0, transfer=False)
    T = len(ev['fits'])
    order = np.random.default_rng(vs._child_seed(0, 17)).permutation(T)
    out = {}
    for m in ("paper", "direct"):
        th = vs._run(m, r['chosen'][m], ev, order, vs._child_seed(0, 2, 0))["theta_reopt"][0]
        sc = np.array([np.std(t.mdp.features @ x) for t, x in zip(ev['tasks'], th)])
        dist = np.array([normalised_reward_distance(t.mdp, t.theta_true, x) for t, x in zip(ev['tasks'], th)])
        out[m] = (np.median(sc), np.mean(dist))
    true_sc = np.median([np.std(t.mdp.features @ t.theta_true) for t in ev['tasks']])
    a_sc = np.median([np.std(t.mdp.features @ f.alpha) for t, f in zip(ev['tasks'], ev['fits'])])
    print(name, "true reward std %.3g, alpha %.3g" % (true_sc, a_sc), {m: ("std %.3g" % v[0], "dist %.3g" % v[1]) for m, v in out.items()})
