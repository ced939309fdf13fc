"""Smoke test of benchmarks/bench_lstep.py (toy sizes, ROS-free)."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_quick_run_writes_its_table(tmp_path):
    out, raw = tmp_path / 'lstep.md', tmp_path / 'lstep.json'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_lstep.py'),
                           '--quick', '--only', '20:3', '--output', str(out), '--json', str(raw)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads(raw.read_text())
    assert {(r['solver'], r['tasks']) for r in rows} == {
        (s, n) for s in ('exact', 'iterative') for n in (30, 60)}
    assert all(r['L_error'] <= 1e-9 for r in rows)
    assert '| 20 | 3 | 60 | iterative | 60 |' in out.read_text()
    again = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_lstep.py'),
                            '--from-json', str(raw), '--output', str(out)],
                           capture_output=True, text=True, timeout=300)
    assert again.returncode != 0 and 'exists; pass --overwrite' in again.stderr
