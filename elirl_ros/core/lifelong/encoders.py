"""
ELIRL's encoders: how a task's fit becomes its code ``s_t`` (spec 2 step 3 and variants).

An :class:`Encoder` is one of ELIRL's encoding modes (``ELIRL(encoding=...)``):

* :class:`PaperEncoder` (``"paper"``): ``s = argmin_s (alpha - L s)^T H (alpha - L s) +
  mu ||s||_1`` (spec 2 step 3, :func:`elirl_ros.core.lasso.encode`);
* :class:`DirectEncoder` (``"direct"``): that code refined on the task's actual
  likelihood, ``argmin_s (2/n) NLL_t(L s) + mu ||s||_1``
  (:func:`elirl_ros.core.variants.direct_encode`); needs the task's demonstrations
  (its ``objective``), so a fit made elsewhere is refused;
* :class:`MapEncoder` (``"map"``): the paper's code, of a fit that is first refitted
  as a MAP estimate with a prior at ``L s``
  (:func:`elirl_ros.core.variants.basis_informed_fit`, weight ``prior_weight``,
  ``map_rounds`` alternations); a fit made elsewhere is observed as it is.

Each encoder has two steps, called by :meth:`elirl_ros.core.elirl.ELIRL.observe_fit`:
:meth:`Encoder.prepare` (before the update: the fit to observe and the objective the
code needs) and :meth:`Encoder.code` (step 3 itself, against the basis without the
task). :meth:`Encoder.objectives` gives what :meth:`ELIRL.reencode_all` needs.
:func:`make_encoder` builds one from its name; :data:`ENCODERS` names them.
"""

from __future__ import annotations

import inspect
import math
import numbers
from typing import TYPE_CHECKING, Any, Dict, Mapping, Optional, Tuple

from elirl_ros.core import lasso, variants
from elirl_ros.core.base import FloatArray, TaskFit

if TYPE_CHECKING:  # pragma: no cover - typing only
    from elirl_ros.core.lifelong.base import TaskId
    from elirl_ros.core.lifelong.model import TaskDataLike

__all__ = ['Encoder', 'PaperEncoder', 'DirectEncoder', 'MapEncoder', 'ENCODERS',
           'make_encoder']


class Encoder:
    """
    The paper's encoder (spec 2 step 3); the base of the other modes.

    Attributes
    ----------
    name : str
        The mode's name (``ELIRL(encoding=name)``).
    needs_objective : bool
        :meth:`code` needs the task's likelihood (and so its demonstrations).

    """

    name = "paper"
    needs_objective = False

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def params(self) -> Dict[str, Any]:
        """Return the mode's own hyper-parameters (saved with the learner)."""
        return {}

    def prepare(self, model: Any, task_id: 'TaskId', fit: TaskFit, data: 'TaskDataLike', *,
                refit: bool = True) -> Tuple[TaskFit, Optional[variants.EncodingObjective]]:
        """
        Return the fit to observe and the objective :meth:`code` needs (None: none).

        Parameters
        ----------
        model : ELIRL
            The learner, before the update.
        task_id : str or int
            The task.
        fit : TaskFit
            Its base learner's plain fit on ALL its demonstrations.
        data : TaskData
            Its base learner, task and demonstrations (``demos`` None: a fit
            made elsewhere).
        refit : bool
            False when the fit is already what is observed (an update log replayed).

        """
        return fit, None

    def code(self, alpha: FloatArray, hessian: FloatArray, L: FloatArray, mu: float,
             objective: Optional[variants.EncodingObjective]) -> FloatArray:
        """Return ``s`` of shape (k,) for ``(alpha (d,), hessian (d, d))`` against ``L (d, k)``."""
        return lasso.encode(alpha, hessian, L, mu, check_psd=False)

    def objective(self, data: 'TaskDataLike') -> Optional[variants.EncodingObjective]:
        """Return the task's objective :meth:`code` needs (None: the mode needs none)."""
        return None

    def objectives(self, data: Mapping['TaskId', 'TaskDataLike']
                   ) -> Optional[Dict['TaskId', variants.EncodingObjective]]:
        """Return every task's objective for a re-encoding (None: the mode needs none)."""
        return None

    def encode_new(self, model: Any, fit: TaskFit, data: 'TaskDataLike') -> FloatArray:
        """
        Return the code a task that is not in the basis would get now; nothing changes.

        ``model.encode`` of ``fit`` (with the objective the mode needs): the
        experiments' "only encoded" tasks.
        """
        s: FloatArray = model.encode(fit.alpha, fit.hessian, objective=self.objective(data))
        return s

    def fit_refusal(self) -> Optional[str]:
        """Why a fit made elsewhere cannot be observed in this mode; None if it can."""
        return None


PaperEncoder = Encoder


def task_objective(data: 'TaskDataLike') -> variants.EncodingObjective:
    """
    Return a task's ``(2/n) NLL`` from its base learner (``encoding_objective``).

    Raises ``ValueError`` without demonstrations or a base learner that has none.
    """
    learner = data.base_learner
    make = getattr(learner, 'encoding_objective', None)
    if make is None:
        raise ValueError(f"encoding='direct' needs a base learner with encoding_objective "
                         f'(the task likelihood); {type(learner).__name__} has none')
    if data.demos is None:
        raise ValueError("encoding='direct' needs the task's demonstrations (its "
                         "likelihood); a fit made elsewhere cannot be encoded directly")
    objective: variants.EncodingObjective = make(data.task, list(data.demos))
    return objective


