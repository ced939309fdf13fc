"""Selection without ground truth: folds, held-out likelihood, the prequential selector."""

import math

import numpy as np
import pytest

from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.lifelong import LifelongModel, TaskData
from elirl_ros.core.maxent import MaxEntIRL, negative_log_likelihood
from elirl_ros.core.selection import (OWN, Candidate, PrequentialSelector, Setting,
                                      held_out_folds, held_out_nll, paper_reward,
                                      split_demos, support_reward)
from elirl_ros.domains.objectworld import objectworld_task


def _demo(n, offset=0):
    return (np.arange(offset, offset + n) % 16, np.arange(n) % 5)


def test_split_alternates_two_or_more_demos():
    demos = [_demo(4, i) for i in range(5)]
    first, second = split_demos(demos)
    assert [d[0][0] for d in first] == [0, 2, 4]
    assert [d[0][0] for d in second] == [1, 3]


def test_split_one_demo_into_halves_that_cover_it():
    states, actions = _demo(7)
    (a,), (b,) = split_demos([(states, actions)])
    assert a[0].shape == (4,) and b[0].shape == (3,)
    np.testing.assert_array_equal(np.concatenate([a[0], b[0]]), states)
    np.testing.assert_array_equal(np.concatenate([a[1], b[1]]), actions)


@pytest.mark.parametrize("demos, match", [([], "at least one"),
                                          ([_demo(1)], ">= 2 steps")])
def test_split_refuses_what_cannot_be_split(demos, match):
    with pytest.raises(ValueError, match=match):
        split_demos(demos)


@pytest.fixture(scope="module")
def tasks():
    return [objectworld_task(f"t{i}", i, size=6, n_outer=3, n_inner=2, n_demos=2,
                             demo_len=8) for i in range(6)]


@pytest.fixture(scope="module")
def learner():
    return MaxEntIRL(hessian="covariance", l2=1e-2, tol=1e-6)


def test_folds_fit_each_half_and_hold_out_the_other(tasks, learner):
    task = tasks[0]
    f1, f2 = held_out_folds(learner, task.mdp, task.demos)
    assert f1.train == f2.held_out and f2.train == f1.held_out
    alone = learner.fit(task.mdp, f1.train)
    np.testing.assert_allclose(f1.fit.alpha, alone.alpha, rtol=0, atol=1e-12)


def test_held_out_nll_is_the_sum_of_maxent_nlls(tasks, learner):
    task = tasks[1]
    folds = held_out_folds(learner, task.mdp, task.demos)
    got = held_out_nll(task.mdp, folds, lambda f: f.fit.alpha)
    want = sum(negative_log_likelihood(task.mdp, f.held_out, f.fit.alpha)[0] for f in folds)
    assert got == pytest.approx(want, rel=1e-12)
    # its own fit explains its own demonstrations better than it explains the others
    in_sample = sum(negative_log_likelihood(task.mdp, f.train, f.fit.alpha)[0] for f in folds)
    assert in_sample < got


def test_held_out_nll_of_a_non_finite_reward_is_inf(tasks, learner):
    task = tasks[1]
    folds = held_out_folds(learner, task.mdp, task.demos)
    assert held_out_nll(task.mdp, folds, lambda f: np.full_like(f.fit.alpha, np.nan)) \
        == math.inf


def _model(k=2, seed=0, **kw):
    return LifelongModel(ELIRL(k, 0.1, 0.01, seed=seed, **kw))


def test_a_task_is_scored_before_it_updates_any_basis(tasks, learner):
    seen = []

    def spy(model, fold, data):
        seen.append(model.n_tasks)
        return paper_reward(model, fold, data)

    sel = PrequentialSelector({"a": Candidate(_model(), spy)})
    for i, task in enumerate(tasks[:3]):
        fit = learner.fit(task.mdp, task.demos)
        sel.observe(task.task_id, fit, TaskData(task=task.mdp, demos=task.demos),
                    held_out_folds(learner, task.mdp, task.demos))
        assert seen[-2:] == [i, i]              # both folds, before task i was added
        assert sel.candidates["a"].model.n_tasks == i + 1


def test_before_any_basis_a_candidate_predicts_the_uniform_policy(tasks, learner):
    task = tasks[0]
    folds = held_out_folds(learner, task.mdp, task.demos)
    sel = PrequentialSelector({"a": Candidate(_model())})
    scores = sel.score(folds, TaskData(task=task.mdp, demos=task.demos))
    uniform = held_out_nll(task.mdp, folds, lambda f: np.zeros_like(f.fit.alpha))
    assert scores["a"] == pytest.approx(uniform, rel=1e-12)


def _fake(selector, task_id, scores, alpha):
    """Record scores for a task without running models (serving / fallback logic)."""
    selector.task_scores[task_id] = dict(scores)
    for name, value in scores.items():
        selector.totals[name] += value
    selector._alpha[task_id] = np.asarray(alpha, dtype=float)


