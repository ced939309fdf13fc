"""
The nodes' ROS parameters, made from the one table (:mod:`elirl_ros.engine.parameters`).

:func:`declare` declares a node's rows with their ``ParameterDescriptor`` (type,
description, inclusive ROS range, ``read_only`` and the ``additional_constraints``
that ``ros2 param describe`` shows); :func:`check_parameter` is the check the
learner runs at start-up and on a runtime change; :func:`engine_config` turns the
values into the :class:`~elirl_ros.engine.records.EngineConfig` they configure.
The learner (``elirl_learner``) and the fitter (``elirl_fitter``) declare the
rows of their node, so a parameter they share has one name, default and rule.
Also here: the checks of the parameter sources (a ``--params-file`` that cannot
be read, overrides that name no parameter, sections of a params file that match
no node: a section keyed ``elirl_learner`` is ignored under ``namespace:=cont``).
"""

import os
import re
from typing import Any, Dict, Iterable, List, Optional

from elirl_ros.engine.parameters import (FITTER_NODE, LEARNER_NODE, PARAMETERS, check,
                                         constraint_text, engine_names, engine_values,
                                         node_parameters)
from elirl_ros.engine.params import unknown_parameter_message as _unknown_parameter_message
from elirl_ros.engine.records import EngineConfig

__all__ = ['NODE_NAMES', 'LEARNER_PARAMETERS', 'FITTER_PARAMETERS', 'ENGINE_PARAMETERS',
           'check_parameter', 'constraint_text', 'descriptor', 'declare', 'engine_config',
           'unknown_parameter_message', 'undeclared_overrides', 'params_file_error',
           'params_files', 'section_matches', 'unmatched_sections_messages']

#: The ROS node name of each node of the table.
NODE_NAMES = {LEARNER_NODE: 'elirl_learner', FITTER_NODE: 'elirl_fitter'}

#: The learner's parameters (name -> :class:`~elirl_ros.engine.parameters.Parameter`).
LEARNER_PARAMETERS = node_parameters(LEARNER_NODE)
#: The fitter's: the learner's base-learner ones, the queue and reporting ones, its own.
FITTER_PARAMETERS = node_parameters(FITTER_NODE)
#: Parameters that go into :class:`~elirl_ros.engine.records.EngineConfig` (0 / '' = None).
ENGINE_PARAMETERS = engine_names()

#: Return why a value is invalid for a parameter, or None (the table's check).
check_parameter = check


def engine_config(values: Dict[str, Any]) -> EngineConfig:
    """
    Build the :class:`EngineConfig` from parameter values (dict name -> value).

    Names that are not EngineConfig fields are ignored; ``vi_tol`` /
    ``n_sampled`` 0 and ``knowledge_base`` '' mean None (defaults / no
    persistence). Raises ``ValueError`` (with the reason) on invalid values.
    """
    return EngineConfig(**engine_values(values))


def descriptor(name: str, *, runtime: bool = True) -> Any:
    """
    Return the ``rcl_interfaces/ParameterDescriptor`` of parameter ``name``.

    ``runtime`` False: the node applies no runtime change (the fitter reads its
    values once), so the parameter is read-only whatever the table says.
    """
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                    ParameterType)
    types = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
             float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
    p = PARAMETERS[name]
    read_only = p.read_only or not runtime
    if not runtime:
        note = '; read-only'
    else:
        note = '; read-only: fixed for a knowledge base' if read_only else '; settable at runtime'
    desc = ParameterDescriptor(name=name, type=types[p.type], description=p.help + note,
                               read_only=read_only,
                               additional_constraints=constraint_text(name))
    if p.lo is None or p.hi is None:
        return desc
    if p.type is float:
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(p.lo), to_value=float(p.hi), step=0.0)]
    else:
        desc.integer_range = [IntegerRange(from_value=int(p.lo), to_value=int(p.hi), step=1)]
    return desc


def declare(node: Any, names: Iterable[str], *, runtime: bool = True) -> Dict[str, Any]:
    """
    Declare the parameters ``names`` on rclpy ``node``; return their values (name -> value).

    Each gets its table default and :func:`descriptor`; an override (params file,
    ``-p``) of the wrong type or out of range raises rclpy's exception.
    """
    names = list(names)
    for name in names:
        node.declare_parameter(name, PARAMETERS[name].default,
                               descriptor(name, runtime=runtime))
    return {name: node.get_parameter(name).value for name in names}


