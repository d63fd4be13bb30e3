r"""Steerability scores from rollout records; heatmaps; side-by-side comparison.

    .venv/bin/python tools/steer_scores.py results/base/summary.json results/resteer/summary.json
    .venv/bin/python tools/steer_scores.py base=a/summary.json ReSteer=b/summary.json    # labelled columns

    .venv/bin/python tools/steer_scores.py base=a/summary.json X=b/summary.json --checkpoints ,ckpt/resteer_x \
        --plot curves.png    # [oracle] labels from the checkpoints; one figure of all score-by-k curves

As a command it compares summaries: a markdown table of steerability (j != i and
incl. j = i), per source task and per switch step, with standard errors and, per row, the
paired difference to the first summary over the (source, target, k) cells both have ± its SE
(from per_task success_rate, else the rollouts.jsonl next to summary.json). A policy whose
training data used an oracle (oracle_of: a scripted expert after the switch, simulator state)
is shown as "LABEL [oracle]" with a footnote. As a module it turns records {source, target, k, success} into summary.json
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


def plots(summary: dict, out_dir: str, label: str = "") -> list[str]:
    """Heatmap per source task (target x k), a grid of all, and the per-k curve; returns paths.
    label (e.g. "ReSteer-X [oracle]", see oracle_labels) goes into every title."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks, steps = summary["tasks"], summary["switch_steps"]
    mats = {}
    for name, t in summary["per_task"].items():
        mats[name] = np.array([[np.nan if t["success_rate"][tg][str(k)] is None else t["success_rate"][tg][str(k)]
                                for k in steps] for tg in tasks])
    paths = []

    if not label and summary_oracle(summary):
        label = "policy [oracle]"   # the summary names its checkpoint (provenance)
    who = f"{label}: " if label else ""
    box = "red box: target = source (j = i, no real switch)"

    def draw(ax, name, m, big=False):
        im = ax.imshow(m, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        fs = 8 if big else 7
        ax.set_title((f"{who}source task {name!r} (score j != i {summary['per_task'][name]['score']:.2f})\n"
                      f"success rate per (target task, switch step k); {box}") if big else
                     f"source: {name}\nscore {summary['per_task'][name]['score']:.2f}", fontsize=fs)
        ax.set_xticks(range(len(steps)), [str(k) for k in steps], fontsize=6 if big else 5)
        ax.set_yticks(range(len(tasks)), tasks, fontsize=6 if big else 5)
        ax.set_xlabel("switch step k", fontsize=fs)
        ax.set_ylabel("target task", fontsize=fs)
        i = tasks.index(name)  # the source's own row (j = i) boxed
        ax.add_patch(plt.Rectangle((-0.5, i - 0.5), len(steps), 1, fill=False, ec="red", lw=1))
        return im
    for name, m in mats.items():
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        im = draw(ax, name, m, big=True)
        fig.colorbar(im, ax=ax, label="success rate of the target task (0..1)")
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
    im = None
    for ax, (name, m) in zip(axes.ravel(), mats.items()):
        ax.axis("on")
        im = draw(ax, name, m)
    fig.suptitle(f"{who}success rate per (target task, switch step k), one panel per source task; "
                 f"{box}", fontsize=11)
    fig.tight_layout(rect=(0, 0, 0.93, 0.97))
    if im is not None:
        fig.colorbar(im, cax=fig.add_axes((0.945, 0.1, 0.012, 0.8)), label="success rate (0..1)")
    fig.savefig(f"{out_dir}/heatmap_grid.png", dpi=90)
    plt.close(fig)
    plot_curves([(label or "policy", summary, cell_rates(summary))], f"{out_dir}/score_by_switch_step.png",
                title=f"{who}steerability by switch step (mean over source/target pairs j != i, ± SE band)")
    return paths + [f"{out_dir}/heatmap_grid.png", f"{out_dir}/score_by_switch_step.png"]


# ---------------------------------------------------------------------------- per-cell rates, paired differences
def cell_rates(summary: dict, path: str | None = None) -> dict | None:
    """{(source, target, k): success rate} of a summary's (source, target, k) cells (task names, k as
    str), from its per_task success_rate tables, else from the rollouts.jsonl next to its file
    `path`; None if neither has them."""
    out = {}
    for src, t in summary.get("per_task", {}).items():
        for tg, by_k in (t.get("success_rate") or {}).items():
            for k, v in by_k.items():
                if v is not None:
                    out[(src, tg, str(k))] = float(v)
    if out:
        return out
    if path:
        import os
        rp = os.path.join(os.path.dirname(path) or ".", "rollouts.jsonl")
        tasks = summary.get("tasks") or []
        try:
            lines = open(rp).read().splitlines()
        except OSError:
            return None
        s: dict = {}
        for line in lines:
            try:
                r = json.loads(line)
                key = (tasks[r["source"]], tasks[r["target"]], str(r["k"]))
            except (ValueError, KeyError, IndexError, TypeError):
                continue
            n = s.setdefault(key, [0, 0])
            n[0] += bool(r.get("success"))
            n[1] += 1
        out = {key: a / b for key, (a, b) in s.items()}
    return out or None


def paired(a: dict, b: dict, keep=lambda key: True) -> tuple[float, float, int]:
    """Mean, standard error and count of the paired differences b - a over the cells both have
    (and keep(key) accepts): SE = std(diffs, ddof=1) / sqrt(n); nan SE below 2 cells."""
    d = np.array([b[key] - a[key] for key in a if key in b and keep(key)], float)
    if d.size == 0:
        return float("nan"), float("nan"), 0
    return float(d.mean()), (float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")), int(d.size)


def _curve(summary: dict, rates: dict | None) -> tuple[list, list, list]:
    """(k, mean, se) of the score by switch step (j != i): the SE over that k's cells, nan without cells."""
    ks, m, se = [], [], []
    for k, v in summary["score_by_switch_step"].items():
        if v is None:
            continue
        x = [r for (s, t, kk), r in (rates or {}).items() if kk == str(k) and s != t]
        mm, ss = mean_se(np.array(x)) if x else (v, float("nan"))
        ks.append(int(k))
        m.append(v)
        se.append(ss if x else float("nan"))
    return ks, m, se


def plot_curves(entries: list[tuple[str, dict, dict | None]], path: str, title: str = "",
                footnote: str = "") -> str:
    """One figure of every (label, summary, cell rates) entry's score by switch step (j != i), with
    ± SE error bars over the k's (source, target) cells; returns path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label, s, rates in entries:
        ks, m, se = _curve(s, rates)
        m, se = np.array(m, float), np.array(se, float)
        line, = ax.plot(ks, m, marker="o", label=f"{label} ({s['steerability_score']:.3f})")
        if np.isfinite(se).any():
            ax.fill_between(ks, m - np.nan_to_num(se), m + np.nan_to_num(se), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("switch step k (policy steps before the instruction changes)")
    ax.set_ylabel("success of the new task (j != i)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="policy (steerability, j != i)", title_fontsize=8)
    ax.set_title(title or "Steerability by switch step (mean over source/target pairs, ± SE band)", fontsize=9)
    if footnote:   # wrapped to the figure's width, the plot shrunk to make room
        import textwrap
        footnote = "\n".join(textwrap.fill(line, 115, subsequent_indent="    ") for line in footnote.splitlines())
        fig.text(0.01, 0.01, footnote, fontsize=7, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.025 * (footnote.count("\n") + 1) + 0.01 if footnote else 0, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- oracle-assisted training data
ORACLE_NOTE = {"scripted expert after the switch":
               "training data made with a scripted expert after the switch; not available on a robot",
               "simulator state":
               "training data made from simulator state (SteerGen bridges start from restored demo states); "
               "not available on a robot as is"}
# SRBC runs whose switch rollouts tools/expert.py (--answer switched) finished after the switch
# (docs/results.md, "Our extension": runs/xswitch*); their config says only --policy bus
EXPERT_RUNS = ("xswitch",)
# SteerGen sets: each bridge starts from a demo state restored in the simulator (SET_STATE)
STATE_RUNS = ("steergen",)


def dataset_oracle(path: str, meta: dict) -> str:
    """"" or why one training set used an oracle: collected with the scripted expert (an SRBC set
    whose collecting policy was the expert, the known expert-finished runs by name), an oracle its
    meta names, or simulator state (SteerGen bridges, by name or by the set's recorded source)."""
    srbc = meta.get("srbc") or {}
    if any(r in path for r in EXPERT_RUNS) or "expert" in str((srbc.get("config") or {}).get("policy", "")) \
            or srbc.get("oracle"):
        return "scripted expert after the switch"
    if meta.get("oracle"):
        return str(meta["oracle"])
    if any(r in path for r in STATE_RUNS) or (meta.get("options") or {}).get("source") == "steergen":
        return "simulator state"
    return ""


def oracle_of(checkpoint: str, _seen: set | None = None) -> str:
    """"" or why a checkpoint's training data used an oracle ("scripted expert after the switch",
    "simulator state"): its config.json's info (an explicit info.oracle / info.train.oracle, each
    training set's oracle as train_bc recorded it, else dataset_oracle of the set if the file is here),
    then the same for its init checkpoint, and so on; a scripted expert outranks simulator state."""
    from pathlib import Path
    seen = _seen if _seen is not None else set()
    p = Path(checkpoint)
    if not (p / "config.json").is_file() and (p / "policy" / "config.json").is_file():
        p = p / "policy"
    if str(p.resolve()) in seen:
        return ""
    seen.add(str(p.resolve()))
    try:
        info = json.loads((p / "config.json").read_text()).get("info", {})
    except (OSError, ValueError):
        return ""
    for o in (info.get("oracle"), (info.get("train") or {}).get("oracle")):
        if o:
            return o if isinstance(o, str) else "oracle"
    state = False                   # an expert in any training set outranks simulator state
    for d in info.get("datasets") or []:
        path = str(d.get("path", ""))   # recorded at training time (train_bc), else read from the set here
        o = d.get("oracle") or dataset_oracle(path, _dataset_meta(path) or {})
        if o == "simulator state":
            state = True
        elif o:
            return o
    if state:
        return "simulator state"
    init = (info.get("init") or {}).get("path") or (info.get("train") or {}).get("init")
    if init:
        for base in (Path(init), Path(__file__).resolve().parents[1] / init):
            if base.exists():
                return oracle_of(str(base), seen)
    return ""


_META_CACHE: dict = {}   # (resolved path, size, mtime) -> meta: a dataset is decompressed once per process


def _dataset_meta(path: str) -> dict | None:
    """meta.json of a dataset file if it is here (relative paths: to the cwd, then the repository)."""
    import zipfile
    from pathlib import Path
    for f in (Path(path), Path(__file__).resolve().parents[1] / path):
        if f.is_file():
            st = f.stat()
            key = (str(f.resolve()), st.st_size, st.st_mtime_ns)
            if key not in _META_CACHE:
                try:
                    import dataset
                    import zstandard
                    with open(f, "rb") as fh:
                        data = zstandard.ZstdDecompressor().stream_reader(fh).read()
                    with zipfile.ZipFile(__import__("io").BytesIO(data)) as zf:
                        _META_CACHE[key] = json.loads(zf.read(dataset.META))
                except Exception:   # noqa: BLE001 - an unreadable set says nothing
                    _META_CACHE[key] = None
            return _META_CACHE[key]
    return None


def checkpoint_of(summary: dict) -> str:
    """The checkpoint an evaluation summary names (its provenance or config), or ""."""
    for where in ((summary.get("provenance") or {}).get("policy"), summary.get("provenance"), summary.get("policy"),
                  summary.get("config")):
        if isinstance(where, dict):
            for key in ("checkpoint", "checkpoint_dir", "policy_checkpoint"):
                v = where.get(key)
                if isinstance(v, dict):
                    v = v.get("path") or v.get("dir")
                if isinstance(v, str) and v:
                    from eval_provenance import lift_of
                    return lift_of(v)[0]   # served with --lift-steps: the path without it
    return ""


def served_oracle(checkpoint: str, switched: str = "") -> str:
    """oracle_of what answered: the checkpoint, or the one that answered after a switch (serve_policy.py
    --switched-checkpoint; "" = none), whichever used an oracle ("" if neither)."""
    return (oracle_of(checkpoint) if checkpoint else "") or (oracle_of(switched) if switched else "")


def summary_oracle(summary: dict) -> str:
    """served_oracle of a summary's checkpoints, as found on this machine (summary_checkpoint; the
    switched one as named, as is or in the repository)."""
    from pathlib import Path
    from eval_provenance import switched_of
    switched = switched_of(((summary.get("provenance") or {}).get("policy") or {}).get("checkpoint", ""))[0]
    root = Path(__file__).resolve().parents[1]
    after = next((str(p) for p in ((Path(switched), root / switched) if switched else ()) if p.exists()), "")
    return served_oracle(summary_checkpoint(summary), after)


def summary_checkpoint(summary: dict) -> str:
    """The checkpoint a summary measured, as found on this machine: the one it names if that exists (as
    is or in the repository), else the committed one with the same weights (docs/results/index.json:
    results evaluated from a run directory name it, the index names its committed copy), else ""."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    ck = checkpoint_of(summary)
    for p in ((Path(ck), root / ck) if ck else ()):
        if p.exists():
            return str(p)
    sha = ((summary.get("provenance") or {}).get("policy") or {}).get("weights_sha256")
    if not sha:
        return ""
    import results_index   # imports this module
    from cli import UserError
    try:
        results = results_index.load()["results"]
    except (OSError, ValueError, UserError):
        results = []   # no readable index: no committed copy to name
    for r in results:
        if r.get("weights_sha256") == sha and r.get("checkpoint") and (root / r["checkpoint"]).exists():
            return str(root / r["checkpoint"])
    return ""


def oracle_labels(names: list[str], oracles: list[str]) -> tuple[list[str], list[str]]:
    """(labels with " [oracle]" where oracles[i], footnote lines one per distinct reason)."""
    labels = [n + (" [oracle]" if o else "") for n, o in zip(names, oracles)]
    notes = []
    for o in dict.fromkeys(o for o in oracles if o):
        notes.append(f"[oracle]: {ORACLE_NOTE.get(o, 'training data made with an oracle (' + o + '); not available on a robot')}")
    return labels, notes


@dataclass
class Args:
    summaries: list[str] = field(default_factory=list)  # [LABEL=]summary.json files to compare (first = baseline)
    plot: str = ""          # also draw every summary's score-by-switch-step curve into this PNG
    checkpoints: str = ""   # comma list, one per summary ("" entries: the one the summary names): oracle labels

    def check(self) -> None:
        import cli
        if not self.summaries:
            raise cli.UserError("give one or more summary.json files")
        for p in self.summaries:
            cli.in_file("summary", labelled(p)[1])
        if self.plot:
            cli.out_file("--plot", self.plot)
        if self.checkpoints and len(self.checkpoints.split(",")) != len(self.summaries):
            raise cli.UserError(f"--checkpoints: {len(self.checkpoints.split(','))} for {len(self.summaries)} summaries")


def load_summary(path: str) -> dict:
    """An evaluation summary.json, or a UserError saying why not."""
    from cli import UserError
    try:
        s = json.loads(open(path).read())
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read {path}: {e}") from None
    if s.get("format") != "resteer-eval-summary":
        raise UserError(f"{path} is not an evaluation summary")
    return s


def labelled(p: str) -> tuple[str, str]:
    """(label, path) of a [LABEL=]summary.json argument; no label: the summary's directory name."""
    label, eq, rest = p.partition("=")
    if eq and "/" not in label:
        return label, rest
    return (p.rsplit("/", 2)[-2] if "/" in p else p), p


def compare(summaries: list[dict], names: list[str], rates: list | None = None,
            oracles: list[str] | None = None) -> str:
    """Markdown table of the summaries side by side; Δ columns: the paired difference to the first
    over the (source, target, k) cells both have, "+0.136 ± 0.018" (SE of the paired per-cell
    differences). rates: each summary's cell_rates (default: from its per_task tables); a pair
    without cells shows the difference of the scores without ±, said once under the table.
    oracles: each one's oracle_of reason ("" = none): "LABEL [oracle]" and a footnote."""
    f = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"  # noqa: E731
    base = summaries[0]
    rates = list(rates) if rates is not None else [cell_rates(s) for s in summaries]
    labels, notes = oracle_labels(names, list(oracles or [""] * len(names)))
    cols = ["metric", *labels, *(f"Δ {n}" for n in labels[1:])]
    lines = ["| " + " | ".join(cols) + " |", "|---" * len(cols) + "|"]
    no_cells = [n for n, r in zip(names, rates) if not r]

    def row(label, get, se=None, keep=None):
        vals = [get(s) for s in summaries]
        cell = [f"{f(v)}" + (f" ± {f(se(s))}" if se else "") for v, s in zip(vals, summaries)]
        d = []
        for v, r in zip(vals[1:], rates[1:]):
            if keep is not None and rates[0] and r:
                m, e, n = paired(rates[0], r, keep)
                d.append("-" if n == 0 else f"{m:+.3f}" + (f" ± {e:.3f}" if not math.isnan(e) else ""))
            else:
                d.append(f"{v - vals[0]:+.3f}" if v is not None and vals[0] is not None else "-")
        lines.append("| " + " | ".join([label, *cell, *d]) + " |")
    row("steerability (j != i)", lambda s: s["steerability_score"], lambda s: s["steerability_score_se"],
        lambda c: c[0] != c[1])
    row("incl. j = i", lambda s: s["score_incl_same_task"], lambda s: s["score_incl_same_task_se"],
        lambda c: True)
    k0 = str(base["switch_steps"][0]) if base.get("switch_steps") else "0"
    row("single-task success", lambda s: s["single_task_success"], None,
        (lambda c: c[0] == c[1] and c[2] == "0") if k0 == "0" else None)
    for t in base["per_task"]:
        row(f"source: {t}", lambda s, t=t: s["per_task"].get(t, {}).get("score"), None,
            lambda c, t=t: c[0] == t and c[1] != t)
    for k in base["score_by_switch_step"]:
        row(f"k = {k}", lambda s, k=k: s["score_by_switch_step"].get(k), None,
            lambda c, k=k: c[2] == str(k) and c[0] != c[1])
    if len(summaries) > 1:
        lines.append("")
        if no_cells:
            lines.append(f"Δ: differences of the scores, without ± for {', '.join(no_cells)} (no per-cell rates: "
                         "neither per_task success_rate in the summary nor a rollouts.jsonl next to it)")
        if len(no_cells) < len(names):
            lines.append("Δ: mean paired difference to the first over the (source, target, k) cells both have ± "
                         "its standard error (std of the per-cell differences / sqrt(cells))")
    lines += notes
    return "\n".join(lines)


def main(args: Args) -> int:
    from cli import UserError
    if not args.summaries:
        raise UserError("give one or more summary.json files")
    loaded, names, rates, oracles = [], [], [], []
    ckpts = args.checkpoints.split(",") if args.checkpoints else [""] * len(args.summaries)
    for p, ck in zip(args.summaries, ckpts):
        label, p = labelled(p)
        names.append(label)
        s = load_summary(p)
        loaded.append(s)
        rates.append(cell_rates(s, p))
        oracles.append(oracle_of(ck) if ck else summary_oracle(s))
    print(compare(loaded, names, rates, oracles))
    if args.plot:
        labels, notes = oracle_labels(names, oracles)
        plot_curves(list(zip(labels, loaded, rates)), args.plot, footnote="\n".join(notes))
        print(f"steer_scores: wrote {args.plot}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    import argparse

    import cli
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)   # one-line errors
    p.add_argument("summaries", nargs="+", help="[LABEL=]summary.json files; the first is the baseline")
    p.add_argument("--plot", default="", help="also write the overlay of the score-by-switch-step curves here (PNG; default: '' = no plot)")
    p.add_argument("--checkpoints", default="", help="comma list of each summary's policy checkpoint (for the "
                   "[oracle] labels; empty entries: the checkpoint the summary names, if any; default: '' = all empty)")
    a = p.parse_args()
    args = cli.check_args(Args(a.summaries, a.plot, a.checkpoints))
    try:
        sys.exit(main(args))
    except cli.UserError as e:
        cli.fail(e, 1)
