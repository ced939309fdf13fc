"""
rosbag2-compatible MCAP bags for elirl_ros (ROS-free).

* :mod:`elirl_ros.bag.mcap_io` -- :class:`BagWriter` / :class:`BagReader`;
* :mod:`elirl_ros.bag.schemas` -- ``.msg`` texts, rosbag2 schema layout, RIHS01 hashes;
* :mod:`elirl_ros.bag.cdr` -- a CDR codec for the recorded message types;
* ``python -m elirl_ros.bag info|learn`` -- inspect a bag / learn offline from it.
"""

from elirl_ros.bag.cdr import CdrError, CdrMessage, deserialize, serialize
from elirl_ros.bag.mcap_io import (
    BagError, BagExistsError, BagMessage, BagNotFoundError, BagReader, BagWriter,
    QosProfile, TopicInfo,
)
from elirl_ros.bag.schemas import SchemaError, schema_text, type_hash

__all__ = [
    'BagError', 'BagExistsError', 'BagMessage', 'BagNotFoundError', 'BagReader',
    'BagWriter', 'CdrError', 'CdrMessage', 'QosProfile', 'SchemaError', 'TopicInfo',
    'deserialize', 'schema_text', 'serialize', 'type_hash',
]
