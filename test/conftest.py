"""Test-run set-up shared by every test in test/.

- Puts ``test/`` and the repo root on ``sys.path`` (so ``import ros_helpers`` and
  ``import elirl_ros`` work whatever pytest's import mode or the cwd).
- Isolates ROS 2 traffic: one ``ROS_DOMAIN_ID`` per test run, derived from the
  pid (1..100), and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, set in
  ``os.environ`` before any test imports rclpy, so this process and every child
  it starts use them and concurrent runs never hear each other. Set
  ``ELIRL_TEST_DOMAIN_ID`` to choose the domain yourself.
- Offers a ``ros_context`` fixture: a private, initialised rclpy Context.
"""

import os
import sys

import pytest

_TEST_DIR = os.path.dirname(os.path.abspath(__file__))
for _p in (_TEST_DIR, os.path.dirname(_TEST_DIR)):
    if _p not in sys.path:
        sys.path.insert(0, _p)

os.environ['ROS_DOMAIN_ID'] = os.environ.get('ELIRL_TEST_DOMAIN_ID') or str(1 + os.getpid() % 100)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_STATIC_PEERS', None)
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')


def pytest_report_header(config):
    """Show the ROS isolation settings in pytest's header."""
    return (f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")


@pytest.fixture
def ros_context():
    """Yield a private initialised ``rclpy.Context`` (skips when rclpy is missing)."""
    import ros_helpers

    ros_helpers.require_ros()
    with ros_helpers.ros_context() as ctx:
        yield ctx
