"""Smoke test of benchmarks/bench_ameirl.py (toy sizes; timings are never asserted)."""

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_ameirl.py"


@pytest.mark.slow
def test_quick_run_prints_every_row(tmp_path):
    out = tmp_path / "ameirl.md"
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--output", str(out)],
                          capture_output=True, text=True, timeout=600, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert proc.stdout == text
    for key in ("loglik", "loglik_dense", "fit_identity", "fit", "fit_riccati", "fit_loglik",
                "hessian_exact"):
        assert f"(`{key}`)" in text
    assert "likelihood evaluations + " in text      # the default fit's time split
    assert "OPENBLAS_NUM_THREADS=1" in text and "exponent in T" in text


def test_exponent_is_the_log_log_slope():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_ameirl
    assert bench_ameirl.exponent([10, 20, 40], [1.0, 4.0, 16.0]) == pytest.approx(2.0)
    one_point = bench_ameirl.exponent([10, 20], [1.0, None])
    assert one_point != one_point      # NaN with fewer than two timed points
