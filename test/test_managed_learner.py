"""
The managed (lifecycle) learner through the real ``ros2 lifecycle`` (issue 29 item 3).

One ``ros2 run elirl_ros managed_learner`` under ``/managed`` with a knowledge base
is driven through every transition with ``ros2 lifecycle set`` and checked with
``ros2 lifecycle get / nodes / list`` and the graph: configure takes the
knowledge base's lock (a plain learner on the same directory then refuses to
start), activate creates the topics, services and the action, deactivate removes
them (and saves), cleanup releases the lock, shutdown ends the process (status 0,
``saved version N to DIR; exiting``). Graph queries poll with ``--no-daemon
--spin-time 5``: a fresh ``ros2`` must discover the node first, and under load a
shorter spin sees nothing.
"""

import pytest

import ros_helpers
from ros_helpers import ros2_until, run_ros2, spawn_executable, spawn_ros2, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli, pytest.mark.slow]

NS = '/managed'
NODE = f'{NS}/elirl_learner'
SPIN = ('--no-daemon', '--spin-time', '5')
TIMEOUT = 120.0


@pytest.fixture(scope='module')
def managed(tmp_path_factory):
    """``ros2 run elirl_ros managed_learner`` under /managed, unconfigured."""
    ros_helpers.require_ros2()
    d = tmp_path_factory.mktemp('managed')
    proc = spawn_ros2('run', 'elirl_ros', 'managed_learner', '--ros-args', '-r',
                      f'__ns:={NS}', '-p', f'knowledge_base:={d / "kb"}', '-p', 'k:=3',
                      name='ros2 run managed_learner')
    with proc:
        assert wait_until(lambda: 'managed learner up' in proc.stderr
                          or proc.proc.poll() is not None, TIMEOUT), proc.describe()
        assert proc.proc.poll() is None, proc.describe()
        proc.kb = d / 'kb'
        yield proc


def _state(expected):
    return ros2_until(lambda p: p.stdout.split()[:1] == [expected], 'lifecycle', 'get', NODE,
                      *SPIN, timeout=TIMEOUT).stdout


def _set(transition):
    # ('Transitioning failed' is printed on stderr, with exit status 0)
    proc = ros2_until(lambda p: 'Transitioning' in p.stdout + p.stderr, 'lifecycle', 'set',
                      NODE, transition, *SPIN, timeout=TIMEOUT)
    assert 'Transitioning successful' in proc.stdout, proc


def _topics():
    return run_ros2('topic', 'list', *SPIN).stdout.split()


def test_lifecycle_from_unconfigured_to_shutdown(managed):
    # unconfigured: a lifecycle node, with its parameters but no learner interfaces
    assert _state('unconfigured').split()[:2] == ['unconfigured', '[1]']
    nodes = ros2_until(lambda p: NODE in p.stdout.split(), 'lifecycle', 'nodes', *SPIN,
                       timeout=TIMEOUT).stdout
    assert NODE in nodes.split(), nodes
    avail = run_ros2('lifecycle', 'list', NODE, *SPIN).stdout
    assert '- configure [1]' in avail and '- shutdown [5]' in avail, avail
    assert run_ros2('param', 'get', NODE, 'k', *SPIN).stdout.strip() == 'Integer value is: 3'
    assert f'{NS}/tasks' not in _topics()

    # configure: parameters read, knowledge base locked (a plain learner is refused)
    _set('configure')
    _state('inactive')
    assert f'configured: knowledge base {managed.kb} (locked)' in managed.stderr
    assert (f"parameters that differ from the defaults: k=3, knowledge_base='{managed.kb}'"
            in managed.stderr), managed.describe()
    plain = spawn_executable('learner', '--ros-args', '-r', '__ns:=/plain', '-p',
                             f'knowledge_base:={managed.kb}')
    assert plain.finish(TIMEOUT) == 2, plain.describe()
    assert 'is in use by another learner' in plain.stderr, plain.describe()
    avail = run_ros2('lifecycle', 'list', NODE, *SPIN).stdout
    assert '- activate [3]' in avail and '- cleanup [2]' in avail, avail

    # activate: topics, services and the action appear
    _set('activate')
    _state('active')
    assert 'learner up: k=3' in managed.stderr
    topics = ros2_until(lambda p: f'{NS}/knowledge_base' in p.stdout, 'topic', 'list', *SPIN,
                        timeout=TIMEOUT).stdout.split()
    assert {f'{NS}/tasks', f'{NS}/demonstrations', f'{NS}/task_rewards'} <= set(topics)
    services = ros2_until(lambda p: f'{NS}/list_tasks' in p.stdout, 'service', 'list', *SPIN,
                          timeout=TIMEOUT).stdout.split()
    assert f'{NS}/reoptimize' in services and f'{NS}/save_knowledge_base' in services
    out = run_ros2('service', 'call', f'{NS}/list_tasks', 'elirl_msgs/srv/ListTasks',
                   timeout=TIMEOUT).stdout
    assert 'version=0' in out, out

    # deactivate: saved; no learner topics or services until activate
    _set('deactivate')
    _state('inactive')
    assert f'deactivated: saved version 0 to {managed.kb}' in managed.stderr
    ros2_until(lambda p: f'{NS}/tasks' not in p.stdout.split(), 'topic', 'list', *SPIN,
               timeout=TIMEOUT)
    ros2_until(lambda p: f'{NS}/list_tasks' not in p.stdout.split(), 'service', 'list',
               *SPIN, timeout=TIMEOUT)

    # cleanup: the lock is released (a plain learner starts on the directory)
    _set('cleanup')
    _state('unconfigured')
    assert f'cleaned up: knowledge base {managed.kb} released' in managed.stderr
    plain = spawn_executable('learner', '--smoke', '--ros-args', '-r', '__ns:=/plain', '-p',
                             f'knowledge_base:={managed.kb}')
    assert plain.finish(TIMEOUT) == 0, plain.describe()

    # configure + activate again, then shutdown from active: the process exits 0
    _set('configure')
    _set('activate')
    _state('active')
    _set('shutdown')
    assert managed.wait(TIMEOUT) == 0, managed.describe()
    assert f'saved version 0 to {managed.kb}; exiting' in managed.stderr, managed.describe()
    assert 'Traceback' not in managed.stderr, managed.describe()


