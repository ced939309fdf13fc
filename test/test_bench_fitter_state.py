"""Smoke test of benchmarks/bench_fitter_state.py (``--quick``; timings never asserted)."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_quick_run_prints_the_tables(tmp_path):
    out = tmp_path / 'f.md'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_fitter_state.py'),
                           '--quick', '--output', str(out)], capture_output=True, text=True,
                          timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    rows = {ln.split('|')[1].strip(): ln.split('|')[2:-1] for ln in text.splitlines()
            if ln.startswith('| ') and not ln.startswith('| record') and '---' not in ln}
    assert int(rows['demo'][0]) > 0 and int(rows['fit + published'][0]) > 0
    assert rows['5'][0].strip() == '2'                     # 5 tasks x 2 demonstrations
