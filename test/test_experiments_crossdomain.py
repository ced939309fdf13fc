"""
Tests of the cross-domain experiment (``python -m elirl_ros.experiments crossdomain``).

* Orderings come in rounds (one task of every group per round) and configurations
  are validated.
* The quick run is deterministic: its numbers equal the committed quick report
  (``results/crossdomain_quick/summary.json``).
* Across seeds, the quick run prints cross-domain against per-group ELIRL's mean
  EVD on the groups' first tasks (1 and 2 tasks seen per group) and checks the
  diagnosis the report gives for C.1's result: the ridge centred at 0 leaves the
  projections Psi_g of low rank; centred at the random initial draw they keep full
  rank.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import committed

from elirl_ros.experiments import crossdomain as X
from elirl_ros.experiments.__main__ import main

ROOT = Path(__file__).resolve().parents[1]
QUICK_SUMMARY = ROOT / "results" / "crossdomain_quick" / "summary.json"


def test_round_orderings_hold_one_task_of_every_group_per_round():
    gidx = [0, 0, 0, 1, 1, 2, 2, 2, 2]
    orders = X.round_orderings(gidx, 3, seed=5)
    assert len(orders) == 3
    for rounds in orders:
        flat = [t for r in rounds for t in r]
        assert sorted(flat) == list(range(len(gidx)))
        for r, members in enumerate(rounds):
            groups = [gidx[t] for t in members]
            assert len(groups) == len(set(groups))
            assert set(groups) == {g for g in set(gidx) if gidx.count(g) > r}
    assert orders[0] != orders[1]
    assert X.round_orderings(gidx, 3, seed=5) == orders


@pytest.mark.parametrize("change, match", [
    (dict(groups=((3, 3),)), "groups must be"),
    (dict(rounds=(2, 1)), "rounds must increase"),
    (dict(rounds=(1, 99)), "rounds must increase"),
    (dict(tasks_per_group=0), "tasks_per_group must be"),
    (dict(seed=1000), "tuning seed must differ"),
])
def test_bad_config_is_refused(change, match):
    cfg = X.get_crossdomain_config(quick=True)
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(cfg, **change)


def test_full_config_is_spec_5s_group_structure_scaled_down():
    assert len(X.FULL_GROUPS) == 40
    assert {n for n, _ in X.FULL_GROUPS} == set(range(5, 25))
    cfg = X.get_crossdomain_config()
    assert set(cfg.groups) <= set(X.FULL_GROUPS) and len(cfg.groups) == 16
    assert cfg.tasks_per_group == 10
    assert {n for n, _ in cfg.groups} >= {24, 5} and {c for _, c in cfg.groups} == {3, 5}
    assert int(cfg.tuning["seed"]) != cfg.seed
    assert "scaled down" in cfg.label


def _numbers(summary):
    out = committed.flatten_numbers(summary["evd"], "evd")
    out.update(committed.flatten_numbers(
        {m: summary["tuning"][m]["scores"] for m in X.LIFELONG}, "tuning"))
    return out


@pytest.fixture(scope="module")
def quick_run():
    return X.run_crossdomain(X.get_crossdomain_config(quick=True))


@pytest.mark.slow
def test_quick_crossdomain_equals_committed_report(quick_run):
    summary, _ = quick_run
    report = json.loads(QUICK_SUMMARY.read_text())
    assert report["config"] == summary["config"]
    assert report["params"] == json.loads(json.dumps(summary["params"]))
    bad = committed.report_mismatches(_numbers(summary), _numbers(report))
    assert not bad, f"quick run differs from the committed report: {bad}"


@pytest.mark.slow
def test_quick_crossdomain_cli_writes_a_report_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cd"
    assert main(["crossdomain", "--quick", "--quiet", "--out", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "tasks seen per group" in text and "cross-domain" in text
    from elirl_ros.experiments.report import machine_description
    assert f"s on {machine_description()}." in text        # the machine it ran on, measured
    stored = json.loads((out / "summary.json").read_text())
    shuffled = json.loads(json.dumps(stored, sort_keys=True))   # rounds "1" < "10" < "2"
    for doc in (text, X.render_markdown(shuffled, "cmd")):
        table = doc.split("All tasks (re-optimised codes):")[1].split("\n\n")[1]
        rows = [int(line.split("|")[1]) for line in table.splitlines()[2:]]
        assert rows == sorted(rows) and len(rows) > 1         # numeric order, not "1, 10, 2"
    assert (out / "evd_train_soft.png").stat().st_size > 1000
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["params"]) == set(X.LIFELONG)
    assert main(["crossdomain", "--quick", "--quiet", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.slow
def test_quick_crossdomain_few_tasks_per_group_across_seeds(quick_run, capsys):
    params = quick_run[0]["params"]          # chosen on the tuning seed, never these
    cfg = X.get_crossdomain_config(quick=True)
    rows = []
    for seed in (1, 2, 3):
        summary, _ = X.run_crossdomain(dataclasses.replace(cfg, seed=seed), params=params)
        for r in ("1", "2"):
            c = summary["evd"]["train"]["soft"][r]["all"]
            rows.append((seed, r) + tuple(c[k]["mean"] for k in (
                "maxent", "pergroup/elirl_reopt", "crossdomain/elirl_reopt",
                "crossdomain_psi0/elirl_reopt")))
        ranks = {d["method"]: d for d in summary["crossdomain_diagnostics"]}
        latent = params["crossdomain_psi0"]["latent_dim"]
        # The diagnosis of the report: C.1's ridge (centred at 0) leaves Psi_g low rank
        # after 4 tasks per group; centred at Psi0 it keeps full rank.
        assert ranks["crossdomain"]["psi_rank_mean"] < min(latent, params["crossdomain"]["k"])
        assert ranks["crossdomain_psi0"]["psi_rank_min"] == latent
    with capsys.disabled():
        print("\nquick cross-domain, mean soft EVD over all tasks (training layouts)")
        print(f"{'seed':>4} {'seen':>4} {'MaxEnt':>8} {'per-group':>10} {'cross C.1':>10} "
              f"{'cross Psi0':>10}")
        for row in rows:
            print(f"{row[0]:>4} {row[1]:>4} " + " ".join(f"{v:>10.3f}" for v in row[2:]))
    values = np.array([row[2:] for row in rows])
    assert np.all(np.isfinite(values))


@pytest.mark.slow
def test_mixed_quick_learns_a_discrete_and_a_continuous_group(tmp_path, capsys):
    out = tmp_path / "mixed"
    assert main(["crossdomain", "--mixed", "--quick", "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["groups"]) == {"grid", "nav"}
    for name, entry in summary["groups"].items():
        assert set(entry["evd"]) == set(X.LIFELONG)
        for m in X.LIFELONG:
            assert len(entry["evd"][m]) == len(summary["rounds"])
            assert all(math.isfinite(c["mean"]) for c in entry["evd"][m]), (name, m)
    assert "Group `nav`" in (out / "report.md").read_text()
