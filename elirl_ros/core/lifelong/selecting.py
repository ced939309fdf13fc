"""
Configuration selection as one lifelong learner: a grid of ELIRL configurations side by side.

:class:`SelectingELIRL` runs every configuration of a grid (:class:`Setting`: ``k``,
``mu``, ``lam``, ``rho``, shared ``support``; default
:data:`elirl_ros.core.selection.DEFAULT_GRID`) on the same tasks and serves the one
whose bases predicted held-out demonstrations best
(:class:`~elirl_ros.core.selection.PrequentialSelector` without the per-task
fallback, as ``elirl_ros.experiments.confirmatory``'s ``select``):

* a NEW task with demonstrations (``data.demos``, ``data.base_learner``, ``data.task``
  a ``TabularMDP``) is split into two folds and the base learner fits each alone
  (:func:`~elirl_ros.core.selection.held_out_folds`); every configuration's current
  basis and the task's own fit (:data:`~elirl_ros.core.selection.OWN`) are scored on
  the held-out folds *before* any configuration learns the task; then every
  configuration observes the task's full fit;
* a task without demonstrations (a fit made elsewhere), a revisit, or one whose
  demonstrations cannot be split (a single one of one step) updates every
  configuration but is not scored (counted: :attr:`SelectingELIRL.unscored`);
* :meth:`SelectingELIRL.served_theta` is the served configuration's reward (a
  shared-support configuration refits on its support: it needs ``data``), or the
  task's own alpha while single-task fits serve; ``L`` and ``code`` are the served
  configuration's (none while single-task fits serve).

An update is all or nothing: the configurations' states are copied before they
observe, and restored if one of them fails. :meth:`SelectingELIRL.update_note` is
what an update log must keep to redo an update (the task's scores, so that a replay
does not refit the folds); :meth:`SelectingELIRL.expect_note` hands it back before
``observe_fit(..., refit=False)``. :meth:`SelectingELIRL.save` writes one checked
file holding every configuration's ELIRL file, the scores and the totals.

:func:`parse_grid` reads a grid from text (the engine's ``selection_grid``).
Discrete tasks only (the folds are scored by the MaxEnt likelihood of a
``TabularMDP``). ROS-free (numpy only).
"""

from __future__ import annotations

import copy
import math
import os
import re
import tempfile
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

from elirl_ros.core.base import FloatArray, TaskFit
from elirl_ros.core.io import PathArg, StateFileError, write_checked_npz
from elirl_ros.core.lifelong.base import LifelongBase, Progress, TaskId, check_task_id
from elirl_ros.core.lifelong.model import LifelongModel, TaskDataLike
from elirl_ros.core.lifelong.readout import Readout, make_readout
from elirl_ros.core.selection import (DEFAULT_GRID, OWN, Candidate, PrequentialSelector,
                                      Setting, held_out_folds, paper_reward, split_demos,
                                      support_reward)

__all__ = ['FORMAT_NAME', 'SelectionStateError', 'parse_grid', 'grid_text', 'SelectingELIRL',
           'SelectionReadout', 'selecting_model']

#: ``format`` of :meth:`SelectingELIRL.save`'s files.
FORMAT_NAME = 'elirl_ros.core.lifelong.selecting.SelectingELIRL'
FORMAT_VERSION = 1

_KEYS = ('k', 'mu', 'lam', 'rho', 'support')
_NAME = re.compile(r'^[A-Za-z0-9_.+-]+$')


class SelectionStateError(StateFileError):
    """A :class:`SelectingELIRL` state file is unreadable, tampered with or inconsistent."""


