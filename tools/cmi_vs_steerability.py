r"""H2: does a checkpoint's CMI predict its steerability? CMI on one fixed state set vs evaluated score.

    .venv/bin/python tools/cmi_vs_steerability.py \
        --runs base=ckpt/base/policy:results/cmp1/base,ReSteer=ckpt/resteer/policy:results/cmp1/ReSteer,... \
        --states data/demos --out results/h2

Each run is LABEL=CHECKPOINT:EVAL_DIR (EVAL_DIR holds a tools/evaluate.py summary.json; all runs must
share one protocol). The state set is built once from --states (a demo directory of per-task
<task>/*.lcmlog.zst: the first --episodes-per-task logs of each task, concatenated into
<out>/states.lcmlog; or an existing log), and tools/cmi.py scores every checkpoint on exactly those
states (--steps, --samples, --noise-scale; same seeds), so CMI differences come from the policies
only. Three CMI variants per run: raw I(A;L|s) (nats), ÷ log L (`cmi`, the scatter's x) and ÷ H(A|s)
(the paper's normalisation; mean over the states where H(A|s) > 0). For each: Pearson r over the runs,
its 95 % percentile bootstrap interval (--bootstrap resamples of the runs with replacement, --seed;
resamples without spread in x or y skipped and counted) and Spearman rho. Writes <out>/cmi_<label>/
(tools/cmi.py output, reused on re-runs when its config matches), <out>/h2.json (config, per run: the
CMI variants, steerability, k = 0 success; per variant r, CI, rho, n) and <out>/cmi_vs_steerability.png;
markdown tables on stdout. Rollouts run at tools/serve_policy.py --noise-scale 0.5: give
--noise-scale 0.5 to measure CMI at the rollouts' noise.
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
VARIANTS = {"cmi": ("cmi_raw", "raw I(A;L|s), nats"), "cmi_normalized": ("cmi", "÷ log L"),
            "cmi_normalized_entropy": ("cmi_normalized_entropy", "÷ H(A|s)")}   # summary key: (row key, name)
REUSE_KEYS = ("checkpoint", "steps", "samples", "noise_scale", "log")    # a cmi_<label>/ is reused if these match


@dataclass
class Args:
    runs: str = ""                 # LABEL=CHECKPOINT:EVAL_DIR,... (at least 3)
    states: str = "data/demos"     # demo directory (<task>/*.lcmlog.zst) or one .lcmlog[.zst] of episodes
    episodes_per_task: int = 2     # demo directory: the first this many logs of each task
    steps: str = "0:100:10"        # CMI states: switch steps of those episodes
    samples: int = 32              # CMI: chunks per instruction and state
    noise_scale: float = 1.0       # CMI: scale of the flow's initial noise (rollouts: serve_policy.py default 0.5)
    bootstrap: int = 2000          # bootstrap resamples of the runs for the 95-percent interval of Pearson r (0 = off)
    seed: int = 0                  # seed of the bootstrap resampling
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
        cli.nonneg("--noise-scale", self.noise_scale)
        cli.in_range("--bootstrap", self.bootstrap, 0, 10**6)
        cli.nonneg("--seed", self.seed)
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


def ranks(x) -> np.ndarray:
    """Ranks 0..n-1 of x, ties sharing their mean rank."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    for v in np.unique(x):
        tie = x == v
        r[tie] = r[tie].mean()
    return r


