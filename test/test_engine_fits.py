"""Tests for fits made elsewhere: elirl_ros.engine.fits / fitter and LearnerEngine.submit_fit."""

import dataclasses
import re

import numpy as np
import pytest

from elirl_ros.engine import EngineConfig, LearnerEngine, TaskSpec
from elirl_ros.engine.fits import (
    FitRecord, base_learner_name, canonical_task_bytes, check_fit, task_digest,
)
from elirl_ros.engine.fitter import FitPool, TaskFitter

from test_engine import config, feed, make_demo, make_spec, stream, thetas


def fits_of(msgs, cfg):
    """Run a TaskFitter over a stream (one step per message): descriptions and fits, in order."""
    fitter = TaskFitter(cfg, fitter_id='/robot1/elirl_fitter')
    out = []
    for m in msgs:
        if isinstance(m, TaskSpec):
            fitter.submit_task(m)
            out.append(m)
        else:
            fitter.submit_demo(m)
        out += fitter.step()
    return out, fitter


def feed_fits(engine, msgs):
    subs = []
    for m in msgs:
        subs.append(engine.submit_task(m) if isinstance(m, TaskSpec) else engine.submit_fit(m))
        engine.step()
    return subs


def assert_same_rewards(a, b):
    ra, rb = a.rewards(), b.rewards()
    assert [r.task_id for r in ra] == [r.task_id for r in rb]
    for x, y in zip(ra, rb):
        for field in ('theta', 's', 'alpha', 'state_rewards'):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field))
        assert (x.n_demos, x.version, x.converged, x.nll) == \
            (y.n_demos, y.version, y.converged, y.nll)
    np.testing.assert_array_equal(a.knowledge_base().L, b.knowledge_base().L)


# --------------------------------------------------------------------------- digest

def test_task_digest_is_the_spec_identity():
    a, b = make_spec('t0', 1), make_spec('t0', 1)
    assert canonical_task_bytes(a) == canonical_task_bytes(b)
    assert task_digest(a) == task_digest(b) and len(task_digest(a)) == 64
    for change in ({'discount': 0.95}, {'group_id': 'g'}, {'task_id': 't1'},
                   {'features': a.features + 1e-12}):
        assert task_digest(dataclasses.replace(a, **change)) != task_digest(a), change
    # the definition is pinned: a change of the canonical bytes breaks every fitter
    tiny = TaskSpec(task_id='x', num_states=1, num_actions=1, feature_dim=1, features=[1.0],
                    transition_rows=[0], transition_cols=[0], transition_probs=[1.0],
                    discount=0.5)
    assert task_digest(tiny) == PINNED_TINY_DIGEST
    with pytest.raises(ValueError, match='spec must be a TaskSpec; got dict'):
        task_digest({})


PINNED_TINY_DIGEST = '8335bc308706e791768abe5bc7009ba1c0860d04bc792108e03b4b00afa5a5e1'


def test_base_learner_name():
    from elirl_ros.engine.kinds import find_kind
    kind = find_kind(0)
    assert base_learner_name(kind, EngineConfig()) == 'MaxEntIRL(hessian=covariance)'
    assert base_learner_name(kind, EngineConfig(hessian='exact')) == 'MaxEntIRL(hessian=exact)'


# --------------------------------------------------------------------------- equality

def test_learning_from_fits_equals_learning_from_demos_bit_for_bit():
    cfg = config()
    msgs = stream(n_tasks=3, n_demos=2)
    fit_msgs, fitter = fits_of(msgs, cfg)
    assert fitter.stats()['fits'] == 8 and not fitter.stats()['rejects']
    fit = next(m for m in fit_msgs if isinstance(m, FitRecord))
    assert fit.fitter_id == '/robot1/elirl_fitter'
    assert fit.base_learner == 'MaxEntIRL(hessian=covariance)'
    local, remote = LearnerEngine(cfg), LearnerEngine(cfg)
    feed(local, msgs)
    subs = feed_fits(remote, fit_msgs)
    assert all(s.accepted for s in subs)
    assert_same_rewards(local, remote)
    st = remote.stats()
    assert st['fits_accepted'] == 8 and st['fits'] == 0 and st['rejected_total'] == 0


