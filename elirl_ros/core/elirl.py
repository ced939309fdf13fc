"""
ELIRL: online shared reward basis (Mendez, Shivkumar & Eaton, NeurIPS 2018).

Implements spec sections 1 and 2 (``/work/shared/spec/ELIRL.md``).  ELIRL
consumes per-task ``(alpha, hessian)`` pairs from any base learner (MaxEnt
IRL, AME-IRL); :meth:`ELIRL.observe` never calls the base learner itself (the
mode-aware convenience :meth:`ELIRL.observe_task` does).  Each task's reward is
``theta_t = L s_t`` with a shared basis ``L`` of shape (d, k) and a sparse code
``s_t`` of shape (k,).  The lifelong objective (spec 1) is::

    min_L 1/T sum_t min_{s_t} (alpha_t - L s_t)^T H_t (alpha_t - L s_t) + mu ||s_t||_1
          + lam ||L||_F^2

``H_t`` is the PER-DEMONSTRATION Hessian of the base learner's NLL at
``alpha_t`` (spec 1), which sets the scale that ``mu`` and ``lam`` refer to.

Per-task update (:meth:`ELIRL.observe`, spec 2 steps 2-6)::

    H   <- symmetrise(H), negative eigenvalues clipped to 0       (step 2)
    s   <- argmin_s (alpha - L s)^T H (alpha - L s) + mu ||s||_1   (step 3)
    A   <- A + (s s^T) kron H                     (dk, dk)         (step 4)
    b   <- b + vec(H alpha s^T)                   (dk,), vec column-major
    vec(L) <- (A/T + lam I)^{-1} (b/T)            Cholesky         (step 5)
    columns of L with squared norm < 1e-10 <- fresh N(0, 1) draws  (step 6)

Initialisation: ``L ~ N(0, 1)^{d x k}`` from ``np.random.default_rng(seed)``
when the first task arrives (``d`` taken from it).  With
``init_with_first_k`` the first ``k`` distinct tasks get the one-hot codes
``e_0 .. e_{k-1}`` in arrival order instead of step 3.

Revisits (spec 2, "Revisiting a task"): the task's stored contribution is
removed from ``A`` and ``b``, ``L`` is re-solved with ``T - 1`` tasks (steps
5-6, so zero columns are re-drawn from the generator), the new ``(alpha, H)`` is
encoded against that ``L``, added back and ``L`` re-solved with ``T`` tasks;
``T`` does not grow.  Choices made here:

* a task that got a one-hot code on arrival (``init_with_first_k`` and arrival
  index < k) is, on a revisit, re-encoded against the basis without it like any
  other task (spec 2), once the initialisation phase is over (``T > k``: some
  task beyond the first k has arrived).  Exception, while ``T <= k``: the
  column its one-hot code filled holds no other task's information in the
  basis without it (it is re-drawn at random, step 6), so encoding against it
  would fit noise; such a revisit keeps the one-hot code ``e_index``, which is
  also what its first arrival with all demonstrations would have given;
* if the revisited task is the only one (``T - 1 == 0``) the "basis without
  it" is the initial random draw ``L0`` (stored), with ``A = 0``, ``b = 0``;
* the learner keeps the exact state it had just before the most recent
  observe (A, b, L and generator state "without" that task).  When the same
  task is observed again before any other task, that state is restored instead
  of subtracting in floating point.  Hence a revisit of the most recent task
  gives BIT-IDENTICAL A, b, L (and later random column draws) to the task
  having first arrived with the new ``(alpha, H)``, and consecutive observes of
  one task depend only on the last of them.

Re-optimisation (:meth:`ELIRL.reencode_all`): step 3 for every stored task
against the final ``L``; ``A``, ``b`` and ``L`` are untouched, and the codes
that are in ``A`` and ``b`` are kept separately (``TaskRecord.s_basis``) so
later revisits subtract exactly what was added.

Encoding modes (``encoding``, beyond the paper; the encoders of
:mod:`elirl_ros.core.lifelong.encoders`, on :mod:`elirl_ros.core.variants`):

* ``"paper"`` (default): step 3 as above, on the task's ``(alpha, H)``;
* ``"direct"``: the code minimises ``(2/n) NLL_t(L s) + mu ||s||_1`` on the
  task's actual likelihood (:func:`~elirl_ros.core.variants.direct_encode`,
  warm started from the paper's code), given as ``objective=`` to
  :meth:`ELIRL.observe` / :meth:`ELIRL.encode` / :meth:`ELIRL.reencode_all`;
  the basis update keeps the ``(alpha, H)`` form with that code;
* ``"map"``: the encoder is the paper's, but :meth:`ELIRL.observe_task` fits
  ``alpha`` as a MAP estimate with a prior at ``L s``
  (:func:`~elirl_ros.core.variants.basis_informed_fit`, weight
  ``prior_weight``, ``map_rounds`` alternations) before observing it.

Tasks that get a one-hot code are the same in every mode (no basis to use).
:meth:`ELIRL.observe` never calls a base learner; :meth:`ELIRL.observe_task`
is the mode-aware convenience that does (fit, then observe).

L-step solvers (``solver``, :mod:`elirl_ros.core.lifelong.solvers`): step 5 by
``"exact"`` Cholesky factorisation of ``A/T + lam I`` on every update, or by
``"iterative"`` preconditioned conjugate gradients warm started from the previous
``L`` (the preconditioner: the Cholesky factor of an earlier system and the leading
directions of the tasks added since, kept with the state; the exact solve when the
iteration does not converge within ``solver_max_iter`` iterations, whose factor
then preconditions the next steps).
The iterative ``L`` agrees with the exact solve of the same system to 1e-9
(relative); :meth:`ELIRL.solver_stats` counts factorisations and fallbacks.

Storage of ``A`` (dk, dk): the learner keeps its upper block triangle only (the
(d, d) blocks on and above the diagonal, :func:`_kron_update`), which is all the
solves read, so step 4 writes about half of the matrix; :attr:`ELIRL.A` and the
saved file give the whole symmetric matrix. The buffer that the state let go of
(the state without the previous task) is written by the next update instead of a
new one, so a stream of updates reuses three (dk, dk) buffers.

Persistence: :meth:`ELIRL.save` / :meth:`ELIRL.load` (atomic, no pickle,
SHA-256 checked, see :mod:`elirl_ros.core.io`) round-trip everything,
including the generator state, so a loaded learner behaves bit-identically to
one that was never saved.
"""

