"""
Every learning mode learns what it learned before the lifelong-learner seam (issue 27).

``test/data/mode_rewards.npz`` holds, for each mode of ``tools/mode_rewards.py``
(encodings ``paper``/``direct``/``map``, ``rho``, ``support_size``, cross-domain, the
exact Hessian; objectworld, highway and navigation sample bags), every task's theta,
code and alpha after replaying the bag and after ``reoptimize()``, and L: recorded
from the code before the seam (main at ae723e8). Today's code replays the same bags
and must agree within the portability rule's tolerance (``test/committed.py``) for
the mode: ``REPLAYED`` for the discrete bags, ``LEARNED`` for navigation.

The discrete replays run L-BFGS fits (capped at 50 iterations) whose path another
BLAS kernel changes: under OpenBLAS's Sandybridge kernel the arrays moved by up to
1.7e-2 of their scale against the Haswell recording, far beyond ``LEARNED`` and
within ``REPLAYED`` (5e-2), which still tells every two modes apart (they differ
by 0.37 or more: :func:`test_the_tolerance_tells_modes_apart`). The navigation
replays (AME-IRL) moved by 3e-13 and keep ``LEARNED``.
"""

import importlib.util
import os

import numpy as np
import pytest

from committed import LEARNED, REPLAYED, Mismatch, assert_close

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, 'test', 'data', 'mode_rewards.npz')


def _tool():
    spec = importlib.util.spec_from_file_location(
        'mode_rewards', os.path.join(ROOT, 'tools', 'mode_rewards.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MODES = list(_tool().MODES)


@pytest.fixture(scope='module')
def committed():
    with np.load(FIXTURE) as data:
        return {k: data[k] for k in data.files}


def _of(values, mode):
    return {k: v for k, v in values.items() if k.startswith(mode + '/')}


def test_fixture_covers_every_mode(committed):
    assert {k.split('/')[0] for k in committed} == set(MODES)


def tolerance(mode):
    """Return the comparison tolerance of ``mode`` (its bag's kind)."""
    return LEARNED if mode.startswith('navigation') else REPLAYED


@pytest.mark.parametrize('mode', MODES)
def test_mode_learns_what_it_learned_before_the_seam(mode, committed):
    now = _tool().mode_rewards(mode)
    expected = _of(committed, mode)
    assert sorted(now) == sorted(expected), 'tasks or stages differ from the fixture'
    for key in sorted(expected):
        assert_close(now[key], expected[key], what=key, **tolerance(mode))


@pytest.mark.parametrize('a,b', [('objectworld-paper', 'objectworld-exact'),
                                 ('objectworld-paper', 'objectworld-rho'),
                                 ('objectworld-rho', 'objectworld-support'),
                                 ('objectworld-paper', 'objectworld-map'),
                                 ('objectworld-paper', 'objectworld-direct')])
def test_the_tolerance_tells_modes_apart(a, b, committed):
    """Another mode's rewards fail the comparison: the tolerance is not too loose."""
    ta = _of(committed, a)
    tb = {k.replace(b, a, 1): v for k, v in _of(committed, b).items()}
    keys = [k for k in ta if k.endswith('/theta') and '/reoptimized/' not in k]
    with pytest.raises(Mismatch):
        for key in keys:
            assert_close(tb[key], ta[key], what=key, **tolerance(a))
