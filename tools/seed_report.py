r"""Results over training seeds: steerability mean ± SE over seeds and paired differences to a reference.

    .venv/bin/python tools/seed_report.py base=runs/s0/base,runs/s1/base,runs/s2/base X=runs/s0/x,runs/s1/x,runs/s2/x
    .venv/bin/python tools/seed_report.py base=a0,a1,a2 X=b0,b1,b2 --single "base=sa0,sa1,sa2 X=sb0,sb1,sb2" \
        --out seeds.json    # each a summary.json or its directory; --single: tools/evaluate.py --single-task ones

Each group LABEL=SUMMARY,SUMMARY,... is one method: one tools/evaluate.py summary.json (or its
directory) per training seed, in the same seed order in every group (the i-th summary of each group
is training seed i); the first group is the reference. A claim "B beats A by 0.05" wants >= 3
seeds. Per method, a markdown table row on stdout: seeds; steerability (j != i) mean over seeds ±
SE over seeds (std ddof=1 / sqrt(seeds)) and the per-seed values; the paired difference to the
reference (a) over seeds: mean of (score_s - reference_s) ± its SE over seeds, and (b) over cells:
per (source, target, k) cell with j != i that every summary of both has, the method's mean over
seeds minus the reference's, mean ± SE over those cells (the paired SE); single-task success (j =
i, k = 0) mean over seeds (from the --single summaries, tools/evaluate.py --single-task, if given,
else the grid's own j = i, k = 0 cells) and the weakest task's mean over seeds; "LABEL [oracle]"
when a seed's checkpoint (its summary's provenance) was trained with an oracle (steer_scores.oracle_of).
Refused: groups of different lengths, summaries of other protocols, grids, evaluation seeds, layout
purposes or noise scales, a summary without provenance, one checkpoint (weights sha256) twice in a group.
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import steer_scores
from eval_provenance import lift_of, switched_of
from cli import UserError

FORMAT, FORMAT_VERSION = "resteer-seed-report", 1


@dataclass
class Args:
    groups: tuple = field(default=(), metadata={"nargs": "+"})  # LABEL=SUMMARY,... per method, a seed each; 1st = reference
    single: str = ""   # single-task LABEL=SUMMARY,... groups, split by spaces or ';' ('' = the grids' j = i, k = 0 cells)
    out: str = ""      # also write the numbers as JSON here (format_version, the resolved args)

    def check(self) -> None:
        import cli
        for label, paths in parse_groups(self.groups, "group") + parse_groups(split_single(self.single), "--single"):
            for p in paths:
                cli.in_file(f"{label}", p)
        if self.out:
            cli.out_file("--out", self.out)


def split_single(s: str) -> list[str]:
    return s.replace(";", " ").split()


def parse_groups(groups, what: str) -> list[tuple[str, list[str]]]:
    """[(label, [summary.json paths])] of LABEL=SUMMARY,... arguments (a directory means its summary.json)."""
    out = []
    for g in groups:
        label, eq, rest = g.partition("=")
        paths = [p for p in rest.split(",") if p]
        if not eq or not label or not paths:
            raise UserError(f"{what} {g!r}: want LABEL=SUMMARY,SUMMARY,... (one summary.json per training seed)")
        if label in [lb for lb, _ in out]:
            raise UserError(f"{what}: label {label!r} given twice")
        out.append((label, [str(Path(p) / "summary.json") if Path(p).is_dir() else p for p in paths]))
    return out


# ---------------------------------------------------------------------------- loading and checks
@dataclass
class Run:
    """One evaluated checkpoint (one training seed of a method)."""
    path: str
    summary: dict
    rates: dict      # steer_scores.cell_rates: {(source, target, k): rate}
    sha: str         # the policy weights' sha256 (provenance)
    checkpoint: str
    oracle: str      # steer_scores.oracle_of reason, "" = none
    lift: int = 0    # serve_policy.py --lift-steps it was served with (0 = none)
    switched: str = ""   # sha256 of serve_policy.py --switched-checkpoint ("" = none)


def load_run(path: str) -> Run:
    s = steer_scores.load_summary(path)
    pol = (s.get("provenance") or {}).get("policy") or {}
    if not pol.get("weights_sha256"):
        raise UserError(f"{path} has no provenance (policy weights sha256): cannot tell which checkpoint it measured")
    return Run(path, s, steer_scores.cell_rates(s, path) or {}, pol["weights_sha256"], steer_scores.checkpoint_of(s),
               steer_scores.summary_oracle(s), lift_of(pol.get("checkpoint", ""))[1],
               switched_of(pol.get("checkpoint", ""))[1])


def protocol_of(s: dict) -> dict:
    """What must agree between summaries to compare them: protocol, grid, eval seed, layout purpose, noise."""
    prov, c = s.get("provenance") or {}, s.get("config") or {}
    return {"protocol": prov.get("protocol", "custom"),
            "grid": {"tasks": s.get("tasks"), "switch_steps": s.get("switch_steps"), "single_task": c.get("single_task"),
                     "sources": c.get("sources"), "targets": c.get("targets"), "cells": c.get("cells"),
                     "step_limit": c.get("step_limit"), "repeats": c.get("repeats")},
            "eval seed": prov.get("seed"), "layout purpose": c.get("layout_purpose", "eval"),
            "noise scale": (prov.get("policy") or {}).get("noise_scale")}


def check_compatible(runs: list[Run]) -> dict:
    """The shared protocol_of of runs, or a UserError naming the first difference."""
    first = protocol_of(runs[0].summary)
    for r in runs[1:]:
        p = protocol_of(r.summary)
        for key, v in first.items():
            if p[key] != v:
                what = (f"{key} ({v} vs {p[key]})" if key != "grid" else
                        "grid (" + ", ".join(f"{k}" for k in v if v[k] != p[key][k]) + ")")
                raise UserError(f"{runs[0].path} and {r.path} differ in {what}: compare summaries of one protocol")
    return first


def check_distinct(label: str, runs: list[Run]) -> None:
    seen: dict = {}
    for r in runs:   # served with --switched-checkpoint: the pair of weights
        if (r.sha, r.switched) in seen:
            raise UserError(f"{label}: {seen[r.sha, r.switched]} and {r.path} measured the same weights "
                            f"({r.sha[:12]}{' + ' + r.switched[:12] if r.switched else ''}): not two training seeds")
        seen[r.sha, r.switched] = r.path


# ---------------------------------------------------------------------------- numbers
# Student t 0.975 quantiles by degrees of freedom (more than 30: the normal 1.96)
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def ci95(mean: float, se: float, n: int) -> list | None:
    """The 95 % interval mean ± t(0.975, n - 1) x se (None below 2 values)."""
    if n < 2 or not (math.isfinite(mean) and math.isfinite(se)):
        return None
    t = T975[n - 2] if n - 1 <= len(T975) else 1.96
    return [mean - t * se, mean + t * se]


def over(values) -> dict:
    """{per_seed, mean, se, n}: mean and SE (std ddof=1 / sqrt(n); nan below 2) of the finite values."""
    x = np.asarray(values, float)
    f = x[np.isfinite(x)]
    mean = float(f.mean()) if f.size else math.nan
    se = float(f.std(ddof=1) / math.sqrt(f.size)) if f.size > 1 else math.nan
    return {"per_seed": [float(v) for v in x], "mean": mean, "se": se, "n": int(f.size)}


def score(r: Run) -> float:
    """A run's steerability (j != i); nan without j != i cells."""
    v = r.summary.get("steerability_score")
    return math.nan if v is None else float(v)


