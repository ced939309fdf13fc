"""The learner engine on continuous tasks (ContinuousKind, AME-IRL): ROS-free."""

import warnings

import numpy as np
import pytest

from elirl_ros.convert import demo_from_continuous, task_spec_from_continuous
from elirl_ros.core.ameirl import AMEIRL
from elirl_ros.core.elirl import ELIRL
from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
from elirl_ros.engine import DemoRecord, EngineConfig, LearnerEngine, TaskSpec
from elirl_ros.engine.kinds import CONTINUOUS_HESSIAN, ContinuousKind, find_kind

CFG = NavigationConfig(grid=3, horizon=12, n_demos=2, k=3, noise=0.1)
CONFIG = EngineConfig(k=3, mu=0.1, lam=0.1)


@pytest.fixture(scope="module")
def tasks():
    out, _ = navigation_tasks(3, CFG, seed=0)
    return out


def _feed(engine, tasks):
    for t in tasks:
        assert engine.submit_task(task_spec_from_continuous(t.task_id, t.task)).accepted
        for xs, us in t.demos:
            assert engine.submit_demo(demo_from_continuous(t.task_id, xs, us)).accepted
            engine.step()


def test_continuous_tasks_are_learned_like_direct_core_calls(tasks):
    engine = LearnerEngine(CONFIG)
    _feed(engine, tasks)
    # the same stream through the core: AME-IRL on all demos so far, warm start, ELIRL
    elirl = ELIRL(CONFIG.k, CONFIG.mu, CONFIG.lam, seed=CONFIG.seed)
    learner = AMEIRL(CONTINUOUS_HESSIAN, l2=CONFIG.l2, max_iter=CONFIG.max_iter,
                     seed=CONFIG.seed)
    for t in tasks:
        alpha = None
        for j in range(len(t.demos)):
            fit = learner.fit(t.task, list(t.demos[:j + 1]), init=alpha)
            alpha = fit.alpha
            elirl.observe(t.task_id, fit.alpha, fit.hessian)
    for t in tasks:
        r = engine.reward(t.task_id)
        assert np.array_equal(r.theta, elirl.theta(t.task_id))
        assert r.state_rewards.shape == (0,)
        assert r.base_learner == f"AMEIRL(hessian={CONTINUOUS_HESSIAN})"
        assert r.n_demos == 2
    st = engine.stats()
    assert st["rejected_total"] == 0 and st["fits"] == 6


def test_discrete_reward_names_maxent():
    from elirl_ros.convert import task_spec_from_mdp
    from elirl_ros.core.mdp import TabularMDP
    P = np.zeros((2, 2, 2))
    P[:, 0, 0] = P[:, 1, 1] = 1.0
    mdp = TabularMDP(P, np.eye(2), discount=0.9)
    engine = LearnerEngine(EngineConfig(k=1))
    engine.submit_task(task_spec_from_mdp("d", mdp))
    engine.submit_demo(DemoRecord("d", states=[0, 1], actions=[1, 1]))
    engine.step()
    assert engine.reward("d").base_learner == "MaxEntIRL(hessian=covariance)"


def _bad_cases(t):
    xs, us = t.demos[0]
    good = demo_from_continuous(t.task_id, xs, us)
    nan = us.copy()
    nan[1, 0] = np.nan
    off = xs.copy()
    off[4, 1] += 0.01
    spec = task_spec_from_continuous(t.task_id, t.task)
    names = ("task_id", "kind", "feature_dim", "state_dim", "action_dim", "dynamics",
             "dynamics_params", "feature_family", "feature_params")
    fields = {f: getattr(spec, f) for f in names}
    return [
        ("task", TaskSpec(**{**fields, "task_id": "u1", "dynamics": "boat"}), "invalid_task",
         "unknown dynamics family 'boat'"),
        ("task", TaskSpec(**{**fields, "task_id": "u2", "feature_family": "bumps"}),
         "invalid_task", "unknown feature family 'bumps'"),
        ("task", TaskSpec(**{**fields, "task_id": "u3", "dynamics_params": [0.1]}),
         "invalid_task", "point_mass: dynamics_params must be [dt, damping]"),
        ("task", TaskSpec(**{**fields, "task_id": "u4", "feature_params": [1.0, 0.0]}),
         "invalid_task", "gaussian_bumps: feature_params must be"),
        ("task", TaskSpec(**{**fields, "task_id": "u5", "state_dim": 3}), "invalid_task",
         "state_dim must be 4"),
        ("task", TaskSpec(**{**fields, "task_id": "u6", "feature_dim": 7, "group_id": "g2"}),
         "feature_dim_mismatch", "L has 10 rows"),
        ("demo", demo_from_continuous(t.task_id, xs[:, :3], us), "invalid_demo",
         "state_dim, action_dim must be 4, 2"),
        ("demo", DemoRecord(t.task_id, kind=1, state_dim=4, action_dim=2), "invalid_demo",
         "action_sequence is empty"),
        ("demo", DemoRecord(t.task_id, kind=1, state_dim=4, action_dim=2,
                            state_sequence=good.state_sequence[:-4],
                            action_sequence=good.action_sequence), "invalid_demo",
         "must have T * 4 and T * 2 entries; got 44 and 24"),
        ("demo", demo_from_continuous(t.task_id, xs, nan), "invalid_demo", "must be finite"),
        ("demo", demo_from_continuous(t.task_id, off, us), "rollout_mismatch",
         "max deviation 0.01 at t=4"),
        ("demo", DemoRecord(t.task_id, kind=0, states=[0], actions=[0]), "kind_mismatch",
         "has kind=0; its task has kind=1"),
    ]