class DirectEncoder(Encoder):
    """Direct encoding: the paper's code refined on the task's likelihood (module doc)."""

    name = "direct"
    needs_objective = True

    def prepare(self, model: Any, task_id: 'TaskId', fit: TaskFit, data: 'TaskDataLike', *,
                refit: bool = True) -> Tuple[TaskFit, Optional[variants.EncodingObjective]]:
        """Return the fit as it is and the task's likelihood on all its demonstrations."""
        return fit, task_objective(data)

    def objective(self, data: 'TaskDataLike') -> Optional[variants.EncodingObjective]:
        """Return the task's likelihood on all its demonstrations."""
        return task_objective(data)

    def code(self, alpha: FloatArray, hessian: FloatArray, L: FloatArray, mu: float,
             objective: Optional[variants.EncodingObjective]) -> FloatArray:
        """Return the direct code, warm started from the paper's."""
        s = super().code(alpha, hessian, L, mu, None)
        if objective is None:
            raise ValueError("encoding='direct' needs the task's objective "
                             "(objective=..., e.g. MaxEntIRL().encoding_objective(mdp, "
                             "demos)); got objective=None")
        return variants.direct_encode(objective, L, mu, s0=s).s

    def objectives(self, data: Mapping['TaskId', 'TaskDataLike']
                   ) -> Optional[Dict['TaskId', variants.EncodingObjective]]:
        """Return every task's likelihood."""
        return {tid: task_objective(d) for tid, d in data.items()}

    def fit_refusal(self) -> Optional[str]:
        """Return why a fit is refused: the code needs the task's demonstrations."""
        return ("encoding='direct' encodes each task by its likelihood, which needs the "
                "task's demonstrations, not a fit")


def accepts_prior(base: Any) -> bool:
    """Whether ``base.fit`` takes ``prior_mean`` and ``prior_weight`` (``encoding='map'``)."""
    try:
        params = inspect.signature(base.fit).parameters
    except (TypeError, ValueError):
        return False
    return 'prior_mean' in params and 'prior_weight' in params


class MapEncoder(Encoder):
    """
    MAP base learner: refit alpha with a prior at ``L s`` before the update (module doc).

    Parameters
    ----------
    prior_weight : float >= 0, default 1.0
        Weight ``w`` of the prior ``(w/2) ||alpha - L s||^2`` (units of the summed NLL).
    map_rounds : int >= 1, default 2
        Alternations of ``s`` and ``alpha``.

    """

    name = "map"

    def __init__(self, prior_weight: float = 1.0, map_rounds: int = 2) -> None:
        try:
            w = float(prior_weight)
        except (TypeError, ValueError):
            raise ValueError(f"prior_weight must be a real number; got {prior_weight!r}") from None
        if not math.isfinite(w) or w < 0:
            raise ValueError(f"prior_weight must be a finite number >= 0; got {prior_weight!r}")
        if (isinstance(map_rounds, bool) or not isinstance(map_rounds, numbers.Integral)
                or map_rounds < 1):
            raise ValueError(f"map_rounds must be an integer >= 1; got map_rounds={map_rounds!r}")
        self.prior_weight: float = w
        self.map_rounds: int = int(map_rounds)

    def __repr__(self) -> str:
        return f"MapEncoder(prior_weight={self.prior_weight!r}, map_rounds={self.map_rounds})"

    def params(self) -> Dict[str, Any]:
        """Return ``prior_weight`` and ``map_rounds``."""
        return {"prior_weight": self.prior_weight, "map_rounds": self.map_rounds}

    def prepare(self, model: Any, task_id: 'TaskId', fit: TaskFit, data: 'TaskDataLike', *,
                refit: bool = True) -> Tuple[TaskFit, Optional[variants.EncodingObjective]]:
        """
        Return the MAP fit against the current ``L`` (no objective).

        The fit is observed as it is for a task that gets a one-hot code, before
        the first task, without demonstrations (a fit made elsewhere) and with
        ``refit=False``. For a revisit the current ``L`` still holds the task's
        previous contribution; the code itself is encoded against the basis
        without it, as in :meth:`ELIRL.observe`.
        """
        if not refit or data.demos is None:
            return fit, None
        if not accepts_prior(data.base_learner):
            raise ValueError(f"encoding='map' needs a base learner whose fit takes "
                             f'prior_mean / prior_weight; {type(data.base_learner).__name__} '
                             'does not')
        if model.L is None or model._one_hot_index(task_id) is not None:
            return fit, None
        mapped, _ = variants.basis_informed_fit(
            data.base_learner, data.task, data.demos, model.L, model.mu,
            prior_weight=self.prior_weight, rounds=self.map_rounds, start=fit)
        return mapped, None

    def encode_new(self, model: Any, fit: TaskFit, data: 'TaskDataLike') -> FloatArray:
        """Return the code of the task's MAP fit against the current ``L`` (nothing changes)."""
        return variants.basis_informed_fit(
            data.base_learner, data.task, data.demos, model.L, model.mu,
            prior_weight=self.prior_weight, rounds=self.map_rounds, start=fit)[1]


#: Encoder classes by mode name (``ELIRL(encoding=...)``).
ENCODERS = {"paper": PaperEncoder, "direct": DirectEncoder, "map": MapEncoder}


def make_encoder(name: str, *, prior_weight: float = 1.0, map_rounds: int = 2) -> Encoder:
    """
    Return the encoder of mode ``name`` (``"paper"``, ``"direct"`` or ``"map"``).

    ``prior_weight`` and ``map_rounds`` are :class:`MapEncoder`'s (validated for
    every mode, as ELIRL always did).
    """
    if name not in ENCODERS:
        raise ValueError(f"encoding must be one of {tuple(ENCODERS)}; got encoding={name!r}")
    map_encoder = MapEncoder(prior_weight, map_rounds)
    if name == "map":
        return map_encoder
    encoder: Encoder = ENCODERS[name]()
    return encoder
