"""
A confirmatory protocol for few-demonstration transfer, and selection without ground truth.

Why: a method designed by looking at evaluation results (the variants study's
checks reported on its evaluation seeds before its design was chosen) is
optimistic on those seeds; its numbers do not have to travel. Here:

* **Development** (``dev``): any seeds and regimes, as often as wanted, to design
  methods. Nothing a report or the README claims comes from it.
* **Confirmatory** (``confirm``): a plan (:data:`PLAN_FILE`, committed before the
  run) fixes fresh seeds (never used by a design step) and generator variants
  (object density, number of colours, which features carry reward and how many,
  demonstration length, discount). Each *method version* (:data:`METHOD_VERSION`)
  runs on it once: the run refuses to start if that version's result exists.
  The report gives mean ± standard error over tasks and paired differences
  against single-task MaxEnt IRL.

Method versions (:data:`VERSIONS`): version 1 (plan 1, ``results/confirmatory``) runs
the methods below; version 2 (plan 2, ``results/confirmatory_2``; designed on plan 1's
results) runs ``maxent`` and the shared supports ``support`` and ``support-r16``
(:data:`SELECT_GRID`'s last entry) only; version 3 (plan 3, ``results/confirmatory_3``;
designed on plans 1 and 2 and the development study
:mod:`elirl_ros.experiments.support_selection`) runs ``maxent``, ``support-r16`` and
the soft shared support ``soft-support`` (:data:`SOFT_SUPPORT`); plan 4
(``results/confirmatory_4``) reruns version 3 unchanged on a fresh seed, and
:func:`pool` puts the runs of one version together (``results/confirmatory_v3_pooled``).
Each run's report has a plot (:func:`plot`); :func:`rerender` redraws both from the
stored result.

Methods of version 1 (all on the same fits, orderings and tasks):

* ``maxent``: single-task MaxEnt IRL, ``theta_t = alpha_t``;
* ``paper``: ELIRL with the learner's default settings (k = 5, mu = 1,
  lam = 0.01, covariance Hessian), rewards re-encoded against the final L;
* ``support``: the shared support the README recommended before this protocol
  (``rho = 3``, ``support_size = 8``, k = 5, mu = 1, lam = 0.01);
* ``select``: :class:`elirl_ros.core.selection.PrequentialSelector` over
  :data:`SELECT_GRID` (paper and shared-support configurations) and the task's own
  fit (single-task MaxEnt), serving the configuration with the lowest prequential
  held-out NLL; uses no true reward;
* ``select-fallback``: the same with the per-task fallback (a task whose held-out
  demonstrations its own fit predicted better keeps it): a diagnostic, since on
  development data the per-task held-out likelihood did not predict the per-task
  EVD (it made ``select`` worse at 16×16 and 8×8 with 2 demonstrations);
* ``grid:<name>``: each candidate alone (what an oracle that knew the true
  rewards would pick from; not a method).

EVD (spec 6.5, soft and greedy) on the training layouts, all tasks training L.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.lifelong import LifelongModel, TaskData
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.mdp import TabularMDP
from elirl_ros.core.selection import (DEFAULT_GRID, OWN, PrequentialSelector, Setting,
                                      held_out_folds)
from elirl_ros.domains import objectworld as ow
from elirl_ros.domains.common import Task, slip_transitions, soft_optimal_demos, task_rngs
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import _child_seed, _silent, evaluate_tasks, mean_se
from elirl_ros.experiments.report import machine_description

__all__ = ["Regime", "PLAN_FILE", "METHOD_VERSION", "VERSIONS", "MethodVersion",
           "SELECT_GRID", "FIXED", "SOFT_SUPPORT",
           "variant_task", "variant_tasks", "base_learners", "run_regime", "load_plan",
           "plan_regimes", "run_plan", "write_result", "render", "plot", "rerender",
           "ratio_table", "Ratios", "pool", "write_pooled", "PLOT_FILE"]

PLAN_FILE = os.path.join("results", "confirmatory", "plan.json")
L2 = 1e-2
MAXENT_TOL, MAXENT_MAX_ITER = 1e-5, 500
HESSIAN = "covariance"
POLICIES = ("soft", "greedy")
PLOT_FILE = "evd_ratio.png"
#: where a report's hand-written part starts; :func:`rerender` keeps it
FINDINGS = "## Findings"


#: fixed comparison methods (the learner's defaults, the earlier recommendation)
FIXED = (Setting("paper", 5, 1.0, 0.01), Setting("support", 5, 1.0, 0.01, 3.0, 8))
#: the selection's candidates (designed on development data only)
SELECT_GRID = DEFAULT_GRID


@dataclasses.dataclass(frozen=True)
class MethodVersion:
    """
    What one method version runs: fixed settings, and the selection or not.

    Attributes
    ----------
    fixed : tuple of Setting
        Methods run as they are (``L s`` re-encoded, or the support refit).
    select : bool
        Also run :data:`SELECT_GRID` side by side with the selection (``select``,
        ``select-fallback`` and ``grid:NAME``).
    designed_on : tuple of str
        sha256 of the plans whose results informed this version's design: it may
        not run on them (they are its development data).
    about : str
        What changed and why.

    """

    fixed: Tuple[Setting, ...]
    select: bool
    designed_on: Tuple[str, ...] = ()
    about: str = ""


#: plan 1 (``results/confirmatory/plan.json``, seed 48213)
PLAN_1_SHA256 = "b81d70b6e6af864d73e81c8aa877e5ded88436e6ddac941c81083823ade521cb"
VERSIONS: Dict[str, MethodVersion] = {
    "1": MethodVersion(FIXED, True, (), "the selection over SELECT_GRID, designed on "
                       "development seeds 0 and 1"),
    "2": MethodVersion(
        (Setting("support", 5, 1.0, 0.01, 3.0, 8), SELECT_GRID[-1]), False, (PLAN_1_SHA256,),
        "the shared support with k = 10, mu = 0.1, rho = 10, r = 16 as a fixed method: on "
        "plan 1 (its design data) it was the only configuration never worse than MaxEnt "
        "by more than one s.e.; the selection is not rerun (plan 1 confirmed it fails)"),
}
#: plan 2 (``results/confirmatory_2/plan.json``, seed 61729)
PLAN_2_SHA256 = "e8ebff279074707a74498df8ec0b281df098ec493e8e1e2540b935ffbd455b11"
#: method version 3's method: the soft shared support
SOFT_SUPPORT = Setting("soft-support", 10, 0.1, 0.01, 10.0, 16, 3.0)
VERSIONS["3"] = MethodVersion(
    (SELECT_GRID[-1], SOFT_SUPPORT), False, (PLAN_1_SHA256, PLAN_2_SHA256),
    "the soft shared support (soft-support: k = 10, mu = 0.1, rho = 10, every feature refitted "
    "with l2 = 0.01 on the 16 largest rows of L and the prior weight 3 outside them), designed "
    "on the development study results/support_selection (seeds 101, 102: mean 0.88x MaxEnt's "
    "soft EVD, worst task set 1.33x, against 0.91x and 1.55x for the hard support) and on plans "
    "1 and 2; support-r16 (version 2's method) beside it")
#: plans 3 and 4 (``results/confirmatory_3/``, ``_4/``: seeds 73958, 61803)
PLAN_3_SHA256 = "6e956de96a508f0c016f550b92c8c99ba5dcbd62ca4fc366e9578c2c00c7a006"
PLAN_4_SHA256 = "36d0facfbc05715218e637e93641c06557105b5b355ee52781a72ee6a31442dc"
#: method version 4's method: the soft support ranked by the fits' evidence
EVIDENCE_SUPPORT = Setting("evidence-r12", 10, 0.1, 0.01, 10.0, 12, 3.0, "evidence")
VERSIONS["4"] = MethodVersion(
    (SOFT_SUPPORT, EVIDENCE_SUPPORT), False,
    (PLAN_1_SHA256, PLAN_2_SHA256, PLAN_3_SHA256, PLAN_4_SHA256),
    "the evidence support (evidence-r12: the soft support of version 3, prior weight 3 "
    "outside, on the 12 features with the largest summed Wald statistic "
    "alpha_tj^2 / [(H_t + l2 I)^-1]_jj of the tasks' own fits instead of the 16 largest rows "
    "of L), designed on development seeds 101-104 (results/evidence_support: at 16x16 with 2 "
    "demos a support of the rewarded features alone gives 0.33-0.48x MaxEnt's soft EVD, L's "
    "rows 0.69-0.74x, the evidence 0.57-0.76x; over 12 regimes on seeds 101, 102 the 12 "
    "features were never above 1.02x, the 8 features up to 1.47x); soft-support (version 3's "
    "method) beside it")
#: the current version (bump when a method's code or settings change; each runs once
#: per plan)
METHOD_VERSION = "4"


@dataclasses.dataclass(frozen=True)
class Regime:
    """
    One Objectworld generator variant (spec 6.1 with its constants made parameters).

    Parameters
    ----------
    name : str
        Label (unique in a plan).
    size, n_demos, n_tasks : int
        Grid side, demonstrations per task, tasks per set.
    n_outer, n_inner : int
        Outer (reward-carrying) and inner (distractor) colours.
    placement : float
        Probability that a placement round puts an object in an empty cell
        (object density; spec 6.1: 0.05).
    reward_delta : int
        Distance threshold of the features that carry reward (spec 6.1: 3).
    n_reward : (int, int)
        The number of rewarded outer colours is uniform on this closed range,
        capped at ``n_outer`` (spec 6.1: 2..4).
    demo_len : int
        Steps per demonstration (spec 6.1: 16).
    discount : float
        gamma (spec 6.1: 0.9).

    """

    name: str
    size: int
    n_demos: int
    n_tasks: int
    n_outer: int = 5
    n_inner: int = 2
    placement: float = ow.PLACEMENT_PROB
    reward_delta: int = ow.REWARD_DELTA
    n_reward: Tuple[int, int] = (2, 4)
    demo_len: int = 16
    discount: float = ow.DISCOUNT

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_reward", tuple(int(v) for v in self.n_reward))
        if not (1 <= self.n_reward[0] <= self.n_reward[1]):
            raise ValueError(f"n_reward must be (low, high) with 1 <= low <= high; got "
                             f"{self.n_reward}")
        if not (0 < self.placement < 1):
            raise ValueError(f"placement must be in (0, 1); got {self.placement}")
        if not (1 <= self.reward_delta < self.size):
            raise ValueError(f"reward_delta must be in [1, size); got {self.reward_delta}")
        if not (0 < self.discount < 1):
            raise ValueError(f"discount must be in (0, 1); got {self.discount}")
        if min(self.size, self.n_demos, self.n_tasks, self.n_outer, self.n_inner,
               self.demo_len) < 1:
            raise ValueError(f"regime {self.name!r}: sizes and counts must be >= 1")

    def to_dict(self) -> Dict[str, Any]:
        out = dataclasses.asdict(self)
        out["n_reward"] = list(self.n_reward)
        return out


def variant_task(task_id: str, rng: Any, regime: Regime) -> Task:
    """
    One task of a generator variant: a new layout, reward and demonstrations.

    Returns
    -------
    Task
        ``theta_true`` non-zero only on the ``reward_delta`` features of the
        rewarded outer colours, weights ``5 (3u - 2)`` (spec 6.1).

    """
    rng = np.random.default_rng(rng)
    r = regime
    outer, inner = ow.objectworld_layout(r.size, r.n_outer, r.n_inner, rng, r.placement)
    m = min(int(rng.integers(r.n_reward[0], r.n_reward[1] + 1)), r.n_outer)
    chosen = rng.choice(r.n_outer, size=m, replace=False)
    weights = np.zeros(r.n_outer)
    weights[chosen] = ow.R_SCALE * (3.0 * rng.random(m) - 2.0)
    features = ow.objectworld_features(outer, inner, r.size, r.n_outer, r.n_inner)
    n_colours = r.n_outer + r.n_inner
    theta = np.zeros(features.shape[1])
    theta[[ow.feature_index(c, r.reward_delta, n_colours) for c in range(r.n_outer)]] = weights
    P = slip_transitions(ow.grid_successors(r.size), ow.P_INTENDED)
    mdp = TabularMDP(P, features, discount=r.discount)
    demos = soft_optimal_demos(mdp, theta, r.n_demos, r.demo_len, rng)
    meta = dict(domain="objectworld", regime=r.name, weights=weights)
    return Task(task_id, mdp, theta, tuple(demos), meta)


def variant_tasks(regime: Regime, seed: int) -> List[Task]:
    """``regime.n_tasks`` tasks, each from its own generator spawned from ``seed``."""
    return [variant_task(f"{regime.name}-{i:03d}", rng, regime)
            for i, rng in enumerate(task_rngs(seed, regime.n_tasks))]


def _final_theta(model: LifelongModel, setting: Setting, task_id: str, fit: Any,
                 data: TaskData) -> np.ndarray:
    """Return the setting's reward of a task against the final L (re-optimised or refit)."""
    if setting.support:
        return np.asarray(model.theta(task_id, data), dtype=float)
    L = model.L
    assert L is not None
    return np.asarray(L @ model.encode(task_id, fit, data), dtype=float)