def spearman(x, y):
    """Spearman rho (Pearson r of the ranks) over the finite pairs (None like pearson)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    return pearson(ranks(x[ok]), ranks(y[ok])) if ok.sum() >= 3 else None


def bootstrap_r(x, y, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """Percentile bootstrap interval of Pearson r: resample the finite (x, y) pairs with replacement
    n_boot times; a resample with no spread in x or in y (r undefined) is skipped and counted."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    res = {"resamples": int(n_boot), "seed": int(seed), "level": level, "skipped_zero_variance": 0, "ci": None}
    if n_boot <= 0 or len(x) < 3:
        return res
    idx = np.random.default_rng(seed).integers(0, len(x), size=(n_boot, len(x)))
    xs, ys = x[idx], y[idx]
    # "no spread": every drawn value the same (by index: float round-off cannot fake a spread)
    flat = (xs == xs[:, :1]).all(axis=1) | (ys == ys[:, :1]).all(axis=1)
    xs, ys = xs - xs.mean(axis=1, keepdims=True), ys - ys.mean(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (xs * ys).sum(axis=1) / np.sqrt((xs * xs).sum(axis=1) * (ys * ys).sum(axis=1))
    good = ~flat & np.isfinite(r)
    r = np.clip(r[good], -1.0, 1.0)
    res["skipped_zero_variance"] = int(n_boot - good.sum())
    if r.size:
        a = (1 - level) / 2
        res["ci"] = [float(np.quantile(r, a)), float(np.quantile(r, 1 - a))]
    return res


def correlations(rows: list[dict], n_boot: int, seed: int) -> dict:
    """Per CMI variant: Pearson r, its bootstrap interval, Spearman rho and n (finite pairs)."""
    y = [x["steerability"] for x in rows]
    out = {}
    for key, (col, name) in VARIANTS.items():
        x = [np.nan if v[col] is None else v[col] for v in rows]
        n = int(np.sum(np.isfinite(np.asarray(x, float)) & np.isfinite(np.asarray(y, float))))
        b = bootstrap_r(x, y, n_boot, seed)
        out[key] = {"name": name, "row_key": col, "n": n, "pearson_r": pearson(x, y), "ci95": b.pop("ci"),
                    "spearman_rho": spearman(x, y), "bootstrap": b}
    return out


def reusable(d: Path, want: dict) -> bool:
    """d holds a tools/cmi.py output made with the same checkpoint, states, steps, samples, noise."""
    try:
        c = json.loads((d / "cmi_summary.json").read_text())
    except (OSError, ValueError):
        return False
    cfg = dict({"noise_scale": 1.0}, **c.get("config", {}))     # outputs older than --noise-scale: 1
    return "cmi_normalized_entropy" in c.get("overall", {}) and all(cfg.get(k) == want[k] for k in REUSE_KEYS)


def scatter(rows: list[dict], r, path: Path, ci=None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    for row in rows:
        ax.errorbar(row["cmi"], row["steerability"], yerr=row["steerability_se"], fmt="o", capsize=3)
        ax.annotate(row["label"], (row["cmi"], row["steerability"]), fontsize=7, xytext=(4, 4),
                    textcoords="offset points")
    ax.set_xlabel("mean CMI I(A;L|s) / log L on a fixed state set")
    ax.set_ylabel("steerability (j != i)")
    ci_s = f", 95 % CI [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""
    ax.set_title(f"H2: Pearson r = {r:.2f}{ci_s} over {len(rows)} checkpoints" if r is not None else "H2",
                 fontsize=9)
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
        ca = cmi.Args(log=str(states), checkpoint=str(ckpt), steps=args.steps, samples=args.samples,
                      noise_scale=args.noise_scale, threads=args.threads, out=str(d), plots=False)
        if not reusable(d, asdict(ca)):
            print(f"cmi_vs_steerability: CMI of {label} ({ckpt}, noise scale {args.noise_scale})", file=sys.stderr)
            with contextlib.redirect_stdout(sys.stderr):   # stdout carries this tool's table only
                cmi.main(ca)
        ov = json.loads((d / "cmi_summary.json").read_text())["overall"]
        score, se = s["steerability_score"], s["steerability_score_se"]
        k0 = s["score_by_switch_step"].get("0")
        rows.append({"label": label, "checkpoint": str(ckpt), "eval": str(ev), "cmi": ov["cmi_normalized"],
                     "cmi_raw": ov["cmi"], "cmi_normalized_entropy": ov["cmi_normalized_entropy"],
                     "cmi_normalized_entropy_undefined": ov["cmi_normalized_entropy_undefined"],
                     "states": ov["states"], "steerability": score, "steerability_se": se, "k0_success": k0})
    r = pearson([x["cmi"] for x in rows], [x["steerability"] for x in rows])
    corr = correlations(rows, args.bootstrap, args.seed)
    res = {"format_version": FORMAT_VERSION, "config": asdict(args), "protocol": protocol, "states": str(states),
           "runs": rows, "pearson_r": r, "correlations": corr}
    tmp = out / "h2.json.tmp"
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(out / "h2.json")
    scatter(rows, r, out / "cmi_vs_steerability.png", corr["cmi_normalized"]["ci95"])
    f = lambda v, p=4: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    print("| checkpoint | CMI (nats) | CMI ÷ log L | CMI ÷ H(A|s) | steerability (j != i) | k = 0 |\n"
          "|---|---|---|---|---|---|")
    for x in rows:
        k0 = "" if x["k0_success"] is None else f"{x['k0_success']:.3f}"
        und = f" ({x['cmi_normalized_entropy_undefined']} of {x['states']} undef.)" \
            if x["cmi_normalized_entropy_undefined"] else ""
        print(f"| {x['label']} | {f(x['cmi_raw'])} | {f(x['cmi'])} | {f(x['cmi_normalized_entropy'])}{und} | "
              f"{x['steerability']:.3f} ± {x['steerability_se']:.3f} | {k0} |")
    print(f"\n| CMI variant | Pearson r | 95 % CI (bootstrap, {args.bootstrap}) | Spearman rho | n |\n"
          "|---|---|---|---|---|")
    for v in corr.values():
        b = v["bootstrap"]
        ci = "-" if v["ci95"] is None else f"[{v['ci95'][0]:.3f}, {v['ci95'][1]:.3f}]" + \
            (f" ({b['skipped_zero_variance']} skipped)" if b["skipped_zero_variance"] else "")
        print(f"| {v['name']} | {f(v['pearson_r'], 3)} | {ci} | {f(v['spearman_rho'], 3)} | {v['n']} |")
    print(f"\nPearson r (CMI vs steerability, {len(rows)} checkpoints): "
          + ("undefined" if r is None else f"{r:.3f}"))
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
