"""
Continuous tasks for AME-IRL: deterministic dynamics and reward features (spec 4).

A continuous task has deterministic dynamics ``x[t+1] = f(x[t], u[t])`` and a
reward linear in features, ``r(x, u) = theta^T phi(x, u)``.  Following Levine &
Koltun (2012), an action ``u[t]`` is rewarded together with the state it
leads to: for a start ``x[0]`` and actions ``u[0] .. u[T-1]``::

    R(u) = sum_{t=0}^{T-1} theta^T phi(x[t+1], u[t]),   x[t+1] = f(x[t], u[t])

(the demonstration message carries ``x[0] .. x[T-1]``; ``x[T]`` is rolled out).

Dynamics families (``TaskDescription.dynamics`` / ``dynamics_params``)
    ``point_mass`` (alias ``double_integrator``), params ``[dt, damping]``:
    state ``[px, py, vx, vy]``, action ``[ax, ay]``, semi-implicit Euler
    ``v' = (1 - damping dt) v + dt u``, ``p' = p + dt v'`` (linear).
    ``unicycle``, params ``[dt]``: state ``[px, py, heading]``, action
    ``[speed, turn_rate]``, ``p' = p + dt speed (cos h, sin h)``,
    ``h' = h + dt turn_rate`` (nonlinear: its second derivatives are nonzero).

Feature families (``feature_family`` / ``feature_params``), composed by ``+``
    Names joined by ``+`` compose, their parameter blocks concatenated in the
    same order.
    ``gaussian_bumps``, params ``[m, c_1x, c_1y, ..., c_mx, c_my, w_1, ..., w_m]``
    (length ``1 + 3 m``): ``phi_j = exp(-|p - c_j|^2 / (2 w_j^2))`` of the
    position ``p = x[:2]``; m features.
    ``control_cost``, no params: ``phi = -|u|^2 / 2`` (one feature; a positive
    weight penalises effort and makes ``-H_r`` positive definite).
    ``goal_distance``, params ``[gx, gy]``: ``phi = -|p - g|^2 / 2`` (one feature).

Derivatives in the flattened action sequence (spec 4: ``g_i = dR_i/du``,
``H_i = d^2 R_i/du^2``) come from a stage representation: with
``z[t] = (dx[t], du[t])`` and the linearised dynamics
``dx[t+1] = A[t] dx[t] + B[t] du[t]`` (``dx[0] = 0``), the second-order
expansion of ``R_i`` is exactly ``sum_t c_i[t]^T z[t] + z[t]^T C_i[t] z[t] / 2``
where the second derivatives of ``f`` enter ``C_i[t]`` weighted by the adjoint
``a_i[t+1] = dR_i/dx[t+1]`` (backward pass, see :func:`stage_terms`).  From it,
:func:`reward_derivatives` builds dense ``g`` and ``H`` in O(d T^2) (open-loop
backward pass plus the state-sensitivity products) and AME-IRL evaluates the
Laplace likelihood by a Riccati recursion in O(T) (:mod:`elirl_ros.core.ameirl`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple, Type

import numpy as np

__all__ = [
    "DYNAMICS_FAMILIES",
    "FEATURE_FAMILIES",
    "Dynamics",
    "PointMass",
    "Unicycle",
    "FeatureComponent",
    "GaussianBumps",
    "ControlCost",
    "GoalDistance",
    "Features",
    "ContinuousTask",
    "ContinuousDemo",
    "make_dynamics",
    "make_features",
    "make_task",
    "rollout",
    "feature_counts",
    "StageTerms",
    "stage_terms",
    "reward_derivatives",
    "reward_and_gradient",
    "optimise_actions",
    "validate_continuous_demos",
    "demos_from_arrays",
    "DEFAULT_ROLLOUT_ATOL",
    "DEFAULT_ROLLOUT_RTOL",
]

#: Tolerance for ``|x[t] - rollout(x[0], u)[t]| <= atol + rtol |x[t]|`` in
#: :func:`validate_continuous_demos`.
DEFAULT_ROLLOUT_ATOL = 1e-6
DEFAULT_ROLLOUT_RTOL = 1e-6

#: ``(phi, phi_x, phi_u, hess)`` of a feature block (``hess`` None when not asked for).
Derivatives = Tuple[np.ndarray, np.ndarray, np.ndarray, Optional[np.ndarray]]

#: A validated demonstration: ``(states, actions)`` float64 arrays of shapes
#: (T, state_dim) and (T, action_dim); ``states[0]`` is the start ``x[0]``.
ContinuousDemo = Tuple[np.ndarray, np.ndarray]


def _params(params: object, family: str, expected: str) -> np.ndarray:
    try:
        out = np.array(params, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(
            f"{family}: parameters must be a numeric vector ({expected}); got "
            f"{params!r}") from None
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{family}: parameters must be finite ({expected}); got {out!r}")
    return out


# ---------------------------------------------------------------------- #
# dynamics
class Dynamics:
    """
    Deterministic dynamics ``x' = f(x, u)``, vectorised over leading axes.

    Attributes
    ----------
    name : str
        Family name.
    params : ndarray of shape (p,)
        The family's parameter vector.
    state_dim, action_dim : int
        ``n`` and ``m``.
    linear : bool
        True when ``f`` is linear (no second derivatives).

    """

    name = ""
    state_dim = 0
    action_dim = 0
    linear = True

    def __init__(self, params: np.ndarray):
        self.params = params
        self.params.setflags(write=False)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state, ``x`` of shape (..., n), ``u`` of shape (..., m) -> (..., n)."""
        raise NotImplementedError

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return ``A = df/dx`` of shape (T, n, n) and ``B = df/du`` of shape (T, n, m)."""
        raise NotImplementedError

    def second_derivatives(self, x: np.ndarray, u: np.ndarray) -> Optional[np.ndarray]:
        """``F2[t, k] = d^2 f_k / dz^2``, z = (x, u): shape (T, n, n+m, n+m); None if linear."""
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params.tolist()!r})"


class PointMass(Dynamics):
    """
    2-D point mass (double integrator), params ``[dt, damping]``.

    State ``[px, py, vx, vy]``, action ``[ax, ay]``;
    ``v' = (1 - damping dt) v + dt u``, ``p' = p + dt v'``.
    """

    name = "point_mass"
    state_dim = 4
    action_dim = 2
    linear = True

    def __init__(self, params: object):
        expected = "[dt, damping] with dt > 0 and damping >= 0"
        params = _params(params, self.name, expected)
        if params.shape != (2,) or not params[0] > 0 or not params[1] >= 0:
            raise ValueError(f"{self.name}: dynamics_params must be {expected}; got "
                             f"{params.tolist()!r}")
        super().__init__(params)
        dt, c = params
        a = 1.0 - c * dt
        eye = np.eye(2)
        self._A = np.block([[eye, dt * a * eye], [np.zeros((2, 2)), a * eye]])
        self._B = np.vstack([dt * dt * eye, dt * eye])

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state, ``x`` of shape (..., 4), ``u`` of shape (..., 2) -> (..., 4)."""
        out: np.ndarray = x @ self._A.T + u @ self._B.T
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Constant ``A`` (T, 4, 4) and ``B`` (T, 4, 2)."""
        T = x.shape[0]
        return (np.broadcast_to(self._A, (T, 4, 4)).copy(),
                np.broadcast_to(self._B, (T, 4, 2)).copy())

    def rollout_matrices(self, T: int) -> Tuple[np.ndarray, np.ndarray]:
        """
        ``Phi`` (T*4, 4) and ``Gamma`` (T*4, T*2) with ``x[1:T+1] = Phi x0 + Gamma u``.

        Row block t is ``x[t+1]``: ``Phi[t] = A^(t+1)``, ``Gamma[t, s] = A^(t-s) B``
        (s <= t). Cached per T (the dynamics are linear and time-invariant).
        """
        cache: Dict[int, Tuple[np.ndarray, np.ndarray]] = self.__dict__.setdefault(
            "_rollout_cache", {})
        if T not in cache:
            n, m = 4, 2
            powers = [np.eye(n)]
            for _ in range(T):
                powers.append(self._A @ powers[-1])
            Phi = np.concatenate(powers[1:], axis=0)
            Gam = np.zeros((T * n, T * m))
            for t in range(T):
                for s_ in range(t + 1):
                    Gam[t * n:(t + 1) * n, s_ * m:(s_ + 1) * m] = powers[t - s_] @ self._B
            Phi.setflags(write=False)
            Gam.setflags(write=False)
            cache[T] = (Phi, Gam)
        return cache[T]


class Unicycle(Dynamics):
    """
    Unicycle, params ``[dt]``.

    State ``[px, py, heading]``, action ``[speed, turn_rate]``;
    ``p' = p + dt speed (cos h, sin h)``, ``h' = h + dt turn_rate``.
    """

    name = "unicycle"
    state_dim = 3
    action_dim = 2
    linear = False

    def __init__(self, params: object):
        expected = "[dt] with dt > 0"
        params = _params(params, self.name, expected)
        if params.shape != (1,) or not params[0] > 0:
            raise ValueError(f"{self.name}: dynamics_params must be {expected}; got "
                             f"{params.tolist()!r}")
        super().__init__(params)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state, ``x`` of shape (..., 3), ``u`` of shape (..., 2) -> (..., 3)."""
        dt = self.params[0]
        h, v, w = x[..., 2], u[..., 0], u[..., 1]
        return np.stack([x[..., 0] + dt * v * np.cos(h), x[..., 1] + dt * v * np.sin(h),
                         h + dt * w], axis=-1)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return ``A`` (T, 3, 3) and ``B`` (T, 3, 2) at each (x[t], u[t])."""
        dt = self.params[0]
        T = x.shape[0]
        h, v = x[:, 2], u[:, 0]
        c, s = np.cos(h), np.sin(h)
        A = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        A[:, 0, 2] = -dt * v * s
        A[:, 1, 2] = dt * v * c
        B = np.zeros((T, 3, 2))
        B[:, 0, 0] = dt * c
        B[:, 1, 0] = dt * s
        B[:, 2, 1] = dt
        return A, B

    def second_derivatives(self, x: np.ndarray, u: np.ndarray) -> Optional[np.ndarray]:
        """Nonzero: (h, h) and (h, speed) entries of px' and py'; shape (T, 3, 5, 5)."""
        dt = self.params[0]
        T = x.shape[0]
        h, v = x[:, 2], u[:, 0]
        c, s = np.cos(h), np.sin(h)
        F2 = np.zeros((T, 3, 5, 5))
        # z = (px, py, h, speed, turn_rate): indices h = 2, speed = 3
        F2[:, 0, 2, 2] = -dt * v * c
        F2[:, 0, 2, 3] = F2[:, 0, 3, 2] = -dt * s
        F2[:, 1, 2, 2] = -dt * v * s
        F2[:, 1, 2, 3] = F2[:, 1, 3, 2] = dt * c
        return F2


#: Dynamics families by name.
DYNAMICS_FAMILIES: Dict[str, Callable[[object], Dynamics]] = {
    "point_mass": PointMass, "double_integrator": PointMass, "unicycle": Unicycle}


def make_dynamics(name: str, params: object) -> Dynamics:
    """
    Build dynamics from a family name and its parameter vector.

    Parameters
    ----------
    name : str
        One of :data:`DYNAMICS_FAMILIES`.
    params : array_like of shape (p,)
        The family's parameters (see the module docstring).

    Raises
    ------
    ValueError
        For an unknown name (the known names are listed) or a parameter
        vector of the wrong length or value (the family says what it expects).

    """
    if name not in DYNAMICS_FAMILIES:
        raise ValueError(f"unknown dynamics family {name!r}; known: "
                         f"{sorted(DYNAMICS_FAMILIES)}")
    return DYNAMICS_FAMILIES[name](params)


# ---------------------------------------------------------------------- #
# features
class FeatureComponent:
    """
    One block of reward features ``phi(x, u)`` with derivatives.

    ``derivatives(x, u)`` for ``x`` of shape (T, n), ``u`` of shape (T, m) returns
    ``(phi, phi_x, phi_u, hess)`` of shapes (T, k), (T, k, n), (T, k, m) and
    (T, k, n+m, n+m), ``hess`` in ``z = (x, u)``.
    """

    name = ""
    expected = ""

    def __init__(self, params: np.ndarray):
        self.params = params
        self.params.setflags(write=False)

    @classmethod
    def take(cls, params: np.ndarray) -> int:
        """Length of this component's block at the start of ``params`` (ValueError if bad)."""
        raise NotImplementedError

    n_features = 0

    def check_dims(self, state_dim: int, action_dim: int) -> None:
        """Raise ValueError when the component cannot act on these dimensions."""
        if state_dim < 2:
            raise ValueError(f"{self.name}: needs a state with a 2-D position x[:2]; "
                             f"got state_dim={state_dim}")

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``phi`` of shape (..., k) for ``x`` (..., n) and ``u`` (..., m)."""
        raise NotImplementedError

    def derivatives(self, x: np.ndarray, u: np.ndarray, hessian: bool = True) -> Derivatives:
        """``(phi, phi_x, phi_u, hess)`` (class docstring); ``hess`` is None without hessian."""
        raise NotImplementedError


class GaussianBumps(FeatureComponent):
    """Gaussian bumps of the position: ``phi_j = exp(-|p - c_j|^2 / (2 w_j^2))``."""

    name = "gaussian_bumps"
    expected = ("[m, c_1x, c_1y, ..., c_mx, c_my, w_1, ..., w_m] (length 1 + 3 m, "
                "m >= 1 an integer, widths > 0)")

    def __init__(self, params: np.ndarray):
        super().__init__(params)
        m = int(params[0])
        self.centres = params[1:1 + 2 * m].reshape(m, 2)
        self.widths = params[1 + 2 * m:1 + 3 * m]
        self.n_features = m

    @classmethod
    def take(cls, params: np.ndarray) -> int:
        """Length of this component's block at the start of ``params``."""
        if params.size < 1 or params[0] != int(params[0]) or params[0] < 1:
            raise ValueError(f"{cls.name}: feature_params must be {cls.expected}; got "
                             f"{params.tolist()!r}")
        m = int(params[0])
        n = 1 + 3 * m
        if params.size < n or not np.all(params[1 + 2 * m:n] > 0):
            raise ValueError(f"{cls.name}: feature_params must be {cls.expected}; got "
                             f"{params[:n].tolist()!r}")
        return n

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Bump values of shape (..., m)."""
        # per coordinate (no (..., m, 2) temporary): the same values, ~3x faster
        dx = x[..., 0:1] - self.centres[:, 0]
        dy = x[..., 1:2] - self.centres[:, 1]
        out: np.ndarray = np.exp(-0.5 * (dx * dx + dy * dy) / self.widths ** 2)
        return out

    def derivatives(self, x: np.ndarray, u: np.ndarray, hessian: bool = True) -> Derivatives:
        """Bump values and derivatives in the position (zero in the rest of z)."""
        T, n = x.shape
        m = u.shape[1]
        k = self.n_features
        diff = x[:, None, :2] - self.centres                      # (T, k, 2)
        inv = 1.0 / self.widths ** 2                               # (k,)
        phi = np.exp(-0.5 * np.sum(diff * diff, axis=-1) * inv)    # (T, k)
        phi_x = np.zeros((T, k, n))
        phi_x[:, :, :2] = -(phi * inv)[:, :, None] * diff
        if not hessian:
            return phi, phi_x, np.zeros((T, k, m)), None
        hess = np.zeros((T, k, n + m, n + m))
        outer = diff[:, :, :, None] * diff[:, :, None, :] * (inv ** 2)[:, None, None]
        hess[:, :, :2, :2] = phi[:, :, None, None] * (outer - inv[:, None, None] * np.eye(2))
        return phi, phi_x, np.zeros((T, k, m)), hess


class ControlCost(FeatureComponent):
    """Quadratic control cost ``phi = -|u|^2 / 2`` (one feature)."""

    name = "control_cost"
    expected = "[] (no parameters)"
    n_features = 1

    @classmethod
    def take(cls, params: np.ndarray) -> int:
        """No parameters."""
        return 0

    def check_dims(self, state_dim: int, action_dim: int) -> None:
        """Any dimensions."""

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``-|u|^2 / 2`` of shape (..., 1)."""
        out: np.ndarray = -0.5 * np.sum(u * u, axis=-1, keepdims=True)
        return out

    def derivatives(self, x: np.ndarray, u: np.ndarray, hessian: bool = True) -> Derivatives:
        """Gradient ``-u``, Hessian ``-I`` in the action block."""
        T, n = x.shape
        m = u.shape[1]
        if not hessian:
            return self.values(x, u), np.zeros((T, 1, n)), -u[:, None, :], None
        hess = np.zeros((T, 1, n + m, n + m))
        hess[:, 0, n:, n:] = -np.eye(m)
        return (self.values(x, u), np.zeros((T, 1, n)), -u[:, None, :], hess)


