"""
Linters run as tests (as ament_flake8 / ament_pep257 would) over the whole package.

flake8 uses the project's ``setup.cfg`` (max line length 99); pydocstyle uses
ament_pep257's "ament" convention: every check except ``AMENT_PEP257_IGNORE``.
The paths in ``EXCLUDE`` (none at present) are not linted.
"""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOTS = ['elirl_ros', 'test', 'tools', 'benchmarks', 'launch', 'setup.py']

# EXCLUDE: paths (relative to the repository root) that are not linted. Empty:
# everything in ROOTS is flake8 and pep257 clean.
EXCLUDE = []

# ament_pep257's default ("ament") convention: all pydocstyle checks but these
# (ament_pep257.main._ament_ignore; checked against it below when installed).
AMENT_PEP257_IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107',
                       'D203', 'D212', 'D404']


def _excluded(rel):
    return any(rel == e or rel.startswith(e + '/') for e in EXCLUDE)


def python_files():
    """Return the linted ``.py`` files, relative to the root, sorted."""
    out = []
    for top in ROOTS:
        if top.endswith('.py'):
            out.append(top)
            continue
        for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, top)):
            rel_dir = os.path.relpath(dirpath, ROOT)
            dirnames[:] = [d for d in dirnames if not d.startswith(('.', '__'))
                           and not _excluded(os.path.join(rel_dir, d))]
            out += [os.path.join(rel_dir, f) for f in filenames if f.endswith('.py')]
    return sorted(f for f in out if not _excluded(f))


def test_lint_scope():
    files = python_files()
    assert 'setup.py' in files and 'test/test_lint.py' in files
    assert 'elirl_ros/core/mdp.py' in files and 'elirl_ros/node/learner.py' in files
    assert 'elirl_ros/experiments/protocol.py' in files
    assert 'benchmarks/bench_core.py' in files


def test_flake8_clean():
    pytest.importorskip('flake8', reason='flake8 not installed (it is in the dev env)')
    out = subprocess.run([sys.executable, '-m', 'flake8', '--config',
                          os.path.join(ROOT, 'setup.cfg'), '--max-line-length', '99',
                          *python_files()],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


def test_ament_ignore_list_matches_ament_pep257():
    main = pytest.importorskip('ament_pep257.main', reason='ament_pep257 not installed')
    assert sorted(main._ament_ignore) == AMENT_PEP257_IGNORE


def test_pep257_clean():
    pytest.importorskip('pydocstyle', reason='pydocstyle not installed (it is in the dev env)')
    # --match as ament_pep257 passes it: pydocstyle's default pattern skips test_*.py.
    out = subprocess.run([sys.executable, '-m', 'pydocstyle', r'--match=.*\.py',
                          '--ignore=' + ','.join(AMENT_PEP257_IGNORE), *python_files()],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize('path', ['package.xml', 'msg_schemas/package.xml'])
def test_package_xml_is_well_formed(path):
    import xml.etree.ElementTree as ET
    ET.parse(os.path.join(ROOT, path))
