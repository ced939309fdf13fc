"""The engine's ELIRL encoding modes (``EngineConfig.encoding``, issue 14; ROS-free)."""

import json

import numpy as np
import pytest

from elirl_ros.engine import EngineConfig, KnowledgeBaseError, LearnerEngine, TaskSpec
from elirl_ros.engine.records import ENCODING_MODES

from test_engine import config, feed, stream, thetas


def core_thetas(msgs, cfg):
    """Run the engine's rule written out with the core only: MaxEntIRL + ELIRL(encoding=...)."""
    from elirl_ros.core.elirl import ELIRL
    from elirl_ros.core.maxent import MaxEntIRL
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     n_sampled=cfg.n_sampled, seed=cfg.seed)
    model = ELIRL(k=cfg.k, mu=cfg.mu, lam=cfg.lam, seed=cfg.seed,
                  init_with_first_k=cfg.init_with_first_k, encoding=cfg.encoding,
                  prior_weight=cfg.prior_weight, map_rounds=cfg.map_rounds, rho=cfg.rho)
    mdps, demos, alpha = {}, {}, {}
    for m in msgs:
        if _add_message(m, mdps, demos):
            continue
        t = m.task_id
        fit = base.fit(mdps[t], demos[t], init=alpha.get(t))
        fit, _ = model.observe_task(t, base, mdps[t], demos[t], start=fit)
        alpha[t] = np.asarray(fit.alpha, dtype=np.float64)
    return {t: np.asarray(model.theta(t)) for t in demos}, model


def _add_message(m, mdps, demos):
    """Add a TaskSpec's MDP (True) or a demonstration, validated (False), to the dicts."""
    from elirl_ros.core.mdp import TabularMDP, validate_demos
    if isinstance(m, TaskSpec):
        mdps[m.task_id] = TabularMDP.from_triples(
            m.num_states, m.num_actions, m.transition_rows, m.transition_cols,
            m.transition_probs, m.features.reshape(m.num_states, m.feature_dim),
            discount=m.discount or None, horizon=m.horizon or None)
        demos[m.task_id] = []
        return True
    demos[m.task_id] += validate_demos(
        mdps[m.task_id], [(np.asarray(m.states), np.asarray(m.actions))])
    return False


def write_bag(path, msgs):
    from elirl_ros.bag.mcap_io import BagWriter
    from elirl_ros.convert import demo_to_dict, task_spec_to_dict
    with BagWriter(path) as w:
        w.add_topic('/elirl/tasks', 'elirl_msgs/msg/TaskDescription')
        w.add_topic('/elirl/demonstrations', 'elirl_msgs/msg/Demonstration')
        for i, m in enumerate(msgs):
            if isinstance(m, TaskSpec):
                w.write_message('/elirl/tasks', task_spec_to_dict(m), 1000 + i)
            else:
                w.write_message('/elirl/demonstrations', demo_to_dict(m), 1000 + i)


def test_encoding_config_validation_and_learning_params():
    from elirl_ros.core.variants import ENCODINGS
    assert ENCODING_MODES == ENCODINGS
    with pytest.raises(ValueError, match=r"encoding must be one of 'paper', 'direct', 'map'; "
                                         r"got encoding='taylor'"):
        EngineConfig(encoding='taylor')
    with pytest.raises(ValueError, match=r'prior_weight must be a finite number >= 0'):
        EngineConfig(encoding='map', prior_weight=-1.0)
    with pytest.raises(ValueError, match=r'map_rounds must be an integer >= 1'):
        EngineConfig(encoding='map', map_rounds=0)
    with pytest.raises(ValueError, match=r"with cross_domain=True only encoding='paper'"):
        EngineConfig(encoding='map', cross_domain=True)
    # the paper's mode stores no encoding keys (older knowledge bases resume), the
    # others store theirs
    assert not {'encoding', 'prior_weight', 'map_rounds'} & set(EngineConfig().learning_params())
    assert EngineConfig(encoding='direct').learning_params()['encoding'] == 'direct'
    assert 'prior_weight' not in EngineConfig(encoding='direct').learning_params()
    lp = EngineConfig(encoding='map', prior_weight=0.5).learning_params()
    assert (lp['encoding'], lp['prior_weight'], lp['map_rounds']) == ('map', 0.5, 2)
    assert EngineConfig.from_dict({'encoding': 'map', 'prior_weight': '1e-1'}).prior_weight == 0.1