def test_fits_are_never_coalesced():
    """Two fits of one task in one step are two ELIRL updates: batching does not matter."""
    cfg = config()
    fit_msgs, _ = fits_of(stream(n_tasks=3, n_demos=2), cfg)
    one, batched = LearnerEngine(cfg), LearnerEngine(cfg)
    feed_fits(one, fit_msgs)
    for m in fit_msgs:
        one_sub = batched.submit_task(m) if isinstance(m, TaskSpec) else batched.submit_fit(m)
        assert one_sub.accepted
    batched.step()
    assert_same_rewards(one, batched)


def test_fit_before_its_description_is_held_and_survives_a_restart(tmp_path):
    cfg = config()
    fit_msgs, _ = fits_of(stream(n_tasks=2, n_demos=2, revisit=False), cfg)
    specs = [m for m in fit_msgs if isinstance(m, TaskSpec)]
    fits = [m for m in fit_msgs if isinstance(m, FitRecord)]
    ref = LearnerEngine(cfg)
    feed_fits(ref, [specs[0], *fits[:2], specs[1], fits[2], fits[3]])
    kb = str(tmp_path / 'kb')
    eng = LearnerEngine(dataclasses.replace(cfg, knowledge_base=kb))
    feed_fits(eng, [specs[0], *fits[:2], fits[2]])
    assert eng.submit_fit(fits[3]).status == 'buffered'
    eng.step()
    assert eng.stats()['fits_buffered'] == 2
    eng = LearnerEngine(dataclasses.replace(cfg, knowledge_base=kb))   # restart
    assert eng.stats()['fits_buffered'] == 2
    feed_fits(eng, [specs[1]])
    assert_same_rewards(ref, eng)
    # the task's source is persisted too
    sub = eng.submit_demo(make_demo('t0', 7))
    assert (sub.status, sub.reason) == ('rejected', 'source_conflict')


# --------------------------------------------------------------------------- checks

def _one_fit(cfg=None):
    cfg = cfg or config()
    msgs = [make_spec('t0', 100), make_demo('t0', 1), make_demo('t0', 2)]
    out, _ = fits_of(msgs, cfg)
    return out[0], [m for m in out if isinstance(m, FitRecord)][-1]


def _bad_fits(fit, spec):
    d = spec.feature_dim
    H = fit.hessian.reshape(d, d)
    asym = H.copy()
    asym[0, 1] += 1e-3
    neg = H - 2 * np.eye(d) * max(1.0, np.abs(H).max())
    nan_alpha = fit.alpha.copy()
    nan_alpha[0] = np.nan
    inf_h = fit.hessian.copy()
    inf_h[0] = np.inf
    r = dataclasses.replace
    return [
        (r(fit, task_digest='0' * 64), 'digest_mismatch', 'digest'),
        (r(fit, task_digest=task_digest(r(spec, discount=0.8))), 'digest_mismatch', 'digest'),
        (r(fit, base_learner='MaxEntIRL(hessian=exact)'), 'base_learner_mismatch',
         r'MaxEntIRL\(hessian=exact\)'),
        (r(fit, group_id='other'), 'invalid_fit', "group_id='other'"),
        (r(fit, alpha=fit.alpha[:-1]), 'invalid_fit', 'alpha must have length feature_dim'),
        (r(fit, hessian=fit.hessian[:-1]), 'invalid_fit', 'hessian must have feature_dim'),
        (r(fit, n_demos=0), 'invalid_fit', 'num_demonstrations must be >= 1'),
        (r(fit, alpha=nan_alpha), 'invalid_fit', 'alpha must be finite'),
        (r(fit, hessian=inf_h), 'invalid_fit', 'hessian must be finite'),
        (r(fit, hessian=asym.reshape(-1)), 'invalid_fit', 'must be symmetric'),
        (r(fit, hessian=neg.reshape(-1)), 'invalid_fit', 'positive semi-definite'),
    ]


def _engine_holding_the_task(cfg):
    """Return an engine holding _one_fit's task (described, no fit yet), that task and the fit."""
    spec, fit = _one_fit(cfg)
    eng = LearnerEngine(cfg)
    eng.submit_task(spec)
    eng.step()
    return eng, spec, fit


