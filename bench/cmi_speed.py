"""CMI scorer throughput: states/s end to end with the in-process policy (10 x 32 samples/state).

    .venv/bin/python bench/cmi_speed.py                     # ckpt/base if it exists, else random init
    .venv/bin/python bench/cmi_speed.py --checkpoint ckpt/base/policy --threads 2 --states 40

Per state: features of the observation, 10 instructions x --samples chunks in one batched
policy.sample call, the end-point reduction, and the estimator (tools/cmi.py's score()).
Reports states/s and the share of time in sampling vs estimating, per estimator. The policy
is the checkpoint given, else ckpt/base (or ckpt/base/policy) if present, else a random-init
model of the default size (ModelConfig()) -- the table says which. Other jobs share the CPU:
numbers are noisy. stdout: a markdown table; stderr: the model used.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import waypoints
import cli
import cmi
from serve_policy import LocalBackend

from resteer import observation_t

ROOT = Path(__file__).resolve().parents[1]

TASKS = list(waypoints.TASKS.values())  # the scene's instructions, by task index


@dataclass
class Args:
    checkpoint: str = ""   # policy checkpoint directory ("" = ckpt/base if present, else random init)
    threads: int = 1       # torch threads
    states: int = 20       # timed states per estimator (after 2 warm-up states)
    samples: int = 32      # chunks per instruction

    def check(self) -> None:
        if self.checkpoint:
            cli.checkpoint("--checkpoint", self.checkpoint)
        cli.in_range("--threads", self.threads, 1, 256)
        cli.positive("--states", self.states)
        cli.in_range("--samples", self.samples, 2, 4096)


def _obs(i: int):
    rng = np.random.default_rng(i)
    o = observation_t()
    o.sim_id, o.env_id, o.episode_id, o.layout_seed, o.step = "bench", 0, i, i, 5 * (i % 20)
    o.instruction, o.task_index = TASKS[i % 10], i % 10
    o.eef_pos, o.eef_quat, o.gripper_opening_m = rng.uniform(-0.3, 0.3, 3).tolist(), [0, 1, 0, 0], 0.06
    o.n_objects, o.object_names = 4, ["a", "b", "c", "d"]
    o.object_pose = np.c_[rng.uniform(-0.3, 0.3, (4, 3)), np.tile([1, 0, 0, 0], (4, 1))].tolist()
    o.n_fixtures, o.fixture_names = 3, ["x", "y", "z"]
    o.fixture_pose = np.c_[rng.uniform(-0.4, 0.4, (3, 3)), np.tile([1, 0, 0, 0], (3, 1))].tolist()
    o.n_fixture_joints, o.fixture_joint_names, o.fixture_joint_pos = 4, ["p", "q", "r", "s"], [0.0] * 4
    return o


def _checkpoint(args: Args, tmp: str) -> tuple[str, str]:
    if args.checkpoint:   # a run directory means its policy/
        c = cli.checkpoint("--checkpoint", args.checkpoint)
        return c, f"checkpoint {c}"
    for c in ["ckpt/base", "ckpt/base/policy"]:
        if os.path.exists(os.path.join(ROOT, c, "config.json")) or os.path.exists(os.path.join(c, "config.json")):
            return (c if os.path.isabs(c) or os.path.exists(c) else str(ROOT / c)), f"checkpoint {c}"
    from policy import model as pm
    pol = pm.FlowPolicy(pm.ModelConfig(), pm.build_vocab(TASKS), TASKS, np.zeros(pm.ModelConfig().obs_dim), np.ones(pm.ModelConfig().obs_dim))
    pol.save(os.path.join(tmp, "random"))
    return os.path.join(tmp, "random"), f"random init, default size ({pol.num_params():,} params)"


def main(args: Args) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, what = _checkpoint(args, tmp)
        backend = LocalBackend(ckpt, args.threads)
        print(f"cmi_speed: {what}, torch threads {args.threads}", file=sys.stderr)
        sampler = lambda o, ins, seed: backend.samples(o, ins, args.samples, seed)  # noqa: E731
        rows = []
        for est in ("loo_shared", "paper"):
            a = cmi.Args(checkpoint=ckpt, samples=args.samples, estimator=est)
            for i in range(2):
                cmi.score(_obs(i), TASKS, sampler, a)
            ts = te = 0.0
            t0 = time.perf_counter()
            for i in range(args.states):
                _, s, e = cmi.score(_obs(100 + i), TASKS, sampler, a)
                ts, te = ts + s, te + e
            wall = time.perf_counter() - t0
            rows.append((est, args.states / wall, 1e3 * wall / args.states, ts / wall, te / wall))
    print(f"policy: {what}; {len(TASKS)} instructions x {args.samples} samples per state, "
          f"feature endpoint, torch threads {args.threads}\n")
    print("| estimator | states/s | ms/state | sampling | estimating |\n|---|---|---|---|---|")
    for est, sps, ms, fs, fe in rows:
        print(f"| {est} | {sps:.1f} | {ms:.0f} | {100 * fs:.0f} % | {100 * fe:.0f} % |")
    return 0


if __name__ == "__main__":
    cli.run(main, Args, __doc__)
