"""
The learner as a ROS user meets it, through the real ``ros2`` command line.

``ros2`` (ros2cli, from ``../shared/ros2cli``; installed into ``.venv`` by
``tools/setup.sh``) is a test tool: these tests skip with the reason where it is
not installed. One learner, started with ``ros2 run`` in the namespace ``/cli``
with a params file under the ``/**`` key, serves the module; the sample bag is
replayed into it once. Graph queries poll (``ros2_until``) with ``--no-daemon
--spin-time``: a fresh ``ros2`` process must discover the graph first.
"""

import os
import re

import pytest

import ros_helpers
from ros_helpers import run_ros2, ros2_until, spawn_ros2, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.ros2cli, pytest.mark.slow]

NS = '/cli'
NODE = f'{NS}/elirl_learner'
SPIN = ('--no-daemon', '--spin-time', '3')
BAG = os.path.join(ros_helpers.REPO_ROOT, 'bags', 'objectworld_sample.mcap')
TIMEOUT = 90.0

MSG_TYPES = ['elirl_msgs/msg/Demonstration', 'elirl_msgs/msg/GroupProjection',
             'elirl_msgs/msg/TaskFit',
             'elirl_msgs/msg/KnowledgeBase', 'elirl_msgs/msg/TaskDescription',
             'elirl_msgs/msg/TaskReward', 'elirl_msgs/srv/GetTaskReward',
             'elirl_msgs/srv/ListTasks']


@pytest.fixture(scope='module')
def ros2():
    """Skip unless the ros2 command line is installed; return its path."""
    return ros_helpers.require_ros2()


@pytest.fixture(scope='module')
def learner(ros2, tmp_path_factory):
    """``ros2 run elirl_ros learner`` under /cli with a ``/**`` params file."""
    d = tmp_path_factory.mktemp('cli')
    params = d / 'params.yaml'
    # k and diagnostics_period differ from the defaults so `ros2 param get` proves the
    # file is in effect under the namespace; `hesian` is a typo the node must name.
    params.write_text('/**:\n  ros__parameters:\n    k: 4\n    diagnostics_period: 5.0\n'
                      '    hesian: exact\n')
    proc = spawn_ros2('run', 'elirl_ros', 'learner', '--ros-args', '-r', f'__ns:={NS}',
                      '--params-file', params, '-p', f'knowledge_base:={d / "kb"}',
                      name='ros2 run learner')
    with proc:
        assert wait_until(lambda: 'learner up' in proc.stderr or proc.proc.poll() is not None,
                          TIMEOUT), proc.describe()
        assert proc.proc.poll() is None, proc.describe()
        proc.kb = d / 'kb'
        yield proc


def test_pkg_executables(ros2):
    out = run_ros2('pkg', 'executables', 'elirl_ros').stdout.split('\n')
    assert {'elirl_ros learner', 'elirl_ros record', 'elirl_ros replay'} <= set(out), out


@pytest.mark.parametrize('type_name', MSG_TYPES)
def test_interface_show_every_type(ros2, type_name):
    name = type_name.rsplit('/', 1)[-1]
    path = os.path.join(ros_helpers.REPO_ROOT, 'msg_schemas', type_name.split('/')[1],
                        name + ('.msg' if '/msg/' in type_name else '.srv'))
    out = run_ros2('interface', 'show', type_name).stdout
    # every field line of the source definition appears in what ros2 shows
    with open(path) as f:
        fields = [ln.split('#')[0].split() for ln in f if ln.split('#')[0].strip()]
    for words in fields:
        pattern = r'(?m)^\s*' + r'\s+'.join(map(re.escape, words)) + r'(\s|$)'
        assert re.search(pattern, out), (words, out)


