"""
Lists in the docs that the code defines: they are compared with it, so they cannot go stale.

* the diagnostics keys (``## Diagnostics`` in ``docs/learner.md``) against what
  :func:`elirl_ros.node.diagnostics.learner_status` reports, and the reject reasons
  against ``REJECT_REASONS`` + ``NODE_REJECT_REASONS``, in that order;
* the sample bags (``bags/README.md`` and ``docs/bags.md``) against ``bags/samples.json``.
"""

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _section(text, heading):
    start = text.index(heading)
    end = text.find('\n#', start + len(heading))
    return text[start:end if end >= 0 else None]


def test_diagnostics_keys_and_reject_reasons_are_the_codes():
    pytest.importorskip('diagnostic_msgs.msg', reason='needs the ROS wheels')
    from elirl_ros.engine import REJECT_REASONS
    from elirl_ros.node.diagnostics import NODE_REJECT_REASONS, learner_status
    page = (REPO / 'docs' / 'learner.md').read_text()
    block = _section(page, '\n## Diagnostics\n').split('```')[1]
    keys_text, reasons_text = block.split('rejects.<reason> for reason in')
    keys = re.findall(r'\b[a-z][a-z_]+\b', re.sub(r'\([^)]*\)', '', keys_text))
    reasons = re.findall(r'\b[a-z][a-z_]+\b', reasons_text)
    stats = {'tasks': 0, 'tasks_with_reward': 0, 'demos_accepted': 0, 'demos_pending': 0,
             'demos_buffered': 0, 'fits': 0, 'version': 0, 'fits_accepted': 0,
             'fits_buffered': 0, 'rejected_total': 0, 'rejects': {}, 'last_error': ''}
    status = learner_status('n', stats, 0, fit_workers=1, queued=0, batches=0,
                            task_publishers=0, demonstration_publishers=0, busy_seconds=0.0,
                            last_fit_seconds=0.0, knowledge_base='')
    reported = [kv.key for kv in status.values]
    assert keys == [k for k in reported if not k.startswith('rejects.')]
    assert reasons == list(REJECT_REASONS + NODE_REJECT_REASONS)
    assert [k for k in reported if k.startswith('rejects.')] == [f'rejects.{r}' for r in reasons]


def test_bags_readme_lists_every_sample_bag_with_its_command():
    samples = json.loads((REPO / 'bags' / 'samples.json').read_text())
    text = (REPO / 'bags' / 'README.md').read_text()
    for name, spec in samples.items():
        assert name in text, name
        assert spec['args'] in text, (name, spec['args'])


def test_bags_page_lists_every_sample_bag():
    samples = json.loads((REPO / 'bags' / 'samples.json').read_text())
    page = (REPO / 'docs' / 'bags.md').read_text()
    listed = page[page.index('Sample bags (installed'):page.index('## With the real')]
    assert sorted(re.findall(r'`bags/(\w+\.mcap)`', listed)) == sorted(samples)