def parse_grid(text: Optional[str]) -> Tuple[Setting, ...]:
    """
    Return the configurations a ``selection_grid`` text names.

    Parameters
    ----------
    text : str or None
        Empty or None: :data:`~elirl_ros.core.selection.DEFAULT_GRID`. Otherwise
        entries separated by ``;``, each a name of the default grid (``paper``,
        ``support-r16``, ...) or ``name: key=value ...`` with keys ``k``, ``mu``,
        ``lam``, ``rho``, ``support`` (separated by spaces or commas; a key not
        given has the value of the default grid's ``paper``: k=5, mu=1, lam=0.01,
        rho=0, support=0). Names are distinct, of letters, digits and ``_.+-``, and
        not ``single-task``.

    Raises
    ------
    ValueError
        Naming the entry and what is wrong with it.

    """
    if text is None or not str(text).strip():
        return DEFAULT_GRID
    known = {s.name: s for s in DEFAULT_GRID}
    base = DEFAULT_GRID[0]
    out: List[Setting] = []
    for raw in str(text).split(';'):
        entry = raw.strip()
        if not entry:
            continue
        name, colon, rest = (part.strip() for part in entry.partition(':'))
        where = f'selection_grid entry {entry!r}'
        if not name or not _NAME.match(name):
            raise ValueError(f'{where}: a name of letters, digits and _.+- is needed')
        if name == OWN:
            raise ValueError(f'{where}: the name {OWN!r} is reserved for single-task fits')
        if not colon:
            if name not in known:
                raise ValueError(f'{where}: {name!r} is not a configuration of the default '
                                 f'grid {sorted(known)}; give its settings as '
                                 "'name: k=5 mu=1 lam=0.01 rho=0 support=0'")
            out.append(known[name])
            continue
        values: Dict[str, float] = {'k': base.k, 'mu': base.mu, 'lam': base.lam,
                                    'rho': base.rho, 'support': base.support}
        for item in rest.replace(',', ' ').split():
            key, eq, value = item.partition('=')
            if not eq or key not in _KEYS:
                raise ValueError(f'{where}: {item!r} is not key=value with a key of '
                                 f'{list(_KEYS)}')
            try:
                number = float(value)
            except ValueError:
                raise ValueError(f'{where}: {key}={value!r} is not a number') from None
            if not math.isfinite(number):
                raise ValueError(f'{where}: {key}={value!r} is not finite')
            values[key] = number
        for key in ('k', 'support'):
            if values[key] != int(values[key]):
                raise ValueError(f'{where}: {key} must be an integer; got {values[key]:g}')
        if values['k'] < 1 or values['support'] < 0:
            raise ValueError(f'{where}: k must be >= 1 and support >= 0')
        if values['mu'] < 0 or values['lam'] <= 0 or values['rho'] < 0:
            raise ValueError(f'{where}: mu and rho must be >= 0 and lam > 0')
        out.append(Setting(name, int(values['k']), float(values['mu']), float(values['lam']),
                           float(values['rho']), int(values['support'])))
    if not out:
        raise ValueError(f'selection_grid {text!r} names no configuration')
    names = [s.name for s in out]
    dups = sorted(n for n in set(names) if names.count(n) > 1)
    if dups:
        raise ValueError(f'selection_grid names configurations more than once: {dups}')
    return tuple(out)


def grid_text(settings: Sequence[Setting]) -> str:
    """Return a ``selection_grid`` text that :func:`parse_grid` reads back as ``settings``."""
    return '; '.join(f'{s.name}: k={s.k} mu={s.mu!r} lam={s.lam!r} rho={s.rho!r} '
                     f'support={s.support}' for s in settings)


def _copy_models(models: Sequence[LifelongModel]) -> List[LifelongModel]:
    """
    Return independent copies of lifelong models (to restore or swap in).

    The per-task records are frozen (read-only arrays, a read-only metadata proxy,
    which ``deepcopy`` cannot copy) and replaced, never changed, by an update: the
    copies share them, so a copy costs the basis state (``L``, ``A``, ``b``: O(d^2
    k^2)) and O(T) references, not O(T d^2).
    """
    memo: Dict[int, Any] = {}
    for model in models:
        records: Mapping[Any, Any] = getattr(model.learner, '_records', {})
        for rec in records.values():
            memo[id(rec)] = rec
    return copy.deepcopy(list(models), memo)


def _setting_row(s: Setting) -> List[Any]:
    return [s.name, s.k, s.mu, s.lam, s.rho, s.support]


