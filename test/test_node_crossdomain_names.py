"""
The learner node with the correspondence prior over DDS (``psi_prior: correspondence``).

- descriptions that carry ``feature_names`` (the multi-group sample bag, named), sent to a
  learner started with a params file holding ``feature_vocabulary``: bit-identical theta
  to offline learning of the same bag with the same file (``python -m elirl_ros.bag
  learn --config``), and ``KnowledgeBase.projections`` equal to offline's;
- a described task whose names differ from its group's is rejected (``invalid_task``);
- start-up refuses the prior without a vocabulary, and bad values, with the reason.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from ros_helpers import require_ros, ros_context, spawn_executable

rclpy = require_ros()

from elirl_ros.bag.__main__ import learn_from_bag  # noqa: E402
from elirl_ros.bag.__main__ import _load_config  # noqa: E402
from test_bag_crossdomain_names import NAMES, SAMPLE, VOCAB  # noqa: E402
from test_node_learner import Client, bag_messages, final_thetas, ros_args  # noqa: E402

pytestmark = pytest.mark.ros

TIMEOUT = 60.0
PARAMS = {'k': 3, 'mu': 0.1, 'lam': 1e-2, 'seed': 3, 'cross_domain': True,
          'latent_dim': len(VOCAB), 'psi_ridge': 0.1, 'psi_prior': 'correspondence',
          'feature_vocabulary': ' '.join(VOCAB)}


def test_named_groups_live_equal_offline(tmp_path):
    bag = SAMPLE                       # the sample names its features
    params_file = tmp_path / 'learner.yaml'
    params_file.write_text('elirl_learner:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {json.dumps(v) if isinstance(v, str) else str(v).lower()}\n'
        for k, v in {**PARAMS, 'diagnostics_period': 0.2}.items()))
    offline, _ = learn_from_bag(str(bag), _load_config(str(params_file)))
    assert offline.config.feature_vocabulary == PARAMS['feature_vocabulary']
    out = tmp_path / 'rewards.json'
    cli = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', str(bag), '--config',
                          str(params_file), '--out', str(out)], capture_output=True, text=True,
                         timeout=300)
    assert cli.returncode == 0, cli.stderr
    cli_theta = {t['task_id']: np.array(t['theta']) for t in json.loads(out.read_text())['tasks']}
    messages = bag_messages(bag)
    assert all(list(m.feature_names) == NAMES[m.group_id] for k, m in messages if k == 'task')
    with ros_context() as ctx, spawn_executable('learner', '--ros-args', '--params-file',
                                                str(params_file)) as learner:
        client = Client(ctx)
        client.connect()
        for kind, msg in messages:
            client.send(kind, msg)
        ids = [m.task_id for k, m in messages if k == 'task']
        live = final_thetas(client, ids)
        for tid in ids:
            assert np.array_equal(live[tid], offline.reward(tid).theta), tid     # bit for bit
            assert np.array_equal(cli_theta[tid], offline.reward(tid).theta), tid
        listing = client.list_tasks()
        assert client.spin_until(lambda: client.kbs and client.kbs[-1].version
                                 == listing.version)
        kb = client.kbs[-1]
        want = dict(offline.knowledge_base().projections)
        assert [p.group_id for p in kb.projections] == ['small', 'ow8']
        for p in kb.projections:
            np.testing.assert_array_equal(np.array(p.data).reshape(p.rows, p.cols),
                                          want[p.group_id])
        # another description of group 'small' with its names in another order: refused
        other = [m for k, m in messages if k == 'task' and m.group_id == 'small'][0]
        other.task_id = 'reordered'
        other.feature_names = list(reversed(NAMES['small']))
        assert client.spin_until(lambda: client.diags)
        client.send('task', other)
        assert client.spin_until(lambda: int(client.diag_values()[0].get(
            'rejects.invalid_task', 0)) == 1)
        assert 'differ from those of group' in client.diag_values()[0]['last_error']
        assert learner.proc.poll() is None


@pytest.mark.parametrize('override, reason', [
    ({'feature_vocabulary': ''}, "psi_prior='correspondence' needs feature_vocabulary"),
    ({'latent_dim': 5}, 'more than latent_dim=5'),
    ({'young_tasks': -1}, 'young_tasks out of range'),
])
def test_start_up_refuses_bad_correspondence_parameters(override, reason):
    with spawn_executable('learner', '--shutdown-timeout', 5,
                          *ros_args({**PARAMS, **override})) as proc:
        rc = proc.wait(TIMEOUT)
    assert rc == 2
    assert reason in proc.stderr, proc.stderr
