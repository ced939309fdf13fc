"""
The one parameter table (elirl_ros.engine.parameters) and what is made from it.

The documentation's parameter table (``docs/parameters.md``), ``config/learner.yaml``'s
values, ``EngineConfig``'s fields, defaults and validation, the lifelong learners'
constructor keywords and the nodes' descriptors all come from :data:`PARAMETERS`; these
tests keep them from drifting apart.
"""

import dataclasses
import importlib.util
import inspect
import os
import re
import typing

import numpy as np
import pytest

from elirl_ros.engine import EngineConfig
from elirl_ros.engine.parameters import (CROSS_DOMAIN, ELIRL, FITTER_NODE, LEARNER_NODE,
                                         PARAMETERS, RULES, check, check_rules, config_error,
                                         engine_names, engine_values, learner_kwargs,
                                         markdown_table, node_parameters)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tool():
    path = os.path.join(ROOT, 'tools', 'parameter_table.py')
    spec = importlib.util.spec_from_file_location('elirl_parameter_table', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _docs_table():
    text = open(os.path.join(ROOT, 'docs', 'parameters.md'), encoding='utf-8').read()
    return _tool().readme_table(text)


def test_docs_parameter_table_is_the_tables():
    assert _docs_table() == markdown_table(), (
        'docs/parameters.md "## The parameter table" differs from '
        'elirl_ros.engine.parameters.markdown_table(); run python tools/parameter_table.py')


def test_parameter_table_tool_rewrites_only_the_table():
    tool = _tool()
    text = ('intro\n\n## The parameter table\n\nwords\n\n| name | x |\n|---|\n| `a` | 1 |\n'
            '\nafter\n')
    start, end = tool.table_span(text)
    assert text[start:end] == '| name | x |\n|---|\n| `a` | 1 |\n'
    assert text[:start].endswith('words\n\n') and text[end:] == '\nafter\n'


def test_learner_yaml_holds_the_defaults():
    yaml = pytest.importorskip('yaml')
    with open(os.path.join(ROOT, 'config', 'learner.yaml')) as f:
        params = yaml.safe_load(f)['/**']['ros__parameters']
    learner = node_parameters(LEARNER_NODE)
    assert set(params) <= set(learner), set(params) - set(learner)
    for name, value in params.items():
        p = learner[name]
        assert type(value) is p.type and value == p.default, (name, value, p.default)


def test_engine_config_fields_are_the_engine_rows():
    fields = dataclasses.fields(EngineConfig)
    assert [f.name for f in fields] == list(engine_names())
    hints = typing.get_type_hints(EngineConfig)
    for f in fields:
        p = PARAMETERS[f.name]
        assert hints[f.name] == (typing.Optional[p.type] if p.optional else p.type), f.name
        assert f.default == p.engine_default, f.name
    assert EngineConfig() == EngineConfig(**engine_values(
        {n: p.default for n, p in PARAMETERS.items()}))
    assert EngineConfig.CROSS_DOMAIN_FIELDS == ('latent_dim', 'psi_ridge', 'psi_prior',
                                                'rescale_hessian')


def test_every_row_is_declared_or_configured():
    for p in PARAMETERS.values():
        assert p.nodes or p.engine, p.name
        assert set(p.nodes) <= {LEARNER_NODE, FITTER_NODE}, p.name
        assert check(p.name, p.default) is None, p.name
        if p.engine:
            assert config_error(p.name, p.engine_default) is None, p.name
    assert set(node_parameters(FITTER_NODE)) == {
        'seed', 'hessian', 'l2', 'tol', 'max_iter', 'vi_tol', 'n_sampled', 'warm_start',
        'max_buffered_demos', 'max_queued_messages', 'diagnostics_period', 'fitter_id',
        'state_dir'}


def _inside(p):
    """Return the smallest value both the node and EngineConfig accept."""
    if p.type is int:
        return p.lo + 1 if (p.strict or p.optional) else p.lo
    return float(np.nextafter(p.lo, np.inf)) if (p.strict or p.optional) else p.lo


@pytest.mark.parametrize('name', [n for n, p in PARAMETERS.items()
                                  if p.engine and p.lo is not None])
def test_node_and_engine_config_enforce_the_same_range(name):
    p = PARAMETERS[name]
    below = p.lo - 1 if p.type is int else p.lo - 0.5
    above = p.hi + 1 if p.type is int else p.hi * 2
    for value in (_inside(p), p.hi):
        assert check(name, value) is None and config_error(name, value) is None, value
    for value in (below, above):
        assert check(name, value) is not None and config_error(name, value), value
    if p.strict:
        assert check(name, p.lo) is not None and config_error(name, p.lo)
    if p.optional:   # 0 means None for the node; EngineConfig takes None, not 0
        assert check(name, p.lo) is None and config_error(name, p.lo)
        assert config_error(name, None) is None


@pytest.mark.parametrize('name', [n for n, p in PARAMETERS.items() if p.choices])
def test_choices_are_the_same_for_node_and_engine_config(name):
    p = PARAMETERS[name]
    for c in p.choices:
        assert check(name, c) is None
        if p.engine:
            assert config_error(name, c) is None
    assert 'nope' in check(name, 'nope')
    if p.engine:
        assert re.match(rf"{name} must be (one of )?'", config_error(name, 'nope'))


def test_engine_config_messages():
    for kw, match in [(dict(k=0), r'k must be an integer >= 1; got k=0$'),
                      (dict(k=20000), r'k must be an integer <= 10000; got k=20000$'),
                      (dict(lam=0), r'lam must be a finite number > 0; got lam=0$'),
                      (dict(vi_tol=0.0), r'vi_tol must be a finite number > 0; got vi_tol=0.0'),
                      (dict(n_sampled=0), r'n_sampled must be an integer >= 1'),
                      (dict(hessian='bfgs'), r"hessian must be one of 'exact', 'covariance', "
                                             r"'sampled', 'identity'; got hessian='bfgs'"),
                      (dict(psi_prior='one'), r"psi_prior must be one of 'zero', 'initial', "
                                              r"'correspondence'"),
                      (dict(warm_start=1), r'warm_start must be a bool; got warm_start=1'),
                      (dict(knowledge_base=5), r'knowledge_base must be a str')]:
        with pytest.raises(ValueError, match=match):
            EngineConfig(**kw)
    # Python types: numpy integers and bools, any real number for a float
    assert EngineConfig(k=np.int64(3), cross_domain=np.bool_(False), mu=1).k == 3


def test_rules_are_data_and_engine_config_refuses_them():
    defaults = dataclasses.asdict(EngineConfig())
    assert check_rules(defaults) is None
    off = {'encoding': 'map', 'rho': 0.5, 'support_size': 3, 'select_configuration': True}
    assert {r.name for r in RULES} == set(off)
    for rule in RULES:
        bad = {**defaults, rule.name: off[rule.name], rule.other: not rule.value}
        assert check_rules(bad) == rule.message.format(value=off[rule.name])
        with pytest.raises(ValueError, match=re.escape(rule.message.format(
                value=off[rule.name]))):
            EngineConfig(**bad)
        EngineConfig(**{**bad, rule.other: rule.value})      # allowed the other way


#: EngineConfig's fields before the table (main at ae723e8)
FIELDS_BEFORE = ('k', 'mu', 'lam', 'seed', 'init_with_first_k', 'hessian', 'l2', 'tol',
                 'max_iter', 'vi_tol', 'n_sampled', 'warm_start', 'max_buffered_demos',
                 'knowledge_base', 'cross_domain', 'latent_dim', 'psi_ridge', 'psi_prior',
                 'rescale_hessian', 'encoding', 'prior_weight', 'map_rounds', 'rho',
                 'support_size')


def _learning_params_before_the_table(c):
    """
    Return ``EngineConfig.learning_params`` as it was before the table (what KBs hold).

    A field added since must be left out at its default (``omit_at``), or knowledge
    bases saved before it existed no longer resume.
    """
    d = {name: getattr(c, name) for name in FIELDS_BEFORE}
    for key in ('knowledge_base', 'max_buffered_demos'):
        d.pop(key)
    if not c.cross_domain:
        for key in ('cross_domain', 'latent_dim', 'psi_ridge', 'psi_prior', 'rescale_hessian'):
            d.pop(key)
    if c.encoding == 'paper':
        d.pop('encoding')
    if c.encoding != 'map':
        for key in ('prior_weight', 'map_rounds'):
            d.pop(key)
    if not c.rho:
        d.pop('rho')
    if not c.support_size:
        d.pop('support_size')
    return d


@pytest.mark.parametrize('over', [
    {}, {'cross_domain': True}, {'cross_domain': True, 'latent_dim': 3, 'psi_prior': 'initial'},
    {'encoding': 'direct'}, {'encoding': 'map', 'prior_weight': 0.5}, {'rho': 0.5},
    {'rho': 0.5, 'support_size': 4}, {'knowledge_base': '/tmp/kb', 'max_buffered_demos': 3},
    {'vi_tol': 1e-6, 'n_sampled': 20, 'hessian': 'sampled'}])
def test_learning_params_keep_the_keys_knowledge_bases_were_saved_with(over):
    cfg = EngineConfig(**over)
    got = cfg.learning_params()
    assert got == _learning_params_before_the_table(cfg)
    assert list(got) == list(_learning_params_before_the_table(cfg))


def test_from_dict_zero_means_none_as_for_the_node():
    cfg = EngineConfig.from_dict({'vi_tol': 0, 'n_sampled': 0, 'knowledge_base': '',
                                  'lam': '2e-2'})
    got = (cfg.vi_tol, cfg.n_sampled, cfg.knowledge_base, cfg.lam)
    assert got == (None, None, None, 0.02)


def _same_state(a, b, where='learner'):
    """Assert two learners hold the same hyper-parameters and initial state (recursively)."""
    assert type(a) is type(b), where
    if isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, np.random.Generator):
        assert a.bit_generator.state == b.bit_generator.state, where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _same_state(x, y, f'{where}[{i}]')
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _same_state(a[key], b[key], f'{where}[{key!r}]')
    elif type(a).__eq__ is object.__eq__ and hasattr(a, '__dict__'):
        _same_state(vars(a), vars(b), where)          # a part (an encoder, a read-out)
    else:
        assert a == b, where


