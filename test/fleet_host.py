"""
One "host" of the network-namespace fleet test (test_node_fleet_netns.py), run inside a netns.

    python fleet_host.py tasks BAG N_SUBSCRIBERS TIMEOUT
        publish the bag's task descriptions on /fleet/tasks (latched), once N
        subscriptions matched; then follow /fleet/list_tasks until every task has
        all its demonstrations fitted; print one JSON line with the listing.
    python fleet_host.py robot BAG NAMESPACE [--pause-after K] TASK_ID [TASK_ID ...]
        publish the demonstrations of the named tasks on NAMESPACE/demonstrations,
        one every 0.5 s once the fitter matched; print a JSON line per message.
        With --pause-after K: after K demonstrations (all acknowledged) print
        ``paused`` and wait for a line on stdin (the test restarts the fitter),
        then go on from a fresh participant once the (new) fitter matched it:
        demonstrations are volatile, a sender waits for the restarted fitter.
"""

import json
import sys
import time


def _node(name):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    return node, ex


def _spin_until(ex, pred, timeout):
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    return pred()


def emit(event, **kw):
    print(json.dumps({'event': event, **kw}), flush=True)


def tasks(bag, n_subs, timeout):
    from elirl_msgs.msg import TaskDescription
    from elirl_msgs.srv import ListTasks

    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.node import qos
    node, ex = _node('fleet_tasks')
    pub = node.create_publisher(TaskDescription, '/fleet/tasks', qos.tasks_qos())
    ok = _spin_until(ex, lambda: pub.get_subscription_count() >= n_subs, timeout)
    emit('matched', ok=ok, subscriptions=pub.get_subscription_count())
    expected = {}
    with BagReader(bag) as r:
        for m in r.messages():
            if m.type_name.endswith('TaskDescription'):
                pub.publish(m.data)
            elif m.type_name.endswith('Demonstration'):
                from rclpy.serialization import deserialize_message
                from elirl_msgs.msg import Demonstration
                tid = deserialize_message(m.data, Demonstration).task_id
                expected[tid] = expected.get(tid, 0) + 1
    emit('published', tasks=len(expected))
    cli = node.create_client(ListTasks, '/fleet/list_tasks')
    deadline = time.monotonic() + timeout
    res = None
    while time.monotonic() < deadline:
        if cli.service_is_ready():
            fut = cli.call_async(ListTasks.Request())
            _spin_until(ex, fut.done, 10.0)
            res = fut.result() if fut.done() else None
            if res is not None:
                got = dict(zip(res.task_ids, res.num_demonstrations))
                if all(got.get(t) == n for t, n in expected.items()) and all(res.has_reward):
                    break
        ex.spin_once(timeout_sec=0.5)
    listing = {} if res is None else dict(zip(res.task_ids, map(int, res.num_demonstrations)))
    emit('done', expected=expected, listing=listing,
         version=None if res is None else int(res.version))


def robot(bag, namespace, task_ids, pause_after=None):
    import rclpy
    from elirl_msgs.msg import Demonstration
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.serialization import deserialize_message

    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.node import qos
    node, ex = _node('fleet_robot')
    pub = node.create_publisher(Demonstration, f'{namespace}/demonstrations',
                                qos.demonstrations_qos())
    ok = _spin_until(ex, lambda: pub.get_subscription_count() >= 1, 60.0)
    emit('matched', ok=ok)
    i = 0
    with BagReader(bag) as r:
        for m in r.messages():
            if not m.type_name.endswith('Demonstration'):
                continue
            if deserialize_message(m.data, Demonstration).task_id not in task_ids:
                continue
            if i == pause_after:
                emit('paused', acked=bool(pub.wait_for_all_acked(Duration(seconds=60))))
                sys.stdin.readline()
                # a fresh participant: the old one still counts the killed fitter's
                # reader as matched until its lease expires
                ctx = rclpy.Context()
                rclpy.init(context=ctx)
                node = rclpy.create_node('fleet_robot_b', context=ctx)
                ex = SingleThreadedExecutor(context=ctx)
                ex.add_node(node)
                pub = node.create_publisher(Demonstration, f'{namespace}/demonstrations',
                                            qos.demonstrations_qos())
                ok = _spin_until(ex, lambda: pub.get_subscription_count() >= 1, 60.0)
                emit('matched', ok=ok)
            pub.publish(m.data)
            emit('sent', i=i)
            i += 1
            _spin_until(ex, lambda: False, 0.5)
    # stay until every sample is acknowledged (a link may be down for a while)
    acked = pub.wait_for_all_acked(Duration(seconds=60))
    emit('done', sent=i, acked=bool(acked))


if __name__ == '__main__':
    mode = sys.argv[1]
    if mode == 'tasks':
        tasks(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]))
    else:
        rest, pause = sys.argv[4:], None
        if rest[:1] == ['--pause-after']:
            pause, rest = int(rest[1]), rest[2:]
        robot(sys.argv[2], sys.argv[3], set(rest), pause)
