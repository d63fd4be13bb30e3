"""Demo: a scripted pick-and-place through the real sim daemon; prints the predicates.

    make demo
    .venv/bin/python tools/scripted_demo.py --task put_bowl_on_plate --seed 3 --out runs/demo > predicates.tsv

Starts build/resteer-sim on a private udpm port (or uses --lcm-url with a running
daemon given by --sim-id), drives it only through action chunks on the bus with a
closed-loop waypoint script, prints one TSV row of task predicates per step on
stdout, and saves rendered agentview frames as PNG under --out.
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import cli
import procs
import png
from cli import UserError
import waypoints
from simbus import Bus, SimClient, obs_dict

from resteer import image_t


@dataclass
class Args:
    task: str = "put_bowl_on_plate"   # waypoint script to run (see waypoints.TASKS)
    seed: int = 3                 # layout seed
    out: str = "runs/demo"        # directory for rendered frames
    frame_every: int = 10         # save a frame every this many steps
    camera_size: int = 256        # rendered image size, px
    lcm_url: str = ""             # bus of a running daemon; "" = start our own on a private port
    sim_id: str = "demo"          # id of the daemon to drive
    max_steps: int = 300          # step limit of the episode

    def check(self) -> None:
        if self.task not in waypoints.TASKS:
            raise UserError(f"--task: unknown task '{self.task}' (known: {', '.join(waypoints.TASKS)})")
        cli.nonneg("--seed", self.seed)
        cli.positive("--frame-every", self.frame_every)
        cli.in_range("--camera-size", self.camera_size, 16, 2048)   # the sim's --camera-size range
        cli.positive("--max-steps", self.max_steps)
        if not self.sim_id:
            raise UserError("--sim-id must not be empty")
        cli.out_dir("--out", self.out)


def main(args: Args) -> int:
    if args.task not in waypoints.TASKS:
        raise UserError(f"unknown task '{args.task}' (known: {', '.join(waypoints.TASKS)})")
    proc = None
    url = args.lcm_url
    if not url:
        url = procs.private_url(7000, 900)
        proc = procs.start_sim(url, sim_id=args.sim_id, extra=["--cameras", "agentview", "--camera-hz", "20",
                                                             "--camera-size", args.camera_size, "--jpeg-quality", "0"])
    try:
        bus = Bus(url)
        sim = SimClient(bus, args.sim_id)
        info = sim.wait_info()
        frames: dict[int, np.ndarray] = {}
        bus.subscribe("RESTEER_IMAGE_AGENTVIEW", image_t, lambda ch, m: frames.__setitem__(
            m.step, np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.width, 3))
            if m.encoding == image_t.RAW_RGB else None)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        instruction = waypoints.TASKS[args.task]
        print("step\tinstruction\t" + "\t".join(info.task_names), flush=True)
        o = sim.reset(0, seed=args.seed, instruction=instruction, step_limit=args.max_steps)
        state: dict = {}
        t0 = time.time()
        while True:
            print(f"{o.step}\t{o.instruction}\t" + "\t".join(str(int(s)) for s in o.task_success))
            if o.episode_over or state.get("done"):
                break
            o = sim.act(o, [waypoints.action(args.task, obs_dict(o), state)], 1)
        sim.wait(lambda: o.step in frames, "the last frame", timeout_s=5)
        for step, img in sorted(frames.items()):
            if step % args.frame_every == 0 or step == o.step:
                png.write(str(out / f"frame_{step:03d}.png"), img)
        k = info.task_instructions.index(instruction)
        ok = bool(o.task_success[k])
        print(f"demo: '{instruction}' {'succeeded' if ok else 'FAILED'} at step {o.first_success_step[k]}"
              f" ({o.step} steps in {time.time() - t0:.1f} s); frames in {out}/", file=sys.stderr)
        return 0 if ok else 1
    finally:
        procs.stop(proc)


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
