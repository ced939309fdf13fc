"""
DDS on loopback between processes: elirl_msgs topics and services work end to end.

Each test starts TWO child processes (publisher/subscriber, server/client) that
talk over DDS in this run's private ROS_DOMAIN_ID (see conftest.py). Publishers
wait for matched subscribers and for acknowledgement, QoS is reliable and
transient_local, and every wait polls a real condition with a bound.
"""

import os

import pytest

from ros_helpers import message_to_dict, require_ros, spawn_python

require_ros()

N_MESSAGES = 25
TIMEOUT = 30.0
# names unique to this run: even a run that shared our domain could not interfere
SUFFIX = f'_{os.getpid()}'

SUBSCRIBER = r'''
import sys
import rclpy
from ros_helpers import emit, message_to_dict, reliable_qos, spin_until, wait_for_publishers
from elirl_msgs.msg import Demonstration

topic, n, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rclpy.init()
node = rclpy.create_node('toolchain_subscriber')
got = []
sub = node.create_subscription(Demonstration, topic, got.append,
                               reliable_qos(depth=n, transient_local=True))
emit('ready', node=node.get_fully_qualified_name())
matched = wait_for_publishers(sub, 1, timeout)
complete = spin_until(node, lambda: len(got) >= n, timeout)
# anything beyond n would be a duplicate: give it a chance to show up
spin_until(node, lambda: len(got) > n, 0.2)
emit('done', matched=matched, complete=complete, count=len(got),
     messages=[message_to_dict(m) for m in got])
node.destroy_node()
rclpy.shutdown()
'''

PUBLISHER = r'''
import sys
import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from ros_helpers import emit, reliable_qos, sample_demonstration, wait_for_subscribers
from elirl_msgs.msg import Demonstration

topic, n, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rclpy.init()
node = rclpy.create_node('toolchain_publisher')
pub = node.create_publisher(Demonstration, topic, reliable_qos(depth=n, transient_local=True))
matched = wait_for_subscribers(pub, 1, timeout)
for i in range(n):
    pub.publish(sample_demonstration(i))
acked = pub.wait_for_all_acked(Duration(seconds=timeout))
emit('sent', matched=matched, acked=acked, count=n)
try:
    rclpy.spin(node)  # keep the writer (and its history) alive until stopped
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''

SERVER = r'''
import rclpy
from rclpy.executors import ExternalShutdownException
from ros_helpers import emit
from elirl_msgs.srv import GetTaskReward

import sys

THETA = {'task-a': [1.0, -2.0, 0.5]}
FEATURES = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 2.0]]   # phi(s), 3 states
calls = []


def handle(request, response):
    calls.append(request.task_id)
    theta = THETA.get(request.task_id)
    if theta is None:
        response.found = False
        response.message = f'unknown task_id {request.task_id!r}'
        return response
    response.found = True
    response.reward.task_id = request.task_id
    response.reward.theta = theta
    response.reward.num_demonstrations = 4
    response.reward.version = 11
    response.state_rewards = [sum(f * t for f, t in zip(phi, theta)) for phi in FEATURES]
    return response


rclpy.init()
node = rclpy.create_node('toolchain_server')
srv = node.create_service(GetTaskReward, sys.argv[1], handle)
emit('ready', service=srv.srv_name)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
'''

CLIENT = r'''
import sys
import rclpy
from ros_helpers import call_service, emit, message_to_dict
from elirl_msgs.srv import GetTaskReward

service, timeout = sys.argv[1], float(sys.argv[2])
rclpy.init()
node = rclpy.create_node('toolchain_client')
client = node.create_client(GetTaskReward, service)
available = client.wait_for_service(timeout_sec=timeout)
results = {}
if available:
    for task_id in ('task-a', 'nope'):
        resp = call_service(node, client, GetTaskReward.Request(task_id=task_id), timeout)
        results[task_id] = None if resp is None else message_to_dict(resp)
emit('done', available=available, results=results)
node.destroy_node()
rclpy.shutdown()
'''


@pytest.mark.ros
def test_demonstrations_cross_process_nothing_lost():
    topic = 'toolchain_demos' + SUFFIX
    with spawn_python(SUBSCRIBER, topic, N_MESSAGES, TIMEOUT, name='subscriber') as sub:
        sub.wait_event('ready', TIMEOUT)
        with spawn_python(PUBLISHER, topic, N_MESSAGES, TIMEOUT, name='publisher') as pub:
            sent = pub.wait_event('sent', TIMEOUT + 10)
            done = sub.wait_event('done', 2 * TIMEOUT + 10)
        assert sub.wait(TIMEOUT) == 0, sub.describe()
    assert sent['matched'] and sent['acked'], sent
    assert done['matched'] and done['complete'], {k: v for k, v in done.items() if k != 'messages'}
    assert done['count'] == N_MESSAGES

    from ros_helpers import sample_demonstration
    expected = [message_to_dict(sample_demonstration(i)) for i in range(N_MESSAGES)]
    assert done['messages'] == expected  # every field, in order, nothing lost or repeated


@pytest.mark.ros
def test_get_task_reward_service_cross_process():
    service = 'toolchain_get_task_reward' + SUFFIX
    with spawn_python(SERVER, service, name='server') as server:
        server.wait_event('ready', TIMEOUT)
        with spawn_python(CLIENT, service, TIMEOUT, name='client') as client:
            done = client.wait_event('done', 3 * TIMEOUT)
            assert client.wait(TIMEOUT) == 0, client.describe()
    assert done['available'], done
    hit, miss = done['results']['task-a'], done['results']['nope']
    assert hit is not None and miss is not None, done
    assert hit['found'] is True and hit['message'] == ''
    assert hit['reward']['task_id'] == 'task-a'
    assert hit['reward']['theta'] == [1.0, -2.0, 0.5]
    assert hit['reward']['version'] == 11
    assert hit['state_rewards'] == [1.0, -2.0, 0.0]  # phi(s)^T theta per state
    assert miss['found'] is False
    assert "unknown task_id 'nope'" in miss['message']


def test_ros_context_destroys_the_nodes_a_failed_test_left_behind():
    """
    A test that fails inside ``ros_context`` leaves no DDS participant behind.

    The traceback keeps the failed test's node alive; before ``ros_context``
    destroyed its nodes, the node's latched ``tasks`` publisher went on feeding the
    learners of later tests.
    """
    import rclpy
    from elirl_msgs.msg import Demonstration

    from ros_helpers import ros_context, wait_until
    topic = f'leak_check{SUFFIX}'
    kept = []
    with pytest.raises(AssertionError):
        with ros_context() as ctx:
            node = rclpy.create_node('leaky_test_node', context=ctx)
            kept.append(node)                       # as a traceback's frame would
            node.create_publisher(Demonstration, topic, 1)
            assert False, 'the test fails here'
    with ros_context() as ctx:
        observer = rclpy.create_node('leak_observer', context=ctx)
        # a live participant in this process is discovered well within 3 s
        assert not wait_until(lambda: observer.count_publishers(topic) > 0, 3.0)
