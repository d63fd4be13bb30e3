"""Physics levers decided on fixed states: replay logged rollouts under scene variants.

    unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"' sh \
        .venv/bin/python bench/physics_replay.py --variants baseline,tolerance_1e-6

Without --log it first records real rollouts of --checkpoint (--cells of them, drawn with --seed
from the full protocol's grid: switches, grasps, pushes, drawers) with tools/evaluate.py --record
and merges them into one plain LCM log. Then `resteer-sim --bench-replay` restores every logged
state and runs its control step (controller + mj_step; "full") and bare mj_step with the same
controls ("raw"), CPU time per control step. Each variant (a copy of sim/scenes with one edit,
--scene-dir) runs on the same log, interleaved for --rounds rounds (A B A B: this VM drifts), and
is reported as the median cost, the ratio to the baseline and how far one control step lands from
the logged next state (baseline: 0 = the log reproduces bit for bit). The baseline also prints
MuJoCo's stage timers (collision, solver, ...). The table goes to stdout, the record (config,
format version) to <out>/physics_replay.json.
"""
from __future__ import annotations

import json
import random
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import evaluate
import lcmlog
import procs

ROOT = Path(__file__).resolve().parents[1]

SIM = ROOT / "build" / "resteer-sim"
SCENE = "libero_goal"
OPTION_RE = re.compile(r"<option ([^/]*)/>")


def option(extra: str):
    """A variant that adds attributes to the scene's <option>."""
    return lambda xml: OPTION_RE.sub(lambda m: f"<option {m.group(1).strip()} {extra}/>", xml, count=1)


# name -> edit of the scene XML text (each keeps the scene's geometry, masses and friction)
VARIANTS = {
    "baseline": lambda xml: xml,
    "tolerance_1e-6": option('tolerance="1e-6"'),       # Newton stops earlier (default 1e-8)
    "tolerance_1e-5": option('tolerance="1e-5"'),
    "iterations_20": option('iterations="20"'),          # cap Newton iterations (default 100)
    "jacobian_sparse": option('jacobian="sparse"'),      # sparse constraint Jacobian (auto = dense at nv 37)
}


@dataclass
class Args:
    log: str = ""                    # LCM log (.lcmlog or .lcmlog.zst) with observations to replay; "" = record one
    out: str = "results/physics_replay"  # recordings, merged log and physics_replay.json
    checkpoint: str = "ckpt/base/policy"  # policy whose rollouts are recorded (without --log)
    cells: int = 12                  # rollouts to record, drawn from the full grid
    seed: int = 0                    # which cells
    variants: str = "baseline,tolerance_1e-6"  # comma list of VARIANTS (the first is the reference)
    rounds: int = 2                  # interleaved rounds over the variants
    repeats: int = 3                 # timed passes over the log per replay (median)
    url: str = "udpm://239.255.76.67:7973?ttl=0"  # private bus for the recording


def record(args: Args, out: Path) -> Path:
    """Records --cells rollouts of the policy and merges their observations into one plain log."""
    grid = [(s, t, k, r) for s in range(10) for t in range(10) for k in range(0, 100, 5) for r in range(10)]
    cells = random.Random(args.seed).sample(grid, args.cells)
    (out / "cells.json").write_text(json.dumps(cells))
    sim = procs.start_sim(args.url, sim_id="replay-rec", envs=4, threads=1, stderr=subprocess.DEVNULL)
    pol = procs.start_policy(args.url, args.checkpoint, threads=1, stderr=subprocess.DEVNULL)
    try:
        time.sleep(3)
        evaluate.main(evaluate.Args(out=str(out / "eval"), lcm_url=args.url, cells=str(out / "cells.json"),
                                    record=str(out / "rollouts"), discover_s=1.5, give_up_s=300))
    finally:
        procs.stop(pol, kill=True)
        procs.stop(sim, kill=True)
    events = []
    for f in sorted((out / "rollouts").glob("*.lcmlog.zst")):
        events += [(e.utime, e.channel, e.data) for e in lcmlog.read(str(f)) if e.channel == "RESTEER_OBS"]
    merged = out / "rollouts.lcmlog"
    lcmlog.write(str(merged), events)
    return merged