@pytest.mark.parametrize('encoding', ['map', 'direct'])
def test_offline_learning_in_a_mode_equals_the_core_learner_bit_for_bit(tmp_path, encoding):
    pytest.importorskip('elirl_ros.core.elirl')
    from elirl_ros.bag.__main__ import learn_from_bag, main
    msgs = stream()
    cfg = config(encoding=encoding, prior_weight=0.5)
    path = tmp_path / 'stream.mcap'
    write_bag(path, msgs)
    offline, _ = learn_from_bag(str(path), cfg)
    core, model = core_thetas(msgs, cfg)
    got = thetas(offline)
    assert got.keys() == core.keys() == {'t0', 't1', 't2'}
    for t in core:
        assert np.array_equal(got[t], core[t]), t                    # bit for bit
    assert np.array_equal(offline.elirl.L, model.L)
    assert offline.elirl.encoding == encoding
    # the mode matters here: the paper's mode learns other rewards
    paper = thetas(learn_from_bag(str(path), config())[0])
    assert any(not np.allclose(paper[t], got[t]) for t in got)
    # the offline command line takes the mode from its --config file
    yaml = tmp_path / 'cfg.yaml'
    yaml.write_text('learner:\n  ros__parameters:\n    k: 2\n    mu: 0.1\n    lam: 0.01\n'
                    f'    encoding: {encoding}\n    prior_weight: 0.5\n')
    out = tmp_path / 'rewards.json'
    assert main(['learn', str(path), '--config', str(yaml), '--out', str(out)]) == 0
    doc = json.loads(out.read_text())
    for t in doc['tasks']:
        assert np.array_equal(np.array(t['theta']), core[t['task_id']]), t['task_id']


