"""
Pictures of ``make demo`` and the navigation experiment, built so a person can read them.

* :func:`reward_maps_figure` -- true vs learned reward maps of tabular tasks
  (``reward_maps.png``): labelled grid axes, the demonstrations drawn and named
  in a legend, a colour scale shared by the panels of a task or one per panel
  (the colour bar says which), the tasks shown named in the title.
* :func:`evd_curve_figure` -- mean EVD against the number of tasks seen, with
  standard-error bars (``evd_vs_tasks.png``), at least 900 x 500 px.
* :func:`reward_fields_figure` -- true and learned reward fields of continuous
  (navigation) tasks with demonstrated and re-planned paths (``reward_fields.png``).

No ROS, no pyplot: figures are :class:`matplotlib.figure.Figure` objects drawn by
the Agg canvas (:func:`save`), so building one changes no global state and needs
no display. Every text is at least :data:`FONT_SIZE` points.
"""

from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

#: Font size (points) of every text in the pictures.
FONT_SIZE = 10
#: Resolution of the PNGs (pixels per inch).
DPI = 100
#: Colour scales of the reward pictures: one per task (row) or one per panel.
SCALES = ('task', 'panel')

_STYLE = {'font.size': FONT_SIZE, 'axes.titlesize': FONT_SIZE, 'axes.labelsize': FONT_SIZE,
          'xtick.labelsize': FONT_SIZE, 'ytick.labelsize': FONT_SIZE,
          'legend.fontsize': FONT_SIZE, 'figure.titlesize': FONT_SIZE + 1}
_LEGEND_FACE = '0.6'       # grey, so that white demonstration paths show in the legend


def _outlined():
    """Return path effects that draw a white path with a dark outline (visible on yellow)."""
    from matplotlib import patheffects
    return [patheffects.Stroke(linewidth=3.0, foreground='0.15'), patheffects.Normal()]


def select_tasks(n_tasks: int, n_maps: int) -> list:
    """
    Choose which of ``n_tasks`` tasks (stream positions) to draw.

    Parameters
    ----------
    n_tasks : int
        Number of tasks in the stream.
    n_maps : int
        How many to draw (``--maps``); ``n_maps >= n_tasks`` draws every task,
        ``n_maps <= 0`` none.

    Returns
    -------
    list of int
        Positions spread evenly over the stream, first and last included (early
        tasks had little transfer yet, late ones the most).

    """
    if n_maps <= 0 or n_tasks <= 0:
        return []
    if n_maps >= n_tasks:
        return list(range(n_tasks))
    if n_maps == 1:
        return [0]
    return sorted({int(i) for i in np.round(np.linspace(0, n_tasks - 1, n_maps))})


def describe_selection(positions: Sequence[int], n_tasks: Optional[int] = None,
                       option: str = '') -> str:
    """
    Name the tasks a picture shows, for its title.

    Parameters
    ----------
    positions : sequence of int
        Stream positions of the tasks drawn (0-based).
    n_tasks : int, optional
        Number of tasks in the stream; unknown: the title says only which are shown.
    option : str
        The command-line option that chose them (e.g. ``'--maps 3'``), or empty.

    Returns
    -------
    str
        ``'tasks 0, 8, 15 of 16 (--maps 3)'`` or ``'all 16 tasks (--maps 16)'``.

    """
    positions = list(positions)
    if n_tasks is not None and positions == list(range(n_tasks)):
        text = f'all {n_tasks} tasks'
    else:
        word = 'task' if len(positions) == 1 else 'tasks'
        text = f'{word} {", ".join(str(p) for p in positions)}'
        if n_tasks is not None:
            text += f' of {n_tasks}'
    return f'{text} ({option})' if option else text


def _figure(width: float, height: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(width, height), dpi=DPI, layout='constrained')


def _style():
    import matplotlib
    rc: Any = _STYLE        # matplotlib types its keys as a Literal of every rc name
    return matplotlib.rc_context(rc)


def save(fig, path: str) -> str:
    """
    Write ``fig`` as a PNG at :data:`DPI` to ``path``.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        A figure of this module.
    path : str
        Output file.

    Returns
    -------
    str
        ``path``.

    """
    with _style():
        fig.savefig(path, dpi=DPI)
    return path


