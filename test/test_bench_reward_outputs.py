"""Smoke test of benchmarks/bench_reward_outputs.py (``--quick``; timings never asserted)."""

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.ros


def test_quick_run_prints_the_table_and_changed_is_smaller(tmp_path):
    pytest.importorskip('rclpy')
    pytest.importorskip('elirl_msgs.msg')
    out = tmp_path / 'r.md'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_reward_outputs.py'),
                           '--quick', '--output', str(out)], capture_output=True, text=True,
                          timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [ln.split('|')[1:-1] for ln in out.read_text().splitlines()
            if ln.startswith('| 1')]
    by = {(int(r[0]), r[1].strip()): int(r[2]) for r in rows}
    assert set(by) == {(10, 'all'), (10, 'changed'), (100, 'all'), (100, 'changed')}
    # publishing only what changed: fewer bytes, and the gap grows with T
    assert by[(10, 'changed')] < by[(10, 'all')]
    gap10 = by[(10, 'all')] - by[(10, 'changed')]
    assert by[(100, 'all')] - by[(100, 'changed')] > 5 * gap10
