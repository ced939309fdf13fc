"""
The learner node over DDS: real ``learner`` processes on loopback, a client in this process.

- replay of a bag (wait-for-reward rule) gives bit-identical theta to offline
  learning (``elirl_ros.bag.__main__.learn_from_bag``) and to the core called directly;
- SIGKILL mid-stream + restart from the knowledge base ends with the same rewards;
- every bad-input case is rejected, reported on /diagnostics, and changes nothing;
- queries answer within 100 ms while a long fit runs (nine in ten; the rest in < 1 s);
- invalid parameters are rejected with a reason (start-up and at runtime).
"""

import os
import signal
import time

import numpy as np
import pytest

from ros_helpers import call_service, require_ros, ros_context, spawn_executable

rclpy = require_ros()

from elirl_msgs.msg import (Demonstration, KnowledgeBase, TaskDescription,  # noqa: E402
                            TaskReward)
from elirl_msgs.srv import GetTaskReward, ListTasks  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from elirl_ros.bag.__main__ import learn_from_bag, write_task_bag  # noqa: E402
from elirl_ros.bag.mcap_io import BagReader  # noqa: E402
from elirl_ros.domains.objectworld import small_objectworld_tasks  # noqa: E402
from elirl_ros.engine import EngineConfig  # noqa: E402
from elirl_ros.node import qos  # noqa: E402

pytestmark = pytest.mark.ros

TIMEOUT = 60.0
#: Learner settings of these tests (fast fits on small MDPs).
PARAMS = {'k': 3, 'mu': 0.1, 'lam': 1e-2, 'seed': 3, 'hessian': 'exact', 'tol': 1e-8,
          'max_iter': 200}


def ros_args(params):
    out = ['--ros-args', '--log-level', 'warn']
    for key, value in params.items():
        out += ['-p', f'{key}:={value!r}' if isinstance(value, str) else f'{key}:={value}']
    return out


def start_learner(params=None, *extra):
    return spawn_executable('learner', '--shutdown-timeout', 5,
                            *ros_args({**PARAMS, **(params or {})}), *extra)


def engine_config(**over):
    return EngineConfig(**{**PARAMS, **over})