def test_missing_params_file_is_one_line_and_exit_2(ros2, tmp_path):
    missing = tmp_path / 'nope.yaml'
    proc = run_ros2('run', 'elirl_ros', 'learner', '--ros-args', '--params-file', missing,
                    check=False, timeout=60)
    assert proc.returncode == 2, proc
    # (ros2 run adds its own '[ros2run]: Process exited with failure 2')
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines()
             if ln.strip() and not ln.startswith('[ros2run]')]
    assert lines == [f"learner: cannot start: params file '{missing}' does not exist"], lines


def test_refused_start_value_is_reported_once(ros2):
    proc = run_ros2('run', 'elirl_ros', 'learner', '--ros-args', '-p', 'lam:=0.0',
                    check=False, timeout=60)
    assert proc.returncode == 2, proc
    text = proc.stdout + proc.stderr
    assert text.count('lam must be > 0') == 1, text
    assert 'rejected parameter change' not in text, text
    assert 'Traceback' not in text, text


def test_typo_in_params_file_is_named(learner):
    assert ("parameter 'hesian' (from a params file or -p) is not a parameter of "
            "elirl_learner and is ignored; did you mean 'hessian'?") in learner.stderr


def test_node_list_and_info(learner):
    ros2_until(lambda p: NODE in p.stdout.split(), 'node', 'list', *SPIN, timeout=TIMEOUT)
    info = ros2_until(lambda p: 'Service Servers:' in p.stdout and f'{NS}/list_tasks' in p.stdout,
                      'node', 'info', NODE, *SPIN, timeout=TIMEOUT).stdout
    for line in (f'{NS}/tasks: elirl_msgs/msg/TaskDescription',
                 f'{NS}/demonstrations: elirl_msgs/msg/Demonstration',
                 f'{NS}/task_rewards: elirl_msgs/msg/TaskReward',
                 f'{NS}/knowledge_base: elirl_msgs/msg/KnowledgeBase',
                 '/diagnostics: diagnostic_msgs/msg/DiagnosticArray',
                 f'{NS}/get_task_reward: elirl_msgs/srv/GetTaskReward',
                 f'{NS}/reoptimize: std_srvs/srv/Trigger'):
        assert line in info, info


def test_topic_and_service_list_with_types(learner):
    topics = ros2_until(lambda p: f'{NS}/knowledge_base' in p.stdout, 'topic', 'list', '-t',
                        *SPIN, timeout=TIMEOUT).stdout
    for line in (f'{NS}/tasks [elirl_msgs/msg/TaskDescription]',
                 f'{NS}/demonstrations [elirl_msgs/msg/Demonstration]',
                 f'{NS}/task_rewards [elirl_msgs/msg/TaskReward]',
                 f'{NS}/knowledge_base [elirl_msgs/msg/KnowledgeBase]'):
        assert line in topics, topics
    services = ros2_until(lambda p: f'{NS}/save_knowledge_base' in p.stdout, 'service', 'list',
                          '-t', *SPIN, timeout=TIMEOUT).stdout
    for line in (f'{NS}/get_task_reward [elirl_msgs/srv/GetTaskReward]',
                 f'{NS}/list_tasks [elirl_msgs/srv/ListTasks]',
                 f'{NS}/reoptimize [std_srvs/srv/Trigger]',
                 f'{NS}/save_knowledge_base [std_srvs/srv/Trigger]'):
        assert line in services, services


def test_param_list_get_describe(learner):
    names = ros2_until(lambda p: 'knowledge_base' in p.stdout, 'param', 'list', NODE, *SPIN,
                       timeout=TIMEOUT).stdout.split()
    from elirl_ros.node.learner import PARAMETERS
    assert set(PARAMETERS) <= set(names), names
    # the namespaced params-file values are in effect (the /** key)
    assert run_ros2('param', 'get', NODE, 'k', *SPIN).stdout.strip() == 'Integer value is: 4'
    assert run_ros2('param', 'get', NODE, 'diagnostics_period',
                    *SPIN).stdout.strip() == 'Double value is: 5.0'
    desc = run_ros2('param', 'describe', NODE, 'lam', *SPIN).stdout
    assert 'Additional constraints: lam > 0 and lam <= 1e+09' in desc, desc
    assert 'Read only: true' in desc or 'Read only: True' in desc, desc
    desc = run_ros2('param', 'describe', NODE, 'hessian', *SPIN).stdout
    assert 'one of exact, covariance, sampled, identity' in desc, desc


