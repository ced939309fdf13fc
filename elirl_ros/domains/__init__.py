"""
Benchmark domains (spec 6.1-6.3): Objectworld, small Objectworld and Highway.

Each generator returns :class:`~elirl_ros.domains.common.Task` records (tabular
MDP, true reward weights, demonstrations from the soft-optimal policy, metadata),
deterministic given the seed.
"""

from elirl_ros.domains.common import Task, sample_trajectories, slip_transitions
from elirl_ros.domains.highway import (highway_task, highway_tasks, highway_transfer_task,
                                       highway_transfer_tasks)
from elirl_ros.domains.objectworld import (objectworld_task, objectworld_tasks,
                                           objectworld_transfer_task,
                                           objectworld_transfer_tasks, small_objectworld_tasks)

__all__ = [
    "Task",
    "highway_task",
    "highway_tasks",
    "highway_transfer_task",
    "highway_transfer_tasks",
    "objectworld_task",
    "objectworld_tasks",
    "objectworld_transfer_task",
    "objectworld_transfer_tasks",
    "sample_trajectories",
    "slip_transitions",
    "small_objectworld_tasks",
]
