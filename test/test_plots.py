"""
The pictures (elirl_ros.plots, as make demo draws them) stay readable.

Each figure is built from small synthetic inputs and checked for what a person
needs to read it: labelled axes, a legend naming the demonstrations, colour bars
saying which colour scale they use, error bars, a title naming the tasks shown,
fonts of at least 10 pt, a PNG of at least the target size and no large empty
band (the longest run of blank rows or columns).
"""

import types

import numpy as np
import pytest

pytest.importorskip('matplotlib')

from matplotlib.container import ErrorbarContainer  # noqa: E402
from matplotlib.text import Text  # noqa: E402

from elirl_ros import demo, plots  # noqa: E402


def _png(fig, path):
    import matplotlib.image
    plots.save(fig, str(path))
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    return matplotlib.image.imread(str(path))[..., :3]


def _longest_blank(image, axis):
    """Return the longest run of all-white rows (``axis=1``) or columns (``axis=0``)."""
    full = (image > 0.99).all(axis=2).all(axis=axis)
    best = run = 0
    for blank in full:
        run = run + 1 if blank else 0
        best = max(best, run)
    return best


def _assert_tight(image, fraction=0.08):
    h, w = image.shape[:2]
    assert _longest_blank(image, 1) < fraction * h, 'an empty horizontal band'
    assert _longest_blank(image, 0) < fraction * w, 'an empty vertical band'


def _assert_fonts(fig, size=plots.FONT_SIZE):
    small = [(t.get_text(), t.get_fontsize()) for t in fig.findobj(Text)
             if t.get_visible() and t.get_text().strip() and t.get_fontsize() < size]
    assert not small, small


def _panels(fig):
    """Return the axes that hold a reward (not colour bars, not switched off)."""
    return [ax for ax in fig.axes if ax.axison and (ax.images or ax.lines)]


def _grid_inputs(n_tasks=3, side=4, d=3, seed=0):
    rng = np.random.default_rng(seed)
    ids = [f'task-{i:03d}' for i in range(n_tasks)]
    features = {t: rng.normal(size=(side * side, d)) for t in ids}
    thetas = {name: {t: rng.normal(size=d) * scale for t in ids}
              for name, scale in (('true', 1.0), ('ELIRL', 2.0), ('MaxEnt', 0.5))}
    demos = {t: [(np.array([0, 1, 5, 6]), np.zeros(4, int)),
                 (np.array([15, 14, 10]), np.zeros(3, int))] for t in ids}
    evd = {t: {'ELIRL': 0.5, 'MaxEnt': 1.5} for t in ids}
    return ids, features, thetas, demos, evd


def test_select_and_describe_tasks():
    assert plots.select_tasks(16, 3) == [0, 8, 15]
    assert plots.select_tasks(16, 1) == [0]
    assert plots.select_tasks(16, 16) == plots.select_tasks(16, 99) == list(range(16))
    assert plots.select_tasks(16, 0) == [] and plots.select_tasks(0, 3) == []
    assert len(plots.select_tasks(16, 5)) == 5
    assert plots.describe_selection([0, 8, 15], 16, '--maps 3') == \
        'tasks 0, 8, 15 of 16 (--maps 3)'
    assert plots.describe_selection(range(4), 4, '--maps 9') == 'all 4 tasks (--maps 9)'
    assert plots.describe_selection([2], 4) == 'task 2 of 4'
    assert plots.describe_selection([0, 1]) == 'tasks 0, 1'


