"""The support-size selection study: its criteria, its picks, a run end to end."""

import json
import os

import numpy as np
import pytest

from elirl_ros.core.maxent import MaxEntIRL, negative_log_likelihood, soft_policy
from elirl_ros.core.selection import split_demos
from elirl_ros.experiments import support_selection as S
from elirl_ros.experiments.confirmatory import Regime, variant_tasks

TINY = Regime("tiny", 6, 2, 3)


@pytest.fixture(scope="module")
def task():
    return variant_tasks(Regime("t", 6, 3, 1), 5)[0]


def test_fold_scores_are_the_held_out_nll_and_the_share_of_best_actions(task):
    learner = MaxEntIRL(hessian="identity", l2=1e-2)
    fitted = {}

    def reward_of(demos):
        theta = learner.fit(task.mdp, list(demos)).alpha
        fitted[len(fitted)] = (tuple(demos), theta)
        return theta

    got = S.fold_scores(task.mdp, task.demos, reward_of)
    first, second = split_demos(task.demos)
    (train_a, theta_a), (train_b, theta_b) = fitted[0], fitted[1]
    assert train_a == first and train_b == second
    want = (negative_log_likelihood(task.mdp, second, theta_a)[0]
            + negative_log_likelihood(task.mdp, first, theta_b)[0])
    assert got["nll"] == pytest.approx(want, rel=1e-12)
    # the calibrated NLL minimises over scales that include 1
    assert got["calibrated"] <= got["nll"]
    scaled = min(negative_log_likelihood(task.mdp, second, c * theta_a)[0]
                 + negative_log_likelihood(task.mdp, first, c * theta_b)[0] for c in S.SCALES)
    assert got["calibrated"] == pytest.approx(scaled, rel=1e-12)
    # agreement, one step at a time
    hits = steps = 0
    for theta, held in ((theta_a, second), (theta_b, first)):
        pi = soft_policy(task.mdp, theta)
        for states, actions in held:
            for s, a in zip(states, actions):
                hits += pi[s, a] >= pi[s].max() * (1 - 1e-12)
                steps += 1
    assert got["agreement"] == pytest.approx(hits / steps)
    assert 0.0 <= got["agreement"] <= 1.0


def test_picks_follow_each_criterion_direction():
    row = dict(options=["own", "r4", "r8"], criteria={
        "own": dict(nll=[5.0, 1.0], calibrated=[5.0, 1.0], agreement=[0.9, 0.1]),
        "r4": dict(nll=[2.0, 3.0], calibrated=[2.0, 3.0], agreement=[0.2, 0.8]),
        "r8": dict(nll=[3.0, 2.5], calibrated=[3.0, 2.5], agreement=[0.5, 0.5])})
    assert S.picks(row, "nll") == ("r4", ["r4", "own"])
    # higher agreement is better: own (1.0) and r4 (1.0) tie; the earlier wins
    assert S.picks(row, "agreement") == ("own", ["own", "r4"])
    row["evd"] = {"own": dict(soft=[2.0, 2.0]), "r4": dict(soft=[1.0, 3.0]),
                  "r8": dict(soft=[4.0, 4.0])}
    row.update(regime=dict(name="x"), seed=0)
    s = S.summary(dict(rows=[row]), "soft")["rows"][0]
    assert s["ratio"] == dict(own=1.0, r4=1.0, r8=2.0)
    assert s["oracle"] == "own"
    # per task: r4 on the first (EVD 1), own on the second (EVD 2) -> 1.5 / 2
    assert s["picks"]["nll"]["per_task_ratio"] == pytest.approx(0.75)


def test_a_study_runs_end_to_end_and_refuses_to_overwrite(tmp_path):
    out = str(tmp_path / "study")
    report = S.run_study(out, [TINY], seeds=(3,), sizes=(2, 4), soft=((2, 1.0),),
                         command="test")
    with open(os.path.join(out, "result.json")) as fh:
        result = json.load(fh)
    row = result["rows"][0]
    assert row["options"] == ["own", "r2", "r4", "soft2-1"]
    for option in row["options"]:
        for policy in ("soft", "greedy"):
            values = np.asarray(row["evd"][option][policy])
            assert values.shape == (3,) and np.all(np.isfinite(values))
        for c in S.CRITERIA:
            assert len(row["criteria"][option][c]) == 3
    text = open(report).read()
    assert "Development run: design data, not evidence" in text
    assert "| tiny | 3 |" in text
    assert text.count("| mean / worst |") == 2
    with pytest.raises(FileExistsError):
        S.run_study(out, [TINY], seeds=(3,), sizes=(2, 4))