def test_bad_fits_are_rejected_with_their_reason_and_change_nothing():
    cfg = config()
    eng, spec, fit = _engine_holding_the_task(cfg)
    for bad, reason, text in _bad_fits(fit, spec):
        with pytest.raises(Exception, match=text):
            check_fit(bad, spec, task_digest(spec), 'MaxEntIRL(hessian=covariance)')
        sub = eng.submit_fit(bad)
        assert (sub.status, sub.reason) == ('rejected', reason), (reason, sub.message)
        assert re.search(text, sub.message), sub.message
        assert eng.step() == []
    st = eng.stats()
    assert st['fits_accepted'] == 0 and st['version'] == 0
    assert st['rejects'] == {'digest_mismatch': 2, 'base_learner_mismatch': 1, 'invalid_fit': 8}
    assert eng.submit_fit(fit).accepted and len(eng.step()) == 1


def test_one_source_per_task():
    cfg = config()
    spec, fit = _one_fit(cfg)
    eng = LearnerEngine(cfg)
    feed(eng, [spec, make_demo('t0', 1)])
    sub = eng.submit_fit(fit)
    assert (sub.status, sub.reason) == ('rejected', 'source_conflict')
    eng2 = LearnerEngine(cfg)
    feed_fits(eng2, [spec, fit])
    sub = eng2.submit_demo(make_demo('t0', 3))
    assert (sub.status, sub.reason) == ('rejected', 'source_conflict')
    assert 'one source per task' in sub.message


def test_submit_fit_type_error():
    with pytest.raises(TypeError, match='fit must be a FitRecord; got dict'):
        LearnerEngine(config()).submit_fit({})


# --------------------------------------------------------------------------- workers

def test_fit_workers_validation():
    with pytest.raises(ValueError, match=r'fit_workers must be an integer >= 1; got '
                                         r'fit_workers=0'):
        LearnerEngine(config(), fit_workers=0)
    with pytest.raises(ValueError, match='fit_workers must be an integer'):
        FitPool(1.5)


def _burst(engine, msgs):
    """Submit every message, then one step (a burst the worker takes at once)."""
    for m in msgs:
        engine.submit_task(m) if isinstance(m, TaskSpec) else engine.submit_demo(m)
    return engine.step()


@pytest.mark.slow
def test_rewards_bit_identical_for_1_2_4_fit_workers():
    cfg = config()
    first = [m for t in range(5) for m in (make_spec(f't{t}', 100 + t),
                                           make_demo(f't{t}', 10 * t), make_demo(f't{t}', 1))]
    second = [make_demo(f't{t}', 50 + t) for t in (3, 0, 4)]
    results = {}
    for workers in (1, 2, 4):
        eng = LearnerEngine(cfg, fit_workers=workers)
        try:
            order = [u.task_id for u in _burst(eng, first)]
            order += [u.task_id for u in _burst(eng, second)]
        finally:
            eng.close()
        results[workers] = (eng, order)
    assert results[1][1] == ['t0', 't1', 't2', 't3', 't4', 't3', 't0', 't4']
    for workers in (2, 4):
        assert results[workers][1] == results[1][1]
        assert_same_rewards(results[1][0], results[workers][0])
    assert thetas(results[1][0]).keys() == {'t0', 't1', 't2', 't3', 't4'}


def test_a_failed_fit_in_a_worker_is_counted_and_others_still_learn():
    class Boom:
        def fit(self, task, demos, init=None):
            raise ValueError('boom')

    eng = LearnerEngine(EngineConfig(k=2), base_learner=Boom())
    feed(eng, [make_spec('t0', 1), make_demo('t0', 1)])
    st = eng.stats()
    assert st['rejects'] == {'fit_failed': 1} and 'boom' in st['last_error']


# --------------------------------------------------------------------------- bags

def _demo_bag(path, msgs):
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


