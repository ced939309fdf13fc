"""
Smoke tests for benchmarks/bench_core.py (toy size, ROS-free).

The benchmark is run as a subprocess with ``--quick`` (one 6×6 grid, 1 repeat),
exactly as a person would run it; timings are never asserted.  The imitation
peer part runs only where ``benchmarks/.peer_env`` exists (made by
``benchmarks/setup_imitation_env.sh``); it checks that our finite-horizon
visitation agrees with imitation's MCE IRL to 1e-8.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_core.py"
PEER_PYTHON = REPO / "benchmarks" / ".peer_env" / "bin" / "python"

sys.path.insert(0, str(REPO / "benchmarks"))
import bench_core  # noqa: E402


def _run(tmp_path, *extra):
    pytest.importorskip("elirl_ros.core.maxent")
    pytest.importorskip("elirl_ros.core.elirl")
    out_json = tmp_path / "bench.json"
    out_md = tmp_path / "bench.md"
    proc = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--json", str(out_json),
         "--output", str(out_md), *extra],
        capture_output=True, text=True, timeout=600, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout, json.loads(out_json.read_text()), out_md.read_text()


@pytest.mark.slow
def test_quick_run_without_peer(tmp_path):
    stdout, raw, md = _run(tmp_path, "--peer", "off")
    assert stdout == md
    assert "OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=MKL_NUM_THREADS=1" in md
    assert raw["results"][0]["env"]["OPENBLAS_NUM_THREADS"] == "1"
    assert "imitation peer: not run" in md
    (res,) = raw["results"]
    assert res["domain"] == "grid"
    assert res["n_states"] == 36 and res["n_features"] == 12
    expected = {key for key, _ in bench_core.ROWS} - {"fh_imitation", "fh_imitation_step"}
    assert expected <= set(res["times"])
    for key in expected:
        (t,) = res["times"][key]
        assert math.isfinite(t) and t >= 0.0, (key, t)
    assert res["memory"]["tracemalloc_peak_mib"] > 0
    assert res["peer"] is None
    for _, label in bench_core.ROWS:
        assert label in md


def test_output_is_not_overwritten(tmp_path):
    target = tmp_path / "keep.md"
    target.write_text("old")
    proc = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--peer", "off", "--output", str(target)],
        capture_output=True, text=True, timeout=600, cwd=str(REPO))
    assert proc.returncode != 0
    assert "refusing to overwrite" in proc.stderr
    assert target.read_text() == "old"


def test_bad_arguments_are_rejected():
    for argv, match in ((["--sizes", "1"], "--sizes must all be >= 2"),
                        (["--discount", "1.0"], r"--discount must be in \(0, 1\)"),
                        (["--repeats", "0"], "--repeats must be >= 1")):
        proc = subprocess.run([sys.executable, str(BENCH), *argv],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2
        assert match.replace("\\", "") in proc.stderr


def test_problem_generator_is_a_valid_slip_grid():
    succ = bench_core.grid_successors(4)
    P = bench_core.slip_matrix(succ)
    assert P.shape == (16 * 5, 16)
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    # interior cell 5 = (x=1, y=1): action +x reaches (2, 1) = 9 with 0.7
    assert P[5 * 5 + 2, 9] == pytest.approx(0.7)
    # corner 0: stay, -y and -x all stay in 0 -> 0.7 + 2 * 0.075 when intending "stay"
    assert P[0 * 5 + 0, 0] == pytest.approx(0.85)
    feats = bench_core.disc_features(4, 7, np.random.default_rng(0))
    assert feats.shape == (16, 7)
    assert set(np.unique(feats)) <= {0.0, 1.0} and np.all(feats[:, -1] == 1.0)


def test_demos_follow_the_policy_and_dynamics():
    rng = np.random.default_rng(1)
    succ = bench_core.grid_successors(5)
    pi = np.zeros((25, 5))
    pi[:, 2] = 1.0                                   # always intend +x
    demos = bench_core.sample_demos(succ, pi, 200, 6, rng)
    states = np.stack([s for s, _ in demos])
    actions = np.stack([a for _, a in demos])
    assert np.all(actions == 2)
    reachable = succ[states[:, :-1]]                 # (200, 5, 5) successors
    assert np.all((reachable == states[:, 1:, None]).any(axis=2))
    moved = states[:, 1:] == succ[states[:, :-1], 2]
    interior = (states[:, :-1] // 5) < 4              # +x is not clamped there
    frac = moved[interior].mean()
    assert 0.6 < frac < 0.8                          # intended move w.p. 0.7


@pytest.mark.slow
@pytest.mark.skipif(not PEER_PYTHON.exists(),
                    reason="imitation peer env absent (bash benchmarks/setup_imitation_env.sh)")
def test_quick_run_with_imitation_peer_agrees(tmp_path):
    try:
        import elirl_ros.domains.objectworld  # noqa: F401
        domain = "objectworld"
    except ImportError:
        domain = "grid"
    _, raw, md = _run(tmp_path, "--peer", "on", "--domain", domain)
    (res,) = raw["results"]
    assert res["domain"] == domain
    peer = res["peer"]
    assert peer["ok"], peer
    assert peer["versions"]["imitation"] == "1.0.1"
    assert peer["max_abs_diff_D_t"] < 1e-8
    assert peer["max_abs_diff_D_sum"] < 1e-8
    assert peer["max_abs_diff_pi"] < 1e-8
    assert peer["step_error"] == ""
    assert len(res["times"]["fh_imitation"]) == len(res["times"]["fh_imitation_step"]) == 1
    # imitation's D has one more row (state after the last action)
    assert peer["shapes"]["imitation_D"][0] == peer["shapes"]["ours_D"][0] + 1
    assert "agrees to 1e-8" in md


def test_bench_node_decode_quick(tmp_path):
    """``bench_node.py --decode --quick`` (ROS-free) prints its table for every sample bag."""
    out = tmp_path / 'decode.md'
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_node.py"), "--decode", "--quick",
         "--output", str(out)],
        capture_output=True, text=True, timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-4000:]
    text = out.read_text()
    assert proc.stdout.strip() == text.strip()
    for bag in sorted((REPO / "bags").glob("*.mcap")):
        assert f"| {bag.name} |" in text
    assert "OPENBLAS_NUM_THREADS=1" in text
