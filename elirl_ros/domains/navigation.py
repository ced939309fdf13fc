"""
Continuous navigation (spec 6.4): tasks sharing bumps and dynamics, latent weights.

Every task has the same dynamics (a 2-D point mass, or a unicycle) and the same
features: ``grid x grid`` Gaussian bumps of the position on a regular grid over
``[-extent, extent]^2`` plus a quadratic control cost (``d = grid^2 + 1``).
Tasks differ only in their weights, drawn from a sparse latent basis:
``theta_t = L* s*_t`` where ``L*``'s column 0 is the control cost (weight
``control_weight``, every task uses it with code 1, so every true reward
penalises effort) and each other column puts weights ``±U(1, 3)`` on
``bumps_per_column`` random bumps; a task uses 1 or 2 of those columns with
codes ``U(0.5, 1.5)``.

Demonstrations are locally optimal action sequences of length ``horizon``
under the true reward from random starts (position uniform on the square,
zero velocity / random heading): the best of ``n_restarts`` L-BFGS-B runs
(:func:`elirl_ros.core.continuous.optimise_actions`, one from zeros, the others
from small random sequences), then optionally perturbed by Gaussian noise of
standard deviation ``noise`` on every action (a person's imperfect
demonstration); states are the rollout of the (perturbed) actions, so they are
consistent with the dynamics.  Held-out evaluation starts come from a separate
stream of the same seed.
"""

from __future__ import annotations

import dataclasses
from typing import List, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.continuous import (ContinuousTask, make_task, optimise_actions, rollout)

__all__ = [
    "NavigationConfig",
    "NavigationTask",
    "navigation_basis",
    "navigation_tasks",
    "restart_inits",
    "random_starts",
]


@dataclasses.dataclass(frozen=True)
class NavigationConfig:
    """
    Parameters of the navigation domain (module docstring).

    Attributes
    ----------
    dynamics : {"point_mass", "unicycle"}
    dt : float
        Time step (s).
    damping : float
        Point-mass velocity damping (1/s); unused by the unicycle.
    grid : int
        Bumps per side (``grid^2`` bumps).
    extent : float
        Half side of the square holding the bump centres and the starts.
    width : float
        Bump width (same unit as positions).
    horizon : int
        Demonstration length T.
    k : int
        Columns of the true basis ``L*`` (control column included).
    bumps_per_column : int
    control_weight : float
        Weight of the control-cost feature in every true reward.
    n_demos : int
        Demonstrations per task.
    noise : float
        Std of the Gaussian perturbation of demonstrated actions (0: exactly optimal).
    n_restarts : int
        Optimiser restarts (demonstrations and evaluation).
    u_max : float
        Action bound of the optimiser.
    n_eval_starts : int
        Held-out starts per task for the continuous EVD.

    """

    dynamics: str = "point_mass"
    dt: float = 0.1
    damping: float = 0.5
    grid: int = 4
    extent: float = 1.0
    width: float = 0.35
    horizon: int = 30
    k: int = 4
    bumps_per_column: int = 3
    control_weight: float = 0.2
    n_demos: int = 4
    noise: float = 0.0
    n_restarts: int = 3
    u_max: float = 6.0
    n_eval_starts: int = 4

    def __post_init__(self):
        if self.dynamics not in ("point_mass", "unicycle"):
            raise ValueError(f"dynamics must be 'point_mass' or 'unicycle'; got "
                             f"{self.dynamics!r}")
        for name in ("grid", "horizon", "k", "bumps_per_column", "n_demos", "n_restarts",
                     "n_eval_starts"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)!r}")
        if self.k < 2:
            raise ValueError(f"k must be >= 2 (control column + one bump column); got {self.k}")
        if self.bumps_per_column > self.grid ** 2:
            raise ValueError(f"bumps_per_column must be <= grid^2 = {self.grid ** 2}; got "
                             f"{self.bumps_per_column}")
        for name in ("dt", "extent", "width", "control_weight", "u_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0; got {getattr(self, name)!r}")
        if not self.noise >= 0 or not self.damping >= 0:
            raise ValueError(f"noise and damping must be >= 0; got noise={self.noise!r}, "
                             f"damping={self.damping!r}")

    @property
    def dynamics_params(self) -> Tuple[float, ...]:
        """The ``TaskDescription.dynamics_params`` of the dynamics."""
        return (self.dt, self.damping) if self.dynamics == "point_mass" else (self.dt,)

    @property
    def feature_family(self) -> str:
        """The ``TaskDescription.feature_family``."""
        return "gaussian_bumps+control_cost"

    @property
    def feature_params(self) -> np.ndarray:
        """The ``TaskDescription.feature_params``: ``[m, centres, widths]``."""
        lin = np.linspace(-self.extent, self.extent, self.grid)
        cx, cy = np.meshgrid(lin, lin, indexing="xy")
        centres = np.stack([cx.ravel(), cy.ravel()], axis=1)
        m = centres.shape[0]
        return np.concatenate([[m], centres.ravel(), np.full(m, self.width)])

    @property
    def n_features(self) -> int:
        """``d = grid^2 + 1``."""
        return self.grid ** 2 + 1

    def make_task(self) -> ContinuousTask:
        """Build the (shared) continuous task model."""
        return make_task(self.dynamics, self.dynamics_params, self.feature_family,
                         self.feature_params)


