"""The guarded knowledge base (issue 12 item 3), ROS-free: writability, lock, failed saves."""

import contextlib
import os
import subprocess
import sys
import uuid

import numpy as np
import pytest

from elirl_ros.engine import (
    DemoRecord, EngineConfig, KnowledgeBaseError, KnowledgeBaseLockedError, LearnerEngine,
    TaskSpec,
)
from elirl_ros.engine.lifelong import ELIRLFactory
from elirl_ros.engine.store import LOCK_NAME, KnowledgeBaseStore

S, A, D = 6, 2, 3
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_spec(task_id, seed):
    rng = np.random.default_rng(seed)
    P = rng.random((S, A, S)) ** 3
    P /= P.sum(axis=2, keepdims=True)
    s, a, s2 = np.nonzero(P)
    F = np.hstack([rng.normal(size=(S, D - 1)), np.ones((S, 1))])
    return TaskSpec(task_id=task_id, group_id='', kind=0, num_states=S, num_actions=A,
                    feature_dim=D, features=F.reshape(-1), transition_rows=s * A + a,
                    transition_cols=s2, transition_probs=P[s, a, s2], discount=0.9)


def make_demo(task_id, seed, length=6):
    rng = np.random.default_rng(seed)
    return DemoRecord(task_id=task_id, states=rng.integers(0, S, length),
                      actions=rng.integers(0, A, length), stamp_ns=seed)


def config(kb):
    return EngineConfig(k=2, mu=0.1, lam=1e-2, seed=1, hessian='exact',
                        knowledge_base=str(kb))


def store(kb):
    return KnowledgeBaseStore(kb, config(kb), ELIRLFactory())


def test_lock_excludes_a_second_store_and_names_the_pid(tmp_path):
    kb = tmp_path / 'kb'
    first = store(kb)
    first.acquire()
    first.acquire()                     # idempotent
    assert first.locked and (kb / LOCK_NAME).read_text().strip() == str(os.getpid())
    second = store(kb)
    with pytest.raises(KnowledgeBaseLockedError, match=rf'in use by another learner \(PID '
                                                       rf'{os.getpid()} holds .*LOCK\)') as e:
        second.acquire()
    assert e.value.pid == os.getpid() and not second.locked
    first.release()
    second.acquire()                    # free again; the LOCK file left behind is no lock
    assert second.locked
    second.release()
    assert (kb / LOCK_NAME).exists()


_HOLD = r'''
import sys
from elirl_ros.engine import EngineConfig
from elirl_ros.engine.lifelong import ELIRLFactory
from elirl_ros.engine.store import KnowledgeBaseStore
s = KnowledgeBaseStore(sys.argv[1], EngineConfig(), ELIRLFactory())
s.acquire()
print('locked', flush=True)
sys.stdin.readline()
'''


