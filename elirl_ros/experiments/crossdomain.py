"""
Cross-domain transfer experiment (spec 5, Appendix C; issue 10 item 3).

Objectworld groups of different grid sizes ``n`` and outer-colour counts
``c1`` (one inner colour, ``c2 = 1``), so each group ``g`` has its own
feature dimension ``d_g = (c1 + 1)(n - 1) + 1``.  The true reward of every
task rewards being within distance 3 of some outer colours (spec 6.1), so the
same latent structure ("near colour c") sits at different feature indices in
different groups: what a cross-group projection ``Psi_g`` can express.

Methods, all on the same MaxEnt fits (``alpha_t`` and the ``covariance``
Hessian at it, spec 3.3):

* ``maxent``: single-task MaxEnt IRL, ``theta_t = alpha_t``;
* ``pergroup``: one plain :class:`~elirl_ros.core.elirl.ELIRL` per group
  (no sharing across groups), ``theta_t = L_g s_t``;
* ``crossdomain``: one :class:`~elirl_ros.core.crossdomain.CrossDomainELIRL`
  over all groups, ``theta_t = Psi_g L s_t``, objective C.1 as specified
  (ridge on ``Psi_g`` centred at 0, the original);
* ``crossdomain_psi0`` (ours, beyond the spec): the same with the ridge on
  ``Psi_g`` centred at its random initial draw (``psi_prior="initial"``).
  With the zero centre a group's ``Psi_g`` has rank at most the number of
  distinct directions ``L s_t`` its tasks produced, and codes encoded against
  a low-rank ``Psi_g L`` stay in that span, so a group can stay at rank 1; the
  report counts the ranks (``psi_rank``);
* ``crossdomain_names`` (ours): ``psi_prior="correspondence"``.  Every group
  names its features from Objectworld's colour x distance-threshold structure
  (:func:`objectworld_feature_names`: ``"outer2_d3"`` is
  ``1[dist to outer colour 2 < 3]``, ``"bias"`` the constant); the shared
  vocabulary is the union of the groups' names (``latent_dim`` = its size), so
  each ``Psi_g`` is learned with its ridge centred on the map those names
  induce, and a young group's tasks are re-encoded over a few alternations.

Protocol (ours; the appendix gives none).  An ordering presents the tasks in
*rounds*: round ``r`` holds the r-th task of every group (each group's tasks
in a random order, the groups shuffled within a round).  After round ``r``
(``r`` tasks seen per group) every task is evaluated: a task already seen with
its code as learned (``elirl``) and, like every unseen task, re-encoded
against the current basis (``elirl_reopt``; for unseen tasks both are the
same).  EVD (spec 6.5, soft and greedy) on the training layout and on a fresh
layout with the same reward ("transfer"); mean ± standard error over tasks,
each task first averaged over orderings.

Hyper-parameters of both lifelong methods are chosen on a separate tuning
task set (its own seed, never the reported tasks): the grid point with the
lowest mean soft EVD of ``elirl_reopt`` over all checkpoints and tasks of one
ordering.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.base import ConvergenceWarning
from elirl_ros.core.crossdomain import CrossDomainELIRL
from elirl_ros.core.elirl import ELIRL
from elirl_ros.domains.objectworld import objectworld_feature_names
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import (
    POLICIES, Progress, _child_seed, fit_tasks, hessians_for, mean_se)
from elirl_ros.experiments.report import machine_description, write_json

__all__ = ["CrossDomainConfig", "get_crossdomain_config", "make_groups", "run_crossdomain",
           "write_crossdomain_report", "main", "FULL_GROUPS", "objectworld_feature_names",
           "shared_vocabulary"]

#: Spec 5: 40 groups, n from 24 down to 5, c1 = 3 or 5.
FULL_GROUPS = tuple((n, c1) for n in range(24, 4, -1) for c1 in (3, 5))
LIFELONG = ("pergroup", "crossdomain", "crossdomain_psi0", "crossdomain_names")
METHODS = ("maxent",) + LIFELONG
LABELS = {"maxent": "MaxEnt IRL (single task)", "pergroup": "per-group ELIRL",
          "crossdomain": "cross-domain ELIRL (C.1)",
          "crossdomain_psi0": "cross-domain ELIRL, ridge to Psi0 (ours)",
          "crossdomain_names": "cross-domain ELIRL, ridge to the feature-name map (ours)"}
COLOURS = {"maxent": "k", "pergroup": "tab:blue", "crossdomain": "tab:red",
           "crossdomain_psi0": "tab:green", "crossdomain_names": "tab:purple"}


def shared_vocabulary(names: Sequence[Optional[Sequence[str]]]) -> List[str]:
    """Return the union of the groups' names (None: unnamed), in order of first use."""
    seen: Dict[str, None] = {}
    for group in names:
        for n in group or ():
            seen.setdefault(n, None)
    return list(seen)


