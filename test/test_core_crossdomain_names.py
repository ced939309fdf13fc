"""
Correspondence-anchored cross-domain ELIRL (``psi_prior="correspondence"``).

A group names its features; the names induce a map into the learner's shared
vocabulary, and that map is the centre of the group's Psi_g ridge
(elirl_ros.core.crossdomain).  Each test here fails if that feature breaks:
the Psi_g step is the minimiser of the stated objective, the map is the one
the names say, bad names are refused with a clear ValueError, unnamed groups
are exactly as before, and the state survives save/load and a resume.
"""

import numpy as np
import pytest

from elirl_ros.core import crossdomain as cd
from elirl_ros.core.crossdomain import CrossDomainELIRL
from elirl_ros.core.io import read_checked_npz

VOCAB = ("a", "b", "c", "d", "e", "f")


def _pair(rng, dim):
    B = rng.standard_normal((dim, dim))
    return rng.standard_normal(dim), B @ B.T / dim


def _learner(**kw):
    args = dict(k=3, latent_dim=7, mu=0.05, psi_ridge=0.1, basis_ridge=1e-2, seed=3,
                psi_prior="correspondence", vocabulary=VOCAB)
    args.update(kw)
    return CrossDomainELIRL(**args)


#: group -> its feature names (two named groups sharing "b" and "d", one unnamed)
NAMES = {"g0": ("b", "d", "a"), "g1": ("d", "f", "b", "e"), "u": None}
DIMS = {"g0": 3, "g1": 4, "u": 5, "v": 4}


def _stream(seed, n, groups=("g0", "g1", "u")):
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        g = groups[t % len(groups)]
        out.append((f"t{t}", g) + _pair(rng, DIMS[g]))
    return out


def _feed(m, stream, names=NAMES):
    for tid, g, alpha, H in stream:
        m.observe(tid, alpha, H, group=g, feature_names=names.get(g))
    return m


def _direct_psi(records, L, rho, P):
    """argmin_Psi 1/T sum_t (a_t - Psi L s_t)^T H_t (a_t - Psi L s_t) + rho ||Psi - P||^2."""
    dg, d = P.shape
    T = len(records)
    rows, rhs = [], []
    for alpha, H, s in records:
        w, V = np.linalg.eigh(H / T)
        root = (V * np.sqrt(np.clip(w, 0, None))) @ V.T          # (H/T)^{1/2}
        v = L @ s
        rows.append(root @ np.kron(v[None, :], np.eye(dg)))      # Psi v = (v^T kron I) vec Psi
        rhs.append(root @ alpha)
    rows.append(np.sqrt(rho) * np.eye(dg * d))
    rhs.append(np.sqrt(rho) * P.reshape(-1, order="F"))
    vec, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return vec.reshape((dg, d), order="F")


# ------------------------------------------------------------ the Psi_g step
def test_reduced_ridge_solve_is_the_direct_minimiser():
    rng = np.random.default_rng(0)
    dg, d, k, T, rho = 4, 9, 3, 3, 0.2
    L = rng.standard_normal((d, k))
    P = rng.standard_normal((dg, d))
    records = [_pair(rng, dg) + (rng.standard_normal(k),) for _ in range(T)]
    A = sum(np.kron(np.outer(s, s), H) for _, H, s in records)
    b = sum(np.kron(s, H @ a) for a, H, s in records)
    got = cd.ridge_psi_reduced(A, b, L, T, rho, P)
    np.testing.assert_allclose(got, _direct_psi(records, L, rho, P), rtol=0, atol=1e-10)
    np.testing.assert_allclose(got, cd.ridge_psi(A, b, L, T, rho, P), rtol=0, atol=1e-10)


def test_learner_psi_step_minimises_the_objective_centred_on_the_map():
    m = _learner()
    for tid, g, alpha, H in _stream(1, 9):
        L_before = m.L.copy()
        m.observe(tid, alpha, H, group=g, feature_names=NAMES[g])
        grp = m.group(g)
        if g == "u":
            continue
        # the round's Psi_g step used the L before the task (then L was updated)
        recs = [(m.task(t).alpha, m.task(t).scaled_hessian, m.task(t).s_basis)
                for t in grp.task_ids]
        P = cd.correspondence_map(NAMES[g], VOCAB, 7)
        np.testing.assert_array_equal(grp.psi0, P)
        np.testing.assert_allclose(grp.psi, _direct_psi(recs, L_before, m.psi_ridge, P),
                                   rtol=0, atol=1e-9)
        assert np.abs(grp.psi - P).max() > 1e-6          # learned, not fixed at the map


