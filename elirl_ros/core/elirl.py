"""
ELIRL: online shared reward basis (Mendez, Shivkumar & Eaton, NeurIPS 2018).

Implements spec sections 1 and 2 (``/work/shared/spec/ELIRL.md``).  ELIRL
consumes per-task ``(alpha, hessian)`` pairs from any base learner (MaxEnt
IRL, AME-IRL) and never calls the base learner itself.  Each task's reward is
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
  index < k) keeps that one-hot code on every revisit, so a revisit gives what
  its first arrival with all demonstrations would have given;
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

Persistence: :meth:`ELIRL.save` / :meth:`ELIRL.load` (atomic, no pickle,
SHA-256 checked, see :mod:`elirl_ros.core.io`) round-trip everything,
including the generator state, so a loaded learner behaves bit-identically to
one that was never saved.
"""

from __future__ import annotations

import numbers
import types
from dataclasses import dataclass
from typing import Mapping, NamedTuple, Optional, Union

import numpy as np
import scipy.linalg

from elirl_ros.core import lasso
from elirl_ros.core.base import project_psd
from elirl_ros.core.io import StateFileError, read_checked_npz, write_checked_npz

__all__ = ["ELIRL", "TaskRecord", "ELIRLStateError", "project_psd"]

FORMAT_NAME = "elirl_ros.core.elirl.ELIRL"
FORMAT_VERSION = 1
#: Squared column norm under which a column of L is re-drawn (spec 2 step 6).
ZERO_COLUMN_TOL = 1e-10

TaskId = Union[str, int]
MetaValue = Union[np.ndarray, str, int, float, bool]


class ELIRLStateError(StateFileError):
    """A saved ELIRL state file is corrupt, tampered with or of another version."""


def _readonly(arr):
    """
    Read-only float64 array; shares memory with an array that already is one.

    Internal arrays are never modified in place, so sharing is safe.
    """
    if isinstance(arr, np.ndarray) and arr.dtype == np.float64 and not arr.flags.writeable:
        return arr
    arr = np.array(arr, dtype=np.float64, copy=True)
    arr.flags.writeable = False
    return arr


def _freeze(arr):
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
    alpha: np.ndarray
    hessian: np.ndarray
    s: np.ndarray
    s_basis: np.ndarray
    n_observations: int
    metadata: Mapping[str, MetaValue]


class _Without(NamedTuple):
    """Exact learner state without ``task_id``, from which its last observe started."""

    task_id: TaskId
    A: np.ndarray
    b: np.ndarray
    L: np.ndarray
    rng_state: dict


def _check_task_id(task_id):
    if isinstance(task_id, bool) or not isinstance(task_id, (str, numbers.Integral)):
        raise ValueError(
            f"task_id must be a str or an int; got {task_id!r} of type {type(task_id).__name__}")
    if isinstance(task_id, str):
        if not task_id:
            raise ValueError("task_id must be a non-empty string; got ''")
        return task_id
    return int(task_id)


def _check_metadata(metadata):
    """Validate and freeze a metadata dict (str -> ndarray/str/int/float/bool)."""
    if metadata is None:
        return None
    if not isinstance(metadata, Mapping):
        raise ValueError(f"metadata must be a dict; got {type(metadata).__name__}")
    out = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"metadata keys must be non-empty strings; got {key!r}")
        if isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, str):
            out[key] = value
        elif isinstance(value, numbers.Integral):
            out[key] = int(value)
        elif isinstance(value, numbers.Real):
            out[key] = float(value)
        elif isinstance(value, np.ndarray):
            if value.dtype.kind not in "biuf":
                raise ValueError(
                    f"metadata[{key!r}] must be a numeric or bool array; got dtype {value.dtype}")
            arr = value.copy()
            arr.flags.writeable = False
            out[key] = arr
        else:
            raise ValueError(
                f"metadata[{key!r}] must be an ndarray, str, int, float or bool; "
                f"got {type(value).__name__}")
    return types.MappingProxyType(out)


def _copy_rng(rng):
    bit_gen = type(rng.bit_generator)()
    bit_gen.state = rng.bit_generator.state
    return np.random.Generator(bit_gen)


