"""Rendering cost of camera frames: the same sim with cameras off and on, measured in one run.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \\
        .venv/bin/python bench/camera_cost.py [--size 224] [--cameras agentview,wrist] [--rounds 3]

Two daemons (--envs, --threads; one with `--cameras C --camera-hz 20 --camera-size S`, JPEG q90, the
collectors' --cameras setting, one without) are driven in turn by build/zero-client (zero actions,
chunks of 10, execute 5) for --window-s each, --rounds times (this VM's speed drifts: alternating
windows compare like with like). Control steps/s of each; per-frame cost = (1/rate_on - 1/rate_off)
/ cameras. Prints a markdown table and a last line `ratio <on/off step time>` (stdout).
"""
from __future__ import annotations

import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import procs  # noqa: E402
from simbus import Bus, SimClient  # noqa: E402

CLIENT = ROOT / "build" / "zero-client"


@dataclass
class Args:
    cameras: str = "agentview,wrist"   # cameras of the "on" daemon
    size: int = 224                    # --camera-size, px
    envs: int = 1                      # envs per daemon
    threads: int = 1                   # physics threads per daemon
    window_s: float = 5.0              # measuring window per daemon and round
    rounds: int = 3                    # alternating off/on windows


def rate(url: str, sim_id: str, envs: int, window_s: float, seed: int) -> float:
    out = subprocess.run([str(CLIENT), "--lcm-url", url, "--sim-id", sim_id, "--envs", str(envs),
                          "--seed-base", str(seed), "--warmup-s", "1", "--window-s", str(window_s)],
                         capture_output=True, text=True, check=True)
    time.sleep(0.3)
    return float(out.stdout.split()[0])


def main(args: Args) -> dict:
    url = procs.private_url(7600, 300)
    cam = ["--cameras", args.cameras, "--camera-hz", "20", "--camera-size", str(args.size)]
    sims = {"off": procs.start_sim(url, sim_id="cam-off", envs=args.envs, threads=args.threads,
                                   stderr=subprocess.DEVNULL),
            "on": procs.start_sim(url, sim_id="cam-on", envs=args.envs, threads=args.threads, extra=cam,
                                  stderr=subprocess.DEVNULL)}
    try:
        bus = Bus(url)
        for name in sims:
            SimClient(bus, f"cam-{name}").wait_info()
        rates: dict[str, list[float]] = {"off": [], "on": []}
        for r in range(args.rounds):
            for name in ("off", "on"):
                rates[name].append(rate(url, f"cam-{name}", args.envs, args.window_s, 1000 * r))
                print(f"camera_cost: round {r} {name}: {rates[name][-1]:.1f} steps/s", file=sys.stderr)
    finally:
        for p in sims.values():
            procs.stop(p, kill=True)
    n_cam = len(args.cameras.split(","))
    off, on = statistics.median(rates["off"]), statistics.median(rates["on"])
    per_frame_ms = (1 / on - 1 / off) / n_cam * 1000
    print(f"| cameras | steps/s (median of {args.rounds}) | ms per step | ms per frame |\n|---|---|---|---|")
    print(f"| off | {off:.1f} | {1000 / off:.2f} | - |")
    print(f"| {args.cameras} @ {args.size} px, every step | {on:.1f} | {1000 / on:.2f} | {per_frame_ms:.2f} |")
    print(f"ratio {off / on:.2f}")
    return {"off": rates["off"], "on": rates["on"], "ratio": off / on, "ms_per_frame": per_frame_ms}


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
