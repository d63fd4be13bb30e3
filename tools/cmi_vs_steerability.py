r"""H2: does a checkpoint's CMI predict its steerability? CMI on one fixed state set vs evaluated score.

    .venv/bin/python tools/cmi_vs_steerability.py \
        --runs base=ckpt/base/policy:results/cmp1/base,ReSteer=ckpt/resteer/policy:results/cmp1/ReSteer,... \
        --states data/demos --out results/h2

Each run is LABEL=CHECKPOINT:EVAL_DIR (EVAL_DIR holds a tools/evaluate.py summary.json; all runs must
share one protocol). The state set is built once from --states (a demo directory of per-task
<task>/*.lcmlog.zst: the first --episodes-per-task logs of each task, concatenated into
<out>/states.lcmlog; or an existing log), and tools/cmi.py scores every checkpoint on exactly those
states (--steps, --samples; same seeds), so CMI differences come from the policies only. Writes
<out>/cmi_<label>/ (tools/cmi.py output, reused on re-runs), <out>/h2.json (config, per run: CMI,
steerability, k = 0 success; Pearson r over the runs) and <out>/cmi_vs_steerability.png; a markdown
table on stdout.
"""
from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import cli
import cmi
import lcmlog
from cli import UserError

FORMAT_VERSION = 1


@dataclass
class Args:
    runs: str = ""                 # LABEL=CHECKPOINT:EVAL_DIR,... (at least 3)
    states: str = "data/demos"     # demo directory (<task>/*.lcmlog.zst) or one .lcmlog[.zst] of episodes
    episodes_per_task: int = 2     # demo directory: the first this many logs of each task
    steps: str = "0:100:10"        # CMI states: switch steps of those episodes
    samples: int = 32              # CMI: chunks per instruction and state
    threads: int = 2               # torch threads for sampling
    out: str = "results/h2"        # output directory
    lcm_url: str = ""              # unused (no bus needed); accepted like every tool's

    def check(self) -> None:
        runs = parse_runs(self.runs)
        if len({r[0] for r in runs}) != len(runs):
            raise UserError(f"--runs: labels must differ, got {', '.join(r[0] for r in runs)}")
        for label, ckpt, ev in runs:
            cli.checkpoint(f"--runs {label}", str(ckpt))
            cli.in_file(f"--runs {label}", str(ev / "summary.json"))
        cli.in_path("--states", self.states)
        cli.positive("--episodes-per-task", self.episodes_per_task)
        cli.slice_steps("--steps", self.steps)
        cli.in_range("--samples", self.samples, 2, 4096)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.out_dir("--out", self.out)


def parse_runs(s: str) -> list[tuple[str, Path, Path]]:
    runs = []
    for item in filter(None, s.split(",")):
        label, sep, rest = item.partition("=")
        ckpt, sep2, ev = rest.rpartition(":")
        if not (sep and sep2 and label and ckpt and ev):
            raise UserError(f"--runs: want LABEL=CHECKPOINT:EVAL_DIR, got {item!r}")
        runs.append((label, Path(ckpt), Path(ev)))
    if len(runs) < 3:
        raise UserError(f"--runs: need at least 3 runs for a correlation, got {len(runs)}")
    return runs


def state_log(args: Args, out: Path) -> Path:
    src = Path(args.states)
    if src.is_file():
        return src
    if not src.is_dir():
        raise UserError(f"--states {src}: neither a log file nor a demo directory")
    dst = out / "states.lcmlog"
    if not dst.exists():
        events = []
        for task in sorted(p for p in src.iterdir() if p.is_dir()):
            for f in sorted(task.glob("*.lcmlog.zst"))[:args.episodes_per_task]:
                events += [(e.utime, e.channel, e.data) for e in lcmlog.read(str(f))]
        if not events:
            raise UserError(f"--states {src}: no <task>/*.lcmlog.zst logs")
        lcmlog.write(str(dst), events)
    return dst


def pearson(x, y):
    """Pearson r over the pairs where both are finite (None if < 3 pairs or no spread)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return None
    return float(np.corrcoef(x[ok], y[ok])[0, 1])


def scatter(rows: list[dict], r, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    for row in rows:
        ax.errorbar(row["cmi"], row["steerability"], yerr=row["steerability_se"], fmt="o", capsize=3)
        ax.annotate(row["label"], (row["cmi"], row["steerability"]), fontsize=7, xytext=(4, 4),
                    textcoords="offset points")
    ax.set_xlabel("mean normalized CMI I(A;L|s) on a fixed state set")
    ax.set_ylabel("steerability (j != i)")
    ax.set_title(f"H2: Pearson r = {r:.2f} over {len(rows)} checkpoints" if r is not None else "H2")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(args: Args) -> dict:
    runs = parse_runs(args.runs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    states = state_log(args, out)
    rows, protocol = [], None
    for label, ckpt, ev in runs:
        try:
            s = json.loads((ev / "summary.json").read_text())
        except (OSError, ValueError) as e:
            raise UserError(f"run {label}: cannot read {ev}/summary.json: {e}") from None
        p = {k: s["config"].get(k) for k in ("quick", "switch_steps", "repeats", "step_limit", "sources", "targets")}
        if protocol is None:
            protocol = p
        elif p != protocol:
            raise UserError(f"run {label}: its evaluation protocol {p} differs from the first run's {protocol}")
        d = out / f"cmi_{label}"
        if not (d / "cmi_summary.json").exists():
            print(f"cmi_vs_steerability: CMI of {label} ({ckpt})", file=sys.stderr)
            with contextlib.redirect_stdout(sys.stderr):   # stdout carries this tool's table only
                cmi.main(cmi.Args(log=str(states), checkpoint=str(ckpt), steps=args.steps, samples=args.samples,
                                  threads=args.threads, out=str(d), plots=False))
        c = json.loads((d / "cmi_summary.json").read_text())["overall"]["cmi_normalized"]
        score, se = s["steerability_score"], s["steerability_score_se"]
        k0 = s["score_by_switch_step"].get("0")
        rows.append({"label": label, "checkpoint": str(ckpt), "eval": str(ev), "cmi": c, "steerability": score,
                     "steerability_se": se, "k0_success": k0})
    r = pearson([x["cmi"] for x in rows], [x["steerability"] for x in rows])
    res = {"format_version": FORMAT_VERSION, "config": asdict(args), "protocol": protocol, "states": str(states),
           "runs": rows, "pearson_r": r}
    tmp = out / "h2.json.tmp"
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(out / "h2.json")
    scatter(rows, r, out / "cmi_vs_steerability.png")
    print("| checkpoint | CMI (normalized) | steerability (j != i) | k = 0 |\n|---|---|---|---|")
    for x in rows:
        k0 = "" if x["k0_success"] is None else f"{x['k0_success']:.3f}"
        print(f"| {x['label']} | {x['cmi']:.4f} | {x['steerability']:.3f} ± {x['steerability_se']:.3f} | {k0} |")
    print(f"\nPearson r (CMI vs steerability, {len(rows)} checkpoints): "
          + ("undefined" if r is None else f"{r:.3f}"))
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