def _centred(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    return r - r.mean()


def _scale_label(scale: str, centred: bool = True) -> str:
    what = 'reward - its mean' if centred else 'reward'
    if scale == 'task':
        return f'{what}\n(one scale per task)'
    return f'{what}, scaled to [-1, 1]\n(one scale per panel)' if centred else \
        f'{what}\n(one scale per panel)'


def reward_maps_figure(task_ids: Sequence[str], features: Mapping[str, np.ndarray],
                       thetas: Mapping[str, Mapping[str, np.ndarray]],
                       demos: Optional[Mapping[str, Sequence]] = None,
                       evd: Optional[Mapping[str, Mapping[str, float]]] = None, *,
                       positions: Optional[Sequence[int]] = None,
                       n_tasks: Optional[int] = None, option: str = '',
                       scale: str = 'task'):
    """
    Draw true and learned reward maps of tabular tasks, one row per task.

    Grid tasks (the number of states a square: Objectworld, ``s = y * side + x``)
    are images over the grid (x and y in cells) with the demonstrations drawn on
    them as white paths (start: circle, end: square; paths of one task are offset
    a little so that they stay apart); other tasks (Highway) are r(s) against the
    state index with the demonstrated states marked. Rewards are drawn minus their
    mean (a constant shift changes no policy). ``scale='task'``: the panels of a
    task share one colour scale (one colour bar per row), so the sizes of the
    rewards compare (soft policies depend on them); ``scale='panel'``: each panel
    is scaled to [-1, 1] on its own (shapes only).

    Parameters
    ----------
    task_ids : sequence of str
        The tasks to draw, in row order.
    features : mapping of str to ndarray of shape (S, d)
        Each task's state features.
    thetas : mapping of str to mapping of str to ndarray of shape (d,)
        Reward weights by method name (column order; the first is the true reward)
        and task.
    demos : mapping of str to sequence of (states, actions), optional
        Each task's demonstrations.
    evd : mapping of str to mapping of str to float, optional
        Each task's EVD by method name, shown in the titles of learned rewards.
    positions : sequence of int, optional
        Stream position of each task drawn (default 0, 1, ...), for the titles.
    n_tasks : int, optional
        Number of tasks in the stream, for the title (default: not said).
    option : str
        The option that chose the tasks, named in the title (``'--maps 3'``).
    scale : str
        ``'task'`` or ``'panel'``, see above.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (:func:`save` writes it).

    """
    if scale not in SCALES:
        raise ValueError(f'scale must be one of {SCALES}, not {scale!r}')
    from matplotlib.lines import Line2D
    task_ids = list(task_ids)
    positions = list(range(len(task_ids))) if positions is None else list(positions)
    names = list(thetas)
    demos = demos or {}
    rows, cols = max(1, len(task_ids)), len(names)
    any_grid = False
    with _style():
        fig = _figure(3.0 * cols + 1.3, 2.75 * rows + 1.3)
        axes = fig.subplots(rows, cols, squeeze=False)
        for i, (t, pos) in enumerate(zip(task_ids, positions)):
            F = np.asarray(features[t])
            side = int(round(np.sqrt(F.shape[0])))
            grid = side * side == F.shape[0]
            any_grid |= grid
            maps = [_centred(F @ np.asarray(thetas[name][t])) for name in names]
            top = max(float(np.abs(m).max()) for m in maps) or 1.0
            if scale == 'panel':
                maps = [m / (float(np.abs(m).max()) or 1.0) for m in maps]
                top = 1.0
            image = None
            for j, (name, r) in enumerate(zip(names, maps)):
                ax = axes[i, j]
                title = f'task {pos} ({t}): {name}' if j == 0 else name
                if evd is not None and name in evd.get(t, {}):
                    title += f', EVD {evd[t][name]:.3f}'
                ax.set_title(title)
                if grid:
                    image = _grid_panel(ax, r, side, top, demos.get(t, ()))
                else:
                    _strip_panel(ax, r, top, demos.get(t, ()), scale)
            if image is not None:
                fig.colorbar(image, ax=list(axes[i]), shrink=0.9, label=_scale_label(scale))
        for ax in axes.ravel()[len(task_ids) * cols:]:
            ax.set_axis_off()
        if any_grid:
            handles = [Line2D([], [], color='w', lw=1.5, path_effects=_outlined(),
                              label='demonstration (cells in order)'),
                       Line2D([], [], ls='', marker='o', mfc='w', mec='k', ms=6,
                              label='start of a demonstration'),
                       Line2D([], [], ls='', marker='s', mfc='w', mec='k', ms=6,
                              label='end of a demonstration')]
        else:
            handles = [Line2D([], [], ls='', marker='.', color='tab:red', ms=8,
                              label='demonstrated state')]
        legend = fig.legend(handles=handles, loc='outside lower center', ncol=len(handles),
                            facecolor=_LEGEND_FACE, framealpha=1.0)
        legend.get_frame().set_edgecolor('0.3')
        how = 'one colour scale per task' if scale == 'task' else 'one colour scale per panel'
        fig.suptitle(f'True vs learned reward maps: '
                     f'{describe_selection(positions, n_tasks, option)}\n'
                     f'reward minus its mean, {how}; EVD: expected value difference, '
                     f'lower is better')
    return fig


def _grid_panel(ax, r, side, top, task_demos):
    image = ax.imshow(r.reshape(side, side), cmap='viridis', vmin=-top, vmax=top,
                      interpolation='nearest', origin='lower',
                      extent=(-0.5, side - 0.5, -0.5, side - 0.5))
    step = max(1, int(np.ceil(side / 8)))
    ax.set_xticks(range(0, side, step))
    ax.set_yticks(range(0, side, step))
    ax.set_xlabel('x (cell)')
    ax.set_ylabel('y (cell)')
    m = len(task_demos)
    for k, (states, _) in enumerate(task_demos):
        y, x = np.divmod(np.asarray(states, dtype=int), side)
        off = 0.0 if m < 2 else 0.3 * (k / (m - 1) - 0.5)
        x, y = x + off, y + off
        ax.plot(x, y, '-', color='w', lw=1.5, path_effects=_outlined())
        ax.plot(x[:1], y[:1], 'o', mfc='w', mec='k', ms=6)
        ax.plot(x[-1:], y[-1:], 's', mfc='w', mec='k', ms=6)
    return image


def _strip_panel(ax, r, top, task_demos, scale):
    ax.plot(np.arange(r.size), r, lw=0.8, color='tab:blue')
    seen = [np.asarray(s, dtype=int) for s, _ in task_demos]
    visited = np.unique(np.concatenate(seen)) if seen else np.zeros(0, int)
    if visited.size:
        ax.plot(visited, r[visited], '.', color='tab:red', ms=5)
    ax.set_ylim(-1.05 * top, 1.05 * top)
    ax.set_xlabel('state index')
    ax.set_ylabel(_scale_label(scale).replace('\n', ' '))


def curve_points(per_n: Sequence[tuple]) -> list:
    """
    Summarise per-task EVDs into points of an EVD curve.

    Parameters
    ----------
    per_n : sequence of (int, sequence of float, ...)
        ``(n, EVDs of method 1 over the n tasks, EVDs of method 2, ...)``.

    Returns
    -------
    list of tuple
        ``(n, (mean, se), (mean, se), ...)``; the standard error is
        ``std(ddof=1) / sqrt(count)``, NaN for a single task (no error bar).

    """
    out = []
    for n, *series in per_n:
        stats = []
        for values in series:
            v = np.asarray(values, dtype=float)
            se = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float('nan')
            stats.append((float(np.mean(v)), se))
        out.append((n, *stats))
    return out


def evd_curve_figure(points: Sequence[tuple], labels: Sequence[str], *,
                     ylabel: str = 'mean soft EVD (lower is better)',
                     xlabel: str = 'tasks seen',
                     title: str = 'EVD of the tasks seen so far against their number',
                     error: str = 'standard error over the tasks seen (one ordering)'):
    """
    Draw mean EVD against the number of tasks seen, one line per method, with error bars.

    Parameters
    ----------
    points : sequence of tuple
        ``(n, (mean, se), (mean, se), ...)`` as :func:`curve_points` returns; a NaN
        standard error draws no bar. The methods are drawn a little apart along x.
    labels : sequence of str
        One legend label per method, in the order of ``points``' pairs.
    ylabel, xlabel, title : str
        Axis labels and title.
    error : str
        What the error bars are, written into the title ("mean +- ...").

    Returns
    -------
    matplotlib.figure.Figure
        A 9 x 5.2 in figure (900 x 520 px at :data:`DPI`).

    """
    from matplotlib.ticker import MaxNLocator
    n = [p[0] for p in points]
    with _style():
        fig = _figure(9.0, 5.2)
        ax = fig.subplots()
        for k, (label, fmt) in enumerate(zip(labels, ('o-', 's--', '^:', 'd-.'))):
            mean = [p[k + 1][0] for p in points]
            se = [p[k + 1][1] for p in points]
            dodge = 0.1 * (k - (len(labels) - 1) / 2)   # so that the bars stay apart
            ax.errorbar(np.asarray(n, dtype=float) + dodge, mean,
                        yerr=np.nan_to_num(se, nan=0.0), fmt=fmt, ms=5, capsize=3, lw=1.5,
                        label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.set_title(f'{title}\nmean \u00b1 {error}')
        ax.legend()
    return fig


def reward_fields_figure(fields: Dict[str, Any], *, scale: str = 'panel'):
    """
    Draw true and learned reward fields of continuous tasks with their paths.

    One row per task, one column per reward (``fields['theta']``'s order); each
    panel is the reward over positions at zero velocity and action, titled with
    the reward and its continuous EVD on that task, with the demonstrated paths
    (white) and the paths planned under that reward from the held-out starts
    (black, dashed; a dot at the start). ``scale='panel'`` (default): each panel
    has its own colour bar of the reward (planning is unchanged by a positive
    scale, so shapes are what matter); ``scale='task'``: the panels of a task share
    one colour scale (reward minus its mean) and one colour bar.

    Parameters
    ----------
    fields : dict
        ``lin`` (grid coordinates), ``grid_features`` (features of the grid's
        positions), ``tasks`` (the NavigationTask records drawn), ``evaluator``
        (plans and EVDs: ``_plan(task, theta)``, ``evd(index, theta)``), ``theta``
        (reward name -> one theta per task drawn); optional ``indices`` (each
        task's index in the evaluator, default 0, 1, ...), ``n_tasks`` (tasks in
        the stream, for the title) and ``option`` (what chose them,
        for the title, e.g. ``'--maps 3'``).
    scale : str
        ``'panel'`` or ``'task'``, see above.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (:func:`save` writes it).

    """
    if scale not in SCALES:
        raise ValueError(f'scale must be one of {SCALES}, not {scale!r}')
    from matplotlib.lines import Line2D

    from elirl_ros.core.continuous import rollout

    tasks = list(fields['tasks'])
    ev = fields['evaluator']
    indices = list(fields.get('indices', range(len(tasks))))
    n_tasks = fields.get('n_tasks')
    lin, feats = fields['lin'], fields['grid_features']
    names = list(fields['theta'])
    n = len(lin)
    extent = (lin[0], lin[-1], lin[0], lin[-1])
    with _style():
        fig = _figure(3.6 * len(names) + (1.0 if scale == 'task' else 0.0),
                      3.3 * max(1, len(tasks)) + 1.3)
        axes = fig.subplots(max(1, len(tasks)), len(names), squeeze=False)
        for r, (t, index) in enumerate(zip(tasks, indices)):
            thetas = [np.asarray(fields['theta'][name][r]) for name in names]
            values = [(feats @ th).reshape(n, n) for th in thetas]
            if scale == 'task':
                values = [v - v.mean() for v in values]
                top = max(float(np.abs(v).max()) for v in values) or 1.0
            image = None
            for c, (name, theta, field) in enumerate(zip(names, thetas, values)):
                ax = axes[r, c]
                lim = dict(vmin=-top, vmax=top) if scale == 'task' else {}
                image = ax.imshow(field, origin='lower', extent=extent, cmap='viridis', **lim)
                if scale == 'panel':
                    fig.colorbar(image, ax=ax, shrink=0.85,
                                 label='reward' if c == len(names) - 1 else None)
                for xs, _ in t.demos:
                    ax.plot(xs[:, 0], xs[:, 1], color='w', lw=1.8, path_effects=_outlined())
                planned = ev._plan(t, theta)
                for x0, u in zip(t.eval_starts, planned.actions):
                    path_xy = rollout(t.task, x0, u)
                    ax.plot(path_xy[:, 0], path_xy[:, 1], color='k', lw=1.0, ls='--')
                    ax.plot(x0[0], x0[1], 'ko', ms=4)
                ax.set_xlim(lin[0], lin[-1])
                ax.set_ylim(lin[0], lin[-1])
                head = f'task {indices[r]} ({t.task_id}): {name}' if c == 0 else name
                ax.set_title(f'{head}\nEVD {ev.evd(index, theta):.2f}')
                ax.set_xlabel('x (position)')
                ax.set_ylabel('y (position)')
            if scale == 'task' and image is not None:
                fig.colorbar(image, ax=list(axes[r]), shrink=0.9, label=_scale_label('task'))
        handles = [Line2D([], [], color='w', lw=1.8, path_effects=_outlined(),
                          label='demonstrated path'),
                   Line2D([], [], color='k', lw=1.0, ls='--', marker='o', ms=4,
                          label='planned under this reward from a held-out start (dot)')]
        legend = fig.legend(handles=handles, loc='outside lower center', ncol=2,
                            facecolor=_LEGEND_FACE, framealpha=1.0)
        legend.get_frame().set_edgecolor('0.3')
        how = ('one colour scale per panel' if scale == 'panel'
               else 'reward minus its mean, one colour scale per task')
        fig.suptitle(f'Navigation reward fields: '
                     f'{describe_selection(indices, n_tasks, fields.get("option", ""))}\n'
                     f'reward at zero velocity and action, {how}; EVD: true return lost by '
                     f'planning under the reward (lower is better)')
    return fig


def plot_reward_fields(fields: Dict[str, Any], path: str, scale: str = 'panel') -> str:
    """
    Write :func:`reward_fields_figure` of ``fields`` to the PNG ``path``.

    Parameters
    ----------
    fields : dict
        As :func:`reward_fields_figure` takes.
    path : str
        Output file.
    scale : str
        ``'panel'`` or ``'task'``.

    Returns
    -------
    str
        ``path``.

    """
    return save(reward_fields_figure(fields, scale=scale), path)
