"""Sim daemon throughput and memory vs the raw physics ceiling, measured in one run.

    make bench        # = unshare --net ... .venv/bin/python bench/sim_throughput.py

1. raw: `resteer-sim --bench-raw-steps N` runs bare mj_step on the same scene model
   (one process per thread, run concurrently for 2 threads). Ceiling = raw rate / 25.
2. daemon: `resteer-sim --envs 8 --threads T` driven over LCM by a zero-action client
   (chunks of 10, execute 5, episodes of 300 steps); control steps/s counted from
   the observations the client receives.
3. memory: peak RSS (VmHWM) of daemons with 1 and 33 envs -> MB per env.
Prints a markdown table (stdout); progress on stderr.
"""
from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from simbus import OBS, Bus, SimClient, peek_observation  # noqa: E402

from resteer import observation_t, sim_command_t  # noqa: E402

SIM = ROOT / "build" / "resteer-sim"
SUBSTEPS = 25


@dataclass
class Args:
    raw_steps: int = 40000      # mj_step calls per raw measurement
    window_s: float = 15.0      # measurement window per daemon configuration, s
    envs: int = 8               # envs of the driven daemon
    mem_envs: int = 33          # envs of the large daemon in the memory measurement


def raw_rate(steps: int, procs: int) -> float:
    ps = [subprocess.Popen([str(SIM), "--lcm-url", "memq://", "--bench-raw-steps", str(steps)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
          for _ in range(procs)]
    total = 0.0
    for p in ps:
        out, _ = p.communicate()
        total += float(out.split()[1])
    return total


def drive(url: str, envs: int, threads: int, window_s: float) -> float:
    proc = subprocess.Popen([str(SIM), "--lcm-url", url, "--envs", str(envs), "--threads",
                             str(threads), "--sim-id", "bench"], stderr=subprocess.DEVNULL)
    try:
        bus = Bus(url)
        sim = SimClient(bus, "bench")
        sim.wait_info()
        zeros = np.zeros((10, 7))
        zeros[:, 6] = -1
        counted = {"n": 0, "on": False}
        seeds = iter(range(10**6))

        def on_obs(ch, data):  # peek at the header only, like the policy process does
            sim_id, env, _, _, over, _, queued = peek_observation(data)
            if sim_id != "bench":
                return
            if counted["on"]:
                counted["n"] += 1
            if over:
                sim.command(sim_command_t.RESET, env, episode_id=next(seeds), layout_seed=env,
                            instruction=sim.info.task_instructions[3], step_limit=300, warmup_steps=10)
            elif queued == 0:
                sim.send_chunk(observation_t.decode(data), zeros, 5)
        bus.lc.subscribe(OBS, on_obs).set_queue_capacity(10000)
        for e in range(envs):
            sim.command(sim_command_t.RESET, e, episode_id=next(seeds), layout_seed=e,
                        instruction=sim.info.task_instructions[3], step_limit=300, warmup_steps=10)
        t_end = time.time() + 2.0           # let it reach steady state
        while time.time() < t_end:
            bus.handle(0.01)
        counted["on"] = True
        t0 = time.time()
        while time.time() - t0 < window_s:
            bus.handle(0.01)
        return counted["n"] / (time.time() - t0)
    finally:
        proc.kill()
        proc.wait()


def peak_rss_mb(url: str, envs: int) -> float:
    proc = subprocess.Popen([str(SIM), "--lcm-url", url, "--envs", str(envs), "--sim-id", "mem"],
                            stderr=subprocess.DEVNULL)
    try:
        bus = Bus(url)
        sim = SimClient(bus, "mem")
        sim.wait_info()
        for e in range(envs):  # every env steps through warm-up and 20 steps
            o = sim.reset(e, seed=e, instruction=sim.info.task_instructions[3], step_limit=300)
            z = np.zeros((10, 7))
            for _ in range(2):
                o = sim.act(o, z, 10)
        for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
        raise RuntimeError("no VmHWM")
    finally:
        proc.kill()
        proc.wait()


def main(args: Args) -> dict:
    print("measuring raw mj_step ...", file=sys.stderr)
    raw1 = raw_rate(args.raw_steps, 1)
    raw2 = raw_rate(args.raw_steps, 2)
    res = {"raw_mj_step_per_s_1thread": raw1, "raw_mj_step_per_s_2threads": raw2}
    port = 7990
    rows = []
    for threads, raw in [(1, raw1), (2, raw2)]:
        print(f"driving the daemon: {args.envs} envs, {threads} thread(s) ...", file=sys.stderr)
        rate = drive(f"udpm://239.255.76.67:{port + threads}?ttl=0", args.envs, threads, args.window_s)
        ceiling = raw / SUBSTEPS
        rows.append((threads, rate, ceiling, rate / ceiling))
        res[f"daemon_steps_per_s_{threads}threads"] = rate
        res[f"ratio_{threads}threads"] = rate / ceiling
    print("measuring memory ...", file=sys.stderr)
    m1 = peak_rss_mb(f"udpm://239.255.76.67:{port + 5}?ttl=0", 1)
    mn = peak_rss_mb(f"udpm://239.255.76.67:{port + 6}?ttl=0", args.mem_envs)
    per_env = (mn - m1) / (args.mem_envs - 1)
    res.update(peak_rss_mb_1env=m1, peak_rss_mb_many=mn, mb_per_env=per_env)

    print(f"raw mj_step: {raw1:.0f}/s on 1 thread, {raw2:.0f}/s on 2 (ceiling = raw / {SUBSTEPS})\n")
    print(f"| threads | envs | daemon control steps/s | ceiling steps/s | ratio |")
    print(f"|---|---|---|---|---|")
    for t, rate, ceil, ratio in rows:
        print(f"| {t} | {args.envs} | {rate:.0f} | {ceil:.0f} | {ratio:.2f} |")
    print(f"\npeak RSS: {m1:.1f} MB with 1 env, {mn:.1f} MB with {args.mem_envs} envs "
          f"-> {per_env:.2f} MB per env")
    return res


if __name__ == "__main__":
    main(Args())
