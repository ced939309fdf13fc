"""
Tabular MDPs, demonstrations and trajectory sampling (numpy/scipy only).

A task's MDP in the sense of spec section 3: ``|S|`` states, ``|A|`` actions,
sparse transitions ``P(s'|s,a)``, state features ``F`` of shape ``(S, d)``
(callers append the bias column themselves) and either a discount ``gamma``
(spec 3.1) or a finite horizon ``H`` (spec 3.2).  The reward is state-only,
``r(s) = F[s] @ theta``, shared across actions.

Transitions are stored as a CSR matrix of shape ``(S*A, S)`` whose row
``s*A + a`` holds ``P(.|s, a)``; with it ``P @ V`` gives the expected next
value of every (state, action) pair in one sparse product.

Demonstrations are a sequence of ``(states, actions)`` pairs of equal-length
integer arrays; ``actions[t]`` was taken in ``states[t]`` at time ``t``.
:func:`validate_demos` turns them into the canonical list of int64 tuples that
the learners use.
"""

from __future__ import annotations

import numbers
from typing import Any, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from elirl_ros.core.base import FloatArray, IntArray, f64

#: Randomness argument: a generator or an int seed (``np.random.default_rng``).
RngLike = Union[np.random.Generator, int, None]
#: The cached sparsity pattern of ``P_pi``, see :meth:`TabularMDP.policy_pattern`.
PolicyPattern = Tuple[npt.NDArray[np.int32], npt.NDArray[np.int32], IntArray, IntArray,
                      IntArray]

__all__ = [
    "TabularMDP",
    "Demo",
    "validate_demos",
    "policy_transition",
    "sample_trajectories",
    "sample_demos",
]

#: A validated demonstration: ``(states, actions)``, int64 arrays of shape (T,).
Demo = Tuple[IntArray, IntArray]

_ROW_SUM_TOL = 1e-8


def _readonly(array: npt.NDArray[Any]) -> npt.NDArray[Any]:
    array.setflags(write=False)
    return array


