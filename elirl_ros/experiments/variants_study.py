"""
ELIRL with one, two or four demonstrations per task: the encoding variants (issue 14).

Compares, on Objectworld (spec 6.1 generator, a new layout per task):

* ``maxent``: single-task MaxEnt IRL (``theta_t = alpha_t``);
* ``paper``: ELIRL as in the paper (Taylor expansion around ``alpha_t``);
* ``direct``: ELIRL with direct encoding of the task's likelihood;
* ``map``: ELIRL with the basis-informed MAP base learner;
* ``refine``: ``map`` followed by ``REVISIT_ROUNDS`` passes revisiting every
  task with the basis of the previous pass
  (:func:`elirl_ros.core.variants.revisit_tasks`; its prior weight grid
  includes 0, where the passes only re-optimise the paper's codes and L);
* ``rowsparse``: the paper's ELIRL with a group lasso over the rows of L in
  its L step (``ELIRL(rho=...)``: shared feature selection,
  :func:`elirl_ros.core.variants.row_sparse_basis`);
* ``support``: the row-sparse basis as a feature selector only: each task's
  reward is its MaxEnt IRL refitted on the ``r`` features with the largest row
  norms of the final L (:func:`elirl_ros.core.variants.shared_support`,
  :func:`~elirl_ros.core.variants.support_refit`);

(:mod:`elirl_ros.core.variants`), all ELIRL modes with the ``covariance``
Hessian (spec 3.3; settled by the regime study) for the basis update, all tasks
training L, rewards re-optimised (``reencode_all``) at the end.

Hyper-parameters come from a separate *tuning* task set only (seed
``tune_seed``), one ordering: ``paper`` over the grid ``k x mu x lam``;
``direct`` over its own ``mu`` grid with ``(k, lam)`` fixed at the paper
mode's choice; ``rowsparse`` over ``k x rho`` with the paper mode's
``(mu, lam)`` (``rho = 0`` with the paper's ``k`` is the paper's mode);
``support`` over ``k x rho x r`` (its own ``support_rho`` and ``support`` grids)
with the paper mode's ``(mu, lam)``;
``map`` over ``mu x prior_weight`` (``prior_weight = 0`` is the paper's mode
exactly) with the same ``(k, lam)`` (regimes with ``map_mu="paper"``:
``mu`` fixed at the paper mode's, only the prior weight tuned); ``refine``
over the prior weight with the paper mode's ``(k, mu, lam)``.  The lowest
mean soft EVD on the tuning tasks wins.  The chosen settings are then run on
``len(eval_seeds)`` disjoint *evaluation* task sets (``n_orderings``
orderings each) and reported as mean ± standard error over tasks (each task
averaged over its orderings; tasks pooled over the evaluation seeds): soft and
greedy EVD on the training layout and on a freshly sampled layout with the
same reward (``transfer``), the per-task ELIRL cost (observe, which includes
the direct encoding or the MAP refits) beside MaxEnt's fit time.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import (Variant, _child_seed, _silent, evaluate_tasks,
                                            fit_tasks, hessians_for, mean_se, run_ordering,
                                            support_rewards)
from elirl_ros.experiments.report import write_json

__all__ = ["StudyRegime", "STUDY_REGIMES", "QUICK_STUDY_REGIMES", "STUDY_GRID",
           "study_regime", "render", "rerender", "main", "METHODS"]

MAXENT = {"tol": 1e-5, "max_iter": 500}
INTRO = ("Objectworld (spec 6.1 generator, a new layout per task, γ = 0.9). Methods: "
         "single-task MaxEnt IRL (`maxent`, θ = α); ELIRL as in the paper (`paper`, Taylor "
         "expansion of the NLL around α); ELIRL with direct encoding of the task's likelihood "
         "(`direct`); ELIRL with the basis-informed MAP base learner (`map`); `map` followed "
         "by passes that revisit every task with the basis of the previous pass (`refine`, "
         "`elirl_ros.core.variants.revisit_tasks`: alternating minimisation of the paper's "
         "multi-task objective, with the MAP refit in each revisit); ELIRL with a group lasso "
         "over the rows of L in its L step (`rowsparse`, shared feature selection, "
         "`elirl_ros.core.variants.row_sparse_basis`); `rowsparse`'s basis as a feature "
         "selector, each task's reward its MaxEnt IRL refitted on the r features with the "
         "largest rows of the final L (`support`, `elirl_ros.core.variants.shared_support`, "
         "`support_refit`). All ELIRL modes "
         "use the `covariance` Hessian (per demonstration) for the basis update, every task "
         "trains L, and rewards are re-optimised against the final L. Hyper-parameters are "
         "chosen on a separate tuning task set only (one ordering): `paper` over k × μ × λ; "
         "`direct` over its own μ grid and `map` over μ × w (w = 0 is exactly the paper's mode) "
         "with the paper mode's (k, λ) (32×32: μ fixed at the paper mode's); `refine` over w "
         "with the paper mode's (k, μ, λ); `rowsparse` over k × ρ and `support` over "
         "k × ρ × r with the paper mode's (μ, λ). Numbers are mean ± "
         "standard error over the evaluation tasks (each averaged over its orderings, tasks "
         "pooled over the evaluation seeds).")
L2 = 1e-2
HESSIAN = "covariance"
METHODS = ("maxent", "paper", "direct", "map", "refine", "rowsparse", "support")
ELIRL_METHODS = METHODS[1:]
#: passes over all tasks after the last arrival (``refine``)
REVISIT_ROUNDS = 2
#: ``mu_direct``: direct encoding's own mu grid (its likelihood is at another scale than
#: the quadratic code's, and larger mu was chosen at the edge of the shared grid);
#: ``prior_weight`` includes 0, where ``map`` is exactly the paper's mode.
STUDY_GRID = dict(k=(5, 10), mu=(1e-2, 1e-1, 1.0), lam=(1e-2, 1e-1),
                  mu_direct=(1e-1, 1.0, 10.0, 100.0),
                  prior_weight=(0.0, 0.03, 0.1, 0.3, 1.0),
                  rho=(0.0, 0.3, 1.0, 3.0, 10.0, 30.0),
                  support=(8, 12, 16, 24), support_rho=(3.0, 10.0))
QUICK_GRID = dict(k=(5,), mu=(1e-1, 1.0), lam=(1e-1,), mu_direct=(1.0,),
                  prior_weight=(0.0, 1.0), rho=(0.0, 1.0), support=(8,), support_rho=(1.0,))
#: ``rho`` grid for grids without one (reports written before ``rowsparse``)
RHO_DEFAULT = (0.0, 1.0)
#: ``support`` / ``support_rho`` grids for grids without them (before ``support``)
SUPPORT_DEFAULT, SUPPORT_RHO_DEFAULT = (8, 12, 16, 24), (3.0, 10.0)


@dataclasses.dataclass(frozen=True)
class StudyRegime:
    """One Objectworld regime: map size, demonstrations per task, tasks per set."""

    name: str
    size: int
    n_demos: int
    n_tasks: int
    n_outer: int = 5
    n_inner: int = 2
    demo_len: int = 16
    #: the ELIRL methods run (``direct`` is skipped where its cost is prohibitive)
    methods: Tuple[str, ...] = ELIRL_METHODS
    #: ``"grid"``: ``map`` tunes mu x prior weight; ``"paper"``: mu is the paper mode's
    map_mu: str = "grid"

    def describe(self) -> str:
        return (f"{self.size}×{self.size}, {self.n_outer}+{self.n_inner} colours, "
                f"{self.n_tasks} tasks per set, {self.n_demos} demos × {self.demo_len} steps")


STUDY_REGIMES = tuple(
    [StudyRegime(f"8x8-d{n}", 8, n, 16) for n in (1, 2, 4)]
    + [StudyRegime(f"16x16-d{n}", 16, n, 12) for n in (1, 2, 4)]
    # the extension (issue 14 item 2): 8 demonstrations, many tasks, the target
    # regime with 24 tasks per set, 32x32 (d = 218) without direct encoding
    + [StudyRegime("8x8-d8", 8, 8, 16), StudyRegime("8x8-d2-T48", 8, 2, 48),
       StudyRegime("16x16-d2-T24", 16, 2, 24), StudyRegime("16x16-d2-T48", 16, 2, 48)]
    # 8 demonstrations on 16x16 too, every method: does the shared support's map-size
    # rule hold with many demonstrations (on 8x8-d8 it is 3.4x MaxEnt's soft EVD)?
    + [StudyRegime("16x16-d8", 16, 8, 12)]
    + [StudyRegime(f"32x32-d{n}", 32, n, 12, methods=("paper", "map", "refine"),
                   map_mu="paper") for n in (1, 2)]
    # direct encoding on 32x32-d2's tasks (same seeds, so the same tasks and paper choice),
    # run on its own and reported in 32x32-d2's row
    + [StudyRegime("32x32-d2-direct", 32, 2, 12, methods=("paper", "direct"))]
    # refine on the first study's six regimes (same tasks; reported in their rows)
    + [StudyRegime(f"{size}x{size}-d{n}-refine", size, n, 16 if size == 8 else 12,
                   methods=("paper", "refine")) for size in (8, 16) for n in (1, 2, 4)]
    # the row-sparse basis on regimes already reported (same tasks; in their rows)
    + [StudyRegime(f"{name}-rowsparse", size, n, T, methods=("paper", "rowsparse"))
       for name, size, n, T in (("16x16-d2-T24", 16, 2, 24), ("16x16-d2", 16, 2, 12),
                                ("16x16-d1", 16, 1, 12), ("16x16-d4", 16, 4, 12),
                                ("8x8-d1", 8, 1, 16), ("8x8-d2", 8, 2, 16),
                                ("8x8-d4", 8, 4, 16), ("16x16-d2-T48", 16, 2, 48),
                                ("8x8-d8", 8, 8, 16), ("8x8-d2-T48", 8, 2, 48),
                                ("32x32-d1", 32, 1, 12), ("32x32-d2", 32, 2, 12))]
    # the shared support with per-task refits, likewise
    + [StudyRegime(f"{name}-support", size, n, T, methods=("paper", "support"))
       for name, size, n, T in (("16x16-d2-T24", 16, 2, 24), ("16x16-d2", 16, 2, 12),
                                ("16x16-d1", 16, 1, 12), ("16x16-d4", 16, 4, 12),
                                ("8x8-d1", 8, 1, 16), ("8x8-d2", 8, 2, 16),
                                ("8x8-d4", 8, 4, 16), ("16x16-d2-T48", 16, 2, 48),
                                ("8x8-d8", 8, 8, 16), ("8x8-d2-T48", 8, 2, 48),
                                ("32x32-d1", 32, 1, 12), ("32x32-d2", 32, 2, 12))])
QUICK_STUDY_REGIMES = (StudyRegime("8x8-d2", 8, 2, 6),)


def _tasks(regime: StudyRegime, seed: int, transfer: bool):
    from elirl_ros.domains.objectworld import objectworld_tasks, objectworld_transfer_tasks
    tasks = objectworld_tasks(regime.n_tasks, size=regime.size, n_outer=regime.n_outer,
                              n_inner=regime.n_inner, n_demos=regime.n_demos,
                              demo_len=regime.demo_len, seed=seed)
    fresh = objectworld_transfer_tasks(tasks, seed=_child_seed(seed, 29)) if transfer else None
    return tasks, fresh


def _task_set(regime, seed, transfer):
    tasks, fresh = _tasks(regime, seed, transfer)
    fits = fit_tasks(tasks, L2, MAXENT, seed=_child_seed(seed, 3))
    hessians_for(tasks, fits, HESSIAN, MAXENT, seed=_child_seed(seed, 5))
    evaluators = {"train": [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]}
    if fresh is not None:
        evaluators["transfer"] = [TaskEvaluator(t.mdp, t.theta_true) for t in fresh]
    return dict(tasks=tasks, fits=fits, evaluators=evaluators)


def _variant(method: str, point: Dict[str, Any]) -> Variant:
    refine = method == "refine"
    encoding = "map" if refine else "paper" if method in ("rowsparse", "support") else method
    return Variant(method, k=int(point["k"]), mu=float(point["mu"]), lam=float(point["lam"]),
                   hessian=HESSIAN, encoding=encoding,
                   prior_weight=float(point.get("prior_weight", 1.0)),
                   revisit_rounds=REVISIT_ROUNDS if refine else 0,
                   rho=float(point.get("rho", 0.0)), support=int(point.get("support", 0)))


def _run(method, point, s, order, seed):
    variant = _variant(method, point)
    if not variant.support:
        return run_ordering(s["fits"], order, variant, [len(s["fits"])], seed,
                            tasks=s["tasks"], l2=L2, maxent_kwargs=MAXENT)
    # the basis does not depend on the support size: one run per (k, mu, lam, rho),
    # kept with the task set, serves every r (run_ordering(..., support=r) exactly)
    key = (order.tobytes(), seed, variant.k, variant.mu, variant.lam, variant.rho)
    runs = s.setdefault("basis_runs", {})
    if key not in runs:
        runs[key] = run_ordering(s["fits"], order, dataclasses.replace(variant, support=0),
                                 [len(s["fits"])], seed, tasks=s["tasks"], l2=L2,
                                 maxent_kwargs=MAXENT)
    return support_rewards(runs[key], variant, s["tasks"], seed, L2, MAXENT)


def _tune(method, points, tune, seed):
    """Mean soft EVD on the tuning tasks per point; returns (best point, scores)."""
    order = np.random.default_rng(_child_seed(seed, 17)).permutation(len(tune["fits"]))
    thetas = [_run(method, p, tune, order, _child_seed(seed, 2))["theta_reopt"][0]
              for p in points]
    scores = evaluate_tasks(tune["evaluators"]["train"], np.stack(thetas),
                            ("soft",))["soft"].mean(axis=1)
    return points[int(np.argmin(scores))], scores


def _stats(values) -> Dict[str, float]:
    values = np.asarray(values, dtype=float)
    mean, se = mean_se(values)
    return dict(mean=mean, se=se, median=float(np.median(values)))


def study_regime(regime: StudyRegime, grid: Dict[str, Sequence[float]], *, tune_seed: int,
                 eval_seeds: Sequence[int], n_orderings: int, transfer: bool = True,
                 progress: Callable[[str], None] = _silent) -> Dict[str, Any]:
    """Tune on ``tune_seed``, evaluate on ``eval_seeds``; returns a JSON-able dict."""
    t0 = time.perf_counter()
    tune = _task_set(regime, tune_seed, transfer=False)
    base = [dict(k=k, mu=m, lam=lam) for k in grid["k"] for m in grid["mu"]
            for lam in grid["lam"]]
    chosen: Dict[str, Dict[str, Any]] = {}
    tune_scores: Dict[str, List[Dict[str, Any]]] = {}
    maxent_tune = float(evaluate_tasks(
        tune["evaluators"]["train"], np.stack([f.alpha for f in tune["fits"]])[None],
        ("soft",))["soft"].mean())
    methods = ("paper",) + tuple(m for m in regime.methods if m != "paper")
    for method in methods:
        if method == "paper":
            points = base
        else:
            kl = dict(k=chosen["paper"]["k"], lam=chosen["paper"]["lam"])
            if method == "map":
                mus = grid["mu"] if regime.map_mu == "grid" else (chosen["paper"]["mu"],)
                points = [dict(kl, mu=m, prior_weight=w) for m in mus
                          for w in grid["prior_weight"]]
            elif method == "refine":
                points = [dict(kl, mu=chosen["paper"]["mu"], prior_weight=w)
                          for w in grid["prior_weight"]]
            elif method == "rowsparse":
                points = [dict(k=k, mu=chosen["paper"]["mu"], lam=chosen["paper"]["lam"],
                               rho=r) for k in grid["k"] for r in grid.get("rho", RHO_DEFAULT)]
            elif method == "support":
                points = [dict(k=k, mu=chosen["paper"]["mu"], lam=chosen["paper"]["lam"],
                               rho=r, support=int(n)) for k in grid["k"]
                          for r in grid.get("support_rho", SUPPORT_RHO_DEFAULT)
                          for n in grid.get("support", SUPPORT_DEFAULT)]
            else:
                points = [dict(kl, mu=m) for m in grid.get("mu_direct", grid["mu"])]
        best, scores = _tune(method, points, tune, tune_seed)
        chosen[method] = best
        tune_scores[method] = [dict(point=p, tune_soft=float(v)) for p, v in zip(points, scores)]
        progress(f"{regime.name}: tuned {method} -> {best} (tuning soft EVD "
                 f"{float(np.min(scores)):.3g}; MaxEnt {maxent_tune:.3g}; "
                 f"{time.perf_counter() - t0:.0f} s)")
    run_methods = ("maxent",) + methods
    per_task: Dict[str, Dict[str, List[float]]] = {m: {} for m in run_methods}
    seconds: Dict[str, List[float]] = {m: [] for m in run_methods}
    for seed in eval_seeds:
        ev = _task_set(regime, seed, transfer=transfer)
        T = len(ev["fits"])
        alpha = np.stack([f.alpha for f in ev["fits"]])
        for inst, evs in ev["evaluators"].items():
            vals = evaluate_tasks(evs, alpha[None], ("soft", "greedy"))
            for p, v in vals.items():
                per_task["maxent"].setdefault(f"{inst}/{p}", []).extend(v[0].tolist())
        seconds["maxent"].extend(f.fit_seconds for f in ev["fits"])
        rng = np.random.default_rng(_child_seed(seed, 17))
        orders = [rng.permutation(T) for _ in range(n_orderings)]
        for method in methods:
            runs = [_run(method, chosen[method], ev, o, _child_seed(seed, 2, i))
                    for i, o in enumerate(orders)]
            thetas = np.stack([r["theta_reopt"][0] for r in runs])          # (O, T, d)
            for inst, evs in ev["evaluators"].items():
                vals = evaluate_tasks(evs, thetas, ("soft", "greedy"))
                for p, v in vals.items():
                    per_task[method].setdefault(f"{inst}/{p}", []).extend(
                        v.mean(axis=0).tolist())
            # per task: its observe plus its share of the revisit passes (refine) plus
            # its refit on the final support (support)
            seconds[method].extend(np.nanmean(
                [r["observe_seconds"] + r["revisit_seconds"] / T
                 + r.get("support_seconds", 0.0) for r in runs], axis=0).tolist())
        progress(f"{regime.name}: evaluated seed {seed} ({time.perf_counter() - t0:.0f} s)")
    out: Dict[str, Any] = dict(regime=dataclasses.asdict(regime), description=regime.describe(),
                               chosen=chosen, tune=tune_scores, maxent_tune_soft=maxent_tune,
                               evd={}, seconds={}, per_task=per_task)
    for method in run_methods:
        out["evd"][method] = {key: _stats(v) for key, v in per_task[method].items()}
        out["seconds"][method] = _stats(seconds[method])
    soft = np.array(per_task["maxent"]["train/soft"])
    for method in methods:
        diff = np.array(per_task[method]["train/soft"]) - soft
        out["evd"][method]["train/soft-minus-maxent"] = _stats(diff)
    out["seconds_total"] = time.perf_counter() - t0
    return out


def _fmt(e: Optional[Dict[str, float]]) -> str:
    return "—" if e is None else f"{e['mean']:.3g} ± {e['se']:.2g}"


def _get(r: Dict[str, Any], method: str, key: str) -> Optional[Dict[str, float]]:
    """Stats of ``method`` under ``key`` in one regime's result, None if not run."""
    value: Optional[Dict[str, float]] = r["evd"].get(method, {}).get(key)
    return value


