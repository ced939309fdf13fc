"""
Re-optimisation with progress and cancel (issue 29 item 4), below the node.

``LearnerEngine.reoptimize(progress)`` calls ``progress(done, total)`` after each
task's new code; an exception raised from it (the learner's action cancel) leaves
the engine exactly as before: codes, thetas, version and the knowledge base on disk.
Both learners (ELIRL and cross-domain ELIRL) compute every code before storing any.
"""

import hashlib
import os

import numpy as np
import pytest

from elirl_ros.engine import LearnerEngine

from test_engine import config, feed, needs_elirl, stream


class Stop(Exception):
    """The test's cancel."""


def _kb_digest(directory):
    h = hashlib.sha256()
    for root, _, files in sorted(os.walk(directory)):
        for name in sorted(files):
            if name == 'LOCK':
                continue
            with open(os.path.join(root, name), 'rb') as f:
                h.update(name.encode() + f.read())
    return h.hexdigest()


def _state(engine):
    return (engine.version, {r.task_id: (r.s.copy(), r.theta.copy()) for r in engine.rewards()})


def _same(a, b):
    assert a[0] == b[0]
    assert a[1].keys() == b[1].keys()
    for k in a[1]:
        assert np.array_equal(a[1][k][0], b[1][k][0]) and np.array_equal(a[1][k][1], b[1][k][1])


@pytest.mark.parametrize('kw', [{}, {'cross_domain': True, 'latent_dim': 2}],
                         ids=['elirl', 'crossdomain'])
def test_progress_counts_every_task_and_cancel_changes_nothing(tmp_path, kw):
    needs_elirl()
    kb = tmp_path / 'kb'
    engine = LearnerEngine(config(knowledge_base=str(kb), **kw))
    feed(engine, stream(n_tasks=4))
    before, disk = _state(engine), _kb_digest(kb)

    seen = []

    def cancel_at_3(done, total):
        seen.append((done, total))
        if done == 3:
            raise Stop
    with pytest.raises(Stop):
        engine.reoptimize(cancel_at_3)
    assert seen == [(1, 4), (2, 4), (3, 4)]
    _same(_state(engine), before)            # nothing committed ...
    assert _kb_digest(kb) == disk and not engine.unsaved   # ... nor saved

    # a cancel after the last code is still a cancel
    with pytest.raises(Stop):
        engine.reoptimize(lambda done, total: (_ for _ in ()).throw(Stop) if done == total
                          else None)
    _same(_state(engine), before)

    # the same re-optimisation with a progress callback equals the one without
    reference = LearnerEngine(config(**kw))
    feed(reference, stream(n_tasks=4))
    reference.reoptimize()
    seen.clear()
    engine.reoptimize(lambda done, total: seen.append((done, total)))
    assert seen == [(i, 4) for i in range(1, 5)]
    _same(_state(engine), _state(reference))
    assert engine.version == before[0] + 1
    engine.close()
