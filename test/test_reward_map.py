"""The reward map: grid geometry from a TaskDescription and the documented cell scaling."""

from types import SimpleNamespace

import numpy as np
import pytest

from elirl_ros.node.reward_map import GridGeometry, grid_geometry, reward_map_cells


def _desc(w, h, s, res=0.0, ox=0.0, oy=0.0):
    return SimpleNamespace(grid_width=w, grid_height=h, num_states=s, grid_resolution=res,
                           grid_origin_x=ox, grid_origin_y=oy)


def test_grid_geometry():
    assert grid_geometry(_desc(0, 0, 64)) is None           # today's messages: no grid
    assert grid_geometry(_desc(8, 8, 64, 0.0, 1.5, -2.0)) == GridGeometry(8, 8, 1.0, 1.5, -2.0)
    assert grid_geometry(_desc(4, 2, 8, 0.25)).resolution == 0.25
    with pytest.raises(ValueError, match=r'grid_width \* grid_height must equal num_states; '
                                         r'got 8 \* 7 != 64'):
        grid_geometry(_desc(8, 7, 64))
    with pytest.raises(ValueError, match='grid_resolution must be a finite number >= 0'):
        grid_geometry(_desc(8, 8, 64, -1.0))


def test_cells_are_the_documented_scaling():
    rng = np.random.default_rng(0)
    F = rng.normal(size=(12, 4))
    theta = rng.normal(size=4)
    r = F @ theta
    cells = reward_map_cells(r)
    assert cells.dtype == np.int8 and cells.shape == (12,)
    assert cells.min() == 0 and cells.max() == 100
    assert cells[np.argmin(r)] == 0 and cells[np.argmax(r)] == 100
    expected = np.rint(100 * (r - r.min()) / (r.max() - r.min()))
    np.testing.assert_array_equal(cells, expected)
    # order preserved (monotone), constant reward -> 0
    assert np.all(np.diff(cells[np.argsort(r)]) >= 0)
    np.testing.assert_array_equal(reward_map_cells(np.full(5, 3.0)), np.zeros(5))
    with pytest.raises(ValueError, match='non-empty finite 1-D'):
        reward_map_cells(np.array([1.0, np.nan]))


def test_workspace_map_samples_the_continuous_reward_field():
    """A continuous task's map: theta . phi at cell centres (zero velocity and action)."""
    from elirl_ros.core.continuous import make_task
    from elirl_ros.node.reward_map import WORKSPACE_CELLS, workspace_map
    task = make_task('point_mass', [0.1, 0.5], 'gaussian_bumps+control_cost+goal_distance',
                     [2, -1.0, 0.0, 1.0, 0.5, 0.3, 0.2, 2.0, 0.0])
    wmap = workspace_map(task)
    g = wmap.geometry
    assert max(g.width, g.height) == WORKSPACE_CELLS and g.resolution > 0
    # the box covers the bumps (+- 2 widths) and the goal, with a margin
    assert g.origin_x < -1.6 and g.origin_x + g.width * g.resolution > 2.0
    assert g.origin_y < -0.6 and g.origin_y + g.height * g.resolution > 0.9
    theta = np.array([1.0, -2.0, 0.5, 0.3])
    r = wmap.state_rewards(theta)
    assert r.shape == (g.width * g.height,)
    # cell (i, j) (x fastest) is the reward at its centre
    i, j = 7, 11
    x = g.origin_x + (i + 0.5) * g.resolution
    y = g.origin_y + (j + 0.5) * g.resolution
    phi = task.features.values(np.array([[x, y, 0.0, 0.0]]), np.zeros((1, 2)))[0]
    assert r[j * g.width + i] == pytest.approx(phi @ theta)
    cells = reward_map_cells(r)
    assert cells.min() == 0 and cells.max() == 100


def test_workspace_map_without_places_is_the_unit_box():
    from elirl_ros.core.continuous import make_task
    from elirl_ros.node.reward_map import workspace_map
    g = workspace_map(make_task('unicycle', [0.1], 'control_cost', []), cells=10).geometry
    assert (g.width, g.height) == (10, 10)
    assert g.origin_x == pytest.approx(-1.2) and g.resolution == pytest.approx(0.24)