def base_learners(seed: int) -> Tuple[MaxEntIRL, MaxEntIRL]:
    """
    Return the task set's MaxEnt IRL learners: the fits' (covariance Hessian) and the refits'.

    Both ``l2 = L2``; the refit learner (identity Hessian, used where only ``alpha``
    matters: the shared support's refits) is ``TaskData.base_learner``.
    """
    return (MaxEntIRL(hessian=HESSIAN, l2=L2, seed=_child_seed(seed, 3),
                      tol=MAXENT_TOL, max_iter=MAXENT_MAX_ITER),
            MaxEntIRL(hessian="identity", l2=L2, seed=_child_seed(seed, 29),
                      tol=MAXENT_TOL, max_iter=MAXENT_MAX_ITER))


def run_regime(regime: Regime, seed: int, n_orderings: int,
               progress: Callable[[str], None] = _silent,
               version: str = METHOD_VERSION) -> Dict[str, Any]:
    """
    Every method of a version (:data:`VERSIONS`) on one task set of a regime.

    Returns
    -------
    dict with
        ``evd`` : dict method -> policy -> ndarray of shape (n_orderings, T)
        ``served`` : list (per ordering) of the selector's summaries
        ``seconds`` : dict of wall-clock totals (fits, folds, ELIRL, evaluation)

    """
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit_learner = base_learners(seed)
    spec = VERSIONS[version]
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    t_fit = time.perf_counter() - t0
    folds = [held_out_folds(learner, t.mdp, t.demos) if spec.select else () for t in tasks]
    t_folds = time.perf_counter() - t0 - t_fit
    progress(f"{regime.name} seed {seed}: {len(tasks)} fits {t_fit:.1f} s, folds "
             f"{t_folds:.1f} s")
    data = [TaskData(task=t.mdp, demos=t.demos, base_learner=refit_learner) for t in tasks]
    ids = [t.task_id for t in tasks]
    T = len(tasks)
    methods = ["maxent", *(s.name for s in spec.fixed)]
    if spec.select:
        methods += ["select", "select-fallback", *(f"grid:{s.name}" for s in SELECT_GRID)]
    thetas = {m: np.zeros((n_orderings, T, tasks[0].mdp.n_features)) for m in methods}
    served = []
    t1 = time.perf_counter()
    for o in range(n_orderings):
        order = np.random.default_rng(_child_seed(seed, 17, o)).permutation(T)
        elirl_seed = _child_seed(seed, 2, o)
        thetas["maxent"][o] = np.stack([f.alpha for f in fits])
        if not spec.select:
            for setting in spec.fixed:
                model = setting.model(elirl_seed)
                for t in order:
                    model.observe(ids[t], fits[t], data[t])
                thetas[setting.name][o] = np.stack([
                    _final_theta(model, setting, ids[u], fits[u], data[u]) for u in range(T)])
            progress(f"{regime.name} seed {seed} ordering {o + 1}/{n_orderings}")
            continue
        cands = {s.name: s.candidate(elirl_seed) for s in SELECT_GRID}
        selector = PrequentialSelector(cands, fallback=True)   # falls_back() read below
        for t in order:
            selector.observe(ids[t], fits[t], data[t], folds[t])
        by_name = {s.name: s for s in SELECT_GRID}
        finals = {}
        for name, cand in cands.items():
            finals[name] = np.stack([_final_theta(cand.model, by_name[name], ids[u], fits[u],
                                                  data[u]) for u in range(T)])
        for setting in spec.fixed:
            thetas[setting.name][o] = finals[setting.name]
        for name in cands:
            thetas[f"grid:{name}"][o] = finals[name]
        serving = selector.serving
        for u in range(T):
            own = np.asarray(fits[u].alpha, dtype=float)
            shared = own if serving == OWN else finals[serving][u]
            thetas["select"][o, u] = shared
            thetas["select-fallback"][o, u] = own if selector.falls_back(ids[u]) else shared
        summary = selector.summary()
        served.append(summary)
        progress(f"{regime.name} seed {seed} ordering {o + 1}/{n_orderings}: serving "
                 f"{serving} ({summary['n_fallbacks']}/{T} tasks keep their own fit)")
    t_elirl = time.perf_counter() - t1
    evaluators = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    t2 = time.perf_counter()
    evd = {m: evaluate_tasks(evaluators, thetas[m], POLICIES) for m in methods}
    t_eval = time.perf_counter() - t2
    return dict(evd={m: {p: np.asarray(v[p]) for p in POLICIES} for m, v in evd.items()},
                served=served, seconds=dict(fits=t_fit, folds=t_folds, elirl=t_elirl,
                                            evaluation=t_eval))