def unknown_parameter_message(name: str, node_name: str = NODE_NAMES[LEARNER_NODE],
                              names: Iterable[str] = tuple(LEARNER_PARAMETERS)) -> str:
    """
    Return the WARN text for an override ``name`` that the node does not declare.

    The one text of :func:`elirl_ros.engine.params.unknown_parameter_message` (the
    offline learner warns with it too): names the closest real parameter of
    ``names``, case-insensitively (``hesian`` -> ``hessian``, ``Mu`` -> ``mu``);
    without a close one, lists every parameter.
    """
    return _unknown_parameter_message(name, node_name, names)


def undeclared_overrides(node: Any) -> List[str]:
    """
    Return the names of ``node``'s parameter overrides that it never declared.

    rclpy keeps the overrides of ``--params-file`` / ``-p`` that apply to the
    node (its name or ``/**``) and ignores undeclared ones silently; the ones
    rclpy itself declares (``use_sim_time``, ...) and ``qos_overrides.*`` are
    not reported.
    """
    overrides = getattr(node, '_parameter_overrides', None) or {}
    return [n for n in overrides
            if not node.has_parameter(n) and not n.startswith('qos_overrides.')]


def params_file_error(argv: List[str]) -> Optional[str]:
    """
    Return why a ``--params-file`` in the ROS arguments of ``argv`` cannot be read, or None.

    Checked before rclpy parses the arguments, whose own error is a traceback.
    """
    in_ros = False
    for k, a in enumerate(argv):
        if a == '--ros-args':
            in_ros = True
        elif a == '--':
            in_ros = False
        elif in_ros and a == '--params-file':
            if k + 1 >= len(argv):
                return '--params-file needs a file name'
            path = argv[k + 1]
            if not os.path.isfile(path):
                return f"params file '{path}' does not exist"
            if not os.access(path, os.R_OK):
                return f"params file '{path}' is not readable"
    return None


def params_files(argv: List[str]) -> List[str]:
    """Return the ``--params-file`` paths among the ROS arguments of ``argv``, in order."""
    out, in_ros = [], False
    for k, a in enumerate(argv):
        if a == '--ros-args':
            in_ros = True
        elif a == '--':
            in_ros = False
        elif in_ros and a == '--params-file' and k + 1 < len(argv):
            out.append(argv[k + 1])
    return out


def section_matches(key: str, fully_qualified_name: str) -> bool:
    """
    Whether a params-file section ``key`` applies to the node ``fully_qualified_name``.

    rcl's rule: a key without a leading ``/`` is taken from the root (``elirl_learner``
    is ``/elirl_learner``); ``*`` matches one name token, ``**`` any number of
    tokens (``/**`` every node, ``/**/elirl_learner`` that name in any namespace).
    """
    key = str(key)
    if not key.startswith('/'):
        key = '/' + key
    pattern = ''
    for token in key.strip('/').split('/'):
        if token == '**':
            pattern += '(/[^/]+)*'
        else:
            pattern += '/' + re.escape(token).replace(r'\*', '[^/]+')
    return re.fullmatch(pattern or '/', fully_qualified_name) is not None


def _meant_for(key: str, node_name: str) -> bool:
    """Whether a section's last name token is this node's name, a pattern of it or a typo."""
    import difflib

    last = str(key).rstrip('/').split('/')[-1]
    if last in ('*', '**') or section_matches('/' + last, '/' + node_name):
        return True
    return (last not in NODE_NAMES.values()
            and difflib.SequenceMatcher(None, last, node_name).ratio() >= 0.8)


def unmatched_sections_messages(argv: List[str], fully_qualified_name: str) -> List[str]:
    """
    Return a WARN text for each params-file section meant for this node that misses it.

    rclpy ignores a section that matches no node silently, so under a namespace
    a file keyed by the bare node name (``elirl_learner:`` for ``/cont/elirl_learner``)
    leaves every parameter at its default.  A section counts as meant for this
    node when its last name token is the node's name, a wildcard pattern of it or
    a near miss (``elirl_lerner``); sections for other nodes (the fitter, a
    driver in a shared launch file) are not reported.  Files that cannot be
    parsed, and top-level values that are not sections, are left to rclpy.
    """
    import yaml

    node_name = fully_qualified_name.rstrip('/').split('/')[-1]

    out = []
    for path in params_files(argv):
        try:
            with open(path) as fh:
                doc = yaml.safe_load(fh)
        except (OSError, yaml.YAMLError):
            continue
        if not isinstance(doc, dict):
            continue
        for key, body in doc.items():
            if (not isinstance(body, dict) or section_matches(key, fully_qualified_name)
                    or not _meant_for(key, node_name)):
                continue
            out.append(f"params file '{path}': section '{key}' matches no node here "
                       f"(this node is '{fully_qualified_name}'), so its "
                       f"{len(body.get('ros__parameters') or {})} parameters are ignored; "
                       "key the section '/**' (every node) or "
                       f"'{fully_qualified_name}'")
    return out
