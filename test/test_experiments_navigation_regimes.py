"""The navigation regime grid (issue 24 item 3) on a toy grid: its EVD and its variants."""

import dataclasses

import numpy as np

from elirl_ros.experiments import navigation_regimes as nr


def _tiny():
    return dataclasses.replace(nr.get_study_config(quick=True), regimes=((2, 0.1),),
                               n_tasks=3, horizon=10)


def test_warm_started_reference_makes_no_evd_negative():
    cell = nr.run_cell(_tiny(), 2, 0.1, world=0)
    for name, evd in cell["strong"].items():
        assert np.min(evd) >= -1e-6, name
        # the usual reference is never better than the warm-started one
        assert np.all(np.asarray(evd) >= np.asarray(cell["weak"][name]) - 1e-9), name
    assert set(cell["strong"]) == {"single", *nr.VARIANTS}
    assert all(0.0 <= f <= 1.0 for f in cell["feasible"].values())


def test_variant_fits_rescale_the_quadratic_model():
    """normalised: alpha / c and H c^2 give the same (alpha - theta)^T H (alpha - theta)."""
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    from elirl_ros.experiments.navigation import fit_all
    tasks, _ = navigation_tasks(2, NavigationConfig(grid=2, horizon=8, k=2, n_demos=3),
                                seed=0)
    fits = fit_all(tasks, ["covariance"], 1e-2, 1.0)
    summed = nr._variant_fits(fits, tasks, "summed")
    norm = nr._variant_fits(fits, tasks, "normalised")
    for f, s, n in zip(fits, summed, norm):
        assert np.allclose(s.hessians["covariance"], 3 * f.hessians["covariance"])
        c = f.alpha[-1]
        assert n.alpha[-1] == 1.0 or np.isclose(n.alpha[-1], 1.0)
        theta = np.linspace(-1, 1, f.alpha.size)
        q = (f.alpha - c * theta) @ f.hessians["covariance"] @ (f.alpha - c * theta)
        qn = (n.alpha - theta) @ n.hessians["covariance"] @ (n.alpha - theta)
        assert np.isclose(q, qn)
    assert nr._variant_fits(fits, tasks, "paper") is fits


def test_study_summary_and_report():
    cfg = dataclasses.replace(_tiny(), n_tasks=2)
    summary = nr.run_study(cfg, progress=lambda m: None)
    row, = summary["regimes"]
    assert row["n_tasks"] == 2 and set(row["variants"]) == set(nr.VARIANTS)
    text = nr.render_markdown(summary, "python -m elirl_ros.experiments.navigation_regimes")
    assert "| 2 | 0.1 |" in text and "Exploratory" in text
    assert "Target (issue 24" in text and "regimes (needs 1)" in text
    confirm = dict(summary, config=dict(summary["config"], confirmatory=True, worlds=[7]))
    text = nr.render_markdown(confirm, "cmd")
    assert "Confirmatory: worlds [7] were used by no design step" in text


def test_verdicts_follow_the_target_rule():
    assert nr._verdict((-2.1, 1.0)) == "better"
    assert nr._verdict((-1.9, 1.0)) == "same"
    assert nr._verdict((1.1, 1.0)) == "worse"
    assert nr._verdict((0.9, 1.0)) == "same"


def test_confirmatory_needs_fresh_worlds(capsys):
    import pytest
    with pytest.raises(SystemExit):
        nr.main(["--confirmatory", "--first-world", "1"])
    assert "worlds 0-2 were design data" in capsys.readouterr().err


def test_extra_variants_both_and_k(tmp_path):
    """``both`` is normalised and summed at once; ``k6`` is the paper's with k = 6."""
    from elirl_ros.domains.navigation import NavigationConfig, navigation_tasks
    from elirl_ros.experiments.navigation import fit_all
    tasks, _ = navigation_tasks(2, NavigationConfig(grid=2, horizon=8, k=2, n_demos=3),
                                seed=0)
    fits = fit_all(tasks, ["covariance"], 1e-2, 1.0)
    both = nr._variant_fits(fits, tasks, "both")
    for f, b in zip(fits, both):
        c = f.alpha[-1]
        assert np.allclose(b.alpha, f.alpha / c)
        assert np.allclose(b.hessians["covariance"], 3 * c * c * f.hessians["covariance"])
    assert nr._variant_fits(fits, tasks, "k6") is fits
    cfg = dataclasses.replace(_tiny(), n_tasks=2, variants=("paper", "k3"))
    cell = nr.run_cell(cfg, 2, 0.1, world=0)
    assert set(cell["strong"]) == {"single", "paper", "k3"}
    assert nr.main(["--quick", "--regime", "2x0.1", "--tasks", "2", "--variant", "both",
                    "--out", str(tmp_path)]) == 0
    assert "both − single" in (tmp_path / "report.md").read_text()
