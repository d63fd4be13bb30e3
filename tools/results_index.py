"""The index of reported results (docs/results/index.json): check it, add to it, write the table.

    .venv/bin/python tools/results_index.py check                      # every entry's files and sha256
    .venv/bin/python tools/results_index.py table                      # the headline table (markdown, stdout)
    .venv/bin/python tools/results_index.py table --write docs/results.md   # between its index markers
    .venv/bin/python tools/results_index.py add runs/demo/base --label base --method "BC on scripted demos"

Every number in README.md and docs/results.md comes from one entry: label, method, oracle (true
when a scripted expert or simulator state helped make the training data, with the reason),
checkpoint and its weights' sha256, protocol, evaluation seed and layout purpose, the summary and
the rollouts (zstd JSON lines), all committed. `add DIR` copies DIR/summary.json and
DIR/rollouts.jsonl (compressed) under docs/results/<protocol>/<label>/ and records the entry from
the summary's provenance (`--checkpoint` names where the measured weights are kept if they moved);
`check` fails (exit 1) if a file or the checkpoint is missing, a summary's policy sha256
differs from the entry's or from the checkpoint's weights, the rollouts do not give the summary's
count, or two entries of one checkpoint, protocol and grid, seed, noise scale and serving (serve_policy.py
--lift-steps and --switched-checkpoint, recorded as the entry's lift_steps, switched_checkpoint and
switched_sha256; the switched checkpoint's weights are checked too) disagree (steerability or
single-task success). An entry served with a switched checkpoint is [oracle] if either checkpoint is.

Over training seeds: `add --group NAME --train-seed N` marks an entry as training seed N of a
method (entries without them, as all older ones, are single results). `table` then appends an "Over
training seeds" table (tools/seed_report.py's numbers) for every group with >= 2 entries on one
protocol (whose entries then have no row of their own in the headline table; `table --all` shows
them): seeds, steerability mean ± SE over seeds, and the paired difference to the reference group of
that protocol and evaluation seed (pairs need the same layouts), over seeds (paired by train seed)
and over the j != i cells. The reference is the group named by the index's top-level "reference"
field (edit index.json) if it has entries there, else the first group of that protocol and evaluation
seed in index order (said under the table). Without groups the table is as before.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import zstandard

import cli
from cli import UserError
from eval_provenance import lift_of, switched_of

ROOT = Path(__file__).resolve().parents[1]
INDEX = ROOT / "docs" / "results" / "index.json"
FORMAT, FORMAT_VERSION = "resteer-results-index", 1
BEGIN, END = "<!-- results-index:begin -->", "<!-- results-index:end -->"


def load(path: Path | None = None) -> dict:
    path = INDEX if path is None else path   # looked up at call time (tests point INDEX elsewhere)
    if not path.exists():
        return {"format": FORMAT, "format_version": FORMAT_VERSION, "results": []}
    d = json.loads(path.read_text())
    if d.get("format") != FORMAT:
        raise UserError(f"{path}: not a results index")
    return d


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def read_rollouts(path: Path) -> list[dict]:
    text = zstandard.ZstdDecompressor().decompress(path.read_bytes(), max_output_size=1 << 31).decode()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def finite(x):
    """x, or None for NaN (a single-task run has no j != i cells; JSON has no NaN)."""
    return None if x is None or x != x else x


def add(args) -> int:
    src = Path(args.dir)
    summary = json.loads((src / "summary.json").read_text())
    prov = summary.get("provenance") or {}
    policy = prov.get("policy")
    if not policy or not policy.get("weights_sha256"):
        raise UserError(f"{src}/summary.json names no policy checkpoint: cannot be indexed")
    protocol = prov.get("protocol", "custom")
    dest = ROOT / "docs" / "results" / protocol / args.label
    rollouts = (src / "rollouts.jsonl").read_bytes()
    write_atomic(dest / "summary.json", (src / "summary.json").read_bytes())
    write_atomic(dest / "rollouts.jsonl.zst", zstandard.ZstdCompressor(level=19).compress(rollouts))
    for png in sorted(src.glob("*.png")):
        write_atomic(dest / png.name, png.read_bytes())
    checkpoint, lift = lift_of(policy["checkpoint"])   # served with --lift-steps: the path, and the lift recorded
    if args.checkpoint:      # the measured weights, copied to where they are kept (e.g. ckpt/NAME/policy)
        if cli.weights_sha256(cli.checkpoint("--checkpoint", args.checkpoint)) != policy["weights_sha256"]:
            raise UserError(f"--checkpoint {args.checkpoint}: not the weights {src}/summary.json measured")
        checkpoint = args.checkpoint
    switched, switched_sha = switched_of(policy["checkpoint"])   # --switched-checkpoint: answered after a switch
    switched = args.switched_checkpoint or switched               # kept elsewhere (e.g. ckpt/NAME/policy)
    if switched and (not (ROOT / switched).exists() or cli.weights_sha256(str(ROOT / switched)) != switched_sha):
        raise UserError(f"{src}/summary.json: its switched checkpoint {switched} is not here with the weights measured")
    import steer_scores
    oracle = (steer_scores.served_oracle(checkpoint, str(ROOT / switched) if switched else "")
              if args.oracle is None else args.oracle)
    entry = {
        "label": args.label, "method": args.method, "oracle": bool(oracle), "oracle_reason": oracle or "",
        "checkpoint": checkpoint, "weights_sha256": policy["weights_sha256"],
        "backend": policy.get("backend"), "noise_scale": policy.get("noise_scale"),
        "protocol": protocol, "eval_seed": prov.get("seed"),
        "layout_purpose": summary.get("config", {}).get("layout_purpose", "eval"),
        "code_commit": policy.get("code_commit"),
        "summary": str((dest / "summary.json").relative_to(ROOT)),
        "rollouts": str((dest / "rollouts.jsonl.zst").relative_to(ROOT)),
        "steerability": finite(summary["steerability_score"]), "steerability_se": finite(summary["steerability_score_se"]),
        "single_task": summary["single_task_success"], "num_rollouts": summary["num_rollouts"],
    }
    if lift:
        entry["lift_steps"] = lift
    if switched:
        entry["switched_checkpoint"], entry["switched_sha256"] = switched, switched_sha
    if args.group:
        entry["group"] = args.group
    if args.train_seed is not None:
        entry["train_seed"] = args.train_seed
    index = load()
    index["results"] = [e for e in index["results"] if (e["label"], e["protocol"]) != (args.label, protocol)]
    index["results"].append(entry)
    write_atomic(INDEX, (json.dumps(index, indent=1) + "\n").encode())
    print(f"indexed {args.label} ({protocol}): {entry['summary']}", file=sys.stderr)
    return 0


def check(args) -> int:
    index, problems, seen = load(), [], {}
    for e in index["results"]:
        name = f"{e['label']} ({e['protocol']})"
        for key in ("summary", "rollouts"):
            if not (ROOT / e[key]).exists():
                problems.append(f"{name}: {e[key]} missing")
        if problems:
            continue
        s = json.loads((ROOT / e["summary"]).read_text())
        pol = (s.get("provenance") or {}).get("policy") or {}
        if pol.get("weights_sha256") != e["weights_sha256"]:
            problems.append(f"{name}: the summary's policy sha256 is not the entry's")
        if lift_of(pol.get("checkpoint", ""))[1] != e.get("lift_steps", 0):
            problems.append(f"{name}: the summary's policy lift (--lift-steps) is not the entry's")
        if switched_of(pol.get("checkpoint", ""))[1] != e.get("switched_sha256", ""):
            problems.append(f"{name}: the summary's switched checkpoint (--switched-checkpoint) is not the entry's")
        for ck, sha in ((e["checkpoint"], e["weights_sha256"]), (e.get("switched_checkpoint"), e.get("switched_sha256"))):
            if not ck:
                continue
            w = ROOT / ck
            if not w.exists():
                problems.append(f"{name}: its checkpoint {ck} is not in the repository")
            elif cli.weights_sha256(str(w)) != sha:
                problems.append(f"{name}: {ck} has other weights than the ones measured")
        if len(read_rollouts(ROOT / e["rollouts"])) != s["num_rollouts"]:
            problems.append(f"{name}: the rollouts do not give the summary's {s['num_rollouts']}")
        if finite(s["steerability_score"]) != e["steerability"]:
            problems.append(f"{name}: steerability {e['steerability']} is not the summary's")
        key = (e["weights_sha256"], e["protocol"], e["eval_seed"], e.get("layout_purpose"), e.get("noise_scale"),
               e.get("lift_steps", 0), e.get("switched_sha256", ""))
        c = s.get("config") or {}
        key += (c.get("sources"), c.get("targets"), c.get("single_task"))     # the same grid
        score = (finite(s["steerability_score"]), finite(s.get("single_task_success")))
        if key in seen and seen[key] != score:
            problems.append(f"{name}: disagrees with another summary of the same checkpoint, grid, seed, noise and lift")
        seen[key] = score
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    print(f"{len(index['results'])} results, {len(problems)} problems", file=sys.stderr)
    return 1 if problems else 0


def seeded(index: dict) -> set:
    """(protocol, group) of the groups with >= 2 entries (shown in the over-seeds table)."""
    n: dict = {}
    for e in index["results"]:
        if e.get("group"):
            n[(e["protocol"], e["group"])] = n.get((e["protocol"], e["group"]), 0) + 1
    return {k for k, c in n.items() if c >= 2}


def table(index: dict, all_rows: bool = False) -> str:
    """The headline table: single results (all_rows: every entry, training seeds too), then the
    over-seeds table of the groups."""
    rows = ["| result | method | checkpoint (sha256) | protocol, rollouts | steerability (j != i) | single-task (j = i, k = 0) |",
            "|---|---|---|---|---|---|"]
    groups = seeded(index)
    shown = [e for e in index["results"] if all_rows or (e["protocol"], e.get("group")) not in groups]
    for e in shown:
        label = e["label"] + (" [oracle]" if e["oracle"] else "")
        rows.append(f"| [{label}]({Path(e['summary']).relative_to('docs').as_posix()}) | {e['method']} | "
                    f"`{e['checkpoint']}` ({e['weights_sha256'][:12]})"
                    + (f", after a switch `{e['switched_checkpoint']}` ({e['switched_sha256'][:12]})"
                       if e.get("switched_checkpoint") else "") + f" | {e['protocol']}, {e['num_rollouts']:,} | "
                    + (f"{e['steerability']:.3f} ± {e['steerability_se']:.3f}" if e["steerability"] is not None else "—")
                    + f" | {e['single_task']:.2f} |")
    import steer_scores
    _, notes = steer_scores.oracle_labels([e["label"] for e in index["results"]],
                                          [e["oracle_reason"] if e["oracle"] else "" for e in index["results"]])
    rows += [""] + notes
    hidden = len(index["results"]) - len(shown)
    if hidden:
        rows += ["", f"{hidden} more entries are training seeds of the groups below (one row per group); each is in "
                 "docs/results/index.json, all rows: `tools/results_index.py table --all`."]
    text = "\n".join(rows).rstrip() + "\n"
    seeds = seeds_table(index)
    return text + "\n" + seeds if seeds else text


def seeds_table(index: dict) -> str:
    """The "Over training seeds" table of the groups with >= 2 entries on one protocol ("" if none)."""
    groups: dict = {}
    for e in index["results"]:
        if e.get("group"):
            groups.setdefault((e["protocol"], e["group"]), []).append(e)
    groups = {key: sorted(g, key=lambda e: (e.get("train_seed") is None, e.get("train_seed") or 0))
              for key, g in groups.items() if len(g) >= 2}
    if not groups:
        return ""
    import seed_report
    rows = ["Over training seeds (tools/seed_report.py): steerability mean ± SE over training seeds (std / sqrt(seeds)); "
            "Δ: paired difference to the reference group, over seeds (± SE over seeds) and over the (source, target, k) "
            "cells with j != i (± SE over cells)", "",
            "| group | protocol | seeds (train seeds) | steerability (j != i) | Δ over seeds | Δ over cells | "
            "single-task (j = i, k = 0) |", "|---|---|---|---|---|---|---|"]
    # paired differences need the same layouts and grid: one comparison per (protocol, evaluation seed, grid,
    # e.g. single-task runs of 10 or 20 rollouts per task); a domain without the index's reference group is
    # compared with its first group
    runs_of = {key: [seed_report.load_run(str(ROOT / e["summary"])) for e in g] for key, g in groups.items()}
    grid_of = {key: seed_report.protocol_of(r[0].summary)["grid"] for key, r in runs_of.items()}
    dom_of = {key: (key[0], g[0].get("eval_seed"), json.dumps(grid_of[key], sort_keys=True), g[0].get("noise_scale"))
              for key, g in groups.items()}        # ... and sampling noise scale
    domains = list(dict.fromkeys(dom_of.values()))
    others = []
    for dom in domains:
        protocol, eval_seed, grid, noise = dom
        where = protocol          # the protocol, and the grid or noise when several share this evaluation seed
        alike = [d for d in domains if d[:2] == dom[:2]]
        if len({d[2] for d in alike}) > 1:
            g0 = json.loads(grid)
            where += f", {g0['single_task']} per task" if g0.get("single_task") else f", {g0.get('repeats')} repeats"
        if len({d[3] for d in alike}) > 1:
            where += f", noise {noise}"
        name = where if len(domains) == 1 else where.replace(protocol, f"{protocol}, eval seed {eval_seed}", 1)
        names = [g for (p, g) in groups if dom_of[(p, g)] == dom]
        ref = index.get("reference") if index.get("reference") in names else names[0]
        if ref != index.get("reference"):
            others.append(f"evaluation seed {eval_seed} ({where}): Δ to {ref}")
        runs = {g: runs_of[(protocol, g)] for g in names}
        seed_report.check_compatible([r for g in names for r in runs[g]])
        for g in names:
            seed_report.check_distinct(g, runs[g])
            m = seed_report.method_stats(runs[g])
            es = groups[(protocol, g)]
            seeds = [e.get("train_seed") for e in es]
            d = None if g == ref else seed_report.delta(runs[ref], runs[g])
            ds, dc = (d or {}).get("over_seeds"), (d or {}).get("over_cells")
            if ds and [e.get("train_seed") for e in groups[(protocol, ref)]] != seeds:
                ds = None   # not the same training seeds: no pairing over seeds
            st = m["single_task"]
            rows.append("| " + " | ".join([
                g + (" [oracle]" if any(e["oracle"] for e in es) else ""),
                name,
                f"{len(es)} ({', '.join('?' if s is None else str(s) for s in seeds)})",
                seed_report.fmt(m["steerability"]["mean"], m["steerability"]["se"]),
                "reference" if g == ref else (seed_report.fmt(ds["mean"], ds["se"], "+") if ds else "—"),
                "reference" if g == ref else (seed_report.fmt(dc["mean"], dc["se"], "+") + f" ({dc['cells']} cells)"
                                              if dc["cells"] else "—"),
                seed_report.fmt(st["mean"], st["se"]) if st else "—"]) + " |")
    if others:
        rows += ["", "Δ is paired on the same layouts and grid, so groups on another evaluation seed or grid are "
                 "compared with that one's own reference: " + "; ".join(others) + "."]
    return "\n".join(rows) + "\n"


def show_table(args) -> int:
    text = table(load(), all_rows=args.all)
    if not args.write:
        sys.stdout.write(text)
        return 0
    path = Path(args.write)
    doc = path.read_text()
    if BEGIN not in doc or END not in doc:
        raise UserError(f"{path}: no {BEGIN} ... {END} block to write the table into")
    head, rest = doc.split(BEGIN, 1)
    write_atomic(path, (head + BEGIN + "\n" + text + END + rest.split(END, 1)[1]).encode())
    return 0


def main(argv=None) -> int:
    p = cli.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("add", help="index an evaluation output directory")
    a.add_argument("dir", help="an evaluate.py --out directory (summary.json, rollouts.jsonl)")
    a.add_argument("--label", required=True, help="the result's name in tables")
    a.add_argument("--method", required=True, help="how the checkpoint was made, in a few words")
    a.add_argument("--checkpoint", default="", help="where the measured checkpoint is kept, if it moved "
                   "since (its weights must be the measured ones; default: the summary's)")
    a.add_argument("--switched-checkpoint", default="", help="where the checkpoint that answered after a switch "
                   "(serve_policy.py --switched-checkpoint) is kept, if it moved")
    a.add_argument("--oracle", default=None, help="oracle reason (default: read from the checkpoint)")
    a.add_argument("--group", default="", help="the method this checkpoint is one training seed of "
                   "(default: '' = a single result)")
    a.add_argument("--train-seed", type=int, default=None, help="its training seed (default: none)")
    sub.add_parser("check", help="verify every entry (exit 1 on a problem)")
    t = sub.add_parser("table", help="the headline table")
    t.add_argument("--write", default="", help="a markdown file to write it into (default: stdout)")
    t.add_argument("--all", action="store_true", help="a row for every entry, training seeds too (default: one "
                   "row per group of training seeds, in the over-seeds table)")
    args = p.parse_args(argv)
    try:
        return {"add": add, "check": check, "table": show_table}[args.cmd](args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
