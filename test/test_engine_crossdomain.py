"""
The engine's cross-domain mode (issue 10 item 2, ROS-free): ``EngineConfig(cross_domain=True)``.

- groups of different feature dimensions are learned together, each reward in its
  task's own feature space, equal bit for bit to the core learner fed directly;
- the first task of a group fixes d_g; a later task of another dimension is rejected
  (``group_dim_mismatch``, counted) and changes nothing;
- the knowledge base carries every Psi_g; persistence and resume cover the groups;
- the default (single-domain) mode is unchanged: its learning parameters have no
  cross-domain keys and a dimension change is still ``feature_dim_mismatch``.
"""

import dataclasses

import numpy as np
import pytest

from elirl_ros.convert import task_spec_from_mdp
from elirl_ros.core.crossdomain import CrossDomainELIRL
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.domains.objectworld import objectworld_tasks
from elirl_ros.engine import (CrossDomainFactory, DemoRecord, EngineConfig, KnowledgeBaseError,
                              LearnerEngine)

PARAMS = dict(k=3, mu=0.1, lam=1e-2, seed=3, hessian='exact', tol=1e-8, max_iter=200,
              latent_dim=4, psi_ridge=1e-2)


def config(**over):
    return EngineConfig(**{**PARAMS, 'cross_domain': True, **over})


@pytest.fixture(scope='module')
def groups():
    """Two groups: 5x5 with 3 colours (d=17) and 6x6 with 2 colours (d=16), 2 tasks each."""
    a = objectworld_tasks(2, size=5, n_outer=2, n_inner=1, n_demos=2, seed=1)
    b = objectworld_tasks(2, size=6, n_outer=2, n_inner=1, n_demos=2, seed=2)
    b = [dataclasses.replace(t, task_id=t.task_id + '-b') for t in b]
    assert a[0].mdp.n_features != b[0].mdp.n_features
    return [('small', t) for t in a] + [('large', t) for t in b]


def messages(groups):
    """Descriptions first, then the demonstrations round-robin over tasks."""
    out = [('task', task_spec_from_mdp(t.task_id, t.mdp, g)) for g, t in groups]
    for j in range(max(len(t.demos) for _, t in groups)):
        for _, t in groups:
            if j < len(t.demos):
                s, a = t.demos[j]
                out.append(('demo', DemoRecord(task_id=t.task_id, states=s, actions=a)))
    return out


def run(engine, msgs):
    subs = []
    for kind, m in msgs:
        subs.append(engine.submit_task(m) if kind == 'task' else engine.submit_demo(m))
        engine.step()
    return subs


def test_single_domain_default_is_unchanged():
    cfg = EngineConfig(**{k: v for k, v in PARAMS.items()
                          if k not in EngineConfig.CROSS_DOMAIN_FIELDS})
    assert cfg.cross_domain is False
    keys = set(cfg.learning_params())
    assert not keys & ({'cross_domain'} | set(EngineConfig.CROSS_DOMAIN_FIELDS))
    assert set(config().learning_params()) >= {'cross_domain', 'latent_dim', 'psi_ridge'}


def test_single_domain_still_rejects_another_dimension(groups):
    eng = LearnerEngine(EngineConfig(k=3, hessian='exact'))
    subs = run(eng, messages(groups)[:4])
    assert [s.reason for s in subs[2:]] == ['feature_dim_mismatch'] * 2


@pytest.mark.parametrize('psi_prior', ['zero', 'initial'])
def test_groups_of_different_dimensions_learn_together_like_the_core(groups, psi_prior):
    cfg = config(psi_prior=psi_prior)
    eng = LearnerEngine(cfg)
    msgs = messages(groups)
    assert all(s.accepted for s in run(eng, msgs))
    # The core called directly, on the same fits in the same order.
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     seed=cfg.seed)
    core = CrossDomainFactory().new(cfg)
    assert isinstance(core, CrossDomainELIRL) and core.psi_prior == psi_prior
    by_id = {t.task_id: (g, t) for g, t in groups}
    demos, alpha = {}, {}
    for kind, m in msgs:
        if kind == 'demo':
            g, t = by_id[m.task_id]
            demos.setdefault(m.task_id, []).append((m.states, m.actions))
            fit = base.fit(t.mdp, demos[m.task_id], init=alpha.get(m.task_id))
            alpha[m.task_id] = np.asarray(fit.alpha)
            core.observe(m.task_id, fit.alpha, fit.hessian, group=g)
    for g, t in groups:
        r = eng.reward(t.task_id)
        assert r.group_id == g and r.theta.shape == (t.mdp.n_features,)
        np.testing.assert_array_equal(r.theta, core.theta(t.task_id))     # bit for bit
        np.testing.assert_array_equal(r.state_rewards, t.mdp.features @ r.theta)
    kb = eng.knowledge_base()
    assert kb.L.shape == (cfg.latent_dim, cfg.k)
    assert [g for g, _ in kb.projections] == ['small', 'large']
    for g, psi in kb.projections:
        d_g = next(t.mdp.n_features for gg, t in groups if gg == g)
        assert psi.shape == (d_g, cfg.latent_dim)
        np.testing.assert_array_equal(psi, core.projection(g))
    assert eng.stats()['rejected_total'] == 0


