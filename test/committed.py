"""
Comparisons with committed artefacts: the tests' one rule for results that travel.

The rule (README, "Tests"):

* **Bit for bit** only between two computations made in one test run on one machine:
  live vs offline learning, resume vs never stopped, 1 vs N fit workers, a bag
  generated twice. ``np.array_equal`` and byte equality are for those.
* **Within a tolerance** for anything compared with a file or number made on another
  machine and committed: README quotes, knowledge-base fixtures, sample bags, quick
  reports. Another BLAS kernel (OpenBLAS picks one per CPU: SkylakeX, Haswell, Zen,
  Sandybridge ...) rounds sums differently; L-BFGS then takes another path, and a
  fitted alpha moves by up to about 2e-3 relative in the NLL's flat directions. The
  tolerances below pass that and fail a real regression; each kind has a test that
  shows both (a kernel-sized difference accepted, a perturbed input refused).

The tolerance of an array is scale-aware: ``|actual - expected| <= rtol * |expected| +
atol * max|expected|``, so entries near zero (a theta of 1e-13 where others are O(1))
are judged against the array's magnitude, not their own.
"""

from dataclasses import dataclass, fields, is_dataclass
from typing import Any, Optional

import numpy as np

#: Rewards learned from demonstrations (theta, alpha, L) against a committed
#: fixture: kernels were seen to differ by ~1e-12 relative there; a changed
#: demonstration or hyper-parameter moves them by 1e-3 or more.
LEARNED = dict(rtol=1e-6, atol=1e-9)
#: Trajectories from the navigation optimiser (the sample bag's demonstrations):
#: kernels differ by ~2e-9 of the trajectory's scale (measured under Haswell,
#: Sandybridge and Zen against the committed bag).
OPTIMISED = dict(rtol=1e-6, atol=1e-7)
#: Every task's theta, code and alpha, and L, after replaying a discrete sample bag
#: (MaxEnt L-BFGS fits capped at 50 iterations, then the lifelong updates) against a
#: committed fixture (``test/data/mode_rewards.npz``): under OpenBLAS's Sandybridge
#: kernel the arrays of a fixture recorded under Haswell differ by up to 1.7e-2 of
#: their scale (highway theta; 4e-4 to 1.1e-2 on objectworld), and a rounding-level
#: change of the Hessians (not clipping eigenvalues of 1e-16 relative) moved the
#: ``map`` encoding's L by 1.2e-3; two different modes differ by 0.37 to 10.
REPLAYED = dict(rtol=0.0, atol=5e-2)


class Mismatch(AssertionError):
    """A value differs from the committed artefact by more than the tolerance."""


def assert_close(actual: Any, expected: Any, *, rtol: float, atol: float,
                 what: str = 'value') -> None:
    """
    Assert ``actual`` equals the committed ``expected`` within a scale-aware tolerance.

    Parameters
    ----------
    actual, expected : array_like
        Same shape; ``expected`` is the committed value.
    rtol : float
        Tolerance relative to each entry of ``expected``.
    atol : float
        Tolerance relative to ``max|expected|`` (the array's scale), for every entry.
    what : str
        Named in the error.

    Raises
    ------
    Mismatch
        On a shape difference or an entry outside the tolerance (the worst is named).

    """
    a, e = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    if a.shape != e.shape:
        raise Mismatch(f'{what}: shape {a.shape} vs committed {e.shape}')
    if a.size == 0:
        return
    if not (np.all(np.isfinite(a)) and np.array_equal(np.isfinite(e), np.isfinite(a))):
        raise Mismatch(f'{what}: non-finite entries differ from the committed value')
    scale = float(np.max(np.abs(e)))
    bound = rtol * np.abs(e) + atol * scale
    err = np.abs(a - e)
    if np.any(err > bound):
        i = np.unravel_index(int(np.argmax(err - bound)), err.shape)
        raise Mismatch(f'{what}: entry {tuple(int(x) for x in i)} is {a[i]!r}, committed '
                       f'{e[i]!r} (difference {err[i]:.3g} > {bound[i]:.3g} = {rtol:g} * '
                       f'|committed| + {atol:g} * scale {scale:.3g})')


@dataclass(frozen=True)
class FieldRule:
    """Which fields of a decoded message are compared within a tolerance, and how."""

    #: Field names (at any depth) that come out of an optimiser.
    names: frozenset
    rtol: float
    atol: float


def assert_same_message(actual: Any, expected: Any, *, tolerant: Optional[FieldRule] = None,
                        what: str = 'message') -> None:
    """
    Compare two decoded messages field by field (rosbags dataclasses, arrays, scalars).

    Every field must be equal exactly, except those named by ``tolerant``, which are
    compared with :func:`assert_close`.

    Raises
    ------
    Mismatch
        Naming the first field (as a dotted path) that differs.

    """
    if is_dataclass(expected) and not isinstance(expected, type):
        if type(actual).__name__ != type(expected).__name__:
            raise Mismatch(f'{what}: type {type(actual).__name__} vs committed '
                           f'{type(expected).__name__}')
        for f in fields(expected):
            if f.name.startswith('__'):
                continue
            sub = f'{what}.{f.name}'
            a, e = getattr(actual, f.name), getattr(expected, f.name)
            if tolerant is not None and f.name in tolerant.names:
                assert_close(a, e, rtol=tolerant.rtol, atol=tolerant.atol, what=sub)
            else:
                assert_same_message(a, e, tolerant=tolerant, what=sub)
        return
    if isinstance(expected, np.ndarray) or isinstance(actual, np.ndarray):
        a, e = np.asarray(actual), np.asarray(expected)
        if a.dtype != e.dtype or a.shape != e.shape or not np.array_equal(a, e):
            raise Mismatch(f'{what}: {a!r} differs from the committed {e!r}')
        return
    if isinstance(expected, (list, tuple)):
        if len(actual) != len(expected):
            raise Mismatch(f'{what}: {len(actual)} items vs committed {len(expected)}')
        for i, (a, e) in enumerate(zip(actual, expected)):
            assert_same_message(a, e, tolerant=tolerant, what=f'{what}[{i}]')
        return
    if type(actual) is not type(expected) or actual != expected:
        raise Mismatch(f'{what}: {actual!r} differs from the committed {expected!r}')


#: A committed quick report (``results/*_quick/summary.json``) against the same run
#: made here: its EVDs average many fits, which agreed across the kernels tried.
REPORT = dict(rtol=1e-6, atol=1e-9)


def flatten_numbers(obj: Any, prefix: str = '') -> dict:
    """Every int/float leaf of nested dicts and lists as ``{'a/b/0': float}`` (bools left out)."""
    out = {}

    def walk(path, value):
        if isinstance(value, dict):
            for key, v in value.items():
                walk(f'{path}/{key}', v)
        elif isinstance(value, list):
            for i, v in enumerate(value):
                walk(f'{path}/{i}', v)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[path] = float(value)
    walk(prefix, obj)
    return out


def report_mismatches(got: dict, want: dict, *, rtol: float = REPORT['rtol'],
                      atol: float = REPORT['atol']) -> dict:
    """``{path: (got, committed)}`` of the numbers outside ``rtol``/``atol`` (or missing)."""
    import math
    keys = set(got) | set(want)
    return {k: (got.get(k), want.get(k)) for k in sorted(keys)
            if k not in got or k not in want
            or not math.isclose(got[k], want[k], rel_tol=rtol, abs_tol=atol)}