class GoalDistance(FeatureComponent):
    """Negative half squared distance to a goal, ``phi = -|p - g|^2 / 2``."""

    name = "goal_distance"
    expected = "[gx, gy]"
    n_features = 1

    def __init__(self, params: np.ndarray):
        super().__init__(params)
        self.goal = params.copy()

    @classmethod
    def take(cls, params: np.ndarray) -> int:
        """Two parameters."""
        if params.size < 2:
            raise ValueError(f"{cls.name}: feature_params must be {cls.expected}; got "
                             f"{params.tolist()!r}")
        return 2

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``-|p - g|^2 / 2`` of shape (..., 1)."""
        diff = x[..., :2] - self.goal
        out: np.ndarray = -0.5 * np.sum(diff * diff, axis=-1, keepdims=True)
        return out

    def derivatives(self, x: np.ndarray, u: np.ndarray, hessian: bool = True) -> Derivatives:
        """Gradient ``-(p - g)``, Hessian ``-I`` in the position block."""
        T, n = x.shape
        m = u.shape[1]
        phi_x = np.zeros((T, 1, n))
        phi_x[:, 0, :2] = -(x[:, :2] - self.goal)
        if not hessian:
            return self.values(x, u), phi_x, np.zeros((T, 1, m)), None
        hess = np.zeros((T, 1, n + m, n + m))
        hess[:, 0, 0, 0] = hess[:, 0, 1, 1] = -1.0
        return self.values(x, u), phi_x, np.zeros((T, 1, m)), hess


#: Feature families by name (compose with ``+``).
FEATURE_FAMILIES: Dict[str, Type[FeatureComponent]] = {
    "gaussian_bumps": GaussianBumps, "control_cost": ControlCost, "goal_distance": GoalDistance}


class Features:
    """
    Concatenated feature components ``phi = (phi_1, ..., phi_K)``.

    Attributes
    ----------
    family : str
        The ``+``-joined family names.
    components : list of FeatureComponent
    n_features : int
        ``d``, total number of features.

    """

    def __init__(self, family: str, components: List[FeatureComponent]):
        self.family = family
        self.components = components
        self.n_features = int(sum(c.n_features for c in components))

    def values(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``phi(x, u)`` of shape (..., d) for ``x`` (..., n), ``u`` (..., m)."""
        return np.concatenate([c.values(x, u) for c in self.components], axis=-1)

    def derivatives(self, x: np.ndarray, u: np.ndarray, hessian: bool = True) -> Derivatives:
        """``(phi (T, d), phi_x (T, d, n), phi_u (T, d, m), hess (T, d, n+m, n+m) or None)``."""
        parts = [c.derivatives(x, u, hessian) for c in self.components]
        phi, phi_x, phi_u = (np.concatenate([p[i] for p in parts], axis=1) for i in range(3))
        hess = None
        if hessian:
            hess = np.concatenate([p[3] for p in parts if p[3] is not None], axis=1)
        return phi, phi_x, phi_u, hess

    def index(self, name: str) -> List[int]:
        """Feature indices of every component called ``name``."""
        out: List[int] = []
        start = 0
        for c in self.components:
            if c.name == name:
                out.extend(range(start, start + c.n_features))
            start += c.n_features
        return out


