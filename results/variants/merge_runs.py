"""
Merge the extension's per-regime runs into results/variants/ and re-render the report.

Usage (from the repository root)::

    python results/variants/merge_runs.py RUNS_DIR NAME [NAME ...]
    python results/variants/merge_runs.py --fold RUNS_DIR X-METHOD [X-METHOD ...]

``RUNS_DIR/NAME/summary.json`` is what ``python -m elirl_ros.experiments variants
--regime NAME --out RUNS_DIR/NAME`` wrote. The first study's six regimes in
``results/variants/summary.json`` are kept; the named runs are appended in the
given order, except ``X-direct`` / ``X-refine`` (one method on regime X's tasks),
whose method is folded into X's row after checking that the paper mode's choice
and the MaxEnt numbers are identical (the same tasks) and printing how closely
the paper mode was reproduced. The findings are ``results/variants/findings.md``.

``--fold`` keeps every regime of the current summary, folds the named
one-method runs (e.g. ``16x16-d2-T24-rowsparse``) into their regimes' rows and
appends the named whole regimes (e.g. ``16x16-d8``, every method); a run's grid
may add keys to the summary's (``rho``), not change its values.
"""
import json
import os
import sys

from elirl_ros.experiments import variants_study as v
from elirl_ros.experiments.report import write_json

OUT = os.path.join("results", "variants")
FIRST = ("8x8-d1", "8x8-d2", "8x8-d4", "16x16-d1", "16x16-d2", "16x16-d4")

args = sys.argv[1:]
fold = args[:1] == ["--fold"]
runs, names = (args[1], args[2:]) if fold else (args[0], args[1:])
with open(os.path.join(OUT, "summary.json")) as fh:
    old = json.load(fh)
base_command = old.get("base_command", old["command"])
results = list(old["results"]) if fold else [r for r in old["results"]
                                             if r["regime"]["name"] in FIRST]
grid = dict(old["grid"])
for name in names:
    with open(os.path.join(runs, name, "summary.json")) as fh:
        run = json.load(fh)
    assert all(run["grid"][key] == value for key, value in old["grid"].items()), name
    grid.update(run["grid"])
    assert (run["tune_seed"], run["eval_seeds"]) == (old["tune_seed"], old["eval_seeds"]), name
    base, _, method = name.rpartition("-")
    if method in ("direct", "refine", "rowsparse", "support"):
        (extra,) = run["results"]
        (row,) = [r for r in results if r["regime"]["name"] == base]
        assert extra["chosen"]["paper"] == row["chosen"]["paper"], f"{name}: other tasks"
        assert extra["evd"]["maxent"] == row["evd"]["maxent"], f"{name}: other tasks"
        gap = max(abs(a - b) for key in extra["per_task"]["paper"]
                  for a, b in zip(extra["per_task"]["paper"][key], row["per_task"]["paper"][key]))
        print(f"{name}: paper mode reproduced to {gap:.2g} (per-task EVD)")
        for key in ("evd", "seconds", "chosen", "tune", "per_task"):
            row[key][method] = extra[key][method]
        methods = row["regime"].get("methods", ["paper", "direct", "map"])
        row["regime"]["methods"] = list(methods) + [m for m in [method] if m not in methods]
        row[f"seconds_total_{method}"] = extra["seconds_total"]
    else:
        assert not any(r["regime"]["name"] == name for r in results), f"{name}: already in"
        results += run["results"]
meta = {k: old[k] for k in ("tune_seed", "eval_seeds", "n_orderings")}
meta["grid"] = grid
meta["base_command"] = base_command
if fold:
    meta["extension_command"] = old.get("extension_command", old["command"])
    folded = list(old.get("folded", []))
    folded += [n for n in names if n not in folded]
    meta["folded"] = folded
    meta["command"] = "\n".join(
        [meta["extension_command"], "# then, folded into their regimes' rows:"]
        + [f"python -m elirl_ros.experiments variants --regime {n} --out RUNS/{n}"
           for n in folded]
        + ["python results/variants/merge_runs.py --fold RUNS " + " ".join(folded)])
else:
    meta["command"] = "\n".join(
        ["# the first six regimes (the first study's runs, unchanged):", base_command,
         "# the extension: one process per regime, at most two at once, "
         "OPENBLAS_NUM_THREADS=1", "# (RUNS is any folder), then merged into this report:"]
        + [f"python -m elirl_ros.experiments variants --regime {n} --out RUNS/{n}"
           for n in names]
        + ["python results/variants/merge_runs.py RUNS " + " ".join(names)])
write_json(os.path.join(OUT, "summary.json"), dict(meta, results=results))
with open(os.path.join(OUT, "findings.md")) as fh:
    v.rerender(OUT, fh.read())
print(f"merged {len(results)} regimes into {OUT}")
