"""Scripted expert: answers observations with action chunks, like a policy process.

    build/resteer-sim --envs 8 --threads 2 &
    .venv/bin/python tools/expert.py --randomize &           # now any tool can reset envs
    .venv/bin/python tools/collect_demos.py ...               # e.g. the collector, the evaluator

For every env whose observation has no queued actions, it looks up the waypoint
script of the instruction in force for the observation's scene (libero_goal:
tools/waypoints.py, EEF_DELTA actions; droid_kitchen: tools/waypoints_droid.py,
JOINT_VELOCITY actions), computes one action closed-loop from the measured poses,
and publishes a chunk of one action. A new
instruction (a switch) restarts the script from the current state, so the expert
also steers. With --randomize each episode draws its own approach offsets, speeds
and action noise from (seed, layout seed, task, switch step): same seeds, same demos.
"""
from __future__ import annotations

import blas_pin  # noqa: F401  (first: the same OpenBLAS kernels on every CPU)
import sys
import time
from dataclasses import dataclass

import numpy as np

import cli
import waypoints
import waypoints_droid
from simbus import ACTION, OBS, Bus, answers, now_us, obs_dict

from resteer import action_chunk_t, observation_t

# scene -> (script module, action space, action dim)
SCRIPTS = {"libero_goal": (waypoints, action_chunk_t.EEF_DELTA, 7),
           "droid_kitchen": (waypoints_droid, action_chunk_t.JOINT_VELOCITY, 8)}
BY_INSTRUCTION = {scene: {text: name for name, text in mod.TASKS.items()} for scene, (mod, _, _) in SCRIPTS.items()}


def hold_action(scene: str, gripper_command: float) -> list:
    """Zero motion, the gripper as last commanded (gripper_command: the observation's, -1 open .. +1 closed)."""
    if SCRIPTS[scene][2] == 8:            # DROID: absolute gripper position 0 open .. 1 closed
        return [0.0] * 7 + [(gripper_command + 1) / 2]
    return [0.0] * 6 + [gripper_command]


@dataclass
class Args:
    lcm_url: str = ""          # LCM provider ("" = LCM default)
    sim_id: str = ""           # answer only this sim ("" = every sim on the bus)
    randomize: bool = False    # vary approach offsets, speeds and add action noise per episode
    seed: int = 0              # expert seed (mixed with each episode's layout seed)
    run_s: float = 0.0         # exit after this many seconds (0 = run until killed)
    answer: str = "all"        # all | initial (only under the reset's instruction) | switched (only after a switch): share envs with a policy process

    def check(self) -> None:
        cli.nonneg("--run-s", self.run_s)
        cli.nonneg("--seed", self.seed)
        answers(self.answer, None)


class Expert:
    """Per-env driver state; call chunk_for(observation) for each observation."""

    def __init__(self, randomize: bool = False, seed: int = 0):
        self.randomize, self.seed = randomize, seed
        self.drivers: dict = {}      # (sim, env) -> (episode key, state dict)
        self.answered: dict = {}     # (sim, env) -> ((episode, step, instruction), chunk) last answer
        self.refused: set = set()

    def _state(self, o) -> dict:
        key = (o.episode_id, o.instruction, o.instruction_step)
        cur = self.drivers.get((o.sim_id, o.env_id))
        if cur is None or cur[0] != key:
            state: dict = {}
            if o.instruction_step > 0 and o.scene != "droid_kitchen":  # a switch: disengage first (waypoints.py)
                state["switched"] = o.gripper_command
            if self.randomize:
                base = o.layout_seed if o.layout_seed >= 0 else o.episode_id
                state["rng"] = np.random.default_rng(
                    [self.seed, base & 0x7FFFFFFF, max(o.task_index, 0), o.instruction_step])
            cur = (key, state)
            self.drivers[(o.sim_id, o.env_id)] = cur
        return cur[1]

    def chunk_for(self, o) -> action_chunk_t | None:
        """The chunk answering o, or None if o needs no answer (or has an unknown instruction)."""
        if o.queued_actions or o.episode_over:
            return None
        mark = (o.episode_id, o.step, o.instruction)
        last = self.answered.get((o.sim_id, o.env_id))
        if last and last[0] == mark:  # a re-published observation: the same answer again
            return last[1]
        scene = o.scene if o.scene in SCRIPTS else "libero_goal"
        module, space, dim = SCRIPTS[scene]
        name = BY_INSTRUCTION[scene].get(o.instruction)
        if name is None:
            if (o.sim_id, o.env_id, o.episode_id) not in self.refused:
                self.refused.add((o.sim_id, o.env_id, o.episode_id))
                print(f"error: expert: no {scene} script for instruction '{o.instruction}' "
                      f"(env {o.sim_id}/{o.env_id}); known: {', '.join(BY_INSTRUCTION[scene])}", file=sys.stderr)
            return None
        a = np.clip(module.action(name, obs_dict(o), self._state(o)), -1, 1)
        c = action_chunk_t()
        c.utime = now_us()
        c.sim_id, c.env_id, c.episode_id, c.obs_step = o.sim_id, o.env_id, o.episode_id, o.step
        c.instruction = o.instruction
        c.action_space = space
        c.horizon, c.dim, c.n_execute = 1, dim, 1
        c.actions = [[float(v) for v in a]]
        self.answered[(o.sim_id, o.env_id)] = (mark, c)
        return c

    def done(self, o) -> bool:
        """True once the script of o's env has finished its last phase."""
        cur = self.drivers.get((o.sim_id, o.env_id))
        return bool(cur and cur[1].get("done"))


def main(args: Args) -> int:
    answers(args.answer, None)
    bus = Bus(args.lcm_url)
    expert = Expert(args.randomize, args.seed)
    n = 0

    def on_obs(ch, o):
        nonlocal n
        if args.sim_id and o.sim_id != args.sim_id or not answers(args.answer, o):
            return
        c = expert.chunk_for(o)
        if c is not None:
            bus.publish(ACTION, c)
            n += 1
    bus.subscribe(OBS, observation_t, on_obs)
    print(f"expert: serving {'sim ' + args.sim_id if args.sim_id else 'every sim'}"
          f"{', randomized' if args.randomize else ''}", file=sys.stderr)
    t_end = time.time() + args.run_s if args.run_s > 0 else float("inf")
    while time.time() < t_end:
        bus.handle(0.1)
    print(f"expert: answered {n} observations", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from cli import run
    run(main, Args, __doc__)