def test_serving_is_the_lowest_total_and_ties_go_to_the_first_listed():
    sel = PrequentialSelector({"a": Candidate(_model()), "b": Candidate(_model())})
    _fake(sel, "t0", {"a": 5.0, "b": 5.0, OWN: 6.0}, [0.0])
    assert sel.serving == "a"
    _fake(sel, "t1", {"a": 3.0, "b": 2.0, OWN: 2.5}, [0.0])
    assert sel.serving == "b"
    _fake(sel, "t2", {"a": 9.0, "b": 9.0, OWN: 1.0}, [0.0])
    assert sel.serving == OWN            # no configuration helps: single-task fits
    assert sel.summary()["serving"] == OWN


def test_fallback_keeps_a_task_whose_own_fit_predicted_it_better():
    sel = PrequentialSelector({"a": Candidate(_model())})
    _fake(sel, "good", {"a": 1.0, OWN: 4.0}, [1.0, 2.0])
    _fake(sel, "bad", {"a": 3.0, OWN: 2.0}, [7.0, 8.0])
    assert sel.serving == "a"
    assert not sel.falls_back("good") and sel.falls_back("bad")
    np.testing.assert_array_equal(sel.theta("bad", reward=lambda n: np.zeros(2)), [7.0, 8.0])
    np.testing.assert_array_equal(sel.theta("good", reward=lambda n: np.ones(2)), [1.0, 1.0])
    assert sel.summary()["n_fallbacks"] == 1
    off = PrequentialSelector({"a": Candidate(_model())}, fallback=False)
    _fake(off, "bad", {"a": 3.0, OWN: 2.0}, [7.0, 8.0])
    _fake(off, "x", {"a": 0.0, OWN: 9.0}, [0.0, 0.0])
    assert not off.falls_back("bad")


def test_refusals():
    with pytest.raises(ValueError, match="at least one"):
        PrequentialSelector({})
    with pytest.raises(ValueError, match="reserved"):
        PrequentialSelector({OWN: Candidate(_model())})
    with pytest.raises(ValueError, match="Candidate"):
        PrequentialSelector({"a": _model()})
    with pytest.raises(ValueError, match=">= 1"):
        support_reward(0)


def test_a_task_is_observed_once(tasks, learner):
    task = tasks[0]
    fit = learner.fit(task.mdp, task.demos)
    folds = held_out_folds(learner, task.mdp, task.demos)
    sel = PrequentialSelector({"a": Candidate(_model())})
    data = TaskData(task=task.mdp, demos=task.demos)
    sel.observe("t", fit, data, folds)
    with pytest.raises(ValueError, match="already observed"):
        sel.observe("t", fit, data, folds)


def test_support_rule_refits_on_the_fold_only(tasks, learner):
    from elirl_ros.core.variants import shared_support, support_refit

    refit = MaxEntIRL(hessian="identity", l2=1e-2, tol=1e-6)
    model = LifelongModel(ELIRL(2, 0.1, 0.01, seed=0, rho=1.0))
    for task in tasks[:3]:
        model.observe(task.task_id, learner.fit(task.mdp, task.demos),
                      TaskData(task=task.mdp, demos=task.demos, base_learner=refit))
    task = tasks[4]
    fold = held_out_folds(learner, task.mdp, task.demos)[0]
    data = TaskData(task=task.mdp, demos=task.demos, base_learner=refit)
    got = support_reward(3)(model, fold, data)
    rows = shared_support(model.L, 3)
    want, _ = support_refit(refit, task.mdp, list(fold.train), rows)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.count_nonzero(got) <= 3


def test_soft_support_reads_out_and_scores_folds_with_the_soft_refit(tasks, learner):
    from elirl_ros.core.lifelong.readout import SoftSupportReadout, make_readout
    from elirl_ros.core.variants import shared_support, soft_support_refit

    refit = MaxEntIRL(hessian="identity", l2=1e-2, tol=1e-6)
    setting = Setting("soft", 2, 0.1, 0.01, 1.0, 3, 0.5)
    assert setting.label().endswith("r=3, outside l2=0.5")
    model = setting.model(0)
    assert isinstance(model.readout, SoftSupportReadout)
    datas = [TaskData(task=t.mdp, demos=t.demos, base_learner=refit) for t in tasks[:4]]
    for task, data in zip(tasks[:4], datas):
        model.observe(task.task_id, learner.fit(task.mdp, task.demos), data)
    rows = shared_support(model.L, 3)
    for task, data in zip(tasks[:4], datas):
        got = model.theta(task.task_id, data)
        want = soft_support_refit(refit, task.mdp, list(task.demos), rows, 0.5)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        # every feature may carry weight (the hard support's refit has 3 at most)
        assert np.count_nonzero(got) > 3
        np.testing.assert_array_equal(model.theta(task.task_id, data), got)   # cached
    task = tasks[4]
    fold = held_out_folds(learner, task.mdp, task.demos)[0]
    data = TaskData(task=task.mdp, demos=task.demos, base_learner=refit)
    np.testing.assert_allclose(setting.candidate(0).reward(model, fold, data),
                               soft_support_refit(refit, task.mdp, list(fold.train), rows,
                                                  0.5), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="needs support_size"):
        make_readout(0, 0.5)
    for bad in (-1.0, float("inf"), True):
        with pytest.raises(ValueError, match="support_outside_l2"):
            make_readout(3, bad)
    assert type(make_readout(3, 0.0)).__name__ == "SupportReadout"


