"""Steerability scores from rollout records; heatmaps; side-by-side comparison.

    .venv/bin/python tools/steer_scores.py results/base/summary.json results/resteer/summary.json
    .venv/bin/python tools/steer_scores.py base=a/summary.json ReSteer=b/summary.json    # labelled columns

As a command it compares summaries: a markdown table of steerability (j != i and
incl. j = i), per source task and per switch step, with differences and standard
errors. As a module it turns records {source, target, k, success} into summary.json
(tools/evaluate.py) and draws the paper-style heatmaps (target x switch step).
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field

import numpy as np

FORMAT_VERSION = 1


def cells(records: list[dict], n_tasks: int, steps: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(successes, counts) arrays [source][target][k index]."""
    kidx = {k: n for n, k in enumerate(steps)}
    s = np.zeros((n_tasks, n_tasks, len(steps)))
    c = np.zeros_like(s)
    for r in records:
        i, j, k = r["source"], r["target"], kidx[r["k"]]
        s[i, j, k] += bool(r["success"])
        c[i, j, k] += 1
    return s, c


def mean_se(x: np.ndarray) -> tuple[float, float]:
    """Mean and its standard error over the given cell rates (nan if empty)."""
    x = np.asarray(x, float).ravel()
    x = x[~np.isnan(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0


def summarize(records: list[dict], tasks: list[str], steps: list[int], config: dict) -> dict:
    """The summary of an evaluation: scores are means over (source, target, k) cells."""
    n = len(tasks)
    s, c = cells(records, n, steps)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = s / c                               # nan where a cell has no rollouts
    cross = ~np.eye(n, dtype=bool)[:, :, None].repeat(len(steps), 2)
    score, score_se = mean_se(rate[cross])
    incl, incl_se = mean_se(rate)
    by_k = {str(k): mean_se(rate[:, :, m][~np.eye(n, dtype=bool)])[0] for m, k in enumerate(steps)}
    per_task = {}
    for i, name in enumerate(tasks):
        if c[i].sum() == 0:   # source not evaluated
            continue
        off = [j for j in range(n) if j != i]
        per_task[name] = {
            "score": mean_se(rate[i, off])[0], "score_incl_same_task": mean_se(rate[i])[0],
            "single_task_success": mean_se(rate[i, i, :1])[0] if steps and steps[0] == 0 else None,
            "success_rate": {tasks[j]: {str(k): (None if np.isnan(rate[i, j, m]) else float(rate[i, j, m]))
                                        for m, k in enumerate(steps)} for j in range(n)},
            "rollouts": int(c[i].sum())}
    single = [rate[j, j, 0] for j in range(n)] if steps and steps[0] == 0 else []
    return {"format": "resteer-eval-summary", "format_version": FORMAT_VERSION,
            "steerability_score": score, "steerability_score_se": score_se,
            "score_incl_same_task": incl, "score_incl_same_task_se": incl_se,
            "single_task_success": mean_se(np.array(single))[0] if single else None,
            "score_by_switch_step": by_k, "per_task": per_task, "tasks": tasks, "switch_steps": steps,
            "num_rollouts": int(c.sum()), "num_cells": int((c > 0).sum()), "config": config}


def markdown(summary: dict) -> str:
    f = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"  # noqa: E731
    lines = [f"steerability (j != i): {f(summary['steerability_score'])} ± {f(summary['steerability_score_se'])}"
             f"   incl. j = i: {f(summary['score_incl_same_task'])}   single-task: "
             f"{f(summary['single_task_success'])}   rollouts: {summary['num_rollouts']}", "",
             "| source task | score (j != i) | incl. j = i | single-task |", "|---|---|---|---|"]
    for name, t in summary["per_task"].items():
        lines.append(f"| {name} | {f(t['score'])} | {f(t['score_incl_same_task'])} | {f(t['single_task_success'])} |")
    lines += ["", "| switch step k | " + " | ".join(summary["score_by_switch_step"]) + " |",
              "|---|" + "---|" * len(summary["score_by_switch_step"]),
              "| score (j != i) | " + " | ".join(f(v) for v in summary["score_by_switch_step"].values()) + " |"]
    return "\n".join(lines)


def plots(summary: dict, out_dir: str) -> list[str]:
    """Heatmap per source task (target x k), a grid of all, and the per-k curve; returns paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks, steps = summary["tasks"], summary["switch_steps"]
    mats = {}
    for name, t in summary["per_task"].items():
        mats[name] = np.array([[np.nan if t["success_rate"][tg][str(k)] is None else t["success_rate"][tg][str(k)]
                                for k in steps] for tg in tasks])
    paths = []

    def draw(ax, name, m):
        ax.imshow(m, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_title(f"{name}\nscore {summary['per_task'][name]['score']:.2f}", fontsize=8)
        ax.set_xticks(range(len(steps)), [str(k) for k in steps], fontsize=5)
        ax.set_yticks(range(len(tasks)), tasks, fontsize=5)
        i = tasks.index(name)  # the source's own row (j = i) boxed
        ax.add_patch(plt.Rectangle((-0.5, i - 0.5), len(steps), 1, fill=False, ec="red", lw=1))
    for name, m in mats.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        draw(ax, name, m)
        ax.set_xlabel("switch step k")
        fig.tight_layout()
        p = f"{out_dir}/heatmap_{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    cols = 5
    rows = math.ceil(len(mats) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, m) in zip(axes.ravel(), mats.items()):
        ax.axis("on")
        draw(ax, name, m)
    fig.tight_layout()
    fig.savefig(f"{out_dir}/heatmap_grid.png", dpi=90)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(steps, [summary["score_by_switch_step"][str(k)] for k in steps], marker="o")
    ax.set_xlabel("switch step k")
    ax.set_ylabel("success of the new task (j != i)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(f"{out_dir}/score_by_switch_step.png", dpi=110)
    plt.close(fig)
    return paths + [f"{out_dir}/heatmap_grid.png", f"{out_dir}/score_by_switch_step.png"]


@dataclass
class Args:
    summaries: list[str] = field(default_factory=list)  # [LABEL=]summary.json files to compare (first = baseline)

    def check(self) -> None:
        import cli
        if not self.summaries:
            raise cli.UserError("give one or more summary.json files")
        for p in self.summaries:
            cli.in_file("summary", labelled(p)[1])


def labelled(p: str) -> tuple[str, str]:
    """(label, path) of a [LABEL=]summary.json argument; no label: the summary's directory name."""
    label, eq, rest = p.partition("=")
    if eq and "/" not in label:
        return label, rest
    return (p.rsplit("/", 2)[-2] if "/" in p else p), p


def compare(summaries: list[dict], names: list[str]) -> str:
    f = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"  # noqa: E731
    base = summaries[0]
    cols = ["metric", *names, *(f"Δ {n}" for n in names[1:])]
    lines = ["| " + " | ".join(cols) + " |", "|---" * len(cols) + "|"]

    def row(label, get, se=None):
        vals = [get(s) for s in summaries]
        cell = [f"{f(v)}" + (f" ± {f(se(s))}" if se else "") for v, s in zip(vals, summaries)]
        d = [f"{v - vals[0]:+.3f}" if v is not None and vals[0] is not None else "-" for v in vals[1:]]
        lines.append("| " + " | ".join([label, *cell, *d]) + " |")
    row("steerability (j != i)", lambda s: s["steerability_score"], lambda s: s["steerability_score_se"])
    row("incl. j = i", lambda s: s["score_incl_same_task"], lambda s: s["score_incl_same_task_se"])
    row("single-task success", lambda s: s["single_task_success"])
    for t in base["per_task"]:
        row(f"source: {t}", lambda s, t=t: s["per_task"][t]["score"])
    for k in base["score_by_switch_step"]:
        row(f"k = {k}", lambda s, k=k: s["score_by_switch_step"].get(k))
    return "\n".join(lines)


def main(args: Args) -> int:
    from cli import UserError
    if not args.summaries:
        raise UserError("give one or more summary.json files")
    loaded, names = [], []
    for p in args.summaries:
        label, p = labelled(p)
        names.append(label)
        try:
            s = json.loads(open(p).read())
        except (OSError, ValueError) as e:
            raise UserError(f"cannot read {p}: {e}") from None
        if s.get("format") != "resteer-eval-summary":
            raise UserError(f"{p} is not an evaluation summary")
        loaded.append(s)
    print(compare(loaded, names))
    return 0


if __name__ == "__main__":
    import argparse

    import cli
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)   # one-line errors
    p.add_argument("summaries", nargs="+", help="[LABEL=]summary.json files; the first is the baseline")
    args = cli.check_args(Args(p.parse_args().summaries))
    try:
        sys.exit(main(args))
    except cli.UserError as e:
        cli.fail(e, 1)
