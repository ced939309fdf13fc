"""
Continuous tasks through the real learner node (AME-IRL), over DDS on loopback.

- live replay of ``bags/navigation_sample.mcap`` (wait-for-reward rule) gives
  bit-identical theta to offline learning and to the core called directly;
  ``get_task_reward`` names the base learner and returns no state rewards;
- every bad continuous input (12 cases) is rejected with its reason on
  /diagnostics, the node stays alive and the learned reward is unchanged.
"""

import os

import numpy as np
import pytest

from ros_helpers import require_ros

rclpy = require_ros()

from elirl_msgs.msg import Demonstration, TaskDescription  # noqa: E402

from elirl_ros.bag.__main__ import learn_from_bag  # noqa: E402
from elirl_ros.engine.kinds import CONTINUOUS_HESSIAN  # noqa: E402
from test_node_learner import (PARAMS, Client, bag_messages, engine_config,  # noqa: E402
                               final_thetas, start_learner)

pytestmark = pytest.mark.ros

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAG = os.path.join(ROOT, 'bags', 'navigation_sample.mcap')


@pytest.fixture
def client(ros_context):
    c = Client(ros_context)
    yield c
    c.destroy()


def direct_core_thetas(messages, config):
    """Run the online loop written out with the core only (AMEIRL + ELIRL)."""
    from elirl_ros.convert import task_spec_from_msg
    from elirl_ros.core.ameirl import AMEIRL
    from elirl_ros.core.continuous import make_task
    from elirl_ros.core.elirl import ELIRL
    base = AMEIRL(CONTINUOUS_HESSIAN, l2=config.l2, max_iter=config.max_iter, seed=config.seed)
    model = ELIRL(k=config.k, mu=config.mu, lam=config.lam, seed=config.seed,
                  init_with_first_k=config.init_with_first_k)
    tasks, demos, alpha = {}, {}, {}
    for kind, msg in messages:
        if kind == 'task':
            s = task_spec_from_msg(msg)
            tasks[s.task_id] = make_task(s.dynamics, s.dynamics_params, s.feature_family,
                                         s.feature_params)
            demos[s.task_id] = []
            continue
        t, task = msg.task_id, tasks[msg.task_id]
        xs = np.asarray(msg.state_sequence).reshape(-1, task.state_dim)
        us = np.asarray(msg.action_sequence).reshape(-1, task.action_dim)
        demos[t].append((xs, us))
        fit = base.fit(task, demos[t], init=alpha.get(t))
        alpha[t] = fit.alpha
        model.observe(t, fit.alpha, fit.hessian)
    return {t: np.asarray(model.theta(t)) for t in demos}


def test_node_continuous_replay_matches_offline_and_core(client):
    from nav_msgs.msg import OccupancyGrid

    from elirl_ros.convert import task_spec_from_msg
    from elirl_ros.engine.kinds import ContinuousKind
    from elirl_ros.node import qos
    from elirl_ros.node.reward_map import reward_map_cells, workspace_map
    messages = bag_messages(BAG)
    offline, _ = learn_from_bag(BAG, engine_config())
    ids = [m.task_id for k, m in messages if k == 'task']
    maps = []
    client.node.create_subscription(OccupancyGrid, 'reward_map', maps.append,
                                    qos.profile('reward_map'))
    with start_learner() as learner:
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        live = final_thetas(client, ids)
        # reward_map: the last refit task's reward field over its workspace (issue 24)
        last = [m for k, m in messages if k == 'demo'][-1].task_id
        desc = next(m for k, m in messages if k == 'task' and m.task_id == last)
        wmap = workspace_map(ContinuousKind().build_model(task_spec_from_msg(desc)))
        want = reward_map_cells(wmap.state_rewards(live[last]))
        assert client.spin_until(lambda: maps and np.array_equal(
            np.array(maps[-1].data, dtype=np.int8), want))
        grid = maps[-1].info
        assert (grid.width, grid.height) == (wmap.geometry.width, wmap.geometry.height)
        assert grid.origin.position.x == pytest.approx(wmap.geometry.origin_x)
        resp = client.reward(ids[0])
        assert resp.message == f'fitted by AMEIRL(hessian={CONTINUOUS_HESSIAN})'
        assert len(resp.state_rewards) == 0 and len(resp.reward.theta) == 10
        listing = client.list_tasks()
        assert list(listing.num_demonstrations) == [3] * len(ids)
        assert learner.proc.poll() is None
    core = direct_core_thetas(messages, engine_config())
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id      # bit-identical
        assert np.array_equal(core[r.task_id], r.theta), r.task_id


