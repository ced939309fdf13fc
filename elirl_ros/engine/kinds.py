"""
The task-kind seam: everything the engine does that depends on what a task IS.

A task kind (the ``kind`` field of :class:`~elirl_ros.engine.records.TaskSpec`
and :class:`~elirl_ros.engine.records.DemoRecord`, the message constants
``KIND_DISCRETE`` / ``KIND_CONTINUOUS``) is one :class:`TaskKind` object that

* builds the task model from a description (:meth:`TaskKind.build_model`),
* checks a demonstration against that model (:meth:`TaskKind.validate_demo`),
* makes the base learner from the engine's config (:meth:`TaskKind.make_learner`),
* computes the per-state rewards of a theta, if the kind has states to list
  (:meth:`TaskKind.state_rewards`), and
* packs / unpacks a task's stored demonstrations for the knowledge base
  (:meth:`TaskKind.pack_demos`, :meth:`TaskKind.unpack_demos`).

The loop (:mod:`elirl_ros.engine.loop`) looks kinds up in one registry
(:func:`register_kind`, :func:`find_kind`) and never tests a kind itself, so a
new kind is one class here plus one :func:`register_kind` call. A kind that is
not registered is rejected as ``unsupported_kind`` with
:func:`unsupported_message`. Registered: :class:`DiscreteKind` (tabular MDPs,
MaxEnt IRL, spec 3) and :class:`ContinuousKind` (deterministic continuous
dynamics, AME-IRL, spec 4).
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.core.base import BaseLearner
from elirl_ros.engine.records import (
    KIND_CONTINUOUS, KIND_DISCRETE, DemoRecord, DemoRejected, EngineConfig, TaskSpec,
)

if TYPE_CHECKING:  # pragma: no cover - types only
    from elirl_ros.core.mdp import TabularMDP

__all__ = ['Demo', 'TaskKind', 'DiscreteKind', 'ContinuousKind', 'CONTINUOUS_HESSIAN',
           'register_kind', 'find_kind', 'registered_kinds', 'unsupported_message']

#: A validated demonstration as the base learner takes it: (states, actions).
#: Discrete kinds: int64 arrays of shape (T,).
Demo = Tuple[np.ndarray, np.ndarray]


class TaskKind(abc.ABC):
    """
    One kind of task: its model, its demonstrations, its base learner.

    ``code`` is the value of ``TaskSpec.kind`` / ``DemoRecord.kind`` it serves;
    ``name`` a word for messages.
    """

    code: int
    name: str

    @abc.abstractmethod
    def build_model(self, spec: TaskSpec) -> Any:
        """
        Build the task model (what the base learner fits) from a description.

        Raises
        ------
        ValueError
            If the description is invalid; the message says which field and why
            (the engine rejects the task as ``invalid_task`` with it).

        """

    @abc.abstractmethod
    def validate_demo(self, model: Any, demo: DemoRecord) -> Demo:
        """
        Check one demonstration against ``model`` and return it canonically.

        Raises
        ------
        DemoRejected
            With reason ``'invalid_demo'`` and a message naming the bad value.

        """

    @abc.abstractmethod
    def make_learner(self, config: EngineConfig) -> BaseLearner:
        """Return the base learner for this kind, built from ``config``."""

    def learner_name(self, learner: BaseLearner) -> str:
        """Name the base learner that fits this kind's tasks (``TaskReward.base_learner``)."""
        hessian = getattr(learner, 'hessian', None)
        name = type(learner).__name__
        return f'{name}(hessian={hessian})' if isinstance(hessian, str) else name

    @abc.abstractmethod
    def state_rewards(self, model: Any, theta: np.ndarray) -> Optional[np.ndarray]:
        """Rewards of every state for ``theta`` (d,), or None if the kind has no state list."""

    @abc.abstractmethod
    def pack_demos(self, demos: Sequence[Demo]) -> Dict[str, np.ndarray]:
        """Pack a task's demonstrations into named numeric arrays (for the store)."""

    @abc.abstractmethod
    def unpack_demos(self, arrays: Mapping[str, np.ndarray]) -> List[Demo]:
        """Invert :meth:`pack_demos`."""


