"""What an evaluation runs and has run: its grid of (source, target, k, repeat) keys, --cells files,
rollouts.jsonl records, recorded-rollout file names, a shard's key list and the config that decides a
result (tools/evaluate.py).

    import eval_grid
    keys, ks = eval_grid.grid(args, n_tasks)               # the --quick / --single-task / full grid
    done = eval_grid.read_records(Path("runs/demo/base/rollouts.jsonl"))   # finished rollouts by key
    eval_grid.record_name((0, 3, 20, 0))                   # "src00_tgt03_k020_r00.lcmlog.zst"
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import cli
import lcmlog
import seeds
import shards
from cli import UserError

FORMAT_VERSION = 2   # 2: layout seeds by purpose (tools/seeds.py); --steps renamed --switch-steps
RUNTIME = ("give_up_s",)  # flags that change no result and are not part of config.json / summary.json
# where and how the run was deployed: in config.json and run_stats.json, not in summary.json (so a run on
# another bus, into another --out, or merged from shards (tools/merge_eval.py) has the same summary)
DEPLOYMENT = ("out", "lcm_url", "sims", "sim_timeout_s", "stall_timeout_s", "discover_s", "max_attempts", "record",
              "record_success_only")
SHARD = "shard.json"   # <out>/shard.json of a --shard run: its keys, for tools/merge_eval.py

QUICK_STEPS = [0, 20, 40, 60, 80]   # --quick: switch steps, 1 repeat


def grid(args, n_tasks: int) -> list[tuple]:
    pick = lambda s, name: cli.task_list(name, s, n_tasks, "the sims have")  # noqa: E731
    if args.single_task:
        return [(j, j, 0, r) for j in pick(args.targets, "--targets") for r in range(args.single_task)], [0]
    if args.quick:
        ks, reps = QUICK_STEPS, 1
    else:
        ks, reps = cli.slice_steps("--switch-steps", args.switch_steps), args.repeats
    srcs, tgts = pick(args.sources, "--sources"), pick(args.targets, "--targets")
    return [(i, j, k, r) for i in srcs for j in tgts for k in ks for r in range(reps)], ks


def read_cells(path: str, n_tasks: int) -> tuple[list[tuple], list[int], str]:
    """(keys, switch steps, sha256) of a --cells file; UserError on anything malformed."""
    import hashlib
    try:
        raw = Path(path).read_bytes()
        cells = json.loads(raw)
    except (OSError, ValueError) as e:
        raise UserError(f"--cells {path}: {e}") from None
    ok = isinstance(cells, list) and all(isinstance(c, list) and len(c) == 4 and all(type(x) is int for x in c)
                                         for c in cells)
    if not ok:
        raise UserError(f"--cells {path}: expected a JSON list of [source, target, k, repeat] integer lists")
    keys = [tuple(c) for c in cells]
    bad = [c for c in keys if not (0 <= c[0] < n_tasks and 0 <= c[1] < n_tasks and 0 <= c[2] < seeds.MAX_K
                                   and 0 <= c[3] < seeds.MAX_REPEATS)]
    if bad:  # the layout seed formula (tools/seeds.py) needs k < 1000 and repeat < 100
        raise UserError(f"--cells {path}: bad cell {list(bad[0])} ({n_tasks} tasks, k < {seeds.MAX_K}, "
                        f"repeat < {seeds.MAX_REPEATS})")
    return keys, sorted({k[2] for k in keys}), hashlib.sha256(raw).hexdigest()


def record_name(key: tuple) -> str:
    """The file name of a recorded rollout (tools/evaluate.py --record)."""
    i, j, k, r = key
    return f"src{i:02d}_tgt{j:02d}_k{k:03d}_r{r:02d}.lcmlog.zst"


def read_records(path: Path) -> dict:
    """Finished rollouts by key; a torn last line (crash mid-write) is dropped and truncated."""
    done: dict = {}
    if not path.exists():
        return done
    good = 0
    with open(path, "rb") as f:
        for line in f:
            try:
                r = json.loads(line)
                done[(r["source"], r["target"], r["k"], r["repeat"])] = r
                good += len(line)
            except (ValueError, KeyError):
                print(f"warning: {path}: dropping a torn record at byte {good}", file=sys.stderr)
                break
    with open(path, "r+b") as f:
        f.truncate(good)
    return done


def check_seeds(args, done: dict, out: Path) -> None:
    """UserError unless every record was run on the layout its key has now (seeds.rollout with
    --layout-purpose and --seed): records of an older evaluate.py, another --seed or another purpose
    would mix layouts."""
    for key, rec in done.items():
        try:
            ok = rec.get("seed") == seeds.rollout(args.layout_purpose, args.seed, *key)
        except ValueError:
            ok = False
        if not ok:
            raise UserError(f"{out / 'rollouts.jsonl'}: rollout {list(key)} ran on layout seed {rec.get('seed')}, not "
                            f"the {args.layout_purpose} layout of --seed {args.seed} (made by an older evaluate.py, or "
                            "with other settings); its records would mix layouts: use another --out")


def write_shard(out: Path, spec: str, grid_keys: list, ev) -> None:
    """<out>/shard.json: which of the run's rollouts this shard runs (tools/merge_eval.py checks it)."""
    i, n = shards.parse("--shard", spec)
    doc = {"format": "resteer-eval-shard", "format_version": 1, "shard": spec, "index": i, "count": n,
           "grid_keys": len(grid_keys), "grid_sha256": shards.keys_sha256(grid_keys),
           "keys": [list(k) for k in shards.take(grid_keys, spec)], "tasks": ev.names, "task_instructions": ev.tasks}
    lcmlog.write_atomic(str(out / SHARD), json.dumps(doc).encode())


def resume_config(out: Path, config: dict) -> None:
    """Writes out/config.json, or checks that the one there is of this evaluation (UserError if not:
    another format, i.e. other layout seeds, or other settings; its records would be mixed in)."""
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old.get("format_version") != FORMAT_VERSION:   # older layouts: its records would mix layouts with ours
            raise UserError(f"{out} holds an evaluation of format {old.get('format_version')} (other layout seeds), "
                            f"not {FORMAT_VERSION}; use another --out")
        same = ("quick", "single_task", "switch_steps", "repeats", "sources", "targets", "step_limit",
                "warmup_steps", "seed", "layout_purpose", "cells_sha256", "shard", "switch_mode")
        if any(old.get(k) != config.get(k) for k in same):
            raise UserError(f"{out} holds an evaluation with other settings; use another --out")
    else:
        lcmlog.write_atomic(str(cfg_path), json.dumps(config, indent=1).encode())


def result_config(args, ks: list[int], cells_sha: str | None) -> dict:
    """summary.json's config: every setting that determines the result (not DEPLOYMENT or RUNTIME ones)."""
    config = {**{k: v for k, v in asdict(args).items() if k not in RUNTIME + DEPLOYMENT + ("shard", "switch_mode")},
              "switch_steps": ks, "format_version": FORMAT_VERSION}
    if cells_sha:
        config["cells_sha256"] = cells_sha
    if args.shard:
        config["shard"] = args.shard
    if args.switch_mode != "drop":   # drop (the paper's switch) is absent: older summaries stay byte-identical
        config["switch_mode"] = args.switch_mode
    return config
