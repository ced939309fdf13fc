"""
The rclpy adapter of the interface table (:mod:`elirl_ros.interfaces`).

Topic and service names, depths and policies are defined once, ROS-free, in
:mod:`elirl_ros.interfaces` (see its table and why the depths are what they
are); this module turns an entry into an rclpy ``QoSProfile`` for the learner
(:mod:`elirl_ros.node.learner`), record and replay, so that every publisher and
subscriber of a topic agrees on its policies. The names below are the table's,
kept here for the node code.

Use :func:`profile` (rclpy ``QoSProfile``) in nodes and :func:`bag_profile`
(:class:`elirl_ros.bag.mcap_io.QosProfile`, no rclpy needed) for bag metadata.
"""

from typing import Any, Dict, Tuple

from elirl_ros import interfaces as _table
# the durabilities the demonstrations subscription may take (the choices of the
# learner's demonstrations_durability parameter)
from elirl_ros.engine.parameters import DEMONSTRATION_DURABILITIES

TOPIC_TASKS = _table.TOPICS['tasks'].name
TOPIC_DEMONSTRATIONS = _table.TOPICS['demonstrations'].name
TOPIC_TASK_REWARDS = _table.TOPICS['task_rewards'].name
TOPIC_KNOWLEDGE_BASE = _table.TOPICS['knowledge_base'].name
TOPIC_DIAGNOSTICS = _table.TOPICS['diagnostics'].name
TOPIC_REWARD_MAP = _table.TOPICS['reward_map'].name
TOPIC_TASK_FITS = _table.TOPICS['task_fits'].name
TOPIC_REJECTIONS = _table.TOPICS['rejections'].name

SERVICE_GET_TASK_REWARD = _table.SERVICES['get_task_reward'][0]
SERVICE_LIST_TASKS = _table.SERVICES['list_tasks'][0]
SERVICE_REOPTIMIZE = _table.SERVICES['reoptimize'][0]
SERVICE_SAVE_KNOWLEDGE_BASE = _table.SERVICES['save_knowledge_base'][0]
ACTION_REOPTIMIZE = _table.ACTIONS['reoptimize'][0]

TASKS_DEPTH = _table.TOPICS['tasks'].qos.depth
DEMONSTRATIONS_DEPTH = _table.TOPICS['demonstrations'].qos.depth
TASK_REWARDS_DEPTH = _table.TOPICS['task_rewards'].qos.depth
KNOWLEDGE_BASE_DEPTH = _table.TOPICS['knowledge_base'].qos.depth
DIAGNOSTICS_DEPTH = _table.TOPICS['diagnostics'].qos.depth
REWARD_MAP_DEPTH = _table.TOPICS['reward_map'].qos.depth
TASK_FITS_DEPTH = _table.TOPICS['task_fits'].qos.depth
REJECTIONS_DEPTH = _table.TOPICS['rejections'].qos.depth

#: name -> (durability, depth) of the node's topics; every profile is reliable, keep_last.
PROFILES: Dict[str, Tuple[str, int]] = {
    key: (_table.TOPICS[key].qos.durability, _table.TOPICS[key].qos.depth)
    for key in _table.NODE_TOPICS}

#: Message type (``package/msg/Name``) of each topic profile.
TOPIC_TYPES: Dict[str, str] = {key: _table.TOPICS[key].type for key in _table.NODE_TOPICS}


def _entry(name: str) -> _table.Qos:
    key = name.strip('/').rsplit('/', 1)[-1]
    if key not in PROFILES:
        raise ValueError(f'unknown QoS profile name {name!r}; expected one of {sorted(PROFILES)} '
                         '(a topic name ending in one of them is accepted too)')
    return _table.qos(key)


