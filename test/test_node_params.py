"""ROS-free checks of the node layer's parameters and QoS table (system python is enough)."""

import ast
import dataclasses
import os
from pathlib import Path

import pytest

from elirl_ros.engine import EngineConfig
from elirl_ros.node import qos
from elirl_ros.node.learner import (ENGINE_PARAMETERS, PARAMETERS, check_parameter,
                                    constraint_text, engine_config, params_file_error,
                                    unknown_parameter_message, update_line)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
YAML = os.path.join(ROOT, 'config', 'learner.yaml')


def test_defaults_are_valid_and_match_engine_config():
    for name, p in PARAMETERS.items():
        assert check_parameter(name, p.default) is None, name
    cfg = engine_config({n: p.default for n, p in PARAMETERS.items()})
    assert cfg == EngineConfig()
    assert set(ENGINE_PARAMETERS) == {f.name for f in dataclasses.fields(EngineConfig)}


@pytest.mark.parametrize('name, value, match', [
    ('k', 0, r'k must be in \[1, 10000\]; got k=0'),
    ('k', 2.5, r'k must be of type int; got k=2.5'),
    ('k', True, r'k must be of type int'),
    ('mu', -0.5, r'mu must be in \[0.0, 1000000000.0\]; got mu=-0.5'),
    ('mu', float('nan'), r'mu must be finite'),
    ('lam', 0.0, r'lam must be > 0; got lam=0.0'),
    ('tol', 0.0, r'tol must be > 0'),
    ('hessian', 'bfgs', r"hessian must be one of \['exact', 'covariance', 'sampled', "
                        r"'identity'\]; got hessian='bfgs'"),
    ('hessian', 3, r'hessian must be of type str'),
    ('diagnostics_period', 0.0, r'diagnostics_period must be in \[0.01, 3600.0\]'),
    ('max_queued_messages', 0, r'max_queued_messages must be in'),
    ('knowledge_base', 5, r'knowledge_base must be of type str'),
    ('encoding', 'taylor', r"encoding must be one of \['paper', 'direct', 'map'\]; "
                           r"got encoding='taylor'"),
    ('prior_weight', -0.1, r'prior_weight must be in \[0.0, 1000000000.0\]'),
    ('map_rounds', 0, r'map_rounds must be in \[1, 1000\]'),
    ('rho', -1.0, r'rho must be in \[0.0, 1000000000.0\]'),
    ('support_size', -1, r'support_size must be in \[0, 1000000\]'),
    ('support_size', 2.5, r'support_size must be of type int'),
    ('select_configuration', 1, r'select_configuration must be of type bool'),
    ('selection_grid', 5, r'selection_grid must be of type str'),
])
def test_check_parameter_reasons(name, value, match):
    import re
    err = check_parameter(name, value)
    assert err is not None and re.search(match, err), err


def test_check_parameter_accepts_ints_for_floats_and_unknown_names():
    assert check_parameter('mu', 2) is None
    assert check_parameter('no_such_parameter', object()) is None


def test_engine_config_zero_means_none():
    values = {n: p.default for n, p in PARAMETERS.items()}
    values.update(vi_tol=1e-6, n_sampled=50, knowledge_base='/tmp/kb')
    cfg = engine_config(values)
    assert (cfg.vi_tol, cfg.n_sampled, cfg.knowledge_base) == (1e-6, 50, '/tmp/kb')
    with pytest.raises(ValueError, match='lam must be a finite number > 0'):
        engine_config({**values, 'lam': 0.0})
    assert cfg.rho == 0.0 and engine_config({**values, 'rho': 0.5}).rho == 0.5
    assert cfg.support_size == 0
    assert engine_config({**values, 'support_size': 12}).support_size == 12
    assert not cfg.select_configuration and cfg.selection_grid == ''
    sel = engine_config({**values, 'select_configuration': True, 'selection_grid': 'paper'})
    assert sel.select_configuration and sel.selection_grid == 'paper'
    with pytest.raises(ValueError, match='selection_grid is used only with'):
        engine_config({**values, 'selection_grid': 'paper'})
    with pytest.raises(ValueError, match='support_size must be 0'):
        engine_config({**values, 'select_configuration': True, 'support_size': 4})