class Client:
    """Test-side node: publishes tasks/demos, follows rewards and diagnostics, calls services."""

    def __init__(self, ctx, name='test_client', namespace=None):
        from rclpy.executors import SingleThreadedExecutor
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = rclpy.create_node(name, context=ctx, namespace=namespace)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.pub_tasks = self.node.create_publisher(TaskDescription, 'tasks', qos.tasks_qos())
        self.pub_demos = self.node.create_publisher(Demonstration, 'demonstrations',
                                                    qos.demonstrations_qos())
        self.rewards = {}             # task_id -> latest TaskReward
        self.reward_log = []
        self.kbs = []
        self.diags = []
        # the writer latches one sample (depth 1); a deeper reader history keeps every
        # reward of a coalesced multi-task update until the executor takes them
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        self.node.create_subscription(TaskReward, 'task_rewards', self._on_reward, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.node.create_subscription(KnowledgeBase, 'knowledge_base', self.kbs.append,
                                      qos.knowledge_base_qos())
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append,
                                      qos.diagnostics_qos())
        self.cli_reward = self.node.create_client(GetTaskReward, 'get_task_reward')
        self.cli_list = self.node.create_client(ListTasks, 'list_tasks')
        self.cli_reopt = self.node.create_client(Trigger, 'reoptimize')
        self.cli_save = self.node.create_client(Trigger, 'save_knowledge_base')
        self.sent = {}

    def _on_reward(self, msg):
        self.rewards[msg.task_id] = msg
        self.reward_log.append(msg)

    def spin_until(self, pred, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while not pred():
            left = deadline - time.monotonic()
            if left <= 0:
                return bool(pred())
            self.executor.spin_once(timeout_sec=min(0.02, left))
        return True

    def connect(self, timeout=TIMEOUT):
        """Wait until a learner's subscriptions and services are matched."""
        ok = self.spin_until(lambda: self.pub_tasks.get_subscription_count() >= 1
                             and self.pub_demos.get_subscription_count() >= 1
                             and self.cli_reward.service_is_ready()
                             and self.cli_list.service_is_ready(), timeout)
        assert ok, 'learner not discovered'

    def call(self, client, request, timeout=TIMEOUT):
        """Call ``client``'s service once; return the response."""
        resp = call_service(self.executor, client, request, timeout)
        assert resp is not None, f'no response from {client.srv_name}'
        return resp

    def reward(self, task_id):
        return self.call(self.cli_reward, GetTaskReward.Request(task_id=task_id))

    def list_tasks(self):
        return self.call(self.cli_list, ListTasks.Request())

    def diag_values(self, index=-1):
        st = self.diags[index].status[0]
        return {kv.key: kv.value for kv in st.values}, st

    def rejected_total(self):
        return int(self.diag_values()[0]['rejected_total']) if self.diags else 0

    def send(self, kind, msg, wait=True, timeout=TIMEOUT):
        """
        Publish one message; with ``wait`` follow the wait-for-reward rule.

        After a demonstration, wait until the learner published the task's
        reward with all its sent demonstrations, or reported a new reject.
        """
        if kind == 'task':
            self.pub_tasks.publish(msg)
            return
        n0 = self.rejected_total()
        self.pub_demos.publish(msg)
        self.sent[msg.task_id] = self.sent.get(msg.task_id, 0) + 1
        if not wait:
            return
        want = self.sent[msg.task_id]

        def done():
            r = self.rewards.get(msg.task_id)
            return ((r is not None and r.num_demonstrations >= want)
                    or self.rejected_total() > n0)
        assert self.spin_until(done, timeout), f'no reward for {msg.task_id} after demo {want}'

    def destroy(self):
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()


@pytest.fixture
def client(ros_context):
    c = Client(ros_context)
    yield c
    c.destroy()


def bag_messages(path):
    """Every (kind, rclpy message) of the bag, in recorded order."""
    from rclpy.serialization import deserialize_message
    out = []
    with BagReader(path) as r:
        for m in r.messages():
            if m.type_name.endswith('TaskDescription'):
                out.append(('task', deserialize_message(m.data, TaskDescription)))
            elif m.type_name.endswith('Demonstration'):
                out.append(('demo', deserialize_message(m.data, Demonstration)))
    return out


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    """Write a small Objectworld bag: 4 tasks (6x6) x 3 demonstrations, interleaved."""
    path = tmp_path_factory.mktemp('bag') / 'ow.mcap'
    tasks = small_objectworld_tasks(n_tasks=4, size=6, n_demos=3, seed=5)
    write_task_bag(path, tasks, interleave=True)
    return path, tasks


def final_thetas(client, task_ids):
    out = {}
    for t in task_ids:
        resp = client.reward(t)
        assert resp.found, resp.message
        out[t] = np.array(resp.reward.theta)
    return out


def direct_core_thetas(messages, config):
    """Run the online loop written out with the core only (MaxEntIRL + ELIRL)."""
    from elirl_ros.convert import task_spec_from_msg
    from elirl_ros.core.elirl import ELIRL
    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.core.mdp import TabularMDP, validate_demos
    base = MaxEntIRL(hessian=config.hessian, l2=config.l2, tol=config.tol,
                     max_iter=config.max_iter, n_sampled=config.n_sampled, seed=config.seed)
    model = ELIRL(k=config.k, mu=config.mu, lam=config.lam, seed=config.seed,
                  init_with_first_k=config.init_with_first_k)
    mdps, demos, alpha = {}, {}, {}
    for kind, msg in messages:
        if kind == 'task':
            s = task_spec_from_msg(msg)
            mdps[s.task_id] = TabularMDP.from_triples(
                s.num_states, s.num_actions, s.transition_rows, s.transition_cols,
                s.transition_probs, s.features.reshape(s.num_states, s.feature_dim),
                discount=s.discount or None, horizon=s.horizon or None)
            demos[s.task_id] = []
            continue
        t = msg.task_id
        demos[t] += validate_demos(mdps[t], [(np.asarray(msg.states), np.asarray(msg.actions))])
        fit = base.fit(mdps[t], demos[t], init=alpha.get(t))
        alpha[t] = np.asarray(fit.alpha, dtype=np.float64)
        model.observe(t, alpha[t], np.asarray(fit.hessian, dtype=np.float64))
    return {t: np.asarray(model.theta(t)) for t in demos}


# ----------------------------------------------------------------------------- tests

def test_node_replay_matches_offline_and_core(client, sample, tmp_path):
    import json
    import subprocess
    import sys
    path, tasks = sample
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    # one ROS parameter file for the node and for the offline command line
    params_file = tmp_path / 'learner.yaml'
    params_file.write_text('elirl_learner:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {v!r}\n' if not isinstance(v, str) else f'    {k}: {v}\n'
        for k, v in PARAMS.items()))
    out = tmp_path / 'rewards.json'
    cli = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', str(path), '--config',
                          str(params_file), '--out', str(out)], capture_output=True, text=True,
                         timeout=300)
    assert cli.returncode == 0, cli.stderr
    cli_theta = {t['task_id']: np.array(t['theta']) for t in json.loads(out.read_text())['tasks']}
    with spawn_executable('learner', '--ros-args', '--params-file', str(params_file)) as learner:
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        ids = [t.task_id for t in tasks]
        live = final_thetas(client, ids)
        listing = client.list_tasks()
        assert list(listing.task_ids) == ids
        assert list(listing.num_demonstrations) == [3] * len(ids)
        assert all(listing.has_reward)
        resp = client.reward(ids[0])
        F = tasks[0].mdp.features
        np.testing.assert_array_equal(np.array(resp.state_rewards), F @ live[ids[0]])
        assert client.spin_until(lambda: client.kbs and client.kbs[-1].version
                                 == listing.version)
        kb = client.kbs[-1]
        assert (kb.rows, kb.cols) == (F.shape[1], PARAMS['k'])
        assert learner.proc.poll() is None
    core = direct_core_thetas(messages, engine_config())
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id       # bit-identical
        assert np.array_equal(core[r.task_id], r.theta), r.task_id
        assert np.array_equal(cli_theta[r.task_id], r.theta), r.task_id
    # the latched knowledge base gives every task's final theta (theta_t = L s_t), and
    # task_rewards' one latched sample is the last update's, current
    kb_theta = qos.rewards_from_knowledge_base(client.kbs[-1])
    assert list(kb_theta) == ids
    for t in ids:
        assert np.array_equal(kb_theta[t], live[t]), t
    last = client.reward_log[-1]
    assert last.version == listing.version
    assert np.array_equal(np.array(last.theta), live[last.task_id])


