"""
A fitter's state on disk (``TaskFitter(state_dir=...)``, issue 13 item 4): restart and resume.

ROS-free: "killing" a fitter here is dropping it without any flush (every record
is fsynced when written; :meth:`TaskFitter.close` only releases the lock) or
stopping it with an exception at the point under test; the node-level SIGKILL
tests are in test_node_fitter.py.
"""

import os

import numpy as np
import pytest

from elirl_ros.engine import TaskSpec
from elirl_ros.engine import journal
from elirl_ros.engine.fitter import (STATE_LOG_NAME, FitterStateError, TaskFitter)

from test_engine import config, make_demo, make_spec, stream


def run(fitter, msgs, publish=None):
    """One step per message (the node's rule when messages arrive one at a time)."""
    out = []
    for m in msgs:
        if isinstance(m, TaskSpec):
            fitter.submit_task(m)
        else:
            fitter.submit_demo(m)
        out += fitter.step(publish)
    return out


def assert_same_fits(got, want):
    assert [(f.task_id, f.n_demos) for f in got] == [(f.task_id, f.n_demos) for f in want]
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a.alpha, b.alpha)          # bit for bit
        np.testing.assert_array_equal(a.hessian, b.hessian)
        assert (a.nll, a.converged, a.task_digest) == (b.nll, b.converged, b.task_digest)


@pytest.fixture(scope='module')
def reference():
    """Return the stream and the uninterrupted fitter's fits of it (no state_dir)."""
    msgs = stream(n_tasks=3, n_demos=2) + [make_demo('t2', 5002)]
    return msgs, run(TaskFitter(config()), msgs)


def records(path):
    recs, _, torn = journal.read_log(path / STATE_LOG_NAME)
    assert not torn
    return [h['type'] for h, _ in recs]


@pytest.mark.parametrize('cut', range(1, 11))
def test_restart_after_any_message_equals_the_uninterrupted_fitter(reference, tmp_path, cut):
    """Stopped after message ``cut``, restarted on the same state_dir: the same fits."""
    msgs, want = reference
    first = TaskFitter(config(), state_dir=tmp_path)
    assert first.resumed.new
    got = run(first, msgs[:cut])
    first.close()
    second = TaskFitter(config(), state_dir=tmp_path)
    report = second.resumed
    assert not report.new and report.torn_bytes == 0 and report.unconfirmed == []
    assert report.fits == len(got) and report.pending == 0
    assert report.tasks == sum(isinstance(m, TaskSpec) for m in msgs[:cut])
    assert second.step() == []                     # nothing published is refitted
    got += run(second, msgs[cut:])
    second.close()
    assert_same_fits(got, want)


def test_a_crash_during_a_fit_refits_its_demonstrations_on_restart(reference, tmp_path,
                                                                   monkeypatch):
    msgs, want = reference
    j = len(msgs) - 2                              # the revisit of t1 (a warm-started fit)
    first = TaskFitter(config(), state_dir=tmp_path)
    got = run(first, msgs[:j])
    first.submit_demo(msgs[j])
    import elirl_ros.engine.fitter as mod

    def killed(*args, **kw):
        raise KeyboardInterrupt                   # not caught: the "process" dies mid-fit
    monkeypatch.setattr(mod, 'fit_task', killed)
    with pytest.raises(KeyboardInterrupt):
        first.step()
    monkeypatch.undo()
    first.close()
    assert records(tmp_path)[-1] == 'demo'
    second = TaskFitter(config(), state_dir=tmp_path)
    assert second.resumed.pending == 1 and second.resumed.unconfirmed == []
    got += second.step()                           # the pending demonstration's fit
    got += run(second, msgs[j + 1:])
    assert_same_fits(got, want)


def test_a_crash_between_recording_and_publishing_a_fit_publishes_it_again(reference,
                                                                           tmp_path):
    msgs, want = reference
    j = len(msgs) - 2
    first = TaskFitter(config(), state_dir=tmp_path)
    got = run(first, msgs[:j])
    first.submit_demo(msgs[j])

    def publish(fit):
        raise KeyboardInterrupt                   # dies inside publish()
    with pytest.raises(KeyboardInterrupt):
        first.step(publish)
    first.close()
    assert records(tmp_path)[-2:] == ['demo', 'fit']
    second = TaskFitter(config(), state_dir=tmp_path)
    assert second.resumed.unconfirmed == ['t1'] and second.resumed.pending == 1
    assert 'not confirmed as published' in second.resumed.summary()
    sent = []
    got += second.step(sent.append)               # made again: the same fit, published
    assert len(sent) == 1
    got += run(second, msgs[j + 1:])
    assert_same_fits(got, want)
    second.close()
    assert TaskFitter(config(), state_dir=tmp_path).resumed.unconfirmed == []