def cross(key) -> bool:
    return key[0] != key[1]


def single_task(runs: list[Run]) -> dict | None:
    """Single-task success (the j = i, k = 0 cells) over seeds and the weakest task's mean over seeds."""
    per = [{s: v for (s, t, k), v in r.rates.items() if s == t and k == "0"} for r in runs]
    if not all(per):
        return None
    out = over([np.mean(list(p.values())) for p in per])
    tasks = [t for t in per[0] if all(t in p for p in per)]
    means = {t: float(np.mean([p[t] for p in per])) for t in tasks}
    weakest = min(means, key=means.get) if means else None
    out["weakest"] = {"task": weakest, "mean": means[weakest]} if weakest else None
    return out


def method_stats(runs: list[Run], single: list[Run] | None = None) -> dict:
    oracles = [r.oracle for r in runs]
    return {"seeds": len(runs), "summaries": [r.path for r in runs], "weights_sha256": [r.sha for r in runs],
            "checkpoints": [r.checkpoint for r in runs],
            **({"switched_sha256": [r.switched for r in runs]} if any(r.switched for r in runs) else {}),
            "steerability": over([score(r) for r in runs]),
            "single_task": single_task(single or runs), "single_task_from": "single" if single else "grid",
            "oracle": next((o for o in oracles if o), ""), "oracle_per_seed": oracles,
            "oracle_agrees": len(set(oracles)) == 1}