@pytest.mark.parametrize('scale', plots.SCALES)
def test_reward_maps_are_readable(tmp_path, scale):
    ids, features, thetas, demos, evd = _grid_inputs(n_tasks=3)
    fig = plots.reward_maps_figure(ids, features, thetas, demos, evd, positions=[0, 8, 15],
                                   n_tasks=16, option='--maps 3', scale=scale)
    title = fig._suptitle.get_text()
    assert 'tasks 0, 8, 15 of 16 (--maps 3)' in title
    assert f'one colour scale per {scale}' in title
    panels = _panels(fig)
    assert len(panels) == 9
    for ax in panels:
        assert ax.get_xlabel() == 'x (cell)' and ax.get_ylabel() == 'y (cell)'
        assert len(ax.get_xticks()) and len(ax.get_yticks())
    assert 'ELIRL, EVD 0.500' in [ax.get_title() for ax in panels]
    assert any('task 8 (task-001): true' == ax.get_title() for ax in panels)
    legend, = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert any('demonstration' in label for label in labels)
    assert any('start' in label for label in labels) and any('end' in label for label in labels)
    # one colour bar per task, saying which scale; the panels of a task share the limits
    bars = [im.colorbar for ax in panels for im in ax.images if im.colorbar is not None]
    assert len(bars) == 3
    for bar in bars:
        assert f'one scale per {scale}' in bar.ax.get_ylabel()
    for row in range(3):
        limits = {ax.images[0].get_clim() for ax in panels[3 * row:3 * row + 3]}
        assert len(limits) == 1
        if scale == 'panel':
            assert limits == {(-1.0, 1.0)}
    # the demonstrations are drawn on every panel: two paths, starts and ends
    assert all(len(ax.lines) == 6 for ax in panels)
    _assert_fonts(fig)
    image = _png(fig, tmp_path / 'maps.png')
    assert image.shape[1] >= 800
    _assert_tight(image)


def test_every_task_fits_and_strip_tasks_are_labelled(tmp_path):
    ids, features, thetas, demos, evd = _grid_inputs(n_tasks=6)
    fig = plots.reward_maps_figure(ids, features, thetas, demos, evd, n_tasks=6,
                                   option='--maps 6')
    assert 'all 6 tasks (--maps 6)' in fig._suptitle.get_text()
    assert len(_panels(fig)) == 18
    _assert_tight(_png(fig, tmp_path / 'all.png'))
    rng = np.random.default_rng(1)
    strip = {'strip': rng.normal(size=(12, 3))}            # 12 states: not a square grid
    thetas = {name: {'strip': rng.normal(size=3)} for name in ('true', 'ELIRL', 'MaxEnt')}
    fig = plots.reward_maps_figure(['strip'], strip, thetas,
                                   {'strip': [(np.array([0, 3, 5]), np.zeros(3, int))]})
    for ax in _panels(fig):
        assert ax.get_xlabel() == 'state index' and 'reward' in ax.get_ylabel()
    assert 'demonstrated state' in [t.get_text() for t in fig.legends[0].get_texts()]
    assert 'task 0 (strip): true' in [ax.get_title() for ax in fig.axes]
    with pytest.raises(ValueError, match='scale'):
        plots.reward_maps_figure(['strip'], strip, thetas, scale='global')


def test_curve_points_are_means_and_standard_errors():
    (n1, e1, m1), (n3, e3, m3) = plots.curve_points([(1, [2.0], [3.0]),
                                                     (3, [1.0, 2.0, 6.0], [0.0, 0.0, 3.0])])
    assert (n1, n3) == (1, 3)
    assert e1[0] == 2.0 and np.isnan(e1[1]) and m1[0] == 3.0
    assert e3[0] == pytest.approx(3.0)
    assert e3[1] == pytest.approx(np.std([1.0, 2.0, 6.0], ddof=1) / np.sqrt(3))
    assert m3 == pytest.approx((1.0, np.sqrt(3.0) / np.sqrt(3)))


