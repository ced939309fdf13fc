"""Tests of elirl_ros.domains.navigation and the continuous EVD (elirl_ros.eval.continuous)."""

import numpy as np
import pytest

from elirl_ros.core.continuous import (reward_and_gradient, rollout,
                                       validate_continuous_demos)
from elirl_ros.domains.navigation import (NavigationConfig, navigation_tasks,
                                          restart_inits)
from elirl_ros.eval.continuous import continuous_evd, plan

SMALL = NavigationConfig(grid=3, horizon=12, n_demos=2, n_eval_starts=2, k=3)


def test_tasks_are_deterministic_and_latent():
    a, L = navigation_tasks(3, SMALL, seed=5)
    b, L2 = navigation_tasks(3, SMALL, seed=5)
    assert np.array_equal(L, L2) and L.shape == (10, 3)
    for ta, tb in zip(a, b):
        assert np.array_equal(ta.theta_true, tb.theta_true)
        for (xa, ua), (xb, ub) in zip(ta.demos, tb.demos):
            assert np.array_equal(xa, xb) and np.array_equal(ua, ub)
        assert np.allclose(ta.theta_true, L @ ta.s_true, rtol=0, atol=0)
        assert ta.s_true[0] == 1.0 and 2 <= np.count_nonzero(ta.s_true) <= 3
        assert ta.theta_true[-1] == SMALL.control_weight
    c, _ = navigation_tasks(3, SMALL, seed=6)
    assert not np.array_equal(a[0].theta_true, c[0].theta_true)


def test_demos_are_consistent_and_locally_optimal():
    tasks, _ = navigation_tasks(2, SMALL, seed=1)
    for t in tasks:
        validate_continuous_demos(t.task, list(t.demos))
        for xs, us in t.demos:
            assert xs.shape == (SMALL.horizon, 4) and us.shape == (SMALL.horizon, 2)
            assert np.all(xs[0, 2:] == 0.0)
            _, grad = reward_and_gradient(t.task, t.theta_true, xs[0], us)
            interior = np.abs(us) < SMALL.u_max - 1e-6
            assert np.max(np.abs(grad[interior])) < 1e-5


def test_noise_perturbs_demos_and_unicycle_variant():
    noisy, _ = navigation_tasks(1, NavigationConfig(**{**SMALL.__dict__, "noise": 0.3}), seed=1)
    clean, _ = navigation_tasks(1, SMALL, seed=1)
    du = noisy[0].demos[0][1] - clean[0].demos[0][1]
    assert 0.1 < np.std(du) < 0.6
    uni_cfg = NavigationConfig(**{**SMALL.__dict__, "dynamics": "unicycle"})
    uni, _ = navigation_tasks(1, uni_cfg, seed=2)
    xs, us = uni[0].demos[0]
    assert xs.shape == (SMALL.horizon, 3) and uni[0].task.dynamics.name == "unicycle"
    assert np.allclose(rollout(uni[0].task, xs[0], us)[:-1], xs)
    assert uni_cfg.dynamics_params == (0.1,)


@pytest.mark.parametrize("kwargs, match", [
    ({"dynamics": "boat"}, "dynamics must be 'point_mass' or 'unicycle'; got 'boat'"),
    ({"k": 1}, r"k must be >= 2"),
    ({"grid": 1, "bumps_per_column": 3}, r"bumps_per_column must be <= grid\^2 = 1"),
    ({"width": 0.0}, "width must be > 0"),
    ({"noise": -1.0}, "noise and damping must be >= 0"),
])
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NavigationConfig(**kwargs)


def test_continuous_evd():
    tasks, _ = navigation_tasks(1, SMALL, seed=3)
    t = tasks[0]
    inits = restart_inits(SMALL, 0)
    kw = dict(inits=inits, u_max=SMALL.u_max)
    opt = plan(t.task, t.theta_true, t.theta_true, t.eval_starts, SMALL.horizon, **kw)
    assert continuous_evd(t.task, t.theta_true, t.theta_true, t.eval_starts, SMALL.horizon,
                          optimal=opt, **kw) == 0.0
    # a scaled reward has the same optimum: EVD ~ 0
    scaled = continuous_evd(t.task, t.theta_true, 3.0 * t.theta_true, t.eval_starts,
                            SMALL.horizon, **kw)
    assert abs(scaled) < 1e-6
    # the opposite bump weights plan badly
    flipped = t.theta_true.copy()
    flipped[:-1] *= -1
    bad = continuous_evd(t.task, t.theta_true, flipped, t.eval_starts, SMALL.horizon,
                         optimal=opt, **kw)
    assert bad > 0.1
    with pytest.raises(ValueError, match=r"theta_learned|theta_plan must be a finite"):
        continuous_evd(t.task, t.theta_true, np.zeros(3), t.eval_starts, SMALL.horizon, **kw)
