"""
The engine's configuration selection (``select_configuration``, issue 25 item 2; ROS-free).

The engine with selection on serves exactly what a direct
:class:`~elirl_ros.core.selection.PrequentialSelector` run over the same fits and folds
serves (same machine: equal floats); off, nothing changes; a knowledge base resumes with
the same candidates, scores and totals from a snapshot and from the update log; the
refusals; the offline bag learner with the keys in its ``--config`` file.
"""

import json

import numpy as np
import pytest

from elirl_ros.engine import EngineConfig, KnowledgeBaseError, LearnerEngine
from elirl_ros.engine.records import DemoRecord

from test_engine import config, feed, stream, thetas
from test_engine_encoding import write_bag

pytest.importorskip('elirl_ros.core.elirl')

#: a grid of two paper configurations and a shared support (small: the tasks have d = 10)
GRID = 'paper; k3: k=3 mu=0.1 lam=0.01; sup: k=3 mu=0.1 lam=0.01 rho=1 support=4'
#: the same without a shared support: fits made elsewhere are accepted
PAPER_GRID = 'paper; k3: k=3 mu=0.1 lam=0.01'


def objectworld_messages(n_tasks=5, n_demos=2, seed=0, prefix='ow'):
    """Return ``[(TaskSpec, [DemoRecord, ...]), ...]`` of small Objectworld tasks."""
    from elirl_ros.convert import task_spec_from_mdp
    from elirl_ros.domains.objectworld import objectworld_task
    out = []
    for i in range(n_tasks):
        task = objectworld_task(f'{prefix}{i}', seed + i, size=6, n_outer=3, n_inner=2,
                                n_demos=n_demos, demo_len=8)
        demos = [DemoRecord(task_id=task.task_id, states=s, actions=a) for s, a in task.demos]
        out.append((task_spec_from_mdp(task.task_id, task.mdp), demos))
    return out


def feed_batched(engine, tasks):
    """Describe each task and send all its demonstrations, then step (one update a task)."""
    for spec, demos in tasks:
        assert engine.submit_task(spec).status == 'accepted'
        for d in demos:
            assert engine.submit_demo(d).status == 'accepted'
        engine.step()


def direct_selection(tasks, cfg):
    """
    Run the engine's rule written out with the core: fits, folds, PrequentialSelector.

    Returns the selector, every task's served theta and the task data.
    """
    from elirl_ros.core.lifelong import TaskData
    from elirl_ros.core.lifelong.selecting import parse_grid
    from elirl_ros.core.selection import OWN, PrequentialSelector, held_out_folds
    from elirl_ros.engine.fitter import fit_task
    from elirl_ros.engine.kinds import find_kind
    settings = parse_grid(cfg.selection_grid)
    selector = PrequentialSelector({s.name: s.candidate(cfg.seed) for s in settings},
                                   fallback=False)
    data = {}
    for spec, records in tasks:
        kind = find_kind(spec.kind)
        mdp = kind.build_model(spec)
        base = kind.make_learner(cfg)
        demos = [kind.validate_demo(mdp, r) for r in records]
        fit = fit_task(spec.kind, mdp, demos, None, cfg)
        data[spec.task_id] = TaskData(task=mdp, demos=demos, base_learner=base)
        selector.observe(spec.task_id, fit, data[spec.task_id],
                         held_out_folds(base, mdp, demos))
    served = selector.serving
    theta = {}
    for tid, d in data.items():
        if served == OWN:
            theta[tid] = selector.theta(tid)
        else:
            theta[tid] = selector.candidates[served].model.theta(tid, d)
    return selector, theta, data


@pytest.fixture(scope='module')
def ow_tasks():
    return objectworld_messages()


# ------------------------------------------------------------------------- configuration

