"""
Feature names through the engine (ROS-free).

``TaskSpec.feature_names`` and ``EngineConfig(psi_prior='correspondence',
feature_vocabulary=...)``:

- named groups reach the cross-domain learner with their names (equal bit for bit
  to the core learner fed directly), unnamed groups as before;
- bad names are rejected at the intake (``invalid_task``) and change nothing;
- the parameters are checked (vocabulary needed exactly with the prior);
- persistence and resume (snapshot and update log) keep the names and the map;
- an unnamed task's digest and stored records are what they were before the field.
"""

import dataclasses
import json

import numpy as np
import pytest

from elirl_ros.convert import task_spec_from_mdp, task_spec_from_msg, task_spec_to_dict
from elirl_ros.core.crossdomain import CrossDomainELIRL, correspondence_map
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.domains.objectworld import objectworld_tasks
from elirl_ros.engine import CrossDomainFactory, DemoRecord, EngineConfig, LearnerEngine
from elirl_ros.engine.fits import canonical_task_bytes
from elirl_ros.engine.parameters import learner_kwargs
from elirl_ros.experiments.crossdomain import objectworld_feature_names, shared_vocabulary

PARAMS = dict(k=3, mu=0.1, lam=1e-2, seed=3, hessian='exact', tol=1e-8, max_iter=200,
              psi_ridge=1e-2, cross_domain=True)
NAMES = {'small': objectworld_feature_names(5, 2), 'large': objectworld_feature_names(6, 3)}
VOCAB = shared_vocabulary(list(NAMES.values()))


def config(**over):
    args = {**PARAMS, 'psi_prior': 'correspondence', 'feature_vocabulary': ','.join(VOCAB),
            'latent_dim': len(VOCAB), **over}
    return EngineConfig(**args)


@pytest.fixture(scope='module')
def groups():
    """Return 2 tasks of each of three groups: two named (d = 13 and 21), one unnamed."""
    a = objectworld_tasks(2, size=5, n_outer=2, n_inner=1, n_demos=2, seed=1)
    b = objectworld_tasks(2, size=6, n_outer=3, n_inner=1, n_demos=2, seed=2)
    c = objectworld_tasks(2, size=4, n_outer=2, n_inner=1, n_demos=2, seed=3)
    b = [dataclasses.replace(t, task_id=t.task_id + '-b') for t in b]
    c = [dataclasses.replace(t, task_id=t.task_id + '-c') for t in c]
    return [('small', t) for t in a] + [('large', t) for t in b] + [('anon', t) for t in c]


def spec(group, task, named=True):
    s = task_spec_from_mdp(task.task_id, task.mdp, group)
    if named and group in NAMES:
        s = dataclasses.replace(s, feature_names=tuple(NAMES[group]))
    return s


def messages(groups, named_first_only=False):
    out, seen = [], set()
    for g, t in groups:
        out.append(('task', spec(g, t, named=not (named_first_only and g in seen))))
        seen.add(g)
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


@pytest.mark.parametrize('named_first_only', [False, True])
def test_named_groups_reach_the_learner_like_the_core(groups, named_first_only):
    cfg = config()
    eng = LearnerEngine(cfg)
    msgs = messages(groups, named_first_only)
    assert all(s.accepted for s in run(eng, msgs))
    base = MaxEntIRL(hessian=cfg.hessian, l2=cfg.l2, tol=cfg.tol, max_iter=cfg.max_iter,
                     seed=cfg.seed)
    core = CrossDomainFactory().new(cfg)
    assert isinstance(core, CrossDomainELIRL) and core.vocabulary == tuple(VOCAB)
    by_id = {t.task_id: (g, t) for g, t in groups}
    demos, alpha = {}, {}
    for kind, m in msgs:
        if kind == 'demo':
            g, t = by_id[m.task_id]
            demos.setdefault(m.task_id, []).append((m.states, m.actions))
            fit = base.fit(t.mdp, demos[m.task_id], init=alpha.get(m.task_id))
            alpha[m.task_id] = np.asarray(fit.alpha)
            core.observe(m.task_id, fit.alpha, fit.hessian, group=g,
                         feature_names=NAMES.get(g))
    for g, t in groups:
        np.testing.assert_array_equal(eng.reward(t.task_id).theta, core.theta(t.task_id))
    learner = eng._model.learner
    for g in NAMES:
        assert learner.feature_names(g) == tuple(NAMES[g])
        np.testing.assert_array_equal(learner.group(g).psi0,
                                      correspondence_map(NAMES[g], VOCAB, len(VOCAB)))
    assert learner.feature_names('anon') == ()
    kb = dict(eng.knowledge_base().projections)
    np.testing.assert_array_equal(kb['small'], core.projection('small'))


