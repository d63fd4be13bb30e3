"""What LCM adds to inference: observation -> chunk round trip vs in-process inference.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python bench/policy_latency.py --checkpoint ckpt/base/policy

Starts tools/serve_policy.py on a private udpm bus, publishes one real observation at
a time (queued_actions = 0, a fresh step each time) and times until its chunk
arrives; in the same run times the same model's batch-1 inference in-process.
Overhead = median round trip - median inference. Markdown on stdout.
"""
from __future__ import annotations

import statistics
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import procs
from simbus import ACTION, OBS, Bus

from resteer import action_chunk_t, observation_t

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    checkpoint: str = "ckpt/base/policy"  # policy checkpoint directory
    repeats: int = 300                    # timed round trips
    obs_log: str = ""                     # take the observation from this demo log ("" = first demo found)
    url: str = "udpm://239.255.76.67:7931?ttl=0"  # private bus


def an_observation(path: str):
    import lcmlog
    if not path:
        path = str(sorted((ROOT / "data" / "demos").rglob("*.lcmlog.zst"))[0])
    for ev in lcmlog.read(path):
        if ev.channel == OBS:
            return observation_t.decode(ev.data)
    raise SystemExit(f"error: no observation in {path}")


def main(args: Args) -> dict:
    import torch
    from policy import model as pm
    torch.set_num_threads(1)
    o = an_observation(args.obs_log)
    m = pm.load(args.checkpoint)
    feats = pm.features(pm.obs_batch([o]))
    tok = m.tokenize([o.instruction])
    infer = []
    for i in range(args.repeats):
        t0 = time.perf_counter()
        m.sample(feats, tok, n=1, seed=i)
        infer.append(time.perf_counter() - t0)
    proc = procs.start_policy(args.url, args.checkpoint, threads=1, stderr=subprocess.DEVNULL)
    try:
        bus = Bus(args.url)
        got = {}
        bus.subscribe(ACTION, action_chunk_t, lambda ch, c: got.__setitem__(c.obs_step, time.perf_counter()))
        rtt = []
        o.queued_actions, o.episode_over = 0, False
        t_ready = time.perf_counter() + 60   # until the process is up: publish, wait for an answer
        o.step = 999
        while o.step not in got and time.perf_counter() < t_ready:
            bus.publish(OBS, o)
            t_next = time.perf_counter() + 0.2
            while o.step not in got and time.perf_counter() < t_next:
                bus.handle(0.01)
        for i in range(args.repeats + 20):
            o.step = 1000 + i
            t0 = time.perf_counter()
            bus.publish(OBS, o)
            t_end = t0 + 10
            while o.step not in got and time.perf_counter() < t_end:
                bus.handle(0.01)
            if o.step not in got:
                raise SystemExit("error: the policy process did not answer")
            if i >= 20:  # warm-up round trips not timed
                rtt.append(got[o.step] - t0)
    finally:
        procs.stop(proc, kill=True)
    med_i, med_r = statistics.median(infer) * 1e3, statistics.median(rtt) * 1e3
    print("| measure | median ms | p90 ms |\n|---|---|---|")
    print(f"| in-process inference, batch 1 | {med_i:.2f} | {sorted(infer)[int(.9 * len(infer))] * 1e3:.2f} |")
    print(f"| observation -> chunk over LCM | {med_r:.2f} | {sorted(rtt)[int(.9 * len(rtt))] * 1e3:.2f} |")
    print(f"| overhead of LCM + process | {med_r - med_i:.2f} | |")
    return {"inference_ms": med_i, "round_trip_ms": med_r, "overhead_ms": med_r - med_i}


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
