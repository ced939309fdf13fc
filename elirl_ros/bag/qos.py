"""
Bag-metadata QoS from the interface table (ROS-free).

:func:`bag_profile` gives the :class:`~elirl_ros.bag.mcap_io.QosProfile` that a
live publisher of an elirl_ros topic offers (:mod:`elirl_ros.interfaces`), for
the ``offered_qos_profiles`` of a written bag.
"""

from elirl_ros import interfaces
from elirl_ros.bag.mcap_io import QosProfile

__all__ = ['bag_profile', 'to_bag']


def to_bag(q: interfaces.Qos) -> QosProfile:
    """Return ``q`` as a bag :class:`QosProfile` (other policies: rosbag2's defaults)."""
    return QosProfile(history=q.history, depth=q.depth, reliability=q.reliability,
                      durability=q.durability)


def bag_profile(name: str) -> QosProfile:
    """
    Return the bag QoS of a table entry: a key or a topic name ending in one.

    Raises ``ValueError`` for a name that is not in :data:`elirl_ros.interfaces.TOPICS`.
    """
    return to_bag(interfaces.qos(name))
