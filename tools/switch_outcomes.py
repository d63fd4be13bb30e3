r"""What the switched rollouts ended with: the new task, the old one, another one, or nothing.

    .venv/bin/python tools/switch_outcomes.py docs/results/quick/base docs/results/quick/SRBCconv_w4_s0
    .venv/bin/python tools/switch_outcomes.py W4=docs/results/quick/SRBCconv_w4_s0,docs/results/quick/SRBCconv_w4_s1 \
        --by source --json outcomes.json    # a comma list pools training seeds; --by source: rows per source task

Each argument [LABEL=]DIR[,DIR...] is one policy: evaluation directories (tools/evaluate.py --out, or a
results-index copy: summary.json + rollouts.jsonl or rollouts.jsonl.zst), pooled. Every rollout whose
target differs from its source (j != i, the steerability cells) is counted once, by what it ended with:

    target   the new instruction's task held: the switch succeeded
    source   not the target, but the task given before the switch held after it (first_success_step of
             the source >= 0): the policy finished what it had started instead
    other    neither; a third task held after the switch
    nothing  no task held before the step limit: a timeout

stdout: per policy a markdown table, one row per switch step k (or per source task, --by source), with
the rollouts counted and each outcome's share. A policy whose training data used an oracle (the
checkpoint its first summary names, as tools/steer_scores.py finds it) is labelled "[oracle]".
--json also writes the counts (atomically). Reads only; deterministic.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field

import cli
import lcmlog
from cli import UserError

OUTCOMES = ("target", "source", "other", "nothing")
FORMAT, FORMAT_VERSION = "resteer-switch-outcomes", 1


@dataclass
class Args:
    policies: list[str] = field(default_factory=list, metadata={"nargs": "+"})  # [LABEL=]DIR[,DIR...]: evaluation directories, pooled per policy
    by: str = "k"          # rows: k (switch step) | source (source task)
    json: str = ""         # also write the counts here (JSON; "" = no file)

    def check(self) -> None:
        if not self.policies:
            raise UserError("give one or more evaluation directories ([LABEL=]DIR[,DIR...])")
        cli.choice("--by", self.by, ("k", "source"))
        if self.json:
            cli.out_file("--json", self.json)


def outcome(r: dict) -> str:
    """One switched rollout record's outcome (OUTCOMES)."""
    if r.get("success"):
        return "target"
    first = r.get("first_success_step")
    if not isinstance(first, list):
        raise ValueError("record without first_success_step")
    i, j = r["source"], r["target"]
    if 0 <= i < len(first) and first[i] is not None and first[i] >= 0:
        return "source"
    if any(v is not None and v >= 0 for t, v in enumerate(first) if t not in (i, j)):
        return "other"
    return "nothing"


def count(records: list[dict], tasks: list[str], by: str) -> dict:
    """{row: {outcome: n}} over the j != i records; rows sorted (k numerically, sources by index)."""
    rows: dict = {}
    for r in records:
        try:
            if r["source"] == r["target"]:
                continue
            key = int(r["k"]) if by == "k" else int(r["source"])
            o = outcome(r)
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"a rollout record without source/target/k/first_success_step ({e}): "
                            "an evaluation of an older format?") from None
        n = rows.setdefault(key, dict.fromkeys(OUTCOMES, 0))
        n[o] += 1
    named = {}
    for key in sorted(rows):
        name = str(key) if by == "k" else (tasks[key] if 0 <= key < len(tasks) else str(key))
        named[name] = rows[key]
    return named


def table(label: str, rows: dict, by: str) -> str:
    head = "k" if by == "k" else "source task"
    out = [f"**{label}**", "", f"| {head} | rollouts | " + " | ".join(OUTCOMES) + " |",
           "|---|---|" + "---|" * len(OUTCOMES)]
    total = {o: sum(n[o] for n in rows.values()) for o in OUTCOMES}
    for name, n in list(rows.items()) + [("all", total)]:
        s = sum(n.values())
        out.append(f"| {name} | {s} | " + " | ".join(f"{n[o] / s:.3f}" if s else "—" for o in OUTCOMES) + " |")
    return "\n".join(out)


def policy(arg: str, by: str) -> tuple[str, dict, list[str]]:
    """(label, rows, directories) of one [LABEL=]DIR[,DIR...] argument."""
    import srbc
    import steer_scores
    label, eq, rest = arg.partition("=")
    if not eq or "/" in label:
        label, rest = "", arg
    dirs = [d for d in rest.split(",") if d]
    if not dirs:
        raise UserError(f"{arg!r}: no evaluation directory")
    records, tasks = [], None
    for d in dirs:
        recs, t, _ = srbc.load_eval(d)
        if tasks is not None and t != tasks:
            raise UserError(f"{d}: another task list than {dirs[0]}: cannot pool them")
        tasks = t
        records += recs
    label = label or dirs[0].rstrip("/").rsplit("/", 1)[-1]
    ck = steer_scores.summary_checkpoint(steer_scores.load_summary(f"{dirs[0]}/summary.json"))
    if ck and steer_scores.oracle_of(ck):
        label += " [oracle]"
    return label, count(records, tasks, by), dirs


def main(args: Args) -> int:
    args.check()
    result = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": {"by": args.by}, "policies": []}
    tables = []
    for arg in args.policies:
        label, rows, dirs = policy(arg, args.by)
        result["policies"].append({"label": label, "evaluations": dirs, "rows": rows})
        tables.append(table(label, rows, args.by))
    print("\n\n".join(tables))
    if args.json:
        lcmlog.write_atomic(args.json, (json.dumps(result, indent=1) + "\n").encode())
        print(f"switch_outcomes: wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