class ELIRL:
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

    Raises
    ------
    ValueError
        If ``k < 1``, ``mu < 0``, ``lam <= 0``, or a parameter has the wrong type.

    """

    def __init__(self, k, mu, lam, seed=0, init_with_first_k=True):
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
        self.k = int(k)
        self.mu = mu_f
        self.lam = lam_f
        self.seed = int(seed)
        self.init_with_first_k = bool(init_with_first_k)
        self._rng = np.random.default_rng(self.seed)
        self._d: Optional[int] = None
        self._L: Optional[np.ndarray] = None
        self._L0: Optional[np.ndarray] = None
        self._A: Optional[np.ndarray] = None
        self._b: Optional[np.ndarray] = None
        self._records: dict = {}
        self._order: list = []
        self._update_count = 0
        self._without: Optional[_Without] = None

    def __repr__(self):
        return (f"ELIRL(k={self.k}, mu={self.mu!r}, lam={self.lam!r}, seed={self.seed}, "
                f"init_with_first_k={self.init_with_first_k}; d={self._d}, "
                f"n_tasks={self.n_tasks})")

    # ------------------------------------------------------------------ state
    @property
    def d(self):
        """Feature dimension (int; None before the first task)."""
        return self._d

    @property
    def L(self):
        """Shared basis, ndarray of shape (d, k), read-only; None before the first task."""
        return self._L

    @property
    def A(self):
        """Accumulator sum of (s s^T) kron H, ndarray of shape (d*k, d*k), read-only."""
        return self._A

    @property
    def b(self):
        """Accumulator sum of vec(H alpha s^T), ndarray of shape (d*k,), read-only."""
        return self._b

    @property
    def L0(self):
        """Initial random draw of L, ndarray of shape (d, k), read-only; None before."""
        return self._L0

    @property
    def task_ids(self):
        """Ids of the tasks seen (tuple), in arrival order."""
        return tuple(self._order)

    @property
    def n_tasks(self):
        """T (int): the number of distinct tasks that have updated ``L``."""
        return len(self._order)

    @property
    def update_count(self):
        """Version counter (int): +1 on every observe and every reencode_all."""
        return self._update_count

    def __contains__(self, task_id):
        return task_id in self._records

    def task(self, task_id):
        """Return the frozen :class:`TaskRecord` of ``task_id`` (KeyError if unknown)."""
        try:
            return self._records[task_id]
        except (KeyError, TypeError):
            raise KeyError(
                f"unknown task_id {task_id!r}; known tasks: {list(self._order)[:20]}"
                + (" ..." if len(self._order) > 20 else "")) from None

    def code(self, task_id):
        """Return the current code ``s_t``, ndarray of shape (k,) (KeyError if unknown)."""
        return self.task(task_id).s

    def theta(self, task_id):
        """Return ``theta_t = L s_t``, ndarray of shape (d,) (KeyError if unknown)."""
        rec = self.task(task_id)
        return self._L @ rec.s

    # ------------------------------------------------------------- validation
    def _check_pair(self, alpha, hessian):
        alpha = np.asarray(alpha, dtype=float)
        hessian = np.asarray(hessian, dtype=float)
        if alpha.ndim != 1 or alpha.shape[0] < 1:
            raise ValueError(f"alpha must have shape (d,) with d >= 1; got shape {alpha.shape}")
        d = alpha.shape[0]
        if self._d is not None and d != self._d:
            raise ValueError(
                f"alpha must have shape ({self._d},) (the learner's d); got shape {alpha.shape}")
        if hessian.ndim != 2 or hessian.shape[0] != hessian.shape[1]:
            raise ValueError(f"hessian must be a square matrix; got shape {hessian.shape}")
        if hessian.shape != (d, d):
            raise ValueError(
                f"hessian must have shape ({d}, {d}) to match alpha; got {hessian.shape}")
        if not np.all(np.isfinite(alpha)):
            raise ValueError(f"alpha must be finite; got {alpha}")
        if not np.all(np.isfinite(hessian)):
            raise ValueError("hessian must be finite; got NaN or inf entries")
        return alpha.copy(), project_psd(hessian)

    # ---------------------------------------------------------------- algebra
    def _solve(self, A, b, T, rng, d):
        """Solve vec(L) = (A/T + lam I)^{-1} (b/T), then re-draw zero columns (steps 5-6)."""
        k = self.k
        M = A / T
        M[np.diag_indices_from(M)] += self.lam
        factor = scipy.linalg.cho_factor(M, lower=False, overwrite_a=True, check_finite=False)
        vec_L = scipy.linalg.cho_solve(factor, b / T, check_finite=False)
        L = vec_L.reshape((d, k), order="F").copy()
        for j in range(k):
            if L[:, j] @ L[:, j] < ZERO_COLUMN_TOL:
                L[:, j] = rng.standard_normal(d)
        return L

    def encode(self, alpha, hessian):
        """
        Code of ``(alpha, hessian)`` against the current ``L``; no state change.

        Steps 2-3 of spec 2 (the experiments' "only encoded" tasks).

        Parameters
        ----------
        alpha : ndarray of shape (d,)
            Single-task optimum of the task (spec 2, step 1).
        hessian : ndarray of shape (d, d)
            Per-demonstration Hessian at ``alpha`` (symmetric PSD).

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
        alpha, hessian = self._check_pair(alpha, hessian)
        return lasso.encode(alpha, hessian, self._L, self.mu, check_psd=False)

    def observe(self, task_id, alpha, hessian, metadata=None):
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
        alpha, hessian = self._check_pair(alpha, hessian)
        meta = _check_metadata(metadata)
        d, k = alpha.shape[0], self.k
        rng = _copy_rng(self._rng)
        old = self._records.get(task_id)
        L0 = self._L0
        # ---- the state without this task
        if self._L is None:
            L = L0 = _freeze(rng.standard_normal((d, k)))
            A = _freeze(np.zeros((d * k, d * k)))
            b = _freeze(np.zeros(d * k))
            T_base = 0
        elif old is None:
            A, b, L, T_base = self._A, self._b, self._L, self.n_tasks
        elif self._without is not None and self._without.task_id == task_id:
            A, b, L = self._without.A, self._without.b, self._without.L
            rng.bit_generator.state = self._without.rng_state
            T_base = self.n_tasks - 1
        else:
            T_base = self.n_tasks - 1
            if T_base == 0:
                A = _freeze(np.zeros((d * k, d * k)))
                b = _freeze(np.zeros(d * k))
                L = self._L0
            else:
                s_o, H_o = old.s_basis, old.hessian
                A = _freeze(self._A - np.kron(np.outer(s_o, s_o), H_o))
                b = _freeze(self._b - np.kron(s_o, H_o @ old.alpha))
                L = _freeze(self._solve(A, b, T_base, rng, d))
        without = _Without(task_id, _readonly(A), _readonly(b), _readonly(L),
                           rng.bit_generator.state)   # no copies: fresh or frozen
        # ---- encode (step 3, or one-hot initialisation)
        index = old.index if old is not None else len(self._order)
        if self.init_with_first_k and index < k:
            s = np.zeros(k)
            s[index] = 1.0
        else:
            s = lasso.encode(alpha, hessian, L, self.mu, check_psd=False)
        # ---- accumulate and solve (steps 4-6)
        A_new, b_new = _add_contribution(A, b, (s, hessian, alpha))
        L_new = self._solve(A_new, b_new, T_base + 1, rng, d)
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
        self._A = _freeze(A_new)
        self._b = _freeze(b_new)
        self._rng = rng
        self._without = without
        self._update_count += 1
        return s_ro

    def reencode_all(self):
        """
        Re-run step 3 for every task against the final ``L`` ("ELIRL re-optimised").

        ``A``, ``b`` and ``L`` are untouched; ``code``/``theta`` change.

        Returns
        -------
        dict of task_id -> ndarray of shape (k,)
            The new codes.

        """
        if self._L is None:
            return {}
        new = {tid: lasso.encode(rec.alpha, rec.hessian, self._L, self.mu, check_psd=False)
               for tid, rec in self._records.items()}
        for tid, s in new.items():
            self._records[tid] = _replace(self._records[tid], s=_readonly(s))
        self._update_count += 1
        return {tid: self._records[tid].s for tid in self._order}

    # ------------------------------------------------------------ persistence
    def save(self, path):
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
        arrays = {}
        tasks = []
        for i, tid in enumerate(self._order):
            rec = self._records[tid]
            arrays[f"t{i}_alpha"] = rec.alpha
            arrays[f"t{i}_hessian"] = rec.hessian
            arrays[f"t{i}_s"] = rec.s
            arrays[f"t{i}_s_basis"] = rec.s_basis
            scalars, array_keys = {}, []
            for j, (key, value) in enumerate(rec.metadata.items()):
                if isinstance(value, np.ndarray):
                    arrays[f"t{i}_meta{j}"] = value
                    array_keys.append([key, f"t{i}_meta{j}"])
                else:
                    kind = type(value).__name__
                    scalars[key] = [kind, value]
            tasks.append({"task_id": tid, "index": rec.index,
                          "n_observations": rec.n_observations,
                          "meta_scalars": scalars, "meta_arrays": array_keys})
        without = None
        derived = False
        if self._without is not None:
            w = self._without
            arrays["without_A"], arrays["without_b"], arrays["without_L"] = w.A, w.b, w.L
            without = {"task_id": w.task_id, "rng_state": w.rng_state}
            # A and b are the state without the last task plus its contribution;
            # when that recomputation is bit-exact, store A and b only once.
            A_re, b_re = _add_contribution(w.A, w.b, self._records[w.task_id])
            derived = np.array_equal(A_re, self._A) and np.array_equal(b_re, self._b)
        if self._L is not None:
            arrays["L"], arrays["L0"] = self._L, self._L0
            if not derived:
                arrays["A"], arrays["b"] = self._A, self._b
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "params": {"k": self.k, "mu": self.mu, "lam": self.lam, "seed": self.seed,
                       "init_with_first_k": self.init_with_first_k},
            "d": self._d,
            "update_count": self._update_count,
            "rng_state": self._rng.bit_generator.state,
            "tasks": tasks,
            "without": without,
            "A_b_derived": derived,
        }
        write_checked_npz(path, header, arrays)

    @classmethod
    def load(cls, path):
        """
        Read a learner written by :meth:`save`.

        Raises
        ------
        FileNotFoundError
            If ``path`` does not exist.
        ELIRLStateError
            (a ``ValueError``) if the file is truncated, corrupt, tampered
            with, of another format or of an unsupported version.

        """
        try:
            header, arrays = read_checked_npz(
                path, expected_format=FORMAT_NAME, supported_versions={FORMAT_VERSION})
        except ELIRLStateError:
            raise
        except StateFileError as exc:
            raise ELIRLStateError(str(exc)) from exc
        try:
            return cls._from_state(header, arrays)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ELIRLStateError(
                f"state file {str(path)!r} has a valid checksum but inconsistent "
                f"contents: {exc!r}") from exc

    @classmethod
    def _from_state(cls, header, arrays):
        p = header["params"]
        obj = cls(k=p["k"], mu=p["mu"], lam=p["lam"], seed=p["seed"],
                  init_with_first_k=p["init_with_first_k"])
        obj._rng.bit_generator.state = header["rng_state"]
        obj._update_count = int(header["update_count"])
        d = header["d"]
        w = header["without"]
        if w is not None:
            obj._without = _Without(w["task_id"], _readonly(arrays["without_A"]),
                                    _readonly(arrays["without_b"]),
                                    _readonly(arrays["without_L"]), w["rng_state"])
        if d is not None:
            obj._d = int(d)
            obj._L, obj._L0 = _readonly(arrays["L"]), _readonly(arrays["L0"])
            if not header["A_b_derived"]:
                obj._A, obj._b = _readonly(arrays["A"]), _readonly(arrays["b"])
        for i, t in enumerate(header["tasks"]):
            meta = {}
            for key, (kind, value) in t["meta_scalars"].items():
                meta[key] = {"str": str, "int": int, "float": float, "bool": bool}[kind](value)
            for key, name in t["meta_arrays"]:
                meta[key] = arrays[name]
            tid = t["task_id"]
            rec = TaskRecord(
                task_id=tid, index=int(t["index"]),
                alpha=_readonly(arrays[f"t{i}_alpha"]),
                hessian=_readonly(arrays[f"t{i}_hessian"]),
                s=_readonly(arrays[f"t{i}_s"]), s_basis=_readonly(arrays[f"t{i}_s_basis"]),
                n_observations=int(t["n_observations"]),
                metadata=_check_metadata(meta))
            obj._records[tid] = rec
            obj._order.append(tid)
        if d is not None:
            if header["A_b_derived"]:
                A, b = _add_contribution(obj._without.A, obj._without.b,
                                         obj._records[obj._without.task_id])
                obj._A, obj._b = _readonly(A), _readonly(b)
            dk = obj._d * obj.k
            if (obj._L.shape != (obj._d, obj.k) or obj._A.shape != (dk, dk)
                    or obj._b.shape != (dk,)):
                raise ValueError("array shapes disagree with d and k")
        return obj


def _add_contribution(A, b, rec):
    """
    Return ``A + (s s^T) kron H`` and ``b + vec(H alpha s^T)`` (spec 2 step 4).

    ``rec`` is a :class:`TaskRecord` (its ``s_basis``) or a tuple
    ``(s, hessian, alpha)``.  ``vec(H alpha s^T) = s kron (H alpha)``
    (column-major vec).
    """
    if isinstance(rec, TaskRecord):
        s, hessian, alpha = rec.s_basis, rec.hessian, rec.alpha
    else:
        s, hessian, alpha = rec
    return A + np.kron(np.outer(s, s), hessian), b + np.kron(s, hessian @ alpha)


def _replace(rec, **changes):
    from dataclasses import replace
    return replace(rec, **changes)
