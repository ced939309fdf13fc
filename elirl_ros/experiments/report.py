"""
Markdown + PNG report of a protocol run (issue 4, part 4).

:func:`write_report` writes, under ``out_dir``:

* ``report.md``: the command, the configuration, and tables (mean ± standard
  error over tasks, each task first averaged over orderings; medians too, since
  a few catastrophic tasks can dominate a mean) of EVD against the percent of
  tasks trained per method, per-task time, reverse transfer, diagnostics and,
  if run, the MTMLIRL three-way table;
* ``evd_<instance>_<policy>.png``: EVD against percent of tasks trained;
* ``reverse_transfer.png``: reverse transfer by arrival position;
* ``summary.json``: every number in the report (the quick test compares its
  EVDs); ``raw.npz``: per-task arrays (small).

Existing reports are never overwritten unless ``overwrite=True``.
"""

from __future__ import annotations

import json
import os
import platform
from typing import Any, Dict

import numpy as np

from elirl_ros.core.io import atomic_write


def machine_description() -> str:
    """
    Return the machine a run is on, from the machine itself, for a report's header.

    CPU model (``/proc/cpuinfo``, else :func:`platform.processor`), logical cores,
    OS and architecture, Python and numpy versions, and ``OPENBLAS_NUM_THREADS``.
    """
    model = ''
    try:
        with open('/proc/cpuinfo') as fh:
            model = next((line.split(':', 1)[1].strip() for line in fh
                          if line.startswith('model name')), '')
    except OSError:
        pass
    model = model or platform.processor() or 'unknown CPU'
    return (f"{model}, {os.cpu_count()} logical cores, {platform.system()} "
            f"{platform.machine()}, Python {platform.python_version()}, numpy "
            f"{np.__version__}, OPENBLAS_NUM_THREADS="
            f"{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")


__all__ = ["write_report", "rerender_report", "format_mean_se", "render_markdown", "write_json",
           "machine_description"]

METHOD_LABELS = {"maxent": "MaxEnt IRL (single task)", "elirl": "ELIRL",
                 "elirl_reopt": "ELIRL re-optimised", "mtmlirl": "MTMLIRL"}


def format_mean_se(entry, digits=3):
    """``"mean ± se"`` of a stats dict (``{"mean":..., "se":...}``)."""
    return f"{entry['mean']:.{digits}g} ± {entry['se']:.2g}"


def _cell(entry, digits=3):
    return f"{format_mean_se(entry, digits)} ({entry['median']:.{digits}g})"


def _fmt_seconds(entry):
    m, se = entry["mean"], entry["se"]
    if m >= 1:
        return f"{m:.3g} s ± {se:.2g}"
    return f"{1e3 * m:.3g} ms ± {1e3 * se:.2g}"


