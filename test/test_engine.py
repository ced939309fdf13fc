"""Tests for elirl_ros.engine.LearnerEngine (ROS-free)."""

import json

import numpy as np
import pytest

from elirl_ros.engine import (
    REJECT_REASONS, DemoRecord, EngineConfig, KnowledgeBaseError, LearnerEngine, TaskSpec,
    UnknownTaskError,
)

S, A, D = 6, 2, 3


def needs_elirl():
    return pytest.importorskip('elirl_ros.core.elirl')


def make_spec(task_id, seed, *, group_id='', d=D, discount=0.9, horizon=0):
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 3
    P /= P.sum(axis=2, keepdims=True)
    s, a, s2 = np.nonzero(P)
    F = np.hstack([rng.normal(size=(S, d - 1)), np.ones((S, 1))])
    return TaskSpec(task_id=task_id, group_id=group_id, kind=0, num_states=S, num_actions=A,
                    feature_dim=d, features=F.reshape(-1), transition_rows=s * A + a,
                    transition_cols=s2, transition_probs=P[s, a, s2],
                    discount=discount, horizon=horizon)


def make_demo(task_id, seed, length=6):
    rng = np.random.default_rng(seed)
    return DemoRecord(task_id=task_id, states=rng.integers(0, S, length),
                      actions=rng.integers(0, A, length), stamp_ns=seed)


def stream(n_tasks=3, n_demos=2, revisit=True):
    """Build a message stream: descriptions interleaved with demos, plus a revisit."""
    msgs = []
    for t in range(n_tasks):
        msgs.append(make_spec(f't{t}', 100 + t))
        msgs += [make_demo(f't{t}', 1000 + 10 * t + i) for i in range(n_demos)]
    if revisit:
        msgs.append(make_demo('t0', 5000))  # more demonstrations of an earlier task
        msgs.append(make_demo('t1', 5001))
    return msgs


def feed(engine, msgs):
    """Feed messages by the engine's processing rule: one step after every message."""
    out = []
    for m in msgs:
        sub = engine.submit_task(m) if isinstance(m, TaskSpec) else engine.submit_demo(m)
        out.append(sub)
        engine.step()
    return out


def config(**kw):
    return EngineConfig(**{'k': 2, 'mu': 0.1, 'lam': 1e-2, **kw})


def thetas(engine):
    return {r.task_id: r.theta for r in engine.rewards()}


# --------------------------------------------------------------------------- validation

def test_config_validation():
    with pytest.raises(ValueError, match=r'k must be an integer >= 1; got k=0'):
        EngineConfig(k=0)
    with pytest.raises(ValueError, match=r'lam must be a finite number > 0; got lam=0'):
        EngineConfig(lam=0)
    with pytest.raises(ValueError, match=r'mu must be a finite number >= 0; got mu=-1'):
        EngineConfig(mu=-1)
    with pytest.raises(ValueError, match="hessian must be one of"):
        EngineConfig(hessian='bogus')
    with pytest.raises(ValueError, match=r"unknown config keys \['kk'\]"):
        EngineConfig.from_dict({'kk': 3})
    assert EngineConfig.from_dict({'k': 3}).k == 3
    assert EngineConfig.from_dict({'lam': '1e-2'}).lam == 0.01  # PyYAML reads 1e-2 as str
    with pytest.raises(ValueError, match="lam must be a finite number > 0; got lam='x'"):
        EngineConfig.from_dict({'lam': 'x'})