def test_config_refusals_and_learning_params():
    assert 'select_configuration' not in EngineConfig().learning_params()
    assert 'selection_grid' not in EngineConfig().learning_params()
    lp = EngineConfig(select_configuration=True).learning_params()
    assert (lp['select_configuration'], lp['selection_grid']) == (True, '')
    assert EngineConfig(select_configuration=True, selection_grid=GRID).learning_params()[
        'selection_grid'] == GRID
    for kw, match in [
            (dict(cross_domain=True), 'select_configuration must be false'),
            (dict(encoding='direct'), "encoding must be 'paper', got encoding='direct'"),
            (dict(rho=0.5), 'rho must be 0, got rho=0.5'),
            (dict(support_size=4), 'support_size must be 0, got support_size=4'),
            (dict(selection_grid='nope'), "'nope' is not a configuration of the default grid"),
            (dict(selection_grid='a: k=0'), 'k must be >= 1'),
            (dict(selection_grid='a: k=2.5'), 'k must be an integer'),
            (dict(selection_grid='a: lam=0'), 'lam > 0'),
            (dict(selection_grid='a: gamma=1'), "'gamma=1' is not key=value"),
            (dict(selection_grid='single-task: k=2'), 'reserved for single-task fits'),
            (dict(selection_grid='paper; paper'), r"more than once: \['paper'\]"),
            (dict(selection_grid=' ; '), 'names no configuration')]:
        with pytest.raises(ValueError, match=match):
            EngineConfig(select_configuration=True, **kw)
    with pytest.raises(ValueError, match='selection_grid is used only with '
                                         'select_configuration=True'):
        EngineConfig(selection_grid='paper')
    # from a YAML mapping, as the offline learner reads it
    cfg = EngineConfig.from_dict({'select_configuration': True, 'selection_grid': GRID})
    assert cfg.select_configuration and cfg.selection_grid == GRID


def test_parse_grid_names_and_settings():
    from elirl_ros.core.lifelong.selecting import grid_text, parse_grid
    from elirl_ros.core.selection import DEFAULT_GRID, Setting
    assert parse_grid('') == parse_grid(None) == DEFAULT_GRID
    got = parse_grid(GRID)
    assert got == (DEFAULT_GRID[0], Setting('k3', 3, 0.1, 0.01),
                   Setting('sup', 3, 0.1, 0.01, 1.0, 4))
    assert parse_grid('w: k=7, mu=0.5') == (Setting('w', 7, 0.5, 0.01),)   # others as paper's
    assert parse_grid(grid_text(DEFAULT_GRID)) == DEFAULT_GRID


def test_continuous_tasks_are_refused_with_a_reason():
    """A task that is not a TabularMDP fails its update with the reason; nothing is learned."""
    from elirl_ros.convert import demo_from_continuous, task_spec_from_continuous
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    tasks, _ = navigation_tasks(1, NavigationConfig(grid=3, horizon=12, n_demos=1, k=3,
                                                    noise=0.1), seed=0)
    task = tasks[0]
    assert engine.submit_task(task_spec_from_continuous(task.task_id, task.task)).accepted
    states, actions = task.demos[0]
    assert engine.submit_demo(demo_from_continuous(task.task_id, states, actions)).accepted
    assert engine.step() == []
    stats = engine.stats()
    assert stats['rejects'] == {'fit_failed': 1}
    assert 'discrete task (TabularMDP)' in stats['last_error']
    assert stats['selection']['scored'] == 0
    assert engine.elirl is None or engine.elirl.n_tasks == 0


# ------------------------------------------------------------------------- what is served

@pytest.mark.parametrize('grid', ['', GRID], ids=['default-grid', 'small-grid'])
def test_engine_serves_what_a_direct_selector_serves(ow_tasks, grid):
    cfg = config(select_configuration=True, selection_grid=grid)
    engine = LearnerEngine(cfg)
    feed_batched(engine, ow_tasks)
    selector, want, _ = direct_selection(ow_tasks, cfg)
    sel = engine.stats()['selection']
    assert sel['totals'] == selector.totals                       # equal floats
    assert sel['serving'] == selector.serving
    assert sel['scored'] == len(ow_tasks) and sel['unscored'] == sel['revisits'] == 0
    assert engine.elirl.selector.task_scores == selector.task_scores
    for r in engine.rewards():
        assert r.configuration == selector.serving
        assert np.array_equal(r.theta, want[r.task_id]), r.task_id
    # the knowledge_base state is the served configuration's basis and codes
    kb = engine.knowledge_base()
    served = engine.elirl.candidates.get(selector.serving)
    if served is not None:
        assert np.array_equal(kb.L, served.model.L)
        for tid, code in zip(kb.task_ids, kb.codes):
            assert np.array_equal(code, served.model.code(tid))
    # every candidate learned every task with the task's full fit
    for cand in engine.elirl.candidates.values():
        assert cand.model.task_ids == tuple(s.task_id for s, _ in ow_tasks)


