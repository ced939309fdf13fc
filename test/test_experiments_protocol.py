"""Tests of the spec 6.6 protocol pieces (elirl_ros.experiments.protocol/evaluation/report)."""

import json
import os

import numpy as np
import pytest

from elirl_ros.core.elirl import ELIRL
from elirl_ros.domains.objectworld import objectworld_tasks
from elirl_ros.eval import expected_value_difference
from elirl_ros.experiments.evaluation import TaskEvaluator, batched_policies
from elirl_ros.experiments.protocol import (ExperimentConfig, Variant, evaluate_tasks,
                                            fit_tasks, hessians_for, mean_se, run_experiment,
                                            run_ordering)
from elirl_ros.experiments.report import render_markdown, write_report


@pytest.fixture(scope="module")
def tiny_tasks():
    return objectworld_tasks(5, size=5, n_outer=2, n_inner=1, n_demos=2, demo_len=8, seed=4)


@pytest.fixture(scope="module")
def tiny_fits(tiny_tasks):
    fits = fit_tasks(tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    hessians_for(tiny_tasks, fits, "covariance")
    hessians_for(tiny_tasks, fits, "identity")
    return fits


@pytest.mark.parametrize("policy", ["soft", "greedy"])
def test_task_evaluator_equals_expected_value_difference(tiny_tasks, policy):
    task = tiny_tasks[0]
    d = task.mdp.n_features
    rng = np.random.default_rng(0)
    thetas = np.vstack([np.zeros(d), 2.5 * task.theta_true, task.theta_true,
                        rng.normal(size=(4, d))])
    ev = TaskEvaluator(task.mdp, task.theta_true)
    got = ev.evd(thetas, policy)
    ref = np.array([expected_value_difference(task.mdp, task.theta_true, th, policy)
                    for th in thetas])
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8)
    assert got[2] == pytest.approx(0.0, abs=1e-8)


def test_batched_policies_errors(tiny_tasks):
    mdp = tiny_tasks[0].mdp
    with pytest.raises(ValueError, match="policy must be 'soft' or 'greedy'; got policy='hard'"):
        batched_policies(mdp, np.zeros((mdp.n_states, 1)), "hard")
    with pytest.raises(ValueError, match=r"rewards must have shape \(25, R\)"):
        batched_policies(mdp, np.zeros(mdp.n_states), "soft")
    with pytest.raises(ValueError, match="theta_true must have shape"):
        TaskEvaluator(mdp, np.zeros(3))


def test_evaluate_tasks_dedupes_and_matches_direct(tiny_tasks):
    evs = [TaskEvaluator(t.mdp, t.theta_true) for t in tiny_tasks[:2]]
    d = tiny_tasks[0].mdp.n_features
    rng = np.random.default_rng(1)
    thetas = rng.normal(size=(3, 2, d))
    thetas[2] = thetas[0]                           # duplicates are evaluated once
    out = evaluate_tasks(evs, thetas, ("soft",))["soft"]
    assert out.shape == (3, 2)
    for i in range(3):
        for t in range(2):
            assert out[i, t] == pytest.approx(evs[t].evd(thetas[i, t][None])[0], abs=1e-10)
    np.testing.assert_array_equal(out[2], out[0])


