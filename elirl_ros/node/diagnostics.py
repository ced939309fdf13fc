"""
The nodes' ``/diagnostics`` reports (``diagnostic_msgs/DiagnosticArray``).

:class:`Reporter` publishes a node's reports in the order they were built (the
learner's periodic timer and its worker both report); :func:`status` makes one
``DiagnosticStatus``; :func:`learner_status` is the learner's (the engine's
counters and the node's own, under the keys that ``replay`` and the tests read).
"""

import threading
from typing import Any, Callable, Dict, Mapping, Optional

from elirl_ros.engine import REJECT_REASONS

__all__ = ['NODE_REJECT_REASONS', 'Reporter', 'status', 'learner_status']

#: Node-level reject reasons (the engine's are in ``elirl_ros.engine.REJECT_REASONS``).
NODE_REJECT_REASONS = (
    'malformed_message',   # the message could not be converted to an engine record
    'queue_overflow',      # more than max_queued_messages waiting for the worker
)


def status(name: str, level: int, message: str, values: Mapping[str, Any]) -> Any:
    """Return a ``DiagnosticStatus`` with ``values`` as its key-value pairs (``str(value)``)."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
    out = DiagnosticStatus()
    out.level = bytes([level])
    out.name = name
    out.hardware_id = ''
    out.message = message
    out.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    return out


def learner_status(name: str, stats: Mapping[str, Any], level: int, *, fit_workers: int,
                   queued: int, batches: int, task_publishers: int,
                   demonstration_publishers: int, busy_seconds: float,
                   last_fit_seconds: float, knowledge_base: str) -> Any:
    """
    Return the learner's ``DiagnosticStatus``: engine ``stats`` and the node's counters.

    ``stats`` is the snapshot's (the engine's ``stats()`` merged with the node's
    rejects); a save error makes the level ERROR (2) whatever ``level`` says. With
    ``select_configuration`` on, ``selection.serving`` names the served configuration
    and ``selection.total.<name>`` is each configuration's summed held-out NLL (nats;
    ``single-task`` included), with ``selection.scored_tasks``,
    ``selection.unscored_tasks`` and ``selection.revisits``.
    """
    s = stats
    if s.get('save_error'):
        level = 2
    values: Dict[str, Any] = {
        'tasks': s['tasks'], 'tasks_with_reward': s['tasks_with_reward'],
        'demonstrations_accepted': s['demos_accepted'],
        'demonstrations_pending': s['demos_pending'],
        'demonstrations_buffered': s['demos_buffered'],
        'fits': s['fits'], 'version': s['version'],
        'fits_accepted': s['fits_accepted'], 'fits_buffered': s['fits_buffered'],
        'fit_workers': fit_workers,
        'rejected_total': s['rejected_total'],
        'queued_messages': queued, 'batches': batches,
        # publishers matched with the subscriptions (0: nothing can arrive yet)
        'task_publishers': task_publishers,
        'demonstration_publishers': demonstration_publishers,
        'busy_seconds': busy_seconds,
        'last_fit_seconds': last_fit_seconds,
        'knowledge_base': knowledge_base,
        'last_error': s['last_error'],
        'save_error': s.get('save_error', ''),
        'save_failures': s.get('save_failures', 0),
        'solver_fallbacks': s.get('solver_fallbacks', 0),
    }
    for reason in REJECT_REASONS + NODE_REJECT_REASONS:
        values[f'rejects.{reason}'] = s['rejects'].get(reason, 0)
    selection = s.get('selection')
    if selection:   # select_configuration: which configuration serves, and every total
        values['selection.serving'] = selection['serving']
        values['selection.scored_tasks'] = selection['scored']
        values['selection.unscored_tasks'] = selection['unscored']
        values['selection.revisits'] = selection['revisits']
        for name, total in selection['totals'].items():
            values[f'selection.total.{name}'] = total
    if level == 0:
        message = f'ok: {s["tasks"]} tasks, {s["fits"]} fits'
    elif s.get('save_error'):
        message = s['save_error']
    else:
        message = s['last_error'] or 'rejected input'
    return status(name, level, message, values)


class Reporter:
    """
    Publishes one node's reports on ``/diagnostics``, each in the order it was built.

    ``build(level)`` returns the ``DiagnosticStatus`` (``level`` None: the node's
    own); ``publisher`` publishes ``array_type`` messages (``DiagnosticArray``).
    A report is built and published under one lock: a report built from an older
    snapshot must never go out after a newer one (the counters a client reads
    would go backwards). ``pub_lock``, shared with the node's other publications,
    is taken inside it.
    """

    def __init__(self, node: Any, publisher: Any, build: Callable[[Optional[int]], Any],
                 array_type: Any, pub_lock: Optional[Any] = None) -> None:
        self.node = node
        self.publisher = publisher
        self._build = build
        self._array_type = array_type
        self._lock = threading.Lock()
        self._pub_lock = pub_lock if pub_lock is not None else threading.Lock()

    def publish(self, level: Optional[int] = None) -> None:
        """Build one report (at ``level``, None: the node's own) and publish it."""
        with self._lock:
            msg = self._array_type()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.status = [self._build(level)]
            with self._pub_lock:
                self.publisher.publish(msg)
