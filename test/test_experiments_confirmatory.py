"""The confirmatory protocol: generator variants, plans that run once, the report."""

import json
import os

import numpy as np
import pytest

from elirl_ros.domains.objectworld import feature_index, objectworld_task
from elirl_ros.experiments import confirmatory as C

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_default_variant_is_the_spec_generator_draw_for_draw():
    regime = C.Regime("x", 8, 3, 1)
    got = C.variant_task("t", 11, regime)
    want = objectworld_task("t", 11, size=8, n_outer=5, n_inner=2, n_demos=3, demo_len=16)
    np.testing.assert_array_equal(got.theta_true, want.theta_true)
    np.testing.assert_array_equal(got.mdp.features, want.mdp.features)
    for (s1, a1), (s2, a2) in zip(got.demos, want.demos):
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(a1, a2)


@pytest.mark.parametrize("changes", [dict(reward_delta=5), dict(n_reward=(1, 1)),
                                     dict(n_outer=3), dict(discount=0.8), dict(demo_len=5),
                                     dict(placement=0.2)])
def test_variants_change_what_they_say(changes):
    regime = C.Regime("v", 10, 2, 4, **changes)
    tasks = C.variant_tasks(regime, 3)
    C_ = regime.n_outer + regime.n_inner
    rewarded = {feature_index(c, regime.reward_delta, C_) for c in range(regime.n_outer)}
    for task in tasks:
        assert set(np.flatnonzero(task.theta_true)) <= rewarded
        assert task.mdp.n_features == C_ * (regime.size - 1) + 1
        assert all(s.shape == (regime.demo_len,) for s, _ in task.demos)
        assert task.mdp.discount == pytest.approx(regime.discount)
    if changes.get("n_reward") == (1, 1):
        assert all(np.count_nonzero(t.theta_true) == 1 for t in tasks)
    assert all(t.meta["regime"] == "v" for t in tasks)


def test_placement_is_the_object_density():
    from elirl_ros.domains.objectworld import objectworld_layout
    counts = {p: np.mean([np.count_nonzero(objectworld_layout(16, 5, 2, seed, p)[0] >= 0)
                          for seed in range(20)]) for p in (0.02, 0.05, 0.2)}
    assert counts[0.02] < counts[0.05] < counts[0.2]
    # the default is the spec's 0.05, draw for draw
    np.testing.assert_array_equal(objectworld_layout(16, 5, 2, 4)[0],
                                  objectworld_layout(16, 5, 2, 4, 0.05)[0])
    with pytest.raises(ValueError, match="placement"):
        objectworld_layout(16, 5, 2, 4, 1.0)


@pytest.mark.parametrize("bad, match", [(dict(n_reward=(3, 2)), "n_reward"),
                                        (dict(placement=0.0), "placement"),
                                        (dict(reward_delta=16), "reward_delta"),
                                        (dict(discount=1.0), "discount")])
def test_bad_regimes_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        C.Regime("b", 16, 2, 4, **bad)


def _plan(tmp_path, stage):
    plan = dict(stage=stage, seeds=[5], n_orderings=1,
                regimes=[dict(name="tiny", size=5, n_demos=2, n_tasks=3, demo_len=6)])
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    return C.load_plan(str(path))


def test_version_1_runs_the_selection_and_a_confirmatory_plan_runs_once(tmp_path):
    plan = _plan(tmp_path, "confirm")
    out = tmp_path / "out"
    report = C.run_plan(plan, str(out), command="cmd", version="1")
    text = open(report).read()
    for method in ("maxent", "paper", "support", "select", "select-fallback",
                   *(f"grid:{s.name}" for s in C.SELECT_GRID)):
        assert method in text
    assert "Development run" not in text and "What the selection served" in text
    result = json.load(open(out / "result-v1.json"))
    evd = np.asarray(result["rows"][0]["evd"]["select"]["soft"])
    assert evd.shape == (1, 3) and np.all(np.isfinite(evd))
    assert result["plan"]["sha256"] == plan["sha256"]
    with pytest.raises(FileExistsError, match="runs once per method version"):
        C.run_plan(plan, str(out), overwrite=True, version="1")
    with pytest.raises(ValueError, match="runs whole"):
        C.run_plan(plan, str(tmp_path / "other"), only=["tiny"], version="1")


