"""
Memory per task, as stated (``engine.records.task_memory_bytes``), against tracemalloc.

A stream of fits of new one-state tasks (the fleet benchmark's synthetic ones)
through a :class:`LearnerEngine` with a knowledge base in log mode: the bytes
traced per added task are the stated arrays plus at most ``TASK_OBJECT_BYTES``
(and at least most of it), so the statement in the README and the benchmark's
"stated /task" column is neither too small nor padded. The allocator's share
(``TASK_ALLOCATOR_BYTES``) is outside what tracemalloc sees; the benchmark
checks RSS against the whole.
"""

import gc
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from elirl_ros.engine import EngineConfig, LearnerEngine
from elirl_ros.engine.records import TASK_OBJECT_BYTES, task_memory_bytes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))
from bench_fleet import synthetic  # noqa: E402


def traced_bytes_per_task(d, k, kb_dir, warm=60, measured=150):
    """Return (traced bytes per task, heap blocks per task) over ``measured`` new tasks."""
    rng = np.random.default_rng(d)
    tracemalloc.start()
    try:
        eng = LearnerEngine(EngineConfig(k=k, knowledge_base=str(kb_dir)), snapshot_every=1000)

        def feed(lo, hi):
            for i in range(lo, hi):
                spec, fit = synthetic(i, d, rng)
                eng.submit_task(spec)
                assert eng.submit_fit(fit).accepted
                eng.step()
            gc.collect()
        feed(0, warm)          # past the first-k phase; every transient traced from here
        before = tracemalloc.take_snapshot()
        feed(warm, warm + measured)
        after = tracemalloc.take_snapshot()
        eng.close()
    finally:
        tracemalloc.stop()
    stats = after.compare_to(before, 'filename')
    return (sum(s.size_diff for s in stats) / measured,
            sum(s.count_diff for s in stats) / measured)


@pytest.mark.parametrize('d,k', [(20, 3), (60, 5)])
def test_traced_memory_per_task_is_the_stated_bytes(d, k, tmp_path):
    traced, blocks = traced_bytes_per_task(d, k, tmp_path / 'kb')
    arrays = 8 * (d * d + 4 * d + 2 * k)
    objects = traced - arrays
    assert 0.85 * TASK_OBJECT_BYTES <= objects <= TASK_OBJECT_BYTES, (traced, arrays, objects)
    assert traced < task_memory_bytes(d, k)
    assert blocks <= 85, blocks     # TASK_ALLOCATOR_BYTES allows ~1.2 KB for them (16 B each)


def test_task_memory_bytes_documented_values():
    assert task_memory_bytes(50, 5) == 27880
    assert task_memory_bytes(218, 5) == 393448