def test_param_set_refusals_and_accepted_change(learner, ros_context):
    out = _param_set('k', '3')
    assert 'Setting parameter failed' in out and 'read-only' in out, out
    out = _param_set('diagnostics_period', '-1.0')
    assert ('Setting parameter failed' in out
            and 'diagnostics_period out of range Min: 0.01, Max: 3600.0' in out), out
    out = _param_set('max_queued_messages', '0')
    assert 'Setting parameter failed' in out and 'max_queued_messages' in out, out

    # an accepted change takes effect: 5 s -> 0.2 s between /diagnostics reports
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    node = rclpy.create_node('cli_diag_listener', context=ros_context)
    got = []
    node.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda m: got.extend(s for s in m.status if s.name.startswith(NODE)),
        ros_helpers.reliable_qos(10))
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    assert ros_helpers.spin_until(ex, lambda: node.count_publishers('/diagnostics') > 0, TIMEOUT)
    out = _param_set('diagnostics_period', '0.2')
    assert out.strip() == 'Set parameter successful', out
    assert run_ros2('param', 'get', NODE, 'diagnostics_period',
                    *SPIN).stdout.strip() == 'Double value is: 0.2'
    n = len(got)
    # at 5 s a report takes 5 s; at 0.2 s, ten arrive in 2 s (bounded wait, not a sleep)
    assert ros_helpers.spin_until(ex, lambda: len(got) >= n + 10, 20.0), len(got) - n
    run_ros2('param', 'set', NODE, 'diagnostics_period', '5.0', *SPIN)
    ex.shutdown()
    node.destroy_node()


def _param_set(*args):
    proc = run_ros2('param', 'set', NODE, *args, *SPIN, check=False)
    return proc.stdout + proc.stderr


def _replay(learner):
    if getattr(learner, 'replayed', None) is None:
        proc = ros_helpers.RosProcess(
            [ros_helpers.executable('replay'), BAG, '--json', '--progress-every', '0.5',
             '--ros-args',
             '-r', f'/tasks:={NS}/tasks', '-r', f'/demonstrations:={NS}/demonstrations'],
            name='replay')
        rc = proc.finish(300)
        assert rc == 0, proc.describe()
        learner.replayed = proc.events[-1]
        learner.replay_events = proc.events
    return learner.replayed


def test_replay_progress_and_one_info_line_per_update(learner):
    summary = _replay(learner)
    assert summary['event'] == 'done' and summary['rewards_waited'] == 64, summary
    progress = [e for e in learner.replay_events if e['event'] == 'progress']
    # 64 fits take seconds: a line every 0.5 s, counts increasing, within the total
    assert progress, learner.replay_events
    sent = [e['sent'] for e in progress]
    assert sent == sorted(sent) and all(0 < n <= e['total'] for n, e in zip(sent, progress))
    lines = re.findall(r"\[INFO\] \[[0-9.]+\] \[cli\.elirl_learner\]: (update: .*)",
                       learner.stderr)
    assert len(lines) == 64, lines
    assert re.fullmatch(r"update: task 'objectworld-000', 1 demos, fit \+ ELIRL update "
                        r"[0-9.]+ s, version 1, [0-9]+ tasks", lines[0]), lines[0]
    assert lines[-1].endswith(', version 64, 16 tasks'), lines[-1]