def test_params_file_is_valid_and_configures_offline_learning_identically():
    yaml = pytest.importorskip('yaml')
    with open(YAML) as f:
        doc = yaml.safe_load(f)
    assert list(doc) == ['/**'], 'the file must apply under any namespace'
    params = doc['/**']['ros__parameters']
    assert set(params) <= set(PARAMETERS)
    for name, value in params.items():
        assert check_parameter(name, value) is None, (name, value)
    from elirl_ros.bag.__main__ import _load_config
    values = {n: p.default for n, p in PARAMETERS.items()}
    values.update(params)
    assert _load_config(YAML) == engine_config(values)


def test_qos_table():
    assert set(qos.PROFILES) == set(qos.TOPIC_TYPES)
    bp = qos.bag_profile('task_rewards')
    assert (bp.reliability, bp.durability, bp.depth) == ('reliable', 'transient_local',
                                                         qos.TASK_REWARDS_DEPTH)
    assert qos.bag_profile('/ns/demonstrations').durability == 'volatile'
    assert qos.bag_profile('knowledge_base').depth == 1
    with pytest.raises(ValueError, match=r"unknown QoS profile name 'rewards'; expected one of"):
        qos.bag_profile('rewards')


@pytest.mark.ros
def test_qos_rclpy_profiles_match_bag_profiles():
    pytest.importorskip('rclpy')
    from elirl_ros.bag.mcap_io import QosProfile
    for name in qos.PROFILES:
        a, b = QosProfile.from_rclpy(qos.profile(name)), qos.bag_profile(name)
        for policy in ('history', 'depth', 'reliability', 'durability'):
            assert getattr(a, policy) == getattr(b, policy), (name, policy)


def test_descriptors_say_what_is_enforced():
    assert constraint_text('lam') == 'lam > 0 and lam <= 1e+09'
    assert constraint_text('tol') == 'tol > 0 and tol <= 1'
    assert constraint_text('k') == '1 <= k <= 10000'
    assert constraint_text('hessian') == 'one of exact, covariance, sampled, identity'
    assert constraint_text('encoding') == 'one of paper, direct, map'
    # every range-checked parameter states its rule, and each rule is what
    # check_parameter enforces at the boundary
    for name, p in PARAMETERS.items():
        if p.lo is not None:
            assert constraint_text(name), name
            assert check_parameter(name, p.hi) is None, name
            assert (check_parameter(name, p.lo) is None) == (not p.strict), name


@pytest.mark.ros
def test_descriptors_are_made_from_the_table():
    pytest.importorskip('rcl_interfaces')
    from elirl_ros.node.params import descriptor
    d = descriptor('lam')
    assert d.read_only and d.additional_constraints == 'lam > 0 and lam <= 1e+09'
    r = d.floating_point_range[0]
    assert (r.from_value, r.to_value) == (0.0, 1e9) and not d.integer_range
    assert d.description.startswith(PARAMETERS['lam'].help)
    k = descriptor('k').integer_range[0]
    assert (k.from_value, k.to_value, k.step) == (1, 10000, 1)
    assert not descriptor('hessian').integer_range
    assert descriptor('hessian').additional_constraints == (
        'one of exact, covariance, sampled, identity')
    assert not descriptor('diagnostics_period').read_only
    assert descriptor('diagnostics_period', runtime=False).read_only   # the fitter's


def test_fitter_declares_the_tables_rows_without_the_learner_module():
    from elirl_ros.engine.parameters import PARAMETERS as TABLE
    from elirl_ros.node.fitter import PARAMETERS as FITTER
    assert all(FITTER[n] is TABLE[n] for n in FITTER)
    assert all(FITTER[n] is PARAMETERS[n] for n in set(FITTER) & set(PARAMETERS))
    tree = ast.parse(open(os.path.join(ROOT, 'elirl_ros', 'node', 'fitter.py')).read())
    modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert 'elirl_ros.node.learner' not in modules   # no private name of the learner


def test_unknown_parameter_names_the_closest_one():
    msg = unknown_parameter_message('hesian')
    assert "parameter 'hesian'" in msg and "did you mean 'hessian'?" in msg
    assert "did you mean 'max_iter'" in unknown_parameter_message('max_iters')
    far = unknown_parameter_message('zzzqqq')
    assert 'did you mean' not in far and 'knowledge_base' in far


def test_params_file_error(tmp_path):
    ok = tmp_path / 'p.yaml'
    ok.write_text('/**:\n  ros__parameters: {k: 3}\n')
    assert params_file_error(['learner', '--ros-args', '--params-file', str(ok)]) is None
    missing = str(tmp_path / 'nope.yaml')
    assert params_file_error(['learner', '--ros-args', '--params-file', missing]) == (
        f"params file '{missing}' does not exist")
    assert params_file_error(['learner', '--ros-args', '--params-file']) == (
        '--params-file needs a file name')
    # outside --ros-args it is not a ROS argument
    assert params_file_error(['learner', '--params-file', missing]) is None


