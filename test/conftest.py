"""
Test-run set-up shared by every test in test/.

- Puts ``test/`` and the repo root on ``sys.path`` (so ``import ros_helpers`` and
  ``import elirl_ros`` work whatever pytest's import mode or the cwd).
- Isolates ROS 2 traffic: one ``ROS_DOMAIN_ID`` per test run and
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, set in ``os.environ`` before any
  test imports rclpy, so this process and every child it starts use them. The
  domain (1..100) starts from the pid and is reserved with an exclusive lock on
  ``$TMPDIR/elirl_ros_test_domain_<id>.lock`` held for the whole run, so
  concurrent runs on one machine never share a domain. Set
  ``ELIRL_TEST_DOMAIN_ID`` to choose the domain yourself.
- Offers a ``ros_context`` fixture: a private, initialised rclpy Context.
"""

import fcntl
import os
import sys
import tempfile

import pytest

_TEST_DIR = os.path.dirname(os.path.abspath(__file__))
for _p in (_TEST_DIR, os.path.dirname(_TEST_DIR)):
    if _p not in sys.path:
        sys.path.insert(0, _p)

_DOMAIN_LOCK = None  # file descriptor held open (and locked) for the whole run


def _reserve_domain_id():
    """Return a ROS domain id in 1..100 that no other test run on this machine holds."""
    global _DOMAIN_LOCK
    start = os.getpid() % 100
    for k in range(100):
        domain = 1 + (start + k) % 100
        path = os.path.join(tempfile.gettempdir(), f'elirl_ros_test_domain_{domain}.lock')
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _DOMAIN_LOCK = fd
        return domain
    return 1 + start  # all 100 held: share one rather than fail


os.environ['ROS_DOMAIN_ID'] = os.environ.get('ELIRL_TEST_DOMAIN_ID') or str(_reserve_domain_id())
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
