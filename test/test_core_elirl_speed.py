"""The ELIRL update's fast paths give bit-identical results to the plain formulas."""

import types

import numpy as np
import pytest
import scipy.linalg

from elirl_ros.core import elirl as elirl_mod
from elirl_ros.core.elirl import ELIRL, ZERO_COLUMN_TOL
from elirl_ros.core.lifelong.solvers import Step


def reference_add(A, b, rec, out=None):
    """Spec 2 step 4 as written: ``A + (s s^T) kron H``, ``b + s kron (H alpha)`` (full A)."""
    if isinstance(rec, elirl_mod.TaskRecord):
        s, hessian, alpha = rec.s_basis, rec.hessian, rec.alpha
    else:
        s, hessian, alpha = rec
    return A + np.kron(np.outer(s, s), hessian), b + np.kron(s, hessian @ alpha)


def reference_solve(self, A, b, T, rng, d, start=None, factor=None, update=None):
    """
    Spec 2 steps 5-6 as written: ``M = A / T + lam I`` factored from C order.

    Returns ``(L, step)`` as ``ELIRL._solve`` does (the exact solver ignores
    ``start``, ``factor`` and ``update``; ``step`` records one factorisation).
    """
    M = A / T
    M[np.diag_indices_from(M)] += self.lam
    factor = scipy.linalg.cho_factor(M, lower=False, overwrite_a=True, check_finite=False)
    vec_L = scipy.linalg.cho_solve(factor, b / T, check_finite=False)
    L = vec_L.reshape((d, self.k), order='F').copy()
    for j in range(self.k):
        if L[:, j] @ L[:, j] < ZERO_COLUMN_TOL:
            L[:, j] = rng.standard_normal(d)
    return L, Step(vec_L, None, 0, True, False)


def psd(rng, d, rank):
    B = rng.normal(size=(d, rank))
    return B @ B.T / rank


def lower_blocks(M, d, k):
    """Return the blocks of ``M`` strictly below the block diagonal, flattened."""
    return np.concatenate([M[(j + 1) * d:, j * d:(j + 1) * d].ravel() for j in range(k)])


def upper_blocks(M, d, k):
    """Return the blocks on and above the block diagonal, flattened."""
    return np.concatenate([M[:(j + 1) * d, j * d:(j + 1) * d].ravel() for j in range(k)])


@pytest.mark.parametrize('order', ['C', 'F'])
@pytest.mark.parametrize('op', [np.add, np.subtract])
def test_kron_update_equals_kron_bit_for_bit_on_the_upper_block_triangle(op, order):
    rng = np.random.default_rng(1)
    d, k = 7, 3
    A = np.asarray(rng.normal(size=(d * k, d * k)), order=order)
    s, H = rng.normal(size=k), rng.normal(size=(d, d))   # not even symmetric
    want = op(A, np.kron(np.outer(s, s), H))
    got = elirl_mod._kron_update(A, s, H, op)
    assert got.shape == (d * k, d * k) and got.flags.f_contiguous
    assert np.array_equal(upper_blocks(got, d, k), upper_blocks(want, d, k))
    assert not lower_blocks(got, d, k).any()          # block-upper storage
    # into a used buffer (upper blocks overwritten, lower ones zero): the same bits
    buf = elirl_mod._block_upper(rng.normal(size=(d * k, d * k)), k)
    assert elirl_mod._kron_update(A, s, H, op, out=buf) is buf
    assert np.array_equal(buf, got)


def test_block_upper_storage_round_trips_a_symmetric_matrix():
    rng = np.random.default_rng(7)
    for d, k in [(1, 1), (5, 1), (4, 3), (6, 5)]:
        G = rng.normal(size=(d * k, d * k))
        M = G + G.T
        stored = elirl_mod._block_upper(M, k)
        assert not lower_blocks(stored, d, k).any()
        assert np.array_equal(upper_blocks(stored, d, k), upper_blocks(M, d, k))
        assert np.array_equal(elirl_mod._symmetrized(stored, k), M)
        assert np.array_equal(elirl_mod._symmetrized(M, k), M)
    odd = rng.normal(size=(5, 4))                       # not (dk, dk): a plain copy
    assert np.array_equal(elirl_mod._block_upper(odd, 2), odd)


