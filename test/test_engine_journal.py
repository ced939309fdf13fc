"""The knowledge base's update log (elirl_ros.engine.journal) and snapshot_every in the store."""

import dataclasses

import numpy as np
import pytest

from elirl_ros.engine import KnowledgeBaseError, LearnerEngine, TaskSpec
from elirl_ros.engine.fits import FitRecord
from elirl_ros.engine.journal import LOG_MAGIC, LogError, encode_record, read_log

from test_engine import config, make_demo, make_spec, stream
from test_engine_fits import assert_same_rewards, fits_of


def feed_any(engine, msgs):
    for m in msgs:
        if isinstance(m, TaskSpec):
            engine.submit_task(m)
        elif isinstance(m, FitRecord):
            engine.submit_fit(m)
        else:
            engine.submit_demo(m)
        engine.step()


def mixed_stream():
    """Local demos, a late description (buffered demos), remote fits, revisits."""
    cfg = config()
    msgs = stream(n_tasks=3, n_demos=2)
    remote, _ = fits_of([make_spec('r0', 300), make_demo('r0', 31), make_demo('r0', 32)], cfg)
    late = [make_demo('late', 41), make_demo('late', 42), make_spec('late', 400)]
    return msgs[:5] + late + remote + msgs[5:] + [make_demo('late', 43)]


def test_record_codec_round_trip_and_damage(tmp_path):
    arrays = {'a': np.arange(3.0), 'i': np.arange(4, dtype=np.int64).reshape(2, 2),
              'b': np.array([True, False])}
    rec = encode_record({'kind': 'x', 'n': 1}, arrays)
    path = tmp_path / 'log.bin'
    path.write_bytes(LOG_MAGIC + rec + rec)
    records, valid, torn = read_log(path)
    assert len(records) == 2 and valid == path.stat().st_size and not torn
    header, got = records[1]
    assert header == {'kind': 'x', 'n': 1}
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)
    # a record cut short at the end: dropped, the prefix kept
    for cut in (1, 10, len(rec) - 1):
        path.write_bytes(LOG_MAGIC + rec + rec[:cut])
        records, valid, torn = read_log(path)
        assert len(records) == 1 and torn and valid == len(LOG_MAGIC) + len(rec)
    # damage before the end: an error
    bad = bytearray(rec)
    bad[-1] ^= 0xFF
    path.write_bytes(LOG_MAGIC + bytes(bad) + rec)
    with pytest.raises(LogError, match='fails its SHA-256'):
        read_log(path)
    path.write_bytes(b'NOTALOG!' + rec)
    with pytest.raises(LogError, match='not an update log'):
        read_log(path)


def test_snapshot_every_validation(tmp_path):
    with pytest.raises(ValueError, match=r'snapshot_every must be an integer >= 1; got '
                                         r'snapshot_every=0'):
        LearnerEngine(config(knowledge_base=str(tmp_path / 'kb')), snapshot_every=0)


@pytest.mark.parametrize('every', [2, 5, 1000])
def test_log_resume_is_bit_identical_at_every_cut(tmp_path, every):
    msgs = mixed_stream()
    ref = LearnerEngine(config())
    feed_any(ref, msgs)
    for cut in range(0, len(msgs) + 1, 3):
        kb = str(tmp_path / f'kb{every}-{cut}')
        e1 = LearnerEngine(config(knowledge_base=kb), snapshot_every=every)
        feed_any(e1, msgs[:cut])
        e2 = LearnerEngine(config(knowledge_base=kb), snapshot_every=every)
        assert e2.stats() == e1.stats(), cut
        feed_any(e2, msgs[cut:])
        assert_same_rewards(ref, e2)
        assert e2.stats() == ref.stats()
        # a second restart after the end reads the log again, same state
        e3 = LearnerEngine(config(knowledge_base=kb), snapshot_every=every)
        assert_same_rewards(ref, e3)


def test_log_bytes_per_update_do_not_grow_with_tasks(tmp_path):
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=10 ** 6)
    sizes = []
    for t in range(30):
        eng.submit_task(make_spec(f't{t}', 100 + t))
        eng.step()
        eng.submit_demo(make_demo(f't{t}', t))
        eng.step()
        sizes.append(eng.store.last_write_bytes)
    # the same record every time (one 6-step demo, d = 3), whatever the number of tasks
    assert max(sizes[1:]) - min(sizes[1:]) <= 8, sizes
    assert len([p for p in kb.iterdir() if p.name.startswith('engine-')]) == 1
    assert eng.store.log_path.is_file()


def test_snapshot_every_n_updates_starts_a_new_log(tmp_path):
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=3)
    msgs = stream(n_tasks=3, n_demos=2)        # 8 updates
    feed_any(eng, msgs)
    gens = eng.store.generation
    assert gens >= 3
    logs = sorted(p.name for p in kb.iterdir() if p.name.startswith('log-'))
    assert logs == [f'log-{gens:08d}.bin'] or logs == []


def test_torn_log_tail_loses_only_the_unsaved_step(tmp_path):
    msgs = stream(n_tasks=2, n_demos=2, revisit=False)
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    feed_any(eng, msgs[:-1])
    before = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    feed_any(eng, msgs[-1:])
    log = eng.store.log_path
    data = log.read_bytes()
    log.write_bytes(data[:-5])                 # a crash while appending the last record
    back = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    assert_same_rewards(before, back)
    # ... and the engine continues from there, appending after the valid prefix
    feed_any(back, msgs[-1:])
    again = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    assert_same_rewards(eng, again)
    # damage in the middle is refused with the file named
    data = bytearray(log.read_bytes())
    data[len(LOG_MAGIC) + 60] ^= 0xFF
    log.write_bytes(bytes(data))
    with pytest.raises(KnowledgeBaseError, match=r'update log .*log-.*\.bin'):
        LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)


