"""
The lifelong-learner protocol: the one seam the engine and the experiments call.

A :class:`LifelongModel` is a lifelong learner (:class:`elirl_ros.core.elirl.ELIRL`
with its :mod:`encoder <elirl_ros.core.lifelong.encoders>`, or
:class:`elirl_ros.core.crossdomain.CrossDomainELIRL`) and a
:mod:`reward read-out <elirl_ros.core.lifelong.readout>`. Every mode of the learner
(``encoding`` paper / direct / map, ``rho``, ``support_size``, cross-domain) is in
these parts, so its callers have no mode branches:

* :meth:`LifelongModel.observe` ``(task_id, fit, data)``: one task's base-learner fit
  on ALL its demonstrations (spec 2 step 1) and the :class:`TaskData` its mode needs;
  returns the fit that was observed (the MAP refit in ``"map"``) and the code ``s_t``;
* :meth:`LifelongModel.theta` ``(task_id, data)``: the task's reward parameters;
* :meth:`LifelongModel.reencode_all`, :meth:`LifelongModel.save` (load: the
  learner's ``load``, wrapped with the same read-out);
* :meth:`LifelongModel.fit_refusal`: why a fit made elsewhere (a ``TaskFit``
  message, no demonstrations) cannot be used in this mode, or None.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Protocol, Sequence, Tuple

from elirl_ros.core.base import FloatArray, TaskFit
from elirl_ros.core.io import PathArg
from elirl_ros.core.lifelong.base import LifelongBase, Progress, TaskId
from elirl_ros.core.lifelong.readout import BasisReadout, Readout

__all__ = ['TaskData', 'TaskDataLike', 'LifelongModel']


class TaskDataLike(Protocol):
    """What a mode may read of a task (:class:`TaskData`, or an engine's lazy view)."""

    @property
    def group(self) -> Any:
        """The task's group."""

    @property
    def task(self) -> Any:
        """What the base learner fits."""

    @property
    def demos(self) -> Optional[Sequence[Any]]:
        """ALL the task's demonstrations; None for a fit made elsewhere."""

    @property
    def base_learner(self) -> Any:
        """The task's base learner."""


@dataclasses.dataclass(frozen=True)
class TaskData:
    """
    What a mode may need of a task besides its fit.

    Attributes
    ----------
    group : str or int
        The task's group (cross-domain ELIRL; '' for the default group).
    task : object, optional
        What the base learner fits (a ``TabularMDP``, a continuous task).
    demos : sequence, optional
        ALL the task's demonstrations; None for a fit made elsewhere.
    base_learner : BaseLearner, optional
        The task's base learner (``"direct"``: its ``encoding_objective``;
        ``"map"``: its prior fit; ``support_size``: the refit).

    """

    group: Any = ''
    task: Any = None
    demos: Optional[Sequence[Any]] = None
    base_learner: Any = None


class LifelongModel:
    """
    A lifelong learner and its reward read-out, behind one protocol (module docstring).

    Parameters
    ----------
    learner : LifelongBase
        ``ELIRL`` or ``CrossDomainELIRL`` (holds the encoder).
    readout : Readout, optional
        Default :class:`~elirl_ros.core.lifelong.readout.BasisReadout` (``L s_t``).

    """

    def __init__(self, learner: LifelongBase[Any], readout: Optional[Readout] = None) -> None:
        self.learner = learner
        self.readout: Readout = readout if readout is not None else BasisReadout()

    def __repr__(self) -> str:
        return f'LifelongModel({self.learner!r}, {self.readout!r})'

    @property
    def L(self) -> Optional[FloatArray]:
        """Shared basis, shape (d, k); None before the first task (ELIRL)."""
        L: Optional[FloatArray] = getattr(self.learner, 'L')
        return L

    @property
    def task_ids(self) -> Tuple[TaskId, ...]:
        """Observed tasks, in arrival order."""
        return self.learner.task_ids

    @property
    def n_tasks(self) -> int:
        """Number of observed tasks."""
        return self.learner.n_tasks

    @property
    def one_feature_space(self) -> bool:
        """Every task has the basis's d features (False: cross-domain groups)."""
        return self.learner.one_feature_space

    def code(self, task_id: TaskId) -> FloatArray:
        """Return the code ``s`` of a task, shape (k,)."""
        return self.learner.code(task_id)

    def projections(self) -> Tuple[Tuple[Any, FloatArray], ...]:
        """Return ``(group, Psi_g)`` of every group (empty for single-domain ELIRL)."""
        return self.learner.projections()

    def fit_refusal(self) -> Optional[str]:
        """Why a fit made elsewhere cannot be used in this mode (None: it can)."""
        return self.learner.fit_refusal() or self.readout.fit_refusal()

    def observe(self, task_id: TaskId, fit: TaskFit, data: TaskDataLike, *,
                replay: bool = False) -> Tuple[TaskFit, FloatArray]:
        """
        Add or revisit a task (spec 2 steps 2-6, in the learner's mode).

        Parameters
        ----------
        task_id : str or int
            The task (a new one is added).
        fit : TaskFit
            The base learner's fit on ALL the task's demonstrations (or a fit
            made elsewhere, ``data.demos`` None).
        data : TaskData
            What the mode needs (checked before anything changes).
        replay : bool
            ``fit`` is what was observed before (an update log replayed): it is
            observed as it is, without the mode's refit or the read-out's check.

        Returns
        -------
        fit : TaskFit
            The fit that was observed (``"map"``: the MAP refit).
        s : ndarray of shape (k,)
            The task's code.

        """
        if not replay:
            self.readout.check(task_id, data)
        return self.learner.observe_fit(task_id, fit, data, refit=not replay)

    def encode(self, task_id: Optional[TaskId], fit: TaskFit, data: TaskDataLike) -> FloatArray:
        """
        Return a task's code against the current basis; nothing changes.

        A known task's stored fit is re-encoded (as :meth:`reencode_all` would);
        another's ``fit`` is encoded as the learner's mode would (``"map"``: after
        a MAP refit against ``L``): the experiments' "only encoded" tasks.
        """
        return self.learner.encode_task(task_id, fit, data)

    def theta(self, task_id: TaskId, data: Optional[TaskDataLike] = None) -> FloatArray:
        """Return a task's reward parameters, a new ndarray (``data``: for the read-out)."""
        return self.readout.theta(self.learner, task_id, data)

    def reencode_all(self, data: Mapping[TaskId, TaskDataLike],
                     progress: Optional[Progress] = None) -> None:
        """
        Re-encode every task against the final basis ("ELIRL re-optimised", spec 2).

        ``progress(done, total)``, optional, is called after each task's new code;
        an exception it raises (a cancel) propagates with nothing changed: every
        code is computed before any is stored.
        """
        self.learner.reencode(data, progress)

    def save(self, path: PathArg) -> None:
        """Write the learner's state to ``path`` (the read-out keeps nothing to save)."""
        self.learner.save(path)
