"""SelectingELIRL, the grid of configurations as one lifelong learner (ROS-free core)."""

import numpy as np
import pytest

from elirl_ros.core.lifelong import TaskData
from elirl_ros.core.lifelong.selecting import (SelectingELIRL, SelectionStateError,
                                               parse_grid, selecting_model)
from elirl_ros.core.maxent import MaxEntIRL
from elirl_ros.core.selection import (OWN, PrequentialSelector, held_out_folds)
from elirl_ros.domains.objectworld import objectworld_task

GRID = parse_grid('paper; k3: k=3 mu=0.1 lam=0.01; sup: k=3 mu=0.1 lam=0.01 rho=1 support=4')


@pytest.fixture(scope='module')
def tasks():
    return [objectworld_task(f't{i}', i, size=6, n_outer=3, n_inner=2, n_demos=2,
                             demo_len=8) for i in range(5)]


@pytest.fixture(scope='module')
def base():
    return MaxEntIRL(hessian='covariance', l2=1e-2, tol=1e-6)


def _learn(tasks, base, grid=GRID):
    learner = SelectingELIRL(grid, seed=1)
    model = selecting_model(learner)
    fits = {}
    for t in tasks:
        fits[t.task_id] = base.fit(t.mdp, t.demos)
        model.observe(t.task_id, fits[t.task_id], TaskData(task=t.mdp, demos=t.demos,
                                                           base_learner=base))
    return learner, model, fits


def test_it_is_the_prequential_selector_of_its_grid(tasks, base):
    learner, model, fits = _learn(tasks, base)
    ref = PrequentialSelector({s.name: s.candidate(1) for s in GRID}, fallback=False)
    for t in tasks:
        data = TaskData(task=t.mdp, demos=t.demos, base_learner=base)
        ref.observe(t.task_id, fits[t.task_id], data, held_out_folds(base, t.mdp, t.demos))
    assert learner.selector.totals == ref.totals and learner.serving == ref.serving
    assert learner.selector.task_scores == ref.task_scores
    served = ref.serving
    for t in tasks:
        data = TaskData(task=t.mdp, demos=t.demos, base_learner=base)
        want = (ref.theta(t.task_id) if served == OWN else
                ref.candidates[served].model.theta(t.task_id, data))
        assert np.array_equal(model.theta(t.task_id, data), want)
    if served != OWN:
        assert np.array_equal(learner.L, ref.candidates[served].model.L)


def test_save_load_round_trip_and_continuation(tasks, base, tmp_path):
    learner, model, fits = _learn(tasks[:3], base)
    # a revisit (not scored again) and a fit made elsewhere (not scored)
    t = tasks[0]
    model.observe(t.task_id, fits[t.task_id], TaskData(task=t.mdp, demos=t.demos,
                                                       base_learner=base))
    assert learner.revisits == 1 and learner.selection()['scored'] == 3
    path = tmp_path / 'sel.npz'
    learner.save(path)
    loaded = SelectingELIRL.load(path)
    assert loaded.selection() == learner.selection()
    assert loaded.selector.task_scores == learner.selector.task_scores
    assert loaded.update_count == learner.update_count
    for name, cand in learner.candidates.items():
        other = loaded.candidates[name].model
        assert np.array_equal(other.L, cand.model.L) and other.task_ids == cand.model.task_ids
    # both continue identically
    for t in tasks[3:]:
        for lr in (learner, loaded):
            selecting_model(lr).observe(t.task_id, fits.get(t.task_id) or base.fit(
                t.mdp, t.demos), TaskData(task=t.mdp, demos=t.demos, base_learner=base))
    assert loaded.selection() == learner.selection()
    for name, cand in learner.candidates.items():
        assert np.array_equal(loaded.candidates[name].model.L, cand.model.L), name


def test_a_damaged_file_is_refused(tasks, base, tmp_path):
    learner, _, _ = _learn(tasks[:2], base)
    path = tmp_path / 'sel.npz'
    learner.save(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(SelectionStateError):
        SelectingELIRL.load(path)


def test_copies_share_the_frozen_task_records(tasks, base):
    from elirl_ros.core.lifelong.selecting import _copy_models
    learner, _, _ = _learn(tasks[:3], base)
    models = [c.model for c in learner.candidates.values()]
    copies = _copy_models(models)
    for m, c in zip(models, copies):
        assert c is not m and c.learner is not m.learner
        for tid in m.task_ids:
            assert c.learner.task(tid) is m.learner.task(tid)
        assert np.array_equal(c.L, m.L)


def test_support_theta_needs_the_data_and_refusals(tasks, base):
    learner = SelectingELIRL(parse_grid('sup: k=3 mu=0.1 rho=1 support=4'), seed=0)
    model = selecting_model(learner)
    t = tasks[0]
    data = TaskData(task=t.mdp, demos=t.demos, base_learner=base)
    model.observe(t.task_id, base.fit(t.mdp, t.demos), data)
    if learner.serving != OWN:
        with pytest.raises(ValueError, match="theta needs the task's data"):
            learner.theta(t.task_id)
    assert "configuration 'sup'" in model.fit_refusal()
    not_discrete = TaskData(task=object(), demos=t.demos, base_learner=base)
    with pytest.raises(ValueError, match='discrete task'):
        model.observe('x', base.fit(t.mdp, t.demos), not_discrete)
    with pytest.raises(ValueError, match='logged scores'):
        model.observe('y', base.fit(t.mdp, t.demos),
                      TaskData(task=t.mdp, demos=t.demos, base_learner=base), replay=True)
    assert learner.n_tasks == 1