def make_features(family: str, params: object) -> Features:
    """
    Build (composed) features from ``feature_family`` and ``feature_params``.

    Parameters
    ----------
    family : str
        Names from :data:`FEATURE_FAMILIES` joined by ``+``, e.g.
        ``"gaussian_bumps+control_cost"``.
    params : array_like of shape (p,)
        The components' parameter blocks concatenated in the same order.

    Raises
    ------
    ValueError
        For an empty or unknown name (the known names are listed), a block of
        the wrong length or value (the component says what it expects), or
        parameters left over after the last component.

    """
    if not isinstance(family, str) or not family:
        raise ValueError(f"feature_family must be a non-empty string of names joined by "
                         f"'+'; got {family!r}; known: {sorted(FEATURE_FAMILIES)}")
    names = family.split("+")
    params = _params(params, family, "the components' parameter blocks concatenated")
    components = []
    offset = 0
    for name in names:
        if name not in FEATURE_FAMILIES:
            raise ValueError(f"unknown feature family {name!r} in {family!r}; known: "
                             f"{sorted(FEATURE_FAMILIES)}")
        cls = FEATURE_FAMILIES[name]
        n = cls.take(params[offset:])
        components.append(cls(params[offset:offset + n].copy()))
        offset += n
    if offset != params.size:
        raise ValueError(
            f"{family}: feature_params has {params.size} values but the components "
            f"use {offset} ({'; '.join(f'{c.name}: {c.expected}' for c in components)})")
    return Features(family, components)


