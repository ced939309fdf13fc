"""
Cost of direct encoding at 32x32 (d = 218): one task's proximal Newton encoding.

ELIRL (paper mode, k = 10, mu = 1, lam = 0.1) observes 11 tuning tasks of the
32x32-d2 regime; the 12th task is then encoded directly from ELIRL's code.
Prints the time of one objective + gradient, one exact Hessian, and the encoding.
Usage: ``python results/variants/direct_cost_32x32.py`` (OPENBLAS_NUM_THREADS=1).
"""
import time

import numpy as np

from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.variants import direct_encode
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

regime = v.StudyRegime("32x32-d2", 32, 2, 12)
tasks, _ = v._tasks(regime, 1000, False)
fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=3)
hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=5)
model = ELIRL(10, 1.0, 0.1, seed=0)
for t in range(11):
    model.observe(t, fits[t].alpha, fits[t].hessians["covariance"])
learner = MaxEntIRL(hessian="covariance", l2=v.L2, tol=1e-5, max_iter=500)
objective = learner.encoding_objective(tasks[11].mdp, tasks[11].demos)
theta = np.asarray(model.L) @ np.ones(10)
t0 = time.perf_counter()
objective(theta)
t1 = time.perf_counter()
objective.hessian(theta)
t2 = time.perf_counter()
print(f"d={theta.size}: objective+gradient {t1 - t0:.3f} s, exact Hessian {t2 - t1:.3f} s")
s0 = model.encode(fits[11].alpha, fits[11].hessians["covariance"])
t0 = time.perf_counter()
code = direct_encode(objective, model.L, 1.0, s0=s0, max_iter=100)
print(f"direct encode: {time.perf_counter() - t0:.1f} s, {code.iterations} steps, "
      f"{code.n_evaluations} evaluations, converged {code.converged}")