@dataclasses.dataclass(frozen=True, eq=False)
class NavigationTask:
    """
    One navigation task (immutable record).

    Attributes
    ----------
    task_id : str
    task : ContinuousTask
        The continuous task (dynamics and features).
    theta_true : ndarray of shape (d,)
    s_true : ndarray of shape (k,)
    demos : tuple of (states (T, n), actions (T, m))
    eval_starts : ndarray of shape (n_eval_starts, n)
    config : NavigationConfig
        Domain parameters.

    """

    task_id: str
    task: ContinuousTask
    theta_true: np.ndarray
    s_true: np.ndarray
    demos: tuple
    eval_starts: np.ndarray
    config: NavigationConfig

    def __post_init__(self):
        for name in ("theta_true", "s_true", "eval_starts"):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.theta_true.shape != (self.task.n_features,):
            raise ValueError(f"theta_true must have shape ({self.task.n_features},); got "
                             f"{self.theta_true.shape}")
        demos = []
        for xs, us in self.demos:
            xs, us = np.array(xs, dtype=np.float64), np.array(us, dtype=np.float64)
            xs.setflags(write=False)
            us.setflags(write=False)
            demos.append((xs, us))
        object.__setattr__(self, "demos", tuple(demos))


def navigation_basis(config: NavigationConfig, rng: np.random.Generator) -> np.ndarray:
    """
    Draw the true sparse basis ``L*`` of shape (d, k) (module docstring).

    Parameters
    ----------
    config : NavigationConfig
        Domain parameters.
    rng : numpy.random.Generator
        Random generator.

    Returns
    -------
    ndarray of shape (grid^2 + 1, k)

    """
    nb = config.grid ** 2
    L = np.zeros((nb + 1, config.k))
    L[nb, 0] = config.control_weight
    for j in range(1, config.k):
        idx = rng.choice(nb, size=config.bumps_per_column, replace=False)
        L[idx, j] = rng.choice([-1.0, 1.0], size=idx.size) * rng.uniform(1.0, 3.0, idx.size)
    return L


def random_starts(config: NavigationConfig, rng: np.random.Generator, n: int) -> np.ndarray:
    """
    ``n`` start states: position uniform on the square, zero velocity / random heading.

    Returns
    -------
    ndarray of shape (n, state_dim)

    """
    pos = rng.uniform(-config.extent, config.extent, size=(n, 2))
    if config.dynamics == "point_mass":
        return np.concatenate([pos, np.zeros((n, 2))], axis=1)
    return np.concatenate([pos, rng.uniform(-np.pi, np.pi, size=(n, 1))], axis=1)