@pytest.mark.parametrize('encoding', ['map', 'direct'])
def test_knowledge_base_keeps_the_mode_and_refuses_other_settings(tmp_path, encoding):
    pytest.importorskip('elirl_ros.core.elirl')
    msgs = stream(n_tasks=3, n_demos=2, revisit=True)
    cfg = dict(encoding=encoding, prior_weight=0.5)
    ref = LearnerEngine(config(**cfg))
    feed(ref, msgs)
    ref.reoptimize()
    kb = tmp_path / 'kb'
    cut = 7
    # snapshot_every > 1: the resumed state is replayed from the update log
    e1 = LearnerEngine(config(knowledge_base=str(kb), **cfg), snapshot_every=4)
    feed(e1, msgs[:cut])
    del e1
    e2 = LearnerEngine(config(knowledge_base=str(kb), **cfg), snapshot_every=4)
    assert e2.elirl.encoding == encoding
    feed(e2, msgs[cut:])
    e2.reoptimize()
    del e2
    e3 = LearnerEngine(config(knowledge_base=str(kb), **cfg), snapshot_every=4)
    tr, t3 = thetas(ref), thetas(e3)
    assert tr.keys() == t3.keys()
    for k in tr:
        assert np.array_equal(tr[k], t3[k]), k
    assert np.array_equal(ref.elirl.L, e3.elirl.L)
    del e3
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['encoding'"):
        LearnerEngine(config(knowledge_base=str(kb)))
    if encoding == 'map':
        with pytest.raises(KnowledgeBaseError, match=r"different parameters \['prior_weight'\]"):
            LearnerEngine(config(knowledge_base=str(kb), encoding='map', prior_weight=0.1))
    # and a knowledge base of the paper's mode is not resumed in another mode
    kb2 = tmp_path / 'kb2'
    feed(LearnerEngine(config(knowledge_base=str(kb2))), msgs[:3])
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['encoding'"):
        LearnerEngine(config(knowledge_base=str(kb2), **cfg))


def test_rho_config_validation_and_learning_params():
    with pytest.raises(ValueError, match=r'rho must be a finite number >= 0'):
        EngineConfig(rho=-0.1)
    with pytest.raises(ValueError, match=r'with cross_domain=True rho must be 0'):
        EngineConfig(rho=0.1, cross_domain=True)
    assert 'rho' not in EngineConfig().learning_params()          # old knowledge bases resume
    assert EngineConfig(rho=0.5).learning_params()['rho'] == 0.5
    assert EngineConfig.from_dict({'rho': '1e-1'}).rho == 0.1


def test_rho_offline_equals_the_core_learner_and_a_knowledge_base_keeps_it(tmp_path):
    pytest.importorskip('elirl_ros.core.elirl')
    from elirl_ros.bag.__main__ import learn_from_bag
    msgs = stream()
    cfg = config(rho=0.05)
    path = tmp_path / 'stream.mcap'
    write_bag(path, msgs)
    offline, _ = learn_from_bag(str(path), cfg)
    core, model = core_thetas(msgs, cfg)
    got = thetas(offline)
    for t in core:
        assert np.array_equal(got[t], core[t]), t                    # bit for bit
    assert np.array_equal(offline.elirl.L, model.L) and offline.elirl.rho == 0.05
    paper = thetas(learn_from_bag(str(path), config())[0])
    assert any(not np.allclose(paper[t], got[t]) for t in got)     # rho matters here
    kb = tmp_path / 'kb'
    feed(LearnerEngine(config(knowledge_base=str(kb), rho=0.05)), msgs)
    resumed = LearnerEngine(config(knowledge_base=str(kb), rho=0.05))
    assert resumed.elirl.rho == 0.05 and np.array_equal(resumed.elirl.L, offline.elirl.L)
    del resumed
    for other in (config(knowledge_base=str(kb)), config(knowledge_base=str(kb), rho=0.1)):
        with pytest.raises(KnowledgeBaseError, match=r"different parameters \['rho'\]"):
            LearnerEngine(other)


def test_map_mode_needs_a_prior_base_learner_and_direct_refuses_received_fits():
    pytest.importorskip('elirl_ros.core.elirl')
    from elirl_ros.core.maxent import MaxEntIRL

    class NoPrior:
        def __init__(self):
            self.inner = MaxEntIRL()

        def fit(self, mdp, demos, init=None):
            return self.inner.fit(mdp, demos, init=init)

    eng = LearnerEngine(config(encoding='map', k=1), base_learner=NoPrior())
    feed(eng, stream(n_tasks=2, n_demos=1, revisit=False))
    st = eng.stats()
    assert st['rejects'] == {'fit_failed': 2}       # every update, one-hot ones included
    assert "encoding='map' needs a base learner whose fit takes prior_mean" in st['last_error']
    from elirl_ros.engine.fits import FitRecord
    spec = stream(n_tasks=1, n_demos=0, revisit=False)[0]
    d = spec.feature_dim
    eng = LearnerEngine(config(encoding='direct'))
    eng.submit_task(spec)
    fit = FitRecord(task_id=spec.task_id, alpha=np.zeros(d), hessian=np.eye(d).ravel(),
                    n_demos=1)
    sub = eng.submit_fit(fit)
    assert sub.reason == 'invalid_fit' and "encoding='direct'" in sub.message


# ------------------------------------------------------------- the shared support (support_size)

def test_support_size_config_validation_and_learning_params():
    with pytest.raises(ValueError, match=r'support_size must be an integer >= 0'):
        EngineConfig(support_size=-1)
    with pytest.raises(ValueError, match=r'support_size must be an integer >= 0'):
        EngineConfig(support_size=1.5)
    with pytest.raises(ValueError, match=r'with cross_domain=True support_size must be 0'):
        EngineConfig(support_size=3, cross_domain=True)
    assert 'support_size' not in EngineConfig().learning_params()   # old knowledge bases resume
    assert EngineConfig(support_size=4).learning_params()['support_size'] == 4


def test_support_rewards_are_refits_on_the_top_rows_of_L_and_everything_else_is_unchanged(
        tmp_path):
    """theta_t = the task's MaxEnt refit on shared_support(L, r); L and the codes as with 0."""
    pytest.importorskip('elirl_ros.core.elirl')
    from elirl_ros.bag.__main__ import learn_from_bag
    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.core.variants import shared_support, support_refit
    msgs = stream(n_tasks=4, n_demos=2)
    path = tmp_path / 'stream.mcap'
    write_bag(path, msgs)
    cfg = config(rho=0.05, support_size=2)
    eng, _ = learn_from_bag(str(path), cfg)
    plain, _ = learn_from_bag(str(path), config(rho=0.05))
    assert np.array_equal(eng.elirl.L, plain.elirl.L)
    for t in eng.elirl.task_ids:
        assert np.array_equal(eng.elirl.code(t), plain.elirl.code(t))
    # the rule written out with the core only
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     n_sampled=cfg.n_sampled, seed=cfg.seed)
    rows = shared_support(eng.elirl.L, 2)
    assert rows.size == 2
    mdps, demos = {}, {}
    for m in msgs:
        _add_message(m, mdps, demos)
    got = thetas(eng)
    for t, theta in got.items():
        want, _ = support_refit(base, mdps[t], demos[t], rows)
        np.testing.assert_allclose(theta, want, rtol=1e-10, atol=1e-12, err_msg=t)
        assert np.count_nonzero(theta) <= 2
        assert np.array_equal(eng.reward(t).theta, theta)            # the same on every query
    paper = thetas(plain)
    assert any(not np.allclose(paper[t], got[t]) for t in got)
    # resumed from a knowledge base: the same rewards; other support sizes are refused
    kb = tmp_path / 'kb'
    feed(LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2)), msgs)
    resumed = LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2))
    for t, theta in thetas(resumed).items():
        np.testing.assert_allclose(theta, got[t], rtol=1e-10, atol=1e-12)
    del resumed
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['support_size'\]"):
        LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=3))