from __future__ import annotations

import numbers
import sys
import types
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

from elirl_ros.core import variants
from elirl_ros.core.base import FloatArray, TaskFit, project_psd
from elirl_ros.core.io import PathArg, StateFileError, write_checked_npz
from elirl_ros.core.lifelong.base import (LifelongBase, MetaValue, Progress, TaskId,
                                          check_metadata, check_task_id, copy_rng,
                                          pack_metadata, unpack_metadata)
from elirl_ros.core.lifelong.encoders import Encoder, make_encoder
from elirl_ros.core.lifelong.model import TaskData, TaskDataLike
from elirl_ros.core.lifelong.solvers import (DEFAULT_MAX_ITER, BasisSolver, Factor, SolverStats,
                                             Step, frozen_factor, make_solver,
                                             update_directions)

__all__ = ["ELIRL", "TaskRecord", "ELIRLStateError", "project_psd"]

FORMAT_NAME = "elirl_ros.core.elirl.ELIRL"
#: Version 2 stacks the per-task arrays (alpha (d,), hessian (d, d), s and s_basis
#: (k,)) into members ``task_<name>_<c>`` of at most :data:`STACK_BYTES` bytes each
#: (``task_rows[name]`` tasks per member, arrival order) instead of four members per
#: task, so loading does not grow with the archive's member count and saving needs
#: no copy of all Hessians at once; version 1 files load too.
FORMAT_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)
STACK_BYTES = 32 << 20
_TASK_ARRAYS = ("alpha", "hessian", "s", "s_basis")
#: Squared column norm under which a column of L is re-drawn (spec 2 step 6).
ZERO_COLUMN_TOL = 1e-10

#: A task's contribution to A and b: a TaskRecord or ``(s, hessian, alpha)``.
Contribution = Union["TaskRecord", Tuple[FloatArray, FloatArray, FloatArray]]


class ELIRLStateError(StateFileError):
    """A saved ELIRL state file is corrupt, tampered with or of another version."""


def _readonly(arr: npt.ArrayLike) -> FloatArray:
    """
    Read-only float64 array; shares memory with an array that already is one.

    Internal arrays are never modified in place, so sharing is safe.
    """
    if isinstance(arr, np.ndarray) and arr.dtype == np.float64 and not arr.flags.writeable:
        return arr
    out = np.array(arr, dtype=np.float64, copy=True)
    out.flags.writeable = False
    return out


def _freeze(arr: FloatArray) -> FloatArray:
    """Mark a fresh float64 array that nobody else holds as read-only (no copy)."""
    assert arr.dtype == np.float64
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class TaskRecord:
    """
    What ELIRL stores about one task (all arrays read-only).

    Attributes
    ----------
    task_id : str or int
    index : int
        Arrival position (0-based) among distinct tasks.
    alpha : ndarray of shape (d,)
        Latest single-task optimum.
    hessian : ndarray of shape (d, d)
        Latest per-demonstration Hessian after :func:`project_psd`.
    s : ndarray of shape (k,)
        Current code (the one in ``A`` and ``b``, or its re-optimised value).
    s_basis : ndarray of shape (k,)
        The code whose contribution is in ``A`` and ``b``.
    n_observations : int
        How many times :meth:`ELIRL.observe` was called for this task.
    metadata : mapping of str -> ndarray or str or int or float or bool
        Free-form per-task data (read-only view).

    """

    task_id: TaskId
    index: int
    alpha: FloatArray
    hessian: FloatArray
    s: FloatArray
    s_basis: FloatArray
    n_observations: int
    metadata: Mapping[str, MetaValue]


class _Without(NamedTuple):
    """Exact learner state without ``task_id``, from which its last observe started."""

    task_id: TaskId
    A: FloatArray
    b: FloatArray
    L: FloatArray
    rng_state: Dict[str, Any]
    factor: Optional[Factor] = None


#: The shared validation helpers, under the names this module always had.
_check_task_id = check_task_id
_check_metadata = check_metadata
_copy_rng = copy_rng


