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


def test_repeats_are_merged_into_medians(tmp_path):
    out, raw = tmp_path / 'lstep.md', tmp_path / 'lstep.json'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_lstep.py'),
                           '--quick', '--only', '20:3', '--solvers', 'iterative', '--repeats',
                           '2', '--output', str(out), '--json', str(raw)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads(raw.read_text())
    assert sorted((r['solver'], r['tasks']) for r in rows) == [('iterative', 30)] * 2 + [
        ('iterative', 60)] * 2
    # the runs are the same computation: only the timings differ
    a, b = [r for r in rows if r['tasks'] == 60]
    assert a['iterations_per_update'] == b['iterations_per_update']
    assert a['L_error'] == b['L_error']
    text = out.read_text()
    assert '| 20 | 3 | 60 | iterative | 60 | 2 |' in text and '| exact |' not in text
    sys.path.insert(0, str(REPO / 'benchmarks'))
    try:
        import bench_lstep
    finally:
        sys.path.remove(str(REPO / 'benchmarks'))
    merged = bench_lstep.merge_runs([dict(a, tasks_per_s=1.0), dict(a, tasks_per_s=3.0),
                                     dict(a, tasks_per_s=10.0)])
    assert len(merged) == 1 and merged[0]['runs'] == 3
    assert merged[0]['tasks_per_s'] == 3.0 and merged[0]['tasks_per_s_range'] == (1.0, 10.0)
    bad = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_lstep.py'),
                          '--quick', '--solvers', 'cg'], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode != 0 and '--solvers takes exact and/or iterative' in bad.stderr


def test_phase_breakdown_quick_run(tmp_path):
    out, raw = tmp_path / 'phases.md', tmp_path / 'phases.json'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'bench_lstep_phases.py'),
                           '--quick', '--output', str(out), '--json', str(raw)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (result,) = json.loads(raw.read_text())
    ms = result['ms']
    # the phases inside step() add up to no more than step() itself
    inside = [v for key, v in ms.items()
              if key not in ('submit_task', 'submit_fit', 'step()', 'total', 'step() other')]
    assert len(inside) == 6 and sum(inside) <= ms['step()'] + 1e-9
    assert abs(ms['total'] - ms['submit_task'] - ms['submit_fit'] - ms['step()']) < 1e-9
    assert result['iterations_per_update'] > 0
    text = out.read_text()
    assert '| &nbsp;&nbsp;PCG |' in text and '## One PCG iteration at dk = 60' in text