def plain_log(path: str, tmp: Path) -> Path:
    """The C++ replay reads plain LCM logs: decompress .zst into tmp."""
    if not path.endswith(".zst"):
        return Path(path)
    p = tmp / "log.lcmlog"
    lcmlog.write(str(p), [(e.utime, e.channel, e.data) for e in lcmlog.read(path)])
    return p


def replay(log: Path, scene_dir: Path, repeats: int) -> dict:
    r = subprocess.run([str(SIM), "--lcm-url", "memq://", "--scene-dir", str(scene_dir), "--bench-replay",
                        str(log), "--bench-repeats", str(repeats)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"error: resteer-sim --bench-replay failed: {r.stderr.strip()}")
    return {k: float(v) for k, v in (line.split() for line in r.stdout.splitlines())}


def main(args: Args) -> dict:
    names = args.variants.split(",")
    for n in names:
        if n not in VARIANTS:
            raise SystemExit(f"error: unknown variant '{n}' (known: {', '.join(VARIANTS)})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        log = plain_log(args.log, tmp) if args.log else record(args, out)
        dirs = {}
        for n in names:  # a scene dir per variant: every scene file, the edited libero_goal.xml
            d = tmp / n
            shutil.copytree(ROOT / "sim" / "scenes", d)
            xml = (d / f"{SCENE}.xml").read_text()
            edited = VARIANTS[n](xml)
            if n != "baseline" and edited == xml:
                raise SystemExit(f"error: variant '{n}' did not change the scene")
            (d / f"{SCENE}.xml").write_text(edited)
            dirs[n] = d
        runs = {n: [] for n in names}
        for r in range(args.rounds):
            for n in names:
                runs[n].append(replay(log, dirs[n], args.repeats))
                print(f"physics_replay: round {r + 1}/{args.rounds} {n}: "
                      f"{runs[n][-1]['full_us_per_control_step']:.0f} us", file=sys.stderr)
    ref = names[0]
    med = {n: {k: statistics.median(x[k] for x in runs[n]) for k in ("full_us_per_control_step",
                                                                      "raw_us_per_control_step")} for n in names}
    res = {"pairs": int(runs[ref][0]["pairs"]), "variants": {}}
    print(f"{res['pairs']} control steps replayed from {log.name if args.log else args.out}\n")
    print("| variant | full us/step | raw us/step | cost vs " + ref + " | max abs dqpos vs log | mean ncon | mean nefc "
          "| Newton iterations |")
    print("|---|---|---|---|---|---|---|---|")
    for n in names:
        one = runs[n][0]
        v = {**med[n], "ratio_to_reference": med[n]["full_us_per_control_step"] / med[ref]["full_us_per_control_step"],
             "max_abs_dqpos_vs_log": one["max_abs_dqpos_vs_log"], "max_abs_dqvel_vs_log": one["max_abs_dqvel_vs_log"],
             "mean_ncon": one["mean_ncon"], "mean_nefc": one["mean_nefc"],
             "mean_solver_iterations": one["mean_solver_iterations"],
             "controller_fraction": one["controller_fraction"], "raw_mismatch_pairs": one["raw_mismatch_pairs"],
             "stages": {k[6:-9]: one[k] for k in one if k.startswith("stage_")},
             "full_us_all_rounds": [x["full_us_per_control_step"] for x in runs[n]]}
        res["variants"][n] = v
        print(f"| {n} | {v['full_us_per_control_step']:.0f} | {v['raw_us_per_control_step']:.0f} | "
              f"{v['ratio_to_reference']:.3f} | {v['max_abs_dqpos_vs_log']:.2g} | {v['mean_ncon']:.1f} | "
              f"{v['mean_nefc']:.0f} | {v['mean_solver_iterations']:.1f} |")
    st = res["variants"][ref]["stages"]
    print(f"\n{ref}: controller {res['variants'][ref]['controller_fraction']:.3f} of the control step; mj_step stages: "
          + ", ".join(f"{k} {v:.3f}" for k, v in sorted(st.items(), key=lambda kv: -kv[1])))
    rec = {"format": "resteer-bench-physics-replay", "format_version": 1, "config": asdict(args), **res}
    lcmlog.write_atomic(str(out / "physics_replay.json"), json.dumps(rec, indent=1).encode())
    return res


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