def write_json(path, obj):
    """Atomically write JSON (:func:`elirl_ros.core.io.atomic_write`)."""
    text = json.dumps(obj, indent=1, sort_keys=True, default=_json_default) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode("utf-8")), suffix=".tmp")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def render_markdown(summary, command, notes=""):
    """Render the report's Markdown text from a summary dict."""
    cfg = summary["config"]
    fractions = [f"{f:g}" for f in cfg["fractions"]]
    lines = [f"# Experiment `{summary['name']}`", ""]
    lines += ["Produced by:", "", "```", command, "```", ""]
    if summary.get("label"):
        lines += [f"**{summary['label']}**", ""]
    lines += [
        f"Domain `{cfg['domain']}`: {cfg['n_tasks']} tasks, |S| = {summary['n_states']}, "
        f"d = {summary['n_features']} (bias included), generator arguments "
        f"`{json.dumps(cfg['domain_kwargs'], sort_keys=True)}`; {cfg['n_orderings']} task "
        f"orderings; seed {cfg['seed']}. MaxEnt IRL: L2 prior {cfg['l2']:g} on alpha "
        f"(options `{json.dumps(cfg['maxent_kwargs'], sort_keys=True)}`), "
        f"{100 * summary['maxent']['converged_fraction']:.0f} % of fits converged "
        f"(mean {summary['maxent']['mean_iterations']:.0f} iterations). Hessians are per "
        "demonstration (spec 1), which sets the scale of mu and lam.",
        "",
        "ELIRL variants:", "",
        "| variant | k | mu | lam | Hessian |", "|---|---|---|---|---|",
    ]
    for name, vs in summary["variants"].items():
        v = vs["variant"]
        lines.append(f"| {name} | {v['k']} | {v['mu']:g} | {v['lam']:g} | {v['hessian']} |")
    if "cv" in summary:
        cv = summary["cv"]
        g = cv["grid"]
        lines += ["", f"`cv-<Hessian>` variants: (k, mu, lam) chosen by validation over tasks on "
                  f"a separate tuning set of {cv['n_tasks']} tasks (seed {cv['seed']}, never the "
                  f"evaluation tasks) from the grid k ∈ {g['k']}, mu ∈ {g['mu']}, lam ∈ "
                  f"{g['lam']}: ELIRL over the tuning tasks (one ordering, all trained), "
                  "each re-encoded with the final L, lowest mean soft EVD wins. MaxEnt on the "
                  f"tuning set: {cv['maxent_tune_soft']:.3g}.", "",
                  "| Hessian | chosen | tuning soft EVD | best 3 points (tuning EVD) |",
                  "|---|---|---|---|"]
        for h, entry in cv["chosen"].items():
            ranked = sorted(cv["scores"][h], key=lambda e: e["tune_soft"])[:3]
            top = "; ".join(f"k={e['point']['k']}, mu={e['point']['mu']:g}, "
                            f"lam={e['point']['lam']:g} ({e['tune_soft']:.3g})" for e in ranked)
            p = entry["point"]
            lines.append(f"| {h} | k={p['k']}, mu={p['mu']:g}, lam={p['lam']:g} | "
                         f"{entry['tune_soft']:.3g} | {top} |")
    lines += ["", "Tables: mean ± standard error over tasks (each task's EVD first averaged "
              "over orderings), median in parentheses. Columns: percent of tasks that "
              f"updated L (tasks trained at each: {summary['checkpoints']}); the others were "
              "only encoded. MaxEnt IRL does not depend on the percentage.", ""]
    for inst in summary["maxent"]["evd"]:
        for pol in cfg["policies"]:
            title = ("training layout" if inst == "train"
                     else "transfer layout (fresh map, same reward)")
            lines += [f"## EVD, {pol} policies, {title}", ""]
            lines.append("| method | " + " | ".join(f"{100 * float(f):g} %" for f in fractions)
                         + " |")
            lines.append("|---" * (len(fractions) + 1) + "|")
            me = summary["maxent"]["evd"][inst][pol]
            lines.append(f"| {METHOD_LABELS['maxent']} | "
                         + " | ".join(_cell(me) for _ in fractions) + " |")
            for name, vs in summary["variants"].items():
                for method in ("elirl", "elirl_reopt"):
                    tab = vs["evd"][inst][pol][method]
                    lines.append(f"| {METHOD_LABELS[method]} [{name}] | "
                                 + " | ".join(_cell(tab[f]) for f in fractions) + " |")
            if "mtmlirl" in summary:
                mt = summary["mtmlirl"]["evd"][inst][pol]
                lines.append(f"| {METHOD_LABELS['mtmlirl']} (batch, all tasks) | "
                             + " | ".join(_cell(mt) for _ in fractions) + " |")
            lines += ["", f"![EVD {pol} {inst}](evd_{inst}_{pol}.png)", ""]
    lines += ["## Per-task time", "",
              "ELIRL update = encode + L update (`ELIRL.observe`), the original's measure; "
              "with fit = plus the MaxEnt fit (and the Hessian method's own time).", "",
              "| method | per task |", "|---|---|",
              f"| MaxEnt IRL fit (incl. exact Hessian) | "
              f"{_fmt_seconds(summary['maxent']['time']['fit'])} |"]
    for name, vs in summary["variants"].items():
        lines.append(f"| ELIRL update [{name}] | {_fmt_seconds(vs['time']['elirl_update'])} |")
        lines.append(f"| ELIRL update + fit [{name}] | "
                     f"{_fmt_seconds(vs['time']['elirl_update_with_fit'])} |")
        lines.append(f"| ELIRL encode only [{name}] | {_fmt_seconds(vs['time']['encode_only'])} |")
    if "mtmlirl" in summary:
        lines.append(f"| MTMLIRL (total / T) | "
                     f"{_fmt_seconds(summary['mtmlirl']['time']['per_task'])} |")
    lines.append("")
    if any(vs["reverse_transfer"] for vs in summary["variants"].values()):
        lines += ["## Reverse transfer", "",
                  "Normalised reward distance to the true reward (rewards centred and scaled "
                  "to unit std over states) right after a task was learned minus after all "
                  "tasks; positive = the task improved as later tasks refined L. By arrival "
                  "position: mean over fifths of the ordering (first fifth first).", "",
                  "| variant | method | mean ± se (median) | by position (fifths) |",
                  "|---|---|---|---|"]
        for name, vs in summary["variants"].items():
            for method, rt in vs["reverse_transfer"].items():
                pos = ", ".join(f"{x:.3g}" for x in rt["by_position"])
                lines.append(f"| {name} | {METHOD_LABELS[method]} | {_cell(rt)} | {pos} |")
        lines += ["", "![reverse transfer](reverse_transfer.png)", ""]
    lines += ["## Diagnostics", "",
              "Fraction of (task, ordering) pairs whose re-optimised code s is exactly zero "
              "(theta = 0: a constant reward, i.e. a uniformly random soft policy):", "",
              "| variant | " + " | ".join(f"{100 * float(f):g} %" for f in fractions) + " |",
              "|---" * (len(fractions) + 1) + "|"]
    for name, vs in summary["variants"].items():
        lines.append(f"| {name} | " + " | ".join(
            f"{vs['zero_code_fraction'][f]:.2f}" for f in fractions) + " |")
    lines.append("")
    if "mtmlirl" in summary:
        mt = summary["mtmlirl"]
        lines += ["## Three-way comparison (Appendix B)", "",
                  f"MTMLIRL: {mt['n_inits']} initialisations, "
                  f"`{json.dumps(mt['kwargs'], sort_keys=True)}`, all tasks in batch. ELIRL at "
                  "100 % of tasks trained.", "",
                  "| method | EVD soft (train) | time per task |", "|---|---|---|"]
        pol = "soft" if "soft" in cfg["policies"] else cfg["policies"][0]
        lines.append(f"| MaxEnt IRL | {_cell(summary['maxent']['evd']['train'][pol])} | "
                     f"{_fmt_seconds(summary['maxent']['time']['fit'])} |")
        last = fractions[-1]
        for name, vs in summary["variants"].items():
            lines.append(f"| ELIRL re-optimised [{name}] | "
                         f"{_cell(vs['evd']['train'][pol]['elirl_reopt'][last])} | "
                         f"{_fmt_seconds(vs['time']['elirl_update_with_fit'])} (with fit) |")
        lines.append(f"| MTMLIRL | {_cell(mt['evd']['train'][pol])} | "
                     f"{_fmt_seconds(mt['time']['per_task'])} |")
        lines.append("")
    if notes:
        lines += ["## Notes", "", notes.strip(), ""]
    lines += ["---", "",
              f"Total run time {summary['total_seconds']:.0f} s on {platform.machine()} "
              f"(Python {platform.python_version()}, "
              f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}). "
              "Times are wall-clock on a shared 2-core machine.", ""]
    return "\n".join(lines)