@dataclasses.dataclass(frozen=True)
class CrossDomainConfig:
    """
    One run of the cross-domain experiment.

    Parameters
    ----------
    name : str
        Results folder name.
    groups : tuple of (int, int)
        ``(n, c1)`` per group: grid side and outer-colour count.
    tasks_per_group : int
        Tasks per group (each a new layout and reward).
    n_demos, demo_len : int
        Demonstrations per task and their length.
    rounds : tuple of int
        Checkpoints: numbers of tasks seen per group (increasing, <= tasks_per_group).
    seed : int
        Root seed of the reported tasks, orderings and learners.
    n_orderings : int
        Random orderings.
    hessian : str
        Hessian method of spec 3.3 for both lifelong methods.
    l2 : float
        MaxEnt L2 prior weight.
    maxent_kwargs : dict
        Further MaxEnt arguments.
    transfer : bool
        Also evaluate on fresh layouts.
    tuning : dict
        ``seed`` (must differ from ``seed``), ``groups`` (tuple of (n, c1)),
        ``tasks_per_group`` and ``grids`` (method -> list of learner keyword
        dicts, for every method of ``LIFELONG``).
    label : str
        Free text saying how the run is scaled down from spec 5 (empty: not).

    """

    name: str
    groups: tuple
    tasks_per_group: int
    n_demos: int
    rounds: tuple
    demo_len: int = 16
    seed: int = 0
    n_orderings: int = 2
    hessian: str = "covariance"
    l2: float = 1e-2
    maxent_kwargs: dict = dataclasses.field(
        default_factory=lambda: {"tol": 1e-5, "max_iter": 500})
    transfer: bool = True
    tuning: dict = dataclasses.field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        if not self.groups or any(len(g) != 2 or int(g[0]) < 4 or int(g[1]) < 1
                                  for g in self.groups):
            raise ValueError(f"groups must be (n >= 4, c1 >= 1) pairs; got {self.groups!r}")
        if int(self.tasks_per_group) < 1:
            raise ValueError(f"tasks_per_group must be >= 1; got {self.tasks_per_group!r}")
        r = tuple(int(x) for x in self.rounds)
        if not r or list(r) != sorted(set(r)) or r[0] < 1 or r[-1] > self.tasks_per_group:
            raise ValueError(f"rounds must increase within 1..tasks_per_group="
                             f"{self.tasks_per_group}; got {self.rounds!r}")
        object.__setattr__(self, "rounds", r)
        object.__setattr__(self, "groups", tuple((int(a), int(b)) for a, b in self.groups))
        if self.tuning and int(self.tuning["seed"]) == int(self.seed):
            raise ValueError("the tuning seed must differ from the evaluation seed; got "
                             f"{self.tuning['seed']!r}")

    def to_dict(self) -> Dict[str, Any]:
        """Return the configuration as a JSON-ready dict."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


#: The original's point (k = d = 6, mu_1 = mu_2 = 10, mu_3 = 1e-3) and a grid around
#: smaller ridges: with H rescaled so that alpha^T H alpha = 1, theta = 0 costs 1 per
#: task, so a ridge on Psi_g of order 1 already shrinks every reward towards 0.
_CD_GRID = ([dict(k=6, latent_dim=6, mu=10.0, psi_ridge=10.0, basis_ridge=1e-3)]
            + [dict(k=5, latent_dim=ld, mu=0.1, psi_ridge=pr, basis_ridge=1e-3)
               for ld in (5, 10) for pr in (1e-4, 1e-2)])
_CD0_GRID = [dict(k=5, latent_dim=ld, mu=0.1, psi_ridge=pr, basis_ridge=1e-3,
                  psi_prior="initial")
             for ld in (5, 10) for pr in (1e-2, 1.0)]
_PG_GRID = [dict(k=k, mu=mu, lam=0.1) for k in (3, 5) for mu in (0.1, 1.0)]
#: The correspondence prior (latent_dim = the vocabulary's size, set by ``_pass``): the
#: points kept after the development runs (seed 5, 8 groups n = 5 .. 13 x 6 tasks):
#: a light ridge to the map without and with the young-group alternations, and a
#: heavier one. There, ridge 0.01 without alternations was the best after 1, 2 and 3
#: tasks per group (alternations cost about 0.9 EVD after 1 task per group).
_CDN_GRID = ([dict(k=5, mu=0.1, psi_ridge=pr, basis_ridge=1e-3, psi_prior="correspondence",
                   young_tasks=0) for pr in (1e-2, 1e-1)]
             + [dict(k=5, mu=0.1, psi_ridge=1e-2, basis_ridge=1e-3,
                     psi_prior="correspondence", young_tasks=3, young_alternations=3)])
#: Spec 5's shapes thinned to 16 groups (8 sizes from 24 down to 5, both colour counts).
FULL_RUN_GROUPS = tuple((n, c1) for n in (24, 20, 16, 13, 10, 8, 6, 5) for c1 in (3, 5))
TUNING_GROUPS = tuple((n, c1) for n in (22, 12, 7, 5) for c1 in (3, 5))


def get_crossdomain_config(quick: bool = False) -> CrossDomainConfig:
    """
    Return the full (scaled-down, see ``label``) or ``--quick`` configuration.

    Full: spec 5's 40 groups (n = 24 .. 5, c1 = 3 and 5, c2 = 1) of 10 tasks,
    scaled down (see ``label``) to 16 of those group shapes, 8 demonstrations
    per task, 2 orderings, checkpoints after 1, 2, 3, 5 and 10 tasks per group,
    training and fresh (transfer) layouts, so that it finishes in about 15
    minutes on one shared core; tuned on 8 other group shapes x 6 tasks (seed 1000).
    """
    if quick:
        groups = ((10, 3), (8, 5), (7, 3), (6, 5), (5, 3), (5, 5))
        return CrossDomainConfig(
            name="crossdomain_quick", groups=groups, tasks_per_group=4, n_demos=4,
            rounds=(1, 2, 4), seed=0, n_orderings=2, transfer=False,
            tuning=dict(seed=1000, groups=groups, tasks_per_group=4, grids=dict(
                pergroup=[dict(k=5, mu=mu, lam=1e-2) for mu in (0.1, 1.0)],
                crossdomain=[dict(k=5, latent_dim=5, mu=mu, psi_ridge=1e-4,
                                  basis_ridge=1e-3) for mu in (0.1, 1.0)],
                crossdomain_psi0=[dict(k=5, latent_dim=5, mu=mu, psi_ridge=1e-2,
                                       basis_ridge=1e-3, psi_prior="initial")
                                  for mu in (0.1, 1.0)],
                crossdomain_names=_CDN_GRID[:1] + _CDN_GRID[2:])),
            label="quick: 6 small groups x 4 tasks, 4 demos, 2 orderings, no transfer "
                  "layouts, 2-point tuning grids")
    return CrossDomainConfig(
        name="crossdomain", groups=FULL_RUN_GROUPS, tasks_per_group=10, n_demos=8,
        rounds=(1, 2, 3, 5, 10), seed=0, n_orderings=2, transfer=True,
        tuning=dict(seed=1000, groups=TUNING_GROUPS, tasks_per_group=6,
                    grids=dict(pergroup=_PG_GRID, crossdomain=_CD_GRID,
                               crossdomain_psi0=_CD0_GRID, crossdomain_names=_CDN_GRID)),
        label="scaled down from spec 5 (40 groups x 10 tasks, n = 24 .. 5, c1 = 3 or 5) to "
              "16 groups x 10 tasks (n = 24, 20, 16, 13, 10, 8, 6, 5; c1 = 3 and 5), "
              "2 orderings, tuning on 8 other "
              "group shapes x 6 tasks (seed 1000) with 4-5-point grids, so that it finishes "
              "in about 15 minutes on one shared core")


# ------------------------------------------------------------------ tasks
def make_groups(groups: Sequence[Tuple[int, int]], tasks_per_group: int, n_demos: int,
                demo_len: int, seed: int, transfer: bool) -> Tuple[list, Optional[list], list]:
    """
    Build the tasks of every group (and their transfer instances).

    Returns
    -------
    tasks : list of Task
        Group-major: group 0's tasks first.
    transfer_tasks : list of Task or None
    group_index : list of int
        Group of each task.

    """
    from elirl_ros.domains.objectworld import objectworld_tasks, objectworld_transfer_tasks

    tasks, group_index = [], []
    for gi, (n, c1) in enumerate(groups):
        made = objectworld_tasks(tasks_per_group, size=n, n_outer=c1, n_inner=1,
                                 n_demos=n_demos, demo_len=demo_len,
                                 seed=_child_seed(seed, 21, gi))
        tasks += made
        group_index += [gi] * len(made)
    transfer_tasks = (objectworld_transfer_tasks(tasks, seed=_child_seed(seed, 7))
                      if transfer else None)
    return tasks, transfer_tasks, group_index


def round_orderings(group_index: Sequence[int], n_orderings: int,
                    seed: int) -> List[List[List[int]]]:
    """Orderings as rounds: ``orders[o][r]`` lists the task indices of round r."""
    gi = np.asarray(group_index)
    G = int(gi.max()) + 1
    rng = np.random.default_rng(_child_seed(seed, 1))
    out = []
    for _ in range(n_orderings):
        per_group = [rng.permutation(np.flatnonzero(gi == g)) for g in range(G)]
        n_rounds = max(len(p) for p in per_group)
        rounds = []
        for r in range(n_rounds):
            members = [int(p[r]) for p in per_group if r < len(p)]
            rounds.append([members[i] for i in rng.permutation(len(members))])
        out.append(rounds)
    return out


# --------------------------------------------------------------- learners
def _pass(method: str, params: Dict[str, Any], fits: list, hessian: str,
          group_index: Sequence[int], rounds: List[List[int]], checkpoints: Sequence[int],
          seed: int, names: Optional[Sequence[Optional[Sequence[str]]]] = None
          ) -> Dict[str, Any]:
    """
    One ordering of one lifelong method; rewards of every task at each checkpoint.

    ``names[g]``: feature names of group ``g`` (None: unnamed), given to a
    learner with ``psi_prior="correspondence"``, whose vocabulary is then
    :func:`shared_vocabulary` of them and ``latent_dim`` its size (unless set).

    Returns ``theta_elirl[c][t]``, ``theta_reopt[c][t]`` (arrays of shape (d_g,)),
    ``observe_seconds`` (T,) and the learner's diagnostics.
    """
    T = len(fits)
    G = max(group_index) + 1
    cross = method != "pergroup"
    named = params.get("psi_prior") == "correspondence"
    if named:
        if names is None:
            raise ValueError(f"{method} needs the groups' feature names")
        vocab = shared_vocabulary(names)
        params = dict({"latent_dim": len(vocab)}, **params, vocabulary=vocab)
    if cross:
        model = CrossDomainELIRL(seed=seed, **params)
    else:
        models = [ELIRL(seed=_child_seed(seed, g), **params) for g in range(G)]
    seen = np.zeros(T, dtype=bool)
    observe_seconds = np.full(T, np.nan)
    theta_elirl: List[List[np.ndarray]] = []
    theta_reopt: List[List[np.ndarray]] = []
    for r, members in enumerate(rounds):
        for t in members:
            f = fits[t]
            t0 = time.perf_counter()
            if cross:
                with warnings.catch_warnings():       # counted: model.unconverged_rounds
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    model.observe(t, f.alpha, f.hessians[hessian], group=group_index[t],
                                  feature_names=names[group_index[t]] if named and names
                                  else None)
            else:
                models[group_index[t]].observe(t, f.alpha, f.hessians[hessian])
            observe_seconds[t] = time.perf_counter() - t0
            seen[t] = True
        if r + 1 not in checkpoints:
            continue
        row_e, row_r = [], []
        for t in range(T):
            f, g = fits[t], group_index[t]
            if cross:
                if g in model.groups:
                    s = model.encode(g, f.alpha, f.hessians[hessian])
                    th_r = model.projection(g) @ (model.L @ s)
                else:                                   # group not seen yet: nothing shared
                    th_r = np.zeros_like(f.alpha)
                th_e = model.theta(t) if seen[t] else th_r
            else:
                m = models[g]
                assert m.L is not None       # every group has a task from round 1 on
                th_r = m.L @ m.encode(f.alpha, f.hessians[hessian])
                th_e = m.theta(t) if seen[t] else th_r
            row_e.append(np.asarray(th_e, dtype=float))
            row_r.append(np.asarray(th_r, dtype=float))
        theta_elirl.append(row_e)
        theta_reopt.append(row_r)
    diag: Dict[str, Any] = {}
    if cross:
        ranks = [int(np.linalg.matrix_rank(model.projection(g), tol=1e-8 * max(
            1e-300, float(np.linalg.norm(model.projection(g), 2))))) for g in model.groups]
        diag = dict(method=method, unconverged_rounds=model.unconverged_rounds,
                    psi_kept=model.psi_kept, n_groups=len(model.groups),
                    psi_rank_mean=float(np.mean(ranks)), psi_rank_max=int(max(ranks)),
                    psi_rank_min=int(min(ranks)))
    return dict(theta_elirl=theta_elirl, theta_reopt=theta_reopt,
                observe_seconds=observe_seconds, diag=diag)


def _evaluate(evaluators: list, thetas: List[List[List[np.ndarray]]],
              policies: Sequence[str]) -> Dict[str, np.ndarray]:
    """EVD of ``thetas[m][c][t]`` → {policy: (M, C, T)}, each distinct reward once per task."""
    M, C, T = len(thetas), len(thetas[0]), len(thetas[0][0])
    out = {p: np.empty((M, C, T)) for p in policies}
    for t, ev in enumerate(evaluators):
        stack = np.stack([thetas[m][c][t] for m in range(M) for c in range(C)])
        uniq, inverse = np.unique(stack, axis=0, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        for p in policies:
            out[p][:, :, t] = ev.evd(uniq, policy=p)[inverse].reshape(M, C)
    return out


def _stats(values: np.ndarray) -> Dict[str, float]:
    values = np.asarray(values, dtype=float).reshape(-1)
    mean, se = mean_se(values)
    return dict(mean=mean, se=se, median=float(np.median(values)))


def _tune(config: CrossDomainConfig, progress: Callable[[str], None]) -> Dict[str, Any]:
    """Choose each lifelong method's hyper-parameters on the tuning task set."""
    tu = config.tuning
    seed = int(tu["seed"])
    tasks, _, gidx = make_groups(tu["groups"], int(tu["tasks_per_group"]), config.n_demos,
                                 config.demo_len, seed, transfer=False)
    fits = fit_tasks(tasks, config.l2, config.maxent_kwargs, progress,
                     seed=_child_seed(seed, 3))
    hessians_for(tasks, fits, config.hessian, config.maxent_kwargs,
                 seed=_child_seed(seed, 5))
    evs = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    order = round_orderings(gidx, 1, seed)[0]
    rounds = [r for r in config.rounds if r <= int(tu["tasks_per_group"])]
    names = [objectworld_feature_names(n, c1) for n, c1 in tu["groups"]]
    maxent = _evaluate(evs, [[[f.alpha for f in fits]]], ("soft",))["soft"].mean()
    out: Dict[str, Any] = {"seed": seed, "groups": [list(g) for g in tu["groups"]],
                           "tasks_per_group": int(tu["tasks_per_group"]),
                           "maxent_tune_soft": float(maxent)}
    for method in LIFELONG:
        grid = tu["grids"][method]
        scores = []
        for point in grid:
            run = _pass(method, point, fits, config.hessian, gidx, order, rounds,
                        _child_seed(seed, 2), names)
            evd = _evaluate(evs, [run["theta_reopt"]], ("soft",))["soft"]
            scores.append(float(evd.mean()))
        best = int(np.argmin(scores))
        out[method] = {"chosen": dict(grid[best]), "tune_soft": scores[best],
                       "scores": [dict(point=dict(p), tune_soft=s)
                                  for p, s in zip(grid, scores)]}
        progress(f"tuning {method}: chose {grid[best]} (tuning soft EVD {scores[best]:.3g}; "
                 f"MaxEnt {maxent:.3g})")
    return out


