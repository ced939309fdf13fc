"""The learner node's correspondence-prior parameters (ROS-free checks and the descriptors)."""

import re

import pytest

from elirl_ros.engine.parameters import PARAMETERS as TABLE
from elirl_ros.node.learner import PARAMETERS, check_parameter, constraint_text, engine_config

NEW = ('feature_vocabulary', 'young_tasks', 'young_alternations')


def test_the_learner_declares_them_with_their_defaults():
    for name in NEW:
        assert name in PARAMETERS and PARAMETERS[name] is TABLE[name]
        assert check_parameter(name, PARAMETERS[name].default) is None
        assert PARAMETERS[name].read_only            # a knowledge base is tied to them
    assert 'correspondence' in TABLE['psi_prior'].choices


@pytest.mark.parametrize('name, value, match', [
    ('psi_prior', 'names', r"psi_prior must be one of \['zero', 'initial', 'correspondence'\]"),
    ('young_tasks', -1, r'young_tasks must be in \[0, 1000000\]'),
    ('young_tasks', 1.5, r'young_tasks must be of type int'),
    ('young_alternations', 1001, r'young_alternations must be in \[0, 1000\]'),
    ('feature_vocabulary', 3, r'feature_vocabulary must be of type str'),
])
def test_check_parameter_reasons(name, value, match):
    err = check_parameter(name, value)
    assert err is not None and re.search(match, err), err


def _values(**over):
    values = {n: p.default for n, p in PARAMETERS.items()}
    values.update(cross_domain=True, latent_dim=4, **over)
    return values


def test_engine_config_from_the_node_values():
    cfg = engine_config(_values(psi_prior='correspondence', feature_vocabulary='a,b c',
                                young_tasks=2))
    assert (cfg.psi_prior, cfg.feature_vocabulary, cfg.young_tasks) == (
        'correspondence', 'a,b c', 2)
    with pytest.raises(ValueError, match="needs feature_vocabulary"):
        engine_config(_values(psi_prior='correspondence'))
    with pytest.raises(ValueError, match="used only with psi_prior='correspondence'"):
        engine_config(_values(feature_vocabulary='a b'))
    with pytest.raises(ValueError, match='5 names, more than latent_dim=4'):
        engine_config(_values(psi_prior='correspondence', feature_vocabulary='a b c d e'))


def test_descriptors():
    pytest.importorskip('rcl_interfaces')
    from rcl_interfaces.msg import ParameterType

    from elirl_ros.node.params import descriptor
    d = descriptor('young_tasks')
    assert d.type == ParameterType.PARAMETER_INTEGER and d.read_only
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (0, 10**6)
    v = descriptor('feature_vocabulary')
    assert v.type == ParameterType.PARAMETER_STRING
    assert v.additional_constraints == constraint_text('feature_vocabulary')
    assert 'commas or spaces' in v.additional_constraints
    assert 'correspondence' in descriptor('psi_prior').additional_constraints
