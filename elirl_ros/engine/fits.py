"""
Fits made elsewhere: the :class:`FitRecord`, the task digest and the checks (ROS-free).

A *fit* is what a base learner returns for one task (spec 2 step 2): the
single-task optimum ``alpha`` (d,) on ALL the task's demonstrations so far and
the per-demonstration Hessian ``hessian`` (d, d) at it. A fitter
(:class:`elirl_ros.engine.fitter.TaskFitter`, the ``fitter`` executable) computes
fits where the demonstrations are and sends them as ``elirl_msgs/TaskFit``; the
learner engine (:meth:`elirl_ros.engine.loop.LearnerEngine.submit_fit`) checks
them with :func:`check_fit` and does only the ELIRL update for them (spec 2
steps 3-6).

The task digest (:func:`task_digest`) ties a fit to the exact task description
it was computed on: SHA-256 of the canonical bytes of the :class:`TaskSpec`
(:func:`canonical_task_bytes`). Canonical means: every field of ``TaskSpec`` in
declaration order, each as ``name`` (UTF-8, length-prefixed) followed by its
value: a string as its UTF-8 bytes, length-prefixed; an integer as little-endian
int64; a float as little-endian IEEE-754 float64; an array as its dtype
(``<i8`` / ``<f8``), its length (int64) and its little-endian bytes;
``feature_names`` only when not empty, as ``l``, its count (int64) and each name
length-prefixed (so an unnamed task's digest is what it was before the field
existed). Lengths are little-endian uint64. Two descriptions have the same digest iff they are
equal as :class:`TaskSpec` (the header is not part of a TaskSpec).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct
from typing import Any, Tuple

import numpy as np

from elirl_ros.core.base import positive_definite_after_shift
from elirl_ros.core.errors import ElirlError
from elirl_ros.engine.records import TaskSpec, _array

__all__ = ['FitRecord', 'FitRejected', 'canonical_task_bytes', 'task_digest', 'check_fit',
           'base_learner_name', 'SYMMETRY_RTOL', 'PSD_RTOL']

#: A fit's Hessian H must satisfy ``max|H - H^T| <= SYMMETRY_RTOL * max(1, max|H|)``.
SYMMETRY_RTOL = 1e-8
#: ... and ``min eig((H + H^T)/2) >= -PSD_RTOL * max(1, max|eig|)`` (rounding-level
#: negative eigenvalues are accepted; the lifelong learner projects H onto the PSD
#: cone, spec 2 step 2, exactly as for a local fit).
PSD_RTOL = 1e-8


def base_learner_name(kind: Any, config: Any, base_learner: Any = None) -> str:
    """
    Return the ``base_learner`` string of a fit of a task of ``kind``.

    ``kind.learner_name`` of the learner that fits it (``base_learner``, else the
    one ``kind.make_learner(config)`` makes), as ``TaskReward.base_learner`` says
    it: ``'MaxEntIRL(hessian=covariance)'`` for a discrete task with the default
    config.
    """
    learner = base_learner if base_learner is not None else kind.make_learner(config)
    name: str = kind.learner_name(learner)
    return name


def _lp(data: bytes) -> bytes:
    return struct.pack('<Q', len(data)) + data


def canonical_task_bytes(spec: TaskSpec) -> bytes:
    """Return the canonical bytes of a :class:`TaskSpec` (see the module docstring)."""
    if not isinstance(spec, TaskSpec):
        raise ValueError(f'spec must be a TaskSpec; got {type(spec).__name__}')
    out = [b'elirl_ros.TaskSpec/1']
    for f in dataclasses.fields(spec):
        value = getattr(spec, f.name)
        if f.name == 'feature_names':
            if value:     # left out when empty: an unnamed task's digest is as before
                out.append(_lp(b'feature_names') + b'l' + struct.pack('<q', len(value))
                           + b''.join(_lp(n.encode('utf-8')) for n in value))
            continue
        out.append(_lp(f.name.encode('utf-8')))
        if isinstance(value, np.ndarray):
            dt = '<i8' if np.issubdtype(value.dtype, np.integer) else '<f8'
            arr = np.ascontiguousarray(value, dtype=dt)
            out.append(_lp(dt.encode()) + _lp(arr.tobytes()))
        elif isinstance(value, str):
            out.append(b's' + _lp(value.encode('utf-8')))
        elif isinstance(value, float):
            out.append(b'f' + struct.pack('<d', value))
        else:
            out.append(b'i' + struct.pack('<q', int(value)))
    return b''.join(out)


def task_digest(spec: TaskSpec) -> str:
    """Return SHA-256 (64 lower-case hex digits) of :func:`canonical_task_bytes` ``(spec)``."""
    return hashlib.sha256(canonical_task_bytes(spec)).hexdigest()


@dataclasses.dataclass(frozen=True, eq=False)
class FitRecord:
    """
    One task's base-learner fit, mirroring ``elirl_msgs/TaskFit`` (header excluded).

    ``alpha`` has shape (d,); ``hessian`` is flat (d * d,) row-major, as in the
    message (:meth:`hessian_matrix` gives the (d, d) view). ``stamp_ns`` is kept
    for the record only.
    """

    task_id: str
    group_id: str = ''
    base_learner: str = ''
    alpha: np.ndarray = ()  # type: ignore[assignment]
    hessian: np.ndarray = ()  # type: ignore[assignment]
    n_demos: int = 0
    nll: float = float('nan')
    converged: bool = False
    fitter_id: str = ''
    task_digest: str = ''
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ('task_id', 'group_id', 'base_learner', 'fitter_id', 'task_digest'):
            set_(self, name, str(getattr(self, name)))
        set_(self, 'n_demos', int(self.n_demos))
        set_(self, 'stamp_ns', int(self.stamp_ns))
        set_(self, 'nll', float(self.nll))
        set_(self, 'converged', bool(self.converged))
        set_(self, 'alpha', _array(self.alpha, np.float64))
        set_(self, 'hessian', _array(self.hessian, np.float64))

    @property
    def d(self) -> int:
        """Feature dimension: ``len(alpha)``."""
        return int(self.alpha.shape[0])

    def hessian_matrix(self) -> np.ndarray:
        """Return the Hessian as shape (d, d) (ValueError if it has not d * d entries)."""
        d = self.d
        if self.hessian.size != d * d:
            raise ValueError(f'hessian must have d * d = {d} * {d} = {d * d} entries (d = '
                             f'len(alpha)); got {self.hessian.size}')
        return self.hessian.reshape(d, d)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FitRecord):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif isinstance(a, float) and math.isnan(a) and math.isnan(b):
                continue
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


class FitRejected(ElirlError):
    """:func:`check_fit` refused a fit: ``reason`` from ``REJECT_REASONS``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