def test_a_later_task_of_another_dimension_is_rejected_and_changes_nothing(groups):
    eng = LearnerEngine(config())
    run(eng, messages(groups))
    before = {r.task_id: r.theta.copy() for r in eng.rewards()}
    version = eng.version
    other = objectworld_tasks(1, size=7, n_outer=2, n_inner=1, n_demos=1, seed=9)[0]
    sub = eng.submit_task(task_spec_from_mdp('intruder', other.mdp, 'small'))
    assert not sub.accepted and sub.reason == 'group_dim_mismatch'
    assert 'fixed by its first task' in sub.message and "group 'small'" in sub.message
    s, a = other.demos[0]
    eng.submit_demo(DemoRecord(task_id='intruder', states=s, actions=a))
    eng.step()
    assert eng.stats()['rejects']['group_dim_mismatch'] == 1
    assert eng.version == version
    after = {r.task_id: r.theta for r in eng.rewards()}
    assert before.keys() == after.keys()
    for t in before:
        np.testing.assert_array_equal(before[t], after[t])
    # The same task in a new group of its own is fine.
    assert eng.submit_task(task_spec_from_mdp('intruder', other.mdp, 'huge')).accepted


def test_knowledge_base_resume_covers_groups(groups, tmp_path):
    msgs = messages(groups)
    extra = groups[0][1]
    s, a = extra.demos[0]
    revisit = [('demo', DemoRecord(task_id=extra.task_id, states=s, actions=a))]
    straight = LearnerEngine(config())
    run(straight, msgs + revisit)
    kb = str(tmp_path / 'kb')
    first = LearnerEngine(config(knowledge_base=kb))
    run(first, msgs)
    resumed = LearnerEngine(config(knowledge_base=kb))     # a restart
    np.testing.assert_array_equal(resumed.knowledge_base().L, first.knowledge_base().L)
    for (g1, p1), (g2, p2) in zip(first.knowledge_base().projections,
                                  resumed.knowledge_base().projections):
        assert g1 == g2
        np.testing.assert_array_equal(p1, p2)
    run(resumed, revisit)
    for r in straight.rewards():
        np.testing.assert_array_equal(resumed.reward(r.task_id).theta, r.theta)
    # The group dimensions survive the restart too.
    other = objectworld_tasks(1, size=7, n_outer=2, n_inner=1, n_demos=1, seed=9)[0]
    assert resumed.submit_task(task_spec_from_mdp('x', other.mdp, 'large')).reason == \
        'group_dim_mismatch'
    with pytest.raises(KnowledgeBaseError, match='different parameters'):
        LearnerEngine(EngineConfig(**{k: v for k, v in PARAMS.items()
                                      if k not in EngineConfig.CROSS_DOMAIN_FIELDS},
                                   knowledge_base=kb))
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['psi_ridge'\]"):
        LearnerEngine(config(knowledge_base=kb, psi_ridge=0.5))


@pytest.mark.parametrize('snapshot_every', [3, 100])
def test_resume_through_the_update_log_covers_groups(groups, tmp_path, snapshot_every):
    """Resume from a snapshot plus the append-only update log (new groups in the log)."""
    msgs = messages(groups)
    straight = LearnerEngine(config())
    run(straight, msgs)
    kb = str(tmp_path / 'kb')
    first = LearnerEngine(config(knowledge_base=kb), snapshot_every=snapshot_every)
    run(first, msgs[:len(msgs) - 3])
    resumed = LearnerEngine(config(knowledge_base=kb), snapshot_every=snapshot_every)
    run(resumed, msgs[len(msgs) - 3:])
    for r in straight.rewards():
        np.testing.assert_array_equal(resumed.reward(r.task_id).theta, r.theta)
    for (g1, p1), (g2, p2) in zip(straight.knowledge_base().projections,
                                  resumed.knowledge_base().projections):
        assert g1 == g2
        np.testing.assert_array_equal(p1, p2)


