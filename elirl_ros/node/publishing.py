"""
What the learner publishes besides ``/diagnostics``, and the snapshot it publishes from.

:class:`Snapshot` is the immutable view of the learner state that queries read
and publications are made from (:func:`build_snapshot`); :class:`Outputs` holds
the learner's publishers: ``task_rewards``, ``knowledge_base``, ``reward_map``
and ``rejections`` (QoS from :mod:`elirl_ros.node.qos`).
"""

import array
from typing import Any, Dict, Iterable, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from elirl_ros.convert import fill_knowledge_base, fill_task_reward
from elirl_ros.engine.records import KIND_CONTINUOUS
from elirl_ros.node import qos

__all__ = ['Snapshot', 'build_snapshot', 'doubles', 'Outputs']


class Snapshot(NamedTuple):
    """
    Immutable view of the learner state that queries read (built by the worker).

    ``rewards`` maps task_id -> :class:`elirl_ros.engine.TaskReward` (arrays
    read-only), ``tasks`` is the engine's ``list_tasks()``, ``kb`` its
    ``knowledge_base()``, ``stats`` its ``stats()`` merged with the node's own
    counters.
    """

    rewards: Dict[str, Any]
    tasks: Tuple[Any, ...]
    kb: Any
    stats: Dict[str, Any]
    version: int


def _frozen(a: Any) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def doubles(a: Any) -> array.array:
    """Return a float64 sequence for an rclpy message field (array.array 'd': no per-item copy)."""
    return array.array('d', np.ascontiguousarray(a, dtype=np.float64).tobytes())


def build_snapshot(engine: Any, node_rejects: Mapping[str, int], last_error: str) -> Snapshot:
    """
    Return the :class:`Snapshot` of ``engine`` now, with the node's own counters.

    ``node_rejects`` (reason -> count) are added to the engine's rejects;
    ``last_error`` is the node's last error line.
    """
    rewards = {}
    for r in engine.rewards():
        rewards[r.task_id] = r._replace(theta=_frozen(r.theta), s=_frozen(r.s),
                                        alpha=_frozen(r.alpha),
                                        state_rewards=_frozen(r.state_rewards))
    stats = dict(engine.stats())
    stats['rejects'] = dict(stats['rejects'])
    for reason, n in node_rejects.items():
        stats['rejects'][reason] = n
    stats['rejected_total'] += sum(node_rejects.values())
    stats['last_error'] = last_error
    stats['save_error'] = engine.save_error or ''
    stats['save_failures'] = engine.save_failures
    return Snapshot(rewards, tuple(engine.list_tasks()), engine.knowledge_base(), stats,
                    engine.version)