def _sample_bag_live_and_offline(client, mode):
    """Learn the README sample bag offline and in a learner started with ``mode``."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(root, 'bags', 'objectworld_sample.mcap')
    offline, _ = learn_from_bag(path, EngineConfig(**mode))
    with spawn_executable('learner', '--shutdown-timeout', 5,
                          *ros_args(mode)) as learner:
        client.connect()
        for kind, msg in bag_messages(path):
            client.send(kind, msg)
        live = final_thetas(client, [r.task_id for r in offline.rewards()])
        assert learner.proc.poll() is None
    return path, offline, live


def test_node_map_encoding_learns_the_readme_sample_bag_as_offline(client):
    """A learner started with encoding:=map equals offline learning in that mode, bit for bit."""
    mode = {'encoding': 'map', 'prior_weight': 0.1, 'map_rounds': 2}
    path, offline, live = _sample_bag_live_and_offline(client, mode)
    assert offline.elirl.encoding == 'map'
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id       # bit-identical
    paper, _ = learn_from_bag(path, EngineConfig())
    assert any(not np.allclose(p.theta, live[p.task_id]) for p in paper.rewards())


def test_node_support_size_learns_the_readme_sample_bag_as_offline(client):
    """A learner started with rho and support_size serves the offline refits, to rounding."""
    from elirl_ros.core.variants import shared_support
    _, offline, live = _sample_bag_live_and_offline(client, {'rho': 0.3, 'support_size': 6})
    rows = shared_support(offline.elirl.L, 6)
    for r in offline.rewards():
        np.testing.assert_allclose(live[r.task_id], r.theta, rtol=1e-9, atol=1e-12,
                                   err_msg=r.task_id)
        assert set(np.flatnonzero(live[r.task_id])) <= set(rows.tolist()), r.task_id


def test_node_reoptimize_and_save_services(client, sample, tmp_path):
    path, tasks = sample
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    offline.reoptimize()
    with start_learner():
        client.connect()
        resp = client.call(client.cli_reopt, Trigger.Request())
        assert not resp.success and 'nothing to re-optimise' in resp.message
        resp = client.call(client.cli_save, Trigger.Request())
        assert not resp.success and 'knowledge_base parameter is empty' in resp.message
        for kind, msg in messages:
            client.send(kind, msg)
        resp = client.call(client.cli_reopt, Trigger.Request())
        assert resp.success, resp.message
        version = client.list_tasks().version
        # after the re-encoding: the knowledge base and one current reward, new version
        assert client.spin_until(lambda: client.kbs and client.kbs[-1].version == version
                                 and client.reward_log[-1].version == version)
        live = final_thetas(client, [t.task_id for t in tasks])
        kb_theta = qos.rewards_from_knowledge_base(client.kbs[-1])
        for t in live:
            assert np.array_equal(kb_theta[t], live[t]), t
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id


def test_node_sigkill_and_resume_from_knowledge_base(client, sample, tmp_path):
    path, tasks = sample
    messages = bag_messages(path)
    kb = tmp_path / 'kb'
    params = {'knowledge_base': str(kb)}
    offline, _ = learn_from_bag(str(path), engine_config())
    cut = len(messages) // 2
    with start_learner(params) as first:
        client.connect()
        for kind, msg in messages[:cut]:
            client.send(kind, msg)
        # one more demonstration, and kill without waiting: it may or may not be saved
        extra = next(i for i in range(cut, len(messages)) if messages[i][0] == 'demo')
        for kind, msg in messages[cut:extra + 1]:
            client.send(kind, msg, wait=False)
        first.proc.kill()
        assert first.proc.wait(10) == -9
    # A fresh participant: the old one still matches the killed learner's endpoints
    # until their DDS lease expires, so its service calls could go to the dead server.
    with ros_context() as ctx2, start_learner(params):
        client = Client(ctx2, 'test_client_2')
        client.connect()
        listing = client.list_tasks()
        done = dict(zip(listing.task_ids, listing.num_demonstrations))
        # resumed: the latched knowledge base holds every fitted task on start-up
        fitted = [t for t, has in zip(listing.task_ids, listing.has_reward) if has]
        assert client.spin_until(lambda: client.kbs and set(fitted)
                                 <= set(client.kbs[-1].task_ids))
        seen, rest = {}, []
        for kind, msg in messages:
            if kind == 'demo':
                seen[msg.task_id] = seen.get(msg.task_id, 0) + 1
                if seen[msg.task_id] <= done.get(msg.task_id, 0):
                    continue
            rest.append((kind, msg))
        client.sent = dict(done)
        for kind, msg in rest:
            client.send(kind, msg)
        live = final_thetas(client, [t.task_id for t in tasks])
        client.destroy()
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id


def test_node_sigterm_saves_and_resumes_and_checks_parameters(sample, tmp_path):
    # a fresh participant per learner incarnation (see the SIGKILL test)
    path, tasks = sample
    messages = bag_messages(path)
    kb = tmp_path / 'kb'
    offline, _ = learn_from_bag(str(path), engine_config())
    with ros_context() as ctx, start_learner({'knowledge_base': str(kb)}) as p:
        client = Client(ctx, 'test_client_a')
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        resp = client.call(client.cli_save, Trigger.Request())
        assert resp.success and str(kb) in resp.message, resp.message
        version = client.list_tasks().version
        client.destroy()
        p.proc.terminate()
        assert p.proc.wait(20) == 0, p.describe()
    assert (kb / 'MANIFEST.json').is_file()
    # other learning parameters: refuses to resume, says why, exits non-zero
    with start_learner({'knowledge_base': str(kb), 'k': 4}) as p:
        assert p.wait(TIMEOUT) == 2
    assert 'different parameters' in p.stderr and "'k'" in p.stderr, p.stderr
    with ros_context() as ctx, start_learner({'knowledge_base': str(kb)}):
        client = Client(ctx, 'test_client_b')
        client.connect()
        assert client.list_tasks().version == version
        ids = [t.task_id for t in tasks]
        # latched on start-up: the knowledge base (every task) and one current reward
        assert client.spin_until(lambda: client.kbs and client.reward_log)
        assert client.kbs[-1].version == version == client.reward_log[-1].version
        live = final_thetas(client, ids)
        kb_theta = qos.rewards_from_knowledge_base(client.kbs[-1])
        client.destroy()
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id
        assert np.array_equal(kb_theta[r.task_id], r.theta), r.task_id


def test_node_signals_during_the_clean_shutdown_neither_cut_it_short_nor_crash(tmp_path):
    """
    SIGINT during a long fit, then SIGTERM and SIGINT while the learner shuts down.

    The running fit finishes and is saved, and the learner exits 0. rclpy's signal
    thread is taken down first (``end_ros_signal_handling``): a SIGTERM that reached
    it while a fitter destroyed its node once crashed the fitter (SIGSEGV in
    ``rcl_trigger_guard_condition``).
    """
    tasks, messages = _big_task_messages()
    first = [m for m in messages if m[1].task_id == tasks[0].task_id]
    kb = tmp_path / 'kb'
    params = {**PARAMS, 'hessian': 'exact', 'knowledge_base': str(kb),
              'diagnostics_period': 0.05}
    with ros_context() as ctx, spawn_executable('learner', '--shutdown-timeout', 120,
                                                *ros_args(params)) as p:
        client = Client(ctx, 'test_client_signals')
        client.connect()
        client.send(*first[0])

        def state():
            if not client.diags:
                return -1, -1, 1.0
            values, _ = client.diag_values()
            return int(values['tasks']), int(values['batches']), float(values['busy_seconds'])
        # The description's batch first, on its own: a batch running after it is the fit.
        # (Waiting for a fit to have run 0.5 s instead failed where the fit took < 0.5 s.)
        assert client.spin_until(lambda: state()[0] == 1 and state()[2] == 0.0), p.describe()
        described = state()[1]
        client.send(*first[1], wait=False)           # the demonstration's fit starts
        assert client.spin_until(lambda: state()[1] == described and state()[2] > 0.0,
                                 TIMEOUT), p.describe()
        client.destroy()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGINT, signal.SIGTERM):
            p.proc.send_signal(sig)
            time.sleep(0.1)
        assert p.wait(150) == 0, p.describe()
    with ros_context() as ctx, start_learner({**params, 'diagnostics_period': 1.0}):
        client = Client(ctx, 'test_client_signals_b')
        client.connect()
        listing = client.list_tasks()
        client.destroy()
    assert dict(zip(listing.task_ids, listing.num_demonstrations)) == {tasks[0].task_id: 1}


def test_node_relative_names_follow_the_namespace(ros_context, sample):
    path, tasks = sample
    all_messages = bag_messages(path)
    first = all_messages[0][1].task_id
    messages = [all_messages[0], next(m for m in all_messages
                                      if m[0] == 'demo' and m[1].task_id == first)]
    with start_learner({}, '-r', '__ns:=/robot1'):
        client = Client(ros_context, 'test_client_ns', namespace='/robot1')
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        assert client.reward(messages[0][1].task_id).found
        names = dict(client.node.get_service_names_and_types())
        assert '/robot1/get_task_reward' in names and '/robot1/reoptimize' in names
        client.destroy()


def _bad_inputs(task):
    """(kind, message, expected reason, text in the reason) for every bad-input case."""
    from elirl_ros.convert import task_spec_from_mdp
    spec = task_spec_from_mdp('good', task.mdp)

    def desc(**over):
        m = TaskDescription()
        m.task_id = over.pop('task_id', 'bad')
        m.num_states, m.num_actions, m.feature_dim = (spec.num_states, spec.num_actions,
                                                      spec.feature_dim)
        m.features = [float(x) for x in spec.features]
        m.transition_rows = [int(x) for x in spec.transition_rows]
        m.transition_cols = [int(x) for x in spec.transition_cols]
        m.transition_probs = [float(x) for x in spec.transition_probs]
        m.discount = spec.discount
        for k, v in over.items():
            setattr(m, k, v)
        return m

    def demo(**over):
        m = Demonstration()
        m.task_id = over.pop('task_id', 'good')
        m.states, m.actions = [0, 1, 2], [0, 1, 2]
        for k, v in over.items():
            setattr(m, k, v)
        return m

    S, A, d = spec.num_states, spec.num_actions, spec.feature_dim
    nan_feat = [float(x) for x in spec.features]
    nan_feat[3] = float('nan')
    probs = [float(x) for x in spec.transition_probs]
    probs[0] *= 0.5
    return [
        ('task', desc(task_id=''), 'empty_task_id', 'non-empty'),
        ('task', desc(features=nan_feat), 'invalid_task', 'finite'),
        ('task', desc(transition_probs=probs), 'invalid_task', 'sum'),
        ('task', desc(feature_dim=d - 1, features=[0.5] * (S * (d - 1))),
         'group_dim_mismatch', 'feature_dim'),
        ('task', desc(feature_dim=d - 1, features=[0.5] * (S * (d - 1)), group_id='g2'),
         'feature_dim_mismatch', 'rows'),
        ('task', desc(features=[1.0] * (S * d - 1)), 'invalid_task', 'entries'),
        ('task', desc(task_id='good', discount=0.5), 'conflicting_task', 'discount'),
        ('task', desc(kind=1), 'invalid_task', 'unknown dynamics family'),
        ('task', desc(kind=7), 'unsupported_kind', 'kind=7'),
        ('task', desc(discount=0.0), 'invalid_task', 'discount'),
        ('demo', demo(states=[0, S], actions=[0, 0]), 'invalid_demo', str(S)),
        ('demo', demo(states=[0, 1], actions=[0, A]), 'invalid_demo', str(A)),
        ('demo', demo(states=[0, 1, 2], actions=[0, 1]), 'invalid_demo', 'length'),
        ('demo', demo(states=[], actions=[]), 'invalid_demo', ''),
        ('demo', demo(kind=1, states=[], actions=[], state_dim=2, action_dim=1,
                      state_sequence=[0.0, float('nan')], action_sequence=[0.0]),
         'kind_mismatch', 'kind=1'),
        ('demo', demo(task_id=''), 'empty_task_id', 'non-empty'),
    ]


def description_msg(task_id, spec, scale=1.0):
    """Build a TaskDescription of ``spec`` (an engine TaskSpec), features times ``scale``."""
    return TaskDescription(task_id=task_id, num_states=spec.num_states,
                           num_actions=spec.num_actions, feature_dim=spec.feature_dim,
                           features=[float(x) * scale for x in spec.features],
                           transition_rows=[int(x) for x in spec.transition_rows],
                           transition_cols=[int(x) for x in spec.transition_cols],
                           transition_probs=[float(x) for x in spec.transition_probs],
                           discount=spec.discount)


def test_node_bad_input_rejected_reported_and_harmless(client, sample):
    path, tasks = sample
    task = tasks[0]
    from elirl_ros.convert import task_spec_from_mdp
    spec = task_spec_from_mdp('good', task.mdp)
    good = description_msg('good', spec)
    with start_learner({'diagnostics_period': 0.2}) as learner:
        client.connect()
        client.send('task', good)
        states, actions = task.demos[0]
        client.send('demo', Demonstration(task_id='good', states=[int(s) for s in states],
                                          actions=[int(a) for a in actions]))
        before = client.reward('good')
        assert before.found
        assert client.spin_until(lambda: client.diags)
        for kind, msg, reason, text in _bad_inputs(task):
            n_reason = int(client.diag_values()[0][f'rejects.{reason}'])
            n_total = client.rejected_total()
            n_diags = len(client.diags)
            client.send(kind, msg, wait=False)

            def warned():
                # the report right after the reject: WARN, naming the reason, counted
                for d in client.diags[n_diags:]:
                    st = d.status[0]
                    values = {kv.key: kv.value for kv in st.values}
                    if (st.level == bytes([1]) and st.message.startswith(reason)
                            and int(values[f'rejects.{reason}']) == n_reason + 1):
                        return st, values
                return None
            assert client.spin_until(warned, 20), (reason, text, client.diag_values()[0])
            st, values = warned()
            assert text in st.message, (text, st.message)
            assert int(values['rejected_total']) == n_total + 1, reason
            # alive, and what was learned is unchanged
            after = client.reward('good')
            assert after.found
            assert list(after.reward.theta) == list(before.reward.theta)
            assert after.reward.version == before.reward.version
            assert learner.proc.poll() is None
        assert [t for t in client.list_tasks().task_ids] == ['good']
        # periodic reports return to OK
        n = len(client.diags)
        assert client.spin_until(lambda: len(client.diags) > n + 1
                                 and client.diags[-1].status[0].level == bytes([0]))


def test_node_failed_fit_is_an_error_on_diagnostics(client, sample):
    """A fit that fails (features of 1e200: L-BFGS diverges) is reported at ERROR level."""
    path, tasks = sample
    task = tasks[0]
    from elirl_ros.convert import task_spec_from_mdp
    spec = task_spec_from_mdp('x', task.mdp)
    states, actions = (list(map(int, x)) for x in task.demos[0])
    with start_learner({'diagnostics_period': 0.2}) as learner:
        client.connect()
        client.send('task', description_msg('good', spec))
        client.send('demo', Demonstration(task_id='good', states=states, actions=actions))
        before = client.reward('good')
        client.send('task', description_msg('huge', spec, scale=1e200))
        client.send('demo', Demonstration(task_id='huge', states=states, actions=actions))

        def errors():
            return [d.status[0] for d in client.diags if d.status[0].level == bytes([2])]
        assert client.spin_until(errors)
        st = errors()[0]
        assert st.message.startswith('fit_failed') and 'huge' in st.message, st.message
        assert {kv.key: kv.value for kv in st.values}['rejects.fit_failed'] == '1'
        resp = client.reward('huge')
        assert not resp.found and 'no reward estimate yet' in resp.message
        after = client.reward('good')
        assert list(after.reward.theta) == list(before.reward.theta)
        assert after.reward.version == before.reward.version
        assert learner.proc.poll() is None


def test_node_buffers_demos_of_undescribed_tasks(client, sample):
    path, tasks = sample
    task = tasks[0]
    from elirl_ros.convert import task_spec_from_mdp
    spec = task_spec_from_mdp('late', task.mdp)
    with start_learner({'max_buffered_demos': 2, 'diagnostics_period': 0.2}):
        client.connect()
        for states, actions in task.demos:  # 3 demos, buffer of 2: the oldest is dropped
            client.send('demo', Demonstration(task_id='late', states=[int(s) for s in states],
                                              actions=[int(a) for a in actions]), wait=False)
        assert client.spin_until(lambda: client.diags and int(
            client.diag_values()[0]['rejects.buffer_overflow']) == 1)
        resp = client.reward('late')
        assert not resp.found and 'unknown' in resp.message
        msg = description_msg('late', spec)
        client.send('task', msg)
        assert client.spin_until(lambda: 'late' in client.rewards)
        assert client.rewards['late'].num_demonstrations == 2


def _big_task_messages(size=32, seed=1):
    from elirl_ros.convert import demo_to_dict, task_spec_from_mdp, task_spec_to_dict
    from elirl_ros.engine import DemoRecord
    tasks = small_objectworld_tasks(n_tasks=2, size=size, n_demos=6, seed=seed)
    out = []
    for t in tasks:
        d = task_spec_to_dict(task_spec_from_mdp(t.task_id, t.mdp))
        d.pop('header')
        out.append(('task', TaskDescription(**{k: (list(map(float, v))
                                                   if k in ('features', 'transition_probs')
                                                   else list(map(int, v))
                                                   if k.startswith('transition') else v)
                                               for k, v in d.items()
                                               if k not in ('dynamics_params',
                                                            'feature_params')})))
        for s, a in t.demos:
            rec = demo_to_dict(DemoRecord(task_id=t.task_id, states=s, actions=a))
            out.append(('demo', Demonstration(task_id=rec['task_id'],
                                              states=[int(x) for x in s],
                                              actions=[int(x) for x in a])))
    return tasks, out


def test_node_queries_answer_within_100ms_during_a_fit(client):
    """
    Check that reward queries answer within 100 ms while a fit runs (nine in ten).

    A query counts as 'during a fit' when the /diagnostics reports just before and
    just after it both show the same batch running (same ``batches``, busy > 0).
    """
    tasks, messages = _big_task_messages()
    first = [m for m in messages if m[1].task_id == tasks[0].task_id]
    second = [m for m in messages if m[1].task_id == tasks[1].task_id]
    with start_learner({'hessian': 'exact', 'diagnostics_period': 0.02}):
        client.connect()
        for kind, msg in first[:2]:
            client.send(kind, msg)                  # task 0 fitted with one demonstration
        for kind, msg in second[:2] + first[2:3] + second[2:3]:   # long fits start now
            client.send(kind, msg, wait=False)

        def state():
            values, _ = client.diag_values()
            return int(values['batches']), float(values['busy_seconds'])
        during, latencies = [], []
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and len(during) < 20:
            n = len(client.diags)
            assert client.spin_until(lambda: len(client.diags) > n, 5)
            before = state()
            for cli, req in ((client.cli_reward, GetTaskReward.Request(task_id=tasks[0].task_id)),
                             (client.cli_list, ListTasks.Request())):
                t0 = time.perf_counter()
                resp = client.call(cli, req)
                dt = time.perf_counter() - t0
                latencies.append(dt)
                n = len(client.diags)
                assert client.spin_until(lambda: len(client.diags) > n, 5)
                after = state()
                if before[1] > 0 and after[1] > 0 and before[0] == after[0]:
                    during.append(dt)
                before = after
            assert resp.task_ids[0] == tasks[0].task_id
            if all(t.task_id in client.rewards
                   and client.rewards[t.task_id].num_demonstrations == 2 for t in tasks):
                break                                # all fits done
        print(f'{len(during)} queries during fits: median {np.median(during) * 1e3:.1f} ms, '
              f'max {max(during, default=0) * 1e3:.1f} ms; all {len(latencies)} max '
              f'{max(latencies) * 1e3:.1f} ms')
        assert len(during) >= 10, 'too few queries fell inside a fit: make the MDP bigger'
        # Nine in ten answer within 100 ms, and none waits anywhere near a fit's length.
        # Not every one within 100 ms: under make soak's busy loops this machine stalls a
        # runnable thread for up to ~200 ms now and then, whatever it runs (a bare Python
        # thread sleeping 1 ms in a loop beside two busy loops saw 102 ms; this test saw
        # one 106-206 ms query in 1 of 3 runs, also with the fits in worker processes,
        # i.e. with no fit holding the learner's GIL). A query that waited for a fit
        # would take the rest of the fit, and most queries would.
        assert np.percentile(during, 90) < 0.1, sorted(during)[-5:]
        assert max(during) < 1.0, sorted(during)[-5:]


def test_node_coalesces_demonstrations_that_arrive_during_a_fit(client):
    tasks, messages = _big_task_messages(size=16)
    mine = [m for m in messages if m[1].task_id == tasks[0].task_id]   # desc + 6 demos
    with start_learner({'diagnostics_period': 0.1}):
        client.connect()
        for kind, msg in mine:
            client.send(kind, msg, wait=False)
        assert client.spin_until(lambda: tasks[0].task_id in client.rewards
                                 and client.rewards[tasks[0].task_id].num_demonstrations == 6)
        assert client.spin_until(lambda: client.diags and int(
            client.diag_values()[0]['demonstrations_accepted']) == 6)
        values, _ = client.diag_values()
        fits = int(values['fits'])
        assert 1 <= fits < 6, values          # several demonstrations shared one fit
        assert list(client.list_tasks().num_demonstrations) == [6]
        assert values['demonstrations_pending'] == '0'


def test_node_queue_overflow_is_counted(client):
    tasks, messages = _big_task_messages(size=16)
    mine = [m for m in messages if m[1].task_id == tasks[0].task_id]   # desc + 6 demos
    with start_learner({'max_queued_messages': 2, 'diagnostics_period': 0.1}) as learner:
        client.connect()
        client.send(*mine[0])
        client.send(*mine[1])                       # fitted: the task exists
        for kind, msg in mine[2:] * 3:              # 15 demos while the learner is idle ...
            client.send(kind, msg, wait=False)      # ... then busy with the first of them

        def settled():
            if not client.diags:
                return None
            v, st = client.diag_values()
            n = int(v['demonstrations_accepted']) + int(v['rejects.queue_overflow'])
            return (v, st) if n == 16 and v['queued_messages'] == '0' else None
        assert client.spin_until(settled)
        values, _ = settled()
        assert int(values['rejects.queue_overflow']) >= 1, values
        assert 'max_queued_messages=2' in values['last_error']
        assert learner.proc.poll() is None


# ----------------------------------------------------------------------------- parameters

@pytest.mark.parametrize('override, reason', [
    ({'k': 0}, 'k out of range'),
    ({'lam': 0.0}, 'lam must be > 0'),
    ({'mu': -1.0}, 'mu out of range'),
    ({'hessian': 'bfgs'}, 'hessian must be one of'),
    ({'tol': 0.0}, 'tol must be > 0'),
    ({'mu': 1}, "expecting type 'DOUBLE'"),
    ({'diagnostics_period': 0.0}, 'diagnostics_period out of range'),
    ({'encoding': 'taylor'}, "encoding must be one of ['paper', 'direct', 'map']"),
])
def test_node_invalid_start_parameters_exit_with_reason(override, reason):
    with start_learner(override) as proc:
        rc = proc.wait(TIMEOUT)
    assert rc == 2
    assert reason in proc.stderr, proc.stderr


def test_node_runtime_parameter_changes(client):
    from rcl_interfaces.msg import Parameter as ParamMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    cli = client.node.create_client(SetParameters, '/elirl_learner/set_parameters')

    def set_param(name, value):
        if isinstance(value, float):
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        resp = client.call(cli, SetParameters.Request(parameters=[ParamMsg(name=name,
                                                                           value=pv)]))
        return resp.results[0]

    with start_learner() as learner:
        client.connect()
        r = set_param('diagnostics_period', -1.0)
        assert not r.successful and 'diagnostics_period' in r.reason
        r = set_param('k', 4)
        assert not r.successful and 'read-only' in r.reason
        r = set_param('max_queued_messages', 0)
        assert not r.successful and 'max_queued_messages' in r.reason
        r = set_param('diagnostics_period', 0.1)
        assert r.successful, r.reason
        n = len(client.diags)
        t0 = time.monotonic()
        assert client.spin_until(lambda: len(client.diags) >= n + 5, 10)
        assert time.monotonic() - t0 < 3.0
        assert learner.proc.poll() is None


def test_node_params_file_loads(client):
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        'config', 'learner.yaml')
    with spawn_executable('learner', '--smoke', '--ros-args', '--params-file', path) as proc:
        rc = proc.wait(TIMEOUT)
    assert rc == 0, proc.describe()
