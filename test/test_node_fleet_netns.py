"""
A fleet across three "hosts": network namespaces joined by veth pairs (needs root).

Host h0 runs the learner (/fleet) and publishes the task descriptions; hosts h1
and h2 each run a fitter (/robot1, /robot2) and a robot publishing its own
demonstrations. The veth ends of h1 and h2 meet on a bridge in h0 (one subnet,
10.77.0.0/24), so DDS discovers across hosts by multicast
(``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``, UDPv4 only: ``FASTDDS_BUILTIN_TRANSPORTS
=UDPv4``, or shared memory would bypass the links). Mid-stream h1's link is
taken down for 5 s and brought back: reliable QoS (depth 1000) delivers what was
published meanwhile, so every demonstration ends as a reward on h0. h2's fitter
has a ``state_dir``: after robot2's third demonstration it is killed (SIGKILL)
and restarted on the same directory, robot2 waits for it to match (demonstrations
are volatile) and sends the rest, and the learner ends with every task fitted on
all 3 of its demonstrations (a fitter that had lost its state would send fits of
1 or 2).

The namespaces and links are created here and removed afterwards; the test is
skipped, with the reason, where the kernel or the user may not create them.
"""

import os
import signal
import subprocess
import sys
import time
import uuid

import pytest

from ros_helpers import RosProcess, executable, require_ros, ros_env

require_ros()

from elirl_ros.domains.objectworld import small_objectworld_tasks  # noqa: E402
from elirl_ros.offline.generate import write_synth_bag  # noqa: E402

from test_node_learner import PARAMS, ros_args  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

HERE = os.path.dirname(os.path.abspath(__file__))
TAG = uuid.uuid4().hex[:4]
HOSTS = [f'elh0{TAG}', f'elh1{TAG}', f'elh2{TAG}']


def sh(*cmd, check=True):
    return subprocess.run(list(cmd), capture_output=True, text=True, check=check)


def in_ns(ns, *cmd):
    return sh('ip', 'netns', 'exec', ns, *cmd)


@pytest.fixture(scope='module')
def hosts():
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root (CAP_NET_ADMIN); not root here')
    made = []
    try:
        for ns in HOSTS:
            r = sh('ip', 'netns', 'add', ns, check=False)
            if r.returncode != 0:
                pytest.skip(f'the kernel refused a network namespace: {r.stderr.strip()}')
            made.append(ns)
            in_ns(ns, 'ip', 'link', 'set', 'lo', 'up')
        h0 = HOSTS[0]
        in_ns(h0, 'ip', 'link', 'add', 'br0', 'type', 'bridge', 'mcast_snooping', '0')
        in_ns(h0, 'ip', 'addr', 'add', '10.77.0.1/24', 'dev', 'br0')
        in_ns(h0, 'ip', 'link', 'set', 'br0', 'up')
        in_ns(h0, 'ip', 'route', 'add', '224.0.0.0/4', 'dev', 'br0')
        for i, ns in ((1, HOSTS[1]), (2, HOSTS[2])):
            a, b = f'v{i}a{TAG}', f'v{i}b{TAG}'
            sh('ip', 'link', 'add', a, 'type', 'veth', 'peer', 'name', b)
            sh('ip', 'link', 'set', a, 'netns', h0)
            sh('ip', 'link', 'set', b, 'netns', ns)
            in_ns(h0, 'ip', 'link', 'set', a, 'master', 'br0')
            in_ns(h0, 'ip', 'link', 'set', a, 'up')
            in_ns(ns, 'ip', 'addr', 'add', f'10.77.0.{i + 1}/24', 'dev', b)
            in_ns(ns, 'ip', 'link', 'set', b, 'up')
            in_ns(ns, 'ip', 'route', 'add', '224.0.0.0/4', 'dev', b)
        if shutil_which('ping'):     # h1 reaches h2 through h0's bridge
            r = sh('ip', 'netns', 'exec', HOSTS[1], 'ping', '-c', '1', '-W', '2', '10.77.0.3',
                   check=False)
            assert r.returncode == 0, r.stdout + r.stderr
        yield HOSTS
    finally:
        for ns in made:
            sh('ip', 'netns', 'del', ns, check=False)