def profile(name: str) -> Any:
    """
    Return the rclpy ``QoSProfile`` of topic ``name``.

    Parameters
    ----------
    name : str
        A profile name (``'tasks'``, ``'demonstrations'``, ``'task_rewards'``,
        ``'knowledge_base'``, ``'diagnostics'``, ``'rejections'``) or a topic name whose last
        component is one (``'/robot1/task_rewards'``).

    Returns
    -------
    rclpy.qos.QoSProfile
        The table's history, depth, reliability and durability.

    Raises
    ------
    ValueError
        If ``name`` names no profile.

    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    q = _entry(name)
    return QoSProfile(
        history=(HistoryPolicy.KEEP_LAST if q.history == 'keep_last'
                 else HistoryPolicy.KEEP_ALL),
        depth=q.depth,
        reliability=(ReliabilityPolicy.RELIABLE if q.reliability == 'reliable'
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def bag_profile(name: str) -> Any:
    """
    Return the bag-metadata QoS (:class:`elirl_ros.bag.mcap_io.QosProfile`) of ``name``.

    Same policies as :func:`profile`, without importing rclpy
    (:func:`elirl_ros.bag.qos.bag_profile` of the node's profile names). Raises
    ``ValueError`` for an unknown name.
    """
    from elirl_ros.bag.qos import to_bag

    return to_bag(_entry(name))


def tasks_qos() -> Any:
    """Return the rclpy QoS of ``tasks``: reliable, transient_local, keep_last 1000."""
    return profile('tasks')


def demonstrations_qos(durability: str = 'volatile') -> Any:
    """
    Return the rclpy QoS of ``demonstrations``: reliable, volatile, keep_last 1000.

    ``durability='transient_local'`` (the learner's ``demonstrations_durability``):
    the same, transient_local, so a late-matched transient_local publisher's history
    (``ros2 bag play`` with ``config/rosbag2_play_qos.yaml``) arrives too.
    """
    from rclpy.qos import DurabilityPolicy
    out = profile('demonstrations')
    if durability == 'transient_local':
        out.durability = DurabilityPolicy.TRANSIENT_LOCAL
    elif durability not in DEMONSTRATION_DURABILITIES:
        raise ValueError(f'durability must be one of {list(DEMONSTRATION_DURABILITIES)}; '
                         f'got {durability!r}')
    return out


def task_rewards_qos() -> Any:
    """Return the rclpy QoS of ``task_rewards``: reliable, transient_local, keep_last 1."""
    return profile('task_rewards')


def knowledge_base_qos() -> Any:
    """Return the rclpy QoS of ``knowledge_base``: reliable, transient_local, keep_last 1."""
    return profile('knowledge_base')


def diagnostics_qos() -> Any:
    """Return the rclpy QoS of ``/diagnostics``: reliable, volatile, keep_last 10."""
    return profile('diagnostics')


def rewards_from_knowledge_base(msg: Any) -> Dict[str, Any]:
    """
    Return every task's current reward parameters from a KnowledgeBase message.

    theta_t = L s_t (spec 1) with ``L`` = ``basis`` reshaped (rows, cols) and s_t
    = row t of ``codes`` reshaped (len(task_ids), cols): the same product the
    learner computes, so the values equal ``get_task_reward``'s ``theta``.
    Single-domain only: a cross-domain knowledge base (``projections`` set) raises
    ``ValueError``.

    Parameters
    ----------
    msg : elirl_msgs/msg/KnowledgeBase
        The message (or any object with its fields: a bag-decoded one).

    Returns
    -------
    dict of str to numpy.ndarray
        task_id -> theta, shape (rows,), in the message's task order.

    Raises
    ------
    ValueError
        If ``basis`` or ``codes`` do not have the sizes ``rows``, ``cols`` and
        ``task_ids`` say, or ``projections`` is not empty (cross-domain).

    """
    import numpy as np

    if list(getattr(msg, 'projections', None) or []):
        raise ValueError('a cross-domain knowledge base (projections set): theta_t = Psi_g L '
                         's_t needs each task group, which KnowledgeBase does not carry; use '
                         'get_task_reward (or list_tasks for the groups)')
    rows, cols = int(msg.rows), int(msg.cols)
    ids = list(msg.task_ids)
    L = np.asarray(msg.basis, dtype=np.float64)
    codes = np.asarray(msg.codes, dtype=np.float64)
    if L.size != rows * cols:
        raise ValueError(f'basis must have rows*cols = {rows}*{cols} = {rows * cols} values; '
                         f'got {L.size}')
    if codes.size != len(ids) * cols:
        raise ValueError(f'codes must have len(task_ids)*cols = {len(ids)}*{cols} values; '
                         f'got {codes.size}')
    L = L.reshape(rows, cols)
    codes = codes.reshape(len(ids), cols)
    return {t: L @ codes[i] for i, t in enumerate(ids)}


def task_fits_qos() -> Any:
    """Return the rclpy QoS of ``task_fits``: reliable, volatile, keep_last 1000."""
    return profile('task_fits')


def rejections_qos() -> Any:
    """Return the rclpy QoS of ``rejections``: reliable, volatile, keep_last 1000."""
    return profile('rejections')
