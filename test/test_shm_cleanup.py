"""
Fast DDS shared memory that would hang a new participant, and its clean-up.

A Fast DDS port file that a killed process created and never sized (0 bytes, no
``_el`` lock file) makes every later participant picking that port spin-wait in
``rclpy.create_node`` for good (seen on the development machine; gdb:
``SharedMemGlobal::open_port_internal``; reproduced with a 0-byte port file: the
process then ignores SIGINT and SIGTERM and prints nothing). The harness
removes such files at the start of the run and before every child and
in-process participant starts (``ros_helpers.remove_unsized_shm``), and only
such files: never a sized segment, a lock file, a file some process has open, or
a fresh one (whose creator may be sizing it). The executables' start-up
watchdog turns such a hang, outside the tests, into stacks and exit status 1.

These tests run their learners on Fast DDS's shared memory
(:func:`ros_helpers.shm_env`); the rest of the run uses none (``conftest``:
UDPv4 on 127.0.0.1 only), and the last test checks that a child of the run
really maps no segment and binds no socket off loopback.
"""

import contextlib
import os
import subprocess
import sys
import time

import pytest

import ros_helpers


def _touch(path, size, age_s):
    with open(path, 'wb') as f:
        f.write(b'\0' * size)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return str(path)


def test_only_old_unsized_unheld_fast_dds_files_are_removed(tmp_path):
    stale = _touch(tmp_path / 'fastrtps_port7010', 0, 300)
    stale_1 = _touch(tmp_path / 'fastrtps_4e530bf6b7abcf04', 1, 300)
    fresh = _touch(tmp_path / 'fastrtps_port7011', 0, 1)
    sized = _touch(tmp_path / 'fastrtps_port7012', 52400, 300)
    lock = _touch(tmp_path / 'fastrtps_port7013_el', 0, 300)
    other = _touch(tmp_path / 'sem.fastrtps_port7014_mutex', 0, 300)
    held = _touch(tmp_path / 'fastrtps_port7015', 0, 300)
    holder = subprocess.Popen([sys.executable, '-c',
                               'import sys, time\nf = open(sys.argv[1], "rb")\n'
                               'print("open", flush=True)\ntime.sleep(60)\n', held],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == 'open'
        removed = ros_helpers.remove_unsized_shm(str(tmp_path), min_age_s=30.0)
    finally:
        holder.kill()
        holder.wait()
    assert sorted(removed) == sorted([stale, stale_1])
    for path in (fresh, sized, lock, other, held):
        assert os.path.exists(path), path
    for path in (stale, stale_1):
        assert not os.path.exists(path), path
    # the holder is gone: the last one goes on the next run
    assert ros_helpers.remove_unsized_shm(str(tmp_path), min_age_s=30.0) == [held]


# ------------------------------------------------- a 0-byte port hangs a participant

def _user_port(domain, participant_id):
    """Return the user-traffic unicast port of a participant (PB + DG·domain + d3 + PG·id)."""
    return 7400 + 250 * domain + 11 + 2 * participant_id


class _UnsizedPorts:
    """A domain of its own whose participants' SHM user-traffic ports are 0-byte files."""

    def __enter__(self):
        self.domain, self._fd = ros_helpers.reserve_domain_id(os.getpid() + 37)
        assert self._fd is not None, 'no free domain'
        # every participant id a domain's ports leave room for (0..119): which one a new
        # participant takes depends on who else is there (a soak run saw a learner take
        # one past the first four and start)
        self.paths = [os.path.join(ros_helpers.SHM_DIR,
                                   f'fastrtps_port{_user_port(self.domain, i)}')
                      for i in range(120)]
        held = ros_helpers.open_shm_files()
        for path in self.paths:                  # as a creator killed before sizing
            if os.path.realpath(path) in held:
                os.close(self._fd)
                pytest.skip(f'{path} is in use: domain {self.domain} is not free')
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)                  # a dead process's segment, if any
            with open(path, 'xb'):
                pass
            t = time.time() - 60
            os.utime(path, (t, t))
        self.env = ros_helpers.shm_env({'ROS_DOMAIN_ID': str(self.domain)})
        return self

    def __exit__(self, *exc):
        for path in self.paths:
            if os.path.exists(path) and os.path.getsize(path) <= 1:
                os.unlink(path)
        os.close(self._fd)


