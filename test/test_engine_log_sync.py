"""Group commit of the update log (log_sync_every) and the iterative L step in the engine."""

import os

import pytest

from elirl_ros.engine import LearnerEngine
from elirl_ros.engine.journal import read_log

from test_engine import config, stream
from test_engine_fits import assert_same_rewards
from test_engine_journal import feed_any


def _counting_fsync(monkeypatch):
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append(os.readlink(f'/proc/self/fd/{fd}'))
        return real(fd)

    monkeypatch.setattr(os, 'fsync', fsync)
    return calls


def test_group_commit_fsyncs_every_nth_record_and_on_close(tmp_path, monkeypatch):
    msgs = stream(n_tasks=4, n_demos=2)
    cfg = config(knowledge_base=str(tmp_path / 'kb'), log_sync_every=3)
    eng = LearnerEngine(cfg, snapshot_every=1000)
    feed_any(eng, msgs[:3])                  # the first update writes the snapshot
    assert eng.store.generation == 1         # (one generation: every record since is logged)
    calls = _counting_fsync(monkeypatch)
    before = len(read_log(eng.store.log_path)[0]) if eng.store.log_path.exists() else 0
    feed_any(eng, msgs[3:])
    written = before % 3 + len(read_log(eng.store.log_path)[0]) - before
    log_syncs = [c for c in calls if os.path.basename(c).startswith('log-')]
    assert written >= 6 and len(log_syncs) == written // 3
    pending = eng.store._unsynced
    assert pending == written % 3
    eng.close()
    log_syncs = [c for c in calls if os.path.basename(c).startswith('log-')]
    assert len(log_syncs) == written // 3 + (1 if pending else 0)
    assert eng.store._unsynced == 0


@pytest.mark.parametrize('log_sync_every', [1, 4])
def test_resumed_iterative_learner_continues_bit_identically(tmp_path, log_sync_every):
    msgs = stream(n_tasks=5, n_demos=2)
    opts = dict(solver='iterative', log_sync_every=log_sync_every)
    live = LearnerEngine(config(**opts))
    feed_any(live, msgs)
    kb = str(tmp_path / 'kb')
    first = LearnerEngine(config(knowledge_base=kb, **opts), snapshot_every=5)
    feed_any(first, msgs[:len(msgs) // 2])
    first.close()
    resumed = LearnerEngine(config(knowledge_base=kb, **opts), snapshot_every=5)
    assert resumed.elirl.solver == 'iterative'
    feed_any(resumed, msgs[len(msgs) // 2:])
    assert_same_rewards(live, resumed)
    assert resumed.stats()['solver_fallbacks'] == resumed.elirl.solver_stats()['fallbacks']
    resumed.close()
    live.close()


def test_iterative_rewards_do_not_depend_on_fit_workers():
    msgs = stream(n_tasks=4, n_demos=2)
    engines = [LearnerEngine(config(solver='iterative'), fit_workers=w) for w in (1, 2)]
    try:
        for eng in engines:
            for m in msgs:
                (eng.submit_task if hasattr(m, 'num_states') else eng.submit_demo)(m)
            eng.step()
        assert_same_rewards(*engines)
    finally:
        for eng in engines:
            eng.close()