def check_fit(fit: FitRecord, spec: TaskSpec, digest: str, expected_base_learner: str
              ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Check a fit against the task the learner holds; return ``(alpha, hessian)``.

    Parameters
    ----------
    fit : FitRecord
        The received fit.
    spec : TaskSpec
        The learner's description of ``fit.task_id``.
    digest : str
        :func:`task_digest` ``(spec)``.
    expected_base_learner : str
        What the learner would fit the task with (:func:`base_learner_name`).

    Returns
    -------
    alpha : ndarray of shape (d,)
    hessian : ndarray of shape (d, d)
        As sent (not projected: the lifelong learner projects it, spec 2 step 2).

    Raises
    ------
    FitRejected
        ``'digest_mismatch'`` (the fit was made on another description),
        ``'base_learner_mismatch'`` (another base learner or Hessian method), or
        ``'invalid_fit'`` (dimensions, non-finite values, a Hessian that is not
        symmetric PSD to :data:`SYMMETRY_RTOL` / :data:`PSD_RTOL`, n_demos < 1,
        another group); the message names the value and what was expected.

    """
    tid = fit.task_id

    def bad(text: str) -> FitRejected:
        return FitRejected('invalid_fit', f'fit for {tid!r}: {text}')

    if fit.task_digest != digest:
        raise FitRejected('digest_mismatch',
                          f'fit for {tid!r} was made on a task description with digest '
                          f'{fit.task_digest[:16] or "(empty)"}...; the learner holds the one '
                          f'with digest {digest[:16]}... (a different or changed description)')
    if fit.base_learner != expected_base_learner:
        raise FitRejected('base_learner_mismatch',
                          f'fit for {tid!r} has base_learner={fit.base_learner!r}; this learner '
                          f'fits with {expected_base_learner!r}')
    if fit.group_id != spec.group_id:
        raise bad(f'group_id={fit.group_id!r}; its task has group_id={spec.group_id!r}')
    d = spec.feature_dim
    if fit.d != d:
        raise bad(f'alpha must have length feature_dim = {d}; got {fit.d}')
    if fit.hessian.size != d * d:
        raise bad(f'hessian must have feature_dim**2 = {d * d} entries; got {fit.hessian.size}')
    if fit.n_demos < 1:
        raise bad(f'num_demonstrations must be >= 1; got {fit.n_demos}')
    if not np.all(np.isfinite(fit.alpha)):
        raise bad('alpha must be finite; got NaN or inf')
    if not np.all(np.isfinite(fit.hessian)):
        raise bad('hessian must be finite; got NaN or inf')
    H = fit.hessian.reshape(d, d)
    scale = max(1.0, float(np.max(np.abs(H))))
    asym = float(np.max(np.abs(H - H.T)))
    if asym > SYMMETRY_RTOL * scale:
        raise bad(f'hessian must be symmetric; max|H - H^T| = {asym:.3g} > '
                  f'{SYMMETRY_RTOL:g} * {scale:.3g}')
    sym = 0.5 * (H + H.T)
    # Certified cheaply first: sym + delta I positive definite means its smallest
    # eigenvalue is >= -delta, and delta = PSD_RTOL max(1, max|diag|) is at most
    # PSD_RTOL max(1, max|w|) (|H_ii| <= ||H||_2). Otherwise decide exactly.
    delta = PSD_RTOL * max(1.0, float(np.max(np.abs(np.diag(sym)))) if d else 1.0)
    if not positive_definite_after_shift(sym, delta):
        w = np.linalg.eigvalsh(sym)
        wscale = max(1.0, float(np.max(np.abs(w))))
        if float(w[0]) < -PSD_RTOL * wscale:
            raise bad(f'hessian must be positive semi-definite; its smallest eigenvalue is '
                      f'{float(w[0]):.3g} < -{PSD_RTOL:g} * {wscale:.3g}')
    return fit.alpha.copy(), H.copy()