def test_bad_tasks_rejected_with_reasons():
    eng = LearnerEngine(config())
    good = make_spec('a', 1)
    assert eng.submit_task(good).status == 'accepted'
    cases = [
        (make_spec('', 2), 'empty_task_id', 'task_id must be non-empty'),
        (TaskSpec('c', kind=1, feature_dim=3, state_dim=2, action_dim=1), 'invalid_task',
         "unknown dynamics family ''"),
        (TaskSpec('c', kind=7), 'unsupported_kind', 'kind=7'),
        (TaskSpec(**{**_fields(make_spec('c', 3)), 'features': np.ones(5)}),
         'invalid_task', r'features must have num_states \* feature_dim = 6 \* 3 = 18'),
        (TaskSpec(**{**_fields(make_spec('c', 3)), 'features': np.full(18, np.nan)}),
         'invalid_task', 'features must be finite'),
        (TaskSpec(**{**_fields(make_spec('c', 3)), 'transition_probs':
                     make_spec('c', 3).transition_probs * 0.5}), 'invalid_task', 'sum'),
        (make_spec('c', 3, horizon=4), 'invalid_task', 'exactly one of discount'),
        (TaskSpec(**{**_fields(make_spec('c', 3)), 'transition_cols':
                     np.full(make_spec('c', 3).transition_cols.size, 99)}),
         'invalid_task', 'cols must lie in'),
        (TaskSpec(**{**_fields(make_spec('c', 3)), 'num_states': 0}), 'invalid_task',
         'must be >= 1'),
        (make_spec('c', 3, d=4), 'group_dim_mismatch', "group '' has feature_dim=3"),
        (make_spec('c', 3, d=4, group_id='g2'), 'feature_dim_mismatch',
         'shared basis L has 3 rows'),
        (make_spec('a', 9), 'conflicting_task', 'already described differently'),
    ]
    for spec, reason, match in cases:
        sub = eng.submit_task(spec)
        assert sub.status == 'rejected' and sub.reason == reason, (reason, sub)
        assert pytest.importorskip('re').search(match, sub.message), (match, sub.message)
    assert eng.submit_task(make_spec('a', 1)).status == 'duplicate'  # identical re-send
    st = eng.stats()
    assert st['tasks'] == 1
    assert st['rejected_total'] == len(cases)
    assert st['rejects']['invalid_task'] == 7
    assert st['rejects']['unsupported_kind'] == 1
    assert st['last_error'].startswith('conflicting_task:')
    assert set(st['rejects']) <= set(REJECT_REASONS)


def _fields(spec):
    import dataclasses
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}


def test_bad_demos_rejected_with_reasons():
    eng = LearnerEngine(config())
    eng.submit_task(make_spec('a', 1))
    cases = [
        (DemoRecord('', states=[0], actions=[0]), 'empty_task_id', 'non-empty'),
        (DemoRecord('a', kind=1, state_dim=1, action_dim=1, state_sequence=[0.0],
                    action_sequence=[0.0]), 'kind_mismatch', 'kind=1; its task has kind=0'),
        (DemoRecord('a', states=[0, 9], actions=[0, 1]), 'invalid_demo',
         r'states\[1\] = 9 is out of range; expected 0 <= state < 6'),
        (DemoRecord('a', states=[0, 1], actions=[0]), 'invalid_demo', 'equal lengths'),
        (DemoRecord('a', states=[], actions=[]), 'invalid_demo', 'empty'),
        (DemoRecord('a', states=[0], actions=[2]), 'invalid_demo', 'actions'),
    ]
    import re
    for demo, reason, match in cases:
        sub = eng.submit_demo(demo)
        assert (sub.status, sub.reason) == ('rejected', reason), sub
        assert re.search(match, sub.message), (match, sub.message)
    with pytest.raises(ValueError, match='states must hold integers'):
        DemoRecord('a', states=[0.5], actions=[0])
    assert eng.n_pending == 0
    assert eng.stats()['rejects'] == {'empty_task_id': 1, 'kind_mismatch': 1,
                                      'invalid_demo': 4}
    assert eng.step() == []


def test_rejections_lose_nothing_learned():
    needs_elirl()
    eng = LearnerEngine(config())
    feed(eng, stream(revisit=False))
    before = thetas(eng)
    version = eng.version
    feed(eng, [DemoRecord('t0', states=[99], actions=[0]), make_spec('t1', 12345),
               TaskSpec('t9', kind=1), DemoRecord('t2', kind=1)])
    after = thetas(eng)
    assert eng.version == version
    assert before.keys() == after.keys()
    for k in before:
        assert np.array_equal(before[k], after[k])


# --------------------------------------------------------------------------- buffering

def test_buffering_of_early_demos():
    needs_elirl()
    eng = LearnerEngine(config())
    demos = [make_demo('late', 10 + i) for i in range(3)]
    for d in demos:
        assert eng.submit_demo(d).status == 'buffered'
        assert eng.step() == []
    assert eng.stats()['demos_buffered'] == 3
    with pytest.raises(UnknownTaskError, match='buffered demonstrations but no description'):
        eng.reward('late')
    assert eng.submit_task(make_spec('late', 7)).status == 'accepted'
    assert eng.n_buffered == 0 and eng.n_pending == 3
    (update,) = eng.step()  # the three buffered demos coalesce into one fit
    assert update.task_id == 'late' and update.n_demos == 3 and update.version == 1
    # Same as describing first and sending all three before one step.
    eng2 = LearnerEngine(config())
    eng2.submit_task(make_spec('late', 7))
    for d in demos:
        eng2.submit_demo(d)
    (update2,) = eng2.step()
    assert np.array_equal(update.theta, update2.theta)


