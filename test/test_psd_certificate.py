"""
The cheap PSD certificate behind ``project_psd`` and the engine's fit check.

A Cholesky factorisation of ``H + shift I`` decides what an eigendecomposition used
to decide (a fifth to a thirtieth of its cost at d = 218). Checked here against
``eigvalsh`` on generated matrices, ill-conditioned and rank-deficient ones
included: the decisions agree wherever the smallest eigenvalue is not within
rounding of the threshold, PSD input comes back unperturbed (bit for bit), and
input with a real negative eigenvalue is clipped as before.
"""

import numpy as np
import pytest

from elirl_ros.core.base import positive_definite_after_shift, project_psd, rounding_tolerance


def _spectrum_matrix(rng, w):
    """Return ``Q diag(w) Q^T`` (exactly symmetrised) for a random orthogonal Q."""
    Q, _ = np.linalg.qr(rng.standard_normal((len(w), len(w))))
    M = (Q * np.asarray(w)) @ Q.T
    return 0.5 * (M + M.T)


def _generated(seed):
    """Yield (name, symmetric matrix): PD, ill-conditioned, rank-deficient, indefinite."""
    rng = np.random.default_rng(seed)
    for d in (1, 2, 7, 40, 218):
        yield f'pd d={d}', _spectrum_matrix(rng, rng.uniform(0.5, 2.0, d))
        yield f'cond 1e12 d={d}', _spectrum_matrix(rng, np.logspace(-12, 0, d))
        r = max(1, d // 5)
        B = rng.standard_normal((d, r))
        yield f'rank {r} d={d}', B @ B.T / r                         # zeros at rounding level
        w = rng.uniform(0.1, 3.0, d)
        w[rng.integers(d)] = -10.0 ** rng.uniform(-6, 0)             # one real negative
        yield f'indefinite d={d}', _spectrum_matrix(rng, w)
        yield f'scaled 1e6 d={d}', 1e6 * _spectrum_matrix(rng, np.logspace(-8, 0, d))


CASES = [c for seed in range(3) for c in _generated(seed)]


@pytest.mark.parametrize('name,M', CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize('rel', [1e-8, 1e-3])
def test_certificate_agrees_with_the_smallest_eigenvalue(name, M, rel):
    w = np.linalg.eigvalsh(M)
    shift = rel * max(1.0, float(np.max(np.abs(w))))
    margin = 1e3 * M.shape[0] * np.finfo(float).eps * np.linalg.norm(M)
    got = positive_definite_after_shift(M, shift)
    if w[0] > -shift + margin:
        assert got, (name, w[0], shift)
    elif w[0] < -shift - margin:
        assert not got, (name, w[0], shift)


def test_certificate_does_not_change_its_input():
    M = _spectrum_matrix(np.random.default_rng(0), [1.0, -1.0, 2.0])
    before = M.copy()
    positive_definite_after_shift(M, 10.0)
    assert np.array_equal(M, before)
    assert positive_definite_after_shift(np.zeros((0, 0)), 0.0)


@pytest.mark.parametrize('name,M', CASES, ids=[c[0] for c in CASES])
def test_project_psd_leaves_psd_input_and_clips_real_negatives(name, M):
    P = project_psd(M)
    w = np.linalg.eigvalsh(M)
    assert np.array_equal(P, P.T)
    if w[0] >= -rounding_tolerance(M) / 4:      # PSD up to rounding: returned as it came
        assert np.array_equal(P, M), name
    if w[0] < -1e3 * rounding_tolerance(M):     # a real negative eigenvalue: clipped
        V = np.linalg.eigh(M)[1]
        expected = (V * np.maximum(w, 0.0)) @ V.T
        np.testing.assert_allclose(P, expected, atol=1e-12 * np.abs(w).max())
        assert np.linalg.eigvalsh(P)[0] >= -rounding_tolerance(M)
