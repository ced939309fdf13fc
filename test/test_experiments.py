"""
End-to-end test of ``python -m elirl_ros.experiments objectworld --quick`` (issue 4).

* The quick Objectworld run is deterministic from its seed and its numbers equal
  those of the committed quick report (``results/objectworld_quick/summary.json``).
* In the regime where the regime study (``results/regimes/report.md``) found ELIRL
  to beat single-task MaxEnt IRL (small Objectworld maps, few demonstrations per
  task, the ``covariance`` Hessian with k, mu, lam chosen by validation over
  tasks), it does so over several seeds.
"""

import dataclasses
import json
import math
import os
from pathlib import Path

import pytest

from elirl_ros.experiments import get_config, run_experiment
from elirl_ros.experiments.__main__ import main

ROOT = Path(__file__).resolve().parents[1]
QUICK_SUMMARY = ROOT / "results" / "objectworld_quick" / "summary.json"
WINNING_VARIANT = "cv-covariance"


def _numbers(summary):
    """Every EVD / reverse-transfer number of a summary as {path: float}."""
    out = {}

    def walk(prefix, obj):
        if isinstance(obj, dict):
            for key, value in obj.items():
                walk(f"{prefix}/{key}", value)
        elif isinstance(obj, list):
            for i, value in enumerate(obj):
                walk(f"{prefix}/{i}", value)
        elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
            out[prefix] = float(obj)

    walk("maxent", summary["maxent"]["evd"])
    for name, vs in summary["variants"].items():
        walk(f"{name}/evd", vs["evd"])
        walk(f"{name}/reverse_transfer", vs["reverse_transfer"])
        walk(f"{name}/zero_code_fraction", vs["zero_code_fraction"])
    return out


@pytest.fixture(scope="module")
def quick_run():
    return run_experiment(get_config("objectworld", quick=True))


@pytest.mark.slow
def test_quick_objectworld_equals_committed_report(quick_run):
    summary, _ = quick_run
    committed = json.loads(QUICK_SUMMARY.read_text())
    assert committed["config"] == json.loads(json.dumps(summary["config"]))
    got, want = _numbers(summary), _numbers(committed)
    assert set(got) == set(want)
    mismatched = {k: (got[k], want[k]) for k in want
                  if not math.isclose(got[k], want[k], rel_tol=1e-6, abs_tol=1e-9)}
    assert not mismatched, f"quick run differs from the committed report: {mismatched}"


@pytest.mark.slow
def test_quick_objectworld_winning_variant_beats_maxent(quick_run):
    summary, _ = quick_run
    maxent = summary["maxent"]["evd"]["train"]["soft"]["mean"]
    elirl = summary["variants"][WINNING_VARIANT]["evd"]["train"]["soft"]["elirl_reopt"]["1"]
    assert elirl["mean"] < maxent


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_elirl_beats_maxent_in_winning_regime_over_seeds(seed):
    # The quick configuration (its (k, mu, lam) chosen by validation on the tuning tasks,
    # seed 1000) on other evaluation seeds; one ordering, soft EVD, all tasks trained.
    config = dataclasses.replace(get_config("objectworld", quick=True), seed=seed,
                                 n_orderings=1, transfer=False, policies=("soft",),
                                 fractions=(1.0,))
    summary, _ = run_experiment(config)
    maxent = summary["maxent"]["evd"]["train"]["soft"]["mean"]
    elirl = summary["variants"][WINNING_VARIANT]["evd"]["train"]["soft"]["elirl_reopt"]["1"]
    assert elirl["mean"] < maxent, (seed, elirl["mean"], maxent)


def test_cli_reduced_run_is_labelled_and_never_overwrites(tmp_path, capsys):
    out = tmp_path / "small"
    args = ["objectworld_small", "--quick", "--n-tasks", "3", "--orderings", "1",
            "--out", str(out), "--quiet"]
    assert main(args) == 0
    text = (out / "report.md").read_text()
    assert "REDUCED RUN: 3 tasks instead of 10; 1 orderings instead of 4" in text
    assert "python -m elirl_ros.experiments objectworld_small --quick --n-tasks 3" in text
    assert "MTMLIRL" in text
    assert os.path.exists(out / "evd_train_soft.png")
    assert main(args) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


def test_cli_rejects_unknown_experiment():
    with pytest.raises(SystemExit):
        main(["gridworld"])
    with pytest.raises(ValueError, match="unknown experiment 'gridworld'"):
        get_config("gridworld")