def test_the_kronecker_update_reuses_a_buffer_with_the_same_results(monkeypatch):
    rng = np.random.default_rng(8)
    d, k = 6, 3
    # mostly new tasks; every 7th a revisit of an older task, every 11th of the last one
    ids = [f't{i - 5}' if i % 7 == 6 else f't{i - 1}' if i % 11 == 10 else f't{i}'
           for i in range(40)]
    stream = [(t, rng.normal(size=d), psd(rng, d, 3)) for t in ids]
    # an update allocates when no buffer is spare: the first two, and a revisit of an
    # older task (it writes two: the state without the task, then with it)
    older = sum(1 for i, (t, _, _) in enumerate(stream)
                if any(u == t for u, _, _ in stream[:i]) and stream[i - 1][0] != t)
    spare = ELIRL._spare

    def run():
        learner = ELIRL(k=k, mu=0.05, lam=1e-3, seed=4, solver='iterative')
        fresh = []

        def counted(self, dk):
            buf = spare(self, dk)
            fresh.append(buf is None)
            return buf

        with monkeypatch.context() as patch:
            patch.setattr(ELIRL, '_spare', counted)
            for t, a, H in stream:
                learner.observe(t, a, H)
        return learner, sum(fresh)

    fast, allocations = run()
    assert older == 5 and allocations <= 2 + older
    assert fast._spare_buffer is None or fast._spare_buffer.shape == (d * k, d * k)
    # the state's own arrays are never taken as spares, even without the reference count
    with monkeypatch.context() as patch:
        patch.setattr(elirl_mod, 'sys', types.SimpleNamespace(getrefcount=lambda obj: 0))
        uncounted, _ = run()
    spare = (lambda self, dk: None)   # noqa: E731 (no reuse at all)
    plain, plain_allocations = run()
    assert plain_allocations == len(stream) + older
    for other in (fast, uncounted):
        for name in ('L', 'A', 'b'):
            assert np.array_equal(getattr(other, name), getattr(plain, name)), name
        assert other.solver_stats() == plain.solver_stats()
    held = fast.A                                      # a copy: later updates leave it alone
    kept = held.copy()
    inner = fast._without.A                  # an internal array someone still holds
    inner_kept = inner.copy()
    fast.observe('new', *stream[4][1:])
    fast.observe('newer', *stream[5][1:])
    fast.observe('t3', *stream[3][1:])
    assert np.array_equal(held, kept) and not np.array_equal(fast.A, held)
    assert np.array_equal(inner, inner_kept)   # the reference count kept it from reuse


@pytest.mark.parametrize('symmetric', [True, False])
def test_solve_equals_the_c_order_formula_bit_for_bit(symmetric):
    rng = np.random.default_rng(2)
    d, k, T = 9, 4, 3
    G = rng.normal(size=(d * k, d * k))
    A = G @ G.T + (0 if symmetric else 1e-3 * rng.normal(size=G.shape))
    b = rng.normal(size=d * k)
    learner = ELIRL(k=k, mu=0.1, lam=1e-2, solver='exact')
    start = np.zeros((d, k))
    got, _ = learner._solve(A.copy(), b, T, np.random.default_rng(5), d, start, None)
    want, _ = reference_solve(learner, A.copy(), b, T, np.random.default_rng(5), d)
    assert np.array_equal(got, want)


