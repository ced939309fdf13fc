"""Tests of elirl_ros.core.continuous: dynamics, features, derivatives through the dynamics."""

import numpy as np
import pytest

from elirl_ros.core.continuous import (DYNAMICS_FAMILIES, FEATURE_FAMILIES, feature_counts,
                                       make_dynamics, make_features, make_task,
                                       optimise_actions, reward_and_gradient,
                                       reward_derivatives, rollout, stage_terms,
                                       validate_continuous_demos)

FEATURES = "gaussian_bumps+control_cost+goal_distance"
PARAMS = [3, 0.0, 0.0, 0.3, 0.2, -0.2, 0.1, 0.5, 0.4, 0.6, 0.25, -0.1]
CASES = {
    "point_mass": ([0.1, 0.5], np.array([0.1, -0.2, 0.3, 0.1])),
    "unicycle": ([0.1], np.array([0.1, -0.2, 0.4])),
}


def _case(name, T=7, seed=0):
    params, x0 = CASES[name]
    task = make_task(name, params, FEATURES, PARAMS)
    u = 0.5 * np.random.default_rng(seed).standard_normal((T, 2))
    return task, x0, u


def _fd_gradient(fun, x, eps):
    return np.stack([(fun(x + eps * e) - fun(x - eps * e)) / (2 * eps)
                     for e in np.eye(x.size)], axis=-1)