def test_a_soft_support_is_validated_kept_and_reads_out_the_soft_refit(tmp_path):
    """support_outside_l2 > 0: theta_t = soft_support_refit(L's support); L as without it."""
    with pytest.raises(ValueError, match=r'needs support_size > 0'):
        EngineConfig(support_outside_l2=1.0)
    with pytest.raises(ValueError, match=r'support_outside_l2 must be'):
        EngineConfig(support_size=2, support_outside_l2=-1.0)
    with pytest.raises(ValueError, match=r'support_size must be 0'):
        EngineConfig(support_size=2, support_outside_l2=1.0, cross_domain=True)
    assert 'support_outside_l2' not in EngineConfig(support_size=2).learning_params()
    assert EngineConfig(support_size=2, support_outside_l2=0.5).learning_params()[
        'support_outside_l2'] == 0.5
    from elirl_ros.bag.__main__ import learn_from_bag
    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.core.variants import shared_support, soft_support_refit
    msgs = stream(n_tasks=4, n_demos=2)
    path = tmp_path / 'stream.mcap'
    write_bag(path, msgs)
    cfg = config(rho=0.05, support_size=2, support_outside_l2=0.5)
    eng, _ = learn_from_bag(str(path), cfg)
    hard, _ = learn_from_bag(str(path), config(rho=0.05, support_size=2))
    assert np.array_equal(eng.elirl.L, hard.elirl.L)
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     n_sampled=cfg.n_sampled, seed=cfg.seed)
    rows = shared_support(eng.elirl.L, 2)
    mdps, demos = {}, {}
    for m in msgs:
        _add_message(m, mdps, demos)
    got = thetas(eng)
    for t, theta in got.items():
        want = soft_support_refit(base, mdps[t], demos[t], rows, 0.5)
        np.testing.assert_allclose(theta, want, rtol=1e-10, atol=1e-12, err_msg=t)
        assert np.count_nonzero(theta) > 2
    # a knowledge base keeps it: resuming with another weight is refused
    kb = tmp_path / 'kb'
    feed(LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2,
                              support_outside_l2=0.5)), msgs)
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['support_outside_l2'\]"):
        LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2))