def test_observe_and_revisits_match_the_reference_formulas(monkeypatch):
    rng = np.random.default_rng(3)
    d, k = 11, 3
    stream = [(f't{i % 6}', rng.normal(size=d), psd(rng, d, 4)) for i in range(14)]

    def run():
        learner = ELIRL(k=k, mu=0.05, lam=1e-3, seed=4)
        codes = [learner.observe(t, a, H).copy() for t, a, H in stream]
        learner.reencode_all()
        return learner, codes

    fast, fast_codes = run()
    monkeypatch.setattr(elirl_mod, '_add_contribution', reference_add)
    monkeypatch.setattr(ELIRL, '_solve', reference_solve)
    ref, ref_codes = run()
    for a, b in zip(fast_codes, ref_codes):
        assert np.array_equal(a, b)
    for name in ('L', 'A', 'b', 'L0'):
        assert np.array_equal(getattr(fast, name), getattr(ref, name)), name
    for t in ref.task_ids:
        assert np.array_equal(fast.code(t), ref.code(t)) and np.array_equal(
            fast.theta(t), ref.theta(t))


def _unstack_to_v1(header, arrays):
    """Return the same state in format version 1: four members per task."""
    arrays = dict(arrays)
    for name, rows in header['task_rows'].items():
        for i in range(len(header['tasks'])):
            arrays[f't{i}_{name}'] = arrays[f'task_{name}_{i // rows}'][i % rows]
    for key in [k for k in arrays if k.startswith('task_')]:
        del arrays[key]
    header = {k: v for k, v in header.items() if k != 'task_rows'}
    return dict(header, version=1), arrays


@pytest.mark.parametrize('stack_bytes', [elirl_mod.STACK_BYTES, 250])
def test_save_stacks_task_arrays_and_version_1_files_still_load(
        tmp_path, monkeypatch, stack_bytes):
    monkeypatch.setattr(elirl_mod, 'STACK_BYTES', stack_bytes)
    from elirl_ros.core.io import read_checked_npz, write_checked_npz
    rng = np.random.default_rng(6)
    d, k = 5, 2
    learner = ELIRL(k=k, mu=0.05, lam=1e-3, seed=1)
    for i in range(7):
        learner.observe(f't{i % 4}', rng.normal(size=d), psd(rng, d, 2),
                        metadata={'w': np.arange(2.0), 'n': i})
    path = tmp_path / 'v2.npz'
    learner.save(path)
    header, arrays = read_checked_npz(path, expected_format=elirl_mod.FORMAT_NAME,
                                      supported_versions={2})
    rows = header['task_rows']['hessian']
    assert rows == stack_bytes // (8 * d * d)               # 200 bytes per Hessian
    assert arrays['task_hessian_0'].shape == (min(rows, 4), d, d)
    assert len([k for k in arrays if k.startswith('task_hessian_')]) == -(-4 // rows)
    assert not any(name.endswith('_hessian') and name.startswith('t0') for name in arrays)
    write_checked_npz(tmp_path / 'v1.npz', *_unstack_to_v1(header, arrays))
    a, b = rng.normal(size=d), psd(rng, d, 2)
    for other in (ELIRL.load(path), ELIRL.load(tmp_path / 'v1.npz')):
        for name in ('L', 'A', 'b', 'L0'):
            assert np.array_equal(getattr(other, name), getattr(learner, name)), name
        for t in learner.task_ids:
            mine, theirs = learner.task(t), other.task(t)
            for f in ('alpha', 'hessian', 's', 's_basis'):
                assert np.array_equal(getattr(mine, f), getattr(theirs, f)), (t, f)
                assert not getattr(theirs, f).flags.writeable
            assert dict(theirs.metadata).keys() == dict(mine.metadata).keys()
        # continuing after the load is bit-identical (a revisit and a new task)
        other.observe('t1', a, b)
        other.observe('new', a, b)
        ref = ELIRL.load(path)
        ref.observe('t1', a, b)
        ref.observe('new', a, b)
        assert np.array_equal(other.L, ref.L) and np.array_equal(other.A, ref.A)
    empty = ELIRL(k=k, mu=0.1, lam=1e-2)
    empty.save(tmp_path / 'empty.npz')
    assert ELIRL.load(tmp_path / 'empty.npz').n_tasks == 0
