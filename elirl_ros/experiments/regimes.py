"""
When does transfer help? The regime study (issue 4).

For each *regime* (Objectworld size, colours, demonstrations per task, number
of tasks, shared or per-task layout, MaxEnt's L2 prior on alpha) and each
Hessian method (spec 3.3: exact / covariance / sampled / identity) this module
compares ELIRL (re-optimised, all tasks trained) with single-task MaxEnt IRL by
soft (and greedy) EVD on the training layout.

Hyper-parameter selection, the way the original did it: by validation over
tasks. Every regime draws two disjoint task sets from different seeds:

* a *tuning* set (seed ``tune_seed``): ELIRL is run over it for every grid
  point ``(k, mu, lam)`` (one ordering); the point with the lowest mean soft EVD
  of the re-optimised rewards is *chosen*;
* an *evaluation* set (seed ``eval_seed``, never used for selection): the chosen
  point is run over ``n_orderings`` orderings and reported against MaxEnt, with
  the paper's point (k=5, mu=1, lam=1e-2) beside it. The grid's best point on
  the evaluation set is also reported, labelled *oracle (post hoc)*: it bounds
  what any selection could reach and is not a result of the method.

Diagnostics reported per cell (to say *why* it fails where it fails): fraction
of tasks where ELIRL beats MaxEnt, mean and median EVD, the worst task, the
fraction of zero codes (theta = 0), the Hessian scale (median trace(H)/d, which
sets what mu and lam mean) and its effective rank tr(H)²/‖H‖_F² (how many feature
directions the curvature constrains), and the normalised reward distance to the truth of
alpha and of L s (is ELIRL's reward closer to the truth even where its EVD is not?).
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from elirl_ros.core.lasso import encode
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import (Variant, _child_seed, _silent, evaluate_tasks,
                                            fit_tasks, grid_points, hessians_for, mean_se,
                                            run_ordering, select_by_validation)
from elirl_ros.experiments.report import write_json

__all__ = ["Regime", "GRID", "QUICK_GRID", "REGIMES", "QUICK_REGIMES", "study_regime", "main"]

MAXENT = {"tol": 1e-5, "max_iter": 500}
PAPER = dict(k=5, mu=1.0, lam=1e-2)
GRID = dict(k=(2, 5, 10), mu=(1e-3, 1e-2, 1e-1, 1.0), lam=(1e-3, 1e-2, 1e-1))
QUICK_GRID = dict(k=(5,), mu=(1e-2, 1e-1, 1.0), lam=(1e-2,))


@dataclasses.dataclass(frozen=True)
class Regime:
    """
    One data regime of Objectworld (spec 6.1 generator).

    Parameters
    ----------
    name : str
    size : int
        Grid side n (|S| = n²; d = (n − 1)(n_outer + n_inner) + 1).
    n_demos : int
        Demonstrations per task.
    n_tasks : int
        Tasks per set (tuning and evaluation sets each have n_tasks).
    n_outer, n_inner : int
        Colours.
    demo_len : int
    l2 : float
        MaxEnt's L2 prior weight on alpha.
    shared_layout : bool
        One object layout for all tasks (the small Objectworld of spec 6.3).
    hessians : tuple of str
        Hessian methods studied in this regime.

    """

    name: str
    size: int
    n_demos: int
    n_tasks: int = 32
    n_outer: int = 5
    n_inner: int = 2
    demo_len: int = 16
    l2: float = 1e-2
    shared_layout: bool = False
    hessians: tuple = ("exact", "covariance", "sampled", "identity")

    def describe(self):
        layout = "shared layout" if self.shared_layout else "new layout per task"
        return (f"{self.size}×{self.size}, {self.n_outer}+{self.n_inner} colours, "
                f"{self.n_tasks} tasks, {self.n_demos} demos × {self.demo_len} steps, "
                f"l2={self.l2:g}, {layout}")


_TWO = ("exact", "covariance")
REGIMES = (
    # demonstrations per task (8x8, 32 tasks), all four Hessian methods
    Regime("8x8-d1", size=8, n_demos=1),
    Regime("8x8-d2", size=8, n_demos=2),
    Regime("8x8-d4", size=8, n_demos=4),
    Regime("8x8-d16", size=8, n_demos=16, hessians=_TWO),
    # number of tasks, around the regime of the quick experiment (8x8, 4 demos)
    Regime("8x8-d4-T8", size=8, n_demos=4, n_tasks=8, hessians=_TWO),
    Regime("8x8-d4-T64", size=8, n_demos=4, n_tasks=64, hessians=_TWO),
    # MaxEnt's L2 prior on alpha
    Regime("8x8-d4-l2=1e-3", size=8, n_demos=4, l2=1e-3, hessians=_TWO),
    Regime("8x8-d4-l2=0.1", size=8, n_demos=4, l2=1e-1, hessians=_TWO),
    Regime("8x8-d4-l2=1", size=8, n_demos=4, l2=1.0, hessians=_TWO),
    # one object layout for all tasks (spec 6.3's assumption)
    Regime("8x8-d4-shared", size=8, n_demos=4, shared_layout=True, hessians=_TWO),
    # larger maps: demonstrations cover less of the state space
    Regime("16x16-d2", size=16, n_demos=2, n_tasks=24, hessians=_TWO),
    Regime("16x16-d8", size=16, n_demos=8, n_tasks=24, hessians=_TWO),
)

QUICK_REGIMES = (
    Regime("8x8-d4", size=8, n_demos=4, n_tasks=10, hessians=("exact", "covariance")),
)


TRUE_BASIS_MU = 1e-3


def _true_basis(regime, d):
    """L* of shape (d, n_outer): unit columns on the delta = 3 outer-colour features."""
    from elirl_ros.domains.objectworld import feature_index

    n_colours = regime.n_outer + regime.n_inner
    L = np.zeros((d, regime.n_outer))
    for c in range(regime.n_outer):
        L[feature_index(c, 3, n_colours), c] = 1.0
    return L


def regime_tasks(regime, seed):
    """Build the regime's tasks from ``seed`` (Objectworld generator, spec 6.1 / 6.3)."""
    from elirl_ros.domains.objectworld import objectworld_tasks, small_objectworld_tasks

    make = small_objectworld_tasks if regime.shared_layout else objectworld_tasks
    return make(regime.n_tasks, size=regime.size, n_outer=regime.n_outer,
                n_inner=regime.n_inner, n_demos=regime.n_demos, demo_len=regime.demo_len,
                seed=seed)