class DiscreteKind(TaskKind):
    """
    Tabular MDPs (``kind == KIND_DISCRETE``) with the MaxEnt IRL base learner (spec 3).

    The model is a :class:`~elirl_ros.core.mdp.TabularMDP` built from the sparse
    transition triples and the (S, d) feature matrix; a demonstration is a pair
    of int64 arrays ``(states, actions)`` of shape (T,).
    """

    code = KIND_DISCRETE
    name = 'discrete'

    def build_model(self, spec: TaskSpec) -> 'TabularMDP':
        """Build the :class:`~elirl_ros.core.mdp.TabularMDP` of a discrete task."""
        from elirl_ros.core.mdp import TabularMDP
        S, A, d = spec.num_states, spec.num_actions, spec.feature_dim
        if S < 1 or A < 1 or d < 1:
            raise ValueError(
                f'num_states, num_actions and feature_dim must be >= 1; got '
                f'{S}, {A} and {d}')
        if spec.features.size != S * d:
            raise ValueError(
                f'features must have num_states * feature_dim = {S} * {d} = {S * d} '
                f'entries; got {spec.features.size}')
        if not np.all(np.isfinite(spec.features)):
            raise ValueError('features must be finite; got NaN or inf')
        if not np.all(np.isfinite(spec.transition_probs)):
            raise ValueError('transition_probs must be finite; got NaN or inf')
        has_discount = spec.discount != 0.0
        has_horizon = spec.horizon != 0
        if has_discount == has_horizon:
            raise ValueError(
                'exactly one of discount (0 < discount < 1) and horizon (>= 1) must be set; '
                f'got discount={spec.discount!r}, horizon={spec.horizon!r}')
        return TabularMDP.from_triples(
            S, A, spec.transition_rows, spec.transition_cols, spec.transition_probs,
            spec.features.reshape(S, d),
            discount=spec.discount if has_discount else None,
            horizon=spec.horizon if has_horizon else None)

    def validate_demo(self, model: Any, demo: DemoRecord) -> Demo:
        """Check ``demo.states`` / ``demo.actions`` against the MDP (indices, lengths)."""
        from elirl_ros.core.mdp import validate_demos
        try:
            ((states, actions),) = validate_demos(model, [(demo.states, demo.actions)])
        except ValueError as exc:
            msg = str(exc).replace('demo 0: ', '').replace('demo 0 ', 'demonstration ')
            raise DemoRejected('invalid_demo',
                               f'demonstration for {demo.task_id!r}: {msg}') from None
        return states, actions

    def make_learner(self, config: EngineConfig) -> BaseLearner:
        """Return ``MaxEntIRL`` with the config's Hessian, prior, tolerances and seed."""
        from elirl_ros.core.maxent import MaxEntIRL
        kwargs: Dict[str, Any] = dict(
            hessian=config.hessian, l2=config.l2, tol=config.tol, max_iter=config.max_iter,
            n_sampled=config.n_sampled, seed=config.seed)
        if config.vi_tol is not None:
            kwargs['vi_tol'] = config.vi_tol
        learner: BaseLearner = MaxEntIRL(**kwargs)
        return learner

    def state_rewards(self, model: Any, theta: np.ndarray) -> Optional[np.ndarray]:
        """Return ``F theta``, shape (S,) (the reward is linear in the state features)."""
        rewards: np.ndarray = model.features @ theta
        return rewards

    def pack_demos(self, demos: Sequence[Demo]) -> Dict[str, np.ndarray]:
        """Concatenate the demos: ``demo_lengths`` (n,), ``demo_states``/``demo_actions``."""
        empty = np.zeros(0, np.int64)
        return {
            'demo_lengths': np.array([len(s) for s, _ in demos], dtype=np.int64),
            'demo_states': np.concatenate([s for s, _ in demos]) if demos else empty,
            'demo_actions': np.concatenate([a for _, a in demos]) if demos else empty,
        }

    def unpack_demos(self, arrays: Mapping[str, np.ndarray]) -> List[Demo]:
        """Split the concatenated arrays of :meth:`pack_demos` back into demonstrations."""
        lengths = arrays['demo_lengths']
        bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        st, ac = arrays['demo_states'], arrays['demo_actions']
        return [(st[a:b].copy(), ac[a:b].copy()) for a, b in zip(bounds[:-1], bounds[1:])]


