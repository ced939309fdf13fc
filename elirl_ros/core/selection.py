"""
Choosing ELIRL's configuration from the demonstrations alone (no true reward).

A deployed learner never sees a task's true reward, so it cannot tune ``k``,
``mu``, ``lam`` or the encoding mode by EVD. It can ask which configuration's
shared basis best *predicts demonstrations it has not used*:

1. Each arriving task's demonstrations are split into two folds
   (:func:`split_demos`); the base learner fits each fold alone, giving
   ``(alpha_f, H_f)`` (:func:`held_out_folds`).
2. *Before* the task updates any basis, every candidate turns each fold's fit
   into a reward with its current basis (the paper's ``theta = L s`` with
   ``s`` from Eq. 3 of the spec's per-task update, or the candidate's own
   reward rule), and the other fold's demonstrations are scored under it by the
   MaxEnt negative log-likelihood ``-sum_i log pi_theta(a_i | s_i)``
   (spec 3.1; :func:`held_out_nll`). The task's own fit (``theta = alpha_f``,
   single-task MaxEnt IRL) is scored the same way.
3. The scores add up over tasks (a prequential score: each task is predicted
   by bases that have not seen it). The configuration with the lowest total is
   served; when the task's own fit has the lowest total, no configuration
   helps and single-task rewards are served.
4. Per task (``fallback``): a task whose held-out demonstrations were
   predicted better by its own fit than by the served configuration's basis
   keeps its own fit, so shared structure that does not explain a task cannot
   make it worse.

Every candidate observes every task with the task's full fit (the fits are
shared; an update costs milliseconds), so switching the served configuration
loses nothing. ROS-free (numpy only).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.base import FloatArray, TaskFit
from elirl_ros.core.lifelong import LifelongModel, TaskDataLike
from elirl_ros.core.maxent import negative_log_likelihood
from elirl_ros.core.mdp import Demo, TabularMDP
from elirl_ros.core.variants import shared_support, support_theta

__all__ = ["OWN", "split_demos", "HeldOut", "held_out_folds", "held_out_nll", "paper_reward",
           "support_reward", "Candidate", "Setting", "DEFAULT_GRID", "PrequentialSelector"]

#: name of the single-task candidate (``theta_t = alpha_t``)
OWN = "single-task"


def split_demos(demos: Sequence[Demo]) -> Tuple[Tuple[Demo, ...], Tuple[Demo, ...]]:
    """
    Split a task's demonstrations into two folds.

    Parameters
    ----------
    demos : sequence of (states, actions)
        The task's demonstrations, each of length >= 2 when there is only one.

    Returns
    -------
    first, second : tuple of Demo
        With m >= 2 demonstrations, the even- and odd-numbered ones (0, 2, ... and
        1, 3, ...). With one, its first ``ceil(T / 2)`` and last ``floor(T / 2)``
        steps (the second half starts where the demonstrator was at step
        ``ceil(T / 2)``; MaxEnt's likelihood conditions on each step's state).

    Raises
    ------
    ValueError
        No demonstrations, or a single one of fewer than 2 steps.

    """
    demos = tuple(demos)
    if not demos:
        raise ValueError("split_demos needs at least one demonstration; got none")
    if len(demos) >= 2:
        return demos[0::2], demos[1::2]
    states, actions = (np.asarray(a) for a in demos[0])
    n = states.shape[0]
    if n < 2:
        raise ValueError(
            f"a single demonstration must have >= 2 steps to be split; got {n}")
    half = -(-n // 2)
    return ((states[:half], actions[:half]),), ((states[half:], actions[half:]),)


@dataclasses.dataclass(frozen=True)
class HeldOut:
    """
    One fold of a task: a fit on some demonstrations and the ones it did not use.

    Attributes
    ----------
    fit : TaskFit
        The base learner's fit on ``train`` (alpha of shape (d,), Hessian (d, d)).
    train : tuple of Demo
        The demonstrations behind ``fit``.
    held_out : tuple of Demo
        The demonstrations scored under each candidate's reward.

    """

    fit: TaskFit
    train: Tuple[Demo, ...]
    held_out: Tuple[Demo, ...]


def held_out_folds(base_learner: Any, mdp: TabularMDP,
                   demos: Sequence[Demo]) -> Tuple[HeldOut, HeldOut]:
    """
    Fit each fold of :func:`split_demos` alone; each is scored on the other.

    Parameters
    ----------
    base_learner : BaseLearner
        E.g. ``MaxEntIRL(hessian="covariance")``; ``fit(mdp, demos)`` is called twice.
    mdp : TabularMDP
        The task's MDP.
    demos : sequence of Demo
        The task's demonstrations.

    Returns
    -------
    tuple of 2 HeldOut

    """
    first, second = split_demos(demos)
    return (HeldOut(base_learner.fit(mdp, first), first, second),
            HeldOut(base_learner.fit(mdp, second), second, first))


def held_out_nll(mdp: TabularMDP, folds: Sequence[HeldOut],
                 reward_of: Callable[[HeldOut], FloatArray]) -> float:
    """
    Sum over folds of the held-out demonstrations' MaxEnt NLL under ``reward_of(fold)``.

    Parameters
    ----------
    mdp : TabularMDP
        The task's MDP.
    folds : sequence of HeldOut
        From :func:`held_out_folds`.
    reward_of : callable(HeldOut) -> ndarray of shape (d,)
        The candidate's reward weights theta for a fold (made from ``fold.fit``
        and ``fold.train`` only).

    Returns
    -------
    float
        ``sum_f -sum_{i in held_out_f} log pi_{theta_f}(a_i | s_i)`` (spec 3.1),
        in nats; ``inf`` when a reward is not finite.

    """
    total = 0.0
    for fold in folds:
        theta = np.asarray(reward_of(fold), dtype=float)
        if not np.all(np.isfinite(theta)):
            return math.inf
        total += float(negative_log_likelihood(mdp, fold.held_out, theta)[0])
    return total


RewardRule = Callable[[LifelongModel, HeldOut, TaskDataLike], FloatArray]


def paper_reward(model: LifelongModel, fold: HeldOut, data: TaskDataLike) -> FloatArray:
    """``theta = L s`` with ``s`` the model's code of the fold's fit (zeros before any L)."""
    L = model.L
    if L is None:
        return np.zeros(np.asarray(fold.fit.alpha).shape[0])
    return np.asarray(L @ model.encode(None, fold.fit, data), dtype=float)


def support_reward(size: int, outside_l2: float = 0.0) -> RewardRule:
    """
    Rule for a shared-support configuration (``support_size = size``).

    The fold's reward is the base learner (``data.base_learner``) refitted on the
    fold's training demonstrations over the ``size`` features with the largest
    row norms of the current ``L`` (:func:`elirl_ros.core.variants.shared_support`,
    :func:`~elirl_ros.core.variants.support_refit`; with ``outside_l2 > 0`` every
    feature, :func:`~elirl_ros.core.variants.soft_support_refit`); zeros before any ``L``.
    A model whose read-out ranks its support otherwise (``support_rank='evidence'``,
    :class:`~elirl_ros.core.lifelong.readout.EvidenceSupportReadout`) gives the rows.
    """
    size = int(size)
    if size < 1:
        raise ValueError(f"support size must be >= 1; got {size}")

    def rule(model: LifelongModel, fold: HeldOut, data: TaskDataLike) -> FloatArray:
        L = model.L
        if L is None:
            return np.zeros(np.asarray(fold.fit.alpha).shape[0])
        ranked = getattr(model.readout, 'rows', None)
        rows = np.asarray(ranked(model.learner, data) if ranked is not None
                          else shared_support(L, size), dtype=np.intp)
        return support_theta(data.base_learner, data.task, list(fold.train), rows, outside_l2)

    return rule


@dataclasses.dataclass
class Candidate:
    """
    One configuration run side by side with the others.

    Attributes
    ----------
    model : LifelongModel
        The configuration's lifelong learner; observes every task.
    reward : callable(LifelongModel, HeldOut, TaskDataLike) -> ndarray of shape (d,)
        How the configuration turns a fold into a reward (default: the paper's
        ``L s``; a shared-support configuration refits on its support instead).
    label : str
        Human-readable settings (for diagnostics and reports).

    """

    model: LifelongModel
    reward: RewardRule = paper_reward
    label: str = ""


@dataclasses.dataclass(frozen=True)
class Setting:
    """
    One ELIRL configuration: ``ELIRL(k, mu, lam, rho=rho)``, read out by ``support``.

    Attributes
    ----------
    name : str
        Label of the configuration.
    k, mu, lam : int, float, float
        Columns of L, lasso weight on the codes, ridge weight on L (spec 1).
    rho : float
        Group-lasso weight over the rows of L (0: the paper's L step).
    support : int
        > 0: rewards refitted on the ``support`` largest rows of L (shared support).
    outside_l2 : float
        > 0 (with ``support``): the soft support, every feature refitted with this
        prior weight outside the support (:func:`elirl_ros.core.variants.soft_support_refit`).
    rank : {"basis", "evidence"}
        How the support is ranked: the rows of L, or the evidence of the tasks' own
        fits (:func:`elirl_ros.core.variants.evidence_scores`).

    """

    name: str
    k: int
    mu: float
    lam: float
    rho: float = 0.0
    support: int = 0
    outside_l2: float = 0.0
    rank: str = "basis"

    def label(self) -> str:
        """Short human-readable settings."""
        out = f"k={self.k}, μ={self.mu:g}, λ={self.lam:g}"
        if self.rho:
            out += f", ρ={self.rho:g}"
        if self.support:
            out += f", r={self.support}"
        if self.outside_l2:
            out += f", outside l2={self.outside_l2:g}"
        if self.rank != "basis":
            out += f", ranked by {self.rank}"
        return out

    def model(self, seed: int = 0) -> LifelongModel:
        """Return a fresh lifelong model of this configuration (ELIRL seeded by ``seed``)."""
        from elirl_ros.core.elirl import ELIRL
        from elirl_ros.core.lifelong import make_readout
        return LifelongModel(ELIRL(self.k, self.mu, self.lam, seed=seed, rho=self.rho),
                             make_readout(self.support, self.outside_l2, self.rank))

    def candidate(self, seed: int = 0) -> "Candidate":
        """Return a :class:`Candidate` of this configuration (with its fold reward rule)."""
        rule = support_reward(self.support, self.outside_l2) if self.support else paper_reward
        return Candidate(self.model(seed), rule, self.label())


#: the default candidates: the learner's defaults, larger bases with weaker lassos, and
#: shared supports (chosen on development data: ``elirl_ros.experiments.confirmatory``)
DEFAULT_GRID = (
    Setting("paper", 5, 1.0, 0.01),
    Setting("paper-k10", 10, 0.1, 0.01),
    Setting("paper-k10-lam0.1", 10, 0.01, 0.1),
    Setting("support", 5, 1.0, 0.01, 3.0, 8),
    Setting("support-r16", 10, 0.1, 0.01, 10.0, 16),
)


class PrequentialSelector:
    """
    Serve the candidate configuration whose bases predicted held-out demonstrations best.

    Parameters
    ----------
    candidates : mapping of str -> Candidate
        Configurations, in order of preference on ties (the first listed wins a
        tie). The name :data:`OWN` is reserved for single-task fits.
    fallback : bool, default True
        Per task: serve the task's own fit when it predicted the task's held-out
        demonstrations better than the served configuration did.

    Attributes
    ----------
    totals : dict of str -> float
        Summed held-out NLL per candidate and for :data:`OWN` (nats).
    task_scores : dict of task id -> dict of str -> float
        Each task's held-out NLL per candidate, made before it updated any basis.

    """

    def __init__(self, candidates: Mapping[str, Candidate], *, fallback: bool = True) -> None:
        if not candidates:
            raise ValueError("PrequentialSelector needs at least one candidate")
        if OWN in candidates:
            raise ValueError(f"candidate name {OWN!r} is reserved for single-task fits")
        for name, cand in candidates.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"candidate names must be non-empty str; got {name!r}")
            if not isinstance(cand, Candidate):
                raise ValueError(f"candidate {name!r} must be a Candidate; got {cand!r}")
        self.candidates: Dict[str, Candidate] = dict(candidates)
        self.fallback = bool(fallback)
        self.totals: Dict[str, float] = {name: 0.0 for name in [*self.candidates, OWN]}
        self.task_scores: Dict[str, Dict[str, float]] = {}
        self._alpha: Dict[str, FloatArray] = {}

    def score(self, folds: Sequence[HeldOut], data: TaskDataLike) -> Dict[str, float]:
        """
        Held-out NLL of a task's folds under every candidate's current basis and its own fit.

        Parameters
        ----------
        folds : sequence of HeldOut
            The task's folds (:func:`held_out_folds`).
        data : TaskDataLike
            The task (``data.task`` is its TabularMDP).

        Returns
        -------
        dict of str -> float
            One entry per candidate and :data:`OWN`; lower is better.

        """
        mdp = data.task
        out: Dict[str, float] = {}
        for name, cand in self.candidates.items():
            def reward(fold: HeldOut, cand: Candidate = cand) -> FloatArray:
                return cand.reward(cand.model, fold, data)
            out[name] = held_out_nll(mdp, folds, reward)
        out[OWN] = held_out_nll(mdp, folds, lambda f: np.asarray(f.fit.alpha, dtype=float))
        return out

    def observe(self, task_id: str, fit: TaskFit, data: TaskDataLike,
                folds: Sequence[HeldOut]) -> Dict[str, float]:
        """
        Score a new task under the current bases, then let every candidate learn it.

        Parameters
        ----------
        task_id : str
            The task (new: a task is scored once, on arrival).
        fit : TaskFit
            The base learner's fit on all of the task's demonstrations.
        data : TaskDataLike
            The task (MDP, demonstrations, base learner) for the candidates.
        folds : sequence of HeldOut
            The task's folds.

        Returns
        -------
        dict of str -> float
            This task's held-out NLL per candidate and :data:`OWN`.

        Raises
        ------
        ValueError
            ``task_id`` was already observed.

        """
        if task_id in self.task_scores:
            raise ValueError(f"task {task_id!r} was already observed; a task is scored once")
        scores = self.score(folds, data)
        for name, value in scores.items():
            self.totals[name] += value
        self.task_scores[task_id] = scores
        self._alpha[task_id] = np.array(fit.alpha, dtype=float)
        for cand in self.candidates.values():
            cand.model.observe(task_id, fit, data)
        return scores

    @property
    def serving(self) -> str:
        """Name of the served configuration (:data:`OWN`: single-task fits)."""
        names = [*self.candidates, OWN]
        return min(names, key=lambda n: (self.totals[n], names.index(n)))

    def falls_back(self, task_id: str) -> bool:
        """Whether the task keeps its own fit (``fallback`` and its own fold score won)."""
        scores = self.task_scores[task_id]
        served = self.serving
        return served == OWN or (self.fallback and scores[OWN] < scores[served])

    def theta(self, task_id: str, reward: Optional[Callable[[str], FloatArray]] = None
              ) -> FloatArray:
        """
        Return the served reward weights of a task, ndarray of shape (d,).

        Parameters
        ----------
        task_id : str
            An observed task.
        reward : callable(name) -> ndarray of shape (d,), optional
            The served configuration's reward of this task (default: its stored
            ``L s_t``); e.g. re-encoded against the final basis.

        """
        if self.falls_back(task_id):
            return np.array(self._alpha[task_id])
        served = self.serving
        if reward is not None:
            return np.asarray(reward(served), dtype=float)
        return np.asarray(self.candidates[served].model.theta(task_id), dtype=float)

    def summary(self) -> Dict[str, Any]:
        """Return the served configuration, totals per candidate and the number of fallbacks."""
        fallbacks: List[str] = [t for t in self.task_scores if self.falls_back(t)]
        return dict(serving=self.serving, totals=dict(self.totals),
                    labels={n: c.label for n, c in self.candidates.items()},
                    n_tasks=len(self.task_scores), n_fallbacks=len(fallbacks))

    def record(self, task_id: str, alpha: FloatArray, scores: Mapping[str, float]) -> None:
        """
        Add a task's scores made elsewhere (what :meth:`observe` adds; no candidate learns).

        For a learner that lets the candidates observe itself
        (:class:`elirl_ros.core.lifelong.selecting.SelectingELIRL`) and for replays of
        logged scores: ``scores`` (one entry per candidate and :data:`OWN`) are added
        to the totals in the order given, exactly as :meth:`observe` adds them.

        Raises
        ------
        ValueError
            ``task_id`` was already scored, or ``scores`` name other candidates.

        """
        if task_id in self.task_scores:
            raise ValueError(f"task {task_id!r} was already observed; a task is scored once")
        if set(scores) != set(self.totals):
            raise ValueError(f"scores name {sorted(scores)}; expected {sorted(self.totals)}")
        for name, value in scores.items():
            self.totals[name] += value
        self.task_scores[task_id] = dict(scores)
        self._alpha[task_id] = np.array(alpha, dtype=float)
