"""
Named QoS profiles and topic/service names of the elirl_ros node layer.

Shared by the learner (:mod:`elirl_ros.node.learner`) and by record/replay so
that every publisher and subscriber of a topic agrees on its policies. Every
topic is RELIABLE; the latched ones are TRANSIENT_LOCAL so that a node started
late still receives the current state.

=====================  ==============================  ===============  =====
topic (relative)       type                            durability       depth
=====================  ==============================  ===============  =====
``tasks``              elirl_msgs/TaskDescription      transient_local  1000
``demonstrations``     elirl_msgs/Demonstration        volatile         1000
``task_rewards``       elirl_msgs/TaskReward           transient_local     1
``knowledge_base``     elirl_msgs/KnowledgeBase        transient_local     1
``reward_map``         nav_msgs/OccupancyGrid          transient_local     1
``/diagnostics``       diagnostic_msgs/DiagnosticArray volatile           10
=====================  ==============================  ===============  =====

Why these depths
----------------
- ``tasks``: descriptions are latched so a learner started after the senders
  still learns every task; 1000 bounds how many a late joiner can receive.
- ``demonstrations``: volatile (a demonstration is an event, not state; a late
  learner must not silently learn from a stale backlog), with a deep queue so a
  burst is not dropped while the learner's executor is busy.
- ``task_rewards``: after each update the learner publishes the reward of the
  refit task(s) only, with the new version (what changed); depth 1, so the
  one latched sample is the latest update's and is current. Every other
  task's theta_t = L s_t changes too when L does, but republishing them all
  would make the bytes per update grow with the number of tasks and, in a
  KEEP_LAST history of one unkeyed topic, leave superseded samples for a late
  subscriber (depth 1000 held 560 stale samples of versions 1-65).
- ``knowledge_base``: only the latest L and codes matter: depth 1. It is the
  complete current state: a late subscriber gets exactly one message and
  every task's current reward from it (:func:`rewards_from_knowledge_base`).

Use :func:`profile` (rclpy ``QoSProfile``) in nodes and :func:`bag_profile`
(:class:`elirl_ros.bag.mcap_io.QosProfile`, no rclpy needed) for bag metadata.
"""

TOPIC_TASKS = 'tasks'
TOPIC_DEMONSTRATIONS = 'demonstrations'
TOPIC_TASK_REWARDS = 'task_rewards'
TOPIC_KNOWLEDGE_BASE = 'knowledge_base'
TOPIC_REWARD_MAP = 'reward_map'
TOPIC_DIAGNOSTICS = '/diagnostics'

SERVICE_GET_TASK_REWARD = 'get_task_reward'
SERVICE_LIST_TASKS = 'list_tasks'
SERVICE_REOPTIMIZE = 'reoptimize'
SERVICE_SAVE_KNOWLEDGE_BASE = 'save_knowledge_base'

TASKS_DEPTH = 1000
DEMONSTRATIONS_DEPTH = 1000
TASK_REWARDS_DEPTH = 1
KNOWLEDGE_BASE_DEPTH = 1
#: the generator's ``true_rewards`` (one TaskReward per task, written once, for
#: evaluation): every task's sample is kept, so it keeps its own depth.
TRUE_REWARDS_DEPTH = 1000
#: ``reward_map``: the most recently refit grid task's reward as an OccupancyGrid.
REWARD_MAP_DEPTH = 1
DIAGNOSTICS_DEPTH = 10

#: name -> (durability, depth); every profile is reliable, keep_last.
PROFILES = {
    'tasks': ('transient_local', TASKS_DEPTH),
    'demonstrations': ('volatile', DEMONSTRATIONS_DEPTH),
    'task_rewards': ('transient_local', TASK_REWARDS_DEPTH),
    'knowledge_base': ('transient_local', KNOWLEDGE_BASE_DEPTH),
    'true_rewards': ('transient_local', TRUE_REWARDS_DEPTH),
    'reward_map': ('transient_local', REWARD_MAP_DEPTH),
    'diagnostics': ('volatile', DIAGNOSTICS_DEPTH),
}

#: Message type (``package/msg/Name``) of each topic profile.
TOPIC_TYPES = {
    'tasks': 'elirl_msgs/msg/TaskDescription',
    'demonstrations': 'elirl_msgs/msg/Demonstration',
    'task_rewards': 'elirl_msgs/msg/TaskReward',
    'knowledge_base': 'elirl_msgs/msg/KnowledgeBase',
    'true_rewards': 'elirl_msgs/msg/TaskReward',
    'reward_map': 'nav_msgs/msg/OccupancyGrid',
    'diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}


def _entry(name):
    key = name.strip('/').rsplit('/', 1)[-1]
    if key not in PROFILES:
        raise ValueError(f'unknown QoS profile name {name!r}; expected one of {sorted(PROFILES)} '
                         '(a topic name ending in one of them is accepted too)')
    return PROFILES[key]


def profile(name):
    """
    Return the rclpy ``QoSProfile`` of topic ``name``.

    Parameters
    ----------
    name : str
        A profile name (``'tasks'``, ``'demonstrations'``, ``'task_rewards'``,
        ``'knowledge_base'``, ``'diagnostics'``) or a topic name whose last
        component is one (``'/robot1/task_rewards'``).

    Returns
    -------
    rclpy.qos.QoSProfile
        Reliable, keep_last ``depth``, with the table's durability.

    Raises
    ------
    ValueError
        If ``name`` names no profile.

    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    durability, depth = _entry(name)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def bag_profile(name):
    """
    Return the bag-metadata QoS (:class:`elirl_ros.bag.mcap_io.QosProfile`) of ``name``.

    Same policies as :func:`profile`, without importing rclpy (for bag writers
    and generators). Raises ``ValueError`` for an unknown name.
    """
    from elirl_ros.bag.mcap_io import QosProfile

    durability, depth = _entry(name)
    return QosProfile(depth=depth, durability=durability)


def tasks_qos():
    """Return the rclpy QoS of ``tasks``: reliable, transient_local, keep_last 1000."""
    return profile('tasks')


def demonstrations_qos():
    """Return the rclpy QoS of ``demonstrations``: reliable, volatile, keep_last 1000."""
    return profile('demonstrations')


def task_rewards_qos():
    """Return the rclpy QoS of ``task_rewards``: reliable, transient_local, keep_last 1."""
    return profile('task_rewards')


def knowledge_base_qos():
    """Return the rclpy QoS of ``knowledge_base``: reliable, transient_local, keep_last 1."""
    return profile('knowledge_base')


def diagnostics_qos():
    """Return the rclpy QoS of ``/diagnostics``: reliable, volatile, keep_last 10."""
    return profile('diagnostics')


def rewards_from_knowledge_base(msg):
    """
    Return every task's current reward parameters from a KnowledgeBase message.

    theta_t = L s_t (spec 1) with ``L`` = ``basis`` reshaped (rows, cols) and s_t
    = row t of ``codes`` reshaped (len(task_ids), cols): the same product the
    learner computes, so the values equal ``get_task_reward``'s ``theta``.
    Single-domain only (``projections`` empty).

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
        ``task_ids`` say.

    """
    import numpy as np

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