def _run_points(fits, points, hessian, order, seed):
    """Re-optimised and held rewards at 100 % for each grid point: (G, T, d) each."""
    T = len(fits)
    reopt, held, zero = [], [], []
    for point in points:
        variant = Variant("grid", hessian=hessian, **point)
        run = run_ordering(fits, order, variant, [T], seed)
        reopt.append(run["theta_reopt"][0])
        held.append(run["theta_elirl"][0])
        zero.append(run["zero_code"][0])
    return np.stack(reopt), np.stack(held), np.stack(zero)


def _describe_stats(values):
    mean, se = mean_se(values)
    return dict(mean=mean, se=se, median=float(np.median(values)), max=float(np.max(values)))


def study_regime(regime, grid=GRID, *, tune_seed=1000, eval_seed=0, n_orderings=3,
                 progress=_silent):
    """Study one regime (see module docstring); returns a JSON-able dict."""
    from elirl_ros.eval import normalised_reward_distance

    t0 = time.perf_counter()
    points = grid_points(grid)
    sets = {}
    for role, seed in (("tune", tune_seed), ("eval", eval_seed)):
        tasks = regime_tasks(regime, seed)
        fits = fit_tasks(tasks, regime.l2, MAXENT, seed=_child_seed(seed, 3))
        for h in regime.hessians:
            hessians_for(tasks, fits, h, MAXENT, seed=_child_seed(seed, 5))
        evaluators = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
        alpha = np.stack([f.alpha for f in fits])
        maxent = evaluate_tasks(evaluators, alpha[None], ("soft", "greedy"))
        sets[role] = dict(tasks=tasks, fits=fits, evaluators=evaluators,
                          maxent={p: v[0] for p, v in maxent.items()}, seed=seed)
    progress(f"regime {regime.name}: fitted {2 * regime.n_tasks} tasks "
             f"({time.perf_counter() - t0:.0f} s)")
    ev = sets["eval"]
    T = regime.n_tasks
    d = ev["fits"][0].alpha.shape[0]
    maxent_dist = np.array([normalised_reward_distance(t.mdp, t.theta_true, f.alpha)
                            for t, f in zip(ev["tasks"], ev["fits"])])
    out = dict(regime=dataclasses.asdict(regime), description=regime.describe(),
               n_states=int(ev["tasks"][0].mdp.n_states), n_features=int(d),
               maxent={p: _describe_stats(ev["maxent"][p]) for p in ("soft", "greedy")},
               maxent_tune_soft=float(np.mean(sets["tune"]["maxent"]["soft"])),
               maxent_distance=_describe_stats(maxent_dist),
               fit_seconds=float(np.mean([f.fit_seconds for f in ev["fits"]])),
               hessians={})
    for h in regime.hessians:
        order_rng = np.random.default_rng(_child_seed(eval_seed, 17))
        # Selection on the tuning tasks (one ordering).
        tu = sets["tune"]
        chosen, tune_mean, _ = select_by_validation(tu["fits"], tu["evaluators"], points, h,
                                                    tune_seed)
        # Whole grid on the evaluation tasks (one ordering): oracle + sensitivity.
        eval_order = order_rng.permutation(T)
        reopt_e, _, _ = _run_points(ev["fits"], points, h, eval_order, _child_seed(eval_seed, 2))
        grid_evd = evaluate_tasks(ev["evaluators"], reopt_e, ("soft",))["soft"]   # (G, T)
        oracle = int(np.argmin(grid_evd.mean(axis=1)))
        # Chosen and paper points over n_orderings orderings.
        cells = {}
        for label, point in (("chosen", points[chosen]), ("paper", PAPER)):
            variant = Variant(label, hessian=h, **point)
            orders = [eval_order] + [order_rng.permutation(T) for _ in range(n_orderings - 1)]
            runs = [run_ordering(ev["fits"], o, variant, [T], _child_seed(eval_seed, 2, i))
                    for i, o in enumerate(orders)]
            th_reopt = np.stack([r["theta_reopt"][0] for r in runs])     # (O, T, d)
            th_held = np.stack([r["theta_elirl"][0] for r in runs])
            vals = evaluate_tasks(ev["evaluators"], np.stack([th_reopt, th_held]),
                                  ("soft", "greedy"))
            per_task = {p: vals[p][0].mean(axis=0) for p in vals}         # reopt (T,)
            dist = np.array([np.mean([normalised_reward_distance(
                ev["tasks"][t].mdp, ev["tasks"][t].theta_true, th_reopt[o, t])
                for o in range(len(orders))]) for t in range(T)])
            cells[label] = dict(
                point=point,
                reopt={p: _describe_stats(per_task[p]) for p in per_task},
                held={p: _describe_stats(vals[p][1].mean(axis=0)) for p in vals},
                win_fraction=float(np.mean(per_task["soft"] < ev["maxent"]["soft"])),
                zero_code_fraction=float(np.mean([r["zero_code"][0] for r in runs])),
                distance=_describe_stats(dist),
                per_task_soft=per_task["soft"].tolist())
        # Encoding against the TRUE latent basis (the delta=3 outer-colour features):
        # separates a failure to learn L from a failure of the H-weighted encoding.
        true_basis = _true_basis(regime, d)
        th_true_basis = np.stack([true_basis @ encode(f.alpha, f.hessians[h], true_basis,
                                                      TRUE_BASIS_MU) for f in ev["fits"]])
        tb_evd = evaluate_tasks(ev["evaluators"], th_true_basis[None], ("soft",))["soft"][0]
        trace = np.array([np.trace(f.hessians[h]) / d for f in ev["fits"]])
        eff_rank = np.array([
            np.trace(f.hessians[h]) ** 2 / max(np.sum(f.hessians[h] ** 2), 1e-300)
            for f in ev["fits"]])
        out["hessians"][h] = dict(
            chosen=cells["chosen"], paper=cells["paper"],
            tune_grid=[dict(point=p, tune_soft=float(m)) for p, m in zip(points, tune_mean)],
            eval_grid=[dict(point=p, eval_soft=float(m))
                       for p, m in zip(points, grid_evd.mean(axis=1))],
            oracle=dict(point=points[oracle], eval_soft=float(grid_evd.mean(axis=1)[oracle])),
            true_basis=_describe_stats(tb_evd),
            hessian_trace_per_d=_describe_stats(trace),
            hessian_effective_rank=_describe_stats(eff_rank))
        progress(f"regime {regime.name}, {h}: chosen {points[chosen]} -> "
                 f"{cells['chosen']['reopt']['soft']['mean']:.3g} vs MaxEnt "
                 f"{out['maxent']['soft']['mean']:.3g} "
                 f"({time.perf_counter() - t0:.0f} s)")
    out["maxent_per_task_soft"] = ev["maxent"]["soft"].tolist()
    out["seconds"] = time.perf_counter() - t0
    return out


