"""
Service replies a fresh client does not lose (``elirl_ros.node.services``).

The wait itself is checked against a stand-in graph (the race it closes, a
server that has not yet discovered a client's response reader, cannot be
produced on demand); the guarding of every service, rclpy's parameter services
included, against real learner and fitter nodes.
"""

import time

import pytest

from elirl_ros.node import services


class FakeGraph:
    """A node whose graph shows ``writers`` request writers and a growing reader count."""

    def __init__(self, writers, readers):
        self.writers, self.readers = writers, list(readers)
        self.warnings = []
        self.services = []

    def get_publishers_info_by_topic(self, topic, no_mangle):
        assert topic == 'rq/n/srvRequest' and no_mangle
        return [object()] * self.writers

    def get_subscriptions_info_by_topic(self, topic, no_mangle):
        assert topic == 'rr/n/srvReply' and no_mangle
        n = self.readers.pop(0) if len(self.readers) > 1 else self.readers[0]
        return [object()] * n

    def get_logger(self):
        return self

    def warning(self, text):
        self.warnings.append(text)


def test_await_returns_once_every_client_can_receive_its_reply():
    g = FakeGraph(writers=2, readers=[0, 1, 1, 2])
    t0 = time.monotonic()
    assert services.await_reply_readers(g, '/n/srv', wait_s=5.0)
    assert time.monotonic() - t0 < 1.0 and g.readers == [2] and not g.warnings


def test_await_gives_up_after_the_wait_and_says_why():
    g = FakeGraph(writers=2, readers=[1])
    t0 = time.monotonic()
    assert not services.await_reply_readers(g, '/n/srv', wait_s=0.2)
    assert 0.2 <= time.monotonic() - t0 < 2.0
    assert g.warnings == ['/n/srv: 2 client request writer(s) but only 1 response reader(s) '
                          'discovered after 0.2 s; answering anyway']


def test_guard_wraps_each_service_once_and_waits_before_answering():
    class Srv:
        def __init__(self, name):
            self.service_name, self.callback = name, self.answer

        def answer(self, request, response):
            order.append('answer')
            return (request, response)

    order = []
    g = FakeGraph(writers=1, readers=[1])
    g.services = [Srv('/n/srv'), Srv('/n/other')]
    waited = []
    real = services.await_reply_readers
    try:
        services.await_reply_readers = lambda node, name, wait_s, logger: (
            waited.append((name, wait_s)), order.append('wait'))
        assert services.guard_replies(g, wait_s=1.5) == ['/n/other', '/n/srv']
        assert services.guard_replies(g) == []                  # already guarded
        assert g.services[0].callback('req', 'resp') == ('req', 'resp')
    finally:
        services.await_reply_readers = real
    assert order == ['wait', 'answer'] and waited == [('/n/srv', 1.5)]


PARAMETER_SERVICES = ('describe_parameters', 'get_parameter_types', 'get_parameters',
                      'list_parameters', 'set_parameters', 'set_parameters_atomically')


@pytest.mark.parametrize('which', ['learner', 'fitter'])
def test_every_service_of_the_nodes_is_guarded(which):
    """Every service is guarded, rclpy's parameter services too (CI lost their replies)."""
    from ros_helpers import call_service, require_ros, ros_context, spin_until
    require_ros()
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor

    with ros_context() as ctx:
        if which == 'learner':
            from elirl_ros.node.learner import LearnerNode
            server = LearnerNode(context=ctx, node_name='guard_learner')
        else:
            from elirl_ros.node.fitter import FitterNode
            server = FitterNode(context=ctx, node_name='guard_fitter')
        try:
            node = server.node
            names = {s.service_name for s in node.services}
            fqn = node.get_fully_qualified_name()
            assert {f'{fqn}/{p}' for p in PARAMETER_SERVICES} <= names
            if which == 'learner':
                assert {'/get_task_reward', '/list_tasks', '/reoptimize',
                        '/save_knowledge_base'} <= names
            unguarded = [s.service_name for s in node.services
                         if not getattr(s.callback, 'elirl_guarded', False)]
            assert unguarded == []
            # a guarded parameter service still answers (served in this process)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            client_node = rclpy.create_node('guard_client', context=ctx)
            ex.add_node(client_node)
            cli = client_node.create_client(GetParameters, f'{fqn}/get_parameters')
            # the topics the wait reads are the client's endpoints (else it waits on 0 >= 0)
            name = f'{fqn}/get_parameters'
            assert spin_until(ex, lambda: node.get_publishers_info_by_topic(
                f'rq{name}Request', no_mangle=True), 30.0)
            assert spin_until(ex, lambda: services.await_reply_readers(node, name, 0.0), 30.0)
            assert len(node.get_subscriptions_info_by_topic(f'rr{name}Reply', no_mangle=True)) == 1
            resp = call_service(ex, cli, GetParameters.Request(names=['diagnostics_period']),
                                timeout=30.0)
            assert resp is not None and len(resp.values) == 1
            assert resp.values[0].double_value > 0
            ex.shutdown()
        finally:
            server.shutdown()
            server.destroy()