def test_a_learner_started_by_the_harness_is_not_hung_by_an_unsized_port():
    """Every RosProcess start removes what would hang its participant (CI: a hang)."""
    ros_helpers.require_ros()
    with _UnsizedPorts() as shm:
        proc = ros_helpers.spawn_executable('learner', '--smoke', '--timeout', '5',
                                            env=shm.env)
        with proc:
            rc = proc.wait(timeout=60)
        assert not any(os.path.exists(p) and os.path.getsize(p) == 0 for p in shm.paths)
    assert rc == 0, proc.describe()
    assert 'learner up' in proc.stderr, proc.describe()


def test_a_learner_whose_start_hangs_prints_its_stacks_and_exits_1(tmp_path):
    """
    The learner's start is under its watchdog: a node creation that never returns ends.

    Whether Fast DDS hangs on a 0-byte port depends on the other files of that port
    (seen: it hung on one, and started without shared memory on another), so the
    hang is made certain here: ``Node.__init__`` waits for good, as it does in
    native code on such a port.
    """
    ros_helpers.require_ros()
    (tmp_path / 'sitecustomize.py').write_text(
        'import threading\nimport rclpy.node\n'
        'def node_init_that_never_returns(self, *args, **kwargs):\n'
        '    threading.Event().wait()\n'
        'rclpy.node.Node.__init__ = node_init_that_never_returns\n')
    env = ros_helpers.ros_env()
    env['PYTHONPATH'] = os.pathsep.join([str(tmp_path), env.get('PYTHONPATH', '')])
    t0 = time.monotonic()
    proc = subprocess.run([ros_helpers.executable('learner'), '--startup-timeout', '3'],
                          env=env, capture_output=True, text=True, timeout=60,
                          cwd=ros_helpers.REPO_ROOT)
    took = time.monotonic() - t0
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert 'Timeout (0:00:03)!' in proc.stderr, proc.stderr
    assert 'node_init_that_never_returns' in proc.stderr and 'learner.py' in proc.stderr
    assert 'learner up' not in proc.stderr
    assert took < 30, took


# ------------------------------------------------- the run's children map no shared memory

def _fastdds_shm_mappings(pid):
    """Return the Fast DDS shared-memory files (``/dev/shm/fastrtps_*``) ``pid`` maps."""
    with open(f'/proc/{pid}/maps') as f:
        return sorted({line.split()[-1] for line in f
                       if os.path.basename(line.split()[-1]).startswith('fastrtps_')})


def _udp_bound_addresses(pid):
    """Return the local IPv4 addresses of the UDP sockets ``pid`` holds (``/proc/net/udp``)."""
    inodes = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        with contextlib.suppress(OSError):
            link = os.readlink(f'/proc/{pid}/fd/{fd}')
            if link.startswith('socket:['):
                inodes.add(link[len('socket:['):-1])
    addresses = set()
    with open(f'/proc/{pid}/net/udp') as f:
        for line in f.read().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                ip_hex = fields[1].split(':')[0]
                addresses.add('.'.join(str(b) for b in bytes.fromhex(ip_hex)[::-1]))
    return sorted(addresses)


@pytest.mark.parametrize('transports', ['run', 'SHM'])
def test_the_runs_children_talk_udp_on_loopback_only(transports):
    """
    A learner of this run maps no Fast DDS segment and binds UDP on 127.0.0.1 only.

    The ``SHM`` case (rmw_fastrtps's LOCALHOST mode, as ``tools/env.sh`` runs a
    node) is the control: it maps segments and binds 0.0.0.0, so the first case
    would fail if the run's profile were lost, and the product works on both.
    """
    ros_helpers.require_ros()
    if transports == 'run':
        if (os.environ.get('ELIRL_TEST_TRANSPORTS') or 'UDP') != 'UDP':
            pytest.skip('ELIRL_TEST_TRANSPORTS=SHM: this run uses shared memory')
        env = ros_helpers.ros_env()
    else:
        env = ros_helpers.shm_env()
    proc = ros_helpers.spawn_executable('learner', env=env)
    with proc:
        assert ros_helpers.wait_until(
            lambda: 'learner up' in proc.stderr or proc.proc.poll() is not None, 60)
        assert 'learner up' in proc.stderr, proc.describe()
        mapped = _fastdds_shm_mappings(proc.proc.pid)
        bound = _udp_bound_addresses(proc.proc.pid)
        proc.stop()
    assert bound, 'the learner holds no UDP socket'
    if transports == 'SHM':
        assert mapped, 'a learner on Fast DDS shared memory maps no segment'
        assert '0.0.0.0' in bound, bound
    else:
        assert mapped == [], mapped
        assert bound == ['127.0.0.1'], bound