def shutil_which(name):
    import shutil
    return shutil.which(name)


def spawn(ns, cmd, name):
    env = ros_env({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                   'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'})
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)   # the run's loopback-only profile
    return RosProcess(['ip', 'netns', 'exec', ns, *map(str, cmd)], name=name, env=env)


def test_fleet_across_hosts_with_a_link_down(hosts, tmp_path):
    h0, h1, h2 = hosts
    bag = tmp_path / 'ow.mcap'
    tasks = small_objectworld_tasks(n_tasks=4, size=6, n_demos=3, seed=5)
    write_synth_bag(bag, tasks, interleave=True)
    ids = [t.task_id for t in tasks]
    keys = ('seed', 'hessian', 'tol', 'max_iter')
    fitter_params = {k: v for k, v in PARAMS.items() if k in keys}
    learner = spawn(h0, [executable('learner'), '--shutdown-timeout', 5, *ros_args(PARAMS),
                         '-r', '__ns:=/fleet'], 'learner')
    state = {1: {}, 2: {'state_dir': str(tmp_path / 'fitter2_state')}}

    def fitter_cmd(i):
        return [executable('fitter'), *ros_args({**fitter_params, **state[i]}), '-r',
                f'__ns:=/robot{i}', '-r', 'tasks:=/fleet/tasks', '-r',
                'task_fits:=/fleet/task_fits']
    fitters = [spawn(ns, fitter_cmd(i), f'fitter{i}') for i, ns in ((1, h1), (2, h2))]
    procs = [learner, *fitters]
    try:
        host0 = spawn(h0, [sys.executable, os.path.join(HERE, 'fleet_host.py'), 'tasks', bag, 3,
                           240], 'tasks')
        procs.append(host0)
        matched = host0.wait_event('matched', timeout=120)
        assert matched['ok'], (matched, learner.describe(), fitters[0].describe())
        pause = {1: [], 2: ['--pause-after', 3]}
        robots = [spawn(ns, [sys.executable, os.path.join(HERE, 'fleet_host.py'), 'robot', bag,
                             f'/robot{i}', *pause[i], *ids[2 * (i - 1):2 * i]], f'robot{i}')
                  for i, ns in ((1, h1), (2, h2))]
        procs += robots
        robots[0].wait_event('sent', timeout=120)
        # h1's link goes down for 5 s while robot1 keeps publishing
        link = f'v1b{TAG}'
        in_ns(h1, 'ip', 'link', 'set', link, 'down')
        t_down = time.monotonic()
        if shutil_which('ping'):     # the hosts really are apart while it is down
            assert in_ns(h1, 'ping', '-c', '1', '-W', '1', '10.77.0.1').returncode != 0
        time.sleep(max(0.0, 5.0 - (time.monotonic() - t_down)))
        in_ns(h1, 'ip', 'link', 'set', link, 'up')
        # h2's fitter: SIGKILL after robot2's 3rd demonstration, restart on its state_dir
        paused = robots[1].wait_event('paused', timeout=120)
        assert paused['acked'], robots[1].describe()
        time.sleep(2.0)                            # let it fit and publish what it has
        fitters[1].proc.send_signal(signal.SIGKILL)
        assert fitters[1].proc.wait(10) == -signal.SIGKILL
        fitters.append(spawn(h2, fitter_cmd(2), 'fitter2b'))
        procs.append(fitters[-1])
        robots[1].send('go')
        for r in robots:
            done = r.wait_event('done', timeout=180)
            assert done['sent'] == 6 and done['acked'], (done, r.describe())
        result = host0.wait_event('done', timeout=300)
        assert result['listing'] == {t: 3 for t in ids}, \
            (result, learner.describe(), *(f.describe() for f in fitters))
        # a burst after the link came back may be coalesced by the fitter: <= 12 fits
        assert 4 <= result['version'] <= 12
    finally:
        for p in reversed(procs):
            p.stop()
