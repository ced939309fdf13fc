"""
Helpers shared by the issue-14 check scripts in this folder (run from the repository root).

``true_basis``: the true latent basis of spec 6.1 (the delta = 3 feature of each outer
colour); ``captured``: how much of it lies inside span(L); ``evd``: soft / greedy EVD per
task; ``print_summary``: mean ± SE per method and its ratio to MaxEnt.
"""
import numpy as np

from elirl_ros.domains.objectworld import feature_index
from elirl_ros.experiments.protocol import evaluate_tasks


def true_basis(regime, d):
    """Return L* of shape (d, n_outer): column c selects outer colour c's delta = 3 feature."""
    L_true = np.zeros((d, regime.n_outer))
    for c in range(regime.n_outer):
        L_true[feature_index(c, 3, regime.n_outer + regime.n_inner), c] = 1.0
    return L_true


def captured(L, L_true):
    """Fraction of L* inside span(L): ||P_L L*||_F^2 / ||L*||_F^2 (0 for L = 0)."""
    if not np.any(L):
        return 0.0
    Q, _ = np.linalg.qr(L)
    return float(np.sum((Q.T @ L_true) ** 2) / np.sum(L_true ** 2))


def evd(evals, thetas):
    """Return {"soft", "greedy"} -> per-task EVD of the rewards ``thetas`` (one per task)."""
    vals = evaluate_tasks(evals, np.stack(thetas)[None], ("soft", "greedy"))
    return {p: np.asarray(vals[p][0]) for p in ("soft", "greedy")}


def print_summary(out):
    """Print, per method of ``out`` (method -> policy -> per-task EVD), mean ± SE (x MaxEnt)."""
    for m, per in out.items():
        txt = []
        for p, x in per.items():
            x = np.asarray(x)
            ref = np.mean(out["maxent"][p])
            txt.append(f"{p} {x.mean():.3g} ± {x.std(ddof=1) / np.sqrt(x.size):.2g} "
                       f"({x.mean() / ref:.2f}x)")
        print(m, "; ".join(txt))