def test_buffer_overflow_drops_oldest():
    eng = LearnerEngine(config(max_buffered_demos=2))
    subs = [eng.submit_demo(make_demo('x', i)) for i in range(3)]
    assert [s.status for s in subs] == ['buffered'] * 3
    assert eng.n_buffered == 2
    assert eng.stats()['rejects'] == {'buffer_overflow': 1}
    assert 'dropped the oldest buffered demonstration' in eng.stats()['last_error']
    eng0 = LearnerEngine(config(max_buffered_demos=0))
    sub = eng0.submit_demo(make_demo('x', 0))
    assert (sub.status, sub.reason) == ('rejected', 'buffer_overflow')


# --------------------------------------------------------------------------- learning

def test_updates_and_queries():
    needs_elirl()
    eng = LearnerEngine(config())
    eng.submit_task(make_spec('a', 1))
    eng.submit_task(make_spec('b', 2))
    assert eng.step() == []
    with pytest.raises(UnknownTaskError, match="task 'a' has no reward estimate yet"):
        eng.reward('a')
    with pytest.raises(UnknownTaskError, match="task 'zzz' is unknown"):
        eng.reward('zzz')
    eng.submit_demo(make_demo('b', 1))
    eng.submit_demo(make_demo('a', 2))
    eng.submit_demo(make_demo('b', 3))
    updates = eng.step()
    assert [u.task_id for u in updates] == ['b', 'a']  # order of first pending arrival
    assert [u.n_demos for u in updates] == [2, 1]
    assert [u.version for u in updates] == [1, 2]
    r = eng.reward('a')
    F = eng.task_spec('a').features.reshape(S, D)
    np.testing.assert_allclose(r.state_rewards, F @ r.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.theta, eng.elirl.L @ r.s, rtol=0, atol=1e-12)
    assert r.theta.shape == (D,) and r.s.shape == (2,) and r.alpha.shape == (D,)
    assert [(t.task_id, t.n_demos, t.has_reward) for t in eng.list_tasks()] == \
        [('a', 1, True), ('b', 2, True)]
    st = eng.stats()
    assert st['fits'] == 2 and st['version'] == 2 and st['demos_accepted'] == 3
    kb = eng.knowledge_base()
    assert kb.task_ids == ('b', 'a') and kb.n_tasks_trained == 2 and kb.version == 2
    assert np.array_equal(kb.L, eng.elirl.L)
    assert np.array_equal(kb.codes[1], r.s)
    assert LearnerEngine(config()).knowledge_base().L.shape == (0, 0)
    eng.reoptimize()
    assert eng.version == 3


def test_revisit_refits_on_all_demos():
    needs_elirl()
    eng = LearnerEngine(config())
    msgs = stream(n_tasks=2, n_demos=1, revisit=False)
    feed(eng, msgs)
    n_tasks = eng.elirl.n_tasks
    feed(eng, [make_demo('t0', 77)])
    assert eng.reward('t0').n_demos == 2
    assert eng.elirl.n_tasks == n_tasks  # T does not grow on a revisit
    assert eng.list_tasks()[0].n_demos == 2


def test_revisit_of_latest_task_equals_single_batch():
    """Spec 2: a revisit of the most recent task gives what all demos at once give."""
    needs_elirl()
    cfg = config(warm_start=False)  # same alpha from the same start point
    a = LearnerEngine(cfg)
    feed(a, [make_spec('t0', 1), make_demo('t0', 1), make_spec('t1', 2), make_demo('t1', 2),
             make_demo('t1', 3)])
    b = LearnerEngine(cfg)
    b.submit_task(make_spec('t0', 1))
    b.submit_demo(make_demo('t0', 1))
    b.step()
    b.submit_task(make_spec('t1', 2))
    b.submit_demo(make_demo('t1', 2))
    b.submit_demo(make_demo('t1', 3))
    b.step()
    ta, tb = thetas(a), thetas(b)
    for k in ta:
        np.testing.assert_allclose(ta[k], tb[k], rtol=1e-9, atol=1e-9)


def test_determinism_bit_identical():
    needs_elirl()
    msgs = stream()
    e1, e2 = LearnerEngine(config()), LearnerEngine(config())
    feed(e1, msgs)
    feed(e2, msgs)
    t1, t2 = thetas(e1), thetas(e2)
    assert t1.keys() == t2.keys() == {'t0', 't1', 't2'}
    for k in t1:
        assert np.array_equal(t1[k], t2[k])
    assert np.array_equal(e1.elirl.L, e2.elirl.L)


