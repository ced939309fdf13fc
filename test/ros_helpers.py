"""
Helpers for tests that run ROS 2 nodes, in this process or in child processes.

Import from a test (``test/`` is on ``sys.path`` via ``test/conftest.py``)::

    from ros_helpers import RosProcess, require_ros, spawn_python

and from a child started with :func:`spawn_python` (its ``PYTHONPATH`` includes
``test/``)::

    from ros_helpers import emit, reliable_qos, spin_until, wait_for_subscribers

Conventions
-----------
- Children report to the test as JSON lines on stdout, each an object with an
  ``"event"`` key (:func:`emit`); anything else they print is kept as text.
- Every wait is bounded and polls a real condition (matched subscribers, a
  service being available, a count of received messages); none is a sleep.
- The environment (``ROS_DOMAIN_ID`` per test run, UDPv4 on 127.0.0.1 only:
  :func:`transport_env`) is set by ``test/conftest.py`` in ``os.environ``, so
  children inherit it; :func:`ros_env` adds ``test/`` and the repo root to
  ``PYTHONPATH``.

This module imports neither rclpy nor pytest at import time, so ROS-free tests
and child processes can import it cheaply.
"""

import array
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time

TEST_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(TEST_DIR)
INSTALL_DIR = os.path.join(REPO_ROOT, 'install')
#: Where colcon installs the package's executables (where ``ros2 run`` looks).
LIB_DIR = os.path.join(INSTALL_DIR, 'elirl_ros', 'lib', 'elirl_ros')

DEFAULT_TIMEOUT = 30.0

#: Signals no test sends to a child: a child that dies of one crashed.
FATAL_SIGNALS = (signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS, signal.SIGFPE, signal.SIGILL)
#: describe() of every child seen dying of one of FATAL_SIGNALS, not yet reported
#: (conftest fails the test that was running, or the run, with them).
CRASHED = []


# ---------------------------------------------------------------- domains

def reserve_domain_id(seed):
    """
    Reserve a ROS domain id in 1..100 that no other holder on this machine has.

    The reservation is an exclusive ``flock`` on
    ``$TMPDIR/elirl_ros_test_domain_<id>.lock``, tried from ``seed % 100``
    upwards, and lasts while the returned descriptor stays open (conftest holds
    one for the whole run; a test that needs a domain of its own closes its).

    Returns
    -------
    (int, int or None)
        The domain id and the locked descriptor (None, sharing ``1 + seed % 100``,
        when all 100 are held).

    """
    import fcntl
    import tempfile

    start = seed % 100
    for k in range(100):
        domain = 1 + (start + k) % 100
        path = os.path.join(tempfile.gettempdir(), f'elirl_ros_test_domain_{domain}.lock')
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        return domain, fd
    return 1 + start, None


# ---------------------------------------------------------------- transports

#: Fast DDS profile of the test runs: UDPv4 on 127.0.0.1 only, unicast discovery.
UDP_LOOPBACK_PROFILE = os.path.join(REPO_ROOT, 'config', 'fastdds_udp_loopback.xml')
#: The test runs' transport choices (``ELIRL_TEST_TRANSPORTS``; conftest).
TRANSPORTS = ('UDP', 'SHM')


def transport_env(transports='UDP', env=None):
    """
    Return ``env`` (default: a new dict) set up for the test transports ``transports``.

    ``"UDP"``: ``FASTRTPS_DEFAULT_PROFILES_FILE`` = :data:`UDP_LOOPBACK_PROFILE`
    and ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (rmw_fastrtps's LOCALHOST mode
    would replace the profile's transports with shared memory + UDP; the profile
    keeps discovery and data on 127.0.0.1). ``"SHM"``: ``LOCALHOST`` without a
    profile, i.e. Fast DDS's shared memory plus UDP, as a user's node runs with
    ``tools/env.sh``. A dict given as ``env`` is changed in place (keys removed
    where the choice has none), so ``transport_env(..., os.environ)`` works.
    """
    if transports not in TRANSPORTS:
        raise ValueError(f'transports must be one of {TRANSPORTS}; got {transports!r}')
    env = {} if env is None else env
    env.pop('FASTDDS_BUILTIN_TRANSPORTS', None)
    if transports == 'UDP':
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = UDP_LOOPBACK_PROFILE
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    else:
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env


