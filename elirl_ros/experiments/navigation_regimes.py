"""
Navigation regime grid: where ELIRL(AME-IRL) transfer holds, and the suspects of where not.

``python -m elirl_ros.experiments.navigation_regimes [--quick] [--out DIR]`` (issue 24
item 3; exploratory: the variants below were chosen to test the issue's suspects,
so these numbers are design data, not the confirmatory run of issue 25's protocol).

For each regime (demonstrations per task x action noise), each world (the seed of
:func:`~elirl_ros.domains.navigation.navigation_tasks`: its own true basis, tasks,
demonstrations and held-out starts) and each task ordering:

* every task is fitted once by AME-IRL (``covariance`` Hessian, l2 = 1e-2), as in
  :mod:`elirl_ros.experiments.navigation`;
* every ELIRL variant sees all tasks (100 % trained) and re-optimises every code
  against the final L (:func:`~elirl_ros.experiments.protocol.run_ordering`);
* the EVD of a reward is the true return lost by planning under it from the
  held-out starts; the reference plan under the true reward starts from the
  usual restarts AND from every evaluated reward's plan at that start (plans
  warm-started from each other), so the reference is at least as good as any
  plan it is compared with and no EVD is negative from a weak reference.  The
  EVD with the usual 3-restart reference is kept too (``weak``), with the count
  of tasks whose weak EVD is below -0.5;
* per task: ELIRL minus single-task EVD (orderings averaged in the world),
  pooled over worlds: mean +- s.e. over tasks (paired).

Variants (k, mu, lam of the navigation experiment: 4, 0.1, 0.1):

* ``paper``: the navigation experiment's ELIRL;
* ``summed``: each task's Hessian times its number of demonstrations (the
  observed information of all of them instead of the per-demonstration one:
  the suspect "the Hessian's scale with the number of demonstrations");
* ``normalised``: each task's alpha divided by its fitted control weight c and
  its Hessian times c^2 (the same quadratic model in units where c = 1; the
  suspect "theta's scale follows the noise while mu and lam are absolute").
  Planning is invariant to a positive scale of the reward, so its EVD needs no
  scaling back;
* on request (``--variant``): ``both`` (normalised and summed) and ``kK``
  (the paper's with k = K, e.g. ``k6``: the suspect "k against the true rank",
  which is 4).

Suspects measured per regime: the fitted control weight (true 0.2), the mean
trace of the per-demonstration Hessian, and the fraction of re-optimised rewards
outside the feasible set of their own demonstrations (``-H_r`` not positive
definite: the Laplace model at theta = L s undefined).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np

from elirl_ros.core.ameirl import NotNegativeDefiniteError, demo_terms, laplace_log_likelihood
from elirl_ros.core.continuous import optimise_actions, reward_and_gradient
from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks, restart_inits
from elirl_ros.experiments.navigation import ContinuousVariant, fit_all
from elirl_ros.experiments.protocol import mean_se, run_ordering

__all__ = ["StudyConfig", "get_study_config", "run_cell", "run_study", "render_markdown",
           "main"]

VARIANTS = ("paper", "summed", "normalised")
#: Further variants ``--variant`` accepts (module docstring); ``kK`` for any K >= 1 too.
EXTRA_VARIANTS = ("both",)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """The grid: regimes, worlds, tasks per world, orderings, dynamics."""

    regimes: Tuple[Tuple[int, float], ...] = tuple(
        (n, s) for n in (1, 2, 6) for s in (0.0, 0.1, 0.3))
    worlds: Tuple[int, ...] = (0, 1, 2)
    n_tasks: int = 12
    n_orderings: int = 2
    dynamics: str = "point_mass"
    horizon: int = 30
    n_restarts: int = 3
    k: int = 4
    mu: float = 0.1
    lam: float = 0.1
    l2: float = 1e-2
    variants: Tuple[str, ...] = VARIANTS
    #: the worlds were never used by a design step (issue 25's protocol): the report says so
    confirmatory: bool = False


def get_study_config(quick: bool = False, dynamics: str = "point_mass") -> StudyConfig:
    """Return the default grid, or a small one (``quick``: 2 regimes, 1 world, 4 tasks)."""
    if quick:
        return StudyConfig(regimes=((2, 0.1), (6, 0.1)), worlds=(0,), n_tasks=4,
                           n_orderings=1, dynamics=dynamics, horizon=15, n_restarts=2)
    return StudyConfig(dynamics=dynamics)


def _variant_fits(fits, tasks, name: str):
    """Return the per-task fits a variant hands ELIRL (module docstring)."""
    if name not in ("summed", "normalised", "both"):
        return fits                              # paper, kK
    out = []
    for f, t in zip(fits, tasks):
        alpha, scale = f.alpha, 1.0
        if name in ("summed", "both"):
            scale = float(len(t.demos))
        if name in ("normalised", "both"):
            c = float(f.alpha[-1])               # the control_cost weight
            c = c if c > 0 else 1.0              # (feasible fits have c > 0 here)
            alpha, scale = f.alpha / c, scale * c * c
        hess = {m: h * scale for m, h in f.hessians.items()}
        out.append(dataclasses.replace(f, alpha=alpha, hessians=hess))
    return out


def _feasible(task, theta: np.ndarray) -> bool:
    """Whether ``-H_r`` is positive definite at theta for every demonstration of task."""
    batches, _ = demo_terms(task.task, list(task.demos))
    try:
        laplace_log_likelihood(theta, batches, need_grad=False)
    except NotNegativeDefiniteError:
        return False
    return True


def _plans(task, theta, inits, config: NavigationConfig) -> List[np.ndarray]:
    return [optimise_actions(task.task, theta, x0, config.horizon, inits=inits,
                             u_max=config.u_max)[0] for x0 in task.eval_starts]


def _true_return(task, x0, u) -> float:
    return float(reward_and_gradient(task.task, task.theta_true, x0, u)[0])


def task_evds(task, thetas: Sequence[np.ndarray], inits, config: NavigationConfig
              ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return the (strong, weak) EVD of each reward on one task, arrays of len(thetas).

    Strong: the reference under the true reward is optimised from the restarts and
    from every reward's plan at that start; weak: from the restarts only.
    """
    plans = [_plans(task, th, inits, config) for th in thetas]
    strong, weak = np.zeros(len(thetas)), np.zeros(len(thetas))
    for s, x0 in enumerate(task.eval_starts):
        base, _ = optimise_actions(task.task, task.theta_true, x0, config.horizon,
                                   inits=inits, u_max=config.u_max)
        ref_weak = _true_return(task, x0, base)
        warm = list(inits) + [p[s] for p in plans]
        best, _ = optimise_actions(task.task, task.theta_true, x0, config.horizon,
                                   inits=warm, u_max=config.u_max)
        ref = max(ref_weak, _true_return(task, x0, best))
        for j, p in enumerate(plans):
            r = _true_return(task, x0, p[s])
            strong[j] += (ref - r) / len(task.eval_starts)
            weak[j] += (ref_weak - r) / len(task.eval_starts)
    return strong, weak