class ELIRL(LifelongBase[TaskRecord]):
    """
    Efficient Lifelong IRL: online shared basis ``L`` and sparse codes (spec 2).

    Parameters
    ----------
    k : int >= 1
        Number of latent components (columns of ``L``).
    mu : float >= 0
        L1 weight of the encoder (spec 2 step 3), at the scale of the
        per-demonstration Hessian.
    lam : float > 0
        Frobenius weight on ``L`` (makes step 5's matrix SPD).
    seed : int >= 0
        Seed of the generator for ``L``'s initial draw and column re-draws.
    init_with_first_k : bool
        Give the first ``k`` distinct tasks the one-hot codes ``e_t``.
    encoding : {"paper", "direct", "map"}, default "paper"
        Encoding mode (module docstring).
    prior_weight : float >= 0, default 1.0
        ``"map"`` only: weight ``w`` of the prior ``(w/2) ||alpha - L s||^2``
        (units of the summed NLL).
    map_rounds : int >= 1, default 2
        ``"map"`` only: alternations of ``s`` and ``alpha``.
    rho : float >= 0, default 0.0
        Weight of a group lasso over the rows of ``L`` in the L step
        (:func:`elirl_ros.core.variants.row_sparse_basis`: shared feature
        selection, beyond the paper; any encoding mode).  0 is the paper's
        L step exactly.
    solver : {"exact", "iterative"}, default "exact"
        How step 5 is solved (module docstring): a Cholesky factorisation on
        every update, or conjugate gradients preconditioned with an earlier
        factorisation (the same ``L`` to 1e-9, relative).
    solver_max_iter : int >= 1, default 25
        ``"iterative"`` only: iterations before a step falls back to the exact
        solve (and refreshes the preconditioner).

    Raises
    ------
    ValueError
        If ``k < 1``, ``mu < 0``, ``lam <= 0``, an unknown ``encoding``, a
        negative ``prior_weight``, ``map_rounds < 1``, a negative ``rho``, an
        unknown ``solver``, ``solver_max_iter < 1``, or a parameter has the
        wrong type.

    """

    FORMAT_NAME = FORMAT_NAME
    SUPPORTED_VERSIONS = SUPPORTED_VERSIONS
    STATE_ERROR = ELIRLStateError

    def __init__(self, k: int, mu: float, lam: float, seed: int = 0,
                 init_with_first_k: bool = True, *, encoding: str = "paper",
                 prior_weight: float = 1.0, map_rounds: int = 2, rho: float = 0.0,
                 solver: str = "exact", solver_max_iter: int = DEFAULT_MAX_ITER) -> None:
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ValueError(f"k must be an integer >= 1; got k={k!r}")
        try:
            mu_f, lam_f = float(mu), float(lam)
        except (TypeError, ValueError):
            raise ValueError(
                f"mu and lam must be real numbers; got mu={mu!r}, lam={lam!r}") from None
        if not np.isfinite(mu_f) or mu_f < 0:
            raise ValueError(f"mu must be a finite number >= 0; got mu={mu!r}")
        if not np.isfinite(lam_f) or lam_f <= 0:
            raise ValueError(f"lam must be a finite number > 0; got lam={lam!r}")
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0; got seed={seed!r}")
        if not isinstance(init_with_first_k, (bool, np.bool_)):
            raise ValueError(
                f"init_with_first_k must be a bool; got init_with_first_k={init_with_first_k!r}")
        #: The encoding mode (:mod:`elirl_ros.core.lifelong.encoders`): step 3.
        self.encoder: Encoder = make_encoder(encoding, prior_weight=prior_weight,
                                             map_rounds=map_rounds)
        try:
            rho_f = float(rho)
        except (TypeError, ValueError):
            raise ValueError(f"rho must be a real number; got rho={rho!r}") from None
        if isinstance(rho, bool) or not np.isfinite(rho_f) or rho_f < 0:
            raise ValueError(f"rho must be a finite number >= 0; got rho={rho!r}")
        #: The L-step solver (:mod:`elirl_ros.core.lifelong.solvers`): step 5.
        self.basis_solver: BasisSolver = make_solver(solver, max_iter=solver_max_iter)
        super().__init__()
        self.rho: float = rho_f
        self.solver: str = self.basis_solver.name
        self.solver_max_iter: int = int(solver_max_iter)
        self.encoding: str = self.encoder.name
        self.prior_weight: float = float(prior_weight)
        self.map_rounds: int = int(map_rounds)
        self.k: int = int(k)
        self.mu: float = mu_f
        self.lam: float = lam_f
        self.seed: int = int(seed)
        self.init_with_first_k: bool = bool(init_with_first_k)
        self._rng: np.random.Generator = np.random.default_rng(self.seed)
        self._d: Optional[int] = None
        self._L: Optional[np.ndarray] = None
        self._L0: Optional[np.ndarray] = None
        self._A: Optional[np.ndarray] = None
        self._b: Optional[np.ndarray] = None
        self._without: Optional[_Without] = None
        self._factor: Optional[Factor] = None
        self._solver_stats: SolverStats = SolverStats()
        #: A (dk, dk) buffer that no state array uses any more, filled by the next
        #: Kronecker update instead of a fresh allocation, or None (not part of the
        #: state; with the state's two, as many as an update held before).
        self._spare_buffer: Optional[np.ndarray] = None

    def __repr__(self) -> str:
        mode = "" if self.encoding == "paper" else f", encoding={self.encoding!r}" + "".join(
            f", {key}={value!r}" for key, value in self.encoder.params().items())
        if self.rho:
            mode += f", rho={self.rho!r}"
        if self.solver != "exact":
            mode += f", solver={self.solver!r}"
        return (f"ELIRL(k={self.k}, mu={self.mu!r}, lam={self.lam!r}, seed={self.seed}, "
                f"init_with_first_k={self.init_with_first_k}{mode}; d={self._d}, "
                f"n_tasks={self.n_tasks})")

    # ------------------------------------------------------------------ state
    @property
    def d(self) -> Optional[int]:
        """Feature dimension (int; None before the first task)."""
        return self._d

    @property
    def L(self) -> Optional[FloatArray]:
        """Shared basis, ndarray of shape (d, k), read-only; None before the first task."""
        return self._L

    @property
    def A(self) -> Optional[FloatArray]:
        """
        Accumulator sum of (s s^T) kron H, ndarray of shape (d*k, d*k), read-only.

        A fresh symmetric array on every access (O((dk)^2)): the learner keeps only
        the upper block triangle (:func:`_kron_update`), which is all its solves read.
        """
        return None if self._A is None else _freeze(_symmetrized(self._A, self.k))

    @property
    def b(self) -> Optional[FloatArray]:
        """Accumulator sum of vec(H alpha s^T), ndarray of shape (d*k,), read-only."""
        return self._b

    @property
    def L0(self) -> Optional[FloatArray]:
        """Initial random draw of L, ndarray of shape (d, k), read-only; None before."""
        return self._L0

    def theta(self, task_id: TaskId) -> FloatArray:
        """Return ``theta_t = L s_t``, ndarray of shape (d,) (KeyError if unknown)."""
        rec = self.task(task_id)
        assert self._L is not None   # a known task implies a basis
        return self._L @ rec.s

    # ------------------------------------------------------------- validation
    def _check_pair(self, alpha: npt.ArrayLike, hessian: npt.ArrayLike
                    ) -> Tuple[FloatArray, FloatArray]:
        alpha_a = np.asarray(alpha, dtype=np.float64)
        H = np.asarray(hessian, dtype=np.float64)
        if alpha_a.ndim != 1 or alpha_a.shape[0] < 1:
            raise ValueError(
                f"alpha must have shape (d,) with d >= 1; got shape {alpha_a.shape}")
        d = alpha_a.shape[0]
        if self._d is not None and d != self._d:
            raise ValueError(
                f"alpha must have shape ({self._d},) (the learner's d); got shape "
                f"{alpha_a.shape}")
        if H.ndim != 2 or H.shape[0] != H.shape[1]:
            raise ValueError(f"hessian must be a square matrix; got shape {H.shape}")
        if H.shape != (d, d):
            raise ValueError(
                f"hessian must have shape ({d}, {d}) to match alpha; got {H.shape}")
        if not np.all(np.isfinite(alpha_a)):
            raise ValueError(f"alpha must be finite; got {alpha_a}")
        if not np.all(np.isfinite(H)):
            raise ValueError("hessian must be finite; got NaN or inf entries")
        return alpha_a.copy(), project_psd(H)

    # ---------------------------------------------------------------- algebra
    def _solve(self, A: FloatArray, b: FloatArray, T: int, rng: np.random.Generator,
               d: int, start: FloatArray, factor: Optional[Factor],
               update: Optional[FloatArray] = None) -> Tuple[FloatArray, Step]:
        """
        Solve vec(L) = (A/T + lam I)^{-1} (b/T), then re-draw zero columns (steps 5-6).

        The solve is this learner's :attr:`basis_solver` (``start``: the previous
        ``L`` (d, k), where the iterative solver starts; ``factor``: its
        preconditioner, returned updated in the :class:`Step`; ``update``: the
        leading directions of the task just added, which the iterative solver
        takes into it). With ``rho > 0``
        that solution starts the row-sparse L step
        (:func:`elirl_ros.core.variants.row_sparse_basis`), so the step stays a
        pure function of ``(A, b, T)`` (and, iterative, of ``start``, ``factor`` and
        ``update``).
        """
        k = self.k
        step = self.basis_solver.solve(A, b, T, self.lam, start.reshape(-1, order="F"),
                                       factor, update)
        L = step.vec_L.reshape((d, k), order="F").copy()
        if self.rho > 0.0 and T > 0:
            M_rho = _symmetrized(A, k)           # a new array: divided in place
            M_rho /= T
            M_rho[np.diag_indices_from(M_rho)] += self.lam
            L = variants.row_sparse_basis(M_rho, b / T, self.rho, d, k, start=L).L
        for j in range(k):
            if L[:, j] @ L[:, j] < ZERO_COLUMN_TOL:
                L[:, j] = rng.standard_normal(d)
        return L, step

    def _spare(self, dk: int) -> Optional[np.ndarray]:
        """Return a (dk, dk) buffer for the next Kronecker update, or None (allocate one)."""
        buf, self._spare_buffer = self._spare_buffer, None
        if buf is None or buf.shape != (dk, dk):
            return None
        buf.flags.writeable = True
        return buf

    def _recycle(self, dropped: Tuple[Optional[np.ndarray], ...]) -> None:
        """
        Keep one (dk, dk) array that the state just let go of as the spare buffer.

        Only an array that nothing else can hold: no state array, no view, and no
        reference beyond the caller's tuple (:attr:`A` hands out copies, so
        outside code never holds one; the count is a second guard).
        """
        keep = (self._A, self._without.A if self._without is not None else None)
        for buf in dropped:
            if (buf is None or self._spare_buffer is not None
                    or any(buf is x for x in keep)
                    or buf.base is not None or not buf.flags.owndata
                    or not buf.flags.f_contiguous):
                continue
            # references: the caller's tuple, this loop's name, getrefcount's argument
            if sys.getrefcount(buf) <= 3:
                self._spare_buffer = buf

    def solver_stats(self) -> Dict[str, Any]:
        """
        Return the L step's counters (diagnostics): solver, solves, factorisations, ...

        ``fallbacks``: iterative steps that did not converge within
        ``solver_max_iter`` iterations and were solved exactly (see
        :class:`~elirl_ros.core.lifelong.solvers.SolverStats`).
        """
        return {"solver": self.solver, **self._solver_stats.as_dict()}

    def _code(self, alpha: FloatArray, hessian: FloatArray, L: FloatArray,
              objective: Optional[variants.EncodingObjective]) -> FloatArray:
        """Step 3 in this learner's mode: the paper's code, refined directly if asked."""
        return self.encoder.code(alpha, hessian, L, self.mu, objective)

    def encode(self, alpha: npt.ArrayLike, hessian: npt.ArrayLike,
               objective: Optional[variants.EncodingObjective] = None) -> FloatArray:
        """
        Code of ``(alpha, hessian)`` against the current ``L``; no state change.

        Steps 2-3 of spec 2 (the experiments' "only encoded" tasks).

        Parameters
        ----------
        alpha : ndarray of shape (d,)
            Single-task optimum of the task (spec 2, step 1).
        hessian : ndarray of shape (d, d)
            Per-demonstration Hessian at ``alpha`` (symmetric PSD).
        objective : EncodingObjective, optional
            The task's ``(2/n) NLL`` (``encoding="direct"``, where it is required).

        Returns
        -------
        s : ndarray of shape (k,)

        Raises
        ------
        ValueError
            Before the first task (no ``L`` yet), or on bad input.

        """
        if self._L is None:
            raise ValueError("no task observed yet: the basis L is not initialised")
        alpha_a, H = self._check_pair(alpha, hessian)
        return self._code(alpha_a, H, self._L, objective)

    def observe(self, task_id: TaskId, alpha: npt.ArrayLike, hessian: npt.ArrayLike,
                metadata: Optional[Mapping[str, MetaValue]] = None, *,
                objective: Optional[variants.EncodingObjective] = None) -> FloatArray:
        """
        Add a task, or revisit one, and update ``L`` (spec 2 steps 2-6).

        Parameters
        ----------
        task_id : str or int
            Task identifier (a new one adds the task).
        alpha : ndarray of shape (d,)
            Single-task optimum of the base learner on ALL the task's
            demonstrations so far.
        hessian : ndarray of shape (d, d)
            Per-demonstration Hessian at ``alpha`` (symmetrised and projected
            to PSD here).
        metadata : dict or None
            Per-task data to store (str -> ndarray/str/int/float/bool);
            replaces the stored dict, None keeps it (empty for a new task).
        objective : EncodingObjective, optional
            The task's ``(2/n) NLL`` on ALL its demonstrations; required with
            ``encoding="direct"`` unless the task gets a one-hot code.

        Returns
        -------
        s : ndarray of shape (k,)
            The task's code, now in ``A`` and ``b``.

        Raises
        ------
        ValueError
            On a bad task_id, wrong d, non-square hessian, NaN/inf or bad
            metadata.  The learner's state is unchanged on any error.

        """
        task_id = _check_task_id(task_id)
        alpha_a, H = self._check_pair(alpha, hessian)
        return self._observe(task_id, alpha_a, H, _check_metadata(metadata), objective)

    def _observe(self, task_id: TaskId, alpha: FloatArray, hessian: FloatArray,
                 meta: Optional[Mapping[str, MetaValue]],
                 objective: Optional[variants.EncodingObjective]) -> FloatArray:
        """Implement :meth:`observe` on validated input."""
        d, k = alpha.shape[0], self.k
        rng = _copy_rng(self._rng)
        old = self._records.get(task_id)
        L0 = self._L0
        factor = self._factor
        steps: List[Step] = []
        # ---- the state without this task
        A: FloatArray
        b: FloatArray
        L: FloatArray
        if self._L is None or self._A is None or self._b is None or L0 is None:
            L = L0 = _freeze(rng.standard_normal((d, k)))
            A = _freeze(np.zeros((d * k, d * k), order="F"))
            b = _freeze(np.zeros(d * k))
            T_base = 0
        elif old is None:
            A, b, L, T_base = self._A, self._b, self._L, self.n_tasks
        elif self._without is not None and self._without.task_id == task_id:
            A, b, L = self._without.A, self._without.b, self._without.L
            rng.bit_generator.state = self._without.rng_state
            factor = self._without.factor
            T_base = self.n_tasks - 1
        else:
            T_base = self.n_tasks - 1
            if T_base == 0:
                A = _freeze(np.zeros((d * k, d * k), order="F"))
                b = _freeze(np.zeros(d * k))
                L = L0
            else:
                s_o, H_o = old.s_basis, old.hessian
                A = _freeze(_kron_update(self._A, s_o, H_o, np.subtract,
                                         out=self._spare(d * k)))
                b = _freeze(self._b - np.kron(s_o, H_o @ old.alpha))
                L, step = self._solve(A, b, T_base, rng, d, self._L, factor)
                L, factor = _freeze(L), step.factor
                steps.append(step)
        without = _Without(task_id, _readonly(A), _readonly(b), _readonly(L),
                           dict(rng.bit_generator.state), factor)   # arrays: fresh or frozen
        # ---- encode (step 3, or one-hot initialisation)
        index = old.index if old is not None else len(self._order)
        one_hot = self._one_hot_index(task_id)
        if one_hot is not None:
            s = np.zeros(k)
            s[one_hot] = 1.0
        else:
            s = self._code(alpha, hessian, L, objective)
        # ---- accumulate and solve (steps 4-6)
        A_new, b_new = _add_contribution(A, b, (s, hessian, alpha), out=self._spare(d * k))
        update = (update_directions(s, hessian, T_base + 1, self.lam)
                  if factor is not None and self.basis_solver.uses_updates else None)
        L_new, step = self._solve(A_new, b_new, T_base + 1, rng, d, L, factor, update)
        steps.append(step)
        if not np.all(np.isfinite(L_new)):  # pragma: no cover - guarded by validation
            raise FloatingPointError("non-finite basis after the update")
        # ---- commit (nothing above mutated self)
        if meta is None:
            meta = old.metadata if old is not None else types.MappingProxyType({})
        s_ro = _readonly(s)
        self._records[task_id] = TaskRecord(
            task_id=task_id, index=index, alpha=_readonly(alpha), hessian=_readonly(hessian),
            s=s_ro, s_basis=s_ro,
            n_observations=(old.n_observations + 1) if old is not None else 1,
            metadata=meta)
        if old is None:
            self._order.append(task_id)
        self._d = d
        self._L0 = L0
        self._L = _freeze(L_new)
        dropped = (self._A, self._without.A if self._without is not None else None)
        self._A = _freeze(A_new)
        self._b = _freeze(b_new)
        self._rng = rng
        self._without = without
        self._recycle(dropped)
        self._factor = step.factor
        for done in steps:
            self._solver_stats.add(done)
        self._update_count += 1
        return s_ro

    def observe_task(self, task_id: TaskId, learner: Any, task: Any, demos: Any,
                     metadata: Optional[Mapping[str, MetaValue]] = None, *,
                     start: Optional[TaskFit] = None) -> Tuple[TaskFit, FloatArray]:
        """
        Fit a task with ``learner`` the way this learner's mode needs, then observe it.

        ``"paper"``: ``learner.fit(task, demos)``, then :meth:`observe`.
        ``"direct"``: the same fit, observed with
        ``objective=learner.encoding_objective(task, demos)``.  ``"map"``: the
        plain fit, then (unless the task gets a one-hot code)
        :func:`~elirl_ros.core.variants.basis_informed_fit` against the current
        ``L`` (for a revisit that ``L`` still holds the task's previous
        contribution; the code itself is encoded against the basis without it,
        as in :meth:`observe`).

        Parameters
        ----------
        task_id : str or int
            Task identifier.
        learner : BaseLearner
            E.g. :class:`elirl_ros.core.maxent.MaxEntIRL` (``"direct"`` needs its
            ``encoding_objective``, ``"map"`` its ``fit(..., prior_mean=,
            prior_weight=)``).
        task, demos
            What ``learner.fit`` takes (ALL the task's demonstrations).
        metadata : dict or None
            As in :meth:`observe`.
        start : TaskFit, optional
            The plain fit, if already computed.

        Returns
        -------
        fit : TaskFit
            The fit whose ``(alpha, hessian)`` was observed.
        s : ndarray of shape (k,)
            The task's code.

        """
        fit = start if start is not None else learner.fit(task, demos)
        return self.observe_fit(task_id, fit, TaskData(task=task, demos=demos,
                                                       base_learner=learner),
                                metadata=metadata)

    def observe_fit(self, task_id: TaskId, fit: TaskFit, data: TaskDataLike, *,
                    refit: bool = True, metadata: Optional[Mapping[str, MetaValue]] = None
                    ) -> Tuple[TaskFit, FloatArray]:
        """
        Observe a task's fit the way this learner's encoder needs (the protocol's observe).

        The encoder (:meth:`Encoder.prepare
        <elirl_ros.core.lifelong.encoders.Encoder.prepare>`) turns ``fit`` into the
        fit to observe (``"map"``: the MAP refit against the current ``L``) and
        the objective its code needs (``"direct"``: the task's likelihood), then
        :meth:`observe` updates ``L``.

        Parameters
        ----------
        task_id : str or int
            The task (a new one is added).
        fit : TaskFit
            The plain fit on ALL the task's demonstrations.
        data : TaskData
            The task, its demonstrations (None: a fit made elsewhere) and its
            base learner.
        refit : bool
            False: observe ``fit`` as it is (an update log replayed).
        metadata : dict or None
            As in :meth:`observe`.

        Returns
        -------
        (fit, s) : TaskFit, ndarray of shape (k,)
            As :meth:`observe_task` returns them.

        """
        task_id = _check_task_id(task_id)
        fit, objective = self.encoder.prepare(self, task_id, fit, data, refit=refit)
        return fit, self.observe(task_id, fit.alpha, fit.hessian, metadata, objective=objective)

    def encode_task(self, task_id: Optional[TaskId], fit: TaskFit,
                    data: TaskDataLike) -> FloatArray:
        """
        Return a task's code against the current ``L``; no state change.

        A known task: its stored ``(alpha, hessian)`` re-encoded, as
        :meth:`reencode_all` would (with the objective the encoder builds from
        ``data``). Another (``task_id`` None or unknown): ``fit`` encoded as the
        encoder would (:meth:`Encoder.encode_new
        <elirl_ros.core.lifelong.encoders.Encoder.encode_new>`; ``"map"``: after
        its MAP refit against ``L``).
        """
        if self._L is None:
            raise ValueError("no task observed yet: the basis L is not initialised")
        rec = self._records.get(task_id) if task_id is not None else None
        if rec is None:
            return self.encoder.encode_new(self, fit, data)
        return self._code(rec.alpha, rec.hessian, self._L, self.encoder.objective(data))

    def reencode(self, data: Mapping[TaskId, TaskDataLike],
                 progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """Return :meth:`reencode_all` with the objectives the encoder builds from ``data``."""
        return self.reencode_all(self.encoder.objectives(data), progress)

    def fit_refusal(self) -> Optional[str]:
        """Why this learner's encoder cannot observe a fit made elsewhere; None if it can."""
        return self.encoder.fit_refusal()

    def reencode_all(self, objectives: Optional[Mapping[TaskId, variants.EncodingObjective]]
                     = None, progress: Optional[Progress] = None) -> Dict[TaskId, FloatArray]:
        """
        Re-run step 3 for every task against the final ``L`` ("ELIRL re-optimised").

        ``A``, ``b`` and ``L`` are untouched; ``code``/``theta`` change.

        Parameters
        ----------
        objectives : mapping of task_id -> EncodingObjective, optional
            ``encoding="direct"``: each task's objective (required for every
            task); ignored in the other modes.
        progress : callable (done, total), optional
            Called after each task's new code is computed. Every code is computed
            before any is stored, so an exception it raises (a cancel) propagates
            with the learner exactly as before the call.

        Returns
        -------
        dict of task_id -> ndarray of shape (k,)
            The new codes.

        Raises
        ------
        ValueError
            With ``encoding="direct"`` and a task missing from ``objectives``.

        """
        if self._L is None:
            return {}
        L = self._L
        if self.encoder.needs_objective:
            missing = [tid for tid in self._order if objectives is None or tid not in objectives]
            if missing:
                raise ValueError(
                    "encoding='direct': reencode_all needs objectives for every task; "
                    f"missing {missing[:10]}")
        obj = objectives or {}
        new = {}
        for done, (tid, rec) in enumerate(self._records.items(), 1):
            new[tid] = self._code(rec.alpha, rec.hessian, L, obj.get(tid))
            if progress is not None:
                progress(done, len(self._records))
        for tid, s in new.items():
            self._records[tid] = _replace(self._records[tid], s=_readonly(s))
        self._update_count += 1
        return {tid: self._records[tid].s for tid in self._order}

    # ------------------------------------------------------------ persistence
    def save(self, path: PathArg) -> None:
        """
        Write the whole learner state to ``path`` atomically (no pickle).

        The file (see :mod:`elirl_ros.core.io`) holds ``L``, ``L0``, ``A``,
        ``b``, every task's record and metadata, the exact state without the
        most recently observed task, the generator state (JSON), the
        hyper-parameters and ``update_count``, with a SHA-256 checksum.

        Parameters
        ----------
        path : str or os.PathLike
            Replaced atomically if it exists.

        """
        arrays: Dict[str, npt.NDArray[Any]] = {}
        tasks: List[Dict[str, Any]] = []
        records = [self._records[tid] for tid in self._order]
        task_rows: Dict[str, int] = {}
        if records:
            for name in _TASK_ARRAYS:
                rows = task_rows[name] = max(1, STACK_BYTES // max(
                    1, getattr(records[0], name).nbytes))
                for c in range(0, len(records), rows):
                    arrays[f"task_{name}_{c // rows}"] = np.stack(
                        [getattr(r, name) for r in records[c:c + rows]])
        for i, tid in enumerate(self._order):
            rec = self._records[tid]
            scalars, array_keys = pack_metadata(i, rec.metadata, arrays)
            tasks.append({"task_id": tid, "index": rec.index,
                          "n_observations": rec.n_observations,
                          "meta_scalars": scalars, "meta_arrays": array_keys})
        without: Optional[Dict[str, Any]] = None
        derived = False
        if self._without is not None:
            w = self._without
            arrays["without_A"] = _symmetrized(w.A, self.k)
            arrays["without_b"], arrays["without_L"] = w.b, w.L
            without = {"task_id": w.task_id, "rng_state": w.rng_state,
                       "factor": _factor_key(w.factor, self._factor)}
            if without["factor"] == "own" and w.factor is not None:
                without["factor_state"] = w.factor.state()
                m = None
                if self._factor is not None and w.factor.c is self._factor.c:
                    without["factor"] = "own_shared_c"   # the current factor, fewer directions
                    m = _prefix_rank(w.factor, self._factor)
                else:
                    arrays["without_factor"] = w.factor.c
                if m is not None:       # its directions: the first m of the current factor's
                    without["factor_rank"] = m
                else:
                    _put_directions(arrays, "without_factor", w.factor)
            # A and b are the state without the last task plus its contribution;
            # when that recomputation is bit-exact, store A and b only once.
            A_re, b_re = _add_contribution(w.A, w.b, self._records[w.task_id])
            derived = bool(np.array_equal(A_re, np.asarray(self._A))
                           and np.array_equal(b_re, np.asarray(self._b)))
        if self._L is not None and self._L0 is not None:
            arrays["L"], arrays["L0"] = self._L, self._L0
            if not derived and self._A is not None and self._b is not None:
                arrays["A"], arrays["b"] = _symmetrized(self._A, self.k), self._b
        if self._factor is not None:
            arrays["factor"] = self._factor.c
            _put_directions(arrays, "factor", self._factor)
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "params": {"k": self.k, "mu": self.mu, "lam": self.lam, "seed": self.seed,
                       "init_with_first_k": self.init_with_first_k,
                       "encoding": self.encoding, "prior_weight": self.prior_weight,
                       "map_rounds": self.map_rounds, "rho": self.rho,
                       "solver": self.solver, "solver_max_iter": self.solver_max_iter},
            "d": self._d,
            "update_count": self._update_count,
            "rng_state": self._rng.bit_generator.state,
            "tasks": tasks,
            "without": without,
            "A_b_derived": derived,
            "task_rows": task_rows,
            "solver_stats": self._solver_stats.as_dict(),
            "factor_state": self._factor.state() if self._factor is not None else None,
        }
        write_checked_npz(path, header, arrays)

    @classmethod
    def _from_state(cls, header: Dict[str, Any], arrays: Dict[str, npt.NDArray[Any]]
                    ) -> "ELIRL":
        p = header["params"]
        # files from before the encoding modes have none of the three keys: "paper"
        obj = cls(k=p["k"], mu=p["mu"], lam=p["lam"], seed=p["seed"],
                  init_with_first_k=p["init_with_first_k"],
                  encoding=p.get("encoding", "paper"),
                  prior_weight=p.get("prior_weight", 1.0), map_rounds=p.get("map_rounds", 2),
                  rho=p.get("rho", 0.0),
                  # files from before the iterative solver were learned with the exact one
                  solver=p.get("solver", "exact"),
                  solver_max_iter=p.get("solver_max_iter", DEFAULT_MAX_ITER))
        obj._solver_stats = SolverStats(**header.get("solver_stats", {}))
        if "factor" in arrays:
            obj._factor = _loaded_factor(frozen_factor(arrays["factor"]),
                                         header["factor_state"], arrays, "factor",
                                         len(header["tasks"]))
        obj._rng.bit_generator.state = header["rng_state"]
        obj._update_count = int(header["update_count"])
        d = header["d"]
        w = header["without"]
        if w is not None:
            key = w.get("factor")
            w_factor: Optional[Factor] = None
            if key == "current":
                w_factor = obj._factor
            elif key == "own":
                w_factor = _loaded_factor(frozen_factor(arrays["without_factor"]),
                                          w["factor_state"], arrays, "without_factor",
                                          len(header["tasks"]) - 1)
            elif key == "own_shared_c" and obj._factor is not None:
                w_factor = _loaded_factor(obj._factor.c, w["factor_state"], arrays,
                                          "without_factor", obj._factor.T0,
                                          prefix_of=obj._factor, rank=w.get("factor_rank"))
            obj._without = _Without(w["task_id"],
                                    _freeze(_block_upper(arrays["without_A"], obj.k)),
                                    _readonly(arrays["without_b"]),
                                    _readonly(arrays["without_L"]), w["rng_state"], w_factor)
        if d is not None:
            obj._d = int(d)
            obj._L, obj._L0 = _readonly(arrays["L"]), _readonly(arrays["L0"])
            if not header["A_b_derived"]:
                obj._A, obj._b = _freeze(_block_upper(arrays["A"], obj.k)), _readonly(arrays["b"])
        rows: Dict[str, int] = header.get("task_rows", {}) if int(header["version"]) >= 2 else {}
        for key, arr in arrays.items():
            if key.startswith("task_"):
                arr.flags.writeable = False   # the tasks' arrays are read-only views of it

        def row(i: int, name: str) -> FloatArray:
            if rows:
                n = int(rows[name])
                return _readonly(arrays[f"task_{name}_{i // n}"][i % n])
            return _readonly(arrays[f"t{i}_{name}"])

        for i, t in enumerate(header["tasks"]):
            tid = t["task_id"]
            rec = TaskRecord(
                task_id=tid, index=int(t["index"]),
                alpha=row(i, "alpha"), hessian=row(i, "hessian"),
                s=row(i, "s"), s_basis=row(i, "s_basis"),
                n_observations=int(t["n_observations"]),
                metadata=unpack_metadata(t, arrays))
            obj._records[tid] = rec
            obj._order.append(tid)
        if d is not None:
            if header["A_b_derived"]:
                if obj._without is None:
                    raise ValueError("A and b are derived but the file has no 'without' state")
                A, b = _add_contribution(obj._without.A, obj._without.b,
                                         obj._records[obj._without.task_id])
                obj._A, obj._b = _readonly(A), _readonly(b)
            dk = int(d) * obj.k
            if (obj._L is None or obj._L.shape != (int(d), obj.k)
                    or obj._A is None or obj._b is None
                    or obj._A.shape != (dk, dk) or obj._b.shape != (dk,)):
                raise ValueError("array shapes disagree with d and k")
        return obj


