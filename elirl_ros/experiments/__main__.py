"""Command line: ``python -m elirl_ros.experiments <name> [--quick] [options]``."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys

NAMES = ("objectworld", "highway", "objectworld_small", "regimes", "variants", "navigation",
         "crossdomain", "confirmatory", "support_selection")


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m elirl_ros.experiments",
        description="Run a paper experiment (spec 6.6 protocol) or the regime study and "
                    "write a Markdown + PNG report under results/<name>/.")
    p.add_argument("name", choices=NAMES)
    p.add_argument("--quick", action="store_true",
                   help="small version that finishes in under 2 minutes")
    p.add_argument("--seed", type=int, default=None, help="root seed (default: the config's)")
    p.add_argument("--n-tasks", type=int, default=None,
                   help="override the number of tasks (the report is labelled REDUCED)")
    p.add_argument("--orderings", type=int, default=None,
                   help="override the number of task orderings (labelled REDUCED if fewer)")
    p.add_argument("--out", default=None,
                   help="output folder (default results/<config name>)")
    p.add_argument("--notes", default=None, help="Markdown file appended as the report's notes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--mixed", action="store_true",
                   help="crossdomain only: one discrete and one continuous group behind one L")
    p.add_argument("--regime", action="append", default=None,
                   help="variants study only: run just this regime (repeatable), e.g. 8x8-d2; "
                        "confirmatory: only with a development plan")
    p.add_argument("--plan", default=None,
                   help="confirmatory only: the plan (JSON, default "
                        "results/confirmatory/plan.json)")
    p.add_argument("--rerender", action="store_true",
                   help="confirmatory only: rewrite report.md (keeping its findings) and "
                        "evd_ratio.png from the run's stored result, without rerunning")
    p.add_argument("--pool", action="append", default=None, metavar="DIR",
                   help="confirmatory only (repeatable): pool the stored results of these "
                        "runs of one method version into --out, without rerunning")
    p.add_argument("--workers", type=int, default=1,
                   help="support_selection only: task sets run in this many processes")
    return p


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    from elirl_ros.experiments.protocol import Progress

    progress = Progress(enabled=not args.quiet)
    command = "python -m elirl_ros.experiments " + " ".join(shlex.quote(a) for a in argv)
    notes = ""
    if args.notes:
        with open(args.notes) as fh:
            notes = fh.read()
    if args.name == "navigation":
        from elirl_ros.experiments import navigation
        try:
            path = navigation.main(quick=args.quick, out_dir=args.out, command=command,
                                   progress=progress, seed=args.seed, notes=notes,
                                   overwrite=args.overwrite)
        except FileExistsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(path)
        return 0
    if args.name == "confirmatory":
        from elirl_ros.experiments import confirmatory
        try:
            out = args.out or os.path.dirname(args.plan or confirmatory.PLAN_FILE)
            if args.pool:
                if not args.out:
                    raise ValueError("--pool needs --out (the pooled report's folder)")
                print(confirmatory.write_pooled(args.pool, args.out, command=command))
                return 0
            if args.rerender:
                print(confirmatory.rerender(out))
                return 0
            plan = confirmatory.load_plan(args.plan or confirmatory.PLAN_FILE)
            path = confirmatory.run_plan(plan, out, command=command, progress=progress,
                                         overwrite=args.overwrite, only=args.regime)
        except (FileExistsError, ValueError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(path)
        return 0
    if args.name == "support_selection":
        from elirl_ros.experiments import support_selection as S
        out = args.out or os.path.join(
            "results", "support_selection_quick" if args.quick else "support_selection")
        seeds = (args.seed,) if args.seed is not None else S.DEV_SEEDS
        try:
            path = S.run_study(out, S.QUICK_REGIMES if args.quick else S.REGIMES, seeds,
                               workers=args.workers, command=command,
                               overwrite=args.overwrite, progress=progress)
        except FileExistsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(path)
        return 0
    if args.name == "variants":
        from elirl_ros.experiments import variants_study
        out = args.out or os.path.join("results", "variants_quick" if args.quick else "variants")
        chosen = None
        if args.regime:
            known = {r.name: r for r in variants_study.STUDY_REGIMES}
            unknown = sorted(set(args.regime) - set(known))
            if unknown:
                print(f"error: unknown regime(s) {unknown}; known: {sorted(known)}",
                      file=sys.stderr)
                return 2
            chosen = [known[name] for name in args.regime]
        variants_study.main(quick=args.quick, out_dir=out, command=command, progress=progress,
                            seed=args.seed, notes=notes, overwrite=args.overwrite,
                            regimes=chosen)
        print(os.path.join(out, "report.md"))
        return 0
    if args.name == "regimes":
        from elirl_ros.experiments import regimes
        out = args.out or os.path.join("results", "regimes_quick" if args.quick else "regimes")
        regimes.main(quick=args.quick, out_dir=out, command=command, progress=progress,
                     seed=args.seed, notes=notes, overwrite=args.overwrite)
        print(os.path.join(out, "report.md"))
        return 0
    if args.name == "crossdomain":
        from elirl_ros.experiments import crossdomain
        run = crossdomain.mixed_main if args.mixed else crossdomain.main
        try:
            path = run(quick=args.quick, out_dir=args.out, command=command, progress=progress,
                       seed=args.seed, notes=notes, overwrite=args.overwrite)
        except FileExistsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(path)
        return 0
    from elirl_ros.experiments.configs import get_config
    from elirl_ros.experiments.protocol import run_experiment
    from elirl_ros.experiments.report import write_report

    config = get_config(args.name, quick=args.quick)
    label = []
    changes = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.n_tasks is not None and args.n_tasks != config.n_tasks:
        changes["n_tasks"] = args.n_tasks
        if args.n_tasks < config.n_tasks:
            label.append(f"{args.n_tasks} tasks instead of {config.n_tasks}")
    if args.orderings is not None and args.orderings != config.n_orderings:
        changes["n_orderings"] = args.orderings
        if args.orderings < config.n_orderings:
            label.append(f"{args.orderings} orderings instead of {config.n_orderings}")
    if changes:
        config = dataclasses.replace(config, **changes)
    out = args.out or os.path.join("results", config.name)
    if os.path.exists(os.path.join(out, "report.md")) and not args.overwrite:
        print(f"error: {out}/report.md exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    summary, raw = run_experiment(config, progress=progress)
    if label:
        summary["label"] = "REDUCED RUN: " + "; ".join(label) + " (not the full protocol)."
    write_report(summary, raw, out, command, notes=notes, overwrite=args.overwrite)
    progress(f"wrote {out}/report.md")
    print(os.path.join(out, "report.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