class Outputs:
    """
    The learner's publishers of rewards, knowledge base, reward map and rejections.

    ``pub_lock`` serialises the publications that several threads make (the
    rejections and ``/diagnostics``).
    """

    def __init__(self, node: Any, pub_lock: Any) -> None:
        from elirl_msgs.msg import KnowledgeBase, Rejection, TaskReward
        from nav_msgs.msg import OccupancyGrid
        self.node = node
        self._pub_lock = pub_lock
        self._TaskReward = TaskReward
        self._KnowledgeBase = KnowledgeBase
        self._OccupancyGrid = OccupancyGrid
        self._Rejection = Rejection
        self.last_refit: Optional[str] = None   # task whose reward task_rewards latches
        self.grids: Dict[str, Any] = {}         # task_id -> GridGeometry or WorkspaceMap
        self.last_map: Optional[str] = None     # grid task whose reward reward_map latches
        self.pub_rewards = node.create_publisher(
            TaskReward, qos.TOPIC_TASK_REWARDS, qos.task_rewards_qos())
        self.pub_kb = node.create_publisher(
            KnowledgeBase, qos.TOPIC_KNOWLEDGE_BASE, qos.knowledge_base_qos())
        self.pub_map = node.create_publisher(
            OccupancyGrid, qos.TOPIC_REWARD_MAP, qos.profile('reward_map'))
        self.pub_rejections = node.create_publisher(
            Rejection, qos.TOPIC_REJECTIONS, qos.rejections_qos())

    def now_ns(self) -> int:
        """Return the node clock's time in nanoseconds."""
        ns: int = self.node.get_clock().now().nanoseconds
        return ns

    def publish_all(self, snap: Snapshot, updated: Sequence[str], frame_id: str) -> None:
        """
        Publish what changed: the refit tasks' rewards, then the knowledge base.

        ``task_rewards`` gets the rewards of ``updated`` (the refit tasks); with
        ``updated`` empty (a resumed knowledge base, ``reoptimize``) it gets the
        most recently refit task's again, so its one latched sample always
        carries the current ``version``. ``knowledge_base`` (L and every code)
        follows; from it a late subscriber has every task's current theta_t = L
        s_t (:func:`elirl_ros.node.qos.rewards_from_knowledge_base`). Bytes per
        update: the refit tasks' TaskReward plus O(d k + T k), never the T
        TaskRewards of every task (see docs/learner.md, "Rewards a late subscriber can
        trust"). The reward map of a grid task follows (``frame_id``).
        """
        rewards = snap.rewards
        order = [t for t in updated if t in rewards]
        if not order and self.last_refit in rewards:
            order = [self.last_refit]
        elif not order and not updated and rewards:
            order = [next(reversed(rewards))]
        if order:
            self.last_refit = order[-1]
        stamp = self.now_ns()
        for t in order:
            msg = fill_task_reward(self._TaskReward(), rewards[t], stamp)
            self.pub_rewards.publish(msg)
        if snap.kb.L.size or rewards:
            self.pub_kb.publish(fill_knowledge_base(self._KnowledgeBase(), snap.kb, stamp))
        self._publish_map(rewards, [t for t in order if t in self.grids], frame_id)

    def _publish_map(self, rewards: Mapping[str, Any], grid_tasks: Sequence[str],
                     frame_id: str) -> None:
        """
        Publish the reward map of the most recently refit grid or continuous task (latched).

        One topic for the task whose reward just changed by its own fit: RViz /
        Foxglove show learning as it happens, at O(S) bytes per update whatever
        the number of tasks; any task's map follows from ``get_task_reward``'s
        ``state_rewards``. With no grid task refit (resume, reoptimize), the
        latched task's map is republished so it stays current.
        """
        from elirl_ros.node.reward_map import fill_reward_map
        if grid_tasks:
            self.last_map = grid_tasks[-1]
        from elirl_ros.node.reward_map import WorkspaceMap
        t = self.last_map
        if t is None or t not in rewards or t not in self.grids:
            return
        grid = self.grids[t]
        if isinstance(grid, WorkspaceMap):     # continuous: theta over the workspace
            geometry, values = grid.geometry, grid.state_rewards(rewards[t].theta)
        else:
            geometry, values = grid, rewards[t].state_rewards
        msg = fill_reward_map(self._OccupancyGrid(), geometry, values,
                              frame_id, self.node.get_clock().now().to_msg())
        self.pub_map.publish(msg)

    def note_grid(self, msg: Any, log: Any) -> None:
        """
        Remember an accepted description's map (``reward_map``), if it has one.

        A grid geometry for a discrete task; for a continuous task, its features
        sampled over its workspace (:func:`~elirl_ros.node.reward_map.workspace_map`).
        """
        from elirl_ros.node.reward_map import grid_geometry, workspace_map
        try:
            if int(msg.kind) == KIND_CONTINUOUS:
                from elirl_ros.convert import task_spec_from_msg
                from elirl_ros.engine.kinds import ContinuousKind
                task = ContinuousKind().build_model(task_spec_from_msg(msg))
                self.grids[msg.task_id] = workspace_map(task)
                return
            geometry = grid_geometry(msg)
        except ValueError as exc:
            log.warning(f'task {msg.task_id!r}: grid geometry ignored (no reward_map): {exc}')
            return
        if geometry is not None:
            self.grids[msg.task_id] = geometry

    def publish_rejection(self, source: str, task_id: str, reason: str, message: str,
                          header: Any = None, stamp_ns: int = 0) -> None:
        """
        Publish one ``elirl_msgs/Rejection`` on ``rejections``.

        ``source`` is 'task', 'fit' or 'demonstration'; ``header`` is the rejected
        message's header (copied to ``source_header``); without one,
        ``source_header.stamp`` is set from ``stamp_ns``.
        """
        from elirl_ros.convert import ns_to_stamp
        R = self._Rejection
        out = R()
        out.header.stamp = self.node.get_clock().now().to_msg()
        out.source = {'task': R.SOURCE_TASK, 'fit': R.SOURCE_FIT}.get(
            source, R.SOURCE_DEMONSTRATION)
        out.task_id = task_id
        if header is not None and hasattr(header, 'stamp'):
            out.source_header.stamp.sec = int(header.stamp.sec)
            out.source_header.stamp.nanosec = int(header.stamp.nanosec)
            out.source_header.frame_id = str(getattr(header, 'frame_id', ''))
        else:
            t = ns_to_stamp(int(stamp_ns))
            out.source_header.stamp.sec = int(t['sec'])
            out.source_header.stamp.nanosec = int(t['nanosec'])
        out.reason = reason
        out.message = message
        with self._pub_lock:
            self.pub_rejections.publish(out)

    def publish_rejections(self, rejections: Iterable[Any], kind: Optional[str] = None,
                           msg: Any = None) -> None:
        """
        Publish what the engine rejected (:meth:`LearnerEngine.take_rejections`).

        A rejection of the message just submitted (``kind``, ``msg``) carries that
        message's header; others (buffered demonstrations dropped, failed fits)
        their ``DemoRecord.stamp_ns``.
        """
        from elirl_ros.convert import stamp_to_ns
        mine_ns = None
        if msg is not None and getattr(msg, 'header', None) is not None:
            mine_ns = stamp_to_ns(msg.header.stamp)
        for r in rejections:
            same = (msg is not None and r.task_id == str(getattr(msg, 'task_id', ''))
                    and ((kind == 'task' and r.source == 'task')
                         or (kind == 'demo' and r.source == 'demonstration'
                             and r.stamp_ns == mine_ns)
                         or (kind == 'fit' and r.source == 'fit'
                             and r.stamp_ns == mine_ns)))
            self.publish_rejection(r.source, r.task_id, r.reason, r.message,
                                   header=msg.header if same else None, stamp_ns=r.stamp_ns)
