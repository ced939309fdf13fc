"""
The learner node in cross-domain mode over DDS (issue 10 item 2): ``-p cross_domain:=true``.

- a bag with two groups of different feature dimensions, replayed with the
  wait-for-reward rule into a learner started with a params file, gives bit-identical
  theta to offline learning (in-process and ``python -m elirl_ros.bag learn --config``
  with the same file), each theta in
  its task's own feature space (``get_task_reward``: length d_g, state rewards F theta);
- ``KnowledgeBase.projections`` carries every Psi_g;
- a later task of a group with another dimension is rejected (``group_dim_mismatch``,
  counted on /diagnostics) and changes nothing;
- SIGTERM + restart from the knowledge base resumes groups and rewards exactly;
- a discrete (Objectworld) and a continuous (navigation) group learn together in one
  live learner, bit-identical to offline learning (issue 10 item 4).
"""

import dataclasses

import numpy as np
import pytest

from ros_helpers import require_ros, ros_context, spawn_executable

rclpy = require_ros()

from elirl_msgs.msg import TaskDescription  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from elirl_ros.bag.__main__ import learn_from_bag, write_task_bag  # noqa: E402
from elirl_ros.convert import task_spec_from_mdp  # noqa: E402
from elirl_ros.domains.objectworld import objectworld_tasks  # noqa: E402
from elirl_ros.engine import EngineConfig  # noqa: E402
from test_node_learner import Client, bag_messages, final_thetas, ros_args  # noqa: E402

pytestmark = pytest.mark.ros

TIMEOUT = 60.0
PARAMS = {'k': 3, 'mu': 0.1, 'lam': 1e-2, 'seed': 3, 'hessian': 'exact', 'tol': 1e-8,
          'max_iter': 200, 'cross_domain': True, 'latent_dim': 4, 'psi_ridge': 1e-2,
          'psi_prior': 'initial'}


def start_learner(params=None):
    return spawn_executable('learner', '--shutdown-timeout', 5,
                            *ros_args({**PARAMS, **(params or {})}))


def engine_config(**over):
    return EngineConfig(**{**PARAMS, **over})


@pytest.fixture(scope='module')
def sample(tmp_path_factory):
    """Two groups: 5x5 / 2 colours (d=13) and 6x6 / 3 colours (d=21), 2 tasks x 2 demos."""
    a = objectworld_tasks(2, size=5, n_outer=2, n_inner=1, n_demos=2, seed=1)
    b = objectworld_tasks(2, size=6, n_outer=3, n_inner=1, n_demos=2, seed=2)
    tasks = ([dataclasses.replace(t, meta={**t.meta, 'group_id': 'small'}) for t in a]
             + [dataclasses.replace(t, task_id=t.task_id + '-b',
                                    meta={**t.meta, 'group_id': 'large'}) for t in b])
    path = tmp_path_factory.mktemp('bag') / 'groups.mcap'
    write_task_bag(path, tasks, interleave=True)
    return path, tasks


def description_msg(spec):
    """Build a TaskDescription of ``spec`` (an engine TaskSpec), its group included."""
    return TaskDescription(task_id=spec.task_id, group_id=spec.group_id,
                           num_states=spec.num_states, num_actions=spec.num_actions,
                           feature_dim=spec.feature_dim,
                           features=[float(x) for x in spec.features],
                           transition_rows=[int(x) for x in spec.transition_rows],
                           transition_cols=[int(x) for x in spec.transition_cols],
                           transition_probs=[float(x) for x in spec.transition_probs],
                           discount=spec.discount)