def test_run_ordering_checkpoints_equal_independent_runs(tiny_fits):
    order = np.array([3, 0, 4, 1, 2])
    variant = Variant("v", k=2, mu=1e-2, lam=1e-2, hessian="covariance")
    run = run_ordering(tiny_fits, order, variant, [2, 5], seed=9)
    for c, n in enumerate([2, 5]):
        model = ELIRL(2, 1e-2, 1e-2, seed=9)
        for t in order[:n]:
            model.observe(f"t{t}", tiny_fits[t].alpha, tiny_fits[t].hessians["covariance"])
        for t in range(5):
            s = model.encode(tiny_fits[t].alpha, tiny_fits[t].hessians["covariance"])
            np.testing.assert_allclose(run["theta_reopt"][c, t], model.L @ s, atol=1e-12)
            if t in order[:n]:
                np.testing.assert_allclose(run["theta_elirl"][c, t], model.theta(f"t{t}"),
                                           atol=1e-12)
            else:      # untrained tasks are only encoded
                np.testing.assert_array_equal(run["theta_elirl"][c, t], run["theta_reopt"][c, t])
        assert run["trained"][c].sum() == n
    assert np.all(np.isfinite(run["observe_seconds"]))
    # theta right after learning: the first task's theta after one observe.
    model = ELIRL(2, 1e-2, 1e-2, seed=9)
    model.observe("t3", tiny_fits[3].alpha, tiny_fits[3].hessians["covariance"])
    np.testing.assert_allclose(run["theta_learned"][3], model.theta("t3"), atol=1e-12)


def test_run_ordering_bad_checkpoints(tiny_fits):
    with pytest.raises(ValueError, match="checkpoints must be non-decreasing"):
        run_ordering(tiny_fits, np.arange(5), Variant("v", 2, 1.0, 1e-2, "identity"), [3, 2],
                     seed=0)


def test_mean_se():
    assert mean_se([1.0, 3.0]) == (2.0, pytest.approx(1.0))
    assert mean_se([4.0]) == (4.0, 0.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(domain="gridworld"), "domain must be one of"),
    (dict(n_tasks=0), "n_tasks must be an int >= 1; got n_tasks=0"),
    (dict(n_orderings=0), "n_orderings must be an int >= 1"),
    (dict(fractions=(0.5, 0.3)), "fractions must be strictly increasing"),
    (dict(fractions=(0.0, 1.0)), "fractions must be strictly increasing values in"),
    (dict(variants=()), "variants must be a non-empty tuple of Variant"),
    (dict(variants=(Variant("a", 2, 1.0, 1.0), Variant("a", 3, 1.0, 1.0))),
     "variant names must be unique"),
    (dict(policies=("soft", "hard")), "policies must be a non-empty subset"),
    (dict(l2=-1.0), "l2 must be finite and >= 0; got l2=-1.0"),
])
def test_config_errors(kwargs, match):
    base = dict(name="x", domain="objectworld", n_tasks=3, domain_kwargs={},
                variants=(Variant("a", 2, 1.0, 1e-2),))
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ExperimentConfig(**base)


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), "k must be an int >= 1; got k=0"),
    (dict(mu=-1.0), "mu must be finite and >= 0; got mu=-1.0"),
    (dict(lam=0.0), "lam must be finite and > 0; got lam=0.0"),
    (dict(hessian="fisher"), "hessian must be one of"),
    (dict(name=""), "variant name must be a non-empty str"),
])
def test_variant_errors(kwargs, match):
    base = dict(name="a", k=2, mu=1.0, lam=1e-2)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Variant(**base)