def test_failed_append_is_followed_by_a_snapshot(tmp_path, monkeypatch):
    import elirl_ros.engine.store as store_mod
    msgs = stream(n_tasks=2, n_demos=2, revisit=False)
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    feed_any(eng, msgs[:4])
    real = store_mod.append_record

    def full(*args, **kwargs):
        raise OSError('disk full (simulated)')

    monkeypatch.setattr(store_mod, 'append_record', full)
    eng.submit_demo(msgs[4])
    # a failed commit no longer raises from step (issue 12): the update is returned,
    # the error kept for the node to report, and the state kept for the retry
    assert eng.step()
    assert 'simulated' in str(eng.save_error) and eng.unsaved
    monkeypatch.setattr(store_mod, 'append_record', real)
    gen = eng.store.generation
    feed_any(eng, msgs[5:])
    assert eng.store.generation == gen + 1     # the retry was a snapshot
    back = LearnerEngine(config(knowledge_base=str(kb)), snapshot_every=1000)
    assert_same_rewards(eng, back)


def test_config_change_is_still_refused_with_a_log(tmp_path):
    kb = str(tmp_path / 'kb')
    eng = LearnerEngine(config(knowledge_base=kb), snapshot_every=100)
    feed_any(eng, stream(n_tasks=1, n_demos=2, revisit=False))
    with pytest.raises(KnowledgeBaseError, match=r"different parameters \['k'\]"):
        LearnerEngine(dataclasses.replace(config(knowledge_base=kb), k=3), snapshot_every=100)


# --------------------------------------------------------------------------- packed Hessians

def test_a_symmetric_matrix_packs_to_its_upper_triangle_and_back_bit_for_bit():
    from elirl_ros.engine.store import pack_symmetric, unpack_symmetric
    rng = np.random.default_rng(3)
    for d in (0, 1, 2, 7, 218):
        G = rng.normal(size=(d, d)) * np.geomspace(1e-300, 1e300, d * d).reshape(d, d)
        H = G + G.T
        packed = pack_symmetric(H)
        assert packed.shape == (d * (d + 1) // 2,)
        back = unpack_symmetric(packed, d, 'test')
        assert back.dtype == np.float64 and np.array_equal(back, H)
        assert np.array_equal(np.signbit(back), np.signbit(H))   # -0.0 stays -0.0
    H = rng.normal(size=(5, 5))
    H = H + H.T
    H[0, 1] = np.nextafter(H[1, 0], np.inf)             # one bit off: kept whole
    assert pack_symmetric(H) is None
    assert pack_symmetric(np.ones((2, 3))) is None and pack_symmetric(np.ones(4)) is None
    assert pack_symmetric(np.eye(3, dtype=np.float32)) is None
    with pytest.raises(KnowledgeBaseError, match='d = 3 has 6 entries; got shape'):
        unpack_symmetric(np.ones(5), 3, 'test')


def _fit_stream(d, n, asymmetric_every=0):
    """Descriptions and fits of ``n`` tasks (d features; some Hessians not bit-symmetric)."""
    from elirl_ros.engine.fits import task_digest
    rng = np.random.default_rng(d)
    out = []
    for i in range(n):
        spec = TaskSpec(task_id=f'f{i}', num_states=1, num_actions=1, feature_dim=d,
                        features=rng.normal(size=d), transition_rows=[0],
                        transition_cols=[0], transition_probs=[1.0], discount=0.9)
        B = rng.normal(size=(d, 3))
        H = B @ B.T
        H = H + H.T
        if asymmetric_every and i % asymmetric_every == 0:
            H[0, 1] *= 1.0 + 1e-14                    # within the fit check's tolerance
        out.append(spec)
        out.append(FitRecord(task_id=spec.task_id, base_learner='MaxEntIRL(hessian=covariance)',
                             alpha=rng.normal(size=d), hessian=H.reshape(-1), n_demos=2,
                             nll=1.0, converged=True, fitter_id='/fitter',
                             task_digest=task_digest(spec)))
    return out


def test_the_log_keeps_a_symmetric_hessian_as_its_upper_triangle(tmp_path):
    d = 40
    msgs = _fit_stream(d, 8, asymmetric_every=3)
    ref = LearnerEngine(config())
    feed_any(ref, msgs)
    kb = str(tmp_path / 'kb')
    eng = LearnerEngine(config(knowledge_base=kb), snapshot_every=10 ** 6)
    sizes = []
    for spec, fit in zip(msgs[::2], msgs[1::2]):
        feed_any(eng, [spec, fit])
        sizes.append(eng.store.last_write_bytes)
    records, _, _ = read_log(eng.store.log_path)
    updates = [arrays for header, arrays in records if header['updates']]
    # tasks 0, 3 and 6 have a Hessian one rounding step off symmetric: logged whole
    packed = ['u0.hessian_upper' in arrays for arrays in updates]
    assert packed == [i % 3 != 0 for i in range(8)]
    for arrays in updates:
        assert ('u0.hessian' in arrays) != ('u0.hessian_upper' in arrays)
        if 'u0.hessian_upper' in arrays:
            assert arrays['u0.hessian_upper'].shape == (d * (d + 1) // 2,)
    # a packed record is about half the size of a whole one (the Hessian dominates)
    assert sizes[1] < 0.6 * sizes[0], sizes
    eng.close()
    back = LearnerEngine(config(knowledge_base=kb), snapshot_every=10 ** 6)
    assert_same_rewards(ref, back)
    assert back.stats() == ref.stats()
