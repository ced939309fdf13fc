"""Tests for ELIRL's online shared basis (elirl_ros.core.elirl, spec 1-2)."""

import os

import numpy as np
import pytest
import scipy.linalg

from elirl_ros.core import elirl as elirl_mod
from elirl_ros.core.elirl import ELIRL, ELIRLStateError, project_psd
from elirl_ros.core.io import StateFileError, read_checked_npz, write_checked_npz
from elirl_ros.core.lasso import encode, kkt_violation


def _task(rng, d, rank=None, scale=1.0):
    rank = d if rank is None else rank
    B = rng.standard_normal((d, rank))
    return rng.standard_normal(d) * scale, B @ B.T / rank


def _tasks(seed, n, d, rank=None):
    rng = np.random.default_rng(seed)
    return [_task(rng, d, rank) for _ in range(n)]


def _direct_solve(A, b, T, lam, d, k):
    M = A / T + lam * np.eye(d * k)
    return np.linalg.solve(M, b / T).reshape((d, k), order="F")


def _contribution(s, H, alpha):
    """(s s^T) kron H and vec(H alpha s^T), vec column-major (spec 2 step 4)."""
    return np.kron(np.outer(s, s), H), (H @ np.outer(alpha, s)).reshape(-1, order="F")


def _state(m):
    return (None if m.L is None else m.L.copy(), None if m.A is None else m.A.copy(),
            None if m.b is None else m.b.copy(), m.task_ids, m.update_count,
            m._rng.bit_generator.state, {t: m.code(t).copy() for t in m.task_ids})


def _assert_same_state(s1, s2):
    for x, y in zip(s1, s2):
        if isinstance(x, np.ndarray) or x is None:
            assert (x is None and y is None) or np.array_equal(x, y)
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            assert x.keys() == y.keys()
            for key in x:
                assert np.array_equal(x[key], y[key])
        else:
            assert x == y


