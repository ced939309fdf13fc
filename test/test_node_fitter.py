"""The fitter node and the learner's task_fits input, as real processes (rclpy, elirl_msgs)."""

import time

import numpy as np
import pytest

from ros_helpers import call_service, require_ros, spawn_executable, wait_until

require_ros()

import rclpy  # noqa: E402
from elirl_msgs.msg import Demonstration, TaskDescription, TaskFit, TaskReward  # noqa: E402
from elirl_msgs.srv import GetTaskReward, ListTasks  # noqa: E402

from elirl_ros.convert import fill_task_fit, fit_from_msg  # noqa: E402
from elirl_ros.node import qos  # noqa: E402
from elirl_ros.offline.learn import learn_from_bag  # noqa: E402

from test_node_learner import PARAMS, bag_messages, engine_config, ros_args  # noqa: E402


pytestmark = [pytest.mark.ros, pytest.mark.slow]

TIMEOUT = 120.0
#: The base-learner parameters the fitter takes (the learner's names).
FITTER_PARAMS = {k: v for k, v in PARAMS.items() if k in ('seed', 'hessian', 'tol', 'max_iter')}


class FleetClient:
    """
    Publishes shared tasks on /fleet, a robot's demos on /robot1; follows /fleet rewards.

    Also follows the fitter's diagnostics (``fitter_diag``): only the fitter knows
    which ``task_fits`` subscriptions its publisher has matched.
    """

    def __init__(self, ctx):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        self.node = rclpy.create_node('fleet_test_client', context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.pub_tasks = self.node.create_publisher(TaskDescription, '/fleet/tasks',
                                                    qos.tasks_qos())
        self.pub_demos = self.node.create_publisher(Demonstration, '/robot1/demonstrations',
                                                    qos.demonstrations_qos())
        self.pub_fits = self.node.create_publisher(TaskFit, '/fleet/task_fits',
                                                   qos.task_fits_qos())
        self.fits = []
        self.rewards = {}
        self.node.create_subscription(TaskFit, '/fleet/task_fits', self.fits.append,
                                      qos.task_fits_qos())
        self.node.create_subscription(TaskReward, '/fleet/task_rewards', self._on_reward,
                                      qos.task_rewards_qos())
        self.fitter_diag = None
        self.fitter_message = None
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                      qos.diagnostics_qos())
        self.cli_reward = self.node.create_client(GetTaskReward, '/fleet/get_task_reward')

    def _on_reward(self, msg):
        self.rewards[msg.task_id] = msg

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name.endswith('task fitter'):
                self.fitter_diag = {kv.key: kv.value for kv in status.values}
                self.fitter_message = status.message

    def fitter_matched(self, n):
        """Whether the fitter's last diagnostics count ``n`` or more task_fits subscribers."""
        return self.fitter_diag is not None and int(self.fitter_diag['task_fits_subscribers']) >= n

    def spin_until(self, pred, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline:
                return bool(pred())
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def reward(self, task_id):
        resp = call_service(self.executor, self.cli_reward,
                            GetTaskReward.Request(task_id=task_id), TIMEOUT)
        assert resp is not None, 'no response from get_task_reward'
        return resp

    def destroy(self):
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    """Write the learner tests' sample: 4 Objectworld tasks (6x6) x 3 demos, interleaved."""
    from elirl_ros.domains.objectworld import small_objectworld_tasks
    from elirl_ros.offline.generate import write_synth_bag
    path = tmp_path_factory.mktemp('bag') / 'ow.mcap'
    tasks = small_objectworld_tasks(n_tasks=4, size=6, n_demos=3, seed=5)
    write_synth_bag(path, tasks, interleave=True)
    return path, tasks


@pytest.fixture
def fleet(ros_context):
    c = FleetClient(ros_context)
    yield c
    c.destroy()


def test_fitter_to_learner_equals_offline_and_bad_fits_are_rejected(fleet, sample,
                                                                    tmp_path):
    """
    Demonstrations on a robot's topic -> fitter -> TaskFit -> learner (fit_workers=2).

    Sent one at a time (waiting for each reward), the learner's rewards equal
    offline learning from the same demonstrations, bit for bit; a fit with a
    wrong digest is rejected and changes nothing.

    ``task_fits`` is volatile, so the recorder gets every fit only if the
    fitter's publisher has matched it before the first fit: the fitter's own
    diagnostics must count the learner, this client and the recorder. (That
    the client's publishers matched the recorder says nothing about the
    fitter's: discovery is per pair of endpoints. Waiting for the client's
    side only lost the first fits for the recorder once, in make soak run 10
    at f1961be, under load: no 'done' event.)
    """
    path, tasks = sample
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    learner_args = ros_args({**PARAMS, 'fit_workers': 2}) + ['-r', '__ns:=/fleet']
    fitter_args = ros_args(FITTER_PARAMS) + ['-r', '__ns:=/robot1', '-r', 'tasks:=/fleet/tasks',
                                             '-r', 'task_fits:=/fleet/task_fits']
    n_tasks = sum(k == 'task' for k, _ in messages)
    recorded = tmp_path / 'fits.mcap'
    with spawn_executable('learner', '--shutdown-timeout', 5, *learner_args) as learner, \
            spawn_executable('fitter', *fitter_args, name='fitter') as fitter, \
            spawn_executable('record', recorded, '--topics', '/fleet/tasks', '/fleet/task_fits',
                             '--count', len(messages), '--json', name='record') as rec:
        assert fleet.spin_until(lambda: fleet.pub_tasks.get_subscription_count() >= 3
                                and fleet.pub_demos.get_subscription_count() >= 1
                                and fleet.pub_fits.get_subscription_count() >= 2
                                and fleet.cli_reward.service_is_ready()
                                and fleet.fitter_matched(3)), \
            (f'nodes not discovered (fitter: {fleet.fitter_diag})\n{learner.describe()}\n'
             f'{fitter.describe()}\n{rec.describe()}')
        sent = {}
        for kind, msg in messages:
            if kind == 'task':
                fleet.pub_tasks.publish(msg)
                continue
            fleet.pub_demos.publish(msg)
            sent[msg.task_id] = sent.get(msg.task_id, 0) + 1
            want = sent[msg.task_id]
            ok = fleet.spin_until(lambda: msg.task_id in fleet.rewards and
                                  fleet.rewards[msg.task_id].num_demonstrations >= want)
            assert ok, f'no reward for {msg.task_id}\n{learner.describe()}\n{fitter.describe()}'
        live = {}
        for t in tasks:
            resp = fleet.reward(t.task_id)
            assert resp.found, resp.message
            live[t.task_id] = np.array(resp.reward.theta)
        assert len(fleet.fits) == sum(sent.values())
        assert all(f.fitter_id == '/robot1/elirl_fitter' for f in fleet.fits)
        assert all(f.base_learner == f'MaxEntIRL(hessian={PARAMS["hessian"]})' for f in fleet.fits)
        # a fit with a wrong digest: rejected, counted, nothing changes
        bad = fit_from_msg(fleet.fits[-1])
        import dataclasses
        bad = dataclasses.replace(bad, task_digest='f' * 64)
        version = fleet.rewards[bad.task_id].version
        fleet.pub_fits.publish(fill_task_fit(TaskFit(), bad))
        fleet.spin_until(lambda: False, timeout=2.0)
        assert fleet.reward(bad.task_id).reward.version == version
        assert learner.proc.poll() is None and fitter.proc.poll() is None
        assert 'state_dir is empty: this fitter keeps no state' in fitter.stderr
        # the recorder stops by itself after the tasks and the fits (not the bad one)
        assert rec.wait_event('done', timeout=TIMEOUT)['messages'] == len(messages)
        assert rec.finish(timeout=30) == 0
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id      # bit-identical
    # offline learning from the recorded fits equals live too
    from_fits, counts = learn_from_bag(str(recorded), engine_config())
    assert counts == {'tasks': n_tasks, 'demos': 0, 'fits': len(messages) - n_tasks,
                      'skipped': 0}
    for r in from_fits.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id


def test_replaying_a_bag_of_fits_equals_offline(sample, tmp_path):
    """``replay`` of a bag of fits (offline fit_bag) into a learner == offline learning."""
    import json
    import subprocess
    from elirl_ros.offline.fit import fit_bag
    from ros_helpers import executable, ros_env
    path, tasks = sample
    fits_bag = tmp_path / 'fits.mcap'
    fit_bag(str(path), str(fits_bag), engine_config(), fitter_id='offline', namespace='/fleet')
    offline, _ = learn_from_bag(str(fits_bag), engine_config())
    from_demos, _ = learn_from_bag(str(path), engine_config())
    with spawn_executable('learner', '--shutdown-timeout', 5, *ros_args(PARAMS),
                          '-r', '__ns:=/fleet'):
        proc = subprocess.run([executable('replay'), str(fits_bag), '--json'],
                              capture_output=True, text=True, timeout=300, env=ros_env())
        assert proc.returncode == 0, proc.stderr
        events = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith('{')]
        learner_event = next(e for e in events if e['event'] == 'learner')
        assert learner_event['fits'] == len(from_demos.rewards()) * 3   # one wait per fit
        with rclpy_client() as (node, executor):
            live = {}
            cli = node.create_client(GetTaskReward, '/fleet/get_task_reward')
            for t in tasks:
                resp = call_service(executor, cli, GetTaskReward.Request(task_id=t.task_id),
                                    TIMEOUT)
                assert resp is not None, t.task_id
                live[t.task_id] = np.array(resp.reward.theta)
    for a, b in zip(offline.rewards(), from_demos.rewards()):
        assert np.array_equal(live[a.task_id], a.theta), a.task_id
        assert np.array_equal(a.theta, b.theta), a.task_id