@dataclasses.dataclass(frozen=True)
class ContinuousTask:
    """
    A continuous task: dynamics and reward features (spec 4).

    Attributes
    ----------
    dynamics : Dynamics
    features : Features

    """

    dynamics: Dynamics
    features: Features

    def __post_init__(self) -> None:
        if not isinstance(self.dynamics, Dynamics):
            raise ValueError(f"dynamics must be a Dynamics; got {type(self.dynamics).__name__}")
        if not isinstance(self.features, Features):
            raise ValueError(f"features must be a Features; got {type(self.features).__name__}")
        for c in self.features.components:
            c.check_dims(self.dynamics.state_dim, self.dynamics.action_dim)

    @property
    def state_dim(self) -> int:
        """``n``."""
        return self.dynamics.state_dim

    @property
    def action_dim(self) -> int:
        """``m``."""
        return self.dynamics.action_dim

    @property
    def n_features(self) -> int:
        """``d``."""
        return self.features.n_features


def make_task(dynamics: str, dynamics_params: object, feature_family: str,
              feature_params: object,
              state_dim: Optional[int] = None,
              action_dim: Optional[int] = None) -> ContinuousTask:
    """
    Build a :class:`ContinuousTask` from a TaskDescription's continuous fields.

    Parameters
    ----------
    dynamics, dynamics_params, feature_family, feature_params
        See :func:`make_dynamics` and :func:`make_features`.
    state_dim, action_dim : int, optional
        When given, must equal the dynamics family's.

    Raises
    ------
    ValueError
        On any bad name, parameter vector or dimension.

    """
    dyn = make_dynamics(dynamics, dynamics_params)
    for label, given, want in (("state_dim", state_dim, dyn.state_dim),
                               ("action_dim", action_dim, dyn.action_dim)):
        if given is not None and int(given) != want:
            raise ValueError(f"{dyn.name}: {label} must be {want}; got {given}")
    return ContinuousTask(dyn, make_features(feature_family, feature_params))