def test_sigkill_leaves_no_stale_lock(tmp_path):
    kb = tmp_path / 'kb'
    proc = subprocess.Popen([sys.executable, '-c', _HOLD, str(kb)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == 'locked'
        with pytest.raises(KnowledgeBaseLockedError, match=f'PID {proc.pid} holds'):
            store(kb).acquire()
        proc.kill()
        assert proc.wait(10) == -9
    finally:
        if proc.poll() is None:
            proc.kill()
    again = store(kb)
    again.acquire()                     # the kernel dropped the dead holder's lock
    assert (kb / LOCK_NAME).read_text().strip() == str(os.getpid())
    again.release()


def test_unwritable_directory_is_refused_with_the_reason(tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a directory')
    with pytest.raises(KnowledgeBaseError, match=r'knowledge base directory .*file/kb cannot '
                                                 r'be created: Not a directory'):
        store(blocker / 'kb').acquire()
    with pytest.raises(KnowledgeBaseError, match='is not a directory'):
        store(blocker).acquire()
    with pytest.raises(KnowledgeBaseError, match='cannot be created'):
        LearnerEngine(config(blocker / 'kb'), lock_knowledge_base=True)


@contextlib.contextmanager
def mounted_tmpfs(path, size='256k', readonly=False):
    """Mount a small tmpfs on ``path`` (root only); yield False if mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    opts = f'size={size}' + (',ro' if readonly else '')
    try:
        ok = subprocess.run(['mount', '-t', 'tmpfs', '-o', opts, f'elirl-{uuid.uuid4().hex[:6]}',
                             str(path)], capture_output=True).returncode == 0
    except OSError:
        ok = False
    try:
        yield ok
    finally:
        if ok:
            subprocess.run(['umount', '-l', str(path)], capture_output=True)


def test_read_only_mount_is_refused(tmp_path):
    with mounted_tmpfs(tmp_path / 'ro', readonly=True) as ok:
        if not ok:
            pytest.skip('mount -t tmpfs not allowed here')
        with pytest.raises(KnowledgeBaseError, match=r'is not writable: Read-only file system'):
            store(tmp_path / 'ro').acquire()


def test_engine_lock_and_close(tmp_path):
    kb = tmp_path / 'kb'
    eng = LearnerEngine(config(kb), lock_knowledge_base=True)
    with pytest.raises(KnowledgeBaseLockedError):
        LearnerEngine(config(kb), lock_knowledge_base=True)
    LearnerEngine(config(kb))           # an unlocking engine (tests, tools) is not stopped
    eng.close()
    LearnerEngine(config(kb), lock_knowledge_base=True).close()


def _fill_disk(path):
    """Write filler files into ``path`` until ENOSPC."""
    block = b'\0' * 4096
    i = 0
    with contextlib.suppress(OSError):
        while True:
            with open(path / f'.filler-{i}', 'wb') as f:
                for _ in range(16):
                    f.write(block)
                f.flush()
                os.fsync(f.fileno())
            i += 1


def test_full_disk_loses_nothing_saved_and_retries(tmp_path, monkeypatch):
    """
    A full disk (a 256 KiB tmpfs; else an injected ENOSPC) keeps memory and disk intact.

    Saves fail while the disk is full: the step still returns its update, the state
    is kept in memory, the knowledge base on disk still loads as the last saved
    generation; once space is freed the next save writes everything.
    """
    kb = tmp_path / 'kb'
    with mounted_tmpfs(kb) as tmpfs:
        eng = LearnerEngine(config(kb), lock_knowledge_base=True)
        for m in (make_spec('a', 1), make_demo('a', 1)):
            (eng.submit_task if isinstance(m, TaskSpec) else eng.submit_demo)(m)
            eng.step()
        assert eng.save_error is None
        saved = eng.reward('a').theta.copy()
        if tmpfs:
            _fill_disk(kb)
        else:
            import elirl_ros.engine.store as store_mod
            real = store_mod.write_checked_npz

            def enospc(path, *args, **kw):
                raise OSError(28, 'No space left on device (injected)')
            monkeypatch.setattr(store_mod, 'write_checked_npz', enospc)
        for seed in (2, 3):
            eng.submit_demo(make_demo('a', seed))
            updates = eng.step()
            assert [u.task_id for u in updates] == ['a']          # learning goes on
        eng.submit_task(make_spec('b', 2))
        eng.submit_demo(make_demo('b', 4))
        assert [u.task_id for u in eng.step()] == ['b']
        assert eng.unsaved and 'No space left on device' in eng.save_error
        assert eng.save_failures == 3 and not eng.save()
        theta_mem = {t: eng.reward(t).theta.copy() for t in ('a', 'b')}
        # what was saved is still there, intact
        back = LearnerEngine(config(kb))
        assert back.reward('a').n_demos == 1 and np.array_equal(back.reward('a').theta, saved)
        assert [t.task_id for t in back.list_tasks()] == ['a']
        # space again: the retry saves everything that is in memory
        if tmpfs:
            for p in kb.glob('.filler-*'):
                p.unlink()
        else:
            monkeypatch.setattr(store_mod, 'write_checked_npz', real)
        assert eng.save() and eng.save_error is None and not eng.unsaved
        eng.close()
        again = LearnerEngine(config(kb))
        assert again.reward('a').n_demos == 3 and again.reward('b').n_demos == 1
        for t, theta in theta_mem.items():
            assert np.array_equal(again.reward(t).theta, theta), t
        assert not [p for p in kb.iterdir() if p.name.startswith('.') and p.suffix == '.tmp']


# ------------------------------------------------------------------ the learner node

def _learner(h, kb, *extra):
    return h.spawn_executable('learner', '--shutdown-timeout', '5', *extra, '--ros-args',
                              '--log-level', 'warn', '-p', f'knowledge_base:={kb!s}',
                              '-p', 'diagnostics_period:=0.2', name='learner')


def _ros():
    import ros_helpers
    ros_helpers.require_ros()
    return ros_helpers


@pytest.mark.ros
def test_learner_refuses_unwritable_and_locked_knowledge_bases(tmp_path):
    h = _ros()
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    with _learner(h, blocker / 'kb') as p:
        assert p.finish(60) == 2
        assert 'cannot start: knowledge base directory' in p.stderr and \
            'Not a directory' in p.stderr
    kb = tmp_path / 'kb'
    with _learner(h, kb) as first:
        assert h.wait_until(lambda: (kb / LOCK_NAME).exists()
                            and (kb / LOCK_NAME).read_text().strip() == str(first.proc.pid),
                            timeout=60)
        with _learner(h, kb) as second:
            assert second.finish(60) == 2
            assert (f'is in use by another learner (PID {first.proc.pid} holds'
                    in second.stderr), second.stderr
        first.proc.kill()
        assert first.proc.wait(10) == -9
    with _learner(h, kb, '--smoke') as again:          # SIGKILL left no stale lock
        assert again.finish(90) == 0, again.describe()
