"""Sim daemon throughput and memory vs the raw physics ceiling, measured in one run.

    make bench        # = unshare --net ... .venv/bin/python bench/sim_throughput.py

1. raw: `resteer-sim --bench-raw-steps N` runs bare mj_step on the same scene model
   (one process per thread, run concurrently for 2 threads). Ceiling = raw rate / 25.
2. daemon: `resteer-sim --envs 8 --threads T` driven over LCM by a zero-action client
   (chunks of 10, execute 5, episodes of 300 steps); control steps/s counted from
   the observations the client receives. Two clients: build/zero-client (C++, ~1 % of a core:
   measures the daemon) and the Python one (SimClient + header peek, ~13 % of a core: what a
   Python policy process adds on the same two cores).
Raw and daemon windows alternate (--rounds), because this VM's CPU speed drifts by 30 % within
minutes; each round gives one ratio, the table shows the median and the range.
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

import procs
from simbus import OBS, Bus, SimClient, decode, peek_observation

from resteer import observation_t, sim_command_t

ROOT = Path(__file__).resolve().parents[1]

SIM = ROOT / "build" / "resteer-sim"
CLIENT = ROOT / "build" / "zero-client"
SUBSTEPS = 25


@dataclass
class Args:
    raw_steps: int = 40000      # mj_step calls of the first raw measurement (later ones last window_s)
    window_s: float = 4.0       # length of each raw and each daemon measurement, s
    rounds: int = 5             # raw/daemon alternations per thread count (the VM's speed drifts)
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


def start_daemon(url: str, envs: int, threads: int) -> subprocess.Popen:
    return procs.start_sim(url, sim_id="bench", envs=envs, threads=threads, stderr=subprocess.DEVNULL)


class CppDriver:
    """The same daemon driven by build/zero-client (C++): one client process per window."""

    def __init__(self, url: str, envs: int, threads: int):
        self.url, self.envs, self.round = url, envs, 0
        self.proc = start_daemon(url, envs, threads)
        SimClient(Bus(url), "bench").wait_info()

    def measure(self, window_s: float) -> float:
        self.round += 1
        out = subprocess.run([str(CLIENT), "--lcm-url", self.url, "--sim-id", "bench", "--envs",
                              str(self.envs), "--seed-base", str(100 * self.round), "--warmup-s", "1",
                              "--window-s", str(window_s)], capture_output=True, text=True, check=True)
        time.sleep(0.3)   # the last queued actions run out before the raw baseline starts
        return float(out.stdout.split()[0])

    def close(self):
        procs.stop(self.proc, kill=True)


class Driver:
    """A daemon with `envs` envs and a zero-action client that can pause (envs then wait idle)."""

    def __init__(self, url: str, envs: int, threads: int):
        self.proc = start_daemon(url, envs, threads)
        self.bus = Bus(url)
        self.sim = SimClient(self.bus, "bench")
        self.sim.wait_info()
        self.zeros = np.zeros((10, 7))
        self.zeros[:, 6] = -1
        self.seeds = iter(range(10**6))
        self.on = False
        self.count = 0
        self.waiting: dict[int, bytes] = {}   # env -> observation it waits on while paused
        self.bus.subscribe_raw(OBS, self.on_obs)
        for e in range(envs):
            self.reset(e)

    def reset(self, env: int) -> None:
        self.sim.command(sim_command_t.RESET, env, episode_id=next(self.seeds), layout_seed=env,
                         instruction=self.sim.info.task_instructions[3], step_limit=300, warmup_steps=10)

    def on_obs(self, ch, data):  # peek at the header only, like the policy process does
        sim_id, env, _, _, over, _, queued = peek_observation(data)
        if sim_id != "bench":
            return
        if not self.on:
            if over or queued == 0:
                self.waiting[env] = data
            return
        self.count += 1
        self.answer(env, data, over, queued)

    def answer(self, env, data, over, queued):
        if over:
            self.reset(env)
        elif queued == 0:
            self.sim.send_chunk(decode(observation_t, data), self.zeros, 5)

    def measure(self, window_s: float) -> float:
        """Control steps/s over window_s (after 1 s to reach steady state), then pause."""
        self.on = True
        for env, data in sorted(self.waiting.items()):
            _, _, _, _, over, _, queued = peek_observation(data)
            self.answer(env, data, over, queued)
        self.waiting.clear()
        t_end = time.time() + 1.0
        while time.time() < t_end:
            self.bus.handle(0.01)
        self.count = 0
        t0 = time.time()
        while time.time() - t0 < window_s:
            self.bus.handle(0.01)
        rate = self.count / (time.time() - t0)
        self.on = False
        t_end = time.time() + 0.3   # let in-flight steps finish before the raw baseline runs
        while time.time() < t_end:
            self.bus.handle(0.01)
        return rate

    def close(self):
        procs.stop(self.proc, kill=True)


def peak_rss_mb(url: str, envs: int) -> float:
    proc = procs.start_sim(url, sim_id="mem", envs=envs, stderr=subprocess.DEVNULL)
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
        procs.stop(proc, kill=True)


def main(args: Args) -> dict:
    res: dict = {"rounds": args.rounds}
    port = 7990
    rows = []
    for threads, client in ((1, "C++"), (2, "C++"), (1, "Python"), (2, "Python")):
        print(f"{args.envs} envs, {threads} thread(s), {client} client: {args.rounds} rounds of raw "
              f"mj_step ({threads} process(es)) then the daemon, {args.window_s:.0f} s each ...",
              file=sys.stderr)
        url = f"udpm://239.255.76.67:{port + threads + (10 if client == 'C++' else 0)}?ttl=0"
        drv = (CppDriver if client == "C++" else Driver)(url, args.envs, threads)
        raws, rates, ratios = [], [], []
        steps = args.raw_steps
        try:
            for r in range(args.rounds):
                raw = raw_rate(steps, threads)
                steps = int(raw / threads * args.window_s)     # next raw run lasts ~window_s
                rate = drv.measure(args.window_s)
                raws.append(raw)
                rates.append(rate)
                ratios.append(rate / (raw / SUBSTEPS))
                print(f"  round {r}: raw {raw:.0f}/s, daemon {rate:.0f} steps/s, "
                      f"ratio {ratios[-1]:.2f}", file=sys.stderr)
        finally:
            drv.close()
        med = float(np.median(ratios))
        rows.append((threads, client, float(np.median(rates)), float(np.median(raws)) / SUBSTEPS, med,
                     min(ratios), max(ratios)))
        tag = f"{threads}threads_{client.lower().replace('+', 'p')}"
        res[f"raw_mj_step_per_s_{tag}"] = raws
        res[f"daemon_steps_per_s_{tag}"] = rates
        res[f"ratio_{tag}"] = med
    print("measuring memory ...", file=sys.stderr)
    m1 = peak_rss_mb(f"udpm://239.255.76.67:{port + 5}?ttl=0", 1)
    mn = peak_rss_mb(f"udpm://239.255.76.67:{port + 6}?ttl=0", args.mem_envs)
    per_env = (mn - m1) / (args.mem_envs - 1)
    res.update(peak_rss_mb_1env=m1, peak_rss_mb_many=mn, mb_per_env=per_env)

    print(f"ceiling = raw mj_step/s of the same model / {SUBSTEPS} substeps, measured in "
          f"{args.rounds} rounds alternating with the daemon (ratio per round; median, min-max)\n")
    print("| threads | envs | client | daemon control steps/s | ceiling steps/s | ratio (median) | min-max |")
    print("|---|---|---|---|---|---|---|")
    for t, client, rate, ceil, ratio, lo, hi in rows:
        print(f"| {t} | {args.envs} | {client} | {rate:.0f} | {ceil:.0f} | {ratio:.2f} | {lo:.2f}-{hi:.2f} |")
    print(f"\npeak RSS: {m1:.1f} MB with 1 env, {mn:.1f} MB with {args.mem_envs} envs "
          f"-> {per_env:.2f} MB per env")
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