def test_tasks_with_one_shared_reward_direction_are_served_by_the_basis(learner):
    """End to end: rewards c_t v (one direction): the k = 1 basis predicts better."""
    rng = np.random.default_rng(5)
    base = objectworld_task("b", 0, size=6, n_outer=3, n_inner=2, n_demos=0)
    shared_dir = np.zeros(base.mdp.n_features)
    shared_dir[[2, 5]] = [4.0, -3.0]
    from elirl_ros.domains.common import soft_optimal_demos

    def run(thetas):
        sel = PrequentialSelector({"a": Candidate(_model(k=1, seed=1))})
        for i, theta in enumerate(thetas):
            demos = soft_optimal_demos(base.mdp, theta, 6, 12, rng)
            fit = learner.fit(base.mdp, demos)
            sel.observe(f"t{i}", fit, TaskData(task=base.mdp, demos=demos),
                        held_out_folds(learner, base.mdp, demos))
        return sel

    shared = run([c * shared_dir for c in rng.uniform(0.8, 1.5, size=8)])
    assert shared.serving == "a"
    assert shared.totals["a"] < shared.totals[OWN]
    assert all(isinstance(v, float) for v in shared.task_scores["t3"].values())


@pytest.mark.parametrize("outside_l2", [0.5, 0.0])
def test_evidence_support_reads_out_on_the_fits_evidence(tasks, learner, outside_l2):
    """support_rank='evidence': the rows are evidence_support of the stored fits' scores."""
    from elirl_ros.core.lifelong.readout import EvidenceSupportReadout, make_readout
    from elirl_ros.core.variants import (evidence_scores, evidence_support, shared_support,
                                         support_theta)

    refit = MaxEntIRL(hessian="identity", l2=1e-2, tol=1e-6)
    setting = Setting("ev", 2, 0.1, 0.01, 1.0, 3, outside_l2, "evidence")
    assert setting.label().endswith("r=3" + (", outside l2=0.5" if outside_l2 else "")
                                    + ", ranked by evidence")
    model = setting.model(0)
    assert isinstance(model.readout, EvidenceSupportReadout)
    datas = [TaskData(task=t.mdp, demos=t.demos, base_learner=refit) for t in tasks[:4]]
    fits = [learner.fit(t.mdp, t.demos) for t in tasks[:4]]
    for task, fit, data in zip(tasks[:3], fits, datas):
        model.observe(task.task_id, fit, data)

    def want_rows(n):
        z = evidence_scores(np.stack([f.alpha for f in fits[:n]]),
                            np.stack([f.hessian for f in fits[:n]]), refit.l2)
        return evidence_support(z, 3)

    rows = want_rows(3)
    for task, data in zip(tasks[:3], datas):
        np.testing.assert_allclose(model.theta(task.task_id, data),
                                   support_theta(refit, task.mdp, list(task.demos), rows,
                                                 outside_l2), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(model.readout.rows(model.learner, datas[0]), rows)
    # each task's term is cached: a new task adds one, the others are reused as they are
    terms = {tid: hit[3] for tid, hit in model.readout._evidence.items()}
    model.observe(tasks[3].task_id, fits[3], datas[3])
    rows4 = want_rows(4)
    np.testing.assert_array_equal(model.readout.rows(model.learner, datas[0]), rows4)
    assert all(model.readout._evidence[tid][3] is term for tid, term in terms.items())
    assert len(model.readout._evidence) == 4
    # the ranking is not the basis's (on these tasks; else this test proves nothing)
    assert not np.array_equal(rows4, shared_support(model.L, 3))
    # the fold rule refits on the evidence rows too
    task = tasks[4]
    fold = held_out_folds(learner, task.mdp, task.demos)[0]
    data = TaskData(task=task.mdp, demos=task.demos, base_learner=refit)
    np.testing.assert_allclose(setting.candidate(0).reward(model, fold, data),
                               support_theta(refit, task.mdp, list(fold.train), rows4,
                                             outside_l2), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="needs l2 > 0"):
        model.readout.check("x", TaskData(task=task.mdp, demos=task.demos,
                                          base_learner=MaxEntIRL(l2=0.0)))
    with pytest.raises(ValueError, match="none yet"):
        setting.model(0).readout.scores(setting.model(0).learner, refit.l2)
    for bad in (-1.0, float("inf"), True):
        with pytest.raises(ValueError, match="support_outside_l2 must be"):
            EvidenceSupportReadout(3, bad)
    with pytest.raises(ValueError, match="support_rank must be one of"):
        make_readout(3, 0.0, "rows")
    with pytest.raises(ValueError, match="needs support_size > 0"):
        make_readout(0, 0.0, "evidence")