def _put_directions(arrays: Dict[str, npt.NDArray[Any]], key: str, factor: Factor) -> None:
    """
    Store a factor's low-rank terms ``Z`` (dk, m) and ``U`` (m, m) as ``key_lowrank_Z``, ``_U``.

    (The file layout of ``ELIRL.save``; the keys ``key_Z`` and ``key_G`` of the
    version before, whose directions were scaled by the current number of
    tasks, are not read: such a file loads without its low-rank terms, as one
    from before them does.)
    """
    if factor.Z is not None and factor.U is not None:
        arrays[f"{key}_lowrank_Z"], arrays[f"{key}_lowrank_U"] = factor.Z, factor.U


def _prefix_rank(factor: Factor, current: Optional[Factor]) -> Optional[int]:
    """
    Return ``m`` when ``factor``'s low-rank terms are the first ``m`` of ``current``'s.

    That is the "without" state's factor after a PCG step (the step appended the
    task's directions), so a file stores them once. None otherwise.
    """
    if (current is None or factor.Z is None or factor.U is None or current.Z is None
            or current.U is None or factor.rank > current.rank):
        return None
    m = factor.rank
    same_Z = np.array_equal(current.Z[:, :m], factor.Z)
    return m if same_Z and np.array_equal(current.U[:m, :m], factor.U) else None