class TabularMDP:
    """
    A finite MDP with sparse transitions and linear state features.

    Parameters
    ----------
    P : ndarray of shape (S, A, S), or sparse matrix / ndarray of shape (S*A, S)
        Transition probabilities. Dense 3-D input is indexed ``P[s, a, s']``;
        2-D input (scipy sparse or dense) holds ``P(.|s, a)`` in row
        ``s*A + a``. Every row must be non-negative, finite and sum to 1
        within 1e-8. Stored as CSR of shape (S*A, S) without explicit zeros.
    features : ndarray of shape (S, d)
        State features ``F[s] = phi(s)``, used as given (append a bias column
        yourself). Must be finite, d >= 1.
    discount : float, optional
        Discount ``gamma`` with ``0 < gamma < 1`` (spec 3.1).
    horizon : int, optional
        Finite horizon ``H >= 1`` (spec 3.2). Exactly one of ``discount`` and
        ``horizon`` must be given.

    Raises
    ------
    ValueError
        On any shape mismatch, negative / non-finite probability, a row not
        summing to 1, non-finite features, or an invalid discount / horizon;
        the message repeats the bad value and what was expected.

    """

    def __init__(self, P: Any, features: npt.ArrayLike, discount: Optional[float] = None,
                 horizon: Optional[int] = None) -> None:
        checked = self._check_features(features)
        n_states = int(checked.shape[0])
        self._P: Any = self._check_transitions(P, n_states)
        self._n_states = n_states
        self._n_actions = int(self._P.shape[0]) // n_states
        self._features: FloatArray = _readonly(checked)
        self._discount, self._horizon = self._check_time(discount, horizon)
        self._PT: Any = None  # lazily built CSR of P.T, shape (S, S*A)
        # lazily built sparsity pattern of P_pi (+ diagonal)
        self._pattern: Optional[PolicyPattern] = None

    # ------------------------------------------------------------------ #
    # construction helpers
    @classmethod
    def from_triples(cls, n_states: int, n_actions: int, rows: npt.ArrayLike,
                     cols: npt.ArrayLike, probs: npt.ArrayLike,
                     features: npt.ArrayLike, discount: Optional[float] = None,
                     horizon: Optional[int] = None) -> "TabularMDP":
        """
        Build an MDP from sparse ``(row, col, prob)`` triples.

        Parameters
        ----------
        n_states, n_actions : int
            ``S`` and ``A``.
        rows : array-like of int, shape (nnz,)
            Row index ``s*A + a`` in ``[0, S*A)``.
        cols : array-like of int, shape (nnz,)
            Next state ``s'`` in ``[0, S)``.
        probs : array-like of float, shape (nnz,)
            ``P(s'|s, a)``; duplicate ``(row, col)`` entries are summed.
        features, discount, horizon
            As in :class:`TabularMDP`.

        """
        n_states = _check_positive_int(n_states, "n_states")
        n_actions = _check_positive_int(n_actions, "n_actions")
        rows = _as_index_array(rows, "rows")
        cols = _as_index_array(cols, "cols")
        probs = np.asarray(probs, dtype=np.float64)
        if probs.ndim != 1:
            raise ValueError(f"probs must be 1-D; got shape {probs.shape}")
        if not (rows.shape == cols.shape == probs.shape):
            raise ValueError(
                "rows, cols and probs must have the same length; got "
                f"{rows.shape[0]}, {cols.shape[0]} and {probs.shape[0]}")
        n_rows = n_states * n_actions
        if rows.size and (rows.min() < 0 or rows.max() >= n_rows):
            bad = rows[(rows < 0) | (rows >= n_rows)][0]
            raise ValueError(
                f"rows must lie in [0, n_states*n_actions) = [0, {n_rows}); "
                f"got row {bad}")
        if cols.size and (cols.min() < 0 or cols.max() >= n_states):
            bad = cols[(cols < 0) | (cols >= n_states)][0]
            raise ValueError(
                f"cols must lie in [0, n_states) = [0, {n_states}); got col {bad}")
        P = sp.coo_matrix((probs, (rows, cols)), shape=(n_rows, n_states)).tocsr()
        P.sum_duplicates()
        return cls(P, features, discount=discount, horizon=horizon)

    # ------------------------------------------------------------------ #
    # validation
    @staticmethod
    def _check_features(features: npt.ArrayLike) -> FloatArray:
        try:
            features = np.array(features, dtype=np.float64, copy=True)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"features must be a numeric array; {exc}") from None
        if features.ndim != 2:
            raise ValueError(
                f"features must have shape (S, d); got shape {features.shape}")
        if features.shape[0] < 1 or features.shape[1] < 1:
            raise ValueError(
                f"features must have at least one state and one feature; "
                f"got shape {features.shape}")
        if not np.all(np.isfinite(features)):
            bad = np.argwhere(~np.isfinite(features))[0]
            raise ValueError(
                f"features must be finite; got {features[tuple(bad)]} at "
                f"features[{bad[0]}, {bad[1]}]")
        return features

    @staticmethod
    def _check_transitions(P: Any, n_states: int) -> Any:
        if sp.issparse(P):
            if P.ndim != 2:
                raise ValueError(f"sparse P must be 2-D (S*A, S); got {P.shape}")
            P = sp.csr_matrix(P, dtype=np.float64, copy=True)
        else:
            try:
                P = np.asarray(P, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"P must be a numeric array; {exc}") from None
            if P.ndim == 3:
                if P.shape[0] != P.shape[2]:
                    raise ValueError(
                        "dense P must have shape (S, A, S); got shape "
                        f"{P.shape}")
                P = P.reshape(P.shape[0] * P.shape[1], P.shape[2])
            elif P.ndim != 2:
                raise ValueError(
                    "P must have shape (S, A, S) or (S*A, S); got shape "
                    f"{P.shape}")
            P = sp.csr_matrix(P)
        n_rows, n_cols = P.shape
        if n_cols != n_states:
            raise ValueError(
                f"P has {n_cols} next states but features has {n_states} rows "
                "(states); they must agree")
        if n_rows == 0 or n_rows % n_cols != 0:
            raise ValueError(
                f"P must have S*A rows for S={n_cols} states; got {n_rows} rows")
        data = P.data
        if not np.all(np.isfinite(data)):
            raise ValueError(
                f"P must be finite; got {data[~np.isfinite(data)][0]}")
        if np.any(data < 0):
            raise ValueError(
                f"P must be non-negative; got probability {data[data < 0].min()}")
        P.eliminate_zeros()
        P.sort_indices()
        sums = np.asarray(P.sum(axis=1)).ravel()
        bad = np.flatnonzero(np.abs(sums - 1.0) > _ROW_SUM_TOL)
        if bad.size:
            row = int(bad[0])
            n_actions = n_rows // n_cols
            raise ValueError(
                f"each row of P must sum to 1 (within {_ROW_SUM_TOL:g}); row "
                f"{row} (state {row // n_actions}, action {row % n_actions}) "
                f"sums to {float(sums[row])!r}")
        return P

    @staticmethod
    def _check_time(discount: object, horizon: object
                    ) -> Tuple[Optional[float], Optional[int]]:
        if (discount is None) == (horizon is None):
            raise ValueError(
                "exactly one of discount and horizon must be given; got "
                f"discount={discount!r}, horizon={horizon!r}")
        if discount is not None:
            if isinstance(discount, bool) or not isinstance(discount, numbers.Real):
                raise ValueError(f"discount must be a float; got {discount!r}")
            discount = float(discount)
            if not (0.0 < discount < 1.0):
                raise ValueError(
                    f"discount must satisfy 0 < discount < 1; got {discount!r}")
            return discount, None
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral):
            raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be an integer >= 1; got {horizon!r}")
        return None, int(horizon)

    # ------------------------------------------------------------------ #
    # properties
    @property
    def n_states(self) -> int:
        """Number of states ``S``."""
        return self._n_states

    @property
    def n_actions(self) -> int:
        """Number of actions ``A``."""
        return self._n_actions

    @property
    def n_features(self) -> int:
        """Feature dimension ``d`` (bias included if the caller added one)."""
        return int(self._features.shape[1])

    @property
    def P(self) -> Any:
        """
        Transition matrix, CSR of shape (S*A, S); row ``s*A + a`` is the next-state law.

        ``P[s*A + a, s2] = P(s2|s, a)``. Treat as read-only.
        """
        return self._P

    @property
    def PT(self) -> Any:
        """CSR matrix of shape (S, S*A), the transpose of :attr:`P` (cached)."""
        if self._PT is None:
            self._PT = self._P.T.tocsr()
        return self._PT

    @property
    def features(self) -> FloatArray:
        """Read-only ndarray of shape (S, d): ``features[s] = phi(s)``."""
        return self._features

    @property
    def discount(self) -> Optional[float]:
        """Discount ``gamma`` (None for a finite-horizon MDP)."""
        return self._discount

    @property
    def horizon(self) -> Optional[int]:
        """Horizon ``H`` (None for a discounted MDP)."""
        return self._horizon

    @property
    def is_finite_horizon(self) -> bool:
        """True when the MDP has a finite horizon (spec 3.2)."""
        return self._horizon is not None

    def policy_pattern(self) -> PolicyPattern:
        """
        Sparsity pattern of every ``P_pi`` (diagonal included), cached.

        Returns ``(indptr, indices, entry_pos, diag_pos, entry_row)``: CSR
        arrays of the (S, S) pattern; for each stored entry of :attr:`P`, the
        position of its (s, s') in that pattern and its row ``s*A + a``; and
        the position of each diagonal (s, s). With it, ``P_pi``'s data is one
        ``bincount`` (see :func:`policy_transition`).
        """
        if self._pattern is None:
            S, A = self._n_states, self._n_actions
            P = self._P
            entry_row = np.repeat(np.arange(S * A, dtype=np.int64), np.diff(P.indptr))
            keys = np.concatenate([(entry_row // A) * S + P.indices,
                                   np.arange(S, dtype=np.int64) * (S + 1)])
            uniq, inverse = np.unique(keys, return_inverse=True)
            indptr = np.searchsorted(uniq // S, np.arange(S + 1)).astype(np.int32)
            indices = (uniq % S).astype(np.int32)
            nnz = P.nnz
            self._pattern = (_readonly(indptr), _readonly(indices),
                             _readonly(inverse[:nnz].astype(np.int64)),
                             _readonly(inverse[nnz:].astype(np.int64)), _readonly(entry_row))
        return self._pattern

    def transition(self, s: int, a: int) -> FloatArray:
        """Dense ndarray of shape (S,): ``P(.|s, a)`` (for tests and tools)."""
        return f64(self._P[s * self._n_actions + a].toarray().ravel())

    def reward(self, theta: npt.ArrayLike) -> FloatArray:
        """Return the state reward ``r = F @ theta``, ndarray of shape (S,), for theta (d,)."""
        th = np.asarray(theta, dtype=np.float64)
        if th.shape != (self.n_features,):
            raise ValueError(
                f"theta must have shape ({self.n_features},); got shape "
                f"{th.shape}")
        return self._features @ th

    def restrict_features(self, rows: npt.ArrayLike) -> "TabularMDP":
        """
        Return this MDP with only the feature columns ``rows`` (same transitions, time).

        Parameters
        ----------
        rows : array-like of int, shape (r,)
            Distinct column indices into the features, ``0 <= rows[i] < d``, r >= 1.

        Returns
        -------
        TabularMDP
            Features of shape (S, r), ``F[:, rows]``; ``P`` is shared (read-only).

        Raises
        ------
        ValueError
            On an empty, repeated or out-of-range ``rows``.

        """
        idx = np.asarray(rows)
        if (idx.ndim != 1 or idx.size < 1 or not np.issubdtype(idx.dtype, np.integer)
                or idx.min() < 0 or idx.max() >= self.n_features
                or np.unique(idx).size != idx.size):
            raise ValueError(f"rows must be distinct integers in [0, {self.n_features}), at "
                             f"least one; got {np.asarray(rows).tolist()!r}")
        return self._with_features(self._features[:, idx])

    def scale_features(self, scale: npt.ArrayLike) -> "TabularMDP":
        """
        Return this MDP with feature column ``j`` multiplied by ``scale[j]`` (same transitions).

        A MaxEnt IRL fit of the scaled MDP with the prior ``(l2 / 2) ||beta||^2``
        is the fit of this one with the per-feature prior ``sum_j (l2 / scale_j^2)
        theta_j^2 / 2``, ``theta = scale * beta``
        (:func:`elirl_ros.core.variants.soft_support_refit`).

        Parameters
        ----------
        scale : array-like of shape (d,)
            Finite, > 0.

        Returns
        -------
        TabularMDP
            Features of shape (S, d), ``F * scale``; ``P`` is shared (read-only).

        Raises
        ------
        ValueError
            On a ``scale`` of another shape, or with an entry that is not finite and > 0.

        """
        sc = np.asarray(scale, dtype=np.float64)
        if sc.shape != (self.n_features,) or not np.all(np.isfinite(sc)) or np.any(sc <= 0):
            raise ValueError(f"scale must be {self.n_features} finite values > 0; got shape "
                             f"{sc.shape}")
        return self._with_features(self._features * sc)

    def _with_features(self, features: FloatArray) -> "TabularMDP":
        """Return this MDP with other features (S, d'): transitions and time shared."""
        out = TabularMDP.__new__(TabularMDP)
        out.__dict__.update(self.__dict__)
        out._features = _readonly(np.ascontiguousarray(features))
        return out

    def __repr__(self) -> str:
        time = (f"horizon={self._horizon}" if self.is_finite_horizon
                else f"discount={self._discount}")
        return (f"TabularMDP(n_states={self.n_states}, n_actions={self.n_actions}, "
                f"n_features={self.n_features}, nnz={self._P.nnz}, {time})")


# ---------------------------------------------------------------------- #
def _check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1; got {value!r}")
    return int(value)


def _as_index_array(values: npt.ArrayLike, name: str) -> IntArray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D; got shape {arr.shape}")
    if arr.size == 0:
        return arr.astype(np.int64)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be integers; got dtype {arr.dtype}")
    return arr.astype(np.int64)


def validate_demos(mdp: TabularMDP, demos: Any) -> List[Demo]:
    """
    Check demonstrations against ``mdp`` and return them canonically.

    Parameters
    ----------
    mdp : TabularMDP
        The MDP the demonstrations must live in.
    demos : sequence of (states, actions)
        Each pair holds two equal-length 1-D integer arrays of shape (T,)
        with ``0 <= states[t] < S`` and ``0 <= actions[t] < A``; for a
        finite-horizon MDP ``T <= H``.

    Returns
    -------
    list of (ndarray of shape (T,), ndarray of shape (T,)), int64 copies.

    Raises
    ------
    ValueError
        If ``demos`` is empty, a demo is not a pair, is empty, has arrays of
        different lengths or non-integer dtype, an index is out of range, or a
        demo is longer than the horizon; the message names the demo index and
        the bad value.

    """
    if not isinstance(mdp, TabularMDP):
        raise ValueError(f"mdp must be a TabularMDP; got {type(mdp).__name__}")
    if isinstance(demos, np.ndarray) or not isinstance(demos, Sequence):
        try:
            demos = list(demos)
        except TypeError:
            raise ValueError(
                "demos must be a sequence of (states, actions) pairs; got "
                f"{type(demos).__name__}") from None
    if len(demos) == 0:
        raise ValueError("demos is empty; at least one demonstration is required")
    out: List[Demo] = []
    S, A = mdp.n_states, mdp.n_actions
    for i, demo in enumerate(demos):
        try:
            states, actions = demo
        except (TypeError, ValueError):
            raise ValueError(
                f"demo {i} must be a (states, actions) pair; got "
                f"{type(demo).__name__}") from None
        pair = []
        for name, values, limit in (("states", states, S), ("actions", actions, A)):
            arr = np.asarray(values)
            if arr.ndim != 1:
                raise ValueError(
                    f"demo {i}: {name} must be 1-D; got shape {arr.shape}")
            if arr.size and (arr.dtype == bool
                             or not np.issubdtype(arr.dtype, np.integer)):
                raise ValueError(
                    f"demo {i}: {name} must be integers; got dtype {arr.dtype} "
                    f"(first value {arr.flat[0].item()!r})")
            arr = arr.astype(np.int64)
            bad = np.flatnonzero((arr < 0) | (arr >= limit))
            if bad.size:
                t = int(bad[0])
                raise ValueError(
                    f"demo {i}: {name}[{t}] = {arr[t]} is out of range; expected "
                    f"0 <= {name[:-1]} < {limit}")
            pair.append(arr)
        states, actions = pair
        if states.shape[0] != actions.shape[0]:
            raise ValueError(
                f"demo {i}: states and actions must have equal lengths; got "
                f"{states.shape[0]} states and {actions.shape[0]} actions")
        if states.shape[0] == 0:
            raise ValueError(f"demo {i} is empty; got 0 steps")
        if mdp.is_finite_horizon and states.shape[0] > mdp.horizon:
            raise ValueError(
                f"demo {i} has {states.shape[0]} steps, longer than the horizon "
                f"H={mdp.horizon}")
        out.append((states, actions))
    return out


def policy_transition(mdp: TabularMDP, pi: npt.ArrayLike) -> Any:
    """
    State-to-state transition matrix of a stationary policy.

    Parameters
    ----------
    mdp : TabularMDP
        The MDP.
    pi : ndarray of shape (S, A)
        ``pi[s, a] = pi(a|s)``.

    Returns
    -------
    P_pi : csr_matrix of shape (S, S)
        ``P_pi[s, s'] = sum_a pi(a|s) P(s'|s, a)``.

    """
    S, A = mdp.n_states, mdp.n_actions
    pi_a = np.asarray(pi, dtype=np.float64)
    if pi_a.shape != (S, A):
        raise ValueError(f"pi must have shape ({S}, {A}); got shape {pi_a.shape}")
    indptr, indices, entry_pos, _, entry_row = mdp.policy_pattern()
    data = np.bincount(entry_pos, weights=mdp.P.data * pi_a.reshape(-1)[entry_row],
                       minlength=indices.shape[0])
    return sp.csr_matrix((data, indices, indptr), shape=(S, S))


def _padded_rows(P: Any) -> Tuple[IntArray, FloatArray]:
    """Pad CSR rows to equal length: (cols, cdf) of shape (S*A, K)."""
    counts = np.diff(P.indptr)
    K = max(int(counts.max()), 1)
    n_rows = P.shape[0]
    slot = np.arange(P.nnz) - np.repeat(P.indptr[:-1], counts)
    row_of = np.repeat(np.arange(n_rows), counts)
    cols = np.zeros((n_rows, K), dtype=np.int64)
    probs = np.zeros((n_rows, K))
    cols[row_of, slot] = P.indices
    probs[row_of, slot] = P.data
    # pad a row with its last column so an index past the mass stays valid
    last = np.take_along_axis(cols, np.maximum(counts - 1, 0)[:, None], axis=1)
    cols = np.where(np.arange(K)[None, :] < counts[:, None], cols, last)
    cdf = np.cumsum(probs, axis=1)
    return cols, cdf


def _inverse_cdf(cdf: FloatArray, u: FloatArray) -> IntArray:
    """Index k with cdf[k-1] <= u * total < cdf[k], row-wise (vectorised)."""
    total = cdf[:, -1]
    k: IntArray = (u[:, None] * total[:, None] >= cdf).sum(axis=1)
    return np.asarray(np.minimum(k, cdf.shape[1] - 1), dtype=np.int64)


def _check_count(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")
    return int(value)


def _rollout(mdp: Any, pi: npt.ArrayLike, n: int, length: int, rng_in: RngLike, start: Any,
             final_state: bool) -> Tuple[IntArray, IntArray]:
    """
    Roll out ``n`` trajectories of ``length`` actions together (the one sampler).

    ``mdp`` is a :class:`TabularMDP` or a sparse matrix of shape (S*A, S); ``n``
    and ``length`` are already checked. Draw order (fixed: the domain generators'
    output, and so the committed sample bags, depend on it): the start states
    (``integers`` if uniform, one ``random(n)`` if a distribution, none if
    given), then per step ``t`` one ``random(n)`` for the actions and, unless
    ``t`` is the last step and ``final_state`` is False, one ``random(n)`` for
    the next states. Actions and next states are drawn by inverse CDF over
    ``pi[s]`` and over the sparse row ``P[s * A + a]``.

    Returns ``states`` of shape (n, T + 1) if ``final_state`` else (n, T) and
    ``actions`` of shape (n, T), int64.
    """
    rng = np.random.default_rng(rng_in)
    if isinstance(mdp, TabularMDP):
        P = mdp.P
    elif sp.issparse(mdp) and mdp.ndim == 2:
        P = sp.csr_matrix(mdp)
    else:
        raise ValueError(
            f"mdp must be a TabularMDP or a sparse matrix of shape (S*A, S); got "
            f"{type(mdp).__name__}")
    n_rows, S = P.shape
    pi = f64(pi)
    A = pi.shape[-1] if pi.ndim in (2, 3) else 0
    if isinstance(mdp, TabularMDP):
        A = mdp.n_actions
    shape_ok = pi.ndim in (2, 3) and pi.shape[-2:] == (S, A) and n_rows == S * A
    if not shape_ok:
        raise ValueError(
            f"pi must have shape (S, A) = ({S}, {n_rows // max(S, 1)}) or (H, S, A) to "
            f"match P of shape {P.shape}; got shape {pi.shape}")
    if pi.ndim == 3 and length > pi.shape[0]:
        raise ValueError(f"length {length} exceeds the policy's horizon {pi.shape[0]}")
    if np.any(pi < 0) or not np.allclose(pi.sum(axis=-1), 1.0, atol=1e-8):
        raise ValueError("pi must be non-negative with rows summing to 1")

    if start is None:
        s = rng.integers(0, S, size=n)
    elif isinstance(start, numbers.Integral) and not isinstance(start, bool):
        if not 0 <= int(start) < S:
            raise ValueError(f"start state must lie in [0, {S}); got {start}")
        s = np.full(n, int(start), dtype=np.int64)
    else:
        start = np.asarray(start)
        if np.issubdtype(start.dtype, np.integer):
            if start.shape != (n,) or start.min(initial=0) < 0 or start.max(initial=0) >= S:
                raise ValueError(
                    f"integer start must be n={n} states in [0, {S}); got shape "
                    f"{start.shape}")
            s = start.astype(np.int64)
        else:
            start = start.astype(np.float64)
            if start.shape != (S,) or np.any(start < 0) or not abs(start.sum() - 1) <= 1e-8:
                raise ValueError(
                    f"start must be a state index or a distribution of shape ({S},) "
                    f"(or n integer start states); a start distribution must be "
                    f"non-negative and sum to 1; got shape {start.shape}")
            s = _inverse_cdf(np.broadcast_to(np.cumsum(start), (n, S)), rng.random(n))

    cols, cdf = _padded_rows(P)
    pi_cdf = np.cumsum(pi, axis=-1)
    states = np.empty((n, length + 1 if final_state else length), dtype=np.int64)
    actions = np.empty((n, length), dtype=np.int64)
    if final_state:
        states[:, 0] = s
    for t in range(length):
        a = _inverse_cdf((pi_cdf if pi.ndim == 2 else pi_cdf[t])[s], rng.random(n))
        if not final_state:
            states[:, t] = s
        actions[:, t] = a
        if final_state or t + 1 < length:
            row = s * A + a
            k = _inverse_cdf(cdf[row], rng.random(n))
            s = cols[row, k]
            if final_state:
                states[:, t + 1] = s
    return states, actions


def sample_trajectories(mdp: Any, pi: npt.ArrayLike, n_trajectories: int,
                        length: int, rng: RngLike, start: Any = None
                        ) -> Tuple[IntArray, IntArray]:
    """
    Roll out a (soft) policy, all trajectories at once, with the final states.

    Parameters
    ----------
    mdp : TabularMDP or sparse matrix of shape (S*A, S)
        The MDP (or its transitions, row ``s*A + a`` is ``P(.|s, a)``) to roll out in.
    pi : ndarray of shape (S, A) (stationary) or (H, S, A) (time-indexed;
        ``pi[t]`` acts at time t, requires ``length <= H``)
        Rows non-negative, summing to 1.
    n_trajectories : int
        Number of trajectories (>= 0).
    length : int
        Number of steps ``T`` (actions) per trajectory (>= 0).
    rng : numpy.random.Generator or int seed
        Source of randomness.
    start : None, int, ndarray of shape (n_trajectories,) int, or ndarray of shape (S,)
        ``None``: uniform random start states; an int: that start state for all;
        an integer array: the start state of each trajectory; a float array of
        shape (S,): a start distribution.

    Returns
    -------
    states : ndarray of shape (n_trajectories, T + 1), int64
        ``states[:, t]`` for t = 0..T (the last is the state reached).
    actions : ndarray of shape (n_trajectories, T), int64

    Raises
    ------
    ValueError
        On a bad count, length, policy shape or rows, horizon or start.

    """
    n = _check_count(n_trajectories, "n_trajectories", 0)
    length = _check_count(length, "length", 0)
    return _rollout(mdp, pi, n, length, rng, start, final_state=True)


def sample_demos(mdp: Any, pi: npt.ArrayLike, n_demos: int, length: int,
                 rng: RngLike, start: Any = None) -> List[Demo]:
    """
    Sample demonstrations from a policy (e.g. ``maxent.soft_policy``).

    Same parameters as :func:`sample_trajectories` (``n_demos >= 0``,
    ``length >= 1``); returns a list of ``n_demos`` ``(states, actions)`` pairs
    of int64 arrays, each of shape (length,), ready for :func:`validate_demos`
    and the learners: ``actions[t]`` is taken in ``states[t]``. The state
    reached after the last action is not drawn.
    """
    n = _check_count(n_demos, "n_demos", 0)
    length = _check_count(length, "length", 1)
    states, actions = _rollout(mdp, pi, n, length, rng, start, final_state=False)
    return [(states[i], actions[i]) for i in range(n)]