# ---------------------------------------------------------------------- #
# plans, runs, reports
def plan_regimes(plan: Dict[str, Any]) -> List[Regime]:
    """Return the plan's regimes."""
    return [Regime(**r) for r in plan["regimes"]]


def load_plan(path: str = PLAN_FILE) -> Dict[str, Any]:
    """Read a plan (JSON: ``seeds``, ``n_orderings``, ``regimes``); adds its ``sha256``."""
    with open(path, "rb") as fh:
        raw = fh.read()
    plan: Dict[str, Any] = json.loads(raw)
    for key in ("seeds", "n_orderings", "regimes", "stage"):
        if key not in plan:
            raise ValueError(f"plan {path} has no {key!r}")
    plan["sha256"] = hashlib.sha256(raw).hexdigest()
    plan["path"] = path
    plan_regimes(plan)   # validates
    return plan


def run_plan(plan: Dict[str, Any], out_dir: str, *, command: str = "",
             progress: Callable[[str], None] = _silent, overwrite: bool = False,
             only: Optional[Sequence[str]] = None, version: str = METHOD_VERSION) -> str:
    """
    Run every method on every regime and seed of a plan; write JSON + Markdown.

    A confirmatory plan (``stage == "confirm"``) runs once per method version
    (:data:`VERSIONS`): an existing result refuses the run (``overwrite`` is
    refused too: bump the version instead), and so does a plan the version was
    designed on. A development plan can be rerun.

    Returns
    -------
    str
        Path of the written report.

    """
    if version not in VERSIONS:
        raise ValueError(f"unknown method version {version!r}; known: {sorted(VERSIONS)}")
    spec = VERSIONS[version]
    if plan["stage"] == "confirm" and plan["sha256"] in spec.designed_on:
        raise ValueError(f"method version {version} was designed on this plan's results "
                         "(its development data); confirm it on a fresh plan")
    os.makedirs(out_dir, exist_ok=True)
    result_path = os.path.join(out_dir, f"result-v{version}.json")
    if os.path.exists(result_path):
        if plan["stage"] == "confirm":
            raise FileExistsError(
                f"{result_path} exists: a confirmatory plan runs once per method version "
                f"(bump METHOD_VERSION in {__name__} after changing a method)")
        if not overwrite:
            raise FileExistsError(f"{result_path} exists; pass --overwrite to replace it")
    regimes = plan_regimes(plan)
    if only:
        unknown = sorted(set(only) - {r.name for r in regimes})
        if unknown:
            raise ValueError(f"unknown regime(s) {unknown}")
        if plan["stage"] == "confirm":
            raise ValueError("a confirmatory plan runs whole (no regime subset)")
        regimes = [r for r in regimes if r.name in only]
    rows = []
    started = time.perf_counter()
    for regime in regimes:
        per_seed = [run_regime(regime, int(seed), int(plan["n_orderings"]), progress, version)
                    for seed in plan["seeds"]]
        evd = {m: {p: np.concatenate([r["evd"][m][p] for r in per_seed], axis=1).tolist()
                   for p in POLICIES} for m in per_seed[0]["evd"]}
        rows.append(dict(regime=regime.to_dict(), evd=evd,
                         served=[s for r in per_seed for s in r["served"]],
                         seconds={k: sum(r["seconds"][k] for r in per_seed)
                                  for k in per_seed[0]["seconds"]}))
        progress(f"{regime.name} done ({time.perf_counter() - started:.0f} s)")
    result = dict(plan=plan, method_version=version, about=spec.about, command=command,
                  machine=machine_description(), seconds=time.perf_counter() - started,
                  select_grid=[dataclasses.asdict(s) for s in SELECT_GRID] if spec.select
                  else [], fixed=[dataclasses.asdict(s) for s in spec.fixed], rows=rows)
    report = write_result(result_path, result, render(result))
    plot(result, os.path.join(out_dir, PLOT_FILE))
    return report