# distinct values, so that a keyword fed from the wrong field shows
ELIRL_CONFIG = dict(k=3, mu=0.3, lam=0.2, seed=7, init_with_first_k=False, encoding='map',
                    prior_weight=0.5, map_rounds=4, rho=0.25)
CROSS_CONFIG = dict(k=3, mu=0.3, lam=0.2, seed=7, init_with_first_k=False, cross_domain=True,
                    latent_dim=4, psi_ridge=0.7, psi_prior='initial', rescale_hessian=False)


def _elirl_before_the_table(cls, c):
    """``ELIRLFactory.new`` before the table: the keywords written out."""
    return cls(k=c.k, mu=c.mu, lam=c.lam, seed=c.seed, init_with_first_k=c.init_with_first_k,
               encoding=c.encoding, prior_weight=c.prior_weight, map_rounds=c.map_rounds,
               rho=c.rho)


def _crossdomain_before_the_table(cls, c):
    """``CrossDomainFactory.new`` before the table: the keywords written out."""
    return cls(k=c.k, latent_dim=c.latent_dim, mu=c.mu, psi_ridge=c.psi_ridge,
               basis_ridge=c.lam, seed=c.seed, init_with_first_k=c.init_with_first_k,
               rescale_hessian=c.rescale_hessian, psi_prior=c.psi_prior)


@pytest.mark.parametrize('factory, learner, over, before', [
    ('ELIRLFactory', ELIRL, {}, _elirl_before_the_table),
    ('ELIRLFactory', ELIRL, ELIRL_CONFIG, _elirl_before_the_table),
    ('CrossDomainFactory', CROSS_DOMAIN, {'cross_domain': True},
     _crossdomain_before_the_table),
    ('CrossDomainFactory', CROSS_DOMAIN, CROSS_CONFIG, _crossdomain_before_the_table),
])
def test_learner_kwargs_build_what_the_factory_builds(factory, learner, over, before):
    from elirl_ros.engine import lifelong
    cfg = EngineConfig(**over)
    made = getattr(lifelong, factory)().new(cfg)
    kwargs = learner_kwargs(cfg, learner)
    assert set(kwargs) <= set(inspect.signature(type(made)).parameters)
    if learner == CROSS_DOMAIN:
        assert kwargs['basis_ridge'] == cfg.lam and 'lam' not in kwargs
    _same_state(type(made)(**kwargs), made)
    _same_state(before(type(made), cfg), made)


def test_learner_kwargs_unknown_learner():
    with pytest.raises(ValueError, match="learner must be one of"):
        learner_kwargs(EngineConfig(), 'mtmlirl')