class SelectingELIRL(LifelongBase[Any]):
    """
    Every configuration of a grid learning the same tasks; the best-predicting one serves.

    Parameters
    ----------
    settings : sequence of Setting, default DEFAULT_GRID
        The configurations, in order of preference on ties.
    seed : int
        Seed of every configuration's ELIRL.
    init_with_first_k, solver, solver_max_iter
        Passed to every configuration's ELIRL (``ELIRL(k, mu, lam, seed, rho=rho,
        ...)``; the defaults make each exactly ``Setting.model(seed)``).

    Attributes
    ----------
    selector : PrequentialSelector
        The configurations (``selector.candidates``), the scores per task and the totals.
    unscored : list of task id
        Tasks that updated every configuration without being scored (module docstring).
    revisits : int
        Updates of tasks already observed (never scored again).

    """

    FORMAT_NAME = FORMAT_NAME
    SUPPORTED_VERSIONS = (FORMAT_VERSION,)
    STATE_ERROR = SelectionStateError

    def __init__(self, settings: Sequence[Setting] = DEFAULT_GRID, seed: int = 0, *,
                 init_with_first_k: bool = True, solver: str = 'exact',
                 solver_max_iter: int = 25) -> None:
        super().__init__()
        from elirl_ros.core.elirl import ELIRL
        self.settings: Tuple[Setting, ...] = tuple(settings)
        if not self.settings:
            raise ValueError('SelectingELIRL needs at least one configuration')
        self.seed = int(seed)
        self.init_with_first_k = bool(init_with_first_k)
        self.solver = str(solver)
        self.solver_max_iter = int(solver_max_iter)
        candidates: Dict[str, Candidate] = {}
        for s in self.settings:
            if not isinstance(s, Setting):
                raise ValueError(f'configurations must be Setting; got {s!r}')
            learner = ELIRL(s.k, s.mu, s.lam, seed=self.seed,
                            init_with_first_k=self.init_with_first_k, rho=s.rho,
                            solver=self.solver, solver_max_iter=self.solver_max_iter)
            rule = support_reward(s.support) if s.support else paper_reward
            candidates[s.name] = Candidate(LifelongModel(learner, make_readout(s.support)),
                                           rule, s.label())
        self.selector = PrequentialSelector(candidates, fallback=False)
        self.unscored: List[TaskId] = []
        self.revisits = 0
        self._note: Optional[Dict[str, Any]] = None       # of the last observe
        self._expected: Optional[Dict[str, Any]] = None   # handed back for a replay
        self.k = self.settings[0].k

    def __repr__(self) -> str:
        return (f'SelectingELIRL({[s.name for s in self.settings]}, seed={self.seed}; '
                f'serving={self.serving!r}, n_tasks={self.n_tasks})')

    # ------------------------------------------------------------------ state
    @property
    def candidates(self) -> Dict[str, Candidate]:
        """The configurations by name (each a :class:`Candidate` with its model)."""
        return self.selector.candidates

    @property
    def serving(self) -> str:
        """Name of the served configuration (:data:`OWN`: single-task fits)."""
        return self.selector.serving

    def _first(self) -> LifelongModel:
        return next(iter(self.candidates.values())).model

    def _served(self) -> Optional[LifelongModel]:
        name = self.serving
        return None if name == OWN else self.candidates[name].model

    @property
    def task_ids(self) -> Tuple[TaskId, ...]:
        """Observed tasks, in arrival order (the same in every configuration)."""
        return self._first().task_ids

    @property
    def n_tasks(self) -> int:
        """Number of observed tasks."""
        return self._first().n_tasks

    def __contains__(self, task_id: object) -> bool:
        return task_id in self._first().learner

    def task(self, task_id: TaskId) -> Any:
        """Return the first configuration's record of ``task_id`` (KeyError if unknown)."""
        return self._first().learner.task(task_id)

    @property
    def L(self) -> Optional[FloatArray]:
        """The served configuration's basis, shape (d, k); None while single-task fits serve."""
        model = self._served()
        return None if model is None else model.L

    def code(self, task_id: TaskId) -> FloatArray:
        """Return the served configuration's code of a task, shape (k,) ((0,): single-task)."""
        model = self._served()
        if model is None:
            self.task(task_id)     # KeyError for an unknown task
            return np.zeros(0)
        return model.code(task_id)

    def theta(self, task_id: TaskId) -> FloatArray:
        """Return the served reward of a task that needs no refit (see :meth:`served_theta`)."""
        return self.served_theta(task_id, None)

    def served_theta(self, task_id: TaskId, data: Optional[TaskDataLike]) -> FloatArray:
        """
        Return the served reward parameters of a task, a new ndarray of shape (d,).

        The served configuration's read-out (``L s_t``, or the refit on its shared
        support, which needs ``data``), or the task's latest alpha while
        single-task fits serve.
        """
        model = self._served()
        if model is None:
            return np.array(self.task(task_id).alpha, dtype=np.float64)
        if model.readout.size and data is None:
            raise ValueError(f'configuration {self.serving!r} refits on its shared support: '
                             "theta needs the task's data")
        return np.asarray(model.theta(task_id, data), dtype=np.float64)

    def selection(self) -> Optional[Dict[str, Any]]:
        """
        Return what selection reports: the served configuration and every total.

        Keys: ``serving`` (a configuration's name or ``'single-task'``), ``totals``
        (name -> summed held-out NLL in nats, single-task included), ``labels``
        (name -> settings), ``scored`` (tasks scored), ``unscored`` (tasks never
        scored), ``revisits``.
        """
        return dict(serving=self.serving, totals=dict(self.selector.totals),
                    labels={n: c.label for n, c in self.candidates.items()},
                    scored=len(self.selector.task_scores), unscored=len(self.unscored),
                    revisits=self.revisits)

    # ------------------------------------------------------------- protocol
    def check(self, task_id: TaskId, data: TaskDataLike) -> None:
        """Raise ``ValueError`` if selection cannot learn the task (before anything changes)."""
        from elirl_ros.core.mdp import TabularMDP
        if not isinstance(data.task, TabularMDP):
            raise ValueError('select_configuration scores held-out demonstrations by the '
                             'MaxEnt likelihood of a discrete task (TabularMDP); task '
                             f'{task_id!r} is not one')
        for cand in self.candidates.values():
            cand.model.readout.check(task_id, data)

    def fit_refusal(self) -> Optional[str]:
        """Why a fit made elsewhere cannot be observed: the first configuration's refusal."""
        for name, cand in self.candidates.items():
            why = cand.model.fit_refusal()
            if why is not None:
                return f'select_configuration: configuration {name!r}: {why}'
        return None

    def _scores(self, task_id: TaskId, fit: TaskFit, data: TaskDataLike
                ) -> Optional[Dict[str, float]]:
        """Return the new task's held-out scores, or None when it is not scored."""
        demos = data.demos
        if demos is None or task_id in self:
            return None
        try:
            split_demos(demos)
        except ValueError:
            return None    # a single demonstration of one step
        folds = held_out_folds(data.base_learner, data.task, demos)
        return self.selector.score(folds, data)

    def observe_fit(self, task_id: TaskId, fit: TaskFit, data: TaskDataLike, *,
                    refit: bool = True) -> Tuple[TaskFit, FloatArray]:
        """
        Score a new task (module docstring), then let every configuration observe ``fit``.

        ``refit`` False (an update log replayed): the scores are those handed to
        :meth:`expect_note` (the folds are not fitted again) and the configurations
        observe ``fit`` as it is. Returns ``(fit, s)``, ``s`` the served code.
        """
        task_id = check_task_id(task_id)
        if not isinstance(task_id, str):
            raise ValueError(f'SelectingELIRL task ids are str; got {task_id!r}')
        new = task_id not in self
        if refit:
            self._expected = None
            scores = self._scores(task_id, fit, data)
        else:
            note, self._expected = self._expected, None
            if note is None:
                raise ValueError(f'replaying an update of task {task_id!r} with '
                                 'select_configuration needs its logged scores '
                                 '(expect_note)')
            scores = self._note_scores(note)
        backup = _copy_models([c.model for c in self.candidates.values()])
        try:
            for cand in self.candidates.values():
                cand.model.observe(task_id, fit, data, replay=not refit)
        except BaseException:
            for cand, model in zip(self.candidates.values(), backup):
                cand.model = model
            raise
        if scores is not None:
            self.selector.record(task_id, np.asarray(fit.alpha, dtype=np.float64), scores)
        elif new:
            self.unscored.append(task_id)
        if not new:
            self.revisits += 1
        self._note = {'scores': {n: float(v) for n, v in scores.items()}
                      } if scores is not None else {'scores': None}
        self._update_count += 1
        self._refresh()
        return fit, self.code(task_id)

    def _note_scores(self, note: Mapping[str, Any]) -> Optional[Dict[str, float]]:
        raw = note.get('scores')
        if raw is None:
            return None
        names = [*self.candidates, OWN]
        if not isinstance(raw, Mapping) or sorted(raw) != sorted(names):
            raise ValueError(f'logged selection scores {raw!r} do not name the configurations '
                             f'{names}')
        return {n: float(raw[n]) for n in names}

    def update_note(self) -> Optional[Dict[str, Any]]:
        """Return what an update log keeps of the last observe: ``{'scores': ... or None}``."""
        return None if self._note is None else copy.deepcopy(self._note)

    def expect_note(self, note: Mapping[str, Any]) -> None:
        """Hand back a logged :meth:`update_note` for the next ``observe_fit(refit=False)``."""
        self._expected = dict(note)

    def encode_task(self, task_id: Optional[TaskId], fit: TaskFit,
                    data: TaskDataLike) -> FloatArray:
        """Return the served configuration's code of a task; nothing changes ((0,): OWN)."""
        model = self._served()
        if model is None:
            return np.zeros(0)
        return model.encode(task_id, fit, data)

    def reencode(self, data: Mapping[TaskId, TaskDataLike],
                 progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """
        Re-encode every configuration's tasks against its final basis (all or nothing).

        ``progress(done, total)`` counts the tasks of every configuration; an exception
        it raises leaves every configuration as it was (they are re-encoded on copies,
        swapped in at the end).
        """
        models = _copy_models([c.model for c in self.candidates.values()])
        n = self.n_tasks
        total = n * len(models)
        for i, model in enumerate(models):
            def step(done: int, _total: int, offset: int = i * n) -> None:
                if progress is not None:
                    progress(offset + done, total)
            model.reencode_all(data, step)
        for cand, model in zip(self.candidates.values(), models):
            cand.model = model
        self._update_count += 1
        served = self._served()
        return {} if served is None else {t: served.code(t) for t in self.task_ids}

    def _refresh(self) -> None:
        served = self._served()
        self.k = served.learner.k if served is not None else self.settings[0].k

    # ------------------------------------------------------------ persistence
    def save(self, path: PathArg) -> None:
        """
        Write every configuration, the scores and the totals to ``path`` (one checked file).

        Each configuration's ELIRL is saved by ``ELIRL.save`` and kept byte for
        byte as ``candidate_<i>``; ``scores`` (scored tasks x configurations and
        single-task) and ``totals`` are float64 arrays (exact).
        """
        arrays: Dict[str, npt.NDArray[Any]] = {}
        names = [*self.candidates, OWN]
        with tempfile.TemporaryDirectory(prefix='.selecting-', dir=os.path.dirname(
                os.path.abspath(os.fspath(path)))) as tmp:
            for i, cand in enumerate(self.candidates.values()):
                part = os.path.join(tmp, f'candidate_{i}.npz')
                cand.model.save(part)
                with open(part, 'rb') as f:
                    arrays[f'candidate_{i}'] = np.frombuffer(f.read(), dtype=np.uint8)
        scored = list(self.selector.task_scores)
        arrays['scores'] = np.array([[self.selector.task_scores[t][n] for n in names]
                                     for t in scored], dtype=np.float64).reshape(
                                         len(scored), len(names))
        arrays['totals'] = np.array([self.selector.totals[n] for n in names], dtype=np.float64)
        header = {
            'format': FORMAT_NAME, 'version': FORMAT_VERSION,
            'settings': [_setting_row(s) for s in self.settings],
            'params': {'seed': self.seed, 'init_with_first_k': self.init_with_first_k,
                       'solver': self.solver, 'solver_max_iter': self.solver_max_iter},
            'update_count': self._update_count, 'scored': scored,
            'unscored': list(self.unscored), 'revisits': self.revisits,
            'note': self._note,
        }
        write_checked_npz(path, header, arrays)

    @classmethod
    def _from_state(cls, header: Dict[str, Any],
                    arrays: Dict[str, npt.NDArray[Any]]) -> 'SelectingELIRL':
        from elirl_ros.core.elirl import ELIRL
        settings = [Setting(str(r[0]), int(r[1]), float(r[2]), float(r[3]), float(r[4]),
                            int(r[5])) for r in header['settings']]
        p = header['params']
        obj = cls(settings, int(p['seed']), init_with_first_k=bool(p['init_with_first_k']),
                  solver=str(p['solver']), solver_max_iter=int(p['solver_max_iter']))
        with tempfile.TemporaryDirectory(prefix='.selecting-') as tmp:
            for i, (s, cand) in enumerate(zip(settings, obj.candidates.values())):
                part = os.path.join(tmp, f'candidate_{i}.npz')
                with open(part, 'wb') as f:
                    f.write(np.asarray(arrays[f'candidate_{i}'], dtype=np.uint8).tobytes())
                learner = ELIRL.load(part)
                if (learner.k, learner.mu, learner.lam, learner.rho) != (s.k, s.mu, s.lam, s.rho):
                    raise ValueError(f'configuration {s.name!r} holds an ELIRL of other '
                                     'settings')
                cand.model = LifelongModel(learner, make_readout(s.support))
        ids = [cand.model.task_ids for cand in obj.candidates.values()]
        if any(t != ids[0] for t in ids):
            raise ValueError('the configurations hold different tasks')
        names = [*obj.candidates, OWN]
        scores, totals = arrays['scores'], arrays['totals']
        scored = list(header['scored'])
        if scores.shape != (len(scored), len(names)) or totals.shape != (len(names),):
            raise ValueError('scores and totals disagree with the configurations')
        for t, row in zip(scored, scores):   # the totals are re-added in the same order
            obj.selector.record(str(t), obj.task(t).alpha,
                                {n: float(v) for n, v in zip(names, row)})
        if [obj.selector.totals[n] for n in names] != [float(v) for v in totals]:
            raise ValueError('the totals are not the sums of the scores')
        obj.unscored = list(header['unscored'])
        obj.revisits = int(header['revisits'])
        obj._update_count = int(header['update_count'])
        obj._note = header.get('note')
        obj._refresh()
        return obj


class SelectionReadout(Readout):
    """
    The read-out of a :class:`SelectingELIRL`: the served configuration's reward.

    Parameters
    ----------
    learner : SelectingELIRL
        Asked what it refuses (:meth:`check`, :meth:`fit_refusal`).

    """

    def __init__(self, learner: SelectingELIRL) -> None:
        self.learner = learner

    def __repr__(self) -> str:
        return 'SelectionReadout()'

    def check(self, task_id: TaskId, data: TaskDataLike) -> None:
        """Raise ``ValueError`` if selection cannot learn the task (``SelectingELIRL.check``)."""
        self.learner.check(task_id, data)

    def theta(self, learner: Any, task_id: TaskId, data: Optional[TaskDataLike]) -> FloatArray:
        """Return the served reward (:meth:`SelectingELIRL.served_theta`)."""
        return np.asarray(learner.served_theta(task_id, data), dtype=np.float64)

    def fit_refusal(self) -> Optional[str]:
        """Return the learner's refusal of a fit made elsewhere (None: accepted)."""
        return self.learner.fit_refusal()


def selecting_model(learner: SelectingELIRL) -> LifelongModel:
    """Return ``learner`` behind the lifelong-learner protocol, with its read-out."""
    return LifelongModel(learner, SelectionReadout(learner))
