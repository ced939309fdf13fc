"""
The paper's evaluation protocol (spec 6.6), ROS-free.

For each random task ordering, the first p % of the tasks (p in {10, 30, 70,
100}) update ELIRL's shared basis L; the remaining tasks are only encoded
against that L. Every task is then evaluated by the expected value difference
(EVD, spec 6.5; soft and greedy) on its training layout and on a freshly sampled
layout with the same reward ("transfer" instance), for

* ``maxent``: single-task MaxEnt IRL, ``theta_t = alpha_t``;
* ``elirl``: ``theta_t = L s_t`` with the code s_t held by ELIRL (computed when the
  task was learned) and the L at the checkpoint;
* ``elirl_reopt``: ELIRL re-optimised, s_t re-encoded against the checkpoint's L.

Reverse transfer (at 100 %): normalised reward distance to the truth right after
a task was learned minus after all tasks (positive: later tasks helped it).
Per-task time: ELIRL's encode + L update (``observe``), with and without the
base-learner fit; MaxEnt's fit (including its Hessian).

Compute is shared (implementation notes):

* a task's single-task fit (alpha_t, its Hessian, time) does not depend on the
  ordering: every task is fitted once per base-learner setting; other Hessian
  methods are evaluated at the same alpha with :func:`hessian_at`;
* ELIRL is online, so the L after the first n tasks of an ordering does not
  depend on later tasks: one pass per ordering gives every checkpoint;
* EVD of many rewards on one MDP is vectorised (one batched value iteration,
  :mod:`elirl_ros.experiments.evaluation`) and identical rewards are evaluated
  once.

Every run is reproducible from ``ExperimentConfig.seed``: tasks, transfer
layouts, orderings and ELIRL's random initialisations derive from it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any, Callable, Dict, Optional

import numpy as np

from elirl_ros.core.base import TaskFit
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.lifelong import LifelongModel, TaskData
from elirl_ros.core.maxent import MaxEntIRL, hessian_at
from elirl_ros.core.variants import (ENCODINGS,
                                     shared_support, support_refit)
from elirl_ros.engine.records import HESSIAN_METHODS
from elirl_ros.experiments.evaluation import TaskEvaluator

__all__ = [
    "Variant",
    "ExperimentConfig",
    "StudyFit",
    "make_tasks",
    "fit_tasks",
    "hessians_for",
    "run_ordering",
    "support_rewards",
    "evaluate_tasks",
    "run_experiment",
    "mean_se",
    "Progress",
]

DOMAINS = ("objectworld", "highway", "objectworld_small")
HESSIANS = HESSIAN_METHODS
POLICIES = ("soft", "greedy")


@dataclasses.dataclass(frozen=True)
class Variant:
    """
    One ELIRL setting run over the protocol.

    Parameters
    ----------
    name : str
        Label used in tables and plots.
    k : int
        Number of latent components (columns of L).
    mu : float
        Lasso weight of the code (spec 1).
    lam : float
        Ridge weight of L (spec 1).
    hessian : {"exact", "covariance", "sampled", "identity"}
        Hessian method of spec 3.3 used for H_t (scale: per demonstration).
    encoding : {"paper", "direct", "map"}, default "paper"
        ELIRL's encoding mode (:mod:`elirl_ros.core.variants`); the two
        non-paper modes need the tasks in :func:`run_ordering`.
    prior_weight : float, default 1.0
        ``"map"``: weight of the prior at ``L s`` (units of the summed NLL).
    map_rounds : int, default 2
        ``"map"``: alternations of ``s`` and ``alpha``.
    revisit_rounds : int, default 0
        Passes over all tasks after the last arrival, each task revisited in
        the learner's mode (:func:`elirl_ros.core.variants.revisit_tasks`);
        > 0 needs the tasks in :func:`run_ordering`.
    rho : float, default 0.0
        Group-lasso weight over the rows of L in ELIRL's L step (shared
        feature selection, :func:`elirl_ros.core.variants.row_sparse_basis`);
        0 is the paper's step.
    support : int, default 0
        > 0: each task's reward is its MaxEnt IRL refitted on the ``support``
        features with the largest row norms of the checkpoint's L
        (:func:`elirl_ros.core.variants.shared_support`, ``support_refit``)
        instead of ``L s``; needs the tasks in :func:`run_ordering`.

    """

    name: str
    k: int
    mu: float
    lam: float
    hessian: str = "exact"
    encoding: str = "paper"
    prior_weight: float = 1.0
    map_rounds: int = 2
    revisit_rounds: int = 0
    rho: float = 0.0
    support: int = 0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"variant name must be a non-empty str; got name={self.name!r}")
        if isinstance(self.k, bool) or not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise ValueError(f"k must be an int >= 1; got k={self.k!r}")
        if not (np.isfinite(self.mu) and self.mu >= 0):
            raise ValueError(f"mu must be finite and >= 0; got mu={self.mu!r}")
        if not (np.isfinite(self.lam) and self.lam > 0):
            raise ValueError(f"lam must be finite and > 0; got lam={self.lam!r}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}; got hessian={self.hessian!r}")
        if self.encoding not in ENCODINGS:
            raise ValueError(
                f"encoding must be one of {ENCODINGS}; got encoding={self.encoding!r}")
        if (isinstance(self.revisit_rounds, bool)
                or not isinstance(self.revisit_rounds, (int, np.integer))
                or self.revisit_rounds < 0):
            raise ValueError(
                f"revisit_rounds must be an int >= 0; got revisit_rounds={self.revisit_rounds!r}")
        if isinstance(self.rho, bool) or not (np.isfinite(self.rho) and self.rho >= 0):
            raise ValueError(f"rho must be finite and >= 0; got rho={self.rho!r}")
        if (isinstance(self.support, bool) or not isinstance(self.support, (int, np.integer))
                or self.support < 0):
            raise ValueError(f"support must be an int >= 0; got support={self.support!r}")

    def to_dict(self):
        out = dataclasses.asdict(self)
        if self.encoding == "paper":      # reports written before the modes stay identical
            for key in ("encoding", "prior_weight", "map_rounds"):
                del out[key]
        if not self.revisit_rounds:
            del out["revisit_rounds"]
        if not self.rho:
            del out["rho"]
        if not self.support:
            del out["support"]
        return out


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """
    Everything that defines one run of the protocol (spec 6.6).

    Parameters
    ----------
    name : str
        Experiment name (also the results folder).
    domain : {"objectworld", "highway", "objectworld_small"}
        Task generator (spec 6.1, 6.2, 6.3).
    n_tasks : int
        Number of tasks T.
    domain_kwargs : dict
        Keyword arguments of the generator (size, n_outer, n_inner, n_demos,
        demo_len for Objectworld; n_demos, demo_len for Highway).
    variants : tuple of Variant
        ELIRL settings; each is run over the same orderings and fits.
    seed : int
        Root seed of the run.
    n_orderings : int
        Number of random task orderings.
    fractions : tuple of float
        Fractions of tasks that update L (spec 6.6: 0.1, 0.3, 0.7, 1.0).
    l2 : float
        Weight of MaxEnt's L2 prior on alpha (``MaxEntIRL(l2=...)``).
    maxent_kwargs : dict
        Further ``MaxEntIRL`` keyword arguments (tol, max_iter, vi_tol, ...).
    transfer : bool
        Also evaluate on freshly sampled layouts with the same rewards.
    policies : tuple of {"soft", "greedy"}
        EVD variants evaluated.
    mtmlirl : dict or None
        If given, run the MTMLIRL baseline (``MTMLIRL`` keyword arguments plus
        ``n_inits``, the number of initialisation seeds); needs one shared MDP.
    cv : dict or None
        If given, choose (k, mu, lam) per Hessian method by validation over
        tasks (:func:`select_by_validation`) on a separate tuning task set and
        add a variant ``cv-<hessian>`` for each. Keys: ``grid`` (dict with
        lists ``k``, ``mu``, ``lam``), ``hessians`` (list), ``n_tasks``
        (tuning tasks) and ``seed`` (tuning seed; must differ from ``seed``).

    """

    name: str
    domain: str
    n_tasks: int
    domain_kwargs: dict
    variants: tuple
    seed: int = 0
    n_orderings: int = 5
    fractions: tuple = (0.1, 0.3, 0.7, 1.0)
    l2: float = 1e-2
    maxent_kwargs: dict = dataclasses.field(default_factory=dict)
    transfer: bool = True
    policies: tuple = POLICIES
    mtmlirl: Optional[dict] = None
    cv: Optional[dict] = None

    def __post_init__(self):
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}; got domain={self.domain!r}")
        if isinstance(self.n_tasks, bool) or not isinstance(self.n_tasks, (int, np.integer)) \
                or self.n_tasks < 1:
            raise ValueError(f"n_tasks must be an int >= 1; got n_tasks={self.n_tasks!r}")
        if isinstance(self.n_orderings, bool) or not isinstance(
                self.n_orderings, (int, np.integer)) or self.n_orderings < 1:
            raise ValueError(
                f"n_orderings must be an int >= 1; got n_orderings={self.n_orderings!r}")
        fr = tuple(float(f) for f in self.fractions)
        if not fr or any(not (0 < f <= 1) for f in fr) or list(fr) != sorted(set(fr)):
            raise ValueError(
                "fractions must be strictly increasing values in (0, 1]; got "
                f"fractions={self.fractions!r}")
        object.__setattr__(self, "fractions", fr)
        variants = tuple(self.variants)
        if not variants or not all(isinstance(v, Variant) for v in variants):
            raise ValueError(
                f"variants must be a non-empty tuple of Variant; got {self.variants!r}")
        names = [v.name for v in variants]
        if len(set(names)) != len(names):
            raise ValueError(f"variant names must be unique; got {names}")
        object.__setattr__(self, "variants", variants)
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or not self.policies:
            raise ValueError(f"policies must be a non-empty subset of {POLICIES}; got "
                             f"{self.policies!r}")
        object.__setattr__(self, "policies", tuple(self.policies))
        if not (np.isfinite(self.l2) and self.l2 >= 0):
            raise ValueError(f"l2 must be finite and >= 0; got l2={self.l2!r}")
        if self.cv is not None:
            missing = {"grid", "hessians", "n_tasks", "seed"} - set(self.cv)
            if missing:
                raise ValueError(f"cv needs keys grid, hessians, n_tasks, seed; missing "
                                 f"{sorted(missing)}")
            if int(self.cv["seed"]) == int(self.seed):
                raise ValueError(
                    "cv seed must differ from the evaluation seed (never tune on the "
                    f"evaluation tasks); got cv seed={self.cv['seed']!r}, seed={self.seed!r}")

    def n_train(self, fraction):
        """Return the number of tasks that update L at ``fraction`` (at least 1)."""
        return max(1, int(math.floor(fraction * self.n_tasks + 0.5)))

    def to_dict(self):
        out = dataclasses.asdict(self)
        out["variants"] = [v.to_dict() for v in self.variants]
        return out


class Progress:
    """Progress lines on a stream (stderr by default), with elapsed time."""

    def __init__(self, stream=None, enabled=True):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.start = time.perf_counter()

    def __call__(self, message):
        if self.enabled:
            print(f"[{time.perf_counter() - self.start:7.1f} s] {message}",
                  file=self.stream, flush=True)


def _silent(message):
    pass


def _child_seed(seed, *tags):
    """Derive a stable 32-bit seed from the root seed and integer tags."""
    return int(np.random.SeedSequence([int(seed), *map(int, tags)]).generate_state(1)[0])


def make_tasks(domain, n_tasks, domain_kwargs, seed, transfer=True):
    """
    Tasks and (optionally) their transfer instances.

    Parameters
    ----------
    domain : {"objectworld", "highway", "objectworld_small"}
        Generator (spec 6.1, 6.2, 6.3).
    n_tasks : int
        Number of tasks.
    domain_kwargs : dict
        Generator keyword arguments.
    seed : int
        Tasks use ``seed``; transfer layouts a seed derived from it.
    transfer : bool
        Also build each task's transfer instance (fresh layout, same reward).

    Returns
    -------
    tasks : list of Task
    transfer_tasks : list of Task or None

    """
    from elirl_ros.domains import highway, objectworld

    kwargs = dict(domain_kwargs)
    transfer_seed = _child_seed(seed, 7)
    if domain == "objectworld":
        tasks = objectworld.objectworld_tasks(n_tasks, seed=seed, **kwargs)
        make_transfer = objectworld.objectworld_transfer_tasks
    elif domain == "objectworld_small":
        tasks = objectworld.small_objectworld_tasks(n_tasks, seed=seed, **kwargs)
        make_transfer = objectworld.objectworld_transfer_tasks
    elif domain == "highway":
        tasks = highway.highway_tasks(n_tasks, seed=seed, **kwargs)
        make_transfer = highway.highway_transfer_tasks
    else:
        raise ValueError(f"domain must be one of {DOMAINS}; got domain={domain!r}")
    transfer_tasks = make_transfer(tasks, seed=transfer_seed) if transfer else None
    return tasks, transfer_tasks


@dataclasses.dataclass(frozen=True)
class StudyFit:
    """
    A task's single-task fit, shared by every ordering and variant of a study.

    Not :class:`elirl_ros.engine.fits.FitRecord` (a fit made by a fitter node, with
    its provenance, sent to a learner): this one holds one alpha and its Hessians
    by method, with their timings, for :func:`run_ordering`.

    Attributes
    ----------
    alpha : ndarray of shape (d,)
    hessians : dict of str -> ndarray of shape (d, d)
        Per-demonstration PSD Hessians by method (filled by :func:`hessians_for`).
    fit_seconds : float
        Wall-clock time of ``MaxEntIRL.fit`` (optimisation + its exact Hessian).
    hessian_seconds : dict of str -> float
        Time to compute each extra Hessian method at alpha.
    converged : bool
    iterations : int
    n_demos : int

    """

    alpha: np.ndarray
    hessians: dict
    fit_seconds: float
    hessian_seconds: dict
    converged: bool
    iterations: int
    n_demos: int


def fit_tasks(tasks, l2, maxent_kwargs=None, progress=_silent, seed=0):
    """
    Fit every task once with MaxEnt IRL (exact Hessian at alpha).

    Parameters
    ----------
    tasks : list of Task
        Tasks to fit.
    l2 : float
        MaxEnt L2 prior weight.
    maxent_kwargs : dict, optional
        Further ``MaxEntIRL`` arguments.
    progress : callable(str)
        Receives progress lines.
    seed : int
        ``MaxEntIRL`` seed (initialisation / sampled Hessian).

    Returns
    -------
    list of StudyFit

    """
    kwargs = dict(maxent_kwargs or {})
    learner = MaxEntIRL(hessian="exact", l2=l2, seed=seed, **kwargs)
    records = []
    t_start = time.perf_counter()
    for i, task in enumerate(tasks):
        t0 = time.perf_counter()
        fit = learner.fit(task.mdp, task.demos)
        seconds = time.perf_counter() - t0
        records.append(StudyFit(alpha=np.asarray(fit.alpha), hessians={"exact": fit.hessian},
                                fit_seconds=seconds, hessian_seconds={"exact": 0.0},
                                converged=bool(fit.converged), iterations=int(fit.iterations),
                                n_demos=int(fit.n_demos)))
        if (i + 1) % max(1, len(tasks) // 10) == 0 or i + 1 == len(tasks):
            progress(f"fit {i + 1}/{len(tasks)} tasks "
                     f"({time.perf_counter() - t_start:.1f} s, l2={l2:g})")
    return records


def hessians_for(tasks, fits, method, maxent_kwargs=None, seed=0):
    """
    Add Hessians of ``method`` at each task's alpha (in place; cached).

    ``sampled`` uses a per-task seed derived from ``seed`` and the task index.
    """
    kwargs = {k: v for k, v in dict(maxent_kwargs or {}).items() if k in ("vi_tol", "n_sampled")}
    for i, (task, fit) in enumerate(zip(tasks, fits)):
        if method in fit.hessians:
            continue
        t0 = time.perf_counter()
        if method == "identity":
            H = np.eye(fit.alpha.shape[0])
        else:
            extra = {}
            if method == "sampled":
                extra["seed"] = _child_seed(seed, 11, i)
            H = hessian_at(task.mdp, task.demos, fit.alpha, method, **extra, **kwargs)
        fit.hessians[method] = np.asarray(H)
        fit.hessian_seconds[method] = time.perf_counter() - t0


def run_ordering(fits, order, variant, checkpoints, seed, tasks=None, l2=1e-2,
                 maxent_kwargs=None):
    """
    One pass of ELIRL over an ordering, with snapshots at checkpoints.

    Parameters
    ----------
    fits : list of StudyFit
        Per-task fits (index = task index).
    order : ndarray of shape (T,)
        Permutation of task indices (arrival order).
    variant : Variant
        ELIRL setting (k, mu, lam, Hessian method).
    checkpoints : sequence of int
        Numbers of trained tasks at which to snapshot (non-decreasing, <= T).
    seed : int
        ELIRL seed (L initialisation, column re-initialisations).
    tasks : list of Task, optional
        Required by the ``"direct"`` and ``"map"`` encodings (their
        likelihoods / refits) and by ``variant.support``, with the ``l2`` and
        ``maxent_kwargs`` of the fits.
    l2 : float
        MaxEnt's L2 prior weight (``"map"`` refits).
    maxent_kwargs : dict, optional
        Further ``MaxEntIRL`` arguments (``"direct"``, ``"map"``).

    Returns
    -------
    dict with
        ``theta_elirl``, ``theta_reopt`` : ndarray of shape (C, T, d)
            Rewards of every task at each checkpoint (untrained tasks encoded
            against the checkpoint's L; for them both are equal).
        ``trained`` : ndarray of shape (C, T) of bool
        ``theta_learned`` : ndarray of shape (T, d)
            theta of each trained task right after it was learned (for tasks
            trained by the last checkpoint).
        ``observe_seconds`` : ndarray of shape (T,)
            encode + L update time of each task (NaN if never trained).
        ``encode_seconds`` : ndarray of shape (T,)
            time to only encode each task against the final L.
        ``zero_code`` : ndarray of shape (C, T) of bool
            whether the re-optimised code is all zero (theta = 0).
        ``revisit_seconds`` : float
            time of the revisit rounds after the last arrival (0 without).
        ``L`` : ndarray of shape (C, d, k)
            The basis at each checkpoint.
        ``support_rows`` : list of C ndarrays of int
            ``variant.support > 0`` only: each checkpoint's shared support; then
            ``theta_elirl`` and ``theta_reopt`` are the support refits of every
            task (``theta_learned`` stays ``L s``).
        ``support_seconds`` : ndarray of shape (T,)
            ``variant.support > 0`` only: each task's refit at the last checkpoint.

    """
    out = _run_ordering(fits, order, variant, checkpoints, seed, tasks, l2, maxent_kwargs)
    if getattr(variant, "support", 0):   # duck-typed variants (navigation's) have none
        out = support_rewards(out, variant, tasks, seed, l2, maxent_kwargs)
    return out


def support_rewards(run, variant, tasks, seed, l2=1e-2, maxent_kwargs=None):
    """
    Return ``run`` (of :func:`run_ordering`) with every checkpoint's rewards refitted.

    Each task's reward at checkpoint c becomes its MaxEnt IRL refit on the
    ``variant.support`` rows of ``run["L"][c]`` with the largest norms
    (``theta_elirl`` and ``theta_reopt``); adds ``support_rows`` and
    ``support_seconds``. ``run`` itself is not changed, so one run of the
    basis serves every support size (the variants study's tuning).
    """
    T = run["theta_reopt"].shape[1]
    out = dict(run, theta_elirl=np.array(run["theta_elirl"]),
               theta_reopt=np.array(run["theta_reopt"]))
    if tasks is None or len(tasks) != T:
        raise ValueError(f"support={variant.support} needs the tasks (one per fit); got "
                         f"{None if tasks is None else len(tasks)} for {T} fits")
    learner = _base_learner("identity", l2, _child_seed(seed, 29), maxent_kwargs)
    out["support_rows"] = []
    seconds = np.full(T, np.nan)   # the refits behind the last checkpoint's rewards
    refits = {}   # support rows -> (thetas (T, d), seconds (T,)): a refit depends on them only
    for c, L in enumerate(out["L"]):
        rows = shared_support(L, int(variant.support))
        out["support_rows"].append(rows)
        key = tuple(int(i) for i in rows)
        if key not in refits:
            thetas, took = np.zeros_like(out["theta_reopt"][c]), np.zeros(T)
            for u in range(T):
                t0 = time.perf_counter()
                thetas[u], _ = support_refit(learner, tasks[u].mdp, tasks[u].demos, rows)
                took[u] = time.perf_counter() - t0
            refits[key] = (thetas, took)
        thetas, seconds = refits[key]
        out["theta_elirl"][c] = out["theta_reopt"][c] = thetas
    out["support_seconds"] = np.array(seconds)
    return out


def _base_learner(hessian, l2, seed, maxent_kwargs):
    """Return the study's MaxEnt IRL base learner (``maxent_kwargs`` cannot set ``hessian``)."""
    kwargs = dict(maxent_kwargs or {})
    kwargs.pop("hessian", None)
    return MaxEntIRL(hessian=hessian, l2=l2, seed=seed, **kwargs)


def _run_ordering(fits, order, variant, checkpoints, seed, tasks, l2, maxent_kwargs):
    """
    Run :func:`run_ordering` through the lifelong-learner protocol (every encoding).

    Each arrival is one ``LifelongModel.observe(task_id, fit, data)`` from the task's
    stored fit (``"direct"``: with its likelihood; ``"map"``: after MAP refits), so
    ``observe_seconds`` includes what the mode adds. With ``revisit_rounds > 0``
    every task is then revisited that many rounds in arrival order before the last
    checkpoint's snapshot. At a checkpoint a trained task's stored fit is
    re-encoded against the checkpoint's ``L``, an untrained one's plain fit is
    encoded as its mode would (``LifelongModel.encode``). The paper's mode needs
    only the fits; the others need the tasks (their likelihoods and refits).
    """
    if (variant.encoding != "paper" or variant.revisit_rounds) and (
            tasks is None or len(tasks) != len(fits)):
        raise ValueError(f"encoding={variant.encoding!r} needs the tasks (one per fit); got "
                         f"{None if tasks is None else len(tasks)} for {len(fits)} fits")
    T = len(fits)
    d = fits[0].alpha.shape[0]
    model = LifelongModel(ELIRL(variant.k, variant.mu, variant.lam, seed=seed,
                                encoding=getattr(variant, "encoding", "paper"),
                                prior_weight=getattr(variant, "prior_weight", 1.0),
                                map_rounds=getattr(variant, "map_rounds", 2), rho=variant.rho))
    starts = [TaskFit(alpha=f.alpha, hessian=f.hessians[variant.hessian], n_demos=f.n_demos,
                      nll=float("nan"), iterations=f.iterations, converged=f.converged)
              for f in fits]
    if tasks is not None and len(tasks) == T:
        learner = _base_learner(variant.hessian, l2, _child_seed(seed, 23), maxent_kwargs)
        data = [TaskData(task=t.mdp, demos=t.demos, base_learner=learner) for t in tasks]
    else:
        data = [TaskData() for _ in fits]
    C = len(checkpoints)
    bases = np.zeros((C, d, variant.k))
    theta_elirl = np.zeros((C, T, d))
    theta_reopt = np.zeros((C, T, d))
    trained = np.zeros((C, T), dtype=bool)
    zero_code = np.zeros((C, T), dtype=bool)
    theta_learned = np.full((T, d), np.nan)
    observe_seconds = np.full(T, np.nan)
    encode_seconds = np.full(T, np.nan)
    ids = [f"task-{t}" for t in range(T)]
    c = 0
    revisit_seconds = 0.0
    for i, t in enumerate(order):
        t0 = time.perf_counter()
        model.observe(ids[t], starts[t], data[t])
        observe_seconds[t] = time.perf_counter() - t0
        theta_learned[t] = model.theta(ids[t])
        if variant.revisit_rounds and i + 1 == len(order):
            t0 = time.perf_counter()
            for _ in range(int(variant.revisit_rounds)):
                for u in order:
                    model.observe(ids[u], starts[u], data[u])
            revisit_seconds = time.perf_counter() - t0
        if c < C and i + 1 == checkpoints[c]:
            L = np.array(model.L)
            bases[c] = L
            is_trained = np.zeros(T, dtype=bool)
            is_trained[order[:i + 1]] = True
            for u in range(T):
                t1 = time.perf_counter()
                s = np.asarray(model.encode(ids[u] if is_trained[u] else None, starts[u],
                                            data[u]))
                if c == C - 1:
                    encode_seconds[u] = time.perf_counter() - t1
                theta_reopt[c, u] = L @ s
                zero_code[c, u] = not np.any(s)
                theta_elirl[c, u] = model.theta(ids[u]) if is_trained[u] else L @ s
            trained[c] = is_trained
            c += 1
            while c < C and checkpoints[c] == checkpoints[c - 1]:   # e.g. 10 % and 30 % of 3
                for arr in (theta_elirl, theta_reopt, trained, zero_code, bases):
                    arr[c] = arr[c - 1]
                c += 1
    if c != C:
        raise ValueError(
            f"checkpoints must be non-decreasing and <= {T}; got {list(checkpoints)}")
    return dict(theta_elirl=theta_elirl, theta_reopt=theta_reopt, trained=trained,
                theta_learned=theta_learned, observe_seconds=observe_seconds,
                encode_seconds=encode_seconds, zero_code=zero_code,
                revisit_seconds=revisit_seconds, L=bases)


def grid_points(grid):
    """All (k, mu, lam) combinations of a grid dict, k slowest."""
    return [dict(k=int(k), mu=float(mu), lam=float(lam))
            for k in grid["k"] for mu in grid["mu"] for lam in grid["lam"]]


def select_by_validation(fits, evaluators, points, hessian, seed, order=None):
    """
    Choose (k, mu, lam) by validation over tasks (the original's procedure).

    ELIRL is run over the *tuning* tasks (one ordering, all tasks train L) for
    every grid point; each task is re-encoded with the final L and scored by
    soft EVD on its training layout. The point with the lowest mean wins. The
    tuning tasks must be disjoint from the tasks that are reported.

    Parameters
    ----------
    fits : list of StudyFit
        Fits of the tuning tasks (with ``hessian`` computed).
    evaluators : list of TaskEvaluator
        The tuning tasks' evaluators.
    points : list of dict
        Grid points ``{"k", "mu", "lam"}``.
    hessian : str
        Hessian method (must be in every fit's ``hessians``).
    seed : int
        Seeds the ordering (if not given) and ELIRL.
    order : ndarray of shape (T,), optional
        Arrival order (default: a permutation seeded from ``seed``).

    Returns
    -------
    best : int
        Index of the chosen point.
    scores : ndarray of shape (G,)
        Mean soft EVD per point.
    evd : ndarray of shape (G, T)
        Per-task soft EVD per point.

    """
    T = len(fits)
    if order is None:
        order = np.random.default_rng(_child_seed(seed, 17)).permutation(T)
    thetas = []
    for point in points:
        run = run_ordering(fits, order, Variant("grid", hessian=hessian, **point), [T],
                           _child_seed(seed, 2))
        thetas.append(run["theta_reopt"][0])
    evd = evaluate_tasks(evaluators, np.stack(thetas), ("soft",))["soft"]
    scores = evd.mean(axis=1)
    return int(np.argmin(scores)), scores, evd


def evaluate_tasks(evaluators, thetas, policies):
    """
    EVD of many rewards per task, each distinct reward evaluated once.

    Parameters
    ----------
    evaluators : list of TaskEvaluator
        One per task (training or transfer instance).
    thetas : ndarray of shape (..., T, d)
        Learned rewards, task axis second to last.
    policies : tuple of str
        EVD variants ("soft", "greedy").

    Returns
    -------
    dict of str -> ndarray of shape (..., T)

    """
    thetas = np.asarray(thetas, dtype=float)
    lead = thetas.shape[:-2]
    T, d = thetas.shape[-2:]
    flat = thetas.reshape(-1, T, d)
    out = {p: np.empty((flat.shape[0], T)) for p in policies}
    for t, ev in enumerate(evaluators):
        uniq, inverse = np.unique(flat[:, t, :], axis=0, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        for p in policies:
            values = ev.evd(uniq, policy=p)
            out[p][:, t] = values[inverse]
    return {p: v.reshape(lead + (T,)) for p, v in out.items()}


def mean_se(values, axis=None):
    """Mean and standard error (ddof=1; 0 for a single value) of finite values."""
    values = np.asarray(values, dtype=float)
    if axis is None:
        values = values.reshape(-1)
        n = values.size
        mean_all = float(values.mean()) if n else float("nan")
        se_all = float(values.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
        return mean_all, se_all
    n = values.shape[axis]
    se = values.std(axis=axis, ddof=1) / math.sqrt(n) if n > 1 else np.zeros(
        np.delete(values.shape, axis))
    return values.mean(axis=axis), se


def _stats(values):
    """Summary of per-task values (already averaged over orderings)."""
    values = np.asarray(values, dtype=float).reshape(-1)
    mean, se = mean_se(values)
    return dict(mean=mean, se=se, median=float(np.median(values)),
                max=float(values.max()), min=float(values.min()))


def run_experiment(config: ExperimentConfig, progress: Callable[[str], None] = _silent,
                   tasks=None, transfer_tasks=None):
    """
    Run the spec 6.6 protocol; returns (summary dict, raw arrays dict).

    Parameters
    ----------
    config : ExperimentConfig
        The run's definition.
    progress : callable(str)
        Receives progress lines.
    tasks, transfer_tasks : list of Task, optional
        Pre-built tasks (otherwise generated from the config's seed).

    Returns
    -------
    summary : dict
        JSON-serialisable tables (see :mod:`elirl_ros.experiments.report`).
    raw : dict of str -> ndarray
        Per-task arrays (EVDs per ordering and checkpoint, times, reverse transfer).

    """
    t_total = time.perf_counter()
    if tasks is None:
        tasks, transfer_tasks = make_tasks(config.domain, config.n_tasks, config.domain_kwargs,
                                           config.seed, transfer=config.transfer)
        progress(f"generated {len(tasks)} {config.domain} tasks "
                 f"(S={tasks[0].mdp.n_states}, d={tasks[0].mdp.n_features})")
    T = len(tasks)
    if T != config.n_tasks:
        raise ValueError(f"expected {config.n_tasks} tasks; got {T}")
    fits = fit_tasks(tasks, config.l2, config.maxent_kwargs, progress,
                     seed=_child_seed(config.seed, 3))
    for method in sorted({v.hessian for v in config.variants}):
        hessians_for(tasks, fits, method, config.maxent_kwargs, seed=_child_seed(config.seed, 5))
    instances = {"train": [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]}
    if config.transfer:
        instances["transfer"] = [TaskEvaluator(t.mdp, t.theta_true) for t in transfer_tasks]
    alpha = np.stack([f.alpha for f in fits])
    raw = {"alpha": alpha, "theta_true": np.stack([t.theta_true for t in tasks]),
           "fit_seconds": np.array([f.fit_seconds for f in fits]),
           "fit_converged": np.array([f.converged for f in fits])}
    evd: Dict[str, Dict[str, Any]] = {inst: {} for inst in instances}
    for inst, evs in instances.items():
        vals = evaluate_tasks(evs, alpha[None], config.policies)
        for p in config.policies:
            raw[f"evd/{inst}/{p}/maxent"] = vals[p][0]
            evd[inst][p] = _stats(vals[p][0])
    progress("evaluated single-task MaxEnt IRL")
    variants = list(config.variants)
    cv_summary = None
    if config.cv is not None:
        cv_summary = _cross_validate(config, progress)
        for h, entry in cv_summary["chosen"].items():
            variants.append(Variant(f"cv-{h}", hessian=h, **entry["point"]))
            if h not in fits[0].hessians:
                hessians_for(tasks, fits, h, config.maxent_kwargs,
                             seed=_child_seed(config.seed, 5))
    checkpoints = [config.n_train(f) for f in config.fractions]
    ordering_rng = np.random.default_rng(_child_seed(config.seed, 1))
    orders = np.stack([ordering_rng.permutation(T) for _ in range(config.n_orderings)])
    raw["orders"] = orders
    features = [t.mdp.features for t in tasks]
    variants_summary = {}
    for vi, variant in enumerate(variants):
        runs = []
        for o, order in enumerate(orders):
            runs.append(run_ordering(fits, order, variant, checkpoints,
                                     seed=_child_seed(config.seed, 2, o), tasks=tasks,
                                     l2=config.l2, maxent_kwargs=config.maxent_kwargs))
            progress(f"variant {variant.name}: ordering {o + 1}/{len(orders)} trained")
        stack = {key: np.stack([r[key] for r in runs]) for key in runs[0]}
        vs = {"variant": variant.to_dict(), "evd": {}, "time": {}, "reverse_transfer": {},
              "zero_code_fraction": {}}
        for inst, evs in instances.items():
            vs["evd"][inst] = {}
            both = evaluate_tasks(evs, np.stack([stack["theta_elirl"], stack["theta_reopt"]]),
                                  config.policies)                      # (2, O, C, T)
            for m, method in enumerate(("elirl", "elirl_reopt")):
                vals = {p: both[p][m] for p in config.policies}          # (O, C, T)
                for p in config.policies:
                    raw[f"evd/{inst}/{p}/{variant.name}/{method}"] = vals[p]
                    table = vs["evd"][inst].setdefault(p, {}).setdefault(method, {})
                    for ci, frac in enumerate(config.fractions):
                        per_task = vals[p][:, ci, :].mean(axis=0)
                        entry = _stats(per_task)
                        entry["per_ordering_mean"] = vals[p][:, ci, :].mean(axis=1).tolist()
                        entry["n_trained"] = checkpoints[ci]
                        table[f"{frac:g}"] = entry
            progress(f"variant {variant.name}: evaluated on {inst}")
        # Reverse transfer: distance right after learning minus after all tasks.
        from elirl_ros.eval import normalised_reward_distance
        last = len(checkpoints) - 1
        if checkpoints[last] == T:
            for method, key in (("elirl", "theta_elirl"), ("elirl_reopt", "theta_reopt")):
                rt = np.empty((len(orders), T))
                for o in range(len(orders)):
                    for t in range(T):
                        before = normalised_reward_distance(
                            features[t], tasks[t].theta_true, stack["theta_learned"][o, t])
                        after = normalised_reward_distance(
                            features[t], tasks[t].theta_true, stack[key][o, last, t])
                        rt[o, t] = before - after
                raw[f"reverse_transfer/{variant.name}/{method}"] = rt
                positions = np.argsort(orders, axis=1)     # position of task t in ordering o
                vs["reverse_transfer"][method] = dict(
                    **_stats(rt.mean(axis=0)),
                    by_position=_by_position(rt, positions))
        obs = stack["observe_seconds"][:, :]
        fit_s = raw["fit_seconds"]
        extra_h = np.array([f.hessian_seconds.get(variant.hessian, 0.0) for f in fits])
        vs["time"] = {
            "elirl_update": _stats(np.nanmean(obs, axis=0)),
            "elirl_update_with_fit": _stats(np.nanmean(obs, axis=0) + fit_s + extra_h),
            "encode_only": _stats(np.nanmean(stack["encode_seconds"], axis=0)),
        }
        for ci, frac in enumerate(config.fractions):
            vs["zero_code_fraction"][f"{frac:g}"] = float(stack["zero_code"][:, ci, :].mean())
        raw[f"observe_seconds/{variant.name}"] = obs
        variants_summary[variant.name] = vs
    summary = {
        "name": config.name,
        "config": config.to_dict(),
        "n_states": int(tasks[0].mdp.n_states),
        "n_features": int(tasks[0].mdp.n_features),
        "checkpoints": checkpoints,
        "maxent": {"evd": evd,
                   "time": {"fit": _stats(raw["fit_seconds"])},
                   "converged_fraction": float(np.mean(raw["fit_converged"])),
                   "mean_iterations": float(np.mean([f.iterations for f in fits]))},
        "variants": variants_summary,
    }
    if cv_summary is not None:
        summary["cv"] = cv_summary
    if config.mtmlirl is not None:
        summary["mtmlirl"] = _run_mtmlirl(config, tasks, instances, raw, progress)
    summary["total_seconds"] = time.perf_counter() - t_total
    return summary, raw


def _cross_validate(config, progress):
    """Select (k, mu, lam) per Hessian method on a separate tuning task set."""
    cv = config.cv
    tune_seed = int(cv["seed"])
    tasks, _ = make_tasks(config.domain, int(cv["n_tasks"]), config.domain_kwargs, tune_seed,
                          transfer=False)
    fits = fit_tasks(tasks, config.l2, config.maxent_kwargs, progress,
                     seed=_child_seed(tune_seed, 3))
    evaluators = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    maxent = evaluate_tasks(evaluators, np.stack([f.alpha for f in fits])[None],
                            ("soft",))["soft"][0]
    points = grid_points(cv["grid"])
    out: Dict[str, Any] = {
        "n_tasks": int(cv["n_tasks"]), "seed": tune_seed,
        "grid": {k: list(v) for k, v in cv["grid"].items()},
        "maxent_tune_soft": float(maxent.mean()), "chosen": {}, "scores": {}}
    for h in cv["hessians"]:
        hessians_for(tasks, fits, h, config.maxent_kwargs, seed=_child_seed(tune_seed, 5))
        best, scores, _ = select_by_validation(fits, evaluators, points, h, tune_seed)
        out["chosen"][h] = {"point": points[best], "tune_soft": float(scores[best])}
        out["scores"][h] = [dict(point=p, tune_soft=float(s)) for p, s in zip(points, scores)]
        progress(f"cv {h}: chose {points[best]} (tuning soft EVD {scores[best]:.3g}, "
                 f"MaxEnt {maxent.mean():.3g})")
    return out


def _by_position(rt, positions, n_bins=5):
    """Mean reverse transfer by arrival position (bins of the ordering)."""
    O, T = rt.shape
    bins = np.minimum((positions * n_bins) // max(T, 1), n_bins - 1)
    out = []
    for b in range(n_bins):
        sel = rt[bins == b]
        out.append(float(sel.mean()) if sel.size else float("nan"))
    return out


def _run_mtmlirl(config, tasks, instances, raw, progress):
    """MTMLIRL over all tasks in batch (spec 6.3), several initialisations."""
    from elirl_ros.baselines.mtmlirl import MTMLIRL

    kwargs = dict(config.mtmlirl)
    n_inits = int(kwargs.pop("n_inits", 1))
    mdp = tasks[0].mdp
    F0 = np.asarray(mdp.features)
    for t in tasks[1:]:
        if not np.array_equal(np.asarray(t.mdp.features), F0):
            raise ValueError("MTMLIRL needs tasks sharing one MDP (same features and "
                             f"transitions); task {t.task_id!r} differs")
    theta_list, seconds = [], []
    for i in range(n_inits):
        model = MTMLIRL(seed=_child_seed(config.seed, 13, i), **kwargs)
        model.fit(mdp, [t.demos for t in tasks])
        theta_list.append(model.task_theta_)
        seconds.append(model.fit_time_)
        progress(f"MTMLIRL init {i + 1}/{n_inits}: {model.fit_time_:.1f} s, "
                 f"final log-lik {model.log_likelihood_[-1]:.1f}")
    thetas = np.stack(theta_list)                     # (I, T, d)
    out: Dict[str, Any] = {
        "evd": {}, "n_inits": n_inits, "kwargs": kwargs,
        "time": {"per_task": _stats(np.array(seconds) / len(tasks)),
                 "total": _stats(np.array(seconds))}}
    for inst, evs in instances.items():
        vals = evaluate_tasks(evs, thetas, config.policies)
        out["evd"][inst] = {}
        for p in config.policies:
            raw[f"evd/{inst}/{p}/mtmlirl"] = vals[p]
            entry = _stats(vals[p].mean(axis=0))
            entry["per_init_mean"] = vals[p].mean(axis=1).tolist()
            out["evd"][inst][p] = entry
    return out