def _point(p: Optional[Dict[str, Any]]) -> str:
    if p is None:
        return "—"
    s = f"k={p['k']}, μ={p['mu']:g}, λ={p['lam']:g}"
    if "prior_weight" in p:
        s += f", w={p['prior_weight']:g}"
    if "rho" in p:
        s += f", ρ={p['rho']:g}"
    if p.get("support"):
        s += f", r={p['support']}"
    return s


TITLES = {"paper": "ELIRL paper", "direct": "ELIRL direct", "map": "ELIRL map",
          "refine": "ELIRL refine", "rowsparse": "ELIRL rowsparse", "support": "ELIRL support"}


def _best_method(result: Dict[str, Any], key: str = "train/soft") -> str:
    """
    Return the method of ``METHODS`` with the lowest mean EVD ``key`` in one regime's result.

    Ties (within 1e-9 relative: ``map`` with prior weight 0 is the paper's mode)
    go to the method listed first, the simpler one. An estimated soft EVD can be
    below 0 (seen: rowsparse at 8x8-d8), so the tolerance is relative to |low|.
    """
    ran = [k for k in METHODS if _get(result, k, key) is not None]
    low = min(result["evd"][k][key]["mean"] for k in ran)
    return next(k for k in ran if result["evd"][k][key]["mean"] <= low + 1e-9 * abs(low))


