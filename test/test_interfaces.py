"""Tests for the interface table, the one task-bag writer, the params-file reader, BLAS threads."""

import os
import subprocess
import sys

import pytest

from elirl_ros import interfaces
from elirl_ros.bag.mcap_io import BagReader
from elirl_ros.bag.qos import bag_profile
from elirl_ros.engine import EngineConfig
from elirl_ros.engine.params import config_from_params_file, read_params_file
from elirl_ros.node import qos as node_qos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_table_entries():
    assert interfaces.topic('/robot1/task_rewards') is interfaces.TOPICS['task_rewards']
    assert interfaces.qos('knowledge_base') == interfaces.Qos('transient_local', 1)
    assert interfaces.TOPICS['diagnostics'].name == '/diagnostics'
    # the learner latches one (current) reward; the generator's truth keeps one per task
    assert interfaces.qos('task_rewards') == interfaces.Qos('transient_local', 1)
    assert interfaces.qos('true_rewards') == interfaces.Qos('transient_local', 1000)
    assert interfaces.TOPICS['reward_map'].type == 'nav_msgs/msg/OccupancyGrid'
    with pytest.raises(ValueError, match=r"unknown QoS profile name 'rewards'; expected one of"):
        interfaces.topic('rewards')
    with pytest.raises(ValueError, match=r"durability must be one of .*got durability='latched'"):
        interfaces.Qos('latched', 1)
    with pytest.raises(ValueError, match=r'depth must be an integer >= 0; got depth=-1'):
        interfaces.Qos('volatile', -1)


def test_node_names_come_from_the_table():
    assert set(node_qos.PROFILES) == set(interfaces.NODE_TOPICS)
    for key in interfaces.NODE_TOPICS:
        t = interfaces.TOPICS[key]
        assert node_qos.PROFILES[key] == (t.qos.durability, t.qos.depth)
        assert node_qos.TOPIC_TYPES[key] == t.type
        assert node_qos.bag_profile(key) == bag_profile(key)
    # the generator's topic is not a node profile (the replayer keeps its own default)
    with pytest.raises(ValueError, match='unknown QoS profile name'):
        node_qos.bag_profile('true_rewards')


def test_generate_and_synth_write_with_one_writer_and_the_table(tmp_path):
    from elirl_ros.offline.generate import chain_tasks, write_synth_bag, write_tasks_bag
    tasks = chain_tasks(2, n_demos=2, size=3, demo_len=4)
    write_tasks_bag(tmp_path / 'g.mcap', tasks)
    write_synth_bag(tmp_path / 's.mcap', tasks)
    with BagReader(tmp_path / 'g.mcap') as g, BagReader(tmp_path / 's.mcap') as s:
        for key in ('tasks', 'demonstrations'):
            gt, st = g.topics[f'/{key}'], s.topics[f'/elirl/{key}']
            assert gt.qos == st.qos == (bag_profile(key),)
            assert gt.type_name == st.type_name == interfaces.TOPICS[key].type
        assert g.topics['/true_rewards'].qos == (bag_profile('true_rewards'),)
        assert '/elirl/true_rewards' not in s.topics
        ga = [m.data for m in g.messages(['/tasks', '/demonstrations'])]
        sa = [m.data for m in s.messages(['/elirl/tasks', '/elirl/demonstrations'])]
        assert len(ga) == len(sa) == 6


def test_params_file_ros_and_plain(tmp_path):
    ros = tmp_path / 'ros.yaml'
    ros.write_text('learner:\n  ros__parameters:\n    k: 3\n    mu: 1e-2\n'
                   '    demo_topic: /x\n')
    assert read_params_file(ros) == {'k': 3, 'mu': '1e-2', 'demo_topic': '/x'}
    assert config_from_params_file(ros) == EngineConfig(k=3, mu=0.01)
    plain = tmp_path / 'plain.yaml'
    plain.write_text('k: 2\nlam: 0.5\n')
    assert config_from_params_file(plain) == EngineConfig(k=2, lam=0.5)
    plain.write_text('k: 2\ndemo_topic: /x\n')
    with pytest.raises(ValueError, match=r"unknown config keys \['demo_topic'\]"):
        config_from_params_file(plain)
    plain.write_text('- 1\n- 2\n')
    with pytest.raises(ValueError, match='must hold a mapping; got list'):
        config_from_params_file(plain)
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    assert config_from_params_file(empty) == EngineConfig() == config_from_params_file(None)