# ------------------------------------------------------------------- run
def run_crossdomain(config: CrossDomainConfig,
                    progress: Callable[[str], None] = lambda m: None,
                    params: Optional[Dict[str, Dict[str, Any]]] = None
                    ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """
    Run the experiment; returns (summary dict, raw arrays dict).

    Parameters
    ----------
    config : CrossDomainConfig
        The run's definition.
    progress : callable(str)
        Receives progress lines.
    params : dict, optional
        ``{method: {...}}`` learner keywords for every method of ``LIFELONG``; default:
        chosen on the tuning set (``config.tuning``).

    """
    t_total = time.perf_counter()
    tuning = None
    if params is None:
        tuning = _tune(config, progress)
        params = {m: tuning[m]["chosen"] for m in LIFELONG}
    tasks, transfer_tasks, gidx = make_groups(
        config.groups, config.tasks_per_group, config.n_demos, config.demo_len, config.seed,
        config.transfer)
    progress(f"generated {len(tasks)} tasks in {len(config.groups)} groups "
             f"(d_g from {min(t.mdp.n_features for t in tasks)} to "
             f"{max(t.mdp.n_features for t in tasks)})")
    fits = fit_tasks(tasks, config.l2, config.maxent_kwargs, progress,
                     seed=_child_seed(config.seed, 3))
    hessians_for(tasks, fits, config.hessian, config.maxent_kwargs,
                 seed=_child_seed(config.seed, 5))
    instances = {"train": [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]}
    if config.transfer:
        assert transfer_tasks is not None
        instances["transfer"] = [TaskEvaluator(t.mdp, t.theta_true) for t in transfer_tasks]
    orders = round_orderings(gidx, config.n_orderings, config.seed)
    names = [objectworld_feature_names(n, c1) for n, c1 in config.groups]
    C, T = len(config.rounds), len(tasks)
    policies = POLICIES
    raw: Dict[str, np.ndarray] = {
        "group_index": np.asarray(gidx), "fit_seconds": np.array([f.fit_seconds for f in fits]),
        "n_features": np.array([t.mdp.n_features for t in tasks]),
        "orders": np.array([[t for r in o for t in r] for o in orders]),
        "round_of": np.array([[next(i for i, rr in enumerate(o) if t in rr) for t in range(T)]
                              for o in orders])}
    evd: Dict[str, Dict[str, np.ndarray]] = {}
    for inst, evs in instances.items():
        evd[inst] = {p: np.empty((len(METHODS), 2, len(orders), C, T)) for p in policies}
        me = _evaluate(evs, [[[f.alpha for f in fits]]], policies)
        for p in policies:
            evd[inst][p][0] = me[p][0, 0]                  # same for every ordering, round
    progress("evaluated single-task MaxEnt IRL")
    times: Dict[str, List[np.ndarray]] = {m: [] for m in LIFELONG}
    diag: List[Dict[str, Any]] = []
    for o, order in enumerate(orders):
        for mi, method in enumerate(LIFELONG, start=1):
            run = _pass(method, params[method], fits, config.hessian, gidx, order,
                        config.rounds, _child_seed(config.seed, 2, o), names)
            times[method].append(run["observe_seconds"])
            if run["diag"]:
                diag.append(run["diag"])
            for inst, evs in instances.items():
                vals = _evaluate(evs, [run["theta_elirl"], run["theta_reopt"]], policies)
                for p in policies:
                    evd[inst][p][mi, :, o] = vals[p]
            progress(f"ordering {o + 1}/{len(orders)}: {method} trained and evaluated")
    summary = _summarise(config, evd, gidx, tasks, raw, times, params, tuning, diag)
    for inst in evd:
        for p in policies:
            raw[f"evd/{inst}/{p}"] = evd[inst][p]     # (method, elirl|reopt, O, C, T)
    summary["total_seconds"] = time.perf_counter() - t_total
    summary["machine"] = machine_description()
    return summary, raw


def _summarise(config: CrossDomainConfig, evd: Dict[str, Dict[str, np.ndarray]],
               gidx: Sequence[int], tasks: list, raw: Dict[str, np.ndarray],
               times: Dict[str, List[np.ndarray]], params: Dict[str, Dict[str, Any]],
               tuning: Optional[Dict[str, Any]], diag: List[Dict[str, Any]]) -> Dict[str, Any]:
    gi = np.asarray(gidx)
    round_of = raw["round_of"]
    sizes = np.array([config.groups[g][0] for g in gi])
    bands = {"all": np.ones(len(gi), dtype=bool), "n <= 12": sizes <= 12, "n > 12": sizes > 12}
    table: Dict[str, Any] = {}
    for inst, by_pol in evd.items():
        table[inst] = {}
        for p, arr in by_pol.items():
            per_task = arr.mean(axis=2)                  # (method, kind, C, T)
            entry: Dict[str, Any] = {}
            for ci, r in enumerate(config.rounds):
                row: Dict[str, Any] = {}
                for band, sel in bands.items():
                    if not sel.any():
                        continue
                    cell = {"maxent": _stats(per_task[0, 0, ci, sel])}
                    # Tasks already seen at round r (per ordering; pooled over orderings).
                    seen = sel[None, :] & (round_of < r)                  # (O, T)
                    cell["maxent/seen"] = _stats(arr[0, 0, :, ci, :][seen])
                    for mi, m in enumerate(LIFELONG, start=1):
                        for ki, kind in enumerate(("elirl", "elirl_reopt")):
                            cell[f"{m}/{kind}"] = _stats(per_task[mi, ki, ci, sel])
                        cell[f"{m}/seen"] = _stats(arr[mi, 0, :, ci, :][seen])
                        if m != "pergroup":   # paired per task, re-optimised codes
                            cell[f"{m}_minus_pergroup"] = _stats(
                                per_task[mi, 1, ci, sel] - per_task[1, 1, ci, sel])
                            cell[f"{m}_minus_maxent"] = _stats(
                                per_task[mi, 1, ci, sel] - per_task[0, 0, ci, sel])
                    row[band] = cell
                entry[str(r)] = row
            table[inst][p] = entry
    return {
        "name": config.name, "config": config.to_dict(), "params": params,
        "tuning": tuning, "rounds": list(config.rounds),
        "n_tasks": len(tasks), "n_groups": len(config.groups),
        "feature_dims": sorted({int(t.mdp.n_features) for t in tasks}),
        "evd": table,
        "time": {"maxent_fit": _stats(raw["fit_seconds"]),
                 **{f"{m}_update": _stats(np.nanmean(np.stack(v), axis=0))
                    for m, v in times.items()}},
        "crossdomain_diagnostics": diag,
    }


# ---------------------------------------------------------------- report
def _cell(entry: Dict[str, float]) -> str:
    return f"{entry['mean']:.3g} ± {entry['se']:.2g}"


def _by_round(entry: Dict[str, Any]) -> List[Tuple[str, Any]]:
    """Return a table's rows in numeric order of their round (JSON keys are strings)."""
    return sorted(entry.items(), key=lambda kv: int(kv[0]))


def _machine(summary: Dict[str, Any]) -> str:
    """Return the machine the summary's run was on (recorded by the run itself)."""
    return summary.get("machine") or "a machine the summary does not record"


def _targets(summary: Dict[str, Any], method: str = "crossdomain_names") -> List[str]:
    """Rows of the targets of the correspondence method (soft EVD, training layouts)."""
    entry = summary["evd"].get("train", {}).get("soft", {})
    rows = _by_round(entry)
    if not rows or f"{method}_minus_pergroup" not in rows[0][1]["all"]:
        return []
    lines = [f"## Targets: `{method}` (soft EVD, training layouts, all tasks)", "",
             "Paired per task, re-optimised codes; z = mean / standard error. Targets: "
             "better than per-group ELIRL after 1, 2 and 3 tasks per group by more than two "
             "standard errors (z < −2), never worse by more than one later (z <= 1), not "
             "worse than single-task MaxEnt at the end.", "",
             "| tasks seen per group | − pergroup | z | target | − maxent | z |",
             "|---|---|---|---|---|---|"]
    last = rows[-1][0]
    for r, row in rows:
        d, dm = row["all"][f"{method}_minus_pergroup"], row["all"][f"{method}_minus_maxent"]
        z = d["mean"] / d["se"] if d["se"] > 0 else float("nan")
        zm = dm["mean"] / dm["se"] if dm["se"] > 0 else float("nan")
        if int(r) <= 3:
            ok = "met" if z < -2 else "missed"
        else:
            ok = "met" if z <= 1 else "missed"
        if r == last:
            ok += "; vs MaxEnt " + ("met" if dm["mean"] <= 0 or zm <= 1 else "missed")
        lines.append(f"| {r} | {_cell(d)} | {z:.2f} | {ok} | {_cell(dm)} | {zm:.2f} |")
    return lines + [""]


def render_markdown(summary: Dict[str, Any], command: str, notes: str = "") -> str:
    """Render the report's Markdown from a summary."""
    cfg = summary["config"]
    lines = [f"# Cross-domain transfer (spec 5, Appendix C): `{summary['name']}`", "",
             f"Command: `{command}` (`OPENBLAS_NUM_THREADS=1`); total "
             f"{summary['total_seconds']:.0f} s on {_machine(summary)}.", ""]
    if cfg.get("label"):
        lines += [f"**Scale:** {cfg['label']}.", ""]
    groups = ", ".join(f"{n}×{n}/c1={c}" for n, c in cfg["groups"])
    lines += [
        f"{summary['n_groups']} Objectworld groups ({groups}; c2 = 1), "
        f"{cfg['tasks_per_group']} tasks each ({summary['n_tasks']} tasks), "
        f"{cfg['n_demos']} demonstrations of {cfg['demo_len']} steps per task; feature "
        f"dimensions d_g from {min(summary['feature_dims'])} to "
        f"{max(summary['feature_dims'])}. Hessian `{cfg['hessian']}` (per demonstration), "
        f"MaxEnt L2 prior {cfg['l2']:g}. {cfg['n_orderings']} orderings in rounds (round r = "
        "the r-th task of every group); after round r every task is evaluated. *All tasks*: "
        "every task re-encoded against the current basis (`reopt`; seen and unseen tasks "
        "alike). *Seen tasks*: the tasks seen so far with their codes as learned. Mean ± "
        "standard error over tasks (each first averaged over orderings); the difference "
        "columns are paired per task.", "",
        "Methods: " + "; ".join(f"`{m}` = {LABELS[m]}" for m in METHODS) + ".", "",
        "Hyper-parameters (chosen on the tuning set, see below): "
        + "; ".join(f"{m} `{summary['params'][m]}`" for m in LIFELONG) + ".", ""]
    cross = [m for m in LIFELONG if m != "pergroup"]
    lines += _targets(summary)
    for inst, by_pol in summary["evd"].items():
        for p, entry in by_pol.items():
            head = ("| tasks seen per group | " + " | ".join(METHODS) + " | "
                    + " | ".join(f"{m} − pergroup" for m in cross) + " |")
            lines += [f"## EVD ({p}) on the {inst} layouts against tasks seen per group", "",
                      "All tasks (re-optimised codes):", "", head,
                      "|" + "---|" * (1 + len(METHODS) + len(cross))]
            for r, row in _by_round(entry):
                c = row["all"]
                cells = [_cell(c["maxent"])] + [_cell(c[f"{m}/elirl_reopt"]) for m in LIFELONG]
                cells += [_cell(c[f"{m}_minus_pergroup"]) for m in cross]
                lines.append(f"| {r} | " + " | ".join(cells) + " |")
            lines += ["", "Seen tasks only (codes as learned; pooled over orderings):", "",
                      "| tasks seen per group | " + " | ".join(METHODS) + " |",
                      "|" + "---|" * (1 + len(METHODS))]
            for r, row in _by_round(entry):
                c = row["all"]
                lines.append(f"| {r} | " + " | ".join(_cell(c[f"{m}/seen"])
                                                      for m in METHODS) + " |")
            lines.append("")
    lines += ["## By grid size (soft EVD, training layouts, all tasks, re-optimised codes)", "",
              "| tasks seen per group | groups | " + " | ".join(METHODS) + " |",
              "|" + "---|" * (2 + len(METHODS))]
    for r, row in _by_round(summary["evd"]["train"]["soft"]):
        for band in ("n <= 12", "n > 12"):
            if band in row:
                c = row[band]
                cells = [_cell(c["maxent"])] + [_cell(c[f"{m}/elirl_reopt"]) for m in LIFELONG]
                lines.append(f"| {r} | {band} | " + " | ".join(cells) + " |")
    tm = summary["time"]
    lines += ["", "## Time per task", "",
              f"MaxEnt fit (with its exact Hessian): {1e3 * tm['maxent_fit']['mean']:.3g} ms; "
              + "; ".join(f"{m} update {1e3 * tm[f'{m}_update']['mean']:.3g} ms"
                          for m in LIFELONG) + " (mean over tasks).", ""]
    if summary["crossdomain_diagnostics"]:
        lines += ["## Cross-domain diagnostics (end of each ordering)", "",
                  "| method | groups | rank of Psi_g (mean, min, max) | L updates at the sweep "
                  "cap | ridge updates refused (zero Psi) |", "|---|---|---|---|---|"]
        for d in summary["crossdomain_diagnostics"]:
            lines.append(f"| {d['method']} | {d['n_groups']} | {d['psi_rank_mean']:.2f}, "
                         f"{d['psi_rank_min']}, {d['psi_rank_max']} | "
                         f"{d['unconverged_rounds']} | {d['psi_kept']} |")
        lines.append("")
    if summary.get("tuning"):
        tu = summary["tuning"]
        lines += ["## Tuning (separate task set)", "",
                  f"Seed {tu['seed']}, {len(tu['groups'])} groups × {tu['tasks_per_group']} "
                  f"tasks, one ordering; score = mean soft EVD of re-optimised codes over all "
                  f"checkpoints and tasks (MaxEnt on that set: {tu['maxent_tune_soft']:.3g}).",
                  "", "| method | point | tuning soft EVD |", "|---|---|---|"]
        for m in LIFELONG:
            for s in tu[m]["scores"]:
                mark = " **(chosen)**" if s["point"] == tu[m]["chosen"] else ""
                lines.append(f"| {m} | `{s['point']}`{mark} | {s['tune_soft']:.3g} |")
        lines.append("")
    lines += ["Plots: `evd_<instance>_<policy>.png` (all tasks, solid; seen tasks, dotted). "
              "Numbers: `summary.json`; per-task arrays: `raw.npz`.", ""]
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    return "\n".join(lines)


def _plots(summary: Dict[str, Any], out_dir: str) -> List[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [int(r) for r in summary["rounds"]]
    written = []
    for inst, by_pol in summary["evd"].items():
        for p, entry in by_pol.items():
            fig, ax = plt.subplots(figsize=(8, 4.5))
            for m in METHODS:
                for key, ls, suffix in ((f"{m}/elirl_reopt", "-", "all tasks"),
                                        (f"{m}/seen", ":", "seen tasks")):
                    key = "maxent" if key == "maxent/elirl_reopt" else key
                    vals = [entry[str(r)]["all"][key] for r in x]
                    ax.errorbar(x, [v["mean"] for v in vals], yerr=[v["se"] for v in vals],
                                marker="o", capsize=3, ls=ls, color=COLOURS[m],
                                label=f"{LABELS[m]}, {suffix}")
            ax.set_xlabel("tasks seen per group")
            ax.set_ylabel(f"EVD ({p})")
            ax.set_xticks(x)
            ax.set_title(f"{summary['name']}: {inst} layouts")
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
            fig.tight_layout()
            path = os.path.join(out_dir, f"evd_{inst}_{p}.png")
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written


def write_crossdomain_report(summary: Dict[str, Any], raw: Dict[str, np.ndarray], out_dir: str,
                             command: str, notes: str = "", overwrite: bool = False) -> List[str]:
    """Write report.md, summary.json, raw.npz and the plots under ``out_dir``."""
    report = os.path.join(out_dir, "report.md")
    if os.path.exists(report) and not overwrite:
        raise FileExistsError(f"{report} exists; refusing to overwrite (pass --overwrite)")
    os.makedirs(out_dir, exist_ok=True)
    summary = dict(summary, command=command)
    written = _plots(summary, out_dir)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    members: Dict[str, Any] = {k.replace("/", "__"): np.asarray(v) for k, v in raw.items()}
    np.savez_compressed(os.path.join(out_dir, "raw.npz"), **members)
    with open(report, "w") as fh:
        fh.write(render_markdown(summary, command, notes))
    return written + [os.path.join(out_dir, n) for n in ("summary.json", "raw.npz", "report.md")]


def rerender_crossdomain_report(out_dir: str, notes: str = "") -> None:
    """Rewrite report.md and the plots from ``summary.json`` (numbers untouched)."""
    with open(os.path.join(out_dir, "summary.json")) as fh:
        summary = json.load(fh)
    _plots(summary, out_dir)
    with open(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(render_markdown(summary, summary["command"], notes))


def main(quick: bool, out_dir: Optional[str], command: str, progress: Progress,
         seed: Optional[int] = None, notes: str = "", overwrite: bool = False) -> str:
    """Run ``python -m elirl_ros.experiments crossdomain [--quick]``; returns the report path."""
    config = get_crossdomain_config(quick)
    if seed is not None:
        config = dataclasses.replace(config, seed=seed)
    out = out_dir or os.path.join("results", config.name)
    if os.path.exists(os.path.join(out, "report.md")) and not overwrite:
        raise FileExistsError(f"{out}/report.md exists; pass --overwrite to replace it")
    summary, raw = run_crossdomain(config, progress)
    write_crossdomain_report(summary, raw, out, command, notes=notes, overwrite=overwrite)
    progress(f"wrote {out}/report.md")
    return os.path.join(out, "report.md")


# ------------------------------------------------ discrete + continuous (item 4)
#: Learner settings of the mixed study, taken from elsewhere (not tuned on its tasks):
#: the Objectworld cross-domain tuning (seed 1000, ``results/crossdomain``) for the
#: cross-domain learners and a per-group point between that tuning's and the
#: navigation experiment's (k = 4, mu = 0.1, lam = 0.1).
MIXED_PARAMS: Dict[str, Dict[str, Any]] = {
    "pergroup": dict(k=5, mu=0.1, lam=0.1),
    "crossdomain": dict(k=5, latent_dim=5, mu=0.1, psi_ridge=1e-2, basis_ridge=1e-3),
    "crossdomain_psi0": dict(k=5, latent_dim=10, mu=0.1, psi_ridge=1e-2, basis_ridge=1e-3,
                             psi_prior="initial"),
    # the grid group is named (its vocabulary: latent_dim 29), the navigation group not
    # (random Psi0_g centre, as crossdomain_psi0); psi_ridge 0.01 (crossdomain_psi0's)
    # rather than the Objectworld tuning's 0.1, chosen on development seed 3: with 0.1
    # the unnamed navigation group was worse by 8 +- 2.5 after ten tasks, with 0.01 level
    "crossdomain_names": dict(k=5, mu=0.1, psi_ridge=1e-2, basis_ridge=1e-3,
                              psi_prior="correspondence", young_tasks=0),
}


def run_mixed(quick: bool = False, seed: int = 0,
              progress: Callable[[str], None] = lambda m: None) -> Dict[str, Any]:
    """
    One discrete and one continuous group behind one L (issue 10 item 4).

    Group ``grid``: Objectworld 8 x 8, c1 = 3, c2 = 1 (d = 29), 4 demonstrations of 16
    steps, MaxEnt IRL with the covariance Hessian. Group ``nav``: the navigation domain
    (spec 6.4, ``NavigationConfig(n_demos=2, noise=0.1, n_eval_starts=3)``, d = 17),
    AME-IRL with the covariance Hessian. Rounds as in :func:`run_crossdomain`; every
    task re-encoded against the current basis and evaluated by its own EVD (soft EVD
    on the training layout; the navigation experiment's continuous EVD).

    Returns
    -------
    dict
        ``rounds``, and per group and method the mean ± standard error EVD at each
        round (``evd``) and the paired difference to per-group ELIRL (``diff``).

    """
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    from elirl_ros.domains.objectworld import objectworld_tasks
    from elirl_ros.experiments.navigation import _Evaluator, fit_all

    n = 4 if quick else 10
    rounds = (1, 2, 4) if quick else (1, 2, 3, 5, 10)
    n_orderings = 1 if quick else 5
    t0 = time.perf_counter()
    grid = objectworld_tasks(n, size=8, n_outer=3, n_inner=1, n_demos=4, demo_len=16,
                             seed=_child_seed(seed, 31))
    nav_cfg = NavigationConfig(n_demos=2, noise=0.1, n_eval_starts=3)
    nav, _ = navigation_tasks(n, nav_cfg, seed=_child_seed(seed, 32))
    fits = fit_tasks(grid, 1e-2, {"tol": 1e-5, "max_iter": 500}, seed=_child_seed(seed, 3))
    hessians_for(grid, fits, "covariance", seed=_child_seed(seed, 5))
    fits += fit_all(nav, ["covariance"], 1e-2, 0.5)
    progress(f"mixed: fitted {n} Objectworld and {n} navigation tasks")
    gidx = [0] * n + [1] * n
    grid_evs = [TaskEvaluator(t.mdp, t.theta_true) for t in grid]
    nav_ev = _Evaluator(nav, nav_cfg, seed=_child_seed(seed, 33))

    def evd(t: int, theta: np.ndarray) -> float:
        if t < n:
            return float(grid_evs[t].evd(theta[None], policy="soft")[0])
        return nav_ev.evd(t - n, theta)

    single = np.array([evd(t, f.alpha) for t, f in enumerate(fits)])
    orders = round_orderings(gidx, n_orderings, seed)
    vals: Dict[str, np.ndarray] = {m: np.empty((n_orderings, len(rounds), 2 * n))
                                   for m in LIFELONG}
    for o, order in enumerate(orders):
        for m in LIFELONG:
            run = _pass(m, MIXED_PARAMS[m], fits, "covariance", gidx, order, rounds,
                        _child_seed(seed, 2, o), [objectworld_feature_names(8, 3), None])
            for c in range(len(rounds)):
                vals[m][o, c] = [evd(t, run["theta_reopt"][c][t]) for t in range(2 * n)]
        progress(f"mixed: ordering {o + 1}/{n_orderings} done")
    out: Dict[str, Any] = {"rounds": list(rounds), "n_tasks_per_group": n,
                           "n_orderings": n_orderings, "params": MIXED_PARAMS, "groups": {}}
    for g, name in enumerate(("grid", "nav")):
        sel = slice(g * n, (g + 1) * n)
        entry: Dict[str, Any] = {"single": _stats(single[sel]), "evd": {}, "diff": {}}
        for m in LIFELONG:
            per_task = vals[m][:, :, sel].mean(axis=0)              # (C, n)
            entry["evd"][m] = [_stats(per_task[c]) for c in range(len(rounds))]
            if m != "pergroup":
                base = vals["pergroup"][:, :, sel].mean(axis=0)
                entry["diff"][m] = [_stats(per_task[c] - base[c]) for c in range(len(rounds))]
        out["groups"][name] = entry
    out["total_seconds"] = time.perf_counter() - t0
    out["machine"] = machine_description()
    return out


def render_mixed(mixed: Dict[str, Any], command: str, notes: str = "") -> str:
    """Render the mixed study's Markdown."""
    lines = ["# Discrete and continuous groups behind one L (issue 10 item 4)", "",
             f"Command: `{command}` (`OPENBLAS_NUM_THREADS=1`); total "
             f"{mixed['total_seconds']:.0f} s on {_machine(mixed)}.", "",
             f"Group `grid`: {mixed['n_tasks_per_group']} Objectworld 8×8 tasks (c1 = 3, "
             "c2 = 1, d = 29, 4 demonstrations of 16 steps; MaxEnt IRL, covariance Hessian; "
             "soft EVD). Group `nav`: "
             f"{mixed['n_tasks_per_group']} navigation tasks (spec 6.4, d = 17, 2 "
             "demonstrations; AME-IRL, covariance Hessian; continuous EVD from 3 held-out "
             f"starts). {mixed['n_orderings']} orderings in rounds (one task of each group per "
             "round); after each round every task is re-encoded against the current basis. "
             "`single` = the single-task learner of the kind (MaxEnt IRL or AME-IRL). "
             "Mean ± standard error over tasks; differences paired per task.", "",
             "Learner settings (taken from `results/crossdomain/`'s tuning and the navigation "
             "experiment, not tuned on these tasks): "
             + "; ".join(f"{m} `{p}`" for m, p in mixed["params"].items()) + ".", ""]
    cross = [m for m in LIFELONG if m != "pergroup"]
    for name, entry in mixed["groups"].items():
        lines += [f"## Group `{name}` (single-task EVD {_cell(entry['single'])})", "",
                  "| tasks seen per group | " + " | ".join(LIFELONG) + " | "
                  + " | ".join(f"{m} − pergroup" for m in cross) + " |",
                  "|" + "---|" * (1 + len(LIFELONG) + len(cross))]
        for c, r in enumerate(mixed["rounds"]):
            cells = [_cell(entry["evd"][m][c]) for m in LIFELONG]
            cells += [_cell(entry["diff"][m][c]) for m in cross]
            lines.append(f"| {r} | " + " | ".join(cells) + " |")
        lines.append("")
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    return "\n".join(lines)


def mixed_main(quick: bool, out_dir: Optional[str], command: str, progress: Progress,
               seed: Optional[int] = None, notes: str = "", overwrite: bool = False) -> str:
    """Run the mixed study; write ``report.md`` and ``summary.json``; return the report path."""
    out = out_dir or os.path.join("results", "crossdomain_mixed_quick" if quick
                                  else "crossdomain_mixed")
    report = os.path.join(out, "report.md")
    if os.path.exists(report) and not overwrite:
        raise FileExistsError(f"{report} exists; pass --overwrite to replace it")
    mixed = run_mixed(quick, seed=0 if seed is None else seed, progress=progress)
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "summary.json"), dict(mixed, command=command))
    with open(report, "w") as fh:
        fh.write(render_mixed(mixed, command, notes))
    return report


def rerender_mixed_report(out_dir: str, notes: str = "") -> None:
    """Rewrite the mixed study's report.md from its ``summary.json`` (numbers untouched)."""
    with open(os.path.join(out_dir, "summary.json")) as fh:
        mixed = json.load(fh)
    with open(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(render_mixed(mixed, mixed["command"], notes))