def render(results: List[Dict[str, Any]], meta: Dict[str, Any], notes: str = "") -> str:
    """Markdown report of the study (methods a regime did not run show "—")."""
    heads = " | ".join(TITLES[m] for m in ELIRL_METHODS)
    rule = "|---" * (len(METHODS) + 1) + "|"
    lines = ["# ELIRL with few demonstrations per task: encoding variants vs the paper", "",
             "Produced by:", "", "```", meta["command"], "```", "",
             INTRO, "",
             f"Seeds: tuning {meta['tune_seed']}, evaluation {list(meta['eval_seeds'])}, "
             f"{meta['n_orderings']} orderings per evaluation set. Grid: "
             f"k ∈ {list(meta['grid']['k'])}, μ ∈ {list(meta['grid']['mu'])}, "
             f"λ ∈ {list(meta['grid']['lam'])}; direct μ ∈ "
             f"{list(meta['grid'].get('mu_direct', meta['grid']['mu']))}; prior weight w ∈ "
             f"{list(meta['grid']['prior_weight'])} (map, refine); refine revisits every "
             f"task {REVISIT_ROUNDS} times; row weight ρ ∈ "
             f"{list(meta['grid'].get('rho', RHO_DEFAULT))} (rowsparse); support ρ ∈ "
             f"{list(meta['grid'].get('support_rho', SUPPORT_RHO_DEFAULT))}, r ∈ "
             f"{list(meta['grid'].get('support', SUPPORT_DEFAULT))} (support). MaxEnt L2 prior "
             f"{L2:g}; Hessian {HESSIAN}.", "",
             "Regimes: " + "; ".join(f"`{r['regime']['name']}` {r['description']}"
                                     for r in results) + ".", "",
             "## Mean soft EVD, training layout (ratio to MaxEnt in parentheses)", "",
             f"| regime | MaxEnt | {heads} | best |", rule + "---|"]
    for r in results:
        m = r["evd"]["maxent"]["train/soft"]["mean"]
        cells = []
        for method in ELIRL_METHODS:
            e = _get(r, method, "train/soft")
            cells.append("—" if e is None else f"{_fmt(e)} ({e['mean'] / m:.2f}×)")
        best = _best_method(r)
        lines.append(f"| {r['regime']['name']} | {_fmt(r['evd']['maxent']['train/soft'])} | "
                     + " | ".join(cells) + f" | {best} |")
    for inst, title in (("train", "training layout"), ("transfer", "fresh layout (transfer)")):
        for pol in ("soft", "greedy"):
            key = f"{inst}/{pol}"
            if key not in results[0]["evd"]["maxent"] or (inst, pol) == ("train", "soft"):
                continue
            lines += ["", f"## Mean {pol} EVD, {title} (ratio to MaxEnt in parentheses)", "",
                      f"| regime | MaxEnt | {heads} |", rule]
            for r in results:
                m = r["evd"]["maxent"][key]["mean"]
                cells = []
                for method in ELIRL_METHODS:
                    e = _get(r, method, key)
                    cells.append("—" if e is None else f"{_fmt(e)} ({e['mean'] / m:.2f}×)")
                lines.append(f"| {r['regime']['name']} | {_fmt(r['evd']['maxent'][key])} | "
                             + " | ".join(cells) + " |")
    lines += ["", "## Paired difference to MaxEnt (soft EVD, training layout, per task)", "",
              "Mean ± SE over tasks of (method − MaxEnt); negative is better than MaxEnt.", "",
              "| regime | " + " | ".join(ELIRL_METHODS) + " |",
              "|---" * (len(ELIRL_METHODS) + 1) + "|"]
    for r in results:
        lines.append(f"| {r['regime']['name']} | " + " | ".join(
            _fmt(_get(r, mm, "train/soft-minus-maxent")) for mm in ELIRL_METHODS) + " |")
    others = [m for m in ELIRL_METHODS if m != "paper"]
    lines += ["", "## Paired difference to the paper mode (per task)", "",
              "Mean ± SE over tasks of (method − paper) soft / greedy EVD, training layout; "
              "negative is better than the paper's ELIRL (the default-mode criterion).", "",
              "| regime | " + " | ".join(others) + " |", "|---" * (len(others) + 1) + "|"]
    for r in results:
        cells = []
        for mm in others:
            if mm not in r["per_task"]:
                cells.append("—")
                continue
            pair = []
            for key in ("train/soft", "train/greedy"):
                diff = (np.asarray(r["per_task"][mm][key])
                        - np.asarray(r["per_task"]["paper"][key]))
                pair.append(_fmt(_stats(diff)))
            cells.append(" / ".join(pair))
        lines.append(f"| {r['regime']['name']} | " + " | ".join(cells) + " |")
    lines += ["", "## Chosen hyper-parameters (tuning tasks only)", "",
              f"| regime | {' | '.join(ELIRL_METHODS)} |",
              "|---" * (len(ELIRL_METHODS) + 1) + "|"]
    for r in results:
        c = r["chosen"]
        lines.append(f"| {r['regime']['name']} | "
                     + " | ".join(_point(c.get(mm)) for mm in ELIRL_METHODS) + " |")
    lines += ["", "## Per-task cost (seconds, median over tasks)", "",
              "| regime | MaxEnt fit | " + " | ".join(f"{mm} observe" for mm in ELIRL_METHODS)
              + " |", rule]
    for r in results:
        sec = r["seconds"]
        lines.append(f"| {r['regime']['name']} | " + " | ".join(
            f"{sec[mm]['median']:.3g}" if mm in sec else "—" for mm in METHODS) + " |")
    lines += ["", "Costs are medians over tasks, wall-clock on a shared 2-core machine "
              "(OPENBLAS_NUM_THREADS=1): MaxEnt's fit (optimisation + exact Hessian; the "
              "covariance Hessian adds little); ELIRL's observe (paper: encode + L update; "
              "direct: plus the proximal Newton encoding; map: plus the MAP refits; refine: "
              "map's plus its share of the revisit passes, i.e. their total / T; rowsparse: "
              "the paper's with the group-lasso L step; support: rowsparse's plus the task's "
              "MaxEnt refit on the final support).", "",
              "![soft EVD ratio to MaxEnt](evd_ratio.png)", ""]
    if notes:
        lines += ["## Findings", "", notes.strip(), ""]
    return "\n".join(lines) + "\n"