def test_bad_continuous_input_is_rejected_and_changes_nothing(tasks):
    engine = LearnerEngine(CONFIG)
    _feed(engine, tasks)
    before = {t.task_id: engine.reward(t.task_id).theta.copy() for t in tasks}
    version = engine.version
    cases = _bad_cases(tasks[0])
    for what, msg, reason, text in cases:
        sub = engine.submit_task(msg) if what == "task" else engine.submit_demo(msg)
        assert not sub.accepted and sub.reason == reason, (reason, sub)
        assert text in sub.message, (text, sub.message)
        assert engine.step() == []
    counts = engine.stats()["rejects"]
    for reason in {c[2] for c in cases}:
        assert counts[reason] == sum(c[2] == reason for c in cases)
    assert engine.version == version
    for t in tasks:
        assert np.array_equal(engine.reward(t.task_id).theta, before[t.task_id])


def test_persistence_and_resume(tasks, tmp_path):
    kb = str(tmp_path / "kb")
    config = EngineConfig(k=3, mu=0.1, lam=0.1, knowledge_base=kb)
    first = LearnerEngine(config)
    _feed(first, tasks[:2])
    resumed = LearnerEngine(config)
    for t in tasks[:2]:
        a, b = first.reward(t.task_id), resumed.reward(t.task_id)
        assert np.array_equal(a.theta, b.theta) and np.array_equal(a.alpha, b.alpha)
        assert b.base_learner == a.base_learner
    # continuing after the restart == continuing without it (incl. a revisit)
    extra = tasks[0].demos[0]
    for eng in (first, resumed):
        _feed(eng, tasks[2:])
        eng.submit_demo(demo_from_continuous(tasks[0].task_id, *extra))
        eng.step()
    for t in tasks:
        assert np.array_equal(first.reward(t.task_id).theta, resumed.reward(t.task_id).theta)
    assert first.reward(tasks[0].task_id).n_demos == 3


def test_kind_is_registered_and_packs_demos(tasks):
    kind = find_kind(1)
    assert isinstance(kind, ContinuousKind)
    demos = [tuple(np.array(a) for a in d) for d in tasks[0].demos]
    arrays = kind.pack_demos(demos)
    back = kind.unpack_demos(arrays)
    for (xa, ua), (xb, ub) in zip(demos, back):
        assert np.array_equal(xa, xb) and np.array_equal(ua, ub)
    assert kind.unpack_demos(kind.pack_demos([])) == []


def test_mixed_kinds_need_one_feature_dimension(tasks):
    from elirl_ros.convert import task_spec_from_mdp
    from elirl_ros.core.mdp import TabularMDP
    P = np.zeros((2, 2, 2))
    P[:, 0, 0] = P[:, 1, 1] = 1.0
    engine = LearnerEngine(CONFIG)
    _feed(engine, tasks[:1])
    spec = task_spec_from_mdp("d", TabularMDP(P, np.eye(2), discount=0.9), group_id="grid")
    sub = engine.submit_task(spec)
    assert sub.reason == "feature_dim_mismatch" and "10 rows" in sub.message
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert engine.reward(tasks[0].task_id).theta.shape == (10,)


def test_huge_actions_are_a_counted_fit_failed_reject(tasks):
    """A degenerate AME-IRL fit (actions 1e6) is refused; L and the other tasks unchanged."""
    from elirl_ros.core.continuous import rollout
    engine = LearnerEngine(CONFIG)
    _feed(engine, tasks[:2])
    before = {t.task_id: engine.reward(t.task_id).theta.copy() for t in tasks[:2]}
    t = tasks[2]
    assert engine.submit_task(task_spec_from_continuous(t.task_id, t.task)).accepted
    xs, us = t.demos[0]
    huge = 1e6 * np.random.default_rng(0).standard_normal(us.shape)
    states = rollout(t.task, xs[0], huge)[:-1]
    assert engine.submit_demo(demo_from_continuous(t.task_id, states, huge)).accepted
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        engine.step()
    st = engine.stats()
    assert st["rejects"]["fit_failed"] == 1
    assert "degenerate" in st["last_error"] and "max_curvature" in st["last_error"]
    for tid, theta in before.items():
        assert np.array_equal(engine.reward(tid).theta, theta)