@pytest.mark.parametrize('env_value, expect', [(None, 1), ('2', 2)])
def test_hold_blas_threads_limits_in_process(env_value, expect):
    pytest.importorskip('threadpoolctl')
    code = ('import numpy, threadpoolctl, os\n'
            'from elirl_ros.blas import hold_blas_threads\n'
            'out = hold_blas_threads()\n'
            'blas = [i["num_threads"] for i in threadpoolctl.threadpool_info()\n'
            '        if i["user_api"] == "blas"]\n'
            'print(out["threads"], sorted(set(blas)), os.environ["OMP_NUM_THREADS"],\n'
            '      os.environ["OPENBLAS_NUM_THREADS"])\n')
    env = {k: v for k, v in os.environ.items()
           if k not in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')}
    if env_value is not None:
        env['OPENBLAS_NUM_THREADS'] = env_value
    # numpy is imported BEFORE the helper here: the in-process limit must still hold.
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    n, blas, omp, openblas = proc.stdout.split(maxsplit=3)
    assert int(n) == expect
    assert omp == '1' and openblas.strip() == str(expect)
    if blas != '[]':     # a BLAS threadpoolctl can see
        assert blas == f'[{expect}]'


def test_hold_blas_threads_forced_count_overrides_the_environment():
    pytest.importorskip('threadpoolctl')
    code = ('import os, threadpoolctl\n'
            'from elirl_ros.blas import hold_blas_threads\n'
            'out = hold_blas_threads(threads=1)\n'
            'blas = [i["num_threads"] for i in threadpoolctl.threadpool_info()\n'
            '        if i["user_api"] == "blas"]\n'
            'print(out["threads"], sorted(set(blas)), os.environ["OPENBLAS_NUM_THREADS"],\n'
            '      os.environ["MKL_NUM_THREADS"])\n'
            'for bad in (0, True, 1.5):\n'
            '    try:\n'
            '        hold_blas_threads(threads=bad)\n'
            '    except ValueError as exc:\n'
            '        assert "threads must be an integer >= 1" in str(exc)\n'
            '    else:\n'
            '        raise SystemExit(f"accepted threads={bad!r}")\n')
    env = dict(os.environ, OPENBLAS_NUM_THREADS='2', MKL_NUM_THREADS='2')
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    n, blas, openblas, mkl = proc.stdout.split(maxsplit=3)
    assert (int(n), openblas, mkl.strip()) == (1, '1', '1')
    if blas != '[]':
        assert blas == '[1]'


def test_unknown_config_key_warning_is_the_nodes_case_insensitive(tmp_path):
    """Issue 29 item 2: one text, offline and live; ``Mu`` -> ``mu`` like ``hesian``."""
    from elirl_ros.engine.params import unknown_parameter_message
    from elirl_ros.node.params import unknown_parameter_message as node_message
    ros = tmp_path / 'ros.yaml'
    ros.write_text('/**:\n  ros__parameters:\n    k: 3\n    hesian: exact\n    Mu: 0.1\n'
                   '    use_sim_time: true\n    frame_id: map\n'
                   '    qos_overrides: {/tasks: {depth: 5}}\n')
    warned: list = []
    assert config_from_params_file(ros, warn=warned.append) == EngineConfig(k=3)
    assert warned == [node_message('hesian'), node_message('Mu')]
    assert warned[0] == ("parameter 'hesian' (from a params file or -p) is not a parameter "
                         "of elirl_learner and is ignored; did you mean 'hessian'?")
    assert warned[1].endswith("did you mean 'mu'?")
    assert node_message('HESSIAN').endswith("did you mean 'hessian'?")
    assert unknown_parameter_message('Queue', 'elirl_fitter', ['queue', 'k']).endswith(
        "did you mean 'queue'?")


def test_offline_learner_warns_about_unknown_config_keys(tmp_path, capsys):
    """``python -m elirl_ros.bag learn --config`` names a typo as the node does."""
    from elirl_ros.bag.__main__ import main
    from elirl_ros.bag.mcap_io import BagWriter
    bag = tmp_path / 'empty.mcap'
    with BagWriter(bag):
        pass
    cfg = tmp_path / 'cfg.yaml'
    cfg.write_text('elirl_learner:\n  ros__parameters:\n    k: 2\n    hesian: exact\n')
    assert main(['learn', str(bag), '--config', str(cfg)]) == 1    # nothing in the bag
    err = capsys.readouterr().err
    assert ("warning: parameter 'hesian' (from a params file or -p) is not a parameter of "
            "elirl_learner and is ignored; did you mean 'hessian'?") in err, err
