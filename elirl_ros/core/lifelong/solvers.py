"""
ELIRL's L step (spec 2 step 5): the linear solve ``vec(L) = (A/T + lam I)^{-1} (b/T)``.

Two solvers (``ELIRL(solver=...)``), on the same ``(A, b, T)``:

* :class:`ExactSolver` (``"exact"``): the Cholesky factorisation of
  ``M = A/T + lam I`` (dk x dk) and a solve, from scratch on every update
  (O((dk)^3): 18 ms at dk = 1090, 99 ms at dk = 2180 on the 2-core development
  machine, one BLAS thread);
* :class:`IterativeSolver` (``"iterative"``): preconditioned conjugate gradients
  (:func:`pcg`) on ``M x = b/T``, warm started from the previous ``L`` and
  preconditioned with the Cholesky factor of an EARLIER system ``M_0 = A_0/T_0 +
  lam I`` (a :class:`Factor`, kept between updates; in single precision when
  that system is well conditioned, :data:`SINGLE_RCOND`) and the leading
  directions of the tasks added since: ``P = R^T R + W W^T / T_0``
  (:func:`update_directions`, :func:`extend_factor`; applied by Woodbury's
  identity). One iteration is a symmetric matrix-vector product with ``A`` in
  double precision, two triangular solves with the factor, O((dk)^2) (0.33 ms
  at dk = 1090 with a single-precision factor, 0.45 ms with a double-precision
  one), and two thin products with ``Z`` (dk, m), ``m <=``
  :func:`max_update_rank`. One task changes ``A`` by ``(s s^T) kron H`` and
  ``T`` by one, so ``M_0^{-1} M`` has its eigenvalues in a cluster near 1 (of
  width about ``(T - T_0) / T``) plus at most ``rank(H)`` outliers per update
  since ``T_0``; ``W`` takes the large ones into the preconditioner (a
  low-rank ``H`` exactly), so CG is left mostly with the cluster (at d = 218,
  rank-10 Hessians: 3.5 instead of 11.1 iterations per update at k = 10,
  1,000 tasks; 4.4 instead of 20.3 at k = 5, 100 tasks, and no fallbacks;
  ``benchmarks/results/lstep_lowrank.md``; 2.0 at k = 10, 1,000 tasks, since
  they are scaled by ``T_0``, :class:`Factor`, ``benchmarks/results/lstep_t0.md``).
  The iterations grow as the factor ages (and once ``m`` is at its cap); it is
  refreshed (the next
  step is the exact solve, whose factor preconditions the steps after it) when
  the last step's iterations exceed the mean cost per step since the factor was
  made, counting the factorisation as :func:`refresh_cost` iterations (the
  rule that minimises the mean cost when the cost per step grows; a
  deterministic cost model, not a timing, so the schedule is reproducible).
  When the iteration has not met its tolerance after ``max_iter`` iterations
  the step falls back to the exact solve at once (counted in
  :attr:`SolverStats.fallbacks`).

Stopping rule: ``||z|| <= CG_RTOL ||x||`` with ``z = M_0^{-1} r`` the
preconditioned residual, i.e. the preconditioner's estimate of the error
``x* - x = M^{-1} r``. The two differ by the factor ``M^{-1} M_0``, whose
eigenvalues are those of the preconditioned system (near 1; at most
``T / T_0`` above it while tasks are only added), so :data:`CG_RTOL` (1e-10)
leaves an order of magnitude between the estimate and the promised agreement
with the exact solve (relative 1e-9, checked by ``test/test_core_solvers.py``
on streams of 1,000 tasks with revisits, whose worst error is 9.6e-11; the
iterations this tolerance saves over 1e-12 are 1.5 of 8.8 at d = 218, k = 5).
``A`` is read through its upper triangle only (ELIRL keeps the upper block
triangle, :func:`elirl_ros.core.elirl._kron_update`). Both solvers are deterministic: the same
``(A, b, T, L, factor, update)`` give bit-identical results, so live and offline
learning, any ``fit_workers`` and a saved and loaded ELIRL (which saves the
factor with its ``Z`` and ``U``) agree bit for bit.

scipy and numpy only.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np
import numpy.typing as npt
import scipy.linalg
from scipy.linalg import blas, lapack

from elirl_ros.core.base import FloatArray, f64

#: A Cholesky factor in the precision it is kept in (float32 or float64).
FactorArray = npt.NDArray[Any]

__all__ = ['SOLVERS', 'CG_RTOL', 'SINGLE_RCOND', 'DEFAULT_MAX_ITER', 'UPDATE_RANK',
           'UPDATE_RTOL', 'DirectionStore', 'Factor', 'Step', 'SolverStats', 'refresh_cost',
           'max_update_rank', 'update_directions', 'extend_factor',
           'BasisSolver', 'ExactSolver', 'IterativeSolver', 'make_solver', 'system_matrix',
           'cholesky_step', 'reciprocal_condition', 'frozen_factor', 'single_precision',
           'pcg']

#: The L-step solvers by name (``ELIRL(solver=...)``).
SOLVERS = ('exact', 'iterative')
#: PCG stops when the preconditioned residual is this small relative to ``x``.
CG_RTOL = 1e-10
#: A refreshed factor is kept in single precision when LAPACK's estimate of the
#: system's reciprocal condition number is at least this (cond <= 1e4): float32's
#: rounding (6e-8, relative) then moves the preconditioned spectrum by about
#: 6e-4 at most; a worse conditioned system keeps its factor in double precision.
SINGLE_RCOND = 1e-4
#: Default iteration cap of the iterative solver before it falls back to the exact one.
DEFAULT_MAX_ITER = 25
#: At most this many directions of one task's contribution enter the preconditioner.
UPDATE_RANK = 16
#: ... those that change the system by at least this much relative to ``lam``
#: (:func:`update_directions`); smaller changes stay in the cluster near 1.
UPDATE_RTOL = 0.1
#: Columns per panel when :func:`reciprocal_condition` sums ``|A|`` (small temporaries).
_PANEL = 128
#: Columns of a factor's first :class:`DirectionStore` (it doubles when full).
_FIRST_CAPACITY = 32


class DirectionStore:
    """
    Buffers that ``Z`` (dk, cap) and ``U`` (cap, cap) of successive factors are views of.

    :func:`extend_factor` appends a task's columns in place when the factor it
    extends holds every column written so far (``used == m``) and they fit, so
    an update costs its own columns, not a copy of ``Z`` (dk x m float64: up to
    9.5 MB at dk = 2180). Columns below ``used`` are never written again, so
    every view handed out keeps its values; extending a factor that is not the
    newest (a revisit continues from the "without" state's factor) copies its
    columns into a new store instead, and so does a full one (into one of
    twice the columns, at most :func:`max_update_rank`: the memory follows
    ``m``, and the copies cost O(1) per column on average).
    """

    __slots__ = ('Z', 'U', 'used')

    def __init__(self, n: int, cap: int) -> None:
        self.Z: FloatArray = np.empty((n, cap), order='F')
        self.U: FloatArray = np.zeros((cap, cap), order='F')
        self.used = 0

    @property
    def capacity(self) -> int:
        """Return ``cap``, the columns the buffers hold."""
        return int(self.Z.shape[1])


class Factor(NamedTuple):
    """
    The preconditioner: an earlier system's Cholesky factor and the tasks added since.

    ``P = R^T R + W W^T / T_0`` with ``R^T R = M_0 = A_0/T_0 + lam I`` (an
    earlier system, ``T_0`` tasks) and ``W`` (dk, m) the leading directions of
    the contributions ``(s s^T) kron H`` added to ``A`` since
    (:func:`update_directions`): ``P`` is the system of ``T_0`` tasks with the
    tasks since taken in, so ``P^{-1} M`` has one cluster (near ``T_0 / T``
    along what ``A`` holds, near 1 along what ``lam`` dominates). Scaling the
    directions by the current ``T`` instead moves them to 1 (the old
    contributions stay at ``T_0 / T``) but changes the capacitance matrix with
    every step; scaling each by its own step's ``T`` spreads them over ``[T_0 /
    T, 1]`` (d = 218, rank-10 Hessians, 100 tasks: 6.1 iterations per update
    against 4.4). ``W / sqrt(T_0)`` itself is kept as ``Z = R^{-T} W /
    sqrt(T_0)`` and the upper Cholesky factor ``U`` of the capacitance matrix
    ``I + Z^T Z``, so that (Woodbury) ``P^{-1} = R^{-1} (I - Z (I + Z^T Z)^{-1}
    Z^T) R^{-T}`` costs two triangular solves with ``R``, two thin products
    with ``Z`` and two small ones with ``U``; ``U`` grows by bordering
    (:func:`extend_factor`), so no step refactors it.

    ``c`` : ndarray of shape (dk, dk), Fortran order, read-only, float32 (float64
    for a badly conditioned system, :data:`SINGLE_RCOND`, and in files from
    before the single-precision factor); its upper triangle is ``R`` (the lower
    one is not read). ``solves`` and
    ``iterations``: the PCG steps preconditioned with it so far and their
    iterations; ``refresh``: the next step factorises afresh; ``T0``: the
    number of tasks of the system ``R`` factors (>= 1). ``Z`` : ndarray of
    shape (dk, m) and ``U`` of shape (m, m) (upper triangular, ``U^T U = I +
    Z^T Z``), float64, read-only (None: ``m = 0``, as in files from before the
    low-rank terms). ``store``: the buffers ``Z`` and ``U`` are views of when
    :func:`extend_factor` made them (:class:`DirectionStore`; None otherwise).
    It never changes a value.
    """

    c: FactorArray
    solves: int = 0
    iterations: int = 0
    refresh: bool = False
    T0: int = 1
    Z: Optional[FloatArray] = None
    U: Optional[FloatArray] = None
    store: Optional[DirectionStore] = None

    @property
    def rank(self) -> int:
        """Return ``m``, the columns of ``W`` (tasks' directions added since ``R``)."""
        return 0 if self.Z is None else int(self.Z.shape[1])

    def state(self) -> List[Any]:
        """Return ``[solves, iterations, refresh, T0]`` (what a file keeps besides arrays)."""
        return [self.solves, self.iterations, self.refresh, self.T0]


def refresh_cost(n: int) -> int:
    """
    Return what a factorisation of an (n, n) system costs, in PCG iterations (model).

    Measured on the development machine (one BLAS thread): ``potrf`` takes as
    long as 6 iterations at n = 250, 36 at 1090, 47 at 2180 (an iteration is one
    ``symv`` and two ``trsv``), about n / 30; the system matrix's assembly
    adds a few.
    """
    return 4 + n // 30


def max_update_rank(n: int) -> int:
    """
    Return the most columns ``W`` (:class:`Factor`) may have for an (n, n) system.

    ``n // 4``: the two thin products of a preconditioner application then read
    at most as many bytes as the ``symv`` with ``A`` (``2 n m`` float64 against
    ``n^2 / 2``), half of that on average between refreshes. Chosen on the
    iterations plus :func:`refresh_cost` per update at d = 218, 1,000 tasks
    (rank-10 and full-rank Hessians, k = 5 and 10): ``n // 4`` 3.9-4.5,
    ``n // 8`` 5.1-6.4 (it refreshes about twice as often).
    """
    return n // 4


def update_directions(s: FloatArray, hessian: FloatArray, T: int, lam: float
                      ) -> Optional[FloatArray]:
    """
    Return ``W`` (dk, r): the leading directions of one task's ``(s s^T) kron H``.

    ``W = s kron B`` with ``B B^T`` (d, r) the partial pivoted Cholesky factor of
    ``H`` (d, d) (greedy: each column takes the largest remaining diagonal
    entry), stopped after :data:`UPDATE_RANK` columns or when what is left
    changes the system ``M = A/T + lam I`` of ``T`` tasks by less than
    :data:`UPDATE_RTOL` ``lam`` along every coordinate (largest remaining
    diagonal times ``||s||^2 / T``): the task's contribution less ``W W^T`` is then small
    against ``M``'s smallest possible eigenvalue, and stays in the cluster near
    1. A low-rank ``H`` is taken in exactly (up to rounding) in ``rank(H)``
    columns. None when nothing is that large (``s = 0``, a negligible ``H``).
    O(d r^2), deterministic (ties go to the first index).
    """
    d = hessian.shape[0]
    ss = float(s @ s)
    if ss == 0.0 or T < 1 or d == 0:
        return None
    floor = UPDATE_RTOL * lam * T / ss          # a remaining diagonal entry below it stops
    diag = np.array(np.diagonal(hessian), dtype=np.float64)
    B = np.zeros((d, min(UPDATE_RANK, d)), order="F")
    r = 0
    while r < B.shape[1]:
        i = int(np.argmax(diag))
        pivot = float(diag[i])
        if not pivot > floor:
            break
        col = hessian[:, i] - B[:, :r] @ B[i, :r]
        col /= np.sqrt(pivot)
        B[:, r] = col
        diag -= col * col
        diag[i] = 0.0
        r += 1
    if r == 0:
        return None
    return f64(np.kron(s[:, None], B[:, :r]))


def extend_factor(factor: Factor, W: Optional[FloatArray]) -> Factor:
    """
    Return ``factor`` with the directions ``W`` (dk, r) appended (:class:`Factor`).

    ``Z_W = R^{-T} W / sqrt(T_0)`` by one triangular solve with ``r`` right-hand sides, and
    ``U`` bordered: ``U_12 = U^{-T} Z^T Z_W``, ``U_22`` the Cholesky factor of
    the Schur complement ``I + Z_W^T Z_W - U_12^T U_12`` (O(m^2 r + dk m r)),
    both written in place into the factor's :class:`DirectionStore` (a new one
    when it has none or is not its newest). ``factor`` itself when ``W`` is None
    or would take ``m`` past :func:`max_update_rank` (the preconditioner then
    ages as before, and the refresh rule renews it), or when rounding leaves
    the Schur complement (whose eigenvalues are at least 1) not positive
    definite.
    """
    if W is None:
        return factor
    c = factor.c
    n, r = W.shape
    m = factor.rank
    if m + r > max_update_rank(n):
        return factor
    W = W / np.sqrt(max(int(factor.T0), 1))
    if c.dtype == np.float32:
        scale = _power_of_two_above(float(np.max(np.abs(W))) if W.size else 0.0)
        Zw = f64(blas.strsm(1.0, c, np.asfortranarray(W / scale, dtype=np.float32),
                            lower=0, trans_a=1)) * scale
    else:
        Zw = f64(blas.dtrsm(1.0, c, np.asfortranarray(W), lower=0, trans_a=1))
    schur = Zw.T @ Zw
    U12 = None
    if m and factor.Z is not None and factor.U is not None:
        U12 = f64(blas.dtrsm(1.0, factor.U, factor.Z.T @ Zw, lower=0, trans_a=1))
        schur -= U12.T @ U12
    schur = 0.5 * (schur + schur.T)
    schur[np.diag_indices_from(schur)] += 1.0
    U22, info = lapack.dpotrf(schur, lower=0, clean=1)
    if info != 0:
        return factor
    store = factor.store
    end = m + r
    if store is None or store.used != m or store.capacity < end or store.Z.shape[0] != n:
        store = DirectionStore(n, min(max_update_rank(n), max(2 * end, _FIRST_CAPACITY)))
        if factor.Z is not None and factor.U is not None and m:
            store.Z[:, :m], store.U[:m, :m] = factor.Z, factor.U
    store.Z[:, m:end] = Zw
    if U12 is not None:
        store.U[:m, m:end] = U12
    store.U[m:end, m:end] = U22
    store.used = end
    return factor._replace(Z=_frozen(store.Z[:, :end]), U=_frozen(store.U[:end, :end]),
                           store=store)


def _power_of_two_above(top: float) -> float:
    """
    Return the power of two just above ``top`` >= 0 (1.0 for 0 or a non-finite ``top``).

    Dividing by it is exact and brings ``top`` into [0.5, 1): what is rounded to
    float32 for the single-precision factor then neither over- nor underflows.
    """
    if top > 0.0 and np.isfinite(top):
        return float(np.ldexp(1.0, int(np.frexp(top)[1])))
    return 1.0


def _frozen(a: FloatArray) -> FloatArray:
    """Return ``a`` read-only."""
    a.flags.writeable = False
    return a


class Step(NamedTuple):
    """One L step: ``vec(L)`` (dk,), the preconditioner after it, what it did."""

    vec_L: FloatArray
    factor: Optional[Factor]
    iterations: int
    factorised: bool
    fell_back: bool


@dataclasses.dataclass
class SolverStats:
    """
    Counters of a learner's L steps (diagnostics; they never change a result).

    Attributes
    ----------
    solves : int
        L steps solved.
    factorisations : int
        Cholesky factorisations (every exact step; the iterative solver's first
        step and fallbacks).
    fallbacks : int
        Iterative steps that did not converge within ``max_iter`` and were solved
        exactly instead.
    iterations : int
        PCG iterations, all steps together.

    """

    solves: int = 0
    factorisations: int = 0
    fallbacks: int = 0
    iterations: int = 0

    def add(self, step: Step) -> None:
        """Count one step."""
        self.solves += 1
        self.factorisations += int(step.factorised)
        self.fallbacks += int(step.fell_back)
        self.iterations += step.iterations

    def as_dict(self) -> Dict[str, int]:
        """Return the counters by name."""
        return dataclasses.asdict(self)


def system_matrix(A: FloatArray, T: int, lam: float,
                  out: Optional[FloatArray] = None) -> FloatArray:
    """
    Return ``M = A/T + lam I`` (dk, dk) in Fortran order (what LAPACK factors in place).

    The same values as ``A / T`` (one division per entry) without f2py's slow
    transposing copy (``A`` itself is kept in Fortran order, so the division is
    one plain pass). ``out``: a Fortran-ordered float64 (dk, dk) buffer written
    over (None: a new array). A fresh array of this size costs more than the
    division here: its first touch faults in every page (20-25 ms for 9.5 MB on
    the development machine, where numpy asks for huge pages and the kernel
    compacts memory to find them, against 0.5 ms for the division).
    """
    shape = (A.shape[0], A.shape[1])
    usable = out is not None and out.shape == shape and out.dtype == np.float64 \
        and out.flags.f_contiguous and out.flags.writeable
    M = out if usable and out is not None else np.empty(shape, order="F")
    np.divide(A, T, out=M)
    M[np.diag_indices_from(M)] += lam
    return M


def cholesky_step(A: FloatArray, b: FloatArray, T: int, lam: float,
                  out: Optional[FloatArray] = None) -> Tuple[FloatArray, FloatArray]:
    """
    Return ``x = (A/T + lam I)^{-1} (b/T)`` (dk,) and the upper Cholesky factor (dk, dk).

    Spec 2 step 5 (the exact solve), with LAPACK's ``potrf`` / ``potrs``. ``out``:
    a buffer for the system matrix, which is factored in place (:func:`system_matrix`);
    the factor returned is then that buffer.
    """
    c, lower = scipy.linalg.cho_factor(system_matrix(A, T, lam, out), lower=False,
                                       overwrite_a=True, check_finite=False)
    x = f64(scipy.linalg.cho_solve((c, lower), b / T, check_finite=False))
    return x, f64(c)


def reciprocal_condition(A: FloatArray, T: int, lam: float, c: FactorArray) -> float:
    """
    Return LAPACK's estimate (``pocon``) of ``1 / cond_1(M)``, ``M = A/T + lam I = R^T R``.

    ``c``: the upper factor ``R`` of ``M`` (what :func:`cholesky_step` returns);
    ``||M||_1 = max_j sum_i |A_ij| / T + lam`` exactly (``A``'s diagonal is
    non-negative). Only ``A``'s upper triangle is read (column ``j`` of the
    symmetric matrix is column ``j`` of the triangle and row ``j`` of it), so
    ``A`` may be in ELIRL's block-upper storage. O((dk)^2): a pass over ``A``
    and a few triangular solves.
    """
    n = A.shape[0]
    col = np.zeros(n)          # column sums of |A| (the symmetric matrix), panel by panel
    for start in range(0, n, _PANEL):
        end = min(start + _PANEL, n)
        P = np.abs(A[:end, start:end])            # rows :end of these columns
        D = np.triu(P[start:])                    # the diagonal block's upper triangle
        col[start:end] += P[:start].sum(axis=0) + D.sum(axis=0) + D.sum(axis=1) - np.diag(D)
        col[:start] += P[:start].sum(axis=1)      # the same entries below the diagonal
    anorm = float(np.max(col)) / T + lam if n else lam
    rcond, info = lapack.dpocon(c, anorm, uplo='U')
    return float(rcond) if info == 0 else 0.0


def frozen_factor(c: npt.ArrayLike, dtype: Optional[Any] = None) -> FactorArray:
    """
    Return the factor ``c`` (dk, dk) as a read-only, Fortran-ordered array.

    ``dtype``: float32 or float64; None keeps ``c``'s own precision (float32
    stays float32, anything else becomes float64), which is how a loaded
    factor comes back: float32 since the single-precision preconditioner, and
    a file from before it keeps its float64 factor (so it continues
    bit-identically).
    """
    if dtype is None:
        dtype = np.float32 if np.asarray(c).dtype == np.float32 else np.float64
    out = np.asfortranarray(c, dtype=dtype)
    out.flags.writeable = False
    return out


def single_precision(c: FloatArray) -> FactorArray:
    """
    Return the factor ``c`` (dk, dk) in single precision (:func:`frozen_factor`).

    The preconditioner only steers the iteration (the residual and ``x`` stay in
    double precision), so rounding ``R`` to float32 changes how fast PCG
    converges, not what it converges to; it halves the bytes that the two
    triangular solves of an iteration read. ``R^T R`` stays positive definite
    (a triangular ``R`` with a positive diagonal, rounded, keeps one).
    """
    return frozen_factor(c, np.float32)


def _symmetric(A: FloatArray) -> FloatArray:
    """Return ``A`` (symmetric) as a Fortran-ordered array without a copy when possible."""
    if A.flags.f_contiguous:
        return A
    if A.flags.c_contiguous:
        return f64(A.T)   # the same matrix, in Fortran order
    return f64(np.asfortranarray(A))


def pcg(A: FloatArray, b: FloatArray, T: int, lam: float, x0: FloatArray, factor: Factor,
        rtol: float = CG_RTOL, max_iter: int = DEFAULT_MAX_ITER
        ) -> Tuple[FloatArray, int, bool]:
    """
    Solve ``(A/T + lam I) x = b/T`` by preconditioned conjugate gradients.

    Parameters
    ----------
    A : ndarray of shape (dk, dk)
        Symmetric PSD (exactly symmetric: only its upper triangle is read).
    b : ndarray of shape (dk,)
        The accumulated ``sum_t vec(H_t alpha_t s_t^T)``.
    T : int >= 1
        The number of tasks.
    lam : float > 0
        The ridge weight.
    x0 : ndarray of shape (dk,)
        Starting point (the previous ``vec(L)``).
    factor : Factor
        Preconditioner ``P = R^T R + W W^T / T_0`` (an earlier system's Cholesky
        factor and the directions added since, :class:`Factor`).
    rtol : float
        Stop when ``||P^{-1} r|| <= rtol ||x||``.
    max_iter : int >= 1
        Iteration cap.

    Returns
    -------
    x : ndarray of shape (dk,)
    iterations : int
    converged : bool

    """
    a_f = _symmetric(A)
    c = factor.c
    inv_t = 1.0 / T
    single = c.dtype == np.float32
    v32 = np.empty(b.shape[0], dtype=np.float32) if single else None
    Z = factor.Z
    capacitance = None          # the upper Cholesky factor of I + Z^T Z, (m, m)
    if Z is not None and factor.U is not None and Z.shape[1]:
        capacitance = np.asfortranarray(factor.U)         # contiguous: no copy per call

    def matvec(v: FloatArray) -> FloatArray:
        # y = (1/T) A v + lam v, reading A's upper triangle once
        return f64(blas.dsymv(inv_t, a_f, v, beta=lam, y=v, lower=0))

    def woodbury(y: FloatArray) -> FloatArray:
        # (I + Z Z^T)^{-1} y = y - Z (I + Z^T Z)^{-1} Z^T y
        if capacitance is None or Z is None:
            return y
        u, _ = lapack.dpotrs(capacitance, Z.T @ y, lower=0)
        return f64(y - Z @ u)

    def precondition(v: FloatArray) -> FloatArray:
        # R^T w = v, the low-rank correction, then R z = w
        if v32 is None:
            w64 = woodbury(f64(blas.dtrsv(c, v, trans=1, lower=0)))
            return f64(blas.dtrsv(c, w64, trans=0, lower=0))
        # the same in float32, v scaled by a power of two (exact) first so that no
        # residual over- or underflows float32; z comes back in double precision
        scale = _power_of_two_above(abs(float(v[blas.idamax(v)])) if v.size else 0.0)
        np.divide(v, scale, out=v32, casting='unsafe')
        w = blas.strsv(c, v32, trans=1, lower=0)
        if capacitance is not None:   # linear: the scaling commutes with it
            w = np.asarray(woodbury(w.astype(np.float64)), dtype=np.float32)
        w = blas.strsv(c, w, trans=0, lower=0, overwrite_x=1)
        return f64(np.multiply(w, scale, dtype=np.float64))

    x = np.array(x0, dtype=np.float64, copy=True)
    r = b * inv_t - matvec(x)
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    bound = rtol * float(np.sqrt(x @ x))
    for it in range(max_iter + 1):
        if float(np.sqrt(z @ z)) <= bound:
            return x, it, True
        if it == max_iter or not rz > 0.0:
            break
        q = matvec(p)
        pq = float(p @ q)
        if not pq > 0.0:
            break
        step = rz / pq
        x += step * p
        bound = rtol * float(np.sqrt(x @ x))
        r -= step * q
        z = precondition(r)
        rz_new = float(r @ z)
        # Polak-Ribiere: beta = z^T (r - r_old) / (z_old^T r_old) = -step z^T q / rz,
        # the same as rz_new / rz for an exactly linear preconditioner, and robust to
        # the rounding of a single-precision one ("flexible" CG, Notay 2000)
        beta = -step * float(z @ q) / rz
        p *= beta
        p += z
        rz = rz_new
    return x, min(it, max_iter), False


class BasisSolver:
    """
    The exact L step (:class:`ExactSolver`); the base of the iterative one.

    :meth:`solve` is a pure function of its arguments: the preconditioner is
    passed in and returned (the learner keeps it with its other state).
    """

    name = 'exact'
    #: A (dk, dk) float64 buffer that no result holds: the next exact step's system
    #: matrix is assembled and factored in it (:func:`system_matrix`). Never saved
    #: or copied with the solver, never changes a result.
    _scratch: Optional[FloatArray] = None

    def __repr__(self) -> str:
        return f'{type(self).__name__}()'

    def __getstate__(self) -> Dict[str, Any]:
        """Return the solver's attributes less its scratch buffer (copies start without)."""
        state = dict(self.__dict__)
        state.pop('_scratch', None)
        return state

    def _exact_step(self, A: FloatArray, b: FloatArray, T: int, lam: float
                    ) -> Tuple[FloatArray, FloatArray]:
        """
        Return :func:`cholesky_step` of ``(A, b, T, lam)``, assembled in the scratch buffer.

        The factor returned is the buffer: the caller gives it back with
        :meth:`_release` once nothing refers to it.
        """
        buf, self._scratch = self._scratch, None
        return cholesky_step(A, b, T, lam, out=buf)

    def _release(self, c64: FloatArray) -> None:
        """Keep ``c64`` (a factor :meth:`_exact_step` returned, no longer referred to)."""
        if c64.flags.owndata and c64.flags.f_contiguous and c64.dtype == np.float64:
            c64.flags.writeable = True
            self._scratch = c64

    def params(self) -> Dict[str, Any]:
        """Return the solver's own hyper-parameters (saved with the learner)."""
        return {}

    #: Whether :meth:`solve` uses the ``update`` directions (the caller may skip them).
    uses_updates = False

    def solve(self, A: FloatArray, b: FloatArray, T: int, lam: float, x0: FloatArray,
              factor: Optional[Factor], update: Optional[FloatArray] = None) -> Step:
        """
        Return the L step for ``(A (dk, dk), b (dk,), T)``, started at ``x0`` (dk,).

        ``factor``: the preconditioner from the previous step (None: none);
        ``update``: the leading directions ``W`` (dk, r) of what the step's task
        added to ``A`` (:func:`update_directions`; None: none, or a removal).
        """
        x, c64 = self._exact_step(A, b, T, lam)
        self._release(c64)
        return Step(x, None, 0, True, False)


ExactSolver = BasisSolver


class IterativeSolver(BasisSolver):
    """
    PCG warm started from the previous ``L``, exact solve as the fallback (module doc).

    Parameters
    ----------
    max_iter : int >= 1, default :data:`DEFAULT_MAX_ITER`
        Iterations before the step falls back to the exact solve (whose factor
        then preconditions the following steps).

    """

    name = 'iterative'

    def __init__(self, max_iter: int = DEFAULT_MAX_ITER) -> None:
        if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) \
                or max_iter < 1:
            raise ValueError(f'solver_max_iter must be an integer >= 1; got '
                             f'solver_max_iter={max_iter!r}')
        self.max_iter: int = int(max_iter)

    def __repr__(self) -> str:
        return f'IterativeSolver(max_iter={self.max_iter})'

    def params(self) -> Dict[str, Any]:
        """Return ``max_iter``."""
        return {'solver_max_iter': self.max_iter}

    uses_updates = True

    def solve(self, A: FloatArray, b: FloatArray, T: int, lam: float, x0: FloatArray,
              factor: Optional[Factor], update: Optional[FloatArray] = None) -> Step:
        """
        Return PCG's step, or the exact one with a new factor (module docstring).

        The exact one: without a factor (the first step), when the last step
        asked for a refresh, or when PCG does not converge (a fallback). A PCG
        step first takes ``update`` into the preconditioner (:func:`extend_factor`).
        """
        iterations = 0
        usable = factor is not None and factor.c.shape == A.shape
        if factor is not None and usable and not factor.refresh:
            factor = extend_factor(factor, update)
            x, iterations, converged = pcg(A, b, T, lam, x0, factor, max_iter=self.max_iter)
            if converged:
                solves, total = factor.solves + 1, factor.iterations + iterations
                refresh = iterations * solves > refresh_cost(A.shape[0]) + total
                return Step(x, factor._replace(solves=solves, iterations=total,
                                               refresh=refresh), iterations, False, False)
        x, c64 = self._exact_step(A, b, T, lam)
        if reciprocal_condition(A, T, lam, c64) >= SINGLE_RCOND:
            c = single_precision(c64)
            self._release(c64)
        else:
            c = frozen_factor(c64)         # c64 itself, from now on the factor's
        fell_back = factor is not None and usable and not factor.refresh
        return Step(x, Factor(c, T0=int(T)), iterations, True, fell_back)


def make_solver(name: str, *, max_iter: int = DEFAULT_MAX_ITER) -> BasisSolver:
    """
    Return the L-step solver ``name`` (``"exact"`` or ``"iterative"``).

    ``max_iter`` is :class:`IterativeSolver`'s (validated for both).
    """
    if name not in SOLVERS:
        raise ValueError(f'solver must be one of {SOLVERS}; got solver={name!r}')
    iterative = IterativeSolver(max_iter)
    return iterative if name == 'iterative' else ExactSolver()