def test_bag_of_fits_round_trip_and_offline_learning_equals_demos(tmp_path):
    from elirl_ros.bag.mcap_io import BagReader
    from elirl_ros.convert import fit_from_msg
    from elirl_ros.offline.fit import fit_bag
    from elirl_ros.offline.learn import learn_from_bag
    cfg = config()
    msgs = stream(n_tasks=3, n_demos=2)
    _demo_bag(tmp_path / 'demos.mcap', msgs)
    counts = fit_bag(str(tmp_path / 'demos.mcap'), str(tmp_path / 'fits.mcap'), cfg,
                     fitter_id='robot1', namespace='/robot1')
    assert counts == {'tasks': 3, 'demos': 8, 'fits': 8, 'rejects': {}}
    # round trip: every fit in the bag equals the fitter's record, bit for bit
    expected = [m for m in fits_of(msgs, cfg)[0] if isinstance(m, FitRecord)]
    with BagReader(tmp_path / 'fits.mcap') as r:
        assert {t: i.type_name for t, i in r.topics.items()} == {
            '/robot1/tasks': 'elirl_msgs/msg/TaskDescription',
            '/robot1/task_fits': 'elirl_msgs/msg/TaskFit'}
        got = [fit_from_msg(msg) for m, msg in r.read_messages(['/robot1/task_fits'])]
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert a == dataclasses.replace(b, fitter_id='robot1')
    from_fits, c = learn_from_bag(str(tmp_path / 'fits.mcap'), cfg)
    assert c == {'tasks': 3, 'demos': 0, 'fits': 8, 'skipped': 0}
    from_demos, _ = learn_from_bag(str(tmp_path / 'demos.mcap'), cfg)
    assert_same_rewards(from_demos, from_fits)


# --------------------------------------------------------------------------- continuous

@pytest.mark.slow
def test_continuous_fits_equal_continuous_demos_and_log_resume(tmp_path):
    """AME-IRL fits from a fitter (and 2 fit workers, and the update log) == local demos."""
    from elirl_ros.convert import demo_from_continuous, task_spec_from_continuous
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    tasks, _ = navigation_tasks(2, NavigationConfig(grid=3, horizon=12, n_demos=2, k=3,
                                                    noise=0.1), seed=0)
    cfg = EngineConfig(k=3, mu=0.1, lam=0.1)
    msgs = []
    for t in tasks:
        msgs.append(task_spec_from_continuous(t.task_id, t.task))
        msgs += [demo_from_continuous(t.task_id, xs, us) for xs, us in t.demos]
    local = LearnerEngine(cfg)
    feed(local, msgs)
    fit_msgs, fitter = fits_of(msgs, cfg)
    assert fitter.stats()['fits'] == 4
    assert all(f.base_learner.startswith('AMEIRL(') for f in fit_msgs
               if isinstance(f, FitRecord))
    kb = str(tmp_path / 'kb')
    remote = LearnerEngine(dataclasses.replace(cfg, knowledge_base=kb), snapshot_every=100)
    feed_fits(remote, fit_msgs)
    assert_same_rewards(local, remote)
    resumed = LearnerEngine(dataclasses.replace(cfg, knowledge_base=kb), snapshot_every=100)
    assert_same_rewards(local, resumed)
    workers = LearnerEngine(cfg, fit_workers=2)
    try:
        feed(workers, msgs)
    finally:
        workers.close()
    assert_same_rewards(local, workers)


def test_rejected_fits_are_reported_as_fits_with_their_stamp():
    """Every reject of a received fit is a Rejection with source 'fit' and the fit's stamp."""
    cfg = config()
    r = dataclasses.replace
    eng, spec, fit = _engine_holding_the_task(r(cfg, max_buffered_demos=1))
    eng.take_rejections()
    eng.submit_fit(r(fit, task_digest='0' * 64, stamp_ns=101))        # digest_mismatch
    eng.submit_fit(r(fit, task_id='', stamp_ns=102))                   # empty_task_id
    eng.submit_fit(r(fit, task_id='later', stamp_ns=103))              # held
    eng.submit_fit(r(fit, task_id='later', stamp_ns=104))              # pushes 103 out
    got = eng.take_rejections()
    assert [(g.source, g.task_id, g.reason, g.stamp_ns) for g in got] == [
        ('fit', 't0', 'digest_mismatch', 101), ('fit', '', 'empty_task_id', 102),
        ('fit', 'later', 'buffer_overflow', 103)]
    eng2 = LearnerEngine(cfg)
    feed(eng2, [spec, make_demo('t0', 1)])
    eng2.take_rejections()
    eng2.submit_fit(r(fit, stamp_ns=105))                              # source_conflict
    assert [(g.source, g.reason, g.stamp_ns) for g in eng2.take_rejections()] == [
        ('fit', 'source_conflict', 105)]


