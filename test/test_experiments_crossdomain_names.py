"""The cross-domain experiment's correspondence method (``crossdomain_names``), without a run."""

import numpy as np
import pytest

from elirl_ros.domains.objectworld import feature_index, objectworld_tasks
from elirl_ros.experiments import crossdomain as X


def test_objectworld_names_follow_the_feature_layout():
    task = objectworld_tasks(1, size=6, n_outer=3, n_inner=1, n_demos=1, seed=4)[0]
    names = X.objectworld_feature_names(6, 3)
    assert len(names) == task.mdp.n_features == len(set(names))
    assert names[feature_index(2, 3, 4)] == "outer2_d3"
    assert names[feature_index(3, 5, 4)] == "inner0_d5" and names[-1] == "bias"
    # the true reward lives on "near outer colour c at distance 3" features only
    on = {names[i] for i in np.flatnonzero(task.theta_true)}
    assert on and all(n.startswith("outer") and n.endswith("_d3") for n in on)


def test_the_full_run_shares_a_139_name_vocabulary():
    names = [X.objectworld_feature_names(n, c1) for n, c1 in X.FULL_RUN_GROUPS]
    vocab = X.shared_vocabulary(names)
    assert len(vocab) == 6 * 23 + 1 == 139
    assert vocab[:len(names[0])] == names[0]                  # order of first use
    assert X.shared_vocabulary([None, ["a", "b"], ["b", "c"]]) == ["a", "b", "c"]


def test_the_method_is_compared_and_needs_names():
    assert "crossdomain_names" in X.LIFELONG
    grid = X.get_crossdomain_config().tuning["grids"]["crossdomain_names"]
    assert all(p["psi_prior"] == "correspondence" for p in grid)
    with pytest.raises(ValueError, match="needs the groups' feature names"):
        X._pass("crossdomain_names", grid[0], [], "covariance", [0], [], (1,), 0)


def _summary(diffs, maxent_diff):
    rows = {}
    for r, (m, se) in diffs.items():
        rows[str(r)] = {"all": {"crossdomain_names_minus_pergroup": {"mean": m, "se": se},
                                "crossdomain_names_minus_maxent": {"mean": maxent_diff,
                                                                   "se": 0.1}}}
    return {"evd": {"train": {"soft": rows}}}


def test_the_targets_table_says_met_or_missed():
    good = "\n".join(X._targets(_summary({1: (-1.0, 0.3), 2: (-0.9, 0.3), 10: (0.05, 0.1)},
                                         -0.2)))
    assert "| 1 | -1 ± 0.3 | -3.33 | met |" in good
    assert "| 10 | 0.05 ± 0.1 | 0.50 | met; vs MaxEnt met |" in good
    bad = "\n".join(X._targets(_summary({1: (-0.5, 0.3), 10: (0.3, 0.1)}, 0.5)))
    assert "| 1 | -0.5 ± 0.3 | -1.67 | missed |" in bad
    assert "| 10 | 0.3 ± 0.1 | 3.00 | missed; vs MaxEnt missed |" in bad
    assert X._targets({"evd": {"train": {"soft": {}}}}) == []
