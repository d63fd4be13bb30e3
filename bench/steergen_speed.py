"""SteerGen speed: step-matched bridges for all 90 ordered task pairs x steps 0..49 (4,500 bridges).

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' \
        sh .venv/bin/python bench/steergen_speed.py [--stride 10] [--demos data/demos.rsd.zst] [--envs 8]

Runs tools/steergen.py (its own private daemon, --envs x --threads) on a fresh output directory
for all 90 pairs and steps 0, stride, 2 stride, ... < 50 (--stride 1 = the full 4,500; the
default 10 runs 450 and extrapolates linearly: bridges are independent, so time scales with the
count; steps are subsampled evenly so the mix of short early and longer later bridges is kept).
Without --demos it first collects one demo per task (tools/collect_demos.py, not timed).
stdout: bridges/s, bridge steps/s, measured and projected wall time, and the fraction of bridges
kept per pair as a markdown matrix (rows A, columns B); stderr: progress.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import steergen
from cli import UserError

ROOT = Path(__file__).resolve().parents[1]

FULL = 90 * 50


@dataclass
class Args:
    stride: int = 10          # run steps 0:50:stride (1 = all 4,500 bridges)
    demos: str = ""           # demo dataset ("" = collect 1 demo per task first, untimed)
    envs: int = 8             # envs of the daemon
    threads: int = 2          # physics threads of the daemon
    out: str = ""             # keep the run here ("" = a temporary directory)


def main(args: Args) -> int:
    tmp = tempfile.TemporaryDirectory(prefix="steergen-bench-")
    work = Path(args.out or tmp.name)
    demos = args.demos
    if not demos:
        demos = str(work / "demos.rsd.zst")
        py = sys.executable
        subprocess.run([py, str(ROOT / "tools" / "collect_demos.py"), "--per-task", "1", "--out", str(work / "demos"),
                        "--envs", str(args.envs), "--threads", str(args.threads)], check=True, stdout=sys.stderr)
        subprocess.run([py, str(ROOT / "tools" / "log_to_dataset.py"), str(work / "demos"), "--out", demos,
                        "--no-progress"], check=True, stdout=subprocess.DEVNULL)
    out = work / "run"
    if (out / "manifest.json").exists():
        raise UserError(f"{out} already holds a run; use another --out")
    sg = steergen.Args(demos=demos, out=str(out), pairs="all", steps=f"0:50:{args.stride}", envs=args.envs,
                       threads=args.threads, save_every_s=30.0)
    t0 = time.time()
    real_stdout = sys.stdout
    sys.stdout = sys.stderr                     # steergen's own table goes to stderr here
    try:
        steergen.main(sg)
    finally:
        sys.stdout = real_stdout
    wall = time.time() - t0
    m = json.loads((out / "manifest.json").read_text())
    br = list(m["bridges"].values())
    n, steps = len(br), sum(b["bridge_steps"] or 0 for b in br)
    rate = n / wall
    print(f"# SteerGen step-matched bridges ({os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, "
          f"{args.envs} envs x {args.threads} threads)\n")
    print("| bridges run | wall s (incl. daemon start + dataset) | bridges/s | bridge steps/s | "
          "mean steps/bridge | kept | projected s for 4,500 |\n|---|---|---|---|---|---|---|")
    print(f"| {n} | {wall:.1f} | {rate:.1f} | {steps / wall:.0f} | {steps / max(n, 1):.1f} | "
          f"{sum(b['kept'] for b in br) / max(n, 1):.3f} | {FULL / rate:.0f} |\n")
    print("Fraction kept per pair (rows: source A, columns: target B; "
          f"{n // 90 if n else 0} bridges per pair)\n")
    cell = {}
    for b in br:
        c = cell.setdefault(tuple(b["pair"]), [0, 0])
        c[0] += bool(b["kept"])
        c[1] += 1
    print("| A \\ B | " + " | ".join(str(j) for j in range(10)) + " |\n|---|" + "---|" * 10)
    for i in range(10):
        row = ["-" if i == j else (f"{cell[(i, j)][0] / cell[(i, j)][1]:.2f}" if (i, j) in cell else "")
               for j in range(10)]
        print(f"| {i} | " + " | ".join(row) + " |")
    reasons = {}
    for b in br:
        reasons[b["reason"] or "kept"] = reasons.get(b["reason"] or "kept", 0) + 1
    print("\nOutcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())))
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