# ---------------------------------------------------------------------- #
# rollouts and derivatives
def _check_x0_u(task: ContinuousTask, x0: object, u: object) -> Tuple[np.ndarray, np.ndarray]:
    x0 = np.asarray(x0, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    n, m = task.state_dim, task.action_dim
    if x0.shape[-1:] != (n,):
        raise ValueError(f"x0 must have shape (..., {n}); got shape {x0.shape}")
    if u.ndim < 2 or u.shape[-1] != m or u.shape[-2] < 1:
        raise ValueError(f"actions must have shape (..., T, {m}) with T >= 1; got shape "
                         f"{u.shape}")
    return x0, u


def rollout(task: ContinuousTask, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """
    States ``x[0] .. x[T]`` from ``x0`` under actions ``u``.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    x0 : ndarray of shape (..., n)
        Start state(s).
    u : ndarray of shape (..., T, m)
        Leading axes broadcast (e.g. many action sequences from one start).

    Returns
    -------
    ndarray of shape (..., T + 1, n)

    """
    x0, u = _check_x0_u(task, x0, u)
    T = u.shape[-2]
    n = task.state_dim
    lead = np.broadcast_shapes(x0.shape[:-1], u.shape[:-2])
    xs = np.empty(lead + (T + 1, n))
    xs[..., 0, :] = x0
    if hasattr(task.dynamics, "rollout_matrices"):     # linear time-invariant: one product
        Phi, Gam = task.dynamics.rollout_matrices(T)
        flat = x0 @ Phi.T + u.reshape(u.shape[:-2] + (-1,)) @ Gam.T
        xs[..., 1:, :] = flat.reshape(flat.shape[:-1] + (T, n))
        return xs
    for t in range(T):
        xs[..., t + 1, :] = task.dynamics.step(xs[..., t, :], u[..., t, :])
    return xs


def feature_counts(task: ContinuousTask, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """
    ``Phi(u) = sum_t phi(x[t+1], u[t])``, so ``R(u) = theta^T Phi(u)``.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    x0 : ndarray of shape (..., n)
        Start state(s).
    u : ndarray of shape (..., T, m)
        Action sequence(s).

    Returns
    -------
    ndarray of shape (..., d)

    """
    xs = rollout(task, x0, u)
    u = np.asarray(u, dtype=np.float64)
    out: np.ndarray = task.features.values(xs[..., 1:, :], np.broadcast_to(
        u, xs.shape[:-2] + u.shape[-2:])).sum(axis=-2)
    return out


class StageTerms(NamedTuple):
    """
    The exact second-order model of every feature's return around ``u``.

    ``R_i(u + du) = R_i(u) + sum_t c[i, t] . z[t] + z[t]^T C[i, t] z[t] / 2 + O(|du|^3)``
    with ``z[t] = (dx[t], du[t])``, ``dx[0] = 0``, ``dx[t+1] = A[t] dx[t] + B[t] du[t]``.
    """

    R: np.ndarray     # (d,) feature counts Phi(u)
    A: np.ndarray     # (T, n, n)
    B: np.ndarray     # (T, n, m)
    c: np.ndarray     # (d, T, n+m)
    C: np.ndarray     # (d, T, n+m, n+m)
    states: np.ndarray  # (T+1, n) the rollout


def stage_terms(task: ContinuousTask, x0: np.ndarray, u: np.ndarray) -> StageTerms:
    """
    Stage coefficients of the second-order model of each feature's return.

    With ``y[t] = x[t+1]`` and ``G[t] = [[A[t], B[t]], [0, I]]`` (so
    ``(dy[t], du[t]) = G[t] z[t]`` to first order)::

        c[i, t] = G[t]^T (phi_x, phi_u)[i](y[t], u[t])
        C[i, t] = G[t]^T hess phi_i(y[t], u[t]) G[t] + sum_k a[i, t+1, k] F2[t, k]

    where ``F2[t, k] = d^2 f_k/dz^2`` at ``(x[t], u[t])`` and the adjoint
    ``a[i, t] = dR_i/dx[t]`` (later actions held fixed) runs backward:
    ``a[i, T] = phi_x[i](y[T-1])``, ``a[i, t] = phi_x[i](y[t-1]) + A[t]^T a[i, t+1]``.
    The second-order part of ``dx`` that ``F2`` creates at step t reaches the
    return only through ``a[t+1]``, which is why the model with LINEAR ``dx`` and
    these ``C`` is exact to second order.  Cost O(T d (n+m)^2).

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    x0 : ndarray of shape (n,)
        Start state(s).
    u : ndarray of shape (T, m)
        Action sequence(s).

    Returns
    -------
    StageTerms

    """
    x0, u = _check_x0_u(task, x0, u)
    if x0.ndim != 1 or u.ndim != 2:
        raise ValueError(f"stage_terms takes one sequence: x0 (n,), u (T, m); got shapes "
                         f"{x0.shape}, {u.shape}")
    T, m = u.shape
    n = task.state_dim
    xs = rollout(task, x0, u)
    A, B = task.dynamics.jacobians(xs[:-1], u)
    phi, phi_x, phi_u, hess = task.features.derivatives(xs[1:], u)
    d = phi.shape[1]
    G = np.zeros((T, n + m, n + m))
    G[:, :n, :n] = A
    G[:, :n, n:] = B
    G[:, n:, n:] = np.eye(m)
    grad = np.concatenate([phi_x, phi_u], axis=2)                  # (T, d, n+m)
    c = np.einsum("tji,tdj->dti", G, grad)                         # G^T grad
    assert hess is not None
    C = np.einsum("tja,tdjk,tkb->dtab", G, hess, G, optimize=True)
    F2 = task.dynamics.second_derivatives(xs[:-1], u)
    if F2 is not None:
        adj = np.empty((T, d, n))           # adj[t] = a[t+1] = dR/dx[t+1]
        adj[T - 1] = phi_x[T - 1]
        for t in range(T - 2, -1, -1):
            adj[t] = phi_x[t] + adj[t + 1] @ A[t + 1]
        C = C + np.einsum("tdk,tkab->dtab", adj, F2)
    return StageTerms(R=phi.sum(axis=0), A=A, B=B, c=c, C=0.5 * (C + C.transpose(0, 1, 3, 2)),
                      states=xs)


def reward_derivatives(task: ContinuousTask, x0: np.ndarray, u: np.ndarray,
                       terms: Optional[StageTerms] = None) -> Tuple[np.ndarray, np.ndarray]:
    """
    Dense gradient and Hessian of every feature's return in the actions.

    ``g[i] = dR_i/du`` and ``H[i] = d^2 R_i/du^2`` for the flattened sequence
    ``u.reshape(-1)`` (row-major, so entry ``t*m + j`` is ``u[t, j]``), by the
    chain rule through the dynamics: an open-loop backward pass
    ``P[t] = C_xx[t] + A[t]^T P[t+1] A[t]``, ``p[t] = c_x[t] + A[t]^T p[t+1]``
    gives ``g[t] = c_u[t] + B[t]^T p[t+1]``, the diagonal blocks
    ``H[t, t] = C_uu[t] + B[t]^T P[t+1] B[t]`` and
    ``N[t] = C_xu[t] + A[t]^T P[t+1] B[t]``; off the diagonal
    ``H[s, t] = S[t, s]^T N[t]`` (s < t) with the state sensitivities
    ``S[t, s] = dx[t]/du[s] = A[t-1] ... A[s+1] B[s]``.  Cost O(d T^2 n^2 m).

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    x0 : ndarray of shape (n,)
        Start state(s).
    u : ndarray of shape (T, m)
        Action sequence(s).
    terms : StageTerms, optional
        Precomputed :func:`stage_terms` of the same input.

    Returns
    -------
    g : ndarray of shape (d, T*m)
        Per-feature gradients ``g[i] = dR_i/du``.
    H : ndarray of shape (d, T*m, T*m), symmetric
        Per-feature Hessians ``H[i] = d^2 R_i/du^2``.

    """
    st = stage_terms(task, x0, u) if terms is None else terms
    d, T, q = st.c.shape
    n = st.A.shape[1]
    m = q - n
    cx, cu = st.c[:, :, :n], st.c[:, :, n:]
    Cxx, Cxu, Cuu = st.C[:, :, :n, :n], st.C[:, :, :n, n:], st.C[:, :, n:, n:]
    g = np.empty((d, T, m))
    Hd = np.empty((d, T, m, m))
    N = np.empty((d, T, n, m))
    p = np.zeros((d, n))
    P = np.zeros((d, n, n))
    for t in range(T - 1, -1, -1):
        A, B = st.A[t], st.B[t]
        g[:, t] = cu[:, t] + p @ B
        PB = P @ B
        Hd[:, t] = Cuu[:, t] + B.T @ PB
        N[:, t] = Cxu[:, t] + A.T @ PB
        p = cx[:, t] + p @ A
        P = Cxx[:, t] + A.T @ P @ A
    # state sensitivities S[t, s] = dx[t]/du[s] for s < t
    S = np.zeros((T, T, n, m))
    for t in range(1, T):
        S[t, :t - 1] = st.A[t - 1] @ S[t - 1, :t - 1]
        S[t, t - 1] = st.B[t - 1]
    # H[s, t] = S[t, s]^T N[t] for s < t  -> (d, s, m, t, m)
    H = np.einsum("tsnj,dtnk->dsjtk", S, N, optimize=True).reshape(d, T * m, T * m)
    H = H + H.transpose(0, 2, 1)        # the same sums as the 5-D transpose, 10x faster
    idx = np.arange(T)
    H.reshape(d, T, m, T, m)[:, idx, :, idx, :] = Hd.transpose(1, 0, 2, 3)
    return g.reshape(d, T * m), 0.5 * (H + H.transpose(0, 2, 1))


def reward_and_gradient(task: ContinuousTask, theta: np.ndarray, x0: np.ndarray,
                        u: np.ndarray) -> Tuple[float, np.ndarray]:
    """
    ``R(u) = theta^T Phi(u)`` and ``dR/du`` by one adjoint (backward) pass, O(T d n).

    ``a[T] = r_x(x[T], u[T-1])``, ``a[t] = r_x(x[t], u[t-1]) + A[t]^T a[t+1]``,
    ``dR/du[t] = B[t]^T a[t+1] + r_u(x[t+1], u[t])`` with ``r = theta^T phi``.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    theta : ndarray of shape (d,)
        Reward weights.
    x0 : ndarray of shape (n,)
        Start state(s).
    u : ndarray of shape (T, m)
        Action sequence(s).

    Returns
    -------
    value : float
    grad : ndarray of shape (T, m)

    """
    x0, u = _check_x0_u(task, x0, u)
    T = u.shape[0]
    xs = rollout(task, x0, u)
    phi, phi_x, phi_u, _ = _first_derivatives(task.features, xs[1:], u)
    r_x = np.einsum("i,tin->tn", theta, phi_x)
    r_u = np.einsum("i,tim->tm", theta, phi_u)
    value = float(phi.sum(axis=0) @ theta)
    if hasattr(task.dynamics, "rollout_matrices"):     # the adjoint pass is Gamma^T r_x
        _, Gam = task.dynamics.rollout_matrices(T)
        return value, (r_x.reshape(-1) @ Gam).reshape(u.shape) + r_u
    A, B = task.dynamics.jacobians(xs[:-1], u)
    grad = np.empty_like(u)
    a = r_x[T - 1]
    for t in range(T - 1, -1, -1):
        grad[t] = a @ B[t] + r_u[t]
        if t:
            a = r_x[t - 1] + a @ A[t]
    return value, grad


def _first_derivatives(features: Features, x: np.ndarray, u: np.ndarray) -> Derivatives:
    return features.derivatives(x, u, hessian=False)


def optimise_actions(task: ContinuousTask, theta: np.ndarray, x0: np.ndarray, T: int, *,
                     inits: Sequence[np.ndarray], u_max: float, tol: float = 1e-9,
                     max_iter: int = 500) -> Tuple[np.ndarray, float]:
    """
    Find a locally optimal action sequence under ``theta`` (best of several L-BFGS-B runs).

    Maximises ``R(u) = theta^T Phi(u)`` over ``|u[t, j]| <= u_max`` (bounds keep
    the problem bounded for any theta) from each initial sequence, with the
    adjoint gradient of :func:`reward_and_gradient`.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    theta : ndarray of shape (d,)
        Reward weights.
    x0 : ndarray of shape (n,)
        Start state(s).
    T : int
        Number of actions (horizon).
    inits : sequence of ndarray of shape (T, m)
        Initial action sequences (restarts); the same inits give the same result.
    u_max : float
        Action bound (> 0).
    tol : float
        ``gtol`` of L-BFGS-B (its ``ftol`` is ``1e-3 tol``).
    max_iter : int
        L-BFGS-B iteration cap per restart.

    Returns
    -------
    u : ndarray of shape (T, m)
        Action sequence(s).
    value : float
        ``R(u)`` under ``theta``.

    """
    import scipy.optimize

    theta = np.asarray(theta, dtype=np.float64)
    m = task.action_dim
    if not u_max > 0:
        raise ValueError(f"u_max must be > 0; got u_max={u_max!r}")
    if not inits:
        raise ValueError("inits must hold at least one initial action sequence")

    def negative(flat: np.ndarray) -> Tuple[float, np.ndarray]:
        value, grad = reward_and_gradient(task, theta, x0, flat.reshape(T, m))
        return -value, -grad.reshape(-1)

    best, best_value = None, -np.inf
    bounds = [(-u_max, u_max)] * (T * m)
    for init in inits:
        init = np.clip(np.asarray(init, dtype=np.float64).reshape(T * m), -u_max, u_max)
        res = scipy.optimize.minimize(negative, init, jac=True, method="L-BFGS-B",
                                      bounds=bounds,
                                      options={"gtol": tol, "ftol": 1e-3 * tol,
                                               "maxiter": max_iter})
        if -res.fun > best_value:
            best, best_value = res.x.reshape(T, m).copy(), float(-res.fun)
    assert best is not None
    return best, best_value


# ---------------------------------------------------------------------- #
# demonstrations
def validate_continuous_demos(task: ContinuousTask, demos: Sequence[ContinuousDemo], *,
                              atol: float = DEFAULT_ROLLOUT_ATOL,
                              rtol: float = DEFAULT_ROLLOUT_RTOL,
                              check_rollout: bool = True) -> List[ContinuousDemo]:
    """
    Check continuous demonstrations and return them as float64 copies.

    Parameters
    ----------
    task : ContinuousTask
        The continuous task (dynamics and features).
    demos : sequence of (states, actions)
        ``states`` of shape (T, n) (``x[0] .. x[T-1]``), ``actions`` of shape
        (T, m), T >= 1, all finite.
    check_rollout : bool
        Whether to check the states against the rollout of the actions.
    atol, rtol : float
        With ``check_rollout``, every ``x[t]`` must equal the rollout of the
        actions from ``x[0]`` within ``atol + rtol * |x[t]|`` (elementwise).

    Raises
    ------
    ValueError
        Naming the demo index and what is wrong (empty, shape, non-finite,
        rollout mismatch with the largest deviation).

    """
    if not isinstance(task, ContinuousTask):
        raise ValueError(f"task must be a ContinuousTask; got {type(task).__name__}")
    if isinstance(demos, tuple) and len(demos) == 2 and isinstance(demos[0], np.ndarray) \
            and demos[0].ndim == 2:
        raise ValueError("demos must be a sequence of (states, actions) pairs; got one pair")
    demos = list(demos)
    if not demos:
        raise ValueError("demos must hold at least one demonstration; got none")
    n, m = task.state_dim, task.action_dim
    out = []
    for k, demo in enumerate(demos):
        if not isinstance(demo, (tuple, list)) or len(demo) != 2:
            raise ValueError(f"demo {k} must be a (states, actions) pair; got {type(demo)}")
        try:
            xs = np.array(demo[0], dtype=np.float64)
            us = np.array(demo[1], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"demo {k}: states and actions must be numeric arrays") from None
        if us.ndim != 2 or us.shape[1] != m or us.shape[0] < 1:
            raise ValueError(f"demo {k}: actions must have shape (T, {m}) with T >= 1; got "
                             f"shape {us.shape}")
        T = us.shape[0]
        if xs.shape != (T, n):
            raise ValueError(f"demo {k}: states must have shape ({T}, {n}) (T, state_dim); "
                             f"got shape {xs.shape}")
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            raise ValueError(f"demo {k}: states and actions must be finite; got NaN or inf")
        if check_rollout and T > 1:
            roll = rollout(task, xs[0], us)[:T]
            dev = np.abs(roll - xs)
            if np.any(dev > atol + rtol * np.abs(xs)):
                raise ValueError(
                    f"demo {k}: states are not the rollout of its actions from x[0] "
                    f"(max deviation {dev.max():.3g} > atol {atol:g} + rtol {rtol:g} |x|)")
        out.append((xs, us))
    return out


def demos_from_arrays(x0s: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                      task: ContinuousTask) -> List[ContinuousDemo]:
    """Demonstrations ``(rollout[:T], u)`` from starts and action sequences."""
    return [(rollout(task, x0, u)[:-1], np.asarray(u, dtype=np.float64))
            for x0, u in zip(x0s, actions)]