def _loaded_factor(c: Any, state: List[Any], arrays: Mapping[str, npt.NDArray[Any]],
                   key: str, n_tasks: int, prefix_of: Optional[Factor] = None,
                   rank: Optional[int] = None) -> Factor:
    """
    Return a file's factor: ``c``, its ``state`` and the ``Z``, ``U`` stored at ``key``.

    With ``rank``: ``Z`` and ``U`` are the first ``rank`` of ``prefix_of``'s
    (:func:`_prefix_rank`; the leading block of a bordered Cholesky factor is
    the factor of the leading block). ``n_tasks``: the ``T0`` of a factor from
    a file that does not say it (older files: then its state's number of
    tasks, an upper bound that only steers the preconditioner).
    """
    state = list(state)[:4]
    if len(state) < 4:
        state.append(max(int(n_tasks), 1))
    if rank is not None and prefix_of is not None and prefix_of.Z is not None \
            and prefix_of.U is not None:
        m = int(rank)
        Z_src, U_src = prefix_of.Z[:, :m], prefix_of.U[:m, :m]
    elif f"{key}_lowrank_Z" in arrays and f"{key}_lowrank_U" in arrays:
        Z_src, U_src = arrays[f"{key}_lowrank_Z"], arrays[f"{key}_lowrank_U"]
    else:                       # none, or a file from before the terms (or their scaling)
        return Factor(c, *state)
    Z = _readonly(np.asfortranarray(Z_src, dtype=np.float64))
    U = _readonly(np.asfortranarray(U_src, dtype=np.float64))
    return Factor(c, *state)._replace(Z=Z, U=U)