def test_serving_follows_the_totals_and_single_task_serves_alone():
    """A grid in which no configuration beats the task's own fit serves 'single-task'."""
    from elirl_ros.core.selection import OWN
    cfg = config(select_configuration=True, selection_grid='tiny: k=1 mu=1000 lam=1000')
    engine = LearnerEngine(cfg)
    ow_tasks = objectworld_messages(n_tasks=3, n_demos=8)   # own fits that generalise
    feed_batched(engine, ow_tasks)
    sel = engine.stats()['selection']
    assert sel['totals'][OWN] < sel['totals']['tiny'] and sel['serving'] == OWN
    for r in engine.rewards():
        assert r.configuration == OWN and r.s.shape == (0,)
        assert np.array_equal(r.theta, r.alpha)        # the task's own MaxEnt fit
    assert engine.knowledge_base().L.shape == (0, 0)   # no basis serves
    _, want, _ = direct_selection(ow_tasks, cfg)
    for r in engine.rewards():
        assert np.array_equal(r.theta, want[r.task_id])


def test_revisits_and_unsplittable_tasks_update_but_are_not_scored():
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    msgs = stream(n_tasks=3, n_demos=2, revisit=True)      # one demonstration per step
    feed(engine, msgs)
    sel = engine.stats()['selection']
    # each task is scored at its first update (its first demonstration, split in halves);
    # its later demonstrations and the two revisits update every configuration only
    assert sel['scored'] == 3 and sel['unscored'] == 0 and sel['revisits'] == 5
    for cand in engine.elirl.candidates.values():
        assert cand.model.learner.task('t0').n_observations == 3
    one_step = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    spec = stream(n_tasks=1)[0]
    one_step.submit_task(spec)
    one_step.submit_demo(DemoRecord(task_id=spec.task_id, states=np.array([0]),
                                    actions=np.array([1])))
    one_step.step()
    sel = one_step.stats()['selection']
    assert (sel['scored'], sel['unscored']) == (0, 1)      # one step cannot be split


def test_fits_made_elsewhere_update_every_configuration_unscored(ow_tasks):
    from elirl_ros.engine.fits import FitRecord, task_digest
    from elirl_ros.engine.fitter import fit_task
    from elirl_ros.engine.kinds import find_kind
    cfg = config(select_configuration=True, selection_grid=PAPER_GRID)
    engine = LearnerEngine(cfg)
    feed_batched(engine, ow_tasks[:3])
    spec, records = objectworld_messages(n_tasks=1, seed=40, prefix='remote')[0]
    engine.submit_task(spec)
    kind = find_kind(spec.kind)
    mdp = kind.build_model(spec)
    demos = [kind.validate_demo(mdp, r) for r in records]
    fit = fit_task(spec.kind, mdp, demos, None, cfg)
    rec = FitRecord(task_id=spec.task_id, base_learner='MaxEntIRL(hessian=covariance)',
                    alpha=fit.alpha, hessian=np.asarray(fit.hessian).ravel(),
                    n_demos=fit.n_demos, nll=fit.nll, converged=fit.converged,
                    task_digest=task_digest(spec))
    assert engine.submit_fit(rec).accepted
    engine.step()
    sel = engine.stats()['selection']
    assert (sel['scored'], sel['unscored']) == (3, 1)
    for cand in engine.elirl.candidates.values():
        assert spec.task_id in cand.model.task_ids
    assert engine.reward(spec.task_id).configuration == sel['serving']
    # a grid with a shared support refuses fits (its rewards are refits on demonstrations)
    refusing = LearnerEngine(config(select_configuration=True, selection_grid=GRID))
    refusing.submit_task(spec)
    sub = refusing.submit_fit(rec)
    assert sub.status == 'rejected' and sub.reason == 'invalid_fit'
    assert "configuration 'sup'" in sub.message


# ------------------------------------------------------------------------- selection off

