"""
The one reader of parameter files (YAML): ROS parameter files or plain mappings.

A ROS parameter file (``config/learner.yaml``) maps a node name to
``{'ros__parameters': {...}}``; :func:`read_params_file` returns that node's
parameters (node-only keys included), :func:`config_from_params_file` the
:class:`~elirl_ros.engine.records.EngineConfig` they configure (node-only keys
left out). A plain mapping of EngineConfig keys is accepted too (every key must
then be one). Used by ``python -m elirl_ros.bag learn --config`` and the demo;
the learner node gets the same file through ``--ros-args --params-file``.

:func:`unknown_parameter_message` is the one warning text for a key that names no
parameter (the learner node's WARN for an override, the offline learner's for a
``--config`` key), with a case-insensitive did-you-mean (``Mu`` -> ``mu``);
:func:`unknown_keys` lists the keys of a ROS parameter file that name no learner
parameter (rclpy's own ``use_sim_time``, ... and ``qos_overrides`` left out).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

from elirl_ros.engine.parameters import LEARNER_NODE, node_parameters
from elirl_ros.engine.records import EngineConfig

__all__ = ['read_params_file', 'config_from_params_file', 'unknown_parameter_message',
           'unknown_keys', 'LEARNER_NODE_NAME', 'RCLPY_PARAMETERS']

#: The learner node's ROS name (the warnings name it, offline too).
LEARNER_NODE_NAME = 'elirl_learner'
#: Parameters every rclpy node declares itself (never "unknown" in a params file).
RCLPY_PARAMETERS = ('use_sim_time', 'start_type_description_service')


def unknown_parameter_message(name: str, node_name: str, names: Iterable[str]) -> str:
    """
    Return the WARN text for a key ``name`` that is none of the parameters ``names``.

    Names the closest parameter (:func:`difflib.get_close_matches` on lower-cased
    names, so ``Mu`` -> ``mu`` and ``hesian`` -> ``hessian``); without a close one,
    lists every parameter.
    """
    import difflib

    names = list(names)
    lower: Dict[str, str] = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    close = difflib.get_close_matches(name.lower(), list(lower), n=1, cutoff=0.6)
    hint = (f"did you mean '{lower[close[0]]}'?" if close else
            f'the parameters are: {", ".join(names)}')
    return (f"parameter '{name}' (from a params file or -p) is not a parameter of "
            f'{node_name} and is ignored; {hint}')


def unknown_keys(params: Dict[str, Any]) -> List[str]:
    """Return the keys of a params file's ``ros__parameters`` that no learner parameter has."""
    known = set(node_parameters(LEARNER_NODE)) | set(RCLPY_PARAMETERS)
    return [k for k in params if k not in known and k != 'qos_overrides'
            and not str(k).startswith('qos_overrides.')]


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


def config_from_params_file(path: 'Optional[str | Path]', *,
                            warn: Optional[Callable[[str], Any]] = None) -> EngineConfig:
    """
    Return the :class:`EngineConfig` a parameter file configures (defaults for None).

    ``warn``, when given, is called with :func:`unknown_parameter_message` for each
    key of a ROS parameter file that is no learner parameter (ignored, as the
    learner node ignores it and warns).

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
        if warn is not None:
            for key in unknown_keys(params):
                warn(unknown_parameter_message(str(key), LEARNER_NODE_NAME,
                                               node_parameters(LEARNER_NODE)))
        names = set(EngineConfig.__dataclass_fields__)
        params = {k: v for k, v in params.items() if k in names}
    return EngineConfig.from_dict(params)