def test_configure_fails_with_the_reason_on_a_locked_knowledge_base(tmp_path):
    """A configure that cannot lock the directory FAILS; the node stays unconfigured."""
    ros_helpers.require_ros2()
    kb = tmp_path / 'kb'
    holder = spawn_executable('learner', '--ros-args', '-r', '__ns:=/holder', '-p',
                              f'knowledge_base:={kb}')
    node = '/locked/elirl_learner'
    with holder:
        assert wait_until(lambda: 'learner up' in holder.stderr, TIMEOUT), holder.describe()
        proc = spawn_ros2('run', 'elirl_ros', 'managed_learner', '--ros-args', '-r',
                          '__ns:=/locked', '-p', f'knowledge_base:={kb}')
        with proc:
            assert wait_until(lambda: 'managed learner up' in proc.stderr, TIMEOUT), \
                proc.describe()
            p = ros2_until(lambda p: 'Transitioning' in p.stdout + p.stderr, 'lifecycle', 'set',
                           node, 'configure', *SPIN, timeout=TIMEOUT)
            assert 'Transitioning failed' in p.stderr, p
            assert 'configure failed:' in proc.stderr and 'in use by another' in proc.stderr, \
                proc.describe()
            out = run_ros2('lifecycle', 'get', node, *SPIN).stdout
            assert out.split()[0] == 'unconfigured', out
            assert proc.stop(timeout=30) == 0, proc.describe()
        assert 'exiting (not configured' in proc.stderr, proc.describe()


def test_package_lists_managed_learner_and_shows_the_action_type():
    ros_helpers.require_ros2()
    out = run_ros2('pkg', 'executables', 'elirl_ros').stdout.split('\n')
    assert {'elirl_ros learner', 'elirl_ros managed_learner'} <= set(out), out
    out = run_ros2('interface', 'show', 'elirl_msgs/action/Reoptimize').stdout
    for field in ('bool success', 'uint32 tasks_reencoded', 'uint64 version',
                  'uint32 tasks_done', 'uint32 tasks_total'):
        assert field in out, out
    assert out.count('---') == 2, out


def test_ros2_launch_managed_learner(tmp_path):
    """``learner.launch.py managed:=true`` starts the lifecycle learner, unconfigured."""
    ros_helpers.require_ros2()
    shown = run_ros2('launch', 'elirl_ros', 'learner.launch.py', '--show-args').stdout
    assert "'managed':" in shown, shown
    node = '/mlaunch/elirl_learner'
    proc = spawn_ros2('launch', 'elirl_ros', 'learner.launch.py', 'managed:=true',
                      'namespace:=mlaunch', f'knowledge_base:={tmp_path / "kb"}')
    with proc:
        ros2_until(lambda p: p.stdout.split()[:1] == ['unconfigured'], 'lifecycle', 'get',
                   node, *SPIN, timeout=TIMEOUT)
        rc = proc.stop(timeout=60, stacks_after=4.0)
    text = '\n'.join(proc.text) + proc.stderr
    assert rc == 0, text
    assert 'managed learner up: unconfigured' in text, text
    assert 'exiting (not configured' in text and 'process has finished cleanly' in text, text
