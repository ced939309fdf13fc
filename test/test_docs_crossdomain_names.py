"""docs/crossdomain.md's feature-name section: its Python block runs and prints what it quotes."""

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, 'docs', 'crossdomain.md')
HEAD = '## Feature names: the correspondence prior'


def _section():
    text = open(DOC, encoding='utf-8').read()
    start = text.index(HEAD)
    end = text.find('\n## ', start + len(HEAD))
    return text[start:end if end >= 0 else None]


def test_the_correspondence_block_prints_what_it_says():
    section = _section()
    code, = re.findall(r'```python\n(.*?)```', section, re.S)
    quoted = re.search(r'prints\n\n```\n(.*?)```', section, re.S).group(1)
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == quoted.split(), proc.stdout


def test_the_section_names_the_parameters_and_the_confirmatory_seed():
    section = _section()
    for word in ('feature_vocabulary', 'young_tasks', 'young_alternations',
                 'psi_prior: correspondence', 'invalid_task', '--seed 20261224'):
        assert word in section, word
