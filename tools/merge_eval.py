"""Join the outputs of a sharded evaluation (tools/evaluate.py --shard I/N) into one evaluation.

    for I in 0 1; do .venv/bin/python tools/compare_policies.py --checkpoints ckpt/base/policy --labels base \\
        --shard $I/2 --out runs/shards/s$I & done; wait              # two shards, each its own sim + policy
    .venv/bin/python tools/merge_eval.py runs/shards/s0/base runs/shards/s1/base --out runs/merged/base

The shards must be the N shards of one run: the same result settings (config.json without the shard),
the same key list (shard.json's grid digest), shard indices 0..N-1 once each, the same policy (its
announcement, weights sha256 included), code commit, seed and protocol (provenance.json). Anything else
is refused with one error line naming the first difference; a key recorded by two shards, or by a
shard it does not belong to, is refused too. Keys not run yet are reported (how many per shard, and
the first few) and nothing is written: re-run those shards with the same command, they resume.
Writes <out>/rollouts.jsonl (the shards' records in grid order), config.json, provenance.json,
summary.json -- the summary an unsharded run of the same grid and policy writes, byte for byte --
and the figures; stdout: the markdown table, as evaluate.py prints it.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cli
import eval_provenance as provenance
import evaluate
import lcmlog
import seeds
import shards
import steer_scores
from cli import UserError

SHOWN = 5   # missing keys listed per shard


@dataclass
class Args:
    dirs: list[str] = field(default_factory=list, metadata={"nargs": "+"})  # the shards' evaluate.py --out directories (any order)
    out: str = "runs/merged"                       # output directory of the merged evaluation
    plots: bool = True                             # draw the heatmaps and the per-switch-step curve

    def check(self) -> None:
        if len(self.dirs) < 1:
            raise UserError("give the shards' output directories")
        for d in self.dirs:
            cli.in_dir("dirs", d)
        cli.out_dir("--out", self.out)
        if Path(self.out).resolve() in {Path(d).resolve() for d in self.dirs}:
            raise UserError(f"--out {self.out} is one of the shards")


def read_json(path: Path, what: str) -> dict:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path.parent}: no {path.name}: not an evaluate.py --shard output ({what})") from None
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: unreadable: {e}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: not a {what}")
    return doc


def first_difference(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b))
    k = next(k for k in keys if a.get(k) != b.get(k))
    return f"{k}: {a.get(k)!r} vs {b.get(k)!r}"


def load(d: Path) -> dict:
    """One shard: its shard.json, result config, provenance and records."""
    sh = read_json(d / evaluate.SHARD, "shard record")
    if sh.get("format") != "resteer-eval-shard" or sh.get("format_version") != 1:
        raise UserError(f"{d / evaluate.SHARD}: not a shard record of format 1")
    cfg = read_json(d / "config.json", "evaluation config")
    result = {k: v for k, v in cfg.items() if k not in evaluate.DEPLOYMENT and k != "shard"}
    prov = provenance.read_provenance(d / provenance.PROVENANCE)
    if not prov:
        raise UserError(f"{d}: no {provenance.PROVENANCE}: not an evaluate.py output")
    records = evaluate.read_records(d / "rollouts.jsonl") if (d / "rollouts.jsonl").exists() else {}
    return {"dir": d, "shard": sh, "result": result, "prov": prov, "records": records}


def check_same_run(parts: list[dict]) -> None:
    """UserError unless parts are the N shards of one run, each once."""
    a = parts[0]
    for p in parts[1:]:
        if p["result"] != a["result"]:
            raise UserError(f"{p['dir']} and {a['dir']} are not shards of one run (result settings differ: "
                            f"{first_difference(p['result'], a['result'])})")
        for f in ("count", "grid_keys", "grid_sha256", "tasks", "task_instructions"):
            if p["shard"].get(f) != a["shard"].get(f):
                raise UserError(f"{p['dir']} and {a['dir']} are not shards of one run (shard.json {f} differs)")
        pa, pp = provenance.summary_provenance(a["prov"], []), provenance.summary_provenance(p["prov"], [])
        if pa != pp:   # policy, code commit, seed, protocol (sims are compared by build below)
            raise UserError(f"mixed provenance: {p['dir']} and {a['dir']} differ in {first_difference(pp, pa)}")
    n = a["shard"]["count"]
    idx = sorted(p["shard"]["index"] for p in parts)
    if len(set(idx)) != len(idx):
        dup = next(i for i in idx if idx.count(i) > 1)
        raise UserError(f"shard {dup}/{n} given twice: {', '.join(str(p['dir']) for p in parts if p['shard']['index'] == dup)}")
    if idx != list(range(n)):
        missing = sorted(set(range(n)) - set(idx))
        raise UserError(f"shards {', '.join(f'{i}/{n}' for i in missing)} missing (given: "
                        f"{', '.join(f'{i}/{n}' for i in idx)})")
    if a["prov"].get("policy") is None:
        raise UserError(f"{a['dir']}: no policy announced itself; results of unknown policies are not merged")


def check_records(parts: list[dict], purpose: str, seed: int) -> list[str]:
    """Refuses foreign or doubly recorded keys and wrong layouts; returns the lines about missing keys."""
    owner: dict = {}
    missing = []
    for p in parts:
        mine = {tuple(k) for k in p["shard"]["keys"]}
        for key, rec in p["records"].items():
            if key in owner:
                raise UserError(f"rollout {list(key)} is recorded by {owner[key]} and {p['dir']} (overlapping keys)")
            if key not in mine:
                raise UserError(f"{p['dir']}: rollout {list(key)} is not a key of shard {p['shard']['shard']}")
            if rec.get("seed") != seeds.rollout(purpose, seed, *key):
                raise UserError(f"{p['dir']}: rollout {list(key)} ran on layout seed {rec.get('seed')}, not its "
                                f"{purpose} layout of seed {seed}")
            owner[key] = p["dir"]
        lost = [k for k in p["shard"]["keys"] if tuple(k) not in p["records"]]
        if lost:
            shown = ", ".join(str(k) for k in lost[:SHOWN]) + (", ..." if len(lost) > SHOWN else "")
            missing.append(f"shard {p['shard']['shard']} ({p['dir']}): {len(lost)} of {len(mine)} rollouts not run ({shown})")
    return missing


def main(args: Args) -> int:
    parts = sorted((load(Path(d)) for d in args.dirs), key=lambda p: p["shard"]["index"])
    check_same_run(parts)
    result = parts[0]["result"]
    missing = check_records(parts, result.get("layout_purpose", "eval"), result["seed"])
    if missing:
        for line in missing:
            print(f"merge: {line}", file=sys.stderr)
        raise UserError(f"{len(missing)} shard(s) unfinished; re-run them with the same command (they resume), "
                        "then merge again")
    keys = shards.interleave([[tuple(k) for k in p["shard"]["keys"]] for p in parts])
    if shards.keys_sha256(keys) != parts[0]["shard"]["grid_sha256"]:
        raise UserError("the shards' keys do not make up the run's key list (shard.json grid digest)")
    by_key = {k: r for p in parts for k, r in p["records"].items()}
    records = [by_key[k] for k in keys]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sims = {}
    for p in parts:   # sim ids may repeat across shards (each its own private sim): keep each shard's entry
        for sid, e in p["prov"]["sims"].items():
            sims[sid if sims.get(sid, e) == e else f"{sid}@shard{p['shard']['index']}"] = e
    summary_prov = provenance.summary_provenance(parts[0]["prov"], [])
    summary_prov["sims"] = [{"version": v, "scene": sc} for v, sc in
                            sorted(set().union(*(provenance.builds_used(p["prov"], list(p["records"].values()))
                                                 for p in parts)))]
    prov = {**parts[0]["prov"], "sims": dict(sorted(sims.items())),
            "merged_from": [str(p["dir"]) for p in parts]}
    lcmlog.write_atomic(str(out / provenance.PROVENANCE), json.dumps(prov, indent=1).encode())
    lcmlog.write_atomic(str(out / "config.json"), json.dumps(
        {**result, "merged_from": [str(p["dir"]) for p in parts]}, indent=1).encode())
    lcmlog.write_atomic(str(out / "rollouts.jsonl"), "".join(json.dumps(r) + "\n" for r in records).encode())
    summary = steer_scores.summarize(records, parts[0]["shard"]["tasks"], result["switch_steps"], result)
    summary["task_instructions"] = parts[0]["shard"]["task_instructions"]
    summary["provenance"] = summary_prov
    lcmlog.write_atomic(str(out / "summary.json"), json.dumps(summary, indent=1).encode())
    if args.plots:
        steer_scores.plots(summary, str(out))
    print(steer_scores.markdown(summary))
    print(f"merge: {len(records)} rollouts from {len(parts)} shards -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