# --------------------------------------------------------------- closed form
@pytest.mark.parametrize("init_with_first_k", [True, False])
def test_update_matches_kronecker_closed_form(init_with_first_k):
    d, k, mu, lam = 6, 3, 0.05, 0.1
    tasks = _tasks(0, 7, d, rank=4)
    m = ELIRL(k, mu, lam, seed=1, init_with_first_k=init_with_first_k)
    A = np.zeros((d * k, d * k))
    b = np.zeros(d * k)
    rng = np.random.default_rng(1)
    L_prev = rng.standard_normal((d, k))
    for t, (alpha, H) in enumerate(tasks):
        s = m.observe(f"task{t}", alpha, H)
        if init_with_first_k and t < k:
            assert np.array_equal(s, np.eye(k)[t])
        else:
            np.testing.assert_allclose(s, encode(alpha, H, L_prev, mu), rtol=1e-12, atol=1e-14)
            assert kkt_violation(s, alpha, H, L_prev, mu) <= 1e-6
        dA, db = _contribution(s, H, alpha)
        A, b = A + dA, b + db
        np.testing.assert_allclose(m.A, A, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(m.b, b, rtol=1e-13, atol=1e-13)
        L_ref = _direct_solve(A, b, t + 1, lam, d, k)
        for j in range(k):
            if L_ref[:, j] @ L_ref[:, j] >= 1e-10:   # otherwise re-drawn (step 6)
                np.testing.assert_allclose(m.L[:, j], L_ref[:, j], rtol=1e-9, atol=1e-12)
        assert m.n_tasks == t + 1
        assert m.update_count == t + 1
        L_prev = m.L.copy()
    for t in range(len(tasks)):
        np.testing.assert_array_equal(m.theta(f"task{t}"), m.L @ m.code(f"task{t}"))


def test_observe_symmetrises_and_clips_the_hessian():
    d, k = 4, 2
    rng = np.random.default_rng(3)
    alpha = rng.standard_normal(d)
    H_bad = rng.standard_normal((d, d))          # neither symmetric nor PSD
    m = ELIRL(k, 0.1, 0.1, seed=0)
    m.observe("a", alpha, H_bad)
    H_used = m.task("a").hessian
    np.testing.assert_array_equal(H_used, project_psd(H_bad))
    assert np.array_equal(H_used, H_used.T)
    assert np.linalg.eigvalsh(H_used)[0] >= -1e-12
    np.testing.assert_allclose(m.A, np.kron(np.outer([1.0, 0.0], [1.0, 0.0]), H_used))


def test_project_psd():
    H = np.diag([2.0, -1.0, 0.5])
    np.testing.assert_allclose(project_psd(H), np.diag([2.0, 0.0, 0.5]), atol=1e-15)
    P = np.array([[2.0, 1.0], [1.0, 2.0]])
    assert np.array_equal(project_psd(P), P)      # PSD input is not perturbed


# -------------------------------------------------------- zero-column re-draw
def test_zero_columns_are_redrawn_from_the_seeded_generator():
    d, k, seed = 5, 3, 7
    alpha, H = _tasks(0, 1, d)[0]
    m = ELIRL(k, 0.1, 0.1, seed=seed)
    m.observe("only", alpha, H)   # one-hot e_0: columns 1, 2 of the solve are exactly 0
    rng = np.random.default_rng(seed)
    L0 = rng.standard_normal((d, k))
    np.testing.assert_array_equal(m.L0, L0)
    np.testing.assert_array_equal(m.L[:, 1], rng.standard_normal(d))
    np.testing.assert_array_equal(m.L[:, 2], rng.standard_normal(d))
    dA, db = _contribution(np.eye(k)[0], H, alpha)
    np.testing.assert_allclose(m.L[:, 0], _direct_solve(dA, db, 1, 0.1, d, k)[:, 0],
                               rtol=1e-12)
    other = ELIRL(k, 0.1, 0.1, seed=seed + 1)
    other.observe("only", alpha, H)
    assert not np.array_equal(other.L[:, 1], m.L[:, 1])


def test_zero_hessian_task_column_is_redrawn():
    d, k = 4, 2
    m = ELIRL(k, 0.1, 0.1, seed=0)
    m.observe("t0", np.ones(d), np.zeros((d, d)))
    m.observe("t1", np.ones(d), np.zeros((d, d)))
    assert np.all(np.sum(m.L ** 2, axis=0) >= 1e-10)
    assert np.array_equal(m.A, np.zeros((d * k, d * k)))


# ---------------------------------------------------------------- revisits
@pytest.mark.parametrize("init_with_first_k", [True, False])
@pytest.mark.parametrize("n_before", [0, 1, 3, 5])
def test_revisit_of_most_recent_task_equals_first_arrival(init_with_first_k, n_before):
    d, k = 5, 3
    tasks = _tasks(10, n_before + 3, d, rank=3)
    first, new1, new2 = tasks[n_before], tasks[n_before + 1], tasks[n_before + 2]
    m = ELIRL(k, 0.05, 0.2, seed=4, init_with_first_k=init_with_first_k)
    ref = ELIRL(k, 0.05, 0.2, seed=4, init_with_first_k=init_with_first_k)
    for t in range(n_before):
        m.observe(t, *tasks[t])
        ref.observe(t, *tasks[t])
    m.observe("x", *first)
    m.observe("x", *new1)          # two consecutive revisits: only the last counts
    m.observe("x", *new2)
    ref.observe("x", *new2)
    for attr in ("A", "b", "L", "L0"):
        assert np.array_equal(getattr(m, attr), getattr(ref, attr)), attr
    assert np.array_equal(m.theta("x"), ref.theta("x"))
    assert m.n_tasks == ref.n_tasks == n_before + 1
    assert m.task("x").n_observations == 3
    # ... and the two learners stay identical afterwards (same generator state).
    more = _tasks(11, 3, d)
    for i, (alpha, H) in enumerate(more):
        m.observe(f"m{i}", alpha, H)
        ref.observe(f"m{i}", alpha, H)
    assert np.array_equal(m.L, ref.L)


@pytest.mark.parametrize("revisited", [1, 4])
def test_revisit_of_older_task_follows_the_spec_procedure(revisited):
    d, k, mu, lam = 5, 2, 0.05, 0.1
    tasks = _tasks(20, 6, d)
    m = ELIRL(k, mu, lam, seed=2)
    for t, (alpha, H) in enumerate(tasks):
        m.observe(t, alpha, H)
    records = {t: m.task(t) for t in m.task_ids}
    alpha_new, H_new = _task(np.random.default_rng(99), d)
    # Direct recomputation: A, b without the task, L with T - 1 tasks.
    A = sum(_contribution(r.s_basis, r.hessian, r.alpha)[0]
            for t, r in records.items() if t != revisited)
    b = sum(_contribution(r.s_basis, r.hessian, r.alpha)[1]
            for t, r in records.items() if t != revisited)
    L_without = _direct_solve(A, b, len(tasks) - 1, lam, d, k)
    assert np.all(np.sum(L_without ** 2, axis=0) >= 1e-10)
    # T = 6 > k: the initialisation phase is over, so a revisit of one of the
    # first k tasks is re-encoded against L without it like any other task.
    s_new = encode(alpha_new, H_new, L_without, mu)
    assert np.count_nonzero(s_new) > 1 or not np.array_equal(s_new, np.eye(k)[revisited])
    dA, db = _contribution(s_new, H_new, alpha_new)
    L_new = _direct_solve(A + dA, b + db, len(tasks), lam, d, k)
    s = m.observe(revisited, alpha_new, H_new)
    np.testing.assert_allclose(s, s_new, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m.A, A + dA, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.b, b + db, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(m.L, L_new, rtol=1e-9, atol=1e-12)
    assert m.n_tasks == len(tasks)
    assert m.task_ids == tuple(range(len(tasks)))
    assert m.task(revisited).index == revisited
    np.testing.assert_array_equal(m.task(revisited).alpha, alpha_new)


def test_revisit_of_a_first_k_task_is_re_encoded_once_the_initialisation_is_over():
    """Spec 2, revisits: encode against the current L, also for a one-hot task."""
    d, k, mu, lam = 5, 3, 0.01, 0.1
    tasks = _tasks(21, 5, d)
    m = ELIRL(k, mu, lam, seed=2)
    for t, (alpha, H) in enumerate(tasks):
        m.observe(t, alpha, H)
    np.testing.assert_array_equal(m.code(0), np.eye(k)[0])     # one-hot on arrival
    alpha_new, H_new = _task(np.random.default_rng(98), d)
    s = m.observe(0, alpha_new, H_new)
    assert not np.array_equal(s, np.eye(k)[0])
    L_without = m._without.L
    assert kkt_violation(s, alpha_new, H_new, L_without, mu) < 1e-9
    np.testing.assert_array_equal(s, encode(alpha_new, H_new, L_without, mu))
    # consecutive revisits still depend only on the last one
    s2 = m.observe(0, alpha_new, H_new)
    np.testing.assert_array_equal(s, s2)


@pytest.mark.parametrize("revisited", [0, 1, 2])
def test_revisit_during_the_initialisation_phase_keeps_the_one_hot_code(revisited):
    """
    Documented exception: while T <= k the basis without the task is random there.

    The column the task's one-hot code filled is re-drawn at random in the
    basis without it, so encoding against that would fit noise; the code stays
    e_index, and a revisit of the most recent task equals its first arrival.
    """
    d, k = 4, 3
    tasks = _tasks(22, 3, d)
    m = ELIRL(k, 0.01, 0.1, seed=2)
    for t, (alpha, H) in enumerate(tasks):
        m.observe(t, alpha, H)
    alpha_new, H_new = _task(np.random.default_rng(97), d)
    s = m.observe(revisited, alpha_new, H_new)
    np.testing.assert_array_equal(s, np.eye(k)[revisited])


# ------------------------------------------------------------ re-optimisation
def test_reencode_all_keeps_basis_and_refits_codes():
    d, k, mu = 6, 3, 0.05
    tasks = _tasks(30, 6, d)
    m = ELIRL(k, mu, 0.1, seed=0)
    for t, (alpha, H) in enumerate(tasks):
        m.observe(t, alpha, H)
    before = (m.L.copy(), m.A.copy(), m.b.copy())
    basis_codes = {t: m.task(t).s_basis.copy() for t in m.task_ids}
    version = m.update_count
    codes = m.reencode_all()
    assert np.array_equal(m.L, before[0]) and np.array_equal(m.A, before[1])
    assert np.array_equal(m.b, before[2])
    assert m.update_count == version + 1
    for t, (alpha, H) in enumerate(tasks):
        np.testing.assert_array_equal(codes[t], m.code(t))
        np.testing.assert_allclose(m.code(t), encode(alpha, H, m.L, mu), atol=1e-12)
        assert np.array_equal(m.task(t).s_basis, basis_codes[t])
        np.testing.assert_allclose(m.theta(t), m.L @ m.code(t))
    assert not np.array_equal(m.code(0), basis_codes[0])   # one-hot code was re-optimised
    # A later revisit subtracts the code that is in A and b, not the re-optimised one.
    alpha_new, H_new = _task(np.random.default_rng(5), d)
    A_wo = m.A - _contribution(basis_codes[4], tasks[4][1], tasks[4][0])[0]
    m.observe(4, alpha_new, H_new)
    s4 = m.task(4).s_basis
    np.testing.assert_allclose(m.A, A_wo + _contribution(s4, H_new, alpha_new)[0],
                               rtol=1e-12, atol=1e-12)


def test_encode_does_not_change_state():
    d, k, mu = 5, 2, 0.1
    tasks = _tasks(40, 4, d)
    m = ELIRL(k, mu, 0.1, seed=0)
    with pytest.raises(ValueError, match="not initialised"):
        m.encode(*tasks[0])
    for t, (alpha, H) in enumerate(tasks[:3]):
        m.observe(t, alpha, H)
    before = _state(m)
    s = m.encode(*tasks[3])
    np.testing.assert_array_equal(s, encode(tasks[3][0], tasks[3][1], m.L, mu))
    _assert_same_state(before, _state(m))


# ------------------------------------------------------------ determinism
def test_determinism_bit_identical():
    tasks = _tasks(50, 8, 6)

    def run():
        m = ELIRL(3, 0.02, 0.05, seed=11, init_with_first_k=False)
        for t, (alpha, H) in enumerate(tasks):
            m.observe(t, alpha, H)
        m.observe(2, *tasks[5])
        return m

    a, b = run(), run()
    for t in a.task_ids:
        assert np.array_equal(a.theta(t), b.theta(t))
    assert np.array_equal(a.L, b.L) and np.array_equal(a.A, b.A)


# ------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), r"k must be an integer >= 1; got k=0"),
    (dict(k=2.5), r"k must be an integer >= 1"),
    (dict(mu=-0.1), r"mu must be a finite number >= 0; got mu=-0.1"),
    (dict(lam=0.0), r"lam must be a finite number > 0; got lam=0.0"),
    (dict(lam=-1), r"lam must be a finite number > 0"),
    (dict(lam=float("nan")), r"lam must be a finite number > 0"),
    (dict(seed=-1), r"seed must be an integer >= 0"),
    (dict(init_with_first_k="yes"), r"init_with_first_k must be a bool"),
])
def test_bad_hyper_parameters(kwargs, match):
    args = dict(k=2, mu=0.1, lam=0.1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ELIRL(**args)


@pytest.mark.parametrize("args, match", [
    (("t", np.ones(5), np.eye(5)), r"alpha must have shape \(4,\) \(the learner's d\)"),
    (("t", np.ones(4), np.eye(5)), r"hessian must have shape \(4, 4\)"),
    (("t", np.ones(4), np.ones((4, 3))), r"hessian must be a square matrix"),
    (("t", np.ones((4, 1)), np.eye(4)), r"alpha must have shape \(d,\)"),
    (("t", np.array([1.0, np.nan, 0, 0]), np.eye(4)), r"alpha must be finite"),
    (("t", np.ones(4), np.diag([1.0, np.inf, 1, 1])), r"hessian must be finite"),
    (("", np.ones(4), np.eye(4)), r"task_id must be a non-empty string"),
    ((True, np.ones(4), np.eye(4)), r"task_id must be a str or an int"),
    ((1.5, np.ones(4), np.eye(4)), r"task_id must be a str or an int"),
])
def test_bad_observe_raises_and_leaves_state_unchanged(args, match):
    m = ELIRL(2, 0.1, 0.1, seed=0)
    for t, (alpha, H) in enumerate(_tasks(60, 3, 4)):
        m.observe(f"t{t}", alpha, H)
    before = _state(m)
    with pytest.raises(ValueError, match=match):
        m.observe(*args)
    _assert_same_state(before, _state(m))
    # A revisit of an existing task failing validation changes nothing either.
    with pytest.raises(ValueError, match=match if args[0] in ("t",) else "."):
        m.observe("t2" if args[0] == "t" else args[0], *args[1:])
    _assert_same_state(before, _state(m))


def test_failure_inside_the_update_leaves_state_unchanged(monkeypatch):
    m = ELIRL(2, 0.1, 0.1, seed=0, init_with_first_k=False)
    tasks = _tasks(61, 4, 4)
    for t, (alpha, H) in enumerate(tasks[:3]):
        m.observe(t, alpha, H)
    before = _state(m)

    def boom(*a, **kw):
        raise np.linalg.LinAlgError("simulated failure")

    monkeypatch.setattr(scipy.linalg, "cho_factor", boom)
    for tid in (3, 0, 2):   # new task, older revisit, most-recent revisit
        with pytest.raises(np.linalg.LinAlgError):
            m.observe(tid, *tasks[3])
        _assert_same_state(before, _state(m))


def test_bad_metadata():
    m = ELIRL(2, 0.1, 0.1)
    alpha, H = _tasks(62, 1, 3)[0]
    with pytest.raises(ValueError, match=r"metadata\['x'\] must be an ndarray, str, int"):
        m.observe("a", alpha, H, metadata={"x": [1, 2]})
    with pytest.raises(ValueError, match="metadata keys must be non-empty strings"):
        m.observe("a", alpha, H, metadata={3: 1})
    with pytest.raises(ValueError, match="numeric or bool array"):
        m.observe("a", alpha, H, metadata={"x": np.array(["a"], dtype=object)})
    assert m.n_tasks == 0 and m.L is None


def test_unknown_task_id():
    m = ELIRL(2, 0.1, 0.1)
    with pytest.raises(KeyError, match="unknown task_id 'nope'"):
        m.theta("nope")
    m.observe("a", *_tasks(63, 1, 3)[0])
    with pytest.raises(KeyError, match=r"unknown task_id 'nope'; known tasks: \['a'\]"):
        m.code("nope")
    with pytest.raises(KeyError, match="unknown task_id"):
        m.task(["unhashable"])


def test_arrays_are_read_only():
    m = ELIRL(2, 0.1, 0.1)
    m.observe("a", *_tasks(64, 1, 3)[0])
    for arr in (m.L, m.A, m.b, m.code("a"), m.task("a").alpha, m.task("a").hessian):
        with pytest.raises(ValueError):
            arr[0] = 1.0


# -------------------------------------------------------------- persistence
def _trained(init_with_first_k=False, n=5, d=5, k=3):
    m = ELIRL(k, 0.03, 0.1, seed=5, init_with_first_k=init_with_first_k)
    for t, (alpha, H) in enumerate(_tasks(70, n, d, rank=2)):
        meta = {"n_demos": t + 1, "converged": t % 2 == 0, "nll": 1.5 * t,
                "note": f"task {t}", "hist": np.arange(t + 1, dtype=np.int32)}
        m.observe(f"t{t}" if t % 2 else t, alpha, H, metadata=meta)
    return m


def _assert_equal_learners(a, b):
    assert (a.k, a.mu, a.lam, a.seed, a.init_with_first_k) == (
        b.k, b.mu, b.lam, b.seed, b.init_with_first_k)
    assert a.task_ids == b.task_ids and a.update_count == b.update_count
    for attr in ("L", "L0", "A", "b"):
        x, y = getattr(a, attr), getattr(b, attr)
        assert (x is None and y is None) or np.array_equal(x, y), attr
    assert a._rng.bit_generator.state == b._rng.bit_generator.state
    for t in a.task_ids:
        ra, rb = a.task(t), b.task(t)
        assert np.array_equal(a.theta(t), b.theta(t))
        for f in ("alpha", "hessian", "s", "s_basis"):
            assert np.array_equal(getattr(ra, f), getattr(rb, f)), f
        assert (ra.index, ra.n_observations) == (rb.index, rb.n_observations)
        assert ra.metadata.keys() == rb.metadata.keys()
        for key, value in ra.metadata.items():
            other = rb.metadata[key]
            assert type(value) is type(other)
            if isinstance(value, np.ndarray):
                assert value.dtype == other.dtype and np.array_equal(value, other)
            else:
                assert value == other


@pytest.mark.parametrize("init_with_first_k", [True, False])
def test_save_load_round_trip_and_identical_continuation(tmp_path, init_with_first_k):
    m = _trained(init_with_first_k)
    m.reencode_all()
    path = tmp_path / "kb.npz"
    m.save(path)
    loaded = ELIRL.load(path)
    _assert_equal_learners(m, loaded)
    # Same future: revisit of the most recent task, an older revisit, new tasks
    # (column re-draws use the restored generator).
    steps = [("t3", 0), (4, 1), (1, 2), ("new", 3), ("new2", 4), ("new2", 5)]
    extra = _tasks(71, 6, 5)
    for tid, i in steps:
        m.observe(tid, *extra[i])
        loaded.observe(tid, *extra[i])
        _assert_equal_learners(m, loaded)
    assert not os.listdir(tmp_path) == []
    assert [p for p in os.listdir(tmp_path) if p.startswith(".tmp")] == []


def test_save_load_empty_learner(tmp_path):
    m = ELIRL(4, 0.5, 0.01, seed=9)
    m.save(tmp_path / "empty.npz")
    loaded = ELIRL.load(tmp_path / "empty.npz")
    _assert_equal_learners(m, loaded)
    alpha, H = _tasks(72, 1, 3)[0]
    m.observe("a", alpha, H)
    loaded.observe("a", alpha, H)
    _assert_equal_learners(m, loaded)


def test_load_truncated_file(tmp_path):
    path = tmp_path / "kb.npz"
    _trained().save(path)
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 20):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises(ELIRLStateError, match="truncated or corrupt"):
            ELIRL.load(bad)