class _FailingLearner:
    def __init__(self, inner, fail_on):
        self.inner, self.fail_on, self.calls = inner, fail_on, 0

    def fit(self, mdp, demos, init=None):
        self.calls += 1
        if self.calls == self.fail_on:
            from elirl_ros.core.base import FitError
            raise FitError('synthetic NaN in alpha')
        return self.inner.fit(mdp, demos, init=init)


def test_finite_horizon_task():
    needs_elirl()
    eng = LearnerEngine(config())
    assert eng.submit_task(make_spec('h', 1, discount=0.0, horizon=4)).status == 'accepted'
    sub = eng.submit_demo(make_demo('h', 2, length=5))
    assert sub.reason == 'invalid_demo' and 'longer than the horizon H=4' in sub.message
    eng.submit_demo(make_demo('h', 3, length=4))
    (u,) = eng.step()
    assert u.n_demos == 1 and np.all(np.isfinite(u.theta))


def test_fit_failure_is_counted_and_harmless():
    needs_elirl()
    from elirl_ros.core.maxent import MaxEntIRL
    eng = LearnerEngine(config(), base_learner=_FailingLearner(MaxEntIRL(), fail_on=2))
    feed(eng, [make_spec('a', 1), make_demo('a', 1)])
    before = eng.reward('a')
    feed(eng, [make_demo('a', 2)])  # this fit fails
    st = eng.stats()
    assert st['rejects'] == {'fit_failed': 1}
    assert 'synthetic NaN in alpha' in st['last_error']
    after = eng.reward('a')
    assert after.n_demos == 1 and np.array_equal(before.theta, after.theta)
    feed(eng, [make_demo('a', 3)])  # later demos still learn (the failed one is dropped)
    assert eng.reward('a').n_demos == 2


# --------------------------------------------------------------------------- persistence

def test_persistence_restart_is_bit_identical(tmp_path):
    needs_elirl()
    msgs = stream(n_tasks=3, n_demos=2, revisit=True)
    ref = LearnerEngine(config())
    feed(ref, msgs)
    kb = tmp_path / 'kb'
    cut = 5  # restart after t0 + t1's description; later t0 and t1 are revisited
    e1 = LearnerEngine(config(knowledge_base=str(kb)))
    feed(e1, msgs[:cut])
    v1 = e1.version
    del e1
    e2 = LearnerEngine(config(knowledge_base=str(kb)))
    assert e2.version == v1
    assert [t.task_id for t in e2.list_tasks()] == ['t0', 't1']
    feed(e2, msgs[cut:])
    assert e2.version == ref.version
    tr, t2 = thetas(ref), thetas(e2)
    assert tr.keys() == t2.keys()
    for k in tr:
        assert np.array_equal(tr[k], t2[k]), k
    assert np.array_equal(ref.elirl.L, e2.elirl.L)
    s_ref, s2 = ref.stats(), e2.stats()
    for key in ('tasks', 'demos_accepted', 'fits', 'version', 'rejects'):
        assert s_ref[key] == s2[key], key
    assert [tuple(t) for t in ref.list_tasks()] == [tuple(t) for t in e2.list_tasks()]
    # Only the newest generation is kept.
    names = sorted(p.name for p in kb.iterdir())
    assert len([n for n in names if n.startswith('engine-')]) == 1
    assert 'MANIFEST.json' in names


def test_persistence_keeps_buffered_demos(tmp_path):
    needs_elirl()
    kb = str(tmp_path / 'kb')
    e1 = LearnerEngine(config(knowledge_base=kb))
    feed(e1, [make_demo('late', 1), make_demo('late', 2)])
    e2 = LearnerEngine(config(knowledge_base=kb))
    assert e2.n_buffered == 2
    feed(e2, [make_spec('late', 3)])
    assert e2.reward('late').n_demos == 2