def run_cell(cfg: StudyConfig, n_demos: int, noise: float, world: int) -> Dict[str, Any]:
    """One regime in one world: per-task EVDs of single-task and every variant, suspects."""
    domain = NavigationConfig(dynamics=cfg.dynamics, horizon=cfg.horizon, n_demos=n_demos,
                              noise=noise, n_eval_starts=3, n_restarts=cfg.n_restarts)
    tasks, _ = navigation_tasks(cfg.n_tasks, domain, seed=1000 + world)
    fits = fit_all(tasks, ["covariance"], cfg.l2, 1.0)
    T = len(tasks)
    orders = [np.random.default_rng([world, 1, o]).permutation(T)
              for o in range(cfg.n_orderings)]
    thetas: Dict[str, np.ndarray] = {"single": np.stack([f.alpha for f in fits])[None]}
    feasible: Dict[str, float] = {}
    for name in cfg.variants:
        k = int(name[1:]) if name[:1] == "k" and name[1:].isdigit() else cfg.k
        variant = ContinuousVariant(name, k=k, mu=cfg.mu, lam=cfg.lam, hessian="covariance")
        vf = _variant_fits(fits, tasks, name)
        runs = [run_ordering(vf, order, variant, [T], seed=world + 7 * o)["theta_reopt"][0]
                for o, order in enumerate(orders)]
        thetas[name] = np.stack(runs)                                     # (O, T, d)
        feasible[name] = float(np.mean([_feasible(tasks[i], th[i])
                                        for th in thetas[name] for i in range(T)]))
    inits = restart_inits(domain, seed=world + 1)
    names = list(thetas)
    strong = {n: np.zeros((thetas[n].shape[0], T)) for n in names}
    weak = {n: np.zeros((thetas[n].shape[0], T)) for n in names}
    for i, t in enumerate(tasks):
        flat = [(n, o) for n in names for o in range(thetas[n].shape[0])]
        st, wk = task_evds(t, [thetas[n][o, i] for n, o in flat], inits, domain)
        for j, (n, o) in enumerate(flat):
            strong[n][o, i], weak[n][o, i] = st[j], wk[j]
    return {"n_demos": n_demos, "noise": noise, "world": world,
            "strong": {n: v.mean(axis=0).tolist() for n, v in strong.items()},
            "weak": {n: v.mean(axis=0).tolist() for n, v in weak.items()},
            "control_weight": [float(f.alpha[-1]) for f in fits],
            "hessian_trace": [float(np.trace(f.hessians["covariance"])) for f in fits],
            "feasible": feasible}