def delta(ref: list[Run], runs: list[Run]) -> dict:
    """Paired differences runs - ref: over seeds (needs as many seeds) and over the j != i cells every run has."""
    d: dict = {"over_seeds": None}
    if len(ref) == len(runs):
        a, b = (np.array([score(r) for r in g], float) for g in (ref, runs))
        d["over_seeds"] = over(b - a)
        d["over_seeds"]["ci95"] = ci95(d["over_seeds"]["mean"], d["over_seeds"]["se"], d["over_seeds"]["n"])
    keys = set.intersection(*(set(k for k in r.rates if cross(k)) for r in ref + runs)) if ref + runs else set()
    mean = lambda g: {k: float(np.mean([r.rates[k] for r in g])) for k in keys}  # noqa: E731
    m, se, n = steer_scores.paired(mean(ref), mean(runs))
    d["over_cells"] = {"mean": m, "se": se, "cells": n, "ci95": ci95(m, se, n)}
    return d


def report(groups: list[tuple[str, list[Run]]], singles: dict | None = None) -> dict:
    """The numbers of every method (groups[0] is the reference); singles: {label: [Run]} single-task runs."""
    ref_label, ref = groups[0]
    methods = []
    for label, runs in groups:
        m = {"label": label, **method_stats(runs, (singles or {}).get(label))}
        m["delta"] = delta(ref, runs) if label != ref_label else None
        methods.append(m)
    return {"reference": ref_label, "methods": methods}


def fmt(x, se=None, sign="") -> str:
    if x is None or not math.isfinite(x):
        return "—"
    return f"{x:{sign}.3f}" + (f" ± {se:.3f}" if se is not None and math.isfinite(se) else "")


