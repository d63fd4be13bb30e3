r"""Record one episode of a running sim as an LCM log (observations, camera frames, events).

    build/resteer-sim --cameras agentview,wrist --camera-hz 10 &
    .venv/bin/python tools/expert.py &                                   # or tools/serve_policy.py
    .venv/bin/python tools/record_episode.py --seed 3 --switch-step 40 \
        --switch-to "put the bowl on the stove" --out runs/bowl_switch.lcmlog.zst
    .venv/bin/python tools/render_episode.py --log runs/bowl_switch.lcmlog.zst --out bowl.gif

Resets one env of the sim (SimClient), optionally sends a switch that takes effect at
--switch-step (instruction_t.apply_at_step), and records every message of that episode
(sim info, the reset command, observations, action chunks, instructions, events and
RESTEER_IMAGE_* frames) until its EPISODE_END, plus a short drain for the last frames.
Whatever policy process is on the bus drives the env; this tool only watches. The log
(zstd if the name ends in .zst) is written atomically; a summary line goes to stdout.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import cli
import lcmlog
from cli import UserError
from simbus import (ACTION, EVENT, IMAGE_PREFIX, INSTRUCTION, OBS, SIM_CMD, SIM_INFO, Bus, SimClient,
                    SimError, decode, now_us, peek_observation)

from resteer import action_chunk_t, event_t, image_t, instruction_t, sim_command_t


@dataclass
class Args:
    out: str = "runs/episode.lcmlog.zst"   # the log to write (.lcmlog or .lcmlog.zst)
    instruction: str = "put the bowl on the plate"  # instruction at reset
    switch_to: str = ""          # instruction to switch to ("" = no switch)
    switch_step: int = -1        # step at which the switch takes effect (>= 1)
    seed: int = 3                # layout seed
    episode_id: int = -1         # episode id (-1 = the layout seed)
    env: int = 0                 # env of the sim to use
    step_limit: int = 300        # steps before the episode ends
    warmup_steps: int = 10       # zero-action steps after reset
    stop_on_success: bool = False  # end as soon as the final instruction (after the switch) succeeds
    lcm_url: str = ""            # LCM provider ("" = LCM default)
    sim_id: str = ""             # sim to use ("" = the first one heard)
    timeout_s: float = 20.0      # give up when the episode makes no progress for this long
    drain_s: float = 0.5         # keep listening this long after EPISODE_END (late camera frames)

    def check(self) -> None:
        if self.switch_to and self.switch_step < 1:
            raise UserError("--switch-to needs --switch-step >= 1")
        if not self.switch_to and self.switch_step != -1:
            raise UserError("--switch-step needs --switch-to INSTRUCTION")
        cli.positive("--step-limit", self.step_limit)
        if self.switch_step >= self.step_limit:
            raise UserError(f"--switch-step {self.switch_step} is not before --step-limit {self.step_limit}")
        if not self.instruction:
            raise UserError("--instruction must not be empty")
        cli.nonneg("--seed", self.seed)
        if self.episode_id < -1:
            raise UserError(f"--episode-id must be >= 0 (or -1), got {self.episode_id}")
        cli.nonneg("--env", self.env)
        cli.nonneg("--warmup-steps", self.warmup_steps)
        cli.positive("--timeout-s", self.timeout_s)
        cli.nonneg("--drain-s", self.drain_s)
        cli.out_file("--out", self.out)


def _key(channel: str, data: bytes):
    """(sim_id, env_id, episode_id) a message is about, or None for channels we do not record."""
    if channel == OBS:
        return peek_observation(data)[:3]
    if channel.startswith(IMAGE_PREFIX):
        m = decode(image_t, data)
    elif channel == EVENT:
        m = decode(event_t, data)
    elif channel == ACTION:
        m = decode(action_chunk_t, data)
    elif channel == INSTRUCTION:
        m = decode(instruction_t, data)
    elif channel == SIM_CMD:
        m = decode(sim_command_t, data)
    else:
        return None
    return m.sim_id, m.env_id, m.episode_id


def main(args: Args) -> dict:
    if args.switch_to and args.switch_step < 1:
        raise UserError("--switch-to needs --switch-step >= 1")
    if args.switch_step >= args.step_limit:
        raise UserError(f"--switch-step {args.switch_step} is not before --step-limit {args.step_limit}")
    bus = Bus(args.lcm_url)
    try:
        sim = SimClient.discover(bus) if not args.sim_id else SimClient(bus, args.sim_id)
        info = sim.wait_info()
    except SimError as e:
        raise UserError(f"{e} (start build/resteer-sim --cameras agentview --camera-hz 10)") from None
    if args.env >= info.n_envs:
        raise UserError(f"sim {sim.sim_id} has envs 0..{info.n_envs - 1}, not {args.env}")
    tasks = list(info.task_instructions)
    for text in filter(None, (args.instruction, args.switch_to)):
        if text not in tasks:
            raise UserError(f"unknown instruction '{text}' (known: {'; '.join(tasks)})")
    episode = args.episode_id if args.episode_id >= 0 else args.seed
    want = (sim.sim_id, args.env, episode)
    events = [(now_us(), SIM_INFO, info.encode())]
    state = {"started": False, "end": None, "step": -1, "progress_t": time.time()}

    def on_raw(channel, data):   # undecodable traffic (BadMessage) is counted and warned about by the bus
        key = _key(channel, data)
        if key is None or key[0] != want[0] or key[1] not in (want[1], -1) or key[2] not in (want[2], -1):
            return
        if channel == EVENT:
            e = decode(event_t, data)
            if e.env_id != args.env or e.episode_id != episode:
                return
            if e.type == event_t.EPISODE_START:
                state["started"] = True
            elif e.type == event_t.EPISODE_END and state["started"]:
                state["end"] = e
            elif e.type in (event_t.REJECTED_INPUT, event_t.ERROR):
                print(f"warning: sim: {e.message}", file=sys.stderr)
        if channel == SIM_CMD or state["started"]:
            events.append((now_us(), channel, data))
        if channel == OBS:
            step = peek_observation(data)[3]
            if step > state["step"]:
                state["step"], state["progress_t"] = step, time.time()

    subs = [bus.subscribe_raw(ch, on_raw, queue_capacity=100000)
            for ch in (OBS, EVENT, ACTION, INSTRUCTION, SIM_CMD, IMAGE_PREFIX + ".*")]
    try:
        sim.reset(args.env, seed=args.seed, instruction=args.instruction, step_limit=args.step_limit,
                  warmup_steps=args.warmup_steps, episode_id=episode,
                  stop_on_success=(args.switch_to or args.instruction) if args.stop_on_success else "")
    except SimError as e:
        raise UserError(f"reset of {sim.sim_id} env {args.env}: {e}") from None
    if args.switch_to:
        sim.instruct(args.switch_to, env=args.env, apply_at_step=args.switch_step, episode_id=episode)
    state["progress_t"] = time.time()
    while state["end"] is None:
        bus.handle(0.05)
        if time.time() - state["progress_t"] > args.timeout_s:
            raise UserError(f"episode {episode} of {sim.sim_id} env {args.env} stuck at step {state['step']} "
                            f"for {args.timeout_s:.0f} s: is a policy process (tools/expert.py, "
                            "tools/serve_policy.py) on the bus?")
    t_end = time.time() + args.drain_s
    while time.time() < t_end:
        bus.handle(t_end - time.time())
    for s in subs:
        bus.lc.unsubscribe(s)
    end = state["end"]
    rejected = [e for e in sim.events if e.type == event_t.REJECTED_INPUT and e.episode_id in (episode, -1)]
    if args.switch_to and not any(e.type == event_t.INSTRUCTION_APPLIED and e.env_id == args.env
                                  and e.episode_id == episode for e in sim.events):
        why = rejected[-1].message if rejected else "no INSTRUCTION_APPLIED event"
        raise UserError(f"the switch at step {args.switch_step} was not applied ({why}); nothing written")
    lcmlog.write(args.out, events)
    n_images = sum(1 for _, ch, _ in events if ch.startswith(IMAGE_PREFIX))
    summary = {"out": args.out, "sim_id": sim.sim_id, "env": args.env, "episode_id": episode,
               "steps": end.step, "instruction": end.instruction, "success": bool(end.success),
               "messages": len(events), "images": n_images}
    if n_images == 0:
        print("warning: no camera frames recorded (start the sim with --cameras ... --camera-hz H)",
              file=sys.stderr)
    return summary


if __name__ == "__main__":
    import json

    from cli import run
    run(lambda a: print(json.dumps(main(a))), Args, __doc__)
