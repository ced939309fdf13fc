"""Tests for the parts of elirl_ros.engine: records, the kind seam, the store and its migration."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import committed

from elirl_ros.core.io import read_checked_npz
from elirl_ros.engine import (
    DemoRecord, DiscreteKind, KnowledgeBaseError, LearnerEngine, TaskSpec, find_kind,
    register_kind,
)
from elirl_ros.engine import kinds as kinds_mod
from elirl_ros.engine import store as store_mod
from elirl_ros.engine.journal import LOG_MAGIC, read_log
from test_engine import config, feed, make_demo, make_spec, needs_elirl, stream, thetas

#: A knowledge base written by the single-module engine (manifest format
#: 'elirl_ros.engine/1'; engine.py at commit 5f887eb): tasks t0 and t1 described
#: with two demonstrations each (k=2, mu=0.1, lam=1e-2), plus one demonstration
#: buffered for the undescribed task 'late'. Made with make_spec(f't{t}', 100 + t,
#: group_id='') and make_demo(f't{t}', 1000 + 10 t + i), make_demo('late', 7).
LEGACY_KB = Path(__file__).parent / 'data' / 'kb_engine_v1'
#: A knowledge base of the 'elirl_ros.engine/2' layout (one checked file per task
#: description, tasks/spec-<i>.npz; per-task members in the engine file), written
#: by main's engine at commit 07d4c55 from v2_stream() with snapshot_every=7: a
#: snapshot holding 4 tasks, then an update log of 9 records (2 new tasks, whose
#: records name their description files, revisits, a held demonstration).
V2_KB = Path(__file__).parent / 'data' / 'kb_engine_v2'


def v2_stream():
    from test_engine_journal import mixed_stream
    return mixed_stream() + [make_spec('t9', 900), make_demo('t9', 91),
                             make_demo('undescribed', 9)]


def legacy_stream():
    msgs = []
    for t in range(2):
        msgs.append(make_spec(f't{t}', 100 + t))
        msgs += [make_demo(f't{t}', 1000 + 10 * t + i) for i in range(2)]
    return msgs + [make_demo('late', 7)]


def test_records_import_without_the_learning_loop():
    code = ('import sys; import elirl_ros.engine.records as r; '
            'bad = [m for m in ("elirl_ros.core.maxent", "elirl_ros.core.elirl", '
            '"elirl_ros.engine.loop", "scipy") if m in sys.modules]; '
            'assert not bad, bad; print("ok")')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == 'ok'


def test_discrete_kind_pack_unpack_round_trip():
    kind = DiscreteKind()
    demos = [(np.array([0, 3, 2], np.int64), np.array([1, 0, 1], np.int64)),
             (np.array([5], np.int64), np.array([0], np.int64))]
    back = kind.unpack_demos(kind.pack_demos(demos))
    assert len(back) == 2
    for (s, a), (s2, a2) in zip(demos, back):
        assert np.array_equal(s, s2) and np.array_equal(a, a2)
        assert s2.dtype == np.int64
    assert kind.unpack_demos(kind.pack_demos([])) == []


def test_discrete_kind_state_rewards_and_rejects():
    kind = find_kind(0)
    assert isinstance(kind, DiscreteKind)
    spec = make_spec('a', 1)
    mdp = kind.build_model(spec)
    theta = np.array([0.5, -1.0, 2.0])
    assert np.array_equal(kind.state_rewards(mdp, theta),
                          spec.features.reshape(spec.num_states, -1) @ theta)
    with pytest.raises(ValueError, match='features must have num_states'):
        kind.build_model(TaskSpec('b', num_states=2, num_actions=1, feature_dim=2,
                                  features=[1.0], discount=0.9))


class _EchoKind(DiscreteKind):
    """A discrete kind under another code: the loop needs no change to accept it."""

    code = 7
    name = 'echo'


def test_registering_a_kind_is_all_it_takes(monkeypatch):
    needs_elirl()
    monkeypatch.setattr(kinds_mod, '_REGISTRY', dict(kinds_mod._REGISTRY))
    spec = make_spec('e', 3)
    fields = {f: getattr(spec, f) for f in spec.__dataclass_fields__}
    seven = TaskSpec(**{**fields, 'kind': 7})
    demo = make_demo('e', 4)
    demo7 = DemoRecord('e', kind=7, states=demo.states, actions=demo.actions)
    eng = LearnerEngine(config())
    sub = eng.submit_task(seven)
    assert sub.reason == 'unsupported_kind'
    assert sub.message == "task 'e' has kind=7; expected 0 (discrete) or 1 (continuous)"
    register_kind(_EchoKind())
    assert eng.submit_task(seven).status == 'accepted'
    assert eng.submit_demo(demo).reason == 'kind_mismatch'
    assert eng.submit_demo(demo7).status == 'accepted'
    (update,) = eng.step()
    ref = LearnerEngine(config())
    feed(ref, [spec, demo])
    assert np.array_equal(update.theta, ref.reward('e').theta)
    with pytest.raises(ValueError, match='must be a TaskKind'):
        register_kind(object())


def test_continuous_kind_is_registered():
    """Continuous descriptions reach ContinuousKind (test_engine_continuous.py has more)."""
    eng = LearnerEngine(config())
    sub = eng.submit_task(TaskSpec('c', kind=1, state_dim=2, action_dim=1))
    assert sub.reason == 'invalid_task'
    assert sub.message.startswith("task 'c': unknown dynamics family ''; known: ")


def test_store_files_are_core_io_files(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    feed(eng, [make_spec('a', 1), make_demo('a', 1), make_demo('late', 2)])
    manifest = json.loads((kb / 'MANIFEST.json').read_text())
    assert manifest['format'] == store_mod.FORMAT
    header, arrays = read_checked_npz(kb / manifest['files']['engine'],
                                      expected_format=store_mod.STATE_FORMAT,
                                      supported_versions=(store_mod.VERSION,))
    assert header['tasks'][0]['task_id'] == 'a'
    # per-task arrays are stacked: one member per array name, not per task
    assert header['tasks'][0]['demos'][0] == ['demo_lengths', '<i8', [1]]
    assert arrays['demos.demo_lengths.<i8'].tolist() == [6]
    assert arrays['task.alpha'].shape == (3,)
    # the descriptions: one append-only task log, its length in the manifest
    assert manifest['tasks'] == {'log': store_mod.TASKS_LOG, 'count': 1,
                                 'bytes': (kb / store_mod.TASKS_LOG).stat().st_size}
    ((theader, tarrays),), _, torn = read_log(kb / store_mod.TASKS_LOG)
    assert not torn and theader['specs'][0]['task_id'] == 'a'
    assert np.array_equal(tarrays['s0.features'], make_spec('a', 1).features)
    assert not (kb / 'tasks').exists()


def test_task_log_is_appended_once_per_snapshot_and_checked(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    feed(eng, [make_spec('a', 1), make_demo('a', 1), make_spec('b', 2), make_demo('b', 3)])
    records, valid, _ = read_log(kb / store_mod.TASKS_LOG)
    assert [[m['task_id'] for m in h['specs']] for h, _ in records] == [['a'], ['b']]
    ref = {t.task_id: t.theta for t in eng.rewards()}
    log = kb / store_mod.TASKS_LOG
    # bytes after the manifest's length (a crash after an append): ignored, then cut off
    with open(log, 'ab') as f:
        f.write(b'ELR1 torn tail of an interrupted snapshot')
    back = LearnerEngine(config(knowledge_base=str(kb)))
    assert {t.task_id: t.theta for t in back.rewards()}.keys() == ref.keys()
    for t, theta in ref.items():
        assert np.array_equal(back.reward(t).theta, theta), t
    feed(back, [make_spec('c', 4), make_demo('c', 5)])
    assert read_log(log)[2] is False and len(read_log(log)[0]) == 3
    # cut short or modified before the manifest's length: refused, naming the file
    data = log.read_bytes()
    log.write_bytes(data[:valid - 3])
    with pytest.raises(KnowledgeBaseError, match='task log .*tasks.bin'):
        LearnerEngine(config(knowledge_base=str(kb)))
    damaged = bytearray(data)
    damaged[len(LOG_MAGIC) + 60] ^= 0xFF
    log.write_bytes(bytes(damaged))
    with pytest.raises(KnowledgeBaseError, match='fails its SHA-256'):
        LearnerEngine(config(knowledge_base=str(kb)))
    log.unlink()
    with pytest.raises(KnowledgeBaseError, match='tasks.bin is missing'):
        LearnerEngine(config(knowledge_base=str(kb)))


def test_task_log_left_by_a_crashed_first_snapshot_is_replaced(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    feed(eng, [make_spec('old', 9), make_demo('old', 9)])
    (kb / 'MANIFEST.json').unlink()          # as if the first save died before its manifest
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    assert eng.stats()['tasks'] == 0
    feed(eng, [make_spec('a', 1), make_demo('a', 1)])
    back = LearnerEngine(config(knowledge_base=str(kb)))
    assert [t.task_id for t in back.list_tasks()] == ['a']
    assert np.array_equal(back.reward('a').theta, eng.reward('a').theta)


def assert_rewards_close_to_committed(engine, ref):
    """
    ``engine``, loaded from a committed knowledge base, holds ``ref``'s rewards.

    ``ref`` recomputes them here from the same messages; the fixture was written on
    another machine, so floating-point fields are compared within
    ``committed.LEARNED`` (another BLAS kernel passes, a changed demonstration does
    not: :func:`test_committed_kb_comparison_refuses_a_changed_stream`), the rest
    exactly.
    """
    ra, rb = engine.rewards(), ref.rewards()
    assert [r.task_id for r in ra] == [r.task_id for r in rb]
    for x, y in zip(ra, rb):
        for field in ('theta', 's', 'alpha', 'state_rewards'):
            committed.assert_close(getattr(x, field), getattr(y, field), **committed.LEARNED,
                                   what=f'{x.task_id}.{field}')
        committed.assert_close(x.nll, y.nll, **committed.LEARNED, what=f'{x.task_id}.nll')
        assert (x.n_demos, x.version, x.converged) == (y.n_demos, y.version, y.converged)
    committed.assert_close(engine.knowledge_base().L, ref.knowledge_base().L,
                           **committed.LEARNED, what='L')


def test_legacy_knowledge_base_is_migrated_on_load(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    shutil.copytree(LEGACY_KB, kb)
    shutil.copytree(LEGACY_KB, tmp_path / 'kb_once')
    assert json.loads((kb / 'MANIFEST.json').read_text())['format'] == 'elirl_ros.engine/1'
    msgs = legacy_stream()
    ref = LearnerEngine(config())
    feed(ref, msgs)
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    # Same state as the engine that wrote it (on another machine: within tolerance) ...
    assert eng.version == ref.version
    assert eng.stats() == ref.stats()
    assert thetas(ref).keys() == thetas(eng).keys() == {'t0', 't1'}
    assert_rewards_close_to_committed(eng, ref)
    # ... rewritten at once in the current layout, the old files gone.
    manifest = json.loads((kb / 'MANIFEST.json').read_text())
    assert manifest['format'] == store_mod.FORMAT
    names = sorted(str(p.relative_to(kb)) for p in kb.rglob('*.npz'))
    assert names == sorted([manifest['files']['elirl'], manifest['files']['engine']])
    assert manifest['tasks']['count'] == 2 and not (kb / 'tasks').exists()
    # Continuing after the migration (a revisit, the buffered task described, a new
    # restart) is bit-identical to continuing from the same fixture without a stop
    # (both computed here), and close to learning the whole stream here.
    more = [make_demo('t0', 5000), make_spec('late', 3), make_demo('t1', 5001)]
    once = LearnerEngine(config(knowledge_base=str(tmp_path / 'kb_once')))
    feed(once, more)
    feed(ref, more)
    feed(eng, more[:2])
    again = LearnerEngine(config(knowledge_base=str(kb)))
    feed(again, more[2:])
    to, ta = thetas(once), thetas(again)
    assert to.keys() == ta.keys() == {'t0', 't1', 'late'}
    for k in to:
        assert np.array_equal(to[k], ta[k]), k
    assert np.array_equal(once.elirl.L, again.elirl.L)
    assert_rewards_close_to_committed(again, ref)


def test_committed_kb_comparison_refuses_a_changed_stream(tmp_path):
    """The tolerance that the migration tests use catches one demonstration changed."""
    needs_elirl()
    kb = tmp_path / 'kb'
    shutil.copytree(LEGACY_KB, kb)
    eng = LearnerEngine(config(knowledge_base=str(kb)))
    msgs = legacy_stream()
    changed = LearnerEngine(config())
    feed(changed, msgs[:2] + [make_demo('t0', 1001 + 77)] + msgs[3:])
    with pytest.raises(committed.Mismatch, match=r't0\.'):
        assert_rewards_close_to_committed(eng, changed)


def test_legacy_knowledge_base_with_a_bad_checksum_is_refused(tmp_path):
    needs_elirl()
    kb = tmp_path / 'kb'
    shutil.copytree(LEGACY_KB, kb)
    manifest = json.loads((kb / 'MANIFEST.json').read_text())
    # A tampered engine file whose manifest digest was updated too: the old
    # layout's own checksum still catches it.
    path = kb / manifest['files']['engine']
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    members['t0.alpha'] = members['t0.alpha'] + 1.0
    with open(path, 'wb') as f:
        np.savez(f, **members)
    manifest['sha256']['engine'] = store_mod._sha256_file(path)
    (kb / 'MANIFEST.json').write_text(json.dumps(manifest))
    with pytest.raises(KnowledgeBaseError, match='fails its checksum'):
        LearnerEngine(config(knowledge_base=str(kb)))


def test_v2_knowledge_base_with_a_log_is_migrated_on_load(tmp_path):
    needs_elirl()
    from test_engine_fits import assert_same_rewards
    from test_engine_journal import feed_any
    kb = tmp_path / 'kb'
    shutil.copytree(V2_KB, kb)
    shutil.copytree(V2_KB, tmp_path / 'kb_once')
    assert json.loads((kb / 'MANIFEST.json').read_text())['format'] == store_mod.V2_FORMAT
    msgs = v2_stream()
    ref = LearnerEngine(config())
    feed_any(ref, msgs)
    eng = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=7)
    # the same state as the engine that wrote it (snapshot + replayed log; made on
    # another machine: within tolerance) ...
    assert eng.stats() == ref.stats() and eng.version == ref.version
    assert_rewards_close_to_committed(eng, ref)
    assert [t.task_id for t in eng.list_tasks()] == [t.task_id for t in ref.list_tasks()]
    # ... rewritten at once in the current layout, the old files gone
    manifest = json.loads((kb / 'MANIFEST.json').read_text())
    assert manifest['format'] == store_mod.FORMAT
    assert manifest['tasks']['count'] == len(ref.list_tasks()) == 6
    assert not (kb / 'tasks').exists()
    assert sorted(p.name for p in kb.iterdir() if p.name != 'LOCK') == sorted(
        [manifest['files']['elirl'], manifest['files']['engine'], 'MANIFEST.json',
         store_mod.TASKS_LOG])
    # continuing (a revisit, the held demonstration's task described, a new fit
    # task), with restarts in log mode, is bit-identical to continuing from the
    # same fixture without a stop (both here), and close to the whole stream here
    more = [make_demo('t0', 5000), make_spec('undescribed', 7), make_demo('t9', 92),
            make_spec('n1', 11), make_demo('n1', 12)]
    once = LearnerEngine(config(knowledge_base=str(tmp_path / 'kb_once')), snapshot_every=7)
    feed_any(once, more)
    feed_any(ref, more)
    feed_any(eng, more[:2])
    again = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=7)
    feed_any(again, more[2:])
    assert_same_rewards(once, again)
    last = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=7)
    assert last.stats() == ref.stats() == once.stats()
    assert_same_rewards(once, last)
    assert_rewards_close_to_committed(last, ref)


def test_unknown_manifest_format_names_both_accepted(tmp_path):
    kb = tmp_path / 'kb'
    kb.mkdir()
    (kb / 'MANIFEST.json').write_text('{"format": "elirl_ros.engine/0"}')
    with pytest.raises(KnowledgeBaseError) as info:
        LearnerEngine(config(knowledge_base=str(kb)))
    msg = str(info.value)
    assert "'elirl_ros.engine/0'" in msg
    assert "'elirl_ros.engine/1'" in msg and "'elirl_ros.engine/2'" in msg


def test_stream_fixture_matches_test_engine():
    # The legacy fixture's messages are the first two tasks of test_engine.stream().
    a, b = legacy_stream()[:-1], stream(n_tasks=2, n_demos=2, revisit=False)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert type(x) is type(y)
        if isinstance(x, TaskSpec):
            assert x == y
        else:
            assert np.array_equal(x.states, y.states) and x.task_id == y.task_id