def test_evd_curve_has_error_bars_at_a_readable_size(tmp_path):
    per_task = [(1, [5.0], [5.5]), (2, [2.0, 3.0], [2.5, 4.0]),
                (3, [1.0, 2.0, 0.5], [2.0, 3.0, 1.0])]
    fig = plots.evd_curve_figure(plots.curve_points(per_task), ['ELIRL', 'MaxEnt'],
                                 error='standard error over the tasks seen (one ordering)')
    ax, = fig.axes
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 2 and all(c.has_yerr for c in bars)
    assert ax.get_xlabel() == 'tasks seen' and 'EVD' in ax.get_ylabel()
    assert 'standard error' in ax.get_title()
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ['ELIRL', 'MaxEnt']
    _assert_fonts(fig)
    image = _png(fig, tmp_path / 'curve.png')
    assert image.shape[1] >= 800 and image.shape[0] >= 450
    _assert_tight(image)


def test_the_demo_draws_its_curve_with_error_bars(tmp_path, monkeypatch):
    made = []
    real = plots.evd_curve_figure

    def spy(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]
    monkeypatch.setattr(plots, 'evd_curve_figure', spy)
    demo._plot_evd_curve(str(tmp_path / 'evd_vs_tasks.png'),
                         [(1, [5.0], [5.5]), (2, [2.0, 3.0], [2.5, 4.0])])
    ax, = made[0].axes
    assert sum(isinstance(c, ErrorbarContainer) for c in ax.containers) == 2
    assert "one ordering: the bag's" in ax.get_title()
    assert 'ELIRL' in ax.get_legend().get_texts()[0].get_text()


class _Evaluator:
    """Stand-in for the navigation evaluator: straight plans, a fixed EVD."""

    def _plan(self, task, theta):
        return types.SimpleNamespace(actions=[np.zeros((5, 2)) for _ in task.eval_starts])

    def evd(self, index, theta):
        return 0.25 * index


@pytest.mark.parametrize('scale', plots.SCALES)
def test_reward_fields_are_readable(tmp_path, monkeypatch, scale):
    import elirl_ros.core.continuous as continuous
    monkeypatch.setattr(continuous, 'rollout',
                        lambda task, x0, u: np.asarray(x0)[None, :2] + np.linspace(0, 0.5, 6)
                        [:, None])
    n, rng = 9, np.random.default_rng(2)
    lin = np.linspace(-1.0, 1.0, n)
    records = [types.SimpleNamespace(task_id=f'nav{i:03d}', task=None,
                                     demos=[(rng.normal(size=(6, 4)), rng.normal(size=(5, 2)))],
                                     eval_starts=[np.zeros(4), np.ones(4) * 0.5])
               for i in (0, 7)]
    fields = {'lin': lin, 'grid_features': rng.normal(size=(n * n, 3)), 'tasks': records,
              'evaluator': _Evaluator(), 'indices': [0, 7], 'n_tasks': 8, 'option': '--maps 2',
              'theta': {name: [rng.normal(size=3) for _ in records]
                        for name in ('true', 'single-task AME-IRL', 'ELIRL')}}
    fig = plots.reward_fields_figure(fields, scale=scale)
    assert 'tasks 0, 7 of 8 (--maps 2)' in fig._suptitle.get_text()
    assert f'one colour scale per {scale}' in fig._suptitle.get_text()
    panels = _panels(fig)
    assert len(panels) == 6
    for ax in panels:
        assert ax.get_xlabel().startswith('x') and ax.get_ylabel().startswith('y')
    assert 'EVD 1.75' in panels[3].get_title() and 'task 7 (nav007)' in panels[3].get_title()
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert 'demonstrated path' in labels and any('held-out start' in x for x in labels)
    bars = [im.colorbar for ax in panels for im in ax.images if im.colorbar is not None]
    assert len(bars) == (6 if scale == 'panel' else 2)
    if scale == 'task':
        assert all('one scale per task' in b.ax.get_ylabel() for b in bars)
        assert len({ax.images[0].get_clim() for ax in panels[:3]}) == 1
    _assert_fonts(fig)
    image = _png(fig, tmp_path / 'fields.png')
    assert image.shape[1] >= 800
    _assert_tight(image)
    path = plots.plot_reward_fields(fields, str(tmp_path / 'again.png'), scale=scale)
    assert path.endswith('again.png')