def _factor_key(factor: Optional[Factor], current: Optional[Factor]) -> Optional[str]:
    """Return how a file stores the "without" state's factor: None, "current" or "own"."""
    if factor is None:
        return None
    return "current" if factor is current else "own"


def _add_contribution(A: FloatArray, b: FloatArray, rec: Contribution,
                      out: Optional[np.ndarray] = None) -> Tuple[FloatArray, FloatArray]:
    """
    Return ``A + (s s^T) kron H`` and ``b + vec(H alpha s^T)`` (spec 2 step 4).

    ``A`` and the result in block-upper storage (:func:`_kron_update`, ``out``).

    ``rec`` is a :class:`TaskRecord` (its ``s_basis``) or a tuple
    ``(s, hessian, alpha)``.  ``vec(H alpha s^T) = s kron (H alpha)``
    (column-major vec).
    """
    if isinstance(rec, TaskRecord):
        s, hessian, alpha = rec.s_basis, rec.hessian, rec.alpha
    else:
        s, hessian, alpha = rec
    return _kron_update(A, s, hessian, np.add, out=out), b + np.kron(s, hessian @ alpha)


def _kron_update(A: FloatArray, s: FloatArray, hessian: FloatArray, op: Any,
                 out: Optional[np.ndarray] = None) -> FloatArray:
    """
    Return ``op(A, (s s^T) kron H)`` in block-upper storage, ``op`` ``np.add`` or ``np.subtract``.

    Block-upper storage of a symmetric (d*k, d*k) matrix: its (d, d) blocks
    ``(i, j)`` with ``i <= j`` (the diagonal blocks in full), the blocks below the
    diagonal zero. That is all a solve reads (``symv``, ``potrf`` and ``pocon``
    read the upper triangle), and it halves what an update writes;
    :func:`_symmetrized` gives the whole matrix. Every stored entry is
    bit-identical to ``op(A, np.kron(np.outer(s, s), hessian))`` (the same product
    ``(s_i s_j) H_ab`` combined with the same entry of ``A``); ``A``'s blocks
    below the diagonal are not read.

    The result is in Fortran order (the order LAPACK factors in place), filled
    one column panel (``d`` columns) at a time.

    Parameters
    ----------
    A : ndarray of shape (d*k, d*k)
        The accumulator (any memory order; block-upper or full).
    s : ndarray of shape (k,)
        The task's code.
    hessian : ndarray of shape (d, d)
        The task's (projected, exactly symmetric) Hessian.
    op : numpy ufunc
        ``np.add`` (add the contribution) or ``np.subtract`` (remove it).
    out : ndarray of shape (d*k, d*k), optional
        A Fortran-ordered buffer in block-upper storage (its blocks below the
        diagonal zero) that nothing else uses, written over; None: a new one.

    """
    k, d = s.shape[0], hessian.shape[0]
    ss = np.outer(s, s)
    h_t = np.ascontiguousarray(np.asarray(hessian).T)
    if out is None:
        out = np.zeros((d * k, d * k), order="F")
    A_f = np.asarray(A)
    term = np.empty(k * d * d)
    # column panel j: the blocks (i, j), i <= j, i.e. rows :(j + 1) d of d columns;
    # the panel's term (ss[i, j] H) is built contiguously, then combined with A's
    for j in range(k):
        m = (j + 1) * d
        np.multiply(ss[:j + 1, j][None, :, None], h_t[:, None, :],
                    out=term[:m * d].reshape(d, j + 1, d))   # [b, i, a] = ss[i, j] H[a, b]
        cols = slice(j * d, (j + 1) * d)
        op(A_f[:m, cols], term[:m * d].reshape(d, m).T, out=out[:m, cols])
    return out