def _summary(cells: List[dict], cfg: StudyConfig) -> List[dict]:
    out = []
    for n_demos, noise in cfg.regimes:
        mine = [c for c in cells if c["n_demos"] == n_demos and c["noise"] == noise]
        single = np.concatenate([c["strong"]["single"] for c in mine])
        row = {"n_demos": n_demos, "noise": noise, "n_tasks": int(single.size),
               "single": mean_se(single),
               "weak_negative": int(sum(np.sum(np.array(v) < -0.5) for c in mine
                                        for v in c["weak"].values())),
               "strong_min": float(min(min(v) for c in mine for v in c["strong"].values())),
               "control_weight": float(np.mean([c["control_weight"] for c in mine])),
               "hessian_trace": float(np.mean([c["hessian_trace"] for c in mine])),
               "variants": {}}
        for name in cfg.variants:
            ev = np.concatenate([c["strong"][name] for c in mine])
            diff = ev - single
            row["variants"][name] = {
                "evd": mean_se(ev), "diff": mean_se(diff),
                "ratio": float(ev.mean() / single.mean()) if single.mean() else float("nan"),
                "feasible": float(np.mean([c["feasible"][name] for c in mine]))}
        out.append(row)
    return out


def run_study(cfg: StudyConfig, progress=print) -> dict:
    """Run every cell of the grid; return the JSON-serialisable summary."""
    t0 = time.perf_counter()
    cells = []
    for n_demos, noise in cfg.regimes:
        for world in cfg.worlds:
            cells.append(run_cell(cfg, n_demos, noise, world))
            progress(f"[{time.perf_counter() - t0:7.1f} s] {cfg.dynamics} {n_demos} demos, "
                     f"noise {noise:g}, world {world}: single "
                     f"{np.mean(cells[-1]['strong']['single']):.3f}, " + ", ".join(
                         f"{v} {np.mean(cells[-1]['strong'][v]):.3f}" for v in cfg.variants))
    return {"config": dataclasses.asdict(cfg), "cells": cells, "regimes": _summary(cells, cfg),
            "seconds": time.perf_counter() - t0}


def _stage(cfg: dict) -> str:
    """Return how the report's worlds relate to design (issue 25's protocol)."""
    if cfg.get("confirmatory"):
        return (f"Confirmatory: worlds {list(cfg['worlds'])} were used by no design step "
                "(design used worlds 0-2); the variants were fixed before the run.")
    return "Exploratory (design data)."


def _verdict(diff) -> str:
    """Return better (below by > 2 s.e.), worse (above by > 1 s.e.) or same."""
    mean, se = diff
    return "better" if mean < -2 * se else ("worse" if mean > se else "same")


def _pm(ms) -> str:
    return f"{ms[0]:.2f} ± {ms[1]:.2f}"


