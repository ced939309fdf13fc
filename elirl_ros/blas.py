"""
One BLAS thread for the learning entry points (the one place this is done).

Live learning (the learner node) equals offline learning (``python -m elirl_ros.bag
learn``, the demo) bit for bit only with the same BLAS threading in both processes:
multi-threaded reductions round differently (1 thread vs 2 differ in the last
bits). Every entry point that learns therefore calls :func:`hold_blas_threads`
first, which

* in this process, limits the loaded BLAS with ``threadpoolctl``
  (``threadpool_limits``; numpy is imported first so that its BLAS is loaded,
  whatever the import order of the caller), to the caller's
  ``OPENBLAS_NUM_THREADS`` if set, else 1;
* for child processes (the demo starts the learner), sets ``OPENBLAS_NUM_THREADS``,
  ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` to 1 in ``os.environ`` unless the
  caller set them (the variables are read once, when a process loads its BLAS).
"""

import os
from typing import Dict, MutableMapping, Optional

__all__ = ['BLAS_VARS', 'child_env', 'hold_blas_threads']

BLAS_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def child_env(env: Optional[MutableMapping[str, str]] = None) -> MutableMapping[str, str]:
    """Set each of :data:`BLAS_VARS` to '1' in ``env`` (default ``os.environ``) unless set."""
    env = os.environ if env is None else env
    for var in BLAS_VARS:
        env.setdefault(var, '1')
    return env


def _threads(env: MutableMapping[str, str]) -> int:
    try:
        n = int(env.get('OPENBLAS_NUM_THREADS', '1'))
    except ValueError:
        return 1
    return n if n >= 1 else 1


def hold_blas_threads(threads: Optional[int] = None) -> Dict[str, int]:
    """
    Hold BLAS to one thread (or the caller's ``OPENBLAS_NUM_THREADS``), here and in children.

    Parameters
    ----------
    threads : int, optional
        Force this many threads whatever the caller's environment (each of
        :data:`BLAS_VARS` is then set to it): the benchmarks time with 1.

    Returns
    -------
    dict
        ``{'threads': n}``, the limit applied in-process.

    """
    if threads is None:
        n = _threads(child_env())
    else:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f'threads must be an integer >= 1; got threads={threads!r}')
        n = threads
        os.environ.update({var: str(n) for var in BLAS_VARS})
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl then limits)
    from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]  # no stubs
    threadpool_limits(limits=n, user_api='blas')
    return {'threads': n}