def shm_env(extra=None):
    """Return :func:`ros_env` with Fast DDS's shared memory (``"SHM"``) for a child."""
    return transport_env('SHM', ros_env(extra))


# ---------------------------------------------------------------- shared memory

#: Where Fast DDS keeps its shared-memory segments and ports.
SHM_DIR = '/dev/shm'


def open_shm_files(shm_dir=SHM_DIR):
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


def remove_unsized_shm(shm_dir=SHM_DIR, min_age_s=0.5):
    """
    Remove Fast DDS segments and ports that were created but never sized; return them.

    A process killed between creating such a file and sizing it (a SIGKILL while
    its participant opened a port) leaves it at 0 or 1 byte, and ``fastdds shm
    clean`` leaves it too. The next participant that opens that port waits for
    its size for good, in native code: ``rclpy.create_node`` never returns and
    the process ignores SIGINT and SIGTERM (seen on the development machine;
    reproduced with a 0-byte ``fastrtps_port<N>``). The tests SIGKILL processes
    on purpose, so this runs before every child (:class:`RosProcess`) and every
    in-process participant (:func:`ros_context`) starts, and at the start of
    the run (conftest).

    Removed: ``fastrtps_*`` files (never the ``*_el`` lock files) of at most one
    byte, ``min_age_s`` seconds old, that no process has open and that are still
    unsized after the /proc scan. A live creator holds its file open from
    creating it until it has sized it, so none of its files qualifies, however
    young (the file a process was creating when it was killed is young at a
    restart right after); the age only spares processes whose /proc this one
    cannot read. Cheap when there is nothing to remove (one ``glob`` and a
    ``stat`` per file; /proc is read only otherwise).
    """
    import glob

    def unsized(path):
        try:
            st = os.stat(path)
        except OSError:
            return False
        return st.st_size <= 1 and time.time() - st.st_mtime > min_age_s

    candidates = [p for p in glob.glob(os.path.join(shm_dir, 'fastrtps_*'))
                  if not p.endswith('_el') and unsized(p)]
    if not candidates:
        return []
    held = open_shm_files(shm_dir)
    removed = []
    for path in candidates:
        if os.path.realpath(path) in held or not unsized(path):
            continue
        with contextlib.suppress(OSError):
            os.unlink(path)
            removed.append(path)
    return removed


# ---------------------------------------------------------------- availability

def ros_available():
    """Return True when rclpy and the built elirl_msgs can be imported."""
    try:
        import elirl_msgs.msg  # noqa: F401
        import rclpy  # noqa: F401
    except ImportError:
        return False
    return True


def require_ros():
    """
    Skip the calling test (or module, at import) unless rclpy and elirl_msgs import.

    Use at module level in tests that need ROS::

        rclpy = require_ros()

    Returns
    -------
    module
        The ``rclpy`` module.

    """
    import pytest

    if os.environ.get('ELIRL_TEST_FAST') == '1':
        pytest.skip('make test-fast leaves out the tests that need ROS (make test runs them)',
                    allow_module_level=True)
    rclpy = pytest.importorskip(
        'rclpy', reason='rclpy not importable: run inside the dev env (make test, '
                        'or source tools/env.sh)')
    pytest.importorskip(
        'elirl_msgs.msg', reason='elirl_msgs not built/importable: run make setup')
    return rclpy


def ros2_command():
    """
    Return the path of the real ``ros2`` command line, or None when it is not installed.

    It is a test tool (ros2cli, launch, launch_testing installed into ``.venv`` by
    ``tools/setup.sh`` when ``../shared/ros2cli`` exists), never a dependency.
    """
    import shutil

    exe = shutil.which('ros2')
    if exe is None:
        return None
    try:
        import ros2cli  # noqa: F401
    except ImportError:
        return None
    return exe


def require_ros2():
    """
    Skip the calling test unless ROS (see :func:`require_ros`) and the ``ros2`` CLI exist.

    Returns
    -------
    str
        The path of the ``ros2`` executable.

    """
    import pytest

    require_ros()
    exe = ros2_command()
    if exe is None:
        pytest.skip('the ros2 command line is not installed: tools/setup.sh installs it '
                    'into .venv when ../shared/ros2cli exists (or set ELIRL_ROS2CLI=DIR)')
    return exe