def test_selection_off_is_the_engine_without_it():
    """Off: no selection key in stats, configuration '' and the plain ELIRL learner."""
    from elirl_ros.core.elirl import ELIRL
    msgs = stream()
    off, default = LearnerEngine(config(select_configuration=False)), LearnerEngine(config())
    feed(off, msgs)
    feed(default, msgs)
    assert type(off.elirl) is ELIRL and 'selection' not in off.stats()
    a, b = thetas(off), thetas(default)
    assert all(np.array_equal(a[t], b[t]) for t in a)
    assert all(r.configuration == '' for r in off.rewards())
    assert off.elirl.update_note() is None and off.elirl.selection() is None


def test_selection_off_writes_the_update_log_as_before(tmp_path):
    """
    Off: the log's update records carry no 'note'.

    Their keys are the ones they had, with 'hessian_d' where the Hessian is kept as
    its upper triangle.
    """
    from elirl_ros.engine.journal import read_log
    engine = LearnerEngine(config(knowledge_base=str(tmp_path / 'kb')), snapshot_every=100)
    feed(engine, stream())
    engine.close()
    (log,) = sorted((tmp_path / 'kb').glob('log-*.bin'))
    records, _, _ = read_log(log)
    updates = [u for h, _ in records for u in h['updates']]
    assert updates and all(sorted(set(u) - {'hessian_d'}) == [
        'converged', 'demo_arrays', 'iterations', 'n_fit', 'nll', 'source', 'task_id']
        for u in updates)


# ------------------------------------------------------------------------- persistence

def _same_selection(a, b):
    sa, sb = a.elirl, b.elirl
    assert a.stats()['selection'] == b.stats()['selection']
    assert sa.selector.task_scores == sb.selector.task_scores
    assert sa.unscored == sb.unscored and sa.revisits == sb.revisits
    for name in sa.candidates:
        la, lb = sa.candidates[name].model, sb.candidates[name].model
        assert np.array_equal(la.L, lb.L), name
        assert la.task_ids == lb.task_ids
        for t in la.task_ids:
            assert np.array_equal(la.code(t), lb.code(t)), (name, t)
    ta, tb = thetas(a), thetas(b)
    assert ta.keys() == tb.keys()
    assert all(np.array_equal(ta[t], tb[t]) for t in ta)


@pytest.mark.parametrize('snapshot_every', [1, 100])
def test_knowledge_base_resumes_and_continues_bit_identically(tmp_path, ow_tasks,
                                                              snapshot_every):
    cfg = dict(select_configuration=True, selection_grid=GRID)
    ref = LearnerEngine(config(**cfg))
    feed_batched(ref, ow_tasks)
    kb = str(tmp_path / 'kb')
    first = LearnerEngine(config(**cfg, knowledge_base=kb), snapshot_every=snapshot_every)
    feed_batched(first, ow_tasks[:3])
    if snapshot_every > 1:   # the updates after the first snapshot are in the log
        assert sorted(p.name for p in (tmp_path / 'kb').glob('log-*.bin'))
    first.close()
    resumed = LearnerEngine(config(**cfg, knowledge_base=kb), snapshot_every=snapshot_every)
    _same_selection(resumed, first)
    feed_batched(resumed, ow_tasks[3:])
    _same_selection(resumed, ref)
    resumed.close()


def test_replay_uses_the_logged_scores_not_new_fold_fits(tmp_path, ow_tasks, monkeypatch):
    """The update log keeps each update's scores: a replay fits no folds."""
    import elirl_ros.core.lifelong.selecting as selecting
    cfg = dict(select_configuration=True, selection_grid=PAPER_GRID)
    kb = str(tmp_path / 'kb')
    live = LearnerEngine(config(**cfg, knowledge_base=kb), snapshot_every=100)
    feed_batched(live, ow_tasks)
    live.close()
    from elirl_ros.engine.journal import read_log
    logs = sorted((tmp_path / 'kb').glob('log-*.bin'))
    assert logs
    records, _, _ = read_log(logs[0])
    notes = [u.get('note') for h, _ in records for u in h['updates']]
    assert notes and all(n is not None and set(n['scores']) == {'paper', 'k3', 'single-task'}
                         for n in notes)

    def no_folds(*args, **kwargs):
        raise AssertionError('a replay must not fit folds')
    monkeypatch.setattr(selecting, 'held_out_folds', no_folds)
    resumed = LearnerEngine(config(**cfg, knowledge_base=kb), snapshot_every=100)
    _same_selection(resumed, live)
    resumed.close()