def test_a_received_fit_whose_update_fails_is_reported_as_a_fit():
    eng, _, fit = _engine_holding_the_task(config())
    assert eng.submit_fit(dataclasses.replace(fit, stamp_ns=7)).accepted
    eng.take_rejections()

    def boom(*args, **kwargs):
        raise np.linalg.LinAlgError('singular')

    eng._update = boom   # the ELIRL update of this fit fails
    assert eng.step() == []
    got = eng.take_rejections()
    assert [(g.source, g.task_id, g.reason, g.stamp_ns) for g in got] == [
        ('fit', 't0', 'fit_failed', 7)]
    assert 'LinAlgError: singular' in got[0].message


def test_a_repeated_or_older_fit_is_refused_as_stale_and_changes_nothing(tmp_path):
    """Exactly once: a fit on no more demonstrations than the task's (applied or queued) one."""
    cfg = config()
    msgs = [make_spec('t0', 100), make_demo('t0', 1), make_demo('t0', 2), make_demo('t0', 3)]
    out, _ = fits_of(msgs, cfg)
    spec = out[0]
    f1, f2, f3 = [m for m in out if isinstance(m, FitRecord)]
    assert (f1.n_demos, f2.n_demos, f3.n_demos) == (1, 2, 3)
    eng = LearnerEngine(dataclasses.replace(cfg, knowledge_base=tmp_path / 'kb'))
    feed_fits(eng, [spec, f1, f2])
    before = eng.rewards()
    for repeat in (f2, f1, dataclasses.replace(f2, stamp_ns=99)):
        sub = eng.submit_fit(repeat)
        assert (sub.status, sub.reason) == ('rejected', 'stale_fit'), sub
        assert 'rests on' in sub.message and 'already has a fit of this task on 2' in sub.message
    assert eng.step() == []
    assert_same_rewards_dict(before, eng.rewards())
    got = eng.take_rejections()
    assert [(g.source, g.reason) for g in got][-3:] == [('fit', 'stale_fit')] * 3
    # a queued fit counts too: f3 twice in one step is applied once
    assert eng.submit_fit(f3).accepted
    assert eng.submit_fit(f3).reason == 'stale_fit'
    assert len(eng.step()) == 1
    eng.close()
    # the rule survives a restart (n_demos of the applied fit is persisted)
    again = LearnerEngine(dataclasses.replace(cfg, knowledge_base=tmp_path / 'kb'))
    assert again.submit_fit(f3).reason == 'stale_fit'
    again.close()


def assert_same_rewards_dict(a, b):
    assert [r.task_id for r in a] == [r.task_id for r in b]
    for ra, rb in zip(a, b):
        assert np.array_equal(ra.theta, rb.theta), ra.task_id


@pytest.mark.parametrize('seed', range(4))
def test_the_psd_check_decides_as_the_smallest_eigenvalue_does(seed):
    """
    The fit check's Cholesky certificate accepts and refuses as ``eigvalsh`` would.

    Hessians with one eigenvalue set to a multiple of the threshold
    ``-PSD_RTOL max(1, max|w|)`` (d = 6, so the fit's own task): clearly above it
    accepted, clearly below it refused with the eigenvalue in the message; a
    rank-deficient PSD Hessian (zeros at rounding level) accepted.
    """
    from elirl_ros.engine.fits import PSD_RTOL
    spec, fit = _one_fit()
    d = spec.feature_dim
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    scale = 10.0 ** rng.uniform(-2, 4)
    for factor, ok in ((0.0, True), (0.5, True), (0.9, True), (1.1, False), (10.0, False)):
        w = scale * rng.uniform(0.1, 1.0, d)
        w[0] = -factor * PSD_RTOL * max(1.0, float(np.max(np.abs(w[1:]))))
        H = (Q * w) @ Q.T
        H = 0.5 * (H + H.T)
        bad = dataclasses.replace(fit, hessian=H.reshape(-1))
        if ok:
            check_fit(bad, spec, task_digest(spec), 'MaxEntIRL(hessian=covariance)')
        else:
            with pytest.raises(Exception, match='positive semi-definite; its smallest '
                                                'eigenvalue is -'):
                check_fit(bad, spec, task_digest(spec), 'MaxEntIRL(hessian=covariance)')
    B = rng.standard_normal((d, 2))
    low_rank = dataclasses.replace(fit, hessian=(B @ B.T).reshape(-1))
    check_fit(low_rank, spec, task_digest(spec), 'MaxEntIRL(hessian=covariance)')
