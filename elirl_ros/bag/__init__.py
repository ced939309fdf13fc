"""
rosbag2-compatible MCAP bags for elirl_ros (ROS-free).

* :mod:`elirl_ros.bag.mcap_io` -- :class:`BagWriter` / :class:`BagReader`;
* :mod:`elirl_ros.bag.schemas` -- ``.msg`` texts, rosbag2 schema layout, RIHS01
  hashes (rosbags' type system);
* :mod:`elirl_ros.bag.cdr` -- CDR (rosbags' serializer) with checked input;
* ``python -m elirl_ros.bag info|learn|recover`` -- inspect a bag, learn offline from it,
  copy a bag that was not closed (crash, full disk) to a closed one.

The names below are imported lazily (PEP 562): importing the package alone pulls
in no numpy, so ``python -m elirl_ros.bag`` can fix the BLAS threading in its
``__main__`` before numpy is loaded (see :mod:`elirl_ros.bag.__main__`).
"""

import importlib
from typing import Any, List

#: Public name -> the submodule that defines it.
_EXPORTS = {
    'CdrError': 'cdr', 'deserialize': 'cdr', 'serialize': 'cdr',
    'BagError': 'mcap_io', 'BagExistsError': 'mcap_io', 'BagMessage': 'mcap_io',
    'BagWriteError': 'mcap_io', 'Recovery': 'mcap_io', 'recover_bag': 'mcap_io',
    'BagNotFoundError': 'mcap_io', 'BagReader': 'mcap_io', 'BagWriter': 'mcap_io',
    'QosProfile': 'mcap_io', 'TopicInfo': 'mcap_io',
    'SchemaError': 'schemas', 'schema_text': 'schemas', 'type_hash': 'schemas',
}

_SUBMODULES = ('cdr', 'mcap_io', 'schemas')

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import a public name (or a submodule) on first use."""
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f'{__name__}.{_EXPORTS[name]}'), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:     # bound by the former eager imports; kept available
        return importlib.import_module(f'{__name__}.{name}')
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_EXPORTS) | set(_SUBMODULES))