def test_run_experiment_and_report(tmp_path):
    config = ExperimentConfig(
        name="tiny", domain="objectworld", n_tasks=4,
        domain_kwargs=dict(size=4, n_outer=2, n_inner=1, n_demos=2, demo_len=6),
        variants=(Variant("a", k=2, mu=1e-2, lam=1e-2, hessian="covariance"),),
        n_orderings=2, fractions=(0.5, 1.0), maxent_kwargs={"tol": 1e-5})
    summary, raw = run_experiment(config)
    summary2, _ = run_experiment(config)
    assert summary["variants"]["a"]["evd"] == summary2["variants"]["a"]["evd"]   # seeded
    table = summary["variants"]["a"]["evd"]["train"]["soft"]["elirl_reopt"]
    assert set(table) == {"0.5", "1"}
    assert table["0.5"]["n_trained"] == 2
    assert raw["evd/train/soft/a/elirl"].shape == (2, 2, 4)
    assert "elirl_reopt" in summary["variants"]["a"]["reverse_transfer"]
    out = tmp_path / "rep"
    paths = write_report(summary, raw, str(out), "python -m elirl_ros.experiments tiny")
    for name in ("report.md", "summary.json", "raw.npz", "evd_train_soft.png",
                 "evd_transfer_greedy.png", "reverse_transfer.png"):
        assert os.path.exists(out / name), name
    assert len(paths) == 8
    text = (out / "report.md").read_text()
    assert "python -m elirl_ros.experiments tiny" in text and "ELIRL re-optimised [a]" in text
    loaded = json.loads((out / "summary.json").read_text())
    assert loaded["variants"]["a"]["evd"]["train"]["soft"]["elirl"]["1"]["mean"] == \
        pytest.approx(summary["variants"]["a"]["evd"]["train"]["soft"]["elirl"]["1"]["mean"])
    with np.load(out / "raw.npz") as z:
        assert "evd__train__soft__a__elirl" in z.files
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_report(summary, raw, str(out), "again")
    assert "REDUCED" in render_markdown(dict(summary, label="REDUCED RUN: x"), "cmd")


def test_select_by_validation_picks_lowest_mean_soft_evd(tiny_tasks, tiny_fits):
    from elirl_ros.experiments.protocol import grid_points, select_by_validation

    evs = [TaskEvaluator(t.mdp, t.theta_true) for t in tiny_tasks]
    points = grid_points(dict(k=(1, 2), mu=(1e-2, 1.0), lam=(1e-2,)))
    assert len(points) == 4 and points[0] == dict(k=1, mu=1e-2, lam=1e-2)
    order = np.arange(5)
    best, scores, evd = select_by_validation(tiny_fits, evs, points, "covariance", 3,
                                             order=order)
    assert evd.shape == (4, 5) and best == int(np.argmin(scores))
    # Score of one point recomputed directly.
    run = run_ordering(tiny_fits, order, Variant("x", hessian="covariance", **points[3]), [5],
                       seed=__import__("elirl_ros.experiments.protocol", fromlist=["x"])
                       ._child_seed(3, 2))
    direct = np.mean([evs[t].evd(run["theta_reopt"][0, t][None])[0] for t in range(5)])
    assert scores[3] == pytest.approx(direct, abs=1e-10)


def test_cv_config_needs_distinct_seed():
    base = dict(name="x", domain="objectworld", n_tasks=3, domain_kwargs={},
                variants=(Variant("a", 2, 1.0, 1e-2),))
    grid = dict(k=(2,), mu=(1.0,), lam=(1e-2,))
    with pytest.raises(ValueError, match="cv seed must differ from the evaluation seed"):
        ExperimentConfig(**base, cv=dict(grid=grid, hessians=["exact"], n_tasks=3, seed=0))
    with pytest.raises(ValueError, match="missing"):
        ExperimentConfig(**base, cv=dict(grid=grid))


def test_regime_study_tiny(tmp_path):
    from elirl_ros.experiments import regimes

    regime = regimes.Regime("tiny", size=4, n_demos=2, n_tasks=4, n_outer=2, n_inner=1,
                            demo_len=6, hessians=("covariance",))
    grid = dict(k=(2,), mu=(1e-2, 1.0), lam=(1e-2,))
    summary = regimes.main(out_dir=str(tmp_path / "reg"), command="cmd", regimes=(regime,),
                           grid=grid)
    cell = summary["results"][0]["hessians"]["covariance"]
    scores = [e["tune_soft"] for e in cell["tune_grid"]]
    assert cell["chosen"]["point"] == cell["tune_grid"][int(np.argmin(scores))]["point"]
    assert summary["seeds"]["tune"] != summary["seeds"]["eval"]
    text = (tmp_path / "reg" / "report.md").read_text()
    assert "| tiny | covariance |" in text
    assert (tmp_path / "reg" / "evd_ratio.png").exists()
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        regimes.main(out_dir=str(tmp_path / "reg"), regimes=(regime,), grid=grid)


