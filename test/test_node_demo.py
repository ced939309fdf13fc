"""ROS-free parts of ``make demo`` (elirl_ros.demo): reading the sample bag, the plot."""

import os

import numpy as np
import pytest

from elirl_ros import demo

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAG = os.path.join(ROOT, 'bags', 'objectworld_sample.mcap')


@pytest.fixture(scope='module')
def sample():
    if not os.path.exists(BAG):
        pytest.skip(f'{BAG} not generated yet')
    return demo.read_tasks(BAG)


def test_read_tasks_matches_the_generator(sample):
    from elirl_ros.bag.generate import read_true_rewards
    mdps, demos = sample
    true = read_true_rewards(BAG)
    assert list(mdps) == list(true) == list(demos)
    for t, mdp in mdps.items():
        assert mdp.n_features == true[t].shape[0]
        assert len(demos[t]) == 4
        for s, a in demos[t]:
            assert s.shape == a.shape and s.max() < mdp.n_states and a.max() < mdp.n_actions


def test_plot_writes_a_png(sample, tmp_path):
    pytest.importorskip('matplotlib')
    mdps, demos = sample
    tasks = list(mdps)[:2]
    d = mdps[tasks[0]].n_features
    rng = np.random.default_rng(0)
    thetas = [{t: rng.normal(size=d) for t in tasks} for _ in range(3)]
    evd = {t: {'ELIRL': 1.0, 'MaxEnt': 2.0} for t in tasks}
    out = tmp_path / 'maps.png'
    demo._plot(str(out), tasks, mdps, *thetas, evd, {t: demos[t] for t in tasks})
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_plot_handles_non_grid_tasks_and_the_evd_curve(tmp_path):
    pytest.importorskip('matplotlib')
    from elirl_ros.core.mdp import TabularMDP
    rng = np.random.default_rng(1)
    S, A, d = 12, 2, 3                                # 12 states: not a square grid
    P = rng.dirichlet(np.ones(S), size=(S, A))
    mdps = {'strip': TabularMDP(P, rng.normal(size=(S, d)), discount=0.9)}
    thetas = [{'strip': rng.normal(size=d)} for _ in range(3)]
    demos = {'strip': [(np.array([0, 3, 5]), np.array([1, 0, 1]))]}
    out = tmp_path / 'strip.png'
    demo._plot(str(out), ['strip'], mdps, *thetas, {'strip': {'ELIRL': 1.0, 'MaxEnt': 2.0}},
               demos)
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    curve = tmp_path / 'curve.png'
    demo._plot_evd_curve(str(curve), [(1, 2.0, 3.0), (2, 1.5, 2.5)], 2.5)
    assert curve.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_evd_curve_counts_tasks_seen(sample):
    from elirl_ros.engine import EngineConfig
    from elirl_ros.offline.generate import read_true_rewards
    mdps, demos = sample
    keep = list(mdps)[:3]
    true = read_true_rewards(BAG)
    # three tasks of the sample bag, written as a small bag of their own
    import tempfile

    from elirl_ros.domains.common import Task
    from elirl_ros.offline.generate import write_tasks_bag
    tasks = [Task(t, mdps[t], true[t], tuple(demos[t])) for t in keep]
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, 'three.mcap')
        write_tasks_bag(path, tasks)
        curve = demo.evd_curve(path, EngineConfig(k=2, max_iter=50), mdps, true,
                               {t: 1.0 for t in keep})
    assert [n for n, _, _ in curve] == [1, 2, 3]
    assert all(np.isfinite(e) and m == 1.0 for _, e, m in curve)


def test_params_file_is_found_in_the_tree():
    assert demo._find('share', os.path.join('config', 'learner.yaml')).endswith(
        os.path.join('config', 'learner.yaml'))
    from elirl_ros.engine.params import read_params_file
    assert read_params_file(os.path.join(ROOT, 'config', 'learner.yaml'))['k'] == 5
    with pytest.raises(FileNotFoundError, match="'no_such_file' not found"):
        demo._find('share', 'no_such_file')


def test_demo_honours_your_ros_domain_id():
    """``--domain-id`` first, then the caller's ROS_DOMAIN_ID, else one apart from domain 0."""
    from elirl_ros.demo import demo_domain_id
    assert demo_domain_id(7, '77') == ('7', '--domain-id')
    assert demo_domain_id(None, '77')[0] == '77' and 'yours' in demo_domain_id(None, '77')[1]
    chosen, why = demo_domain_id(None, None)
    assert 101 <= int(chosen) <= 200 and 'not set' in why
    assert demo_domain_id(None, ' ')[0] == chosen
