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
``task_rewards``       elirl_msgs/TaskReward           transient_local  1000
``knowledge_base``     elirl_msgs/KnowledgeBase        transient_local     1
``/diagnostics``       diagnostic_msgs/DiagnosticArray volatile           10
=====================  ==============================  ===============  =====

Why these depths
----------------
- ``tasks``: descriptions are latched so a learner started after the senders
  still learns every task; 1000 bounds how many a late joiner can receive.
- ``demonstrations``: volatile (a demonstration is an event, not state; a late
  learner must not silently learn from a stale backlog), with a deep queue so a
  burst is not dropped while the learner's executor is busy.
- ``task_rewards``: one topic carries every task's reward, and DDS keeps the
  last ``depth`` samples of the topic (not per task). The learner republishes
  every known task's reward after each update of the shared basis L (all
  theta_t = L s_t change then), so the latest ``num_tasks`` samples always hold
  every task's latest estimate; depth 1000 therefore latches the current reward
  of up to 1000 tasks for a late subscriber.
- ``knowledge_base``: only the latest L matters: depth 1.

Use :func:`profile` (rclpy ``QoSProfile``) in nodes and :func:`bag_profile`
(:class:`elirl_ros.bag.mcap_io.QosProfile`, no rclpy needed) for bag metadata.
"""

TOPIC_TASKS = 'tasks'
TOPIC_DEMONSTRATIONS = 'demonstrations'
TOPIC_TASK_REWARDS = 'task_rewards'
TOPIC_KNOWLEDGE_BASE = 'knowledge_base'
TOPIC_DIAGNOSTICS = '/diagnostics'

SERVICE_GET_TASK_REWARD = 'get_task_reward'
SERVICE_LIST_TASKS = 'list_tasks'
SERVICE_REOPTIMIZE = 'reoptimize'
SERVICE_SAVE_KNOWLEDGE_BASE = 'save_knowledge_base'

TASKS_DEPTH = 1000
DEMONSTRATIONS_DEPTH = 1000
TASK_REWARDS_DEPTH = 1000
KNOWLEDGE_BASE_DEPTH = 1
DIAGNOSTICS_DEPTH = 10

#: name -> (durability, depth); every profile is reliable, keep_last.
PROFILES = {
    'tasks': ('transient_local', TASKS_DEPTH),
    'demonstrations': ('volatile', DEMONSTRATIONS_DEPTH),
    'task_rewards': ('transient_local', TASK_REWARDS_DEPTH),
    'knowledge_base': ('transient_local', KNOWLEDGE_BASE_DEPTH),
    'diagnostics': ('volatile', DIAGNOSTICS_DEPTH),
}

#: Message type (``package/msg/Name``) of each topic profile.
TOPIC_TYPES = {
    'tasks': 'elirl_msgs/msg/TaskDescription',
    'demonstrations': 'elirl_msgs/msg/Demonstration',
    'task_rewards': 'elirl_msgs/msg/TaskReward',
    'knowledge_base': 'elirl_msgs/msg/KnowledgeBase',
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
    """Return the rclpy QoS of ``task_rewards``: reliable, transient_local, keep_last 1000."""
    return profile('task_rewards')


def knowledge_base_qos():
    """Return the rclpy QoS of ``knowledge_base``: reliable, transient_local, keep_last 1."""
    return profile('knowledge_base')


def diagnostics_qos():
    """Return the rclpy QoS of ``/diagnostics``: reliable, volatile, keep_last 10."""
    return profile('diagnostics')