def write_result(result_path: str, result: Dict[str, Any], markdown: str) -> str:
    """Write ``result`` (JSON) to ``result_path`` and ``markdown`` to ``report.md`` beside it."""
    with open(result_path, "w") as fh:
        json.dump(result, fh, indent=1)
    report = os.path.join(os.path.dirname(result_path), "report.md")
    with open(report, "w") as fh:
        fh.write(markdown)
    return report


def _paired(values: np.ndarray, base: np.ndarray) -> Tuple[float, float]:
    """Mean ± SE over tasks of the ordering-averaged difference (values − base)."""
    diff = np.asarray(values).mean(axis=0) - np.asarray(base).mean(axis=0)
    mean, se = mean_se(diff)
    return float(mean), float(se)


def _verdict(mean: float, se: float) -> str:
    if mean < -2 * se:
        return "better"
    if mean > se:
        return "**worse**"
    return "same"


def _primary(result: Dict[str, Any]) -> List[str]:
    """Return the methods of a report's first table (and of its plot), ``maxent`` first."""
    methods = list(result["rows"][0]["evd"])
    return [m for m in methods if m in ("maxent", "paper", "support", "select")
            or not result["select_grid"]]


class Ratios(NamedTuple):
    """One method against MaxEnt under one policy, each field of shape (n_regimes,)."""

    ratio: np.ndarray     #: mean EVD over MaxEnt's mean EVD (NaN where that mean is 0)
    err: np.ndarray       #: ``diff_se`` over ``|MaxEnt's mean|`` (NaN where it is 0)
    diff: np.ndarray      #: mean over tasks of the paired difference (:func:`_paired`)
    diff_se: np.ndarray   #: its standard error
    verdict: np.ndarray   #: ``"better"``, ``"same"`` or ``"**worse**"`` (:func:`_verdict`)