#: The real ``ros2 bag`` (rosbag2 built from ``../shared/rosbag2`` by tools/setup.sh
#: into a cache; ``.venv/opt/rosbag2`` links to it): its colcon setup script.
ROSBAG2_SETUP = os.path.join(REPO_ROOT, '.venv', 'opt', 'rosbag2', 'local_setup.bash')


def require_ros2_bag():
    """
    Skip the calling test unless the ``ros2`` CLI and the real ``ros2 bag`` exist.

    Returns
    -------
    dict
        :func:`rosbag2_env`: the environment to run ``ros2 bag`` (and rosbag2's
        Python types, e.g. ``rosbag2_interfaces``) in.

    """
    import pytest

    require_ros2()
    if not os.path.exists(ROSBAG2_SETUP):
        pytest.skip('the real ros2 bag is not installed: tools/setup.sh builds it (about '
                    '10 min, once per machine) when ../shared/rosbag2 exists, or set '
                    'ELIRL_ROSBAG2=DIR')
    return rosbag2_env()


def rosbag2_env(extra=None):
    """
    Return :func:`ros_env` with rosbag2's ``local_setup.bash`` sourced on top.

    Only the tests that run ``ros2 bag`` use it; the others never see rosbag2's
    libraries (it is a test tool, not a dependency).
    """
    env = ros_env(extra)
    out = subprocess.run(['bash', '-c', f'source "{ROSBAG2_SETUP}" >/dev/null && env -0'],
                         capture_output=True, env=env, timeout=60, check=True).stdout
    for item in out.split(b'\0'):
        if b'=' in item:
            key, value = item.decode().split('=', 1)
            if key not in ('_', 'SHLVL', 'PWD', 'OLDPWD'):
                env[key] = value
    return env


#: Set once this process has run a ``ros2`` command: some verbs (``service call``,
#: ``topic echo``, ``param``...) start a ros2 daemon for the run's domain, which
#: outlives the test run unless :func:`stop_ros2_daemon` stops it.
ROS2_USED = False


def stop_ros2_daemon(timeout=60):
    """
    Stop the ros2 daemon of this run's ``ROS_DOMAIN_ID`` (``ros2 daemon stop``).

    A no-op unless this process ran a ``ros2`` command (:data:`ROS2_USED`).
    Without it every test run left one daemon process (a DDS participant) behind:
    one per ``make soak`` run, for good.

    Returns
    -------
    subprocess.CompletedProcess or None
        The ``ros2 daemon stop`` run, None when nothing was run.

    """
    if not ROS2_USED or ros2_command() is None:
        return None
    return subprocess.run(['ros2', 'daemon', 'stop'], capture_output=True, text=True,
                          timeout=timeout, env=ros_env(), cwd=REPO_ROOT)


def run_ros2(*args, timeout=DEFAULT_TIMEOUT, env=None, check=True, cwd=None):
    """
    Run ``ros2 ARGS...`` to completion; return the ``subprocess.CompletedProcess``.

    The child gets :func:`ros_env` (the test run's ``ROS_DOMAIN_ID`` and
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless ``env`` is given. Graph
    queries need ``--no-daemon --spin-time N`` from the caller (see the ros2cli
    README: discovery takes longer than 0.5 s under load).

    Raises
    ------
    AssertionError
        With the command, exit code and output, when ``check`` and it fails.

    """
    global ROS2_USED
    ROS2_USED = True
    remove_unsized_shm()          # else its participant may hang for good
    cmd = ['ros2', *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env=ros_env() if env is None else env, cwd=cwd or REPO_ROOT)
    if check and proc.returncode != 0:
        raise AssertionError(f'{cmd!r} exited {proc.returncode}\n--- stdout ---\n'
                             f'{proc.stdout}\n--- stderr ---\n{proc.stderr}')
    return proc


