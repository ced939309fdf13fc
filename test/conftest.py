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
- Removes Fast DDS's zombie shared-memory segments and ports at the start of the
  run (``fastdds shm clean``, from the ROS wheels: only those whose owner process
  is dead). The tests SIGKILL learners, fitters and recorders on purpose, and each
  killed process leaves its segments in /dev/shm; thousands of them had piled up
  on the development machine, and a new participant then hung for good in
  ``rclpy.create_node`` (spin-waiting in ``SharedMemGlobal::open_port_internal``)
  and several ROS tests timed out.
- Fails the test (or, for a module fixture's child, the run) during which a child
  process started through ``ros_helpers`` died of a fatal signal (a segfault at
  shutdown, say), with the child's stderr: the tests stop children with SIGINT,
  SIGTERM or SIGKILL, so a passing test must not hide a crash.
- Offers a ``ros_context`` fixture: a private, initialised rclpy Context.
"""

import fcntl
import os
import subprocess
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


def _open_shm_files(shm_dir='/dev/shm'):
    """Return the paths under ``shm_dir`` some live process has open (from /proc/*/fd)."""
    prefix = os.path.join(os.path.realpath(shm_dir), '')
    held = set()
    for pid in os.listdir('/proc'):
        if not pid.isdigit():
            continue
        fd_dir = f'/proc/{pid}/fd'
        try:
            for fd in os.listdir(fd_dir):
                try:
                    target = os.readlink(f'{fd_dir}/{fd}')
                except OSError:
                    continue
                if target.startswith(prefix):
                    held.add(target)
        except OSError:
            continue
    return held


def _clean_fastdds_shm():
    """
    Remove Fast DDS shared memory left by dead processes.

    ``fastdds shm clean`` (the ROS wheels' tool) removes zombie segments and ports
    whose lock file no live process holds; :func:`_remove_unsized_shm` removes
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
    _remove_unsized_shm()


def _remove_unsized_shm(shm_dir='/dev/shm', min_age_s=30.0):
    """
    Remove Fast DDS segments and ports that were created but never sized; return them.

    ``fastdds shm clean`` leaves a segment whose creator was killed between
    creating and sizing it (0 or 1 byte, no lock file): a new participant opening
    that port spin-waits for its size forever. Such ``fastrtps_*`` files (not the
    ``*_el`` lock files) are removed when no process has them open and they are
    ``min_age_s`` seconds old (a live creator sizes its file at once).
    """
    import glob
    import time
    held = _open_shm_files(shm_dir)
    now = time.time()
    removed = []
    for path in glob.glob(os.path.join(shm_dir, 'fastrtps_*')):
        if path.endswith('_el') or os.path.realpath(path) in held:
            continue
        try:
            st = os.stat(path)
            if st.st_size <= 1 and now - st.st_mtime > min_age_s:
                os.unlink(path)
                removed.append(path)
        except OSError:
            continue
    return removed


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
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")


@pytest.fixture
def ros_context():
    """Yield a private initialised ``rclpy.Context`` (skips when rclpy is missing)."""
    import ros_helpers

    ros_helpers.require_ros()
    with ros_helpers.ros_context() as ctx:
        yield ctx