def ratio_table(result: Dict[str, Any], policy: str) -> Dict[str, Ratios]:
    """
    Return, per method but MaxEnt, its :class:`Ratios` to MaxEnt under ``policy``.

    What the report's cells (:func:`render`) and the plot (:func:`plot`) show: the
    mean EVD over tasks (each averaged over its orderings) over MaxEnt's, and
    the paired difference per task with its standard error and verdict.
    """
    out = {}
    for method in result["rows"][0]["evd"]:
        if method == "maxent":
            continue
        cols: List[List[Any]] = [[], [], [], [], []]
        for row in result["rows"]:
            base = np.asarray(row["evd"]["maxent"][policy], dtype=float)
            vals = np.asarray(row["evd"][method][policy], dtype=float)
            scale = float(base.mean())
            mean, _ = mean_se(vals.mean(axis=0))
            dm, ds = _paired(vals, base)
            for col, value in zip(cols, (mean / scale if scale else float("nan"),
                                         ds / abs(scale) if scale else float("nan"),
                                         dm, ds, _verdict(dm, ds))):
                col.append(value)
        out[method] = Ratios(*(np.asarray(col) for col in cols))
    return out


def plot(result: Dict[str, Any], path: str) -> str:
    """
    Draw the run's mean EVD ratios to MaxEnt's, per regime and policy; save a PNG at ``path``.

    One panel per policy (soft, greedy); per regime one bar per method of the
    report's first table (MaxEnt excluded): ``mean EVD / MaxEnt's mean EVD``, the
    error bar the paired standard error of the per-task difference (ordering
    averaged, :func:`_paired`) over MaxEnt's mean, a star where the method is
    *better* and a cross where it is *worse* (:func:`_verdict`).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    methods = [m for m in _primary(result) if m != "maxent"]
    names = [row["regime"]["name"] for row in rows]
    x = np.arange(len(names))
    width = 0.8 / max(len(methods), 1)
    fig, axes = plt.subplots(len(POLICIES), 1, figsize=(max(8.0, 0.6 * len(names)), 7.5),
                             sharex=True)
    plan = result["plan"]
    source = (f"pooled plans {', '.join(p['sha256'][:12] for p in result['pooled_from'])}"
              if result.get("pooled_from") else f"{plan['stage']} plan {plan['sha256'][:12]}")
    for ax, policy in zip(np.atleast_1d(axes), POLICIES):
        table = ratio_table(result, policy)
        for i, method in enumerate(methods):
            ratio, err, verdict = table[method].ratio, table[method].err, table[method].verdict
            offset = (i - (len(methods) - 1) / 2) * width
            ax.bar(x + offset, ratio, width, yerr=err, capsize=2, label=method)
            top = ratio + np.nan_to_num(err) + 0.04
            for mark, marker, colour in (("better", "*", "k"), ("**worse**", "x", "tab:red")):
                at = np.flatnonzero(verdict == mark)
                if at.size:
                    ax.plot(x[at] + offset, top[at], ls="none", marker=marker, color=colour,
                            ms=6)
        ax.axhline(1.0, color="k", lw=1)
        ax.axhline(0.7, color="grey", lw=1, ls="--")
        ax.set_ylabel(f"{policy} EVD / MaxEnt's", fontsize=8)
        ax.set_title(f"{policy} EVD ratio to single-task MaxEnt IRL ({source}, seeds "
                     f"{plan['seeds']}, method version {result['method_version']}; star: "
                     "better, cross: worse)", fontsize=9)
    last = np.atleast_1d(axes)[-1]
    last.set_xticks(x)
    last.set_xticklabels(names, rotation=35, ha="right", fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=8, ncol=max(len(methods), 1))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def pool(out_dirs: Sequence[str], command: str = "") -> Dict[str, Any]:
    """
    Return the runs of one method version on several confirmatory plans as one result.

    Each of ``out_dirs`` holds one stored result (:func:`rerender`'s rule). Their
    regimes (names and settings, in order), methods and orderings must agree, and
    every plan must be a confirmatory one; the EVDs (orderings, tasks) of each
    regime are concatenated over tasks, like a plan's seeds (:func:`run_plan`).
    The result renders and plots as a run does, and says where it came from
    (``pooled_from``).

    Raises
    ------
    ValueError
        Fewer than two runs, runs that disagree, or a development run.

    """
    results = [_load_result(out) for out in out_dirs]
    if len(results) < 2:
        raise ValueError("pooling needs the results of at least two runs")
    first = results[0]
    for out, res in zip(out_dirs, results):
        if res["plan"]["stage"] != "confirm":
            raise ValueError(f"{out}: a development run is not pooled with confirmatory ones")
        if res.get("pooled_from"):
            raise ValueError(f"{out}: already a pooled result")
        for key in ("method_version", "select_grid", "fixed"):
            if res[key] != first[key]:
                raise ValueError(f"{out}: its {key} differs from {out_dirs[0]}'s")
        if res["plan"]["n_orderings"] != first["plan"]["n_orderings"]:
            raise ValueError(f"{out}: its number of orderings differs from {out_dirs[0]}'s")
        if ([r["regime"] for r in res["rows"]] != [r["regime"] for r in first["rows"]]
                or [list(r["evd"]) for r in res["rows"]]
                != [list(r["evd"]) for r in first["rows"]]):
            raise ValueError(f"{out}: its regimes or methods differ from {out_dirs[0]}'s")
    seeds = [s for res in results for s in res["plan"]["seeds"]]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the runs share seeds ({seeds}): their tasks would count twice")
    rows = []
    for i, row in enumerate(first["rows"]):
        parts = [res["rows"][i] for res in results]
        evd = {m: {p: np.concatenate([np.asarray(r["evd"][m][p]) for r in parts],
                                     axis=1).tolist() for p in POLICIES}
               for m in row["evd"]}
        rows.append(dict(regime=row["regime"], evd=evd,
                         served=[s for r in parts for s in r["served"]],
                         seconds={k: sum(r["seconds"][k] for r in parts)
                                  for k in row["seconds"]}))
    # no sha256 or path of its own: the plans are ``pooled_from``'s
    plan = dict(stage="confirm", seeds=seeds, n_orderings=first["plan"]["n_orderings"])
    sources = [dict(path=res["plan"].get("path", out), sha256=res["plan"]["sha256"],
                    seeds=res["plan"]["seeds"], command=res["command"],
                    seconds=res["seconds"]) for out, res in zip(out_dirs, results)]
    return dict(plan=plan, method_version=first["method_version"], about=first["about"],
                command=command, machine="; ".join(sorted({r["machine"] for r in results})),
                seconds=sum(r["seconds"] for r in results),
                select_grid=first["select_grid"], fixed=first["fixed"], rows=rows,
                pooled_from=sources)


def write_pooled(out_dirs: Sequence[str], out_dir: str, command: str = "") -> str:
    """
    Pool the runs in ``out_dirs`` (:func:`pool`) into ``out_dir``; return its report's path.

    Writes ``result-v<version>.json``, ``report.md`` and the plot there, keeping a
    hand-written part of an existing report (:func:`rerender` redraws it later).
    """
    result = pool(out_dirs, command)
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"result-v{result['method_version']}.json")
    with open(path, "w") as fh:
        json.dump(result, fh, indent=1)
    return rerender(out_dir, result["method_version"])


def _load_result(out_dir: str, version: Optional[str] = None) -> Dict[str, Any]:
    """Return the one stored result in ``out_dir`` (:func:`rerender`'s rule)."""
    found = sorted(f for f in os.listdir(out_dir)
                   if f.startswith("result-v") and f.endswith(".json"))
    if version is not None:
        found = [f for f in found if f == f"result-v{version}.json"]
    if not found:
        raise FileNotFoundError(f"no result{'' if version is None else '-v' + version}"
                                f" JSON in {out_dir}")
    if len(found) > 1:
        raise ValueError(f"several results in {out_dir} ({found}): say which version")
    with open(os.path.join(out_dir, found[0])) as fh:
        result: Dict[str, Any] = json.load(fh)
    return result


def rerender(out_dir: str, version: Optional[str] = None) -> str:
    """
    Rewrite ``report.md`` and the plot of a finished run from its stored result.

    ``out_dir``: the run's folder (``result-v<version>.json`` in it; ``version``
    None: the only one there). The report's hand-written part (from
    :data:`FINDINGS` on) is kept as it is; nothing is recomputed: the tables and
    the plot come from the stored EVDs. Returns the report's path.

    Raises
    ------
    FileNotFoundError
        Without a result in ``out_dir`` (or without the one of ``version``).
    ValueError
        With several results and no ``version``.

    """
    result = _load_result(out_dir, version)
    report = os.path.join(out_dir, "report.md")
    kept = ""
    if os.path.exists(report):
        with open(report) as fh:
            old = fh.read()
        at = old.find(FINDINGS)
        kept = old[at:] if at >= 0 else ""
    plot(result, os.path.join(out_dir, PLOT_FILE))
    text = render(result)
    if kept:
        text = text + "\n" + kept
    with open(report, "w") as fh:
        fh.write(text)
    return report


def render(result: Dict[str, Any]) -> str:
    """Return the Markdown report of a run (:func:`run_plan`)."""
    plan = result["plan"]
    methods = list(result["rows"][0]["evd"])
    lines = [f"# Confirmatory run: few-demonstration transfer ({plan['stage']})", ""]
    if plan["stage"] != "confirm":
        lines += ["**Development run: design data, not evidence.** Nothing here is a claim.", ""]
    fixed = "; ".join(f"`{f['name']}` ELIRL (k={f['k']}, μ={f['mu']:g}, λ={f['lam']:g}"
                      + (f", ρ={f['rho']:g}, shared support r={f['support']}"
                         if f["support"] else "")
                      + (f", soft: prior weight {f['outside_l2']:g} outside the support"
                         if f.get("outside_l2") else "") + ")" for f in result["fixed"])
    if result.get("pooled_from"):
        lines[0] = "# Confirmatory runs pooled: few-demonstration transfer"
        sources = "; ".join(
            f"`{src['path']}` (sha256 `{src['sha256'][:12]}`, seeds {src['seeds']}, "
            f"command `{src['command']}`, {src['seconds'] / 60:.1f} min)"
            for src in result["pooled_from"])
        lines += [
            f"Every confirmatory run of method version {result['method_version']}, pooled: "
            f"{sources}. {plan['n_orderings']} orderings each; the tasks of all plans "
            "together (the tasks of different seeds are independent draws of one "
            "generator), so each regime's mean, standard error and paired difference are "
            f"over all of them. Pooled by `{result['command']}`; nothing was rerun.", ""]
    else:
        lines += [
            f"Plan `{plan.get('path', PLAN_FILE)}` "
            f"(sha256 `{plan['sha256'][:12]}`), seeds {plan['seeds']}, {plan['n_orderings']} "
            f"orderings, method version {result['method_version']}"
            + (f" ({result['about']})" if result.get("about") else "") + ". Command: "
            f"`{result['command']}`. Machine: {result['machine']}; "
            f"{result['seconds'] / 60:.1f} min.", ""]
    lines += [
        f"Methods: `maxent` single-task MaxEnt IRL; {fixed}."
        + (" `select`: the prequential held-out-likelihood selection over the grid below "
           "and single-task fits (no true reward used); `select-fallback` the same with the "
           "per-task fallback; `grid:NAME` each candidate alone (for reading only: picking "
           "among them by EVD would need the true rewards)." if result["select_grid"] else "")
        + " Numbers: mean soft / greedy EVD over tasks (each averaged over its "
        "orderings; seeds pooled), the ratio to MaxEnt's mean, and the paired difference "
        "to MaxEnt (mean ± standard error over tasks; *better*: below by more than 2 SE, "
        "*worse*: above by more than 1 SE).", ""]
    if result["select_grid"]:
        lines += ["Selection grid: " + "; ".join(
            f"`{s['name']}` (k={s['k']}, μ={s['mu']:g}, λ={s['lam']:g}"
            + (f", ρ={s['rho']:g}, r={s['support']}" if s['support'] else "") + ")"
            for s in result["select_grid"]) + ".", ""]
    primary = _primary(result)
    tables = [("## {policy} EVD", primary)]
    if len(primary) < len(methods):
        tables.append(("### {policy} EVD: the fallback and each candidate alone (diagnostics)",
                       ["maxent", *(m for m in methods if m not in primary)]))
    for policy in POLICIES:
        table = ratio_table(result, policy)
        for title, columns in tables:
            lines += [title.format(policy=policy), "",
                      "| regime | " + " | ".join(columns) + " |",
                      "|---|" + "---|" * len(columns)]
            for j, row in enumerate(result["rows"]):
                cells = []
                for m in columns:
                    mean, se = mean_se(np.asarray(row["evd"][m][policy]).mean(axis=0))
                    cell = f"{mean:.2f} ± {se:.2f}"
                    if m != "maxent":
                        r = table[m]
                        cell += (f" ({r.ratio[j]:.2f}×; {r.diff[j]:+.2f} ± {r.diff_se[j]:.2f}, "
                                 f"{r.verdict[j]})")
                    cells.append(cell)
                lines.append(f"| {row['regime']['name']} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += [f"![mean EVD / MaxEnt's per regime, the methods of the first table; bars: "
              f"the paired standard error over tasks, scaled by MaxEnt's mean]({PLOT_FILE})",
              "", f"`{PLOT_FILE}`: each method's mean EVD over MaxEnt's (below 1: better), "
              "the error bar the paired standard error of the difference over MaxEnt's mean; "
              "a star marks *better* (more than 2 SE below), a cross *worse* (more than 1 SE "
              "above); dashed: the 0.7× target of 16×16 with 2 demonstrations.", ""]
    if result["select_grid"]:
        lines += ["## What the selection served", "",
                  "| regime | served configuration per task set and ordering | tasks keeping "
                  "their own fit |", "|---|---|---|"]
        for row in result["rows"]:
            served = [s["serving"] for s in row["served"]]
            fb = [f"{s['n_fallbacks']}/{s['n_tasks']}" for s in row["served"]]
            lines.append(f"| {row['regime']['name']} | {', '.join(served)} | "
                         f"{', '.join(fb)} |")
    lines += ["", "## Regimes", "", "| regime | settings |", "|---|---|"]
    defaults = Regime("x", 16, 1, 1).to_dict()
    for row in result["rows"]:
        r = row["regime"]
        extra = ", ".join(f"{k}={r[k]}" for k in r
                          if k not in ("name", "size", "n_demos", "n_tasks")
                          and r[k] != defaults[k])
        lines.append(f"| {r['name']} | {r['size']}×{r['size']}, {r['n_demos']} demos, "
                     f"{r['n_tasks']} tasks{', ' + extra if extra else ''} |")
    lines += ["", "## Cost (seconds, summed over seeds)", "",
              "| regime | fits | held-out folds | ELIRL (all candidates, all orderings) | "
              "evaluation |", "|---|---|---|---|---|"]
    for row in result["rows"]:
        s = row["seconds"]
        lines.append(f"| {row['regime']['name']} | {s['fits']:.1f} | {s['folds']:.1f} | "
                     f"{s['elirl']:.1f} | {s['evaluation']:.1f} |")
    return "\n".join(lines) + "\n"
