"""
The documentation site (docs/): it builds with warnings as errors and says nothing internal.

``sphinx-build -W -b html docs OUT`` (what ``make docs`` runs) fails on a broken link
between pages, a link to a heading that moved, a page left out of the table of
contents and a docstring of the API reference that is not valid reStructuredText.
The README and the pages carry no development markers or references to the
project's tracker or to documents the repository does not ship.
"""

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, 'docs')


def _pages():
    """Return the README and every Markdown page under docs/ (paths relative to the root)."""
    out = ['README.md']
    for base, dirs, files in os.walk(DOCS):
        dirs[:] = sorted(d for d in dirs if not d.startswith(('_', '.')))
        out += sorted(os.path.relpath(os.path.join(base, f), ROOT) for f in files
                      if f.endswith('.md'))
    return out


@pytest.mark.slow
def test_sphinx_build_without_warnings(tmp_path):
    pytest.importorskip('sphinx', reason='sphinx is pinned in requirements.txt (make setup)')
    pytest.importorskip('myst_parser', reason='myst-parser is pinned in requirements.txt')
    pytest.importorskip('rclpy', reason='the API reference imports the node layer (rclpy)')
    out = tmp_path / 'html'
    proc = subprocess.run(
        [sys.executable, '-m', 'sphinx', '-W', '--keep-going', '-b', 'html', '-q',
         '-d', str(tmp_path / 'doctrees'), DOCS, str(out)],
        capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    for page in ('index', 'learner', 'parameters', 'algorithm', 'api', 'pictures'):
        assert (out / f'{page}.html').is_file(), page
    api = (out / 'api.html').read_text(encoding='utf-8')
    assert 'elirl_ros.core.elirl.ELIRL' in api and 'elirl_ros.engine.loop' in api


def test_every_page_is_in_the_table_of_contents():
    index = open(os.path.join(DOCS, 'index.md'), encoding='utf-8').read()
    listed = set(re.findall(r'^([a-z_]+)$', index, re.M))
    pages = {os.path.splitext(os.path.basename(p))[0] for p in _pages()[1:]} - {'index'}
    assert pages <= listed, sorted(pages - listed)


#: What a user-facing page must not say: development markers, the tracker's issues,
#: the unshipped specification's section numbers, documents the repository lacks.
INTERNAL = [
    (re.compile(r'<!--\s*section:|owner:'), 'a development marker'),
    (re.compile(r'\bissues?\b(?! (?:a|an|the) )', re.I), 'a reference to the issue tracker'),
    (re.compile(r'\bspec \d'), "a section of the specification (cite the paper's)"),
    (re.compile(r'ELIRL\.md|shared/spec'), 'the unshipped specification'),
]

#: The one page that may name the docstrings' "spec N" citations: it maps them to its
#: own numbered sections.
SPEC_MAP = 'docs/algorithm.md'


@pytest.mark.parametrize('page', _pages())
def test_pages_say_nothing_internal(page):
    text = open(os.path.join(ROOT, page), encoding='utf-8').read()
    for rx, what in INTERNAL:
        if page == SPEC_MAP and 'spec' in rx.pattern:
            continue
        hits = [f'{page}:{text.count(chr(10), 0, m.start()) + 1}: {m.group()!r}'
                for m in rx.finditer(text)]
        assert not hits, f'{what}: {hits}'


def test_the_internal_patterns_catch_what_they_should():
    bad = ['<!-- section: about (owner: docs) -->', 'the redesign of issue 11',
           "the fleet issue's numbers", 'Issue 28', 'as in spec 6.5', 'see ELIRL.md']
    good = ['a node that issues a request', 'Appendix C of the paper', 'the specification']
    for line in bad:
        assert any(rx.search(line) for rx, _ in INTERNAL), line
    for line in good:
        assert not any(rx.search(line) for rx, _ in INTERNAL), line


def test_readme_is_short():
    with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as f:
        lines = f.read().count('\n')
    assert lines <= 250, lines