@pytest.mark.parametrize("encoding", ["direct", "map"])
def test_run_ordering_with_an_encoding_mode(tiny_tasks, tiny_fits, encoding):
    """The non-paper modes run over an ordering, deterministically, and differ from the paper."""
    variant = Variant("v", k=2, mu=0.05, lam=0.1, hessian="covariance", encoding=encoding,
                      prior_weight=2.0)
    order = np.array([3, 0, 4, 1, 2])
    kw = dict(tasks=tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    run = run_ordering(tiny_fits, order, variant, [3, 5], seed=1, **kw)
    again = run_ordering(tiny_fits, order, variant, [3, 5], seed=1, **kw)
    for key in run:
        if not key.endswith("_seconds"):
            np.testing.assert_array_equal(run[key], again[key])
    paper = run_ordering(tiny_fits, order, Variant("p", k=2, mu=0.05, lam=0.1,
                                                   hessian="covariance"), [3, 5], seed=1)
    assert run["theta_reopt"].shape == paper["theta_reopt"].shape == (2, 5, 13)
    assert not np.allclose(run["theta_reopt"][1], paper["theta_reopt"][1])
    assert np.all(np.isfinite(run["theta_reopt"])) and np.all(run["trained"][1])
    with pytest.raises(ValueError, match="needs the tasks"):
        run_ordering(tiny_fits, order, variant, [5], seed=1)
    assert Variant("p", k=2, mu=0.1, lam=0.1).to_dict().keys() == {
        "name", "k", "mu", "lam", "hessian"}
    assert variant.to_dict()["encoding"] == encoding
    with pytest.raises(ValueError, match="encoding must be one of"):
        Variant("x", k=2, mu=0.1, lam=0.1, encoding="taylor")


@pytest.mark.parametrize("encoding", ["paper", "map"])
def test_run_ordering_with_revisit_rounds(tiny_tasks, tiny_fits, encoding):
    """revisit_rounds > 0 revisits every task after the last arrival, deterministically."""
    from elirl_ros.core.elirl import ELIRL
    base = dict(k=2, mu=0.05, lam=0.1, hessian="covariance", encoding=encoding,
                prior_weight=2.0)
    order = np.array([3, 0, 4, 1, 2])
    kw = dict(tasks=tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    once = run_ordering(tiny_fits, order, Variant("r", revisit_rounds=1, **base), [5], seed=1,
                        **kw)
    again = run_ordering(tiny_fits, order, Variant("r", revisit_rounds=1, **base), [5], seed=1,
                         **kw)
    plain = run_ordering(tiny_fits, order, Variant("p", **base), [5], seed=1, **kw)
    np.testing.assert_array_equal(once["theta_reopt"], again["theta_reopt"])
    assert not np.allclose(once["theta_reopt"], plain["theta_reopt"])
    assert once["revisit_seconds"] > 0 and plain["revisit_seconds"] == 0.0
    if encoding == "paper":      # the spec-2 revisit of every stored task, written out
        model = ELIRL(2, 0.05, 0.1, seed=1)
        H = [f.hessians["covariance"] for f in tiny_fits]
        for t in list(order) + list(order):
            model.observe(f"task-{t}", tiny_fits[t].alpha, H[t])
        codes = model.reencode_all()     # "re-optimised": the stored fits against the final L
        for t in range(5):
            np.testing.assert_array_equal(once["theta_reopt"][0, t],
                                          np.asarray(model.L) @ codes[f"task-{t}"])
    assert Variant("r", revisit_rounds=1, **base).to_dict()["revisit_rounds"] == 1
    assert "revisit_rounds" not in Variant("p", **base).to_dict()
    with pytest.raises(ValueError, match="revisit_rounds must be an int >= 0"):
        Variant("x", k=2, mu=0.1, lam=0.1, revisit_rounds=-1)


def test_run_ordering_with_a_row_sparse_basis(tiny_tasks, tiny_fits):
    """A positive rho is ELIRL(rho=...) in both run paths; rho = 0 is the paper's run exactly."""
    from elirl_ros.core.elirl import ELIRL
    base = dict(k=2, mu=0.05, lam=0.1, hessian="covariance")
    order = np.array([3, 0, 4, 1, 2])
    paper = run_ordering(tiny_fits, order, Variant("p", **base), [5], seed=1)
    zero = run_ordering(tiny_fits, order, Variant("z", rho=0.0, **base), [5], seed=1)
    sparse = run_ordering(tiny_fits, order, Variant("s", rho=0.05, **base), [5], seed=1)
    np.testing.assert_array_equal(zero["theta_reopt"], paper["theta_reopt"])
    assert not np.allclose(sparse["theta_reopt"], paper["theta_reopt"])
    model = ELIRL(2, 0.05, 0.1, seed=1, rho=0.05)
    for t in order:
        model.observe(f"task-{t}", tiny_fits[t].alpha, tiny_fits[t].hessians["covariance"])
    for t in range(5):
        rec = model.task(f"task-{t}")
        np.testing.assert_allclose(sparse["theta_reopt"][0, t],        # to rounding (BLAS)
                                   np.asarray(model.L) @ model.encode(rec.alpha, rec.hessian),
                                   rtol=1e-12, atol=1e-14)
    # the variant path (revisits) builds the same learner
    kw = dict(tasks=tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    revisit = run_ordering(tiny_fits, order, Variant("r", rho=0.05, revisit_rounds=1, **base),
                           [5], seed=1, **kw)
    assert np.all(np.isfinite(revisit["theta_reopt"]))
    assert not np.allclose(revisit["theta_reopt"], sparse["theta_reopt"])
    assert Variant("s", rho=0.05, **base).to_dict()["rho"] == 0.05
    assert "rho" not in Variant("p", **base).to_dict()
    for bad in (-1.0, float("nan"), True):
        with pytest.raises(ValueError, match="rho must be finite"):
            Variant("x", rho=bad, **base)


def test_run_ordering_with_a_shared_support(tiny_tasks, tiny_fits):
    """With support > 0 every task's reward is its MaxEnt refit on the top rows of L."""
    from elirl_ros.core.maxent import MaxEntIRL
    from elirl_ros.core.variants import shared_support, support_refit
    base = dict(k=2, mu=0.05, lam=0.1, hessian="covariance", rho=0.05)
    order = np.array([3, 0, 4, 1, 2])
    kw = dict(tasks=tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    sparse = run_ordering(tiny_fits, order, Variant("s", **base), [3, 5], seed=1)
    run = run_ordering(tiny_fits, order, Variant("u", support=3, **base), [3, 5], seed=1, **kw)
    np.testing.assert_array_equal(run["L"], sparse["L"])           # the same basis
    learner = MaxEntIRL(hessian="identity", l2=1e-2, tol=1e-6)
    for c in range(2):
        rows = shared_support(run["L"][c], 3)
        np.testing.assert_array_equal(run["support_rows"][c], rows)
        for u, task in enumerate(tiny_tasks):
            want, _ = support_refit(learner, task.mdp, task.demos, rows)
            np.testing.assert_allclose(run["theta_reopt"][c, u], want, rtol=1e-9, atol=1e-12)
            np.testing.assert_array_equal(run["theta_elirl"][c, u], run["theta_reopt"][c, u])
    assert np.all(run["support_seconds"] >= 0)
    np.testing.assert_array_equal(run["theta_learned"], sparse["theta_learned"])   # L s
    again = run_ordering(tiny_fits, order, Variant("u", support=3, **base), [3, 5], seed=1, **kw)
    np.testing.assert_array_equal(again["theta_reopt"], run["theta_reopt"])   # deterministic
    with pytest.raises(ValueError, match="support=3 needs the tasks"):
        run_ordering(tiny_fits, order, Variant("u", support=3, **base), [5], seed=1)
    assert Variant("u", support=3, **base).to_dict()["support"] == 3
    assert "support" not in Variant("s", **base).to_dict()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="support must be an int >= 0"):
            Variant("x", support=bad, **base)


def test_shared_support_refits_once_per_distinct_support(tiny_tasks, tiny_fits, monkeypatch):
    """Checkpoints with the same support share one refit per task, with the same rewards."""
    from elirl_ros.experiments import protocol
    base = dict(k=2, mu=0.05, lam=0.1, hessian="covariance", rho=0.05)
    order = np.array([3, 0, 4, 1, 2])
    kw = dict(tasks=tiny_tasks, l2=1e-2, maxent_kwargs={"tol": 1e-6})
    want = run_ordering(tiny_fits, order, Variant("u", support=3, **base), [3, 5], seed=1, **kw)
    calls = []
    refit = protocol.support_refit
    monkeypatch.setattr(protocol, "support_refit",
                        lambda *a, **k: calls.append(1) or refit(*a, **k))
    run = run_ordering(tiny_fits, order, Variant("u", support=3, **base), [3, 3, 5, 5],
                       seed=1, **kw)
    distinct = {tuple(r) for r in run["support_rows"]}
    assert len(calls) == len(distinct) * len(tiny_tasks)
    for c, w in enumerate([0, 0, 1, 1]):
        np.testing.assert_array_equal(run["theta_reopt"][c], want["theta_reopt"][w])
        np.testing.assert_array_equal(run["theta_elirl"][c], want["theta_elirl"][w])
    run["theta_reopt"][0, 0, 0] += 1.0                  # checkpoints do not share arrays
    assert run["theta_reopt"][1, 0, 0] != run["theta_reopt"][0, 0, 0]
    assert run["support_seconds"].shape == (len(tiny_tasks),)


def test_variants_study_tiny(tmp_path):
    """The encoding-variants study runs end to end on a tiny regime and writes its report."""
    from elirl_ros.experiments import variants_study

    regime = variants_study.StudyRegime("5x5-d1", size=5, n_demos=1, n_tasks=4, n_outer=2,
                                        n_inner=1, demo_len=6)
    grid = dict(k=(2,), mu=(0.1,), lam=(0.1,), mu_direct=(1.0,), prior_weight=(1.0,))
    out = variants_study.main(out_dir=str(tmp_path / "v"), command="test", regimes=[regime],
                              grid=grid, eval_seeds=(0,), n_orderings=1)
    (r,) = out["results"]
    assert set(r["evd"]) == set(variants_study.METHODS)
    for method in variants_study.METHODS:
        for key in ("train/soft", "train/greedy", "transfer/soft", "transfer/greedy"):
            assert np.isfinite(r["evd"][method][key]["mean"])
    text = (tmp_path / "v" / "report.md").read_text()
    assert "| 5x5-d1 |" in text and (tmp_path / "v" / "evd_ratio.png").exists()
    with pytest.raises(FileExistsError):
        variants_study.main(out_dir=str(tmp_path / "v"), regimes=[regime], grid=grid)


def test_variants_best_method_with_negative_and_tied_evd():
    """The report's "best" column: an estimated soft EVD below 0 and ties (8x8-d8 crashed it)."""
    from elirl_ros.experiments.variants_study import _best_method

    def result(**means):
        return {"evd": {k: {"train/soft": {"mean": v}} for k, v in means.items()}}

    assert _best_method(result(maxent=0.29, paper=0.13, rowsparse=-0.07)) == "rowsparse"
    assert _best_method(result(maxent=-0.2, paper=-0.3, map=-0.3 * (1 + 1e-12))) == "paper"
    assert _best_method(result(maxent=1.0, paper=0.5, map=0.5)) == "paper"
