import sys, numpy as np
from stage1 import *
from stage1 import _child_seed
def ranks(seed, size=16, nd=2, nt=24):
    regime = Regime("x", size, nd, nt)
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    T = len(tasks)
    model = BASIS.model(_child_seed(seed, 2, 0))
    for t in np.random.default_rng(_child_seed(seed, 17, 0)).permutation(T):
        model.observe(tasks[t].task_id, fits[t], TaskData(task=tasks[t].mdp, demos=tasks[t].demos, base_learner=refit))
    L = model.L; n = np.linalg.norm(L, axis=1)
    order = np.argsort(-n)
    used = set()
    for t in tasks: used |= set(np.flatnonzero(t.theta_true))
    print(seed, [(int(j), round(float(n[j]/n.max()),2), '*' if j in used else '') for j in order[:20]])
    A = np.stack([f.alpha for f in fits]); na = np.linalg.norm(A, axis=0); oa = np.argsort(-na)
    print('   alpha', [(int(j), round(float(na[j]/na.max()),2), '*' if j in used else '') for j in oa[:12]])
for s in sys.argv[1:]: ranks(int(s))