def test_objective_has_the_ridge_to_the_map():
    m = _feed(_learner(), _stream(2, 9))
    total = 0.0
    for g in m.groups:
        grp = m.group(g)
        part = sum(
            (r.alpha - grp.psi @ m.L @ r.s_basis) @ r.scaled_hessian
            @ (r.alpha - grp.psi @ m.L @ r.s_basis) + m.mu * np.abs(r.s_basis).sum()
            for r in (m.task(t) for t in grp.task_ids))
        total += part / grp.n_tasks + m.psi_ridge * np.sum((grp.psi - grp.psi0) ** 2)
    expected = total / len(m.groups) + m.basis_ridge * np.sum(m.L ** 2)
    assert m.objective() == pytest.approx(expected, rel=1e-12)


# ------------------------------------------------------------------ the map
def test_names_induce_the_expected_map():
    P = cd.correspondence_map(["c", "a", "f"], VOCAB, 8)
    expected = np.zeros((3, 8))
    expected[0, 2] = expected[1, 0] = expected[2, 5] = 1.0
    np.testing.assert_array_equal(P, expected)
    m = _learner()
    m.observe("x", np.ones(3), np.eye(3), group="g0", feature_names=["b", "d", "a"])
    np.testing.assert_array_equal(m.group("g0").psi0[:, :3], [[0, 1, 0], [0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(m.group("g0").psi0[1], np.eye(7)[3])
    assert m.feature_names("g0") == ("b", "d", "a")


@pytest.mark.parametrize("names, match", [
    (["a", "b"], "has 3 features but 2 feature_names"),
    (["a", "b", "a"], r"distinct; duplicated: \['a'\]"),
    (["a", "b", "zz"], r"not in the vocabulary .*\['zz'\]"),
    (["a", "", "b"], r"feature_names\[1\] must be a non-empty str"),
    ("abc", "not one str"),
])
def test_bad_names_are_a_clear_value_error_and_change_nothing(names, match):
    m = _feed(_learner(), _stream(3, 3))
    before = (m.L.copy(), m.groups, m.update_count)
    with pytest.raises(ValueError, match=match):
        m.observe("new", np.ones(3), np.eye(3), group="g2", feature_names=names)
    assert m.groups == before[1] and m.update_count == before[2]
    np.testing.assert_array_equal(m.L, before[0])


def test_a_group_keeps_the_names_of_its_first_task():
    m = _feed(_learner(), _stream(4, 3))
    m.observe("same", np.ones(3), np.eye(3), group="g0", feature_names=NAMES["g0"])
    m.observe("none", np.ones(3), np.eye(3), group="g0")          # may omit them
    with pytest.raises(ValueError, match="differ from those of its group 'g0' "
                                         r"\(first difference at feature 0\)"):
        m.observe("other", np.ones(3), np.eye(3), group="g0", feature_names=["d", "b", "a"])
    with pytest.raises(ValueError, match="the group is unnamed"):
        m.observe("late", np.ones(5), np.eye(5), group="u", feature_names=list("abcde"))


@pytest.mark.parametrize("kwargs, match", [
    (dict(vocabulary=None), "needs a vocabulary"),
    (dict(vocabulary=list("abcdefgh")), "8 names, more than latent_dim=7"),
    (dict(vocabulary=["a", "a"]), "duplicated"),
    (dict(psi_prior="initial"), "only with psi_prior='correspondence'"),
    (dict(psi_prior="nope", vocabulary=None), "psi_prior must be one of 'zero'"),
    (dict(young_tasks=-1), "young_tasks must be an integer >= 0"),
    (dict(young_alternations=1.5), "young_alternations must be an integer >= 0"),
])
def test_bad_correspondence_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _learner(**kwargs)


# ------------------------------------------------------- unnamed: as before
def test_unnamed_groups_are_bit_for_bit_the_initial_prior():
    stream = _stream(5, 12, groups=("u", "v"))
    corr = _feed(_learner(young_tasks=3), stream)
    init = _feed(_learner(psi_prior="initial", vocabulary=None), stream)
    np.testing.assert_array_equal(corr.L, init.L)
    for g in ("u", "v"):
        np.testing.assert_array_equal(corr.projection(g), init.projection(g))
        np.testing.assert_array_equal(corr.group(g).A, init.group(g).A)
    for t in corr.task_ids:
        np.testing.assert_array_equal(corr.code(t), init.code(t))
    assert corr.objective() == init.objective()


@pytest.mark.parametrize("prior", ["zero", "initial"])
def test_names_are_only_kept_under_the_other_priors(tmp_path, prior):
    stream = _stream(6, 9)
    named = _feed(_learner(psi_prior=prior, vocabulary=None), stream)
    plain = _feed(_learner(psi_prior=prior, vocabulary=None), stream, names={})
    np.testing.assert_array_equal(named.L, plain.L)
    for t in named.task_ids:
        np.testing.assert_array_equal(named.theta(t), plain.theta(t))
    assert named.feature_names("g1") == NAMES["g1"] and plain.feature_names("g1") == ()
    plain.save(tmp_path / "plain.npz")
    header, _ = read_checked_npz(tmp_path / "plain.npz", expected_format=cd.FORMAT_NAME,
                                 supported_versions=(1,))
    assert header["version"] == 1 and "vocabulary" not in header["params"]
    assert all("names" not in g for g in header["groups"])
    named.save(tmp_path / "named.npz")
    assert CrossDomainELIRL.load(tmp_path / "named.npz").feature_names("g1") == NAMES["g1"]


# ------------------------------------------------------------ young groups
def test_young_groups_are_re_encoded_and_stay_consistent():
    m = _learner(young_tasks=2, young_alternations=2)
    old = _learner(young_tasks=0)
    stream = _stream(7, 9)
    _feed(m, stream[:4])
    _feed(old, stream[:4])
    # t0 (g0) was re-encoded when t3 (g0's second task) arrived: a young group
    assert not np.array_equal(m.code("t0"), old.code("t0"))
    _feed(m, stream[4:])
    for g in m.groups:
        grp = m.group(g)
        A = sum(np.kron(np.outer(m.task(t).s_basis, m.task(t).s_basis),
                        m.task(t).scaled_hessian) for t in grp.task_ids)
        np.testing.assert_allclose(grp.A, A, rtol=0, atol=1e-12)
    # a third task makes g0 old: its earlier codes stay
    before = m.code("t3").copy()
    m.observe("t9", *_pair(np.random.default_rng(8), 3), group="g0")
    np.testing.assert_array_equal(m.code("t3"), before)
    # a revisit of the most recent task of a young group is computed by subtraction
    m2 = _learner(young_tasks=5, young_alternations=1)
    _feed(m2, stream[:6])
    alpha, H = stream[3][2], stream[3][3]
    m2.observe("t3", alpha, H)
    grp = m2.group("g0")
    A = sum(np.kron(np.outer(m2.task(t).s_basis, m2.task(t).s_basis),
                    m2.task(t).scaled_hessian) for t in grp.task_ids)
    np.testing.assert_allclose(grp.A, A, rtol=0, atol=1e-12)


# ------------------------------------------------------------- persistence
def test_save_load_round_trip_and_identical_continuation(tmp_path):
    m = _feed(_learner(young_tasks=2, young_alternations=2), _stream(9, 7))
    m.save(tmp_path / "m.npz")
    header, _ = read_checked_npz(tmp_path / "m.npz", expected_format=cd.FORMAT_NAME,
                                 supported_versions=(2,))
    assert header["params"]["vocabulary"] == list(VOCAB)
    r = CrossDomainELIRL.load(tmp_path / "m.npz")
    assert (r.vocabulary, r.young_tasks, r.young_alternations) == (VOCAB, 2, 2)
    for g in m.groups:
        assert r.feature_names(g) == m.feature_names(g)
        np.testing.assert_array_equal(r.group(g).psi0, m.group(g).psi0)
        np.testing.assert_array_equal(r.projection(g), m.projection(g))
    more = _stream(10, 8) + [("t1",) + _stream(9, 7)[1][1:]]
    _feed(m, more)
    _feed(r, more)
    np.testing.assert_array_equal(m.L, r.L)
    for t in m.task_ids:
        np.testing.assert_array_equal(m.theta(t), r.theta(t))
    assert m.objective() == r.objective()