def test_version_2_runs_its_fixed_methods_only(tmp_path):
    plan = _plan(tmp_path, "confirm")
    report = C.run_plan(plan, str(tmp_path / "v2"), version="2")
    result = json.load(open(tmp_path / "v2" / "result-v2.json"))
    assert set(result["rows"][0]["evd"]) == {"maxent", "support", "support-r16"}
    assert result["select_grid"] == []
    text = open(report).read()
    assert "What the selection served" not in text and "support-r16" in text
    with pytest.raises(ValueError, match="unknown method version"):
        C.run_plan(plan, str(tmp_path / "v9"), version="9")


def test_version_3_runs_the_hard_and_the_soft_support(tmp_path):
    plan = _plan(tmp_path, "confirm")
    report = C.run_plan(plan, str(tmp_path / "v3"), version="3")
    result = json.load(open(tmp_path / "v3" / "result-v3.json"))
    assert set(result["rows"][0]["evd"]) == {"maxent", "support-r16", "soft-support"}
    soft = np.asarray(result["rows"][0]["evd"]["soft-support"]["soft"])
    assert soft.shape == (1, 3) and np.all(np.isfinite(soft))
    text = open(report).read()
    assert "soft: prior weight 3 outside the support" in text


def test_a_version_does_not_run_on_the_plan_it_was_designed_on(tmp_path, monkeypatch):
    plan = _plan(tmp_path, "confirm")
    monkeypatch.setitem(C.VERSIONS, "2", C.MethodVersion(C.VERSIONS["2"].fixed, False,
                                                         (plan["sha256"],)))
    with pytest.raises(ValueError, match="designed on this plan"):
        C.run_plan(plan, str(tmp_path / "x"), version="2")
    assert not (tmp_path / "x").exists()


def test_a_development_run_says_so_and_can_be_rerun(tmp_path):
    plan = _plan(tmp_path, "dev")
    out = tmp_path / "dev"
    C.run_plan(plan, str(out))
    with pytest.raises(FileExistsError, match="--overwrite"):
        C.run_plan(plan, str(out))
    text = open(C.run_plan(plan, str(out), overwrite=True)).read()
    assert "Development run: design data, not evidence" in text


def test_select_is_maxent_where_it_falls_back_and_the_served_basis_elsewhere(tmp_path):
    regime = C.Regime("tiny", 5, 2, 4, demo_len=6)
    out = C.run_regime(regime, 9, 1, version="1")
    served = out["served"][0]
    evd = out["evd"]
    if served["serving"] == "single-task":
        np.testing.assert_allclose(evd["select"]["soft"], evd["maxent"]["soft"], rtol=0,
                                   atol=1e-12)
    assert served["n_tasks"] == 4


