"""
Fit a demonstration bag offline into a bag of fits: what ``fitter`` nodes would publish.

:func:`fit_bag` reads TaskDescription / Demonstration messages in recorded order,
runs a :class:`elirl_ros.engine.fitter.TaskFitter` with the engine's processing
rule (one step after every message) and writes a new bag with the task
descriptions (topic ``<ns>/tasks``) and the fits (``<ns>/task_fits``,
``elirl_msgs/msg/TaskFit``) in the order they were made, with the interface
table's QoS. Learning from that bag (``python -m elirl_ros.bag learn``) gives
the same rewards, bit for bit, as learning from the demonstration bag with the
same config; so does replaying it into a live learner.
"""

from __future__ import annotations

from typing import Any, Dict

from elirl_ros import interfaces
from elirl_ros.bag.mcap_io import BagReader, BagWriter
from elirl_ros.bag.qos import bag_profile
from elirl_ros.convert import demo_from_msg, fit_to_dict, task_spec_from_msg, task_spec_to_dict
from elirl_ros.engine import EngineConfig
from elirl_ros.engine.fitter import TaskFitter
from elirl_ros.interfaces import DEMO_TYPE, FIT_TYPE, TASK_TYPE

__all__ = ['fit_bag']


def fit_bag(src: str, dst: str, config: EngineConfig, *, fitter_id: str = 'offline',
            namespace: str = '/') -> Dict[str, Any]:
    """
    Write ``dst``: the descriptions and base-learner fits of the demonstrations in ``src``.

    Parameters
    ----------
    src, dst : str
        Input bag; output bag (must not exist: the writer refuses to overwrite).
    config : EngineConfig
        The base learner's parameters.
    fitter_id : str
        ``fitter_id`` of every fit.
    namespace : str
        Absolute namespace of the output topics ('/' or '/name').

    Returns
    -------
    dict
        ``tasks``, ``demos`` read, ``fits`` written, ``rejects`` of the fitter.

    """
    if not isinstance(namespace, str) or not namespace.startswith('/'):
        raise ValueError(f"namespace must be absolute ('/' or '/name'); got {namespace!r}")
    prefix = '' if namespace == '/' else namespace.rstrip('/')
    t_tasks = f'{prefix}/{interfaces.TOPICS["tasks"].name}'
    t_fits = f'{prefix}/{interfaces.TOPICS["task_fits"].name}'
    fitter = TaskFitter(config, fitter_id=fitter_id)
    counts = {'tasks': 0, 'demos': 0, 'fits': 0}
    with BagReader(src) as r, BagWriter(dst) as w:
        w.add_topic(t_tasks, TASK_TYPE, [bag_profile('tasks')])
        w.add_topic(t_fits, FIT_TYPE, [bag_profile('task_fits')])
        topics = [t for t, info in r.topics.items() if info.type_name in (TASK_TYPE, DEMO_TYPE)]
        last_ns = 0
        for m, msg in r.read_messages(topics):
            last_ns = max(last_ns, m.log_time_ns)
            if m.type_name == TASK_TYPE:
                spec = task_spec_from_msg(msg)
                fitter.submit_task(spec)
                w.write_message(t_tasks, task_spec_to_dict(spec, m.log_time_ns), m.log_time_ns)
                counts['tasks'] += 1
            else:
                fitter.submit_demo(demo_from_msg(msg))
                counts['demos'] += 1
            for fit in fitter.step():
                w.write_message(t_fits, fit_to_dict(fit), last_ns)
                counts['fits'] += 1
    counts['rejects'] = fitter.stats()['rejects']
    return counts
