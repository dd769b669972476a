"""Pool closed-loop results of several runs and evaluation seeds into one table and figure.

`python -m experiments.compare_evals LABEL=PATH[,PATH ...] [LABEL=...] --out DIR
    [--offline offline.json ...]`

A row of Table I is a method; its number is usually several runs (training seeds) each
evaluated from several reset seeds. Each PATH is an ``experiments.evaluate`` results.json, or a
directory searched for them (a run directory holding eval_s0/, eval_s1/ ...). Per label the
trials are pooled: every stage's cumulative count, SR and each setting's SR with Wilson 95%
intervals, and SCR as the mean over trials of the fraction of stages done. ``--offline`` adds
``experiments.offline_eval``'s frame-0 turn agreement on the side settings and the panorama
swap's flip rate, for the runs of a label that the file covers (matched by run directory name).

Writes ``compare.md``, ``compare.json`` and ``compare.png`` (cumulative stage rates and SR per
setting, with intervals). Every label must be of one task. Bad input (a path with no results,
unreadable JSON, two tasks) is one line naming the file and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from sim.metrics import wilson_interval

RESULTS_FILE = "results.json"  # what experiments.evaluate writes per --out directory
SIDE_SETTINGS = ("left", "right")  # Move Pen's settings whose target starts off the front view


class CompareError(ValueError):
    """Input that cannot be compared; the message names the file and what is wrong."""


def result_files(path: Path) -> list[Path]:
    """The results.json files at ``path`` (a file, or a directory searched below)."""
    if path.is_file():
        return [path]
    if path.is_dir():
        found = sorted(path.rglob(RESULTS_FILE))
        if found:
            return found
    raise CompareError(f"{path}: no {RESULTS_FILE} there (run experiments.evaluate --out first)")


def read_entries(path: Path) -> list[dict]:
    """The per-checkpoint entries of one results.json, each with its "settings"."""
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CompareError(f"{path}: not a readable results file ({e})") from None
    if isinstance(entries, dict):
        entries = [entries]
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or not isinstance(e.get("settings"), dict) or "task" not in e:
            raise CompareError(f"{path}: entry {i} has no 'task' and 'settings'")
    return entries


def pool(entries: list[dict], where: str) -> dict:
    """Sum the trials of entries of one task: counts per setting and stage, and the rates.

    Returns {"task", "stages": [names], "runs": [run dir names], "trials": n,
    "cumulative": {stage: count}, "settings": {name: {"trials", "successes"}}, "sr", "sr_ci",
    "scr", "cumulative_ci": {stage: (lo, hi)}} with rates in [0, 1].
    """
    tasks = {e["task"] for e in entries}
    if len(tasks) != 1:
        raise CompareError(f"{where}: results of several tasks {sorted(tasks)} in one label")
    stages, counts, settings, runs, scr_sum = None, {}, {}, [], 0.0
    for e in entries:
        runs.append(Path(e.get("checkpoint", "?")).name)
        for name, st in e["settings"].items():
            n = int(st["num_trials"])
            names = list(st["stage_names"])
            if stages is None:
                stages = names
            elif names != stages:
                raise CompareError(f"{where}: stages {names} against {stages} elsewhere")
            done = {k: round(st["cumulative"][k] * n) for k in stages}
            scr_sum += float(st["scr"]) * n
            for k in stages:
                counts[k] = counts.get(k, 0) + done[k]
            s = settings.setdefault(name, {"trials": 0, "successes": 0})
            s["trials"] += n
            s["successes"] += done[stages[-1]]
    trials = sum(s["trials"] for s in settings.values())
    if not trials:
        raise CompareError(f"{where}: no trials")
    success = counts[stages[-1]]
    for s in settings.values():
        s["sr"] = s["successes"] / s["trials"]
        s["sr_ci"] = wilson_interval(s["successes"], s["trials"])
    return {
        "task": tasks.pop(),
        "stages": stages,
        "runs": sorted(set(runs)),
        "trials": trials,
        "cumulative": counts,
        "cumulative_ci": {k: wilson_interval(c, trials) for k, c in counts.items()},
        "settings": settings,
        "sr": success / trials,
        "sr_ci": wilson_interval(success, trials),
        "scr": scr_sum / trials,  # each setting's mean weighted by its trials
    }


def offline_figures(files: list[Path]) -> dict[str, dict]:
    """Run dir name -> {"first_turn": (agreeing, queries) on the side settings,
    "swap": (flipped, pairs)} from offline_eval's offline.json files."""
    out = {}
    for f in files:
        try:
            entries = json.loads(f.read_text())
            for e in entries:
                side = [e["settings"][s] for s in SIDE_SETTINGS if s in e["settings"]]
                q = sum(int(s["first_turn_queries"]) for s in side)
                agree = sum(
                    round(s["first_turn_agreement"] * s["first_turn_queries"])
                    for s in side
                    if s["first_turn_queries"]
                )
                swap = e.get("panorama_swap") or {}
                pairs = int(swap.get("pairs", 0))
                out[Path(e["checkpoint"]).name] = {
                    "first_turn": (agree, q),
                    "swap": (round(swap.get("flip_rate", 0.0) * pairs), pairs),
                }
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise CompareError(f"{f}: not an offline_eval offline.json ({e!r})") from None
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def _ci(ci) -> str:
    return f"{100 * ci[0]:.0f}–{100 * ci[1]:.0f}%"


