"""
The table of elirl_ros's ROS interfaces: topic and service names, message types, QoS.

Plain data, no ROS and no other elirl_ros import: the node layer builds its rclpy
profiles from it (:mod:`elirl_ros.node.qos`), the bag layer and the offline
applications record the same policies in bag metadata
(:func:`elirl_ros.bag.qos.bag_profile`), and the tests read it. Every topic is
RELIABLE and KEEP_LAST; the latched ones are TRANSIENT_LOCAL so that a node started
late still receives the current state.

=====================  ===============================  ===============  =====
topic (relative)       type                             durability       depth
=====================  ===============================  ===============  =====
``tasks``              elirl_msgs/msg/TaskDescription   transient_local  1000
``demonstrations``     elirl_msgs/msg/Demonstration     volatile         1000
``task_rewards``       elirl_msgs/msg/TaskReward        transient_local     1
``knowledge_base``     elirl_msgs/msg/KnowledgeBase     transient_local     1
``reward_map``         nav_msgs/msg/OccupancyGrid       transient_local     1
``/diagnostics``       diagnostic_msgs/msg/Diagnostic   volatile           10
                       Array
``true_rewards``       elirl_msgs/msg/TaskReward        transient_local  1000
``task_fits``          elirl_msgs/msg/TaskFit           volatile         1000
``rejections``         elirl_msgs/msg/Rejection         volatile         1000
=====================  ===============================  ===============  =====

``true_rewards`` is written by the bag generator only (the true reward of each
task, for evaluation, one sample per task): depth 1000, so every task's sample
stays latched.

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
  every task's current reward from it
  (:func:`elirl_ros.node.qos.rewards_from_knowledge_base`).
- ``reward_map``: the most recently refit grid or continuous task's reward
  as an OccupancyGrid (a continuous task's sampled over its workspace,
  :mod:`elirl_ros.node.reward_map`): depth 1.
- ``task_fits``: base-learner fits from ``fitter`` nodes (fits where the data
  is): events like demonstrations (volatile: a learner started late must not
  apply a stale backlog twice), reliable and deep (1000) so a burst from many
  fitters, or a link that was down for a while, is delivered in full; the
  learner applies each fit as one ELIRL update in arrival order.
- ``rejections``: the learner publishes one sample per rejected input (task or
  demonstration) as soon as it decides, so a sender (``replay``, any client)
  can stop waiting for it: it matches ``source``, ``task_id`` and
  ``source_header.stamp`` to what it sent. Volatile (an event: a sender cares
  about rejects of what it sends from now on), reliable, and 1000 deep like
  ``demonstrations``, so a burst of rejects as large as a full demonstration
  queue reaches a reader that is busy for a while.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

__all__ = [
    'Qos', 'Topic', 'TASK_TYPE', 'DEMO_TYPE', 'REWARD_TYPE', 'KNOWLEDGE_BASE_TYPE',
    'DIAGNOSTICS_TYPE', 'REWARD_MAP_TYPE', 'FIT_TYPE', 'REJECTION_TYPE', 'TOPICS',
    'NODE_TOPICS', 'FITTER_TOPICS', 'SERVICES', 'ACTIONS', 'topic', 'qos',
]

TASK_TYPE = 'elirl_msgs/msg/TaskDescription'
DEMO_TYPE = 'elirl_msgs/msg/Demonstration'
REWARD_TYPE = 'elirl_msgs/msg/TaskReward'
KNOWLEDGE_BASE_TYPE = 'elirl_msgs/msg/KnowledgeBase'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
REWARD_MAP_TYPE = 'nav_msgs/msg/OccupancyGrid'
FIT_TYPE = 'elirl_msgs/msg/TaskFit'
REJECTION_TYPE = 'elirl_msgs/msg/Rejection'


@dataclasses.dataclass(frozen=True)
class Qos:
    """
    A QoS profile as plain data (rosbag2 / rclpy policy names, lower case).

    ``reliability`` 'reliable' or 'best_effort'; ``durability`` 'volatile' or
    'transient_local'; ``history`` 'keep_last' or 'keep_all'; ``depth`` >= 0.
    """

    durability: str
    depth: int
    reliability: str = 'reliable'
    history: str = 'keep_last'

    def __post_init__(self) -> None:
        choices = {'durability': ('volatile', 'transient_local'),
                   'reliability': ('reliable', 'best_effort'),
                   'history': ('keep_last', 'keep_all')}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f'{name} must be one of {allowed}; '
                                 f'got {name}={getattr(self, name)!r}')
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f'depth must be an integer >= 0; got depth={self.depth!r}')


@dataclasses.dataclass(frozen=True)
class Topic:
    """One topic: ``name`` (relative to the node's namespace unless it starts with '/')."""

    name: str
    type: str
    qos: Qos


#: Profile key -> topic. The key is the name's last component.
TOPICS: Dict[str, Topic] = {
    'tasks': Topic('tasks', TASK_TYPE, Qos('transient_local', 1000)),
    'demonstrations': Topic('demonstrations', DEMO_TYPE, Qos('volatile', 1000)),
    'task_rewards': Topic('task_rewards', REWARD_TYPE, Qos('transient_local', 1)),
    'knowledge_base': Topic('knowledge_base', KNOWLEDGE_BASE_TYPE, Qos('transient_local', 1)),
    'reward_map': Topic('reward_map', REWARD_MAP_TYPE, Qos('transient_local', 1)),
    'diagnostics': Topic('/diagnostics', DIAGNOSTICS_TYPE, Qos('volatile', 10)),
    'true_rewards': Topic('true_rewards', REWARD_TYPE, Qos('transient_local', 1000)),
    'task_fits': Topic('task_fits', FIT_TYPE, Qos('volatile', 1000)),
    'rejections': Topic('rejections', REJECTION_TYPE, Qos('volatile', 1000)),
}

#: The learner node's topics (keys of :data:`TOPICS`); ``true_rewards`` is the
#: generator's only.
NODE_TOPICS = ('tasks', 'demonstrations', 'task_rewards', 'knowledge_base', 'reward_map',
               'diagnostics', 'task_fits', 'rejections')

#: The ``fitter`` node's topics: it hears ``tasks`` and ``demonstrations`` and
#: publishes ``task_fits`` (relative names: a robot's namespace).
FITTER_TOPICS = ('tasks', 'demonstrations', 'task_fits', 'diagnostics')

#: Service key -> (relative name, type).
SERVICES: Dict[str, Tuple[str, str]] = {
    'get_task_reward': ('get_task_reward', 'elirl_msgs/srv/GetTaskReward'),
    'list_tasks': ('list_tasks', 'elirl_msgs/srv/ListTasks'),
    'reoptimize': ('reoptimize', 'std_srvs/srv/Trigger'),
    'save_knowledge_base': ('save_knowledge_base', 'std_srvs/srv/Trigger'),
}

#: The learner's actions: key -> (relative name, type). ``reoptimize`` is also the
#: Trigger service above (kept for compatibility); the action adds feedback and cancel.
ACTIONS: Dict[str, Tuple[str, str]] = {
    'reoptimize': ('reoptimize', 'elirl_msgs/action/Reoptimize'),
}


def topic(name: str) -> Topic:
    """
    Return the table entry of a profile key or of a topic name ending in one.

    ``'tasks'``, ``'/robot1/task_rewards'`` and ``'/diagnostics'`` are accepted.

    Raises
    ------
    ValueError
        If the name's last component is no key of :data:`TOPICS`.

    """
    key = name.strip('/').rsplit('/', 1)[-1]
    if key not in TOPICS:
        raise ValueError(f'unknown QoS profile name {name!r}; expected one of {sorted(TOPICS)} '
                         '(a topic name ending in one of them is accepted too)')
    return TOPICS[key]


def qos(name: str) -> Qos:
    """Return the QoS of :func:`topic` ``(name)`` (ValueError for an unknown name)."""
    return topic(name).qos