def _plot(results: List[Dict[str, Any]], out_dir: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["regime"]["name"] for r in results]
    x = np.arange(len(names))
    n_m = len(ELIRL_METHODS)
    width = 0.8 / n_m
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.9 * len(names)), 7), sharex=True)
    for ax, key in zip(axes, ("train/soft", "train/greedy")):
        for i, method in enumerate(ELIRL_METHODS):
            ratio, err = [], []
            for r in results:
                e, m = _get(r, method, key), r["evd"]["maxent"][key]["mean"]
                ratio.append(np.nan if e is None else e["mean"] / m)
                err.append(np.nan if e is None else e["se"] / m)
            ax.bar(x + (i - (n_m - 1) / 2) * width, ratio, width, yerr=err,
                   label=f"ELIRL {method}", capsize=2)
        ax.axhline(1.0, color="k", lw=1)
        ax.axhline(0.7, color="grey", lw=1, ls="--")
        ax.set_title(f"mean {key.split('/')[1]} EVD / MaxEnt's (training layout; dashed: "
                     "the 0.7x target)", fontsize=9)
        ax.set_ylabel("ratio (< 1: better than MaxEnt)", fontsize=8)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    axes[0].legend(fontsize=8, ncol=n_m)
    fig.tight_layout()
    path = os.path.join(out_dir, "evd_ratio.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(quick: bool = False, out_dir: str = "results/variants", command: str = "",
         progress: Callable[[str], None] = _silent, seed: Optional[int] = None,
         notes: str = "", overwrite: bool = False,
         regimes: Optional[Sequence[StudyRegime]] = None,
         grid: Optional[Dict[str, Sequence[float]]] = None,
         eval_seeds: Optional[Sequence[int]] = None, n_orderings: Optional[int] = None
         ) -> Dict[str, Any]:
    """Run the study and write report.md, summary.json and evd_ratio.png under ``out_dir``."""
    report = os.path.join(out_dir, "report.md")
    if os.path.exists(report) and not overwrite:
        raise FileExistsError(f"{report} exists; refusing to overwrite (pass --overwrite)")
    regimes = tuple(regimes or (QUICK_STUDY_REGIMES if quick else STUDY_REGIMES))
    grid = dict(grid or (QUICK_GRID if quick else STUDY_GRID))
    root = 0 if seed is None else int(seed)
    eval_seeds = tuple(eval_seeds or ((root,) if quick else (root, root + 1)))
    n_orderings = int(n_orderings or (1 if quick else 2))
    tune_seed = root + 1000
    meta: Dict[str, Any] = dict(command=command, tune_seed=tune_seed,
                                eval_seeds=list(eval_seeds), n_orderings=n_orderings,
                                grid={k: list(v) for k, v in grid.items()})
    results = []
    for regime in regimes:
        results.append(study_regime(regime, grid, tune_seed=tune_seed,
                                    eval_seeds=eval_seeds, n_orderings=n_orderings,
                                    progress=progress))
        os.makedirs(out_dir, exist_ok=True)
        write_json(os.path.join(out_dir, "summary.json"), dict(meta, results=results))
    _plot(results, out_dir)
    with open(report, "w") as fh:
        fh.write(render(results, meta, notes))
    return dict(meta, results=results)


def rerender(out_dir: str, notes: str = "") -> None:
    """Rewrite report.md and the plot from an existing summary.json (e.g. to add findings)."""
    import json
    with open(os.path.join(out_dir, "summary.json")) as fh:
        summary = json.load(fh)
    results = summary.pop("results")
    _plot(results, out_dir)
    with open(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(render(results, summary, notes))