def restart_inits(config: NavigationConfig, seed: int, action_dim: int = 2) -> List[np.ndarray]:
    """
    Make the optimiser's initial sequences: zeros plus ``n_restarts - 1`` random ones.

    Deterministic in ``seed``, so the learned and the true reward are planned
    from the same initialisations.
    """
    rng = np.random.default_rng(seed)
    inits = [np.zeros((config.horizon, action_dim))]
    for _ in range(config.n_restarts - 1):
        inits.append(0.5 * rng.standard_normal((config.horizon, action_dim)))
    return inits


def navigation_tasks(n_tasks: int, config: Optional[NavigationConfig] = None, *,
                     seed: int = 0, basis: Optional[np.ndarray] = None
                     ) -> Tuple[List[NavigationTask], np.ndarray]:
    """
    Generate navigation tasks with demonstrations (deterministic in ``seed``).

    Parameters
    ----------
    n_tasks : int
        Number of tasks (>= 1).
    config : NavigationConfig, optional
        Domain parameters.
    seed : int
        Root seed of every random stream.
    basis : ndarray of shape (d, k), optional
        ``L*`` (default drawn by :func:`navigation_basis` from ``seed``).

    Returns
    -------
    tasks : list of NavigationTask
    basis : ndarray of shape (d, k)

    """
    config = NavigationConfig() if config is None else config
    if int(n_tasks) < 1:
        raise ValueError(f"n_tasks must be >= 1; got {n_tasks!r}")
    root = np.random.SeedSequence(seed)
    basis_ss, task_ss = root.spawn(2)
    L = navigation_basis(config, np.random.default_rng(basis_ss)) if basis is None \
        else np.asarray(basis, dtype=np.float64)
    if L.shape != (config.n_features, config.k):
        raise ValueError(f"basis must have shape ({config.n_features}, {config.k}); got "
                         f"{L.shape}")
    task = config.make_task()
    m = task.action_dim
    tasks = []
    for t, ss in enumerate(task_ss.spawn(int(n_tasks))):
        code_ss, start_ss, noise_ss, eval_ss, init_ss = ss.spawn(5)
        rng = np.random.default_rng(code_ss)
        s = np.zeros(config.k)
        s[0] = 1.0
        used = rng.choice(np.arange(1, config.k), size=min(config.k - 1, int(rng.integers(1, 3))),
                          replace=False)
        s[used] = rng.uniform(0.5, 1.5, size=used.size)
        theta = L @ s
        starts = random_starts(config, np.random.default_rng(start_ss), config.n_demos)
        noise_rng = np.random.default_rng(noise_ss)
        init_seed = int(np.random.default_rng(init_ss).integers(2 ** 31))
        demos = []
        for x0 in starts:
            u, _ = optimise_actions(task, theta, x0, config.horizon,
                                    inits=restart_inits(config, init_seed, m),
                                    u_max=config.u_max)
            if config.noise > 0:
                u = u + config.noise * noise_rng.standard_normal(u.shape)
            demos.append((rollout(task, x0, u)[:-1], u))
        eval_starts = random_starts(config, np.random.default_rng(eval_ss),
                                    config.n_eval_starts)
        tasks.append(NavigationTask(task_id=f"nav{t:03d}", task=task, theta_true=theta,
                                    s_true=s, demos=tuple(demos), eval_starts=eval_starts,
                                    config=config))
    return tasks, L


def demo_rewards(tasks: Sequence[NavigationTask]) -> np.ndarray:
    """Return every demonstration's true return ``theta_true^T Phi``, (n_tasks, n_demos)."""
    from elirl_ros.core.continuous import feature_counts
    return np.array([[t.theta_true @ feature_counts(t.task, xs[0], us) for xs, us in t.demos]
                     for t in tasks])