def test_service_call_every_service(learner):
    summary = _replay(learner)
    assert summary['reward_timeouts'] == 0, summary
    out = run_ros2('service', 'call', f'{NS}/list_tasks', 'elirl_msgs/srv/ListTasks').stdout
    assert "task_ids=['objectworld-000', 'objectworld-001'" in out, out
    assert 'version=64' in out, out
    out = run_ros2('service', 'call', f'{NS}/get_task_reward', 'elirl_msgs/srv/GetTaskReward',
                   '{task_id: objectworld-003}').stdout
    assert 'found=True' in out and "task_id='objectworld-003'" in out, out
    out = run_ros2('service', 'call', f'{NS}/get_task_reward', 'elirl_msgs/srv/GetTaskReward',
                   '{task_id: nope}').stdout
    assert 'found=False' in out and "task 'nope' is unknown" in out, out
    out = run_ros2('service', 'call', f'{NS}/reoptimize', 'std_srvs/srv/Trigger').stdout
    assert ('success=True' in out
            and "message='re-encoded 16 tasks against the current L; version 65'" in out), out
    out = run_ros2('service', 'call', f'{NS}/save_knowledge_base', 'std_srvs/srv/Trigger').stdout
    assert 'success=True' in out and f'knowledge base saved in {learner.kb}' in out, out


def test_logs_a_person_can_follow(learner):
    """Issue 29 item 2: start-up (what differs from the defaults), reoptimize, saves."""
    _replay(learner)
    text = learner.stderr
    assert (f"parameters that differ from the defaults: k=4, knowledge_base='{learner.kb}', "
            'diagnostics_period=5.0') in text, text
    # after test_service_call_every_service's reoptimize and save_knowledge_base
    assert re.search(r'reoptimize: re-encoded 16 tasks against the current L in [0-9.]+ s; '
                     rf'saved version 65 to {re.escape(str(learner.kb))}', text), text
    assert f'saved version 65 to {learner.kb} (save_knowledge_base)' in text, text
    # one save per update is DEBUG: no INFO line per update's save
    assert text.count('saved version') == 2, text


# ----------------------------------------------------------------------------- ros2 launch

def _stop_cleanly(proc):
    """SIGINT to the launch's process group (a terminal's Ctrl-C); return the output."""
    rc = proc.stop(timeout=60, stacks_after=4.0)    # a hung teardown's native stacks
    text = '\n'.join(proc.text) + proc.stderr
    assert rc == 0, text
    assert 'Traceback' not in text and 'process has died' not in text, text
    return text


