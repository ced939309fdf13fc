"""
The reward of a grid or continuous task as a ``nav_msgs/OccupancyGrid`` (``reward_map``).

A discrete task whose ``TaskDescription`` gives a grid geometry (``grid_width *
grid_height == num_states``; state s is cell x = s % grid_width, y = s //
grid_width) has its per-state reward r = F theta (spec 1: r(s) = phi(s)^T
theta_t) drawn as a map RViz and Foxglove show directly.

A continuous task (``kind`` 1, a :class:`~elirl_ros.core.continuous.ContinuousTask`
whose state starts with a position ``(x, y)``) has its reward field drawn the same
way (:class:`WorkspaceMap`): r(cell) = theta^T phi(state, 0) at each cell centre of a
grid over the task's workspace, the other state entries (velocity, heading) and
the action zero, as in ``results/navigation/reward_fields.png``.  The workspace is
the box around what the features name (each bump's centre +- 2 widths, the goal)
with a 10 % margin, or [-1, 1]^2 when they name no place; square cells,
:data:`WORKSPACE_CELLS` along the longer side.

Scaling (OccupancyGrid cells are int8 in 0..100): cell s = round(100 (r(s) -
min r) / (max r - min r)), so 0 is the task's lowest reward and 100 its highest
(a constant reward maps to 0). The absolute values are in ``get_task_reward``'s
``state_rewards``. Numpy only here; the message is filled by the caller's
classes (:func:`fill_reward_map`), so this module imports no ROS package.
"""

import math
from typing import Any, List, NamedTuple

import numpy as np


class GridGeometry(NamedTuple):
    """A task's grid: width x height cells of resolution metres from (origin_x, origin_y)."""

    width: int
    height: int
    resolution: float
    origin_x: float
    origin_y: float


def grid_geometry(msg: Any) -> 'GridGeometry | None':
    """
    Return a TaskDescription's grid geometry, or None when it declares none.

    Raises
    ------
    ValueError
        If it declares a grid whose cells are not its states (``grid_width *
        grid_height != num_states``) or a negative / non-finite resolution.

    """
    w, h = int(msg.grid_width), int(msg.grid_height)
    if w == 0 and h == 0:
        return None
    if w * h != int(msg.num_states):
        raise ValueError(f'grid_width * grid_height must equal num_states; got {w} * {h} != '
                         f'{int(msg.num_states)}')
    res = float(msg.grid_resolution)
    if not np.isfinite(res) or res < 0:
        raise ValueError(f'grid_resolution must be a finite number >= 0 (0 = 1.0); got {res}')
    return GridGeometry(w, h, res or 1.0, float(msg.grid_origin_x), float(msg.grid_origin_y))


def reward_map_cells(state_rewards: np.ndarray) -> np.ndarray:
    """
    Scale per-state rewards, shape (S,), to OccupancyGrid cells, int8 of shape (S,).

    cell = round(100 (r - min r) / (max r - min r)); all equal -> 0.
    """
    r = np.asarray(state_rewards, dtype=np.float64)
    if r.ndim != 1 or r.size == 0 or not np.all(np.isfinite(r)):
        raise ValueError(f'state_rewards must be a non-empty finite 1-D array; got shape '
                         f'{r.shape}')
    span = r.max() - r.min()
    if span <= 0:
        return np.zeros(r.size, dtype=np.int8)
    return np.rint(100.0 * (r - r.min()) / span).astype(np.int8)


def fill_reward_map(msg: Any, geometry: GridGeometry, state_rewards: np.ndarray,
                    frame_id: str, stamp: Any) -> Any:
    """
    Fill a ``nav_msgs/OccupancyGrid`` with the scaled reward map (returns ``msg``).

    ``stamp`` is a ``builtin_interfaces/Time`` (header stamp and map_load_time).
    """
    import array

    cells = reward_map_cells(state_rewards)
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    msg.info.map_load_time = stamp
    msg.info.resolution = float(geometry.resolution)
    msg.info.width, msg.info.height = int(geometry.width), int(geometry.height)
    msg.info.origin.position.x = float(geometry.origin_x)
    msg.info.origin.position.y = float(geometry.origin_y)
    msg.info.origin.orientation.w = 1.0
    msg.data = array.array('b', cells.tobytes())
    return msg


#: Cells along the longer side of a continuous task's workspace map.
WORKSPACE_CELLS = 60


class WorkspaceMap(NamedTuple):
    """A continuous task's map: its grid and the features at every cell (cells, d)."""

    geometry: GridGeometry
    features: np.ndarray

    def state_rewards(self, theta: np.ndarray) -> np.ndarray:
        """Return the reward at every cell, (width * height,), row-major from the origin."""
        out: np.ndarray = self.features @ np.asarray(theta, dtype=np.float64)
        return out


def workspace_map(task: Any, cells: int = WORKSPACE_CELLS) -> WorkspaceMap:
    """
    Sample a continuous task's features over its workspace (module docstring).

    Parameters
    ----------
    task : ContinuousTask
        Its state's first two entries are the position.
    cells : int
        Cells along the longer side.

    Returns
    -------
    WorkspaceMap

    """
    points: List[np.ndarray] = []
    for comp in task.features.components:
        if hasattr(comp, 'centres'):
            reach = 2.0 * np.asarray(comp.widths)[:, None]
            points += [comp.centres - reach, comp.centres + reach]
        if hasattr(comp, 'goal'):
            points.append(np.asarray(comp.goal, dtype=np.float64).reshape(1, 2))
    if points:
        pts = np.concatenate(points)
        low, high = pts.min(axis=0), pts.max(axis=0)
    else:
        low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    span = np.maximum(high - low, 1e-6)
    low, span = low - 0.1 * span, 1.2 * span
    res = float(span.max()) / int(cells)
    width, height = (max(1, int(math.ceil(float(v) / res - 1e-9))) for v in span)
    xs = low[0] + res * (np.arange(width) + 0.5)
    ys = low[1] + res * (np.arange(height) + 0.5)
    px, py = np.meshgrid(xs, ys, indexing='xy')        # row-major, x fastest
    states = np.zeros((width * height, task.state_dim))
    states[:, 0], states[:, 1] = px.ravel(), py.ravel()
    feats = task.features.values(states, np.zeros((width * height, task.action_dim)))
    return WorkspaceMap(GridGeometry(width, height, res, float(low[0]), float(low[1])),
                        np.ascontiguousarray(feats))
