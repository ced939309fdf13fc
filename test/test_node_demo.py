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
    mdps, _ = sample
    tasks = list(mdps)[:2]
    d = mdps[tasks[0]].n_features
    rng = np.random.default_rng(0)
    thetas = [{t: rng.normal(size=d) for t in tasks} for _ in range(3)]
    evd = {t: {'ELIRL': 1.0, 'MaxEnt': 2.0} for t in tasks}
    out = tmp_path / 'maps.png'
    demo._plot(str(out), tasks, mdps, *thetas, evd)
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_params_file_is_found_in_the_tree():
    assert demo._find('share', os.path.join('config', 'learner.yaml')).endswith(
        os.path.join('config', 'learner.yaml'))
    from elirl_ros.engine.params import read_params_file
    assert read_params_file(os.path.join(ROOT, 'config', 'learner.yaml'))['k'] == 5
    with pytest.raises(FileNotFoundError, match="'no_such_file' not found"):
        demo._find('share', 'no_such_file')