def _fmt(entry):
    return f"{entry['mean']:.3g} ± {entry['se']:.2g} ({entry['median']:.3g})"


def _point(p):
    return f"k={p['k']}, μ={p['mu']:g}, λ={p['lam']:g}"


def render(results, command, grid, seeds, notes=""):
    """Markdown of the regime study."""
    lines = ["# When does transfer help? ELIRL vs single-task MaxEnt IRL by regime", "",
             "Produced by:", "", "```", command, "```", "",
             "Objectworld (spec 6.1 generator, γ = 0.9). ELIRL re-optimised with all tasks "
             "trained vs single-task MaxEnt IRL (its alpha) on the same fits; soft EVD on the "
             "training layout, mean ± standard error over tasks (median in parentheses; each "
             "ELIRL task averaged over orderings). Hessians per demonstration (spec 1).", "",
             "Selection (cross-validation over tasks): for every regime and Hessian method, "
             f"the grid k ∈ {list(grid['k'])}, μ ∈ {list(grid['mu'])}, λ ∈ {list(grid['lam'])} "
             f"is run on a *tuning* task set (seed {seeds['tune']}) and the point with the "
             "lowest mean soft EVD is chosen; it is then evaluated on a disjoint *evaluation* "
             f"task set (seed {seeds['eval']}) over {seeds['orderings']} orderings. `paper` is "
             "k=5, μ=1, λ=1e-2. `oracle` is the grid's best point on the evaluation set itself "
             "(post hoc, one ordering; an upper bound, not a result).", "",
             "## Summary", "",
             "| regime | Hessian | MaxEnt | ELIRL chosen | chosen point | ELIRL paper | oracle "
             "(post hoc) | true L | wins | zero codes |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for h, c in r["hessians"].items():
            ch = c["chosen"]
            better = "**" if ch["reopt"]["soft"]["mean"] < r["maxent"]["soft"]["mean"] else ""
            lines.append(
                f"| {r['regime']['name']} | {h} | {_fmt(r['maxent']['soft'])} | "
                f"{better}{_fmt(ch['reopt']['soft'])}{better} | {_point(ch['point'])} | "
                f"{_fmt(c['paper']['reopt']['soft'])} | {c['oracle']['eval_soft']:.3g} "
                f"({_point(c['oracle']['point'])}) | {_fmt(c['true_basis'])} | "
                f"{100 * ch['win_fraction']:.0f} % | "
                f"{100 * ch['zero_code_fraction']:.0f} % |")
    lines += ["", "Bold: the CV-chosen ELIRL has a lower mean soft EVD than MaxEnt. `wins`: "
              "fraction of evaluation tasks where the chosen ELIRL's soft EVD is below MaxEnt's. "
              "`true L`: each task's alpha encoded (same H, mu = 1e-3) against the TRUE latent "
              "basis (unit columns on the δ = 3 outer-colour features, which span every true "
              "reward): if this is bad too, the H-weighted encoding, not the learned L, fails.",
              "", "![ratio](evd_ratio.png)", "", "## Regimes", ""]
    for r in results:
        lines += [f"### {r['regime']['name']}: {r['description']}", "",
                  f"|S| = {r['n_states']}, d = {r['n_features']}; MaxEnt soft "
                  f"{_fmt(r['maxent']['soft'])}, greedy {_fmt(r['maxent']['greedy'])}, worst task "
                  f"{r['maxent']['soft']['max']:.3g}; normalised reward distance of alpha to the "
                  f"truth {_fmt(r['maxent_distance'])}; fit {r['fit_seconds']:.2f} s per task.",
                  "",
                  "| Hessian | cell | point | soft EVD (re-opt) | greedy EVD (re-opt) | soft EVD "
                  "(held code) | worst task | distance to truth | median tr(H)/d | median "
                  "eff. rank of H |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for h, c in r["hessians"].items():
            for label in ("chosen", "paper"):
                cell = c[label]
                lines.append(
                    f"| {h} | {label} | {_point(cell['point'])} | {_fmt(cell['reopt']['soft'])} | "
                    f"{_fmt(cell['reopt']['greedy'])} | {_fmt(cell['held']['soft'])} | "
                    f"{cell['reopt']['soft']['max']:.3g} | {_fmt(cell['distance'])} | "
                    f"{c['hessian_trace_per_d']['median']:.3g} | "
                    f"{c['hessian_effective_rank']['median']:.3g} |")
        lines.append("")
    lines += _sensitivity(results, grid)
    if notes:
        lines += ["## Findings", "", notes.strip(), ""]
    return "\n".join(lines) + "\n"


def _sensitivity(results, grid):
    """Markdown: best evaluation-set soft EVD per value of k, mu and lam (post hoc)."""
    heads = ([f"k={k}" for k in grid["k"]] + [f"μ={m:g}" for m in grid["mu"]]
             + [f"λ={lam:g}" for lam in grid["lam"]])
    lines = ["## Sensitivity to k, μ, λ (post hoc, evaluation tasks, one ordering)", "",
             "Lowest mean soft EVD over the grid with one hyper-parameter fixed (the others "
             "free); compare with the MaxEnt column. Not used for any selection.", "",
             "| regime | Hessian | MaxEnt | " + " | ".join(heads) + " |",
             "|---" * (len(heads) + 3) + "|"]
    for r in results:
        for h, c in r["hessians"].items():
            cells = []
            for key, values in (("k", grid["k"]), ("mu", grid["mu"]), ("lam", grid["lam"])):
                for v in values:
                    vals = [e["eval_soft"] for e in c["eval_grid"]
                            if np.isclose(e["point"][key], v)]
                    cells.append(f"{min(vals):.3g}" if vals else "–")
            lines.append(f"| {r['regime']['name']} | {h} | {r['maxent']['soft']['mean']:.3g} | "
                         + " | ".join(cells) + " |")
    return lines + [""]


def _plot(results, out_dir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = ["exact", "covariance", "sampled", "identity"]
    names = [r["regime"]["name"] for r in results]
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(names)), 4))
    width = 0.2
    x = np.arange(len(names))
    for i, h in enumerate(methods):
        ratios = [r["hessians"][h]["chosen"]["reopt"]["soft"]["mean"] / r["maxent"]["soft"]["mean"]
                  if h in r["hessians"] else np.nan for r in results]
        ax.bar(x + (i - 1.5) * width, ratios, width, label=h)
    ax.axhline(1.0, color="k", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("mean soft EVD: ELIRL (CV-chosen) / MaxEnt")
    ax.set_title("below 1: ELIRL beats single-task MaxEnt IRL")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(out_dir, "evd_ratio.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(quick=False, out_dir="results/regimes", command="", progress=_silent, seed=None,
         notes="", overwrite=False, regimes=None, grid=None):
    """Run the study and write report.md, summary.json and evd_ratio.png."""
    report = os.path.join(out_dir, "report.md")
    if os.path.exists(report) and not overwrite:
        raise FileExistsError(f"{report} exists; refusing to overwrite (pass --overwrite)")
    regimes = regimes or (QUICK_REGIMES if quick else REGIMES)
    grid = grid or (QUICK_GRID if quick else GRID)
    eval_seed = 0 if seed is None else int(seed)
    seeds = dict(tune=eval_seed + 1000, eval=eval_seed, orderings=2 if quick else 3)
    results = []
    for regime in regimes:
        results.append(study_regime(regime, grid, tune_seed=seeds["tune"], eval_seed=eval_seed,
                                    n_orderings=seeds["orderings"], progress=progress))
    os.makedirs(out_dir, exist_ok=True)
    summary = dict(command=command, grid={k: list(v) for k, v in grid.items()}, seeds=seeds,
                   results=results)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    _plot(results, out_dir)
    with open(report, "w") as fh:
        fh.write(render(results, command, grid, seeds, notes))
    return summary
