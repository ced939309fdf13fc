"""Lifelong IRL learner node (PLACEHOLDER: smoke entry point only).

The real learner node replaces this module's body; ``main()`` stays the console
entry point (``ros2 run elirl_ros learner``). For now the node only proves that
the package installs and that rclpy, elirl_msgs and DDS work: it advertises the
``~/list_tasks`` service (elirl_msgs/srv/ListTasks, answering with no tasks),
latches an empty elirl_msgs/KnowledgeBase on ``knowledge_base`` and, with
``--smoke``, calls its own service once, prints what it did as one JSON line on
stdout and exits.
"""

import argparse
import json
import sys


def _parse(argv):
    parser = argparse.ArgumentParser(prog='learner', description=__doc__.splitlines()[0])
    parser.add_argument('--smoke', action='store_true',
                        help='start, call the own ListTasks service once, print JSON, exit')
    parser.add_argument('--timeout', type=float, default=20.0,
                        help='seconds to wait for the service in --smoke mode (default 20)')
    return parser.parse_args(argv)


def main(argv=None):
    """Run the (placeholder) learner node; ``--smoke`` runs one self-check and exits."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from elirl_msgs.msg import KnowledgeBase
    from elirl_msgs.srv import ListTasks

    argv = sys.argv if argv is None else argv
    args = _parse(rclpy.utilities.remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node = rclpy.create_node('elirl_learner')
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    kb_pub = node.create_publisher(KnowledgeBase, 'knowledge_base', latched)

    def on_list_tasks(request, response):
        response.version = 0
        return response

    srv = node.create_service(ListTasks, '~/list_tasks', on_list_tasks)
    service_name = node.resolve_service_name(srv.srv_name)
    kb = KnowledgeBase()
    kb.header.stamp = node.get_clock().now().to_msg()
    kb_pub.publish(kb)
    node.get_logger().info(f'placeholder learner up; service {service_name}')
    try:
        if args.smoke:
            report = _smoke(node, service_name, args.timeout)
            print(json.dumps(report), flush=True)
            return 0 if report['ok'] else 1
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def _smoke(node, service_name, timeout):
    """Call the node's own ListTasks service once; return a dict of what happened."""
    import rclpy
    from elirl_msgs.srv import ListTasks

    client = node.create_client(ListTasks, service_name)
    report = {'node': node.get_fully_qualified_name(), 'service': service_name, 'ok': False}
    if not client.wait_for_service(timeout_sec=timeout):
        report['error'] = f'service {service_name} not available after {timeout} s'
        return report
    future = client.call_async(ListTasks.Request())
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        report['error'] = f'no ListTasks response after {timeout} s'
        return report
    response = future.result()
    report.update(ok=True, task_ids=list(response.task_ids), version=int(response.version))
    return report


if __name__ == '__main__':
    sys.exit(main())