def test_support_size_refuses_received_fits():
    from elirl_ros.engine.fits import FitRecord
    spec = stream(n_tasks=1, n_demos=0, revisit=False)[0]
    d = spec.feature_dim
    eng = LearnerEngine(config(support_size=2))
    eng.submit_task(spec)
    sub = eng.submit_fit(FitRecord(task_id=spec.task_id, alpha=np.zeros(d),
                                   hessian=np.eye(d).ravel(), n_demos=1))
    assert sub.reason == 'invalid_fit' and 'support_size=2' in sub.message
    assert "needs the task's demonstrations" in sub.message


def test_an_evidence_support_is_validated_kept_and_reads_out_on_the_evidence_rows(tmp_path):
    """support_rank='evidence': rows from the stored fits' evidence; L as with 'basis'."""
    with pytest.raises(ValueError, match=r'needs support_size > 0'):
        EngineConfig(support_rank='evidence')
    with pytest.raises(ValueError, match=r"support_rank must be 'basis' or 'evidence'"):
        EngineConfig(support_size=2, support_rank='rows')
    assert 'support_rank' not in EngineConfig(support_size=2).learning_params()
    assert EngineConfig(support_size=2, support_rank='evidence').learning_params()[
        'support_rank'] == 'evidence'
    from elirl_ros.bag.__main__ import learn_from_bag
    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.core.variants import (evidence_scores, evidence_support, shared_support,
                                         soft_support_refit)
    msgs = stream(n_tasks=4, n_demos=2)
    path = tmp_path / 'stream.mcap'
    write_bag(path, msgs)
    cfg = config(rho=0.05, support_size=1, support_outside_l2=0.5, support_rank='evidence')
    eng, _ = learn_from_bag(str(path), cfg)
    basis, _ = learn_from_bag(str(path), config(rho=0.05, support_size=1,
                                                support_outside_l2=0.5))
    assert np.array_equal(eng.elirl.L, basis.elirl.L)
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     n_sampled=cfg.n_sampled, seed=cfg.seed)
    recs = [eng.elirl.task(t) for t in eng.elirl.task_ids]
    rows = evidence_support(evidence_scores(np.stack([r.alpha for r in recs]),
                                            np.stack([r.hessian for r in recs]), cfg.l2), 1)
    # on this stream the evidence picks another feature than L's largest row
    assert not np.array_equal(rows, shared_support(eng.elirl.L, 1))
    mdps, demos = {}, {}
    for m in msgs:
        _add_message(m, mdps, demos)
    got = thetas(eng)
    assert got.keys() == set(eng.elirl.task_ids)
    for t, theta in got.items():
        want = soft_support_refit(base, mdps[t], demos[t], rows, 0.5)
        np.testing.assert_allclose(theta, want, rtol=1e-10, atol=1e-12, err_msg=t)
    # a knowledge base keeps it: resuming with the basis's ranking is refused
    kb = tmp_path / 'kb'
    feed(LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2,
                              support_rank='evidence')), msgs)
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['support_rank'\]"):
        LearnerEngine(config(knowledge_base=str(kb), rho=0.05, support_size=2))