def test_the_committed_plans_are_valid_and_use_fresh_seeds():
    plan1 = C.load_plan(os.path.join(ROOT, C.PLAN_FILE))
    plan2 = C.load_plan(os.path.join(ROOT, "results", "confirmatory_2", "plan.json"))
    # development used seeds 0, 1 and 1000 (the variants study) and 0-3 here
    for plan in (plan1, plan2):
        assert plan["stage"] == "confirm"
        assert not set(plan["seeds"]) & {0, 1, 2, 3, 1000}
        names = [r["name"] for r in plan["regimes"]]
        assert len(set(names)) == len(names)
        grid = {(r["size"], r["n_demos"]) for r in plan["regimes"]}
        assert {(s, m) for s in (8, 16, 32) for m in (1, 2, 4, 8)} <= grid
    plan3 = C.load_plan(os.path.join(ROOT, "results", "confirmatory_3", "plan.json"))
    assert plan3["stage"] == "confirm" and plan3["regimes"] == plan2["regimes"]
    from elirl_ros.experiments.support_selection import DEV_SEEDS
    assert not set(plan3["seeds"]) & (set(plan1["seeds"]) | set(plan2["seeds"])
                                      | set(DEV_SEEDS) | {0, 1, 2, 3, 1000})
    assert not set(plan1["seeds"]) & set(plan2["seeds"])
    # version 2 was designed on plan 1's results: the guard names plan 1 exactly
    assert C.VERSIONS["2"].designed_on == (plan1["sha256"],)
    assert plan2["sha256"] not in C.VERSIONS["2"].designed_on
    # version 3 on plans 1 and 2 (and the development study)
    assert C.VERSIONS["3"].designed_on == (plan1["sha256"], plan2["sha256"])
    assert plan3["sha256"] not in C.VERSIONS["3"].designed_on
    # plan 4 replicates version 3 on a fresh seed, with plan 3's regimes and orderings
    plan4 = C.load_plan(os.path.join(ROOT, "results", "confirmatory_4", "plan.json"))
    assert plan4["stage"] == "confirm" and plan4["regimes"] == plan3["regimes"]
    assert plan4["n_orderings"] == plan3["n_orderings"]
    assert not set(plan4["seeds"]) & (set(plan1["seeds"]) | set(plan2["seeds"])
                                      | set(plan3["seeds"]) | set(DEV_SEEDS)
                                      | {0, 1, 2, 3, 1000})
    assert plan4["sha256"] not in C.VERSIONS["3"].designed_on


def _fake_result(evd):
    """Return a stored result (the fields render and plot read) with the EVDs ``evd``."""
    plan = dict(stage="confirm", seeds=[7], n_orderings=2, sha256="ab" * 32,
                regimes=[dict(name=n, size=8, n_demos=2, n_tasks=4) for n in evd])
    rows = [dict(regime=C.Regime(n, 8, 2, 4).to_dict(), evd=e, served=[],
                 seconds=dict(fits=1.0, folds=0.0, elirl=2.0, evaluation=0.5))
            for n, e in evd.items()]
    return dict(plan=plan, method_version="3", about="", command="cmd", machine="m",
                seconds=60.0, select_grid=[], fixed=[], rows=rows)


def test_the_ratio_table_is_the_reports_verdict_by_hand():
    base = np.array([[4.0, 2.0, 6.0, 8.0], [4.0, 2.0, 6.0, 8.0]])        # orderings x tasks
    better = base * 0.5 + np.array([[0.1, -0.1, 0.0, 0.2], [0.0, 0.1, -0.2, 0.0]])
    worse = base + np.array([[1.0, 1.5, 0.5, 2.0], [1.2, 0.8, 0.9, 1.4]])
    noisy = base + np.array([[3.0, -3.0, 2.0, -2.0], [3.0, -3.0, 2.0, -2.0]])
    evd = {"r": {"maxent": dict(soft=base.tolist(), greedy=base.tolist()),
                 "a": dict(soft=better.tolist(), greedy=noisy.tolist()),
                 "b": dict(soft=worse.tolist(), greedy=worse.tolist())}}
    table = C.ratio_table(_fake_result(evd), "soft")
    assert set(table) == {"a", "b"}
    a = table["a"]
    diff = better.mean(axis=0) - base.mean(axis=0)
    assert a.ratio[0] == pytest.approx(better.mean() / 5.0)
    assert a.err[0] == pytest.approx(diff.std(ddof=1) / 2.0 / 5.0)
    assert a.diff[0] == pytest.approx(diff.mean())
    assert a.diff_se[0] == pytest.approx(diff.std(ddof=1) / 2.0)
    assert list(a.verdict) == ["better"]
    assert list(table["b"].verdict) == ["**worse**"]
    assert list(C.ratio_table(_fake_result(evd), "greedy")["a"].verdict) == ["same"]


