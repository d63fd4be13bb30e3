"""The full steerability protocol on this machine vs its physics ceiling, in one run.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python bench/eval_full.py --checkpoint ckpt/base/policy --out results/eval_full

Starts a sim daemon (--envs, --threads) and the policy process on a private bus, runs
tools/evaluate.py over the full grid (k in {0, 5, ..., 95} x 10 targets x --repeats per
source; 10 repeats = 18,000 cross-task + 2,000 same-task rollouts) and measures, in the
same run, raw mj_step on the same model with as many concurrent processes as threads.
Ceiling wall time = physics steps the evaluation needed (warm-up + policy steps, x 25
substeps) / raw rate; fraction of the ceiling = ceiling wall time / actual wall time.
The raw rate is measured on a resting layout (arm still, 16 contacts); the states of real
rollouts (grasps, pushes, drawers) cost more per mj_step, so the daemon also reports the CPU
its physics threads spent in the substeps (mj_step1/mj_step2 + controller; its exit line):
physics_cpu_s / threads is the wall time of this run's own physics on the cores, and
fraction_of_own_physics = that / wall time (what the evaluator, bus and policy cost on top).
The raw ceiling on the states the rollouts visit: after the run, --replay-cells rollouts of the
same checkpoint are recorded and replayed by `resteer-sim --bench-replay` (bench/physics_replay.py:
every logged state restored, its control step timed with the controller and as bare mj_step);
raw/full of that replay x the run's own physics = the wall time of bare mj_step on this run's
states (ceiling_rollout_states_s), and fraction_of_ceiling_rollout_states = that / wall time.
--repeats 1 runs a tenth of the grid; the table also extrapolates to 10 repeats.
Resumable (the evaluator resumes); the wall time counts only this run's rollouts.
"""
from __future__ import annotations

import contextlib
import json
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import evaluate
import lcmlog
import procs

from bench import physics_replay

ROOT = Path(__file__).resolve().parents[1]

SUBSTEPS = 25


@dataclass
class Args:
    checkpoint: str = "ckpt/base/policy"   # policy to evaluate
    out: str = "results/eval_full"         # evaluator output directory
    repeats: int = 10                      # rollouts per (source, target, k): 10 = the full protocol
    envs: int = 16                         # sim envs
    threads: int = 2                       # sim physics threads
    gather_ms: float = 10.0                # policy process: batch observations arriving within this window
    raw_steps: int = 40000                 # mj_step calls per raw measurement process
    replay_cells: int = 12                 # rollouts recorded and replayed for the rollout-state ceiling (0 = skip)
    url: str = "udpm://239.255.76.67:7971?ttl=0"  # private bus


def raw_rate(procs: int, steps: int) -> float:
    ps = [subprocess.Popen([str(ROOT / "build" / "resteer-sim"), "--lcm-url", "memq://", "--bench-raw-steps",
                            str(steps)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
          for _ in range(procs)]
    return sum(float(p.communicate()[0].split()[1]) for p in ps)


def main(args: Args) -> dict:
    raw_before = raw_rate(args.threads, args.raw_steps)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sim_log = open(out / "sim.log", "w")
    sim = procs.start_sim(args.url, sim_id="bench", envs=args.envs, threads=args.threads, stderr=sim_log)
    pol = procs.start_policy(args.url, args.checkpoint, threads=1, gather_ms=args.gather_ms,
                             stderr=subprocess.DEVNULL)
    done_before = set()
    if (out / "rollouts.jsonl").exists():
        done_before = {json.loads(x)["seed"] for x in (out / "rollouts.jsonl").read_text().splitlines() if x}
    try:
        time.sleep(4)
        t0 = time.time()
        evaluate.main(evaluate.Args(out=args.out, lcm_url=args.url, repeats=args.repeats, discover_s=1.5,
                                    give_up_s=300))
        wall = time.time() - t0
    finally:
        procs.stop(pol, kill=True)
        procs.stop(sim, 30)   # SIGTERM: its exit line carries the physics CPU
        sim_log.close()
    sim_err = (out / "sim.log").read_text()
    raw_after = raw_rate(args.threads, args.raw_steps)
    raw = (raw_before + raw_after) / 2
    recs = [json.loads(x) for x in (out / "rollouts.jsonl").read_text().splitlines() if x]
    new = [r for r in recs if r["seed"] not in done_before]
    warmup = 10
    steps = sum(r["steps"] + warmup for r in new)
    ceiling_wall = steps * SUBSTEPS / raw
    scale = 10 / args.repeats
    res = {"rollouts": len(new), "wall_s": wall, "rollouts_per_s": len(new) / wall, "control_steps": steps,
           "mj_steps": steps * SUBSTEPS, "raw_mj_step_per_s": raw, "ceiling_wall_s": ceiling_wall,
           "fraction_of_ceiling": ceiling_wall / wall, "projected_full_wall_s": wall * scale,
           "projected_full_ceiling_s": ceiling_wall * scale, "envs": args.envs, "threads": args.threads}
    m = re.search(r"control_steps (\d+) physics_cpu_s ([\d.]+)", sim_err)
    if m:   # every control step of the daemon (this run's rollouts and their warm-ups)
        phys = float(m.group(2))
        res.update({"sim_control_steps": int(m.group(1)), "physics_cpu_s": phys,
                    "physics_us_per_control_step": phys * 1e6 / max(int(m.group(1)), 1),
                    "raw_us_per_control_step": SUBSTEPS * 1e6 / (raw / args.threads),
                    "own_physics_wall_s": phys / args.threads,
                    "fraction_of_own_physics": phys / args.threads / wall})
        if args.replay_cells:   # bare mj_step's share of the physics on real rollout states
            with contextlib.redirect_stdout(sys.stderr):    # stdout: only this bench's table
                rp = physics_replay.main(physics_replay.Args(out=str(out / "replay"), checkpoint=args.checkpoint,
                                                             cells=args.replay_cells, variants="baseline", rounds=1))
            v = rp["variants"]["baseline"]
            share = v["raw_us_per_control_step"] / v["full_us_per_control_step"]
            res.update({"replay_control_steps": rp["pairs"], "replay_raw_share_of_physics": share,
                        "ceiling_rollout_states_s": phys / args.threads * share,
                        "fraction_of_ceiling_rollout_states": phys / args.threads * share / wall})
    print("| measure | value |\n|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |")
    rec = {"format": "resteer-bench-eval-full", "format_version": 1, "config": asdict(args), **res}
    lcmlog.write_atomic(str(out / "bench_eval_full.json"), json.dumps(rec, indent=1).encode())
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
