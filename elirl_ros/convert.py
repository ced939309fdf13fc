"""
Conversions between elirl_msgs messages and the engine's plain records.

Only attribute access is used, so these work on rclpy message objects, on the
rosbags message objects :func:`elirl_ros.bag.cdr.deserialize` returns, and on any
object with the same attributes -- no rclpy import here.

* :func:`task_spec_from_msg` / :func:`demo_from_msg` -- message -> engine input;
* :func:`fill_task_reward` -- engine output -> a TaskReward message (any object
  with the fields, e.g. ``elirl_msgs.msg.TaskReward()``);
* :func:`task_spec_to_dict` / :func:`demo_to_dict` -- records -> field dicts for
  :func:`elirl_ros.bag.cdr.serialize` (writing bags without ROS).
"""

from __future__ import annotations

from typing import Any, Dict

import numpy as np

from elirl_ros.engine import DemoRecord, KnowledgeBaseState, TaskReward, TaskSpec, TaskUpdate
from elirl_ros.engine.fits import FitRecord

__all__ = [
    'stamp_to_ns', 'ns_to_stamp', 'task_spec_from_msg', 'demo_from_msg',
    'fill_task_reward', 'fill_knowledge_base', 'task_spec_to_dict', 'demo_to_dict',
    'task_spec_from_mdp', 'fit_from_msg', 'fill_task_fit', 'fit_to_dict',
    'task_spec_from_continuous', 'demo_from_continuous',
]


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (sec, nanosec) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Dict[str, int]:
    """Integer nanoseconds -> ``{'sec', 'nanosec'}`` (nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return {'sec': sec, 'nanosec': nanosec}


def _header_ns(msg: Any) -> int:
    header = getattr(msg, 'header', None)
    if header is None or getattr(header, 'stamp', None) is None:
        return 0
    return stamp_to_ns(header.stamp)


def task_spec_from_msg(msg: Any) -> TaskSpec:
    """``elirl_msgs/TaskDescription`` -> :class:`TaskSpec` (header dropped)."""
    return TaskSpec(
        task_id=msg.task_id, kind=msg.kind, group_id=msg.group_id,
        num_states=msg.num_states, num_actions=msg.num_actions,
        feature_dim=msg.feature_dim, features=np.asarray(msg.features, dtype=np.float64),
        transition_rows=np.asarray(msg.transition_rows),
        transition_cols=np.asarray(msg.transition_cols),
        transition_probs=np.asarray(msg.transition_probs, dtype=np.float64),
        discount=msg.discount, horizon=msg.horizon,
        state_dim=msg.state_dim, action_dim=msg.action_dim, dynamics=msg.dynamics,
        dynamics_params=np.asarray(msg.dynamics_params, dtype=np.float64),
        feature_family=msg.feature_family,
        feature_params=np.asarray(msg.feature_params, dtype=np.float64),
        feature_names=tuple(getattr(msg, 'feature_names', None) or ()))


def demo_from_msg(msg: Any) -> DemoRecord:
    """``elirl_msgs/Demonstration`` -> :class:`DemoRecord` (stamp kept, not used)."""
    return DemoRecord(
        task_id=msg.task_id, kind=msg.kind,
        states=np.asarray(msg.states), actions=np.asarray(msg.actions),
        state_dim=msg.state_dim, action_dim=msg.action_dim,
        state_sequence=np.asarray(msg.state_sequence, dtype=np.float64),
        action_sequence=np.asarray(msg.action_sequence, dtype=np.float64),
        stamp_ns=_header_ns(msg))


def _set_stamp(msg: Any, stamp_ns: int) -> Any:
    """Set ``msg.header.stamp`` from ``stamp_ns`` when both exist; return ``msg``."""
    if stamp_ns and getattr(msg, 'header', None) is not None:
        st = ns_to_stamp(stamp_ns)
        msg.header.stamp.sec = st['sec']
        msg.header.stamp.nanosec = st['nanosec']
    return msg


def fill_task_reward(msg: Any, reward, stamp_ns: int = 0) -> Any:
    """
    Copy a :class:`TaskReward` / :class:`TaskUpdate` into a TaskReward message.

    Sets ``task_id, group_id, theta, code, alpha, num_demonstrations, version,
    converged, nll`` and, when ``stamp_ns`` is given and ``msg.header.stamp``
    exists, the stamp. Sequences are set as lists of Python floats (what rclpy
    accepts). Returns ``msg``.
    """
    if not isinstance(reward, (TaskReward, TaskUpdate)):
        raise TypeError(f'reward must be a TaskReward or TaskUpdate; got {type(reward).__name__}')
    msg.task_id = reward.task_id
    msg.group_id = reward.group_id
    msg.theta = [float(x) for x in reward.theta]
    msg.code = [float(x) for x in reward.s]
    msg.alpha = [float(x) for x in reward.alpha]
    msg.num_demonstrations = int(reward.n_demos)
    msg.version = int(reward.version)
    msg.converged = bool(reward.converged)
    msg.nll = float(reward.nll)
    return _set_stamp(msg, stamp_ns)


def fill_knowledge_base(msg: Any, kb: KnowledgeBaseState, stamp_ns: int = 0) -> Any:
    """
    Copy a :class:`KnowledgeBaseState` into a KnowledgeBase message (returns ``msg``).

    Sets ``rows, cols, basis`` (L row-major), ``task_ids``, ``codes`` (row-major),
    ``num_tasks_trained`` and ``version``; ``projections`` gets one
    ``elirl_msgs/GroupProjection`` (``group_id``, ``rows`` = d_g, ``cols`` = d,
    ``data`` row-major) per cross-domain group, and is left as is (empty) for one
    domain.
    """
    if not isinstance(kb, KnowledgeBaseState):
        raise TypeError(f'kb must be a KnowledgeBaseState; got {type(kb).__name__}')
    msg.rows, msg.cols = int(kb.L.shape[0]), int(kb.L.shape[1])
    msg.basis = [float(x) for x in np.ascontiguousarray(kb.L).reshape(-1)]
    msg.task_ids = list(kb.task_ids)
    msg.codes = [float(x) for x in np.ascontiguousarray(kb.codes).reshape(-1)]
    msg.num_tasks_trained = int(kb.n_tasks_trained)
    msg.version = int(kb.version)
    if kb.projections:
        from elirl_msgs.msg import GroupProjection
        out = []
        for group_id, psi in kb.projections:
            psi = np.ascontiguousarray(psi, dtype=np.float64)
            out.append(GroupProjection(group_id=str(group_id), rows=int(psi.shape[0]),
                                       cols=int(psi.shape[1]),
                                       data=[float(x) for x in psi.reshape(-1)]))
        msg.projections = out
    return _set_stamp(msg, stamp_ns)


def task_spec_to_dict(spec: TaskSpec, stamp_ns: int = 0, frame_id: str = '') -> Dict[str, Any]:
    """:class:`TaskSpec` -> field dict of ``elirl_msgs/TaskDescription``."""
    return {
        'header': {'stamp': ns_to_stamp(stamp_ns), 'frame_id': frame_id},
        'task_id': spec.task_id, 'group_id': spec.group_id, 'kind': spec.kind,
        'num_states': spec.num_states, 'num_actions': spec.num_actions,
        'feature_dim': spec.feature_dim, 'features': spec.features,
        'transition_rows': spec.transition_rows, 'transition_cols': spec.transition_cols,
        'transition_probs': spec.transition_probs, 'discount': spec.discount,
        'horizon': spec.horizon, 'state_dim': spec.state_dim, 'action_dim': spec.action_dim,
        'dynamics': spec.dynamics, 'dynamics_params': spec.dynamics_params,
        'feature_family': spec.feature_family, 'feature_params': spec.feature_params,
        # grid geometry: not part of the engine's TaskSpec; 0 = not a grid (see
        # TaskDescription.msg); the generator sets it for grid domains
        'grid_width': 0, 'grid_height': 0, 'grid_resolution': 0.0, 'grid_origin_x': 0.0,
        'grid_origin_y': 0.0, 'feature_names': list(spec.feature_names),
    }


def demo_to_dict(demo: DemoRecord, frame_id: str = '') -> Dict[str, Any]:
    """:class:`DemoRecord` -> field dict of ``elirl_msgs/Demonstration``."""
    return {
        'header': {'stamp': ns_to_stamp(demo.stamp_ns), 'frame_id': frame_id},
        'task_id': demo.task_id, 'kind': demo.kind,
        'states': demo.states, 'actions': demo.actions,
        'state_dim': demo.state_dim, 'action_dim': demo.action_dim,
        'state_sequence': demo.state_sequence, 'action_sequence': demo.action_sequence,
    }


def task_spec_from_mdp(task_id: str, mdp, group_id: str = '') -> TaskSpec:
    """
    Describe a :class:`elirl_ros.core.mdp.TabularMDP` as a discrete :class:`TaskSpec`.

    Transitions are taken from the CSR matrix (row ``s*A + a``, col ``s'``) in
    CSR order; features row-major.
    """
    P = mdp.P.tocoo()
    order = np.lexsort((P.col, P.row))
    return TaskSpec(
        task_id=task_id, group_id=group_id, kind=0,
        num_states=mdp.n_states, num_actions=mdp.n_actions, feature_dim=mdp.n_features,
        features=np.ascontiguousarray(mdp.features).reshape(-1),
        transition_rows=P.row[order], transition_cols=P.col[order],
        transition_probs=P.data[order],
        discount=mdp.discount or 0.0, horizon=mdp.horizon or 0)


def fit_from_msg(msg: Any) -> FitRecord:
    """``elirl_msgs/TaskFit`` -> :class:`FitRecord` (stamp kept, not used)."""
    return FitRecord(
        task_id=msg.task_id, group_id=msg.group_id, base_learner=msg.base_learner,
        alpha=np.asarray(msg.alpha, dtype=np.float64),
        hessian=np.asarray(msg.hessian, dtype=np.float64),
        n_demos=msg.num_demonstrations, nll=msg.nll, converged=msg.converged,
        fitter_id=msg.fitter_id, task_digest=msg.task_digest, stamp_ns=_header_ns(msg))


def fill_task_fit(msg: Any, fit: FitRecord, stamp_ns: int = 0) -> Any:
    """Copy a :class:`FitRecord` into a TaskFit message (returns ``msg``)."""
    if not isinstance(fit, FitRecord):
        raise TypeError(f'fit must be a FitRecord; got {type(fit).__name__}')
    msg.task_id = fit.task_id
    msg.group_id = fit.group_id
    msg.base_learner = fit.base_learner
    msg.alpha = [float(x) for x in fit.alpha]
    msg.hessian = [float(x) for x in fit.hessian]
    msg.num_demonstrations = int(fit.n_demos)
    msg.nll = float(fit.nll)
    msg.converged = bool(fit.converged)
    msg.fitter_id = fit.fitter_id
    msg.task_digest = fit.task_digest
    return _set_stamp(msg, stamp_ns or fit.stamp_ns)


def fit_to_dict(fit: FitRecord, frame_id: str = '') -> Dict[str, Any]:
    """:class:`FitRecord` -> field dict of ``elirl_msgs/TaskFit``."""
    return {
        'header': {'stamp': ns_to_stamp(fit.stamp_ns), 'frame_id': frame_id},
        'task_id': fit.task_id, 'group_id': fit.group_id, 'base_learner': fit.base_learner,
        'alpha': fit.alpha, 'hessian': fit.hessian, 'num_demonstrations': fit.n_demos,
        'nll': fit.nll, 'converged': fit.converged, 'fitter_id': fit.fitter_id,
        'task_digest': fit.task_digest,
    }


def task_spec_from_continuous(task_id: str, task, group_id: str = '') -> TaskSpec:
    """
    Describe a :class:`elirl_ros.core.continuous.ContinuousTask` as a continuous TaskSpec.

    ``state_dim``, ``action_dim`` and ``feature_dim`` are the task's; the family
    names and parameter vectors are those it was built from.
    """
    return TaskSpec(
        task_id=task_id, group_id=group_id, kind=1, feature_dim=task.n_features,
        state_dim=task.state_dim, action_dim=task.action_dim,
        dynamics=task.dynamics.name, dynamics_params=np.asarray(task.dynamics.params),
        feature_family=task.features.family,
        feature_params=np.concatenate([c.params for c in task.features.components]))


def demo_from_continuous(task_id: str, states: np.ndarray, actions: np.ndarray,
                         stamp_ns: int = 0) -> DemoRecord:
    """Make a continuous :class:`DemoRecord` from ``states`` (T, n) and ``actions`` (T, m)."""
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    return DemoRecord(task_id=task_id, kind=1, state_dim=states.shape[1],
                      action_dim=actions.shape[1], state_sequence=states.reshape(-1),
                      action_sequence=actions.reshape(-1), stamp_ns=stamp_ns)