def render_markdown(summary: dict, command: str) -> str:
    """Render the regime table: single-task, every variant's EVD and paired difference."""
    cfg = summary["config"]
    variants = cfg.get("variants", VARIANTS)
    lines = [f"# Navigation regime grid ({cfg['dynamics']})", "", f"Command: `{command}`", "",
             f"{len(cfg['worlds'])} worlds x {cfg['n_tasks']} tasks, {cfg['n_orderings']} "
             f"orderings, T = {cfg['horizon']}, k = {cfg['k']}, mu = {cfg['mu']:g}, lam = "
             f"{cfg['lam']:g}, covariance Hessian; EVD with the warm-started reference "
             f"(module docstring of `elirl_ros.experiments.navigation_regimes`); paired "
             f"differences ELIRL re-optimised minus single-task per task (orderings averaged), "
             f"mean ± s.e. over tasks. {_stage(cfg)} {summary['seconds']:.0f} s.",
             "", "| demos | noise | single-task EVD | " + " | ".join(
                 f"{v} EVD | {v} − single" for v in variants) + " |",
             "|---|---|---|" + "---|---|" * len(variants)]
    for r in summary["regimes"]:
        cells = [f"{_pm(r['variants'][v]['evd'])} | **{_pm(r['variants'][v]['diff'])}** "
                 f"({_verdict(r['variants'][v]['diff'])})" for v in variants]
        lines.append(f"| {r['n_demos']} | {r['noise']:g} | {_pm(r['single'])} | "
                     + " | ".join(cells) + " |")
    lines += ["", "Target (issue 24: never worse than single-task by more than one s.e., "
              "better by more than two in at least half the regimes), per variant:", ""]
    n = len(summary["regimes"])
    for v in variants:
        verdicts = [_verdict(r["variants"][v]["diff"]) for r in summary["regimes"]]
        better, worse = verdicts.count("better"), verdicts.count("worse")
        met = worse == 0 and 2 * better >= n
        lines.append(f"* `{v}`: better in {better} of {n} regimes (needs {-(-n // 2)}), worse "
                     f"in {worse} (needs 0): **{'met' if met else 'not met'}**.")
    lines += ["", "Suspects per regime:", "",
              "| demos | noise | fitted control weight (true 0.2) | per-demo Hessian trace | "
              + " | ".join(f"{v}: feasible θ" for v in variants)
              + " | weak EVD < −0.5 (count) | min strong EVD |",
              "|---|---|---|---|" + "---|" * len(variants) + "---|---|"]
    for r in summary["regimes"]:
        lines.append(f"| {r['n_demos']} | {r['noise']:g} | {r['control_weight']:.2f} | "
                     f"{r['hessian_trace']:.3g} | "
                     + " | ".join(f"{100 * r['variants'][v]['feasible']:.0f} %"
                                  for v in variants)
                     + f" | {r['weak_negative']} | {r['strong_min']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """Command line (module docstring)."""
    p = argparse.ArgumentParser(prog="python -m elirl_ros.experiments.navigation_regimes",
                                description=__doc__.split("\n")[1])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--dynamics", default="point_mass", choices=("point_mass", "unicycle"))
    p.add_argument("--regime", action="append", default=None,
                   help="DEMOSxNOISE, e.g. 2x0.1 (repeatable; default the 9-regime grid)")
    p.add_argument("--worlds", type=int, default=None, help="number of worlds (seeds 0..N-1)")
    p.add_argument("--tasks", type=int, default=None)
    p.add_argument("--variant", action="append", default=None,
                   help=f"ELIRL variant (repeatable; default {', '.join(VARIANTS)}): one of "
                        f"{', '.join(VARIANTS + EXTRA_VARIANTS)} or kK (k = K)")
    p.add_argument("--first-world", type=int, default=None,
                   help="worlds W..W+N-1 instead of 0..N-1 (fresh worlds for a confirmatory run)")
    p.add_argument("--confirmatory", action="store_true",
                   help="label the report confirmatory: its worlds were used by no design step")
    p.add_argument("--out", default=None)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    cfg = get_study_config(args.quick, args.dynamics)
    if args.regime:
        cfg = dataclasses.replace(cfg, regimes=tuple(
            (int(r.split("x")[0]), float(r.split("x")[1])) for r in args.regime))
    if args.worlds or args.first_world is not None:
        first = args.first_world or 0
        count = args.worlds or len(cfg.worlds)
        cfg = dataclasses.replace(cfg, worlds=tuple(range(first, first + count)))
    if args.confirmatory:
        if not args.first_world or args.first_world < 3:
            p.error("--confirmatory needs --first-world >= 3 (worlds 0-2 were design data)")
        cfg = dataclasses.replace(cfg, confirmatory=True)
    if args.tasks:
        cfg = dataclasses.replace(cfg, n_tasks=args.tasks)
    if args.variant:
        bad = [v for v in args.variant if v not in VARIANTS + EXTRA_VARIANTS
               and not (v[:1] == "k" and v[1:].isdigit() and int(v[1:]) >= 1)]
        if bad:
            p.error(f"unknown variant(s) {bad}")
        cfg = dataclasses.replace(cfg, variants=tuple(args.variant))
    command = "python -m elirl_ros.experiments.navigation_regimes " + " ".join(
        sys.argv[1:] if argv is None else argv)
    summary = run_study(cfg, progress=lambda m: print(m, flush=True))
    out = args.out or os.path.join("results", f"navigation_regimes_{cfg.dynamics}"
                                   + ("_quick" if args.quick else ""))
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, sort_keys=True)
    with open(os.path.join(out, "report.md"), "w") as fh:
        fh.write(render_markdown(summary, command.strip()))
    print(os.path.join(out, "report.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