def _offline_cell(rows: list[tuple[int, int]]) -> str:
    k, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
    if not n:
        return "—"
    return f"{k}/{n} = {_pct(k / n)} ({_ci(wilson_interval(k, n))})"


def table(pooled: dict[str, dict], offline: dict[str, dict]) -> str:
    """Markdown: one row per label (counts out of the pooled trials), then the setting SRs."""
    first = next(iter(pooled.values()))
    stages, names = first["stages"], list(first["settings"])
    head = ["label", "runs", "trials", *stages, "SCR", "**SR**, Wilson 95%", *names]
    if offline:
        head += ["frame-0 turn agreement (side)", "panorama swap flips"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, p in pooled.items():
        n = p["trials"]
        cells = [label, ", ".join(p["runs"]), str(n)]
        cells += [str(p["cumulative"][k]) for k in stages]
        cells += [_pct(p["scr"]), f"**{p['cumulative'][stages[-1]]}/{n} = {_pct(p['sr'])}** "
                  f"({_ci(p['sr_ci'])})"]  # fmt: skip
        for s in names:
            st = p["settings"].get(s)
            cells.append(f"{_pct(st['sr'])} of {st['trials']}" if st else "—")
        if offline:
            known = [offline[r] for r in p["runs"] if r in offline]
            cells.append(_offline_cell([k["first_turn"] for k in known]))
            cells.append(_offline_cell([k["swap"] for k in known]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(pooled: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    first = next(iter(pooled.values()))
    stages, names = first["stages"], list(first["settings"])
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / len(pooled)
    for i, (label, p) in enumerate(pooled.items()):
        n = p["trials"]
        rate = np.array([p["cumulative"][k] / n for k in stages])
        ci = np.array([p["cumulative_ci"][k] for k in stages]).T
        a.errorbar(range(len(stages)), 100 * rate, yerr=100 * np.abs(ci - rate), marker="o",
                   capsize=3, label=f"{label} (n={n})")  # fmt: skip
        sr = np.array([p["settings"][s]["sr"] if s in p["settings"] else math.nan for s in names])
        sci = np.array([p["settings"][s]["sr_ci"] if s in p["settings"] else (math.nan,) * 2
                        for s in names]).T  # fmt: skip
        x = np.arange(len(names)) + (i - (len(pooled) - 1) / 2) * width
        b.bar(x, 100 * sr, width, yerr=100 * np.abs(sci - sr), capsize=2, label=label)
    a.set_xticks(range(len(stages)), stages)
    a.set_ylabel("trials with stages 1..k done (%)")
    a.set_ylim(0, 100)
    a.set_title(f"{first['task']}: cumulative stages, Wilson 95%")
    a.legend(fontsize=8)
    b.set_xticks(range(len(names)), names)
    b.set_ylabel("SR (%)")
    b.set_ylim(0, 100)
    b.set_title("SR per setting")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="LABEL=PATH[,PATH ...]: results.json files or dirs")
    p.add_argument("--out", required=True, help="directory for compare.md/.json/.png")
    p.add_argument("--offline", nargs="*", default=[], help="offline_eval offline.json files")
    p.add_argument("--no-plot", action="store_true", help="skip compare.png")
    args = p.parse_args(argv)
    try:
        pooled = {}
        for spec in args.runs:
            label, sep, paths = spec.partition("=")
            if not sep or not label or not paths:
                raise CompareError(f"{spec!r}: not of the form LABEL=PATH[,PATH ...]")
            if label in pooled:
                raise CompareError(f"label {label!r} given twice")
            entries = [
                e for path in paths.split(",") for f in result_files(Path(path))
                for e in read_entries(f)
            ]  # fmt: skip
            pooled[label] = pool(entries, label)
        tasks = {v["task"] for v in pooled.values()}
        if len(tasks) > 1:
            raise CompareError(f"the labels are of several tasks: {sorted(tasks)}")
        offline = offline_figures([Path(f) for f in args.offline])
    except CompareError as e:
        print(f"compare_evals: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = table(pooled, offline)
    (out / "compare.md").write_text(md)
    (out / "compare.json").write_text(json.dumps(pooled, indent=1))
    if not args.no_plot:
        plot(pooled, out / "compare.png")
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
