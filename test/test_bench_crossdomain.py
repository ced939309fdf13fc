"""Smoke test of benchmarks/bench_crossdomain.py (toy size, 1 repeat; timings never asserted)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_crossdomain.py"


@pytest.mark.slow
def test_quick_run_prints_the_table(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--json", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "OPENBLAS_NUM_THREADS=1" in proc.stdout
    assert "| 2 | 8 | 3 |" in proc.stdout
    (row,) = json.loads(out.read_text())["rows"]
    for key in ("crossdomain_new", "crossdomain_revisit", "pergroup_new"):
        assert all(math.isfinite(t) and t >= 0.0 for t in row[key]), key