def _bad_inputs(good_task, good_demo):
    def desc(**over):
        m = TaskDescription()
        for f in ('kind', 'feature_dim', 'state_dim', 'action_dim', 'dynamics',
                  'dynamics_params', 'feature_family', 'feature_params'):
            setattr(m, f, getattr(good_task, f))
        m.task_id = 'bad'
        for k, v in over.items():
            setattr(m, k, v)
        return m

    def demo(**over):
        m = Demonstration()
        for f in ('kind', 'state_dim', 'action_dim', 'state_sequence', 'action_sequence'):
            setattr(m, f, getattr(good_demo, f))
        m.task_id = good_demo.task_id
        for k, v in over.items():
            setattr(m, k, v)
        return m

    xs = list(good_demo.state_sequence)
    us = list(good_demo.action_sequence)
    nan_us = list(us)
    nan_us[3] = float('inf')
    off = list(xs)
    off[9] += 0.01
    return [
        ('task', desc(dynamics='boat'), 'invalid_task', "unknown dynamics family 'boat'"),
        ('task', desc(feature_family='bumps'), 'invalid_task', "unknown feature family"),
        ('task', desc(dynamics_params=[0.1]), 'invalid_task', 'dynamics_params must be'),
        ('task', desc(feature_params=[1.0]), 'invalid_task', 'gaussian_bumps'),
        ('task', desc(state_dim=3), 'invalid_task', 'state_dim must be 4'),
        ('task', desc(feature_dim=7), 'group_dim_mismatch', 'feature_dim=7'),
        ('task', desc(feature_dim=7, group_id='g2'), 'feature_dim_mismatch', 'rows'),
        ('demo', demo(state_dim=3), 'invalid_demo', 'state_dim, action_dim must be 4, 2'),
        ('demo', demo(state_sequence=[], action_sequence=[]), 'invalid_demo', 'empty'),
        ('demo', demo(state_sequence=xs[:-4]), 'invalid_demo', 'entries'),
        ('demo', demo(action_sequence=nan_us), 'invalid_demo', 'finite'),
        ('demo', demo(state_sequence=off), 'rollout_mismatch', 'not the rollout'),
        ('demo', demo(kind=0, states=[0], actions=[0]), 'kind_mismatch', 'kind=0'),
    ]


def test_node_continuous_bad_input_rejected_reported_and_harmless(client):
    messages = bag_messages(BAG)
    task = next(m for k, m in messages if k == 'task')
    first = next(m for k, m in messages if k == 'demo' and m.task_id == task.task_id)
    with start_learner({'diagnostics_period': 0.2}) as learner:
        client.connect()
        client.send('task', task)
        client.send('demo', first)
        before = client.reward(task.task_id)
        assert before.found
        assert client.spin_until(lambda: client.diags)
        cases = _bad_inputs(task, first)
        assert len(cases) >= 8
        for kind, msg, reason, text in cases:
            n_reason = int(client.diag_values()[0][f'rejects.{reason}'])
            n_diags = len(client.diags)
            client.send(kind, msg, wait=False)

            def warned():
                for d in client.diags[n_diags:]:
                    st = d.status[0]
                    values = {kv.key: kv.value for kv in st.values}
                    if (st.level == bytes([1]) and st.message.startswith(reason)
                            and int(values[f'rejects.{reason}']) == n_reason + 1):
                        return st
                return None
            assert client.spin_until(warned, 20), (reason, text, client.diag_values()[0])
            assert text in warned().message, (text, warned().message)
            after = client.reward(task.task_id)
            assert list(after.reward.theta) == list(before.reward.theta)
            assert after.reward.version == before.reward.version
            assert learner.proc.poll() is None
        assert list(client.list_tasks().task_ids) == [task.task_id]
    assert PARAMS['k'] == 3