def test_published_fits_are_confirmed_after_publish(tmp_path):
    fitter = TaskFitter(config(), state_dir=tmp_path)
    seen = []

    def publish(fit):
        seen.append(records(tmp_path)[-1])        # what is on disk while it is published
    run(fitter, [make_spec('a', 1), make_demo('a', 2)], publish)
    assert seen == ['fit']
    assert records(tmp_path) == ['config', 'task', 'demo', 'fit', 'published']


@pytest.mark.parametrize('keep', [1, 7, 40, -1])
def test_a_torn_last_record_is_dropped_and_reported(reference, tmp_path, keep):
    """The last record (a demonstration) cut short at several lengths: dropped, not fatal."""
    msgs, want = reference
    first = TaskFitter(config(), state_dir=tmp_path)
    got = run(first, msgs[:5])
    first.submit_demo(msgs[5])                     # its record is the last one
    first.close()
    path = tmp_path / STATE_LOG_NAME
    recs, full, _ = journal.read_log(path)
    data = path.read_bytes()
    last = len(journal.encode_record(*recs[-1]))
    start = full - last
    cut = data[:start + keep] if keep >= 0 else data[:-1]
    path.write_bytes(cut)
    second = TaskFitter(config(), state_dir=tmp_path)
    assert second.resumed.torn_bytes == len(cut) - start
    assert 'dropped a torn last record' in second.resumed.summary()
    assert path.stat().st_size == start             # truncated: the next record appends
    assert second.n_pending == 0                   # the torn demonstration is lost
    got += run(second, msgs[5:])                   # ... so the sender sends it again
    second.close()
    assert_same_fits(got, want)
    third = TaskFitter(config(), state_dir=tmp_path)
    assert third.resumed.torn_bytes == 0 and third.resumed.fits == len(want)


def test_a_torn_first_record_starts_afresh(tmp_path):
    TaskFitter(config(), state_dir=tmp_path).close()
    path = tmp_path / STATE_LOG_NAME
    path.write_bytes(path.read_bytes()[:12])
    fitter = TaskFitter(config(), state_dir=tmp_path)
    assert fitter.resumed.new and fitter.resumed.torn_bytes == 4
    assert records(tmp_path) == ['config']


def test_a_record_damaged_before_the_end_is_an_error(reference, tmp_path):
    msgs, _ = reference
    fitter = TaskFitter(config(), state_dir=tmp_path)
    run(fitter, msgs[:4])
    fitter.close()
    path = tmp_path / STATE_LOG_NAME
    data = bytearray(path.read_bytes())
    data[len(journal.LOG_MAGIC) + 60] ^= 0xFF     # inside the config record's body
    path.write_bytes(bytes(data))
    with pytest.raises(FitterStateError, match=r'is damaged: .*fails its SHA-256'):
        TaskFitter(config(), state_dir=tmp_path)
    # the lock was released on the way out: a fresh directory still works here
    TaskFitter(config(), state_dir=tmp_path / 'other').close()


def test_a_second_fitter_on_the_same_state_dir_is_refused_naming_the_holder(tmp_path):
    first = TaskFitter(config(), state_dir=tmp_path)
    with pytest.raises(FitterStateError, match=rf'in use by another process \(PID '
                                               rf'{os.getpid()} holds .*LOCK\)') as exc:
        TaskFitter(config(), state_dir=tmp_path)
    assert exc.value.pid == os.getpid()
    first.close()
    TaskFitter(config(), state_dir=tmp_path).close()


def test_other_base_learner_parameters_are_refused(tmp_path):
    TaskFitter(config(), state_dir=tmp_path).close()
    with pytest.raises(FitterStateError, match=r"different parameters \['hessian'\]"):
        TaskFitter(config(hessian='identity'), state_dir=tmp_path)


def test_an_unwritable_state_dir_is_refused(tmp_path):
    (tmp_path / 'file').write_text('x')
    with pytest.raises(FitterStateError, match='state_dir'):
        TaskFitter(config(), state_dir=tmp_path / 'file' / 'below')


