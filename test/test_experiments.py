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
import os
from pathlib import Path

import pytest

import committed

from elirl_ros.experiments import get_config, run_experiment
from elirl_ros.experiments.__main__ import main

ROOT = Path(__file__).resolve().parents[1]
QUICK_SUMMARY = ROOT / "results" / "objectworld_quick" / "summary.json"
WINNING_VARIANT = "cv-covariance"


def _numbers(summary):
    """Every EVD / reverse-transfer number of a summary as {path: float}."""
    out = committed.flatten_numbers(summary["maxent"]["evd"], "maxent")
    for name, vs in summary["variants"].items():
        for key in ("evd", "reverse_transfer", "zero_code_fraction"):
            out.update(committed.flatten_numbers(vs[key], f"{name}/{key}"))
    return out


@pytest.fixture(scope="module")
def quick_run():
    return run_experiment(get_config("objectworld", quick=True))


@pytest.mark.slow
def test_quick_objectworld_equals_committed_report(quick_run):
    summary, _ = quick_run
    report = json.loads(QUICK_SUMMARY.read_text())
    assert report["config"] == json.loads(json.dumps(summary["config"]))
    mismatched = committed.report_mismatches(_numbers(summary), _numbers(report))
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