def test_ros2_launch_learner_with_arguments(ros2, tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text('/**:\n  ros__parameters:\n    k: 3\n')
    kb = tmp_path / 'kb'
    node = '/launched/elirl_learner'
    proc = spawn_ros2('launch', 'elirl_ros', 'learner.launch.py', 'namespace:=launched',
                      f'params_file:={params}', f'knowledge_base:={kb}', 'log_level:=warn')
    with proc:
        ros2_until(lambda p: p.stdout.strip() == 'Integer value is: 3', 'param', 'get', node,
                   'k', *SPIN, timeout=TIMEOUT)
        out = run_ros2('param', 'get', node, 'knowledge_base', *SPIN).stdout.strip()
        assert out == f'String value is: {kb}', out
        text = _stop_cleanly(proc)
    assert 'process has finished cleanly' in text, text
    # log_level:=warn: the INFO start-up line is not printed
    assert 'learner up' not in text, text


@pytest.mark.parametrize('launch_file', ['learner.launch.py', 'multi_robot.launch.py'])
def test_ros2_launch_shows_use_sim_time(ros2, launch_file):
    out = run_ros2('launch', 'elirl_ros', launch_file, '--show-args').stdout
    assert "'use_sim_time':" in out and "(default: 'false')" in out, out


def test_ros2_launch_multi_robot(ros2, tmp_path):
    proc = spawn_ros2('launch', 'elirl_ros', 'multi_robot.launch.py',
                      f'knowledge_base_root:={tmp_path}')
    with proc:
        nodes = ros2_until(lambda p: {'/robot1/elirl_learner', '/robot2/elirl_learner'}
                           <= set(p.stdout.split()), 'node', 'list', *SPIN,
                           timeout=TIMEOUT).stdout
        assert nodes
        for robot in ('robot1', 'robot2'):
            out = run_ros2('param', 'get', f'/{robot}/elirl_learner', 'knowledge_base',
                           *SPIN).stdout.strip()
            assert out == f'String value is: {tmp_path / robot}', out
        services = ros2_until(lambda p: '/robot2/list_tasks' in p.stdout, 'service', 'list',
                              *SPIN, timeout=TIMEOUT).stdout
        assert '/robot1/list_tasks' in services, services
        text = _stop_cleanly(proc)
    assert text.count('process has finished cleanly') == 2, text


# ----------------------------------------------------------------------------- late subscriber

def test_late_subscriber_gets_exactly_the_current_rewards(learner, ros_context):
    """
    After the replay (and the reoptimize above), a new subscriber gets one current state.

    ``knowledge_base`` (latched, depth 1): exactly one message, at the learner's
    version, whose theta_t = L s_t is ``get_task_reward``'s theta for every task;
    ``task_rewards`` (latched, depth 1): exactly one message, the latest update's,
    equal to ``get_task_reward``'s answer for its task. The reader asks for a deep
    history (1000): whatever the learner latches, it would receive.
    """
    _replay(learner)
    import numpy as np
    import rclpy
    from elirl_msgs.msg import KnowledgeBase, TaskReward
    from elirl_msgs.srv import GetTaskReward, ListTasks
    from rclpy.executors import SingleThreadedExecutor

    from elirl_ros.node.qos import rewards_from_knowledge_base
    node = rclpy.create_node('cli_late_subscriber', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    deep = ros_helpers.reliable_qos(1000, transient_local=True)
    kbs, rewards = [], []
    node.create_subscription(KnowledgeBase, f'{NS}/knowledge_base', kbs.append, deep)
    node.create_subscription(TaskReward, f'{NS}/task_rewards', rewards.append, deep)
    assert ros_helpers.spin_until(ex, lambda: kbs and rewards, TIMEOUT), (len(kbs), len(rewards))
    # nothing superseded follows (a bounded check for absence, not a synchronisation)
    ros_helpers.spin_until(ex, lambda: len(kbs) > 1 or len(rewards) > 1, 2.0)
    assert (len(kbs), len(rewards)) == (1, 1)

    def call(client, request):
        resp = ros_helpers.call_service(ex, client, request, TIMEOUT)
        assert resp is not None, f'no answer from {client.srv_name}'
        return resp

    listing = call(node.create_client(ListTasks, f'{NS}/list_tasks'), ListTasks.Request())
    assert kbs[0].version == rewards[0].version == listing.version
    theta = rewards_from_knowledge_base(kbs[0])
    assert list(theta) == list(listing.task_ids) and len(theta) == 16
    get = node.create_client(GetTaskReward, f'{NS}/get_task_reward')
    for t in listing.task_ids:
        resp = call(get, GetTaskReward.Request(task_id=t))
        assert resp.found and resp.reward.version == listing.version
        assert np.array_equal(theta[t], np.array(resp.reward.theta)), t
        if t == rewards[0].task_id:
            for field in ('theta', 'code', 'alpha'):
                assert np.array_equal(getattr(rewards[0], field), getattr(resp.reward, field))
            assert rewards[0].num_demonstrations == resp.reward.num_demonstrations
    ex.shutdown()
    node.destroy_node()


def test_topic_echo_once_returns_the_current_reward(learner):
    _replay(learner)
    version = re.search(r'version=(\d+)', run_ros2('service', 'call', f'{NS}/list_tasks',
                                                   'elirl_msgs/srv/ListTasks').stdout).group(1)
    # the README's command: an explicit type subscribes volatile unless the QoS is given
    out = run_ros2('topic', 'echo', '--once', '--qos-durability', 'transient_local',
                   '--qos-reliability', 'reliable', f'{NS}/task_rewards',
                   'elirl_msgs/msg/TaskReward', timeout=TIMEOUT).stdout
    assert re.search(rf'^version: {version}$', out, re.M), out
    assert re.search(r"^task_id: objectworld-0\d\d$", out, re.M), out
    out = run_ros2('topic', 'echo', '--once', '--qos-durability', 'transient_local',
                   '--qos-reliability', 'reliable', f'{NS}/knowledge_base',
                   'elirl_msgs/msg/KnowledgeBase', '--field', 'version',
                   timeout=TIMEOUT).stdout
    assert out.split()[0] == version, out


# ----------------------------------------------------------------------------- reward map

def test_reward_map_of_the_latest_grid_task(learner, ros_context):
    """The latched OccupancyGrid is the latest refit task's reward, F theta, scaled 0..100."""
    _replay(learner)
    import numpy as np
    import rclpy
    from elirl_msgs.msg import TaskReward
    from elirl_msgs.srv import GetTaskReward
    from nav_msgs.msg import OccupancyGrid
    from rclpy.executors import SingleThreadedExecutor

    from elirl_ros.bag.mcap_io import BagReader
    node = rclpy.create_node('cli_map_subscriber', context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    latched = ros_helpers.reliable_qos(1, transient_local=True)
    maps, rewards = [], []
    node.create_subscription(OccupancyGrid, f'{NS}/reward_map', maps.append, latched)
    node.create_subscription(TaskReward, f'{NS}/task_rewards', rewards.append, latched)
    assert ros_helpers.spin_until(ex, lambda: maps and rewards, TIMEOUT)
    grid = maps[0]
    assert (grid.info.width, grid.info.height, grid.info.resolution) == (8, 8, 1.0)
    assert grid.header.frame_id == 'map'
    task_id = rewards[0].task_id              # the most recently refit task
    get = node.create_client(GetTaskReward, f'{NS}/get_task_reward')
    resp = ros_helpers.call_service(ex, get, GetTaskReward.Request(task_id=task_id), TIMEOUT)
    assert resp is not None, 'no answer from get_task_reward'
    theta = np.array(resp.reward.theta)
    # the task's features from the bag's description: cells = scaled(features @ theta)
    with BagReader(BAG) as r:
        desc = next(m for _, m in r.read_messages(['/tasks']) if m.task_id == task_id)
    F = np.asarray(desc.features, dtype=np.float64).reshape(desc.num_states, desc.feature_dim)
    rew = F @ theta
    expected = np.rint(100 * (rew - rew.min()) / (rew.max() - rew.min())).astype(np.int8)
    np.testing.assert_array_equal(np.array(grid.data, dtype=np.int8), expected)
    ex.shutdown()
    node.destroy_node()


def _daemon_pids():
    """Return the PIDs of the ros2 daemons of this run's ROS_DOMAIN_ID (from /proc)."""
    domain = ['--ros-domain-id', os.environ['ROS_DOMAIN_ID']]
    pids = []
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as fh:
                argv = fh.read().decode(errors='replace').split('\0')
        except OSError:
            continue
        if any('ros2cli.daemon.daemonize' in a for a in argv) and any(
                argv[i:i + 2] == domain for i in range(len(argv))):
            pids.append(int(pid))
    return pids


def test_the_test_run_stops_the_ros2_daemon_it_started(ros2):
    """
    ``ros_helpers.stop_ros2_daemon`` (called by conftest when a run ends) stops it.

    ``ros2 service call`` and other verbs start a daemon for the domain, which
    outlives the run: before, every ``make soak`` run left one behind.
    """
    run_ros2('daemon', 'start')
    assert wait_until(_daemon_pids, 30), 'no ros2 daemon for this domain after daemon start'
    proc = ros_helpers.stop_ros2_daemon()
    assert proc is not None and proc.returncode == 0, proc
    assert wait_until(lambda: not _daemon_pids(), 30), _daemon_pids()