class rclpy_client:
    """A private context with one node and an executor (context manager)."""

    def __enter__(self):
        from rclpy.executors import SingleThreadedExecutor
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('fits_replay_check', context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        return self.node, self.executor

    def __exit__(self, *exc):
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def test_learner_with_fit_workers_replays_bit_identically(sample):
    """A learner with fit_workers=2 (fits in worker processes) == offline, bit for bit."""
    import subprocess
    from ros_helpers import executable, ros_env
    path, tasks = sample
    offline, _ = learn_from_bag(str(path), engine_config())
    with spawn_executable('learner', '--shutdown-timeout', 5,
                          *ros_args({**PARAMS, 'fit_workers': 2}), '-r', '__ns:=/elirl'):
        proc = subprocess.run([executable('replay'), str(path), '--json'],
                              capture_output=True, text=True, timeout=300, env=ros_env())
        assert proc.returncode == 0, proc.stderr
        with rclpy_client() as (node, executor):
            cli = node.create_client(GetTaskReward, '/elirl/get_task_reward')
            for r in offline.rewards():
                resp = call_service(executor, cli, GetTaskReward.Request(task_id=r.task_id),
                                    TIMEOUT)
                assert resp is not None, r.task_id
                assert np.array_equal(np.array(resp.reward.theta), r.theta), r.task_id


def test_fitter_holds_its_fits_until_task_fits_has_a_subscriber(sample):
    """
    No fit is published into the void: held until ``task_fits`` has a subscriber.

    Demonstrations that arrive while ``task_fits`` has no subscriber are fitted
    (coalesced per task) when one matches. The fitter hears two demonstrations
    of one task with nobody on ``task_fits`` (its diagnostics say it waits,
    nothing is published); a subscriber that
    appears afterwards receives one fit of that task on both. Publishing at once
    (the old behaviour) lost those fits: a volatile sample reaches only the
    subscriptions matched when it is written (what failed the netns fleet test
    after a fitter restart).
    """
    from ros_helpers import ros_context
    path, _ = sample
    messages = bag_messages(path)
    task_msgs = [m for k, m in messages if k == 'task']
    first = next(m for k, m in messages if k == 'demo')
    demos = [m for k, m in messages if k == 'demo' and m.task_id == first.task_id][:2]
    fitter_args = ros_args({**FITTER_PARAMS, 'diagnostics_period': 0.2}) + [
        '-r', '__ns:=/robot1', '-r', 'tasks:=/fleet/tasks', '-r', 'task_fits:=/fleet/task_fits']
    with ros_context() as ctx, spawn_executable('fitter', *fitter_args, name='fitter') as fitter:
        client = RestartClient(ctx, 'hold_client')      # no task_fits subscription
        for m in task_msgs:
            client.pub_tasks.publish(m)
        assert client.spin_until(lambda: client.pub_demos.get_subscription_count() >= 1
                                 and client.fitter_diag is not None
                                 and client.fitter_diag['tasks'] == str(len(task_msgs))), \
            (client.fitter_diag, fitter.describe())
        for m in demos:
            client.pub_demos.publish(m)

        def waiting():
            d = client.fitter_diag
            return d['demonstrations_pending'] == '2' and d['task_fits_subscribers'] == '0'
        assert client.spin_until(waiting), (client.fitter_diag, fitter.describe())
        client.spin_until(lambda: False, timeout=1.0)     # several diagnostics periods
        assert client.fitter_diag['fits_published'] == '0', client.fitter_diag
        assert client.fitter_message.startswith('waiting for a task_fits subscriber: 2 '), \
            client.fitter_message
        # a subscriber matches (a fresh node): it gets the held fit, on both demonstrations
        fits = []
        late = rclpy.create_node('late_fits_subscriber', context=ctx)
        client.executor.add_node(late)
        late.create_subscription(TaskFit, '/fleet/task_fits', fits.append, qos.task_fits_qos())
        assert client.spin_until(lambda: len(fits) >= 1), (client.fitter_diag, fitter.describe())
        client.spin_until(lambda: False, timeout=1.0)
        assert [(f.task_id, f.num_demonstrations) for f in fits] == [(first.task_id, 2)]
        assert client.spin_until(lambda: client.fitter_diag['fits_published'] == '1'
                                 and client.fitter_diag['demonstrations_pending'] == '0')
        client.destroy()
        late.destroy_node()


# --------------------------------------------------------------------------- restart

#: Runs the fitter node in a child that kills itself (SIGKILL) at an injected point:
#: ``mid_fit N``: inside its N-th base-learner fit (the demonstration is on disk);
#: ``torn_demo N`` / ``torn_fit N``: while writing its N-th demonstration / fit
#: record (half of it is written and fsynced, then SIGKILL); ``none 0``: no fault.
_FAULTY_FITTER = r'''
import json, os, signal, struct, sys
mode, n = sys.argv[1], int(sys.argv[2])
import elirl_ros.engine.fitter as fitter_mod
from elirl_ros.engine import journal
count = [0]

def die():
    os.kill(os.getpid(), signal.SIGKILL)

if mode == 'mid_fit':
    real_fit = fitter_mod.fit_task

    def fit_task(*args, **kw):
        count[0] += 1
        if count[0] == n:
            die()
        return real_fit(*args, **kw)
    fitter_mod.fit_task = fit_task
elif mode.startswith('torn_'):
    real_append = journal.append_record

    def append_record(path, record, **kw):
        (size,) = struct.unpack_from('<Q', record, 44)
        if json.loads(record[52:52 + size])['header']['type'] == mode[5:]:
            count[0] += 1
            if count[0] == n:
                with open(path, 'ab') as f:
                    f.write(record[:len(record) // 2])
                    f.flush()
                    os.fsync(f.fileno())
                die()
        return real_append(path, record, **kw)
    journal.append_record = append_record
from elirl_ros.node.fitter import main
sys.exit(main(['fitter', *sys.argv[3:]]))
'''


class RestartClient:
    """
    Tasks on /fleet, demos on /robot1; follows rewards and the fitter's diagnostics.

    No ``task_fits`` subscription: the fitter's ``task_fits_subscribers`` then
    counts the learner only.
    """

    def __init__(self, ctx, name):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        self.node = rclpy.create_node(name, context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.pub_tasks = self.node.create_publisher(TaskDescription, '/fleet/tasks',
                                                    qos.tasks_qos())
        self.pub_demos = self.node.create_publisher(Demonstration, '/robot1/demonstrations',
                                                    qos.demonstrations_qos())
        self.rewards = {}
        self.fitter_diag = None
        self.fitter_message = None
        self.node.create_subscription(TaskReward, '/fleet/task_rewards', self._on_reward,
                                      qos.task_rewards_qos())
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                      qos.diagnostics_qos())
        self.cli_reward = self.node.create_client(GetTaskReward, '/fleet/get_task_reward')
        self.cli_list = self.node.create_client(ListTasks, '/fleet/list_tasks')

    def _on_reward(self, msg):
        self.rewards[msg.task_id] = msg

    def counts(self):
        """Return the learner's demonstrations per task (``list_tasks``)."""
        res = call_service(self.executor, self.cli_list, ListTasks.Request(), TIMEOUT)
        assert res is not None, 'no response from list_tasks'
        return dict(zip(res.task_ids, map(int, res.num_demonstrations)))

    def wait_counts(self, want, timeout=TIMEOUT):
        """Wait until the learner holds ``want`` (task -> demonstrations); return the last."""
        deadline = time.monotonic() + timeout
        got = self.counts()
        while any(got.get(t, 0) != c for t, c in want.items()) and time.monotonic() < deadline:
            self.spin_until(lambda: False, timeout=0.3)
            got = self.counts()
        return got

    def n_rewarded(self, task_id):
        r = self.rewards.get(task_id)
        return 0 if r is None else int(r.num_demonstrations)

    _on_diag = FleetClient._on_diag
    spin_until = FleetClient.spin_until
    reward = FleetClient.reward
    destroy = FleetClient.destroy


#: (fault, demonstration number N, 1-based): where the first fitter dies.
RESTART_CASES = [('after_fit', 5), ('mid_fit', 7), ('torn_demo', 4), ('torn_fit', 10)]


@pytest.mark.parametrize('fault,n', RESTART_CASES, ids=[f'{f}-{n}' for f, n in RESTART_CASES])
def test_fitter_killed_and_restarted_on_its_state_dir_resumes(sample, tmp_path, fault, n):
    """
    SIGKILL of the fitter mid-stream, restart on the same state_dir: as if never stopped.

    The first fitter dies after demonstration ``n``'s fit reached the learner
    (``after_fit``: kill -9 from here), inside its fit (``mid_fit``), or while
    writing its record (``torn_demo``: the demonstration is lost and sent again;
    ``torn_fit``: the fit's record, before publishing). The restarted fitter
    refits nothing it had published (``after_fit``: but a kill between publishing a
    fit and recording it publishes that fit once more, which the learner refuses as a
    repeat), publishes what it had accepted and not published, and the learner's
    final rewards equal offline learning from the
    same demonstrations (the uninterrupted run, test above), bit for bit. A
    second fitter on the same state_dir exits 2 naming the holder's PID.
    """
    import signal
    from ros_helpers import ros_context, spawn_python
    path, tasks = sample
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    state = tmp_path / 'fitter_state'
    fitter_args = ros_args({**FITTER_PARAMS, 'state_dir': str(state),
                            'diagnostics_period': 0.3}) + [
        '-r', '__ns:=/robot1', '-r', 'tasks:=/fleet/tasks', '-r', 'task_fits:=/fleet/task_fits']
    task_msgs = [m for k, m in messages if k == 'task']
    demo_msgs = [m for k, m in messages if k == 'demo']
    injected = fault if fault != 'after_fit' else 'none'

    def wait_ready(client, fitter, learner, published):
        """Wait until the fitter matched the client and the learner and published all."""
        allowed = published if isinstance(published, tuple) else (published,)

        def ready():
            d = client.fitter_diag
            return (client.pub_demos.get_subscription_count() >= 1 and d is not None
                    and int(d['task_fits_subscribers']) >= 1
                    and d['demonstrations_pending'] == '0'
                    and int(d['fits_published']) in allowed
                    and client.cli_reward.service_is_ready())
        assert client.spin_until(ready), (client.fitter_diag, fitter.describe(),
                                          learner.describe())

    def send(client, msg, want, fitter, learner):
        client.pub_demos.publish(msg)
        ok = client.spin_until(lambda: client.n_rewarded(msg.task_id) >= want)
        assert ok, f'no reward for {msg.task_id}\n{fitter.describe()}\n{learner.describe()}'

    with spawn_executable('learner', '--shutdown-timeout', 5, *ros_args(PARAMS),
                          '-r', '__ns:=/fleet') as learner:
        sent = {}
        with ros_context() as ctx, spawn_python(_FAULTY_FITTER, injected, n, *fitter_args,
                                                name='fitter') as first:
            client = RestartClient(ctx, 'restart_client_a')
            for m in task_msgs:
                client.pub_tasks.publish(m)
            wait_ready(client, first, learner, 0)
            for i, msg in enumerate(demo_msgs[:n], start=1):
                sent[msg.task_id] = sent.get(msg.task_id, 0) + 1
                if i == n and fault != 'after_fit':
                    client.pub_demos.publish(msg)
                    assert first.proc.wait(TIMEOUT) == -signal.SIGKILL, first.describe()
                else:
                    send(client, msg, sent[msg.task_id], first, learner)
            if fault == 'after_fit':
                first.proc.send_signal(signal.SIGKILL)
                assert first.proc.wait(10) == -signal.SIGKILL
            client.destroy()
        # the demonstration the first fitter had when it died: kept unless its record tore
        kept = dict(sent)
        last = demo_msgs[n - 1].task_id
        if fault == 'torn_demo':
            kept[last] -= 1
        republished = 1 if fault in ('mid_fit', 'torn_fit') else 0
        if fault == 'after_fit':
            # the kill can land between publishing the fit and writing its ``published``
            # record (FitterState: at least once): the restarted fitter then publishes that
            # fit once more and the learner refuses the repeat (seen in a soak under load);
            # either way nothing is applied twice
            republished = (0, 1)
        with ros_context() as ctx, spawn_executable('fitter', *fitter_args,
                                                    name='fitter2') as second:
            client = RestartClient(ctx, 'restart_client_b')    # a fresh participant
            for m in task_msgs:                                # re-sent: duplicates, no-ops
                client.pub_tasks.publish(m)
            wait_ready(client, second, learner, republished)
            if fault == 'after_fit' and client.fitter_diag['fits_published'] == '1':
                assert wait_until(lambda: 'a repeat or out of date, not applied'
                                  in learner.stderr, TIMEOUT), learner.describe()
            got = client.wait_counts(kept)
            assert all(got.get(t, 0) == c for t, c in kept.items()), \
                f'{got} != {kept}\n{second.describe()}\n{learner.describe()}'

            if fault.startswith('torn_'):
                assert 'dropped a torn last record' in second.stderr, second.describe()
            # a second fitter on the same state_dir: exit 2, naming the holder
            with spawn_executable('fitter', *fitter_args[:-6], '-r', '__ns:=/robot9',
                                  name='fitter3') as third:
                assert third.wait(TIMEOUT) == 2, third.describe()
                assert f'PID {second.proc.pid}' in third.stderr, third.describe()
            # finish the stream: what the learner does not hold yet
            seen = {}
            for msg in demo_msgs:
                seen[msg.task_id] = seen.get(msg.task_id, 0) + 1
                if seen[msg.task_id] > kept.get(msg.task_id, 0):
                    send(client, msg, seen[msg.task_id], second, learner)
            live = {t.task_id: np.array(client.reward(t.task_id).reward.theta) for t in tasks}
            assert client.fitter_diag is not None
            client.destroy()
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id      # bit-identical
