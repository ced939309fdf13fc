"""
How much of the true latent basis the learned L spans (issue 14: does L improve with tasks?).

For 16x16 Objectworld with 2 demonstrations, evaluation seed 0, the first ordering of the
study, and the paper mode's settings the study chose for 24 and 48 tasks per set, runs
ELIRL (paper mode) over the tasks and prints the fraction of the true basis L* (the
delta = 3 outer-colour features, spec 6.1) inside span(L): ||P_L L*||_F^2 / ||L*||_F^2
(1 = the true basis is learned; k / d for a random k-dimensional subspace), and the same
for the 5 leading left singular vectors of L.
Usage: ``python results/variants/basis_check.py`` (OPENBLAS_NUM_THREADS=1).
"""
import numpy as np

from elirl_ros.core.elirl import ELIRL
from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.protocol import fit_tasks, hessians_for

from checks import true_basis

SETTINGS = {24: dict(k=10, mu=1.0, lam=0.1), 48: dict(k=10, mu=1.0, lam=0.01)}
for n_tasks, p in SETTINGS.items():
    regime = v.StudyRegime("basis", 16, 2, n_tasks)
    seed = 0
    tasks, _ = v._tasks(regime, seed, False)
    fits = fit_tasks(tasks, v.L2, v.MAXENT, seed=v._child_seed(seed, 3))
    hessians_for(tasks, fits, v.HESSIAN, v.MAXENT, seed=v._child_seed(seed, 5))
    order = np.random.default_rng(v._child_seed(seed, 17)).permutation(n_tasks)
    model = ELIRL(p["k"], p["mu"], p["lam"], seed=v._child_seed(seed, 2, 0))
    d = fits[0].alpha.size
    L_true = true_basis(regime, d)
    for i, t in enumerate(order, 1):
        model.observe(int(t), fits[t].alpha, fits[t].hessians["covariance"])
        if i in (n_tasks // 4, n_tasks // 2, n_tasks):
            U, sv, _ = np.linalg.svd(np.asarray(model.L), full_matrices=False)
            frac = float(np.sum((U.T @ L_true) ** 2)) / regime.n_outer
            frac5 = float(np.sum((U[:, :5].T @ L_true) ** 2)) / regime.n_outer
            print(f"T={n_tasks}: after {i:2d} tasks, true basis in span(L) {frac:.2f} "
                  f"(random {p['k'] / d:.2f}), in its top-5 directions {frac5:.2f}")