def ros2_until(predicate, *args, timeout=DEFAULT_TIMEOUT, attempt_timeout=30.0):
    """
    Repeat ``ros2 ARGS...`` until ``predicate(completed_process)`` is true; return it.

    For graph queries (``node list``, ``param list``, ``service list``): a fresh
    ``ros2`` process must discover the graph first, so one run can miss an
    endpoint under load; this polls the real condition rather than sleeping.

    Raises
    ------
    AssertionError
        If the predicate is still false after ``timeout`` seconds (the last
        output is in the message).

    """
    deadline = time.monotonic() + timeout
    while True:
        proc = run_ros2(*args, timeout=attempt_timeout, check=False)
        if predicate(proc):
            return proc
        if time.monotonic() >= deadline:
            raise AssertionError(f'ros2 {" ".join(map(str, args))}: condition not met within '
                                 f'{timeout} s; last exit {proc.returncode}\n--- stdout ---\n'
                                 f'{proc.stdout}\n--- stderr ---\n{proc.stderr}')


def executable(name):
    """
    Return the installed path of elirl_ros's program ``name`` (``learner``, ``record``, ...).

    Raises
    ------
    FileNotFoundError
        If ``install/elirl_ros/lib/elirl_ros/<name>`` does not exist (run ``make setup``).

    """
    path = os.path.join(LIB_DIR, name)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f'executable {name!r} not found at {path}; expected colcon to install it '
            "there (run 'make setup')")
    return path


# ---------------------------------------------------------------- environment

def ros_env(extra=None):
    """
    Return a copy of ``os.environ`` for a ROS child process.

    Adds ``test/`` and the repo root to ``PYTHONPATH`` (so children can import
    :mod:`ros_helpers` and ``elirl_ros``), forces unbuffered output and keeps
    the test run's ``ROS_DOMAIN_ID`` and transports (:func:`transport_env`).

    Parameters
    ----------
    extra : dict of str to str, optional
        Variables to set on top.

    """
    env = dict(os.environ)
    parts = [TEST_DIR, REPO_ROOT] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    seen = []
    for p in parts:
        if p not in seen:
            seen.append(p)
    env['PYTHONPATH'] = os.pathsep.join(seen)
    env['PYTHONUNBUFFERED'] = '1'
    if 'ROS_AUTOMATIC_DISCOVERY_RANGE' not in env:
        transport_env('UDP', env)
    if extra:
        env.update({k: str(v) for k, v in extra.items()})
    return env


# ---------------------------------------------------------------- child processes

def native_stacks(pids, after_s, timeout=30.0):
    """
    Return every thread's native stack of each process in ``pids`` (gdb), as text.

    For a child still running ``after_s`` seconds after its SIGINT: a hang inside
    the middleware (a learner's teardown in ``destroy_node``, seen in CI) shows only
    ``rclpy/node.py`` in the Python stacks the executables' watchdog prints; gdb
    names the native frame. Empty when gdb is not installed.
    """
    import shutil

    gdb = shutil.which('gdb')
    if gdb is None:
        return ''
    out = []
    for pid in pids:
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as fh:
                cmd = fh.read().replace(b'\0', b' ').decode(errors='replace').strip()
            res = subprocess.run([gdb, '-p', str(pid), '-batch', '-ex', 'thread apply all bt 40'],
                                 capture_output=True, text=True, timeout=timeout)
        except (OSError, subprocess.TimeoutExpired):
            continue
        frames = [ln for ln in res.stdout.splitlines() if ln.startswith(('#', 'Thread '))]
        out.append(f'--- native stacks of {pid} ({cmd[:200]}), still running '
                   f'{after_s:g} s after SIGINT ---\n' + '\n'.join(frames) + '\n')
    return ''.join(out)