def _plots(summary, out_dir):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = summary["config"]
    fr = [float(f) for f in cfg["fractions"]]
    keys = [f"{f:g}" for f in fr]
    x = 100 * np.array(fr)
    written = []
    for inst in summary["maxent"]["evd"]:
        for pol in cfg["policies"]:
            fig, ax = plt.subplots(figsize=(8, 4.5))
            me = summary["maxent"]["evd"][inst][pol]
            ax.axhline(me["mean"], color="k", ls="--", label="MaxEnt IRL")
            ax.axhspan(me["mean"] - me["se"], me["mean"] + me["se"], color="k", alpha=0.1)
            for name, vs in summary["variants"].items():
                for method, ls in (("elirl", "-"), ("elirl_reopt", ":")):
                    tab = vs["evd"][inst][pol][method]
                    ax.errorbar(x, [tab[k]["mean"] for k in keys],
                                yerr=[tab[k]["se"] for k in keys],
                                ls=ls, marker="o", capsize=3,
                                label=f"{METHOD_LABELS[method]} [{name}]")
            if "mtmlirl" in summary:
                mt = summary["mtmlirl"]["evd"][inst][pol]
                ax.axhline(mt["mean"], color="tab:red", ls="-.", label="MTMLIRL")
            ax.set_xlabel("% of tasks trained")
            ax.set_ylabel(f"EVD ({pol}; symmetric log scale)")
            ax.set_yscale("symlog", linthresh=0.1)
            ax.set_title(f"{summary['name']}: {inst} layout")
            ax.set_xticks(x)
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
            fig.tight_layout()
            path = os.path.join(out_dir, f"evd_{inst}_{pol}.png")
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    if any(vs["reverse_transfer"] for vs in summary["variants"].values()):
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for name, vs in summary["variants"].items():
            for method, rt in vs["reverse_transfer"].items():
                ax.plot(np.arange(1, len(rt["by_position"]) + 1), rt["by_position"], marker="o",
                        label=f"{METHOD_LABELS[method]} [{name}]")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("arrival position (fifth of the ordering)")
        ax.set_ylabel("reward distance: after learning − after all tasks")
        ax.set_title(f"{summary['name']}: reverse transfer")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        path = os.path.join(out_dir, "reverse_transfer.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def write_report(summary, raw, out_dir, command, notes="", overwrite=False):
    """
    Write report.md, summary.json, raw.npz and PNG plots under ``out_dir``.

    Parameters
    ----------
    summary : dict
        From :func:`elirl_ros.experiments.protocol.run_experiment`.
    raw : dict of str -> ndarray
        Per-task arrays, saved to ``raw.npz``.
    out_dir : str
        Created if missing; if it already holds a report, ``overwrite`` must be True.
    command : str
        The command line that produced the run (recorded in the report).
    notes : str
        Free text appended as the report's "Notes" section.
    overwrite : bool
        Replace an existing report.

    Returns
    -------
    list of str
        Paths written.

    """
    report_path = os.path.join(out_dir, "report.md")
    if os.path.exists(report_path) and not overwrite:
        raise FileExistsError(
            f"{report_path} exists; refusing to overwrite (pass overwrite=True / --overwrite)")
    os.makedirs(out_dir, exist_ok=True)
    summary = dict(summary, command=command)
    written = _plots(summary, out_dir)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    members: Dict[str, Any] = {k.replace("/", "__"): np.asarray(v) for k, v in raw.items()}
    np.savez_compressed(os.path.join(out_dir, "raw.npz"), **members)
    with open(report_path, "w") as fh:
        fh.write(render_markdown(summary, command, notes))
    return written + [os.path.join(out_dir, n) for n in ("summary.json", "raw.npz", "report.md")]


def rerender_report(out_dir, notes=""):
    """
    Rewrite ``out_dir/report.md`` and its plots from ``summary.json`` (e.g. to add notes).

    The numbers and raw arrays are left as they are; the Markdown (with the
    recorded command and ``notes`` as the Notes section) and the PNGs are redrawn.
    """
    with open(os.path.join(out_dir, "summary.json")) as fh:
        summary = json.load(fh)
    _plots(summary, out_dir)
    with open(os.path.join(out_dir, "report.md"), "w") as fh:
        fh.write(render_markdown(summary, summary["command"], notes))
