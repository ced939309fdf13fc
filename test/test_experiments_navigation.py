"""Quick-mode test of the navigation experiment (python -m elirl_ros.experiments navigation)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from elirl_ros.experiments import navigation


def test_quick_run_writes_the_report(tmp_path):
    out = tmp_path / "nav"
    proc = subprocess.run([sys.executable, "-m", "elirl_ros.experiments", "navigation",
                           "--quick", "--quiet", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("report.md")
    for name in ("report.md", "summary.json", "raw.npz", "evd.png", "reward_fields.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["variants"]) == {"covariance", "exact"}
    for vs in summary["variants"].values():
        for method in ("elirl", "elirl_reopt"):
            for entry in vs["evd"][method].values():
                assert math.isfinite(entry["mean"])
        assert set(vs["reverse_transfer"]) == {"elirl", "elirl_reopt"}
    assert summary["regimes"] and math.isfinite(summary["regimes"][0]["ratio"])
    report = (out / "report.md").read_text()
    assert "single-task AME-IRL" in report and "ELIRL re-optimised" in report
    raw = np.load(out / "raw.npz")
    assert raw["evd/exact/elirl"].shape == (1, 2, 6)
    # a second run refuses to overwrite
    again = subprocess.run([sys.executable, "-m", "elirl_ros.experiments", "navigation",
                            "--quick", "--quiet", "--out", str(out)],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 2 and "exists" in again.stderr


def test_quick_run_is_deterministic():
    config = navigation.get_navigation_config(quick=True)
    config = navigation.dataclasses.replace(config, regimes=(), n_tasks=3,
                                            fractions=(1.0,))
    a, raw_a, _ = navigation.run_navigation(config)
    b, raw_b, _ = navigation.run_navigation(config)
    for key in raw_a:
        if "seconds" not in key:
            assert np.array_equal(raw_a[key], raw_b[key]), key
    assert a["single"]["evd"] == b["single"]["evd"]


def test_evd_cache_reuses_plans():
    config = navigation.get_navigation_config(quick=True)
    config = navigation.dataclasses.replace(config, regimes=(), n_tasks=3, fractions=(1.0,))
    summary, raw, fields = navigation.run_navigation(config)
    ev = fields["evaluator"]
    n = len(ev.cache)
    value = ev.evd(0, raw["alpha"][0])
    assert len(ev.cache) == n and value == pytest.approx(raw["evd/single"][0])