def test_demonstrations_buffered_before_their_description_survive_a_restart(tmp_path):
    msgs = [make_demo('b', 7), make_demo('b', 8), make_spec('b', 3), make_demo('b', 9)]
    want = run(TaskFitter(config()), msgs)
    first = TaskFitter(config(), state_dir=tmp_path)
    got = run(first, msgs[:2])
    assert got == [] and first.stats()['demos_buffered'] == 2
    first.close()
    second = TaskFitter(config(), state_dir=tmp_path)
    assert second.stats()['demos_buffered'] == 2
    got += run(second, msgs[2:])
    assert_same_fits(got, want)


def test_a_failed_fit_drops_its_demonstrations_on_restart_too(tmp_path, monkeypatch):
    import elirl_ros.engine.fitter as mod
    real = mod.fit_task
    calls = []

    def flaky(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise ValueError('injected')
        return real(*args, **kw)
    monkeypatch.setattr(mod, 'fit_task', flaky)
    msgs = [make_spec('a', 1), make_demo('a', 2), make_demo('a', 3), make_demo('a', 4)]
    first = TaskFitter(config(), state_dir=tmp_path)
    got = run(first, msgs[:3])
    assert [f.n_demos for f in got] == [1] and first.rejects == {'fit_failed': 1}
    first.close()
    monkeypatch.undo()
    second = TaskFitter(config(), state_dir=tmp_path)
    assert second.resumed.pending == 0 and second.rejects == {}
    got += run(second, msgs[3:])
    assert [f.n_demos for f in got] == [1, 2]


class Node:
    """
    The fitter node's processing rule, without ROS.

    Messages are recorded as they arrive (``receive``) and queued; ``work``
    submits the queue (``received=True``) and steps; ``during`` arrive while the
    step publishes its first fit (as with the node's callback threads).
    """

    def __init__(self, fitter):
        self.fitter, self.queue, self.out = fitter, [], []

    def arrive(self, m):
        self.fitter.receive(m)
        self.queue.append(m)

    def work(self, during=()):
        batch, self.queue = self.queue, []
        for m in batch:
            if isinstance(m, TaskSpec):
                self.fitter.submit_task(m, received=True)
            else:
                self.fitter.submit_demo(m, received=True)
        during = list(during)

        def publish(fit):
            self.out.append(fit)
            while during:
                self.arrive(during.pop(0))
        self.fitter.step(publish)


def node_stream(node, upto=None):
    """Descriptions, a1, then b1, a2, c1 arriving during a1's fit, a step, then more."""
    script = [('arrive', make_spec(t, 10 + i)) for i, t in enumerate('abc')]
    script += [('work', ()), ('arrive', make_demo('a', 1)),
               ('work', (make_demo('b', 2), make_demo('a', 3), make_demo('c', 4))),
               ('work', ()), ('arrive', make_demo('b', 5)), ('work', ())]
    for op, arg in script[:upto]:
        node.arrive(arg) if op == 'arrive' else node.work(arg)
    return script[upto:] if upto is not None else []


def test_messages_received_but_still_queued_survive_in_their_order(tmp_path):
    """
    Killed with b1, a2, c1 recorded but still in the node's queue: nothing lost.

    They were received during a1's fit (so logged between its fit and published
    records); restarted, the fitter has them pending in their queue order (b, a,
    c: not the order of the tasks' first demonstrations) and its fits equal the
    uninterrupted run's, bit for bit.
    """
    want = Node(TaskFitter(config()))
    node_stream(want)
    first = Node(TaskFitter(config(), state_dir=tmp_path))
    rest = node_stream(first, upto=6)
    assert [m.task_id for m in first.queue] == ['b', 'a', 'c']   # received, not submitted
    first.fitter.close()
    second = Node(TaskFitter(config(), state_dir=tmp_path))
    assert second.fitter.resumed.pending == 3 and second.fitter.resumed.fits == 1
    second.fitter.step(second.out.append)          # the node steps restored demos first
    assert rest[0] == ('work', ())
    for op, arg in rest[1:]:
        second.arrive(arg) if op == 'arrive' else second.work(arg)
    assert [f.task_id for f in first.out + second.out] == ['a', 'b', 'a', 'c', 'b']
    assert_same_fits(first.out + second.out, want.out)


def test_an_identical_description_is_recorded_once(tmp_path):
    fitter = TaskFitter(config(), state_dir=tmp_path)
    spec = make_spec('a', 1)
    for _ in range(3):
        fitter.submit_task(spec)
    fitter.close()
    fitter = TaskFitter(config(), state_dir=tmp_path)
    fitter.receive(make_spec('a', 1))              # latched again after a restart
    assert records(tmp_path) == ['config', 'task']
    with pytest.raises(TypeError, match='TaskSpec or DemoRecord'):
        fitter.receive('a')
