"""
The learner node with ``select_configuration`` (issue 25 item 2): a real ``learner`` process.

- the node's parameters turn it on (a params file, as for the offline learner); the node's
  rewards equal offline learning's of the same bag with the same file, bit for bit;
- ``get_task_reward`` names the configuration that serves, and ``/diagnostics`` carry the
  served configuration and every configuration's total (the offline engine's numbers);
- a combination the mode refuses stops the node at start-up with the reason;
- off, the diagnostics carry no ``selection.*`` key and ``configuration`` is empty.
"""

import subprocess
import sys

import numpy as np
import pytest

from ros_helpers import require_ros, spawn_executable

rclpy = require_ros()

from elirl_ros.bag.__main__ import learn_from_bag, write_task_bag  # noqa: E402
from elirl_ros.domains.objectworld import small_objectworld_tasks  # noqa: E402
from elirl_ros.engine import EngineConfig  # noqa: E402

from test_node_learner import (PARAMS, TIMEOUT, Client, bag_messages,  # noqa: E402
                               final_thetas, start_learner)

pytestmark = pytest.mark.ros

GRID = 'paper; k3: k=3 mu=0.1 lam=0.01; sup: k=3 mu=0.1 lam=0.01 rho=1 support=4'


@pytest.fixture
def client(ros_context):
    c = Client(ros_context)
    yield c
    c.destroy()


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    """Write a small Objectworld bag: 4 tasks (6x6) x 3 demonstrations, interleaved."""
    path = tmp_path_factory.mktemp('bag') / 'ow.mcap'
    tasks = small_objectworld_tasks(n_tasks=4, size=6, n_demos=3, seed=5)
    write_task_bag(path, tasks, interleave=True)
    return path, tasks


def params_text(params):
    return 'elirl_learner:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {str(v).lower()}\n' if isinstance(v, bool) else
        f'    {k}: "{v}"\n' if isinstance(v, str) else f'    {k}: {v!r}\n'
        for k, v in params.items())


def test_node_with_selection_serves_and_reports_what_offline_learning_does(
        client, bag, tmp_path):
    path, tasks = bag
    params = {**PARAMS, 'select_configuration': True, 'selection_grid': GRID}
    params_file = tmp_path / 'learner.yaml'
    params_file.write_text(params_text(params))
    offline, _ = learn_from_bag(str(path), EngineConfig(**params))
    want = {r.task_id: r for r in offline.rewards()}
    selection = offline.stats()['selection']
    assert selection['scored'] == len(tasks)
    # the offline command line reads the same file
    out = tmp_path / 'rewards.json'
    cli = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn', str(path), '--config',
                          str(params_file), '--out', str(out)], capture_output=True, text=True,
                         timeout=300)
    assert cli.returncode == 0, cli.stderr
    with spawn_executable('learner', '--ros-args', '--params-file', str(params_file)) as proc:
        client.connect()
        for kind, msg in bag_messages(path):
            client.send(kind, msg)
        ids = [t.task_id for t in tasks]
        live = final_thetas(client, ids)
        for t in ids:
            assert np.array_equal(live[t], want[t].theta), t             # bit for bit
            resp = client.reward(t)
            assert resp.configuration == selection['serving'] == want[t].configuration
        assert client.reward('nope').configuration == ''

        def reported():
            if not client.diags:
                return None
            values, _ = client.diag_values()
            return values if values.get('fits') == str(offline.stats()['fits']) else None
        assert client.spin_until(lambda: reported() is not None)
        values = reported()
        assert values['selection.serving'] == selection['serving']
        assert values['selection.scored_tasks'] == str(len(tasks))
        assert values['selection.revisits'] == str(selection['revisits'])
        for name, total in selection['totals'].items():
            assert values[f'selection.total.{name}'] == str(total), name
        assert 'select_configuration grid=' in proc.stderr     # the start-up log says so


def test_node_without_selection_reports_no_selection(client, bag):
    path, tasks = bag
    with start_learner():
        client.connect()
        for kind, msg in bag_messages(path):
            client.send(kind, msg)
            if kind == 'demo':
                break
        tid = msg.task_id
        assert client.reward(tid).found and client.reward(tid).configuration == ''
        assert client.spin_until(lambda: client.diags)
        values, _ = client.diag_values()
        assert not [k for k in values if k.startswith('selection.')]


@pytest.mark.parametrize('override, reason', [
    ({'select_configuration': True, 'rho': 0.5}, 'rho must be 0'),
    ({'select_configuration': True, 'selection_grid': 'nope'},
     "'nope' is not a configuration of the default grid"),
    ({'selection_grid': 'paper'}, 'selection_grid is used only with select_configuration'),
], ids=['rho', 'unknown-name', 'grid-without-selection'])
def test_node_refuses_what_selection_cannot_do(override, reason):
    with start_learner(override) as proc:
        rc = proc.wait(TIMEOUT)
    assert rc == 2
    assert reason in proc.stderr, proc.stderr


def test_diagnostics_keys_of_selection():
    """ROS-free part: learner_status adds the selection keys only when stats carry them."""
    pytest.importorskip('diagnostic_msgs.msg')
    from elirl_ros.node.diagnostics import learner_status
    stats = {'tasks': 0, 'tasks_with_reward': 0, 'demos_accepted': 0, 'demos_pending': 0,
             'demos_buffered': 0, 'fits': 0, 'version': 0, 'fits_accepted': 0,
             'fits_buffered': 0, 'rejected_total': 0, 'rejects': {}, 'last_error': ''}
    kw = dict(fit_workers=1, queued=0, batches=0, task_publishers=0,
              demonstration_publishers=0, busy_seconds=0.0, last_fit_seconds=0.0,
              knowledge_base='')
    plain = [kv.key for kv in learner_status('n', stats, 0, **kw).values]
    sel = {'serving': 'k3', 'totals': {'paper': 2.5, 'k3': 1.25, 'single-task': 3.0},
           'labels': {}, 'scored': 2, 'unscored': 1, 'revisits': 4}
    status = learner_status('n', {**stats, 'selection': sel}, 0, **kw)
    values = {kv.key: kv.value for kv in status.values}
    assert [k for k in values if k not in plain] == [
        'selection.serving', 'selection.scored_tasks', 'selection.unscored_tasks',
        'selection.revisits', 'selection.total.paper', 'selection.total.k3',
        'selection.total.single-task']
    assert (values['selection.serving'], values['selection.total.k3'],
            values['selection.unscored_tasks']) == ('k3', '1.25', '1')