def test_bad_names_are_rejected_at_the_intake(groups):
    eng = LearnerEngine(config())
    run(eng, messages(groups)[:6])
    g, t = groups[0]
    fresh = objectworld_tasks(1, size=5, n_outer=2, n_inner=1, n_demos=1, seed=7)[0]

    def submit(tid, group, names):
        s = dataclasses.replace(task_spec_from_mdp(tid, fresh.mdp, group), feature_names=names)
        return eng.submit_task(s)

    d = fresh.mdp.n_features
    cases = [
        (submit('short', 'new', NAMES['small'][:-1]), f'12 feature_names for feature_dim={d}'),
        (submit('dup', 'new', ['bias'] * d), "duplicated: ['bias']"),
        (submit('other', 'small', NAMES['small'][::-1]),
         "differ from those of group 'small' (first difference at feature 0"),
        (submit('unknown', 'new', [f'x{i}' for i in range(d)]),
         '13 feature name(s) not in feature_vocabulary'),
    ]
    for sub, match in cases:
        assert not sub.accepted and sub.reason == 'invalid_task', sub
        assert match in sub.message, sub.message
    c = objectworld_tasks(1, size=4, n_outer=2, n_inner=1, n_demos=1, seed=8)[0]
    sub = eng.submit_task(dataclasses.replace(task_spec_from_mdp('late', c.mdp, 'anon'),
                                              feature_names=tuple(NAMES['small'][:10])))
    assert sub.reason == 'invalid_task' and 'which is unnamed' in sub.message
    assert eng.stats()['rejects']['invalid_task'] == 5
    assert submit('ok', 'small', NAMES['small']).accepted
    assert submit('ok2', 'small', ()).accepted                   # a later task may omit them


@pytest.mark.parametrize('over, match', [
    (dict(feature_vocabulary=''), "psi_prior='correspondence' needs feature_vocabulary"),
    (dict(psi_prior='initial'), "is used only with psi_prior='correspondence'"),
    (dict(feature_vocabulary='a b a'), r"distinct names; duplicated: \['a'\]"),
    (dict(latent_dim=3), 'more than latent_dim=3'),
    (dict(young_tasks=-1), 'young_tasks must be an integer >= 0'),
    (dict(psi_prior='near'), "psi_prior must be one of 'zero', 'initial', 'correspondence'"),
])
def test_engine_config_checks_the_correspondence_parameters(over, match):
    with pytest.raises(ValueError, match=match):
        config(**over)


def test_learner_keywords_and_learning_params():
    cfg = config(young_tasks=2, young_alternations=4, feature_vocabulary='a, b\tc  d')
    kw = learner_kwargs(cfg, 'crossdomain')
    assert kw['vocabulary'] == ('a', 'b', 'c', 'd') and kw['young_tasks'] == 2
    assert kw['young_alternations'] == 4 and kw['psi_prior'] == 'correspondence'
    assert {'feature_vocabulary', 'young_tasks', 'young_alternations'} <= set(
        cfg.learning_params())
    plain = EngineConfig(**{**PARAMS, 'latent_dim': 4, 'psi_prior': 'initial'})
    assert not {'feature_vocabulary', 'young_tasks', 'young_alternations'} & set(
        plain.learning_params())                  # knowledge bases saved before still resume


@pytest.mark.parametrize('snapshot_every', [1, 3, 100])
def test_resume_keeps_the_names_and_the_map(groups, tmp_path, snapshot_every):
    msgs = messages(groups, named_first_only=True)
    straight = LearnerEngine(config(young_tasks=2))
    run(straight, msgs)
    kb = str(tmp_path / 'kb')
    first = LearnerEngine(config(young_tasks=2, knowledge_base=kb), snapshot_every=snapshot_every)
    run(first, msgs[:len(msgs) - 4])
    first.close()
    resumed = LearnerEngine(config(young_tasks=2, knowledge_base=kb),
                            snapshot_every=snapshot_every)
    learner = resumed._model.learner
    for g in NAMES:
        assert learner.feature_names(g) == tuple(NAMES[g])
    run(resumed, msgs[len(msgs) - 4:])
    for r in straight.rewards():
        np.testing.assert_array_equal(resumed.reward(r.task_id).theta, r.theta)
    # a task spec with names survives the knowledge base; unnamed tasks stay unnamed
    assert resumed._s.tasks[groups[0][1].task_id].spec.feature_names == tuple(NAMES['small'])
    assert resumed._s.tasks[groups[1][1].task_id].spec.feature_names == ()
    # the group's names are still enforced after the restart
    fresh = objectworld_tasks(1, size=5, n_outer=2, n_inner=1, n_demos=1, seed=7)[0]
    s = dataclasses.replace(task_spec_from_mdp('x', fresh.mdp, 'small'),
                            feature_names=tuple(NAMES['small'][::-1]))
    assert resumed.submit_task(s).reason == 'invalid_task'


def test_unnamed_specs_digest_and_records_as_before(groups):
    g, t = groups[0]
    plain = spec(g, t, named=False)
    named = spec(g, t)
    assert b'feature_names' not in canonical_task_bytes(plain)
    assert b'feature_names' in canonical_task_bytes(named)
    assert 'feature_names' not in plain.scalars()
    assert json.loads(json.dumps(named.scalars()))['feature_names'] == NAMES['small']
    assert named != plain and plain.differences(named) == ['feature_names']
    # the message dict and back
    assert task_spec_from_msg(type('M', (), task_spec_to_dict(named))) == named
    with pytest.raises(ValueError, match='feature_names must be a sequence of str'):
        dataclasses.replace(plain, feature_names='abc')