@pytest.mark.parametrize('over, match', [
    (dict(latent_dim=0), 'latent_dim must be an integer >= 1'),
    (dict(psi_ridge=0.0), 'psi_ridge must be a finite number > 0'),
    (dict(psi_prior='one'), "psi_prior must be one of 'zero', 'initial', 'correspondence'"),
    (dict(cross_domain=1), 'cross_domain must be a bool'),
    (dict(rescale_hessian='yes'), 'rescale_hessian must be a bool'),
])
def test_bad_cross_domain_config(over, match):
    with pytest.raises(ValueError, match=match):
        config(**over)


def test_from_dict_reads_cross_domain_keys():
    cfg = EngineConfig.from_dict({'cross_domain': True, 'psi_ridge': '1e-3', 'latent_dim': 7,
                                  'psi_prior': 'initial'})
    assert cfg.cross_domain and cfg.psi_ridge == 1e-3 and cfg.latent_dim == 7


# ------------------------------------------------- discrete and continuous (item 4)
def test_one_learner_learns_a_discrete_and_a_continuous_group(groups, tmp_path):
    """Objectworld (MaxEnt IRL) and navigation (AME-IRL) tasks behind one L."""
    from elirl_ros.convert import demo_from_continuous, task_spec_from_continuous
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    from elirl_ros.engine import find_kind

    nav, _ = navigation_tasks(2, NavigationConfig(grid=3, horizon=10, k=2, n_demos=2,
                                                  noise=0.1, n_eval_starts=1), seed=4)
    discrete = [(g, t) for g, t in groups if g == 'small']
    msgs = [('task', task_spec_from_mdp(t.task_id, t.mdp, 'grid')) for _, t in discrete]
    msgs += [('task', task_spec_from_continuous(t.task_id, t.task, 'nav')) for t in nav]
    for j in range(2):
        for _, t in discrete:
            s, a = t.demos[j]
            msgs.append(('demo', DemoRecord(task_id=t.task_id, states=s, actions=a)))
        for t in nav:
            xs, us = t.demos[j]
            msgs.append(('demo', demo_from_continuous(t.task_id, xs, us)))
    cfg = config(psi_prior='initial', knowledge_base=str(tmp_path / 'kb'))
    eng = LearnerEngine(cfg)
    assert all(s.accepted for s in run(eng, msgs))
    # The engine's seam written out: each kind's model and base learner, one core learner.
    core = CrossDomainFactory().new(cfg)
    models, demos, alpha, group = {}, {}, {}, {}
    for kind, m in msgs:
        if kind == 'task':
            k = find_kind(m.kind)
            models[m.task_id], group[m.task_id] = (k, k.build_model(m)), m.group_id
            continue
        k, model = models[m.task_id]
        demos.setdefault(m.task_id, []).append(k.validate_demo(model, m))
        fit = k.make_learner(cfg).fit(model, demos[m.task_id], init=alpha.get(m.task_id))
        alpha[m.task_id] = np.asarray(fit.alpha)
        core.observe(m.task_id, fit.alpha, fit.hessian, group=group[m.task_id])
    for t_id, (k, model) in models.items():
        r = eng.reward(t_id)
        d_g = model.n_features
        assert r.theta.shape == (d_g,) and np.all(np.isfinite(r.theta))
        np.testing.assert_array_equal(r.theta, core.theta(t_id))           # bit for bit
        assert r.state_rewards.shape == ((model.n_states,) if group[t_id] == 'grid' else (0,))
    kb = eng.knowledge_base()
    dims = {g: psi.shape for g, psi in kb.projections}
    assert dims == {'grid': (discrete[0][1].mdp.n_features, cfg.latent_dim),
                    'nav': (nav[0].task.n_features, cfg.latent_dim)}
    # Resume: both groups and both kinds come back.
    again = LearnerEngine(cfg)
    for t_id in models:
        np.testing.assert_array_equal(again.reward(t_id).theta, eng.reward(t_id).theta)
