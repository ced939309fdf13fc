"""Tests for cross-domain ELIRL (elirl_ros.core.crossdomain, spec 5 / Appendix C)."""

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from elirl_ros.core import crossdomain as cd
from elirl_ros.core.crossdomain import CrossDomainELIRL, CrossDomainStateError
from elirl_ros.core.elirl import ELIRL
from elirl_ros.core.lasso import encode, kkt_violation


def _pair(rng, dim, rank=None):
    rank = dim if rank is None else rank
    B = rng.standard_normal((dim, rank))
    return rng.standard_normal(dim), B @ B.T / rank


def _learner(**kw):
    args = dict(k=3, latent_dim=4, mu=0.05, psi_ridge=0.1, basis_ridge=1e-2, seed=3)
    args.update(kw)
    return CrossDomainELIRL(**args)


def _stream(seed, n, dims):
    """(task_id, group, alpha, H) for n tasks over groups with dimensions ``dims``."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        g = int(rng.integers(len(dims)))
        alpha, H = _pair(rng, dims[g])
        out.append((f"t{t}", f"g{g}", alpha, H))
    return out


def _objective(m, L, psis):
    """C.1 computed here from the task records with the given L and Psi_g (spec 5)."""
    total, G = 0.0, 0
    for gid in m.groups:
        ids = m.group(gid).task_ids
        if not ids:
            continue
        G += 1
        part = 0.0
        for tid in ids:
            rec = m.task(tid)
            H = rec.hessian * rec.hessian_scale
            res = rec.alpha - psis[gid] @ L @ rec.s_basis
            part += res @ H @ res + m.mu * np.abs(rec.s_basis).sum()
        centre = m.group(gid).psi0 if m.psi_prior == "initial" else 0.0
        total += part / len(ids) + m.psi_ridge * np.sum((psis[gid] - centre) ** 2)
    return total / max(G, 1) + m.basis_ridge * np.sum(L ** 2)


def _snapshot(m):
    return (m.L.copy(), {g: (m.group(g).psi.copy(), m.group(g).A.copy(), m.group(g).b.copy(),
                             m.group(g).task_ids) for g in m.groups},
            {t: (m.code(t).copy(), m.task(t).n_observations) for t in m.task_ids},
            m.update_count, m._rng.bit_generator.state)


def _assert_same(s1, s2):
    np.testing.assert_array_equal(s1[0], s2[0])
    assert s1[1].keys() == s2[1].keys()
    for g in s1[1]:
        for x, y in zip(s1[1][g], s2[1][g]):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y
    assert s1[2].keys() == s2[2].keys()
    for t in s1[2]:
        np.testing.assert_array_equal(s1[2][t][0], s2[2][t][0])
        assert s1[2][t][1] == s2[2][t][1]
    assert s1[3:] == s2[3:]


# ------------------------------------------------------------ closed forms
def test_ridge_psi_equals_lstsq_on_the_stacked_system():
    rng = np.random.default_rng(0)
    d, k, dg, T, ridge = 4, 3, 5, 6, 0.3
    L = rng.standard_normal((d, k))
    A = np.zeros((dg * k, dg * k))
    b = np.zeros(dg * k)
    rows, rhs = [], []
    for _ in range(T):
        alpha, H = _pair(rng, dg, rank=3)
        s = rng.standard_normal(k)
        dA, db = cd._contribution(s, H, alpha)
        A, b = A + dA, b + db
        root = scipy.linalg.sqrtm(H).real
        u = L @ s                                            # theta = Psi u
        rows.append(root @ np.kron(u[None, :], np.eye(dg)) / np.sqrt(T))
        rhs.append(root @ alpha / np.sqrt(T))
    rows.append(np.sqrt(ridge) * np.eye(dg * d))
    rhs.append(np.zeros(dg * d))
    vec = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    psi = cd.ridge_psi(A, b, L, T, ridge)
    np.testing.assert_allclose(psi, vec.reshape((dg, d), order="F"), rtol=1e-9, atol=1e-11)
    # Centred at a prior P: the ridge rows ask sqrt(ridge) vec(Psi) = sqrt(ridge) vec(P).
    P = rng.standard_normal((dg, d))
    rhs[-1] = np.sqrt(ridge) * P.reshape(-1, order="F")
    vec = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    np.testing.assert_allclose(cd.ridge_psi(A, b, L, T, ridge, P),
                               vec.reshape((dg, d), order="F"), rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("psi_prior", ["zero", "initial"])
def test_learner_psi_update_is_the_ridge_solution_of_its_records(psi_prior):
    m = _learner(psi_prior=psi_prior)
    for tid, g, alpha, H in _stream(1, 9, (5, 3)):
        L_before = m.L.copy()
        m.observe(tid, alpha, H, group=g)
        # Stacked least squares over the group's records, against the L of the round.
        grp = m.group(g)
        rows, rhs = [], []
        for t in grp.task_ids:
            rec = m.task(t)
            root = scipy.linalg.sqrtm(rec.scaled_hessian).real
            u = L_before @ rec.s_basis
            rows.append(root @ np.kron(u[None, :], np.eye(grp.dim)) / np.sqrt(grp.n_tasks))
            rhs.append(root @ rec.alpha / np.sqrt(grp.n_tasks))
        rows.append(np.sqrt(m.psi_ridge) * np.eye(grp.dim * m.d))
        centre = grp.psi0 if psi_prior == "initial" else np.zeros_like(grp.psi0)
        rhs.append(np.sqrt(m.psi_ridge) * centre.reshape(-1, order="F"))
        vec = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        np.testing.assert_allclose(grp.psi, vec.reshape((grp.dim, m.d), order="F"),
                                   rtol=1e-8, atol=1e-10)


def _trained(seed=2, n=10, dims=(5, 3, 6), **kw):
    m = _learner(**kw)
    for tid, g, alpha, H in _stream(seed, n, dims):
        m.observe(tid, alpha, H, group=g)
    return m


def test_basis_system_is_the_quadratic_of_c1_in_L():
    m = _trained()
    groups = [(m.group(g).psi, m.group(g).A, m.group(g).b, m.group(g).n_tasks)
              for g in m.groups]
    M, r = cd.basis_system(groups, m.d, m.k, m.basis_ridge)
    psis = {g: m.group(g).psi for g in m.groups}
    rng = np.random.default_rng(5)
    L1, L2 = rng.standard_normal((2, m.d, m.k))
    q = [v @ M @ v - 2 * r @ v for v in (L1.ravel(order="F"), L2.ravel(order="F"))]
    np.testing.assert_allclose(_objective(m, L1, psis) - _objective(m, L2, psis),
                               q[0] - q[1], rtol=1e-10)


def test_each_column_step_is_the_direct_minimiser_over_that_column():
    m = _trained()
    psis = {g: m.group(g).psi for g in m.groups}
    groups = [(psis[g], m.group(g).A, m.group(g).b, m.group(g).n_tasks) for g in m.groups]
    M, r = cd.basis_system(groups, m.d, m.k, m.basis_ridge)
    L0 = np.random.default_rng(6).standard_normal((m.d, m.k))
    L_sweep, sweeps, _, _ = cd.basis_column_sweeps(M, r, L0, tol=0.0, max_sweeps=1)
    assert sweeps == 1
    L = L0.copy()
    for j in range(m.k):                      # Gauss-Seidel order: column 0 first
        def f(col, j=j):
            Lj = L.copy()
            Lj[:, j] = col
            return _objective(m, Lj, psis)
        res = scipy.optimize.minimize(f, L[:, j], method="BFGS", options=dict(gtol=1e-11))
        L[:, j] = res.x
    np.testing.assert_allclose(L_sweep, L, rtol=1e-5, atol=1e-6)


def test_column_sweeps_converge_to_the_cholesky_solution():
    m = _trained()
    groups = [(m.group(g).psi, m.group(g).A, m.group(g).b, m.group(g).n_tasks)
              for g in m.groups]
    M, r = cd.basis_system(groups, m.d, m.k, m.basis_ridge)
    exact = np.linalg.solve(M, r).reshape((m.d, m.k), order="F")
    L0 = np.random.default_rng(7).standard_normal((m.d, m.k))
    L, sweeps, conv, rel = cd.basis_column_sweeps(M, r, L0, tol=1e-13, max_sweeps=10000)
    assert conv and rel <= 1e-13
    np.testing.assert_allclose(L, exact, rtol=1e-9, atol=1e-11)
    L, sweeps, conv, rel = cd.basis_column_sweeps(M, r, L0, tol=1e-3, max_sweeps=100)
    assert conv and sweeps <= 100
    L, sweeps, conv, _ = cd.basis_column_sweeps(M, r, L0, tol=0.0, max_sweeps=2)
    assert sweeps == 2 and not conv


@pytest.mark.filterwarnings("ignore::elirl_ros.core.base.ConvergenceWarning")
@pytest.mark.parametrize("seed", range(40))
def test_objective_never_increases_over_an_update_round(seed):
    rng = np.random.default_rng(100 + seed)
    dims = tuple(int(x) for x in rng.integers(2, 7, size=int(rng.integers(1, 4))))
    m = _learner(mu=float(rng.choice([1e-3, 0.01, 0.1])), seed=seed,
                 rescale_hessian=bool(seed % 2), psi_prior=("zero", "initial")[seed // 20])
    for tid, g, alpha, H in _stream(seed, 8, dims):
        L_before = m.L.copy()
        psis = {gg: m.group(gg).psi.copy() for gg in m.groups}
        m.observe(tid, alpha, H, group=g)
        psis.setdefault(g, m.group(g).psi0)
        before = _objective(m, L_before, psis)
        after_psi = _objective(m, L_before, {**psis, g: m.group(g).psi})
        psis_after = {gg: m.group(gg).psi for gg in m.groups}
        np.testing.assert_allclose(m.objective(), _objective(m, m.L, psis_after), rtol=1e-12)
        # Step 6 re-draws columns that came out ~0; C.1 is checked before that draw.
        L_solved = m.L.copy()
        L_solved[:, list(m.last_round.redrawn_columns)] = 0.0
        after = _objective(m, L_solved, psis_after)
        assert after_psi <= before * (1 + 1e-12) + 1e-12
        assert after <= after_psi * (1 + 1e-12) + 1e-12


# ------------------------------------------------------------- the learner
def test_encode_is_the_lasso_against_psi_L_and_H_is_rescaled_after():
    m = _learner(init_with_first_k=False)
    rng = np.random.default_rng(8)
    alpha, H = _pair(rng, 5)
    psi0_expected_rng = np.random.default_rng(3)
    L0 = psi0_expected_rng.standard_normal((4, 3))
    psi0 = psi0_expected_rng.standard_normal((5, 4)) / 2.0
    s = m.observe("a", alpha, H, group="g")
    np.testing.assert_array_equal(m.L0, L0)
    np.testing.assert_allclose(m.group("g").psi0, psi0, rtol=1e-15)
    np.testing.assert_allclose(s, encode(alpha, H, psi0 @ L0, m.mu), rtol=1e-10, atol=1e-13)
    assert kkt_violation(s, alpha, H, psi0 @ L0, m.mu) <= 1e-6
    rec = m.task("a")
    np.testing.assert_allclose(rec.hessian_scale, 1.0 / (alpha @ H @ alpha), rtol=1e-14)
    dA, db = cd._contribution(s, H / (alpha @ H @ alpha), alpha)
    np.testing.assert_allclose(m.group("g").A, dA, rtol=1e-13)
    np.testing.assert_allclose(m.group("g").b, db, rtol=1e-13)
    np.testing.assert_allclose(m.theta("a"), m.projection("g") @ m.L @ s, rtol=1e-14)
    assert m.theta("a").shape == (5,)


@pytest.mark.parametrize("alpha", [np.zeros(3), np.array([1.0, 0.0, 0.0])])
def test_rescaling_is_guarded_against_zero(alpha):
    m = _learner(init_with_first_k=False)
    H = np.diag([0.0, 1.0, 2.0])
    m.observe("z", alpha, H, group="g")
    assert m.task("z").hessian_scale == 1.0
    assert np.all(np.isfinite(m.L)) and np.all(np.isfinite(m.projection("g")))


def test_the_empty_string_is_a_group_id():
    m = _learner()
    m.observe("a", *_pair(np.random.default_rng(0), 3), group="")
    assert m.groups == ("",) and m.group_of("a") == ""


def test_new_group_projection_is_random_seeded_and_not_zero():
    m1, m2, m3 = _learner(), _learner(), _learner(seed=4)
    rng = np.random.default_rng(9)
    for m in (m1, m2, m3):
        for g, dim in (("a", 5), ("b", 2)):
            m.observe(f"{g}0", *_pair(np.random.default_rng(dim), dim), group=g)
    for g in ("a", "b"):
        assert np.linalg.norm(m1.group(g).psi0) > 0.1
        np.testing.assert_array_equal(m1.group(g).psi0, m2.group(g).psi0)
        assert not np.allclose(m1.group(g).psi0, m3.group(g).psi0)
    assert m1.group("b").psi0.shape == (2, 4) and m1.group_dim("b") == 2
    del rng


@pytest.mark.parametrize("use_restore", [True, False])
def test_one_group_with_identity_projection_is_plain_elirl(use_restore):
    d, k, mu, lam = 5, 3, 0.05, 0.02
    e = ELIRL(k, mu, lam, seed=11)
    c = CrossDomainELIRL(k=k, latent_dim=d, mu=mu, psi_ridge=7.0, basis_ridge=lam, seed=11,
                         rescale_hessian=False, basis_tol=1e-14, basis_max_sweeps=20000)
    c.fix_projection("only", np.eye(d))
    rng = np.random.default_rng(12)
    order = [0, 1, 2, 3, 3, 4, 1, 5, 0, 6, 6, 2] if use_restore else [0, 1, 2, 3, 1, 4, 0, 5, 2]
    for t in order:
        alpha, H = _pair(rng, d, rank=4)
        se = e.observe(f"t{t}", alpha, H)
        sc = c.observe(f"t{t}", alpha, H, group="only")
        np.testing.assert_allclose(sc, se, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(c.L, e.L, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(c.group("only").A, e.A, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(c.group("only").b, e.b, rtol=1e-9, atol=1e-10)
    np.testing.assert_array_equal(c.projection("only"), np.eye(d))
    e.reencode_all()
    c.reencode_all()
    for t in e.task_ids:
        np.testing.assert_allclose(c.theta(t), e.theta(t), rtol=1e-9, atol=1e-11)


def test_revisit_of_most_recent_task_equals_first_arrival_bit_for_bit():
    stream = _stream(13, 6, (4, 3))
    a = _learner()
    b = _learner()
    for tid, g, alpha, H in stream[:-1]:
        a.observe(tid, alpha, H, group=g)
        b.observe(tid, alpha, H, group=g)
    tid, g, alpha, H = stream[-1]
    a.observe(tid, *_pair(np.random.default_rng(0), len(alpha)), group=g)
    a.observe(tid, alpha, H)                     # group known: may be left out
    b.observe(tid, alpha, H, group=g)
    snap_a, snap_b = _snapshot(a), _snapshot(b)
    assert snap_a[2][tid][1] == 2 and snap_b[2][tid][1] == 1
    snap_a[2][tid] = (snap_a[2][tid][0], 1)
    _assert_same((snap_a[0], snap_a[1], snap_a[2], 0, snap_a[4]),
                 (snap_b[0], snap_b[1], snap_b[2], 0, snap_b[4]))


def test_revisits_keep_the_accumulators_equal_to_the_sum_of_contributions():
    m = _learner()
    rng = np.random.default_rng(14)
    dims = {"g0": 4, "g1": 3, "g2": 5}
    for step in range(30):
        t = int(rng.integers(8))
        g = f"g{t % 3}"
        m.observe(f"t{t}", *_pair(rng, dims[g]), group=g)
        assert m.n_tasks == len(set(m.task_ids))
        for gid in m.groups:
            grp = m.group(gid)
            A = np.zeros_like(grp.A)
            b = np.zeros_like(grp.b)
            for tid in grp.task_ids:
                rec = m.task(tid)
                dA, db = cd._contribution(rec.s_basis, rec.scaled_hessian, rec.alpha)
                A, b = A + dA, b + db
            np.testing.assert_allclose(grp.A, A, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(grp.b, b, rtol=1e-9, atol=1e-10)
    assert sum(m.group(g).n_tasks for g in m.groups) == m.n_tasks == 8


def test_revisit_of_an_only_task_restores_the_initial_state():
    m = _learner(init_with_first_k=False)
    rng = np.random.default_rng(15)
    m.observe("a", *_pair(rng, 3), group="g")
    m.observe("b", *_pair(rng, 4), group="h")
    alpha, H = _pair(rng, 3)
    m.observe("a", alpha, H)
    # "a" is not the most recent task: the procedure subtracts it, leaving group g
    # empty (Psi_g back to its initial draw) before encoding the new pair.
    assert m.task("a").n_observations == 2
    assert m.group("g").task_ids == ("a",)


def test_reencode_all_keeps_basis_projections_and_accumulators():
    m = _trained(init_with_first_k=True)
    before = _snapshot(m)
    codes = m.reencode_all()
    after = _snapshot(m)
    np.testing.assert_array_equal(before[0], after[0])
    for g in m.groups:
        for x, y in zip(before[1][g][:3], after[1][g][:3]):
            np.testing.assert_array_equal(x, y)
        basis = m.projection(g) @ m.L
        for tid in m.group(g).task_ids:
            rec = m.task(tid)
            np.testing.assert_allclose(codes[tid], encode(rec.alpha, rec.hessian, basis, m.mu),
                                       rtol=1e-10, atol=1e-12)
            np.testing.assert_array_equal(rec.s_basis, before[2][tid][0])
    assert after[3] == before[3] + 1


def test_encode_does_not_change_state():
    m = _trained()
    snap = _snapshot(m)
    alpha, H = _pair(np.random.default_rng(16), 5)
    s = m.encode("g0", alpha, H)
    np.testing.assert_allclose(s, encode(alpha, H, m.projection("g0") @ m.L, m.mu),
                               rtol=1e-12, atol=1e-14)
    _assert_same(snap, _snapshot(m))


# -------------------------------------------------------------- bad input
def test_dimension_change_within_a_group_is_refused_and_changes_nothing():
    m = _trained()
    snap = _snapshot(m)
    with pytest.raises(ValueError, match=r"group 'g0' has feature dimension d_g=5 .*"
                                         r"dimension 4 for task 'new'"):
        m.observe("new", *_pair(np.random.default_rng(0), 4), group="g0")
    with pytest.raises(ValueError, match="has feature dimension 5; got alpha of dimension 4"):
        m.encode("g0", *_pair(np.random.default_rng(0), 4))
    _assert_same(snap, _snapshot(m))
    assert "new" not in m


@pytest.mark.parametrize("psi, match", [
    (np.zeros((3, 4)), "singular"),
    (np.outer(np.ones(5), np.arange(4.0)), "singular"),
    (np.eye(4)[:, :3], r"shape \(4, 4\)"),
    (np.full((4, 4), np.nan), "finite"),
    (np.ones(4), "matrix"),
])
def test_a_singular_or_malformed_fixed_projection_is_refused(psi, match):
    m = _trained()
    snap = _snapshot(m)
    with pytest.raises(ValueError, match=match):
        m.fix_projection("fresh", psi)
    assert "fresh" not in m.groups
    _assert_same(snap, _snapshot(m))


def test_fixing_an_existing_group_is_refused():
    m = _trained()
    with pytest.raises(ValueError, match="already exists"):
        m.fix_projection("g0", np.eye(5, 4))


def test_unknown_group_or_task_in_a_query_is_a_key_error():
    m = _trained()
    snap = _snapshot(m)
    for call in (lambda: m.projection("nope"), lambda: m.group("nope"),
                 lambda: m.group_dim("nope"), lambda: m.encode("nope", np.ones(3), np.eye(3))):
        with pytest.raises(KeyError, match="unknown group 'nope'; known groups"):
            call()
    for call in (lambda: m.theta("nope"), lambda: m.code("nope"), lambda: m.group_of("nope")):
        with pytest.raises(KeyError, match="unknown task_id 'nope'"):
            call()
    _assert_same(snap, _snapshot(m))


@pytest.mark.parametrize("kwargs, match", [
    (dict(task_id="x"), "needs its group="),
    (dict(task_id="t0", group="g_other"), "belongs to group"),
    (dict(task_id="x", group=1.5), "str or an int"),
    (dict(task_id=None, group="g0"), "task_id must be"),
    (dict(task_id="x", group="g0", alpha=np.full(5, np.nan)), "alpha must be finite"),
    (dict(task_id="x", group="g0", hessian=np.eye(4)), r"hessian must have shape \(5, 5\)"),
    (dict(task_id="x", group="g0", metadata={"": 1}), "metadata keys"),
])
def test_bad_observe_raises_and_leaves_state_unchanged(kwargs, match):
    m = _trained()
    snap = _snapshot(m)
    rng = np.random.default_rng(1)
    alpha, H = _pair(rng, 5)
    args = dict(alpha=alpha, hessian=H)
    args.update(kwargs)
    tid = args.pop("task_id")
    with pytest.raises(ValueError, match=match):
        m.observe(tid, args.pop("alpha"), args.pop("hessian"), **args)
    _assert_same(snap, _snapshot(m))


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), "k must be an integer >= 1"),
    (dict(latent_dim=True), "latent_dim must be"),
    (dict(mu=-1), "mu must be a finite number >= 0"),
    (dict(psi_ridge=0), "psi_ridge must be a finite number > 0"),
    (dict(basis_ridge="x"), "basis_ridge must be a real number"),
    (dict(basis_max_sweeps=0), "basis_max_sweeps"),
    (dict(rescale_hessian=1), "rescale_hessian must be a bool"),
    (dict(seed=-1), "seed must be"),
    (dict(psi_prior="random"), "psi_prior must be one of 'zero', 'initial', 'correspondence'"),
])
def test_bad_hyper_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _learner(**kwargs)


def test_failure_inside_the_update_leaves_state_unchanged(monkeypatch):
    m = _trained()
    snap = _snapshot(m)

    def boom(*a, **k):
        raise np.linalg.LinAlgError("boom")
    monkeypatch.setattr(cd, "basis_column_sweeps", boom)
    with pytest.raises(np.linalg.LinAlgError):
        m.observe("new", *_pair(np.random.default_rng(2), 3), group="g1")
    _assert_same(snap, _snapshot(m))


def test_unconverged_basis_update_warns_and_is_counted():
    m = _learner(basis_tol=0.0, basis_max_sweeps=1, init_with_first_k=False)
    with pytest.warns(cd.ConvergenceWarning, match="stopped after 1 sweeps"):
        m.observe("a", *_pair(np.random.default_rng(3), 4), group="g")
    assert m.unconverged_rounds == 1 and not m.last_round.converged


def test_zero_codes_keep_the_previous_projection():
    m = _learner(mu=1e6, init_with_first_k=False)   # every code is 0
    m.observe("a", *_pair(np.random.default_rng(4), 3), group="g")
    np.testing.assert_array_equal(m.code("a"), 0.0)
    np.testing.assert_array_equal(m.projection("g"), m.group("g").psi0)
    assert m.psi_kept == 1


# ------------------------------------------------------------ persistence
@pytest.mark.parametrize("last_is_revisit", [False, True])
def test_save_load_round_trip_and_identical_continuation(tmp_path, last_is_revisit):
    m = _trained(psi_prior="initial" if last_is_revisit else "zero")
    m.fix_projection("fixed", np.eye(4))
    rng = np.random.default_rng(17)
    m.observe("f0", *_pair(rng, 4), group="fixed", metadata={"x": np.arange(3), "n": "s",
                                                             "i": 2, "b": True, "f": 0.5})
    if last_is_revisit:
        m.observe("f0", *_pair(rng, 4))
    m.reencode_all()
    path = tmp_path / "cd.npz"
    m.save(path)
    r = CrossDomainELIRL.load(path)
    _assert_same(_snapshot(m), _snapshot(r))
    assert r.task("f0").metadata["n"] == "s" and r.task("f0").metadata["b"] is True
    np.testing.assert_array_equal(r.task("f0").metadata["x"], np.arange(3))
    assert r.group("fixed").fixed and not r.group("g0").fixed
    assert r.last_round == m.last_round and r.psi_prior == m.psi_prior
    for tid, g, alpha, H in _stream(18, 6, (5, 3, 6, 4)) + [("f0", "fixed") + _pair(rng, 4)]:
        g = "fixed" if g == "g3" else g
        m.observe("c" + tid, alpha, H, group=g)
        r.observe("c" + tid, alpha, H, group=g)
    _assert_same(_snapshot(m), _snapshot(r))


def test_save_load_empty_learner(tmp_path):
    m = _learner()
    m.save(tmp_path / "e.npz")
    r = CrossDomainELIRL.load(tmp_path / "e.npz")
    np.testing.assert_array_equal(r.L, m.L)
    assert r.n_tasks == 0 and r.groups == ()


def test_load_refuses_corrupt_foreign_and_missing_files(tmp_path):
    m = _trained()
    path = tmp_path / "cd.npz"
    m.save(path)
    raw = bytearray(path.read_bytes())
    (tmp_path / "trunc.npz").write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(CrossDomainStateError, match="truncated or corrupt"):
        CrossDomainELIRL.load(tmp_path / "trunc.npz")
    e = ELIRL(3, 0.1, 0.1)
    e.observe("a", np.ones(3), np.eye(3))
    e.save(tmp_path / "elirl.npz")
    with pytest.raises(CrossDomainStateError, match="expected 'elirl_ros.core.crossdomain"):
        CrossDomainELIRL.load(tmp_path / "elirl.npz")
    with pytest.raises(FileNotFoundError):
        CrossDomainELIRL.load(tmp_path / "missing.npz")
    assert issubclass(CrossDomainStateError, ValueError)


def test_arrays_are_read_only():
    m = _trained()
    for arr in (m.L, m.projection("g0"), m.group("g0").A, m.code("t0"), m.task("t0").alpha):
        with pytest.raises(ValueError):
            arr[...] = 0.0