def test_knowledge_base_errors(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    feed(eng, [make_spec('a', 1), make_demo('a', 1)])
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['k'\]"):
        LearnerEngine(config(knowledge_base=str(kb), k=3))
    manifest = json.loads((kb / 'MANIFEST.json').read_text())
    engine_file = kb / manifest['files']['engine']
    data = bytearray(engine_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    engine_file.write_bytes(bytes(data))
    with pytest.raises(KnowledgeBaseError, match='does not match its SHA-256'):
        LearnerEngine(config(knowledge_base=str(kb)))
    engine_file.unlink()
    with pytest.raises(KnowledgeBaseError, match='is missing'):
        LearnerEngine(config(knowledge_base=str(kb)))
    (kb / 'MANIFEST.json').write_text('{"format": "other"}')
    with pytest.raises(KnowledgeBaseError, match="expected 'elirl_ros.engine/1'"):
        LearnerEngine(config(knowledge_base=str(kb)))


def test_crash_during_save_keeps_previous_generation(tmp_path, monkeypatch):
    needs_elirl()
    import elirl_ros.engine.store as engine_mod
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    feed(eng, [make_spec('a', 1), make_demo('a', 1)])
    saved = eng.reward('a').theta
    real = engine_mod._atomic_write

    def crash(path, data):
        if path.name == 'MANIFEST.json':
            raise OSError('disk full (simulated)')
        real(path, data)

    monkeypatch.setattr(engine_mod, '_atomic_write', crash)
    eng.submit_demo(make_demo('a', 2))
    # A failed save does not raise from step: the update is returned and kept in memory.
    updates = eng.step()
    assert [u.task_id for u in updates] == ['a'] and eng.reward('a').n_demos == 2
    assert 'simulated' in eng.save_error and eng.unsaved and eng.save_failures == 1
    monkeypatch.setattr(engine_mod, '_atomic_write', real)
    back = LearnerEngine(config(knowledge_base=str(kb)))
    assert back.reward('a').n_demos == 1
    assert np.array_equal(back.reward('a').theta, saved)
    # The failed save is retried by the next step of the original engine.
    assert eng.step() == []
    assert eng.save_error is None and not eng.unsaved
    again = LearnerEngine(config(knowledge_base=str(kb)))
    assert again.reward('a').n_demos == 2


# --------------------------------------------------------------------------- offline path

def test_offline_bag_learning_matches_live_rule(tmp_path):
    """learn_from_bag (bag -> CDR -> convert -> engine) == feeding the records directly."""
    needs_elirl()
    from elirl_ros.bag.__main__ import learn_from_bag, main
    from elirl_ros.bag.mcap_io import BagWriter
    from elirl_ros.convert import demo_to_dict, task_spec_to_dict
    msgs = stream() + [DemoRecord('t0', states=[99], actions=[0])]  # one bad demo too
    path = tmp_path / 'stream.mcap'
    with BagWriter(path) as w:
        w.add_topic('/elirl/tasks', 'elirl_msgs/msg/TaskDescription')
        w.add_topic('/elirl/demonstrations', 'elirl_msgs/msg/Demonstration')
        for i, m in enumerate(msgs):
            if isinstance(m, TaskSpec):
                w.write_message('/elirl/tasks', task_spec_to_dict(m), 1000 + i)
            else:
                w.write_message('/elirl/demonstrations', demo_to_dict(m), 1000 + i)
    direct = LearnerEngine(config())
    feed(direct, msgs)
    offline, counts = learn_from_bag(str(path), config())
    assert counts == {'tasks': 3, 'demos': len(msgs) - 3, 'skipped': 0}
    td, to = thetas(direct), thetas(offline)
    assert td.keys() == to.keys()
    for k in td:
        assert np.array_equal(td[k], to[k])
    assert offline.stats()['rejects'] == {'invalid_demo': 1}
    # The CLI writes the same thetas as JSON and refuses to overwrite.
    cfg = tmp_path / 'cfg.yaml'
    cfg.write_text('learner:\n  ros__parameters:\n    k: 2\n    mu: 0.1\n    lam: 0.01\n'
                   '    demo_topic: /elirl/demonstrations\n')
    out = tmp_path / 'rewards.json'
    assert main(['learn', str(path), '--config', str(cfg), '--out', str(out)]) == 0
    doc = json.loads(out.read_text())
    got = {t['task_id']: np.array(t['theta']) for t in doc['tasks']}
    for k in td:
        assert np.array_equal(got[k], td[k])
    assert main(['learn', str(path), '--out', str(out)]) == 2
    kb = tmp_path / 'kb'
    assert main(['learn', str(path), '--knowledge-base', str(kb)]) == 0
    resumed = LearnerEngine(EngineConfig(knowledge_base=str(kb)))
    assert resumed.version == LearnerEngine(EngineConfig()).version + direct.version
    assert main(['learn', str(path), '--knowledge-base', str(kb)]) == 2
    assert main(['info', str(path)]) == 0
    assert main(['learn', str(tmp_path / 'missing.mcap')]) == 1
