"""
The one reader of parameter files (YAML): ROS parameter files or plain mappings.

A ROS parameter file (``config/learner.yaml``) maps a node name to
``{'ros__parameters': {...}}``; :func:`read_params_file` returns that node's
parameters (node-only keys included), :func:`config_from_params_file` the
:class:`~elirl_ros.engine.records.EngineConfig` they configure (node-only keys
left out). A plain mapping of EngineConfig keys is accepted too (every key must
then be one). Used by ``python -m elirl_ros.bag learn --config`` and the demo;
the learner node gets the same file through ``--ros-args --params-file``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from elirl_ros.engine.records import EngineConfig

__all__ = ['read_params_file', 'config_from_params_file']


def _read(path: 'str | Path') -> Tuple[Dict[str, Any], bool]:
    import yaml
    doc = yaml.safe_load(Path(path).read_text())
    if doc is None:
        return {}, False
    if not isinstance(doc, dict):
        raise ValueError(f'parameter file {str(path)!r} must hold a mapping; '
                         f'got {type(doc).__name__}')
    for value in doc.values():
        if isinstance(value, dict) and 'ros__parameters' in value:
            return dict(value['ros__parameters'] or {}), True
    return dict(doc), False


def read_params_file(path: 'str | Path') -> Dict[str, Any]:
    """Return the parameters in ``path``: the first node's ``ros__parameters``, or the mapping."""
    return _read(path)[0]


def config_from_params_file(path: 'Optional[str | Path]') -> EngineConfig:
    """
    Return the :class:`EngineConfig` a parameter file configures (defaults for None).

    Raises
    ------
    ValueError
        If the file is not a mapping, or a plain mapping has a key that is not an
        EngineConfig field, or a value is invalid.

    """
    if path is None:
        return EngineConfig()
    params, ros = _read(path)
    if ros:
        names = set(EngineConfig.__dataclass_fields__)
        params = {k: v for k, v in params.items() if k in names}
    return EngineConfig.from_dict(params)