def _symmetrized(A: FloatArray, k: int) -> FloatArray:
    """
    Return the whole symmetric matrix (d*k, d*k) of ``A`` in block-upper storage.

    A new Fortran-ordered array: the blocks ``(i, j)``, ``i <= j``, of ``A`` and
    below the diagonal their transposes (:func:`_kron_update`).
    """
    full = np.array(A, dtype=np.float64, order="F", copy=True)
    d = full.shape[0] // k
    for j in range(k):
        for i in range(j + 1, k):
            full[i * d:(i + 1) * d, j * d:(j + 1) * d] = full[j * d:(j + 1) * d,
                                                              i * d:(i + 1) * d].T
    return full


def _block_upper(A: npt.ArrayLike, k: int) -> np.ndarray:
    """
    Return a symmetric (d*k, d*k) matrix (a file's ``A``) in block-upper storage.

    A new Fortran-ordered float64 array; an array of another shape is returned
    as a plain copy (the caller's shape check reports it).
    """
    out = np.array(A, dtype=np.float64, order="F", copy=True)
    if out.ndim != 2 or out.shape[0] != out.shape[1] or k < 1 or out.shape[0] % k:
        return out
    d = out.shape[0] // k
    for j in range(k):
        out[(j + 1) * d:, j * d:(j + 1) * d] = 0.0
    return out


def _replace(rec: TaskRecord, **changes: Any) -> TaskRecord:
    from dataclasses import replace
    return replace(rec, **changes)
