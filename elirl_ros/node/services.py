"""
Service replies that a fresh client does not lose: wait for its response reader.

rmw_fastrtps writes a service's response only to the client's response reader
once the server's reply writer has matched it, and waits just the writer's
``max_blocking_time`` (100 ms) for that; after it, rclpy logs ``failed to send
response (timeout): client will not receive response`` and the client waits
forever. A request can arrive before the server has discovered the client's
response reader: discovery is two one-way announcements, and a client's
``service_is_ready`` sees only its own side. A fresh client on a loaded machine
(every ``ros2 param set``, ``ros2 service call``) hits it: CI lost replies of the
learner's ``reoptimize`` (before its callbacks waited) and of rclpy's own
``set_parameters`` (before the parameter services waited too).

:func:`guard_replies` wraps the callback of every service of a node, its own and
the parameter services rclpy creates, so it first waits (at most
:data:`REPLY_DISCOVERY_WAIT_S`) until the node's graph shows as many readers on
the service's reply topic as writers on its request topic.
"""

import functools
import time

#: Longest wait of a service callback for the client's response reader (seconds).
REPLY_DISCOVERY_WAIT_S = 5.0
#: Poll period of that wait (seconds).
_POLL_S = 0.005


def await_reply_readers(node, service_name, wait_s=REPLY_DISCOVERY_WAIT_S, logger=None):
    """
    Wait until every client that can send ``service_name`` a request can receive a reply.

    The node's graph must show as many readers on the reply topic (``rr<name>Reply``:
    each client's response reader) as writers on the request topic
    (``rq<name>Request``). Gives up after ``wait_s`` seconds (the answer is then
    sent anyway, with a warning on ``logger``).

    Parameters
    ----------
    node : rclpy.node.Node
        The server's node (its graph is read).
    service_name : str
        The fully qualified service name (``Service.service_name``).
    wait_s : float
        Longest wait, seconds.
    logger : rclpy logger or None
        Where the give-up warning goes (``node.get_logger()`` if None).

    Returns
    -------
    bool
        Whether the counts matched within ``wait_s``.

    """
    deadline = time.monotonic() + wait_s
    while True:
        writers = len(node.get_publishers_info_by_topic(f'rq{service_name}Request',
                                                        no_mangle=True))
        readers = len(node.get_subscriptions_info_by_topic(f'rr{service_name}Reply',
                                                           no_mangle=True))
        if readers >= writers:
            return True
        if time.monotonic() >= deadline:
            (logger or node.get_logger()).warning(
                f'{service_name}: {writers} client request writer(s) but only {readers} '
                f'response reader(s) discovered after {wait_s} s; answering anyway')
            return False
        time.sleep(_POLL_S)


def guard_replies(node, wait_s=REPLY_DISCOVERY_WAIT_S, logger=None):
    """
    Make every service of ``node`` wait for its client's response reader first.

    Wraps ``Service.callback`` of each service the node has now (call it after
    the last ``create_service``); a service already guarded is left as it is.

    Parameters
    ----------
    node : rclpy.node.Node
        The server's node.
    wait_s : float
        Longest wait per request, seconds (:func:`await_reply_readers`).
    logger : rclpy logger or None
        As :func:`await_reply_readers`.

    Returns
    -------
    list of str
        The names of the services guarded by this call, sorted.

    """
    guarded = []
    for srv in node.services:
        if getattr(srv.callback, 'elirl_guarded', False):
            continue
        srv.callback = _guarded(srv.callback, node, srv.service_name, wait_s, logger)
        guarded.append(srv.service_name)
    return sorted(guarded)


def _guarded(callback, node, service_name, wait_s, logger):
    @functools.wraps(callback)
    def answer(request, response):
        await_reply_readers(node, service_name, wait_s, logger)
        return callback(request, response)

    setattr(answer, 'elirl_guarded', True)     # guard_replies skips it next time
    return answer