def test_switching_the_mode_or_the_grid_on_resume_is_refused(tmp_path, ow_tasks):
    on, off = str(tmp_path / 'on'), str(tmp_path / 'off')
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID,
                                  knowledge_base=on))
    feed_batched(engine, ow_tasks[:2])
    engine = LearnerEngine(config(knowledge_base=off))
    feed_batched(engine, ow_tasks[:2])
    for kb, kw, diff in [
            (on, {}, "['select_configuration', 'selection_grid']"),
            (on, dict(select_configuration=True), "['selection_grid']"),
            (off, dict(select_configuration=True), "['select_configuration', 'selection_grid']")]:
        with pytest.raises(KnowledgeBaseError, match=r'learned with different parameters '
                                                     + diff.replace('[', r'\[')):
            LearnerEngine(config(knowledge_base=kb, **kw))


def test_a_failed_update_leaves_every_configuration_as_it_was(ow_tasks, monkeypatch):
    """One configuration failing after another learned the task: all are restored."""
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    feed_batched(engine, ow_tasks[:2])
    before = {n: (c.model.L.copy(), c.model.task_ids)
              for n, c in engine.elirl.candidates.items()}
    totals = dict(engine.stats()['selection']['totals'])
    second = engine.elirl.candidates['k3'].model

    def fail(*args, **kwargs):
        raise np.linalg.LinAlgError('simulated failure of the second configuration')
    monkeypatch.setattr(second, 'observe', fail)
    spec, demos = ow_tasks[2]
    engine.submit_task(spec)
    for d in demos:
        engine.submit_demo(d)
    assert engine.step() == []
    assert 'simulated failure' in engine.stats()['last_error']
    for n, c in engine.elirl.candidates.items():
        assert np.array_equal(c.model.L, before[n][0]) and c.model.task_ids == before[n][1]
    assert engine.stats()['selection']['totals'] == totals


def test_reoptimize_reencodes_every_configuration(ow_tasks):
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    feed_batched(engine, ow_tasks)
    calls = []
    engine.reoptimize(lambda done, total: calls.append((done, total)))
    n = len(ow_tasks)
    assert calls == [(i, 2 * n) for i in range(1, 2 * n + 1)]
    for cand in engine.elirl.candidates.values():
        learner = cand.model.learner
        for t in learner.task_ids:
            rec = learner.task(t)
            np.testing.assert_array_equal(
                cand.model.code(t), learner._code(rec.alpha, rec.hessian, learner.L, None))


# ------------------------------------------------------------------------- offline learner

def test_offline_bag_learner_takes_the_keys_from_its_config_file(tmp_path, ow_tasks, capsys):
    from elirl_ros.bag.__main__ import main
    msgs = []
    for spec, demos in ow_tasks:
        msgs += [spec, *demos]
    path = tmp_path / 'ow.mcap'
    write_bag(path, msgs)
    yaml = tmp_path / 'cfg.yaml'
    yaml.write_text('learner:\n  ros__parameters:\n    k: 2\n    mu: 0.1\n    lam: 0.01\n'
                    '    select_configuration: true\n'
                    f'    selection_grid: "{PAPER_GRID}"\n')
    out = tmp_path / 'rewards.json'
    assert main(['learn', str(path), '--config', str(yaml), '--out', str(out)]) == 0
    doc = json.loads(out.read_text())
    # the bag's rule: a step after every message (each task scored on its first demo)
    engine = LearnerEngine(config(select_configuration=True, selection_grid=PAPER_GRID))
    feed(engine, msgs)
    want = thetas(engine)
    assert {t['task_id'] for t in doc['tasks']} == set(want)
    serving = engine.stats()['selection']['serving']
    for t in doc['tasks']:
        assert np.array_equal(np.array(t['theta']), want[t['task_id']]), t['task_id']
        assert t['configuration'] == serving
    assert doc['stats']['selection']['serving'] == serving
    assert doc['config']['select_configuration'] is True
    assert f'configuration selection: {serving} serves' in capsys.readouterr().out
