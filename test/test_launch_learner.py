"""
launch_testing integration test of ``learner.launch.py`` (the ROS convention).

launch_testing's pytest plugin (installed with the ros2 CLI, see
``test/ros_helpers.py::require_ros2``) collects this module because it defines
``generate_test_description``: it launches the installed launch file in the
namespace ``/lt``, runs the active tests while it runs (the learner answers
``list_tasks``; the params file's values are in effect), shuts it down with SIGINT
and runs the post-shutdown tests (every process exited 0). Without launch_testing
the module is skipped.
"""

import importlib.util
import os
import unittest

import pytest

# Without launch_testing its pytest plugin is absent too and this is a plain module:
# a module-level skip is fine there. With it, the plugin collects this module through
# generate_test_description, and a module-level skip raised during that collection
# ends the whole pytest run with "found no collectors" (0 tests): so the other
# requirement (elirl_msgs and elirl_ros built) is checked per test instead.
launch_testing = pytest.importorskip(
    'launch_testing', reason='launch_testing is not installed: tools/setup.sh installs it '
                             'with the ros2 CLI when ../shared/ros2cli exists')
import launch  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
from launch.launch_description_sources import PythonLaunchDescriptionSource  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli, pytest.mark.slow]

NAMESPACE = 'lt'


def _not_built():
    """Why the launch cannot run here (elirl_msgs or elirl_ros not built), or ''."""
    if importlib.util.find_spec('elirl_msgs') is None:
        return 'elirl_msgs not built: run make setup'
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    try:
        get_package_share_directory('elirl_ros')
    except PackageNotFoundError:
        return 'elirl_ros is not installed in AMENT_PREFIX_PATH: run make setup'
    return ''


NOT_BUILT = _not_built()


@pytest.mark.launch_test
def generate_test_description():
    """Include the installed learner.launch.py under /lt, then signal ReadyToTest."""
    if NOT_BUILT:                  # at run time: this test skips, the run goes on
        pytest.skip(NOT_BUILT)
    from ament_index_python.packages import get_package_share_directory
    share = get_package_share_directory('elirl_ros')
    learner = launch.actions.IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(share, 'launch', 'learner.launch.py')),
        launch_arguments={'namespace': NAMESPACE, 'log_level': 'info'}.items())
    return launch.LaunchDescription([learner, launch_testing.actions.ReadyToTest()])


class TestLearnerRuns(unittest.TestCase):
    """Active tests: run while the launched learner runs."""

    def test_learner_up_and_answers_list_tasks(self, proc_output):
        """The learner logs its start-up line and answers /lt/list_tasks."""
        proc_output.assertWaitFor('learner up: k=5', timeout=60, stream='stderr')
        import rclpy
        from elirl_msgs.srv import ListTasks
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        try:
            node = rclpy.create_node('lt_client', context=ctx)
            client = node.create_client(ListTasks, f'/{NAMESPACE}/list_tasks')
            from rclpy.executors import SingleThreadedExecutor
            from ros_helpers import call_service
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            listing = call_service(ex, client, ListTasks.Request(), 60.0)
            self.assertIsNotNone(listing, 'no response from list_tasks')
            self.assertEqual(list(listing.task_ids), [])
            self.assertEqual(listing.version, 0)
            ex.shutdown()
            node.destroy_node()
        finally:
            rclpy.shutdown(context=ctx)


@launch_testing.post_shutdown_test()
class TestLearnerStopsCleanly(unittest.TestCase):
    """Post-shutdown tests: the learner stopped cleanly on launch's SIGINT."""

    def test_exit_codes(self, proc_info):
        """Every launched process exited with status 0."""
        launch_testing.asserts.assertExitCodes(proc_info)

    def test_no_traceback(self, proc_output):
        """Nothing the learner wrote is a traceback."""
        for out in proc_output:
            self.assertNotIn('Traceback', out.text.decode(errors='replace'))
