"""
Development study (issue 25): whether demonstrations alone can choose the support size.

The shared support (``support_size = r``) refits each task on the ``r`` features
with the largest row norms of the row-sparse basis ``L``. Small ``r`` transfers the
most but loses a task whose reward uses a feature outside the support; large ``r``
is safe but transfers little. A deployed learner has no true reward, so it would
have to choose ``r`` from demonstrations. This study asks whether any
demonstration-only criterion points the same way as the EVD, on development seeds
only (nothing here is a claim: it is design data, and says so in its report).

For one basis configuration (:data:`BASIS`, method version 2's ``support-r16``
basis), one ordering per task set, and each *option* (``own``: the task's MaxEnt
IRL on all features; the support refit at each size in :data:`SIZES`; and the
*soft supports* of :data:`SOFT`: all features, the ones outside the support under
a stronger prior, :func:`elirl_ros.core.variants.soft_support_refit`, a design for
issue 25's "no all-or-nothing feature lottery"):

* EVD (spec 6.5, soft and greedy) of the option's reward refitted on all the task's
  demonstrations (what the option would serve);
* three held-out criteria from the task's two folds
  (:func:`elirl_ros.core.selection.split_demos`: each fold refitted alone, scored on
  the other), none of which uses the true reward:

  - ``nll``: the held-out MaxEnt NLL (spec 3.1) summed over both folds, the
    score :class:`elirl_ros.core.selection.PrequentialSelector` serves by;
  - ``calibrated``: the same with the reward's scale chosen on the held-out steps
    (``min_c NLL(c theta)`` over :data:`SCALES`), so only the reward's direction
    is scored;
  - ``agreement``: the fraction of held-out steps whose action is among the soft
    policy's most probable ones (higher is better).

The report gives, per regime and seed, each option's mean EVD over MaxEnt's
(``own``), what each criterion picks for the whole task set (lowest total) and per
task, and the EVD of those picks; the oracle is the option with the lowest mean
EVD (it needs the true rewards).

Command: ``python -m elirl_ros.experiments support_selection`` (``--quick``: two
small regimes).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import time
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.lifelong import TaskData
from elirl_ros.core.maxent import negative_log_likelihood, soft_policy
from elirl_ros.core.selection import Setting, split_demos
from elirl_ros.core.variants import shared_support, support_theta
from elirl_ros.experiments.confirmatory import (POLICIES, Regime, base_learners,
                                                variant_tasks, write_result)
from elirl_ros.experiments.evaluation import TaskEvaluator
from elirl_ros.experiments.protocol import _child_seed, _silent, evaluate_tasks
from elirl_ros.experiments.report import machine_description

__all__ = ["BASIS", "SIZES", "SOFT", "SCALES", "CRITERIA", "DEV_SEEDS", "REGIMES", "fold_scores",
           "study_regime", "run_study", "render"]

#: the basis the supports are read from (method version 2's ``support-r16`` basis)
BASIS = Setting("basis", 10, 0.1, 0.01, 10.0, 16)
#: support sizes compared (with ``own``, all features)
SIZES = (4, 8, 16, 32)
#: soft supports compared: (size, prior weight outside the support); the learner's
#: l2 (0.01) on the support (:func:`elirl_ros.core.variants.soft_support_refit`)
SOFT = ((16, 0.3), (16, 3.0))
#: reward scales the ``calibrated`` criterion minimises over
SCALES = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: criterion -> +1 (lower is better) or -1 (higher is better)
CRITERIA = {"nll": 1.0, "calibrated": 1.0, "agreement": -1.0}
#: development seeds (never a confirmatory plan's)
DEV_SEEDS = (101, 102)
REGIMES = tuple(Regime(f"{s}x{s}-d{n}", s, n, 24 if s < 32 else 12)
                for s, n in ((8, 1), (8, 2), (8, 8), (16, 1), (16, 2), (16, 4), (32, 1),
                             (32, 2)))
QUICK_REGIMES = (Regime("8x8-d1", 8, 1, 6), Regime("8x8-d2", 8, 2, 6))


def fold_scores(mdp: Any, demos: Sequence[Any],
                reward_of: Callable[[Sequence[Any]], np.ndarray]) -> Dict[str, float]:
    """
    Return the held-out criteria of one option on one task (module docstring).

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    demos : sequence of (states, actions)
        All the task's demonstrations (split by :func:`split_demos`).
    reward_of : callable(demos) -> ndarray of shape (d,)
        The option's reward fitted on some demonstrations.

    Returns
    -------
    dict with ``nll``, ``calibrated`` (nats, summed over both folds) and
    ``agreement`` (fraction of held-out steps, in [0, 1]).

    """
    first, second = split_demos(demos)
    nll = np.zeros(len(SCALES))
    hits = steps = 0
    for train, held in ((first, second), (second, first)):
        theta = np.asarray(reward_of(train), dtype=float)
        for i, c in enumerate(SCALES):
            nll[i] += float(negative_log_likelihood(mdp, held, c * theta)[0])
        pi = np.asarray(soft_policy(mdp, theta))
        for states, actions in held:
            states, actions = np.asarray(states), np.asarray(actions)
            # finite horizon: pi[t] acts at step t of the held-out demonstration
            p = pi[np.arange(len(states)), states] if pi.ndim == 3 else pi[states]
            chosen = p[np.arange(len(actions)), actions]
            hits += int(np.sum(chosen >= p.max(axis=1) * (1 - 1e-12)))
            steps += len(actions)
    return dict(nll=float(nll[SCALES.index(1.0)]), calibrated=float(nll.min()),
                agreement=hits / steps)


def study_regime(regime: Regime, seed: int, sizes: Sequence[int] = SIZES,
                 basis: Setting = BASIS,
                 soft: Sequence[Tuple[int, float]] = SOFT) -> Dict[str, Any]:
    """
    Every option's EVD and held-out criteria on one task set (module docstring).

    Returns
    -------
    dict with
        ``options`` : list of str (``own``, ``r<size>``, then ``soft<size>-<outside>``)
        ``evd`` : dict option -> policy -> list of T floats
        ``criteria`` : dict option -> criterion -> list of T floats
        ``seconds`` : float

    """
    t0 = time.perf_counter()
    tasks = variant_tasks(regime, seed)
    learner, refit = base_learners(seed)
    fits = [learner.fit(t.mdp, t.demos) for t in tasks]
    T = len(tasks)
    model = basis.model(_child_seed(seed, 2, 0))
    for t in np.random.default_rng(_child_seed(seed, 17, 0)).permutation(T):
        model.observe(tasks[t].task_id, fits[t],
                      TaskData(task=tasks[t].mdp, demos=tasks[t].demos, base_learner=refit))
    L = model.L
    assert L is not None

    # option -> (support rows, prior weight outside them); None: the task's own fit
    supports: Dict[str, Optional[Tuple[np.ndarray, float]]] = {"own": None}
    for r in sizes:
        supports[f"r{r}"] = (shared_support(L, int(r)), 0.0)
    for r, outside in soft:
        supports[f"soft{r}-{outside:g}"] = (shared_support(L, int(r)), float(outside))

    def reward_of(option: str, task: Any) -> Callable[[Sequence[Any]], np.ndarray]:
        support = supports[option]
        if support is None:
            return lambda demos: np.asarray(refit.fit(task.mdp, list(demos)).alpha)
        return lambda demos: support_theta(refit, task.mdp, list(demos), *support)

    thetas = {o: np.stack([reward_of(o, t)(t.demos) for t in tasks]) for o in supports}
    criteria: Dict[str, Dict[str, List[float]]] = {o: {c: [] for c in CRITERIA}
                                                   for o in supports}
    for o in supports:
        for t in tasks:
            for c, v in fold_scores(t.mdp, t.demos, reward_of(o, t)).items():
                criteria[o][c].append(v)
    evaluators = [TaskEvaluator(t.mdp, t.theta_true) for t in tasks]
    evd = {name: {p: v.tolist() for p, v in evaluate_tasks(evaluators, th, POLICIES).items()}
           for name, th in thetas.items()}
    return dict(regime=regime.to_dict(), seed=int(seed), options=list(supports), evd=evd,
                criteria=criteria, seconds=time.perf_counter() - t0)


Job = Tuple[Regime, int, Tuple[int, ...], Tuple[Tuple[int, float], ...]]


def _run_one(job: Job) -> Dict[str, Any]:
    regime, seed, sizes, soft = job
    return study_regime(regime, seed, sizes, soft=soft)


def _finished(jobs: Sequence[Job], workers: int) -> Iterator[Tuple[int, Dict[str, Any]]]:
    """Yield ``(index, result)`` of every job as it finishes (in ``workers`` processes)."""
    if workers <= 1:
        for i, job in enumerate(jobs):
            yield i, _run_one(job)
        return
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
        futures = {pool.submit(_run_one, job): i for i, job in enumerate(jobs)}
        for fut in concurrent.futures.as_completed(futures):
            yield futures[fut], fut.result()


def run_study(out_dir: str, regimes: Sequence[Regime] = REGIMES,
              seeds: Sequence[int] = DEV_SEEDS, sizes: Sequence[int] = SIZES,
              soft: Sequence[Tuple[int, float]] = SOFT, *, workers: int = 1,
              command: str = "", overwrite: bool = False,
              progress: Callable[[str], None] = _silent) -> str:
    """
    Run :func:`study_regime` on every regime and seed; write ``result.json`` and ``report.md``.

    Returns
    -------
    str
        Path of the report.

    """
    result_path = os.path.join(out_dir, "result.json")
    if os.path.exists(result_path) and not overwrite:
        raise FileExistsError(f"{result_path} exists; pass --overwrite to replace it")
    os.makedirs(out_dir, exist_ok=True)
    soft_t = tuple((int(r), float(w)) for r, w in soft)
    jobs: List[Job] = [(r, int(s), tuple(int(v) for v in sizes), soft_t)
                       for r in regimes for s in seeds]
    started = time.perf_counter()
    rows: List[Optional[Dict[str, Any]]] = [None] * len(jobs)
    for i, row in _finished(jobs, workers):
        rows[i] = row
        progress(f"{jobs[i][0].name} seed {jobs[i][1]} done "
                 f"({time.perf_counter() - started:.0f} s)")
    result = dict(command=command, machine=machine_description(),
                  seconds=time.perf_counter() - started, basis=dataclasses.asdict(BASIS),
                  sizes=list(sizes), soft=[list(x) for x in soft_t], scales=list(SCALES),
                  seeds=list(seeds), rows=rows)
    return write_result(result_path, result, render(result))


def picks(row: Dict[str, Any], criterion: str) -> Tuple[str, List[str]]:
    """
    Return what a criterion picks on one task set: the best total's option, and per task.

    Returns
    -------
    (str, list of str)
        The whole-set pick, and each task's own pick (ties: the earlier option).

    """
    sign = CRITERIA[criterion]
    options = row["options"]
    per = sign * np.array([row["criteria"][o][criterion] for o in options])   # (O, T)
    whole = options[int(np.argmin(per.sum(axis=1)))]
    return whole, [options[i] for i in np.argmin(per, axis=0)]


def _ratio(row: Dict[str, Any], policy: str, chosen: Sequence[str]) -> float:
    evd = row["evd"]
    served = np.array([evd[o][policy][t] for t, o in enumerate(chosen)])
    return float(served.mean() / np.mean(evd["own"][policy]))


def summary(result: Dict[str, Any], policy: str) -> Dict[str, Any]:
    """
    Per regime and seed: each option's EVD ratio, each criterion's picks and their ratios.

    Returns
    -------
    dict with ``rows`` (list of dicts) and ``agree`` (criterion -> number of task sets
    where its whole-set pick is the oracle's).

    """
    out, agree = [], {c: 0 for c in CRITERIA}
    for row in result["rows"]:
        T = len(row["evd"]["own"][policy])
        ratio = {o: _ratio(row, policy, [o] * T) for o in row["options"]}
        oracle = min(ratio, key=lambda o: ratio[o])
        entry: Dict[str, Any] = dict(name=row["regime"]["name"], seed=row["seed"],
                                     ratio=ratio, oracle=oracle, picks={})
        for c in CRITERIA:
            whole, per_task = picks(row, c)
            entry["picks"][c] = dict(whole=whole, whole_ratio=ratio[whole],
                                     per_task_ratio=_ratio(row, policy, per_task))
            agree[c] += int(whole == oracle)
        out.append(entry)
    return dict(rows=out, agree=agree)


def render(result: Dict[str, Any]) -> str:
    """Return the Markdown report of :func:`run_study`'s result."""
    b = result["basis"]
    options = result["rows"][0]["options"]
    lines = [
        "# Support-size selection from demonstrations (development study, issue 25)", "",
        "**Development run: design data, not evidence.** Seeds "
        f"{result['seeds']} are development seeds (no confirmatory plan uses them).", "",
        f"Basis: ELIRL k={b['k']}, μ={b['mu']:g}, λ={b['lam']:g}, ρ={b['rho']:g} (method "
        "version 2's), one ordering per task set. Options: `own` (each task's MaxEnt IRL on "
        "all features), `rR` (the task refitted on the R largest rows of L) and `softR-W` "
        "(the task refitted on all features with the prior weight W instead of l2 = 0.01 "
        "outside the R largest rows: a soft support). Criteria "
        "from the task's two held-out folds (no true reward): `nll` held-out MaxEnt NLL "
        "(what the selection serves by), `calibrated` the same with the reward's scale "
        f"chosen on the held-out steps (over {result['scales']}), `agreement` the share of "
        "held-out actions among the policy's most probable. Cells: mean EVD over MaxEnt's "
        "(`own`); a pick is `whole-set choice → its ratio / per-task choices' ratio`; the "
        "oracle (lowest mean EVD) needs the true rewards; the last row is the mean and the "
        "worst over task sets (of the whole-set picks for a criterion). Command: "
        f"`{result['command']}`. Machine: {result['machine']}; "
        f"{result['seconds'] / 60:.1f} min.", ""]
    for policy in POLICIES:
        s = summary(result, policy)
        lines += [f"## {policy} EVD", "",
                  "| regime | seed | " + " | ".join(options) + " | oracle | "
                  + " | ".join(CRITERIA) + " |",
                  "|---|---|" + "---|" * (len(options) + 1 + len(CRITERIA))]
        for e in s["rows"]:
            cells = [f"{e['ratio'][o]:.2f}" for o in options]
            cells.append(f"{e['oracle']} {e['ratio'][e['oracle']]:.2f}")
            for c in CRITERIA:
                p = e["picks"][c]
                cells.append(f"{p['whole']} → {p['whole_ratio']:.2f} / "
                             f"{p['per_task_ratio']:.2f}")
            lines.append(f"| {e['name']} | {e['seed']} | " + " | ".join(cells) + " |")
        n = len(s["rows"])
        cells = []
        for o in [*options, "oracle", *CRITERIA]:
            vals = np.array([e["ratio"][e["oracle"]] if o == "oracle" else
                             e["picks"][o]["whole_ratio"] if o in CRITERIA else e["ratio"][o]
                             for e in s["rows"]])
            cells.append(f"{vals.mean():.2f} / {vals.max():.2f}")
        lines.append("| mean / worst | | " + " | ".join(cells) + " |")
        lines += ["", "Whole-set pick equal to the oracle's: " + ", ".join(
            f"`{c}` {s['agree'][c]}/{n}" for c in CRITERIA) + ".", ""]
    return "\n".join(lines) + "\n"