def _in_member_data(path):
    """
    Return a map of a byte position to the nearest one inside an archive member's data.

    The zip reader takes the sizes from the central directory, so a flip in a local
    header's zip64 extra field changes nothing it reads (the load then succeeds with
    the right data); the checksum is about the data.
    """
    import zipfile
    spans = []
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            f.seek(info.header_offset + 26)
            n_name, n_extra = np.frombuffer(f.read(4), dtype="<u2")
            start = info.header_offset + 30 + int(n_name) + int(n_extra)
            spans.append((start, start + info.compress_size))

    def nearest(pos):
        return min((min(max(pos, a), b - 1) for a, b in spans if b > a),
                   key=lambda q: abs(q - pos))
    return nearest


def test_load_flipped_byte(tmp_path):
    path = tmp_path / "kb.npz"
    _trained().save(path)
    data = bytearray(path.read_bytes())
    for pos in map(_in_member_data(path), (len(data) // 3, len(data) // 2, 2 * len(data) // 3)):
        flipped = bytearray(data)
        flipped[pos] ^= 0x01
        bad = tmp_path / f"flip{pos}.npz"
        bad.write_bytes(bytes(flipped))
        with pytest.raises(ELIRLStateError, match="corrupt|checksum"):
            ELIRL.load(bad)


def test_load_tampered_array_fails_checksum(tmp_path):
    path = tmp_path / "kb.npz"
    _trained().save(path)
    with np.load(path, allow_pickle=False) as z:
        members = {name: z[name] for name in z.files}
    members["L"] = members["L"] + 1e-12
    with open(tmp_path / "tampered.npz", "wb") as fh:
        np.savez(fh, **members)
    with pytest.raises(ELIRLStateError, match="failed its checksum"):
        ELIRL.load(tmp_path / "tampered.npz")
    assert issubclass(ELIRLStateError, ValueError)


def test_load_wrong_version_and_format(tmp_path):
    path = tmp_path / "kb.npz"
    _trained().save(path)
    header, arrays = read_checked_npz(path, expected_format=elirl_mod.FORMAT_NAME,
                                      supported_versions={elirl_mod.FORMAT_VERSION})
    write_checked_npz(tmp_path / "v99.npz", dict(header, version=99), arrays)
    with pytest.raises(ELIRLStateError, match="unsupported format version 99"):
        ELIRL.load(tmp_path / "v99.npz")
    write_checked_npz(tmp_path / "other.npz", dict(header, format="something.else"), arrays)
    with pytest.raises(ELIRLStateError, match="has format 'something.else'"):
        ELIRL.load(tmp_path / "other.npz")
    np.savez(tmp_path / "plain.npz", L=np.zeros(3))
    with pytest.raises(ELIRLStateError, match="no header or checksum"):
        ELIRL.load(tmp_path / "plain.npz")
    with pytest.raises(FileNotFoundError, match="no state file"):
        ELIRL.load(tmp_path / "missing.npz")


def test_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "kb.npz"
    m = _trained()
    m.save(path)
    original = path.read_bytes()
    m.observe("later", *_tasks(73, 1, 5)[0])

    real_savez = np.savez

    def failing_savez(fh, **members):
        real_savez(fh, **members)
        fh.seek(fh.tell() // 2)
        fh.truncate()
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(OSError, match="simulated"):
        m.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == original
    assert sorted(os.listdir(tmp_path)) == ["kb.npz"]
    _assert_equal_learners(_trained(), ELIRL.load(path))
    m.save(path)   # a successful save replaces the file
    assert ELIRL.load(path).n_tasks == m.n_tasks


def test_state_file_error_is_value_error():
    assert issubclass(StateFileError, ValueError)


# ------------------------------------------------- recovery (needs MaxEnt IRL)
def _grid_transitions(n, p_intended=0.7):
    """Dense P[s, a, s'] of an n x n grid, actions stay/+y/+x/-y/-x, slip."""
    moves = [(0, 0), (0, 1), (1, 0), (0, -1), (-1, 0)]
    S, A = n * n, len(moves)
    xs, ys = np.divmod(np.arange(S), n)
    succ = np.stack([np.clip(xs + dx, 0, n - 1) * n + np.clip(ys + dy, 0, n - 1)
                     for dx, dy in moves], axis=1)                       # (S, A)
    P = np.zeros((S, A, S))
    p_other = (1.0 - p_intended) / (A - 1)
    for a in range(A):
        for b in range(A):
            P[np.arange(S), a, succ[:, b]] += p_intended if a == b else p_other
    return P


def _normalised_distance(F, theta_a, theta_b):
    def z(r):
        r = r - r.mean()
        sd = np.sqrt(np.mean(r * r))
        return r / sd if sd > 1e-12 else np.zeros_like(r)
    return float(np.linalg.norm(z(F @ theta_a) - z(F @ theta_b)))


def _recovery_run(seed, n_tasks=20, d_raw=8, k=3, n_demos=2, length=10):
    """Synthetic family theta*_t = L* s*_t (sparse s*), random 5x5 grid tasks."""
    import warnings

    maxent = pytest.importorskip("elirl_ros.core.maxent")
    from elirl_ros.core.mdp import TabularMDP, sample_demos

    rng = np.random.default_rng(seed)
    P = _grid_transitions(5)
    d = d_raw + 1
    L_star = rng.standard_normal((d, k))
    L_star[-1] = 0.0                                   # the bias carries no preference
    learner = maxent.MaxEntIRL(hessian="covariance", l2=1e-2)
    model = ELIRL(k, 0.1, 1e-2, seed=seed)
    tasks = []
    for t in range(n_tasks):
        F = np.hstack([(rng.random((25, d_raw)) < 0.3).astype(float), np.ones((25, 1))])
        s_star = np.zeros(k)
        idx = rng.choice(k, size=int(rng.integers(1, 3)), replace=False)
        s_star[idx] = rng.uniform(0.5, 1.5, idx.size) * rng.choice([-1.0, 1.0], idx.size)
        theta_star = 4.0 * L_star @ s_star
        mdp = TabularMDP(P, F, discount=0.9)
        demos = sample_demos(mdp, maxent.soft_policy(mdp, theta_star), n_demos, length, rng)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = learner.fit(mdp, demos)
        model.observe(t, fit.alpha, fit.hessian)
        tasks.append((F, theta_star, np.asarray(fit.alpha)))
    single = np.mean([_normalised_distance(F, th, a) for F, th, a in tasks])
    online = np.mean([_normalised_distance(F, th, model.theta(t))
                      for t, (F, th, _) in enumerate(tasks)])
    model.reencode_all()
    reopt = np.mean([_normalised_distance(F, th, model.theta(t))
                     for t, (F, th, _) in enumerate(tasks)])
    return single, online, reopt


@pytest.mark.slow
def test_elirl_recovers_shared_structure_better_than_single_task_maxent():
    """
    With 2 demos per task, ELIRL (covariance H) beats single-task MaxEnt.

    Measured at writing (seeds 0-3, means): single 2.95, online ELIRL 2.69,
    re-optimised 2.57 (normalised reward distance, at most 10); re-optimised
    won on every seed, online on 3 of 4.  With the ``exact`` Hessian the
    gain was not reliable (see the helper's report), so this test uses
    ``covariance``.
    """
    pytest.importorskip("elirl_ros.core.maxent")
    results = np.array([_recovery_run(seed) for seed in range(4)])
    single, online, reopt = results.mean(axis=0)
    assert reopt < single - 0.2, results
    assert online < single, results
    assert np.sum(results[:, 2] < results[:, 0]) >= 3, results


def test_save_load_without_last_task_state(tmp_path):
    """A learner lacking the 'state without the last task' (A, b stored in full)."""
    m = _trained()
    m._without = None
    m.save(tmp_path / "kb.npz")
    loaded = ELIRL.load(tmp_path / "kb.npz")
    _assert_equal_learners(m, loaded)
    assert loaded._without is None
    extra = _tasks(74, 2, 5)
    for tid, (alpha, H) in zip(("t3", "z"), extra):   # revisit by subtraction, new task
        m.observe(tid, alpha, H)
        loaded.observe(tid, alpha, H)
        _assert_equal_learners(m, loaded)


@pytest.mark.parametrize("init_with_first_k", [True, False])
def test_random_revisit_sequences_keep_the_accumulator_invariant(init_with_first_k):
    """After any mix of new tasks and revisits, A and b equal the sum over records."""
    d, k, lam = 4, 3, 0.05
    rng = np.random.default_rng(80)
    m = ELIRL(k, 0.02, lam, seed=3, init_with_first_k=init_with_first_k)
    for _ in range(40):
        tid = int(rng.integers(0, 8))
        m.observe(tid, *_task(rng, d, rank=int(rng.integers(1, d + 1))))
        if rng.random() < 0.1:
            m.reencode_all()
    recs = [m.task(t) for t in m.task_ids]
    A = sum(_contribution(r.s_basis, r.hessian, r.alpha)[0] for r in recs)
    b = sum(_contribution(r.s_basis, r.hessian, r.alpha)[1] for r in recs)
    np.testing.assert_allclose(m.A, A, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(m.b, b, rtol=1e-10, atol=1e-10)
    L = _direct_solve(A, b, m.n_tasks, lam, d, k)
    np.testing.assert_allclose(m.L, L, rtol=1e-8, atol=1e-10)
    assert m.n_tasks == len(set(m.task_ids)) <= 8
    assert sum(r.n_observations for r in recs) == 40


# ------------------------------------------------- the objective itself (item 7)
def _lifelong_objective(L, records, lam):
    """Spec 1 with the codes fixed (those in A, b): 1/T sum r^T H r + lam |L|^2, r = a - L s."""
    total = 0.0
    for r in records:
        res = r.alpha - L @ r.s_basis
        total += res @ r.hessian @ res
    return total / len(records) + lam * np.sum(L * L)


@pytest.mark.parametrize("init_with_first_k", [True, False])
def test_basis_update_is_a_stationary_point_of_the_lifelong_objective(init_with_first_k):
    """Central finite differences of the objective itself vanish at the updated L."""
    d, k, lam = 5, 3, 0.07
    m = ELIRL(k, 0.05, lam, seed=6, init_with_first_k=init_with_first_k)
    for t, (alpha, H) in enumerate(_tasks(60, 7, d, rank=4)):
        m.observe(t, alpha, H)
    m.observe(2, *_task(np.random.default_rng(61), d))        # a revisit as well
    records = [m.task(t) for t in m.task_ids]
    L = np.array(m.L)
    eps = 1e-5
    grad = np.zeros_like(L)
    for i in range(d):
        for j in range(k):
            E = np.zeros_like(L)
            E[i, j] = eps
            grad[i, j] = (_lifelong_objective(L + E, records, lam)
                          - _lifelong_objective(L - E, records, lam)) / (2 * eps)
    scale = 2 * lam * np.max(np.abs(L))
    assert np.max(np.abs(grad)) < 1e-7 * max(scale, 1.0)
    # ... and a minimum: every random perturbation increases the objective
    f0 = _lifelong_objective(L, records, lam)
    rng = np.random.default_rng(62)
    for _ in range(20):
        assert _lifelong_objective(L + 1e-3 * rng.standard_normal(L.shape), records, lam) > f0


@pytest.mark.parametrize("init_with_first_k", [True, False])
def test_one_task_mu_zero_small_lam_reproduces_alpha_on_the_range_of_H(init_with_first_k):
    d, k = 6, 3
    rng = np.random.default_rng(63)
    alpha, H = _task(rng, d, rank=3)          # H singular: rank 3 of 6
    for lam in (1e-4, 1e-7, 1e-10):
        m = ELIRL(k, 0.0, lam, seed=1, init_with_first_k=init_with_first_k)
        m.observe("only", alpha, H)
        theta = m.theta("only")
        w, V = np.linalg.eigh(H)
        rng_H = V[:, w > 1e-10 * w.max()]                   # orthonormal basis of range(H)
        err = np.max(np.abs(rng_H.T @ (theta - alpha))) / np.max(np.abs(rng_H.T @ alpha))
        assert err < 1e3 * lam
        assert np.max(np.abs(H @ (theta - alpha))) < 1e3 * lam * np.max(np.abs(H @ alpha))


def _grid_mdp(rng, n=3, slip=0.2):
    """Build an n x n grid: 4 moves with slip, 2 random features plus the bias (d = 3)."""
    from elirl_ros.core.mdp import TabularMDP
    S, A = n * n, 4
    P = np.zeros((S, A, S))
    moves = [(0, 1), (1, 0), (0, -1), (-1, 0)]
    for s in range(S):
        x, y = divmod(s, n)
        for a in range(A):
            for b, (dx, dy) in enumerate(moves):
                nx, ny = min(max(x + dx, 0), n - 1), min(max(y + dy, 0), n - 1)
                P[s, a, nx * n + ny] += (1 - slip) if a == b else slip / (A - 1)
    F = np.c_[rng.random((S, 2)) < 0.4, np.ones(S)].astype(float)
    return TabularMDP(P, F, discount=0.9)


def test_end_to_end_exact_hessian_codes_satisfy_kkt_with_d_less_than_k():
    """
    Check KKT end to end: exact Hessians (singular along the bias), d = 3 < k = 4.

    With a zero Hessian among the first k tasks, every code satisfies the lasso
    KKT conditions against the L it was encoded with, and after reencode_all
    against the final L.
    """
    from elirl_ros.core.maxent import MaxEntIRL, soft_policy
    from elirl_ros.core.mdp import sample_demos
    d, k, mu, lam = 3, 4, 1e-3, 1e-2
    rng = np.random.default_rng(64)
    m = ELIRL(k, mu, lam, seed=5)
    learner = MaxEntIRL("exact", l2=1e-2)
    for t in range(9):
        mdp = _grid_mdp(rng)
        theta_true = np.r_[rng.normal(size=2) * 2, 0.0]
        demos = sample_demos(mdp, soft_policy(mdp, theta_true), 4, 6, rng)
        fit = learner.fit(mdp, demos)
        bias = np.eye(d)[-1]
        assert np.max(np.abs(fit.hessian @ bias)) < 1e-8 * np.max(np.abs(fit.hessian))
        H = np.zeros((d, d)) if t == 1 else fit.hessian
        L_before = None if m.L is None else np.array(m.L)
        s = m.observe(t, fit.alpha, H)
        if t < k:
            np.testing.assert_array_equal(s, np.eye(k)[t])
        else:
            assert kkt_violation(s, fit.alpha, H, L_before, mu) < 1e-6 * max(mu, 1.0)
        assert np.all(np.isfinite(m.L)) and np.all(np.sum(m.L ** 2, axis=0) >= 1e-10)
    codes = m.reencode_all()
    for t in m.task_ids:
        rec = m.task(t)
        assert kkt_violation(codes[t], rec.alpha, rec.hessian, m.L, mu) < 1e-6 * max(mu, 1.0)
    np.testing.assert_array_equal(codes[1], np.zeros(k))     # H = 0 gives s = 0
    assert all(np.all(np.isfinite(m.theta(t))) for t in m.task_ids)