#: The Hessian the continuous kind's AME-IRL hands ELIRL (the continuous default;
#: see :class:`elirl_ros.core.ameirl.AMEIRL` and ``results/navigation/``).
CONTINUOUS_HESSIAN = 'covariance'


class ContinuousKind(TaskKind):
    """
    Deterministic continuous tasks (``kind == KIND_CONTINUOUS``) with AME-IRL (spec 4).

    The model is a :class:`~elirl_ros.core.continuous.ContinuousTask` built from
    ``dynamics`` / ``dynamics_params`` and ``feature_family`` / ``feature_params``;
    the description's ``state_dim`` / ``action_dim`` must be the dynamics
    family's and its ``feature_dim`` the feature family's ``d`` (so the engine's
    group and L-row checks see the true feature dimension). A demonstration is
    ``(states (T, n), actions (T, m))`` from the flat ``state_sequence`` /
    ``action_sequence``; its states must be the rollout of its actions from
    ``x[0]`` within ``|x[t] - f^t(x[0], u)| <= ROLLOUT_ATOL + ROLLOUT_RTOL |x[t]|``
    elementwise (else ``rollout_mismatch``); any other problem (dimensions, sizes,
    empty, NaN/inf) is ``invalid_demo``. The base learner is
    :class:`~elirl_ros.core.ameirl.AMEIRL` with :data:`CONTINUOUS_HESSIAN`, the
    config's ``l2``, ``max_iter`` and ``seed`` (its own tolerance).
    """

    code = KIND_CONTINUOUS
    name = 'continuous'
    #: Tolerances of the rollout check (same units as the states).
    ROLLOUT_ATOL = 1e-6
    ROLLOUT_RTOL = 1e-6

    def build_model(self, spec: TaskSpec) -> Any:
        """Build the :class:`~elirl_ros.core.continuous.ContinuousTask` of a continuous task."""
        from elirl_ros.core.continuous import make_task
        task = make_task(spec.dynamics, spec.dynamics_params, spec.feature_family,
                         spec.feature_params, state_dim=spec.state_dim,
                         action_dim=spec.action_dim)
        if spec.feature_dim != task.n_features:
            raise ValueError(
                f'feature_dim must be the number of features of feature_family '
                f'{spec.feature_family!r} ({task.n_features}); got {spec.feature_dim}')
        return task

    def validate_demo(self, model: Any, demo: DemoRecord) -> Demo:
        """Check dimensions, sizes, finiteness and the rollout of a continuous demo."""
        from elirl_ros.core.continuous import rollout
        n, m, tid = model.state_dim, model.action_dim, demo.task_id

        def reject(reason: str, text: str) -> DemoRejected:
            return DemoRejected(reason, f'demonstration for {tid!r}: {text}')

        if demo.state_dim != n or demo.action_dim != m:
            raise reject('invalid_demo', f'state_dim, action_dim must be {n}, {m} (the '
                                         f'task\'s); got {demo.state_dim}, {demo.action_dim}')
        xs, us = demo.state_sequence, demo.action_sequence
        if us.size == 0:
            raise reject('invalid_demo', 'action_sequence is empty (T >= 1 needed)')
        if us.size % m or xs.size != (us.size // m) * n:
            raise reject('invalid_demo',
                         f'state_sequence and action_sequence must have T * {n} and T * {m} '
                         f'entries; got {xs.size} and {us.size}')
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            raise reject('invalid_demo', 'state_sequence and action_sequence must be finite; '
                                         'got NaN or inf')
        T = us.size // m
        states, actions = xs.reshape(T, n).copy(), us.reshape(T, m).copy()
        roll = rollout(model, states[0], actions)[:T]
        dev = np.abs(roll - states)
        if np.any(dev > self.ROLLOUT_ATOL + self.ROLLOUT_RTOL * np.abs(states)):
            t = int(np.argmax(dev.max(axis=1)))
            raise reject('rollout_mismatch',
                         f'state_sequence is not the rollout of action_sequence from x[0] under '
                         f'{model.dynamics.name} (max deviation {dev.max():.3g} at t={t} > '
                         f'{self.ROLLOUT_ATOL:g} + {self.ROLLOUT_RTOL:g} |x|)')
        return states, actions

    def make_learner(self, config: EngineConfig) -> BaseLearner:
        """Return ``AMEIRL`` with :data:`CONTINUOUS_HESSIAN` and the config's l2, cap, seed."""
        from elirl_ros.core.ameirl import AMEIRL
        learner: BaseLearner = AMEIRL(CONTINUOUS_HESSIAN, l2=config.l2,
                                      max_iter=config.max_iter, seed=config.seed)
        return learner

    def state_rewards(self, model: Any, theta: np.ndarray) -> Optional[np.ndarray]:
        """Return None: a continuous task has no state list."""
        return None

    def pack_demos(self, demos: Sequence[Demo]) -> Dict[str, np.ndarray]:
        """Concatenate: ``demo_lengths`` (n,), flat ``demo_states`` / ``demo_actions``, dims."""
        dims = (demos[0][0].shape[1], demos[0][1].shape[1]) if demos else (0, 0)
        empty = np.zeros(0, np.float64)
        return {
            'demo_lengths': np.array([len(a) for _, a in demos], dtype=np.int64),
            'demo_dims': np.array(dims, dtype=np.int64),
            'demo_states': np.concatenate([s.reshape(-1) for s, _ in demos]) if demos else empty,
            'demo_actions': np.concatenate([a.reshape(-1) for _, a in demos]) if demos else empty,
        }

    def unpack_demos(self, arrays: Mapping[str, np.ndarray]) -> List[Demo]:
        """Invert :meth:`pack_demos`."""
        lengths = arrays['demo_lengths']
        n, m = (int(v) for v in arrays['demo_dims'])
        bounds = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        st = arrays['demo_states'].reshape(-1, n) if n else arrays['demo_states']
        ac = arrays['demo_actions'].reshape(-1, m) if m else arrays['demo_actions']
        return [(st[a:b].copy(), ac[a:b].copy()) for a, b in zip(bounds[:-1], bounds[1:])]


_REGISTRY: Dict[int, TaskKind] = {}


def register_kind(kind: TaskKind) -> TaskKind:
    """
    Make the engine accept tasks of ``kind.code`` (replacing a kind of that code).

    Returns ``kind`` (so a module can register at import time).
    """
    if not isinstance(kind, TaskKind):
        raise ValueError(f'kind must be a TaskKind; got {type(kind).__name__}')
    _REGISTRY[int(kind.code)] = kind
    return kind


def find_kind(code: int) -> Optional[TaskKind]:
    """Return the registered kind for ``TaskSpec.kind == code``, or None."""
    return _REGISTRY.get(int(code))


def registered_kinds() -> Tuple[int, ...]:
    """Codes of the registered kinds, ascending."""
    return tuple(sorted(_REGISTRY))


def unsupported_message(task_id: str, code: int) -> str:
    """Say why a task of an unregistered kind is rejected (``unsupported_kind``)."""
    if code == KIND_CONTINUOUS and find_kind(code) is None:
        return f'task {task_id!r} is continuous (kind=1): no continuous kind is registered'
    return f'task {task_id!r} has kind={code}; expected 0 (discrete) or 1 (continuous)'


register_kind(DiscreteKind())
register_kind(ContinuousKind())