def _rel(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("name", sorted(CASES))
def test_reward_gradient_and_hessian_match_fd(name):
    task, x0, u = _case(name)
    T, m = u.shape
    g, H = reward_derivatives(task, x0, u)
    assert g.shape == (task.n_features, T * m) and H.shape == (task.n_features, T * m, T * m)
    flat = u.reshape(-1)
    g_fd = _fd_gradient(lambda v: feature_counts(task, x0, v.reshape(T, m)), flat, 1e-6)
    H_fd = _fd_gradient(lambda v: reward_derivatives(task, x0, v.reshape(T, m))[0], flat, 1e-5)
    assert _rel(g, g_fd) < 1e-5
    assert _rel(H, H_fd) < 1e-5
    assert np.array_equal(H, H.transpose(0, 2, 1))


def test_unicycle_second_order_dynamics_terms_matter():
    """Without the adjoint-weighted f'' terms the unicycle Hessian would be wrong."""
    task, x0, u = _case("unicycle")
    st = stage_terms(task, x0, u)
    xs = st.states
    F2 = task.dynamics.second_derivatives(xs[:-1], u)
    assert np.max(np.abs(F2)) > 0.01
    # the dynamics Jacobians match finite differences too
    A, B = task.dynamics.jacobians(xs[:-1], u)
    t = 3
    z = np.concatenate([xs[t], u[t]])
    J = _fd_gradient(lambda v: task.dynamics.step(v[:3], v[3:]), z, 1e-6)
    assert np.allclose(J, np.concatenate([A[t], B[t]], axis=1), atol=1e-8)
    F2_fd = _fd_gradient(lambda v: np.concatenate(
        task.dynamics.jacobians(v[None, :3], v[None, 3:]), axis=2)[0], z, 1e-6)
    assert np.allclose(F2_fd, F2[t], atol=1e-7)


@pytest.mark.parametrize("name", sorted(CASES))
def test_reward_and_gradient_matches_dense(name):
    task, x0, u = _case(name, seed=3)
    theta = np.random.default_rng(1).standard_normal(task.n_features)
    value, grad = reward_and_gradient(task, theta, x0, u)
    g, _ = reward_derivatives(task, x0, u)
    assert value == pytest.approx(theta @ feature_counts(task, x0, u), rel=1e-13)
    assert np.allclose(grad.reshape(-1), theta @ g, rtol=1e-12, atol=1e-12)


def test_point_mass_rollout_and_linearity():
    task = make_task("double_integrator", [0.1, 0.5], "control_cost", [])
    x0 = np.array([1.0, 2.0, 0.5, -0.5])
    u = np.ones((3, 2))
    xs = rollout(task, x0, u)
    v1 = (1 - 0.05) * x0[2:] + 0.1 * u[0]
    assert np.allclose(xs[1], np.concatenate([x0[:2] + 0.1 * v1, v1]))
    # batched rollouts broadcast over leading axes
    batch = rollout(task, x0, np.stack([u, 2 * u]))
    assert batch.shape == (2, 4, 4) and np.allclose(batch[0], xs)


def test_features_compose_and_values():
    bumps = make_features("gaussian_bumps", [1, 0.0, 0.0, 0.5])
    composed = make_features("gaussian_bumps+control_cost+goal_distance",
                             [1, 0.0, 0.0, 0.5, 1.0, 1.0])
    x = np.array([[0.5, 0.0, 0.0, 0.0]])
    u = np.array([[1.0, 2.0]])
    phi = composed.values(x, u)
    assert composed.n_features == 3
    assert np.allclose(phi[0], [np.exp(-0.5), -2.5, -0.5 * (0.25 + 1.0)])
    assert np.allclose(bumps.values(x, u), phi[:, :1])
    assert composed.index("control_cost") == [1]


@pytest.mark.parametrize("name, params, match", [
    ("rocket", [0.1], r"unknown dynamics family 'rocket'; known: \['double_integrator'"),
    ("point_mass", [0.1], r"point_mass: dynamics_params must be \[dt, damping\]"),
    ("point_mass", [-0.1, 0.5], r"dt > 0"),
    ("point_mass", [0.1, np.nan], r"must be finite"),
    ("unicycle", [0.1, 0.2], r"unicycle: dynamics_params must be \[dt\]"),
])
def test_bad_dynamics(name, params, match):
    with pytest.raises(ValueError, match=match):
        make_dynamics(name, params)


@pytest.mark.parametrize("family, params, match", [
    ("bumps", [], r"unknown feature family 'bumps'.*known: \['control_cost'"),
    ("", [], r"feature_family must be a non-empty string"),
    ("gaussian_bumps", [2, 0, 0, 1], r"gaussian_bumps: feature_params must be \[m, c_1x"),
    ("gaussian_bumps", [1.5, 0, 0, 1], r"m >= 1 an integer"),
    ("gaussian_bumps", [1, 0, 0, -1], r"widths > 0"),
    ("goal_distance", [1.0], r"goal_distance: feature_params must be \[gx, gy\]"),
    ("control_cost", [1.0], r"control_cost: feature_params has 1 values but the components "
                            r"use 0"),
])
def test_bad_features(family, params, match):
    with pytest.raises(ValueError, match=match):
        make_features(family, params)


def test_make_task_checks_dimensions():
    with pytest.raises(ValueError, match="point_mass: state_dim must be 4; got 3"):
        make_task("point_mass", [0.1, 0.0], "control_cost", [], state_dim=3)
    with pytest.raises(ValueError, match="unicycle: action_dim must be 2; got 1"):
        make_task("unicycle", [0.1], "control_cost", [], action_dim=1)
    assert set(DYNAMICS_FAMILIES) >= {"point_mass", "unicycle"}
    assert set(FEATURE_FAMILIES) == {"gaussian_bumps", "control_cost", "goal_distance"}


def test_validate_continuous_demos():
    task, x0, u = _case("point_mass")
    xs = rollout(task, x0, u)[:-1]
    out = validate_continuous_demos(task, [(xs, u)])
    assert out[0][0].dtype == np.float64 and np.array_equal(out[0][1], u)
    with pytest.raises(ValueError, match="at least one demonstration"):
        validate_continuous_demos(task, [])
    with pytest.raises(ValueError, match=r"demo 0: actions must have shape \(T, 2\)"):
        validate_continuous_demos(task, [(xs, u[:, :1])])
    with pytest.raises(ValueError, match=r"demo 0: states must have shape \(7, 4\)"):
        validate_continuous_demos(task, [(xs[:-1], u)])
    bad = u.copy()
    bad[2, 1] = np.inf
    with pytest.raises(ValueError, match="must be finite"):
        validate_continuous_demos(task, [(xs, bad)])
    off = xs.copy()
    off[3, 0] += 1e-3
    with pytest.raises(ValueError,
                       match=r"demo 1: states are not the rollout.*max deviation 0.001"):
        validate_continuous_demos(task, [(xs, u), (off, u)])
    assert len(validate_continuous_demos(task, [(off, u)], check_rollout=False)) == 1


def test_optimise_actions_finds_a_stationary_point():
    task = make_task("point_mass", [0.1, 0.5], "gaussian_bumps+control_cost",
                     [1, 0.5, 0.5, 0.4])
    theta = np.array([3.0, 0.5])
    x0 = np.zeros(4)
    T = 20
    inits = [np.zeros((T, 2)), 0.3 * np.ones((T, 2))]
    u, value = optimise_actions(task, theta, x0, T, inits=inits, u_max=10.0)
    _, grad = reward_and_gradient(task, theta, x0, u)
    assert np.max(np.abs(grad)) < 1e-6
    assert value > reward_and_gradient(task, theta, x0, inits[0])[0]
    again, _ = optimise_actions(task, theta, x0, T, inits=inits, u_max=10.0)
    assert np.array_equal(u, again)
