"""
mypy runs as a test (issue 8 item 5): the typed public API stays typed.

* ``elirl_ros/core/``, the engine (``elirl_ros/engine/`` or
  ``elirl_ros/engine.py``, whichever this tree has) and ``elirl_ros/bag/``:
  ``mypy --strict``;
* the rest of ``elirl_ros/``: ``mypy --check-untyped-defs``.

Configuration in ``mypy.ini`` (cache under ``.mypy_cache/``, gitignored, so a
re-run takes a few seconds).  mypy follows imports, so each run's errors are
attributed to the part whose files they are in; a part passes when none of the
errors are in its files.  ``py.typed`` ships (PEP 561).
"""

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, 'elirl_ros')
_ERROR = re.compile(r'^(?P<path>[^:\n]+\.py):\d+: error: ', re.MULTILINE)

pytest.importorskip('mypy', reason='mypy not installed (it is pinned in the dev env)')


def _engine_path():
    """Return the engine as a package (``engine/``) or a module (``engine.py``)."""
    for rel in ('elirl_ros/engine', 'elirl_ros/engine.py'):
        if os.path.exists(os.path.join(ROOT, rel)):
            return rel
    return None


def _run_mypy(flag, targets):
    """Run mypy and return ``{path: [error lines]}`` (paths relative to ROOT)."""
    proc = subprocess.run(
        [sys.executable, '-m', 'mypy', '--config-file', 'mypy.ini', flag,
         '--no-error-summary', '--no-color-output', *targets],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    if proc.returncode not in (0, 1) or 'error: ' not in proc.stdout and proc.returncode:
        raise AssertionError(f'mypy failed to run (exit {proc.returncode}):\n'
                             f'{proc.stdout}\n{proc.stderr}')
    errors = {}
    for line in proc.stdout.splitlines():
        m = _ERROR.match(line)
        if m:
            errors.setdefault(os.path.normpath(m.group('path')), []).append(line)
    return errors


@pytest.fixture(scope='module')
def strict_errors():
    engine = [_engine_path()] if _engine_path() else []
    return _run_mypy('--strict', ['elirl_ros/core', *engine, 'elirl_ros/bag'])


@pytest.fixture(scope='module')
def untyped_defs_errors():
    return _run_mypy('--check-untyped-defs', ['elirl_ros'])


def _errors_under(errors, prefix, exclude=()):
    prefix = os.path.normpath(prefix)
    out = []
    for path, lines in sorted(errors.items()):
        inside = path == prefix or path.startswith(prefix + os.sep)
        if inside and not any(path == e or path.startswith(e + os.sep) for e in exclude):
            out.extend(lines)
    return out


def test_core_is_strict_clean(strict_errors):
    errors = _errors_under(strict_errors, 'elirl_ros/core')
    assert not errors, 'mypy --strict on elirl_ros/core:\n' + '\n'.join(errors)


def test_engine_is_strict_clean(strict_errors):
    path = _engine_path()
    if path is None:
        pytest.skip('no elirl_ros/engine in this tree')
    errors = _errors_under(strict_errors, path)
    assert not errors, f'mypy --strict on {path}:\n' + '\n'.join(errors)


def test_bag_is_strict_clean(strict_errors):
    errors = _errors_under(strict_errors, 'elirl_ros/bag')
    assert not errors, 'mypy --strict on elirl_ros/bag:\n' + '\n'.join(errors)


REST = [
    pytest.param('elirl_ros/domains', id='domains'),
    pytest.param('elirl_ros/eval', id='eval'),
    pytest.param('elirl_ros/baselines', id='baselines'),
    pytest.param('elirl_ros/experiments', id='experiments'),
    pytest.param('elirl_ros/convert.py', id='convert'),
    pytest.param('elirl_ros/interfaces.py', id='interfaces'),
    pytest.param('elirl_ros/blas.py', id='blas'),
    pytest.param('elirl_ros/offline', id='offline'),
    pytest.param('elirl_ros/node', id='node'),
    pytest.param('elirl_ros/demo.py', id='demo'),
    pytest.param('elirl_ros/plots.py', id='plots'),
]


@pytest.mark.parametrize('part', REST)
def test_rest_passes_check_untyped_defs(untyped_defs_errors, part):
    if not os.path.exists(os.path.join(ROOT, part)):
        pytest.skip(f'{part} is not in this tree')
    errors = _errors_under(untyped_defs_errors, part)
    assert not errors, f'mypy --check-untyped-defs on {part}:\n' + '\n'.join(errors)


def test_every_module_is_covered():
    """Each top-level part of elirl_ros/ is checked by one of the tests above."""
    covered = {'core', 'engine', 'engine.py', 'bag', '__init__.py', 'py.typed', '__pycache__'}
    covered |= {os.path.basename(p.values[0]) for p in REST}
    missing = sorted(set(os.listdir(PKG)) - covered)
    assert not missing, f'parts of elirl_ros/ no type test names: {missing}'


def test_py_typed_ships():
    assert os.path.isfile(os.path.join(PKG, 'py.typed'))
    with open(os.path.join(ROOT, 'setup.py')) as fh:
        assert "'py.typed'" in fh.read()
