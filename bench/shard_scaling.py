"""Scaling from one shard to two on this machine: the same evaluation unsharded and as 2 shards, in one run.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python bench/shard_scaling.py --out runs/bench_shards

Baseline: tools/compare_policies.py over the grid (--sources x --targets x the quick switch steps), one
private sim (--envs, --threads) and one policy process. Sharded: two compare_policies.py --shard I/2
processes at once, each with its own private sim (half the envs, half the threads) and policy on its own
port, then tools/merge_eval.py. Wall times count everything a user waits for (process start, policy
load, rollouts, the merge). Two comparisons: the whole machine (1 shard with all --threads vs 2 shards
with half each; ideal = the cores, but one shard already keeps them busy) and 1 core -> 2 cores
(`taskset`: 1 shard on core 0 vs shards on cores 0 and 1, 1 physics thread each; ideal 2): what adding
a core (a node) with a shard of its own gives. Prints speedup = 1-shard wall / 2-shard wall, efficiency =
speedup / ideal, and checks that every merged summary equals its 1-shard baseline's byte for byte.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import merge_eval

ROOT = Path(__file__).resolve().parents[1]
CMP = ROOT / "tools" / "compare_policies.py"


@dataclass
class Args:
    checkpoint: str = "ckpt/base/policy"   # policy checkpoint evaluated
    sources: str = "0,3,6,9"               # source tasks of the grid
    targets: str = "0,3,6,9"               # target tasks of the grid (x 5 quick switch steps)
    envs: int = 8                          # sim envs in total (the shards get half each)
    threads: int = 2                       # physics threads in total (the shards get half each, at least 1)
    out: str = "runs/bench_shards"         # scratch output directory (emptied first)


def compare(args: Args, out: Path, envs: int, threads: int, extra=(), cpu: int | None = None) -> subprocess.Popen:
    pin = [] if cpu is None else ["taskset", "-c", str(cpu)]   # the process and its sim and policy on one core
    cmd = [*pin, sys.executable, str(CMP), "--checkpoints", args.checkpoint, "--labels", "p", "--sources", args.sources,
           "--targets", args.targets, "--envs", str(envs), "--threads", str(threads), "--out", str(out), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(f"{out}.log", "w"))


def wait(ps: list[subprocess.Popen]) -> None:
    for p in ps:
        if p.wait() != 0:
            sys.exit(f"error: {' '.join(p.args[1:3])} ... exited {p.returncode} (see its .log)")


def one_vs_two(args: Args, out: Path, pinned: bool) -> dict:
    """Wall times of the grid as 1 shard and as 2 shards at once (pinned: 1 shard on core 0 vs shards on cores
    0 and 1, each with 1 physics thread; else both use the whole machine) and the merged summary check."""
    out.mkdir(parents=True)
    envs, threads = (args.envs // 2, 1) if pinned else (args.envs, args.threads)
    t0 = time.time()
    wait([compare(args, out / "one", envs, threads, cpu=0 if pinned else None)])
    t_one = time.time() - t0
    # pinned: each shard as the 1-shard run, on its own core; else the machine's envs and threads split in two
    half_envs, half_threads = (envs, 1) if pinned else (max(1, envs // 2), max(1, threads // 2))
    port = 7000 + os.getpid() % 800
    t0 = time.time()
    wait([compare(args, out / f"shard-{i}", half_envs, half_threads, ("--shard", f"{i}/2", "--private-port",
                                                                     str(port + 1 + i)), cpu=i if pinned else None)
          for i in range(2)])
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):   # its table: not ours
        merge_eval.main(merge_eval.Args([str(out / f"shard-{i}" / "p") for i in range(2)], str(out / "merged"),
                                        plots=False))
    t_two = time.time() - t0
    n = json.loads((out / "one" / "p" / "summary.json").read_text())["num_rollouts"]
    same = (out / "merged" / "summary.json").read_bytes() == (out / "one" / "p" / "summary.json").read_bytes()
    ideal = 2 if pinned else (os.cpu_count() or 1)
    res = {"rollouts": n, "one_shard_wall_s": round(t_one, 1), "two_shards_wall_s": round(t_two, 1),
           "speedup": round(t_one / t_two, 3), "ideal_speedup": ideal, "efficiency": round(t_one / t_two / ideal, 3),
           "merged_summary_identical": same}
    print(f"| {'1 core -> 2 cores (taskset)' if pinned else 'whole machine, 1 -> 2 shards'} | {n} | {t_one:.0f} s | "
          f"{t_two:.0f} s | {t_one / t_two:.2f} (ideal {ideal}) | {t_one / t_two / ideal:.2f} | {same} |", file=sys.stderr)
    if not same:
        sys.exit("error: the merged summary differs from the unsharded one")
    return res


def main(args: Args) -> dict:
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    print("| comparison | rollouts | 1 shard | 2 shards | speedup | efficiency | merged == unsharded |\n|---|---|---|---|---|---|---|",
          file=sys.stderr)
    res = {"cores": os.cpu_count(), "whole_machine": one_vs_two(args, out / "whole", False),
           "pinned": one_vs_two(args, out / "pinned", True) if shutil.which("taskset") else None,
           "config": {**vars(args)}}
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