def markdown(rep: dict) -> str:
    ref = rep["reference"]
    labels, notes = steer_scores.oracle_labels([m["label"] for m in rep["methods"]], [m["oracle"] for m in rep["methods"]])
    lines = [f"| method | seeds | steerability (j != i) | per seed | Δ vs {ref}, over seeds | Δ vs {ref}, over cells "
             "| single-task (j = i, k = 0) | weakest task | 95 % interval of Δ: over seeds; over cells |", "|---" * 9 + "|"]
    for label, m in zip(labels, rep["methods"]):
        s, st, d = m["steerability"], m["single_task"], m["delta"]
        ds, dc = (d or {}).get("over_seeds"), (d or {}).get("over_cells")
        lines.append("| " + " | ".join([
            label, str(m["seeds"]), fmt(s["mean"], s["se"]), ", ".join(fmt(v) for v in s["per_seed"]),
            fmt(ds["mean"], ds["se"], "+") if ds else "—",
            (fmt(dc["mean"], dc["se"], "+") + f" ({dc['cells']} cells)") if dc and dc["cells"] else "—",
            fmt(st["mean"], st["se"]) if st else "—",
            f"{st['weakest']['task']} ({st['weakest']['mean']:.3f})" if st and st["weakest"] else "—",
            "; ".join(f"[{c[0]:+.3f}, {c[1]:+.3f}]" if c else "—" for c in ((ds or {}).get("ci95"), (dc or {}).get("ci95")))
            if d else "—"]) + " |")
    src = {m["single_task_from"] for m in rep["methods"]}
    lines += ["", "steerability: mean over training seeds ± SE over seeds (std ddof=1 / sqrt(seeds)); Δ over seeds: "
              "mean of (score - reference score) per training seed ± its SE; Δ over cells: per (source, target, k) "
              "cell with j != i, the mean over seeds minus the reference's mean over seeds, mean ± SE over the cells "
              "(paired SE); 95 % interval: Δ ± t(0.975, n - 1) x SE (n seeds; cells: 1.96 x SE); single-task: mean over seeds, from "
              + " and ".join(sorted({"single": "the --single summaries", "grid": "the grid's j = i, k = 0 cells"}[x]
                                    for x in src))]
    few = [m["label"] for m in rep["methods"] if m["seeds"] < 3]
    if few:
        lines.append(f"fewer than 3 training seeds ({', '.join(few)}): not enough for a claim")
    for m in rep["methods"]:
        if not m["oracle_agrees"]:
            lines.append(f"{m['label']}: the seeds' checkpoints disagree on the oracle ("
                         + ", ".join(f"seed {i}: {o or 'none'}" for i, o in enumerate(m["oracle_per_seed"])) + ")")
    return "\n".join(lines + notes)


def clean(x):
    """JSON-ready: NaN -> None, tuples -> lists."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def main(args: Args) -> int:
    groups = parse_groups(args.groups, "group")
    singles = parse_groups(split_single(args.single), "--single")
    if not groups:
        raise UserError("give one or more LABEL=SUMMARY,... groups")
    n = len(groups[0][1])
    for label, paths in groups + singles:
        if len(paths) != n:
            raise UserError(f"{label}: {len(paths)} summaries, {groups[0][0]} has {n}: give one per training seed, "
                            "the same seeds in every group")
    unknown = [lb for lb, _ in singles if lb not in dict(groups)]
    if unknown:
        raise UserError(f"--single: no group {', '.join(unknown)}")
    runs = [(label, [load_run(p) for p in paths]) for label, paths in groups]
    single_runs = {label: [load_run(p) for p in paths] for label, paths in singles}
    proto = check_compatible([r for _, g in runs for r in g])
    if single_runs:
        check_compatible([r for g in single_runs.values() for r in g])
    for label, g in runs:
        check_distinct(label, g)
        bad = [r.path for r in g if not math.isfinite(score(r))]
        if bad:
            raise UserError(f"{bad[0]} has no j != i cells (a single-task summary? give those with --single)")
        for i, (r, s) in enumerate(zip(g, single_runs.get(label, []))):
            if (r.sha, r.switched) != (s.sha, s.switched):
                raise UserError(f"{label} seed {i}: {s.path} measured other weights than {r.path}")
    shared = {}
    for (a, ga), (b, gb) in ((x, y) for i, x in enumerate(runs) for y in runs[i + 1:]):
        for r in set((x.sha, x.lift, x.switched) for x in ga) & set((x.sha, x.lift, x.switched) for x in gb):   # served alike, too
            shared.setdefault(r[0], (a, b))
    for sha, (a, b) in shared.items():
        print(f"seed_report: {a} and {b} share a checkpoint ({sha[:12]})", file=sys.stderr)
    rep = report(runs, single_runs)
    print(markdown(rep))
    if args.out:
        data = {"format": FORMAT, "format_version": FORMAT_VERSION, "args": asdict(args),
                "groups": [[lb, p] for lb, p in groups], "single": [[lb, p] for lb, p in singles],
                "protocol": proto, **rep}
        out = Path(args.out)
        fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".", prefix=out.name + ".")
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(clean(data), indent=1) + "\n")
        os.replace(tmp, out)
        print(f"seed_report: wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
