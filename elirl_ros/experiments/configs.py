"""
Named experiment configurations (full and ``--quick``).

Full runs follow the paper's setting (spec 6.1-6.3, 6.6) with the paper's
hyper-parameters (spec 2 table); extra ELIRL variants (another Hessian method,
the hyper-parameters chosen by cross-validation over tasks in the regime study)
run over the same fits and orderings. MaxEnt IRL is fitted with L-BFGS to the
original's relative tolerance 1e-5 (TolFun) and the package's default L2 prior
1e-2 on alpha.

Quick runs (``--quick``) are small versions that finish in under 2 minutes on
the 2-core development machine; ``objectworld --quick`` sits in the regime where
the regime study found ELIRL to beat single-task MaxEnt IRL (see
``results/regimes/report.md``), and is what ``test/test_experiments.py`` runs.
"""

from __future__ import annotations

from elirl_ros.experiments.protocol import ExperimentConfig, Variant

__all__ = ["EXPERIMENTS", "get_config"]

MAXENT = {"tol": 1e-5, "max_iter": 500}


CV_GRID = dict(k=[5, 10], mu=[0.1, 1.0], lam=[1e-2, 1e-1])


def _objectworld():
    return ExperimentConfig(
        name="objectworld", domain="objectworld", n_tasks=100,
        domain_kwargs=dict(size=32, n_outer=5, n_inner=2, n_demos=32, demo_len=16),
        variants=(Variant("paper", k=5, mu=1.0, lam=1e-2, hessian="exact"),
                  Variant("paper-cov", k=5, mu=1.0, lam=1e-2, hessian="covariance"),
                  Variant("paper-sampled", k=5, mu=1.0, lam=1e-2, hessian="sampled")),
        seed=0, n_orderings=3, l2=1e-2, maxent_kwargs=dict(MAXENT),
        cv=dict(grid=CV_GRID, hessians=["exact", "covariance"], n_tasks=20, seed=1000))


QUICK_CV_GRID = dict(k=[5, 10], mu=[0.1, 1.0], lam=[1e-2, 1e-1])


def _objectworld_quick():
    return ExperimentConfig(
        name="objectworld_quick", domain="objectworld", n_tasks=32,
        domain_kwargs=dict(size=8, n_outer=5, n_inner=2, n_demos=4, demo_len=16),
        variants=(Variant("paper", k=5, mu=1.0, lam=1e-2, hessian="exact"),),
        seed=0, n_orderings=2, l2=1e-2, maxent_kwargs=dict(MAXENT),
        cv=dict(grid=QUICK_CV_GRID, hessians=["covariance"], n_tasks=32, seed=1000))


def _highway():
    return ExperimentConfig(
        name="highway", domain="highway", n_tasks=100,
        domain_kwargs=dict(n_demos=256, demo_len=16),
        variants=(Variant("paper", k=4, mu=1.0, lam=1e-2, hessian="exact"),
                  Variant("paper-cov", k=4, mu=1.0, lam=1e-2, hessian="covariance"),
                  Variant("paper-sampled", k=4, mu=1.0, lam=1e-2, hessian="sampled")),
        seed=0, n_orderings=3, l2=1e-2, maxent_kwargs=dict(MAXENT),
        cv=dict(grid=dict(k=[4, 8], mu=[0.1, 1.0], lam=[1e-2, 1e-1]),
                hessians=["exact", "covariance"], n_tasks=20, seed=1000))


def _highway_quick():
    return ExperimentConfig(
        name="highway_quick", domain="highway", n_tasks=10,
        domain_kwargs=dict(n_demos=16, demo_len=16),
        variants=(Variant("paper", k=4, mu=1.0, lam=1e-2, hessian="exact"),
                  Variant("paper-cov", k=4, mu=1.0, lam=1e-2, hessian="covariance")),
        seed=0, n_orderings=2, l2=1e-2, maxent_kwargs=dict(MAXENT))


MTMLIRL_PAPER = dict(n_clusters=8, n_em_iter=20, n_steps=50, learning_rate=0.003,
                     unit="task")


def _objectworld_small():
    return ExperimentConfig(
        name="objectworld_small", domain="objectworld_small", n_tasks=30,
        domain_kwargs=dict(size=8, n_outer=3, n_inner=2, n_demos=5, demo_len=16),
        variants=(Variant("appendix-b", k=5, mu=1e-3, lam=1e-1, hessian="exact"),
                  Variant("appendix-b-cov", k=5, mu=1e-3, lam=1e-1, hessian="covariance")),
        seed=0, n_orderings=20, l2=1e-2, maxent_kwargs=dict(MAXENT),
        mtmlirl=dict(MTMLIRL_PAPER, n_inits=10),
        cv=dict(grid=dict(k=[3, 5, 10], mu=[1e-3, 1e-1, 1.0], lam=[1e-2, 1e-1]),
                hessians=["exact", "covariance"], n_tasks=30, seed=1000))


def _objectworld_small_quick():
    return ExperimentConfig(
        name="objectworld_small_quick", domain="objectworld_small", n_tasks=10,
        domain_kwargs=dict(size=8, n_outer=3, n_inner=2, n_demos=5, demo_len=16),
        variants=(Variant("appendix-b", k=5, mu=1e-3, lam=1e-1, hessian="exact"),
                  Variant("appendix-b-cov", k=5, mu=1e-3, lam=1e-1, hessian="covariance")),
        seed=0, n_orderings=4, l2=1e-2, maxent_kwargs=dict(MAXENT),
        mtmlirl=dict(MTMLIRL_PAPER, n_em_iter=5, n_inits=2))


EXPERIMENTS = {
    "objectworld": (_objectworld, _objectworld_quick),
    "highway": (_highway, _highway_quick),
    "objectworld_small": (_objectworld_small, _objectworld_small_quick),
}


def get_config(name, quick=False):
    """Return the ExperimentConfig of experiment ``name`` (``quick`` variant or full)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; expected one of {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name][1 if quick else 0]()