def test_node_cross_domain_replay_matches_offline(sample, tmp_path):
    import json
    import subprocess
    import sys
    path, tasks = sample
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    # one ROS parameter file for the node and for the offline command line
    params_file = tmp_path / 'learner.yaml'
    params_file.write_text('elirl_learner:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {str(v).lower() if isinstance(v, bool) else v}\n'
        for k, v in {**PARAMS, 'diagnostics_period': 0.2}.items()))
    out = tmp_path / 'rewards.json'
    cli = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', str(path), '--config',
                          str(params_file), '--out', str(out)], capture_output=True, text=True,
                         timeout=300)
    assert cli.returncode == 0, cli.stderr
    cli_theta = {t['task_id']: np.array(t['theta']) for t in json.loads(out.read_text())['tasks']}
    with ros_context() as ctx, spawn_executable('learner', '--ros-args', '--params-file',
                                                str(params_file)) as learner:
        client = Client(ctx)
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        ids = [t.task_id for t in tasks]
        live = final_thetas(client, ids)
        for t in tasks:
            r = offline.reward(t.task_id)
            assert np.array_equal(live[t.task_id], r.theta), t.task_id       # bit for bit
            assert np.array_equal(cli_theta[t.task_id], r.theta), t.task_id
            assert live[t.task_id].shape == (t.mdp.n_features,)
            resp = client.reward(t.task_id)
            assert resp.reward.group_id == t.meta['group_id']
            np.testing.assert_array_equal(np.array(resp.state_rewards),
                                          t.mdp.features @ live[t.task_id])
        listing = client.list_tasks()
        assert list(listing.group_ids) == [t.meta['group_id'] for t in tasks]
        assert client.spin_until(lambda: client.kbs and client.kbs[-1].version
                                 == listing.version)
        kb = client.kbs[-1]
        assert (kb.rows, kb.cols) == (PARAMS['latent_dim'], PARAMS['k'])
        want = offline.knowledge_base()
        np.testing.assert_array_equal(np.array(kb.basis).reshape(kb.rows, kb.cols), want.L)
        assert [p.group_id for p in kb.projections] == ['small', 'large']
        for p, (g, psi) in zip(kb.projections, want.projections):
            assert p.group_id == g and (p.rows, p.cols) == psi.shape
            np.testing.assert_array_equal(np.array(p.data).reshape(p.rows, p.cols), psi)
        # A task of group 'small' with another feature dimension: rejected, counted,
        # nothing changes.
        other = objectworld_tasks(1, size=7, n_outer=2, n_inner=1, n_demos=1, seed=9)[0]
        assert client.spin_until(lambda: client.diags)
        n = int(client.diag_values()[0].get('rejects.group_dim_mismatch', 0))
        client.send('task', description_msg(task_spec_from_mdp('intruder', other.mdp,
                                                               'small')))
        assert client.spin_until(
            lambda: int(client.diag_values()[0].get('rejects.group_dim_mismatch', 0)) == n + 1,
            20), client.diag_values()[0]
        assert 'intruder' not in client.list_tasks().task_ids
        for t in ids:
            assert np.array_equal(np.array(client.reward(t).reward.theta), live[t])
        assert learner.proc.poll() is None
        client.destroy()


def test_node_cross_domain_sigterm_and_resume(sample, tmp_path):
    path, tasks = sample
    messages = bag_messages(path)
    kb = tmp_path / 'kb'
    offline, _ = learn_from_bag(str(path), engine_config())
    with ros_context() as ctx, start_learner({'knowledge_base': str(kb)}) as p:
        client = Client(ctx, 'test_client_a')
        client.connect()
        for kind, msg in messages[:len(messages) - 2]:
            client.send(kind, msg)
        resp = client.call(client.cli_save, Trigger.Request())
        assert resp.success, resp.message
        client.destroy()
        p.proc.terminate()
        assert p.proc.wait(20) == 0, p.describe()
    # other cross-domain parameters: refused, with the reason
    with start_learner({'knowledge_base': str(kb), 'psi_ridge': 0.5}) as p:
        assert p.wait(TIMEOUT) == 2
    assert 'different parameters' in p.stderr and 'psi_ridge' in p.stderr, p.stderr
    with ros_context() as ctx, start_learner({'knowledge_base': str(kb)}):
        client = Client(ctx, 'test_client_b')
        client.connect()
        assert client.spin_until(lambda: client.kbs and len(client.kbs[-1].projections) == 2)
        listing = client.list_tasks()             # the wait rule counts from what was fitted
        client.sent = dict(zip(listing.task_ids, listing.num_demonstrations))
        for kind, msg in messages[len(messages) - 2:]:
            client.send(kind, msg)
        live = final_thetas(client, [t.task_id for t in tasks])
        client.destroy()
    for r in offline.rewards():
        assert np.array_equal(live[r.task_id], r.theta), r.task_id


def test_node_cross_domain_discrete_and_continuous_groups(tmp_path):
    """A discrete (Objectworld) and a continuous (navigation) group in one live learner."""
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    grid = objectworld_tasks(2, size=5, n_outer=2, n_inner=1, n_demos=2, seed=1)
    nav, _ = navigation_tasks(2, NavigationConfig(grid=3, horizon=10, k=2, n_demos=2,
                                                  noise=0.1, n_eval_starts=1), seed=4)
    groups = {**{t.task_id: 'grid' for t in grid}, **{t.task_id: 'nav' for t in nav}}
    path = tmp_path / 'mixed.mcap'
    write_task_bag(path, list(grid) + list(nav), interleave=True, group_ids=groups)
    messages = bag_messages(path)
    offline, _ = learn_from_bag(str(path), engine_config())
    assert {r.task_id for r in offline.rewards()} == set(groups)
    with ros_context() as ctx, start_learner() as learner:
        client = Client(ctx)
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        live = final_thetas(client, list(groups))
        for t, g in groups.items():
            assert np.array_equal(live[t], offline.reward(t).theta), t       # bit for bit
            resp = client.reward(t)
            assert resp.reward.group_id == g
            assert len(resp.state_rewards) == (25 if g == 'grid' else 0)
        assert client.spin_until(lambda: client.kbs and len(client.kbs[-1].projections) == 2)
        dims = {p.group_id: (p.rows, p.cols) for p in client.kbs[-1].projections}
        assert dims == {'grid': (grid[0].mdp.n_features, PARAMS['latent_dim']),
                        'nav': (nav[0].task.n_features, PARAMS['latent_dim'])}
        assert learner.proc.poll() is None
        client.destroy()
