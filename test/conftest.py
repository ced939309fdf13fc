"""
Test-run set-up shared by every test in test/.

- Puts ``test/`` and the repo root on ``sys.path`` (so ``import ros_helpers`` and
  ``import elirl_ros`` work whatever pytest's import mode or the cwd).
- Isolates ROS 2 traffic: one ``ROS_DOMAIN_ID`` per test run and
  loopback-only traffic (next item), set in ``os.environ`` before any
  test imports rclpy, so this process and every child it starts use them. The
  domain (1..100) starts from the pid and is reserved with an exclusive lock on
  ``$TMPDIR/elirl_ros_test_domain_<id>.lock`` held for the whole run, so
  concurrent runs on one machine never share a domain. Set
  ``ELIRL_TEST_DOMAIN_ID`` to choose the domain yourself.
- Runs every participant of the run over UDPv4 on 127.0.0.1 only, without Fast
  DDS's shared-memory transport: ``FASTRTPS_DEFAULT_PROFILES_FILE`` is
  ``config/fastdds_udp_loopback.xml`` (unicast discovery on loopback, no multicast,
  no socket on another interface) and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``,
  because rmw_fastrtps's LOCALHOST mode replaces a profile's transports with
  shared memory + UDP. The tests SIGKILL learners, fitters and recorders on
  purpose, and Fast DDS 2.14's shared memory does not survive a peer killed while
  it holds a port's interprocess mutex: a later participant then hung in
  ``destroy_node`` (CI, under ``ros2 launch``) or crashed there (a SIGSEGV in
  ``SharedMemTransport::CloseInputChannel`` -> ``interprocess_mutex::lock``, in the
  soak), and one hung at start-up on a port file that a killed process had left
  unsized. ``ELIRL_TEST_TRANSPORTS=SHM`` runs the tests as before, with
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and Fast DDS's shared memory; the
  tests about shared memory choose that for their own children
  (:func:`ros_helpers.shm_env`).
- Removes Fast DDS's zombie shared-memory segments and ports at the start of the
  run (``fastdds shm clean``, from the ROS wheels: only those whose owner process
  is dead). The tests SIGKILL learners, fitters and recorders on purpose, and each
  killed process leaves its segments in /dev/shm; thousands of them had piled up
  on the development machine, and a new participant then hung for good in
  ``rclpy.create_node`` (spin-waiting in ``SharedMemGlobal::open_port_internal``)
  and several ROS tests timed out. The unsized ones, the cause of that hang, are
  also removed before every child and in-process participant starts
  (``ros_helpers.remove_unsized_shm``).
- Fails the test (or, for a module fixture's child, the run) during which a child
  process started through ``ros_helpers`` died of a fatal signal (a segfault at
  shutdown, say), with the child's stderr: the tests stop children with SIGINT,
  SIGTERM or SIGKILL, so a passing test must not hide a crash.
- Offers a ``ros_context`` fixture: a private, initialised rclpy Context.
- Marks ``slow`` the tests that ``test/slow_tests.txt`` lists: measured at >= 1 s
  (``tools/slow_tests.py``), so ``make test-fast`` leaves them out.
"""

import os
import subprocess
import sys

import pytest

_TEST_DIR = os.path.dirname(os.path.abspath(__file__))
for _p in (_TEST_DIR, os.path.dirname(_TEST_DIR)):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import ros_helpers  # noqa: E402  (test/ is on sys.path from here on)

_DOMAIN_LOCK = None  # file descriptor held open (and locked) for the whole run


def _reserve_domain_id():
    """Return a ROS domain id in 1..100 that no other test run on this machine holds."""
    global _DOMAIN_LOCK
    domain, _DOMAIN_LOCK = ros_helpers.reserve_domain_id(os.getpid())
    return domain


os.environ['ROS_DOMAIN_ID'] = os.environ.get('ELIRL_TEST_DOMAIN_ID') or str(_reserve_domain_id())
os.environ.pop('ROS_STATIC_PEERS', None)
ros_helpers.transport_env(os.environ.get('ELIRL_TEST_TRANSPORTS') or 'UDP', os.environ)
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')


def _measured_slow():
    """Return the node ids ``test/slow_tests.txt`` lists (``tools/slow_tests.py``'s reader)."""
    import importlib.util
    path = os.path.join(os.path.dirname(_TEST_DIR), 'tools', 'slow_tests.py')
    spec = importlib.util.spec_from_file_location('elirl_slow_tests', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return set(module.read_list())


def pytest_collection_modifyitems(config, items):
    """Mark ``slow`` every test that ``test/slow_tests.txt`` lists (by measurement)."""
    slow = _measured_slow()
    for item in items:
        if item.nodeid in slow:
            item.add_marker(pytest.mark.slow)


def _clean_fastdds_shm():
    """
    Remove Fast DDS shared memory left by dead processes.

    ``fastdds shm clean`` (the ROS wheels' tool) removes zombie segments and ports
    whose lock file no live process holds; ``ros_helpers.remove_unsized_shm`` removes
    what it leaves.
    """
    import shutil
    import subprocess
    exe = os.path.join(os.path.dirname(sys.executable), 'fastdds')
    exe = exe if os.path.exists(exe) else shutil.which('fastdds')
    if exe is not None:
        try:
            subprocess.run([exe, 'shm', 'clean'], capture_output=True, timeout=120, check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
    ros_helpers.remove_unsized_shm()


def pytest_sessionstart(session):
    """Start every run without Fast DDS shared memory left by killed processes."""
    _clean_fastdds_shm()


def _take_crashes():
    import ros_helpers

    crashed, ros_helpers.CRASHED[:] = list(ros_helpers.CRASHED), []
    return crashed


@pytest.fixture(autouse=True)
def _no_child_crashed():
    """Fail the test if a child it started died of a fatal signal (ros_helpers.CRASHED)."""
    yield
    crashed = _take_crashes()
    if crashed:
        pytest.fail('a child process crashed during this test (or while the previous '
                    "module's fixtures were torn down):\n" + '\n\n'.join(crashed), pytrace=False)


def pytest_sessionfinish(session, exitstatus):
    """Stop this run's ros2 daemon; fail the run if a child crashed after its test."""
    _stop_ros2_daemon()
    crashed = _take_crashes()
    if crashed:
        sys.stderr.write('\nA child process crashed after its test had finished '
                         '(a module-scoped fixture\'s child):\n' + '\n\n'.join(crashed) + '\n')
        session.exitstatus = 1


def _stop_ros2_daemon():
    """Stop the ros2 daemon a ``ros2`` command of this run started (ros_helpers)."""
    helpers = sys.modules.get('ros_helpers')
    if helpers is None:
        return
    try:
        helpers.stop_ros2_daemon()
    except (OSError, subprocess.SubprocessError) as exc:
        sys.stderr.write(f'\nros2 daemon stop failed: {exc!r}\n')


def pytest_report_header(config):
    """Show the ROS isolation settings in pytest's header."""
    return (f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
            'FASTRTPS_DEFAULT_PROFILES_FILE='
            f"{os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '(none)')}")


@pytest.fixture
def ros_context():
    """Yield a private initialised ``rclpy.Context`` (skips when rclpy is missing)."""
    import ros_helpers

    ros_helpers.require_ros()
    with ros_helpers.ros_context() as ctx:
        yield ctx
