"""
The continuous navigation experiment: ELIRL(AME-IRL) against single-task AME-IRL.

``python -m elirl_ros.experiments navigation [--quick]``.  The spec 6.6
protocol carried over to continuous tasks (:mod:`elirl_ros.domains.navigation`):

* every task is fitted once by AME-IRL (alpha_t); each Hessian method is
  computed at that alpha (``exact``, ``covariance``, ``perturbed``);
* for each random task ordering, the first p % of the tasks (p in {10, 30, 70,
  100}) update L (:func:`elirl_ros.experiments.protocol.run_ordering`, the same
  code as the discrete experiments); the rest are only encoded;
* every task is evaluated by the continuous EVD (:mod:`elirl_ros.eval.continuous`:
  true return of sequences planned under the true reward minus that of
  sequences planned under the learned reward, from held-out starts, same
  optimiser, bounds and restarts), for single-task AME-IRL (theta = alpha),
  ELIRL (theta = L s_t as learned) and ELIRL re-optimised (s_t re-encoded
  against the final L);
* reverse transfer: the normalised reward distance (spec 6.6) of the reward
  field on a grid of positions (zero velocity, zero action) right after a task
  was learned minus after all tasks;
* per-task times: AME-IRL fit (with and without its Hessian) and ELIRL's update;
* a regime sweep (demonstrations per task x action noise; 100 % trained, the
  default Hessian) for the regime note;
* reward-field pictures: true, single-task and ELIRL reward fields of a few
  tasks with the demonstrated paths and the paths re-planned under each reward.

EVD values are cached per (task, theta), so identical rewards (untrained tasks
at a checkpoint have ELIRL == re-optimised) are planned once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.ameirl import AMEIRL
from elirl_ros.core.base import ConvergenceWarning
from elirl_ros.domains.navigation import (NavigationConfig, NavigationTask, navigation_tasks,
                                          restart_inits)
from elirl_ros.eval.continuous import Plans, plan
from elirl_ros.eval.metrics import normalised_reward_distance
from elirl_ros.experiments.protocol import StudyFit, mean_se, run_ordering
from elirl_ros.plots import plot_reward_fields

__all__ = ["ContinuousVariant", "NavigationExperimentConfig", "get_navigation_config",
           "run_navigation", "write_navigation_report", "main"]


@dataclasses.dataclass(frozen=True)
class ContinuousVariant:
    """
    One ELIRL setting (duck-types :class:`~elirl_ros.experiments.protocol.Variant`).

    Attributes
    ----------
    name : str
    k : int
    mu : float
    lam : float
    hessian : str
        One of :data:`elirl_ros.core.ameirl.AME_HESSIAN_METHODS`.
    encoding : str
        Always ``"paper"`` here (protocol.Variant's other modes refit discrete tasks).
    revisit_rounds : int
        Always 0 here: no revisit of every task with the final basis
        (protocol.Variant.revisit_rounds).
    rho : float
        Always 0.0 here: the paper's L step, no row-sparse basis
        (protocol.Variant.rho).

    """

    name: str
    k: int
    mu: float
    lam: float
    hessian: str = "covariance"
    encoding: str = "paper"   # the paper's ELIRL encoding (protocol.Variant.encoding)
    revisit_rounds: int = 0   # no final revisit rounds (protocol.Variant.revisit_rounds)
    rho: float = 0.0          # the paper's L step (protocol.Variant.rho)


@dataclasses.dataclass(frozen=True)
class NavigationExperimentConfig:
    """
    Definition of one navigation run (see :func:`get_navigation_config`).

    Attributes
    ----------
    name : str
    n_tasks, n_orderings : int
    fractions : tuple of float
    seed : int
    domain : NavigationConfig
    variants : tuple of ContinuousVariant
    l2 : float
        AME-IRL prior weight.
    spread : float
        Noise std (action units) of the ``perturbed`` Hessian.
    regimes : tuple of (n_demos, noise)
    regime_tasks : int
    n_fields : int
        Tasks drawn in the reward-field picture.

    """

    name: str = "navigation"
    n_tasks: int = 20
    n_orderings: int = 2
    fractions: Tuple[float, ...] = (0.1, 0.3, 0.7, 1.0)
    seed: int = 0
    domain: NavigationConfig = NavigationConfig(n_demos=2, noise=0.1, n_eval_starts=3)
    variants: Tuple[ContinuousVariant, ...] = (
        ContinuousVariant("covariance", k=4, mu=0.1, lam=0.1, hessian="covariance"),
        ContinuousVariant("exact", k=4, mu=0.1, lam=0.1, hessian="exact"),
        ContinuousVariant("perturbed", k=4, mu=0.1, lam=0.1, hessian="perturbed"),
    )
    l2: float = 1e-2
    spread: float = 0.5
    regimes: Tuple[Tuple[int, float], ...] = ((1, 0.1), (2, 0.0), (2, 0.3), (6, 0.1))
    regime_tasks: int = 12
    n_fields: int = 3

    def n_train(self, fraction: float) -> int:
        """Tasks that update L at ``fraction`` (at least 1)."""
        return max(1, int(round(fraction * self.n_tasks)))

    def to_dict(self) -> dict:
        """JSON-serialisable form."""
        out = dataclasses.asdict(self)
        out["domain"] = dataclasses.asdict(self.domain)
        return out


def get_navigation_config(quick: bool = False) -> NavigationExperimentConfig:
    """Full run (about 10 min on one core) or ``quick`` (well under 2 minutes)."""
    if not quick:
        return NavigationExperimentConfig()
    return NavigationExperimentConfig(
        name="navigation_quick", n_tasks=6, n_orderings=1, fractions=(0.5, 1.0),
        domain=NavigationConfig(grid=3, horizon=15, k=3, n_demos=2, noise=0.1,
                                n_eval_starts=2, n_restarts=2),
        variants=(ContinuousVariant("covariance", k=3, mu=0.1, lam=0.1, hessian="covariance"),
                  ContinuousVariant("exact", k=3, mu=0.1, lam=0.1, hessian="exact")),
        regimes=((1, 0.1),), regime_tasks=4, n_fields=2)


def _silent(message: str) -> None:
    pass


def _stats(values) -> dict:
    values = np.asarray(values, dtype=float).reshape(-1)
    mean, se = mean_se(values)
    return dict(mean=mean, se=se, median=float(np.median(values)), min=float(values.min()),
                max=float(values.max()))


class _Evaluator:
    """Continuous EVD with the true-reward plans and a per-(task, theta) cache."""

    def __init__(self, tasks: Sequence[NavigationTask], config: NavigationConfig, seed: int):
        self.tasks = tasks
        self.config = config
        self.inits = restart_inits(config, seed)
        self.optimal = [self._plan(t, t.theta_true) for t in tasks]
        self.cache: Dict[Tuple[int, bytes], float] = {}

    def _plan(self, t: NavigationTask, theta: np.ndarray) -> Plans:
        return plan(t.task, theta, t.theta_true, t.eval_starts, self.config.horizon,
                    inits=self.inits, u_max=self.config.u_max)

    def evd(self, i: int, theta: np.ndarray) -> float:
        key = (i, np.asarray(theta, dtype=np.float64).tobytes())
        if key not in self.cache:
            learned = self._plan(self.tasks[i], theta)
            self.cache[key] = float(np.mean(self.optimal[i].true_return - learned.true_return))
        return self.cache[key]


def _field_features(config: NavigationConfig, task, n: int = 25):
    lin = np.linspace(-1.3 * config.extent, 1.3 * config.extent, n)
    px, py = np.meshgrid(lin, lin, indexing="xy")
    states = np.zeros((n * n, task.state_dim))
    states[:, 0], states[:, 1] = px.ravel(), py.ravel()
    feats = task.features.values(states, np.zeros((n * n, task.action_dim)))
    return lin, feats


def fit_all(tasks: Sequence[NavigationTask], methods: Sequence[str], l2: float, spread: float,
            progress: Callable[[str], None] = _silent) -> List[StudyFit]:
    """Fit every task once (identity) and compute each Hessian method at its alpha."""
    fits = []
    for i, t in enumerate(tasks):
        demos = list(t.demos)
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            fit = AMEIRL("identity", l2=l2).fit(t.task, demos)
        fit_s = time.perf_counter() - t0
        hessians, seconds = {}, {}
        for method in methods:
            t1 = time.perf_counter()
            hessians[method] = AMEIRL(method, l2=l2, spread=spread if method == "perturbed"
                                      else 1.0, seed=i).hessian_at(t.task, demos, fit.alpha)
            seconds[method] = time.perf_counter() - t1
        fits.append(StudyFit(alpha=fit.alpha, hessians=hessians, fit_seconds=fit_s,
                             hessian_seconds=seconds, converged=fit.converged and not caught,
                             iterations=fit.iterations, n_demos=fit.n_demos))
    progress(f"fitted {len(tasks)} tasks with AME-IRL ({', '.join(methods)} Hessians)")
    return fits


def run_navigation(config: NavigationExperimentConfig,
                   progress: Callable[[str], None] = _silent):
    """
    Run the protocol (module docstring).

    Parameters
    ----------
    config : NavigationExperimentConfig
        The run's definition.
    progress : callable(str)
        Receives progress lines.

    Returns
    -------
    summary : dict
        JSON-serialisable tables.
    raw : dict of str -> ndarray
        Per-task arrays.
    fields : dict
        What the reward-field picture draws.

    """
    t_total = time.perf_counter()
    tasks, basis = navigation_tasks(config.n_tasks, config.domain, seed=config.seed)
    progress(f"generated {len(tasks)} navigation tasks (d={tasks[0].task.n_features}, "
             f"T={config.domain.horizon}, {config.domain.n_demos} demos, "
             f"noise {config.domain.noise:g})")
    methods = sorted({v.hessian for v in config.variants})
    fits = fit_all(tasks, methods, config.l2, config.spread, progress)
    ev = _Evaluator(tasks, config.domain, seed=config.seed + 1)
    T = len(tasks)
    single = np.array([ev.evd(i, fits[i].alpha) for i in range(T)])
    progress(f"single-task AME-IRL: mean EVD {single.mean():.3f}")
    checkpoints = [config.n_train(f) for f in config.fractions]
    orders = np.stack([np.random.default_rng([config.seed, 1, o]).permutation(T)
                       for o in range(config.n_orderings)])
    lin, grid_feats = _field_features(config.domain, tasks[0].task)
    raw = {"alpha": np.stack([f.alpha for f in fits]),
           "theta_true": np.stack([t.theta_true for t in tasks]),
           "evd/single": single, "orders": orders,
           "fit_seconds": np.array([f.fit_seconds for f in fits])}
    variants = {}
    final_theta = {}
    for variant in config.variants:
        runs = [run_ordering(fits, order, variant, checkpoints, seed=config.seed + 7 * o)
                for o, order in enumerate(orders)]
        stack = {key: np.stack([r[key] for r in runs]) for key in runs[0]}
        vs = {"variant": dataclasses.asdict(variant), "evd": {}, "reverse_transfer": {},
              "time": {}}
        for method, key in (("elirl", "theta_elirl"), ("elirl_reopt", "theta_reopt")):
            vals = np.array([[[ev.evd(i, stack[key][o, c, i]) for i in range(T)]
                              for c in range(len(checkpoints))] for o in range(len(orders))])
            raw[f"evd/{variant.name}/{method}"] = vals
            vs["evd"][method] = {}
            for c, frac in enumerate(config.fractions):
                entry = _stats(vals[:, c, :].mean(axis=0))
                entry["per_ordering_mean"] = vals[:, c, :].mean(axis=1).tolist()
                entry["n_trained"] = checkpoints[c]
                vs["evd"][method][f"{frac:g}"] = entry
            if checkpoints[-1] == T:
                rt = np.array([[normalised_reward_distance(
                    grid_feats, tasks[i].theta_true, stack["theta_learned"][o, i])
                    - normalised_reward_distance(grid_feats, tasks[i].theta_true,
                                                 stack[key][o, -1, i])
                    for i in range(T)] for o in range(len(orders))])
                raw[f"reverse_transfer/{variant.name}/{method}"] = rt
                vs["reverse_transfer"][method] = _stats(rt.mean(axis=0))
        obs = np.nanmean(stack["observe_seconds"], axis=0)
        hs = np.array([f.hessian_seconds[variant.hessian] for f in fits])
        vs["time"] = {"elirl_update": _stats(obs),
                      "fit_with_hessian": _stats(raw["fit_seconds"] + hs),
                      "elirl_update_with_fit": _stats(obs + raw["fit_seconds"] + hs)}
        final_theta[variant.name] = stack["theta_reopt"][0, -1]
        variants[variant.name] = vs
        last = vs["evd"]["elirl_reopt"][f"{config.fractions[-1]:g}"]["mean"]
        progress(f"variant {variant.name}: evaluated {len(orders)} orderings; re-optimised "
                 f"EVD at 100 %: {last:.3f}")
    regimes = _run_regimes(config, progress)
    summary = {
        "name": config.name, "config": config.to_dict(), "n_features": tasks[0].task.n_features,
        "checkpoints": checkpoints,
        "single": {"evd": _stats(single), "time": {"fit": _stats(raw["fit_seconds"])},
                   "converged_fraction": float(np.mean([f.converged for f in fits])),
                   "optimal_return": _stats([o.true_return.mean() for o in ev.optimal])},
        "variants": variants, "regimes": regimes, "basis_true": basis.tolist(),
        "n_evd_plans": len(ev.cache),
    }
    first = config.variants[0].name
    fields = {"lin": lin, "grid_features": grid_feats, "tasks": tasks[:config.n_fields],
              "n_tasks": len(tasks), "option": f"n_fields={config.n_fields}",
              "theta": {"true": [t.theta_true for t in tasks[:config.n_fields]],
                        "single-task AME-IRL": [f.alpha for f in fits[:config.n_fields]],
                        f"ELIRL re-opt. [{first}]": list(final_theta[first][:config.n_fields])},
              "evaluator": ev}
    summary["total_seconds"] = time.perf_counter() - t_total
    return summary, raw, fields


def _run_regimes(config: NavigationExperimentConfig, progress) -> List[dict]:
    """Single-task vs ELIRL re-optimised (100 % trained, 1 ordering) per regime."""
    variant = config.variants[0]
    out = []
    for n_demos, noise in config.regimes:
        domain = dataclasses.replace(config.domain, n_demos=n_demos, noise=noise)
        tasks, _ = navigation_tasks(config.regime_tasks, domain, seed=config.seed + 100)
        fits = fit_all(tasks, [variant.hessian], config.l2, config.spread)
        ev = _Evaluator(tasks, domain, seed=config.seed + 1)
        T = len(tasks)
        single = np.array([ev.evd(i, f.alpha) for i, f in enumerate(fits)])
        run = run_ordering(fits, np.arange(T), variant, [T], seed=config.seed)
        reopt = np.array([ev.evd(i, run["theta_reopt"][0, i]) for i in range(T)])
        entry = {"n_demos": n_demos, "noise": noise, "hessian": variant.hessian,
                 "single": _stats(single), "elirl_reopt": _stats(reopt),
                 "ratio": float(reopt.mean() / single.mean()) if single.mean() else float("nan")}
        out.append(entry)
        progress(f"regime {n_demos} demos, noise {noise:g}: single {single.mean():.3f}, "
                 f"ELIRL re-opt. {reopt.mean():.3f}")
    return out


# ---------------------------------------------------------------------- #
# report
def _cell(entry: dict) -> str:
    return f"{entry['mean']:.3f} ± {entry['se']:.3f}"


def _ms(entry: dict) -> str:
    return f"{1e3 * entry['mean']:.1f} ± {1e3 * entry['se']:.1f}"


def render_markdown(summary: dict, command: str, notes: str = "") -> str:
    """Render the report's Markdown."""
    cfg = summary["config"]
    dom = cfg["domain"]
    fr = [f"{f:g}" for f in cfg["fractions"]]
    lines = [f"# {summary['name']}: ELIRL(AME-IRL) vs single-task AME-IRL", "",
             f"Command: `{command}`", "",
             f"{cfg['n_tasks']} tasks, {cfg['n_orderings']} orderings, seed {cfg['seed']}; "
             f"{dom['dynamics']} (dt {dom['dt']:g}), {dom['grid']}x{dom['grid']} bumps "
             f"(width {dom['width']:g}) + control cost: d = {summary['n_features']}; true basis "
             f"k = {dom['k']}; {dom['n_demos']} demonstrations of T = {dom['horizon']} per task, "
             f"action noise {dom['noise']:g}; EVD from {dom['n_eval_starts']} held-out starts, "
             f"{dom['n_restarts']} optimiser restarts, |u| <= {dom['u_max']:g}. AME-IRL prior "
             f"l2 = {cfg['l2']:g}. Mean true return of the true reward's plans: "
             f"{summary['single']['optimal_return']['mean']:.2f} (EVD is on that scale). "
             f"Total {summary['total_seconds']:.0f} s.", "",
             "## Continuous EVD (mean ± s.e. over tasks, averaged over orderings; lower is "
             "better)", "",
             "| method | " + " | ".join(f"{100 * float(f):g} % trained" for f in fr) + " |",
             "|---|" + "---|" * len(fr),
             "| single-task AME-IRL | " + " | ".join([_cell(summary["single"]["evd"])] * len(fr))
             + " |"]
    for name, vs in summary["variants"].items():
        v = vs["variant"]
        for method, label in (("elirl", "ELIRL"), ("elirl_reopt", "ELIRL re-optimised")):
            lines.append(f"| {label} [{name}: H={v['hessian']}, k={v['k']}, mu={v['mu']:g}, "
                         f"lam={v['lam']:g}] | "
                         + " | ".join(_cell(vs["evd"][method][f]) for f in fr) + " |")
    lines += ["", "Per-ordering means (re-optimised, 100 %): " + "; ".join(
        f"{name}: " + ", ".join(f"{x:.3f}" for x in vs["evd"]["elirl_reopt"][fr[-1]]
                                ["per_ordering_mean"])
        for name, vs in summary["variants"].items()), "",
        "## Reverse transfer (reward-field distance right after learning minus after all "
        "tasks; positive = later tasks helped)", "",
        "| variant | ELIRL | ELIRL re-optimised |", "|---|---|---|"]
    for name, vs in summary["variants"].items():
        rt = vs["reverse_transfer"]
        if rt:
            lines.append(f"| {name} | {_cell(rt['elirl'])} | {_cell(rt['elirl_reopt'])} |")
    lines += ["", "## Per-task time (ms, mean ± s.e.)", "",
              f"Single-task AME-IRL fit (optimisation only): "
              f"{_ms(summary['single']['time']['fit'])}; converged fraction "
              f"{summary['single']['converged_fraction']:.2f}.", "",
              "| variant | fit + Hessian | ELIRL update | update incl. fit |", "|---|---|---|---|"]
    for name, vs in summary["variants"].items():
        t = vs["time"]
        lines.append(f"| {name} | {_ms(t['fit_with_hessian'])} | {_ms(t['elirl_update'])} "
                     f"| {_ms(t['elirl_update_with_fit'])} |")
    lines += ["", "## Regimes (100 % trained, one ordering, "
              f"{cfg['regime_tasks']} tasks, variant `{cfg['variants'][0]['name']}`)", "",
              "| demos/task | noise | single-task EVD | ELIRL re-opt. EVD | ratio |",
              "|---|---|---|---|---|"]
    for r in summary["regimes"]:
        lines.append(f"| {r['n_demos']} | {r['noise']:g} | {_cell(r['single'])} | "
                     f"{_cell(r['elirl_reopt'])} | {r['ratio']:.2f} |")
    lines += ["", "Plots: `evd.png` (EVD against % of tasks trained), `reward_fields.png` "
              "(true, single-task and ELIRL reward fields with demonstrated paths (white) and "
              "paths re-planned from the held-out starts under each reward (black))."]
    if summary.get("label"):
        lines = [f"**{summary['label']}**", ""] + lines
    if notes:
        lines += ["", "## Notes", "", notes.strip()]
    return "\n".join(lines) + "\n"


def _plot_evd(summary: dict, out_dir: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = summary["config"]
    fr = [float(f) for f in cfg["fractions"]]
    x = 100 * np.array(fr)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    s = summary["single"]["evd"]
    ax.axhline(s["mean"], color="k", ls="--", label="single-task AME-IRL")
    ax.axhspan(s["mean"] - s["se"], s["mean"] + s["se"], color="k", alpha=0.1)
    for name, vs in summary["variants"].items():
        for method, ls in (("elirl", "-"), ("elirl_reopt", ":")):
            tab = vs["evd"][method]
            ax.errorbar(x, [tab[f"{f:g}"]["mean"] for f in fr],
                        yerr=[tab[f"{f:g}"]["se"] for f in fr], ls=ls, marker="o", capsize=3,
                        label=f"{'ELIRL' if method == 'elirl' else 'ELIRL re-opt.'} [{name}]")
    ax.set_xlabel("% of tasks trained")
    ax.set_ylabel("continuous EVD")
    ax.set_xticks(x)
    ax.set_title(summary["name"])
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = os.path.join(out_dir, "evd.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_navigation_report(summary: dict, raw: dict, fields: dict, out_dir: str,
                            command: str, notes: str = "", overwrite: bool = False) -> str:
    """Write report.md, summary.json, raw.npz and the plots into ``out_dir``."""
    path = os.path.join(out_dir, "report.md")
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, sort_keys=True)
    np.savez_compressed(os.path.join(out_dir, "raw.npz"), **raw)
    _plot_evd(summary, out_dir)
    plot_reward_fields(fields, os.path.join(out_dir, "reward_fields.png"))
    with open(path, "w") as fh:
        fh.write(render_markdown(summary, command, notes))
    return path


def main(quick: bool, out_dir: Optional[str], command: str, progress=_silent,
         seed: Optional[int] = None, notes: str = "", overwrite: bool = False) -> str:
    """Entry point used by ``python -m elirl_ros.experiments navigation``."""
    config = get_navigation_config(quick)
    if seed is not None:
        config = dataclasses.replace(config, seed=seed)
    out_dir = out_dir or os.path.join("results", config.name)
    if os.path.exists(os.path.join(out_dir, "report.md")) and not overwrite:
        raise FileExistsError(f"{out_dir}/report.md exists; pass --overwrite to replace it")
    summary, raw, fields = run_navigation(config, progress)
    return write_navigation_report(summary, raw, fields, out_dir, command, notes, overwrite)