def test_update_line():
    from elirl_ros.engine import TaskUpdate
    u = TaskUpdate('t1', '', None, None, None, 3, 17, True, 1.5)
    assert update_line(u, 0.1234, 1, 5) == ("update: task 't1', 3 demos, fit + ELIRL update "
                                            '0.123 s, version 17, 5 tasks')
    assert '(one step, 2 tasks)' in update_line(u, 0.5, 2, 5)


def test_rewards_from_knowledge_base():
    from types import SimpleNamespace

    import numpy as np
    L = np.arange(6.0).reshape(3, 2)
    codes = np.array([[1.0, 0.0], [0.5, -2.0]])
    kb = SimpleNamespace(rows=3, cols=2, basis=L.ravel(), task_ids=['a', 'b'],
                         codes=codes.ravel(), projections=[])
    theta = qos.rewards_from_knowledge_base(kb)
    assert list(theta) == ['a', 'b']
    np.testing.assert_array_equal(theta['b'], L @ codes[1])
    with pytest.raises(ValueError, match='codes must have len'):
        qos.rewards_from_knowledge_base(SimpleNamespace(**{**kb.__dict__, 'codes': [1.0]}))
    with pytest.raises(ValueError, match='cross-domain knowledge base'):
        qos.rewards_from_knowledge_base(SimpleNamespace(**{**kb.__dict__,
                                                           'projections': [object()]}))


def test_section_matches_follows_rcl_rules():
    from elirl_ros.node.params import section_matches
    assert section_matches('/**', '/cont/elirl_learner')
    assert section_matches('elirl_learner', '/elirl_learner')
    assert not section_matches('elirl_learner', '/cont/elirl_learner')
    assert section_matches('/cont/elirl_learner', '/cont/elirl_learner')
    assert section_matches('/**/elirl_learner', '/a/b/elirl_learner')
    assert section_matches('/**/elirl_learner', '/elirl_learner')
    assert section_matches('/*/elirl_learner', '/cont/elirl_learner')
    assert not section_matches('/*/elirl_learner', '/elirl_learner')
    assert section_matches('/cont/*', '/cont/elirl_learner')
    assert not section_matches('elirl_fitter', '/elirl_learner')


def test_params_file_sections_that_miss_the_node_are_reported(tmp_path):
    """Issue 24: elirl_learner: under namespace:=cont ran silently on the defaults."""
    from elirl_ros.node.params import unmatched_sections_messages
    f = tmp_path / 'p.yaml'
    f.write_text('elirl_learner:\n  ros__parameters:\n    k: 4\n    mu: 0.1\n'
                 'elirl_lerner:\n  ros__parameters:\n    k: 4\n'
                 'elirl_fitter:\n  ros__parameters:\n    l2: 0.1\n'
                 'some_driver:\n  ros__parameters:\n    rate: 10\n'
                 '/**:\n  ros__parameters:\n    seed: 1\n')
    argv = ['learner', '--ros-args', '--params-file', str(f)]
    got = unmatched_sections_messages(argv, '/cont/elirl_learner')
    assert got == [
        f"params file '{f}': section 'elirl_learner' matches no node here (this node is "
        "'/cont/elirl_learner'), so its 2 parameters are ignored; key the section '/**' "
        "(every node) or '/cont/elirl_learner'",
        f"params file '{f}': section 'elirl_lerner' matches no node here (this node is "
        "'/cont/elirl_learner'), so its 1 parameters are ignored; key the section '/**' "
        "(every node) or '/cont/elirl_learner'"]
    # without the namespace the bare name applies; the typo is still reported
    assert len(unmatched_sections_messages(argv, '/elirl_learner')) == 1
    assert unmatched_sections_messages(['learner'], '/cont/elirl_learner') == []


def test_shipped_params_files_apply_under_any_namespace():
    from elirl_ros.node.params import unmatched_sections_messages
    root = Path(__file__).resolve().parents[1] / 'config'
    for name in ('learner.yaml', 'learner_continuous.yaml'):
        argv = ['learner', '--ros-args', '--params-file', str(root / name)]
        assert unmatched_sections_messages(argv, '/cont/elirl_learner') == [], name