class RosProcess:
    """
    A child process whose stdout JSON lines are read in the background.

    Prefer the constructors :func:`spawn_python`, :func:`spawn_module` and
    :func:`spawn_executable`. Use as a context manager: leaving it stops the
    child (SIGINT, then SIGTERM, then SIGKILL).

    Parameters
    ----------
    cmd : list of str
        The command line.
    name : str, optional
        Used in error messages.
    group : bool, optional
        Start the child in its own process group and signal the whole group
        on :meth:`stop` (for ``ros2 run`` / ``ros2 launch``, whose wrapper does
        not forward signals to the node).
    env : dict, optional
        Environment; defaults to :func:`ros_env`.
    cwd : str, optional
        Working directory; defaults to the repo root.

    """

    def __init__(self, cmd, name=None, env=None, cwd=None, group=False):
        self.cmd = list(cmd)
        self.group = group        # own process group; stop() signals all of it
        self.name = name or os.path.basename(self.cmd[0])
        self.events = []          # every JSON object line received, in order
        self.text = []            # stdout lines that were not JSON objects
        self._stderr = []
        self._taken = set()       # indices into events already returned by wait_event
        self._cond = threading.Condition()
        self._eof = False
        self._crash_noted = False  # a death by a fatal signal was put in CRASHED
        remove_unsized_shm()      # else the child's participant may hang for good
        self.proc = subprocess.Popen(
            self.cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env=ros_env() if env is None else env, cwd=cwd or REPO_ROOT, text=True,
            bufsize=1, start_new_session=group)
        self._threads = [
            threading.Thread(target=self._read_stdout, daemon=True),
            threading.Thread(target=self._read_stderr, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _read_stdout(self):
        for line in self.proc.stdout:
            line = line.rstrip('\n')
            try:
                obj = json.loads(line)
            except ValueError:
                obj = None
            with self._cond:
                if isinstance(obj, dict):
                    self.events.append(obj)
                else:
                    self.text.append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def _read_stderr(self):
        for line in self.proc.stderr:
            self._stderr.append(line)

    @property
    def stderr(self):
        """Everything the child wrote to stderr so far (str)."""
        return ''.join(self._stderr)

    def describe(self, tail=40):
        """Return a multi-line summary (command, exit code, output tails) for failures."""
        err = ''.join(self._stderr[-tail:])
        out = '\n'.join(self.text[-tail:])
        return (f'{self.name}: cmd={self.cmd!r} returncode={self.proc.poll()!r}\n'
                f'--- stdout (non-JSON) tail ---\n{out}\n--- stderr tail ---\n{err}')

    def wait_event(self, event, timeout=DEFAULT_TIMEOUT):
        """
        Wait for a JSON line whose ``"event"`` equals ``event``; return it.

        Each call returns the next such line not returned before; all lines
        received stay in :attr:`events`.

        Raises
        ------
        TimeoutError
            If it does not arrive within ``timeout`` seconds.
        RuntimeError
            If the child's stdout closes first (it exited).

        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for k, obj in enumerate(self.events):
                    if k not in self._taken and obj.get('event') == event:
                        self._taken.add(k)
                        return obj
                if self._eof:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f'no {event!r} event from {self.name} within {timeout} s\n'
                        + self.describe())
                self._cond.wait(left)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5)
        raise RuntimeError(f'{self.name} exited before sending {event!r}\n' + self.describe())

    def finish(self, timeout=DEFAULT_TIMEOUT):
        """Wait for the child to exit by itself and its output to be read; return the exit code."""
        rc = self.wait(timeout)
        for t in self._threads:
            t.join(timeout=5)
        return rc

    def send(self, obj):
        """Write ``obj`` as one JSON line to the child's stdin."""
        self.proc.stdin.write(json.dumps(obj) + '\n')
        self.proc.stdin.flush()

    def wait(self, timeout=DEFAULT_TIMEOUT):
        """Wait for the child to exit by itself; return its exit code."""
        try:
            return self._exited(self.proc.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            raise TimeoutError(
                f'{self.name} still running after {timeout} s\n' + self.describe()) from None

    def _exited(self, rc):
        """Return ``rc``; first note a death by a fatal signal in :data:`CRASHED` (once)."""
        if rc is not None and -rc in FATAL_SIGNALS and not self._crash_noted:
            self._crash_noted = True
            for t in self._threads:      # the crash report (faulthandler) is on stderr
                t.join(timeout=2)
            CRASHED.append(f'{self.name} died of {signal.Signals(-rc).name}\n'
                           + self.describe(tail=400))
        return rc

    def stop(self, timeout=10.0, stacks_after=None):
        """
        Stop the child: SIGINT (clean rclpy shutdown), then SIGTERM, then SIGKILL.

        Parameters
        ----------
        timeout : float
            Seconds to wait after SIGINT, and again after SIGTERM (half each).
        stacks_after : float, optional
            If the child and its descendants have not exited that many seconds
            after SIGINT, their native stacks (:func:`native_stacks`) are added to
            :attr:`stderr` (the ``ros2 launch`` tests, where a learner's teardown
            hung in CI).

        Returns
        -------
        int
            The exit code.

        """
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
                if self.proc.poll() is not None:
                    break
                with contextlib.suppress(ProcessLookupError):
                    if self.group:
                        os.killpg(self.proc.pid, sig)
                    else:
                        self.proc.send_signal(sig)
                try:
                    if sig == signal.SIGINT and stacks_after is not None:
                        try:            # a clean stop is quick: a slow one's stacks, first
                            self.proc.wait(timeout=min(stacks_after, timeout / 2))
                        except subprocess.TimeoutExpired:
                            self._stderr.append(native_stacks(self._family(), stacks_after))
                    self.proc.wait(timeout=timeout / 2)
                except subprocess.TimeoutExpired:
                    continue
        rc = self.proc.wait()
        for t in self._threads:
            t.join(timeout=2)
        return self._exited(rc)

    def _family(self):
        """Return the pids of the child and its live descendants (``ros2 launch``'s nodes)."""
        parents = {}
        for pid in os.listdir('/proc'):
            if pid.isdigit():
                try:
                    with open(f'/proc/{pid}/stat') as fh:
                        ppid = int(fh.read().rsplit(')', 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
                parents.setdefault(ppid, []).append(int(pid))
        family, todo = [], [self.proc.pid]
        while todo:
            pid = todo.pop()
            family.append(pid)
            todo.extend(parents.get(pid, []))
        return family

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def spawn_python(code, *args, name=None, env=None):
    """Run ``python -c code args...`` (this interpreter) as a :class:`RosProcess`."""
    return RosProcess([sys.executable, '-c', code, *map(str, args)],
                      name=name or 'python -c', env=env)


def spawn_module(module, *args, name=None, env=None):
    """Run ``python -m module args...`` as a :class:`RosProcess`."""
    return RosProcess([sys.executable, '-m', module, *map(str, args)],
                      name=name or module, env=env)


def spawn_ros2(*args, name=None, env=None):
    """Run ``ros2 ARGS...`` (e.g. ``run elirl_ros learner``) in its own process group."""
    global ROS2_USED
    ROS2_USED = True
    return RosProcess(['ros2', *map(str, args)], name=name or f'ros2 {args[0]}', env=env,
                      group=True)


def spawn_executable(exe, *args, name=None, env=None):
    """Run an installed elirl_ros executable (see :func:`executable`) as a :class:`RosProcess`."""
    return RosProcess([executable(exe), *map(str, args)], name=name or exe, env=env)


# ---------------------------------------------------------------- used inside children

def emit(event, **fields):
    """Print one JSON line ``{"event": event, **fields}`` on stdout and flush it."""
    print(json.dumps({'event': event, **fields}, default=_jsonable), flush=True)


def _jsonable(value):
    if isinstance(value, array.array):
        return value.tolist()
    if hasattr(value, 'tolist'):  # numpy arrays and scalars
        return value.tolist()
    if hasattr(value, 'get_fields_and_field_types'):
        return message_to_dict(value)
    raise TypeError(f'not JSON serialisable: {type(value).__name__}')


def message_to_dict(msg):
    """
    Convert a ROS message to plain Python (dicts, lists, numbers, str), recursively.

    Arrays (``array.array``, numpy) become lists; nested messages become dicts.
    """
    if not hasattr(msg, 'get_fields_and_field_types'):
        if isinstance(msg, (list, tuple)):
            return [message_to_dict(v) for v in msg]
        if isinstance(msg, array.array) or hasattr(msg, 'tolist'):
            return msg.tolist()
        return msg
    return {name: message_to_dict(getattr(msg, name))
            for name in msg.get_fields_and_field_types()}


def reliable_qos(depth=10, transient_local=False):
    """Return a reliable QoS profile (keep last ``depth``), optionally transient_local."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                    else DurabilityPolicy.VOLATILE))


def wait_until(predicate, timeout=DEFAULT_TIMEOUT, interval=0.02):
    """Poll ``predicate()`` until it is true or ``timeout`` seconds pass; return its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


def wait_for_subscribers(publisher, count=1, timeout=DEFAULT_TIMEOUT):
    """
    Wait until ``publisher`` has at least ``count`` matched subscriptions; return bool.

    DDS discovery on loopback takes up to a few seconds; a message published
    before the match is lost on a volatile topic.
    """
    return bool(wait_until(lambda: publisher.get_subscription_count() >= count, timeout))


def wait_for_publishers(subscription, count=1, timeout=DEFAULT_TIMEOUT):
    """Wait until ``subscription`` has at least ``count`` matched publishers; return bool."""
    return bool(wait_until(lambda: subscription.get_publisher_count() >= count, timeout))


def spin_until(node_or_executor, predicate, timeout=DEFAULT_TIMEOUT, step=0.05):
    """Spin (``spin_once``) until ``predicate()`` is true or ``timeout`` passes; return bool."""
    import rclpy

    deadline = time.monotonic() + timeout
    while not predicate():
        left = deadline - time.monotonic()
        if left <= 0:
            return bool(predicate())
        if hasattr(node_or_executor, 'spin_once'):
            node_or_executor.spin_once(timeout_sec=min(step, left))
        else:
            rclpy.spin_once(node_or_executor, timeout_sec=min(step, left))
    return True


def call_service(node_or_executor, client, request, timeout=DEFAULT_TIMEOUT):
    """
    Wait for the service, call it once, and spin until the response arrives.

    Sent once, never again: the package's nodes answer a fresh client's first
    request (``elirl_ros.node.services.guard_replies``), and a test that resent
    would hide a reply they lose.

    Parameters
    ----------
    node_or_executor : rclpy Node or Executor
        What to spin while waiting (as :func:`spin_until`).
    client : rclpy Client
        The client to call with.
    request : the service's Request
        What to send.
    timeout : float
        Seconds to wait for the service, and then for the response.

    Returns
    -------
    response or None
        The response, or None when the service was not available or did not
        answer within ``timeout`` (the request is then withdrawn).

    """
    if not spin_until(node_or_executor, client.service_is_ready, timeout):
        return None
    future = client.call_async(request)
    if spin_until(node_or_executor, future.done, timeout, step=0.02):
        return future.result()
    client.remove_pending_request(future)
    return None


@contextlib.contextmanager
def ros_context():
    """
    Yield an initialised, private ``rclpy.Context``; shut it down afterwards.

    Create nodes in it with ``rclpy.create_node(name, context=ctx)`` and spin them
    with an executor made with ``SingleThreadedExecutor(context=ctx)``.

    On exit every node still alive in the context is destroyed first. Shutting a
    context down does not destroy its nodes, and a test that fails keeps its nodes
    referenced from the traceback: their DDS participants lived on, and a latched
    ``tasks`` message of a failed test reached the learners of the next dozen
    tests (seen in CI: one failure became twelve).
    """
    import rclpy

    remove_unsized_shm()          # else this process's participant may hang for good
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        destroy_nodes_of(ctx)
        if ctx.ok():
            rclpy.shutdown(context=ctx)


def destroy_nodes_of(ctx):
    """Destroy every live ``rclpy`` node of context ``ctx`` (found by the garbage collector)."""
    import gc

    from rclpy.node import Node

    for obj in gc.get_objects():
        if isinstance(obj, Node) and obj.context is ctx:
            try:
                obj.destroy_node()
            except Exception:   # destroyed already: its handle is gone
                pass


# ---------------------------------------------------------------- sample messages

def sample_demonstration(i, length=5):
    """
    Return deterministic elirl_msgs/Demonstration number ``i`` (all fields set).

    Every field depends on ``i``, so a lost, repeated or reordered message is
    detected by comparing :func:`message_to_dict` results.
    """
    from elirl_msgs.msg import Demonstration

    msg = Demonstration()
    msg.header.stamp.sec = 1000 + i
    msg.header.stamp.nanosec = 7 * i
    msg.header.frame_id = f'frame{i}'
    msg.task_id = f'task-{i % 3}'
    msg.kind = Demonstration.KIND_DISCRETE if i % 2 == 0 else Demonstration.KIND_CONTINUOUS
    msg.states = [(i + t) % 11 for t in range(length)]
    msg.actions = [(i * t) % 4 for t in range(length)]
    msg.state_dim = 2
    msg.action_dim = 1
    msg.state_sequence = [0.25 * i + 0.5 * t for t in range(2 * length)]
    msg.action_sequence = [-1.0 / (1 + i + t) for t in range(length)]
    return msg