def test_a_run_draws_its_plot_and_rerender_keeps_the_findings(tmp_path):
    plan = _plan(tmp_path, "dev")
    out = tmp_path / "run"
    report = C.run_plan(plan, str(out), command="cmd", version="3")
    png = out / C.PLOT_FILE
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"]({C.PLOT_FILE})" in open(report).read()
    written = open(report).read()
    findings = "## Findings (by hand, after the run)\n\n* a finding, kept as written.\n"
    with open(report, "a") as fh:
        fh.write("\n" + findings)
    png.unlink()
    assert C.rerender(str(out)) == report
    assert open(report).read() == written + "\n" + findings
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # twice is the same
    C.rerender(str(out), version="3")
    assert open(report).read() == written + "\n" + findings
    with pytest.raises(FileNotFoundError, match="result-v2"):
        C.rerender(str(out), version="2")
    (out / "result-v1.json").write_text((out / "result-v3.json").read_text())
    with pytest.raises(ValueError, match="several results"):
        C.rerender(str(out))
    with pytest.raises(FileNotFoundError, match="no result"):
        C.rerender(str(tmp_path))


def test_the_command_line_rerenders_without_running(tmp_path, capsys, monkeypatch):
    from elirl_ros.experiments.__main__ import main
    run = tmp_path / "r"
    run.mkdir()
    evd = {"x": {"maxent": dict(soft=[[1.0, 2.0]], greedy=[[1.0, 2.0]]),
                 "m": dict(soft=[[0.5, 1.0]], greedy=[[1.5, 2.5]])}}
    (run / "result-v3.json").write_text(json.dumps(_fake_result(evd)))
    monkeypatch.setattr(C, "run_plan", lambda *a, **k: pytest.fail("ran the plan"))
    assert main(["confirmatory", "--rerender", "--out", str(run), "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(run / "report.md")
    assert "0.50×" in (run / "report.md").read_text() and (run / C.PLOT_FILE).exists()
    assert main(["confirmatory", "--rerender", "--out", str(tmp_path), "--quiet"]) == 2


@pytest.mark.parametrize("name", ["confirmatory", "confirmatory_2", "confirmatory_3",
                                  "confirmatory_4", "confirmatory_v3_pooled"])
def test_each_committed_report_is_what_its_stored_result_renders(tmp_path, name):
    """The committed tables come from the committed result (no hand edits above the findings)."""
    import shutil
    src = os.path.join(ROOT, "results", name)
    shutil.copytree(src, tmp_path / name)
    C.rerender(str(tmp_path / name))
    assert (tmp_path / name / "report.md").read_text() == open(
        os.path.join(src, "report.md")).read()
    with open(os.path.join(src, C.PLOT_FILE), "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def _stored(path, evd, seed, **changes):
    result = _fake_result(evd)
    result["plan"].update(seeds=[seed], sha256=f"{seed:064x}", path=f"plan{seed}.json")
    result.update(changes)
    path.mkdir()
    (path / "result-v3.json").write_text(json.dumps(result))
    return result


def test_pooling_runs_concatenates_their_tasks_and_says_where_they_came_from(tmp_path):
    rng = np.random.default_rng(3)
    evds = []
    for i in range(2):
        base = rng.uniform(2, 6, size=(2, 4))
        evds.append({"r": {"maxent": dict(soft=base.tolist(), greedy=base.tolist()),
                           "m": dict(soft=(0.8 * base).tolist(),
                                     greedy=(base + 0.1).tolist())}})
    _stored(tmp_path / "a", evds[0], 11)
    _stored(tmp_path / "b", evds[1], 12)
    pooled = C.pool([str(tmp_path / "a"), str(tmp_path / "b")], command="pool cmd")
    for m in ("maxent", "m"):
        got = np.asarray(pooled["rows"][0]["evd"][m]["soft"])
        want = np.concatenate([np.asarray(e["r"][m]["soft"]) for e in evds], axis=1)
        np.testing.assert_array_equal(got, want)
    assert pooled["plan"]["seeds"] == [11, 12]
    assert [p["seeds"] for p in pooled["pooled_from"]] == [[11], [12]]
    assert C.ratio_table(pooled, "soft")["m"].ratio[0] == pytest.approx(0.8)
    report = C.write_pooled([str(tmp_path / "a"), str(tmp_path / "b")], str(tmp_path / "p"),
                            command="pool cmd")
    text = open(report).read()
    assert text.startswith("# Confirmatory runs pooled")
    assert "`plan11.json`" in text and "`plan12.json`" in text and "0.80×" in text
    assert (tmp_path / "p" / C.PLOT_FILE).exists()


@pytest.mark.parametrize("change, match", [
    (dict(method_version="2"), "method_version differs"),
    (dict(regime="other"), "regimes or methods differ"),
    (dict(stage="dev"), "development run"),
    (dict(seed=11), "share seeds"),
])
def test_runs_that_disagree_are_not_pooled(tmp_path, change, match):
    evd = {"r": {"maxent": dict(soft=[[1.0, 2.0]], greedy=[[1.0, 2.0]]),
                 "m": dict(soft=[[0.5, 1.0]], greedy=[[1.5, 2.5]])}}
    _stored(tmp_path / "a", evd, 11)
    other = {change.get("regime", "r"): evd["r"]}
    res = _stored(tmp_path / "b", other, change.get("seed", 12),
                  **{k: v for k, v in change.items() if k == "method_version"})
    if "stage" in change:
        res["plan"]["stage"] = "dev"
        (tmp_path / "b" / "result-v3.json").write_text(json.dumps(res))
    with pytest.raises(ValueError, match=match):
        C.pool([str(tmp_path / "a"), str(tmp_path / "b")])
    with pytest.raises(ValueError, match="at least two"):
        C.pool([str(tmp_path / "a")])


def test_the_command_line_pools_without_running(tmp_path, capsys):
    from elirl_ros.experiments.__main__ import main
    evd = {"r": {"maxent": dict(soft=[[1.0, 2.0]], greedy=[[1.0, 2.0]]),
                 "m": dict(soft=[[0.5, 1.0]], greedy=[[1.5, 2.5]])}}
    _stored(tmp_path / "a", evd, 11)
    _stored(tmp_path / "b", evd, 12)
    args = ["confirmatory", "--pool", str(tmp_path / "a"), "--pool", str(tmp_path / "b")]
    assert main(args + ["--quiet"]) == 2          # no --out
    assert "--pool needs --out" in capsys.readouterr().err
    assert main(args + ["--out", str(tmp_path / "p"), "--quiet"]) == 0
    assert (tmp_path / "p" / "report.md").exists()


def test_the_committed_pool_is_plans_3_and_4_together(tmp_path):
    """The pooled report is what pooling the two stored runs gives, nothing left out."""
    pooled = C._load_result(os.path.join(ROOT, "results", "confirmatory_v3_pooled"))
    runs = ("confirmatory_3", "confirmatory_4")
    again = C.pool([os.path.join(ROOT, "results", d) for d in runs])
    assert pooled["rows"] == json.loads(json.dumps(again["rows"]))
    assert [p["sha256"] for p in pooled["pooled_from"]] == [
        C.load_plan(os.path.join(ROOT, "results", d, "plan.json"))["sha256"]
        for d in runs]
    # every confirmatory run of version 3 is in it
    found = [d for d in os.listdir(os.path.join(ROOT, "results"))
             if os.path.exists(os.path.join(ROOT, "results", d, "result-v3.json"))
             and d != "confirmatory_v3_pooled"]
    assert sorted(found) == list(runs)
